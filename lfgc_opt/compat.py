"""Old module paths of the flat layout (sessions 1-5), kept working after the move into
subpackages (issue #13).

``import lfgc_opt.simulator`` (or ``from lfgc_opt.simulator import run_episode``, a pickle
naming ``lfgc_opt.simulator.Scenario``, ``mock.patch("lfgc_opt.simulator.X")``) returns the
module at its new path, :data:`MOVED` ``["lfgc_opt.simulator"]`` = ``lfgc_opt.sim.simulator``:
the same module object, not a copy, so private names, monkeypatching and module state
behave as before. ``lfgc_opt.refine`` and ``lfgc_opt.experiments`` are packages now; their
``__init__`` forwards the names of the old modules (now ``refine/refiner.py`` and
``experiments/paper.py``).

Why an alias table rather than a file at each old path: a file at the old path makes git
see "file modified" instead of "file renamed", so an edit made on another branch to, say,
``simulator.py`` would not follow the move on merge. With no file at the old path every
move is a plain rename and merges carry such edits into the new file.

Decision on warnings: importing an old path emits one :class:`DeprecationWarning` per
process, attributed to the importing line. Python shows it by default only for code run as
``__main__`` (and pytest shows it), so scripts and pickles keep working silently while
tests and the user's own scripts see where to update. The repository itself uses the new
paths only (tests/test_layers.py checks lfgc_opt/, tests/, experiments/ and docs/). The
aliases stay until a release note says otherwise.
"""

from __future__ import annotations

import importlib
import importlib.abc
import importlib.util
import sys
import warnings

#: old module path -> new module path
MOVED = {
    f"lfgc_opt.{old}": f"lfgc_opt.{new}" for old, new in {
        "solvers": "refine.solvers",
        "ocp": "refine.ocp",
        "optimised": "refine.optimised",
        "variants": "refine.variants",
        "learned": "learning.learned",
        "training": "learning.training",
        "training_data": "learning.training_data",
        "model_card": "learning.model_card",
        "scenario_spec": "sim.scenario_spec",
        "outcome": "sim.outcome",
        "simulator": "sim.simulator",
        "scenarios": "sim.scenarios",
        "idm_scenarios": "sim.idm_scenarios",
        "generator": "sim.generator",
        "plotting": "sim.plotting",
        "campaign_episode": "experiments.campaign_episode",
        "replay_scenarios": "experiments.replay_scenarios",
        "replay_plots": "experiments.replay_plots",
        "replay_experiment": "experiments.replay_experiment",
        "baselines": "experiments.baselines",
    }.items()
}

#: modules that became packages: old module -> the module whose names the package forwards
BECAME_PACKAGES = {"lfgc_opt.refine": "lfgc_opt.refine.refiner",
                   "lfgc_opt.experiments": "lfgc_opt.experiments.paper"}


def _stacklevel() -> int:
    """warnings.warn stacklevel of the first frame outside the import machinery."""
    frame, level = sys._getframe(1), 1
    while frame is not None:
        name = frame.f_code.co_filename
        if not (name.startswith("<frozen importlib") or name == __file__
                or "importlib" in name.replace("\\", "/").split("/")[-2:-1]):
            return level
        frame, level = frame.f_back, level + 1
    return 1


class _AliasLoader(importlib.abc.Loader):
    def __init__(self, new: str):
        self.new = new

    def create_module(self, spec):
        warnings.warn(f"{spec.name} has moved to {self.new}; import it from there "
                      f"(the old path is an alias, see lfgc_opt.compat)",
                      DeprecationWarning, stacklevel=_stacklevel())
        # the real module keeps its own __name__, __spec__ and __file__ (module_from_spec
        # does not override attributes that are already set)
        return importlib.import_module(self.new)

    def exec_module(self, module):
        pass  # already executed under its new name

    def get_code(self, fullname):
        """``python -m lfgc_opt.training`` (runpy): run the new module as ``__main__``
        (under its own package, so that its relative imports resolve)."""
        return compile(f"import runpy\nrunpy.run_module({self.new!r}, run_name='__main__', "
                       f"alter_sys=True)\n", f"<alias of {self.new}>", "exec")


class _MovedFinder(importlib.abc.MetaPathFinder):
    def find_spec(self, fullname, path=None, target=None):
        new = MOVED.get(fullname)
        if new is None:
            return None
        return importlib.util.spec_from_loader(fullname, _AliasLoader(new))


def install() -> None:
    """Put the alias finder first on ``sys.meta_path`` (once)."""
    if not any(isinstance(f, _MovedFinder) for f in sys.meta_path):
        sys.meta_path.insert(0, _MovedFinder())


def forward(package: str, module: str, name: str):
    """``package.name`` for a package that replaced the module of the same name: the
    attribute of ``module`` (imported on first use, so that importing a sibling does not
    load the forwarded module)."""
    if name.startswith("__"):
        raise AttributeError(f"module {package!r} has no attribute {name!r}")
    try:
        return getattr(importlib.import_module(module), name)
    except AttributeError:
        raise AttributeError(f"module {package!r} has no attribute {name!r}") from None


install()
