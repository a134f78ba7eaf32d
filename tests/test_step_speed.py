"""The sampled step's fast paths give the same numbers, bit for bit, as the plain ones
(issue #15 item 3): each test runs both code paths on the same inputs."""

from __future__ import annotations

import numpy as np
import pytest

import lfgc_opt.controller as controller
from lfgc_opt.config import LFGCConfig
from lfgc_opt.controller import Observation, SampledLFGC, fine_positions
from lfgc_opt.learning.learned import LearnedPolicy
from lfgc_opt.policies import Policy
from lfgc_opt.reward import overlap_interval
from lfgc_opt.sim.scenarios import LF_ROAD
from lfgc_opt.trajectories import acceleration_profiles

CFG = LFGCConfig()


class _Plain(Policy):
    """The learned policy behind the plain interface: not declared pure (no memo), no
    stacked pass of its own (the base class's, which calls :meth:`first_controls`)."""

    name = "plain"

    def __init__(self, inner):
        super().__init__(inner.cfg, inner.road)
        self.inner = inner
        self.calls = 0

    def choose(self, pair_states, role):
        return self.inner.choose(pair_states, role)

    def first_controls(self, leader_pairs, follower_pairs):
        self.calls += 1
        return self.inner.first_controls(leader_pairs, follower_pairs)


class _Counting(_Plain):
    pure = True


@pytest.fixture(scope="module")
def learned():
    return LearnedPolicy.from_package(CFG, LF_ROAD)


def _observation(dx, v_k, ego_x=60.0, ego_v=22.0):
    ego = np.array([ego_x, LF_ROAD.lane_center(0), ego_v, 0.0, 0.0, 0.0, -1.0, 0.0])
    inter = np.column_stack([ego_x + np.asarray(dx, float), np.full(len(dx), 3.7),
                             np.asarray(v_k, float)])
    return Observation(time=0.0, ego=ego, interacting=inter,
                       interacting_ids=tuple(range(1, len(dx) + 1)))


def _diagnostics(ctrl, observations):
    out = []
    for obs in observations:
        ctrl.reset()
        plan = ctrl.step(obs)
        d = plan.diagnostics
        out.append((d.chosen, d.fallback, bool(d.info.get("emergency")), d.beliefs,
                    d.objective.tobytes(), d.safety_probability.tobytes(),
                    d.feasible.tobytes(), d.predictions.tobytes(),
                    plan.plan_states.tobytes(), plan.first_control.tobytes()))
    return out


def test_memo_and_stacked_pass_decide_bitwise_as_the_plain_path(learned):
    """Both roles in one stacked pass plus the predictions memo against the learned policy
    behind the plain interface, on normal steps and on fallback steps (a car alongside at
    the ego's speed near the lane end: the footprint rescoring asks the same questions
    again, the memo answers them)."""
    obs = [_observation([-20.0, 5.0, 30.0], [22.0, 23.0, 21.0]),
           _observation([0.5, -9.0], [22.0, 22.0], ego_x=LF_ROAD.accel_lane_end - 25.0,
                        ego_v=20.0),
           _observation([1.0], [24.0], ego_x=LF_ROAD.accel_lane_end - 30.0)]
    controller._PREDICTION_MEMO.clear()
    fast = _diagnostics(SampledLFGC(CFG, LF_ROAD, learned), obs)
    plain_policy = _Plain(learned)
    plain = _diagnostics(SampledLFGC(CFG, LF_ROAD, plain_policy), obs)
    assert any(f[1] or f[2] for f in fast), "no fallback step: the memo path is not exercised"
    assert fast == plain
    assert plain_policy.calls > 0


def test_memo_answers_only_the_same_question(learned):
    """A pure policy is asked once for the same inputs (equal copies, not the same
    objects); the answer is a copy; one input changed by one ulp is a new question."""
    pol = _Counting(learned)
    ctrl = SampledLFGC(CFG, LF_ROAD, pol)
    from lfgc_opt.trajectories import build_ego_library

    obs = _observation([-15.0, 10.0], [22.0, 23.0])
    lib = build_ego_library(obs.ego, CFG.library, LF_ROAD)
    ego = lib.plan_states()[0, lib.valid[0]]
    controller._PREDICTION_MEMO.clear()
    first = ctrl.predict_interacting(ego, obs.interacting)
    calls = pol.calls
    assert calls == CFG.library.N  # one stacked call per predicted step
    again = ctrl.predict_interacting(ego.copy(), obs.interacting.copy())
    assert pol.calls == calls
    assert again.tobytes() == first.tobytes() and again is not first
    again[...] = 0.0  # the caller's copy: the memo keeps its own
    assert ctrl.predict_interacting(ego, obs.interacting).tobytes() == first.tobytes()
    moved = obs.interacting.copy()
    moved[0, 0] = np.nextafter(moved[0, 0], np.inf)
    ctrl.predict_interacting(ego, moved)
    assert pol.calls == 2 * calls
    # A policy that is not declared pure is asked every time.
    plain = _Plain(learned)
    ctrl_plain = SampledLFGC(CFG, LF_ROAD, plain)
    ctrl_plain.predict_interacting(ego, obs.interacting)
    ctrl_plain.predict_interacting(ego, obs.interacting)
    assert plain.calls == 2 * CFG.library.N


def test_fine_positions_is_the_written_formula():
    """x + v s + (a / 2) s^2 per sub-sample, a = (v_{t+1} - v_t) / dT, bit for bit (and
    the hand value of one step: x = 0, v 10 -> 12 m/s over 1 s, s = 0.5 s: 5.5 m)."""
    rng = np.random.default_rng(3)
    x = rng.normal(0.0, 100.0, (3, 2, 17, 5))
    v = rng.uniform(0.0, 35.0, (3, 2, 17, 5))
    a = np.diff(v, axis=-1) / 1.0
    s = np.arange(10) * (1.0 / 10)
    xf = x[..., :-1, None] + v[..., :-1, None] * s + 0.5 * a[..., None] * s**2
    ref = np.concatenate([xf.reshape(*xf.shape[:-2], -1), x[..., -1:]], axis=-1)
    got = fine_positions(x, v, 1.0, 10)
    assert got.shape == ref.shape and got.tobytes() == ref.tobytes()
    one = fine_positions(np.array([[0.0, 11.0]]), np.array([[10.0, 12.0]]), 1.0, 2)
    assert one.tolist() == [[0.0, 5.25, 11.0]]
    assert fine_positions(np.zeros((2, 0, 5)), np.zeros((2, 0, 5)), 1.0, 10).shape == (2, 0, 41)


def test_overlap_interval_normal_axis_by_sign_of_the_heading():
    """The normal-axis interval taken as (min, max) of its two ends is the one chosen by
    the sign of sin(psi), bit for bit, for both signs and psi = 0."""
    rng = np.random.default_rng(5)
    dy = rng.normal(0.0, 3.0, (40, 30))
    psi = rng.normal(0.0, 0.3, (40, 30))
    psi[:, :4] = 0.0
    half_self, half_other = (2.5, 1.0), (np.full(30, 2.6), np.full(30, 1.1))
    lo, hi = overlap_interval(dy, psi, half_self, half_other)
    c, s = np.cos(psi), np.sin(psi)
    ac, as_ = np.abs(c), np.abs(s)
    a1, b1 = half_self
    a2, b2 = half_other
    rx = a1 * ac + b1 * as_ + a2
    ry = a1 * as_ + b1 * ac + b2
    ru = a1 + a2 * ac + b2 * as_
    rn = b1 + a2 * as_ + b2 * ac
    r_lo = np.maximum(-rx, (-ru - dy * s) / c)
    r_hi = np.minimum(rx, (ru - dy * s) / c)
    with np.errstate(divide="ignore", invalid="ignore"):
        below, above = (dy * c - rn) / s, (dy * c + rn) / s
    inside = np.abs(dy * c) < rn
    l4 = np.where(s == 0, np.where(inside, -np.inf, np.inf), np.where(s > 0, below, above))
    h4 = np.where(s == 0, np.where(inside, np.inf, -np.inf), np.where(s > 0, above, below))
    empty = np.abs(dy) >= ry
    ref_lo = np.where(empty, np.inf, np.maximum(r_lo, l4))
    ref_hi = np.where(empty, -np.inf, np.minimum(r_hi, h4))
    assert lo.tobytes() == ref_lo.tobytes() and hi.tobytes() == ref_hi.tobytes()


def test_acceleration_profiles_table_is_a_fresh_copy():
    """The cached table is handed out as a copy: writing to one leaves the next intact."""
    a = acceleration_profiles((-4.0, 0.0, 2.0), 4, 3)
    assert a.shape == (27, 4) and a[5].tolist() == [-4.0, 0.0, 2.0, 2.0]
    a[:] = 99.0
    b = acceleration_profiles((-4.0, 0.0, 2.0), 4, 3)
    assert b[5].tolist() == [-4.0, 0.0, 2.0, 2.0] and b.flags.writeable
