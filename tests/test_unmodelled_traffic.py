"""Traffic the paper's model does not cover (issue 10), session 5: the continuation of a
lane change from a state off the nominal quintic, vehicles starting a lane change between
two control steps, environment vehicles braking moderately, and a merge that does not
hold. Each traced campaign episode below collided or struck the barrier before.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from lfgc_opt.config import LFGCConfig, LibraryConfig
from lfgc_opt.controller import Observation, braking_hypotheses, lane_changes_near
from lfgc_opt.road import MergeRoad
from lfgc_opt.trajectories import (
    build_ego_library,
    eval_quintic,
    lane_change_durations,
    solve_quintic,
)
from lfgc_opt.validation import LFGCInputError


# ---------------------------------------------------------------- lateral acceleration
def test_lateral_acceleration_bounds_a_short_lane_change_by_hand():
    # 3.7 m from rest in T_min = 0.5 s peaks at 5.7735 * 3.7 / 0.25 = 85 m/s^2. The grid
    # 0.5 + k (6 - 0.5) / 12: T = 1.4167 s peaks at 10.6 > 6, T = 1.875 s at 6.08 > 6,
    # T = 2.3333 s at 3.92 <= 6 (the default ay_max); with ay_max = 6.1: 1.875 s.
    cfg = LibraryConfig()
    T = lane_change_durations(np.zeros(3), np.array(3.7), np.array(0.5), np.array(30.0), cfg)
    assert float(T) == pytest.approx(0.5 + 4 * 5.5 / 12)
    T61 = lane_change_durations(np.zeros(3), np.array(3.7), np.array(0.5), np.array(30.0),
                                replace(cfg, ay_max=6.1))
    assert float(T61) == pytest.approx(0.5 + 3 * 5.5 / 12)
    # The bound is the configured one: 2 m/s^2 needs T >= sqrt(5.7735 * 3.7 / 2) = 3.27 s,
    # i.e. the grid point 0.5 + 7 * 5.5 / 12 = 3.71 s (3.25 s is just short).
    T2 = lane_change_durations(np.zeros(3), np.array(3.7), np.array(0.5), np.array(30.0),
                               replace(cfg, ay_max=2.0))
    assert float(T2) == pytest.approx(0.5 + 7 * 5.5 / 12)


def test_the_nominal_lane_change_is_unchanged():
    # 3.7 m in the paper's 3 s peaks at 2.37 m/s^2 < 6: the duration stays T_lc.
    cfg = LibraryConfig()
    T = lane_change_durations(np.zeros(3), np.array(3.7), np.array(3.0), np.array(25.0), cfg)
    assert float(T) == 3.0
    # ... and so does the rest of it from any state on it (the remaining quintic).
    c = solve_quintic(np.zeros(3), np.array([3.7, 0.0, 0.0]), 3.0)
    for e in (0.5, 1.5, 2.5, 2.9):
        y, vy, ay = eval_quintic(c, e)
        Tr = lane_change_durations(np.array([y, vy, ay]), np.array(3.7), np.array(3.0 - e),
                                   np.array(25.0), cfg)
        assert float(Tr) == pytest.approx(3.0 - e, abs=1e-12)


def test_continuation_from_a_lagging_state_is_drivable_and_clear_of_the_barrier():
    """Refined-ipopt, dense_slow seed 1, episode 541: 3 m past the lane end, y = 3.78 m,
    vy = 0.22 m/s, 2.88 s into the lane change. The continuation had 0.12 s left and
    asked for 34 m/s^2; every "continue" candidate then failed the road check, and the
    fallback's abort struck the barrier."""
    cfg = LFGCConfig()
    road = MergeRoad(lane_width=3.7, n_main_lanes=2, accel_lane_end=184.689618)
    ego = np.array([187.71, 3.78, 10.32, 0.22, 0.95, -0.9, 2.88, 0.0])
    fine = build_ego_library(ego, cfg.library, road, dt=cfg.library.dt_fine)
    fine.precompute("heading", "speed")
    cont = slice(0, fine.n_profiles)  # lateral slot 0 mid lane change: "continue"
    ay = np.diff(fine.vy[0, cont], axis=-1) / cfg.library.dt_fine
    assert np.abs(ay).max() <= cfg.library.ay_max * 1.05
    edges, end_hit = road.box_road_status(fine.x[0, cont], fine.y[0, cont],
                                          fine.heading[0, cont], *cfg.geometry.c_half)
    assert edges.all() and not end_hit.any()
    with pytest.raises(LFGCInputError, match="ay_max"):
        LibraryConfig(ay_max=0.0)


# ------------------------------------------------------------------- trigger rules
def test_lane_changes_near_by_hand():
    # Ego at x = 100 m, 20 m/s, horizon 4 s: reach 20 * 4 + 20 = 100 m either way.
    x = np.array([150.0, 150.0, 199.0, 201.0, 20.0, -1.0])
    vy = np.array([0.6, 0.4, -0.8, 0.8, 0.9, 0.9])
    mask = lane_changes_near(x, vy, 100.0, 20.0, 0.5, 4.0)
    assert mask.tolist() == [True, False, True, False, True, False]


def test_environment_braking_threshold_by_hand():
    # An environment car at -2 m/s^2 gets the keep-braking hypothesis with the 1 m/s^2
    # environment threshold, an interacting one not (its game brakes to -4 m/s^2).
    obs = Observation(time=0.0, ego=np.array([0.0, 0, 20, 0, 0, 0, -1, 0]),
                      interacting=np.array([[30.0, 3.7, 20.0]]), interacting_ids=(1,),
                      environment=np.array([[40.0, 0.0, 20.0, 0.0]]),
                      interacting_accel=np.array([-2.0]), environment_accel=np.array([-2.0]))
    hyp = braking_hypotheses(obs, 4.5, environment_threshold=1.0)
    assert hyp.which == ("environment",) and hyp.accel.tolist() == [-2.0]
    assert len(braking_hypotheses(obs, 4.5).rows) == 0  # one threshold for both
    assert len(braking_hypotheses(obs, 4.5, environment_threshold=2.5).rows) == 0


# -------------------------------------------------------------- traced episodes
def _episode(family: str, seed: int, variant: str, **controller):
    from lfgc_opt.experiments.campaign_episode import get_policy
    from lfgc_opt.registry import make_controller
    from lfgc_opt.sim.generator import ScenarioRanges, generate_scenario
    from lfgc_opt.sim.simulator import run_episode

    cfg = LFGCConfig()
    cfg = replace(cfg, controller=replace(cfg.controller, **controller))
    sc = generate_scenario(seed, ScenarioRanges.preset(family), cfg=cfg)
    ctrl = make_controller(variant, cfg, sc.road, get_policy("auto", cfg, sc.road),
                           nlp_time_budget=10.0)
    res = run_episode(sc, ctrl, cfg, driver_policy=get_policy("exact", cfg, sc.road),
                      keep_diagnostics=True)
    return sc, res


def _held(sc, res) -> bool:
    """The footprint stays wholly in the target lane from the merge instant on."""
    from lfgc_opt.sim.simulator import footprint_in_lane

    hold = res.t >= res.merge_time - 1e-9
    return bool(np.all(footprint_in_lane(sc.road, sc.road.target_lane, res.ego[hold, 1],
                                         res.ego[hold, 3], LFGCConfig().geometry.footprint_half)))


@pytest.mark.filterwarnings("ignore::UserWarning")
def test_a_car_cutting_in_ahead_triggers_a_replan():
    """Sampled, weaving seed 1, episode 134: a slower acceleration-lane car 24 m ahead
    starts changing into the target lane 0.1 s after the ego's plan; planned 1 s later the
    ego found it 9 m ahead closing at 8 m/s and hit it. With the lane-change trigger the
    ego re-plans at once and merges."""
    sc, res = _episode("weaving", 5554865487645781680, "lfgc")
    assert res.outcome == "success", res.info
    assert res.info["off_cycle_replans"] >= 1
    assert _held(sc, res)
    # The regression guarded against: without the trigger the same car is hit.
    _, old = _episode("weaving", 5554865487645781680, "lfgc", replan_on_lane_change=False)
    assert old.outcome == "collision" and old.info["collided_with"] == [103]


@pytest.mark.filterwarnings("ignore::UserWarning")
def test_a_merge_counts_only_if_it_holds():
    """The same episode with aborts allowed past the marking: the ego's footprint is
    wholly in the target lane at 4.3 s, it then turns back into the acceleration lane
    (the car cutting in ahead) and merges again behind it. The first instant did not
    hold; the merge time is the second one."""
    sc, res = _episode("weaving", 5554865487645781680, "lfgc", abort_past_marking=True)
    assert res.outcome == "success", res.info
    assert res.merge_time > 8.0
    assert _held(sc, res)
    from lfgc_opt.sim.simulator import footprint_in_lane

    early = (res.t > 4.0) & (res.t < 4.6)
    inside = footprint_in_lane(sc.road, sc.road.target_lane, res.ego[early, 1],
                               res.ego[early, 3], LFGCConfig().geometry.footprint_half)
    assert inside.any()  # it was wholly in the target lane before, briefly


@pytest.mark.filterwarnings("ignore::UserWarning")
def test_refined_ego_keeps_clear_of_a_car_braking_for_the_lane_end():
    """Refined-ipopt, weaving seed 0, episode 558: an IDM car ahead in the acceleration
    lane brakes at ~2.3 m/s^2 for the lane end; planned against its constant speed the
    ego rear-ended it. Since session 8 (the refiner's stop-before-the-end rows, the
    merge room, the fallback order) the episode no longer reaches that car even without
    the braking prediction (environment_braking=None: success, with and without the
    room), so the counterfactual that collided is gone; the hypothesis itself is tested
    by hand in test_environment_braking_threshold_by_hand. What is left is the episode,
    with the room (the default) and without it."""
    _, res = _episode("weaving", 3091525510702628753, "refined-ipopt")
    assert res.outcome == "success", res.info
    _, room_off = _episode("weaving", 3091525510702628753, "refined-ipopt", merge_room=0.0)
    assert room_off.outcome == "success", room_off.info


@pytest.mark.filterwarnings("ignore::UserWarning")
def test_refined_ego_past_the_lane_end_does_not_strike_the_barrier():
    # Refined-ipopt, dense_slow seed 1, episode 541 (the continuation test above).
    _, res = _episode("dense_slow", 2141708912193189214, "refined-ipopt")
    assert res.outcome == "success", res.info


def test_a_stop_with_numerical_noise_in_the_state_does_not_move_sideways():
    """Refined-ipopt, noise seed 0, episode 950: the NLP's end state at rest had
    vx = -9e-9, vy = -4e-10 m/s, so the ego did not count as at rest and the settle of
    its 2.5 cm lateral offset moved it sideways at a standstill (infeasible motion)."""
    cfg = LFGCConfig()
    road = MergeRoad(lane_width=3.7, n_main_lanes=2, accel_lane_end=370.0)
    ego = np.array([365.2157887689666, 0.02533841355724485, -9.173379357074197e-09,
                    -4.4332229104058266e-10, 9.978268773944993e-09, 5.061143439568808e-10,
                    -1.0, 0.0])
    fine = build_ego_library(ego, cfg.library, road, dt=cfg.library.dt_fine)
    stop = 0  # lane keeping, profile 0: braking from rest = standing still
    dx = np.diff(fine.x[0, stop])
    dy = np.diff(fine.y[0, stop])
    assert np.all(np.abs(dx) < 1e-6)
    assert np.all(np.abs(dy) < 1e-6)  # before: 0.025 -> 0 m in 2 s at rest


@pytest.mark.filterwarnings("ignore::UserWarning")
def test_past_the_marking_the_ego_does_not_turn_back_for_comfort():
    """Sampled, weaving seed 1, episode 575: in a lane change with its centre past the
    marking, the s-zone term of a car behind made "abort" the best candidate; the ego
    turned back into the acceleration lane and stopped at the wall (the old classifier
    counted the brief merge as a success)."""
    sc, res = _episode("weaving", 8851499537974741642, "lfgc")
    assert res.outcome == "success", res.info
    boundary = sc.road.merge_boundary_y

    def turned_back(r) -> bool:  # the centre crossed the marking, then came back
        y = r.ego[:, 1]
        past = np.flatnonzero(y > boundary)
        return bool(past.size and (y[past[0]:] < boundary).any())

    assert not turned_back(res)
    _, old = _episode("weaving", 8851499537974741642, "lfgc", abort_past_marking=True)
    assert turned_back(old)
    # Since session 7 the waiting ego keeps room before the end (merge_room) and merges
    # again 10 s later; without that room the turn back ended at the wall.
    assert old.outcome == "success" and old.merge_time > res.merge_time + 5.0
    _, old0 = _episode("weaving", 8851499537974741642, "lfgc", abort_past_marking=True,
                       merge_room=0.0)
    assert turned_back(old0) and old0.outcome == "fail_to_merge"
    assert old0.info["merged_at"] is None  # its brief merge did not hold


@pytest.mark.filterwarnings("ignore::UserWarning")
def test_the_fallback_never_picks_a_motion_the_car_cannot_drive():
    """Sampled, weaving seed 0, episode 216: stuck at a crawl between standing cars near
    the lane end, the fallback ranked a sideways "continue" (no predicted contact) above
    every drivable plan, and the simulator judged the motion infeasible. Drivability now
    comes first among the fallback's keys."""
    _, res = _episode("weaving", 8326615764586587804, "lfgc")
    assert res.outcome not in ("infeasible_motion", "collision", "road_departure"), res.info


# ---------------------------------------------------------------- a hard braker may swerve
def test_swerve_hypothesis_by_hand():
    """A car braking at 6 m/s^2 in the target lane (y = 3.7 m) is also predicted braking
    the same way at the acceleration lane's centre (y = 0), heading 0; a car in the
    acceleration lane (lane 0) has no lane beside it towards the ramp, and an
    environment car in lane 2 gets lane 1's centre."""
    W = 3.7
    road = MergeRoad()
    obs = Observation(time=0.0, ego=np.array([0.0, 0.0, 20.0, 0.0, 0.0, 0.0, -1.0, 0.0]),
                      interacting=np.array([[20.0, W, 15.0], [-30.0, 0.2, 18.0]]),
                      interacting_ids=(1, 2), interacting_heading=np.array([-0.05, 0.0]),
                      interacting_accel=np.array([-6.0, -7.0]),
                      environment=np.array([[50.0, 2 * W, 25.0, 0.0]]),
                      environment_accel=np.array([-2.0]))
    plain = braking_hypotheses(obs, 4.5, environment_threshold=1.0)
    assert plain.which == ("interacting", "interacting", "environment")
    hyp = braking_hypotheses(obs, 4.5, environment_threshold=1.0, swerve_road=road)
    np.testing.assert_allclose(hyp.rows, [[20.0, W, 15.0, -0.05], [-30.0, 0.2, 18.0, 0.0],
                                          [20.0, 0.0, 15.0, 0.0], [50.0, 2 * W, 25.0, 0.0],
                                          [50.0, W, 25.0, 0.0]])
    np.testing.assert_allclose(hyp.accel, [-6.0, -7.0, -6.0, -2.0, -2.0])
    assert hyp.which == ("interacting", "interacting", "interacting", "environment",
                         "environment")
    np.testing.assert_array_equal(hyp.index, [0, 1, 0, 0, 0])


@pytest.mark.filterwarnings("ignore::UserWarning")
def test_weaving_273_no_abort_that_begins_past_the_marking():
    """Sampled, weaving seed 0, episode 273 (open in session 5): at y = 1.0 m the ego chose
    abort@1, an abort that began 1 s later at y = 3.1 m, i.e. a turn back into the
    acceleration lane from nearly merged; it then passed a target-lane car that had
    braked from 25 to 13 m/s on the acceleration-lane side, and the car cut into that
    lane and hit it. Such an abort is now treated like one chosen past the marking
    (``SampledLFGC._choosable``): the ego merges. With aborts allowed past the marking
    (``abort_past_marking``, both rules off) the collision comes back. The swerve
    hypothesis (``braking_swerve``) also fixes it, but is off (docs/campaigns.md)."""
    _, res = _episode("weaving", 9069810847293981741, "lfgc")
    assert res.outcome == "success", res.info
    _, old = _episode("weaving", 9069810847293981741, "lfgc", abort_past_marking=True)
    assert old.outcome == "collision" and old.info["collided_with"] == [1]
    _, swerve = _episode("weaving", 9069810847293981741, "lfgc", abort_past_marking=True,
                         braking_swerve=True)
    assert swerve.outcome != "collision"


# ---------------------------------------------------------------- terminal merge readiness
def _end_state(x, v, lane, elapsed):
    return np.array([x, lane * 3.7, v, 0.0, 0.0, 0.0, elapsed, float(lane)])


def test_terminal_readiness_environment_by_hand():
    """c-zones 8 x 2.5 m (half 4, 1.25). Ego candidates end at x = 100 m, 20 m/s. A car
    observed in the target lane at 20 m/s is at x0 + 80 m at t = N dT = 4 s."""
    from lfgc_opt.controller import lane_change_completable

    cfg, road = LFGCConfig(), MergeRoad()
    ends = np.array([_end_state(100.0, 20.0, 0, -1.0),   # waiting in the acceleration lane
                     _end_state(100.0, 20.0, 0, 1.0),    # 2 s of its lane change left
                     _end_state(100.0, 20.0, 0, 2.0),    # 1 s left
                     _end_state(100.0, 20.0, 1, -1.0)])  # merged: always ready

    def ready(x0, v):
        obs = Observation(time=0.0, ego=ends[0], environment=np.array([[x0, 3.7, v, 0.0]]))
        return lane_change_completable(ends, obs, np.zeros((0, 2)), np.zeros((0, 2, 4, 5, 2)),
                                       np.zeros(0), cfg, road).tolist()

    # At 105 m (|dx| = 5 < 8) beside every candidate that has not merged; at 90 m clear.
    assert ready(25.0, 20.0) == [False, False, False, True]
    assert ready(10.0, 20.0) == [True, True, True, True]
    # At 115 m and 15 m/s: dx = 15 - 5 tau < 8 from tau = 1.4 s, so it blocks only the
    # lane change with 2 s left (sampled at 1.5 s), not the one with 1 s left.
    assert ready(115.0 - 60.0, 15.0) == [True, False, True, True]
    # A car in lane 2 is never in the way of a merge into lane 1.
    obs = Observation(time=0.0, ego=ends[0], environment=np.array([[25.0, 7.4, 20.0, 0.0]]))
    assert lane_change_completable(ends, obs, np.zeros((0, 2)), np.zeros((0, 2, 4, 5, 2)),
                                   np.zeros(0), cfg, road).all()


def test_terminal_readiness_counts_the_roles_above_epsilon_over_m():
    """One interacting vehicle predicted (per candidate) at x = 104 m under the leader
    role and 80 m under the follower role at t = 4 s, both at 20 m/s, in the target lane:
    the leader prediction blocks the waiting candidate only while P(leader) > eps / m."""
    from lfgc_opt.controller import lane_change_completable

    cfg, road = LFGCConfig(), MergeRoad()
    ends = np.array([_end_state(100.0, 20.0, 0, -1.0)])
    preds = np.zeros((1, 2, 1, 5, 2))
    preds[0, 0, 0, -1] = (104.0, 20.0)
    preds[0, 1, 0, -1] = (80.0, 20.0)
    obs = Observation(time=0.0, ego=ends[0], interacting=np.array([[0.0, 3.7, 20.0]]),
                      interacting_ids=(1,))
    for p_leader, expect in ((0.5, False), (0.11, False), (0.09, True)):
        beliefs = np.array([[p_leader, 1.0 - p_leader]])
        got = lane_change_completable(ends, obs, beliefs, preds, np.array([3.7]), cfg, road)
        assert bool(got[0]) is expect, p_leader


def test_terminal_readiness_lane_change_part_only():
    """``waiting=False`` (``terminal_waiting`` off) tests only the lane changes under way
    at the end of the horizon: the waiting candidate beside the car passes."""
    from lfgc_opt.controller import lane_change_completable

    cfg, road = LFGCConfig(), MergeRoad()
    ends = np.array([_end_state(100.0, 20.0, 0, -1.0), _end_state(100.0, 20.0, 0, 1.0)])
    obs = Observation(time=0.0, ego=ends[0], environment=np.array([[25.0, 3.7, 20.0, 0.0]]))
    got = lane_change_completable(ends, obs, np.zeros((0, 2)), np.zeros((0, 2, 2, 5, 2)),
                                  np.zeros(0), cfg, road, waiting=False)
    assert got.tolist() == [True, False]


# ---------------------------------------------------------------- aborts from the target lane
def _mid_change(y, vy, elapsed, v=25.0):
    return np.array([0.0, y, v, vy, 0.0, 0.0, elapsed, 0.0])


def test_late_aborts_by_hand():
    """``SampledLFGC.late_aborts``: abort@j is "late" when the ego's centre at t = j dT is
    at least the footprint's half width (1.0 m) past the marking (1.85 m), i.e. y >= 2.85.
    From y = 2.11 m (1.6 s into the 3 s lane change, vy = 2.38 m/s) the continuation
    (the quintic to rest at 3.7 m in the remaining 1.4 s) is at 3.644 m at t = 1 s: abort@1
    and later are late, abort@0 (begins now, footprint over the marking) is not. From
    y = 0.78 m (1.0 s in, vy = 1.83) it is at 2.812 m at t = 1 s, 4 cm short: only abort@2
    and abort@3 are late. Outside a lane change nothing is."""
    from lfgc_opt.controller import SampledLFGC, lateral_plan_names
    from lfgc_opt.policies import ExactGamePolicy

    cfg, road = LFGCConfig(), MergeRoad()
    ctrl = SampledLFGC(cfg, road, ExactGamePolicy(cfg, road))
    for ego, late_slots in ((_mid_change(2.11, 2.38, 1.6), {"abort@1", "abort@2", "abort@3"}),
                            (_mid_change(0.78, 1.83, 1.0), {"abort@2", "abort@3"})):
        y1 = eval_quintic(solve_quintic(ego[[1, 3, 5]], [3.7, 0.0, 0.0], 3.0 - ego[6]), 1.0)[0]
        lib = build_ego_library(ego, cfg.library, road)
        assert lib.y[0, 0, 1] == pytest.approx(y1, abs=1e-9)
        names = lateral_plan_names(ego, cfg, road)
        late = ctrl.late_aborts(ego, lib)
        got = {names[k // lib.n_profiles] for k in np.flatnonzero(late)}
        assert got == late_slots
        # every profile of a late slot, and the same answer on the 0.1 s grid
        assert late.sum() == lib.n_profiles * len(late_slots)
        fine = build_ego_library(ego, cfg.library, road, dt=cfg.library.dt_fine)
        np.testing.assert_array_equal(ctrl.late_aborts(ego, fine), late)
    assert float(eval_quintic(solve_quintic([2.11, 2.38, 0.0], [3.7, 0.0, 0.0], 1.4), 1.0)[0]) \
        == pytest.approx(3.644, abs=5e-4)
    keeping = np.array([0.0, 3.6, 25.0, 0.0, 0.0, 0.0, -1.0, 0.0])
    assert not ctrl.late_aborts(keeping, build_ego_library(keeping, cfg.library, road)).any()


def _scores_mid_change(ego, allow: bool):
    from lfgc_opt.controller import SampledLFGC
    from lfgc_opt.policies import ExactGamePolicy

    cfg, road = LFGCConfig(), MergeRoad()
    cfg = replace(cfg, controller=replace(cfg.controller, abort_from_target_lane=allow))
    ctrl = SampledLFGC(cfg, road, ExactGamePolicy(cfg, road))
    fine = build_ego_library(ego, cfg.library, road, dt=cfg.library.dt_fine)
    lib = fine.precompute("heading", "speed").subsample(cfg.library.substeps)
    obs = Observation(time=0.0, ego=ego)
    return ctrl, ctrl._score(obs, np.zeros((0, 2)), lib, fine)


def test_late_aborts_are_the_last_resort_when_off():
    """``abort_from_target_lane`` off: with every continuation infeasible (as behind the
    car braking hard in weaving seed 1, episode 899) the step chooses among the aborts
    that begin with the footprint still over the marking (abort@0 from y = 2.11 m); only
    if nothing else is feasible a late abort (the stop at a crawl). On: any feasible
    abort, late ones included."""
    from lfgc_opt.controller import lateral_plan_names

    ego = _mid_change(2.11, 2.38, 1.6)
    names = lateral_plan_names(ego, LFGCConfig(), MergeRoad())
    chosen = {}
    for allow in (True, False):
        ctrl, sc = _scores_mid_change(ego, allow)
        slot = sc.vi // sc.lib.n_profiles
        late = ctrl.late_aborts(ego, sc.lib)[sc.vi]
        assert (sc.feasible & (slot == 0)).any() and (sc.feasible & late).any()
        sc.feasible = sc.feasible & (slot != 0)  # every continuation infeasible
        chosen[allow] = {names[k] for k in slot[ctrl._choosable(sc, ego)]}
        sc.feasible = sc.feasible & late  # only late aborts feasible: still chosen
        assert ctrl._choosable(sc, ego).any() and (ctrl._choosable(sc, ego) <= late).all()
    assert chosen[True] == {"abort@0", "abort@1"}
    assert chosen[False] == {"abort@0"}


def test_abort_from_target_lane_flag_must_be_a_bool():
    assert LFGCConfig().controller.abort_from_target_lane
    with pytest.raises(LFGCInputError,
                       match="ControllerConfig.abort_from_target_lane must be True or False"):
        replace(LFGCConfig().controller, abort_from_target_lane=1)


def _optimised_episode(family: str, scenario_seed: int, duration: float | None = None,
                       **opt):
    """One episode of the optimised variant (``OptimisedConfig(**opt)``) on a scenario
    of a stress family, exact game drivers, as in a campaign (``nlp_time_budget`` 10)."""
    from lfgc_opt.experiments.campaign_episode import get_policy
    from lfgc_opt.refine.optimised import OptimisedConfig
    from lfgc_opt.registry import make_controller
    from lfgc_opt.sim.generator import ScenarioRanges, generate_scenario
    from lfgc_opt.sim.simulator import run_episode

    cfg = LFGCConfig()
    sc = generate_scenario(scenario_seed, ScenarioRanges.preset(family), cfg=cfg)
    if duration is not None:
        sc = replace(sc, duration=duration)
    ctrl = make_controller("optimised", cfg, sc.road, get_policy("auto", cfg, sc.road),
                           nlp_time_budget=10.0, opt_cfg=OptimisedConfig(**opt))
    return run_episode(sc, ctrl, cfg, driver_policy=get_policy("exact", cfg, sc.road))


@pytest.mark.filterwarnings("ignore::UserWarning")
def test_weaving_899_optimised_no_abort_from_the_target_lane():
    """Optimised, weaving seed 1, episode 899 (session 11's one collision): at t = 2.6 s
    every continuation is infeasible behind a car braking hard ahead and the sampled step
    escaped with abort@1, which began at y = 3.64 m; the next plan turned the ego back down
    beside that car as it cut into the acceleration lane. Without late aborts (the
    variant's default) it merges; with them (``abort_from_target_lane=None`` keeps the
    configuration's True) it collides again."""
    out = {late: _optimised_episode("weaving", 3114917206348465193,
                                    abort_from_target_lane=late) for late in (False, None)}
    assert out[False].outcome == "success", out[False].info
    assert out[None].outcome == "collision"


@pytest.mark.filterwarnings("ignore::UserWarning")
def test_dense_slow_969_optimised_a_stay_plan_does_not_outbid_a_sampled_merge():
    """Optimised, dense_slow seed 1, episode 969 (scenario seed 6340231259906456643;
    fail to merge in session 12, the sampled controller merges). From t = 2 s the sampled
    step takes ``change@2`` (a merge behind the three target-lane cars, -39.1), its merge
    NLP re-scores at -210 and is rejected, and the NLP "stay" plan (-48.9) won within
    ``max_loss`` = 10 step after step (-46 to -49 against -37.7 to -39.1 until t = 7 s)
    until the ego stopped at the lane end. With ``OptimisedConfig.merge_over_stay`` (an
    option, off by default: it made dense_slow seed 0 worse, 11 fail to merge against
    9) the stay plan gets no margin against a sampled plan that merges: the ego
    merges at 7.1 s. Without it, it has not merged by 10 s (the full 40 s episode ends in
    fail to merge). Run for 10 s to keep the test short."""
    out = {on: _optimised_episode("dense_slow", 6340231259906456643, duration=10.0,
                                  merge_over_stay=on) for on in (True, False)}
    assert out[True].outcome == "success", out[True].info
    assert out[True].merge_time == pytest.approx(7.1)
    assert out[False].outcome == "fail_to_merge"


@pytest.mark.filterwarnings("ignore::UserWarning")
def test_weaving_100_optimised_late_abort_stays_the_stop_at_a_crawl():
    """Optimised, weaving seed 0, episode 100: at t = 21.5 s the ego crawls (2 m/s) mid
    lane change at y = 3.39 m and nothing is feasible; the fallback's abort (tied to the
    travelled distance) stops it there. With the late aborts excluded outright instead
    of last, the fallback continued the lane change sideways at 1.2 m/s (infeasible
    motion); with the rule the episode ends as before (success, no physics failure)."""
    res = _optimised_episode("weaving", 4365363327859400582)
    assert res.outcome == "success", res.info
