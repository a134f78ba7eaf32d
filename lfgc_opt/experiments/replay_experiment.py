"""US-101 replay validation of the LFGC (paper Sec. V-C, "Interacting vehicles following
traffic data").

Every recorded merge (auxiliary / on-ramp lane -> NGSIM lane 5) becomes a closed-loop test:
the merging vehicle is replaced by the LFGC ego, which starts from the human's recorded
state at the start of the data window; every other vehicle follows its recorded track
*non-reactively* (``driver="replay"`` of :mod:`lfgc_opt.sim.simulator`, recorded length and
width). The human's recorded trajectory is kept as the reference the LFGC is compared with.

Conversion (:func:`replay_setup`, :func:`replay_to_scenario`):

- road: ``MergeRoad(lane_width=rs.road.lane_width, n_main_lanes=5,
  accel_lane_end=rs.road.merge_lane_end_x)``; lane 1 of the MergeRoad is NGSIM lane 5;
- ego: recorded ``x, y, v, psi`` at ``frame_start`` (the planning state gets
  ``vx = v cos psi``, ``vy = v sin psi``); the LFGC ego has the configured 5 x 2 m
  footprint (the controller's boxes are built from it), not the human's recorded size;
- vehicles: the interacting vehicles (at most three, front to back) are the controller's
  interacting vehicles, all others are environment vehicles (predicted at constant speed by
  the controller); their tracks are re-timed to start at the window start. A vehicle first
  recorded after the window start is extrapolated backwards at its first recorded
  velocity (it was upstream of the recorded area); after its recording ends the simulator
  extrapolates it forward at constant speed;
- duration: the data window, ``(frame_end - frame_start) * dt``.

Decisions (all documented in docs/us101.md):

- **desired speed: no per-replay adaptation.** The controller sets its desired speed at
  every step from what it observes (:class:`~lfgc_opt.config.DesiredSpeedConfig`, the same
  rule as in every other experiment): the median speed of the target-lane vehicles within
  100 m, capped at the free-road 25 m/s. US-101 at 7:50-8:20 am is congested (target lane
  11-17 m/s in these cuts), so the rule brings the ego down to the traffic it merges into
  without any replay-specific setting; the configuration (boxes, weights) is used as
  given, for the controller and for the exact game alike.
- **ego starting mid-lane-change / on the marking.** The CommonRoad cuts start at most
  ~4 s before the merge and some humans are already half-way across
  (``y0`` up to 1.85 m of a 3.72 m lane). If ``y0 > 0.25 * lane_width`` (the loader's
  ``meta['ego_mid_lane_change']``) the ego starts *in* a lane change: the planning state
  gets ``lc_elapsed = e0``, with ``e0`` the time at which the standard quintic lane change
  (T_lc, rest to rest) reaches the lateral fraction ``y0 / lane_width``, capped so that at
  least ``T_lc / 3`` remain. The controller's mid-lane-change library then offers
  "continue" (finish the change from the recorded lateral state in ``T_lc - e0``) and
  "abort at step t". Without it a start on the marking could only begin a fresh 3 s lane
  change, too slow where the merge lane ends 15 m ahead (US101-20:441). The scenario carries
  it (:attr:`Scenario.ego_lc_elapsed <lfgc_opt.sim.scenario_spec.Scenario>`), the
  simulator puts it in the controller's first observation. (:class:`MidLaneChangeStart`,
  the controller wrapper that did this before, is kept for old callers.)
- **outcomes.** ``success`` (lane change completed into the target lane without collision),
  ``collision``, ``fail_to_merge`` (the ego's front reached the merge-lane end unmerged),
  and ``unresolved``: the data window ended before the ego merged or reached the lane end.
  The simulator calls that case ``fail_to_merge`` (time limit); here it is reported
  separately, never counted as a success, and left out of the paper-style table
  (:func:`~lfgc_opt.data.replay.statistics_table` knows the paper's three outcomes only);
  the table text lists it on its own line. A merge that could not be run (e.g. the ego
  starts past the lane end) is ``error``, also listed separately.
- **time to merge vs the human.** The human's merge time is the recorded merge frame (first
  frame whose lane id is the target lane, i.e. the centre crossed the marking). The LFGC's
  comparable time is ``t_cross``: the start of the ego's final stay past the marking
  (``y >= lane_width / 2``; an aborted first attempt does not count); ``t_merge`` is the
  simulator's completion of the lane change (centre on the target-lane centre), ~1.5 s
  later.

:func:`run_replay_experiment` runs every merge and writes figures, ``summary.json``,
``summary.csv`` and ``table.txt`` to ``out_dir`` (rewritten atomically after every merge,
so an interruption keeps the finished results).

Layout: the conversion of a recording into a scenario is
:mod:`lfgc_opt.experiments.replay_scenarios`, the figure
:mod:`lfgc_opt.experiments.replay_plots` (both re-exported here). This module (~600 lines,
a third of it the docstring and the row/CSV column lists) keeps one replay's row and the
experiment's writers together, since they share those columns.
"""

from __future__ import annotations

import dataclasses
import math
import re
import time
import traceback
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path

import numpy as np

from ..config import LFGCConfig
from ..data.replay import OUTCOMES, format_statistics_table, statistics_table
from ..data.tracks import ReplayScenario
from ..registry import controller_status, make_controller, resolve_policy
from ..reporting import csv_text, format_table, write_json, write_text
from ..road import MergeRoad
from ..sim.simulator import EpisodeResult, run_episode
from ..stats import median_p90
from .replay_plots import plot_replay
from .replay_scenarios import (
    DEFAULT_PERIOD,
    MidLaneChangeStart,
    ReplaySetup,
    ReplayTrack,
    lane_change_elapsed,
    replay_setup,
    replay_to_scenario,
)

__all__ = [
    "REPLAY_OUTCOMES",
    "MidLaneChangeStart",
    "ReplaySetup",
    "ReplayTrack",
    "classify_outcome",
    "lane_change_elapsed",
    "load_replays",
    "make_replay_controller",
    "plot_replay",
    "replay_setup",
    "replay_to_scenario",
    "run_replay",
    "run_replay_experiment",
]

#: Outcomes of a replay: the paper's three plus ``unresolved`` (data ended first) and
#: ``error`` (could not be run); only the first three enter the paper-style table.
REPLAY_OUTCOMES = (*OUTCOMES, "unresolved", "error")


def make_replay_controller(name: str, cfg: LFGCConfig, road: MergeRoad, policy,
                           nlp_time_budget: float | None = None):
    """The controller ``name`` of :func:`lfgc_opt.registry.make_controller` for a replay
    (kept under this name for the CommonRoad / SUMO driver). ``nlp_time_budget`` [s]:
    the refined variants' wall-clock budget per solve (None: theirs, 50 ms; a large
    value makes the replays independent of the machine's load)."""
    return make_controller(name, cfg, road, policy, nlp_time_budget=nlp_time_budget)


def replay_policy(name: str, base_cfg: LFGCConfig, cfg_r: LFGCConfig, road: MergeRoad):
    """(policy, note). 'exact': the game with the replay's configuration; 'learned': the
    shipped networks (trained configuration ``base_cfg``; a lane width within 2 % of the
    trained one is accepted, the features are normalised by it); 'auto': learned if
    available, else exact (the reason is returned as the note). One call of
    :func:`lfgc_opt.registry.resolve_policy`."""
    choice = resolve_policy(name, base_cfg, road, exact_cfg=cfg_r, lane_width_tolerance=0.02)
    if choice.kind == "learned":
        if choice.trained_lane_width is None:
            return choice.policy, "learned"
        return choice.policy, (f"learned (trained for lane width {choice.trained_lane_width} m, "
                               f"road {road.lane_width:.3f} m)")
    if choice.fallback is not None:
        why = choice.fallback.split(": ", 1)[1]
        return choice.policy, f"exact game (learned unavailable: {why})"
    return choice.policy, "exact game"


# --------------------------------------------------------------------------------------
# one replay
# --------------------------------------------------------------------------------------
def classify_outcome(result: EpisodeResult, road: MergeRoad, ego_length: float) -> str:
    """success / collision / road_departure / infeasible_motion (the simulator's physical
    outcomes) / fail_to_merge (stopped at, or front at, the merge-lane end) / unresolved
    (the simulator's time-limit ``fail_to_merge`` elsewhere: the data ended first)."""
    if result.outcome != "fail_to_merge":
        return result.outcome
    if result.info.get("end_reason") == "stopped_at_lane_end":
        return "fail_to_merge"
    x, y = result.ego[-1, 0], result.ego[-1, 1]
    at_end = x + 0.5 * ego_length >= road.accel_lane_end - 1e-6 and y < road.merge_boundary_y
    return "fail_to_merge" if at_end else "unresolved"


def _crossing_time(t: np.ndarray, y: np.ndarray, boundary: float) -> float | None:
    """Start of the last stay past the marking: the first time ``y >= boundary`` after the
    ego was last below it (an aborted first attempt does not count, as for the human's
    recorded merge frame, the first frame of the final target-lane stretch). ``None`` if the
    ego ends below the marking."""
    above = np.asarray(y) >= boundary
    if not len(above) or not above[-1]:
        return None
    below = np.flatnonzero(~above)
    return float(t[below[-1] + 1]) if len(below) else float(t[0])


def _human_min_gap(setup: ReplaySetup) -> float | None:
    """Minimum bumper gap of the recorded human to laterally overlapping vehicles (the
    simulator's min-gap rule), over the human's recorded samples."""
    h = setup.human
    best = math.inf
    for tr in setup.tracks.values():
        t = h.t[(h.t >= max(tr.t_first, 0.0)) & (h.t <= tr.t_last)]
        if not len(t):
            continue
        hx, hy = np.interp(t, h.t, h.x), np.interp(t, h.t, h.y)
        ox, oy = np.interp(t, tr.t, tr.x), np.interp(t, tr.t, tr.y)
        lat = np.abs(oy - hy) < 0.5 * (tr.width + h.width)
        if lat.any():
            gaps = np.abs(ox[lat] - hx[lat]) - 0.5 * (tr.length + h.length)
            best = min(best, float(gaps.min()))
    return best if math.isfinite(best) else None


def _min_gap_detail(result: EpisodeResult, setup: ReplaySetup) -> tuple:
    """(gap, vehicle id, time) of the simulator's minimum-gap rule: bumper gap to vehicles
    whose footprint overlaps the ego's laterally."""
    g = setup.cfg.geometry
    lengths = np.array([setup.tracks[v].length or g.length for v in result.other_ids])
    widths = np.array([setup.tracks[v].width or g.width for v in result.other_ids])
    if not len(lengths):
        return None, None, None
    ex, ey = result.ego[:, 0:1], result.ego[:, 1:2]
    ox, oy = result.others[:, :, 0], result.others[:, :, 1]
    lat = np.abs(oy - ey) < 0.5 * (widths + g.width)
    gaps = np.where(lat, np.abs(ox - ex) - 0.5 * (lengths + g.length), np.inf)
    k, j = np.unravel_index(np.argmin(gaps), gaps.shape)
    if not np.isfinite(gaps[k, j]):
        return None, None, None
    return float(gaps[k, j]), int(result.other_ids[j]), float(result.t[k])


def _step_records(result: EpisodeResult) -> list[dict]:
    recs = []
    for d in result.diagnostics:
        feas = np.asarray(d.feasible)
        obj = np.asarray(d.objective)
        k = int(np.argmin(np.abs(result.t - d.time)))
        recs.append({
            "t": round(float(d.time), 3),
            "ego_x": round(float(result.ego[k, 0]), 2),
            "ego_y": round(float(result.ego[k, 1]), 2),
            "ego_v": round(float(result.ego[k, 2]), 2),
            "lateral_plan": d.lateral_plan,
            "fallback": bool(d.fallback),
            "n_feasible": int(feas.sum()),
            "max_safety_probability": round(float(np.max(d.safety_probability)), 4)
            if np.size(d.safety_probability) else None,
            "objective": round(float(obj[d.chosen]), 3) if np.isfinite(obj[d.chosen]) else None,
            "beliefs": {str(k_): round(float(v), 4) for k_, v in d.beliefs.items()},
            "compute_ms": round(1e3 * float(d.compute_time), 2),
            "desired_speed": _round_or_none((d.info or {}).get("desired_speed"), 2),
        })
        ref = (d.info or {}).get("refine")
        if isinstance(ref, dict):
            recs[-1]["refine"] = {k: ref.get(k) for k in ("status", "fallback", "reason",
                                                          "iterations", "solve_time")}
    return recs


def _round_or_none(value, digits: int):
    return None if value is None else round(float(value), digits)


def _desired_speeds(steps: list[dict]) -> list[float]:
    return [r["desired_speed"] for r in steps if r.get("desired_speed") is not None]


def _nearby_extrapolated(setup: ReplaySetup, result: EpisodeResult, t: float | None,
                         radius: float = 50.0) -> list[int]:
    """Vehicles within ``radius`` of the ego in the merge / target lane at time ``t`` whose
    recording had already ended (their position is a constant-speed extrapolation)."""
    if t is None:
        return []
    k = int(np.argmin(np.abs(result.t - t)))
    ex = result.ego[k, 0]
    W = setup.scenario.road.lane_width
    out = []
    for j, vid in enumerate(result.other_ids):
        tr = setup.tracks[vid]
        ox, oy = result.others[k, j, 0], result.others[k, j, 1]
        if t > tr.t_last + 1e-9 and abs(ox - ex) <= radius and -0.5 * W <= oy <= 1.5 * W:
            out.append(int(vid))
    return out


def _cause(row: dict, result: EpisodeResult | None, setup: ReplaySetup | None) -> str:
    o = row["outcome"]
    fb = f"{row.get('fallback_steps')} fallback step(s) of {row.get('steps')}"
    bel = row.get("final_beliefs") or {}
    bel_s = ", ".join(f"P({k} leader) = {v:.2f}" for k, v in bel.items()) or "no interacting"
    if o == "collision" and result is not None and setup is not None:
        ids = row.get("collided_with") or []
        parts = []
        for vid in ids:
            if vid not in setup.tracks:
                continue
            j = result.other_ids.index(vid)
            kind = "interacting" if vid in setup.interacting_ids else "environment"
            ox, oy = result.others[-1, j, 0], result.others[-1, j, 1]
            parts.append(f"{kind} vehicle {vid} at x = {ox:.1f}, y = {oy:.2f} m")
        return (f"collision at t = {result.t[-1]:.1f} s with {'; '.join(parts) or ids}; ego at "
                f"x = {result.ego[-1, 0]:.1f}, y = {result.ego[-1, 1]:.2f} m, "
                f"v = {result.ego[-1, 2]:.1f} m/s; {fb}; {bel_s}")
    if o == "fail_to_merge" and result is not None:
        return (f"stopped at the merge-lane end at t = {result.t[-1]:.1f} s unmerged "
                f"(y = {result.ego[-1, 1]:.2f} m, v = {result.ego[-1, 2]:.1f} m/s); {fb}; "
                f"last plan {row.get('last_lateral_plan')}; {bel_s}")
    if o == "unresolved" and result is not None and setup is not None:
        road = setup.scenario.road
        where = ("past the marking, lane change not completed"
                 if result.ego[-1, 1] >= road.merge_boundary_y else "in the merge lane")
        return (f"data window ({setup.scenario.duration:.1f} s) ended with the ego unmerged "
                f"({where}) at x = {result.ego[-1, 0]:.1f} m, y = {result.ego[-1, 1]:.2f} m, "
                f"{road.accel_lane_end - result.ego[-1, 0]:.1f} m before the merge-lane end; "
                f"{fb}; last plan {row.get('last_lateral_plan')}; {bel_s}")
    return row.get("error") or o


def run_replay(rs: ReplayScenario, controller: str = "sampled", policy="auto",
               cfg: LFGCConfig | None = None, *, plot_path=None,
               setup_kwargs: dict | None = None,
               nlp_time_budget: float | None = None) -> tuple[dict, EpisodeResult | None]:
    """Replay one recorded merge with one controller. Returns ``(row, result)``: the
    summary row (see :func:`run_replay_experiment`) and the episode (``None`` on error).
    ``policy``: 'exact' / 'learned' / 'auto' or a policy object."""
    base = cfg or LFGCConfig()
    vid = rs.meta.get("vehicle_id", rs.ego.vehicle_id)
    row = {
        "scenario": rs.name, "file": Path(rs.source).name if rs.source else "",
        "vehicle_id": int(vid), "controller": controller,
        "period": rs.meta.get("period") or DEFAULT_PERIOD,
    }
    try:
        setup = replay_setup(rs, base, **(setup_kwargs or {}))
        road = setup.scenario.road
        if isinstance(policy, str):
            pol, pol_note = replay_policy(policy, base, setup.cfg, road)
        else:
            pol, pol_note = policy, getattr(policy, "name", type(policy).__name__)
        ctrl = make_replay_controller(controller, setup.cfg, road, pol, nlp_time_budget)
        t_wall = time.perf_counter()
        result = run_episode(setup.scenario, ctrl, setup.cfg, keep_diagnostics=True)
        wall = time.perf_counter() - t_wall
    except Exception as exc:  # noqa: BLE001 - one broken merge must not stop the run
        row.update(outcome="error", error=f"{type(exc).__name__}: {exc}",
                   traceback=traceback.format_exc(limit=4))
        row["cause"] = row["error"]
        return row, None

    g = setup.cfg.geometry
    outcome = classify_outcome(result, road, g.length)
    t_cross = _crossing_time(result.t, result.ego[:, 1], road.merge_boundary_y)
    if outcome not in ("success", "collision"):
        t_cross = None
    st = result.step_times
    st_median, st_p90 = median_p90(st, 1e3)
    steps = _step_records(result)
    # the optimisation stage's own per-episode count (refined and optimised variants;
    # lfgc_opt.refine.variants.FallbackCounter), None for the others
    stats = getattr(ctrl, "fallback_stats", None)
    opt_fb = stats() if stats is not None else None
    gap_detail = _min_gap_detail(result, setup)
    th = setup.human_merge_time
    row.update(
        outcome=outcome,
        sim_outcome=result.outcome,
        policy=pol_note,
        t_cross=t_cross,
        t_merge=result.merge_time,
        t_human=th,
        dt_vs_human=(t_cross - th) if (t_cross is not None and th is not None
                                        and outcome == "success") else None,
        merge_slot=result.merge_slot,
        min_gap=float(result.min_gap) if np.isfinite(result.min_gap) else None,
        min_gap_vehicle=gap_detail[1],
        min_gap_t=gap_detail[2],
        human_min_gap=_human_min_gap(setup),
        min_ttc=float(result.min_ttc) if np.isfinite(result.min_ttc) else None,
        steps=int(len(st)),
        step_ms_median=st_median,
        step_ms_p90=st_p90,
        step_ms_max=float(np.max(st) * 1e3) if len(st) else None,
        wall_s=wall,
        fallback_steps=int(result.fallback_steps),
        refine_fallback_steps=None if opt_fb is None else opt_fb["fallbacks"],
        refine_fallback_steps_excl_sampled=(None if opt_fb is None
                                            else opt_fb["fallbacks_excl_sampled"]),
        collided_with=[v if isinstance(v, str) else int(v)
                       for v in result.info.get("collided_with", [])],
        final_beliefs={str(k): float(v[-1]) for k, v in result.beliefs.items() if len(v)},
        last_lateral_plan=steps[-1]["lateral_plan"] if steps else None,
        desired_speed=float(np.median(_desired_speeds(steps))) if _desired_speeds(steps)
        else None,
        desired_speed_range=[min(_desired_speeds(steps)), max(_desired_speeds(steps))]
        if _desired_speeds(steps) else None,
        s_zone_length=setup.cfg.geometry.length + setup.cfg.geometry.s_margin[0],
        ego_start={"x": setup.scenario.ego_x, "y": setup.scenario.ego_y,
                   "v": setup.scenario.ego_v, "psi": setup.scenario.ego_psi},
        start_mid_lane_change=setup.ego_lc_elapsed is not None,
        start_lc_elapsed=setup.ego_lc_elapsed,
        lead_time_s=rs.meta.get("lead_time_s"),
        duration=setup.scenario.duration,
        accel_lane_end=road.accel_lane_end,
        ego_x_end=float(result.ego[-1, 0]),
        interacting_ids=list(setup.interacting_ids),
        n_environment=len(setup.scenario.vehicles) - len(setup.interacting_ids),
        human_recorded_until=setup.human.t_last,
        extrapolated_near_ego_at_merge=_nearby_extrapolated(setup, result, t_cross),
        step_log=steps,
    )
    if outcome != "success":
        row["cause"] = _cause(row, result, setup)
    if plot_path is not None:
        try:
            row["figure"] = str(plot_replay(result, setup, plot_path, row=row))
        except Exception as exc:  # noqa: BLE001 - a figure problem must not lose the result
            row["figure_error"] = f"{type(exc).__name__}: {exc}"
    return row, result


# --------------------------------------------------------------------------------------
# the experiment
# --------------------------------------------------------------------------------------
TABLE_COLUMNS = [
    ("scenario", "merge"),
    ("controller", "controller"),
    ("outcome", "outcome"),
    ("t_cross", "t_cross [s]"),
    ("t_human", "t_human [s]"),
    ("dt_vs_human", "dt [s]"),
    ("t_merge", "t_done [s]"),
    ("min_gap", "min gap [m]"),
    ("human_min_gap", "human gap [m]"),
    ("step_ms_median", "step med [ms]"),
    ("step_ms_p90", "step p90 [ms]"),
    ("fallback_steps", "fallbacks"),
    ("refine_fallback_steps", "refine fb"),
    ("refine_fallback_steps_excl_sampled", "refine fb excl."),
    ("desired_speed", "v_des med [m/s]"),
]

CSV_COLUMNS = [
    "scenario", "file", "vehicle_id", "controller", "policy", "period", "outcome",
    "sim_outcome", "t_cross", "t_human", "dt_vs_human", "t_merge", "merge_slot", "min_gap",
    "min_gap_vehicle", "min_gap_t", "human_min_gap", "min_ttc", "steps", "step_ms_median",
    "step_ms_p90", "step_ms_max", "fallback_steps", "refine_fallback_steps",
    "refine_fallback_steps_excl_sampled", "collided_with",
    "desired_speed", "desired_speed_range",
    "s_zone_length", "start_mid_lane_change",
    "start_lc_elapsed", "lead_time_s", "duration", "accel_lane_end", "ego_x_end",
    "interacting_ids", "n_environment", "human_recorded_until",
    "extrapolated_near_ego_at_merge", "cause", "figure",
]


def _natural_key(s: str):
    return [int(p) if p.isdigit() else p for p in re.split(r"(\d+)", s)]


def load_replays(data_dir=None, ngsim: Sequence | None = None
                 ) -> tuple[list[ReplayScenario], list[dict]]:
    """Replay scenarios of every recorded merge: the CommonRoad files of ``data_dir`` and
    the raw NGSIM files ``ngsim``. Returns ``(scenarios, errors)``; a file that cannot be
    read is an error entry ``{'file', 'reason'}`` and the rest still loads."""
    scenarios: list[ReplayScenario] = []
    errors: list[dict] = []
    if data_dir is not None:
        try:
            from ..data.commonroad import load_commonroad_scenarios

            sc, errs = load_commonroad_scenarios(data_dir)
            scenarios.extend(sc)
            errors.extend({"file": e.file, "reason": e.reason} for e in errs)
        except Exception as exc:  # noqa: BLE001 - missing directory / commonroad-io
            errors.append({"file": str(data_dir), "reason": f"{type(exc).__name__}: {exc}"})
    for path in ngsim or ():
        try:
            from ..data.ngsim import load_ngsim_scenarios

            scenarios.extend(load_ngsim_scenarios(path))
        except Exception as exc:  # noqa: BLE001 - reported, the other files still run
            errors.append({"file": str(path), "reason": f"{type(exc).__name__}: {exc}"})
    return scenarios, errors


def _csv_text(rows: list[dict]) -> str:
    return csv_text(rows, CSV_COLUMNS)


def _statistics(rows: list[dict], controllers: Iterable[str]) -> dict:
    stats = {}
    for c in controllers:
        mine = [r for r in rows if r["controller"] == c]
        if not mine:
            continue
        resolved = [r for r in mine if r["outcome"] in OUTCOMES]
        stats[c] = {
            "table": statistics_table(resolved) if resolved else {},
            "unresolved": sum(r["outcome"] == "unresolved" for r in mine),
            "error": sum(r["outcome"] == "error" for r in mine),
            "run": len(mine),
            "success_rate_all": sum(r["outcome"] == "success" for r in mine) / len(mine),
        }
        refined = [r for r in mine if r.get("refine_fallback_steps") is not None]
        if refined:
            steps = sum(r["steps"] for r in refined)
            sampled_fb = sum(r["fallback_steps"] for r in refined)
            own = sum(r["refine_fallback_steps_excl_sampled"] for r in refined)
            stats[c]["refinement_fallbacks"] = {
                "steps": steps, "sampled_fallback_steps": sampled_fb,
                "fallbacks": sum(r["refine_fallback_steps"] for r in refined),
                "fallbacks_excl_sampled": own,
                "rate_excl_sampled": own / max(steps - sampled_fb, 1)}
    return stats


def _table_text(rows: list[dict], stats: dict, load_errors: list[dict],
                controllers_status: dict) -> str:
    lines = ["US-101 replay validation (paper Sec. V-C)", ""]
    if rows:
        lines.append(format_table(rows, TABLE_COLUMNS))
        lines.append("")
    for c, s in stats.items():
        lines.append(f"[{c}] paper table (success / fail to merge / collision; unresolved and "
                     "errors excluded)")
        if s["table"]:
            lines.append(format_statistics_table(s["table"]))
        lines.append(f"Unresolved (data window ended before merge or lane end): "
                     f"{s['unresolved']}")
        lines.append(f"Not run (error): {s['error']}")
        lines.append(f"Success over all {s['run']} replayed merges: "
                     f"{100 * s['success_rate_all']:.1f}%")
        fb = s.get("refinement_fallbacks")
        if fb:
            lines.append(f"Refinement fallbacks: {fb['fallbacks']} of {fb['steps']} steps; "
                         f"{fb['fallbacks_excl_sampled']} of the "
                         f"{fb['steps'] - fb['sampled_fallback_steps']} whose sampled plan is "
                         f"not a fallback ({100 * fb['rate_excl_sampled']:.1f}%)")
        lines.append("")
    for c, status in controllers_status.items():
        if status != "available":
            lines.append(f"controller {c}: {status}")
    for e in load_errors:
        lines.append(f"load error: {e['file']}: {e['reason']}")
    return "\n".join(lines) + "\n"


def _safe(name: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", name)


def run_replay_experiment(data_dir=None, out_dir="results/us101",
                          controllers: Sequence[str] = ("sampled",), policy="auto", *,
                          ngsim: Sequence | None = None, cfg: LFGCConfig | None = None,
                          only: Sequence[str] | None = None, plots: bool = True,
                          setup_kwargs: dict | None = None,
                          nlp_time_budget: float | None = None,
                          echo: Callable[[str], None] | None = print) -> dict:
    """Replay every recorded merge with every controller (paper Sec. V-C).

    ``data_dir``: CommonRoad US-101 directory; ``ngsim``: raw NGSIM files; ``controllers``:
    'sampled' and / or the refined variants ('refined-ipopt', 'refined-sqp', via
    ``lfgc_opt.refine.variants``; reported as not available if that module does not import);
    ``policy``: 'auto' / 'learned' / 'exact'; ``only``: run the merges whose name contains
    one of these strings; ``setup_kwargs`` go to :func:`replay_setup` (e.g.
    ``{"mid_lane_change": False}``); ``nlp_time_budget``: see :func:`make_replay_controller`.

    Per merge: outcome (success / fail_to_merge / collision / unresolved / error), the
    LFGC's crossing time vs the human's recorded merge time, minimum gap (and the human's),
    compute time per step, fallback steps, beliefs, a per-step log, and a figure
    ``<out_dir>/<controller>/<merge>.png``. ``<out_dir>/summary.json``, ``summary.csv`` and
    ``table.txt`` are rewritten atomically after every merge; ``summary['complete']`` is
    true once all merges ran. Failures are listed in ``summary['failures']`` with scenario,
    vehicle and cause; files that could not be loaded in ``summary['load_errors']``.
    """
    cfg = cfg or LFGCConfig()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    scenarios, load_errors = load_replays(data_dir, ngsim)
    if only:
        scenarios = [s for s in scenarios if any(o in s.name for o in only)]
    scenarios.sort(key=lambda s: _natural_key(s.name))
    status = {}
    for c in controllers:
        status[c] = controller_status(c)
    rows: list[dict] = []
    summary = {
        "experiment": "US-101 replay (paper Sec. V-C), non-reactive recorded traffic",
        "data_dir": None if data_dir is None else str(data_dir),
        "ngsim": [str(p) for p in ngsim or ()],
        "policy_requested": policy if isinstance(policy, str) else getattr(policy, "name", "?"),
        "controllers": status,
        "adaptation": {"mid_lane_change": "auto", **(setup_kwargs or {})},
        "desired_speed_rule": dataclasses.asdict(cfg.desired_speed),
        "epsilon": cfg.controller.epsilon, "N": cfg.library.N, "dT": cfg.library.dT,
        "n_merges": len(scenarios),
        "load_errors": load_errors,
        "merges": rows,
        "failures": [],
        "statistics": {},
        "complete": False,
    }

    def flush():
        summary["statistics"] = _statistics(rows, controllers)
        summary["failures"] = [
            {k: r.get(k) for k in ("scenario", "vehicle_id", "controller", "outcome", "cause",
                                   "collided_with", "fallback_steps", "final_beliefs",
                                   "figure")}
            for r in rows if r["outcome"] != "success"
        ]
        write_json(out / "summary.json", summary)
        write_text(out / "summary.csv", _csv_text(rows))
        write_text(out / "table.txt", _table_text(rows, summary["statistics"], load_errors,
                                                   status))

    flush()
    if echo:
        for e in load_errors:
            echo(f"load error: {e['file']}: {e['reason']}")
        for c, s in status.items():
            if s != "available":
                echo(f"controller {c}: {s}")
    for c in controllers:
        if status[c] != "available":
            continue
        for rs in scenarios:
            plot_path = out / _safe(c) / f"{_safe(rs.name)}.png" if plots else None
            row, _ = run_replay(rs, c, policy, cfg, plot_path=plot_path,
                                setup_kwargs=setup_kwargs, nlp_time_budget=nlp_time_budget)
            rows.append(row)
            flush()
            if echo:
                extra = ""
                if row["outcome"] == "success":
                    def num(v):
                        return "-" if v is None else f"{v:.1f}"

                    extra = (f" t_cross {num(row['t_cross'])} s (human "
                             f"{num(row['t_human'])} s), min gap {num(row['min_gap'])} m")
                elif row.get("cause"):
                    extra = f": {row['cause']}"
                ms = row.get("step_ms_median")
                echo(f"[{c}] {rs.name}: {row['outcome']}{extra}"
                     + (f", step {ms:.0f} ms" if ms is not None else ""))
    summary["complete"] = True
    flush()
    if echo:
        # table.txt also lists the load errors and unavailable controllers, printed above
        # already: echo the table without them (each printed once).
        echo(_table_text(rows, summary["statistics"], [], {}))
        echo(f"summary: {out / 'summary.json'}")
    return summary
