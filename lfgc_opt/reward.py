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


#: Share of non-empty pairs below which :func:`overlap_interval` evaluates the interval on
#: those pairs only (gathered), above which on the whole broadcast array. Measured
#: (session 10): in dense traffic ~9 % of the (vehicle, candidate, sample) pairs are
#: laterally close enough to overlap; the gathered pass wins below ~15 % on the 162 x 44
#: arrays of one vehicle (186 vs 230 us at 5 %, equal at 15-20 %) and up to ~30 % on
#: arrays of 10^5 pairs (1.1 vs 3.7 ms at 5 %).
SPARSE_OVERLAP_SHARE = 0.15


def overlap_interval(dy, psi, half_self, half_other):
    """Interval (lo, hi) of longitudinal offsets dx = x_other - x_self for which an oriented
    box (heading ``psi``, |psi| < pi/2) and an axis-aligned box at lateral offset
    ``dy = y_other - y_self`` overlap: overlap iff lo < dx < hi.

    The four separating-axis conditions of :func:`boxes_overlap` are linear in dx for fixed
    dy, so each gives an interval and the overlap set is their intersection. This turns
    the 162 x 81 x N pairwise test of the game into two comparisons per pair.

    Pairs too far apart laterally to overlap at any dx (|dy| >= the lateral reach ``ry``)
    get the empty interval (inf, -inf) without the rest of the computation; when they are
    most of the array (dense traffic: vehicles in other lanes) the interval is computed on
    the remaining pairs only (:data:`SPARSE_OVERLAP_SHARE`), element by element the same
    operations, so the same values bit for bit.
    """
    c, s = np.cos(psi), np.sin(psi)
    return overlap_interval_cs(dy, c, s, half_self, half_other)


def overlap_interval_cs(dy, c, s, half_self, half_other):
    """:func:`overlap_interval` from cos(psi) and sin(psi) (a caller that has them for
    other pairs of the same poses: :func:`boxes_overlap_aligned`)."""
    dy = np.asarray(dy, dtype=float)
    ac, as_ = np.abs(c), np.abs(s)
    a1, b1 = half_self
    a2, b2 = half_other
    ry = a1 * as_ + b1 * ac + b2
    shape = np.broadcast_shapes(ry.shape, dy.shape, np.shape(a2))
    empty = np.broadcast_to(np.abs(dy) >= ry, shape)
    n_near = empty.size - int(np.count_nonzero(empty))
    if n_near > SPARSE_OVERLAP_SHARE * empty.size:
        lo, hi = _interval(dy, c, s, ac, as_, a1, b1, a2, b2)
        return np.where(empty, np.inf, lo), np.where(empty, -np.inf, hi)
    lo = np.full(shape, np.inf)
    hi = np.full(shape, -np.inf)
    if n_near:
        near = np.nonzero(~empty)

        def at(a):
            a = np.asarray(a)
            return a if a.ndim == 0 else np.broadcast_to(a, shape)[near]

        lo[near], hi[near] = _interval(*(at(a) for a in (dy, c, s, ac, as_, a1, b1, a2, b2)))
    return lo, hi


def _interval(dy, c, s, ac, as_, a1, b1, a2, b2):
    """The (lo, hi) of :func:`overlap_interval` before the lateral-reach test, from the
    heading's cos / sin (and their absolute values) and the half sizes (broadcast)."""
    rx = a1 * ac + b1 * as_ + a2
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
    if np.any(flat):  # psi = 0: the normal axis is the y axis, dx plays no part
        inside = np.abs(dyc) < rn
        l4 = np.where(flat, np.where(inside, -np.inf, np.inf), l4)
        h4 = np.where(flat, np.where(inside, np.inf, -np.inf), h4)
    return np.maximum(lo, l4), np.minimum(hi, h4)


def boxes_overlap_aligned(px, py, half_other, x, y, psi, half_self) -> np.ndarray:
    """Overlap ``(e, K, T)`` of K oriented boxes at (``x``, ``y``, ``psi``) ``(K, T)``
    with e axis-aligned boxes at (``px``, ``py``) ``(e, T)`` (half sizes ``half_other``:
    two ``(e, T)`` arrays; ``half_self``: the oriented boxes' (half length, half width)),
    sample by sample: ``lo < px - x < hi`` with :func:`overlap_interval`.

    The same booleans as the dense test, computed only for the (box e, sample t) pairs
    that some of the K boxes can reach: a pair whose box lies farther from the K boxes'
    x (or y) range at t than the largest longitudinal (lateral) reach of any of them
    cannot overlap (the bound uses the very sums the interval is built from, so it is
    exact in floating point). In recorded or dense traffic most vehicles are ahead,
    behind or lanes away at most samples."""
    c, s = np.cos(psi), np.sin(psi)
    ac, as_ = np.abs(c), np.abs(s)
    a1, b1 = half_self
    hx, hy = half_other
    reach_x = (a1 * ac + b1 * as_).max(axis=0) + hx  # (e, T), >= every interval's rx
    reach_y = (a1 * as_ + b1 * ac).max(axis=0) + hy  # >= every ry
    keep = ((px - x.max(axis=0) < reach_x) & (px - x.min(axis=0) > -reach_x)
            & (py - y.max(axis=0) < reach_y) & (py - y.min(axis=0) > -reach_y))
    out = np.zeros((px.shape[0], x.shape[0], px.shape[1]), bool)
    pe, pt = np.nonzero(keep)
    if len(pe):
        lo, hi = overlap_interval_cs(py[pe, pt, None] - y[:, pt].T, c[:, pt].T, s[:, pt].T,
                                     half_self, (hx[pe, pt, None], hy[pe, pt, None]))
        dx = px[pe, pt, None] - x[:, pt].T  # (P, K)
        out[pe, :, pt] = (dx > lo) & (dx < hi)
    return out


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
