"""The package's layers: no upward imports into the experiment drivers, no private names
crossing modules, no matplotlib backend chosen at import."""

from __future__ import annotations

import ast
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

PKG = Path(__file__).resolve().parents[1] / "lfgc_opt"
#: the experiment drivers (they may import everything; the layers below may not import them):
#: lfgc_opt/experiments/ (except the ablation controllers of experiments/baselines.py, which
#: the registry builds on demand), lfgc_opt/campaign/, the CLI and the DAgger loop
DRIVERS = ("experiments", "campaign", "cli", "learning.training")


def _is_driver(module: str) -> bool:
    if module == "experiments.baselines":
        return False
    return any(module == d or module.startswith(d + ".") for d in DRIVERS)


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


@pytest.mark.parametrize("module", ["experiments/baselines", "sim/idm_scenarios",
                                    "sim/scenarios", "sim/simulator", "sim/generator",
                                    "refine/variants", "registry", "sim/plotting"])
def test_lower_layers_do_not_import_the_experiment_drivers(module):
    used = {m for m, _ in _imports(PKG / f"{module}.py")}
    assert not {m for m in used if _is_driver(m)}, (module, used)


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
    code = ("import matplotlib, lfgc_opt, lfgc_opt.sim.plotting, lfgc_opt.experiments.paper\n"
            "print(matplotlib.rcParams._get_backend_or_none())")
    assert _backend_after(code, {}) == "None"


def test_plotting_selects_agg_only_when_nothing_else_chose(tmp_path):
    code = ("import matplotlib\nfrom lfgc_opt.sim.plotting import pyplot\npyplot()\n"
            "print(matplotlib.get_backend().lower())")
    assert _backend_after(code, {}) == "agg"
    assert _backend_after(code, {"MPLBACKEND": "svg"}) == "svg"
    code_user = ("import matplotlib\nmatplotlib.use('pdf')\nimport matplotlib.pyplot\n"
                 "from lfgc_opt.sim.plotting import pyplot\npyplot()\n"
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
    graph["dynamics"]["top"].add("sim.simulator")
    assert any("upward import: dynamics" in p for p in mod.problems(graph))


def test_old_module_paths_are_thecompat_modules():
    """Every module path of the flat layout still imports, as the very module at its new
    path (private names, monkeypatching and pickles by the old name keep working), with
    one DeprecationWarning naming the new path."""
    code = "\n".join([
        "import importlib, pickle, sys, warnings",
        "from lfgc_opt.compat import MOVED",
        "warnings.simplefilter('always')",
        "for old, new in MOVED.items():",
        "    with warnings.catch_warnings(record=True) as w:",
        "        warnings.simplefilter('always')",
        "        mod = importlib.import_module(old)",
        "    assert mod is importlib.import_module(new), old",
        "    assert mod.__name__ == new, (old, mod.__name__)",
        "    msgs = [str(x.message) for x in w if x.category is DeprecationWarning]",
        "    assert msgs == [f'{old} has moved to {new}; import it from there (the old path "
        "is an alias, see lfgc_opt.compat)'], (old, msgs)",
        "from lfgc_opt.simulator import _ego_pose as A",
        "from lfgc_opt.sim.simulator import _ego_pose as B",
        "assert A is B",
        "from lfgc_opt.refine import RefineConfig, TrajectoryRefiner, _wall_clock",
        "import lfgc_opt.refine.refiner as r",
        "assert (RefineConfig, TrajectoryRefiner, _wall_clock) == (r.RefineConfig, "
        "r.TrajectoryRefiner, r._wall_clock)",
        "from lfgc_opt.experiments import run_leader_follower_experiment, make_policy",
        "import lfgc_opt.experiments.paper as p",
        "assert run_leader_follower_experiment is p.run_leader_follower_experiment",
        "from lfgc_opt.scenarios import leader_follower_scenario",
        "sc = pickle.loads(pickle.dumps(leader_follower_scenario('b')))",
        "assert type(sc).__module__ == 'lfgc_opt.sim.scenario_spec'",
        "print(len(MOVED))",
    ])
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         env={**os.environ, "PYTHONPATH": str(PKG.parent)}, timeout=300)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == ["20"]


def test_old_module_path_runs_as_main():
    """``python -m lfgc_opt.training --help`` (the command in models/MODEL_CARD.md) runs
    the moved module."""
    out = subprocess.run([sys.executable, "-m", "lfgc_opt.training", "--help"],
                         capture_output=True, text=True, timeout=300,
                         env={**os.environ, "PYTHONPATH": str(PKG.parent)})
    assert out.returncode == 0, out.stderr
    assert out.stdout.startswith("usage: lfgc-opt train-policies")


def _old_paths_used(path: Path) -> list[str]:
    from lfgc_opt.compat import BECAME_PACKAGES, MOVED

    old = set(MOVED) | set(BECAME_PACKAGES)
    text = path.read_text()
    if path.suffix == ".py":
        names = [f"lfgc_opt.{m or a}" for m, a in _imports(path)
                 if not (a and (PKG / m.replace(".", "/") / f"{a}.py").exists())]
        found = [n for n in names if n in old]
        for dotted in re.findall(r"[\"'](lfgc_opt(?:\.\w+)+)[\"']", text):
            parts = dotted.split(".")
            for i in range(2, len(parts) + 1):
                pre = ".".join(parts[:i])
                sub = PKG.joinpath(*parts[1:i + 1]).with_suffix(".py")
                if pre in old and not (i < len(parts) and sub.exists()):
                    found.append(pre)
                    break
    else:
        found = [m for m in re.findall(r"(?:from|import) (lfgc_opt(?:\.\w+)+)", text)
                 if m in old]
    return [f"{path.name}: {n}" for n in found]


def test_the_repository_uses_the_new_module_paths():
    """tests/, experiments/ and docs/ import the moved modules by their new paths (the
    aliases are for users' code, nothing here relies on them)."""
    repo = PKG.parent
    files = sorted([*(repo / "tests").glob("*.py"), *(repo / "experiments").glob("*.py"),
                    *(repo / "docs").glob("*.md"), repo / "README.md"])
    used = [u for f in files if f.name != "test_layers.py" for u in _old_paths_used(f)]
    assert used == []


def test_an_old_path_is_detected(tmp_path):
    f = tmp_path / "m.py"
    f.write_text("from lfgc_opt.simulator import run_episode\n"
                 "x = 'lfgc_opt.refine.TrajectoryRefiner'\nfrom lfgc_opt.sim import simulator\n")
    assert _old_paths_used(f) == ["m.py: lfgc_opt.simulator", "m.py: lfgc_opt.refine"]
    f.write_text("from lfgc_opt import learned, road\n")
    assert _old_paths_used(f) == ["m.py: lfgc_opt.learned"]


def test_pyproject_ships_every_subpackage():
    """``pip install .`` (non-editable) installs every subpackage: pyproject lists them
    explicitly (lfgc_opt/campaign/ was missing before the move)."""
    import tomllib

    listed = set(tomllib.loads((PKG.parent / "pyproject.toml").read_text())
                 ["tool"]["setuptools"]["packages"])
    found = {"lfgc_opt"} | {"lfgc_opt." + ".".join(p.parent.relative_to(PKG).parts)
                            for p in PKG.rglob("__init__.py") if p.parent != PKG}
    assert found - listed == set()
