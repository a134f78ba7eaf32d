"""How far the two fine-grid interpolations of the interacting vehicles' predictions differ.

    python experiments/fine_grid_gap.py CAMPAIGN_DIR [--n 20]

The sampled controller's safety check on the 0.1 s grid interpolates each predicted step
at its constant acceleration (v_{t+1} - v_t) / dT (session 5; ``controller.fine_positions``
without ``v_limits``); the
refiner's NLP recovers each step's library acceleration and integrates it with the speed
limits (``refine.refiner.fine_predictions``). Both agree at the control samples. This
script re-runs the first ``n`` episodes of a campaign folder (``episodes.csv``: seed and
params of each row) with the sampled controller, and compares the two on every step's
chosen-plan predictions (``Diagnostics.predictions``, (m, 2, N+1, 2)), before the
controller's lane-end cap.
Prints max |dx| [m] overall, per episode, how many fine samples differ by > 1 cm and how
many of the differing predicted steps end at a speed limit.
docs/design.md "Two fine-grid interpolations" records the result (session 6: the two are
now one, ``controller.fine_positions`` with the speed limits; this script compares the
session-5 interpolation, ``fine_positions`` without ``v_limits``, with it).
"""

from __future__ import annotations

import argparse
import csv
import json
from pathlib import Path

import numpy as np

from lfgc_opt.campaign.specs import EpisodeSpec
from lfgc_opt.controller import fine_positions
from lfgc_opt.experiments.campaign_episode import controller_config, run_spec, split_params
from lfgc_opt.refine.refiner import fine_predictions


def _specs(folder: str, n: int) -> list:
    csv.field_size_limit(1 << 28)
    with open(Path(folder) / "episodes.csv", newline="") as f:
        rows = list(csv.DictReader(f))[:n]
    return [EpisodeSpec(r["episode_id"], r["variant"], int(r["seed"]), json.loads(r["params"]))
            for r in rows]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[1])
    ap.add_argument("campaign", help="a campaign folder (its episodes.csv)")
    ap.add_argument("--n", type=int, default=20)
    args = ap.parse_args(argv)
    overall, steps, samples, over_1cm = 0.0, 0, 0, 0
    differ_steps, at_limit_steps = 0, 0
    for spec in _specs(args.campaign, args.n):
        cfg, _ = controller_config(split_params(spec.params)[1])
        lib = cfg.library
        _, _, res = run_spec(spec, keep_diagnostics=True)
        worst = 0.0
        for d in res.diagnostics:
            pr = np.asarray(getattr(d, "predictions", np.zeros((0, 2, lib.N + 1, 2))))
            if pr.size == 0:
                continue
            a = fine_positions(pr[..., 0], pr[..., 1], lib.dT, lib.substeps)
            b = fine_predictions(pr, cfg, a.shape[-1])[..., 0]
            dx = np.abs(a - b)
            worst = max(worst, float(dx.max()))
            steps += 1
            samples += dx.size
            over_1cm += int((dx > 0.01).sum())
            # the predicted steps that differ: does the speed reach a limit in them?
            step_dx = dx[..., :-1].reshape(*dx.shape[:-1], lib.N, lib.substeps).max(-1)
            v1 = pr[..., 1:, 1]
            at_limit = np.isclose(v1, lib.highway_v_limits[0]) | np.isclose(
                v1, lib.highway_v_limits[1])
            differ = step_dx > 0.01
            at_limit_steps += int((differ & at_limit).sum())
            differ_steps += int(differ.sum())
        overall = max(overall, worst)
        print(f"{spec.episode_id} seed {spec.seed}: {res.outcome:14s} max |dx| {worst:.3f} m")
    print(f"{steps} steps, {samples} fine samples: max |dx| {overall:.3f} m, "
          f"{over_1cm} samples ({100.0 * over_1cm / max(samples, 1):.2f} %) differ by > 1 cm; "
          f"of the {differ_steps} predicted steps that do, {at_limit_steps} end at a speed "
          f"limit {lib.highway_v_limits} m/s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
