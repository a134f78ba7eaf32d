"""Tests of lfgc_opt.refine.refiner and lfgc_opt.refine.variants: the CasADi refinement of
the sampled plan.

Most tests use a fixed-response policy (leader: the +2 m/s^2 profile, follower: the -4
profile) for the controller and the simulated drivers, so that episodes take about a
second; one slow test runs the exact game.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from lfgc_opt.config import LFGCConfig
from lfgc_opt.controller import SampledLFGC
from lfgc_opt.dynamics import euler_step, longitudinal_step, slip_angle
from lfgc_opt.policies import Policy
from lfgc_opt.refine.refiner import (
    RefineConfig,
    TrajectoryRefiner,
    bicycle_to_planning,
    fine_predictions,
)
from lfgc_opt.refine.variants import (
    VARIANTS,
    RefinedLFGC,
    make_controller,
    random_scenarios,
    ride_metrics,
    step_time_stats,
)
from lfgc_opt.reward import boxes_overlap
from lfgc_opt.sim.scenarios import LF_CASES, LF_ROAD, leader_follower_scenario
from lfgc_opt.sim.simulator import run_episode
from lfgc_opt.validation import LFGCInputError

CFG = LFGCConfig()
ROAD = LF_ROAD
DT = CFG.library.dt_fine
# A generous wall-clock budget keeps these tests deterministic on a loaded machine (the
# budget itself is tested in test_fallback_when_time_budget_exceeded).
RC = RefineConfig(time_budget=2.0)


class FixedPolicy(Policy):
    """Leader: always the +2 profile; follower: always the -4 profile."""

    name = "fixed"

    def choose(self, pair_states, role):
        ps = self._check(pair_states)
        level = 2.0 if role in (0, "leader") else -4.0
        idx = int(np.flatnonzero((self.profiles == level).all(axis=1))[0])
        return np.full(len(ps), idx)


class Recorder:
    """Sampled controller + refiner; records (obs, sampled plan, refine result)."""

    name = "recorder"

    def __init__(self, solver="ipopt", refine_cfg=None):
        self.cfg = CFG
        self.policy = FixedPolicy(CFG, ROAD)
        self.sampled = SampledLFGC(CFG, ROAD, self.policy)
        self.refiner = TrajectoryRefiner(CFG, ROAD, solver=solver, refine_cfg=refine_cfg or RC)
        self.log = []

    def reset(self):
        self.sampled.reset()
        self.refiner.reset()

    def step(self, obs):
        plan = self.sampled.step(obs)
        res = self.refiner.refine(obs, plan)
        self.log.append((obs, plan, res))
        return res.plan


@pytest.fixture(scope="module", params=["ipopt", "sqpmethod"])
def recorded(request):
    rec = Recorder(solver=request.param)
    sc = leader_follower_scenario("b")
    result = run_episode(sc, rec, driver_policy=rec.policy)
    return rec, result


def _reintegrate(s0, controls):
    out = [np.asarray(s0, float)]
    for u in controls[:-1]:
        out.append(euler_step(out[-1], u, DT, CFG.library.bicycle))
    return np.array(out)


# ------------------------------------------------------------------------ NLP solution
def test_episode_refines_every_step(recorded):
    rec, result = recorded
    assert result.outcome == "success"
    assert result.merge_slot == LF_CASES["b"][1]
    assert all(not r.fallback for _, _, r in rec.log), [r.reason for _, _, r in rec.log]
    assert rec.refiner.stats["calls"] == len(rec.log)
    assert rec.refiner.stats["fallbacks"] == 0


def test_dynamics_residual(recorded):
    rec, _ = recorded
    for _, _, res in rec.log:
        again = _reintegrate(res.states[0], res.controls)
        assert np.max(np.abs(again - res.states)) <= 1e-6
        # The NLP's own multiple-shooting nodes agree with the re-integration too.
        S, _ = rec.refiner.unpack(res.z)
        assert np.max(np.abs(again[::rec.refiner.sub] - S)) <= 1e-6


def test_initial_state_continues_previous_plan(recorded):
    rec, _ = recorded
    for (obs, _, res), (obs_next, _, _) in zip(rec.log[:-1], rec.log[1:]):
        j = CFG.library.substeps
        np.testing.assert_allclose(obs_next.ego, res.plan.plan_states[j], atol=1e-9)
        np.testing.assert_allclose(res.states[0, :2], obs.ego[:2], atol=1e-9)


def test_bounds_respected(recorded):
    rec, _ = recorded
    rc = rec.refiner.rc
    v_lo, v_hi = CFG.library.ego_v_limits
    for _, _, res in rec.log:
        a, delta = res.controls[:, 0], res.controls[:, 1]
        assert np.all(a >= rc.a_bounds[0] - 1e-6) and np.all(a <= rc.a_bounds[1] + 1e-6)
        assert np.all(np.abs(delta) <= rc.delta_max + 1e-6)
        assert np.all(np.abs(np.diff(a)) / DT <= rc.jerk_max + 1e-4)
        assert np.all(np.abs(np.diff(delta)) / DT <= rc.steer_rate_max + 1e-4)
        v = res.states[:, 2]
        assert np.all(v >= v_lo - 1e-6) and np.all(v <= v_hi + 1e-6)


def test_acceleration_continuous_across_replans(recorded):
    rec, _ = recorded
    rc = rec.refiner.rc
    j = CFG.library.substeps
    for (_, _, r0), (_, _, r1) in zip(rec.log[:-1], rec.log[1:]):
        jump = abs(r1.controls[0, 0] - r0.controls[j, 0])
        assert jump <= rc.jerk_max * DT + 1e-6


def test_collision_and_road_constraints(recorded):
    rec, _ = recorded
    ch = CFG.geometry.c_half
    for obs, plan, res in rec.log:
        x, y, psi = res.states[1:, 0], res.states[1:, 1], res.states[1:, 3]
        assert ROAD.box_on_road(x, y, psi, *ch).all()
        preds = fine_predictions(plan.diagnostics.predictions, CFG, len(res.states))
        m = len(obs.interacting)
        probs = [plan.diagnostics.beliefs[i] for i in obs.interacting_ids]
        for k in range(m):
            for r, pr in enumerate((probs[k], 1.0 - probs[k])):
                if pr <= CFG.controller.epsilon / m:
                    continue
                hit = boxes_overlap(x, y, psi, ch, preds[k, r, 1:, 0], obs.interacting[k, 1],
                                    0.0, ch)
                assert not hit.any(), (obs.time, k, r)


def test_cost_not_worse_than_warm_start(recorded):
    rec, _ = recorded
    for _, _, res in rec.log:
        assert np.isfinite(res.cost_refined)
        assert res.cost_refined <= res.cost_warm + 1e-9
        assert res.cost_refined == pytest.approx(rec.refiner.cost(res.z, res.p), abs=1e-12)
        # and smoother than the sampled plan it refines
        assert res.cost_refined < res.cost_sampled


def test_lane_change_completion_is_physical(recorded):
    """Where the copied bookkeeping says 'merged', the refined ego is in the target lane."""
    rec, result = recorded
    yt = ROAD.lane_center(ROAD.target_lane)
    tol = rec.refiner.rc.lane_tol
    for _, plan, res in rec.log:
        ps = res.plan.plan_states
        np.testing.assert_array_equal(ps[:, 6:], plan.plan_states[:, 6:])
        merged = (ps[:, 6] < 0) & (np.rint(ps[:, 7]) == ROAD.target_lane)
        merged[0] = False
        assert np.all(np.abs(ps[merged, 1] - yt) <= tol + 1e-6)
    assert abs(result.ego[-1, 1] - yt) <= tol + 1e-6


def test_plan_states_match_bicycle(recorded):
    rec, _ = recorded
    p = CFG.library.bicycle
    for _, _, res in rec.log:
        ps = res.plan.plan_states
        beta = slip_angle(res.controls[:, 1], p)
        v, psi = res.states[:, 2], res.states[:, 3]
        np.testing.assert_allclose(ps[:, 2], v * np.cos(psi + beta), atol=1e-12)
        np.testing.assert_allclose(ps[:, 3], v * np.sin(psi + beta), atol=1e-12)
        # model accelerations agree with finite differences of the velocities
        np.testing.assert_allclose(ps[:-1, 4], np.diff(ps[:, 2]) / DT, atol=0.2)
        np.testing.assert_allclose(ps[:-1, 5], np.diff(ps[:, 3]) / DT, atol=0.2)
        tr = res.plan.trajectory
        for key in ("t", "x", "y", "vx", "vy", "ax", "ay", "v", "psi", "a", "delta"):
            assert len(tr[key]) == len(ps)


def test_bicycle_to_planning_straight():
    T = 5
    states = np.column_stack([np.arange(T) * 2.5, np.zeros(T), np.full(T, 25.0), np.zeros(T)])
    controls = np.column_stack([np.full(T, 1.5), np.zeros(T)])
    book = np.column_stack([np.full(T, -1.0), np.zeros(T)])
    ps = bicycle_to_planning(states, controls, DT, CFG.library.bicycle, book)
    np.testing.assert_allclose(ps[:, 2], 25.0)
    np.testing.assert_allclose(ps[:, 3], 0.0)
    np.testing.assert_allclose(ps[:, 4], 1.5)
    np.testing.assert_allclose(ps[:, 5], 0.0)
    np.testing.assert_array_equal(ps[:, 6:], book)


# ------------------------------------------------------------------ fine predictions
def test_fine_predictions_exact_with_speed_limits():
    lib = CFG.library
    lo, hi = lib.highway_v_limits
    profiles = np.array([[2.0, 2.0, -4.0, 0.0], [-4.0, -4.0, -4.0, 2.0]])
    starts = np.array([[0.0, 33.0], [10.0, 12.0]])  # first hits v_max, second v_min
    T = lib.N * lib.substeps + 1
    pred = np.zeros((1, 2, lib.N + 1, 2))
    fine = np.zeros((2, T, 2))
    for r in range(2):
        x, v = starts[r]
        pred[0, r, 0] = x, v
        for tau in range(lib.N):
            for j in range(lib.substeps + 1):
                i = tau * lib.substeps + j
                if i < T:
                    fine[r, i] = longitudinal_step(x, v, profiles[r, tau], j * DT, lo, hi)
            x, v = longitudinal_step(x, v, profiles[r, tau], lib.dT, lo, hi)
            pred[0, r, tau + 1] = x, v
    out = fine_predictions(pred, CFG, T)
    np.testing.assert_allclose(out[0], fine, atol=1e-9)
    assert fine_predictions(np.zeros((0, 2, lib.N + 1, 2)), CFG, T).shape == (0, 2, T, 2)


# ------------------------------------------------------------------------- fallback
@pytest.fixture(scope="module")
def one_step():
    rec = Recorder()
    sc = leader_follower_scenario("b")
    rec.reset()
    from lfgc_opt.controller import Observation
    from lfgc_opt.trajectories import initial_ego_state

    obs = Observation(
        time=0.0, ego=initial_ego_state(sc.ego_x, 0.0, sc.ego_v),
        interacting=np.array([[v.x, ROAD.lane_center(v.lane), v.v] for v in sc.vehicles]),
        interacting_ids=tuple(v.vehicle_id for v in sc.vehicles),
    )
    plan = rec.sampled.step(obs)
    return obs, plan


def _assert_fallback(refiner, obs, plan, fragment):
    before = refiner.stats["fallbacks"]
    res = refiner.refine(obs, plan)
    assert res.fallback
    assert fragment in res.reason
    assert res.plan is plan
    assert np.isnan(res.cost_refined)
    assert refiner.stats["fallbacks"] == before + 1
    return res


def test_fallback_when_solver_raises(one_step, monkeypatch):
    obs, plan = one_step
    ref = TrajectoryRefiner(CFG, ROAD, refine_cfg=RC)

    def boom(**kwargs):
        raise RuntimeError("forced failure")

    monkeypatch.setattr(ref, "_solver", boom)
    res = _assert_fallback(ref, obs, plan, "solver_error")
    assert "forced failure" in res.reason
    assert res.info()["fallback"] is True


def test_fallback_when_iteration_limit_zero(one_step):
    obs, plan = one_step
    ref = TrajectoryRefiner(CFG, ROAD, refine_cfg=RefineConfig(max_iter_ipopt=0))
    _assert_fallback(ref, obs, plan, "solver_status")


@pytest.mark.parametrize("solver", ["ipopt", "sqpmethod"])
def test_fallback_when_infeasible(one_step, monkeypatch, solver):
    obs, plan = one_step
    ref = TrajectoryRefiner(CFG, ROAD, solver=solver, refine_cfg=RC)
    original = ref.prepare

    def impossible(o, p):
        prob = original(o, p)
        prob.lbx[4 * (ref.n_knots - 1)] = 1e4  # final x beyond any reachable distance
        prob.ubx[4 * (ref.n_knots - 1)] = 1e4 + 1.0
        return prob

    monkeypatch.setattr(ref, "prepare", impossible)
    res = _assert_fallback(ref, obs, plan, "")
    assert res.reason.startswith(("solver_status", "infeasible", "time_budget"))


def test_fallback_when_time_budget_exceeded(one_step):
    obs, plan = one_step
    ref = TrajectoryRefiner(CFG, ROAD, solver="sqpmethod",
                            refine_cfg=RefineConfig(time_budget=1e-7))
    _assert_fallback(ref, obs, plan, "time_budget")


def test_verify_rejects_new_collision_and_bad_dynamics(one_step):
    obs, plan = one_step
    ref = TrajectoryRefiner(CFG, ROAD, refine_cfg=RC)
    res = ref.refine(obs, plan)
    assert not res.fallback
    prob = ref.prepare(obs, plan)
    ok, why, _ = ref.verify(res.states, res.controls, prob)
    assert ok, why
    # a perturbed state breaks the Euler consistency
    bad = res.states.copy()
    bad[20, 0] += 1e-3
    ok, why, _ = ref.verify(bad, res.controls, prob)
    assert not ok and "dynamics" in why
    # an included role predicted onto the refined path, where the sampled plan is "safe"
    prob = ref.prepare(obs, plan)
    prob.sampled_checks = ref.sampled_safety(prob)
    k = int(np.flatnonzero(prob.included.ravel())[0])
    prob.obs_x[k], prob.obs_y[k] = res.states[:, 0], res.states[:, 1]
    prob.sampled_checks["inter"][:] = 0
    ok, why, _ = ref.verify(res.states, res.controls, prob)
    assert not ok and "collision" in why
    # a control outside the bounds (states re-integrated so the dynamics still hold)
    u = res.controls.copy()
    u[5:, 0] = ref.rc.a_bounds[1] + 1.0
    st = _reintegrate(res.states[0], u)
    ok, why, _ = ref.verify(st, u, ref.prepare(obs, plan))
    assert not ok and "bounds" in why


def test_fallback_when_verification_fails(one_step, monkeypatch):
    obs, plan = one_step
    ref = TrajectoryRefiner(CFG, ROAD, refine_cfg=RC)
    monkeypatch.setattr(ref, "verify", lambda s, u, p: (False, "road", {}))
    _assert_fallback(ref, obs, plan, "verify: road")


# ------------------------------------------------------------------------ variants
def test_make_controller_names():
    for name in VARIANTS:
        c = make_controller(name, CFG, ROAD, policy=FixedPolicy(CFG, ROAD))
        assert c.name == name
        # the configuration given (RefineConfig.merge_room None keeps the configuration's
        # room, for the refined and, since session 9, the optimised variant; the
        # optimised variant adds its cut-in hypothesis, OptimisedConfig.cut_in, its
        # terminal condition, the hold-speed hypothesis and no aborts from the target lane)
        assert hasattr(c, "step") and hasattr(c, "reset")
        if name == "optimised":
            assert c.cfg.controller.cut_in == 1.0
            assert c.cfg == replace(CFG, controller=replace(
                CFG.controller, cut_in=1.0, terminal_lane_change=True, terminal_waiting=True,
                hold_speed_ahead=True, abort_from_target_lane=False))
        else:
            assert c.cfg is CFG
    assert isinstance(make_controller("refined-sqp", CFG, ROAD), RefinedLFGC)
    assert make_controller("refined-sqp", CFG, ROAD).refiner.solver_name == "sqpmethod"


def test_make_controller_unknown_name():
    with pytest.raises(LFGCInputError) as err:
        make_controller("refined-osqp", CFG, ROAD)
    msg = str(err.value)
    assert "refined-osqp" in msg
    for name in VARIANTS:
        assert name in msg


def test_bad_refiner_arguments():
    with pytest.raises(LFGCInputError):
        TrajectoryRefiner(CFG, ROAD, solver="snopt")
    with pytest.raises(LFGCInputError):
        TrajectoryRefiner(CFG, ROAD, refine_cfg=RefineConfig(dt_ctrl=0.15))
    with pytest.raises(LFGCInputError):
        RefineConfig(jerk_max=-1.0)
    with pytest.raises(LFGCInputError):
        RefineConfig(path_samples="some")


@pytest.mark.parametrize("case", ["b", "d"])
def test_refined_controller_episode_fast(case):
    """RefinedLFGC with the fixed policy: same success and slot, smoother, info filled."""
    pol = FixedPolicy(CFG, ROAD)
    sc = leader_follower_scenario(case)
    base = run_episode(sc, make_controller("sampled", CFG, ROAD, pol), driver_policy=pol)
    ctrl = make_controller("refined-sqp", CFG, ROAD, pol, refine_cfg=RC)
    res = run_episode(sc, ctrl, driver_policy=pol, keep_diagnostics=True)
    assert res.outcome == base.outcome == "success"
    assert res.merge_slot == LF_CASES[case][1]
    for d in res.diagnostics:
        info = d.info["refine"]
        assert set(info) >= {"solver", "status", "iterations", "solve_time", "fallback",
                             "reason", "cost_sampled", "cost_refined"}
        assert info["solver"] == "sqpmethod"
        assert d.compute_time >= info["solve_time"]
    m_s, m_r = ride_metrics(base.ego, DT), ride_metrics(res.ego, DT)
    assert m_r["jerk_rms"] < 0.7 * m_s["jerk_rms"]


def test_refined_episode_without_interacting_vehicles():
    """m = 0: only constant-speed environment vehicles (and none at all)."""
    from lfgc_opt.sim.simulator import Scenario, VehicleSpec

    pol = FixedPolicy(CFG, ROAD)
    env = (VehicleSpec(1, 5.0, 25.0, lane=1, driver="constant", interacting=False),
           VehicleSpec(2, -20.0, 26.0, lane=2, driver="constant", interacting=False))
    for vehicles in (env, ()):
        sc = Scenario("env-only", 0.0, 25.0, vehicles, road=ROAD, duration=15.0)
        res = run_episode(sc, make_controller("refined-ipopt", CFG, ROAD, pol, refine_cfg=RC),
                          driver_policy=pol, keep_diagnostics=True)
        assert res.outcome == "success"
        assert not any(d.info["refine"]["fallback"] for d in res.diagnostics)


def test_refined_episode_near_lane_end_never_less_safe():
    """A short acceleration lane: the ego brakes and merges behind three leaders close to
    the lane end, at low speed. Some steps fall back (the library's low-speed lane change
    needs more steering than the refiner allows); none collides or leaves the road."""
    from lfgc_opt.road import MergeRoad
    from lfgc_opt.sim.simulator import Scenario, VehicleSpec

    road = MergeRoad(accel_lane_end=140.0)
    pol = FixedPolicy(CFG, road)
    sc = Scenario("short", 0.0, 25.0, tuple(
        VehicleSpec(i + 1, x, 25.0, lane=1, driver="leader")
        for i, x in enumerate((-8.0, -28.0, -48.0))), road=road, duration=20.0)
    ctrl = make_controller("refined-sqp", CFG, road, pol, refine_cfg=RC)
    res = run_episode(sc, ctrl, driver_policy=pol, keep_diagnostics=True)
    assert res.outcome == "success"
    assert res.merge_slot == 3
    ch = CFG.geometry.c_half
    # the executed c-zones stay on the road (pose psi is the course, close to the yaw)
    assert road.box_on_road(res.ego[:, 0], res.ego[:, 1], res.ego[:, 3], ch[0] - 0.5,
                            ch[1] - 0.1).all()
    assert ctrl.refiner.stats["calls"] == len(res.diagnostics)


@pytest.mark.slow
def test_refined_controller_episode_exact_game():
    """The paper's case (b) with the exact game for the controller and the drivers."""
    sc = leader_follower_scenario("b")
    res = run_episode(sc, make_controller("refined-ipopt", CFG, ROAD, refine_cfg=RC),
                      keep_diagnostics=True)
    assert res.outcome == "success"
    assert res.merge_slot == LF_CASES["b"][1]
    assert not any(d.info["refine"]["fallback"] for d in res.diagnostics)


# -------------------------------------------------------------------------- metrics
def test_ride_metrics_known_signals():
    t = np.arange(0, 5.0001, DT)
    straight = np.column_stack([25 * t, np.zeros_like(t), np.full_like(t, 25.0),
                                np.zeros_like(t)])
    m = ride_metrics(straight, DT)
    assert m["jerk_rms"] == pytest.approx(0.0, abs=1e-9)
    assert m["lat_acc_rms"] == pytest.approx(0.0, abs=1e-9)
    # constant acceleration: a = 2, no jerk
    v = 20 + 2 * t
    ramp = np.column_stack([np.zeros_like(t), np.zeros_like(t), v, np.zeros_like(t)])
    m = ride_metrics(ramp, DT)
    assert m["acc_long_rms"] == pytest.approx(2.0)
    assert m["jerk_rms"] == pytest.approx(0.0, abs=1e-9)
    # an acceleration step 0 -> 2 m/s^2: one jerk sample of 2 / dt
    a = np.where(t[:-1] >= 2.0, 2.0, 0.0)
    v = 20 + np.concatenate([[0.0], np.cumsum(a) * DT])
    step = np.column_stack([np.zeros_like(t), np.zeros_like(t), v, np.zeros_like(t)])
    m = ride_metrics(step, DT)
    assert m["jerk_peak"] == pytest.approx(2.0 / DT)
    n_j = len(t) - 2
    assert m["jerk_rms"] == pytest.approx(np.sqrt((2.0 / DT) ** 2 / n_j))
    # a circle at constant speed: lateral acceleration v * omega
    omega = 0.1
    circ = np.column_stack([np.zeros_like(t), np.zeros_like(t), np.full_like(t, 20.0),
                            omega * t])
    m = ride_metrics(circ, DT)
    assert m["lat_acc_rms"] == pytest.approx(20.0 * omega)
    assert m["jerk_rms"] == pytest.approx(0.0, abs=1e-9)
    assert np.isnan(ride_metrics(np.zeros((2, 4)), DT)["jerk_rms"])


def test_step_time_stats():
    s = step_time_stats([0.001, 0.002, 0.003, 0.010])
    assert s["median_ms"] == pytest.approx(2.5)
    assert s["p90_ms"] == pytest.approx(np.percentile([1, 2, 3, 10], 90))
    assert np.isnan(step_time_stats([])["median_ms"])


def test_random_scenarios_seeded_and_valid():
    a, b = random_scenarios(5, seed=3), random_scenarios(5, seed=3)
    assert [s.vehicles for s in a] == [s.vehicles for s in b]
    assert [s.vehicles for s in a] != [s.vehicles for s in random_scenarios(5, seed=4)]
    for sc in a:
        game = [v for v in sc.vehicles if v.interacting]
        assert 1 <= len(game) <= 3
        assert all(v.driver in ("leader", "follower") and v.lane == 1 for v in game)
        xs = [v.x for v in game]
        assert all(x0 - x1 >= 16.0 - 1e-9 for x0, x1 in zip(xs, xs[1:]))
