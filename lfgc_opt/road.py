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

from .validation import LFGCInputError, require_positive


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
        if not isinstance(self.n_main_lanes, int) or self.n_main_lanes < 1:
            raise LFGCInputError(
                f"MergeRoad.n_main_lanes must be an integer >= 1, got {self.n_main_lanes!r}"
            )
        if not np.isfinite(self.accel_lane_end):
            raise LFGCInputError(
                f"MergeRoad.accel_lane_end must be finite, got {self.accel_lane_end!r}"
            )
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
        x, y, psi = np.broadcast_arrays(*(np.asarray(a, dtype=float) for a in (x, y, psi)))
        c, s = np.cos(psi), np.sin(psi)
        # Extents of the box along the world axes.
        ex = half_length * np.abs(c) + half_width * np.abs(s)
        ey = half_length * np.abs(s) + half_width * np.abs(c)
        inside_edges = (y - ey >= self.y_min - 1e-9) & (y + ey <= self.y_max + 1e-9)
        if self.merge_start_x is not None:
            qy = self.merge_boundary_y
            inside_edges &= ~((x - ex < self.merge_start_x) & (y - ey < qy - 1e-9)
                              & (y + ey > qy + 1e-9))
        return inside_edges & ~self._touches_closed_quadrant(x, y, c, s, ex, ey,
                                                             half_length, half_width)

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
