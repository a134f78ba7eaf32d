"""Randomised forced-merge campaign: the LFGC and its baselines on generated scenarios.

    python experiments/campaign.py --n 1000 --variants lfgc,cv-prediction,frozen-belief,rule-based \
        --seed 0 --out results/campaign --backend processes --workers 2 \
        --config experiments/configs/default.json

Same as ``lfgc-opt campaign`` (flags, outputs and modes --compare / --replay: see
:mod:`lfgc_opt.experiments.campaign_cli` or ``--help``).
"""

from __future__ import annotations

import sys

from lfgc_opt.cli import main as cli_main
from lfgc_opt.experiments.campaign_cli import (  # noqa: F401 - the script's names, re-exported
    CONFIG_KEYS,
    DEFAULT_CONFIG,
    check_dask_address,
    check_policy_dir,
    cmd_compare,
    cmd_replay,
    load_config,
    print_table,
)


def main(argv=None) -> int:
    """``lfgc-opt campaign`` with these arguments (errors: one line, exit 2)."""
    return cli_main(["campaign", *(sys.argv[1:] if argv is None else argv)])


if __name__ == "__main__":
    sys.exit(main())
