"""lfgc_opt.registry: one name -> one controller / policy, the same everywhere."""

from __future__ import annotations

import dataclasses
import warnings

import pytest

from lfgc_opt import registry
from lfgc_opt.config import LFGCConfig
from lfgc_opt.controller import SampledLFGC
from lfgc_opt.experiments.baselines import FrozenBeliefLFGC, RuleBasedMerger
from lfgc_opt.policies import ExactGamePolicy
from lfgc_opt.road import MergeRoad
from lfgc_opt.validation import LFGCInputError

CFG = LFGCConfig()
ROAD = MergeRoad()


def test_names_are_one_tuple_everywhere():
    from lfgc_opt import cli
    from lfgc_opt.experiments import campaign_episode
    from lfgc_opt.refine import variants

    assert variants.VARIANTS is registry.CONTROLLER_NAMES
    assert campaign_episode.VARIANTS is registry.CONTROLLER_NAMES
    assert set(cli.CONTROLLERS) == set(registry.CONTROLLER_NAMES) | set(registry.CONTROLLER_ALIASES)
    assert variants.make_controller is registry.make_controller
    assert len(set(registry.CONTROLLER_NAMES)) == len(registry.CONTROLLER_NAMES)
    assert not set(registry.CONTROLLER_ALIASES) & set(registry.CONTROLLER_NAMES)


def test_sampled_alias_builds_the_same_controller():
    pol = ExactGamePolicy(CFG, ROAD)
    a = registry.make_controller("sampled", CFG, ROAD, pol)
    b = registry.make_controller("lfgc", CFG, ROAD, pol)
    assert type(a) is type(b) is SampledLFGC
    assert a.name == b.name == "sampled"
    assert a.policy is b.policy is pol
    assert registry.controller_name("lfgc") == "sampled"


@pytest.mark.parametrize("name", [n for n in registry.CONTROLLER_NAMES])
def test_every_name_builds_a_controller_named_so(name):
    ctrl = registry.make_controller(name, CFG, ROAD, ExactGamePolicy(CFG, ROAD))
    assert ctrl.name == name
    assert ctrl.road is ROAD
    # the configuration given (RefineConfig.merge_room None keeps the configuration's
    # room, for the refined and, since session 9, the optimised variant); the optimised
    # variant adds its own cut-in hypothesis (OptimisedConfig.cut_in, session 10), its
    # terminal condition and the hold-speed hypothesis (OptimisedConfig.terminal,
    # .hold_speed_ahead, session 11) and no aborts from the target lane
    # (OptimisedConfig.abort_from_target_lane, session 12)
    if name == "optimised":
        assert ctrl.cfg == dataclasses.replace(
            CFG, controller=dataclasses.replace(
                CFG.controller, cut_in=1.0, terminal_lane_change=True,
                terminal_waiting=True, hold_speed_ahead=True, abort_from_target_lane=False))
    else:
        assert ctrl.cfg is CFG
    if name in registry.POLICY_CONTROLLERS:
        assert isinstance(ctrl.policy, ExactGamePolicy)


def test_policy_by_name_and_types():
    ctrl = registry.make_controller("frozen-belief", CFG, ROAD, "exact")
    assert isinstance(ctrl, FrozenBeliefLFGC) and isinstance(ctrl.policy, ExactGamePolicy)
    assert isinstance(registry.make_controller("rule-based", CFG, ROAD), RuleBasedMerger)


def test_nlp_time_budget_replaces_only_the_budget():
    from lfgc_opt.refine.refiner import RefineConfig

    rc = RefineConfig(w_x=0.7)
    ref = registry.make_controller("refined-sqp", CFG, ROAD, refine_cfg=rc, nlp_time_budget=3.0)
    assert ref.refiner.rc.time_budget == 3.0 and ref.refiner.rc.w_x == 0.7
    assert registry.make_controller("refined-sqp", CFG, ROAD).refiner.rc.time_budget == 0.05


def test_the_replay_path_hands_the_budget_to_the_refiner():
    # replay_us101.py --nlp-time-budget -> run_replay_experiment -> make_replay_controller
    from lfgc_opt.experiments.replay_experiment import make_replay_controller

    ref = make_replay_controller("refined-ipopt", CFG, ROAD, None, nlp_time_budget=10.0)
    assert ref.refiner.rc.time_budget == 10.0
    assert make_replay_controller("refined-ipopt", CFG, ROAD, None).refiner.rc.time_budget == 0.05


@pytest.mark.parametrize("bad", ["mpc-magic", "", "Sampled", None, 3])
def test_unknown_controller_lists_the_known_names(bad):
    with pytest.raises(LFGCInputError) as exc:
        registry.make_controller(bad, CFG, ROAD)
    msg = str(exc.value)
    assert repr(bad) in msg
    for name in registry.CONTROLLER_NAMES + tuple(registry.CONTROLLER_ALIASES):
        assert name in msg


@pytest.mark.parametrize("bad", ["oracle", "Exact", None])
def test_unknown_policy_lists_the_known_names(bad):
    with pytest.raises(LFGCInputError) as exc:
        registry.make_policy(bad, CFG, ROAD)
    for name in registry.POLICY_NAMES:
        assert name in str(exc.value)
    with pytest.raises(LFGCInputError, match="oracle"):
        registry.make_controller("sampled", CFG, ROAD, "oracle")


def test_auto_policy_falls_back_loudly_and_learned_raises(monkeypatch):
    from lfgc_opt.learning import learned
    from lfgc_opt.policies import PredictorFallbackWarning

    def missing(cls, cfg=None, road=None, **kw):
        raise learned.ModelFileError("models/leader.pt is missing")

    monkeypatch.setattr(learned.LearnedPolicy, "from_package", classmethod(missing))
    with pytest.warns(PredictorFallbackWarning, match="leader.pt is missing"):
        choice = registry.resolve_policy("auto", CFG, ROAD)
    assert isinstance(choice.policy, ExactGamePolicy) and choice.kind == "exact"
    assert choice.fallback == "ModelFileError: models/leader.pt is missing"
    with pytest.raises(learned.ModelFileError):
        registry.make_policy("learned", CFG, ROAD)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # an explicit 'exact' does not warn
        assert registry.resolve_policy("exact", CFG, ROAD).fallback is None


def test_lane_width_tolerance(monkeypatch):
    from lfgc_opt.learning import learned

    nominal = MergeRoad().lane_width

    def trained(cls, cfg=None, road=None, **kw):
        if road.lane_width != nominal:
            raise learned.ModelFileError("lane width")
        return ("net", road)

    monkeypatch.setattr(learned.LearnedPolicy, "from_package", classmethod(trained))
    near = MergeRoad(lane_width=nominal * 1.01)
    choice = registry.resolve_policy("learned", CFG, near, lane_width_tolerance=0.02)
    assert choice.trained_lane_width == nominal and choice.policy[1].lane_width == nominal
    with pytest.raises(learned.ModelFileError):  # outside the tolerance / no tolerance
        registry.resolve_policy("learned", CFG, near)
    with pytest.raises(learned.ModelFileError):
        registry.resolve_policy("learned", CFG, MergeRoad(lane_width=nominal * 1.05),
                                lane_width_tolerance=0.02)


def test_controller_status():
    assert registry.controller_status("lfgc") == "available"
    assert registry.controller_status("refined-ipopt") == "available"
    with pytest.raises(LFGCInputError):
        registry.controller_status("nope")


def test_refined_step_leaves_the_sampled_diagnostics_alone():
    """Issue 13: RefinedLFGC used to write its refinement info into the sampled step's
    Diagnostics object (the very object the sampled plan carries on a fallback)."""
    from lfgc_opt.config import LFGCConfig
    from lfgc_opt.registry import make_controller
    from lfgc_opt.sim.scenarios import leader_follower_scenario
    from lfgc_opt.sim.simulator import World

    cfg = LFGCConfig()
    sc = leader_follower_scenario("b")
    ctrl = make_controller("refined-ipopt", cfg, sc.road, "exact", nlp_time_budget=10.0)
    world = World(sc, cfg, ctrl)
    obs = world.observation()
    seen = {}
    orig = ctrl.sampled.step

    def spy(o):
        plan = orig(o)
        seen["plan"], seen["info"] = plan, dict(plan.diagnostics.info)
        return plan

    ctrl.sampled.step = spy
    out = ctrl.step(obs)
    assert "refine" in out.diagnostics.info and "sampled_time" in out.diagnostics.info
    assert seen["plan"].diagnostics.info == seen["info"]  # untouched
    assert "refine" not in seen["plan"].diagnostics.info
    assert out.diagnostics is not seen["plan"].diagnostics


def test_optimised_cut_in_is_its_own_unless_none():
    from lfgc_opt.refine.optimised import OptimisedConfig

    pol = ExactGamePolicy(CFG, ROAD)
    ctrl = registry.make_controller("optimised", CFG, ROAD, pol)
    assert ctrl.sampled.cfg.controller.cut_in == ctrl.nlp.cfg.controller.cut_in == 1.0
    own = registry.make_controller("optimised", CFG, ROAD, pol,
                                   opt_cfg=OptimisedConfig(cut_in=None, terminal=None,
                                                           hold_speed_ahead=None,
                                                           abort_from_target_lane=None))
    assert own.cfg is CFG and own.sampled.cfg.controller.cut_in is None
    assert registry.make_controller("sampled", CFG, ROAD, pol).cfg.controller.cut_in is None


def test_optimised_terminal_and_hold_speed_are_its_own_unless_none():
    """OptimisedConfig.terminal / .hold_speed_ahead set the variant's controller options
    (True / False), None keeps the configuration's; the sampled controller keeps them off."""
    from lfgc_opt.refine.optimised import OptimisedConfig

    pol = ExactGamePolicy(CFG, ROAD)
    cc = registry.make_controller("optimised", CFG, ROAD, pol).sampled.cfg.controller
    assert cc.terminal_lane_change and cc.terminal_waiting and cc.hold_speed_ahead
    off = registry.make_controller("optimised", CFG, ROAD, pol, opt_cfg=OptimisedConfig(
        terminal=False, hold_speed_ahead=False)).sampled.cfg.controller
    assert not (off.terminal_lane_change or off.terminal_waiting or off.hold_speed_ahead)
    keep = registry.make_controller("optimised", CFG, ROAD, pol, opt_cfg=OptimisedConfig(
        cut_in=None, terminal=None, hold_speed_ahead=None, abort_from_target_lane=None))
    assert keep.cfg is CFG
    sc = registry.make_controller("sampled", CFG, ROAD, pol).cfg.controller
    assert not (sc.terminal_lane_change or sc.terminal_waiting or sc.hold_speed_ahead)


def test_optimised_abort_from_target_lane_is_its_own_unless_none():
    """OptimisedConfig.abort_from_target_lane (False) turns the late aborts off for the
    variant's sampled step; True / None keep them, as the other controllers do."""
    from lfgc_opt.refine.optimised import OptimisedConfig

    pol = ExactGamePolicy(CFG, ROAD)
    ctrl = registry.make_controller("optimised", CFG, ROAD, pol)
    assert not ctrl.sampled.cfg.controller.abort_from_target_lane
    for value in (True, None):
        on = registry.make_controller("optimised", CFG, ROAD, pol, opt_cfg=OptimisedConfig(
            abort_from_target_lane=value))
        assert on.sampled.cfg.controller.abort_from_target_lane
    for name in ("sampled", "refined-ipopt"):
        assert registry.make_controller(name, CFG, ROAD, pol).cfg.controller \
            .abort_from_target_lane


@pytest.mark.parametrize("name", ["terminal", "hold_speed_ahead", "abort_from_target_lane"])
def test_optimised_flags_must_be_bool_or_none(name):
    from lfgc_opt.refine.optimised import OptimisedConfig
    from lfgc_opt.validation import LFGCInputError

    with pytest.raises(LFGCInputError, match=rf"OptimisedConfig.{name} must be True, False "
                                             r"or None, got 'yes'"):
        OptimisedConfig(**{name: "yes"})
