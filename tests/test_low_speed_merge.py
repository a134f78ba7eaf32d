"""Merging from (near) standstill before the lane end (issue 10, dense-slow family).

The lateral plans are time-parameterised quintics (eq. (5) `eqn:5th_order_poly`); a
T_lc = 3 s lane change at walking pace would need the car to drive sideways, so below a
few m/s the library stretches the lane change (``LibraryConfig.T_lc_max``,
``trajectories.lane_change_durations``). These tests judge the executed poses.
"""

from __future__ import annotations

import numpy as np
import pytest

from lfgc_opt.config import LFGCConfig, LibraryConfig
from lfgc_opt.controller import SampledLFGC
from lfgc_opt.road import MergeRoad
from lfgc_opt.sim.simulator import Scenario, run_episode
from lfgc_opt.trajectories import (
    LC_HEADING_SHARE,
    build_ego_library,
    initial_ego_state,
    lane_change_durations,
)

CFG = LFGCConfig()
LIB = CFG.library
ROAD = MergeRoad(accel_lane_end=200.0)


def test_duration_is_t_lc_at_cruising_speed_and_longer_from_rest():
    W = ROAD.lane_width
    start = np.zeros((3, 3))
    goal = np.full(3, W)
    T = lane_change_durations(start, goal, np.full(3, LIB.T_lc), np.array([20.0, 0.0, 2.0]), LIB)
    assert T[0] == pytest.approx(LIB.T_lc)
    # from rest under +2 m/s^2: vy / vx = (W / T) 30 s^2 (1-s)^2 / (2 s T)
    # = 15 W s (1-s)^2 / T^2, largest at s = 1/3: (20/9) W / T^2 <= tan(0.8 psi_max)
    # -> T >= 4.41 s; the grid of 13 durations over [3, 6] s rounds up to 4.5 s
    need = np.sqrt(20.0 / 9.0 * W / np.tan(LC_HEADING_SHARE * LIB.psi_max))
    assert need == pytest.approx(4.41, abs=0.01)
    assert T[1] == pytest.approx(4.5)
    assert LIB.T_lc < T[2] < T[1]


def test_library_from_rest_has_a_feasible_lane_change_now():
    # With fixed 3 s quintics every change@0 from rest exceeds psi_max; the stretched
    # one under the accelerating profile stays within it and keeps lc_elapsed in [0, T_lc].
    lib = build_ego_library(initial_ego_state(170.0, 0.0, 0.0), LIB, ROAD, dt=LIB.dt_fine)
    P = lib.n_profiles
    k = 1 * P + (P - 1)  # slot change@0, profile "speed up" throughout
    assert np.abs(lib.heading[0, k]).max() <= LIB.psi_max
    assert lib.y[0, k, -1] > 0.9 * ROAD.lane_width
    el = lib.lc_elapsed[0, k]
    assert (el[el >= 0] <= LIB.T_lc + 1e-9).all()
    fixed = LibraryConfig(T_lc_max=LIB.T_lc)  # the old library
    old = build_ego_library(initial_ego_state(170.0, 0.0, 0.0), fixed, ROAD, dt=LIB.dt_fine)
    assert np.abs(old.heading[0, k]).max() > LIB.psi_max


@pytest.mark.parametrize("v0", [0.0, 1.0])
def test_stopped_ego_30m_before_the_end_merges_into_a_free_lane(v0):
    sc = Scenario(name="stopped", ego_x=170.0, ego_v=v0, vehicles=(), road=ROAD, duration=15.0)
    r = run_episode(sc, SampledLFGC(CFG, ROAD), CFG)
    assert r.outcome == "success"
    x, y, psi = r.ego[:, 0], r.ego[:, 1], r.ego[:, 3]
    assert (np.diff(x) >= -1e-9).all()  # never backwards
    assert np.abs(psi).max() <= LIB.psi_max + 1e-6
    assert abs(y[-1] - ROAD.lane_center(ROAD.target_lane)) < 0.2
    # it left the acceleration lane before its end: once past it, the ego is in the target lane
    assert (y[x > ROAD.accel_lane_end] > ROAD.lane_width / 2).all()
