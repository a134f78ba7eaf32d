"""The plan tracker (issue 12, item 3): follows the controller's plans on a kinematic bicycle."""

from __future__ import annotations

import numpy as np
import pytest

from lfgc_opt import (
    BicycleParams,
    LFGCConfig,
    MergeRoad,
    Observation,
    SampledLFGC,
    euler_step,
    initial_ego_state,
)
from lfgc_opt.tracker import PlanTracker, TrackerConfig, path_reference
from lfgc_opt.validation import LFGCInputError


@pytest.fixture(scope="module")
def lane_change_plan():
    """On an empty road the controller changes lanes at once (3.7 m in 3 s at 25 m/s)."""
    cfg, road = LFGCConfig(), MergeRoad()
    plan = SampledLFGC(cfg, road).step(Observation(time=0.0, ego=initial_ego_state(0, 0, 25.0)))
    assert plan.diagnostics.lateral_plan == "change@0"
    return plan.trajectory


def _follow(traj, bicycle, dt, s0, horizon=4.0, tracker=None):
    tracker = tracker or PlanTracker(bicycle)
    s = np.asarray(s0, float)
    errs = []
    for k in range(int(round(horizon / dt))):
        a, delta, _ = tracker.control(traj, k * dt, *s)
        s = euler_step(s, [a, delta], dt, bicycle)
        r = tracker.reference(traj, (k + 1) * dt)
        errs.append(np.hypot(s[0] - r.x, s[1] - r.y))
    return np.asarray(errs), s


@pytest.mark.parametrize("dt", [0.1, 0.05, 0.01])
@pytest.mark.parametrize("bicycle", [BicycleParams(), BicycleParams(l_f=1.2, l_r=1.6)],
                         ids=["project", "own"])
def test_follows_a_lane_change_within_20_cm(lane_change_plan, dt, bicycle):
    """Eq. (1) `eq:kinematic_bicycle` integrated (Euler, eq. (2) `eq:sys_dyn`) at 10 Hz or finer:
    the CG stays within 0.2 m of the plan over the whole lane change, for the project's bicycle and
    for a caller's own geometry (the reference yaw and steering are recomputed for it)."""
    errs, s = _follow(lane_change_plan, bicycle, dt, [0.0, 0.0, 25.0, 0.0])
    assert errs.max() < 0.2
    assert s[1] == pytest.approx(3.7, abs=0.1)  # in the target lane at the end


def test_open_loop_plan_controls_do_not_transfer_to_another_bicycle(lane_change_plan):
    """Why the tracker recomputes the feed-forward: the plan's own (a, delta) (quasi-static
    inverse for l_f = l_r = 2.5 m) applied open loop to a 2.8 m wheelbase car miss the
    target lane by metres."""
    traj, own, dt = lane_change_plan, BicycleParams(l_f=1.2, l_r=1.6), 0.1
    s = np.array([0.0, 0.0, 25.0, 0.0])
    for k in range(40):
        u = [np.interp(k * dt, traj["t"], traj["a"]), np.interp(k * dt, traj["t"], traj["delta"])]
        s = euler_step(s, u, dt, own)
    assert abs(s[1] - 3.7) > 1.0


def test_initial_offset_is_removed(lane_change_plan):
    """Starting 0.5 m right of the plan with a 0.05 rad heading error: the error decays
    (time constant ~T_lat = 1 s) below 0.1 m within 3 s and does not grow past 0.6 m."""
    errs, _ = _follow(lane_change_plan, BicycleParams(), 0.1, [0.0, -0.5, 25.0, 0.05])
    assert errs.max() < 0.6
    assert errs[30:].max() < 0.1


def test_on_the_reference_no_correction():
    """Straight constant-speed plan, vehicle on it: a = 0, delta = 0 exactly."""
    t = np.arange(41) * 0.1
    traj = {"t": t, "x": 20.0 * t, "y": np.full_like(t, 3.7), "vx": np.full_like(t, 20.0),
            "vy": 0 * t, "ax": 0 * t, "ay": 0 * t}
    a, delta, r = PlanTracker().control(traj, 1.0, 20.0, 3.7, 20.0, 0.0)
    assert (a, delta) == (0.0, 0.0)
    assert (r.x, r.y, r.v, r.psi) == (20.0, 3.7, 20.0, 0.0)


def test_circle_feedforward_is_the_exact_cg_inverse():
    """On a CG circle of radius R at speed v the bicycle needs sin(beta) = l_r / R and
    tan(delta) = L / l_r tan(beta): for l_r = 1.6, L = 2.8, R = 50 -> beta = 0.0320 rad,
    delta = 0.0560 rad; the yaw lags the course by beta."""
    v, R = 10.0, 50.0
    t = np.linspace(0, 2, 21)
    th = v * t / R
    traj = {"t": t, "x": R * np.sin(th), "y": R * (1 - np.cos(th)), "vx": v * np.cos(th),
            "vy": v * np.sin(th), "ax": -v**2 / R * np.sin(th), "ay": v**2 / R * np.cos(th)}
    r = path_reference(traj, 0.0, BicycleParams(l_f=1.2, l_r=1.6))
    assert r.delta == pytest.approx(np.arctan(2.8 / 1.6 * np.tan(np.arcsin(1.6 / R))))
    assert r.delta == pytest.approx(0.0560, abs=1e-4)
    assert r.course - r.psi == pytest.approx(np.arcsin(1.6 / R))


def test_outputs_respect_limits(lane_change_plan):
    cfg = TrackerConfig(max_steer=0.1, accel_range=(-3.0, 2.0))
    a, delta, _ = PlanTracker(config=cfg).control(lane_change_plan, 0.0, -30.0, 5.0, 10.0, 1.0)
    assert abs(delta) == pytest.approx(0.1) and a == pytest.approx(2.0)


def test_bad_input_is_named():
    with pytest.raises(LFGCInputError, match="T_psi"):
        TrackerConfig(T_psi=0.0)
    with pytest.raises(LFGCInputError, match="tracker measurement"):
        PlanTracker().control({"t": np.zeros(2)}, 0.0, np.nan, 0.0, 1.0, 0.0)


def test_never_brakes_at_rest():
    """Stopped past its stopped reference (the
    along-track term asks to go back): the tracker does not reverse."""
    t = np.arange(41) * 0.1
    traj = {"t": t, "x": np.full_like(t, 100.0), "y": 0 * t, "vx": 0 * t, "vy": 0 * t,
            "ax": 0 * t, "ay": 0 * t}
    a, _, _ = PlanTracker().control(traj, 1.0, 100.5, 0.0, 0.0, 0.0)
    assert a == 0.0
    a, _, _ = PlanTracker().control(traj, 1.0, 100.5, 0.0, 1.0, 0.0)  # moving: brakes
    assert a < 0.0


def test_steering_feedback_fades_out_at_a_crawl():
    """Straight reference, on the path, 0.1 rad heading error: at 4 m/s the heading loop asks
    -L e / (v T_psi) = -5 * 0.1 / (4 * 0.3) = -0.4167 rad; at 0.5 m/s (below v_min = 2) the
    floor v_fb = 2 gives -0.8333, faded by 0.5 / 2 -> -0.2083; at rest 0."""
    t = np.arange(41) * 0.1
    traj = {"t": t, "x": 0 * t, "y": 0 * t, "vx": np.full_like(t, 4.0), "vy": 0 * t,
            "ax": 0 * t, "ay": 0 * t}
    trk = PlanTracker()
    assert trk.control(traj, 0.0, 0.0, 0.0, 4.0, 0.1)[1] == pytest.approx(-5 * 0.1 / 1.2)
    assert trk.control(traj, 0.0, 0.0, 0.0, 0.5, 0.1)[1] == pytest.approx(-0.25 * 5 * 0.1 / 0.6)
    assert trk.control(traj, 0.0, 0.0, 0.0, 0.0, 0.1)[1] == 0.0


def _crawl_sideways_plan(vy=0.2, n=11, dt=0.1):
    """A plan that moves only sideways at ``vy`` (the lateral settle of a stopped car)."""
    t = np.arange(n) * dt
    return {"t": t, "x": np.full(n, 300.0), "y": 0.5 + vy * t, "vx": np.zeros(n),
            "vy": np.full(n, vy), "ax": np.zeros(n), "ay": np.zeros(n)}


def test_a_sideways_plan_at_a_crawl_is_no_forward_acceleration():
    # highway-env (docs/integration.md): a 0.2 m/s sideways reference at rest became
    # +0.03..+0.29 m/s^2 of forward acceleration and a creep into the end barrier. Along
    # the car's heading the plan asks for no speed and no progress: a = 0 at rest.
    tr = PlanTracker()
    a, _, _ = tr.control(_crawl_sideways_plan(), 0.3, 300.0, 0.56, 0.0, 0.0)
    assert a == pytest.approx(0.0, abs=1e-12)  # cos(pi / 2) in floats
    # Rolling at 0.3 m/s the speed error along the heading brakes it (k_v = 1: -0.3).
    a, _, _ = tr.control(_crawl_sideways_plan(), 0.3, 300.0, 0.56, 0.3, 0.0)
    assert a == pytest.approx(-0.3)


def test_curvature_beyond_the_steering_limit_is_clamped():
    # An arc of radius 1 m (kappa = 1): l_r kappa = 2.5 would ask for beta ~ 81 degrees;
    # with max_steer = 0.6 rad, beta <= atan(l_r / L tan 0.6) = atan(0.5 * 0.684) = 0.3293.
    t = np.arange(5) * 0.1
    v = 1.0
    traj = {"t": t, "x": np.sin(t), "y": 1 - np.cos(t), "vx": v * np.cos(t),
            "vy": v * np.sin(t), "ax": -np.sin(t), "ay": np.cos(t)}
    tr = PlanTracker()
    r = tr.reference(traj, 0.0)
    assert r.course == pytest.approx(0.0)
    assert r.psi == pytest.approx(-np.arctan(0.5 * np.tan(0.6)), abs=1e-9)
    assert r.delta == pytest.approx(0.6, abs=1e-9)
    # Without the limit (the function's default) the path's own slip angle is used.
    assert path_reference(traj, 0.0, tr.bicycle).psi < -1.0
