"""The sampled Leader-Follower Game Controller: chance-constrained MPC (Sec. IV-B, eq. 20).

At every control step:

1. update each interacting vehicle's role belief from its observed state (eqs. 15-18);
2. build the ego library Gamma^0 (162 trajectories, Sec. II-D);
3. for every candidate, predict each interacting vehicle k under each role l in closed
   loop: the policy's first control re-applied at each predicted step (eqs. 21-22);
   environment vehicles are predicted at constant speed along their lane;
4. score each candidate by the expected discounted reward summed over pairs (eq. 20-21):
   max(m, 1) * own(i) - sum_k sum_l P_k(l) penalty(i, k, l) - sum_env penalty(i, env)
   (for environment vehicles the s-zone term only while in the ego's lane);
5. keep the candidates meeting the chance constraint
   sum_k sum_l P_k(l) 1[pair (i, k, l) stays safe for tau = 1..N] >= m - epsilon (eq. 23),
   that stay on the road and clear of every environment vehicle, and take the best.

Fallback when no candidate is feasible (documented in docs/design.md): take the
candidate that is safest, lexicographically (the largest probability of no collision,
sum_k P_k(no collision) with the environment clear; then on the road; then the
objective), and flag ``diagnostics.fallback``.

With ``ControllerConfig.fine_safety_check`` (default) the collision part of S_safe is
also tested on the 0.1 s grid between control samples.
"""

from __future__ import annotations

import functools
import time
from dataclasses import dataclass, field

import numpy as np

from .config import LFGCConfig
from .dynamics import longitudinal_step
from .estimator import RoleEstimator
from .game import EGO_DIM, PAIR_DIM
from .policies import ExactGamePolicy, Policy
from .reward import discount_weights, overlap_interval, own_step_reward
from .road import MergeRoad
from .trajectories import AX, LANE, LC_ELAPSED, STATE_FIELDS, EgoLibrary, build_ego_library
from .validation import LFGCInputError, require_finite


@dataclass(frozen=True)
class Observation:
    """What the ego perceives at a control step.

    ``ego``: its planning state (8,); ``interacting``: ``(m, 3)`` rows [x, y, v] of the
    interacting vehicles with their ``interacting_ids``; ``environment``: ``(e, 4)`` rows
    [x, y, v, psi] of the other (environment) vehicles. ``interacting_size`` /
    ``environment_size``: optional ``(m, 2)`` / ``(e, 2)`` [length, width] footprints
    (default: the configured footprint); the controller's boxes around each vehicle are
    its footprint plus the configured margins (a truck gets a truck-sized box).
    ``interacting_heading``: optional ``(m,)`` course angle [rad] of each interacting
    vehicle relative to the road's x axis (its lateral velocity is v sin(psi)); default 0,
    i.e. moving along its lane.
    """

    time: float
    ego: np.ndarray
    interacting: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    interacting_ids: tuple = ()
    environment: np.ndarray = field(default_factory=lambda: np.zeros((0, 4)))
    interacting_size: np.ndarray | None = None
    environment_size: np.ndarray | None = None
    interacting_heading: np.ndarray | None = None

    def __post_init__(self):
        ego = require_finite("Observation.ego", self.ego)
        if ego.shape != (EGO_DIM,):
            raise LFGCInputError(f"Observation.ego must have {EGO_DIM} entries, got {ego.shape}")
        inter = require_finite("Observation.interacting", np.reshape(self.interacting, (-1, 3)))
        env = require_finite("Observation.environment", np.reshape(self.environment, (-1, 4)))
        if len(self.interacting_ids) != len(inter):
            raise LFGCInputError(
                f"Observation has {len(inter)} interacting vehicles but "
                f"{len(self.interacting_ids)} ids"
            )
        object.__setattr__(self, "ego", ego)
        object.__setattr__(self, "interacting", inter)
        object.__setattr__(self, "environment", env)
        for name, n in (("interacting_size", len(inter)), ("environment_size", len(env))):
            size = getattr(self, name)
            if size is None:
                continue
            size = require_finite(f"Observation.{name}", np.reshape(size, (-1, 2)))
            if len(size) != n or np.any(size <= 0):
                raise LFGCInputError(
                    f"Observation.{name} must hold {n} positive [length, width] rows, "
                    f"got {size.tolist()}"
                )
            object.__setattr__(self, name, size)
        heading = self.interacting_heading
        if heading is None:
            heading = np.zeros(len(inter))
        heading = require_finite("Observation.interacting_heading",
                                 np.asarray(heading, dtype=float))
        if heading.shape != (len(inter),):
            raise LFGCInputError(
                f"Observation.interacting_heading must hold {len(inter)} angles (one per "
                f"interacting vehicle), got shape {heading.shape}"
            )
        object.__setattr__(self, "interacting_heading", heading)

    def boxes(self, which: str, margin) -> np.ndarray:
        """Half sizes ``(n, 2)`` of footprint + ``margin`` for 'interacting'/'environment';
        NaN rows mean "use the configured footprint" and are filled by the caller."""
        n = len(getattr(self, which))
        size = getattr(self, f"{which}_size")
        if size is None:
            return np.full((n, 2), np.nan)
        return 0.5 * (size + np.asarray(margin))


@dataclass
class Diagnostics:
    """What the controller decided and why (one control step)."""

    time: float
    chosen: int
    lateral_plan: str
    beliefs: dict  # vehicle id -> P(leader) after this step's update
    objective: np.ndarray  # (K,) expected discounted reward, -inf if padded
    safety_probability: np.ndarray  # (K,) sum_k P_k(safe)
    feasible: np.ndarray  # (K,) bool
    fallback: bool
    predictions: np.ndarray  # (m, 2, N+1, 2): [x, v] of each vehicle under each role
    compute_time: float  # s, wall time of the step
    n_interacting: int = 0
    info: dict = field(default_factory=dict)


@dataclass
class Plan:
    """The chosen ego trajectory on the fine grid and the diagnostics."""

    trajectory: dict  # 1-D arrays: t, x, y, vx, vy, ax, ay, v, psi, a, delta, ...
    plan_states: np.ndarray  # (T_fine, 8) ego planning states along the plan
    first_control: np.ndarray  # [a, delta_f] at t = 0
    diagnostics: Diagnostics
    library: EgoLibrary | None = None  # the control-period library it was chosen from


def lateral_plan_names(ego_state, cfg: LFGCConfig, road: MergeRoad) -> list[str]:
    """Names of the lateral slots of the library built from ``ego_state``."""
    N = cfg.library.N
    if ego_state[LC_ELAPSED] >= 0:
        return ["continue"] + [f"abort@{t}" for t in range(N)] + ["-"]
    if round(ego_state[LANE]) == road.target_lane:
        return ["keep"] + ["-"] * (N + 1)
    return ["keep"] + [f"change@{t}" for t in range(N)] + ["nudge"]


class SampledLFGC:
    """The paper's controller: pick the best of the sampled ego trajectories (eq. 20).

    ``policy`` predicts the interacting vehicles (default: the exact game; the learned
    networks of :mod:`lfgc_opt.learned` are the fast alternative).
    """

    name = "sampled"

    def __init__(self, cfg: LFGCConfig | None = None, road: MergeRoad | None = None,
                 policy: Policy | None = None):
        self.cfg = cfg or LFGCConfig()
        self.road = road or MergeRoad()
        self.policy = policy or ExactGamePolicy(self.cfg, self.road)
        self.estimators: dict = {}
        self._pending: dict = {}  # vehicle id -> (2, 2) role-conditioned [x, v] predictions
        self._last_time: float | None = None

    def reset(self) -> None:
        self.estimators.clear()
        self._pending.clear()
        self._last_time = None

    # ------------------------------------------------------------------ beliefs
    def _update_beliefs(self, obs: Observation) -> np.ndarray:
        """Eqs. (15)-(18). The role-conditioned predictions are for one control period
        after the previous step; if this observation is not one period later (a skipped
        or irregular call), the stale predictions are dropped instead of compared."""
        ids = list(obs.interacting_ids)
        if self._last_time is not None and abs(obs.time - self._last_time
                                               - self.cfg.library.dT) > 1e-6:
            self._pending.clear()
        self._last_time = obs.time
        for vid in [v for v in self.estimators if v not in ids]:
            del self.estimators[vid]
            self._pending.pop(vid, None)
        beliefs = np.zeros((len(ids), 2))
        for k, vid in enumerate(ids):
            est = self.estimators.get(vid)
            if est is None:
                est = self.estimators[vid] = RoleEstimator(self.cfg.estimator)
            elif vid in self._pending:
                est.predict(self._pending[vid])
                est.update(obs.interacting[k, [0, 2]])
            beliefs[k] = est.mu
        self._pending.clear()
        return beliefs

    # -------------------------------------------------------------- predictions
    def predict_interacting(self, ego_states: np.ndarray, others: np.ndarray) -> np.ndarray:
        """Closed-loop predictions under each role.

        ``ego_states``: ``(K, N+1, 8)`` candidate plans at the control samples;
        ``others``: ``(m, 3)``. Returns ``(m, 2, K, N+1, 2)`` predicted [x, v].

        Vehicle k's predicted state at step tau depends on the ego plan only through its
        history up to tau - 1, and the candidates share histories (all start at the
        current state; the 162 candidates have 2, 12, 45, 162 distinct histories at
        tau = 0..3 with the defaults). The policy is therefore asked once per distinct history
        (exact, see :func:`_history_classes`) and for both roles in one call.
        """
        lib = self.cfg.library
        K, m, N = ego_states.shape[0], others.shape[0], lib.N
        out = np.zeros((m, 2, K, N + 1, 2))
        if m == 0 or K == 0:
            return out
        classes = _history_classes(ego_states, N, self.policy.uses_ego_ax)
        # Per role and vehicle, the state of each history class at the current tau.
        x = np.broadcast_to(others[None, :, None, 0], (2, m, 1)).copy()
        v = np.broadcast_to(others[None, :, None, 2], (2, m, 1)).copy()
        y = others[:, 1]
        inv_prev = np.zeros(K, dtype=np.intp)  # the single "empty history" class
        out[:, :, :, 0, 0] = others[:, None, None, 0]
        out[:, :, :, 0, 1] = others[:, None, None, 2]
        for tau in range(N):
            first, inv = classes[tau]
            parent = inv_prev[first]  # class at tau - 1 of each class at tau
            x, v = x[:, :, parent], v[:, :, parent]
            C = len(first)
            pair = np.empty((2, m, C, PAIR_DIM))
            pair[..., :EGO_DIM] = ego_states[first, tau]
            pair[..., EGO_DIM] = x
            pair[..., EGO_DIM + 1] = y[None, :, None]
            pair[..., EGO_DIM + 2] = v
            acc_l, acc_f = self.policy.first_controls(pair[0].reshape(-1, PAIR_DIM),
                                                      pair[1].reshape(-1, PAIR_DIM))
            acc = np.stack([acc_l, acc_f]).reshape(2, m, C)
            x, v = longitudinal_step(x, v, acc, lib.dT, *lib.highway_v_limits)
            # (2, m, C) -> (m, 2, K): every candidate reads its class.
            out[:, :, :, tau + 1, 0] = x[:, :, inv].transpose(1, 0, 2)
            out[:, :, :, tau + 1, 1] = v[:, :, inv].transpose(1, 0, 2)
            inv_prev = inv
        return out

    # --------------------------------------------------------------------- step
    def step(self, obs: Observation) -> Plan:
        t0 = time.perf_counter()
        cfg, lib_cfg, road = self.cfg, self.cfg.library, self.road
        g, w = cfg.geometry, cfg.reward
        beliefs = self._update_beliefs(obs)
        m = len(obs.interacting)
        N, sub = lib_cfg.N, lib_cfg.substeps

        # Score on the control-period samples. With the fine safety check the library is
        # built once on the 0.1 s grid and read at the control samples; without it only
        # the chosen plan is resampled finely.
        fine = None
        if cfg.controller.fine_safety_check:
            fine = build_ego_library(obs.ego, lib_cfg, road, dt=lib_cfg.dt_fine)
            lib = fine.precompute("heading", "speed").subsample(sub)
        else:
            lib = build_ego_library(obs.ego, lib_cfg, road)
        valid = lib.valid[0]
        K = valid.shape[0]
        # Work on the valid candidates only (padded slots are copies; after the merge
        # only 27 of 162 remain); map back to the K slots for the diagnostics.
        vi = np.flatnonzero(valid)
        rows = slice(None) if len(vi) == K else vi
        after = slice(1, None)
        ex, ey = lib.x[0, rows, after], lib.y[0, rows, after]
        epsi, ev = lib.heading[0, rows, after], lib.speed[0, rows, after]
        lam = discount_weights(w, N)

        hl, hw = g.c_half
        on_road = road.box_on_road(ex, ey, epsi, hl, hw)
        own = own_step_reward(ex, ey, ev, epsi, cfg, road, w.ego_desired_speed, on_road=on_road)
        objective = max(m, 1) * (own @ lam)
        # S_safe's road part, plus kinematic feasibility (no sideways driving at low speed).
        # The heading bound includes t = 0: the plan's initial heading depends on its first
        # command through the path curvature.
        road_safe = on_road.all(axis=1) & (
            np.abs(lib.heading[0, rows]) <= lib_cfg.psi_max).all(axis=1)
        if fine is not None:
            fx, fy = fine.x[0, rows, 1:], fine.y[0, rows, 1:]
            fpsi = fine.heading[0, rows, 1:]
            road_safe &= (np.abs(fpsi) <= lib_cfg.psi_max).all(axis=1)
            # The road part of S_safe on the fine grid too where a corner can be cut between
            # control samples: a merge-start marker, or the lane end within reach (elsewhere
            # the lateral road edges are checked on the control samples, as before).
            if (road.merge_start_x is not None
                    or fx.max() + np.hypot(hl, hw) > road.accel_lane_end):
                cand = np.flatnonzero(road_safe)  # only those still in question
                ok = road.box_on_road(fx[cand], fy[cand], fpsi[cand], hl, hw).all(axis=1)
                road_safe[cand[~ok]] = False

        ego_ctrl = lib.plan_states()[0, rows]  # (Kv, N+1, 8)
        preds = self.predict_interacting(ego_ctrl, obs.interacting)  # (m, 2, Kv, N+1, 2)
        fine_poses = None if fine is None else (fx, fy, fpsi)
        # pair_safe = sum_k sum_l P_k(l) 1[no collision]; the chance constraint's sum also
        # needs the road part of S_safe, which does not depend on k or l.
        pair_safe, pen = self._interacting_safety(obs, beliefs, preds, ex, ey, epsi,
                                                  fine_poses)
        safety_prob = pair_safe * road_safe
        objective -= pen
        env_safe, env_pen = self._environment_safety(
            obs, ex, ey, epsi, lib.times[after],
            None if fine is None else (fx, fy, fpsi, fine.times[1:]))
        objective -= env_pen

        eps = cfg.controller.epsilon
        feasible_v = road_safe & env_safe & (safety_prob >= m - eps - 1e-12)
        fallback = not feasible_v.any()
        if fallback:
            # Collision risk first (w_collision > w_offroad): stopping at the lane end beats
            # merging into an occupied slot; then staying on the road; then the objective.
            order = np.lexsort((objective, road_safe & env_safe, pair_safe * env_safe))
            cv = int(order[-1])
        else:
            cv = int(np.argmax(np.where(feasible_v, objective, -np.inf)))
        chosen = int(vi[cv])

        # Role-conditioned one-step predictions of the chosen plan feed the next update.
        for k, vid in enumerate(obs.interacting_ids):
            self._pending[vid] = preds[k, :, cv, 1, :]
        n_prof = lib.n_profiles
        if fine is None:  # resample only the chosen trajectory
            fine_one = build_ego_library(obs.ego, lib_cfg, road, dt=lib_cfg.dt_fine,
                                         profile=chosen % n_prof)
            traj = fine_one.take(0, chosen // n_prof)
            plan_states = fine_one.plan_states()[0, chosen // n_prof]
        else:
            traj = fine.take(0, chosen)
            plan_states = np.stack([traj[name] for name in STATE_FIELDS], axis=-1)
        names = lateral_plan_names(obs.ego, cfg, road)
        diag = Diagnostics(
            time=obs.time,
            chosen=chosen,
            lateral_plan=names[chosen // n_prof],
            beliefs={vid: float(beliefs[k, 0]) for k, vid in enumerate(obs.interacting_ids)},
            objective=_scatter(vi, objective, K, -np.inf),
            safety_probability=_scatter(vi, safety_prob, K, 0.0),
            feasible=_scatter(vi, feasible_v, K, False),
            fallback=fallback,
            predictions=preds[:, :, cv],
            compute_time=0.0,
            n_interacting=m,
        )
        first = np.array([traj["a"][0], traj["delta"][0]])
        diag.compute_time = time.perf_counter() - t0
        return Plan(trajectory=traj, plan_states=plan_states, first_control=first,
                    diagnostics=diag, library=lib)

    def _interacting_safety(self, obs, beliefs, preds, ex, ey, epsi, fine):
        """Eq. (21)-(23) terms of the interacting vehicles for the candidates ``(Kv, N)``.

        Returns ``pair_safe`` = sum_k sum_l P_k(l) 1[the c-zones never overlap] and the
        expected discounted penalty sum_k sum_l P_k(l) sum_tau lambda^tau (w1 r1 + w5 r5).
        ``fine``: ``(fx, fy, fpsi)`` on the 0.1 s grid (collisions also tested there) or
        None.
        """
        cfg = self.cfg
        g, w, lib_cfg = cfg.geometry, cfg.reward, cfg.library
        m, Kv = preds.shape[0], ex.shape[0]
        if m == 0:
            return np.zeros(Kv), np.zeros(Kv)
        lam = discount_weights(w, lib_cfg.N)
        sub = lib_cfg.substeps
        c_oth = _fill(obs.boxes("interacting", g.c_margin), g.c_half)
        s_oth = _fill(obs.boxes("interacting", g.s_margin), g.s_half)
        # One overlap_interval call per vehicle box gives the c-zone intervals (on the fine
        # grid if checked there, whose every sub-th sample is a control sample) and the
        # s-zone intervals (control samples): the samples are laid side by side with
        # per-column box sizes.
        N = lib_cfg.N
        nc = N if fine is None else fine[0].shape[1]
        ys = np.concatenate([ey if fine is None else fine[1], ey], axis=1)
        psis = np.concatenate([epsi if fine is None else fine[2], epsi], axis=1)
        is_c = np.arange(nc + N) < nc
        half_self = tuple(np.where(is_c, hc, hs) for hc, hs in zip(g.c_half, g.s_half))
        # The intervals depend on vehicle k only through its lateral position and boxes:
        # computed once per distinct key (the target-lane vehicles usually share one).
        keys = [tuple(row) for row in np.column_stack([obs.interacting[:, 1], c_oth, s_oth])]
        index = {key: i for i, key in enumerate(dict.fromkeys(keys))}
        which = np.array([index[key] for key in keys])
        lo, hi = (np.empty((len(index), Kv, nc + N)) for _ in range(2))
        for key, u in index.items():
            yk, c_box, s_box = key[0], key[1:3], key[3:5]
            half_other = tuple(np.where(is_c, hc, hs) for hc, hs in zip(c_box, s_box))
            lo[u], hi[u] = overlap_interval(yk - ys, psis, half_self, half_other)
        ctrl = slice(nc - N, nc) if fine is None else slice(sub - 1, nc, sub)
        lo_c, hi_c = lo[:, :, ctrl], hi[:, :, ctrl]
        lo_s, hi_s = lo[:, :, nc:], hi[:, :, nc:]
        if fine is not None:
            fx = fine[0]
            lo_f, hi_f = lo[:, :, :nc], hi[:, :, :nc]
        sel = (which, None)  # (m, 1, Kv, T) against (m, 2, Kv, T)
        dx = preds[:, :, :, 1:, 0] - ex
        coll = (dx > lo_c[sel]) & (dx < hi_c[sel])
        szone = (dx > lo_s[sel]) & (dx < hi_s[sel])
        pen = np.einsum("kr,kri->i", beliefs, (w.w_collision * coll + w.w_szone * szone) @ lam)
        hit = coll.any(axis=-1)
        if fine is not None:
            pxf = _fine_positions(preds[..., 0], preds[..., 1], lib_cfg.dT, sub)
            dxf = pxf[..., 1:] - fx
            hit |= ((dxf > lo_f[sel]) & (dxf < hi_f[sel])).any(axis=-1)
        return np.einsum("kr,kri->i", beliefs, (~hit).astype(float)), pen

    def _environment_safety(self, obs, ex, ey, epsi, times, fine):
        """Environment vehicles (:func:`predict_environment`): (clear of every one on the
        control samples and, with ``fine``, on the 0.1 s grid; discounted penalty)."""
        g, w = self.cfg.geometry, self.cfg.reward
        Kv = ex.shape[0]
        env = obs.environment
        if len(env) == 0:
            return np.ones(Kv, bool), np.zeros(Kv)
        lam = discount_weights(w, self.cfg.library.N)
        c_env = _fill(obs.boxes("environment", g.c_margin), g.c_half)
        s_env = _fill(obs.boxes("environment", g.s_margin), g.s_half)
        # Exact culling: a vehicle whose boxes cannot reach any candidate's boxes at any
        # time of the horizon changes nothing (recorded traffic has dozens of them).
        ego_x, ego_y = (ex, ey) if fine is None else fine[:2]
        t_end = (times if fine is None else fine[3])[-1]
        x_env = predict_environment(env, [0.0, t_end])[0]  # (e, 2), monotone in time
        r_ego = np.hypot(*np.maximum(g.c_half, g.s_half))  # any heading
        hx, hy = np.maximum(c_env, s_env).T
        near = ((x_env.max(axis=1) + hx + r_ego > ego_x.min())
                & (x_env.min(axis=1) - hx - r_ego < ego_x.max())
                & (env[:, 1] + hy + r_ego > ego_y.min())
                & (env[:, 1] - hy - r_ego < ego_y.max()))
        if not near.any():
            return np.ones(Kv, bool), np.zeros(Kv)
        env, c_env, s_env = env[near], c_env[near], s_env[near]
        y_env = env[:, 1, None, None]  # (e, 1, 1): held (eq. 6)

        def overlaps(x, y, psi, t, half_self, half_env):
            px = predict_environment(env, t)[0][:, None, :]  # (e, 1, T)
            lo, hi = overlap_interval(y_env - y, psi, half_self,
                                      (half_env[:, 0, None, None], half_env[:, 1, None, None]))
            dx = px - x
            return (dx > lo) & (dx < hi)

        c = overlaps(ex, ey, epsi, times, g.c_half, c_env)  # (e, Kv, N)
        s = overlaps(ex, ey, epsi, times, g.s_half, s_env)
        # The comfort (s-zone) term counts against vehicles in the lane the ego is in at
        # that sample; vehicles in other lanes constrain only through the hard collision
        # test (a wide truck one lane over must not forbid the target lane).
        lane = self.road.lane_of
        s &= lane(ey)[None] == lane(env[:, 1])[:, None, None]
        pen = ((w.w_collision * c + w.w_szone * s) @ lam).sum(axis=0)
        clear = ~c.any(axis=(0, 2))
        if fine is not None:
            fx, fy, fpsi, ft = fine
            clear &= ~overlaps(fx, fy, fpsi, ft, g.c_half, c_env).any(axis=(0, 2))
        return clear, pen


def predict_environment(env: np.ndarray, times) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Environment vehicles ``(e, 4)`` rows [x, y, v, psi] predicted at ``times`` ``(T,)``:
    constant speed along their lane -- eq. (6) with zero acceleration, the highway
    vehicles' model (psi = 0, lateral position held), moving at the observed
    longitudinal velocity v cos(psi). Returns x, y, psi, each ``(e, T)``.

    Extrapolating the observed heading instead turns heading noise in recorded traffic
    (+-0.02 rad) into lateral drifts of ~0.3 m over a 4 s horizon (docs/us101.md).
    """
    env = np.reshape(env, (-1, 4))
    t = np.asarray(times, dtype=float)
    x = env[:, :1] + (env[:, 2] * np.cos(env[:, 3]))[:, None] * t
    y = np.broadcast_to(env[:, 1:2], x.shape)
    return x, y, np.zeros_like(x)


def _fine_positions(x, v, dT: float, sub: int) -> np.ndarray:
    """Control-sample predictions ``x, v (..., N+1)`` -> positions on the fine grid
    ``(..., N*sub+1)``, each step at its constant acceleration (v_{t+1} - v_t) / dT."""
    a = np.diff(v, axis=-1) / dT
    s = np.arange(sub) * (dT / sub)
    xf = x[..., :-1, None] + v[..., :-1, None] * s + 0.5 * a[..., None] * s**2
    return np.concatenate([xf.reshape(*xf.shape[:-2], -1), x[..., -1:]], axis=-1)


def _scatter(index, values, size: int, fill) -> np.ndarray:
    """Values of the valid candidates ``index`` written into a ``size`` array of ``fill``."""
    out = np.full(size, fill, dtype=np.asarray(values).dtype)
    out[index] = values
    return out


def _history_classes(ego_states: np.ndarray, n_steps: int, use_ax: bool):
    """For tau = 0..n_steps-1, the candidates grouped by their history ego_states[:, :tau+1]
    (the ego's ``AX`` entries ignored unless ``use_ax``): ``(first, inverse)`` with
    ``first`` the index of one member per class and ``inverse`` each candidate's class.

    A random projection of the cumulated history groups the rows; the grouping is then
    verified exactly, and a projection collision falls back to ``np.unique`` on the rows.
    """
    K = ego_states.shape[0]
    h = ego_states[:, :n_steps]
    if not use_ax:
        h = h.copy()
        h[..., AX] = 0.0
    proj = np.einsum("ktd,td->kt", h, _hash_weights(*h.shape[1:])).cumsum(axis=1)
    out = []
    for tau in range(n_steps):
        _, first, inverse = np.unique(proj[:, tau], return_index=True, return_inverse=True)
        inverse = inverse.reshape(-1)
        hist = h[:, : tau + 1]
        if not np.array_equal(hist[first][inverse], hist):  # collision: exact fallback
            _, first, inverse = np.unique(hist.reshape(K, -1), axis=0, return_index=True,
                                          return_inverse=True)
            inverse = inverse.reshape(-1)
        out.append((first, inverse))
    return out


@functools.lru_cache(maxsize=8)
def _hash_weights(n_steps: int, dim: int) -> np.ndarray:
    return np.random.default_rng(20240531).standard_normal((n_steps, dim))


def _fill(halves: np.ndarray, default) -> np.ndarray:
    """Replace NaN rows of per-vehicle half sizes by the configured default."""
    return np.where(np.isnan(halves), np.asarray(default, dtype=float), halves)
