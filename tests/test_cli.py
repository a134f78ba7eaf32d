"""Every ``lfgc-opt`` subcommand on a tiny input (or its clean exit 2 on bad arguments),
and the plotting functions (a non-empty figure file is written)."""

from __future__ import annotations

import csv
import importlib.util
import json
import os
from pathlib import Path

import numpy as np
import pytest

from lfgc_opt.cli import build_parser, main
from lfgc_opt.config import LFGCConfig
from lfgc_opt.sim.scenarios import LF_ROAD, leader_follower_scenario

PNG = b"\x89PNG\r\n\x1a\n"
REPO = Path(__file__).resolve().parents[1]
US101 = Path(os.environ.get("LFGC_US101_DIR", REPO / ".." / "shared" / "data"
                            / "us101-commonroad"))


def _rc(argv):
    try:
        return main(argv)
    except SystemExit as exc:  # argparse usage errors exit directly
        return exc.code


def _png(path):
    data = path.read_bytes()
    assert data.startswith(PNG) and len(data) > 5000, (path, len(data))


def test_every_subcommand_is_tested_here():
    """The list below names every subcommand the parser has (a new one fails this)."""
    sub = next(a for a in build_parser()._actions if a.dest == "command")
    assert set(sub.choices) == {"run", "experiment", "campaign", "commonroad",
                                "train-policies"}
    exp = next(a for a in sub.choices["experiment"]._actions if a.dest == "which")
    assert set(exp.choices) == {"lf", "idm", "us101", "compare"}


def _script(name):
    spec = importlib.util.spec_from_file_location(name, REPO / "experiments" / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _episodes(folder):
    with open(folder / "episodes.csv", newline="") as f:
        return list(csv.DictReader(f))


def test_campaign_tiny_run_and_the_script_is_the_same_command(tmp_path, capsys):
    """``lfgc-opt campaign --n 2`` runs two episodes per variant and writes the store, the
    summary and the report; experiments/campaign.py with the same flags writes the same
    rows (only the wall-clock columns differ)."""
    from lfgc_opt.campaign import load_results
    from lfgc_opt.experiments.campaign_episode import compare_rows

    flags = ["--n", "2", "--variants", "lfgc,rule-based", "--seed", "3", "--backend",
             "serial", "--no-progress"]
    assert main(["campaign", *flags, "--out", str(tmp_path / "a")]) == 0
    rows = _episodes(tmp_path / "a")
    assert sorted(r["variant"] for r in rows) == ["lfgc", "lfgc", "rule-based", "rule-based"]
    assert {r["status"] for r in rows} == {"ok"}
    s = json.loads((tmp_path / "a" / "summary.json").read_text())
    assert s["n_episodes"] == 4, s.keys()
    report = json.loads((tmp_path / "a" / "report.json").read_text())
    assert report["command"]["n"] == 2 and report["command"]["seed"] == 3
    assert _script("campaign").main([*flags, "--out", str(tmp_path / "b")]) == 0
    cmp = compare_rows(load_results(tmp_path / "a"), load_results(tmp_path / "b"))
    assert cmp["common"] == cmp["identical"] == 4 and not cmp["differing"]
    # the --compare mode of the same subcommand agrees
    assert main(["campaign", "--out", str(tmp_path / "a"), "--compare",
                 str(tmp_path / "b")]) == 0
    assert "4 common episodes, 4 identical" in capsys.readouterr().out


def test_experiment_compare_tiny_run(tmp_path, capsys):
    out = tmp_path / "cmp"
    rc = main(["experiment", "compare", "--variants", "sampled", "--cases", "d", "--random",
               "1", "--no-plots", "--out-dir", str(out)])
    assert rc == 0
    res = json.loads((out / "compare_variants.json").read_text())
    assert [(e["scenario"], e["variant"]) for e in res["episodes"]] == [
        ("lf-d", "sampled"), (res["episodes"][1]["scenario"], "sampled")]
    assert res["episodes"][0]["outcome"] == "success"
    assert res["episodes"][0]["merge_slot"] == 0  # three followers: in front of them all
    with open(out / "compare_variants.csv", newline="") as f:
        assert len(list(csv.DictReader(f))) == 2


@pytest.mark.skipif(not US101.is_dir(), reason="CommonRoad US-101 files not available")
def test_experiment_us101_one_merge(tmp_path, capsys):
    rc = main(["experiment", "us101", "--data-dir", str(US101), "--only",
               "USA_US101-22_1_T-1:668", "--no-plots", "--out", str(tmp_path)])
    s = json.loads((tmp_path / "summary.json").read_text())
    assert [m["scenario"] for m in s["merges"]] == ["USA_US101-22_1_T-1:668"]
    assert rc == (1 if s["merges"][0]["outcome"] in ("collision", "error") else 0)
    assert (tmp_path / "table.txt").exists() and (tmp_path / "summary.csv").exists()


def test_experiment_us101_nothing_selected_is_exit_2(tmp_path, capsys):
    if not US101.is_dir():
        pytest.skip("CommonRoad US-101 files not available")
    rc = main(["experiment", "us101", "--data-dir", str(US101), "--only", "no-such-merge",
               "--no-plots", "--out", str(tmp_path)])
    assert rc == 2
    assert capsys.readouterr().err.strip().splitlines()[-1].startswith("error: nothing ran")


def test_run_case_d_writes_summary_and_figure(tmp_path, capsys):
    rc = main(["run", "--case", "d", "--out", str(tmp_path)])
    out = capsys.readouterr().out
    assert rc == 0, out
    s = json.loads((tmp_path / "lf-d.json").read_text())
    assert s["outcome"] == "success" and s["merge_slot"] == 0  # three followers: in front
    assert s["controller"] == "sampled"
    assert "outcome: success" in out
    _png(tmp_path / "lf-d.png")


def test_run_with_the_old_alias_is_the_same_controller(tmp_path, capsys):
    assert main(["run", "--case", "d", "--controller", "lfgc", "--out", str(tmp_path)]) == 0
    s = json.loads((tmp_path / "lf-d.json").read_text())
    assert s["controller"] == "sampled" and s["merge_slot"] == 0


@pytest.mark.parametrize(("which", "case", "slot"), [("lf", "d", 0), ("idm", "a", 0)])
def test_experiment_one_case(tmp_path, capsys, which, case, slot):
    rc = main(["experiment", which, "--cases", case, "--out", str(tmp_path), "--no-plots"])
    assert rc == 0
    s = json.loads((tmp_path / "summary.json").read_text())
    assert s["all_expected"] is True
    (row,) = s["cases"]
    assert row["case"] == case and row["merge_slot"] == slot == row["expected_slot"]
    assert not list(tmp_path.glob("*.png"))  # --no-plots


def test_experiment_figure(tmp_path, capsys):
    assert main(["experiment", "idm", "--cases", "a", "--out", str(tmp_path)]) == 0
    _png(tmp_path / "idm-a.png")


@pytest.mark.parametrize("argv", [
    [],
    ["teleport"],
    ["run", "--case", "z"],
    ["run", "--controller", "mpc-magic"],
    ["run", "--policy", "oracle"],
    ["experiment"],
    ["experiment", "us102"],
    ["experiment", "lf", "--cases", "q"],
    ["experiment", "idm", "--cases", ""],
    ["experiment", "idm", "--controller", "nope"],
    ["experiment", "us101", "--controllers", "nope"],
    ["experiment", "us101", "--nlp-time-budget", "-1", "--no-commonroad", "--ngsim", "x"],
    ["experiment", "us101", "--data-dir", "/nonexistent/us101"],
    ["experiment", "compare", "--random", "-1"],
    ["experiment", "compare", "--variants", "nope"],
    ["experiment", "compare", "--cases", "q"],
    ["campaign", "--n", "0"],
    ["campaign", "--variants", "nope"],
    ["campaign", "--variants", ","],
    ["campaign", "--backend", "mpi"],
    ["campaign", "--config", "/nonexistent.json"],
    ["campaign", "--address", "tcp://127.0.0.1:1"],
    ["commonroad"],
    ["commonroad", "solve"],
    ["train-policies", "--iterations", "0"],
    ["train-policies", "--lane-widths", "wide"],
    ["train-policies", "--hidden", "a,b"],
], ids=lambda a: " ".join(a) or "no-args")
def test_bad_arguments_exit_2_with_one_error_line(argv, capsys, monkeypatch):
    monkeypatch.delenv("LFGC_DEBUG", raising=False)
    assert _rc(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err and err[-1].startswith(("error: ", "usage: ", "lfgc-opt")), err
    assert not any("Traceback" in line for line in err)
    if argv[:1] == ["campaign"] or argv[1:2] in (["us101"], ["compare"]):
        assert len(err) == 1 and err[0].startswith("error: "), err  # exactly one line


def test_unwritable_out_is_exit_2(tmp_path, capsys):
    f = tmp_path / "a-file"
    f.write_text("x")
    for argv in (["run", "--out", str(f / "o")],
                 ["experiment", "lf", "--cases", "b", "--out", str(f / "o")]):
        assert _rc(argv) == 2
        assert capsys.readouterr().err.startswith("error: --out")


def test_help_exits_0(capsys):
    for argv in (["--help"], ["run", "--help"], ["experiment", "--help"],
                 ["experiment", "us101", "--help"], ["experiment", "compare", "--help"],
                 ["campaign", "--help"], ["train-policies", "--help"]):
        assert _rc(argv) == 0
        assert "usage" in capsys.readouterr().out


# --------------------------------------------------------------------------- plotting
@pytest.fixture(scope="module")
def short_result():
    from lfgc_opt.controller import SampledLFGC
    from lfgc_opt.registry import make_policy
    from lfgc_opt.sim.simulator import Scenario, run_episode

    cfg = LFGCConfig()
    sc = leader_follower_scenario("d")
    sc = Scenario(sc.name, sc.ego_x, sc.ego_v, sc.vehicles, sc.road, duration=2.0)
    return run_episode(sc, SampledLFGC(cfg, LF_ROAD, make_policy("auto", cfg, LF_ROAD)), cfg)


def test_plot_episode_writes_a_png(tmp_path, short_result):
    from lfgc_opt.sim.plotting import plot_episode

    path = plot_episode(short_result, LF_ROAD, tmp_path / "deep" / "ep.png", title="t")
    assert path == tmp_path / "deep" / "ep.png"
    _png(path)


def test_panels_draw_on_given_axes(tmp_path, short_result):
    from lfgc_opt.sim.plotting import (
        plot_beliefs,
        plot_positions,
        plot_time_history,
        pyplot,
        save_figure,
    )

    plt = pyplot()
    fig, axes = plt.subplots(1, 3)
    plot_beliefs(short_result, axes[0])
    plot_positions(short_result, axes[1])
    plot_time_history(short_result, LF_ROAD, axes[2])
    # one belief curve per interacting vehicle, over the control times
    lines = axes[0].get_lines()
    assert len(lines) == len(short_result.beliefs) == 3
    assert np.array_equal(lines[0].get_xdata(), short_result.belief_t)
    path = save_figure(fig, tmp_path / "panels.png")
    _png(path)
    assert not plt.fignum_exists(fig.number)  # closed after writing
