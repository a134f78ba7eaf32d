"""CasADi refinement of the sampled LFGC plan (issue 4): a small NLP on a fine grid.

The sampled controller (:mod:`lfgc_opt.controller`) picks one of 162 library trajectories
whose longitudinal part is piecewise-constant acceleration: feasible and safe but jerky
(the acceleration jumps between -4, 0 and +2 m/s^2 at every control period and at every
re-plan). :class:`TrajectoryRefiner` smooths the chosen plan with a nonlinear program
that keeps the sampled controller's decision (the merge slot, the lane-change timing)
and its safety margins, and never returns anything less safe than the sampled plan.

NLP (built once per refiner; every per-step quantity enters as a parameter or a bound)
--------------------------------------------------------------------------------------
Grid: the plan's fine grid ``t_i = i dt``, ``dt = LibraryConfig.dt_fine`` (0.1 s, the
simulator's step), i = 0..40 over the horizon N dT = 4 s. Controls are piecewise linear
(first-order hold) between knots every ``RefineConfig.dt_ctrl`` (default 0.2 s -> 21
knots); states are multiple-shooting nodes at the knots, and between two knots the state
is propagated with ``dt_ctrl / dt`` forward-Euler steps of
:func:`lfgc_opt.dynamics.euler_step` -- the same model and the same 0.1 s step the
simulator and the sampled controller use. (``dt_ctrl = 0.1`` puts a node on every fine
sample: 2x the variables, ~2x the solve time, no visible gain; see docs/refinement.md.)

- variables: bicycle states ``S`` (4 x 21: x, y, v, psi) and controls ``U`` (2 x 21:
  a, delta_f) at the knots;
- equality constraints: the 20 multiple-shooting defects; ``S_0`` fixed by its bounds;
- bounds: a, delta_f, speed; steering rate and jerk as linear bounds on knot differences,
  and on the step from the previously applied control ``u_prev`` to ``U_0`` (so the
  acceleration stays continuous across re-plans);
- path constraints on the knots (``RefineConfig.path_samples = "knots"``, default; "all"
  = every fine sample, ~20 % slower, no fallback seen in either setting), four smooth
  rows whose *bounds* change per solve: ``x + e_x(psi)``, ``x - e_x(psi)``,
  ``y + e_y(psi)``, ``y - e_y(psi)`` where ``e_x = hl cos psi + hw |sin psi|_s`` and
  ``e_y = hl |sin psi|_s + hw cos psi`` (``|s|_s = sqrt(s^2 + 1e-6)`` >= |s|) are the
  world-axis half extents of the ego's collision box (c-zone). Every obstacle (an
  interacting vehicle under one role, an environment vehicle) is turned into ONE
  half-space along the world axis that separates it best from the *reference* (sampled)
  plan at that sample (margins normalised by ``RefineConfig.axis_scale``, 4 m vs 0.4 m,
  so that a car laterally clear in its own lane is constrained laterally) -- "stay behind
  it", "stay ahead of it", "stay right of it", "stay left of it"; half-spaces of the same
  kind are aggregated (min/max) into the row bounds, together with the road edges and the
  end of the acceleration lane (``y - e_y >= merge_boundary_y`` on the samples whose
  reference c-zone front is within ``lane_end_margin`` of ``accel_lane_end``: a
  per-solve mask, no big-M). Separation along a world axis implies that the
  separating-axis test of :func:`lfgc_opt.reward.boxes_overlap` finds no overlap. Each
  bound carries a buffer but is relaxed to the reference's own value when the reference
  is closer, so the reference always satisfies the path rows (and where the reference
  itself is unsafe, the refined plan may not be worse along that axis);
- lane-change completion: on the knots at and after the first sample where the sampled
  plan's bookkeeping says "merged", node bounds pin ``|y - y_target| <= 0.8 lane_tol``
  (see :mod:`lfgc_opt.variants`);
- cost (least squares plus a linear progress term): tracking of the sampled plan's
  [x, y, v, psi]; comfort: acceleration, jerk, steering angle and rate, lateral
  acceleration ``v^2 sin(beta) / l_r`` and its rate (lateral jerk); the jerk, steering
  rate and lateral jerk terms include the step from the previously applied control;
  progress ``-w_progress (x_N - x_0)``.

Interacting vehicles are predicted by the sampled controller at the control samples
(``Diagnostics.predictions``); on the fine grid the piecewise-constant accelerations are
recovered per control step (the acceleration level, or (v_{tau+1} - v_tau)/dT, that
reproduces the next predicted state) and integrated exactly with
:func:`lfgc_opt.dynamics.longitudinal_step`. Roles with probability > epsilon / m are
hard constraints: the dropped probability mass is at most epsilon, so a plan meeting them
meets the chance constraint of eq. (22) `eq:opt_expect_reward`. Environment vehicles move at
constant speed.

Warm starts, solvers, fallback: see :class:`TrajectoryRefiner` and docs/refinement.md.

Size (~1300 lines): the CasADi refinement as one unit -- its config, the NLP
construction (`TrajectoryRefiner`), the solver back-ends and the verification against
the same S_safe as the sampled step; the NLP's obstacle rows and its verification must
change together. A split into config / NLP / verification is open (issue 13).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace

import numpy as np

from ..config import LFGCConfig, RefineConfig  # RefineConfig lives with the other configs
from ..controller import (
    Diagnostics,
    Observation,
    Plan,
    configured_hypotheses,
    environment_in_reach,
    fine_positions,
    predict_environment,
    predict_lateral,
    stop_margins,
)
from ..dynamics import (
    casadi_ops,
    euler_step,
    longitudinal_step,
    path_curvature,
    slip_angle,
    steering_for_curvature,
)
from ..motion import ego_poses, first_motion_violation
from ..reward import boxes_overlap, road_status
from ..road import MergeRoad
from ..trajectories import EGO_DIM, LANE, LC_ELAPSED
from ..validation import LFGCInputError, require_choice
from .solvers import qpsol_options

SOLVERS = ("ipopt", "sqpmethod", "fatrop")  # fatrop and sqpmethod + hpipm: lfgc_opt.ocp
_SMOOTH_EPS2 = 1e-6  # |s|_s = sqrt(s^2 + eps^2), an upper bound of |s| (<= 1e-3 above)
_N_PATH_ROWS = 6  # x + ex, x - ex, y + ey, y - ey, lane-end edge, resting point


@dataclass
class RefineResult:
    """Outcome of one refinement: the plan to execute and what happened.

    ``plan`` is the refined plan, or the sampled plan itself when ``fallback`` is set
    (``reason`` says why). Costs are the NLP objective evaluated at the sampled plan
    (its states on the knots, its controls), at the warm start and at the returned
    refined trajectory (nan on fallback). ``states``/``controls`` are the refined
    bicycle trajectory on the fine grid ``(T, 4)``/``(T, 2)`` (None on fallback before
    a solution existed); ``z``/``p`` the NLP variables and parameters (for re-evaluation).
    """

    plan: Plan
    fallback: bool
    reason: str
    solver: str
    status: str
    iterations: int
    solve_time: float
    total_time: float
    cost_sampled: float
    cost_warm: float
    cost_refined: float
    warm_start: str
    states: np.ndarray | None = None
    controls: np.ndarray | None = None
    z: np.ndarray | None = None
    p: np.ndarray | None = None
    checks: dict = field(default_factory=dict)

    def info(self) -> dict:
        """The summary stored in ``Diagnostics.info["refine"]``."""
        return {
            "solver": self.solver,
            "status": self.status,
            "iterations": int(self.iterations),
            "solve_time": float(self.solve_time),
            "total_time": float(self.total_time),
            "fallback": bool(self.fallback),
            "reason": self.reason,
            "cost_sampled": float(self.cost_sampled),
            "cost_warm": float(self.cost_warm),
            "cost_refined": float(self.cost_refined),
            "warm_start": self.warm_start,
        }


@dataclass
class _Problem:
    """Per-step data of one solve."""

    s0: np.ndarray
    u_prev: np.ndarray
    ref: np.ndarray  # (T, 4) reference bicycle states on the fine grid
    ref_u: np.ndarray  # (T, 2) reference controls
    p: np.ndarray
    lbx: np.ndarray
    ubx: np.ndarray
    lbg: np.ndarray
    ubg: np.ndarray
    obs_x: np.ndarray  # (n_obs, T): interacting (k, role) rows first, then environment
    obs_y: np.ndarray
    obs_psi: np.ndarray
    included: np.ndarray  # (m, 2) bool, roles kept as hard constraints
    probs: np.ndarray  # (m, 2)
    completion: np.ndarray  # (T,) bool, samples pinned to the target lane
    sampled_checks: dict | None
    m: int
    ego0: np.ndarray | None = None  # the planning state at the plan start (obs.ego)
    stop_margin: np.ndarray | float = 0.0  # (1, T-1) or scalar: controller.stop_margins


# --------------------------------------------------------------------------- helpers
def steering_from_planning_state(ego, params) -> tuple[float, float, float, float]:
    """(v, course, delta_f, a) of an 8-vector planning state (inverse of eq. (1)
    `eq:kinematic_bicycle`, with :func:`lfgc_opt.dynamics.path_curvature` and
    :func:`~lfgc_opt.dynamics.steering_for_curvature`; at a standstill, below 0.1 m/s:
    course 0, no steering)."""
    vx, vy, ax, ay = float(ego[2]), float(ego[3]), float(ego[4]), float(ego[5])
    v = float(np.hypot(vx, vy))
    if v > 0.1:
        course = float(np.arctan2(vy, vx))
        kappa = path_curvature(vx, vy, ax, ay)
        a = (vx * ax + vy * ay) / v
    else:
        course, kappa, a = 0.0, 0.0, ax
    return v, course, float(steering_for_curvature(kappa, params)), float(a)


def bicycle_to_planning(states, controls, dt: float, params, bookkeeping) -> np.ndarray:
    """Fine-grid bicycle trajectory -> ``(T, 8)`` planning states.

    ``vx = v cos(psi + beta)``, ``vy = v sin(psi + beta)``; ``ax``/``ay`` from the model:
    the derivative of the velocity vector with the course rate psi' + beta'
    (psi' = v sin(beta) / l_r, beta' = dbeta/ddelta * ddelta/dt with the piecewise-linear
    steering's forward slope). ``bookkeeping`` ``(T, 2)`` gives [lc_elapsed, lane].
    """
    s = np.asarray(states, dtype=float)
    u = np.asarray(controls, dtype=float)
    v, psi = s[:, 2], s[:, 3]
    a, delta = u[:, 0], u[:, 1]
    beta = slip_angle(delta, params)
    course = psi + beta
    ddelta = np.zeros_like(delta)
    if len(delta) > 1:
        ddelta[:-1] = np.diff(delta) / dt
        ddelta[-1] = ddelta[-2]
    k = params.l_r / params.wheelbase
    dbeta = k / np.cos(delta) ** 2 / (1.0 + (k * np.tan(delta)) ** 2)
    course_rate = v / params.l_r * np.sin(beta) + dbeta * ddelta
    c, sn = np.cos(course), np.sin(course)
    out = np.zeros((len(s), EGO_DIM))
    out[:, 0], out[:, 1] = s[:, 0], s[:, 1]
    out[:, 2], out[:, 3] = v * c, v * sn
    out[:, 4] = a * c - v * sn * course_rate
    out[:, 5] = a * sn + v * c * course_rate
    out[:, LC_ELAPSED] = bookkeeping[:, 0]
    out[:, LANE] = bookkeeping[:, 1]
    return out


def fine_predictions(predictions, cfg: LFGCConfig, n_fine: int) -> np.ndarray:
    """Interacting-vehicle predictions ``(m, 2, N+1, 2)`` [x, v] at the control samples ->
    ``(m, 2, n_fine, 2)`` on the fine grid (``n_fine`` = N dT / dt_fine + 1): the sampled
    controller's own interpolation, :func:`lfgc_opt.controller.fine_positions` (eq. (4)
    `eqn:double_int` with the speed limits, exact), so the NLP and the safety check see the
    same positions."""
    lib = cfg.library
    pr = np.asarray(predictions, dtype=float)
    m = pr.shape[0]
    out = np.zeros((m, 2, n_fine, 2))
    if m == 0:
        return out
    if n_fine != lib.N * lib.substeps + 1:
        raise LFGCInputError(f"fine_predictions: n_fine = {n_fine}, the fine grid has "
                             f"N * substeps + 1 = {lib.N * lib.substeps + 1} samples")
    out[..., 0], out[..., 1] = fine_positions(pr[..., 0], pr[..., 1], lib.dT, lib.substeps,
                                              lib.highway_v_limits, speeds=True)
    return out


def _extents(psi, half):
    """World-axis half extents (e_x, e_y) of a box with heading psi (smooth |sin|)."""
    hl, hw = half
    sa = np.sqrt(np.sin(psi) ** 2 + _SMOOTH_EPS2)
    c = np.cos(psi)
    return hl * c + hw * sa, hl * sa + hw * c


# --------------------------------------------------------------------------- refiner
class TrajectoryRefiner:
    """Refines a sampled :class:`~lfgc_opt.controller.Plan` with a CasADi NLP.

    ``solver``: ``"ipopt"`` (default; MUMPS, exact Hessian) or ``"sqpmethod"`` (QP solver
    ``qpsol``, default ``"qrqp"``, Gauss-Newton Hessian of the least-squares cost so every
    QP is convex). The NLP is an ``nlpsol`` over SX expressions built once in the
    constructor; per step only the parameters, bounds and initial guess change.

    Warm start: the first call (and any call whose initial state does not continue the
    previous solution) starts from the sampled quintic plan -- its controls on the knots,
    rate-limited to the jerk / steering-rate bounds, rolled out with the model (a
    dynamically consistent guess); later calls also consider the previous solution
    shifted by one control period (tail: the last control held), with its multipliers
    shifted; the candidate with the smaller constraint violation, then cost, is used.

    Fallback (``RefineResult.fallback``): solver exception, non-success status,
    non-finite output, wall-clock time over ``time_budget`` (sqpmethod is stopped by an
    iteration callback before it overruns, :func:`_wall_clock`), NLP constraint violation
    over ``feas_tol`` (infeasible), multiple-shooting defect over ``defect_tol``, or a
    failed numpy verification (dynamics, bounds, road, collisions, chance constraint,
    lane-change completion; road, heading and stop-before-the-end are absolute; see
    :meth:`verify`) -> the sampled plan itself is returned.
    ``stats`` counts calls, fallbacks and reasons.
    """

    def __init__(self, cfg: LFGCConfig | None = None, road: MergeRoad | None = None,
                 solver: str = "ipopt", refine_cfg: RefineConfig | None = None,
                 qpsol: str = "qrqp", solver_options: dict | None = None,
                 warmup: bool = True):
        self.cfg = cfg or LFGCConfig()
        self.road = road or MergeRoad()
        self.solver_name = require_choice("refinement solver", solver, SOLVERS)
        self.rc = refine_cfg or RefineConfig()
        self.qpsol = qpsol
        lib = self.cfg.library
        self.dt = lib.dt_fine
        self.n_fine = int(round(lib.N * lib.dT / self.dt)) + 1
        ratio = self.rc.dt_ctrl / self.dt
        if abs(ratio - round(ratio)) > 1e-9 or round(ratio) < 1:
            raise LFGCInputError(
                f"RefineConfig.dt_ctrl = {self.rc.dt_ctrl} must be a whole multiple of "
                f"dt_fine = {self.dt}"
            )
        self.sub = int(round(ratio))
        shift = lib.dT / self.rc.dt_ctrl
        if abs(shift - round(shift)) > 1e-9 or (self.n_fine - 1) % self.sub:
            raise LFGCInputError(
                f"RefineConfig.dt_ctrl = {self.rc.dt_ctrl} must divide dT = {lib.dT}"
            )
        self.shift_knots = int(round(shift))
        self.n_knots = (self.n_fine - 1) // self.sub + 1
        self.params = lib.bicycle
        if self.rc.path_samples == "all":
            self.path_idx = np.arange(1, self.n_fine)
        else:
            self.path_idx = np.arange(self.sub, self.n_fine, self.sub)
        self._extra_options = dict(solver_options or {})
        self.warm_multipliers = solver == "ipopt"
        # FATROP and HPIPM need the stage-wise layout (lfgc_opt.ocp): the default layout
        # is built first (its helper functions are used throughout), then the solver is
        # replaced by the stage-wise one.
        stage = self.solver_name == "fatrop" or self.qpsol == "hpipm"
        if stage:
            name, qp, extra = self.solver_name, self.qpsol, self._extra_options
            self.solver_name, self.qpsol, self._extra_options = "sqpmethod", "qrqp", {}
        self._build()
        if stage:
            from .ocp import StageSolver

            self.solver_name, self.qpsol, self._extra_options = name, qp, extra
            self._solver = StageSolver(self, "fatrop" if name == "fatrop" else "sqpmethod",
                                       qp, extra)
        self.stats = {"calls": 0, "fallbacks": 0, "reasons": {}}
        self._prev = None
        if warmup:
            self._warmup()

    def _warmup(self) -> None:
        """One throw-away solve (straight driving, no obstacles): the first call of a
        solver plugin loads shared libraries and allocates, which would otherwise land in
        the first control step's time budget."""
        T = self.n_fine
        v = 0.5 * sum(self.cfg.library.ego_v_limits)
        t = np.arange(T) * self.dt
        ref = np.column_stack([v * t, np.zeros(T), np.full(T, v), np.zeros(T)])
        U = np.zeros((self.n_knots, 2))
        lbx, ubx = self._lbx0.copy(), self._ubx0.copy()
        lbx[:4] = ubx[:4] = ref[0]
        lbx[4 * self.n_knots:4 * self.n_knots + 2] = ubx[4 * self.n_knots:4 * self.n_knots + 2] = 0
        p = np.concatenate([np.zeros(2), ref.ravel(), np.zeros(self.np_ - self.p_extra_start)])
        try:
            self._solver(x0=self.pack(ref[::self.sub], U), p=p, lbx=lbx, ubx=ubx,
                         lbg=self._lbg0, ubg=self._ubg0)
        except Exception:  # noqa: BLE001 -- a warm-up failure surfaces on the real call
            pass

    # ------------------------------------------------------------------ building
    def _extra_parameters(self):
        """Extra NLP parameters (an SX column) appended after ``[u_prev, ref]``; none
        here. :class:`lfgc_opt.optimised.GapNLP` adds its expected-reward data; their
        values fill ``prob.p[self.p_extra_start:]`` (zeros unless a subclass sets them)."""
        import casadi as ca

        return ca.SX(0, 1)

    def _extra_residuals(self, F, Uf, p_extra) -> list:
        """Extra least-squares residuals of the cost (fine-grid states ``F`` and controls
        ``Uf``, lists of SX columns); none here."""
        return []

    def _build(self) -> None:
        import casadi as ca

        ops = casadi_ops()  # the model's CasADi operations (lfgc_opt.dynamics)
        rc, K, T, sub, dt = self.rc, self.n_knots, self.n_fine, self.sub, self.dt
        S = ca.SX.sym("S", 4, K)
        U = ca.SX.sym("U", 2, K)
        z = ca.vertcat(ca.vec(S), ca.vec(U))
        u_prev = ca.SX.sym("u_prev", 2)
        ref = ca.SX.sym("ref", 4, T)
        p_extra = self._extra_parameters()  # empty here; subclasses add cost data
        p = ca.vertcat(u_prev, ca.vec(ref), p_extra)
        self.p_extra_start = 2 + 4 * T
        self.nz, self.np_ = z.numel(), p.numel()

        # Fine-grid controls (first-order hold) and states (Euler substeps from the nodes).
        Uf = []
        for k in range(K - 1):
            for j in range(sub):
                Uf.append(U[:, k] + (U[:, k + 1] - U[:, k]) * (j / sub))
        Uf.append(U[:, K - 1])
        F = [S[:, 0]]
        defects = []
        for k in range(K - 1):
            s = S[:, k]
            for j in range(sub):
                s = euler_step(s, Uf[k * sub + j], dt, self.params)
                if j < sub - 1:
                    F.append(s)
            defects.append(S[:, k + 1] - s)
            F.append(S[:, k + 1])

        # Path rows on the constrained samples (every fine sample, or the knots only).
        # The fifth, "edge", is the separating-axis test along the c-zone's own normal
        # n = (-sin psi, cos psi) against the corner (accel_lane_end, merge_boundary_y)
        # of the closed part of the acceleration lane: for psi >= 0 that corner is the
        # quadrant's extreme point along n, so "edge >= hw" means the c-zone is clear of
        # it. It is smooth and, unlike the world-axis row y - e_y, also admits a turned
        # box whose lowest corner is still below the boundary but behind the lane end.
        # The sixth, "rest", is the stop-before-the-end rule of the sampled controller
        # (MergeRoad.stop_overshoot): the front of the c-zone plus the braking distance
        # at ControllerConfig.emergency_decel; its bound (the lane end minus the state's
        # margin, controller.stop_margins) is set per solve on the states in the lane.
        hl, hw = self.cfg.geometry.c_half
        xe, ymb = float(self.road.accel_lane_end), float(self.road.merge_boundary_y)
        two_decel = 2.0 * self.cfg.controller.emergency_decel
        path = []
        for i in self.path_idx:
            x, y, v, psi = F[i][0], F[i][1], F[i][2], F[i][3]
            sa = ca.sqrt(ca.sin(psi) ** 2 + _SMOOTH_EPS2)
            cp = ca.cos(psi)
            ex, ey = hl * cp + hw * sa, hl * sa + hw * cp
            edge = cp * (y - ymb) + ca.sin(psi) * (xe - x)
            path += [x + ex, x - ex, y + ey, y - ey, edge, x + ex + v * v / two_decel]
        # Speed on the samples between knots (the node bounds cover the knots).
        speed = [F[i][2] for i in range(1, T - 1) if i % sub]
        rates = [U[:, k + 1] - U[:, k] for k in range(K - 1)]
        g = ca.vertcat(*defects, *rates, ca.vertcat(*path), ca.vertcat(*speed))
        self.n_dyn, self.n_rate = 4 * (K - 1), 2 * (K - 1)
        self.n_path = _N_PATH_ROWS * len(self.path_idx)
        self.n_speed = len(speed)
        self.ng = g.numel()

        # Cost: least-squares residuals r and a linear progress term.
        res = []
        l_r = self.params.l_r
        for i in range(1, T):
            e = F[i] - ref[:, i]
            res += [np.sqrt(rc.w_x * dt) * e[0], np.sqrt(rc.w_y * dt) * e[1],
                    np.sqrt(rc.w_v * dt) * e[2], np.sqrt(rc.w_psi * dt) * e[3]]
        # Hand-over state: the state at t = dT becomes the next step's initial state, from
        # which the sampled controller re-decides; tracking it closely keeps the refined
        # ego where the sampled plan would have put it (and the decision logic intact).
        j = self.cfg.library.substeps
        e = F[j] - ref[:, j]
        res += [np.sqrt(rc.w_handover[0]) * e[0], np.sqrt(rc.w_handover[1]) * e[1],
                np.sqrt(rc.w_handover[2]) * e[2]]
        for i in range(T):
            a, delta, v = Uf[i][0], Uf[i][1], F[i][2]
            beta = slip_angle(delta, self.params, ops)
            res += [np.sqrt(rc.w_acc * dt) * a, np.sqrt(rc.w_steer * dt) * delta,
                    np.sqrt(rc.w_lat_acc * dt) * v**2 * ca.sin(beta) / l_r]
        dtc = rc.dt_ctrl

        def lat_acc(s, u):
            return s[2] ** 2 * ca.sin(slip_angle(u[1], self.params, ops)) / l_r

        res += [np.sqrt(rc.w_jerk * dt) * (U[0, 0] - u_prev[0]) / dt,
                np.sqrt(rc.w_steer_rate * dt) * (U[1, 0] - u_prev[1]) / dt,
                np.sqrt(rc.w_lat_jerk * dt) * (lat_acc(S[:, 0], U[:, 0])
                                               - lat_acc(S[:, 0], u_prev)) / dt]
        for k in range(K - 1):
            d = (U[:, k + 1] - U[:, k]) / dtc
            dl = (lat_acc(S[:, k + 1], U[:, k + 1]) - lat_acc(S[:, k], U[:, k])) / dtc
            res += [np.sqrt(rc.w_jerk * dtc) * d[0], np.sqrt(rc.w_steer_rate * dtc) * d[1],
                    np.sqrt(rc.w_lat_jerk * dtc) * dl]
        res += self._extra_residuals(F, Uf, p_extra)
        r = ca.vertcat(*res)
        f = ca.sumsqr(r) - rc.w_progress * (F[-1][0] - F[0][0])
        # The pieces of the NLP, for solvers that need another layout (lfgc_opt.ocp).
        self._sym = {"z": z, "p": p, "r": r, "g": g, "linear": -rc.w_progress * (F[-1][0]
                                                                                - F[0][0])}

        # Open-loop rollout of the same model (used for warm starts and for the returned
        # trajectory, which is therefore exactly Euler-consistent).
        s_init = ca.SX.sym("s_init", 4)
        s, roll = s_init, [s_init]
        for i in range(T - 1):
            s = euler_step(s, Uf[i], dt, self.params)
            roll.append(s)
        self._f_roll = ca.Function("refine_rollout", [s_init, U], [ca.horzcat(*roll)])
        # After a solve, one call: the rollout from S_0 under U, the cost of the rolled-out
        # trajectory (its knots as nodes) and the constraints at the solver's z.
        f_zp = ca.Function("f_zp", [z, p], [f])
        r_out = self._f_roll(S[:, 0], U)
        z_out = ca.vertcat(ca.vec(r_out[:, ::sub]), ca.vec(U))
        self._f_post = ca.Function("refine_post", [z, p], [r_out, f_zp(z_out, p), g])
        self._f_cost = ca.Function("refine_cost", [z, p], [f])
        self._f_g = ca.Function("refine_g", [z, p], [g])
        # Cost and constraints of three candidates in one call (sampled, warm starts).
        self._f_fg3 = ca.Function("refine_fg", [z, p], [f, g]).map(3)
        nlp = {"x": z, "p": p, "f": f, "g": g}
        if self.solver_name == "ipopt":
            opts = {
                "expand": True,
                "print_time": False,
                "error_on_fail": False,
                "ipopt.print_level": 0,
                "ipopt.sb": "yes",
                "ipopt.max_iter": rc.max_iter_ipopt,
                "ipopt.max_cpu_time": rc.time_budget,
                "ipopt.max_wall_time": rc.time_budget,
                "ipopt.tol": 1e-6,
                "ipopt.constr_viol_tol": 1e-7,
                "ipopt.acceptable_tol": 1e-4,
                "ipopt.acceptable_constr_viol_tol": 1e-6,
                "ipopt.acceptable_iter": 3,
                "ipopt.mu_strategy": "adaptive",
                "ipopt.warm_start_init_point": "yes",
                "ipopt.warm_start_bound_push": 1e-6,
                "ipopt.warm_start_slack_bound_push": 1e-6,
                "ipopt.warm_start_mult_bound_push": 1e-6,
                "ipopt.hessian_approximation": "exact",
                "ipopt.linear_solver": "mumps",
            }
        else:
            self._clock = _wall_clock(self.nz, self.ng, self.np_, rc.time_budget)
            lam_f = ca.SX.sym("lam_f")
            lam_g = ca.SX.sym("lam_g", g.numel())
            jr = ca.jacobian(r, z)
            # Gauss-Newton Hessian of the Lagrangian: PSD, so every QP is convex (qrqp).
            hgn = lam_f * 2 * ca.mtimes(jr.T, jr) + 1e-8 * ca.SX.eye(z.numel())
            hess = ca.Function("nlp_hess_l", [z, p, lam_f, lam_g], [hgn],
                               ["x", "p", "lam_f", "lam_g"], ["hess_gamma_x_x"])
            opts = {
                "print_time": False,
                "error_on_fail": False,
                "print_header": False,
                "print_iteration": False,
                "print_status": False,
                "qpsol": self.qpsol,
                "max_iter": rc.max_iter_sqp,
                "tol_pr": 1e-7,
                "tol_du": 1e-4,
                "hess_lag": hess,
                # Wall-time budget: sqpmethod has no time limit of its own (only
                # max_iter), so a callback after every iteration stops the solve when
                # the next iteration would not fit in time_budget (-> fallback).
                "iteration_callback": self._clock,
            }
            if self.qpsol == "qrqp":
                opts["qpsol_options"] = {"print_iter": False, "print_header": False,
                                         "print_info": False, "error_on_fail": False,
                                         "max_iter": rc.max_iter_qp}
            else:  # other QP solvers by name (lfgc_opt.solvers)
                opts["qpsol_options"] = qpsol_options(self.qpsol, rc.max_iter_qp)
        opts.update(self._extra_options)
        self._solver = ca.nlpsol(f"refine_{self.solver_name}", self.solver_name, nlp, opts)

        # Constant bounds.
        lbx, ubx = np.full(self.nz, -np.inf), np.full(self.nz, np.inf)
        v_lo, v_hi = self.cfg.library.ego_v_limits
        nS = 4 * K
        lbx[2:nS:4], ubx[2:nS:4] = v_lo, v_hi
        lbx[3:nS:4], ubx[3:nS:4] = -rc.psi_max, rc.psi_max
        lbx[nS::2], ubx[nS::2] = rc.a_bounds
        lbx[nS + 1::2], ubx[nS + 1::2] = -rc.delta_max, rc.delta_max
        self._lbx0, self._ubx0 = lbx, ubx
        lbg, ubg = np.zeros(self.ng), np.zeros(self.ng)
        rate = np.tile([rc.jerk_max * dtc, rc.steer_rate_max * dtc], K - 1)
        lbg[self.n_dyn:self.n_dyn + self.n_rate] = -rate
        ubg[self.n_dyn:self.n_dyn + self.n_rate] = rate
        lbg[self.n_dyn + self.n_rate:] = -np.inf  # path rows: set per solve
        ubg[self.n_dyn + self.n_rate:] = np.inf
        sp0 = self.n_dyn + self.n_rate + self.n_path
        lbg[sp0:], ubg[sp0:] = v_lo, v_hi
        self._lbg0, self._ubg0 = lbg, ubg

    # ------------------------------------------------------------------ layout
    def unpack(self, z) -> tuple[np.ndarray, np.ndarray]:
        """Decision vector -> knot states ``(K, 4)`` and knot controls ``(K, 2)``."""
        z = np.asarray(z, dtype=float).ravel()
        nS = 4 * self.n_knots
        return z[:nS].reshape(self.n_knots, 4), z[nS:].reshape(self.n_knots, 2)

    def pack(self, S, U) -> np.ndarray:
        return np.concatenate([np.asarray(S, float).ravel(), np.asarray(U, float).ravel()])

    def fine_controls(self, U) -> np.ndarray:
        """Knot controls ``(K, 2)`` -> first-order-hold controls on the fine grid ``(T, 2)``."""
        U = np.asarray(U, dtype=float)
        w = (np.arange(self.sub) / self.sub)[None, :, None]
        body = U[:-1, None, :] + (U[1:] - U[:-1])[:, None, :] * w
        return np.concatenate([body.reshape(-1, 2), U[-1:]], axis=0)

    def rollout(self, s0, U) -> np.ndarray:
        """Integrate the bicycle (``euler_step``, dt_fine) under the knot controls ``(T, 4)``."""
        return np.asarray(self._f_roll(np.asarray(s0, float), np.asarray(U, float).T)).T

    def cost(self, z, p) -> float:
        """The NLP objective at ``z`` with parameters ``p``."""
        return float(self._f_cost(z, p))

    def constraint_violation(self, z, prob: _Problem) -> float:
        """Max violation of the NLP's constraints and variable bounds at ``z``."""
        g = np.asarray(self._f_g(z, prob.p)).ravel()
        return self._violation(np.asarray(z, dtype=float).ravel(), g, prob)

    # ------------------------------------------------------------------ state memory
    def reset(self) -> None:
        self._prev = None

    def snapshot(self):
        """Opaque copy of the warm-start memory (for benchmarks that repeat a solve)."""
        return None if self._prev is None else dict(self._prev)

    def restore(self, snap) -> None:
        self._prev = None if snap is None else dict(snap)

    def _initial_state(self, obs: Observation):
        """Bicycle state and the previously applied control at the plan start."""
        prev = self._prev
        if prev is not None and np.allclose(prev["ego8"], obs.ego, atol=1e-6, rtol=0.0):
            return prev["state"].copy(), prev["control"].copy(), True
        v, course, delta, a = steering_from_planning_state(obs.ego, self.params)
        psi = course - float(slip_angle(delta, self.params))
        delta = float(np.clip(delta, -self.rc.delta_max, self.rc.delta_max))
        return np.array([obs.ego[0], obs.ego[1], v, psi]), np.array([a, delta]), False

    # ------------------------------------------------------------------ problem setup
    def prepare(self, obs: Observation, plan: Plan) -> _Problem:
        """Parameters, bounds and obstacle data of the NLP for one step."""
        rc, cfg, road, T = self.rc, self.cfg, self.road, self.n_fine
        tr = plan.trajectory
        if len(tr["x"]) != T:
            raise LFGCInputError(f"sampled plan has {len(tr['x'])} fine samples, expected {T}")
        s0, u_prev, _ = self._initial_state(obs)
        ref = np.column_stack([tr["x"], tr["y"], tr["v"], tr["psi"]]).astype(float)
        ref_u = np.column_stack([tr["a"], tr["delta"]]).astype(float)
        # ``ref`` is a 4 x T symbol vec'ed column-major: column i = the state at sample i.
        p = np.concatenate([u_prev, ref.ravel(), np.zeros(self.np_ - self.p_extra_start)])
        lbx, ubx = self._lbx0.copy(), self._ubx0.copy()
        lbx[:4] = ubx[:4] = s0
        nS = 4 * self.n_knots
        step = np.array([rc.jerk_max, rc.steer_rate_max]) * self.dt
        lo = np.maximum(u_prev - step, lbx[nS:nS + 2])
        hi = np.minimum(u_prev + step, ubx[nS:nS + 2])
        lo, hi = np.minimum(lo, ubx[nS:nS + 2]), np.maximum(hi, lbx[nS:nS + 2])
        lbx[nS:nS + 2], ubx[nS:nS + 2] = np.minimum(lo, hi), np.maximum(lo, hi)

        # Obstacles on the fine grid.
        m = len(obs.interacting)
        d = plan.diagnostics
        probs = np.zeros((m, 2))
        for k, vid in enumerate(obs.interacting_ids):
            pl = float(d.beliefs.get(vid, 0.5))
            probs[k] = (pl, 1.0 - pl)
        thr = rc.role_threshold
        if thr is None:
            thr = cfg.controller.epsilon / max(m, 1)
        included = probs > thr
        # Obstacles on the fine grid, one row each: the interacting vehicles under each
        # role (k, r) in order, then the environment vehicles (constant speed).
        t = np.arange(T) * self.dt
        # Environment vehicles at constant speed, then the braking hypotheses of the
        # vehicles measured braking hard (ControllerConfig.hard_braking), as obstacles.
        hyp = configured_hypotheses(obs, cfg, road)
        env, env_accel = self._environment_in_reach(
            np.concatenate([obs.environment, hyp.rows]), s0, ref,
            np.concatenate([np.zeros(len(obs.environment)), hyp.accel]))
        n_obs = 2 * m + len(env)
        ox, oy, opsi = np.zeros((n_obs, T)), np.zeros((n_obs, T)), np.zeros((n_obs, T))
        if m:
            fp = fine_predictions(d.predictions, cfg, T)
            ox[:2 * m] = fp[..., 0].reshape(2 * m, T)
            # Lateral motion as the sampled controller predicts it (held unless observed
            # changing lanes, controller.predict_lateral).
            inter = obs.interacting
            yk, moving = predict_lateral(inter[:, 1], inter[:, 2] * np.sin(
                obs.interacting_heading), t, road, cfg.prediction.lateral_speed_threshold)
            oy[:2 * m] = np.repeat(yk, 2, axis=0)
            opsi[:2 * m] = np.repeat(np.where(moving, obs.interacting_heading[:, None], 0.0),
                                     2, axis=0)
        if len(env):
            ox[2 * m:], oy[2 * m:], opsi[2 * m:] = predict_environment(
                env, t, road, cfg.prediction.lateral_speed_threshold, accel=env_accel)
        use = np.concatenate([included.ravel(), np.ones(len(env), bool)])

        # Path-row bounds from the reference.
        lbg, ubg = self._lbg0.copy(), self._ubg0.copy()
        ch = self.cfg.geometry.c_half
        pi = self.path_idx
        xr, yr, psir = ref[pi, 0], ref[pi, 1], ref[pi, 3]
        exr, eyr = _extents(psir, ch)
        gx_hi, gx_lo, gy_hi, gy_lo = xr + exr, xr - exr, yr + eyr, yr - eyr
        inf = np.inf
        # Every bound: the geometric limit with a buffer, relaxed to the reference's own
        # value where the reference is closer (upper: max(U - buf, g_ref); lower:
        # min(L + buf, g_ref)), so the reference always satisfies the path rows.
        uy = np.maximum(road.y_max - rc.buffer_lat, gy_hi)
        ly = np.minimum(road.y_min + rc.buffer_lat, gy_lo)
        end = xr + exr > road.accel_lane_end - rc.lane_end_margin
        ly = np.where(end, np.maximum(ly, np.minimum(road.merge_boundary_y + rc.buffer_lat,
                                                     gy_lo)), ly)
        ux, lx = np.full(len(pi), inf), np.full(len(pi), -inf)
        if use.any():
            bx, by, bpsi = ox[use][:, pi], oy[use][:, pi], opsi[use][:, pi]
            c, sn = np.abs(np.cos(bpsi)), np.abs(np.sin(bpsi))
            exo, eyo = ch[0] * c + ch[1] * sn, ch[0] * sn + ch[1] * c
            dx, dy = bx - xr, by - yr
            # The world axis that separates the reference best (margins normalised by
            # the typical refined-vs-reference deviation along it) decides the half-space.
            lon = ((np.abs(dx) - (exr + exo)) / rc.axis_scale[0]
                   >= (np.abs(dy) - (eyr + eyo)) / rc.axis_scale[1])
            behind = lon & (dx > 0)  # ego stays behind: x + ex <= ox - exo
            ahead = lon & (dx <= 0)  # ego stays ahead:  x - ex >= ox + exo
            right = ~lon & (dy > 0)  # ego stays right:  y + ey <= oy - eyo
            left = ~lon & (dy <= 0)  # ego stays left:   y - ey >= oy + eyo
            ux = np.min(np.where(behind, np.maximum(bx - exo - rc.buffer_lon, gx_hi), inf),
                        axis=0)
            lx = np.max(np.where(ahead, np.minimum(bx + exo + rc.buffer_lon, gx_lo), -inf),
                        axis=0)
            uy = np.minimum(uy, np.min(np.where(
                right, np.maximum(by - eyo - rc.buffer_lat, gy_hi), inf), axis=0))
            ly = np.maximum(ly, np.max(np.where(
                left, np.minimum(by + eyo + rc.buffer_lat, gy_lo), -inf), axis=0))
        base = self.n_dyn + self.n_rate
        rows = base + _N_PATH_ROWS * np.arange(len(pi))
        lbg[rows], ubg[rows] = -inf, ux
        lbg[rows + 1], ubg[rows + 1] = lx, inf
        lbg[rows + 2], ubg[rows + 2] = -inf, uy
        lbg[rows + 3], ubg[rows + 3] = ly, inf
        # Lane-end edge row on the masked samples with psi_ref >= 0 (for psi < 0 the
        # lowest corner is the front one and the world-axis row is the tight one).
        edge_ref = (np.cos(psir) * (yr - road.merge_boundary_y)
                    + np.sin(psir) * (road.accel_lane_end - xr))
        use_edge = end & (psir >= 0)
        lbg[rows + 4] = np.where(use_edge, np.minimum(ch[1] + rc.buffer_lat, edge_ref), -inf)
        # The stop rule's margins: the merge room on the waiting states, unless the sampled
        # step had to give the room up (no feasible candidate kept it, or none was
        # feasible at all): the room is a preference, the plain margin the constraint.
        if d.fallback or (d.info or {}).get("room_relaxed"):
            stop_margin = cfg.controller.stop_margin
        else:
            stop_margin = stop_margins(obs.ego, plan.plan_states[::cfg.library.substeps,
                                                                 LC_ELAPSED][None, :],
                                       T - 1, cfg, road)
        ubg[rows + 5] = self._resting_point_bound(ref[pi], stop_margin, pi)

        # Lane-change completion: pin y to the target lane where the plan says "merged".
        book = plan.plan_states[:, [LC_ELAPSED, LANE]]
        merged = (book[:, 0] < 0) & (np.rint(book[:, 1]) == road.target_lane)
        already = obs.ego[LC_ELAPSED] < 0 and round(obs.ego[LANE]) == road.target_lane
        completion = merged & (not already)
        completion[0] = False
        # As bounds on the y nodes: at every knot at or after the first merged sample. A
        # completion between two knots is pinned from the knot before it when the
        # reference is already within the knots' tolerance there: otherwise that sample
        # lies between an unpinned and a pinned knot, and the verification, which checks
        # every fine sample, rejected refined plans 0.2 m off the centre there (US-101
        # 13:97 and 25:441, re-plans mid lane change at odd fine samples; session 8).
        yt = float(road.lane_center(road.target_lane))
        if completion.any():
            first = int(np.argmax(completion))
            k0 = -(-first // self.sub)
            before = first // self.sub
            if (before < k0 and before >= 1
                    and abs(ref[before * self.sub, 1] - yt) <= 0.8 * rc.lane_tol):
                k0 = before
            ks = np.arange(max(k0, 1), self.n_knots)
            # 80 % of the tolerance on the knots leaves room for the samples in between.
            lbx[4 * ks + 1] = yt - 0.8 * rc.lane_tol
            ubx[4 * ks + 1] = yt + 0.8 * rc.lane_tol

        prob = _Problem(s0=s0, u_prev=u_prev, ref=ref, ref_u=ref_u, p=p, lbx=lbx, ubx=ubx,
                        lbg=lbg, ubg=ubg, obs_x=ox, obs_y=oy, obs_psi=opsi, included=included,
                        probs=probs,
                        completion=completion, sampled_checks=None, m=m,
                        ego0=np.asarray(obs.ego, dtype=float).copy())
        # The same margins for the verification (per fine sample, or the plain scalar).
        prob.stop_margin = stop_margin
        return prob

    def _resting_point_bound(self, ref_pi, margin, pi) -> np.ndarray:
        """Upper bounds of the "rest" path rows on the constrained samples ``pi``: the lane
        end minus the state's stop margin (``margin``: scalar or ``(1, T-1)`` over the fine
        samples 1..T-1) where the reference's centre is still in the acceleration lane
        (``lane_end_commit = "centre"``; a band of ``buffer_lat`` + 0.5 m above the marking
        covers a refined lane change that lags the reference) and its resting point may
        come within ``2 lane_end_margin`` of the end, +inf elsewhere. Relaxed to the
        reference's own resting point where that is further, so the reference always
        satisfies the rows (the verification decides whether a plan that still overshoots
        is accepted)."""
        cc, rc, road = self.cfg.controller, self.rc, self.road
        n = len(pi)
        if not cc.stop_before_end:
            return np.full(n, np.inf)
        hl, hw = self.cfg.geometry.c_half
        x, y, v, psi = ref_pi.T
        rest = (x + hl * np.cos(psi) + hw * np.sqrt(np.sin(psi) ** 2 + _SMOOTH_EPS2)
                + v * v / (2.0 * cc.emergency_decel))
        margin = np.asarray(margin, dtype=float)
        m = margin.reshape(-1)[pi - 1] if margin.ndim else np.full(n, float(margin))
        bound = road.accel_lane_end - m
        low = y  # the lowest point of the body that decides "still in the lane"
        if cc.lane_end_commit != "centre":  # the footprint's lowest corner
            bl, bw = self.cfg.geometry.footprint_half
            low = y - (bl * np.abs(np.sin(psi)) + bw * np.abs(np.cos(psi)))
        active = ((low < road.merge_boundary_y + rc.buffer_lat + 0.5)
                  & (rest > bound - 2.0 * rc.lane_end_margin))
        return np.where(active, np.maximum(bound, rest), np.inf)

    def _environment_in_reach(self, env, s0, ref, accel) -> tuple[np.ndarray, np.ndarray]:
        """The environment vehicles that can touch the ego's c-zone within the horizon
        (:func:`lfgc_opt.controller.environment_in_reach`, the sampled controller's exact
        culling), against the ego's reachable set: x from x_0 (the heading bound keeps
        x non-decreasing) to the exact integral of a_max under the speed limit (which
        bounds the Euler rollout), y anywhere on the road or on the reference. A vehicle
        dropped here can neither constrain the NLP nor fail the verification; recorded
        traffic has dozens of them. ``accel``: each row's braking hypothesis
        (:func:`lfgc_opt.controller.predict_environment`); returns the kept rows and theirs."""
        env = np.reshape(env, (-1, 4))
        if len(env) == 0:
            return env, np.zeros(0)
        ch = self.cfg.geometry.c_half
        t_end = (self.n_fine - 1) * self.dt
        x_hi = float(longitudinal_step(s0[0], s0[2], self.rc.a_bounds[1], t_end,
                                       *self.cfg.library.ego_v_limits)[0])
        y_lo = min(self.road.y_min, float(np.min(ref[:, 1])))
        y_hi = max(self.road.y_max, float(np.max(ref[:, 1])))
        keep = environment_in_reach(env, np.tile(ch, (len(env), 1)),
                                    (s0[0] - 1.0, x_hi + 1.0), (y_lo - 1.0, y_hi + 1.0),
                                    t_end, ch, self.road,
                                    self.cfg.prediction.lateral_speed_threshold, accel)
        return env[keep], np.asarray(accel)[keep]

    def sampled_safety(self, prob: _Problem) -> dict:
        """:meth:`safety_checks` of the sampled plan (computed once per problem)."""
        if prob.sampled_checks is None:
            r = prob.ref
            prob.sampled_checks = self.safety_checks(r[:, 0], r[:, 1], r[:, 3], prob, v=r[:, 2])
        return prob.sampled_checks

    # ------------------------------------------------------------------ verification
    def safety_checks(self, x, y, psi, prob: _Problem, v=None):
        """Violation counts of fine-grid trajectories (samples 1..T-1), numpy only.

        Uses the sampled controller's own tests: :meth:`MergeRoad.box_on_road` and
        :func:`boxes_overlap` on the collision boxes (c-zones). ``x, y, psi``: ``(T,)``
        (returns one dict) or ``(B, T)`` (a list of B dicts). Each dict holds the road
        count, ``stop_overshoot`` (the stop-before-the-end violation [m] of
        :meth:`MergeRoad.stop_overshoot`, needs the speeds ``v``; 0 without them),
        ``inter`` (m, 2) collision counts per vehicle and role, ``env`` (e,) counts,
        ``safety_probability`` sum_k sum_l P_k(l) 1[safe] and the completion count.
        """
        ch = self.cfg.geometry.c_half
        x, y, psi = (np.asarray(a, dtype=float) for a in (x, y, psi))
        single = x.ndim == 1
        x, y, psi = (np.atleast_2d(a)[:, 1:] for a in (x, y, psi))  # (B, T-1)
        edges, end_hit = road_status(x, y, psi, self.cfg.geometry, self.road)
        road_bad = (~edges | end_hit).sum(axis=1)
        cc, g = self.cfg.controller, self.cfg.geometry
        if cc.stop_before_end and v is not None:
            body = (0.0, 0.0) if cc.lane_end_commit == "centre" else g.footprint_half
            v = np.atleast_2d(np.asarray(v, dtype=float))[:, 1:]
            over = self.road.stop_overshoot(x, y, psi, v, cc.emergency_decel, body,
                                            ch, margin=prob.stop_margin).max(axis=1)
        else:
            over = np.zeros(len(x))
        sl = slice(1, None)
        hits = boxes_overlap(x[:, None], y[:, None], psi[:, None], ch, prob.obs_x[None, :, sl],
                             prob.obs_y[None, :, sl], prob.obs_psi[None, :, sl], ch).sum(axis=2)
        yt = float(self.road.lane_center(self.road.target_lane))
        comp = (prob.completion[sl] & (np.abs(y - yt) > self.rc.lane_tol + 1e-6)).sum(axis=1)
        out = []
        for b in range(len(x)):
            inter = hits[b, :2 * prob.m].reshape(prob.m, 2).astype(int)
            sp = float(np.sum(prob.probs * (inter == 0))) if prob.m else 0.0
            out.append({"road": int(road_bad[b]), "stop_overshoot": float(over[b]),
                        "inter": inter,
                        "env": hits[b, 2 * prob.m:].astype(int), "safety_probability": sp,
                        "completion": int(comp[b])})
        return out[0] if single else out

    def verify(self, states, controls, prob: _Problem) -> tuple[bool, str, dict]:
        """Numerical acceptance test of a refined trajectory (numpy, independent of CasADi).

        1. finite; 2. dynamics: ``states`` re-integrated with :func:`euler_step` from the
        initial state under ``controls`` matches to ``dyn_tol``; 3. bounds: a, delta_f,
        speed, jerk and steering rate (incl. the step from the previous control);
        4. absolute requirements on the fine grid, whatever the sampled plan does: the
        c-zone on the road at every sample (within the road edges and clear of the end
        barrier), |psi| <= ``LibraryConfig.psi_max``, a motion the simulator's outcome
        classifier accepts (:func:`lfgc_opt.motion.first_motion_violation` on the planning
        states handed to the simulator, from the current state ``prob.ego0`` on: no
        reverse, course or sideways violation), and the stop-before-the-end rule of
        the sampled controller (``ControllerConfig.stop_before_end``: from every state
        still in the acceleration lane the ego can stop before its end at
        ``emergency_decel``). A refined plan that fails one is rejected even when the
        sampled plan fails it too (then the sampled plan, a flagged fallback, is kept);
        5. safety, compared with the sampled plan on the same fine grid: every
        hard-constrained role and every environment vehicle must be collision-free
        wherever the sampled plan is (and never have more violating samples), the
        fine-grid safety probability must be >= min(sampled, m - epsilon); 6. the lane
        change is complete (|y - y_target| <= lane_tol) where the plan says so.
        """
        rc = self.rc
        s, u = np.asarray(states, float), np.asarray(controls, float)
        if not (np.all(np.isfinite(s)) and np.all(np.isfinite(u))):
            return False, "non_finite", {}
        pred = euler_step(s[:-1], u[:-1], self.dt, self.params)
        dyn = float(np.max(np.abs(pred - s[1:]))) if len(s) > 1 else 0.0
        dyn = max(dyn, float(np.max(np.abs(s[0] - prob.s0))))
        if dyn > rc.dyn_tol:
            return False, f"dynamics residual {dyn:.2e}", {"dynamics_residual": dyn}
        tol = rc.bound_tol
        v_lo, v_hi = self.cfg.library.ego_v_limits
        du = np.diff(np.vstack([prob.u_prev, u]), axis=0) / self.dt
        bad = []
        if np.any(u[:, 0] < rc.a_bounds[0] - tol) or np.any(u[:, 0] > rc.a_bounds[1] + tol):
            bad.append("acceleration")
        if np.any(np.abs(u[:, 1]) > rc.delta_max + tol):
            bad.append("steering")
        if np.any(s[:, 2] < v_lo - tol) or np.any(s[:, 2] > v_hi + tol):
            bad.append("speed")
        if np.any(np.abs(du[:, 0]) > rc.jerk_max + tol / self.dt):
            bad.append("jerk")
        if np.any(np.abs(du[:, 1]) > rc.steer_rate_max + tol / self.dt):
            bad.append("steering rate")
        checks = self.safety_checks(s[:, 0], s[:, 1], s[:, 3], prob, v=s[:, 2])
        checks["dynamics_residual"] = dyn
        if bad:
            return False, "bounds: " + ", ".join(bad), checks
        if checks["road"] > 0:
            return False, "road", checks
        if np.any(np.abs(s[1:, 3]) > self.cfg.library.psi_max + tol):
            return False, "heading", checks
        # The motion as the simulator's outcome classifier judges it (lfgc_opt.motion,
        # one definition): the planning states this plan hands to the simulator, from the
        # current state on (the course psi + beta can exceed psi_max where the yaw does
        # not; sideways or reverse motion at a crawl).
        if prob.ego0 is not None:
            ps = bicycle_to_planning(s, u, self.dt, self.params, np.zeros((len(s), 2)))
            i, why = first_motion_violation(ego_poses(prob.ego0), ego_poses(ps[1:]),
                                            self.cfg.library.psi_max)
            checks["motion"] = why
            if why is not None:
                return False, f"motion: {why} at t = {(i + 1) * self.dt:.1f} s", checks
        # The stop rule is an NLP row ("rest"): held to the NLP's feasibility tolerance.
        # Strictly, a plan standing at the room's limit failed by 1e-7 m (the gap NLP of
        # the optimised variant, dense_slow: 18 % of its steps fell back for it).
        if checks["stop_overshoot"] > rc.feas_tol:
            return False, f"stop before the end ({checks['stop_overshoot']:.3g} m)", checks
        clean = (checks["road"] == 0 and not checks["inter"][prob.included].any()
                 and not checks["env"].any()
                 and checks["safety_probability"] >= prob.m - self.cfg.controller.epsilon)
        # The sampled plan's checks are needed only to judge a refined plan that is not
        # clean ("never less safe than the sampled plan").
        ref = (prob.sampled_checks or {"road": 0, "inter": np.zeros((prob.m, 2), int),
                                       "env": np.zeros(len(checks["env"]), int),
                                       "safety_probability": prob.m}
               ) if clean else self.sampled_safety(prob)

        def worse(new, old):
            return bool(np.any((new > 0) & ((old == 0) | (new > old))))

        inc = prob.included
        if prob.m and worse(checks["inter"][inc], ref["inter"][inc]):
            return False, "collision (interacting)", checks
        if len(checks["env"]) and worse(checks["env"], ref["env"]):
            return False, "collision (environment)", checks
        if prob.m:
            need = min(ref["safety_probability"], prob.m - self.cfg.controller.epsilon)
            if checks["safety_probability"] < need - 1e-12:
                return False, "chance constraint", checks
        if checks["completion"] > 0:
            return False, "lane change not completed", checks
        return True, "", checks

    # ------------------------------------------------------------------ warm starts
    def _quintic_guess(self, prob: _Problem) -> np.ndarray:
        """Sampled plan's controls on the knots, rate-limited, rolled out with the model."""
        rc = self.rc
        U = prob.ref_u[::self.sub].copy()
        U[:, 0] = np.clip(U[:, 0], *rc.a_bounds)
        U[:, 1] = np.clip(U[:, 1], -rc.delta_max, rc.delta_max)
        for j, (rate, prev) in enumerate(zip((rc.jerk_max, rc.steer_rate_max), prob.u_prev)):
            col = U[:, j].tolist()  # sequential rate limiter on python floats (fast)
            lim = rate * self.dt
            prev = min(max(col[0], prev - lim), prev + lim)
            col[0], lim = prev, rate * rc.dt_ctrl
            for k in range(1, len(col)):
                prev = col[k] = min(max(col[k], prev - lim), prev + lim)
            U[:, j] = col
        S = self.rollout(prob.s0, U)[::self.sub]
        return self.pack(S, U)

    def _shifted_guess(self, prob: _Problem):
        prev = self._prev
        if prev is None or prev.get("z") is None or len(prev["z"]) != self.nz:
            return None
        S, U = self.unpack(prev["z"])
        n = self.shift_knots
        U = np.vstack([U[n:], np.repeat(U[-1:], n, axis=0)])
        fine = self.rollout(prob.s0, U)
        z = self.pack(fine[::self.sub], U)
        lam_x = lam_g = None
        if (prev.get("lam_x") is not None and len(prev["lam_x"]) == self.nz
                and len(prev["lam_g"]) == self.ng):
            lam_x = self._shift_blocks(prev["lam_x"], [(0, 4 * self.n_knots, 4),
                                                       (4 * self.n_knots, self.nz, 2)], n)
            lam_x[:4] = 0.0
            lam_g = self._shift_blocks(prev["lam_g"], [
                (0, self.n_dyn, 4), (self.n_dyn, self.n_dyn + self.n_rate, 2),
                (self.n_dyn + self.n_rate, self.n_dyn + self.n_rate + self.n_path,
                 _N_PATH_ROWS * (self.sub if self.rc.path_samples == "all" else 1)),
                (self.n_dyn + self.n_rate + self.n_path, self.ng, self.sub - 1)], n)
        return z, lam_x, lam_g

    @staticmethod
    def _shift_blocks(vec, blocks, n):
        out = np.asarray(vec, dtype=float).copy()
        for a, b, w in blocks:
            seg = out[a:b]
            k = n * w
            if 0 < k < len(seg):
                seg[:-k] = seg[k:].copy()
                seg[-k:] = 0.0
        return out

    def _violation(self, z, g, prob: _Problem) -> float:
        viol = max(np.max(prob.lbg - g, initial=0.0), np.max(g - prob.ubg, initial=0.0),
                   np.max(prob.lbx - z, initial=0.0), np.max(z - prob.ubx, initial=0.0))
        return float(viol)

    def _warm_start(self, prob: _Problem):
        """Pick the warm start; returns (name, z0, lam_x0, lam_g0), its cost, and the NLP
        cost of the sampled plan (its states on the knots and its controls)."""
        z_s = self.pack(prob.ref[::self.sub], prob.ref_u[::self.sub])
        cands = [("quintic", self._quintic_guess(prob), None, None)]
        sh = self._shifted_guess(prob)
        if sh is not None:
            cands.append(("shifted", *sh))
        Z = np.column_stack([z_s] + [c[1] for c in cands] + [z_s] * (2 - len(cands)))
        f, g = self._f_fg3(Z, prob.p)
        f, g = np.asarray(f).ravel(), np.asarray(g)
        best, best_key = None, None
        for j, cand in enumerate(cands, start=1):
            key = (round(self._violation(Z[:, j], g[:, j], prob), 6), float(f[j]))
            if best_key is None or key < best_key:
                best, best_key = cand, key
        return best, best_key[1], float(f[0])

    # ------------------------------------------------------------------ main entry
    def solve(self, prob: _Problem, z0, lam_x0=None, lam_g0=None) -> dict:
        """Run the NLP solver once; returns z, multipliers, status, iterations, time."""
        args = {"x0": z0, "p": prob.p, "lbx": prob.lbx, "ubx": prob.ubx,
                "lbg": prob.lbg, "ubg": prob.ubg}
        if not self.warm_multipliers:
            lam_x0 = lam_g0 = None
        if lam_x0 is not None:
            args["lam_x0"] = lam_x0
        if lam_g0 is not None:
            args["lam_g0"] = lam_g0
        clock = getattr(self, "_clock", None)
        t0 = time.perf_counter()
        if clock is not None:
            clock.start(t0)
        sol = self._solver(**args)
        elapsed = time.perf_counter() - t0
        st = self._solver.stats()
        return {
            "stopped_by_clock": bool(clock is not None and clock.stopped),
            "z": np.asarray(sol["x"]).ravel(),
            "lam_x": np.asarray(sol["lam_x"]).ravel(),
            "lam_g": np.asarray(sol["lam_g"]).ravel(),
            "status": str(st.get("return_status", "unknown")),
            "success": bool(st.get("success", False)),
            "iterations": int(st.get("iter_count", -1)),
            "time": elapsed,
        }

    def _accepted_status(self, sol) -> bool:
        if sol["success"]:
            return True
        if self.solver_name == "ipopt":
            return sol["status"] in ("Solve_Succeeded", "Solved_To_Acceptable_Level")
        # sqpmethod: a vanishing step means no further progress (the iterate is verified
        # below); its iteration limit is its time budget: fallback unless configured.
        accepted = ["Search_Direction_Becomes_Too_Small"]
        if self.rc.accept_iteration_limit:
            accepted += ["Maximum_Iterations_Exceeded", "User_Requested_Stop"]
        return sol["status"] in accepted

    def refine(self, obs: Observation, plan: Plan) -> RefineResult:
        """Refine ``plan`` (the sampled controller's answer to ``obs``), or fall back to it."""
        t_start = time.perf_counter()
        self.stats["calls"] += 1
        prob = self.prepare(obs, plan)
        (ws_name, z0, lx0, lg0), cost_w, cost_s = self._warm_start(prob)
        base = {"solver": self.solver_name, "cost_sampled": cost_s, "cost_warm": cost_w,
                "warm_start": ws_name, "p": prob.p}

        def fallback(reason, status="", iters=0, t_solve=0.0, z=None, states=None,
                     controls=None, checks=None):
            self.stats["fallbacks"] += 1
            key = reason.split(":")[0].split(" (")[0]
            self.stats["reasons"][key] = self.stats["reasons"].get(key, 0) + 1
            self._remember_sampled(plan)
            return RefineResult(plan=plan, fallback=True, reason=reason, status=status,
                                iterations=iters, solve_time=t_solve,
                                total_time=time.perf_counter() - t_start,
                                cost_refined=float("nan"), states=states, controls=controls,
                                z=z, checks=checks or {}, **base)

        try:
            sol = self.solve(prob, z0, lx0, lg0)
        except Exception as exc:  # noqa: BLE001 -- any solver failure means "use the sample"
            return fallback(f"solver_error: {type(exc).__name__}: {exc}")
        status, iters, t_solve, z = sol["status"], sol["iterations"], sol["time"], sol["z"]
        if not np.all(np.isfinite(z)):
            return fallback("non_finite", status, iters, t_solve)
        if sol.get("stopped_by_clock") and not self.rc.accept_iteration_limit:
            return fallback(f"time_budget: stopped after {iters} iterations, "
                            f"{t_solve * 1e3:.1f} ms", status, iters, t_solve, z=z)
        if not self._accepted_status(sol):
            return fallback(f"solver_status: {status}", status, iters, t_solve, z=z)
        if t_solve > self.rc.time_budget:
            return fallback(f"time_budget: {t_solve * 1e3:.1f} ms", status, iters, t_solve, z=z)
        roll, cost_r, g = self._f_post(z, prob.p)
        viol = self._violation(z, np.asarray(g).ravel(), prob)
        if viol > self.rc.feas_tol:
            return fallback(f"infeasible: constraint violation {viol:.2e}", status, iters,
                            t_solve, z=z)
        S, U = self.unpack(z)
        states, cost_r = np.asarray(roll).T, float(cost_r)
        defect = float(np.max(np.abs(states[::self.sub] - S)))
        if defect > self.rc.defect_tol:
            return fallback(f"dynamics_defect: {defect:.2e}", status, iters, t_solve, z=z,
                            states=states)
        controls = self.fine_controls(U)
        ok, why, checks = self.verify(states, controls, prob)
        checks["defect"] = defect
        if not ok:
            return fallback(f"verify: {why}", status, iters, t_solve, z=z, states=states,
                            controls=controls, checks=checks)
        z_out = self.pack(states[::self.sub], U)
        if cost_w < cost_r:
            # Never return something costlier than a (verified) warm start.
            S_w, U_w = self.unpack(z0)
            st_w = self.rollout(prob.s0, U_w)
            u_w = self.fine_controls(U_w)
            ok_w, _, checks_w = self.verify(st_w, u_w, prob)
            if ok_w:
                status = f"{status} (warm start kept)"
                states, controls, z_out, cost_r, checks = st_w, u_w, self.pack(
                    st_w[::self.sub], U_w), cost_w, checks_w
                sol["lam_x"], sol["lam_g"] = lx0, lg0
        new_plan = self._make_plan(plan, states, controls)
        self._remember(new_plan, states, controls, z_out, sol["lam_x"], sol["lam_g"])
        return RefineResult(plan=new_plan, fallback=False, reason="", status=status,
                            iterations=iters, solve_time=t_solve,
                            total_time=time.perf_counter() - t_start, cost_refined=cost_r,
                            states=states, controls=controls, z=z_out, checks=checks, **base)

    # ------------------------------------------------------------------ outputs
    def _make_plan(self, plan: Plan, states, controls) -> Plan:
        book = plan.plan_states[:, [LC_ELAPSED, LANE]]
        ps = bicycle_to_planning(states, controls, self.dt, self.params, book)
        t = np.arange(self.n_fine) * self.dt
        traj = {
            "t": t, "x": ps[:, 0], "y": ps[:, 1], "vx": ps[:, 2], "vy": ps[:, 3],
            "ax": ps[:, 4], "ay": ps[:, 5], "lc_elapsed": ps[:, LC_ELAPSED],
            "lane": ps[:, LANE], "v": states[:, 2], "psi": states[:, 3],
            "a": controls[:, 0], "delta": controls[:, 1],
        }
        diag: Diagnostics = plan.diagnostics
        return replace(plan, trajectory=traj, plan_states=ps,
                       first_control=controls[0].copy(), diagnostics=diag)

    def _remember(self, plan: Plan, states, controls, z, lam_x, lam_g) -> None:
        j = self.cfg.library.substeps
        self._prev = {"ego8": plan.plan_states[j].copy(), "state": states[j].copy(),
                      "control": controls[j].copy(), "z": z, "lam_x": lam_x, "lam_g": lam_g}

    def _remember_sampled(self, plan: Plan) -> None:
        j = self.cfg.library.substeps
        tr = plan.trajectory
        state = np.array([tr["x"][j], tr["y"][j], tr["v"][j], tr["psi"][j]], dtype=float)
        control = np.array([tr["a"][j - 1], tr["delta"][j - 1]], dtype=float)
        self._prev = {"ego8": np.asarray(plan.plan_states[j], float).copy(), "state": state,
                      "control": control, "z": None, "lam_x": None, "lam_g": None}


def _wall_clock(nx: int, ng: int, np_: int, budget: float):
    """A CasADi iteration callback that stops sqpmethod before it overruns ``budget``.

    Called after every SQP iteration with the iterate (the nlpsol outputs); returns 1
    ("stop", status ``User_Requested_Stop``) when the elapsed wall time plus the longest
    iteration of this solve so far would exceed the budget, i.e. when the next
    iteration would probably not fit. A single QP cannot be interrupted, so the
    overrun is bounded by the longest iteration (measured in docs/refinement.md).
    """
    import casadi as ca

    sizes = {"x": ca.Sparsity.dense(nx), "f": ca.Sparsity.dense(1),
             "g": ca.Sparsity.dense(ng), "lam_x": ca.Sparsity.dense(nx),
             "lam_g": ca.Sparsity.dense(ng), "lam_p": ca.Sparsity.dense(np_)}

    class WallClock(ca.Callback):
        def __init__(self):
            ca.Callback.__init__(self)
            self.budget = budget
            self.t0 = self.last = time.perf_counter()
            self.longest, self.stopped, self.calls = 0.0, False, 0
            self.construct("refine_wall_clock", {})

        def start(self, t0: float) -> None:
            self.t0 = self.last = t0
            self.longest, self.stopped, self.calls = 0.0, False, 0

        def get_n_in(self):
            return ca.nlpsol_n_out()

        def get_n_out(self):
            return 1

        def get_name_in(self, i):
            return ca.nlpsol_out(i)

        def get_name_out(self, i):
            return "stop"

        def get_sparsity_in(self, i):
            return sizes.get(ca.nlpsol_out(i), ca.Sparsity(0, 0))

        def eval(self, arg):
            now = time.perf_counter()
            self.calls += 1
            self.longest = max(self.longest, now - self.last)
            self.last = now
            self.stopped = now - self.t0 + self.longest > self.budget
            return [1 if self.stopped else 0]

    return WallClock()
