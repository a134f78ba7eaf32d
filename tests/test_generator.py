"""Random scenario generator: seeded, within its ranges, feasible, JSON round trip."""

from __future__ import annotations

import json

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from lfgc_opt.config import LFGCConfig
from lfgc_opt.controller import Observation
from lfgc_opt.sim.generator import (
    DRIVERS,
    NoisyObservations,
    ScenarioRanges,
    feasibility_problems,
    generate_scenario,
    min_merge_distance,
    scenario_from_params,
    scenario_to_params,
)
from lfgc_opt.sim.simulator import Scenario, VehicleSpec
from lfgc_opt.trajectories import initial_ego_state
from lfgc_opt.validation import LFGCInputError

seeds = st.integers(min_value=0, max_value=2**63 - 1)


def test_same_seed_same_scenario():
    assert generate_scenario(123) == generate_scenario(123)
    assert generate_scenario(123, n_interacting=(4, 4)) == generate_scenario(
        123, n_interacting=(4, 4))
    assert generate_scenario(123) != generate_scenario(124)


def test_generator_argument_draws_successive_scenarios():
    rng = np.random.default_rng(7)
    a, b = generate_scenario(rng), generate_scenario(rng)
    assert a != b
    rng2 = np.random.default_rng(7)
    assert generate_scenario(rng2) == a and generate_scenario(rng2) == b


@settings(max_examples=150, deadline=None)
@given(seed=seeds)
def test_ranges_respected(seed):
    r = ScenarioRanges()
    s = generate_scenario(seed)
    inter = [v for v in s.vehicles if v.interacting]
    env = [v for v in s.vehicles if not v.interacting]
    assert r.n_interacting[0] <= len(inter) <= r.n_interacting[1]
    assert r.n_environment[0] <= len(env) <= r.n_environment[1]
    assert r.ego_speed[0] <= s.ego_v <= r.ego_speed[1]
    assert s.ego_x == 0.0
    assert r.accel_lane_length[0] - 1e-6 <= s.road.accel_lane_end <= r.accel_lane_length[1] + 1e-6
    assert r.lead_offset[0] <= inter[0].x <= r.lead_offset[1]
    length = LFGCConfig().geometry.length
    for a, b in zip(inter, inter[1:]):  # numbered front to back, gaps in range
        gap = a.x - b.x - length
        assert r.gap[0] - 1e-9 <= gap <= r.gap[1] + 1e-9
    for v in s.vehicles:
        assert r.traffic_speed[0] <= v.v <= r.traffic_speed[1]
        assert v.driver in DRIVERS
        if v.driver.startswith("idm"):
            assert r.idm_T[0] <= v.T <= r.idm_T[1]
    assert all(v.lane == 1 for v in inter)
    # constant-speed drivers only at the front of the platoon
    assert all(v.driver != "constant" for v in inter[1:])
    assert all(v.driver in ("constant", "idm") for v in env)


@settings(max_examples=200, deadline=None)
@given(seed=seeds)
def test_no_initial_overlap_and_room_to_merge(seed):
    cfg = LFGCConfig()
    s = generate_scenario(seed, cfg=cfg)
    assert feasibility_problems(s, cfg) == []
    L = cfg.geometry.length
    for lane in {v.lane for v in s.vehicles}:
        xs = np.sort([v.x for v in s.vehicles if v.lane == lane])
        assert np.all(np.diff(xs) >= L + 2.0 - 1e-9)
    assert s.road.accel_lane_end - (s.ego_x + 0.5 * L) >= min_merge_distance(s.ego_v, cfg)


@settings(max_examples=50, deadline=None)
@given(seed=seeds, n=st.integers(1, 8), gap_lo=st.floats(0.0, 30.0))
def test_custom_ranges_feasible(seed, n, gap_lo):
    s = generate_scenario(seed, n_interacting=(n, n), gap=(gap_lo, gap_lo + 10.0),
                          n_environment=(2, 3))
    assert sum(v.interacting for v in s.vehicles) == n
    assert feasibility_problems(s) == []


def test_constant_speed_vehicles_never_close_in():
    for seed in range(300):
        s = generate_scenario(seed, driver_weights={"constant": 1.0, "idm": 1.0},
                              environment_kinds={"ahead": 1.0}, n_environment=(1, 2))
        lane1 = sorted((v for v in s.vehicles if v.lane == 1 and v.driver == "constant"),
                       key=lambda v: v.x)
        assert all(a.v <= b.v for a, b in zip(lane1, lane1[1:]))


def test_infeasible_ranges_raise():
    with pytest.raises(LFGCInputError, match="no feasible scenario"):
        generate_scenario(0, accel_lane_length=(50.0, 60.0), max_tries=5)


def test_bad_ranges_raise():
    with pytest.raises(LFGCInputError, match="unknown scenario range"):
        generate_scenario(0, n_cars=(1, 2))
    with pytest.raises(LFGCInputError, match="min <= max"):
        ScenarioRanges(gap=(10.0, 5.0))
    with pytest.raises(LFGCInputError, match="unknown kind"):
        ScenarioRanges(driver_weights={"leader": 1.0, "robot": 1.0})
    with pytest.raises(LFGCInputError, match="seed"):
        generate_scenario("abc")


def test_ranges_params_round_trip():
    r = ScenarioRanges(measurement_noise=(0.5, 0.2), n_interacting=(2, 3))
    p = json.loads(json.dumps(r.to_params()))
    assert ScenarioRanges.from_params(p) == r
    assert generate_scenario(5, **p) == generate_scenario(5, r)


@pytest.mark.parametrize("seed", [0, 1, 17, 99])
def test_scenario_params_round_trip(seed):
    s = generate_scenario(seed)
    p = json.loads(json.dumps(scenario_to_params(s)))
    assert scenario_from_params(p) == s


def test_feasibility_problems_detect_overlap():
    s = Scenario("x", 0.0, 25.0, (VehicleSpec(1, x=0.0, v=25.0), VehicleSpec(2, x=4.0, v=25.0)))
    assert any("apart" in p for p in feasibility_problems(s))


# ------------------------------------------------------------------ measurement noise
class _Recorder:
    name = "recorder"
    cfg = None

    def __init__(self):
        self.seen = []

    def reset(self):
        self.seen.clear()

    def step(self, obs):
        self.seen.append(obs)

        class _D:
            compute_time = 0.0

        class _P:
            diagnostics = _D()

        return _P()


def _obs():
    return Observation(time=0.0, ego=initial_ego_state(0.0, 0.0, 25.0),
                       interacting=np.array([[-8.0, 3.7, 25.0], [-28.0, 3.7, 24.0]]),
                       interacting_ids=(1, 2), environment=np.array([[60.0, 3.7, 25.0, 0.0]]),
                       interacting_size=np.array([[5.0, 2.0], [12.0, 2.5]]))


def test_noisy_observations_perturb_others_only_and_are_seeded():
    rec = _Recorder()
    noisy = NoisyObservations(rec, sigma_x=0.5, sigma_v=0.3, seed=3)
    obs = _obs()
    noisy.reset()
    for _ in range(200):
        noisy.step(obs)
    first = [o.interacting.copy() for o in rec.seen]
    d = np.array([o.interacting - obs.interacting for o in rec.seen])
    assert np.all(np.array([o.ego for o in rec.seen]) == obs.ego)
    assert np.all(d[:, :, 1] == 0.0)  # lateral position untouched
    assert all(np.array_equal(o.interacting_size, obs.interacting_size) for o in rec.seen)
    assert np.std(d[:, :, 0]) == pytest.approx(0.5, rel=0.15)
    assert np.std(d[:, :, 2]) == pytest.approx(0.3, rel=0.15)
    assert not np.allclose([o.environment for o in rec.seen], obs.environment)
    noisy.reset()  # restarts the noise stream
    for _ in range(200):
        noisy.step(obs)
    assert all(np.array_equal(a, o.interacting) for a, o in zip(first, rec.seen))


def test_zero_noise_is_identity():
    rec = _Recorder()
    noisy = NoisyObservations(rec, 0.0, 0.0)
    noisy.step(_obs())
    assert np.array_equal(rec.seen[0].interacting, _obs().interacting)
    with pytest.raises(LFGCInputError):
        NoisyObservations(rec, -1.0, 0.0)


def test_the_pinned_samplers_live_in_the_generator_and_keep_their_ranges():
    # issue 13: one home for random merges; the comparison's and DAgger's samplers keep
    # their own distributions (their draws are pinned), the old names call them
    from lfgc_opt.learning import training
    from lfgc_opt.refine.variants import random_scenarios
    from lfgc_opt.road import MergeRoad
    from lfgc_opt.sim.generator import comparison_scenarios, dagger_scenario

    assert training.random_scenario is dagger_scenario
    assert [s.vehicles for s in random_scenarios(4, seed=2)] == \
        [s.vehicles for s in comparison_scenarios(4, seed=2)]
    road = MergeRoad(accel_lane_end=300.0)
    rng = np.random.default_rng(0)
    for _ in range(30):
        sc = dagger_scenario(rng, LFGCConfig(), road)
        offs = sorted(v.x - sc.ego_x for v in sc.vehicles)
        assert 1 <= len(offs) <= 3 and -60.0 <= offs[0] and offs[-1] <= 40.0
        assert all(b - a >= 12.0 for a, b in zip(offs, offs[1:]))
        assert 100.0 <= road.accel_lane_end - sc.ego_x <= 350.0
    for sc in comparison_scenarios(10, seed=1):
        game = [v for v in sc.vehicles if v.interacting]
        assert 1 <= len(game) <= 3 and all(v.driver in ("leader", "follower") for v in game)
        assert all(a.x - b.x >= 16.0 - 0.02 for a, b in zip(game, game[1:]))
    with pytest.raises(LFGCInputError, match="seed"):
        comparison_scenarios(2, seed=-1)
