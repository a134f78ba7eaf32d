"""Per-variant summaries of a campaign: outcome rates with Wilson intervals, metric
quantiles with bootstrap intervals (:func:`summarize`, :func:`write_summary`)."""

from __future__ import annotations

import json
import math
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from ..stats import DEFAULT_CATEGORIES, bootstrap_ci, quantiles, rate_summary

try:  # POSIX only; without it (Windows) concurrent runs on one out_dir are not detected.
    import fcntl
except ImportError:  # pragma: no cover - non-POSIX
    fcntl = None  # type: ignore[assignment]
from .specs import STATUS_ERROR, STATUS_OK, SUMMARY_FILE
from .store import _atomic_write_bytes, _read_rows, _Row


def _is_number(value: object) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool)


def _quantile_key(q: float) -> str:
    return f"p{q * 100:g}"


def summarize(
    out_dir: str | os.PathLike,
    *,
    outcome_key: str = "outcome",
    categories: Sequence[str] = DEFAULT_CATEGORIES,
    qs: Sequence[float] = (0.5, 0.9),
    metrics: Sequence[str] | None = None,
    n_boot: int = 2000,
) -> dict:
    """Per-variant outcome rates and metric distributions of a campaign.

    Only ``status == "ok"`` rows enter the rates and metrics; failed episodes are counted
    (``n_error``, ``error_ids``) but are not outcomes. Rows are processed sorted by
    ``episode_id`` so the summary does not depend on the backend / completion order.

    Parameters
    ----------
    outcome_key:
        Result key holding the outcome label.
    categories:
        Outcome categories always reported (see :func:`lfgc_opt.stats.rate_summary`).
    qs:
        Quantile levels reported for each metric, as keys ``"p50"``, ``"p90"``, ...
    metrics:
        Result keys to summarise; default: every key whose values are numbers (bools and
        strings excluded) in the successful rows, in first-seen order.
    n_boot:
        Bootstrap resamples for the median interval (seed 0, reproducible).

    Returns
    -------
    dict
        ``{"n_episodes", "n_ok", "n_error", "variants": {variant: {"n_episodes", "n_ok",
        "n_error", "n_missing_outcome", "error_ids", "outcomes": rate_summary(...),
        "metrics": {name: {"n", "mean", "p50", "p90", "median_ci_low",
        "median_ci_high"}}}}}``. Metric values are in the unit the episode reported
        (e.g. seconds); ``n`` counts non-NaN values; NaN where no value exists.
    """
    rows = sorted(_read_rows(out_dir), key=lambda r: r.spec.episode_id)
    by_variant: dict[str, list[_Row]] = {}
    for row in rows:
        by_variant.setdefault(row.spec.variant, []).append(row)

    variants: dict[str, dict] = {}
    for name in sorted(by_variant):
        vrows = by_variant[name]
        ok = [r for r in vrows if r.status == STATUS_OK]
        labels = [r.result[outcome_key] for r in ok if isinstance(r.result.get(outcome_key), str)]
        if metrics is None:
            names: list[str] = []
            for r in ok:
                for key in r.result:
                    if key != outcome_key and key not in names:
                        names.append(key)
            names = [
                key
                for key in names
                if any(_is_number(r.result.get(key)) for r in ok)
                and all(r.result.get(key) is None or _is_number(r.result.get(key)) for r in ok)
            ]
        else:
            names = list(metrics)
        metric_summary = {}
        for key in names:
            vals = np.array(
                [r.result[key] if _is_number(r.result.get(key)) else math.nan for r in ok],
                dtype=float,
            )
            finite = vals[~np.isnan(vals)]
            entry: dict = {"n": int(finite.size)}
            entry["mean"] = float(finite.mean()) if finite.size else math.nan
            entry.update({_quantile_key(q): v for q, v in quantiles(finite, qs).items()})
            low, high = bootstrap_ci(finite, np.median, n_boot=n_boot, seed=0)
            entry["median_ci_low"], entry["median_ci_high"] = low, high
            metric_summary[key] = entry
        variants[name] = {
            "n_episodes": len(vrows),
            "n_ok": len(ok),
            "n_error": len(vrows) - len(ok),
            "n_missing_outcome": len(ok) - len(labels),
            "error_ids": [r.spec.episode_id for r in vrows if r.status == STATUS_ERROR],
            "outcomes": rate_summary(labels, categories),
            "metrics": metric_summary,
        }
    n_ok = sum(v["n_ok"] for v in variants.values())
    return {
        "n_episodes": len(rows),
        "n_ok": n_ok,
        "n_error": len(rows) - n_ok,
        "variants": variants,
    }


def _json_safe(obj: object) -> object:
    """Replace NaN/inf by None (JSON ``null``) so the output is strict JSON."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, Mapping):
        return {str(k): _json_safe(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_json_safe(v) for v in obj]
    return obj


def write_summary(out_dir: str | os.PathLike, **summarize_kwargs: Any) -> Path:
    """Write :func:`summarize` output to ``out_dir/summary.json`` atomically.

    The JSON goes to a temporary file in ``out_dir`` that is fsync-ed and then
    ``os.replace``-d over ``summary.json``, so readers never see a half-written file.
    NaN values are written as ``null``. Returns the path.
    """
    path = Path(out_dir) / SUMMARY_FILE
    data = _json_safe(summarize(out_dir, **summarize_kwargs))
    text = json.dumps(data, indent=2, allow_nan=False) + "\n"
    _atomic_write_bytes(path, text.encode("utf-8"))
    return path
