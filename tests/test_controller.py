"""Tests of lfgc_opt.controller: the sampled chance-constrained MPC (eq. (22)
`eq:opt_expect_reward`).

Most tests use a fixed-response policy (leader: full throttle, follower: full braking) so
that predictions are known in closed form and the tests are fast; two use the exact game
with one interacting vehicle (~1 s per step).
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from lfgc_opt.config import ControllerConfig, LFGCConfig
from lfgc_opt.controller import Observation, Plan, SampledLFGC, lateral_plan_names
from lfgc_opt.dynamics import longitudinal_step
from lfgc_opt.estimator import RoleEstimator
from lfgc_opt.policies import ExactGamePolicy, Policy
from lfgc_opt.reward import boxes_overlap, discount_weights, own_step_reward
from lfgc_opt.road import MergeRoad
from lfgc_opt.trajectories import LC_ELAPSED, VY, Y, build_ego_library, initial_ego_state
from lfgc_opt.validation import LFGCInputError

CFG = LFGCConfig()
COARSE_CFG = replace(CFG, controller=replace(CFG.controller, fine_safety_check=False))
ROAD = MergeRoad()
W = ROAD.lane_width
N = CFG.library.N
K = CFG.library.n_ego_trajectories
A_LEADER, A_FOLLOWER = 2.0, -4.0


class FixedPolicy(Policy):
    """Leader: always the +2 profile; follower: always the -4 profile."""

    name = "fixed"

    def __init__(self, cfg, road):
        super().__init__(cfg, road)
        self.calls = 0

    def choose(self, pair_states, role):
        ps = self._check(pair_states)
        self.calls += 1
        idx = len(self.profiles) - 1 if role in (0, "leader") else 0
        return np.full(len(ps), idx)


def fixed_controller(cfg=CFG, road=ROAD):
    return SampledLFGC(cfg, road, policy=FixedPolicy(cfg, road))


def _check_plan(plan: Plan, m: int, ego):
    d = plan.diagnostics
    assert isinstance(plan, Plan)
    assert d.objective.shape == (K,)
    assert d.safety_probability.shape == (K,)
    assert d.feasible.shape == (K,) and d.feasible.dtype == bool
    assert d.predictions.shape == (m, 2, N + 1, 2)
    assert d.n_interacting == m
    assert 0 <= d.chosen < K
    assert np.isfinite(d.objective[d.chosen])
    assert plan.plan_states.shape == (41, 8)
    assert plan.first_control.shape == (2,)
    assert plan.first_control[0] == plan.trajectory["a"][0]
    assert plan.first_control[1] == plan.trajectory["delta"][0]
    assert d.compute_time > 0.0
    for key in ("t", "x", "y", "vx", "vy", "v", "psi", "a", "delta"):
        assert plan.trajectory[key].shape == (41,), key
    lib = plan.library  # control-period samples; the plan is the chosen one resampled finely
    assert lib is not None and lib.valid[0, d.chosen]
    np.testing.assert_allclose(plan.plan_states[::CFG.library.substeps],
                               lib.plan_states()[0, d.chosen], rtol=0, atol=1e-9)
    idx = [0, 1, 2, 3, 5]  # x, y, vx, vy, ay (ax is the first profile level)
    np.testing.assert_allclose(plan.plan_states[0, idx], np.asarray(ego)[idx], atol=1e-12)
    names = lateral_plan_names(ego, CFG, ROAD)
    assert d.lateral_plan == names[d.chosen // lib.n_profiles]


# ---------------------------------------------------------------- 0 interacting vehicles
def test_open_road_no_fallback_and_lane_change_soon():
    ctrl = SampledLFGC(CFG, ROAD)  # exact policy, never called with m = 0
    ego = initial_ego_state(0.0, 0.0, 25.0)
    plan = ctrl.step(Observation(0.0, ego))
    d = plan.diagnostics
    _check_plan(plan, 0, ego)
    assert not d.fallback
    assert d.beliefs == {}
    assert d.feasible[d.chosen]
    assert d.lateral_plan in ("change@0", "change@1")
    # every valid candidate that stays on the road is feasible with m = 0
    assert d.feasible.sum() > 100
    np.testing.assert_array_equal(d.safety_probability, 0.0)


def test_open_road_objective_is_the_discounted_own_reward():
    ctrl = fixed_controller()
    ego = initial_ego_state(10.0, 0.0, 22.0)
    plan = ctrl.step(Observation(0.0, ego))
    lib = build_ego_library(ego, CFG.library, ROAD)  # control-period samples
    sl = slice(1, None)
    own = own_step_reward(lib.x[0, :, sl], lib.y[0, :, sl], lib.speed[0, :, sl],
                          lib.heading[0, :, sl], CFG, ROAD, CFG.reward.ego_desired_speed)
    expected = own @ discount_weights(CFG.reward, N)
    np.testing.assert_allclose(plan.diagnostics.objective, expected, atol=1e-9)
    assert plan.diagnostics.chosen == int(np.argmax(expected))
    assert ctrl.policy.calls == 0


def test_merged_ego_keeps_lane():
    ctrl = fixed_controller()
    plan = ctrl.step(Observation(0.0, initial_ego_state(0.0, W, 25.0, lane=1)))
    d = plan.diagnostics
    assert d.lateral_plan == "keep"
    assert not d.fallback
    assert np.isneginf(d.objective[27:]).all()
    assert not d.feasible[27:].any()


def test_mid_lane_change_continues_on_open_road():
    ego = initial_ego_state(50.0, 1.0, 25.0)
    ego[VY], ego[LC_ELAPSED] = 1.5, 1.0
    plan = fixed_controller().step(Observation(0.0, ego))
    assert plan.diagnostics.lateral_plan == "continue"
    assert plan.trajectory["y"][-1] == pytest.approx(W)


# ----------------------------------------------------------------- 1 interacting vehicle
def test_one_vehicle_with_the_exact_game():
    ctrl = SampledLFGC(CFG, ROAD)
    assert isinstance(ctrl.policy, ExactGamePolicy)
    ego = initial_ego_state(0.0, 0.0, 25.0)
    obs = Observation(0.0, ego, np.array([[-12.0, W, 25.0]]), (7,))
    plan = ctrl.step(obs)
    d = plan.diagnostics
    _check_plan(plan, 1, ego)
    assert d.beliefs == {7: 0.5}
    assert not d.fallback
    # predictions start at the observed state; under the leader role the exact game's
    # closed loop accelerates, under the follower role it brakes first (see test_game)
    np.testing.assert_allclose(d.predictions[0, :, 0], [[-12.0, 25.0], [-12.0, 25.0]])
    assert d.predictions[0, 0, 1, 1] > d.predictions[0, 1, 1, 1]
    # the chosen plan meets the chance constraint
    assert d.safety_probability[d.chosen] >= 1 - CFG.controller.epsilon


def test_beliefs_follow_the_observed_role():
    ctrl = fixed_controller()
    ego = initial_ego_state(0.0, 0.0, 25.0)
    plan = ctrl.step(Observation(0.0, ego, np.array([[-30.0, W, 25.0]]), (3,)))
    pred = plan.diagnostics.predictions[0]  # (2, N+1, 2)
    # exact closed-form predictions of the fixed policy
    x_l, v_l = longitudinal_step(-30.0, 25.0, A_LEADER, 1.0, *CFG.library.highway_v_limits)
    x_f, v_f = longitudinal_step(-30.0, 25.0, A_FOLLOWER, 1.0, *CFG.library.highway_v_limits)
    np.testing.assert_allclose(pred[0, 1], [x_l, v_l])
    np.testing.assert_allclose(pred[1, 1], [x_f, v_f])
    # the vehicle then moves as the leader predicted
    ego1 = plan.plan_states[CFG.library.substeps]
    plan = ctrl.step(Observation(1.0, ego1, np.array([[float(x_l), W, float(v_l)]]), (3,)))
    assert plan.diagnostics.beliefs[3] > 0.99
    # a new vehicle id starts from the prior; a vanished one is forgotten
    plan = ctrl.step(Observation(2.0, plan.plan_states[10], np.array([[0.0, 2 * W, 25.0]]),
                                 (4,)))
    assert plan.diagnostics.beliefs == {4: 0.5}
    assert set(ctrl.estimators) == {4}
    ctrl.reset()
    assert ctrl.estimators == {} and ctrl._pending == {}


# ------------------------------------------------------------------------------ fallback
def test_fallback_when_every_candidate_is_unsafe_environment_alongside():
    ctrl = fixed_controller()
    ego = initial_ego_state(290.0, 0.0, 25.0)  # 10 m before the end at 25 m/s
    env = np.array([[290.0, W, 25.0, 0.0]])  # a car alongside in the target lane
    plan = ctrl.step(Observation(0.0, ego, environment=env))
    d = plan.diagnostics
    _check_plan(plan, 0, ego)
    assert d.fallback
    assert not d.feasible.any()


def test_fallback_when_every_candidate_is_unsafe_vehicle_alongside():
    ctrl = fixed_controller()
    ego = initial_ego_state(290.0, 0.0, 25.0)
    plan = ctrl.step(Observation(0.0, ego, np.array([[290.0, W, 25.0]]), (1,)))
    d = plan.diagnostics
    _check_plan(plan, 1, ego)
    assert d.fallback
    assert not d.feasible.any()
    # lexicographic choice: road/environment-safe first, then safety probability, objective
    assert np.isfinite(d.objective[d.chosen])
    best_sp = d.safety_probability[plan.library.valid[0]].max()
    assert d.safety_probability[d.chosen] == best_sp


# ----------------------------------------------------------------- chance constraint
def _independent_safety(ctrl, obs, beliefs):
    """sum_k sum_l P_k(l) 1[pair safe for tau = 1..N] from general oriented boxes, the
    fixed policy's closed-form predictions and the road test."""
    lib = build_ego_library(obs.ego, CFG.library, ROAD)
    sl = slice(1, None)
    ex, ey, epsi = lib.x[0, :, sl], lib.y[0, :, sl], lib.heading[0, :, sl]
    hl, hw = CFG.geometry.c_half
    on_road = ROAD.box_on_road(ex, ey, epsi, hl, hw).all(axis=1)
    per_role = np.zeros((len(obs.interacting), 2, K), bool)
    for k, (x0, y0, v0) in enumerate(obs.interacting):
        for r, a in enumerate((A_LEADER, A_FOLLOWER)):
            xs, x, v = [], x0, v0
            for _ in range(N):
                x, v = longitudinal_step(x, v, a, CFG.library.dT, *CFG.library.highway_v_limits)
                xs.append(float(x))
            hit = boxes_overlap(ex, ey, epsi, CFG.geometry.c_half, np.array(xs), y0, 0.0,
                                CFG.geometry.c_half)
            per_role[k, r] = ~hit.any(axis=1) & on_road
    sp = np.einsum("kr,krc->c", beliefs, per_role.astype(float))
    return sp, per_role, on_road


@pytest.mark.parametrize(
    "others",
    [
        np.array([[-12.0, W, 25.0]]),
        np.array([[8.0, W, 25.0], [-15.0, W, 24.0]]),
        np.array([[15.0, W, 25.0], [-5.0, W, 25.0], [-30.0, W, 26.0]]),
    ],
)
def test_chance_constraint_and_safety_probability(others):
    # The paper's definition: S_safe tested at the control samples (the fine-grid check
    # is covered by test_fine_safety_check_is_stricter_and_catches_tunnelling).
    ctrl = fixed_controller(COARSE_CFG)
    ego = initial_ego_state(0.0, 0.0, 25.0)
    m = len(others)
    obs = Observation(0.0, ego, others, tuple(range(m)))
    plan = ctrl.step(obs)
    d = plan.diagnostics
    _check_plan(plan, m, ego)
    sp, _, on_road = _independent_safety(ctrl, obs, np.full((m, 2), 0.5))
    np.testing.assert_allclose(d.safety_probability, sp, atol=1e-12)
    eps = CFG.controller.epsilon
    valid = plan.library.valid[0]
    # a candidate flagged feasible satisfies sum_k P_k(safe) >= m - epsilon ...
    assert np.all(d.safety_probability[d.feasible] >= m - eps - 1e-12)
    # ... and every valid, on-road candidate meeting it is flagged feasible (no env. cars)
    np.testing.assert_array_equal(d.feasible, valid & on_road & (sp >= m - eps - 1e-12))
    if d.feasible.any():
        assert not d.fallback
        assert d.feasible[d.chosen]
        assert d.chosen == int(np.argmax(np.where(d.feasible, d.objective, -np.inf)))
    else:
        assert d.fallback


@pytest.mark.parametrize(("p_leader", "feasible"), [(0.05, True), (0.15, False)])
def test_epsilon_admits_a_small_risk(p_leader, feasible):
    """A candidate unsafe only if the vehicle is the leader is feasible iff P(leader) <= eps."""
    ctrl = fixed_controller(COARSE_CFG)
    ego = initial_ego_state(0.0, 0.0, 25.0)
    others = np.array([[-14.0, W, 25.0]])
    obs = Observation(0.0, ego, others, (9,))
    ctrl.estimators[9] = RoleEstimator(CFG.estimator, mu=[p_leader, 1 - p_leader])
    plan = ctrl.step(obs)
    d = plan.diagnostics
    assert d.beliefs == {9: pytest.approx(p_leader)}
    sp, per_role, on_road = _independent_safety(ctrl, obs, np.array([[p_leader, 1 - p_leader]]))
    np.testing.assert_allclose(d.safety_probability, sp, atol=1e-12)
    only_follower_safe = plan.library.valid[0] & on_road & ~per_role[0, 0] & per_role[0, 1]
    assert only_follower_safe.any()  # such candidates exist in this set-up
    np.testing.assert_array_equal(d.feasible[only_follower_safe], feasible)


def test_environment_vehicle_far_away_changes_nothing():
    ego = initial_ego_state(0.0, 0.0, 25.0)
    a = fixed_controller().step(Observation(0.0, ego)).diagnostics
    b = fixed_controller().step(
        Observation(0.0, ego, environment=np.array([[500.0, W, 25.0, 0.0]]))).diagnostics
    np.testing.assert_array_equal(a.objective, b.objective)
    np.testing.assert_array_equal(a.feasible, b.feasible)
    assert a.chosen == b.chosen


def test_epsilon_configurable():
    cfg = LFGCConfig(controller=ControllerConfig(epsilon=0.6))
    ctrl = fixed_controller(cfg)
    ego = initial_ego_state(0.0, 0.0, 25.0)
    d = ctrl.step(Observation(0.0, ego, np.array([[-12.0, W, 25.0]]), (1,))).diagnostics
    assert np.all(d.safety_probability[d.feasible] >= 1 - 0.6 - 1e-12)
    assert (d.feasible & (d.safety_probability == 0.5)).any()  # one role unsafe is allowed
    with pytest.raises(LFGCInputError, match=r"ControllerConfig\.epsilon must lie in"):
        ControllerConfig(epsilon=1.5)


# ------------------------------------------------------------------------------- helpers
def test_lateral_plan_names():
    ego = initial_ego_state(0.0, 0.0, 25.0)
    assert lateral_plan_names(ego, CFG, ROAD) == [
        "keep", "change@0", "change@1", "change@2", "change@3", "nudge"]
    ego[LC_ELAPSED] = 0.5
    assert lateral_plan_names(ego, CFG, ROAD) == [
        "continue", "abort@0", "abort@1", "abort@2", "abort@3", "-"]
    merged = initial_ego_state(0.0, W, 25.0, lane=1)
    assert lateral_plan_names(merged, CFG, ROAD) == ["keep", "-", "-", "-", "-", "-"]


def test_predict_interacting_shape_and_no_vehicles():
    ctrl = fixed_controller()
    lib = build_ego_library(initial_ego_state(0.0, 0.0, 25.0), CFG.library, ROAD)
    states = lib.plan_states()[0]
    out = ctrl.predict_interacting(states, np.zeros((0, 3)))
    assert out.shape == (0, 2, K, N + 1, 2)
    out = ctrl.predict_interacting(states, np.array([[0.0, W, 30.0]]))
    assert out.shape == (1, 2, K, N + 1, 2)
    np.testing.assert_allclose(out[0, 0, :, -1, 1], 35.0)  # leader: +2 until v_max
    np.testing.assert_allclose(out[0, 1, :, -1, 1], 14.0)  # follower: 30 - 16


# -------------------------------------------------------------------------------- errors
@pytest.mark.parametrize("bad", [np.nan, np.inf])
def test_observation_rejects_non_finite_states(bad):
    ego = initial_ego_state(0.0, 0.0, 25.0)
    e = ego.copy()
    e[Y] = bad
    word = "nan" if np.isnan(bad) else "inf"
    with pytest.raises(LFGCInputError, match=rf"Observation\.ego must be finite, got .*{word}"):
        Observation(0.0, e)
    with pytest.raises(LFGCInputError,
                       match=rf"Observation\.interacting must be finite, got .*{word}"):
        Observation(0.0, ego, np.array([[0.0, W, bad]]), (1,))
    with pytest.raises(LFGCInputError,
                       match=rf"Observation\.environment must be finite, got .*{word}"):
        Observation(0.0, ego, environment=np.array([[0.0, W, 25.0, bad]]))


def test_observation_rejects_bad_shapes_and_ids():
    with pytest.raises(LFGCInputError, match=r"Observation\.ego must have 8 entries, got \(7,\)"):
        Observation(0.0, np.zeros(7))
    ego = initial_ego_state(0.0, 0.0, 25.0)
    with pytest.raises(LFGCInputError, match=r"has 2 interacting vehicles but 1 ids"):
        Observation(0.0, ego, np.array([[0.0, W, 25.0], [9.0, W, 25.0]]), (1,))
    obs = Observation(0.0, list(ego), [[0.0, W, 25.0]], (1,))
    assert obs.interacting.shape == (1, 3) and obs.environment.shape == (0, 4)


def test_fine_safety_check_is_stricter_and_catches_tunnelling():
    """Between two control samples a faster car can pass through the ego's box unseen at
    the samples; the fine-grid check must flag those candidates and never admit more."""
    ego = initial_ego_state(0.0, 0.0, 25.0)
    # A car 9 m/s faster, 6 m behind in the target lane: it passes the ego within ~1-2 s.
    others = np.array([[-6.0, W, 34.0]])
    obs = Observation(0.0, ego, others, (1,))
    coarse = fixed_controller(COARSE_CFG).step(obs).diagnostics
    fine = fixed_controller(CFG).step(obs).diagnostics
    assert np.all(fine.safety_probability <= coarse.safety_probability + 1e-12)
    assert np.all(~fine.feasible | coarse.feasible)
    assert (fine.safety_probability < coarse.safety_probability - 1e-12).any()


# --------------------------------------------- predictions grouped by shared history
class StateDependentPolicy(Policy):
    """A deterministic policy whose answer depends on the whole pair state except the
    ego's ax (as the game's and the networks' do): exercises the history grouping."""

    name = "state-dependent"

    def choose(self, pair_states, role):
        ps = self._check(pair_states)
        key = (ps[:, 0] * 0.37 + ps[:, 1] * 1.3 + ps[:, 2] * 0.11 + ps[:, 3] * 2.1
               + ps[:, 6] * 0.7 + ps[:, 8] * 0.23 + ps[:, 10] * 0.51 + 3 * role_index_of(role))
        return (np.floor(key * 7.0).astype(int) % 81 + 81) % 81


def role_index_of(role):
    return 0 if role in (0, "leader") else 1


def brute_force_predictions(policy, ego_states, others):
    """Reference for predict_interacting: every candidate, vehicle and role on its own."""
    lib = CFG.library
    Kc, m = ego_states.shape[0], others.shape[0]
    out = np.zeros((m, 2, Kc, N + 1, 2))
    for k in range(m):
        for r in range(2):
            for i in range(Kc):
                x, y, v = others[k]
                out[k, r, i, 0] = x, v
                for tau in range(N):
                    pair = np.concatenate([ego_states[i, tau], [x, y, v]])[None]
                    a = policy.first_control(pair, r)[0]
                    x, v = longitudinal_step(x, v, a, lib.dT, *lib.highway_v_limits)
                    out[k, r, i, tau + 1] = float(x), float(v)
    return out


@pytest.mark.parametrize("ego", [
    initial_ego_state(120.0, 0.0, 22.0),  # lane keeping: 162 candidates
    np.array([200.0, 1.2, 24.0, 1.1, 0.0, 0.4, 1.0, 0.0]),  # mid lane change
    initial_ego_state(50.0, W, 25.0, lane=1),  # merged: 27
])
def test_predict_interacting_matches_candidate_by_candidate_reference(ego):
    policy = StateDependentPolicy(CFG, ROAD)
    ctrl = SampledLFGC(CFG, ROAD, policy)
    lib = build_ego_library(ego, CFG.library, ROAD)
    states = lib.plan_states()[0][lib.valid[0]]
    others = np.array([[ego[0] + 12.0, W, 26.0], [ego[0] - 9.0, W, 21.0],
                       [ego[0] - 30.0, W + 0.2, 30.0]])
    got = ctrl.predict_interacting(states, others)
    np.testing.assert_array_equal(got, brute_force_predictions(policy, states, others))


def test_history_classes_group_exactly_the_equal_histories():
    from lfgc_opt.controller import _history_classes

    lib = build_ego_library(initial_ego_state(0.0, 0.0, 25.0), CFG.library, ROAD)
    states = lib.plan_states()[0]
    classes = _history_classes(states, N, use_ax=False)
    counts = [len(first) for first, _ in classes]
    # Worked out by hand from the 6 lateral plans x 27 longitudinal profiles: at t = 0
    # only "lane change started now" (lc_elapsed = 0) differs from keeping; up to t = 1
    # keep (= change@2 = change@3), change@1, change@0 and the nudge (aborted at t = 1)
    # differ, times 3 first commands; up to t = 2, 5 lateral x 9; up to t = 3, all 162.
    assert counts == [2, 12, 45, K]
    noax = states.copy()
    noax[..., 4] = 0.0
    for tau, (first, inverse) in enumerate(classes):
        hist = noax[:, :tau + 1].reshape(K, -1)
        np.testing.assert_array_equal(hist[first][inverse], hist)  # members are equal
        assert len(np.unique(hist[first], axis=0)) == len(first)  # classes are distinct
    # With the ego's ax counted, the first step already splits by the first command.
    assert len(_history_classes(states, N, use_ax=True)[0][0]) == 2 * 3


# ------------------------------------------------------------ environment vehicles
def test_predict_environment_constant_speed_along_the_lane():
    """Heading noise (recorded: +-0.02 rad; here 20 sin(0.024) = 0.48 m/s, below the
    0.5 m/s threshold) does not drift the vehicle; x moves at v cos(psi)."""
    from lfgc_opt.controller import predict_environment

    env = np.array([[10.0, 7.0, 20.0, 0.024], [0.0, 3.7, 30.0, 0.0]])
    x, y, psi = predict_environment(env, [0.0, 1.0, 2.5])
    np.testing.assert_allclose(x[0], 10.0 + 20.0 * np.cos(0.024) * np.array([0.0, 1.0, 2.5]))
    np.testing.assert_allclose(x[1], [0.0, 30.0, 75.0])
    np.testing.assert_array_equal(y, [[7.0] * 3, [3.7] * 3])  # heading noise does not drift
    np.testing.assert_array_equal(psi, 0.0)


def test_predict_environment_follows_an_observed_lane_change():
    """A lane-changing vehicle moves at its observed lateral velocity to the next lane
    centre in its direction of motion and is held there (hand-computed):

    - straddling at y = 1.7 m, v = 20 m/s, psi = -0.1: vy = -1.9967 m/s towards the
      acceleration lane (centre 0), reached at t = 1.7 / 1.9967 = 0.851 s;
    - at the target-lane centre y = 3.7, psi = +0.05 at 20 m/s: vy = 0.99958 m/s towards
      lane 2 (y = 7.4), 3.7 m in 3.702 s;
    - in the top lane (y = 7.4) moving further left: no lane there, held."""
    from lfgc_opt.controller import predict_environment

    env = np.array([[0.0, 1.7, 20.0, -0.1], [0.0, 3.7, 20.0, 0.05], [0.0, 7.4, 20.0, 0.1]])
    t = np.array([0.0, 0.5, 1.0, 3.0, 4.0])
    x, y, psi = predict_environment(env, t, ROAD)
    vy0, vy1 = 20.0 * np.sin(-0.1), 20.0 * np.sin(0.05)
    np.testing.assert_allclose(y[0], [1.7, 1.7 + 0.5 * vy0, 0.0, 0.0, 0.0])
    np.testing.assert_allclose(psi[0], [-0.1, -0.1, 0.0, 0.0, 0.0])  # held once arrived
    np.testing.assert_allclose(y[1], [3.7, 3.7 + 0.5 * vy1, 3.7 + vy1, 3.7 + 3 * vy1, 7.4])
    np.testing.assert_allclose(psi[1], [0.05, 0.05, 0.05, 0.05, 0.0])
    np.testing.assert_array_equal(y[2], 7.4)
    np.testing.assert_allclose(x[0], 20.0 * np.cos(-0.1) * t)


def test_predict_lateral_targets_the_next_lane_centre():
    from lfgc_opt.controller import predict_lateral

    # y, vy -> lane centre reached after |dy| / |vy| (W = 3.7): from just above a centre
    # moving up: the next lane; from just below: that centre; down from 0.2: lane 0.
    y0 = np.array([3.75, 3.65, 0.2, 2.0, 5.0])
    vy = np.array([1.0, 1.0, -1.0, 0.4, -2.0])  # the 4th below the 0.5 m/s threshold
    y, moving = predict_lateral(y0, vy, [0.0, 0.04, 10.0], ROAD, 0.5)
    np.testing.assert_allclose(y[:, -1], [7.4, 3.7, 0.0, 2.0, 3.7])
    np.testing.assert_allclose(y[:, 1], [3.79, 3.69, 0.16, 2.0, 4.92])
    np.testing.assert_array_equal(moving[:, -1], False)
    np.testing.assert_array_equal(moving[:, 0], [True, True, True, False, True])


def test_wide_truck_one_lane_over_does_not_penalise_the_target_lane():
    """A 2.6 m wide truck 0.5 m off its lane centre towards the target lane (US-101
    9:434): its s-zone reaches the target-lane centre but the comfort term counts only in
    the ego's own lane; a same-lane vehicle at the same spacing is penalised."""
    ego = initial_ego_state(100.0, W, 15.0, lane=1)  # merged: lane keeping in lane 1
    truck = np.array([[100.0, 2 * W - 0.85, 15.0, 0.0]])  # lane 2, dy = 2.85 m
    size = np.array([[9.8, 2.6]])
    g = CFG.geometry
    # c-zones clear laterally (1.25 + 1.55 = 2.8 < 2.85), s-zones overlap (1.35 + 1.65 = 3.0)
    assert g.c_half[1] + 0.5 * (2.6 + g.c_margin[1]) < 2.85 < g.s_half[1] + 0.5 * (
        2.6 + g.s_margin[1])
    alone = fixed_controller().step(Observation(0.0, ego)).diagnostics
    over = fixed_controller().step(
        Observation(0.0, ego, environment=truck, environment_size=size)).diagnostics
    np.testing.assert_array_equal(over.objective, alone.objective)
    np.testing.assert_array_equal(over.feasible, alone.feasible)
    same_lane = truck.copy()
    same_lane[0, :2] = 112.0, W  # 12 m ahead in the ego's lane: s-zones overlap, c clear
    ahead = fixed_controller().step(
        Observation(0.0, ego, environment=same_lane, environment_size=size)).diagnostics
    valid = np.isfinite(alone.objective)
    assert np.all(ahead.objective[valid] < alone.objective[valid])


def test_environment_check_matches_a_box_by_box_reference():
    """The environment test (with its culling of far vehicles) against oriented-box SAT
    on every candidate, vehicle and fine sample; vehicles far behind but fast, far ahead,
    two lanes over, alongside, and wide."""
    from lfgc_opt.controller import predict_environment

    ctrl = fixed_controller()
    ego = np.array([200.0, 1.2, 24.0, 1.1, 0.0, 0.4, 1.0, 0.0])  # mid lane change
    lib = build_ego_library(ego, CFG.library, ROAD, dt=CFG.library.dt_fine)
    valid = lib.valid[0]
    fx, fy, fpsi = (a[0, valid, 1:] for a in (lib.x, lib.y, lib.heading))
    sub = CFG.library.substeps
    ex, ey, epsi = fx[:, sub - 1::sub], fy[:, sub - 1::sub], fpsi[:, sub - 1::sub]
    env = np.array([[60.0, W, 60.0, 0.0],     # 140 m behind at 60 m/s: reaches the ego
                    [330.0, W, 10.0, 0.0],    # far ahead, slow: reached by the ego? no
                    [205.0, 2 * W, 24.0, 0.01],  # two lanes over
                    [215.0, W, 20.0, -0.02],  # ahead in the target lane
                    [178.0, W + 0.3, 27.0, 0.0],  # behind in the target lane, closing
                    [600.0, 0.0, 25.0, 0.0]])  # far away
    sizes = np.array([[4.5, 1.8], [5.0, 2.0], [16.0, 2.6], [4.0, 1.7], [9.8, 2.6], [5.0, 2.0]])
    obs = Observation(0.0, ego, environment=env, environment_size=sizes)
    clear, pen, _ = ctrl._environment_safety(obs, ex, ey, epsi, lib.times[sub::sub],
                                          (fx, fy, fpsi, lib.times[1:]))
    g, w = CFG.geometry, CFG.reward
    c_env = 0.5 * (sizes + np.asarray(g.c_margin))
    s_env = 0.5 * (sizes + np.asarray(g.s_margin))
    lam = discount_weights(w, N)
    ref_clear = np.ones(len(ex), bool)
    ref_pen = np.zeros(len(ex))
    for j in range(len(env)):
        for t_, xs, ys, ps, coarse in ((lib.times[1:], fx, fy, fpsi, False),
                                       (lib.times[sub::sub], ex, ey, epsi, True)):
            px, py, ppsi = (a[0] for a in predict_environment(env[j:j + 1], t_))
            c = boxes_overlap(xs, ys, ps, g.c_half, px, py, ppsi, tuple(c_env[j]))
            ref_clear &= ~c.any(axis=1)
            if coarse:
                s = boxes_overlap(xs, ys, ps, g.s_half, px, py, ppsi, tuple(s_env[j]))
                s &= ROAD.lane_of(ys) == ROAD.lane_of(env[j, 1])
                ref_pen += (w.w_collision * c + w.w_szone * s) @ lam
    np.testing.assert_array_equal(clear, ref_clear)
    np.testing.assert_allclose(pen, ref_pen, atol=1e-9)
    assert (~clear).any() and clear.any() and (pen > 0).any()  # the case is not trivial


# ------------------------------------------------------- laterally moving vehicles
class RecordingPolicy(FixedPolicy):
    """FixedPolicy that records the other vehicle's y in every pair state it sees."""

    def __init__(self, cfg, road):
        super().__init__(cfg, road)
        self.seen_y = []

    def choose(self, pair_states, role):
        self.seen_y.append(np.unique(np.asarray(pair_states)[:, 9]))
        return super().choose(pair_states, role)


def test_interacting_vehicle_changing_lanes_is_predicted_into_its_new_lane():
    """A target-lane vehicle straddling the marking at y = 2.5 m, 20 m/s, heading -0.1 rad
    (vy = 20 sin(-0.1) = -1.9967 m/s): at the control samples t = 0, 1, 2, 3 s the policy
    sees it at y = 2.5, 0.5033, 0, 0 (the acceleration-lane centre, reached at 1.252 s),
    and the collision test uses that y: 40 m ahead of the ego in the acceleration lane at
    the same speed, nothing else around, a lane-keeping ego would stay clear with the
    vehicle held at y = 2.5 m (c-zones 2.5 m wide: 2.5 >= 1.25 + 1.25) but now shares the
    lane with it, and a candidate that speeds up into it is unsafe."""
    pol = RecordingPolicy(CFG, ROAD)
    ctrl = SampledLFGC(CFG, ROAD, policy=pol)
    ego = initial_ego_state(100.0, 0.0, 20.0)
    veh = np.array([[109.0, 2.5, 20.0]])
    obs = Observation(0.0, ego, interacting=veh, interacting_ids=(7,),
                      interacting_heading=np.array([-0.1]))
    y, psi = ctrl.interacting_lateral(obs)
    vy = 20.0 * np.sin(-0.1)
    np.testing.assert_allclose(y[0, ::10], [2.5, 2.5 + vy, 0.0, 0.0, 0.0])
    np.testing.assert_allclose(psi[0, :13], -0.1)  # moving until t = 1.252 s
    np.testing.assert_array_equal(psi[0, 13:], 0.0)
    d = ctrl.step(obs).diagnostics
    # one call per role and control step
    np.testing.assert_allclose(np.concatenate(pol.seen_y),
                               np.repeat([2.5, 2.5 + vy, 0.0, 0.0], 2))
    # Held at 2.5 m the same vehicle 9 m ahead is no risk to any lane-keeping candidate;
    # predicted into the lane, it is (the fixed policy's follower brakes at -4 m/s^2).
    held = SampledLFGC(CFG, ROAD, policy=FixedPolicy(CFG, ROAD)).step(
        Observation(0.0, ego, interacting=veh, interacting_ids=(7,))).diagnostics
    lk = np.arange(27)  # lane keeping, all 27 profiles
    assert np.all(held.safety_probability[lk] == 1.0)
    assert np.any(d.safety_probability[lk] < 1.0)
    assert d.safety_probability[d.chosen] >= 1 - CFG.controller.epsilon
    assert not d.fallback


def _chosen_plan_hits(plan, env):
    """Whether the plan's c-zone overlaps any environment vehicle's predicted c-zone on the
    0.1 s grid (oriented boxes, the lateral motion as predicted)."""
    from lfgc_opt.controller import predict_environment

    tr = plan.trajectory
    px, py, ppsi = predict_environment(env, tr["t"], ROAD)
    c = CFG.geometry.c_half
    return bool(boxes_overlap(tr["x"], tr["y"], tr["psi"], c, px, py, ppsi, c).any())


@pytest.mark.parametrize("alongside", [False, True])
def test_car_changing_into_the_acceleration_lane_behind_a_slow_ego(alongside):
    """Issue 10's weave: a target-lane car 30 m behind a slow ego (12 m/s, desired speed
    12 m/s as in a slow stream) changes into the acceleration lane (y = 2.8 m,
    vy = 20 sin(-0.1) = -2.0 m/s: in the lane after 1.4 s) at 20 m/s. With its lateral
    motion predicted the chosen plan keeps the predicted boxes apart (speeding up, or
    merging into the lane it leaves); with the vehicle held at y = 2.8 m (the paper's
    model, psi = 0) the ego keeps its speed or brakes and the boxes overlap. ``alongside``:
    a target-lane car at the ego's side (12 m/s) blocks an immediate merge."""
    cfg = replace(CFG, reward=replace(CFG.reward, ego_desired_speed=12.0))
    ego = initial_ego_state(100.0, 0.0, 12.0)
    weaver = [70.0, 2.8, 20.0, -0.1]
    env = np.array([weaver] + ([[100.0, W, 12.0, 0.0]] if alongside else []))

    def plan_for(e):
        return SampledLFGC(cfg, ROAD, policy=FixedPolicy(cfg, ROAD)).step(
            Observation(0.0, ego, environment=e))

    plan = plan_for(env)
    assert not plan.diagnostics.fallback
    assert not _chosen_plan_hits(plan, env)
    held = env.copy()
    held[0, 3] = 0.0
    assert _chosen_plan_hits(plan_for(held), env)  # the old prediction would be hit


# ------------------------------------------------------------------ desired speed
def test_desired_speed_follows_the_observed_target_lane_traffic():
    """v_des = min(25, median v cos(psi) of the target-lane vehicles within 100 m): here
    interacting at 12 and 14 m/s, an environment car at 10 cos(0.02) = 9.998 m/s; a car
    two lanes over (30 m/s) and one 150 m ahead (30 m/s) do not count -> median 12."""
    from lfgc_opt.config import DesiredSpeedConfig
    from lfgc_opt.controller import desired_speed

    ego = initial_ego_state(100.0, 0.0, 20.0)
    inter = np.array([[120.0, W, 12.0], [80.0, W + 0.4, 14.0]])
    env = np.array([[60.0, W, 10.0, 0.02], [100.0, 2 * W, 30.0, 0.0],
                    [250.0, W, 30.0, 0.0]])
    obs = Observation(0.0, ego, interacting=inter, interacting_ids=(1, 2), environment=env)
    assert desired_speed(obs, CFG, ROAD) == pytest.approx(12.0)
    # only the fast ones: capped at the free-road 25 m/s
    fast = Observation(0.0, ego, environment=np.array([[110.0, W, 30.0, 0.0]]))
    assert desired_speed(fast, CFG, ROAD) == 25.0
    assert desired_speed(Observation(0.0, ego), CFG, ROAD) == 25.0  # nobody observed
    fixed = replace(CFG, desired_speed=DesiredSpeedConfig(rule="fixed"))
    assert desired_speed(obs, fixed, ROAD) == 25.0
    with pytest.raises(LFGCInputError, match="DesiredSpeedConfig.rule"):
        DesiredSpeedConfig(rule="adapted")
    # The controller uses it at every step (not frozen at the first one) and reports it.
    ctrl = fixed_controller()
    d0 = ctrl.step(obs).diagnostics
    later = Observation(1.0, ego, interacting=inter + [0.0, 0.0, 6.0], interacting_ids=(1, 2),
                        environment=env)
    d1 = ctrl.step(later).diagnostics
    assert d0.info["desired_speed"] == pytest.approx(12.0)
    assert d1.info["desired_speed"] == pytest.approx(18.0)  # median of 18, 20, 9.998
    # and r4 of the objective reads it: on an open road both rules agree
    open_road = ctrl.step(Observation(2.0, ego)).diagnostics
    assert open_road.info["desired_speed"] == 25.0


def test_lane_end_caps_the_predictions_of_vehicles_in_the_acceleration_lane():
    """The lane end is a wall for every vehicle in the acceleration lane: a car there is
    predicted to stop with its front at the end (centre at end - half length), a car in
    the target lane is not capped (hand numbers)."""
    from lfgc_opt.controller import predict_environment

    road = MergeRoad(accel_lane_end=200.0)
    cap = road.lane_end_cap(np.array([0.0, 1.8, 1.9, 3.7]), 2.5)
    np.testing.assert_array_equal(cap, [197.5, 197.5, np.inf, np.inf])  # marking at 1.85 m
    env = np.array([[190.0, 0.0, 10.0, 0.0], [190.0, 3.7, 10.0, 0.0]])
    x, _, _ = predict_environment(env, [0.0, 0.5, 2.0], road, half_length=[2.5, 2.5])
    np.testing.assert_allclose(x, [[190.0, 195.0, 197.5], [190.0, 195.0, 210.0]])


def test_weaver_stopping_at_the_lane_end_ahead_is_not_rear_ended():
    """Weaving campaign seed 0, episode 359 (issue 10): a target-lane car changes into the
    acceleration lane ahead of the ego and stops before its end; predicted at constant
    speed / by the game through the barrier, it was rear-ended by the ego braking too
    late. With the lane-end cap the episode ends without a collision."""
    from lfgc_opt.experiments.campaign_episode import get_policy
    from lfgc_opt.sim.generator import ScenarioRanges, generate_scenario
    from lfgc_opt.sim.simulator import run_episode

    cfg = LFGCConfig()
    sc = generate_scenario(2126593324216366694, ScenarioRanges.preset("weaving"), cfg=cfg)
    ctrl = SampledLFGC(cfg, sc.road, get_policy("auto", cfg, sc.road))
    res = run_episode(sc, ctrl, cfg, driver_policy=get_policy("exact", cfg, sc.road))
    assert res.outcome != "collision", res.info
    assert res.outcome == "success"
