"""Compare controller variants (sampled vs CasADi-refined vs optimised) on the same merges.

Scenarios: the paper's four leader/follower cases (a)-(d) and ``--random`` seeded random
merges (``lfgc_opt.sim.generator.comparison_scenarios``: 1-3 game-driven vehicles, random gaps and
speeds, sometimes a constant-speed environment vehicle). Every scenario is run with each
variant (``--variants``, default sampled, refined-ipopt, refined-sqp); the simulated
drivers play the exact game.

Per episode: outcome (success / fail_to_merge / collision), merge slot (and whether it is
the paper's expected slot for the LF cases), time to merge, minimum gap and TTC, ride
metrics of the executed ego trajectory on the 0.1 s grid (``lfgc_opt.refine.variants.
ride_metrics``: RMS/peak jerk, RMS lateral acceleration), compute time per step (median,
p90; the whole controller step) and the refinement's solve time and fallback rate.
Aggregates per variant, the jerk reduction with respect to ``sampled`` and the target
check (success >= sampled, RMS jerk reduced by >= 30 %, no collision) are printed and
written as JSON + CSV to ``--out-dir`` (default ``results/compare``) with PNG plots that
overlay the variants' paths, accelerations and steering angles.

The controller's policy: the learned networks if available (``--policy auto``), else the
exact game (~2 s per step; the output says which).

    lfgc-opt experiment compare [--random 20] [--seed 0] [--policy auto]
        [--variants sampled,refined-ipopt,refined-sqp] [--out-dir results/compare]
        [--no-plots] [--cases abcd]

(``python experiments/compare_variants.py`` is the same command with the same flags.)
"""

from __future__ import annotations

import csv
import json
import os
import time
from pathlib import Path

import numpy as np

from ..registry import POLICY_NAMES
from ..validation import (
    ArgumentParser,
    nonnegative_int,
    parse_cases,
    parse_names,
    run_cli,
    writable_dir,
)

EPISODE_FIELDS = (
    "scenario", "group", "variant", "outcome", "merge_slot", "expected_slot", "slot_ok",
    "merge_time", "min_gap", "min_ttc", "steps", "jerk_rms", "jerk_peak", "jerk_long_rms",
    "jerk_long_peak", "jerk_lat_rms", "lat_acc_rms", "lat_acc_peak", "acc_long_rms",
    "step_median_ms", "step_p90_ms", "refine_median_ms", "refine_p90_ms",
    "refine_total_median_ms", "refine_fallbacks", "refine_fallback_rate",
    "sampled_fallback_steps", "wall_s",
)


class ControlRecorder:
    """Wraps a controller; records the executed controls [a, delta_f] of every step."""

    def __init__(self, inner):
        self.inner = inner
        self.name = inner.name
        self.cfg = inner.cfg
        self.a, self.delta = [], []

    def reset(self):
        self.inner.reset()
        self.a, self.delta = [], []

    def step(self, obs):
        plan = self.inner.step(obs)
        sub = self.cfg.library.substeps
        self.a.extend(np.asarray(plan.trajectory["a"][:sub], float))
        self.delta.extend(np.asarray(plan.trajectory["delta"][:sub], float))
        return plan


def run_one(sc, variant, cfg, policy, expected_slot, group):
    from ..refine.variants import make_controller, ride_metrics, step_time_stats
    from ..sim.simulator import run_episode

    ctrl = ControlRecorder(make_controller(variant, cfg, sc.road, policy=policy))
    t0 = time.perf_counter()
    res = run_episode(sc, ctrl, keep_diagnostics=True)
    wall = time.perf_counter() - t0
    m = ride_metrics(res.ego, cfg.library.dt_fine)
    st = step_time_stats(res.step_times)
    refine = [d.info["refine"] for d in res.diagnostics if "refine" in d.info]
    rs = step_time_stats([r["solve_time"] for r in refine])
    rt = step_time_stats([r["total_time"] for r in refine])
    fb = sum(r["fallback"] for r in refine)
    stats = getattr(ctrl.inner, "fallback_stats", None)  # refined and optimised variants
    fbs = stats() if stats is not None else None
    row = {
        "scenario": sc.name, "group": group, "variant": variant, "outcome": res.outcome,
        "merge_slot": res.merge_slot, "expected_slot": expected_slot,
        "slot_ok": None if expected_slot is None else bool(res.merge_slot == expected_slot),
        "merge_time": res.merge_time, "min_gap": float(res.min_gap),
        "min_ttc": float(res.min_ttc) if np.isfinite(res.min_ttc) else None,
        "steps": int(len(res.step_times)),
        **{k: m[k] for k in ("jerk_rms", "jerk_peak", "jerk_long_rms", "jerk_long_peak",
                             "jerk_lat_rms", "lat_acc_rms", "lat_acc_peak", "acc_long_rms")},
        "step_median_ms": st["median_ms"], "step_p90_ms": st["p90_ms"],
        "refine_median_ms": rs["median_ms"] if refine else None,
        "refine_p90_ms": rs["p90_ms"] if refine else None,
        "refine_total_median_ms": rt["median_ms"] if refine else None,
        "refine_fallbacks": int(fb) if refine else None,
        "refine_fallback_rate": fb / len(refine) if refine else None,
        "sampled_fallback_steps": int(res.fallback_steps),
        "opt_steps": fbs["steps"] if fbs else None,
        "opt_fallbacks": fbs["fallbacks"] if fbs else None,
        "opt_fallbacks_excl_sampled": fbs["fallbacks_excl_sampled"] if fbs else None,
        "wall_s": wall,
        "_reason_counts": dict(fbs["reasons"]) if fbs else {},
        "_fallback_reasons": sorted({r["reason"] for r in refine if r["fallback"]}),
        "_step_times": [float(x) for x in res.step_times],
        "_refine_times": [float(r["solve_time"]) for r in refine],
        "_refine_fallback_flags": [bool(r["fallback"]) for r in refine],
    }
    trace = {"t": res.t, "ego": res.ego, "a": np.asarray(ctrl.a), "delta": np.asarray(ctrl.delta),
             "others": res.others}
    return row, trace


def _mean(xs):
    xs = [x for x in xs if x is not None and np.isfinite(x)]
    return float(np.mean(xs)) if xs else None


def _sum_counts(dicts) -> dict:
    out: dict = {}
    for d in dicts:
        for k, n in d.items():
            out[k] = out.get(k, 0) + int(n)
    return dict(sorted(out.items()))


def aggregate(rows, variants) -> dict:
    from ..refine.variants import step_time_stats

    out = {}
    by = {v: [r for r in rows if r["variant"] == v] for v in variants}
    for v, rs in by.items():
        n = len(rs)
        succ = [r for r in rs if r["outcome"] == "success"]
        steps = [t for r in rs for t in r["_step_times"]]
        ref_t = [t for r in rs for t in r["_refine_times"]]
        flags = [f for r in rs for f in r["_refine_fallback_flags"]]
        lf = [r for r in rs if r["slot_ok"] is not None]
        ttc = [r["min_ttc"] for r in rs if r["min_ttc"] is not None]
        out[v] = {
            "episodes": n,
            "success": len(succ),
            "fail_to_merge": sum(r["outcome"] == "fail_to_merge" for r in rs),
            "collision": sum(r["outcome"] == "collision" for r in rs),
            "success_rate": len(succ) / n if n else None,
            "lf_expected_slot": f"{sum(r['slot_ok'] for r in lf)}/{len(lf)}" if lf else None,
            "merge_time_mean": _mean([r["merge_time"] for r in succ]),
            "min_gap_min": float(min(r["min_gap"] for r in rs)) if rs else None,
            "min_gap_mean": _mean([r["min_gap"] for r in rs]),
            "min_ttc_min": float(min(ttc)) if ttc else None,
            "jerk_rms_mean": _mean([r["jerk_rms"] for r in rs]),
            "jerk_peak_mean": _mean([r["jerk_peak"] for r in rs]),
            "jerk_peak_max": float(max(r["jerk_peak"] for r in rs)) if rs else None,
            "jerk_long_rms_mean": _mean([r["jerk_long_rms"] for r in rs]),
            "jerk_lat_rms_mean": _mean([r["jerk_lat_rms"] for r in rs]),
            "lat_acc_rms_mean": _mean([r["lat_acc_rms"] for r in rs]),
            "step_time_ms": step_time_stats(steps),
            "refine_solve_ms": step_time_stats(ref_t) if ref_t else None,
            "refine_steps": len(flags),
            "refine_fallbacks": int(sum(flags)),
            "refine_fallback_rate": float(np.mean(flags)) if flags else None,
            "fallback_reasons": sorted({x for r in rs for x in r["_fallback_reasons"]}),
            "opt_steps": sum(r["opt_steps"] or 0 for r in rs),
            "opt_fallbacks": sum(r["opt_fallbacks"] or 0 for r in rs),
            "opt_fallbacks_excl_sampled": sum(r["opt_fallbacks_excl_sampled"] or 0 for r in rs),
            "fallback_reason_counts": _sum_counts(r["_reason_counts"] for r in rs),
        }
        st = out[v]["opt_steps"]
        out[v]["opt_fallback_rate"] = out[v]["opt_fallbacks"] / st if st else None
        out[v]["opt_fallback_rate_excl_sampled"] = (out[v]["opt_fallbacks_excl_sampled"] / st
                                                    if st else None)
    base = by.get("sampled")
    if base:
        jb = {r["scenario"]: r["jerk_rms"] for r in base}
        for v in variants:
            if v == "sampled":
                continue
            pairs = [(jb[r["scenario"]], r["jerk_rms"]) for r in by[v] if r["scenario"] in jb]
            mean_red = 1.0 - np.mean([b for _, b in pairs]) / np.mean([a for a, _ in pairs])
            per = [1.0 - b / a for a, b in pairs if a > 0]
            a = out[v]
            a["jerk_rms_reduction_vs_sampled"] = float(mean_red)
            a["jerk_rms_reduction_median_per_scenario"] = float(np.median(per)) if per else None
            a["targets"] = {
                "success_ge_sampled": a["success"] >= out["sampled"]["success"],
                "jerk_reduction_ge_30pct": mean_red >= 0.30,
                "no_collision": a["collision"] == 0,
            }
            a["targets"]["all_met"] = all(a["targets"].values())
    return out


def print_table(agg, variants, title):
    print(f"\n{title}")
    hdr = (f"{'variant':14s} {'n':>3s} {'succ':>4s} {'fail':>4s} {'coll':>4s} {'t_merge':>7s} "
           f"{'gap_min':>7s} {'ttc_min':>7s} {'jerkRMS':>7s} {'jerkPk':>7s} {'latRMS':>6s} "
           f"{'step_med':>8s} {'step_p90':>8s} {'ref_med':>7s} {'ref_p90':>7s} {'fb%':>5s} "
           f"{'dJerk':>6s}")
    print(hdr)
    print("-" * len(hdr))

    def f(x, fmt):
        return format(x, fmt) if x is not None else "-"

    for v in variants:
        a = agg[v]
        rs = a["refine_solve_ms"] or {}
        red = a.get("jerk_rms_reduction_vs_sampled")
        print(f"{v:14s} {a['episodes']:3d} {a['success']:4d} {a['fail_to_merge']:4d} "
              f"{a['collision']:4d} {f(a['merge_time_mean'], '7.2f')} "
              f"{f(a['min_gap_min'], '7.2f')} {f(a['min_ttc_min'], '7.2f')} "
              f"{f(a['jerk_rms_mean'], '7.2f')} {f(a['jerk_peak_mean'], '7.1f')} "
              f"{f(a['lat_acc_rms_mean'], '6.3f')} {a['step_time_ms']['median_ms']:8.1f} "
              f"{a['step_time_ms']['p90_ms']:8.1f} {f(rs.get('median_ms'), '7.2f')} "
              f"{f(rs.get('p90_ms'), '7.2f')} "
              f"{f(None if a['refine_fallback_rate'] is None else 100 * a['refine_fallback_rate'], '5.1f')} "  # noqa: E501
              f"{'-' if red is None else format(100 * red, '5.1f') + '%':>6s}")
    for v in variants:
        a = agg[v]
        if a.get("opt_steps"):
            rate = a["opt_fallback_rate"]
            reasons = ", ".join(f"{k}: {n} ({100 * n / a['opt_steps']:.1f} %)"
                                for k, n in a["fallback_reason_counts"].items()) or "none"
            print(f"  {v}: optimisation fallbacks {a['opt_fallbacks']}/{a['opt_steps']} "
                  f"({100 * rate:.1f} %; excluding sampled fallbacks "
                  f"{100 * a['opt_fallback_rate_excl_sampled']:.1f} %) -- {reasons}")


def plot_case(name, traces, out_dir: Path):
    from ..sim.plotting import pyplot, save_figure

    plt = pyplot()

    fig, axes = plt.subplots(3, 1, figsize=(9, 9))
    styles = {"sampled": ("k", "-"), "refined-ipopt": ("tab:blue", "--"),
              "refined-sqp": ("tab:orange", ":"), "optimised": ("tab:green", "-.")}
    for v, tr in traces.items():
        c, ls = styles.get(v, (None, "-"))
        e = tr["ego"]
        axes[0].plot(e[:, 0], e[:, 1], color=c, ls=ls, label=v)
        t = np.arange(len(tr["a"])) * 0.1
        axes[1].plot(t, tr["a"], color=c, ls=ls, label=v)
        axes[2].plot(t, np.degrees(tr["delta"]), color=c, ls=ls, label=v)
    first = next(iter(traces.values()))
    for k in range(first["others"].shape[1]):
        o = first["others"][:, k]
        axes[0].plot(o[:, 0], o[:, 1], color="0.7", lw=0.8)
    axes[0].set_xlabel("x [m]")
    axes[0].set_ylabel("y [m]")
    axes[0].set_title(f"{name}: ego paths (grey: other vehicles, as seen with 'sampled')")
    axes[1].set_ylabel("a [m/s$^2$]")
    axes[2].set_ylabel("steering [deg]")
    axes[2].set_xlabel("t [s]")
    for ax in axes:
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    return save_figure(fig, out_dir / f"compare_{name}.png", dpi=110)


def add_arguments(p) -> None:
    """The flags of ``lfgc-opt experiment compare`` (and experiments/compare_variants.py)."""
    p.add_argument("--variants", default="sampled,refined-ipopt,refined-sqp")
    p.add_argument("--cases", default="abcd")
    p.add_argument("--random", type=nonnegative_int, default=20)
    p.add_argument("--seed", type=nonnegative_int, default=0)
    p.add_argument("--policy", default="auto", choices=POLICY_NAMES)
    p.add_argument("--out-dir", default="results/compare")
    p.add_argument("--no-plots", action="store_true")
    p.add_argument("--plot-random", type=nonnegative_int, default=4,
                    help="random scenarios to plot")
    p.add_argument("--debug", action="store_true", help="show tracebacks of errors")


def build_parser(prog: str = "lfgc-opt experiment compare") -> ArgumentParser:
    p = ArgumentParser(prog=prog, description=__doc__.splitlines()[0])
    add_arguments(p)
    return p


def main(argv=None) -> int:
    """Errors are one line ``error: ...`` (exit status 2); ``--debug`` or ``LFGC_DEBUG=1``
    shows the traceback."""
    return run_cli(lambda a: run(build_parser().parse_args(a)), argv)


def run(args) -> int:
    """Run the comparison of the parsed flags ``args``; writes compare_variants.json/.csv."""

    from ..config import LFGCConfig
    from ..refine.variants import VARIANTS, default_policy
    from ..sim.generator import comparison_scenarios
    from ..sim.scenarios import LF_CASES, LF_ROAD, leader_follower_scenario

    variants = parse_names(args.variants, VARIANTS, "--variants")
    args.cases = parse_cases(args.cases, LF_CASES)
    writable_dir("--out-dir", args.out_dir)
    cfg = LFGCConfig()
    policy, policy_desc = default_policy(cfg, LF_ROAD, args.policy)
    print(f"controller policy: {policy_desc}")
    print("simulated leader/follower drivers: exact game")
    jobs = [(leader_follower_scenario(c), LF_CASES[c][1], "lf") for c in args.cases]
    jobs += [(s, None, "random") for s in comparison_scenarios(args.random, seed=args.seed,
                                                          road=LF_ROAD)]
    out_dir = Path(args.out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    rows, plots = [], []
    t_all = time.perf_counter()
    for i, (sc, slot, group) in enumerate(jobs):
        traces = {}
        for v in variants:
            row, trace = run_one(sc, v, cfg, policy, slot, group)
            rows.append(row)
            traces[v] = trace
            print(f"[{i + 1}/{len(jobs)}] {sc.name:12s} {v:14s} {row['outcome']:13s} "
                  f"slot={row['merge_slot']} t={row['merge_time']} "
                  f"jerk={row['jerk_rms']:.2f} fb={row['refine_fallbacks']} "
                  f"({row['wall_s']:.0f} s)", flush=True)
        plot_it = group == "lf" or i - len(args.cases) < args.plot_random
        if not args.no_plots and plot_it:
            plots.append(str(plot_case(sc.name, traces, out_dir)))

    agg_all = aggregate(rows, variants)
    groups = {"all": agg_all}
    for g in ("lf", "random"):
        sub = [r for r in rows if r["group"] == g]
        if sub:
            groups[g] = aggregate(sub, variants)
    print_table(agg_all, variants, f"All {len(jobs)} scenarios")
    if "lf" in groups:
        print_table(groups["lf"], variants, "Paper LF cases (a)-(d)")
    if "random" in groups:
        print_table(groups["random"], variants, f"Random scenarios (seed {args.seed})")
    print("\ncolumns: t_merge mean time to merge of successes [s]; gap_min / ttc_min over all "
          "episodes [m, s]; jerkRMS / jerkPk mean over episodes of the RMS / peak jerk "
          "magnitude [m/s^3]; latRMS mean RMS lateral acceleration [m/s^2]; step_* whole "
          "controller step [ms]; ref_* refinement solve [ms]; fb% refinement fallbacks; "
          "dJerk RMS-jerk reduction vs sampled")
    for v in variants:
        tg = agg_all[v].get("targets")
        if tg:
            print(f"targets {v}: " + ", ".join(f"{k}={'yes' if x else 'NO'}"
                                               for k, x in tg.items()))
    print(f"policy: {policy_desc}; wall time {time.perf_counter() - t_all:.0f} s")

    clean = [{k: r[k] for k in EPISODE_FIELDS} | {"fallback_reasons": r["_fallback_reasons"]}
             for r in rows]
    result = {
        "experiment": "compare_variants",
        "policy": policy_desc,
        "drivers": "exact game",
        "variants": variants,
        "seed": args.seed,
        "n_random": args.random,
        "aggregates": groups,
        "episodes": clean,
        "plots": plots,
        "loadavg": os.getloadavg(),
    }
    (out_dir / "compare_variants.json").write_text(json.dumps(result, indent=2, default=float))
    with open(out_dir / "compare_variants.csv", "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=EPISODE_FIELDS)
        w.writeheader()
        for r in clean:
            w.writerow({k: r[k] for k in EPISODE_FIELDS})
    print(f"wrote {out_dir / 'compare_variants.json'}, {out_dir / 'compare_variants.csv'}"
          f"{', ' + str(len(plots)) + ' plots' if plots else ''}")
    return 0

