"""The two fine-grid interpolations of the interacting vehicles' predictions (issue 13).

``controller._fine_positions`` (the sampled controller's 0.1 s safety check) interpolates
each predicted step at constant acceleration; ``refine.refiner.fine_predictions`` (the NLP)
integrates the step's library acceleration with the speed limits. They are left apart on
purpose (docs/design.md "Two fine-grid interpolations"); these tests pin where and by how
much they differ.
"""

import numpy as np
import pytest

from lfgc_opt.config import LFGCConfig
from lfgc_opt.controller import _fine_positions
from lfgc_opt.dynamics import longitudinal_step
from lfgc_opt.refine.refiner import fine_predictions

CFG = LFGCConfig()
LIB = CFG.library


def _predicted(v0, accels):
    """(1, 2, N+1, 2) [x, v] predictions integrated exactly with the highway limits."""
    x, v = [0.0], [v0]
    for a in accels:
        xn, vn = longitudinal_step(np.array(x[-1]), np.array(v[-1]), np.array(a), LIB.dT,
                                   *LIB.highway_v_limits)
        x.append(float(xn))
        v.append(float(vn))
    pr = np.zeros((1, 2, LIB.N + 1, 2))
    pr[..., 0], pr[..., 1] = x, v
    return pr


def _both(pr):
    a = _fine_positions(pr[..., 0], pr[..., 1], LIB.dT, LIB.substeps)
    return a, fine_predictions(pr, CFG, a.shape[-1])[..., 0]


def test_they_agree_while_no_speed_limit_is_reached():
    a, b = _both(_predicted(20.0, [-4.0, 2.0, 0.0, -4.0][:LIB.N]))
    assert np.max(np.abs(a - b)) < 1e-9


def test_braking_into_the_speed_floor_by_hand():
    # 10 m/s at -4 m/s^2 reaches the 8 m/s floor at 0.5 s and holds it. At t = 0.9 s:
    # exact 10 * 0.5 - 2 * 0.5^2 + 8 * 0.4 = 7.7 m; constant (8 - 10) / 1 m/s^2 over the
    # step: 10 * 0.9 - 1 * 0.9^2 = 8.19 m, 0.49 m ahead. Equal at the control samples.
    assert LIB.highway_v_limits[0] == 8.0 and LIB.dT == 1.0 and LIB.substeps == 10
    a, b = _both(_predicted(10.0, [-4.0] * LIB.N))
    assert b[0, 0, 9] == pytest.approx(7.7)
    assert a[0, 0, 9] == pytest.approx(8.19)
    assert np.max(np.abs(a - b)) == pytest.approx(0.49)
    assert np.max(np.abs(a - b)[..., ::LIB.substeps]) == 0.0
