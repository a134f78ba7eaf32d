#!/usr/bin/env python
"""US-101 replay validation of the LFGC (paper Sec. V-C): every recorded merge, replayed.

The merging vehicle of each recorded merge is replaced by the LFGC ego; all other vehicles
follow their recorded tracks (non-reactive). Writes per-merge figures, ``summary.json``,
``summary.csv`` and ``table.txt`` to ``--out`` (updated after every merge).

    python experiments/replay_us101.py                       # CommonRoad US-101, sampled
    python experiments/replay_us101.py --controllers sampled,refined-ipopt
    python experiments/replay_us101.py --ngsim trajectories-0750am-0805am.txt --no-commonroad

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
import os
import sys
from pathlib import Path

from lfgc_opt.experiments.replay_experiment import run_replay_experiment
from lfgc_opt.registry import CONTROLLER_NAMES, POLICY_NAMES
from lfgc_opt.validation import ArgumentParser, CLIError, parse_names, run_cli, writable_dir

CONTROLLERS = CONTROLLER_NAMES  #: any controller of lfgc_opt.registry

REPO = Path(__file__).resolve().parents[1]


def default_data_dir() -> Path:
    env = os.environ.get("LFGC_US101_DIR")
    return Path(env) if env else (REPO / ".." / "shared" / "data" / "us101-commonroad").resolve()


def parse_args(argv=None) -> argparse.Namespace:
    p = ArgumentParser(prog="replay_us101.py", description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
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
    return p.parse_args(argv)


def exit_status(summary: dict) -> int:
    """The exit status rule of the module docstring."""
    if not summary["merges"]:
        return 2
    bad = [r for r in summary["merges"] if r["outcome"] in ("collision", "error")]
    return 1 if bad or summary["load_errors"] else 0


def main(argv=None) -> int:
    """Errors are one line ``error: ...`` (exit status 2); ``--debug`` or ``LFGC_DEBUG=1``
    shows the traceback."""
    return run_cli(_main, argv)


def _main(argv) -> int:
    args = parse_args(argv)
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


if __name__ == "__main__":
    sys.exit(main())
