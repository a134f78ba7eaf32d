"""Tests of lfgc_opt.reward: box overlap, the interval form, rewards of eq. (3) `eq:reward`."""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest
from hypothesis import assume, example, given, settings
from hypothesis import strategies as st

from lfgc_opt.config import LFGCConfig, RewardConfig, VehicleGeometry
from lfgc_opt.reward import (
    boxes_overlap,
    collision_free,
    discount_weights,
    overlap_interval,
    own_step_reward,
    pair_step_penalty,
    pair_step_penalty_interval,
)
from lfgc_opt.road import MergeRoad
from lfgc_opt.validation import LFGCInputError

CFG = LFGCConfig()
ROAD = MergeRoad()
SQ = (1.0, 1.0)  # half sizes of a 2 x 2 square
Q = math.pi / 4
R2 = math.sqrt(2.0)


# ----------------------------------------------------------------------- boxes_overlap
@pytest.mark.parametrize(
    ("pose1", "pose2", "expected"),
    [
        ((0, 0, 0), (2.0, 0, 0), False),  # touching faces is not an overlap
        ((0, 0, 0), (1.999, 0, 0), True),
        ((0, 0, 0), (2.0, 2.0, 0), False),  # touching corners
        ((0, 0, 0), (1.99, 1.99, 0), True),
        ((0, 0, 0), (0, -2.0, 0), False),
        ((0, 0, 0), (0.5, 0.3, 0), True),  # containment-ish
        # 45 deg square reaches sqrt(2) along x; the partner's left face at dx - 1
        ((0, 0, Q), (1 + R2 + 1e-6, 0, 0), False),
        ((0, 0, Q), (1 + R2 - 1e-3, 0, 0), True),
        # two 45 deg squares tip to tip along x
        ((0, 0, Q), (2 * R2 + 1e-6, 0, Q), False),
        ((0, 0, Q), (2 * R2 - 1e-3, 0, Q), True),
        # two 45 deg squares face to face along the diagonal (face normal (1, 1)/sqrt 2)
        ((0, 0, Q), (R2 + 1e-6, R2 + 1e-6, Q), False),
        ((0, 0, Q), (R2 - 1e-3, R2 - 1e-3, Q), True),
        # bounding boxes overlap but the boxes do not: |x|+|y| <= sqrt 2 vs [1,3]^2
        ((0, 0, Q), (2.0, 2.0, 0), False),
        ((0, 0, Q), (1.65, 1.65, 0), True),  # corner (0.65, 0.65): 1.3 < sqrt 2
        # 90 degrees is the same square
        ((0, 0, math.pi / 2), (1.999, 0, 0), True),
    ],
)
def test_boxes_overlap_hand_cases(pose1, pose2, expected):
    assert bool(boxes_overlap(*pose1, SQ, *pose2, SQ)) is expected
    assert bool(boxes_overlap(*pose2, SQ, *pose1, SQ)) is expected


def test_boxes_overlap_rectangles_hand_cases():
    car = (2.5, 1.0)  # 5 x 2
    assert boxes_overlap(0, 0, 0, car, 4.9, 0, 0, car)
    assert not boxes_overlap(0, 0, 0, car, 5.0, 0, 0, car)
    assert boxes_overlap(0, 0, 0, car, 0, 1.9, 0, car)
    assert not boxes_overlap(0, 0, 0, car, 0, 2.0, 0, car)
    # a car rotated 90 degrees occupies |x| <= 1, |y| <= 2.5
    assert not boxes_overlap(0, 0, math.pi / 2, car, 3.5, 0, 0, car)
    assert boxes_overlap(0, 0, math.pi / 2, car, 3.4, 0, 0, car)


def test_boxes_overlap_broadcasts():
    dx = np.array([[0.0, 1.5, 2.5], [3.0, -1.9, 10.0]])
    got = boxes_overlap(0.0, 0.0, 0.0, SQ, dx, 0.0, 0.0, SQ)
    assert got.shape == (2, 3)
    np.testing.assert_array_equal(got, [[True, True, False], [False, True, False]])


coord = st.floats(-10.0, 10.0)
angle = st.floats(-math.pi, math.pi)
half = st.tuples(st.floats(0.2, 5.0), st.floats(0.2, 3.0))


@settings(max_examples=200, deadline=None)
@given(x1=coord, y1=coord, p1=angle, h1=half, x2=coord, y2=coord, p2=angle, h2=half)
def test_boxes_overlap_symmetric_and_invariant(x1, y1, p1, h1, x2, y2, p2, h2):
    a = bool(boxes_overlap(x1, y1, p1, h1, x2, y2, p2, h2))
    assert a == bool(boxes_overlap(x2, y2, p2, h2, x1, y1, p1, h1))
    # skip exact ties (touching boxes) for the checks that perturb the poses by rounding
    grown = bool(boxes_overlap(x1, y1, p1, (h1[0] + 1e-9, h1[1] + 1e-9), x2, y2, p2, h2))
    shrunk = bool(boxes_overlap(x1, y1, p1, (h1[0] - 1e-9, h1[1] - 1e-9), x2, y2, p2, h2))
    assume(grown == shrunk)
    # a common translation does not matter; rotating by pi gives the same rectangle
    assert a == bool(boxes_overlap(x1 + 3.0, y1 - 7.0, p1, h1, x2 + 3.0, y2 - 7.0, p2, h2))
    assert a == bool(boxes_overlap(x1, y1, p1 + math.pi, h1, x2, y2, p2, h2))
    # a box always overlaps itself and a box with its centre inside it
    assert boxes_overlap(x1, y1, p1, h1, x1, y1, p2, h2)


@settings(max_examples=300, deadline=None)
@given(
    dx=st.floats(-20.0, 20.0),
    dy=st.floats(-6.0, 6.0),
    psi=st.floats(-1.45, 1.45),
    h_self=half,
    h_other=half,
)
@example(dx=3.0, dy=0.5, psi=0.0, h_self=(4.0, 1.25), h_other=(4.0, 1.25))
@example(dx=8.0, dy=0.0, psi=0.0, h_self=(4.0, 1.25), h_other=(4.0, 1.25))
@example(dx=7.9, dy=2.4, psi=0.0, h_self=(4.0, 1.25), h_other=(4.0, 1.25))
@example(dx=-3.0, dy=2.0, psi=-0.3, h_self=(4.0, 1.25), h_other=(4.0, 1.25))
def test_overlap_interval_agrees_with_boxes_overlap(dx, dy, psi, h_self, h_other):
    lo, hi = overlap_interval(dy, psi, h_self, h_other)
    assume(min(abs(dx - lo), abs(dx - hi)) > 1e-7)
    assert bool(lo < dx < hi) == bool(boxes_overlap(0.0, 0.0, psi, h_self, dx, dy, 0.0, h_other))


def test_overlap_interval_tiny_heading_is_warning_free():
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        lo, hi = overlap_interval(0.5, 1e-310, (4.0, 1.25), (4.0, 1.25))
    assert (float(lo), float(hi)) == pytest.approx((-8.0, 8.0))


def test_overlap_interval_tiny_heading_value():
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        lo, hi = overlap_interval(0.5, 1e-310, (4.0, 1.25), (4.0, 1.25))
    assert (float(lo), float(hi)) == pytest.approx((-8.0, 8.0))


def test_overlap_interval_hand_values():
    # axis-aligned equal boxes: overlap iff |dx| < a1 + a2 and |dy| < b1 + b2
    lo, hi = overlap_interval(0.5, 0.0, (4.0, 1.25), (4.0, 1.25))
    assert (float(lo), float(hi)) == (-8.0, 8.0)
    lo, hi = overlap_interval(2.5, 0.0, (4.0, 1.25), (4.0, 1.25))  # touching laterally
    assert (float(lo), float(hi)) == (math.inf, -math.inf)  # empty
    # broadcasting over (dy, psi)
    lo, hi = overlap_interval(np.zeros((3, 4)), np.full((3, 4), 0.1), (4.0, 1.25), (4.0, 1.25))
    assert lo.shape == hi.shape == (3, 4)


# ------------------------------------------------------------------- pair penalties
@pytest.mark.parametrize(
    ("dx", "dy", "penalty"),
    [
        (7.9, 0.0, 1100.0),  # c-zones 8 long overlap (and so do the s-zones)
        (8.0, 0.0, 100.0),  # c-zones touch; s-zones (16 long) overlap
        (15.9, 0.0, 100.0),
        (16.0, 0.0, 0.0),
        (0.0, 2.4, 1100.0),  # c-zones 2.5 wide
        (0.0, 2.6, 100.0),  # s-zones 2.7 wide
        (0.0, 2.7, 0.0),
        (0.0, 3.7, 0.0),  # adjacent lanes, side by side: no penalty
    ],
)
def test_pair_step_penalty_hand_values(dx, dy, penalty):
    assert VehicleGeometry().c_half == (4.0, 1.25)
    assert VehicleGeometry().s_half == (8.0, 1.35)
    assert float(pair_step_penalty(0.0, 0.0, 0.0, dx, dy, 0.0, CFG)) == penalty
    assert bool(collision_free(0.0, 0.0, 0.0, dx, dy, 0.0, CFG)) is (penalty < 1000)
    g = CFG.geometry
    lo_c, hi_c = overlap_interval(dy, 0.0, g.c_half, g.c_half)
    lo_s, hi_s = overlap_interval(dy, 0.0, g.s_half, g.s_half)
    got = pair_step_penalty_interval(dx, lo_c, hi_c, lo_s, hi_s, CFG.reward)
    assert float(got) == penalty


def test_discount_weights():
    np.testing.assert_allclose(discount_weights(CFG.reward, 4), [1.0, 0.8, 0.64, 0.512])
    np.testing.assert_allclose(discount_weights(RewardConfig(discount=0.5), 3), [1, 0.5, 0.25])


# --------------------------------------------------------------------- own rewards
@pytest.mark.parametrize(
    ("x", "y", "v", "psi", "v_des", "expected"),
    [
        # on road, acceleration lane: r3 = -3.7/3.7 = -1, r4 = -|20-25|/35
        (100.0, 0.0, 20.0, 0.0, 25.0, 5 * -1.0 - 5 / 35),
        # target lane, at the desired speed: no penalty at all
        (100.0, 3.7, 25.0, 0.0, 25.0, 0.0),
        # target lane, highway vehicle (v_des = v_max = 35) at 28 m/s
        (500.0, 3.7, 28.0, 0.0, 35.0, -7 / 35),
        # leftmost lane: r3 = -1
        (100.0, 7.4, 25.0, 0.0, 25.0, -5.0),
        # half way between lanes
        (100.0, 1.85, 30.0, 0.0, 25.0, -2.5 - 5 / 35),
        # past the end in the acceleration lane: off-road -500
        (310.0, 0.0, 25.0, 0.0, 25.0, -500.0 - 5.0),
        # front of the c-zone (4 m) just past the end
        (296.5, 0.0, 25.0, 0.0, 25.0, -500.0 - 5.0),
        (295.5, 0.0, 25.0, 0.0, 25.0, -5.0),
    ],
)
def test_own_step_reward_hand_values(x, y, v, psi, v_des, expected):
    got = own_step_reward(x, y, v, psi, CFG, ROAD, v_des)
    assert float(got) == pytest.approx(expected, abs=1e-12)


def test_own_step_reward_broadcasts_and_weights():
    cfg = LFGCConfig(reward=RewardConfig(w_collision=2000.0, w_offroad=50.0, w_target=2.0,
                                         w_speed=10.0))
    x = np.array([[100.0, 310.0], [400.0, 400.0]])
    got = own_step_reward(x, np.array([0.0, 3.7]), 21.0, 0.0, cfg, ROAD, 28.0)
    assert got.shape == (2, 2)
    r4 = -10.0 * 7 / 35
    np.testing.assert_allclose(got, [[-2.0 + r4, r4], [-50.0 - 2.0 + r4, r4]], atol=1e-12)


# ------------------------------------------------------------------------ config errors
@pytest.mark.parametrize(
    ("kwargs", "pattern"),
    [
        ({"w_collision": 400.0}, r"w_collision > w_offroad.*400\.0 <= 500\.0"),
        ({"w_speed": -1.0}, r"RewardConfig\.w_speed must be >= 0, got -1\.0"),
        ({"discount": 1.0}, r"RewardConfig\.discount must lie in \(0, 1\), got 1\.0"),
        ({"discount": 0.0}, r"RewardConfig\.discount must lie in \(0, 1\), got 0\.0"),
        ({"w_target": float("nan")}, r"RewardConfig\.w_target must be a finite number, got nan"),
        ({"ego_desired_speed": -5.0}, r"RewardConfig\.ego_desired_speed must be >= 0, got -5"),
    ],
)
def test_reward_config_validation(kwargs, pattern):
    with pytest.raises(LFGCInputError, match=pattern):
        RewardConfig(**kwargs)


@pytest.mark.parametrize(
    ("kwargs", "pattern"),
    [
        ({"length": -1}, r"VehicleGeometry\.length must be > 0, got -1"),
        ({"width": 0.0}, r"VehicleGeometry\.width must be > 0, got 0\.0"),
        ({"c_margin": (1.0,)}, r"VehicleGeometry\.c_margin must be \(long, lat\), got \(1\.0,\)"),
        ({"s_margin": (1.0, -0.5)}, r"VehicleGeometry\.s_margin\[1\] must be >= 0, got -0\.5"),
    ],
)
def test_vehicle_geometry_validation(kwargs, pattern):
    with pytest.raises(LFGCInputError, match=pattern):
        VehicleGeometry(**kwargs)


def test_vehicle_geometry_boxes():
    g = VehicleGeometry(length=4.0, width=1.8, c_margin=(2.0, 0.2), s_margin=(6.0, 0.6))
    assert g.footprint_half == (2.0, 0.9)
    assert g.c_half == pytest.approx((3.0, 1.0))
    assert g.s_half == pytest.approx((5.0, 1.2))


def _random_pairs(rng, shape, flat_share=0.2):
    dy = rng.uniform(-8.0, 8.0, shape)
    psi = rng.uniform(-0.6, 0.6, shape[-2:])
    psi[rng.random(psi.shape) < flat_share] = 0.0  # the s == 0 branch
    half_other = (rng.uniform(1.0, 9.0, shape[:1] + (1,) * (len(shape) - 1)),
                  rng.uniform(0.5, 2.0, shape[:1] + (1,) * (len(shape) - 1)))
    return dy, psi, (4.0, 1.25), half_other


@pytest.mark.parametrize("seed", range(4))
def test_overlap_interval_gathered_pass_is_the_dense_one_bit_for_bit(seed, monkeypatch):
    """The interval on the laterally close pairs only (the sparse pass) returns the very
    floats of the whole-array pass, empty intervals (inf, -inf) included."""
    from lfgc_opt import reward

    dy, psi, h_self, h_other = _random_pairs(np.random.default_rng(seed), (7, 30, 40))
    monkeypatch.setattr(reward, "SPARSE_OVERLAP_SHARE", 1.0)  # always gathered
    sparse = overlap_interval(dy, psi, h_self, h_other)
    monkeypatch.setattr(reward, "SPARSE_OVERLAP_SHARE", -1.0)  # always dense
    dense = overlap_interval(dy, psi, h_self, h_other)
    empty = np.isinf(dense[0])
    assert 0.05 < empty.mean() < 0.95  # both kinds of pairs are exercised
    for a, b in zip(sparse, dense):
        assert a.shape == b.shape == dy.shape
        assert np.array_equal(a, b)


@pytest.mark.parametrize("seed", range(4))
def test_boxes_overlap_aligned_equals_the_dense_interval_test(seed):
    """The culled (vehicle, sample) test gives the dense test's booleans exactly, and
    agrees with the separating-axis test away from touching configurations."""
    from lfgc_opt.reward import boxes_overlap_aligned

    rng = np.random.default_rng(seed)
    e, K, T = 12, 25, 30
    # vehicles spread over 300 m and four lanes (most far from the candidates), candidates
    # near the origin
    px = rng.uniform(-150.0, 150.0, (e, 1)) + rng.uniform(0.0, 30.0, (e, 1)) * np.arange(T) * 0.1
    py = rng.choice([0.0, 3.7, 7.4, 11.1], (e, 1)) + rng.uniform(-0.5, 0.5, (e, T))
    hx, hy = rng.uniform(2.0, 9.0, (e, T)), rng.uniform(0.8, 1.8, (e, T))
    x = rng.uniform(-20.0, 20.0, (K, 1)) + rng.uniform(0.0, 30.0, (K, 1)) * np.arange(T) * 0.1
    y = rng.uniform(-0.5, 4.2, (K, T))
    psi = rng.uniform(-0.3, 0.3, (K, T))
    half_self = (5.5, 1.5)
    got = boxes_overlap_aligned(px, py, (hx, hy), x, y, psi, half_self)
    lo, hi = overlap_interval(py[:, None] - y, psi, half_self, (hx[:, None], hy[:, None]))
    dx = px[:, None] - x
    want = (dx > lo) & (dx < hi)
    assert got.shape == (e, K, T)
    assert np.array_equal(got, want)
    assert 0 < want.sum() < want.size
    sat = boxes_overlap(x, y, psi, half_self, px[:, None], py[:, None], 0.0,
                        (hx[:, None], hy[:, None]))
    margin = np.minimum(np.abs(dx - lo), np.abs(dx - hi))
    clear = ~np.isfinite(margin) | (margin > 1e-6)
    assert np.array_equal(got[clear], sat[clear])
