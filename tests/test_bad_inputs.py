"""Issue #14: every bad input gets a clear error naming the field and the value.

Table-driven: each row builds one bad input; the test asserts the error type and that the
message contains the field's name and the offending value (as printed: ``5.5``, never
``np.float64(5.5)``). The command-line tables assert exit status 2, one line ``error: ...``
on stderr and no traceback. Inputs deliberately accepted are listed in
docs/design.md ("Inputs accepted on purpose") and tested at the end.
"""

from __future__ import annotations

import hashlib
import importlib.util
import json
import math
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from lfgc_opt.campaign import make_specs
from lfgc_opt.config import (
    ControllerConfig,
    EstimatorConfig,
    LFGCConfig,
    LibraryConfig,
    PredictionConfig,
    RewardConfig,
    VehicleGeometry,
)
from lfgc_opt.controller import Observation, SampledLFGC
from lfgc_opt.data.ngsim import NGSIMFormatError, read_ngsim
from lfgc_opt.road import MergeRoad
from lfgc_opt.sim.generator import generate_scenario
from lfgc_opt.sim.simulator import Scenario, VehicleSpec
from lfgc_opt.trajectories import LANE, LC_ELAPSED, VX, Y, initial_ego_state
from lfgc_opt.validation import LFGCInputError

REPO = Path(__file__).resolve().parents[1]
CFG = LFGCConfig()
ROAD = MergeRoad()
EGO = initial_ego_state(0.0, 0.0, 25.0)
W = ROAD.lane_width


def _ego(**changes) -> np.ndarray:
    e = EGO.copy()
    for idx, val in changes.items():
        e[{"vx": VX, "y": Y, "lane": LANE, "el": LC_ELAPSED}[idx]] = val
    return e


def _ego_at(index: int, value: float) -> np.ndarray:
    e = EGO.copy()
    e[index] = value
    return e


def _obs(**kw) -> Observation:
    base = {"time": 0.0, "ego": EGO}
    base.update(kw)
    return Observation(**base)


def _plausible(**kw):
    return _obs(**kw).check_plausible(CFG, ROAD)


class _Track:
    def __init__(self, t, x=None, y=None, v=None, psi=None):
        n = len(t)
        self.t = np.asarray(t, float)
        self.x = np.linspace(-30, 0, n) if x is None else np.asarray(x, float)
        self.y = np.full(n, W) if y is None else np.asarray(y, float)
        self.v = np.full(n, 25.0) if v is None else np.asarray(v, float)
        self.psi = np.zeros(n) if psi is None else np.asarray(psi, float)


def _replay_spec(track):
    return VehicleSpec(5, x=-30.0, v=25.0, driver="replay", y=W, track=track)


def _scenario(**kw):
    base = {"name": "s", "ego_x": 0.0, "ego_v": 25.0, "vehicles": ()}
    base.update(kw)
    return Scenario(**base)


# (id, builder, substrings the message must contain: the field and the value)
LIBRARY_CASES = [
    # --- Observation shapes: never reshaped / reinterpreted
    ("inter-columns", lambda: _obs(interacting=np.zeros((3, 2)), interacting_ids=(1, 2)),
     ["Observation.interacting", "(3, 2)"]),
    ("inter-flat", lambda: _obs(interacting=np.zeros(6), interacting_ids=(1, 2)),
     ["Observation.interacting", "(6,)"]),
    ("inter-1x2", lambda: _obs(interacting=np.zeros((1, 2)), interacting_ids=(1,)),
     ["Observation.interacting", "(1, 2)"]),
    ("inter-4", lambda: _obs(interacting=np.zeros(4), interacting_ids=(1,)),
     ["Observation.interacting", "(4,)"]),
    ("inter-none", lambda: _obs(interacting=None), ["Observation.interacting", "None"]),
    ("inter-str", lambda: _obs(interacting="abc"), ["Observation.interacting", "'abc'"]),
    ("env-2x2", lambda: _obs(environment=np.zeros((2, 2))),
     ["Observation.environment", "(2, 2)"]),
    ("env-3cols", lambda: _obs(environment=np.zeros((2, 3))),
     ["Observation.environment", "(2, 3)"]),
    ("size-shape", lambda: _obs(interacting=[[0.0, W, 25.0]], interacting_ids=(1,),
                                interacting_size=np.array([5.0, 2.0])),
     ["Observation.interacting_size", "(2,)"]),
    # --- ids
    ("ids-dup", lambda: _obs(interacting=[[0.0, W, 25.0], [-20.0, W, 25.0]],
                             interacting_ids=(7, 7)),
     ["Observation.interacting_ids", "(7, 7)", "duplicate 7"]),
    ("ids-str", lambda: _obs(interacting=[[0.0, W, 25.0], [-20.0, W, 25.0]],
                             interacting_ids="12"),
     ["Observation.interacting_ids", "'12'"]),
    ("ids-float", lambda: _obs(interacting=[[0.0, W, 25.0]], interacting_ids=(1.5,)),
     ["Observation.interacting_ids", "1.5"]),
    # --- time
    ("time-nan", lambda: _obs(time=math.nan), ["Observation.time", "nan"]),
    ("time-inf", lambda: _obs(time=math.inf), ["Observation.time", "inf"]),
    ("time-str", lambda: _obs(time="abc"), ["Observation.time", "'abc'"]),
    ("time-none", lambda: _obs(time=None), ["Observation.time", "None"]),
    ("time-np", lambda: _obs(time=np.float64(np.nan)), ["Observation.time", "nan"]),
    # --- plausibility against the configuration (run by the controller every step)
    ("ego-v-neg", lambda: _plausible(ego=_ego(vx=-10.0)),
     ["Observation.ego speed", "-10", "ego_v_limits", "(0, 35)"]),
    ("ego-v-40", lambda: _plausible(ego=_ego(vx=40.0)), ["Observation.ego speed", "40"]),
    ("ego-v-1e6", lambda: _plausible(ego=_ego(vx=1e6)), ["Observation.ego speed", "1e+06"]),
    ("ego-lane-neg", lambda: _plausible(ego=_ego(lane=-3.0)), ["Observation.ego lane", "-3"]),
    ("ego-lane-7", lambda: _plausible(ego=_ego(lane=7.0)), ["Observation.ego lane", "7"]),
    ("ego-lane-half", lambda: _plausible(ego=_ego(lane=0.5)), ["Observation.ego lane", "0.5"]),
    ("ego-el-10", lambda: _plausible(ego=_ego(el=10.0)),
     ["Observation.ego lc_elapsed", "10", "T_lc = 3"]),
    ("ego-el-neg", lambda: _plausible(ego=_ego(el=-0.5)),
     ["Observation.ego lc_elapsed", "-0.5"]),
    ("ego-y-50", lambda: _plausible(ego=_ego(y=50.0)), ["Observation.ego y", "50"]),
    ("other-v-neg", lambda: _plausible(interacting=[[0.0, W, -20.0]], interacting_ids=(1,)),
     ["Observation.interacting[0] speed", "-20"]),
    ("other-v-1e6", lambda: _plausible(interacting=[[0.0, W, 25.0], [9.0, W, 1e6]],
                                       interacting_ids=(1, 2)),
     ["Observation.interacting[1] speed", "1e+06"]),
    ("env-v-1e6", lambda: _plausible(environment=[[50.0, 2 * W, 1e6, 0.0]]),
     ["Observation.environment[0] speed", "1e+06"]),
    ("env-wrong-way", lambda: _plausible(environment=[[50.0, 2 * W, 25.0, math.pi]]),
     ["Observation.environment psi[0]", "3.14159", "wrong way"]),
    ("inter-heading-pi", lambda: _plausible(interacting=[[0.0, W, 25.0]], interacting_ids=(1,),
                                            interacting_heading=[-math.pi]),
     ["Observation.interacting_heading[0]", "-3.14159"]),
    ("inter-accel-huge", lambda: _plausible(interacting=[[0.0, W, 25.0]], interacting_ids=(1,),
                                            interacting_accel=[-300.0]),
     ["Observation.interacting_accel[0]", "-300"]),
    ("inter-accel-nan", lambda: _obs(interacting=[[0.0, W, 25.0]], interacting_ids=(1,),
                                     interacting_accel=[float("nan")]),
     ["Observation.interacting_accel", "nan"]),
    ("env-accel-shape", lambda: _obs(environment=[[50.0, 2 * W, 25.0, 0.0]],
                                     environment_accel=[-1.0, -2.0]),
     ["Observation.environment_accel", "1 accelerations", "(2,)"]),
    ("ego-x-huge", lambda: _plausible(ego=_ego_at(0, 1e308)), ["Observation.ego x", "1e+308"]),
    ("ego-accel", lambda: _plausible(ego=_ego_at(4, 1e308)),
     ["Observation.ego acceleration", "1e+308"]),
    ("inter-y-far", lambda: _plausible(interacting=[[0.0, 1e308, 25.0]], interacting_ids=(1,)),
     ["Observation.interacting[0] y", "1e+308"]),
    ("env-x-far", lambda: _plausible(environment=[[-1e308, 2 * W, 25.0, 0.0]]),
     ["Observation.environment[0] x", "-1e+308"]),
    # --- scenarios
    ("scn-name", lambda: _scenario(name=None), ["Scenario.name", "None"]),
    ("scn-duration-huge", lambda: _scenario(duration=1e308), ["duration", "1e+308"]),
    ("scn-ego-x-huge", lambda: _scenario(ego_x=-1e308), ["ego_x", "-1e+308"]),
    ("spec-T-huge", lambda: VehicleSpec(1, x=0.0, v=25.0, driver="idm", T=1e308),
     ["vehicle 1 IDM headway T", "1e+308"]),
    ("spec-length-huge", lambda: VehicleSpec(1, x=0.0, v=25.0, length=1e308),
     ["vehicle 1 length", "1e+308"]),
    ("spec-y-huge", lambda: VehicleSpec(1, x=0.0, v=25.0, y=-1e308), ["vehicle 1 y", "-1e+308"]),
    ("scn-psi", lambda: _scenario(ego_psi=3.1), ["ego_psi", "3.1"]),
    ("scn-y", lambda: _scenario(ego_y=100.0), ["ego_y", "100"]),
    ("scn-overlap", lambda: _scenario(vehicles=(VehicleSpec(1, x=2.0, v=25.0, y=0.5),)),
     ["vehicle 1", "(2, 0.5)", "overlaps the ego"]),
    ("scn-short", lambda: _scenario(duration=0.05), ["duration", "0.05"]),
    ("scn-duration-str", lambda: _scenario(duration="40"), ["duration", "'40'"]),
    ("scn-v-np", lambda: _scenario(ego_v=np.float64(-5.5)), ["ego speed", "-5.5"]),
    ("track-unsorted", lambda: _replay_spec(_Track([0.0, 0.2, 0.1])),
     ["vehicle 5 track.t", "t[1] = 0.2", "t[2] = 0.1"]),
    ("track-nan-t", lambda: _replay_spec(_Track([0.0, np.nan, 0.2])),
     ["vehicle 5 track.t[1]", "nan"]),
    ("track-empty", lambda: _replay_spec(_Track([])), ["vehicle 5 track.t", "(0,)"]),
    ("track-mismatch", lambda: _replay_spec(_Track([0.0, 0.1, 0.2], v=[25.0, 25.0])),
     ["vehicle 5 track.v", "2 samples", "3"]),
    ("spec-v-1e6", lambda: VehicleSpec(1, x=0.0, v=1e6), ["vehicle 1 speed", "1000000.0"]),
    ("spec-x-str", lambda: VehicleSpec(1, x="0", v=25.0), ["vehicle 1 x", "'0'"]),
    # --- configurations
    ("levels-unsorted", lambda: LibraryConfig(accel_levels=(2.0, 0.0, -4.0)),
     ["LibraryConfig.accel_levels", "(2.0, 0.0, -4.0)"]),
    ("levels-dup", lambda: LibraryConfig(accel_levels=(-4.0, 0.0, 0.0)),
     ["LibraryConfig.accel_levels", "(-4.0, 0.0, 0.0)"]),
    ("levels-float", lambda: LibraryConfig(accel_levels=5.0),
     ["LibraryConfig.accel_levels", "5.0"]),
    ("vlim-inf", lambda: LibraryConfig(ego_v_limits=(0.0, math.inf)),
     ["LibraryConfig.ego_v_limits[1]", "inf"]),
    ("vlim-short", lambda: LibraryConfig(ego_v_limits=(5.0,)),
     ["LibraryConfig.ego_v_limits", "(5.0,)"]),
    ("N-bool", lambda: LibraryConfig(N=True), ["LibraryConfig.N", "True"]),
    ("hard-braking-negative", lambda: ControllerConfig(hard_braking=-4.5),
     ["ControllerConfig.hard_braking", "-4.5"]),
    ("replan-on-braking-str", lambda: ControllerConfig(replan_on_hard_braking="yes"),
     ["ControllerConfig.replan_on_hard_braking", "'yes'"]),
    ("lane-end-braking-int", lambda: ControllerConfig(lane_end_braking=1),
     ["ControllerConfig.lane_end_braking", "1"]),
    ("env-braking-neg", lambda: ControllerConfig(environment_braking=-1.0),
     ["ControllerConfig.environment_braking", "-1"]),
    ("env-braking-nan", lambda: ControllerConfig(environment_braking=float("nan")),
     ["ControllerConfig.environment_braking", "nan"]),
    ("replan-on-lc-str", lambda: ControllerConfig(replan_on_lane_change="no"),
     ["ControllerConfig.replan_on_lane_change", "'no'"]),
    ("abort-past-marking-int", lambda: ControllerConfig(abort_past_marking=0),
     ["ControllerConfig.abort_past_marking", "0"]),
    ("braking-swerve-str", lambda: ControllerConfig(braking_swerve="yes"),
     ["ControllerConfig.braking_swerve", "'yes'"]),
    ("terminal-lc-int", lambda: ControllerConfig(terminal_lane_change=1),
     ["ControllerConfig.terminal_lane_change", "1"]),
    ("terminal-waiting-none", lambda: ControllerConfig(terminal_waiting=None),
     ["ControllerConfig.terminal_waiting", "None"]),
    ("ay-max-zero", lambda: LibraryConfig(ay_max=0.0),
     ["LibraryConfig.ay_max", "0"]),
    ("ay-max-inf", lambda: LibraryConfig(ay_max=float("inf")),
     ["LibraryConfig.ay_max", "inf"]),
    ("car-following-str", lambda: PredictionConfig(car_following="no"),
     ["PredictionConfig.car_following", "'no'"]),
    ("car-following-T-negative", lambda: PredictionConfig(car_following_T=-1.0),
     ["PredictionConfig.car_following_T", "-1"]),
    ("fine-check-str", lambda: ControllerConfig(fine_safety_check="no"),
     ["ControllerConfig.fine_safety_check", "'no'"]),
    ("c-margin-float", lambda: VehicleGeometry(c_margin=3.0), ["VehicleGeometry.c_margin", "3.0"]),
    ("cfg-library-none", lambda: LFGCConfig(library=None), ["LFGCConfig.library", "None"]),
    ("road-lanes-bool", lambda: MergeRoad(n_main_lanes=True), ["MergeRoad.n_main_lanes", "True"]),
    ("road-end-huge", lambda: MergeRoad(accel_lane_end=-1e308),
     ["MergeRoad.accel_lane_end", "-1e+308"]),
    ("road-end-str", lambda: MergeRoad(accel_lane_end="300"),
     ["MergeRoad.accel_lane_end", "'300'"]),
    ("dt-fine-above-dT", lambda: LibraryConfig(dt_fine=1e308), ["dt_fine", "1e+308"]),
    ("dT-huge", lambda: LibraryConfig(dT=1e308), ["LibraryConfig.dT", "1e+308"]),
    ("length-huge", lambda: VehicleGeometry(length=1e308), ["VehicleGeometry.length", "1e+308"]),
    ("discount-str", lambda: LFGCConfig(reward=RewardConfig(discount="x")),
     ["RewardConfig.discount", "'x'"]),
    ("sigma-huge", lambda: EstimatorConfig(sigma_x=1e308), ["EstimatorConfig.sigma_x", "1e+308"]),
    # --- memory guards: the size is named
    ("mem-N20", lambda: LibraryConfig(N=20), ["N=20", "GB", "limit 4 GB"]),
    ("mem-dt-fine", lambda: LibraryConfig(dt_fine=1e-5), ["dt_fine=1e-05", "8.29 GB"]),
    # --- seeds
    ("seed-neg", lambda: generate_scenario(seed=-1), ["seed", "-1"]),
    ("specs-seed-neg", lambda: make_specs(["lfgc"], 3, seed=-1), ["seed", "-1"]),
    ("specs-n-neg", lambda: make_specs(["lfgc"], -5), ["n_per_variant", "-5"]),
]


@pytest.mark.parametrize(("build", "needles"), [c[1:] for c in LIBRARY_CASES],
                         ids=[c[0] for c in LIBRARY_CASES])
def test_library_input_is_refused_naming_field_and_value(build, needles):
    with pytest.raises(LFGCInputError) as info:
        build()
    msg = str(info.value)
    for needle in needles:
        assert needle in msg, (needle, msg)
    assert "np.float64" not in msg and "np.int64" not in msg


def test_memory_estimate_of_the_defaults_is_small_and_grows_with_the_grid():
    lib = LibraryConfig()
    # fine ego library: 162 x 41 x 16 x 8 B = 0.85 MB; game chunk: 4 x 64 x 162 x 81 x 4 x 8 B
    assert lib.memory_estimate() == pytest.approx(4 * 64 * 162 * 81 * 4 * 8)
    fine = LibraryConfig(dt_fine=1e-4)
    assert fine.memory_estimate() == pytest.approx(162 * 40001 * 16 * 8)


def test_the_controller_step_runs_the_plausibility_check():
    ctrl = SampledLFGC(CFG, ROAD)
    with pytest.raises(LFGCInputError, match=r"Observation\.ego speed.*-10"):
        ctrl.step(_obs(ego=_ego(vx=-10.0)))


def test_plausible_observations_pass():
    """The limits are not tighter than the model: speeds at the limits (+- the tolerance),
    a lane change in progress, the leftmost lane and a slightly turned vehicle pass."""
    _plausible(ego=_ego(vx=35.5))
    _plausible(ego=_ego(vx=0.0))
    _plausible(ego=_ego(el=2.9, y=3.0))
    _plausible(ego=_ego(lane=2.0, y=2 * W))
    _plausible(interacting=[[0.0, W, 0.0], [10.0, W, 50.0]], interacting_ids=(1, "b"),
               interacting_heading=[0.3, -0.3], environment=[[40.0, 2 * W, 30.0, 0.2]])


# ------------------------------------------------------------------------ model files
def _shipped_dir() -> Path:
    from lfgc_opt.learning.learned import package_model_dir

    return Path(str(package_model_dir()))


def _model_dir_with_checksums(tmp_path) -> Path:
    """Copies of the shipped models with a card holding the checksums of the copies."""
    src = _shipped_dir()
    card = {"sha256": {}}
    for name in ("leader.pt", "follower.pt"):
        shutil.copyfile(src / name, tmp_path / name)
        card["sha256"][name] = hashlib.sha256((tmp_path / name).read_bytes()).hexdigest()
    (tmp_path / "model_card.json").write_text(json.dumps(card))
    return tmp_path


def _rewrite(path: Path, change) -> None:
    import torch

    payload = torch.load(path, map_location="cpu", weights_only=True)
    change(payload)
    torch.save(payload, path)


def _scale(factor):
    def change(p):
        sd = p["state_dict"]
        sd["0.weight"] = sd["0.weight"] * factor
    return change


def _zero(p):
    for k in p["state_dict"]:
        p["state_dict"][k] = p["state_dict"][k] * 0


def _overwrite_50(p):
    w = p["state_dict"]["2.weight"].clone()
    w.view(-1)[:50] = 0.123
    p["state_dict"]["2.weight"] = w


def _float64_overflow(p):
    import torch

    w = p["state_dict"]["0.weight"].to(torch.float64)
    w[0, 0] = 1e300  # finite in float64, inf in float32
    p["state_dict"]["0.weight"] = w


MODEL_CASES = [
    ("fingerprint-str", lambda p: p.__setitem__("fingerprint", "abc"),
     ["leader.pt", "fingerprint", "str", "lfgc-opt train-policies"]),
    ("float32-overflow", _float64_overflow, ["leader.pt", "float32", "lfgc-opt train-policies"]),
    ("weights-x1e30", _scale(1e30), ["leader.pt", "checksum", "lfgc-opt train-policies"]),
    ("weights-zero", _zero, ["leader.pt", "checksum", "lfgc-opt train-policies"]),
    ("weights-50-overwritten", _overwrite_50, ["leader.pt", "checksum", "verify_checksum=False"]),
]


@pytest.mark.parametrize(("change", "needles"), [c[1:] for c in MODEL_CASES],
                         ids=[c[0] for c in MODEL_CASES])
def test_damaged_model_file_is_refused(tmp_path, change, needles):
    from lfgc_opt.learning.learned import LearnedPolicy, ModelFileError

    d = _model_dir_with_checksums(tmp_path)
    _rewrite(d / "leader.pt", change)
    with pytest.raises(ModelFileError) as info:
        LearnedPolicy.load(d, CFG, MergeRoad(accel_lane_end=350.0))
    msg = str(info.value)
    for needle in needles:
        assert needle in msg, (needle, msg)


def test_checksum_option_for_own_retrained_files(tmp_path, monkeypatch):
    """A file of one's own (here: weights changed by 1e-3 %, not in the card) is refused by
    default and loads with ``verify_checksum=False`` or ``LFGC_TRUST_MODEL_FILES=1``; a
    folder without a card names the option too."""
    from lfgc_opt.learning.learned import LearnedPolicy, ModelFileError

    road = MergeRoad(accel_lane_end=350.0)
    d = _model_dir_with_checksums(tmp_path)
    _rewrite(d / "follower.pt", _scale(1.00001))
    with pytest.raises(ModelFileError, match="follower.pt does not match its checksum"):
        LearnedPolicy.load(d, CFG, road)
    assert LearnedPolicy.load(d, CFG, road, verify_checksum=False).name == "learned"
    monkeypatch.setenv("LFGC_TRUST_MODEL_FILES", "1")
    assert LearnedPolicy.load(d, CFG, road).name == "learned"
    monkeypatch.delenv("LFGC_TRUST_MODEL_FILES")
    (d / "model_card.json").unlink()
    with pytest.raises(ModelFileError, match="model card .* is missing.*verify_checksum=False"):
        LearnedPolicy.load(d, CFG, road)


def test_repository_card_lists_the_checksums_of_the_repository_files():
    card = json.loads((REPO / "models" / "model_card.json").read_text())
    for name in ("leader.pt", "follower.pt"):
        digest = hashlib.sha256((REPO / "models" / name).read_bytes()).hexdigest()
        assert card["sha256"][name] == digest, name


def test_checksums_verified_against_the_card(tmp_path):
    from lfgc_opt.learning.learned import LearnedPolicy

    d = _model_dir_with_checksums(tmp_path)
    pol = LearnedPolicy.load(d, CFG, MergeRoad(accel_lane_end=350.0))
    assert set(pol.paths) == {"leader", "follower"}


# ------------------------------------------------------------------------------- NGSIM
def _ngsim_rows(vid=1, n=10, lane=6, first_frame=10):
    return [f"{vid} {first_frame + i} {n} 0 66.0 {100 + 4 * i} 0 0 15.0 6.0 2 40 0 {lane} 0 0 0 0"
            for i in range(n)]


def _write(tmp_path, lines, name="f.txt") -> Path:
    p = tmp_path / name
    p.write_text("\n".join(lines) + "\n")
    return p


NGSIM_CASES = [
    ("comma", lambda r: [x.replace(" ", ",") for x in r], 1,
     ["found 1", "','", "whitespace-separated", "10 bad lines", "lines 2, 3"]),
    ("lane-99", lambda r: [x.replace(" 6 0 0 0 0", " 99 0 0 0 0") if i == 4 else x
                           for i, x in enumerate(r)], 5, ["Lane_ID = 99", "[1, 8]"]),
    ("vid-1e30", lambda r: ["1e30" + x[1:] if i == 3 else x for i, x in enumerate(r)], 4,
     ["Vehicle_ID = 1e+30"]),
    ("local-y-1e300", lambda r: [x.replace(" 112 ", " 1e300 ") for x in r], 4,
     ["Local_Y = 1e+300"]),
    ("vid-fraction", lambda r: ["1.5" + x[1:] if i == 2 else x for i, x in enumerate(r)], 3,
     ["Vehicle_ID must be an integer, got 1.5"]),
    ("many-bad-lines", lambda r: [x + " x" if i % 3 == 0 else x for i, x in enumerate(r)], 1,
     ["expected 18 columns, found 19", "4 bad lines", "lines 4, 7, 10"]),
]


@pytest.mark.parametrize(("mutate", "line", "needles"), [c[1:] for c in NGSIM_CASES],
                         ids=[c[0] for c in NGSIM_CASES])
def test_ngsim_bad_file_names_line_field_and_value(tmp_path, mutate, line, needles):
    path = _write(tmp_path, mutate(_ngsim_rows()))
    with pytest.raises(NGSIMFormatError) as info:
        read_ngsim(path)
    err = info.value
    assert err.line == line
    msg = str(err)
    assert f"line {line}" in msg and str(path) in msg
    for needle in needles:
        assert needle in msg, (needle, msg)
    assert "np.float64" not in msg


def test_ngsim_non_ascii_byte_names_its_line(tmp_path):
    p = tmp_path / "na.txt"
    data = ("\n".join(_ngsim_rows()) + "\n").encode()
    k = data.index(b"\n", data.index(b"\n", data.index(b"\n") + 1) + 1)  # end of line 3
    p.write_bytes(data[:k + 6] + b"\xe9" + data[k + 7:])  # a byte in line 4
    with pytest.raises(NGSIMFormatError, match=r"line 4: not an ASCII text file \(byte 0xe9"):
        read_ngsim(p)


def test_ngsim_bad_lines_listed_up_to_the_limit(tmp_path):
    from lfgc_opt.data.ngsim import MAX_REPORTED_LINES

    rows = [x + " x" for x in _ngsim_rows(n=50)]
    with pytest.raises(NGSIMFormatError) as info:
        read_ngsim(_write(tmp_path, rows))
    err = info.value
    assert err.n_bad == 50 and len(err.others) == MAX_REPORTED_LINES - 1
    assert "50 bad lines" in str(err) and "and 30 more" in str(err)


# -------------------------------------------------------------------------- CommonRoad
CR_FILE = Path(os.environ.get("LFGC_US101_DIR", REPO.parent / "shared/data/us101-commonroad")
               ) / "USA_US101-14_1_T-1.xml"


def _crafted(tmp_path, name, edit) -> Path:
    pytest.importorskip("commonroad")
    if not CR_FILE.is_file():
        pytest.skip(f"US-101 CommonRoad file not found at {CR_FILE} (set LFGC_US101_DIR)")
    p = tmp_path / f"{name}.xml"
    p.write_text(edit(CR_FILE.read_text()))
    return p


def _first_obstacle_x(text, value):
    i = text.index("<dynamicObstacle")
    j = text.index("<x>", i)
    k = text.index("</x>", j)
    return text[:j] + f"<x>{value}</x>" + text[k + 4:]


def _second_velocity(text, value):
    i = text.index("<dynamicObstacle")
    for _ in range(2):
        i = text.index("<velocity>", i + 1)
    j = text.index("<exact>", i)
    k = text.index("</exact>", j)
    return text[:j] + f"<exact>{value}</exact>" + text[k + 8:]


def _first_vertex(text, value):
    j = text.index("<x>")
    k = text.index("</x>", j)
    return text[:j] + f"<x>{value}</x>" + text[k + 4:]


CR_CASES = [
    ("vertex-1e308", lambda t: _first_vertex(t, "1e308"), ["left_vertices", "1e+308"]),
    ("obstacle-nan", lambda t: _first_obstacle_x(t, "nan"), ["obstacle", "position", "nan"]),
    ("speed-1e300", lambda t: _second_velocity(t, "1e300"), ["obstacle", "velocity", "1e+300"]),
    ("dt-0", lambda t: t.replace('timeStepSize="0.1"', 'timeStepSize="0"'),
     ["timeStepSize = 0 s"]),
    ("dt-nan", lambda t: t.replace('timeStepSize="0.1"', 'timeStepSize="nan"'),
     ["timeStepSize = nan s"]),
]


@pytest.mark.parametrize(("edit", "needles"), [c[1:] for c in CR_CASES],
                         ids=[c[0] for c in CR_CASES])
def test_commonroad_implausible_values_are_refused(tmp_path, edit, needles):
    from lfgc_opt.data.commonroad import CommonRoadDataError, read_commonroad

    p = _crafted(tmp_path, "bad", edit)
    with pytest.raises(CommonRoadDataError) as info:
        read_commonroad(p)
    msg = str(info.value)
    assert p.name in msg
    for needle in needles:
        assert needle in msg, (needle, msg)


# ----------------------------------------------------------------------- command lines
def _script(name):
    spec = importlib.util.spec_from_file_location(name, REPO / "experiments" / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _cli_main(argv):
    from lfgc_opt.cli import main

    return main(argv)


def _unwritable(tmp_path) -> str:
    """A path below a regular file: not creatable, even for root."""
    f = tmp_path / "a-file"
    f.write_text("x")
    return str(f / "out")


def _bad_json(tmp_path) -> str:
    p = tmp_path / "bad.json"
    p.write_text("{not json")
    return str(p)


def _list_json(tmp_path) -> str:
    p = tmp_path / "list.json"
    p.write_text("[1, 2]")
    return str(p)


def _bad_range_json(tmp_path) -> str:
    p = tmp_path / "range.json"
    p.write_text(json.dumps({"scenario": {"ego_speed": [30.0, 10.0]}}))
    return str(p)


# (id, entry point, argv builder, substrings of the error line)
CLI_CASES = [
    ("run-controller", "cli", lambda t: ["run", "--controller", "nope"], ["--controller", "nope"]),
    ("lf-cases-xz", "cli", lambda t: ["experiment", "lf", "--cases", "xz"], ["--cases", "x, z"]),
    ("lf-cases-empty", "cli", lambda t: ["experiment", "lf", "--cases", ""],
     ["--cases ''", "no case"]),
    ("run-out", "cli", lambda t: ["run", "--out", _unwritable(t)], ["--out", "a-file"]),
    ("lf-out", "cli", lambda t: ["experiment", "lf", "--out", _unwritable(t)], ["--out"]),
    ("train-samples", "cli", lambda t: ["train-policies", "--samples", "-5"],
     ["--samples", "'-5'"]),
    ("train-epochs", "cli", lambda t: ["train-policies", "--epochs", "-3"], ["--epochs", "'-3'"]),
    ("train-batch", "cli", lambda t: ["train-policies", "--batch-size", "0"],
     ["--batch-size", "'0'"]),
    ("train-lr", "cli", lambda t: ["train-policies", "--lr", "nan"], ["--lr", "'nan'"]),
    ("train-hidden", "cli", lambda t: ["train-policies", "--hidden", "0"], ["--hidden", "'0'"]),
    ("train-hidden-text", "cli", lambda t: ["train-policies", "--hidden", "a,b"],
     ["--hidden", "'a,b'"]),
    ("train-lane-widths", "cli", lambda t: ["train-policies", "--lane-widths", "3,x"],
     ["--lane-widths", "'3,x'"]),
    ("train-lane-widths-order", "cli", lambda t: ["train-policies", "--lane-widths", "4.5,3"],
     ["--lane-widths", "'4.5,3'"]),
    ("train-out", "cli", lambda t: ["train-policies", "--out-dir", _unwritable(t)],
     ["--out-dir"]),
    ("cli-unknown", "cli", lambda t: ["bogus"], ["bogus"]),
    ("camp-n", "campaign", lambda t: ["--n", "-5"], ["--n", "'-5'"]),
    ("camp-nlp-budget", "campaign",
     lambda t: ["--n", "1", "--out", str(t / "c"), "--nlp-time-budget", "-1"],
     ["--nlp-time-budget", "nlp_time_budget", "-1"]),
    ("camp-workers", "campaign", lambda t: ["--workers", "0"], ["--workers", "'0'"]),
    ("camp-seed", "campaign", lambda t: ["--seed", "-1"], ["--seed", "'-1'"]),
    ("camp-variants-comma", "campaign", lambda t: ["--variants", ","], ["--variants", "','"]),
    ("camp-variants-bad", "campaign", lambda t: ["--variants", "lfgc,nope"], ["nope"]),
    ("camp-config-missing", "campaign", lambda t: ["--config", str(t / "none.json")],
     ["--config", "none.json", "does not exist"]),
    ("camp-config-bad", "campaign", lambda t: ["--config", _bad_json(t)],
     ["--config", "bad.json", "not valid JSON"]),
    ("camp-config-list", "campaign", lambda t: ["--config", _list_json(t)],
     ["--config", "list.json", "list"]),
    ("camp-config-range", "campaign", lambda t: ["--config", _bad_range_json(t)],
     ["range.json", "ego_speed"]),
    ("camp-compare", "campaign", lambda t: ["--out", str(t), "--compare", str(t / "nope")],
     ["--compare", "nope"]),
    ("camp-replay", "campaign", lambda t: ["--out", str(t / "nope"), "--replay", "x"],
     ["--out", "nope"]),
    ("camp-address", "campaign", lambda t: ["--backend", "dask", "--address",
                                            "tcp://127.0.0.1:1", "--out", str(t / "o")],
     ["--address", "tcp://127.0.0.1:1"]),
    ("camp-policy-dir", "campaign", lambda t: ["--policy-dir", "/nonexistent",
                                               "--out", str(t / "o")],
     ["--policy-dir", "/nonexistent"]),
    ("camp-out", "campaign", lambda t: ["--out", _unwritable(t)], ["--out"]),
    ("idm-cases", "idm_experiment", lambda t: ["--cases", "xz"], ["--cases", "x, z"]),
    ("idm-cases-empty", "idm_experiment", lambda t: ["--cases", ""], ["--cases ''"]),
    ("cmp-variants", "compare_variants", lambda t: ["--variants", "nope"], ["--variants", "nope"]),
    ("cmp-random", "compare_variants", lambda t: ["--random", "-1"], ["--random", "'-1'"]),
    ("cmp-cases", "compare_variants", lambda t: ["--cases", "q"], ["--cases", "q"]),
    ("bench-steps", "bench_controller", lambda t: ["--steps", "0"], ["--steps", "'0'"]),
    ("bench-out", "bench_controller", lambda t: ["--out", _unwritable(t) + "/b.json"],
     ["--out"]),
    ("refine-repeats", "bench_refine", lambda t: ["--repeats", "0"], ["--repeats", "'0'"]),
    ("refine-cases", "bench_refine", lambda t: ["--cases", "z"], ["--cases", "z"]),
    ("replay-controllers", "replay_us101", lambda t: ["--controllers", "nope", "--out",
                                                      str(t / "o")], ["--controllers", "nope"]),
    ("replay-ngsim-missing", "replay_us101", lambda t: ["--no-commonroad", "--ngsim",
                                                        str(t / "none.txt")],
     ["--ngsim", "none.txt"]),
    ("replay-data-dir", "replay_us101", lambda t: ["--data-dir", str(t / "nope")],
     ["CommonRoad directory", "nope"]),
    ("replay-nlp-budget", "replay_us101", lambda t: ["--nlp-time-budget", "-1", "--out",
                                                     str(t / "o")],
     ["--nlp-time-budget", "-1"]),
]


@pytest.mark.parametrize(("entry", "argv", "needles"), [c[1:] for c in CLI_CASES],
                         ids=[c[0] for c in CLI_CASES])
def test_cli_bad_flag_is_one_error_line_and_status_2(tmp_path, capsys, monkeypatch, entry,
                                                      argv, needles):
    monkeypatch.delenv("LFGC_DEBUG", raising=False)
    main = _cli_main if entry == "cli" else _script(entry).main
    args = argv(tmp_path)
    try:
        rc = main(args)
    except SystemExit as exc:  # argparse usage errors exit directly
        rc = exc.code
    err = capsys.readouterr().err
    assert rc == 2, (rc, err)
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), err
    assert "Traceback" not in err
    for needle in needles:
        assert needle in lines[0], (needle, lines[0])


def test_replay_exit_status_rule():
    rule = _script("replay_us101").exit_status
    ok = {"outcome": "success"}
    assert rule({"merges": [ok], "load_errors": []}) == 0
    assert rule({"merges": [ok], "load_errors": [{"file": "f", "reason": "r"}]}) == 1
    assert rule({"merges": [ok, {"outcome": "collision"}], "load_errors": []}) == 1
    assert rule({"merges": [{"outcome": "fail_to_merge"}], "load_errors": []}) == 0
    assert rule({"merges": [], "load_errors": []}) == 2
    assert rule({"merges": [], "load_errors": [{"file": "f", "reason": "r"}]}) == 2


def test_replay_with_every_file_broken_exits_2_and_prints_each_error_once(tmp_path, capfd):
    bad = tmp_path / "trajectories-0750am-0805am.txt"
    bad.write_text("1,2,3\n")
    rc = _script("replay_us101").main(["--no-commonroad", "--ngsim", str(bad), "--out",
                                       str(tmp_path / "o"), "--no-plots", "--policy", "exact"])
    out = capfd.readouterr()
    assert rc == 2
    text = out.out + out.err
    assert text.count("expected 18 columns, found 1") == 1, text
    assert "error: nothing ran" in out.err


def _run(args, env_extra=None):
    env = dict(os.environ, PYTHONPATH=str(REPO))
    env.pop("LFGC_DEBUG", None)
    env.update(env_extra or {})
    return subprocess.run([sys.executable, *args], capture_output=True, text=True, env=env,
                          cwd=str(REPO), timeout=120)


def test_cli_subprocess_error_line_and_debug_traceback():
    """As a user sees it: one line and status 2; --debug or LFGC_DEBUG=1 shows the
    traceback of a bad input raised inside the run."""
    r = _run(["-m", "lfgc_opt.cli", "experiment", "lf", "--cases", "xz"])
    assert r.returncode == 2 and r.stderr.strip().startswith("error: --cases 'xz'")
    assert "Traceback" not in r.stderr and len(r.stderr.strip().splitlines()) == 1
    r = _run(["-m", "lfgc_opt.cli", "--debug", "experiment", "lf", "--cases", "xz"])
    assert r.returncode != 0 and "Traceback" in r.stderr and "CLIError" in r.stderr
    r = _run(["-m", "lfgc_opt.cli", "experiment", "lf", "--cases", ""], {"LFGC_DEBUG": "1"})
    assert r.returncode != 0 and "Traceback" in r.stderr


def test_campaign_script_subprocess_error_line():
    r = _run([str(REPO / "experiments" / "campaign.py"), "--n", "-5"])
    assert r.returncode == 2 and r.stderr.startswith("error: argument --n")
    assert "Traceback" not in r.stderr


# -------------------------------------------------------- accepted on purpose (documented)
def test_documented_accepted_inputs():
    """docs/design.md "Inputs accepted on purpose": each is accepted as described."""
    # an empty observation list of any empty shape is "no vehicles"
    o = _obs(interacting=[], environment=())
    assert o.interacting.shape == (0, 3) and o.environment.shape == (0, 4)
    # lists are converted, ids may be str
    o = _obs(interacting=[[0.0, W, 25.0]], interacting_ids=["car-1"])
    assert o.interacting_ids == ("car-1",)
    # ego speed within the tolerance above the limit (a recorded ego at 35.9 m/s)
    _plausible(ego=_ego(vx=35.9))
    # an environment vehicle off the modelled road (recorded traffic on other lanes)
    _plausible(environment=[[10.0, 40.0, 25.0, 0.0]])
    # a replayed ego part-way through its lane change
    _scenario(ego_y=3.0)


def test_legacy_card_without_checksums_loads_with_a_warning(tmp_path):
    """Documented: a card written before checksums were recorded warns (once per card)."""
    from lfgc_opt.learning.learned import LearnedPolicy

    d = _model_dir_with_checksums(tmp_path)
    (d / "model_card.json").write_text(json.dumps({"seed": 0}))
    with pytest.warns(UserWarning, match="records no sha256 checksums"):
        LearnedPolicy.load(d, CFG, MergeRoad(accel_lane_end=350.0))


def test_campaign_replay_of_an_unknown_episode(tmp_path, capsys):
    from lfgc_opt.campaign import EPISODES_FILE

    (tmp_path / EPISODES_FILE).write_text("")
    rc = _script("campaign").main(["--out", str(tmp_path), "--replay", "lfgc-99999"])
    err = capsys.readouterr().err
    assert rc == 2 and err.startswith("error: ") and "lfgc-99999" in err, err
