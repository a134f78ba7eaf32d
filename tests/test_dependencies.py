"""Every runtime dependency in pyproject.toml is imported by the package (issue 13:
filterpy was required but never used; docs/design.md, "filterpy")."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
# distribution name -> the module the package imports
MODULE = {"numpy": "numpy", "scipy": "scipy", "casadi": "casadi", "torch": "torch",
          "matplotlib": "matplotlib", "tqdm": "tqdm"}


def _runtime_dependencies() -> list[str]:
    tomllib = pytest.importorskip("tomllib")  # Python >= 3.11
    with open(ROOT / "pyproject.toml", "rb") as f:
        deps = tomllib.load(f)["project"]["dependencies"]
    return [re.split(r"[<>=!~\[; ]", d, maxsplit=1)[0].lower() for d in deps]


def _imported_modules() -> set[str]:
    pat = re.compile(r"^\s*(?:import|from)\s+([A-Za-z_]\w*)", re.M)
    mods: set[str] = set()
    for path in (ROOT / "lfgc_opt").rglob("*.py"):
        mods.update(pat.findall(path.read_text(encoding="utf-8")))
    return mods


def test_every_runtime_dependency_is_imported():
    deps = _runtime_dependencies()
    assert set(deps) == set(MODULE), "update MODULE with the new dependency's module name"
    imported = _imported_modules()
    unused = [d for d in deps if MODULE[d] not in imported]
    assert not unused, f"required but never imported by lfgc_opt: {unused}"


def test_filterpy_is_neither_required_nor_imported():
    assert "filterpy" not in _runtime_dependencies()
    assert "filterpy" not in _imported_modules()
