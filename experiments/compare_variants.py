"""Compare controller variants (sampled vs CasADi-refined vs optimised) on the same merges.

    python experiments/compare_variants.py [--random 20] [--seed 0] [--policy auto]
        [--variants sampled,refined-ipopt,refined-sqp] [--out-dir results/compare]
        [--no-plots] [--cases abcd]

Same as ``lfgc-opt experiment compare`` (what it runs and writes:
:mod:`lfgc_opt.experiments.compare_variants` or ``--help``).
"""

from __future__ import annotations

import sys

from lfgc_opt.cli import main as cli_main
from lfgc_opt.experiments.compare_variants import (  # noqa: F401 - the script's names
    EPISODE_FIELDS,
    ControlRecorder,
    aggregate,
    plot_case,
    print_table,
    run_one,
)


def main(argv=None) -> int:
    """``lfgc-opt experiment compare`` with these arguments (errors: one line, exit 2)."""
    return cli_main(["experiment", "compare", *(sys.argv[1:] if argv is None else argv)])


if __name__ == "__main__":
    sys.exit(main())
