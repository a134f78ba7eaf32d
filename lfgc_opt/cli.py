"""Command line: ``lfgc-opt <command>``.

    lfgc-opt run                 one merge on the built-in default scenario (summary + figure)
    lfgc-opt experiment lf       the paper's leader/follower experiment (Sec. V-A)
    lfgc-opt experiment idm      the paper's IDM-driver experiment (Sec. V-B)
    lfgc-opt experiment us101    the recorded US-101 merges replayed (Sec. V-C)
    lfgc-opt experiment compare  sampled vs refined vs optimised on the same merges
    lfgc-opt campaign            a randomised campaign of generated merges (docs/campaigns.md)
    lfgc-opt train-policies      DAgger training of the leader/follower networks (Sec. III-B)
    lfgc-opt commonroad solve    CommonRoad planning problems (extras; docs/commonroad.md)

Each experiment of experiments/ is one subcommand with the script's flags and outputs
(``python experiments/replay_us101.py ARGS`` = ``lfgc-opt experiment us101 ARGS``,
``compare_variants.py`` = ``experiment compare``, ``campaign.py`` = ``campaign``,
``lf_experiment.py`` / ``idm_experiment.py`` = ``experiment lf`` / ``idm``); the scripts
call this module.

A bad argument prints one line ``error: ...`` and exits with status 2 (``--debug`` or
``LFGC_DEBUG=1`` shows the traceback instead).
"""

from __future__ import annotations

import argparse
import sys

import numpy as np

from .registry import CONTROLLER_ALIASES, CONTROLLER_NAMES, POLICY_NAMES, make_controller
from .validation import ArgumentParser, parse_cases, run_cli, writable_dir

#: Controllers of ``--controller`` (:data:`lfgc_opt.registry.CONTROLLER_NAMES` and aliases).
CONTROLLERS = CONTROLLER_NAMES + tuple(CONTROLLER_ALIASES)


def _cmd_run(args) -> int:
    from .config import LFGCConfig
    from .reporting import write_json
    from .sim.plotting import plot_episode
    from .sim.scenarios import LF_CASES, LF_ROAD, leader_follower_scenario
    from .sim.simulator import run_episode

    out = writable_dir("--out", args.out)  # before the episode, not after it
    cfg = LFGCConfig()
    roles, expected = LF_CASES[args.case]
    scenario = leader_follower_scenario(args.case)
    from .registry import make_policy

    policy = make_policy(args.policy, cfg, LF_ROAD)
    controller = make_controller(args.controller, cfg, LF_ROAD, policy)
    print(f"scenario {scenario.name}: ego at x=0 m, {scenario.ego_v:g} m/s in the acceleration "
          f"lane (ends at x={LF_ROAD.accel_lane_end:g} m); vehicles 1-3 in the target lane are "
          f"{', '.join(roles)}")
    print(f"controller: {getattr(controller, 'name', 'sampled')} LFGC, predictor: {policy.name}, "
          f"N={cfg.library.N}, dT={cfg.library.dT:g} s, epsilon={cfg.controller.epsilon:g}")
    result = run_episode(scenario, controller, cfg, keep_diagnostics=True)
    print("\n  t [s]  plan         P(leader) of vehicles 1,2,3      step [ms]")
    for d in result.diagnostics:
        b = "  ".join(f"{d.beliefs[k]:.2f}" for k in sorted(d.beliefs))
        flag = "  (fallback)" if d.fallback else ""
        print(f"  {d.time:5.1f}  {d.lateral_plan:<11}  {b:<30}  {d.compute_time * 1e3:8.1f}{flag}")
    s = result.summary()
    t_merge = "-" if s["merge_time"] is None else f"{s['merge_time']:.1f}"
    print(f"\noutcome: {s['outcome']}; merged with {s['merge_slot']} interacting vehicle(s) "
          f"ahead (the paper's expectation: {expected}) at t = {t_merge} s; "
          f"minimum gap {s['min_gap']:.1f} m")
    print(f"compute time per step: median {s['step_time_median'] * 1e3:.1f} ms, "
          f"p90 {s['step_time_p90'] * 1e3:.1f} ms over {s['steps']} steps")
    fig = plot_episode(result, LF_ROAD, out / f"{scenario.name}.png")
    write_json(out / f"{scenario.name}.json", s)
    print(f"figure: {fig}\nsummary: {out / (scenario.name + '.json')}")
    return 0 if s["outcome"] == "success" else 1


def _cmd_experiment(args) -> int:
    from .experiments.paper import run_idm_experiment, run_leader_follower_experiment
    from .sim.idm_scenarios import IDM_CASES
    from .sim.scenarios import LF_CASES

    runs = {"lf": (LF_CASES, run_leader_follower_experiment),
            "idm": (IDM_CASES, run_idm_experiment)}
    if args.which not in runs:
        raise SystemExit(f"unknown experiment {args.which!r}")
    cases, run = runs[args.which]
    args.cases = parse_cases(args.cases, cases)
    out = args.out or f"results/{args.which}"
    writable_dir("--out", out)
    factory = None
    if args.controller != "sampled":
        def factory(cfg, road, pol):
            return make_controller(args.controller, cfg, road, pol)
    summary = run(out, cases=args.cases, policy=args.policy, controller_factory=factory,
                  plots=not args.no_plots)
    return 0 if summary["all_expected"] else 1


def _cmd_train(argv) -> int:
    try:
        from .learning.training import main as train_main
    except ImportError as exc:
        raise SystemExit(f"training is unavailable: {exc}") from exc
    return int(train_main(argv) or 0)


def build_parser() -> argparse.ArgumentParser:
    p = ArgumentParser(prog="lfgc-opt", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--debug", action="store_true", help="show tracebacks of errors")
    sub = p.add_subparsers(dest="command", required=True, parser_class=ArgumentParser)

    r = sub.add_parser("run", help="one merge on the built-in default scenario")
    r.add_argument("--case", default="b", choices=list("abcd"),
                   help="leader/follower case of the paper's Sec. V-A (default b)")
    r.add_argument("--policy", default="auto", choices=POLICY_NAMES,
                   help="predictor of the interacting vehicles (auto: learned if shipped)")
    r.add_argument("--controller", default="sampled", choices=CONTROLLERS,
                   help="controller variant: " + ", ".join(CONTROLLERS))
    r.add_argument("--out", default="results/run", help="output folder")
    r.set_defaults(func=_cmd_run)

    from .experiments import campaign_cli, compare_variants, replay_us101

    e = sub.add_parser("experiment", help="reproduce a paper experiment")
    which = e.add_subparsers(dest="which", required=True, parser_class=ArgumentParser,
                             metavar="{lf,idm,us101,compare}")
    for name, text in (("lf", "leader/follower drivers (Sec. V-A)"),
                       ("idm", "IDM drivers (Sec. V-B)")):
        c = which.add_parser(name, help=text, description=f"The paper's experiment: {text}.")
        c.add_argument("--cases", default="abcd", help="case letters (default abcd)")
        c.add_argument("--policy", default="auto", choices=POLICY_NAMES)
        c.add_argument("--controller", default="sampled", choices=CONTROLLERS)
        c.add_argument("--out", default=None, help=f"output folder (default results/{name})")
        c.add_argument("--no-plots", action="store_true", help="skip the figures")
        c.set_defaults(func=_cmd_experiment)
    for name, mod, text in (("us101", replay_us101, "the recorded US-101 merges (Sec. V-C)"),
                            ("compare", compare_variants, "controller variants compared")):
        c = which.add_parser(name, help=text, description=mod.__doc__,
                             formatter_class=argparse.RawDescriptionHelpFormatter)
        mod.add_arguments(c)
        c.set_defaults(func=mod.run)

    c = sub.add_parser("campaign", help="randomised campaign of generated merges",
                       description=campaign_cli.__doc__,
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    campaign_cli.add_arguments(c)
    c.set_defaults(func=lambda args: campaign_cli.run(args, c))

    from .commonroad.cli import add_commonroad_parser

    add_commonroad_parser(sub)

    sub.add_parser("train-policies", help="DAgger training (arguments: see --help)",
                   add_help=False)
    return p


def _main(argv) -> int:
    if argv and argv[0] == "train-policies":
        return _cmd_train(argv[1:])
    args = build_parser().parse_args(argv)
    np.set_printoptions(precision=3, suppress=True)
    return int(args.func(args) or 0)


def main(argv=None) -> int:
    """Entry point ``lfgc-opt``: errors are one line ``error: ...`` (exit status 2)."""
    return run_cli(_main, argv)


if __name__ == "__main__":
    sys.exit(main())
