"""Candidates that stop must not point sideways (issue 12: EgoLibrary.heading at standstill;
the rule itself is trajectories.STOPPED_SPEED, tested in test_safe_set.py and
test_low_speed_merge.py)."""

from __future__ import annotations

import numpy as np

from lfgc_opt import LFGCConfig, MergeRoad, build_ego_library
from lfgc_opt.trajectories import STOPPED_SPEED


def test_moving_candidates_unchanged():
    """At speed the course is still arctan2(vy, vx)."""
    cfg, road = LFGCConfig(), MergeRoad()
    ego = np.array([0.0, 0.0, 25.0, 0.0, 0.0, 0.0, -1.0, 0.0])
    lib = build_ego_library(ego, cfg.library, road, dt=cfg.library.dt_fine)
    assert (lib.speed[0] >= STOPPED_SPEED).all()
    course, _ = lib._course_and_curvature
    np.testing.assert_array_equal(course, np.arctan2(lib.vy, lib.vx))


def test_stopped_ego_off_centre_is_not_in_fallback():
    """At rest 0.2 m off the lane centre on an empty road: with time-parameterised lateral
    plans every lane-keeping candidate corrected y sideways at vx ~ 0 (rejected by the
    course check between fine samples) and the controller fell back; with the lateral
    plan tied to the travelled distance (progress time) stopping and starting candidates
    are feasible."""
    from lfgc_opt import Observation, SampledLFGC

    cfg, road = LFGCConfig(), MergeRoad()
    ego = np.array([250.0, 0.2, 0.0, 0.0, 0.0, 0.0, -1.0, 0.0])
    d = SampledLFGC(cfg, road).step(Observation(time=0.0, ego=ego)).diagnostics
    assert not d.fallback
    assert d.feasible[: 27].any()  # lane keeping (stop or start) is feasible
