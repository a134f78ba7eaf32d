"""highway-env integration: the LFGC as the merging vehicle of merge-v0 (issue 12, item 6).

Optional extra: ``pip install "lfgc-opt[highway]"`` (highway-env 1.12.x). Everything the
LFGC needs goes through the public measured-state interface
(:class:`lfgc_opt.interface.MergeController`); this module only maps the road and
measures the vehicles.

merge-v0's road (highway-env frame: x along the road, **y pointing right**, 4 m lanes):

- highway lanes 0 (y = 0) and 1 (y = 4), cut into segments a-b [0, 230], b-c [230, 310]
  and c-d [310, 460] m;
- the on-ramp: straight (y = 14.5) up to x = 150, a sine curve joining the merge lane at
  x = 230, the merge lane (y = 8) from 230 to 310 m with a striped marker to lane 1 --
  leaving the ramp is allowed only there -- and an :class:`Obstacle` (2 m long) centred at
  x = 310 m: the lane end barrier.

Mapped onto :class:`~lfgc_opt.road.MergeRoad`: the merge lane is lane 0 and highway lane 1
the target lane (``RoadFrame(y0=8, y_sign=-1)``), ``merge_start_x = 230``,
``accel_lane_end = 309`` (the obstacle's rear). The curved ramp is straightened for the
ego: before x = 230 its lateral offset and heading are measured relative to the ramp's
centre line (the sine section's longitudinal coordinate is x itself), and the ramp's
curvature is added to the steering as feed-forward. On the straightened ramp the ego is
>= 4 m right of the target lane, as on the real one.

Lane width: the shipped policy networks were trained for 3.7 m lanes
(``docs/policies.md``). Unless they accept the 4 m road, the controller plans on a 3.7 m
road with the lateral coordinates scaled by 3.7 / 4 (``RoadFrame.lateral_scale``; the
plan is scaled back before tracking; vehicle widths are not scaled, which makes the
lateral clearances conservative) and says so with a warning; ``policy="exact"`` plans on
the true 4 m road with the exact game (~0.3-0.9 s per re-plan instead of ~5 ms).

Facts of highway-env 1.12 handled here: ``MergeEnv._reward`` fails with
``ContinuousAction``, so the road is stepped directly (``road.act(); road.step(dt)``);
lanes keep ``speed_limit = 20`` m/s unless set (IDM target speeds are clipped to it), so
every lane gets ``SPEED_LIMIT``; IDM vehicles see no leader across a segment boundary
unless ``neighbour_vehicles_connected_lanes`` is set, which it is.

Outcomes are judged from highway-env's physics only (its ``crashed`` flags, the lanes, the
positions), never from the planner's bookkeeping: ``success`` (the ego reaches x = 370 m,
merge-v0's end, in a highway lane without a crash), ``collision`` (the ego's ``crashed``
flag; ``collided_with`` names the vehicles or ``"barrier"``), ``road_departure`` (the
ego's centre off every lane), ``fail_to_merge`` (time limit, still on the ramp).
"""

from __future__ import annotations

import math
import time
import warnings
from dataclasses import dataclass, field

import numpy as np

from ..config import LFGCConfig
from ..controller import SampledLFGC
from ..interface import (
    EgoMeasurement,
    MergeController,
    ReplanRule,
    RoadFrame,
    VehicleMeasurement,
)
from ..policies import Policy
from ..road import MergeRoad
from ..tracker import PlanTracker
from ..validation import LFGCInputError

try:  # the optional extra
    import highway_env  # noqa: F401
    from highway_env.envs.merge_env import MergeEnv
    from highway_env.vehicle.behavior import IDMVehicle
    from highway_env.vehicle.kinematics import Vehicle
    from highway_env.vehicle.objects import Obstacle

    HIGHWAY_ENV_AVAILABLE = True
except ImportError:  # pragma: no cover - exercised where the extra is not installed
    HIGHWAY_ENV_AVAILABLE = False

#: merge-v0 geometry (highway-env frame).
LANE_WIDTH = 4.0
MERGE_LANE_Y = 8.0  # centre of the merge lane ("b", "c", 2)
TARGET_LANE_Y = 4.0  # highway lane 1
MERGE_START_X = 230.0
OBSTACLE_X = 310.0
RAMP_SINE_START_X = 150.0
END_X = 370.0  # merge-v0 terminates past this x
SPEED_LIMIT = 30.0  # m/s given to every lane (default 20)
ROAD_LENGTH = 460.0
CONTROLLERS = ("lfgc", "idm")


def _require():
    if not HIGHWAY_ENV_AVAILABLE:
        raise LFGCInputError(
            'highway-env is not installed: pip install "lfgc-opt[highway]" '
            '(highway-env>=1.12,<1.13)')


@dataclass(frozen=True)
class EpisodeSpec:
    """One seeded merge-v0 episode: traffic ``density`` [veh/km/lane] on both highway
    lanes over [0, 460] m (exponential gaps above ``min_spacing``, speeds uniform in
    ``speed_range`` = their IDM target speeds) fed by an :class:`Inflow`, the merging
    vehicle starting on the ramp at ``ego_x`` with ``ego_speed`` (merge-v0's own merging
    vehicle: 110 m, 20 m/s); at most ``duration`` s of simulation at ``dt``."""

    seed: int
    density: float = 20.0
    speed_range: tuple[float, float] = (22.0, 28.0)
    min_spacing: float = 15.0
    ego_x: float = 110.0
    ego_speed: float = 20.0
    duration: float = 30.0
    dt: float = 0.1

    def __post_init__(self):
        if not (np.isfinite(self.density) and self.density > 0):
            raise LFGCInputError(f"EpisodeSpec.density must be > 0 veh/km/lane, got "
                                 f"{self.density!r}")
        if not 0 <= self.ego_x < MERGE_START_X:
            raise LFGCInputError(f"EpisodeSpec.ego_x must lie on the ramp [0, {MERGE_START_X})"
                                 f", got {self.ego_x!r}")


@dataclass
class EpisodeOutcome:
    """What happened, from highway-env's physics."""

    seed: int
    density: float
    controller: str
    outcome: str  # success | fail_to_merge | collision | road_departure
    time: float  # s simulated
    merge_x: float | None  # x where the ego's centre entered the target lane
    collided_with: list = field(default_factory=list)
    min_gap: float = float("inf")  # m, bumper gap to any vehicle in the ego's lane
    step_times: list = field(default_factory=list)  # s, wall time of each control call
    replan_times: list = field(default_factory=list)  # s, wall time of the re-planning calls
    traffic_crashes: int = 0  # traffic vehicles crashed without the ego (on the road)
    n_vehicles: int = 0
    left_ramp_early: bool = False  # the ego's body crossed the marker before x = 230 m
    ego_final: tuple | None = None  # (x, y, v) of the ego when the episode ended

    def row(self) -> dict:
        st = np.asarray(self.step_times)
        rp = np.asarray(self.replan_times)
        return {
            "seed": self.seed, "density": self.density, "controller": self.controller,
            "outcome": self.outcome, "time": round(self.time, 2),
            "merge_x": None if self.merge_x is None else round(self.merge_x, 2),
            "collided_with": self.collided_with,
            "min_gap": None if not np.isfinite(self.min_gap) else round(self.min_gap, 3),
            "step_ms_median": float(np.median(st) * 1e3) if len(st) else None,
            "step_ms_p90": float(np.percentile(st, 90) * 1e3) if len(st) else None,
            "replan_ms_median": float(np.median(rp) * 1e3) if len(rp) else None,
            "replan_ms_p90": float(np.percentile(rp, 90) * 1e3) if len(rp) else None,
            "traffic_crashes": self.traffic_crashes, "n_vehicles": self.n_vehicles,
            "left_ramp_early": self.left_ramp_early,
            "ego_final": None if self.ego_final is None else [round(v, 2) for v in self.ego_final],
        }


# ------------------------------------------------------------------------ the road
def make_road(spec: EpisodeSpec):
    """merge-v0's road with ``spec``'s traffic (IDM/MOBIL vehicles) and no ego yet.
    Returns ``(env, road, traffic, inflow)``; the environment is only used to build the
    road, ``inflow.step()`` feeds new vehicles in at x = 0."""
    _require()
    env = MergeEnv(config={
        "simulation_frequency": int(round(1 / spec.dt)),
        "policy_frequency": int(round(1 / spec.dt)),
        "neighbour_vehicles_connected_lanes": True,
        "other_vehicles_type": "highway_env.vehicle.behavior.IDMVehicle",
    })
    env.reset(seed=int(spec.seed))
    road = env.road
    for lanes in road.network.graph.values():
        for lane_list in lanes.values():
            for lane in lane_list:
                lane.speed_limit = SPEED_LIMIT
    road.vehicles.clear()
    inflow = Inflow(spec, road)
    return env, road, inflow.traffic, inflow


class Inflow:
    """Seeded traffic of ``spec.density`` veh/km/lane on both highway lanes: vehicles
    placed over [0, 460] m at the start (gaps ``min_spacing`` + exponential), and new ones
    entering at x = 0 whenever the last one of their lane is a freshly drawn gap downstream
    (the stream keeps its density while the road empties downstream). Speeds uniform in
    ``spec.speed_range`` (also their IDM target speeds; an entering vehicle is not faster
    than the one it follows)."""

    def __init__(self, spec: EpisodeSpec, road):
        self.spec, self.road = spec, road
        self.rng = np.random.default_rng([int(spec.seed), 20241214])
        self.traffic: list = []
        self.n_spawned = 0
        self.ids: dict = {}
        self.last: dict = {}
        self.gap: dict = {}
        for y in (0.0, TARGET_LANE_Y):
            x = self._gap() * self.rng.uniform()
            xs = []
            while x < ROAD_LENGTH - 10.0:
                xs.append(x)
                x += self._gap()
            for x in reversed(xs):  # front first: entering speeds below the leader's
                self._spawn(x, y)
            self.gap[y] = self._gap()

    def _gap(self) -> float:
        mean = 1000.0 / self.spec.density
        return self.spec.min_spacing + self.rng.exponential(max(mean - self.spec.min_spacing, 1.0))

    def _spawn(self, x: float, y: float):
        v = self.rng.uniform(*self.spec.speed_range)
        lead = self.last.get(y)
        if lead is not None:
            v = min(v, max(float(lead.speed), 0.0) + 1.0)
        veh = IDMVehicle(self.road, np.array([x, y]), heading=0.0, speed=v, target_speed=v)
        self.road.vehicles.append(veh)
        self.traffic.append(veh)
        self.last[y] = veh
        self.n_spawned += 1
        self.ids[id(veh)] = self.n_spawned  # stable ids in order of appearance

    def step(self) -> None:
        for y in (0.0, TARGET_LANE_Y):
            lead = self.last.get(y)
            if lead is None or lead.position[0] - 0.0 >= self.gap[y]:
                self._spawn(0.0, y)
                self.gap[y] = self._gap()


def ramp_lane(road, x: float):
    """The ramp lane under x (before the merge section)."""
    if x < RAMP_SINE_START_X:
        return road.network.get_lane(("j", "k", 0))
    return road.network.get_lane(("k", "b", 0))


def straighten(road, x: float, y: float, heading: float):
    """Ego pose in the straightened frame: on the ramp (x < 230) relative to the ramp's
    centre line placed at the merge lane's y; identity elsewhere. Returns
    ``(y, heading, ramp_curvature)`` (curvature 0 off the ramp)."""
    if x >= MERGE_START_X:
        return y, heading, 0.0
    lane = ramp_lane(road, x)
    s, r = lane.local_coordinates(np.array([x, y]))
    h0 = lane.heading_at(s)
    kappa = (lane.heading_at(s + 0.5) - lane.heading_at(s - 0.5)) / 1.0
    return MERGE_LANE_Y + r, heading - h0, float(kappa)


# ------------------------------------------------------------------- the controller
PREDICTIONS = ("game", "no-accel")


class NoAccelerationPolicy(Policy):
    """Diagnostic predictor (off by default): ``base``'s role-conditioned first
    accelerations capped at 0 -- an interacting driver is predicted to keep its speed or
    brake, never to accelerate.

    Why it exists: the game (and the networks trained on it) model a highway driver that
    wants the speed limit (r4 of eq. (3) `eq:reward`), so in a slow stream both roles predict it
    accelerating (~+2 m/s^2 at 18 m/s), while highway-env's IDM drivers follow their own
    leaders at that speed (the pair game does not see them). docs/integration.md measures
    what this does to the merge; it is not the paper's predictor."""

    name = "no-accel"

    def __init__(self, base: Policy):
        super().__init__(base.cfg, base.road)
        self.base = base
        self.uses_ego_ax = base.uses_ego_ax

    def choose(self, pair_states, role):
        return self.base.choose(pair_states, role)

    def first_control(self, pair_states, role):
        return np.minimum(self.base.first_control(pair_states, role), 0.0)

    def first_controls(self, leader_pairs, follower_pairs):
        a_l, a_f = self.base.first_controls(leader_pairs, follower_pairs)
        return np.minimum(a_l, 0.0), np.minimum(a_f, 0.0)


def make_controller(policy: str = "auto", cfg: LFGCConfig | None = None,
                    replan: ReplanRule | None = None,
                    prediction: str = "game") -> MergeController:
    """The LFGC for merge-v0 behind the measured-state interface (see the module doc for
    the lane-width choice). ``policy``: 'auto' (learned networks, lateral scaling if they
    need it), 'exact' (exact game on the true 4 m road). ``prediction``: 'game' (the
    paper's role-conditioned predictions) or 'no-accel' (the diagnostic
    :class:`NoAccelerationPolicy` around them)."""
    from ..refine.variants import default_policy

    if prediction not in PREDICTIONS:
        raise LFGCInputError(f"unknown prediction {prediction!r}; expected one of {PREDICTIONS}")

    cfg = cfg or LFGCConfig()
    true_road = MergeRoad(lane_width=LANE_WIDTH, n_main_lanes=2,
                          accel_lane_end=OBSTACLE_X - 1.0, merge_start_x=MERGE_START_X)
    if policy == "exact":
        road, scale = true_road, 1.0
        pol, _ = default_policy(cfg, road, "exact")
    elif policy == "auto":
        try:
            pol, _ = default_policy(cfg, true_road, "learned")
            road, scale = true_road, 1.0
        except Exception as exc:  # noqa: BLE001 -- the networks refuse the 4 m road
            from ..learning.learned import LearnedPolicy

            if "lane_width" not in str(exc):
                # Another mismatch (e.g. reward weights, geometry): scaling the lanes
                # would not help; say what it is instead of failing again on 3.7 m.
                raise

            road = MergeRoad(lane_width=3.7, n_main_lanes=2, accel_lane_end=OBSTACLE_X - 1.0,
                             merge_start_x=MERGE_START_X)
            scale = 3.7 / LANE_WIDTH
            pol = LearnedPolicy.from_package(cfg, road)
            warnings.warn(
                f"the learned networks do not accept merge-v0's {LANE_WIDTH:g} m lanes "
                f"({str(exc).splitlines()[0][:160]}); planning on 3.7 m lanes with the "
                f"lateral coordinates scaled by 3.7/{LANE_WIDTH:g} (policy='exact' plans on "
                f"the true road, ~100x slower)", stacklevel=2)
    else:
        raise LFGCInputError(f"unknown policy {policy!r}; expected 'auto' or 'exact'")
    if prediction == "no-accel":
        pol = NoAccelerationPolicy(pol)
    frame = RoadFrame(x0=0.0, y0=MERGE_LANE_Y, y_sign=-1, lateral_scale=scale)
    # highway-env's kinematic bicycle: l_f = l_r = LENGTH / 2 = 2.5 m (BicycleParams()).
    tracker = PlanTracker(cfg.library.bicycle)
    return MergeController(SampledLFGC(cfg, road, pol), frame=frame, tracker=tracker,
                           replan=replan)


# -------------------------------------------------------------------------- episodes
def run_episode(spec: EpisodeSpec, controller: str = "lfgc",
                merge_controller: MergeController | None = None) -> EpisodeOutcome:
    """One merge-v0 episode with the merging vehicle driven by the LFGC (``"lfgc"``) or by
    highway-env's own IDM/MOBIL logic (``"idm"``, the baseline) on the same seeded
    traffic."""
    _require()
    if controller not in CONTROLLERS:
        raise LFGCInputError(f"unknown controller {controller!r}; expected one of {CONTROLLERS}")
    env, road, traffic, inflow = make_road(spec)
    start_lane = ramp_lane(road, spec.ego_x)
    pos = start_lane.position(spec.ego_x, 0.0)
    heading = start_lane.heading_at(spec.ego_x)
    if controller == "idm":
        ego = IDMVehicle(road, pos, heading=heading, speed=spec.ego_speed,
                         target_speed=SPEED_LIMIT)
        mc = None
    else:
        ego = Vehicle(road, pos, heading=heading, speed=spec.ego_speed)
        ego.action = {"acceleration": 0.0, "steering": 0.0}
        mc = merge_controller or make_controller()
        mc.reset()
    road.vehicles.append(ego)
    ids = inflow.ids
    obstacles = [o for o in road.objects if isinstance(o, Obstacle)]
    out = EpisodeOutcome(seed=spec.seed, density=spec.density, controller=controller,
                         outcome="fail_to_merge", time=0.0, merge_x=None,
                         n_vehicles=0)
    L = 2 * ego.LENGTH / 2  # highway-env's wheelbase (l_f = l_r = LENGTH / 2)
    n_steps = int(round(spec.duration / spec.dt))
    crashed_before = set()
    for step in range(n_steps):
        t = step * spec.dt
        if mc is not None:
            x, y = float(ego.position[0]), float(ego.position[1])
            ys, hs, kappa = straighten(road, x, y, float(ego.heading))
            others = [VehicleMeasurement(ids[id(v)], float(v.position[0]), float(v.position[1]),
                                         max(float(v.speed), 0.0), float(v.heading),
                                         v.LENGTH, v.WIDTH) for v in traffic]
            t0 = time.perf_counter()
            cmd = mc.step(t, EgoMeasurement(x, ys, max(float(ego.speed), 0.0), hs), others)
            wall = time.perf_counter() - t0
            out.step_times.append(wall)
            if cmd.replanned:
                out.replan_times.append(wall)
            # highway-env integrates v += a dt without stopping at 0 (it would reverse).
            a = max(cmd.a, -float(ego.speed) / spec.dt)
            ego.action = {"acceleration": a, "steering": cmd.delta + math.atan(L * kappa)}
        road.act()
        road.step(spec.dt)
        inflow.step()
        out.time = t + spec.dt
        # Traffic past the road's end leaves the simulation (highway-env keeps driving it on
        # the extended last lane, where it eventually piles up).
        for v in [v for v in traffic if v.position[0] > ROAD_LENGTH]:
            traffic.remove(v)
            road.vehicles.remove(v)
        # ---- physics-based judgement
        x, y = float(ego.position[0]), float(ego.position[1])
        marker_y = MERGE_LANE_Y - 0.5 * LANE_WIDTH  # y = 6 m: lane 1 | merge lane
        if x - 0.5 * ego.LENGTH < MERGE_START_X and y - 0.5 * ego.WIDTH < marker_y:
            out.left_ramp_early = True
        if out.merge_x is None and x >= MERGE_START_X and y <= TARGET_LANE_Y + 0.5 * LANE_WIDTH:
            out.merge_x = x
        same_lane = [v for v in traffic if abs(v.position[1] - y) < 0.5 * (v.WIDTH + ego.WIDTH)]
        for v in same_lane:
            gap = abs(v.position[0] - x) - 0.5 * (v.LENGTH + ego.LENGTH)
            out.min_gap = min(out.min_gap, float(gap))
        newly = {id(v) for v in traffic if v.crashed} - crashed_before
        if ego.crashed:
            out.outcome = "collision"
            # highway-env marks both vehicles of a crash, but when the ego is about to
            # hit the obstacle within dt it only pushes the ego back (``impact``) and
            # marks the ego alone: the barrier is then recognised by the ego touching
            # its lane within 1 m of it.
            out.collided_with = [ids.get(k, 0) for k in sorted(newly, key=ids.get)]
            for o in obstacles:
                near = (abs(y - o.position[1]) < 0.5 * (ego.WIDTH + o.WIDTH)
                        and x + 0.5 * ego.LENGTH >= o.position[0] - 0.5 * o.LENGTH - 1.0)
                if o.crashed or (near and not newly):
                    out.collided_with.append("barrier")
            out.ego_final = (x, y, float(ego.speed))
            break
        crashed_before |= newly
        if not ego.on_road:
            out.outcome = "road_departure"
            break
        if x >= END_X:
            in_highway = ego.lane_index is not None and ego.lane_index[0] in ("b", "c") \
                and ego.lane_index[2] in (0, 1)
            out.outcome = "success" if in_highway else "road_departure"
            break
    if out.ego_final is None:
        out.ego_final = (float(ego.position[0]), float(ego.position[1]), float(ego.speed))
    out.traffic_crashes = len(crashed_before)
    out.n_vehicles = inflow.n_spawned
    env.close()
    return out
