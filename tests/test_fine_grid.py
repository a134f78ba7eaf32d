"""One fine-grid interpolation of the interacting vehicles' predictions (issue 13).

``controller.fine_positions`` is used by the sampled controller's 0.1 s safety check and,
through ``refine.refiner.fine_predictions``, by the NLP. Until session 6 the two differed
(the controller interpolated each step at its average acceleration, the NLP integrated the
library acceleration with the speed limits; up to 0.49 m where a predicted vehicle reached
a speed limit inside a step, measured by experiments/fine_grid_gap.py). These tests pin
the exact positions by hand and the agreement with an independent integration.
"""

import numpy as np
import pytest

from lfgc_opt.config import LFGCConfig
from lfgc_opt.controller import fine_positions
from lfgc_opt.dynamics import longitudinal_step
from lfgc_opt.refine.refiner import fine_predictions

CFG = LFGCConfig()
LIB = CFG.library


def _predicted(v0, accels):
    """(1, 2, N+1, 2) [x, v] predictions integrated exactly with the highway limits, and
    the same motion on the fine grid (1, 2, N*sub+1) integrated independently."""
    x, v = [0.0], [v0]
    fine = []
    for a in accels:
        for j in range(LIB.substeps):
            xs, _ = longitudinal_step(np.array(x[-1]), np.array(v[-1]), np.array(a),
                                      j * LIB.dt_fine, *LIB.highway_v_limits)
            fine.append(float(xs))
        xn, vn = longitudinal_step(np.array(x[-1]), np.array(v[-1]), np.array(a), LIB.dT,
                                   *LIB.highway_v_limits)
        x.append(float(xn))
        v.append(float(vn))
    fine.append(x[-1])
    pr = np.zeros((1, 2, LIB.N + 1, 2))
    pr[..., 0], pr[..., 1] = x, v
    return pr, np.broadcast_to(np.array(fine), (1, 2, len(fine)))


def _exact(pr):
    return fine_positions(pr[..., 0], pr[..., 1], LIB.dT, LIB.substeps, LIB.highway_v_limits)


@pytest.mark.parametrize("v0, accels", [
    (20.0, [-4.0, 2.0, 0.0, -4.0]),   # no limit reached
    (10.0, [-4.0, -4.0, -4.0, -4.0]),  # into the 8 m/s floor in the first step
    (9.0, [-4.0, 2.0, -4.0, -4.0]),    # floor, off it, floor again
    (33.5, [2.0, 2.0, -4.0, 2.0]),     # into the 35 m/s ceiling mid-step
])
def test_the_one_interpolation_is_the_exact_integration(v0, accels):
    pr, fine = _predicted(v0, accels[:LIB.N])
    x = _exact(pr)
    np.testing.assert_allclose(x, fine, atol=1e-9)
    # the NLP reads the same positions
    np.testing.assert_array_equal(fine_predictions(pr, CFG, x.shape[-1])[..., 0], x)


def test_braking_into_the_speed_floor_by_hand():
    # 10 m/s at -4 m/s^2 reaches the 8 m/s floor at 0.5 s and holds it. At t = 0.9 s:
    # 10 * 0.5 - 2 * 0.5^2 + 8 * 0.4 = 7.7 m. The session-5 interpolation (constant
    # (8 - 10) / 1 m/s^2 over the step, kept without ``v_limits``) gave
    # 10 * 0.9 - 1 * 0.9^2 = 8.19 m, 0.49 m ahead; both agree at the control samples.
    assert LIB.highway_v_limits[0] == 8.0 and LIB.dT == 1.0 and LIB.substeps == 10
    pr, _ = _predicted(10.0, [-4.0] * LIB.N)
    x = _exact(pr)
    old = fine_positions(pr[..., 0], pr[..., 1], LIB.dT, LIB.substeps)
    assert x[0, 0, 9] == pytest.approx(7.7)
    assert old[0, 0, 9] == pytest.approx(8.19)
    assert np.max(np.abs(x - old)) == pytest.approx(0.49)
    assert np.max(np.abs(x - old)[..., ::LIB.substeps]) == 0.0


def test_steps_within_the_limits_are_bitwise_the_average_acceleration_formula():
    # Only steps that end at a limit they were not at are recomputed; the others keep
    # x0 + v0 s + (a / 2) s^2 exactly (the sampled controller's decisions elsewhere are
    # bitwise those of session 5).
    rng = np.random.default_rng(0)
    v = rng.uniform(9.0, 30.0, size=(50, LIB.N + 1))
    x = np.cumsum(np.concatenate([np.zeros((50, 1)), v[:, :-1] * LIB.dT], axis=1), axis=1)
    a = fine_positions(x, v, LIB.dT, LIB.substeps, LIB.highway_v_limits)
    b = fine_positions(x, v, LIB.dT, LIB.substeps)
    assert np.array_equal(a, b)


def test_speeds_on_the_fine_grid():
    pr, _ = _predicted(10.0, [-4.0, 2.0, 0.0, 0.0][:LIB.N])
    _, v = fine_positions(pr[..., 0], pr[..., 1], LIB.dT, LIB.substeps,
                          LIB.highway_v_limits, speeds=True)
    assert v[0, 0, 3] == pytest.approx(8.8)  # 10 - 4 * 0.3
    assert v[0, 0, 7] == pytest.approx(8.0)  # on the floor from 0.5 s
    assert v[0, 0, 15] == pytest.approx(9.0)  # 8 + 2 * 0.5
