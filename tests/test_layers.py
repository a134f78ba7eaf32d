"""The package's layers: no upward imports into the experiment drivers, no private names
crossing modules, no matplotlib backend chosen at import."""

from __future__ import annotations

import ast
import os
import subprocess
import sys
from pathlib import Path

import pytest

PKG = Path(__file__).resolve().parents[1] / "lfgc_opt"
#: the experiment drivers (they may import everything; the layers below may not import them)
DRIVERS = {"experiments", "campaign", "campaign_episode", "replay_experiment", "cli",
           "training"}


def _imports(path: Path, *, siblings: bool = True):
    """(module, name) of every ``from X import name`` / ``import X`` in ``path``, X made
    absolute inside lfgc_opt (``.foo`` -> ``foo``). ``siblings=False`` leaves out the
    imports between the modules of one subpackage (``from .store import _Row`` inside
    lfgc_opt/campaign/: private to that package, not crossing it)."""
    tree = ast.parse(path.read_text())
    in_subpackage = PKG in path.parents and path.parent != PKG
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and node.module != "__future__":
            if not siblings and in_subpackage and node.level == 1:
                continue
            mod = (node.module or "") if node.level else node.module
            if not node.level and not mod.startswith("lfgc_opt"):
                continue
            mod = mod.removeprefix("lfgc_opt.").removeprefix("lfgc_opt")
            for a in node.names:
                yield mod, a.name
        elif isinstance(node, ast.Import):
            for a in node.names:
                if a.name.startswith("lfgc_opt."):
                    yield a.name.removeprefix("lfgc_opt."), None


@pytest.mark.parametrize("module", ["baselines", "idm_scenarios", "scenarios", "simulator",
                                    "generator", "variants", "registry", "plotting"])
def test_lower_layers_do_not_import_the_experiment_drivers(module):
    used = {m.split(".")[0] for m, _ in _imports(PKG / f"{module}.py")}
    assert not used & DRIVERS, (module, used & DRIVERS)


def test_no_private_names_cross_modules():
    leaks = []
    for path in sorted(PKG.rglob("*.py")):
        for mod, name in _imports(path, siblings=False):
            if name and name.startswith("_") and not name.startswith("__"):
                leaks.append(f"{path.relative_to(PKG)}: from {mod} import {name}")
    assert leaks == []


def test_a_private_import_is_detected(tmp_path):
    """The check above can fail: it finds a private name in a relative import."""
    f = tmp_path / "m.py"
    f.write_text("from .game import _optimal_set\nfrom lfgc_opt.x import y\n")
    assert list(_imports(f)) == [("game", "_optimal_set"), ("x", "y")]
    assert list(_imports(f, siblings=False)) == list(_imports(f))  # not in a subpackage


def _backend_after(code: str, env_extra: dict) -> str:
    env = {k: v for k, v in os.environ.items()
           if k not in ("MPLBACKEND", "DISPLAY", "WAYLAND_DISPLAY")}
    env.update(env_extra)
    env["PYTHONPATH"] = str(PKG.parent) + os.pathsep + env.get("PYTHONPATH", "")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         env=env, timeout=120, check=True)
    return out.stdout.strip().splitlines()[-1]


def test_plotting_chooses_no_backend_at_import():
    code = ("import matplotlib, lfgc_opt, lfgc_opt.plotting, lfgc_opt.experiments\n"
            "print(matplotlib.rcParams._get_backend_or_none())")
    assert _backend_after(code, {}) == "None"


def test_plotting_selects_agg_only_when_nothing_else_chose(tmp_path):
    code = ("import matplotlib\nfrom lfgc_opt.plotting import pyplot\npyplot()\n"
            "print(matplotlib.get_backend().lower())")
    assert _backend_after(code, {}) == "agg"
    assert _backend_after(code, {"MPLBACKEND": "svg"}) == "svg"
    code_user = ("import matplotlib\nmatplotlib.use('pdf')\nimport matplotlib.pyplot\n"
                 "from lfgc_opt.plotting import pyplot\npyplot()\n"
                 "print(matplotlib.get_backend().lower())")
    assert _backend_after(code_user, {}) == "pdf"


def test_design_md_picture_and_module_table_are_current():
    """docs/design.md's import picture and module table are what experiments/import_graph.py
    generates from the code: every module has a layer and a row, no upward import."""
    import importlib.util

    path = PKG.parent / "experiments" / "import_graph.py"
    spec = importlib.util.spec_from_file_location("import_graph", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    graph = mod.imports()
    assert mod.problems(graph) == []
    assert set(graph) == {m for mods in mod.LAYERS.values() for m in mods} == set(mod.PAPER)
    design = (PKG.parent / "docs" / "design.md").read_text()
    assert mod.render(design, graph) == design, "run python experiments/import_graph.py"
    # the checker sees an upward import (it can fail)
    graph["dynamics"]["top"].add("simulator")
    assert any("upward import: dynamics" in p for p in mod.problems(graph))
