"""Tests of lfgc_opt.dynamics: kinematic bicycle (eqs. (1) `eq:kinematic_bicycle`, (2)
`eq:sys_dyn`) and the longitudinal model (eq. (4) `eqn:double_int`)."""

from __future__ import annotations

import math
import warnings

import casadi as ca
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from lfgc_opt.dynamics import (
    BicycleParams,
    bicycle_rhs,
    euler_step,
    integrate_bicycle,
    longitudinal_step,
    slip_angle,
)
from lfgc_opt.validation import LFGCInputError

finite = st.floats(-50.0, 50.0, allow_nan=False, allow_infinity=False)


# ------------------------------------------------------------------ bicycle: hand numbers
def test_slip_angle_hand_value():
    p = BicycleParams(l_f=2.5, l_r=2.5)
    # beta = atan(0.5 tan(0.2))
    assert slip_angle(0.2, p) == pytest.approx(math.atan(0.5 * math.tan(0.2)), abs=1e-15)
    assert slip_angle(0.0, p) == 0.0


def test_bicycle_rhs_straight_line_hand_numbers():
    d = bicycle_rhs(np.array([1.0, 2.0, 20.0, 0.0]), np.array([1.5, 0.0]))
    np.testing.assert_allclose(d, [20.0, 0.0, 1.5, 0.0], atol=1e-15)
    # heading 90 deg: all the speed goes into y
    d = bicycle_rhs(np.array([0.0, 0.0, 10.0, math.pi / 2]), np.array([0.0, 0.0]))
    np.testing.assert_allclose(d, [0.0, 10.0, 0.0, 0.0], atol=1e-12)


def test_bicycle_rhs_steady_turn_yaw_rate_and_radius():
    p = BicycleParams(l_f=1.2, l_r=1.6)
    v, delta = 15.0, 0.1
    beta = math.atan(1.6 / 2.8 * math.tan(delta))
    d = bicycle_rhs(np.array([0.0, 0.0, v, 0.3]), np.array([0.0, delta]), p)
    yaw_rate = v / 1.6 * math.sin(beta)
    assert d[3] == pytest.approx(yaw_rate, rel=1e-14)
    assert d[0] == pytest.approx(v * math.cos(0.3 + beta), rel=1e-14)
    assert d[1] == pytest.approx(v * math.sin(0.3 + beta), rel=1e-14)
    # Radius of the CG path R = v / yaw_rate = l_r / sin(beta)
    assert v / d[3] == pytest.approx(1.6 / math.sin(beta), rel=1e-12)


def test_bicycle_rhs_batches():
    rng = np.random.default_rng(0)
    s = rng.normal(size=(3, 5, 4))
    u = rng.normal(scale=0.2, size=(3, 5, 2))
    d = bicycle_rhs(s, u)
    assert d.shape == (3, 5, 4)
    for i in range(3):
        for j in range(5):
            np.testing.assert_allclose(d[i, j], bicycle_rhs(s[i, j], u[i, j]), atol=1e-14)


def _exact_circle(v, delta, t, p):
    """CG position on the analytic circle from (0, 0), psi = 0, constant v and delta."""
    beta = math.atan(p.l_r / p.wheelbase * math.tan(delta))
    R = p.l_r / math.sin(beta)
    omega = v / R
    cx, cy = -R * math.sin(beta), R * math.cos(beta)
    ang = beta + omega * np.asarray(t)
    return np.stack([cx + R * np.sin(ang), cy - R * np.cos(ang)], axis=-1), (cx, cy), R


def test_integrate_bicycle_converges_to_circle_linearly():
    p = BicycleParams()
    v, delta, T = 10.0, 0.15, 3.0
    errs, radial = [], []
    for dt in (0.04, 0.02, 0.01, 0.005):
        n = int(round(T / dt))
        controls = np.tile([0.0, delta], (n, 1))
        traj = integrate_bicycle(np.array([0.0, 0.0, v, 0.0]), controls, dt, p)
        assert traj.shape == (n + 1, 4)
        t = np.arange(n + 1) * dt
        exact, (cx, cy), R = _exact_circle(v, delta, t, p)
        errs.append(np.max(np.linalg.norm(traj[:, :2] - exact, axis=1)))
        radial.append(np.max(np.abs(np.hypot(traj[:, 0] - cx, traj[:, 1] - cy) - R)))
        # speed constant, heading grows linearly at v / l_r sin(beta)
        np.testing.assert_allclose(traj[:, 2], v, atol=1e-12)
        beta = math.atan(0.5 * math.tan(delta))
        np.testing.assert_allclose(traj[:, 3], v / p.l_r * math.sin(beta) * t, atol=1e-9)
    errs, radial = np.array(errs), np.array(radial)
    assert errs[-1] < 0.05
    # first-order method: halving dt halves the error
    np.testing.assert_allclose(errs[:-1] / errs[1:], 2.0, rtol=0.1)
    np.testing.assert_allclose(radial[:-1] / radial[1:], 2.0, rtol=0.1)


def test_euler_step_is_state_plus_dt_rhs():
    s = np.array([3.0, -1.0, 12.0, 0.2])
    u = np.array([-2.0, 0.05])
    np.testing.assert_allclose(euler_step(s, u, 0.1), s + 0.1 * bicycle_rhs(s, u), atol=1e-15)


def test_integrate_bicycle_batched_controls():
    s0 = np.array([[0.0, 0.0, 10.0, 0.0], [5.0, 1.0, 20.0, 0.1]])
    controls = np.zeros((2, 3, 2))
    controls[..., 0] = 1.0
    traj = integrate_bicycle(s0, controls, 0.5)
    assert traj.shape == (2, 4, 4)
    # a = 1 held: v = v0 + t; Euler positions x_k = x0 + dt * sum of the earlier speeds
    np.testing.assert_allclose(traj[0, :, 2], [10.0, 10.5, 11.0, 11.5])
    np.testing.assert_allclose(traj[0, :, 0], [0.0, 5.0, 10.25, 15.75])


# ------------------------------------------------------------------ bicycle: CasADi path
@settings(max_examples=30, deadline=None)
@given(
    s=st.tuples(finite, finite, st.floats(0.0, 40.0), st.floats(-3.0, 3.0)),
    u=st.tuples(st.floats(-8.0, 8.0), st.floats(-0.6, 0.6)),
)
def test_casadi_rhs_equals_numpy(s, u):
    p = BicycleParams(l_f=1.1, l_r=1.7)
    xs, us = ca.SX.sym("x", 4), ca.SX.sym("u", 2)
    f = ca.Function("f", [xs, us], [bicycle_rhs(xs, us, p)])
    g = ca.Function("g", [xs, us], [euler_step(xs, us, 0.25, p)])
    got = np.asarray(f(np.array(s), np.array(u))).ravel()
    np.testing.assert_allclose(got, bicycle_rhs(np.array(s), np.array(u), p), rtol=0, atol=1e-12)
    got = np.asarray(g(np.array(s), np.array(u))).ravel()
    np.testing.assert_allclose(got, euler_step(np.array(s), np.array(u), 0.25, p), atol=1e-12)


def test_casadi_rhs_is_symbolic_column():
    xs, us = ca.SX.sym("x", 4), ca.SX.sym("u", 2)
    out = bicycle_rhs(xs, us)
    assert isinstance(out, ca.SX)
    assert out.shape == (4, 1)
    # MX works too
    xm, um = ca.MX.sym("x", 4), ca.MX.sym("u", 2)
    f = ca.Function("f", [xm, um], [bicycle_rhs(xm, um)])
    s, u = np.array([1.0, 2.0, 15.0, 0.1]), np.array([0.5, 0.05])
    np.testing.assert_allclose(np.asarray(f(s, u)).ravel(), bicycle_rhs(s, u), atol=1e-12)


# ------------------------------------------------------------------ params
def test_bicycle_params_validation():
    assert BicycleParams().wheelbase == 5.0
    with pytest.raises(LFGCInputError, match=r"BicycleParams\.l_f must be > 0, got -1"):
        BicycleParams(l_f=-1.0)
    with pytest.raises(LFGCInputError,
                       match=r"BicycleParams\.l_r must be a finite number, got nan"):
        BicycleParams(l_r=float("nan"))
    with pytest.raises(LFGCInputError, match=r"BicycleParams\.l_r must be > 0, got 0"):
        BicycleParams(l_r=0)


# ---------------------------------------------------- longitudinal (eq. (4) `eqn:double_int`)
@pytest.mark.parametrize(
    ("x", "v", "a", "dt", "expected"),
    [
        (0.0, 20.0, 2.0, 1.0, (21.0, 22.0)),  # free: x + v dt + a dt^2/2
        (10.0, 20.0, 0.0, 2.0, (50.0, 20.0)),  # constant speed
        (0.0, 20.0, -4.0, 1.0, (18.0, 16.0)),  # free braking
        # hits v_max = 35 after 0.5 s: 34*0.5 + 0.5*2*0.25 + 35*0.5
        (0.0, 34.0, 2.0, 1.0, (34.75, 35.0)),
        # hits v_min = 8 after 0.5 s: 10*0.5 - 0.5*4*0.25 + 8*0.5
        (0.0, 10.0, -4.0, 1.0, (8.5, 8.0)),
        # already on the limit: stays there
        (0.0, 35.0, 2.0, 1.0, (35.0, 35.0)),
        (0.0, 8.0, -4.0, 1.0, (8.0, 8.0)),
        # reaches v_max exactly at the end of the step
        (0.0, 33.0, 2.0, 1.0, (34.0, 35.0)),
    ],
)
def test_longitudinal_step_hand_numbers(x, v, a, dt, expected):
    xn, vn = longitudinal_step(x, v, a, dt, 8.0, 35.0)
    assert float(xn) == pytest.approx(expected[0], abs=1e-12)
    assert float(vn) == pytest.approx(expected[1], abs=1e-12)


def test_longitudinal_step_stop_at_zero():
    # v_min = 0: the vehicle stops after 0.5 s and stays put: 2*0.5 - 0.5*4*0.25 = 0.5
    xn, vn = longitudinal_step(0.0, 2.0, -4.0, 1.0, 0.0, 35.0)
    assert float(xn) == pytest.approx(0.5, abs=1e-12)
    assert float(vn) == 0.0


def test_longitudinal_step_broadcasts():
    x = np.zeros(3)
    v = np.array([20.0, 34.0, 10.0])
    a = np.array([[2.0], [-4.0]])
    xn, vn = longitudinal_step(x, v, a, 1.0, 8.0, 35.0)
    assert xn.shape == vn.shape == (2, 3)
    np.testing.assert_allclose(vn, [[22.0, 35.0, 12.0], [16.0, 30.0, 8.0]])
    np.testing.assert_allclose(xn, [[21.0, 34.75, 11.0], [18.0, 32.0, 8.5]])


def test_longitudinal_step_tiny_acceleration_is_warning_free():
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        xn, vn = longitudinal_step(0.0, 20.0, 1e-310, 1.0, 8.0, 35.0)
    assert (float(xn), float(vn)) == (20.0, 20.0)


def test_longitudinal_step_tiny_acceleration_value():
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        xn, vn = longitudinal_step(0.0, 20.0, 1e-310, 1.0, 8.0, 35.0)
    assert (float(xn), float(vn)) == (20.0, 20.0)


@settings(max_examples=200, deadline=None)
@given(
    v=st.floats(8.0, 35.0),
    a=st.floats(-8.0, 8.0),
    dt=st.floats(0.01, 3.0),
    frac=st.floats(0.0, 1.0),
)
def test_longitudinal_step_semigroup_and_limits(v, a, dt, frac):
    """Exact integration: one step of dt equals a step of frac*dt followed by the rest."""
    v_min, v_max = 8.0, 35.0
    x1, v1 = longitudinal_step(0.0, v, a, dt, v_min, v_max)
    xa, va = longitudinal_step(0.0, v, a, frac * dt, v_min, v_max)
    x2, v2 = longitudinal_step(xa, va, a, (1 - frac) * dt, v_min, v_max)
    assert float(x2) == pytest.approx(float(x1), abs=1e-9)
    assert float(v2) == pytest.approx(float(v1), abs=1e-9)
    assert v_min - 1e-12 <= float(v1) <= v_max + 1e-12
    # the travelled distance lies between the extreme-speed bounds
    assert v_min * dt - 1e-9 <= float(x1) <= v_max * dt + 1e-9
    # and equals the integral of the clipped speed: v(t) = clip(v + a t)
    ts = np.linspace(0.0, dt, 2001)
    speeds = np.clip(v + a * ts, v_min, v_max)
    integral = np.sum(0.5 * (speeds[1:] + speeds[:-1]) * np.diff(ts))
    assert float(x1) == pytest.approx(integral, abs=1e-4 * max(1.0, dt))


def test_curvature_and_steering_inverse_by_hand():
    # a circle of radius 50 m at 20 m/s: kappa = 1/50, centripetal a = v^2 / R = 8 m/s^2
    from lfgc_opt.dynamics import path_curvature, steering_for_curvature

    assert path_curvature(20.0, 0.0, 0.0, 8.0) == pytest.approx(0.02)
    assert path_curvature(0.0, 20.0, -8.0, 0.0) == pytest.approx(0.02)  # heading north
    p = BicycleParams()  # wheelbase 5 m
    delta = steering_for_curvature(0.02, p)
    assert delta == pytest.approx(np.arctan(0.1))
    # its slip angle of eq. (1) `eq:kinematic_bicycle`: tan(beta) = l_r / L tan(delta)
    # = l_r kappa = 2.5 * 0.02
    beta = float(np.arctan(p.l_r / p.wheelbase * np.tan(delta)))
    assert np.tan(beta) == pytest.approx(0.05)
