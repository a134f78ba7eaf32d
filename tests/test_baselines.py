"""Baselines: construct, run a short episode, behave as documented."""

from __future__ import annotations

import numpy as np
import pytest

from lfgc_opt.config import LFGCConfig
from lfgc_opt.controller import Observation
from lfgc_opt.experiments.baselines import ConstantVelocityPolicy, FrozenBeliefLFGC, RuleBasedMerger
from lfgc_opt.policies import ExactGamePolicy
from lfgc_opt.registry import BASELINES, CONTROLLER_NAMES, make_controller
from lfgc_opt.road import MergeRoad
from lfgc_opt.sim.scenarios import leader_follower_scenario
from lfgc_opt.sim.simulator import Scenario, VehicleSpec, run_episode
from lfgc_opt.trajectories import initial_ego_state
from lfgc_opt.validation import LFGCInputError

ROAD = MergeRoad(accel_lane_end=350.0)


def _one_vehicle(driver="follower", x=-10.0, duration=3.0, v=25.0):
    return Scenario("one", ego_x=0.0, ego_v=25.0,
                    vehicles=(VehicleSpec(1, x=x, v=v, lane=1, driver=driver),),
                    road=ROAD, duration=duration)


@pytest.mark.parametrize("name", ("sampled",) + BASELINES)
def test_make_baseline_constructs_and_runs(name, cfg):
    ctrl = make_controller(name, cfg, ROAD, policy=ExactGamePolicy(cfg, ROAD))
    assert ctrl.name == name
    assert ctrl.cfg is cfg
    result = run_episode(_one_vehicle(duration=3.0), ctrl, cfg)
    assert result.controller == name
    assert len(result.step_times) >= 1
    # safe against a single follower 10 m behind: no collision, departure or impossible
    # motion, and a positive gap all the way (the time limit may come first)
    assert result.outcome in ("success", "fail_to_merge"), result.info
    assert result.min_gap > 0
    if result.outcome == "fail_to_merge":
        assert result.info["end_reason"] == "time_limit" and result.t[-1] == pytest.approx(3.0)
    ctrl.reset()


def test_unknown_baseline_lists_valid_names(cfg):
    with pytest.raises(LFGCInputError) as exc:
        make_controller("mpc-magic", cfg, ROAD)
    assert "mpc-magic" in str(exc.value)
    for name in CONTROLLER_NAMES + ("lfgc",):
        assert name in str(exc.value)


# ------------------------------------------------------------------- cv prediction
def test_constant_velocity_policy(cfg):
    pol = ConstantVelocityPolicy(cfg, ROAD)
    ps = np.concatenate([initial_ego_state(0, 0, 25), [-8, 3.7, 20]])[None].repeat(5, 0)
    assert np.array_equal(pol.first_control(ps, "leader"), np.zeros(5))
    assert np.array_equal(pol.first_control(ps, "follower"), np.zeros(5))
    assert np.all(pol.profiles[pol.choose(ps, 0)] == 0.0)


def test_cv_prediction_predicts_constant_speed_and_keeps_prior(cfg):
    ctrl = make_controller("cv-prediction", cfg, ROAD)
    result = run_episode(_one_vehicle("leader", duration=4.0), ctrl, cfg, keep_diagnostics=True)
    dT = cfg.library.dT
    for d in result.diagnostics:
        pred = d.predictions[0]  # (2 roles, N+1, [x, v])
        assert np.allclose(pred[:, :, 1], pred[0, 0, 1])  # constant speed, both roles
        assert np.allclose(np.diff(pred[:, :, 0], axis=1), pred[0, 0, 1] * dT)
    assert np.allclose(result.beliefs[1], 0.5)


# ------------------------------------------------------------------- frozen belief
def test_frozen_belief_stays_at_prior(cfg):
    # LF case (d): three followers; the LFGC's beliefs drop towards 0 quickly.
    scenario = leader_follower_scenario("d")
    scenario = Scenario(scenario.name, scenario.ego_x, scenario.ego_v, scenario.vehicles,
                        scenario.road, duration=3.0)
    frozen = FrozenBeliefLFGC(cfg, scenario.road)
    assert isinstance(make_controller("frozen-belief", cfg, scenario.road, policy="exact"),
                      FrozenBeliefLFGC)
    result = run_episode(scenario, frozen, cfg)
    assert len(result.belief_t) == 3
    for vid, b in result.beliefs.items():
        assert np.all(b == 0.5), (vid, b)
    assert frozen.estimators == {}


# ---------------------------------------------------------------------- rule based
def _obs(ego_x, ego_v, others):
    """Observation with target-lane vehicles given as (x, v)."""
    inter = np.array([[x, ROAD.lane_center(1), v] for x, v in others]).reshape(-1, 3)
    return Observation(time=0.0, ego=initial_ego_state(ego_x, 0.0, ego_v),
                       interacting=inter, interacting_ids=tuple(range(1, len(inter) + 1)))


def test_gap_check_rejects_small_and_accepts_large_gaps(cfg):
    rb = RuleBasedMerger(cfg, ROAD)
    # Alongside: negative bumper gap -> rejected.
    c = rb.check_gap(_obs(0.0, 25.0, [(2.0, 25.0)]))
    assert not c.accepted
    # Follower 8 m behind (3 m bumper gap), same speed: its IDM would brake hard.
    c = rb.check_gap(_obs(0.0, 25.0, [(-8.0, 25.0)]))
    assert not c.accepted and c.a_follower < -rb.rule_cfg.b_safe
    # Fast follower closing in from 40 m behind: rejected on its deceleration.
    c = rb.check_gap(_obs(0.0, 20.0, [(-40.0, 30.0)]))
    assert not c.accepted
    # A wide gap: leader 60 m ahead, follower 60 m behind, same speeds -> accepted.
    c = rb.check_gap(_obs(0.0, 25.0, [(60.0, 25.0), (-60.0, 25.0)]))
    assert c.accepted and c.leader_id == 1 and c.follower_id == 2
    assert c.gap_leader == pytest.approx(55.0) and c.gap_follower == pytest.approx(55.0)
    assert c.a_follower >= -rb.rule_cfg.b_safe
    # Empty target lane: accepted.
    assert rb.check_gap(_obs(0.0, 25.0, [])).accepted


def test_rule_based_waits_for_a_gap_then_merges(cfg):
    # A constant-speed car in the target lane exactly alongside, same speed: the
    # rule-based ego cannot merge until the lane end makes it slow down and the car
    # has passed; it never starts a lane change into an unacceptable gap.
    rb = RuleBasedMerger(cfg, ROAD)
    scenario = _one_vehicle("constant", x=0.0, duration=30.0)
    result = run_episode(scenario, rb, cfg, keep_diagnostics=True)
    plans = [d.lateral_plan for d in result.diagnostics]
    assert plans[0] == "keep"
    started = [d for d in result.diagnostics if d.lateral_plan == "change@0"]
    assert len(started) == 1
    check = started[0].info["gap_check"]
    assert check.accepted
    assert check.gap_leader >= rb.rule_cfg.min_gap
    # every step before the start had an unacceptable gap
    for d in result.diagnostics[:plans.index("change@0")]:
        assert not d.info["gap_check"].accepted
    assert result.outcome == "success" and result.merge_slot == 1
    assert result.min_gap > 0.0


def test_rule_based_follows_ego_library_trajectories(cfg):
    rb = RuleBasedMerger(cfg, ROAD)
    plan = rb.step(_obs(0.0, 25.0, [(60.0, 25.0)]))
    assert plan.diagnostics.lateral_plan == "change@0"
    assert plan.plan_states.shape == (int(round(cfg.library.N * cfg.library.dT
                                                / cfg.library.dt_fine)) + 1, 8)
    assert plan.plan_states[1, 6] >= 0  # lane change under way
    plan = rb.step(_obs(0.0, 25.0, [(2.0, 25.0)]))
    assert plan.diagnostics.lateral_plan == "keep"
    assert np.allclose(plan.plan_states[:, 1], 0.0)


def test_rule_based_stops_before_lane_end_when_blocked():
    cfg = LFGCConfig()
    rb = RuleBasedMerger(cfg, ROAD)
    a, target = rb.ego_acceleration(_obs(ROAD.accel_lane_end - 20.0, 20.0, []), False)
    assert target == "lane-end" and a < -3.0


def test_rule_based_never_changes_lanes_below_its_minimum_speed(cfg):
    # empty target lane, 3 m/s: a car cannot move 3.7 m sideways in 3 s at that pace
    rb = RuleBasedMerger(cfg, ROAD)
    assert rb.check_gap(_obs(100.0, 3.0, [])).accepted
    plan = rb.step(_obs(100.0, 3.0, []))
    assert plan.diagnostics.lateral_plan == "keep"
    assert plan.diagnostics.info["lane_change_refused"] == "speed"
    assert np.allclose(plan.plan_states[:, 1], 0.0)


def test_rule_based_lane_change_keeps_a_cars_course(cfg):
    # at the minimum speed, the quintic's peak lateral speed 1.875 * 3.7 / 3 = 2.31 m/s
    # (at t = 1.5 s) with the IDM's free-road acceleration a held: course
    # atan(2.31 / (8 + 1.5 a)) <= atan(2.31 / 8) = 0.28 rad <= psi_max
    rb = RuleBasedMerger(cfg, ROAD)
    v = rb.rule_cfg.min_lc_speed
    plan = rb.step(_obs(100.0, v, []))
    assert plan.diagnostics.lateral_plan == "change@0"
    a = plan.diagnostics.info["a_cmd"]
    ps = plan.plan_states
    course = np.abs(np.arctan2(ps[:, 3], ps[:, 2]))
    assert course.max() <= np.arctan(1.875 * 3.7 / 3.0 / v) <= cfg.library.psi_max
    assert course[15] == pytest.approx(np.arctan(1.875 * 3.7 / 3.0 / (v + 1.5 * a)), abs=1e-6)


def test_rule_based_blocked_until_the_lane_end_stops_there_unmerged(cfg):
    # a 20-car constant-speed platoon (4 m bumper gaps) passes the ego while it brakes
    # for the lane end; once the lane is clear the ego stands 2 m before the end. The
    # former rule-based ego then slid 3.5 m sideways at a crawl (issue 10; now
    # 'infeasible_motion'); a car that cannot move stays put: fail_to_merge. (Without
    # gap creation, virtual_T = 0, as the former baseline drove.)
    from lfgc_opt.experiments.baselines import RuleBasedConfig

    road = MergeRoad(accel_lane_end=150.0)
    platoon = tuple(VehicleSpec(k + 1, x=60.0 - 9.0 * k, v=20.0, lane=1, driver="constant")
                    for k in range(20))
    sc = Scenario("blocked", ego_x=0.0, ego_v=20.0, vehicles=platoon, road=road, duration=25.0)
    rb = RuleBasedMerger(cfg, road, RuleBasedConfig(virtual_T=0.0))
    r = run_episode(sc, rb, cfg, keep_diagnostics=True)
    assert r.outcome == "fail_to_merge", r.info
    assert r.info["end_reason"] == "stopped_at_lane_end"
    assert np.all(r.ego[:, 1] == 0.0)
    assert r.ego[-1, 0] + 2.5 < road.accel_lane_end
    refused = {d.info.get("lane_change_refused") for d in r.diagnostics}
    assert refused & {"speed", "heading"}
    # with gap creation (the default) it drops in behind the platoon, at a car's course
    r = run_episode(sc, RuleBasedMerger(cfg, road), cfg, keep_diagnostics=True)
    assert r.outcome == "success" and r.merge_slot == 20, r.info  # behind all 20
    assert np.abs(r.ego[:, 3]).max() <= cfg.library.psi_max
    assert r.min_gap > 0.0
