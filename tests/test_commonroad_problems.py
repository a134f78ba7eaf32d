"""CommonRoad planning problems, solution files and the drivability checker (issue #11).

Skipped without commonroad-io, commonroad-drivability-checker or the US-101 files
(``$LFGC_US101_DIR`` or ``<repo>/../shared/data/us101-commonroad``).
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("commonroad", reason="commonroad-io not installed")
pytest.importorskip("commonroad_dc.feasibility.feasibility_checker",
                    reason="commonroad-drivability-checker not installed (or incompatible "
                           "with the installed commonroad-io)")

from lfgc_opt.commonroad.problems import (  # noqa: E402
    open_scenario,
    planning_tasks,
    solve_files,
)
from lfgc_opt.commonroad.solution import (  # noqa: E402
    check_trajectory,
    ks_trajectory,
    road_to_scenario,
    smooth_boundary,
)
from lfgc_opt.data.commonroad import read_commonroad  # noqa: E402

DATA_DIR = Path(os.environ.get(
    "LFGC_US101_DIR", Path(__file__).resolve().parents[2] / "shared/data/us101-commonroad"))
if not DATA_DIR.is_dir():
    pytest.skip(f"US-101 CommonRoad scenarios not found at {DATA_DIR} (set LFGC_US101_DIR)",
                allow_module_level=True)

F22 = DATA_DIR / "USA_US101-22_1_T-1.xml"
F25 = DATA_DIR / "USA_US101-25_1_T-1.xml"
F12 = DATA_DIR / "USA_US101-12_1_T-1.xml"


@pytest.fixture(scope="module")
def rec22():
    return read_commonroad(F22)


def test_road_to_scenario_inverts_the_loader_frame(rec22):
    scenario, _ = open_scenario(F22)
    ob = scenario.dynamic_obstacles[0]
    pts = np.array([s.position for s in ob.prediction.trajectory.state_list])
    ori = np.array([s.orientation for s in ob.prediction.trajectory.state_list])
    x, y = rec22.frame.to_road(pts)
    psi = rec22.frame.heading(pts, ori)
    back, ori_back = road_to_scenario(rec22.frame, x, y, psi, smooth=False)
    np.testing.assert_allclose(back, pts, atol=1e-9)
    np.testing.assert_allclose(np.angle(np.exp(1j * (ori_back - ori))), 0.0, atol=1e-9)
    # the export's smoothed boundary stays within its reported deviation of the loader's
    sm, _, dev = smooth_boundary(rec22.frame)
    assert 0.0 < dev < 0.1
    back_s, _ = road_to_scenario(rec22.frame, x, y, psi, smooth=True)
    assert np.max(np.linalg.norm(back_s - pts, axis=1)) <= dev + 1e-9


def test_planning_tasks_classify_start_and_goal_lanes(rec22):
    (t22,) = planning_tasks(F22, rec=rec22)
    assert t22["eligible"] and t22["start_lane"] == 7 and t22["goal_lane"] == 2
    assert t22["target_lane"] == 5 and t22["lane_changes_to_goal"] == 4
    rs = t22["replay"]
    assert rs.frame_start == 0 and rs.frame_end == t22["goal_time"][1] == 166
    # one selection of interacting vehicles: at most three, in lane 5, front to back
    assert 1 <= len(rs.interacting) <= 3
    assert all(int(tr.lane[0]) == 5 for tr in rs.interacting if tr.frames[0] == 0)
    (t12,) = planning_tasks(F12)
    assert not t12["eligible"] and "starts in lane 3" in t12["reason"]


def test_checker_sees_a_collision_and_a_road_departure(rec22):
    """An ego placed on a recorded vehicle collides with it; shifted 30 m sideways it
    leaves the road; on its own recorded path (that vehicle excluded) neither."""
    scenario, _ = open_scenario(F22)
    tr = rec22.tracks[int(scenario.dynamic_obstacles[5].obstacle_id)]
    ego = np.column_stack([tr.x, tr.y, tr.v, tr.psi])[:20]
    traj = ks_trajectory(rec22.frame, ego, int(tr.frames[0]), 0.1)
    own = check_trajectory(scenario, traj, 4.0, 1.8, 0.1, feasibility=False)
    assert not own["collision_free"] and tr.vehicle_id in own["collided_with"]
    assert own["collision_step"] == int(tr.frames[0])
    alone = check_trajectory(scenario, traj, 4.0, 1.8, 0.1, feasibility=False,
                             exclude_obstacles=[tr.vehicle_id])
    assert tr.vehicle_id not in alone["collided_with"]
    off = ego.copy()
    off[:, 1] -= 30.0
    far = check_trajectory(scenario, ks_trajectory(rec22.frame, off, int(tr.frames[0]), 0.1),
                           4.0, 1.8, 0.1, feasibility=False)
    assert far["road_compliant"] is False and far["off_road_step"] == int(tr.frames[0])


def test_road_compliance_ignores_the_slivers_between_lanelets(rec22):
    """The recorded human of merge 22:679 crosses the lane-6/5 marking on the road (well
    before the auxiliary lane ends). The
    lanelet union has sliver holes along such markings; the verdict closes them, while
    the drivability checker's raw boundary (built from the union's inner contours too)
    is reported beside it."""
    scenario, _ = open_scenario(F22)
    tr = rec22.tracks[679]
    ego = np.column_stack([tr.x, tr.y, tr.v, tr.psi])
    crossing = (tr.y > 0.3) & (tr.y < 3.4) & (tr.x < rec22.road.merge_lane_end_x - 10.0)
    traj = ks_trajectory(rec22.frame, ego[crossing], int(tr.frames[crossing][0]), 0.1)
    c = check_trajectory(scenario, traj, tr.length, tr.width, 0.1, feasibility=False,
                         exclude_obstacles=[679])
    assert c["road_sliver_holes"] > 0
    assert c["road_compliant"] is True and c["off_road_step"] is None


def test_solve_writes_a_checked_solution(tmp_path):
    from commonroad.common.solution import CommonRoadSolutionReader, VehicleModel

    summary = solve_files([F25, F12], tmp_path, ("sampled",), "exact", plots=False,
                          echo=None)
    rows = {r["task"]: r for r in summary["rows"]}
    assert rows["USA_US101-12_1_T-1:pp308"]["outcome"] == "not_run"
    r = rows["USA_US101-25_1_T-1:pp452"]
    assert r["outcome"] == "success", r.get("cause")
    sol = CommonRoadSolutionReader.open(r["solution"])
    pps = sol.planning_problem_solutions[0]
    assert pps.planning_problem_id == 452 and pps.vehicle_model == VehicleModel.KS
    states = pps.trajectory.state_list
    assert states[0].time_step == 0 and len(states) == r["executed_steps"][1] + 1
    c = r["cr_checks"]
    assert c["feasible"] and c["collision_free"] and c["road_compliant"]
    assert r["disagreements"] == []
    # the goal (lane 4, time steps 57-67) is two lane changes away and after the merge
    assert r["goal_lane"] == 4 and r["goal_reached"] is False
    assert (tmp_path / "summary.csv").read_text().count("\n") == 3


def test_cli_solve_lists_problems_that_are_not_forced_merges(tmp_path):
    import json

    from lfgc_opt.cli import main

    rc = main(["commonroad", "solve", str(F12), "--out", str(tmp_path), "--no-plots"])
    assert rc == 0
    rows = json.loads((tmp_path / "summary.json").read_text())["rows"]
    assert [(r["task"], r["outcome"]) for r in rows] == [("USA_US101-12_1_T-1:pp308",
                                                          "not_run")]
