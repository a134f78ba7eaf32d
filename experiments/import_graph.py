"""The package picture of docs/design.md, generated from the code.

    python experiments/import_graph.py            # rewrite the generated parts of docs/design.md
    python experiments/import_graph.py --check    # exit 1 if docs/design.md is out of date

Parses every module of ``lfgc_opt`` (no import is executed) and writes, between the
markers ``<!-- generated:import-graph -->`` / ``<!-- generated:module-table -->`` and
their ``end`` markers in docs/design.md:

- a Mermaid picture of the layers (:data:`LAYERS`) and the imports between them (module
  level; imports inside functions, which load optional or heavy parts on demand, are
  drawn dashed), followed by each module's imports in text;
- the module table: every module with its layer, the paper's section and equations
  (number and label, :data:`PAPER`) and the first line of its docstring.

A module missing from :data:`LAYERS` or :data:`PAPER`, or an import from a lower layer
into a higher one at module level, is an error (tests/test_layers.py runs ``--check``).
"""

from __future__ import annotations

import ast
import re
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
PKG = REPO / "lfgc_opt"
DESIGN = REPO / "docs" / "design.md"

#: Layers, lowest first; a module may import (at module level) only from its own layer or
#: lower ones.
LAYERS = {
    "core: base": ["validation", "compat", "dynamics", "config", "road", "motion",
                   "reporting", "stats"],
    "core: algorithm (the paper)": ["trajectories", "reward", "game", "policies", "estimator",
                                    "drivers", "controller", "selection", "registry"],
    "refine/ (controllers beyond the paper)": ["refine", "refine.solvers", "refine.ocp",
                                               "refine.refiner", "refine.optimised",
                                               "refine.variants"],
    "sim/ (simulation)": ["sim", "sim.scenario_spec", "sim.outcome", "sim.simulator",
                          "sim.scenarios", "sim.idm_scenarios", "sim.generator",
                          "sim.plotting"],
    "data/ (recordings)": ["data", "data.tracks", "data.replay", "data.ngsim",
                           "data.commonroad"],
    "learning/ (the learned predictor, DAgger)": ["learning", "learning.learned",
                                                  "learning.training_data",
                                                  "learning.model_card", "learning.training"],
    "campaign/ (campaign machinery)": ["campaign", "campaign.specs", "campaign.backends",
                                       "campaign.store", "campaign.summary",
                                       "campaign.runner"],
    "experiments/ (experiment drivers)": ["experiments", "experiments.paper",
                                          "experiments.baselines",
                                          "experiments.campaign_episode",
                                          "experiments.replay_scenarios",
                                          "experiments.replay_plots",
                                          "experiments.replay_experiment",
                                          "experiments.replay_us101",
                                          "experiments.compare_variants",
                                          "experiments.campaign_cli"],
    "integrations (interface.py, tracker.py, integrations/, commonroad/)": [
        "interface", "tracker", "integrations", "integrations.highway_env", "commonroad",
        "commonroad.solution", "commonroad.problems", "commonroad.sumo", "commonroad.cli"],
    "command line": ["cli"],
    "package": ["__init__"],
}

#: module -> (paper section, equations: "(n) `label`" or "(n)"); "" where none applies
PAPER = {
    "validation": ("--", ""),
    "compat": ("--", ""),
    "refine": ("beyond the paper", ""),
    "sim": ("Sec. V", ""),
    "learning": ("Sec. III-B", ""),
    "experiments": ("Sec. V", ""),
    "config": ("Sec. II-V (all parameters), Table I", ""),
    "road": ("Sec. II, V", ""),
    "motion": ("Sec. II-D (psi_max)", ""),
    "reporting": ("--", ""),
    "stats": ("--", ""),
    "dynamics": ("Sec. II-A, II-B, II-D",
                 "(1) `eq:kinematic_bicycle`, (2) `eq:sys_dyn`, (4) `eqn:double_int`"),
    "trajectories": ("Sec. II-D", "(4) `eqn:double_int`, (5) `eqn:5th_order_poly`"),
    "reward": ("Sec. II-C", "(3) `eq:reward`, S_safe"),
    "game": ("Sec. III-A", "(7), (8) `eq:lf_leader_opt_act` - (11) `eq:lf_Q_follower`"),
    "policies": ("Sec. III-B", "(8)-(11) (expert)"),
    "learning.learned": ("Sec. III-B", "(12) `eq:dataset_aggregation`, (13)"),
    "estimator": ("Sec. IV-A", "(17) `eq:belief_update_orignal` - (19) `eq:belief_update`"),
    "controller": ("Sec. IV-B", "(14) `eq:sys_dyn_lf`, (20)-(21), (22) `eq:opt_expect_reward`"
                   " - (26) `eq:multi_veh_const`"),
    "selection": ("Sec. V-C (selection of interacting vehicles)", ""),
    "refine.solvers": ("beyond the paper", ""),
    "refine.ocp": ("beyond the paper", ""),
    "refine.refiner": ("beyond the paper",
                       "(1) `eq:kinematic_bicycle`, (22) `eq:opt_expect_reward`"),
    "refine.optimised": ("beyond the paper", "(22) `eq:opt_expect_reward` (continuous)"),
    "refine.variants": ("beyond the paper", ""),
    "experiments.baselines": ("beyond the paper (ablations)", "(17)-(19) left out / IDM (27)-(29)"),
    "registry": ("--", ""),
    "drivers": ("Sec. V", "(27) `eq:IDM_1` - (29) `eq:IDM_3`, (8)-(11) (game drivers)"),
    "sim.scenario_spec": ("Sec. V", ""),
    "sim.outcome": ("Sec. V (outcomes)", ""),
    "sim.simulator": ("Sec. V", "(4) `eqn:double_int`, (5) `eqn:5th_order_poly`"),
    "sim.scenarios": ("Sec. V-A", ""),
    "sim.idm_scenarios": ("Sec. V-B", "(27)-(29)"),
    "sim.generator": ("beyond the paper (campaigns)", ""),
    "sim.plotting": ("Sec. V (figures)", ""),
    "data": ("Sec. V-C", ""),
    "data.tracks": ("Sec. V-C", ""),
    "data.replay": ("Sec. V-C", ""),
    "data.ngsim": ("Sec. V-C", ""),
    "data.commonroad": ("Sec. V-C", ""),
    "learning.training_data": ("Sec. III-B",
                               "(12) `eq:dataset_aggregation`, (13); labels (8)-(11)"),
    "learning.model_card": ("Sec. III-B", ""),
    "learning.training": ("Sec. III-B", "(12) `eq:dataset_aggregation`, (13)"),
    "experiments.paper": ("Sec. V-A, V-B", ""),
    "campaign": ("beyond the paper", ""),
    "campaign.specs": ("beyond the paper", ""),
    "campaign.backends": ("beyond the paper", ""),
    "campaign.store": ("beyond the paper", ""),
    "campaign.summary": ("beyond the paper", ""),
    "campaign.runner": ("beyond the paper", ""),
    "experiments.campaign_episode": ("beyond the paper", ""),
    "experiments.campaign_cli": ("beyond the paper", ""),
    "experiments.compare_variants": ("beyond the paper", ""),
    "experiments.replay_us101": ("Sec. V-C", ""),
    "experiments.replay_scenarios": ("Sec. V-C", ""),
    "experiments.replay_plots": ("Sec. V-C", ""),
    "experiments.replay_experiment": ("Sec. V-C", ""),
    "cli": ("Sec. V-A, V-B, III-B", ""),
    "interface": ("beyond the paper", ""),
    "tracker": ("beyond the paper", "(1) `eq:kinematic_bicycle` (inverse)"),
    "integrations": ("beyond the paper", ""),
    "integrations.highway_env": ("beyond the paper", ""),
    "commonroad": ("beyond the paper", ""),
    "commonroad.solution": ("beyond the paper", ""),
    "commonroad.problems": ("beyond the paper", ""),
    "commonroad.sumo": ("beyond the paper", ""),
    "commonroad.cli": ("beyond the paper", ""),
    "__init__": ("--", ""),
}

MARKS = {"import-graph": ("<!-- generated:import-graph -->", "<!-- end:import-graph -->"),
         "module-table": ("<!-- generated:module-table -->", "<!-- end:module-table -->")}


def module_names() -> list[str]:
    out = []
    for p in sorted(PKG.rglob("*.py")):
        rel = p.relative_to(PKG).with_suffix("")
        parts = list(rel.parts)
        if parts[-1] == "__init__" and len(parts) > 1:
            parts = parts[:-1]
        out.append(".".join(parts))
    return out


def _path(mod: str) -> Path:
    p = PKG / (mod.replace(".", "/") + ".py")
    return p if p.exists() else PKG / mod.replace(".", "/") / "__init__.py"


def _resolve(mod: str, node: ast.ImportFrom, known: set) -> list[str]:
    """The lfgc_opt modules an ImportFrom names (``from .x import y``: x, or x.y if that
    is a module)."""
    if node.level:
        pkg = mod.split(".") if _path(mod).name == "__init__.py" and mod != "__init__" \
            else mod.split(".")[:-1]
        if mod == "__init__":
            pkg = []
        base = pkg[:len(pkg) - (node.level - 1)] if node.level > 1 else pkg
        target = ".".join(base + ([node.module] if node.module else []))
    elif node.module and node.module.startswith("lfgc_opt"):
        target = node.module.removeprefix("lfgc_opt").lstrip(".")
    else:
        return []
    out = []
    for a in node.names:
        sub = f"{target}.{a.name}" if target else a.name
        if sub in known:
            out.append(sub)
        elif target in known:
            out.append(target)
        elif not target:
            continue
    return sorted(set(out))


def imports() -> dict:
    """module -> {"top": set, "lazy": set} of lfgc_opt modules it imports."""
    known = set(module_names())
    graph = {}
    for mod in known:
        tree = ast.parse(_path(mod).read_text())
        top, lazy = set(), set()
        top_nodes = set()
        for n in tree.body:
            for m in ast.walk(n) if isinstance(n, (ast.If, ast.Try)) else [n]:
                top_nodes.add(id(m))
        for n in ast.walk(tree):
            if isinstance(n, ast.ImportFrom):
                targets = _resolve(mod, n, known)
                (top if id(n) in top_nodes else lazy).update(targets)
        for n in tree.body:  # `if TYPE_CHECKING:` blocks are annotations only
            if isinstance(n, ast.If) and getattr(n.test, "id", "") == "TYPE_CHECKING":
                for m in ast.walk(n):
                    if isinstance(m, ast.ImportFrom):
                        for t in _resolve(mod, m, known):
                            top.discard(t)
                            lazy.add(t)
        top.discard(mod)
        lazy -= top | {mod}
        graph[mod] = {"top": top, "lazy": lazy}
    return graph


def layer_of() -> dict:
    return {m: (i, name) for i, (name, mods) in enumerate(LAYERS.items()) for m in mods}


def problems(graph: dict) -> list[str]:
    lay = layer_of()
    out = [f"module {m} has no layer in LAYERS" for m in sorted(graph) if m not in lay]
    out += [f"module {m} has no entry in PAPER" for m in sorted(graph) if m not in PAPER]
    out += [f"LAYERS names {m}, which does not exist" for m in lay if m not in graph]
    for m, e in sorted(graph.items()):
        for t in sorted(e["top"]):
            if m in lay and t in lay and lay[t][0] > lay[m][0]:
                out.append(f"upward import: {m} ({lay[m][1]}) imports {t} ({lay[t][1]})")
    return out


def _node(name: str) -> str:
    return "L" + "".join(c if c.isalnum() else "_" for c in name)


def import_graph_md(graph: dict) -> str:
    lay = layer_of()
    lines = ["```mermaid", "flowchart BT"]
    for name, mods in LAYERS.items():
        if name == "package":
            continue
        label = f"<b>{name}</b><br/>" + ", ".join(m.replace(".", "/") for m in mods)
        lines.append(f'    {_node(name)}["{label}"]')
    top_edges, lazy_edges = set(), set()
    for m, e in graph.items():
        for kind, edges in (("top", top_edges), ("lazy", lazy_edges)):
            for t in e[kind]:
                a, b = lay[m][1], lay[t][1]
                if a != b and "package" not in (a, b):
                    edges.add((a, b))
    lazy_edges -= top_edges
    for a, b in sorted(top_edges):
        lines.append(f"    {_node(a)} --> {_node(b)}")
    for a, b in sorted(lazy_edges):
        lines.append(f"    {_node(a)} -.-> {_node(b)}")
    lines += ["```", "",
              "Arrows point from the importing layer to the imported one (solid: at module "
              "level; dashed: only inside functions, i.e. optional or heavy parts loaded on "
              "demand). Each module's imports (lfgc_opt modules; lazy ones in brackets):", ""]
    for name, mods in LAYERS.items():
        lines.append(f"- **{name}**")
        for m in mods:
            e = graph[m]
            top = ", ".join(sorted(e["top"])) or "--"
            lazy = f" [{', '.join(sorted(e['lazy']))}]" if e["lazy"] else ""
            lines.append(f"  - `{m}` -> {top}{lazy}")
    return "\n".join(lines)


def _first_doc_line(mod: str) -> str:
    doc = ast.get_docstring(ast.parse(_path(mod).read_text())) or ""
    para = doc.split("\n\n")[0].replace("\n", " ").strip()
    first = re.split(r"(?<!Sec)(?<!eqs)(?<!eq)(?<!e\.g)(?<!i\.e)\.\s+(?=[A-Z])", para)[0]
    return first.rstrip(".").replace("|", "/")


def module_table_md(graph: dict) -> str:
    lay = layer_of()
    rows = ["| module | layer | paper section | equations (number `label`) | what it holds |",
            "|---|---|---|---|---|"]
    for mods in LAYERS.values():
        for m in mods:
            sec, eqs = PAPER[m]
            path = _path(m).relative_to(REPO)
            rows.append(f"| `{path.relative_to('lfgc_opt')}` | {lay[m][1]} | {sec} | "
                        f"{eqs or '--'} | {_first_doc_line(m)} |")
    return "\n".join(rows)


def render(text: str, graph: dict) -> str:
    for key, body in (("import-graph", import_graph_md(graph)),
                      ("module-table", module_table_md(graph))):
        begin, end = MARKS[key]
        i, j = text.index(begin) + len(begin), text.index(end)
        text = text[:i] + "\n" + body + "\n" + text[j:]
    return text


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    graph = imports()
    bad = problems(graph)
    for p in bad:
        print(f"error: {p}", file=sys.stderr)
    if bad:
        return 1
    old = DESIGN.read_text()
    new = render(old, graph)
    if "--check" in argv:
        if new != old:
            print("error: docs/design.md is out of date: run python experiments/import_graph.py",
                  file=sys.stderr)
            return 1
        return 0
    DESIGN.write_text(new)
    print(f"wrote {DESIGN.relative_to(REPO)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
