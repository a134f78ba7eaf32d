"""Reactive SUMO traffic in the CommonRoad interactive scenarios (issue #11, part 3).

Skipped without commonroad-sumo / eclipse-sumo / the drivability checker or the data
(``$LFGC_US101_INTERACTIVE_DIR`` or ``<repo>/../shared/data/us101-interactive``).
"""

from __future__ import annotations

import functools
import os
import re
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("commonroad", reason="commonroad-io not installed")
pytest.importorskip("commonroad_sumo", reason="commonroad-sumo not installed (extra [sumo])")
pytest.importorskip("libsumo", reason="libsumo not installed (extra [sumo])")
pytest.importorskip("commonroad_dc.feasibility.feasibility_checker",
                    reason="commonroad-drivability-checker not installed / incompatible")

from lfgc_opt.commonroad.sumo import (  # noqa: E402
    ScriptedSumoPlanner,
    ensure_sumo_on_path,
    follower_counterfactual,
    prepare_folder,
    run_sumo_scenario,
)

DATA = Path(os.environ.get(
    "LFGC_US101_INTERACTIVE_DIR",
    Path(__file__).resolve().parents[2] / "shared/data/us101-interactive"))
if not DATA.is_dir():
    pytest.skip(f"interactive scenarios not found at {DATA} "
                "(set LFGC_US101_INTERACTIVE_DIR)", allow_module_level=True)
try:
    ensure_sumo_on_path()
except Exception as exc:  # noqa: BLE001
    pytest.skip(f"no sumo binary: {exc}", allow_module_level=True)

S23 = DATA / "USA_US101-23_1_I-1-1"
S25 = DATA / "USA_US101-25_1_I-1-1"


def _repeated(text: str) -> int:
    return sum(any(a == b for a, b in zip(e.split(), e.split()[1:]))
               for e in re.findall(r'edges="([^"]*)"', text))


def test_prepare_folder_fixes_routes_on_a_copy(tmp_path):
    rou = next(S25.glob("*.vehicles.rou.xml"))
    before = rou.read_text()
    copy, fixed = prepare_folder(S25, tmp_path)
    assert copy.name == S25.name and copy.parent == tmp_path
    after = (copy / rou.name).read_text()
    assert fixed == _repeated(before) > 0 and _repeated(after) == 0
    assert after.count('insertionChecks="none"') == after.count("<vehicle ")
    assert rou.read_text() == before  # the original is untouched


def _speed(row, vid, t_max):
    k = int(round(t_max / 0.1))
    return row["sumo_speed"][vid][: k + 1]


def test_sumo_vehicle_brakes_only_when_the_ego_merges_in_front():
    """US101-23: vehicle 100 drives in lane 5 about 6 m behind the ego. A scripted ego at
    14 m/s that changes into lane 5 within 3 s ends ~3 m ahead of it: SUMO brakes vehicle
    100 (> 3 m/s slower than otherwise within 3 s). An ego that stays in its lane, at
    14 m/s or at 10 m/s, leaves vehicle 100's speed unchanged (< 0.5 m/s apart)."""
    runs = {}
    for key, merge, v in (("merge", True, 14.0), ("keep", False, 14.0),
                          ("keep_slow", False, 10.0)):
        fac = functools.partial(ScriptedSumoPlanner, speed=v, merge=merge)
        row = run_sumo_scenario(S23, planner_factory=fac, policy="exact", max_steps=32,
                                checks=False, keep_traffic=True, seed=0)
        assert row["outcome"] != "error", row.get("traceback")
        runs[key] = row
    assert runs["merge"]["new_follower"] == 100
    merge, keep, slow = (_speed(runs[k], 100, 3.0) for k in ("merge", "keep", "keep_slow"))
    assert np.nanmin(merge - keep) < -3.0
    assert np.nanmax(np.abs(keep - slow)) < 0.5
    assert runs["keep"]["t_cross"] is None and runs["merge"]["t_cross"] is not None
    # the project's outcome classes: the scripted merge is one, the kept lane at the end of
    # the 3.2 s run is a failure to merge by the time limit (far from the lane end)
    assert runs["merge"]["outcome"] == "success"
    assert (runs["keep"]["outcome"], runs["keep"]["end_reason"]) == ("fail_to_merge",
                                                                     "time_limit")
    # the counterfactual of the merge (the same x(t), start lane kept) is the kept-lane
    # run: the speed the merge cost vehicle 100 is the largest keep - merge difference
    m = runs["merge"]
    cf = follower_counterfactual(S23, m, m["ego"], m["sumo_speed"], seed=0)
    kc = int(round(m["t_cross"] / 0.1))
    full_keep, full_merge = runs["keep"]["sumo_speed"][100], m["sumo_speed"][100]
    n = min(len(full_keep), len(full_merge))
    assert cf["new_follower_speed_deficit"] == pytest.approx(
        float(np.nanmax((full_keep[:n] - full_merge[:n])[kc:])), abs=1e-9)
    assert cf["new_follower_speed_deficit"] > 3.0


def test_lfgc_merges_in_reactive_traffic_and_the_checks_agree():
    row = run_sumo_scenario(S25, "sampled", policy="exact", seed=0)
    assert row["outcome"] == "success", row.get("error") or row.get("traceback")
    assert row["seed"] == 0 and row["sumo_collisions"] == []
    c = row["cr_checks"]
    assert c["collision_free"] and c["feasible"] and row["checks_agree"]
    # the ego's speed in SUMO is the planned one (speed mode 0, inserted at its speed)
    assert row["sumo_ego_speed_error_max"] < 0.5
    assert row["sumo_pending"] == []
