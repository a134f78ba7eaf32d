"""US-101 replay experiment (paper Sec. V-C): scenario conversion, non-reactive replay,
outcome classification, and an end-to-end run on the real CommonRoad data (skipped without
it)."""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import numpy as np
import pytest

from lfgc_opt.config import LFGCConfig
from lfgc_opt.controller import Diagnostics, Plan
from lfgc_opt.data.tracks import ReplayRoad, ReplayScenario, Track
from lfgc_opt.experiments.replay_experiment import (
    MidLaneChangeStart,
    classify_outcome,
    lane_change_elapsed,
    replay_setup,
    replay_to_scenario,
    run_replay,
    run_replay_experiment,
)
from lfgc_opt.sim.simulator import run_episode
from lfgc_opt.trajectories import LANE, LC_ELAPSED, build_ego_library

DT = 0.1
W = 3.7


# ------------------------------------------------------------------------- synthetic data
def straight_track(vid, x0, y, v, n, lane, first_frame=0, length=4.5, width=1.8, a=0.0):
    """A vehicle driving straight along y at speed v (+ constant acceleration a)."""
    frames = np.arange(first_frame, first_frame + n)
    t = frames * DT
    tau = t - t[0]
    vel = np.maximum(v + a * tau, 0.0)
    return Track(
        vehicle_id=vid, frames=frames, t=t, x=x0 + v * tau + 0.5 * a * tau**2,
        y=np.full(n, float(y)), v=vel, psi=np.zeros(n), lane=np.full(n, lane),
        length=length, width=width,
    )


def synthetic_replay(ego_y=0.0, gap=60.0, n=101, lane_end=300.0, others=None, name="syn:1"):
    """A straight merge: ego (id 1) at x = 50 m, 15 m/s in the merge lane (NGSIM lane 6);
    interacting target-lane vehicles (NGSIM lane 5) ``gap`` m ahead and behind; one
    environment vehicle in lane 4."""
    ego = straight_track(1, 50.0, ego_y, 15.0, n, 6)
    if others is None:
        inter = (straight_track(2, 50.0 + gap, W, 15.0, n, 5),
                 straight_track(3, 50.0 - gap, W, 15.0, n, 5))
        env = (straight_track(4, 40.0, 2 * W, 14.0, n, 4, length=12.0, width=2.5),)
    else:
        inter, env = others
    return ReplayScenario(
        name=name, source="synthetic.xml", ego=ego, interacting=inter, environment=env,
        road=ReplayRoad(lane_width=W, merge_lane_end_x=lane_end, n_main_lanes=5),
        frame_start=0, frame_end=n - 1, dt=DT, human_merge_frame=30,
        meta={"vehicle_id": 1, "lead_time_s": 3.0},
    )


class FixedProfileController:
    """Keeps the merge lane with one fixed longitudinal profile of the ego library (cheap,
    deterministic; used to show that the replayed traffic ignores the ego)."""

    name = "fixed"

    def __init__(self, cfg, road, profile):
        self.cfg, self.road, self.profile = cfg, road, profile

    def reset(self):
        pass

    def step(self, obs):
        lib = build_ego_library(obs.ego, self.cfg.library, self.road, dt=self.cfg.library.dt_fine)
        k = self.profile  # lateral slot 0 (keep) x this longitudinal profile
        diag = Diagnostics(time=obs.time, chosen=k, lateral_plan="keep", beliefs={},
                           objective=np.zeros(1), safety_probability=np.zeros(1),
                           feasible=np.ones(1, bool), fallback=False,
                           predictions=np.zeros((0, 2, 5, 2)), compute_time=0.0)
        traj = lib.take(0, k)
        return Plan(trajectory=traj, plan_states=lib.plan_states()[0, k],
                    first_control=np.array([traj["a"][0], 0.0]), diagnostics=diag)


# ------------------------------------------------------------------------------- tests
def test_scenario_starts_at_recorded_state(cfg):
    rs = synthetic_replay(ego_y=0.3)
    sc = replay_to_scenario(rs, cfg)
    assert sc.ego_x == pytest.approx(50.0)
    assert sc.ego_y == pytest.approx(0.3)
    assert sc.ego_v == pytest.approx(15.0)
    assert sc.ego_psi == pytest.approx(0.0)
    assert sc.duration == pytest.approx(10.0)
    assert (sc.road.lane_width, sc.road.n_main_lanes, sc.road.accel_lane_end) == (W, 5, 300.0)
    by_id = {v.vehicle_id: v for v in sc.vehicles}
    assert set(by_id) == {2, 3, 4}
    assert all(v.driver == "replay" for v in sc.vehicles)
    assert by_id[2].interacting and by_id[3].interacting and not by_id[4].interacting
    assert (by_id[4].length, by_id[4].width) == (12.0, 2.5)
    assert by_id[2].x == pytest.approx(110.0) and by_id[2].y == pytest.approx(W)


def test_recorded_vehicles_are_non_reactive(cfg):
    """The same recorded positions whatever the ego does (brake vs speed up)."""
    rs = synthetic_replay(n=41)
    setup = replay_setup(rs, cfg)
    road = setup.scenario.road
    n_prof = cfg.library.n_ego_profiles
    brake = run_episode(setup.scenario, FixedProfileController(setup.cfg, road, 0), setup.cfg)
    speed = run_episode(setup.scenario, FixedProfileController(setup.cfg, road, n_prof - 1),
                        setup.cfg)
    assert brake.ego[-1, 0] < speed.ego[-1, 0] - 10.0  # the egos did differ
    np.testing.assert_allclose(brake.others, speed.others)
    for j, vid in enumerate(brake.other_ids):
        tr = setup.tracks[vid]
        np.testing.assert_allclose(brake.others[:, j, 0], np.interp(brake.t, tr.t, tr.x),
                                   atol=1e-9)
        np.testing.assert_allclose(brake.others[:, j, 1], np.interp(brake.t, tr.t, tr.y),
                                   atol=1e-9)


def test_late_vehicle_extrapolated_backwards(cfg):
    late = straight_track(5, 100.0, W, 10.0, 21, 5, first_frame=20)
    rs = synthetic_replay(n=41, others=((), (late,)))
    setup = replay_setup(rs, cfg)
    tr = setup.tracks[5]
    assert tr.t[0] == 0.0 and tr.t_first == pytest.approx(2.0)
    assert tr.x[0] == pytest.approx(100.0 - 10.0 * 2.0)  # constant speed, 2 s upstream
    assert np.interp(1.0, tr.t, tr.x) == pytest.approx(90.0)


def test_replay_uses_the_configuration_as_given_and_the_controllers_speed_rule(cfg):
    """No per-replay adaptation: the replay's configuration is the one passed in; the
    desired speed comes from the controller's rule at every step (target-lane vehicles
    at 12 and 14 m/s around the ego and one at 10 m/s: median 12 m/s)."""
    inter = (straight_track(2, 80.0, W, 12.0, 11, 5), straight_track(3, 20.0, W, 14.0, 11, 5))
    env = (straight_track(4, 60.0, W, 10.0, 11, 5),  # target lane, counts
           straight_track(5, 60.0, 2 * W, 30.0, 11, 4),  # other lane: ignored
           straight_track(6, 400.0, W, 30.0, 11, 5))  # too far: ignored
    rs = synthetic_replay(n=11, others=(inter, env))
    setup = replay_setup(rs, cfg)
    assert setup.cfg == cfg
    with pytest.raises(TypeError):
        replay_setup(rs, cfg, desired_speed=12.0)  # the adaptation is gone
    row, _ = run_replay(rs, "sampled", "exact", cfg)
    assert row["step_log"][0]["desired_speed"] == pytest.approx(12.0)
    assert row["desired_speed"] is not None


def test_lane_change_elapsed_inverts_the_quintic():
    assert lane_change_elapsed(0.5 * W, W, 3.0) == pytest.approx(1.5)  # symmetric profile
    assert lane_change_elapsed(0.0, W, 3.0) == pytest.approx(0.0, abs=1e-9)
    assert lane_change_elapsed(0.99 * W, W, 3.0) == pytest.approx(2.0)  # capped at 2/3 T_lc
    s = lane_change_elapsed(0.3 * W, W, 3.0) / 3.0
    assert 10 * s**3 - 15 * s**4 + 6 * s**5 == pytest.approx(0.3)


def test_mid_lane_change_start(cfg):
    setup = replay_setup(synthetic_replay(ego_y=1.8), cfg)
    assert setup.ego_lc_elapsed == pytest.approx(lane_change_elapsed(1.8, W, 3.0))
    assert replay_setup(synthetic_replay(ego_y=0.5), cfg).ego_lc_elapsed is None

    seen = []

    class Spy:
        name = "spy"

        def reset(self):
            pass

        def step(self, obs):
            seen.append(obs.ego.copy())
            raise StopIteration

    from lfgc_opt.controller import Observation

    wrapped = MidLaneChangeStart(Spy(), 1.2)
    ego = np.array([50.0, 1.8, 15.0, 0.0, 0.0, 0.0, -1.0, 0.0])
    for _ in range(2):
        with pytest.raises(StopIteration):
            wrapped.step(Observation(time=0.0, ego=ego))
    assert seen[0][LC_ELAPSED] == pytest.approx(1.2) and seen[0][LANE] == 0.0
    assert seen[1][LC_ELAPSED] == -1.0  # only the first observation is changed


def test_scenario_starts_the_ego_mid_lane_change(cfg):
    """``Scenario.ego_lc_elapsed`` (issue 13) replaces the wrapper: the controller's first
    observation carries the elapsed lane-change time, the later ones the plan's own
    bookkeeping, and the episode is the wrapper's, value for value."""
    import dataclasses

    from lfgc_opt.controller import SampledLFGC
    from lfgc_opt.policies import ExactGamePolicy
    from lfgc_opt.sim.simulator import run_episode

    setup = replay_setup(synthetic_replay(ego_y=1.8), cfg)
    e0 = setup.ego_lc_elapsed
    assert setup.scenario.ego_lc_elapsed == e0 is not None
    road = setup.scenario.road

    class Spy(SampledLFGC):
        def __init__(self):
            super().__init__(setup.cfg, road, ExactGamePolicy(setup.cfg, road))
            self.seen = []

        def step(self, obs):
            self.seen.append(obs.ego.copy())
            return super().step(obs)

    spy = Spy()
    new = run_episode(setup.scenario, spy, setup.cfg)
    assert spy.seen[0][LC_ELAPSED] == pytest.approx(e0) and spy.seen[0][LANE] == 0.0
    assert spy.seen[1][LC_ELAPSED] != pytest.approx(e0)  # the plan's bookkeeping after
    plain = dataclasses.replace(setup.scenario, ego_lc_elapsed=None)
    old = run_episode(plain, MidLaneChangeStart(
        SampledLFGC(setup.cfg, road, ExactGamePolicy(setup.cfg, road)), e0), setup.cfg)
    assert new.outcome == old.outcome and new.merge_time == old.merge_time
    assert np.array_equal(new.ego, old.ego)
    # without the elapsed time the same start is a fresh lane change (or none)
    fresh = Spy()
    run_episode(plain, fresh, setup.cfg)
    assert fresh.seen[0][LC_ELAPSED] < 0


@pytest.mark.parametrize("bad", [-0.1, float("nan"), 31.0, "1"])
def test_scenario_ego_lc_elapsed_bad_values(bad, cfg):
    import dataclasses

    from lfgc_opt.validation import LFGCInputError

    setup = replay_setup(synthetic_replay(ego_y=1.8), cfg)
    with pytest.raises(LFGCInputError, match="ego_lc_elapsed must be None or a number"):
        dataclasses.replace(setup.scenario, ego_lc_elapsed=bad)


def test_big_gap_merges(cfg, tmp_path):
    """Target-lane vehicles 60 m ahead and behind: the LFGC merges, no collision."""
    rs = synthetic_replay(gap=60.0, n=81)
    row, result = run_replay(rs, "sampled", "exact", cfg, plot_path=tmp_path / "big.png")
    assert row["outcome"] == "success", row.get("cause")
    assert result.info["collided_with"] == []
    assert row["t_cross"] is not None and row["t_cross"] < 5.0
    assert row["min_gap"] is None or row["min_gap"] > 20.0
    assert row["step_ms_median"] > 0
    assert (tmp_path / "big.png").stat().st_size > 10_000


def test_unresolved_and_fail_to_merge_are_not_success(cfg):
    # a 2 s window is shorter than the 3 s lane change: data ends first -> unresolved
    row, _ = run_replay(synthetic_replay(n=21, others=((), ())), "sampled", "exact", cfg)
    assert row["sim_outcome"] == "fail_to_merge" and row["outcome"] == "unresolved"
    assert "data window" in row["cause"]
    # target lane blocked by a dense platoon for the whole window, merge lane ends 57.5 m
    # ahead of the ego's front (room to stop from 15 m/s) -> it stops there: fail_to_merge.
    # (A lane end 14.5 m ahead cannot be stopped for at 15 m/s: the ego strikes the end,
    # a collision since the simulator classifies from physics, tests/test_simulator.py.)
    platoon = tuple(straight_track(10 + k, 20.0 + 7.0 * (k - 18), W, 15.0, 101, 5)
                    for k in range(30))
    rs = synthetic_replay(n=101, lane_end=110.0, others=((), platoon))
    row, result = run_replay(rs, "sampled", "exact", cfg)
    assert row["outcome"] == "fail_to_merge", row.get("cause")
    assert result.info["end_reason"] == "stopped_at_lane_end"
    assert "merge-lane end" in row["cause"]
    assert classify_outcome(result, replay_setup(rs, cfg).scenario.road, 5.0) == row["outcome"]


def test_impossible_scenario_is_an_error_row(cfg):
    rs = synthetic_replay(lane_end=40.0)  # ego starts past the merge-lane end
    row, result = run_replay(rs, "sampled", "exact", cfg)
    assert result is None and row["outcome"] == "error"
    assert "acceleration lane" in row["error"]


def test_policy_choice(cfg, monkeypatch):
    """'auto' falls back to the exact game with the reason; a learned policy trained for
    3.7 m lanes is accepted on a 3.72 m road (within 2 %) and the note says so."""
    import lfgc_opt.experiments.replay_experiment as rx
    import lfgc_opt.learning.learned as learned
    from lfgc_opt.policies import ExactGamePolicy
    from lfgc_opt.road import MergeRoad

    road = MergeRoad(lane_width=3.72, n_main_lanes=5, accel_lane_end=200.0)

    def missing(cls, cfg=None, road=None, **kw):
        raise learned.ModelFileError("models/leader.pt is missing")

    monkeypatch.setattr(learned.LearnedPolicy, "from_package", classmethod(missing))
    pol, note = rx.replay_policy("auto", cfg, cfg, road)
    assert isinstance(pol, ExactGamePolicy) and "leader.pt is missing" in note
    with pytest.raises(learned.ModelFileError):
        rx.replay_policy("learned", cfg, cfg, road)

    def trained_for_3_7(cls, cfg=None, road=None, **kw):
        if road.lane_width != 3.7:
            raise learned.ModelFileError("road.lane_width: trained 3.7, current 3.72")
        return ("learned-policy", road)

    monkeypatch.setattr(learned.LearnedPolicy, "from_package", classmethod(trained_for_3_7))
    (pol, used_road), note = rx.replay_policy("auto", cfg, cfg, road)
    assert pol == "learned-policy" and used_road.accel_lane_end == 200.0
    assert "trained for lane width 3.7" in note
    far = MergeRoad(lane_width=4.0, n_main_lanes=5, accel_lane_end=200.0)
    assert isinstance(rx.replay_policy("auto", cfg, cfg, far)[0], ExactGamePolicy)


def test_refined_controller_missing_is_reported(tmp_path, monkeypatch):
    import lfgc_opt.experiments.replay_experiment as rx

    monkeypatch.setattr(rx, "controller_status", lambda name: "not available (test)")
    summary = run_replay_experiment(None, tmp_path, ("refined-sqp",), "exact", echo=None)
    assert summary["controllers"]["refined-sqp"] == "not available (test)"
    assert summary["merges"] == [] and summary["complete"]


# ------------------------------------------------------------------------ raw NGSIM path
def _ngsim_rows(vid, frames, local_x, local_y, lane, length=15.0, width=6.0):
    """Raw NGSIM rows (18 columns, feet, ms) of one vehicle."""
    rows = []
    for f, lx, ly, ln in zip(frames, local_x, local_y, lane):
        rows.append(f"{vid} {f} {len(frames)} {1118846980200 + 100 * f} {lx:.3f} {ly:.3f} "
                    f"6451000.0 1873000.0 {length} {width} 2 40.0 0.0 {ln} 0 0 0.0 0.0")
    return rows


def test_script_on_raw_ngsim_with_a_broken_file(tmp_path):
    """experiments/replay_us101.py --ngsim: a generated raw file is replayed (period from
    the file name), a malformed one is reported and the run still completes."""
    import importlib.util

    frames = np.arange(0, 151)
    t = frames * 0.1
    s = np.clip((frames - 80) / 30.0, 0.0, 1.0)
    lane_c = {k: (k - 0.5) * 12.0 for k in (4, 5, 6)}  # Local_X of lane centres [ft]
    ego_lx = lane_c[6] + (lane_c[5] - lane_c[6]) * (10 * s**3 - 15 * s**4 + 6 * s**5)
    rows = _ngsim_rows(1, frames, ego_lx, 200.0 + 40.0 * t, np.where(ego_lx < 60.0, 5, 6))
    rows += _ngsim_rows(2, frames, np.full(151, lane_c[5]), 0.0 + 40.0 * t, [5] * 151)
    rows += _ngsim_rows(3, frames, np.full(151, lane_c[6]), 900.0 + 40.0 * t, [6] * 151)
    rows += _ngsim_rows(4, frames, np.full(151, lane_c[4]), 300.0 + 40.0 * t, [4] * 151)
    good = tmp_path / "trajectories-0750am-0805am.txt"
    good.write_text("\n".join(rows) + "\n")
    bad = tmp_path / "trajectories-0805am-0820am.txt"
    bad.write_text("1 2 3 4 5\n")

    spec = importlib.util.spec_from_file_location(
        "replay_us101", Path(__file__).resolve().parents[1] / "experiments/replay_us101.py")
    script = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(script)
    out = tmp_path / "out"
    rc = script.main(["--no-commonroad", "--ngsim", str(good), "--ngsim", str(bad),
                      "--out", str(out), "--policy", "exact", "--no-plots"])
    summary = json.loads((out / "summary.json").read_text())
    # issue #14: a file that failed to load makes the exit status 1 (the rest still runs)
    assert rc == 1 and summary["complete"]
    assert [Path(e["file"]).name for e in summary["load_errors"]] == [bad.name]
    assert len(summary["merges"]) == 1
    row = summary["merges"][0]
    assert row["period"] == "7:50 to 8:05 am" and row["vehicle_id"] == 1
    assert row["outcome"] == "success", row.get("cause")
    assert "7:50 to 8:05 am" in (out / "table.txt").read_text()


# ------------------------------------------------------------------------------ real data
DATA_DIR = Path(os.environ.get(
    "LFGC_US101_DIR", Path(__file__).resolve().parents[2] / "shared/data/us101-commonroad"))
FIRST_MERGE = "USA_US101-14_1_T-1:63"  # one interacting vehicle: a few seconds


def _real_data_or_skip():
    pytest.importorskip("commonroad", reason="commonroad-io not installed "
                                             "(pip install lfgc-opt[commonroad])")
    if not (DATA_DIR / "USA_US101-14_1_T-1.xml").is_file():
        pytest.skip(f"US-101 CommonRoad scenarios not found at {DATA_DIR} "
                    "(set LFGC_US101_DIR)")


def test_real_merge_end_to_end_with_truncated_file(tmp_path):
    """One real merge end to end; a truncated XML next to it is reported as a load error
    and the rest still completes."""
    _real_data_or_skip()
    data = tmp_path / "data"
    data.mkdir()
    shutil.copy(DATA_DIR / "USA_US101-14_1_T-1.xml", data)
    text = (DATA_DIR / "USA_US101-9_1_T-1.xml").read_bytes()
    (data / "USA_US101-9_1_T-1.xml").write_bytes(text[: len(text) // 3])
    out = tmp_path / "out"
    summary = run_replay_experiment(data, out, ("sampled",), "exact", echo=None)
    assert [e["file"] for e in summary["load_errors"]] == ["USA_US101-9_1_T-1.xml"]
    assert [r["scenario"] for r in summary["merges"]] == [FIRST_MERGE]
    row = summary["merges"][0]
    assert row["outcome"] == "success", row.get("cause")
    assert row["t_human"] == pytest.approx(0.1)
    assert row["start_mid_lane_change"]
    on_disk = json.loads((out / "summary.json").read_text())
    assert on_disk["complete"] and on_disk["statistics"]["sampled"]["table"]["Total"][
        "success"] == 1
    assert "USA_US101-9_1_T-1.xml" in (out / "table.txt").read_text()
    assert (out / "summary.csv").read_text().count("\n") == 2
    assert Path(row["figure"]).is_file()


@pytest.mark.slow
def test_all_recorded_merges(tmp_path):
    """The full validation (learned predictor): every recorded merge succeeds (#6's
    target; 9:434 beside a 2.6 m wide truck one lane over was the hard one)."""
    _real_data_or_skip()
    summary = run_replay_experiment(DATA_DIR, tmp_path, ("sampled",), "auto", echo=None,
                                    plots=False)
    assert summary["n_merges"] == 12 and not summary["load_errors"]
    outcomes = [r["outcome"] for r in summary["merges"]]
    assert outcomes == ["success"] * 12, summary["failures"]


def test_config_is_unchanged_by_setup(cfg):
    before = LFGCConfig()
    replay_setup(synthetic_replay(), cfg)
    assert cfg == before


def test_statistics_total_the_refinement_fallbacks():
    """Per controller: refinement fallbacks summed over its merges, and the rate over the
    steps whose sampled plan is not a fallback (here 1 + 0 of (10 - 2) + (5 - 1))."""
    from lfgc_opt.experiments.replay_experiment import _statistics

    def row(c, steps, sampled_fb, fb, own):
        return {"controller": c, "outcome": "success", "period": "US-101", "steps": steps,
                "fallback_steps": sampled_fb, "refine_fallback_steps": fb,
                "refine_fallback_steps_excl_sampled": own}

    rows = [row("refined-ipopt", 10, 2, 3, 1), row("refined-ipopt", 5, 1, 0, 0),
            row("sampled", 7, 0, None, None)]
    stats = _statistics(rows, ["refined-ipopt", "sampled"])
    assert stats["refined-ipopt"]["refinement_fallbacks"] == {
        "steps": 15, "sampled_fallback_steps": 3, "fallbacks": 3,
        "fallbacks_excl_sampled": 1, "rate_excl_sampled": 1 / 12}
    assert "refinement_fallbacks" not in stats["sampled"]


def test_replay_row_takes_the_optimisation_stage_fallback_count(cfg, monkeypatch):
    """The row's ``refine_fallback_steps`` / ``..._excl_sampled`` are the controller's own
    per-episode count (``fallback_stats``, :class:`lfgc_opt.refine.variants.FallbackCounter`);
    a controller without one gives None."""
    from lfgc_opt.experiments import replay_experiment as R

    real = R.make_replay_controller

    class Counted:
        def __init__(self, inner):
            self.inner = inner

        def __getattr__(self, name):
            return getattr(self.inner, name)

        def fallback_stats(self):
            return {"steps": 8, "fallbacks": 3, "sampled_fallback_steps": 2,
                    "fallbacks_excl_sampled": 1, "reasons": {}}

    rs = synthetic_replay(gap=60.0, n=81)
    row, _ = run_replay(rs, "sampled", "exact", cfg)
    assert row["refine_fallback_steps"] is None
    assert row["refine_fallback_steps_excl_sampled"] is None
    monkeypatch.setattr(R, "make_replay_controller", lambda *a, **k: Counted(real(*a, **k)))
    row, _ = run_replay(rs, "sampled", "exact", cfg)
    assert (row["refine_fallback_steps"], row["refine_fallback_steps_excl_sampled"]) == (3, 1)
