"""The figure of one replayed merge (:func:`plot_replay`): top views and x(t), y(t) of
the LFGC ego against the recorded human, and the role beliefs.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..sim.simulator import EpisodeResult
from .replay_scenarios import ReplaySetup


# --------------------------------------------------------------------------------------
# figure
# --------------------------------------------------------------------------------------
def _box_corners(x, y, psi, length, width) -> np.ndarray:
    c, s = np.cos(psi), np.sin(psi)
    hl, hw = 0.5 * length, 0.5 * width
    local = np.array([[hl, hw], [-hl, hw], [-hl, -hw], [hl, -hw]])
    return np.column_stack([x + local[:, 0] * c - local[:, 1] * s,
                            y + local[:, 0] * s + local[:, 1] * c])


def plot_replay(result: EpisodeResult, setup: ReplaySetup, path, row: dict | None = None,
                n_snapshots: int = 5) -> Path:
    """The paper's successful-merge figure for a replay, saved as PNG (Agg backend).

    Top: ``n_snapshots`` top views evenly spread over the episode, LFGC ego in blue, the
    human's recorded position as a grey box, interacting vehicles in red, environment
    vehicles in black. Bottom: x(t) and y(t) of the LFGC ego and of the human (recorded
    merge time and the LFGC's crossing of the marking marked), and the role beliefs.
    """
    from matplotlib.patches import Polygon

    from ..sim.plotting import plot_beliefs, pyplot, save_figure

    plt = pyplot()

    road = setup.scenario.road
    g = setup.cfg.geometry
    W = road.lane_width
    t = result.t
    h = setup.human
    inter = set(setup.interacting_ids)
    snap_t = np.linspace(0.0, t[-1], n_snapshots)
    snap_k = [int(np.argmin(np.abs(t - ts))) for ts in snap_t]

    fig = plt.figure(figsize=(13, 2.0 * n_snapshots + 3.4))
    gs = fig.add_gridspec(n_snapshots + 1, 3, height_ratios=[1.0] * n_snapshots + [2.2])
    y_lo, y_hi = road.y_min - 0.6, 2.5 * W
    for r, k in enumerate(snap_k):
        ax = fig.add_subplot(gs[r, :])
        ex = result.ego[k, 0]
        x_lo, x_hi = ex - 70.0, ex + 70.0
        ax.fill_between([x_lo, min(road.accel_lane_end, x_hi)], road.y_min,
                        road.merge_boundary_y, color="0.93", zorder=0)
        ax.fill_between([x_lo, x_hi], road.merge_boundary_y, y_hi, color="0.86", zorder=0)
        for m in range(3):
            ax.axhline(road.merge_boundary_y + m * W, color="0.5" if m == 0 else "w", lw=1,
                       ls="--", zorder=0.5)
        if x_lo <= road.accel_lane_end <= x_hi:
            ax.plot([road.accel_lane_end] * 2, [road.y_min, road.merge_boundary_y], "k-", lw=2)
        for j, vid in enumerate(result.other_ids):
            ox, oy = result.others[k, j, 0], result.others[k, j, 1]
            if not (x_lo - 10 <= ox <= x_hi + 10 and y_lo - 2 <= oy <= y_hi + 2):
                continue
            tr = setup.tracks[vid]
            psi = float(np.interp(t[k], tr.t, tr.psi)) if t[k] <= tr.t_last else tr.psi[-1]
            is_int = vid in inter
            extrap = t[k] > tr.t_last + 1e-9
            ax.add_patch(Polygon(_box_corners(ox, oy, psi, tr.length or g.length,
                                              tr.width or g.width), closed=True,
                                 facecolor="tab:red" if is_int else "0.15",
                                 alpha=0.35 if extrap else 0.85, edgecolor="k", lw=0.6,
                                 ls=":" if extrap else "-", zorder=2))
            ax.annotate(str(vid), (ox, oy), fontsize=6, ha="center", va="center",
                        color="w", zorder=3)
        if t[k] <= h.t_last + 1e-9:
            hs = h.state_at(t[k])
            ax.add_patch(Polygon(_box_corners(hs[0], hs[1], hs[3], h.length, h.width),
                                 closed=True, facecolor="0.6", alpha=0.6, edgecolor="0.3",
                                 ls="--", lw=0.8, zorder=2.5))
        e = result.ego[k]
        ax.add_patch(Polygon(_box_corners(e[0], e[1], e[3], g.length, g.width), closed=True,
                             facecolor="tab:blue", edgecolor="navy", lw=1.0, zorder=4))
        ax.set_xlim(x_lo, x_hi)
        ax.set_ylim(y_lo, y_hi)
        ax.set_ylabel("y [m]", fontsize=7)
        ax.tick_params(labelsize=7)
        ax.text(0.005, 0.92, f"t = {t[k]:.1f} s", transform=ax.transAxes, fontsize=8,
                va="top", bbox={"fc": "w", "ec": "none", "alpha": 0.8})
        ax.set_aspect("auto")
    fig.axes[-1].set_xlabel("x [m] (blue: LFGC ego, grey: human recorded, red: interacting, "
                            "black: environment; faded: recording ended, extrapolated)",
                            fontsize=7)

    # x(t)
    ax = fig.add_subplot(gs[-1, 0])
    for j, vid in enumerate(result.other_ids):
        if vid in inter:
            ax.plot(t, result.others[:, j, 0], color="tab:red", lw=1, alpha=0.7)
            ax.annotate(str(vid), (t[-1], result.others[-1, j, 0]), fontsize=6,
                        color="tab:red")
    rec = h.t <= h.t_last + 1e-9
    ax.plot(h.t[rec], h.x[rec], color="0.5", lw=2.5, ls="--", label="human (recorded)")
    ax.plot(t, result.ego[:, 0], color="tab:blue", lw=2, label="LFGC ego")
    ax.axhline(road.accel_lane_end, color="k", lw=1, ls=":", label="merge-lane end")
    _mark_times(ax, row, setup)
    ax.set_xlabel("t [s]")
    ax.set_ylabel("x [m]")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=6, loc="upper left")
    # y(t)
    ax = fig.add_subplot(gs[-1, 1])
    ax.plot(h.t[rec], h.y[rec], color="0.5", lw=2.5, ls="--", label="human (recorded)")
    ax.plot(t, result.ego[:, 1], color="tab:blue", lw=2, label="LFGC ego")
    ax.axhline(road.merge_boundary_y, color="0.4", lw=1, ls="--", label="lane marking")
    ax.axhline(road.lane_center(1), color="0.7", lw=1, ls=":", label="target-lane centre")
    _mark_times(ax, row, setup)
    ax.set_xlabel("t [s]")
    ax.set_ylabel("y [m]")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=6, loc="lower right")
    # beliefs
    ax = fig.add_subplot(gs[-1, 2])
    if result.beliefs:
        plot_beliefs(result, ax)
    else:
        ax.text(0.5, 0.5, "no interacting vehicle", ha="center", va="center")
        ax.set_axis_off()
    outcome = (row or {}).get("outcome", result.outcome)
    tc = (row or {}).get("t_cross")
    ttl = f"{result.scenario} [{result.controller}]: {outcome}"
    if tc is not None and setup.human_merge_time is not None:
        ttl += f", LFGC crosses at {tc:.1f} s, human at {setup.human_merge_time:.1f} s"
    vr = (row or {}).get("desired_speed_range")
    if vr:
        ttl += f"; v_des = {vr[0]:.1f}-{vr[1]:.1f} m/s"
    if setup.ego_lc_elapsed is not None:
        ttl += f"; starts mid-lane-change ({setup.ego_lc_elapsed:.2f} s in)"
    fig.suptitle(ttl, fontsize=10)
    return save_figure(fig, path, dpi=110)


def _mark_times(ax, row, setup):
    if setup.human_merge_time is not None:
        ax.axvline(setup.human_merge_time, color="0.5", lw=1, ls="--")
    if row and row.get("t_cross") is not None:
        ax.axvline(row["t_cross"], color="tab:blue", lw=1, ls="--")
