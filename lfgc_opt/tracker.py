"""Plan tracker: the chosen plan -> (a, delta_f) at the caller's rate (issue 12, item 3).

The controller assumes its plan "is accurately realized" by a lower-level controller
(Sec. II); this module is that controller for a kinematic bicycle (eq. (1)
`eq:kinematic_bicycle`). The plan's fine-grid trajectory (x, y, vx, vy, ax, ay of the centre of
gravity) is read at the current time since the plan started (linear interpolation), and:

- feed-forward from the plan's path: course c = atan2(vy, vx), curvature
  kappa = (vx ay - vy ax) / v^3, acceleration along the path a_r. For the CG path of
  eq. (1) `eq:kinematic_bicycle` the slip angle is constant on an arc of curvature kappa when
  sin(beta) = l_r kappa, the steering tan(delta) = (l_f + l_r) / l_r tan(beta) and the yaw
  psi_r = c - beta -- computed with the *tracker's* bicycle, so a caller's own vehicle
  (other l_f, l_r) gets its own steering and yaw reference from the same path;
- feedback on the measured pose, in the path frame: the cross-track error e_lat asks for a
  heading correction -atan(e_lat / (v T_lat)) and the heading error is removed with
  time constant T_psi through the yaw rate v / l_r sin(beta) ~ v delta / L; the speed error
  and the along-track error, both taken along the car's heading (a plan moving sideways
  asks for no forward speed), are fed back on a (never negative at rest: no plan
  reverses; a simulator integrating speed by Euler should also clip a >= -v / dt); the
  path curvature is clamped to what ``TrackerConfig.max_steer`` can drive.

The plan's own (a, delta) (``Plan.trajectory["a"/"delta"]``) are the quasi-static inverse
of eq. (1) `eq:kinematic_bicycle` applied open loop; they drift by ~0.2 m over a lane change
(docs/design.md), which the feedback removes.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .dynamics import BicycleParams, path_curvature
from .validation import LFGCInputError, require_finite, require_positive

#: Fine-grid trajectory arrays the tracker reads (``Plan.trajectory`` keys).
TRACK_FIELDS = ("t", "x", "y", "vx", "vy", "ax", "ay")


@dataclass(frozen=True)
class TrackerConfig:
    """Gains and limits of :class:`PlanTracker` (*choose*, tuned on the project's bicycle
    at 10 Hz: a lane change is followed within a few cm, see tests/test_tracker.py).

    - ``T_lat`` [s]: time constant of the cross-track correction;
    - ``T_psi`` [s]: time constant of the heading correction (>= ~2 control periods);
    - ``k_v`` [1/s], ``k_x`` [1/s^2]: speed and along-track feedback on a;
    - ``max_heading_correction`` [rad]: bound of the heading asked by the cross-track term;
    - ``accel_range`` [m/s^2], ``max_steer`` [rad]: actuator limits of the output;
    - ``v_min`` [m/s]: speed floor in the feedback gains (no division by a standstill);
      below it the steering feedback fades out linearly with the speed.
    """

    T_lat: float = 1.0
    T_psi: float = 0.3
    k_v: float = 1.0
    k_x: float = 0.3
    max_heading_correction: float = 0.2
    accel_range: tuple[float, float] = (-8.0, 5.0)
    max_steer: float = 0.6
    v_min: float = 2.0

    def __post_init__(self):
        for name in ("T_lat", "T_psi", "max_heading_correction", "max_steer", "v_min"):
            require_positive(f"TrackerConfig.{name}", getattr(self, name))
        for name in ("k_v", "k_x"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v >= 0):
                raise LFGCInputError(f"TrackerConfig.{name} must be finite and >= 0, got {v!r}")
        lo, hi = self.accel_range
        if not (np.isfinite(lo) and np.isfinite(hi) and lo < 0 < hi):
            raise LFGCInputError(
                f"TrackerConfig.accel_range must be (lo < 0 < hi), got {self.accel_range!r}")


@dataclass(frozen=True)
class Reference:
    """The plan read at one time: pose, speed, acceleration and steering feed-forward."""

    x: float
    y: float
    v: float
    psi: float
    course: float
    a: float
    delta: float


def path_reference(traj: dict, tau: float, bicycle: BicycleParams,
                   max_steer: float | None = None) -> Reference:
    """The plan ``traj`` (arrays ``TRACK_FIELDS`` on its time grid ``t``, from 0) at time
    ``tau`` since it started, for a vehicle with ``bicycle`` geometry (see module doc).
    Beyond the plan's end its last sample is held. ``max_steer``: the curvature is
    clamped to what that steering angle can drive (|beta| <= atan(l_r / L tan
    max_steer)); a crawling plan with a sharp lateral correction would otherwise ask for
    a slip angle near 90 degrees and a yaw reference the car cannot take (measured in
    highway-env: a 2.1 rad reference, full lock the wrong way, a road departure at
    1.5 m/s)."""
    t = traj["t"]
    tau = float(np.clip(tau, t[0], t[-1]))
    x, y, vx, vy, ax, ay = (float(np.interp(tau, t, traj[k])) for k in TRACK_FIELDS[1:])
    v = float(np.hypot(vx, vy))
    if v < 0.1:  # standstill: no direction of motion, no curvature
        course = float(traj.get("_course0", 0.0))
        for k in range(len(t)):  # last moving sample at or before tau
            if t[k] > tau:
                break
            if np.hypot(traj["vx"][k], traj["vy"][k]) >= 0.1:
                course = float(np.arctan2(traj["vy"][k], traj["vx"][k]))
        return Reference(x, y, v, course, course, float(ax * np.cos(course)
                                                        + ay * np.sin(course)), 0.0)
    course = float(np.arctan2(vy, vx))
    kappa = float(path_curvature(vx, vy, ax, ay))
    # The slip angle of a steady arc of the CG path, sin(beta) = l_r kappa: exact for the
    # tracker's bicycle; the library's heading uses the quasi-static tan(delta) = L kappa
    # (dynamics.steering_for_curvature), whose ~0.01 rad inconsistency is the known strict
    # xfail tests/test_trajectories.py::test_library_kinematics_agree_with_bicycle_model.
    a = (vx * ax + vy * ay) / v
    beta = float(np.arcsin(np.clip(bicycle.l_r * kappa, -0.99, 0.99)))
    if max_steer is not None:
        b_max = float(np.arctan(bicycle.l_r / bicycle.wheelbase * np.tan(max_steer)))
        beta = float(np.clip(beta, -b_max, b_max))
    delta = float(np.arctan(bicycle.wheelbase / bicycle.l_r * np.tan(beta)))
    return Reference(x, y, v, course - beta, course, float(a), delta)


@dataclass
class PlanTracker:
    """Follow a plan with a kinematic bicycle (``bicycle``: the vehicle being driven,
    default the project's / highway-env's l_f = l_r = 2.5 m). Stateless between calls:
    callable at any rate."""

    bicycle: BicycleParams = field(default_factory=BicycleParams)
    config: TrackerConfig = field(default_factory=TrackerConfig)

    def reference(self, traj: dict, tau: float) -> Reference:
        return path_reference(traj, tau, self.bicycle, self.config.max_steer)

    def control(self, traj: dict, tau: float, x: float, y: float, speed: float,
                heading: float) -> tuple[float, float, Reference]:
        """(a, delta_f, reference) to apply now, ``tau`` s after the plan ``traj`` started,
        from the measured CG position, speed and yaw ``heading`` (same frame as ``traj``)."""
        require_finite("tracker measurement [x, y, speed, heading]", [x, y, speed, heading])
        c = self.config
        r = self.reference(traj, tau)
        dx, dy = x - r.x, y - r.y
        cc, sc = np.cos(r.course), np.sin(r.course)
        e_lat = -sc * dx + cc * dy
        v_fb = max(speed, c.v_min)
        psi_des = r.psi - np.clip(np.arctan(e_lat / (v_fb * c.T_lat)),
                                  -c.max_heading_correction, c.max_heading_correction)
        e_psi = float(np.angle(np.exp(1j * (heading - psi_des))))
        # Below v_min the steering feedback fades out with the speed: the yaw rate is
        # v / L * delta, so steering a crawling car buys no heading, and the slip angle of
        # a saturated wheel would show up as a sideways velocity in the next planning state.
        fade = min(1.0, max(speed, 0.0) / c.v_min)
        delta = r.delta - fade * self.bicycle.wheelbase * e_psi / (v_fb * c.T_psi)
        delta = float(np.clip(delta, -c.max_steer, c.max_steer))
        # Speed and along-track errors along the car's heading: a plan moving sideways at
        # a crawl (its course far from the heading) must not become forward acceleration
        # (measured in highway-env: +0.03..+0.29 m/s^2 from a 0.2 m/s sideways reference,
        # a creep into the end barrier). For a plan along the heading this is the path's
        # own speed and along-track error (cos of the slip angle ~ 1).
        ch, sh = np.cos(heading), np.sin(heading)
        v_ref = r.v * max(float(np.cos(r.course - heading)), 0.0)
        e_fwd = ch * dx + sh * dy
        a = r.a * max(float(np.cos(r.course - heading)), 0.0) - c.k_v * (speed - v_ref) \
            - c.k_x * e_fwd
        a = float(np.clip(a, *c.accel_range))
        if speed < 0.1:  # at rest: braking would mean reversing, which no plan asks for
            a = max(a, 0.0)
        return a, delta, r
