"""US-101 replay validation of the LFGC (paper Sec. V-C): every recorded merge, replayed.

The merging vehicle of each recorded merge is replaced by the LFGC ego; all other vehicles
follow their recorded tracks (non-reactive). Writes per-merge figures, ``summary.json``,
``summary.csv`` and ``table.txt`` to ``--out`` (updated after every merge).

    lfgc-opt experiment us101                       # CommonRoad US-101, sampled
    lfgc-opt experiment us101 --controllers sampled,refined-ipopt
    lfgc-opt experiment us101 --ngsim trajectories-0750am-0805am.txt --no-commonroad

(``python experiments/replay_us101.py`` is the same command with the same flags.)

Data: ``--data-dir`` (default ``$LFGC_US101_DIR``, else ``../shared/data/us101-commonroad``
next to the repository), see docs/us101.md for where to get it.

Exit status: 0 every input file loaded, at least one merge ran and none ended in a
collision or an error; 1 some file failed to load, or a merge ended in a collision or an
error; 2 a bad argument, or nothing ran (no merge found, every file failed to load, or
``--only`` matched nothing).
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

from ..registry import CONTROLLER_NAMES, POLICY_NAMES
from ..validation import ArgumentParser, CLIError, parse_names, run_cli, writable_dir
from .replay_experiment import run_replay_experiment

CONTROLLERS = CONTROLLER_NAMES  #: any controller of lfgc_opt.registry

#: the source checkout (the default data folder is ../shared/data/us101-commonroad next to it)
REPO = Path(__file__).resolve().parents[2]


def default_data_dir() -> Path:
    """:func:`lfgc_opt.data.commonroad.default_us101_dir`."""
    from ..data.commonroad import default_us101_dir

    return default_us101_dir()


def add_arguments(p) -> None:
    """The flags of ``lfgc-opt experiment us101`` (and experiments/replay_us101.py)."""
    p.add_argument("--data-dir", type=Path, default=default_data_dir(),
                   help="directory of CommonRoad US-101 XML files (default: %(default)s)")
    p.add_argument("--no-commonroad", action="store_true",
                   help="do not read --data-dir (only the --ngsim files)")
    p.add_argument("--ngsim", type=Path, action="append", default=[], metavar="FILE",
                   help="raw NGSIM US-101 trajectory text file (repeatable)")
    p.add_argument("--out", type=Path, default=Path("results/us101"),
                   help="output directory (default: %(default)s)")
    p.add_argument("--controllers", default="sampled",
                   help=f"comma-separated, from {', '.join(CONTROLLERS)} "
                        "(default: %(default)s)")
    p.add_argument("--policy", default="auto", choices=POLICY_NAMES,
                   help="interacting-vehicle policy (default: %(default)s)")
    p.add_argument("--only", default="",
                   help="comma-separated substrings: run only the merges whose name contains "
                        "one, e.g. 'US101-22_1_T-1:668'")
    p.add_argument("--nlp-time-budget", type=float, default=None, metavar="SECONDS",
                   help="wall-clock budget per NLP solve of the refined variants (default: "
                   "theirs, 50 ms; a large value, e.g. 10, makes their outcomes independent "
                   "of the machine's load)")
    p.add_argument("--no-plots", action="store_true", help="skip the per-merge figures")
    p.add_argument("--debug", action="store_true", help="show tracebacks of errors")


def build_parser(prog: str = "lfgc-opt experiment us101") -> ArgumentParser:
    p = ArgumentParser(prog=prog, description=__doc__.split("\n\n")[0],
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    add_arguments(p)
    return p


def parse_args(argv=None) -> argparse.Namespace:
    return build_parser().parse_args(argv)


def exit_status(summary: dict) -> int:
    """The exit status rule of the module docstring."""
    if not summary["merges"]:
        return 2
    bad = [r for r in summary["merges"] if r["outcome"] in ("collision", "error")]
    return 1 if bad or summary["load_errors"] else 0


def main(argv=None) -> int:
    """Errors are one line ``error: ...`` (exit status 2); ``--debug`` or ``LFGC_DEBUG=1``
    shows the traceback."""
    return run_cli(lambda a: run(parse_args(a)), argv)


def run(args) -> int:
    """Replay the merges of the parsed flags ``args`` (exit status: :func:`exit_status`)."""
    controllers = parse_names(args.controllers, CONTROLLERS, "--controllers")
    data_dir = None if args.no_commonroad else args.data_dir
    if data_dir is not None and not data_dir.is_dir():
        raise CLIError(f"CommonRoad directory {data_dir} not found; pass --data-dir, set "
                       "LFGC_US101_DIR, or use --ngsim FILE --no-commonroad (see docs/us101.md)")
    if data_dir is None and not args.ngsim:
        raise CLIError("nothing to replay (--no-commonroad and no --ngsim)")
    for path in args.ngsim:
        if not path.is_file():
            raise CLIError(f"--ngsim {str(path)!r} is not an existing file")
    only = [o.strip() for o in args.only.split(",") if o.strip()] or None
    budget = args.nlp_time_budget
    if budget is not None and not (math.isfinite(budget) and budget > 0):
        raise CLIError(f"--nlp-time-budget must be a positive number of seconds, got {budget!r}")
    writable_dir("--out", args.out)
    summary = run_replay_experiment(data_dir, args.out, controllers, args.policy,
                                    ngsim=args.ngsim, only=only, plots=not args.no_plots,
                                    nlp_time_budget=budget)
    status = exit_status(summary)
    if status == 2:
        print(f"error: nothing ran: {len(summary['load_errors'])} file(s) failed to load, "
              f"{summary['n_merges']} merge(s) selected", file=sys.stderr)
    return status

