"""Figures of an episode: role beliefs and the time history of the merge (Sec. V figures).

No backend is chosen at import (importing the package must not change a user's
matplotlib set-up). Where a figure is made, :func:`pyplot` selects the file-only Agg
backend if, and only if, nothing else chose one: pyplot not imported yet, no
``MPLBACKEND`` and no display (``DISPLAY`` / ``WAYLAND_DISPLAY``). Figures are only
written to files, never shown.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

import matplotlib
import numpy as np
from matplotlib.collections import PatchCollection
from matplotlib.patches import Rectangle

from ..road import MergeRoad


def pyplot():
    """``matplotlib.pyplot``, with the Agg backend selected first if no backend was
    chosen by the user or the environment (see the module docstring)."""
    if "matplotlib.pyplot" not in sys.modules and not any(
            os.environ.get(k) for k in ("MPLBACKEND", "DISPLAY", "WAYLAND_DISPLAY")):
        matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


VEHICLE_COLOURS = ("tab:red", "tab:pink", "tab:green", "tab:orange", "tab:purple",
                   "tab:brown", "tab:olive", "tab:cyan")


def plot_beliefs(result, ax=None):
    """P(sigma_k = leader) of each interacting vehicle over time (the paper's (x-1) panels)."""
    plt = pyplot()
    ax = ax or plt.gca()
    for j, (vid, b) in enumerate(result.beliefs.items()):
        ax.plot(result.belief_t, b, "o-", color=VEHICLE_COLOURS[j % len(VEHICLE_COLOURS)],
                label=f"vehicle {vid}", ms=3)
    ax.set_ylim(-0.05, 1.05)
    ax.set_xlabel("t [s]")
    ax.set_ylabel("P(leader)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="best")
    return ax


def plot_time_history(result, road: MergeRoad, ax=None, every: float = 1.0,
                      length: float = 5.0, width: float = 2.0, vmin=None, vmax=None):
    """Top view of the vehicles every ``every`` seconds, boxes filled by speed.

    Outline colour identifies the vehicle (blue: ego); fill colour is the speed.
    """
    plt = pyplot()
    ax = ax or plt.gca()
    t = result.t
    idx = np.unique(np.round(np.arange(0, t[-1] + 1e-9, every) / (t[1] - t[0])).astype(int))
    idx = idx[idx < len(t)]
    n_oth = result.others.shape[1]
    speeds = [result.ego[idx, 2]] + [result.others[idx, j, 2] for j in range(n_oth)]
    allv = np.concatenate(speeds) if speeds else np.array([0.0])
    norm = plt.Normalize(vmin if vmin is not None else allv.min(),
                         vmax if vmax is not None else allv.max() + 1e-6)
    cmap = plt.get_cmap("viridis")
    xs = np.concatenate([result.ego[idx, 0]] + [result.others[idx, j, 0]
                                                 for j in range(result.others.shape[1])])
    x_lo, x_hi = xs.min() - 10, xs.max() + 10
    if road.accel_lane_end < x_hi + 60:
        x_hi = max(x_hi, road.accel_lane_end + 10)
    # Road: lane markers and the end of the acceleration lane.
    W = road.lane_width
    ax.fill_between([x_lo, road.accel_lane_end], road.y_min, road.merge_boundary_y,
                    color="0.93", zorder=0)
    ax.fill_between([x_lo, x_hi], road.merge_boundary_y, road.y_max, color="0.85", zorder=0)
    for k in range(road.n_main_lanes + 1):
        ax.axhline(road.merge_boundary_y + k * W, color="w" if k else "0.5", lw=1, ls="--",
                   zorder=0.5)
    ax.plot([road.accel_lane_end] * 2, [road.y_min, road.merge_boundary_y], "k-", lw=2)

    def boxes(x, y, v, edge):
        patches = [Rectangle((xi - length / 2, yi - width / 2), length, width) for xi, yi in
                   zip(x, y)]
        pc = PatchCollection(patches, facecolor=cmap(norm(v)), edgecolor=edge, lw=1.2,
                             zorder=2, alpha=0.9)
        ax.add_collection(pc)

    boxes(result.ego[idx, 0], result.ego[idx, 1], result.ego[idx, 2], "tab:blue")
    for j, vid in enumerate(result.other_ids):
        o = result.others[idx, j]
        boxes(o[:, 0], o[:, 1], o[:, 2], VEHICLE_COLOURS[j % len(VEHICLE_COLOURS)])
        ax.annotate(str(vid), (o[0, 0], o[0, 1]), fontsize=7, ha="center", va="center",
                    zorder=3)
    ax.annotate("ego", (result.ego[0, 0], result.ego[0, 1]), fontsize=7, ha="center",
                va="center", zorder=3)
    ax.set_xlim(x_lo, x_hi)
    ax.set_ylim(road.y_min - 0.5, road.y_max + 0.5)
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    sm = plt.cm.ScalarMappable(norm=norm, cmap=cmap)
    plt.colorbar(sm, ax=ax, label="speed [m/s]", fraction=0.03, pad=0.01)
    return ax


def plot_positions(result, ax=None, vmin=None, vmax=None):
    """Longitudinal position of every vehicle over time, coloured by speed.

    The ego is drawn with a thicker outline; its marker turns from hollow to filled when
    it has crossed the lane marker into the target lane, so the slot it merged into can
    be read off where its curve enters between the others.
    """
    plt = pyplot()
    ax = ax or plt.gca()
    t = result.t
    allv = np.concatenate([result.ego[:, 2], result.others[:, :, 2].ravel()])
    norm = plt.Normalize(vmin if vmin is not None else allv.min(),
                         vmax if vmax is not None else allv.max() + 1e-6)
    for j, vid in enumerate(result.other_ids):
        c = VEHICLE_COLOURS[j % len(VEHICLE_COLOURS)]
        ax.plot(t, result.others[:, j, 0], color=c, lw=3, alpha=0.35)
        ax.scatter(t[::5], result.others[::5, j, 0], c=result.others[::5, j, 2], cmap="viridis",
                   norm=norm, s=10, zorder=3)
        ax.annotate(f"{vid}", (t[-1], result.others[-1, j, 0]), fontsize=8, color=c,
                    xytext=(3, 0), textcoords="offset points", va="center")
    ax.plot(t, result.ego[:, 0], color="tab:blue", lw=3, alpha=0.5)
    sc = ax.scatter(t[::5], result.ego[::5, 0], c=result.ego[::5, 2], cmap="viridis", norm=norm,
                    s=14, zorder=4, edgecolors="tab:blue", linewidths=0.6)
    ax.annotate("ego", (t[-1], result.ego[-1, 0]), fontsize=8, color="tab:blue",
                xytext=(3, 0), textcoords="offset points", va="center")
    ax.set_xlabel("t [s]")
    ax.set_ylabel("x [m]")
    ax.grid(alpha=0.3)
    plt.colorbar(sc, ax=ax, label="speed [m/s]", fraction=0.04, pad=0.01)
    return ax


def plot_episode(result, road: MergeRoad, path, title: str | None = None) -> Path:
    """Beliefs, positions over time and a top view of the merge, saved as PNG."""
    plt = pyplot()
    fig = plt.figure(figsize=(15, 3.6))
    gs = fig.add_gridspec(1, 3, width_ratios=(1.1, 1.6, 3.2))
    plot_beliefs(result, fig.add_subplot(gs[0]))
    plot_positions(result, fig.add_subplot(gs[1]))
    plot_time_history(result, road, fig.add_subplot(gs[2]), every=2.0)
    fig.suptitle(title or f"{result.scenario}: {result.outcome}, slot {result.merge_slot}",
                 fontsize=10)
    return save_figure(fig, path, dpi=120)


def save_figure(fig, path, dpi: int = 110) -> Path:
    """Lay out ``fig``, write it to ``path`` (folders created) and close it."""
    plt = pyplot()
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=dpi)
    plt.close(fig)
    return path
