"""Room to merge from rest (issue 10, session 7; docs/design.md "Room to merge from rest").

Before session 7 the dense_slow family failed to merge in ~11 % of its episodes: the
waiting ego stopped 4-5 m before the lane end, from where no lane change is drivable, and
no lane change from rest was feasible anyway (the turned c-zone's rear corner left the
road). Three changes, each checked here by hand and end to end:

- ``ControllerConfig.merge_room``: the waiting states of a candidate must be able to stop
  that far before the end (:func:`lfgc_opt.controller.stop_margins`);
- ``VehicleGeometry.road_margin``: the road edges are tested with the footprint
  (:func:`lfgc_opt.reward.road_status`), the lane end still with the c-zone;
- :func:`lfgc_opt.dynamics.longitudinal_step`: braking never raises the speed of a vehicle
  below the highway floor (a stopped yielding car was predicted at 8 m/s).
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from lfgc_opt.config import LFGCConfig, VehicleGeometry
from lfgc_opt.controller import Observation, SampledLFGC, lateral_plan_names, stop_margins
from lfgc_opt.dynamics import longitudinal_step
from lfgc_opt.reward import road_status
from lfgc_opt.road import MergeRoad
from lfgc_opt.sim.simulator import Scenario, run_episode

CFG = LFGCConfig()
ROAD = MergeRoad(accel_lane_end=200.0)
#: the defaults before session 7
OLD = replace(CFG, controller=replace(CFG.controller, merge_room=0.0),
              geometry=replace(CFG.geometry, road_margin=None))


# ---------------------------------------------------------------- longitudinal step
def test_braking_below_the_floor_keeps_the_speed_by_hand():
    # a car at 5 m/s under the 8 m/s highway floor brakes at 4 m/s^2 for 1 s: it keeps
    # 5 m/s (5 m), it is not lifted to the floor (8 m) as before
    x, v = longitudinal_step(0.0, 5.0, -4.0, 1.0, 8.0, 35.0)
    assert (float(x), float(v)) == (5.0, 5.0)
    # above the top speed the clip is unchanged (the networks' features use it): 40 -> 35
    x, v = longitudinal_step(0.0, 40.0, 2.0, 1.0, 8.0, 35.0)
    assert (float(x), float(v)) == (35.0, 35.0)
    # it may still accelerate from below the floor (5 -> 7 m/s, 6 m) ...
    x, v = longitudinal_step(0.0, 5.0, 2.0, 1.0, 8.0, 35.0)
    assert (float(x), float(v)) == pytest.approx((6.0, 7.0))
    # ... and within the limits the clip is unchanged: 10 m/s at -4 reaches 8 at 0.5 s,
    # x = 10 * 0.5 - 2 * 0.25 + 8 * 0.5 = 8.5 m
    x, v = longitudinal_step(0.0, 10.0, -4.0, 1.0, 8.0, 35.0)
    assert (float(x), float(v)) == pytest.approx((8.5, 8.0))


def test_braking_never_predicts_faster_than_keeping():
    rng = np.random.default_rng(0)
    v = rng.uniform(0.0, 35.0, 500)
    for dt in (0.1, 1.0):
        _, v_brake = longitudinal_step(0.0, v, -4.0, dt, 8.0, 35.0)
        x_brake, _ = longitudinal_step(0.0, v, -4.0, dt, 8.0, 35.0)
        x_keep, v_keep = longitudinal_step(0.0, v, 0.0, dt, 8.0, 35.0)
        x_acc, v_acc = longitudinal_step(0.0, v, 2.0, dt, 8.0, 35.0)
        assert (v_brake <= v_keep).all() and (v_keep <= v_acc).all()
        assert (x_brake <= x_keep + 1e-12).all() and (x_keep <= x_acc + 1e-12).all()


# ---------------------------------------------------------------- stop margins
def test_stop_overshoot_takes_a_margin_per_pose_by_hand():
    # rest at rest from x = 180 (c-zone front 184 m): 16 m before the 200 m end; with a
    # margin of 10 m the overshoot is 0, with 20 m it is 4 m
    out = ROAD.stop_overshoot(np.full(2, 180.0), np.zeros(2), np.zeros(2), np.zeros(2), 6.0,
                              (0.0, 0.0), CFG.geometry.c_half, margin=np.array([10.0, 20.0]))
    assert out == pytest.approx([0.0, 4.0])
    # the signed excess behind it: 184 - 200 = -16 m, -inf once merged (y = 5 m) or when
    # the resting point is certainly further than max_margin before the end
    ex = ROAD.resting_excess(np.array([180.0, 180.0, 100.0]), np.array([0.0, 5.0, 0.0]),
                             0.0, 0.0, 6.0, (0.0, 0.0), CFG.geometry.c_half, max_margin=20.0)
    assert ex[0] == pytest.approx(-16.0) and np.isneginf(ex[1:]).all()
    assert np.isneginf(ROAD.resting_excess(180.0, 0.0, 0.0, 0.0, 6.0, (0.0, 0.0),
                                           CFG.geometry.c_half, max_margin=10.0))


def test_stop_margins_by_hand():
    cfg = replace(CFG, controller=replace(CFG.controller, merge_room=16.0))
    # candidate 0 keeps the lane; candidate 1 starts a lane change at sample 2
    lc = np.array([[-1.0, -1.0, -1.0, -1.0, -1.0],
                   [-1.0, -1.0, 0.0, 1.0, 2.0]])
    far = np.array([100.0, 0, 20.0, 0, 0, 0, -1, 0])  # can brake long before the end
    m = stop_margins(far, lc, 40, cfg, ROAD)
    assert m.shape == (2, 40)
    assert (m[0] == 16.0).all()
    # fine samples 1..10 are followed by sample 1 (keeping): waiting; 11..40 by samples
    # 2..4, where the lane change is under way: the plain margin 0
    assert (m[1, :10] == 16.0).all() and (m[1, 10:] == 0.0).all()
    # an ego already past the point keeps what it still can: at rest at x = 190 its
    # c-zone front is at 194 m, 6 m before the end
    near = np.array([190.0, 0, 0.0, 0, 0, 0, -1, 0])
    assert stop_margins(near, lc, 40, cfg, ROAD)[0] == pytest.approx(np.full(40, 6.0))
    # at 20 m/s from x = 150: 154 + 400 / 8 = 204 m > 200 m: nothing left (0)
    fast = np.array([150.0, 0, 20.0, 0, 0, 0, -1, 0])
    assert (stop_margins(fast, lc, 40, cfg, ROAD) == 0.0).all()
    # off: the scalar stop margin
    assert stop_margins(far, lc, 40, OLD, ROAD) == 0.0


# ---------------------------------------------------------------- road box
def test_road_edges_use_the_footprint_and_the_end_the_c_zone_by_hand():
    # a car turned by 0.3 rad with its centre 0.1 m left of the acceleration-lane centre
    # (the right road edge at y = -1.85): footprint lowest corner 0.1 - 2.5 sin 0.3 -
    # 1.0 cos 0.3 = -1.594 (on the road); c-zone 0.1 - 4 sin 0.3 - 1.25 cos 0.3 = -2.276
    psi = 0.3
    assert 0.1 - 2.5 * np.sin(psi) - np.cos(psi) == pytest.approx(-1.594, abs=1e-3)
    edges, end_hit = road_status(50.0, 0.1, psi, CFG.geometry, ROAD)
    assert bool(edges) and not bool(end_hit)
    edges_old, _ = road_status(50.0, 0.1, psi, OLD.geometry, ROAD)
    assert not bool(edges_old)
    # the lane end: centre 3 m before it, straight: footprint clear (front at -0.5 m),
    # c-zone not (front at +1 m): the end barrier is still the c-zone's
    _, end_hit = road_status(197.0, 0.0, 0.0, CFG.geometry, ROAD)
    assert bool(end_hit)
    assert VehicleGeometry().road_half == (2.5, 1.0)
    assert VehicleGeometry(road_margin=None).road_half == VehicleGeometry().c_half


def test_a_lane_change_from_rest_is_feasible_where_the_waiting_ego_stops():
    # The waiting ego rests with its c-zone front merge_room = 16 m before the end, i.e.
    # its centre 20 m before it. From there a lane change beginning within 1 s is
    # feasible on an empty road; with the old road box none is, up to 25 m (only
    # change@2 / change@3, whose turn starts at speed, and those are postponed).
    def plans(cfg, gap):
        ctl = SampledLFGC(cfg, ROAD)
        ego = np.array([ROAD.accel_lane_end - gap, 0.0, 0.0, 0, 0, 0, -1, 0])
        d = ctl.step(Observation(time=0.0, ego=ego)).diagnostics
        names = lateral_plan_names(ego, cfg, ROAD)
        feas = d.feasible.reshape(len(names), -1).any(axis=1)
        return {n for n, f in zip(names, feas) if f and n.startswith("change")}
    soon = {"change@0", "change@1"}
    assert "change@1" in plans(CFG, 20.0)
    assert plans(CFG, 25.0) & soon
    assert not plans(OLD, 20.0) & soon
    assert not plans(OLD, 25.0) & soon


@pytest.mark.parametrize("gap", [16.0, 18.0])
def test_stopped_ego_16_to_18m_before_the_end_merges_into_a_free_lane(gap):
    # (from 20 m the old defaults merge too, from 14 m neither does)
    sc = Scenario(name="stopped", ego_x=ROAD.accel_lane_end - gap, ego_v=0.0, vehicles=(),
                  road=ROAD, duration=15.0)
    r = run_episode(sc, SampledLFGC(CFG, ROAD), CFG)
    assert r.outcome == "success"
    x, y = r.ego[:, 0], r.ego[:, 1]
    assert (np.diff(x) >= -1e-9).all()
    # the footprint stayed on the road throughout (the physical classifier: no departure)
    # and the ego left the acceleration lane before its end
    assert (y[x > ROAD.accel_lane_end - 2.5] > ROAD.merge_boundary_y + 1.0).all()
    r_old = run_episode(sc, SampledLFGC(OLD, ROAD), OLD)
    assert r_old.outcome != "success"


def blocked_then_free(n_train: int = 12):
    """A train of constant-speed cars at 10 m/s, 12 m apart (7 m bumper gaps: no merge),
    alongside the ego until its last car has passed (~16 s); then the target lane is
    free. Environment vehicles (constant-speed predictions): the stop point and the merge
    from rest are the controller's, not the game's (at rest the pair states leave the
    networks' domain and the exact game would cost ~1 s per step)."""
    from lfgc_opt.sim.scenario_spec import VehicleSpec

    cars = tuple(VehicleSpec(vehicle_id=k + 1, x=150.0 - 12.0 * k, v=10.0, lane=1,
                             driver="constant", interacting=False)
                 for k in range(n_train))
    return Scenario(name="blocked", ego_x=100.0, ego_v=12.0, vehicles=cars, road=ROAD,
                    duration=28.0)


def test_the_waiting_ego_stops_with_room_and_merges_once_the_lane_is_free():
    sc = blocked_then_free()
    r = run_episode(sc, SampledLFGC(CFG, ROAD), CFG)
    x, y, v = r.ego[:, 0], r.ego[:, 1], r.ego[:, 2]
    waiting = (y < ROAD.merge_boundary_y) & (v < 0.5)
    assert waiting.any()  # it had to stop
    front = x[waiting] + CFG.geometry.c_half[0]
    assert front.max() <= ROAD.accel_lane_end - CFG.controller.merge_room + 0.5
    assert r.outcome == "success"
    # the old defaults stop at the wall and never merge
    r_old = run_episode(sc, SampledLFGC(OLD, ROAD), OLD)
    xo, yo, vo = r_old.ego[:, 0], r_old.ego[:, 1], r_old.ego[:, 2]
    stopped = (yo < ROAD.merge_boundary_y) & (vo < 0.5)
    assert (xo[stopped] + CFG.geometry.c_half[0]).max() > ROAD.accel_lane_end - 5.0
    assert r_old.outcome != "success"


def test_the_refined_and_optimised_variants_keep_the_room():
    # RefineConfig.merge_room = None: the configuration's room (the NLP models the stop
    # rule since session 8, tests/test_refine_stop_rule.py); the optimised variant too
    # since session 9 (with 0 it collided in 2 of 100 dense_slow episodes); a number
    # replaces the room.
    from lfgc_opt.config import RefineConfig
    from lfgc_opt.registry import make_controller
    from lfgc_opt.validation import LFGCInputError

    ref = make_controller("refined-ipopt", CFG, ROAD, "exact")
    assert ref.cfg.controller.merge_room == CFG.controller.merge_room == 16.0
    assert ref.refiner.cfg.controller.merge_room == 16.0
    off = make_controller("refined-ipopt", CFG, ROAD, "exact",
                          refine_cfg=RefineConfig(merge_room=0.0))
    assert off.cfg.controller.merge_room == off.refiner.cfg.controller.merge_room == 0.0
    opt = make_controller("optimised", CFG, ROAD, "exact")
    assert opt.cfg.controller.merge_room == opt.nlp.cfg.controller.merge_room == 16.0
    assert make_controller("sampled", CFG, ROAD, "exact").cfg.controller.merge_room == 16.0
    with pytest.raises(LFGCInputError, match="merge_room"):
        RefineConfig(merge_room=-1.0)


def test_one_road_test_call_gives_the_footprint_edges_and_the_c_zone_end():
    # road_status is box_road_status with end_half: the same arrays as two separate calls
    rng = np.random.default_rng(7)
    x = rng.uniform(150.0, 205.0, 400)
    y = rng.uniform(-2.5, 9.5, 400)
    psi = rng.uniform(-0.5, 0.5, 400)
    edges, end_hit = road_status(x, y, psi, CFG.geometry, ROAD)
    np.testing.assert_array_equal(edges, ROAD.box_road_status(x, y, psi, 2.5, 1.0)[0])
    np.testing.assert_array_equal(end_hit, ROAD.box_road_status(x, y, psi, 4.0, 1.25)[1])
    assert edges.any() and (~edges).any() and end_hit.any() and (~end_hit).any()


def test_new_settings_are_validated_and_named():
    from lfgc_opt.config import ControllerConfig
    from lfgc_opt.experiments.campaign_episode import controller_config
    from lfgc_opt.validation import LFGCInputError

    with pytest.raises(LFGCInputError, match="ControllerConfig.merge_room"):
        ControllerConfig(merge_room=-1.0)
    with pytest.raises(LFGCInputError, match=r"VehicleGeometry.road_margin\[1\]"):
        VehicleGeometry(road_margin=(0.0, -0.5))
    # a campaign config file gives lists: they become tuples, also where the default is None
    cfg, _ = controller_config({"config": {"geometry": {"road_margin": [0.0, 0.4]}}})
    assert cfg.geometry.road_margin == (0.0, 0.4)
    assert cfg.geometry.road_half == (2.5, 1.2)
    hash(cfg)
