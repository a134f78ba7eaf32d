"""Small, dependency-light statistics for randomised scenario studies.

Campaigns report per-variant outcome rates (success / fail_to_merge / collision) over a
few hundred to a few thousand episodes, so every rate comes with a binomial confidence
interval, and continuous metrics (merge time [s], solver step time [s], ...) are
summarised by NaN-robust quantiles and a seeded bootstrap interval.

Why Wilson and not the textbook normal ("Wald") interval: safety-relevant rates such as
the collision rate are often 0 or close to it, where the Wald interval collapses to zero
width ("0 of 200 -> [0, 0]"). The Wilson score interval keeps a sensible width at the
boundaries (0 of 10 -> [0, 0.278]) and has close-to-nominal coverage for small n.

Only numpy and the standard library are used (the normal quantile comes from
:class:`statistics.NormalDist`), so this module is cheap to import in worker processes.
"""

from __future__ import annotations

import math
import numbers
from collections.abc import Callable, Iterable, Sequence
from statistics import NormalDist

import numpy as np

__all__ = [
    "DEFAULT_CATEGORIES",
    "bootstrap_ci",
    "quantiles",
    "rate_summary",
    "wilson_interval",
]

#: Outcome labels of one forced-merge episode, in reporting order.
DEFAULT_CATEGORIES: tuple[str, ...] = ("success", "fail_to_merge", "collision")


def _check_count(name: str, value: object) -> int:
    """Return ``value`` as a non-negative ``int`` or raise ``ValueError`` naming it.

    Accepts Python/numpy integers and integral floats (``5.0``, e.g. from a pandas sum);
    rejects booleans, fractional or non-finite numbers and negative values.
    """
    if isinstance(value, bool | np.bool_) or not isinstance(value, numbers.Real):
        raise ValueError(f"{name} must be a non-negative integer, got {value!r}")
    if isinstance(value, numbers.Integral):
        ivalue = int(value)
    else:
        fvalue = float(value)
        if not math.isfinite(fvalue) or not fvalue.is_integer():
            raise ValueError(f"{name} must be a non-negative integer, got {value!r}")
        ivalue = int(fvalue)
    if ivalue < 0:
        raise ValueError(f"{name} must be a non-negative integer, got {value!r}")
    return ivalue


def _check_confidence(confidence: object) -> float:
    """Return ``confidence`` as a float in the open interval (0, 1) or raise ``ValueError``."""
    if isinstance(confidence, bool) or not isinstance(confidence, numbers.Real):
        raise ValueError(f"confidence must be a number in (0, 1), got {confidence!r}")
    c = float(confidence)
    if not 0.0 < c < 1.0:  # also rejects NaN
        raise ValueError(f"confidence must be a number in (0, 1), got {confidence!r}")
    return c


def wilson_interval(successes: int, n: int, confidence: float = 0.95) -> tuple[float, float]:
    """Wilson score confidence interval for a binomial proportion.

    Parameters
    ----------
    successes:
        Number of "hits" (e.g. episodes with outcome ``"collision"``), ``0 <= successes <= n``.
    n:
        Number of trials (episodes). ``n == 0`` carries no information and returns the
        vacuous interval ``(0.0, 1.0)``.
    confidence:
        Two-sided confidence level in (0, 1); 0.95 gives the usual 95 % interval.

    Returns
    -------
    (low, high):
        Interval bounds as proportions (not percent), with ``0 <= low <= p_hat <= high <= 1``
        where ``p_hat = successes / n``. The bounds are exactly 0 (resp. 1) when
        ``successes == 0`` (resp. ``successes == n``).

    Examples
    --------
    >>> [round(b, 4) for b in wilson_interval(5, 10)]
    [0.2366, 0.7634]
    >>> [round(b, 4) for b in wilson_interval(0, 10)]
    [0.0, 0.2775]

    Raises
    ------
    ValueError
        If a count is negative / not an integer, ``successes > n``, or ``confidence`` is
        not in (0, 1); the message names the argument and the offending value.
    """
    n_i = _check_count("n", n)
    k = _check_count("successes", successes)
    if k > n_i:
        raise ValueError(f"successes must be <= n, got successes={k}, n={n_i}")
    c = _check_confidence(confidence)
    if n_i == 0:
        return (0.0, 1.0)
    z = NormalDist().inv_cdf(0.5 + c / 2.0)
    z2 = z * z
    p = k / n_i
    denom = 1.0 + z2 / n_i
    centre = (p + z2 / (2.0 * n_i)) / denom
    half = (z / denom) * math.sqrt(p * (1.0 - p) / n_i + z2 / (4.0 * n_i * n_i))
    low = 0.0 if k == 0 else max(0.0, min(p, centre - half))
    high = 1.0 if k == n_i else min(1.0, max(p, centre + half))
    return (low, high)


def rate_summary(
    outcomes: Sequence[str],
    categories: Sequence[str] = DEFAULT_CATEGORIES,
    confidence: float = 0.95,
) -> dict:
    """Count, rate and Wilson confidence interval of every outcome category.

    Parameters
    ----------
    outcomes:
        One label per episode, e.g. ``["success", "collision", "success"]``.
    categories:
        Categories always reported (also when their count is 0), in this order. Labels
        found in ``outcomes`` but not listed here are appended (sorted), so the reported
        counts always add up to ``n`` and no outcome is silently dropped.
    confidence:
        Confidence level of the Wilson intervals (default 95 %).

    Returns
    -------
    dict
        ``{"n": n, "<category>": {"count": int, "rate": float, "ci_low": float,
        "ci_high": float}, ...}``. Rates and bounds are proportions in [0, 1]; with
        ``n == 0`` the rate is NaN and the interval is ``(0, 1)``.

    Raises
    ------
    ValueError
        If an outcome or category is not a string, a category is listed twice, or a
        category is called ``"n"`` (that key holds the episode count).
    """
    outcomes = list(outcomes)
    for i, o in enumerate(outcomes):
        if not isinstance(o, str):
            raise ValueError(f"outcomes[{i}] must be a str label, got {o!r}")
    cats = list(categories)
    for c in cats:
        if not isinstance(c, str):
            raise ValueError(f"categories must be str labels, got {c!r}")
    if len(set(cats)) != len(cats):
        raise ValueError(f"categories contain duplicates: {cats!r}")
    if "n" in cats or "n" in outcomes:
        raise ValueError("'n' cannot be used as an outcome category (the key holds the count)")
    conf = _check_confidence(confidence)
    cats += sorted(set(outcomes) - set(cats))

    n = len(outcomes)
    counts = {c: 0 for c in cats}
    for o in outcomes:
        counts[o] += 1
    summary: dict = {"n": n}
    for c in cats:
        low, high = wilson_interval(counts[c], n, conf)
        summary[c] = {
            "count": counts[c],
            "rate": counts[c] / n if n else math.nan,
            "ci_low": low,
            "ci_high": high,
        }
    return summary


def _as_float_array(values: Iterable[object], name: str = "values") -> np.ndarray:
    """Convert ``values`` to a 1-D float array; ``None`` becomes NaN (JSON ``null``)."""
    if isinstance(values, np.ndarray):
        arr = values
    else:
        arr = [math.nan if v is None else v for v in values]
    try:
        out = np.asarray(arr, dtype=float)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name} must be numeric (None/NaN allowed): {exc}") from None
    if out.ndim != 1:
        raise ValueError(f"{name} must be one-dimensional, got shape {out.shape}")
    return out


def quantiles(values: Iterable[float], qs: Sequence[float] = (0.5, 0.9)) -> dict[float, float]:
    """Quantiles of ``values`` ignoring NaN (and ``None``).

    Parameters
    ----------
    values:
        Numbers in any unit, e.g. merge times [s]; NaN / ``None`` mark "not applicable"
        (e.g. the merge time of an episode that never merged) and are skipped.
    qs:
        Quantile levels in [0, 1] (0.5 = median, 0.9 = 90th percentile).

    Returns
    -------
    dict
        ``{q: value}`` in the order of ``qs`` (numpy's default linear interpolation),
        in the unit of ``values``. All values are NaN if no finite-or-infinite number is
        left after dropping NaN.
    """
    x = _as_float_array(values)
    levels = [float(q) for q in qs]
    for q in levels:
        if not 0.0 <= q <= 1.0:
            raise ValueError(f"quantile levels must be in [0, 1], got {q!r} in qs={tuple(qs)!r}")
    x = x[~np.isnan(x)]
    if x.size == 0:
        return {q: math.nan for q in levels}
    vals = np.quantile(x, levels)
    return {q: float(v) for q, v in zip(levels, vals, strict=True)}


def median_p90(step_times, scale: float = 1.0) -> tuple[float | None, float | None]:
    """(median, 90th percentile) of per-step compute times, times ``scale`` (1e3 for
    milliseconds); ``(None, None)`` for no steps.

    The one definition of the step-time summary every experiment reports (the
    simulator's summary, the campaign rows, the LF/IDM tables, the replays, the
    comparison, SUMO): numpy's default linear interpolation, no NaN filtering (compute
    times are always finite).
    """
    st = np.asarray(step_times, dtype=float)
    if st.size == 0:
        return None, None
    return float(np.median(st) * scale), float(np.percentile(st, 90) * scale)


def bootstrap_ci(
    values: Iterable[float],
    stat: Callable[..., float] = np.median,
    n_boot: int = 2000,
    seed: int = 0,
    confidence: float = 0.95,
) -> tuple[float, float]:
    """Percentile-bootstrap confidence interval of ``stat(values)``, ignoring NaN.

    Resamples the non-NaN values with replacement ``n_boot`` times using
    ``numpy.random.default_rng(seed)``, so the interval is reproducible for a given seed.

    Parameters
    ----------
    values:
        Sample, e.g. merge times [s]; NaN / ``None`` entries are dropped first.
    stat:
        Statistic of a 1-D sample. If it accepts ``axis=`` (numpy reductions such as
        ``np.median``, ``np.mean``) all resamples are evaluated vectorised; otherwise it is
        called once per resample.
    n_boot:
        Number of bootstrap resamples (>= 1).
    seed:
        Seed of the numpy ``Generator``.
    confidence:
        Two-sided level in (0, 1).

    Returns
    -------
    (low, high):
        In the unit of ``values``; ``(nan, nan)`` if no non-NaN value is present.
    """
    x = _as_float_array(values)
    n_boot = _check_count("n_boot", n_boot)
    if n_boot < 1:
        raise ValueError(f"n_boot must be >= 1, got {n_boot}")
    conf = _check_confidence(confidence)
    x = x[~np.isnan(x)]
    if x.size == 0:
        return (math.nan, math.nan)
    rng = np.random.default_rng(seed)
    boot = np.empty(n_boot, dtype=float)
    chunk = max(1, (1 << 20) // x.size)  # keep each (chunk, n) resample block ~8 MB
    vectorised = True
    start = 0
    while start < n_boot:
        m = min(chunk, n_boot - start)
        sample = x[rng.integers(0, x.size, size=(m, x.size))]
        vals = None
        if vectorised:
            try:
                vals = np.asarray(stat(sample, axis=1), dtype=float)
            except TypeError:
                vals = None
            if vals is None or vals.shape != (m,):
                vectorised = False
                vals = None
        if vals is None:
            vals = np.array([float(stat(row)) for row in sample], dtype=float)
        boot[start : start + m] = vals
        start += m
    alpha = 1.0 - conf
    low, high = np.quantile(boot, [alpha / 2.0, 1.0 - alpha / 2.0])
    return (float(low), float(high))
