"""Physical motion criteria: the motions no car can make (issue 10, outcomes from physics).

One definition for the simulator's outcome classifier
(:func:`lfgc_opt.simulator.classify_step`) and for the refiner's acceptance test
(:meth:`lfgc_opt.refine.TrajectoryRefiner.verify`), so that the refiner never returns a
plan the classifier would end as ``infeasible_motion``.

A fine step from pose ``prev`` to pose ``pose`` ([x, y, v, psi], psi the course of the
planned velocity, :func:`ego_poses`) is infeasible if, in this order:

- ``reverse``: x decreases by more than 1 mm;
- ``heading``: |psi| > ``psi_max`` + :data:`PSI_TOLERANCE` (the library's bound, Sec. II-D);
- ``sideways``: |dy| > tan(``psi_max`` + :data:`PSI_TOLERANCE`) max(dx, 0) + 1 mm (sideways
  motion at low speed, where the course angle is not defined).
"""

from __future__ import annotations

import numpy as np

#: Tolerance [rad] on the library's heading bound ``psi_max`` before a motion counts as
#: infeasible (the sampled course of a quintic lane change at psi_max, plus rounding).
PSI_TOLERANCE = 0.05
#: Speed [m/s] below which the course of a planning state is taken as 0 (undefined).
COURSE_SPEED = 0.1
#: Names of the violations, indexed by the codes of :func:`motion_violation` (0: none).
MOTION_REASONS = (None, "reverse", "heading", "sideways")


def ego_poses(plan_states) -> np.ndarray:
    """[x, y, v, psi] ``(..., 4)`` of planning states ``(..., 8)``: v = |(vx, vy)|, psi the
    course arctan2(vy, vx) (0 below :data:`COURSE_SPEED`) -- the ego's pose as the
    simulator records it."""
    s = np.asarray(plan_states, dtype=float)
    v = np.hypot(s[..., 2], s[..., 3])
    psi = np.where(v > COURSE_SPEED, np.arctan2(s[..., 3], s[..., 2]), 0.0)
    return np.stack([s[..., 0], s[..., 1], v, psi], axis=-1)


def motion_violation(prev_pose, pose, psi_max: float) -> np.ndarray:
    """Code (index into :data:`MOTION_REASONS`, 0 = feasible) of the first violated
    criterion of each step ``prev_pose -> pose`` (poses ``(..., 4)``, broadcast)."""
    prev_pose, pose = np.asarray(prev_pose, dtype=float), np.asarray(pose, dtype=float)
    dx, dy = pose[..., 0] - prev_pose[..., 0], pose[..., 1] - prev_pose[..., 1]
    bound = psi_max + PSI_TOLERANCE
    reverse = dx < -1e-3
    heading = np.abs(pose[..., 3]) > bound
    sideways = np.abs(dy) > np.tan(bound) * np.maximum(dx, 0.0) + 1e-3
    return np.where(reverse, 1, np.where(heading, 2, np.where(sideways, 3, 0)))


def first_motion_violation(start_pose, poses, psi_max: float) -> tuple[int, str | None]:
    """(index, reason) of the first infeasible step of the pose sequence ``start_pose ->
    poses[0] -> poses[1] -> ...`` (``poses`` ``(T, 4)``), or ``(-1, None)``."""
    poses = np.asarray(poses, dtype=float)
    prev = np.vstack([np.asarray(start_pose, dtype=float)[None], poses[:-1]])
    codes = motion_violation(prev, poses, psi_max)
    bad = np.flatnonzero(codes)
    if len(bad) == 0:
        return -1, None
    return int(bad[0]), MOTION_REASONS[int(codes[bad[0]])]
