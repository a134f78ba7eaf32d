"""Every citation of a paper equation names its LaTeX number and label (issue 13).

The numbers are the LaTeX numbering of ``lfgc-paper.tex`` (``NUMBER_OF`` below; counted
from the tex: every ``equation`` and every un-``\\nonumber``-ed ``align`` line). A
citation is ``eq.``/``eqs.``/``equation`` followed by a number; the label must follow it
within a few words, in backticks: ``eq. (22) `eq:opt_expect_reward```, ``eqs. (8)-(11)
`eq:lf_leader_opt_act`..`eq:lf_Q_follower```. The paper leaves some equations without a
label ((7), (13), (16), (18), (20), (21), (23)-(25), (28)); those are cited with the
nearest labelled equation before them and the word "after" or "of":
``eq. (24) (after `eq:opt_expect_reward`)``.
"""

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

#: label -> LaTeX equation number in the paper.
NUMBER_OF = {
    "eq:kinematic_bicycle": 1, "eq:sys_dyn": 2, "eq:reward": 3, "eqn:double_int": 4,
    "eqn:5th_order_poly": 5, "eq:opt_reward": 6, "eq:lf_leader_opt_act": 8,
    "eq:lf_follower_opt_act": 9, "eq:lf_Q_leader": 10, "eq:lf_Q_follower": 11,
    "eq:dataset_aggregation": 12, "eq:sys_dyn_lf": 14, "eq:sys_dyn_lf_noise": 15,
    "eq:belief_update_orignal": 17, "eq:belief_update": 19, "eq:opt_expect_reward": 22,
    "eq:multi_veh_const": 26, "eq:IDM_1": 27, "eq:IDM_3": 29,
}
UNLABELLED = {7, 13, 16, 18, 20, 21, 23, 24, 25, 28}

CITATION = re.compile(
    r"\b(?:eqs?|equations?|eqns?)\.?\s*\(?(\d+)\)?"
    r"(?:\s*(?:-|–|\.\.|,|and|or|to)\s*\(?\d+\)?)*", re.IGNORECASE)
LABEL = re.compile(r"`(eqn?:[A-Za-z0-9_]+)`")
#: what may separate a citation from its label: code-comment and docstring continuation
_JOIN = re.compile(r"\s*\n\s*(?:#+\s*|//\s*|\"\s*)?")


def citation_problems(text: str, where: str = "") -> list[str]:
    """The citations of ``text`` without a (correct) label, as ``where:line: text``."""
    problems = []
    for m in CITATION.finditer(text):
        line = text.count("\n", 0, m.start()) + 1
        after = _JOIN.sub(" ", text[m.end():m.end() + 160])[:70]
        label = LABEL.search(after)
        n = int(m.group(1))
        cited = text[m.start():m.end()].replace("\n", " ")
        if label is None:
            problems.append(f"{where}:{line}: '{cited}' without a `label`")
            continue
        number = NUMBER_OF.get(label.group(1))
        if number is None:
            problems.append(f"{where}:{line}: '{cited}': {label.group(1)} is not a label "
                            f"of the paper")
        elif n in UNLABELLED:
            if not (number < n and re.search(r"\b(after|of)\b", after[:label.start()])):
                problems.append(f"{where}:{line}: '{cited}' is unlabelled in the paper: "
                                f"cite it 'after `<the labelled equation before it>`'")
        elif number != n:
            problems.append(f"{where}:{line}: '{cited}' names {label.group(1)}, which is "
                            f"({number})")
    return problems


#: The files the coordinator owned in session 6 (their citations were fixed last; kept as
#: a separate test so a regression there names them).
COORDINATOR_FILES = ("lfgc_opt/controller.py", "lfgc_opt/config.py")


def _sources():
    """README, the package, the docs, the scripts and the tests (this file aside: its
    examples are bad on purpose)."""
    for p in [ROOT / "README.md"] + [p for base in ("lfgc_opt", "docs", "experiments", "tests")
                                     for p in sorted((ROOT / base).rglob("*"))]:
        if p.suffix in (".py", ".md") and p.is_file() and p.resolve() != Path(__file__).resolve():
            yield p


def _problems(files):
    problems = []
    for p in files:
        problems += citation_problems(p.read_text(), str(p.relative_to(ROOT)))
    return problems


def test_the_scanner_catches_citations_without_a_label():
    bad = ('"""eqs. 21-23 and Eq. 3 of the paper; equation (7)."""\n'
           "# the belief update (eq. (19)\n# of the paper)\n")
    got = citation_problems(bad, "x.py")
    assert [p.split(":")[1] for p in got] == ["1", "1", "1", "2"], got
    wrong = "the MPC, eq. (21) `eq:opt_expect_reward`; eq. (24) `eq:opt_expect_reward`"
    assert len(citation_problems(wrong)) == 2
    good = ("eq. (22) `eq:opt_expect_reward`; eqs. (8)-(11)\n"
            "    # `eq:lf_leader_opt_act`..`eq:lf_Q_follower`; the expectation, eq. (24)"
            " (after `eq:opt_expect_reward`)")
    assert citation_problems(good) == []


def test_every_equation_citation_in_the_code_and_docs_names_its_label():
    files = [p for p in _sources() if str(p.relative_to(ROOT)) not in COORDINATOR_FILES]
    # the scan sees the repository's citations (a wrong root or glob would pass vacuously)
    assert sum(len(CITATION.findall(p.read_text())) for p in files) > 100
    problems = _problems(files)
    assert not problems, "\n".join(problems)


def test_the_coordinators_files_cite_with_labels():
    problems = _problems(ROOT / f for f in COORDINATOR_FILES)
    assert not problems, "\n".join(problems)
