"""The simulator's physical outcome classifier (see :mod:`lfgc_opt.sim.simulator` for the
outcomes): oriented footprints of the ego and the other vehicles after each fine step,
their signed distances, the barrier at the end of the acceleration lane, and
:func:`classify_step`.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from ..config import LFGCConfig
from ..motion import MOTION_REASONS, motion_violation
from ..reward import boxes_overlap
from ..road import MergeRoad

if TYPE_CHECKING:  # annotations only: the simulator imports this module
    from .simulator import World


#: Largest |course angle| [rad] of a merged ego: a footprint in the target lane still
#: turning harder than this is mid-manoeuvre, not merged.
MERGED_HEADING = 0.1


# ------------------------------------------------------------------ classification
def box_corners(x, y, psi, half) -> np.ndarray:
    """Corners (..., 4, 2) of oriented rectangles, counter-clockwise (broadcasts)."""
    x, y, psi = np.broadcast_arrays(*(np.asarray(a, dtype=float) for a in (x, y, psi)))
    hl, hw = (np.asarray(h, dtype=float) for h in half)
    hl, hw = np.broadcast_to(hl, x.shape), np.broadcast_to(hw, x.shape)
    c, s = np.cos(psi), np.sin(psi)
    sl = np.array([1.0, -1.0, -1.0, 1.0])
    sw = np.array([1.0, 1.0, -1.0, -1.0])
    lx = sl * hl[..., None]
    wy = sw * hw[..., None]
    cx = x[..., None] + lx * c[..., None] - wy * s[..., None]
    cy = y[..., None] + lx * s[..., None] + wy * c[..., None]
    return np.stack([cx, cy], axis=-1)


def _point_segment_distance(p, a, b) -> np.ndarray:
    """Distance of points p (..., P, 1, 2) to segments a-b (..., 1, E, 2)."""
    ab = b - a
    t = np.clip(np.sum((p - a) * ab, axis=-1) / np.maximum(np.sum(ab * ab, axis=-1), 1e-12),
                0.0, 1.0)
    d = p - (a + t[..., None] * ab)
    return np.hypot(d[..., 0], d[..., 1])


def box_distance(x1, y1, psi1, half1, x2, y2, psi2, half2) -> np.ndarray:
    """Signed distance between oriented rectangles [m] (broadcasts over poses).

    Disjoint: the Euclidean distance (the smallest corner-to-edge distance of either box
    to the other, exact for convex polygons). Overlapping: minus the penetration depth
    (the smallest overlap of the projections over the four separating axes of
    :func:`~lfgc_opt.reward.boxes_overlap`), so the sign agrees with that test.
    """
    x1, y1, psi1, x2, y2, psi2 = np.broadcast_arrays(
        *(np.asarray(a, dtype=float) for a in (x1, y1, psi1, x2, y2, psi2)))
    a1, b1 = half1
    a2, b2 = half2
    dx, dy = x2 - x1, y2 - y1
    c1, s1, c2, s2 = np.cos(psi1), np.sin(psi1), np.cos(psi2), np.sin(psi2)
    depth = np.full(x1.shape, np.inf)
    for ux, uy in ((c1, s1), (-s1, c1), (c2, s2), (-s2, c2)):
        r1 = a1 * np.abs(ux * c1 + uy * s1) + b1 * np.abs(-ux * s1 + uy * c1)
        r2 = a2 * np.abs(ux * c2 + uy * s2) + b2 * np.abs(-ux * s2 + uy * c2)
        depth = np.minimum(depth, r1 + r2 - np.abs(dx * ux + dy * uy))
    k1 = box_corners(x1, y1, psi1, half1)
    k2 = box_corners(x2, y2, psi2, half2)
    e1, e2 = np.roll(k1, -1, axis=-2), np.roll(k2, -1, axis=-2)
    d12 = _point_segment_distance(k1[..., :, None, :], k2[..., None, :, :], e2[..., None, :, :])
    d21 = _point_segment_distance(k2[..., :, None, :], k1[..., None, :, :], e1[..., None, :, :])
    dist = np.minimum(d12.min(axis=(-2, -1)), d21.min(axis=(-2, -1)))
    return np.where(depth > 0, -depth, dist)


def _y_extent(psi, half):
    hl, hw = half
    return np.asarray(hl) * np.abs(np.sin(psi)) + np.asarray(hw) * np.abs(np.cos(psi))


def ego_gaps(pose, world: World, ego_half) -> tuple[np.ndarray, np.ndarray]:
    """(lateral overlap mask, signed oriented-box distance) of the ego to every vehicle.

    Laterally overlapping: the y-extents of the two rotated footprints overlap (the
    min-gap rule: a vehicle in the next lane is not a gap). Overlapping footprints
    always overlap laterally, so a collision has a gap <= 0.
    """
    xs, ys, psis = world.states[:, 0], world.states[:, 1], world.psi
    halves = (0.5 * world.lengths, 0.5 * world.widths)
    lat = np.abs(ys - pose[1]) < _y_extent(pose[3], ego_half) + _y_extent(psis, halves)
    gaps = box_distance(pose[0], pose[1], pose[3], ego_half, xs, ys, psis, halves)
    return lat, gaps


def barrier_contact(road: MergeRoad, x, y, psi, half) -> np.ndarray:
    """True where an oriented box touches the end of the acceleration lane: the region
    x > ``accel_lane_end``, y < ``merge_boundary_y`` (the closed quadrant of
    :meth:`~lfgc_opt.road.MergeRoad.box_on_road`; a wall, not an open field). The
    quadrant is represented by a 10 km square with its corner at the lane end."""
    big = 1e4
    return boxes_overlap(x, y, psi, half, road.accel_lane_end + big,
                         road.merge_boundary_y - big, 0.0, (big, big))


def footprint_in_lane(road: MergeRoad, lane: int, y, psi, half) -> np.ndarray:
    """True where an oriented box lies wholly within the lateral band of ``lane``."""
    yc = float(road.lane_center(lane))
    ey = _y_extent(psi, half)
    hw = 0.5 * road.lane_width
    return (np.asarray(y) - ey >= yc - hw - 1e-9) & (np.asarray(y) + ey <= yc + hw + 1e-9)


def classify_step(prev_pose, pose, world: World, road: MergeRoad, cfg: LFGCConfig):
    """Physical verdict after one fine step: ``None`` (go on) or
    ``(outcome, end_reason, collided_with)`` (see the module docstring).

    ``prev_pose``/``pose``: the ego's [x, y, v, psi] before and after the step.
    """
    g, lib = cfg.geometry, cfg.library
    half = g.footprint_half
    x, y, _, psi = pose
    n = len(world.ids)
    if n:
        hit = boxes_overlap(x, y, psi, half, world.states[:, 0], world.states[:, 1],
                            world.psi, (0.5 * world.lengths, 0.5 * world.widths))
        if hit.any():
            return "collision", "vehicle", [world.ids[i] for i in np.flatnonzero(hit)]
        pair = vehicle_overlaps(world)
        if pair is not None:
            return "collision", "vehicles", [world.ids[pair[0]], world.ids[pair[1]]]
    if bool(barrier_contact(road, x, y, psi, half)):
        return "collision", "barrier", ["barrier"]
    code = int(motion_violation(prev_pose, pose, lib.psi_max))
    if code:  # lfgc_opt.motion: one definition with the refiner's verification
        return "infeasible_motion", MOTION_REASONS[code], []
    if not bool(road.box_on_road(x, y, psi, *half)):
        return "road_departure", "off_road", []
    if abs(psi) <= MERGED_HEADING and bool(footprint_in_lane(road, road.target_lane, y, psi,
                                                              half)):
        return "success", "merged", []
    return None


def vehicle_overlaps(world: World):
    """First pair (i, j) of simulated vehicles whose oriented footprints overlap (pairs
    of two replayed vehicles are not checked: the data are what they are), or None."""
    n = len(world.ids)
    if n < 2:
        return None
    xs, ys, psis = world.states[:, 0], world.states[:, 1], world.psi
    hl, hw = 0.5 * world.lengths, 0.5 * world.widths
    near = (np.abs(xs[:, None] - xs[None, :]) < hl[:, None] + hl[None, :] + hw[:, None]
            + hw[None, :]) & (np.abs(ys[:, None] - ys[None, :]) < hl[:, None] + hl[None, :]
                              + hw[:, None] + hw[None, :])
    near &= ~(world.replayed[:, None] & world.replayed[None, :])
    near = np.triu(near, 1)
    for i, j in np.argwhere(near):
        if bool(boxes_overlap(xs[i], ys[i], psis[i], (hl[i], hw[i]),
                              xs[j], ys[j], psis[j], (hl[j], hw[j]))):
            return int(i), int(j)
    return None
