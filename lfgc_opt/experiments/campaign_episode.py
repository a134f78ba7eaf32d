"""One campaign episode: a generated scenario, a controller variant, a flat result row.

:func:`episode_fn` is the ``episode_fn`` of :func:`lfgc_opt.campaign.run_campaign`: a
picklable module-level function of an :class:`~lfgc_opt.campaign.EpisodeSpec` alone.

- ``spec.seed`` and the scenario ranges in ``spec.params`` (the fields of
  :class:`~lfgc_opt.sim.generator.ScenarioRanges`) rebuild the scenario with
  :func:`~lfgc_opt.sim.generator.generate_scenario`; the variants of one paired campaign
  share the seed, hence the scenario;
- ``spec.params`` may also hold the options :data:`OPTION_KEYS`: ``policy``, the
  controller's game predictor ('auto' (default): the shipped learned networks if
  present, else the exact game; 'learned'; 'exact') and ``driver_policy``, the game the
  simulated leader/follower drivers play ('exact' (default): the ground truth),
  ``policy_dir``, a folder of model files to use instead of the shipped networks, and
  ``nlp_time_budget``, the wall-clock budget [s] per NLP of the refined / optimised
  variants (default: theirs; see :func:`lfgc_opt.registry.make_controller`),
  ``config``, overrides of the controller's :class:`~lfgc_opt.config.LFGCConfig` by
  section and field (``{"controller": {"epsilon": 0.1}, "library": {"N": 5}}``; JSON
  lists become tuples), and ``refine``, fields of the refined variants'
  :class:`~lfgc_opt.config.RefineConfig` (``{"w_jerk": 1.0}``), so a campaign
  varies any controller setting from its config file (issue 13);
- ``spec.variant`` names the controller, one of
  :data:`lfgc_opt.registry.CONTROLLER_NAMES` or an alias ('lfgc' = 'sampled'), built by
  :func:`lfgc_opt.registry.make_controller`;
- with ``measurement_noise`` > 0 the controller is wrapped in
  :class:`~lfgc_opt.sim.generator.NoisyObservations`, seeded from ``spec.seed``.

Policy weights are loaded once per worker process (module-level cache,
:func:`get_policy`); each episode gets a policy object built for its road from them.

Determinism: every key of the result except :data:`TIMING_KEYS` (wall-clock compute
times) is a function of the spec alone, whatever the backend or worker.
"""

from __future__ import annotations

import json
import math
import time

import numpy as np

from ..config import LFGCConfig
from ..registry import (
    CONTROLLER_NAMES,
    POLICY_CONTROLLERS,
    check_policy_name,
    controller_name,
    make_controller,
    make_policy,
)
from ..road import MergeRoad
from ..sim.generator import DRIVERS, NoisyObservations, ScenarioRanges, generate_scenario
from ..sim.simulator import run_episode
from ..stats import median_p90, wilson_interval
from ..validation import LFGCInputError

#: the controller names (:data:`lfgc_opt.registry.CONTROLLER_NAMES`; aliases accepted too)
VARIANTS = CONTROLLER_NAMES
OPTION_KEYS = ("policy", "driver_policy", "policy_dir", "nlp_time_budget", "config", "refine")
DEFAULT_OPTIONS = {"policy": "auto", "driver_policy": "exact", "policy_dir": None,
                   "nlp_time_budget": None, "config": None, "refine": None}
#: Result keys measured on the wall clock (excluded from determinism checks).
TIMING_KEYS = ("step_time_median", "step_time_p90", "step_time_max", "step_time_mean",
               "wall_time")

_POLICIES: dict = {}  # (kind, cfg) -> policy built for the default road, per process


def split_params(params: dict) -> tuple[ScenarioRanges, dict]:
    """Scenario ranges and options of a spec's params (unknown keys raise)."""
    params = dict(params or {})
    options = dict(DEFAULT_OPTIONS)
    for key in OPTION_KEYS:
        if key in params:
            options[key] = params.pop(key)
    for key in ("policy", "driver_policy"):
        check_policy_name(options[key], f"option {key!r}")
    tb = options["nlp_time_budget"]
    if tb is not None and not (isinstance(tb, (int, float)) and not isinstance(tb, bool)
                               and math.isfinite(tb) and tb > 0):
        raise LFGCInputError(f"option 'nlp_time_budget' must be a number of seconds > 0 or "
                             f"None, got {tb!r}")
    controller_config(options)  # validate now, not in every worker
    return ScenarioRanges.from_params(params), options


def _with_fields(obj, fields, where: str):
    """``dataclasses.replace(obj, **fields)`` with the field names checked (JSON lists
    become tuples)."""
    import dataclasses

    if not isinstance(fields, dict):
        raise LFGCInputError(f"option {where} must be an object of fields, got {fields!r}")
    known = {f.name for f in dataclasses.fields(obj)}
    unknown = sorted(set(fields) - known)
    if unknown:
        raise LFGCInputError(f"option {where}: unknown field(s) {unknown}; expected some of "
                             f"{', '.join(sorted(known))}")
    # every configuration is frozen and hashable: JSON lists are tuples there (also for
    # a field whose default is None, e.g. VehicleGeometry.road_margin)
    values = {k: tuple(v) if isinstance(v, list) else v for k, v in fields.items()}
    try:
        return dataclasses.replace(obj, **values)
    except (TypeError, ValueError) as exc:
        raise LFGCInputError(f"option {where}: {exc}") from None


def controller_config(options: dict):
    """``(LFGCConfig, RefineConfig or None)`` of a spec's options: the defaults with the
    ``config`` / ``refine`` overrides applied (no override: ``LFGCConfig()`` itself)."""
    cfg = LFGCConfig()
    over = options.get("config")
    if over is not None:
        if not isinstance(over, dict):
            raise LFGCInputError(f"option 'config' must be an object of sections, got {over!r}")
        sections = ("library", "reward", "geometry", "estimator", "controller", "prediction",
                    "desired_speed", "probe")
        unknown = sorted(set(over) - set(sections))
        if unknown:
            raise LFGCInputError(f"option 'config': unknown section(s) {unknown}; expected "
                                 f"some of {', '.join(sections)}")
        import dataclasses

        cfg = dataclasses.replace(cfg, **{
            sec: _with_fields(getattr(cfg, sec), fields, f"'config.{sec}'")
            for sec, fields in over.items()})
    refine_cfg = None
    if options.get("refine") is not None:
        from ..config import RefineConfig

        refine_cfg = _with_fields(RefineConfig(), options["refine"], "'refine'")
    return cfg, refine_cfg


def get_policy(kind: str, cfg: LFGCConfig, road: MergeRoad, policy_dir: str | None = None):
    """The ``kind`` policy ('auto' / 'learned' / 'exact') for ``road``.

    The model files are read once per process (module-level cache); each call builds a
    policy object bound to ``road`` from the cached weights (cheap: the learned policy's
    feature map depends on the road's lane end, so a policy must not be re-used on
    another road). ``policy_dir``: a folder with ``leader.pt`` / ``follower.pt`` to use
    instead of the networks shipped in the package (for 'learned' and 'auto'; a missing
    or mismatched model there raises, it does not fall back).
    """
    key = (kind, cfg, policy_dir if kind != "exact" else None)
    base = _POLICIES.get(key)
    if base is None:
        base = make_policy(kind, cfg, MergeRoad(),
                           policy_dir=policy_dir if kind != "exact" else None)
        _POLICIES[key] = base
    if base.road == road:
        return base
    models = getattr(base, "models", None)
    if models is not None:  # a learned policy: same weights, features for this road
        return type(base)(cfg, road, models, backend=getattr(base, "backend", "numpy"))
    return type(base)(cfg, road)


def _finite_or_none(x):
    x = float(x)
    return x if math.isfinite(x) else None


def scenario_features(scenario) -> dict:
    """Flat description of a scenario for a result row (the family's drawn values)."""
    inter = [s for s in scenario.vehicles if s.interacting]
    env = [s for s in scenario.vehicles if not s.interacting]
    row = {
        "n_interacting": len(inter),
        "n_environment": len(env),
        "drivers": ",".join(s.driver for s in inter),
        "idm_T": ",".join(f"{s.T:.2f}" for s in inter if s.driver.startswith("idm")),
        "environment": ",".join(f"{s.driver}@lane{s.lane}" for s in env),
        "ego_speed": float(scenario.ego_v),
        "traffic_speed": float(np.mean([s.v for s in inter])) if inter else None,
        "accel_lane_length": float(scenario.road.accel_lane_end - scenario.ego_x),
        "lead_offset": float(inter[0].x - scenario.ego_x) if inter else None,
        "n_weavers": sum(s.lane_change_to is not None and s.lane != 0 for s in scenario.vehicles),
        "n_lane0": sum(s.lane == 0 and s.y is None for s in scenario.vehicles),
        "n_trucks": sum((s.length or 0.0) >= 10.0 for s in scenario.vehicles),
    }
    for d in DRIVERS:
        row[f"n_{d}"] = sum(s.driver == d for s in inter)
    return row


def run_spec(spec, keep_diagnostics: bool = False):
    """Build and simulate the episode of ``spec``; returns ``(scenario, controller,
    EpisodeResult)`` (for replays and plots; :func:`episode_fn` flattens it)."""
    ranges, options = split_params(spec.params)
    cfg, refine_cfg = controller_config(options)
    scenario = generate_scenario(spec.seed, ranges, cfg=cfg, name=f"seed-{spec.seed}")
    road = scenario.road
    policy = None
    if controller_name(spec.variant) in POLICY_CONTROLLERS:
        policy = get_policy(options["policy"], cfg, road, options["policy_dir"])
    controller = make_controller(spec.variant, cfg, road, policy, refine_cfg=refine_cfg,
                                 nlp_time_budget=options["nlp_time_budget"])
    sx, sv = ranges.measurement_noise
    if sx > 0 or sv > 0:
        noise_seed = int(np.random.SeedSequence([spec.seed, 1]).generate_state(1)[0])
        controller = NoisyObservations(controller, sx, sv, seed=noise_seed)
    driver_policy = get_policy(options["driver_policy"], cfg, road, options["policy_dir"])
    result = run_episode(scenario, controller, cfg, driver_policy=driver_policy,
                         keep_diagnostics=keep_diagnostics)
    result.info["policy"] = getattr(policy, "name", None)
    result.info["driver_policy"] = driver_policy.name
    return scenario, controller, result


def episode_fn(spec) -> dict:
    """Run one campaign episode and return its flat result row (see the module docstring).

    Keys: ``outcome`` (the simulator's physical classes: success, fail_to_merge,
    collision, road_departure, infeasible_motion), ``end_reason`` (its detail, e.g.
    'barrier' for a strike of the lane end, 'vehicle', 'off_road', 'sideways',
    'stopped_at_lane_end', 'time_limit'), ``merge_time`` [s] (None unless success),
    ``merge_slot``, ``min_gap`` [m] (oriented footprints, <= 0 on a collision with a
    vehicle), ``min_ttc`` [s] (None if never closing), ``steps``,
    ``fallback_steps``, ``jerk_x_rms`` [m/s^3] (road-x jerk; ``jerk_rms`` before session 6),
    ``collision_with`` (ids, or 'barrier'),
    ``ego_collision`` (the ego struck a vehicle or the barrier; False for a collision
    between highway vehicles), ``final_x`` [m], the scenario's features
    (:func:`scenario_features`),
    ``policy`` / ``driver_policy`` names and the timing keys :data:`TIMING_KEYS`
    (compute time per control step [s]: median, p90, max, mean; episode wall time [s]).
    """
    t0 = time.perf_counter()
    scenario, controller, r = run_spec(spec)
    st = r.step_times
    st_median, st_p90 = median_p90(st)
    row = {
        "outcome": r.outcome,
        "end_reason": r.info.get("end_reason", r.outcome),
        "merge_time": _finite_or_none(r.merge_time) if r.merge_time is not None else None,
        "merge_slot": r.merge_slot,
        "min_gap": _finite_or_none(r.min_gap),
        "min_ttc": _finite_or_none(r.min_ttc),
        "steps": int(len(st)),
        "fallback_steps": int(r.fallback_steps),
        "jerk_x_rms": _finite_or_none(r.jerk_x_rms),
        "collision_with": ",".join(str(i) for i in r.info.get("collided_with", [])),
        "ego_collision": bool(r.info.get("ego_collision", False)),
        "barrier_strike": int(r.info.get("end_reason") == "barrier"),
        "final_x": float(r.ego[-1, 0]),
        **scenario_features(scenario),
        # the name the campaign asked for: an alias ('lfgc' = 'sampled') stays as written,
        # so rows compare with campaigns run before the registry (compare_rows)
        "controller": spec.variant,
        "policy": r.info.get("policy"),
        "driver_policy": r.info.get("driver_policy"),
        "step_time_median": st_median,
        "step_time_p90": st_p90,
        "step_time_max": float(np.max(st)) if len(st) else None,
        "step_time_mean": float(np.mean(st)) if len(st) else None,
    }
    row.update(fallback_row(controller))
    row["wall_time"] = time.perf_counter() - t0
    return row


def fallback_row(controller) -> dict:
    """Result keys of the optimisation stage's fallbacks (refined / optimised variants;
    empty for the others): ``opt_steps``, ``opt_fallbacks``, ``opt_fallbacks_excl_sampled``
    (steps where the sampled plan itself was a fallback excluded) and
    ``opt_fallback_reasons``, a JSON object reason -> count (see
    :class:`lfgc_opt.refine.variants.FallbackCounter`)."""
    inner = getattr(controller, "controller", controller)  # NoisyObservations wraps
    stats = getattr(inner, "fallback_stats", None)
    if stats is None:
        return {}
    fb = stats()
    return {"opt_steps": fb["steps"], "opt_fallbacks": fb["fallbacks"],
            "opt_fallbacks_excl_sampled": fb["fallbacks_excl_sampled"],
            "opt_fallback_reasons": json.dumps(fb["reasons"], sort_keys=True)}


def fallback_table(rows: list[dict]) -> list[dict]:
    """Fallback rate per variant and reason over a campaign's result rows (dicts with
    ``variant`` and the keys of :func:`fallback_row`; other variants are skipped): one
    row per (variant, reason) plus an ``all`` row, with steps, count and rate."""
    acc: dict = {}
    for r in rows:
        if r.get("opt_steps") is None:
            continue
        a = acc.setdefault(r["variant"], {"steps": 0, "all": 0, "excl": 0, "reasons": {}})
        a["steps"] += int(r["opt_steps"])
        a["all"] += int(r["opt_fallbacks"])
        a["excl"] += int(r.get("opt_fallbacks_excl_sampled") or 0)
        reasons = r.get("opt_fallback_reasons") or "{}"
        for k, n in (json.loads(reasons) if isinstance(reasons, str) else reasons).items():
            a["reasons"][k] = a["reasons"].get(k, 0) + int(n)
    out = []
    for name in sorted(acc):
        a = acc[name]
        steps = max(a["steps"], 1)
        out.append({"variant": name, "reason": "all", "steps": a["steps"], "count": a["all"],
                    "rate": a["all"] / steps, "count_excl_sampled": a["excl"],
                    "rate_excl_sampled": a["excl"] / steps})
        for k in sorted(a["reasons"]):
            out.append({"variant": name, "reason": k, "steps": a["steps"],
                        "count": a["reasons"][k], "rate": a["reasons"][k] / steps,
                        "count_excl_sampled": None, "rate_excl_sampled": None})
    return out


def deterministic_part(row: dict) -> dict:
    """A result row without its wall-clock keys (for backend-identity checks)."""
    return {k: v for k, v in row.items() if k not in TIMING_KEYS}


# --------------------------------------------------------------------- reporting
TABLE_COLUMNS = [
    ("variant", "variant"),
    ("n", "n"),
    ("success", "success [95% CI]"),
    ("fail_to_merge", "fail-to-merge [95% CI]"),
    ("collision", "collision [95% CI]"),
    ("barrier", "of which barrier"),
    ("road_departure", "road departure [95% CI]"),
    ("infeasible_motion", "infeasible motion [95% CI]"),
    ("merge_time_p50", "t_merge p50 [s]"),
    ("merge_time_p90", "p90 [s]"),
    ("step_ms_p50", "step p50 [ms]"),
    ("step_ms_p90", "step p90 [ms]"),
    ("errors", "errors"),
]


def _rate_cell(entry: dict) -> str:
    if not entry or entry.get("rate") is None or not math.isfinite(entry["rate"]):
        return "-"
    return (f"{100 * entry['rate']:.1f}% [{100 * entry['ci_low']:.1f}, "
            f"{100 * entry['ci_high']:.1f}] ({entry['count']})")


def _outcome_entry(o: dict, key: str) -> dict:
    """Rate entry of outcome ``key``; a class never observed gets count 0 with its Wilson
    interval (the summary lists only the classes it saw beyond the default three)."""
    if key in o:
        return o[key]
    n = o.get("n") or 0
    if not n:
        return {}
    low, high = wilson_interval(0, n)
    return {"count": 0, "rate": 0.0, "ci_low": low, "ci_high": high}


def _barrier_cell(v: dict) -> str:
    m = v.get("metrics", {}).get("barrier_strike", {})
    mean, n = m.get("mean"), v.get("outcomes", {}).get("n")
    if mean is None or not n or not math.isfinite(mean):
        return "-"
    return str(int(round(mean * m.get("n", n))))


def campaign_table(summary: dict) -> list[dict]:
    """Rows of the campaign table from :func:`lfgc_opt.campaign.summarize` output.

    Outcome classes: the simulator's five (success, fail_to_merge, collision,
    road_departure, infeasible_motion) and, of the collisions, the barrier strikes
    (``end_reason`` 'barrier', counted when the summary holds the metric
    ``barrier_strike``). Rates with 95 % Wilson intervals; merge time quantiles over
    the successful episodes;
    compute time per control step: ``step p50`` is the median over episodes of each
    episode's median step time, ``step p90`` the 90th percentile over episodes of each
    episode's 90th-percentile step time (a conservative pooled p90).
    """
    rows = []
    for name, v in summary.get("variants", {}).items():
        o, m = v["outcomes"], v["metrics"]

        def q(key, p, scale=1.0, m=m):
            val = m.get(key, {}).get(p)
            return None if val is None or not math.isfinite(val) else val * scale

        rows.append({
            "variant": name,
            "n": o.get("n"),
            "success": _rate_cell(o.get("success", {})),
            "fail_to_merge": _rate_cell(o.get("fail_to_merge", {})),
            "collision": _rate_cell(o.get("collision", {})),
            "barrier": _barrier_cell(v),
            "road_departure": _rate_cell(_outcome_entry(o, "road_departure")),
            "infeasible_motion": _rate_cell(_outcome_entry(o, "infeasible_motion")),
            "merge_time_p50": q("merge_time", "p50"),
            "merge_time_p90": q("merge_time", "p90"),
            "step_ms_p50": q("step_time_median", "p50", 1e3),
            "step_ms_p90": q("step_time_p90", "p90", 1e3),
            "errors": v.get("n_error", 0),
        })
    return rows


def compare_rows(rows_a: list[dict], rows_b: list[dict]) -> dict:
    """Episode-by-episode comparison of two campaigns' rows (``load_results``) on the
    deterministic keys: ``{"common", "identical", "differing": [ids], "only_a", "only_b"}``."""
    a = {r["episode_id"]: r for r in rows_a}
    b = {r["episode_id"]: r for r in rows_b}
    common = sorted(set(a) & set(b))
    differing = []
    for eid in common:
        ra, rb = deterministic_part(a[eid]), deterministic_part(b[eid])
        if _canon(ra) != _canon(rb):
            differing.append(eid)
    return {"common": len(common), "identical": len(common) - len(differing),
            "differing": differing, "only_a": sorted(set(a) - set(b)),
            "only_b": sorted(set(b) - set(a))}


def _canon(row: dict) -> dict:
    """NaN-safe comparable copy (NaN == NaN)."""
    return {k: ("nan" if isinstance(v, float) and math.isnan(v) else v) for k, v in row.items()}
