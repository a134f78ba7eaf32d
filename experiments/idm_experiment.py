"""Reproduce the paper's IDM experiment (Sec. V-B, Fig. 7): four cases, one merge each.

    python experiments/idm_experiment.py                      # all cases, learned policy if shipped
    python experiments/idm_experiment.py --cases bd --policy exact --out results/idm

Writes ``<out>/idm-<case>.png`` (beliefs + time history) and ``<out>/summary.json``;
exits 1 if a case does not end in the expected slot. Same as ``lfgc-opt experiment idm``.
"""

from __future__ import annotations

import sys

from lfgc_opt.cli import main as cli_main


def main(argv=None) -> int:
    """``lfgc-opt experiment idm`` with these arguments (errors: one line, exit 2)."""
    return cli_main(["experiment", "idm", *(sys.argv[1:] if argv is None else argv)])


if __name__ == "__main__":
    sys.exit(main())
