"""Tests of lfgc_opt.validation and of the bad-input errors raised across the package: every
error is an LFGCInputError (a ValueError) naming the field and the offending value."""

from __future__ import annotations

import math

import numpy as np
import pytest

from lfgc_opt.config import LFGCConfig, LibraryConfig, VehicleGeometry
from lfgc_opt.controller import Observation
from lfgc_opt.game import solve_pair_games
from lfgc_opt.policies import ExactGamePolicy
from lfgc_opt.road import MergeRoad
from lfgc_opt.sim.simulator import Scenario, VehicleSpec
from lfgc_opt.trajectories import build_ego_library, initial_ego_state
from lfgc_opt.validation import (
    LFGCInputError,
    require_choice,
    require_finite,
    require_in_range,
    require_nonnegative,
    require_positive,
)

CFG = LFGCConfig()
ROAD = MergeRoad()


# ---------------------------------------------------------------------------- helpers
def test_error_type_is_a_value_error():
    assert issubclass(LFGCInputError, ValueError)


def test_require_finite():
    out = require_finite("state", [1, 2.5])
    assert out.dtype == float
    np.testing.assert_array_equal(out, [1.0, 2.5])
    with pytest.raises(LFGCInputError, match=r"^state must be finite, got .*nan.* in \[ 1\. nan\]"):
        require_finite("state", [1.0, np.nan])
    with pytest.raises(LFGCInputError, match=r"^speed must be finite, got .*-?inf"):
        require_finite("speed", -np.inf)
    # the first bad entry is the one reported
    with pytest.raises(LFGCInputError, match=r"got .*inf"):
        require_finite("x", [0.0, np.inf, np.nan])


@pytest.mark.parametrize(
    ("func", "args", "pattern"),
    [
        (require_positive, ("a", 0.0), r"^a must be > 0, got 0\.0$"),
        (require_positive, ("a", -2), r"^a must be > 0, got -2$"),
        (require_positive, ("a", math.nan), r"^a must be a finite number, got nan$"),
        (require_positive, ("a", "3"), r"^a must be a finite number, got '3'$"),
        (require_positive, ("a", None), r"^a must be a finite number, got None$"),
        (require_nonnegative, ("b", -1e-9), r"^b must be >= 0, got -1e-09$"),
        (require_nonnegative, ("b", math.inf), r"^b must be a finite number, got inf$"),
        (require_in_range, ("c", 1.5, 0.0, 1.0), r"^c must lie in \[0\.0, 1\.0\], got 1\.5$"),
        (require_in_range, ("c", -0.1, 0.0, 1.0), r"^c must lie in \[0\.0, 1\.0\], got -0\.1$"),
        (require_choice, ("colour", "red", ("blue", "green")),
         r"^unknown colour 'red'; expected one of blue, green$"),
    ],
)
def test_require_helpers_messages(func, args, pattern):
    with pytest.raises(LFGCInputError, match=pattern):
        func(*args)


def test_require_helpers_accept_and_return():
    assert require_positive("a", 2) == 2.0 and isinstance(require_positive("a", 2), float)
    assert require_positive("a", np.float32(0.5)) == 0.5
    assert require_nonnegative("b", 0) == 0.0
    assert require_in_range("c", 1.0, 0.0, 1.0) == 1.0  # closed interval
    assert require_in_range("c", 0.0, 0.0, 1.0) == 0.0
    assert require_choice("k", "a", ["a", "b"]) == "a"


# ------------------------------------------------------ bad inputs across the package
def _nan_state():
    s = initial_ego_state(0.0, 0.0, 25.0)
    s[2] = np.nan
    return s


def _inf_pair():
    return np.concatenate([initial_ego_state(0.0, 0.0, 25.0), [-10.0, 3.7, np.inf]])


@pytest.mark.parametrize(
    ("make", "pattern"),
    [
        # NaN / inf states
        (lambda: Observation(0.0, _nan_state()), r"Observation\.ego must be finite, got .*nan"),
        (lambda: Observation(0.0, initial_ego_state(0, 0, 25), [[0.0, np.inf, 25.0]], (1,)),
         r"Observation\.interacting must be finite, got .*inf"),
        (lambda: build_ego_library(_nan_state(), CFG.library, ROAD),
         r"ego planning state must be finite, got .*nan"),
        (lambda: ExactGamePolicy(CFG, ROAD).choose(_inf_pair(), "leader"),
         r"pair state must be finite, got .*inf"),
        (lambda: ExactGamePolicy(CFG, ROAD).first_control(_inf_pair(), "follower"),
         r"pair state must be finite, got .*inf"),
        # negative lengths
        (lambda: VehicleGeometry(length=-1), r"VehicleGeometry\.length must be > 0, got -1"),
        (lambda: MergeRoad(lane_width=-3), r"MergeRoad\.lane_width must be > 0, got -3"),
        # horizon too short for the lane change
        (lambda: LibraryConfig(N=2, dT=1.0),
         r"horizon too short for the lane change: N\*dT = 2\*1\.0 = 2 s < T_lc = 3 s"),
        (lambda: LibraryConfig(N=4, dT=0.5, dt_fine=0.1), r"horizon too short.*= 2 s < T_lc"),
        # unknown driver type
        (lambda: VehicleSpec(vehicle_id=1, x=0.0, v=25.0, driver="robot"),
         r"unknown driver type 'robot'; expected one of leader, follower, constant, idm, "
         r"idm_yield"),
        # a scenario starting past the lane end
        (lambda: Scenario(name="late", ego_x=300.0, ego_v=25.0, vehicles=()),
         r"impossible scenario 'late': the ego starts at x = 300\.0 m, at or past the end of "
         r"the acceleration lane \(300\.0 m\)"),
        (lambda: Scenario(name="late2", ego_x=120.0, ego_v=25.0, vehicles=(),
                          road=MergeRoad(accel_lane_end=100.0)),
         r"impossible scenario 'late2'.*x = 120\.0 m.*\(100\.0 m\)"),
    ],
)
def test_bad_input_errors_name_field_and_value(make, pattern):
    with pytest.raises(LFGCInputError, match=pattern):
        make()


def test_unknown_role_string_in_solve_pair_games():
    ps = np.concatenate([initial_ego_state(0.0, 0.0, 25.0), [-10.0, 3.7, 25.0]])[None]
    with pytest.raises(ValueError, match=r"unknown role 'chief'; expected 'leader' or 'follower'"):
        solve_pair_games(ps, "chief", CFG, ROAD)
    with pytest.raises(ValueError, match=r"unknown role 3; expected 0 \(leader\) or 1"):
        solve_pair_games(ps, 3, CFG, ROAD)


# ------------------------------------------------------------------------- simulator
def test_vehicle_spec_validation():
    VehicleSpec(vehicle_id=1, x=0.0, v=25.0, driver="idm_yield")  # fine
    with pytest.raises(LFGCInputError, match=r"vehicle 3 x must be finite, got .*nan"):
        VehicleSpec(vehicle_id=3, x=math.nan, v=25.0)
    with pytest.raises(LFGCInputError, match=r"vehicle 3 v must be finite, got .*inf"):
        VehicleSpec(vehicle_id=3, x=0.0, v=math.inf)
    with pytest.raises(LFGCInputError, match=r"vehicle 4 speed must be >= 0, got -1\.0"):
        VehicleSpec(vehicle_id=4, x=0.0, v=-1.0)


def test_scenario_validation():
    ok = Scenario(name="ok", ego_x=0.0, ego_v=25.0,
                  vehicles=(VehicleSpec(1, -10.0, 25.0), VehicleSpec(2, -30.0, 25.0, lane=2)))
    assert len(ok.vehicles) == 2
    with pytest.raises(LFGCInputError, match=r"ego x must be finite, got .*nan"):
        Scenario(name="s", ego_x=math.nan, ego_v=25.0, vehicles=())
    with pytest.raises(LFGCInputError, match=r"ego speed must be >= 0, got -3\.0"):
        Scenario(name="s", ego_x=0.0, ego_v=-3.0, vehicles=())
    with pytest.raises(LFGCInputError, match=r"scenario 'dup' has duplicate vehicle ids \[1, 1\]"):
        Scenario(name="dup", ego_x=0.0, ego_v=25.0,
                 vehicles=(VehicleSpec(1, -10.0, 25.0), VehicleSpec(1, -30.0, 25.0)))
    # lane 0 (the acceleration lane) holds vehicles too, but not on top of the ego
    with pytest.raises(LFGCInputError,
                       match=r"vehicle 2 at \(x, y\) = \(0, 0\) m overlaps the ego"):
        Scenario(name="s", ego_x=0.0, ego_v=25.0, vehicles=(VehicleSpec(2, 0.0, 25.0, lane=0),))
    assert Scenario(name="s", ego_x=0.0, ego_v=25.0,
                    vehicles=(VehicleSpec(2, 30.0, 20.0, lane=0),)).vehicles[0].lane == 0
    with pytest.raises(LFGCInputError, match=r"vehicle 2 lane 3 is not a lane of the road "
                                             r"\(0 = acceleration lane, 1\.\.2 main lanes\)"):
        Scenario(name="s", ego_x=0.0, ego_v=25.0, vehicles=(VehicleSpec(2, 0.0, 25.0, lane=3),))


@pytest.mark.parametrize("duration", [math.nan, -5.0, math.inf, 0.0])
def test_scenario_rejects_bad_duration(duration):
    with pytest.raises(LFGCInputError, match=r"duration"):
        Scenario(name="s", ego_x=0.0, ego_v=25.0, vehicles=(), duration=duration)


def test_vehicle_spec_rejects_non_positive_headway():
    with pytest.raises(LFGCInputError, match=r"T must be > 0, got -1\.0"):
        VehicleSpec(vehicle_id=1, x=0.0, v=25.0, driver="idm", T=-1.0)


def test_scenario_rejects_non_integer_lane():
    with pytest.raises(LFGCInputError, match=r"lane 1\.5"):
        Scenario(name="s", ego_x=0.0, ego_v=25.0, vehicles=(VehicleSpec(2, 0.0, 25.0, lane=1.5),))


def test_observation_rejects_bad_vehicle_sizes():
    import numpy as np

    from lfgc_opt.controller import Observation
    from lfgc_opt.trajectories import initial_ego_state

    with pytest.raises(LFGCInputError, match=r"Observation.interacting_size must hold 1 positive"):
        Observation(0.0, initial_ego_state(0.0, 0.0, 25.0), np.array([[-8.0, 3.7, 25.0]]), (1,),
                    interacting_size=np.array([[5.0, -2.0]]))


def test_library_config_rejects_psi_max_out_of_range():
    from lfgc_opt.config import LibraryConfig

    with pytest.raises(LFGCInputError, match=r"LibraryConfig.psi_max must lie in"):
        LibraryConfig(psi_max=3.0)
