"""The examples in docs/integration.md run as written (issue 12)."""

from __future__ import annotations

import re
import warnings
from pathlib import Path

import numpy as np
import pytest

DOC = Path(__file__).resolve().parents[1] / "docs" / "integration.md"


def _blocks():
    return re.findall(r"```python\n(.*?)```", DOC.read_text(), flags=re.S)


def test_own_simulator_example_merges():
    """The generic example: the ego merges after the merge start, re-planning every second
    at a 10 Hz call rate, and ends in the target lane at ~25 m/s."""
    ns: dict = {}
    exec(compile(_blocks()[0], "docs/integration.md[0]", "exec"), ns)
    assert [r[0] for r in ns["replans"]] == [float(k) for k in range(12)]
    assert all(r[1] in ("initial", "period") for r in ns["replans"])
    assert ns["state"][1] == pytest.approx(3.7, abs=0.05)
    assert ns["state"][2] == pytest.approx(25.0, abs=0.5)
    assert ns["why"].startswith("learned")


@pytest.mark.xfail(strict=True, reason=(
    "library, not glue (docs/integration.md 'Why the example does not merge'): the "
    "game's role-conditioned predictions have target-lane driver 13 accelerating at "
    "~+2 m/s^2 (both roles) while highway-env's IDM driver follows its leader at "
    "18.3 m/s (a = -0.07..+0.17 m/s^2 over 5.3-7.3 s); the lane change planned at "
    "t = 5.3 s behind it is s-zone free only under that prediction, and once started "
    "(t = 6.3 s, x = 235 m) its continuation overlaps 13's s-zone at the first sample "
    "(continue -115.0 vs abort@0 -45.4): abort; later changes break the "
    "stop-before-the-end rule and the ego stops at x = 304 m (session 7, with the merge "
    "room: 290.6 m). With the predictions "
    "capped at 0 m/s^2 the same episode merges (test_highway_env.py::"
    "test_doc_example_merges_when_drivers_are_not_predicted_to_accelerate)"))
def test_highway_env_example_runs():
    pytest.importorskip("highway_env")
    ns: dict = {}
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        exec(compile(_blocks()[1], "docs/integration.md[1]", "exec"), ns)
    from test_highway_env import networks_take_4m_lanes

    scaled = any("lateral coordinates scaled" in str(w.message) for w in caught)
    assert scaled == (not networks_take_4m_lanes())
    res = ns["res"]
    assert res.outcome == "success" and res.collided_with == []
    assert 230.0 <= res.merge_x < 309.0
    assert not res.left_ramp_early
    assert ns["base"].outcome in ("success", "fail_to_merge", "collision", "road_departure")
    assert np.isfinite(res.min_gap) and res.min_gap > 0
