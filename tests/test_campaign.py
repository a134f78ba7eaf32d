"""Tests of lfgc_opt.campaign: backends, errors/replay, crash-safe resume, summaries."""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

try:
    import lfgc_opt.campaign  # noqa: F401
except ImportError:  # checkout not installed (no `pip install -e .`): import it from here
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import lfgc_opt.campaign as campaign  # noqa: E402
from lfgc_opt.campaign import (  # noqa: E402
    EPISODES_FILE,
    SUMMARY_FILE,
    CampaignRepairWarning,
    EpisodeSpec,
    load_results,
    load_spec,
    make_specs,
    replay_episode,
    run_campaign,
    summarize,
)
from lfgc_opt.stats import wilson_interval  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))  # campaign_toy, for the workers too
from campaign_toy import toy_episode  # noqa: E402

REPO_ROOT = Path(campaign.__file__).resolve().parents[2]
TESTS = Path(__file__).resolve().parent


def _specs(n: int = 6, **params) -> list[EpisodeSpec]:
    specs = make_specs(["lfgc", "lfgc_casadi"], n, seed=3, params=params)
    specs.append(EpisodeSpec("boom", "lfgc", 12345, {**params, "fail": True}))
    return specs


def _data_lines(out_dir: Path) -> list[str]:
    """Rows of episodes.csv (without the header), as text, in file order."""
    lines = (out_dir / EPISODES_FILE).read_text().splitlines()
    assert lines[0] == ",".join(campaign.COLUMNS)
    return lines[1:]


def _ids(out_dir: Path) -> list[str]:
    return [row["episode_id"] for row in load_results(out_dir)]


# ---------------------------------------------------------------------- specs


def test_episode_spec_json_round_trip_and_normalisation():
    import numpy as np

    spec = EpisodeSpec("e1", "lfgc", np.int64(7), {"gaps": (10.0, 12.5), "n": np.int32(3)})
    assert spec.seed == 7 and type(spec.seed) is int
    assert spec.params == {"gaps": [10.0, 12.5], "n": 3}  # JSON form: what workers see
    again = EpisodeSpec.from_json(spec.to_json())
    assert again == spec and hash(again) == hash(spec)
    assert json.loads(spec.to_json())["params"] == {"gaps": [10.0, 12.5], "n": 3}


@pytest.mark.parametrize(
    ("args", "match"),
    [
        (("", "v", 1, {}), "episode_id must be a non-empty str"),
        (("a\nb", "v", 1, {}), "episode_id must not contain newlines"),
        (("e", "v", -1, {}), r"seed of episode 'e' must be >= 0"),
        (("e", "v", 1.5, {}), r"seed of episode 'e' must be an int, got 1.5"),
        (("e", "v", 1, {"x": math.nan}), r"params of episode 'e' must be JSON-serialisable"),
        (("e", "v", 1, {"x": object()}), r"params of episode 'e' must be JSON-serialisable"),
        (("e", "v", 1, {1: 2}), r"params of episode 'e' must have str keys, got 1"),
    ],
)
def test_episode_spec_validation(args, match):
    with pytest.raises(ValueError, match=match):
        EpisodeSpec(*args)


def test_make_specs_is_paired_and_prefix_stable():
    small = make_specs({"lfgc": {"ctrl": "a"}, "ref": {}}, 3, seed=5, params={"density": 0.1})
    big = make_specs({"lfgc": {"ctrl": "a"}, "ref": {}}, 5, seed=5, params={"density": 0.1})
    assert big[: len(small)] == small  # extending a campaign keeps the old episodes
    assert [s.episode_id for s in small[:2]] == ["lfgc-00000", "ref-00000"]
    assert small[0].seed == small[1].seed  # common random numbers across variants
    assert small[0].params == {"density": 0.1, "ctrl": "a"} and small[1].params == {"density": 0.1}
    assert len({s.seed for s in big}) == 5 and all(0 <= s.seed < 2**63 for s in big)


# ------------------------------------------------------------------- backends


def test_backends_give_identical_rows(tmp_path):
    specs = _specs()
    dirs = {}
    for backend in ("serial", "processes"):
        dirs[backend] = tmp_path / backend
        res = run_campaign(specs, toy_episode, dirs[backend], backend=backend, workers=2)
        assert (res.total, res.done, res.skipped, res.errors) == (13, 13, 0, 1)
    reference = sorted(_data_lines(dirs["serial"]))
    assert len(reference) == len(specs)
    assert sorted(_data_lines(dirs["processes"])) == reference
    summary = (dirs["serial"] / SUMMARY_FILE).read_text()
    assert (dirs["processes"] / SUMMARY_FILE).read_text() == summary


def test_dask_backend_gives_identical_rows(tmp_path, monkeypatch):
    monkeypatch.setattr(campaign.backends, "_DASK_MIN_IN_FLIGHT", 3)  # exercise the refill path
    distributed = pytest.importorskip(
        "dask.distributed", reason="dask[distributed] not installed (pip install lfgc-opt[dask])"
    )
    specs = _specs()
    run_campaign(specs, toy_episode, tmp_path / "serial", backend="serial")
    with distributed.LocalCluster(
        n_workers=1, threads_per_worker=2, processes=False, dashboard_address=":0"
    ) as cluster:
        res = run_campaign(specs, toy_episode, tmp_path / "dask", backend="dask", address=cluster)
        with distributed.Client(cluster) as client:  # an existing client is used, not closed
            run_campaign(specs, toy_episode, tmp_path / "client", backend="dask", address=client)
            assert client.status == "running"
    assert (res.done, res.errors) == (13, 1)
    reference = sorted(_data_lines(tmp_path / "serial"))
    assert sorted(_data_lines(tmp_path / "dask")) == reference
    assert sorted(_data_lines(tmp_path / "client")) == reference


def test_dask_default_local_cluster(tmp_path):
    pytest.importorskip("dask.distributed", reason="dask[distributed] not installed")
    specs = _specs(2)
    run_campaign(specs, toy_episode, tmp_path / "serial", backend="serial")
    res = run_campaign(specs, toy_episode, tmp_path / "dask", backend="dask", workers=1)
    assert (res.done, res.errors) == (5, 1)
    assert sorted(_data_lines(tmp_path / "dask")) == sorted(_data_lines(tmp_path / "serial"))


def _dying_episode(spec: EpisodeSpec) -> dict:
    if spec.episode_id == "die":
        time.sleep(0.5)  # let the other episodes finish first
        os._exit(3)  # like a segfault / OOM kill of the worker process
    return toy_episode(spec)


def test_dead_worker_process_stops_campaign_but_keeps_rows(tmp_path):
    specs = [EpisodeSpec("die", "v", 0), *make_specs(["v"], 3)]
    with pytest.raises(RuntimeError, match=r"worker process died abruptly .*\['die'\]"):
        run_campaign(specs, _dying_episode, tmp_path, backend="processes", workers=2)
    assert sorted(_ids(tmp_path)) == ["v-00000", "v-00001", "v-00002"]
    res = run_campaign(specs[1:], _dying_episode, tmp_path, backend="processes", workers=2)
    assert (res.done, res.skipped) == (0, 3)


def test_unknown_backend_and_unpicklable_fn_are_rejected(tmp_path):
    with pytest.raises(ValueError, match=r"backend must be one of .* got 'threads'"):
        run_campaign(_specs(1), toy_episode, tmp_path, backend="threads")
    with pytest.raises(TypeError, match="episode_fn must be picklable"):
        run_campaign(_specs(1), lambda spec: {}, tmp_path / "lam", backend="processes")


# ---------------------------------------------------------------- errors/replay


def test_error_is_recorded_with_seed_and_replayable(tmp_path):
    res = run_campaign(_specs(3), toy_episode, tmp_path, backend="serial")
    assert (res.done, res.errors, res.ok) == (7, 1, 6)  # the campaign went on
    rows = {r["episode_id"]: r for r in load_results(tmp_path)}
    bad = rows["boom"]
    assert bad["status"] == "error" and bad["seed"] == 12345
    assert bad["error"] == "RuntimeError: toy failure in episode boom (seed=12345)"
    assert "Traceback (most recent call last)" in bad["traceback"]
    assert bad["param.fail"] is True
    assert all(r["status"] == "ok" and r["error"] is None for k, r in rows.items() if k != "boom")

    assert load_spec(tmp_path, "boom") == EpisodeSpec("boom", "lfgc", 12345, {"fail": True})
    with pytest.raises(RuntimeError, match=r"toy failure in episode boom \(seed=12345\)"):
        replay_episode(tmp_path, "boom", toy_episode)
    replayed = replay_episode(tmp_path, "lfgc-00001", toy_episode)
    stored = rows["lfgc-00001"]
    assert json.dumps(replayed) == json.dumps({k: stored[k] for k in replayed})
    with pytest.raises(KeyError, match="'nope' has no row"):
        replay_episode(tmp_path, "nope", toy_episode)


def _bad_result_episode(spec: EpisodeSpec) -> dict:
    if spec.params["kind"] == "list":
        return {"outcome": "success", "trace": [1, 2]}
    if spec.params["kind"] == "reserved":
        return {"outcome": "success", "seed": 1}
    return "success"  # not a dict


def test_invalid_results_become_error_rows(tmp_path):
    specs = [EpisodeSpec(k, "v", 0, {"kind": k}) for k in ("list", "reserved", "str")]
    res = run_campaign(specs, _bad_result_episode, tmp_path, backend="serial")
    assert res.errors == 3
    errors = {r["episode_id"]: r["error"] for r in load_results(tmp_path)}
    assert errors["list"] == "TypeError: episode_fn result 'trace' must be a scalar " + (
        "(str, int, float, bool or None), got list"
    )
    assert errors["reserved"].startswith("ValueError: episode_fn result key 'seed' is reserved")
    assert errors["str"] == "TypeError: episode_fn must return a dict, got str"


_FLAKY_FAILS = {"on": True}


def _flaky_episode(spec: EpisodeSpec) -> dict:
    if _FLAKY_FAILS["on"] and spec.episode_id == "lfgc-00001":
        raise OSError("licence server unreachable\nsecond line \\ with backslash")
    return toy_episode(spec)


def test_retry_errors_replaces_error_rows(tmp_path):
    specs = make_specs(["lfgc"], 3, seed=1)
    _FLAKY_FAILS["on"] = True
    run_campaign(specs, _flaky_episode, tmp_path, backend="serial")
    rows = {r["episode_id"]: r for r in load_results(tmp_path)}
    # Multi-line messages survive the one-line-per-row encoding.
    assert rows["lfgc-00001"]["error"] == (
        "OSError: licence server unreachable\nsecond line \\ with backslash"
    )
    _FLAKY_FAILS["on"] = False
    again = run_campaign(specs, _flaky_episode, tmp_path, backend="serial")
    assert (again.done, again.skipped, again.retried) == (0, 3, 0)  # errors kept by default
    fixed = run_campaign(specs, _flaky_episode, tmp_path, backend="serial", retry_errors=True)
    assert (fixed.done, fixed.skipped, fixed.retried, fixed.errors) == (1, 2, 1, 0)
    assert sorted(_ids(tmp_path)) == [s.episode_id for s in specs]
    assert {r["status"] for r in load_results(tmp_path)} == {"ok"}


# ----------------------------------------------------------------------- resume


def test_rerun_skips_finished_and_extends(tmp_path):
    first = run_campaign(make_specs(["a", "b"], 2), toy_episode, tmp_path, backend="serial")
    before = _data_lines(tmp_path)
    more = run_campaign(make_specs(["a", "b"], 4), toy_episode, tmp_path, backend="serial")
    assert (first.done, more.done, more.skipped) == (4, 4, 4)
    after = _data_lines(tmp_path)
    assert after[: len(before)] == before and len(after) == 8


def test_different_spec_for_existing_id_is_rejected(tmp_path):
    original = [EpisodeSpec("e7", "lfgc", 1, {"density": 0.1})]
    run_campaign(original, toy_episode, tmp_path, backend="serial")
    changed = [EpisodeSpec("e7", "lfgc", 2, {"density": 0.2})]
    with pytest.raises(ValueError, match=r"episode_id 'e7' with a different spec \(seed: stored 1"):
        run_campaign(changed, toy_episode, tmp_path, backend="serial")


def test_duplicate_ids_in_specs_are_rejected(tmp_path):
    specs = [EpisodeSpec("x", "a", 1), EpisodeSpec("x", "b", 2)]
    with pytest.raises(ValueError, match=r"episode_id 'x' is used by specs\[0\] and specs\[1\]"):
        run_campaign(specs, toy_episode, tmp_path, backend="serial")


_KILL_SCRIPT = textwrap.dedent(
    """
    import sys
    from pathlib import Path

    from campaign_toy import toy_episode
    from lfgc_opt.campaign import EpisodeSpec, run_campaign

    if __name__ == "__main__":
        specs_file, out_dir, backend = sys.argv[1:4]
        specs = [EpisodeSpec.from_json(line) for line in Path(specs_file).read_text().splitlines()]
        run_campaign(specs, toy_episode, out_dir, backend=backend, workers=2, progress=False)
    """
)


def _count_rows(path: Path) -> int:
    try:
        return max(path.read_bytes().count(b"\n") - 1, 0)
    except FileNotFoundError:
        return 0


@pytest.mark.parametrize("backend", ["serial", "processes"])
def test_resume_after_sigkill(tmp_path, backend):
    specs = make_specs(["lfgc", "lfgc_casadi"], 12, seed=9, params={"sleep_s": 0.04})
    specs_file = tmp_path / "specs.jsonl"
    specs_file.write_text("".join(s.to_json() + "\n" for s in specs))
    script = tmp_path / "run.py"
    script.write_text(_KILL_SCRIPT)
    out = tmp_path / "out"
    pythonpath = os.pathsep.join(p for p in (str(REPO_ROOT), str(TESTS),
                                             os.environ.get("PYTHONPATH")) if p)
    env = {**os.environ, "PYTHONPATH": pythonpath}
    proc = subprocess.Popen(
        [sys.executable, str(script), str(specs_file), str(out), backend],
        env=env,
        start_new_session=True,  # own process group: SIGKILL reaches the pool workers too
        stderr=subprocess.PIPE,
    )
    try:
        deadline = time.monotonic() + 30.0
        while _count_rows(out / EPISODES_FILE) < 4:
            assert proc.poll() is None, proc.stderr.read().decode()
            assert time.monotonic() < deadline, "campaign subprocess wrote no rows"
            time.sleep(0.01)
        # While it runs, a second runner on the same out_dir is refused.
        with pytest.raises(RuntimeError, match="another run_campaign process is writing"):
            run_campaign(specs, toy_episode, out, backend="serial")
    finally:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()
        proc.stderr.close()
    rows_at_kill = _count_rows(out / EPISODES_FILE)
    assert 4 <= rows_at_kill < len(specs), "kill did not land mid-campaign"
    before = _data_lines(out)

    res = run_campaign(specs, toy_episode, out, backend="serial", progress=False)
    assert res.skipped == len(before) and res.done == len(specs) - len(before)
    ids = _ids(out)
    assert sorted(ids) == sorted(s.episode_id for s in specs)  # none missing, no duplicates
    assert _data_lines(out)[: len(before)] == before  # finished rows untouched
    reference = tmp_path / "reference"
    run_campaign(specs, toy_episode, reference, backend="processes", workers=2)
    assert sorted(_data_lines(out)) == sorted(_data_lines(reference))


def test_torn_last_line_is_repaired(tmp_path):
    specs = _specs(2)
    run_campaign(specs, toy_episode, tmp_path, backend="serial")
    complete = sorted(_data_lines(tmp_path))
    path = tmp_path / EPISODES_FILE
    data = path.read_bytes()
    path.write_bytes(data[:-25])  # killed in the middle of writing the last row

    assert len(load_results(tmp_path)) == len(specs) - 1  # readers ignore the torn tail
    with pytest.warns(CampaignRepairWarning, match="dropped an incomplete last line"):
        res = run_campaign(specs, toy_episode, tmp_path, backend="serial")
    assert res.repaired and res.done == 1 and res.skipped == len(specs) - 1
    assert sorted(_data_lines(tmp_path)) == complete


@pytest.mark.parametrize(
    "damage",
    [
        lambda data: b"episode_id,vari",  # killed while writing the header
        lambda data: data + b"\x00" * 40 + b"\n",  # zero-filled block after a power loss
        lambda data: data + b"\n",  # stray blank line
    ],
    ids=["torn-header", "nul-tail", "blank-tail"],
)
def test_other_damaged_tails_are_repaired(tmp_path, damage):
    specs = _specs(1)
    path = tmp_path / EPISODES_FILE
    run_campaign(specs, toy_episode, tmp_path, backend="serial")
    complete = sorted(_data_lines(tmp_path))
    path.write_bytes(damage(path.read_bytes()))
    with pytest.warns(CampaignRepairWarning):
        run_campaign(specs, toy_episode, tmp_path, backend="serial")
    assert sorted(_data_lines(tmp_path)) == complete


def test_damage_before_the_last_line_is_an_error(tmp_path):
    run_campaign(_specs(2), toy_episode, tmp_path, backend="serial")
    path = tmp_path / EPISODES_FILE
    lines = path.read_bytes().split(b"\n")
    lines[2] = lines[2][:30]  # line 3 of the file
    path.write_bytes(b"\n".join(lines))
    with pytest.raises(ValueError, match=r"line 3 is damaged"):
        run_campaign(_specs(2), toy_episode, tmp_path, backend="serial")
    with pytest.raises(ValueError, match=r"line 3 is damaged"):
        load_results(tmp_path)


def test_foreign_file_is_not_overwritten(tmp_path):
    (tmp_path / EPISODES_FILE).write_text("a,b,c\n1,2,3\n")
    with pytest.raises(ValueError, match="is not a campaign episodes file"):
        run_campaign(_specs(1), toy_episode, tmp_path, backend="serial")
    assert (tmp_path / EPISODES_FILE).read_text() == "a,b,c\n1,2,3\n"


# ---------------------------------------------------------------------- summary


def test_summary_json_content(tmp_path):
    variants = {"lfgc": {}, "never": {"p_fail": 1.0, "p_collision": 0.0}}
    specs = make_specs(variants, 40, seed=4)
    specs.append(EpisodeSpec("boom", "lfgc", 1, {"fail": True}))
    res = run_campaign(specs, toy_episode, tmp_path, backend="processes", workers=2)
    assert res.summary_path == tmp_path / SUMMARY_FILE
    text = res.summary_path.read_text()
    summary = json.loads(text, parse_constant=lambda c: pytest.fail(f"non-JSON constant {c}"))
    assert [p.name for p in tmp_path.iterdir() if p.name.endswith(".tmp")] == []

    assert (summary["n_episodes"], summary["n_ok"], summary["n_error"]) == (81, 80, 1)
    lfgc = summary["variants"]["lfgc"]
    assert (lfgc["n_episodes"], lfgc["n_ok"], lfgc["n_error"]) == (41, 40, 1)
    assert lfgc["error_ids"] == ["boom"]
    rows = [r for r in load_results(tmp_path) if r["variant"] == "lfgc" and r["status"] == "ok"]
    n_success = sum(r["outcome"] == "success" for r in rows)
    assert lfgc["outcomes"]["n"] == 40
    assert lfgc["outcomes"]["success"]["count"] == n_success
    assert lfgc["outcomes"]["success"]["rate"] == pytest.approx(n_success / 40)
    assert (lfgc["outcomes"]["success"]["ci_low"], lfgc["outcomes"]["success"]["ci_high"]) == (
        pytest.approx(wilson_interval(n_success, 40))
    )
    merge = lfgc["metrics"]["merge_time"]
    assert merge["n"] == n_success  # NaN merge times of failed merges are ignored
    assert merge["median_ci_low"] <= merge["p50"] <= merge["median_ci_high"]
    assert 2.0 <= merge["p50"] <= merge["p90"] <= 8.0  # toy merge time ~ U(2, 8) s
    assert set(lfgc["metrics"]) == {"merge_time", "step_time_median", "min_gap"}

    never = summary["variants"]["never"]
    assert never["outcomes"]["fail_to_merge"]["count"] == 40
    assert never["outcomes"]["success"]["rate"] == 0.0
    assert never["metrics"]["merge_time"]["n"] == 0
    assert never["metrics"]["merge_time"]["p50"] is None  # NaN written as null
    assert summarize(tmp_path)["variants"]["never"]["metrics"]["step_time_median"]["n"] == 40
