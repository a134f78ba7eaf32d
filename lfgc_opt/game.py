"""The exact leader-follower game for a pair (ego, interacting vehicle k), eqs. (8)-(11)
`eq:lf_leader_opt_act`-`eq:lf_Q_follower`.

For a pair state the ego has its library Gamma^0 (162 trajectories) and vehicle k its 81.
With cumulative rewards R_sigma = sum_tau lambda^tau R_sigma(s_{t+tau+1}) (eq. (7), after
`eq:opt_reward`):

    follower:  Q_f(g_f) = min_{g_l} R_f(g_l, g_f),            g_f* in argmax Q_f   (9), (11)
    leader:    Q_l(g_l) = min_{g_f in Gamma_f*} R_l(g_l, g_f), g_l* in argmax Q_l   (8), (10)

((8) `eq:lf_leader_opt_act`, (9) `eq:lf_follower_opt_act`, (10) `eq:lf_Q_leader`, (11)
`eq:lf_Q_follower`), where Gamma_f* is the follower's set of max-min optimal trajectories. Each
player's reward is its own terms (r2..r4) plus the shared pair penalty (r1, r5), so the reward
matrices are ``own_ego[:, None] - P`` and ``own_k[None, :] - P`` with ``P`` the (162 x 81) pair
penalty matrix; everything is vectorised over a batch of pair states.

A pair state is the 11-vector ``[ego planning state (8), x_k, y_k, v_k]``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .config import LFGCConfig
from .reward import discount_weights, overlap_interval, own_step_reward
from .road import MergeRoad
from .trajectories import EGO_DIM, build_ego_library, build_highway_library
from .validation import LFGCInputError

PAIR_DIM = EGO_DIM + 3
ROLES = ("leader", "follower")
LEADER, FOLLOWER = 0, 1
_TIE_TOL = 1e-9


def role_index(role) -> int:
    """Accept 'leader'/'follower' or 0/1."""
    if isinstance(role, str):
        if role not in ROLES:
            raise LFGCInputError(f"unknown role {role!r}; expected 'leader' or 'follower'")
        return ROLES.index(role)
    if role not in (LEADER, FOLLOWER):
        raise LFGCInputError(f"unknown role {role!r}; expected 0 (leader) or 1 (follower)")
    return int(role)


@dataclass(frozen=True)
class GameSolution:
    """Solutions for a batch of pair games with vehicle k in role ``role``.

    ``k_choice``: index into k's 81 trajectories; ``ego_choice``: the ego's optimal
    trajectory in the same game; ``q_k``/``q_ego``: the Q values of eqs. (10) `eq:lf_Q_leader` /
    (11) `eq:lf_Q_follower`.
    """

    role: int
    k_choice: np.ndarray
    ego_choice: np.ndarray
    q_k: np.ndarray
    q_ego: np.ndarray
    k_first_accel: np.ndarray


def reward_matrices(pair_states, cfg: LFGCConfig, road: MergeRoad, own_ego: bool = True,
                    libraries=None):
    """Own rewards and the pair penalty matrix for a batch of pair states.

    Returns ``own_ego (B, 162)`` (-inf for padded trajectories; None with
    ``own_ego=False``, for callers that only need k's side), ``own_k (B, 81)``,
    ``penalty (B, 162, 81)`` (>= 0), ``valid (B, 162)`` and k's library.
    ``libraries``: the (ego, highway) libraries of these pair states if already built
    (:func:`pair_libraries`).
    """
    ps = np.asarray(pair_states, dtype=float)
    lib_cfg = cfg.library
    ego, oth = pair_libraries(ps, cfg, road) if libraries is None else libraries
    lam = discount_weights(cfg.reward, lib_cfg.N)
    sl = slice(1, None)  # the states after each step, tau = 0..N-1
    ex, ey, epsi = ego.x[..., sl], ego.y[..., sl], ego.heading[..., sl]
    own_e = None
    if own_ego:
        own_e = own_step_reward(ex, ey, ego.speed[..., sl], epsi, cfg, road,
                                cfg.reward.ego_desired_speed) @ lam
    zeros = np.zeros_like(oth.x[..., sl])
    own_k = own_step_reward(oth.x[..., sl], oth.y[:, None, None] + zeros, oth.v[..., sl], zeros,
                            cfg, road, lib_cfg.highway_v_limits[1]) @ lam
    g = cfg.geometry
    dy = oth.y[:, None, None] - ey  # (B, K, N)
    lo_c, hi_c = overlap_interval(dy, epsi, g.c_half, g.c_half)
    lo_s, hi_s = overlap_interval(dy, epsi, g.s_half, g.s_half)
    # k's state after step tau depends only on its first tau levels (profiles are ordered
    # lexicographically, step 0 most significant), so only 3^(tau+1) of the 81 positions
    # are distinct: test those. The discounted sum over tau is accumulated coarse to fine
    # (the sum of steps 0..tau repeated 3 times, plus step tau + 1): the same additions in
    # the same order as repeating every step to all 81 and summing, bitwise, with one
    # full-size pass instead of N. The per-step operands are made contiguous first.
    w = cfg.reward
    n_levels, N = len(lib_cfg.accel_levels), lib_cfg.N

    def per_step(a):  # (B, K, N) -> (N, B, K, 1) contiguous
        return np.ascontiguousarray(np.moveaxis(a, 2, 0))[..., None]

    ex_t, lo_ct, hi_ct, lo_st, hi_st = (per_step(a) for a in (ex, lo_c, hi_c, lo_s, hi_s))
    penalty = None
    for tau in range(N):
        stride = n_levels ** (N - 1 - tau)
        dx = np.ascontiguousarray(oth.x[:, ::stride, tau + 1])[:, None, :] - ex_t[tau]
        c = dx > lo_ct[tau]  # (B, K, 3^(tau+1))
        c &= dx < hi_ct[tau]
        s_ = dx > lo_st[tau]
        s_ &= dx < hi_st[tau]
        step_pen = np.multiply(c, lam[tau] * w.w_collision)
        step_pen += np.multiply(s_, lam[tau] * w.w_szone)
        if penalty is None:
            penalty = step_pen
        else:
            penalty = np.repeat(penalty, n_levels, axis=2)
            penalty += step_pen
    if own_e is not None:
        own_e = np.where(ego.valid, own_e, -np.inf)
    return own_e, own_k, penalty, ego.valid, oth


def pair_libraries(pair_states, cfg: LFGCConfig, road: MergeRoad):
    """The ego library (:func:`build_ego_library`, heading and speed computed) and vehicle
    k's library (:func:`build_highway_library`) of each pair state ``(B, 11)``: built once
    per distinct ego state (a batch pairs the same ego state with several vehicles and both roles; a
    library row depends on its own state only, so the rows are the same either way)."""
    ps = np.asarray(pair_states, dtype=float)
    e_states = ps[:, :EGO_DIM]
    _, first, inverse = np.unique(e_states, axis=0, return_index=True, return_inverse=True)
    if len(first) < len(ps):
        ego = build_ego_library(e_states[first], cfg.library, road)
        ego = ego.precompute("heading", "speed").view_rows(inverse.reshape(-1))
    else:
        ego = build_ego_library(e_states, cfg.library, road).precompute("heading", "speed")
    return ego, build_highway_library(ps[:, EGO_DIM:], cfg.library)


#: Pair states whose libraries :func:`_chunked_libraries` builds in one call (~20 MB of
#: library arrays): few calls for a controller step's rows, bounded memory for any batch.
LIBRARY_BLOCK = 512


def _chunked_libraries(ps, cfg, road, chunk):
    """:func:`pair_libraries` of ``ps`` cut into pieces of at most ``chunk`` rows,
    ``(rows of ps, libraries)``: built ``LIBRARY_BLOCK`` rows at a time instead of once
    per chunk."""
    for b0 in range(0, len(ps), LIBRARY_BLOCK):
        ego, oth = pair_libraries(ps[b0:b0 + LIBRARY_BLOCK], cfg, road)
        n = min(LIBRARY_BLOCK, len(ps) - b0)
        for i in range(0, n, chunk):
            rows = np.arange(i, min(i + chunk, n))
            yield slice(b0 + i, b0 + rows[-1] + 1), (ego.view_rows(rows), oth.view_rows(rows))


def _argmax_first(q):
    return np.argmax(q, axis=-1)


def solve_pair_games(pair_states, role, cfg: LFGCConfig, road: MergeRoad,
                     chunk: int = 64) -> GameSolution:
    """Solve the leader-follower game (eqs. (8)-(11) `eq:lf_leader_opt_act`-`eq:lf_Q_follower`)
    for each pair state, k in ``role``.

    Ties are broken by the first index (profiles are ordered with the strongest braking
    first, so ties resolve towards the cautious choice). Works in chunks of ``chunk``
    pair states to bound memory (each needs a 162 x 81 x N tensor).
    """
    r = role_index(role)
    ps = np.atleast_2d(np.asarray(pair_states, dtype=float))
    if ps.shape[-1] != PAIR_DIM:
        raise ValueError(f"pair states must have {PAIR_DIM} entries, got shape {ps.shape}")
    outs = [_solve_chunk(ps[i:i + chunk], r, cfg, road) for i in range(0, len(ps), chunk)]
    return GameSolution(r, *(np.concatenate([o[j] for o in outs]) for j in range(5)))


def _solve_chunk(ps, r, cfg, road):
    own_e, own_k, pen, valid, oth = reward_matrices(ps, cfg, road)
    if r == FOLLOWER:
        # k is the follower: worst case over every ego trajectory (eq. (11)
        # `eq:lf_Q_follower`); padded ego rows never bind the min.
        q_k = own_k - np.where(valid[:, :, None], pen, -np.inf).max(axis=1)
        k_choice = _argmax_first(q_k)
        best_k = _optimal_set(q_k)
        q_e = own_e - np.where(best_k[:, None, :], pen, -np.inf).max(axis=2)
        ego_choice = _argmax_first(q_e)
    else:
        # The ego is the follower: its max-min set, then k's best reply against it (eq. (10)
        # `eq:lf_Q_leader`).
        q_e = own_e - pen.max(axis=2)
        ego_choice = _argmax_first(q_e)
        best_e = _optimal_set(q_e) & valid
        q_k = own_k - np.where(best_e[:, :, None], pen, -np.inf).max(axis=1)
        k_choice = _argmax_first(q_k)
    first = oth.profiles[k_choice, 0]
    return k_choice, ego_choice, q_k, q_e, first


def k_choices(pair_states, role, cfg: LFGCConfig, road: MergeRoad, chunk: int = 16):
    """Only ``solve_pair_games(...).k_choice`` (what a predictor needs), the same values:
    k as the follower needs neither the ego's own rewards nor the ego's reply. Chunks of
    16 pair states keep the (chunk, 162, 81) tensors in the cache (the per-state results
    do not depend on the chunk)."""
    r = role_index(role)
    ps = np.atleast_2d(np.asarray(pair_states, dtype=float))
    out = []
    for rows, libs in _chunked_libraries(ps, cfg, road, chunk):
        mats = reward_matrices(ps[rows], cfg, road, own_ego=r != FOLLOWER, libraries=libs)
        out.append(_k_choice(r, *mats[:4]))
    return np.concatenate(out) if out else np.zeros(0, np.intp)


def k_choices_both(pair_states, cfg: LFGCConfig, road: MergeRoad, chunk: int = 16):
    """:func:`k_choices` under both roles for the same pair states, ``(2, n)`` (leader
    row, follower row): the reward matrices, nearly all of the cost, are built once for
    both games (the same values as two :func:`k_choices` calls)."""
    ps = np.atleast_2d(np.asarray(pair_states, dtype=float))
    out = []
    for rows, libs in _chunked_libraries(ps, cfg, road, chunk):
        mats = reward_matrices(ps[rows], cfg, road, libraries=libs)[:4]
        out.append(np.stack([_k_choice(r, *mats) for r in (LEADER, FOLLOWER)]))
    return np.concatenate(out, axis=1) if out else np.zeros((2, 0), np.intp)


def _k_choice(r, own_e, own_k, pen, valid):
    """k's choice in each game of the reward matrices (eqs. (10) `eq:lf_Q_leader` and
    (11) `eq:lf_Q_follower`, k in role ``r``)."""
    if r == FOLLOWER:
        q_k = own_k - np.where(valid[:, :, None], pen, -np.inf).max(axis=1)
    else:
        best_e = _optimal_set(own_e - pen.max(axis=2)) & valid
        q_k = own_k - np.where(best_e[:, :, None], pen, -np.inf).max(axis=1)
    return _argmax_first(q_k)


def _optimal_set(q):
    """Mask of the maximisers of ``q`` along the last axis (the follower-optimal set)."""
    best = q.max(axis=-1, keepdims=True)
    scale = np.maximum(1.0, np.abs(best))
    return q >= best - _TIE_TOL * scale


#: the follower-optimal set (maximisers along the last axis), public for the training's
#: labels (:mod:`lfgc_opt.training`); the game itself calls :func:`_optimal_set`.
optimal_set = _optimal_set
