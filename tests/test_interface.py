"""The measured-state interface (issue 12, items 1-2): MergeController."""

from __future__ import annotations

import math

import numpy as np
import pytest

from lfgc_opt import LFGCConfig, MergeRoad, SampledLFGC
from lfgc_opt.interface import (
    EgoMeasurement,
    MergeController,
    ReplanRule,
    RoadFrame,
    SelectionRule,
    VehicleMeasurement,
)
from lfgc_opt.refine.variants import default_policy
from lfgc_opt.trajectories import KEEPING
from lfgc_opt.validation import LFGCInputError

CFG, ROAD = LFGCConfig(), MergeRoad(lane_width=3.7, n_main_lanes=2, accel_lane_end=300.0)


def _controller():
    policy, _ = default_policy(CFG, ROAD, "learned")
    return SampledLFGC(CFG, ROAD, policy)


def _traffic(t):
    """Scripted target-lane traffic (front to back): vehicle 1 ahead of the ego at constant
    speed, vehicle 2 beside it braking at -1 m/s^2 for 4 s (it yields), vehicle 3 behind
    at constant speed."""
    out = []
    for vid, x0, v0, acc in ((1, 12.0, 25.0, 0.0), (2, -6.0, 25.0, -1.0), (3, -30.0, 25.0, 0.0)):
        tb = min(t, 4.0)
        v = v0 + acc * tb
        x = x0 + v0 * tb + 0.5 * acc * tb**2 + v * (t - tb)
        out.append(VehicleMeasurement(vid, x, 3.7, v))
    return out


def _run(rate_hz, duration=8.0, frame=None, mirror=False, rule=None):
    """Closed loop with an ego that realises the plan exactly (scripted: its measurement is
    the followed plan's reference, with the reference heading, steering and acceleration).
    Returns the re-plan log [(plan_time, lateral plan, chosen, beliefs)], the commands."""
    mc = MergeController(_controller(), frame=frame, replan=rule)
    sgn = -1.0 if mirror else 1.0
    ego = EgoMeasurement(0.0, 0.0, 25.0, 0.0, accel=0.0, steer=0.0)
    log, cmds = [], []
    for k in range(int(round(duration * rate_hz)) + 1):
        t = k / rate_hz
        if mc.plan is not None:
            r = mc.tracker.reference(mc._traj_caller, t - mc._plan_t0)
            ego = EgoMeasurement(r.x, r.y, r.v, r.psi, accel=r.a, steer=r.delta)
        others = [VehicleMeasurement(o.vehicle_id, o.x, sgn * o.y, o.speed) for o in _traffic(t)]
        cmd = mc.step(t, ego, others)
        cmds.append(cmd)
        if cmd.replanned:
            d = cmd.plan.diagnostics
            log.append((round(cmd.plan_time, 9), d.lateral_plan, d.chosen,
                        {k_: round(v, 9) for k_, v in d.beliefs.items()}, cmd.reason))
    return log, cmds


@pytest.fixture(scope="module")
def run_10hz():
    return _run(10)


def test_10hz_and_1hz_give_the_same_decisions(run_10hz):
    """Same scripted scenario called at 10 Hz and at 1 Hz: re-plans at the same times
    (every dT = 1 s, no trigger fires), the same chosen plans and the same beliefs -- the
    estimator is updated at 10 Hz too (the beliefs move away from the prior)."""
    log10, _ = run_10hz
    log1, _ = _run(1)
    assert [e[0] for e in log10] == [float(k) for k in range(9)]
    assert log10 == log1
    # Vehicle 3 (behind, never yielding) is read as a leader within 2 s; vehicle 2's
    # braking moves its belief too.
    assert log10[2][3][3] > 0.99
    assert max(abs(e[3][2] - 0.5) for e in log10) > 0.3


def test_between_replans_the_plan_is_followed(run_10hz):
    """Between re-plans the command comes from the plan being followed: the reference
    moves along it (plan_time fixed, reference x increasing) and, with the ego on it,
    the tracking error is ~0."""
    _, cmds = run_10hz
    first = [c for c in cmds if 0.0 < c.time < 1.0]
    assert len(first) == 9 and not any(c.replanned for c in first)
    assert all(c.plan_time == 0.0 for c in first)
    assert np.all(np.diff([c.reference.x for c in first]) > 0)
    assert max(c.tracking_error for c in first) < 1e-9


def test_mirrored_frame_gives_mirrored_commands(run_10hz):
    """A caller whose y points right (highway-env): the same decisions, steering of the
    opposite sign."""
    log, cmds = run_10hz
    log_m, cmds_m = _run(10, frame=RoadFrame(y_sign=-1), mirror=True)
    assert [e[:4] for e in log_m] == [e[:4] for e in log]
    np.testing.assert_allclose([c.delta for c in cmds_m], [-c.delta for c in cmds], atol=1e-9)
    np.testing.assert_allclose([c.a for c in cmds_m], [c.a for c in cmds], atol=1e-9)


def test_late_calls_are_handed_over_on_the_dt_schedule():
    """Calls every 0.3 s: the scheduled re-plans come 0.2 / 0.1 / 0 s late; each is handed
    to the controller at its scheduled time (whole seconds), so the role estimator still
    gets observations dT apart and updates."""
    log, _ = _run(1 / 0.3, duration=6.0)
    log10, _ = _run(10, duration=1.0)
    assert [e[0] for e in log] == pytest.approx([0, 1, 2, 3, 4, 5, 6])
    assert all(e[4] in ("initial", "period") for e in log)
    # Vehicle 3 moves at constant speed: moved back by the lag it is exactly where it was
    # at the scheduled time, so its first belief update equals the 10 Hz one.
    assert log[1][3][3] == log10[1][3][3] > 0.9


def test_tracking_error_triggers_a_replan():
    mc = MergeController(_controller())
    mc.step(0.0, EgoMeasurement(0.0, 0.0, 25.0), _traffic(0.0))
    c = mc.step(0.1, EgoMeasurement(2.5, 0.0, 25.0), _traffic(0.1))
    assert not c.replanned and c.tracking_error < 1.0
    c = mc.step(0.2, EgoMeasurement(5.0 + 1.5, 0.0, 25.0), _traffic(0.2))
    assert c.replanned and c.reason == "tracking_error" and c.plan_time == 0.2


def test_new_interacting_vehicle_triggers_a_replan():
    mc = MergeController(_controller(), replan=ReplanRule(max_tracking_error=None))
    mc.step(0.0, EgoMeasurement(0.0, 0.0, 25.0), _traffic(0.0)[:2])
    c = mc.step(0.1, EgoMeasurement(2.5, 0.0, 25.0), _traffic(0.1)[:2])
    assert not c.replanned
    c = mc.step(0.2, EgoMeasurement(5.0, 0.0, 25.0), _traffic(0.2))
    assert c.replanned and c.reason == "new_vehicle" and set(c.interacting_ids) == {1, 2, 3}


def test_hard_braking_ahead_triggers_a_replan_and_reaches_the_controller():
    mc = MergeController(_controller(), replan=ReplanRule(max_tracking_error=None))
    ahead = [VehicleMeasurement(1, 30.0, 3.7, 25.0, accel=0.0),
             VehicleMeasurement(2, -20.0, 3.7, 25.0, accel=-8.0)]  # behind: harmless
    mc.step(0.0, EgoMeasurement(0.0, 0.0, 25.0), ahead)
    c = mc.step(0.1, EgoMeasurement(2.5, 0.0, 25.0),
                [VehicleMeasurement(1, 32.5, 3.7, 25.0, accel=-3.0), ahead[1]])
    assert not c.replanned  # -3 m/s^2 is within the game's actions
    c = mc.step(0.2, EgoMeasurement(5.0, 0.0, 25.0),
                [VehicleMeasurement(1, 35.0, 3.7, 24.2, accel=-8.0), ahead[1]])
    assert c.replanned and c.reason == "hard_braking" and c.plan_time == 0.2
    obs = mc.observation(0.2, EgoMeasurement(5.0, 0.0, 25.0),
                         [VehicleMeasurement(1, 35.0, 3.7, 24.2, accel=-8.0), ahead[1]])
    assert sorted(np.concatenate([obs.interacting_accel, obs.environment_accel])) == [-8.0, -8.0]
    # Without measured accelerations the observation says so (None, not zeros).
    obs = mc.observation(0.3, EgoMeasurement(7.5, 0.0, 25.0), _traffic(0.3))
    assert obs.interacting_accel is None and obs.environment_accel is None


def test_a_lane_change_starting_nearby_triggers_a_replan():
    # 0.05 rad at 25 m/s: vy = 1.25 m/s > 0.5 m/s; reach 25 * 4 + 20 = 120 m.
    mc = MergeController(_controller(), replan=ReplanRule(max_tracking_error=None))
    mc.step(0.0, EgoMeasurement(0.0, 0.0, 25.0), [VehicleMeasurement(1, 30.0, 3.7, 25.0)])
    far = [VehicleMeasurement(1, 32.5, 3.7, 25.0), VehicleMeasurement(2, 200.0, 3.7, 25.0,
                                                                      heading=-0.05)]
    c = mc.step(0.1, EgoMeasurement(2.5, 0.0, 25.0), far)
    assert not c.replanned  # vehicle 2 is beyond the reach
    near = [VehicleMeasurement(1, 35.0, 3.7, 25.0, heading=-0.05), far[1]]
    c = mc.step(0.2, EgoMeasurement(5.0, 0.0, 25.0), near)
    assert c.replanned and c.reason == "lane_change" and c.plan_time == 0.2
    c = mc.step(0.3, EgoMeasurement(7.5, 0.0, 25.0), near)
    assert not c.replanned  # the same lane change: once
    off = MergeController(_controller(), replan=ReplanRule(max_tracking_error=None,
                                                          on_lane_change=False))
    off.step(0.0, EgoMeasurement(0.0, 0.0, 25.0), [VehicleMeasurement(1, 30.0, 3.7, 25.0)])
    assert not off.step(0.1, EgoMeasurement(2.5, 0.0, 25.0), near).replanned


def test_selection_is_the_papers_rule():
    """Box end x_box = x_ego + 2 s * v = 50 m: vehicle 4 (rear 57.5 m) is ahead of it and is
    environment, vehicle 9 (merge lane) too; the first interacting one is the front-most
    inside the box; at most three."""
    mc = MergeController(_controller())
    ego = EgoMeasurement(0.0, 0.0, 25.0)
    others = [VehicleMeasurement(4, 60.0, 3.7, 25.0), VehicleMeasurement(5, 40.0, 3.7, 25.0),
              VehicleMeasurement(6, 10.0, 3.7, 25.0), VehicleMeasurement(7, -20.0, 3.7, 25.0),
              VehicleMeasurement(8, -50.0, 3.7, 25.0), VehicleMeasurement(9, 30.0, 0.0, 20.0)]
    assert [others[k].vehicle_id for k in mc.select(ego, others)] == [5, 6, 7]
    obs = mc.observation(0.0, ego, others)
    assert obs.interacting_ids == (5, 6, 7)
    assert sorted(obs.environment[:, 0]) == [-50.0, 30.0, 60.0]
    mc2 = MergeController(_controller(), selection=SelectionRule(headway_s=0.0, n_interacting=2))
    assert [others[k].vehicle_id for k in mc2.select(ego, others)] == [7, 8]


def test_planning_state_bookkeeping_carried_over():
    """Mid lane change the planning state carries lc_elapsed and the origin lane from the
    plan; the course is the heading plus the slip angle of the steering (eq. (1)
    `eq:kinematic_bicycle`)."""
    mc = MergeController(_controller())
    c = mc.step(0.0, EgoMeasurement(0.0, 0.0, 25.0), [])
    assert c.plan.diagnostics.lateral_plan == "change@0"
    r = mc.tracker.reference(mc._traj_caller, 1.0)
    s = mc.planning_state(1.0, EgoMeasurement(r.x, r.y, r.v, r.psi, accel=r.a, steer=r.delta))
    ref_state = c.plan.plan_states[10]
    assert s[6] == pytest.approx(1.0) and s[7] == 0.0
    np.testing.assert_allclose(s[:4], ref_state[:4], atol=1e-9)
    # Mid change the body crosses into the target lane before the change ends: the
    # plan's bookkeeping stays (0.3 s into the change from lane 0).
    s = mc.planning_state(0.3, EgoMeasurement(8.0, 3.7, 25.0))
    assert (s[6], s[7]) == (pytest.approx(0.3), 0.0)
    # Without a plan: lane keeping in the measured lane, velocity along heading + slip.
    mc.reset()
    s = mc.planning_state(0.0, EgoMeasurement(0.0, 3.7, 25.0, heading=0.1, steer=0.0))
    assert (s[6], s[7]) == (KEEPING, 1.0)
    assert s[3] == pytest.approx(25.0 * math.sin(0.1))



def test_lane_change_start_is_not_a_negative_elapsed_time():
    """A plan that starts a lane change at its fine sample 10 (1 s), made at t = 33 * 0.1 s
    and read at t = 43 * 0.1 s (a 10 Hz caller's clock): tau = 0.9999999999999996 s rounds
    to sample 10, where
    lc_elapsed = 0; the 4e-16 s before it must not make lc_elapsed negative (it was
    -4.4e-16: neither keeping (-1) nor changing, rejected by the observation check; seen in
    the highway-env campaign, seed 10 at 20 veh/km/lane). Half a fine step later
    (tau = 1.05 s, still sample 10) it is 0.05 s."""
    from types import SimpleNamespace

    from lfgc_opt.trajectories import LANE, LC_ELAPSED

    mc = MergeController(_controller())
    ps = np.zeros((41, 8))
    ps[:, LC_ELAPSED] = np.where(np.arange(41) < 10, KEEPING, (np.arange(41) - 10) * 0.1)
    ps[:, LANE] = 0.0
    mc._plan, mc._plan_t0 = SimpleNamespace(plan_states=ps), 33 * 0.1
    assert 43 * 0.1 - 33 * 0.1 - 10 * 0.1 < 0.0  # the float rounding this test is about
    s = mc.planning_state(43 * 0.1, EgoMeasurement(0.0, 0.0, 25.0))
    assert s[LC_ELAPSED] == 0.0 and s[LANE] == 0.0
    s = mc.planning_state(33 * 0.1 + 1.05, EgoMeasurement(0.0, 0.0, 25.0))
    assert s[LC_ELAPSED] == pytest.approx(0.05)

def test_bad_input_named():
    mc = MergeController(_controller())
    with pytest.raises(LFGCInputError, match="speed"):
        EgoMeasurement(0.0, 0.0, -1.0)
    with pytest.raises(LFGCInputError, match="VehicleMeasurement 3"):
        VehicleMeasurement(3, 0.0, float("nan"), 1.0)
    with pytest.raises(LFGCInputError, match="VehicleMeasurement 4 accel.*nan"):
        VehicleMeasurement(4, 0.0, 3.7, 20.0, accel=float("nan"))
    with pytest.raises(LFGCInputError, match="duplicate"):
        mc.step(0.0, EgoMeasurement(0.0, 0.0, 25.0),
                [VehicleMeasurement(1, 5.0, 3.7, 20.0), VehicleMeasurement(1, 9.0, 3.7, 20.0)])
    mc.step(1.0, EgoMeasurement(0.0, 0.0, 25.0), [])
    with pytest.raises(LFGCInputError, match="backwards"):
        mc.step(0.5, EgoMeasurement(0.0, 0.0, 25.0), [])
    with pytest.raises(LFGCInputError, match="y_sign"):
        RoadFrame(y_sign=2)


def test_road_frame_round_trip():
    """highway-env-like frame: y right, merge lane at y = 8, 4 m lanes planned as 3.7 m."""
    f = RoadFrame(x0=10.0, y0=8.0, y_sign=-1, lateral_scale=3.7 / 4.0)
    assert f.to_plan(110.0, 4.0) == (100.0, pytest.approx(3.7))  # lane 1 centre
    assert f.to_plan(110.0, 0.0)[1] == pytest.approx(7.4)  # lane 2 centre
    # A course of atan(1/4) in the caller frame (1 m right per 4 m) is atan(-0.925/4).
    assert f.angle_to_plan(math.atan(0.25)) == pytest.approx(math.atan(-0.925 / 4))
    t = np.array([0.0, 0.1])
    plan = {"t": t, "x": np.array([100.0, 102.0]), "y": np.array([0.0, 3.7]),
            "vx": np.array([20.0, 20.0]), "vy": np.array([0.0, 1.85]),
            "ax": np.zeros(2), "ay": np.array([0.0, -0.925])}
    c = f.trajectory_to_caller(plan)
    np.testing.assert_allclose(c["x"], [110.0, 112.0])
    np.testing.assert_allclose(c["y"], [8.0, 4.0])
    np.testing.assert_allclose(c["vy"], [0.0, -2.0])
    np.testing.assert_allclose(c["ay"], [0.0, 1.0])
