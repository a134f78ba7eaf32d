"""Trajectory libraries: the vehicles' action sets (Sec. II-D, eqs. (4) `eqn:double_int` and
(5) `eqn:5th_order_poly`).

Interacting (highway) vehicles: 81 = 3^N piecewise-constant acceleration profiles of the
longitudinal model (eq. (4) `eqn:double_int`), speeds clipped to the limits.

Ego: an outer product of longitudinal profiles and lateral plans. The longitudinal part is
again a piecewise-constant acceleration profile; the lateral part is built from quintic
polynomials (eq. (5) `eqn:5th_order_poly`) glued together. With the defaults (N = 4):

    162 = 27 longitudinal profiles x 6 lateral plans

- 27 = 3^3: one of (slow down, keep, speed up) for step 0, for step 1, and one held over
  steps 2..N-1 (the discount makes the late steps matter least);
- 6 lateral plans when lane keeping in the acceleration lane: lane keeping; a lane change
  (quintic, T_lc = 3 s) starting at step t for each t = 0..N-1; and a "nudge" (a lane
  change started now and aborted after one step), the prepositioning towards the lane
  marker the paper describes in Sec. V;
- in the middle of a lane change the 6 slots hold: continue; abort at step t = 0..N-1
  (quintic back to the original lane, T_abort), valid only while the lane change is
  still under way at that step; and one unused slot -> at most 4 x 27 = 108 (e.g. 81
  one second into a 3 s lane change with dT = 1 s);
- once in the target lane only lane keeping remains -> 27.

Libraries are padded to the fixed size with a ``valid`` mask so that batches of states in
different modes stay rectangular.

At a crawl, lane keeping (the settle onto the lane centre) and the aborts of a lane
change under way are tied to the travelled distance: where the time-parameterised quintic
would move sideways faster than tan(0.8 psi_max) times the forward speed, it is followed
at the progress time tau, dtau/dt = min(1, vx / v_ref) (:func:`_progress_time`), so that
a car at rest does not move sideways (docs/design.md, "Lateral motion tied to the
travelled distance"). At cruising speed tau = t and the library is unchanged.

The ego planning state is the 8-vector ``[x, y, vx, vy, ax, ay, lc_elapsed, lane]``:
position, velocity and acceleration per axis (the quintic boundary conditions), the time
since the current lane change started (-1 when lane keeping) and the lane being kept (the
origin lane during a lane change).

Size (~700 lines): the ego and highway trajectory libraries of Sec. II-D (quintic
lateral plans, acceleration profiles, the progress-time warping at a crawl and the
derived heading / steering); the lateral-plan bookkeeping and the warping share one set
of arrays.
"""

from __future__ import annotations

import functools
import itertools
from dataclasses import dataclass
from functools import cached_property

import numpy as np

from .config import LibraryConfig
from .dynamics import BicycleParams, longitudinal_step, path_curvature, steering_for_curvature
from .road import MergeRoad
from .validation import require_finite

EGO_DIM = 8
#: speed [m/s] below which a library sample counts as stopped (its heading is held)
STOPPED_SPEED = 1.0
#: share of ``psi_max`` the course of a slow lane change may use when its duration is
#: chosen (:func:`lane_change_durations`); the rest is left for the slip angle (the yaw
#: differs from the course by beta, eq. (1) `eq:kinematic_bicycle`) and for slower profiles
#: than the fastest one
LC_HEADING_SHARE = 0.8
X, Y, VX, VY, AX, AY, LC_ELAPSED, LANE = range(EGO_DIM)
KEEPING = -1.0
#: "never" for the switch and bookkeeping times of :class:`_LateralPlans` [s] (finite, so
#: that differences stay finite)
_NEVER = 1e9
#: reference speed [m/s] below which a lateral plan is not tied to the travelled distance
#: (a plan that does not move laterally at all; see :func:`_progress_time`)
_MIN_REFERENCE_SPEED = 1e-9
#: lateral velocity [m/s] and acceleration [m/s^2] of the current state up to which the
#: ego counts as laterally at rest (numerical noise of a refined plan's end state)
_REST_TOLERANCE = 1e-9


# ------------------------------------------------------- quintic (eq. (5) `eqn:5th_order_poly`)
def solve_quintic(start, end, duration):
    """Coefficients c0..c5 of p(t) = sum c_k t^k matching position, velocity and
    acceleration at t = 0 (``start[..., :3]``) and at t = ``duration`` (``end[..., :3]``).

    This is the boundary-value problem of eq. (5) `eqn:5th_order_poly` for one axis, solved in
    closed form (the 6 x 6 linear system has an explicit inverse). Broadcasts; returns ``(..., 6)``.
    """
    start = np.asarray(start, dtype=float)
    end = np.asarray(end, dtype=float)
    T = np.asarray(duration, dtype=float)
    p0, v0, a0 = start[..., 0], start[..., 1], start[..., 2]
    p1, v1, a1 = end[..., 0], end[..., 1], end[..., 2]
    return _quintic_coefficients(p0, v0, a0, p1, v1, a1, T)


def _quintic_coefficients(p0, v0, a0, p1, v1, a1, T):
    """The closed form of :func:`solve_quintic` on its boundary values (arrays that
    broadcast). Written into one preallocated ``(..., 6)`` array: the library is built
    every control step, and stacking six broadcast views cost more than the algebra."""
    T2, T3 = T * T, T * T * T
    c3 = (20 * (p1 - p0) - (8 * v1 + 12 * v0) * T - (3 * a0 - a1) * T2) / (2 * T3)
    c4 = (30 * (p0 - p1) + (14 * v1 + 16 * v0) * T + (3 * a0 - 2 * a1) * T2) / (2 * T3 * T)
    c5 = (12 * (p1 - p0) - 6 * (v1 + v0) * T - (a0 - a1) * T2) / (2 * T3 * T2)
    out = np.empty(np.shape(c5) + (6,))  # c5 depends on every input: the broadcast shape
    out[..., 0] = p0
    out[..., 1] = v0
    out[..., 2] = 0.5 * a0
    out[..., 3] = c3
    out[..., 4] = c4
    out[..., 5] = c5
    return out


def eval_quintic(coeffs, t):
    """Position, velocity and acceleration of the quintic at times ``t`` (broadcast)."""
    c = np.asarray(coeffs, dtype=float)
    t = np.asarray(t, dtype=float)
    c0, c1, c2, c3, c4, c5 = (c[..., k] for k in range(6))
    p = c0 + t * (c1 + t * (c2 + t * (c3 + t * (c4 + t * c5))))
    return (p,) + _quintic_rates(c1, c2, c3, c4, c5, t)


def _quintic_rates(c1, c2, c3, c4, c5, t):
    """Velocity and acceleration of the quintic (the part of :func:`eval_quintic` that
    :func:`lane_change_durations` needs)."""
    v = c1 + t * (2 * c2 + t * (3 * c3 + t * (4 * c4 + t * 5 * c5)))
    a = 2 * c2 + t * (6 * c3 + t * (12 * c4 + t * 20 * c5))
    return v, a


def _piece_eval(coeffs, duration, goal, tau):
    """A quintic piece (coefficients ``(..., 6)``, ``duration``, ``goal`` shaped ``(...)``)
    evaluated at ``tau`` ``(..., *extra)`` since the piece began: the quintic, clamped to
    its start before 0 and at rest on ``goal`` from ``duration`` on."""
    extra = (1,) * (tau.ndim - duration.ndim)
    d = duration.reshape(duration.shape + extra)
    g = goal.reshape(goal.shape + extra)
    c = coeffs.reshape(duration.shape + extra + (6,))
    # maximum/minimum: np.clip bitwise, without its Python-level wrapper (18 calls a step)
    p, v, a = eval_quintic(c, np.minimum(np.maximum(tau, 0.0), d))
    done = tau >= d
    return np.where(done, g, p), np.where(done, 0.0, v), np.where(done, 0.0, a)


def _piece(start, goal, duration):
    """(coefficients, duration, goal) of the quintic from lateral state ``start``
    (..., 3) to rest on ``goal`` in ``duration`` (eq. (5) `eqn:5th_order_poly`)."""
    duration = np.maximum(np.asarray(duration, dtype=float), 1e-6)
    goal = np.asarray(goal, dtype=float)
    start = np.asarray(start, dtype=float)
    return (_quintic_coefficients(start[..., 0], start[..., 1], start[..., 2], goal, 0.0, 0.0,
                                  duration), duration, goal)


def lane_change_durations(start, goal, T_min, v_start, cfg: LibraryConfig, n_grid: int = 13,
                          n_s: int = 21):
    """Shortest duration in [``T_min``, ``cfg.T_lc_max``] of the quintic from the lateral
    state ``start`` (..., 3) to rest on ``goal`` (...) whose course stays within
    ``LC_HEADING_SHARE * psi_max`` along the fastest profile of the library (the top
    acceleration level from ``v_start``, capped at the speed limit).

    Why: the lateral plans are time-parameterised (eq. (5) `eqn:5th_order_poly` in t), so a 3 s lane
    change at walking speed needs the car to drive sideways (|psi| > psi_max) and every one is
    excluded -- an ego that stopped before the lane end could never merge, however
    clear the target lane. A longer quintic at low speed keeps the lateral velocity a
    fraction of the forward one. At cruising speed the shortest duration ``T_min`` is
    already within the bound and is returned unchanged (the library is then identical to
    the fixed-T_lc one). Durations are tried on ``n_grid`` points, the course on ``n_s``
    points of each quintic; if none fits, ``T_lc_max`` (scored and excluded as usual).

    The quintic's lateral acceleration must also stay within ``cfg.ay_max``: the
    continuation of a lane change under way finishes in ``T_lc - lc_elapsed``, which is
    right for a state on the nominal quintic but not for one that lags or leads it (a
    refined or tracked plan, a measured state). Measured: refined-ipopt, dense_slow
    seed 1, episode 541 -- 0.12 s left from y = 3.78 m, vy = 0.22 m/s made the
    continuation ask for 34 m/s^2, every "continue" left the road, and the fallback's
    abort struck the end barrier. On the nominal quintic (peak 5.77 dy / T^2 =
    2.4 m/s^2 for 3.7 m in 3 s) the duration is unchanged.
    """
    start = np.asarray(start, dtype=float)
    goal = np.asarray(goal, dtype=float)
    T_min = np.asarray(T_min, dtype=float)
    v_start = np.asarray(v_start, dtype=float)
    bound = np.tan(LC_HEADING_SHARE * cfg.psi_max)
    # Fast path (cruising speed, every control step): the quintic's lateral speed is at
    # most 1.875 |dy| / T + |vy0| + 0.07 |ay0| T (the maxima of its three velocity basis
    # functions on [0, T]; 0.1 is used for 0.07) and vx >= v_start on the fastest profile.
    vy_peak = (1.875 * np.abs(goal - start[..., 0]) / T_min + np.abs(start[..., 1])
               + 0.1 * np.abs(start[..., 2]) * T_min)
    # Likewise the lateral acceleration: at most 5.78 |dy| / T^2 + 3.95 |vy0| / T + |ay0|
    # (the maxima of the acceleration basis functions: 10/sqrt(3), 3.94, 1).
    ay_peak = (5.78 * np.abs(goal - start[..., 0]) / T_min**2
               + 3.95 * np.abs(start[..., 1]) / T_min + np.abs(start[..., 2]))
    if np.all(vy_peak <= bound * v_start) and np.all(ay_peak <= cfg.ay_max):
        return T_min
    T_max = np.maximum(T_min, cfg.T_lc_max)
    frac = np.linspace(0.0, 1.0, n_grid)
    Ts = T_min[..., None] + (T_max - T_min)[..., None] * frac  # (..., G)
    st = start[..., None, :]
    coeffs = _quintic_coefficients(st[..., 0], st[..., 1], st[..., 2], goal[..., None], 0.0,
                                   0.0, Ts)  # (..., G, 6)
    tau = Ts[..., None] * np.linspace(0.0, 1.0, n_s)  # (..., G, S)
    vy, ay = _quintic_rates(*(coeffs[..., None, k] for k in range(1, 6)), tau)
    v_top = max(cfg.accel_levels)
    vx = np.minimum(v_start[..., None, None] + v_top * tau, cfg.ego_v_limits[1])
    ok = ((np.abs(vy) <= bound * vx + 1e-9)
          & (np.abs(ay) <= cfg.ay_max + 1e-9)).all(axis=-1)  # (..., G)
    first = np.where(ok.any(axis=-1), ok.argmax(axis=-1), n_grid - 1)
    return np.take_along_axis(Ts, first[..., None], axis=-1)[..., 0]


@dataclass
class _LateralPlans:
    """Lateral plans of S slots for B states, each ``(B, S)`` (coefficients ``(B, S, 6)``),
    as functions of the plan's progress time tau (:func:`_progress_time`).

    Piece ``a`` runs from tau = 0, piece ``b`` from ``t_switch`` on (``inf``: a single
    piece, :data:`_NEVER`). Bookkeeping: a lane change under way from ``lc_start`` (tau) with
    ``lc_elapsed = e_start + rate (tau - lc_start)`` until ``lc_start + lc_duration``
    (then lane = target); from ``t_keep`` on the slot is lane keeping in the origin lane
    again (an abort or the nudge)."""

    a: tuple
    b: tuple
    t_switch: np.ndarray
    lc_start: np.ndarray
    e_start: np.ndarray
    rate: np.ndarray
    lc_duration: np.ndarray
    t_keep: np.ndarray
    ok: np.ndarray

    @staticmethod
    def stack(parts):
        """Concatenate slot groups along S."""
        def cat(vals):
            if isinstance(vals[0], tuple):
                return tuple(np.concatenate(v, axis=1) for v in zip(*vals))
            return np.concatenate(vals, axis=1)
        names = _LateralPlans.__dataclass_fields__
        return _LateralPlans(**{n: cat([getattr(p, n) for p in parts]) for n in names})

    def select(self, mask, other):
        """Per state: ``self`` where ``mask`` ``(B,)``, else ``other``."""
        def pick(x, y):
            if isinstance(x, tuple):
                return tuple(pick(u, v) for u, v in zip(x, y))
            m = mask.reshape((-1,) + (1,) * (x.ndim - 1))
            return np.where(m, x, y)
        names = _LateralPlans.__dataclass_fields__
        return _LateralPlans(**{n: pick(getattr(self, n), getattr(other, n)) for n in names})

    def lateral(self, tau):
        """(y, dy/dtau, d2y/dtau2) at progress times ``tau`` ``(B, S, *extra)``."""
        extra = (1,) * (tau.ndim - 2)
        ts = self.t_switch.reshape(self.t_switch.shape + extra)
        pa = _piece_eval(*self.a, tau)
        pb = _piece_eval(*self.b, tau - ts)
        before = tau < ts - 1e-9
        return [np.where(before, u, v) for u, v in zip(pa, pb)]

    def take(self, slots) -> _LateralPlans:
        """The plans of the slot indices ``slots`` only."""
        def pick(x):
            return tuple(pick(u) for u in x) if isinstance(x, tuple) else x[:, slots]
        names = _LateralPlans.__dataclass_fields__
        return _LateralPlans(**{n: pick(getattr(self, n)) for n in names})

    def speed_bound(self, horizon: float) -> np.ndarray:
        """Upper bound ``(B, S)`` of |dy/dtau| over the horizon: per piece
        1.875 |dy| / T + |vy0| + 0.1 |ay0| T, the maxima of the quintic's three velocity
        basis functions on [0, T] (0.1 for 0.07); piece ``b`` only if it starts in time."""
        def bound(piece):
            c, d, g = piece
            return (1.875 * np.abs(g - c[..., 0]) / d + np.abs(c[..., 1])
                    + 0.2 * np.abs(c[..., 2]) * d)
        return np.maximum(bound(self.a), np.where(self.t_switch < horizon, bound(self.b), 0.0))

    def bookkeeping(self, tau, lane0, target):
        """(lc_elapsed, lane) at progress times ``tau`` ``(B, S, *extra)``."""
        extra = (1,) * (tau.ndim - 2)

        def e(x):
            return x.reshape(x.shape + extra)

        lane0 = lane0.reshape((-1, 1) + extra)
        since = tau - e(self.lc_start)
        pre = since < -1e-9
        done = since >= e(self.lc_duration) - 1e-9
        keep = tau >= e(self.t_keep) - 1e-9
        el = np.where(pre | done | keep, KEEPING, e(self.e_start) + e(self.rate) * since)
        ln = np.where(done & ~pre & ~keep, float(target), lane0 + 0.0 * tau)
        return el, ln


def _clipped_ramp_integral(u0, a, s, lo, hi):
    """Exact integral over [0, s] of clip(u0 + a t, lo, hi) (broadcasts).

    clip(u, lo, hi) = lo + relu(u - lo) - relu(u - hi), and the integral of
    relu(c + a t) is (relu(c + a s)^2 - relu(c)^2) / (2 a) (s relu(c) for a = 0)."""
    a_safe = np.where(a == 0.0, 1.0, a)

    def ramp(c):
        r = (np.maximum(c + a * s, 0.0) ** 2 - np.maximum(c, 0.0) ** 2) / (2.0 * a_safe)
        return np.where(a == 0.0, s * np.maximum(c, 0.0), r)

    return lo * s + ramp(u0 - lo) - ramp(u0 - hi)


def _progress_time(v_bounds, profiles, dT: float, times, v_ref, v_limits):
    """Progress time tau(t) = int_0^t min(1, vx(s) / v_ref) ds of each lateral slot under
    each longitudinal profile, exact: ``(B, S, P, T)``.

    ``v_bounds`` ``(B, P, N+1)``: the speeds at the step boundaries; within step k the
    speed is clip(v_k + a_k s, v_min, v_max) (eq. (4) `eqn:double_int` with limits), so
    min(vx, v_ref) is the clip of the same ramp to [min(v_min, v_ref), min(v_max, v_ref)] and its
    integral has a closed form (:func:`_clipped_ramp_integral`) -- the same tau on every sampling
    grid. ``v_ref`` ``(B, S, P, 1)``.
    """
    n_steps = profiles.shape[1]
    V = v_ref
    lo, hi = np.minimum(v_limits[0], V), np.minimum(v_limits[1], V)
    vb = v_bounds[:, None]  # (B, 1, P, N+1)
    full = _clipped_ramp_integral(vb[..., :n_steps], profiles, dT, lo, hi)  # (B, S, P, N)
    cum = np.concatenate([np.zeros(full.shape[:-1] + (1,)), np.cumsum(full, axis=-1)],
                         axis=-1)
    times = np.asarray(times, dtype=float)
    k = np.minimum((times / dT + 1e-9).astype(int), n_steps - 1)
    part = _clipped_ramp_integral(vb[..., k], profiles[:, k], times - k * dT, lo, hi)
    return (cum[..., k] + part) / V


# ---------------------------------------------------- longitudinal (eq. (4) `eqn:double_int`)
def acceleration_profiles(levels, n_steps: int, n_free: int | None = None) -> np.ndarray:
    """All level sequences: ``levels^n_free`` rows of ``n_steps`` accelerations, the last
    free level held over the remaining steps. Row order is lexicographic (step 0 first).

    A fresh copy of a cached table (the library is built every control step; building the
    table from the level tuples cost more than the copy)."""
    n_free = n_steps if n_free is None else n_free
    return _profiles_table(tuple(float(a) for a in levels), int(n_steps), int(n_free)).copy()


@functools.lru_cache(maxsize=32)
def _profiles_table(levels: tuple, n_steps: int, n_free: int) -> np.ndarray:
    rows = []
    for combo in itertools.product(levels, repeat=n_free):
        rows.append(list(combo) + [combo[-1]] * (n_steps - n_free))
    out = np.asarray(rows, dtype=float)
    out.setflags(write=False)
    return out


def longitudinal_rollout(x0, v0, profiles, dT: float, times, v_limits,
                         boundaries: bool = False):
    """Exact states of eq. (4) `eqn:double_int` under piecewise-constant accelerations.

    ``x0``, ``v0``: ``(B,)``; ``profiles``: ``(P, N)``; ``times``: ``(T,)`` in [0, N dT].
    Returns ``x, v, a`` shaped ``(B, P, T)`` (``a`` is the applied acceleration, 0 while
    the speed sits on a limit), and with ``boundaries`` also the speeds at the step
    boundaries ``(B, P, N+1)``.
    """
    x0 = np.asarray(x0, dtype=float)[:, None]
    v0 = np.asarray(v0, dtype=float)[:, None]
    v_min, v_max = v_limits
    n_steps = profiles.shape[1]
    xs, vs = [np.broadcast_to(x0, (x0.shape[0], len(profiles)))], [
        np.broadcast_to(v0, (v0.shape[0], len(profiles)))
    ]
    for k in range(n_steps):
        xn, vn = longitudinal_step(xs[-1], vs[-1], profiles[None, :, k], dT, v_min, v_max)
        xs.append(xn)
        vs.append(vn)
    xb, vb = np.stack(xs, axis=-1), np.stack(vs, axis=-1)  # (B, P, N+1) at step boundaries
    times = np.asarray(times, dtype=float)
    k = np.minimum((times / dT + 1e-9).astype(int), n_steps - 1)
    tau = times - k * dT
    acc = profiles[None, :, k]
    x, v = longitudinal_step(xb[..., k], vb[..., k], acc, tau, v_min, v_max)
    free = (acc > 0) & (v < v_max - 1e-9) | (acc < 0) & (v > v_min + 1e-9)
    if boundaries:
        return x, v, np.where(free, acc, 0.0), vb
    return x, v, np.where(free, acc, 0.0)


# ------------------------------------------------------------------------ trajectory sets
@dataclass(frozen=True)
class EgoLibrary:
    """A batch of ego trajectory libraries sampled at ``times``.

    Arrays are ``(B, K, T)`` with K = number of trajectories (162 by default) and ``valid``
    is ``(B, K)``. Trajectory index ``k = lateral_slot * n_profiles + profile``.
    """

    times: np.ndarray
    x: np.ndarray
    y: np.ndarray
    vx: np.ndarray
    vy: np.ndarray
    ax: np.ndarray
    ay: np.ndarray
    lc_elapsed: np.ndarray
    lane: np.ndarray
    valid: np.ndarray
    n_profiles: int
    bicycle: BicycleParams

    # Derived quantities are computed once per library (the controller reads each several
    # times per step) and carried over by ``subsample``; the arrays are never mutated.
    @cached_property
    def speed(self) -> np.ndarray:
        return np.hypot(self.vx, self.vy)

    @cached_property
    def _course_and_curvature(self):
        v = self.speed
        course = np.arctan2(self.vy, self.vx)
        # A (nearly) stopped car keeps its heading and does not steer: below
        # STOPPED_SPEED the direction of the velocity and the path curvature (~ 1/v^2)
        # are numerical noise -- a lane-keeping quintic still settling by millimetres
        # while braking to a stop gave headings up to pi/2, which excluded every stop in
        # the lane and turned its c-zone across the marking (a plan into the
        # acceleration-lane end then looked no worse). Such samples take the course of
        # the last moving sample (0 if none) and zero curvature.
        still = v < STOPPED_SPEED
        if still.any():
            idx = np.where(still, 0, np.arange(v.shape[-1]))
            idx = np.maximum.accumulate(idx, axis=-1)
            first_moving = ~still[..., :1]
            course = np.where(still, np.take_along_axis(course, idx, axis=-1), course)
            course = np.where(still & (idx == 0) & ~first_moving, 0.0, course)
        with np.errstate(divide="ignore", invalid="ignore"):
            kappa = np.where(v > STOPPED_SPEED,
                             path_curvature(self.vx, self.vy, self.ax, self.ay, v), 0.0)
        return course, kappa

    @cached_property
    def steering(self) -> np.ndarray:
        """Front steering angle delta_f realising the path curvature: the quasi-static
        inverse of eq. (1) `eq:kinematic_bicycle` (slip-angle rate neglected; re-integrating eq. (1)
        `eq:kinematic_bicycle` open loop with these inputs drifts by ~0.2 m over a lane change --
        see docs/design.md)."""
        _, kappa = self._course_and_curvature
        return steering_for_curvature(kappa, self.bicycle)

    @cached_property
    def heading(self) -> np.ndarray:
        """Yaw psi = course - slip angle beta (eq. (1) `eq:kinematic_bicycle`)."""
        course, _ = self._course_and_curvature
        beta = np.arctan(self.bicycle.l_r / self.bicycle.wheelbase * np.tan(self.steering))
        return course - beta

    @cached_property
    def acceleration(self) -> np.ndarray:
        """Acceleration along the velocity, the bicycle input a."""
        v = self.speed
        with np.errstate(divide="ignore", invalid="ignore"):
            return np.where(v > 1e-6, (self.vx * self.ax + self.vy * self.ay) / v, self.ax)

    def plan_states(self) -> np.ndarray:
        """Ego planning states ``(B, K, T, 8)`` at every sample."""
        return np.stack(
            [self.x, self.y, self.vx, self.vy, self.ax, self.ay, self.lc_elapsed, self.lane],
            axis=-1,
        )

    def bicycle_states(self) -> np.ndarray:
        """Bicycle states [x, y, v, psi] ``(B, K, T, 4)``."""
        return np.stack([self.x, self.y, self.speed, self.heading], axis=-1)

    def _view(self, index) -> EgoLibrary:
        """The library restricted by ``index`` over (B, K, T); computed derived quantities
        are sliced along (only those of the parent that exist already)."""
        arrays = {name: getattr(self, name)[index] for name in STATE_FIELDS}
        t_index = index[-1] if isinstance(index, tuple) else slice(None)
        bk = index[:-1] if isinstance(index, tuple) else (index,)
        view = EgoLibrary(times=self.times[t_index], valid=self.valid[bk],
                          n_profiles=self.n_profiles, bicycle=self.bicycle, **arrays)
        for name in _DERIVED:
            if name in self.__dict__:
                value = self.__dict__[name]
                view.__dict__[name] = (tuple(a[index] for a in value) if isinstance(value, tuple)
                                       else value[index])
        return view

    def view_rows(self, rows) -> EgoLibrary:
        """The libraries of the batch rows ``rows`` (indices, repeats allowed)."""
        return self._view(np.asarray(rows, dtype=np.intp))

    def precompute(self, *names: str) -> EgoLibrary:
        """Compute the named derived quantities now (so that views made afterwards, e.g.
        by :meth:`subsample`, slice them instead of recomputing); returns ``self``."""
        for name in names:
            if name not in _DERIVED:
                raise ValueError(f"{name!r} is not a derived quantity; expected one of {_DERIVED}")
            getattr(self, name)
        return self

    def subsample(self, step: int) -> EgoLibrary:
        """The same library read every ``step``-th sample (e.g. fine grid -> control period)."""
        return self._view((slice(None), slice(None), slice(None, None, step)))

    def take(self, b: int, k: int) -> dict:
        """One trajectory as a dict of 1-D arrays (for plotting and refinement)."""
        one = self._view((slice(b, b + 1), slice(k, k + 1), slice(None)))
        out = {name: getattr(one, name)[0, 0] for name in STATE_FIELDS}
        out.update(
            t=self.times, v=one.speed[0, 0], psi=one.heading[0, 0],
            a=one.acceleration[0, 0], delta=one.steering[0, 0],
        )
        return out


#: The planning-state arrays of an :class:`EgoLibrary`, in planning-state order.
STATE_FIELDS = ("x", "y", "vx", "vy", "ax", "ay", "lc_elapsed", "lane")
_DERIVED = ("speed", "_course_and_curvature", "steering", "heading", "acceleration")


def sample_times(cfg: LibraryConfig, dt: float) -> np.ndarray:
    """Sample times 0, dt, ..., N dT."""
    n = int(round(cfg.N * cfg.dT / dt))
    return np.arange(n + 1) * dt


def build_ego_library(ego_states, cfg: LibraryConfig, road: MergeRoad, dt: float | None = None,
                      profile: int | None = None):
    """Ego trajectory library for each planning state in ``ego_states`` ``(B, 8)`` (Sec. II-D).

    ``dt`` is the sampling step (default: the control period dT; pass ``cfg.dt_fine`` for
    the fine grid). ``profile`` keeps only that longitudinal profile (with every lateral
    plan: K = 6), e.g. to resample one chosen trajectory finely, or a sequence of
    profile indices (K = 6 x their number). Returns an
    :class:`EgoLibrary`.
    """
    s = require_finite("ego planning state", ego_states)
    if s.ndim == 1:
        s = s[None]
    if s.shape[-1] != EGO_DIM:
        raise ValueError(f"ego planning state must have {EGO_DIM} entries, got shape {s.shape}")
    B = s.shape[0]
    dt = cfg.dT if dt is None else dt
    times = sample_times(cfg, dt)
    T = len(times)
    N, dT = cfg.N, cfg.dT
    L = cfg.n_lateral_plans

    # Longitudinal part (B, P, T).
    profiles = acceleration_profiles(cfg.accel_levels, N, cfg.ego_free_steps)
    if profile is not None:
        profiles = profiles[np.atleast_1d(profile)]
    lx, lvx, lax, vb = longitudinal_rollout(s[:, X], s[:, VX], profiles, dT, times,
                                            cfg.ego_v_limits, boundaries=True)

    # Lateral plans (B, L) as functions of the progress time, per mode, then selected
    # per batch element.
    y0 = s[:, [Y, VY, AY]]
    elapsed0 = s[:, LC_ELAPSED]
    lane0 = np.rint(s[:, LANE])
    changing = elapsed0 >= 0
    merged = ~changing & (lane0 == road.target_lane)
    c_lane, c_target = road.lane_center(lane0), road.lane_center(np.full(B, road.target_lane))
    steps = np.broadcast_to(np.arange(N) * dT, (B, N))  # the step starts 0, dT, .., (N-1) dT
    zeros, never = np.zeros((B, 1)), np.full((B, 1), _NEVER)

    def column(piece, n=1):
        return tuple(np.repeat(a[:, None], n, axis=1) for a in piece)

    def state_at(piece, tau):
        """(y, vy, ay) of a piece ``(B, S)`` at ``tau`` ``(B, S)`` -> (B, S, 3)."""
        return np.stack(_piece_eval(*piece, tau), axis=-1)

    keep = change = None
    if not changing.all():
        # (1) lane keeping in the merge lane (LK, LC@t, nudge) -- also serves "merged" slot 0.
        lk = column(_piece(y0, c_lane, np.full(B, cfg.T_abort)))
        groups = [_LateralPlans(a=lk, b=lk, t_switch=never, lc_start=never, e_start=zeros,
                                rate=zeros, lc_duration=zeros, t_keep=never,
                                ok=np.ones((B, 1), bool))]
        # A lane change starting at each step t (from where lane keeping is at t); T_lc,
        # or longer where the ego is too slow for it (lane_change_durations).
        lk_n = tuple(np.repeat(a, N, axis=1) for a in lk)
        lk_at = state_at(lk_n, steps)
        goal = c_target[:, None] + 0 * steps
        v_at = np.minimum(s[:, VX, None] + max(cfg.accel_levels) * steps, cfg.ego_v_limits[1])
        T_dur = lane_change_durations(lk_at, goal, np.full((B, N), cfg.T_lc), v_at, cfg)
        lcs = _piece(lk_at, goal, T_dur)
        rate = cfg.T_lc / lcs[1]  # nominal seconds of lc_elapsed per second (1 at T_lc)
        groups.append(_LateralPlans(a=lk_n, b=lcs, t_switch=steps, lc_start=steps,
                                    e_start=np.zeros((B, N)), rate=rate, lc_duration=lcs[1],
                                    t_keep=np.full((B, N), _NEVER),
                                    ok=np.repeat(~merged[:, None], N, axis=1)))
        # Nudge: the lane change of t = 0 aborted after one step.
        lc0 = tuple(a[:, :1] for a in lcs)
        one = np.full((B, 1), dT)
        back = _piece(state_at(lc0, one), c_lane[:, None], np.full((B, 1), cfg.T_abort))
        groups.append(_LateralPlans(a=lc0, b=back, t_switch=one, lc_start=zeros,
                                    e_start=zeros, rate=rate[:, :1], lc_duration=lc0[1],
                                    t_keep=one, ok=~merged[:, None]))
        keep = _LateralPlans.stack(groups)

    if changing.any():
        # (2) in the middle of a lane change: continue, abort at step t.
        e0 = np.maximum(elapsed0, 0.0)
        # Finish in T_lc - e0, or longer where the ego is too slow for that.
        remaining = lane_change_durations(y0, c_target, np.maximum(cfg.T_lc - e0, 1e-6),
                                          s[:, VX], cfg)
        cont = _piece(y0, c_target, remaining)
        rate = ((cfg.T_lc - e0) / np.maximum(remaining, 1e-6))[:, None]
        groups = [_LateralPlans(a=column(cont), b=column(cont), t_switch=never,
                                lc_start=zeros, e_start=e0[:, None], rate=rate,
                                lc_duration=cont[1][:, None], t_keep=never,
                                ok=np.ones((B, 1), bool))]
        cont_n = column(cont, N)
        aborts = _piece(state_at(cont_n, steps), c_lane[:, None] + 0 * steps,
                        np.full((B, N), cfg.T_abort))
        rep = np.ones((1, N))
        groups.append(_LateralPlans(a=cont_n, b=aborts, t_switch=steps, lc_start=zeros * rep,
                                    e_start=e0[:, None] * rep, rate=rate * rep,
                                    lc_duration=cont_n[1], t_keep=steps,
                                    ok=steps < remaining[:, None] - 1e-9))
        n_pad = L - 1 - N  # unused slots: copies of "continue", invalid
        if n_pad > 0:
            pad = groups[0]
            groups.append(_LateralPlans.stack([pad] * n_pad))
            groups[-1].ok = np.zeros((B, n_pad), bool)
        change = _LateralPlans.stack(groups)

    if keep is None:
        plans = change
    elif change is None:
        plans = keep
    else:
        plans = change.select(changing, keep)

    # Progress time (docs/design.md, "Lateral motion tied to the travelled distance"):
    # a lateral plan y = Y(t) whose lateral speed exceeds tan(LC_HEADING_SHARE psi_max)
    # times the forward speed of a profile somewhere (checked every 0.05 s) is followed
    # at the progress time tau, dtau/dt = min(1, vx / v_ref) with v_ref = max |dY/dtau| /
    # tan(LC_HEADING_SHARE psi_max): below v_ref the lateral motion is a fixed path over
    # the travelled distance, so a car at rest does not move sideways and
    # |vy| <= tan(LC_HEADING_SHARE psi_max) vx throughout. Plans within the bound (all of
    # them at cruising speed) keep tau = t. The plan starts at the current state:
    # v_ref <= vx0 unless the ego has no lateral velocity and acceleration (at rest).
    P = profiles.shape[0]
    horizon = N * dT
    bound = np.tan(LC_HEADING_SHARE * cfg.psi_max)
    vx_min = lvx.min(axis=(1, 2))[:, None]  # (B, 1)
    # Only the plans that end in the lane being kept are tied to the distance: lane
    # keeping (slot 0 while not changing lanes: the settle onto the lane centre) and the
    # aborts of a lane change under way (slots 1..N). A lane change tied to it would turn
    # "brake to a stop while changing lanes" into a feasible candidate that stops across
    # the lane marking; lane changes (and the nudge) keep tau = t (stretched by
    # lane_change_durations at low speed) and are excluded by S_safe's course check
    # where they would drive sideways.
    slot = np.arange(L)[None, :]
    tied = np.where(changing[:, None], (slot >= 1) & (slot <= N), slot == 0)
    need = (plans.speed_bound(horizon) > bound * vx_min) & tied
    if need.any():
        g_t = np.linspace(0.0, horizon, 20 * N + 1)
        g_dy = np.zeros((B, L, len(g_t)))  # (B, L, G), only the candidate slots evaluated
        Jn = np.flatnonzero(need.any(axis=0))
        g_dy[:, Jn] = np.abs(plans.take(Jn).lateral(
            np.broadcast_to(g_t, (B, len(Jn), len(g_t))))[1])
        # speeds on the grid (eq. (4) `eqn:double_int`)
        g_k = np.minimum((g_t / dT + 1e-9).astype(int), N - 1)
        g_vx = np.clip(vb[..., g_k] + profiles[:, g_k] * (g_t - g_k * dT),
                       *cfg.ego_v_limits)  # (B, P, G)
        v_ref = g_dy.max(axis=-1) / bound
        # At rest up to numerical noise: a refined (NLP) plan stops at vx ~ -1e-8,
        # vy ~ 1e-10, which made the settle of a 2.5 cm offset move sideways at rest
        # (refined-ipopt, noise seed 0, episode 950: infeasible motion).
        at_rest = (np.abs(y0[:, 1]) <= _REST_TOLERANCE) & (np.abs(y0[:, 2]) <= _REST_TOLERANCE)
        v_ref = np.where(at_rest[:, None], v_ref, np.minimum(v_ref, s[:, VX, None]))
        need = ((need & (v_ref > np.maximum(vx_min, _MIN_REFERENCE_SPEED)))[..., None]
                & (g_dy[:, :, None] > bound * g_vx[:, None] + 1e-12).any(axis=-1))  # (B,L,P)
    tau = np.broadcast_to(times, (B, L, T))
    lat = list(plans.lateral(tau)) + list(plans.bookkeeping(tau, lane0, road.target_lane))
    lat = [np.broadcast_to(a[:, :, None], (B, L, P, T)) for a in lat]
    if need.any():
        # Only the slots with a candidate to stretch (1 of 6 at most in lane keeping).
        J = np.flatnonzero(need.any(axis=(0, 2)))
        sub = plans.take(J)
        nJ = need[:, J]
        V = np.where(nJ, v_ref[:, J, None], 1.0)[..., None]  # (B, J, P, 1)
        warp = nJ[..., None]
        tau = np.where(warp, _progress_time(vb, profiles, dT, times, V, cfg.ego_v_limits),
                       times)
        vx4, ax4 = lvx[:, None], lax[:, None]
        w = np.minimum(1.0, vx4 / V)  # dtau/dt
        # (0 at rest: a stopped car has no lateral acceleration; it starts with slope * ax)
        w_dot = np.where((vx4 < V) & (vx4 > 0.0), ax4 / V, 0.0)
        ly, dy, ddy = sub.lateral(tau)
        el, ln = sub.bookkeeping(tau, lane0, road.target_lane)
        warped = [ly, dy * w, ddy * w * w + dy * w_dot, el, ln]
        lat = [a.copy() for a in lat]
        for a, u in zip(lat, warped):
            a[:, J] = np.where(warp, u, a[:, J])
    lat = [a.reshape(B, L * P, T) for a in lat]

    # Outer product: (B, L, P, T) -> (B, L*P, T).
    def outer_lon(a):
        return np.broadcast_to(a[:, None], (B, L, P, T)).reshape(B, L * P, T)

    valid = np.broadcast_to(plans.ok[:, :, None], (B, L, P)).reshape(B, L * P)
    return EgoLibrary(
        times=times,
        x=outer_lon(lx), vx=outer_lon(lvx), ax=outer_lon(lax),
        y=lat[0], vy=lat[1], ay=lat[2], lc_elapsed=lat[3], lane=lat[4],
        valid=valid.copy(), n_profiles=P, bicycle=cfg.bicycle,
    )


@dataclass(frozen=True)
class HighwayLibrary:
    """A batch of interacting-vehicle libraries: ``x``, ``v``, ``a`` shaped ``(B, 81, T)``,
    lateral position ``y`` ``(B,)`` (constant, psi = 0)."""

    times: np.ndarray
    x: np.ndarray
    v: np.ndarray
    a: np.ndarray
    y: np.ndarray
    profiles: np.ndarray

    def view_rows(self, rows) -> HighwayLibrary:
        """The libraries of the batch rows ``rows`` (indices, repeats allowed)."""
        rows = np.asarray(rows, dtype=np.intp)
        return HighwayLibrary(times=self.times, x=self.x[rows], v=self.v[rows],
                              a=self.a[rows], y=self.y[rows], profiles=self.profiles)


def build_highway_library(states, cfg: LibraryConfig, dt: float | None = None) -> HighwayLibrary:
    """The 81 trajectories of eq. (4) `eqn:double_int` for each highway state ``[x, y, v]``
    in ``(B, 3)``."""
    s = require_finite("highway vehicle state", states)
    if s.ndim == 1:
        s = s[None]
    if s.shape[-1] != 3:
        raise ValueError(f"highway vehicle state must be [x, y, v], got shape {s.shape}")
    dt = cfg.dT if dt is None else dt
    times = sample_times(cfg, dt)
    profiles = highway_profiles(cfg)
    x, v, a = longitudinal_rollout(s[:, 0], s[:, 2], profiles, cfg.dT, times, cfg.highway_v_limits)
    return HighwayLibrary(times=times, x=x, v=v, a=a, y=s[:, 1].copy(), profiles=profiles)


def highway_profiles(cfg: LibraryConfig) -> np.ndarray:
    """The 81 (levels^N) acceleration profiles of an interacting vehicle, ``(81, N)``."""
    return acceleration_profiles(cfg.accel_levels, cfg.N)


def initial_ego_state(x, y, v, lane: int = 0, a: float = 0.0) -> np.ndarray:
    """Planning state of an ego driving straight in ``lane`` at speed ``v``."""
    return np.array([x, y, v, 0.0, a, 0.0, KEEPING, float(lane)])
