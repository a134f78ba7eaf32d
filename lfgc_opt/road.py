"""Forced-merge road: main lanes and an acceleration lane that ends (Sec. II, V).

Road frame: x longitudinal, y lateral (left positive). Lane 0 is the acceleration lane,
centred at y = 0; main lanes 1..n are centred at y = i * lane_width. Lane 1 is the
target lane. The acceleration lane is drivable for x <= ``accel_lane_end``; past it only
the main lanes are. The drivable area is therefore an L-shaped polygon.

Optionally (``merge_start_x``) the lane marker between the acceleration lane and the target
lane is solid before x = ``merge_start_x``: a box straddling it there is off the road, so no
candidate leaves the acceleration lane before that point (a ramp joining the road, e.g.
highway-env's merge-v0 at x = 230 m).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .validation import (
    LFGCInputError,
    fmt,
    is_number,
    require_int,
    require_number,
    require_positive,
)

#: |accel_lane_end| beyond this [m] is refused: a merge road is not 1000 km long, and
#: 1e308 overflows every distance computed from it.
MAX_ROAD_EXTENT = 1e6


@dataclass(frozen=True)
class MergeRoad:
    """Geometry of the merge (all configurable).

    *choose*: lane width 3.7 m (US standard), two main lanes, acceleration lane ending at
    x = 300 m from the scenario origin. ``merge_start_x`` (default None: no restriction):
    leaving the acceleration lane is allowed only from this x on (solid marker before it).
    """

    lane_width: float = 3.7
    n_main_lanes: int = 2
    accel_lane_end: float = 300.0
    merge_start_x: float | None = None

    def __post_init__(self):
        require_positive("MergeRoad.lane_width", self.lane_width)
        if self.lane_width > 10.0:
            raise LFGCInputError(f"MergeRoad.lane_width must be <= 10 m (a lane), got "
                                 f"{fmt(self.lane_width)}")
        if isinstance(self.n_main_lanes, bool) or not isinstance(self.n_main_lanes, int) \
                or self.n_main_lanes < 1:
            raise LFGCInputError(
                f"MergeRoad.n_main_lanes must be an integer >= 1, got {fmt(self.n_main_lanes)}"
            )
        require_int("MergeRoad.n_main_lanes", self.n_main_lanes, 1, 20)
        if is_number(self.accel_lane_end) and not np.isfinite(self.accel_lane_end):
            raise LFGCInputError(
                f"MergeRoad.accel_lane_end must be finite, got {fmt(self.accel_lane_end)}"
            )
        require_number("MergeRoad.accel_lane_end", self.accel_lane_end)
        if abs(self.accel_lane_end) > MAX_ROAD_EXTENT:
            raise LFGCInputError(f"MergeRoad.accel_lane_end must lie in [-{MAX_ROAD_EXTENT:g}, "
                                 f"{MAX_ROAD_EXTENT:g}] m, got {fmt(self.accel_lane_end)}")
        if self.merge_start_x is not None and not (
                np.isfinite(self.merge_start_x) and self.merge_start_x < self.accel_lane_end):
            raise LFGCInputError(
                f"MergeRoad.merge_start_x must be finite and < accel_lane_end = "
                f"{self.accel_lane_end!r}, got {self.merge_start_x!r}"
            )

    @property
    def merge_lane(self) -> int:
        return 0

    @property
    def target_lane(self) -> int:
        return 1

    @property
    def y_min(self) -> float:
        """Right edge of the acceleration lane."""
        return -0.5 * self.lane_width

    @property
    def y_max(self) -> float:
        """Left edge of the leftmost main lane."""
        return (self.n_main_lanes + 0.5) * self.lane_width

    @property
    def merge_boundary_y(self) -> float:
        """Lane marker between the acceleration lane and the target lane."""
        return 0.5 * self.lane_width

    def lane_center(self, lane) -> np.ndarray:
        return np.asarray(lane, dtype=float) * self.lane_width

    def lane_of(self, y) -> np.ndarray:
        """Index of the lane containing lateral position ``y`` (clipped to the road)."""
        idx = np.floor(np.asarray(y, dtype=float) / self.lane_width + 0.5).astype(int)
        return np.clip(idx, 0, self.n_main_lanes)

    def box_on_road(self, x, y, psi, half_length, half_width) -> np.ndarray:
        """True where an oriented rectangle lies entirely in the drivable area.

        Exact for the L-shaped area: every corner within the lateral road edges, and the
        box disjoint from the region past the acceleration-lane end (the quadrant
        x > accel_lane_end, y < merge_boundary_y), tested with separating axes.
        With ``merge_start_x`` the marker before it is a road edge: a box whose world
        extents reach x < merge_start_x and straddle the marker is off the road (exact in y,
        conservative by the box's corner in x). Broadcasts over arrays of poses.
        """
        inside_edges, hits_end = self.box_road_status(x, y, psi, half_length, half_width)
        return inside_edges & ~hits_end

    def box_road_status(self, x, y, psi, half_length, half_width, end_half=None):
        """The two parts of :meth:`box_on_road`: ``(inside_edges, hits_lane_end)``.

        ``inside_edges``: every corner within the lateral road edges; ``hits_lane_end``:
        the box touches the closed part of the acceleration lane past its end (x >
        accel_lane_end, y < merge_boundary_y). The controller treats the latter as an
        obstacle -- the end barrier -- like a vehicle, not as a mere road departure.
        ``end_half``: (half length, half width) of the box tested against the lane end
        instead (default: the same box), e.g. the footprint for the edges and the c-zone
        for the end (:func:`lfgc_opt.reward.road_status`).
        """
        x, y, psi = np.broadcast_arrays(*(np.asarray(a, dtype=float) for a in (x, y, psi)))
        # Bounds of the world-axis extents without trigonometry (|sin psi| <= |psi|,
        # |cos psi| <= 1): ex <= hl + hw |psi|, ey <= hl |psi| + hw. Only the poses whose
        # bounds reach a lateral edge, or the closed part of the acceleration lane,
        # need the exact test (exact; it keeps the 0.1 s grid cheap in the hot path).
        a = np.abs(psi)
        ey_ub = half_length * a + half_width
        inside_edges = np.ones(x.shape, bool)
        hits_end = np.zeros(x.shape, bool)
        near_edge = (y - ey_ub < self.y_min) | (y + ey_ub > self.y_max)
        if near_edge.any():
            xe, ye, pe = x[near_edge], y[near_edge], psi[near_edge]
            c, s = np.abs(np.cos(pe)), np.abs(np.sin(pe))
            ey = half_length * s + half_width * c
            inside_edges[near_edge] = (ye - ey >= self.y_min - 1e-9) & (ye + ey <= self.y_max
                                                                          + 1e-9)
        if self.merge_start_x is not None:
            # Before merge_start_x the marker is a road edge (a solid line): a box whose
            # world extents reach x < merge_start_x and straddle the marker is off the
            # road (exact in y, conservative by the box's corner in x).
            qy = self.merge_boundary_y
            near_mark = ((x - half_length - half_width * a < self.merge_start_x)
                         & (y - ey_ub < qy) & (y + ey_ub > qy))
            if near_mark.any():
                xm, ym, pm = x[near_mark], y[near_mark], psi[near_mark]
                c, s = np.abs(np.cos(pm)), np.abs(np.sin(pm))
                ex = half_length * c + half_width * s
                ey = half_length * s + half_width * c
                inside_edges[near_mark] &= ~((xm - ex < self.merge_start_x)
                                             & (ym - ey < qy - 1e-9) & (ym + ey > qy + 1e-9))
        if end_half is not None and tuple(end_half) != (half_length, half_width):
            half_length, half_width = end_half
            ey_ub = half_length * a + half_width
        near_end = ((x + half_length + half_width * a > self.accel_lane_end)
                    & (y - ey_ub < self.merge_boundary_y))
        if near_end.any():
            xe, ye, pe = x[near_end], y[near_end], psi[near_end]
            c, s = np.cos(pe), np.sin(pe)
            ex = half_length * np.abs(c) + half_width * np.abs(s)
            ey = half_length * np.abs(s) + half_width * np.abs(c)
            hits_end[near_end] = self._touches_closed_quadrant(xe, ye, c, s, ex, ey,
                                                               half_length, half_width)
        return inside_edges, hits_end

    def stop_overshoot(self, x, y, psi, v, decel: float, body_half, front_half,
                       margin: float = 0.0):
        """How far [m] past the end of the acceleration lane the ego would come to rest
        from each pose if it braked now at ``decel`` [m/s^2] (> 0) along its path; 0 where
        it stops before the end, and 0 for poses whose ``body_half`` box (the footprint)
        no longer reaches into the acceleration lane (merged, or far enough across the
        marking). The resting point is the front of the ``front_half`` box (the c-zone):
        x + its world x extent + v^2 / (2 decel); the speed v >= vx makes it conservative.
        Broadcasts over arrays of poses. ``margin`` [m]: the resting point must be that
        far before the end (the overshoot is measured from ``accel_lane_end - margin``); a
        scalar, or an array broadcasting against the poses (a margin per pose).

        The lane end is a wall: a pose with a positive overshoot has no way left to stop
        in the lane, so a plan through it depends on merging in time.
        """
        margin = np.asarray(margin, dtype=float)
        excess = self.resting_excess(x, y, psi, v, decel, body_half, front_half,
                                     max_margin=float(np.max(margin)))
        return np.maximum(excess + margin, 0.0)

    def resting_excess(self, x, y, psi, v, decel: float, body_half, front_half,
                       max_margin: float = 0.0) -> np.ndarray:
        """The resting point of :meth:`stop_overshoot` minus ``accel_lane_end`` [m] for
        each pose (positive: past the end), -inf for the poses whose ``body_half`` box
        no longer reaches into the acceleration lane and for those whose resting point
        is certainly more than ``max_margin`` before the end (so any margin up to
        ``max_margin`` gives ``max(excess + margin, 0)`` = the overshoot). One
        evaluation serves several margins (the controller's plain stop margin and the
        merge room)."""
        x, y, psi, v = np.broadcast_arrays(*(np.asarray(a, dtype=float) for a in (x, y, psi, v)))
        # Only poses whose resting point may come within max_margin of the end (front
        # extent <= hl + hw |psi|) and that may be in the lane need the exact test.
        out = np.full(x.shape, -np.inf)
        end = self.accel_lane_end
        a = np.abs(psi)
        rest_ub = x + front_half[0] + front_half[1] * a + v * v / (2.0 * decel)
        cand = (rest_ub > end - max_margin) & (
            y - (body_half[0] * a + body_half[1]) < self.merge_boundary_y)
        if cand.any():
            xe, ye, pe, ve = x[cand], y[cand], psi[cand], v[cand]
            c, s = np.abs(np.cos(pe)), np.abs(np.sin(pe))
            in_lane = ye - (body_half[0] * s + body_half[1] * c) < self.merge_boundary_y
            rest = xe + front_half[0] * c + front_half[1] * s + ve * ve / (2.0 * decel)
            out[cand] = np.where(in_lane, rest - end, -np.inf)
        return out

    def lane_end_cap(self, y, half_length) -> np.ndarray:
        """Largest centre x a vehicle at lateral position ``y`` can reach: ``accel_lane_end
        - half_length`` while it is in the acceleration lane (``y`` below the marking: the
        lane end is a wall for every vehicle in it, not only for the ego), +inf in the
        main lanes. Broadcasts; used to cap the predicted x of other vehicles, which
        their own models (the game's eq. (4) `eqn:double_int` double integrator, constant speed)
        would carry through the barrier."""
        y = np.asarray(y, dtype=float)
        return np.where(y < self.merge_boundary_y,
                        self.accel_lane_end - np.asarray(half_length, dtype=float), np.inf)

    def _touches_closed_quadrant(self, x, y, c, s, ex, ey, hl, hw) -> np.ndarray:
        qx, qy = self.accel_lane_end, self.merge_boundary_y
        # Axis x: quadrant spans [qx, inf); separated if box max x <= qx.
        sep = x + ex <= qx
        # Axis y: quadrant spans (-inf, qy]; separated if box min y >= qy.
        sep |= y - ey >= qy
        # Box axes u = (c, s) and n = (-s, c). Quadrant points are (qx + a, qy - b), a, b >= 0;
        # their projection on axis (ax, ay) is p0 + a*ax - b*ay: bounded below iff ax >= 0 and
        # ay <= 0, bounded above iff ax <= 0 and ay >= 0.
        for ax_, ay_, half in ((c, s, hl), (-s, c, hw)):
            p0 = qx * ax_ + qy * ay_
            centre = x * ax_ + y * ay_
            lo = np.where((ax_ >= 0) & (ay_ <= 0), p0, -np.inf)
            hi = np.where((ax_ <= 0) & (ay_ >= 0), p0, np.inf)
            sep |= (centre + half <= lo) | (centre - half >= hi)
        return ~sep


def require_same_road(road: MergeRoad, part, owner: str, part_name: str,
                      reference: str = "controller") -> None:
    """Refuse a part built for another road: the road of ``part`` (a policy, refiner or
    scenario: its ``.road``; or a :class:`MergeRoad` itself; a part without a road is not
    checked) must equal ``road``, the controller's.

    The road reaches the policy, the controller, the refiner and the scenario separately
    (issue 13); a policy predicting for a 300 m acceleration lane inside a controller
    planning for 200 m would give wrong predictions without any error. Raises
    :class:`LFGCInputError` naming every field that differs with both values, e.g.
    ``SampledLFGC: the policy's road differs from the controller's: accel_lane_end 250.0
    (policy) vs 300.0 (controller)`` (``reference`` names the owner of ``road``).
    """
    other = part if isinstance(part, MergeRoad) else getattr(part, "road", None)
    if other is None or other is road or other == road:
        return
    names = ("lane_width", "n_main_lanes", "accel_lane_end", "merge_start_x")
    diffs = [f"{n} {getattr(other, n, None)!r} ({part_name}) vs {getattr(road, n)!r} "
             f"({reference})" for n in names if getattr(other, n, None) != getattr(road, n)]
    raise LFGCInputError(f"{owner}: the {part_name}'s road differs from the {reference}'s: "
                         + ("; ".join(diffs) or f"{other!r} vs {road!r}"))
