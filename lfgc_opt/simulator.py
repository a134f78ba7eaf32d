"""Merge simulator: a world stepped on a fine grid with the ego re-planning every dT.

- the ego follows its planned trajectory exactly between re-plans (the paper assumes
  the plan "is accurately realized" by a lower-level controller);
- highway vehicles move by the longitudinal model (eq. 6) integrated exactly per fine
  step under their driver's acceleration (see :mod:`lfgc_opt.drivers`);
- after each fine step: footprint collisions (any pair), gaps and outcome.

Outcomes: ``success`` (lane change completed into the target lane, no collision),
``fail_to_merge`` (the ego's front reached the end of the acceleration lane unmerged --
it stops there, it does not leave the road -- or the time limit passed;
``info["end_reason"]`` says which: 'lane_end' or 'time_limit'), ``collision``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .config import LFGCConfig, VehicleGeometry
from .controller import Observation, SampledLFGC
from .drivers import DRIVER_KINDS, ConstantSpeedDriver, Driver, GameDriver, IDMDriver
from .dynamics import longitudinal_step
from .policies import ExactGamePolicy
from .reward import boxes_overlap
from .road import MAX_ROAD_EXTENT, MergeRoad
from .trajectories import LANE, LC_ELAPSED, X, Y, initial_ego_state
from .validation import LFGCInputError, fmt, is_number, require_choice, require_finite


@dataclass(frozen=True)
class VehicleSpec:
    """A highway vehicle of a scenario: initial state and driver.

    ``driver``: 'leader' / 'follower' (exact game), 'constant', 'idm' (follows the front
    vehicle), 'idm_yield' (follows the ego) or 'replay' (follows ``track``, an object with
    1-D arrays ``t`` (s, from the episode start), ``x``, ``y``, ``v``, ``psi``: recorded
    traffic, non-reactive); ``T`` is the IDM time headway [s]. ``y`` defaults to the
    centre of ``lane``; ``length``/``width`` default to the configured footprint.
    """

    vehicle_id: int
    x: float
    v: float
    lane: int = 1
    driver: str = "constant"
    T: float = 1.0
    interacting: bool = True
    y: float | None = None
    length: float | None = None
    width: float | None = None
    track: object | None = None

    def __post_init__(self):
        vid = self.vehicle_id
        if isinstance(vid, (bool, np.bool_)) or not isinstance(vid, (int, np.integer, str)):
            raise LFGCInputError(f"VehicleSpec.vehicle_id must be an int or a str, got {fmt(vid)}")
        for name in ("x", "v", "T"):
            val = getattr(self, name)
            if not is_number(val):
                raise LFGCInputError(f"vehicle {vid} {name} must be a number, got {fmt(val)}")
        require_finite(f"vehicle {vid} x", self.x)
        require_finite(f"vehicle {vid} v", self.v)
        require_choice("driver type", self.driver, DRIVER_KINDS)
        if self.v < 0:
            raise LFGCInputError(f"vehicle {vid} speed must be >= 0, got {fmt(self.v)}")
        if self.v > MAX_SPEED:
            raise LFGCInputError(f"vehicle {vid} speed must be <= {MAX_SPEED:g} m/s, got "
                                 f"{fmt(self.v)}")
        if abs(self.x) > MAX_ROAD_EXTENT:
            raise LFGCInputError(f"vehicle {vid} x must lie within +-{MAX_ROAD_EXTENT:g} m, got "
                                 f"{fmt(self.x)}")
        if not (np.isfinite(self.T) and self.T > 0):
            raise LFGCInputError(f"vehicle {vid} IDM headway T must be > 0, "
                                 f"got {fmt(self.T)}")
        if self.T > 10.0:
            raise LFGCInputError(f"vehicle {vid} IDM headway T must be <= 10 s, "
                                 f"got {fmt(self.T)}")
        if isinstance(self.lane, (bool, np.bool_)) or not is_number(self.lane) \
                or not float(self.lane).is_integer():
            raise LFGCInputError(f"vehicle {vid} lane {fmt(self.lane)} is not an "
                                 f"integer lane index")
        if not isinstance(self.interacting, (bool, np.bool_)):
            raise LFGCInputError(f"vehicle {vid} interacting must be True or False, got "
                                 f"{fmt(self.interacting)}")
        if self.y is not None and not (is_number(self.y) and np.isfinite(self.y)):
            raise LFGCInputError(f"vehicle {vid} y must be a finite number, got {fmt(self.y)}")
        if self.y is not None and abs(self.y) > MAX_ROAD_EXTENT:
            raise LFGCInputError(f"vehicle {vid} y must lie within +-{MAX_ROAD_EXTENT:g} m, got "
                                 f"{fmt(self.y)}")
        for name, top in (("length", 30.0), ("width", 5.0)):
            val = getattr(self, name)
            if val is not None and not (is_number(val) and np.isfinite(val) and val > 0):
                raise LFGCInputError(f"vehicle {vid} {name} must be > 0, got {fmt(val)}")
            if val is not None and val > top:
                raise LFGCInputError(f"vehicle {vid} {name} must be <= {top:g} m, got {fmt(val)}")
        if self.driver == "replay" and self.track is None:
            raise LFGCInputError(f"vehicle {vid} has driver 'replay' but no track")
        if self.track is not None:
            _check_track(vid, self.track)


#: Largest plausible speed [m/s] of a scenario's vehicles (360 km/h): more is a unit error.
MAX_SPEED = 100.0
#: Shortest scenario duration [s]: one control period of the default configuration.
MIN_DURATION = 1.0
#: Longest scenario duration [s] (a merge is decided in seconds; 1e308 would loop forever).
MAX_DURATION = 3600.0
#: Largest |initial heading| of the ego [rad] (``LibraryConfig.psi_max`` by default): the
#: ego starts driving along its lane, not across or against it.
MAX_EGO_PSI = 0.5


def _check_track(vid, track) -> None:
    """A replay track: 1-D finite arrays t, x, y, v, psi of one length >= 1, t strictly
    increasing (``np.interp`` would silently mis-interpolate unsorted or NaN times)."""
    arrays = {}
    for name in ("t", "x", "y", "v", "psi"):
        if not hasattr(track, name):
            raise LFGCInputError(f"vehicle {vid} track has no field {name!r}")
        try:
            arr = np.asarray(getattr(track, name), dtype=float)
        except (TypeError, ValueError):
            raise LFGCInputError(f"vehicle {vid} track.{name} must be numeric, got "
                                 f"{fmt(getattr(track, name))}") from None
        if arr.ndim != 1 or len(arr) == 0:
            raise LFGCInputError(f"vehicle {vid} track.{name} must be a non-empty 1-D array, "
                                 f"got shape {arr.shape}")
        if not np.isfinite(arr).all():
            k = int(np.flatnonzero(~np.isfinite(arr))[0])
            raise LFGCInputError(f"vehicle {vid} track.{name}[{k}] must be finite, got "
                                 f"{fmt(arr[k])}")
        arrays[name] = arr
    n = len(arrays["t"])
    for name, arr in arrays.items():
        if len(arr) != n:
            raise LFGCInputError(f"vehicle {vid} track.{name} has {len(arr)} samples but "
                                 f"track.t has {n}")
    dt = np.diff(arrays["t"])
    if (dt <= 0).any():
        k = int(np.flatnonzero(dt <= 0)[0])
        raise LFGCInputError(f"vehicle {vid} track.t must be strictly increasing, got "
                             f"t[{k}] = {arrays['t'][k]:g} then t[{k + 1}] = "
                             f"{arrays['t'][k + 1]:g}")
    v = arrays["v"]
    if v.min() < 0 or v.max() > MAX_SPEED:
        k = int(np.argmax((v < 0) | (v > MAX_SPEED)))
        raise LFGCInputError(f"vehicle {vid} track.v[{k}] = {v[k]:g} m/s is outside "
                             f"[0, {MAX_SPEED:g}] m/s")


@dataclass(frozen=True)
class Scenario:
    """A forced merge: the road, the ego's initial state and the highway vehicles."""

    name: str
    ego_x: float
    ego_v: float
    vehicles: tuple[VehicleSpec, ...]
    road: MergeRoad = field(default_factory=MergeRoad)
    duration: float = 40.0
    ego_y: float = 0.0
    ego_psi: float = 0.0

    def __post_init__(self):
        if not isinstance(self.name, str):
            raise LFGCInputError(f"Scenario.name must be a str, got {fmt(self.name)}")
        if not isinstance(self.road, MergeRoad):
            raise LFGCInputError(f"scenario {self.name!r} road must be a MergeRoad, got "
                                 f"{fmt(self.road)}")
        for field_name in ("ego_x", "ego_v", "ego_y", "ego_psi", "duration"):
            val = getattr(self, field_name)
            if not is_number(val):
                raise LFGCInputError(f"scenario {self.name!r} {field_name} must be a number, "
                                     f"got {fmt(val)}")
        require_finite("ego x", self.ego_x)
        require_finite("ego v", self.ego_v)
        require_finite("ego y", self.ego_y)
        require_finite("ego psi", self.ego_psi)
        if not (np.isfinite(self.duration) and self.duration > 0):
            raise LFGCInputError(f"scenario {self.name!r} duration must be a finite number > 0 "
                                 f"s, got {fmt(self.duration)}")
        if self.duration > MAX_DURATION:
            raise LFGCInputError(f"scenario {self.name!r} duration must be <= {MAX_DURATION:g} "
                                 f"s, got {fmt(self.duration)}")
        if abs(self.ego_x) > MAX_ROAD_EXTENT:
            raise LFGCInputError(f"scenario {self.name!r} ego_x must lie within "
                                 f"+-{MAX_ROAD_EXTENT:g} m, got {fmt(self.ego_x)}")
        if self.duration < MIN_DURATION:
            raise LFGCInputError(f"scenario {self.name!r} duration must be >= {MIN_DURATION:g} "
                                 f"s (one control period), got {fmt(self.duration)}")
        if self.ego_v < 0:
            raise LFGCInputError(f"ego speed must be >= 0, got {fmt(self.ego_v)}")
        if self.ego_v > MAX_SPEED:
            raise LFGCInputError(f"scenario {self.name!r} ego_v must be <= {MAX_SPEED:g} m/s, "
                                 f"got {fmt(self.ego_v)}")
        if abs(self.ego_psi) > MAX_EGO_PSI:
            raise LFGCInputError(f"scenario {self.name!r} ego_psi must lie in "
                                 f"[-{MAX_EGO_PSI:g}, {MAX_EGO_PSI:g}] rad (driving along the "
                                 f"acceleration lane), got {fmt(self.ego_psi)}")
        # From the acceleration lane's right edge to the target-lane centre: a replayed
        # ego may start part-way through its lane change (replay_experiment).
        y_lo, y_hi = self.road.y_min, float(self.road.lane_center(self.road.target_lane))
        if not y_lo <= self.ego_y <= y_hi:
            raise LFGCInputError(f"scenario {self.name!r} ego_y must lie between the "
                                 f"acceleration lane's right edge and the target-lane centre "
                                 f"[{y_lo:g}, {y_hi:g}] m, got {fmt(self.ego_y)}")
        if self.ego_x >= self.road.accel_lane_end:
            raise LFGCInputError(
                f"impossible scenario {self.name!r}: the ego starts at x = {self.ego_x} m, "
                f"at or past the end of the acceleration lane ({self.road.accel_lane_end} m)"
            )
        if isinstance(self.vehicles, (str, bytes)) or not isinstance(self.vehicles,
                                                                     (tuple, list)):
            raise LFGCInputError(f"scenario {self.name!r} vehicles must be a tuple of "
                                 f"VehicleSpec, got {fmt(self.vehicles)}")
        for v in self.vehicles:
            if not isinstance(v, VehicleSpec):
                raise LFGCInputError(f"scenario {self.name!r} vehicles must be VehicleSpec "
                                     f"objects, got {fmt(v)}")
        ids = [v.vehicle_id for v in self.vehicles]
        if len(set(ids)) != len(ids):
            raise LFGCInputError(f"scenario {self.name!r} has duplicate vehicle ids {ids}")
        geo = VehicleGeometry()
        for v in self.vehicles:
            if v.y is None and not 1 <= v.lane <= self.road.n_main_lanes:
                raise LFGCInputError(
                    f"vehicle {v.vehicle_id} lane {v.lane} is not a main lane "
                    f"(1..{self.road.n_main_lanes})"
                )
            # Footprints (default size when not given) overlapping the ego at t = 0: the
            # episode would start in a collision.
            y = self.road.lane_center(v.lane) if v.y is None else v.y
            if (abs(v.x - self.ego_x) < 0.5 * ((v.length or geo.length) + geo.length)
                    and abs(y - self.ego_y) < 0.5 * ((v.width or geo.width) + geo.width)):
                raise LFGCInputError(
                    f"scenario {self.name!r}: vehicle {v.vehicle_id} at (x, y) = "
                    f"({v.x:g}, {float(y):g}) m overlaps the ego at ({self.ego_x:g}, "
                    f"{self.ego_y:g}) m at t = 0")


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
    jerk_rms: float = float("nan")
    info: dict = field(default_factory=dict)

    def summary(self) -> dict:
        st = self.step_times
        return {
            "scenario": self.scenario,
            "controller": self.controller,
            "outcome": self.outcome,
            "merge_slot": self.merge_slot,
            "merge_time": self.merge_time,
            "min_gap": round(float(self.min_gap), 3),
            "min_ttc": round(float(self.min_ttc), 3) if np.isfinite(self.min_ttc) else None,
            "steps": int(len(st)),
            "step_time_median": float(np.median(st)) if len(st) else None,
            "step_time_p90": float(np.percentile(st, 90)) if len(st) else None,
            "fallback_steps": self.fallback_steps,
            "final_beliefs": {str(k): round(float(v[-1]), 4) for k, v in self.beliefs.items()
                              if len(v)},
        }


class World:
    """State of all vehicles; helpers the drivers query."""

    def __init__(self, scenario: Scenario, cfg: LFGCConfig):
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
        self.ego_state = initial_ego_state(scenario.ego_x, scenario.ego_y, scenario.ego_v, lane=0)
        self.ego_state[2] = scenario.ego_v * np.cos(scenario.ego_psi)
        self.ego_state[3] = scenario.ego_v * np.sin(scenario.ego_psi)
        self.ego_psi = scenario.ego_psi
        self.t = 0.0
        self.apply_replay()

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
        """Bumper gap and closing speed to the nearest vehicle ahead in vehicle idx's lane
        (the ego included once its body enters that lane); (inf, 0) if none."""
        g = self.cfg.geometry
        x, y, v = self.states[idx]
        xs = np.append(self.states[:, 0], self.ego_state[X])
        ys = np.append(self.states[:, 1], self.ego_state[Y])
        vs = np.append(self.states[:, 2], np.hypot(self.ego_state[2], self.ego_state[3]))
        lengths = np.append(self.lengths, g.length)
        widths = np.append(self.widths, g.width)
        ahead = (xs > x) & (np.abs(ys - y) < 0.5 * self.road.lane_width + 0.5 * widths)
        ahead[idx] = False
        if not ahead.any():
            return np.inf, 0.0
        j = np.argmin(np.where(ahead, xs, np.inf))
        return xs[j] - x - 0.5 * (lengths[j] + self.lengths[idx]), v - vs[j]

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
        return IDMDriver(T=spec.T, yield_to_ego=spec.driver == "idm_yield")
    if spec.driver == "replay":
        return ConstantSpeedDriver()  # states are overwritten from the recording
    raise LFGCInputError(f"unknown driver type {spec.driver!r}")


def run_episode(scenario: Scenario, controller=None, cfg: LFGCConfig | None = None,
                driver_policy=None, keep_diagnostics: bool = False) -> EpisodeResult:
    """Simulate one merge and classify its outcome.

    ``controller``: anything with ``step(Observation) -> Plan`` and ``reset()``
    (default: :class:`SampledLFGC` with the exact game). ``driver_policy`` is the game the
    simulated leader/follower drivers play (default: the exact game).
    """
    cfg = cfg or getattr(controller, "cfg", None) or LFGCConfig()
    road = scenario.road
    if controller is None:
        controller = SampledLFGC(cfg, road)
    controller.reset()
    driver_policy = driver_policy or ExactGamePolicy(cfg, road)
    world = World(scenario, cfg)
    drivers = [make_driver(s, driver_policy) for s in scenario.vehicles]
    inter = [i for i, s in enumerate(scenario.vehicles) if s.interacting]
    env = [i for i, s in enumerate(scenario.vehicles) if not s.interacting]
    lib = cfg.library
    g = cfg.geometry
    dt, sub = lib.dt_fine, lib.substeps
    n_steps = int(round(scenario.duration / dt))
    n = len(drivers)

    ts, ego_hist, oth_hist = [0.0], [_ego_pose(world)], [world.states.copy()]
    belief_t, beliefs = [], {world.ids[i]: [] for i in inter}
    step_times, diags = [], []
    fallback_steps = 0
    commanded = np.zeros(n)
    plan_states = None
    outcome, merge_time, merge_slot = None, None, None
    min_gap, min_ttc = np.inf, np.inf
    ego_acc = []
    collided_with = []
    end_reason = None

    for step in range(n_steps):
        if step % sub == 0:
            obs = Observation(
                time=world.t,
                ego=world.ego_state.copy(),
                interacting=world.states[inter].copy(),
                interacting_ids=tuple(world.ids[i] for i in inter),
                interacting_heading=world.psi[inter].copy(),
                environment=np.column_stack([world.states[env], world.psi[env]])
                if env else np.zeros((0, 4)),
                interacting_size=np.column_stack([world.lengths[inter], world.widths[inter]]),
                environment_size=np.column_stack([world.lengths[env], world.widths[env]]),
            )
            plan = controller.step(obs)
            d = plan.diagnostics
            step_times.append(d.compute_time)
            fallback_steps += int(d.fallback)
            belief_t.append(world.t)
            for vid in beliefs:
                beliefs[vid].append(d.beliefs.get(vid, np.nan))
            if keep_diagnostics:
                diags.append(d)
            plan_states = plan.plan_states
            ego_acc.extend(plan.trajectory["a"][:sub])
            for i, drv in enumerate(drivers):
                commanded[i] = drv.plan(world, i)
        # Advance one fine step.
        acc = np.array([drivers[i].acceleration(world, i, commanded[i]) for i in range(n)])
        if n:
            x, v = longitudinal_step(world.states[:, 0], world.states[:, 2], acc, dt,
                                     *lib.highway_v_limits)
            world.states[:, 0], world.states[:, 2] = x, v
        world.t = (step + 1) * dt
        world.apply_replay()
        world.ego_state = plan_states[step % sub + 1].copy()
        pose = _ego_pose(world)
        world.ego_psi = pose[3]
        ts.append(world.t)
        ego_hist.append(pose)
        oth_hist.append(world.states.copy())

        # Collisions: ego vs others, and simulated vehicles among themselves (recorded
        # vehicles are not checked against each other: the data are what they are).
        if n:
            hit = boxes_overlap(pose[0], pose[1], pose[3], g.footprint_half,
                                world.states[:, 0], world.states[:, 1], world.psi,
                                (0.5 * world.lengths, 0.5 * world.widths))
            xs, ys = world.states[:, 0], world.states[:, 1]
            same = np.abs(ys[:, None] - ys[None, :]) < 0.5 * (world.widths[:, None]
                                                              + world.widths[None, :])
            close = np.abs(xs[:, None] - xs[None, :]) < 0.5 * (world.lengths[:, None]
                                                               + world.lengths[None, :])
            np.fill_diagonal(close, False)
            both_replayed = world.replayed[:, None] & world.replayed[None, :]
            if hit.any():
                outcome = "collision"
                collided_with = [world.ids[i] for i in np.flatnonzero(hit)]
            elif (same & close & ~both_replayed).any():
                outcome = "collision"
                i, j = np.argwhere(same & close & ~both_replayed)[0]
                collided_with = [world.ids[i], world.ids[j]]
            lat = np.abs(ys - pose[1]) < 0.5 * (world.widths + g.width)
            if lat.any():
                gaps = np.abs(xs[lat] - pose[0]) - 0.5 * (world.lengths[lat] + g.length)
                min_gap = min(min_gap, float(gaps.min()))
                rel_v = np.where(xs[lat] > pose[0], pose[2] - world.states[lat, 2],
                                 world.states[lat, 2] - pose[2])
                with np.errstate(divide="ignore", invalid="ignore"):
                    ttc = np.where(rel_v > 1e-6, np.maximum(gaps, 0) / rel_v, np.inf)
                min_ttc = min(min_ttc, float(ttc.min()))
        if outcome == "collision":
            break
        merged = (world.ego_state[LC_ELAPSED] < 0
                  and round(world.ego_state[LANE]) == road.target_lane)
        if merged:
            outcome, merge_time = "success", world.t
            ahead = [world.states[i, 0] > world.ego_state[X] for i in inter]
            merge_slot = int(np.sum(ahead))
            break
        front = world.ego_state[X] + 0.5 * g.length
        in_merge_lane = world.ego_state[Y] < road.merge_boundary_y
        if front >= road.accel_lane_end and in_merge_lane:
            outcome, end_reason = "fail_to_merge", "lane_end"
            break
    if outcome is None:
        outcome, end_reason = "fail_to_merge", "time_limit"

    acc = np.asarray(ego_acc)
    jerk = np.diff(acc) / dt if len(acc) > 1 else np.zeros(1)
    return EpisodeResult(
        scenario=scenario.name,
        controller=getattr(controller, "name", type(controller).__name__),
        outcome=outcome,
        merge_slot=merge_slot,
        merge_time=merge_time,
        min_gap=min_gap,
        min_ttc=min_ttc,
        step_times=np.asarray(step_times),
        fallback_steps=fallback_steps,
        t=np.asarray(ts),
        ego=np.asarray(ego_hist),
        others=np.asarray(oth_hist).reshape(len(ts), n, 3),
        other_ids=world.ids,
        other_drivers=tuple(s.driver for s in scenario.vehicles),
        belief_t=np.asarray(belief_t),
        beliefs={k: np.asarray(v) for k, v in beliefs.items()},
        diagnostics=diags,
        jerk_rms=float(np.sqrt(np.mean(jerk**2))),
        info={"collided_with": collided_with,
              "end_reason": end_reason or outcome},
    )


def _ego_pose(world: World) -> np.ndarray:
    """[x, y, v, psi] of the ego (psi from the planned velocity direction)."""
    s = world.ego_state
    v = float(np.hypot(s[2], s[3]))
    psi = float(np.arctan2(s[3], s[2])) if v > 0.1 else 0.0
    return np.array([s[X], s[Y], v, psi])
