"""The input of a simulated merge: :class:`Scenario` (road, ego start, duration) and its
:class:`VehicleSpec` (initial state, driver, size, scripted lane change or recorded
track), validated on construction -- a bad field raises
:class:`~lfgc_opt.validation.LFGCInputError` naming it. The simulator is
:mod:`lfgc_opt.sim.simulator`.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..config import VehicleGeometry
from ..drivers import DRIVER_KINDS
from ..reward import boxes_overlap
from ..road import MAX_ROAD_EXTENT, MergeRoad
from ..validation import LFGCInputError, fmt, is_number, require_choice, require_finite


@dataclass(frozen=True)
class VehicleSpec:
    """A highway vehicle of a scenario: initial state and driver.

    ``driver``: 'leader' / 'follower' (exact game), 'constant', 'idm' (follows the front
    vehicle), 'idm_yield' (follows the ego) or 'replay' (follows ``track``, an object with
    1-D arrays ``t`` (s, from the episode start), ``x``, ``y``, ``v``, ``psi``: recorded
    traffic, non-reactive); ``T`` is the IDM time headway [s]. ``y`` defaults to the
    centre of ``lane``; ``length``/``width`` default to the configured footprint.
    ``lane`` may be 0 (the acceleration lane: the vehicle must start before its end, and
    IDM-driven ones stop before it).

    Scripted lane change: with ``lane_change_to`` set, the vehicle moves laterally from
    its initial y to the centre of that lane along the quintic of eq. (5) `eqn:5th_order_poly` (zero
    lateral speed and acceleration at both ends), starting at ``lane_change_at`` s and lasting
    ``lane_change_duration`` s; its course angle is atan(v_y / v) (what
    ``Observation.interacting_heading`` and the environment psi column report). The
    longitudinal motion stays its driver's; an IDM driver follows the vehicle ahead in
    its current lane and, from 1 s before the change on, in the lane it changes into.
    The change is a driver's, not a teleport: it starts at ``lane_change_at`` or, while
    the lane beside it is occupied, as soon as it is clear (gap acceptance, see
    :meth:`World.start_lane_changes`), and it is dropped if it could no longer end
    before the end of the acceleration lane. ``v0``: the IDM's desired speed [m/s]
    (None: Table I's 32 m/s).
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
    lane_change_to: int | None = None
    lane_change_at: float = 0.0
    lane_change_duration: float = 3.0
    v0: float | None = None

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
        if self.v0 is not None and not (np.isfinite(self.v0) and self.v0 > 0):
            raise LFGCInputError(f"vehicle {self.vehicle_id} IDM desired speed v0 must be "
                                 f"> 0, got {self.v0!r}")
        if self.lane_change_to is not None:
            lc = self.lane_change_to
            if isinstance(lc, bool) or not float(lc).is_integer():
                raise LFGCInputError(f"vehicle {self.vehicle_id} lane_change_to {lc!r} is not "
                                     f"an integer lane index")
            if not (np.isfinite(self.lane_change_at) and self.lane_change_at >= 0):
                raise LFGCInputError(f"vehicle {self.vehicle_id} lane_change_at must be a "
                                     f"time >= 0 s, got {self.lane_change_at!r}")
            if not (np.isfinite(self.lane_change_duration) and self.lane_change_duration > 0):
                raise LFGCInputError(f"vehicle {self.vehicle_id} lane_change_duration must be "
                                     f"> 0 s, got {self.lane_change_duration!r}")
            if self.driver == "replay":
                raise LFGCInputError(f"vehicle {self.vehicle_id} replays a recording; it "
                                     f"cannot have a scripted lane change")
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
    """A forced merge: the road, the ego's initial state and the highway vehicles.

    ``ego_lc_elapsed`` [s] (default None): the ego starts that far into a lane change out
    of the acceleration lane (a recorded ego on the marking, issue 13): the controller's
    first observation has ``lc_elapsed = ego_lc_elapsed`` (lane 0 as origin), so its
    mid-lane-change library continues or aborts that change; from the next step on the
    simulator follows the plan's bookkeeping. Must lie in [0, 30] s (finite); the
    controller clips it to its own lane-change duration.
    """

    name: str
    ego_x: float
    ego_v: float
    vehicles: tuple[VehicleSpec, ...]
    road: MergeRoad = field(default_factory=MergeRoad)
    duration: float = 40.0
    ego_y: float = 0.0
    ego_psi: float = 0.0
    ego_lc_elapsed: float | None = None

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
        if self.ego_lc_elapsed is not None and not (
                is_number(self.ego_lc_elapsed) and 0.0 <= self.ego_lc_elapsed <= 30.0):
            raise LFGCInputError(f"scenario {self.name!r} ego_lc_elapsed must be None or a "
                                 f"number of seconds in [0, 30], got {fmt(self.ego_lc_elapsed)}")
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
            if v.y is None and not 0 <= v.lane <= self.road.n_main_lanes:
                raise LFGCInputError(
                    f"vehicle {v.vehicle_id} lane {v.lane} is not a lane of the road "
                    f"(0 = acceleration lane, 1..{self.road.n_main_lanes} main lanes)"
                )
            if v.lane_change_to is not None and not (
                    0 <= v.lane_change_to <= self.road.n_main_lanes
                    and v.lane_change_to != v.lane):
                raise LFGCInputError(
                    f"vehicle {v.vehicle_id} lane_change_to {v.lane_change_to} must be another "
                    f"lane of the road (0..{self.road.n_main_lanes}, not its lane {v.lane})")
            vy = self.road.lane_center(v.lane) if v.y is None else v.y
            if v.driver != "replay" and bool(boxes_overlap(
                    self.ego_x, self.ego_y, self.ego_psi, geo.footprint_half, v.x, vy, 0.0,
                    (0.5 * (v.length or geo.length), 0.5 * (v.width or geo.width)))):
                raise LFGCInputError(
                    f"scenario {self.name!r}: vehicle {v.vehicle_id} at (x, y) = "
                    f"({v.x:g}, {float(vy):g}) m overlaps the ego at ({self.ego_x:g}, "
                    f"{self.ego_y:g}) m at t = 0")
            in_lane0 = (v.y is None and v.lane == 0) or (
                v.y is not None and v.y < self.road.merge_boundary_y)
            half = 0.5 * (v.length or geo.length)
            if in_lane0 and v.driver != "replay" and v.x + half >= self.road.accel_lane_end:
                raise LFGCInputError(
                    f"vehicle {v.vehicle_id} starts in the acceleration lane at x = {v.x} m, "
                    f"at or past its end ({self.road.accel_lane_end} m)")
