"""experiments/bench_refine.py: the closed-loop runs of the refined controller report one
step time per control step of every scenario, with the outcomes."""

from __future__ import annotations

import json

import pytest
from conftest import import_experiment


@pytest.fixture(scope="module")
def bench():
    return import_experiment("bench_refine")


def test_closed_loop_times_every_step_of_the_refined_controller(bench, tmp_path):
    out = tmp_path / "b.json"
    assert bench.main(["--suites", "lf", "--cases", "b", "--random", "0", "--solvers", "sqp",
                       "--repeats", "1", "--out", str(out)]) == 0
    rep = json.loads(out.read_text())
    shadow = rep["summary"]["lf"]["sqp"]
    closed = rep["closed_loop"]["lf"]["sqp"]
    assert closed["controller"] == "refined-sqp"
    assert closed["episodes"] == 1 and closed["outcomes"] == [rep["scenarios"]["lf/lf-b"]]
    # the same scenario in closed loop with the same solver executed: the same steps
    assert closed["step"]["n"] == shadow["steps"]
    assert 0 < closed["step"]["median_ms"] <= closed["step"]["max_ms"]
    assert closed["target_met_step"] == (closed["step"]["median_ms"] <= 10.0
                                         and closed["step"]["p99_ms"] <= 30.0)
    assert bench.main(["--suites", "lf", "--cases", "b", "--random", "0", "--solvers", "sqp",
                       "--repeats", "1", "--no-closed-loop", "--out", str(out)]) == 0
    assert json.loads(out.read_text())["closed_loop"] == {}
