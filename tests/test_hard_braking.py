"""Vehicles that brake harder than the game can explain (ControllerConfig.hard_braking).

The leader-follower game predicts each interacting vehicle within the library's actions
(-4 .. +2 m/s^2); on the weaving stress family target-lane cars braked at 8 m/s^2 in
front of the merging ego and were rear-ended (issue 10). The controller now also
predicts every vehicle measured braking harder than 4.5 m/s^2 to keep braking to a stop,
as a hard constraint, and the simulator re-plans at the next 0.1 s step when one starts.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from lfgc_opt.config import LFGCConfig
from lfgc_opt.controller import (
    Observation,
    SampledLFGC,
    braking_hypotheses,
    predict_environment,
)
from lfgc_opt.road import MergeRoad
from lfgc_opt.trajectories import initial_ego_state

W = 3.7


def test_braking_prediction_by_hand():
    # 20 m/s at -8 m/s^2 stops after 2.5 s, 25 m on: x(1) = 20 - 4, x(2) = 40 - 16.
    x, y, psi = predict_environment(np.array([[0.0, W, 20.0, 0.0]]), [0.0, 1.0, 2.0, 3.0, 4.0],
                                    MergeRoad(), accel=[-8.0])
    np.testing.assert_allclose(x[0], [0.0, 16.0, 24.0, 25.0, 25.0])
    np.testing.assert_allclose(y[0], W)
    # No acceleration, or a positive one (a braking hypothesis only), is constant speed.
    for accel in (None, [0.0], [3.0]):
        x, _, _ = predict_environment(np.array([[5.0, W, 20.0, 0.0]]), [0.0, 2.0],
                                      MergeRoad(), accel=accel)
        np.testing.assert_allclose(x[0], [5.0, 45.0])


def test_hypotheses_are_the_hard_brakers_only():
    obs = Observation(time=0.0, ego=initial_ego_state(0.0, 0.0, 20.0),
                      interacting=np.array([[10.0, W, 20.0], [-20.0, W, 20.0]]),
                      interacting_ids=(1, 2), interacting_accel=np.array([-5.0, -4.0]),
                      interacting_size=np.array([[4.5, 1.8], [12.0, 2.5]]),
                      environment=np.array([[60.0, 2 * W, 25.0, 0.0]]),
                      environment_accel=np.array([-9.0]))
    hyp = braking_hypotheses(obs, 4.5)
    np.testing.assert_allclose(hyp.rows, [[10.0, W, 20.0, 0.0], [60.0, 2 * W, 25.0, 0.0]])
    np.testing.assert_allclose(hyp.accel, [-5.0, -9.0])
    assert hyp.which == ("interacting", "environment")
    boxes = hyp.boxes(obs, (1.0, 0.5))
    np.testing.assert_allclose(boxes[0], [2.75, 1.15])  # (4.5 + 1) / 2, (1.8 + 0.5) / 2
    assert np.isnan(boxes[1]).all()  # no size given: the configured footprint
    assert len(braking_hypotheses(obs, None).rows) == 0
    assert len(braking_hypotheses(obs, 10.0).rows) == 0
    assert len(braking_hypotheses(replace(obs, interacting_accel=None,
                                          environment_accel=None), 4.5).rows) == 0


def _merged_ego_behind_a_braking_car(gap: float, accel):
    """Ego merged (lane 1) at 22 m/s; a car ``gap`` m ahead (centres) at 22 m/s measured
    at ``accel``; the road far from the lane end."""
    cfg = LFGCConfig()
    road = MergeRoad(accel_lane_end=2000.0)
    ctrl = SampledLFGC(cfg, road)
    obs = Observation(time=0.0, ego=initial_ego_state(100.0, W, 22.0, lane=1),
                      environment=np.array([[100.0 + gap, W, 22.0, 0.0]]),
                      environment_accel=None if accel is None else np.array([accel]))
    return cfg, road, ctrl, obs


def test_an_avoidable_hard_brake_ahead_gets_an_emergency_stop():
    # The car ahead (25 m, centres) brakes at 8 m/s^2: it stops 25 + 22^2/16 = 55.25 m
    # ahead. The library's -4 m/s^2 stops the ego after 60.5 m (contact); the emergency
    # level -6 after 40.3 m (clear): a feasible emergency plan, not a fallback.
    _, _, ctrl, obs = _merged_ego_behind_a_braking_car(25.0, -8.0)
    plan = ctrl.step(obs)
    d = plan.diagnostics
    assert not d.fallback and d.info.get("emergency")
    assert plan.first_control[0] == pytest.approx(-6.0)
    x = plan.trajectory["x"]
    lead, _, _ = predict_environment(obs.environment, plan.trajectory["t"], MergeRoad(),
                                     accel=[-8.0])
    assert np.all(lead[0] - x > 4.0)  # at least a car length between the centres
    # Without the measured acceleration the car is predicted at constant speed and the
    # controller keeps going (what rear-ended the braking cars of the weaving family).
    _, _, ctrl, obs = _merged_ego_behind_a_braking_car(25.0, None)
    assert ctrl.step(obs).first_control[0] > -4.0


def test_an_unavoidable_contact_is_postponed_by_the_hardest_braking():
    # 12 m behind a car braking at 8 m/s^2 even the emergency stop (40.3 m vs the car's
    # stop at 12 + 30.25 m) touches it: fallback, and the latest first contact -- the
    # hardest braking -- wins over the objective (which would keep speed).
    _, _, ctrl, obs = _merged_ego_behind_a_braking_car(12.0, -8.0)
    plan = ctrl.step(obs)
    assert plan.diagnostics.fallback
    assert plan.first_control[0] == pytest.approx(-6.0)


def test_mild_braking_changes_nothing():
    # -3 m/s^2 is within the game's actions: no hypothesis, the same plan as unmeasured.
    _, _, ctrl, obs = _merged_ego_behind_a_braking_car(40.0, -3.0)
    a = ctrl.step(obs)
    _, _, ctrl, obs = _merged_ego_behind_a_braking_car(40.0, None)
    b = ctrl.step(obs)
    assert a.diagnostics.chosen == b.diagnostics.chosen
    np.testing.assert_array_equal(a.diagnostics.objective, b.diagnostics.objective)


def _weaving_869(**controller):
    """Weaving campaign seed 0, episode 869: target-lane car 1 brakes from 28 to 6 m/s
    at 8 m/s^2 (its IDM reacts to a slow car it is changing lanes behind) just ahead
    of the merging ego; it was rear-ended before."""
    from lfgc_opt.experiments.campaign_episode import get_policy
    from lfgc_opt.sim.generator import ScenarioRanges, generate_scenario
    from lfgc_opt.sim.simulator import run_episode

    cfg = LFGCConfig()
    cfg = replace(cfg, controller=replace(cfg.controller, **controller))
    sc = generate_scenario(1363609836517818291, ScenarioRanges.preset("weaving"), cfg=cfg)
    ctrl = SampledLFGC(cfg, sc.road, get_policy("auto", cfg, sc.road))
    return run_episode(sc, ctrl, cfg, driver_policy=get_policy("exact", cfg, sc.road),
                       keep_diagnostics=True)


def test_weaving_rear_end_is_avoided_with_off_cycle_replanning():
    res = _weaving_869()
    assert res.outcome == "success", res.info
    assert res.info["off_cycle_replans"] >= 1
    times = np.array([d.time for d in res.diagnostics])
    off = np.abs(times - np.round(times)) > 1e-6
    assert off.any()  # re-planned between the 1 s control instants
    # The schedule restarts at an off-cycle plan: the next one follows 1 s later.
    i = int(np.flatnonzero(off)[0])
    if i + 1 < len(times) and not (np.abs(times[i + 1] - times[i] - 1.0) < 1e-6):
        assert times[i + 1] - times[i] < 1.0  # or another off-cycle plan came earlier


def test_without_the_braking_hypothesis_the_weaving_car_is_rear_ended():
    # The regression this guards against: the pre-fix controller on the same episode.
    res = _weaving_869(hard_braking=None)
    assert res.outcome == "collision" and res.info["collided_with"] == [1]
    assert res.info["off_cycle_replans"] == 0


def test_stopped_behind_a_standing_car_the_fallback_does_not_drive_into_it():
    """Weaving seed 0, episode 158 (issue 10): the ego stopped just behind a car standing
    at the lane end; with their 8 m c-zones touching for every candidate, every candidate
    "collided" and the objective (speed) chose +2 m/s^2 into the car. The fallback now
    ranks physical (footprint) contact first: the ego stays put. Here 7 m between the
    centres: c-zones overlap (7 < 8), footprints do not (7 > 5)."""
    from lfgc_opt.reward import boxes_overlap

    cfg = LFGCConfig()
    road = MergeRoad(accel_lane_end=320.0)
    ctrl = SampledLFGC(cfg, road)
    # Target lane: a wall of cars alongside (no merge possible), the car ahead at rest.
    obs = Observation(time=0.0, ego=initial_ego_state(300.86, 0.0, 0.0),
                      interacting=np.array([[300.86, W, 0.0]]), interacting_ids=(1,),
                      environment=np.array([[307.86, 0.0, 0.0, 0.0]]))
    plan = ctrl.step(obs)
    assert plan.diagnostics.fallback
    assert plan.first_control[0] <= 0.0
    tr = plan.trajectory
    g = cfg.geometry
    touch = boxes_overlap(tr["x"], tr["y"], tr["psi"], g.footprint_half,
                          np.full_like(tr["x"], 307.86), np.zeros_like(tr["x"]),
                          np.zeros_like(tr["x"]), g.footprint_half)
    assert not np.any(touch)


def test_car_following_cap_on_the_predictions_by_hand():
    """PredictionConfig.car_following (off by default): an interacting car 15 m behind a
    car standing in its lane (bumper gap 10 m) at 20 m/s. The guard of the simulated game
    drivers (IDM, T = 0.5 s, s0 = 2 m, no desired speed): s* = 2 + 20 * 0.5 + 20 * 20 /
    (2 sqrt(4 * 3)) = 69.7 m, (s*/10)^2 = 48.6, so 4 (1 - 48.6) -> clipped to -8 m/s^2:
    both roles are predicted braking at -8 m/s^2 in the first period."""
    from lfgc_opt.config import PredictionConfig
    from lfgc_opt.dynamics import longitudinal_step

    base = LFGCConfig()
    cfg = replace(base, prediction=PredictionConfig(car_following=True))
    road = MergeRoad(accel_lane_end=2000.0)
    obs = Observation(time=0.0, ego=initial_ego_state(-60.0, 0.0, 20.0),
                      interacting=np.array([[0.0, W, 20.0]]), interacting_ids=(1,),
                      environment=np.array([[15.0, W, 0.0, 0.0]]))
    ctrl = SampledLFGC(cfg, road)
    ahead = ctrl.vehicles_ahead(obs)
    np.testing.assert_allclose([a[0] for a in ahead], [15.0, 0.0, 5.0])  # x, v, half lengths
    lib = ctrl.cfg.library
    ego = np.repeat(obs.ego[None, None, :], lib.N + 1, axis=1)
    capped = ctrl.predict_interacting(ego, obs.interacting, None, ahead)
    free = SampledLFGC(base, road).predict_interacting(ego, obs.interacting)
    x1, v1 = longitudinal_step(0.0, 20.0, -8.0, lib.dT, *lib.highway_v_limits)
    np.testing.assert_allclose(capped[0, :, 0, 1], [[x1, v1], [x1, v1]])
    assert np.all(free[0, :, 0, 1, 1] > v1)  # the game alone does not brake that hard
    assert SampledLFGC(base, road).vehicles_ahead(obs) is None  # off by default


def test_fallback_prefers_a_drivable_plan_over_a_sideways_crawl():
    """Weaving seed 0, episode 851 (issue 10): braking to a crawl while still sliding
    back towards the lane centre after an abort, the fallback took a plan whose course
    exceeded psi_max at 2 m/s (`infeasible_motion`). Drivability now ranks right after
    physical contact in the fallback: the episode ends without infeasible motion or
    contact (it stops before the lane end)."""
    from lfgc_opt.experiments.campaign_episode import get_policy
    from lfgc_opt.sim.generator import ScenarioRanges, generate_scenario
    from lfgc_opt.sim.simulator import run_episode

    cfg = LFGCConfig()
    sc = generate_scenario(5378821509967880041, ScenarioRanges.preset("weaving"), cfg=cfg)
    ctrl = SampledLFGC(cfg, sc.road, get_policy("auto", cfg, sc.road))
    res = run_episode(sc, ctrl, cfg, driver_policy=get_policy("exact", cfg, sc.road))
    assert res.outcome not in ("infeasible_motion", "collision", "road_departure"), res.info


def test_lane_end_braking_hypothesis_by_hand():
    """ControllerConfig.lane_end_braking (off by default): a car in the acceleration lane
    7.5 m before its resting point (end 200 m, half length 2.5 m, centre at 190 m) at
    10 m/s gets a = -10^2 / (2 * 7.5) = -6.667 m/s^2; one in the target lane gets none."""
    road = MergeRoad(accel_lane_end=200.0)
    obs = Observation(time=0.0, ego=initial_ego_state(100.0, 0.0, 20.0),
                      environment=np.array([[190.0, 0.0, 10.0, 0.0], [190.0, W, 10.0, 0.0]]))
    hyp = braking_hypotheses(obs, 4.5, road, 2.5)
    np.testing.assert_allclose(hyp.rows, [[190.0, 0.0, 10.0, 0.0]])
    np.testing.assert_allclose(hyp.accel, [-100.0 / 15.0])
    x, _, _ = predict_environment(hyp.rows, [0.0, 1.5, 3.0], road, half_length=[2.5],
                                  accel=hyp.accel)
    np.testing.assert_allclose(x[0], [190.0, 197.5, 197.5])  # stops at the resting point
    assert len(braking_hypotheses(obs, 4.5).rows) == 0  # without the road: none
    assert not LFGCConfig().controller.lane_end_braking


def test_cut_in_hypothesis_for_cars_ahead_in_the_acceleration_lane():
    """ControllerConfig.cut_in: a car ahead of the ego in the acceleration lane, not moving
    sideways, is also predicted changing into the target lane at the given lateral speed
    (heading asin(v_lat / v)), reaching its centre after 3.7 m / 1 m/s = 3.7 s; cars
    behind the ego, in the target lane or already changing lanes get none."""
    road = MergeRoad()
    env = np.array([[40.0, 0.0, 10.0, 0.0],     # ahead in lane 0: a hypothesis
                    [-30.0, 0.0, 25.0, 0.0],    # behind the ego: none
                    [50.0, W, 20.0, 0.0],       # in the target lane: none
                    [70.0, 0.3, 12.0, 0.1],     # already changing lanes: predicted as such
                    [80.0, 0.0, 12.0, 0.02]])   # heading noise (0.24 m/s sideways): held,
    #                                             so it gets one too
    obs = Observation(time=0.0, ego=initial_ego_state(0.0, 0.0, 20.0),
                      interacting=np.zeros((0, 3)), interacting_ids=(), environment=env,
                      environment_size=np.array([[4.5, 1.8]] * 5))
    assert len(braking_hypotheses(obs, None).rows) == 0  # off by default
    thr = LFGCConfig().prediction.lateral_speed_threshold
    assert 12.0 * np.sin(0.02) <= thr < 12.0 * np.sin(0.1)
    hyp = braking_hypotheses(obs, None, cut_in=(road, 1.0, thr))
    assert hyp.which == ("environment",) * 2 and hyp.index.tolist() == [0, 4]
    np.testing.assert_allclose(hyp.rows, [[40.0, 0.0, 10.0, np.arcsin(0.1)],
                                          [80.0, 0.0, 12.0, np.arcsin(1.0 / 12.0)]])
    np.testing.assert_allclose(hyp.accel, [0.0, 0.0])
    np.testing.assert_allclose(hyp.boxes(obs, (0.0, 0.0)), [[2.25, 0.9]] * 2)
    t = np.array([0.0, 1.0, 3.7, 4.0])
    x, y, _ = predict_environment(hyp.rows[:1], t, road, accel=hyp.accel[:1])
    np.testing.assert_allclose(y[0], [0.0, 1.0, W, W], atol=1e-9)
    np.testing.assert_allclose(x[0], 40.0 + 10.0 * np.cos(np.arcsin(0.1)) * t)


def test_hold_speed_hypothesis_for_interacting_cars_ahead_in_a_main_lane():
    """ControllerConfig.hold_speed_ahead: an interacting car ahead of the ego's centre in a
    main lane is also predicted at its measured speed and heading (acceleration 0, a
    hard constraint); cars behind the ego or in the acceleration lane get none."""
    road = MergeRoad()
    inter = np.array([[12.0, W, 11.0],    # ahead in the target lane: a hypothesis
                      [-15.0, W, 13.0],   # behind the ego: none
                      [30.0, 0.0, 9.0],   # ahead in the acceleration lane: none
                      [40.0, 2.0, 14.0]])  # ahead, its centre past the marking: one
    obs = Observation(time=0.0, ego=initial_ego_state(0.0, W, 14.0, lane=1),
                      interacting=inter, interacting_ids=(1, 2, 3, 4),
                      interacting_heading=np.array([0.0, 0.0, 0.0, 0.05]))
    assert len(braking_hypotheses(obs, None).rows) == 0  # off by default
    assert not LFGCConfig().controller.hold_speed_ahead
    hyp = braking_hypotheses(obs, None, hold_ahead=road)
    assert hyp.which == ("interacting",) * 2 and hyp.index.tolist() == [0, 3]
    np.testing.assert_allclose(hyp.rows, [[12.0, W, 11.0, 0.0], [40.0, 2.0, 14.0, 0.05]])
    np.testing.assert_allclose(hyp.accel, [0.0, 0.0])
    x, _, _ = predict_environment(hyp.rows[:1], [0.0, 1.0, 4.0], road, accel=hyp.accel[:1])
    np.testing.assert_allclose(x[0], [12.0, 23.0, 56.0])  # 11 m/s held


def test_hold_speed_flag_must_be_a_bool():
    from lfgc_opt.validation import LFGCInputError

    with pytest.raises(LFGCInputError,
                       match="ControllerConfig.hold_speed_ahead must be True or False"):
        replace(LFGCConfig().controller, hold_speed_ahead="yes")


def test_hold_speed_hypothesis_forbids_closing_on_the_car_ahead():
    """The merged ego at 14 m/s, 18 m behind an interacting car at 11 m/s believed a leader
    (the shape of the collision of the optimised variant with the terminal condition,
    dense_slow seed 0, episode 787: the car held 11 m/s). The game's leader accelerates
    towards the speed limit, so plans that close on the car are feasible; with the
    hypothesis no feasible plan's c-zone reaches the car's c-zone held at 11 m/s at any
    0.1 s sample, and fewer plans are feasible."""
    from lfgc_opt.policies import ExactGamePolicy
    from lfgc_opt.trajectories import build_ego_library

    road = MergeRoad()
    obs = Observation(time=0.0, ego=initial_ego_state(0.0, W, 14.0, lane=1),
                      interacting=np.array([[18.0, W, 11.0]]), interacting_ids=(1,))
    closest = {}
    for hold in (False, True):
        cfg = LFGCConfig()
        cfg = replace(cfg, controller=replace(cfg.controller, hold_speed_ahead=hold),
                      estimator=replace(cfg.estimator, prior_leader=1.0))
        d = SampledLFGC(cfg, road, ExactGamePolicy(cfg, road)).step(obs).diagnostics
        assert not d.fallback and d.beliefs[1] > 0.99
        fine = build_ego_library(obs.ego, cfg.library, road, dt=cfg.library.dt_fine)
        x_car = 18.0 + 11.0 * fine.times
        gap = (x_car - fine.x[0])[np.asarray(d.feasible)]  # (feasible, T) centre distances
        closest[hold] = (int(np.sum(d.feasible)), float(gap.min()))
    reach = 2.0 * LFGCConfig().geometry.c_half[0]  # the two c-zones' half lengths
    assert closest[False][1] < reach  # some feasible plan closes in on the held car
    assert closest[True][1] >= reach
    assert closest[True][0] < closest[False][0]


def _plans_with_and_without_cut_in(obs):
    """(cfg, plan) of the sampled step on ``obs`` with ``cut_in`` None and 1.0 m/s."""
    from lfgc_opt.policies import ExactGamePolicy

    out = {}
    for cut_in in (None, 1.0):
        cfg = LFGCConfig()
        cfg = replace(cfg, controller=replace(cfg.controller, cut_in=cut_in))
        out[cut_in] = cfg, SampledLFGC(cfg, MergeRoad(), ExactGamePolicy(cfg, MergeRoad())
                                       ).step(obs)
    return out


def test_cut_in_hypothesis_forbids_passing_beside_the_car():
    """With the option, the ego in the target lane may not drive past a slower car 30 m
    ahead in the acceleration lane (it may cut in); without it, it may."""
    ego = initial_ego_state(0.0, W, 25.0, lane=1)
    obs = Observation(time=0.0, ego=ego, interacting=np.zeros((0, 3)), interacting_ids=(),
                      environment=np.array([[30.0, 0.0, 15.0, 0.0]]))
    feasible = {}
    for cut_in, (_, plan) in _plans_with_and_without_cut_in(obs).items():
        d = plan.diagnostics
        feasible[cut_in] = (int(d.feasible.sum()), float(plan.plan_states[-1, 2]),
                            bool(d.fallback))
    assert feasible[None][2] is False and feasible[1.0][2] is False
    assert feasible[1.0][0] < feasible[None][0]  # passing beside it is no longer allowed
    assert feasible[1.0][1] < feasible[None][1]  # the chosen plan is slower: it stays back


def test_cut_in_hypothesis_is_an_obstacle_of_the_refinement_nlp():
    """The refiner reads the same hypotheses: with ControllerConfig.cut_in the car ahead
    in the acceleration lane is one more obstacle row, moving into the target lane."""
    from lfgc_opt.refine.refiner import TrajectoryRefiner

    obs = Observation(time=0.0, ego=initial_ego_state(0.0, 0.0, 20.0),
                      interacting=np.zeros((0, 3)), interacting_ids=(),
                      environment=np.array([[40.0, 0.0, 15.0, 0.0]]))
    rows = {cut_in: TrajectoryRefiner(cfg, MergeRoad()).prepare(obs, plan).obs_y
            for cut_in, (cfg, plan) in _plans_with_and_without_cut_in(obs).items()}
    assert rows[None].shape[0] == 1 and rows[1.0].shape[0] == 2
    np.testing.assert_allclose(rows[1.0][0], 0.0)  # the car itself, held in its lane
    assert rows[1.0][1, 0] == 0.0 and rows[1.0][1, -1] == pytest.approx(W)  # the cut-in


@pytest.mark.parametrize("make, name", [
    (lambda v: replace(LFGCConfig().controller, cut_in=v), "ControllerConfig.cut_in"),
    (lambda v: __import__("lfgc_opt.refine.optimised", fromlist=["OptimisedConfig"])
     .OptimisedConfig(cut_in=v), "OptimisedConfig.cut_in"),
])
@pytest.mark.parametrize("value, message", [
    (0.0, r"must lie in \[0.05, 5.0\], got 0.0"), (9.0, r"must lie in \[0.05, 5.0\], got 9.0"),
    (float("nan"), "must be a finite number, got nan")])
def test_cut_in_speed_out_of_range_is_named(make, name, value, message):
    from lfgc_opt.validation import LFGCInputError

    with pytest.raises(LFGCInputError, match=rf"{name} {message}"):
        make(value)
