"""Roles that cannot be told apart (issue 10, item 4): a yielding driver alongside.

Scripted driver: it waits for the ego alongside (matches the ego's braking, never races
its speed-ups) until the ego either moves towards its lane or gets ahead of it, then it
yields (IDM following the ego). Both roles of the game predict the same acceleration for
it alongside, so the belief stays at 0.5; the paper's controller waits (brakes to slot in
behind it, and the driver brakes with it) until the lane end. With the role probe
(:class:`lfgc_opt.config.RoleProbeConfig`) the ego speeds up clearly, the driver lets it
ahead, the roles separate and the ego merges in front of it.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

import lfgc_opt.sim.simulator as sim
from lfgc_opt import LFGCConfig, SampledLFGC, run_episode
from lfgc_opt.drivers import Driver, IDMParams, idm_acceleration
from lfgc_opt.road import MergeRoad
from lfgc_opt.sim.simulator import Scenario, VehicleSpec

ROAD = MergeRoad(accel_lane_end=180.0)


class WaitingYielder(Driver):
    """Alongside the ego: brakes with it (never faster than holding its position), until
    the ego's centre is more than 0.6 m towards the target lane or 4 m ahead; from then on
    IDM following the ego (T = 1.5 s), i.e. it yields."""

    kind = "waiting_yielder"

    def __init__(self):
        self.yielding = False

    def acceleration(self, world, idx, commanded):
        x, _, v = world.states[idx]
        ex, ey, evx = world.ego_state[:3]
        if ey > 0.6 or ex - x > 4.0:
            self.yielding = True
        if self.yielding:
            a = float(idm_acceleration(v, ex - x - 5.0, v - evx, IDMParams(T=1.5)))
        else:
            a = min(0.0, (ex - x) + 2.0 * (evx - v))
        return float(np.clip(a, -4.0, 2.0))


def _run(monkeypatch, probe: bool):
    original = sim.make_driver
    monkeypatch.setattr(sim, "make_driver", lambda spec, pol: WaitingYielder()
                        if spec.vehicle_id == 2 else original(spec, pol))
    cfg = LFGCConfig()
    cfg = replace(cfg, probe=replace(cfg.probe, enabled=probe))
    scenario = Scenario(name="yielder alongside", ego_x=0.0, ego_v=22.0, road=ROAD,
                        duration=16.0,
                        vehicles=(VehicleSpec(2, x=0.0, v=22.0, lane=1, driver="constant"),))
    return run_episode(scenario, SampledLFGC(cfg, ROAD), cfg, keep_diagnostics=True)


@pytest.fixture(scope="module")
def results():
    mp = pytest.MonkeyPatch()
    try:
        return {probe: _run(mp, probe) for probe in (False, True)}
    finally:
        mp.undo()


def test_without_the_probe_both_wait_until_the_lane_end(results):
    r = results[False]
    assert r.outcome == "fail_to_merge" and r.merge_time is None
    assert r.info["collided_with"] == []
    # the belief does not move while the two wait (the first 10 s)
    np.testing.assert_allclose(r.beliefs[2][:10], 0.5)
    assert r.ego[-1, 0] < ROAD.accel_lane_end  # stopped in its lane


def test_with_the_probe_the_ego_merges_ahead_of_the_yielding_driver(results):
    r = results[True]
    assert r.outcome == "success", r.summary()
    assert r.info["collided_with"] == [] and r.min_gap > 0.0
    assert r.merge_slot == 0  # in front of the driver who yields
    assert r.fallback_steps == 0
    probes = [d for d in r.diagnostics if d.info.get("probe")]
    assert probes and all(d.info["probe"]["vehicles"] == [2] for d in probes)
    assert probes[0].info["probe"]["kind"] == "speed_up"
    # the probing step's plan speeds up (a clear speed change: +2 m/s^2 over the period)
    t0 = probes[0].time
    v = np.interp([t0, t0 + 1.0], r.t, r.ego[:, 2])
    assert v[1] - v[0] == pytest.approx(2.0, abs=0.05)
    assert r.beliefs[2][-1] < 0.2  # and the belief moves: identified as a follower
    # it merges well before the lane end (the waiting ego never does)
    x_merge = float(np.interp(r.merge_time, r.t, r.ego[:, 0]))
    assert x_merge < ROAD.accel_lane_end - 30.0
