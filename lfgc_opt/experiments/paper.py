"""The paper's experiments as library functions (the CLI and experiments/ call these).

- :func:`run_leader_follower_experiment`: Sec. V-A, interacting vehicles driven by the
  exact leader-follower game, cases (a)-(d);
- :func:`run_idm_experiment`: Sec. V-B, IDM drivers (eqs. (27)-(29) `eq:IDM_1`..`eq:IDM_3`),
  cases (a)-(d) (the scenarios are in :mod:`lfgc_opt.sim.idm_scenarios`).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..config import LFGCConfig
from ..controller import SampledLFGC
from ..registry import make_policy  # noqa: F401 - re-exported (the one policy factory)
from ..reporting import format_table, write_json
from ..sim.idm_scenarios import (
    IDM_CASES,
    IDM_FRONT_X,
    IDM_POSITIONS,
    IDM_ROAD,
    IDM_SPEED,
    idm_scenario,
)
from ..sim.idm_scenarios import describe_case as describe_idm_case
from ..sim.plotting import plot_episode
from ..sim.scenarios import LF_CASES, LF_ROAD, leader_follower_scenario
from ..sim.simulator import run_episode
from ..stats import median_p90

SUMMARY_COLUMNS = [
    ("case", "case"),
    ("drivers", "drivers (1,2,3)"),
    ("outcome", "outcome"),
    ("merge_slot", "slot"),
    ("expected_slot", "expected"),
    ("merge_time", "t_merge [s]"),
    ("min_gap", "min gap [m]"),
    ("step_ms_median", "step median [ms]"),
    ("step_ms_p90", "step p90 [ms]"),
    ("fallback_steps", "fallbacks"),
]


def episode_row(case: str, result, expected_slot=None) -> dict:
    s = result.summary()
    st = result.step_times
    st_median, st_p90 = median_p90(st, 1e3)
    return {
        "case": case,
        "drivers": ",".join(result.other_drivers),
        "outcome": s["outcome"],
        "merge_slot": s["merge_slot"],
        "expected_slot": expected_slot,
        "merge_time": s["merge_time"],
        "min_gap": s["min_gap"],
        "step_ms_median": st_median,
        "step_ms_p90": st_p90,
        "fallback_steps": s["fallback_steps"],
        "final_beliefs": s["final_beliefs"],
        "steps": s["steps"],
    }


def run_case_experiment(experiment: str, prefix: str, cases: str, expected: dict,
                        scenario_fn, describe_fn, road, out_dir, policy="auto",
                        controller_factory=None, cfg: LFGCConfig | None = None,
                        plots: bool = True, echo=print, extra: dict | None = None) -> dict:
    """Run named cases (each a scenario with an expected merge slot) and report them.

    Writes ``<out_dir>/<prefix>-<case>.png`` (beliefs, positions over time, top view)
    and ``summary.json``, rewritten after every case so finished cases survive an
    interruption. ``policy``: 'auto' / 'learned' / 'exact' or a Policy object;
    ``controller_factory(cfg, road, policy)`` replaces the sampled LFGC.
    """
    cfg = cfg or LFGCConfig()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    pol = make_policy(policy, cfg, road) if isinstance(policy, str) else policy
    rows = []
    summary = {"experiment": experiment, "policy": pol.name,
               "epsilon": cfg.controller.epsilon, "N": cfg.library.N, "dT": cfg.library.dT,
               **(extra or {}), "cases": rows}
    for case in cases:
        slot = expected[case]
        controller = (controller_factory(cfg, road, pol) if controller_factory
                      else SampledLFGC(cfg, road, pol))
        result = run_episode(scenario_fn(case), controller, cfg)
        row = episode_row(case, result, slot)
        row["drivers"] = describe_fn(case)
        row["controller"] = getattr(controller, "name", "sampled")
        row["collided_with"] = result.info.get("collided_with", [])
        if plots:
            fig = plot_episode(result, road, out / f"{prefix}-{case}.png",
                               title=f"case ({case}) {describe_fn(case)}: {result.outcome}, "
                                     f"merged with {result.merge_slot} vehicle(s) ahead "
                                     f"(expected {slot})")
            row["figure"] = str(fig)
        rows.append(row)
        write_json(out / "summary.json", summary)
        if echo:
            echo(f"case ({case}) done: {row['outcome']}, slot {row['merge_slot']} "
                 f"(expected {slot})")
    all_steps = [r["step_ms_median"] for r in rows if r["step_ms_median"] is not None]
    summary["all_expected"] = all(r["outcome"] == "success" and r["merge_slot"] ==
                                  r["expected_slot"] for r in rows)
    summary["step_ms_median_over_cases"] = float(np.median(all_steps)) if all_steps else None
    write_json(out / "summary.json", summary)
    if echo:
        echo(format_table(rows, SUMMARY_COLUMNS))
        echo(f"summary: {out / 'summary.json'}")
    return summary


def run_leader_follower_experiment(out_dir="results/lf", cases="abcd", policy="auto",
                                   controller_factory=None, cfg: LFGCConfig | None = None,
                                   plots: bool = True, echo=print) -> dict:
    """Reproduce Sec. V-A: each case's outcome, slot, merge time and compute time."""
    return run_case_experiment(
        "leader-follower (paper Sec. V-A)", "lf", cases,
        {c: slot for c, (_, slot) in LF_CASES.items()}, leader_follower_scenario,
        lambda c: ",".join(LF_CASES[c][0]), LF_ROAD, out_dir, policy, controller_factory,
        cfg, plots, echo)


def run_idm_experiment(out_dir="results/idm", cases="abcd", policy="auto",
                       controller_factory=None, cfg: LFGCConfig | None = None,
                       plots: bool = True, echo=print) -> dict:
    """Reproduce Sec. V-B: each case's outcome, slot, merge time and compute time.

    Mirrors :func:`run_leader_follower_experiment`: writes
    ``<out_dir>/idm-<case>.png`` (beliefs, positions and time history) and
    ``summary.json`` (updated after every case, so finished cases survive an
    interruption). ``policy``: 'auto' / 'learned' / 'exact' or a Policy object;
    ``controller_factory(cfg, road, policy)`` replaces the sampled LFGC.
    """
    return run_case_experiment(
        "IDM drivers (paper Sec. V-B)", "idm", cases,
        {c: slot for c, (_, slot) in IDM_CASES.items()}, idm_scenario, describe_idm_case,
        IDM_ROAD, out_dir, policy, controller_factory, cfg, plots, echo,
        extra={"geometry": {"ego_x": 0.0, "speed": IDM_SPEED, "positions": IDM_POSITIONS,
                            "front_vehicle_x": IDM_FRONT_X,
                            "accel_lane_end": IDM_ROAD.accel_lane_end}})
