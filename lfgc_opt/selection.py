"""The paper's selection of interacting vehicles (Sec. V-C, Fig. "Selection of interacting
vehicles"), on plain arrays: shared by the recorded-data replays
(:func:`lfgc_opt.data.select_interacting`, over ``Track`` objects) and the measured-state
interface (:class:`lfgc_opt.interface.MergeController`, over measurements).
"""

from __future__ import annotations

import numpy as np


def select_interacting_indices(x_ego: float, v_ego: float, rears, ids, headway_s: float = 2.0,
                               n: int = 3) -> np.ndarray:
    """Indices (front to back, at most ``n``) of the interacting vehicles among target-lane
    candidates with rear bumpers ``rears`` (``x - length / 2``) and ``ids``.

    The selection box ends ``headway_s`` seconds of ego travel ahead of the ego centre,
    ``x_box = x_ego + headway_s * max(v_ego, 0)``. The first interacting vehicle is the one
    whose rear lies closest behind ``x_box`` (the front-most target-lane vehicle within the
    box, or the nearest one behind it); the next ones follow it backwards. Vehicles
    entirely ahead of the box are not interacting (they are environment vehicles). Ties
    in the rear position are broken by id.
    """
    rears = np.asarray(rears, dtype=float).reshape(-1)
    if len(rears) == 0 or n <= 0:
        return np.zeros(0, dtype=int)
    x_box = float(x_ego + headway_s * max(float(v_ego), 0.0))
    inside = np.flatnonzero(rears <= x_box)
    if len(inside) == 0:
        return np.zeros(0, dtype=int)
    id_key = np.array([ids[k] for k in inside])
    order = inside[np.lexsort((id_key, -rears[inside]))]
    return order[:n]
