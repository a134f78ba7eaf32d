"""Tests of lfgc_opt.estimator: the two-mode role filter (eqs. (17)-(19)
`eq:belief_update_orignal`-`eq:belief_update`)."""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st

from lfgc_opt.config import EstimatorConfig
from lfgc_opt.estimator import MODES, RoleEstimator
from lfgc_opt.validation import LFGCInputError

LEADER_PRED = np.array([100.0, 27.0])
FOLLOWER_PRED = np.array([96.0, 23.0])
X_PRED = np.stack([LEADER_PRED, FOLLOWER_PRED])


def _valid(mu, floor=0.0):
    mu = np.asarray(mu)
    assert mu.shape == (2,)
    assert np.all(np.isfinite(mu))
    assert np.all((mu >= 0.0) & (mu <= 1.0))
    assert mu.sum() == pytest.approx(1.0, abs=1e-12)


# ---------------------------------------------------------------- filterpy conventions
def test_defaults_and_filterpy_attributes():
    est = RoleEstimator()
    assert MODES == ("leader", "follower")
    np.testing.assert_allclose(est.mu, [0.5, 0.5])
    np.testing.assert_array_equal(est.M, np.eye(2))
    np.testing.assert_array_equal(est.likelihood, [1.0, 1.0])
    np.testing.assert_allclose(est.W, np.diag([4.0, 2.25]))
    assert est.p_leader == pytest.approx(0.5)
    est = RoleEstimator(EstimatorConfig(prior_leader=0.7, switch_probability=0.1))
    np.testing.assert_allclose(est.mu, [0.7, 0.3])
    np.testing.assert_allclose(est.M, [[0.9, 0.1], [0.1, 0.9]])


def test_single_update_hand_numbers():
    """mu_l ~ N(r_l; 0, W) mu_l: with r_L = 0, r_F = (4, 4), W = diag(4, 2.25)
    the likelihood ratio is exp(0.5 (16/4 + 16/2.25))."""
    est = RoleEstimator(EstimatorConfig(min_probability=0.0))
    est.predict(X_PRED)
    mu = est.update(LEADER_PRED)
    d2 = 16 / 4 + 16 / 2.25
    p = 1.0 / (1.0 + math.exp(-0.5 * d2))
    np.testing.assert_allclose(mu, [p, 1 - p], rtol=1e-12)
    norm = 1.0 / (2 * math.pi * math.sqrt(4 * 2.25))
    np.testing.assert_allclose(est.likelihood, [norm, norm * math.exp(-0.5 * d2)], rtol=1e-12)
    np.testing.assert_allclose(est.log_likelihood, np.log(est.likelihood), rtol=1e-12)


def test_mode_transition_mixes_before_the_update():
    M = np.array([[0.8, 0.2], [0.3, 0.7]])
    est = RoleEstimator(EstimatorConfig(min_probability=0.0), mu=[0.6, 0.4], M=M)
    est.predict(X_PRED)
    np.testing.assert_allclose(est.mu, M.T @ [0.6, 0.4], rtol=1e-12)  # [0.6, 0.4]
    z = np.array([98.0, 25.0])  # equidistant: no information
    np.testing.assert_allclose(est.update(z), M.T @ [0.6, 0.4], rtol=1e-12)


# ------------------------------------------------------------------------ convergence
@pytest.mark.parametrize(("true_role", "pred"), [(0, LEADER_PRED), (1, FOLLOWER_PRED)])
def test_converges_to_the_true_role(true_role, pred):
    rng = np.random.default_rng(42)
    est = RoleEstimator()
    history = []
    for _ in range(5):
        est.predict(X_PRED)
        z = pred + rng.normal(scale=[0.3, 0.2])
        history.append(est.update(z)[true_role])
    assert history[0] > 0.9
    assert history[2] > 0.999 - 1e-6
    assert est.mu[true_role] == pytest.approx(1.0, abs=2e-4)
    # monotone towards the true role (up to rounding once it sits on the floor)
    assert np.all(np.diff(history) >= -1e-9)


def test_recovers_after_switching_because_of_the_floor():
    est = RoleEstimator()
    for _ in range(10):
        est.predict(X_PRED)
        est.update(LEADER_PRED)
    assert est.p_leader > 0.999
    for _ in range(3):
        est.predict(X_PRED)
        est.update(FOLLOWER_PRED)
    assert est.p_leader < 0.01


def test_without_floor_a_role_can_become_negligible_but_stays_valid():
    est = RoleEstimator(EstimatorConfig(min_probability=0.0))
    for _ in range(50):
        est.predict(X_PRED)
        mu = est.update(LEADER_PRED + 0.0)
        _valid(mu)
    assert est.mu[1] < 1e-100


def test_update_before_predict_raises():
    est = RoleEstimator()
    with pytest.raises(RuntimeError, match="before predict"):
        est.update(LEADER_PRED)
    est.predict(X_PRED)
    est.update(LEADER_PRED)
    with pytest.raises(RuntimeError, match="before predict"):  # one update per predict
        est.update(LEADER_PRED)


# ----------------------------------------------------------------- robustness (hypothesis)
huge = st.one_of(
    st.floats(-1e300, 1e300, allow_nan=False),
    st.sampled_from([1e300, -1e300, 1e308, -1e308, 0.0, 1e-300]),
)


@settings(max_examples=300, deadline=None)
@given(
    x_pred=st.lists(huge, min_size=4, max_size=4),
    z=st.lists(huge, min_size=2, max_size=2),
    prior=st.floats(0.0, 1.0),
    floor=st.floats(1e-6, 0.25),
    steps=st.integers(1, 3),
)
@example(x_pred=[0.0, 0.0, 0.0, 0.0], z=[1e300, -1e300], prior=0.5, floor=1e-4, steps=1)
@example(x_pred=[1e308, 0.0, -1e308, 0.0], z=[-1e308, 1e308], prior=0.3, floor=1e-4, steps=2)
@example(x_pred=[5.0, 1.0, 5.0, 1.0], z=[5.0, 1.0], prior=1.0, floor=1e-4, steps=1)
@pytest.mark.filterwarnings("ignore::RuntimeWarning")
def test_stays_a_valid_distribution_for_any_residual(x_pred, z, prior, floor, steps):
    """With a probability floor (the default configuration) mu stays a distribution."""
    est = RoleEstimator(EstimatorConfig(prior_leader=prior, min_probability=floor))
    for _ in range(steps):
        est.predict(np.reshape(x_pred, (2, 2)))
        mu = est.update(np.array(z))
        _valid(mu)
        assert np.all(np.isfinite(est.log_likelihood))
        assert np.all(est.likelihood >= 0) and np.all(np.isfinite(est.likelihood))
        # the floor keeps both roles alive (up to the renormalisation, see the xfail below)
        assert mu.min() >= floor / (1 + floor) - 1e-15


@settings(max_examples=100, deadline=None)
@given(
    x_pred=st.lists(st.floats(-50.0, 50.0), min_size=4, max_size=4),
    z=st.lists(st.floats(-50.0, 50.0), min_size=2, max_size=2),
    prior=st.floats(0.0, 1.0),
)
def test_stays_a_valid_distribution_without_floor_for_moderate_residuals(x_pred, z, prior):
    """Realistic residuals (< 100 m, < 100 m/s); the general case is the xfail below."""
    est = RoleEstimator(EstimatorConfig(prior_leader=prior, min_probability=0.0))
    for _ in range(2):
        est.predict(np.reshape(x_pred, (2, 2)))
        _valid(est.update(np.array(z)))


@settings(max_examples=100, deadline=None)
@given(
    x_pred=st.lists(huge, min_size=4, max_size=4),
    z=st.lists(huge, min_size=2, max_size=2),
    prior=st.floats(0.0, 1.0),
)
@example(x_pred=[0.0, 0.0, 0.0, 0.0], z=[1e300, 0.0], prior=0.3)
@example(x_pred=[1e308, 0.0, -1e308, 0.0], z=[-1e308, 1e308], prior=0.3)
@pytest.mark.filterwarnings("ignore::RuntimeWarning")
def test_stays_a_valid_distribution_without_floor_for_any_residual(x_pred, z, prior):
    est = RoleEstimator(EstimatorConfig(prior_leader=prior, min_probability=0.0))
    for _ in range(2):
        est.predict(np.reshape(x_pred, (2, 2)))
        _valid(est.update(np.array(z)))


@settings(max_examples=100, deadline=None)
@given(pred=st.lists(st.floats(-1e6, 1e6), min_size=2, max_size=2),
       dz=st.lists(st.floats(-1e3, 1e3), min_size=2, max_size=2),
       prior=st.floats(0.01, 0.99))
def test_equal_predictions_leave_the_belief_unchanged(pred, dz, prior):
    est = RoleEstimator(EstimatorConfig(prior_leader=prior, min_probability=0.0))
    est.predict(np.array([pred, pred]))
    mu = est.update(np.array(pred) + np.array(dz))
    np.testing.assert_allclose(mu, [prior, 1 - prior], rtol=1e-9)


@pytest.mark.filterwarnings("ignore::RuntimeWarning")
@pytest.mark.parametrize("z", [[1e300, 0.0], [0.0, -1e200], [1e9, 1e9]])
def test_equal_predictions_leave_the_belief_unchanged_for_huge_residuals(z):
    est = RoleEstimator(EstimatorConfig(prior_leader=0.3))
    est.predict(np.zeros((2, 2)))
    np.testing.assert_allclose(est.update(np.array(z)), [0.3, 0.7], rtol=1e-9)


@settings(max_examples=50, deadline=None)
@given(z=st.lists(st.floats(-1e300, 1e300), min_size=2, max_size=2))
@example(z=[100.0, 27.0])
@example(z=[1e300, -1e300])
def test_floor_min_probability_is_respected(z):
    est = RoleEstimator()  # min_probability = 1e-4
    for _ in range(3):
        est.predict(X_PRED)
        mu = est.update(np.array(z))
        assert mu.min() >= est.cfg.min_probability


def test_degenerate_prior_is_warning_free():
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        est = RoleEstimator(EstimatorConfig(prior_leader=1.0, min_probability=0.0))
        est.predict(X_PRED)
        mu = est.update(FOLLOWER_PRED)
    np.testing.assert_array_equal(mu, [1.0, 0.0])


def test_extreme_residual_is_warning_free():
    est = RoleEstimator()
    est.predict(np.array([[-1e308, 0.0], [1e308, 0.0]]))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        mu = est.update(np.array([1e308, 0.0]))
    _valid(mu)


@pytest.mark.filterwarnings("ignore:divide by zero:RuntimeWarning")
def test_degenerate_prior_values():
    est = RoleEstimator(EstimatorConfig(prior_leader=1.0, min_probability=0.0))
    est.predict(X_PRED)
    np.testing.assert_array_equal(est.update(FOLLOWER_PRED), [1.0, 0.0])
    est = RoleEstimator(EstimatorConfig(prior_leader=1.0))  # the floor revives the follower
    est.predict(X_PRED)
    assert est.update(FOLLOWER_PRED)[1] > 0.0


# ----------------------------------------------------------------------------- errors
@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_non_finite_observation_raises_naming_the_field(bad):
    est = RoleEstimator()
    est.predict(X_PRED)
    with pytest.raises(LFGCInputError, match=r"RoleEstimator\.update z must be finite, got .*"
                       + ("nan" if np.isnan(bad) else "inf")):
        est.update(np.array([100.0, bad]))


def test_non_finite_prediction_raises_naming_the_field():
    est = RoleEstimator()
    with pytest.raises(LFGCInputError, match=r"RoleEstimator\.predict x_pred must be finite"):
        est.predict(np.array([[np.nan, 1.0], [2.0, 3.0]]))
    with pytest.raises(LFGCInputError, match=r"x_pred must have shape \(2, 2\), got \(2, 3\)"):
        est.predict(np.zeros((2, 3)))


@pytest.mark.parametrize(
    "M",
    [
        [[0.5, 0.6], [0.0, 1.0]],  # row sums 1.1
        [[1.2, -0.2], [0.0, 1.0]],  # negative entry
        [[0.5, 0.5], [0.5, 0.5], [0.0, 1.0]],  # not 2 x 2
        [[0.5, 0.5], [0.4, 0.4]],
    ],
)
def test_M_must_be_row_stochastic(M):
    with pytest.raises(LFGCInputError, match=r"RoleEstimator\.M must be 2x2 row-stochastic"):
        RoleEstimator(M=np.array(M))


def test_M_nan_and_mu_W_validation():
    with pytest.raises(LFGCInputError, match=r"RoleEstimator\.M must be finite, got .*nan"):
        RoleEstimator(M=np.array([[np.nan, 0.5], [0.5, 0.5]]))
    with pytest.raises(LFGCInputError, match=r"RoleEstimator\.mu must be a 2-vector summing to 1"):
        RoleEstimator(mu=[0.6, 0.6])
    with pytest.raises(LFGCInputError, match=r"RoleEstimator\.mu must be a 2-vector summing to 1"):
        RoleEstimator(mu=[1.2, -0.2])
    with pytest.raises(LFGCInputError, match=r"RoleEstimator\.W must be symmetric positive def"):
        RoleEstimator(W=np.diag([1.0, -1.0]))
    # a row-stochastic, non-symmetric M is accepted; its (column-stochastic) transpose is not
    M = np.array([[0.9, 0.1], [0.2, 0.8]])
    np.testing.assert_array_equal(RoleEstimator(M=M).M, M)
    with pytest.raises(LFGCInputError, match=r"row-stochastic, got \[\[0\.9, 0\.2\]"):
        RoleEstimator(M=M.T)


@pytest.mark.parametrize(
    ("kwargs", "pattern"),
    [
        ({"sigma_x": 0.0}, r"EstimatorConfig\.sigma_x must be > 0, got 0\.0"),
        ({"sigma_v": -1.0}, r"EstimatorConfig\.sigma_v must be > 0, got -1\.0"),
        ({"prior_leader": 1.5}, r"prior_leader must lie in \[0\.0, 1\.0\], got 1\.5"),
        ({"min_probability": 0.3}, r"min_probability must lie in \[0\.0, 0\.25\], got 0\.3"),
        ({"switch_probability": float("nan")}, r"switch_probability must be a finite number"),
    ],
)
def test_estimator_config_validation(kwargs, pattern):
    with pytest.raises(LFGCInputError, match=pattern):
        EstimatorConfig(**kwargs)


def test_default_filters_share_the_configured_model_but_not_the_belief():
    cfg = EstimatorConfig(sigma_x=3.0, sigma_v=0.5, prior_leader=0.3)
    a, b = RoleEstimator(cfg), RoleEstimator(cfg)
    explicit = RoleEstimator(cfg, W=np.diag([9.0, 0.25]), mu=[0.3, 0.7], M=np.eye(2))
    np.testing.assert_array_equal(a.W, explicit.W)
    np.testing.assert_allclose(a.mu, explicit.mu)
    for est in (a, explicit):
        est.predict(X_PRED)
        est.update(LEADER_PRED)
    np.testing.assert_allclose(a.mu, explicit.mu, rtol=1e-12)
    np.testing.assert_allclose(b.mu, [0.3, 0.7])  # b's belief untouched by a's update
    with pytest.raises(ValueError):
        a.W[0, 0] = 1.0  # the shared matrices are read-only
