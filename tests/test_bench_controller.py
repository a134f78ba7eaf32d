"""experiments/bench_controller.py --breakdown: the per-part timers leave the code as it was
and account for the whole step."""

from __future__ import annotations

import importlib

import numpy as np
import pytest
from conftest import import_experiment

import lfgc_opt.controller as controller
from lfgc_opt.config import LFGCConfig
from lfgc_opt.controller import SampledLFGC
from lfgc_opt.learning.learned import LearnedPolicy
from lfgc_opt.sim.scenarios import LF_ROAD

CFG = LFGCConfig()


@pytest.fixture(scope="module")
def bench():
    return import_experiment("bench_controller")


def test_step_breakdown_restores_the_parts_and_adds_up(bench):
    ctrl = SampledLFGC(CFG, LF_ROAD, LearnedPolicy.from_package(CFG, LF_ROAD))
    originals = []
    for _, mod, owner, attr in bench.BREAKDOWN_PARTS:
        target = importlib.import_module(f"lfgc_opt.{mod}")
        target = getattr(target, owner) if owner else target
        originals.append((target, attr, getattr(target, attr)))
    build = controller.build_ego_library
    obs = bench.random_observations(4, 3, np.random.default_rng(0), CFG, LF_ROAD)

    def decisions():
        out = []
        for o in obs:
            ctrl.reset()
            out.append(ctrl.step(o).diagnostics.chosen)
        return out

    plain = decisions()
    bd = bench.step_breakdown(ctrl, obs)
    for target, attr, fn in originals:  # every wrapped function is back
        assert getattr(target, attr) is fn, attr
    assert controller.build_ego_library is build
    assert decisions() == plain
    for part in ("policy: network", "library build (fine grid)", "rest of the step"):
        assert bd[part]["median_ms"] > 0.0, part
    parts = sum(v["mean_ms"] for k, v in bd.items() if k != "total")
    assert parts == pytest.approx(bd["total"]["mean_ms"], rel=1e-9)
