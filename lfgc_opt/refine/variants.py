"""The refined controller variant, fallback counting and ride-quality metrics.

Controllers are built by name in :mod:`lfgc_opt.registry` (``make_controller`` is
re-exported here); the names:

- ``"sampled"``: the paper's controller, :class:`~lfgc_opt.controller.SampledLFGC`;
- ``"refined-ipopt"`` / ``"refined-sqp"`` (/ ``"refined-sqp-daqp"``, ``"refined-sqp-osqp"``):
  :class:`RefinedLFGC`, the same sampled controller (same policy, same decision)
  followed by the CasADi refinement of :mod:`lfgc_opt.refine.refiner` with IPOPT or with
  ``sqpmethod`` + ``qrqp`` (/ DAQP, OSQP; solver names: :mod:`lfgc_opt.refine.solvers`);
- ``"optimised"``: :class:`lfgc_opt.refine.optimised.OptimisedLFGC`, the gap-choosing
  optimised MPC (one NLP per candidate outcome, the sampled plan as its fallback).

Lane-change bookkeeping of a refined plan
-----------------------------------------
The simulator follows ``Plan.plan_states`` and declares success as soon as a sample has
``lc_elapsed < 0`` and ``lane == target``. A refined plan copies ``[lc_elapsed, lane]``
sample by sample from the sampled plan it refines (so the next step's library is built
in the right mode: keeping, mid-change with the right elapsed time, merged), and makes
that bookkeeping true physically: on every sample where the sampled plan's lane change is
complete, the NLP pins the refined ``y`` to ``|y - y_target| <= RefineConfig.lane_tol``
(0.15 m, node bounds) and the verification rejects (-> fallback to the sampled plan) any
refined plan that is not there. A refined merge is therefore declared at the same
instant as the sampled plan's and with the ego within 0.15 m of the target-lane centre.
"""

from __future__ import annotations

import time
from dataclasses import replace

import numpy as np

from ..config import LFGCConfig
from ..controller import Observation, Plan, SampledLFGC
from ..policies import Policy
from ..registry import (  # noqa: F401 - make_controller re-exported
    CONTROLLER_NAMES,
    make_controller,
    resolve_policy,
)
from ..road import MergeRoad, require_same_road
from ..stats import median_p90
from .refiner import TrajectoryRefiner

#: every controller name (one tuple, :data:`lfgc_opt.registry.CONTROLLER_NAMES`)
VARIANTS = CONTROLLER_NAMES


class RefinedLFGC:
    """Sampled LFGC step followed by the NLP refinement of the chosen plan.

    ``step(obs)`` runs the wrapped :class:`SampledLFGC` (beliefs, library, game
    predictions, chance-constrained choice), then :meth:`TrajectoryRefiner.refine`. The
    returned :class:`Plan` is the refined one (or the sampled one on fallback); its
    ``diagnostics`` are the sampled step's, with ``compute_time`` covering both stages and
    ``info["refine"] = {solver, status, iterations, solve_time, fallback, reason,
    cost_sampled, cost_refined, ...}`` and ``info["sampled_time"]``.
    ``Diagnostics.fallback`` keeps its meaning (the sampled controller found no feasible
    candidate); refinement fallbacks are counted in ``refiner.stats``.
    """

    def __init__(self, sampled: SampledLFGC, refiner: TrajectoryRefiner, name: str = "refined"):
        self.sampled = sampled
        self.refiner = refiner
        self.name = name
        self.cfg = sampled.cfg
        self.road = sampled.road
        require_same_road(self.road, refiner, "RefinedLFGC", "refiner")
        self.last_result = None
        self.fallbacks = FallbackCounter()

    @property
    def policy(self) -> Policy:
        return self.sampled.policy

    def reset(self) -> None:
        self.sampled.reset()
        self.refiner.reset()
        self.last_result = None
        self.fallbacks.clear()

    def fallback_stats(self) -> dict:
        """Refinement fallbacks of the current episode (:class:`FallbackCounter`)."""
        return self.fallbacks.as_dict()

    def step(self, obs: Observation) -> Plan:
        t0 = time.perf_counter()
        plan = self.sampled.step(obs)
        t_sampled = time.perf_counter() - t0
        res = self.refiner.refine(obs, plan)
        self.last_result = res
        self.fallbacks.count(res.fallback, res.reason, plan.diagnostics.fallback)
        # The refined plan gets its own Diagnostics (a copy, with its own info dict): the
        # sampled step's object, which the refiner hands back on a fallback, is not changed.
        d = replace(res.plan.diagnostics, info=dict(res.plan.diagnostics.info))
        d.info["refine"] = res.info()
        d.info["sampled_time"] = t_sampled
        d.compute_time = time.perf_counter() - t0
        return replace(res.plan, diagnostics=d)


def fallback_reason_key(reason: str) -> str:
    """Reason class of a fallback message: its text before the first ':' (numbers such as
    "time_budget: 51.2 ms" dropped), keeping the sub-reason of ``verify`` and
    ``solver_status`` ("verify: chance constraint", "solver_status:
    Maximum_Iterations_Exceeded") and dropping parenthesised details."""
    head, _, rest = str(reason).partition(":")
    head = head.strip()
    if head == "optimised" and rest.strip():  # the optimised MPC: "optimised: <reason>"
        return f"optimised: {fallback_reason_key(rest.strip())}"
    if head in ("verify", "solver_status") and rest.strip():
        sub = rest.strip().split(" (")[0].split(":")[0].strip()
        return f"{head}: {sub}"
    return head.split(" (")[0]


class FallbackCounter:
    """Per-episode count of the steps at which an optimisation stage fell back to the
    sampled plan, by reason (:func:`fallback_reason_key`). ``sampled_fallback_steps``:
    steps where the sampled plan itself was the sampled controller's fallback (no
    feasible candidate); ``fallbacks_excl_sampled`` excludes them (the issue's 2 %
    criterion)."""

    def __init__(self):
        self.clear()

    def clear(self) -> None:
        self.steps = 0
        self.fallbacks = 0
        self.sampled_fallback_steps = 0
        self.fallbacks_excl_sampled = 0
        self.reasons: dict = {}

    def count(self, fallback: bool, reason: str, sampled_fallback: bool) -> None:
        self.steps += 1
        self.sampled_fallback_steps += bool(sampled_fallback)
        if fallback:
            self.fallbacks += 1
            self.fallbacks_excl_sampled += not sampled_fallback
            key = fallback_reason_key(reason)
            self.reasons[key] = self.reasons.get(key, 0) + 1

    def as_dict(self) -> dict:
        return {"steps": self.steps, "fallbacks": self.fallbacks,
                "sampled_fallback_steps": self.sampled_fallback_steps,
                "fallbacks_excl_sampled": self.fallbacks_excl_sampled,
                "reasons": dict(sorted(self.reasons.items()))}


def default_policy(cfg: LFGCConfig, road: MergeRoad, kind: str = "auto"):
    """``(policy, description)`` for the experiments: :func:`lfgc_opt.registry.resolve_policy`
    (``kind`` 'auto' / 'learned' / 'exact') and a one-line description of what was chosen
    (the reason when 'auto' fell back to the exact game)."""
    choice = resolve_policy(kind, cfg, road)
    if choice.kind == "learned":
        return choice.policy, "learned (lfgc_opt.learning.learned)"
    if choice.fallback is not None:
        why = choice.fallback.splitlines()[0]
        return choice.policy, f"exact game (learned policy unavailable: {why})"
    return choice.policy, "exact game"


# ------------------------------------------------------------------------ ride metrics
def ride_metrics(ego, dt: float) -> dict:
    """Comfort metrics of an executed ego trajectory ``(T, 4)`` [x, y, v, psi] on a grid dt.

    ``psi`` is the direction of travel (the simulator's pose). By finite differences:
    longitudinal (along the path) acceleration ``a = dv/dt``, lateral acceleration
    ``a_lat = v dpsi/dt``, longitudinal jerk ``da/dt`` (``jerk_long_*``), lateral jerk
    ``da_lat/dt`` (``jerk_lat_*``) and the jerk magnitude ``sqrt(j_long^2 + j_lat^2)``
    (``jerk_*``: ``jerk_rms`` is longitudinal + lateral). RMS and peak of each; nan when
    fewer than 4 samples. The simulator's ``EpisodeResult.jerk_x_rms`` is a third quantity,
    the road-x jerk of the planning state (docs/design.md "Ride metrics").
    """
    e = np.asarray(ego, dtype=float)
    keys = ("jerk_rms", "jerk_peak", "jerk_long_rms", "jerk_long_peak", "jerk_lat_rms",
            "acc_long_rms", "acc_long_peak", "lat_acc_rms", "lat_acc_peak")
    if e.ndim != 2 or e.shape[1] < 4 or len(e) < 4:
        return {k: float("nan") for k in keys}
    v, psi = e[:, 2], np.unwrap(e[:, 3])
    a_long = np.diff(v) / dt
    v_mid = 0.5 * (v[1:] + v[:-1])
    a_lat = v_mid * np.diff(psi) / dt
    j_long = np.diff(a_long) / dt
    j_lat = np.diff(a_lat) / dt
    j = np.hypot(j_long, j_lat)

    def rms(x):
        return float(np.sqrt(np.mean(np.square(x))))

    return {
        "jerk_rms": rms(j),
        "jerk_peak": float(np.max(j)),
        "jerk_long_rms": rms(j_long),
        "jerk_long_peak": float(np.max(np.abs(j_long))),
        "jerk_lat_rms": rms(j_lat),
        "acc_long_rms": rms(a_long),
        "acc_long_peak": float(np.max(np.abs(a_long))),
        "lat_acc_rms": rms(a_lat),
        "lat_acc_peak": float(np.max(np.abs(a_lat))),
    }


def step_time_stats(step_times) -> dict:
    """Median and 90th percentile of per-step compute times, in milliseconds (nan for no
    steps): :func:`lfgc_opt.stats.median_p90` as the comparison's dict."""
    med, p90 = median_p90(step_times, 1e3)
    nan = float("nan")
    return {"median_ms": nan if med is None else med, "p90_ms": nan if p90 is None else p90}


# ------------------------------------------------------------------ random scenarios
def random_scenarios(n: int = 20, seed: int = 0, road: MergeRoad | None = None,
                     duration: float = 30.0) -> list:
    """The comparison's ``n`` seeded random merges:
    :func:`lfgc_opt.sim.generator.comparison_scenarios` (the one home of the random-merge
    samplers; imported here on use, ``sim`` sits above ``refine``)."""
    from ..sim.generator import comparison_scenarios

    return comparison_scenarios(n, seed=seed, road=road, duration=duration)
