"""Agreement of learned policy networks with the exact game, per region and lane width.

Samples fresh pair states of the wide scenario family (``sample_domain_states``: the
interacting vehicle anywhere from the acceleration lane to beyond the target lane,
straddling the marking, speeds 0-35 m/s, lane widths in ``--lane-widths``), labels them with
the exact game (both roles) and compares every model folder given with ``--models``:

- *network*: every row answered by the network (``ood="network"``), the imitation itself;
- *deployed*: the policy as the controller uses it (``ood="exact"``: rows outside the
  recorded training domain answered by the exact game), and the share of such rows.

Lane widths a model does not accept (fingerprint) are reported as not applicable. Prints
markdown tables and writes JSON (``--out``).

    python experiments/eval_policy_regions.py --models /work/main/models --models models \
        [--n 6000] [--seed 11] [--out results/policy_regions.json]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np


def main(argv=None) -> int:
    from lfgc_opt.config import LFGCConfig
    from lfgc_opt.learning.learned import LearnedPolicy, ModelFileError
    from lfgc_opt.learning.training import (
        REGIONS,
        WIDTH_BINS,
        label_grouped,
        per_region_metrics,
        road_with,
        sample_domain_states,
    )
    from lfgc_opt.sim.scenarios import LF_ROAD
    from lfgc_opt.trajectories import highway_profiles

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--models", action="append", required=True, type=Path,
                   help="folder with leader.pt / follower.pt (repeatable)")
    p.add_argument("--n", type=int, default=6000, help="pair states (default 6000)")
    p.add_argument("--seed", type=int, default=11)
    p.add_argument("--lane-widths", default="3.0,4.5", help="'lo,hi' [m] (default 3.0,4.5)")
    p.add_argument("--out", type=Path, default=Path("results/policy_regions.json"))
    args = p.parse_args(argv)
    lo, hi = (float(v) for v in args.lane_widths.split(","))
    cfg, road = LFGCConfig(), LF_ROAD
    rng = np.random.default_rng(args.seed)
    states, widths = sample_domain_states(args.n, rng, cfg, road, (lo, hi), block=100)
    labels = label_grouped(states, widths, (0, 1), cfg, road)
    profiles = highway_profiles(cfg.library)
    half = 0.5 * cfg.geometry.width
    result = {"n": args.n, "seed": args.seed, "lane_widths": [lo, hi], "models": {}}
    for folder in args.models:
        entry = {}
        for mode in ("network", "exact"):
            choice = {r: np.full(len(states), -1) for r in (0, 1)}
            ood = np.zeros(len(states), bool)
            for w in np.unique(widths):
                sel = widths == w
                try:
                    pol = LearnedPolicy.load(folder, cfg, road_with(road, w), ood=mode)
                except ModelFileError:
                    continue  # lane width not accepted by this model
                ood[sel] = ~pol.in_domain(states[sel])
                for r in (0, 1):
                    choice[r][sel] = pol.choose(states[sel], r)
            applies = choice[0] >= 0
            per_role = {}
            for r, role in enumerate(("leader", "follower")):
                lab = labels[r]
                sub = type(lab)(lab.states[applies], lab.choice[applies], lab.q[applies], 0.0)
                per_role[role] = per_region_metrics(choice[r][applies], sub, widths[applies],
                                                    profiles, half)
            entry[mode] = {"per_region": per_role, "applicable_share": float(applies.mean()),
                           "out_of_domain_share": float(ood[applies].mean())
                           if applies.any() else None}
        result["models"][str(folder)] = entry

    cols = ["all", *(b[0] for b in WIDTH_BINS)]
    for folder, entry in result["models"].items():
        for mode, e in entry.items():
            share = e["out_of_domain_share"]
            ood_txt = "-" if share is None else f"{100 * share:.1f} %"
            print(f"\n### {folder} -- {mode} (applies to {100 * e['applicable_share']:.0f} % "
                  f"of the states; out of domain: {ood_txt})")
            print("\n| role | region | " + " | ".join(cols) + " |")
            print("|---|---|" + "---|" * len(cols))
            for role, per in e["per_region"].items():
                for region in REGIONS:
                    cells = per.get(region, {})
                    row = [role, region]
                    for c in cols:
                        v = cells.get(c)
                        row.append("-" if v is None else
                                   f"{100 * v['top1']:.1f} / "
                                   f"{100 * v['first_control_agreement']:.1f} (n={v['n']})")
                    print("| " + " | ".join(row) + " |")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2) + "\n")
    print(f"\nwrote {args.out} (cells: top-1 / first-control agreement [%], n states)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
