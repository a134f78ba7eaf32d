"""Shared fixtures; tests of optional back-ends skip themselves when those are missing."""

from __future__ import annotations

import pytest

from lfgc_opt.config import LFGCConfig
from lfgc_opt.road import MergeRoad


@pytest.fixture(scope="session")
def cfg() -> LFGCConfig:
    return LFGCConfig()


@pytest.fixture(scope="session")
def road() -> MergeRoad:
    return MergeRoad()


def import_experiment(name: str):
    """The script ``experiments/<name>.py`` imported as a module (the benchmarks import
    each other by bare name, so their folder is on the path while it loads)."""
    import importlib
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "experiments"))
    try:
        return importlib.import_module(name)
    finally:
        sys.path.pop(0)
