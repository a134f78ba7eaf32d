"""Online estimation of an interacting vehicle's role (Sec. IV-A, eqs. (17)-(19)
`eq:belief_update_orignal`-`eq:belief_update`).

A two-mode, IMM-like Bayesian filter with filterpy's names (filterpy itself is not used:
a filterpy IMM was measured and not adopted, docs/design.md "filterpy"): ``mu`` holds the
mode probabilities [P(leader), P(follower)], ``M`` the row-stochastic mode transition
matrix (``M[i, j]`` = P(i -> j); identity in the paper), ``likelihood`` the last
likelihoods.

    predict(x_pred):  store the state predicted under each role for the next
                      observation, f(s_{t-1}, u^0_{t-1}, u*_l(s_{t-1})), and mix
                      mu <- M^T mu (the sum over pi_lk of eq. (17)
                      `eq:belief_update_orignal`);
    update(z):        r_l = z - x_pred[l] (eq. (18), after `eq:belief_update_orignal`),
                      mu_l <- N(r_l; 0, W) mu_l / c (eq. (17) `eq:belief_update_orignal`,
                      or eq. (19) `eq:belief_update` with M = I).

Everything is computed in log space, so an extreme residual can neither produce NaN nor
push a probability to exactly 0 or 1; a floor ``min_probability`` keeps a role that
looked impossible once recoverable.
"""

from __future__ import annotations

import functools

import numpy as np

from .config import EstimatorConfig
from .validation import LFGCInputError, require_finite

MODES = ("leader", "follower")
_D2_CAP = 1e200


def _logsumexp(a, axis=None):
    m = np.max(a, axis=axis, keepdims=True)
    m = np.where(np.isfinite(m), m, 0.0)
    with np.errstate(divide="ignore"):  # all entries -inf -> -inf (probability 0), intended
        out = m + np.log(np.sum(np.exp(a - m), axis=axis, keepdims=True))
    return np.squeeze(out, axis=axis) if axis is not None else out.item()


class RoleEstimator:
    """P(sigma = leader), P(sigma = follower) for one interacting vehicle.

    ``W`` is the residual covariance (d x d); by default diag(sigma_x^2, sigma_v^2) on the
    vehicle's [x, v] from :class:`~lfgc_opt.config.EstimatorConfig`.
    """

    def __init__(self, cfg: EstimatorConfig | None = None, *, mu=None, M=None, W=None):
        cfg = cfg or EstimatorConfig()
        self.cfg = cfg
        if mu is None and M is None and W is None:
            # The configured matrices are valid by construction of the (validated) config;
            # their factorisations are shared (the controller creates one filter per
            # vehicle it meets).
            self.M, self.W, self._W_inv, self._log_norm, log_mu = _default_model(cfg)
            self.log_mu = log_mu.copy()
        else:
            self._set_model(cfg, mu, M, W)
        self.likelihood = np.ones(2)
        self.log_likelihood = np.zeros(2)
        self.x_pred: np.ndarray | None = None

    def _set_model(self, cfg, mu, M, W) -> None:
        mu = np.array([cfg.prior_leader, 1 - cfg.prior_leader]) if mu is None else mu
        mu = require_finite("RoleEstimator.mu", mu)
        if mu.shape != (2,) or np.any(mu < 0) or not np.isclose(mu.sum(), 1.0):
            raise LFGCInputError(f"RoleEstimator.mu must be a 2-vector summing to 1, got {mu}")
        p = cfg.switch_probability
        M = np.array([[1 - p, p], [p, 1 - p]]) if M is None else M
        M = require_finite("RoleEstimator.M", M)
        if M.shape != (2, 2) or np.any(M < 0) or not np.allclose(M.sum(axis=1), 1.0):
            raise LFGCInputError(f"RoleEstimator.M must be 2x2 row-stochastic, got {M.tolist()}")
        W = np.diag([cfg.sigma_x**2, cfg.sigma_v**2]) if W is None else W
        W = require_finite("RoleEstimator.W", np.atleast_2d(W))
        if W.shape[0] != W.shape[1] or np.any(np.linalg.eigvalsh(W) <= 0):
            raise LFGCInputError(f"RoleEstimator.W must be symmetric positive definite, got {W}")
        self.M = M
        self.W = W
        self._W_inv = np.linalg.inv(W)
        self._log_norm = -0.5 * (W.shape[0] * np.log(2 * np.pi) + np.linalg.slogdet(W)[1])
        with np.errstate(divide="ignore"):
            self.log_mu = np.log(mu)

    @property
    def mu(self) -> np.ndarray:
        return np.exp(self.log_mu)

    @property
    def p_leader(self) -> float:
        return float(self.mu[0])

    def predict(self, x_pred) -> None:
        """Store the role-conditioned predictions ``(2, d)`` and apply the mode transition."""
        x_pred = require_finite("RoleEstimator.predict x_pred", x_pred)
        if x_pred.shape != (2, self.W.shape[0]):
            raise LFGCInputError(
                f"x_pred must have shape (2, {self.W.shape[0]}), got {x_pred.shape}"
            )
        self.x_pred = x_pred
        with np.errstate(divide="ignore"):
            log_M = np.log(self.M)
        self.log_mu = _logsumexp(self.log_mu[:, None] + log_M, axis=0)

    def update(self, z) -> np.ndarray:
        """Bayes update with observation ``z`` (d,); returns the new ``mu``."""
        if self.x_pred is None:
            raise RuntimeError("RoleEstimator.update called before predict(x_pred)")
        z = require_finite("RoleEstimator.update z", z)
        with np.errstate(over="ignore", invalid="ignore"):
            r = z[None, :] - self.x_pred
            d2 = np.einsum("li,ij,lj->l", r, self._W_inv, r)
        d2 = np.clip(np.nan_to_num(d2, nan=_D2_CAP, posinf=_D2_CAP), 0.0, _D2_CAP)
        self.log_likelihood = self._log_norm - 0.5 * d2
        with np.errstate(under="ignore"):
            self.likelihood = np.exp(self.log_likelihood)
        # Only likelihood ratios matter: shifting by the max keeps the prior's digits when
        # both likelihoods are astronomically small (equal residuals leave mu unchanged).
        post = self.log_mu + (self.log_likelihood - self.log_likelihood.max())
        post = post - _logsumexp(post)
        floor = self.cfg.min_probability
        if floor > 0:
            # Two modes: clipping to [floor, 1 - floor] keeps the sum at 1 exactly.
            post = np.log(np.clip(np.exp(post), floor, 1.0 - floor))
        self.log_mu = post
        self.x_pred = None
        return self.mu


@functools.lru_cache(maxsize=16)
def _default_model(cfg: EstimatorConfig):
    """(M, W, W^-1, log normaliser, log prior) of the configured filter (read-only)."""
    est = RoleEstimator.__new__(RoleEstimator)
    est._set_model(cfg, None, None, None)
    for a in (est.M, est.W, est._W_inv):
        a.setflags(write=False)
    return est.M, est.W, est._W_inv, est._log_norm, est.log_mu
