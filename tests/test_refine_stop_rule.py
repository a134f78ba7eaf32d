"""The stop-before-the-end rule inside the refinement NLP (issue 10, session 8).

The sampled controller keeps a candidate only if, from every state still in the
acceleration lane, the ego can stop before the lane end at ``emergency_decel`` with the
state's margin (:func:`lfgc_opt.controller.stop_margins`, the merge room on waiting
states). The refiner's verification applies the same rule; before session 8 the NLP did
not, so its progress term pushed the refined plan past the resting point and the
verification rejected it ("stop before the end", the first refinement fallback reason).
Each path sample now carries a sixth row, the resting point
x + hl cos(psi) + hw |sin(psi)|_s + v^2 / (2 emergency_decel), bounded by the lane end
minus the state's margin.
"""

from __future__ import annotations

import numpy as np
import pytest
from test_merge_room import blocked_then_free

from lfgc_opt.config import LFGCConfig, RefineConfig
from lfgc_opt.controller import SampledLFGC
from lfgc_opt.refine.refiner import _N_PATH_ROWS, TrajectoryRefiner
from lfgc_opt.registry import make_controller
from lfgc_opt.road import MergeRoad
from lfgc_opt.sim.simulator import run_episode

CFG = LFGCConfig()
ROAD = MergeRoad(accel_lane_end=200.0)
HL, HW = CFG.geometry.c_half  # 4.0, 1.25
DECEL = CFG.controller.emergency_decel  # 6.0


@pytest.fixture(scope="module")
def refiner():
    return TrajectoryRefiner(CFG, ROAD, refine_cfg=RefineConfig(time_budget=2.0),
                             warmup=False)


def test_the_resting_point_row_by_hand(refiner):
    # straight at 12 m/s from x = 150, psi = 0: the row at knot k is x_k + 4 + 144 / 12
    K = refiner.n_knots
    S = np.zeros((K, 4))
    S[:, 0] = 150.0 + 12.0 * 0.2 * np.arange(K)
    S[:, 2] = 12.0
    z = refiner.pack(S, np.zeros((K, 2)))
    g = np.asarray(refiner._f_g(z, np.zeros(refiner.np_))).ravel()
    base = refiner.n_dyn + refiner.n_rate
    rest = g[base + 5:base + refiner.n_path:_N_PATH_ROWS]
    assert len(rest) == len(refiner.path_idx) == K - 1
    # psi = 0: |sin|_s = sqrt(0 + 1e-6) = 1e-3, so hw adds 1.25e-3 m
    np.testing.assert_allclose(rest, S[1:, 0] + HL + HW * 1e-3 + 144.0 / (2 * DECEL),
                               atol=1e-9)


def test_the_resting_point_bound_by_hand(refiner):
    # (x, y, v, psi) of the reference on four constrained samples, margin 16 m:
    # rest = x + 4.00125 + v^2 / 12; the bound is 200 - 16 = 184 where the reference is
    # in the lane and its resting point is within 2 x 10 m of that, relaxed to the
    # reference's own resting point where it is further, +inf elsewhere.
    ref = np.array([[150.0, 0.0, 10.0, 0.0],   # rest 162.34 < 164: +inf (far)
                    [170.0, 0.0, 10.0, 0.0],   # rest 182.34: 184
                    [180.0, 0.0, 10.0, 0.0],   # rest 192.34 > 184: relaxed to it
                    [180.0, ROAD.merge_boundary_y + 1.0, 10.0, 0.0]])  # merged: +inf
    pi = np.array([2, 4, 6, 8])
    margin = np.full((1, refiner.n_fine - 1), 16.0)
    ub = refiner._resting_point_bound(ref, margin, pi)
    rest3 = 180.0 + HL + HW * 1e-3 + 100.0 / 12.0
    np.testing.assert_allclose(ub, [np.inf, 184.0, rest3, np.inf])
    # the margin is read per fine sample (pi - 1): 0 on the second one -> 200 (182.34
    # is within 20 m of 200)
    margin[0, 3] = 0.0
    assert refiner._resting_point_bound(ref, margin, pi)[1] == 200.0
    # a scalar margin, and the rule switched off
    assert refiner._resting_point_bound(ref, 0.0, pi)[1] == 200.0
    from dataclasses import replace

    off = TrajectoryRefiner(replace(CFG, controller=replace(CFG.controller,
                                                            stop_before_end=False)),
                            ROAD, warmup=False)
    assert np.isinf(off._resting_point_bound(ref, margin, pi)).all()


def test_refined_ego_waits_with_room_and_no_stop_rule_fallback():
    """A blocked target lane (a train of cars at 10 m/s), then a free one: with the merge
    room on, the refined ego stops with its room, merges, and the refiner's plans obey the
    stop rule themselves (no "stop before the end" fallback and none at all; before
    session 8, 4 of the 22 steps fell back for it, overshooting by 0.01-0.07 m)."""
    sc = blocked_then_free()
    ctrl = make_controller("refined-ipopt", CFG, ROAD, "exact",
                           refine_cfg=RefineConfig(merge_room=None, time_budget=2.0))
    r = run_episode(sc, ctrl, CFG, keep_diagnostics=True)
    assert r.outcome == "success"
    x, y, v = r.ego[:, 0], r.ego[:, 1], r.ego[:, 2]
    waiting = (y < ROAD.merge_boundary_y) & (v < 0.5)
    assert waiting.any()
    assert (x[waiting] + HL).max() <= ROAD.accel_lane_end - CFG.controller.merge_room + 0.5
    reasons = [d.info["refine"]["reason"] for d in r.diagnostics]
    assert not [s for s in reasons if "stop before the end" in s], reasons
    assert not any(d.info["refine"]["fallback"] for d in r.diagnostics), reasons
    # the sampled controller on the same scenario stops in the same place (within 2 m)
    rs = run_episode(sc, SampledLFGC(CFG, ROAD), CFG)
    ws = (rs.ego[:, 1] < ROAD.merge_boundary_y) & (rs.ego[:, 2] < 0.5)
    assert abs(x[waiting].max() - rs.ego[ws, 0].max()) < 2.0


def test_the_refiner_keeps_the_room_the_step_kept(refiner):
    """The refiner's stop margins follow the sampled step: the merge room on the waiting
    states, the plain margin where the step had to give the room up (``room_relaxed``:
    feasible candidates existed, none kept it) or fell back."""
    from lfgc_opt.controller import Observation
    from lfgc_opt.trajectories import initial_ego_state

    obs = Observation(0.0, initial_ego_state(150.0, 0.0, 12.0))
    plan = SampledLFGC(CFG, ROAD).step(obs)
    assert not plan.diagnostics.fallback and "room_relaxed" not in plan.diagnostics.info
    margin = refiner.prepare(obs, plan).stop_margin
    assert np.shape(margin) == (1, refiner.n_fine - 1) and margin.max() == 16.0
    plan.diagnostics.info["room_relaxed"] = True
    assert refiner.prepare(obs, plan).stop_margin == CFG.controller.stop_margin == 0.0
    del plan.diagnostics.info["room_relaxed"]
    plan.diagnostics.fallback = True
    assert refiner.prepare(obs, plan).stop_margin == 0.0


@pytest.mark.parametrize("j", [11, 12])
def test_a_completion_between_knots_is_pinned_from_the_knot_before(refiner, j):
    """A plan that completes its lane change at an odd fine sample (between two 0.2 s
    knots) is pinned to the target lane from the knot before that sample when the
    reference is already within the knots' tolerance there (US-101 13:97 and 25:441: the
    unpinned sample was 0.2 m off the centre and the verification rejected the refined
    plan, session 8); at an even sample from that knot itself. ``j``: the fine sample of
    a lane change at which the controller re-plans (first merged sample 30 - j)."""
    from lfgc_opt.controller import Observation
    from lfgc_opt.trajectories import LANE, LC_ELAPSED, initial_ego_state

    road = MergeRoad(accel_lane_end=400.0)
    ref = TrajectoryRefiner(CFG, road, refine_cfg=RefineConfig(time_budget=2.0),
                            warmup=False)
    p0 = SampledLFGC(CFG, road).step(Observation(0.0, initial_ego_state(100.0, 0.0, 20.0)))
    assert p0.diagnostics.lateral_plan == "change@0"
    obs = Observation(0.0, p0.plan_states[j].copy())
    plan = SampledLFGC(CFG, road).step(obs)
    st = plan.plan_states
    merged = (st[:, LC_ELAPSED] < 0) & (np.rint(st[:, LANE]) == road.target_lane)
    first = int(np.argmax(merged))
    assert first == 30 - j
    prob = ref.prepare(obs, plan)
    yt = road.lane_center(road.target_lane)
    tol = 0.8 * ref.rc.lane_tol
    pinned = [k for k in range(1, ref.n_knots)
              if prob.lbx[4 * k + 1] == pytest.approx(yt - tol)
              and prob.ubx[4 * k + 1] == pytest.approx(yt + tol)]
    assert pinned == list(range(first // ref.sub, ref.n_knots))
    # the reference is within the tolerance at the knot before the odd sample
    assert abs(prob.ref[(first // ref.sub) * ref.sub, 1] - yt) <= tol
    res = ref.refine(obs, plan)
    assert not res.fallback, res.reason


def test_the_stop_rule_is_verified_to_the_nlp_feasibility_tolerance(refiner):
    """The verification holds the stop rule to ``RefineConfig.feas_tol``, like the NLP
    row that carries it. An ego at rest where the merge room binds exactly (x = 185 m:
    room min(16, 200 - 185 - 4) = 11 m, resting point 189 m = the bound) and a plan that
    creeps forward by 8e-8 m (a = 1e-8 m/s^2 over the 4 s) is accepted; strictly, a gap
    plan standing at the room's limit failed for 1e-7 m (optimised, dense_slow: 18 % of
    the steps fell back for it). Creeping 1 mm forward (a = 1.25e-4) is rejected."""
    from lfgc_opt.controller import Observation
    from lfgc_opt.trajectories import initial_ego_state

    # a car standing beside the ego blocks the lane change: the plan waits
    beside = np.array([[185.0, ROAD.lane_center(1), 0.0, 0.0]])
    obs = Observation(0.0, initial_ego_state(185.0, 0.0, 0.0), environment=beside)
    plan = SampledLFGC(CFG, ROAD).step(obs)
    d = plan.diagnostics
    assert not d.fallback and "room_relaxed" not in d.info and d.lateral_plan == "keep"
    prob = refiner.prepare(obs, plan)
    assert np.max(prob.stop_margin) == pytest.approx(11.0)
    prob.u_prev = np.zeros(2)
    verdicts = {}
    for a in (1e-8, 1.25e-4):
        U = np.zeros((refiner.n_knots, 2))
        U[:, 0] = a
        states = refiner.rollout(prob.s0, U)
        ok, why, checks = refiner.verify(states, refiner.fine_controls(U), prob)
        verdicts[a] = (ok, why, checks["stop_overshoot"])
    ok, why, over = verdicts[1e-8]
    assert 0.0 < over <= RefineConfig().feas_tol and ok, verdicts
    ok, why, over = verdicts[1.25e-4]
    assert over == pytest.approx(1e-3, rel=0.05) and not ok, verdicts
    assert why.startswith("stop before the end"), why
