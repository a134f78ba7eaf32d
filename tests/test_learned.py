"""Imitation-learned leader/follower policies (lfgc_opt.learning.learned,
lfgc_opt.learning.training)."""

from __future__ import annotations

import hashlib
import json
import shutil
import subprocess
import sys
import warnings

import numpy as np
import pytest

from lfgc_opt.config import LFGCConfig, LibraryConfig, RewardConfig
from lfgc_opt.controller import Observation, SampledLFGC
from lfgc_opt.game import solve_pair_games
from lfgc_opt.learning.learned import (
    DEFAULT_EXACT_REGIONS,
    DOMAIN_FEATURES,
    LEGACY_DOMAIN,
    MODEL_FILES,
    FeatureMap,
    LearnedPolicy,
    ModelFileError,
    OutOfDomainWarning,
    config_fingerprint,
    domain_values,
    fingerprint_mismatch,
    n_features,
    package_model_dir,
    pair_features,
    pair_features_reference,
)
from lfgc_opt.learning.training import (
    REGIONS,
    fit_network,
    policy_from_fits,
    region_of,
    sample_k_lateral,
    sample_scenario_states,
    solve_both_roles,
    train_policies,
)
from lfgc_opt.policies import ExactGamePolicy, PredictorFallbackWarning
from lfgc_opt.refine.variants import default_policy
from lfgc_opt.road import MergeRoad
from lfgc_opt.sim.scenarios import LF_CASES, LF_ROAD, leader_follower_scenario
from lfgc_opt.sim.simulator import World, run_episode
from lfgc_opt.trajectories import AY, VY, Y, highway_profiles, initial_ego_state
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


@pytest.mark.parametrize("lane_width", [3.0, 3.7, 4.5])
def test_fast_features_match_reference_both_versions(states, lane_width):
    road = MergeRoad(lane_width=lane_width, accel_lane_end=LF_ROAD.accel_lane_end)
    s = states.copy()
    s[:, 9] = np.linspace(-0.3, 2.2, len(s)) * lane_width  # k anywhere across the road
    for version in (1, 2):
        fm = FeatureMap(CFG, road, version)
        assert fm.n == n_features(CFG, version) == 39 + (version - 1)
        ref = pair_features_reference(s, CFG, road, version=version)[:, fm.order]
        np.testing.assert_allclose(pair_features(s, CFG, road, version=version), ref,
                                   atol=1e-5)


def test_v2_features_are_lane_normalised(states):
    """The same states with every lateral quantity scaled by 4.4 / 3.7 on a 4.4 m road:
    all version-2 features equal except the lane-width column ((4.4 - 3.7) / 0.5 = 1.4)."""
    wide = MergeRoad(lane_width=4.4, accel_lane_end=LF_ROAD.accel_lane_end)
    s = states.copy()
    s[:, 9] = np.linspace(0.0, 1.2, len(s)) * 3.7
    scaled = s.copy()
    for col in (Y, VY, AY, 9):  # y, vy, ay of the ego; y of k
        scaled[:, col] *= 4.4 / 3.7
    a = pair_features_reference(s, CFG, LF_ROAD, version=2)
    b = pair_features_reference(scaled, CFG, wide, version=2)
    np.testing.assert_allclose(a[:, :-1], b[:, :-1], atol=1e-9)
    np.testing.assert_allclose(a[:, -1], 0.0)
    np.testing.assert_allclose(b[:, -1], 1.4)
    # version 1 is not normalised: vy / 2 differs
    v1a = pair_features_reference(s, CFG, LF_ROAD, version=1)
    v1b = pair_features_reference(scaled, CFG, wide, version=1)
    moving = np.abs(s[:, VY]) > 0.1
    assert moving.any() and not np.allclose(v1a[moving, 5], v1b[moving, 5])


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
    # lane widths outside the trained one / range (the shipped networks accept 3.0-4.5 m)
    with pytest.raises(ModelFileError, match=r"trained for road.lane_width=.*this "
                                             r"configuration has road.lane_width=5\b"):
        LearnedPolicy.from_package(CFG, MergeRoad(lane_width=5.0))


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
    m = train_policies(tmp_path, iterations=2, samples_per_iteration=4800, epochs=40, seed=1,
                       cfg=CFG, road=LF_ROAD, eval_samples=400, hidden=(64, 64),
                       progress=False, expert=_synthetic_expert)
    assert [h["source"] for h in m["history"]] == ["scenario family", "learner rollouts"]
    assert m["history"][1]["rollouts"]["episodes"] >= 1
    for role in ("leader", "follower"):
        fin = m["heldout_final_distribution"][role]
        assert fin["n"] > 100
        assert fin["top1"] >= 0.93, (role, fin)
    # the metric can fail: the majority-class answer scores far lower on the same states
    # (the networks alone: the exact-game fallbacks would answer with the real game, not
    # with the synthetic expert)
    pol = LearnedPolicy.load(tmp_path, CFG, LF_ROAD, ood="network", exact_regions=())
    s = sample_scenario_states(400, np.random.default_rng(9), CFG, LF_ROAD)
    y = _synthetic_expert(s, (0, 1))
    for r in (0, 1):
        acc = np.mean(pol.choose(s, r) == y[r][0])
        majority = np.max(np.bincount(y[r][0])) / len(s)
        assert acc >= 0.93 and majority < 0.8, (r, acc, majority)
    card_md = (tmp_path / "MODEL_CARD.md").read_text()
    assert card_md.startswith("# Model card") and "per region" in card_md
    card = json.loads((tmp_path / "model_card.json").read_text())
    assert "fingerprint" in card
    # contract: the card holds the SHA-256 of each weight file
    for name in ("leader.pt", "follower.pt"):
        assert card["sha256"][name] == hashlib.sha256((tmp_path / name).read_bytes()).hexdigest()
    # the recorded domain: lane widths inside the trained range, k across the road
    lo, hi = card["domain"]["lane_width"]
    assert 3.0 <= lo < 3.7 < hi <= 4.5 and card["fingerprint"]["road.lane_width_range"] == [
        3.0, 4.5]
    y_lo, y_hi = card["domain"]["y_k_lanes"]
    assert y_lo < 0.1 and y_hi > 1.9
    assert set(card["heldout_per_region"]["leader"]) >= {"straddling", "target lane"}
    # lane-normalised networks load on any lane width of the range, not outside it
    for w in (3.0, 4.5):
        pol_w = LearnedPolicy.load(tmp_path, CFG, MergeRoad(lane_width=w))
        assert pol_w.feature_version == 2 and pol_w.domain == card["domain"]
    with pytest.raises(ModelFileError, match="road.lane_width"):
        LearnedPolicy.load(tmp_path, CFG, MergeRoad(lane_width=4.6))


def test_regions_of_the_lateral_position():
    """3.7 m lanes, 2 m wide vehicles: the marking at 1.85 m, footprint half width 1 m."""
    y = np.array([0.0, 0.85, 0.86, 1.85, 2.84, 2.85, 3.7, 5.55, 5.56])
    ps = np.zeros((len(y), 11))
    ps[:, 9] = y
    names = [REGIONS[i] for i in region_of(ps, np.full(len(y), 3.7), 1.0)]
    assert names == ["acceleration lane", "acceleration lane", "straddling", "straddling",
                     "straddling", "target lane", "target lane", "target lane",
                     "beyond target lane"]


def test_wide_lateral_sampling_covers_the_road():
    y = sample_k_lateral(20000, np.random.default_rng(0), 4.0) / 4.0
    assert -0.36 < y.min() < -0.3 and 2.1 < y.max() < 2.21
    assert 0.2 < np.mean(np.abs(y - 0.5) < 0.25) < 0.35  # about a quarter over the marking
    assert 0.3 < np.mean(np.abs(y - 1.0) < 0.15) < 0.5  # within 0.6 m of the lane centre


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
    out = subprocess.run([sys.executable, "-m", "lfgc_opt.learning.training", "--help"],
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


# ------------------------------------------------------------ out-of-domain fallback
def _constant_models(choice: int, version: int = 2, domain=None):
    """Models whose network always answers ``choice`` (zero weights, one-hot bias)."""
    nf = n_features(CFG, version)
    b = np.zeros(81)
    b[choice] = 1.0
    m = {"_weights": [np.zeros((nf, 4)), np.zeros((4, 81))], "_biases": [np.zeros(4), b],
         "feature_version": version, "domain": domain}
    return {"leader": dict(m), "follower": dict(m)}


def _mixed_batch():
    """Rows 0-3 plain target-lane states (in every domain); rows 4-7 the same with k
    straddling the marking (y = 2.0 m on 3.7 m lanes); rows 8-9 with k at a standstill."""
    base = np.array([_pair(*row) for row in FIXED[:4]])
    straddle = base.copy()
    straddle[:, 9] = 2.0
    stopped = base[:2].copy()
    stopped[:, 10] = 0.0
    return np.concatenate([base, straddle, stopped])


def test_out_of_domain_rows_answered_by_the_exact_game():
    """A network that always answers 80 (full acceleration) with the domain of the
    lane-centre networks: rows outside it get exactly the game's answer, the others 80."""
    pol = LearnedPolicy(CFG, LF_ROAD, _constant_models(80, domain=LEGACY_DOMAIN))
    ps = _mixed_batch()
    inside = pol.in_domain(ps)
    np.testing.assert_array_equal(inside, [True] * 4 + [False] * 6)
    exact = ExactGamePolicy(CFG, LF_ROAD)
    prof = highway_profiles(CFG.library)
    for r in (0, 1):
        pol.reset_diagnostics()
        want = exact.choose(ps[~inside], r)
        assert np.any(want != 80)  # the fallback is visible in the answers
        got = pol.choose(ps, r)
        np.testing.assert_array_equal(got[inside], 80)
        np.testing.assert_array_equal(got[~inside], want)
        d = pol.diagnostics
        assert d["rows"] == 10 and d["out_of_domain_rows"] == 6
        assert d["outside"]["y_k_lanes"] == 4 and d["outside"]["v_k"] == 2
        assert d["exact_seconds"] > 0
    # the controller's batched path splits the same way
    pol.reset_diagnostics()
    al, af = pol.first_controls(ps, ps[::-1])
    np.testing.assert_array_equal(al[inside], prof[80, 0])
    np.testing.assert_array_equal(al[~inside], prof[exact.choose(ps[~inside], 0), 0])
    np.testing.assert_array_equal(af[::-1][~inside],
                                  prof[exact.choose(ps[~inside], 1), 0])
    assert pol.diagnostics["out_of_domain_rows"] == 12
    # ood="network" answers every row by the network
    raw = LearnedPolicy(CFG, LF_ROAD, _constant_models(80, domain=LEGACY_DOMAIN),
                        ood="network")
    np.testing.assert_array_equal(raw.choose(ps, 0), 80)
    assert raw.diagnostics["out_of_domain_rows"] == 0


def test_out_of_domain_warning_once_per_policy():
    pol = LearnedPolicy(CFG, LF_ROAD, _constant_models(80, domain=LEGACY_DOMAIN))
    ps = _mixed_batch()
    with pytest.warns(OutOfDomainWarning, match="y_k_lanes.*exact game"):
        pol.choose(ps, 0)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        pol.choose(ps, 1)  # counted, not warned again
        pol.choose(ps[:4], 0)  # in the domain: nothing to warn about
    assert pol.diagnostics["out_of_domain_rows"] == 12


def test_files_without_a_domain_get_the_legacy_domain():
    pol = LearnedPolicy(CFG, LF_ROAD, _constant_models(80, version=1, domain=None))
    assert pol.domain == LEGACY_DOMAIN and pol.feature_version == 1
    assert not pol.in_domain(_mixed_batch()[4:]).any()


def test_road_lane_width_outside_the_domain_sends_every_row_to_the_game():
    dom = dict(LEGACY_DOMAIN)
    road = MergeRoad(lane_width=4.2, accel_lane_end=LF_ROAD.accel_lane_end)
    pol = LearnedPolicy(CFG, road, _constant_models(80, domain=dom))
    ps = _mixed_batch()[:4]
    ps[:, 9] = 4.2
    assert not pol.in_domain(ps).any()
    with pytest.warns(OutOfDomainWarning, match="lane_width"):
        got = pol.choose(ps, 1)
    np.testing.assert_array_equal(got, ExactGamePolicy(CFG, road).choose(ps, 1))
    assert pol.diagnostics["outside"]["lane_width"] == 4


def test_domain_bounds_are_checked_per_quantity():
    """Each quantity just inside / outside its recorded range (plus the 2 % margin)."""
    dom = {n: [0.0, 1.0] for n in DOMAIN_FEATURES}
    dom.update(dx=[-50.0, 50.0], d_end=[0.0, 150.0], v_ego=[5.0, 30.0], v_k=[8.0, 30.0],
               y_ego_lanes=[0.0, 1.0], y_k_lanes=[0.5, 1.5], vy_ego_lanes=[-1.0, 1.0],
               lane_width=[3.7, 3.7])
    pol = LearnedPolicy(CFG, LF_ROAD, _constant_models(80, domain=dom))
    row = _pair(LF_ROAD.accel_lane_end - 100.0, 20.0, 10.0, 20.0)
    assert pol.in_domain(row[None])[0]
    vals = domain_values(row[None], LF_ROAD)[0]
    np.testing.assert_allclose(vals, [10.0, 100.0, 0.0, 1.0, 20.0, 0.0, 20.0])
    for col, inside, outside in ((10, 30.4, 30.5), (2, 30.4, 30.6), (9, 5.6, 5.7)):
        a, b = row.copy(), row.copy()
        a[col], b[col] = inside, outside  # margins: 0.44 m/s, 0.5 m/s, 0.02 lanes
        assert pol.in_domain(a[None])[0] and not pol.in_domain(b[None])[0], col


# --------------------------------------------------------- lane-width fingerprints
def test_lane_width_range_fingerprint():
    fp = config_fingerprint(CFG, LF_ROAD, lane_width_range=(3.0, 4.5))
    assert "road.lane_width" not in fp and fp["road.lane_width_range"] == [3.0, 4.5]
    for w in (3.0, 3.5, 4.0, 4.5):
        assert fingerprint_mismatch(fp, config_fingerprint(CFG, MergeRoad(lane_width=w))) \
            == []
    diff = fingerprint_mismatch(fp, config_fingerprint(CFG, MergeRoad(lane_width=4.6)))
    assert diff == [("road.lane_width", [3.0, 4.5], 4.6)]
    # a single trained width still has to match exactly
    fp1 = config_fingerprint(CFG, LF_ROAD)
    assert fingerprint_mismatch(fp1, config_fingerprint(CFG, MergeRoad(lane_width=4.0)))


# ----------------------------------------------------- no silent predictor swap (#12)
def test_auto_policy_warns_when_the_networks_do_not_apply():
    road = MergeRoad(lane_width=5.0)  # outside every trained lane width
    with pytest.warns(PredictorFallbackWarning,
                      match=r"road\.lane_width.*exact game.*0\.3 s per controller step.*"
                            r"policy='exact'") as rec:
        pol, desc = default_policy(CFG, road, "auto")
    assert isinstance(pol, ExactGamePolicy) and "exact game" in desc
    assert len(rec) == 1
    with pytest.raises(ModelFileError, match="road.lane_width"):
        default_policy(CFG, road, "learned")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        pol, _ = default_policy(CFG, road, "exact")  # an explicit choice: no warning
    assert isinstance(pol, ExactGamePolicy)


def test_make_policy_auto_warns_too():
    from lfgc_opt.experiments.paper import make_policy

    with pytest.warns(PredictorFallbackWarning, match="50x slower"):
        pol = make_policy("auto", CFG, MergeRoad(lane_width=5.0))
    assert isinstance(pol, ExactGamePolicy)


def test_exact_regions_inside_the_domain():
    """A region the training marked as too inaccurate (here: straddling) goes to the game
    even inside the domain; exact_regions=() trusts the network there."""
    wide = {n: [-np.inf, np.inf] for n in DOMAIN_FEATURES}
    wide["lane_width"] = [3.0, 4.5]
    models = _constant_models(80, domain=wide)
    models["leader"]["exact_regions"] = ["straddling"]
    pol = LearnedPolicy(CFG, LF_ROAD, models)
    assert pol.exact_regions == ("straddling",)
    ps = _mixed_batch()  # rows 4-7 straddle (y = 2.0 m), the rest at the lane centre
    np.testing.assert_array_equal(pol.in_domain(ps), [True] * 4 + [False] * 4 + [True] * 2)
    with pytest.warns(OutOfDomainWarning, match="exact_region"):
        got = pol.choose(ps, 0)
    np.testing.assert_array_equal(got[4:8], ExactGamePolicy(CFG, LF_ROAD).choose(ps[4:8], 0))
    np.testing.assert_array_equal(np.delete(got, range(4, 8)), 80)
    assert pol.diagnostics["outside"]["exact_region"] == 4
    trusting = LearnedPolicy(CFG, LF_ROAD, models, exact_regions=())
    assert trusting.in_domain(ps).all()
    with pytest.raises(LFGCInputError, match="unknown exact_regions"):
        LearnedPolicy(CFG, LF_ROAD, models, exact_regions=("shoulder",))


# ------------------------------------------- the shipped (this checkout's) networks
REPO_MODELS = __import__("pathlib").Path(__file__).resolve().parents[1] / "models"


def test_shipped_models_record_domain_checksums_and_lane_range():
    """The networks in this checkout's models/ (what installs as lfgc_opt.models)."""
    card = json.loads((REPO_MODELS / "model_card.json").read_text())
    for name in ("leader.pt", "follower.pt"):
        digest = hashlib.sha256((REPO_MODELS / name).read_bytes()).hexdigest()
        assert card["sha256"][name] == digest, name
    dom = card["domain"]
    assert dom["lane_width"] == [3.0, 4.5]
    assert dom["y_k_lanes"][0] <= -0.3 and dom["y_k_lanes"][1] >= 2.1
    assert dom["v_k"][0] < 0.5 and dom["v_k"][1] == 35.0 and dom["v_ego"] == [0.0, 35.0]
    for w in (3.0, 3.7, 4.5):
        pol = LearnedPolicy.load(REPO_MODELS, CFG, MergeRoad(lane_width=w))
        # deployed default: the marked regions that DEFAULT_EXACT_REGIONS keeps
        assert pol.feature_version == 2 and pol.exact_regions == tuple(
            r for r in card["exact_regions"] if r in DEFAULT_EXACT_REGIONS)
        assert pol.exact_regions == ("straddling",)
        row = _pair(100.0, 25.0, -20.0, 25.0, lane_y=w)  # lane centre: the network
        assert pol.in_domain(row[None])[0]
    # every region below the agreement threshold is marked for the exact game
    for region in ("straddling", "acceleration lane"):
        vals = [card["heldout_per_region"][r][region]["all"]["first_control_agreement"]
                for r in ("leader", "follower")]
        assert (region in card["exact_regions"]) == (min(vals) < card["region_min_agreement"])


def test_auto_uses_the_networks_on_4_m_lanes(monkeypatch):
    """#12: a 4 m lane road gets the fast path, with no warning."""
    from lfgc_opt.learning.learned import MODEL_DIR_ENV

    monkeypatch.setenv(MODEL_DIR_ENV, str(REPO_MODELS))
    with warnings.catch_warnings():
        warnings.simplefilter("error", PredictorFallbackWarning)
        pol, desc = default_policy(CFG, MergeRoad(lane_width=4.0), "auto")
    assert isinstance(pol, LearnedPolicy) and desc.startswith("learned")


def test_exact_regions_from_the_environment(monkeypatch):
    from lfgc_opt.learning.learned import EXACT_REGIONS_ENV

    models = _constant_models(80, domain=LEGACY_DOMAIN)
    models["leader"]["exact_regions"] = ["straddling", "acceleration lane"]
    monkeypatch.setenv(EXACT_REGIONS_ENV, "none")
    assert LearnedPolicy(CFG, LF_ROAD, models).exact_regions == ()
    monkeypatch.setenv(EXACT_REGIONS_ENV, "straddling")
    assert LearnedPolicy(CFG, LF_ROAD, models).exact_regions == ("straddling",)
    # an explicit argument wins over the environment
    assert LearnedPolicy(CFG, LF_ROAD, models, exact_regions=()).exact_regions == ()
