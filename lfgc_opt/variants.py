"""Controller variants selectable by name, and ride-quality metrics.

- ``"sampled"``: the paper's controller, :class:`~lfgc_opt.controller.SampledLFGC`;
- ``"refined-ipopt"`` / ``"refined-sqp"``: :class:`RefinedLFGC`, the same sampled
  controller (same policy, same decision) followed by the CasADi refinement of
  :mod:`lfgc_opt.refine` with IPOPT or with ``sqpmethod`` + ``qrqp``.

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

import numpy as np

from .config import LFGCConfig
from .controller import Observation, Plan, SampledLFGC
from .policies import Policy
from .refine import RefineConfig, TrajectoryRefiner
from .road import MergeRoad
from .validation import LFGCInputError

VARIANTS = ("sampled", "refined-ipopt", "refined-sqp")
_SOLVER_OF = {"refined-ipopt": "ipopt", "refined-sqp": "sqpmethod"}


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
        self.last_result = None

    @property
    def policy(self) -> Policy:
        return self.sampled.policy

    def reset(self) -> None:
        self.sampled.reset()
        self.refiner.reset()
        self.last_result = None

    def step(self, obs: Observation) -> Plan:
        t0 = time.perf_counter()
        plan = self.sampled.step(obs)
        t_sampled = time.perf_counter() - t0
        res = self.refiner.refine(obs, plan)
        self.last_result = res
        out = res.plan
        d = out.diagnostics
        d.info["refine"] = res.info()
        d.info["sampled_time"] = t_sampled
        d.compute_time = time.perf_counter() - t0
        return out


def make_controller(name: str, cfg: LFGCConfig | None = None, road: MergeRoad | None = None,
                    policy: Policy | None = None, refine_cfg: RefineConfig | None = None):
    """A controller by variant name (one of :data:`VARIANTS`)."""
    if name not in VARIANTS:
        raise LFGCInputError(
            f"unknown controller variant {name!r}; expected one of {', '.join(VARIANTS)}"
        )
    cfg = cfg or LFGCConfig()
    road = road or MergeRoad()
    sampled = SampledLFGC(cfg, road, policy)
    if name == "sampled":
        return sampled
    refiner = TrajectoryRefiner(cfg, road, solver=_SOLVER_OF[name], refine_cfg=refine_cfg)
    return RefinedLFGC(sampled, refiner, name=name)


def default_policy(cfg: LFGCConfig, road: MergeRoad, kind: str = "auto"):
    """``(policy, description)`` for the experiments.

    ``kind``: ``"auto"`` -- the learned networks (:meth:`LearnedPolicy.from_package`) if
    the module and its model files are available and match the configuration, else the
    exact game with a :class:`~lfgc_opt.policies.PredictorFallbackWarning` naming the
    reason and the cost (the description says why too); ``"learned"`` (raises if
    unavailable); ``"exact"``.
    """
    from .policies import ExactGamePolicy, warn_exact_fallback

    if kind not in ("auto", "learned", "exact"):
        raise LFGCInputError(f"unknown policy kind {kind!r}; expected one of auto, learned, exact")
    if kind in ("auto", "learned"):
        try:
            from .learned import LearnedPolicy

            return LearnedPolicy.from_package(cfg, road), "learned (lfgc_opt.learned)"
        except Exception as exc:  # noqa: BLE001 -- missing module or model files
            if kind == "learned":
                raise
            why = f"{type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}"
            warn_exact_fallback(why)
            return ExactGamePolicy(cfg, road), f"exact game (learned policy unavailable: {why})"
    return ExactGamePolicy(cfg, road), "exact game"


# ------------------------------------------------------------------------ ride metrics
def ride_metrics(ego, dt: float) -> dict:
    """Comfort metrics of an executed ego trajectory ``(T, 4)`` [x, y, v, psi] on a grid dt.

    ``psi`` is the direction of travel (the simulator's pose). By finite differences:
    longitudinal acceleration ``a = dv/dt``, lateral acceleration ``a_lat = v dpsi/dt``,
    longitudinal jerk ``da/dt``, lateral jerk ``da_lat/dt`` and the jerk magnitude
    ``sqrt(j_long^2 + j_lat^2)``. RMS and peak of each; nan when fewer than 4 samples.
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
    """Median and 90th percentile of per-step compute times, in milliseconds."""
    st = np.asarray(step_times, dtype=float)
    if st.size == 0:
        return {"median_ms": float("nan"), "p90_ms": float("nan")}
    return {"median_ms": float(np.median(st) * 1e3), "p90_ms": float(np.percentile(st, 90) * 1e3)}


# ------------------------------------------------------------------ random scenarios
def random_scenarios(n: int = 20, seed: int = 0, road: MergeRoad | None = None,
                     duration: float = 30.0) -> list:
    """``n`` seeded forced-merge scenarios with 1-3 game-driven vehicles in the target lane.

    Ego at x = 0 with v ~ U[20, 28] m/s. The game-driven (leader/follower, drawn 50/50)
    vehicles are numbered front to back: the front one at x ~ U[-25, 25] m, each next one
    behind the previous by a centre gap ~ U[16, 34] m (>= two c-zone lengths), speeds ~
    U[20, 28] m/s. With probability 1/2 a constant-speed environment (non-interacting)
    vehicle drives in the second main lane near the ego. Road: the LF cases' road.
    """
    from .scenarios import LF_ROAD
    from .simulator import Scenario, VehicleSpec

    road = road or LF_ROAD
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        ego_v = float(rng.uniform(20.0, 28.0))
        k = int(rng.integers(1, 4))
        x = float(rng.uniform(-25.0, 25.0))
        vehicles = []
        for j in range(k):
            if j:
                x -= float(rng.uniform(16.0, 34.0))
            vehicles.append(VehicleSpec(vehicle_id=j + 1, x=round(x, 2),
                                        v=round(float(rng.uniform(20.0, 28.0)), 2), lane=1,
                                        driver=str(rng.choice(["leader", "follower"]))))
        if road.n_main_lanes >= 2 and rng.random() < 0.5:
            vehicles.append(VehicleSpec(vehicle_id=k + 1, x=round(float(rng.uniform(-40, 40)), 2),
                                        v=round(float(rng.uniform(20.0, 30.0)), 2), lane=2,
                                        driver="constant", interacting=False))
        out.append(Scenario(name=f"rand-{seed}-{i:02d}", ego_x=0.0, ego_v=round(ego_v, 2),
                            vehicles=tuple(vehicles), road=road, duration=duration))
    return out
