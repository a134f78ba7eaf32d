"""The data of DAgger (Sec. III-B, eqs. (12)-(13) `eq:dataset_aggregation`): pair states and
their expert labels.

- iteration 0: states of the forced-merge scenario family (:func:`sample_scenario_states`,
  :func:`sample_domain_states`), on lane widths drawn from :data:`LANE_WIDTH_RANGE`;
- iterations 1..: the states the current learner is asked about in closed-loop rollouts
  (:class:`RecordingPolicy`, :func:`collect_rollout_states`);
- labels: the exact game's choices for both roles (:func:`label_states`; the follower-optimal
  set :func:`lfgc_opt.game.optimal_set`), and the agreement metrics of a learner against them.

:mod:`lfgc_opt.learning.training` fits the networks and runs the DAgger loop.

Size (~510 lines): the three sources of DAgger states and their labelling share the
lane-width sampling and the agreement metrics; kept together deliberately.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass

import numpy as np
from tqdm.auto import tqdm

from ..config import LFGCConfig
from ..controller import SampledLFGC
from ..game import EGO_DIM, PAIR_DIM, ROLES, optimal_set, reward_matrices, solve_pair_games
from ..policies import Policy
from ..road import MergeRoad
from ..sim.generator import dagger_scenario
from ..sim.simulator import run_episode
from ..trajectories import build_ego_library, initial_ego_state
from .learned import (
    FEATURE_VERSION,
    REGIONS,
    domain_values,
    file_sha256,
    n_features,
    pair_features,
    region_of,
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
    :func:`lfgc_opt.sim.generator.dagger_scenario`.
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
        res = run_episode(dagger_scenario(rng, cfg, road_w, name=f"dagger-{episodes}",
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
    """:func:`lfgc_opt.learning.learned.domain_values` of states on roads of different widths."""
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


#: Hex SHA-256 of a file (the model card's ``sha256`` entries): the loader's own helper,
#: so the digests written and the digests checked come from one definition.
sha256_of = file_sha256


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
