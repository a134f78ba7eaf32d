"""Role estimation on noisy observations: the default Bayes filter (RoleEstimator) vs a
filterpy IMM (IMMRoleEstimator below), replayed offline on the same recordings
(issue 13, the filterpy decision; docs/design.md, "filterpy"). The IMM lost, so it
lives here and filterpy is no dependency of lfgc-opt: ``pip install filterpy`` to rerun.

1. Record: run ``--n`` episodes per family with the present controller (SampledLFGC,
   exact game, default config) behind ``NoisyObservations``; a wrapper around
   ``SampledLFGC._update_beliefs`` logs, per interacting vehicle and control step, the
   (noisy) observation z, the pending role-conditioned predictions the controller feeds
   its estimator (or none), the noise-free state and the controller's own belief.
   Families: ``noise`` (0.3 m / 0.3 m/s) and ``default`` with 1.0 m / 1.0 m/s noise.
2. Replay every estimator on the same event sequences (new vehicle -> a fresh filter;
   pending predictions -> predict + update; an observation without them -> the IMM
   re-initialises its state at z, the Bayes filter does nothing, as in the controller).
3. Print, per family and estimator: for game drivers ('leader' / 'follower', true role
   known) the mean P(true role) over updates, the share of tracks reaching
   P(true) > 0.9 and the median time to it, the share of updates and of tracks with a
   confident wrong belief (P(wrong) > 0.9); for IDM / constant drivers the mean
   P(leader) and the share of confident updates; the RMSE of the filtered [x, v]
   (IMM) against the noise-free state (raw observation for the Bayes filter); cost per
   predict + update in microseconds.

Usage: PYTHONPATH=. python experiments/compare_estimators.py --n 40
Seeds are fixed (episode seeds 0 .. n-1, the campaign's noise seeds).
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from lfgc_opt.config import EstimatorConfig, LFGCConfig
from lfgc_opt.controller import SampledLFGC
from lfgc_opt.estimator import RoleEstimator
from lfgc_opt.sim.generator import NoisyObservations, ScenarioRanges, generate_scenario
from lfgc_opt.sim.simulator import run_episode
from lfgc_opt.validation import LFGCInputError, require_finite

try:
    from filterpy.kalman import IMMEstimator, KalmanFilter
except ImportError as exc:  # pragma: no cover - the experiment's own dependency
    raise SystemExit("experiments/compare_estimators.py needs filterpy: pip install filterpy "
                     "(it is not a dependency of lfgc-opt, docs/design.md 'filterpy')") from exc

GAME = ("leader", "follower")


class IMMRoleEstimator:
    """P(sigma = leader), P(sigma = follower) for one interacting vehicle, on filterpy.

    An alternative to :class:`~lfgc_opt.estimator.RoleEstimator` with the same interface
    (``mu``, ``p_leader``, ``predict(x_pred)``, ``update(z)``): two
    :class:`filterpy.kalman.KalmanFilter` on the interacting vehicle's [x, v], one per role,
    each the longitudinal double integrator of eq. (4) `eqn:double_int` over one control
    period dT,

        x_{t} = F x_{t-1} + B_l u,   F = [[1, dT], [0, 1]],
        u = [a_leader, a_follower],  B_leader = [[dT^2/2, 0], [dT, 0]],
                                     B_follower = [[0, dT^2/2], [0, dT]],

    so both filters share one control vector and each reads its own role's acceleration.
    The role-conditioned accelerations are recovered from the controller's one-period
    predictions ``x_pred`` (the same array :class:`RoleEstimator` gets) and the observed
    state they were made from: a_l = (v_pred_l - v_from) / dT, the period's mean
    acceleration (exact unless the speed limit binds). H = I, R = diag(noise_x^2,
    noise_v^2) from the observation noise, Q = G G^T q_a^2 with G = [dT^2/2, dT] (white
    acceleration noise q_a). The mode probabilities follow filterpy's IMM with the
    configured transition matrix and, as in :class:`RoleEstimator`, are clipped to
    [min_probability, 1 - min_probability] after every update. Besides the belief the
    filter gives filtered [x, v] estimates (``x``).

    ``noise``: (std of x [m], std of v [m/s]) of the observation noise (R);
    ``q_accel``: std of the white acceleration process noise [m/s^2];
    ``z0``: the first observed [x, v] (initialises both filters, P = R); without it the
    filters start at the ``x_from`` of the first :meth:`predict`.
    """

    def __init__(self, cfg: EstimatorConfig | None = None, *, noise=(0.3, 0.3),
                 q_accel: float = 0.5, dT: float = 1.0, z0=None):
        cfg = cfg or EstimatorConfig()
        self.cfg = cfg
        self.dT = float(dT)
        sx, sv = (float(s) for s in noise)
        if not (sx > 0 and sv > 0 and q_accel >= 0 and self.dT > 0):
            raise LFGCInputError(f"IMMRoleEstimator needs noise > 0, q_accel >= 0, dT > 0; got "
                                 f"noise={noise!r}, q_accel={q_accel!r}, dT={dT!r}")
        d = self.dT
        F = np.array([[1.0, d], [0.0, 1.0]])
        G = np.array([[0.5 * d * d], [d]])
        self.R = np.diag([sx * sx, sv * sv])
        filters = []
        for mode in range(2):
            kf = KalmanFilter(dim_x=2, dim_z=2, dim_u=2)
            kf.F = F.copy()
            kf.B = np.zeros((2, 2))
            kf.B[:, mode] = G[:, 0]
            kf.H = np.eye(2)
            kf.R = self.R.copy()
            kf.Q = (G @ G.T) * q_accel**2
            kf.P = self.R.copy()
            filters.append(kf)
        p = cfg.switch_probability
        M = np.array([[1 - p, p], [p, 1 - p]])
        self.imm = IMMEstimator(filters, np.array([cfg.prior_leader, 1 - cfg.prior_leader]), M)
        self._initialised = False
        self._last_z: np.ndarray | None = None
        self._u: np.ndarray | None = None
        if z0 is not None:
            self.observe(z0)

    # ------------------------------------------------------------------ interface
    @property
    def mu(self) -> np.ndarray:
        return np.array(self.imm.mu, dtype=float)

    @property
    def p_leader(self) -> float:
        return float(self.imm.mu[0])

    @property
    def x(self) -> np.ndarray:
        """The IMM's filtered [x, v] (mode-probability weighted)."""
        return self.imm.x[:, 0].copy()

    @property
    def likelihood(self) -> np.ndarray:
        return np.array(self.imm.likelihood, dtype=float)

    def observe(self, z) -> None:
        """Re-initialise both filters at the observation ``z`` (P = R), keeping ``mu``:
        the first sight of a vehicle, or an observation without a pending prediction."""
        z = require_finite("IMMRoleEstimator.observe z", z).reshape(2, 1)
        for f in self.imm.filters:
            f.x = z.copy()
            f.P = self.R.copy()
        self.imm.x = z.copy()
        self.imm.P = self.R.copy()
        self._last_z = z[:, 0].copy()
        self._initialised = True

    def predict(self, x_pred, x_from=None) -> None:
        """``x_pred`` ``(2, 2)``: the [x, v] predicted under each role one period after the
        observed state ``x_from`` (default: the last observation given to this filter)."""
        x_pred = require_finite("IMMRoleEstimator.predict x_pred", x_pred)
        if x_pred.shape != (2, 2):
            raise LFGCInputError(f"x_pred must have shape (2, 2), got {x_pred.shape}")
        if x_from is None:
            if self._last_z is None:
                raise RuntimeError("IMMRoleEstimator.predict needs x_from (or z0 / observe)")
            x_from = self._last_z
        x_from = require_finite("IMMRoleEstimator.predict x_from", x_from).reshape(2)
        if not self._initialised:
            self.observe(x_from)
        self._u = (x_pred[:, 1] - x_from[1]) / self.dT  # [a_leader, a_follower]
        self.imm.predict(self._u.reshape(2, 1))

    def update(self, z) -> np.ndarray:
        """IMM update with observation ``z`` (2,); returns the new ``mu``."""
        if self._u is None:
            raise RuntimeError("IMMRoleEstimator.update called before predict(x_pred)")
        z = require_finite("IMMRoleEstimator.update z", z).reshape(2)
        cbar = np.array(self.imm.cbar, dtype=float)
        with np.errstate(divide="ignore", invalid="ignore", under="ignore"):
            self.imm.update(z)
            # filterpy multiplies cbar by the likelihoods in linear space: an extreme
            # residual underflows both (or one, to a mode probability of exactly 0, and
            # then 0 / 0 in the mixing weights). Redo that product in log space from the
            # filters' log-likelihoods, then clip as RoleEstimator does.
            ll = np.array([f.log_likelihood for f in self.imm.filters], dtype=float)
            log_mu = np.log(cbar) + (ll - np.max(ll))
        log_mu = np.nan_to_num(log_mu, nan=-np.inf)
        mu = np.exp(log_mu - np.max(log_mu))
        mu = mu / mu.sum()
        floor = self.cfg.min_probability
        if floor > 0:
            mu = np.clip(mu, floor, 1.0 - floor)
        self.imm.mu = mu
        # filterpy's mixing weights and mixed state follow mu: recompute them.
        with np.errstate(divide="ignore", invalid="ignore"):
            self.imm._compute_mixing_probabilities()
        self.imm._compute_state_estimate()
        self._last_z = z.copy()
        self._u = None
        return self.mu


def record(family: str, noise: tuple[float, float], n: int, cfg: LFGCConfig):
    """Per episode: list of tracks {driver, events=[(kind, t, z, pending, clean, mu)]}."""
    episodes = []
    log: list = []
    orig = SampledLFGC._update_beliefs

    def logged(self, obs):
        dT = self.cfg.library.dT
        valid = self._last_time is None or abs(obs.time - self._last_time - dT) <= 1e-6
        alive = {vid for vid in self.estimators if vid in obs.interacting_ids}
        pend = {vid: self._pending[vid].copy() for vid in alive if valid and vid in self._pending}
        clean = getattr(self, "_clean_obs", None)
        out = orig(self, obs)
        for k, vid in enumerate(obs.interacting_ids):
            z = obs.interacting[k, [0, 2]].copy()
            zc = None
            if clean is not None and vid in clean.interacting_ids:
                j = clean.interacting_ids.index(vid)
                zc = clean.interacting[j, [0, 2]].copy()
            kind = "new" if vid not in alive else ("update" if vid in pend else "observe")
            log.append((vid, kind, obs.time, z, pend.get(vid), zc, out[k].copy()))
        return out

    orig_step = NoisyObservations.step

    def step(self, obs):
        self.controller._clean_obs = obs
        return orig_step(self, obs)

    ranges = ScenarioRanges.preset(family)
    SampledLFGC._update_beliefs = logged
    NoisyObservations.step = step
    try:
        for seed in range(n):
            sc = generate_scenario(seed, ranges, cfg=cfg, name=f"seed-{seed}")
            drivers = {v.vehicle_id: v.driver for v in sc.vehicles}
            noise_seed = int(np.random.SeedSequence([seed, 1]).generate_state(1)[0])
            ctrl = NoisyObservations(SampledLFGC(cfg, sc.road), *noise, seed=noise_seed)
            log.clear()
            run_episode(sc, ctrl, cfg)
            tracks, cur = [], {}
            for vid, kind, t, z, pend, zc, mu in log:
                if kind == "new" or vid not in cur:
                    cur[vid] = {"vid": vid, "driver": drivers[vid], "events": []}
                    tracks.append(cur[vid])
                cur[vid]["events"].append((kind, t, z, pend, zc, mu))
            episodes.append(tracks)
    finally:
        SampledLFGC._update_beliefs = orig
        NoisyObservations.step = orig_step
    return episodes


def replay(episodes, make, is_imm: bool):
    """Run estimator ``make(z0)`` over every track: per track the arrays
    (t, P(leader)) after each update, filtered-state errors, and the cost samples."""
    rows, cost, err, err_other = [], [], [], []
    for tracks in episodes:
        for tr in tracks:
            est, last_z = None, None
            ts, pl, mine_vs_ctrl = [], [], []
            for kind, t, z, pend, zc, mu in tr["events"]:
                if kind == "new" or est is None:
                    est = make(z)
                elif kind == "update":
                    t0 = time.perf_counter()
                    if is_imm:
                        est.predict(pend, x_from=last_z)
                    else:
                        est.predict(pend)
                    est.update(z)
                    cost.append(time.perf_counter() - t0)
                    ts.append(t)
                    pl.append(est.p_leader)
                    mine_vs_ctrl.append(abs(est.p_leader - mu[0]))
                    if zc is not None and tr["driver"] in GAME:
                        xf = est.x if is_imm else z
                        err.append(np.asarray(xf) - zc)
                    elif zc is not None:
                        err_other.append(np.asarray(est.x if is_imm else z) - zc)
                elif is_imm:
                    est.observe(z)
                last_z = z
            t_first = tr["events"][0][1]
            rows.append({"driver": tr["driver"], "t": np.array(ts) - t_first,
                         "p_leader": np.array(pl), "dctrl": np.array(mine_vs_ctrl)})
    return (rows, np.array(cost), np.array(err).reshape(-1, 2),
            np.array(err_other).reshape(-1, 2))


def summarise(rows, cost, err, err_other):
    s = {}
    game = [r for r in rows if r["driver"] in GAME and len(r["p_leader"])]
    p_true = [r["p_leader"] if r["driver"] == "leader" else 1 - r["p_leader"] for r in game]
    all_true = np.concatenate(p_true) if p_true else np.zeros(0)
    s["n_game_tracks"] = len(game)
    s["n_game_updates"] = all_true.size
    s["mean_p_true"] = float(all_true.mean()) if all_true.size else np.nan
    s["final_p_true"] = float(np.mean([p[-1] for p in p_true])) if p_true else np.nan
    reach = [r["t"][np.argmax(p > 0.9)] for r, p in zip(game, p_true) if (p > 0.9).any()]
    s["reach_0.9"] = len(reach) / max(len(game), 1)
    s["t_0.9_median"] = float(np.median(reach)) if reach else np.nan
    s["wrong_updates"] = float((all_true < 0.1).mean()) if all_true.size else np.nan
    s["wrong_tracks"] = float(np.mean([(p < 0.1).any() for p in p_true])) if p_true else np.nan
    for kind in ("idm", "idm_yield", "constant"):
        ps = [r["p_leader"] for r in rows if r["driver"] == kind and len(r["p_leader"])]
        p = np.concatenate(ps) if ps else np.zeros(0)
        s[f"{kind}_n"] = p.size
        s[f"{kind}_p_leader"] = float(p.mean()) if p.size else np.nan
        s[f"{kind}_confident"] = float((np.maximum(p, 1 - p) > 0.9).mean()) if p.size else np.nan
    s["rmse_x"], s["rmse_v"] = (np.sqrt(np.mean(err**2, axis=0)) if len(err) else (np.nan,) * 2)
    s["rmse_x_o"], s["rmse_v_o"] = (np.sqrt(np.mean(err_other**2, axis=0)) if len(err_other)
                                    else (np.nan,) * 2)
    s["us_per_update"] = float(np.median(cost) * 1e6) if len(cost) else np.nan
    s["max_dctrl"] = float(max((r["dctrl"].max() for r in rows if len(r["dctrl"])), default=0))
    return s


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=40, help="episodes per family (seeds 0..n-1)")
    args = ap.parse_args(argv)
    cfg = LFGCConfig()
    ecfg = cfg.estimator
    dT = cfg.library.dT
    families = [("noise", (0.3, 0.3)), ("default", (1.0, 1.0))]
    for family, noise in families:
        t0 = time.time()
        episodes = record(family, noise, args.n, cfg)
        t_rec = time.time() - t0
        estimators = {
            "bayes (default)": (lambda z: RoleEstimator(ecfg), False),
            "imm M=I q=0.5": (lambda z, nz=noise: IMMRoleEstimator(
                ecfg, noise=nz, q_accel=0.5, dT=dT, z0=z), True),
            "imm M=I q=0.2": (lambda z, nz=noise: IMMRoleEstimator(
                ecfg, noise=nz, q_accel=0.2, dT=dT, z0=z), True),
            "imm M=I q=1.0": (lambda z, nz=noise: IMMRoleEstimator(
                ecfg, noise=nz, q_accel=1.0, dT=dT, z0=z), True),
            "imm p=0.02 q=0.5": (lambda z, nz=noise: IMMRoleEstimator(
                _with_switch(ecfg, 0.02), noise=nz, q_accel=0.5, dT=dT, z0=z), True),
        }
        print(f"\n== family {family!r}, noise {noise[0]} m / {noise[1]} m/s, {args.n} episodes "
              f"(recorded in {t_rec:.0f} s)")
        hdr = (f"{'estimator':18s} {'tracks':>6s} {'upd':>5s} {'P(true)':>7s} {'final':>6s} "
               f"{'reach.9':>7s} {'t.9[s]':>6s} {'wrongU':>6s} {'wrongT':>6s} "
               f"{'idmPL':>5s} {'idmC':>5s} {'yldPL':>5s} {'yldC':>5s} "
               f"{'rmseX':>5s} {'rmseV':>5s} {'rmsXo':>5s} {'rmsVo':>5s} {'us/upd':>6s}")
        print(hdr)
        for name, (make, is_imm) in estimators.items():
            s = summarise(*replay(episodes, make, is_imm))
            print(f"{name:18s} {s['n_game_tracks']:6d} {s['n_game_updates']:5d} "
                  f"{s['mean_p_true']:7.3f} {s['final_p_true']:6.3f} {s['reach_0.9']:7.2f} "
                  f"{s['t_0.9_median']:6.1f} {s['wrong_updates']:6.3f} {s['wrong_tracks']:6.3f} "
                  f"{s['idm_p_leader']:5.2f} {s['idm_confident']:5.2f} "
                  f"{s['idm_yield_p_leader']:5.2f} {s['idm_yield_confident']:5.2f} "
                  f"{s['rmse_x']:5.2f} {s['rmse_v']:5.2f} {s['rmse_x_o']:5.2f} "
                  f"{s['rmse_v_o']:5.2f} {s['us_per_update']:6.0f}")
            if name.startswith("bayes"):
                # The replay reproduces the controller's own beliefs (same inputs, same code).
                print(f"{'':18s} (replay vs controller belief: max |dP| = {s['max_dctrl']:.1e}; "
                      f"idm updates {s['idm_n']}, idm_yield {s['idm_yield_n']}, "
                      f"constant {s['constant_n']})")


def _with_switch(ecfg, p):
    from dataclasses import replace

    return replace(ecfg, switch_probability=p)


if __name__ == "__main__":
    main()
