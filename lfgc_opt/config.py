"""Configuration: frozen dataclasses with documented defaults (SI units throughout).

Values the paper fixes are marked *paper*; values it leaves open are marked *choose* and
grounded in ../shared/reference/NOTES.md where possible. Every dataclass validates
itself and raises :class:`~lfgc_opt.validation.LFGCInputError` naming the field.

Size (~600 lines): every configuration dataclass with its validation and its documented
choices (*paper* / *choose* / measured reasons); one module so that the whole parameter
set reads in one place.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from .dynamics import BicycleParams
from .validation import (
    LFGCInputError,
    check_memory,
    fmt,
    require_bool,
    require_choice,
    require_in_range,
    require_int,
    require_nonnegative,
    require_number,
    require_pair,
    require_positive,
    require_sorted_unique,
)

#: Largest memory [bytes] a configuration may need per control step (see
#: :meth:`LibraryConfig.memory_estimate`); larger ones are refused up front instead of
#: running out of memory in the middle of a run.
MEMORY_LIMIT = 4e9
#: Pair states per chunk of the exact game (:func:`lfgc_opt.game.solve_pair_games`).
_GAME_CHUNK = 64


@dataclass(frozen=True)
class VehicleGeometry:
    """Footprint and the two boxes of the reward (Sec. II-C).

    - footprint ``length x width``: the physical vehicle; overlap = collision in simulation;
    - collision box (c-zone) = footprint + ``c_margin`` (r1 and the safe set S_safe);
    - safety box (s-zone) = footprint + ``s_margin``, larger (r5, keeping separation).

    *choose*: footprint 5 x 2 m and c-zone margin (3.0, 0.5) m (NOTES: the group's forced-
    merge code), i.e. c-zone 8.0 x 2.5 m; s-zone margin (11.0, 0.7) m, i.e. 16.0 x 2.7 m,
    so that a merge into a gap of less than 32 m between centres costs comfort.

    ``road_margin`` (long, lat) [m]: the box the ego keeps within the lateral road edges
    (r2 and the road part of S_safe) is the footprint plus this margin; None: the c-zone,
    as before session 7. *choose*: (0, 0), the footprint -- the group's T-ITS 2022 reward
    tests a 5 x 2 m box against the road (NOTES), and the plan is realised exactly (a
    tracker with lateral error would add it here). The closed end of the acceleration
    lane is still tested with the c-zone. Why: at a crawl a lane change turns the car by
    up to ~0.4 rad while its centre is still near the lane centre, and the rotated
    8 m c-zone's rear corner then reaches 0.5 m past the right edge of the acceleration
    lane -- every lane change from rest was excluded, so an ego that stopped for a gap
    could never merge (dense_slow, docs/design.md "Room to merge from rest"). The
    policy networks' game keeps the c-zone for every player (not part of their
    fingerprint: :func:`lfgc_opt.reward.own_step_reward`).
    """

    length: float = 5.0
    width: float = 2.0
    c_margin: tuple[float, float] = (3.0, 0.5)
    s_margin: tuple[float, float] = (11.0, 0.7)
    road_margin: tuple[float, float] | None = (0.0, 0.0)

    def __post_init__(self):
        require_positive("VehicleGeometry.length", self.length)
        require_positive("VehicleGeometry.width", self.width)
        # Plausible road vehicles (a 30 m road train, 5 m wide): more is a unit error.
        require_in_range("VehicleGeometry.length", self.length, 0.1, 30.0)
        require_in_range("VehicleGeometry.width", self.width, 0.1, 5.0)
        margins = [("c_margin", self.c_margin), ("s_margin", self.s_margin)]
        if self.road_margin is not None:
            margins.append(("road_margin", self.road_margin))
        for name, m in margins:
            require_pair(f"VehicleGeometry.{name}", m, "(long, lat)")
            require_nonnegative(f"VehicleGeometry.{name}[0]", m[0])
            require_nonnegative(f"VehicleGeometry.{name}[1]", m[1])
            require_in_range(f"VehicleGeometry.{name}[0]", m[0], 0.0, 100.0)
            require_in_range(f"VehicleGeometry.{name}[1]", m[1], 0.0, 10.0)

    @property
    def c_half(self) -> tuple[float, float]:
        """Half length and half width of the collision box."""
        return (0.5 * (self.length + self.c_margin[0]), 0.5 * (self.width + self.c_margin[1]))

    @property
    def road_half(self) -> tuple[float, float]:
        """Half length and half width of the box kept within the road edges: the
        footprint plus ``road_margin`` (None: the c-zone)."""
        if self.road_margin is None:
            return self.c_half
        m = self.road_margin
        return (0.5 * (self.length + m[0]), 0.5 * (self.width + m[1]))

    @property
    def s_half(self) -> tuple[float, float]:
        """Half length and half width of the safety box."""
        return (0.5 * (self.length + self.s_margin[0]), 0.5 * (self.width + self.s_margin[1]))

    @property
    def footprint_half(self) -> tuple[float, float]:
        return (0.5 * self.length, 0.5 * self.width)


@dataclass(frozen=True)
class LibraryConfig:
    """Trajectory libraries and horizon (Sec. II-D).

    - ``dT``, ``N``: control period and horizon (*paper*: N = 4, N dT >= T_lc; *choose*
      dT = 1.0 s, the group's control period);
    - ``T_lc``: lane-change duration (*paper*: 3 s); ``T_abort``: duration of the quintic
      back to the original lane, also used to settle onto a lane centre (*choose*: 2 s);
    - ``accel_levels``: the three longitudinal actions per step, slow down / keep / speed up
      (*paper*: 81 = 3^4 profiles; *choose* levels -4, 0, +2 m/s^2);
    - ``ego_free_steps``: ego acceleration levels chosen independently for the first
      ``ego_free_steps`` steps, the last level held to the end (3 -> 27 profiles, which
      with 6 lateral plans gives the paper's 162; see docs/design.md);
    - speed limits for the ego and the highway vehicles;
    - ``psi_max``: largest heading a candidate may reach (rad). A quintic lateral motion at
      walking speed would need the car to drive sideways; such candidates are not
      kinematically feasible and are excluded (*choose*: 0.5 rad). Lane keeping and
      aborts are instead tied to the travelled distance below the speed they need
      (``trajectories._progress_time``, docs/design.md).
    - ``T_lc_max``: longest lane change [s]. Below the speed at which a T_lc quintic
      keeps its course within 0.8 psi_max (~4-5 m/s), the lane change (and the
      continuation of one under way) takes the shortest duration up to ``T_lc_max`` that
      does (``trajectories.lane_change_durations``), so that an ego that stopped before
      the lane end can still merge (*choose*: 6 s; ``T_lc_max <= T_lc`` turns it off).
      Not part of the learned networks' fingerprint: at cruising speed the library is
      unchanged, and the game's predictions of the other vehicles are not retrained for
      the slow lane changes (docs/design.md, "Slow lane changes").
    - ``ay_max``: largest lateral acceleration [m/s^2] of a lane change or of the
      continuation of one under way; a longer duration is taken where the shortest
      would exceed it (``trajectories.lane_change_durations``; *choose*: 6 m/s^2, above
      the nominal 2.4 m/s^2 of a 3.7 m lane change in 3 s, so the paper's library is
      unchanged). Measured: 4 m/s^2 stretched every continuation of a refined-sqp plan
      that lagged its quintic a little, and on US-101 9:434 the lane change was still
      under way when the recording ended; 6 m/s^2 merges there (t_cross 6.1 s, as with
      no bound) and still fixes dense_slow seed 1, episode 541 (34 m/s^2 asked). Not part
      of the networks' fingerprint, like ``T_lc_max``.
    """

    dT: float = 1.0
    N: int = 4
    T_lc: float = 3.0
    T_abort: float = 2.0
    accel_levels: tuple[float, ...] = (-4.0, 0.0, 2.0)
    ego_free_steps: int = 3
    ego_v_limits: tuple[float, float] = (0.0, 35.0)
    highway_v_limits: tuple[float, float] = (8.0, 35.0)
    dt_fine: float = 0.1
    bicycle: BicycleParams = field(default_factory=BicycleParams)
    psi_max: float = 0.5
    T_lc_max: float = 6.0
    ay_max: float = 6.0

    def __post_init__(self):
        require_positive("LibraryConfig.dT", self.dT)
        require_positive("LibraryConfig.T_lc", self.T_lc)
        require_positive("LibraryConfig.T_abort", self.T_abort)
        require_positive("LibraryConfig.dt_fine", self.dt_fine)
        # Seconds, not hours: upper bounds that catch unit errors and overflow.
        require_in_range("LibraryConfig.dT", self.dT, 1e-3, 10.0)
        require_in_range("LibraryConfig.T_lc", self.T_lc, 0.1, 60.0)
        require_in_range("LibraryConfig.T_abort", self.T_abort, 0.1, 60.0)
        if not self.dt_fine <= self.dT * (1 + 1e-9):
            raise LFGCInputError(f"LibraryConfig.dt_fine = {fmt(self.dt_fine)} must not exceed "
                                 f"dT = {fmt(self.dT)} (the fine grid subdivides a period)")
        require_in_range("LibraryConfig.psi_max", self.psi_max, 1e-3, 1.5)
        require_in_range("LibraryConfig.T_lc_max", self.T_lc_max, 0.1, 60.0)
        require_in_range("LibraryConfig.ay_max", self.ay_max, 0.1, 20.0)
        if not isinstance(self.bicycle, BicycleParams):
            raise LFGCInputError(f"LibraryConfig.bicycle must be a BicycleParams, got "
                                 f"{fmt(self.bicycle)}")
        require_in_range("LibraryConfig.bicycle.l_f", self.bicycle.l_f, 0.1, 10.0)
        require_in_range("LibraryConfig.bicycle.l_r", self.bicycle.l_r, 0.1, 10.0)
        if isinstance(self.N, bool) or not isinstance(self.N, int) or self.N < 1:
            raise LFGCInputError(f"LibraryConfig.N must be a positive integer, got {fmt(self.N)}")
        if self.N * self.dT < self.T_lc - 1e-9:
            raise LFGCInputError(
                f"horizon too short for the lane change: N*dT = {self.N}*{self.dT} = "
                f"{self.N * self.dT:g} s < T_lc = {self.T_lc:g} s (the paper needs N dT >= T_lc)"
            )
        require_int("LibraryConfig.ego_free_steps", self.ego_free_steps)
        if not 1 <= self.ego_free_steps <= self.N:
            raise LFGCInputError(
                f"LibraryConfig.ego_free_steps must lie in [1, N={self.N}], "
                f"got {fmt(self.ego_free_steps)}"
            )
        if isinstance(self.accel_levels, (str, bytes)) or not isinstance(
                self.accel_levels, (tuple, list)):
            raise LFGCInputError(f"LibraryConfig.accel_levels must be a tuple of accelerations "
                                 f"[m/s^2], got {fmt(self.accel_levels)}")
        if len(self.accel_levels) < 1:
            raise LFGCInputError("LibraryConfig.accel_levels must hold at least one level, "
                                 f"got {fmt(self.accel_levels)}")
        for i, a in enumerate(self.accel_levels):
            require_in_range(f"LibraryConfig.accel_levels[{i}]", a, -20.0, 20.0)
        # Sorted and distinct: the levels index the profiles (duplicates would double
        # candidates and tie-breaks read "slow down / keep / speed up" in that order).
        require_sorted_unique("LibraryConfig.accel_levels", self.accel_levels)
        for name, pair in (
            ("ego_v_limits", self.ego_v_limits),
            ("highway_v_limits", self.highway_v_limits),
        ):
            lo, hi = require_pair(f"LibraryConfig.{name}", pair)
            require_nonnegative(f"LibraryConfig.{name}[0]", lo)
            require_in_range(f"LibraryConfig.{name}[1]", hi, 0.0, 100.0)
            if not hi > lo:
                raise LFGCInputError(f"LibraryConfig.{name} must have max > min, got {(lo, hi)}")
        ratio = self.dT / self.dt_fine
        if abs(ratio - round(ratio)) > 1e-9:
            raise LFGCInputError(
                f"LibraryConfig.dT = {self.dT} must be a whole multiple of dt_fine = {self.dt_fine}"
            )
        check_memory(f"LibraryConfig(N={self.N}, dT={self.dT:g}, dt_fine={self.dt_fine:g}, "
                     f"{len(self.accel_levels)} accel_levels, ego_free_steps="
                     f"{self.ego_free_steps})", self.memory_estimate(), MEMORY_LIMIT)

    def memory_estimate(self) -> float:
        """Bytes of the largest working arrays of one control step, a lower bound: the
        fine ego library (K_ego x (N dT / dt_fine + 1) samples x 16 float64 fields) and a
        chunk of the exact game (64 pair states x K_ego x K_highway x N float64, times 4
        for its temporaries). 0.1 GB with the defaults; ``N = 20`` needs 3^20 highway
        trajectories and ``dt_fine = 1e-5`` 400001 samples per trajectory."""
        n_levels = len(self.accel_levels)
        k_ego = (self.N + 2) * float(n_levels) ** self.ego_free_steps
        k_hw = float(n_levels) ** self.N
        fine = k_ego * (self.N * self.dT / self.dt_fine + 1) * 16 * 8
        game = 4 * _GAME_CHUNK * k_ego * k_hw * self.N * 8
        return max(fine, game)

    @property
    def substeps(self) -> int:
        """Fine steps per control period."""
        return int(round(self.dT / self.dt_fine))

    @property
    def n_lateral_plans(self) -> int:
        """Lateral plans when lane keeping with a lane to merge into: LK, LC at t=0..N-1, nudge."""
        return self.N + 2

    @property
    def n_ego_profiles(self) -> int:
        return len(self.accel_levels) ** self.ego_free_steps

    @property
    def n_ego_trajectories(self) -> int:
        """Size of the ego library (162 with the defaults)."""
        return self.n_lateral_plans * self.n_ego_profiles

    @property
    def n_highway_trajectories(self) -> int:
        """Size of an interacting vehicle's library (81 with the defaults)."""
        return len(self.accel_levels) ** self.N


@dataclass(frozen=True)
class RewardConfig:
    """Reward R = w^T r, r = [r1..r5] (eq. (3) `eq:reward`) and the discount lambda.

    - r1 = -1 if the collision boxes overlap (safety);
    - r2 = -1 if the own collision box leaves the drivable area (safety);
    - r3 = -|y - y_target| / lane_width, lateral distance to the target lane (liveness);
    - r4 = -|v - v_des| / v_max, closeness to the desired speed (liveness): v_des is the
      speed limit for highway vehicles (so r4 = v / v_max - 1, "go fast"); for the ego
      ``ego_desired_speed`` is the free-road value (*choose*: 25 m/s, the traffic speed of
      the built-in scenarios; a merging car matches the traffic rather than racing it):
      the game (the drivers' model of the ego) uses it as is, the controller's own
      objective lowers it to the observed traffic at every step
      (:class:`DesiredSpeedConfig`);
    - r5 = -1 if the safety boxes overlap (comfort: keeping separation).

    *choose* (NOTES, same group): weights collision 1000, off-road 500, distance 5,
    speed 1, s-zone 100; lambda = 0.8.
    """

    w_collision: float = 1000.0
    w_offroad: float = 500.0
    w_target: float = 5.0
    w_speed: float = 1.0
    w_szone: float = 100.0
    discount: float = 0.8
    ego_desired_speed: float = 25.0

    def __post_init__(self):
        for name in ("w_collision", "w_offroad", "w_target", "w_speed", "w_szone"):
            require_nonnegative(f"RewardConfig.{name}", getattr(self, name))
            require_in_range(f"RewardConfig.{name}", getattr(self, name), 0.0, 1e9)
        require_number("RewardConfig.discount", self.discount)
        if not self.w_collision > self.w_offroad:
            raise LFGCInputError(
                "RewardConfig needs w_collision > w_offroad (the paper's ordering), got "
                f"{self.w_collision} <= {self.w_offroad}"
            )
        require_nonnegative("RewardConfig.ego_desired_speed", self.ego_desired_speed)
        require_in_range("RewardConfig.ego_desired_speed", self.ego_desired_speed, 0.0, 100.0)
        if not 0.0 < self.discount < 1.0:
            raise LFGCInputError(f"RewardConfig.discount must lie in (0, 1), got {self.discount}")

    @property
    def weights(self) -> tuple[float, float, float, float, float]:
        return (self.w_collision, self.w_offroad, self.w_target, self.w_speed, self.w_szone)


@dataclass(frozen=True)
class EstimatorConfig:
    """Role estimation (eqs. (17)-(19) `eq:belief_update_orignal`-`eq:belief_update`).

    The residual is taken on the interacting vehicle's [x, v] (its y and psi are fixed by
    the longitudinal model, and the ego's own state is known exactly), with covariance
    W = diag(sigma_x^2, sigma_v^2). *choose*: sigma_x = 2 m, sigma_v = 1.5 m/s; prior 0.5/0.5
    (*paper*); identity mode transition (*paper*); a probability floor keeps the belief
    from becoming degenerate (a role once at 0 could never recover under identity M).
    """

    sigma_x: float = 2.0
    sigma_v: float = 1.5
    prior_leader: float = 0.5
    switch_probability: float = 0.0
    min_probability: float = 1e-4

    def __post_init__(self):
        require_positive("EstimatorConfig.sigma_x", self.sigma_x)
        require_positive("EstimatorConfig.sigma_v", self.sigma_v)
        require_in_range("EstimatorConfig.sigma_x", self.sigma_x, 1e-6, 1e4)
        require_in_range("EstimatorConfig.sigma_v", self.sigma_v, 1e-6, 1e4)
        require_in_range("EstimatorConfig.prior_leader", self.prior_leader, 0.0, 1.0)
        require_in_range("EstimatorConfig.switch_probability", self.switch_probability, 0.0, 1.0)
        require_in_range("EstimatorConfig.min_probability", self.min_probability, 0.0, 0.25)


@dataclass(frozen=True)
class ControllerConfig:
    """Chance-constrained MPC (eq. (22) `eq:opt_expect_reward`): epsilon (*paper*: 0.1).

    ``fine_safety_check``: also test the collision boxes of S_safe on the fine grid
    (0.1 s) between the control samples, the predictions interpolated with each step's
    constant acceleration. At 9 m/s closing speed a car moves more than its 8 m box in
    one 1 s control period, so checks at the control samples alone can miss a collision
    (measured: 5 of 1000 randomised episodes). Costs ~2 ms per step. With it the road,
    heading and lane-end parts of S_safe are tested on the same grid.

    ``stop_before_end``: the end of the acceleration lane is a wall. A candidate is
    feasible only if, from every one of its states whose footprint still reaches into
    the acceleration lane, the ego could still stop before the end by braking at
    ``emergency_decel`` (:meth:`MergeRoad.stop_overshoot`, resting point = front of the
    c-zone); otherwise a blocked merge would leave it no way but into the barrier.
    ``lane_end_commit`` says which states count as "still in the acceleration lane":
    ``"centre"`` (default) -- the ego's centre is on the acceleration-lane side of the
    marking (the lane it is in, as :meth:`MergeRoad.lane_of` assigns it); past that point
    the ego is committed to the target lane and the plan itself must clear the barrier
    (its c-zone is tested against it on the same grid). ``"footprint"`` -- any corner of
    the footprint is still in the acceleration lane (stricter: at low speed the turned
    footprint reaches back into the acceleration lane until the lane change is nearly
    complete, and the IDM case (c) then stops 6 m before the end and cannot merge).
    When no candidate is feasible, the fallback also considers emergency-stop candidates
    (the lateral plans with ``emergency_decel`` held over the horizon), see
    docs/design.md "Fallback".

    ``stop_margin`` [m] (default 0): every state's resting point must lie that far before
    the end. Tried (session 4) as room for a merge from standstill: with 10 m the
    dense-slow stress (150 episodes) merged less often (83 % vs 87 %), with 15 m 84.0 %
    vs 88.7 %: on every state it also blocks the lane change that would use the room.
    ``merge_room`` keeps the room on the waiting states only.

    ``merge_room`` [m] (*choose*: 16): the room a *waiting* ego keeps between its resting
    point (the front of its c-zone) and the lane end, so that a lane change from a
    standstill still fits when a gap opens (:func:`~lfgc_opt.controller.stop_margins`):
    the states of a candidate that are followed by lane keeping must be able to stop
    that far before the end; the states of a lane change under way need only stop
    before it (``stop_margin``). Never more than the ego can still brake for at the
    library's strongest deceleration. A preference, not a constraint (session 8): the
    step takes the best feasible candidate that keeps the room, and only if none does,
    the best feasible one (``Diagnostics.info["room_relaxed"]``); feasibility itself
    needs only ``stop_margin``.
    16 m puts the centre 20 m before the end, where change@1 from rest is feasible (from
    16 m on). Measured (sampled, 1000 episodes per family and seed, with ``road_margin``
    (0, 0)): dense_slow 88.3 / 88.8 % -> 99.6 / 99.7 %, default 97.6 / 98.8 % -> 99.5 /
    99.7 %, 0 collisions (docs/campaigns.md "Session 7"); 0 (off) restores the old stop
    point, 4-5 m before the end, from which no lane change is drivable. The refined and
    optimised variants may replace it by ``RefineConfig.merge_room`` (refined and
    optimised: None, the same 16 m).

    ``emergency_decel`` [m/s^2, > 0] (*choose*: 6.0): the braking the vehicle can be
    relied on to deliver, not the library's -4 m/s^2 level (that level is locked by the
    policy networks' fingerprint). Full ABS braking of a passenger car reaches ~8-9 m/s^2
    on dry asphalt and ~5-6 m/s^2 on wet asphalt; 6.0 is the wet-road value, and it
    equals the refiner's strongest commanded deceleration (``RefineConfig.a_bounds``), so
    a refined plan can realise the emergency stops the check assumes.

    ``hard_braking`` [m/s^2, > 0, or None to switch it off] (*choose*: 4.5): a vehicle
    whose measured longitudinal acceleration (``Observation.interacting_accel`` /
    ``environment_accel``) is below ``-hard_braking`` is braking harder than any action
    of the game (the library's strongest level is -4 m/s^2), i.e. for a reason the
    leader-follower model does not see (a car cutting in ahead of it, a jam). Whatever
    its role, it is then also predicted to keep its measured deceleration until it
    stops, and every candidate must stay clear of that prediction too (a hard part of
    S_safe, like an environment vehicle; no comfort term). Measured on the weaving
    stress family: target-lane cars braking at 8 m/s^2 in front of the merging ego
    were predicted at +2 m/s^2 by both roles, and the ego rear-ended them.

    ``replan_on_hard_braking`` (default True): the simulator (and
    :class:`~lfgc_opt.interface.MergeController`) re-plan at the next 0.1 s step when a
    vehicle starts braking harder than ``hard_braking`` between two control steps,
    instead of holding the plan until the next period: with dT = 1 s, a second of
    reaction time at highway speed costs ~25 m, more than the gaps of dense traffic.

    ``environment_braking`` [m/s^2] (default 1.0; None: ``hard_braking``): an
    *environment* vehicle measured braking harder than this gets the same hypothesis
    (keeps its deceleration until it stops). Its own prediction is constant speed (capped
    at the lane end), so any braking is unexplained by it; the game's predictions of an
    interacting vehicle brake down to -4 m/s^2, hence the higher ``hard_braking`` there.
    Measured (refined-ipopt, weaving seed 0, episodes 558 and 651): an IDM car ahead in the
    acceleration lane braked at ~2.3 m/s^2 for the lane end while the ego, behind it and
    still waiting for its gap, was planned against its constant speed and rear-ended it.

    ``abort_past_marking`` (default False): whether an abort may be chosen for its
    objective once the ego's centre is past the lane marking in a lane change under way.
    By default it is then chosen only when no continuation is feasible
    (``SampledLFGC._choosable``): such an abort is a new lane change back into the
    dead-end acceleration lane, and the s-zone penalty of a car behind in the target lane
    made it the best candidate. Measured: brief merges followed by a return and a stop at
    the wall were "successes" under the old classifier (dense_slow seed 0, episodes 16,
    63, 178, ...; weaving seed 1, episodes 44, 575).

    ``replan_on_lane_change`` (default True): likewise when a vehicle within the ego's
    reach (``lane_changes_near`` in controller.py: along the road within the distance the
    ego covers in the horizon at its speed, plus 20 m) starts moving laterally faster than
    ``PredictionConfig.lateral_speed_threshold``: its prediction follows an observed lane
    change only once observed. Measured (sampled, weaving seed 1, episode 134): a slower
    car 24 m ahead in the acceleration lane started changing into the target lane 0.1 s
    after the ego's plan; the next plan, 1 s later, found it 9 m ahead closing at 8 m/s,
    and the ego hit it.

    ``lane_end_braking`` (default False, an option): every environment vehicle in the acceleration
    lane also gets the hypothesis of braking uniformly from now to stop at the end
    (:func:`~lfgc_opt.controller.braking_hypotheses`), beside its constant-speed
    prediction capped at the wall. Measured (refined-ipopt, weaving, seed 0): an ego
    following such a car mid lane change rear-ended it twice in 1000 episodes; replacing
    the constant-speed prediction by the braking one instead removed those but had a
    recorded car behind the ego (US-101 18:352) predicted too slow and hit the ego. As
    an added hypothesis it removes both weaving collisions, keeps US-101 12/12 for the
    sampled controller, but on US-101 25:441 refined-ipopt then stops before the end and
    refined-sqp is hit by the target-lane car behind after merging (session 4): off
    until that is understood.

    ``braking_swerve`` (default False, an option): a vehicle in a main lane measured
    braking harder than ``hard_braking`` (``environment_braking`` for environment
    vehicles) is also predicted braking the same way at the centre of the lane beside it towards the
    acceleration lane (:func:`~lfgc_opt.controller.braking_hypotheses`): a car braking that
    hard may be about to change lanes. Measured (sampled, weaving seed 0, episode 273): a
    target-lane car braked from 25 to 13 m/s ahead of the nearly merged ego, the ego turned
    back into the acceleration lane to pass it there, and the car cut into that lane and
    hit the ego's side. Off: the extra rows made 5.6 % of the weaving steps fall back
    (0.6 % without) and episode 380 of the same campaign collided in the fallback
    instead; episode 273 is fixed by the abort@1 rule of ``SampledLFGC._choosable``
    (docs/design.md, "Traffic the model does not see coming").

    ``cut_in`` [m/s] (default None, an option): every environment vehicle ahead of the
    ego in the acceleration lane that is not observed moving sideways also gets the
    hypothesis of changing into the target lane from now at this lateral speed and its
    observed speed (:func:`~lfgc_opt.controller.braking_hypotheses`; a hard constraint,
    no comfort term): a slower car ahead in a lane that ends has to merge too, and may
    do so without looking (the weaving family's cut-ins, docs/optimised.md). Measured
    (session 10, 1.0 m/s, weaving, 1000 episodes per run): the optimised variant
    99.2 / 99.6 % success on seeds 0 / 1 with 1 + 1 collisions (without: 99.6 / 99.6 %,
    2 + 2; episodes 287 and 134 no longer collide, 100 and 599 still do); the sampled
    controller on seed 0 99.0 % (without: 99.5 %), 0 collisions either way. Off here:
    it costs the sampled controller success without a collision to remove. The
    optimised variant sets its own (``OptimisedConfig.cut_in`` = 1.0): the same US-101
    (12/12) and SUMO (6/8) outcomes, and no other family has such cars.

    ``terminal_lane_change`` (default False, an option): a terminal condition of the MPC,
    used as a preference among the feasible candidates
    (:func:`~lfgc_opt.controller.lane_change_completable`): a lane change still under way
    at the end of the horizon must be completable beside the target-lane traffic
    (constant speeds beyond the horizon); with ``terminal_waiting`` also a candidate
    still waiting in the acceleration lane must end beside a free stretch of the target
    lane. Aimed at the postponement of a lane change planned for the last control period
    beside a car driving alongside (only its first second is inside the horizon;
    dense_slow seed 0, episode 32 rode beside a car for 12 s and stopped at the lane end).
    Off: with ``terminal_waiting`` the paper's IDM cases (b) and (c) no longer merge;
    without it, no gain on dense_slow and one more weaving collision (measured numbers in
    docs/design.md). The optimised variant sets both on for itself
    (``OptimisedConfig.terminal``, session 11; docs/optimised.md).

    ``hold_speed_ahead`` (default False, an option): every interacting vehicle ahead of
    the ego in a main lane is also predicted holding its measured speed
    (:func:`~lfgc_opt.controller.braking_hypotheses`; a hard constraint, no comfort
    term). Why: both role-conditioned predictions of a game driver accelerate towards the
    speed limit, while a car ahead may simply hold its speed (the campaigns' constant-
    speed drivers, an IDM driver behind its own leader); a plan that follows such a car
    closely is then feasible only under the game's prediction (optimised variant with
    the terminal condition, dense_slow seed 0, episode 787: merged 3.2 m/s faster than
    the car 8.5 m ahead, which held 11 m/s, and rear-ended it). Off for the sampled
    controller; the optimised variant sets its own (``OptimisedConfig.hold_speed_ahead``).

    ``abort_from_target_lane`` (default True, the paper's aborts): whether an abort of a
    lane change under way may be chosen like any other feasible candidate when it would
    begin with the ego's footprint wholly in the target lane (its centre at least the
    footprint's half width past the marking at t = j dT for ``abort@j``,
    :meth:`~lfgc_opt.controller.SampledLFGC.late_aborts`). Such an "abort" is a whole
    lane change back into the dead-end acceleration lane, and its bookkeeping counts the
    ego in the acceleration lane again from there on, so the next plan starts with a
    settle back down. Off: such an abort is chosen only if no other feasible candidate
    exists (``SampledLFGC._choosable``); it stays a candidate, because at a crawl an
    abort (tied to the travelled distance) is the only way to stop mid lane change
    without driving sideways -- as a hard exclusion the optimised variant's weaving
    seed 0, episode 100 ended in an infeasible (sideways) motion. Measured (optimised
    variant, weaving seed 1, episode 899): every continuation was infeasible behind a car
    braking hard ahead, the escape ``abort@1`` began at y = 3.64 m, the next plan turned
    the ego back down to y = 2.19 m beside that car as it cut into the acceleration lane,
    and they collided; with the rule the step takes ``abort@0`` (y = 2.11 m, the
    footprint still over the marking) and the ego merges at 9.7 s. On for the sampled and
    refined controllers (their campaigns, replays and SUMO runs were validated with it;
    off, their 20 stress / default campaigns of session 12 gave the same success counts
    or one more, 0 collisions, and US-101 36/36, docs/optimised.md "Session 12"); the
    optimised variant sets its own (``OptimisedConfig.abort_from_target_lane`` = False).
    """

    epsilon: float = 0.1
    fine_safety_check: bool = True
    stop_before_end: bool = True
    emergency_decel: float = 6.0
    lane_end_commit: str = "centre"
    stop_margin: float = 0.0
    merge_room: float = 16.0
    hard_braking: float | None = 4.5
    environment_braking: float | None = 1.0
    replan_on_hard_braking: bool = True
    replan_on_lane_change: bool = True
    abort_past_marking: bool = False
    lane_end_braking: bool = False
    braking_swerve: bool = False
    cut_in: float | None = None
    terminal_lane_change: bool = False
    terminal_waiting: bool = False
    hold_speed_ahead: bool = False
    abort_from_target_lane: bool = True

    def __post_init__(self):
        require_in_range("ControllerConfig.epsilon", self.epsilon, 0.0, 1.0)
        require_bool("ControllerConfig.fine_safety_check", self.fine_safety_check)
        require_in_range("ControllerConfig.emergency_decel", self.emergency_decel, 0.5, 15.0)
        require_in_range("ControllerConfig.stop_margin", self.stop_margin, 0.0, 50.0)
        require_in_range("ControllerConfig.merge_room", self.merge_room, 0.0, 100.0)
        require_choice("ControllerConfig.lane_end_commit", self.lane_end_commit,
                       ("centre", "footprint"))
        if self.hard_braking is not None:
            require_in_range("ControllerConfig.hard_braking", self.hard_braking, 0.1, 20.0)
        if self.environment_braking is not None:
            require_in_range("ControllerConfig.environment_braking", self.environment_braking,
                             0.1, 20.0)
        require_bool("ControllerConfig.replan_on_hard_braking", self.replan_on_hard_braking)
        require_bool("ControllerConfig.replan_on_lane_change", self.replan_on_lane_change)
        require_bool("ControllerConfig.abort_past_marking", self.abort_past_marking)
        require_bool("ControllerConfig.lane_end_braking", self.lane_end_braking)
        require_bool("ControllerConfig.braking_swerve", self.braking_swerve)
        if self.cut_in is not None:
            require_in_range("ControllerConfig.cut_in", self.cut_in, 0.05, 5.0)
        require_bool("ControllerConfig.terminal_lane_change", self.terminal_lane_change)
        require_bool("ControllerConfig.terminal_waiting", self.terminal_waiting)
        require_bool("ControllerConfig.hold_speed_ahead", self.hold_speed_ahead)
        require_bool("ControllerConfig.abort_from_target_lane", self.abort_from_target_lane)


@dataclass(frozen=True)
class PredictionConfig:
    """Lateral motion of the other vehicles in the controller's predictions.

    The paper's highway vehicles keep their lateral position (eq. (4) `eqn:double_int`). A
    vehicle whose observed lateral velocity |v sin(psi)| exceeds ``lateral_speed_threshold``
    is predicted to be changing lanes: it keeps that lateral velocity until it reaches the
    centre of the next lane in its direction of motion and is held there
    (:func:`lfgc_opt.controller.predict_lateral`); below the threshold its lateral
    position is held as in the paper.

    *choose*: 0.5 m/s. On the 12 shared US-101 merges, samples with a measured lateral
    speed (finite difference of y) below 0.1 m/s have |v sin(psi)| below 0.31 m/s in 99 %
    and below 0.50 m/s in 99.9 % of the samples (recorded heading noise of +-0.02 rad at
    11-25 m/s); a lane change moves at ~1 m/s (3.7 m in 3-4 s).

    ``car_following`` (default False, beyond the paper): the game is played per pair
    (ego, k) and does not see the vehicle ahead of k; its leader role predicts k at up to
    +2 m/s^2 even with a car a few metres ahead of it, and the ego then finds no safe
    slot behind k that k could not take itself (measured in the outside simulator of
    docs/integration.md and on the default campaign family). With it, k's predicted
    acceleration of each step is capped by the car-following guard of the simulated game
    drivers (:class:`lfgc_opt.drivers.GameDriver`: IDM with ``car_following_T``, s0 = 2 m,
    no desired speed, applied when it brakes) towards the nearest observed vehicle ahead
    of k in k's lane (other than the ego, which the game handles), predicted at constant
    speed. Off because it did not pay on the campaign families (1000 episodes, seed 0,
    sampled, session 4): default 97.3 % vs 97.7 % success, dense_slow 87.6 % vs 89.0 %,
    weaving 98.1 % with 1 collision vs 99.1 % with none -- the slots it opens behind k
    are also the ones k's own leader closes, which the constant-speed leader misses.
    """

    lateral_speed_threshold: float = 0.5
    car_following: bool = False
    car_following_T: float = 0.5

    def __post_init__(self):
        require_nonnegative("PredictionConfig.lateral_speed_threshold",
                            self.lateral_speed_threshold)
        require_bool("PredictionConfig.car_following", self.car_following)
        require_in_range("PredictionConfig.car_following_T", self.car_following_T, 0.0, 10.0)


@dataclass(frozen=True)
class RoleProbeConfig:
    """Making the roles observable when they cannot be told apart (beyond the paper).

    A vehicle *alongside* the ego (their s-zones overlap longitudinally) whose belief is
    ambiguous (both roles at least ``ambiguity``) and did not move by ``stuck`` or more
    at this step's update although neither role predicted its last motion (the smaller
    of the two roles' residuals max(|dx| / sigma_x, |dv| / sigma_v) is at least
    ``unexplained``), while the role-conditioned predictions under the plan the ego would
    take coincide (separation below ``min_separation``), for ``persist`` consecutive
    control steps, cannot be identified by waiting: both the driver and the ego may wait
    for each other until the lane end. The controller then takes (and keeps taking while
    the vehicle stays alongside with an ambiguous belief), among the feasible candidates
    (safe under both roles by the chance constraint) whose objective is at most
    ``max_cost`` below the best:

    - the one under which the two roles' predictions differ most, if one reaches
      ``min_separation`` (the separation of a candidate is max over the horizon of
      max(|x_L - x_F| / sigma_x, |v_L - v_F| / sigma_v), the estimator's units of
      :class:`EstimatorConfig`, capped at ``cap`` per vehicle, summed over the ambiguous
      vehicles);
    - otherwise (no safe plan separates the roles' predictions, e.g. both predict the
      same acceleration alongside) the one with the highest speed after two control
      periods: a clear speed-up that takes the ego out from alongside, after which a
      yielding driver falls back and a leader keeps up, so the roles separate. A
      vehicle that does not fall back by ``fall_back`` relative to the ego over a
      speed-up period is taken as not yielding and is not probed again (the ego returns
      to its normal choice, e.g. merging behind it).

    *choose*: 0.2, 0.05, ``unexplained`` = 1.0, ``persist`` = 3 (a driver limited by its
    car-following guard or a game driver between roles also looks ambiguous for a step
    or two; probing then costs lane length the ego needs), ``min_separation`` = 1.0 (one standard
    deviation), ``max_cost`` = 5.0 (one step's lane-distance reward w_target), ``cap`` =
    3.0, ``fall_back`` = 0.5 m (a +2 m/s^2 speed-up gains 1 m in the first second on a
    driver that keeps its speed). ``enabled = False`` restores the paper's choice.
    """

    enabled: bool = True
    ambiguity: float = 0.2
    stuck: float = 0.05
    unexplained: float = 1.0
    persist: int = 3
    fall_back: float = 0.5
    min_separation: float = 1.0
    max_cost: float = 5.0
    cap: float = 3.0

    def __post_init__(self):
        require_in_range("RoleProbeConfig.ambiguity", self.ambiguity, 0.0, 0.5)
        require_in_range("RoleProbeConfig.stuck", self.stuck, 0.0, 1.0)
        require_nonnegative("RoleProbeConfig.min_separation", self.min_separation)
        require_nonnegative("RoleProbeConfig.unexplained", self.unexplained)
        require_nonnegative("RoleProbeConfig.fall_back", self.fall_back)
        if not isinstance(self.persist, int) or self.persist < 1:
            raise LFGCInputError(
                f"RoleProbeConfig.persist must be a positive integer, got {self.persist!r}")
        require_nonnegative("RoleProbeConfig.max_cost", self.max_cost)
        require_positive("RoleProbeConfig.cap", self.cap)


DESIRED_SPEED_RULES = ("traffic", "fixed")


@dataclass(frozen=True)
class DesiredSpeedConfig:
    """The ego's desired speed v_des in r4 of its own objective (eq. (3) `eq:reward`), set at every
    control step from what the ego observes (:func:`lfgc_opt.controller.desired_speed`).

    - ``rule = "traffic"`` (default): v_des = min(v_free, v_traffic), with v_free =
      ``RewardConfig.ego_desired_speed`` (25 m/s, the speed on a free road, i.e. the
      speed limit of the built-in scenarios) and v_traffic the median longitudinal speed
      v cos(psi) of the vehicles observed in the target lane (interacting and
      environment, i.e. those around the gap the ego heads for) whose centre lies within
      ``traffic_range`` of the ego's; v_free if there is none. Re-evaluated at every step,
      so a stream that speeds up or slows down is followed (a value frozen at t = 0 from
      a slow stream makes the ego crawl). A merging car matches the traffic rather than
      racing it: an ego rewarded for 25 m/s next to a 12 m/s stream accelerates past the
      gaps it should take and reaches the lane end too fast;
    - ``rule = "fixed"``: v_des = v_free at every step (the paper's fixed weighting, for
      ablations).

    The other vehicles' game (and the networks trained on it) keeps predicting the ego
    with ``RewardConfig.ego_desired_speed``: the rule changes what the ego wants, not how
    the drivers model it. *choose*: 100 m (the range of the interacting-vehicle search in
    recorded traffic and ~4 s of travel).
    """

    rule: str = "traffic"
    traffic_range: float = 100.0

    def __post_init__(self):
        if self.rule not in DESIRED_SPEED_RULES:
            raise LFGCInputError(
                f"DesiredSpeedConfig.rule must be one of {DESIRED_SPEED_RULES}, got "
                f"{self.rule!r}")
        require_positive("DesiredSpeedConfig.traffic_range", self.traffic_range)


@dataclass(frozen=True)
class LFGCConfig:
    """Everything the controller and the game need, composed from the parts above."""

    library: LibraryConfig = field(default_factory=LibraryConfig)
    reward: RewardConfig = field(default_factory=RewardConfig)
    geometry: VehicleGeometry = field(default_factory=VehicleGeometry)
    estimator: EstimatorConfig = field(default_factory=EstimatorConfig)
    controller: ControllerConfig = field(default_factory=ControllerConfig)
    prediction: PredictionConfig = field(default_factory=PredictionConfig)
    desired_speed: DesiredSpeedConfig = field(default_factory=DesiredSpeedConfig)
    probe: RoleProbeConfig = field(default_factory=RoleProbeConfig)

    def __post_init__(self):
        for name, kind in (("library", LibraryConfig), ("reward", RewardConfig),
                           ("geometry", VehicleGeometry), ("estimator", EstimatorConfig),
                           ("controller", ControllerConfig),
                           ("prediction", PredictionConfig),
                           ("desired_speed", DesiredSpeedConfig), ("probe", RoleProbeConfig)):
            value = getattr(self, name)
            if not isinstance(value, kind):
                raise LFGCInputError(f"LFGCConfig.{name} must be a {kind.__name__}, got "
                                     f"{fmt(value)}")


@dataclass(frozen=True)
class RefineConfig:
    """Parameters of the refinement NLP (all *choose*; SI units).

    Grid: ``dt_ctrl`` control-knot spacing (a multiple of ``dt_fine`` dividing ``dT``);
    ``path_samples``: path constraints on the ``"knots"`` (default) or on ``"all"`` fine
    samples. Bounds: ``a_bounds`` (wider than the library levels -4..+2 so that
    jerk-limited ramps can still realise the sampled plan's braking), ``delta_max``,
    ``steer_rate_max``, ``jerk_max`` (a firm limit; comfort comes from the cost),
    ``psi_max`` (keeps cos(psi) > 0 in the extents).
    Cost weights: tracking ``w_x, w_y, w_v, w_psi`` (per m^2, (m/s)^2, rad^2 and second
    of horizon), ``w_handover`` (extra tracking of x, y, v at t = dT, off by default),
    comfort ``w_acc, w_jerk, w_steer, w_steer_rate, w_lat_acc, w_lat_jerk`` and
    ``w_progress`` (per metre travelled). Safety: ``axis_scale`` (m, m) normalises the
    longitudinal / lateral margins when the separating axis is chosen;
    ``buffer_lon``/``buffer_lat`` are added to the separation constraints (relaxed to the
    reference's own margin when smaller); ``lane_end_margin`` widens the lane-end mask;
    ``lane_tol`` is the lateral tolerance around the target-lane centre once the lane
    change is complete; ``role_threshold`` (None -> epsilon / m) selects the roles kept as
    hard constraints. Budget: ``time_budget`` wall-clock seconds per solve (also IPOPT's
    max_cpu_time / max_wall_time), ``max_iter_ipopt``, ``max_iter_sqp``, ``max_iter_qp``
    (qrqp); ``accept_iteration_limit`` accepts an sqpmethod iterate at its iteration limit
    (it is still verified). Verification tolerances: ``dyn_tol`` on the returned
    trajectory re-integrated with ``euler_step``, ``defect_tol`` on the NLP's
    multiple-shooting nodes, ``feas_tol`` on the NLP constraints at the solution,
    ``bound_tol`` on bounds.

    ``merge_room`` [m] (default None: the configuration's ``ControllerConfig.merge_room``,
    16 m; a number replaces it): the merge room of the refined variants' sampled stage
    and verification. The NLP carries the stop-before-the-end rule with the same
    per-state margins (the "rest" path row, :meth:`TrajectoryRefiner._resting_point_bound`),
    so a refined plan keeps the room the sampled plan keeps. Session 7 kept it at 0 for
    the refined variants because, without that row, the verification rejected 2-6 % of
    the refined plans for overshooting the rule and one stress episode collided (weaving
    seed 0, episode 915); with the row both are gone (docs/campaigns.md "Session 8").
    The optimised variant keeps it too since session 9
    (:func:`lfgc_opt.refine.optimised._gap_refine_config`; with 0 it collided in 2 of 100
    dense_slow episodes, docs/optimised.md), with the room a preference among its
    outcomes as in the sampled step.
    """

    dt_ctrl: float = 0.2
    a_bounds: tuple[float, float] = (-6.0, 3.0)
    delta_max: float = 0.3
    steer_rate_max: float = 0.3
    jerk_max: float = 10.0
    psi_max: float = 1.0
    w_x: float = 0.3
    w_y: float = 10.0
    w_v: float = 0.5
    w_psi: float = 50.0
    w_handover: tuple[float, float, float] = (0.0, 0.0, 0.0)
    w_acc: float = 0.1
    w_jerk: float = 0.3
    w_steer: float = 1.0
    w_steer_rate: float = 50.0
    w_lat_acc: float = 0.5
    w_lat_jerk: float = 0.3
    w_progress: float = 0.05
    axis_scale: tuple[float, float] = (4.0, 0.4)
    path_samples: str = "knots"
    buffer_lon: float = 0.3
    buffer_lat: float = 0.05
    lane_end_margin: float = 10.0
    lane_tol: float = 0.15
    role_threshold: float | None = None
    time_budget: float = 0.05
    max_iter_ipopt: int = 40
    max_iter_sqp: int = 10
    max_iter_qp: int = 50
    accept_iteration_limit: bool = False
    dyn_tol: float = 1e-6
    defect_tol: float = 1e-4
    feas_tol: float = 1e-5
    bound_tol: float = 1e-6
    merge_room: float | None = None

    def __post_init__(self):
        require_positive("RefineConfig.dt_ctrl", self.dt_ctrl)
        if self.merge_room is not None:
            require_in_range("RefineConfig.merge_room", self.merge_room, 0.0, 100.0)
        if not self.a_bounds[0] < 0 < self.a_bounds[1]:
            raise LFGCInputError(f"RefineConfig.a_bounds must bracket 0, got {self.a_bounds}")
        for name in ("delta_max", "steer_rate_max", "jerk_max", "psi_max", "time_budget",
                     "lane_tol", "lane_end_margin", "dyn_tol", "defect_tol", "feas_tol",
                     "bound_tol"):
            require_positive(f"RefineConfig.{name}", getattr(self, name))
        for name in ("w_x", "w_y", "w_v", "w_psi", "w_acc", "w_jerk", "w_steer",
                     "w_steer_rate", "w_lat_acc", "w_lat_jerk", "w_progress", "buffer_lon",
                     "buffer_lat"):
            if not getattr(self, name) >= 0:
                raise LFGCInputError(f"RefineConfig.{name} must be >= 0, got {getattr(self, name)}")
        require_choice("RefineConfig.path_samples", self.path_samples, ("all", "knots"))
        if len(self.w_handover) != 3 or min(self.w_handover) < 0:
            raise LFGCInputError(f"RefineConfig.w_handover must be 3 weights >= 0, "
                                 f"got {self.w_handover}")
        if len(self.axis_scale) != 2 or min(self.axis_scale) <= 0:
            raise LFGCInputError(f"RefineConfig.axis_scale must be 2 lengths > 0, "
                                 f"got {self.axis_scale}")
        for name in ("max_iter_ipopt", "max_iter_sqp", "max_iter_qp"):
            if not isinstance(getattr(self, name), int) or getattr(self, name) < 0:
                raise LFGCInputError(f"RefineConfig.{name} must be an integer >= 0")
