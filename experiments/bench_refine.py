"""Benchmark of the CasADi trajectory refinement (lfgc_opt.refine.refiner), warm-started,
per solver.

Suites (``--suites``, default all three):

- ``lf``: the paper's four leader/follower cases (a)-(d) and ``--random`` seeded random
  merges (``lfgc_opt.sim.generator.comparison_scenarios``);
- ``us101``: every recorded US-101 merge of ``--data-dir`` (CommonRoad; 20-31
  environment vehicles per step), set up as in ``experiments/replay_us101.py``;
- ``dense``: ``--dense`` seeded dense scenarios (:func:`dense_scenarios`: 3 main lanes,
  2-3 game-driven vehicles and >= 20 environment vehicles).

In closed loop (the executed plan is the ``--execute`` solver's), at every control step
every solver of ``--solvers`` (names of ``lfgc_opt.refine.solvers``) refines the same sampled
plan from its own warm-start memory, ``--repeats`` times (median = the step's time;
single-shot times are kept too). Per step: ``solve`` (the nlpsol call), ``total``
(everything the refiner does: culling, bounds, warm start, solve, numpy verification,
plan conversion), ``sampled`` (the sampled controller's step) and ``step`` = sampled +
total, the refined controller's step; each also as process CPU time (``*_cpu``: less
sensitive to other jobs on a shared machine than the wall clock). Targets (issue 15):
refined step median <= 10 ms, p99 <= 30 ms for at least one solver on the US-101 and
dense suites.

Then (unless ``--no-closed-loop``) the refined controller itself, ``refined-<solver>``
of :func:`lfgc_opt.registry.make_controller`, runs every scenario of every suite once per
solver (one refinement per step, as in a campaign): ``closed_loop`` in the JSON, the
step time as the controller is used (wall clock and CPU time of the calling thread) and
the outcomes. That is the figure the targets are about; ``step`` above is the sum of
the parts measured with repeats (nine refinements between two sampled steps evict
the sampled step's caches, so it reads ~0.5-1 ms higher).

Prints a table per suite and solver and writes JSON (``--out``, default
``results/bench_refine.json``).

    python experiments/bench_refine.py [--suites lf,us101,dense] [--solvers ipopt,sqp,sqp-daqp]
        [--policy auto|learned|exact] [--random 4] [--dense 4] [--repeats 3] [--seed 1]
"""

from __future__ import annotations

import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

from lfgc_opt.reporting import write_json
from lfgc_opt.validation import (
    ArgumentParser,
    nonnegative_int,
    parse_cases,
    positive_int,
    run_cli,
    writable_file,
)

DEFAULT_SOLVERS = ("ipopt", "sqp", "sqp-daqp")
TARGET_STEP_MS = {"median": 10.0, "p99": 30.0}
REPO = Path(__file__).resolve().parents[1]


class ShadowBench:
    """Controller for ``run_episode``: sampled step, then every solver refines the same
    plan (repeated from the same warm-start memory); the ``execute`` solver's plan is run."""

    def __init__(self, cfg, road, policy, repeats: int, solvers, execute: str,
                 suite: str = "", scenario: str = ""):
        from lfgc_opt.controller import SampledLFGC
        from lfgc_opt.refine.refiner import TrajectoryRefiner
        from lfgc_opt.refine.solvers import solver_spec

        self.cfg, self.name = cfg, f"bench-{execute}"
        self.sampled = SampledLFGC(cfg, road, policy)
        self.refiners = {}
        for s in solvers:
            nlpsol, qpsol = solver_spec(s)
            self.refiners[s] = TrajectoryRefiner(cfg, road, solver=nlpsol, qpsol=qpsol or "qrqp")
        self.repeats, self.execute = repeats, execute
        self.records: list[dict] = []
        self.suite, self.scenario = suite, scenario

    def reset(self):
        self.sampled.reset()
        for r in self.refiners.values():
            r.reset()

    def step(self, obs):
        c0 = time.process_time()
        plan = self.sampled.step(obs)
        sampled_cpu_ms = (time.process_time() - c0) * 1e3
        sampled_ms = plan.diagnostics.compute_time * 1e3
        out = plan
        n_env = len(obs.environment)
        for s, ref in self.refiners.items():
            snap = ref.snapshot()
            solve, total, cpu, res = [], [], [], None
            for _ in range(self.repeats):
                ref.restore(snap)
                c0 = time.process_time()
                res = ref.refine(obs, plan)
                cpu.append(time.process_time() - c0)
                solve.append(res.solve_time)
                total.append(res.total_time)
            total_ms = float(np.median(total) * 1e3)
            cpu_ms = float(np.median(cpu) * 1e3)
            self.records.append({
                "suite": self.suite, "scenario": self.scenario, "time": float(obs.time),
                "solver": s, "solve_ms": float(np.median(solve) * 1e3), "total_ms": total_ms,
                "sampled_ms": sampled_ms, "step_ms": sampled_ms + total_ms,
                "total_cpu_ms": cpu_ms, "sampled_cpu_ms": sampled_cpu_ms,
                "step_cpu_ms": sampled_cpu_ms + cpu_ms,
                "solve_first_ms": float(solve[0] * 1e3), "total_first_ms": float(total[0] * 1e3),
                "iterations": int(res.iterations), "status": res.status,
                "fallback": bool(res.fallback), "reason": res.reason,
                "sampled_fallback": bool(plan.diagnostics.fallback),
                "warm_start": res.warm_start, "m": int(len(obs.interacting)),
                "n_environment": n_env,
            })
            if s == self.execute:
                out = res.plan
        return out


def dense_scenarios(n: int = 4, seed: int = 0, n_env: int = 24, duration: float = 20.0):
    """``n`` seeded dense forced merges: 3 main lanes, 2-3 game-driven vehicles in the
    target lane (gaps 14-30 m) and ``n_env`` >= 20 environment vehicles: constant-speed
    vehicles ahead of them in lane 1 and IDM vehicles behind them, and traffic in
    lanes 2 and 3 at 14-26 m spacing over about +-150 m around the ego."""
    from lfgc_opt.road import MergeRoad
    from lfgc_opt.sim.simulator import Scenario, VehicleSpec

    road = MergeRoad(n_main_lanes=3, accel_lane_end=300.0)
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        v0 = float(rng.uniform(20.0, 26.0))
        vehicles, vid = [], 1
        x = float(rng.uniform(-15.0, 15.0))
        front = x
        for j in range(int(rng.integers(2, 4))):
            if j:
                x -= 5.0 + float(rng.uniform(14.0, 30.0))
            vehicles.append(VehicleSpec(vid, x=round(x, 2), v=round(v0 + rng.uniform(-1, 1), 2),
                                        lane=1, driver=str(rng.choice(["leader", "follower"]))))
            vid += 1
        back = x
        env = []
        xa = front
        for _ in range(2):  # ahead in lane 1, constant speed (fastest first: no rear-end)
            xa += 5.0 + float(rng.uniform(20.0, 35.0))
            env.append(VehicleSpec(vid, x=round(xa, 2), v=round(v0 + 1.5, 2), lane=1,
                                   driver="constant", interacting=False))
            vid += 1
        xb = back
        for _ in range(2):  # behind in lane 1, IDM
            xb -= 5.0 + float(rng.uniform(20.0, 35.0))
            env.append(VehicleSpec(vid, x=round(xb, 2), v=round(v0, 2), lane=1, driver="idm",
                                   T=1.5, interacting=False))
            vid += 1
        lane = 2
        while len(env) < n_env:
            xs = -150.0 + float(rng.uniform(0.0, 10.0))
            while xs < 150.0 and len(env) < n_env:
                env.append(VehicleSpec(vid, x=round(xs, 2), v=round(v0 + 0.5 * lane, 2),
                                       lane=lane, driver="idm", T=1.2, interacting=False))
                vid += 1
                xs += 5.0 + float(rng.uniform(14.0, 26.0))
            lane = 3 if lane == 2 else 2
        out.append(Scenario(name=f"dense-{seed}-{i:02d}", ego_x=0.0,
                            ego_v=round(float(rng.uniform(20.0, 26.0)), 2),
                            vehicles=tuple(vehicles + env), road=road, duration=duration))
    return out


def _pct(values) -> dict:
    v = np.asarray(values, dtype=float)
    if v.size == 0:
        return {"n": 0}
    return {"n": int(v.size), "median_ms": float(np.median(v)),
            "p90_ms": float(np.percentile(v, 90)), "p99_ms": float(np.percentile(v, 99)),
            "mean_ms": float(np.mean(v)),
            "max_ms": float(np.max(v))}


def summarise(records, solvers) -> dict:
    out = {}
    for s in solvers:
        rs = [r for r in records if r["solver"] == s]
        if not rs:
            continue
        ok = [r for r in rs if not r["fallback"]]
        excl = [r for r in rs if not r["sampled_fallback"]]
        reasons: dict = {}
        for r in rs:
            if r["fallback"]:
                key = r["reason"].split(":")[0]
                if key in ("verify", "solver_status"):
                    key = ":".join(r["reason"].split(":")[:2]).split(" (")[0]
                reasons[key] = reasons.get(key, 0) + 1
        step = _pct([r["step_ms"] for r in rs])
        out[s] = {
            "steps": len(rs),
            "solve": _pct([r["solve_ms"] for r in rs]),
            "total": _pct([r["total_ms"] for r in rs]),
            "sampled": _pct([r["sampled_ms"] for r in rs]),
            "step": step,
            "total_cpu": _pct([r["total_cpu_ms"] for r in rs]),
            "sampled_cpu": _pct([r["sampled_cpu_ms"] for r in rs]),
            "step_cpu": _pct([r["step_cpu_ms"] for r in rs]),
            "solve_single_shot": _pct([r["solve_first_ms"] for r in rs]),
            "total_single_shot": _pct([r["total_first_ms"] for r in rs]),
            "iterations_median": float(np.median([r["iterations"] for r in rs])),
            "fallbacks": len(rs) - len(ok),
            "fallback_rate": (len(rs) - len(ok)) / len(rs),
            "fallback_rate_excl_sampled": (sum(r["fallback"] for r in excl) / len(excl)
                                           if excl else None),
            "fallback_reasons": dict(sorted(reasons.items())),
            "warm_start_shifted": sum(r["warm_start"] == "shifted" for r in rs),
            "n_environment_max": max(r["n_environment"] for r in rs),
            "target_met_step": bool(step["median_ms"] <= TARGET_STEP_MS["median"]
                                    and step["p99_ms"] <= TARGET_STEP_MS["p99"]),
        }
    return out


def _scenarios(suite: str, args, cfg):
    """[(scenario, cfg, road, policy, wrapper or None)] of a suite."""
    from lfgc_opt.refine.variants import default_policy
    from lfgc_opt.sim.generator import comparison_scenarios
    from lfgc_opt.sim.scenarios import LF_ROAD, leader_follower_scenario

    if suite == "lf":
        policy, desc = default_policy(cfg, LF_ROAD, args.policy)
        scs = [leader_follower_scenario(c) for c in args.cases]
        scs += comparison_scenarios(args.random, seed=args.seed, road=LF_ROAD)
        return [(sc, cfg, sc.road, policy, None) for sc in scs], desc
    if suite == "dense":
        scs = dense_scenarios(args.dense, seed=args.seed)
        policy, desc = default_policy(cfg, scs[0].road, args.policy) if scs else (None, "")
        return [(sc, cfg, sc.road, policy, None) for sc in scs], desc
    if suite == "us101":
        from lfgc_opt.experiments.replay_experiment import (
            load_replays,
            replay_policy,
            replay_setup,
        )

        reps, errors = load_replays(args.data_dir)
        if errors:
            print(f"  us101: load errors {errors}")
        out, desc = [], ""
        for rs in reps[: args.max_replays]:
            setup = replay_setup(rs, cfg)
            road = setup.scenario.road
            pol, desc = replay_policy(args.policy, cfg, setup.cfg, road)
            # a mid-lane-change start is in the scenario (Scenario.ego_lc_elapsed)
            out.append((setup.scenario, setup.cfg, road, pol, None))
        return out, desc
    raise SystemExit(f"unknown suite {suite!r}; expected lf, us101, dense")


class _Timed:
    """Wraps a controller for ``run_episode``: wall clock and CPU time of each step."""

    def __init__(self, controller):
        self._inner, self.wall, self.cpu = controller, [], []

    def __getattr__(self, name):
        return getattr(self._inner, name)

    def step(self, obs):
        c0, t0 = time.thread_time(), time.perf_counter()
        try:
            return self._inner.step(obs)
        finally:
            self.wall.append((time.perf_counter() - t0) * 1e3)
            self.cpu.append((time.thread_time() - c0) * 1e3)


def closed_loop(args, cfg, solvers) -> dict:
    """The refined controller ``refined-<solver>`` on every scenario of every suite: its
    step time as used (one refinement per step) and the outcomes. Prints a table."""
    from lfgc_opt.registry import REFINED_SOLVERS, make_controller
    from lfgc_opt.sim.simulator import run_episode

    names = {v: k for k, v in REFINED_SOLVERS.items()}
    out: dict = {}
    print("\nclosed loop: the refined controller, one refinement per step")
    print(f"{'suite':6s} {'controller':18s} {'steps':>5s} {'step p50':>8s} {'p99':>7s} "
          f"{'cpu p50':>8s} {'p99':>7s}  success  target (median <= "
          f"{TARGET_STEP_MS['median']:g}, p99 <= {TARGET_STEP_MS['p99']:g} ms)")
    for suite in [x.strip() for x in args.suites.split(",") if x.strip()]:
        items, _ = _scenarios(suite, args, cfg)
        for s in solvers:
            if s not in names:
                continue
            wall, cpu, outcomes = [], [], []
            for sc, cfg_s, road, pol, _wrap in items:
                ctrl = _Timed(make_controller(names[s], cfg_s, road, pol))
                outcomes.append(run_episode(sc, ctrl, cfg_s).outcome)
                wall += ctrl.wall
                cpu += ctrl.cpu
            st, sc_ = _pct(wall), _pct(cpu)
            met = bool(st["median_ms"] <= TARGET_STEP_MS["median"]
                       and st["p99_ms"] <= TARGET_STEP_MS["p99"])
            out.setdefault(suite, {})[s] = {
                "controller": names[s], "step": st, "step_cpu": sc_,
                "success": sum(o == "success" for o in outcomes), "episodes": len(outcomes),
                "outcomes": outcomes, "target_met_step": met}
            print(f"{suite:6s} {names[s]:18s} {st['n']:5d} {st['median_ms']:8.2f} "
                  f"{st['p99_ms']:7.1f} {sc_['median_ms']:8.2f} {sc_['p99_ms']:7.1f}  "
                  f"{out[suite][s]['success']:3d}/{len(outcomes):<3d}  "
                  f"{'met' if met else 'NOT met'}", flush=True)
    return out


def main(argv=None) -> int:
    """Errors are one line ``error: ...`` (exit status 2); ``--debug`` or ``LFGC_DEBUG=1``
    shows the traceback."""
    return run_cli(_main, argv)


def _main(argv) -> int:
    ap = ArgumentParser(prog="bench_refine.py", description=__doc__.splitlines()[0])
    ap.add_argument("--suites", default="lf,us101,dense")
    ap.add_argument("--solvers", default=",".join(DEFAULT_SOLVERS))
    ap.add_argument("--policy", default="auto", choices=("auto", "learned", "exact"))
    ap.add_argument("--cases", default="abcd", help="LF cases to run (default abcd)")
    ap.add_argument("--random", type=nonnegative_int, default=4,
                    help="random LF scenarios (default 4)")
    ap.add_argument("--dense", type=nonnegative_int, default=4, help="dense scenarios (default 4)")
    ap.add_argument("--data-dir", default=os.environ.get(
        "LFGC_US101_DIR", str((REPO / ".." / "shared" / "data" / "us101-commonroad").resolve())))
    ap.add_argument("--max-replays", type=positive_int, default=100)
    ap.add_argument("--seed", type=nonnegative_int, default=1)
    ap.add_argument("--repeats", type=positive_int, default=3)
    ap.add_argument("--execute", default=None, help="solver whose plan is executed "
                    "(default: the first of --solvers)")
    ap.add_argument("--no-closed-loop", dest="closed_loop", action="store_false",
                    help="skip the closed-loop runs of the refined controllers")
    ap.add_argument("--out", default="results/bench_refine.json")
    ap.add_argument("--debug", action="store_true", help="show tracebacks of errors")
    args = ap.parse_args(argv)
    from lfgc_opt.sim.scenarios import LF_CASES

    args.cases = parse_cases(args.cases, LF_CASES)
    writable_file("--out", args.out)

    from lfgc_opt.config import LFGCConfig
    from lfgc_opt.refine.solvers import solver_spec
    from lfgc_opt.sim.simulator import run_episode

    solvers = [s.strip() for s in args.solvers.split(",") if s.strip()]
    for s in solvers:
        solver_spec(s)
    execute = args.execute or solvers[0]
    cfg = LFGCConfig()
    load0 = os.getloadavg()
    t0 = time.perf_counter()
    records, outcomes, policies = [], {}, {}
    for suite in [s.strip() for s in args.suites.split(",") if s.strip()]:
        items, desc = _scenarios(suite, args, cfg)
        policies[suite] = desc
        print(f"suite {suite}: {len(items)} scenarios, policy: {desc}", flush=True)
        for sc, cfg_s, road, pol, wrap in items:
            bench = ShadowBench(cfg_s, road, pol, args.repeats, solvers, execute, suite, sc.name)
            ctrl = bench if wrap is None else wrap(bench)
            res = run_episode(sc, ctrl, cfg_s)
            outcomes[f"{suite}/{sc.name}"] = res.outcome
            records += bench.records
            n = len(bench.records) // len(solvers)
            print(f"  {sc.name:28s} {res.outcome:14s} {n:3d} steps", flush=True)
    wall = time.perf_counter() - t0
    summ = {suite: summarise([r for r in records if r["suite"] == suite], solvers)
            for suite in policies}

    print()
    head = (f"{'suite':6s} {'solver':9s} {'steps':>5s} {'solve p50':>9s} {'p99':>7s} "
            f"{'total p50':>9s} {'sampled p50':>11s} {'step p50':>8s} {'step p99':>8s} "
            f"{'cpu step p50':>12s} {'p99':>7s} {'iters':>5s} {'fallb':>5s}  reasons")
    print(head)
    for suite, per in summ.items():
        for s, r in per.items():
            print(f"{suite:6s} {s:9s} {r['steps']:5d} {r['solve']['median_ms']:9.2f} "
                  f"{r['solve']['p99_ms']:7.2f} {r['total']['median_ms']:9.2f} "
                  f"{r['sampled']['median_ms']:11.2f} {r['step']['median_ms']:8.2f} "
                  f"{r['step']['p99_ms']:8.2f} {r['step_cpu']['median_ms']:12.2f} "
                  f"{r['step_cpu']['p99_ms']:7.2f} {r['iterations_median']:5.1f} "
                  f"{100 * r['fallback_rate']:4.1f}%  {r['fallback_reasons']}")
    print("times in ms, median of", args.repeats, "repeats per step; load average",
          f"{load0[0]:.2f} -> {os.getloadavg()[0]:.2f} on {os.cpu_count()} cores")

    closed = {}
    if args.closed_loop:
        closed = closed_loop(args, cfg, solvers)
    out = {
        "benchmark": "refine", "policy": policies, "repeats": args.repeats,
        "closed_loop": closed,
        "solvers": solvers, "executed_solver": execute, "scenarios": outcomes,
        "summary": summ, "targets": TARGET_STEP_MS, "records": records, "wall_time_s": wall,
        "machine": {"platform": platform.platform(), "python": sys.version.split()[0],
                    "cpus": os.cpu_count(), "loadavg_start": load0,
                    "loadavg_end": os.getloadavg()},
    }
    try:
        import casadi

        out["machine"]["casadi"] = casadi.__version__
    except ImportError:  # pragma: no cover
        pass
    print(f"wrote {write_json(args.out, out)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
