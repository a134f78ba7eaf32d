"""Imitation-learned leader/follower policies (lfgc_opt.learned, lfgc_opt.training)."""

from __future__ import annotations

import shutil
import subprocess
import sys

import numpy as np
import pytest

from lfgc_opt.config import LFGCConfig, LibraryConfig, RewardConfig
from lfgc_opt.controller import Observation, SampledLFGC
from lfgc_opt.game import solve_pair_games
from lfgc_opt.learned import (
    MODEL_FILES,
    FeatureMap,
    LearnedPolicy,
    ModelFileError,
    config_fingerprint,
    fingerprint_mismatch,
    package_model_dir,
    pair_features,
    pair_features_reference,
)
from lfgc_opt.road import MergeRoad
from lfgc_opt.scenarios import LF_CASES, LF_ROAD, leader_follower_scenario
from lfgc_opt.simulator import World, run_episode
from lfgc_opt.training import (
    fit_network,
    policy_from_fits,
    sample_scenario_states,
    solve_both_roles,
    train_policies,
)
from lfgc_opt.trajectories import highway_profiles, initial_ego_state
from lfgc_opt.validation import LFGCInputError

CFG = LFGCConfig()
REGEN = "lfgc-opt train-policies"


@pytest.fixture(scope="module")
def shipped():
    return LearnedPolicy.from_package(CFG, LF_ROAD)


@pytest.fixture(scope="module")
def states():
    return sample_scenario_states(300, np.random.default_rng(3), CFG, LF_ROAD)


def _pair(ego_x, ego_v, dx, vk, lane_y=3.7):
    return np.concatenate([initial_ego_state(ego_x, 0.0, ego_v), [ego_x + dx, lane_y, vk]])


# ------------------------------------------------------------------------- features
def test_fast_features_match_reference(states):
    s = states.copy()
    s[:40, 2] = np.linspace(0.0, 40.0, 40)  # ego speeds at and beyond the limits
    s[40:80, 10] = np.linspace(6.0, 37.0, 40)
    fm = FeatureMap(CFG, LF_ROAD)
    fast = pair_features(s, CFG, LF_ROAD)
    ref = pair_features_reference(s, CFG, LF_ROAD)[:, fm.order]
    assert fast.dtype == np.float32 and fast.shape == (len(s), fm.n)
    np.testing.assert_allclose(fast, ref, atol=1e-5)


def test_features_are_relative(states):
    """A common shift of both vehicles and of the lane end leaves the features unchanged."""
    shifted = states.copy()
    shifted[:, 0] += 1234.5
    shifted[:, 8] += 1234.5
    road2 = MergeRoad(lane_width=LF_ROAD.lane_width, accel_lane_end=LF_ROAD.accel_lane_end
                      + 1234.5)
    np.testing.assert_allclose(pair_features(shifted, CFG, road2),
                               pair_features(states, CFG, LF_ROAD), atol=1e-4)


def test_both_roles_labelling_matches_the_game(states):
    both = solve_both_roles(states[:40], CFG, LF_ROAD)
    for r in (0, 1):
        sol = solve_pair_games(states[:40], r, CFG, LF_ROAD)
        np.testing.assert_array_equal(both[r][0], sol.k_choice)
        np.testing.assert_array_equal(both[r][1], sol.q_k)


# ------------------------------------------------------------------------- inference
def test_choose_deduplicates_exactly(shipped, states):
    rng = np.random.default_rng(0)
    batch = states[rng.integers(0, 60, 500)].copy()
    batch[:, 4] = rng.normal(size=500)  # the ego's ax does not enter the game
    for r in (0, 1):
        ref = np.array([shipped.choose(row[None], r)[0] for row in batch[:60]])
        got = shipped.choose(batch, r)
        np.testing.assert_array_equal(got[:60], ref)
        assert got.dtype.kind == "i" and got.min() >= 0 and got.max() < 81
        # a degenerate hash groups every row together: the verification falls back
        saved = shipped._hash
        try:
            shipped._hash = np.zeros_like(saved)
            np.testing.assert_array_equal(shipped.choose(batch, r), got)
        finally:
            shipped._hash = saved
    prof = highway_profiles(CFG.library)
    np.testing.assert_array_equal(shipped.first_control(batch, "leader"),
                                  prof[shipped.choose(batch, "leader"), 0])


def test_torch_backend_matches_numpy(states):
    a = LearnedPolicy.from_package(CFG, LF_ROAD)
    b = LearnedPolicy.from_package(CFG, LF_ROAD, backend="torch")
    for r in (0, 1):
        assert np.mean(a.choose(states, r) == b.choose(states, r)) > 0.99
    with pytest.raises(LFGCInputError):
        LearnedPolicy.from_package(CFG, LF_ROAD, backend="jax")


def test_bad_pair_states_rejected(shipped):
    with pytest.raises(ValueError):
        shipped.choose(np.zeros((3, 10)), 0)
    with pytest.raises(LFGCInputError):
        shipped.choose(np.full((2, 11), np.nan), 0)
    with pytest.raises(ValueError):
        shipped.choose(np.zeros((2, 11)), "boss")


# -------------------------------------------------------------------- shipped models
FIXED = [  # (ego x, ego v, dx, v_k): plain forced-merge situations
    (0.0, 25.0, 30.0, 25.0),
    (0.0, 25.0, -8.0, 25.0),
    (0.0, 25.0, -28.0, 25.0),
    (0.0, 25.0, -48.0, 25.0),
    (100.0, 22.0, 15.0, 24.0),
    (200.0, 28.0, -70.0, 26.0),
    (250.0, 20.0, 5.0, 20.0),
    (120.0, 30.0, -15.0, 30.0),
]


def test_shipped_model_agrees_with_expert_on_fixed_states(shipped):
    ps = np.array([_pair(*row) for row in FIXED])
    for r in (0, 1):
        exact = solve_pair_games(ps, r, CFG, LF_ROAD).k_choice
        learned = shipped.choose(ps, r)
        agree = learned == exact
        assert agree.sum() >= len(FIXED) - 1, (r, learned, exact)
        prof = highway_profiles(CFG.library)
        np.testing.assert_array_equal(prof[learned, 0], prof[exact, 0])


def test_shipped_model_card_present():
    base = package_model_dir()
    for name in ("leader.pt", "follower.pt", "MODEL_CARD.md", "model_card.json"):
        assert (base / name).is_file(), name


def _first_obs(case):
    sc = leader_follower_scenario(case)
    w = World(sc, CFG)
    return Observation(time=0.0, ego=w.ego_state.copy(), interacting=w.states.copy(),
                       interacting_ids=w.ids)


@pytest.mark.parametrize("case", "abcd")
def test_lf_case_first_decision_learned_vs_exact(shipped, case):
    obs = _first_obs(case)
    learned = SampledLFGC(CFG, LF_ROAD, shipped).step(obs)
    exact = SampledLFGC(CFG, LF_ROAD).step(obs)
    assert learned.diagnostics.lateral_plan == exact.diagnostics.lateral_plan
    np.testing.assert_allclose(learned.first_control, exact.first_control, atol=1e-9)


# --------------------------------------------------------------------- model files
def _copy_models(tmp_path):
    base = package_model_dir()
    for name in (*MODEL_FILES.values(), "model_card.json"):  # the card holds the checksums
        shutil.copyfile(str(base / name), tmp_path / name)
    return tmp_path


def test_load_explicit_path(tmp_path, shipped, states):
    d = _copy_models(tmp_path)
    pol = LearnedPolicy.load(d, CFG, LF_ROAD)
    np.testing.assert_array_equal(pol.choose(states, 1), shipped.choose(states, 1))
    pol2 = LearnedPolicy.load(d / "leader.pt", CFG, LF_ROAD)
    np.testing.assert_array_equal(pol2.choose(states, 0), shipped.choose(states, 0))


def test_missing_model_file(tmp_path):
    _copy_models(tmp_path)
    (tmp_path / "follower.pt").unlink()
    with pytest.raises(ModelFileError) as e:
        LearnedPolicy.load(tmp_path, CFG, LF_ROAD)
    msg = str(e.value)
    assert "follower.pt" in msg and "missing" in msg and REGEN in msg
    assert isinstance(e.value, LFGCInputError)


def test_truncated_model_file(tmp_path):
    _copy_models(tmp_path)
    p = tmp_path / "leader.pt"
    data = p.read_bytes()
    p.write_bytes(data[: len(data) // 2])
    with pytest.raises(ModelFileError) as e:
        LearnedPolicy.load(tmp_path, CFG, LF_ROAD)
    msg = str(e.value)
    assert "leader.pt" in msg and "corrupted" in msg and REGEN in msg


def test_not_a_torch_file(tmp_path):
    _copy_models(tmp_path)
    (tmp_path / "leader.pt").write_text("this is not a model\n")
    with pytest.raises(ModelFileError, match="leader.pt.*corrupted or not a torch file") as e:
        LearnedPolicy.load(tmp_path, CFG, LF_ROAD)
    assert REGEN in str(e.value)


def test_wrong_role_file(tmp_path):
    _copy_models(tmp_path)
    shutil.copyfile(tmp_path / "leader.pt", tmp_path / "follower.pt")
    with pytest.raises(ModelFileError, match="follower.pt.*'leader' policy"):
        LearnedPolicy.load(tmp_path, CFG, LF_ROAD)


def test_foreign_torch_file(tmp_path):
    import torch

    _copy_models(tmp_path)
    torch.save({"weights": torch.zeros(3)}, tmp_path / "leader.pt")
    with pytest.raises(ModelFileError, match="not an lfgc-opt policy model"):
        LearnedPolicy.load(tmp_path, CFG, LF_ROAD)


def test_mismatched_configuration():
    cfg5 = LFGCConfig(library=LibraryConfig(N=5))
    with pytest.raises(ModelFileError) as e:
        LearnedPolicy.from_package(cfg5, LF_ROAD)
    msg = str(e.value)
    assert "leader.pt" in msg and REGEN in msg
    assert "trained for" in msg and "library.N=4" in msg and "library.N=5" in msg
    cfg_w = LFGCConfig(reward=RewardConfig(w_szone=50.0))
    with pytest.raises(ModelFileError, match="reward.weights"):
        LearnedPolicy.from_package(cfg_w, LF_ROAD)
    with pytest.raises(ModelFileError, match="road.lane_width=3.7.*road.lane_width=3.5"):
        LearnedPolicy.from_package(CFG, MergeRoad(lane_width=3.5))


def test_lane_end_position_is_not_part_of_the_check():
    pol = LearnedPolicy.from_package(CFG, MergeRoad(accel_lane_end=123.0, n_main_lanes=3))
    assert pol.road.accel_lane_end == 123.0
    fp = config_fingerprint(CFG, LF_ROAD)
    assert fingerprint_mismatch(fp, config_fingerprint(CFG, MergeRoad(accel_lane_end=50.0))) \
        == []


# ------------------------------------------------------------------------- training
def _synthetic_expert(states, roles):
    """Known answer: the leader speeds up fully (profile 80) when ahead of the ego and
    brakes fully (0) when behind; the follower brakes when 0-20 m behind, keeps its speed
    (profile 40) above 30 m/s and otherwise speeds up."""
    dx = states[:, 8] - states[:, 0]
    vk = states[:, 10]
    lead = np.where(dx > 0, 80, 0)
    follow = np.where((dx < 0) & (dx > -20), 0, np.where(vk > 30, 40, 80))
    out = {}
    for r, y in ((0, lead), (1, follow)):
        q = np.full((len(states), 81), -1.0)
        q[np.arange(len(states)), y] = 0.0
        out[r] = (y, q)
    return {r: out[r] for r in roles}


def test_small_dagger_learns_a_known_answer(tmp_path):
    m = train_policies(tmp_path, iterations=2, samples_per_iteration=4800, epochs=25, seed=1,
                       cfg=CFG, road=LF_ROAD, eval_samples=400, hidden=(64, 64),
                       progress=False, expert=_synthetic_expert)
    assert [h["source"] for h in m["history"]] == ["scenario family", "learner rollouts"]
    assert m["history"][1]["rollouts"]["episodes"] >= 1
    for role in ("leader", "follower"):
        fin = m["heldout_final_distribution"][role]
        assert fin["n"] > 100
        assert fin["top1"] >= 0.93, (role, fin)
    # the metric can fail: the majority-class answer scores far lower on the same states
    pol = LearnedPolicy.load(tmp_path, CFG, LF_ROAD)
    s = sample_scenario_states(400, np.random.default_rng(9), CFG, LF_ROAD)
    y = _synthetic_expert(s, (0, 1))
    for r in (0, 1):
        acc = np.mean(pol.choose(s, r) == y[r][0])
        majority = np.max(np.bincount(y[r][0])) / len(s)
        assert acc >= 0.93 and majority < 0.8, (r, acc, majority)
    assert (tmp_path / "MODEL_CARD.md").read_text().startswith("# Model card")
    assert '"fingerprint"' in (tmp_path / "model_card.json").read_text()


def test_fit_is_seeded_and_reproducible():
    rng = np.random.default_rng(0)
    X = rng.normal(size=(300, 39)).astype(np.float32)
    y = (X[:, 0] > 0).astype(int) * 80
    a = fit_network(X, y, hidden=(16,), epochs=3, seed=5)
    b = fit_network(X, y, hidden=(16,), epochs=3, seed=5)
    for k in a["state_dict"]:
        np.testing.assert_array_equal(a["state_dict"][k].numpy(), b["state_dict"][k].numpy())
    pol = policy_from_fits({0: a, 1: b}, CFG, LF_ROAD)
    assert pol.choose(sample_scenario_states(5, rng, CFG, LF_ROAD), 0).shape == (5,)
    s1 = sample_scenario_states(50, np.random.default_rng(4), CFG, LF_ROAD)
    s2 = sample_scenario_states(50, np.random.default_rng(4), CFG, LF_ROAD)
    np.testing.assert_array_equal(s1, s2)


def test_training_cli_help():
    out = subprocess.run([sys.executable, "-m", "lfgc_opt.training", "--help"],
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 0
    assert "--iterations" in out.stdout and "--samples" in out.stdout


# ------------------------------------------------------------------------------ slow
@pytest.mark.slow
@pytest.mark.parametrize("case", "abcd")
def test_paper_cases_with_learned_policy(case):
    ctrl = SampledLFGC(CFG, LF_ROAD, LearnedPolicy.from_package(CFG, LF_ROAD))
    res = run_episode(leader_follower_scenario(case), ctrl)
    assert res.outcome == "success"
    assert res.merge_slot == LF_CASES[case][1]


@pytest.mark.parametrize("backend", ["numpy", "torch"])
def test_both_roles_in_one_pass_match_the_per_role_calls(states, backend):
    pol = LearnedPolicy.from_package(CFG, LF_ROAD, backend=backend)
    lead, follow = states[:150], states[150:300]
    a_l, a_f = pol.first_controls(lead, follow)
    np.testing.assert_array_equal(a_l, pol.first_control(lead, 0))
    np.testing.assert_array_equal(a_f, pol.first_control(follow, 1))
    # unequal row counts take the per-role path
    a_l, a_f = pol.first_controls(lead[:7], follow)
    np.testing.assert_array_equal(a_l, pol.first_control(lead[:7], 0))
    with pytest.raises(LFGCInputError, match="pair state must be finite"):
        pol.first_controls(np.full((2, 11), np.nan), follow[:2])
