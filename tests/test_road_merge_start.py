"""MergeRoad.merge_start_x: leaving the acceleration lane only after it (issue 12, item 4)."""

from __future__ import annotations

import numpy as np
import pytest

from lfgc_opt import LFGCConfig, MergeRoad, SampledLFGC, Scenario, run_episode
from lfgc_opt.config import VehicleGeometry
from lfgc_opt.validation import LFGCInputError

HL, HW = VehicleGeometry().c_half  # 4.0 x 1.25


def test_marker_before_merge_start_is_an_edge():
    road = MergeRoad(merge_start_x=100.0)
    qy = road.merge_boundary_y  # 1.85
    # Straddling the marker: off the road before x = 100 (front 4 m ahead of the centre),
    # on the road once the whole box is past it.
    assert not road.box_on_road(50.0, qy, 0.0, HL, HW)
    assert not road.box_on_road(103.9, qy, 0.0, HL, HW)
    assert road.box_on_road(104.1, qy, 0.0, HL, HW)
    # Entirely on either side of the marker: on the road anywhere.
    assert road.box_on_road(50.0, 0.0, 0.0, HL, HW)
    assert road.box_on_road(50.0, 3.7, 0.0, HL, HW)
    # Touching the marker from below (y + 1.25 = 1.85) is not straddling it.
    assert road.box_on_road(50.0, qy - HW, 0.0, HL, HW)
    # Without the field the marker never counts.
    assert MergeRoad().box_on_road(50.0, qy, 0.0, HL, HW)


@pytest.mark.parametrize("bad", [float("nan"), 300.0, 400.0])
def test_merge_start_x_validated(bad):
    with pytest.raises(LFGCInputError, match="merge_start_x"):
        MergeRoad(merge_start_x=bad)


def _crossing_x(result, road):
    """x of the ego's centre at the first sample whose footprint box reaches past the
    lane marker (the ego starts leaving the acceleration lane)."""
    g = VehicleGeometry()
    x, y, psi = result.ego[:, 0], result.ego[:, 1], result.ego[:, 3]
    ey = 0.5 * g.length * np.abs(np.sin(psi)) + 0.5 * g.width * np.abs(np.cos(psi))
    ex = 0.5 * g.length * np.abs(np.cos(psi)) + 0.5 * g.width * np.abs(np.sin(psi))
    k = int(np.argmax(y + ey > road.merge_boundary_y))
    return x[k] - ex[k]


def test_no_candidate_leaves_the_lane_before_merge_start():
    """On an empty road the controller changes lanes at once (x ~ 0-25 m); with a merge
    start at 120 m its chosen plans wait: the footprint first crosses the marker with its
    rear past 120 m, and the merge still succeeds."""
    cfg = LFGCConfig()
    free = MergeRoad(accel_lane_end=300.0)
    gated = MergeRoad(accel_lane_end=300.0, merge_start_x=120.0)
    res_free = run_episode(Scenario("free", 0.0, 25.0, (), road=free),
                           SampledLFGC(cfg, free), cfg)
    res = run_episode(Scenario("gated", 0.0, 25.0, (), road=gated), SampledLFGC(cfg, gated),
                      cfg, keep_diagnostics=True)
    assert res_free.outcome == "success" and _crossing_x(res_free, free) < 120.0 - 50.0
    assert res.outcome == "success"
    # The rear of the world-axis box (conservative: c-zone margins not even needed)
    # is past the merge start when the body first reaches over the marker.
    assert _crossing_x(res, gated) >= 120.0 - 1e-6
    assert not any(d.fallback for d in res.diagnostics)


@pytest.mark.parametrize("road_margin", [(0.0, 0.0), None])
@pytest.mark.parametrize("x0", [0.0, 60.0, 100.0])
def test_every_feasible_candidate_respects_merge_start(x0, road_margin):
    """All candidates marked feasible keep their road box (at every 0.1 s sample) off the
    marker while any part of it is before the merge start: the footprint by default
    (``VehicleGeometry.road_margin`` = (0, 0)), the c-zone with ``road_margin=None``."""
    from dataclasses import replace

    from lfgc_opt import Observation, build_ego_library, initial_ego_state

    cfg = LFGCConfig()
    cfg = replace(cfg, geometry=replace(cfg.geometry, road_margin=road_margin))
    HL, HW = cfg.geometry.road_half
    road = MergeRoad(merge_start_x=120.0)
    ctrl = SampledLFGC(cfg, road)
    ego = initial_ego_state(x0, 0.0, 25.0)
    plan = ctrl.step(Observation(time=0.0, ego=ego))
    feasible = plan.diagnostics.feasible
    fine = build_ego_library(ego, cfg.library, road, dt=cfg.library.dt_fine)
    x, y, psi = fine.x[0], fine.y[0], fine.heading[0]
    ex = HL * np.abs(np.cos(psi)) + HW * np.abs(np.sin(psi))
    ey = HL * np.abs(np.sin(psi)) + HW * np.abs(np.cos(psi))
    straddles = (x - ex < 120.0) & (y + ey > road.merge_boundary_y + 1e-9)
    assert feasible.any()
    assert not straddles[feasible].any()
    # Lane changes are among the feasible plans once the start is within reach.
    changes_lane = (y[:, -1] > road.merge_boundary_y)
    assert changes_lane[feasible].any() == (x0 >= 60.0)
