"""Every ``lfgc-opt`` subcommand on a tiny input (or its clean exit 2 on bad arguments),
and the plotting functions (a non-empty figure file is written)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from lfgc_opt.cli import build_parser, main
from lfgc_opt.config import LFGCConfig
from lfgc_opt.sim.scenarios import LF_ROAD, leader_follower_scenario

PNG = b"\x89PNG\r\n\x1a\n"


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
    assert set(sub.choices) == {"run", "experiment", "commonroad", "train-policies"}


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


def test_unwritable_out_is_exit_2(tmp_path, capsys):
    f = tmp_path / "a-file"
    f.write_text("x")
    for argv in (["run", "--out", str(f / "o")],
                 ["experiment", "lf", "--cases", "b", "--out", str(f / "o")]):
        assert _rc(argv) == 2
        assert capsys.readouterr().err.startswith("error: --out")


def test_help_exits_0(capsys):
    for argv in (["--help"], ["run", "--help"], ["experiment", "--help"],
                 ["train-policies", "--help"]):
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
