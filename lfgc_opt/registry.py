"""The one place that names controllers and game predictors (policies).

Every entry point -- the CLI, the campaign episodes, the US-101 replays, the variant
comparison, highway-env -- builds its controller with :func:`make_controller` and its
predictor with :func:`make_policy` / :func:`resolve_policy`, so a name means the same
controller everywhere and an unknown name fails the same way
(:class:`~lfgc_opt.validation.LFGCInputError` listing the known names).

Controllers (:data:`CONTROLLER_NAMES`)
--------------------------------------
- ``"sampled"``: the paper's controller, :class:`~lfgc_opt.controller.SampledLFGC`
  (multi-vehicle MPC `eq:opt_expect_reward` (22) over the sampled library, beliefs by
  `eq:belief_update` (19)). The old campaign name ``"lfgc"`` is accepted as an alias
  (:data:`CONTROLLER_ALIASES`); the controller built is the same and is named
  ``"sampled"``.
- baselines of :mod:`lfgc_opt.baselines`: ``"cv-prediction"`` (constant-velocity
  predictions), ``"frozen-belief"`` (no role estimation), ``"rule-based"`` (IDM + MOBIL);
- ``"refined-<solver>"``: :class:`lfgc_opt.variants.RefinedLFGC`, the sampled plan
  refined by the CasADi NLP of :mod:`lfgc_opt.refine` (solver names: :mod:`lfgc_opt.solvers`);
- ``"optimised"``: :class:`lfgc_opt.optimised.OptimisedLFGC`, the gap-choosing NLP.

Policies (:data:`POLICY_NAMES`)
-------------------------------
``"exact"`` (the exact leader-follower game, eqs. (8)-(11)
`eq:lf_leader_opt_act`..`eq:lf_Q_follower`), ``"learned"`` (the shipped DAgger networks,
eqs. (12)-(13) `eq:dataset_aggregation`; raises if unavailable) and ``"auto"`` (learned if
available and matching, else the exact game with a
:class:`~lfgc_opt.policies.PredictorFallbackWarning` -- never silently).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

from .config import LFGCConfig
from .policies import ExactGamePolicy, Policy, warn_exact_fallback
from .road import MergeRoad
from .validation import LFGCInputError

#: refined variant -> solver name of :mod:`lfgc_opt.solvers`
REFINED_SOLVERS = {"refined-ipopt": "ipopt", "refined-sqp": "sqp", "refined-sqp-daqp": "sqp-daqp",
                   "refined-sqp-osqp": "sqp-osqp", "refined-fatrop": "fatrop",
                   "refined-sqp-hpipm": "sqp-hpipm"}
BASELINES = ("cv-prediction", "frozen-belief", "rule-based")
#: controllers that plan with an NLP after the sampled step (they take ``nlp_time_budget``)
NLP_CONTROLLERS = tuple(REFINED_SOLVERS) + ("optimised",)
#: every controller name, canonical spelling
CONTROLLER_NAMES = ("sampled",) + BASELINES + NLP_CONTROLLERS
#: old names still accepted -> canonical name
CONTROLLER_ALIASES = {"lfgc": "sampled"}
#: controllers that use a game predictor (``policy``)
POLICY_CONTROLLERS = ("sampled", "frozen-belief") + NLP_CONTROLLERS
POLICY_NAMES = ("auto", "learned", "exact")


def controller_name(name: str) -> str:
    """The canonical name of controller ``name`` (aliases resolved); unknown names raise
    :class:`LFGCInputError` listing the known ones."""
    if isinstance(name, str):
        name = CONTROLLER_ALIASES.get(name, name)
        if name in CONTROLLER_NAMES:
            return name
    aliases = ", ".join(f"{a} (= {c})" for a, c in CONTROLLER_ALIASES.items())
    raise LFGCInputError(f"unknown controller variant {name!r}; expected one of "
                         f"{', '.join(CONTROLLER_NAMES)} (aliases: {aliases})")


def is_controller_name(name: str) -> bool:
    return isinstance(name, str) and CONTROLLER_ALIASES.get(name, name) in CONTROLLER_NAMES


def controller_status(name: str) -> str:
    """'available', or 'not available (<why>)' when the modules controller ``name`` needs
    (CasADi for the NLP controllers) cannot be imported. Unknown names raise."""
    name = controller_name(name)
    if name not in NLP_CONTROLLERS:
        return "available"
    try:
        from .refine import optimised, refiner, variants  # noqa: F401
    except Exception as exc:  # noqa: BLE001 - any import failure means "not available"
        return f"not available ({type(exc).__name__}: {exc})"
    return "available"


def make_controller(name: str, cfg: LFGCConfig | None = None, road: MergeRoad | None = None,
                    policy: Policy | str | None = None, refine_cfg=None, opt_cfg=None,
                    nlp_time_budget: float | None = None):
    """A controller by name (:data:`CONTROLLER_NAMES` or an alias).

    ``policy``: the game predictor of the controllers that use one
    (:data:`POLICY_CONTROLLERS`) -- a :class:`~lfgc_opt.policies.Policy`, a name for
    :func:`make_policy`, or ``None`` (the exact game, :class:`SampledLFGC`'s default);
    ignored by ``cv-prediction`` and ``rule-based``. ``refine_cfg``: a
    :class:`~lfgc_opt.refine.RefineConfig` (refined variants); ``opt_cfg``: an
    :class:`~lfgc_opt.optimised.OptimisedConfig` (``optimised``). ``nlp_time_budget``
    [s]: the wall-clock budget per NLP solve of the refined / optimised variants instead
    of their defaults (50 / 80 ms). Those budgets make an episode depend on the machine's
    load (a solve over budget falls back to the sampled plan); a large budget (e.g. 10 s)
    makes outcomes reproducible on a busy machine, the iteration limits still bounding the
    work. It replaces the ``time_budget`` of ``refine_cfg`` / ``opt_cfg`` (their other
    fields are kept).
    """
    name = controller_name(name)
    cfg = cfg or LFGCConfig()
    road = road or MergeRoad()
    if name == "rule-based":
        from .experiments.baselines import RuleBasedMerger

        return RuleBasedMerger(cfg, road)
    from .controller import SampledLFGC

    if name == "cv-prediction":
        from .experiments.baselines import ConstantVelocityPolicy

        ctrl = SampledLFGC(cfg, road, ConstantVelocityPolicy(cfg, road))
        ctrl.name = "cv-prediction"
        return ctrl
    if isinstance(policy, str):
        policy = make_policy(policy, cfg, road)
    if name == "frozen-belief":
        from .experiments.baselines import FrozenBeliefLFGC

        return FrozenBeliefLFGC(cfg, road, policy)
    if name == "sampled":
        return SampledLFGC(cfg, road, policy)
    from .refine.refiner import RefineConfig

    # The optimisation variants' own settings of the controller configuration, None
    # keeping the configuration's: the merge room (RefineConfig.merge_room; None for the
    # refined and, since session 9, the optimised variant) and the optimised variant's
    # cut-in hypothesis, terminal condition and hold-speed hypothesis
    # (OptimisedConfig.cut_in, .terminal, .hold_speed_ahead) and its rule against aborts
    # from the target lane (OptimisedConfig.abort_from_target_lane).
    own = {}
    if name == "optimised":
        from .refine.optimised import OptimisedConfig

        ocfg = opt_cfg or OptimisedConfig()
        own["merge_room"] = ocfg.refine_cfg.merge_room
        own["cut_in"] = ocfg.cut_in
        own["hold_speed_ahead"] = ocfg.hold_speed_ahead
        own["abort_from_target_lane"] = ocfg.abort_from_target_lane
        own["terminal_lane_change"] = own["terminal_waiting"] = ocfg.terminal
    else:
        own["merge_room"] = (refine_cfg or RefineConfig()).merge_room
    own = {k: v for k, v in own.items() if v is not None}
    if own:
        cfg = dataclasses.replace(cfg, controller=dataclasses.replace(cfg.controller, **own))
    sampled = SampledLFGC(cfg, road, policy)
    if name == "optimised":
        from .refine.optimised import OptimisedConfig, OptimisedLFGC

        if nlp_time_budget is not None:
            opt_cfg = opt_cfg or OptimisedConfig()
            opt_cfg = dataclasses.replace(opt_cfg, refine_cfg=dataclasses.replace(
                opt_cfg.refine_cfg, time_budget=nlp_time_budget))
        return OptimisedLFGC(sampled, opt_cfg)
    from .refine.refiner import TrajectoryRefiner
    from .refine.solvers import solver_spec
    from .refine.variants import RefinedLFGC

    if nlp_time_budget is not None:
        refine_cfg = dataclasses.replace(refine_cfg or RefineConfig(), time_budget=nlp_time_budget)
    nlpsol, qpsol = solver_spec(REFINED_SOLVERS[name])
    refiner = TrajectoryRefiner(cfg, road, solver=nlpsol, refine_cfg=refine_cfg,
                                qpsol=qpsol or "qrqp")
    return RefinedLFGC(sampled, refiner, name=name)


# ---------------------------------------------------------------------------- policies
@dataclass
class PolicyChoice:
    """What :func:`resolve_policy` built: ``policy``; ``kind`` 'learned' or 'exact';
    ``fallback``: the reason ('ExcType: message') when 'auto' fell back to the exact game;
    ``trained_lane_width``: set when the learned networks were bound to a road of the
    trained lane width because the actual one was within the tolerance."""

    policy: Policy
    kind: str
    fallback: str | None = None
    trained_lane_width: float | None = None


def check_policy_name(name: str, field: str = "policy") -> str:
    if name not in POLICY_NAMES:
        raise LFGCInputError(f"unknown {field} {name!r}; expected one of "
                             f"{', '.join(POLICY_NAMES)}")
    return name


def resolve_policy(name: str, cfg: LFGCConfig, road: MergeRoad, *,
                   exact_cfg: LFGCConfig | None = None, policy_dir: str | None = None,
                   lane_width_tolerance: float = 0.0) -> PolicyChoice:
    """The predictor ``name`` (:data:`POLICY_NAMES`) for ``road``, and how it was chosen.

    ``exact_cfg``: the configuration of the exact game (default ``cfg``; the replays use
    the recording's, while the networks are loaded with the trained ``cfg``).
    ``policy_dir``: a folder with ``leader.pt`` / ``follower.pt`` instead of the shipped
    networks (a missing or mismatched model there raises, it does not fall back).
    ``lane_width_tolerance``: relative lane-width mismatch to the trained width (of
    :class:`MergeRoad`) accepted for the learned networks; they are then bound to a copy
    of the road with the trained width (their features are lane-normalised).
    """
    check_policy_name(name)
    exact_cfg = exact_cfg or cfg
    if name == "exact":
        return PolicyChoice(ExactGamePolicy(exact_cfg, road), "exact")
    from .learning.learned import LearnedPolicy

    if policy_dir:
        return PolicyChoice(LearnedPolicy.load(policy_dir, cfg, road), "learned")
    try:
        try:
            return PolicyChoice(LearnedPolicy.from_package(cfg, road), "learned")
        except Exception as first:  # noqa: BLE001
            nominal = MergeRoad().lane_width
            if not lane_width_tolerance or \
                    abs(road.lane_width - nominal) > lane_width_tolerance * nominal:
                raise
            alt = dataclasses.replace(road, lane_width=nominal)
            try:
                pol = LearnedPolicy.from_package(cfg, alt)
            except Exception:  # noqa: BLE001 - the first error is the informative one
                raise first from None
            return PolicyChoice(pol, "learned", trained_lane_width=nominal)
    except Exception as exc:  # noqa: BLE001 - missing module or model files: reported
        if name == "learned":
            raise
        why = f"{type(exc).__name__}: {exc}"
        warn_exact_fallback(why, stacklevel=4)
        return PolicyChoice(ExactGamePolicy(exact_cfg, road), "exact", fallback=why)


def make_policy(name: str, cfg: LFGCConfig, road: MergeRoad, **kwargs) -> Policy:
    """The predictor ``name`` for ``road`` (:func:`resolve_policy`'s policy)."""
    return resolve_policy(name, cfg, road, **kwargs).policy
