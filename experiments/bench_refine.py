"""Benchmark of the CasADi trajectory refinement (lfgc_opt.refine), warm-started.

Runs closed-loop episodes -- the paper's four leader/follower cases (a)-(d) and a few
seeded random merges (``lfgc_opt.variants.random_scenarios``) -- in which the executed
plan is the IPOPT-refined one, and at every control step refines the same sampled plan
with BOTH solvers (IPOPT and sqpmethod/qrqp), each with its own warm-start memory (its
previous solution shifted). Every refinement is repeated ``--repeats`` times from the
same warm-start memory and the median of the repeats is the step's time (the machine is
shared; single-shot times are reported too).

Two times per step: ``solve`` (the nlpsol call alone) and ``total`` (everything the
refiner does per step: parameters and bounds from the predictions, warm-start
selection, the solve, the numpy verification and the plan conversion).
Targets on this machine: median <= 10 ms (ipopt) and <= 3 ms (sqpmethod/qrqp).

Prints a table and writes JSON (``--out``, default ``results/bench_refine.json``).

    python experiments/bench_refine.py [--policy auto|learned|exact] [--random 4]
                                       [--repeats 5] [--seed 1] [--out PATH]
"""

from __future__ import annotations

import json
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

from lfgc_opt.validation import (
    ArgumentParser,
    nonnegative_int,
    parse_cases,
    positive_int,
    run_cli,
    writable_file,
)

SOLVERS = ("ipopt", "sqpmethod")
TARGET_MS = {"ipopt": 10.0, "sqpmethod": 3.0}


class ShadowBench:
    """Controller for ``run_episode``: sampled step, then every solver refines the same
    plan (repeated from the same warm-start memory); the ``execute`` solver's plan is run."""

    def __init__(self, cfg, road, policy, repeats: int, execute: str = "ipopt"):
        from lfgc_opt.controller import SampledLFGC
        from lfgc_opt.refine import TrajectoryRefiner

        self.cfg, self.name = cfg, f"bench-{execute}"
        self.sampled = SampledLFGC(cfg, road, policy)
        self.refiners = {s: TrajectoryRefiner(cfg, road, solver=s) for s in SOLVERS}
        self.repeats, self.execute = repeats, execute
        self.records: list[dict] = []
        self.scenario = ""

    def reset(self):
        self.sampled.reset()
        for r in self.refiners.values():
            r.reset()

    def step(self, obs):
        plan = self.sampled.step(obs)
        out = plan
        for s, ref in self.refiners.items():
            snap = ref.snapshot()
            solve, total, res = [], [], None
            for _ in range(self.repeats):
                ref.restore(snap)
                res = ref.refine(obs, plan)
                solve.append(res.solve_time)
                total.append(res.total_time)
            self.records.append({
                "scenario": self.scenario, "time": float(obs.time), "solver": s,
                "solve_ms": float(np.median(solve) * 1e3),
                "total_ms": float(np.median(total) * 1e3),
                "solve_first_ms": float(solve[0] * 1e3), "total_first_ms": float(total[0] * 1e3),
                "iterations": int(res.iterations), "status": res.status,
                "fallback": bool(res.fallback), "reason": res.reason,
                "warm_start": res.warm_start, "m": int(len(obs.interacting)),
            })
            if s == self.execute:
                out = res.plan
        return out


def _pct(values) -> dict:
    v = np.asarray(values, dtype=float)
    if v.size == 0:
        return {"n": 0}
    return {"n": int(v.size), "median_ms": float(np.median(v)),
            "p90_ms": float(np.percentile(v, 90)), "mean_ms": float(np.mean(v)),
            "max_ms": float(np.max(v))}


def summarise(records) -> dict:
    out = {}
    for s in SOLVERS:
        rs = [r for r in records if r["solver"] == s]
        ok = [r for r in rs if not r["fallback"]]
        out[s] = {
            "steps": len(rs),
            "solve": _pct([r["solve_ms"] for r in rs]),
            "total": _pct([r["total_ms"] for r in rs]),
            "solve_single_shot": _pct([r["solve_first_ms"] for r in rs]),
            "total_single_shot": _pct([r["total_first_ms"] for r in rs]),
            "iterations_median": float(np.median([r["iterations"] for r in rs])) if rs else None,
            "fallbacks": len(rs) - len(ok),
            "fallback_reasons": sorted({r["reason"] for r in rs if r["fallback"]}),
            "warm_start_shifted": sum(r["warm_start"] == "shifted" for r in rs),
            "target_median_ms": TARGET_MS[s],
        }
        med = out[s]["total"].get("median_ms", np.inf)
        out[s]["target_met_total"] = bool(med <= TARGET_MS[s])
        out[s]["target_met_solve"] = bool(out[s]["solve"].get("median_ms", np.inf)
                                          <= TARGET_MS[s])
    return out


def main(argv=None) -> int:
    """Errors are one line ``error: ...`` (exit status 2); ``--debug`` or ``LFGC_DEBUG=1``
    shows the traceback."""
    return run_cli(_main, argv)


def _main(argv) -> int:
    ap = ArgumentParser(prog="bench_refine.py", description=__doc__.splitlines()[0])
    ap.add_argument("--policy", default="auto", choices=("auto", "learned", "exact"))
    ap.add_argument("--cases", default="abcd", help="LF cases to run (default abcd)")
    ap.add_argument("--random", type=nonnegative_int, default=4,
                    help="random scenarios (default 4)")
    ap.add_argument("--seed", type=nonnegative_int, default=1)
    ap.add_argument("--repeats", type=positive_int, default=5)
    ap.add_argument("--execute", default="ipopt", choices=SOLVERS)
    ap.add_argument("--out", default="results/bench_refine.json")
    ap.add_argument("--debug", action="store_true", help="show tracebacks of errors")
    args = ap.parse_args(argv)
    from lfgc_opt.scenarios import LF_CASES

    args.cases = parse_cases(args.cases, LF_CASES)
    writable_file("--out", args.out)

    from lfgc_opt.config import LFGCConfig
    from lfgc_opt.scenarios import LF_ROAD, leader_follower_scenario
    from lfgc_opt.simulator import run_episode
    from lfgc_opt.variants import default_policy, random_scenarios

    cfg = LFGCConfig()
    policy, policy_desc = default_policy(cfg, LF_ROAD, args.policy)
    print(f"policy: {policy_desc}")
    scenarios = [leader_follower_scenario(c) for c in args.cases]
    scenarios += random_scenarios(args.random, seed=args.seed, road=LF_ROAD)
    bench = ShadowBench(cfg, LF_ROAD, policy, args.repeats, args.execute)
    load0 = os.getloadavg()
    t0 = time.perf_counter()
    outcomes = {}
    for sc in scenarios:
        bench.scenario = sc.name
        res = run_episode(sc, bench)
        outcomes[sc.name] = res.outcome
        n = sum(r["scenario"] == sc.name for r in bench.records) // len(SOLVERS)
        print(f"  {sc.name:12s} {res.outcome:14s} {n:3d} steps", flush=True)
    wall = time.perf_counter() - t0
    summ = summarise(bench.records)

    print()
    print(f"{'solver':22s} {'steps':>5s} {'solve med':>10s} {'solve p90':>10s} "
          f"{'total med':>10s} {'total p90':>10s} {'iters':>6s} {'fallb':>6s} {'target':>8s}")
    for s in SOLVERS:
        r = summ[s]
        name = "ipopt" if s == "ipopt" else "sqpmethod/qrqp"
        print(f"{name:22s} {r['steps']:5d} {r['solve']['median_ms']:10.2f} "
              f"{r['solve']['p90_ms']:10.2f} {r['total']['median_ms']:10.2f} "
              f"{r['total']['p90_ms']:10.2f} {r['iterations_median']:6.1f} "
              f"{r['fallbacks']:6d} {'<= ' + format(TARGET_MS[s], 'g') + ' ms':>8s}  "
              f"{'met' if r['target_met_total'] else 'MISSED'} (total), "
              f"{'met' if r['target_met_solve'] else 'MISSED'} (solve)")
    print("times in ms, median of", args.repeats, "repeats per step; load average",
          f"{load0[0]:.2f} -> {os.getloadavg()[0]:.2f} on {os.cpu_count()} cores")

    out = {
        "benchmark": "refine",
        "policy": policy_desc,
        "repeats": args.repeats,
        "executed_solver": args.execute,
        "scenarios": outcomes,
        "summary": summ,
        "records": bench.records,
        "wall_time_s": wall,
        "machine": {"platform": platform.platform(), "python": sys.version.split()[0],
                    "cpus": os.cpu_count(), "loadavg_start": load0,
                    "loadavg_end": os.getloadavg()},
    }
    try:
        import casadi

        out["machine"]["casadi"] = casadi.__version__
    except ImportError:  # pragma: no cover
        pass
    path = Path(args.out)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(out, indent=2, default=float))
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
