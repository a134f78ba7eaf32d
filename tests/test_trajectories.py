"""Tests of lfgc_opt.trajectories: quintics (eq. (5) `eqn:5th_order_poly`) and the trajectory
libraries (Sec. II-D)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from lfgc_opt.config import LibraryConfig
from lfgc_opt.dynamics import longitudinal_step
from lfgc_opt.road import MergeRoad
from lfgc_opt.trajectories import (
    AY,
    KEEPING,
    LANE,
    LC_ELAPSED,
    VX,
    VY,
    X,
    Y,
    acceleration_profiles,
    build_ego_library,
    build_highway_library,
    eval_quintic,
    highway_profiles,
    initial_ego_state,
    longitudinal_rollout,
    sample_times,
    solve_quintic,
)
from lfgc_opt.validation import LFGCInputError

CFG = LibraryConfig()
ROAD = MergeRoad()
W = ROAD.lane_width


def _slot(lib, b, slot, name):
    """Array ``name`` of the first trajectory of lateral slot ``slot`` (all profiles share it)."""
    return getattr(lib, name)[b, slot * lib.n_profiles]


def _mid_change_state(elapsed, y=1.2, vy=1.1, ay=0.3, x=50.0, vx=24.0):
    s = initial_ego_state(x, y, vx, lane=0)
    s[VY], s[AY], s[LC_ELAPSED] = vy, ay, elapsed
    return s


# ------------------------------------------------------- quintic (eq. (5) `eqn:5th_order_poly`)
def _quintic_matrix(T):
    return np.array(
        [
            [1, 0, 0, 0, 0, 0],
            [0, 1, 0, 0, 0, 0],
            [0, 0, 2, 0, 0, 0],
            [1, T, T**2, T**3, T**4, T**5],
            [0, 1, 2 * T, 3 * T**2, 4 * T**3, 5 * T**4],
            [0, 0, 2, 6 * T, 12 * T**2, 20 * T**3],
        ],
        dtype=float,
    )


def test_quintic_hand_case_lane_change():
    # 0 -> 3.7 m in 3 s from rest to rest: y(t) = 3.7 (10 s^3 - 15 s^4 + 6 s^5), s = t/3
    c = solve_quintic([0.0, 0.0, 0.0], [3.7, 0.0, 0.0], 3.0)
    np.testing.assert_allclose(c, [0, 0, 0, 37 / 27, -55.5 / 81, 22.2 / 243], atol=1e-12)
    p, v, a = eval_quintic(c, 1.5)
    assert p == pytest.approx(1.85, abs=1e-12)  # half way at half time
    assert v == pytest.approx(3.7 * 30 * 0.0625 / 3, abs=1e-12)  # 30 s^2 (1-s)^2 / T
    assert a == pytest.approx(0.0, abs=1e-12)  # inflection point


bc = st.floats(-50.0, 50.0, allow_nan=False)


@settings(max_examples=150, deadline=None)
@given(
    start=st.tuples(bc, bc, bc),
    end=st.tuples(bc, bc, bc),
    T=st.floats(0.3, 10.0),
)
def test_quintic_boundary_conditions_and_linear_system(start, end, T):
    c = solve_quintic(np.array(start), np.array(end), T)
    assert c.shape == (6,)
    ref = np.linalg.solve(_quintic_matrix(T), np.array([*start, *end]))
    np.testing.assert_allclose(c, ref, rtol=1e-9, atol=1e-9)
    for t, want in ((0.0, start), (T, end)):
        got = eval_quintic(c, t)
        np.testing.assert_allclose(got, want, atol=1e-9 * max(1.0, T**2))


def test_quintic_broadcasts_over_batches_and_times():
    rng = np.random.default_rng(1)
    start, end = rng.normal(size=(4, 3)), rng.normal(size=(4, 3))
    T = rng.uniform(1.0, 4.0, size=4)
    c = solve_quintic(start, end, T)
    assert c.shape == (4, 6)
    for i in range(4):
        np.testing.assert_allclose(c[i], solve_quintic(start[i], end[i], T[i]), atol=1e-12)
    t = np.linspace(0.0, 1.0, 7)
    p, v, a = eval_quintic(c[:, None, :], t)
    assert p.shape == v.shape == a.shape == (4, 7)
    # derivative consistency: v is dp/dt, a is dv/dt (central differences)
    h = 1e-5
    pp, vp, _ = eval_quintic(c[:, None, :], t + h)
    pm, vm, _ = eval_quintic(c[:, None, :], t - h)
    np.testing.assert_allclose((pp - pm) / (2 * h), v, atol=1e-5)
    np.testing.assert_allclose((vp - vm) / (2 * h), a, atol=1e-5)


# ------------------------------------------------------------------ acceleration profiles
def test_acceleration_profiles_counts_and_order():
    prof = acceleration_profiles((-4.0, 0.0, 2.0), 4, 3)
    assert prof.shape == (27, 4)
    np.testing.assert_array_equal(prof[:, 3], prof[:, 2])  # last free level held
    np.testing.assert_array_equal(prof[0], [-4, -4, -4, -4])
    np.testing.assert_array_equal(prof[13], [0, 0, 0, 0])
    np.testing.assert_array_equal(prof[-1], [2, 2, 2, 2])
    np.testing.assert_array_equal(prof[1], [-4, -4, 0, 0])  # lexicographic, step 0 first
    hw = highway_profiles(CFG)
    assert hw.shape == (81, 4)
    assert len(np.unique(hw, axis=0)) == 81
    np.testing.assert_array_equal(hw[0], [-4] * 4)
    np.testing.assert_array_equal(hw[-1], [2] * 4)


def test_sample_times():
    np.testing.assert_allclose(sample_times(CFG, 1.0), [0, 1, 2, 3, 4])
    t = sample_times(CFG, 0.1)
    assert len(t) == 41
    assert t[-1] == pytest.approx(4.0)


def test_longitudinal_rollout_matches_stepwise_exact_model():
    prof = acceleration_profiles((-4.0, 0.0, 2.0), 4)
    times = sample_times(CFG, 0.25)
    x, v, a = longitudinal_rollout(np.array([0.0, 10.0]), np.array([33.0, 9.0]), prof, 1.0,
                                   times, (8.0, 35.0))
    assert x.shape == v.shape == a.shape == (2, 81, len(times))
    for b, (x0, v0) in enumerate(((0.0, 33.0), (10.0, 9.0))):
        for p in (0, 40, 80, 17):
            xs, vs = [x0], [v0]
            for k in range(4):
                for _ in range(4):  # quarter steps, exact model is a semigroup
                    xn, vn = longitudinal_step(xs[-1], vs[-1], prof[p, k], 0.25, 8.0, 35.0)
                    xs.append(float(xn))
                    vs.append(float(vn))
            np.testing.assert_allclose(x[b, p], xs, atol=1e-9)
            np.testing.assert_allclose(v[b, p], vs, atol=1e-9)
    # applied acceleration is 0 while the speed sits on a limit:
    # 33 m/s + 2 m/s^2 reaches 35 m/s at t = 1 s
    np.testing.assert_array_equal(a[0, 80, times < 1.0 - 1e-9], 2.0)
    np.testing.assert_array_equal(a[0, 80, times >= 1.0 - 1e-9], 0.0)
    np.testing.assert_allclose(v[0, 80, times >= 1.0 - 1e-9], 35.0)


# ------------------------------------------------------------------ ego library: counts
def test_ego_library_lane_keeping_in_accel_lane_has_162_valid():
    lib = build_ego_library(initial_ego_state(0.0, 0.0, 25.0), CFG, ROAD)
    assert CFG.n_ego_trajectories == 162
    assert lib.x.shape == (1, 162, 5)
    assert lib.valid.shape == (1, 162)
    assert lib.valid.all()
    assert lib.n_profiles == 27


def test_highway_library_has_81():
    lib = build_highway_library(np.array([[0.0, W, 25.0], [-30.0, W, 20.0]]), CFG)
    assert CFG.n_highway_trajectories == 81
    assert lib.x.shape == lib.v.shape == lib.a.shape == (2, 81, 5)
    np.testing.assert_allclose(lib.y, [W, W])
    np.testing.assert_allclose(lib.x[:, :, 0], [[0.0] * 81, [-30.0] * 81])
    np.testing.assert_allclose(lib.v[:, :, 0], [[25.0] * 81, [20.0] * 81])
    # hand numbers: constant +2 from 25 m/s: 27, 29, 31, 33; x = 26, 54, 84, 116
    np.testing.assert_allclose(lib.v[0, 80], [25, 27, 29, 31, 33])
    np.testing.assert_allclose(lib.x[0, 80], [0, 26, 54, 84, 116])
    # constant -4 from 20 m/s: 16, 12, 8 (limit), 8; x = 18, 32, 42, 50
    np.testing.assert_allclose(lib.v[1, 0], [20, 16, 12, 8, 8])
    np.testing.assert_allclose(lib.x[1, 0], [-30, -12, 2, 12, 20])


@pytest.mark.parametrize(
    ("elapsed", "n_slots"),
    [
        # remaining = T_lc - elapsed; abort at step t valid iff t dT < remaining
        (0.0, 4),  # continue, abort@0, abort@1, abort@2
        (0.5, 4),
        (1.0, 3),  # continue, abort@0, abort@1 -> 81
        (1.5, 3),
        (2.0, 2),
        (2.9, 2),
    ],
)
def test_ego_library_mid_lane_change_valid_counts(elapsed, n_slots):
    # A state on the nominal quintic (0 -> 3.7 m in T_lc = 3 s), where the remaining time
    # is T_lc - elapsed; off it the continuation may take longer (LibraryConfig.ay_max,
    # tests/test_unmodelled_traffic.py).
    y, vy, ay = eval_quintic(solve_quintic(np.zeros(3), np.array([3.7, 0.0, 0.0]), 3.0),
                             elapsed)
    lib = build_ego_library(_mid_change_state(elapsed, y, vy, ay), CFG, ROAD)
    assert lib.x.shape == (1, 162, 5)  # padded to the fixed size
    assert lib.valid.sum() == n_slots * 27
    per_slot = lib.valid[0].reshape(6, 27)
    assert np.all(per_slot.all(axis=1) | ~per_slot.any(axis=1))  # whole slots
    np.testing.assert_array_equal(per_slot[:, 0], [True] * n_slots + [False] * (6 - n_slots))


def test_ego_library_merged_has_27_valid():
    lib = build_ego_library(initial_ego_state(0.0, W, 25.0, lane=1), CFG, ROAD)
    assert lib.valid.sum() == 27
    assert lib.valid[0, :27].all()
    # the lane-keeping slot stays on the target lane centre
    np.testing.assert_allclose(lib.y[0, :27], W, atol=1e-12)


def test_ego_library_batch_mixes_modes():
    states = np.stack([
        initial_ego_state(0.0, 0.0, 25.0),
        _mid_change_state(1.0),
        initial_ego_state(0.0, W, 25.0, lane=1),
    ])
    lib = build_ego_library(states, CFG, ROAD)
    np.testing.assert_array_equal(lib.valid.sum(axis=1), [162, 81, 27])
    for b in range(3):
        one = build_ego_library(states[b], CFG, ROAD)
        for name in ("x", "y", "vx", "vy", "ax", "ay", "lc_elapsed", "lane", "valid"):
            np.testing.assert_array_equal(getattr(lib, name)[b], getattr(one, name)[0])


# --------------------------------------------------------- ego library: start and limits
ego_states = st.builds(
    lambda x, y, vx, vy, ay, mode, elapsed: (x, y, vx, vy, ay, mode, elapsed),
    st.floats(-100.0, 250.0),
    st.floats(-0.5, 3.0),
    st.floats(0.0, 35.0),
    st.floats(-1.5, 1.5),
    st.floats(-1.0, 1.0),
    st.sampled_from(["keep", "change", "merged"]),
    st.floats(0.0, 2.95),
)


def _make_state(params):
    x, y, vx, vy, ay, mode, elapsed = params
    if mode == "merged":
        s = initial_ego_state(x, W + 0.3 * y, vx, lane=1)
    else:
        s = initial_ego_state(x, y, vx, lane=0)
    s[VY], s[AY] = vy, ay
    if mode == "change":
        s[LC_ELAPSED] = elapsed
    return s


@settings(max_examples=60, deadline=None)
@given(ego_states)
def test_every_trajectory_starts_at_current_state_and_respects_speed_limits(params):
    s = _make_state(params)
    lib = build_ego_library(s, CFG, ROAD, dt=CFG.dt_fine)
    for name, idx in (("x", X), ("y", Y), ("vx", VX), ("vy", VY), ("ay", AY)):
        np.testing.assert_allclose(getattr(lib, name)[0, :, 0], s[idx], atol=1e-9,
                                   err_msg=name)
    v_min, v_max = CFG.ego_v_limits
    assert np.all(lib.vx >= v_min - 1e-9)
    assert np.all(lib.vx <= v_max + 1e-9)
    for name in ("x", "y", "vx", "vy", "ax", "ay"):
        assert np.all(np.isfinite(getattr(lib, name))), name
    # longitudinal progress is monotone (speed >= 0)
    assert np.all(np.diff(lib.x, axis=-1) >= -1e-9)


@settings(max_examples=40, deadline=None)
@given(
    x=st.floats(-100.0, 100.0),
    v=st.floats(8.0, 35.0),
)
def test_highway_library_starts_at_state_and_respects_limits(x, v):
    lib = build_highway_library(np.array([x, 2 * W, v]), CFG, dt=CFG.dt_fine)
    np.testing.assert_allclose(lib.x[..., 0], x)
    np.testing.assert_allclose(lib.v[..., 0], v)
    assert np.all(lib.v >= 8.0 - 1e-9)
    assert np.all(lib.v <= 35.0 + 1e-9)


# ------------------------------------------------------------ ego library: lateral plans
def test_lane_change_ends_on_target_centre_T_lc_after_start():
    s = initial_ego_state(0.0, 0.0, 25.0)
    lib = build_ego_library(s, CFG, ROAD, dt=0.1)
    t = lib.times
    for slot, t_start in ((1, 0.0), (2, 1.0)):  # change@0 and change@1 end inside N dT
        y, vy, ay = (_slot(lib, 0, slot, n) for n in ("y", "vy", "ay"))
        el, lane = _slot(lib, 0, slot, "lc_elapsed"), _slot(lib, 0, slot, "lane")
        end = t >= t_start + CFG.T_lc - 1e-9
        np.testing.assert_allclose(y[end], W, atol=1e-9)
        np.testing.assert_allclose(vy[end], 0.0, atol=1e-9)
        np.testing.assert_allclose(ay[end], 0.0, atol=1e-9)
        before = t < t_start - 1e-9
        np.testing.assert_allclose(y[before], 0.0, atol=1e-12)
        during = (t > t_start + 1e-9) & ~end
        assert np.all(y[during] > 0.0) and np.all(y[during] < W)
        # bookkeeping: time since the change started, then lane = target once done
        started = ~before & ~end
        np.testing.assert_allclose(el[started], t[started] - t_start, atol=1e-9)
        assert np.all(el[before | end] == KEEPING)
        np.testing.assert_array_equal(lane[end], 1.0)
        np.testing.assert_array_equal(lane[~end], 0.0)
    # change@2 and change@3 are still under way at the horizon
    for slot in (3, 4):
        assert _slot(lib, 0, slot, "y")[-1] < W - 0.1
        assert _slot(lib, 0, slot, "lane")[-1] == 0.0


def test_lane_change_path_is_the_quintic_of_eq7():
    s = initial_ego_state(0.0, 0.0, 25.0)
    lib = build_ego_library(s, CFG, ROAD, dt=0.1)
    c = solve_quintic([0.0, 0.0, 0.0], [W, 0.0, 0.0], CFG.T_lc)
    t = lib.times[lib.times <= 3.0 + 1e-9]
    p, v, a = eval_quintic(c, t)
    n = len(t)
    np.testing.assert_allclose(_slot(lib, 0, 1, "y")[:n], p, atol=1e-9)
    np.testing.assert_allclose(_slot(lib, 0, 1, "vy")[:n], v, atol=1e-9)
    np.testing.assert_allclose(_slot(lib, 0, 1, "ay")[:n], a, atol=1e-9)


def test_nudge_returns_to_lane():
    s = initial_ego_state(0.0, 0.0, 25.0)
    lib = build_ego_library(s, CFG, ROAD, dt=0.1)
    t = lib.times
    y, vy, ay = (_slot(lib, 0, 5, n) for n in ("y", "vy", "ay"))
    el, lane = _slot(lib, 0, 5, "lc_elapsed"), _slot(lib, 0, 5, "lane")
    i = int(np.argmin(np.abs(t - 1.0)))
    assert y[i] > 0.1  # moved towards the marker
    assert np.max(y) < ROAD.merge_boundary_y  # never crosses it
    back = t >= 1.0 + CFG.T_abort - 1e-9
    np.testing.assert_allclose(y[back], 0.0, atol=1e-9)
    np.testing.assert_allclose(vy[back], 0.0, atol=1e-9)
    np.testing.assert_allclose(ay[back], 0.0, atol=1e-9)
    # continuous at the switch
    for arr in (y, vy):
        assert abs(arr[i + 1] - arr[i]) < 0.2 and abs(arr[i] - arr[i - 1]) < 0.2
    np.testing.assert_array_equal(lane, 0.0)
    assert np.all(el[t >= 1.0 - 1e-9] == KEEPING)
    np.testing.assert_allclose(el[t < 1.0 - 1e-9], t[t < 1.0 - 1e-9], atol=1e-9)


def test_lane_keeping_settles_on_lane_centre():
    s = initial_ego_state(0.0, 0.6, 25.0)
    s[VY] = 0.4
    lib = build_ego_library(s, CFG, ROAD, dt=0.1)
    y, vy = _slot(lib, 0, 0, "y"), _slot(lib, 0, 0, "vy")
    settled = lib.times >= CFG.T_abort - 1e-9
    np.testing.assert_allclose(y[settled], 0.0, atol=1e-9)
    np.testing.assert_allclose(vy[settled], 0.0, atol=1e-9)
    assert np.all(_slot(lib, 0, 0, "lc_elapsed") == KEEPING)


def test_mid_change_continue_and_aborts():
    elapsed = 1.0
    s = _mid_change_state(elapsed)
    lib = build_ego_library(s, CFG, ROAD, dt=0.1)
    t = lib.times
    # continue: reaches the target centre at rest after T_lc - elapsed = 2 s
    y, vy, ay = (_slot(lib, 0, 0, n) for n in ("y", "vy", "ay"))
    end = t >= CFG.T_lc - elapsed - 1e-9
    np.testing.assert_allclose(y[end], W, atol=1e-9)
    np.testing.assert_allclose(vy[end], 0.0, atol=1e-9)
    np.testing.assert_allclose(ay[end], 0.0, atol=1e-9)
    el, lane = _slot(lib, 0, 0, "lc_elapsed"), _slot(lib, 0, 0, "lane")
    np.testing.assert_allclose(el[~end], elapsed + t[~end], atol=1e-9)
    assert np.all(el[end] == KEEPING)
    np.testing.assert_array_equal(lane[end], 1.0)
    # abort@k: follows "continue" until k dT, then back to the origin lane in T_abort
    for k in (0, 1):
        ya, vya = _slot(lib, 0, 1 + k, "y"), _slot(lib, 0, 1 + k, "vy")
        before = t < k * CFG.dT - 1e-9
        np.testing.assert_allclose(ya[before], y[before], atol=1e-12)
        back = t >= k * CFG.dT + CFG.T_abort - 1e-9
        np.testing.assert_allclose(ya[back], 0.0, atol=1e-9)
        np.testing.assert_allclose(vya[back], 0.0, atol=1e-9)
        np.testing.assert_array_equal(_slot(lib, 0, 1 + k, "lane"), 0.0)
        assert np.all(_slot(lib, 0, 1 + k, "lc_elapsed")[~before] == KEEPING)


def test_fine_sampling_contains_control_samples_exactly():
    states = np.stack([
        initial_ego_state(10.0, 0.2, 22.0),
        _mid_change_state(1.3),
        initial_ego_state(0.0, W, 30.0, lane=1),
    ])
    coarse = build_ego_library(states, CFG, ROAD)
    fine = build_ego_library(states, CFG, ROAD, dt=CFG.dt_fine)
    step = CFG.substeps
    assert step == 10
    np.testing.assert_allclose(fine.times[::step], coarse.times, atol=1e-12)
    for name in ("x", "y", "vx", "vy", "ax", "ay", "lc_elapsed", "lane"):
        np.testing.assert_array_equal(getattr(fine, name)[:, :, ::step], getattr(coarse, name),
                                      err_msg=name)
    np.testing.assert_array_equal(fine.valid, coarse.valid)
    hw = np.array([[5.0, W, 25.0], [-20.0, W, 33.0]])
    hc, hf = build_highway_library(hw, CFG), build_highway_library(hw, CFG, dt=CFG.dt_fine)
    np.testing.assert_allclose(hf.x[:, :, ::step], hc.x, atol=1e-9)
    np.testing.assert_allclose(hf.v[:, :, ::step], hc.v, atol=1e-9)


def test_straight_lane_keeping_heading_and_steering_are_zero():
    lib = build_ego_library(initial_ego_state(0.0, 0.0, 25.0), CFG, ROAD, dt=0.1)
    np.testing.assert_allclose(lib.heading[0, :27], 0.0, atol=1e-12)
    np.testing.assert_allclose(lib.steering[0, :27], 0.0, atol=1e-12)
    states = lib.bicycle_states()
    assert states.shape == (1, 162, 41, 4)
    np.testing.assert_allclose(states[0, 13, :, 2], 25.0)  # keep speed profile
    ps = lib.plan_states()
    assert ps.shape == (1, 162, 41, 8)
    one = lib.take(0, 40)
    for key in ("t", "x", "y", "v", "psi", "a", "delta", "lane", "lc_elapsed"):
        assert one[key].shape == (41,), key


@pytest.mark.xfail(
    strict=True,
    reason="BUG: trajectories.EgoLibrary.heading/steering are not a consistent inverse of "
    "eq. (1) `eq:kinematic_bicycle`: steering = atan(L kappa) (rear-axle convention) but heading "
    "= course - beta (CG convention); integrating eq. (1) `eq:kinematic_bicycle` under the "
    "library's (a, delta) gives psi ~= course, not course - beta (error ~beta ~0.01 rad) and the "
    "CG path drifts ~0.2 m laterally",
)
def test_library_kinematics_agree_with_bicycle_model():
    """Heading/steering/acceleration derived by the library drive the bicycle (eq. (1)
    `eq:kinematic_bicycle`) along the planned path: integrating them finely reproduces the quintic
    lane change."""
    from lfgc_opt.dynamics import integrate_bicycle

    lib = build_ego_library(initial_ego_state(0.0, 0.0, 25.0), CFG, ROAD, dt=0.01)
    k = 1 * 27 + 13  # change@0 at constant speed
    a, delta = lib.acceleration[0, k], lib.steering[0, k]
    s0 = np.array([0.0, 0.0, 25.0, lib.heading[0, k, 0]])
    traj = integrate_bicycle(s0, np.stack([a[:-1], delta[:-1]], axis=-1), 0.01, lib.bicycle)
    np.testing.assert_allclose(traj[:, 0], lib.x[0, k], atol=0.05)
    np.testing.assert_allclose(traj[:, 2], lib.speed[0, k], atol=0.01)
    # yaw of eq. (1) `eq:kinematic_bicycle` vs the library's heading (peak heading ~0.09 rad;
    # tolerance 2e-3 rad)
    np.testing.assert_allclose(traj[:, 3], lib.heading[0, k], atol=2e-3)
    np.testing.assert_allclose(traj[:, 1], lib.y[0, k], atol=0.05)


# ------------------------------------------------------------------------------- errors
def test_build_ego_library_rejects_nan_and_inf():
    s = initial_ego_state(0.0, 0.0, 25.0)
    s[VX] = np.nan
    with pytest.raises(LFGCInputError, match=r"ego planning state must be finite, got .*nan"):
        build_ego_library(s, CFG, ROAD)
    s[VX] = np.inf
    with pytest.raises(LFGCInputError, match=r"ego planning state must be finite, got .*inf"):
        build_ego_library(s, CFG, ROAD)
    with pytest.raises(ValueError, match=r"must have 8 entries"):
        build_ego_library(np.zeros(7), CFG, ROAD)


def test_build_highway_library_rejects_nan_and_bad_shape():
    with pytest.raises(LFGCInputError, match=r"highway vehicle state must be finite, got .*nan"):
        build_highway_library(np.array([0.0, np.nan, 25.0]), CFG)
    with pytest.raises(ValueError, match=r"must be \[x, y, v\]"):
        build_highway_library(np.zeros((2, 4)), CFG)


def test_library_config_horizon_too_short():
    with pytest.raises(LFGCInputError,
                       match=r"horizon too short.*N\*dT = 2\*1\.0 = 2 s < T_lc = 3"):
        LibraryConfig(N=2, dT=1.0)


@pytest.mark.parametrize(
    ("kwargs", "pattern"),
    [
        ({"dT": -1.0}, r"LibraryConfig\.dT must be > 0, got -1\.0"),
        ({"dT": float("nan")}, r"LibraryConfig\.dT must be a finite number, got nan"),
        ({"N": 0}, r"LibraryConfig\.N must be a positive integer, got 0"),
        ({"N": 4.0}, r"LibraryConfig\.N must be a positive integer, got 4\.0"),
        ({"ego_free_steps": 5}, r"ego_free_steps must lie in \[1, N=4\], got 5"),
        ({"accel_levels": ()}, r"accel_levels must hold at least one level"),
        ({"accel_levels": (-4.0, 50.0)},
         r"accel_levels\[1\] must lie in \[-20\.0, 20\.0\], got 50"),
        ({"ego_v_limits": (10.0, 5.0)}, r"ego_v_limits must have max > min, got \(10\.0, 5\.0\)"),
        ({"highway_v_limits": (-1.0, 5.0)}, r"highway_v_limits\[0\] must be >= 0, got -1\.0"),
        ({"dt_fine": 0.3}, r"dT = 1\.0 must be a whole multiple of dt_fine = 0\.3"),
    ],
)
def test_library_config_validation(kwargs, pattern):
    with pytest.raises(LFGCInputError, match=pattern):
        LibraryConfig(**kwargs)


def test_library_config_derived_sizes():
    cfg = LibraryConfig(N=5, dT=0.75, dt_fine=0.25, ego_free_steps=2)
    assert cfg.substeps == 3
    assert cfg.n_lateral_plans == 7
    assert cfg.n_ego_profiles == 9
    assert cfg.n_ego_trajectories == 63
    assert cfg.n_highway_trajectories == 243
    lib = build_ego_library(initial_ego_state(0.0, 0.0, 25.0), cfg, ROAD)
    assert lib.x.shape == (1, 63, 6)
    assert lib.valid.all()
    # mid-change with remaining 3 s: aborts at 0, 0.75, 1.5, 2.25 -> 5 slots
    lib = build_ego_library(_mid_change_state(0.0), cfg, ROAD)
    assert lib.valid.sum() == 5 * 9


def test_ego_library_lane_index_convention():
    assert (LANE, LC_ELAPSED) == (7, 6)


def test_derived_quantities_are_cached_and_sliced_consistently():
    cfg = LibraryConfig()
    ego = np.array([100.0, 0.6, 24.0, 0.8, 0.0, 0.3, 0.5, 0.0])
    fresh = build_ego_library(ego, cfg, ROAD, dt=cfg.dt_fine)
    lib = build_ego_library(ego, cfg, ROAD, dt=cfg.dt_fine).precompute("heading", "speed")
    assert lib.heading is lib.heading  # computed once
    sub = lib.subsample(cfg.substeps)
    assert "heading" in sub.__dict__  # sliced from the parent, not recomputed
    coarse = build_ego_library(ego, cfg, ROAD)
    for name in ("heading", "speed", "steering", "acceleration"):  # times agree to 1 ulp
        np.testing.assert_allclose(getattr(sub, name), getattr(coarse, name), atol=1e-9)
    for k in (0, 30, 100):
        a, b = lib.take(0, k), fresh.take(0, k)
        assert a.keys() == b.keys()
        for key in a:
            np.testing.assert_array_equal(a[key], b[key])
    with pytest.raises(ValueError, match="not a derived quantity"):
        lib.precompute("bogus")
