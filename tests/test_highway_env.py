"""highway-env integration (optional extra; skipped when highway-env is not installed).

The end-to-end episode (LFGC and highway-env's own merging vehicle on one seed) is the
documentation's example, run by tests/test_docs_integration.py; here the mapping."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("highway_env")

from lfgc_opt.integrations import highway_env as H  # noqa: E402
from lfgc_opt.interface import EgoMeasurement  # noqa: E402


def test_ramp_is_straightened_onto_the_merge_lane():
    _, road, _, _ = H.make_road(H.EpisodeSpec(seed=0, density=10.0))
    for x in (50.0, 160.0, 175.0, 229.0):
        lane = H.ramp_lane(road, x)
        s = x - lane.start[0]  # the lanes' longitudinal coordinate runs along x
        p = lane.position(s, 0.5)  # 0.5 m right of the ramp's centre line
        assert p[0] == pytest.approx(x)
        y, psi, kappa = H.straighten(road, float(p[0]), float(p[1]),
                                     float(lane.heading_at(s)) + 0.02)
        assert y == pytest.approx(H.MERGE_LANE_Y + 0.5, abs=1e-6)
        assert psi == pytest.approx(0.02, abs=1e-9)
        assert (kappa == 0.0) == (x < H.RAMP_SINE_START_X)
    # The sine section: y = 11.25 - 3.25 sin(pi/2 + pi (x - 150) / 80) has curvature
    # 3.25 (pi / 80)^2 = 0.0050 1/m at its ends (of opposite signs) and ~0 mid-way.
    y151 = float(H.ramp_lane(road, 151.0).position(1.0, 0.0)[1])
    _, _, k_start = H.straighten(road, 151.0, y151, 0.0)
    assert abs(k_start) == pytest.approx(3.25 * (np.pi / 80) ** 2, rel=0.02)
    assert H.straighten(road, 250.0, 7.3, 0.1) == (7.3, 0.1, 0.0)


def test_road_facts_are_set():
    _, road, traffic, _ = H.make_road(H.EpisodeSpec(seed=1, density=20.0))
    limits = {lane.speed_limit for lanes in road.network.graph.values()
              for ll in lanes.values() for lane in ll}
    assert limits == {H.SPEED_LIMIT}
    assert road.neighbour_vehicles_connected_lanes
    (obstacle,) = road.objects
    np.testing.assert_allclose(obstacle.position, [H.OBSTACLE_X, H.MERGE_LANE_Y])
    assert all(v.position[1] in (0.0, H.TARGET_LANE_Y) for v in traffic)


def test_traffic_density():
    """density 20 veh/km/lane: gaps 15 m + Exp(35 m), mean 50 m -> ~9.2 vehicles per lane
    on the 460 m road (mean over 10 seeds within +-1.5, ~3 standard errors)."""
    counts = [len(H.make_road(H.EpisodeSpec(seed=s, density=20.0))[2]) for s in range(10)]
    assert np.mean(counts) / 2 == pytest.approx(460 / 50, abs=1.5)


def networks_take_4m_lanes() -> bool:
    """Whether the shipped networks accept merge-v0's 4 m lanes (lane-normalised networks
    do; the 3.7 m-only ones need the lateral scaling)."""
    from lfgc_opt import LFGCConfig, MergeRoad
    from lfgc_opt.refine.variants import default_policy

    try:
        default_policy(LFGCConfig(), MergeRoad(lane_width=4.0), "learned")
    except Exception:  # noqa: BLE001
        return False
    return True


def test_controller_mapping():
    import warnings

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        mc = H.make_controller()
    scaled = any("lateral coordinates scaled by 3.7/4" in str(w.message) for w in caught)
    assert scaled == (not networks_take_4m_lanes())
    road, frame = mc.road, mc.frame
    assert road.lane_width == (3.7 if scaled else H.LANE_WIDTH)
    assert road.merge_start_x == H.MERGE_START_X and road.accel_lane_end == H.OBSTACLE_X - 1
    assert (frame.y0, frame.y_sign) == (H.MERGE_LANE_Y, -1)
    assert frame.lateral_scale == pytest.approx(road.lane_width / H.LANE_WIDTH)
    # highway lane 1 (y = 4) is the planning target lane; lane 0 (y = 0) is lane 2.
    s = mc.planning_state(0.0, EgoMeasurement(100.0, H.TARGET_LANE_Y, 25.0))
    assert int(road.lane_of(s[1])) == road.target_lane
    s = mc.planning_state(0.0, EgoMeasurement(100.0, 0.0, 25.0))
    assert int(road.lane_of(s[1])) == 2


def test_controller_mismatch_other_than_lane_width_is_reported_once():
    """Networks that refuse the configuration for another reason than the lane width
    (here the s-zone weight 30 instead of the trained 100) are not retried on 3.7 m
    lanes: one error naming the mismatch, not a second one raised while handling it."""
    from dataclasses import replace

    from lfgc_opt import LFGCConfig
    from lfgc_opt.learning.learned import ModelFileError

    cfg = LFGCConfig()
    cfg = replace(cfg, reward=replace(cfg.reward, w_szone=30.0))
    if not networks_take_4m_lanes():
        pytest.skip("3.7 m-only networks: the lane width is part of the mismatch")
    with pytest.raises(ModelFileError, match="reward.weights") as err:
        H.make_controller(cfg=cfg)
    assert err.value.__context__ is None


def test_no_accel_predictions_cap_the_wrapped_policy_at_zero():
    """NoAccelerationPolicy: min(base, 0) for both roles (a stub base answering -4, 0, +2
    gives -4, 0, 0); make_controller wraps the learned predictor with it on request and
    names a bad choice."""
    from lfgc_opt.game import PAIR_DIM
    from lfgc_opt.policies import Policy

    class Stub(Policy):
        def choose(self, pair_states, role):
            return np.zeros(len(pair_states), dtype=int)

        def first_controls(self, leader_pairs, follower_pairs):
            return np.array([-4.0, 0.0, 2.0]), np.array([2.0, -4.0, 0.0])

    mc = H.make_controller()
    wrapped = H.NoAccelerationPolicy(Stub(mc.cfg, mc.road))
    a_l, a_f = wrapped.first_controls(np.zeros((3, PAIR_DIM)), np.zeros((3, PAIR_DIM)))
    np.testing.assert_array_equal(a_l, [-4.0, 0.0, 0.0])
    np.testing.assert_array_equal(a_f, [0.0, -4.0, 0.0])
    mc2 = H.make_controller(prediction="no-accel")
    assert isinstance(mc2.controller.policy, H.NoAccelerationPolicy)
    with pytest.raises(H.LFGCInputError, match="'constant'"):
        H.make_controller(prediction="constant")


def test_doc_example_merges_when_drivers_are_not_predicted_to_accelerate():
    """The diagnosis of the documentation example's fail_to_merge (docs/integration.md):
    seed 0 at 20 veh/km/lane with the game's predictions stops before the barrier; with
    the interacting drivers' predicted accelerations capped at 0 -- highway-env's IDM
    drivers follow their leaders at ~18 m/s instead of accelerating as the game's drivers
    do -- the same episode merges in the merge section, with no crash and a positive
    bumper gap to every vehicle in the ego's lane."""
    res = H.run_episode(H.EpisodeSpec(seed=0, density=20.0), "lfgc",
                        H.make_controller(prediction="no-accel"))
    assert res.outcome == "success" and res.collided_with == []
    assert H.MERGE_START_X <= res.merge_x < H.OBSTACLE_X - 1.0
    assert not res.left_ramp_early and res.min_gap > 0


@pytest.mark.parametrize("seed", [9, 79])
def test_a_swerve_at_a_crawl_ends_stopped_not_in_the_barrier_or_traffic(seed):
    """30 veh/km/lane (session 14). Seed 9: at t = 11.4 s the tracker has turned the ego
    0.36 rad at 1.8 m/s just after a lane change began, and no candidate is drivable;
    seed 79: the same at t = 13.3 s (0.58 m/s sideways at 1.4 m/s). The fallback took the
    objective's accelerating plans, and the ego crept into the barrier at 15.3 s (9) or
    changed lanes at 3-5 m/s into a car (79, 15.7 s). With the merge room lost ranked
    before the objective (`_Scores.fallback_keys`) it brakes, stops in the merge lane and
    waits: no collision."""
    res = H.run_episode(H.EpisodeSpec(seed=seed, density=30.0), "lfgc", H.make_controller())
    assert res.outcome in ("success", "fail_to_merge"), res.outcome
    assert res.collided_with == []


@pytest.mark.xfail(strict=True, reason=(
    "known limitation (docs/design.md, 'Known limitations', session 14): a stale 'lane "
    "change under way' state creeps towards the end, a room-relaxed abort@0 accelerates to "
    "4 m/s, the tracker swerves, every emergency stop is undrivable and the drivable "
    "plans strike the barrier (seed 57 at 29.4 s, seed 147 at 20.2 s)"))
@pytest.mark.parametrize("seed", [57, 147])
def test_creeping_in_a_stale_lane_change_ends_stopped_not_in_the_barrier(seed):
    res = H.run_episode(H.EpisodeSpec(seed=seed, density=30.0), "lfgc", H.make_controller())
    assert res.collided_with == []
