"""The examples in docs/api.md run as written."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

API_DOC = Path(__file__).resolve().parents[1] / "docs" / "api.md"


def _blocks():
    return re.findall(r"```python\n(.*?)```", API_DOC.read_text(), flags=re.S)


def test_api_examples_run_and_say_what_they_claim(capsys):
    blocks = _blocks()
    assert len(blocks) >= 2
    ns: dict = {}
    exec(compile(blocks[0], "docs/api.md[0]", "exec"), ns)
    assert ns["result"].outcome == "success"
    assert ns["plan"].diagnostics.predictions.shape == (1, 2, 5, 2)
    exec(compile(blocks[1], "docs/api.md[1]", "exec"), ns)
    assert ns["lib"].x.shape == (1, 162, 5)
    np.testing.assert_array_equal(ns["sol"].k_first_accel, [-4.0])
    assert ns["est"].mu[0] > 0.9


def test_api_world_and_registry_examples(capsys):
    """docs/api.md 'Stepping a simulation yourself' gives run_episode's result bit for bit;
    'Controllers and policies by name' builds what it says."""
    blocks = _blocks()
    world_block = next(b for b in blocks if "World(scenario" in b)
    registry_block = next(b for b in blocks if "lf.make_controller(" in b)
    ns: dict = {}
    exec(compile(blocks[0], "docs/api.md[0]", "exec"), ns)
    first = ns["result"]
    exec(compile(world_block, "docs/api.md[world]", "exec"), ns)
    again = ns["result"]
    assert again.outcome == first.outcome == "success"
    assert again.merge_time == first.merge_time and again.merge_slot == first.merge_slot
    np.testing.assert_array_equal(again.ego, first.ego)
    np.testing.assert_array_equal(again.others, first.others)
    exec(compile(registry_block, "docs/api.md[registry]", "exec"), ns)
    assert ns["ctrl"].name == "refined-sqp" and ns["ctrl"].refiner.rc.time_budget == 10.0
    assert ns["pol"].name == "exact"
    assert "sampled" in ns["lf"].CONTROLLER_NAMES
