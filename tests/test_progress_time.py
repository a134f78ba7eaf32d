"""Lateral motion tied to the travelled distance (issue 10, "infeasible motion at a crawl").

The lane-keeping plan (the quintic settle onto the lane centre, eq. (5)
`eqn:5th_order_poly`) is followed at the progress time tau, dtau/dt = min(1, vx / v_ref),
v_ref = max |dY/dtau| / tan(LC_HEADING_SHARE psi_max), wherever it would otherwise move
sideways faster than the car moves forward (docs/design.md). The refiner's verification
applies the outcome classifier's motion criteria (lfgc_opt.motion, one definition).
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from lfgc_opt import LFGCConfig, MergeRoad, build_ego_library
from lfgc_opt.controller import Observation, SampledLFGC
from lfgc_opt.motion import MOTION_REASONS, ego_poses, first_motion_violation, motion_violation
from lfgc_opt.refine.refiner import RefineConfig, TrajectoryRefiner, bicycle_to_planning
from lfgc_opt.trajectories import LC_HEADING_SHARE, initial_ego_state, solve_quintic

CFG = LFGCConfig()
LIB = CFG.library
ROAD = MergeRoad(accel_lane_end=300.0)
P = 27  # longitudinal profiles; index = 9 i0 + 3 i1 + i2 over levels (-4, 0, +2)
KEEP, SPEED_UP = 13, 26  # (0, 0, 0) and (+2, +2, +2) throughout
WAIT_THEN_GO = 1 * 9 + 2 * 3 + 2  # 0 m/s^2 in step 0, then +2 m/s^2


def test_ego_at_rest_has_no_lateral_displacement_until_it_moves():
    """At rest 0.2 m off the lane centre. Lane keeping settles with the quintic
    Y(tau) = 0.2 - 0.2 (10 u^3 - 15 u^4 + 6 u^5), u = tau / T_abort (T_abort = 2 s), whose
    largest lateral speed is 1.875 * 0.2 / 2 = 0.1875 m/s (at u = 1/2), so
    v_ref = 0.1875 / tan(0.4) = 0.4435 m/s. Standing still: y = 0.2 at every sample.
    Waiting one step, then +2 m/s^2: y = 0.2 until t = 1 s, then vx = 2 (t - 1) < v_ref
    until t = 1.222 s, so tau = int 2 (s - 1) / v_ref ds = (t - 1)^2 / v_ref there; at
    t = 1.1 s tau = 0.02255 s and y = Y(tau) (0.2 - 2.8e-6 m). Speeding up from rest at
    once, the settle (lateral speed ~ t^2) stays below tan(0.4) vx = 0.85 t on its own:
    that candidate keeps tau = t, the time-parameterised quintic."""
    ego = initial_ego_state(250.0, 0.2, 0.0)
    lib = build_ego_library(ego, LIB, ROAD, dt=LIB.dt_fine)
    t = lib.times
    y, vy = lib.y[0], lib.vy[0]
    np.testing.assert_array_equal(y[KEEP], 0.2)
    np.testing.assert_array_equal(vy[KEEP], 0.0)
    first = t <= 1.0 + 1e-9
    np.testing.assert_array_equal(y[WAIT_THEN_GO, first], 0.2)
    assert y[WAIT_THEN_GO, -1] < 0.2 - 1e-3  # it does settle once it moves
    v_ref = 1.875 * 0.2 / LIB.T_abort / np.tan(LC_HEADING_SHARE * LIB.psi_max)
    assert v_ref == pytest.approx(0.4435, abs=1e-4)
    tau = 0.1**2 / v_ref
    u = tau / LIB.T_abort
    expected = 0.2 - 0.2 * (10 * u**3 - 15 * u**4 + 6 * u**5)
    assert expected == pytest.approx(0.2 - 2.8e-6, abs=1e-7)
    assert y[WAIT_THEN_GO, 11] == pytest.approx(expected, abs=1e-12)
    c = solve_quintic([0.2, 0.0, 0.0], [0.0, 0.0, 0.0], LIB.T_abort)
    settle = t < LIB.T_abort
    np.testing.assert_allclose(y[SPEED_UP, settle], np.polyval(c[::-1], t[settle]), atol=1e-12)
    # y changes only while x does (every fine step, every lane-keeping candidate)
    dx, dy = np.diff(lib.x[0, :P]), np.diff(y[:P])
    assert np.all(dy[dx == 0.0] == 0.0)
    # and at cruising speed nothing changes: tau = t (the time-parameterised quintic)
    fast = build_ego_library(initial_ego_state(0.0, 0.2, 20.0), LIB, ROAD, dt=LIB.dt_fine)
    tt = fast.times[fast.times < LIB.T_abort]
    np.testing.assert_allclose(fast.y[0, KEEP, :len(tt)],
                               np.polyval(c[::-1], tt), atol=1e-12)


def test_stopping_ego_ends_at_rest_laterally():
    """504 of the dense_slow family in miniature: braking to a stop while the lane-keeping
    settle is still under way; the stopped states have vy = ay = 0 exactly (the next
    plan then starts from rest) and no fine step moves sideways."""
    ego = initial_ego_state(250.0, 0.05, 3.4)
    ego[3], ego[5] = 0.013, -0.01
    lib = build_ego_library(ego, LIB, ROAD, dt=LIB.dt_fine)
    k = 0  # lane keeping, -4 m/s^2 throughout: at rest from t = 0.85 s
    stopped = lib.vx[0, k] == 0.0
    assert stopped[-1] and not stopped[0]
    assert np.all(lib.vy[0, k, stopped] == 0.0) and np.all(lib.ay[0, k, stopped] == 0.0)
    dx, dy = np.diff(lib.x[0, k]), np.diff(lib.y[0, k])
    assert np.all(np.abs(dy) <= np.tan(LIB.psi_max) * dx + 1e-12)


low_speed_states = st.tuples(
    st.floats(0.0, 6.0),  # vx0
    st.floats(-0.6, 0.6),  # offset from the lane centre
    st.sampled_from([0, 1]),  # lane (1: merged, lane keeping in the target lane)
    st.floats(0.0, 2.5),  # lc_elapsed of a lane change under way (< 0: lane keeping)
    st.booleans(),  # lane change under way?
)


@settings(max_examples=60, deadline=None)
@given(low_speed_states)
def test_property_candidates_tied_to_distance_never_move_sideways(params):
    """Every lane-keeping candidate (and every abort of a lane change under way) of a
    low-speed state without lateral motion keeps |dy| <= dx tan(psi_max) (+1e-9) between
    fine samples and passes the outcome classifier's motion criteria from the start state
    on. (Lane changes are not tied to the distance, see docs/design.md; a state that
    already moves sideways faster than tan(0.4) vx0 at a crawl is not covered.)"""
    vx0, off, lane, elapsed, changing = params
    yc = float(ROAD.lane_center(lane if not changing else 0))
    ego = initial_ego_state(100.0, yc + off, vx0, lane=lane if not changing else 0)
    if changing:
        ego[6] = elapsed
    lib = build_ego_library(ego, LIB, ROAD, dt=LIB.dt_fine)
    slots = range(1, LIB.N + 1) if changing else [0]
    ks = [k for j in slots for k in range(j * P, (j + 1) * P) if lib.valid[0, k]]
    assert ks
    x, y = lib.x[0, ks], lib.y[0, ks]
    dx, dy = np.diff(x, axis=-1), np.diff(y, axis=-1)
    assert np.all(np.abs(dy) <= np.tan(LIB.psi_max) * dx + 1e-9)
    for k in ks:
        i, why = first_motion_violation(ego_poses(ego), ego_poses(lib.plan_states()[0, k, 1:]),
                                        LIB.psi_max)
        assert why is None, (k, i, why)


def test_stopped_ego_off_centre_stays_put_or_settles_while_moving():
    """End to end through the controller: at rest off centre the chosen plan never moves
    y while x stands still (the classifier's criteria hold on its whole fine plan)."""
    ego = initial_ego_state(250.0, -0.3, 0.0)
    plan = SampledLFGC(CFG, ROAD).step(Observation(time=0.0, ego=ego))
    assert not plan.diagnostics.fallback
    i, why = first_motion_violation(ego_poses(ego), ego_poses(plan.plan_states[1:]),
                                    LIB.psi_max)
    assert why is None, (i, why)


# ------------------------------------------------------------------ refiner side
@pytest.fixture(scope="module")
def refiner():
    return TrajectoryRefiner(CFG, ROAD, solver="ipopt", refine_cfg=RefineConfig(time_budget=2.0))


def test_refiner_rejects_a_plan_the_classifier_calls_infeasible_motion(refiner):
    """A crawl at 0.3 m/s with yaw 0.42 rad and full steering (0.3 rad): the yaw stays
    within psi_max (0.42 + 4 s * 0.3 / 2.5 * sin(beta) = 0.49 < 0.5), but the course the
    simulator records is psi + beta = 0.42 + atan(0.5 tan 0.3) = 0.5735 rad
    > psi_max + PSI_TOLERANCE = 0.55: infeasible motion ('heading') at the first step, so
    verify rejects it with the classifier's reason. With the wheels straight the same
    crawl (course 0.42) passes the motion check."""
    ego = initial_ego_state(150.0, 0.0, 0.3)
    obs = Observation(0.0, ego)
    plan = SampledLFGC(CFG, ROAD).step(obs)
    prob = refiner.prepare(obs, plan)
    for delta, bad in ((0.3, True), (0.0, False)):
        prob.s0 = np.array([150.0, 1.85, 0.3, 0.42])  # on the marking: the c-zone on the road
        prob.u_prev = np.array([0.0, delta])
        U = np.tile([0.0, delta], (refiner.n_knots, 1))
        states, controls = refiner.rollout(prob.s0, U), refiner.fine_controls(U)
        ps = bicycle_to_planning(states, controls, refiner.dt, refiner.params,
                                 np.zeros((len(states), 2)))
        prob.ego0 = ps[0].copy()  # the plan starts where the ego is
        assert np.abs(states[:, 3]).max() < LIB.psi_max  # the yaw bound holds
        ok, why, checks = refiner.verify(states, controls, prob)
        codes = motion_violation(ego_poses(ps[:-1]), ego_poses(ps[1:]), LIB.psi_max)
        if bad:
            course = 0.42 + np.arctan(0.5 * np.tan(0.3))
            assert course == pytest.approx(0.5735, abs=1e-4)
            assert MOTION_REASONS[codes[0]] == "heading"
            assert not ok and why == "motion: heading at t = 0.1 s", why
            assert checks["motion"] == "heading"
        else:
            assert not codes.any()
            assert checks.get("motion", "unset") is None, why
