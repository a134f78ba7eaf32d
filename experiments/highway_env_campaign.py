"""highway-env merge-v0 campaign: the LFGC vs highway-env's own merging vehicle (issue 12).

For each seed and traffic density, the same seeded traffic is run twice: once with the
LFGC driving the merging vehicle (through :class:`lfgc_opt.interface.MergeController`,
see :mod:`lfgc_opt.integrations.highway_env`) and once with highway-env's IDM/MOBIL
vehicle in its place. Outcomes come from highway-env's physics only. Episodes are written
as they finish (``episodes.jsonl``: an interrupted run keeps its episodes and ``--resume``
continues it); the summary (Wilson 95 % intervals, step times) goes to ``summary.json``
and ``table.md``. One worker (the machine is shared); seeds are interleaved over the
densities so that a run cut short stays balanced.

    python experiments/highway_env_campaign.py --n 200 --densities 10 20 30
"""

from __future__ import annotations

import argparse
import json
import sys
import time
import warnings
from pathlib import Path

import numpy as np

from lfgc_opt.integrations.highway_env import (
    HIGHWAY_ENV_AVAILABLE,
    PREDICTIONS,
    EpisodeSpec,
    make_controller,
    run_episode,
)
from lfgc_opt.stats import wilson_interval

OUTCOMES = ("success", "fail_to_merge", "collision", "road_departure")
LABELS = {"lfgc": "LFGC (sampled, learned predictor)", "idm": "highway-env IDM/MOBIL"}


def summarise(rows: list[dict]) -> dict:
    out = {}
    for key in sorted({(r["density"], r["controller"]) for r in rows}):
        sel = [r for r in rows if (r["density"], r["controller"]) == key]
        n = len(sel)
        entry = {"n": n}
        for o in OUTCOMES:
            k = sum(r["outcome"] == o for r in sel)
            lo, hi = wilson_interval(k, n)
            entry[o] = {"count": k, "rate": k / n, "ci95": [lo, hi]}
        barrier = sum("barrier" in r["collided_with"] for r in sel)
        entry["collision_with_traffic"] = sum(
            r["outcome"] == "collision" and "barrier" not in r["collided_with"] for r in sel)
        entry["collision_barrier"] = barrier
        # Step times: the median over episodes of each episode's median / 90th percentile
        # (re-planning calls, and all calls incl. the tracking ones between re-plans).
        for name, field in (("replan_ms_median", "replan_ms_median"),
                            ("replan_ms_p90", "replan_ms_p90"),
                            ("call_ms_median", "step_ms_median"),
                            ("call_ms_p90", "step_ms_p90")):
            vals = [r[field] for r in sel if r.get(field) is not None]
            entry[f"{name}_of_episodes"] = float(np.median(vals)) if vals else None
        entry["merge_x_median"] = (float(np.median([r["merge_x"] for r in sel
                                                    if r["merge_x"] is not None]))
                                   if any(r["merge_x"] is not None for r in sel) else None)
        preds = {r.get("prediction", "game") for r in sel if r["controller"] == "lfgc"}
        if preds:
            entry["prediction"] = ",".join(sorted(preds))
        entry["left_ramp_early"] = sum(bool(r.get("left_ramp_early")) for r in sel)
        entry["traffic_crashes"] = sum(r["traffic_crashes"] for r in sel)
        out[f"{key[0]:g}/{key[1]}"] = entry
    return out


def table(summary: dict) -> str:
    def pct(e, o):
        lo, hi = e[o]["ci95"]
        return f"{100 * e[o]['rate']:.1f} [{100 * lo:.1f}, {100 * hi:.1f}]"

    def ms(e, name):
        a, b = e.get(f"{name}_median_of_episodes"), e.get(f"{name}_p90_of_episodes")
        return "-" if a is None else f"{a:.1f} / {'-' if b is None else f'{b:.1f}'}"

    lines = ["| density [veh/km/lane] | merging vehicle | n | success % [95 % CI] | "
             "fail-to-merge % [95 % CI] | collision % [95 % CI] | of which barrier | "
             "median merge x [m] | re-plan ms median / p90 | call ms median / p90 |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for key, e in summary.items():
        d, c = key.split("/")
        mx = e["merge_x_median"]
        label = LABELS.get(c, c)
        if e.get("prediction", "game") != "game":
            label += f", {e['prediction']} predictions"
        lines.append(
            f"| {d} | {label} | {e['n']} | {pct(e, 'success')} | "
            f"{pct(e, 'fail_to_merge')} | {pct(e, 'collision')} | {e['collision_barrier']} | "
            f"{'-' if mx is None else f'{mx:.0f}'} | {ms(e, 'replan_ms')} | "
            f"{ms(e, 'call_ms')} |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=200, help="seeded episodes per density")
    ap.add_argument("--densities", type=float, nargs="+", default=[10.0, 20.0, 30.0])
    ap.add_argument("--seed0", type=int, default=0)
    ap.add_argument("--out", default="results/highway_env")
    ap.add_argument("--prediction", choices=PREDICTIONS, default="game",
                    help="the LFGC's predictions of the interacting drivers: 'game' (the "
                         "paper's) or the diagnostic 'no-accel' (capped at 0 m/s^2; "
                         "docs/integration.md); use its own --out")
    ap.add_argument("--resume", action="store_true", help="keep the episodes already written")
    ap.add_argument("--summary-only", action="store_true",
                    help="only summarise the episodes already written (e.g. of a run cut short)")
    args = ap.parse_args(argv)
    if args.summary_only:
        path = Path(args.out) / "episodes.jsonl"
        rows = [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
        summary = summarise(rows)
        (Path(args.out) / "summary.json").write_text(json.dumps(summary, indent=2))
        (Path(args.out) / "table.md").write_text(table(summary))
        print(table(summary))
        return 0
    if not HIGHWAY_ENV_AVAILABLE:
        print('highway-env is not installed: pip install "lfgc-opt[highway]"', file=sys.stderr)
        return 2
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    path = out / "episodes.jsonl"
    rows = []
    if args.resume and path.exists():
        rows = [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
    else:
        path.write_text("")
    done = {(r["seed"], r["density"], r["controller"]) for r in rows}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the lateral-scaling warning, once is enough
        mc = make_controller(prediction=args.prediction)
    t_start = time.time()
    with path.open("a") as fh:
        for seed in range(args.seed0, args.seed0 + args.n):
            for d in args.densities:
                for c in ("lfgc", "idm"):
                    if (seed, d, c) in done:
                        continue
                    res = run_episode(EpisodeSpec(seed=seed, density=d), c, mc)
                    row = res.row()
                    if c == "lfgc":
                        row["prediction"] = args.prediction
                    rows.append(row)
                    fh.write(json.dumps(row) + "\n")
                    fh.flush()
            print(f"seed {seed}: {len(rows)} episodes, {time.time() - t_start:.0f} s",
                  flush=True)
    summary = summarise(rows)
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    (out / "table.md").write_text(table(summary))
    print(table(summary))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
