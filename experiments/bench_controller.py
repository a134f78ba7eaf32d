"""Benchmark of the sampled LFGC control step with the learned policy networks.

Measures, in one run:

1. the whole controller step (``SampledLFGC.step``) with the learned policy and m = 3
   interacting vehicles over >= 200 steps: the steps of the four paper cases (a)-(d),
   closed-loop steps of randomised 3-vehicle merges and randomised observations;
   median and p90 in ms (numpy backend, the default, and the torch backend), wall
   time and CPU time of the calling thread (the figure to compare on a shared machine);
2. the step time for m = 1..8 interacting vehicles (randomised observations);
3. the exact-game predictor (``ExactGamePolicy``) on a subset of the same m = 3
   observations, and the ratio exact / learned;
4. for reference, the policy calls alone (both backends) and the controller step with a
   free constant-speed predictor (the controller's own cost, the floor for any policy);
5. with ``--breakdown``: where the time of a step goes (:func:`step_breakdown`), the
   exclusive CPU time of each part per step on the random m = 3 observations.

Prints a table and writes JSON (``--out``, default ``results/bench_controller.json``).

    python experiments/bench_controller.py [--steps 240] [--exact-steps 20] [--breakdown]
                                           [--out PATH]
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
    positive_int,
    run_cli,
    writable_file,
)


def _pct(ts) -> dict:
    ts = np.asarray(ts) * 1e3
    return {"n": int(len(ts)), "median_ms": float(np.median(ts)),
            "p90_ms": float(np.percentile(ts, 90)), "mean_ms": float(np.mean(ts)),
            "max_ms": float(np.max(ts))}


def random_observations(n: int, m: int, rng, cfg, road):
    """``n`` observations: the ego in a random lateral phase and distance to the lane end,
    ``m`` interacting vehicles in the target lane (>= 10 m apart) around it."""
    from lfgc_opt.controller import Observation
    from lfgc_opt.learning.training import sample_scenario_states

    ego = sample_scenario_states(n, rng, cfg, road)[:, :8]
    lo, hi = cfg.library.highway_v_limits
    out = []
    for i in range(n):
        span = max(100.0, 12.0 * m)
        offs = np.sort(rng.choice(np.arange(-span * 0.6, span * 0.4, 10.0), m, replace=False))
        offs = offs[::-1] + rng.uniform(-2.0, 2.0, m)
        v = np.clip(ego[i, 2] + rng.normal(0.0, 2.0, m), lo, hi)
        inter = np.column_stack([ego[i, 0] + offs, np.full(m, road.lane_center(1)), v])
        out.append(Observation(time=0.0, ego=ego[i], interacting=inter,
                               interacting_ids=tuple(range(1, m + 1))))
    return out


def _forget_predictions() -> None:
    """Empty the controller's prediction memo (:func:`lfgc_opt.controller._prediction_memo`)
    so that a timed step never re-uses an answer of the warm-up; a no-op for versions
    without one (the benchmark also runs on older commits for before/after figures)."""
    from lfgc_opt import controller

    memo = getattr(controller, "_PREDICTION_MEMO", None)
    if memo is not None:
        memo.clear()


class _CPUTimed:
    """Wraps a controller: records the CPU time of the calling thread of each ``step``
    (the simulator records wall time; on a shared machine that also counts the time
    spent waiting for a core)."""

    def __init__(self, controller, cpu: list):
        self._inner, self._cpu = controller, cpu

    def __getattr__(self, name):
        return getattr(self._inner, name)

    def step(self, obs):
        c0 = time.thread_time()
        try:
            return self._inner.step(obs)
        finally:
            self._cpu.append(time.thread_time() - c0)


def time_steps(controller, observations, warmup: int = 3, cpu: list | None = None):
    """Wall time of ``controller.step`` for each observation (fresh beliefs each time);
    the CPU time of the calling thread of each step is appended to ``cpu`` if given (on
    a shared machine the wall clock also counts the time spent waiting for a core)."""
    for obs in observations[:warmup]:
        controller.reset()
        controller.step(obs)
    _forget_predictions()
    ts = []
    for obs in observations:
        controller.reset()
        c0, t0 = time.thread_time(), time.perf_counter()
        controller.step(obs)
        ts.append(time.perf_counter() - t0)
        if cpu is not None:
            cpu.append(time.thread_time() - c0)
    return ts


#: Parts of a controller step for ``--breakdown``: (label, module, owner, attribute). The
#: time of a part excludes the parts it calls (a stack of timers).
BREAKDOWN_PARTS = (
    ("library build (fine grid)", "controller", None, "build_ego_library"),
    ("library heading / speed", "trajectories", "EgoLibrary", "precompute"),
    ("scoring: road, stop rule, reward", "controller", "SampledLFGC", "score_candidates"),
    ("predictions: bookkeeping", "controller", "SampledLFGC", "predict_interacting"),
    ("predictions: history classes", "controller", None, "_history_classes"),
    ("policy: network", "learned", "_NumpyMLP", "argmax"),
    ("policy: features", "learned", "LearnedPolicy", "_features"),
    ("policy: domain check", "learned", "LearnedPolicy", "_outside"),
    ("policy: domain check", "learned", "LearnedPolicy", "in_domain"),  # older versions
    ("policy: exact-game rows", "learned", "LearnedPolicy", "_exact_choice"),
    ("policy: checks, batching", "learned", "LearnedPolicy", "first_controls"),
    ("policy: checks, batching", "learned", "LearnedPolicy", "first_controls_stacked"),
    ("policy: checks, batching", "learned", "LearnedPolicy", "_stacked_controls"),
    ("predictions: memo", "controller", None, "_prediction_memo"),
    ("safety: fine-grid positions", "controller", None, "fine_positions"),
    ("safety: interacting vehicles", "controller", "SampledLFGC", "_interacting_safety"),
    ("safety: environment vehicles", "controller", "SampledLFGC", "_environment_safety"),
    ("emergency library", "controller", "SampledLFGC", "_emergency_library"),
    ("rest of the step", "controller", "SampledLFGC", "step"),
)


def step_breakdown(controller, observations, clock=time.thread_time) -> dict:
    """Exclusive time of each :data:`BREAKDOWN_PARTS` part per step (``{label: stats}``
    in ms, plus ``"total"``), by wrapping the parts with timers for the duration of the
    call. CPU time of the calling thread by default: on a shared machine it leaves out
    the time the process waits for a core (wall-clock medians move with the load)."""
    import importlib

    acc: dict = {}
    stack: list = []
    patched = []

    def timed(fn, label):
        def wrapper(*a, **k):
            stack.append(0.0)
            t0 = clock()
            try:
                return fn(*a, **k)
            finally:
                dt = clock() - t0
                inner = stack.pop()
                acc[label] = acc.get(label, 0.0) + dt - inner
                if stack:
                    stack[-1] += dt
        return wrapper

    for label, mod, owner, attr in BREAKDOWN_PARTS:
        target = importlib.import_module(f"lfgc_opt.{mod}")
        target = getattr(target, owner) if owner else target
        fn = target.__dict__.get(attr) if owner else getattr(target, attr, None)
        if fn is None:
            continue
        patched.append((target, attr, fn))
        setattr(target, attr, timed(fn, label))
    per_step = []
    _forget_predictions()
    try:
        for obs in observations:
            controller.reset()
            acc.clear()
            controller.step(obs)
            per_step.append(dict(acc))
    finally:
        for target, attr, fn in reversed(patched):
            setattr(target, attr, fn)
    out = {}
    for label in dict.fromkeys(label for label, *_ in BREAKDOWN_PARTS):
        v = [d.get(label, 0.0) for d in per_step]
        out[label] = {"median_ms": float(np.median(v) * 1e3), "mean_ms": float(np.mean(v) * 1e3)}
    tot = [sum(d.values()) for d in per_step]
    out["total"] = {"median_ms": float(np.median(tot) * 1e3), "mean_ms": float(np.mean(tot) * 1e3)}
    return out


def main(argv=None) -> int:
    """Errors are one line ``error: ...`` (exit status 2); ``--debug`` or ``LFGC_DEBUG=1``
    shows the traceback."""
    return run_cli(_main, argv)


def _main(argv) -> int:
    p = ArgumentParser(prog="bench_controller.py", description=__doc__.splitlines()[0])
    p.add_argument("--steps", type=positive_int, default=240,
                   help="randomised m=3 observations (in addition to the episode steps)")
    p.add_argument("--episodes", type=positive_int, default=12,
                   help="randomised closed-loop 3-vehicle merges")
    p.add_argument("--per-m", type=positive_int, default=60,
                   help="observations per m in the m=1..8 sweep")
    p.add_argument("--exact-steps", type=positive_int, default=20,
                   help="m=3 observations for the exact-game predictor")
    p.add_argument("--seed", type=nonnegative_int, default=0)
    p.add_argument("--breakdown", action="store_true",
                   help="also report the CPU time per part of a step (m = 3, random "
                        "observations)")
    p.add_argument("--out", type=Path, default=Path("results/bench_controller.json"))
    p.add_argument("--debug", action="store_true", help="show tracebacks of errors")
    args = p.parse_args(argv)
    writable_file("--out", args.out)

    import torch

    torch.set_num_threads(1)
    from lfgc_opt.config import LFGCConfig
    from lfgc_opt.controller import SampledLFGC
    from lfgc_opt.learning.learned import LearnedPolicy
    from lfgc_opt.policies import ExactGamePolicy, Policy
    from lfgc_opt.sim.generator import dagger_scenario
    from lfgc_opt.sim.scenarios import LF_CASES, LF_ROAD, leader_follower_scenario
    from lfgc_opt.sim.simulator import run_episode

    cfg, road = LFGCConfig(), LF_ROAD
    rng = np.random.default_rng(args.seed)
    learned = {b: LearnedPolicy.from_package(cfg, road, backend=b) for b in ("numpy", "torch")}
    ctrl = {b: SampledLFGC(cfg, road, pol) for b, pol in learned.items()}
    report: dict = {"environment": {"python": platform.python_version(),
                                    "torch": torch.__version__, "numpy": np.__version__,
                                    "cpus": os.cpu_count(), "machine": platform.machine(),
                                    "load_average": list(os.getloadavg())}}

    # 1. m = 3: the paper cases, randomised merges, randomised observations.
    case_times, cases = [], {}
    ep_cpu: list = []  # CPU time of every episode step (paper cases, random merges)
    timed = _CPUTimed(ctrl["numpy"], ep_cpu)
    for case in "abcd":
        res = run_episode(leader_follower_scenario(case), timed, cfg=cfg)
        case_times.extend(res.step_times)
        cases[case] = {"outcome": res.outcome, "merge_slot": res.merge_slot,
                       "expected_slot": LF_CASES[case][1], "steps": len(res.step_times)}
    ep_times = []
    for i in range(args.episodes):
        sc = dagger_scenario(rng, cfg, road, name=f"bench-{i}")
        while len(sc.vehicles) != 3:
            sc = dagger_scenario(rng, cfg, road, name=f"bench-{i}")
        ep_times.extend(run_episode(sc, timed, cfg=cfg).step_times)
    obs3 = random_observations(args.steps, 3, rng, cfg, road)
    rand_cpu: dict = {b: [] for b in ctrl}
    rand_times = {b: time_steps(c, obs3, cpu=rand_cpu[b]) for b, c in ctrl.items()}
    all3 = list(case_times) + list(ep_times) + list(rand_times["numpy"])
    report["m3"] = {
        "all": _pct(all3),
        "all_cpu": _pct(list(ep_cpu) + list(rand_cpu["numpy"])),
        "paper_cases": _pct(case_times),
        "random_merges": _pct(ep_times),
        "random_observations_numpy": _pct(rand_times["numpy"]),
        "random_observations_torch": _pct(rand_times["torch"]),
        "random_observations_numpy_cpu": _pct(rand_cpu["numpy"]),
        "cases": cases,
    }

    # Policy-only cost per step (one both-role call per predicted step) for both backends.
    pol_only = {}
    for b, pol in learned.items():
        c = SampledLFGC(cfg, road, pol)
        ts = []
        _forget_predictions()
        for obs in obs3[:60]:
            c.reset()
            acc = [0.0]

            def timer(inner, _acc=acc):
                def timed(*args):
                    t0 = time.perf_counter()
                    out = inner(*args)
                    _acc[0] += time.perf_counter() - t0
                    return out
                return timed

            # the controller's batched call (first_controls_stacked) where the policy has
            # one, else first_controls
            names = [n for n in ("first_controls", "first_controls_stacked")
                     if hasattr(pol, n)]
            for n in names:
                setattr(pol, n, timer(getattr(pol, n)))
            try:
                c.step(obs)
            finally:
                for n in names:
                    delattr(pol, n)
            ts.append(acc[0])
        pol_only[b] = _pct(ts)
    report["policy_only_m3"] = pol_only

    # The controller's own cost: the same step with a free constant-speed predictor.
    class _ConstantSpeed(Policy):
        name = "constant"

        def choose(self, pair_states, role):
            return np.full(len(pair_states), self._keep)

        def first_control(self, pair_states, role):
            return np.zeros(len(pair_states))

    free = _ConstantSpeed(cfg, road)
    free._keep = int(np.flatnonzero((free.profiles == 0).all(axis=1))[0])
    report["controller_without_policy_m3"] = _pct(
        time_steps(SampledLFGC(cfg, road, free), obs3))

    # 2. m = 1..8.
    sweep = {}
    for m in range(1, 9):
        obs = random_observations(args.per_m, m, rng, cfg, road)
        sweep[m] = _pct(time_steps(ctrl["numpy"], obs))
    report["by_m"] = sweep

    # 3. The exact-game predictor on the first observations of the same m=3 set.
    exact_ctrl = SampledLFGC(cfg, road, ExactGamePolicy(cfg, road))
    sub = obs3[:args.exact_steps]
    exact = _pct(time_steps(exact_ctrl, sub, warmup=1))
    learned_sub = _pct(rand_times["numpy"][:args.exact_steps])
    report["exact_m3"] = exact
    report["learned_m3_same_observations"] = learned_sub
    report["speedup_exact_over_learned_median"] = exact["median_ms"] / learned_sub["median_ms"]
    report["targets"] = {"median_ms": 5.0, "p90_ms": 10.0,
                         "met": bool(report["m3"]["all"]["median_ms"] <= 5.0
                                     and report["m3"]["all"]["p90_ms"] <= 10.0),
                         "met_cpu": bool(report["m3"]["all_cpu"]["median_ms"] <= 5.0
                                         and report["m3"]["all_cpu"]["p90_ms"] <= 10.0),
                         "goal_median_ms": 2.5,
                         "goal_met_cpu": bool(report["m3"]["all_cpu"]["median_ms"] <= 2.5)}

    # Table.
    a = report["m3"]
    print("SampledLFGC step with the learned policy (m = 3)")
    print(f"{'set':32s} {'n':>5s} {'median ms':>10s} {'p90 ms':>8s}")
    for key, label in (("all", "all m=3 steps"), ("all_cpu", "all m=3 steps, CPU time"),
                       ("paper_cases", "paper cases a-d"),
                       ("random_merges", "random merges"),
                       ("random_observations_numpy", "random observations (numpy)"),
                       ("random_observations_torch", "random observations (torch)"),
                       ("random_observations_numpy_cpu", "random observations, CPU time")):
        v = a[key]
        print(f"{label:32s} {v['n']:5d} {v['median_ms']:10.2f} {v['p90_ms']:8.2f}")
    for b, v in pol_only.items():
        print(f"{'policy calls only (' + b + ')':32s} {v['n']:5d} {v['median_ms']:10.2f} "
              f"{v['p90_ms']:8.2f}")
    v = report["controller_without_policy_m3"]
    print(f"{'controller with a free predictor':32s} {v['n']:5d} {v['median_ms']:10.2f} "
          f"{v['p90_ms']:8.2f}")
    tg = report["targets"]
    print(f"target median <= 5 ms, p90 <= 10 ms: wall {'met' if tg['met'] else 'NOT met'}, "
          f"CPU time {'met' if tg['met_cpu'] else 'NOT met'}; goal median <= 2.5 ms (CPU "
          f"time): {'met' if tg['goal_met_cpu'] else 'NOT met'}")
    print()
    print(f"{'m':>3s} {'median ms':>10s} {'p90 ms':>8s}")
    for m, v in sweep.items():
        print(f"{m:3d} {v['median_ms']:10.2f} {v['p90_ms']:8.2f}")
    print()
    ratio = report["speedup_exact_over_learned_median"]
    print(f"exact game, m = 3 ({exact['n']} steps): median {exact['median_ms']:.1f} ms, "
          f"p90 {exact['p90_ms']:.1f} ms; learned on the same observations: median "
          f"{learned_sub['median_ms']:.2f} ms -> ratio {ratio:.0f}x")
    print("paper cases with the learned policy: " + ", ".join(
        f"{k}: {v['outcome']} slot {v['merge_slot']} (expected {v['expected_slot']})"
        for k, v in cases.items()))

    if args.breakdown:
        bd = step_breakdown(ctrl["numpy"], obs3)
        report["breakdown_m3_cpu"] = bd
        print()
        print(f"CPU time per part of a step (m = 3, {len(obs3)} random observations; "
              f"exclusive, ms)")
        print(f"{'part':34s} {'median':>8s} {'mean':>8s}")
        for label, v in bd.items():
            print(f"{label:34s} {v['median_ms']:8.3f} {v['mean_ms']:8.3f}")

    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(report, indent=2) + "\n")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
