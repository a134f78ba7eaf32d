"""CommonRoad planning problems -> closed-loop LFGC runs (issue #11, part 1).

A planning problem is a *forced-merge task* when its ego starts in a lane that ends or
turns off next to a main lane: the auxiliary lane (NGSIM lane 6) or the on-ramp (7) of
the loader's lane ids (:func:`lfgc_opt.data.commonroad.lanelet_lane_ids`). Its target lane
is the goal's lane if that is lane 5, and lane 5 (the adjacent main lane) when the goal
lies further left: the LFGC performs the forced merge, not the later discretionary lane
changes. Problems that start in a main lane, or whose goal is not left of the merge lane,
are listed with the reason they were not run.

Each task becomes a :class:`~lfgc_opt.data.tracks.ReplayScenario` built from the same
pieces as a recorded merge: the loader's road (:func:`~lfgc_opt.data.commonroad.read_commonroad`),
the interacting vehicles of :func:`~lfgc_opt.data.replay.select_interacting` at the
problem's initial time step, every other obstacle an environment vehicle, and the window
from the initial time step to the goal's last time step (the task's horizon; obstacles
whose recording ends earlier are extrapolated at constant speed by the simulator, and the
row lists those near the ego). It then runs through
:func:`lfgc_opt.experiments.replay_experiment.run_replay`, so the controller, the
configuration rules
and the outcome classes are exactly those of the replay experiment.

Success is judged twice: the project's outcome class, and commonroad-io's
``PlanningProblem.goal.is_reached`` on every executed state (scenario coordinates,
:func:`lfgc_opt.commonroad.solution.road_to_scenario`). Each run also writes a solution file
and gets the drivability checker's verdicts (:mod:`lfgc_opt.commonroad.solution`);
disagreements between the two judges are listed in the row (``disagreements``).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

from ..config import LFGCConfig
from ..data.replay import cut_track, select_interacting
from ..data.tracks import ReplayScenario, Track
from ..reporting import csv_text as _csv_table
from ..reporting import write_json, write_text

__all__ = [
    "MERGE_LANES",
    "TARGET_LANE",
    "check_recorded_merges",
    "evaluate_run",
    "planning_tasks",
    "require_checks",
    "solve_files",
]

MERGE_LANES = (6, 7)  #: lanes that end or turn off next to a main lane (auxiliary, on-ramp)
TARGET_LANE = 5  #: the adjacent main lane


def require_checks() -> None:
    """Raise ``ImportError`` with the install hint unless commonroad-io and a working
    commonroad-drivability-checker are importable (the checker needs commonroad-io
    2024.x, docs/commonroad.md)."""
    try:
        import commonroad  # noqa: F401
        import commonroad_dc.feasibility.feasibility_checker  # noqa: F401
    except ImportError as exc:
        raise ImportError(
            f"CommonRoad's checks are not available ({exc}); install the extra: pip install "
            "'lfgc-opt[commonroad-checks]' (commonroad-io 2024.x + "
            "commonroad-drivability-checker, docs/commonroad.md)") from exc


def _safe(name: str) -> str:
    import re

    return re.sub(r"[^A-Za-z0-9_.-]+", "_", name)


def open_scenario(path):
    """(scenario, planning_problem_set) with commonroad-io."""
    from commonroad.common.file_reader import CommonRoadFileReader

    return CommonRoadFileReader(str(path)).open()


def _lanes_at(scenario, lane_of: dict, point) -> list[int]:
    ids = scenario.lanelet_network.find_lanelet_by_position([np.asarray(point, float)])[0]
    return sorted({lane_of[i] for i in ids if i in lane_of})


def _goal_info(pp, scenario, lane_of: dict) -> dict:
    info = {"goal_lane": None, "goal_time": None, "goal_position": None}
    for gs in pp.goal.state_list:
        ts = getattr(gs, "time_step", None)
        if ts is not None and info["goal_time"] is None:
            info["goal_time"] = (int(ts.start), int(ts.end))
        pos = getattr(gs, "position", None)
        if pos is not None and info["goal_lane"] is None:
            c = np.asarray(pos.center, dtype=float)
            lanes = _lanes_at(scenario, lane_of, c)
            info["goal_lane"] = min(lanes) if lanes else None
            info["goal_position"] = [float(c[0]), float(c[1])]
    return info


def planning_tasks(path, cfg: LFGCConfig | None = None, rec=None, opened=None) -> list[dict]:
    """Every planning problem of a CommonRoad file, classified (see the module docstring).

    Each entry: ``file, scenario_id, planning_problem_id, start_lane, goal_lane,
    goal_time, target_lane, lane_changes_to_goal, eligible, reason`` and, for eligible
    tasks, ``replay`` (the :class:`ReplayScenario`) and ``planning_problem``.
    """
    from ..data.commonroad import read_commonroad

    cfg = cfg or LFGCConfig()
    rec = rec or read_commonroad(path)
    scenario, pps = opened or open_scenario(path)
    lane_of = rec.lanelet_lanes
    data_end = max((int(tr.frames[-1]) for tr in rec.tracks.values()), default=0)
    tasks = []
    for pid, pp in sorted(pps.planning_problem_dict.items()):
        s0 = pp.initial_state
        start_lanes = _lanes_at(scenario, lane_of, s0.position)
        start_lane = max(start_lanes) if start_lanes else None
        goal = _goal_info(pp, scenario, lane_of)
        task = {
            "file": Path(path).name, "scenario_id": str(scenario.scenario_id),
            "planning_problem_id": int(pid), "start_lane": start_lane, **goal,
            "target_lane": None, "lane_changes_to_goal": None, "eligible": False,
            "reason": "", "data_end_step": data_end,
        }
        gl = goal["goal_lane"]
        if start_lane not in MERGE_LANES:
            task["reason"] = (f"ego starts in lane {start_lane}, not in a lane that ends or "
                              f"turns off (lanes {MERGE_LANES})")
        elif gl is not None and gl > TARGET_LANE:
            task["reason"] = f"goal in lane {gl}, not left of the merge lane"
        else:
            task["eligible"] = True
            task["target_lane"] = TARGET_LANE
            if gl is not None:
                task["lane_changes_to_goal"] = 6 - gl  # from the auxiliary lane
            task["reason"] = ("goal in the adjacent main lane" if gl == TARGET_LANE else
                              "no goal position: target lane 5" if gl is None else
                              f"goal in lane {gl} further left: target lane {TARGET_LANE}")
            task["replay"] = _task_replay(rec, pp, start_lane, goal, data_end, cfg)
            task["planning_problem"] = pp
        tasks.append(task)
    return tasks


def _task_replay(rec, pp, start_lane: int, goal: dict, data_end: int,
                 cfg: LFGCConfig) -> ReplayScenario:
    pid = int(pp.planning_problem_id)
    s0 = pp.initial_state
    f0 = int(s0.time_step)
    st = rec.frame.state(s0.position, s0.velocity, s0.orientation)
    ego = Track(vehicle_id=pid, frames=np.array([f0]), t=np.array([f0 * rec.dt]),
                x=st[0:1], y=st[1:2], v=st[2:3], psi=st[3:4],
                lane=np.array([start_lane]), length=cfg.geometry.length,
                width=cfg.geometry.width)
    f1 = goal["goal_time"][1] if goal["goal_time"] else data_end
    f1 = max(f1, f0 + 1)
    others = [tr for vid, tr in rec.tracks.items() if vid != pid]
    inter = select_interacting(ego, others, f0, target_lane=TARGET_LANE)
    inter_ids = {tr.vehicle_id for tr in inter}
    interacting = tuple(c for tr in inter if (c := cut_track(tr, f0, f1)) is not None)
    environment = tuple(c for tr in others if tr.vehicle_id not in inter_ids
                        if (c := cut_track(tr, f0, f1)) is not None)
    return ReplayScenario(
        name=f"{rec.name}:pp{pid}", source=rec.source, ego=ego, interacting=interacting,
        environment=environment, road=rec.road, frame_start=f0, frame_end=f1, dt=rec.dt,
        human_merge_frame=None,
        meta={"vehicle_id": pid, "planning_problem_id": pid, "period": "CommonRoad tasks",
              "interacting_ids": tuple(tr.vehicle_id for tr in inter),
              "ego_mid_lane_change": False, "lead_time_s": None},
    )


# --------------------------------------------------------------------------------------
# judging one run
# --------------------------------------------------------------------------------------
def _resample(result, dt: float) -> np.ndarray:
    t = np.asarray(result.t, dtype=float)
    if len(t) > 1 and abs((t[1] - t[0]) - dt) < 1e-9:
        return np.asarray(result.ego, dtype=float)
    tk = np.arange(0.0, t[-1] + 1e-9, dt)
    return np.column_stack([np.interp(tk, t, result.ego[:, j]) for j in range(4)])


def goal_check(pp, trajectory) -> dict:
    """commonroad-io's ``goal.is_reached`` on every executed state: the first time step
    reached (or None), and per goal attribute whether any state satisfies it alone."""
    goal = pp.goal
    first = None
    for s in trajectory.state_list:
        if goal.is_reached(s):
            first = int(s.time_step)
            break
    steps = [int(s.time_step) for s in trajectory.state_list]
    attrs = {}
    for gs in goal.state_list:
        if getattr(gs, "time_step", None) is not None:
            attrs["time_step"] = any(gs.time_step.start <= k <= gs.time_step.end for k in steps)
        if getattr(gs, "position", None) is not None:
            attrs["position"] = any(gs.position.contains_point(np.asarray(s.position))
                                    for s in trajectory.state_list)
        if getattr(gs, "velocity", None) is not None:
            attrs["velocity"] = any(gs.velocity.contains(s.velocity)
                                    for s in trajectory.state_list)
        if getattr(gs, "orientation", None) is not None:
            attrs["orientation"] = any(gs.orientation.contains(s.orientation)
                                       for s in trajectory.state_list)
        break
    return {"goal_reached": first is not None, "goal_reached_step": first,
            "goal_attributes_met": attrs, "executed_steps": [steps[0], steps[-1]]}


def _disagreements(row: dict, checks: dict) -> list[str]:
    out = []
    own_collision = row.get("outcome") == "collision" or row.get("sim_outcome") == "collision"
    own_barrier = "barrier" in [str(v) for v in row.get("collided_with") or []]
    if own_collision and not own_barrier and checks.get("collision_free"):
        out.append("project: collision; drivability checker: collision-free")
    if not own_collision and checks.get("collision_free") is False:
        out.append(f"project: no collision; drivability checker: collision with "
                   f"{checks['collided_with']} at step {checks['collision_step']}")
    own_off_road = row.get("sim_outcome") == "road_departure" or own_barrier
    if not own_off_road and checks.get("road_compliant") is False:
        out.append(f"project: on the road; drivability checker: footprint touches the road "
                   f"boundary at step {checks['off_road_step']}")
    if own_off_road and checks.get("road_compliant"):
        out.append("project: road departure; drivability checker: road-compliant")
    if checks.get("feasible") is False and row.get("outcome") == "success":
        out.append(f"project: success (its model drove it); drivability checker: not "
                   f"drivable by the KS model from step {checks['infeasible_step']}")
    return out


def evaluate_run(row: dict, result, rs: ReplayScenario, scenario, frame, solution_path,
                 pp=None, exclude_obstacles=(), feasibility: bool = True) -> dict:
    """Solution file + drivability checks (+ goal check when ``pp`` is given) for one run;
    the keys are added to ``row`` and returned."""
    from .solution import check_trajectory, ks_trajectory, write_solution

    g = LFGCConfig().geometry
    ego = _resample(result, rs.dt)
    traj = ks_trajectory(frame, ego, rs.frame_start, rs.dt)
    pid = int(rs.meta.get("planning_problem_id", rs.meta.get("vehicle_id", 0)))
    extra: dict = {}
    t_c = time.perf_counter()
    try:
        extra["solution"] = str(write_solution(solution_path, scenario.scenario_id, pid, traj))
    except Exception as exc:  # noqa: BLE001 - reported
        extra["solution_error"] = f"{type(exc).__name__}: {exc}"
    checks = check_trajectory(scenario, traj, g.length, g.width, rs.dt,
                              exclude_obstacles=exclude_obstacles, feasibility=feasibility)
    extra["cr_checks"] = checks
    if pp is not None:
        extra.update(goal_check(pp, traj))
    extra["check_s"] = time.perf_counter() - t_c
    extra["disagreements"] = _disagreements(row, checks)
    row.update(extra)
    return extra


# --------------------------------------------------------------------------------------
# experiments
# --------------------------------------------------------------------------------------
CSV_COLUMNS = [
    "task", "file", "planning_problem_id", "controller", "eligible", "reason", "start_lane",
    "goal_lane", "lane_changes_to_goal", "outcome", "sim_outcome", "goal_reached",
    "goal_reached_step", "goal_attributes_met", "t_cross", "t_merge", "min_gap",
    "min_gap_vehicle", "step_ms_median", "step_ms_p90", "fallback_steps", "collided_with",
    "cr_feasible", "cr_infeasible_step", "cr_collision_free", "cr_collided_with",
    "cr_road_compliant", "cr_off_road_step", "disagreements", "solution", "figure", "cause",
]


def _flat(row: dict) -> dict:
    c = row.get("cr_checks") or {}
    out = dict(row)
    out.update(cr_feasible=c.get("feasible"), cr_infeasible_step=c.get("infeasible_step"),
               cr_collision_free=c.get("collision_free"), cr_collided_with=c.get("collided_with"),
               cr_road_compliant=c.get("road_compliant"), cr_off_road_step=c.get("off_road_step"))
    return out


def csv_text(rows: list[dict], columns: Sequence[str] = CSV_COLUMNS) -> str:
    return _csv_table([_flat(r) for r in rows], columns)


_DROP = ("replay", "planning_problem", "step_log", "traceback")


def _json_row(r: dict) -> dict:
    return {k: v for k, v in r.items() if k not in _DROP}


def _summary_stats(rows: list[dict]) -> dict:
    ran = [r for r in rows if r.get("eligible")]
    stats: dict = {}
    for c in sorted({r["controller"] for r in ran}):
        mine = [r for r in ran if r["controller"] == c]
        one = [r for r in mine if r.get("lane_changes_to_goal") == 1]
        stats[c] = {
            "tasks": len(mine),
            "outcomes": {o: sum(r.get("outcome") == o for r in mine)
                         for o in sorted({r.get("outcome") for r in mine})},
            "goal_reached": sum(bool(r.get("goal_reached")) for r in mine),
            "tasks_goal_one_lane_change": len(one),
            "goal_reached_one_lane_change": sum(bool(r.get("goal_reached")) for r in one),
            "cr_feasible_of_successes": [sum(bool((r.get("cr_checks") or {}).get("feasible"))
                                             for r in mine if r.get("outcome") == "success"),
                                         sum(r.get("outcome") == "success" for r in mine)],
            "cr_collision_free": sum(bool((r.get("cr_checks") or {}).get("collision_free"))
                                     for r in mine),
            "disagreements": sum(len(r.get("disagreements") or []) for r in mine),
        }
    return stats


def _write(out: Path, summary: dict, rows: list[dict]) -> None:
    summary["statistics"] = _summary_stats(rows)
    summary["rows"] = [_json_row(r) for r in rows]
    write_json(out / "summary.json", summary)
    write_text(out / "summary.csv", csv_text(rows))


def solve_files(files: Sequence, out_dir="results/commonroad",
                controllers: Sequence[str] = ("sampled",), policy="auto",
                cfg: LFGCConfig | None = None, plots: bool = True, feasibility: bool = True,
                echo: Callable[[str], None] | None = print) -> dict:
    """Run every forced-merge planning problem of ``files`` with every controller.

    Writes ``summary.json`` (rows, the not-run problems with their reason, statistics),
    ``summary.csv``, a figure ``<controller>/<task>.png`` and a solution file
    ``solutions/<controller>/<task>.xml`` per run, rewritten after each run.
    """
    from ..data.commonroad import read_commonroad
    from ..experiments.replay_experiment import run_replay

    require_checks()
    cfg = cfg or LFGCConfig()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    rows: list[dict] = []
    summary: dict = {"experiment": "CommonRoad planning problems (issue #11)",
                     "files": [str(f) for f in files], "controllers": list(controllers),
                     "policy": policy, "load_errors": [], "complete": False}
    for path in files:
        try:
            rec = read_commonroad(path)
            opened = open_scenario(path)
            tasks = planning_tasks(path, cfg, rec=rec, opened=opened)
        except Exception as exc:  # noqa: BLE001 - one broken file must not stop the run
            summary["load_errors"].append({"file": str(path),
                                           "reason": f"{type(exc).__name__}: {exc}"})
            if echo:
                echo(f"load error: {path}: {exc}")
            _write(out, summary, rows)
            continue
        for task in tasks:
            name = f"{task['scenario_id']}:pp{task['planning_problem_id']}"
            if not task["eligible"]:
                rows.append({**task, "task": name, "controller": "-", "outcome": "not_run"})
                if echo:
                    echo(f"{name}: not run ({task['reason']})")
                _write(out, summary, rows)
                continue
            rs = task["replay"]
            for c in controllers:
                plot = out / _safe(c) / f"{_safe(name)}.png" if plots else None
                row, result = run_replay(rs, c, policy, cfg, plot_path=plot)
                row = {**{k: v for k, v in task.items() if k not in _DROP}, **row,
                       "task": name}
                if result is not None:
                    evaluate_run(row, result, rs, opened[0], rec.frame,
                                 out / "solutions" / _safe(c) / f"{_safe(name)}.xml",
                                 pp=task["planning_problem"],
                                 exclude_obstacles=(task["planning_problem_id"],),
                                 feasibility=feasibility)
                rows.append(row)
                _write(out, summary, rows)
                if echo:
                    echo(_line(row))
    summary["complete"] = True
    _write(out, summary, rows)
    if echo:
        echo(f"summary: {out / 'summary.json'}")
    return summary


def _line(row: dict) -> str:
    c = row.get("cr_checks") or {}
    s = f"[{row['controller']}] {row['task']}: {row.get('outcome')}"
    if row.get("t_cross") is not None:
        s += f", crosses at {row['t_cross']:.1f} s"
    if row.get("min_gap") is not None:
        s += f", min gap {row['min_gap']:.1f} m"
    if "goal_reached" in row:
        s += f"; CommonRoad goal reached: {row['goal_reached']}"
    if c:
        s += (f"; KS-feasible {c.get('feasible')}, collision-free {c.get('collision_free')}, "
              f"road-compliant {c.get('road_compliant')}")
    for d in row.get("disagreements") or []:
        s += f"\n    DISAGREEMENT: {d}"
    if row.get("cause"):
        s += f"\n    cause: {row['cause']}"
    return s


def check_recorded_merges(data_dir, out_dir="results/commonroad-replay",
                          controllers: Sequence[str] = ("sampled",), policy="auto",
                          cfg: LFGCConfig | None = None, only: Sequence[str] | None = None,
                          plots: bool = True, feasibility: bool = True,
                          echo: Callable[[str], None] | None = print) -> dict:
    """The replay experiment's recorded merges with CommonRoad's checks beside the
    project's outcome. The solution files name the merging vehicle's id as planning
    problem id (the files have no planning problem for it); the collision check leaves
    that recorded vehicle out (the LFGC ego replaces it)."""
    from ..data.commonroad import read_commonroad
    from ..experiments.replay_experiment import load_replays, run_replay

    require_checks()
    cfg = cfg or LFGCConfig()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    scenarios, errors = load_replays(data_dir)
    if only:
        scenarios = [s for s in scenarios if any(o in s.name for o in only)]
    cache: dict = {}
    rows: list[dict] = []
    summary: dict = {"experiment": "US-101 recorded merges + CommonRoad checks (issue #11)",
                     "data_dir": str(data_dir), "controllers": list(controllers),
                     "policy": policy, "load_errors": errors, "complete": False}
    for c in controllers:
        for rs in scenarios:
            if rs.source not in cache:
                cache[rs.source] = (open_scenario(rs.source)[0], read_commonroad(rs.source).frame)
            scenario, frame = cache[rs.source]
            plot = out / _safe(c) / f"{_safe(rs.name)}.png" if plots else None
            row, result = run_replay(rs, c, policy, cfg, plot_path=plot)
            row.update(task=rs.name, eligible=True, planning_problem_id=None)
            if result is not None:
                evaluate_run(row, result, rs, scenario, frame,
                             out / "solutions" / _safe(c) / f"{_safe(rs.name)}.xml",
                             exclude_obstacles=(rs.meta.get("vehicle_id"),),
                             feasibility=feasibility)
            rows.append(row)
            _write(out, summary, rows)
            if echo:
                echo(_line(row))
    summary["complete"] = True
    _write(out, summary, rows)
    return summary
