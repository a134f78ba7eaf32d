"""The simulator's physical outcome classifier on hand-made episodes.

A scripted controller replays a given ego motion (a function of time sampled on the fine
grid) so that every outcome can be produced on purpose and its expected numbers computed
by hand: the classifier must judge the footprints, never the plan's lane bookkeeping
(the scripted plans never say 'merged').
"""

from __future__ import annotations

from dataclasses import replace
from types import SimpleNamespace

import numpy as np
import pytest

from lfgc_opt.config import LFGCConfig
from lfgc_opt.road import MergeRoad
from lfgc_opt.sim.simulator import (
    MERGED_HEADING,
    POST_MERGE_HOLD,
    Scenario,
    VehicleSpec,
    box_distance,
    run_episode,
)

CFG = LFGCConfig()
DT = CFG.library.dt_fine
SUB = CFG.library.substeps
HL, HW = CFG.geometry.footprint_half


class Scripted:
    """Drives the ego along ``motion(t) -> (x, y, vx, vy, ax)``; the planning state's
    lane bookkeeping is left at 'lane keeping in lane 0' whatever the motion does."""

    name = "scripted"

    def __init__(self, motion):
        self.motion, self.cfg = motion, CFG

    def reset(self):
        pass

    def step(self, obs):
        ts = obs.time + DT * np.arange(SUB + 1)
        rows = [list(self.motion(t)) + [0.0, -1.0, 0.0] for t in ts]
        ps = np.array(rows, dtype=float)
        diag = SimpleNamespace(compute_time=0.0, fallback=False, beliefs={})
        return SimpleNamespace(plan_states=ps, diagnostics=diag, trajectory={})


def straight(x0, v, a=0.0, y=0.0):
    def motion(t):
        vt = max(v + a * t, 0.0)
        tt = t if a >= 0 or v + a * t > 0 else v / -a
        return x0 + v * tt + 0.5 * a * tt * tt, y, vt, 0.0, a if vt > 0 else 0.0
    return motion


def quintic_lane_change(x0, v, T=3.0, width=3.7):
    def motion(t):
        s = min(t / T, 1.0)
        y = width * (10 * s**3 - 15 * s**4 + 6 * s**5)
        vy = width / T * (30 * s**2 - 60 * s**3 + 30 * s**4) if t < T else 0.0
        return x0 + v * t, y, v, vy, 0.0
    return motion


def scenario(motion, vehicles=(), lane_end=300.0, duration=10.0):
    x0, y0, vx, vy, _ = motion(0.0)
    return Scenario(name="hand", ego_x=x0, ego_v=float(np.hypot(vx, vy)), ego_y=y0,
                    ego_psi=float(np.arctan2(vy, vx)) if np.hypot(vx, vy) > 0 else 0.0,
                    vehicles=tuple(vehicles), road=MergeRoad(accel_lane_end=lane_end),
                    duration=duration)


def test_sideways_lane_change_at_walking_pace_is_not_success():
    # the rule-based bug of issue 10: 3.5 m sideways while moving 0.3 m forward
    def motion(t):
        s = min(t / 3.0, 1.0)
        y = 3.5 * (10 * s**3 - 15 * s**4 + 6 * s**5)
        vy = 3.5 / 3.0 * (30 * s**2 - 60 * s**3 + 30 * s**4) if t < 3.0 else 0.0
        return 100.0 + 0.1 * min(t, 3.0), y, 0.1 if t < 3.0 else 0.0, vy, 0.0

    r = run_episode(scenario(motion), Scripted(motion), CFG)
    assert r.outcome == "infeasible_motion", r.info
    assert r.info["end_reason"] in ("heading", "sideways")
    assert r.merge_time is None and r.merge_slot is None
    # it is caught in its first tenth of a second of sideways motion with |psi| > psi_max
    assert r.t[-1] <= 1.0


def test_barrier_strike_is_a_collision_not_a_fail_to_merge():
    # 20 m/s towards a lane end 50 m ahead, never braking: the front touches the wall
    end = 50.0
    motion = straight(0.0, 20.0)
    r = run_episode(scenario(motion, lane_end=end), Scripted(motion), CFG)
    assert r.outcome == "collision"
    assert r.info["collided_with"] == ["barrier"] and r.info["end_reason"] == "barrier"
    assert r.info["ego_collision"]
    # first fine step with the front past the end: x = 2.4 s * 20 m/s = 48 m > 47.5 m
    assert r.t[-1] == pytest.approx(2.4)
    assert r.ego[-1, 0] + HL > end >= r.ego[-2, 0] + HL


def test_stopping_before_the_lane_end_is_a_fail_to_merge():
    # 20 m/s, brake at -4 m/s^2 from x = 0: stops at 50 m, front at 52.5 m < 60 m
    motion = straight(0.0, 20.0, a=-4.0)
    r = run_episode(scenario(motion, lane_end=60.0, duration=8.0), Scripted(motion), CFG)
    assert r.outcome == "fail_to_merge"
    assert r.info["end_reason"] == "stopped_at_lane_end"
    assert r.ego[-1, 0] == pytest.approx(50.0)


def test_clean_merge_is_success_at_the_footprint_instant():
    v, width = 20.0, 3.7
    motion = quintic_lane_change(0.0, v)
    ahead = VehicleSpec(1, x=80.0, v=v, lane=1, driver="constant")
    behind = VehicleSpec(2, x=-100.0, v=v, lane=1, driver="constant")
    r = run_episode(scenario(motion, (ahead, behind)), Scripted(motion), CFG)
    assert r.outcome == "success", r.info
    assert r.merge_slot == 1  # vehicle 1 ahead, vehicle 2 behind
    # hand computation on the 0.1 s grid: first t with the footprint above the marking
    # (y - ey >= 1.85, ey = HL |sin psi| + HW |cos psi|) and |psi| <= MERGED_HEADING
    for k in range(1, 31):
        x, y, vx, vy, _ = motion(k * DT)
        psi = np.arctan2(vy, vx)
        ey = HL * abs(np.sin(psi)) + HW * abs(np.cos(psi))
        if y - ey >= 0.5 * width and y + ey <= 1.5 * width and abs(psi) <= MERGED_HEADING:
            break
    assert r.merge_time == pytest.approx(k * DT)
    assert 2.0 < r.merge_time < 3.0  # before the bookkeeping's end of the lane change
    # the episode went on for the post-merge hold
    assert r.t[-1] == pytest.approx(r.merge_time + POST_MERGE_HOLD)
    # min gap: vehicle 1's rear edge is 77.5 m ahead of the ego's centre (same speeds);
    # the ego's turned front reaches HL cos psi + HW |sin psi| forward, so the oriented
    # distance lies between 77.5 - max of that over the lane change and 75 m (psi = 0);
    # vehicle 2 is 95 m behind, farther
    reach = max(HL * np.cos(p) + HW * abs(np.sin(p)) for p in
                (np.arctan2(motion(k * DT)[3], v) for k in range(31)))
    assert 77.5 - reach - 1e-9 <= r.min_gap < 75.0


def test_collision_with_a_vehicle_has_a_nonpositive_min_gap():
    motion = straight(0.0, 20.0)
    slow = VehicleSpec(7, x=40.0, v=10.0, y=0.0, driver="constant")  # ahead in lane 0
    r = run_episode(scenario(motion, (slow,)), Scripted(motion), CFG)
    assert r.outcome == "collision" and r.info["collided_with"] == [7]
    assert r.info["end_reason"] == "vehicle" and r.info["ego_collision"]
    assert r.min_gap <= 0.0
    # closing at 10 m/s over a 35 m bumper gap: contact in the step after t = 3.5 s
    assert r.t[-1] == pytest.approx(3.6)


def test_drifting_off_the_right_edge_is_a_road_departure():
    def motion(t):  # 0.5 m/s to the right at 20 m/s: course -0.025 rad, feasible
        return 20.0 * t, -0.5 * t, 20.0, -0.5, 0.0

    r = run_episode(scenario(motion), Scripted(motion), CFG)
    assert r.outcome == "road_departure" and r.info["end_reason"] == "off_road"
    # the right corner crosses y = -1.85 once 0.5 t + HW cos + HL sin > 1.85
    psi = np.arctan2(-0.5, 20.0)
    t_off = (1.85 - HW * np.cos(psi) - HL * abs(np.sin(psi))) / 0.5
    assert r.t[-1] == pytest.approx(np.ceil(t_off / DT - 1e-9) * DT)


def test_reverse_motion_is_infeasible():
    def motion(t):
        return 100.0 - 1.0 * t, 0.0, -1.0, 0.0, 0.0

    r = run_episode(scenario(lambda t: (100.0, 0.0, 0.0, 0.0, 0.0)), Scripted(motion), CFG)
    assert r.outcome == "infeasible_motion" and r.info["end_reason"] == "reverse"


def test_box_distance_hand_values():
    h = (1.0, 1.0)
    # axis aligned: centres 10 m apart, 2 m of body -> 8 m; overlap by 1 m -> -1 m
    assert box_distance(0.0, 0.0, 0.0, h, 10.0, 0.0, 0.0, h) == pytest.approx(8.0)
    assert box_distance(0.0, 0.0, 0.0, h, 1.0, 0.0, 0.0, h) == pytest.approx(-1.0)
    # diagonal offset: corner to corner, sqrt(2^2 + 3^2)
    assert box_distance(0.0, 0.0, 0.0, h, 4.0, 5.0, 0.0, h) == pytest.approx(np.hypot(2, 3))
    # a unit square turned 45 deg: its corner at x = sqrt 2 faces an edge at sqrt 2 + 1
    r2 = np.sqrt(2.0)
    assert box_distance(0.0, 0.0, np.pi / 4, h, r2 + 2.0, 0.0, 0.0, h) == pytest.approx(1.0)
    # broadcasting over poses
    d = box_distance(0.0, 0.0, 0.0, h, np.array([3.0, 5.0]), 0.0, 0.0, h)
    np.testing.assert_allclose(d, [1.0, 3.0])


# ------------------------------------------------------ laterally moving vehicles
class Recording(Scripted):
    """A scripted ego that keeps the observations it was given."""

    def __init__(self, motion):
        super().__init__(motion)
        self.seen = []

    def step(self, obs):
        self.seen.append(obs)
        return super().step(obs)


def test_scripted_lane_change_moves_along_the_quintic_and_reports_its_heading():
    # a target-lane car at 20 m/s changes into the acceleration lane from t = 1 s over 3 s
    car = VehicleSpec(3, x=60.0, v=20.0, lane=1, driver="constant", lane_change_to=0,
                      lane_change_at=1.0, lane_change_duration=3.0)
    env = VehicleSpec(101, x=-80.0, v=20.0, lane=2, driver="constant", interacting=False,
                      lane_change_to=1, lane_change_at=0.0, lane_change_duration=4.0)
    motion = straight(0.0, 20.0)
    ctrl = Recording(motion)
    # The observations on the 1 s schedule only (a starting lane change would otherwise
    # add an off-cycle one, ControllerConfig.replan_on_lane_change).
    cfg = replace(CFG, controller=replace(CFG.controller, replan_on_lane_change=False))
    r = run_episode(scenario(motion, (car, env), lane_end=1000.0, duration=6.0), ctrl, cfg)
    assert r.outcome == "fail_to_merge"  # the ego never changed lanes
    t, y, psi = r.t, r.others[:, 0, 1], r.info["other_psi"][:, 0]
    k = int(round(2.5 / DT))  # mid-change: y on the marking, peak lateral speed
    assert y[k] == pytest.approx(1.85)
    vy = -3.7 / 3.0 * 1.875
    assert psi[k] == pytest.approx(np.arctan2(vy, 20.0))
    assert np.all(y[t <= 1.0] == 3.7) and np.allclose(y[t >= 4.0], 0.0)
    assert np.all(psi[t <= 1.0] == 0.0) and np.allclose(psi[t >= 4.0], 0.0)
    # observations carry the course: the interacting heading at t = 2 s and the
    # environment psi column at t = 2 s (s = 0.5 of a 4 s change to the right, 2 -> 1)
    obs = ctrl.seen[2]
    assert obs.time == pytest.approx(2.0)
    s = 1.0 / 3.0
    vy2 = -3.7 / 3.0 * (30 * s**2 - 60 * s**3 + 30 * s**4)
    assert obs.interacting_heading[0] == pytest.approx(np.arctan2(vy2, 20.0))
    assert obs.environment[0, 3] == pytest.approx(np.arctan2(-3.7 / 4.0 * 1.875, 20.0))
    assert obs.environment[0, 1] == pytest.approx(7.4 - 1.85)


def test_idm_car_in_the_acceleration_lane_stops_before_its_end():
    ego = lambda t: (-200.0, 0.0, 0.0, 0.0, 0.0)  # noqa: E731 - parked far behind
    car = VehicleSpec(5, x=0.0, v=15.0, lane=0, driver="idm", interacting=False)
    r = run_episode(scenario(ego, (car,), lane_end=150.0, duration=30.0), Scripted(ego), CFG)
    assert r.outcome == "fail_to_merge"
    x_end, v_end = r.others[-1, 0, 0], r.others[-1, 0, 2]
    assert v_end < 0.1
    # the IDM's minimum spacing s0 = 2 m to the standing obstacle at the lane end
    assert 150.0 - 2.0 - 0.5 <= x_end + 2.5 < 150.0


def test_idm_follows_whatever_is_ahead_in_its_current_lane():
    # ego at 10 m/s in the acceleration lane; an IDM car 40 m behind it at 20 m/s, and
    # a target-lane car changing in between ahead of a second IDM car: nobody collides
    motion = straight(0.0, 10.0)
    behind = VehicleSpec(1, x=-40.0, v=20.0, lane=0, driver="idm", T=1.0)
    weaver = VehicleSpec(2, x=60.0, v=12.0, lane=1, driver="constant", lane_change_to=0,
                         lane_change_at=0.5, lane_change_duration=3.0)
    follower = VehicleSpec(3, x=20.0, v=14.0, lane=1, driver="idm", T=1.0)
    # a faster IDM car in the acceleration lane, 35 m behind where the weaver cuts in:
    # at t = 0.5 s the bumper gap 33 m exceeds the weaver's gap acceptance 16 + 2 * 4 = 24 m
    fast = VehicleSpec(4, x=20.0, v=16.0, lane=0, driver="idm", T=1.0)
    r = run_episode(scenario(motion, (behind, weaver, follower, fast), lane_end=1000.0,
                             duration=20.0), Scripted(motion), CFG)
    assert r.outcome == "fail_to_merge", r.info  # no collision of any kind
    # the weaver changed on time; the fast car ends behind it at the weaver's speed
    k = int(round(2.0 / DT))
    assert r.others[k, 1, 1] == pytest.approx(3.7 * (1 - (10 * 0.5**3 - 15 * 0.5**4
                                                          + 6 * 0.5**5)))
    assert r.others[-1, 3, 0] < r.others[-1, 1, 0]
    assert r.others[-1, 3, 2] == pytest.approx(12.0, abs=0.3)
    # the car behind the ego settled at the ego's speed, at least s0 behind it
    assert r.others[-1, 0, 2] == pytest.approx(10.0, abs=0.3)
    assert r.min_gap > 0.0


def test_lane_change_and_lane_zero_validation():
    with pytest.raises(Exception, match="lane_change_to 1 must be another lane"):
        scenario(straight(0.0, 20.0), (VehicleSpec(1, x=50.0, v=20.0, lane=1,
                                                   lane_change_to=1),))
    with pytest.raises(Exception, match="lane_change_to 5 must be another lane"):
        scenario(straight(0.0, 20.0), (VehicleSpec(1, x=50.0, v=20.0, lane=1,
                                                   lane_change_to=5),))
    with pytest.raises(Exception, match="at or past its end"):
        scenario(straight(0.0, 20.0), (VehicleSpec(1, x=400.0, v=20.0, lane=0),))
    with pytest.raises(Exception, match="lane_change_duration must be > 0"):
        VehicleSpec(1, x=50.0, v=20.0, lane=1, lane_change_to=0, lane_change_duration=0.0)


# ------------------------------------------------------------------------ World.step
def _assert_same_result(a, b):
    """Every field of two EpisodeResults bitwise equal, the wall-clock step times aside."""
    import dataclasses

    for f in dataclasses.fields(a):
        x, y = getattr(a, f.name), getattr(b, f.name)
        if f.name in ("step_times", "diagnostics"):
            assert len(x) == len(y), f.name
        elif f.name in ("info", "beliefs"):
            assert x.keys() == y.keys(), f.name
            for k in x:
                assert np.array_equal(np.asarray(x[k]), np.asarray(y[k])), (f.name, k)
        elif isinstance(x, np.ndarray):
            assert x.dtype == y.dtype and np.array_equal(x, y), f.name
        else:
            assert x == y or (x != x and y != y), (f.name, x, y)


def test_stepping_a_world_by_hand_is_run_episode_bit_for_bit():
    """IDM case (a) with the sampled LFGC: the loop a user writes over World.step()
    gives the same EpisodeResult as run_episode (and the state is readable between
    steps: time advances by dt_fine, the ego re-plans every `substeps` fine steps)."""
    from lfgc_opt.controller import SampledLFGC
    from lfgc_opt.registry import make_policy
    from lfgc_opt.sim.idm_scenarios import IDM_ROAD, idm_scenario
    from lfgc_opt.sim.simulator import World

    pol = make_policy("auto", CFG, IDM_ROAD)
    sc = idm_scenario("a")
    ref = run_episode(sc, SampledLFGC(CFG, sc.road, pol), CFG, keep_diagnostics=True)
    world = World(sc, CFG, SampledLFGC(CFG, sc.road, pol), keep_diagnostics=True)
    times, plans = [], 0
    while not world.done:
        before = world.plan
        world.step()
        plans += world.plan is not before
        times.append(world.t)
    res = world.result()
    _assert_same_result(ref, res)
    assert ref.outcome == "success" and ref.merge_slot == 0  # the paper's case (a)
    assert np.allclose(np.diff([0.0] + times), DT)
    assert plans == len(res.step_times) == len(res.belief_t)
    with pytest.raises(RuntimeError, match="over"):
        world.step()


def test_world_result_before_the_end_raises():
    from lfgc_opt.sim.simulator import World

    motion = straight(0.0, 20.0)
    world = World(scenario(motion, duration=1.0), CFG, Scripted(motion))
    world.step()
    with pytest.raises(RuntimeError, match="not over"):
        world.result()


def test_a_world_stepped_into_the_barrier_matches_run_episode():
    from lfgc_opt.sim.simulator import World

    motion = straight(0.0, 20.0)
    sc = scenario(motion, lane_end=50.0)
    ref = run_episode(sc, Scripted(motion), CFG)
    world = World(sc, CFG, Scripted(motion))
    n = 0
    while not world.step():
        n += 1
        assert world.outcome is None
    assert world.outcome == "collision" and world.end_reason == "barrier"
    assert n + 1 == world.step_index == 24  # 2.4 s, the hand value of the test above
    _assert_same_result(ref, world.result())


def test_jerk_x_rms_is_the_rms_of_the_road_x_jerk():
    # a_x = j t: the road-x jerk is j at every fine step, so its RMS is j (m/s^3); the
    # magnitude-of-jerk metric of the comparison is ride_metrics' ``jerk_rms`` instead
    j, x0, v0 = 0.5, 0.0, 20.0

    def motion(t):
        return x0 + v0 * t + j * t**3 / 6, 0.0, v0 + j * t**2 / 2, 0.0, j * t

    r = run_episode(scenario(motion, lane_end=1000.0, duration=4.0), Scripted(motion), CFG)
    assert r.jerk_x_rms == pytest.approx(j, rel=1e-9)
    assert not hasattr(r, "jerk_rms")
