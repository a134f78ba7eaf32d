"""S_safe on the fine grid and the lane end as a wall (issue 10, items 4 and 5).

- the road, heading and lane-end parts of S_safe are tested every 0.1 s, not only at the
  control samples (the reproducer of issue 10 and a property test over random states);
- a candidate is feasible only if the ego could still stop before the end of the
  acceleration lane, from every state of it, by braking at
  ``ControllerConfig.emergency_decel``; the fallback prefers the emergency stop;
- closed loop against a wall of vehicles in the target lane: the ego never passes the
  lane end and never collides, judged from the executed poses.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from lfgc_opt.config import ControllerConfig, LFGCConfig
from lfgc_opt.controller import Observation, SampledLFGC
from lfgc_opt.learning.training import sample_scenario_states
from lfgc_opt.policies import Policy
from lfgc_opt.reward import boxes_overlap
from lfgc_opt.road import MergeRoad
from lfgc_opt.sim.simulator import Scenario, VehicleSpec, run_episode
from lfgc_opt.trajectories import build_ego_library, initial_ego_state
from lfgc_opt.validation import LFGCInputError

CFG = LFGCConfig()
G = CFG.geometry
PSI_MAX = CFG.library.psi_max
A_E = CFG.controller.emergency_decel
#: the reproducer of issue 10: empty road, lane end 221.704 m
REPRO_ROAD = MergeRoad(accel_lane_end=221.704)
REPRO_EGO = np.array([189.414, 1.409, 28.643, 0.669, 1.492, -0.947, -1.0, 0.0])


class FixedPolicy(Policy):
    """Leader: always the +2 profile; follower: always the -4 profile (fast, closed form)."""

    name = "fixed"

    def choose(self, pair_states, role):
        ps = self._check(pair_states)
        return np.full(len(ps), len(self.profiles) - 1 if role in (0, "leader") else 0)


def _controller(road, cfg=CFG):
    return SampledLFGC(cfg, road, policy=FixedPolicy(cfg, road))


def _fine_poses(plan):
    tr = plan.trajectory
    return tr["x"][1:], tr["y"][1:], tr["psi"][1:], tr["v"][1:]


def _overshoot(road, x, y, psi, v, decel=A_E, margin=0.0):
    """Independent stop-before-the-end test: for the poses whose centre is still in the
    acceleration lane, how far the front of the c-zone would come to rest past
    ``accel_lane_end - margin``."""
    hl, hw = G.c_half
    front = x + hl * np.abs(np.cos(psi)) + hw * np.abs(np.sin(psi))
    rest = front + v**2 / (2 * decel)
    in_lane = y < road.merge_boundary_y
    return np.where(in_lane, np.maximum(rest - (road.accel_lane_end - margin), 0.0), 0.0)


def _on_road(road, x, y, psi):
    """Independent road part of S_safe: the footprint (road box) within the edges and the
    c-zone clear of the closed end of the acceleration lane."""
    edges = road.box_road_status(x, y, psi, *G.road_half)[0]
    end_hit = road.box_road_status(x, y, psi, *G.c_half)[1]
    return edges & ~end_hit


# ------------------------------------------------------------------ road helpers
def test_stop_overshoot_hand_computed():
    road = MergeRoad(accel_lane_end=100.0)
    hl, hw = G.c_half  # 4.0, 1.25
    # 20 m/s at 6 m/s^2 stops in 400 / 12 = 33.33 m; front of the c-zone at x + 4.
    x = np.array([50.0, 64.0, 64.0, 64.0])
    y = np.array([0.0, 0.0, 1.9, -0.3])  # the third pose's centre is past the marking
    out = road.stop_overshoot(x, y, 0.0, 20.0, 6.0, (0.0, 0.0), (hl, hw))
    over = 64 + 4 + 400 / 12 - 100  # 1.333 m
    np.testing.assert_allclose(out, [0.0, over, 0.0, over])
    # a margin moves the wall: the resting point must be 2 m before the end
    out = road.stop_overshoot(x, y, 0.0, 20.0, 6.0, (0.0, 0.0), (hl, hw), margin=2.0)
    np.testing.assert_allclose(out, [0.0, over + 2.0, 0.0, over + 2.0])
    # With the footprint as the body the third pose (lowest corner at 0.9 m) still counts.
    out = road.stop_overshoot(x, y, 0.0, 20.0, 6.0, G.footprint_half, (hl, hw))
    assert out[2] == pytest.approx(over)


def test_box_road_status_splits_edges_and_lane_end():
    road = MergeRoad(accel_lane_end=100.0)
    hl, hw = G.c_half
    inside, end = road.box_road_status([90.0, 97.0, 97.0, 50.0], [0.0, 0.0, 3.7, -1.0], 0.0,
                                       hl, hw)
    np.testing.assert_array_equal(inside, [True, True, True, False])
    np.testing.assert_array_equal(end, [False, True, False, False])
    np.testing.assert_array_equal(road.box_on_road([90.0, 97.0, 97.0, 50.0],
                                                   [0.0, 0.0, 3.7, -1.0], 0.0, hl, hw),
                                  inside & ~end)


@pytest.mark.parametrize("field,value", [("emergency_decel", 0.0), ("emergency_decel", np.nan),
                                         ("lane_end_commit", "rear"), ("stop_margin", -1.0)])
def test_controller_config_rejects_bad_wall_settings(field, value):
    with pytest.raises(LFGCInputError, match=field):
        ControllerConfig(**{field: value})


# ------------------------------------------------------------- fine-grid S_safe
def test_issue_reproducer_stays_on_road_or_is_flagged_fallback():
    """Issue 10: the plan ``change@0`` took the footprint off the road at t = 1.2-1.6 s
    (between control samples) and was not flagged. Now it stays on the road at every
    0.1 s or is a fallback."""
    ctrl = SampledLFGC(CFG, REPRO_ROAD)  # the exact game; the road is empty anyway
    plan = ctrl.step(Observation(0.0, REPRO_EGO))
    x, y, psi, v = _fine_poses(plan)
    on_road = REPRO_ROAD.box_on_road(x, y, psi, *G.c_half)
    d = plan.diagnostics
    assert d.fallback or on_road.all(), (d.lateral_plan, plan.trajectory["t"][1:][~on_road])
    # This state is doomed within the library (28.6 m/s, 32 m before the end, the
    # footprint over the marking): it must be flagged, and no candidate is feasible.
    assert d.fallback and not d.feasible.any()


def test_issue_reproducer_earlier_state_plans_a_feasible_merge():
    """The same merge 1 s earlier (~29 m further back) is feasible, and the plan then
    stays on the road and can stop before the end from every state in the lane."""
    ego = REPRO_EGO.copy()
    ego[0] -= 60.0
    plan = _controller(REPRO_ROAD).step(Observation(0.0, ego))
    assert not plan.diagnostics.fallback
    x, y, psi, v = _fine_poses(plan)
    assert REPRO_ROAD.box_on_road(x, y, psi, *G.c_half).all()
    assert np.all(_overshoot(REPRO_ROAD, x, y, psi, v) == 0.0)


def test_property_non_fallback_plans_stay_on_road_on_the_fine_grid():
    """Random observations of the scenario family (every lateral phase, 30 m past to
    350 m before the lane end, one interacting vehicle): a plan that is not a fallback
    keeps its c-zone on the road, its heading within psi_max and its stop-before-the-end
    margin at every 0.1 s sample."""
    rng = np.random.default_rng(2024)
    road = MergeRoad(accel_lane_end=300.0)
    states = sample_scenario_states(300, rng, CFG, road)
    ctrl = _controller(road)
    checked = 0
    for s in states:
        if s[0] + 0.5 * G.length >= road.accel_lane_end and s[1] < road.merge_boundary_y:
            continue  # already at the end: not a valid planning state
        ctrl.reset()
        plan = ctrl.step(Observation(0.0, s[:8], s[None, 8:], (1,)))
        if plan.diagnostics.fallback:
            continue
        checked += 1
        x, y, psi, v = _fine_poses(plan)
        on_road = _on_road(road, x, y, psi)
        assert on_road.all(), (s.tolist(), plan.diagnostics.lateral_plan)
        assert np.all(np.abs(plan.trajectory["psi"]) <= PSI_MAX + 1e-12), s.tolist()
        assert np.all(_overshoot(road, x, y, psi, v) == 0.0), s.tolist()
    assert checked > 150


# ------------------------------------------------------------- the lane end is a wall
def test_stop_rule_excludes_candidates_that_cannot_stop_before_the_end():
    """Lane keeping 100 m before the end at 25 m/s on an empty road: a candidate is
    feasible iff the resting point (6 m/s^2) from each of its states is before the end.
    Among them the step chooses one whose *waiting* states (followed by lane keeping at
    the next control sample) also rest merge_room = 16 m before it (the ego can still
    brake for that: at -4 m/s^2 it rests at 200 + 4 + 625 / 8 = 282.1 m, 17.9 m before
    the end): the room is a preference, not a constraint (session 8). The candidates
    that brake early keep it, those that keep the speed cannot stop at all."""
    road = MergeRoad(accel_lane_end=300.0)
    ego = initial_ego_state(200.0, 0.0, 25.0)
    ctrl = _controller(road)
    plan = ctrl.step(Observation(0.0, ego))
    d = plan.diagnostics
    lib = plan.library
    fine = build_ego_library(ego, CFG.library, road, dt=CFG.library.dt_fine)
    sl = slice(1, None)
    sub = CFG.library.substeps
    n_fine = fine.x.shape[2] - 1
    next_sample = sub * ((np.arange(1, n_fine + 1) + sub - 1) // sub)
    waiting = fine.lc_elapsed[0][:, next_sample] < 0
    assert CFG.controller.merge_room == 16.0
    margin = np.where(waiting, 16.0, 0.0)
    args = (road, fine.x[0, :, sl], fine.y[0, :, sl], fine.heading[0, :, sl],
            fine.speed[0, :, sl])
    over = _overshoot(*args, margin=0.0).max(axis=1)
    over_room = _overshoot(*args, margin=margin).max(axis=1)
    on_road = _on_road(road, fine.x[0, :, sl], fine.y[0, :, sl],
                       fine.heading[0, :, sl]).all(axis=1)
    heading = (np.abs(fine.heading[0]) <= PSI_MAX).all(axis=1)
    expected = lib.valid[0] & (over == 0.0) & on_road & heading
    np.testing.assert_array_equal(d.feasible, expected)
    assert expected.any() and not expected[lib.valid[0]].all()
    with_room = expected & (over_room == 0.0)
    assert with_room.any() and not with_room[expected].all()
    assert not d.fallback and with_room[d.chosen]
    assert "room_relaxed" not in d.info


@pytest.mark.parametrize("fine_check", [True, False])
def test_fallback_prefers_the_emergency_stop_in_the_lane(fine_check):
    """45 m before the end at 22 m/s: -4 m/s^2 cannot stop the c-zone front in time
    (22^2 / 8 = 60.5 m), 6 m/s^2 can (40.3 m). With the target lane blocked alongside,
    the fallback takes the emergency stop in the lane (not the objective's choice of
    driving on into the end). It meets every constraint, so the step is not a fallback
    but an emergency plan; the library's own scores are kept."""
    road = MergeRoad(accel_lane_end=300.0)
    ego = initial_ego_state(255.0, 0.0, 22.0)
    env = np.array([[255.0 + dx, road.lane_center(1), 22.0, 0.0] for dx in (-18, -9, 0, 9, 18)])
    cfg = replace(CFG, controller=replace(CFG.controller, fine_safety_check=fine_check))
    plan = _controller(road, cfg).step(Observation(0.0, ego, environment=env))
    d = plan.diagnostics
    assert not d.fallback and d.info.get("emergency")
    # the executed trajectory is the chosen emergency candidate (resampled finely)
    np.testing.assert_allclose(plan.plan_states[::CFG.library.substeps],
                               plan.library.plan_states()[0, d.chosen], atol=1e-9)
    assert d.feasible[d.chosen]
    assert d.lateral_plan == "keep"
    np.testing.assert_allclose(plan.trajectory["a"][:10], -A_E, atol=1e-9)
    x, y, psi, v = _fine_poses(plan)
    assert road.box_on_road(x, y, psi, *G.c_half).all()
    assert np.all(_overshoot(road, x, y, psi, v) == 0.0)
    # the library's diagnostics are kept for inspection
    lib_obj, lib_sp, lib_feas = d.info["library_scores"]
    assert lib_obj.shape == (CFG.library.n_ego_trajectories,) and not lib_feas.any()


def _wall_scenario(v, d_end, road, spacing=10.0):
    """Ego ``d_end`` m (front of its footprint) before the end at speed ``v``; the target
    lane a wall of constant-speed cars at the ego's speed, bumper gaps 5 m, from 300 m
    behind to 150 m ahead (the first 3 nearest the ego interacting, the rest
    environment)."""
    x_ego = road.accel_lane_end - d_end - 0.5 * G.length
    offs = np.arange(-300.0, 150.0 + 1e-9, spacing)
    near = np.argsort(np.abs(offs))[:3]
    vehicles = tuple(
        VehicleSpec(vehicle_id=i + 1, x=float(x_ego + o), v=float(max(v, 8.0)), lane=1,
                    driver="constant", interacting=bool(i in near))
        for i, o in enumerate(offs)
    )
    return Scenario(name=f"wall-v{v:g}-d{d_end:g}", ego_x=float(x_ego), ego_v=float(v),
                    vehicles=vehicles, road=road, duration=10.0)


def _executed_checks(res, road):
    """From the executed poses: max overshoot of the footprint front past the lane end
    while any of the footprint is in the acceleration lane, and whether any footprint
    overlapped another vehicle's (default-size) footprint."""
    x, y, psi = res.ego[:, 0], res.ego[:, 1], res.ego[:, 3]
    hl, hw = G.footprint_half
    front = x + hl * np.abs(np.cos(psi)) + hw * np.abs(np.sin(psi))
    low = y - hl * np.abs(np.sin(psi)) - hw * np.cos(psi)
    in_lane = low < road.merge_boundary_y
    past = np.where(in_lane, front - road.accel_lane_end, -np.inf).max()
    hit = boxes_overlap(x[:, None], y[:, None], psi[:, None], G.footprint_half,
                        res.others[:, :, 0], res.others[:, :, 1], 0.0, G.footprint_half)
    return past, bool(hit.any())


@pytest.mark.parametrize("v", [5.0, 10.0, 15.0, 20.0, 25.0, 30.0])
def test_blocked_target_lane_the_ego_stops_before_the_end(v):
    """Closed loop, target lane blocked by a wall of cars: over distances from just
    beyond the emergency stopping distance (plus the c-zone's 1.5 m) to 150 m, the
    executed footprint never reaches the lane end and never touches another car."""
    road = MergeRoad(accel_lane_end=400.0)
    d_min = v**2 / (2 * A_E) + 0.5 * G.c_margin[0] + 1.0
    for d_end in (d_min, d_min + 10.0, d_min + 40.0, 150.0):
        res = run_episode(_wall_scenario(v, d_end, road), _controller(road))
        past, hit = _executed_checks(res, road)
        assert past < 0.0, (v, d_end, past, res.outcome)
        assert not hit, (v, d_end, res.outcome)
        assert res.outcome != "collision"


# ------------------------------------------------------- the refiner never leaves the road
@pytest.fixture(scope="module", params=["ipopt", "sqpmethod"])
def refiner(request):
    from lfgc_opt.refine.refiner import RefineConfig, TrajectoryRefiner

    # a generous budget: the verification, not the clock, must decide here
    return TrajectoryRefiner(CFG, REPRO_ROAD, solver=request.param,
                             refine_cfg=RefineConfig(time_budget=2.0))


def test_refiner_rejects_off_road_plan_even_if_the_sampled_one_is(refiner):
    """Issue 10: ``verify`` accepted an off-road refined plan of the reproducer (9 fine
    samples of the c-zone off the road) because it was "not worse" than the off-road
    sampled plan. Now the road is an absolute requirement: the refiner falls back to the
    (flagged) sampled plan, and the refined trajectory it solved is rejected as such.

    Since session 8 the NLP also carries the stop-before-the-end rows, and for this
    plan (which can neither stay on the road nor stop before the end) the solver ends
    without an accepted solution (IPOPT: no feasible point in 40 iterations; sqpmethod:
    infeasible) before the verification is reached. The verification is checked on the
    refiner's own warm start instead: the sampled plan's controls, rate-limited and
    rolled out on the bicycle (dynamically consistent, within bounds), off the road."""
    obs = Observation(0.0, REPRO_EGO)
    plan = SampledLFGC(CFG, REPRO_ROAD).step(obs)
    assert plan.diagnostics.fallback
    refiner.reset()
    res = refiner.refine(obs, plan)
    assert res.fallback and res.plan is plan, res.reason
    assert res.reason.startswith(("verify: road", "solver_status", "infeasible")), res.reason
    prob = refiner.prepare(obs, plan)
    _, U = refiner.unpack(refiner._quintic_guess(prob))
    res.states, res.controls = refiner.rollout(prob.s0, U), refiner.fine_controls(U)
    x, y, psi = res.states[1:, 0], res.states[1:, 1], res.states[1:, 3]
    assert not REPRO_ROAD.box_on_road(x, y, psi, *G.c_half).all()
    ok, why, checks = refiner.verify(res.states, res.controls, prob)
    assert not ok and why == "road" and checks["road"] > 0
    # ... even if the sampled plan were off the road at every sample ("not worse")
    prob.sampled_checks = refiner.sampled_safety(prob)
    prob.sampled_checks["road"] = refiner.n_fine - 1
    ok, why, _ = refiner.verify(res.states, res.controls, prob)
    assert not ok and why == "road"


def test_refiner_rejects_a_plan_that_cannot_stop_before_the_end(refiner):
    """A straight, on-road, collision-free trajectory whose states near the end are too
    fast to stop before it at emergency_decel is rejected ("stop before the end")."""
    road = REPRO_ROAD
    ego = initial_ego_state(road.accel_lane_end - 110.0, 0.0, 25.0)
    obs = Observation(0.0, ego)
    plan = SampledLFGC(CFG, road).step(obs)
    assert not plan.diagnostics.fallback
    prob = refiner.prepare(obs, plan)
    U = np.zeros((refiner.n_knots, 2))  # hold 25 m/s: 100 m in 4 s, on the road
    states = refiner.rollout(prob.s0, U)
    controls = refiner.fine_controls(U)
    prob.u_prev = np.zeros(2)
    assert road.box_on_road(states[:, 0], states[:, 1], states[:, 3], *G.c_half).all()
    ok, why, checks = refiner.verify(states, controls, prob)
    assert not ok and why.startswith("stop before the end"), why
    # The reference plan waits (keeps its lane) to the end of the horizon, so the last
    # state keeps merge_room = 16 m (the ego could still brake for it: at -4 m/s^2 from
    # 110 m before the end at 25 m/s it rests 110 - 4 - 78.1 = 27.9 m before it); its
    # resting point x + 4 + 25^2 / 12 lies that much further past end - 16.
    assert plan.plan_states[-1, 6] < 0
    expected = (states[-1, 0] + G.c_half[0] + 25.0**2 / (2 * A_E)
                - (road.accel_lane_end - 16.0))
    assert checks["stop_overshoot"] == pytest.approx(expected)


@pytest.mark.parametrize("variant", ["refined-ipopt", "refined-sqp"])
def test_refined_variants_on_the_reproducer(variant):
    """End to end with the variants by name: the executed plan of the reproducer's step
    is on the road at every 0.1 s, or the step is a flagged fallback."""
    from lfgc_opt.refine.refiner import RefineConfig
    from lfgc_opt.refine.variants import make_controller

    ctrl = make_controller(variant, CFG, REPRO_ROAD,
                           refine_cfg=RefineConfig(time_budget=2.0))
    for ego in (REPRO_EGO, REPRO_EGO - np.array([60.0, 0, 0, 0, 0, 0, 0, 0])):
        ctrl.reset()
        plan = ctrl.step(Observation(0.0, ego))
        x, y, psi, v = _fine_poses(plan)
        on = REPRO_ROAD.box_on_road(x, y, psi, *G.c_half).all()
        assert on or plan.diagnostics.fallback
        if not plan.diagnostics.fallback:
            assert np.all(_overshoot(REPRO_ROAD, x, y, psi, v) == 0.0)


# ---------------------------------------------------------------- SQP time budget
def test_sqp_wall_clock_stops_the_solve_within_the_budget():
    """sqpmethod has only an iteration limit; the refiner's iteration callback stops it
    when the next iteration would overrun ``time_budget``. With a budget below one
    iteration it stops at the first callback (iteration 0) instead of iterating to
    ``max_iter_sqp``, and the step falls back to the sampled plan."""
    from lfgc_opt.refine.refiner import RefineConfig, TrajectoryRefiner
    from lfgc_opt.sim.scenarios import LF_ROAD, leader_follower_scenario

    sc = leader_follower_scenario("b")
    obs = Observation(0.0, initial_ego_state(sc.ego_x, 0.0, sc.ego_v),
                      np.array([[v.x, LF_ROAD.lane_center(v.lane), v.v] for v in sc.vehicles]),
                      tuple(v.vehicle_id for v in sc.vehicles))
    plan = _controller(LF_ROAD).step(obs)
    tight = TrajectoryRefiner(CFG, LF_ROAD, solver="sqpmethod",
                              refine_cfg=RefineConfig(time_budget=1e-6, max_iter_sqp=50))
    res = tight.refine(obs, plan)
    assert res.fallback and res.plan is plan
    assert res.reason.startswith("time_budget: stopped after 0 iterations"), res.reason
    assert res.status == "User_Requested_Stop" and res.iterations == 0
    assert tight._clock.stopped and tight._clock.calls == 1
    # a generous budget: the clock never fires and the refinement is accepted
    loose = TrajectoryRefiner(CFG, LF_ROAD, solver="sqpmethod",
                              refine_cfg=RefineConfig(time_budget=2.0))
    res = loose.refine(obs, plan)
    assert not res.fallback, res.reason
    assert not loose._clock.stopped and loose._clock.calls == res.iterations + 1


def test_road_status_and_overshoot_shortcuts_are_exact():
    """The hot-path shortcuts of box_road_status / stop_overshoot (bounds without
    trigonometry) give exactly the full computation on random poses around the edges
    and the lane end."""
    rng = np.random.default_rng(5)
    road = MergeRoad(accel_lane_end=100.0)
    n = 20000
    x = rng.uniform(80.0, 110.0, n)
    y = rng.uniform(road.y_min - 1.0, road.y_max + 1.0, n)
    psi = rng.uniform(-0.6, 0.6, n)
    v = rng.uniform(0.0, 20.0, n)
    hl, hw = G.c_half
    c, s = np.cos(psi), np.sin(psi)
    ex = hl * np.abs(c) + hw * np.abs(s)
    ey = hl * np.abs(s) + hw * np.abs(c)
    inside_ref = (y - ey >= road.y_min - 1e-9) & (y + ey <= road.y_max + 1e-9)
    hits_ref = road._touches_closed_quadrant(x, y, c, s, ex, ey, hl, hw)
    inside, hits = road.box_road_status(x, y, psi, hl, hw)
    np.testing.assert_array_equal(inside, inside_ref)
    np.testing.assert_array_equal(hits, hits_ref)
    assert hits.any() and (~inside).any() and inside.any()
    for body in ((0.0, 0.0), G.footprint_half):
        low = y - (body[0] * np.abs(s) + body[1] * np.abs(c))
        rest = x + ex + v**2 / (2 * A_E)
        ref = np.where(low < road.merge_boundary_y, np.maximum(rest - 100.0, 0.0), 0.0)
        np.testing.assert_allclose(road.stop_overshoot(x, y, psi, v, A_E, body, G.c_half),
                                   ref, rtol=0, atol=1e-12)


def test_a_stop_in_the_lane_keeps_its_heading():
    """Campaign episode lfgc-00158 (seed 0, default family): 8 m before the end at
    5.4 m/s with a millimetre lateral residual (vy = -0.01 m/s), the library's stops in
    the lane got headings up to pi/2 at standstill (atan2 of the residual, curvature
    ~ 1/v^2), were excluded by psi_max and turned their c-zones across the marking; the
    fallback then turned the ego sideways into the target lane and it was hit. Below
    STOPPED_SPEED a sample holds its heading, and the emergency stop in the lane is
    feasible."""
    from lfgc_opt.trajectories import STOPPED_SPEED

    road = MergeRoad(accel_lane_end=320.355)
    ego = np.array([311.68, 0.0, 5.36, -0.01, -4.0, 0.02, -1.0, 0.0])
    fine = build_ego_library(ego, CFG.library, road, dt=CFG.library.dt_fine)
    keep = slice(0, fine.n_profiles)  # lane keeping, every profile
    stopped = fine.speed[0, keep] < STOPPED_SPEED
    assert stopped.any()
    assert np.all(np.abs(fine.heading[0, keep]) <= PSI_MAX)
    assert np.all(np.abs(fine.heading[0, keep][stopped]) <= 0.05)
    assert np.all(fine.steering[0, keep][stopped] == 0.0)
    plan = _controller(road).step(Observation(0.0, ego))
    d = plan.diagnostics
    assert not d.fallback and d.lateral_plan == "keep"
    x, y, psi, v = _fine_poses(plan)
    assert road.box_on_road(x, y, psi, *G.c_half).all()
    assert np.all(_overshoot(road, x, y, psi, v) == 0.0)
