"""The paper's IDM experiment (Sec. V-B): interacting vehicles driven by the IDM.

Three interacting vehicles (numbered front to back) drive in the target lane behind a
fourth, constant-speed vehicle that the ego treats as an environment vehicle
(``interacting=False``, predicted at constant speed). Each interacting vehicle follows
either its front vehicle (``'idm'``) or, if it yields, the ego (``'idm_yield'``) with the
IDM of eqs. (27)-(29) `eq:IDM_1`-`eq:IDM_3` (:mod:`lfgc_opt.drivers`, parameters of Table I)
and a time headway ``T``. The four cases of Fig. 7 and the slot the ego merges into (number of
interacting vehicles ahead of it after the merge):

====  =====================================================  ============================
case  drivers (vehicle 1, 2, 3)                              expected merge
====  =====================================================  ============================
(a)   1 yields (T = 1 s); 2, 3 follow the front (T = 0.5 s)  in front of vehicle 1 (0)
(b)   2 yields (T = 0.5 s); 1, 3 follow the front (0.5 s)    between vehicles 1 and 2 (1)
(c)   all follow the front, T = 0.5 s                        behind all three (3)
(d)   all follow the front, T = 1.5 s                        between vehicles 1 and 2 (1)
====  =====================================================  ============================

Initial conditions (*choose*: the paper does not give them). One geometry serves all
four cases; it is the leader/follower geometry of :mod:`lfgc_opt.sim.scenarios` plus
vehicle 4:

- road :data:`IDM_ROAD` = :data:`~lfgc_opt.sim.scenarios.LF_ROAD` (3.7 m lanes, two main
  lanes, acceleration lane ending at x = 350 m);
- ego at x = 0 in the acceleration lane, everyone at :data:`IDM_SPEED` = 25 m/s;
- vehicles 1, 2, 3 at x = -8, -28, -48 m (:data:`IDM_POSITIONS`): 20 m between centres,
  15 m bumper to bumper, the IDM equilibrium gap for T = 0.5 s at 25 m/s
  (s0 + v T = 14.5 m), so the T = 0.5 s platoon starts (nearly) in equilibrium;
- vehicle 4 at x = 60 m (:data:`IDM_FRONT_X`), 25 m/s constant: 68 m ahead of
  vehicle 1 between centres, far enough that vehicle 1 does not brake for it even with
  T = 1.5 s (desired gap 2 + 37.5 = 39.5 m < 63 m), so in every case except (a) vehicle 1
  speeds up towards v0 = 32 m/s and drives past the ego.

The IDM's desired speed v0 = 32 m/s is above the traffic speed, so a non-yielding
vehicle on an open road accelerates (it looks like a game *leader*); a vehicle whose
gap is below its desired gap brakes (it looks like a *follower*). A yielding vehicle
treats the ego as its target vehicle as soon as the ego is ahead of it and nearer than
its front vehicle (:class:`~lfgc_opt.drivers.IDMDriver`); in case (b) that is only after
vehicle 1 has passed the ego.

Measured (``experiments/idm_experiment.py``, default config): all four cases end in the
expected slot without collision, with the shipped learned networks and with the exact
game alike (merge at t = 4, 9, 17, 8 s). The beliefs match the paper's narrative except
in case (b): vehicle 2 first follows vehicle 1 (which is closer than the ego until it
has passed it) and so speeds up like a leader, and P(leader) of vehicle 2 stays near 1;
the ego still merges between vehicles 1 and 2 because vehicle 2's yielding (from
t ~ 4 s) keeps the gap open. Sensitivity of the chosen geometry: vehicle 4 at 60-80 m
works; at 50 m vehicle 1 (T = 1.5 s) brakes slightly for vehicle 4 in case (d), looks
like a follower, and the ego merges in front of it (slot 0 instead of 1).
"""

from __future__ import annotations

from .scenarios import LF_ROAD
from .simulator import Scenario, VehicleSpec

#: IDM cases of Sec. V-B: ``case -> (((driver, T) of vehicles 1, 2, 3), expected slot)``.
IDM_CASES = {
    "a": ((("idm_yield", 1.0), ("idm", 0.5), ("idm", 0.5)), 0),
    "b": ((("idm", 0.5), ("idm_yield", 0.5), ("idm", 0.5)), 1),
    "c": ((("idm", 0.5), ("idm", 0.5), ("idm", 0.5)), 3),
    "d": ((("idm", 1.5), ("idm", 1.5), ("idm", 1.5)), 1),
}

IDM_ROAD = LF_ROAD
IDM_SPEED = 25.0  # m/s, initial speed of the ego and of vehicles 1-4
IDM_POSITIONS = (-8.0, -28.0, -48.0)  # initial x of vehicles 1, 2, 3 (ego at x = 0)
IDM_FRONT_X = 60.0  # initial x of vehicle 4 (constant speed, environment vehicle)
IDM_FRONT_ID = 4
IDM_DURATION = 30.0  # s


def idm_scenario(case: str) -> Scenario:
    """Scenario of case (a)-(d) of Sec. V-B."""
    if case not in IDM_CASES:
        raise ValueError(f"unknown IDM case {case!r}; expected one of a, b, c, d")
    drivers, _ = IDM_CASES[case]
    vehicles = [
        VehicleSpec(vehicle_id=i + 1, x=x, v=IDM_SPEED, lane=1, driver=kind, T=T)
        for i, (x, (kind, T)) in enumerate(zip(IDM_POSITIONS, drivers))
    ]
    vehicles.append(VehicleSpec(vehicle_id=IDM_FRONT_ID, x=IDM_FRONT_X, v=IDM_SPEED, lane=1,
                                driver="constant", interacting=False))
    return Scenario(name=f"idm-{case}", ego_x=0.0, ego_v=IDM_SPEED, vehicles=tuple(vehicles),
                    road=IDM_ROAD, duration=IDM_DURATION)


def describe_case(case: str) -> str:
    """Short label of a case's drivers, e.g. ``'yield T=1, idm T=0.5, idm T=0.5'``."""
    drivers, _ = IDM_CASES[case]
    return ", ".join(f"{'yield' if k == 'idm_yield' else 'front'} T={T:g}" for k, T in drivers)
