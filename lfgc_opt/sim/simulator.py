"""Merge simulator: a world stepped on a fine grid with the ego re-planning every dT.

- the ego follows its planned trajectory exactly between re-plans (the paper assumes
  the plan "is accurately realized" by a lower-level controller);
- highway vehicles move by the longitudinal model (eq. (4) `eqn:double_int`) integrated
  exactly per fine step under their driver's acceleration (see :mod:`lfgc_opt.drivers`), speeds
  within [0, v_max] (the library's lower limit of 8 m/s is a prediction bound; a simulated car
  can stop, behind a jam or before the lane end); a vehicle with a scripted lane change
  (``VehicleSpec.lane_change_to``) moves laterally along the quintic of eq. (5)
  `eqn:5th_order_poly`;
- after each fine step the outcome is classified from the footprints just integrated
  (:func:`classify_step`), never from the plan's lane bookkeeping.

Outcomes (physical, checked at every fine step, in this order; a motion no car can
make is named as such even where it also takes the footprint off the road):

- ``collision``: the ego's footprint overlaps another vehicle's (oriented rectangles,
  separating axes), two simulated vehicles overlap, or the ego's footprint touches the
  end of the acceleration lane (a wall: the region x > ``road.accel_lane_end`` within
  lane 0's lateral band) -- then ``info["collided_with"] == ["barrier"]``;
- ``infeasible_motion``: a motion no car can make (:mod:`lfgc_opt.motion`, shared with
  the refiner's verification): reverse motion (x decreasing by more than 1 mm in a fine
  step), a course |psi| > ``psi_max`` + :data:`PSI_TOLERANCE` (the library's bound,
  Sec. II-D), or a lateral displacement over a fine step larger than
  ``tan(psi_max + PSI_TOLERANCE)`` times the forward one plus 1 mm (sideways motion at
  low speed, where the course angle is not defined);
- ``road_departure``: the ego's footprint leaves the drivable area
  (:meth:`~lfgc_opt.road.MergeRoad.box_on_road` false) other than at the barrier;
- ``success``: the ego's footprint lies wholly in the target lane (lane 1) with
  |psi| <= :data:`MERGED_HEADING`, after a physically possible motion and no collision;
  ``merge_time`` is the first such instant and ``merge_slot`` the number of interacting
  vehicles ahead of the ego then; the episode runs :data:`POST_MERGE_HOLD` s more and is a
  success only if nothing of the above happens in that time and the footprint stays
  wholly in the target lane (one that leaves it, e.g. an abort back after a car cut in
  ahead, has not merged: the merge instant is the next one that holds);
- ``fail_to_merge``: the time limit passed; ``info["end_reason"]`` is
  ``'stopped_at_lane_end'`` if the ego then stands (< 0.5 m/s) in the acceleration lane
  within :data:`LANE_END_ZONE` of the end, else ``'time_limit'``.

``info["end_reason"]`` names the detail of every outcome ('vehicle', 'vehicles' (two
simulated vehicles), 'barrier', 'off_road', 'reverse', 'heading', 'sideways',
'merged', ...). ``min_gap`` is the smallest distance between the ego's and another
vehicle's oriented footprints over the episode, counted for vehicles whose footprints
overlap the ego's laterally (their y-extents overlap; a car in the next lane does not
count), negative (minus the penetration depth) when they overlap: a collision with a
vehicle always has ``min_gap <= 0``. ``jerk_x_rms``: RMS over the fine steps of
d a_x / dt, a_x the executed road-x acceleration of the ego (planning state ``ax`` at
every fine step, re-plan switches included). Named ``jerk_rms`` until session 6, which
the comparison's :func:`~lfgc_opt.refine.variants.ride_metrics` uses for the magnitude
of the longitudinal + lateral jerk (docs/design.md "Ride metrics": one name per meaning).

Size (~550 lines, a third of it this docstring and :class:`World`'s lane-change and gap
helpers that the drivers query): the world's state and its ``step()`` belong together;
the inputs are in :mod:`lfgc_opt.sim.scenario_spec`, the classifier in :mod:`lfgc_opt.sim.outcome`.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..config import LFGCConfig
from ..controller import Observation, SampledLFGC, braking_ahead, lane_changes_near
from ..drivers import (
    ConstantSpeedDriver,
    Driver,
    GameDriver,
    IDMDriver,
    IDMParams,
)
from ..dynamics import longitudinal_step
from ..motion import (
    PSI_TOLERANCE,  # noqa: F401 -- re-exported (the docstring names it)
    ego_poses,
)
from ..policies import ExactGamePolicy
from ..road import require_same_road
from ..stats import median_p90
from ..trajectories import AX, LANE, LC_ELAPSED, X, Y, initial_ego_state
from ..validation import LFGCInputError
from .outcome import (  # noqa: F401 - re-exported (the outcome classifier)
    MERGED_HEADING,
    barrier_contact,
    box_corners,
    box_distance,
    classify_step,
    ego_gaps,
    footprint_in_lane,
    vehicle_overlaps,
)
from .scenario_spec import (  # noqa: F401 - re-exported (the simulator's inputs)
    MAX_DURATION,
    MAX_EGO_PSI,
    MAX_SPEED,
    MIN_DURATION,
    Scenario,
    VehicleSpec,
)

#: Distance [m] before the lane end within which an ego standing at the time limit
#: counts as stopped at the lane end (``end_reason`` 'stopped_at_lane_end').
LANE_END_ZONE = 30.0
#: Simulated time [s] after the merge instant before an episode ends as a success.
POST_MERGE_HOLD = 2.0


@dataclass
class EpisodeResult:
    """Outcome and histories of one simulated merge."""

    scenario: str
    controller: str
    outcome: str
    merge_slot: int | None
    merge_time: float | None
    min_gap: float
    min_ttc: float
    step_times: np.ndarray
    fallback_steps: int
    t: np.ndarray  # fine-grid times
    ego: np.ndarray  # (T, 4) x, y, v, psi
    others: np.ndarray  # (T, n, 3) x, y, v
    other_ids: tuple
    other_drivers: tuple
    belief_t: np.ndarray  # control times
    beliefs: dict  # id -> array of P(leader) at belief_t
    diagnostics: list = field(default_factory=list)
    jerk_x_rms: float = float("nan")  # [m/s^3], module docstring
    info: dict = field(default_factory=dict)

    def summary(self) -> dict:
        st = self.step_times
        st_median, st_p90 = median_p90(st)
        return {
            "scenario": self.scenario,
            "controller": self.controller,
            "outcome": self.outcome,
            "merge_slot": self.merge_slot,
            "merge_time": self.merge_time,
            "min_gap": round(float(self.min_gap), 3),
            "min_ttc": round(float(self.min_ttc), 3) if np.isfinite(self.min_ttc) else None,
            "steps": int(len(st)),
            "step_time_median": st_median,
            "step_time_p90": st_p90,
            "fallback_steps": self.fallback_steps,
            "final_beliefs": {str(k): round(float(v[-1]), 4) for k, v in self.beliefs.items()
                              if len(v)},
        }


class World:
    """One merge episode: the state of all vehicles (the helpers the drivers query), the
    ego's controller, and :meth:`step`, one fine step of the simulation.

    :func:`run_episode` is ``while not world.done: world.step()`` followed by
    :meth:`result`; stepping a world by hand gives the same :class:`EpisodeResult` bit
    for bit, and lets a user look at (or log) the state between fine steps::

        world = World(scenario, cfg, controller)
        while not world.done:
            world.step()          # re-plans when due, moves everything, classifies
            print(world.t, world.ego_state[:2], world.outcome)
        result = world.result()

    ``controller``: anything with ``step(Observation) -> Plan`` and ``reset()`` (default:
    :class:`SampledLFGC` with the exact game; it is reset here). ``driver_policy``: the
    game the simulated leader/follower drivers play (default: the exact game).
    ``keep_diagnostics`` / ``post_merge``: see :func:`run_episode`.
    """

    def __init__(self, scenario: Scenario, cfg: LFGCConfig | None = None, controller=None,
                 driver_policy=None, keep_diagnostics: bool = False,
                 post_merge: float = POST_MERGE_HOLD):
        cfg = cfg or getattr(controller, "cfg", None) or LFGCConfig()
        self.scenario, self.cfg, self.road = scenario, cfg, scenario.road
        self.ids = tuple(v.vehicle_id for v in scenario.vehicles)
        self.specs = scenario.vehicles
        self.states = np.array(
            [[v.x, self.road.lane_center(v.lane) if v.y is None else v.y, v.v]
             for v in scenario.vehicles], dtype=float
        ).reshape(-1, 3)
        g = cfg.geometry
        self.psi = np.zeros(len(self.ids))
        self.lengths = np.array([v.length or g.length for v in scenario.vehicles])
        self.widths = np.array([v.width or g.width for v in scenario.vehicles])
        self.replayed = np.array([v.driver == "replay" for v in scenario.vehicles], dtype=bool)
        # scripted lane changes: start y, end y, start time, duration (NaN: none)
        self.lc = np.array([[self.states[i, 1],
                             self.road.lane_center(v.lane_change_to)
                             if v.lane_change_to is not None else np.nan,
                             v.lane_change_at, v.lane_change_duration]
                            for i, v in enumerate(scenario.vehicles)], dtype=float).reshape(-1, 4)
        self.scripted = np.isfinite(self.lc[:, 1])
        self.lc_started = np.zeros(len(self.ids), dtype=bool)
        self.ego_state = initial_ego_state(scenario.ego_x, scenario.ego_y, scenario.ego_v, lane=0)
        self.ego_state[2] = scenario.ego_v * np.cos(scenario.ego_psi)
        self.ego_state[3] = scenario.ego_v * np.sin(scenario.ego_psi)
        self.ego_psi = scenario.ego_psi
        self.t = 0.0
        self.apply_replay()
        self.apply_lane_changes()
        self._start_episode(controller, driver_policy, keep_diagnostics, post_merge)

    # ------------------------------------------------------------------ the episode
    def _start_episode(self, controller, driver_policy, keep_diagnostics, post_merge) -> None:
        scenario, cfg, road = self.scenario, self.cfg, self.road
        if controller is None:
            controller = SampledLFGC(cfg, road)
        croad = getattr(controller, "road", None)  # a controller without one is not checked
        if croad is not None:
            require_same_road(croad, scenario, "World", "scenario")
        controller.reset()
        self.controller = controller
        self.driver_policy = driver_policy or ExactGamePolicy(cfg, road)
        require_same_road(road, self.driver_policy, "World", "driver policy", "scenario")
        self.keep_diagnostics, self.post_merge = keep_diagnostics, post_merge
        self.drivers = [make_driver(s, self.driver_policy) for s in scenario.vehicles]
        self.inter = [i for i, s in enumerate(scenario.vehicles) if s.interacting]
        self.env = [i for i, s in enumerate(scenario.vehicles) if not s.interacting]
        n = len(self.drivers)
        self.n_steps = int(round(scenario.duration / cfg.library.dt_fine))
        self.step_index = 0  # fine steps done
        self.done = self.n_steps <= 0
        self._ts, self._ego_hist, self._oth_hist = [0.0], [_ego_pose(self)], [self.states.copy()]
        self._belief_t = []
        self._beliefs = {self.ids[i]: [] for i in self.inter}
        self._step_times, self._diags = [], []
        self.fallback_steps = 0
        self._commanded = np.zeros(n)
        self.plan = None  # the plan the ego follows
        self.outcome, self.end_reason, self.collided_with = None, None, []
        self.merge_time, self.merge_slot = None, None
        self.min_gap, self.min_ttc = np.inf, np.inf
        self._ego_ax = []
        self._psi_hist = [self.psi.copy()]
        # Measured longitudinal accelerations of the other vehicles (the last fine step's
        # change of speed, replayed vehicles included), handed to the controller; a vehicle
        # ahead of the ego that starts braking harder than ControllerConfig.hard_braking
        # between two control steps triggers a re-plan at once (the ego's schedule then
        # restarts from there).
        self.accel = np.zeros(n)
        self._hard_brake = cfg.controller.hard_braking
        self._replan_on_braking = (cfg.controller.replan_on_hard_braking
                                   and self._hard_brake is not None)
        self._braking_at_plan = np.zeros(n, dtype=bool)
        self._since_plan, self.off_cycle_replans = cfg.library.substeps, 0

    def observation(self) -> Observation:
        """What the controller sees now (planning states, sizes, measured accelerations)."""
        inter, env = self.inter, self.env
        ego = self.ego_state.copy()
        e0 = self.scenario.ego_lc_elapsed
        if e0 is not None and self.step_index == 0 and ego[LC_ELAPSED] < 0 \
                and round(ego[LANE]) == 0:  # Scenario.ego_lc_elapsed: start mid-lane-change
            ego[LC_ELAPSED], ego[LANE] = float(e0), 0.0
        return Observation(
            time=self.t,
            ego=ego,
            interacting=self.states[inter].copy(),
            interacting_ids=tuple(self.ids[i] for i in inter),
            interacting_heading=self.psi[inter].copy(),
            environment=np.column_stack([self.states[env], self.psi[env]])
            if env else np.zeros((0, 4)),
            interacting_size=np.column_stack([self.lengths[inter], self.widths[inter]]),
            environment_size=np.column_stack([self.lengths[env], self.widths[env]]),
            interacting_accel=self.accel[inter].copy(),
            environment_accel=self.accel[env].copy(),
        )

    def step(self) -> bool:
        """One fine step (``LibraryConfig.dt_fine``): the ego re-plans when due (every
        ``substeps`` fine steps, or at once when a vehicle ahead starts braking hard or one
        near the ego starts a lane change), the
        other drivers act, everything moves, and the footprints just integrated are
        classified (:func:`classify_step`). Returns :attr:`done`; a finished world raises."""
        if self.done:
            raise RuntimeError("World.step: the episode is over (see World.outcome)")
        cfg, road = self.cfg, self.road
        lib, g = cfg.library, cfg.geometry
        dt, sub = lib.dt_fine, lib.substeps
        n, step, inter = len(self.drivers), self.step_index, self.inter
        # The vehicles whose onset triggers a re-plan: braking hard ahead, and (with
        # ControllerConfig.replan_on_lane_change) starting a lane change near the ego.
        braking = braking_ahead(self.states[:, 0], self.accel, self.ego_state[X],
                                self._hard_brake)
        if not self._replan_on_braking:
            braking = np.zeros_like(braking)
        if cfg.controller.replan_on_lane_change:
            braking = braking | lane_changes_near(
                self.states[:, 0], self.states[:, 2] * np.sin(self.psi), self.ego_state[X],
                self.ego_state[2], cfg.prediction.lateral_speed_threshold, lib.N * lib.dT)
        new_braking = bool(np.any(braking & ~self._braking_at_plan))
        if self._since_plan >= sub or new_braking:
            self.off_cycle_replans += int(self._since_plan < sub)
            self._since_plan, self._braking_at_plan = 0, braking
            plan = self.controller.step(self.observation())
            d = plan.diagnostics
            self._step_times.append(d.compute_time)
            self.fallback_steps += int(d.fallback)
            self._belief_t.append(self.t)
            for vid in self._beliefs:
                self._beliefs[vid].append(d.beliefs.get(vid, np.nan))
            if self.keep_diagnostics:
                self._diags.append(d)
            self.plan = plan
        if step % sub == 0:  # the other drivers keep their own control period
            for i, drv in enumerate(self.drivers):
                self._commanded[i] = drv.plan(self, i)
        # Advance one fine step.
        v_before = self.states[:, 2].copy()
        acc = np.array([self.drivers[i].acceleration(self, i, self._commanded[i])
                        for i in range(n)])
        if n:
            x, v = longitudinal_step(self.states[:, 0], self.states[:, 2], acc, dt,
                                     0.0, lib.highway_v_limits[1])
            self.states[:, 0], self.states[:, 2] = x, v
        self.step_index = step + 1
        self.t = (step + 1) * dt
        self.apply_replay()
        self.apply_lane_changes()
        self.accel = (self.states[:, 2] - v_before) / dt
        self._since_plan += 1
        self.ego_state = self.plan.plan_states[self._since_plan].copy()
        pose = _ego_pose(self)
        self.ego_psi = pose[3]
        self._ts.append(self.t)
        self._ego_hist.append(pose)
        self._oth_hist.append(self.states.copy())
        self._psi_hist.append(self.psi.copy())

        prev_pose = self._ego_hist[-2]
        self._ego_ax.append(float(self.ego_state[AX]))
        verdict = classify_step(prev_pose, pose, self, road, cfg)
        if n:
            lat, gaps = ego_gaps(pose, self, g.footprint_half)
            if lat.any():
                self.min_gap = min(self.min_gap, float(gaps[lat].min()))
                xs = self.states[lat, 0]
                rel_v = np.where(xs > pose[0], pose[2] - self.states[lat, 2],
                                 self.states[lat, 2] - pose[2])
                with np.errstate(divide="ignore", invalid="ignore"):
                    ttc = np.where(rel_v > 1e-6, np.maximum(gaps[lat], 0) / rel_v, np.inf)
                self.min_ttc = min(self.min_ttc, float(ttc.min()))
        if verdict is not None and verdict[0] == "success":
            if self.merge_time is None:
                self.merge_time = self.t
                self.merge_slot = int(sum(self.states[i, 0] > pose[0] for i in inter))
            verdict = None
        elif self.merge_time is not None and not bool(footprint_in_lane(
                road, road.target_lane, pose[1], pose[3], g.footprint_half)):
            # The footprint left the target lane within the hold (an abort back, an
            # evasive swerve): that merge did not hold; the next one counts.
            self.merge_time = self.merge_slot = None
        if verdict is not None:
            self.outcome, self.end_reason, self.collided_with = verdict
            self.done = True
        elif self.merge_time is not None and self.t >= self.merge_time + self.post_merge - 1e-9:
            self.outcome, self.end_reason = "success", "merged"
            self.done = True
        elif self.step_index >= self.n_steps:
            self.done = True
        return self.done

    def result(self) -> EpisodeResult:
        """The :class:`EpisodeResult` of the finished episode (see :func:`run_episode`)."""
        if not self.done:
            raise RuntimeError("World.result: the episode is not over; step() until done")
        road, g, dt = self.road, self.cfg.geometry, self.cfg.library.dt_fine
        outcome, end_reason = self.outcome, self.end_reason
        merge_time, merge_slot = self.merge_time, self.merge_slot
        ego_hist, n = self._ego_hist, len(self.drivers)
        if outcome is None and merge_time is not None:
            outcome, end_reason = "success", "merged"  # the time limit fell in the hold
        info_merged_at = merge_time
        if outcome != "success" and merge_time is not None:
            merge_time = merge_slot = None
        if outcome is None:
            outcome = "fail_to_merge"
            front = ego_hist[-1][0] + 0.5 * g.length
            stopped = (ego_hist[-1][2] < 0.5 and ego_hist[-1][1] < road.merge_boundary_y
                       and road.accel_lane_end - front <= LANE_END_ZONE)
            end_reason = "stopped_at_lane_end" if stopped else "time_limit"

        acc = np.asarray(self._ego_ax)
        jerk = np.diff(acc) / dt if len(acc) > 1 else np.zeros(1)
        ts = self._ts
        controller = self.controller
        return EpisodeResult(
            scenario=self.scenario.name,
            controller=getattr(controller, "name", type(controller).__name__),
            outcome=outcome,
            merge_slot=merge_slot,
            merge_time=merge_time,
            min_gap=self.min_gap,
            min_ttc=self.min_ttc,
            step_times=np.asarray(self._step_times),
            fallback_steps=self.fallback_steps,
            t=np.asarray(ts),
            ego=np.asarray(ego_hist),
            others=np.asarray(self._oth_hist).reshape(len(ts), n, 3),
            other_ids=self.ids,
            other_drivers=tuple(s.driver for s in self.scenario.vehicles),
            belief_t=np.asarray(self._belief_t),
            beliefs={k: np.asarray(v) for k, v in self._beliefs.items()},
            diagnostics=list(self._diags),
            jerk_x_rms=float(np.sqrt(np.mean(jerk**2))),
            info={"collided_with": self.collided_with, "end_reason": end_reason,
                  "ego_collision": outcome == "collision"
                  and end_reason in ("vehicle", "barrier"),
                  "merged_at": info_merged_at, "off_cycle_replans": self.off_cycle_replans,
                  "other_psi": np.asarray(self._psi_hist).reshape(len(ts), n)},
        )

    def apply_lane_changes(self) -> None:
        """Lateral position and course of the vehicles with a scripted lane change at the
        current time: quintic (eq. (5) `eqn:5th_order_poly`) from the start y to the target lane
        centre, psi = atan(v_y / v)."""
        if not self.scripted.any():
            return
        self.start_lane_changes()
        i = np.flatnonzero(self.scripted & self.lc_started)
        y0, y1, t0, T = self.lc[i].T
        s = np.clip((self.t - t0) / T, 0.0, 1.0)
        self.states[i, 1] = y0 + (y1 - y0) * (10 * s**3 - 15 * s**4 + 6 * s**5)
        vy = (y1 - y0) / T * (30 * s**2 - 60 * s**3 + 30 * s**4)
        self.psi[i] = np.arctan2(vy, np.maximum(self.states[i, 2], 1e-3))

    def start_lane_changes(self) -> None:
        """Start the scripted lane changes that are due and whose target lane is clear.

        Gap acceptance of a driver: no footprint (vehicle or ego) overlapping the target
        lane within a bumper gap of max(5 m, 0.5 s * v_own + 2 s * closing speed) ahead
        of it or max(5 m, 1 s * v_other + 2 s * closing speed) behind it, and no faster
        non-reactive (constant-speed or replayed) vehicle behind it at all. A due change
        that is not clear waits (re-tested every fine step). A change into the
        acceleration lane that could no longer end, and its IDM stop (v^2 / 6 m/s^2
        + 10 m), before the lane end is dropped: the vehicle stays in its lane.
        """
        due = np.flatnonzero(self.scripted & ~self.lc_started
                             & (self.lc[:, 2] <= self.t + 1e-9))
        if not len(due):
            return
        g = self.cfg.geometry
        w = self.road.lane_width
        xs = np.append(self.states[:, 0], self.ego_state[X])
        ys = np.append(self.states[:, 1], self.ego_state[Y])
        vs = np.append(self.states[:, 2], np.hypot(self.ego_state[2], self.ego_state[3]))
        lengths = np.append(self.lengths, g.length)
        widths = np.append(self.widths, g.width)
        reactive = np.append([sp.driver not in ("constant", "replay") for sp in self.specs],
                             True)
        for i in due:
            x, v = self.states[i, 0], self.states[i, 2]
            y1, T = self.lc[i, 1], self.lc[i, 3]
            if y1 < self.road.merge_boundary_y and (
                    x + v * T + v * v / 6.0 + 0.5 * self.lengths[i] + 10.0
                    >= self.road.accel_lane_end):
                self.scripted[i] = False  # too late for the acceleration lane: stay
                continue
            band = (ys + 0.5 * widths > y1 - 0.5 * w) & (ys - 0.5 * widths < y1 + 0.5 * w)
            band[i] = False
            gap = np.abs(xs - x) - 0.5 * (lengths + self.lengths[i])
            ahead = xs >= x
            need = np.where(ahead, np.maximum(5.0, 0.5 * v + 2.0 * np.maximum(v - vs, 0.0)),
                            np.maximum(5.0, 1.0 * vs + 2.0 * np.maximum(vs - v, 0.0)))
            # a non-reactive vehicle closing from behind would never brake for it
            need = np.where(~ahead & ~reactive & (vs > v), np.inf, need)
            if not (band & (gap < need)).any():
                self.lc_started[i] = True
                self.lc[i, 0] = self.states[i, 1]
                self.lc[i, 2] = self.t

    def lane_bands(self, idx: int) -> list[tuple[float, float]]:
        """Lateral bands [y_lo, y_hi] a vehicle watches for the vehicle ahead: the lane
        width around its current y and, from 1 s before a scripted change until it ends,
        the lane it changes into."""
        w = self.road.lane_width
        y = self.states[idx, 1]
        bands = [(y - 0.5 * w, y + 0.5 * w)]
        if self.scripted[idx]:
            _, y1, t0, T = self.lc[idx]
            if t0 - 1.0 <= self.t and (not self.lc_started[idx] or self.t <= t0 + T):
                bands.append((y1 - 0.5 * w, y1 + 0.5 * w))
        return bands

    def in_accel_lane(self, idx: int) -> bool:
        """Whether the lane end is an obstacle for vehicle idx: it is before the end and
        its footprint overlaps the acceleration lane, or it is about to change into it."""
        if self.states[idx, 0] >= self.road.accel_lane_end:
            return False
        b = self.road.merge_boundary_y
        if self.states[idx, 1] - 0.5 * self.widths[idx] < b:
            return True
        return any(lo < b - 1e-9 for lo, _ in self.lane_bands(idx)[1:])

    def apply_replay(self) -> None:
        """Set the replayed vehicles to their recorded state at the current time (held at
        constant speed along the last heading once the recording ends)."""
        for i in np.flatnonzero(self.replayed):
            tr = self.specs[i].track
            t_end = tr.t[-1]
            if self.t <= t_end:
                self.states[i] = [np.interp(self.t, tr.t, tr.x), np.interp(self.t, tr.t, tr.y),
                                  np.interp(self.t, tr.t, tr.v)]
                self.psi[i] = np.interp(self.t, tr.t, tr.psi)
            else:
                dt = self.t - t_end
                self.states[i] = [tr.x[-1] + tr.v[-1] * np.cos(tr.psi[-1]) * dt,
                                  tr.y[-1] + tr.v[-1] * np.sin(tr.psi[-1]) * dt, tr.v[-1]]
                self.psi[i] = tr.psi[-1]

    def front_gap(self, idx: int):
        """Bumper gap and closing speed to the nearest obstacle ahead in vehicle idx's
        lane: a vehicle whose footprint overlaps one of its :meth:`lane_bands` (the ego
        included once its body enters that band) or, for a vehicle in the acceleration
        lane, the lane end (a standing obstacle at ``accel_lane_end``); (inf, 0) if none."""
        g = self.cfg.geometry
        x, _, v = self.states[idx]
        xs = np.append(self.states[:, 0], self.ego_state[X])
        ys = np.append(self.states[:, 1], self.ego_state[Y])
        vs = np.append(self.states[:, 2], np.hypot(self.ego_state[2], self.ego_state[3]))
        lengths = np.append(self.lengths, g.length)
        widths = np.append(self.widths, g.width)
        lateral = np.zeros(len(xs), dtype=bool)
        for lo, hi in self.lane_bands(idx):
            lateral |= (ys + 0.5 * widths > lo) & (ys - 0.5 * widths < hi)
        ahead = (xs > x) & lateral
        ahead[idx] = False
        gap, dv = np.inf, 0.0
        if ahead.any():
            j = np.argmin(np.where(ahead, xs, np.inf))
            gap, dv = xs[j] - x - 0.5 * (lengths[j] + self.lengths[idx]), v - vs[j]
        if self.in_accel_lane(idx):
            g_end = self.road.accel_lane_end - x - 0.5 * self.lengths[idx]
            if g_end < gap:
                gap, dv = g_end, v
        return gap, dv

    def gap_to_ego(self, idx: int):
        """Bumper gap and closing speed to the ego if it is ahead, else (inf, 0)."""
        g = self.cfg.geometry
        x, _, v = self.states[idx]
        if self.ego_state[X] <= x:
            return np.inf, 0.0
        gap = self.ego_state[X] - x - 0.5 * (g.length + self.lengths[idx])
        return gap, v - np.hypot(self.ego_state[2], self.ego_state[3])


def make_driver(spec: VehicleSpec, policy) -> Driver:
    if spec.driver in ("leader", "follower"):
        return GameDriver(spec.driver, policy)
    if spec.driver == "constant":
        return ConstantSpeedDriver()
    if spec.driver in ("idm", "idm_yield"):
        params = IDMParams(v0=spec.v0) if spec.v0 is not None else None
        return IDMDriver(T=spec.T, yield_to_ego=spec.driver == "idm_yield", params=params)
    if spec.driver == "replay":
        return ConstantSpeedDriver()  # states are overwritten from the recording
    raise LFGCInputError(f"unknown driver type {spec.driver!r}")


def run_episode(scenario: Scenario, controller=None, cfg: LFGCConfig | None = None,
                driver_policy=None, keep_diagnostics: bool = False,
                post_merge: float = POST_MERGE_HOLD) -> EpisodeResult:
    """Simulate one merge and classify its outcome from the integrated footprints.

    The merge instant is the first fine step with the ego's footprint wholly in the
    target lane (see the module docstring); the episode then runs ``post_merge`` s more
    (default :data:`POST_MERGE_HOLD`) so that a collision right after the merge (a
    follower that cannot brake in time, the lane change still settling) is a collision,
    not a success. A collision, road departure or infeasible motion in that hold wins;
    ``info["merged_at"]`` keeps the merge instant even then.

    ``controller``: anything with ``step(Observation) -> Plan`` and ``reset()``
    (default: :class:`SampledLFGC` with the exact game). ``driver_policy`` is the game the
    simulated leader/follower drivers play (default: the exact game). The loop over
    :meth:`World.step`; build a :class:`World` to step an episode yourself.
    """
    world = World(scenario, cfg, controller, driver_policy, keep_diagnostics=keep_diagnostics,
                  post_merge=post_merge)
    while not world.done:
        world.step()
    return world.result()


def _ego_pose(world: World) -> np.ndarray:
    """[x, y, v, psi] of the ego (psi from the planned velocity direction)."""
    return ego_poses(world.ego_state)
