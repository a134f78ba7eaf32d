"""Dataset-independent replay logic shared by the NGSIM and CommonRoad loaders.

Everything here works on :class:`~lfgc_opt.data.tracks.Track` objects in the road frame, so
the raw NGSIM loader (:mod:`lfgc_opt.data.ngsim`) and the CommonRoad loader
(:mod:`lfgc_opt.data.commonroad`) share exactly one implementation of

- merge detection (:func:`find_merges`),
- the selection of interacting vehicles (:func:`select_interacting`),
- turning a recorded merge into a closed-loop replay test (:func:`build_replay_scenarios`),
- the result table of the paper (:func:`statistics_table`, Table "Statistics of validating
  the LFGC using the US101 traffic dataset").

Paper reference: Section V-C ("Interacting vehicles following traffic data"): merging
vehicles are identified on the on-ramp / auxiliary lane; the interacting vehicles are the first
target-lane vehicle within a 2 s time-headway box ahead of the ego and the two vehicles behind
it; every other vehicle is an environmental vehicle; the replay is non-reactive.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence

import numpy as np

from ..selection import select_interacting_indices
from .tracks import MergeEvent, ReplayRoad, ReplayScenario, Track

__all__ = [
    "OUTCOMES",
    "build_replay_scenarios",
    "cut_track",
    "find_merges",
    "format_statistics_table",
    "lane_at",
    "select_interacting",
    "statistics_table",
]

#: Outcomes understood by :func:`statistics_table` (the rows of the paper's Table).
OUTCOMES = ("success", "fail_to_merge", "collision")


# --------------------------------------------------------------------------------------
# small Track helpers
# --------------------------------------------------------------------------------------
def _index_of(track: Track, frame: int) -> int | None:
    i = int(np.searchsorted(track.frames, frame))
    if i < len(track.frames) and track.frames[i] == frame:
        return i
    return None


def lane_at(track: Track, frame: int) -> int | None:
    """Lane id of ``track`` at ``frame`` or ``None`` if the vehicle is not recorded then."""
    i = _index_of(track, frame)
    return None if i is None else int(track.lane[i])


def cut_track(track: Track, frame_start: int, frame_end: int) -> Track | None:
    """The part of ``track`` with ``frame_start <= frame <= frame_end`` (``None`` if empty)."""
    lo = int(np.searchsorted(track.frames, frame_start, side="left"))
    hi = int(np.searchsorted(track.frames, frame_end, side="right"))
    if hi <= lo:
        return None
    if lo == 0 and hi == len(track.frames):
        return track
    s = slice(lo, hi)
    return Track(
        vehicle_id=track.vehicle_id,
        frames=track.frames[s],
        t=track.t[s],
        x=track.x[s],
        y=track.y[s],
        v=track.v[s],
        psi=track.psi[s],
        lane=track.lane[s],
        length=track.length,
        width=track.width,
    )


def _run_starts(values: np.ndarray) -> np.ndarray:
    """Indices where a new run of equal values starts (run-length encoding, vectorised)."""
    if len(values) == 0:
        return np.zeros(0, dtype=int)
    return np.flatnonzero(np.r_[True, values[1:] != values[:-1]])


# --------------------------------------------------------------------------------------
# merge detection
# --------------------------------------------------------------------------------------
def _merge_of(
    track: Track,
    from_lanes: tuple[int, ...],
    to_lane: int,
    min_dwell_frames: int,
) -> MergeEvent | None:
    lane = np.asarray(track.lane)
    starts = _run_starts(lane)
    if len(starts) < 2:
        return None
    run_lane = lane[starts]
    in_from = np.isin(lane, from_lanes)
    # candidate entries: a run of ``to_lane`` directly preceded by a run in a merge lane
    cand = np.flatnonzero((run_lane[1:] == to_lane) & np.isin(run_lane[:-1], from_lanes)) + 1
    n = len(lane)
    for r in cand:
        i = int(starts[r])
        # accept unless the vehicle is back in a merge lane within ``min_dwell_frames``
        window = in_from[i : min(n, i + min_dwell_frames + 1)]
        if window.any():
            continue
        # frame_start: first sample of the merge-lane stretch ending at i - 1; short
        # (< min_dwell) excursions into the target lane inside it are lane-id flicker
        first_run = r - 1
        run_len = np.diff(np.r_[starts, n])
        while first_run >= 2 and (
            np.isin(run_lane[first_run - 1], from_lanes)
            or (
                run_lane[first_run - 1] == to_lane
                and run_len[first_run - 1] <= min_dwell_frames
                and np.isin(run_lane[first_run - 2], from_lanes)
            )
        ):
            first_run -= 1 if np.isin(run_lane[first_run - 1], from_lanes) else 2
        if first_run == 1 and np.isin(run_lane[0], from_lanes):
            first_run = 0
        return MergeEvent(
            vehicle_id=int(track.vehicle_id),
            frame_start=int(track.frames[starts[first_run]]),
            frame_merge=int(track.frames[i]),
            from_lane=int(lane[i - 1]),
            to_lane=int(to_lane),
        )
    return None


def find_merges(
    tracks: Mapping[int, Track] | Iterable[Track],
    from_lanes: Sequence[int] = (6, 7),
    to_lane: int = 5,
    min_dwell_s: float = 1.0,
    dt: float = 0.1,
) -> list[MergeEvent]:
    """Recorded merges from the merge lane(s) into the target lane (paper Sec. V-C).

    A merge is a change of the recorded lane id from one of ``from_lanes`` (NGSIM: 6 auxiliary,
    7 on-ramp) directly to ``to_lane`` (NGSIM lane 5), after which the vehicle does not come
    back to a merge lane within ``min_dwell_s`` seconds (this rejects lane-id flicker of a
    vehicle driving on the lane marking; a track that ends earlier is accepted, so a vehicle
    that is only recorded for a few samples around its lane change still counts). Only the
    first accepted merge of a vehicle is reported. ``frame_start`` is the first frame of the
    contiguous merge-lane stretch before the merge, ``frame_merge`` the first frame in the
    target lane. A vehicle first observed already in the target lane is *not* a merge: there
    is no evidence in the data that it came from the merge lane.

    Returns the events sorted by (frame_merge, vehicle_id).
    """
    if isinstance(tracks, Mapping):
        tracks = tracks.values()
    from_lanes = tuple(int(v) for v in from_lanes)
    dwell = max(0, int(round(min_dwell_s / dt)))
    events = [m for tr in tracks if (m := _merge_of(tr, from_lanes, int(to_lane), dwell))]
    events.sort(key=lambda m: (m.frame_merge, m.vehicle_id))
    return events


# --------------------------------------------------------------------------------------
# interacting vehicles
# --------------------------------------------------------------------------------------
def select_interacting(
    ego_track: Track,
    tracks: Mapping[int, Track] | Iterable[Track],
    frame: int,
    target_lane: int = 5,
    headway_s: float = 2.0,
    n: int = 3,
) -> list[Track]:
    """The interacting vehicles of the ego at ``frame`` (paper Sec. V-C, Fig. "Selection of
    interacting vehicles").

    The selection box ends ``headway_s`` seconds of ego travel ahead of the ego,
    ``x_box = x_ego + headway_s * v_ego`` (``x_ego`` the ego's centre). Among the vehicles
    recorded in ``target_lane`` at ``frame``, the *first* interacting vehicle is the one whose
    rear (``x - length / 2``) lies closest behind ``x_box``: the front-most target-lane vehicle
    within the 2 s box, or, if none is inside the box, the nearest one behind it. The second
    and third interacting vehicles are the next ones behind the first in the target lane. The
    result (at most ``n`` tracks) is ordered front to back; vehicles entirely ahead of the box
    are not interacting (they are environmental vehicles). The rule itself is
    :func:`lfgc_opt.selection.select_interacting_indices` (shared with the measured-state
    interface).
    """
    if isinstance(tracks, Mapping):
        tracks = tracks.values()
    ego_state = ego_track.state_at(frame)
    cands: list[Track] = []
    rears: list[float] = []
    for tr in tracks:
        if tr.vehicle_id == ego_track.vehicle_id:
            continue
        i = _index_of(tr, frame)
        if i is None or int(tr.lane[i]) != target_lane:
            continue
        cands.append(tr)
        rears.append(float(tr.x[i]) - 0.5 * tr.length)
    order = select_interacting_indices(float(ego_state[0]), float(ego_state[2]), rears,
                                       [tr.vehicle_id for tr in cands], headway_s, n)
    return [cands[k] for k in order]


# --------------------------------------------------------------------------------------
# replay scenarios
# --------------------------------------------------------------------------------------
def build_replay_scenarios(
    tracks: Mapping[int, Track],
    road: ReplayRoad,
    merges: Sequence[MergeEvent] | None = None,
    *,
    source: str = "",
    name_prefix: str | None = None,
    lead_time_s: float = 5.0,
    tail_s: float = 5.0,
    from_lanes: Sequence[int] = (6, 7),
    target_lane: int = 5,
    headway_s: float = 2.0,
    n_interacting: int = 3,
    min_dwell_s: float = 1.0,
    dt: float = 0.1,
    meta: Mapping | None = None,
) -> list[ReplayScenario]:
    """One non-reactive closed-loop replay per recorded merge (paper Sec. V-C).

    - ``frame_start``: ``lead_time_s`` (default 5 s) before the recorded merge frame, clipped
      to the merging vehicle's first sample of its merge-lane stretch (``MergeEvent.frame_start``).
      A vehicle recorded only from mid-lane-change on thus starts mid-lane-change; this is
      flagged in ``meta['ego_mid_lane_change']`` (ego already more than a quarter lane width
      towards the target lane) and ``meta['lead_time_s']`` holds the lead time obtained.
    - ``frame_end``: ``tail_s`` after the recorded (human) ego passes ``road.merge_lane_end_x``,
      clipped to the end of the recording (the last frame of any track); if the human never
      passes the merge-lane end in the data, the end of the recording.
    - ``ego``: the merging vehicle's recorded track (the human reference) cut to the window; its
      state at ``frame_start`` is the LFGC ego's initial state.
    - ``interacting``: :func:`select_interacting` at ``frame_start``.
    - ``environment``: every other vehicle recorded in the window (cut to the window).

    ``merges`` defaults to :func:`find_merges` (``from_lanes``, ``target_lane``,
    ``min_dwell_s``). Scenario names are ``f"{name_prefix}:{vehicle_id}"`` (``name_prefix``
    defaults to ``source``).
    """
    if merges is None:
        merges = find_merges(tracks, from_lanes, target_lane, min_dwell_s=min_dwell_s, dt=dt)
    if not tracks:
        return []
    prefix = source if name_prefix is None else name_prefix
    ids = np.array(sorted(tracks), dtype=np.int64)
    firsts = np.array([int(tracks[v].frames[0]) if len(tracks[v].frames) else 0 for v in ids])
    lasts = np.array([int(tracks[v].frames[-1]) if len(tracks[v].frames) else -1 for v in ids])
    data_end = int(lasts.max())
    lead = int(round(lead_time_s / dt))
    tail = int(round(tail_s / dt))
    out: list[ReplayScenario] = []
    for m in merges:
        ego_full = tracks[m.vehicle_id]
        f0 = max(m.frame_merge - lead, m.frame_start, int(ego_full.frames[0]))
        passed = np.flatnonzero((ego_full.frames >= f0) & (ego_full.x >= road.merge_lane_end_x))
        if len(passed):
            f1 = min(data_end, int(ego_full.frames[passed[0]]) + tail)
        else:
            f1 = data_end
        ego = cut_track(ego_full, f0, f1)
        assert ego is not None  # f0 is a frame of the ego track
        # vehicles recorded at some time in the window (vectorised pre-filter)
        present = [tracks[int(v)] for v in ids[(firsts <= f1) & (lasts >= f0)]]
        inter = select_interacting(ego_full, present, f0, target_lane, headway_s, n_interacting)
        inter_ids = {tr.vehicle_id for tr in inter}
        interacting = tuple(c for tr in inter if (c := cut_track(tr, f0, f1)) is not None)
        environment = tuple(
            c
            for tr in present
            if tr.vehicle_id != m.vehicle_id and tr.vehicle_id not in inter_ids
            if (c := cut_track(tr, f0, f1)) is not None
        )
        y0 = float(ego.y[0])
        info = dict(meta or {})
        info.update(
            vehicle_id=m.vehicle_id,
            merge=m,
            lead_time_s=(m.frame_merge - f0) * dt,
            ego_mid_lane_change=bool(y0 > 0.25 * road.lane_width),
            interacting_ids=tuple(tr.vehicle_id for tr in inter),
        )
        out.append(
            ReplayScenario(
                name=f"{prefix}:{m.vehicle_id}",
                source=source,
                ego=ego,
                interacting=interacting,
                environment=environment,
                road=road,
                frame_start=f0,
                frame_end=f1,
                dt=dt,
                human_merge_frame=m.frame_merge,
                meta=info,
            )
        )
    return out


# --------------------------------------------------------------------------------------
# statistics (paper Table "Statistics of validating the LFGC using the US101 traffic dataset")
# --------------------------------------------------------------------------------------
def statistics_table(results: Iterable[Mapping], total_label: str = "Total") -> dict[str, dict]:
    """Per-period merge statistics as in the paper's US101 table (Sec. V-C).

    ``results``: one mapping per replayed merge with keys ``'period'`` (any hashable label,
    e.g. ``"7:50 to 8:05 am"``) and ``'outcome'`` in ``{'success', 'fail_to_merge',
    'collision'}``. Returns ``{period: {'merges', 'success', 'fail_to_merge', 'collision',
    'success_rate'}}`` with the periods in order of first appearance followed by a
    ``total_label`` column; ``success_rate`` is success / merges (``nan`` for no merges).
    Raises ``ValueError`` for an unknown outcome or a missing key.
    """
    periods: dict = {}
    for k, r in enumerate(results):
        try:
            period, outcome = r["period"], r["outcome"]
        except KeyError as exc:
            raise ValueError(f"result {k} has no key {exc.args[0]!r}") from None
        if outcome not in OUTCOMES:
            raise ValueError(f"result {k}: unknown outcome {outcome!r}, expected one of {OUTCOMES}")
        row = periods.setdefault(period, dict.fromkeys(OUTCOMES, 0))
        row[outcome] += 1
    table: dict = {}
    total = dict.fromkeys(OUTCOMES, 0)
    for period, row in periods.items():
        for o in OUTCOMES:
            total[o] += row[o]
        table[period] = _finish_row(row)
    table[total_label] = _finish_row(total)
    return table


def _finish_row(row: Mapping[str, int]) -> dict:
    merges = sum(row[o] for o in OUTCOMES)
    rate = row["success"] / merges if merges else math.nan
    return {"merges": merges, **{o: row[o] for o in OUTCOMES}, "success_rate": rate}


def format_statistics_table(table: Mapping[str, Mapping]) -> str:
    """Plain-text rendering of :func:`statistics_table` laid out like the paper's table."""
    labels = [
        ("Number of Merges", "merges"),
        ("Success", "success"),
        ("Fail to Merge", "fail_to_merge"),
        ("Collision", "collision"),
        ("Success Rate", "success_rate"),
    ]
    cols = [str(p) for p in table]
    cells = []
    for _, key in labels:
        row = []
        for p in table:
            val = table[p][key]
            row.append(f"{100 * val:.1f}%" if key == "success_rate" and val == val else str(val))
        cells.append(row)
    w0 = max(len(lbl) for lbl, _ in labels)
    widths = [max(len(c), *(len(r[j]) for r in cells)) for j, c in enumerate(cols)]
    lines = [" | ".join([" " * w0, *(c.rjust(w) for c, w in zip(cols, widths))])]
    lines.append("-" * len(lines[0]))
    for (lbl, _), row in zip(labels, cells):
        lines.append(" | ".join([lbl.ljust(w0), *(c.rjust(w) for c, w in zip(row, widths))]))
    return "\n".join(lines)
