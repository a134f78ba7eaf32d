"""Reward of eq. (3) `eq:reward`, R = w^T r with r = [r1..r5], and the safe set S_safe (Sec.
II-C, II-E).

Features (weights in :class:`~lfgc_opt.config.RewardConfig`):

- r1 = -1 if the two collision boxes (c-zones) overlap;
- r2 = -1 if the own c-zone is not inside the drivable area (the ego still in the
  acceleration lane past its end is off-road);
- r3 = -|y - y_target| / lane_width (distance to the target lane);
- r4 = -|v - v_des| / v_max (speed; v_des = the speed limit for highway vehicles; one
  scale v_max = the ego's speed limit for everyone, so both players' terms compare);
- r5 = -1 if the two safety boxes (s-zones) overlap.

r2..r4 depend on one vehicle only ("own" terms); r1 and r5 on the pair, and are the same
for both vehicles of a pair. Boxes are oriented rectangles. Everything broadcasts over
batches of trajectories; the heavy pairwise test uses :func:`overlap_interval`, exact for
an axis-aligned partner (interacting vehicles keep psi = 0, eq. (4) `eqn:double_int`).
"""

from __future__ import annotations

import numpy as np

from .config import LFGCConfig, RewardConfig
from .road import MergeRoad


# ----------------------------------------------------------------------- box overlap
def boxes_overlap(x1, y1, psi1, half1, x2, y2, psi2, half2) -> np.ndarray:
    """Separating-axis test for two oriented rectangles (strict overlap; touching is not).

    ``half1``/``half2`` are (half length, half width). Broadcasts over pose arrays.
    """
    x1, y1, psi1, x2, y2, psi2 = (np.asarray(a, dtype=float) for a in (x1, y1, psi1, x2, y2, psi2))
    dx, dy = x2 - x1, y2 - y1
    c1, s1, c2, s2 = np.cos(psi1), np.sin(psi1), np.cos(psi2), np.sin(psi2)
    a1, b1 = half1
    a2, b2 = half2
    overlap = np.ones(np.broadcast(dx, psi1, psi2).shape, dtype=bool)
    # Axes of box 1 then box 2; for each, centre distance vs the sum of projected radii.
    for ux, uy in ((c1, s1), (-s1, c1), (c2, s2), (-s2, c2)):
        r1 = a1 * np.abs(ux * c1 + uy * s1) + b1 * np.abs(-ux * s1 + uy * c1)
        r2 = a2 * np.abs(ux * c2 + uy * s2) + b2 * np.abs(-ux * s2 + uy * c2)
        overlap &= np.abs(dx * ux + dy * uy) < r1 + r2
    return overlap


def overlap_interval(dy, psi, half_self, half_other):
    """Interval (lo, hi) of longitudinal offsets dx = x_other - x_self for which an oriented
    box (heading ``psi``, |psi| < pi/2) and an axis-aligned box at lateral offset
    ``dy = y_other - y_self`` overlap: overlap iff lo < dx < hi.

    The four separating-axis conditions of :func:`boxes_overlap` are linear in dx for fixed
    dy, so each gives an interval and the overlap set is their intersection. This turns
    the 162 x 81 x N pairwise test of the game into two comparisons per pair.
    """
    dy = np.asarray(dy, dtype=float)
    c, s = np.cos(psi), np.sin(psi)
    ac, as_ = np.abs(c), np.abs(s)
    a1, b1 = half_self
    a2, b2 = half_other
    rx = a1 * ac + b1 * as_ + a2
    ry = a1 * as_ + b1 * ac + b2
    ru = a1 + a2 * ac + b2 * as_
    rn = b1 + a2 * as_ + b2 * ac
    # Each product / quotient once (this runs on every candidate sample of every vehicle
    # box at each controller step); the same operations as the four conditions above.
    dys, dyc = dy * s, dy * c
    lo = np.maximum(-rx, (-ru - dys) / c)
    hi = np.minimum(rx, (ru - dys) / c)
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        below, above = (dyc - rn) / s, (dyc + rn) / s
    # The normal-axis interval runs from below to above for s > 0 and from above to below
    # for s < 0: with rn > 0 (a box has a width) that is (min, max) of the two, the same
    # values as choosing by the sign of s (s = 0 is replaced below), at two cheap passes
    # instead of two np.where.
    l4 = np.minimum(below, above)
    h4 = np.maximum(below, above)
    flat = s == 0
    if flat.any():  # psi = 0: the normal axis is the y axis, dx plays no part
        inside = np.abs(dyc) < rn
        l4 = np.where(flat, np.where(inside, -np.inf, np.inf), l4)
        h4 = np.where(flat, np.where(inside, np.inf, -np.inf), h4)
    lo = np.maximum(lo, l4)
    hi = np.minimum(hi, h4)
    empty = np.abs(dy) >= ry
    return np.where(empty, np.inf, lo), np.where(empty, -np.inf, hi)


# ------------------------------------------------------------------------- rewards
def discount_weights(reward: RewardConfig, n: int) -> np.ndarray:
    """lambda^tau, tau = 0..n-1 (the reward at tau is read at the state after step tau)."""
    return reward.discount ** np.arange(n)


def road_status(x, y, psi, geometry, road: MergeRoad):
    """The road part of r2 and S_safe for poses (broadcasts): ``(inside_edges,
    hits_lane_end)`` of :meth:`MergeRoad.box_road_status`, the edges tested with
    ``geometry.road_half`` (the c-zone unless ``VehicleGeometry.road_margin`` is set)
    and the closed end of the acceleration lane with the c-zone. On the road = inside
    the edges and clear of the end."""
    return road.box_road_status(x, y, psi, *geometry.road_half, end_half=geometry.c_half)


def own_step_reward(x, y, v, psi, cfg: LFGCConfig, road: MergeRoad,
                    desired_speed: float, on_road=None) -> np.ndarray:
    """w2 r2 + w3 r3 + w4 r4 for one vehicle at each sample (broadcasts).

    ``on_road``: the on-road test of these poses if the caller has it already (the
    controller passes its :func:`road_status`); by default the c-zone on the road, the
    game's model of every player (part of the policy networks' fingerprint)."""
    w = cfg.reward
    if on_road is None:
        on_road = road.box_on_road(x, y, psi, *cfg.geometry.c_half)
    off_road = ~np.asarray(on_road)
    r3 = -np.abs(np.asarray(y) - road.lane_center(road.target_lane)) / road.lane_width
    r4 = -np.abs(np.asarray(v) - desired_speed) / cfg.library.ego_v_limits[1]
    return -w.w_offroad * off_road + w.w_target * r3 + w.w_speed * r4


def pair_step_penalty_interval(dx, lo_c, hi_c, lo_s, hi_s, reward: RewardConfig) -> np.ndarray:
    """w1 [c-zones overlap] + w5 [s-zones overlap] from precomputed intervals (>= 0)."""
    c = (dx > lo_c) & (dx < hi_c)
    s = (dx > lo_s) & (dx < hi_s)
    return reward.w_collision * c + reward.w_szone * s


def pair_step_penalty(x1, y1, psi1, x2, y2, psi2, cfg: LFGCConfig) -> np.ndarray:
    """w1 r1 + w5 r5 as a positive penalty for general poses (oriented boxes)."""
    g, w = cfg.geometry, cfg.reward
    c = boxes_overlap(x1, y1, psi1, g.c_half, x2, y2, psi2, g.c_half)
    s = boxes_overlap(x1, y1, psi1, g.s_half, x2, y2, psi2, g.s_half)
    return w.w_collision * c + w.w_szone * s


def collision_free(x1, y1, psi1, x2, y2, psi2, cfg: LFGCConfig) -> np.ndarray:
    """Pairwise part of S_safe: the collision boxes do not overlap."""
    h = cfg.geometry.c_half
    return ~boxes_overlap(x1, y1, psi1, h, x2, y2, psi2, h)
