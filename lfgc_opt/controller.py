"""The sampled Leader-Follower Game Controller: chance-constrained MPC (Sec. IV-B, eq. (22)
`eq:opt_expect_reward`).

At every control step:

1. update each interacting vehicle's role belief from its observed state (eqs. (17)-(19)
   `eq:belief_update_orignal`-`eq:belief_update`);
2. build the ego library Gamma^0 (162 trajectories, Sec. II-D);
3. for every candidate, predict each interacting vehicle k under each role l in closed
   loop: the policy's first control re-applied at each predicted step (eq. (24), after
   `eq:opt_expect_reward`);
   environment vehicles are predicted at constant speed along their lane;
4. score each candidate by the expected discounted reward summed over pairs (eqs. (22)
   `eq:opt_expect_reward` and (23)):
   max(m, 1) * own(i) - sum_k sum_l P_k(l) penalty(i, k, l) - sum_env penalty(i, env)
   (for environment vehicles the s-zone term only while in the ego's lane);
5. keep the candidates meeting the chance constraint
   sum_k sum_l P_k(l) 1[pair (i, k, l) stays safe for tau = 1..N] >= m - epsilon (the
   constraint of eq. (22) `eq:opt_expect_reward`, evaluated by eq. (25), after
   `eq:opt_expect_reward`),
   that stay on the road (edges, heading, clear of the end barrier), that can stop
   before the end of the acceleration lane from every state (``stop_before_end``, at
   ``ControllerConfig.emergency_decel``) and are clear of every environment vehicle,
   and take the best.

When no library candidate is feasible and the lane end binds, the emergency-braking
candidates (the library with its braking level at -emergency_decel) are scored too; a
feasible one is taken as a normal plan (``diagnostics.info["emergency"]``). Fallback
when none of either set is feasible (docs/design.md): the safest candidate,
lexicographically -- the largest probability of no collision (sum_k P_k(no collision),
environment and end barrier clear); the smallest stop-before-the-end violation; within
the road edges and heading bound; the objective -- flagged ``diagnostics.fallback``.

With ``ControllerConfig.fine_safety_check`` (default) S_safe (collisions, road, heading,
barrier, stop rule) is tested on the 0.1 s grid between control samples.

Size (~1500 lines): the sampled MPC step of eq. (22) `eq:opt_expect_reward` and
everything it scores with -- the observation type, the closed-loop predictions, S_safe
on the fine grid (interacting, environment, braking hypotheses, road), the fallback
ranking and the emergency set. They share private per-step state (`_Scores`, the library
views, the predictions memo), which is why they are one module; splitting S_safe into
its own module (predictions / safety / fallback) is the next redesign step (issue 13,
not done in session 5).
"""

from __future__ import annotations

import functools
import threading
import time
from dataclasses import dataclass, field, replace

import numpy as np

from .config import LFGCConfig, LibraryConfig, PredictionConfig
from .drivers import IDMParams, idm_acceleration
from .dynamics import longitudinal_step
from .estimator import RoleEstimator
from .game import EGO_DIM, PAIR_DIM
from .policies import ExactGamePolicy, Policy
from .reward import (
    boxes_overlap_aligned,
    discount_weights,
    overlap_interval,
    own_step_reward,
    road_status,
)
from .road import MAX_ROAD_EXTENT, MergeRoad, require_same_road
from .trajectories import (
    AX,
    LANE,
    LC_ELAPSED,
    STATE_FIELDS,
    VX,
    EgoLibrary,
    X,
    acceleration_profiles,
    build_ego_library,
)
from .validation import LFGCInputError, fmt, require_array, require_finite

#: Tolerance [m/s] of the speed plausibility checks of :meth:`Observation.check_plausible`.
SPEED_TOLERANCE = 1.0
#: Other vehicles' speeds up to this factor x the highway speed limit are plausible.
OTHER_SPEED_FACTOR = 1.5
#: Largest plausible |acceleration| [m/s^2] of the ego's planning state (2 g).
ACCEL_LIMIT = 20.0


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
    i.e. moving along its lane. ``interacting_accel`` / ``environment_accel``: optional
    ``(m,)`` / ``(e,)`` measured longitudinal accelerations [m/s^2] (None: not measured);
    a vehicle braking harder than ``ControllerConfig.hard_braking`` is also predicted to
    keep braking to a stop (:func:`braking_hypotheses`).
    """

    time: float
    ego: np.ndarray
    interacting: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    interacting_ids: tuple = ()
    environment: np.ndarray = field(default_factory=lambda: np.zeros((0, 4)))
    interacting_size: np.ndarray | None = None
    environment_size: np.ndarray | None = None
    interacting_heading: np.ndarray | None = None
    interacting_accel: np.ndarray | None = None
    environment_accel: np.ndarray | None = None

    def __post_init__(self):
        """Structural checks (types, shapes, finiteness, ids): every error names the field
        and the value. Arrays are never reshaped: a (3, m) ``interacting`` or a flat one is
        refused, not read column-wise. Plausibility against the configuration (speeds,
        lanes, road edges, directions) is :meth:`check_plausible`, run by the controller."""
        t = self.time
        if isinstance(t, (bool, np.bool_)) or not isinstance(t, (int, float, np.integer,
                                                                 np.floating)) \
                or not np.isfinite(t):
            raise LFGCInputError(f"Observation.time must be a finite number [s], got {fmt(t)}")
        object.__setattr__(self, "time", float(t))
        ego = require_finite("Observation.ego", self.ego)
        if ego.shape != (EGO_DIM,):
            raise LFGCInputError(f"Observation.ego must have {EGO_DIM} entries, got {ego.shape}")
        inter = require_array("Observation.interacting", self.interacting, (None, 3),
                              " (rows [x, y, v])")
        env = require_array("Observation.environment", self.environment, (None, 4),
                            " (rows [x, y, v, psi])")
        ids = self.interacting_ids
        if isinstance(ids, (str, bytes)) or not isinstance(ids, (tuple, list)):
            raise LFGCInputError(f"Observation.interacting_ids must be a tuple of vehicle ids, "
                                 f"got {fmt(ids)}")
        ids = tuple(ids)
        if len(ids) != len(inter):
            raise LFGCInputError(
                f"Observation has {len(inter)} interacting vehicles but "
                f"{len(ids)} ids {fmt(ids)}"
            )
        for vid in ids:
            if isinstance(vid, (bool, np.bool_)) or not isinstance(vid, (int, np.integer, str)):
                raise LFGCInputError(f"Observation.interacting_ids must hold int or str ids, "
                                     f"got {fmt(vid)} in {fmt(ids)}")
        if len(set(ids)) != len(ids):
            dup = sorted({str(v) for v in ids if ids.count(v) > 1})
            raise LFGCInputError(f"Observation.interacting_ids must be distinct (each vehicle "
                                 f"has its own role estimate), got {fmt(ids)}: duplicate "
                                 f"{', '.join(dup)}")
        object.__setattr__(self, "interacting_ids", ids)
        object.__setattr__(self, "ego", ego)
        object.__setattr__(self, "interacting", inter)
        object.__setattr__(self, "environment", env)
        for name, n in (("interacting_size", len(inter)), ("environment_size", len(env))):
            size = getattr(self, name)
            if size is None:
                continue
            size = require_array(f"Observation.{name}", size, (None, 2),
                                 " (rows [length, width])")
            if len(size) != n or np.any(size <= 0):
                raise LFGCInputError(
                    f"Observation.{name} must hold {n} positive [length, width] rows, "
                    f"got {size.tolist()}"
                )
            object.__setattr__(self, name, size)
        heading = self.interacting_heading
        if heading is None:
            heading = np.zeros(len(inter))
        heading = require_finite("Observation.interacting_heading", heading)
        if heading.shape != (len(inter),):
            raise LFGCInputError(
                f"Observation.interacting_heading must hold {len(inter)} angles (one per "
                f"interacting vehicle), got shape {heading.shape}"
            )
        object.__setattr__(self, "interacting_heading", heading)
        for name, n in (("interacting_accel", len(inter)), ("environment_accel", len(env))):
            acc = getattr(self, name)
            if acc is None:
                continue
            acc = require_finite(f"Observation.{name}", acc)
            if acc.shape != (n,):
                raise LFGCInputError(f"Observation.{name} must hold {n} accelerations [m/s^2] "
                                     f"(one per vehicle), got shape {acc.shape}")
            object.__setattr__(self, name, acc)

    def check_plausible(self, cfg: LFGCConfig, road: MergeRoad) -> None:
        """Physical plausibility against the configuration and the road; raise
        :class:`LFGCInputError` naming the field and the value.

        - ego: speed within ``cfg.library.ego_v_limits`` (+- ``SPEED_TOLERANCE``; the
          library keeps planned speeds inside the limits, so more is a unit or sign error),
          lateral position within the road edges, lane an integer index of the road,
          ``lc_elapsed`` either -1 (keeping) or within [0, T_lc], |x| <= 1e6 m,
          |acceleration| <= ``ACCEL_LIMIT``;
        - other vehicles: speed within [0, OTHER_SPEED_FACTOR x the highway speed limit]
          (-+ the tolerance; recorded traffic may exceed the simulated limit a little),
          heading |psi| < pi/2 (a vehicle going the wrong way is outside the model: the
          predictions move every vehicle forwards along its lane), |x| <= 1e6 m;
          interacting vehicles at most a lane off the road edges, environment vehicles
          |y| <= 1e6 m (recorded traffic may drive on lanes the model does not include).

        Cheap (a few microseconds: one bounds test per array, the slow search for the
        offending entry only on failure): run once per controller step.
        """
        lib = cfg.library
        x, y, vx, vy, ax, ay, el, lane = self.ego.tolist()
        tol = SPEED_TOLERANCE
        if abs(x) > MAX_ROAD_EXTENT:
            raise LFGCInputError(f"Observation.ego x = {x:g} m is outside +-{MAX_ROAD_EXTENT:g} m")
        if abs(ax) > ACCEL_LIMIT or abs(ay) > ACCEL_LIMIT:
            raise LFGCInputError(f"Observation.ego acceleration (ax, ay) = ({ax:g}, {ay:g}) "
                                 f"m/s^2 exceeds +-{ACCEL_LIMIT:g} m/s^2")
        lo, hi = lib.ego_v_limits
        speed = (vx * vx + vy * vy) ** 0.5
        if vx < lo - tol or speed > hi + tol:
            raise LFGCInputError(
                f"Observation.ego speed (vx, vy) = ({vx:g}, {vy:g}) m/s is outside "
                f"LibraryConfig.ego_v_limits = ({lo:g}, {hi:g}) m/s (+-{tol:g})")
        if not road.y_min <= y <= road.y_max:
            raise LFGCInputError(
                f"Observation.ego y = {y:g} m is off the road (edges {road.y_min:g} .. "
                f"{road.y_max:g} m)")
        if lane != round(lane) or not 0 <= lane <= road.n_main_lanes:
            raise LFGCInputError(
                f"Observation.ego lane = {lane:g} must be an integer lane index 0.."
                f"{road.n_main_lanes}")
        if el != -1.0 and not 0.0 <= el <= lib.T_lc + 1e-6:
            raise LFGCInputError(
                f"Observation.ego lc_elapsed = {el:g} s must be -1 (keeping a lane) or lie "
                f"in [0, T_lc = {lib.T_lc:g}] s")
        for name in ("interacting_accel", "environment_accel"):
            acc = getattr(self, name)
            if acc is not None and len(acc) and np.abs(acc).max() > ACCEL_LIMIT:
                k = int(np.argmax(np.abs(acc)))
                raise LFGCInputError(f"Observation.{name}[{k}] = {acc[k]:g} m/s^2 exceeds "
                                     f"+-{ACCEL_LIMIT:g} m/s^2")
        inter, env, heading = self.interacting, self.environment, self.interacting_heading
        b_int, b_env, psi_max = _plausible_bounds(cfg, road)
        if ((not len(inter) or ((inter >= b_int[0]) & (inter <= b_int[1])).all())
                and (not len(env) or ((env >= b_env[0]) & (env <= b_env[1])).all())
                and (not len(heading) or np.abs(heading).max() < psi_max)):
            return
        # Slow path: name the first offending entry.
        names = (("interacting", ("x", "y", "speed v"), inter, b_int),
                 ("environment", ("x", "y", "speed v", "psi"), env, b_env))
        for name, cols, arr, (blo, bhi) in names:
            for j, col in enumerate(cols):
                bad = np.flatnonzero((arr[:, j] < blo[j]) | (arr[:, j] > bhi[j]))
                if len(bad):
                    k = int(bad[0])
                    label = (f"Observation.{name} psi[{k}]" if col == "psi"
                             else f"Observation.{name}[{k}] {col}")
                    why = {"x": "outside +-1e6 m",
                           "y": ("more than a lane off the road" if name == "interacting"
                                 else "outside +-1e6 m"),
                           "speed v": f"outside [0, {bhi[j]:g}] m/s ({OTHER_SPEED_FACTOR:g} x "
                                      f"LibraryConfig.highway_v_limits[1] + {tol:g})",
                           "psi": "|psi| >= pi/2: a vehicle going the wrong way (the model "
                                  "needs every vehicle moving forwards)"}[col]
                    raise LFGCInputError(f"{label} = {arr[k, j]:g} is {why} "
                                         f"(plausible: {blo[j]:g} .. {bhi[j]:g})")
        k = int(np.argmax(np.abs(heading)))
        raise LFGCInputError(
            f"Observation.interacting_heading[{k}] = {heading[k]:g} rad: |psi| >= pi/2 is a "
            f"vehicle going the wrong way (the model needs every vehicle moving forwards)")

    def without(self, interacting: np.ndarray, environment: np.ndarray | None = None
                ) -> Observation:
        """This observation without the interacting / environment vehicles whose boolean
        masks are True (every per-vehicle field is subset alike; ``environment`` None:
        every environment vehicle is kept)."""
        ki = ~np.asarray(interacting, bool)
        ke = (np.ones(len(self.environment), bool) if environment is None
              else ~np.asarray(environment, bool))

        def sub(a, keep):
            return None if a is None else np.asarray(a)[keep]

        return replace(self, interacting=self.interacting[ki],
                       interacting_ids=tuple(v for v, k in zip(self.interacting_ids, ki) if k),
                       environment=self.environment[ke],
                       interacting_size=sub(self.interacting_size, ki),
                       environment_size=sub(self.environment_size, ke),
                       interacting_heading=sub(self.interacting_heading, ki),
                       interacting_accel=sub(self.interacting_accel, ki),
                       environment_accel=sub(self.environment_accel, ke))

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


@dataclass
class _Scores:
    """Scores of the valid candidates ``vi`` of one library (arrays over ``vi``)."""

    lib: EgoLibrary
    fine: EgoLibrary | None
    vi: np.ndarray
    K: int
    objective: np.ndarray
    pair_safe: np.ndarray  # sum_k sum_l P_k(l) 1[no collision with k]
    env_safe: np.ndarray  # clear of every environment vehicle
    edges_ok: np.ndarray  # c-zone within the road edges, |psi| <= psi_max
    barrier_clear: np.ndarray  # c-zone never touches the end barrier
    overshoot: np.ndarray  # stop-before-the-end violation [m] (0: can always stop)
    safety_prob: np.ndarray
    feasible: np.ndarray
    preds: np.ndarray
    desired_speed: float = float("nan")  # v_des of r4 this step (DesiredSpeedConfig)
    first_conflict: np.ndarray | None = None  # [s] earliest predicted c-zone contact, inf: none
    motion_ok: np.ndarray | None = None  # drivable: |psi| <= psi_max, course between samples
    lib_cfg: LibraryConfig | None = None  # None: the controller's own library
    ready: np.ndarray | None = None  # ends the horizon ready to merge (terminal_lane_change)
    keeps_room: np.ndarray | None = None  # waiting states keep the merge room (None: no room)
    room_excess: np.ndarray | None = None  # max over the waiting states of excess + room [m]

    def with_room(self) -> np.ndarray:
        """The feasible candidates that keep the merge room, or all feasible candidates if
        none does (the room is a preference: ``ControllerConfig.merge_room``)."""
        if self.keeps_room is None:
            return self.feasible
        kept = self.feasible & self.keeps_room
        return kept if kept.any() else self.feasible

    def keeps_room_any(self) -> bool:
        """Some candidate is feasible and keeps the merge room (or no room is asked)."""
        if self.keeps_room is None:
            return bool(self.feasible.any())
        return bool((self.feasible & self.keeps_room).any())

    def no_contact(self) -> np.ndarray:
        """Probability of no contact: sum_k P_k(no collision) x [environment clear] x
        [end barrier clear] (the barrier counts as an obstacle like a vehicle)."""
        return self.pair_safe * self.env_safe * self.barrier_clear

    def fallback_keys(self, physical: _Scores | None = None,
                      ahead: tuple[_Scores, _Scores] | None = None):
        """Lexicographic fallback keys, most important first (docs/design.md).

        ``ahead``: ``(physical, c-zone)`` scores of the same candidates without the
        interacting vehicles wholly behind the ego in its own lane
        (:meth:`SampledLFGC.rear_in_lane`), or None
        if there are none. The contacts the ego would cause come first: the probability of
        no footprint contact and of no c-zone contact with the other vehicles are the
        first keys after drivability, then the stop-before-the-end violation, then the
        keys below with every vehicle. A driver behind the ego in its lane sees it and
        brakes for it (and can brake harder than the game's -4 m/s^2 that predicts its
        contact); without this split a stop in the lane with such a car behind ranked
        below a lane change into a gap whose car was closing at 26 m/s (refined-ipopt,
        weaving seed 0, episode 119: the lane change collided).

        First drivability (the heading bound and the course between samples): a plan
        the car cannot drive is no escape (weaving seed 0, episode 216: a sideways
        "continue" at a standstill, ranked for its lack of predicted contact, was an
        infeasible motion). ``physical``: the same candidates scored with the footprints
        as collision boxes (no c-zone margins). Then the probability of no *footprint* contact: a
        stop 7 m behind a car standing at the lane end overlaps its c-zone like driving
        into it does, and only the footprints tell the two apart. Then the probability
        of no c-zone contact; the stop-before-the-end violation (smaller is better:
        stopping in the lane beats driving on towards the end); the merge room lost by
        the waiting states (``room_excess`` above 0, smaller is better: the room is a
        preference among feasible plans and a key here, so that with every plan
        infeasible and able to stop, the one that stops soonest beats the objective's
        faster one -- highway-env, 30 veh/km/lane, seeds 9, 79, 84, 94 and 143: the
        objective's plans accelerated at a crawl after a swerve, into the barrier (9, 84)
        or into traffic (79, 94, 143); with the room inside the stop rule, as in session
        7, the hardest braking ranked first); the time of the earliest
        predicted contact (footprints first, then c-zones) with any vehicle under any
        hypothesis of positive probability (later is better: the contact a braking plan
        postpones may be avoided by the next plans, e.g. behind a car that brakes harder
        than the ego can); road edges and heading; the objective."""
        n = len(self.objective)
        inf = np.full(n, np.inf)
        first = inf if self.first_conflict is None else self.first_conflict
        if physical is None:
            no_touch, first_touch = np.ones(n), inf
        else:
            no_touch = physical.no_contact()
            first_touch = inf if physical.first_conflict is None else physical.first_conflict
        motion = np.ones(n) if self.motion_ok is None else self.motion_ok.astype(float)
        no_contact = self.no_contact()
        if ahead is None:
            no_touch_ahead, no_contact_ahead = no_touch, no_contact
        else:
            no_touch_ahead, no_contact_ahead = (a.no_contact() for a in ahead)
        # (0 for a plan that keeps the room; the stop-rule margins are in room_excess)
        room_loss = (np.zeros(n) if self.room_excess is None
                     else -np.maximum(self.room_excess, 0.0))
        return (motion, no_touch_ahead, no_contact_ahead, -self.overshoot, room_loss,
                no_touch, no_contact, first_touch, first, self.edges_ok.astype(float),
                self.objective)

    def collision_binds(self) -> bool:
        """Every candidate has a predicted contact with some vehicle (of positive
        probability): braking harder than the library can may be the way out."""
        return bool(self.first_conflict is not None and np.isfinite(self.first_conflict).all())

    def wall_binds(self) -> bool:
        """Some candidate cannot stop before the lane end or touches its barrier."""
        return bool(np.any(self.overshoot > 0.0) or not self.barrier_clear.all())

    def diagnostics_arrays(self):
        """``objective``, ``safety_probability``, ``feasible`` over the K slots."""
        return (_scatter(self.vi, self.objective, self.K, -np.inf),
                _scatter(self.vi, self.safety_prob, self.K, 0.0),
                _scatter(self.vi, self.feasible, self.K, False))


def _merged(ego, road: MergeRoad) -> bool:
    """The ego's planning state says it is lane keeping in the target lane."""
    return bool(ego[LC_ELAPSED] < 0 and round(ego[LANE]) == road.target_lane)


#: public name of :func:`_merged` (the optimised MPC's handover check reads it)
ego_merged = _merged


class SampledLFGC:
    """The paper's controller: pick the best of the sampled ego trajectories (eq. (22)
    `eq:opt_expect_reward`).

    ``policy`` predicts the interacting vehicles (default: the exact game; the learned
    networks of :mod:`lfgc_opt.learned` are the fast alternative).
    """

    name = "sampled"

    def __init__(self, cfg: LFGCConfig | None = None, road: MergeRoad | None = None,
                 policy: Policy | None = None):
        self.cfg = cfg or LFGCConfig()
        self.road = road or MergeRoad()
        self.policy = policy or ExactGamePolicy(self.cfg, self.road)
        require_same_road(self.road, self.policy, "SampledLFGC", "policy")  # issue 13
        self.estimators: dict = {}
        self._pending: dict = {}  # vehicle id -> (2, 2) role-conditioned [x, v] predictions
        self._last_time: float | None = None
        self._prev_belief: dict = {}  # vehicle id -> P(leader) before this step's update
        self._unexplained: dict = {}  # vehicle id -> min over roles of the residual [sigma]
        self._stuck_steps: dict = {}  # vehicle id -> consecutive steps of role ambiguity
        self._probing: set = set()  # vehicles whose roles the ego is probing
        self._probe_dx: dict = {}  # vehicle id -> x_k - x_ego at the last speed-up probe
        self._probe_done: set = set()  # vehicles that kept up with a speed-up probe
        self._ego_ctrl: np.ndarray | None = None  # this step's candidates (Kv, N+1, 8)

    def reset(self) -> None:
        self.estimators.clear()
        self._pending.clear()
        self._last_time = None
        self._prev_belief.clear()
        self._unexplained.clear()
        self._stuck_steps.clear()
        self._probing.clear()
        self._probe_dx.clear()
        self._probe_done.clear()

    # ------------------------------------------------------------------ beliefs
    def _update_beliefs(self, obs: Observation) -> np.ndarray:
        """The step's belief update: :meth:`update_beliefs` (the public hook subclasses
        override, e.g. :class:`lfgc_opt.baselines.FrozenBeliefLFGC`)."""
        return self.update_beliefs(obs)

    def update_beliefs(self, obs: Observation) -> np.ndarray:
        """P([leader, follower]) of each interacting vehicle after this observation, shape
        ``(m, 2)``; a public hook (override to replace the estimation).

        Eqs. (17)-(19) `eq:belief_update_orignal`-`eq:belief_update`. The role-conditioned
        predictions are for one control period after the previous step; if this observation is not
        one period later (a skipped or irregular call), the stale predictions are dropped instead of
        compared."""
        ids = list(obs.interacting_ids)
        if self._last_time is not None and abs(obs.time - self._last_time
                                               - self.cfg.library.dT) > 1e-6:
            self._pending.clear()
        self._last_time = obs.time
        for vid in [v for v in self.estimators if v not in ids]:
            del self.estimators[vid]
            self._pending.pop(vid, None)
        beliefs = np.zeros((len(ids), 2))
        self._prev_belief, self._unexplained = {}, {}
        sigma = np.array([self.cfg.estimator.sigma_x, self.cfg.estimator.sigma_v])
        for k, vid in enumerate(ids):
            est = self.estimators.get(vid)
            if est is None:
                est = self.estimators[vid] = RoleEstimator(self.cfg.estimator)
            elif vid in self._pending:
                self._prev_belief[vid] = float(est.mu[0])
                # How badly the better of the two roles predicted this observation (in
                # sigma units): large when the driver does what neither role expects.
                r = np.abs(obs.interacting[k, [0, 2]] - self._pending[vid]) / sigma
                self._unexplained[vid] = float(r.max(axis=1).min())
                est.predict(self._pending[vid])
                est.update(obs.interacting[k, [0, 2]])
            beliefs[k] = est.mu
        self._pending.clear()
        return beliefs

    # -------------------------------------------------------------- predictions
    def vehicles_ahead(self, obs: Observation):
        """For each interacting vehicle k, the nearest observed vehicle ahead of it in its
        lane (interacting or environment, not the ego): ``(x0, v, gap_offset)`` each
        ``(m,)`` with x0 = inf where there is none; ``gap_offset`` = the two half lengths
        (bumper gap = x_ahead - x_k - gap_offset). None when
        ``PredictionConfig.car_following`` is off (:meth:`predict_interacting`)."""
        if not self.cfg.prediction.car_following:
            return None
        g = self.cfg.geometry
        inter, env = obs.interacting, obs.environment
        m = len(inter)
        x = np.concatenate([inter[:, 0], env[:, 0]])
        v = np.concatenate([inter[:, 2] * np.cos(obs.interacting_heading),
                            env[:, 2] * np.cos(env[:, 3])])
        # Unclipped lane index: recorded traffic on lanes the road does not model must
        # not become the vehicle ahead of one in its outermost lane.
        lane = np.floor(np.concatenate([inter[:, 1], env[:, 1]]) / self.road.lane_width
                        + 0.5)
        half = np.concatenate([
            _fill(obs.boxes("interacting", (0.0, 0.0)), g.footprint_half)[:, 0],
            _fill(obs.boxes("environment", (0.0, 0.0)), g.footprint_half)[:, 0]])
        ahead = (lane[None, :] == lane[:m, None]) & (x[None, :] > x[:m, None])
        ahead[np.arange(m), np.arange(m)] = False
        dist = np.where(ahead, x[None, :] - x[:m, None], np.inf)
        j = np.argmin(dist, axis=1) if len(x) else np.zeros(m, dtype=np.intp)
        some = np.isfinite(dist[np.arange(m), j]) if len(x) else np.zeros(m, bool)
        return (np.where(some, x[j], np.inf), np.where(some, v[j], 0.0),
                np.where(some, half[:m] + half[j], 0.0))

    def predict_interacting(self, ego_states: np.ndarray, others: np.ndarray,
                            y_pred: np.ndarray | None = None, ahead=None) -> np.ndarray:
        """Closed-loop predictions under each role.

        ``ego_states``: ``(K, N+1, 8)`` candidate plans at the control samples;
        ``others``: ``(m, 3)``; ``y_pred``: ``(m, N+1)`` predicted lateral positions at the
        control samples (:meth:`interacting_lateral`; default: held at the observed y, the
        paper's eq. (4) `eqn:double_int`). The policy sees the predicted y of step tau in the pair
        state of step tau. ``ahead``: :meth:`vehicles_ahead` (None: no car-following cap); each
        step's predicted acceleration is capped by the car-following guard towards that
        vehicle at constant speed when the guard brakes
        (``PredictionConfig.car_following``). Returns ``(m, 2, K, N+1, 2)`` predicted [x, v].

        Vehicle k's predicted state at step tau depends on the ego plan only through its
        history up to tau - 1, and the candidates share histories (all start at the
        current state; the 162 candidates have 2, 12, 45, 162 distinct histories at
        tau = 0..3 with the defaults). The policy is therefore asked once per distinct history
        (exact, see :func:`_history_classes`) and for both roles in one call.

        A policy that declares itself a pure function of its inputs (``Policy.pure``) is
        asked once per distinct question: the fallback rescores the same candidates with
        the footprints as boxes (:meth:`_physical`, the same policy and predictions), and
        :func:`_prediction_memo` returns a copy of the first answer bit for bit.
        """
        lib = self.cfg.library
        K, m, N = ego_states.shape[0], others.shape[0], lib.N
        if m == 0 or K == 0:
            return np.zeros((m, 2, K, N + 1, 2))
        memo = _prediction_memo(self.policy, self.cfg, ego_states, others, y_pred, ahead)
        if memo is not None and memo[3] is not None:
            return memo[3].copy()
        out = self._predict_interacting(ego_states, others, y_pred, ahead)
        if memo is not None:
            _PREDICTION_MEMO.store(self.policy, *memo[:3], out.copy())
        return out

    def _predict_interacting(self, ego_states, others, y_pred, ahead) -> np.ndarray:
        """:meth:`predict_interacting` without the memo (m, K > 0)."""
        lib = self.cfg.library
        K, m, N = ego_states.shape[0], others.shape[0], lib.N
        out = np.zeros((m, 2, K, N + 1, 2))
        classes = _history_classes(ego_states, N, self.policy.uses_ego_ax)
        guard = None
        if ahead is not None and np.isfinite(ahead[0]).any():
            guard = IDMParams(v0=np.inf, T=self.cfg.prediction.car_following_T)
        # Per role and vehicle, the state of each history class at the current tau.
        x = np.broadcast_to(others[None, :, None, 0], (2, m, 1)).copy()
        v = np.broadcast_to(others[None, :, None, 2], (2, m, 1)).copy()
        y = (np.broadcast_to(others[:, 1:2], (m, N + 1)) if y_pred is None
             else np.asarray(y_pred, dtype=float))
        inv_prev = np.zeros(K, dtype=np.intp)  # the single "empty history" class
        stacked = getattr(self.policy, "first_controls_stacked", None)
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
            pair[..., EGO_DIM + 1] = y[None, :, tau, None]
            pair[..., EGO_DIM + 2] = v
            if stacked is not None:  # both roles' rows as they lie, (2, m C, PAIR_DIM)
                acc = stacked(pair.reshape(2, m * C, PAIR_DIM)).reshape(2, m, C)
            else:
                acc_l, acc_f = self.policy.first_controls(pair[0].reshape(-1, PAIR_DIM),
                                                          pair[1].reshape(-1, PAIR_DIM))
                acc = np.stack([acc_l, acc_f]).reshape(2, m, C)
            if guard is not None:  # car following: the guard of the simulated game drivers
                xa = ahead[0][None, :, None] + ahead[1][None, :, None] * (tau * lib.dT)
                gap = xa - x - ahead[2][None, :, None]
                a_guard = idm_acceleration(v, gap, v - ahead[1][None, :, None], guard)
                acc = np.where(a_guard < 0, np.minimum(acc, a_guard), acc)
            x, v = longitudinal_step(x, v, acc, lib.dT, *lib.highway_v_limits)
            # (2, m, C) -> (m, 2, K): every candidate reads its class.
            out[:, :, :, tau + 1, 0] = x[:, :, inv].transpose(1, 0, 2)
            out[:, :, :, tau + 1, 1] = v[:, :, inv].transpose(1, 0, 2)
            inv_prev = inv
        return out

    def interacting_lateral(self, obs: Observation) -> tuple[np.ndarray, np.ndarray]:
        """Predicted lateral position and heading ``(m, N*sub+1)`` of each interacting
        vehicle on the fine grid t = 0, dt_fine, ..., N dT (:func:`predict_lateral` with
        the lateral velocity v sin(psi) of ``Observation.interacting_heading``): held in
        its lane unless it is observed changing lanes. The heading is the observed one
        while it moves sideways, 0 once held."""
        lib = self.cfg.library
        t = np.arange(lib.N * lib.substeps + 1) * lib.dt_fine
        inter, psi = obs.interacting, obs.interacting_heading
        y, moving = predict_lateral(inter[:, 1], inter[:, 2] * np.sin(psi), t, self.road,
                                    self.cfg.prediction.lateral_speed_threshold)
        return y, np.where(moving, psi[:, None], 0.0)

    # --------------------------------------------------------------------- step
    def step(self, obs: Observation) -> Plan:
        t0 = time.perf_counter()
        cfg, lib_cfg, road = self.cfg, self.cfg.library, self.road
        obs.check_plausible(cfg, road)
        beliefs = self._update_beliefs(obs)
        m = len(obs.interacting)

        # Score on the control-period samples. With the fine safety check the library is
        # built once on the 0.1 s grid and read at the control samples; without it only
        # the chosen plan is resampled finely.
        if cfg.controller.fine_safety_check:
            fine = build_ego_library(obs.ego, lib_cfg, road, dt=lib_cfg.dt_fine)
            lib = fine.precompute("heading", "speed").subsample(lib_cfg.substeps)
        else:
            fine, lib = None, build_ego_library(obs.ego, lib_cfg, road)
        sc = self._score(obs, beliefs, lib, fine)
        fallback = not sc.feasible.any()
        info = {"desired_speed": sc.desired_speed}
        if sc.keeps_room_any():
            choosable = self._choosable(sc, obs.ego)
            cv = int(np.argmax(np.where(choosable, sc.objective, -np.inf)))
            cv, probe = self._probe_roles(obs, beliefs, sc.preds, sc.objective, choosable, cv)
            if probe:
                info["probe"] = probe
        else:
            # No library candidate is feasible with the merge room: if the lane end is
            # what binds (some candidate cannot stop before it or touches the barrier)
            # and the ego has not merged, if every candidate has a predicted contact, or
            # if only the room is missing, add the emergency-braking candidates. Take, in
            # this order, the best feasible candidate that keeps the room (library
            # first, then emergency), the best feasible one without it
            # (info["room_relaxed"]: the room is a preference, ControllerConfig.merge_room),
            # else fall back (docs/design.md) to the safest of both sets, ranked
            # lexicographically.
            cands = [sc]
            if ((sc.wall_binds() and not _merged(obs.ego, road)) or sc.collision_binds()
                    or sc.feasible.any()):
                em_lib, em_fine, em_cfg = self._emergency_library(obs.ego)
                cands.append(self._score(obs, beliefs, em_lib, em_fine))
                cands[1].lib_cfg = em_cfg
            best, rear = None, None
            for j, c in enumerate(cands):
                if c.feasible.any():  # meets every constraint (with the room: level 2)
                    ok = self._choosable(c, obs.ego) if j == 0 else c.with_room()
                    level = 2 if c.keeps_room_any() else 1
                    key = (level, 1.0, 1.0, 1.0, 0.0, 0.0, 1.0, 1.0, np.inf, np.inf, 1,
                           float(np.max(np.where(ok, c.objective, -np.inf))))
                    i = int(np.argmax(np.where(ok, c.objective, -np.inf)))
                else:
                    physical = self._physical()
                    ahead = None
                    if rear is None:
                        rear = self.rear_in_lane(obs)
                    if rear.any():
                        obs_ahead, b_ahead = obs.without(rear), beliefs[~rear]
                        ahead = (physical._score(obs_ahead, b_ahead, c.lib, c.fine),
                                 self._score(obs_ahead, b_ahead, c.lib, c.fine))
                    keys = c.fallback_keys(physical._score(obs, beliefs, c.lib, c.fine),
                                           ahead)
                    i = int(np.lexsort(keys[::-1])[-1])
                    key = (0,) + tuple(float(k[i]) for k in keys)
                if best is None or key > best[0]:
                    best = (key, j, i)
            key, j, cv = best
            if j == 1:
                info["emergency"] = True
                info["library_scores"] = sc.diagnostics_arrays()
                sc = cands[1]
            # An emergency stop that meets every constraint is a feasible plan of the
            # extended candidate set, not a fallback.
            fallback = key[0] == 0
            if key[0] == 1:
                info["room_relaxed"] = True
        lib, fine = sc.lib, sc.fine
        chosen = int(sc.vi[cv])

        # Role-conditioned one-step predictions of the chosen plan feed the next update.
        for k, vid in enumerate(obs.interacting_ids):
            self._pending[vid] = sc.preds[k, :, cv, 1, :]
        n_prof = lib.n_profiles
        if fine is None:  # resample only the chosen trajectory (from its own library)
            fine_one = build_ego_library(obs.ego, sc.lib_cfg or lib_cfg, road,
                                         dt=lib_cfg.dt_fine, profile=chosen % n_prof)
            traj = fine_one.take(0, chosen // n_prof)
            plan_states = fine_one.plan_states()[0, chosen // n_prof]
        else:
            traj = fine.take(0, chosen)
            plan_states = np.stack([traj[name] for name in STATE_FIELDS], axis=-1)
        names = lateral_plan_names(obs.ego, cfg, road)
        objective, safety_prob, feasible = sc.diagnostics_arrays()
        if sc.ready is not None:  # the chosen plan ends ready to merge (terminal condition)
            info["ready"] = bool(sc.ready[cv])
        if sc.keeps_room is not None:
            # which candidates keep the merge room (the optimised variant's gap references)
            info["keeps_room"] = _scatter(sc.vi, sc.keeps_room, sc.K, False)
        diag = Diagnostics(
            time=obs.time,
            chosen=chosen,
            lateral_plan=names[chosen // n_prof],
            beliefs={vid: float(beliefs[k, 0]) for k, vid in enumerate(obs.interacting_ids)},
            objective=objective,
            safety_probability=safety_prob,
            feasible=feasible,
            fallback=fallback,
            predictions=sc.preds[:, :, cv],
            compute_time=0.0,
            n_interacting=m,
            info=info,
        )
        first = np.array([traj["a"][0], traj["delta"][0]])
        diag.compute_time = time.perf_counter() - t0
        return Plan(trajectory=traj, plan_states=plan_states, first_control=first,
                    diagnostics=diag, library=lib)

    def _choosable(self, sc: _Scores, ego) -> np.ndarray:
        """The feasible candidates the step may choose among: all of them, except that
        once the ego's centre is past the lane marking in a lane change under way, an abort
        is chosen only if no continuation is feasible (``ControllerConfig.abort_past_marking``).
        An abort there is a new lane change back into the dead-end acceleration lane; the
        comfort (s-zone) term of a car behind in the target lane made it the best
        candidate, and the ego merged, turned back and stopped at the wall (dense_slow and
        weaving: "successes" under the old classifier, e.g. dense_slow seed 0, episode 16).
        Aborts stay available as an escape when every continuation is infeasible. The
        candidates that keep the merge room come first (:meth:`_Scores.with_room`)."""
        choosable = feasible = sc.with_room()
        boundary = self.road.merge_boundary_y
        if (not self.cfg.controller.abort_past_marking and ego[LC_ELAPSED] >= 0
                and ego[1] < boundary):
            # Before the marking: abort@1 -- an abort that begins at the next control
            # sample -- with the centre past the marking by then is the same turn back into
            # the dead-end lane, planned one step ahead; the next step starts from its
            # lane keeping and is not held by the rule below (sampled, weaving seed 0,
            # episode 273: abort@1 at y = 1.0 m began at y = 3.1 m, and the ego passed a
            # hard-braking car on the acceleration-lane side as it cut in). Chosen only
            # if nothing else is feasible. A later abort (abort@2, ...) is still under
            # way at the next step, where the rule below prefers "continue" (refined-ipopt,
            # dense_slow seed 1, episode 541 merges that way).
            slot = sc.vi // sc.lib.n_profiles
            y_next = sc.lib.plan_states()[0, sc.vi, 1, 1]
            late = (slot == 2) & (y_next > boundary)
            kept = feasible & ~late
            if kept.any():
                choosable = kept
        elif not (self.cfg.controller.abort_past_marking or ego[LC_ELAPSED] < 0
                  or ego[1] < boundary):
            # Slot 0 mid lane change: "continue". (Extending the rule to lane keeping in the
            # acceleration lane after an abort has begun, i.e. preferring "change@0" there,
            # cost US-101 12:296 for refined-ipopt and -sqp: session 5, reverted.)
            cont = feasible & (sc.vi < sc.lib.n_profiles)
            choosable = cont if cont.any() else feasible
        if not self.cfg.controller.abort_from_target_lane and ego[LC_ELAPSED] >= 0:
            # An abort that begins with the footprint wholly in the target lane is a whole
            # lane change back, after which the bookkeeping counts the ego in the
            # acceleration lane again (ControllerConfig.abort_from_target_lane): the
            # escape of last resort. At a crawl it is also the only way to stop mid lane
            # change without driving sideways (aborts follow the travelled distance), so
            # it stays a candidate (optimised, weaving seed 0, episode 100).
            kept = choosable & ~self.late_aborts(ego, sc.lib)[sc.vi]
            if kept.any():
                choosable = kept
        if sc.ready is not None:
            # The terminal condition (ControllerConfig.terminal_lane_change, off) is a
            # preference among the feasible candidates, never a reason to fall back: as
            # a hard constraint (with braking_swerve) 7 % of the weaving steps fell
            # back and 3 of 1000 episodes collided there.
            preferred = choosable & sc.ready
            if preferred.any():
                return preferred
        return choosable

    def rear_in_lane(self, obs: Observation) -> np.ndarray:
        """Mask ``(m,)`` of the interacting vehicles wholly behind the ego in the ego's
        lane: the front of their footprint behind the rear of the ego's, their centre in
        the lane of the ego's centre (:meth:`MergeRoad.lane_of`). The fallback ranks the
        contacts with them last (:meth:`_Scores.fallback_keys`).

        Interacting vehicles only: the model itself has them respond to the ego (the
        game), while an environment vehicle is predicted at its own speed, deaf to the
        ego, and a contact predicted with it from behind is as credible as any other
        (US-101 18:352: a recorded, non-reactive car behind the ego in the acceleration
        lane ran into the ego that stopped for it when environment vehicles were masked
        too)."""
        g, road, inter = self.cfg.geometry, self.road, obs.interacting
        if len(inter) == 0:
            return np.zeros(0, bool)
        hl = _fill(obs.boxes("interacting", (0.0, 0.0)), g.footprint_half)[:, 0]
        return ((road.lane_of(inter[:, 1]) == road.lane_of(obs.ego[1]))
                & (inter[:, 0] + hl < obs.ego[0] - g.footprint_half[0]))

    def _physical(self) -> SampledLFGC:
        """This controller with the footprints as collision boxes (c-zone margins 0):
        scores the fallback's physical-contact keys (:meth:`_Scores.fallback_keys`).
        Shares the policy and the road; its own (unused) role estimators."""
        cached = getattr(self, "_physical_ctrl", None)
        if cached is None or cached[0] is not self.cfg or cached[1] is not self.policy \
                or cached[2].road is not self.road:
            g = self.cfg.geometry
            cfg = replace(self.cfg, geometry=replace(g, c_margin=(0.0, 0.0)))
            cached = self._physical_ctrl = (self.cfg, self.policy,
                                            SampledLFGC(cfg, self.road, self.policy))
        return cached[2]

    def emergency_config(self):
        """The library's :class:`~lfgc_opt.config.LibraryConfig` with its strongest
        braking level replaced by ``-ControllerConfig.emergency_decel`` (if stronger)."""
        lib_cfg = self.cfg.library
        levels = list(lib_cfg.accel_levels)
        weakest = int(np.argmin(levels))
        levels[weakest] = min(levels[weakest], -self.cfg.controller.emergency_decel)
        return replace(lib_cfg, accel_levels=tuple(levels))

    def emergency_stop(self, ego) -> EgoLibrary:
        """The emergency stop from planning state ``ego``: ``emergency_decel`` held over
        the horizon (the profile of :meth:`emergency_config` that holds its strongest
        level) with every lateral plan, on the 0.1 s grid: ``(1, L, T)``, slot 0 the stop
        in the lane. The same trajectories as those profiles of
        :meth:`_emergency_library`."""
        em_cfg = self.emergency_config()
        profiles = acceleration_profiles(em_cfg.accel_levels, em_cfg.N, em_cfg.ego_free_steps)
        stop = int(np.flatnonzero((profiles == min(em_cfg.accel_levels)).all(axis=1))[0])
        return build_ego_library(ego, em_cfg, self.road, dt=em_cfg.dt_fine,
                                 profile=stop).precompute("heading", "speed")

    def _emergency_library(self, ego):
        """Emergency-braking candidates: ``ego``'s library with its strongest braking
        level replaced by ``-ControllerConfig.emergency_decel`` (the defaults: levels
        -6, 0, +2 m/s^2). Only the profiles that start with the emergency level are
        valid: profile 0 holds it over the whole horizon -- the emergency stop, with
        every lateral plan (lane keeping: the stop in the lane); the others brake hard
        for one or two steps and then keep or regain speed (e.g. to let a car pass and
        merge behind it). Same layout as the library
        (lateral slot x profile), so indices and lateral-plan names carry over.
        Returns ``(control-sample library, fine library or None, its LibraryConfig)``."""
        lib_cfg = self.cfg.library
        em_cfg = self.emergency_config()
        levels = list(em_cfg.accel_levels)
        weakest = int(np.argmin(levels))
        # Only the profiles that brake hard from now on are new (the others start like
        # a library profile): those are built, then laid out in the library's slots
        # (the other slots are invalid copies), which keeps the cost at ~1/3.
        first = acceleration_profiles(levels, lib_cfg.N, lib_cfg.ego_free_steps)[:, 0]
        hard = np.flatnonzero(first == levels[weakest])
        n_prof, n_lat = len(first), lib_cfg.n_lateral_plans
        pos = np.zeros(n_prof, dtype=np.intp)
        pos[hard] = np.arange(len(hard))
        src = (np.arange(n_lat)[:, None] * len(hard) + pos[None, :]).ravel()
        ok = np.zeros(n_prof, bool)
        ok[hard] = True
        fine_cfg = self.cfg.controller.fine_safety_check
        small = build_ego_library(ego, em_cfg, self.road,
                                  dt=lib_cfg.dt_fine if fine_cfg else None, profile=hard)
        small.precompute("heading", "speed")
        full = EgoLibrary(times=small.times, valid=small.valid[:, src] & np.tile(ok, n_lat),
                          n_profiles=n_prof, bicycle=small.bicycle,
                          **{name: getattr(small, name)[:, src] for name in STATE_FIELDS})
        for name in ("speed", "_course_and_curvature", "steering", "heading"):
            value = small.__dict__[name]
            full.__dict__[name] = (tuple(a[:, src] for a in value) if isinstance(value, tuple)
                                   else value[:, src])
        if fine_cfg:
            return full.subsample(lib_cfg.substeps), full, em_cfg
        return full, None, em_cfg

    def _score(self, obs: Observation, beliefs, lib: EgoLibrary, fine) -> _Scores:
        """Objective, S_safe parts and feasibility of the valid candidates of ``lib``
        (control samples) and ``fine`` (the same library on the 0.1 s grid, or None)."""
        valid = lib.valid[0]
        K = valid.shape[0]
        # Work on the valid candidates only (padded slots are copies; after the merge
        # only 27 of 162 remain); map back to the K slots for the diagnostics.
        vi = np.flatnonzero(valid)
        rows = slice(None) if len(vi) == K else vi
        fine_poses = None if fine is None else (
            fine.x[0, rows, 1:], fine.y[0, rows, 1:], fine.heading[0, rows, 1:],
            fine.speed[0, rows, 1:], fine.times[1:])
        terms = self.score_candidates(obs, beliefs, lib.plan_states()[0, rows],
                                      lib.heading[0, rows], lib.speed[0, rows], lib.times,
                                      fine_poses)
        return _Scores(lib=lib, fine=fine, vi=vi, K=K, **terms)

    def late_aborts(self, ego, lib: EgoLibrary) -> np.ndarray:
        """Mask ``(K,)`` of the aborts of a lane change under way (``ego`` mid lane change)
        that begin with the ego's footprint wholly in the target lane: ``abort@j`` (slot
        1 + j, :func:`lateral_plan_names`) whose centre at t = j dT is at least the
        footprint's half width past the merge boundary
        (``ControllerConfig.abort_from_target_lane``; :meth:`_choosable` takes them only
        if nothing else is feasible). ``lib``: one planning state's library on any grid of
        the horizon. All False outside a lane change."""
        K = lib.valid.shape[1]
        if ego[LC_ELAPSED] < 0:
            return np.zeros(K, bool)
        N, P = self.cfg.library.N, lib.n_profiles
        slot = np.arange(K) // P
        aborts = (slot >= 1) & (slot <= N)
        per_period = (len(lib.times) - 1) // N  # samples per control period
        start = np.clip(slot - 1, 0, N - 1) * per_period  # abort@j begins at t = j dT
        y_start = lib.y[0, np.arange(K), start]
        inside = y_start - self.cfg.geometry.footprint_half[1] >= self.road.merge_boundary_y
        return aborts & inside

    def score_candidates(self, obs: Observation, beliefs, ego_ctrl, heading, speed, times,
                         fine=None) -> dict:
        """Eq. (22) `eq:opt_expect_reward` objective and S_safe terms of ``Kv`` ego plans.

        ``ego_ctrl`` ``(Kv, N+1, 8)`` planning states, ``heading`` / ``speed``
        ``(Kv, N+1)`` at the control ``times`` ``(N+1,)``; ``fine``: ``(x, y, psi, v,
        t)`` on the 0.1 s grid without t = 0 (``(Kv, T)`` each, ``t`` ``(T,)``) or None.
        One definition for the sampled library and for any other plan scored against
        it (the optimised variant's NLP solutions). Returns the fields of
        :class:`_Scores` other than the library bookkeeping.
        """
        cfg, lib_cfg, road = self.cfg, self.cfg.library, self.road
        g, w = cfg.geometry, cfg.reward
        m = len(obs.interacting)
        N = lib_cfg.N
        after = slice(1, None)
        ex, ey = ego_ctrl[:, after, 0], ego_ctrl[:, after, 1]
        epsi, ev = heading[:, after], speed[:, after]
        lam = discount_weights(w, N)

        # S_safe's road part on the grid that is checked (the fine grid with the fine
        # safety check: between two control samples a lane change can swing the c-zone
        # past the lane end): the footprint within the road edges and the c-zone clear of
        # the end barrier (reward.road_status); kinematic feasibility |psi| <= psi_max
        # (no sideways driving at low speed; the bound includes t = 0, where the plan's
        # heading depends on its first command through the path curvature); the
        # stop-before-the-end rule.
        if fine is None:
            gx, gy, gpsi, gv = ex, ey, epsi, ev
        else:
            fx, fy, fpsi, fv, ft = fine
            gx, gy, gpsi, gv = fx, fy, fpsi, fv
        edges, end_hit = road_status(gx, gy, gpsi, g, road)
        # r2 at the control samples (every sub-th fine sample).
        on_road = edges & ~end_hit
        sub = lib_cfg.substeps
        if fine is not None:
            on_road = on_road[:, sub - 1::sub]
        v_des = desired_speed(obs, cfg, road)
        own = own_step_reward(ex, ey, ev, epsi, cfg, road, v_des, on_road=on_road)
        objective = max(m, 1) * (own @ lam)
        heading_ok = (np.abs(heading) <= lib_cfg.psi_max).all(axis=1)
        if fine is not None:
            heading_ok &= (np.abs(fpsi) <= lib_cfg.psi_max).all(axis=1)
            # The course between fine samples, as the simulator judges the motion: the
            # heading of a sample below STOPPED_SPEED is held, so a (slow) lane change
            # that brakes to walking pace would move sideways unseen by the check above.
            # Every fine step longer than 1 mm must keep |dy| <= tan(psi_max) dx.
            heading_ok &= course_within_bound(fx, fy, ego_ctrl[:, :1, 0], ego_ctrl[:, :1, 1],
                                              lib_cfg.psi_max)
        edges_ok = edges.all(axis=1) & heading_ok
        barrier_clear = ~end_hit.any(axis=1)
        # The stop rule with the plain margin is a constraint (S_safe); the merge room of
        # the waiting states (stop_margins) is a preference among the feasible
        # candidates (keeps_room, _choosable): it serves the merge, not safety, and must
        # never leave the ego without a feasible plan (weaving seed 0, episode 119).
        keeps_room = room_excess = None
        if cfg.controller.stop_before_end:
            cc = cfg.controller
            body = (0.0, 0.0) if cc.lane_end_commit == "centre" else g.footprint_half
            margin = stop_margins(obs.ego, ego_ctrl[:, :, LC_ELAPSED], gx.shape[1], cfg, road)
            excess = road.resting_excess(gx, gy, gpsi, gv, cc.emergency_decel, body,
                                         g.c_half, max_margin=float(np.max(margin)))
            overshoot = np.maximum(excess.max(axis=1) + cc.stop_margin, 0.0)
            if np.ndim(margin):
                room_excess = (excess + margin).max(axis=1)
                keeps_room = room_excess <= 0.0
        else:
            overshoot = np.zeros(len(edges_ok))
        road_safe = edges_ok & barrier_clear & (overshoot <= 0.0)

        self._ego_ctrl = ego_ctrl
        lat = self.interacting_lateral(obs)  # (m, N*sub+1) y and heading
        preds = self.predict_interacting(ego_ctrl, obs.interacting, lat[0][:, ::sub],
                                         self.vehicles_ahead(obs))  # (m, 2, Kv, N+1, 2)
        fine_poses = None if fine is None else (fx, fy, fpsi)
        # pair_safe = sum_k sum_l P_k(l) 1[no collision]; the chance constraint's sum also
        # needs the road part of S_safe, which does not depend on k or l.
        pair_safe, pen, first_pair = self._interacting_safety(obs, beliefs, preds, ex, ey,
                                                              epsi, fine_poses, lat)
        safety_prob = pair_safe * road_safe
        objective -= pen
        env_safe, env_pen, first_env = self._environment_safety(
            obs, ex, ey, epsi, np.asarray(times)[after],
            None if fine is None else (fx, fy, fpsi, ft))
        objective -= env_pen

        eps = cfg.controller.epsilon
        feasible = road_safe & env_safe & (safety_prob >= m - eps - 1e-12)
        ready = (lane_change_completable(ego_ctrl[:, -1], obs, beliefs, preds, lat[0][:, -1],
                                         cfg, road, waiting=cfg.controller.terminal_waiting)
                 if cfg.controller.terminal_lane_change else None)
        return dict(ready=ready, objective=objective, pair_safe=pair_safe, env_safe=env_safe,
                    edges_ok=edges_ok, barrier_clear=barrier_clear, overshoot=overshoot,
                    safety_prob=safety_prob, feasible=feasible, preds=preds,
                    desired_speed=v_des, first_conflict=np.minimum(first_pair, first_env),
                    motion_ok=heading_ok, keeps_room=keeps_room, room_excess=room_excess)

    def _probe_roles(self, obs, beliefs, preds, objective, feasible, cv):
        """Role ambiguity (:class:`~lfgc_opt.config.RoleProbeConfig`): if a vehicle
        alongside has had an ambiguous belief that did not move although neither role
        predicted its motion, with its two roles predicted alike under the plan ``cv``,
        for ``persist`` steps, take the feasible candidate (safe under both roles) within
        ``max_cost`` of the best objective under which the roles' predictions separate
        most, or else the clearest speed-up, so that the next observations tell the roles
        apart instead of both waiting. Returns ``(cv, info)``; ``info`` is None when the
        choice is unchanged."""
        pc, g = self.cfg.probe, self.cfg.geometry
        m = len(obs.interacting)
        ego = obs.ego
        if (not pc.enabled or m == 0 or ego[LC_ELAPSED] >= 0
                or round(ego[LANE]) != self.road.merge_lane):
            self._probing.clear()
            return cv, None
        ids = obs.interacting_ids
        moved = np.array([abs(beliefs[k, 0] - self._prev_belief.get(vid, np.inf))
                          for k, vid in enumerate(ids)])
        unexplained = np.array([self._unexplained.get(vid, 0.0) for vid in ids])
        s_oth = _fill(obs.boxes("interacting", g.s_margin), g.s_half)
        alongside = np.abs(obs.interacting[:, 0] - ego[0]) < g.s_half[0] + s_oth[:, 0]
        ambiguous = (beliefs.min(axis=1) >= pc.ambiguity) & alongside
        if not ambiguous.any():  # the common case: nothing to do (and nothing to keep)
            self._stuck_steps.clear()
            self._probing.clear()
            return cv, None
        est = self.cfg.estimator
        # (m, Kv): how far the two roles' predictions drift apart, in sigma units.
        d = np.abs(preds[:, 0, :, 1:] - preds[:, 1, :, 1:])
        sep = np.maximum(d[..., 0] / est.sigma_x, d[..., 1] / est.sigma_v).max(axis=-1)
        now = (ambiguous & (moved < pc.stuck) & (unexplained >= pc.unexplained)
               & (sep[:, cv] < pc.min_separation))
        # A speed-up probe that the vehicle kept up with (it did not fall back by
        # ``fall_back`` relative to the ego over the period) shows it is not yielding:
        # that vehicle is not probed again, the ego returns to its normal choice.
        dx = obs.interacting[:, 0] - ego[0]
        for k, vid in enumerate(ids):
            last = self._probe_dx.get(vid)
            if vid in self._probing and last is not None and dx[k] > last - pc.fall_back:
                self._probe_done.add(vid)
        ambiguous &= np.array([vid not in self._probe_done for vid in ids])
        # Only a persistent ambiguity (``persist`` consecutive steps) starts a probe; it
        # continues while the vehicle stays alongside with an ambiguous belief (once the
        # ego speeds up, a driver that keeps its speed is nearly "explained" by the
        # roles' common prediction, but still not identified).
        self._stuck_steps = {vid: self._stuck_steps.get(vid, 0) + 1
                             for k, vid in enumerate(ids) if now[k]}
        self._probing = {vid for k, vid in enumerate(ids) if ambiguous[k] and (
            vid in self._probing or self._stuck_steps.get(vid, 0) >= pc.persist)}
        self._probe_dx = {}
        stuck = np.array([vid in self._probing for vid in ids])
        if not stuck.any():
            return cv, None
        score = np.minimum(sep[stuck], pc.cap).sum(axis=0)
        cheap = feasible & (objective >= objective[cv] - pc.max_cost)
        ok = cheap & (score >= pc.min_separation)
        info = {"vehicles": [obs.interacting_ids[k] for k in np.flatnonzero(stuck)]}
        if ok.any():  # a plan under which the roles' predictions differ
            key, info["kind"] = np.where(ok, score, -1.0), "separate"
        else:
            # The models cannot tell the roles apart under any safe plan (e.g. both
            # predict the same acceleration alongside): a clear speed-up, which takes the
            # ego out from alongside; a yielding driver lets it ahead (and then the roles
            # separate), a leader speeds up with it. Waiting (the paper's choice) lets
            # a yielding driver wait too, until the lane end.
            ok = cheap
            v2 = np.hypot(*(ego_ctrl[:, 2, [2, 3]].T)) if (ego_ctrl := self._ego_ctrl
                                                           ) is not None else None
            if v2 is None:
                return cv, None
            key, info["kind"] = np.where(ok, v2, -np.inf), "speed_up"
            self._probe_dx = {vid: float(dx[k]) for k, vid in enumerate(ids) if stuck[k]}
        best = int(np.lexsort((np.where(ok, objective, -np.inf), key))[-1])
        if best == cv:
            return cv, None
        info.update(separation=float(score[best]),
                    objective_cost=float(objective[cv] - objective[best]))
        return best, info

    def _interacting_safety(self, obs, beliefs, preds, ex, ey, epsi, fine, lat=None):
        """Eqs. (23)-(25) (after `eq:opt_expect_reward`) terms of the interacting vehicles for
        the candidates ``(Kv, N)``.

        Returns ``pair_safe`` = sum_k sum_l P_k(l) 1[the c-zones never overlap] and the
        expected discounted penalty sum_k sum_l P_k(l) sum_tau lambda^tau (w1 r1 + w5 r5).
        ``fine``: ``(fx, fy, fpsi)`` on the 0.1 s grid (collisions also tested there) or
        None. ``lat``: the vehicles' predicted lateral position and heading on the fine
        grid (:meth:`interacting_lateral`; default: computed from ``obs``). A vehicle
        predicted in a lane change is tested at its predicted y of every sample, with the
        axis-aligned box around its rotated box (:func:`_aabb`).
        """
        cfg = self.cfg
        g, w, lib_cfg = cfg.geometry, cfg.reward, cfg.library
        m, Kv = preds.shape[0], ex.shape[0]
        if m == 0:
            return np.zeros(Kv), np.zeros(Kv), np.full(Kv, np.inf)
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
        # Each vehicle's lateral position and heading at the same columns.
        yk, pk = self.interacting_lateral(obs) if lat is None else lat
        # A vehicle predicted in the acceleration lane stops at its end (the wall): its
        # predicted x is capped there (fine grid t = 0..N dT, (m, 1, 1, T)).
        half_len = _fill(obs.boxes("interacting", (0.0, 0.0)), g.footprint_half)[:, 0]
        cap = self.road.lane_end_cap(yk, half_len[:, None])[:, None, None, :]
        first_cols = slice(sub, None, sub) if fine is None else slice(1, None)
        yk = np.concatenate([yk[:, first_cols], yk[:, sub::sub]], axis=1)  # (m, nc + N)
        pk = np.concatenate([pk[:, first_cols], pk[:, sub::sub]], axis=1)
        # The intervals depend on vehicle k only through its lateral path and boxes:
        # computed once per distinct key (the target-lane vehicles usually share one).
        keys = [np.concatenate([yk[k], pk[k], c_oth[k], s_oth[k]]).tobytes()
                for k in range(m)]
        index = {key: i for i, key in enumerate(dict.fromkeys(keys))}
        which = np.array([index[key] for key in keys])
        lo, hi = (np.empty((len(index), Kv, nc + N)) for _ in range(2))
        for k in {u: k for k, u in enumerate(which)}.values():  # one vehicle per key
            boxes = ([_aabb(*box, pk[k]) for box in (c_oth[k], s_oth[k])] if pk[k].any()
                     else (c_oth[k], s_oth[k]))
            half_other = tuple(np.where(is_c, hc, hs) for hc, hs in zip(*boxes))
            lo[which[k]], hi[which[k]] = overlap_interval(yk[k] - ys, psis, half_self,
                                                          half_other)
        ctrl = slice(nc - N, nc) if fine is None else slice(sub - 1, nc, sub)
        lo_c, hi_c = lo[:, :, ctrl], hi[:, :, ctrl]
        lo_s, hi_s = lo[:, :, nc:], hi[:, :, nc:]
        if fine is not None:
            fx = fine[0]
            lo_f, hi_f = lo[:, :, :nc], hi[:, :, :nc]
        sel = (which, None)  # (m, 1, Kv, T) against (m, 2, Kv, T)
        dx = np.minimum(preds[:, :, :, 1:, 0], cap[..., sub::sub]) - ex
        coll = (dx > lo_c[sel]) & (dx < hi_c[sel])
        szone = (dx > lo_s[sel]) & (dx < hi_s[sel])
        pen = np.einsum("kr,kri->i", beliefs, (w.w_collision * coll + w.w_szone * szone) @ lam)
        hit = coll.any(axis=-1)
        possible = beliefs > 0.0  # (m, 2): hypotheses of positive probability
        contact = coll[possible].any(axis=0)  # (Kv, N) at the control samples
        t_contact = lib_cfg.dT * np.arange(1, N + 1)
        if fine is not None:
            pxf = np.minimum(fine_positions(preds[..., 0], preds[..., 1], lib_cfg.dT, sub,
                                            lib_cfg.highway_v_limits), cap)
            dxf = pxf[..., 1:] - fx
            coll_f = (dxf > lo_f[sel]) & (dxf < hi_f[sel])
            hit |= coll_f.any(axis=-1)
            contact = coll_f[possible].any(axis=0)  # (Kv, T), the control samples included
            t_contact = lib_cfg.dt_fine * np.arange(1, contact.shape[1] + 1)
        return (np.einsum("kr,kri->i", beliefs, (~hit).astype(float)), pen,
                _first_time(contact, t_contact))

    def _environment_safety(self, obs, ex, ey, epsi, times, fine):
        """Environment vehicles (:func:`predict_environment`): (clear of every one on the
        control samples and, with ``fine``, on the 0.1 s grid; discounted penalty).
        A vehicle predicted in a lane change is tested at its predicted y of every
        sample with the axis-aligned box around its rotated box (:func:`_aabb`); its
        comfort (s-zone) term counts at the samples where it is predicted in the ego's
        lane, e.g. once it has entered the acceleration lane behind the ego."""
        g, w = self.cfg.geometry, self.cfg.reward
        Kv = ex.shape[0]
        none = np.ones(Kv, bool), np.zeros(Kv), np.full(Kv, np.inf)
        # The environment vehicles at constant speed, and the braking hypotheses of the
        # vehicles measured braking hard (ControllerConfig.hard_braking): hard
        # constraints only (no comfort term; an interacting one has its penalty already).
        hyp = configured_hypotheses(obs, self.cfg, self.road)
        env = np.concatenate([obs.environment, hyp.rows])
        if len(env) == 0:
            return none
        accel = np.concatenate([np.zeros(len(obs.environment)), hyp.accel])
        comfort = np.arange(len(env)) < len(obs.environment)
        lam = discount_weights(w, self.cfg.library.N)
        thr = self.cfg.prediction.lateral_speed_threshold
        road = self.road

        def boxes(margin, default):
            return _fill(np.concatenate([obs.boxes("environment", margin),
                                         hyp.boxes(obs, margin)]), default)

        c_env, s_env = boxes(g.c_margin, g.c_half), boxes(g.s_margin, g.s_half)
        # Exact culling: a vehicle whose boxes cannot reach any candidate's boxes at any
        # time of the horizon changes nothing (recorded traffic has dozens of them).
        ego_x, ego_y = (ex, ey) if fine is None else fine[:2]
        t_end = (times if fine is None else fine[3])[-1]
        near = environment_in_reach(env, np.maximum(c_env, s_env),
                                    (ego_x.min(), ego_x.max()), (ego_y.min(), ego_y.max()),
                                    t_end, np.maximum(g.c_half, g.s_half), road, thr, accel)
        if not near.any():
            return none
        env, c_env, s_env = env[near], c_env[near], s_env[near]
        accel, comfort = accel[near], comfort[near]
        half_len = boxes((0.0, 0.0), g.footprint_half)[near, 0]

        def overlaps(x, y, psi, pred, half_self, half_env):
            px, py, ppsi = pred  # (e, T) each, predict_environment at the samples of x
            half = _aabb(half_env[:, 0, None], half_env[:, 1, None], ppsi)
            return boxes_overlap_aligned(px, py, half, x, y, psi, half_self)

        pred = predict_environment(env, times, road, thr, half_len, accel)
        c = overlaps(ex, ey, epsi, pred, g.c_half, c_env)  # (e, Kv, N)
        s = overlaps(ex, ey, epsi, pred, g.s_half, s_env)
        py = pred[1][:, None, :]
        # The comfort (s-zone) term counts against vehicles in the lane the ego is in at
        # that sample; vehicles in other lanes constrain only through the hard collision
        # test (a wide truck one lane over must not forbid the target lane).
        s &= (road.lane_of(ey)[None] == road.lane_of(py)) & comfort[:, None, None]
        pen = ((w.w_collision * c * comfort[:, None, None] + w.w_szone * s) @ lam).sum(axis=0)
        contact, t_contact = c.any(axis=0), np.asarray(times, dtype=float)  # (Kv, N)
        clear = ~contact.any(axis=1)
        if fine is not None:
            fx, fy, fpsi, ft = fine
            pred = predict_environment(env, ft, road, thr, half_len, accel)
            contact = overlaps(fx, fy, fpsi, pred, g.c_half, c_env).any(axis=0)  # (Kv, T)
            t_contact = np.asarray(ft, dtype=float)
            clear &= ~contact.any(axis=1)
        return clear, pen, _first_time(contact, t_contact)


def environment_in_reach(env: np.ndarray, env_half: np.ndarray, x_range, y_range,
                         t_end: float, ego_half, road: MergeRoad | None = None,
                         threshold: float = PredictionConfig().lateral_speed_threshold,
                         accel=None) -> np.ndarray:
    """Exact culling of environment vehicles: ``(e,)`` bool, False for a vehicle whose box
    cannot touch an ego box with its centre in ``x_range`` x ``y_range`` (any heading) at
    any time in [0, ``t_end``] of its prediction (:func:`predict_environment`, monotone in
    time in x and in y, so its end points bound it; a vehicle predicted in a lane change
    is rotated by at most its observed |psi|, so its box fits in
    (hx + hy |sin psi|, hy + hx |sin psi|)).

    ``env_half``: ``(e, 2)`` half [length, width] of each vehicle's largest box;
    ``ego_half``: the ego's largest half [length, width] (its circumradius is used). Shared
    by the sampled controller (the ranges of all candidates) and the refinement NLP (the
    ego's reachable set), so both drop exactly the vehicles that cannot matter.
    ``accel``: braking hypotheses (:func:`predict_environment`), also monotone in time.
    """
    env = np.reshape(env, (-1, 4))
    x_env, y_env, psi_env = predict_environment(env, [0.0, t_end], road, threshold,
                                                accel=accel)  # (e, 2)
    r_ego = float(np.hypot(*ego_half))
    hx, hy = np.asarray(env_half, dtype=float).reshape(-1, 2).T
    sin = np.abs(np.sin(psi_env[:, 0]))
    hx, hy = hx + hy * sin, hy + hx * sin
    return ((x_env.max(axis=1) + hx + r_ego > x_range[0])
            & (x_env.min(axis=1) - hx - r_ego < x_range[1])
            & (y_env.max(axis=1) + hy + r_ego > y_range[0])
            & (y_env.min(axis=1) - hy - r_ego < y_range[1]))




_BOUNDS_CACHE: dict = {}


def _plausible_bounds(cfg: LFGCConfig, road: MergeRoad):
    """Per-column [low, high] of the interacting ``(m, 3)`` and environment ``(e, 4)`` rows
    accepted by :meth:`Observation.check_plausible`, and the heading bound; cached per
    (cfg, road) object pair."""
    key = (id(cfg), id(road))
    hit = _BOUNDS_CACHE.get(key)
    if hit is not None and hit[0] is cfg and hit[1] is road:
        return hit[2]
    tol = SPEED_TOLERANCE
    v_hi = OTHER_SPEED_FACTOR * cfg.library.highway_v_limits[1] + tol
    y_lo, y_hi = road.y_min - road.lane_width, road.y_max + road.lane_width
    psi = 0.5 * np.pi * (1 - 1e-12)
    b_int = (np.array([-MAX_ROAD_EXTENT, y_lo, -tol]), np.array([MAX_ROAD_EXTENT, y_hi, v_hi]))
    b_env = (np.array([-MAX_ROAD_EXTENT, -MAX_ROAD_EXTENT, -tol, -psi]),
             np.array([MAX_ROAD_EXTENT, MAX_ROAD_EXTENT, v_hi, psi]))
    out = (b_int, b_env, psi)
    if len(_BOUNDS_CACHE) > 64:
        _BOUNDS_CACHE.clear()
    _BOUNDS_CACHE[key] = (cfg, road, out)
    return out


def lane_change_completable(end, obs: Observation, beliefs, preds, y_end, cfg: LFGCConfig,
                            road: MergeRoad, step: float = 0.5,
                            waiting: bool = True) -> np.ndarray:
    """``(Kv,)`` True where the candidate ends the horizon ready to merge: a terminal
    condition of the MPC (beyond the paper, whose eq. (22) `eq:opt_expect_reward` looks
    only N dT ahead). Candidates that have merged by t = N dT always pass; with
    ``waiting`` False, so do those not in a lane change at t = N dT.

    ``end`` ``(Kv, 8)``: the candidates' planning states at t = N dT. One still in the
    acceleration lane must end beside a free stretch of the target lane (tested at t = N dT);
    one whose lane change is under way there, with ``lc_elapsed`` = e, must be able to
    complete it: over the ``T_lc - e`` left (samples ``step`` s apart, from 0) the ego is
    taken at the centre of its target lane, at its end speed,
    and every vehicle at its predicted end position and speed (interacting: under each
    role with probability above epsilon / m, the per-candidate predictions ``preds``
    ``(m, 2, Kv, N+1, 2)``, lateral position ``y_end`` ``(m,)``; environment: constant
    speed). The c-zones must not overlap. Why: a lane change that starts in the last
    control period has only its first second inside the horizon, so next to a vehicle
    driving alongside it is always "feasible" and always postponed (``change@3`` chosen
    again every step; dense_slow seed 0, episode 32 rode beside a car for 12 s and
    stopped at the lane end); and a plan that keeps the ego alongside a car leaves it no
    merge at the next step either, so plans that open a gap beside it are preferred."""
    g, lib = cfg.geometry, cfg.library
    ok = np.ones(len(end), bool)
    elapsed = end[:, LC_ELAPSED]
    changing = elapsed >= 0.0
    tested = end[:, LANE] < road.target_lane  # still to merge from the acceleration lane
    if not waiting:
        tested &= changing
    if not tested.any():
        return ok
    remaining = np.where(tested, np.where(changing, np.maximum(lib.T_lc - elapsed, 0.0), 0.0),
                         -1.0)
    tau = np.arange(0.0, lib.T_lc + 1e-9, step)  # (S,)
    active = tau <= remaining[:, None] + 1e-9  # (Kv, S)
    xe = end[:, X:X + 1] + end[:, VX:VX + 1] * tau  # (Kv, S)
    ye = road.lane_center(end[:, LANE] + 1.0)[:, None]  # (Kv, 1)
    hl, hw = g.c_half
    m = len(obs.interacting)
    if m:
        c_oth = _fill(obs.boxes("interacting", g.c_margin), g.c_half)[:, None, None, None, :]
        xk = preds[:, :, :, -1, :1] + preds[:, :, :, -1, 1:2] * tau  # (m, 2, Kv, S)
        hit = ((np.abs(xk - xe) < hl + c_oth[..., 0])
               & (np.abs(np.reshape(y_end, (m, 1, 1, 1)) - ye) < hw + c_oth[..., 1])
               & active).any(axis=-1)  # (m, 2, Kv)
        included = beliefs > cfg.controller.epsilon / m
        ok &= ~(hit & included[:, :, None]).any(axis=(0, 1))
    env = obs.environment
    if len(env):
        x, y, _ = predict_environment(env, [lib.N * lib.dT], road,
                                      cfg.prediction.lateral_speed_threshold)
        vx = env[:, 2] * np.cos(env[:, 3])
        c_env = _fill(obs.boxes("environment", g.c_margin), g.c_half)[:, None, None, :]
        xk = (x[:, 0, None] + vx[:, None] * tau)[:, None, :]  # (e, 1, S)
        hit = ((np.abs(xk - xe) < hl + c_env[..., 0])
               & (np.abs(y[:, 0, None, None] - ye) < hw + c_env[..., 1]) & active).any(axis=-1)
        ok &= ~hit.any(axis=0)
    return ok


def stop_margins(ego, lc_elapsed, n_grid: int, cfg: LFGCConfig, road: MergeRoad):
    """The room [m] each checked state of each candidate must leave between its resting
    point and the lane end (the ``margin`` of :meth:`MergeRoad.stop_overshoot`).

    ``ControllerConfig.stop_margin`` everywhere, and on the *waiting* states -- those
    followed by lane keeping at the next control sample (``lc_elapsed`` ``(Kv, N+1)`` of
    the candidates' control samples < 0: no lane change under way, or back in the lane
    after an abort) -- at least ``ControllerConfig.merge_room``: an ego that waits for a
    gap must come to rest where a lane change from a standstill still fits before the
    end (a 5 m car needs ~18 m: docs/design.md, "Room to merge from rest"). The states of
    a lane change under way keep the plain margin: the lane change is what uses that
    room. The merge room never asks for more than the ego can still brake for at the
    library's strongest deceleration from where it is now (an ego that is already past
    that point keeps what is left), so it never makes the current state infeasible.
    Returns a scalar or an ``(Kv, n_grid)`` array (``n_grid`` checked states after t = 0,
    on the control samples or the fine grid).
    """
    cc = cfg.controller
    if cc.merge_room <= cc.stop_margin:
        return cc.stop_margin
    decel = -min(cfg.library.accel_levels)
    rest_now = ego[0] + cfg.geometry.c_half[0] + ego[VX] ** 2 / (2.0 * decel) if decel > 0 \
        else np.inf
    room = min(cc.merge_room, max(road.accel_lane_end - rest_now, cc.stop_margin))
    N = lc_elapsed.shape[1] - 1
    sub = n_grid // N
    # the control sample at or after each checked state (fine sample f -> ceil(f / sub))
    nxt = (np.arange(1, n_grid + 1) + sub - 1) // sub
    waiting = lc_elapsed[:, nxt] < 0
    return np.where(waiting, room, cc.stop_margin)


def desired_speed(obs: Observation, cfg: LFGCConfig, road: MergeRoad) -> float:
    """The ego's desired speed v_des of this step (r4 of eq. (3) `eq:reward`), by the rule of
    :class:`~lfgc_opt.config.DesiredSpeedConfig`: with ``rule = "traffic"``,
    min(v_free, median v cos(psi) of the vehicles observed in the target lane within
    ``traffic_range`` of the ego), v_free = ``RewardConfig.ego_desired_speed`` if no
    vehicle is observed there; with ``rule = "fixed"``, v_free."""
    v_free = cfg.reward.ego_desired_speed
    rule = cfg.desired_speed
    if rule.rule == "fixed":
        return float(v_free)
    inter, env = obs.interacting, obs.environment
    x = np.concatenate([inter[:, 0], env[:, 0]])
    y = np.concatenate([inter[:, 1], env[:, 1]])
    v = np.concatenate([inter[:, 2] * np.cos(obs.interacting_heading),
                        env[:, 2] * np.cos(env[:, 3])])
    near = (road.lane_of(y) == road.target_lane) & (np.abs(x - obs.ego[0])
                                                     <= rule.traffic_range)
    if not near.any():
        return float(v_free)
    return float(min(v_free, _median(v[near])))


def _median(a: np.ndarray) -> float:
    """``np.median`` of a short 1-D array, bit for bit (the mean of the two middle values
    for an even count), without its generic machinery (~15 us a call)."""
    s = np.sort(a)
    n = len(s)
    return s[n // 2] if n % 2 else (s[n // 2 - 1] + s[n // 2]) / 2.0


def predict_lateral(y, vy, times, road: MergeRoad,
                    threshold: float = PredictionConfig().lateral_speed_threshold):
    """Lateral positions ``(n, T)`` at ``times`` ``(T,)`` of vehicles at ``y`` ``(n,)``
    moving sideways at ``vy`` ``(n,)`` [m/s], and a mask ``(n, T)`` of the samples at which
    each is still moving sideways.

    A vehicle with |vy| <= ``threshold`` keeps its lateral position (eq. (4) `eqn:double_int`, the
    paper's highway vehicles). Above it the vehicle is changing lanes: it moves at the observed
    lateral velocity until it reaches the centre of the next lane in its direction of
    motion (from y = 1.0 m moving left: lane 1, from exactly a lane centre: the lane
    beside it), then it is held there. Target lanes are clipped to the road's lanes
    (acceleration lane 0 .. main lane n); a vehicle already beyond the outermost centre in
    its direction of motion is held. The model is deliberately simple: constant lateral
    velocity is what the observation supports (no lateral acceleration is observed), and
    the hold at the lane centre keeps it from drifting off the road over the horizon.
    """
    y = np.asarray(y, dtype=float).reshape(-1, 1)
    vy = np.asarray(vy, dtype=float).reshape(-1, 1)
    t = np.asarray(times, dtype=float).reshape(1, -1)
    f = y / road.lane_width
    lane = np.where(vy > 0, np.floor(f) + 1.0, np.ceil(f) - 1.0)
    target = road.lane_center(np.clip(lane, 0, road.n_main_lanes))
    dist = target - y
    moving = (np.abs(vy) > threshold) & (dist * vy > 0)
    speed = np.where(moving, np.abs(vy), 0.0)
    travel = np.minimum(speed * t, np.abs(dist))
    with np.errstate(divide="ignore", invalid="ignore"):
        arrival = np.where(moving, np.abs(dist) / np.where(moving, speed, 1.0), 0.0)
    return y + np.sign(dist) * travel, moving & (t < arrival)


def predict_environment(env: np.ndarray, times, road: MergeRoad | None = None,
                        threshold: float = PredictionConfig().lateral_speed_threshold,
                        half_length=None, accel=None,
                        ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Environment vehicles ``(e, 4)`` rows [x, y, v, psi] predicted at ``times`` ``(T,)``:
    constant speed -- eq. (4) `eqn:double_int` with zero acceleration -- at the observed
    longitudinal velocity v cos(psi); laterally :func:`predict_lateral` with the lateral velocity
    v sin(psi): held in the lane (psi = 0, the highway vehicles' model) unless it exceeds
    ``threshold``, then a lane change to the next lane centre at the observed heading,
    held there. Returns x, y, psi, each ``(e, T)``. ``road``: the lane geometry (default
    :class:`~lfgc_opt.road.MergeRoad`). ``half_length`` ``(e,)``: half footprint lengths;
    given, a vehicle predicted in the acceleration lane stops at its end (x capped by
    :meth:`~lfgc_opt.road.MergeRoad.lane_end_cap`: the end is a wall for it too).

    Extrapolating every observed heading instead turns heading noise in recorded traffic
    (+-0.02 rad) into lateral drifts of ~0.3 m over a 4 s horizon (docs/us101.md); the
    threshold keeps that noise out (:class:`~lfgc_opt.config.PredictionConfig`).

    ``accel`` ``(e,)`` [m/s^2]: a braking deceleration (values > 0 count as 0) held until
    the vehicle stops (eq. (4) `eqn:double_int` with a constant command and the speed
    floor at 0): x = x0 + vx t' + a t'^2 / 2, t' = min(t, vx / -a). The braking
    hypotheses of :func:`braking_hypotheses`.
    """
    env = np.reshape(env, (-1, 4))
    t = np.asarray(times, dtype=float)
    vx = env[:, 2] * np.cos(env[:, 3])
    if accel is None:
        x = env[:, :1] + vx[:, None] * t
    else:
        a = np.minimum(np.reshape(np.asarray(accel, dtype=float), -1), 0.0)
        with np.errstate(divide="ignore", invalid="ignore"):
            t_stop = np.where(a < 0, vx / np.where(a < 0, -a, 1.0), np.inf)
        tt = np.minimum(t[None, :], t_stop[:, None])
        x = env[:, :1] + vx[:, None] * tt + 0.5 * a[:, None] * tt * tt
    road = road or MergeRoad()
    y, moving = predict_lateral(env[:, 1], env[:, 2] * np.sin(env[:, 3]), t, road, threshold)
    if half_length is not None:  # the acceleration lane ends at a wall (MergeRoad.lane_end_cap)
        x = np.minimum(x, road.lane_end_cap(y, np.reshape(half_length, (-1, 1))))
    return x, y, np.where(moving, env[:, 3:4], 0.0)


@dataclass(frozen=True)
class BrakingHypotheses:
    """Vehicles measured braking hard, as environment-style rows (see
    :func:`braking_hypotheses`): ``rows`` ``(b, 4)`` [x, y, v, psi], ``accel`` ``(b,)``
    [m/s^2, < 0], and where each came from (``which`` 'interacting'/'environment',
    ``index`` into that array) to look up its footprint."""

    rows: np.ndarray
    accel: np.ndarray
    which: tuple = ()
    index: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.intp))

    def boxes(self, obs: Observation, margin) -> np.ndarray:
        """Half sizes ``(b, 2)`` of footprint + ``margin`` (NaN: the configured one)."""
        out = np.full((len(self.rows), 2), np.nan)
        for name in ("interacting", "environment"):
            sel = np.array([w == name for w in self.which], dtype=bool)
            if sel.any():
                out[sel] = obs.boxes(name, margin)[self.index[sel]]
        return out


def braking_ahead(x, accel, ego_x: float, threshold: float | None) -> np.ndarray:
    """Mask of the vehicles at ``x`` (along the road) ahead of the ego's centre whose
    measured ``accel`` is below ``-threshold`` (``ControllerConfig.hard_braking``; None:
    none): the vehicles whose onset of braking triggers an off-cycle re-plan (simulator,
    :class:`~lfgc_opt.interface.MergeController`). Only a vehicle ahead can be run into
    by braking."""
    x = np.asarray(x, dtype=float)
    if threshold is None:
        return np.zeros(x.shape, dtype=bool)
    return (np.asarray(accel, dtype=float) < -threshold) & (x > ego_x)


def lane_changes_near(x, vy, ego_x: float, ego_v: float, threshold: float,
                      horizon: float, margin: float = 20.0) -> np.ndarray:
    """Mask of the vehicles at ``x`` (along the road) within ``ego_v * horizon + margin``
    of the ego's centre, ahead or behind, whose lateral velocity ``vy`` exceeds
    ``threshold`` (``PredictionConfig.lateral_speed_threshold``, the speed from which
    their predictions follow the lane change): the vehicles whose onset of a lane change
    triggers an off-cycle re-plan (``ControllerConfig.replan_on_lane_change``; simulator,
    :class:`~lfgc_opt.interface.MergeController`)."""
    x = np.asarray(x, dtype=float)
    reach = max(float(ego_v), 0.0) * horizon + margin
    return (np.abs(np.asarray(vy, dtype=float)) > threshold) & (np.abs(x - ego_x) <= reach)


def braking_hypotheses(obs: Observation, threshold: float | None,
                       road: MergeRoad | None = None,
                       default_half_length: float = 2.5,
                       environment_threshold: float | None = None,
                       swerve_road: MergeRoad | None = None,
                       cut_in: tuple[MergeRoad, float, float] | None = None,
                       hold_ahead: MergeRoad | None = None) -> BrakingHypotheses:
    """The vehicles of ``obs`` whose measured longitudinal acceleration is below
    ``-threshold`` (``ControllerConfig.hard_braking``; None: none), each predicted to
    keep its measured deceleration until it stops (:func:`predict_environment` with
    ``accel``). An interacting vehicle keeps its observed heading as its course.
    Vehicles without a measured acceleration (``Observation.*_accel`` None) give none.
    An environment vehicle already gets one below ``-environment_threshold``
    (``ControllerConfig.environment_braking``; None: ``threshold``): its own prediction
    is constant speed, so any braking is unexplained by it (the game's predictions of
    an interacting vehicle brake down to the library's -4 m/s^2).

    With ``road`` (``ControllerConfig.lane_end_braking``), also every environment vehicle
    in the acceleration lane heading for its end: braking uniformly from now to stop with
    its front at the end (a = -v^2 / (2 D), D from its centre to its resting point,
    ``default_half_length`` where no footprint is given). Its constant-speed prediction,
    capped at the wall, stays; this one adds where an IDM driver braking for the end is
    earlier than that (a car following it mid lane change rear-ended it).

    With ``swerve_road`` (``ControllerConfig.braking_swerve``), a hard-braking vehicle in a
    main lane is also predicted braking the same way at the centre of the lane beside it
    towards the acceleration lane: a car braking that hard may be about to change lanes
    (weaving seed 0, episode 273: it braked from 25 to 13 m/s and then cut into the
    acceleration lane beside the ego, which had turned back there to pass it).

    With ``cut_in`` = (road, lateral speed, lateral-speed threshold)
    (``ControllerConfig.cut_in``), every environment vehicle ahead of the ego in the
    acceleration lane that its prediction holds in its lane (|v sin psi| at most the
    threshold of :func:`predict_lateral`) is also predicted changing into the target lane
    from now at that lateral speed (its row with the heading asin(lateral speed / v),
    which :func:`predict_environment` turns into the lane change; acceleration 0).

    With ``hold_ahead`` (a road; ``ControllerConfig.hold_speed_ahead``), every interacting
    vehicle ahead of the ego's centre in a main lane (its centre past the merge boundary)
    is also predicted holding its measured speed and heading (acceleration 0)."""
    rows, accel, which, index = [np.zeros((0, 4))], [np.zeros(0)], [], []
    env = obs.environment
    inter = obs.interacting
    if hold_ahead is not None and len(inter):
        k = np.flatnonzero((inter[:, 0] > obs.ego[0])
                           & (inter[:, 1] >= hold_ahead.merge_boundary_y))
        if len(k):
            rows.append(np.column_stack([inter[k], obs.interacting_heading[k]]))
            accel.append(np.zeros(len(k)))
            which += ["interacting"] * len(k)
            index.append(k)
    if cut_in is not None and len(env):
        c_road, v_lat, held = cut_in
        k = np.flatnonzero((env[:, 1] < c_road.merge_boundary_y) & (env[:, 0] > obs.ego[0])
                           & (env[:, 2] > v_lat)
                           & (np.abs(env[:, 2] * np.sin(env[:, 3])) <= held))
        if len(k):
            turn = env[k].copy()
            turn[:, 3] = np.arcsin(v_lat / env[k, 2])
            rows.append(turn)
            accel.append(np.zeros(len(k)))
            which += ["environment"] * len(k)
            index.append(k)
    if road is not None and len(env):
        half = _fill(obs.boxes("environment", (0.0, 0.0)),
                     (default_half_length, 0.0))[:, 0]
        vx = env[:, 2] * np.cos(env[:, 3])
        dist = road.accel_lane_end - half - env[:, 0]
        k = np.flatnonzero((env[:, 1] < road.merge_boundary_y) & (vx > 0.1) & (dist > 0.0))
        if len(k):
            rows.append(env[k])
            accel.append(-vx[k] ** 2 / (2.0 * dist[k]))
            which += ["environment"] * len(k)
            index.append(k)
    env_threshold = threshold if environment_threshold is None else environment_threshold
    for name, acc, thr in (("interacting", obs.interacting_accel, threshold),
                           ("environment", obs.environment_accel, env_threshold)):
        if acc is not None and thr is not None:
            k = np.flatnonzero(acc < -thr)
            if not len(k):
                continue
            if name == "interacting":
                rows.append(np.column_stack([obs.interacting[k], obs.interacting_heading[k]]))
            else:
                rows.append(obs.environment[k])
            accel.append(acc[k])
            which += [name] * len(k)
            index.append(k)
            if swerve_road is not None:
                lane = swerve_road.lane_of(rows[-1][:, 1])
                j = np.flatnonzero(lane >= 1)
                if len(j):
                    beside = rows[-1][j].copy()
                    beside[:, 1] = swerve_road.lane_center(lane[j] - 1)
                    beside[:, 3] = 0.0
                    rows.append(beside)
                    accel.append(acc[k][j])
                    which += [name] * len(j)
                    index.append(k[j])
    return BrakingHypotheses(np.concatenate(rows), np.concatenate(accel), tuple(which),
                             np.concatenate(index).astype(np.intp) if index
                             else np.zeros(0, dtype=np.intp))


def configured_hypotheses(obs: Observation, cfg: LFGCConfig,
                          road: MergeRoad) -> BrakingHypotheses:
    """:func:`braking_hypotheses` with the options of ``cfg.controller`` (the sampled
    controller's safety test and the refinement NLP read the same rows)."""
    cc = cfg.controller
    return braking_hypotheses(obs, cc.hard_braking, road if cc.lane_end_braking else None,
                              cfg.geometry.footprint_half[0], cc.environment_braking,
                              road if cc.braking_swerve else None,
                              None if cc.cut_in is None else (
                                  road, cc.cut_in, cfg.prediction.lateral_speed_threshold),
                              road if cc.hold_speed_ahead else None)


def _first_time(contact: np.ndarray, times: np.ndarray) -> np.ndarray:
    """``(Kv,)`` time of the first True column of ``contact`` ``(Kv, T)`` (inf if none)."""
    if contact.shape[1] == 0:
        return np.full(contact.shape[0], np.inf)
    return np.where(contact.any(axis=1), np.asarray(times)[np.argmax(contact, axis=1)], np.inf)


def _aabb(half_long, half_lat, psi):
    """Half sizes of the axis-aligned box that contains a box rotated by ``psi``: the
    lane-changing vehicles' boxes in the axis-aligned interval test (conservative by
    at most half_long |sin psi| laterally, ~0.2 m for an 8 m box at 0.05 rad)."""
    c, s = np.abs(np.cos(psi)), np.abs(np.sin(psi))
    return half_long * c + half_lat * s, half_long * s + half_lat * c


def fine_positions(x, v, dT: float, sub: int, v_limits=None, speeds: bool = False):
    """Control-sample predictions ``x, v (..., N+1)`` -> positions on the fine grid
    ``(..., N*sub+1)``: the one interpolation of the predictions, used by the sampled
    controller's 0.1 s safety check and by the NLP
    (:func:`lfgc_opt.refine.refiner.fine_predictions`).

    Each step of eq. (4) `eqn:double_int` runs at a constant acceleration until the speed
    reaches a limit of ``v_limits`` (the highway library's, :func:`longitudinal_step`), then at
    that speed. A step that ends at a limit it was not at has, from its end points alone,
    the time it reached it t_h = 2 (v1 dT - (x1 - x0)) / (v1 - v0) and acceleration
    (v1 - v0) / t_h, i.e. the exact positions; every other step (and every step without
    ``v_limits``) is x0 + v0 s + (a / 2) s^2 with a = (v1 - v0) / dT, the same operations as
    written (bit for bit). Computed with the batch as the inner (long) axis: with the 10
    sub-samples innermost numpy loops over runs of 10 and this took 0.35 ms per step
    instead of 0.13 ms. With ``speeds``, returns ``(positions, speeds)`` on the same grid."""
    lead, n = np.shape(x)[:-1], np.shape(x)[-1] - 1
    xt = np.reshape(x, (-1, n + 1)).T  # (N+1, M)
    vt = np.reshape(v, (-1, n + 1)).T
    half_a = np.diff(vt, axis=0)
    half_a /= dT
    half_a *= 0.5  # 0.5 * a, exact
    s = np.arange(sub) * (dT / sub)
    out = np.empty((n * sub + 1, xt.shape[1]))
    xf = out[:-1].reshape(n, sub, xt.shape[1])
    np.multiply(vt[:-1, None, :], s[None, :, None], out=xf)
    xf += xt[:-1, None, :]
    xf += half_a[:, None, :] * (s * s)[None, :, None]
    out[-1] = xt[-1]
    if speeds:
        vout = np.empty_like(out)
        vf = vout[:-1].reshape(n, sub, xt.shape[1])
        vf[:] = vt[:-1, None, :] + (2.0 * half_a)[:, None, :] * s[None, :, None]
        vout[-1] = vt[-1]
    if v_limits is not None:
        v0, v1 = vt[:-1], vt[1:]
        dv = v1 - v0
        at_limit = ((v1 == v_limits[0]) & (dv < 0)) | ((v1 == v_limits[1]) & (dv > 0))
        if at_limit.any():
            k, col = np.nonzero(at_limit)
            d0, d1, dvk = v0[k, col], v1[k, col], dv[k, col]
            dx = xt[k + 1, col] - xt[k, col]
            t_hit = np.clip(2.0 * (d1 * dT - dx) / dvk, 1e-12, dT)
            sk = np.minimum(s[None, :], t_hit[:, None])  # (h, sub)
            acc = (dvk / t_hit)[:, None]
            xf[k, :, col] = (xt[k, col][:, None] + d0[:, None] * sk + 0.5 * acc * sk * sk
                             + d1[:, None] * (s[None, :] - sk))
            if speeds:
                vf[k, :, col] = d0[:, None] + acc * sk
    shape = (*lead, n * sub + 1)
    if speeds:
        return out.T.copy().reshape(shape), vout.T.copy().reshape(shape)
    return out.T.copy().reshape(shape)


def course_within_bound(x, y, x0, y0, psi_max: float) -> np.ndarray:
    """Per row: every step between consecutive samples of the path ``x``, ``y``
    ``(K, T)`` (from the start ``x0``, ``y0`` ``(K, 1)``) that is longer than 1 mm keeps
    |dy| <= tan(psi_max) dx -- the course bound as the simulator judges the motion (the
    heading of a sample below ``STOPPED_SPEED`` is held, so a slow sideways drift is not
    seen by the heading bound). Returns ``(K,)`` bool."""
    dx = np.diff(x, axis=1, prepend=x0)
    dy = np.diff(y, axis=1, prepend=y0)
    moving = np.hypot(dx, dy) > 1e-3
    return (~moving | (np.abs(dy) <= np.tan(psi_max) * dx)).all(axis=1)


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
    The classes are those of ``np.unique(proj[:, tau], return_index=True,
    return_inverse=True)`` (ascending projection, first occurrence), computed with one
    stable argsort for all steps. Verification by induction over tau: the members of a
    class at tau share its history iff they share their class at tau - 1 and their state
    at tau, tested for all steps at once against each class's first member; only if that
    fails is each step checked on its own, comparing full histories as before.
    """
    K = ego_states.shape[0]
    h = ego_states[:, :n_steps]
    if not use_ax:
        h = h.copy()
        h[..., AX] = 0.0
    proj = np.einsum("ktd,td->kt", h, _hash_weights(*h.shape[1:])).cumsum(axis=1)
    # np.unique's sort-based path, for every column at once: a stable sort (mergesort,
    # as np.unique uses with return_index), the first of each run, the run numbers.
    perm = np.argsort(proj, axis=0, kind="stable")
    cols = np.arange(n_steps)
    aux = proj[perm, cols]
    new_run = np.empty(proj.shape, bool)
    new_run[:1] = True
    np.not_equal(aux[1:], aux[:-1], out=new_run[1:])
    runs = np.cumsum(new_run, axis=0)
    runs -= 1
    inverses = np.empty(proj.shape, np.intp)
    inverses[perm, cols] = runs
    firsts = [perm[new_run[:, tau], tau] for tau in range(n_steps)]
    # All steps verified at once (the common case): each candidate against the first
    # member of its class, in its state at tau and its class at tau - 1.
    start = np.maximum.accumulate(np.where(new_run, np.arange(K)[:, None], 0), axis=0)
    rep = np.empty(proj.shape, np.intp)
    rep[perm, cols] = perm[start, cols]
    if (np.array_equal(h[rep, cols], h)
            and np.array_equal(inverses[rep[:, 1:], cols[:-1]], inverses[:, :-1])):
        return [(firsts[tau], inverses[:, tau]) for tau in range(n_steps)]
    out = []
    inv_prev = np.zeros(K, np.intp)  # one class before the first step
    for tau in range(n_steps):
        first, inverse = firsts[tau], inverses[:, tau]
        cur = h[:, tau]
        if not (np.array_equal(inv_prev[first][inverse], inv_prev)
                and np.array_equal(cur[first][inverse], cur)):
            hist = h[:, : tau + 1]
            if not np.array_equal(hist[first][inverse], hist):  # collision: exact fallback
                _, first, inverse = np.unique(hist.reshape(K, -1), axis=0, return_index=True,
                                              return_inverse=True)
                inverse = inverse.reshape(-1)
        out.append((first, inverse))
        inv_prev = inverse
    return out


class _PredictionMemo:
    """The last few answers of :meth:`SampledLFGC.predict_interacting` for pure policies.

    An entry holds the policy object, the settings the prediction reads, copies of the
    input arrays and the answer; a lookup compares a cheap fingerprint (shapes, sums)
    first and then every input exactly (a hit is the same question bit for bit). Holding
    the policy object keeps its ``id`` from being reused by another."""

    size = 4

    def __init__(self):
        self.entries: list = []
        self._lock = threading.Lock()  # controllers may run in threads of one process

    def lookup(self, policy, settings, arrays, finger):
        with self._lock:
            entries = list(self.entries)
        for entry in entries:
            if (entry[0] is policy and entry[2] == finger
                    and all(a is b or a == b for a, b in zip(entry[1], settings))
                    and all(_same_array(a, b) for a, b in zip(arrays, entry[3]))):
                return entry[4]
        return None

    def store(self, policy, settings, arrays, finger, answer) -> None:
        copies = tuple(None if a is None else np.array(a, copy=True) for a in arrays)
        with self._lock:
            while len(self.entries) >= self.size:
                self.entries.pop(0)
            self.entries.append((policy, settings, finger, copies, answer))

    def clear(self) -> None:
        with self._lock:
            self.entries.clear()


_PREDICTION_MEMO = _PredictionMemo()


def _fingerprint(arrays) -> tuple:
    return tuple(None if a is None else (np.shape(a), float(np.sum(a))) for a in arrays)


def _same_array(a, b) -> bool:
    if a is None or b is None:
        return a is None and b is None
    a = np.asarray(a)
    return a.dtype == b.dtype and a.shape == b.shape and bool(np.array_equal(a, b))


def _prediction_memo(policy, cfg: LFGCConfig, ego_states, others, y_pred, ahead):
    """``(settings, arrays, fingerprint, cached answer or None)`` of a
    :meth:`SampledLFGC.predict_interacting` call, or None when ``policy`` is not declared
    pure (``Policy.pure``: e.g. a recording wrapper must see every call). Everything the
    prediction reads: the policy object, the library and prediction settings, the input
    arrays."""
    if not getattr(policy, "pure", False):
        return None
    settings = (cfg.library, cfg.prediction.car_following_T)
    arrays = (ego_states, others, y_pred) + (tuple(ahead) if ahead is not None else (None,))
    finger = _fingerprint(arrays)
    return settings, arrays, finger, _PREDICTION_MEMO.lookup(policy, settings, arrays, finger)


@functools.lru_cache(maxsize=8)
def _hash_weights(n_steps: int, dim: int) -> np.ndarray:
    return np.random.default_rng(20240531).standard_normal((n_steps, dim))


def _fill(halves: np.ndarray, default) -> np.ndarray:
    """Replace NaN rows of per-vehicle half sizes by the configured default."""
    return np.where(np.isnan(halves), np.asarray(default, dtype=float), halves)


#: public name of :func:`_fill` (the optimised MPC fills missing half sizes the same way)
fill_half_sizes = _fill
