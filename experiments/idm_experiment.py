"""Reproduce the paper's IDM experiment (Sec. V-B, Fig. 7): four cases, one merge each.

    python experiments/idm_experiment.py                      # all cases, learned policy if shipped
    python experiments/idm_experiment.py --cases bd --policy exact --out results/idm

Writes ``<out>/idm-<case>.png`` (beliefs + time history) and ``<out>/summary.json``;
exits 1 if a case does not end in the expected slot.
"""

from __future__ import annotations

import argparse
import sys

from lfgc_opt.experiments import run_idm_experiment
from lfgc_opt.idm_scenarios import IDM_CASES
from lfgc_opt.validation import ArgumentParser, parse_cases, run_cli, writable_dir


def main(argv=None) -> int:
    """Errors are one line ``error: ...`` (exit status 2); ``--debug`` or ``LFGC_DEBUG=1``
    shows the traceback."""
    return run_cli(_main, argv)


def _main(argv) -> int:
    p = ArgumentParser(prog="idm_experiment.py", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--cases", default="abcd",
                   help=f"cases to run, a subset of {''.join(sorted(IDM_CASES))} (default all)")
    p.add_argument("--policy", default="auto", choices=["auto", "learned", "exact"],
                   help="predictor of the interacting vehicles (auto: learned if shipped)")
    p.add_argument("--out", default="results/idm", help="output folder")
    p.add_argument("--no-plots", action="store_true", help="skip the figures")
    p.add_argument("--debug", action="store_true", help="show tracebacks of errors")
    args = p.parse_args(argv)
    args.cases = parse_cases(args.cases, IDM_CASES)
    writable_dir("--out", args.out)
    summary = run_idm_experiment(args.out, cases=args.cases, policy=args.policy,
                                 plots=not args.no_plots)
    return 0 if summary["all_expected"] else 1


if __name__ == "__main__":
    sys.exit(main())
