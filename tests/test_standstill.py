"""Candidates that stop must not point sideways (issue 12: EgoLibrary.heading at standstill)."""

from __future__ import annotations

import numpy as np
import pytest

from lfgc_opt import LFGCConfig, MergeRoad, build_ego_library
from lfgc_opt.trajectories import V_LAT_STOP, V_STOP


def test_stopping_candidates_keep_their_heading():
    """1 m/s, 5 cm off the lane centre: the braking profiles stop after 0.25 s while the
    lane-keeping quintic still moves sideways at a few cm/s; arctan2(vy, 0) pointed them
    at -pi/2 (and the 1/v^3 curvature turned the slip angle by ~1.4 rad while braking),
    so the psi_max bound rejected every stop. Now: the rows that stop for good keep the
    heading of their last moving sample (|psi| < 0.05 when braking from the start);
    every stopping row respects psi_max (the 5 cm correction at ~1 m/s is a genuinely
    tight path: up to ~0.4 rad of heading there)."""
    cfg, road = LFGCConfig(), MergeRoad()
    ego = np.array([0.0, 0.05, 1.0, 0.0, 0.0, 0.0, -1.0, 0.0])
    lib = build_ego_library(ego, cfg.library, road, dt=cfg.library.dt_fine)
    lk = np.arange(lib.n_profiles)  # lane keeping: slot 0
    psi = lib.heading[0, lk]
    stopped = (np.abs(lib.vx[0, lk]) < V_STOP) & (np.abs(lib.vy[0, lk]) < V_LAT_STOP)
    stops = stopped.any(axis=1)
    assert stops.sum() == 27 - 8  # any -4 m/s^2 step stops it: all but the 2^3 without
    assert np.abs(lib.vy[0, lk][stopped]).max() > 0.01  # with a lateral velocity left
    assert np.isfinite(psi).all()
    assert np.abs(psi[stops]).max() <= cfg.library.psi_max
    first = np.argmax(stopped, axis=1)
    after = np.arange(psi.shape[1]) >= first[:, None]
    for_good = stops & (stopped | ~after).all(axis=1)  # never moves again once stopped
    assert for_good.sum() >= 6  # e.g. braking at step 0, then holding or braking
    # Braking from the first step: stopped before the lateral quintic has turned anything.
    assert np.abs(psi[:3]).max() < 0.05
    for k in np.flatnonzero(for_good):
        t = int(np.argmax(stopped[k]))
        np.testing.assert_array_equal(psi[k, t:], psi[k, t - 1])


def test_moving_candidates_unchanged():
    """At speed the course is still arctan2(vy, vx)."""
    cfg, road = LFGCConfig(), MergeRoad()
    ego = np.array([0.0, 0.0, 25.0, 0.0, 0.0, 0.0, -1.0, 0.0])
    lib = build_ego_library(ego, cfg.library, road, dt=cfg.library.dt_fine)
    assert (lib.speed[0] >= V_STOP).all()
    course, _ = lib._course_and_curvature
    np.testing.assert_array_equal(course, np.arctan2(lib.vy, lib.vx))


@pytest.mark.parametrize(("y0", "sideways"), [(0.05, False), (0.3, False), (1.0, True)])
def test_never_moving_candidate_points_along_the_lane(y0, sideways):
    """At rest y0 off the lane centre: lane keeping corrects it in T_abort = 2 s at a peak
    lateral speed of 1.875 y0 / 2 (0.05, 0.28, 0.94 m/s). Below V_LAT_STOP the candidate
    counts as stopped and points along the lane (the psi_max bound used to reject the
    stop -- in highway-env a stopped ego 0.14 m off its lane had no feasible candidate
    left); faster sideways motion at standstill keeps its sideways course and is rejected."""
    cfg, road = LFGCConfig(), MergeRoad()
    ego = np.array([0.0, y0, 0.0, 0.0, 0.0, 0.0, -1.0, 0.0])
    lib = build_ego_library(ego, cfg.library, road, dt=cfg.library.dt_fine)
    braking = 0  # profile 0: -4 m/s^2 throughout -> stays at rest
    assert (lib.vx[0, braking] == 0).all()
    assert np.abs(lib.vy[0, braking]).max() == pytest.approx(1.875 * y0 / 2, rel=1e-3)
    if sideways:
        assert np.abs(lib.heading[0, braking]).max() > cfg.library.psi_max
    else:
        np.testing.assert_array_equal(lib.heading[0, braking], 0.0)


def test_slow_course_is_read_against_one_metre_per_second():
    """vx in [0, 1) m/s: course = atan2(vy, 1); faster or backwards: atan2(vy, vx); stopped
    samples (vx < 0.1, |vy| < 0.5) carry the previous course."""
    from lfgc_opt.trajectories import _course_held_at_standstill

    vx = np.array([[5.0, 0.5, 0.05, 0.05, 0.0, 2.0]])
    vy = np.array([[0.5, 0.1, 0.2, 0.8, 0.1, -1.0]])
    c = _course_held_at_standstill(vx, vy, np.hypot(vx, vy))
    np.testing.assert_allclose(c[0], [np.arctan2(0.5, 5.0), np.arctan2(0.1, 1.0),
                                      np.arctan2(0.1, 1.0), np.arctan2(0.8, 1.0),
                                      np.arctan2(0.8, 1.0), np.arctan2(-1.0, 2.0)])


def test_stopped_ego_off_centre_is_not_in_fallback():
    """At rest 0.2 m off the lane centre on an empty road: before the standstill fix every
    candidate broke psi_max (the lane-keeping correction at vx ~ 0 pointed sideways) and
    the controller fell back; now stopping and starting candidates are feasible."""
    from lfgc_opt import Observation, SampledLFGC

    cfg, road = LFGCConfig(), MergeRoad()
    ego = np.array([250.0, 0.2, 0.0, 0.0, 0.0, 0.0, -1.0, 0.0])
    d = SampledLFGC(cfg, road).step(Observation(time=0.0, ego=ego)).diagnostics
    assert not d.fallback
    assert d.feasible[: 27].any()  # lane keeping (stop or start) is feasible
