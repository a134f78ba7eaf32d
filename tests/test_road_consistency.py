"""The controller checks that its policy and refiner use its road, and the simulated world
that the scenario (and the drivers' game) use the controller's (issue 13:
``lfgc_opt.road.require_same_road``)."""

from __future__ import annotations

import pytest

from lfgc_opt.config import LFGCConfig
from lfgc_opt.controller import Observation, SampledLFGC
from lfgc_opt.policies import ExactGamePolicy
from lfgc_opt.road import MergeRoad, require_same_road
from lfgc_opt.sim.scenarios import leader_follower_scenario
from lfgc_opt.sim.simulator import Scenario, World, run_episode
from lfgc_opt.validation import LFGCInputError

CFG = LFGCConfig()
ROAD = MergeRoad()


@pytest.mark.parametrize(("field", "value", "needle"), [
    ("lane_width", 3.5, "lane_width 3.5 (policy) vs 3.7 (controller)"),
    ("accel_lane_end", 250.0, "accel_lane_end 250.0 (policy) vs 300.0 (controller)"),
    ("merge_start_x", 100.0, "merge_start_x 100.0 (policy) vs None (controller)"),
    ("n_main_lanes", 3, "n_main_lanes 3 (policy) vs 2 (controller)"),
])
def test_sampled_controller_refuses_a_policy_for_another_road(field, value, needle):
    other = MergeRoad(**{field: value})
    with pytest.raises(LFGCInputError) as info:
        SampledLFGC(CFG, ROAD, ExactGamePolicy(CFG, other))
    msg = str(info.value)
    assert msg == f"SampledLFGC: the policy's road differs from the controller's: {needle}"


def test_every_differing_field_is_named():
    other = MergeRoad(lane_width=3.5, accel_lane_end=250.0)
    with pytest.raises(LFGCInputError, match="lane_width 3.5 .*; accel_lane_end 250.0"):
        SampledLFGC(CFG, ROAD, ExactGamePolicy(CFG, other))


def test_an_equal_road_object_and_a_policy_without_road_are_accepted():
    ctrl = SampledLFGC(CFG, MergeRoad(accel_lane_end=250.0),
                       ExactGamePolicy(CFG, MergeRoad(accel_lane_end=250.0)))
    assert ctrl.road == ctrl.policy.road and ctrl.road is not ctrl.policy.road

    class NoRoad(ExactGamePolicy):  # e.g. a user's predictor that keeps no road
        def __init__(self):
            super().__init__(CFG, ROAD)
            del self.road

    SampledLFGC(CFG, MergeRoad(accel_lane_end=250.0), NoRoad())
    require_same_road(ROAD, None, "x", "y")  # nothing to compare


def test_refined_controller_refuses_a_refiner_for_another_road():
    pytest.importorskip("casadi")
    from lfgc_opt.refine.refiner import TrajectoryRefiner
    from lfgc_opt.refine.variants import RefinedLFGC

    sampled = SampledLFGC(CFG, ROAD)
    refiner = TrajectoryRefiner(CFG, MergeRoad(accel_lane_end=200.0), warmup=False)
    with pytest.raises(LFGCInputError) as info:
        RefinedLFGC(sampled, refiner)
    assert str(info.value) == ("RefinedLFGC: the refiner's road differs from the "
                               "controller's: accel_lane_end 200.0 (refiner) vs 300.0 "
                               "(controller)")


def test_registry_builds_no_controller_with_a_mismatched_policy():
    from lfgc_opt.registry import make_controller

    wrong = ExactGamePolicy(CFG, MergeRoad(lane_width=4.0))
    for name in ("sampled", "frozen-belief"):
        with pytest.raises(LFGCInputError, match="lane_width 4.0 \\(policy\\) vs 3.7"):
            make_controller(name, CFG, ROAD, wrong)


def test_run_episode_refuses_a_scenario_on_another_road():
    sc = leader_follower_scenario("b")
    ctrl = SampledLFGC(CFG, MergeRoad(accel_lane_end=sc.road.accel_lane_end - 50.0))
    with pytest.raises(LFGCInputError) as info:
        run_episode(sc, ctrl, CFG)
    assert str(info.value) == (
        f"World: the scenario's road differs from the controller's: accel_lane_end "
        f"{sc.road.accel_lane_end!r} (scenario) vs {sc.road.accel_lane_end - 50.0!r} "
        f"(controller)")


def test_world_refuses_drivers_playing_the_game_on_another_road():
    sc = leader_follower_scenario("b")
    with pytest.raises(LFGCInputError, match="World: the driver policy's road differs from "
                                             "the scenario's: lane_width 3.0"):
        World(sc, CFG, SampledLFGC(CFG, sc.road),
              ExactGamePolicy(CFG, MergeRoad(lane_width=3.0,
                                             accel_lane_end=sc.road.accel_lane_end)))


def test_a_controller_without_road_is_not_checked():
    """Any object with step()/reset() may drive the ego (the documented contract); only
    a road it declares is compared."""
    sc = leader_follower_scenario("d")
    sc = Scenario(sc.name, sc.ego_x, sc.ego_v, sc.vehicles, sc.road, duration=1.0)
    inner = SampledLFGC(CFG, sc.road)

    class Bare:
        def reset(self):
            inner.reset()

        def step(self, obs: Observation):
            return inner.step(obs)

    assert run_episode(sc, Bare(), CFG).summary()["steps"] > 0
