"""Drivers of the simulated highway vehicles (Sec. V).

Each driver is a small class with its parameters as attributes (highway-env style). At
every control instant the world asks it for a commanded acceleration (``plan``); at every
fine step it may adjust it (``acceleration``), which is where the car-following guard
lives.

Car-following guard (how a game-playing driver avoids the vehicle ahead in its lane):
the pairwise game only models (ego, k), so a leader/follower driver could otherwise drive
into the vehicle ahead of it. At every fine step the applied acceleration is
``min(game acceleration, IDM acceleration towards the vehicle ahead)`` whenever the gap
is below the IDM's desired gap (eqs. (27)-(29) `eq:IDM_1`-`eq:IDM_3` with time headway 0.5 s,
s0 = 2 m, no desired-speed term), i.e. whenever the IDM would brake. "Ahead in its lane" means ahead
and laterally overlapping its *current* lane (a lane width around its y; the ego counts once
its body enters it; a vehicle with a scripted lane change also watches the lane it changes
into, from 1 s before the change) -- :meth:`lfgc_opt.sim.simulator.World.front_gap`. For a
vehicle in the acceleration lane the lane end is a standing obstacle at
``road.accel_lane_end``: an IDM driver there stops before it. The guard never increases
the game's acceleration, so on an open road the driver is exactly the game's leader or
follower.

IDM equations: eqs. (27)-(29) `eq:IDM_1`-`eq:IDM_3` of the paper (acceleration (28), desired
gap (29) `eq:IDM_3`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .validation import LFGCInputError


@dataclass(frozen=True)
class IDMParams:
    """Intelligent driver model (eqs. (27)-(29) `eq:IDM_1`-`eq:IDM_3`), the paper's Table I."""

    v0: float = 32.0  # desired speed [m/s]
    s0: float = 2.0  # minimum spacing [m]
    a_max: float = 4.0  # maximum acceleration [m/s^2]
    b: float = 3.0  # comfortable deceleration [m/s^2]
    delta: float = 4.0  # acceleration exponent
    T: float = 1.0  # desired time headway [s]
    a_min: float = -8.0  # physical braking limit [m/s^2]


def idm_acceleration(v, gap, dv, p: IDMParams):
    """IDM acceleration, eq. (28) (after `eq:IDM_1`) with the desired gap of eq. (29) `eq:IDM_3`.

    ``gap``: bumper-to-bumper distance to the target vehicle (inf if none), ``dv``:
    v - v_target (closing speed). Clipped to [a_min, a_max].
    """
    v = np.asarray(v, dtype=float)
    s_star = p.s0 + np.maximum(0.0, v * p.T + v * dv / (2.0 * np.sqrt(p.a_max * p.b)))
    with np.errstate(divide="ignore"):
        interaction = np.where(np.isfinite(gap), (s_star / np.maximum(gap, 0.1)) ** 2, 0.0)
    acc = p.a_max * (1.0 - (v / p.v0) ** p.delta - interaction)
    return np.clip(acc, p.a_min, p.a_max)


class Driver:
    """Base driver: constant speed."""

    kind = "constant"
    guard = IDMParams(v0=np.inf, T=0.5)

    def plan(self, world, idx: int) -> float:
        """Commanded acceleration for the next control period."""
        return 0.0

    def acceleration(self, world, idx: int, commanded: float) -> float:
        """Applied acceleration at this fine step."""
        return commanded


class ConstantSpeedDriver(Driver):
    kind = "constant"


class GameDriver(Driver):
    """Plays the exact leader-follower game against the ego in ``role``, re-planning every
    control period and applying the first control of its optimal trajectory."""

    def __init__(self, role: str, policy):
        if role not in ("leader", "follower"):
            raise LFGCInputError(f"GameDriver role must be 'leader' or 'follower', got {role!r}")
        self.role = role
        self.kind = role
        self.policy = policy

    def plan(self, world, idx: int) -> float:
        pair = np.concatenate([world.ego_state, world.states[idx]])[None]
        return float(self.policy.first_control(pair, self.role)[0])

    def acceleration(self, world, idx: int, commanded: float) -> float:
        gap, dv = world.front_gap(idx)
        if not np.isfinite(gap):
            return commanded
        guard = float(idm_acceleration(world.states[idx, 2], gap, dv, self.guard))
        return min(commanded, guard) if guard < 0 else commanded


class IDMDriver(Driver):
    """IDM (eqs. (27)-(29) `eq:IDM_1`-`eq:IDM_3`) following its front vehicle, or the ego when
    ``yield_to_ego``.

    A yielding driver treats the ego as its target vehicle as soon as the ego is ahead of
    it (the paper: "follow the ego vehicle with time headway T") and keeps following the
    vehicle ahead in its own lane too: it applies the lower of the two IDM accelerations.
    (Until session 7 it followed whichever of the two was *closer*: following the ego
    in the acceleration lane at 19 m/s it closed on a car of its own lane at 7.5 m/s and
    ran into it when that car braked -- dense_slow seed 1, episode 124, a collision
    between two simulated drivers.)
    """

    def __init__(self, T: float = 1.0, yield_to_ego: bool = False, params: IDMParams | None = None):
        base = params or IDMParams()
        if not T > 0:
            raise LFGCInputError(f"IDMDriver.T must be > 0, got {T!r}")
        self.params = IDMParams(base.v0, base.s0, base.a_max, base.b, base.delta, T, base.a_min)
        self.yield_to_ego = yield_to_ego
        self.kind = "idm_yield" if yield_to_ego else "idm"

    def acceleration(self, world, idx: int, commanded: float) -> float:
        v = world.states[idx, 2]
        gap, dv = world.front_gap(idx)
        a = float(idm_acceleration(v, gap, dv, self.params))
        if self.yield_to_ego:
            g_e, dv_e = world.gap_to_ego(idx)
            if np.isfinite(g_e):
                a = min(a, float(idm_acceleration(v, g_e, dv_e, self.params)))
        return a


DRIVER_KINDS = ("leader", "follower", "constant", "idm", "idm_yield", "replay")
