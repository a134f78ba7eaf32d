"""The stage-wise layout of the refinement NLP (lfgc_opt.refine.ocp) for FATROP and HPIPM."""

from __future__ import annotations

import numpy as np
import pytest

from lfgc_opt.config import LFGCConfig
from lfgc_opt.controller import SampledLFGC
from lfgc_opt.policies import Policy
from lfgc_opt.refine.ocp import StageSolver
from lfgc_opt.refine.refiner import RefineConfig, TrajectoryRefiner
from lfgc_opt.sim.scenarios import LF_ROAD, leader_follower_scenario
from lfgc_opt.sim.simulator import run_episode

CFG = LFGCConfig()
RC = RefineConfig(time_budget=5.0)


class FixedPolicy(Policy):
    name = "fixed"

    def choose(self, pair_states, role):
        ps = self._check(pair_states)
        level = 2.0 if role in (0, "leader") else -4.0
        idx = int(np.flatnonzero((self.profiles == level).all(axis=1))[0])
        return np.full(len(ps), idx)


@pytest.fixture(scope="module")
def steps():
    """(obs, sampled plan) of the first 3 s of LF case b."""
    pol = FixedPolicy(CFG, LF_ROAD)
    sampled = SampledLFGC(CFG, LF_ROAD, pol)
    log = []

    class Rec:
        name, cfg = "rec", CFG

        def reset(self):
            sampled.reset()

        def step(self, obs):
            plan = sampled.step(obs)
            log.append((obs, plan))
            return plan

    sc = leader_follower_scenario("b")
    run_episode(sc, Rec(), driver_policy=pol)
    return log[:3]


def test_layout_round_trip():
    ref = TrajectoryRefiner(CFG, LF_ROAD, solver="fatrop", refine_cfg=RC, warmup=False)
    assert isinstance(ref._solver, StageSolver)
    z = np.random.default_rng(0).standard_normal(ref.nz)
    st = ref._solver
    np.testing.assert_array_equal(st.from_stage(st.to_stage(z)), z)
    # W_k = U_{k+1} - U_k
    S, U = ref.unpack(z)
    x = st.to_stage(z)
    np.testing.assert_allclose(x[st._W_pos[3]], U[4] - U[3])


def test_fatrop_finds_the_qrqp_optimum(steps):
    """Same NLP, two layouts and solvers: the same verified optimum (cost to 1e-4)."""
    a = TrajectoryRefiner(CFG, LF_ROAD, solver="sqpmethod", refine_cfg=RC)
    b = TrajectoryRefiner(CFG, LF_ROAD, solver="fatrop", refine_cfg=RC)
    for obs, plan in steps:
        ra, rb = a.refine(obs, plan), b.refine(obs, plan)
        assert not ra.fallback and not rb.fallback, (ra.reason, rb.reason)
        assert rb.cost_refined == pytest.approx(ra.cost_refined, rel=1e-4, abs=1e-4)
        np.testing.assert_allclose(rb.states, ra.states, atol=1e-2)


def test_sqp_hpipm_returns_verified_plans(steps):
    """sqpmethod + HPIPM on the stage layout: verified plans, never costlier than the
    warm start (the refiner's rule)."""
    r = TrajectoryRefiner(CFG, LF_ROAD, solver="sqpmethod", qpsol="hpipm", refine_cfg=RC)
    for obs, plan in steps:
        res = r.refine(obs, plan)
        assert not res.fallback, res.reason
        assert res.cost_refined <= res.cost_warm + 1e-9


def test_refine_environment_culling_is_exact(monkeypatch):
    """Dropping the environment vehicles that cannot reach the ego changes nothing: the
    same refined plan as with every vehicle in the NLP, and far vehicles are dropped."""
    from lfgc_opt.sim.simulator import Scenario, VehicleSpec

    pol = FixedPolicy(CFG, LF_ROAD)
    env = [VehicleSpec(10 + i, x=-300.0 + 25.0 * i, v=24.0, lane=2, driver="constant",
                       interacting=False) for i in range(24)]
    sc = Scenario(name="dense", ego_x=0.0, ego_v=24.0, road=LF_ROAD, duration=3.0,
                  vehicles=(VehicleSpec(1, x=-12.0, v=24.0, lane=1, driver="follower"),
                            *env))
    sampled = SampledLFGC(CFG, LF_ROAD, pol)
    log = []

    class Rec:
        name, cfg = "rec", CFG

        def reset(self):
            sampled.reset()

        def step(self, obs):
            plan = sampled.step(obs)
            log.append((obs, plan))
            return plan

    run_episode(sc, Rec(), driver_policy=pol)
    a = TrajectoryRefiner(CFG, LF_ROAD, solver="sqpmethod", refine_cfg=RC)
    b = TrajectoryRefiner(CFG, LF_ROAD, solver="sqpmethod", refine_cfg=RC)
    monkeypatch.setattr(b, "_environment_in_reach", lambda env, s0, ref, accel: (env, accel))
    for obs, plan in log:
        assert len(obs.environment) == 24
        kept, _ = a._environment_in_reach(obs.environment, np.array([obs.ego[0], obs.ego[1],
                                                                     24.0, 0.0]),
                                          np.column_stack([plan.trajectory[k] for k in
                                                           ("x", "y", "v", "psi")]),
                                          np.zeros(len(obs.environment)))
        assert 0 < len(kept) < 12
        ra, rb = a.refine(obs, plan), b.refine(obs, plan)
        assert ra.fallback == rb.fallback and ra.reason == rb.reason
        if not ra.fallback:
            np.testing.assert_allclose(ra.states, rb.states, atol=1e-9)
