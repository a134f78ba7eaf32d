"""Gap-choosing optimised MPC: the continuous counterpart of eq. (22)
`eq:opt_expect_reward` (issue 15, item 2).

The sampled LFGC (:class:`~lfgc_opt.controller.SampledLFGC`) maximises the expected
discounted reward of eq. (22) `eq:opt_expect_reward` over 162 library trajectories
under its chance constraint (the expectation, role-conditioned predictions and per-pair
safety probabilities of eqs. (23)-(25) (after `eq:opt_expect_reward`); the constraint
implies eq. (26) `eq:multi_veh_const`).
:class:`OptimisedLFGC` optimises the ego's controls on the fine grid instead, once per
*candidate outcome*, and applies the best:

1. the sampled step runs first (belief update eqs. (17)-(19)
   `eq:belief_update_orignal`-`eq:belief_update`, library, closed-loop game predictions,
   chance-constrained choice): its plan is the fallback and its diagnostics give the beliefs;
2. **outcomes**: every chance-feasible library candidate is labelled with the merge slot
   it ends in (:func:`merge_gap`: the number of interacting vehicles ahead of the ego
   when its centre crosses the merge boundary, expected over the roles; ``STAY`` if it
   does not cross within the horizon). The best candidate of each outcome (by the
   sampled objective) is that outcome's reference: its lane-change timing, its side of
   every vehicle, and the interacting vehicles' closed-loop responses to it under both
   roles, predicted by the policy exactly as the sampled controller predicts them;
3. **one NLP per outcome** (:class:`GapNLP`, the refinement NLP of
   :mod:`lfgc_opt.refine.refiner` with another cost), over the ego's controls on the fine grid:

   - cost: minus the continuous expected reward, per fine sample with the discount
     lambda^(t/dT - 1) of eq. (22) `eq:opt_expect_reward` and the weight dt/dT: ``max(m, 1)``
     x the ego's own terms -- target-lane distance (r3) and desired speed (r4), their absolute
     values smoothed (sqrt(e^2 + d^2)) and written as least-squares residuals -- plus the
     belief-weighted s-zone term of each interacting vehicle under each role,
     ``sum_k sum_l P_k(l) w5 (intrusion / length)^2`` with the intrusion into its
     s-zone along the side the outcome fixes; plus the refinement's comfort terms and a
     light lateral tracking of the reference (its lane-change timing);
   - hard constraints: every role with P_k(l) > epsilon / m and every environment
     vehicle as separating half-spaces, the road, and the end of the acceleration
     lane as a wall (the refinement's rows, relaxed only where the reference itself is
     closer), the model, the control, jerk and steering-rate bounds;
   - warm start: the previous applied solution shifted, or the reference (quintic);
4. each solution that passes the refinement's numpy verification is **re-scored by the
   sampled controller itself** (:meth:`OptimisedLFGC.score_plan`): the policy predicts
   the interacting vehicles' responses *to the optimised trajectory*, then the sampled
   controller's own reward (eq. (22) `eq:opt_expect_reward`) and safety test (road, environment,
   chance constraint on the control samples and the fine grid) are evaluated. Only plans that
   pass that test are candidates; the one with the highest expected reward is applied;
5. fallback: the sampled plan, when the sampled plan itself is the sampled
   controller's fallback, or when no outcome gives an accepted plan (the reasons are
   counted, :meth:`OptimisedLFGC.fallback_stats`).

The model, road, predictions and safety checks are the sampled controller's (the same
object is wrapped); the belief update reads the one-step predictions of the *applied*
plan. At most ``OptimisedConfig.max_gaps`` outcomes are solved per step (the best by the
sampled objective), so the step time is bounded and deterministic in its decisions.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace
from typing import NamedTuple

import numpy as np

from ..controller import (
    Observation,
    Plan,
    SampledLFGC,
    course_within_bound,
    ego_merged,
    fill_half_sizes,
    lane_change_completable,
    lateral_plan_names,
)
from ..trajectories import LC_ELAPSED, STATE_FIELDS, build_ego_library
from ..validation import LFGCInputError, require_in_range
from .refiner import _N_PATH_ROWS, RefineConfig, TrajectoryRefiner, _extents, fine_predictions
from .solvers import solver_spec
from .variants import FallbackCounter, fallback_reason_key

STAY = -1  #: outcome label of the candidates that do not cross the merge boundary
#: (longitudinal, lateral) length [m] over which the s-zone term of the gap NLP ramps from
#: 0 to the full weight of the overlap indicator r5 of eq. (3) `eq:reward`, ending at the
#: s-zone edge (a ramp ending beyond the edge made small overlaps cheap: the NLP optimum sat
#: just inside the s-zone, which the indicator charges in full; shorter ramps, or no
#: saturation, made sqpmethod stall at its iteration limit).
SZONE_RAMP = (1.0, 0.3)
#: smoothing of |e| in the own-reward terms (in units of lane width / v_max)
OWN_SMOOTHING = 0.02


def _gap_refine_config() -> RefineConfig:
    """The refinement settings of the gap NLP: no tracking of the reference's x and v
    (position and speed come from the expected reward), light lateral tracking (the
    outcome's lane-change timing), no progress term (r4 is the liveness term), comfort
    weights at 1/10 of the refinement's (eq. (22) `eq:opt_expect_reward` has none; at the
    refinement's weights the comfort terms outweighed r4 and the NLP would not accelerate towards
    v_des; the hard jerk and steering-rate bounds keep the plan smooth)."""
    return RefineConfig(w_x=0.0, w_y=0.3, w_v=0.0, w_psi=3.0, w_progress=0.0,
                        w_acc=0.01, w_jerk=0.03, w_steer=0.1, w_steer_rate=5.0,
                        w_lat_acc=0.05, w_lat_jerk=0.03,
                        max_iter_sqp=15, accept_iteration_limit=True, time_budget=0.08,
                        merge_room=None)


@dataclass(frozen=True)
class OptimisedConfig:
    """Settings of :class:`OptimisedLFGC` (*choose*).

    ``solver``: a name of :mod:`lfgc_opt.refine.solvers` (default ``"ipopt"``: sqpmethod + qrqp
    is 2-3x faster per NLP but stalls at its iteration limit on a third to a half of the
    gap NLPs, whose s-zone terms are only piecewise smooth); ``max_gaps``: outcomes
    solved per step (the best by the sampled objective); ``objective_margin``: only
    outcomes whose reference is within this much of the best reference's objective
    (units of eq. (22) `eq:opt_expect_reward`) are solved; ``max_vehicles``: interacting vehicles
    whose s-zone terms enter the cost (the NLP has a fixed size; extra vehicles still enter as hard
    constraints and in the re-scoring); ``refine_cfg``: the NLP's grid, bounds, comfort
    weights and
    budgets (default :func:`_gap_refine_config`).

    ``max_loss`` (*choose*: 10.0, units of eq. (22) `eq:opt_expect_reward`; None: the
    sampled plan never competes): the sampled plan competes with the solved outcomes on
    the same terms (the merge room first, then the expected reward); the best NLP plan
    is applied unless the sampled plan keeps the room where it does not, or scores more
    than ``max_loss`` above it. The margin leaves the NLP plans their smoothness (a
    smooth plan typically scores 0.1-5 below the bang-bang library plan it refines: with
    no margin the sampled plan won 55 % of the LF-case steps); a plan that ran into the
    s-zones (dense_slow seed 0, episode 606: -157 against the sampled -44) loses.

    ``cut_in`` [m/s] (*choose*: 1.0; None keeps the configuration's
    ``ControllerConfig.cut_in``): the variant's own cut-in hypothesis (a car ahead in the
    acceleration lane may change into the target lane, :class:`~lfgc_opt.config.ControllerConfig`),
    set by :func:`lfgc_opt.registry.make_controller` as the merge room is. The smooth
    plans pass slower acceleration-lane cars closer than the library's; with it, 2 of the
    variant's 4 weaving collisions in 2000 episodes go (docs/optimised.md).

    ``terminal`` (*choose*: True; None keeps the configuration's): the terminal
    condition of the MPC (``ControllerConfig.terminal_lane_change`` and
    ``terminal_waiting``, :func:`~lfgc_opt.controller.lane_change_completable`) for this
    variant, and a preference of its own ranking: a solved plan that ends the horizon
    ready to merge beats one that does not (after the merge room), and the sampled plan
    wins the competition if it is ready and the best NLP plan is not. Why: the smooth
    plans of eq. (22) `eq:opt_expect_reward` are myopic in a way the library's are less
    often -- a "stay" plan that accelerates past a slower car alongside scores higher
    over the 4 s horizon than slowing down behind it, and leaves the ego beside the
    target-lane traffic near the end (dense_slow seed 0, episode 8: the ego stopped
    20 m before the end with a yielding car stopped 7 m behind it).

    ``hold_speed_ahead`` (*choose*: True; None keeps the configuration's):
    ``ControllerConfig.hold_speed_ahead`` for this variant (a car
    ahead in a main lane may hold its speed instead of accelerating as the game
    predicts). Measured in docs/optimised.md.

    ``abort_from_target_lane`` (*choose*: False; None keeps the configuration's):
    ``ControllerConfig.abort_from_target_lane`` for this variant's sampled step: an abort
    that would begin with the footprint wholly in the target lane is chosen only if
    nothing else is feasible (weaving seed 1, episode 899 collided after such an escape;
    docs/optimised.md).

    ``merge_over_stay`` (*choose*: False, an option): the ``max_loss`` margin is not given to a
    "stay" NLP plan (outcome :data:`STAY`) against a sampled plan that merges (its centre
    crosses the merge boundary within the horizon): the sampled plan is then applied
    whenever it scores higher in eq. (22) `eq:opt_expect_reward`. The margin is there for
    the smoothness of a plan against the library plan it refines, not to trade a merge
    for a stay. Why: the NLP plan of a merge outcome can re-score far below its library
    reference, so the merge is then represented by the sampled plan alone, and a stay
    plan up to 10 below it won step after step until the gap was gone (dense_slow seed
    1, episode 969: the sampled ``change@2`` at -37.7 to -39.1 lost to stay plans at
    -45.7 to -48.9 from t = 2 s to 7 s, the merge NLP re-scored at -210 (rejected,
    unsafe) to -309; the ego stopped at the lane end). False: the margin for every plan
    (the default). Measured and left off (docs/optimised.md, session 14): alone it made
    dense_slow seed 0 worse (98.9 %, 11 fail to merge, against 99.1 %); see
    ``ready_references`` for the two together.

    ``ready_references`` (*choose*: False, an option; acts with the terminal condition,
    ``ControllerConfig.terminal_lane_change``): the reference of each outcome is its best
    candidate by (keeps the merge room, ends ready to merge, objective), and the outcomes
    solved are the ready ones if any is (:meth:`OptimisedLFGC.gap_references`), as the
    sampled step prefers ready candidates (``SampledLFGC._choosable``). Without it the
    references are often candidates the sampled step rejected as not ready (dense_slow
    seed 0, episode 8, first step: keep #7 at -59.3, not ready, against the sampled
    step's keep #13 at -59.9), so the NLP refines them, its plans end not ready and the
    sampled plan wins the competition (29-40 % of the dense_slow steps). With
    ``merge_over_stay``, dense_slow seeds 0 / 1: 99.2 / 99.3 % (8 / 7 fail to merge)
    against 99.1 / 99.1 % (9 / 9), 0 collisions; the failing episodes mostly change
    places (seed 0: 7 of the 9 merge, 6 others fail). Left off: with it weaving seed 1,
    episode 614 collides (an NLP ``change@0`` at t = 9.2 s beside a car in the
    acceleration lane 12.8 m ahead that turns into the target lane; nothing feasible at
    10.2 s), a success without it. False: the objective alone (the default).

    ``stay_creep`` (*choose*: True, as before session 14): the NLP of a "stay" outcome
    may bring its c-zone up to the lane marking (:meth:`GapNLP._keep_in_lane`); False
    holds it to the reference's own lateral extent (no creeping towards the target lane
    beyond the library plan). Measured and left on: False made dense_slow seed 0 worse
    (6 fail to merge in the first 549 episodes against 4).
    """

    solver: str = "ipopt"
    max_gaps: int = 3
    max_vehicles: int = 4
    objective_margin: float = 20.0
    max_loss: float | None = 10.0
    cut_in: float | None = 1.0
    terminal: bool | None = True
    hold_speed_ahead: bool | None = True
    abort_from_target_lane: bool | None = False
    merge_over_stay: bool = False
    ready_references: bool = False
    stay_creep: bool = True
    refine_cfg: RefineConfig = field(default_factory=_gap_refine_config)

    def __post_init__(self):
        solver_spec(self.solver)
        if not self.objective_margin >= 0:
            raise LFGCInputError(f"OptimisedConfig.objective_margin must be >= 0, "
                                 f"got {self.objective_margin!r}")
        if self.max_loss is not None and not (isinstance(self.max_loss, (int, float))
                                              and self.max_loss >= 0):
            raise LFGCInputError(f"OptimisedConfig.max_loss must be a number >= 0 or None, "
                                 f"got {self.max_loss!r}")
        if self.cut_in is not None:
            require_in_range("OptimisedConfig.cut_in", self.cut_in, 0.05, 5.0)
        for name in ("terminal", "hold_speed_ahead", "abort_from_target_lane"):
            v = getattr(self, name)
            if v is not None and not isinstance(v, bool):
                raise LFGCInputError(f"OptimisedConfig.{name} must be True, False or None, "
                                     f"got {v!r}")
        for name in ("merge_over_stay", "ready_references", "stay_creep"):
            v = getattr(self, name)
            if not isinstance(v, bool):
                raise LFGCInputError(f"OptimisedConfig.{name} must be True or False, "
                                     f"got {v!r}")
        for name in ("max_gaps", "max_vehicles"):
            v = getattr(self, name)
            if not isinstance(v, int) or v < 1:
                raise LFGCInputError(f"OptimisedConfig.{name} must be an integer >= 1, got {v!r}")


class GapNLP(TrajectoryRefiner):
    """The refinement NLP with the expected-reward cost of one outcome.

    Extra parameters (after ``[u_prev, ref]``): ``own_scale`` = sqrt(max(m, 1)), then for
    ``R = 2 max_vehicles`` (vehicle, role) rows on the ``T`` fine samples the s-zone
    boundary ``B`` [m], the side ``G`` (+1: stay behind, x <= B; -1: stay ahead, x >= B;
    0: inactive) and the residual weight ``W`` = sqrt(P_k(l) w5 lambda^(t/dT-1) dt/dT) /
    length. Residuals: own terms on the samples 1..T-1 and ``W max(0, G (x - B))``.
    """

    def __init__(self, cfg, road, solver: str = "sqp", refine_cfg: RefineConfig | None = None,
                 max_vehicles: int = 4):
        self.max_rows = 2 * int(max_vehicles)
        self.stay_creep = True  # OptimisedConfig.stay_creep (set by OptimisedLFGC)
        nlpsol, qpsol = solver_spec(solver)
        super().__init__(cfg, road, solver=nlpsol, refine_cfg=refine_cfg or _gap_refine_config(),
                         qpsol=qpsol or "qrqp")

    # ------------------------------------------------------------ NLP extensions
    def _extra_parameters(self):
        import casadi as ca

        R, T = self.max_rows, self.n_fine
        return ca.SX.sym("gap", 1 + 3 * R * T + 2 * R)

    def _time_weights(self) -> np.ndarray:
        """lambda^(t/dT - 1) dt/dT on the fine samples: the discount of eq. (22)
        `eq:opt_expect_reward` (the reward after step tau weighs lambda^tau), spread over the
        fine samples."""
        lib = self.cfg.library
        t = np.arange(self.n_fine) * self.dt
        return self.cfg.reward.discount ** (t / lib.dT - 1.0) * (self.dt / lib.dT)

    def _extra_residuals(self, F, Uf, p_extra) -> list:
        import casadi as ca

        cfg, road, T, R = self.cfg, self.road, self.n_fine, self.max_rows
        w = cfg.reward
        own = p_extra[0]
        tw = self._time_weights()
        yt = float(road.lane_center(road.target_lane))
        v_des, v_max = w.ego_desired_speed, cfg.library.ego_v_limits[1]
        res = []
        d2 = OWN_SMOOTHING ** 2
        for i in range(1, T):
            # r^2 = c sqrt(e^2 + d^2) ~ c |e|: the absolute values of r3 and r4 (eq. (3)
            # `eq:reward`), smoothed, as least-squares residuals (a pseudo-Huber; Gauss-Newton
            # keeps every QP convex).
            c = np.sqrt(tw[i])
            ey = (F[i][1] - yt) / road.lane_width
            ev = (F[i][2] - v_des) / v_max
            res += [own * (c * np.sqrt(w.w_target)) * (ey ** 2 + d2) ** 0.25,
                    own * (c * np.sqrt(w.w_speed)) * (ev ** 2 + d2) ** 0.25]
        o, (ramp_x, ramp_y) = 1, SZONE_RAMP
        for r in range(R):
            yk, cl = p_extra[o + 3 * R * T + r], p_extra[o + 3 * R * T + R + r]
            for i in range(self.sub, T, self.sub):  # on the knots (weights x sub)
                b = p_extra[o + r * T + i]
                gs = p_extra[o + (R + r) * T + i]
                wt = p_extra[o + (2 * R + r) * T + i]
                # The ramps end AT the s-zone edge (full weight for any overlap, as the
                # indicator r5) and start one ramp length before it: a small overlap is
                # never cheap, the optimum keeps a margin instead.
                lon = ca.fmin(1.0, ca.fmax(0.0, gs * (F[i][0] - b) + ramp_x) / ramp_x)
                dy = ca.sqrt((F[i][1] - yk) ** 2 + 1e-4)
                lat = ca.fmin(1.0, ca.fmax(0.0, cl - dy + ramp_y) / ramp_y)
                res.append(wt * lon * lat)
        return res

    def gap_parameters(self, obs: Observation, plan: Plan, probs) -> np.ndarray:
        """Values of the extra parameters for the reference ``plan`` (see the class)."""
        cfg, T, R = self.cfg, self.n_fine, self.max_rows
        g, w = cfg.geometry, cfg.reward
        m = len(obs.interacting)
        out = np.zeros(1 + 3 * R * T + 2 * R)
        out[0] = np.sqrt(max(m, 1))
        if m == 0:
            return out
        B, G, W = (out[1 + q * R * T:1 + (q + 1) * R * T].reshape(R, T) for q in range(3))
        YK = out[1 + 3 * R * T:1 + 3 * R * T + R]
        CL = out[1 + 3 * R * T + R:]
        tr = plan.trajectory
        xr, psir = np.asarray(tr["x"]), np.asarray(tr["psi"])
        sh = g.s_half
        ex = sh[0] * np.abs(np.cos(psir)) + sh[1] * np.abs(np.sin(psir))
        ey = sh[0] * np.abs(np.sin(psir)) + sh[1] * np.abs(np.cos(psir))
        s_oth = fill_half_sizes(obs.boxes("interacting", g.s_margin), g.s_half)
        fp = fine_predictions(plan.diagnostics.predictions, cfg, T)[..., 0]  # (m, 2, T)
        tw = self._time_weights()
        # Spread over the knots (a gradient everywhere) and, at the control samples where
        # eq. (22) `eq:opt_expect_reward` reads r5, topped up to its full weight lambda^(tau-1).
        wt = tw * self.sub
        ctrl = np.arange(cfg.library.substeps, T, cfg.library.substeps)
        wt[ctrl] = np.maximum(wt[ctrl], tw[ctrl] * cfg.library.dT / self.dt)
        for k in range(min(m, R // 2)):
            reach = ex + s_oth[k, 0]
            for role in range(2):
                r = 2 * k + role
                xo = fp[k, role]
                ahead = xo > xr  # the vehicle is ahead on the reference: stay behind it
                G[r] = np.where(ahead, 1.0, -1.0)
                B[r] = np.where(ahead, xo - reach, xo + reach)
                W[r] = np.sqrt(probs[k, role] * w.w_szone * wt)
                YK[r] = obs.interacting[k, 1]
                CL[r] = float(np.max(ey)) + s_oth[k, 1]
        G[:, 0] = W[:, 0] = 0.0
        return out

    def prepare(self, obs: Observation, plan: Plan):
        prob = super().prepare(obs, plan)
        prob.p[self.p_extra_start:] = self.gap_parameters(obs, plan, prob.probs)
        if (plan.diagnostics.info or {}).get("outcome") == STAY:
            self._keep_in_lane(prob)
        return prob

    def _keep_in_lane(self, prob) -> None:
        """A "stay" outcome keeps its c-zone below the lane marking: the upper lateral
        path row at most ``merge_boundary_y - buffer_lat``, relaxed to the reference's
        own extent where that is higher (a reference still settling from an offset).
        The own reward's r3 pulls towards the target lane; without this bound a stay
        plan crept along the marking (y = 0.3-1.2 m for seconds, its c-zone in the
        target lane) and left the ego where no library candidate was feasible (dense_slow
        seed 0, episodes 201 and 249: collisions after a sampled fallback)."""
        pi = self.path_idx
        ref = prob.ref[pi]
        _, eyr = _extents(ref[:, 3], self.cfg.geometry.c_half)
        cap = np.maximum(self.road.merge_boundary_y - self.rc.buffer_lat, ref[:, 1] + eyr)
        if not self.stay_creep:  # no higher than the reference's own c-zone
            cap = ref[:, 1] + eyr
        rows = self.n_dyn + self.n_rate + _N_PATH_ROWS * np.arange(len(pi)) + 2
        prob.ubg[rows] = np.minimum(prob.ubg[rows], cap)


def merge_gap(ego_ctrl: np.ndarray, preds: np.ndarray, beliefs: np.ndarray,
              boundary_y: float) -> np.ndarray:
    """Outcome label of each candidate: ``(K,)`` ints.

    ``ego_ctrl``: ``(K, N+1, 8)`` planning states at the control samples; ``preds``:
    ``(m, 2, K, N+1, 2)`` [x, v] under each role; ``beliefs`` ``(m, 2)``. The label is
    the number of interacting vehicles whose expected position sum_l P_k(l) x_k(l) is
    ahead of the ego at the first control sample where the ego's centre is past the
    merge boundary (0 = in front of all of them), or :data:`STAY`.
    """
    y = ego_ctrl[..., 1]
    crossed = y >= boundary_y
    any_cross = crossed.any(axis=1)
    tau = np.argmax(crossed, axis=1)
    K = ego_ctrl.shape[0]
    if preds.shape[0] == 0:
        return np.where(any_cross, 0, STAY)
    xo = np.einsum("kr,krit->kit", beliefs, preds[..., 0])  # (m, K, N+1)
    x_other = xo[:, np.arange(K), tau]  # (m, K)
    x_ego = ego_ctrl[np.arange(K), tau, 0]
    n_ahead = (x_other > x_ego[None]).sum(axis=0)
    return np.where(any_cross, n_ahead, STAY)


def _keeps_room(d) -> np.ndarray:
    """``(K,)``: which candidates of the sampled step with diagnostics ``d`` keep the merge
    room (``Diagnostics.info["keeps_room"]``; all of them when the step does not say)."""
    room = (d.info or {}).get("keeps_room")
    return np.ones(len(d.feasible), bool) if room is None else np.asarray(room, bool)


class GapReference(NamedTuple):
    """The reference of one outcome (:meth:`OptimisedLFGC.gap_references`)."""

    gap: int  # the outcome label (merge_gap)
    index: int  # its library candidate
    objective: float  # the sampled objective of that candidate
    predictions: np.ndarray  # (m, 2, N+1, 2) the responses predicted to it
    keeps_room: bool  # the candidate keeps the merge room
    ready: bool = True  # it ends the horizon ready to merge (terminal condition)


@dataclass
class PlanScore:
    """The sampled controller's verdict on one plan (see :meth:`OptimisedLFGC.score_plan`)."""

    objective: float
    safety_probability: float
    road_safe: bool
    env_safe: bool
    safe: bool
    predictions: np.ndarray  # (m, 2, N+1, 2)
    keeps_room: bool = True  # the merge room kept (ControllerConfig.merge_room)
    ready: bool = True  # ends the horizon ready to merge (ControllerConfig.terminal_*)


class OptimisedLFGC:
    """The gap-choosing optimised MPC (see the module docstring); variant ``"optimised"``.

    ``step(obs)`` returns the applied :class:`Plan`; its ``diagnostics`` are the sampled
    step's with the applied candidate's ``chosen`` / ``lateral_plan`` / ``predictions``
    and ``info["optimised"]`` = {``gap``, ``sampled_gap``, ``fallback``, ``reason``,
    ``gaps`` (per solved outcome: gap, reference, status, fallback/reject reason,
    objective, solve time), ``sampled_objective``, ``objective``}.
    """

    name = "optimised"

    def __init__(self, sampled: SampledLFGC, opt_cfg: OptimisedConfig | None = None):
        self.sampled = sampled
        self.cfg = sampled.cfg
        self.road = sampled.road
        self.ocfg = opt_cfg or OptimisedConfig()
        self.nlp = GapNLP(self.cfg, self.road, solver=self.ocfg.solver,
                          refine_cfg=self.ocfg.refine_cfg, max_vehicles=self.ocfg.max_vehicles)
        self.nlp.stay_creep = self.ocfg.stay_creep
        self.fallbacks = FallbackCounter()
        self._memory = None
        self.last_info: dict = {}

    @property
    def policy(self):
        return self.sampled.policy

    def reset(self) -> None:
        self.sampled.reset()
        self.nlp.reset()
        self._memory = None
        self.fallbacks.clear()
        self.last_info = {}

    def fallback_stats(self) -> dict:
        """Steps at which the sampled plan was applied, by reason (this episode)."""
        return self.fallbacks.as_dict()

    # --------------------------------------------------------------- scoring
    def score_plan(self, obs: Observation, beliefs: np.ndarray, plan_states: np.ndarray,
                   psi: np.ndarray, v: np.ndarray) -> PlanScore:
        """Eq. (22) `eq:opt_expect_reward` objective and S_safe of one fine-grid plan, by the
        sampled controller.

        ``plan_states`` ``(T, 8)``, yaw ``psi`` and speed ``v`` ``(T,)`` on the fine grid.
        The interacting vehicles' responses to this plan are predicted by the policy
        (:meth:`SampledLFGC.predict_interacting`); reward and safety are the sampled
        controller's (``own_step_reward``, ``_interacting_safety``,
        ``_environment_safety``, the road and heading tests of its step), on the control
        samples and (with ``fine_safety_check``) the fine grid.
        """
        s, cfg = self.sampled, self.cfg
        lib_cfg = cfg.library
        sub = lib_cfg.substeps
        ps, psi, v = np.asarray(plan_states), np.asarray(psi), np.asarray(v)
        times = np.arange(lib_cfg.N + 1) * lib_cfg.dT
        fine = None
        if cfg.controller.fine_safety_check:
            fine = (ps[None, 1:, 0], ps[None, 1:, 1], psi[None, 1:], v[None, 1:],
                    np.arange(1, len(ps)) * lib_cfg.dt_fine)
        t = s.score_candidates(obs, beliefs, ps[None, ::sub], psi[None, ::sub],
                               v[None, ::sub], times, fine)
        road_safe = bool(t["edges_ok"][0] and t["barrier_clear"][0]
                         and t["overshoot"][0] <= 0.0)
        room = t["keeps_room"]
        return PlanScore(objective=float(t["objective"][0]),
                         safety_probability=float(t["safety_prob"][0]), road_safe=road_safe,
                         env_safe=bool(t["env_safe"][0]), safe=bool(t["feasible"][0]),
                         predictions=t["preds"][:, :, 0],
                         keeps_room=True if room is None else bool(room[0]),
                         ready=True if t["ready"] is None else bool(t["ready"][0]))

    def sampled_merges(self, plan: Plan) -> bool:
        """Whether the sampled ``plan`` merges within the horizon: its centre crosses the
        merge boundary at a control sample (the test of :func:`merge_gap`, whose label
        is then not :data:`STAY`)."""
        sub = self.cfg.library.substeps
        y = np.asarray(plan.plan_states)[::sub, 1]
        return bool(np.any(y >= self.road.merge_boundary_y))

    def competition_margin(self, plan: Plan, gap: int) -> float:
        """The margin (units of eq. (22) `eq:opt_expect_reward`) by which the sampled
        ``plan`` must out-score the best NLP plan, of outcome ``gap``, to be applied
        instead: ``OptimisedConfig.max_loss``, or 0 for a :data:`STAY` plan against a
        sampled plan that merges (``OptimisedConfig.merge_over_stay``)."""
        if self.ocfg.merge_over_stay and gap == STAY and self.sampled_merges(plan):
            return 0.0
        return float(self.ocfg.max_loss)

    def handover_can_stop(self, plan_states) -> bool:
        """Whether the state a plan hands over at the next control sample leaves the
        sampled controller (the fallback of the next step) a drivable stop in its lane:
        the emergency stop in the lane (lane keeping, ``emergency_decel`` held) from that
        state keeps |psi| <= ``psi_max`` and the course bound between the 0.1 s samples,
        the motion test of :meth:`SampledLFGC.score_candidates`. Not tested during a lane
        change or once merged. Why: an NLP plan handed over 3.4 m/s with 0.1 m/s of
        lateral velocity 7 m before the end; from there every library and emergency stop
        in the lane turned the yaw past ``psi_max`` (a lateral quintic followed while
        braking to a stop), the fallback ranked them undrivable and drove on into the
        barrier (dense_slow seed 0, episode 346)."""
        lib_cfg = self.cfg.library
        st = np.asarray(plan_states[lib_cfg.substeps], dtype=float)
        if st[LC_ELAPSED] >= 0 or ego_merged(st, self.road):
            return True
        lib = self.sampled.emergency_stop(st)
        x, y, psi = lib.x[0, :1], lib.y[0, :1], lib.heading[0, 0]  # slot 0: in the lane
        return bool(np.all(np.abs(psi) <= lib_cfg.psi_max)
                    and course_within_bound(x[:, 1:], y[:, 1:], x[:, :1], y[:, :1],
                                            lib_cfg.psi_max)[0])

    # ------------------------------------------------------------- outcomes
    def gap_references(self, obs: Observation, plan: Plan, beliefs: np.ndarray):
        """``(fine library, [GapReference])``: the best chance-feasible library candidate
        of every outcome, best first. The merge room is a preference as in the sampled
        step: within an outcome a candidate that keeps it beats one that does not
        (``Diagnostics.info["keeps_room"]``), then (``OptimisedConfig.ready_references``)
        one that ends ready to merge; outcomes are ranked by those flags, then by the
        objective."""
        lib_cfg = self.cfg.library
        d = plan.diagnostics
        fine = build_ego_library(obs.ego, lib_cfg, self.road, dt=lib_cfg.dt_fine)
        lib = fine.precompute("heading", "speed").subsample(lib_cfg.substeps)
        feas = np.flatnonzero(np.asarray(d.feasible) & np.isfinite(d.objective))
        if len(feas) == 0:
            return fine, []
        if not self.cfg.controller.abort_from_target_lane:
            # the sampled step's preference (SampledLFGC._choosable): an abort that begins
            # with the footprint in the target lane only as the last resort
            late = self.sampled.late_aborts(obs.ego, lib)[feas]
            if not late.all():
                feas = feas[~late]
        ego_ctrl = lib.plan_states()[0, feas]
        y_pred = self.sampled.interacting_lateral(obs)[0][:, ::lib_cfg.substeps]
        preds = self.sampled.predict_interacting(ego_ctrl, obs.interacting, y_pred)
        gaps = merge_gap(ego_ctrl, preds, beliefs, self.road.merge_boundary_y)
        room = _keeps_room(d)
        ready = self.candidates_ready(obs, beliefs, ego_ctrl, preds, y_pred[:, -1])
        best: dict = {}
        for j, (idx, gap) in enumerate(zip(feas, gaps)):
            ref = GapReference(int(gap), int(idx), float(d.objective[idx]), preds[:, :, j],
                               bool(room[idx]), bool(ready[j]))
            if gap not in best or ((ref.keeps_room, ref.ready, ref.objective)
                                   > (best[gap].keeps_room, best[gap].ready,
                                      best[gap].objective)):
                best[gap] = ref
        refs = sorted(best.values(), key=lambda r: (not r.keeps_room, not r.ready,
                                                    -r.objective))
        return fine, refs

    def candidates_ready(self, obs: Observation, beliefs: np.ndarray, ego_ctrl: np.ndarray,
                         preds: np.ndarray, y_end: np.ndarray) -> np.ndarray:
        """``(K,)``: which candidates ``ego_ctrl`` ``(K, N+1, 8)`` (the responses ``preds``
        predicted to them, the interacting vehicles' lateral positions ``y_end`` at
        t = N dT) end the horizon ready to merge, the sampled step's terminal condition
        (:func:`~lfgc_opt.controller.lane_change_completable`); all of them with
        ``OptimisedConfig.ready_references`` off or the terminal condition off."""
        cc = self.cfg.controller
        if not (self.ocfg.ready_references and cc.terminal_lane_change):
            return np.ones(len(ego_ctrl), bool)
        return lane_change_completable(ego_ctrl[:, -1], obs, beliefs, preds, y_end,
                                       self.cfg, self.road, waiting=cc.terminal_waiting)

    def _reference_plan(self, fine, idx: int, preds, plan: Plan, names,
                        keeps_room: bool = True, outcome: int | None = None) -> Plan:
        """Library candidate ``idx`` as the NLP's reference plan of ``outcome``
        (``info["outcome"]``; :data:`STAY` keeps the c-zone in the lane,
        :meth:`GapNLP._keep_in_lane`). One that does not keep the merge room is marked
        ``room_relaxed``: the NLP and its verification then hold it to the plain stop
        margin, as the refiner does for such a sampled plan (else every such reference
        failed the verification's stop rule)."""
        traj = fine.take(0, idx)
        ps = np.stack([traj[n] for n in STATE_FIELDS], axis=-1)
        info = {"outcome": outcome}
        if not keeps_room:
            info["room_relaxed"] = True
        diag = replace(plan.diagnostics, chosen=idx, predictions=preds,
                       lateral_plan=names[idx // fine.n_profiles], info=info)
        return Plan(trajectory=traj, plan_states=ps, first_control=np.array(
            [traj["a"][0], traj["delta"][0]]), diagnostics=diag, library=plan.library)

    # ------------------------------------------------------------------ step
    def step(self, obs: Observation) -> Plan:
        t0 = time.perf_counter()
        plan = self.sampled.step(obs)
        t_sampled = time.perf_counter() - t0
        d = plan.diagnostics
        beliefs = np.array([[d.beliefs[v], 1.0 - d.beliefs[v]] for v in obs.interacting_ids]
                           ).reshape(-1, 2)
        info = {"sampled_time": t_sampled, "gaps": [], "fallback": True, "reason": "",
                "gap": None, "sampled_gap": None, "sampled_objective": float(
                    d.objective[d.chosen]) if np.isfinite(d.objective[d.chosen]) else None,
                "objective": None}
        if d.fallback:
            return self._fallback(plan, info, "optimised: sampled plan is a fallback", t0, True)
        fine, refs = self.gap_references(obs, plan, beliefs)
        for gap, idx, *_ in refs:
            if idx == d.chosen:
                info["sampled_gap"] = gap
        names = lateral_plan_names(obs.ego, self.cfg, self.road)
        best = None
        # the outcomes to solve: the best ones by the objective among those that keep the
        # room if any does (the room first, as in the sampled step), then among those the
        # ready ones if any is (OptimisedConfig.ready_references)
        pool = [r for r in refs if r.keeps_room] or refs
        pool = [r for r in pool if r.ready] or pool
        top = max((r.objective for r in pool), default=0.0)
        todo = [r for r in pool[: self.ocfg.max_gaps]
                if r.objective >= top - self.ocfg.objective_margin]
        for gap, idx, obj_ref, preds, room, _ in todo:
            ref_plan = self._reference_plan(fine, idx, preds, plan, names, room, gap)
            self.nlp.restore(self._memory)
            res = self.nlp.refine(obs, ref_plan)
            entry = {"gap": gap, "reference": idx, "reference_objective": obj_ref,
                     "status": res.status, "solve_time": res.solve_time,
                     "iterations": res.iterations, "reason": res.reason, "objective": None}
            info["gaps"].append(entry)
            if res.fallback:
                continue
            st = res.states
            sc = self.score_plan(obs, beliefs, res.plan.plan_states, st[:, 3], st[:, 2])
            entry["objective"] = sc.objective
            if not sc.safe:
                entry["reason"] = (f"unsafe: road {sc.road_safe}, environment {sc.env_safe}, "
                                   f"safety probability {sc.safety_probability:.3f}")
                continue
            if best is None or ((sc.keeps_room, sc.ready, sc.objective)
                                > (best[0].keeps_room, best[0].ready, best[0].objective)):
                best = (sc, gap, res, self.nlp.snapshot())
        if best is None:
            reasons = [fallback_reason_key(e["reason"]) for e in info["gaps"]]
            return self._fallback(plan, info, f"optimised: {(reasons or ['no outcome'])[0]}",
                                  t0, False)
        # The sampled plan competes on the same terms (the room first, then eq. (22)
        # `eq:opt_expect_reward`), within OptimisedConfig.max_loss. Without it, a "stay"
        # plan creeping along the marking into the s-zones (objective -157 against the
        # sampled -44) was applied because it was the only solved outcome, and the ego
        # ended beside the target-lane traffic where no candidate was feasible
        # (dense_slow seed 0, episode 606: a barrier strike after two sampled fallbacks).
        # With the terminal condition (OptimisedConfig.terminal) a sampled plan that ends
        # ready to merge also beats an NLP plan that does not.
        # The margin max_loss is for the smoothness of a plan, not for trading a merge for
        # a stay (OptimisedConfig.merge_over_stay): a stay plan gets none against a
        # sampled plan that merges.
        if self.ocfg.max_loss is not None:
            sampled_room = bool(_keeps_room(d)[d.chosen])
            sampled_ready = bool(d.info.get("ready", True))
            loss = float(d.objective[d.chosen]) - best[0].objective
            margin = self.competition_margin(plan, best[1])
            info["margin"] = margin
            if ((sampled_room and not best[0].keeps_room) or loss > margin
                    or (sampled_ready and not best[0].ready)):
                return self._fallback(plan, info, "optimised: sampled plan scores higher",
                                      t0, False)
        sc, gap, res, snap = best
        if not self.handover_can_stop(res.plan.plan_states):
            return self._fallback(plan, info, "optimised: no drivable stop after the handover",
                                  t0, False)
        self._memory = snap
        for k, vid in enumerate(obs.interacting_ids):  # the belief update reads these
            self.sampled._pending[vid] = sc.predictions[k, :, 1, :]
        out = res.plan
        diag = replace(out.diagnostics, predictions=sc.predictions,
                       info=dict(out.diagnostics.info))
        info.update(fallback=False, gap=gap, objective=sc.objective)
        diag.info["optimised"] = info
        diag.compute_time = time.perf_counter() - t0
        self.last_info = info
        self.fallbacks.count(False, "", False)
        return replace(out, diagnostics=diag)

    def _fallback(self, plan: Plan, info: dict, reason: str, t0: float,
                  sampled_fallback: bool) -> Plan:
        self.nlp.restore(self._memory)
        self.nlp._remember_sampled(plan)
        self._memory = self.nlp.snapshot()
        info.update(fallback=True, reason=reason)
        d = plan.diagnostics
        d.info["optimised"] = info
        d.compute_time = time.perf_counter() - t0
        self.last_info = info
        self.fallbacks.count(True, reason, sampled_fallback)
        return plan
