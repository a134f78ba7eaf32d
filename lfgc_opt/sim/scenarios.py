"""Built-in scenarios: the paper's experiments (Sec. V-A, V-B).

The paper does not give the initial conditions of its figures; these are *chosen* to
reproduce its setting: dense traffic of three interacting vehicles in the target lane
near the ego, which starts the forced merge in the acceleration lane at the same speed.
Vehicles are numbered front to back (vehicle 1 is the front-most).
"""

from __future__ import annotations

from ..road import MergeRoad
from .simulator import Scenario, VehicleSpec

#: Leader/follower cases of Sec. V-A: roles of vehicles 1, 2, 3 and the slot the ego must
#: merge into (number of interacting vehicles ahead of it after the merge).
LF_CASES = {
    "a": (("leader", "leader", "leader"), 3),
    "b": (("leader", "follower", "follower"), 1),
    "c": (("leader", "leader", "follower"), 2),
    "d": (("follower", "follower", "follower"), 0),
}

LF_ROAD = MergeRoad(lane_width=3.7, n_main_lanes=2, accel_lane_end=350.0)
LF_SPEED = 25.0  # m/s, everyone's initial speed
LF_POSITIONS = (-8.0, -28.0, -48.0)  # initial x of vehicles 1, 2, 3 (ego at x = 0)


def leader_follower_scenario(case: str) -> Scenario:
    """Scenario of case (a)-(d) of Sec. V-A."""
    if case not in LF_CASES:
        raise ValueError(f"unknown leader/follower case {case!r}; expected one of a, b, c, d")
    roles, _ = LF_CASES[case]
    vehicles = tuple(
        VehicleSpec(vehicle_id=i + 1, x=x, v=LF_SPEED, lane=1, driver=role)
        for i, (x, role) in enumerate(zip(LF_POSITIONS, roles))
    )
    return Scenario(name=f"lf-{case}", ego_x=0.0, ego_v=LF_SPEED, vehicles=vehicles,
                    road=LF_ROAD, duration=30.0)
