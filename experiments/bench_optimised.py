"""Benchmark of the gap-choosing optimised MPC (lfgc_opt.refine.optimised, variant 'optimised').

Runs the optimised controller in closed loop on the suites of ``bench_refine.py`` (the
LF cases and random merges, the dense scenarios, optionally the US-101 replays) and
records per control step: the wall-clock and process-CPU step time (sampled step + the
NLPs of the outcomes + re-scoring), the number of outcomes solved, whether the
optimised plan or the sampled fallback was applied (and why), and whether the applied
outcome (merge slot / stay) differs from the sampled decision's. The same scenarios are
run with the sampled controller for the outcome comparison. Target (issue 15): step
median <= 50 ms.

    python experiments/bench_optimised.py [--suites lf,dense] [--solver ipopt] [--random 4]
        [--dense 2] [--out results/bench_optimised.json]
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_refine import _pct, _scenarios  # noqa: E402

from lfgc_opt.reporting import write_json  # noqa: E402

TARGET_MEDIAN_MS = 50.0


class CpuTimed:
    """Wraps a controller; records the process CPU time of every step."""

    def __init__(self, inner):
        self.inner, self.cpu = inner, []
        self.name = inner.name
        self.cfg = inner.cfg

    def reset(self):
        self.inner.reset()

    def step(self, obs):
        c0 = time.process_time()
        out = self.inner.step(obs)
        self.cpu.append(time.process_time() - c0)
        return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--suites", default="lf,dense")
    ap.add_argument("--solver", default="ipopt")
    ap.add_argument("--policy", default="auto", choices=("auto", "learned", "exact"))
    ap.add_argument("--cases", default="abcd")
    ap.add_argument("--random", type=int, default=4)
    ap.add_argument("--dense", type=int, default=2)
    ap.add_argument("--data-dir", default=str(Path("/work/shared/data/us101-commonroad")))
    ap.add_argument("--max-replays", type=int, default=100)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--out", default="results/bench_optimised.json")
    args = ap.parse_args(argv)

    from lfgc_opt.config import LFGCConfig
    from lfgc_opt.controller import SampledLFGC
    from lfgc_opt.refine.optimised import OptimisedConfig, OptimisedLFGC
    from lfgc_opt.sim.simulator import run_episode

    ocfg = OptimisedConfig(solver=args.solver)
    cfg = LFGCConfig()
    load0 = os.getloadavg()
    steps, episodes = [], []
    for suite in [s.strip() for s in args.suites.split(",") if s.strip()]:
        items, desc = _scenarios(suite, args, cfg)
        print(f"suite {suite}: {len(items)} scenarios, policy: {desc}", flush=True)
        for sc, cfg_s, road, pol, wrap in items:
            row = {"suite": suite, "scenario": sc.name}
            for variant in ("sampled", "optimised"):
                inner = SampledLFGC(cfg_s, road, pol)
                if variant == "optimised":
                    inner = OptimisedLFGC(inner, ocfg)
                ctrl = CpuTimed(inner)
                res = run_episode(sc, ctrl if wrap is None else wrap(ctrl), cfg_s,
                                  keep_diagnostics=True)
                row[variant] = {"outcome": res.outcome, "merge_time": res.merge_time,
                                "merge_slot": res.merge_slot,
                                "step_ms_median": float(np.median(res.step_times) * 1e3)}
                if variant == "optimised":
                    row["fallbacks"] = inner.fallback_stats()
                    for d, cpu in zip(res.diagnostics, ctrl.cpu):
                        info = d.info.get("optimised", {})
                        steps.append({
                            "suite": suite, "scenario": sc.name, "time": float(d.time),
                            "step_ms": d.compute_time * 1e3, "cpu_ms": cpu * 1e3,
                            "sampled_ms": info.get("sampled_time", 0.0) * 1e3,
                            "n_solved": len(info.get("gaps", [])),
                            "fallback": bool(info.get("fallback")),
                            "reason": info.get("reason", ""),
                            "gap": info.get("gap"), "sampled_gap": info.get("sampled_gap"),
                            "other_gap": (not info.get("fallback")
                                          and info.get("gap") != info.get("sampled_gap")),
                        })
            episodes.append(row)
            print(f"  {sc.name:28s} sampled {row['sampled']['outcome']:13s} "
                  f"t={row['sampled']['merge_time']} slot {row['sampled']['merge_slot']} | "
                  f"optimised {row['optimised']['outcome']:13s} "
                  f"t={row['optimised']['merge_time']} slot {row['optimised']['merge_slot']} "
                  f"step p50 {row['optimised']['step_ms_median']:.1f} ms", flush=True)
    summary = {}
    for suite in sorted({s["suite"] for s in steps}):
        ss = [s for s in steps if s["suite"] == suite]
        eps = [e for e in episodes if e["suite"] == suite]
        reasons: dict = {}
        for s in ss:
            if s["fallback"]:
                reasons[s["reason"]] = reasons.get(s["reason"], 0) + 1
        summary[suite] = {
            "steps": len(ss), "step": _pct([s["step_ms"] for s in ss]),
            "cpu": _pct([s["cpu_ms"] for s in ss]),
            "sampled": _pct([s["sampled_ms"] for s in ss]),
            "solved_per_step_mean": float(np.mean([s["n_solved"] for s in ss])),
            "fallback_rate": float(np.mean([s["fallback"] for s in ss])),
            "fallback_reasons": dict(sorted(reasons.items())),
            "other_gap_steps": int(sum(s["other_gap"] for s in ss)),
            "success": {v: sum(e[v]["outcome"] == "success" for e in eps)
                        for v in ("sampled", "optimised")},
            "collision": {v: sum(e[v]["outcome"] == "collision" for e in eps)
                          for v in ("sampled", "optimised")},
            "episodes": len(eps),
        }
        r = summary[suite]
        print(f"{suite}: {r['steps']} steps, step p50 {r['step']['median_ms']:.1f} ms "
              f"(p90 {r['step']['p90_ms']:.1f}, CPU p50 {r['cpu']['median_ms']:.1f}; sampled "
              f"p50 {r['sampled']['median_ms']:.1f}), {r['solved_per_step_mean']:.2f} NLPs/step, "
              f"fallback {100 * r['fallback_rate']:.1f} % {r['fallback_reasons']}, other gap at "
              f"{r['other_gap_steps']} steps; success sampled/optimised "
              f"{r['success']['sampled']}/{r['success']['optimised']} of {r['episodes']}, "
              f"collisions {r['collision']['sampled']}/{r['collision']['optimised']}")
    print(f"load average {load0[0]:.2f} -> {os.getloadavg()[0]:.2f} on {os.cpu_count()} cores")
    out = {"benchmark": "optimised", "solver": args.solver, "summary": summary,
           "episodes": episodes, "steps": steps, "target_median_ms": TARGET_MEDIAN_MS,
           "loadavg": [load0, os.getloadavg()]}
    print(f"wrote {write_json(args.out, out)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
