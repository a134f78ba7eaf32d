"""CommonRoad solution files and the drivability checker's independent checks.

The executed ego trajectory (the simulator's fine-grid poses ``[x, y, v, psi]`` in the
straightened road frame) is mapped back to scenario coordinates with the inverse of the
loader's :class:`~lfgc_opt.data.commonroad.RoadFrame` and written as a CommonRoad
``PlanningProblemSolution`` with the kinematic single-track model (KS).

Vehicle type. The project's bicycle (:class:`lfgc_opt.dynamics.BicycleParams`) has
l_f = l_r = 2.5 m (wheelbase 5 m) and a 5 x 2 m footprint; CommonRoad's passenger cars have
wheelbases of 2.39 (Ford Escort), 2.47 (VW Vanagon) and 2.58 m (BMW 320i). The closest is
the BMW 320i (vehicle type 2: wheelbase 2.58 m, 4.51 x 1.61 m, steering +-1.066 rad at
<= 0.4 rad/s). The KS steering angle of each state is the one that produces the executed
course rate, ``delta = atan(L * dchi/dt / v)`` with that wheelbase, and the KS heading is
the course minus the centre's slip angle (:func:`ks_trajectory`: the checker's KS state is
the rear axle, the written position the vehicle centre). The checks below use the
project's 5 x 2 m footprint for the ego (the footprint the project's own collision test
used), so both sides judge the same box.

Checks (:func:`check_trajectory`), all from ``commonroad-drivability-checker``:

- feasibility: ``feasibility_checker.trajectory_feasibility`` with ``VehicleDynamics.KS``
  (can the KS model with its input bounds drive from each state to the next?);
- collision: ``create_collision_checker`` on the scenario's obstacles (the recorded vehicle
  the ego replaces removed) against the ego's time-variant footprint;
- road compliance: the footprint inside the union of the lanelet polygons with its sliver
  holes closed (:data:`ROAD_SLIVER`; see :func:`check_trajectory`); the part of the
  footprint beyond the open ends of the cut map (:func:`map_cut_regions`) is not judged
  and its first step reported as ``beyond_map_step``. The checker's own
  ``create_road_boundary_obstacle`` (oriented rectangles on the union's contours) is run
  too and its first contact reported as ``dc_boundary_contact_step``; it does not cover
  the open ends of the map (a footprint past the downstream end of the mapped road).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

__all__ = [
    "EGO_VEHICLE_TYPE",
    "check_trajectory",
    "ks_trajectory",
    "map_cut_regions",
    "rear_axle_heading",
    "road_to_scenario",
    "smooth_boundary",
    "write_solution",
]

ROAD_SLIVER = 0.05  #: m, half width of the gaps between lanelets closed for road compliance
#: m, a lanelet without successor (predecessor) whose end (start) lies within this of the
#: map's farthest extent along its direction ends at the cut of the map, not at a road end
MAP_CUT_TOLERANCE = 5.0
#: name of commonroad's VehicleType closest to the project's bicycle (see module docstring)
EGO_VEHICLE_TYPE = "BMW_320i"


SMOOTH_HALF_WINDOW = 5.0  #: m, half width of the moving average of the exported boundary


def smooth_boundary(frame, half_window: float = SMOOTH_HALF_WINDOW):
    """A C2 version of the frame's lane-5/6 boundary ``b(X)`` for the export.

    The lanelet boundary is digitised about every metre with heading kinks of up to
    0.06 rad between segments; a trajectory that is smooth in the straightened frame maps
    through the piecewise-linear ``b(X)`` to one with those kinks, which no vehicle model
    drives. The export therefore maps through a moving average of ``b`` over
    ``+-half_window`` (1 m grid, linear extrapolation at the ends) interpolated by a cubic
    spline. Returns ``(b, b_prime, max_deviation)`` with the largest distance [m] between
    the smoothed and the loader's boundary.
    """
    from scipy.interpolate import CubicSpline

    bx, by = np.asarray(frame.b_x, float), np.asarray(frame.b_y, float)
    g = np.arange(bx[0], bx[-1] + 1e-9, 1.0)
    if len(g) < 4:
        return (lambda X: frame.boundary(X)), (lambda X: frame.boundary_slope(X)), 0.0
    raw = np.interp(g, bx, by)
    k = max(1, int(round(half_window)))
    k = min(k, len(g) - 2)
    pad = np.r_[raw[0] - (raw[1] - raw[0]) * np.arange(k, 0, -1), raw,
                raw[-1] + (raw[-1] - raw[-2]) * np.arange(1, k + 1)]
    sm = np.convolve(pad, np.ones(2 * k + 1) / (2 * k + 1), mode="valid")
    spline = CubicSpline(g, sm)
    return spline, spline.derivative(), float(np.abs(sm - raw).max())


def road_to_scenario(frame, x, y, psi, smooth: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """Inverse of :meth:`RoadFrame.to_road` / :meth:`RoadFrame.heading`: road-frame
    ``x, y, psi`` -> scenario positions ``(n, 2)`` and orientations ``(n,)``.

    ``smooth=False``: the exact inverse of the loader's frame (piecewise-linear boundary;
    the heading uses its +-10 m slope, like the loader). ``smooth=True`` (the export):
    through :func:`smooth_boundary`, position and heading from the same C2 curve, so the
    heading is the direction of motion.
    """
    x, y, psi = (np.atleast_1d(np.asarray(a, dtype=float)) for a in (x, y, psi))
    X = x + frame.x0
    if smooth:
        b, db, _ = smooth_boundary(frame)
        Xc = np.clip(X, frame.b_x[0], frame.b_x[-1])
        # beyond the mapped boundary: continue along the end tangent
        bX = b(Xc) + db(Xc) * (X - Xc)
        slope = db(Xc)
    else:
        bX, slope = frame.boundary(X), frame.boundary_slope(X)
    Y = y - frame.y_offset + bX
    c, s = math.cos(frame.theta), math.sin(frame.theta)
    pos = np.column_stack([X * c - Y * s, X * s + Y * c]) + np.asarray(frame.origin)
    if smooth:  # direction of motion: dY/dX = tan(psi) + b'(X)
        ori = frame.theta + np.arctan2(np.sin(psi) + np.cos(psi) * slope, np.cos(psi))
    else:
        ori = psi + frame.theta + np.arctan(slope)
    return pos, np.arctan2(np.sin(ori), np.cos(ori))


def _vehicle_params():
    from commonroad.common.solution import VehicleType, vehicle_parameters

    vt = getattr(VehicleType, EGO_VEHICLE_TYPE)
    return vt, vehicle_parameters[vt]


def rear_axle_heading(t: np.ndarray, pos: np.ndarray, psi0: float, b: float,
                      substeps: int = 10) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """KS heading of a car whose point ``b`` ahead of the rear axle follows ``pos(t)``.

    The kinematic single track's rear axle does not slip: it moves along the heading psi.
    With the written point p = rear + b (cos psi, sin psi) that is
    ``psi' = (p' x e(psi)) / b = |p'| sin(chi - psi) / b`` (chi the course of p): the rear
    axle trails p like a trailer on a hitch of length b. This ODE is integrated (RK4,
    ``substeps`` per sample) along a cubic spline through the samples ``pos`` from
    ``psi0``. Returns ``(psi, psi_dot, v_rear)`` at the sample times, ``v_rear = p' . e(psi)``.
    The steady-state formula (slip angle atan(b tan(delta) / L) from the course rate) is
    exact only at constant curvature; in a lane change it leaves the written states
    inconsistent with the model by up to a few cm per 0.1 s, which the feasibility check
    (2 cm, 0.03 rad per step) rejects (docs/commonroad.md).
    """
    from scipy.interpolate import CubicSpline

    t = np.asarray(t, dtype=float)
    pos = np.asarray(pos, dtype=float)
    if len(t) < 3:
        d = np.gradient(pos, t, axis=0) if len(t) > 1 else np.zeros_like(pos)
        psi = np.full(len(t), float(psi0))
        e = np.column_stack([np.cos(psi), np.sin(psi)])
        return psi, np.zeros(len(t)), np.sum(d * e, axis=1)
    dp = CubicSpline(t, pos, axis=0).derivative()

    def rhs(tt, psi):
        d = dp(tt)
        return (d[1] * math.cos(psi) - d[0] * math.sin(psi)) / b

    psi = np.empty(len(t))
    psi[0] = float(psi0)
    for k in range(len(t) - 1):
        h = (t[k + 1] - t[k]) / substeps
        y, tt = psi[k], t[k]
        for _ in range(substeps):
            k1 = rhs(tt, y)
            k2 = rhs(tt + 0.5 * h, y + 0.5 * h * k1)
            k3 = rhs(tt + 0.5 * h, y + 0.5 * h * k2)
            k4 = rhs(tt + h, y + h * k3)
            y, tt = y + h * (k1 + 2 * k2 + 2 * k3 + k4) / 6.0, tt + h
        psi[k + 1] = y
    d = dp(t)
    e = np.column_stack([np.cos(psi), np.sin(psi)])
    psi_dot = (d[:, 1] * e[:, 0] - d[:, 0] * e[:, 1]) / b
    return psi, psi_dot, np.sum(d * e, axis=1)


def ks_trajectory(frame, ego: np.ndarray, time_step0: int, dt: float):
    """commonroad ``Trajectory`` of ``KSState`` from the executed poses ``ego`` (T, 4)
    ``[x, y, v, psi]`` (road frame, one row per ``dt``) starting at ``time_step0``.

    The written position is the vehicle centre (the checker puts the KS rear axle b behind
    it along the heading). The heading is not the project's course but the rear-axle
    heading that keeps the rear axle from slipping (:func:`rear_axle_heading`); the speed
    is the rear axle's and the steering angle the one that turns that heading at its
    rate, ``delta = atan(L psi' / v_rear)``. So the written states are consistent with
    the KS model; what is left for the checker to reject is a motion outside its input
    bounds (steering rate 0.4 rad/s, acceleration).
    """
    from commonroad.scenario.state import KSState
    from commonroad.scenario.trajectory import Trajectory

    _, p = _vehicle_params()
    L, b = float(p.a + p.b), float(p.b)
    pos, course = road_to_scenario(frame, ego[:, 0], ego[:, 1], ego[:, 3])
    v_c = np.asarray(ego[:, 2], dtype=float)
    # initial heading: the steady-state slip angle of the initial course rate
    rate = np.gradient(np.unwrap(course), dt) if len(course) > 1 else np.zeros(1)
    d0 = math.atan(L * rate[0] / v_c[0]) if v_c[0] > 0.1 else 0.0
    psi0 = float(course[0] - math.atan(b * math.tan(d0) / L))
    t = np.arange(len(v_c)) * dt
    psi, psi_dot, v = rear_axle_heading(t, pos, psi0, b)
    delta = np.where(v > 0.1, np.arctan(L * psi_dot / np.maximum(v, 0.1)), 0.0)
    delta = np.clip(delta, p.steering.min, p.steering.max)
    ori = np.arctan2(np.sin(psi), np.cos(psi))
    states = [KSState(position=pos[k], steering_angle=float(delta[k]), velocity=float(v[k]),
                      orientation=float(ori[k]), time_step=int(time_step0 + k))
              for k in range(len(v))]
    return Trajectory(initial_time_step=int(time_step0), state_list=states)


def write_solution(path, scenario_id, planning_problem_id: int, trajectory,
                   cost_function: str = "SA1") -> Path:
    """Write a CommonRoad solution file (commonroad-io's ``CommonRoadSolutionWriter``,
    KS model, :data:`EGO_VEHICLE_TYPE`)."""
    from commonroad.common.solution import (
        CommonRoadSolutionWriter,
        CostFunction,
        PlanningProblemSolution,
        Solution,
        VehicleModel,
    )

    vt, _ = _vehicle_params()
    pps = PlanningProblemSolution(planning_problem_id=int(planning_problem_id),
                                  vehicle_model=VehicleModel.KS, vehicle_type=vt,
                                  cost_function=getattr(CostFunction, cost_function),
                                  trajectory=trajectory)
    sol = Solution(scenario_id, [pps])
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    CommonRoadSolutionWriter(sol).write_to_file(output_path=str(path.parent),
                                                filename=path.name, overwrite=True)
    return path


def _ego_prediction(trajectory, length: float, width: float):
    from commonroad.geometry.shape import Rectangle
    from commonroad.prediction.prediction import TrajectoryPrediction

    return TrajectoryPrediction(trajectory, Rectangle(length, width))


def map_cut_regions(lanelet_network, tolerance: float = MAP_CUT_TOLERANCE,
                    reach: float = 1000.0):
    """The area beyond the open ends of a cut-out map (a shapely geometry, maybe empty).

    A scenario cut from a longer recording ends all its lanes at one line: a lanelet
    without successor whose end lies within ``tolerance`` of the farthest point of the
    map along its end direction is such an open end (the real road goes on), and so is a
    lanelet without predecessor at the upstream cut. For each, the end edge is extruded
    ``reach`` metres along the lanelet's end (start) direction. A lanelet that ends
    inside the map (a lane drop) is not an open end.
    """
    import shapely

    lls = list(lanelet_network.lanelets)
    allv = np.vstack([np.asarray(ll.polygon.vertices) for ll in lls])
    cuts: dict[bool, list] = {True: [], False: []}  # downstream / upstream open ends
    for ll in lls:
        c = np.asarray(ll.center_vertices, dtype=float)
        if len(c) < 2:
            continue
        for at_end, linked in ((True, ll.successor), (False, ll.predecessor)):
            if linked:
                continue
            i, j = (-1, -2) if at_end else (0, 1)
            d = c[i] - c[j]
            n = float(np.hypot(*d))
            if n < 1e-9:
                continue
            d = d / n
            if float(np.max(allv @ d)) - float(c[i] @ d) > tolerance:
                continue  # the lane ends inside the map
            cuts[at_end].append((np.asarray(ll.right_vertices[i], dtype=float),
                                 np.asarray(ll.left_vertices[i], dtype=float), d))
    parts = []
    for ends in cuts.values():
        if not ends:
            continue
        # one direction per cut: neighbouring strips share their edge points, so strips
        # extruded in the same direction tile the area beyond the cut without wedges
        dm = np.sum([d for _, _, d in ends], axis=0)
        dm = dm / float(np.hypot(*dm))
        parts += [shapely.Polygon([a, b, b + reach * dm, a + reach * dm]).buffer(0)
                  for a, b, _ in ends]
    # 1 mm overlap with the map: the closed lanelet union's edge at the cut and the strips'
    # shared edge differ by ~1e-5 m, which would leave a sliver of footprint "off road"
    return shapely.union_all(parts).buffer(1e-3) if parts else shapely.GeometryCollection()


def check_trajectory(scenario, trajectory, ego_length: float, ego_width: float, dt: float,
                     exclude_obstacles=(), feasibility: bool = True) -> dict:
    """The drivability checker's verdicts on an executed ego trajectory.

    Returns ``{'feasible', 'infeasible_step', 'collision_free', 'collision_step',
    'collided_with', 'road_compliant', 'off_road_step', 'beyond_map_step',
    'dc_boundary_contact_step', 'road_sliver_holes'}`` (steps are CommonRoad time steps;
    ``None`` when the check passed; ``beyond_map_step``: first step with part of the
    footprint past an open end of the cut map, where it is not judged).
    ``exclude_obstacles``: obstacle ids left out of the collision check (the recorded
    vehicle the ego replaces).
    """
    from commonroad.geometry.shape import Rectangle
    from commonroad_dc.boundary.boundary import create_road_boundary_obstacle
    from commonroad_dc.collision.collision_detection.pycrcc_collision_dispatch import (
        create_collision_checker,
        create_collision_object,
    )

    out: dict = {}
    # feasibility (KS model, vehicle type's input bounds)
    if feasibility:
        import commonroad_dc.feasibility.feasibility_checker as fc
        from commonroad_dc.feasibility.vehicle_dynamics import VehicleDynamics

        vt, _ = _vehicle_params()
        ok, inputs = fc.trajectory_feasibility(trajectory, VehicleDynamics.KS(vt), dt)
        out["feasible"] = bool(ok)
        n_ok = len(inputs.state_list) - (0 if ok else 1)
        out["infeasible_step"] = None if ok else int(trajectory.initial_time_step + n_ok)
    else:
        out["feasible"], out["infeasible_step"] = None, None

    # collision against every obstacle
    exclude = {int(i) for i in exclude_obstacles}
    ego_co = create_collision_object(_ego_prediction(trajectory, ego_length, ego_width))
    t0 = trajectory.initial_time_step
    steps = [s.time_step for s in trajectory.state_list]
    hits: dict[int, int] = {}
    for ob in (*scenario.dynamic_obstacles, *scenario.static_obstacles):
        if int(ob.obstacle_id) in exclude:
            continue
        ob_co = create_collision_object(ob)
        if not ego_co.collide(ob_co):
            continue
        for ts in steps:
            e_at = ego_co.obstacle_at_time(ts)
            o_at = ob_co.obstacle_at_time(ts) if hasattr(ob_co, "obstacle_at_time") else ob_co
            if e_at is not None and o_at is not None and e_at.collide(o_at):
                hits[int(ob.obstacle_id)] = int(ts)
                break
        else:
            hits[int(ob.obstacle_id)] = int(t0)
    out["collision_free"] = not hits
    out["collision_step"] = min(hits.values()) if hits else None
    out["collided_with"] = sorted(hits, key=lambda k: (hits[k], k))

    # road compliance. The union of the lanelet polygons has sliver holes between
    # neighbouring lanelets whose shared boundaries do not coincide exactly (164 in
    # US101-22, a few mm wide): a footprint corner on the lane marking can lie in one and
    # outside every lanelet (22:679 with refined-ipopt, step 34: 5 mm outside lanelet 20).
    # The verdict is therefore the footprint inside the lanelet union closed by
    # ROAD_SLIVER (holes narrower than 2 ROAD_SLIVER removed, the outer edge kept). The
    # drivability checker's own boundary (oriented rectangles along the lanelet union's
    # contours) is checked too and its first contact kept as dc_boundary_contact_step;
    # it does not cover the open ends of the map.
    import shapely

    union = shapely.union_all([shapely.Polygon(ll.polygon.vertices)
                               for ll in scenario.lanelet_network.lanelets])
    road = union.buffer(ROAD_SLIVER, join_style=2).buffer(-ROAD_SLIVER, join_style=2)
    road = road.buffer(1e-6)
    # Past the open ends of the cut map there is no map to judge against: the part of the
    # footprint beyond the cut is not judged (reported as beyond_map_step). Without this
    # every ego that merged before the end of a short cut counted as leaving the road
    # (12:284, 18:352, 20:441: in lane 5, front past the cut, where the recording ends).
    beyond = map_cut_regions(scenario.lanelet_network)
    beyond_step = None
    _, boundary = create_road_boundary_obstacle(scenario, method="obb_rectangles")
    off = dc_contact = None
    for s in trajectory.state_list:
        c, sn = math.cos(s.orientation), math.sin(s.orientation)
        corners = [np.asarray(s.position) + [0.5 * ego_length * a * c - 0.5 * ego_width * b * sn,
                                              0.5 * ego_length * a * sn + 0.5 * ego_width * b * c]
                   for a, b in ((1, 1), (1, -1), (-1, -1), (-1, 1))]
        fp = shapely.Polygon(corners)
        if not beyond.is_empty and fp.intersects(beyond):
            if beyond_step is None and fp.intersection(beyond).area > 1e-6:
                beyond_step = int(s.time_step)
            fp = fp.difference(beyond)
        if off is None and not fp.is_empty and not road.contains(fp):
            off = int(s.time_step)
        if dc_contact is None:
            rect = Rectangle(ego_length, ego_width, center=np.asarray(s.position),
                             orientation=float(s.orientation))
            if create_collision_object(rect).collide(boundary):
                dc_contact = int(s.time_step)
        if off is not None and dc_contact is not None and beyond_step is not None:
            break
    out["dc_boundary_contact_step"] = dc_contact
    out["road_sliver_holes"] = int(sum(len(g.interiors) for g in getattr(union, "geoms",
                                                                          [union])))
    out["road_compliant"] = off is None
    out["off_road_step"] = off
    out["beyond_map_step"] = beyond_step
    _ = create_collision_checker  # imported to fail early when pycrcc is missing
    return out
