"""``lfgc-opt commonroad ...`` subcommands (optional extras; see docs/commonroad.md)."""

from __future__ import annotations


def _guarded(fn):
    """A missing extra is a clear message and exit code 2, not a traceback."""
    def run(args) -> int:
        try:
            return fn(args)
        except ImportError as exc:
            print(f"lfgc-opt commonroad: {exc}")
            return 2
    return run


def _controllers(text: str) -> list[str]:
    return [c.strip() for c in text.split(",") if c.strip()]


def _cmd_solve(args) -> int:
    from .problems import solve_files

    summary = solve_files(args.files, args.out, _controllers(args.controller), args.policy,
                          plots=not args.no_plots, feasibility=not args.no_feasibility)
    rows = [r for r in summary["rows"] if r.get("eligible")]
    bad = [r for r in rows if r.get("outcome") in ("collision", "error")
           or (r.get("cr_checks") or {}).get("collision_free") is False]
    return 1 if bad or summary["load_errors"] else 0


def _cmd_check_replays(args) -> int:
    from .problems import check_recorded_merges

    summary = check_recorded_merges(args.data_dir, args.out, _controllers(args.controller),
                                    args.policy, only=args.only, plots=not args.no_plots)
    rows = summary["rows"]
    return 1 if any(r.get("disagreements") or r.get("outcome") in ("collision", "error")
                    for r in rows) else 0


def _cmd_sumo(args) -> int:
    from .problems import require_checks
    from .sumo import run_interactive

    require_checks()
    import commonroad_sumo  # noqa: F401 - fail early with the hint below

    summary = run_interactive(args.folders, args.out, _controllers(args.controller),
                              args.policy, seed=args.seed, plots=not args.no_plots,
                              replay=not args.no_replay)
    return 1 if any(r.get("outcome") in ("collision", "error") for r in summary["rows"]) else 0


def add_commonroad_parser(sub) -> None:
    """Register ``commonroad solve | check-replays | sumo`` on the top-level subparsers."""
    p = sub.add_parser("commonroad", help="CommonRoad planning problems, solution checks, SUMO")
    cs = p.add_subparsers(dest="cr_command", required=True)

    def common(q, out):
        q.add_argument("--controller", default="sampled",
                       help="comma-separated variants: sampled, refined-ipopt, refined-sqp")
        q.add_argument("--policy", default="auto", choices=["auto", "learned", "exact"])
        q.add_argument("--out", default=out, help="output folder")
        q.add_argument("--no-plots", action="store_true", help="skip the figures")

    s = cs.add_parser("solve", help="run the LFGC on the forced-merge planning problems")
    s.add_argument("files", nargs="+", help="CommonRoad scenario files (*.xml)")
    s.add_argument("--no-feasibility", action="store_true",
                   help="skip the KS feasibility check (the slowest check)")
    common(s, "results/commonroad")
    s.set_defaults(func=_guarded(_cmd_solve))

    r = cs.add_parser("check-replays",
                      help="the recorded US-101 merges with CommonRoad's checks")
    r.add_argument("data_dir", help="folder of the CommonRoad US-101 files")
    r.add_argument("--only", action="append", help="run merges whose name contains this")
    common(r, "results/commonroad-replay")
    r.set_defaults(func=_guarded(_cmd_check_replays))

    m = cs.add_parser("sumo", help="interactive scenarios with reactive SUMO traffic")
    m.add_argument("folders", nargs="+", help="CommonRoad interactive scenario folders")
    m.add_argument("--seed", type=int, default=0, help="SUMO's random seed")
    m.add_argument("--no-replay", action="store_true",
                   help="skip the non-reactive replay of the recorded traffic")
    common(m, "results/commonroad-sumo")
    m.set_defaults(func=_guarded(_cmd_sumo))
