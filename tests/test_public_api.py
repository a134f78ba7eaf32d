"""The public API: every name of ``lfgc_opt.__all__`` imports and docs/api.md lists it."""

import importlib
import re
from pathlib import Path

import lfgc_opt

API_MD = Path(__file__).resolve().parents[1] / "docs" / "api.md"


def test_every_public_name_imports_from_the_top_level():
    for name in lfgc_opt.__all__:
        assert getattr(lfgc_opt, name, None) is not None, name
    ns: dict = {}
    exec("from lfgc_opt import *", ns)  # noqa: S102 - the star import a user writes
    assert set(lfgc_opt.__all__) <= set(ns)


def test_the_controllers_beyond_the_paper_are_public():
    # issue 13: these were only reachable through their subpackages
    for name, module in (("RefinedLFGC", "lfgc_opt.refine.variants"),
                         ("RefineConfig", "lfgc_opt.refine.refiner"),
                         ("TrajectoryRefiner", "lfgc_opt.refine.refiner"),
                         ("LearnedPolicy", "lfgc_opt.learning.learned"),
                         ("make_controller", "lfgc_opt.registry"),
                         ("World", "lfgc_opt.sim.simulator")):
        assert name in lfgc_opt.__all__
        assert getattr(lfgc_opt, name) is getattr(importlib.import_module(module), name)


def test_docs_api_lists_every_public_name():
    text = API_MD.read_text()
    listed = set(re.findall(r"`(?:lf\.)?([A-Za-z_][A-Za-z0-9_]*)", text))
    missing = sorted(set(lfgc_opt.__all__) - listed)
    assert not missing, f"docs/api.md does not list {missing}"
