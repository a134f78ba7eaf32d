"""Tests of lfgc_opt.refine.optimised (the gap-choosing optimised MPC),
lfgc_opt.refine.solvers and the fallback accounting of the optimisation variants.

The controller and the simulated drivers use a fixed-response policy (leader: +2 m/s^2,
follower: -4 m/s^2) so that episodes take seconds; the wall-clock budget of the NLPs is
generous so that the outcomes do not depend on the machine's load.
"""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from lfgc_opt.config import LFGCConfig
from lfgc_opt.controller import SampledLFGC, lateral_plan_names
from lfgc_opt.experiments.campaign_episode import fallback_row, fallback_table
from lfgc_opt.policies import Policy
from lfgc_opt.refine.optimised import (
    STAY,
    OptimisedConfig,
    OptimisedLFGC,
    _gap_refine_config,
    merge_gap,
)
from lfgc_opt.refine.solvers import solver_spec
from lfgc_opt.refine.variants import FallbackCounter, fallback_reason_key, make_controller
from lfgc_opt.reward import boxes_overlap
from lfgc_opt.sim.scenarios import LF_CASES, LF_ROAD, leader_follower_scenario
from lfgc_opt.sim.simulator import Scenario, VehicleSpec, run_episode
from lfgc_opt.validation import LFGCInputError

CFG = LFGCConfig()
ROAD = LF_ROAD
OCFG = OptimisedConfig(refine_cfg=dataclasses.replace(_gap_refine_config(), time_budget=2.0))


class FixedPolicy(Policy):
    """Leader: always the +2 profile; follower: always the -4 profile."""

    name = "fixed"

    def choose(self, pair_states, role):
        ps = self._check(pair_states)
        level = 2.0 if role in (0, "leader") else -4.0
        idx = int(np.flatnonzero((self.profiles == level).all(axis=1))[0])
        return np.full(len(ps), idx)


POLICY = FixedPolicy(CFG, ROAD)


class Recorder:
    """Wraps the optimised controller; records (obs, sampled plan, applied plan)."""

    name = "optimised"

    def __init__(self, ctrl: OptimisedLFGC):
        self.ctrl, self.cfg, self.log = ctrl, ctrl.cfg, []
        self._sampled_step = ctrl.sampled.step
        ctrl.sampled.step = self._capture
        self._last = None

    def _capture(self, obs):
        self._last = self._sampled_step(obs)
        return self._last

    def reset(self):
        self.ctrl.reset()

    def step(self, obs):
        out = self.ctrl.step(obs)
        self.log.append((obs, self._last, out))
        return out


def _optimised(road=ROAD, opt_cfg=OCFG):
    return make_controller("optimised", CFG, road, POLICY, opt_cfg=opt_cfg)


def _beliefs(obs, plan):
    b = plan.diagnostics.beliefs
    return np.array([[b[v], 1.0 - b[v]] for v in obs.interacting_ids]).reshape(-1, 2)


# ------------------------------------------------------------------- pieces
def test_merge_gap_hand_computed():
    """Ego crossing the boundary (y = 1.85) at tau = 2 at x = 10: vehicles expected at
    x = 20 (ahead) and 0.5 * 12 + 0.5 * 4 = 8 (behind) -> slot 1; never crossing -> STAY."""
    N = 3
    ego = np.zeros((2, N + 1, 8))
    ego[0, :, 0] = [0.0, 5.0, 10.0, 15.0]
    ego[0, :, 1] = [0.0, 1.0, 2.0, 3.7]
    ego[1, :, 0] = [0.0, 5.0, 10.0, 15.0]
    preds = np.zeros((2, 2, 2, N + 1, 2))
    preds[0, :, :, :, 0] = 20.0
    preds[1, 0, :, :, 0] = 12.0
    preds[1, 1, :, :, 0] = 4.0
    beliefs = np.array([[0.5, 0.5], [0.5, 0.5]])
    gaps = merge_gap(ego, preds, beliefs, boundary_y=1.85)
    assert gaps.tolist() == [1, STAY]
    # With the second vehicle surely a leader at x = 12 > 10 both are ahead: slot 2.
    gaps = merge_gap(ego, preds, np.array([[0.5, 0.5], [1.0, 0.0]]), boundary_y=1.85)
    assert gaps.tolist() == [2, STAY]


@pytest.mark.parametrize("bad", [-1.0, "10", float("nan")])
def test_max_loss_is_validated(bad):
    with pytest.raises(LFGCInputError, match=r"OptimisedConfig.max_loss must be a number >= 0"):
        OptimisedConfig(max_loss=bad)
    assert OptimisedConfig(max_loss=None).max_loss is None  # None: no competition


def test_solver_names():
    assert solver_spec("ipopt") == ("ipopt", None)
    assert solver_spec("sqp") == ("sqpmethod", "qrqp")
    assert solver_spec("sqpmethod") == ("sqpmethod", "qrqp")
    assert solver_spec("sqpmethod:daqp") == ("sqpmethod", "daqp")
    assert solver_spec("fatrop") == ("fatrop", None)
    assert solver_spec("sqp-hpipm") == ("sqpmethod", "hpipm")
    with pytest.raises(LFGCInputError, match="sqp-hpipm"):
        solver_spec("snopt")
    with pytest.raises(LFGCInputError):
        OptimisedConfig(solver="snopt")
    with pytest.raises(LFGCInputError):
        OptimisedConfig(max_gaps=0)


def test_fallback_reasons_counted_and_tabulated():
    assert fallback_reason_key("time_budget: 51.2 ms") == "time_budget"
    assert fallback_reason_key("verify: chance constraint") == "verify: chance constraint"
    assert fallback_reason_key("solver_status: Maximum_Iterations_Exceeded") == (
        "solver_status: Maximum_Iterations_Exceeded")
    assert fallback_reason_key("infeasible: constraint violation 2.0e-04") == "infeasible"
    assert fallback_reason_key("optimised: solver_status: Maximum_Iterations_Exceeded") == (
        "optimised: solver_status: Maximum_Iterations_Exceeded")
    assert fallback_reason_key("optimised: time_budget") == "optimised: time_budget"
    c = FallbackCounter()
    c.count(False, "", False)
    c.count(True, "time_budget: 60 ms", False)
    c.count(True, "time_budget: 70 ms", True)
    c.count(True, "verify: road", False)
    d = c.as_dict()
    assert d == {"steps": 4, "fallbacks": 3, "sampled_fallback_steps": 1,
                 "fallbacks_excl_sampled": 2, "reasons": {"time_budget": 2, "verify: road": 1}}

    class Ctrl:
        def fallback_stats(self):
            return d

    row = fallback_row(Ctrl())
    assert fallback_row(object()) == {}
    rows = [dict(row, variant="v"), dict(row, variant="v"), {"variant": "lfgc"}]
    table = {(r["variant"], r["reason"]): r for r in fallback_table(rows)}
    assert set(table) == {("v", "all"), ("v", "time_budget"), ("v", "verify: road")}
    assert table[("v", "all")]["steps"] == 8 and table[("v", "all")]["count"] == 6
    assert table[("v", "all")]["rate"] == pytest.approx(6 / 8)
    assert table[("v", "all")]["rate_excl_sampled"] == pytest.approx(4 / 8)
    assert table[("v", "time_budget")]["count"] == 4


def test_score_plan_reproduces_the_sampled_objective():
    """Re-scoring the sampled controller's own chosen plan gives its objective and
    feasibility (the responses are re-predicted for that plan: the same ones)."""
    ctrl = _optimised()
    rec = Recorder(ctrl)
    sc = dataclasses.replace(leader_follower_scenario("b"), duration=2.0)
    run_episode(sc, rec, driver_policy=POLICY)
    assert rec.log
    for obs, sampled, _ in rec.log:
        d = sampled.diagnostics
        tr = sampled.trajectory
        s = ctrl.score_plan(obs, _beliefs(obs, sampled), sampled.plan_states, tr["psi"], tr["v"])
        assert s.objective == pytest.approx(float(d.objective[d.chosen]), abs=1e-9)
        assert s.safe == bool(d.feasible[d.chosen])
        np.testing.assert_allclose(s.predictions, d.predictions)


# ------------------------------------------------------------------- episodes
@pytest.mark.parametrize("over", [False, True])
@pytest.mark.parametrize("case", ["b", "d"])
def test_optimised_lf_case_success(case, over):
    """The paper's LF cases: success in the expected slot, no collision, the optimised
    plan applied at most steps, and every applied optimised plan passes the sampled
    controller's safety test and keeps clear of the simulated vehicles. Besides at most
    one other fallback, the sampled plan is applied only where it merges and out-scores
    a STAY plan, with ``OptimisedConfig.merge_over_stay`` (an option, off by default;
    with it case (b) applies the sampled merge at 3 of 7 steps and merges at 4.7 s
    instead of 5.4 s, in the same slot). Run both ways."""
    rec = Recorder(_optimised(opt_cfg=dataclasses.replace(OCFG, merge_over_stay=over)))
    sc = leader_follower_scenario(case)
    res = run_episode(sc, rec, driver_policy=POLICY, keep_diagnostics=True)
    assert res.outcome == "success"
    assert res.merge_slot == LF_CASES[case][1]
    applied = merge_wins = 0
    for obs, sampled, out in rec.log:
        info = out.diagnostics.info["optimised"]
        if info["fallback"]:
            assert out is sampled
            if info.get("margin") == 0.0:  # a STAY plan lost to a sampled merge
                assert rec.ctrl.sampled_merges(sampled)
                assert info["reason"] == "optimised: sampled plan scores higher"
                merge_wins += 1
            continue
        applied += 1
        assert out is not sampled
        s = rec.ctrl.score_plan(obs, _beliefs(obs, sampled), out.plan_states,
                                out.trajectory["psi"], out.trajectory["v"])
        assert s.safe and s.objective == pytest.approx(info["objective"])
    assert applied >= len(rec.log) - 1 - merge_wins
    h = CFG.geometry.footprint_half
    for i in range(len(res.t)):
        x, y, _, psi = res.ego[i]
        o = res.others[i]
        assert not boxes_overlap(x, y, psi, h, o[:, 0], o[:, 1], 0.0, h).any()
    stats = rec.ctrl.fallback_stats()
    assert stats["steps"] == len(rec.log)
    assert stats["fallbacks"] == len(rec.log) - applied


def test_optimised_falls_back_instead_of_an_unsafe_plan(monkeypatch):
    """An NLP 'solution' that drives into the interacting vehicle (accepted by a
    sabotaged verification) is rejected by the sampled controller's safety test: the
    sampled plan is applied and the reason is counted."""
    ctrl = _optimised()
    rec = Recorder(ctrl)
    refine = ctrl.nlp.refine

    def sabotaged(obs, plan):
        res = refine(obs, plan)
        if res.fallback:
            return res
        ps = res.plan.plan_states.copy()
        yt = ROAD.lane_center(ROAD.target_lane)
        # Sit on the first interacting vehicle's predicted (leader-role) path in its lane.
        xo = plan.diagnostics.predictions[0, 0, :, 0]
        t = np.arange(len(ps)) * CFG.library.dt_fine
        ps[:, 0] = np.interp(t, np.arange(len(xo)) * CFG.library.dT, xo)
        ps[:, 1] = yt
        return dataclasses.replace(res, plan=dataclasses.replace(res.plan, plan_states=ps))

    monkeypatch.setattr(ctrl.nlp, "refine", sabotaged)
    sc = dataclasses.replace(leader_follower_scenario("b"), duration=1.5)
    run_episode(sc, rec, driver_policy=POLICY)
    assert rec.log
    for _, sampled, out in rec.log:
        info = out.diagnostics.info["optimised"]
        assert out is sampled and info["fallback"]
        assert info["reason"].startswith("optimised: unsafe")
        assert any(e["reason"].startswith("unsafe") for e in info["gaps"])
    assert ctrl.fallback_stats()["reasons"] == {"optimised: unsafe": len(rec.log)}


def _competition_run(monkeypatch, rescore, mark_ready: bool = False, ctrl=None,
                     duration: float = 1.5):
    """The optimised controller (``ctrl``, default :func:`_optimised`) on LF case (b) for
    ``duration`` s with every solved plan's score replaced by ``rescore(score, sampled
    objective)`` (and, with ``mark_ready``, the sampled plan marked as ending ready to
    merge): ``(controller, recorded steps)``."""
    ctrl = _optimised() if ctrl is None else ctrl
    rec = Recorder(ctrl)
    score = ctrl.score_plan
    sampled_objective = {}
    real_sampled_step = ctrl.sampled.step

    def sampled_step(obs):
        p = real_sampled_step(obs)
        if mark_ready:
            p.diagnostics.info["ready"] = True
        sampled_objective["v"] = float(p.diagnostics.objective[p.diagnostics.chosen])
        return p

    def rescored(*args, **kwargs):
        return rescore(score(*args, **kwargs), sampled_objective["v"])

    monkeypatch.setattr(ctrl.sampled, "step", sampled_step)
    monkeypatch.setattr(ctrl, "score_plan", rescored)
    sc = dataclasses.replace(leader_follower_scenario("b"), duration=duration)
    run_episode(sc, rec, driver_policy=POLICY)
    assert rec.log
    for _, _, out in rec.log:  # the NLPs themselves succeeded
        info = out.diagnostics.info["optimised"]
        assert [e for e in info["gaps"] if e["objective"] is not None]
    return ctrl, rec.log


@pytest.mark.parametrize("nlp_ready, applied", [(True, True), (False, False)])
def test_a_sampled_plan_ready_to_merge_beats_an_nlp_plan_that_is_not(monkeypatch, nlp_ready,
                                                                     applied):
    """OptimisedConfig.terminal: every solved plan scores 5 above the sampled one; the
    sampled plan ends ready to merge (``info["ready"]``). An NLP plan that also ends ready
    is applied; one that does not loses to the sampled plan."""
    assert _optimised().cfg.controller.terminal_waiting  # the variant's own condition
    _, log = _competition_run(monkeypatch, lambda s, ref: dataclasses.replace(
        s, objective=ref + 5.0, ready=nlp_ready), mark_ready=True)
    for _, sampled, out in log:
        info = out.diagnostics.info["optimised"]
        if applied:
            assert out is not sampled and not info["fallback"]
        else:
            assert out is sampled and info["reason"] == "optimised: sampled plan scores higher"


@pytest.mark.parametrize("loss, applied", [(9.0, True), (11.0, False)])
def test_the_sampled_plan_competes_within_max_loss(monkeypatch, loss, applied):
    """The best NLP plan is applied unless the sampled plan scores more than
    ``OptimisedConfig.max_loss`` (10) above it: here every solved plan's re-scored
    objective is set to the sampled one minus ``loss`` (and marked ready to merge, so
    that the terminal condition does not decide). 9 below: the NLP plan; 11 below: the
    sampled plan, reason ``optimised: sampled plan scores higher``."""
    ctrl, log = _competition_run(monkeypatch, lambda s, ref: dataclasses.replace(
        s, objective=ref - loss, ready=True))
    for _, sampled, out in log:
        info = out.diagnostics.info["optimised"]
        d = sampled.diagnostics
        if applied:
            assert out is not sampled and not info["fallback"]
            assert info["objective"] == pytest.approx(float(d.objective[d.chosen]) - loss)
        else:
            assert out is sampled and info["fallback"]
            assert info["reason"] == "optimised: sampled plan scores higher"
    if not applied:
        assert ctrl.fallback_stats()["reasons"] == {
            "optimised: sampled plan scores higher": len(log)}


def test_competition_margin_by_hand():
    """``OptimisedLFGC.competition_margin`` (``OptimisedConfig.merge_over_stay``): a
    sampled plan merges when its centre is at or past the merge boundary (LF road:
    y = 1.85 m) at a control sample (t = 0, 1, ..., 4 s; the samples of
    :func:`merge_gap`). A STAY NLP plan gets no margin against such a plan (0); a merge
    plan, or any plan against a sampled plan that stays, gets ``max_loss`` (10)."""
    from types import SimpleNamespace

    ctrl = make_controller("optimised", CFG, ROAD, POLICY,
                           opt_cfg=dataclasses.replace(OCFG, merge_over_stay=True))
    sub = CFG.library.substeps
    T = CFG.library.N * sub + 1
    b = ROAD.merge_boundary_y
    assert b == pytest.approx(1.85)

    def plan(y_ctrl, y_between=None):
        ps = np.zeros((T, 8))
        ps[:, 1] = np.interp(np.arange(T), np.arange(0, T, sub), y_ctrl)
        if y_between is not None:  # one fine sample between two control samples
            ps[sub + sub // 2, 1] = y_between
        return SimpleNamespace(plan_states=ps)

    merges = plan([0.0, 0.5, 1.2, b, 3.7])  # reaches the boundary at t = 3 s
    late = plan([0.0, 0.0, 0.0, 0.3, 1.84])  # 1 cm short at t = 4 s: a stay
    spike = plan([0.0] * 5, y_between=2.0)  # past it only between control samples
    assert ctrl.sampled_merges(merges) and not ctrl.sampled_merges(late)
    assert not ctrl.sampled_merges(spike)
    assert ctrl.competition_margin(merges, STAY) == 0.0
    assert ctrl.competition_margin(merges, 1) == 10.0
    assert ctrl.competition_margin(late, STAY) == 10.0
    off = make_controller("optimised", CFG, ROAD, POLICY,
                          opt_cfg=dataclasses.replace(OCFG, merge_over_stay=False))
    assert off.competition_margin(merges, STAY) == 10.0
    with pytest.raises(LFGCInputError, match="merge_over_stay"):
        OptimisedConfig(merge_over_stay=1)
    with pytest.raises(LFGCInputError, match="ready_references"):
        OptimisedConfig(ready_references="yes")


@pytest.mark.parametrize("merges", [True, False])
def test_a_stay_plan_gets_no_margin_against_a_sampled_merge(monkeypatch, merges):
    """Every solved plan re-scores 5 below the sampled plan (within ``max_loss``) and
    ready. If the sampled plan merges (``sampled_merges`` forced True), a step whose best
    NLP plan is a STAY applies the sampled plan (reason ``optimised: sampled plan scores
    higher``, margin 0) and a step whose best plan merges applies it; if it does not
    merge, every step applies the NLP plan (margin 10)."""
    ctrl = make_controller("optimised", CFG, ROAD, POLICY,
                           opt_cfg=dataclasses.replace(OCFG, merge_over_stay=True))
    monkeypatch.setattr(ctrl, "sampled_merges", lambda plan: merges)
    _, log = _competition_run(monkeypatch, lambda s, ref: dataclasses.replace(
        s, keeps_room=True, ready=True, objective=ref - 5.0), mark_ready=True, ctrl=ctrl,
        duration=3.0)
    seen = set()
    for _, sampled, out in log:
        info = out.diagnostics.info["optimised"]
        solved = [e for e in info["gaps"] if e["objective"] is not None]
        best_gap = solved[0]["gap"]  # all tie: the first solved (best reference) wins
        seen.add(best_gap == STAY)
        if merges and best_gap == STAY:
            assert out is sampled and info["margin"] == 0.0
            assert info["reason"] == "optimised: sampled plan scores higher"
        else:
            assert out is not sampled and not info["fallback"] and info["margin"] == 10.0
    assert True in seen  # a STAY plan was the best somewhere


def test_gap_references_prefer_plans_ready_to_merge():
    """``OptimisedConfig.ready_references``: dense_slow seed 0, episode 8, first step
    (learned predictor). The best "stay" candidate by the objective, keep #7 (-59.3), does
    not end ready to merge; the sampled step (which prefers ready candidates) takes keep
    #13 (-59.9). With the preference the stay outcome's reference is #13, the sampled
    step's own choice, and every reference is ready; without it #7 (before session 14,
    the NLP then refined a plan the sampled step had rejected). The variant's readiness
    of the sampled step's choice agrees with the sampled step's own."""
    from lfgc_opt.experiments.campaign_episode import get_policy
    from lfgc_opt.sim.generator import ScenarioRanges, generate_scenario

    cfg = LFGCConfig()
    sc = generate_scenario(1419866236011717385, ScenarioRanges.preset("dense_slow"), cfg=cfg)
    sc = dataclasses.replace(sc, duration=1.0)
    policy = get_policy("auto", cfg, sc.road)
    refs = {}
    for on in (True, False):
        ctrl = make_controller("optimised", cfg, sc.road, policy, opt_cfg=dataclasses.replace(
            OCFG, ready_references=on))
        rec = Recorder(ctrl)
        run_episode(sc, rec, cfg, driver_policy=get_policy("exact", cfg, sc.road))
        obs, sampled, _ = rec.log[0]
        d = sampled.diagnostics
        refs[on] = {r.gap: r for r in ctrl.gap_references(obs, sampled,
                                                          _beliefs(obs, sampled))[1]}
        assert d.chosen == 13 and d.info["ready"] is True
    assert refs[True][STAY].index == 13 and refs[True][STAY].ready
    assert all(r.ready for r in refs[True].values())
    assert refs[False][STAY].index == 7
    assert refs[False][STAY].objective > refs[True][STAY].objective


def _hand_gap_scenario() -> Scenario:
    return Scenario(name="hand-gap", ego_x=0.0, ego_v=23.15, road=ROAD, duration=1.0,
                    vehicles=(VehicleSpec(1, x=-1.02, v=21.17, lane=1, driver="leader"),
                              VehicleSpec(2, x=29.69, v=22.75, lane=2, driver="constant",
                                          interacting=False)))


def _hand_gap_first_step(opt_cfg=OCFG) -> Recorder:
    """The optimised controller's first step (recorded) on a hand-made merge: one
    leader-driven vehicle 1 m behind the ego, a car in the second main lane."""
    rec = Recorder(make_controller("optimised", CFG, ROAD, POLICY, opt_cfg=opt_cfg))
    run_episode(_hand_gap_scenario(), rec, driver_policy=POLICY)
    return rec


def test_optimised_chooses_another_gap_than_the_sampled_decision():
    """A hand-made merge (one leader-driven vehicle 1 m behind the ego, a car in the
    second main lane): the sampled controller merges in front of it now (slot 1: the
    vehicle expected behind the ego at the crossing); the optimised MPC finds a better
    expected reward by staying in the acceleration lane this step (the smooth plan
    of that outcome beats its smooth merge plan). The applied plan is safe and is the
    best of the solved outcomes. That takes the ``max_loss`` margin against the sampled
    merge (``merge_over_stay`` off): with it on the stay plan gets no
    margin and the sampled merge, which scores higher, is applied (the option is off by
    default)."""
    rec = _hand_gap_first_step(dataclasses.replace(OCFG, merge_over_stay=False))
    obs, sampled, out = rec.log[0]
    info = out.diagnostics.info["optimised"]
    assert info["sampled_gap"] == 1
    assert not info["fallback"]
    assert info["gap"] == STAY != info["sampled_gap"]
    solved = [e["objective"] for e in info["gaps"] if e["objective"] is not None]
    assert len(solved) >= 2 and info["objective"] == max(solved)
    s = rec.ctrl.score_plan(obs, _beliefs(obs, sampled), out.plan_states,
                            out.trajectory["psi"], out.trajectory["v"])
    assert s.safe
    assert out.plan_states[-1, 1] < ROAD.merge_boundary_y  # it did stay
    d = sampled.diagnostics
    assert info["objective"] < float(d.objective[d.chosen])  # within the margin only
    on = _hand_gap_first_step(dataclasses.replace(OCFG, merge_over_stay=True))
    _, sampled_on, out_on = on.log[0]
    info_on = out_on.diagnostics.info["optimised"]
    assert out_on is sampled_on and info_on["margin"] == 0.0
    assert info_on["reason"] == "optimised: sampled plan scores higher"


def test_gap_references_prefer_the_merge_room():
    """The merge room is a preference in the optimised variant as in the sampled step:
    within an outcome the best candidate that keeps the room is the reference, and only
    an outcome without one takes its best candidate, marked ``room_relaxed`` so the NLP
    and its verification hold it to the plain stop margin. Checked against a brute-force
    pass over the feasible candidates with a crafted room mask (the best candidate of
    every outcome said not to keep the room, and one outcome none at all), with
    ``OptimisedConfig.ready_references`` on (ready to merge second)."""
    rec = _hand_gap_first_step(dataclasses.replace(OCFG, ready_references=True))
    obs, sampled, _ = rec.log[0]
    ctrl, d = rec.ctrl, sampled.diagnostics
    beliefs = _beliefs(obs, sampled)
    feas = np.flatnonzero(np.asarray(d.feasible) & np.isfinite(d.objective))
    lib_cfg = CFG.library
    from lfgc_opt.trajectories import build_ego_library

    lib = build_ego_library(obs.ego, lib_cfg, ROAD, dt=lib_cfg.dt_fine).subsample(
        lib_cfg.substeps)
    ego_ctrl = lib.plan_states()[0, feas]
    preds = ctrl.sampled.predict_interacting(
        ego_ctrl, obs.interacting, ctrl.sampled.interacting_lateral(obs)[0][:, ::lib_cfg.substeps])
    gaps = merge_gap(ego_ctrl, preds, beliefs, ROAD.merge_boundary_y)
    assert len(set(gaps)) >= 2
    ready = ctrl.candidates_ready(obs, beliefs, ego_ctrl, preds,
                                  ctrl.sampled.interacting_lateral(obs)[0][:, -1])
    room = np.ones(len(d.feasible), bool)
    for g in set(gaps):  # the best of each outcome does not keep the room
        members = feas[gaps == g]
        room[members[np.argmax(d.objective[members])]] = False
    bare = sorted(set(gaps))[0]
    room[feas[gaps == bare]] = False  # ... and one outcome has none that does
    d.info["keeps_room"] = room
    _, refs = ctrl.gap_references(obs, sampled, beliefs)
    assert {r[0] for r in refs} == set(gaps)
    rank = {int(i): (bool(room[i]), bool(r), float(d.objective[i])) for i, r in zip(feas, ready)}
    for gap, idx, obj, _, keeps, is_ready in refs:
        members = feas[gaps == gap]
        kept = members[room[members]]
        # the room first, then ready to merge (OptimisedConfig.ready_references), then
        # the objective
        expect = max(members, key=lambda i: rank[int(i)])
        assert idx == expect and keeps == bool(len(kept)) and obj == d.objective[idx]
        assert is_ready == rank[int(idx)][1]
    assert [r[4] for r in refs] == sorted((r[4] for r in refs), reverse=True)
    assert not refs[-1][4] and refs[-1][0] == bare
    names = [f"n{k}" for k in range(len(d.feasible))]
    fine = build_ego_library(obs.ego, lib_cfg, ROAD, dt=lib_cfg.dt_fine)
    relaxed = ctrl._reference_plan(fine, refs[-1][1], refs[-1][3], sampled, names, False,
                                   refs[-1][0])
    kept = ctrl._reference_plan(fine, refs[0][1], refs[0][3], sampled, names, True,
                                refs[0][0])
    assert relaxed.diagnostics.info == {"outcome": refs[-1][0], "room_relaxed": True}
    assert kept.diagnostics.info == {"outcome": refs[0][0]}
    # the NLP's stop margin follows: plain for the relaxed reference
    assert ctrl.nlp.prepare(obs, relaxed).stop_margin == CFG.controller.stop_margin


def test_a_stay_outcome_keeps_its_c_zone_in_the_lane():
    """The NLP of a STAY outcome bounds the c-zone's upper edge by the lane marking
    (minus ``buffer_lat``), relaxed to the reference's own extent; other outcomes keep
    the refinement's bound (the road's upper edge)."""
    from lfgc_opt.refine.refiner import _N_PATH_ROWS, _extents

    rec = _hand_gap_first_step()
    obs, sampled, _ = rec.log[0]
    ctrl = rec.ctrl
    fine, refs = ctrl.gap_references(obs, sampled, _beliefs(obs, sampled))
    names = [f"n{k}" for k in range(len(sampled.diagnostics.feasible))]
    stay = [r for r in refs if r[0] == STAY]
    merge = [r for r in refs if r[0] != STAY]
    assert stay and merge
    nlp = ctrl.nlp
    rows = nlp.n_dyn + nlp.n_rate + _N_PATH_ROWS * np.arange(len(nlp.path_idx)) + 2
    bound = ROAD.merge_boundary_y - nlp.rc.buffer_lat
    for gap, idx, _, preds, room, _ in stay + merge:
        ref_plan = ctrl._reference_plan(fine, idx, preds, sampled, names, room, gap)
        prob = nlp.prepare(obs, ref_plan)
        ref = prob.ref[nlp.path_idx]
        top = ref[:, 1] + _extents(ref[:, 3], CFG.geometry.c_half)[1]
        ub = prob.ubg[rows]
        base = nlp.prepare(obs, ctrl._reference_plan(fine, idx, preds, sampled, names, room))
        if gap == STAY:
            assert np.all(ub <= np.maximum(bound, top) + 1e-12)
            assert np.all(ub >= top - 1e-12)  # the reference satisfies its rows
            assert (ub < base.ubg[rows]).any()  # tighter than the road's edge
        else:
            np.testing.assert_array_equal(ub, base.ubg[rows])


def test_a_stay_outcome_without_creep_keeps_the_reference_lateral_extent():
    """``OptimisedConfig.stay_creep`` False: the NLP of a STAY outcome bounds the c-zone's
    upper edge by the reference's own (y_ref + the c-zone's lateral half extent at
    psi_ref), so it cannot creep towards the marking beyond its library plan; with it
    (True) the bound is the marking minus ``buffer_lat`` where that is higher. A "keep"
    reference at y = 0, psi = 0 (LF road, c-zone half sizes 4.0 x 1.25 m): 1.254 m
    (1.25 + 4.0 x 1e-3, the NLP's smooth |sin psi|), against 1.85 - 0.05 = 1.80 m."""
    from lfgc_opt.refine.refiner import _N_PATH_ROWS

    bounds = {}
    for creep in (True, False):
        ctrl = make_controller("optimised", CFG, ROAD, POLICY,
                               opt_cfg=dataclasses.replace(OCFG, stay_creep=creep))
        rec = Recorder(ctrl)
        run_episode(_hand_gap_scenario(), rec, driver_policy=POLICY)
        obs, sampled, _ = rec.log[0]
        fine, refs = ctrl.gap_references(obs, sampled, _beliefs(obs, sampled))
        names = lateral_plan_names(obs.ego, CFG, ROAD)
        keep = int(np.flatnonzero(np.asarray(sampled.diagnostics.feasible))[0])
        assert names[keep // fine.n_profiles] == "keep"
        ref_plan = ctrl._reference_plan(fine, keep, refs[0].predictions, sampled, names,
                                        True, STAY)
        nlp = ctrl.nlp
        rows = nlp.n_dyn + nlp.n_rate + _N_PATH_ROWS * np.arange(len(nlp.path_idx)) + 2
        prob = nlp.prepare(obs, ref_plan)
        bounds[creep] = prob.ubg[rows]
        ref = prob.ref[nlp.path_idx]
    np.testing.assert_array_equal(ref[:, [1, 3]], 0.0)  # y = 0, psi = 0 throughout
    # c-zone half sizes (4.0, 1.25); the NLP's smooth |sin psi| is 1e-3 at psi = 0, so
    # the lateral half extent is 1.25 + 4.0 * 1e-3 = 1.254 m
    assert CFG.geometry.c_half == pytest.approx((4.0, 1.25))
    np.testing.assert_allclose(bounds[False], 1.254, atol=1e-9)
    np.testing.assert_allclose(bounds[True], 1.80, atol=1e-9)


def test_a_plan_must_hand_over_a_state_with_a_drivable_stop():
    """``OptimisedLFGC.handover_can_stop``: the state an NLP plan hands over at t = dT
    must leave the sampled fallback a drivable emergency stop in the lane. The state of
    dense_slow seed 0, episode 346 at t = 13 s (3.4 m/s, 0.10 m/s sideways, -0.17 m/s^2
    lateral, 7.4 m before the end) does not: its lane-keeping stop turns the yaw past
    psi_max; the same state without the lateral motion does; a lane change under way
    is not tested."""
    from lfgc_opt.road import MergeRoad

    road = MergeRoad(accel_lane_end=136.029268)
    ctrl = OptimisedLFGC(SampledLFGC(CFG, road, FixedPolicy(CFG, road)), OCFG)
    sub = CFG.library.substeps
    bad = np.array([128.627, 0.146, 3.445, 0.102, -2.04, -0.169, -1.0, 0.0])
    calm = bad.copy()
    calm[[1, 3, 5]] = 0.0
    changing = bad.copy()
    changing[6] = 1.0  # lc_elapsed >= 0: a lane change under way
    for state, expect in ((bad, False), (calm, True), (changing, True)):
        ps = np.zeros((sub + 1, 8))
        ps[sub] = state
        assert ctrl.handover_can_stop(ps) is expect, state
    # the reason: the emergency stop's yaw from the bad state; the stop is the one of
    # the sampled controller's emergency candidates (slot 0, the profile held at -6)
    stop = ctrl.sampled.emergency_stop(bad)
    assert np.abs(stop.heading[0, 0]).max() > CFG.library.psi_max
    _, em_fine, _ = ctrl.sampled._emergency_library(bad)
    np.testing.assert_array_equal(stop.heading[0, 0], em_fine.heading[0, 0])
    assert stop.vx[0, 0, -1] == 0.0 and (np.diff(stop.vx[0, 0]) <= 0).all()


# ------------------------------------------------------------------- campaign options
def test_campaign_nlp_time_budget_option():
    from lfgc_opt.experiments.campaign_episode import split_params
    from lfgc_opt.registry import make_controller as make_variant

    _, opts = split_params({"nlp_time_budget": 7.0})
    assert opts["nlp_time_budget"] == 7.0
    assert split_params({})[1]["nlp_time_budget"] is None
    for bad in (-1.0, 0, "fast", float("inf"), True):
        with pytest.raises(LFGCInputError, match="nlp_time_budget"):
            split_params({"nlp_time_budget": bad})
    ref = make_variant("refined-sqp", CFG, ROAD, POLICY, nlp_time_budget=7.0)
    assert ref.refiner.rc.time_budget == 7.0
    opt = make_variant("optimised", CFG, ROAD, POLICY, nlp_time_budget=7.0)
    assert opt.nlp.rc.time_budget == 7.0
    assert opt.nlp.rc.w_x == _gap_refine_config().w_x == 0.0  # the gap NLP's own weights
    default = make_variant("refined-sqp", CFG, ROAD, POLICY)
    assert default.refiner.rc.time_budget == 0.05


def test_campaign_row_reports_optimisation_fallbacks():
    from lfgc_opt.campaign import EpisodeSpec
    from lfgc_opt.experiments.campaign_episode import episode_fn

    spec = EpisodeSpec(episode_id="opt-1", variant="optimised", seed=3,
                       params={"n_interacting": [1, 1], "duration": 3.0,
                               "nlp_time_budget": 5.0})
    row = episode_fn(spec)
    assert row["opt_steps"] == row["steps"] == 3
    assert 0 <= row["opt_fallbacks"] <= row["opt_steps"]
    reasons = json.loads(row["opt_fallback_reasons"])
    assert sum(reasons.values()) == row["opt_fallbacks"]
    assert row["outcome"] in ("success", "fail_to_merge", "collision", "road_departure",
                              "infeasible_motion")


@pytest.mark.parametrize("name", ["merge_over_stay", "ready_references", "stay_creep"])
def test_optimised_option_flags_must_be_bools(name):
    with pytest.raises(LFGCInputError, match=rf"OptimisedConfig.{name} must be True or False, "
                                             r"got 1"):
        OptimisedConfig(**{name: 1})
