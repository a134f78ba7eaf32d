"""All three CommonRoad paths of docs/commonroad.md in one run (extras needed).

    python experiments/commonroad_benchmark.py --controllers sampled,refined-ipopt

Data: ``$LFGC_US101_DIR`` (default ../shared/data/us101-commonroad) and
``$LFGC_US101_INTERACTIVE_DIR`` (default ../shared/data/us101-interactive). Writes
results/commonroad, results/commonroad-replay and results/commonroad-sumo. Exit code 1 if
any run collides, errors or disagrees with CommonRoad's checks.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--controllers", default="sampled,refined-ipopt")
    p.add_argument("--policy", default="auto", choices=["auto", "learned", "exact"])
    p.add_argument("--seed", type=int, default=0, help="SUMO's random seed")
    p.add_argument("--out", default="results")
    p.add_argument("--skip", default="", help="comma-separated: solve,replays,sumo")
    a = p.parse_args(argv)
    from lfgc_opt.commonroad.problems import check_recorded_merges, solve_files
    from lfgc_opt.commonroad.sumo import run_interactive

    data = Path(os.environ.get("LFGC_US101_DIR", ROOT.parent / "shared/data/us101-commonroad"))
    inter = Path(os.environ.get("LFGC_US101_INTERACTIVE_DIR",
                                ROOT.parent / "shared/data/us101-interactive"))
    ctrl = [c for c in a.controllers.split(",") if c]
    skip = set(a.skip.split(","))
    bad = 0
    out = Path(a.out)
    if "solve" not in skip:
        s = solve_files(sorted(data.glob("*.xml")), out / "commonroad", ctrl, a.policy)
        bad += sum(r.get("outcome") in ("collision", "error") or bool(r.get("disagreements"))
                   for r in s["rows"])
    if "replays" not in skip:
        s = check_recorded_merges(data, out / "commonroad-replay", ctrl, a.policy)
        bad += sum(r.get("outcome") in ("collision", "error") or bool(r.get("disagreements"))
                   for r in s["rows"])
    if "sumo" not in skip:
        s = run_interactive(sorted(inter.glob("USA_*")), out / "commonroad-sumo", ctrl,
                            a.policy, seed=a.seed, replay_dir=data)
        bad += sum(r.get("outcome") in ("collision", "error") or r.get("checks_agree") is False
                   for r in s["rows"])
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
