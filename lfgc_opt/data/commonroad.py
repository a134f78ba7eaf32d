"""Loader for the CommonRoad 2020a US-101 scenarios (optional extra, paper Sec. V-C).

The TUM scenarios ``USA_US101-*_1_T-1.xml`` are short (a few to ~17 s) cuts of NGSIM US-101
in metres with dt = 0.1 s: a lanelet network (five main lanes, the auxiliary lane, and where
the cut reaches them the on-ramp before the auxiliary lane starts or the off-ramp it turns
into) and the recorded states (centre position, orientation, speed) of every vehicle. There is
no lane id; it is reconstructed here from the lanelet geometry:

Lane ids (NGSIM convention). Lanelets are grouped into cross-sections through their
``adj_left`` / ``adj_right`` (same-direction) links. In each cross-section the lanelet with no
left neighbour is lane 1 (median side) and lanes count up to the right. The number of main
lanes is the smallest cross-section width (5 on US-101): lanelets further right are the
auxiliary lane (6). Lanelets with no lateral neighbour that are reached from an auxiliary
lanelet through ``predecessor`` links are on-ramp (7), through ``successor`` links off-ramp
(8) - the auxiliary lane stops being a merge lane where it stops having lane 5 on its left.
Each recorded position gets the lane of the lanelet polygon that contains it (nearest
polygon if none does, nearest centre line if several do, e.g. on a shared boundary).

Road frame. The main direction ``theta`` is the first principal axis of the main-lane centre
vertices, oriented along the lanelets' driving direction; ``(X, Y)`` are coordinates rotated by
``-theta``. US-101 bends by about 1 degree over these cuts (up to ~2.5 m of lateral drift over
180 m), so a pure rotation would put a vehicle driving along the lane 1 m off its lane centre;
the frame is therefore straightened with the lane-5/lane-6 boundary line ``b(X)`` (the right
bound of the lane-5 lanelets, piecewise linear): ``x = X - X_min`` (``X_min`` the upstream end
of lane 5), ``y = Y - b(X) + w_6 / 2``, ``psi = orientation - theta - atan(b'(X))`` with
``b'`` a central difference over +-10 m. ``w_6`` is the median auxiliary-lanelet width, so the
merge-lane centre is at y = 0 and the lane-5 centre at ``+lane_width`` with
``lane_width = (median w_5 + median w_6) / 2``, the lanelet centre-to-centre distance.
``merge_lane_end_x`` is the downstream end of the auxiliary (lane-6) lanelets: the start of the
off-ramp where the cut includes it, otherwise the end of the mapped auxiliary lane (the cut's
end; the real auxiliary lane continues to the Cahuenga off-ramp beyond it).

``commonroad-io`` is imported lazily; install it with ``pip install lfgc-opt[commonroad]``.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..validation import LFGCInputError
from .replay import build_replay_scenarios, find_merges, select_interacting
from .tracks import ReplayRoad, ReplayScenario, Track


class CommonRoadDataError(LFGCInputError):
    """A CommonRoad file parses but holds implausible values (the message names the file,
    the element and the value)."""


#: the source checkout (the shared data sits in ../shared/data next to it)
REPO = Path(__file__).resolve().parents[2]


def default_us101_dir() -> Path:
    """The CommonRoad US-101 recordings: ``$LFGC_US101_DIR``, else
    ``../shared/data/us101-commonroad`` next to the source checkout. One default for the
    replay experiment and for the SUMO path's non-reactive replays."""
    env = os.environ.get("LFGC_US101_DIR")
    return Path(env) if env else (REPO / ".." / "shared" / "data" / "us101-commonroad").resolve()


def _check_values(path, what: str, arr, lo: float, hi: float) -> None:
    """Every entry of ``arr`` finite and within [lo, hi]; else name the first bad one."""
    a = np.asarray(arr, dtype=float)
    bad = ~(np.isfinite(a) & (a >= lo) & (a <= hi))
    if bad.any():
        idx = np.unravel_index(int(np.flatnonzero(bad.ravel())[0]), a.shape)
        val = float(a[idx])
        raise CommonRoadDataError(f"{Path(path).name}: {what} has the value {val:g} at index "
                                  f"{tuple(int(i) for i in idx)}, outside the plausible range "
                                  f"[{lo:g}, {hi:g}] ({int(bad.sum())} bad entries)")


def _check_network(path, net) -> None:
    for ll in net.lanelets:
        for side in ("left_vertices", "center_vertices", "right_vertices"):
            _check_values(path, f"lanelet {ll.lanelet_id} {side}", getattr(ll, side),
                          -MAX_COORDINATE, MAX_COORDINATE)

__all__ = [
    "CommonRoadRecording",
    "LoadError",
    "RoadFrame",
    "build_replay_scenarios",
    "find_merges",
    "lanelet_lane_ids",
    "load_commonroad_scenarios",
    "planning_problems",
    "read_commonroad",
    "scenarios_from_recording",
    "select_interacting",
]

#: Largest plausible |coordinate| [m] of a lanelet vertex or an obstacle position (the
#: US-101 cuts span ~600 m; 1e308 overflows the frame transform).
MAX_COORDINATE = 1e7
#: Plausible speeds [m/s] of a recorded vehicle.
SPEED_RANGE = (-0.5, 100.0)
#: Plausible time step [s] of a recording (``timeStepSize``; 0.1 s on US-101).
DT_RANGE = (1e-3, 10.0)

N_MAIN_LANES_US101 = 5
AUX_LANE, ON_RAMP, OFF_RAMP = 6, 7, 8
SLOPE_HALF_WINDOW = 10.0  # m, half window of the central difference for b'(X)


def _open(path: str | os.PathLike):
    try:
        from commonroad.common.file_reader import CommonRoadFileReader
    except ImportError as exc:  # pragma: no cover - depends on the environment
        raise ImportError(
            "reading CommonRoad scenarios needs commonroad-io: pip install lfgc-opt[commonroad]"
        ) from exc
    return CommonRoadFileReader(str(path)).open()


# --------------------------------------------------------------------------------------
# lanes
# --------------------------------------------------------------------------------------
def lanelet_lane_ids(lanelet_network, n_main_lanes: int | None = None) -> dict[int, int]:
    """Map lanelet id -> NGSIM-style lane id (see the module docstring).

    ``n_main_lanes`` defaults to the smallest cross-section width found in the network.
    Lanelets that cannot be placed are left out of the mapping.
    """
    lanelets = {ll.lanelet_id: ll for ll in lanelet_network.lanelets}
    rank: dict[int, int] = {}
    sections: list[list[int]] = []
    for ll in lanelets.values():
        if ll.adj_left is not None and ll.adj_left_same_direction:
            continue
        if ll.adj_right is None or not ll.adj_right_same_direction:
            continue  # no lateral neighbour at all: a ramp, handled below
        row, cur = [], ll
        while cur is not None and cur.lanelet_id not in rank:
            rank[cur.lanelet_id] = len(row)
            row.append(cur.lanelet_id)
            nxt = cur.adj_right if cur.adj_right_same_direction else None
            cur = lanelets.get(nxt) if nxt is not None else None
        sections.append(row)
    if not sections:
        return {}
    n_main = min(len(r) for r in sections) if n_main_lanes is None else n_main_lanes
    lane = {lid: AUX_LANE if r >= n_main else r + 1 for lid, r in rank.items()}
    aux = [lid for lid, ln in lane.items() if ln == AUX_LANE]
    for attr, value in (("predecessor", ON_RAMP), ("successor", OFF_RAMP)):
        stack = list(aux)
        while stack:
            for nxt in getattr(lanelets[stack.pop()], attr):
                if nxt in lanelets and nxt not in lane:
                    lane[nxt] = value
                    stack.append(nxt)
    return lane


def _assign_lanes(points: np.ndarray, polys: list, lines: list, lane_of: np.ndarray) -> np.ndarray:
    """Lane id of each point: containing lanelet polygon, ties by centre-line distance."""
    import shapely

    pts = shapely.points(points)
    d_poly = np.stack([shapely.distance(p, pts) for p in polys])
    d_line = np.stack([shapely.distance(c, pts) for c in lines])
    # inside a polygon (distance 0) always beats outside; then nearest centre line
    score = np.where(d_poly <= 1e-9, 0.0, 1e6 + d_poly) + d_line
    return lane_of[np.argmin(score, axis=0)]


# --------------------------------------------------------------------------------------
# road frame
# --------------------------------------------------------------------------------------
@dataclass(frozen=True)
class RoadFrame:
    """Straightened road frame of one CommonRoad scenario (see the module docstring)."""

    origin: np.ndarray  # (2,) rotation centre in scenario coordinates
    theta: float  # main road direction [rad]
    x0: float  # X of the road-frame origin
    y_offset: float  # w_6 / 2
    b_x: np.ndarray  # sorted X of the lane-5/6 boundary vertices
    b_y: np.ndarray  # its Y

    def _rotate(self, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        c, s = np.cos(self.theta), np.sin(self.theta)
        d = np.asarray(p, dtype=float) - self.origin
        return d[..., 0] * c + d[..., 1] * s, -d[..., 0] * s + d[..., 1] * c

    def boundary(self, X: np.ndarray) -> np.ndarray:
        return np.interp(X, self.b_x, self.b_y)

    def boundary_slope(self, X: np.ndarray) -> np.ndarray:
        lo = np.clip(X - SLOPE_HALF_WINDOW, self.b_x[0], self.b_x[-1])
        hi = np.clip(X + SLOPE_HALF_WINDOW, self.b_x[0], self.b_x[-1])
        span = np.maximum(hi - lo, 1e-6)
        return (self.boundary(hi) - self.boundary(lo)) / span

    def to_road(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Scenario (x, y) points (..., 2) -> road-frame (x, y)."""
        X, Y = self._rotate(points)
        return X - self.x0, Y - self.boundary(X) + self.y_offset

    def heading(self, points: np.ndarray, orientation: np.ndarray) -> np.ndarray:
        """Scenario orientation at ``points`` -> road-frame heading in (-pi, pi]."""
        X, _ = self._rotate(points)
        psi = np.asarray(orientation, dtype=float) - self.theta - np.arctan(self.boundary_slope(X))
        return np.arctan2(np.sin(psi), np.cos(psi))

    def state(self, position, velocity: float, orientation: float) -> np.ndarray:
        """Road-frame [x, y, v, psi] of one scenario state."""
        p = np.asarray(position, dtype=float)[None, :]
        x, y = self.to_road(p)
        return np.array([x[0], y[0], float(velocity), self.heading(p, [orientation])[0]])


def _road_frame(net, lane: Mapping[int, int]) -> tuple[RoadFrame, ReplayRoad]:
    by_lane: dict[int, list] = {}
    for ll in net.lanelets:
        if ll.lanelet_id in lane:
            by_lane.setdefault(lane[ll.lanelet_id], []).append(ll)
    if not by_lane.get(5) or not by_lane.get(AUX_LANE):
        raise ValueError("lanelet network has no lane 5 next to an auxiliary lane")
    main = [ll for k in range(1, 6) for ll in by_lane.get(k, [])]
    P = np.vstack([ll.center_vertices for ll in main])
    origin = P.mean(axis=0)
    _, _, vt = np.linalg.svd(P - origin, full_matrices=False)
    d = vt[0]
    travel = np.sum([ll.center_vertices[-1] - ll.center_vertices[0] for ll in main], axis=0)
    if float(d @ travel) < 0:
        d = -d
    theta = float(np.arctan2(d[1], d[0]))

    def widths(ls):
        return np.concatenate(
            [np.linalg.norm(ll.left_vertices - ll.right_vertices, axis=1) for ll in ls]
        )

    w5 = float(np.median(widths(by_lane[5])))
    w6 = float(np.median(widths(by_lane[AUX_LANE])))
    tmp = RoadFrame(origin, theta, 0.0, 0.0, np.zeros(2), np.zeros(2))
    bx, by = tmp._rotate(np.vstack([ll.right_vertices for ll in by_lane[5]]))
    # average duplicated vertices at lanelet joints, keep strictly increasing X
    bx_u, inv = np.unique(np.round(bx, 6), return_inverse=True)
    by_u = np.bincount(inv, weights=by) / np.bincount(inv)
    c5x, _ = tmp._rotate(np.vstack([ll.center_vertices for ll in by_lane[5]]))
    x0 = float(c5x.min())
    frame = RoadFrame(origin, theta, x0, 0.5 * w6, bx_u, by_u)
    aux_end, _ = frame.to_road(np.vstack([ll.center_vertices[-1:] for ll in by_lane[AUX_LANE]]))
    road = ReplayRoad(
        lane_width=0.5 * (w5 + w6),
        merge_lane_end_x=float(aux_end.max()),
        n_main_lanes=N_MAIN_LANES_US101,
    )
    return frame, road


# --------------------------------------------------------------------------------------
# recordings
# --------------------------------------------------------------------------------------
@dataclass(frozen=True)
class CommonRoadRecording:
    """Everything read from one CommonRoad file, in the road frame."""

    name: str  # benchmark id, e.g. "USA_US101-22_1_T-1"
    source: str  # file path
    tracks: dict[int, Track]
    road: ReplayRoad
    frame: RoadFrame
    lanelet_lanes: dict[int, int]  # lanelet id -> NGSIM-style lane id
    dt: float
    planning_problems: dict[int, np.ndarray] = field(default_factory=dict)
    lanelet_centers: dict[int, np.ndarray] = field(default_factory=dict)  # id -> (n, 2) x, y


@dataclass(frozen=True)
class LoadError:
    """A scenario file that could not be loaded."""

    file: str
    reason: str

    def __str__(self) -> str:
        return f"{self.file}: {self.reason}"


def _states(obstacle) -> list:
    states = [obstacle.initial_state]
    pred = getattr(obstacle, "prediction", None)
    traj = getattr(pred, "trajectory", None)
    if traj is not None:
        states.extend(traj.state_list)
    return states


def read_commonroad(path: str | os.PathLike) -> CommonRoadRecording:
    """Read one CommonRoad US-101 file: a road-frame :class:`Track` per dynamic obstacle,
    the lane ids, the :class:`ReplayRoad` and the planning problems' initial states.

    Raises whatever the reader raises for a malformed file and ``ValueError`` for a network
    without the expected lanes or a vehicle with non-consecutive time steps.
    """
    import shapely

    path = Path(path)
    scenario, pps = _open(path)
    net = scenario.lanelet_network
    try:
        dt = float(scenario.dt)
    except (TypeError, ValueError):
        raise CommonRoadDataError(f"{path.name}: timeStepSize {scenario.dt!r} is not a "
                                  f"number") from None
    if not (np.isfinite(dt) and DT_RANGE[0] <= dt <= DT_RANGE[1]):
        raise CommonRoadDataError(f"{path.name}: timeStepSize = {dt:g} s is outside the "
                                  f"plausible range [{DT_RANGE[0]:g}, {DT_RANGE[1]:g}] s")
    _check_network(path, net)
    lane = lanelet_lane_ids(net)
    frame, road = _road_frame(net, lane)

    placed = [ll for ll in net.lanelets if ll.lanelet_id in lane]
    polys = [shapely.Polygon(ll.polygon.vertices) for ll in placed]
    lines = [shapely.LineString(ll.center_vertices) for ll in placed]
    lane_of = np.array([lane[ll.lanelet_id] for ll in placed], dtype=np.int64)

    obstacles = list(scenario.dynamic_obstacles)
    per_obs = []
    for ob in obstacles:
        st = _states(ob)
        steps = np.array([s.time_step for s in st], dtype=np.int64)
        if np.any(np.diff(steps) != 1):
            raise ValueError(f"obstacle {ob.obstacle_id}: time steps are not consecutive")
        pos = np.array([s.position for s in st], dtype=float).reshape(-1, 2)
        vel = np.array([float(s.velocity) for s in st])
        ori = np.array([float(s.orientation) for s in st])
        oid = ob.obstacle_id
        _check_values(path, f"obstacle {oid} position", pos, -MAX_COORDINATE, MAX_COORDINATE)
        _check_values(path, f"obstacle {oid} velocity", vel, *SPEED_RANGE)
        _check_values(path, f"obstacle {oid} orientation", ori, -100.0, 100.0)
        shape = ob.obstacle_shape
        for dim in ("length", "width"):
            val = getattr(shape, dim, None)
            if val is not None:
                _check_values(path, f"obstacle {oid} shape {dim}", [float(val)], 1e-3, 100.0)
        per_obs.append((steps, pos, vel, ori))
    tracks: dict[int, Track] = {}
    if per_obs:
        allp = np.vstack([p for _, p, _, _ in per_obs])
        lanes_all = _assign_lanes(allp, polys, lines, lane_of)
        x_all, y_all = frame.to_road(allp)
        psi_all = frame.heading(allp, np.concatenate([o for _, _, _, o in per_obs]))
        k = 0
        for ob, (steps, _, vel, _) in zip(obstacles, per_obs):
            s = slice(k, k + len(steps))
            k += len(steps)
            shape = ob.obstacle_shape
            tracks[int(ob.obstacle_id)] = Track(
                vehicle_id=int(ob.obstacle_id),
                frames=steps,
                t=steps * dt,
                x=x_all[s],
                y=y_all[s],
                v=vel,
                psi=psi_all[s],
                lane=lanes_all[s],
                length=float(getattr(shape, "length", 0.0)),
                width=float(getattr(shape, "width", 0.0)),
            )
    pp = {
        int(pid): frame.state(
            p.initial_state.position, p.initial_state.velocity, p.initial_state.orientation
        )
        for pid, p in pps.planning_problem_dict.items()
    }
    centers = {}
    for ll in net.lanelets:
        cx, cy = frame.to_road(ll.center_vertices)
        centers[int(ll.lanelet_id)] = np.column_stack([cx, cy])
    return CommonRoadRecording(
        name=str(scenario.scenario_id),
        source=str(path),
        tracks=tracks,
        road=road,
        frame=frame,
        lanelet_lanes=lane,
        dt=dt,
        planning_problems=pp,
        lanelet_centers=centers,
    )


def planning_problems(path: str | os.PathLike) -> dict[int, np.ndarray]:
    """Initial states of the file's planning problems as road-frame ``[x, y, v, psi]``,
    keyed by planning-problem id (scenarios 22-25: the ego starts on the ramp / auxiliary
    lane)."""
    return read_commonroad(path).planning_problems


def scenarios_from_recording(rec: CommonRoadRecording, **kwargs) -> list[ReplayScenario]:
    """:func:`~lfgc_opt.data.replay.build_replay_scenarios` for one recording."""
    kwargs.setdefault("dt", rec.dt)
    kwargs.setdefault("name_prefix", rec.name)
    meta = dict(kwargs.pop("meta", None) or {})
    meta.setdefault("dataset", "commonroad-us101")
    return build_replay_scenarios(rec.tracks, rec.road, source=rec.source, meta=meta, **kwargs)


def load_commonroad_scenarios(
    directory: str | os.PathLike, pattern: str = "*.xml", **kwargs
) -> tuple[list[ReplayScenario], list[LoadError]]:
    """Replay scenarios of every recorded merge in the CommonRoad files of ``directory``.

    Returns ``(scenarios, errors)``: a file that cannot be read (malformed or truncated XML,
    missing lanes, ...) becomes a :class:`LoadError` (file name and reason) and the other files
    still load. ``kwargs`` go to :func:`~lfgc_opt.data.replay.build_replay_scenarios`
    (``lead_time_s``, ``headway_s``, ...). Files are processed in natural order of their
    scenario number.
    """
    _open_check()
    directory = Path(directory)
    if not directory.is_dir():
        raise FileNotFoundError(f"no such directory: {directory}")
    scenarios: list[ReplayScenario] = []
    errors: list[LoadError] = []
    for path in sorted(directory.glob(pattern), key=_natural_key):
        try:
            rec = read_commonroad(path)
            scenarios.extend(scenarios_from_recording(rec, **kwargs))
        except ImportError:
            raise
        except Exception as exc:  # noqa: BLE001 - any failure of one file is reported
            errors.append(LoadError(path.name, f"{type(exc).__name__}: {exc}"))
    return scenarios, errors


def _open_check() -> None:
    try:
        import commonroad  # noqa: F401
    except ImportError as exc:
        raise ImportError(
            "reading CommonRoad scenarios needs commonroad-io: pip install lfgc-opt[commonroad]"
        ) from exc


def _natural_key(path: Path):
    import re

    return [int(t) if t.isdigit() else t for t in re.split(r"(\d+)", path.name)]
