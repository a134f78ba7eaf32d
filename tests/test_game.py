"""Tests of lfgc_opt.game and lfgc_opt.policies: the exact leader-follower game (eqs. (8)-(11)
`eq:lf_leader_opt_act`-`eq:lf_Q_follower`)."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

import lfgc_opt.game as game
from lfgc_opt.config import LFGCConfig
from lfgc_opt.game import (
    FOLLOWER,
    LEADER,
    PAIR_DIM,
    _optimal_set,
    reward_matrices,
    role_index,
    solve_pair_games,
)
from lfgc_opt.policies import ExactGamePolicy
from lfgc_opt.reward import discount_weights, own_step_reward, pair_step_penalty
from lfgc_opt.road import MergeRoad
from lfgc_opt.trajectories import build_ego_library, highway_profiles, initial_ego_state
from lfgc_opt.validation import LFGCInputError

CFG = LFGCConfig()
ROAD = MergeRoad()
W = ROAD.lane_width
A_MIN, A_MAX = min(CFG.library.accel_levels), max(CFG.library.accel_levels)
EGO = initial_ego_state(0.0, 0.0, 25.0)


def pair(dx, v=25.0, y=W, ego=EGO):
    return np.concatenate([ego, [ego[0] + dx, y, v]])


# ------------------------------------------------------------ games known by construction
@pytest.mark.parametrize("role", ["leader", "follower"])
@pytest.mark.parametrize("dx", [-200.0, 200.0])
def test_no_interaction_possible_both_roles_take_max_acceleration(role, dx):
    sol = solve_pair_games(pair(dx)[None], role, CFG, ROAD)
    # speed reward only: full throttle on every step -> the last profile (+2, +2, +2, +2)
    assert sol.k_first_accel[0] == A_MAX
    assert sol.k_choice[0] == 80
    # its Q value is the discounted speed reward, by hand: v = 27, 29, 31, 33 vs 35
    assert sol.q_k[0, 80] == pytest.approx(-(8 + 6 * 0.8 + 4 * 0.64 + 2 * 0.512) / 35, abs=1e-12)
    # the ego, unhindered, keeps its speed (the desired 25 m/s) and changes lane now
    assert sol.ego_choice[0] == 1 * 27 + 13


@pytest.mark.parametrize("dx", [-10.0, -15.0, -30.0])
def test_follower_right_behind_the_ego_brakes(dx):
    sol = solve_pair_games(pair(dx)[None], "follower", CFG, ROAD)
    assert sol.k_first_accel[0] == A_MIN


@pytest.mark.parametrize("dx", [-10.0, -15.0, -30.0])
def test_leader_right_behind_the_ego_accelerates(dx):
    sol = solve_pair_games(pair(dx)[None], "leader", CFG, ROAD)
    assert sol.k_first_accel[0] == A_MAX


def test_follower_just_behind_sees_a_worst_case_collision():
    # at 10 m behind the ego may cut in at once: the follower's Q is below -w_szone
    sol = solve_pair_games(pair(-10.0)[None], "follower", CFG, ROAD)
    assert sol.q_k[0].max() < -CFG.reward.w_szone
    # as the leader it expects the ego (follower) to adapt: no penalty at full throttle
    sol_l = solve_pair_games(pair(-10.0)[None], "leader", CFG, ROAD)
    assert sol_l.k_choice[0] == 80
    assert sol_l.q_k[0, 80] == pytest.approx(-(8 + 6 * 0.8 + 4 * 0.64 + 2 * 0.512) / 35)


def test_solution_fields_and_argmax_consistency():
    ps = np.stack([pair(d) for d in (-40.0, -10.0, 0.0, 12.0)])
    for role in ("leader", "follower"):
        sol = solve_pair_games(ps, role, CFG, ROAD)
        assert sol.role == role_index(role)
        assert sol.k_choice.shape == sol.ego_choice.shape == sol.k_first_accel.shape == (4,)
        assert sol.q_k.shape == (4, 81)
        assert sol.q_ego.shape == (4, 162)
        np.testing.assert_array_equal(sol.k_choice, np.argmax(sol.q_k, axis=1))
        np.testing.assert_array_equal(sol.ego_choice, np.argmax(sol.q_ego, axis=1))
        np.testing.assert_array_equal(sol.k_first_accel,
                                      highway_profiles(CFG.library)[sol.k_choice, 0])


# ------------------------------------------------------------------ reward matrices
def test_reward_matrices_against_general_box_penalty():
    """The interval shortcut of the game equals the oriented-box penalty of eq. (3)
    `eq:reward`."""
    ps = np.stack([pair(-6.0), pair(3.0, v=22.0), pair(-20.0, y=2 * W)])
    own_e, own_k, pen, valid, oth = reward_matrices(ps, CFG, ROAD)
    assert own_e.shape == (3, 162) and own_k.shape == (3, 81) and pen.shape == (3, 162, 81)
    assert np.all(pen >= 0)
    ego = build_ego_library(ps[:, :8], CFG.library, ROAD)
    lam = discount_weights(CFG.reward, CFG.library.N)
    sl = slice(1, None)
    ex, ey, epsi = (a[:, :, None, sl] for a in (ego.x, ego.y, ego.heading))
    kx = oth.x[:, None, :, sl]
    ky = oth.y[:, None, None, None]
    ref = pair_step_penalty(ex, ey, epsi, kx, ky, 0.0, CFG) @ lam
    np.testing.assert_allclose(pen, ref, atol=1e-9)
    own_ref = own_step_reward(ego.x[..., sl], ego.y[..., sl], ego.speed[..., sl],
                              ego.heading[..., sl], CFG, ROAD, CFG.reward.ego_desired_speed) @ lam
    np.testing.assert_allclose(own_e[valid], own_ref[valid], atol=1e-12)
    assert np.all(np.isneginf(own_e[~valid]))
    zeros = np.zeros_like(oth.x[..., sl])
    own_k_ref = own_step_reward(oth.x[..., sl], oth.y[:, None, None] + zeros, oth.v[..., sl],
                                zeros, CFG, ROAD, CFG.library.highway_v_limits[1]) @ lam
    np.testing.assert_allclose(own_k, own_k_ref, atol=1e-12)


# -------------------------------------------------------------- max-min logic, synthetic
def _synthetic(monkeypatch, own_e, own_k, pen, valid):
    own_e = np.where(valid, np.asarray(own_e, float), -np.inf)
    profiles = np.array([[-1.0, 0, 0, 0], [1.0, 0, 0, 0], [3.0, 0, 0, 0]])[: len(own_k)]

    def fake(ps, cfg, road):
        b = len(ps)
        return (np.broadcast_to(own_e, (b, len(own_e))).copy(),
                np.broadcast_to(np.asarray(own_k, float), (b, len(own_k))).copy(),
                np.broadcast_to(np.asarray(pen, float), (b, *np.shape(pen))).copy(),
                np.broadcast_to(np.asarray(valid), (b, len(valid))).copy(),
                SimpleNamespace(profiles=profiles))

    monkeypatch.setattr(game, "reward_matrices", fake)
    return np.zeros((1, PAIR_DIM))


def test_max_min_vehicle_follower_guards_against_any_ego_choice(monkeypatch):
    # ego rows (leader) x k columns (follower); penalties are shared
    pen = [[0.0, 5.0], [0.0, 0.0], [0.0, 0.0]]
    ps = _synthetic(monkeypatch, [3.0, 2.0, 1.0], [0.0, 1.0], pen, [True, True, True])
    sol = solve_pair_games(ps, FOLLOWER, CFG, ROAD)
    # follower: Q_f = own_k - max_l pen = [0, 1 - 5] -> column 0 although own_k favours 1
    np.testing.assert_allclose(sol.q_k[0], [0.0, -4.0])
    assert sol.k_choice[0] == 0
    assert sol.k_first_accel[0] == -1.0
    # leader (ego): min over the follower's optimal set {0} only -> row 0 (a naive
    # min over all follower choices would give [3 - 5, 2, 1] -> row 1)
    np.testing.assert_allclose(sol.q_ego[0], [3.0, 2.0, 1.0])
    assert sol.ego_choice[0] == 0


def test_padded_ego_rows_never_bind_the_followers_min(monkeypatch):
    pen = [[0.0, 5.0], [0.0, 0.0], [0.0, 0.0]]
    ps = _synthetic(monkeypatch, [3.0, 2.0, 1.0], [0.0, 1.0], pen, [False, True, True])
    sol = solve_pair_games(ps, FOLLOWER, CFG, ROAD)
    np.testing.assert_allclose(sol.q_k[0], [0.0, 1.0])
    assert sol.k_choice[0] == 1
    assert sol.ego_choice[0] == 1  # row 0 is padding (-inf)
    assert np.isneginf(sol.q_ego[0, 0])


def test_max_min_ego_follower_and_vehicle_best_reply(monkeypatch):
    # ego is the follower: Q_e = own_e - max_k pen = [3 - 5, 2, 2 - 1] -> row 1 only
    pen = [[0.0, 5.0], [0.0, 0.0], [1.0, 0.0]]
    ps = _synthetic(monkeypatch, [3.0, 2.0, 2.0], [0.0, 1.0], pen, [True, True, True])
    sol = solve_pair_games(ps, LEADER, CFG, ROAD)
    np.testing.assert_allclose(sol.q_ego[0], [-2.0, 2.0, 1.0])
    assert sol.ego_choice[0] == 1
    # leader k: min over the ego's optimal set {1} -> own_k - 0 -> column 1 (a naive
    # worst case over all ego rows would give [0 - 1, 1 - 5] -> column 0)
    np.testing.assert_allclose(sol.q_k[0], [0.0, 1.0])
    assert sol.k_choice[0] == 1
    assert sol.k_first_accel[0] == 1.0


def test_ties_in_the_followers_set_all_count_for_the_leader(monkeypatch):
    # ego follower: rows 0 and 1 tie at Q = 2; k must guard against both
    pen = [[3.0, 3.0], [0.0, 0.5], [0.0, 0.0]]
    ps = _synthetic(monkeypatch, [5.0, 2.5, 1.0], [0.0, 0.2], pen, [True, True, True])
    sol = solve_pair_games(ps, LEADER, CFG, ROAD)
    np.testing.assert_allclose(sol.q_ego[0], [2.0, 2.0, 1.0])
    assert sol.ego_choice[0] == 0  # first index on ties
    np.testing.assert_allclose(sol.q_k[0], [0.0 - 3.0, 0.2 - 3.0])
    assert sol.k_choice[0] == 1
    # a padded row tied with the best is excluded from the set
    ps = _synthetic(monkeypatch, [5.0, 2.5, 1.0], [0.0, 0.2], pen, [False, True, True])
    sol = solve_pair_games(ps, LEADER, CFG, ROAD)
    assert sol.ego_choice[0] == 1
    np.testing.assert_allclose(sol.q_k[0], [0.0, 0.2 - 0.5])
    assert sol.k_choice[0] == 0


def test_optimal_set_tolerance():
    q = np.array([[1.0, 1.0 + 1e-12, 0.5, -np.inf], [-1e6, -1e6 - 1e-4, -1e6 - 1e-2, -2e6]])
    np.testing.assert_array_equal(_optimal_set(q), [[True, True, False, False],
                                                    [True, True, False, False]])
    assert _optimal_set(np.array([0.0, 0.0, -1e-10])).all()
    assert not _optimal_set(np.array([0.0, -1e-8]))[1]


# ---------------------------------------------------------- batching and deduplication
def _batch():
    egos = [EGO, initial_ego_state(20.0, 0.8, 28.0), initial_ego_state(0.0, W, 24.0, lane=1)]
    mid = initial_ego_state(10.0, 1.5, 26.0)
    mid[3], mid[6] = 1.0, 1.0
    egos.append(mid)
    rows = [pair(d, v=v, ego=e) for e in egos for d, v in ((-12.0, 25.0), (6.0, 27.0))]
    return np.stack(rows)


@pytest.mark.parametrize("role", ["leader", "follower"])
def test_results_invariant_to_chunk_size_and_batch_composition(role):
    ps = _batch()
    ref = solve_pair_games(ps, role, CFG, ROAD)
    for chunk in (1, 3, 5):
        sol = solve_pair_games(ps, role, CFG, ROAD, chunk=chunk)
        np.testing.assert_array_equal(sol.k_choice, ref.k_choice)
        np.testing.assert_array_equal(sol.ego_choice, ref.ego_choice)
        np.testing.assert_array_equal(sol.q_k, ref.q_k)
        np.testing.assert_array_equal(sol.q_ego, ref.q_ego)
    perm = np.random.default_rng(3).permutation(len(ps))
    sol = solve_pair_games(ps[perm], role, CFG, ROAD)
    np.testing.assert_array_equal(sol.k_choice, ref.k_choice[perm])
    np.testing.assert_array_equal(sol.ego_choice, ref.ego_choice[perm])
    for i in (0, 5):
        one = solve_pair_games(ps[i], role, CFG, ROAD)
        assert one.k_choice[0] == ref.k_choice[i]
        np.testing.assert_array_equal(one.q_k[0], ref.q_k[i])


@pytest.mark.parametrize("role", [LEADER, FOLLOWER])
def test_k_choices_are_the_games_choices(role):
    """The predictor's shortcut (k's side only: no ego reply, and for a follower k no
    ego own rewards) gives solve_pair_games' choices for any chunk size."""
    ps = _batch()
    ref = solve_pair_games(ps, role, CFG, ROAD).k_choice
    assert len(set(ref.tolist())) > 1  # the rows do not all agree
    for chunk in (1, 4, 16):
        np.testing.assert_array_equal(game.k_choices(ps, role, CFG, ROAD, chunk=chunk), ref)


@pytest.mark.parametrize("role", ["leader", "follower", LEADER, FOLLOWER])
def test_exact_policy_dedup_equals_solving_every_row(role):
    base = _batch()
    ps = base[[0, 1, 0, 2, 3, 1, 0, 4, 7, 7, 6]]
    pol = ExactGamePolicy(CFG, ROAD)
    got = pol.choose(ps, role)
    ref = solve_pair_games(ps, role, CFG, ROAD, chunk=1)
    np.testing.assert_array_equal(got, ref.k_choice)
    np.testing.assert_array_equal(pol.first_control(ps, role), ref.k_first_accel)
    assert got.shape == (len(ps),)


def test_k_choices_both_is_two_k_choices_calls():
    """One set of reward matrices for both games gives each game's choices, for any chunk
    size, with ego states repeated across rows (the libraries are built once per
    distinct ego state)."""
    ps = _batch()
    ref = [solve_pair_games(ps, r, CFG, ROAD).k_choice for r in (LEADER, FOLLOWER)]
    assert not np.array_equal(ref[0], ref[1])  # the roles differ somewhere
    assert len(np.unique(ps[:, :8], axis=0)) < len(ps)  # repeated ego states
    for chunk in (1, 4, 16):
        got = game.k_choices_both(ps, CFG, ROAD, chunk=chunk)
        assert got.shape == (2, len(ps))
        np.testing.assert_array_equal(got[0], ref[0])
        np.testing.assert_array_equal(got[1], ref[1])
    assert game.k_choices_both(ps[:0], CFG, ROAD).shape == (2, 0)


def test_pair_libraries_repeat_the_rows_of_a_distinct_ego_state_bit_for_bit():
    ps = _batch()
    ego, oth = game.pair_libraries(ps, CFG, ROAD)
    direct = build_ego_library(ps[:, :8], CFG.library, ROAD)
    for name in ("x", "y", "vx", "heading", "speed", "valid"):
        np.testing.assert_array_equal(getattr(ego, name), getattr(direct, name))
    np.testing.assert_array_equal(oth.x[3], game.build_highway_library(ps[3, 8:], CFG.library).x[0])


def test_exact_policy_choose_both_equals_choose_per_role():
    """Leader and follower rows solved together (shared distinct states) give the
    per-role answers; an empty side is allowed."""
    base = _batch()
    lead, foll = base[[0, 1, 2, 5, 5]], base[[1, 2, 3, 4, 6, 0]]
    pol = ExactGamePolicy(CFG, ROAD)
    cl, cf = pol.choose_both(lead, foll)
    np.testing.assert_array_equal(cl, pol.choose(lead, LEADER))
    np.testing.assert_array_equal(cf, pol.choose(foll, FOLLOWER))
    al, af = pol.first_controls(lead, foll)
    np.testing.assert_array_equal(al, pol.first_control(lead, LEADER))
    np.testing.assert_array_equal(af, pol.first_control(foll, FOLLOWER))
    el, ef = pol.choose_both(lead[:0], foll)
    assert el.shape == (0,)
    np.testing.assert_array_equal(ef, cf)


# ------------------------------------------------------------------------------- errors
@pytest.mark.parametrize("role", ["boss", "Leader", "", 2, -1])
def test_unknown_role_raises(role):
    with pytest.raises(ValueError, match=rf"unknown role {role!r}"):
        solve_pair_games(pair(-10.0)[None], role, CFG, ROAD)


def test_role_index():
    assert role_index("leader") == LEADER == 0
    assert role_index("follower") == FOLLOWER == 1
    assert role_index(1) == 1


def test_bad_pair_states_raise():
    with pytest.raises(ValueError, match=r"pair states must have 11 entries, got shape \(1, 10\)"):
        solve_pair_games(np.zeros((1, 10)), "leader", CFG, ROAD)
    ps = pair(-10.0)
    ps[9] = np.nan
    with pytest.raises(LFGCInputError, match=r"highway vehicle state must be finite, got .*nan"):
        solve_pair_games(ps[None], "leader", CFG, ROAD)
    ps = pair(-10.0)
    ps[2] = np.inf
    with pytest.raises(LFGCInputError, match=r"ego planning state must be finite, got .*inf"):
        solve_pair_games(ps[None], "follower", CFG, ROAD)


def test_policy_rejects_nan_inf_and_bad_shape():
    pol = ExactGamePolicy(CFG, ROAD)
    ps = pair(-10.0)
    ps[10] = np.inf
    with pytest.raises(LFGCInputError, match=r"pair state must be finite, got .*inf"):
        pol.choose(ps, "leader")
    ps[10] = np.nan
    with pytest.raises(LFGCInputError, match=r"pair state must be finite, got .*nan"):
        pol.first_control(ps[None], "follower")
    with pytest.raises(ValueError, match=r"pair states must have 11 entries"):
        pol.choose(np.zeros((2, 12)), "leader")
    with pytest.raises(ValueError, match=r"unknown role 'robot'"):
        pol.choose(pair(-10.0), "robot")


def test_k_choices_across_library_blocks(monkeypatch):
    """Libraries built a few rows at a time (a block that is no multiple of the chunk):
    the same choices."""
    ps = _batch()
    ref = [game.k_choices(ps, r, CFG, ROAD, chunk=4) for r in (LEADER, FOLLOWER)]
    monkeypatch.setattr(game, "LIBRARY_BLOCK", 5)
    for chunk in (3, 4):
        both = game.k_choices_both(ps, CFG, ROAD, chunk=chunk)
        np.testing.assert_array_equal(both[0], ref[0])
        np.testing.assert_array_equal(both[1], ref[1])
        np.testing.assert_array_equal(game.k_choices(ps, FOLLOWER, CFG, ROAD, chunk=chunk),
                                      ref[1])
