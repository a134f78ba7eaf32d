"""The IDM (eqs. (27)-(29) `eq:IDM_1`-`eq:IDM_3`, Table I) by hand, and the paper's IDM cases
(Sec. V-B) end to end."""

from __future__ import annotations

import math

import numpy as np
import pytest

from lfgc_opt.config import LFGCConfig
from lfgc_opt.controller import SampledLFGC
from lfgc_opt.drivers import IDMParams, idm_acceleration
from lfgc_opt.experiments.paper import make_policy, run_idm_experiment
from lfgc_opt.sim.idm_scenarios import (
    IDM_CASES,
    IDM_FRONT_ID,
    IDM_ROAD,
    idm_scenario,
)
from lfgc_opt.sim.simulator import run_episode

P = IDMParams()  # Table I: v0 = 32, s0 = 2, a_m = 4, b = 3, delta = 4


def test_table_one_parameters():
    assert (P.v0, P.s0, P.a_max, P.b, P.delta) == (32.0, 2.0, 4.0, 3.0, 4.0)


def test_free_road_acceleration():
    # No target vehicle: a = a_m (1 - (v / v0)^delta).
    assert float(idm_acceleration(25.0, np.inf, 0.0, P)) == pytest.approx(
        4.0 * (1.0 - (25.0 / 32.0) ** 4))
    assert float(idm_acceleration(25.0, np.inf, 0.0, P)) == pytest.approx(2.50988, abs=1e-5)
    assert float(idm_acceleration(0.0, np.inf, 0.0, P)) == pytest.approx(4.0)
    assert float(idm_acceleration(32.0, np.inf, 0.0, P)) == pytest.approx(0.0, abs=1e-12)


@pytest.mark.parametrize("v, T", [(25.0, 0.5), (25.0, 1.5), (15.0, 2.5), (30.0, 1.0)])
def test_equilibrium_gap(v, T):
    # Same speed as the target (dv = 0): a = 0 at phi_eq = (s0 + v T) / sqrt(1 - (v/v0)^4).
    p = IDMParams(T=T)
    s_eq = (p.s0 + v * T) / math.sqrt(1.0 - (v / p.v0) ** 4)
    assert float(idm_acceleration(v, s_eq, 0.0, p)) == pytest.approx(0.0, abs=1e-9)
    # Closer than equilibrium brakes, farther accelerates.
    assert float(idm_acceleration(v, 0.9 * s_eq, 0.0, p)) < 0.0
    assert float(idm_acceleration(v, 1.1 * s_eq, 0.0, p)) > 0.0


def test_desired_gap_with_closing_speed():
    # phi* = s0 + v T + v dv / (2 sqrt(a_m b)); at phi = phi* the interaction term is 1,
    # so a = -a_m (v / v0)^4.
    p = IDMParams(T=1.0)
    v, dv = 20.0, 5.0
    s_star = 2.0 + 20.0 * 1.0 + 20.0 * 5.0 / (2.0 * math.sqrt(4.0 * 3.0))
    assert s_star == pytest.approx(36.4338, abs=1e-4)
    assert float(idm_acceleration(v, s_star, dv, p)) == pytest.approx(-4.0 * (20 / 32) ** 4)
    # An opening gap (dv < 0) never makes phi* smaller than s0.
    assert float(idm_acceleration(v, 2.0, -50.0, p)) == pytest.approx(
        4.0 * (1 - (20 / 32) ** 4 - 1.0))


def test_braking_is_clipped_to_the_physical_limit():
    assert float(idm_acceleration(30.0, 0.5, 10.0, P)) == P.a_min


# ------------------------------------------------------------------------- scenarios
def test_idm_cases_match_the_paper():
    assert IDM_CASES["a"] == ((("idm_yield", 1.0), ("idm", 0.5), ("idm", 0.5)), 0)
    assert IDM_CASES["b"] == ((("idm", 0.5), ("idm_yield", 0.5), ("idm", 0.5)), 1)
    assert IDM_CASES["c"] == ((("idm", 0.5),) * 3, 3)
    assert IDM_CASES["d"] == ((("idm", 1.5),) * 3, 1)


@pytest.mark.parametrize("case", sorted(IDM_CASES))
def test_idm_scenario_geometry(case):
    s = idm_scenario(case)
    inter = [v for v in s.vehicles if v.interacting]
    env = [v for v in s.vehicles if not v.interacting]
    assert [v.vehicle_id for v in inter] == [1, 2, 3]
    assert [(v.driver, v.T) for v in inter] == list(IDM_CASES[case][0])
    # vehicle 4: constant speed, ahead of everyone, an environment vehicle
    assert len(env) == 1 and env[0].vehicle_id == IDM_FRONT_ID
    assert env[0].driver == "constant" and env[0].x > max(v.x for v in inter)
    # one geometry for all cases
    assert [v.x for v in s.vehicles] == [v.x for v in idm_scenario("a").vehicles]
    assert s.road == IDM_ROAD


def test_unknown_case():
    with pytest.raises(ValueError, match="expected one of a, b, c, d"):
        idm_scenario("e")


# ------------------------------------------------------------------------ end to end
@pytest.fixture(scope="module")
def policy():
    return make_policy("auto", LFGCConfig(), IDM_ROAD)


def _slow_unless_learned():
    """End-to-end cases take ~30 s each with the exact game, ~1 s with the networks."""
    try:
        make_policy("learned", LFGCConfig(), IDM_ROAD)
    except Exception:  # noqa: BLE001
        return [pytest.mark.slow]
    return []


@pytest.mark.parametrize("case", [pytest.param(c, marks=_slow_unless_learned())
                                  for c in sorted(IDM_CASES)])
def test_idm_case_merges_into_expected_slot(case, policy):
    cfg = LFGCConfig()
    _, expected = IDM_CASES[case]
    scenario = idm_scenario(case)
    result = run_episode(scenario, SampledLFGC(cfg, scenario.road, policy), cfg)
    assert result.outcome == "success", result.summary()
    assert result.merge_slot == expected, result.summary()
    assert result.info["collided_with"] == []
    assert result.min_gap > 0.0


@pytest.mark.parametrize("case", [pytest.param("a", marks=_slow_unless_learned())])
def test_run_idm_experiment_writes_summary_and_figure(tmp_path, case, policy):
    summary = run_idm_experiment(tmp_path, cases=case, policy=policy, echo=None)
    assert (tmp_path / "summary.json").exists()
    assert (tmp_path / f"idm-{case}.png").exists()
    row = summary["cases"][0]
    assert row["case"] == case and row["expected_slot"] == IDM_CASES[case][1]
    assert summary["all_expected"]


class _TwoTargets:
    """A stand-in world: vehicle 0 with a car of its own lane and the ego ahead."""

    def __init__(self, v, front, ego):
        self.states = np.array([[0.0, 3.7, v]])
        self._front, self._ego = front, ego

    def front_gap(self, idx):
        return self._front

    def gap_to_ego(self, idx):
        return self._ego


def test_yielding_driver_brakes_for_the_more_constraining_of_ego_and_front_car():
    """dense_slow seed 1, episode 124: a yielding IDM driver at 18.7 m/s followed the ego
    (12.5 m ahead in the acceleration lane, 19 m/s) because it was *closer* than the car
    of its own lane (19.4 m ahead at 11.2 m/s), and ran into that car when it braked.
    It now applies the lower of the two IDM accelerations."""
    from lfgc_opt.drivers import IDMDriver

    v = 18.7
    front, ego = (19.4, v - 11.2), (12.5, v - 19.0)
    drv = IDMDriver(T=1.0, yield_to_ego=True)
    a_front = float(idm_acceleration(v, *front, drv.params))
    a_ego = float(idm_acceleration(v, *ego, drv.params))
    assert a_front < a_ego  # the car of its own lane is the binding one
    # by hand: s* = 2 + 18.7 + 18.7 * 7.5 / (2 sqrt(12)) = 40.94 m; (s* / 19.4)^2 = 4.45:
    # a = 4 (1 - (18.7 / 32)^4 - 4.45) = -14.3 -> clipped to a_min = -8
    assert a_front == pytest.approx(-8.0)
    assert drv.acceleration(_TwoTargets(v, front, ego), 0, 0.0) == pytest.approx(a_front)
    # with the ego the binding one (slower, closer) it follows the ego as before
    slow_ego = (12.5, v - 10.0)
    a_slow = float(idm_acceleration(v, *slow_ego, drv.params))
    assert drv.acceleration(_TwoTargets(v, (60.0, 0.0), slow_ego), 0, 0.0) == pytest.approx(
        min(a_slow, float(idm_acceleration(v, 60.0, 0.0, drv.params))))
    # the plain IDM driver ignores the ego
    plain = IDMDriver(T=1.0)
    assert plain.acceleration(_TwoTargets(v, front, ego), 0, 0.0) == pytest.approx(a_front)


@pytest.mark.filterwarnings("ignore::UserWarning")
def test_dense_slow_episode_124_has_no_collision_between_simulated_drivers():
    from pathlib import Path

    from lfgc_opt.campaign.specs import make_specs
    from lfgc_opt.experiments.campaign_cli import load_config
    from lfgc_opt.experiments.campaign_episode import episode_fn

    cfg = Path(__file__).resolve().parents[1] / "experiments/configs/stress_dense_slow.json"
    params = load_config(cfg)
    params["nlp_time_budget"] = 10.0
    spec = make_specs(["lfgc"], 125, seed=1, params=params)[124]
    row = episode_fn(spec)
    assert row["outcome"] == "success", row["end_reason"]
