"""Every decision of the sampled controller on a fixed set of episodes, to check that a
speed-up changed nothing (run it on two checkouts, then ``--compare``).

Dumps, for the ``lfgc`` variant: ``--n-default`` campaign episodes of the default family
and ``--n-stress`` of each stress family (seed 0, exact-game drivers, the shipped
networks as predictor), the four leader/follower cases with the learned and the exact
predictor, and single steps on ``--n-random`` random observations each for m = 1, 3, 5
(the ``bench_controller`` generator: many of them fall back or brake for the lane end).
Per step: the chosen candidate, the lateral plan, the beliefs, the objective, safety
probability and feasibility of every slot, the fallback flag, the predictions, the
``info`` dict; per episode the outcome, the ego trajectory and the result's info (keys
without "time": step times differ by design). ``--compare A B`` compares two dumps bit for
bit (NaN equal to NaN) and exits 1 on any difference.

    python experiments/decisions_dump.py OUT.pkl [--n-default 200] [--n-stress 50]
                                         [--n-random 120]
    python experiments/decisions_dump.py --compare A.pkl B.pkl

The dump of session 5 (768 episodes / observations, 3624 steps) takes ~80 s of CPU.
"""

from __future__ import annotations

import pickle
import sys
from pathlib import Path

import numpy as np

from lfgc_opt.validation import ArgumentParser, nonnegative_int, run_cli

HERE = Path(__file__).resolve().parent
FAMILIES = ("weaving", "dense_slow", "trucks", "noise")


def _diag(d) -> dict:
    return dict(time=d.time, chosen=d.chosen, lateral_plan=d.lateral_plan, beliefs=d.beliefs,
                objective=d.objective, safety_probability=d.safety_probability,
                feasible=d.feasible, fallback=d.fallback, predictions=d.predictions,
                n_interacting=d.n_interacting, info=dict(d.info))


def _result(r) -> dict:
    return {"outcome": r.outcome, "merge_slot": r.merge_slot, "merge_time": r.merge_time,
            "min_gap": r.min_gap, "fallback_steps": r.fallback_steps, "ego": np.asarray(r.ego),
            "diagnostics": [_diag(d) for d in r.diagnostics],
            "info": {k: v for k, v in r.info.items() if "time" not in k}}


def dump(n_default: int, n_stress: int, n_random: int) -> dict:
    sys.path.insert(0, str(HERE))
    from bench_controller import random_observations

    from lfgc_opt.campaign import make_specs
    from lfgc_opt.config import LFGCConfig
    from lfgc_opt.controller import SampledLFGC
    from lfgc_opt.experiments.campaign_cli import load_config
    from lfgc_opt.experiments.campaign_episode import run_spec
    from lfgc_opt.learning.learned import LearnedPolicy
    from lfgc_opt.sim.scenarios import LF_ROAD, leader_follower_scenario
    from lfgc_opt.sim.simulator import run_episode

    out: dict = {}
    fams = [("default", HERE / "configs" / "default.json", n_default)]
    fams += [(f, HERE / "configs" / f"stress_{f}.json", n_stress) for f in FAMILIES]
    for fam, path, n in fams:
        for spec in make_specs(["lfgc"], n, seed=0, params=load_config(path)):
            out[f"{fam}/{spec.episode_id}"] = _result(run_spec(spec, keep_diagnostics=True)[2])
    cfg = LFGCConfig()
    for kind in ("learned", "exact"):
        for case in "abcd":
            policy = LearnedPolicy.from_package(cfg, LF_ROAD) if kind == "learned" else None
            r = run_episode(leader_follower_scenario(case), SampledLFGC(cfg, LF_ROAD, policy),
                            cfg=cfg, keep_diagnostics=True)
            out[f"lf-{kind}/{case}"] = _result(r)
    rng = np.random.default_rng(7)
    ctrl = SampledLFGC(cfg, LF_ROAD, LearnedPolicy.from_package(cfg, LF_ROAD))
    for m in (1, 3, 5):
        for i, obs in enumerate(random_observations(n_random, m, rng, cfg, LF_ROAD)):
            ctrl.reset()
            plan = ctrl.step(obs)
            out[f"rand-m{m}/{i}"] = {"diagnostics": [_diag(plan.diagnostics)],
                                     "plan": plan.plan_states, "first": plan.first_control,
                                     "traj": plan.trajectory}
    return out


def differences(a, b, path: str = "", out: list | None = None) -> list:
    """Paths at which ``a`` and ``b`` differ (arrays bit for bit, NaN == NaN)."""
    out = [] if out is None else out
    if isinstance(a, dict):
        if not isinstance(b, dict) or set(a) != set(b):
            out.append((path, "keys"))
            return out
        for k in a:
            differences(a[k], b[k], f"{path}.{k}", out)
    elif isinstance(a, (list, tuple)):
        if type(a) is not type(b) or len(a) != len(b):
            out.append((path, "length"))
            return out
        for i, (u, v) in enumerate(zip(a, b)):
            differences(u, v, f"{path}[{i}]", out)
    elif isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        a, b = np.asarray(a), np.asarray(b)
        if a.dtype != b.dtype or a.shape != b.shape or a.tobytes() != b.tobytes():
            out.append((path, "array"))
    elif isinstance(a, float) and isinstance(b, float):
        if np.float64(a).tobytes() != np.float64(b).tobytes():
            out.append((path, a, b))
    elif a != b:
        out.append((path, a, b))
    return out


def main(argv=None) -> int:
    """Errors are one line ``error: ...`` (exit status 2)."""
    return run_cli(_main, argv)


def _main(argv) -> int:
    p = ArgumentParser(prog="decisions_dump.py", description=__doc__.splitlines()[0])
    p.add_argument("out", nargs="?", type=Path, help="the dump to write (pickle)")
    p.add_argument("--compare", nargs=2, type=Path, metavar=("A", "B"),
                   help="compare two dumps instead")
    p.add_argument("--n-default", type=nonnegative_int, default=200)
    p.add_argument("--n-stress", type=nonnegative_int, default=50)
    p.add_argument("--n-random", type=nonnegative_int, default=120)
    p.add_argument("--debug", action="store_true", help="show tracebacks of errors")
    args = p.parse_args(argv)
    if args.compare:
        a, b = (pickle.loads(path.read_bytes()) for path in args.compare)
        diff = differences(a, b)
        steps = sum(len(v["diagnostics"]) for v in a.values())
        print(f"episodes / observations {len(a)}, steps {steps}, differences {len(diff)}")
        for d in diff[:20]:
            print(" ", *d)
        return 1 if diff else 0
    if args.out is None:
        p.error("give OUT or --compare A B")
    res = dump(args.n_default, args.n_stress, args.n_random)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_bytes(pickle.dumps(res))
    steps = sum(len(v["diagnostics"]) for v in res.values())
    print(f"wrote {args.out}: {len(res)} episodes / observations, {steps} steps")
    return 0


if __name__ == "__main__":
    sys.exit(main())
