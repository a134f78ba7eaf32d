"""Leader and follower policies: pair state -> the interacting vehicle's trajectory.

One interface serves the exact game (this module) and the imitation-learned networks
(:mod:`lfgc_opt.learned`): ``choose`` returns an index into the vehicle's 81 trajectories,
``first_control`` the acceleration of that trajectory's first step, which the controller
re-applies at every predicted step (closed-loop prediction, Sec. IV-B).
"""

from __future__ import annotations

import warnings
from abc import ABC, abstractmethod

import numpy as np

from .config import LFGCConfig
from .game import PAIR_DIM, k_choices, k_choices_both, role_index
from .road import MergeRoad
from .trajectories import highway_profiles
from .validation import require_finite

#: What choosing the exact game instead of the learned networks costs (measured with
#: ``experiments/bench_controller.py`` at m = 3 interacting vehicles, see docs/policies.md).
EXACT_GAME_COST = ("the exact game costs ~0.3 s per controller step at m = 3 instead of "
                   "~6 ms with the learned networks (about 50x slower)")


class PredictorFallbackWarning(UserWarning):
    """The learned networks do not apply and the exact game is used instead (slow)."""


def warn_exact_fallback(reason: str, stacklevel: int = 3) -> str:
    """Warn that ``policy='auto'`` fell back to the exact game; returns the message.

    Never silent (issue #12): the message names why the networks do not apply, what it
    costs, and how to choose explicitly (``'exact'`` to accept the game without this
    warning, ``'learned'`` to get the error instead of the fallback).
    """
    msg = (f"learned leader/follower networks not used: {reason}. Falling back to the exact "
           f"game: {EXACT_GAME_COST}. Choose explicitly with policy='exact' (no warning) or "
           f"policy='learned' (raises instead of falling back); `lfgc-opt train-policies` "
           f"retrains the networks.")
    warnings.warn(msg, PredictorFallbackWarning, stacklevel=stacklevel)
    return msg


class Policy(ABC):
    """Maps a batch of pair states ``(B, 11)`` to vehicle k's choice for a role."""

    name = "policy"
    #: Whether the choice depends on the ego's longitudinal acceleration (pair-state entry
    #: ``AX``, the previous command). Neither the game nor the networks read it, so the
    #: controller may merge candidates that differ only there (see
    #: :meth:`SampledLFGC.predict_interacting`); a policy that reads it sets this True.
    uses_ego_ax = False
    #: Whether the answers are a pure function of the pair states (no state, no side
    #: effects that matter): the controller may then re-use an answer to a question it
    #: has asked before (:func:`lfgc_opt.controller._prediction_memo`). False by default: a
    #: wrapper that records its calls (``training.RecordingPolicy``) must see every one.
    pure = False

    def __init__(self, cfg: LFGCConfig, road: MergeRoad):
        self.cfg = cfg
        self.road = road
        self.profiles = highway_profiles(cfg.library)

    def _check(self, pair_states) -> np.ndarray:
        ps = require_finite("pair state", np.atleast_2d(pair_states))
        if ps.shape[-1] != PAIR_DIM:
            raise ValueError(f"pair states must have {PAIR_DIM} entries, got shape {ps.shape}")
        return ps

    @abstractmethod
    def choose(self, pair_states, role) -> np.ndarray:
        """Index (0..80) of vehicle k's trajectory for each pair state."""

    def first_control(self, pair_states, role) -> np.ndarray:
        """Acceleration [m/s^2] of the first step of the chosen trajectory."""
        return self.profiles[self.choose(pair_states, role), 0]

    def first_controls(self, leader_pairs, follower_pairs) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`first_control` under the leader role for ``leader_pairs`` and under the
        follower role for ``follower_pairs`` (the controller's hot path calls both at once;
        subclasses may batch them)."""
        return self.first_control(leader_pairs, 0), self.first_control(follower_pairs, 1)

    def first_controls_stacked(self, pairs) -> np.ndarray:
        """:meth:`first_controls` of ``pairs`` ``(2, n, PAIR_DIM)`` (leader rows, follower
        rows) as one ``(2, n)`` array: the controller's layout, which a batched policy
        reads without copying the two halves together."""
        pairs = np.asarray(pairs)
        a_l, a_f = self.first_controls(pairs[0], pairs[1])
        return np.stack([a_l, a_f])


class ExactGamePolicy(Policy):
    """The expert: solves eqs. (8)-(11) `eq:lf_leader_opt_act`-`eq:lf_Q_follower` for every
    distinct pair state in the batch.

    Closed-loop predictions repeat pair states a lot (all 162 candidates share the
    current state, and many share their first steps), so duplicates are solved once.
    """

    name = "exact"
    pure = True

    def choose(self, pair_states, role) -> np.ndarray:
        ps = self._check(pair_states)
        uniq, inverse = np.unique(ps, axis=0, return_inverse=True)
        return k_choices(uniq, role_index(role), self.cfg, self.road)[inverse.reshape(-1)]

    def choose_both(self, leader_pairs, follower_pairs) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`choose` under the leader role for ``leader_pairs`` and under the follower
        role for ``follower_pairs``: the distinct pair states of both are solved together,
        each with one set of reward matrices for both games (:func:`k_choices_both`), so a
        pair state asked under both roles (every candidate's first step, and every step
        where the two roles' predictions agree) costs one build instead of two."""
        pl, pf = self._check(leader_pairs), self._check(follower_pairs)
        n = len(pl)
        if n == 0 or len(pf) == 0:
            return (self.choose(pl, 0) if n else np.zeros(0, np.intp),
                    self.choose(pf, 1) if len(pf) else np.zeros(0, np.intp))
        uniq, inverse = np.unique(np.concatenate([pl, pf]), axis=0, return_inverse=True)
        inverse = inverse.reshape(-1)
        both = k_choices_both(uniq, self.cfg, self.road)
        return both[0, inverse[:n]], both[1, inverse[n:]]

    def first_controls(self, leader_pairs, follower_pairs) -> tuple[np.ndarray, np.ndarray]:
        cl, cf = self.choose_both(leader_pairs, follower_pairs)
        return self.profiles[cl, 0], self.profiles[cf, 0]
