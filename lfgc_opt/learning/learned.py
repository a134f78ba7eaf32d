"""Imitation-learned leader/follower policies (Sec. III-B): one MLP per role.

:class:`LearnedPolicy` implements the :class:`~lfgc_opt.policies.Policy` interface with two
small networks (leader, follower) trained by DAgger on the exact game
(:mod:`lfgc_opt.learning.training`). Each network classifies a pair state over vehicle k's 81
trajectories; ``choose`` returns the argmax.

Features (:func:`pair_features`) are *relative*, never the absolute x: the game is
invariant to a common shift of both vehicles along the road except through the distance
of the ego to the end of the acceleration lane, so that distance is a feature and the
road's ``accel_lane_end`` itself is not part of the model (a model trained on one road
applies to any road with the same lane width). The features (numbered as in
:func:`pair_features_reference`; the fast :class:`FeatureMap` used for training and
inference emits the same columns grouped as linear block, indicators, reach gaps,
see ``FeatureMap.order``):

====  ==========================================================  =====================
 #    feature                                                     scaling
====  ==========================================================  =====================
 0    dx = x_k - x_ego, clipped to [-150, 150] m                  / 50
 1    d_end = accel_lane_end - x_ego, clipped to [-30, 200] m     / 100
 2    y_ego / lane_width                                          -
 3    (y_k - y_ego) / lane_width                                  -
 4    vx_ego                                                      (v - 25) / 10
 5    vy_ego                                                      / 2
 6    ay_ego                                                      / 2
 7    changing lane (lc_elapsed >= 0)                             0 / 1
 8    lc_elapsed / T_lc (0 when lane keeping)                     -
 9    lane (0 = acceleration lane, 1 = target lane)               -
 10   v_k                                                         (v - 25) / 10
 11   v_k - vx_ego                                                / 10
 12   headroom of k to its top speed, v_max - v_k in [-4, 4]      / 4
 13   headroom of k to its lowest speed, v_k - v_min in [-4, 4]   / 4
 14   headroom of the ego to its top speed, v_max - vx in [-4, 4] / 4
 15+  saturation indicators, j = 1..N: v_k + j a_max dT >= v_max, 0 / 1
      v_k + j a_min dT <= v_min, vx + j a_max dT >= v_max_ego,
      vx + j a_min dT <= v_min_ego (a_max/a_min: the largest /
      smallest acceleration level)
 +    reach gaps, tau = 1..N: dx + v_k tau dT - (ego displacement    / 20, clipped to
      after tau steps of a_min), then the same with a_max           [-150, 150] m first
====  ==========================================================  =====================

ax_ego is not a feature: the ego library (hence the game) does not depend on it (the
longitudinal profiles start from x and vx only), so rows differing only in ax are one
state for the policy. The clip ranges cover everything the 4 s horizon can reach
(|relative speed| <= 27 m/s, ego travel <= 140 m). The reach gaps are k's
constant-speed position relative to the ego's slowest and fastest reachable positions
after each step: the follower's choice is the fastest profile that keeps k clear of the
ego's worst case, a staircase in dx whose steps are thresholds on exactly these gaps
(they raised held-out follower agreement by several points). The saturation
features (12-14 and the indicators) make the speed limits easy to learn: there many of
the 81 profiles give the same trajectory, the expert's Q values tie exactly and its
tie-break (first index) decides -- and the tie sets change exactly at v_max - j a_max dT,
values that closed-loop predictions hit exactly (speeds 25, 27, 29, ... m/s). On top of
the fixed scaling each model stores the training set's feature mean/std, folded into its
first layer.

Inference runs on float32 in numpy by default (measured faster than torch for these
batch sizes, see docs/policies.md), with OpenBLAS limited to the calling thread for the
duration of the call (:class:`_OpenBLASThreads`); ``backend="torch"`` runs the same
weights with ``torch.no_grad()`` and sets torch to one thread (``torch.set_num_threads``
is process-wide). Closed-loop predictions repeat pair states heavily (all 162 candidates
share the current state, candidates share their first steps), so ``choose`` evaluates
each distinct row once (hash + exact verification); a policy object reuses its feature
buffer between calls and is therefore not thread-safe (use one per thread).

Model files (``leader.pt`` / ``follower.pt``, shipped in ``lfgc_opt.models``) are torch
files holding the weights, the architecture, the feature scaling and the *fingerprint* of
the configuration they were trained for (:func:`config_fingerprint`). Loading a missing,
corrupted or mismatched file raises :class:`ModelFileError` naming the file, the problem
and the command that regenerates it (``lfgc-opt train-policies``).

Checksums: the model card (``model_card.json`` next to the files) records the sha256 of
each file (``"sha256": {"leader.pt": ..., "follower.pt": ...}``, written by training).
Loading verifies it (a file whose bytes changed -- weights scaled, zeroed or overwritten
-- is refused). Users who load files of their own without such a card pass
``verify_checksum=False`` (or set ``LFGC_TRUST_MODEL_FILES=1``); every other check still
runs. A card written before checksums were recorded (no ``"sha256"`` key at all) loads
with a warning.

Size (~1250 lines): the learned policy end to end -- the 40 relative features, the model
fingerprint and domain, two inference back-ends (numpy, torch) and the BLAS thread
control; the features and the domain check must agree row by row with the training code.
A split into features / model files / back-ends is open (issue 13).
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import time
import warnings
from importlib import resources
from pathlib import Path

import numpy as np

from ..config import LFGCConfig
from ..dynamics import longitudinal_step
from ..game import PAIR_DIM, ROLES, role_index
from ..policies import Policy
from ..road import MergeRoad
from ..trajectories import AX, AY, LANE, LC_ELAPSED, VX, VY, X, Y
from ..validation import LFGCInputError

FORMAT = "lfgc-opt/learned-policy"
#: File format 2 adds the optional ``feature_version``, ``domain`` and a lane-width range
#: in the fingerprint; version 1 files (no domain) are still read (see :data:`LEGACY_DOMAIN`).
FORMAT_VERSION = 2
READABLE_FORMAT_VERSIONS = (1, 2)
REGENERATE = "lfgc-opt train-policies"
N_BASE_FEATURES = 15
MODEL_FILES = {"leader": "leader.pt", "follower": "follower.pt"}
_SAT_TOL = 1e-6
#: Feature set of new trainings: 1 = the original 39 features; 2 = lane-normalised (the
#: ego's lateral velocity and acceleration divided by the lane width, plus the lane width
#: itself as the last feature), so one network serves a range of lane widths.
FEATURE_VERSION = 2
NOMINAL_LANE_WIDTH = 3.7
#: Environment variable naming a folder to load the "shipped" models from instead of the
#: ``lfgc_opt.models`` package (e.g. freshly trained models before they are installed).
MODEL_DIR_ENV = "LFGC_OPT_MODEL_DIR"
#: Environment variable overriding the model files' ``exact_regions`` when the caller
#: passes none: ``none`` (trust the networks everywhere in their domain) or a comma list
#: of :data:`REGIONS` names, e.g. ``straddling`` (for campaigns run through ``make_policy``).
EXACT_REGIONS_ENV = "LFGC_OPT_EXACT_REGIONS"
#: The marked regions the deployed policy answers exactly by default: only ``straddling``
#: (k over the lane marking, where the old networks predicted +2 m/s^2 in both roles and
#: a weaving car hit the ego, issue 10). The other marked regions (acceleration lane,
#: beyond the target lane: 81-95 % held-out top-1) are answered by the networks: on 60
#: weaving episodes (seed 0) answering them exactly too changed no outcome and raised the
#: step p90 from 217 to 491 ms (docs/policies.md). ``exact_regions=`` or
#: ``LFGC_OPT_EXACT_REGIONS`` choose otherwise.
DEFAULT_EXACT_REGIONS = ("straddling",)


class ModelFileError(LFGCInputError):
    """A policy model file is missing, unreadable or trained for another configuration."""


def _regen_hint() -> str:
    return (f"regenerate the models with `{REGENERATE}` "
            "(equivalently `python -m lfgc_opt.learning.training`)")


# ------------------------------------------------------------------------- checksums
CARD_FILE = "model_card.json"
#: Environment variable: "1" skips the sha256 verification of model files (own files).
TRUST_ENV = "LFGC_TRUST_MODEL_FILES"


def file_sha256(path) -> str:
    """Hex sha256 of a file's bytes."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def card_checksums(card_path) -> dict | None:
    """The ``"sha256"`` entries of a model card ``{file name: hex}``; ``None`` for a card
    written before checksums were recorded. Raises :class:`ModelFileError` if the card is
    missing, unreadable or its entries are not hex strings."""
    card_path = Path(card_path)
    hint = (f"retrain with `{REGENERATE} --out-dir {card_path.parent}` (writes it), or pass "
            f"verify_checksum=False / set {TRUST_ENV}=1 to load your own files unverified")
    if not card_path.is_file():
        raise ModelFileError(f"model card {card_path} is missing: the policy model files "
                             f"cannot be verified; {hint}")
    try:
        card = json.loads(card_path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ModelFileError(f"model card {card_path} is unreadable ({exc}); {hint}") from None
    if not isinstance(card, dict):
        raise ModelFileError(f"model card {card_path} is not a JSON object; {hint}")
    sums = card.get("sha256")
    if sums is None:
        return None
    if not isinstance(sums, dict) or not all(
            isinstance(v, str) and len(v) == 64 and all(c in "0123456789abcdef" for c in v)
            for v in sums.values()):
        raise ModelFileError(f"model card {card_path} field 'sha256' must map file names to "
                             f"64-digit hex strings, got {sums!r}; {hint}")
    return sums


_WARNED_CARDS: set[str] = set()  # legacy cards already warned about (once per process)


def _trust_env() -> bool:
    return os.environ.get(TRUST_ENV, "") not in ("", "0")


def check_file_checksum(path, card_path) -> None:
    """Compare ``path``'s sha256 with its entry in the model card ``card_path``."""
    path = Path(path)
    sums = card_checksums(card_path)
    if sums is None:
        if str(card_path) in _WARNED_CARDS:
            return
        _WARNED_CARDS.add(str(card_path))
        warnings.warn(f"model card {card_path} records no sha256 checksums (written before "
                      f"lfgc-opt recorded them): its model files load unverified",
                      stacklevel=3)
        return
    expected = sums.get(path.name)
    if expected is None:
        raise ModelFileError(f"policy model file {path} has no sha256 entry in {card_path}; "
                             f"{_regen_hint()}")
    actual = file_sha256(path)
    if actual != expected:
        raise ModelFileError(
            f"policy model file {path} does not match its checksum in {card_path} (sha256 "
            f"{actual[:16]}..., expected {expected[:16]}...): the file was modified or "
            f"damaged; {_regen_hint()} (or pass verify_checksum=False / set {TRUST_ENV}=1 "
            f"to load your own retrained files)")


# ----------------------------------------------------------------------- fingerprint
def _num(v):
    if isinstance(v, (tuple, list)):
        return [_num(x) for x in v]
    if isinstance(v, (bool, np.bool_)):
        return bool(v)
    if isinstance(v, (int, np.integer)):
        return int(v)
    return float(v)


def config_fingerprint(cfg: LFGCConfig, road: MergeRoad,
                       lane_width_range: tuple[float, float] | None = None) -> dict:
    """What a trained policy depends on, as a flat ``{name: value}`` dict.

    Checked on load: the library (sizes 162/81, N, dT, T_lc, T_abort, acceleration levels,
    ego profile structure, speed limits, bicycle geometry), the reward weights, discount and
    the ego's desired speed, the vehicle boxes and the lane width. Not checked (recorded
    under :data:`INFORMATIONAL_KEYS`): ``road.accel_lane_end`` (it enters the features
    only as the ego's distance to it), ``road.n_main_lanes`` (the game only involves the
    acceleration lane and the target lane) and ``library.dt_fine`` (the game samples the
    libraries at dT). The estimator and controller settings do not enter the game.

    ``lane_width_range``: for networks trained over several lane widths (lane-normalised
    features), the fingerprint holds ``road.lane_width_range = [lo, hi]`` instead of one
    ``road.lane_width``; a configuration matches if its lane width lies in the range.
    """
    lib, w, g = cfg.library, cfg.reward, cfg.geometry
    fp = {
        "library.n_ego_trajectories": lib.n_ego_trajectories,
        "library.n_highway_trajectories": lib.n_highway_trajectories,
        "library.N": lib.N,
        "library.dT": _num(lib.dT),
        "library.T_lc": _num(lib.T_lc),
        "library.T_abort": _num(lib.T_abort),
        "library.accel_levels": _num(lib.accel_levels),
        "library.ego_free_steps": lib.ego_free_steps,
        "library.ego_v_limits": _num(lib.ego_v_limits),
        "library.highway_v_limits": _num(lib.highway_v_limits),
        "library.bicycle": [_num(lib.bicycle.l_f), _num(lib.bicycle.l_r)],
        "reward.weights": _num(w.weights),
        "reward.discount": _num(w.discount),
        "reward.ego_desired_speed": _num(w.ego_desired_speed),
        "geometry.length": _num(g.length),
        "geometry.width": _num(g.width),
        "geometry.c_margin": _num(g.c_margin),
        "geometry.s_margin": _num(g.s_margin),
        "road.lane_width": _num(road.lane_width),
        "road.accel_lane_end": _num(road.accel_lane_end),
        "road.n_main_lanes": int(road.n_main_lanes),
        "library.dt_fine": _num(lib.dt_fine),
    }
    if lane_width_range is not None:
        del fp["road.lane_width"]
        fp["road.lane_width_range"] = [_num(lane_width_range[0]), _num(lane_width_range[1])]
    return fp


INFORMATIONAL_KEYS = ("road.accel_lane_end", "road.n_main_lanes", "library.dt_fine")


def fingerprint_digest(fp: dict) -> str:
    """Short hash of the checked part of a fingerprint."""
    checked = {k: v for k, v in fp.items() if k not in INFORMATIONAL_KEYS}
    return hashlib.sha256(json.dumps(checked, sort_keys=True).encode()).hexdigest()[:16]


def _same(a, b) -> bool:
    if isinstance(a, (list, tuple)) or isinstance(b, (list, tuple)):
        if not isinstance(a, (list, tuple)) or not isinstance(b, (list, tuple)):
            return False
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b))
    try:
        return math.isclose(float(a), float(b), rel_tol=1e-9, abs_tol=1e-12)
    except (TypeError, ValueError):
        return a == b


def fingerprint_mismatch(trained: dict, current: dict) -> list[tuple[str, object, object]]:
    """Checked entries that differ: ``[(name, trained value, current value), ...]``.

    A trained ``road.lane_width_range`` accepts any current ``road.lane_width`` inside it
    (reported as ``road.lane_width`` with the range as the trained value otherwise)."""
    out = []
    rng = trained.get("road.lane_width_range")
    for key, value in current.items():
        if key in INFORMATIONAL_KEYS:
            continue
        if key == "road.lane_width" and rng is not None:
            lo, hi = float(rng[0]), float(rng[1])
            if not lo - 1e-9 <= float(value) <= hi + 1e-9:
                out.append((key, [lo, hi], value))
            continue
        if key not in trained or not _same(trained[key], value):
            out.append((key, trained.get(key, "<missing>"), value))
    return out


def _fmt(v) -> str:
    if isinstance(v, list):
        return "(" + ", ".join(_fmt(x) for x in v) + ")"
    if isinstance(v, float):
        return f"{v:g}"
    return str(v)


# -------------------------------------------------------------------------- features
def n_features(cfg: LFGCConfig, version: int = FEATURE_VERSION) -> int:
    """Number of input features: 15 + 4 N saturation indicators + 2 N reach gaps (39 for
    N = 4), plus the lane width in version 2 (40)."""
    _check_version(version)
    return N_BASE_FEATURES + 6 * cfg.library.N + (1 if version >= 2 else 0)


def _check_version(version):
    if version not in (1, 2):
        raise ModelFileError(f"unknown feature version {version!r}; this lfgc-opt knows 1, 2")


def _lateral_scale(version: int, lane_width: float) -> float:
    """Divisor of the ego's lateral velocity / acceleration features: 2 (version 1) or the
    lane width (version 2: a lane change over T_lc scales with the lane width, so
    ``vy / lane_width`` is the same for every lane width)."""
    return 2.0 if version == 1 else float(lane_width)


def pair_features_reference(pair_states, cfg: LFGCConfig, road: MergeRoad,
                            version: int = FEATURE_VERSION) -> np.ndarray:
    """Readable definition of the features (slow: column by column); see
    :class:`FeatureMap` for the fast equivalent used everywhere else."""
    ps = np.asarray(pair_states, dtype=float)
    B = ps.shape[0]
    f = np.empty((B, n_features(cfg, version)))
    lib = cfg.library
    lw = road.lane_width
    xe, vx = ps[:, X], ps[:, VX]
    el = ps[:, LC_ELAPSED]
    xk, yk, vk = ps[:, 8], ps[:, 9], ps[:, 10]
    hv_lo, hv_hi = lib.highway_v_limits
    ev_lo, ev_hi = lib.ego_v_limits
    f[:, 0] = np.clip(xk - xe, -150.0, 150.0) / 50.0
    f[:, 1] = np.clip(road.accel_lane_end - xe, -30.0, 200.0) / 100.0
    f[:, 2] = ps[:, Y] / lw
    f[:, 3] = (yk - ps[:, Y]) / lw
    f[:, 4] = (vx - 25.0) / 10.0
    lat = _lateral_scale(version, lw)
    f[:, 5] = ps[:, VY] / lat
    f[:, 6] = ps[:, AY] / lat
    changing = el >= 0
    f[:, 7] = changing
    f[:, 8] = np.where(changing, el, 0.0) / lib.T_lc
    f[:, 9] = ps[:, LANE]
    f[:, 10] = (vk - 25.0) / 10.0
    f[:, 11] = (vk - vx) / 10.0
    f[:, 12] = np.clip(hv_hi - vk, -4.0, 4.0) / 4.0
    f[:, 13] = np.clip(vk - hv_lo, -4.0, 4.0) / 4.0
    f[:, 14] = np.clip(ev_hi - vx, -4.0, 4.0) / 4.0
    a_hi, a_lo = max(lib.accel_levels), min(lib.accel_levels)
    c = N_BASE_FEATURES
    for j in range(1, lib.N + 1):
        f[:, c] = vk + j * a_hi * lib.dT >= hv_hi - _SAT_TOL
        f[:, c + 1] = vk + j * a_lo * lib.dT <= hv_lo + _SAT_TOL
        f[:, c + 2] = vx + j * a_hi * lib.dT >= ev_hi - _SAT_TOL
        f[:, c + 3] = vx + j * a_lo * lib.dT <= ev_lo + _SAT_TOL
        c += 4
    dx = xk - xe
    for a in (a_lo, a_hi):
        x, v = np.zeros(B), vx
        for j in range(1, lib.N + 1):
            x, v = longitudinal_step(x, v, a, lib.dT, ev_lo, ev_hi)
            f[:, c] = np.clip(dx + vk * (j * lib.dT) - x, -150.0, 150.0) / 20.0
            c += 1
    if version >= 2:
        f[:, c] = (lw - NOMINAL_LANE_WIDTH) / 0.5
    return f


class FeatureMap:
    """Fast vectorised :func:`pair_features_reference`: one matrix product and clip for
    the (clipped) linear features, one for the indicators, closed-form reach gaps.

    Its columns are those of the reference in the order :attr:`order` (linear block,
    indicators, reach gaps), so that each block is written as one slice.
    """

    def __init__(self, cfg: LFGCConfig, road: MergeRoad, version: int = FEATURE_VERSION):
        lib = cfg.library
        N, dT = lib.N, lib.dT
        self.version = version
        self.n = n_features(cfg, version)
        hv_lo, hv_hi = lib.highway_v_limits
        ev_lo, ev_hi = lib.ego_v_limits
        lw = road.lane_width
        XK, YK, VK = 8, 9, 10
        inf = np.inf
        # Linear block: (column, {pair-state index: coefficient}, constant, lo, hi).
        lin = [
            (0, {XK: 1 / 50, X: -1 / 50}, 0.0, -3.0, 3.0),
            (1, {X: -1 / 100}, road.accel_lane_end / 100, -0.3, 2.0),
            (2, {Y: 1 / lw}, 0.0, -inf, inf),
            (3, {YK: 1 / lw, Y: -1 / lw}, 0.0, -inf, inf),
            (4, {VX: 0.1}, -2.5, -inf, inf),
            (5, {VY: 1 / _lateral_scale(version, lw)}, 0.0, -inf, inf),
            (6, {AY: 1 / _lateral_scale(version, lw)}, 0.0, -inf, inf),
            (8, {LC_ELAPSED: 1 / lib.T_lc}, 0.0, 0.0, inf),
            (9, {LANE: 1.0}, 0.0, -inf, inf),
            (10, {VK: 0.1}, -2.5, -inf, inf),
            (11, {VK: 0.1, VX: -0.1}, 0.0, -inf, inf),
            (12, {VK: -0.25}, hv_hi / 4, -1.0, 1.0),
            (13, {VK: 0.25}, -hv_lo / 4, -1.0, 1.0),
            (14, {VX: -0.25}, ev_hi / 4, -1.0, 1.0),
        ]
        if version >= 2:  # the lane width: a constant column, last in the reference
            lin.append((self.n - 1, {}, (lw - NOMINAL_LANE_WIDTH) / 0.5, -inf, inf))
        # Indicator block: feature = (ps @ a + c >= 0).
        a_hi, a_lo = max(lib.accel_levels), min(lib.accel_levels)
        ind = [(7, {LC_ELAPSED: 1.0}, 0.0)]
        c = N_BASE_FEATURES
        for j in range(1, N + 1):
            ind += [(c, {VK: 1.0}, j * a_hi * dT - hv_hi + _SAT_TOL),
                    (c + 1, {VK: -1.0}, hv_lo + _SAT_TOL - j * a_lo * dT),
                    (c + 2, {VX: 1.0}, j * a_hi * dT - ev_hi + _SAT_TOL),
                    (c + 3, {VX: -1.0}, ev_lo + _SAT_TOL - j * a_lo * dT)]
            c += 4

        def mats(rows):
            A = np.zeros((PAIR_DIM, len(rows)))
            b = np.zeros(len(rows))
            for i, row in enumerate(rows):
                for k, w in row[1].items():
                    A[k, i] = w
                b[i] = row[2]
            return A, b

        self.lin_cols = np.array([r[0] for r in lin])
        self.A_lin, self.b_lin = mats(lin)
        self.lo = np.array([r[3] for r in lin])
        self.hi = np.array([r[4] for r in lin])
        self.ind_cols = np.array([r[0] for r in ind])
        self.A_ind, self.b_ind = mats(ind)
        # Reach gaps: dx + v_k T - displacement of the ego after T under a constant a.
        self.reach0 = c
        T = np.tile(np.arange(1, N + 1) * dT, 2)
        acc = np.repeat([a_lo, a_hi], N).astype(float)
        self.T, self.acc = T, acc
        self.half_acc = 0.5 * acc
        self.lim = np.where(acc > 0, ev_hi, ev_lo)
        self.free = acc == 0
        self.inv_acc = np.where(self.free, 0.0, 1.0 / np.where(self.free, 1.0, acc))
        A_r = np.zeros((PAIR_DIM, 2 * N))
        A_r[XK], A_r[X], A_r[VK] = 1.0, -1.0, T
        self.A_r = A_r
        n_reach = 2 * N
        self.order = np.concatenate([self.lin_cols, self.ind_cols,
                                     np.arange(self.reach0, self.reach0 + n_reach)])
        # The three products in one (the controller calls this on every predicted step).
        self.A_all = np.ascontiguousarray(np.hstack([self.A_lin, self.A_ind, self.A_r]))

    def __call__(self, pair_states, out=None) -> np.ndarray:
        ps = np.asarray(pair_states, dtype=float)
        f = np.empty((ps.shape[0], self.n), np.float32) if out is None else out
        # The same operations in the same order as the readable version (bitwise the same
        # features), with the clips as maximum/minimum in place and the reach-gap
        # temporaries reused: this runs on every policy call of the controller.
        nl, ni = len(self.lin_cols), len(self.ind_cols)
        prod = ps @ self.A_all
        lin = prod[:, :nl]
        lin += self.b_lin
        np.maximum(lin, self.lo, out=lin)
        np.minimum(lin, self.hi, out=lin)
        f[:, :nl] = lin
        ind = prod[:, nl:nl + ni]
        ind += self.b_ind
        np.greater_equal(ind, 0.0, out=f[:, nl:nl + ni])
        vx = ps[:, VX:VX + 1]
        th = self.lim - vx
        th *= self.inv_acc  # time to reach the speed limit
        np.maximum(th, 0.0, out=th)
        np.minimum(th, self.T, out=th)
        if self.free.any():
            th[:, self.free] = self.T[self.free]
        # disp = vx th + (a / 2) th^2 + v_lim (T - th), evaluated left to right
        disp = vx * th
        tmp = self.half_acc * th
        tmp *= th
        disp += tmp
        np.subtract(self.T, th, out=tmp)
        tmp *= self.lim
        disp += tmp
        r = prod[:, nl + ni:]
        r -= disp
        np.maximum(r, -150.0, out=r)
        np.minimum(r, 150.0, out=r)
        r *= 1.0 / 20.0
        f[:, nl + ni:] = r
        return f


def pair_features(pair_states, cfg: LFGCConfig, road: MergeRoad, out=None,
                  version: int = FEATURE_VERSION) -> np.ndarray:
    """Relative, scaled features ``(B, n_features(cfg))`` float32 of pair states ``(B, 11)``
    (see the module docstring; :func:`pair_features_reference` is the readable version)."""
    return FeatureMap(cfg, road, version)(pair_states, out=out)


# ---------------------------------------------------------------- training domain
#: Quantities of a pair state whose training range a model records (its *domain*), in the
#: order of :func:`domain_values`: the longitudinal offset x_k - x_ego (clipped to
#: [-150, 150] m like feature 0), the ego's distance to its lane end (clipped to [-30, 200]
#: m like feature 1), the lateral positions of the ego and of k in lanes (y / lane width:
#: 0 = acceleration-lane centre, 0.5 = the marking, 1 = target-lane centre), the ego's
#: speed, its lateral velocity in lanes per second, and k's speed. A row is in the domain
#: when every quantity lies within the recorded [min, max]; the clipped quantities accept
#: anything beyond the clip bound when training reached that bound (the network sees the
#: same features there).
DOMAIN_FEATURES = ("dx", "d_end", "y_ego_lanes", "y_k_lanes", "v_ego", "vy_ego_lanes", "v_k")
_DOMAIN_CLIP = {"dx": (-150.0, 150.0), "d_end": (-30.0, 200.0)}

#: Domain of model files that record none (format 1, the networks trained before the domain
#: was recorded). Their training data (docs/policies.md): target-lane vehicles at the lane
#: centre, 30 % of the iteration-0 states with N(0, 0.2 m) lateral noise -> |y_k - centre|
#: <= 0.4 m (2 sigma) on 3.7 m lanes; k's speed clipped to the highway limits [8, 35] m/s;
#: ego speeds 0-35 m/s. The ego's lateral state and the offsets are not constrained (not
#: recorded; the ego sampler covers every lateral phase of its library).
LEGACY_DOMAIN = {
    "dx": [-150.0, 150.0],
    "d_end": [-30.0, 200.0],
    "y_ego_lanes": [-np.inf, np.inf],
    "y_k_lanes": [(3.7 - 0.4) / 3.7, (3.7 + 0.4) / 3.7],
    "v_ego": [0.0, 35.0],
    "vy_ego_lanes": [-np.inf, np.inf],
    "v_k": [8.0, 35.0],
    "lane_width": [3.7, 3.7],
}


#: Regions of the interacting vehicle's lateral position for the per-region agreement
#: (vehicle half width h = geometry.width / 2, lane width w): its footprint entirely in the
#: acceleration lane (y_k <= w/2 - h), over the marking (|y_k - w/2| < h), in the target
#: lane (w/2 + h <= y_k <= 1.5 w), beyond the target lane.
REGIONS = ("acceleration lane", "straddling", "target lane", "beyond target lane")


def region_of(states, widths, half_width: float) -> np.ndarray:
    """Index into :data:`REGIONS` of each state's interacting vehicle."""
    yk = np.asarray(states)[:, 9]
    w = np.asarray(widths, dtype=float)
    mark = 0.5 * w
    reg = np.full(len(yk), 3)
    reg[yk <= 1.5 * w] = 2
    reg[np.abs(yk - mark) < half_width] = 1
    reg[yk <= mark - half_width] = 0
    return reg


def _domain_affine(road: MergeRoad):
    """``(A, b)`` with ``domain_values = ps @ A + b`` before clipping."""
    lw = road.lane_width
    XK, YK, VK = 8, 9, 10
    A = np.zeros((PAIR_DIM, len(DOMAIN_FEATURES)))
    b = np.zeros(len(DOMAIN_FEATURES))
    A[XK, 0], A[X, 0] = 1.0, -1.0
    A[X, 1], b[1] = -1.0, road.accel_lane_end
    A[Y, 2] = 1.0 / lw
    A[YK, 3] = 1.0 / lw
    A[VX, 4] = 1.0
    A[VY, 5] = 1.0 / lw
    A[VK, 6] = 1.0
    return A, b


def domain_values(pair_states, road: MergeRoad) -> np.ndarray:
    """The :data:`DOMAIN_FEATURES` of pair states ``(B, 11)`` -> ``(B, 7)``."""
    A, b = _domain_affine(road)
    v = np.asarray(pair_states, dtype=float) @ A + b
    for name, (lo, hi) in _DOMAIN_CLIP.items():
        j = DOMAIN_FEATURES.index(name)
        v[:, j] = np.clip(v[:, j], lo, hi)
    return v


def domain_of(values, lane_widths) -> dict:
    """A domain (``{name: [min, max]}``, plus ``lane_width``) from training values."""
    v = np.asarray(values, dtype=float)
    dom = {name: [float(v[:, j].min()), float(v[:, j].max())]
           for j, name in enumerate(DOMAIN_FEATURES)}
    lw = np.asarray(lane_widths, dtype=float)
    dom["lane_width"] = [float(lw.min()), float(lw.max())]
    return dom


#: The domain check accepts each recorded range widened by this share of its span on both
#: sides (e.g. 0.02 lanes = 7 cm of lateral position for a range of one lane): the
#: recorded min / max are sample extremes, and a state a hair beyond them (an ego a few mm
#: past its lane centre) is no different for the network.
DOMAIN_MARGIN = 0.02


class OutOfDomainWarning(UserWarning):
    """Pair states outside a learned policy's training domain were answered by the exact
    game (correct, but slower); issued once per policy object."""


def _domain_bounds(domain: dict):
    lo = np.array([float(domain[n][0]) for n in DOMAIN_FEATURES])
    hi = np.array([float(domain[n][1]) for n in DOMAIN_FEATURES])
    span = np.where(np.isfinite(hi - lo), hi - lo, 0.0)
    lo, hi = lo - DOMAIN_MARGIN * span, hi + DOMAIN_MARGIN * span
    for name, (clo, chi) in _DOMAIN_CLIP.items():  # reached the clip: anything beyond is in
        j = DOMAIN_FEATURES.index(name)
        if lo[j] <= clo + 1e-6:
            lo[j] = -np.inf
        if hi[j] >= chi - 1e-6:
            hi[j] = np.inf
    tol = 1e-6 * np.maximum(1.0, np.abs(np.where(np.isfinite(lo), lo, 0.0)))
    return lo - tol, hi + tol


# ------------------------------------------------------------------------ the network
def build_network(n_in: int, hidden=(128, 128), n_out: int = 81):
    """The torch MLP: n_in features -> hidden ReLU layers -> n_out logits."""
    import torch.nn as nn

    layers, d = [], n_in
    for h in hidden:
        layers += [nn.Linear(d, h), nn.ReLU()]
        d = h
    layers.append(nn.Linear(d, n_out))
    return nn.Sequential(*layers)


class _OpenBLASThreads:
    """Run numpy's matrix products single-threaded for the duration of a call.

    The forward pass multiplies a few hundred rows by 128-wide layers; OpenBLAS would
    spread that over its thread pool, which costs more than it gains and, on a machine
    whose cores are busy, is catastrophic (measured: 23 ms instead of 0.3 ms per layer).
    Uses OpenBLAS' thread-local ``openblas_set_num_threads_local`` (>= 0.3.27; no effect
    on other threads or after the call) or, failing that, the global setter restored
    afterwards. A no-op if numpy is not linked against OpenBLAS.
    """

    _fns: tuple | None = None
    _found = False

    @classmethod
    def _load(cls):
        cls._found = True
        import ctypes
        import glob
        import os

        base = os.path.dirname(np.__file__)
        cands = sorted(glob.glob(os.path.join(base, "..", "numpy.libs", "lib*openblas*.so*")))
        cands += sorted(glob.glob(os.path.join(base, ".dylibs", "lib*openblas*.dylib")))
        for path in cands:
            try:
                lib = ctypes.CDLL(path)
            except OSError:
                continue
            fn = getattr(lib, "openblas_set_num_threads_local", None)
            if fn is not None:
                fn.restype, fn.argtypes = ctypes.c_int, [ctypes.c_int]
                cls._fns = ("local", fn)
                return
            for prefix in ("scipy_openblas", "openblas"):
                for suffix in ("64_", ""):
                    get = getattr(lib, f"{prefix}_get_num_threads{suffix}", None)
                    put = getattr(lib, f"{prefix}_set_num_threads{suffix}", None)
                    if get is not None and put is not None:
                        get.restype = ctypes.c_int
                        put.argtypes = [ctypes.c_int]
                        cls._fns = ("global", get, put)
                        return

    @classmethod
    def enter(cls):
        if not cls._found:
            cls._load()
        f = cls._fns
        if f is None:
            return None
        if f[0] == "local":
            return f[1](1)
        prev = f[1]()
        if prev != 1:
            f[2](1)
        return prev

    @classmethod
    def leave(cls, prev):
        f = cls._fns
        if f is None or prev is None:
            return
        if f[0] == "local":
            f[1](prev)
        elif prev != 1:
            f[2](prev)


class _NumpyMLP:
    """Float32 forward pass of the exported weights (ReLU hidden layers), with BLAS
    limited to the calling thread. :meth:`stacked` evaluates several networks of the same
    shape together (weights ``(R, in, out)``, inputs ``(R, n, in)``): one batched product
    per layer, as the controller does for the leader and the follower."""

    def __init__(self, weights, biases):
        self.W = [np.ascontiguousarray(w, dtype=np.float32) for w in weights]
        self.b = [np.ascontiguousarray(b, dtype=np.float32) for b in biases]

    @classmethod
    def stacked(cls, nets) -> _NumpyMLP:
        return cls([np.stack(ws) for ws in zip(*(n.W for n in nets))],
                   [np.stack(bs)[:, None, :] for bs in zip(*(n.b for n in nets))])

    def argmax(self, x: np.ndarray) -> np.ndarray:
        prev = _OpenBLASThreads.enter()
        try:
            h = x
            last = len(self.W) - 1
            for i, (w, b) in enumerate(zip(self.W, self.b)):
                h = np.matmul(h, w)
                h += b
                if i < last:
                    np.maximum(h, 0.0, out=h)
            return h.argmax(axis=-1)
        finally:
            _OpenBLASThreads.leave(prev)

    def logits(self, x: np.ndarray) -> np.ndarray:
        h = x
        for i, (w, b) in enumerate(zip(self.W, self.b)):
            h = h @ w + b
            if i < len(self.W) - 1:
                h = np.maximum(h, 0.0)
        return h


class _TorchMLP:
    """The same weights as a torch module, run in ``no_grad`` with one thread (and
    :meth:`stacked` as for :class:`_NumpyMLP`)."""

    def __init__(self, weights, biases):
        import torch

        self.torch = torch
        self.W = [torch.as_tensor(np.ascontiguousarray(w, np.float32)) for w in weights]
        self.b = [torch.as_tensor(np.ascontiguousarray(b, np.float32)) for b in biases]

    @classmethod
    def stacked(cls, nets) -> _TorchMLP:
        return cls([np.stack([w.numpy() for w in ws]) for ws in zip(*(n.W for n in nets))],
                   [np.stack([b.numpy() for b in bs])[:, None, :]
                    for bs in zip(*(n.b for n in nets))])

    def argmax(self, x: np.ndarray) -> np.ndarray:
        torch = self.torch
        if torch.get_num_threads() != 1:
            torch.set_num_threads(1)
        with torch.no_grad():
            h = torch.from_numpy(x)
            matmul_add = torch.addmm if h.dim() == 2 else torch.baddbmm
            last = len(self.W) - 1
            for i, (w, b) in enumerate(zip(self.W, self.b)):
                h = matmul_add(b, h, w)
                if i < last:
                    h.relu_()
            return h.argmax(dim=-1).numpy()


def fold_normalisation(weights, biases, mean, std):
    """Fold ``(f - mean) / std`` into the first layer: returns new (weights, biases)."""
    w0 = np.asarray(weights[0], np.float64)  # (in, out)
    b0 = np.asarray(biases[0], np.float64)
    mean = np.asarray(mean, np.float64)
    std = np.asarray(std, np.float64)
    w_new = w0 / std[:, None]
    b_new = b0 - (mean / std) @ w0
    return [w_new, *weights[1:]], [b_new, *biases[1:]]


def flush_tiny(weights, biases, tol: float = 1e-12):
    """Weights and biases with entries below ``tol`` in magnitude set to 0.

    Weight decay leaves the outgoing weights of dead units at ~1e-40, subnormal in float32;
    every product with a subnormal takes a slow path on x86 (measured: the controller step
    doubled, 7 -> 14 ms). Their contribution is far below float32 resolution of the logits.
    """
    def f(a):
        a = np.array(a, dtype=np.float64)
        a[np.abs(a) < tol] = 0.0
        return a

    return [f(w) for w in weights], [f(b) for b in biases]


# ---------------------------------------------------------------------------- file IO
def save_model(path, *, role: str, state_dict: dict, hidden, feature_mean, feature_std,
               fingerprint: dict, training: dict | None = None,
               feature_version: int = FEATURE_VERSION, domain: dict | None = None,
               exact_regions=()) -> Path:
    """Write one role's network and its metadata (feature version, training domain) as a
    torch file."""
    import torch

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    payload = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "role": role,
        "hidden": [int(h) for h in hidden],
        "n_features": int(len(np.asarray(feature_mean))),
        "state_dict": {k: v.detach().cpu().float().clone() for k, v in state_dict.items()},
        "feature_mean": torch.as_tensor(np.asarray(feature_mean, np.float32)),
        "feature_std": torch.as_tensor(np.asarray(feature_std, np.float32)),
        "fingerprint": fingerprint,
        "fingerprint_digest": fingerprint_digest(fingerprint),
        "training": training or {},
        "feature_version": int(feature_version),
        "domain": {k: [float(a), float(b)] for k, (a, b) in (domain or {}).items()},
        "exact_regions": [str(r) for r in exact_regions],
    }
    tmp = path.with_suffix(path.suffix + ".tmp")
    torch.save(payload, tmp)
    tmp.replace(path)
    return path


def read_model(path, cfg: LFGCConfig, road: MergeRoad, role: str | None = None,
               card=None) -> dict:
    """Load and check one model file; raise :class:`ModelFileError` if unusable.

    ``card``: the model card whose ``"sha256"`` entry the file must match (see
    :func:`check_file_checksum`); ``None``: no checksum verification. The checksum is compared
    last, so a damaged file is reported by its most specific problem (not a torch file,
    wrong role, mismatched configuration, ...) and the checksum catches what remains
    (weights scaled, zeroed or overwritten in a well-formed file)."""
    import torch

    path = Path(path)
    if not path.is_file():
        raise ModelFileError(f"policy model file {path} is missing; {_regen_hint()}")
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises many types for truncated / foreign files
        raise ModelFileError(
            f"policy model file {path} is corrupted or not a torch file "
            f"({type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}); "
            f"{_regen_hint()}"
        ) from exc
    if not isinstance(payload, dict) or payload.get("format") != FORMAT:
        raise ModelFileError(
            f"policy model file {path} is not an lfgc-opt policy model "
            f"(no '{FORMAT}' header); {_regen_hint()}"
        )
    if payload.get("format_version") not in READABLE_FORMAT_VERSIONS:
        raise ModelFileError(
            f"policy model file {path} has format version {payload.get('format_version')}, "
            f"this lfgc-opt reads versions "
            f"{', '.join(map(str, READABLE_FORMAT_VERSIONS))}; {_regen_hint()}"
        )
    if role is not None and payload.get("role") != role:
        raise ModelFileError(
            f"policy model file {path} holds the {payload.get('role')!r} policy, expected "
            f"{role!r}; {_regen_hint()}"
        )
    fp = payload.get("fingerprint")
    if fp is None:
        fp = {}
    if not isinstance(fp, dict):
        raise ModelFileError(
            f"policy model file {path} is corrupted: field 'fingerprint' must be a dict of "
            f"configuration values, got a {type(fp).__name__} ({str(fp)[:60]!r}); "
            f"{_regen_hint()}")
    digest = payload.get("fingerprint_digest")
    if digest is not None and fp and (not isinstance(digest, str)
                                      or digest != fingerprint_digest(fp)):
        raise ModelFileError(
            f"policy model file {path} is corrupted: its fingerprint does not hash to its "
            f"fingerprint_digest {digest!r}; {_regen_hint()}")
    diff = fingerprint_mismatch(fp, config_fingerprint(cfg, road))
    if diff:
        trained = ", ".join(f"{k}={_fmt(a)}" for k, a, _ in diff)
        current = ", ".join(f"{k}={_fmt(b)}" for k, _, b in diff)
        raise ModelFileError(
            f"policy model file {path} does not match this configuration: trained for "
            f"{trained}; this configuration has {current}; {_regen_hint()}"
        )
    try:
        sd = payload["state_dict"]
        hidden = list(payload["hidden"])
        n_lin = len(hidden) + 1
        weights = [sd[f"{2 * i}.weight"].numpy().T for i in range(n_lin)]
        biases = [sd[f"{2 * i}.bias"].numpy() for i in range(n_lin)]
        mean = payload["feature_mean"].numpy()
        std = payload["feature_std"].numpy()
        payload["feature_version"] = int(payload.get("feature_version", 1))
        nf = n_features(cfg, payload["feature_version"])
        dims = [nf, *hidden, cfg.library.n_highway_trajectories]
        for i, w in enumerate(weights):
            if w.shape != (dims[i], dims[i + 1]) or biases[i].shape != (dims[i + 1],):
                raise ValueError(f"layer {i} has shape {w.shape}, expected "
                                 f"{(dims[i], dims[i + 1])}")
        if mean.shape != (nf,) or std.shape != (nf,) or np.any(std <= 0):
            raise ValueError("bad feature scaling")
        if not all(np.all(np.isfinite(a)) for a in (*weights, *biases, mean, std)):
            raise ValueError("non-finite weights")
        # Inference runs in float32: a weight finite in float64 may overflow there.
        for a in (*weights, *biases, mean, std):
            if not np.all(np.isfinite(np.asarray(a, dtype=np.float32))):
                raise ValueError("weights overflow float32 (|w| > 3.4e38)")
    except (KeyError, ValueError, AttributeError, TypeError) as exc:
        raise ModelFileError(
            f"policy model file {path} is corrupted (bad weights: {exc}); {_regen_hint()}"
        ) from exc
    payload["_weights"], payload["_biases"] = fold_normalisation(weights, biases, mean, std)
    if not all(np.all(np.isfinite(np.asarray(a, dtype=np.float32)))
               for a in (*payload["_weights"], *payload["_biases"])):
        raise ModelFileError(
            f"policy model file {path} is corrupted (the weights folded with the feature "
            f"scaling overflow float32); {_regen_hint()}")
    if card is not None:
        check_file_checksum(path, card)
    payload["_path"] = str(path)
    return payload


def package_model_dir():
    """The folder of the shipped models: the ``lfgc_opt.models`` package, or the folder
    named by the environment variable ``LFGC_OPT_MODEL_DIR`` (:data:`MODEL_DIR_ENV`) if set
    (e.g. to try freshly trained models before installing them)."""
    env = os.environ.get(MODEL_DIR_ENV)
    if env:
        return Path(env)
    return resources.files("lfgc_opt.models")


# ---------------------------------------------------------------------------- policy
class LearnedPolicy(Policy):
    """Leader/follower policies imitated from the exact game (one MLP per role).

    ``models`` maps ``"leader"``/``"follower"`` to checked model payloads (see
    :meth:`load` and :meth:`from_package`). ``backend``: ``"numpy"`` (default, float32
    forward pass of the exported weights) or ``"torch"`` (same weights, one thread).

    Out-of-domain fallback: the models record the range of every
    :data:`DOMAIN_FEATURES` quantity they were trained on (``domain``; files without one
    get :data:`LEGACY_DOMAIN`). A network is only an imitation of the game where it saw
    data: a pair state outside the domain (e.g. k straddling the lane marking for networks
    trained on lane-centre vehicles) is answered by the exact game
    (:class:`~lfgc_opt.policies.ExactGamePolicy`) for those rows only, the rest of the
    batch by the network. ``ood="exact"`` (default) does that; ``ood="network"`` answers
    every row by the network (training rollouts, diagnostics). :attr:`diagnostics` counts
    the rows evaluated, those answered exactly (in total and per quantity outside its
    range) and the time spent in the exact game. ``domain`` overrides the recorded one.

    ``exact_regions``: lateral regions of k (names from :data:`REGIONS`) answered by the
    exact game even inside the domain; default: those of :data:`DEFAULT_EXACT_REGIONS` that
    the model file lists (training marks a region whose held-out first-control agreement
    is below ``lfgc_opt.learning.training.REGION_MIN_AGREEMENT``), or the environment variable
    ``LFGC_OPT_EXACT_REGIONS`` if set; ``()`` trusts the network everywhere in its domain
    (faster, less faithful there).
    """

    name = "learned"
    #: pure: the answers depend on the pair states only (:attr:`diagnostics` counts the
    #: rows actually evaluated, so a re-used answer is not counted again)
    pure = True

    def __init__(self, cfg: LFGCConfig, road: MergeRoad, models: dict, backend: str = "numpy",
                 ood: str = "exact", domain: dict | None = None,
                 exact_regions: tuple[str, ...] | None = None):
        super().__init__(cfg, road)
        if backend not in ("numpy", "torch"):
            raise LFGCInputError(f"unknown backend {backend!r}; expected 'numpy' or 'torch'")
        if ood not in ("exact", "network"):
            raise LFGCInputError(f"unknown ood mode {ood!r}; expected 'exact' or 'network'")
        self.backend = backend
        self.ood = ood
        self.models = models
        versions = {int(models[r].get("feature_version", 1)) for r in ROLES}
        if len(versions) != 1:
            raise ModelFileError(
                f"the leader and follower models use different feature versions {versions}; "
                f"{_regen_hint()}")
        self.feature_version = versions.pop()
        cls = _NumpyMLP if backend == "numpy" else _TorchMLP
        self._nets = [cls(*flush_tiny(models[r]["_weights"], models[r]["_biases"]))
                      for r in ROLES]
        self._both = cls.stacked(self._nets)  # leader (0) and follower (1) in one pass
        self.paths = {r: models[r].get("_path") for r in ROLES}
        self._first = np.ascontiguousarray(self.profiles[:, 0])
        rng = np.random.default_rng(12345)
        self._hash = rng.standard_normal(PAIR_DIM) * np.array(
            [1.0, 3.0, 2.0, 5.0, 0.0, 11.0, 13.0, 17.0, 1.3, 3.1, 2.3])  # AX ignored
        self._fmap = FeatureMap(cfg, road, self.feature_version)
        self._nf = self._fmap.n
        self._feat_buf = np.empty((0, self._nf), np.float32)
        if domain is None:
            domain = models["leader"].get("domain") or LEGACY_DOMAIN
        self.domain = {k: [float(a), float(b)] for k, (a, b) in domain.items()}
        if exact_regions is None:
            env = os.environ.get(EXACT_REGIONS_ENV)
            if env is not None:
                exact_regions = tuple(r.strip() for r in env.split(",")
                                      if r.strip() and r.strip() != "none")
            else:
                marked = models["leader"].get("exact_regions") or ()
                exact_regions = tuple(r for r in marked if r in DEFAULT_EXACT_REGIONS)
        unknown = [r for r in exact_regions if r not in REGIONS]
        if unknown:
            raise LFGCInputError(f"unknown exact_regions {unknown}; expected names from "
                                 f"{', '.join(REGIONS)}")
        #: lateral regions of k answered by the exact game even inside the domain (where
        #: the held-out agreement of the networks was too low, see the model card)
        self.exact_regions = tuple(exact_regions)
        self._exact_idx = np.array([REGIONS.index(r) for r in self.exact_regions], int)
        self._half_width = 0.5 * cfg.geometry.width
        self._dom_A, self._dom_b = _domain_affine(road)
        self._dom_lo, self._dom_hi = _domain_bounds(self.domain)
        # The per-call check needs only the quantities with a finite bound (a finite row
        # is always within an infinite one); each is one product of a pair-state entry or
        # a difference of two, so the narrower product gives the same values bitwise.
        cols = np.flatnonzero(np.isfinite(self._dom_lo) | np.isfinite(self._dom_hi))
        self._chk_A = np.ascontiguousarray(self._dom_A[:, cols])
        self._chk_b = self._dom_b[cols] if np.any(self._dom_b[cols]) else None
        self._chk_lo, self._chk_hi = self._dom_lo[cols], self._dom_hi[cols]
        self._exact_table = np.isin(np.arange(len(REGIONS)), self._exact_idx)
        lw_lo, lw_hi = self.domain.get("lane_width", [-np.inf, np.inf])
        #: the road's lane width itself is outside the domain: every row goes to the game
        self._road_outside = not lw_lo - 1e-9 <= road.lane_width <= lw_hi + 1e-9
        self._exact = None
        self._warned = False
        self.reset_diagnostics()

    def reset_diagnostics(self):
        """Zero the counters of :attr:`diagnostics`."""
        self.diagnostics = {"rows": 0, "out_of_domain_rows": 0, "exact_seconds": 0.0,
                            "outside": {n: 0 for n in (*DOMAIN_FEATURES, "lane_width",
                                                       "exact_region")}}

    # ------------------------------------------------------------ domain check
    def in_domain(self, pair_states) -> np.ndarray:
        """Boolean mask of the rows inside the recorded training domain (a row with a
        non-finite entry is outside)."""
        ps = np.asarray(pair_states, dtype=float)
        return np.isfinite(ps).all(axis=1) & ~self._outside(ps)

    def _outside(self, ps: np.ndarray) -> np.ndarray:
        """Rows of the finite pair states ``ps`` outside the domain or in an exact region
        (the hot path: ``first_controls`` / ``choose`` have checked finiteness)."""
        if self._road_outside:
            return np.ones(len(ps), bool)
        if len(self._chk_lo):
            v = ps @ self._chk_A
            if self._chk_b is not None:
                v += self._chk_b
            out = ((v < self._chk_lo) | (v > self._chk_hi)).any(axis=1)
        else:
            out = np.zeros(len(ps), bool)
        if len(self._exact_idx):
            out |= self._in_exact_region(ps)
        return out

    def _in_exact_region(self, ps: np.ndarray) -> np.ndarray:
        return self._exact_table[region_of(ps, self.road.lane_width, self._half_width)]

    def _exact_choice(self, ps: np.ndarray, out: np.ndarray, role: int) -> np.ndarray:
        """Rows ``out`` of ``ps`` answered by the exact game (counted)."""
        exact = self._count_exact(ps, out)
        t0 = time.perf_counter()
        res = exact.choose(ps[out], role)
        self.diagnostics["exact_seconds"] += time.perf_counter() - t0
        return res

    def _exact_choices_both(self, ps_l, out_l, ps_f, out_f):
        """:meth:`_exact_choice` of the leader rows ``out_l`` of ``ps_l`` and the follower
        rows ``out_f`` of ``ps_f`` in one exact-game call, which builds the reward
        matrices of a pair state once for both roles (the same answers)."""
        exact = self._count_exact(ps_l, out_l) if out_l.any() else None
        if out_f.any():
            exact = self._count_exact(ps_f, out_f)
        t0 = time.perf_counter()
        res = exact.choose_both(ps_l[out_l], ps_f[out_f])
        self.diagnostics["exact_seconds"] += time.perf_counter() - t0
        return res

    def _count_exact(self, ps: np.ndarray, out: np.ndarray):
        """Count the rows ``out`` of ``ps`` (out of the domain, or in an exact region) in
        :attr:`diagnostics`, warn once per policy, and return the exact game."""
        if self._exact is None:
            from ..policies import ExactGamePolicy

            self._exact = ExactGamePolicy(self.cfg, self.road)
        d = self.diagnostics
        n_out = int(out.sum())
        d["out_of_domain_rows"] += n_out
        if self._road_outside:
            d["outside"]["lane_width"] += n_out
        else:
            v = domain_values(ps[out], self.road)
            low = v < self._dom_lo
            high = v > self._dom_hi
            for j, name in enumerate(DOMAIN_FEATURES):
                d["outside"][name] += int((low[:, j] | high[:, j]).sum())
            if len(self._exact_idx):
                d["outside"]["exact_region"] += int(self._in_exact_region(ps[out]).sum())
        if not self._warned:
            self._warned = True
            which = [k for k, v in d["outside"].items() if v]
            warnings.warn(
                f"{n_out} of {len(ps)} pair states lie outside the training domain of the "
                f"learned networks ({', '.join(which)} outside the recorded range; files "
                f"{self.paths.get('leader')}); those rows are answered by the exact game "
                f"(correct, but a few ms per distinct row instead of microseconds). Counted in "
                f"LearnedPolicy.diagnostics; this warning is shown once per policy.",
                OutOfDomainWarning, stacklevel=5)
        return self._exact

    def _apply_fallback(self, ps: np.ndarray, choice: np.ndarray, role: int) -> np.ndarray:
        self.diagnostics["rows"] += len(ps)
        if self.ood == "network" or len(ps) == 0:
            return choice
        out = self._outside(ps)
        if out.any():
            choice = np.array(choice, copy=True)
            choice[out] = self._exact_choice(ps, out, role)
        return choice

    # ------------------------------------------------------------------ loading
    @classmethod
    def load(cls, path, cfg: LFGCConfig, road: MergeRoad, backend: str = "numpy",
             verify_checksum: bool | None = None, ood: str = "exact",
             exact_regions: tuple[str, ...] | None = None):
        """Load from a folder holding ``leader.pt`` and ``follower.pt`` (or from a path to
        either file; its sibling is taken from the same folder).

        ``verify_checksum``: compare each file with the sha256 of the folder's
        ``model_card.json`` (written by ``lfgc-opt train-policies``); ``False`` loads files
        of your own without a card; ``None`` (default): verify unless the environment
        variable ``LFGC_TRUST_MODEL_FILES=1`` is set."""
        if not isinstance(path, (str, os.PathLike)):
            raise ModelFileError(f"LearnedPolicy.load path must be a folder (str or path), "
                                 f"got {path!r}")
        path = Path(path)
        folder = path.parent if path.suffix == ".pt" else path
        if verify_checksum is None:
            verify_checksum = not _trust_env()
        card = folder / CARD_FILE if verify_checksum else None
        models = {r: read_model(folder / MODEL_FILES[r], cfg, road, role=r, card=card)
                  for r in ROLES}
        return cls(cfg, road, models, backend=backend, ood=ood, exact_regions=exact_regions)

    @classmethod
    def from_package(cls, cfg: LFGCConfig | None = None, road: MergeRoad | None = None,
                     backend: str = "numpy", ood: str = "exact",
                     exact_regions: tuple[str, ...] | None = None):
        """The models shipped in ``lfgc_opt.models`` (trained for ``LFGCConfig()`` and the
        lane geometry of :data:`lfgc_opt.sim.scenarios.LF_ROAD`).

        ``road`` must be the road the controller runs on (default ``MergeRoad()``, as for
        :class:`~lfgc_opt.controller.SampledLFGC`): the ego's distance to its lane end is
        a feature. Any ``accel_lane_end`` works; the lane width must match the training
        (lie in the trained ``road.lane_width_range``, 3.0-4.5 m for the shipped version-2
        networks). ``LFGC_OPT_MODEL_DIR`` overrides the folder (:func:`package_model_dir`).
        """
        cfg = cfg or LFGCConfig()
        road = road or MergeRoad()
        base = package_model_dir()
        models = {}
        with resources.as_file(base / CARD_FILE) as card:
            for r in ROLES:
                res = base / MODEL_FILES[r]
                with resources.as_file(res) as p:
                    models[r] = read_model(p, cfg, road, role=r, card=card)
        return cls(cfg, road, models, backend=backend, ood=ood, exact_regions=exact_regions)

    # ---------------------------------------------------------------- inference
    def _features(self, ps: np.ndarray) -> np.ndarray:
        n = len(ps)
        if self._feat_buf.shape[0] < n:
            self._feat_buf = np.empty((max(n, 2 * self._feat_buf.shape[0]), self._nf),
                                      np.float32)
        return self._fmap(ps, out=self._feat_buf[:n])

    def _distinct(self, ps: np.ndarray):
        """Indices of the distinct rows and the inverse map, ignoring the ego's ax (neither
        the game nor the features depend on it). Exact: a random projection groups the
        rows, then the grouping is verified; a collision falls back to ``np.unique``."""
        h = ps @ self._hash
        _, first, inverse = np.unique(h, return_index=True, return_inverse=True)
        inverse = inverse.reshape(-1)
        rep = ps[first][inverse]
        rep[:, AX] = ps[:, AX]
        if not np.array_equal(rep, ps):  # a hash collision: exact fallback
            key = ps.copy()
            key[:, AX] = 0.0
            _, first, inverse = np.unique(key, axis=0, return_index=True, return_inverse=True)
            inverse = inverse.reshape(-1)
        return first, inverse

    def choose(self, pair_states, role) -> np.ndarray:
        ps = self._check(pair_states)
        r = role_index(role)
        net = self._nets[r]
        if len(ps) <= 8:
            return self._apply_fallback(ps, net.argmax(self._features(ps)), r)
        first, inverse = self._distinct(ps)
        rows = ps[first]
        return self._apply_fallback(rows, net.argmax(self._features(rows)), r)[inverse]

    def first_control(self, pair_states, role) -> np.ndarray:
        return self._first[self.choose(pair_states, role)]

    def first_controls(self, leader_pairs, follower_pairs):
        """Both roles in one batched forward pass and one domain check (no
        de-duplication: the controller passes distinct histories; a repeated row is merely
        computed twice)."""
        pl, pf = self._check(leader_pairs), self._check(follower_pairs)
        n = len(pl)
        if len(pf) != n:  # the stacked pass needs equal row counts
            return super().first_controls(pl, pf)
        first = self._stacked_controls(np.concatenate([pl, pf]), n)
        return first[:n], first[n:]

    def first_controls_stacked(self, pairs) -> np.ndarray:
        """:meth:`first_controls` of ``(2, n, PAIR_DIM)`` pairs without concatenating the
        halves (the same rows in the same order: the same batch, bit for bit)."""
        pairs = np.asarray(pairs)
        if pairs.ndim != 3 or pairs.shape[0] != 2:
            return super().first_controls_stacked(pairs)
        n = pairs.shape[1]
        both = self._check(pairs.reshape(2 * n, pairs.shape[-1]))
        return self._stacked_controls(both, n).reshape(2, n)

    def _stacked_controls(self, both: np.ndarray, n: int) -> np.ndarray:
        """First controls ``(2 n,)`` of the checked rows ``both``: leader rows, then
        follower rows, in one forward pass and one domain check."""
        feats = self._features(both).reshape(2, n, self._nf)
        choice = self._both.argmax(feats).reshape(-1)
        self.diagnostics["rows"] += 2 * n
        if self.ood == "exact" and n:
            out = self._outside(both)
            if out.any():
                # both roles' rows in one exact-game call (counted per role, leader first)
                ol, of = out[:n], out[n:]
                cl, cf = self._exact_choices_both(both[:n], ol, both[n:], of)
                choice[:n][ol] = cl
                choice[n:][of] = cf
        return self._first[choice]

    def logits(self, pair_states, role) -> np.ndarray:
        """Raw scores ``(B, 81)`` (numpy backend weights; for diagnostics)."""
        ps = self._check(pair_states)
        m = self.models[ROLES[role_index(role)]]
        return _NumpyMLP(m["_weights"], m["_biases"]).logits(
            pair_features(ps, self.cfg, self.road, version=self.feature_version))
