"""DAgger (Ross et al. 2011) for the leader/follower policy networks (Sec. III-B).

The expert is the exact game (:func:`lfgc_opt.game.solve_pair_games`), the learner the
MLPs of :mod:`lfgc_opt.learned`. One network per role, trained as an 81-way classifier on
the expert's tie-broken choice (cross-entropy).

- Iteration 0 samples pair states from the forced-merge scenario family
  (:func:`sample_scenario_states`): the ego at a random distance from the end of the
  acceleration lane and a random speed, in a random lateral phase (lane keeping, in the
  middle of a lane change with a random elapsed time, nudging, aborting, merged: taken
  from points along random trajectories of the ego library itself), and an interacting
  vehicle in the target lane at an offset dx in [-60, 40] m with a speed in the limits.
- Iterations 1.. roll the *current learner* out: simulated forced merges with random
  leader/follower (and a few IDM / constant-speed) drivers, the ego driven by
  :class:`~lfgc_opt.controller.SampledLFGC` whose closed-loop prediction uses the learner
  (:func:`collect_rollout_states`). Every pair state the learner is asked about is
  recorded (per call: all distinct rows up to a cap, so the current states, the one-,
  two- and three-step-ahead predictions are all represented), labelled by the expert and
  added to the aggregate data set; the networks are then retrained (warm start) on the
  aggregate.
- Finally, held-out states from the final learner's own distribution (one more rollout
  round, never trained on) measure top-1 agreement, agreement up to ties, reward regret
  and the error of the first control.

Everything is seeded (numpy ``Generator`` + ``torch.manual_seed``, one torch thread), so a
run is reproducible on the same machine and library versions. ``python -m
lfgc_opt.training --help`` shows the CLI (the package CLI exposes it as
``lfgc-opt train-policies``).
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import os
import platform
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tqdm.auto import tqdm

from .config import LFGCConfig
from .controller import SampledLFGC
from .game import EGO_DIM, PAIR_DIM, ROLES, optimal_set, reward_matrices, solve_pair_games
from .learned import (
    FEATURE_VERSION,
    MODEL_FILES,
    REGIONS,
    LearnedPolicy,
    build_network,
    config_fingerprint,
    domain_of,
    domain_values,
    fingerprint_digest,
    fold_normalisation,
    n_features,
    package_model_dir,
    pair_features,
    region_of,
    save_model,
)
from .policies import Policy
from .road import MergeRoad
from .simulator import Scenario, VehicleSpec, run_episode
from .trajectories import build_ego_library, highway_profiles, initial_ego_state
from .validation import (
    ArgumentParser,
    CLIError,
    nonnegative_int,
    positive_float,
    positive_int,
    run_cli,
    writable_dir,
    writable_file,
)

TIE_TOL = 1e-9
#: Lane widths the networks are trained for (lane-normalised features, feature version 2).
LANE_WIDTH_RANGE = (3.0, 4.5)
#: Training lane widths are drawn on this grid [m] (one road per width for the expert).
LANE_WIDTH_STEP = 0.05
#: A lateral region whose held-out first-control agreement (closed-loop held-out states,
#: either role) is below this is marked ``exact_regions`` in the model files: the deployed
#: policy answers k there by the exact game even inside the domain (safety first; the
#: networks' errors in one region are not hidden by their accuracy elsewhere).
REGION_MIN_AGREEMENT = 0.95
#: Share of training roads with the nominal 3.7 m lanes (the default road of every
#: experiment).
NOMINAL_SHARE = 0.25


def road_with(road: MergeRoad, lane_width: float) -> MergeRoad:
    return road if abs(road.lane_width - lane_width) < 1e-9 else dataclasses.replace(
        road, lane_width=float(lane_width))


def sample_lane_widths(n: int, rng: np.random.Generator, road: MergeRoad,
                       lane_width_range=LANE_WIDTH_RANGE) -> np.ndarray:
    """``n`` training lane widths: the road's own width with probability
    :data:`NOMINAL_SHARE`, else uniform on the :data:`LANE_WIDTH_STEP` grid of the range
    (``lane_width_range=None``: always the road's width)."""
    if lane_width_range is None:
        return np.full(n, float(road.lane_width))
    lo, hi = lane_width_range
    grid = np.round(np.arange(lo, hi + 1e-9, LANE_WIDTH_STEP), 6)
    w = grid[rng.integers(len(grid), size=n)]
    return np.where(rng.random(n) < NOMINAL_SHARE, float(road.lane_width), w)


def sample_k_lateral(n: int, rng: np.random.Generator, lane_width: float) -> np.ndarray:
    """Lateral positions [m] of the interacting vehicle over everything the controller
    may query, in lanes u = y / lane_width: 35 % the target-lane centre (half of them with
    N(0, 0.2 m) noise), 25 % straddling the marking u ~ U(0.2, 0.8), 15 % in the
    acceleration lane u ~ U(-0.35, 0.3), 15 % anywhere in the target lane U(0.7, 1.3),
    10 % beyond it U(1.3, 2.2)."""
    u = rng.random(n)
    y = np.empty(n)
    lw = float(lane_width)
    c = u < 0.35
    y[c] = lw + np.where(rng.random(c.sum()) < 0.5, rng.normal(0.0, 0.2, c.sum()), 0.0)
    for (a, b), (lo, hi) in (((0.35, 0.60), (0.2, 0.8)), ((0.60, 0.75), (-0.35, 0.3)),
                             ((0.75, 0.90), (0.7, 1.3)), ((0.90, 1.01), (1.3, 2.2))):
        m = (u >= a) & (u < b)
        y[m] = lw * rng.uniform(lo, hi, m.sum())
    return y


# ------------------------------------------------------------------ iteration 0 states
def sample_scenario_states(n: int, rng: np.random.Generator, cfg: LFGCConfig,
                           road: MergeRoad, chunk: int = 64,
                           k_lateral: str = "centre") -> np.ndarray:
    """``n`` pair states ``(n, 11)`` from the forced-merge scenario family.

    Ego: a lane-keeping root state in the acceleration lane with speed ~ U(12, 35) m/s
    (15 %: U(0, 12)); the sample is the state at a random time (0..N dT, a multiple of
    0.25 s; in closed loop the lane-change timers are multiples of dT) along a random
    valid trajectory of the root's ego library, and for 30 % of the samples once more
    along a trajectory of *that* state's library (so mid-lane-change states continue or
    abort, from any lateral offset). This gives every lateral phase: lane keeping,
    changing lane with any elapsed time, nudging, aborting, merged into the target lane.
    Its x is then placed at a distance d_end from the acceleration-lane end,
    d_end ~ U(-30, 160) m (65 %) or U(160, 350) m.

    Interacting vehicle (``k_lateral="centre"``, the original family): target lane
    (centre, 30 % with N(0, 0.2) m lateral noise), dx = x_k - x_ego ~ U(-60, 40) m (85 %)
    or U(-100, 80) m, speed clip(vx_ego + N(0, 4)) (50 %) or uniform in the highway speed
    limits. ``k_lateral="wide"``: the lateral position from :func:`sample_k_lateral`
    (acceleration lane to beyond the target lane, straddling the marking) and 10 % of the
    speeds uniform in [0, v_min] (slow and stopped vehicles, below the library's lower
    speed limit).
    """
    if k_lateral not in ("centre", "wide"):
        raise ValueError(f"k_lateral must be 'centre' or 'wide', got {k_lateral!r}")
    lib = cfg.library
    out = np.empty((n, PAIR_DIM))
    lo_e, hi_e = lib.ego_v_limits
    v_hi = min(hi_e, 35.0)
    done = 0
    while done < n:
        b = min(chunk, n - done)
        v = np.where(rng.random(b) < 0.85, rng.uniform(min(12.0, v_hi), v_hi, b),
                     rng.uniform(lo_e, min(12.0, v_hi), b))
        roots = np.stack([initial_ego_state(0.0, 0.0, vi, lane=0) for vi in v])
        states = _along_library(roots, rng, cfg, road)
        again = rng.random(b) < 0.3
        if again.any():
            states[again] = _along_library(states[again], rng, cfg, road)
        out[done:done + b, :EGO_DIM] = states
        done += b
    d_end = np.where(rng.random(n) < 0.65, rng.uniform(-30.0, 160.0, n),
                     rng.uniform(160.0, 350.0, n))
    out[:, 0] = road.accel_lane_end - d_end
    dx = np.where(rng.random(n) < 0.85, rng.uniform(-60.0, 40.0, n),
                  rng.uniform(-100.0, 80.0, n))
    out[:, 8] = out[:, 0] + dx
    if k_lateral == "centre":
        out[:, 9] = road.lane_center(road.target_lane) + np.where(
            rng.random(n) < 0.3, rng.normal(0.0, 0.2, n), 0.0)
    else:
        out[:, 9] = sample_k_lateral(n, rng, road.lane_width)
    hv_lo, hv_hi = lib.highway_v_limits
    vk = np.where(rng.random(n) < 0.5, out[:, 2] + rng.normal(0.0, 4.0, n),
                  rng.uniform(hv_lo, hv_hi, n))
    out[:, 10] = np.clip(vk, hv_lo, hv_hi)
    if k_lateral == "wide":
        slow = rng.random(n) < 0.1
        out[slow, 10] = rng.uniform(0.0, hv_lo, slow.sum())
    return out


def sample_domain_states(n: int, rng: np.random.Generator, cfg: LFGCConfig, road: MergeRoad,
                         lane_width_range=LANE_WIDTH_RANGE, k_lateral: str = "wide",
                         block: int = 512):
    """Iteration-0 states over a range of lane widths: blocks of ``block`` states, each on
    a road with a lane width from :func:`sample_lane_widths`; returns ``(states (n, 11),
    lane_widths (n,))``."""
    nb = (n + block - 1) // block
    widths = sample_lane_widths(nb, rng, road, lane_width_range)
    out, ws = [], []
    for i, w in enumerate(widths):
        b = min(block, n - i * block)
        out.append(sample_scenario_states(b, rng, cfg, road_with(road, w), k_lateral=k_lateral))
        ws.append(np.full(b, w))
    return np.concatenate(out), np.concatenate(ws)


def _along_library(states, rng, cfg, road, dt: float = 0.25):
    """The state at a random time (a multiple of ``dt``) along a random valid trajectory of
    each state's ego library."""
    lib = build_ego_library(states, cfg.library, road, dt=dt)
    plan = lib.plan_states()  # (B, K, T, 8)
    B, K, T, _ = plan.shape
    out = np.empty((B, EGO_DIM))
    for i in range(B):
        ks = np.flatnonzero(lib.valid[i])
        k = ks[rng.integers(len(ks))]
        out[i] = plan[i, k, rng.integers(T)]
    out[:, 0] -= states[:, 0]  # x relative to the start (re-placed by the caller)
    return out


# --------------------------------------------------------------- DAgger rollout states
class RecordingPolicy(Policy):
    """Wraps a policy and records the distinct pair states it is asked about, per role.

    Per call at most ``cap`` distinct rows are kept (a random subset if there are more):
    the closed-loop prediction asks about the current states (m distinct rows), then the
    one-, two-, three-step-ahead states (about 18 m, 54 m, 162 m distinct rows), so the
    cap keeps every depth of the prediction represented.
    """

    name = "recording"

    def __init__(self, inner: Policy, rng: np.random.Generator, cap: int = 24):
        super().__init__(inner.cfg, inner.road)
        self.inner, self.rng, self.cap = inner, rng, cap
        self.records = {0: [], 1: []}

    def _record(self, ps, role):
        r = ROLES.index(role) if isinstance(role, str) else int(role)
        uniq = np.unique(ps, axis=0)
        if len(uniq) > self.cap:
            uniq = uniq[self.rng.choice(len(uniq), self.cap, replace=False)]
        self.records[r].append(uniq)

    def choose(self, pair_states, role):
        ps = self._check(pair_states)
        self._record(ps, role)
        return self.inner.choose(ps, role)

    def first_control(self, pair_states, role):
        return self.profiles[self.choose(pair_states, role), 0]

    def states(self, role: int) -> np.ndarray:
        recs = self.records[role]
        return np.concatenate(recs) if recs else np.zeros((0, PAIR_DIM))


def random_scenario(rng: np.random.Generator, cfg: LFGCConfig, road: MergeRoad,
                    name: str = "dagger", straddle: float = 0.0) -> Scenario:
    """A randomised forced merge: 1-3 interacting vehicles in the target lane.

    Traffic speed ~ U(16, 32) m/s (each vehicle +- N(0, 1.5)), ego speed traffic +
    N(0, 3) in [10, 35]; the ego starts 100-350 m before the lane end; vehicles at
    offsets in [-60, 40] m at least 12 m apart; drivers leader / follower (the exact
    game), 15 % IDM / IDM-yield / constant speed. With probability ``straddle`` a vehicle
    drives off the lane centre, at y = lane_width * U(0.55, 0.95) (over or near the
    marking).
    """
    hv_lo, hv_hi = cfg.library.highway_v_limits
    m = int(rng.choice([1, 2, 3], p=[0.2, 0.3, 0.5]))
    traffic = rng.uniform(16.0, 32.0)
    ego_v = float(np.clip(traffic + rng.normal(0.0, 3.0), 10.0, 35.0))
    ego_x = road.accel_lane_end - rng.uniform(100.0, 350.0)
    offs: list[float] = []
    while len(offs) < m:
        o = rng.uniform(-60.0, 40.0)
        if all(abs(o - p) >= 12.0 for p in offs):
            offs.append(o)
    offs.sort(reverse=True)
    vehicles = []
    for i, o in enumerate(offs):
        u = rng.random()
        driver = ("leader" if u < 0.425 else "follower" if u < 0.85 else
                  str(rng.choice(["idm", "idm_yield", "constant"])))
        v = float(np.clip(traffic + rng.normal(0.0, 1.5), hv_lo, hv_hi))
        y = None
        if straddle > 0 and rng.random() < straddle:
            y = float(road.lane_width * rng.uniform(0.55, 0.95))
        vehicles.append(VehicleSpec(vehicle_id=i + 1, x=ego_x + o, v=v, lane=1, driver=driver,
                                    T=float(rng.uniform(0.5, 2.5)), y=y))
    return Scenario(name=name, ego_x=ego_x, ego_v=ego_v, vehicles=tuple(vehicles), road=road,
                    duration=30.0)


def collect_rollout_states(policy, n: int, rng: np.random.Generator,
                           cfg: LFGCConfig, road: MergeRoad, cap: int = 24,
                           max_episodes: int = 2000, progress: bool = False,
                           lane_width_range=None, augment: float = 0.0,
                           straddle: float = 0.0):
    """Run the controller with the learner in random merges until at least ``2 n`` states
    per role are recorded; return ``({role: (n, 11) states}, {role: (n,) lane widths},
    info)``, a uniform subsample.

    ``policy``: a :class:`Policy` for ``road``, or ``policy(road) -> Policy`` (needed with
    ``lane_width_range``: each episode runs on a road with a lane width from
    :func:`sample_lane_widths`). ``augment``: share of the recorded states whose
    interacting vehicle is moved laterally (:func:`sample_k_lateral`) and, for a tenth of
    those, given a speed in [0, 35] m/s: the controller's prediction holds k's y, so these
    are the queries a vehicle at that position would cause. ``straddle``: see
    :func:`random_scenario`.
    """
    def make(road_w):
        return policy if isinstance(policy, Policy) else policy(road_w)

    outcomes: dict = {}
    episodes, steps = 0, 0
    bar = tqdm(total=2 * n, desc="  rollouts", unit="state", leave=False, disable=not progress)
    have = 0
    recs = []  # (RecordingPolicy, lane width)
    ctrls: dict = {}
    while episodes < max_episodes:
        w = float(sample_lane_widths(1, rng, road, lane_width_range)[0])
        road_w = road_with(road, w)
        if w not in ctrls:
            rec = RecordingPolicy(make(road_w), rng, cap=cap)
            ctrls[w] = (SampledLFGC(cfg, road_w, rec), rec)
            recs.append((rec, w))
        ctrl, rec = ctrls[w]
        res = run_episode(random_scenario(rng, cfg, road_w, name=f"dagger-{episodes}",
                                          straddle=straddle), ctrl, cfg=cfg)
        episodes += 1
        steps += len(res.step_times)
        outcomes[res.outcome] = outcomes.get(res.outcome, 0) + 1
        now = min(sum(sum(len(a) for a in rc.records[r]) for rc, _ in recs) for r in (0, 1))
        bar.update(min(now, 2 * n) - have)
        have = min(now, 2 * n)
        if now >= 2 * n:
            break
    bar.close()
    out, widths = {}, {}
    hv_lo, hv_hi = cfg.library.highway_v_limits
    for r in (0, 1):
        pool = np.concatenate([rc.states(r) for rc, _ in recs])
        pool_w = np.concatenate([np.full(len(rc.states(r)), w) for rc, w in recs])
        idx = np.sort(rng.choice(len(pool), min(n, len(pool)), replace=False))
        st, ws = pool[idx].copy(), pool_w[idx]
        if augment > 0:
            moved = np.flatnonzero(rng.random(len(st)) < augment)
            for w in np.unique(ws[moved]):
                sel = moved[ws[moved] == w]
                st[sel, 9] = sample_k_lateral(len(sel), rng, w)
            fast = moved[rng.random(len(moved)) < 0.1]
            st[fast, 10] = rng.uniform(0.0, hv_hi, len(fast))
        out[r], widths[r] = st, ws
    info = {"episodes": episodes, "control_steps": steps, "outcomes": outcomes}
    return out, widths, info


# --------------------------------------------------------------------------- labelling
@dataclass
class Labels:
    """Expert labels of a set of pair states for one role."""

    states: np.ndarray
    choice: np.ndarray  # tie-broken expert choice (0..80)
    q: np.ndarray | None  # (n, 81) expert Q values of k's trajectories
    seconds: float


def solve_both_roles(pair_states, cfg: LFGCConfig, road: MergeRoad, chunk: int = 16):
    """k's expert choice and Q values in both roles from one evaluation of the reward
    matrices (eqs. (8)-(11) `eq:lf_leader_opt_act`-`eq:lf_Q_follower`, the logic of
    :func:`lfgc_opt.game.solve_pair_games`, whose results it reproduces exactly -- tested); returns
    ``{role: (choice, q_k)}``.

    Labelling both roles at once costs about 60 % of two separate solves.
    """
    ps = np.atleast_2d(np.asarray(pair_states, dtype=float))
    n, K = len(ps), cfg.library.n_highway_trajectories
    out = {r: (np.empty(n, np.int64), np.empty((n, K))) for r in (0, 1)}
    for i in range(0, n, chunk):
        own_e, own_k, pen, valid, _ = reward_matrices(ps[i:i + chunk], cfg, road)
        # k follower: worst case over every valid ego trajectory (eq. (11) `eq:lf_Q_follower`).
        q_f = own_k - np.where(valid[:, :, None], pen, -np.inf).max(axis=1)
        # k leader: best reply to the ego's (follower's) max-min optimal set (eq. (10)
        # `eq:lf_Q_leader`).
        q_e = own_e - pen.max(axis=2)
        best_e = optimal_set(q_e) & valid
        q_l = own_k - np.where(best_e[:, :, None], pen, -np.inf).max(axis=1)
        for r, q in ((0, q_l), (1, q_f)):
            out[r][0][i:i + chunk] = np.argmax(q, axis=-1)
            out[r][1][i:i + chunk] = q
    return out


def exact_expert(cfg: LFGCConfig, road: MergeRoad):
    """The expert: the exact game. Returns ``expert(states, roles) -> {role: (choice, q)}``
    (both roles from one reward evaluation when both are asked for)."""

    def expert(states, roles):
        if len(roles) == 2:
            return solve_both_roles(states, cfg, road)
        s = solve_pair_games(states, roles[0], cfg, road, chunk=16)
        return {roles[0]: (s.k_choice, s.q_k)}

    return expert


def label_states(states, roles=(0, 1), cfg: LFGCConfig | None = None,
                 road: MergeRoad | None = None, keep_q: bool = True, progress: bool = False,
                 desc: str = "labelling", chunk: int = 512, expert=None) -> dict:
    """Label every state with the expert (default: the exact game), k in each of
    ``roles``: ``{role: Labels}``."""
    expert = expert or exact_expert(cfg, road)
    roles = tuple(roles)
    n = len(states)
    K = cfg.library.n_highway_trajectories
    choice = {r: np.empty(n, np.int64) for r in roles}
    q = {r: np.empty((n, K)) if keep_q else None for r in roles}
    t0 = time.perf_counter()
    with tqdm(total=n, desc=desc, unit="state", leave=False, disable=not progress) as bar:
        for i in range(0, n, chunk):
            part = states[i:i + chunk]
            res = expert(part, roles)
            for r in roles:
                choice[r][i:i + chunk] = res[r][0]
                if keep_q:
                    q[r][i:i + chunk] = res[r][1]
            bar.update(len(part))
    sec = time.perf_counter() - t0
    return {r: Labels(states, choice[r], q[r], sec / len(roles)) for r in roles}


def label_grouped(states, widths, roles, cfg: LFGCConfig, road: MergeRoad,
                  keep_q: bool = True, progress: bool = False, desc: str = "labelling",
                  expert=None) -> dict:
    """:func:`label_states` for states on roads of different lane widths (``widths``, one
    per state): each group is labelled on its own road (the expert's rewards depend on the
    lane geometry). ``expert`` (synthetic, tests) is used for every group as is."""
    states = np.asarray(states, dtype=float)
    widths = np.asarray(widths, dtype=float)
    n, K = len(states), cfg.library.n_highway_trajectories
    roles = tuple(roles)
    choice = {r: np.empty(n, np.int64) for r in roles}
    q = {r: np.empty((n, K)) if keep_q else None for r in roles}
    sec = 0.0
    for w in np.unique(widths):
        sel = np.flatnonzero(widths == w)
        road_w = road_with(road, w)
        lab = label_states(states[sel], roles, cfg, road_w, keep_q=keep_q, progress=progress,
                           desc=f"{desc} (lane {w:.2f} m)", expert=expert)
        for r in roles:
            choice[r][sel] = lab[r].choice
            if keep_q:
                q[r][sel] = lab[r].q
        sec += lab[roles[0]].seconds * len(roles)
    return {r: Labels(states, choice[r], q[r], sec / len(roles)) for r in roles}


def grouped_features(states, widths, cfg: LFGCConfig, road: MergeRoad,
                     version: int = FEATURE_VERSION) -> np.ndarray:
    """:func:`pair_features` of states on roads of different lane widths."""
    states = np.asarray(states, dtype=float)
    widths = np.asarray(widths, dtype=float)
    out = np.empty((len(states), n_features(cfg, version)), np.float32)
    for w in np.unique(widths):
        sel = widths == w
        out[sel] = pair_features(states[sel], cfg, road_with(road, w), version=version)
    return out


def grouped_domain_values(states, widths, road: MergeRoad) -> np.ndarray:
    """:func:`lfgc_opt.learned.domain_values` of states on roads of different widths."""
    states = np.asarray(states, dtype=float)
    widths = np.asarray(widths, dtype=float)
    out = np.empty((len(states), 7))
    for w in np.unique(widths):
        sel = widths == w
        out[sel] = domain_values(states[sel], road_with(road, w))
    return out


#: Lane-width bins of the per-region agreement.
WIDTH_BINS = (("3.00-3.45 m", 3.0, 3.475), ("3.50-3.95 m (not 3.7)", 3.475, 3.975),
              ("3.70 m", 3.7, 3.7), ("4.00-4.50 m", 3.975, 4.5))


def _width_bin(widths) -> list[np.ndarray]:
    w = np.asarray(widths, dtype=float)
    masks = []
    for _name, lo, hi in WIDTH_BINS:
        if lo == hi:
            masks.append(np.abs(w - lo) < 1e-6)
        else:
            masks.append((w >= lo - 1e-9) & (w <= hi + 1e-9) & (np.abs(w - 3.7) >= 1e-6))
    return masks


def per_region_metrics(choice, labels: Labels, widths, profiles, half_width: float) -> dict:
    """:func:`agreement_metrics` per lateral region and lane-width bin:
    ``{region: {"all": metrics, width bin: metrics}}`` (empty cells left out)."""
    reg = region_of(labels.states, widths, half_width)
    bins = _width_bin(widths)
    out = {}
    for i, name in enumerate(REGIONS):
        cell = {}
        for sel_name, sel in (("all", reg == i),
                              *((b[0], (reg == i) & m) for b, m in zip(WIDTH_BINS, bins))):
            if sel.sum() == 0:
                continue
            sub = Labels(labels.states[sel], labels.choice[sel],
                         None if labels.q is None else labels.q[sel], 0.0)
            cell[sel_name] = agreement_metrics(np.asarray(choice)[sel], sub, profiles)
        if cell:
            out[name] = cell
    return out


def sha256_of(path) -> str:
    """Hex SHA-256 of a file (the model card's ``sha256`` entries)."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def agreement_metrics(choice, labels: Labels, profiles) -> dict:
    """Top-1 agreement, agreement up to ties, regret and first-control error."""
    n = len(choice)
    if n == 0:
        return {}
    rows = np.arange(n)
    out = {"n": int(n), "top1": float(np.mean(choice == labels.choice))}
    a_l, a_e = profiles[choice, 0], profiles[labels.choice, 0]
    out["first_control_agreement"] = float(np.mean(a_l == a_e))
    out["first_control_mae"] = float(np.mean(np.abs(a_l - a_e)))
    if labels.q is not None:
        q_best = labels.q[rows, labels.choice]
        q_sel = labels.q[rows, choice]
        regret = q_best - q_sel
        tol = TIE_TOL * np.maximum(1.0, np.abs(q_best))
        out["top1_up_to_ties"] = float(np.mean(regret <= tol))
        out["regret_mean"] = float(np.mean(regret))
        out["regret_p99"] = float(np.percentile(regret, 99))
        out["regret_max"] = float(np.max(regret))
        out["regret_mean_when_wrong"] = float(np.mean(regret[regret > tol])) if np.any(
            regret > tol) else 0.0
        n_tied = (labels.q >= (q_best - tol)[:, None]).sum(axis=1)
        out["expert_states_with_ties"] = float(np.mean(n_tied > 1))
    return out


# ---------------------------------------------------------------------------- training
def _set_torch_threads():
    import torch

    torch.set_num_threads(1)
    return torch


def fit_network(features, targets, *, hidden, epochs: int, seed: int, init_state=None,
                lr: float = 3e-3, batch_size: int = 512, weight_decay: float = 1e-5,
                feature_mean=None, feature_std=None, progress: bool = False,
                desc: str = "training") -> dict:
    """Train one MLP (cross-entropy over the 81 trajectories); returns the weights.

    Adam with a cosine learning-rate decay; features are standardised with
    ``feature_mean``/``feature_std`` (computed from ``features`` if not given).
    """
    torch = _set_torch_threads()
    g = torch.Generator().manual_seed(int(seed))
    torch.manual_seed(int(seed))
    X = np.asarray(features, np.float32)
    if feature_mean is None:
        feature_mean = X.mean(axis=0)
        feature_std = X.std(axis=0)
    feature_std = np.where(np.asarray(feature_std) < 1e-3, 1.0, feature_std).astype(np.float32)
    feature_mean = np.asarray(feature_mean, np.float32)
    Xt = torch.from_numpy((X - feature_mean) / feature_std)
    yt = torch.from_numpy(np.asarray(targets, np.int64))
    net = build_network(X.shape[1], hidden)
    if init_state is not None:
        net.load_state_dict(init_state)
    opt = torch.optim.Adam(net.parameters(), lr=lr, weight_decay=weight_decay)
    n = len(Xt)
    steps_per_epoch = max(1, (n + batch_size - 1) // batch_size)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=lr, total_steps=epochs *
                                                steps_per_epoch, pct_start=0.1)
    loss_fn = torch.nn.CrossEntropyLoss()
    net.train()
    last = float("nan")
    for _ in tqdm(range(epochs), desc=desc, unit="epoch", leave=False, disable=not progress):
        perm = torch.randperm(n, generator=g)
        tot = 0.0
        for i in range(0, n, batch_size):
            idx = perm[i:i + batch_size]
            opt.zero_grad(set_to_none=True)
            loss = loss_fn(net(Xt[idx]), yt[idx])
            loss.backward()
            opt.step()
            sched.step()
            tot += loss.item() * len(idx)
        last = tot / n
    net.eval()
    with torch.no_grad():
        train_acc = float((net(Xt).argmax(1) == yt).float().mean())
    return {"state_dict": {k: v.detach().clone() for k, v in net.state_dict().items()},
            "feature_mean": feature_mean, "feature_std": feature_std, "loss": last,
            "train_top1": train_acc, "hidden": list(hidden)}


def _payload(fit: dict, cfg, road, role, domain=None) -> dict:
    """An in-memory model payload (what :func:`lfgc_opt.learned.read_model` returns); the
    feature version follows from the input size (39: version 1, 40: version 2)."""
    sd = fit["state_dict"]
    n_lin = len(fit["hidden"]) + 1
    w = [sd[f"{2 * i}.weight"].numpy().T.astype(np.float64) for i in range(n_lin)]
    b = [sd[f"{2 * i}.bias"].numpy().astype(np.float64) for i in range(n_lin)]
    w, b = fold_normalisation(w, b, fit["feature_mean"], fit["feature_std"])
    version = 1 if w[0].shape[0] == n_features(cfg, 1) else 2
    return {"role": role, "_weights": w, "_biases": b, "_path": None,
            "fingerprint": config_fingerprint(cfg, road), "hidden": fit["hidden"],
            "feature_version": version, "domain": domain}


def policy_from_fits(fits: dict, cfg: LFGCConfig, road: MergeRoad, ood: str = "network",
                     domain: dict | None = None) -> LearnedPolicy:
    """A :class:`LearnedPolicy` from in-memory training results ``{0: fit, 1: fit}``.

    ``ood="network"`` (default): every row by the network (the learner as trained, for
    DAgger rollouts and evaluation); ``"exact"`` with ``domain`` for the deployed policy.
    """
    return LearnedPolicy(cfg, road, {ROLES[r]: _payload(fits[r], cfg, road, ROLES[r], domain)
                                     for r in (0, 1)}, ood=ood)


# ------------------------------------------------------------------------------ DAgger
def default_model_dir() -> Path:
    """Where the shipped models live (the ``lfgc_opt.models`` package folder)."""
    return Path(str(package_model_dir()))


DEFAULT_HIDDEN = (96, 96, 96, 96, 96)


def train_policies(out_dir=None, *, iterations: int = 5, samples_per_iteration: int = 90000,
                   epochs: int = 6, seed: int = 0, cfg: LFGCConfig | None = None,
                   road: MergeRoad | None = None, eval_samples: int | None = None,
                   hidden=DEFAULT_HIDDEN, final_epochs: int | None = None, cap: int = 24,
                   progress: bool = True, write: bool = True, save_data=None,
                   lr: float = 3e-3, batch_size: int = 1024, expert=None,
                   lane_width_range=LANE_WIDTH_RANGE, augment: float = 0.4,
                   straddle: float = 0.15, checkpoints: bool = False) -> dict:
    """Train both policy networks with DAgger and write them to ``out_dir``.

    ``iterations``: DAgger rounds (round 0 = scenario-family samples, rounds 1.. = the
    learner's own rollouts, half of the states from the leader network's queries, half
    from the follower's); ``samples_per_iteration``: new states per round, each labelled
    by the expert for both roles; ``epochs``: training epochs over the aggregate per round,
    warm-started from the previous round (``final_epochs`` for the last round, default
    ``4 * epochs``); ``eval_samples``: held-out states per role from the final learner's
    distribution (default ``samples_per_iteration // 3``).

    Training domain (feature version 2, lane-normalised): lane widths in
    ``lane_width_range`` (``None``: only the road's width; the fingerprint then records that
    width), the interacting vehicle anywhere from the acceleration lane to beyond the target
    lane (:func:`sample_k_lateral`; in the rollouts ``augment`` of the recorded states are
    moved laterally and ``straddle`` of the simulated vehicles drive off the lane centre),
    speeds 0-35 m/s. The recorded domain (:func:`lfgc_opt.learned.domain_of` over every
    training state) is written into the model files and the card; held-out agreement is
    reported per lateral region and lane-width bin. ``checkpoints``: also write each
    round's networks to ``out_dir/checkpoints/iter<k>/`` (a safety net for long runs).

    Writes ``leader.pt``, ``follower.pt``, ``MODEL_CARD.md`` and ``model_card.json`` (unless
    ``write=False``) and returns the metrics (the content of ``model_card.json``).
    ``expert``: ``expert(states, roles) -> {role: (choice, q)}`` (default
    :func:`exact_expert`; the tests plug in synthetic experts with known answers).
    ``save_data``: optional ``.npz`` path for the aggregated data set (pair states and
    expert choices per role, the iteration of each state) and the held-out states.
    """
    from .scenarios import LF_ROAD

    t_start = time.perf_counter()
    cfg = cfg or LFGCConfig()
    road = road or LF_ROAD
    if iterations < 1:
        raise ValueError(f"iterations must be >= 1, got {iterations}")
    eval_samples = eval_samples or max(1, samples_per_iteration // 3)
    final_epochs = final_epochs or 4 * epochs
    out_dir = Path(out_dir) if out_dir is not None else default_model_dir()
    torch = _set_torch_threads()
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    profiles = highway_profiles(cfg.library)
    version = FEATURE_VERSION
    half_width = 0.5 * cfg.geometry.width
    fp = config_fingerprint(cfg, road, lane_width_range=lane_width_range)

    data = {r: {"X": [], "y": []} for r in (0, 1)}
    raw: dict = {"states": [], "widths": [], "iteration": [], "y0": [], "y1": []}
    dom_vals, dom_widths = [], []
    history, fits, policy_for = [], {0: None, 1: None}, None
    label_seconds, n_labelled = 0.0, 0
    outer = tqdm(range(iterations), desc="DAgger", unit="iter", disable=not progress)
    for it in outer:
        t_it = time.perf_counter()
        rec: dict = {"iteration": it}
        if it == 0:
            states, widths = sample_domain_states(samples_per_iteration, rng, cfg, road,
                                                  lane_width_range)
            rec["source"] = "scenario family"
        else:
            # Half of the new states from the leader network's queries, half from the
            # follower's; every state is labelled for both roles (one reward evaluation).
            per_role, per_role_w, info = collect_rollout_states(
                policy_for, (samples_per_iteration + 1) // 2, rng, cfg, road, cap=cap,
                progress=progress, lane_width_range=lane_width_range, augment=augment,
                straddle=straddle)
            states = np.concatenate([per_role[0], per_role[1]])
            widths = np.concatenate([per_role_w[0], per_role_w[1]])
            rec["source"] = "learner rollouts"
            rec["rollouts"] = info
        t_roll = time.perf_counter() - t_it
        labs = label_grouped(states, widths, (0, 1), cfg, road, keep_q=it > 0,
                             progress=progress, expert=expert, desc="  expert labels")
        label_seconds += 2 * labs[0].seconds
        n_labelled += len(states)
        dom_vals.append(grouped_domain_values(states, widths, road))
        dom_widths.append(widths)
        if save_data is not None:
            raw["states"].append(states)
            raw["widths"].append(widths)
            raw["iteration"].append(np.full(len(states), it))
            raw["y0"].append(labs[0].choice)
            raw["y1"].append(labs[1].choice)
        feats = grouped_features(states, widths, cfg, road, version)
        for r in (0, 1):
            lab = labs[r]
            if policy_for is not None:  # the learner that produced the states, before retraining
                own = per_role[r]
                sl = slice(0, len(own)) if r == 0 else slice(len(states) - len(own), None)
                sub = Labels(own, lab.choice[sl], lab.q[sl], 0.0)
                rec[f"{ROLES[r]}_pre_train"] = agreement_metrics(
                    _choose_grouped(policy_for, own, per_role_w[r], r, road), sub, profiles)
            data[r]["X"].append(feats)
            data[r]["y"].append(lab.choice)
            rec[f"{ROLES[r]}_new_samples"] = int(len(lab.choice))
        del labs, feats
        last = it == iterations - 1
        for r in (0, 1):
            X = np.concatenate(data[r]["X"])
            y = np.concatenate(data[r]["y"])
            prev = fits[r]
            fits[r] = fit_network(
                X, y, hidden=hidden, epochs=final_epochs if last else epochs,
                seed=seed + 1000 * it + r,
                init_state=None if prev is None else prev["state_dict"],
                feature_mean=None if prev is None else prev["feature_mean"],
                feature_std=None if prev is None else prev["feature_std"],
                progress=progress, desc=f"  training {ROLES[r]}", lr=lr,
                batch_size=batch_size)
            rec[f"{ROLES[r]}_aggregate_samples"] = int(len(y))
            rec[f"{ROLES[r]}_train_top1"] = fits[r]["train_top1"]
            rec[f"{ROLES[r]}_train_loss"] = fits[r]["loss"]
            del X, y
        policy_for = _LearnerOnRoads(fits, cfg)

        rec["rollout_seconds"] = t_roll
        rec["seconds"] = time.perf_counter() - t_it
        history.append(rec)
        if write and checkpoints and not last:
            domain = domain_of(np.concatenate(dom_vals), np.concatenate(dom_widths))
            _save_models(out_dir / "checkpoints" / f"iter{it}", fits, hidden, fp, version,
                         domain, {"seed": seed, "iteration": it, "complete": False})
        outer.set_postfix(leader=f"{fits[0]['train_top1']:.3f}",
                          follower=f"{fits[1]['train_top1']:.3f}")
    outer.close()
    domain = domain_of(np.concatenate(dom_vals), np.concatenate(dom_widths))
    del dom_vals

    # Held-out evaluation on the final learner's own state distribution (per role: the
    # states that role's network is queried on), and on fresh iteration-0 states.
    t_eval = time.perf_counter()
    eval_rng = np.random.default_rng([seed, 7919])
    ev_states, ev_widths, ev_info = collect_rollout_states(
        policy_for, eval_samples, eval_rng, cfg, road, cap=cap, progress=progress,
        lane_width_range=lane_width_range, augment=augment, straddle=straddle)
    iter0, iter0_w = sample_domain_states(max(1, eval_samples // 2), eval_rng, cfg, road,
                                          lane_width_range)
    lab0 = label_grouped(iter0, iter0_w, (0, 1), cfg, road, progress=progress, expert=expert,
                         desc="  held-out (iteration-0 family)")
    final, final_iter0, held = {}, {}, {}
    regions, regions_iter0 = {}, {}
    for r in (0, 1):
        lab = label_grouped(ev_states[r], ev_widths[r], (r,), cfg, road, progress=progress,
                            expert=expert, desc=f"  held-out {ROLES[r]}")[r]
        held[r] = lab
        ch = _choose_grouped(policy_for, lab.states, ev_widths[r], r, road)
        ch0 = _choose_grouped(policy_for, iter0, iter0_w, r, road)
        final[ROLES[r]] = agreement_metrics(ch, lab, profiles)
        final_iter0[ROLES[r]] = agreement_metrics(ch0, lab0[r], profiles)
        regions[ROLES[r]] = per_region_metrics(ch, lab, ev_widths[r], profiles, half_width)
        regions_iter0[ROLES[r]] = per_region_metrics(ch0, lab0[r], iter0_w, profiles,
                                                     half_width)
    if save_data is not None:
        np.savez_compressed(
            save_data, **{k: np.concatenate(v) for k, v in raw.items()},
            heldout_states0=held[0].states, heldout_y0=held[0].choice,
            heldout_q0=held[0].q, heldout_w0=ev_widths[0], heldout_states1=held[1].states,
            heldout_y1=held[1].choice, heldout_q1=held[1].q, heldout_w1=ev_widths[1],
            iter0_states=iter0, iter0_w=iter0_w, iter0_y0=lab0[0].choice,
            iter0_y1=lab0[1].choice)
    eval_seconds = time.perf_counter() - t_eval
    total = time.perf_counter() - t_start

    import torch as _t

    metrics = {
        "seed": seed,
        "iterations": iterations,
        "samples_per_iteration": samples_per_iteration,
        "epochs": epochs,
        "final_epochs": final_epochs,
        "hidden": list(hidden),
        "n_features": n_features(cfg, version),
        "feature_version": version,
        "record_cap_per_call": cap,
        "lane_width_range": None if lane_width_range is None else list(lane_width_range),
        "rollout_lateral_augment": augment,
        "rollout_straddling_vehicles": straddle,
        "domain": domain,
        "history": history,
        "heldout_final_distribution": final,
        "heldout_final_distribution_info": ev_info,
        "heldout_iteration0_family": final_iter0,
        "heldout_per_region": regions,
        "heldout_iteration0_per_region": regions_iter0,
        "target_top1": 0.95,
        "meets_target": {k: bool(v["top1"] >= 0.95) for k, v in final.items()},
        "expert_label_seconds": label_seconds,
        "expert_labelled_states": n_labelled,
        "expert_label_ms_per_state_and_role": 1e3 * label_seconds / max(1, 2 * n_labelled),
        "eval_seconds": eval_seconds,
        "training_seconds_total": total,
        "fingerprint": fp,
        "fingerprint_digest": fingerprint_digest(fp),
        "environment": {"python": platform.python_version(), "torch": _t.__version__,
                        "numpy": np.__version__, "cpus": os.cpu_count(),
                        "machine": platform.machine()},
        "command": "lfgc-opt train-policies " + " ".join(
            [f"--iterations {iterations}", f"--samples {samples_per_iteration}",
             f"--epochs {epochs}", f"--final-epochs {final_epochs}",
             f"--hidden {','.join(map(str, hidden))}", f"--batch-size {batch_size}",
             f"--lr {lr:g}", f"--seed {seed}",
             "--lane-widths " + ("road" if lane_width_range is None else
                                 ",".join(f"{v:g}" for v in lane_width_range))]),
        "batch_size": batch_size,
        "lr": lr,
    }
    if write:
        training = {"seed": seed, "iterations": iterations,
                    "samples_per_iteration": samples_per_iteration,
                    "heldout_top1": {k: v["top1"] for k, v in final.items()}}
        metrics["sha256"] = _save_models(out_dir, fits, hidden, fp, version, domain, training)
        (out_dir / "model_card.json").write_text(json.dumps(metrics, indent=2) + "\n")
        metrics = mark_exact_regions(out_dir)
    return metrics


def exact_regions_from(metrics: dict, threshold: float = REGION_MIN_AGREEMENT) -> list:
    """Regions (:data:`REGIONS`) whose closed-loop held-out first-control agreement is
    below ``threshold`` for either role (see :data:`REGION_MIN_AGREEMENT`)."""
    out = []
    per = metrics.get("heldout_per_region", {})
    for region in REGIONS:
        vals = [per[role][region]["all"]["first_control_agreement"]
                for role in per if region in per[role]]
        if vals and min(vals) < threshold:
            out.append(region)
    return out


def mark_exact_regions(model_dir, threshold: float = REGION_MIN_AGREEMENT) -> dict:
    """Write ``exact_regions`` (:func:`exact_regions_from` the card's held-out numbers)
    into both model files of ``model_dir``, then refresh the card (``exact_regions``,
    ``region_min_agreement``, ``sha256``, ``MODEL_CARD.md``). Returns the card."""
    import torch

    model_dir = Path(model_dir)
    card = json.loads((model_dir / "model_card.json").read_text())
    regions = exact_regions_from(card, threshold)
    digests = {}
    for name in MODEL_FILES.values():
        path = model_dir / name
        payload = torch.load(path, map_location="cpu", weights_only=True)
        payload["exact_regions"] = list(regions)
        tmp = path.with_suffix(path.suffix + ".tmp")
        torch.save(payload, tmp)
        tmp.replace(path)
        digests[name] = sha256_of(path)
    card["exact_regions"] = regions
    card["region_min_agreement"] = threshold
    card["sha256"] = digests
    (model_dir / "model_card.json").write_text(json.dumps(card, indent=2) + "\n")
    (model_dir / "MODEL_CARD.md").write_text(model_card_markdown(card))
    return card


class _LearnerOnRoads:
    """``learner(road) -> LearnedPolicy`` of fixed fits, one policy per lane width."""

    def __init__(self, fits, cfg):
        self.fits, self.cfg, self.cache = dict(fits), cfg, {}

    def __call__(self, road_w):
        if road_w.lane_width not in self.cache:
            self.cache[road_w.lane_width] = policy_from_fits(self.fits, self.cfg, road_w)
        return self.cache[road_w.lane_width]


def _choose_grouped(policy_for, states, widths, role, road):
    """The learner's choice for states on roads of different lane widths."""
    out = np.empty(len(states), np.int64)
    for w in np.unique(widths):
        sel = np.asarray(widths) == w
        out[sel] = policy_for(road_with(road, w)).choose(states[sel], role)
    return out


def _save_models(folder, fits, hidden, fp, version, domain, training) -> dict:
    """Write ``leader.pt`` / ``follower.pt``; returns their SHA-256 ``{file: hex}``."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    digests = {}
    for r in (0, 1):
        f = fits[r]
        name = MODEL_FILES[ROLES[r]]
        save_model(folder / name, role=ROLES[r], state_dict=f["state_dict"], hidden=hidden,
                   feature_mean=f["feature_mean"], feature_std=f["feature_std"],
                   fingerprint=fp, training=training, feature_version=version, domain=domain)
        digests[name] = sha256_of(folder / name)
    if training.get("complete") is False:  # a checkpoint: no model card, only checksums
        (folder / "sha256.json").write_text(json.dumps(digests, indent=2) + "\n")
    return digests


# --------------------------------------------------------------------------- model card
def model_card_markdown(m: dict) -> str:
    """Human-readable model card from the metrics dict."""
    fin, it0 = m["heldout_final_distribution"], m["heldout_iteration0_family"]
    lines = [
        "# Model card: LFGC leader / follower policy networks",
        "",
        "Imitation of the exact leader-follower game (eqs. (8)-(11) "
        "`eq:lf_leader_opt_act`-`eq:lf_Q_follower` of the paper) by DAgger (eqs. (12)-(13) "
        "`eq:dataset_aggregation`)",
        "(`lfgc_opt/training.py`); one MLP per role, "
        f"{m['n_features']} relative features -> {' -> '.join(map(str, m['hidden']))} (ReLU)"
        " -> 81 logits (vehicle k's trajectories). Files: `leader.pt`, `follower.pt`.",
        "",
        f"Regenerate: `{m['command']}` (or `python -m lfgc_opt.training ...`).",
        "",
        "## Held-out agreement with the expert",
        "",
        "States from the final learner's own closed-loop distribution (one more rollout",
        "round after training with a separate seed, never trained on; per role, the states",
        "that role's network was queried on). *Top-1* compares with the expert's",
        "tie-broken choice (the headline number); *up to ties* counts a choice whose Q value",
        "is within 1e-9 (relative) of the best. Regret = Q(expert choice) - Q(learned choice)",
        "from `solve_pair_games`' `q_k`. Control MAE = mean |first acceleration learned -",
        "first acceleration expert| in m/s^2.",
        "",
        "| role | states | top-1 | top-1 up to ties | first-control agreement | "
        "control MAE [m/s^2] | mean regret | p99 regret | max regret | target >= 95 % |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for role, v in fin.items():
        lines.append(
            f"| {role} | {v['n']} | {100 * v['top1']:.2f} % | {100 * v['top1_up_to_ties']:.2f} %"
            f" | {100 * v['first_control_agreement']:.2f} % | {v['first_control_mae']:.4f} | "
            f"{v['regret_mean']:.4f} | {v['regret_p99']:.3f} | {v['regret_max']:.2f} | "
            f"{'met' if v['top1'] >= m['target_top1'] else 'NOT met'} |")
    lines += [
        "",
        "Same metrics on fresh states of the iteration-0 scenario family:",
        "",
        "| role | states | top-1 | top-1 up to ties | control MAE [m/s^2] | mean regret |",
        "|---|---|---|---|---|---|",
    ]
    for role, v in it0.items():
        lines.append(f"| {role} | {v['n']} | {100 * v['top1']:.2f} % | "
                     f"{100 * v['top1_up_to_ties']:.2f} % | {v['first_control_mae']:.4f} | "
                     f"{v['regret_mean']:.4f} |")
    lines += _domain_and_region_lines(m)
    lines += [
        "",
        "## Training data per DAgger iteration",
        "",
        "Every new state is labelled by the expert for both roles; the rollout states are half",
        "from the leader network's queries and half from the follower's.",
        "",
        "| iteration | source | new states per role | aggregate per role | rollout episodes |"
        " learner top-1 before retraining (leader / follower) | train top-1 (leader / "
        "follower) | seconds |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for h in m["history"]:
        pre = "-"
        if "leader_pre_train" in h:
            pre = (f"{100 * h['leader_pre_train']['top1']:.2f} % / "
                   f"{100 * h['follower_pre_train']['top1']:.2f} %")
        eps = h.get("rollouts", {}).get("episodes", "-")
        lines.append(
            f"| {h['iteration']} | {h['source']} | {h['leader_new_samples']} | "
            f"{h['leader_aggregate_samples']} | {eps} | {pre} | "
            f"{100 * h['leader_train_top1']:.2f} % / {100 * h['follower_train_top1']:.2f} % | "
            f"{h['seconds']:.0f} |")
    lines += [
        "",
        "## Cost and reproducibility",
        "",
        f"- training time (from scratch, everything incl. evaluation): "
        f"{m['training_seconds_total'] / 60:.1f} min on {m['environment']['cpus']} CPUs "
        f"(torch {m['environment']['torch']}, one torch thread);",
        f"- expert labelling: {m['expert_label_seconds']:.0f} s, "
        f"{m['expert_labelled_states']} states, {m['expert_label_ms_per_state_and_role']:.2f} ms"
        " per state and role (both roles from one evaluation of the reward matrices);",
        f"- seed {m['seed']}; iterations {m['iterations']}; {m['samples_per_iteration']} new"
        f" states per iteration; {m['epochs']} epochs per round (warm start), "
        f"{m['final_epochs']} in the last; batch {m.get('batch_size', '-')}, "
        f"peak learning rate {m.get('lr', '-')} (Adam, one-cycle schedule).",
        "",
        "## Configuration fingerprint",
        "",
        f"Digest `{m['fingerprint_digest']}`. Loading checks every entry except",
        "`road.accel_lane_end`, `road.n_main_lanes` and `library.dt_fine` (the road enters",
        "the features only as the ego's distance to the lane end; the game involves only the",
        "acceleration lane and the target lane and samples at dT); a `road.lane_width_range`",
        "accepts every lane width inside it.",
        "",
        "```json",
        json.dumps(m["fingerprint"], indent=1),
        "```",
        "",
    ]
    return "\n".join(lines)


def _pct(v) -> str:
    return f"{100 * v:.1f} %"


def _domain_and_region_lines(m: dict) -> list[str]:
    """Model-card sections: training domain, per-region agreement, checksums."""
    lines: list[str] = []
    regions = m.get("heldout_per_region")
    if regions:
        lines += [
            "",
            "## Held-out agreement per region",
            "",
            "Same held-out states, split by the interacting vehicle's lateral position "
            "(vehicle half width h, lane width w: *acceleration lane* y_k <= w/2 - h, "
            "*straddling* the marking |y_k - w/2| < h, *target lane* up to 1.5 w, *beyond*) "
            "and lane width. Each cell: top-1 / top-1 up to ties / first-control agreement "
            "(n states).",
            "",
            "| role | held-out set | region | all widths | "
            + " | ".join(b[0] for b in WIDTH_BINS) + " |",
            "|---|---|---|---|" + "---|" * len(WIDTH_BINS),
        ]
        for source, key in (("closed-loop", "heldout_per_region"),
                            ("iteration-0 family", "heldout_iteration0_per_region")):
            for role, per in m.get(key, {}).items():
                for region, cells in per.items():
                    row = [role, source, region]
                    for width in ("all", *(b[0] for b in WIDTH_BINS)):
                        v = cells.get(width)
                        row.append("-" if v is None else
                                   f"{_pct(v['top1'])} / {_pct(v.get('top1_up_to_ties', 0))}"
                                   f" / {_pct(v['first_control_agreement'])} (n={v['n']})")
                    lines.append("| " + " | ".join(row) + " |")
    dom = m.get("domain")
    if dom:
        lines += [
            "",
            "## Training domain (out-of-domain queries go to the exact game)",
            "",
            "Range of each quantity over every training state (`lfgc_opt.learned."
            "DOMAIN_FEATURES`); `LearnedPolicy` answers a pair state outside any range "
            "(widened by `DOMAIN_MARGIN` = 2 % of the span) by the exact game, and counts it "
            "in `LearnedPolicy.diagnostics`. dx and d_end are clipped like features 0 and 1: "
            "a range reaching the clip bound accepts everything beyond it.",
            "",
            "| quantity | min | max |",
            "|---|---|---|",
        ]
        for k, (lo, hi) in dom.items():
            lines.append(f"| {k} | {lo:.3f} | {hi:.3f} |")
        lines += ["", "Not covered: vehicle footprints other than the configured "
                  "length x width (the pair state carries no size; `geometry.length` / "
                  "`width` are in the fingerprint)."]
    if "exact_regions" in m:
        regs = m["exact_regions"]
        lines += [
            "",
            "## Regions answered by the exact game",
            "",
            f"Regions whose closed-loop held-out first-control agreement is below "
            f"{100 * m.get('region_min_agreement', REGION_MIN_AGREEMENT):.0f} % for either "
            f"role: **{', '.join(regs) if regs else 'none'}**. `LearnedPolicy` answers k "
            "there by the exact game even inside the domain (`exact_regions=()` trusts the "
            "networks everywhere in the domain: faster, less faithful there).",
        ]
    if m.get("sha256"):
        lines += ["", "## Checksums (SHA-256)", ""]
        lines += [f"- `{k}`: `{v}`" for k, v in m["sha256"].items()]
    return lines


# --------------------------------------------------------------------------------- CLI
def build_parser() -> argparse.ArgumentParser:
    p = ArgumentParser(
        prog="lfgc-opt train-policies",
        description="Train the leader/follower policy networks by DAgger on the exact game "
                    "(default configuration LFGCConfig() and the lane geometry of the LF "
                    "scenarios) and write leader.pt, follower.pt and the model card.")
    p.add_argument("--out-dir", type=Path, default=None,
                   help="output folder (default: the shipped models folder, lfgc_opt.models)")
    p.add_argument("--iterations", type=positive_int, default=5,
                   help="DAgger iterations (default 5)")
    p.add_argument("--samples", type=positive_int, default=90000,
                   help="new states per iteration, each labelled for both roles "
                        "(default 90000)")
    p.add_argument("--epochs", type=positive_int, default=6,
                   help="training epochs per iteration, warm-started (default 6)")
    p.add_argument("--final-epochs", type=positive_int, default=None,
                   help="epochs in the last iteration (default 4 x --epochs)")
    p.add_argument("--eval-samples", type=positive_int, default=None,
                   help="held-out states per role (default samples / 3)")
    p.add_argument("--hidden", type=str, default=",".join(map(str, DEFAULT_HIDDEN)),
                   help="hidden layer widths, comma separated (default 96,96,96,96,96)")
    p.add_argument("--batch-size", type=positive_int, default=1024,
                   help="minibatch size (default 1024)")
    p.add_argument("--lr", type=positive_float, default=3e-3,
                   help="peak learning rate (default 3e-3)")
    p.add_argument("--save-data", type=Path, default=None,
                   help="also write the aggregated data set to this .npz file")
    p.add_argument("--seed", type=nonnegative_int, default=0, help="random seed (default 0)")
    p.add_argument("--lane-widths", type=str, default="3.0,4.5",
                   help="range of training lane widths 'lo,hi' in m (lane-normalised "
                        "features; default 3.0,4.5), or 'road' for the LF road's 3.7 m only")
    p.add_argument("--checkpoints", action="store_true",
                   help="also write each DAgger round's networks to OUT_DIR/checkpoints/")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    p.add_argument("--debug", action="store_true", help="show tracebacks of errors")
    return p


def parse_hidden(text: str) -> tuple[int, ...]:
    """``--hidden``: comma-separated layer widths, each an integer >= 1, at least one."""
    parts = [h.strip() for h in text.split(",")]
    try:
        hidden = tuple(int(h) for h in parts)
    except ValueError:
        raise CLIError(f"--hidden {text!r} must be comma-separated integers >= 1, e.g. "
                       f"96,96") from None
    if not hidden or any(h < 1 for h in hidden):
        raise CLIError(f"--hidden {text!r}: every layer width must be an integer >= 1")
    if any(h > 100_000 for h in hidden):
        raise CLIError(f"--hidden {text!r}: layer widths above 100000 are not plausible")
    return hidden


def main(argv=None) -> int:
    """``lfgc-opt train-policies`` / ``python -m lfgc_opt.training``: errors are one line
    ``error: ...`` (exit status 2), ``--debug`` shows the traceback."""
    return run_cli(_main, argv)


def _main(argv) -> int:
    args = build_parser().parse_args(argv)
    hidden = parse_hidden(args.hidden)
    if args.out_dir is not None:
        writable_dir("--out-dir", args.out_dir)
    if args.save_data is not None:
        writable_file("--save-data", args.save_data)
    lw_range = None
    if args.lane_widths.strip() != "road":
        try:
            lo, hi = (float(v) for v in args.lane_widths.split(","))
        except ValueError:
            raise CLIError(f"--lane-widths must be 'lo,hi' in m or 'road', got "
                           f"{args.lane_widths!r}") from None
        if not 0 < lo <= hi:
            raise CLIError(f"--lane-widths must be 'lo,hi' with 0 < lo <= hi, got "
                           f"{args.lane_widths!r}")
        lw_range = (lo, hi)
    m = train_policies(args.out_dir, iterations=args.iterations,
                       samples_per_iteration=args.samples, epochs=args.epochs, seed=args.seed,
                       eval_samples=args.eval_samples, hidden=hidden,
                       final_epochs=args.final_epochs, batch_size=args.batch_size, lr=args.lr,
                       save_data=args.save_data, progress=not args.no_progress,
                       lane_width_range=lw_range, checkpoints=args.checkpoints)
    out = args.out_dir or default_model_dir()
    for role, v in m["heldout_final_distribution"].items():
        print(f"{role:8s}: top-1 {100 * v['top1']:.2f} %  up to ties "
              f"{100 * v['top1_up_to_ties']:.2f} %  control MAE {v['first_control_mae']:.4f}"
              f" m/s^2  mean regret {v['regret_mean']:.4f}")
    print(f"training time {m['training_seconds_total'] / 60:.1f} min; models in {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
