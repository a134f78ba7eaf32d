"""Stress families of the scenario generator (issue 10, item 8): seeded, feasible, what
their documentation says, runnable by the campaign runner from their config files."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from lfgc_opt.campaign import EpisodeSpec
from lfgc_opt.config import LFGCConfig
from lfgc_opt.experiments.baselines import RuleBasedMerger
from lfgc_opt.experiments.campaign_episode import episode_fn, split_params
from lfgc_opt.sim.generator import (
    FAMILIES,
    ScenarioRanges,
    feasibility_problems,
    generate_scenario,
    scenario_from_params,
    scenario_to_params,
)
from lfgc_opt.sim.simulator import run_episode
from lfgc_opt.validation import LFGCInputError

CFG = LFGCConfig()
CONFIGS = Path(__file__).resolve().parents[1] / "experiments" / "configs"
STRESS = ("weaving", "dense_slow", "trucks", "noise")


@pytest.mark.parametrize("family", FAMILIES)
def test_family_reproducible_from_its_seed_and_feasible(family):
    for seed in range(40):
        a = generate_scenario(seed, family=family)
        assert a == generate_scenario(seed, family=family)
        assert a == generate_scenario(seed, ScenarioRanges.preset(family))
        assert feasibility_problems(a, CFG) == []
        # the ego can stay in its lane and stop before the end at -4 m/s^2
        room = a.road.accel_lane_end - (a.ego_x + 2.5)
        assert room >= a.ego_v * 1.0 + a.ego_v**2 / 8.0 + 2.0
        p = json.loads(json.dumps(scenario_to_params(a)))
        assert scenario_from_params(p) == a
    assert generate_scenario(1, family=family) != generate_scenario(2, family=family)


def test_default_family_is_the_unchanged_default():
    assert ScenarioRanges.preset("default") == ScenarioRanges()
    assert generate_scenario(7, family="default") == generate_scenario(7)


def test_weaving_family_has_weavers_ahead_and_behind_and_slow_lane0_cars():
    kinds = {"ahead": 0, "behind": 0, "lane0": 0, "lane0_merging": 0}
    for seed in range(100):
        s = generate_scenario(seed, family="weaving")
        weavers = [v for v in s.vehicles if v.lane == 1 and v.lane_change_to == 0]
        assert 1 <= len(weavers) <= 2
        for w in weavers:
            assert w.driver == "idm" and w.interacting
            assert 0.5 <= w.lane_change_at <= 4.0 and 3.0 <= w.lane_change_duration <= 5.0
            kinds["ahead" if w.x > s.ego_x else "behind"] += 1
        for v in s.vehicles:
            if v.lane == 0:
                assert v.x > s.ego_x and v.driver == "idm" and not v.interacting
                assert 2.0 - 1e-9 <= s.ego_v - v.v <= 8.0 + 1e-9 or v.v == 5.0
                assert v.v0 == v.v  # a slow car keeps its own speed
                kinds["lane0"] += 1
                kinds["lane0_merging"] += v.lane_change_to == 1
    assert min(kinds.values()) > 5, kinds


def test_dense_slow_family_ranges():
    dens = []
    for seed in range(100):
        s = generate_scenario(seed, family="dense_slow")
        assert 120.0 <= s.road.accel_lane_end <= 220.0
        assert 12.0 <= s.ego_v <= 22.0
        lane1 = sorted(v.x for v in s.vehicles if v.lane == 1)
        assert all(10.0 <= v.v <= 16.0 for v in s.vehicles)
        dens.append((len(lane1) - 1) / (lane1[-1] - lane1[0]) * 1000.0)
    # ~30 vehicles per km in the target lane (centre spacing 5 m + 15..40 m gaps)
    assert 25.0 <= np.median(dens) <= 40.0, np.median(dens)


def test_trucks_family_sizes():
    n, trucks = 0, 0
    for seed in range(100):
        for v in generate_scenario(seed, family="trucks").vehicles:
            n += 1
            if v.length is not None:
                trucks += 1
                assert 10.0 <= v.length <= 18.0 and v.width == 2.5
    assert 0.25 <= trucks / n <= 0.45


def test_noise_family_is_the_default_with_noise():
    r = ScenarioRanges.preset("noise")
    assert r.measurement_noise == (0.3, 0.3)
    assert generate_scenario(3, r).vehicles == generate_scenario(3).vehicles


def test_unknown_family_names_the_valid_ones():
    with pytest.raises(LFGCInputError, match="weaving"):
        generate_scenario(0, family="rush_hour")
    with pytest.raises(LFGCInputError, match="weaving"):
        ScenarioRanges.preset("rush_hour")


@pytest.mark.parametrize("family", STRESS)
def test_config_file_is_the_preset(family):
    raw = json.loads((CONFIGS / f"stress_{family}.json").read_text())
    params = dict(raw["scenario"])
    ranges, _ = split_params(params)
    assert ranges == ScenarioRanges.preset(family)


def test_simulated_vehicles_never_collide_among_themselves_in_the_weaving_family():
    # a rule-based ego (cheap) over 15 seeds: no collision between highway vehicles
    for seed in range(15):
        s = generate_scenario(seed, family="weaving")
        r = run_episode(s, RuleBasedMerger(CFG, s.road), CFG)
        assert r.info["end_reason"] != "vehicles", (seed, r.info["collided_with"])


@pytest.mark.parametrize("family", STRESS)
def test_smoke_episode_per_family(family):
    raw = json.loads((CONFIGS / f"stress_{family}.json").read_text())
    params = {**raw["scenario"], "duration": 6.0}
    row = episode_fn(EpisodeSpec(f"lfgc-{family}", "lfgc", 3, params))
    assert row["outcome"] in ("success", "fail_to_merge", "collision", "road_departure",
                              "infeasible_motion")
    assert row["steps"] == 6 or row["outcome"] != "fail_to_merge"
    json.dumps(row, allow_nan=False)
