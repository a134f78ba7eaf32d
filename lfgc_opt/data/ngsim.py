"""Loader for raw NGSIM US-101 trajectory text files (paper Sec. V-C).

Raw format (one row per vehicle and 0.1 s frame, 18 whitespace-separated columns)::

    Vehicle_ID Frame_ID Total_Frames Global_Time Local_X Local_Y Global_X Global_Y
    v_Length v_Width v_Class v_Vel v_Acc Lane_ID Preceding Following Space_Headway
    Time_Headway

Units are feet, ft/s and milliseconds (``Global_Time``). ``Local_Y`` is the longitudinal
position of the vehicle's *front centre* along the section (driving direction), ``Local_X``
the lateral position of the front centre measured from the left (median) edge of the section,
growing towards the outside (right) lanes. Lane ids: 1-5 main lanes counted from the median,
6 auxiliary lane, 7 on-ramp, 8 off-ramp.

Conversion to the road frame of :mod:`lfgc_opt.data.tracks`:

- ``x = 0.3048 * Local_Y - length / 2`` (vehicle centre, the convention of every Track);
- ``y = y_merge - 0.3048 * Local_X`` (left positive) where ``y_merge`` is the merge-lane
  (lane 6) centre in metres from the left edge: by default the median ``Local_X`` of all
  lane-6 samples in the file (fallback: lane-5 median + one lane width, else 5.5 standard
  12 ft lanes);
- positions are smoothed per vehicle with a Savitzky-Golay filter (``scipy.signal.savgol_filter``,
  window 21 samples = 2.1 s, polynomial order 3, as in the paper following Altché & de La
  Fortelle 2017); speed and heading are recomputed from the smoothed positions:
  ``v = |d(x, y)/dt|`` and ``psi = atan2(dy, dx)``, with the derivatives taken from the same
  local cubic fits (``savgol_filter(..., deriv=1)``), i.e. the analytic derivative of the
  smoothed curve. The recorded ``v_Vel`` / ``v_Acc`` are not used (they are the noisy numerical
  derivatives the filter is meant to replace). Heading is held at its last value while the
  vehicle is (nearly) stopped, where ``atan2`` of the noise would be meaningless. A vehicle
  with fewer than 21 samples is smoothed with the largest odd window that fits (plain
  finite differences below polyorder + 2 samples).

Malformed input raises :class:`NGSIMFormatError` naming the file, the (1-based) line and the
problem; nothing is returned half-parsed.

Merge detection, interacting-vehicle selection and replay construction are shared with the
CommonRoad loader and live in :mod:`lfgc_opt.data.replay`; they are re-exported here.

Size (~520 lines): the NGSIM reader, its smoothing and the merge extraction; one data
format, one module.
"""

from __future__ import annotations

import math
import os
import re
from pathlib import Path

import numpy as np
from scipy.signal import savgol_filter

from .replay import (
    build_replay_scenarios,
    find_merges,
    format_statistics_table,
    select_interacting,
    statistics_table,
)
from .tracks import ReplayRoad, Track

__all__ = [
    "COLUMNS",
    "FT",
    "NGSIMFormatError",
    "SAVGOL_POLYORDER",
    "SAVGOL_WINDOW",
    "US101_PERIODS",
    "build_replay_scenarios",
    "estimate_road",
    "find_merges",
    "format_statistics_table",
    "load_ngsim_scenarios",
    "read_ngsim",
    "select_interacting",
    "smooth_track_xy",
    "statistics_table",
    "us101_period",
]

FT = 0.3048  #: metres per foot (exact)
DT = 0.1  #: NGSIM sampling period [s]
SAVGOL_WINDOW = 21  #: Savitzky-Golay window [samples] (paper Sec. V-C)
SAVGOL_POLYORDER = 3  #: Savitzky-Golay polynomial order
STOP_SPEED = 0.5  #: below this speed [m/s] the heading is held (atan2 of noise otherwise)
DEFAULT_LANE_WIDTH_FT = 12.0  #: US-101 lane width used only when the file holds no lane 5/6

COLUMNS = (
    "Vehicle_ID",
    "Frame_ID",
    "Total_Frames",
    "Global_Time",
    "Local_X",
    "Local_Y",
    "Global_X",
    "Global_Y",
    "v_Length",
    "v_Width",
    "v_Class",
    "v_Vel",
    "v_Acc",
    "Lane_ID",
    "Preceding",
    "Following",
    "Space_Headway",
    "Time_Headway",
)
_C = {name: k for k, name in enumerate(COLUMNS)}
_INTEGER_COLUMNS = ("Vehicle_ID", "Frame_ID", "Lane_ID")

#: The three 15-minute US-101 periods (local time, 15 June 2005) and their labels.
US101_PERIODS = ("7:50 to 8:05 am", "8:05 to 8:20 am", "8:20 to 8:35 am")


#: Bad lines listed in one :class:`NGSIMFormatError` (the first is ``err.line``).
MAX_REPORTED_LINES = 20

#: Plausible ranges of the columns the loader uses (NGSIM units: ft, ids). US-101's
#: section is ~2100 ft long and ~80 ft wide; lanes 1-8 (module docstring). Anything
#: outside is a corrupted or foreign file, not traffic.
PLAUSIBLE = {
    "Vehicle_ID": (0, 1e9),
    "Frame_ID": (0, 1e9),
    "Local_X": (-1000.0, 1000.0),
    "Local_Y": (-1e5, 1e5),
    "v_Length": (0.0, 200.0),
    "v_Width": (0.0, 50.0),
    "Lane_ID": (1, 8),
}
#: Largest plausible smoothed speed [m/s] of a recorded vehicle.
MAX_SPEED = 100.0


class NGSIMFormatError(ValueError):
    """A raw NGSIM file is malformed; the message names the file, line and problem.

    ``line`` / ``problem``: the first bad line; ``others``: further ``(line, problem)``
    (up to :data:`MAX_REPORTED_LINES` in all), listed in the message too; ``n_bad``: the
    number of bad lines found."""

    def __init__(self, path: str | os.PathLike, line: int | None, problem: str,
                 others=(), n_bad: int | None = None):
        self.path = str(path)
        self.line = line
        self.problem = problem
        self.others = list(others)
        self.n_bad = n_bad if n_bad is not None else 1 + len(self.others)
        where = f"{self.path}, line {line}" if line is not None else self.path
        msg = f"{where}: {problem}"
        if self.others:
            groups: dict[str, list[int]] = {}
            for ln, pr in self.others:
                groups.setdefault(pr, []).append(ln)
            listed = "; ".join(
                f"line{'s' if len(lns) > 1 else ''} {', '.join(map(str, lns))}: "
                f"{'the same' if pr == problem else pr}" for pr, lns in groups.items())
            more = self.n_bad - 1 - len(self.others)
            msg += (f" [{self.n_bad} bad lines in all; also {listed}"
                    + (f"; and {more} more" if more > 0 else "") + "]")
        super().__init__(msg)


def _fmt_num(v) -> str:
    """A number as ``5.5`` (not ``np.float64(5.5)``); integral values without ``.0``."""
    v = float(v)
    return str(int(v)) if v.is_integer() and abs(v) < 1e15 else f"{v:g}"


def _raise_problems(path: Path, problems: list[tuple[int, str]]) -> None:
    """Raise one error for all ``(line, problem)`` found (sorted by line)."""
    if not problems:
        return
    problems = sorted(problems, key=lambda p: p[0])
    first, rest = problems[0], problems[1:MAX_REPORTED_LINES]
    raise NGSIMFormatError(path, first[0], first[1], rest, n_bad=len(problems))


# --------------------------------------------------------------------------------------
# parsing
# --------------------------------------------------------------------------------------
def _is_header(fields: list[str]) -> bool:
    return bool(fields) and fields[0].lower().strip('"') == "vehicle_id"


def _line_problem(line: str) -> str | None:
    """What is wrong with one data line (column count, non-numeric / non-finite value)."""
    fields = line.split()
    if len(fields) != len(COLUMNS):
        hint = ""
        for sep in (",", ";", "|"):
            if sep in line:
                hint = (f" (the line holds {sep!r}: raw NGSIM files are whitespace-separated; "
                        f"convert the delimiter first, e.g. tr '{sep}' ' ')")
                break
        return f"expected {len(COLUMNS)} columns, found {len(fields)}{hint}"
    for k, tok in enumerate(fields):
        try:
            val = float(tok)
        except ValueError:
            return f"non-numeric value {tok!r} in column {k + 1} ({COLUMNS[k]})"
        if not math.isfinite(val):
            return f"non-finite value {tok!r} in column {k + 1} ({COLUMNS[k]})"
    return None


def _diagnose(path: Path, lines: list[str], line_numbers: np.ndarray) -> NGSIMFormatError:
    """All offending lines, the slow way (only called when the fast path failed)."""
    problems = []
    for ln in line_numbers:
        pr = _line_problem(lines[ln - 1])
        if pr is not None:
            problems.append((int(ln), pr))
    try:
        _raise_problems(path, problems)
    except NGSIMFormatError as err:
        return err
    return NGSIMFormatError(path, None, "could not parse the file")


def _non_ascii_error(path: Path) -> NGSIMFormatError:
    """Name the lines holding non-ASCII bytes."""
    raw = path.read_bytes()
    problems = []
    for k, line in enumerate(raw.split(b"\n")):
        bad = next((j for j, c in enumerate(line) if c > 127), None)
        if bad is not None:
            problems.append((k + 1, f"not an ASCII text file (byte 0x{line[bad]:02x} in column "
                                    f"{bad + 1} of the line)"))
    try:
        _raise_problems(path, problems)
    except NGSIMFormatError as err:
        return err
    return NGSIMFormatError(path, None, "not an ASCII text file")


def _parse(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """All rows as a float array (n, 18) and their 1-based line numbers; validates values.
    Every bad line is reported (up to :data:`MAX_REPORTED_LINES` listed)."""
    try:
        text = path.read_text(encoding="ascii", errors="strict")
    except UnicodeDecodeError:
        raise _non_ascii_error(path) from None
    lines = text.splitlines()
    line_numbers = np.array([k + 1 for k, ln in enumerate(lines) if ln.strip()], dtype=np.int64)
    if len(line_numbers) and _is_header(lines[line_numbers[0] - 1].split()):
        line_numbers = line_numbers[1:]
    if len(line_numbers) == 0:
        raise NGSIMFormatError(path, None, "no data rows")
    try:
        data = np.loadtxt(
            [lines[k - 1] for k in line_numbers], dtype=np.float64, comments=None, ndmin=2
        )
    except ValueError:
        raise _diagnose(path, lines, line_numbers) from None
    if data.shape[1] != len(COLUMNS):
        raise _diagnose(path, lines, line_numbers)
    problems: dict[int, str] = {}  # line -> its first problem

    def add(rows, problem_of):
        for r in rows:
            ln = int(line_numbers[r])
            if ln not in problems:
                problems[ln] = problem_of(r)

    bad = ~np.isfinite(data)
    if bad.any():
        for row, col in np.argwhere(bad):
            ln = int(line_numbers[row])
            if ln not in problems:
                problems[ln] = (f"non-finite value {lines[ln - 1].split()[col]!r} "
                                f"in column {col + 1} ({COLUMNS[col]})")
    with np.errstate(invalid="ignore"):
        for name in _INTEGER_COLUMNS:
            col = data[:, _C[name]]
            add(np.flatnonzero(np.isfinite(col) & (col != np.round(col))),
                lambda r, col=col, name=name: f"{name} must be an integer, got "
                                              f"{_fmt_num(col[r])}")
        for name in ("v_Length", "v_Width"):
            col = data[:, _C[name]]
            add(np.flatnonzero(col <= 0),
                lambda r, col=col, name=name: f"{name} must be > 0, got {_fmt_num(col[r])}")
        for name, (lo, hi) in PLAUSIBLE.items():
            col = data[:, _C[name]]
            add(np.flatnonzero((col < lo) | (col > hi)),
                lambda r, col=col, name=name, lo=lo, hi=hi:
                f"{name} = {_fmt_num(col[r])} is outside the plausible range "
                f"[{_fmt_num(lo)}, {_fmt_num(hi)}]")
    _raise_problems(path, list(problems.items()))
    return data, line_numbers


def _check_frames(path: Path, vid: np.ndarray, frame: np.ndarray, line_numbers: np.ndarray):
    """Per vehicle (in file order) frames must increase by exactly one; raise otherwise."""
    order = np.argsort(vid, kind="stable")
    v, f, ln = vid[order], frame[order], line_numbers[order]
    same = v[1:] == v[:-1]
    step = np.diff(f)
    problems = []
    for mask, what in (
        (same & (step == 0), "duplicated frame"),
        (same & (step < 0), "non-monotonic frames"),
        (same & (step > 1), "frame gap"),
    ):
        idx = np.flatnonzero(mask)
        if len(idx):
            k = idx[np.argmin(ln[idx + 1])]
            problems.append((int(ln[k + 1]), k, what))
    if problems:
        line, k, what = min(problems)
        raise NGSIMFormatError(
            path,
            line,
            f"{what}: vehicle {int(v[k + 1])} frame {int(f[k + 1])} follows frame {int(f[k])} "
            f"(line {int(ln[k])})",
        )


def _merge_lane_center(data: np.ndarray) -> float:
    """Lateral position [m from the left edge] of the merge-lane (6) centre."""
    lane = data[:, _C["Lane_ID"]]
    lx = data[:, _C["Local_X"]] * FT
    if np.any(lane == 6):
        return float(np.median(lx[lane == 6]))
    if np.any(lane == 5):
        return float(np.median(lx[lane == 5])) + DEFAULT_LANE_WIDTH_FT * FT
    return 5.5 * DEFAULT_LANE_WIDTH_FT * FT


# --------------------------------------------------------------------------------------
# smoothing
# --------------------------------------------------------------------------------------
def smooth_track_xy(
    x: np.ndarray,
    y: np.ndarray,
    dt: float = DT,
    window: int = SAVGOL_WINDOW,
    polyorder: int = SAVGOL_POLYORDER,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Savitzky-Golay smoothed positions and their time derivatives (paper Sec. V-C).

    Returns ``(xs, ys, vx, vy)``. The window shrinks to the largest odd length that fits a short
    track; tracks with fewer than ``polyorder + 2`` samples are returned unsmoothed with
    finite-difference derivatives (``np.gradient``; zero for a single sample).
    """
    x = np.asarray(x, dtype=float)
    y = np.asarray(y, dtype=float)
    n = len(x)
    w = min(window, n if n % 2 else n - 1)
    if w >= polyorder + 2:
        kw = {"window_length": w, "polyorder": polyorder, "mode": "interp"}
        xs = savgol_filter(x, **kw)
        ys = savgol_filter(y, **kw)
        vx = savgol_filter(x, deriv=1, delta=dt, **kw)
        vy = savgol_filter(y, deriv=1, delta=dt, **kw)
        return xs, ys, vx, vy
    if n >= 2:
        return x.copy(), y.copy(), np.gradient(x, dt), np.gradient(y, dt)
    return x.copy(), y.copy(), np.zeros(n), np.zeros(n)


def _heading(vx: np.ndarray, vy: np.ndarray, speed: np.ndarray) -> np.ndarray:
    """atan2(vy, vx), held (forward then backward filled) where the vehicle is stopped."""
    psi = np.arctan2(vy, vx)
    moving = speed >= STOP_SPEED
    if moving.all():
        return psi
    if not moving.any():
        return np.zeros_like(psi)
    idx = np.where(moving, np.arange(len(psi)), -1)
    idx = np.maximum.accumulate(idx)
    idx[idx < 0] = np.flatnonzero(moving)[0]
    return psi[idx]


# --------------------------------------------------------------------------------------
# public API
# --------------------------------------------------------------------------------------
def read_ngsim(
    path: str | os.PathLike,
    *,
    merge_lane_center_m: float | None = None,
    smooth: bool = True,
    window: int = SAVGOL_WINDOW,
    polyorder: int = SAVGOL_POLYORDER,
) -> dict[int, Track]:
    """Read a raw NGSIM US-101 trajectory file into road-frame :class:`Track` objects.

    See the module docstring for the unit conversion, the road frame and the Savitzky-Golay
    smoothing (paper Sec. V-C). ``merge_lane_center_m``: lateral distance [m] of the merge-lane
    centre from the left edge of the section (``Local_X`` datum); estimated from the file's
    lane-6 samples when ``None``. ``smooth=False`` keeps the raw positions (derivatives still
    by the same filter-free finite differences, for diagnostics).

    Raises :class:`NGSIMFormatError` for a wrong column count, a non-numeric / NaN / infinite
    value, a non-integer id, a non-positive vehicle size, or a vehicle whose frames are
    duplicated, decreasing or have gaps (rows of one vehicle may be interleaved with other
    vehicles', as in time-sorted exports, but must be in increasing frame order). Returns
    ``{Vehicle_ID: Track}``.
    """
    if not isinstance(path, (str, os.PathLike)):
        raise NGSIMFormatError(str(path), None, f"the path must be a str or a path, got "
                                                f"{type(path).__name__}")
    path = Path(path)
    try:
        data, line_numbers = _parse(path)
    except OSError as exc:
        raise NGSIMFormatError(path, None, f"cannot read file: {exc.strerror or exc}") from None
    vid = data[:, _C["Vehicle_ID"]].astype(np.int64)
    frame = data[:, _C["Frame_ID"]].astype(np.int64)
    _check_frames(path, vid, frame, line_numbers)

    y_merge = _merge_lane_center(data) if merge_lane_center_m is None else merge_lane_center_m
    order = np.lexsort((frame, vid))
    data, vid, frame = data[order], vid[order], frame[order]
    bounds = np.flatnonzero(np.r_[True, vid[1:] != vid[:-1], True])

    length_all = data[:, _C["v_Length"]] * FT
    width_all = data[:, _C["v_Width"]] * FT
    x_all = data[:, _C["Local_Y"]] * FT - 0.5 * length_all
    y_all = y_merge - data[:, _C["Local_X"]] * FT
    lane_all = data[:, _C["Lane_ID"]].astype(np.int64)

    tracks: dict[int, Track] = {}
    for a, b in zip(bounds[:-1], bounds[1:]):
        s = slice(a, b)
        if smooth:
            xs, ys, vx, vy = smooth_track_xy(x_all[s], y_all[s], DT, window, polyorder)
        else:
            xs, ys, vx, vy = smooth_track_xy(x_all[s], y_all[s], DT, window=1, polyorder=polyorder)
        speed = np.hypot(vx, vy)
        if not np.all(speed <= MAX_SPEED):
            k = int(np.argmax(~(speed <= MAX_SPEED)))
            raise NGSIMFormatError(
                path, None, f"vehicle {int(vid[a])} reaches an implausible speed of "
                f"{float(speed[k]):.4g} m/s (> {MAX_SPEED:g}) at frame {int(frame[a + k])}: its "
                f"positions jump")
        fr = frame[s].copy()
        tracks[int(vid[a])] = Track(
            vehicle_id=int(vid[a]),
            frames=fr,
            t=fr * DT,
            x=xs,
            y=ys,
            v=speed,
            psi=_heading(vx, vy, speed),
            lane=lane_all[s].copy(),
            length=float(np.median(length_all[s])),
            width=float(np.median(width_all[s])),
        )
    return tracks


def estimate_road(
    tracks: dict[int, Track],
    merge_lane: int = 6,
    target_lane: int = 5,
    end_quantile: float = 0.995,
    n_main_lanes: int = 5,
) -> ReplayRoad:
    """Straight-road approximation of an NGSIM section from its tracks.

    ``lane_width``: median lateral distance between target-lane and merge-lane samples
    (y = 0 is the merge-lane centre, so the median ``y`` of target-lane samples minus the
    median ``y`` of merge-lane samples); ``merge_lane_end_x``: the ``end_quantile`` quantile of
    the ``x`` of merge-lane samples (the point where lane 6 ends at the off-ramp; a high
    quantile rather than the maximum so one mislabelled sample does not move it). Falls back
    to a 12 ft lane when a lane is absent. Raises ``ValueError`` without merge-lane samples.
    """
    lanes = np.concatenate([tr.lane for tr in tracks.values()]) if tracks else np.zeros(0)
    if not np.any(lanes == merge_lane):
        raise ValueError(f"no samples in merge lane {merge_lane}: cannot place its end")
    ys = np.concatenate([tr.y for tr in tracks.values()])
    xs = np.concatenate([tr.x for tr in tracks.values()])
    in_merge = lanes == merge_lane
    in_target = lanes == target_lane
    if in_target.any():
        width = float(np.median(ys[in_target]) - np.median(ys[in_merge]))
    else:
        width = DEFAULT_LANE_WIDTH_FT * FT
    return ReplayRoad(
        lane_width=width,
        merge_lane_end_x=float(np.quantile(xs[in_merge], end_quantile)),
        n_main_lanes=n_main_lanes,
    )


_PERIOD_RE = re.compile(r"(\d{4})(am|pm)-(\d{4})(am|pm)", re.IGNORECASE)


def us101_period(path: str | os.PathLike) -> str | None:
    """Period label from an NGSIM file name, e.g. ``trajectories-0750am-0805am.txt`` ->
    ``"7:50 to 8:05 am"`` (the column labels of the paper's table); ``None`` if absent."""
    m = _PERIOD_RE.search(Path(path).name)
    if not m:
        return None
    a, am_a, b, am_b = m.groups()

    def hm(s: str) -> str:
        return f"{int(s[:2])}:{s[2:]}"

    if am_a.lower() == am_b.lower():
        return f"{hm(a)} to {hm(b)} {am_b.lower()}"
    return f"{hm(a)} {am_a.lower()} to {hm(b)} {am_b.lower()}"


def load_ngsim_scenarios(
    path: str | os.PathLike,
    road: ReplayRoad | None = None,
    **kwargs,
) -> list:
    """Read a raw NGSIM file and turn every recorded merge into a replay scenario.

    ``road`` defaults to :func:`estimate_road` on the file's tracks; ``kwargs`` go to
    :func:`~lfgc_opt.data.replay.build_replay_scenarios`. Each scenario's ``meta`` holds
    ``dataset='ngsim-us101'`` and ``period`` (from the file name, see :func:`us101_period`),
    the column label of the paper's result table.
    """
    tracks = read_ngsim(path)
    if road is None:
        road = estimate_road(tracks)
    meta = dict(kwargs.pop("meta", None) or {})
    meta.setdefault("dataset", "ngsim-us101")
    meta.setdefault("period", us101_period(path))
    kwargs.setdefault("source", str(path))
    kwargs.setdefault("name_prefix", Path(path).stem)
    return build_replay_scenarios(tracks, road, meta=meta, dt=DT, **kwargs)
