"""Measured-state interface: plug the LFGC into another simulator or vehicle (issue 12).

A caller has measurements -- the ego's pose, speed and perhaps acceleration and steering,
and every other vehicle's pose, speed, heading and size -- not the planner's 8-entry
planning state (:data:`lfgc_opt.trajectories.STATE_FIELDS`). :class:`MergeController`
wraps a controller (:class:`~lfgc_opt.controller.SampledLFGC` or a refined variant) and

1. builds the planning state from the measurement, carrying the library's own
   bookkeeping (``ay``, ``lc_elapsed``, ``lane``) over from its current plan at the
   matching time, and the course angle from the heading plus the slip angle of the
   measured (or last commanded) steering (eq. (1) `eq:kinematic_bicycle`);
2. selects the interacting vehicles by the paper's rule
   (:func:`lfgc_opt.selection.select_interacting_indices`, configurable in
   :class:`SelectionRule`); all others are environment vehicles;
3. may be called at any rate: it re-plans on its own schedule (:class:`ReplanRule`: every
   control period dT, or earlier when the tracking error or a newly interacting vehicle
   triggers it) and between re-plans follows the current plan;
4. returns the control to apply now, from the plan tracker (:mod:`lfgc_opt.tracker`) on
   the measured state.

The role estimator and dT. ``SampledLFGC`` compares each observation with the
role-conditioned predictions made one control period dT earlier (eqs. (14)-(19)
`eq:sys_dyn_lf`-`eq:belief_update`) and drops them for any other interval. The scheduled re-plans
are therefore dT apart *in the observations handed to the controller*: a call that comes after the
scheduled time by less than ``ReplanRule.max_lag`` is handed over as an observation at the scheduled
time, every vehicle moved back along its velocity by the lag (constant-velocity, error ~a lag^2/2),
and the new plan is read from that time on. A triggered (early) re-plan restarts the
schedule; the estimator then skips one update (documented in docs/integration.md).

Frames: :class:`RoadFrame` maps the caller's frame to the planning frame of
:class:`~lfgc_opt.road.MergeRoad` (x along the road, y to the left, acceleration lane at
y = 0): an x/y offset, the y direction (highway-env's y points right: ``y_sign=-1``) and an
optional lateral scale (plan on a road of another lane width, e.g. the width the learned
networks were trained for; the plan is scaled back before tracking). The tracker works in
the caller's frame, so its (a, delta) are the caller's.
"""

from __future__ import annotations

import math
from collections.abc import Hashable, Iterable
from dataclasses import dataclass

import numpy as np

from .controller import Observation, Plan, braking_ahead, lane_changes_near
from .dynamics import slip_angle
from .selection import select_interacting_indices
from .tracker import PlanTracker, Reference
from .trajectories import AY, KEEPING, LANE, LC_ELAPSED
from .validation import LFGCInputError, require_finite


# ----------------------------------------------------------------------- measurements
@dataclass(frozen=True)
class EgoMeasurement:
    """The ego as measured, in the caller's frame: CG position [m], speed [m/s], yaw
    ``heading`` [rad]; optional longitudinal acceleration [m/s^2] and front steering angle
    [rad] (None: the last command of the :class:`MergeController` is assumed applied)."""

    x: float
    y: float
    speed: float
    heading: float = 0.0
    accel: float | None = None
    steer: float | None = None

    def __post_init__(self):
        require_finite("EgoMeasurement [x, y, speed, heading]",
                       [self.x, self.y, self.speed, self.heading])
        for name in ("accel", "steer"):
            if getattr(self, name) is not None:
                require_finite(f"EgoMeasurement.{name}", getattr(self, name))
        if self.speed < 0:
            raise LFGCInputError(f"EgoMeasurement.speed must be >= 0, got {self.speed!r}")


@dataclass(frozen=True)
class VehicleMeasurement:
    """Another vehicle as measured, in the caller's frame: id (any hashable, stable over
    calls), CG position, speed, heading (course; lateral velocity = speed sin(heading)),
    footprint (None: the configured ``VehicleGeometry``) and optional measured longitudinal
    acceleration [m/s^2] (None: not measured; a vehicle braking harder than
    ``ControllerConfig.hard_braking`` is also predicted to brake to a stop)."""

    vehicle_id: Hashable
    x: float
    y: float
    speed: float
    heading: float = 0.0
    length: float | None = None
    width: float | None = None
    accel: float | None = None

    def __post_init__(self):
        require_finite(f"VehicleMeasurement {self.vehicle_id!r} [x, y, speed, heading]",
                       [self.x, self.y, self.speed, self.heading])
        if self.speed < 0:
            raise LFGCInputError(f"VehicleMeasurement {self.vehicle_id!r} speed must be >= 0, "
                                 f"got {self.speed!r}")
        if self.accel is not None:
            require_finite(f"VehicleMeasurement {self.vehicle_id!r} accel", self.accel)
        for name in ("length", "width"):
            v = getattr(self, name)
            if v is not None and not (np.isfinite(v) and v > 0):
                raise LFGCInputError(f"VehicleMeasurement {self.vehicle_id!r} {name} must be "
                                     f"> 0, got {v!r}")


# ----------------------------------------------------------------------------- rules
@dataclass(frozen=True)
class SelectionRule:
    """Which vehicles interact (the paper's rule, Sec. V-C): the first ``n_interacting``
    vehicles of the target lane counted backwards from ``headway_s`` seconds of ego travel
    ahead of the ego. ``lanes``: the lanes searched (default: the road's target lane)."""

    headway_s: float = 2.0
    n_interacting: int = 3
    lanes: tuple[int, ...] | None = None

    def __post_init__(self):
        if not (np.isfinite(self.headway_s) and self.headway_s >= 0):
            raise LFGCInputError(f"SelectionRule.headway_s must be >= 0, got {self.headway_s!r}")
        if not isinstance(self.n_interacting, int) or self.n_interacting < 0:
            raise LFGCInputError(
                f"SelectionRule.n_interacting must be an integer >= 0, got {self.n_interacting!r}")


@dataclass(frozen=True)
class ReplanRule:
    """When :class:`MergeController` re-plans.

    - every ``period`` s (None: the controller's control period dT; the role estimator
      needs observations dT apart);
    - ``max_lag`` [s]: a scheduled re-plan called up to this late is handed to the
      controller at the scheduled time (see the module doc); later calls re-plan at the
      call time and restart the schedule;
    - earlier when the measured position is more than ``max_tracking_error`` m from the
      plan (None: never), or, with ``on_new_vehicle``, when a vehicle not interacting at the
      last re-plan becomes interacting, or, with ``on_hard_braking``, when a vehicle ahead
      starts braking harder than ``ControllerConfig.hard_braking`` (measured
      ``VehicleMeasurement.accel``; the controller's braking hypothesis needs a plan
      made after it started), or, with ``on_lane_change``, when a vehicle near the ego
      starts a lane change (the simulator's rule, ``controller.lane_changes_near``).
    """

    period: float | None = None
    max_lag: float = 0.3
    max_tracking_error: float | None = 1.0
    on_new_vehicle: bool = True
    on_hard_braking: bool = True
    on_lane_change: bool = True
    time_tolerance: float = 1e-6

    def __post_init__(self):
        if self.period is not None and not (np.isfinite(self.period) and self.period > 0):
            raise LFGCInputError(f"ReplanRule.period must be > 0, got {self.period!r}")
        if not (np.isfinite(self.max_lag) and self.max_lag >= 0):
            raise LFGCInputError(f"ReplanRule.max_lag must be >= 0, got {self.max_lag!r}")
        e = self.max_tracking_error
        if e is not None and not (np.isfinite(e) and e > 0):
            raise LFGCInputError(f"ReplanRule.max_tracking_error must be > 0, got {e!r}")


@dataclass(frozen=True)
class RoadFrame:
    """Caller frame -> planning frame: ``x_p = x - x0``,
    ``y_p = lateral_scale * y_sign * (y - y0)``, headings ``psi_p = atan(lateral_scale *
    tan(y_sign * psi))``. ``y0`` is the caller's y of the acceleration-lane centre."""

    x0: float = 0.0
    y0: float = 0.0
    y_sign: int = 1
    lateral_scale: float = 1.0

    def __post_init__(self):
        require_finite("RoadFrame [x0, y0]", [self.x0, self.y0])
        if self.y_sign not in (1, -1):
            raise LFGCInputError(f"RoadFrame.y_sign must be +1 or -1, got {self.y_sign!r}")
        if not (np.isfinite(self.lateral_scale) and self.lateral_scale > 0):
            raise LFGCInputError(
                f"RoadFrame.lateral_scale must be > 0, got {self.lateral_scale!r}")

    @property
    def _k(self) -> float:
        return self.y_sign * self.lateral_scale

    def to_plan(self, x, y):
        return x - self.x0, self._k * (y - self.y0)

    def angle_to_plan(self, psi):
        s = self.y_sign * psi
        if self.lateral_scale == 1.0:
            return s
        return math.atan2(self.lateral_scale * math.sin(s), math.cos(s))

    def trajectory_to_caller(self, traj: dict) -> dict:
        """A plan's fine-grid arrays in the caller's frame (x, y, vx, vy, ax, ay)."""
        out = {k: np.asarray(traj[k]) for k in ("t", "x", "vx", "ax")}
        out["x"] = out["x"] + self.x0
        out["y"] = self.y0 + np.asarray(traj["y"]) / self._k
        out["vy"] = np.asarray(traj["vy"]) / self._k
        out["ay"] = np.asarray(traj["ay"]) / self._k
        return out


# ----------------------------------------------------------------------------- output
@dataclass
class Command:
    """What :meth:`MergeController.step` returns: the control to apply now (caller
    frame), the plan being followed and why it was (re)made."""

    time: float
    a: float
    delta: float
    plan: Plan
    replanned: bool
    reason: str  # 'initial', 'period', 'tracking_error', 'new_vehicle' or '' (following)
    plan_time: float  # the time the plan starts at (the observation's time)
    reference: Reference  # the plan at ``time`` (caller frame)
    tracking_error: float  # m, measured CG to the plan at ``time``
    interacting_ids: tuple = ()


# ------------------------------------------------------------------------- controller
class MergeController:
    """Measured state in, control out, at any call rate (see the module doc).

    ``controller``: anything with ``cfg``, ``road``, ``reset()`` and
    ``step(Observation) -> Plan``. ``tracker`` (default: :class:`PlanTracker` with the
    controller's bicycle) must carry the caller's vehicle geometry when it differs.
    """

    def __init__(self, controller, *, selection: SelectionRule | None = None,
                 replan: ReplanRule | None = None, tracker: PlanTracker | None = None,
                 frame: RoadFrame | None = None):
        self.controller = controller
        self.cfg, self.road = controller.cfg, controller.road
        self.selection = selection or SelectionRule()
        self.replan = replan or ReplanRule()
        self.tracker = tracker or PlanTracker(self.cfg.library.bicycle)
        self.frame = frame or RoadFrame()
        self.period = self.replan.period or self.cfg.library.dT
        self.reset()

    def reset(self) -> None:
        self.controller.reset()
        self._plan: Plan | None = None
        self._plan_t0 = 0.0
        self._traj_caller: dict | None = None
        self._next_time = -np.inf
        self._last_time = -np.inf
        self._last_u = (0.0, 0.0)
        self._inter_ids: tuple = ()
        self._braking: set = set()
        self._changing: set = set()

    @property
    def plan(self) -> Plan | None:
        return self._plan

    # ---------------------------------------------------------------- pieces
    def select(self, ego: EgoMeasurement, others: list[VehicleMeasurement]) -> np.ndarray:
        """Indices into ``others`` of the interacting vehicles (front to back)."""
        if not others:
            return np.zeros(0, dtype=int)
        road, frame = self.road, self.frame
        xe, _ = frame.to_plan(ego.x, ego.y)
        lanes = self.selection.lanes or (road.target_lane,)
        xy = np.array([frame.to_plan(o.x, o.y) for o in others])
        in_lane = np.isin(road.lane_of(xy[:, 1]), lanes)
        cand = np.flatnonzero(in_lane)
        g = self.cfg.geometry
        rears = [xy[k, 0] - 0.5 * (others[k].length or g.length) for k in cand]
        order = select_interacting_indices(
            xe, ego.speed, rears, [others[k].vehicle_id for k in cand],
            self.selection.headway_s, self.selection.n_interacting)
        return cand[order]

    def planning_state(self, t: float, ego: EgoMeasurement) -> np.ndarray:
        """The 8-entry planning state of the measured ego at ``t``: position and velocity
        from the measurement (course = heading + slip angle of the steering, eq. (1)
        `eq:kinematic_bicycle`), ``ax`` from the measured (or last commanded) acceleration, and
        ``ay``, ``lc_elapsed``, ``lane`` carried over from the current plan at ``t`` (a lane the
        measurement contradicts -- the ego kept by the plan in one lane but measured in another --
        resets them to lane keeping in the measured lane)."""
        frame = self.frame
        x, y = frame.to_plan(ego.x, ego.y)
        steer = self._last_u[1] if ego.steer is None else ego.steer
        accel = self._last_u[0] if ego.accel is None else ego.accel
        course_c = ego.heading + float(slip_angle(steer, self.tracker.bicycle))
        course = frame.angle_to_plan(course_c)
        # Speed in the planning frame (the lateral scale changes the lateral component).
        vxc, vyc = ego.speed * math.cos(course_c), ego.speed * math.sin(course_c)
        vx, vy = vxc, frame._k * vyc
        ax = accel * math.cos(course)
        lane_meas = int(self.road.lane_of(y))
        if self._plan is None:
            return np.array([x, y, vx, vy, ax, accel * math.sin(course), KEEPING,
                             float(lane_meas)])
        ps = self._plan.plan_states
        tau = t - self._plan_t0
        k = int(np.clip(round(tau / self.cfg.library.dt_fine), 0, len(ps) - 1))
        ay, lc, lane = ps[k, AY], ps[k, LC_ELAPSED], ps[k, LANE]
        if lc >= 0:
            # Time since the fine sample k (|.| <= dt_fine / 2); a lane change that starts
            # at sample k counts from 0 (a call a float rounding before it would give
            # lc_elapsed = -4e-16, which is neither keeping nor changing).
            lc = max(lc + (tau - k * self.cfg.library.dt_fine), 0.0)
            if lc >= self.cfg.library.T_lc:  # finished between two fine samples
                lc, lane = KEEPING, float(self.road.target_lane)
        elif round(lane) != lane_meas:
            lc, lane, ay = KEEPING, float(lane_meas), accel * math.sin(course)
        return np.array([x, y, vx, vy, ax, ay, lc, lane])

    def observation(self, t: float, ego: EgoMeasurement,
                    others: list[VehicleMeasurement], lag: float = 0.0) -> Observation:
        """The controller's :class:`Observation` at ``t - lag`` (every vehicle moved back
        along its velocity by ``lag``)."""
        frame = self.frame
        inter = self.select(ego, others)
        env = np.setdiff1d(np.arange(len(others)), inter)
        state = self.planning_state(t - lag, ego)
        state[0] -= lag * state[2]
        state[1] -= lag * state[3]

        def rows(idx):
            out = np.zeros((len(idx), 4))
            for r, k in enumerate(idx):
                o = others[k]
                x, y = frame.to_plan(o.x, o.y)
                psi = frame.angle_to_plan(o.heading)
                vx = o.speed * math.cos(o.heading)
                vy = frame._k * o.speed * math.sin(o.heading)
                out[r] = [x - lag * vx, y - lag * vy, o.speed, psi]
            return out

        g = self.cfg.geometry

        def sizes(idx):
            return np.array([[others[k].length or g.length, others[k].width or g.width]
                             for k in idx]).reshape(-1, 2)

        def accels(idx):  # None when no vehicle reports one; unmeasured ones count as 0
            if all(o.accel is None for o in others):
                return None
            return np.array([others[k].accel or 0.0 for k in idx], dtype=float)

        ri, re = rows(inter), rows(env)
        return Observation(
            time=t - lag, ego=state,
            interacting=ri[:, :3], interacting_ids=tuple(others[k].vehicle_id for k in inter),
            interacting_heading=ri[:, 3], environment=re,
            interacting_size=sizes(inter), environment_size=sizes(env),
            interacting_accel=accels(inter), environment_accel=accels(env),
        )

    def _braking_ahead(self, ego: EgoMeasurement, others) -> set:
        """Ids of the vehicles ahead of the ego (along the road) measured braking harder
        than ``ControllerConfig.hard_braking``."""
        measured = [o for o in others if o.accel is not None]
        if not measured:
            return set()
        ex, _ = self.frame.to_plan(ego.x, ego.y)
        x = [self.frame.to_plan(o.x, o.y)[0] for o in measured]
        mask = braking_ahead(x, [o.accel for o in measured], ex,
                             self.cfg.controller.hard_braking)
        return {o.vehicle_id for o, b in zip(measured, mask) if b}

    def _changing_lanes_near(self, ego: EgoMeasurement, others) -> set:
        """Ids of the vehicles near the ego measured moving sideways faster than
        ``PredictionConfig.lateral_speed_threshold`` (:func:`lane_changes_near`)."""
        if not others:
            return set()
        ex, _ = self.frame.to_plan(ego.x, ego.y)
        x = [self.frame.to_plan(o.x, o.y)[0] for o in others]
        vy = [self.frame._k * o.speed * math.sin(o.heading) for o in others]
        lib = self.cfg.library
        mask = lane_changes_near(x, vy, ex, ego.speed, self.cfg.prediction.lateral_speed_threshold,
                                 lib.N * lib.dT)
        return {o.vehicle_id for o, b in zip(others, mask) if b}

    # -------------------------------------------------------------------- step
    def step(self, t: float, ego: EgoMeasurement,
             others: Iterable[VehicleMeasurement] = ()) -> Command:
        """The control (a, delta_f) to apply from time ``t`` on, in the caller's frame."""
        t = float(require_finite("MergeController.step time", t))
        if t < self._last_time - self.replan.time_tolerance:
            raise LFGCInputError(
                f"MergeController.step time went backwards: {t!r} < {self._last_time!r} "
                f"(call reset() between episodes)")
        others = list(others)
        ids = [o.vehicle_id for o in others]
        if len(set(ids)) != len(ids):
            raise LFGCInputError(f"MergeController.step: duplicate vehicle ids {ids}")
        self._last_time = t
        rule = self.replan
        err = 0.0
        reason = ""
        if self._plan is None:
            reason = "initial"
        else:
            r = self.tracker.reference(self._traj_caller, t - self._plan_t0)
            err = float(math.hypot(ego.x - r.x, ego.y - r.y))
            if t >= self._next_time - rule.time_tolerance:
                reason = "period"
            elif rule.max_tracking_error is not None and err > rule.max_tracking_error:
                reason = "tracking_error"
            elif rule.on_hard_braking and self._braking_ahead(ego, others) - self._braking:
                reason = "hard_braking"
            elif rule.on_lane_change and self._changing_lanes_near(ego, others) - self._changing:
                reason = "lane_change"
            elif rule.on_new_vehicle:
                new = {others[k].vehicle_id for k in self.select(ego, others)}
                if new - set(self._inter_ids):
                    reason = "new_vehicle"
        if reason:
            lag = 0.0
            if reason == "period" and t - self._next_time <= rule.max_lag:
                lag = max(t - self._next_time, 0.0)
            obs = self.observation(t, ego, others, lag)
            self._plan = self.controller.step(obs)
            self._plan_t0 = obs.time
            self._next_time = obs.time + self.period
            self._inter_ids = tuple(obs.interacting_ids)
            self._braking = self._braking_ahead(ego, others)
            self._changing = self._changing_lanes_near(ego, others)
            self._traj_caller = self.frame.trajectory_to_caller(self._plan.trajectory)
        a, delta, ref = self.tracker.control(self._traj_caller, t - self._plan_t0,
                                             ego.x, ego.y, ego.speed, ego.heading)
        if reason:
            err = float(math.hypot(ego.x - ref.x, ego.y - ref.y))
        self._last_u = (a, delta)
        return Command(time=t, a=a, delta=delta, plan=self._plan, replanned=bool(reason),
                       reason=reason, plan_time=self._plan_t0, reference=ref,
                       tracking_error=err, interacting_ids=self._inter_ids)


def plan_to_caller(plan: Plan, frame: RoadFrame | None = None) -> dict:
    """A plan's fine-grid trajectory in the caller's frame (for plotting or a custom
    tracker)."""
    return (frame or RoadFrame()).trajectory_to_caller(plan.trajectory)


__all__ = [
    "Command",
    "EgoMeasurement",
    "MergeController",
    "ReplanRule",
    "RoadFrame",
    "SelectionRule",
    "VehicleMeasurement",
    "plan_to_caller",
]
