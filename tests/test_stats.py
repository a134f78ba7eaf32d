"""Tests of lfgc_opt.stats: Wilson intervals, rate summaries, quantiles, bootstrap."""

from __future__ import annotations

import math
import sys
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

try:
    import lfgc_opt.stats  # noqa: F401
except ImportError:  # checkout not installed (no `pip install -e .`): import it from here
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from lfgc_opt.stats import bootstrap_ci, quantiles, rate_summary, wilson_interval  # noqa: E402

# ----------------------------------------------------------------------------- Wilson


@pytest.mark.parametrize(
    ("k", "n", "confidence", "expected"),
    [
        # Hand-computed from  (p + z^2/2n +- z sqrt(p(1-p)/n + z^2/4n^2)) / (1 + z^2/n).
        (5, 10, 0.95, (0.2366, 0.7634)),
        (0, 10, 0.95, (0.0, 0.2775)),
        (10, 10, 0.95, (0.7225, 1.0)),
        (1, 20, 0.95, (0.0089, 0.2361)),
        (5, 10, 0.90, (0.2693, 0.7307)),
        (50, 100, 0.95, (0.4038, 0.5962)),
    ],
)
def test_wilson_matches_hand_computed_values(k, n, confidence, expected):
    low, high = wilson_interval(k, n, confidence)
    assert low == pytest.approx(expected[0], abs=5e-5)
    assert high == pytest.approx(expected[1], abs=5e-5)


def test_wilson_boundaries_are_exact():
    assert wilson_interval(0, 10)[0] == 0.0
    assert wilson_interval(10, 10)[1] == 1.0


def test_wilson_empty_sample_is_vacuous():
    assert wilson_interval(0, 0) == (0.0, 1.0)


def test_wilson_accepts_numpy_and_integral_float_counts():
    assert wilson_interval(np.int64(5), np.int32(10)) == wilson_interval(5, 10)
    assert wilson_interval(5.0, 10.0) == wilson_interval(5, 10)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"successes": -1, "n": 10}, r"successes must be a non-negative integer, got -1"),
        ({"successes": 1, "n": -3}, r"n must be a non-negative integer, got -3"),
        ({"successes": 11, "n": 10}, r"successes must be <= n, got successes=11, n=10"),
        ({"successes": 2.5, "n": 10}, r"successes must be a non-negative integer, got 2.5"),
        ({"successes": True, "n": 10}, r"successes must be a non-negative integer, got True"),
        ({"successes": 1, "n": "10"}, r"n must be a non-negative integer, got '10'"),
        ({"successes": 1, "n": 10, "confidence": 1.0}, r"confidence must be .* got 1.0"),
        ({"successes": 1, "n": 10, "confidence": 95}, r"confidence must be .* got 95"),
        ({"successes": 1, "n": 10, "confidence": math.nan}, r"confidence must be .* got nan"),
    ],
)
def test_wilson_rejects_bad_input_naming_argument(kwargs, match):
    with pytest.raises(ValueError, match=match):
        wilson_interval(**kwargs)


@given(n=st.integers(1, 10_000), data=st.data(), confidence=st.floats(0.5, 0.999))
def test_wilson_property_contains_estimate_and_stays_in_unit_interval(n, data, confidence):
    k = data.draw(st.integers(0, n))
    low, high = wilson_interval(k, n, confidence)
    p_hat = k / n
    assert 0.0 <= low <= p_hat <= high <= 1.0


@given(n=st.integers(1, 2000), data=st.data())
def test_wilson_property_symmetric_and_wider_at_higher_confidence(n, data):
    k = data.draw(st.integers(0, n))
    low, high = wilson_interval(k, n)
    mirror_low, mirror_high = wilson_interval(n - k, n)
    assert low == pytest.approx(1.0 - mirror_high, abs=1e-12)
    assert high == pytest.approx(1.0 - mirror_low, abs=1e-12)
    low99, high99 = wilson_interval(k, n, 0.99)
    assert low99 <= low + 1e-12 and high <= high99 + 1e-12


# ------------------------------------------------------------------------ rate_summary


def test_rate_summary_counts_rates_and_intervals():
    outcomes = ["success"] * 7 + ["fail_to_merge"] * 2 + ["collision"]
    s = rate_summary(outcomes)
    assert s["n"] == 10
    assert list(s) == ["n", "success", "fail_to_merge", "collision"]
    assert s["success"]["count"] == 7 and s["success"]["rate"] == pytest.approx(0.7)
    assert (s["collision"]["ci_low"], s["collision"]["ci_high"]) == wilson_interval(1, 10)
    assert sum(s[c]["count"] for c in ("success", "fail_to_merge", "collision")) == 10


def test_rate_summary_reports_zero_counts_and_appends_unknown_labels():
    s = rate_summary(["success", "timeout", "success"])
    low, high = wilson_interval(0, 3)
    assert s["collision"] == {"count": 0, "rate": 0.0, "ci_low": low, "ci_high": high}
    assert low == 0.0 and high == pytest.approx(0.5615, abs=5e-5)
    assert s["timeout"]["count"] == 1  # not dropped: counts still add up to n
    assert list(s)[-1] == "timeout"


def test_rate_summary_empty():
    s = rate_summary([])
    assert s["n"] == 0
    assert math.isnan(s["success"]["rate"])
    assert (s["success"]["ci_low"], s["success"]["ci_high"]) == (0.0, 1.0)


def test_rate_summary_rejects_non_string_outcomes_and_reserved_name():
    with pytest.raises(ValueError, match=r"outcomes\[1\] must be a str label, got None"):
        rate_summary(["success", None])
    with pytest.raises(ValueError, match="'n' cannot be used"):
        rate_summary(["n"])


# ---------------------------------------------------------------- quantiles/bootstrap


def test_quantiles_ignore_nan_and_none():
    assert quantiles([1.0, math.nan, 2.0, None, 3.0]) == {0.5: 2.0, 0.9: pytest.approx(2.8)}
    assert quantiles(np.arange(101.0), qs=(0.0, 0.25, 1.0)) == {0.0: 0.0, 0.25: 25.0, 1.0: 100.0}


def test_quantiles_all_nan_gives_nan():
    out = quantiles([math.nan, None])
    assert list(out) == [0.5, 0.9] and all(math.isnan(v) for v in out.values())


def test_quantiles_rejects_bad_levels_and_values():
    with pytest.raises(ValueError, match=r"quantile levels must be in \[0, 1\], got 90.0"):
        quantiles([1.0], qs=(0.5, 90))
    with pytest.raises(ValueError, match="values must be numeric"):
        quantiles(["fast", "slow"])


def test_bootstrap_ci_is_seeded_and_brackets_the_median():
    x = np.random.default_rng(1).normal(5.0, 1.0, size=200)
    a = bootstrap_ci(x)
    assert a == bootstrap_ci(x)  # same seed, same interval
    assert a != bootstrap_ci(x, seed=1)
    assert a[0] < np.median(x) < a[1]
    assert a[1] - a[0] < 0.6  # ~ 2 * 1.96 * 1.25 / sqrt(200) = 0.35


def test_bootstrap_ci_non_vectorised_stat_gives_same_interval():
    x = np.random.default_rng(2).exponential(size=50)
    assert bootstrap_ci(x, stat=lambda s: float(np.median(s)), n_boot=300) == bootstrap_ci(
        x, n_boot=300
    )


def test_bootstrap_ci_ignores_nan_and_handles_empty():
    x = [1.0, 2.0, 3.0, 4.0, 10.0]
    assert bootstrap_ci([*x, math.nan, None], n_boot=500) == bootstrap_ci(x, n_boot=500)
    low, high = bootstrap_ci([math.nan])
    assert math.isnan(low) and math.isnan(high)
    with pytest.raises(ValueError, match="n_boot must be >= 1, got 0"):
        bootstrap_ci(x, n_boot=0)


def test_median_p90_of_step_times_by_hand():
    from lfgc_opt.stats import median_p90

    # sorted 1, 2, 3, 4: median (2 + 3) / 2; p90 at position 0.9 * 3 = 2.7 -> 3 + 0.7 * 1
    med, p90 = median_p90([0.004, 0.001, 0.003, 0.002], scale=1e3)
    assert med == pytest.approx(2.5) and p90 == pytest.approx(3.7)
    assert median_p90([]) == (None, None)
    assert median_p90(np.array([0.5])) == (0.5, 0.5)
