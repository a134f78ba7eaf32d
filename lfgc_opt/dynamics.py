"""Vehicle models (paper Sec. II-A, II-B, II-D: eqs. (1) `eq:kinematic_bicycle`, (2) `eq:sys_dyn`
and (4) `eqn:double_int`).

One definition of the kinematic bicycle serves both numpy (batched, arrays shaped
``(..., 4)`` / ``(..., 2)``) and CasADi (symbolic ``SX``/``MX`` column vectors), so the
simulator, the sampled controller and the CasADi refinement integrate the same model.

State ``s = [x, y, v, psi]`` (m, m, m/s, rad); input ``u = [a, delta_f]`` (m/s^2, rad).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .validation import require_positive

STATE_DIM = 4
CONTROL_DIM = 2


@dataclass(frozen=True)
class BicycleParams:
    """Distances from the centre of gravity to the axles.

    Defaults follow highway-env's kinematic bicycle (l_f = l_r = 2.5 m, wheelbase 5 m).
    """

    l_f: float = 2.5  # m, CG to front axle
    l_r: float = 2.5  # m, CG to rear axle

    def __post_init__(self):
        require_positive("BicycleParams.l_f", self.l_f)
        require_positive("BicycleParams.l_r", self.l_r)

    @property
    def wheelbase(self) -> float:
        return self.l_f + self.l_r


class _NumpyOps:
    sin = staticmethod(np.sin)
    cos = staticmethod(np.cos)
    tan = staticmethod(np.tan)
    arctan = staticmethod(np.arctan)

    @staticmethod
    def split(z, n):
        z = np.asarray(z, dtype=float)
        return [z[..., i] for i in range(n)]

    @staticmethod
    def stack(parts):
        return np.stack(np.broadcast_arrays(*parts), axis=-1)


class _CasadiOps:
    """The same operations on CasADi symbols (SX/MX): the one CasADi back end of the
    model functions, used by the refiner's NLP through :func:`casadi_ops`."""

    def __init__(self):
        import casadi as ca

        self.ca = ca
        self.sin, self.cos, self.tan, self.arctan = ca.sin, ca.cos, ca.tan, ca.atan

    def split(self, z, n):
        return [z[i] for i in range(n)]

    def stack(self, parts):
        return self.ca.vertcat(*parts)


def casadi_ops() -> _CasadiOps:
    """The CasADi operations for the ``ops`` argument of :func:`slip_angle` (imports
    casadi on first use, so the numpy path never needs it)."""
    return _CasadiOps()


def _ops_for(z):
    if isinstance(z, np.ndarray) or np.isscalar(z) or isinstance(z, (list, tuple)):
        return _NumpyOps
    return casadi_ops()


def slip_angle(delta_f, params: BicycleParams, ops=_NumpyOps):
    """beta = atan(l_r / (l_f + l_r) * tan(delta_f)), eq. (1) `eq:kinematic_bicycle`."""
    return ops.arctan(params.l_r / params.wheelbase * ops.tan(delta_f))


def path_curvature(vx, vy, ax, ay, speed=None):
    """Curvature kappa = (vx ay - vy ax) / v^3 [1/m] of a planar path from its velocity
    and acceleration (v = |(vx, vy)| > 0; the caller decides what a standstill means).
    ``speed``: ``np.hypot(vx, vy)`` if the caller has it already."""
    v = np.hypot(vx, vy) if speed is None else speed
    return (vx * ay - vy * ax) / v ** 3


def steering_for_curvature(kappa, params: BicycleParams):
    """Front steering delta_f = atan((l_f + l_r) kappa) that drives the curvature kappa:
    the quasi-static inverse of eq. (1) `eq:kinematic_bicycle` (slip-angle rate
    neglected; its slip angle has tan(beta) = l_r kappa). The one inverse of the planning
    states' curvature, used by the refiner and by ``trajectories`` (the library's heading
    and steering)."""
    return np.arctan(params.wheelbase * kappa)


def bicycle_rhs(state, control, params: BicycleParams = BicycleParams()):
    """Continuous-time kinematic bicycle with front steering, eq. (1) `eq:kinematic_bicycle`.

    Works on numpy arrays ``(..., 4)``/``(..., 2)`` and on CasADi column vectors.
    Returns ``ds/dt`` with the same layout as ``state``.
    """
    ops = _ops_for(state)
    _, _, v, psi = ops.split(state, STATE_DIM)
    a, delta_f = ops.split(control, CONTROL_DIM)
    beta = slip_angle(delta_f, params, ops)
    return ops.stack(
        [
            v * ops.cos(psi + beta),
            v * ops.sin(psi + beta),
            a,
            v / params.l_r * ops.sin(beta),
        ]
    )


def euler_step(state, control, dt: float, params: BicycleParams = BicycleParams()):
    """Forward-Euler discretisation of eq. (1) `eq:kinematic_bicycle` with period ``dt`` (eq. (2)
    `eq:sys_dyn`)."""
    return state + dt * bicycle_rhs(state, control, params)


def integrate_bicycle(state0, controls, dt: float, params: BicycleParams = BicycleParams()):
    """Roll eq. (2) `eq:sys_dyn` forward under a control sequence ``(..., T, 2)``; returns
    ``(..., T+1, 4)``."""
    state = np.asarray(state0, dtype=float)
    controls = np.asarray(controls, dtype=float)
    out = [state]
    for k in range(controls.shape[-2]):
        state = euler_step(state, controls[..., k, :], dt, params)
        out.append(state)
    return np.stack(out, axis=-2)


def longitudinal_step(x, v, a, dt: float, v_min: float, v_max: float):
    """Exact zero-order-hold integration of the longitudinal model, eq. (4) `eqn:double_int`,
    with speed limits.

    Eq. (4) `eqn:double_int` is the bicycle with psi = delta_f = 0: x' = v, v' = a. The
    acceleration ``a`` is held over ``dt`` until the speed reaches ``v_min`` or ``v_max``, after
    which the speed stays there (the 81-profile library of Sec. II-D "enforces the speed limits").
    Exact rather than Euler integration is used because at dT = 1 s Euler's position error
    a dT^2 / 2 (2 m at 4 m/s^2) is as large as the residuals the role estimator reads.
    Broadcasts over arrays; returns ``(x_next, v_next)``.
    """
    x = np.asarray(x, dtype=float)
    v = np.asarray(v, dtype=float)
    a = np.asarray(a, dtype=float)
    v_free = v + a * dt
    up, down = a > 0, a < 0
    # A vehicle below the floor (a car in a jam under the highway library's 8 m/s) keeps
    # its speed when it brakes: braking never raises the speed. Clipping to the floor
    # instead predicted a car at 5 m/s that brakes at 8 m/s, faster than one that keeps
    # its speed (dense_slow: a yielding car stopped behind a waiting ego was predicted to
    # drive into every merge in front of it). Within the limits this is the plain clip.
    # Above v_max the clip stays as it was: the policy networks' reach-gap features
    # (learning.learned.FeatureMap) were built with it.
    lo = np.minimum(v_min, v)
    hi = v_max
    hits = up & (v_free > hi)
    hits |= down & (v_free < lo)
    if not hits.any():  # the common case: no limit reached within dt
        # a (dt^2 / 2) is (a / 2) dt^2 bitwise (halving is exact) with one array op less;
        # this runs ~20 times per controller step (library rollout, predictions)
        return x + v * dt + a * (0.5 * dt**2), v_free
    limit = np.where(up, hi, lo)
    t_hit = np.where(hits, np.minimum(np.maximum((limit - v) / np.where(a == 0, 1.0, a), 0.0),
                                      dt), dt)
    v_next = np.where(hits, limit, v_free)
    x_next = x + v * t_hit + 0.5 * a * t_hit**2 + np.where(hits, limit * (dt - t_hit), 0.0)
    return x_next, v_next
