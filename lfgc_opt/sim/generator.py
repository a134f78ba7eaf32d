"""Randomised forced-merge scenarios for campaigns (seeded, feasible by construction).

:func:`generate_scenario` draws one :class:`~lfgc_opt.sim.simulator.Scenario` from a family
described by :class:`ScenarioRanges` (every field is a documented range or a set of
weights). The family, with the defaults:

- ego at x = 0 in the acceleration lane at ``ego_speed`` ~ U(20, 28) m/s; the
  acceleration lane ends ``accel_lane_length`` ~ U(200, 400) m ahead of it (the road is
  :class:`~lfgc_opt.road.MergeRoad` with 3.7 m lanes and two main lanes);
- ``n_interacting`` ~ U{1..5} interacting vehicles in the target lane, numbered front to
  back. The front one starts ``lead_offset`` ~ U(-30, 30) m from the ego (centre to
  centre, positive = ahead), each next one a bumper-to-bumper ``gap`` ~ U(8, 35) m
  behind its predecessor. The traffic speed is ``traffic_speed`` ~ U(20, 28) m/s and
  each vehicle's speed deviates from it by U(-``speed_spread``, +``speed_spread``)
  (1.5 m/s), clipped to ``traffic_speed``'s range;
- each interacting vehicle's driver is drawn from ``driver_weights``: game
  ``leader`` / ``follower`` (the exact game), ``idm`` (IDM following its front
  vehicle), ``idm_yield`` (IDM following the ego, i.e. yielding), with a time headway
  ``idm_T`` ~ U(0.5, 2.5) s (the paper's Table I range), or ``constant`` speed.
  A constant-speed driver reacts to nothing, so behind another vehicle it would
  rear-end it whenever that one brakes -- a collision between highway vehicles that
  says nothing about the ego; ``constant`` is therefore drawn only for the front-most
  interacting vehicle (for the others its weight is dropped and the rest renormalised);
- ``n_environment`` ~ U{0..2} environment vehicles (``interacting=False``, predicted at
  constant speed by the controller), each of a kind drawn from ``environment_kinds``:
  ``"ahead"`` (target lane, constant speed, ``env_gap`` ~ U(20, 60) m bumper to bumper
  ahead of the front-most target-lane vehicle -- the paper's vehicle 4),
  ``"behind"`` (target lane, IDM following its front vehicle with T ~ ``idm_T``,
  ``env_gap`` behind the last one) or ``"adjacent"`` (the second main lane, IDM
  following its front vehicle, within +-60 m of the ego). An ``"ahead"`` vehicle is
  never slower than a constant-speed vehicle behind it in the lane (two constant-speed
  vehicles closing in on each other would collide, whatever the ego does);
- ``measurement_noise`` = (std of x [m], std of v [m/s]) of the Gaussian noise added
  to the *observed* states of the other vehicles (not to the simulation): the scenario
  does not hold it; :class:`NoisyObservations` wraps a controller and perturbs each
  :class:`~lfgc_opt.controller.Observation` before the wrapped ``step``.

Stress families (issue 10, item 8): :data:`FAMILIES` names the default family and four
presets (:data:`FAMILY_PRESETS`; ``ScenarioRanges.preset(name)``,
``generate_scenario(seed, family=name)``, config files
``experiments/configs/stress_<name>.json``). Each is seeded like the default (the
default family's draws are unchanged: the extra draws happen only when a preset enables
them):

- ``weaving`` (a): 2-5 interacting target-lane vehicles; ``n_weavers`` ~ U{1..2} of them
  -- the nearest ahead of the ego, then the nearest behind it -- become IDM drivers
  (``idm_T``) that change into the acceleration lane at ``weaver_time`` ~ U(0.5, 4) s
  over ``weaver_duration`` ~ U(3, 5) s (quintic; the simulator starts the change only
  when the acceleration lane beside it is clear, and drops it when it could no longer
  end before the lane end); ``n_lane0_ahead`` ~ U{0..1} slower environment cars ahead
  of the ego in its own lane, ``lane0_offset`` ~ U(30, 90) m ahead, ``lane0_slower`` ~
  U(2, 8) m/s slower (at least 5 m/s), IDM with that speed as desired speed; each
  changes into the target lane with probability ``lane0_merge_prob`` (0.5) at
  ``weaver_time``, else it stops before the lane end;
- ``dense_slow`` (b): traffic 10-16 m/s, 3-5 interacting vehicles 15-40 m apart (bumper),
  1-3 environment vehicles 15-40 m beyond -- about 30 vehicles per km in the target lane
  --, ego 12-22 m/s, acceleration lanes of 120-220 m ending at the barrier;
- ``trucks`` (c): the default family with ``truck_fraction`` = 35 % of the vehicles
  ``truck_length`` ~ U(10, 18) m long and ``truck_width`` = 2.5 m wide (positions keep
  the drawn bumper gaps);
- ``noise`` (d): the default family with ``measurement_noise`` = (0.3 m, 0.3 m/s).

Feasibility (checked on every draw; a violating draw is rejected and redrawn from the
same generator, so the result is still a function of the seed): no two vehicles of a
lane overlap or start closer than ``min_initial_gap`` (2 m, IDM's s0) bumper to
bumper, no constant-speed vehicle closes in on another, the ego's front is at least
``min_merge_distance(ego_speed)`` = v (T_lc + dT) + 20 m before the end of the
acceleration lane (room to complete a lane change started after one control period),
and the ego can always stay in its lane and stop: at -4 m/s^2 after one control period
(v dT + v^2 / 8 + 2 m) before the lane end minus the queue of acceleration-lane cars
stopped there, and behind the first of those cars right away.
Impossible ranges raise :class:`~lfgc_opt.validation.LFGCInputError` after ``max_tries``
rejections.

Replay: a campaign row stores ``seed`` and the ranges (:meth:`ScenarioRanges.to_params`);
``generate_scenario(seed, **params)`` rebuilds the same scenario. An explicit scenario
round-trips through JSON with :func:`scenario_to_params` / :func:`scenario_from_params`.

Two older samplers live here too, with their own distributions (their draws are pinned
by the shipped networks and the comparison's tables): :func:`dagger_scenario` (DAgger's
roll-outs, the controller benchmark) and :func:`comparison_scenarios` (the comparison of
the controller variants). They share :func:`generate_scenario`'s seed handling.

Size (~690 lines): one validated family of ranges (:class:`ScenarioRanges`, about half of
the module with its checks), the seeded draw that must stay in step with it, and the two
pinned samplers; the one home of every random merge (issue 13), split only with a reason
to change them separately.
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass, field, fields, replace

import numpy as np

from ..config import LFGCConfig
from ..controller import Observation
from ..road import MergeRoad
from ..validation import LFGCInputError
from .simulator import Scenario, VehicleSpec

DRIVERS = ("leader", "follower", "idm", "idm_yield", "constant")
FAMILIES = ("default", "weaving", "dense_slow", "trucks", "noise")
#: Ranges of the named families that differ from the defaults (module docstring).
FAMILY_PRESETS: dict = {
    "default": {},
    "weaving": {"n_interacting": (2, 5), "n_weavers": (1, 2), "n_lane0_ahead": (0, 1)},
    "dense_slow": {"traffic_speed": (10.0, 16.0), "ego_speed": (12.0, 22.0),
                   "accel_lane_length": (120.0, 220.0), "n_interacting": (3, 5),
                   "gap": (15.0, 40.0), "n_environment": (1, 3), "env_gap": (15.0, 40.0)},
    "trucks": {"truck_fraction": 0.35},
    "noise": {"measurement_noise": (0.3, 0.3)},
}
ENVIRONMENT_KINDS = ("ahead", "behind", "adjacent")
ENV_ID_BASE = 100  # environment vehicles get ids 101, 102, ...
EGO_BRAKE = 4.0  # m/s^2: the ego library's strongest deceleration (feasibility checks)


def _pair(name, value, low=-math.inf, high=math.inf, integer=False):
    try:
        lo, hi = (float(v) for v in value)
    except (TypeError, ValueError):
        raise LFGCInputError(f"ScenarioRanges.{name} must be a (min, max) pair, got {value!r}"
                             ) from None
    if not (math.isfinite(lo) and math.isfinite(hi)) or lo > hi:
        raise LFGCInputError(f"ScenarioRanges.{name} must be finite with min <= max, "
                             f"got {value!r}")
    if lo < low or hi > high:
        raise LFGCInputError(f"ScenarioRanges.{name} must lie within [{low}, {high}], "
                             f"got {value!r}")
    if integer and not (lo.is_integer() and hi.is_integer()):
        raise LFGCInputError(f"ScenarioRanges.{name} must hold integers, got {value!r}")
    return (int(lo), int(hi)) if integer else (lo, hi)


def _weights(name, value, keys):
    if not isinstance(value, dict):
        raise LFGCInputError(f"ScenarioRanges.{name} must be a dict {{kind: weight}}, "
                             f"got {value!r}")
    unknown = sorted(set(value) - set(keys))
    if unknown:
        raise LFGCInputError(f"ScenarioRanges.{name} has unknown kind(s) {unknown}; "
                             f"expected some of {', '.join(keys)}")
    w = {k: float(value.get(k, 0.0)) for k in keys}
    if any(not math.isfinite(v) or v < 0 for v in w.values()) or sum(w.values()) <= 0:
        raise LFGCInputError(f"ScenarioRanges.{name} weights must be >= 0 with a positive "
                             f"sum, got {value!r}")
    return w


@dataclass(frozen=True)
class ScenarioRanges:
    """The scenario family of :func:`generate_scenario` (see the module docstring).

    Ranges are ``(min, max)`` pairs sampled uniformly (integers: both ends included);
    lengths in m, speeds in m/s, times in s. ``measurement_noise`` is not a range but the
    pair (std of x [m], std of v [m/s]); ``*_weights`` / ``environment_kinds`` are
    relative weights of the kinds.
    """

    n_interacting: tuple[int, int] = (1, 5)
    ego_speed: tuple[float, float] = (20.0, 28.0)
    traffic_speed: tuple[float, float] = (20.0, 28.0)
    speed_spread: float = 1.5
    accel_lane_length: tuple[float, float] = (200.0, 400.0)
    lead_offset: tuple[float, float] = (-30.0, 30.0)
    gap: tuple[float, float] = (8.0, 35.0)
    driver_weights: dict = field(default_factory=lambda: {
        "leader": 1.0, "follower": 1.0, "idm": 1.0, "idm_yield": 1.0, "constant": 0.5})
    idm_T: tuple[float, float] = (0.5, 2.5)
    n_environment: tuple[int, int] = (0, 2)
    environment_kinds: dict = field(default_factory=lambda: {
        "ahead": 1.0, "behind": 1.0, "adjacent": 1.0})
    env_gap: tuple[float, float] = (20.0, 60.0)
    measurement_noise: tuple[float, float] = (0.0, 0.0)
    lane_width: float = 3.7
    n_main_lanes: int = 2
    min_initial_gap: float = 2.0
    duration: float = 40.0
    max_tries: int = 100
    family: str = "default"
    n_weavers: tuple[int, int] = (0, 0)
    weaver_time: tuple[float, float] = (0.5, 4.0)
    weaver_duration: tuple[float, float] = (3.0, 5.0)
    n_lane0_ahead: tuple[int, int] = (0, 0)
    lane0_offset: tuple[float, float] = (30.0, 90.0)
    lane0_slower: tuple[float, float] = (2.0, 8.0)
    lane0_merge_prob: float = 0.5
    truck_fraction: float = 0.0
    truck_length: tuple[float, float] = (10.0, 18.0)
    truck_width: float = 2.5

    def __post_init__(self):
        s = object.__setattr__
        s(self, "n_interacting", _pair("n_interacting", self.n_interacting, 0, 20, True))
        s(self, "ego_speed", _pair("ego_speed", self.ego_speed, 0.0, 60.0))
        s(self, "traffic_speed", _pair("traffic_speed", self.traffic_speed, 0.0, 60.0))
        s(self, "accel_lane_length", _pair("accel_lane_length", self.accel_lane_length,
                                           1.0, 5000.0))
        s(self, "lead_offset", _pair("lead_offset", self.lead_offset))
        s(self, "gap", _pair("gap", self.gap, 0.0))
        s(self, "idm_T", _pair("idm_T", self.idm_T, 1e-3, 10.0))
        s(self, "n_environment", _pair("n_environment", self.n_environment, 0, 20, True))
        s(self, "env_gap", _pair("env_gap", self.env_gap, 0.0))
        try:
            noise = tuple(float(v) for v in self.measurement_noise)
        except (TypeError, ValueError):
            noise = ()
        if len(noise) != 2 or not all(math.isfinite(v) and v >= 0 for v in noise):
            raise LFGCInputError("ScenarioRanges.measurement_noise must be (std of x [m], "
                                 f"std of v [m/s]), both >= 0, got {self.measurement_noise!r}")
        s(self, "measurement_noise", noise)
        s(self, "driver_weights", _weights("driver_weights", dict(self.driver_weights), DRIVERS))
        s(self, "environment_kinds", _weights("environment_kinds", dict(self.environment_kinds),
                                              ENVIRONMENT_KINDS))
        for name in ("speed_spread", "min_initial_gap"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise LFGCInputError(f"ScenarioRanges.{name} must be a number >= 0, got {v!r}")
        for name in ("lane_width", "duration"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise LFGCInputError(f"ScenarioRanges.{name} must be a number > 0, got {v!r}")
        if not (isinstance(self.n_main_lanes, int) and self.n_main_lanes >= 1):
            raise LFGCInputError(f"ScenarioRanges.n_main_lanes must be an int >= 1, "
                                 f"got {self.n_main_lanes!r}")
        if self.environment_kinds["adjacent"] > 0 and self.n_main_lanes < 2 \
                and self.n_environment[1] > 0:
            raise LFGCInputError("ScenarioRanges: environment kind 'adjacent' needs "
                                 "n_main_lanes >= 2 (or give it weight 0)")
        if self.family not in FAMILIES:
            raise LFGCInputError(f"ScenarioRanges.family must be one of {', '.join(FAMILIES)}, "
                                 f"got {self.family!r}")
        s(self, "n_weavers", _pair("n_weavers", self.n_weavers, 0, 5, True))
        s(self, "weaver_time", _pair("weaver_time", self.weaver_time, 0.0))
        s(self, "weaver_duration", _pair("weaver_duration", self.weaver_duration, 0.5, 20.0))
        s(self, "n_lane0_ahead", _pair("n_lane0_ahead", self.n_lane0_ahead, 0, 5, True))
        s(self, "lane0_offset", _pair("lane0_offset", self.lane0_offset, 0.0))
        s(self, "lane0_slower", _pair("lane0_slower", self.lane0_slower, 0.0))
        s(self, "truck_length", _pair("truck_length", self.truck_length, 1.0, 30.0))
        for name in ("lane0_merge_prob", "truck_fraction"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and 0.0 <= v <= 1.0):
                raise LFGCInputError(f"ScenarioRanges.{name} must be a probability in [0, 1], "
                                     f"got {v!r}")
        if not (isinstance(self.truck_width, (int, float)) and 0 < self.truck_width
                < self.lane_width):
            raise LFGCInputError(f"ScenarioRanges.truck_width must be > 0 and narrower than "
                                 f"the lane ({self.lane_width} m), got {self.truck_width!r}")
        if not (isinstance(self.max_tries, int) and self.max_tries >= 1):
            raise LFGCInputError(f"ScenarioRanges.max_tries must be an int >= 1, "
                                 f"got {self.max_tries!r}")

    def to_params(self) -> dict:
        """JSON-safe dict (lists for pairs) that ``ScenarioRanges(**params)`` accepts."""
        out = {}
        for f in fields(self):
            v = getattr(self, f.name)
            out[f.name] = list(v) if isinstance(v, tuple) else (dict(v) if isinstance(v, dict)
                                                                 else v)
        return out

    @classmethod
    def from_params(cls, params: dict | None = None) -> ScenarioRanges:
        """Inverse of :meth:`to_params`; unknown keys raise, naming the valid ones.

        With ``family`` given, the family's preset (:meth:`preset`) is the base and the
        other keys override it (a config file that lists every field gives exactly
        those values)."""
        params = dict(params or {})
        names = {f.name for f in fields(cls)}
        unknown = sorted(set(params) - names)
        if unknown:
            raise LFGCInputError(f"unknown scenario range(s) {unknown}; valid: "
                                 f"{', '.join(sorted(names))}")
        family = params.pop("family", "default")
        if family == "default":
            return cls(**params)
        return replace(cls.preset(family), **params)

    @classmethod
    def preset(cls, name: str) -> ScenarioRanges:
        """The ranges of a named family, one of :data:`FAMILIES` (module docstring)."""
        if name not in FAMILIES:
            raise LFGCInputError(f"unknown scenario family {name!r}; expected one of "
                                 f"{', '.join(FAMILIES)}")
        return cls(family=name, **FAMILY_PRESETS[name])


def min_merge_distance(ego_speed: float, cfg: LFGCConfig | None = None) -> float:
    """Shortest distance [m] from the ego's front to the lane end a scenario may start
    with: v (T_lc + dT) + 20 m (a lane change started after one control period)."""
    lib = (cfg or LFGCConfig()).library
    return ego_speed * (lib.T_lc + lib.dT) + 20.0


def _as_rng(seed) -> np.random.Generator:
    if isinstance(seed, np.random.Generator):
        return seed
    if isinstance(seed, (bool, np.bool_)) or not isinstance(seed, (int, np.integer)):
        raise LFGCInputError(f"seed must be an int or a numpy Generator, got {seed!r}")
    if seed < 0:
        raise LFGCInputError(f"seed must be a non-negative integer (numpy's SeedSequence), "
                             f"got {int(seed)}")
    return np.random.default_rng(int(seed))


def _choice(rng, weights: dict, exclude=()) -> str:
    keys = [k for k, w in weights.items() if w > 0 and k not in exclude]
    if not keys:
        raise LFGCInputError(f"no kind left to draw from {weights} (excluded {list(exclude)})")
    p = np.array([weights[k] for k in keys])
    return keys[int(rng.choice(len(keys), p=p / p.sum()))]


def _size(rng, r: ScenarioRanges, length: float):
    """(length, width) of a new vehicle: a truck with probability ``truck_fraction``
    (no draw at all when it is 0, so the default family's draws are unchanged)."""
    if r.truck_fraction > 0 and rng.random() < r.truck_fraction:
        return float(rng.uniform(*r.truck_length)), float(r.truck_width)
    return length, None


def _draw(rng: np.random.Generator, r: ScenarioRanges, name: str, cfg: LFGCConfig) -> Scenario:
    length = cfg.geometry.length
    ego_v = float(rng.uniform(*r.ego_speed))
    lane_len = float(rng.uniform(*r.accel_lane_length))
    n = int(rng.integers(r.n_interacting[0], r.n_interacting[1] + 1))
    v_traffic = float(rng.uniform(*r.traffic_speed))
    x = float(rng.uniform(*r.lead_offset))
    vehicles = []
    prev_len = length
    for k in range(n):
        L, W = _size(rng, r, length)
        if k:
            x -= 0.5 * (prev_len + L) + float(rng.uniform(*r.gap))
        prev_len = L
        v = float(np.clip(v_traffic + rng.uniform(-r.speed_spread, r.speed_spread),
                          *r.traffic_speed))
        driver = _choice(rng, r.driver_weights, exclude=() if k == 0 else ("constant",))
        T = float(rng.uniform(*r.idm_T)) if driver.startswith("idm") else 1.0
        vehicles.append(VehicleSpec(vehicle_id=k + 1, x=x, v=v, lane=1, driver=driver, T=T,
                                    length=None if W is None else L, width=W))
    n_env = int(rng.integers(r.n_environment[0], r.n_environment[1] + 1))

    def vlen(spec):
        return spec.length or length

    for j in range(n_env):
        kind = _choice(rng, r.environment_kinds)
        v = float(np.clip(v_traffic + rng.uniform(-r.speed_spread, r.speed_spread),
                          *r.traffic_speed))
        vid = ENV_ID_BASE + j + 1
        L, W = _size(rng, r, length)
        size = {"length": None if W is None else L, "width": W}
        lane1 = [s for s in vehicles if s.lane == 1]
        if kind == "ahead":
            front = max(lane1, key=lambda s: s.x, default=None)
            fx, fl = (front.x, vlen(front)) if front else (0.0, length)
            # never slower than a constant-speed vehicle behind it (it would be rear-ended)
            v = max([v] + [s.v for s in lane1 if s.driver == "constant"])
            vehicles.append(VehicleSpec(vid, x=fx + 0.5 * (fl + L)
                                        + float(rng.uniform(*r.env_gap)),
                                        v=v, lane=1, driver="constant", interacting=False,
                                        **size))
        elif kind == "behind":
            back = min(lane1, key=lambda s: s.x, default=None)
            bx, bl = (back.x, vlen(back)) if back else (0.0, length)
            vehicles.append(VehicleSpec(vid, x=bx - 0.5 * (bl + L)
                                        - float(rng.uniform(*r.env_gap)),
                                        v=v, lane=1, driver="idm",
                                        T=float(rng.uniform(*r.idm_T)), interacting=False,
                                        **size))
        else:
            vehicles.append(VehicleSpec(vid, x=float(rng.uniform(-60.0, 60.0)), v=v, lane=2,
                                        driver="idm", T=float(rng.uniform(*r.idm_T)),
                                        interacting=False, **size))
    if r.n_weavers[1] > 0:
        vehicles = _add_weavers(rng, r, vehicles)
    if r.n_lane0_ahead[1] > 0:
        vehicles += _lane0_ahead(rng, r, ego_v, n_env)
    road = MergeRoad(lane_width=r.lane_width, n_main_lanes=r.n_main_lanes,
                     accel_lane_end=round(lane_len, 6))
    return Scenario(name=name, ego_x=0.0, ego_v=ego_v, vehicles=tuple(vehicles),
                    road=road, duration=r.duration)


def _add_weavers(rng, r: ScenarioRanges, vehicles: list) -> list:
    """Turn interacting target-lane vehicles into weavers: an IDM driver (its headway
    drawn from ``idm_T``) with a scripted lane change into the acceleration lane at
    ``weaver_time`` over ``weaver_duration`` s (the simulator postpones it while the
    acceleration lane beside it is occupied). The first weaver is the nearest vehicle
    ahead of the ego, the second the nearest behind it (either may be missing)."""
    n_w = int(rng.integers(r.n_weavers[0], r.n_weavers[1] + 1))
    inter = [s for s in vehicles if s.interacting and s.lane == 1]
    ahead = sorted((s for s in inter if s.x > 0.0), key=lambda s: s.x)
    behind = sorted((s for s in inter if s.x <= 0.0), key=lambda s: -s.x)
    picks = [grp[0] for grp in (ahead, behind) if grp][:n_w]
    out = []
    for s in vehicles:
        if any(s is p for p in picks):
            s = replace(s, driver="idm", T=float(rng.uniform(*r.idm_T)), lane_change_to=0,
                        lane_change_at=float(rng.uniform(*r.weaver_time)),
                        lane_change_duration=float(rng.uniform(*r.weaver_duration)))
        out.append(s)
    return out


def _lane0_ahead(rng, r: ScenarioRanges, ego_v: float, n_env: int) -> list:
    """Slower environment cars ahead of the ego in the acceleration lane: IDM drivers
    with desired speed = their initial speed (``lane0_slower`` below the ego's, at least
    5 m/s), ``lane0_offset`` m ahead (centre to centre, the next one behind the previous
    one by at least 10 m more); each changes into the target lane with probability
    ``lane0_merge_prob`` at ``weaver_time`` (postponed while the lane is occupied),
    else it stops before the lane end."""
    n0 = int(rng.integers(r.n_lane0_ahead[0], r.n_lane0_ahead[1] + 1))
    out, x = [], 0.0
    for k in range(n0):
        x = max(x + 10.0 + 5.0, float(rng.uniform(*r.lane0_offset)))
        v = max(ego_v - float(rng.uniform(*r.lane0_slower)), 5.0)
        merge = bool(rng.random() < r.lane0_merge_prob)
        lc = ({"lane_change_to": 1, "lane_change_at": float(rng.uniform(*r.weaver_time)),
               "lane_change_duration": float(rng.uniform(*r.weaver_duration))}
              if merge else {})
        out.append(VehicleSpec(ENV_ID_BASE + n_env + k + 1, x=x, v=v, lane=0, driver="idm",
                               T=float(rng.uniform(*r.idm_T)), interacting=False, v0=v, **lc))
    return out


def feasibility_problems(scenario: Scenario, cfg: LFGCConfig | None = None,
                         min_initial_gap: float = 2.0) -> list[str]:
    """Why a scenario is not a fair merge problem (empty list: feasible).

    Checks: vehicles sharing a lane at least ``min_initial_gap`` apart bumper to bumper;
    no constant-speed vehicle faster than a constant-speed vehicle ahead of it in its
    lane (neither reacts, so they would collide); the ego's front at least
    :func:`min_merge_distance` before the lane end.
    """
    cfg = cfg or LFGCConfig()
    g = cfg.geometry
    problems = []
    by_lane: dict = {}
    for s in scenario.vehicles:
        by_lane.setdefault(s.lane, []).append(s)
    for lane, vs in by_lane.items():
        vs = sorted(vs, key=lambda s: s.x)
        for a, b in zip(vs, vs[1:]):
            gap = b.x - a.x - 0.5 * ((a.length or g.length) + (b.length or g.length))
            if gap < min_initial_gap:
                problems.append(f"vehicles {a.vehicle_id} and {b.vehicle_id} in lane {lane} "
                                f"start {gap:.2f} m apart (< {min_initial_gap} m)")
        const = [s for s in vs if s.driver == "constant"]
        for a, b in zip(const, const[1:]):
            if a.v > b.v + 1e-9:
                problems.append(f"constant-speed vehicle {a.vehicle_id} in lane {lane} is "
                                f"faster than constant-speed vehicle {b.vehicle_id} ahead")
    room = scenario.road.accel_lane_end - (scenario.ego_x + 0.5 * g.length)
    need = min_merge_distance(scenario.ego_v, cfg)
    if room < need:
        problems.append(f"the ego starts {room:.1f} m before the lane end, less than the "
                        f"{need:.1f} m needed to merge at {scenario.ego_v:.1f} m/s")
    # The ego can always stay in its lane and stop: behind the lane end, and behind the
    # cars ahead of it in the acceleration lane once they have stopped there (each IDM
    # car keeps s0 = 2 m), braking at the library's -4 m/s^2 after one control period.
    lane0 = sorted((s for s in scenario.vehicles if s.lane == 0 and s.y is None),
                   key=lambda s: s.x)
    v_e = scenario.ego_v
    queue = sum((s.length or g.length) + min_initial_gap for s in lane0)
    stop = v_e * cfg.library.dT + v_e**2 / (2 * EGO_BRAKE) + min_initial_gap
    if room - queue < stop:
        problems.append(f"the ego cannot stop before the lane end (behind {len(lane0)} "
                        f"car(s) queued there): {room - queue:.1f} m < {stop:.1f} m")
    # ... and behind the first of them right away (it may be slower)
    ahead = [s for s in lane0 if s.x > scenario.ego_x]
    if ahead:
        first = ahead[0]
        gap0 = first.x - scenario.ego_x - 0.5 * ((first.length or g.length) + g.length)
        need0 = max(v_e - first.v, 0.0) ** 2 / (2 * EGO_BRAKE) + min_initial_gap
        if gap0 < need0:
            problems.append(f"car {first.vehicle_id} ahead in the acceleration lane is "
                            f"{gap0:.1f} m ahead, the ego needs {need0:.1f} m to brake for it")
    behind = [s for s in lane0 if s.x <= scenario.ego_x]
    if behind:
        problems.append(f"car {behind[-1].vehicle_id} starts behind the ego in the "
                        f"acceleration lane (families put lane-0 cars ahead only)")
    return problems


def generate_scenario(seed=0, ranges: ScenarioRanges | None = None, *,
                      cfg: LFGCConfig | None = None, name: str | None = None,
                      **range_kwargs) -> Scenario:
    """One feasible random scenario of the family ``ranges`` (a :class:`ScenarioRanges`,
    or its fields as keyword arguments, e.g. ``generate_scenario(3, n_interacting=(3, 3))``).

    ``seed``: an int or a :class:`numpy.random.Generator` (drawn from, so successive
    calls with one generator give different scenarios). Infeasible draws are rejected
    and redrawn from the same generator (see the module docstring), so the result is a
    deterministic function of the seed and the ranges. ``name`` defaults to
    ``"gen-<seed>"`` for int seeds.
    """
    if ranges is not None and range_kwargs:
        raise LFGCInputError("pass either ranges=ScenarioRanges(...) or keyword ranges, "
                             "not both")
    r = ranges if ranges is not None else ScenarioRanges.from_params(range_kwargs)
    # (keyword ``family="weaving"``: the family's preset, other keywords override it)
    cfg = cfg or LFGCConfig()
    rng = _as_rng(seed)
    if name is None:
        name = "gen" if isinstance(seed, np.random.Generator) else f"gen-{int(seed)}"
    last: list[str] = []
    for _ in range(r.max_tries):
        scenario = _draw(rng, r, name, cfg)
        last = feasibility_problems(scenario, cfg, r.min_initial_gap)
        if not last:
            return scenario
    raise LFGCInputError(
        f"no feasible scenario in {r.max_tries} draws from these ranges (last draw: "
        f"{'; '.join(last)}); widen gap / accel_lane_length or narrow ego_speed"
    )


# ------------------------------------------------ the pinned samplers (DAgger, comparison)
# Two older random-merge samplers keep their own distributions because results are pinned
# to their draws: the shipped networks were trained on dagger_scenario's roll-outs
# (models/MODEL_CARD.md), and the comparison's tables (docs/refinement.md) on
# comparison_scenarios. Rewriting either as a ScenarioRanges family would change the
# random stream, so they live here beside generate_scenario, share its seed handling
# (_as_rng) and are the only samplers outside it (issue 13: one home for random merges).


def dagger_scenario(rng: np.random.Generator, cfg: LFGCConfig, road: MergeRoad,
                    name: str = "dagger", straddle: float = 0.0) -> Scenario:
    """A randomised forced merge of DAgger's roll-outs (and of the controller benchmark):
    1-3 interacting vehicles in the target lane.

    Traffic speed ~ U(16, 32) m/s (each vehicle +- N(0, 1.5)), ego speed traffic +
    N(0, 3) in [10, 35]; the ego starts 100-350 m before the lane end; vehicles at
    offsets in [-60, 40] m at least 12 m apart; drivers leader / follower (the exact
    game), 15 % IDM / IDM-yield / constant speed. With probability ``straddle`` a vehicle
    drives off the lane centre, at y = lane_width * U(0.55, 0.95) (over or near the
    marking).
    """
    hv_lo, hv_hi = cfg.library.highway_v_limits
    m = int(rng.choice([1, 2, 3], p=[0.2, 0.3, 0.5]))
    traffic = rng.uniform(16.0, 32.0)
    ego_v = float(np.clip(traffic + rng.normal(0.0, 3.0), 10.0, 35.0))
    ego_x = road.accel_lane_end - rng.uniform(100.0, 350.0)
    offs: list[float] = []
    while len(offs) < m:
        o = rng.uniform(-60.0, 40.0)
        if all(abs(o - p) >= 12.0 for p in offs):
            offs.append(o)
    offs.sort(reverse=True)
    vehicles = []
    for i, o in enumerate(offs):
        u = rng.random()
        driver = ("leader" if u < 0.425 else "follower" if u < 0.85 else
                  str(rng.choice(["idm", "idm_yield", "constant"])))
        v = float(np.clip(traffic + rng.normal(0.0, 1.5), hv_lo, hv_hi))
        y = None
        if straddle > 0 and rng.random() < straddle:
            y = float(road.lane_width * rng.uniform(0.55, 0.95))
        vehicles.append(VehicleSpec(vehicle_id=i + 1, x=ego_x + o, v=v, lane=1, driver=driver,
                                    T=float(rng.uniform(0.5, 2.5)), y=y))
    return Scenario(name=name, ego_x=ego_x, ego_v=ego_v, vehicles=tuple(vehicles), road=road,
                    duration=30.0)


def comparison_scenarios(n: int = 20, seed=0, road: MergeRoad | None = None,
                         duration: float = 30.0) -> list:
    """``n`` seeded forced-merge scenarios with 1-3 game-driven vehicles in the target lane
    (the random merges of ``experiments/compare_variants.py`` and ``bench_refine.py``).

    Ego at x = 0 with v ~ U[20, 28] m/s. The game-driven (leader/follower, drawn 50/50)
    vehicles are numbered front to back: the front one at x ~ U[-25, 25] m, each next one
    behind the previous by a centre gap ~ U[16, 34] m (>= two c-zone lengths), speeds ~
    U[20, 28] m/s. With probability 1/2 a constant-speed environment (non-interacting)
    vehicle drives in the second main lane near the ego. Road: the LF cases' road.
    ``seed``: a non-negative int (checked as for :func:`generate_scenario`); it names the
    scenarios ``rand-<seed>-<i>``.
    """
    from .scenarios import LF_ROAD

    road = road or LF_ROAD
    rng = _as_rng(seed)
    out = []
    for i in range(n):
        ego_v = float(rng.uniform(20.0, 28.0))
        k = int(rng.integers(1, 4))
        x = float(rng.uniform(-25.0, 25.0))
        vehicles = []
        for j in range(k):
            if j:
                x -= float(rng.uniform(16.0, 34.0))
            vehicles.append(VehicleSpec(vehicle_id=j + 1, x=round(x, 2),
                                        v=round(float(rng.uniform(20.0, 28.0)), 2), lane=1,
                                        driver=str(rng.choice(["leader", "follower"]))))
        if road.n_main_lanes >= 2 and rng.random() < 0.5:
            vehicles.append(VehicleSpec(vehicle_id=k + 1, x=round(float(rng.uniform(-40, 40)), 2),
                                        v=round(float(rng.uniform(20.0, 30.0)), 2), lane=2,
                                        driver="constant", interacting=False))
        out.append(Scenario(name=f"rand-{seed}-{i:02d}", ego_x=0.0, ego_v=round(ego_v, 2),
                            vehicles=tuple(vehicles), road=road, duration=duration))
    return out


# ----------------------------------------------------------------- JSON round trip
_VEHICLE_KEYS = ("vehicle_id", "x", "v", "lane", "driver", "T", "interacting", "y", "length",
                 "width", "lane_change_to", "lane_change_at", "lane_change_duration", "v0")


def scenario_to_params(scenario: Scenario) -> dict:
    """JSON-safe dict of an explicit scenario (replayed vehicles are not supported)."""
    vehicles = []
    for s in scenario.vehicles:
        if s.driver == "replay":
            raise LFGCInputError(f"vehicle {s.vehicle_id} replays a recording; "
                                 "scenario_to_params only handles simulated drivers")
        vehicles.append({k: getattr(s, k) for k in _VEHICLE_KEYS})
    return {
        "name": scenario.name,
        "ego_x": float(scenario.ego_x),
        "ego_v": float(scenario.ego_v),
        "ego_y": float(scenario.ego_y),
        "ego_psi": float(scenario.ego_psi),
        "duration": float(scenario.duration),
        "road": asdict(scenario.road),
        "vehicles": vehicles,
    }


def scenario_from_params(params: dict) -> Scenario:
    """Inverse of :func:`scenario_to_params`."""
    p = dict(params)
    try:
        vehicles = tuple(VehicleSpec(**v) for v in p.pop("vehicles"))
        road = MergeRoad(**p.pop("road"))
        return Scenario(vehicles=vehicles, road=road, **p)
    except (KeyError, TypeError) as exc:
        raise LFGCInputError(f"not a scenario_to_params dict: {exc}") from None


# ------------------------------------------------------------- measurement noise
class NoisyObservations:
    """Controller wrapper: Gaussian noise on the observed states of the other vehicles.

    Before every ``step`` the x and v of each interacting and environment vehicle in the
    :class:`~lfgc_opt.controller.Observation` are perturbed by N(0, sigma_x^2) and
    N(0, sigma_v^2) (speeds kept >= 0), measured accelerations by N(0, (sigma_v / 1 s)^2);
    the ego's own state is exact. The noise comes
    from ``numpy.random.default_rng(seed)``, restarted by :meth:`reset`, so an episode
    is reproducible. ``step`` returns the wrapped controller's plan; its
    ``compute_time`` includes the wrapper.
    """

    def __init__(self, controller, sigma_x: float, sigma_v: float, seed: int = 0):
        if not (sigma_x >= 0 and sigma_v >= 0):
            raise LFGCInputError(f"measurement noise stds must be >= 0, got "
                                 f"({sigma_x!r}, {sigma_v!r})")
        self.controller = controller
        self.sigma_x, self.sigma_v = float(sigma_x), float(sigma_v)
        self.seed = seed
        self.rng = np.random.default_rng(seed)
        self.accel_rng = np.random.default_rng([seed, 1])
        self.name = getattr(controller, "name", type(controller).__name__)
        self.cfg = getattr(controller, "cfg", None)

    def reset(self) -> None:
        self.rng = np.random.default_rng(self.seed)
        self.accel_rng = np.random.default_rng([self.seed, 1])
        self.controller.reset()

    def perturb(self, obs: Observation) -> Observation:
        """A copy of ``obs`` with noisy x and v of the other vehicles."""
        inter, env = obs.interacting.copy(), obs.environment.copy()
        for arr in (inter, env):
            n = len(arr)
            if n and self.sigma_x > 0:
                arr[:, 0] += self.rng.normal(0.0, self.sigma_x, n)
            if n and self.sigma_v > 0:
                arr[:, 2] = np.maximum(arr[:, 2] + self.rng.normal(0.0, self.sigma_v, n), 0.0)
        # Measured accelerations get N(0, (sigma_v / 1 s)^2) from a stream of their own,
        # so the x / v noise is the same with or without them.
        accel = {}
        for name in ("interacting_accel", "environment_accel"):
            acc = getattr(obs, name)
            if acc is not None and len(acc) and self.sigma_v > 0:
                accel[name] = acc + self.accel_rng.normal(0.0, self.sigma_v, len(acc))
        return replace(obs, interacting=inter, environment=env, **accel)

    def step(self, obs: Observation):
        t0 = time.perf_counter()
        noisy = self.perturb(obs)
        t_wrap = time.perf_counter() - t0
        plan = self.controller.step(noisy)
        plan.diagnostics.compute_time += t_wrap
        return plan
