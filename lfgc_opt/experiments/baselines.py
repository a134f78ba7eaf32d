"""Baseline controllers beside the LFGC, for ablations and campaigns.

Every controller here has the simulator's controller interface: ``step(obs) -> Plan``,
``reset()``, ``name`` and ``cfg`` (:func:`lfgc_opt.sim.simulator.run_episode`).

Built by name with :func:`lfgc_opt.registry.make_controller` (the paper's controller
itself is ``"sampled"``, old alias ``"lfgc"``):

- ``"cv-prediction"``: no interaction awareness -- the same MPC, but the interacting
  vehicles are predicted at constant speed under both roles
  (:class:`ConstantVelocityPolicy`). Both role hypotheses then predict the same motion,
  so the role beliefs carry no information and stay at the prior;
- ``"frozen-belief"``: no estimation -- the game predictions of the LFGC, but the role
  beliefs stay at the prior P(leader) = 0.5 for ever (:class:`FrozenBeliefLFGC`);
- ``"rule-based"``: a classical merging driver, IDM longitudinal control plus MOBIL-style
  gap acceptance (:class:`RuleBasedMerger`), driving the ego library's trajectories.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, replace

import numpy as np

from ..config import LFGCConfig
from ..controller import Diagnostics, Observation, Plan, SampledLFGC, lateral_plan_names
from ..drivers import IDMParams, idm_acceleration
from ..policies import Policy
from ..road import MergeRoad
from ..trajectories import LANE, LC_ELAPSED, VX, VY, X, Y, build_ego_library
from ..validation import require_nonnegative, require_positive


# ------------------------------------------------------------- (i) constant velocity
class ConstantVelocityPolicy(Policy):
    """Predicts every interacting vehicle at constant speed, whatever its role.

    ``first_control`` is 0 for every pair state (the controller re-applies it at every
    predicted step, so the prediction is x + v t, clipped only by the speed limits
    -- which a constant speed never reaches). ``choose`` returns the index of the
    all-zero profile (or, for a configuration without a 0 level, the profile with the
    smallest total |acceleration|), for callers that want a trajectory index.
    """

    name = "constant-velocity"

    def __init__(self, cfg: LFGCConfig, road: MergeRoad):
        super().__init__(cfg, road)
        self._zero = int(np.argmin(np.abs(self.profiles).sum(axis=1)))

    def choose(self, pair_states, role) -> np.ndarray:
        ps = self._check(pair_states)
        return np.full(len(ps), self._zero, dtype=int)

    def first_control(self, pair_states, role) -> np.ndarray:
        ps = self._check(pair_states)
        return np.zeros(len(ps))


# --------------------------------------------------------------- (ii) frozen belief
class FrozenBeliefLFGC(SampledLFGC):
    """The LFGC without role estimation: P(leader) stays at the prior for every vehicle.

    Identical to :class:`~lfgc_opt.controller.SampledLFGC` (game predictions, chance
    constraint, objective) except that eqs. (17)-(19)
    `eq:belief_update_orignal`-`eq:belief_update` are never applied: each interacting
    vehicle's belief is ``cfg.estimator.prior_leader`` (0.5) at every step.
    """

    name = "frozen-belief"

    def update_beliefs(self, obs: Observation) -> np.ndarray:
        p = self.cfg.estimator.prior_leader
        self._pending.clear()
        return np.tile([p, 1.0 - p], (len(obs.interacting_ids), 1))


# ------------------------------------------------------------------ (iii) rule based
@dataclass(frozen=True)
class RuleBasedConfig:
    """Parameters of :class:`RuleBasedMerger`.

    - ``idm``: the ego's own IDM (Table I with T = 1 s; ``v0`` = None takes the LFGC's
      desired ego speed ``cfg.reward.ego_desired_speed``, 25 m/s), used towards the
      vehicle ahead in the ego's lane and towards the end of the acceleration lane (a
      standing obstacle there, so the ego stops before it rather than run off the road);
    - MOBIL-style safety criterion (Kesting, Treiber, Helbing 2007) for starting the lane
      change: the new follower's IDM deceleration with the ego in front of it, computed
      with ``follower_T`` (Table I otherwise), and the ego's braking for the new leader
      (its IDM without the free-road term, i.e. v0 = inf, so that an ego faster than its
      desired speed is not mistaken for an unsafe merge) must both be >= -``b_safe``,
      and both bumper gaps >= ``min_gap``. The lane change takes T_lc, so the criterion
      must hold now and at every ``check_dt`` up to T_lc with all vehicles extrapolated
      at constant speed (the ego with its commanded acceleration);
    - like a car, not a crab: no lane change starts below ``min_lc_speed`` (8 m/s) or
      when the course angle of the lane change (the library's quintic over T_lc, eq. (5)
      `eqn:5th_order_poly`, at the current speed) would exceed the library's ``psi_max``; during a
      lane change the ego does not slow below ``lc_speed_floor`` (5 m/s: the quintic's peak lateral
      speed 1.875 * 3.7 m / 3 s = 2.3 m/s then keeps the course below 0.43 rad < psi_max)
      -- its IDM braking is floored for the rest of the change (the gap test made the
      new leader safe at constant speeds);
    - gap creation (a merging driver's usual move): while lane keeping in the
      acceleration lane the ego also follows the nearest target-lane vehicle ahead as a
      virtual leader, IDM with headway ``virtual_T`` (0.5 s; 0 disables), its braking for
      it limited to ``virtual_b`` (2 m/s^2), so that it drops in behind that vehicle
      instead of driving alongside it until the lane end;
    - once a lane change has started it is completed (no abort); after the merge the
      ego follows its new leader with the IDM.
    """

    idm: IDMParams = IDMParams(T=1.0)
    v0: float | None = None
    b_safe: float = 4.0
    follower_T: float = 1.0
    min_gap: float = 2.0
    check_dt: float = 0.5
    min_lc_speed: float = 8.0
    lc_speed_floor: float = 5.0
    virtual_T: float = 0.5
    virtual_b: float = 2.0

    def __post_init__(self):
        require_positive("RuleBasedConfig.min_lc_speed", self.min_lc_speed)
        require_positive("RuleBasedConfig.lc_speed_floor", self.lc_speed_floor)
        require_nonnegative("RuleBasedConfig.virtual_T", self.virtual_T)
        require_positive("RuleBasedConfig.virtual_b", self.virtual_b)
        require_positive("RuleBasedConfig.b_safe", self.b_safe)
        require_positive("RuleBasedConfig.follower_T", self.follower_T)
        require_nonnegative("RuleBasedConfig.min_gap", self.min_gap)
        require_positive("RuleBasedConfig.check_dt", self.check_dt)
        if self.v0 is not None:
            require_positive("RuleBasedConfig.v0", self.v0)


@dataclass(frozen=True)
class GapCheck:
    """Outcome of the gap-acceptance test: the smallest bumper-to-bumper gaps [m] to the
    new leader / follower and the strongest IDM decelerations [m/s^2] of the new
    follower and of the ego (interaction term only) over the check times; inf / 0 where
    there is no such vehicle."""

    accepted: bool
    leader_id: object
    follower_id: object
    gap_leader: float
    gap_follower: float
    a_follower: float
    a_ego: float


class RuleBasedMerger:
    """IDM + MOBIL gap acceptance merging ego (no prediction, no game, no beliefs).

    Each control step: if lane keeping in the acceleration lane, test the gap between
    the nearest target-lane vehicles ahead of and behind the ego (:meth:`check_gap`);
    accept -> start the lane change now ("change@0"), else keep the lane. The
    longitudinal command is the IDM acceleration (held over the control period) towards
    the relevant front vehicle: in the acceleration lane the nearest of the lane end and
    the new leader once the change has started; in the target lane the vehicle ahead.
    The plan is the ego library's trajectory (:func:`~lfgc_opt.trajectories.build_ego_library`
    with the single acceleration level ``a``), so the simulator follows ``plan_states``
    exactly as it does for the LFGC. Diagnostics carry no beliefs.
    """

    name = "rule-based"

    def __init__(self, cfg: LFGCConfig | None = None, road: MergeRoad | None = None,
                 rule_cfg: RuleBasedConfig | None = None):
        self.cfg = cfg or LFGCConfig()
        self.road = road or MergeRoad()
        self.rule_cfg = rule_cfg or RuleBasedConfig()
        rc = self.rule_cfg
        v0 = rc.v0 if rc.v0 is not None else self.cfg.reward.ego_desired_speed
        self.ego_idm = replace(rc.idm, v0=v0)
        self.follower_idm = replace(IDMParams(), T=rc.follower_T)
        self.ego_interaction_idm = replace(self.ego_idm, v0=np.inf)
        self.virtual_idm = replace(self.ego_idm, T=max(rc.virtual_T, 1e-3))
        self.last_check: GapCheck | None = None

    def reset(self) -> None:
        self.last_check = None

    # ------------------------------------------------------------------ helpers
    def _rows(self, obs: Observation):
        """(id, x, y, v, half length, half width) of every observed vehicle (the
        configured footprint where the observation carries no sizes)."""
        g = self.cfg.geometry
        out = []
        for arr, ids, size in ((obs.interacting, obs.interacting_ids, obs.interacting_size),
                               (obs.environment, [f"env{j}" for j in range(len(obs.environment))],
                                obs.environment_size)):
            for k, (vid, r) in enumerate(zip(ids, arr)):
                lw = size[k] if size is not None and len(size) > k else (g.length, g.width)
                out.append((vid, r[0], r[1], r[2], 0.5 * lw[0], 0.5 * lw[1]))
        return out

    @staticmethod
    def _pack(rows):
        return ([r[0] for r in rows], np.array([r[1] for r in rows], float),
                np.array([r[3] for r in rows], float), np.array([r[4] for r in rows], float))

    def _target_lane_vehicles(self, obs: Observation):
        """(ids, x, v, half lengths) of the vehicles whose centre lies in the target lane."""
        yt = self.road.lane_center(self.road.target_lane)
        half = 0.5 * self.road.lane_width
        return self._pack([r for r in self._rows(obs) if abs(r[2] - yt) < half])

    def _own_lane_vehicles(self, obs: Observation):
        """(ids, x, v, half lengths) of the vehicles whose footprint reaches into the
        acceleration lane (a car changing into it counts from its first overlap)."""
        b = self.road.merge_boundary_y
        return self._pack([r for r in self._rows(obs) if r[2] - r[5] < b])

    def _ego_speed(self, obs: Observation) -> float:
        return float(np.hypot(obs.ego[VX], obs.ego[VY]))

    def _idm(self, v, gap, dv, p: IDMParams) -> float:
        return float(idm_acceleration(v, gap, dv, p))

    def ego_acceleration(self, obs: Observation, in_target_lane: bool) -> tuple[float, object]:
        """IDM command of the ego and the id of the vehicle it follows (None: free/lane end)."""
        L = self.cfg.geometry.length
        xe, ve = obs.ego[X], self._ego_speed(obs)
        ids, xs, vs, hl = self._target_lane_vehicles(obs)
        ahead = xs > xe
        a, target = self._idm(ve, np.inf, 0.0, self.ego_idm), None
        if ahead.any():
            j = int(np.argmin(np.where(ahead, xs, np.inf)))
            a_l = self._idm(ve, xs[j] - xe - 0.5 * L - hl[j], ve - vs[j], self.ego_idm)
            if in_target_lane or obs.ego[LC_ELAPSED] >= 0:
                a, target = min(a, a_l), ids[j]
        if not in_target_lane and obs.ego[LC_ELAPSED] < 0 and ahead.any() \
                and self.rule_cfg.virtual_T > 0:
            # gap creation: settle behind the target-lane vehicle ahead (virtual leader,
            # short headway, gentle braking only) so that the gap beside opens
            j = int(np.argmin(np.where(ahead, xs, np.inf)))
            a_v = max(self._idm(ve, max(xs[j] - xe - 0.5 * L - hl[j], 0.1), ve - vs[j],
                                self.virtual_idm), -self.rule_cfg.virtual_b)
            if a_v < a:
                a, target = a_v, f"virtual:{ids[j]}"
        if not in_target_lane:
            # the vehicle ahead in the acceleration lane (a slower car, a weaver)
            ids0, xs0, vs0, hl0 = self._own_lane_vehicles(obs)
            ahead0 = xs0 > xe
            if ahead0.any():
                j = int(np.argmin(np.where(ahead0, xs0, np.inf)))
                a_0 = self._idm(ve, xs0[j] - xe - 0.5 * L - hl0[j], ve - vs0[j], self.ego_idm)
                if a_0 < a:
                    a, target = a_0, ids0[j]
        if not in_target_lane and obs.ego[Y] < self.road.merge_boundary_y:
            # the end of the acceleration lane: a standing obstacle at accel_lane_end
            a_end = self._idm(ve, self.road.accel_lane_end - (xe + 0.5 * L), ve, self.ego_idm)
            if a_end < a:
                a, target = a_end, "lane-end"
        return a, target

    def check_gap(self, obs: Observation, a_ego: float = 0.0) -> GapCheck:
        """MOBIL-style safety test of merging now (see :class:`RuleBasedConfig`)."""
        rc, L = self.rule_cfg, self.cfg.geometry.length
        T_lc = self.cfg.library.T_lc
        xe, ve = float(obs.ego[X]), self._ego_speed(obs)
        ids, xs, vs, hl = self._target_lane_vehicles(obs)
        ahead, behind = xs > xe, xs <= xe
        lead = int(np.argmin(np.where(ahead, xs, np.inf))) if ahead.any() else None
        foll = int(np.argmax(np.where(behind, xs, -np.inf))) if behind.any() else None
        g_l = g_f = np.inf
        a_f = a_e = 0.0
        ok = True
        for t in np.arange(0.0, T_lc + 1e-9, rc.check_dt):
            v_e = max(ve + a_ego * t, 0.0)
            x_e = xe + 0.5 * (ve + v_e) * t
            if lead is not None:
                gap = xs[lead] + vs[lead] * t - x_e - 0.5 * L - hl[lead]
                acc = self._idm(v_e, max(gap, 0.0), v_e - vs[lead], self.ego_interaction_idm)
                g_l, a_e = min(g_l, gap), min(a_e, acc)
                ok &= gap >= rc.min_gap and acc >= -rc.b_safe
            if foll is not None:
                gap = x_e - (xs[foll] + vs[foll] * t) - 0.5 * L - hl[foll]
                acc = self._idm(vs[foll], max(gap, 0.0), vs[foll] - v_e, self.follower_idm)
                g_f, a_f = min(g_f, gap), min(a_f, acc)
                ok &= gap >= rc.min_gap and acc >= -rc.b_safe
        return GapCheck(bool(ok), None if lead is None else ids[lead],
                        None if foll is None else ids[foll], float(g_l), float(g_f),
                        float(a_f), float(a_e))

    @staticmethod
    def _max_course(plan_states) -> float:
        """Largest |course angle| [rad] along planning states (velocity direction; the
        simulator's outcome classifier judges the same angle)."""
        vx, vy = plan_states[:, VX], plan_states[:, VY]
        moving = np.hypot(vx, vy) > 0.1
        if not moving.any():
            return 0.0 if np.ptp(plan_states[:, Y]) < 1e-6 else np.pi / 2
        return float(np.abs(np.arctan2(vy[moving], vx[moving])).max())

    # --------------------------------------------------------------------- step
    def step(self, obs: Observation) -> Plan:
        t0 = time.perf_counter()
        lib_cfg, road = self.cfg.library, self.road
        changing = obs.ego[LC_ELAPSED] >= 0
        merged = not changing and round(obs.ego[LANE]) == road.target_lane
        a, target = self.ego_acceleration(obs, in_target_lane=merged)
        slot = 0  # keep (lane keeping) / continue (mid-change)
        check = None
        if not changing and not merged:
            check = self.check_gap(obs, a_ego=a)
            if check.accepted:
                slot = 1  # change@0
                # from now on the new leader counts: follow it if that is more restrictive
                probe = replace(obs, ego=np.concatenate([obs.ego[:LC_ELAPSED], [0.0],
                                                         obs.ego[LANE:]]))
                a, target = self.ego_acceleration(probe, in_target_lane=False)
        v = self._ego_speed(obs)
        if slot == 1 and v < self.rule_cfg.min_lc_speed:
            slot, refused = 0, "speed"  # too slow to change lanes like a car
            a, target = self.ego_acceleration(obs, in_target_lane=False)
        else:
            refused = None
        if changing or slot == 1:  # keep a car's course during the lane change
            a = max(a, (self.rule_cfg.lc_speed_floor - v) / lib_cfg.dT)
        self.last_check = check
        a = float(np.clip(a, -20.0, 20.0))
        one = replace(lib_cfg, accel_levels=(a,), ego_free_steps=1)
        fine = build_ego_library(obs.ego, one, road, dt=lib_cfg.dt_fine)
        if slot == 1 and self._max_course(fine.plan_states()[0, 1]) > lib_cfg.psi_max:
            slot, refused = 0, "heading"
            a, target = self.ego_acceleration(obs, in_target_lane=False)
            a = float(np.clip(a, -20.0, 20.0))
            one = replace(lib_cfg, accel_levels=(a,), ego_free_steps=1)
            fine = build_ego_library(obs.ego, one, road, dt=lib_cfg.dt_fine)
        traj = fine.take(0, slot)
        plan_states = fine.plan_states()[0, slot]
        m = len(obs.interacting)
        K = fine.valid.shape[1]
        names = lateral_plan_names(obs.ego, self.cfg, road)
        info = {"a_cmd": a, "follows": target}
        if refused:
            info["lane_change_refused"] = refused
        if check is not None:
            info["gap_check"] = check
        diag = Diagnostics(
            time=obs.time, chosen=slot, lateral_plan=names[slot], beliefs={},
            objective=np.zeros(K), safety_probability=np.full(K, float(m)),
            feasible=fine.valid[0].copy(), fallback=False,
            predictions=np.zeros((m, 2, lib_cfg.N + 1, 2)), compute_time=0.0,
            n_interacting=m, info=info,
        )
        diag.compute_time = time.perf_counter() - t0
        return Plan(trajectory=traj, plan_states=plan_states,
                    first_control=np.array([traj["a"][0], traj["delta"][0]]),
                    diagnostics=diag, library=fine)
