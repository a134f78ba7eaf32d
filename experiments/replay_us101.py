#!/usr/bin/env python
"""US-101 replay validation of the LFGC (paper Sec. V-C): every recorded merge, replayed.

    python experiments/replay_us101.py                       # CommonRoad US-101, sampled
    python experiments/replay_us101.py --controllers sampled,refined-ipopt
    python experiments/replay_us101.py --ngsim trajectories-0750am-0805am.txt --no-commonroad

Same as ``lfgc-opt experiment us101`` (data folder, outputs and exit status:
:mod:`lfgc_opt.experiments.replay_us101` or ``--help``).
"""

from __future__ import annotations

import sys

from lfgc_opt.cli import main as cli_main
from lfgc_opt.experiments.replay_us101 import (  # noqa: F401 - the script's names
    CONTROLLERS,
    default_data_dir,
    exit_status,
    parse_args,
)


def main(argv=None) -> int:
    """``lfgc-opt experiment us101`` with these arguments (errors: one line, exit 2)."""
    return cli_main(["experiment", "us101", *(sys.argv[1:] if argv is None else argv)])


if __name__ == "__main__":
    sys.exit(main())
