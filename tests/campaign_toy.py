"""A deterministic stand-in for a simulator episode, for the campaign runner's tests
(importable by the worker processes of the process / dask backends: tests/ is on their
path)."""

from __future__ import annotations

import math
import time

import numpy as np

from lfgc_opt.campaign import EpisodeSpec


def toy_episode(spec: EpisodeSpec) -> dict:
    """Deterministic stand-in for a simulator episode (tests, demos, benchmarks).

    Draws everything from ``numpy.random.default_rng(spec.seed)``. Recognised params:
    ``sleep_s`` (wall-clock sleep [s] emulating work), ``fail`` (raise ``RuntimeError``),
    ``p_collision`` (default 0.05) and ``p_fail`` (fail_to_merge probability, default 0.15).
    Returns ``outcome``, ``merge_time`` [s] (NaN unless the merge succeeded),
    ``step_time_median`` [s] and ``min_gap`` [m].
    """
    p = spec.params
    if p.get("sleep_s"):
        time.sleep(float(p["sleep_s"]))
    if p.get("fail"):
        raise RuntimeError(f"toy failure in episode {spec.episode_id} (seed={spec.seed})")
    rng = np.random.default_rng(spec.seed)
    u = rng.random()
    p_col = float(p.get("p_collision", 0.05))
    p_fail = float(p.get("p_fail", 0.15))
    if u < p_col:
        outcome = "collision"
    elif u < p_col + p_fail:
        outcome = "fail_to_merge"
    else:
        outcome = "success"
    merge_time = float(rng.uniform(2.0, 8.0))
    return {
        "outcome": outcome,
        "merge_time": merge_time if outcome == "success" else math.nan,
        "step_time_median": float(rng.lognormal(math.log(0.004), 0.2)),
        "min_gap": float(rng.uniform(0.5, 20.0)),
    }
