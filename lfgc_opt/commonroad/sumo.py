"""Reactive traffic with SUMO: the LFGC in CommonRoad interactive scenarios (issue #11, part 3).

``commonroad-sumo``'s :class:`InteractiveSumoSimulationWithMotionPlanner` runs SUMO at the
scenario's 0.1 s and calls a motion planner; here the planner is the LFGC. Every control
period (``LibraryConfig.dT``, 10 SUMO steps) the controller plans from its own planning
state (the one its previous plan reached) and the observed vehicles; the ego then follows
the plan's fine-grid states (0.1 s) for one period, exactly as in the project's simulator.
SUMO moves every other vehicle with its car-following and lane-change models and reacts
to the ego, which is inserted into SUMO as a 5 x 2 m vehicle that is moved to the planned
states.

Shared with the other two paths: the scenario's lanelet network is converted by
:func:`lfgc_opt.data.commonroad.read_commonroad`, the task (target lane, interacting
vehicles by :func:`lfgc_opt.data.replay.select_interacting` at the initial time step,
configuration rules, controller and predictor) by
:func:`lfgc_opt.commonroad.problems.planning_tasks` and
:func:`lfgc_opt.experiments.replay_experiment.replay_setup`.

Facts about the packages that are handled here (see the data README):

- routes with the same edge twice in a row (``"16 16"``) are rejected by SUMO 1.28: the
  copy of ``*.vehicles.rou.xml`` collapses repeated consecutive edges (counted in the row);
- the ego is inserted at speed 0 and ``setSpeed`` obeys SUMO's acceleration limits, so
  the ego's speed mode is set to 0 (follow ``setSpeed`` exactly) at every step, and the
  difference between SUMO's ego speed and the planned speed is recorded
  (``sumo_ego_speed_error_max``);
- (not in the README) SUMO refuses to insert vehicles whose recorded gap is unsafe for
  its car-following model, so the copy sets ``insertionChecks="none"`` on every vehicle;
  vehicles still waiting for insertion after the first steps are counted
  (``sumo_pending``);
- ``SumoProject.from_folder`` takes the config name from the folder name and SUMO writes
  output files into the folder: every run works on a temporary copy of the folder under
  its original name;
- the ``sumo`` binary must be found: ``SUMO_HOME`` is set from the ``eclipse-sumo``
  package when it is missing and its ``bin`` is put on ``PATH``.

Outcomes are the project's physical classes (:func:`lfgc_opt.sim.simulator.classify_step`):
the first vehicle / barrier contact, infeasible motion (:mod:`lfgc_opt.motion`) or road
departure of the executed motion decides; else a merge is a success and an unmerged ego
at the end of the run fails to merge (``stopped_at_lane_end`` / ``time_limit``).

Observation delay: when the planner is called at step k, commonroad-sumo has synchronised
the other vehicles up to step k - 1; their states are extrapolated by one step at constant
velocity.

Size (~920 lines): the optional SUMO path (commonroad-sumo planner, scenario
preparation, metrics incl. the new follower's counterfactual, the non-reactive replay
beside it, CSV/JSON/plots); kept apart from the core, imported only with the extra.
"""

from __future__ import annotations

import math
import os
import re
import shutil
import sys
import tempfile
import time
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

from ..config import LFGCConfig
from ..controller import Observation
from ..reporting import write_json, write_text
from ..reward import boxes_overlap
from ..stats import median_p90
from ..trajectories import LANE, LC_ELAPSED, X, Y, initial_ego_state

__all__ = [
    "CounterfactualSumoPlanner",
    "LFGCSumoPlanner",
    "ScriptedSumoPlanner",
    "follower_counterfactual",
    "ensure_sumo_on_path",
    "prepare_folder",
    "run_interactive",
    "run_sumo_scenario",
]

TAIL_S = 5.0  #: simulated time after the merge (the new follower's reaction) [s]
MAX_STEPS = 600  #: cap of a reactive run (60 s) when neither merge nor lane end ends it
INVALID = 1e6  #: |position| above this is SUMO's "not inserted" placeholder


def ensure_sumo_on_path() -> str:
    """Make sure the ``sumo`` binary is found (``SUMO_HOME`` and ``PATH``); returns it.

    Looked up on ``PATH``, else under ``$SUMO_HOME/bin``, the eclipse-sumo package and the
    running interpreter's ``bin`` (a venv used without activating it). A ``SUMO_HOME``
    without a ``bin/sumo`` (the sumo-data package sets one to its data folder) is
    replaced by the eclipse-sumo package's."""
    exe = shutil.which("sumo")
    if exe:
        os.environ.setdefault("SUMO_HOME", str(Path(exe).resolve().parents[1]))
        return exe
    homes = [os.environ.get("SUMO_HOME")]
    try:
        import sumo  # eclipse-sumo wheel

        homes.append(sumo.SUMO_HOME)
    except Exception:  # noqa: BLE001 - reported below if nothing is found
        pass
    for home in filter(None, homes):
        if (Path(home) / "bin" / "sumo").is_file():
            os.environ["SUMO_HOME"] = str(home)
            os.environ["PATH"] = (str(Path(home) / "bin") + os.pathsep
                                  + os.environ.get("PATH", ""))
            break
    else:
        venv_bin = Path(sys.executable).parent
        if (venv_bin / "sumo").is_file():
            os.environ["PATH"] = str(venv_bin) + os.pathsep + os.environ.get("PATH", "")
    exe = shutil.which("sumo")
    if not exe:
        raise RuntimeError(f"no sumo binary on PATH or under SUMO_HOME (tried {homes}); "
                           "install the extra [sumo] (eclipse-sumo)")
    return exe


def _dedup_edges(match) -> str:
    edges = match.group(1).split()
    kept = [e for i, e in enumerate(edges) if i == 0 or e != edges[i - 1]]
    return f'edges="{" ".join(kept)}"'


def prepare_folder(src, dst_root, insertion_checks: str | None = "none") -> tuple[Path, int]:
    """Copy an interactive scenario folder to ``dst_root/<its name>``, collapse repeated
    consecutive route edges and (``insertion_checks="none"``) let SUMO insert every
    recorded vehicle at its recorded position and speed: with SUMO's default insertion
    checks the congested NGSIM gaps count as unsafe and, e.g. in US101-23, 20 of 57
    vehicles (among them all three interacting ones) wait upstream instead of appearing.
    Returns ``(copy, number of routes changed)``."""
    src = Path(src)
    dst = Path(dst_root) / src.name
    shutil.copytree(src, dst)
    fixed = 0
    for rou in dst.glob("*.rou.xml"):
        text = rou.read_text()
        new, n = re.subn(r'edges="([^"]*)"', _dedup_edges, text)
        if insertion_checks is not None and "vehicles" in rou.name:
            new = re.sub(r'<vehicle (?![^>]*insertionChecks)',
                         f'<vehicle insertionChecks="{insertion_checks}" ', new)
        fixed += sum(1 for a, b in zip(re.findall(r'edges="([^"]*)"', text),
                                       re.findall(r'edges="([^"]*)"', new)) if a != b)
        if new != text:
            rou.write_text(new)
    return dst, fixed


def _valid(state) -> bool:
    return state is not None and float(np.max(np.abs(state.position))) < INVALID


def _obstacle_state(ob, k: int, dt: float):
    """(position, velocity, orientation) of an obstacle at step k from its last synced
    state (k or k - 1, extrapolated one step), or None."""
    s = ob.state_at_time(k)
    lag = 0
    if not _valid(s):
        s, lag = ob.state_at_time(k - 1), 1
    if not _valid(s):
        return None
    v = float(s.velocity)
    p = np.asarray(s.position, dtype=float)
    if lag:
        p = p + v * dt * np.array([math.cos(s.orientation), math.sin(s.orientation)])
    return p, v, float(s.orientation)


def _pose(states: np.ndarray) -> np.ndarray:
    """[x, y, v, psi] of planning states (psi = course, 0 below 0.1 m/s; as the simulator)."""
    v = np.hypot(states[:, 2], states[:, 3])
    psi = np.where(v > 0.1, np.arctan2(states[:, 3], states[:, 2]), 0.0)
    return np.column_stack([states[:, X], states[:, Y], v, psi])


try:  # the planner interface is a plain ABC; fall back to object without commonroad-io
    from commonroad.planning.planner_interface import TrajectoryPlannerInterface as _Base
except Exception:  # noqa: BLE001 - optional dependency
    _Base = object


class LFGCSumoPlanner(_Base):
    """commonroad-sumo motion planner driven by an LFGC controller (road frame inside).

    ``setup``: the task's :class:`~lfgc_opt.experiments.replay_experiment.ReplaySetup` (road,
    configuration, initial ego state, interacting ids); ``frame``: the scenario's
    :class:`~lfgc_opt.data.commonroad.RoadFrame`. The fine planning states the ego follows
    are kept in ``states`` (one row per 0.1 s from step 0), the controller steps in ``log``.
    """

    def __init__(self, controller, setup, frame, dt: float = 0.1):
        self.controller = controller
        self.setup = setup
        self.cfg = setup.cfg
        self.road = setup.scenario.road
        self.frame = frame
        self.dt = float(dt)
        self.sub = int(round(self.cfg.library.dT / self.dt))
        sc = setup.scenario
        ego = initial_ego_state(sc.ego_x, sc.ego_y, sc.ego_v, lane=0)
        ego[2], ego[3] = sc.ego_v * math.cos(sc.ego_psi), sc.ego_v * math.sin(sc.ego_psi)
        self.ego_state = ego
        self.states = [ego.copy()]
        self.log: list[dict] = []
        self.interacting_ids = tuple(setup.interacting_ids)
        self.done = False
        self.end_reason = None
        self.merge_step = None
        self.controller.reset()

    # -- observation ---------------------------------------------------------------
    def observe(self, scenario, k: int) -> Observation:
        g = self.cfg.geometry
        inter, inter_ids, inter_psi, inter_size = [], [], [], []
        env, env_size = [], []
        ex = self.ego_state[X]
        W = self.road.lane_width
        by_id = {int(o.obstacle_id): o for o in scenario.dynamic_obstacles}
        for vid, ob in by_id.items():
            st = _obstacle_state(ob, k, self.dt)
            if st is None:
                continue
            s = self.frame.state(*st)
            size = (float(getattr(ob.obstacle_shape, "length", g.length)),
                    float(getattr(ob.obstacle_shape, "width", g.width)))
            if vid in self.interacting_ids:
                inter.append(s[:3])
                inter_ids.append(vid)
                inter_psi.append(s[3])
                inter_size.append(size)
            elif abs(s[0] - ex) < 200.0 and -1.5 * W < s[1] < (self.road.n_main_lanes + 1) * W:
                env.append(s)
                env_size.append(size)
        order = [inter_ids.index(v) for v in self.interacting_ids if v in inter_ids]
        return Observation(
            time=k * self.dt, ego=self.ego_state.copy(),
            interacting=np.array([inter[i] for i in order]).reshape(-1, 3),
            interacting_ids=tuple(inter_ids[i] for i in order),
            interacting_heading=np.array([inter_psi[i] for i in order]),
            environment=np.array(env).reshape(-1, 4),
            interacting_size=np.array([inter_size[i] for i in order]).reshape(-1, 2),
            environment_size=np.array(env_size).reshape(-1, 2),
        )

    # -- the planner interface -----------------------------------------------------
    def plan_states(self, obs: Observation) -> tuple[np.ndarray, dict]:
        """The next ``sub`` fine planning states (rows 1..sub of the plan) and a log."""
        plan = self.controller.step(obs)
        d = plan.diagnostics
        rec = {"t": round(obs.time, 3), "plan": d.lateral_plan, "fallback": bool(d.fallback),
               "compute_ms": 1e3 * float(d.compute_time),
               "beliefs": {str(k): float(v) for k, v in d.beliefs.items()},
               "interacting": list(obs.interacting_ids), "n_environment": len(obs.environment),
               "desired_speed": (d.info or {}).get("desired_speed")}
        return np.asarray(plan.plan_states)[1:self.sub + 1], rec

    def plan(self, sc, pp, ref_path=None):
        from commonroad.scenario.state import CustomState
        from commonroad.scenario.trajectory import Trajectory

        from .solution import road_to_scenario

        k = int(pp.initial_state.time_step)
        obs = self.observe(sc, k)
        t0 = time.perf_counter()
        states, rec = self.plan_states(obs)
        rec["wall_ms"] = 1e3 * (time.perf_counter() - t0)
        rec["step"] = k
        self.log.append(rec)
        self.ego_state = states[-1].copy()
        self.states.extend(s.copy() for s in states)
        pose = _pose(states)
        pos, ori = road_to_scenario(self.frame, pose[:, 0], pose[:, 1], pose[:, 3])
        rate = np.gradient(np.unwrap(np.r_[pp.initial_state.orientation, ori]), self.dt)[1:]
        acc = np.diff(np.r_[float(pp.initial_state.velocity), pose[:, 2]]) / self.dt
        traj = [CustomState(position=pos[j], velocity=float(pose[j, 2]),
                            orientation=float(ori[j]), time_step=k + 1 + j,
                            acceleration=float(acc[j]), yaw_rate=float(rate[j]),
                            slip_angle=0.0, steering_angle=0.0)
                for j in range(len(states))]
        self._check_end(k + len(states))
        return Trajectory(k + 1, traj)

    def _check_end(self, k_last: int) -> None:
        g = self.cfg.geometry
        S = np.asarray(self.states)
        if self.merge_step is None:
            merged = np.flatnonzero((S[:, LC_ELAPSED] < 0)
                                    & (np.round(S[:, LANE]) == self.road.target_lane))
            if len(merged):
                self.merge_step = int(merged[0])
        if self.merge_step is not None:
            if (k_last - self.merge_step) * self.dt >= TAIL_S - 1e-9:
                self.done, self.end_reason = True, "merged"
        elif (S[-1, X] + 0.5 * g.length >= self.road.accel_lane_end
              and S[-1, Y] < self.road.merge_boundary_y):
            self.done, self.end_reason = True, "lane_end"


class ScriptedSumoPlanner(LFGCSumoPlanner):
    """A scripted ego for tests: constant speed ``speed``, and with ``merge`` a quintic lane
    change (rest to rest, ``T_lc``) into the target lane starting at ``t_start``. The
    controller is not used."""

    def __init__(self, controller, setup, frame, dt: float = 0.1, *, speed: float,
                 merge: bool, t_start: float = 0.0, T_lc: float = 3.0):
        super().__init__(controller, setup, frame, dt)
        self.speed, self.merge, self.t_start, self.T_lc = speed, merge, t_start, T_lc
        self.x0, self.y0 = float(self.ego_state[X]), float(self.ego_state[Y])

    def plan_states(self, obs):
        k0 = int(round(obs.time / self.dt))
        t = (k0 + np.arange(1, self.sub + 1)) * self.dt
        y1 = self.road.lane_center(self.road.target_lane)
        s = np.clip((t - self.t_start) / self.T_lc, 0.0, 1.0) if self.merge else np.zeros_like(t)
        f = s**3 * (10 - 15 * s + 6 * s**2)
        df = 30 * s**2 * (1 - s) ** 2 / self.T_lc
        out = np.zeros((len(t), self.ego_state.size))
        out[:, X] = self.x0 + self.speed * t
        out[:, Y] = self.y0 + (y1 - self.y0) * f
        out[:, 2], out[:, 3] = self.speed, (y1 - self.y0) * df
        running = (s > 0) & (s < 1)
        out[:, LC_ELAPSED] = np.where(running, t - self.t_start, -1.0)
        out[:, LANE] = np.where(s >= 1, float(self.road.target_lane), 0.0)
        return out, {"t": round(obs.time, 3), "plan": "scripted", "fallback": False,
                     "compute_ms": 0.0, "beliefs": {}, "interacting": [], "n_environment": 0}


class CounterfactualSumoPlanner(LFGCSumoPlanner):
    """The ego that does not merge, for the new follower's counterfactual: it keeps the
    longitudinal positions ``poses[:, 0]`` of a run (one row per 0.1 s) in its start lane,
    held 1 m before the merge-lane end once it gets there (SUMO would otherwise map an
    ego past the end onto the next lane). The controller is not used."""

    def __init__(self, controller, setup, frame, dt: float = 0.1, *, poses):
        super().__init__(controller, setup, frame, dt)
        self.poses = np.asarray(poses, dtype=float)
        self.y0 = float(self.ego_state[Y])
        g = self.cfg.geometry
        self.x_cap = float(self.road.accel_lane_end - 0.5 * g.length - 1.0)

    def plan_states(self, obs):
        k0 = int(round(obs.time / self.dt))
        last = len(self.poses) - 1
        idx = np.clip(k0 + np.arange(1, self.sub + 1), 0, last)
        x = np.minimum(self.poses[idx, 0], self.x_cap)
        prev = min(float(self.poses[min(k0, last), 0]), self.x_cap)
        out = np.zeros((len(idx), self.ego_state.size))
        out[:, X], out[:, Y] = x, self.y0
        out[:, 2] = np.maximum(np.diff(np.r_[prev, x]) / self.dt, 0.0)
        out[:, LC_ELAPSED], out[:, LANE] = -1.0, 0.0
        return out, {"t": round(obs.time, 3), "plan": "counterfactual", "fallback": False,
                     "compute_ms": 0.0, "beliefs": {}, "interacting": [], "n_environment": 0}


def follower_counterfactual(folder, row: dict, ego: np.ndarray, sumo_speed: dict,
                            seed: int = 0) -> dict:
    """The new follower's speed with and without the merge: the same scenario and SUMO
    seed with :class:`CounterfactualSumoPlanner` (the ego's executed x(t), its start lane),
    for as many steps. Returns ``new_follower_cf_min_accel`` (the follower's lowest
    acceleration after ``t_cross`` without the merge: its own car following) and
    ``new_follower_speed_deficit`` (the largest amount by which it is slower after the
    merge than without it: the speed the merge cost it)."""
    import functools

    fid, tc = row.get("new_follower"), row.get("t_cross")
    if fid is None or tc is None:
        return {}
    fac = functools.partial(CounterfactualSumoPlanner, poses=ego)
    cf = run_sumo_scenario(folder, planner_factory=fac, policy="exact", seed=seed,
                           max_steps=int(row["steps_simulated"]), checks=False,
                           keep_traffic=True)
    if cf.get("outcome") == "error":
        return {"counterfactual_error": cf.get("error")}
    kc = int(round(tc / 0.1))
    v_run = np.asarray(sumo_speed.get(fid, []), dtype=float)[kc:]
    v_cf = np.asarray(cf["sumo_speed"].get(fid, []), dtype=float)[kc:]
    n = min(len(v_run), len(v_cf))
    d = v_cf[:n] - v_run[:n]
    a = np.diff(v_cf[:n]) / 0.1
    return {"new_follower_cf_min_accel": float(np.nanmin(a)) if np.isfinite(a).any() else None,
            "new_follower_speed_deficit": float(np.nanmax(d)) if np.isfinite(d).any()
            else None}


def _simulation_class():
    from commonroad_sumo import InteractiveSumoSimulationWithMotionPlanner

    class _Sim(InteractiveSumoSimulationWithMotionPlanner):
        """Adds: ego speed mode 0, SUMO's collision list and per-step wall time, and the
        planner's end condition (merged + tail, or the lane end reached)."""

        planner: LFGCSumoPlanner | None = None

        def install_ego_insertion(self, speed: float) -> None:
            """Insert the ego at ``speed`` (commonroad-sumo adds vehicles at speed 0)."""
            import libsumo

            backend = self._simulation_backend
            orig = backend.add_vehicle
            state = {"pending": True}

            def add_vehicle(vehicle_id, vehicle_class):
                if not state["pending"]:
                    return orig(vehicle_id, vehicle_class)
                state["pending"] = False
                libsumo.vehicle.add(vehicle_id, "", departSpeed=f"{max(speed, 0.0):.4f}")
                cls = getattr(vehicle_class, "value", vehicle_class)
                libsumo.vehicle.setVehicleClass(vehicle_id, cls)
                libsumo.vehicle.setShapeClass(vehicle_id, cls)

            backend.add_vehicle = add_vehicle

        def _pre_simulation_step_hook(self, time_step: int) -> None:
            import libsumo

            self._t_step = time.perf_counter()
            super()._pre_simulation_step_hook(time_step)
            ids = set(libsumo.vehicle.getIDList())
            for ego in self._ego_vehicles.values():
                sid = self._id_mapper.cr2sumo(ego.obstacle_id)
                if sid not in ids:
                    continue
                self.ego_sumo_id = sid
                # follow setSpeed exactly (no acceleration / safe-speed limits)
                libsumo.vehicle.setSpeedMode(sid, 0)
                # commonroad-sumo moves the ego to its state at this step, which SUMO shows
                # after the step, one step late; move it to the next state instead
                # (constant-velocity extrapolation when the next plan is not made yet)
                nxt = ego.state_at_time(time_step + 1)
                cur = ego.state_at_time(time_step)
                if nxt is not None:
                    pos, ori, v = np.asarray(nxt.position), float(nxt.orientation), \
                        float(nxt.velocity)
                else:
                    ori, v = float(cur.orientation), float(cur.velocity)
                    pos = np.asarray(cur.position) + v * self._scenario.dt * np.array(
                        [math.cos(ori), math.sin(ori)])
                front = pos + 0.5 * ego.obstacle_shape.length * np.array(
                    [math.cos(ori), math.sin(ori)])
                libsumo.vehicle.moveToXY(sid, "dummy", -1, float(front[0]), float(front[1]),
                                         90.0 - math.degrees(ori), keepRoute=2)
                libsumo.vehicle.setSpeed(sid, max(v, 0.0))

        def _post_simulation_step_hook(self, time_step: int) -> None:
            import libsumo

            self.step_wall.append(time.perf_counter() - self._t_step)
            if time_step == 2:
                self.pending = list(libsumo.simulation.getPendingVehicles())
            for c in libsumo.simulation.getCollisions():
                self.collisions.append({"step": int(time_step), "collider": c.collider,
                                        "victim": c.victim, "type": c.type})
            # SUMO's own longitudinal speeds (the synced CommonRoad velocity adds the
            # lateral speed, which spikes in SUMO's instantaneous sublane lane changes)
            speeds = {}
            for vid in libsumo.vehicle.getIDList():
                cr = self._id_mapper.sumo2cr(vid)
                if cr is not None:
                    speeds[int(cr)] = float(libsumo.vehicle.getSpeed(vid))
            self.long_speed[int(time_step)] = speeds
            sid = getattr(self, "ego_sumo_id", None)
            if sid is not None and sid in libsumo.vehicle.getIDList():
                self.ego_speed.append((int(time_step), float(libsumo.vehicle.getSpeed(sid))))

        def _reached_simulation_end_condition(self, time_step: int) -> bool:
            # the forced merge decides, not the CommonRoad goal (a time-only goal such as
            # US101-24_2's would otherwise stop the run before the ego could merge)
            if self.planner is not None and self.planner.done:
                return True
            return time_step >= self._max_simulation_steps

    return _Sim


# --------------------------------------------------------------------------------------
# one scenario
# --------------------------------------------------------------------------------------
def _road_state(frame, ob, k):
    s = ob.state_at_time(k)
    if not _valid(s):
        return None
    return frame.state(s.position, s.velocity, s.orientation), float(getattr(s, "acceleration",
                                                                            np.nan) or 0.0)


def _metrics(planner: LFGCSumoPlanner, scenario, frame, n_steps: int,
             long_speed: dict | None = None) -> dict:
    """Outcome and numbers from the executed ego states and SUMO's synced vehicles."""
    g = planner.cfg.geometry
    road = planner.road
    dt = planner.dt
    S = np.asarray(planner.states)[: n_steps + 1]
    P = _pose(S)
    obs = list(scenario.dynamic_obstacles)
    K = len(P)
    xy = np.full((K, len(obs), 4), np.nan)
    acc = np.full((K, len(obs)), np.nan)
    L = np.array([float(getattr(o.obstacle_shape, "length", g.length)) for o in obs])
    Wd = np.array([float(getattr(o.obstacle_shape, "width", g.width)) for o in obs])
    for j, ob in enumerate(obs):
        for k in range(1, K):
            r = _road_state(frame, ob, k)
            if r is not None:
                xy[k, j], acc[k, j] = r
        r0 = ob.initial_state
        xy[0, j] = frame.state(r0.position, r0.velocity, r0.orientation)
    ids = [int(o.obstacle_id) for o in obs]
    collision_step, collided = None, []
    min_gap, min_gap_id = math.inf, None
    for k in range(K):
        ok = np.isfinite(xy[k, :, 0])
        if not ok.any():
            continue
        idx = np.flatnonzero(ok)
        hit = boxes_overlap(P[k, 0], P[k, 1], P[k, 3], g.footprint_half, xy[k, idx, 0],
                            xy[k, idx, 1], xy[k, idx, 3], (0.5 * L[idx], 0.5 * Wd[idx]))
        if np.any(hit) and collision_step is None:
            collision_step = k
            collided = [ids[i] for i in idx[np.asarray(hit)]]
        lat = np.abs(xy[k, idx, 1] - P[k, 1]) < 0.5 * (Wd[idx] + g.width)
        if lat.any():
            gaps = np.abs(xy[k, idx[lat], 0] - P[k, 0]) - 0.5 * (L[idx[lat]] + g.length)
            j = int(np.argmin(gaps))
            if gaps[j] < min_gap:
                min_gap, min_gap_id = float(gaps[j]), ids[idx[lat][j]]
    merge = planner.merge_step
    above = P[:, 1] >= road.merge_boundary_y
    t_cross = None
    if len(above) and above[-1]:
        below = np.flatnonzero(~above)
        t_cross = float((below[-1] + 1) * dt) if len(below) else 0.0
    # The project's physical outcome classes (lfgc_opt.sim.simulator.classify_step): the first
    # event of the executed motion decides -- a vehicle contact, the barrier at the lane
    # end, a motion no car can make (lfgc_opt.motion), the footprint off the road; else a
    # merge is a success, and an ego still in the merge lane when the run ends fails to
    # merge ('stopped_at_lane_end' when it stands within LANE_END_ZONE of the end).
    from ..motion import MOTION_REASONS, motion_violation
    from ..sim.simulator import LANE_END_ZONE, barrier_contact

    half = g.footprint_half
    event = None  # (step, outcome, end_reason, collided)
    for k in range(1, K):
        x, y, _, psi = P[k]
        if collision_step is not None and collision_step <= k:
            event = (collision_step, "collision", "vehicle", collided)
            break
        if bool(barrier_contact(road, x, y, psi, half)):
            event = (k, "collision", "barrier", ["barrier"])
            break
        code = int(motion_violation(P[k - 1], P[k], planner.cfg.library.psi_max))
        if code:
            event = (k, "infeasible_motion", MOTION_REASONS[code], [])
            break
        if not bool(road.box_on_road(x, y, psi, *half)):
            event = (k, "road_departure", "off_road", [])
            break
    if event is None and collision_step == 0:
        event = (0, "collision", "vehicle", collided)
    end_reason = planner.end_reason or "horizon"
    if event is not None:  # collision_step / collided_with stay the vehicle contacts
        event_step, outcome, end_reason, _ = event
    elif merge is not None:
        event_step, outcome = None, "success"
    else:
        event_step, outcome = None, "fail_to_merge"
        front = P[-1, 0] + 0.5 * g.length
        if planner.end_reason != "lane_end":
            end_reason = ("stopped_at_lane_end" if P[-1, 2] < 0.5
                          and P[-1, 1] < road.merge_boundary_y
                          and road.accel_lane_end - front <= LANE_END_ZONE else "time_limit")
    # the new follower: nearest vehicle behind the ego in the target lane at the crossing
    follower, f_brake, f_dv = None, None, None
    kc = None if t_cross is None else int(round(t_cross / dt))
    if kc is not None and kc < K:
        yc = road.lane_center(road.target_lane)
        inl = np.isfinite(xy[kc, :, 0]) & (np.abs(xy[kc, :, 1] - yc) < 0.5 * road.lane_width)
        behind = inl & (xy[kc, :, 0] < P[kc, 0])
        if behind.any():
            j = int(np.argmax(np.where(behind, xy[kc, :, 0], -np.inf)))
            follower = ids[j]
            if long_speed:  # SUMO's longitudinal speed, NaN where absent
                v = np.array([long_speed.get(k, {}).get(follower, np.nan)
                              for k in range(kc, K)])
            else:
                v = xy[kc:, j, 2]
            a = np.diff(v) / dt  # NaN next to a step without a state
            f_brake = float(np.nanmin(a)) if np.isfinite(a).any() else None
            # largest speed loss from the running maximum after the crossing
            vf = np.where(np.isfinite(v), v, np.nan)
            f_dv = (float(np.nanmax(np.fmax.accumulate(vf) - vf))
                    if np.isfinite(vf).any() else None)
    del acc  # SUMO's acceleration attribute is not used: speed differences are
    return {"outcome": outcome, "end_reason": end_reason, "event_step": event_step,
            "collision_step": collision_step, "collided_with": collided,
            "t_merge": None if merge is None else merge * dt, "t_cross": t_cross,
            "min_gap": min_gap if math.isfinite(min_gap) else None,
            "min_gap_vehicle": min_gap_id, "new_follower": follower,
            "new_follower_min_accel": f_brake, "new_follower_speed_drop": f_dv,
            "ego_poses": P, "steps_simulated": K - 1,
            "traffic": {vid: xy[:, j] for j, vid in enumerate(ids)},
            "sumo_speed": {vid: np.array([(long_speed or {}).get(k, {}).get(vid, np.nan)
                                          for k in range(K)]) for vid in ids}}


def run_sumo_scenario(folder, controller: str = "sampled", policy="auto",
                      cfg: LFGCConfig | None = None, seed: int = 0, work_dir=None,
                      planner_factory: Callable | None = None,
                      max_steps: int | None = None, checks: bool = True,
                      plot_path=None, keep_traffic: bool = False) -> dict:
    """Run the LFGC (``controller``, any variant) in one interactive scenario folder.

    ``planner_factory(controller, setup, frame)`` replaces the LFGC planner (the tests use
    a scripted ego). Returns the result row (outcome, t_cross / t_merge, min gap, the new
    follower's braking, step times, SUMO's collisions, the drivability checker's verdicts,
    SUMO's seed). ``keep_traffic``: also ``row['traffic']`` (vehicle id -> (K, 4)
    road-frame states per 0.1 s, NaN where absent), ``row['sumo_speed']`` (id -> SUMO's
    longitudinal speed per step) and ``row['ego']`` (K, 4).
    """
    from commonroad_sumo import SumoProject
    from commonroad_sumo.simulation.interactive_simulation import (
        InteractiveSumoSimulationWithMotionPlannerConfig,
    )

    from ..data.commonroad import read_commonroad
    from ..experiments.replay_experiment import make_replay_controller, replay_policy, replay_setup
    from .problems import open_scenario, planning_tasks

    ensure_sumo_on_path()
    cfg = cfg or LFGCConfig()
    folder = Path(folder)
    row: dict = {"scenario": folder.name, "controller": controller, "seed": int(seed),
                 "mode": "reactive (SUMO)"}
    tmp = tempfile.TemporaryDirectory(dir=work_dir)
    try:
        copy, fixed = prepare_folder(folder, tmp.name)
        row["routes_fixed"] = fixed
        cr_file = copy / f"{folder.name}.cr.xml"
        rec = read_commonroad(cr_file)
        scenario, pps = open_scenario(cr_file)
        tasks = [t for t in planning_tasks(cr_file, cfg, rec=rec, opened=(scenario, pps))
                 if t["eligible"]]
        if not tasks:
            row.update(outcome="error", error="no forced-merge planning problem")
            return row
        task = tasks[0]
        setup = replay_setup(task["replay"], cfg)
        road = setup.scenario.road
        pol, note = replay_policy(policy, cfg, setup.cfg, road) if isinstance(policy, str) \
            else (policy, getattr(policy, "name", "policy"))
        ctrl = make_replay_controller(controller, setup.cfg, road, pol)
        planner = (planner_factory or LFGCSumoPlanner)(ctrl, setup, rec.frame)
        g = cfg.geometry
        sim_cfg = InteractiveSumoSimulationWithMotionPlannerConfig(
            random_seed=int(seed), ego_veh_length=g.length, ego_veh_width=g.width)
        Sim = _simulation_class()
        sim = Sim(scenario, pps, SumoProject.from_folder(copy), simulation_config=sim_cfg)
        sim.planner, sim.step_wall, sim.collisions, sim.ego_speed = planner, [], [], []
        sim.long_speed = {}
        sim.install_ego_insertion(setup.scenario.ego_v)
        # the forced merge ends at the merge (+ TAIL_S) or the lane end, not at the
        # CommonRoad goal's time window (recorded as goal_horizon_steps); cap MAX_STEPS
        goal_end = task["replay"].frame_end
        horizon = MAX_STEPS if max_steps is None else int(max_steps)
        t_wall = time.perf_counter()
        result = sim.run(planner, reevaluation_interval=planner.sub,
                         max_simulation_steps=int(horizon))
        wall = time.perf_counter() - t_wall
        n_steps = len(sim.step_wall)
        m = _metrics(planner, result.scenario, rec.frame, n_steps, sim.long_speed)
        P = m.pop("ego_poses")
        traffic = m.pop("traffic")
        sumo_speed = m.pop("sumo_speed")
        if keep_traffic:
            row["sumo_speed"] = sumo_speed  # id -> SUMO longitudinal speed per step
            row["traffic"] = traffic
            row["ego"] = P
        planned_v = P[:, 2]
        errs = [abs(v - planned_v[k]) for k, v in sim.ego_speed if k < len(planned_v)]
        ego_sid = getattr(sim, "ego_sumo_id", None)
        sumo_coll = [c for c in sim.collisions if ego_sid in (c["collider"], c["victim"])]
        comp = [r["compute_ms"] for r in planner.log]
        comp_median, comp_p90 = median_p90(comp)
        # the controller's own desired-speed rule (DesiredSpeedConfig), one value per plan
        vdes = [float(r["desired_speed"]) for r in planner.log
                if r.get("desired_speed") is not None and math.isfinite(r["desired_speed"])]
        row.update(
            task=task["scenario_id"] + f":pp{task['planning_problem_id']}",
            planning_problem_id=task["planning_problem_id"], policy=note,
            interacting_ids=list(setup.interacting_ids),
            desired_speed=float(np.median(vdes)) if vdes else None,
            desired_speed_range=[min(vdes), max(vdes)] if vdes else None,
            **m, horizon_steps=int(horizon),
            goal_horizon_steps=int(goal_end),
            merged_within_goal_horizon=(m["t_merge"] is not None
                                        and m["t_merge"] <= goal_end * rec.dt + 1e-9),
            step_ms_median=comp_median,
            step_ms_p90=comp_p90,
            sumo_step_ms_median=1e3 * float(np.median(sim.step_wall)) if n_steps else None,
            wall_s=wall, sumo_collisions=sumo_coll, sumo_collisions_all=len(sim.collisions),
            sumo_pending=getattr(sim, "pending", None),
            sumo_ego_speed_error_max=float(max(errs)) if errs else None,
            fallback_steps=sum(r["fallback"] for r in planner.log), plan_log=planner.log,
        )
        if checks:
            from .solution import check_trajectory, ks_trajectory

            traj = ks_trajectory(rec.frame, P, 0, rec.dt)
            row["cr_checks"] = check_trajectory(result.scenario, traj, g.length, g.width,
                                                rec.dt)
            c = row["cr_checks"]
            # SUMO's collision list, the drivability checker and the project's own
            # footprint test (collision_step, also after an earlier other event) agree
            row["checks_agree"] = bool((c["collision_free"] == (not sumo_coll))
                                       and (c["collision_free"]
                                            == (row["collision_step"] is None)))
        if plot_path is not None:
            row["figure"] = str(plot_sumo(row, P, result.scenario, rec.frame, road, plot_path))
    except Exception as exc:  # noqa: BLE001 - one broken scenario must not stop the run
        import traceback

        row.update(outcome="error", error=f"{type(exc).__name__}: {exc}",
                   traceback=traceback.format_exc(limit=6))
    finally:
        tmp.cleanup()
    return row


def plot_sumo(row: dict, P: np.ndarray, scenario, frame, road, path) -> Path:
    """x(t), y(t) of the ego and the new follower's speed over time (PNG)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from ..sim.plotting import save_figure

    dt = 0.1
    t = np.arange(len(P)) * dt
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.6))
    axes[0].plot(t, P[:, 0], "tab:blue", label="LFGC ego")
    axes[0].axhline(road.accel_lane_end, color="k", ls=":", label="merge-lane end")
    axes[1].plot(t, P[:, 1], "tab:blue", label="LFGC ego")
    axes[1].axhline(road.merge_boundary_y, color="0.4", ls="--", label="lane marking")
    fid = row.get("new_follower")
    by_id = {int(o.obstacle_id): o for o in scenario.dynamic_obstacles}
    for vid, color in ((fid, "tab:red"),):
        if vid is None or vid not in by_id:
            continue
        vs = [(k * dt, r[0]) for k in range(1, len(P)) if (r := _road_state(frame, by_id[vid], k))]
        if vs:
            tt = [a for a, _ in vs]
            axes[0].plot(tt, [s[0] for _, s in vs], color=color, label=f"new follower {vid}")
            axes[2].plot(tt, [s[2] for _, s in vs], color=color, label=f"{vid} speed")
    axes[2].plot(t, P[:, 2], "tab:blue", label="ego speed")
    for ax, lab in zip(axes, ("x [m]", "y [m]", "v [m/s]")):
        ax.set_xlabel("t [s]")
        ax.set_ylabel(lab)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    if row.get("t_cross") is not None:
        for ax in axes:
            ax.axvline(row["t_cross"], color="tab:blue", ls="--", lw=0.8)
    fig.suptitle(f"{row['scenario']} [{row['controller']}, SUMO seed {row['seed']}]: "
                 f"{row['outcome']}", fontsize=10)
    return save_figure(fig, path, dpi=100)


# --------------------------------------------------------------------------------------
# the experiment
# --------------------------------------------------------------------------------------
CSV_COLUMNS = [
    "scenario", "mode", "controller", "seed", "outcome", "t_cross", "t_merge", "min_gap",
    "min_gap_vehicle", "new_follower", "new_follower_min_accel", "new_follower_speed_drop",
    "new_follower_cf_min_accel", "new_follower_speed_deficit",
    "step_ms_median", "step_ms_p90", "sumo_step_ms_median", "fallback_steps",
    "merged_within_goal_horizon", "goal_horizon_steps",
    "collided_with", "sumo_collisions", "cr_collision_free", "cr_feasible",
    "cr_road_compliant", "checks_agree", "sumo_ego_speed_error_max", "routes_fixed",
    "end_reason", "error",
]


def _replay_row(folder: Path, replay_dir, controller, policy, cfg, plot_path) -> dict:
    """The non-reactive replay of the recorded traffic of the same planning problem
    (the matching ``USA_US101-<n>_1_T-1.xml`` of ``replay_dir``)."""
    from ..experiments.replay_experiment import run_replay
    from .problems import planning_tasks

    n = re.match(r"USA_US101-(\d+)_", folder.name)
    row = {"scenario": folder.name, "mode": "non-reactive replay", "controller": controller,
           "seed": None}
    path = Path(replay_dir) / f"USA_US101-{n.group(1)}_1_T-1.xml" if n and replay_dir else None
    if path is None or not path.is_file():
        row.update(outcome="no_recording",
                   error=f"no recorded counterpart {path.name if path else ''} in {replay_dir}")
        return row
    tasks = [t for t in planning_tasks(path, cfg) if t["eligible"]]
    if not tasks:
        row.update(outcome="no_recording", error=f"{path.name}: no forced-merge task")
        return row
    rs = tasks[0]["replay"]
    r, result = run_replay(rs, controller, policy, cfg, plot_path=plot_path)
    row.update({k: r.get(k) for k in ("outcome", "t_cross", "t_merge", "min_gap",
                                      "min_gap_vehicle", "step_ms_median", "step_ms_p90",
                                      "fallback_steps", "collided_with", "figure", "cause")})
    row["recording"] = path.name
    if result is not None and r.get("t_cross") is not None:
        # the new follower in the recorded traffic: braking of the recorded track
        road = result.ego[:, 1]
        k = int(np.argmin(np.abs(result.t - r["t_cross"])))
        W = rs.road.lane_width
        yc = W  # lane 1 of the MergeRoad (lane 5) is centred at one lane width
        cand = [(result.others[k, j, 0], j) for j in range(len(result.other_ids))
                if abs(result.others[k, j, 1] - yc) < 0.5 * W
                and result.others[k, j, 0] < result.ego[k, 0]]
        if cand:
            _, j = max(cand)
            v = result.others[k:, j, 2]
            a = np.diff(v) / (result.t[1] - result.t[0]) if len(v) > 1 else np.zeros(1)
            row.update(new_follower=int(result.other_ids[j]),
                       new_follower_min_accel=float(a.min()),
                       new_follower_speed_drop=float(v[0] - v.min()))
        del road
    return row


def _csv(rows):
    import csv
    import io

    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=CSV_COLUMNS, extrasaction="ignore")
    w.writeheader()
    for r in rows:
        c = r.get("cr_checks") or {}
        out = {**r, "cr_collision_free": c.get("collision_free"),
               "cr_feasible": c.get("feasible"), "cr_road_compliant": c.get("road_compliant")}
        for k, v in list(out.items()):
            if isinstance(v, float):
                out[k] = f"{v:.4g}" if math.isfinite(v) else ""
            elif isinstance(v, (list, tuple)):
                out[k] = " ".join(str(x) for x in v)
            elif v is None:
                out[k] = ""
        w.writerow(out)
    return buf.getvalue()


def run_interactive(folders: Sequence, out_dir="results/commonroad-sumo",
                    controllers: Sequence[str] = ("sampled",), policy="auto",
                    cfg: LFGCConfig | None = None, seed: int = 0, plots: bool = True,
                    replay: bool = True, replay_dir=None, counterfactual: bool = True,
                    echo: Callable[[str], None] | None = print) -> dict:
    """Every interactive scenario folder with every controller: reactive SUMO traffic and,
    beside it, the non-reactive replay of the recorded traffic (``replay_dir``: the
    CommonRoad US-101 recordings, default :func:`~lfgc_opt.data.commonroad.default_us101_dir`:
    ``$LFGC_US101_DIR``, else ``../shared/data/us101-commonroad``); with ``counterfactual``
    the new follower's speed is compared with the same run without the merge
    (:func:`follower_counterfactual`). Writes ``summary.json``,
    ``summary.csv`` and a figure per run to ``out_dir``."""
    cfg = cfg or LFGCConfig()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    if replay_dir is None:  # the replay experiment's default (it used to need the variable)
        from ..data.commonroad import default_us101_dir

        replay_dir = default_us101_dir()
    rows: list[dict] = []
    summary = {"experiment": "CommonRoad interactive scenarios with reactive SUMO traffic "
                             "(issue #11)", "folders": [str(f) for f in folders],
               "controllers": list(controllers), "policy": policy, "sumo_seed": int(seed),
               "replay_dir": None if replay_dir is None else str(replay_dir),
               "rows": rows, "complete": False}

    def flush():
        write_json(out / "summary.json", {**summary, "rows": [
            {k: v for k, v in r.items() if k not in ("traceback",)} for r in rows]})
        write_text(out / "summary.csv", _csv(rows))

    for c in controllers:
        for f in folders:
            f = Path(f)
            safe = re.sub(r"[^A-Za-z0-9_.-]+", "_", c)
            row = run_sumo_scenario(f, c, policy, cfg, seed=seed,
                                    plot_path=out / safe / f"{f.name}_sumo.png" if plots
                                    else None, keep_traffic=counterfactual)
            ego, speeds = row.pop("ego", None), row.pop("sumo_speed", None)
            row.pop("traffic", None)
            if counterfactual and ego is not None and row.get("outcome") != "error":
                row.update(follower_counterfactual(f, row, ego, speeds, seed=seed))
            rows.append(row)
            flush()
            if echo:
                echo(_line(row))
            if replay:
                rrow = _replay_row(f, replay_dir, c, policy, cfg,
                                   out / safe / f"{f.name}_replay.png" if plots else None)
                rows.append(rrow)
                flush()
                if echo:
                    echo(_line(rrow))
    summary["complete"] = True
    flush()
    return summary


def _line(r: dict) -> str:
    s = f"[{r['controller']}] {r['scenario']} ({r['mode']}): {r.get('outcome')}"
    for k, lab, fmt in (("t_cross", "crosses", "{:.1f} s"), ("min_gap", "min gap", "{:.1f} m"),
                        ("new_follower_min_accel", "new follower min accel", "{:.2f} m/s^2"),
                        ("new_follower_cf_min_accel", "without the merge", "{:.2f} m/s^2"),
                        ("new_follower_speed_deficit", "speed cost", "{:.2f} m/s"),
                        ("step_ms_median", "step", "{:.0f} ms")):
        if r.get(k) is not None:
            s += f", {lab} " + fmt.format(r[k])
    c = r.get("cr_checks")
    if c:
        s += (f"; SUMO collisions {len(r.get('sumo_collisions') or [])}, checker "
              f"collision-free {c['collision_free']}, KS-feasible {c['feasible']}")
    if r.get("error"):
        s += f"; {r['error']}"
    return s
