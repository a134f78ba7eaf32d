"""Recorded merges (US-101, NGSIM / CommonRoad) as simulator scenarios (paper Sec. V-C).

:func:`replay_setup` turns a :class:`~lfgc_opt.data.tracks.ReplayScenario` into a
:class:`ReplaySetup`: the :class:`~lfgc_opt.sim.simulator.Scenario` (recorded vehicles as
``replay`` drivers, the road of the recording), the human's recorded ego track and
merge time, and the configuration of the replay. A recorded ego that starts past
``MID_LC_FRACTION`` of the lane width starts mid-lane-change
(``Scenario.ego_lc_elapsed``: the simulator gives the controller that lane-change state
at the first step). :mod:`lfgc_opt.experiments.replay_experiment` runs the replays.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import numpy as np

from ..config import LFGCConfig
from ..controller import Observation
from ..data.tracks import ReplayScenario, Track
from ..road import MergeRoad
from ..sim.simulator import Scenario, VehicleSpec
from ..trajectories import LANE, LC_ELAPSED

TARGET_LANE_ID = 5  #: NGSIM id of the target lane
N_MAIN_LANES = 5  #: main lanes of US-101 (MergeRoad lanes 1..5 = NGSIM lanes 5..1)
MID_LC_FRACTION = 0.25  #: y0 / lane_width above which the ego starts mid-lane-change
DEFAULT_PERIOD = "US-101 (CommonRoad)"


# --------------------------------------------------------------------------------------
# tracks and scenario conversion
# --------------------------------------------------------------------------------------
@dataclass(frozen=True)
class ReplayTrack:
    """A recorded trajectory re-timed to the episode: ``t`` in s from the window start.

    The object :class:`~lfgc_opt.sim.simulator.VehicleSpec` ``track`` expects (1-D arrays
    ``t, x, y, v, psi``). ``t_first`` / ``t_last`` are the first / last *recorded* times
    (a sample prepended by backward extrapolation is not recorded data).
    """

    vehicle_id: int
    t: np.ndarray
    x: np.ndarray
    y: np.ndarray
    v: np.ndarray
    psi: np.ndarray
    length: float
    width: float
    t_first: float
    t_last: float

    def state_at(self, t: float) -> np.ndarray:
        """[x, y, v, psi] at time ``t`` (linear interpolation, clamped)."""
        return np.array([np.interp(t, self.t, a) for a in (self.x, self.y, self.v, self.psi)])


def _episode_track(track: Track, t0: float) -> ReplayTrack:
    t = np.asarray(track.t, dtype=float) - t0
    x, y, v, psi = (np.asarray(a, dtype=float) for a in (track.x, track.y, track.v, track.psi))
    t_first, t_last = float(t[0]), float(t[-1])
    if t_first > 1e-9:
        # enters after the window start: constant-velocity backward extrapolation, one sample
        # at t = 0 (np.interp between it and the first sample is exactly that motion)
        x = np.r_[x[0] - v[0] * np.cos(psi[0]) * t_first, x]
        y = np.r_[y[0] - v[0] * np.sin(psi[0]) * t_first, y]
        v, psi, t = np.r_[v[0], v], np.r_[psi[0], psi], np.r_[0.0, t]
    return ReplayTrack(
        vehicle_id=int(track.vehicle_id), t=t, x=x, y=y, v=np.maximum(v, 0.0), psi=psi,
        length=float(track.length), width=float(track.width), t_first=t_first, t_last=t_last,
    )


def lane_change_elapsed(y0: float, lane_width: float, T_lc: float) -> float:
    """Time into a standard lane change at which the lateral offset is ``y0``.

    The library's lane change is a rest-to-rest quintic over ``T_lc``; its lateral fraction
    is ``f(s) = 10 s^3 - 15 s^4 + 6 s^5`` at ``s = t / T_lc``. Returns ``s* T_lc`` with
    ``f(s*) = y0 / lane_width`` (fraction clipped to [0, 1]), capped at ``2 T_lc / 3`` so
    that at least a third of the lane change remains.
    """
    f = float(np.clip(y0 / lane_width, 0.0, 1.0))
    lo, hi = 0.0, 1.0
    for _ in range(60):  # bisection: f is monotone on [0, 1]
        mid = 0.5 * (lo + hi)
        if mid**3 * (10 - 15 * mid + 6 * mid**2) < f:
            lo = mid
        else:
            hi = mid
    return float(min(0.5 * (lo + hi), 2.0 / 3.0) * T_lc)


@dataclass(frozen=True)
class ReplaySetup:
    """Everything a replay needs besides the controller.

    ``scenario`` for :func:`~lfgc_opt.sim.simulator.run_episode`; ``cfg`` the configuration
    (as given: no per-replay adaptation); ``ego_lc_elapsed`` the elapsed
    lane-change time the ego starts with (``None``: lane keeping in the merge lane);
    ``human`` the human's recorded trajectory (the reference); ``human_merge_time`` the
    recorded merge frame in s from the window start; ``tracks`` every replayed vehicle.
    """

    replay: ReplayScenario
    scenario: Scenario
    cfg: LFGCConfig
    ego_lc_elapsed: float | None
    human: ReplayTrack
    human_merge_time: float | None
    tracks: dict = field(default_factory=dict)  # vehicle id -> ReplayTrack
    interacting_ids: tuple = ()


def replay_road(rs: ReplayScenario) -> MergeRoad:
    """The replay's MergeRoad: recorded lane width and merge-lane end, five main lanes."""
    return MergeRoad(lane_width=float(rs.road.lane_width), n_main_lanes=N_MAIN_LANES,
                     accel_lane_end=float(rs.road.merge_lane_end_x))


def replay_setup(rs: ReplayScenario, cfg: LFGCConfig | None = None, *,
                 mid_lane_change: bool | str = "auto") -> ReplaySetup:
    """Turn a recorded merge into a closed-loop scenario (see the module docstring).

    The configuration is used as given (the desired speed follows the observed traffic
    through the controller's own rule, :class:`~lfgc_opt.config.DesiredSpeedConfig`).
    ``mid_lane_change``: ``"auto"`` (start mid-lane-change when ``y0 > 0.25 lane_width``),
    ``True`` or ``False``. Raises :class:`~lfgc_opt.validation.LFGCInputError` for an
    impossible scenario (e.g. the ego starts past the merge-lane end).
    """
    cfg = cfg or LFGCConfig()
    road = replay_road(rs)
    t0 = rs.frame_start * rs.dt
    human = _episode_track(rs.ego, t0)
    x0, y0, v0, psi0 = (float(a[0]) for a in (rs.ego.x, rs.ego.y, rs.ego.v, rs.ego.psi))
    if mid_lane_change == "auto":
        mid = y0 > MID_LC_FRACTION * road.lane_width
    else:
        mid = bool(mid_lane_change)
    e0 = lane_change_elapsed(y0, road.lane_width, cfg.library.T_lc) if mid else None

    inter_ids = tuple(int(tr.vehicle_id) for tr in rs.interacting)
    specs, tracks = [], {}
    for tr, interacting in [(t, True) for t in rs.interacting] + [(t, False)
                                                                   for t in rs.environment]:
        et = _episode_track(tr, t0)
        tracks[et.vehicle_id] = et
        specs.append(VehicleSpec(
            vehicle_id=et.vehicle_id, x=float(et.x[0]), v=float(et.v[0]), driver="replay",
            interacting=interacting, y=float(et.y[0]),
            length=et.length if et.length > 0 else None,
            width=et.width if et.width > 0 else None, track=et,
        ))
    duration = round((rs.frame_end - rs.frame_start) * rs.dt, 6)
    scenario = Scenario(
        name=rs.name, ego_x=x0, ego_v=max(v0, 0.0), vehicles=tuple(specs), road=road,
        duration=duration, ego_y=y0, ego_psi=psi0, ego_lc_elapsed=e0,
    )
    t_human = None if rs.human_merge_frame is None else (rs.human_merge_frame
                                                          - rs.frame_start) * rs.dt
    return ReplaySetup(replay=rs, scenario=scenario, cfg=cfg, ego_lc_elapsed=e0, human=human,
                       human_merge_time=t_human, tracks=tracks, interacting_ids=inter_ids)


def replay_to_scenario(rs: ReplayScenario, cfg: LFGCConfig | None = None, **kwargs) -> Scenario:
    """The simulator :class:`~lfgc_opt.sim.simulator.Scenario` of a recorded merge
    (:func:`replay_setup` ``.scenario``; ``kwargs`` go there)."""
    return replay_setup(rs, cfg, **kwargs).scenario


# --------------------------------------------------------------------------------------
# controllers
# --------------------------------------------------------------------------------------
class MidLaneChangeStart:
    """Wraps a controller so that the ego starts ``elapsed`` seconds into a lane change.

    Superseded by ``Scenario.ego_lc_elapsed`` (the simulator does the same for every
    controller; kept for callers of the flat layout). On a scenario that sets
    ``ego_lc_elapsed`` the wrapper changes nothing.

    On the first step of an episode the observed planning state gets
    ``lc_elapsed = elapsed`` and ``lane = 0`` (merge lane as origin); the plan the inner
    controller returns then continues that lane change and the simulator adopts its states,
    so from the second step on the world and the controller agree. Everything else is
    delegated.
    """

    def __init__(self, inner, elapsed: float):
        self.inner = inner
        self.elapsed = float(elapsed)
        self._first = True

    def __getattr__(self, name):
        return getattr(self.inner, name)

    @property
    def name(self) -> str:
        return getattr(self.inner, "name", type(self.inner).__name__)

    def reset(self) -> None:
        self._first = True
        self.inner.reset()

    def step(self, obs: Observation):
        if self._first:
            self._first = False
            ego = obs.ego.copy()
            if ego[LC_ELAPSED] < 0 and round(ego[LANE]) == 0:
                ego[LC_ELAPSED] = self.elapsed
                ego[LANE] = 0.0
                obs = dataclasses.replace(obs, ego=ego)
        return self.inner.step(obs)
