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
    rear_axle_heading,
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


def test_rear_axle_heading_by_hand():
    """The KS heading that keeps the rear axle from slipping, by hand. A centre point on a
    circle of radius R = 40 m at v = 20 m/s pulls the rear axle (b = 1.42 m behind it) on
    the circle of radius sqrt(R^2 - b^2): the heading trails the course by
    beta = asin(b / R), turns at v / R and the rear axle's speed is v cos(beta). On a
    straight line the heading is the course."""
    R, v, b = 40.0, 20.0, 1.42
    t = np.arange(0.0, 3.0 + 1e-9, 0.1)
    ang = v / R * t
    pos = np.column_stack([R * np.sin(ang), R * (1 - np.cos(ang))])  # course = ang
    beta = np.arcsin(b / R)
    psi, rate, vr = rear_axle_heading(t, pos, psi0=-beta, b=b)
    # the ends of the spline (not-a-knot) deviate slightly; the interior is exact
    np.testing.assert_allclose(psi[2:-2], ang[2:-2] - beta, atol=2e-4)
    np.testing.assert_allclose(rate[2:-2], v / R, rtol=1e-3)
    np.testing.assert_allclose(vr[2:-2], v * np.cos(beta), rtol=1e-4)
    line = np.column_stack([25.0 * t, 0.5 * 25.0 * t])  # course atan(0.5)
    psi_l, rate_l, vr_l = rear_axle_heading(t, line, psi0=np.arctan(0.5), b=b)
    np.testing.assert_allclose(psi_l, np.arctan(0.5), atol=1e-9)
    np.testing.assert_allclose(vr_l, 25.0 * np.hypot(1, 0.5), rtol=1e-9)


def test_ks_export_is_feasible_unless_the_steering_jumps(rec22):
    """ks_trajectory on a straight drive at 20 m/s in lane 5 (road frame): the drivability
    checker accepts the states. The same drive turning at step 10, tangentially, onto a
    circle of R = 12 m needs the steering to jump by about atan(2.58 / 12) = 0.21 rad,
    five times what the BMW 320i's 0.4 rad/s steering rate gives in one 0.1 s step:
    rejected there."""
    v, n, x0 = 20.0, 30, 60.0
    W = rec22.road.lane_width
    s = v * 0.1 * np.arange(n)
    ego = np.column_stack([x0 + s, np.full(n, W), np.full(n, v), np.zeros(n)])
    scenario = open_scenario(F22)[0]
    c = check_trajectory(scenario, ks_trajectory(rec22.frame, ego, 0, 0.1), 5.0, 2.0, 0.1)
    assert c["feasible"] is True
    swerve = ego.copy()
    Rs, k = 12.0, np.arange(n - 10)
    ang = v * 0.1 * k / Rs
    swerve[10:, 0] = ego[10, 0] + Rs * np.sin(ang)
    swerve[10:, 1] = W - Rs * (1 - np.cos(ang))
    swerve[10:, 3] = -ang
    bad = check_trajectory(scenario, ks_trajectory(rec22.frame, swerve, 0, 0.1), 5.0, 2.0, 0.1)
    assert bad["feasible"] is False and 8 <= bad["infeasible_step"] <= 11


def test_road_past_the_cut_of_the_map_is_not_judged(rec22):
    """US101-22's lanes all end at the cut of the recording. An ego driving on in lane 5
    past it is not off the road (the part beyond the cut is not judged, and its first
    step is reported); the same ego 30 m to the left of the road beyond the cut is off
    the road, and so is an ego beside the road before the cut."""
    scenario, _ = open_scenario(F22)
    end = float(rec22.frame.b_x[-1] - rec22.frame.x0)
    W = rec22.road.lane_width
    x = np.arange(end - 30.0, end + 30.0, 2.0)
    n = len(x)
    lane5 = np.column_stack([x, np.full(n, W), np.full(n, 20.0), np.zeros(n)])
    c = check_trajectory(scenario, ks_trajectory(rec22.frame, lane5, 0, 0.1), 5.0, 2.0, 0.1,
                         feasibility=False)
    k_past = int(np.flatnonzero(x + 2.5 > end + 0.1)[0])
    assert c["road_compliant"] is True and c["off_road_step"] is None
    assert abs(c["beyond_map_step"] - k_past) <= 1
    wide = lane5.copy()
    wide[:, 1] += 30.0
    w = check_trajectory(scenario, ks_trajectory(rec22.frame, wide, 0, 0.1), 5.0, 2.0, 0.1,
                         feasibility=False)
    assert w["road_compliant"] is False and w["off_road_step"] == 0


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
