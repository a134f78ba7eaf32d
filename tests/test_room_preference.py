"""The merge room is a preference, and the fallback ranks the contacts the ego causes
first (issue 10, session 8).

With the refiner carrying the stop rule (tests/test_refine_stop_rule.py) the refined
variants keep the merge room like the sampled one. Two stress episodes had collided with
the room on (refined-ipopt, weaving seed 0):

- episode 915 (session 7): merges at 11.9 s now;
- episode 119 (session 8, with the NLP's stop rows): the ego, postponing its lane change
  beside a car whose two roles were predicted alike, had a weaver close behind it in its
  own lane. Every candidate that could still stop before the end was predicted to be hit
  by the weaver (predicted as "leader": +2 m/s^2, then -4), every other one could not
  stop. The fallback ranked footprint contacts with *all* vehicles first, so a lane change
  into a gap whose car closed at 26 m/s (c-zone contact with both target-lane cars)
  outranked the stop in the lane (footprint contact only with the car behind), and the
  lane change collided.

Two changes: the room no longer makes a candidate infeasible -- the step prefers the
feasible candidates that keep it (``_Scores.with_room``) -- and the fallback's first keys
leave out the interacting vehicles wholly behind the ego in its lane
(``SampledLFGC.rear_in_lane``, ``_Scores.fallback_keys``). Environment vehicles are not
left out: the model predicts them deaf to the ego, and in the US-101 replay 18:352 a
recorded (non-reactive) car behind the ego in the acceleration lane ran into it when a
first version of the rule, which left them out as well, stopped the ego in the lane.
"""

from __future__ import annotations

import numpy as np
import pytest
from test_unmodelled_traffic import _episode

from lfgc_opt.config import LFGCConfig
from lfgc_opt.controller import Observation, SampledLFGC, _Scores
from lfgc_opt.road import MergeRoad
from lfgc_opt.trajectories import initial_ego_state

CFG = LFGCConfig()
ROAD = MergeRoad(accel_lane_end=300.0)


def _scores(n, **arrays) -> _Scores:
    base = dict(lib=None, fine=None, vi=np.arange(n), K=n, objective=np.zeros(n),
                pair_safe=np.ones(n), env_safe=np.ones(n), edges_ok=np.ones(n, bool),
                barrier_clear=np.ones(n, bool), overshoot=np.zeros(n),
                safety_prob=np.ones(n), feasible=np.ones(n, bool), preds=None,
                first_conflict=np.full(n, np.inf), motion_ok=np.ones(n, bool))
    base.update(arrays)
    return _Scores(**base)


def test_the_room_is_a_preference_among_the_feasible_candidates():
    feasible = np.array([True, True, False, True])
    s = _scores(4, feasible=feasible, keeps_room=np.array([False, True, True, False]))
    np.testing.assert_array_equal(s.with_room(), [False, True, False, False])
    assert s.keeps_room_any()
    # none of the feasible ones keeps the room: all feasible ones stay choosable (the
    # step's "room_relaxed" level)
    s = _scores(4, feasible=feasible, keeps_room=np.array([False, False, True, False]))
    np.testing.assert_array_equal(s.with_room(), feasible)
    assert not s.keeps_room_any()
    # no room configured: any feasible candidate; nothing feasible: a fallback
    assert _scores(4, feasible=feasible).with_room() is feasible
    assert _scores(4, feasible=feasible).keeps_room_any()
    assert not _scores(4, feasible=np.zeros(4, bool)).keeps_room_any()


def test_the_fallback_ranks_the_contacts_the_ego_causes_first():
    # m = 3 vehicles, two candidates, neither feasible. 0: stop in the lane -- footprint
    # contact with the car behind only (2 of 3 clear), no c-zone contact ahead; 1: a lane
    # change -- no footprint contact, but c-zone contact with both cars of the target
    # lane (1 of 3 clear), and it cannot stop before the end (overshoot 8 m).
    c = _scores(2, pair_safe=np.array([2.0, 1.0]), overshoot=np.array([0.0, 8.0]),
                objective=np.array([-900.0, -1000.0]), feasible=np.zeros(2, bool))
    physical = _scores(2, pair_safe=np.array([2.0, 3.0]))
    # without the car behind (m' = 2): physical 2 / 2 for both, c-zone 2 / 2 vs 0 / 2
    ahead = (_scores(2, pair_safe=np.array([2.0, 2.0])),
             _scores(2, pair_safe=np.array([2.0, 0.0])))

    def best(keys):
        return int(np.lexsort(keys[::-1])[-1])

    assert best(c.fallback_keys(physical)) == 1  # the old ranking: the lane change
    assert best(c.fallback_keys(physical, ahead)) == 0  # now: the stop in the lane
    # with no car behind, the keys rank as before (the first keys are the same arrays)
    k = c.fallback_keys(physical)
    assert k[1] is k[5] and k[2] is k[6]


def test_the_fallback_ranks_the_merge_room_lost_before_the_objective():
    """Two infeasible candidates that tie on drivability, contacts and the stop rule: the
    one whose waiting states lose less of the merge room ranks first, whatever the
    objective (0: accelerates, 3 m of room lost; 1: brakes, 0.5 m); a candidate that keeps
    the room (excess <= 0) loses nothing; without a room the objective decides."""
    def best(s):
        return int(np.lexsort(s.fallback_keys()[::-1])[-1])

    kw = dict(objective=np.array([-48.0, -182.0]), feasible=np.zeros(2, bool),
              motion_ok=np.zeros(2, bool), edges_ok=np.zeros(2, bool))
    s = _scores(2, room_excess=np.array([3.0, 0.5]), **kw)
    np.testing.assert_array_equal(s.fallback_keys()[4], [-3.0, -0.5])
    assert best(s) == 1
    np.testing.assert_array_equal(
        _scores(2, room_excess=np.array([-2.0, 0.5]), **kw).fallback_keys()[4], [0.0, -0.5])
    assert best(_scores(2, room_excess=np.array([-2.0, 0.5]), **kw)) == 0
    assert best(_scores(2, **kw)) == 0  # no room configured: the objective


def test_rear_in_lane_by_hand():
    ego = initial_ego_state(100.0, 0.0, 20.0)  # footprint x in [97.5, 102.5]
    w = ROAD.lane_width
    inter = np.array([[80.0, 0.0, 20.0],     # behind in the ego's lane: front at 82.5
                      [96.0, 0.3, 20.0],     # front at 98.5 > 97.5: beside, not behind
                      [80.0, w, 20.0],       # behind, but in the target lane
                      [120.0, 0.0, 20.0]])   # ahead
    env = np.array([[60.0, -0.4, 20.0, 0.0], [60.0, 2 * w, 20.0, 0.0]])
    obs = Observation(0.0, ego, inter, (1, 2, 3, 4), env,
                      interacting_size=np.array([[5.0, 2.0], [5.0, 2.0], [5.0, 2.0],
                                                 [5.0, 2.0]]))
    # environment vehicles (the two env rows, one behind in the lane) are never masked:
    # predicted at their own speed, deaf to the ego (US-101 18:352)
    ri = SampledLFGC(CFG, ROAD).rear_in_lane(obs)
    np.testing.assert_array_equal(ri, [True, False, False, False])
    # a 12 m truck whose centre is 16 m behind reaches to 4 m behind the ego's centre:
    # its front (x + 6 = 90) is behind the ego's rear (97.5)
    truck = Observation(0.0, ego, np.array([[84.0, 0.0, 20.0]]), (9,),
                        interacting_size=np.array([[12.0, 2.5]]))
    assert SampledLFGC(CFG, ROAD).rear_in_lane(truck).tolist() == [True]
    # Observation.without keeps every per-vehicle field aligned
    sub = obs.without(ri, np.array([True, False]))
    assert sub.interacting_ids == (2, 3, 4)
    np.testing.assert_array_equal(sub.interacting, inter[1:])
    np.testing.assert_array_equal(sub.environment, env[1:])
    np.testing.assert_array_equal(obs.without(ri).environment, env)  # kept by default
    assert sub.interacting_size.shape == (3, 2)


@pytest.mark.filterwarnings("ignore::UserWarning")
@pytest.mark.parametrize("seed, outcomes", [
    (8222523999674531389, ("success", "fail_to_merge")),  # weaving s0 ep 119
    (2294834526333020629, ("success",)),                  # weaving s0 ep 915
])
def test_the_refined_collisions_with_the_room_on_are_gone(seed, outcomes):
    sc, res = _episode("weaving", seed, "refined-ipopt")
    assert res.outcome in outcomes, (res.outcome, res.info.get("end_reason"))


@pytest.mark.filterwarnings("ignore::UserWarning")
def test_episode_119_collides_when_the_fallback_counts_the_car_behind(monkeypatch):
    # the same episode with every vehicle ranked alike (no car "behind in the lane"):
    # the fallback turns into the target lane at 10.1 s and collides
    monkeypatch.setattr(SampledLFGC, "rear_in_lane",
                        lambda self, obs: np.zeros(len(obs.interacting), bool))
    _, res = _episode("weaving", 8222523999674531389, "refined-ipopt")
    assert res.outcome == "collision"


@pytest.mark.filterwarnings("ignore::UserWarning")
def test_a_step_without_the_room_is_a_feasible_plan_not_a_fallback(monkeypatch):
    """Sampled, weaving seed 0, episode 787: at t = 10.8 s no library or emergency
    candidate keeps the merge room, but some can stop before the end. The step takes the
    best of those (``room_relaxed``, not a fallback) and the episode merges; with the
    room as a constraint (before session 8) that step was a fallback."""
    from lfgc_opt import controller

    seed = 1040569557450331229
    _, res = _episode("weaving", seed, "lfgc")
    assert res.outcome == "success"
    relaxed = [d for d in res.diagnostics if d.info.get("room_relaxed")]
    assert [round(d.time, 1) for d in relaxed] == [10.8]
    assert not relaxed[0].fallback and relaxed[0].feasible[relaxed[0].chosen]

    score = controller.SampledLFGC.score_candidates

    def room_as_constraint(self, *a, **k):
        t = score(self, *a, **k)
        if t["keeps_room"] is not None:
            t["feasible"] = t["feasible"] & t["keeps_room"]
        return t

    monkeypatch.setattr(controller.SampledLFGC, "score_candidates", room_as_constraint)
    _, old = _episode("weaving", seed, "lfgc")
    assert [round(d.time, 1) for d in old.diagnostics if d.fallback] == [10.8]


def test_an_undrivable_state_at_a_crawl_brakes_instead_of_accelerating():
    """highway-env merge-v0, 30 veh/km/lane, seed 9, t = 11.4 s (measured, session 14): the
    tracker has turned the ego 0.36 rad to the right at 1.8 m/s, 15 m before the barrier,
    just after a lane change began; no library or emergency candidate is drivable or on
    the road, every one can stop before the end and they tie on the contact keys. The
    fallback took the library's best objective, abort@0 accelerating at +1.74 m/s^2, and
    the ego crept into the barrier at t = 15.3 s. With the merge room lost as a key
    before the objective it takes the emergency stop (-5.75 m/s^2) and stops at
    x = 295.9 m (tests/test_highway_env.py replays the episode when highway-env is
    installed)."""
    from lfgc_opt.refine.variants import default_policy

    road = MergeRoad(lane_width=4.0, n_main_lanes=2, accel_lane_end=309.0,
                     merge_start_x=230.0)
    ego = np.array([294.1704, -0.0758, 1.8237, -0.6864, -3.7451, 0.3765, 0.1577, 0.0])
    inter = np.array([[266.0719, 4.0, 15.045], [230.9592, 4.0, 15.1049],
                      [195.9988, 4.0, 14.6909]])
    env = np.array([[291.2996, 8.0, 18.7717, 0.0], [300.984, 4.0, 14.8816, 0.0],
                    [241.8212, 8.0, 19.704, 0.0], [336.0256, 4.0, 14.8589, 0.0]])
    size = np.array([[5.0, 2.0]])
    obs = Observation(11.4, ego, inter, (20, 21, 22), env,
                      interacting_size=np.repeat(size, 3, axis=0),
                      environment_size=np.repeat(size, 4, axis=0))
    pol, _ = default_policy(CFG, road, "learned")
    plan = SampledLFGC(CFG, road, pol).step(obs)
    d = plan.diagnostics
    assert d.fallback and not np.any(d.feasible)
    assert d.info.get("emergency") is True
    assert plan.first_control[0] < -5.0  # brakes (was +1.74)
    assert plan.trajectory["x"][-1] - ego[0] < 1.0  # stops within a metre (was 8.7 m)
