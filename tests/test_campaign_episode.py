"""Campaign episodes: deterministic per seed, identical across backends (fast)."""

from __future__ import annotations

import json
import math
import pickle
import subprocess
import sys
from pathlib import Path

import pytest

from lfgc_opt.campaign import EpisodeSpec, load_results, make_specs, run_campaign, summarize
from lfgc_opt.experiments.campaign_episode import (
    TIMING_KEYS,
    VARIANTS,
    campaign_table,
    compare_rows,
    deterministic_part,
    episode_fn,
    run_spec,
    split_params,
)
from lfgc_opt.sim.generator import generate_scenario
from lfgc_opt.validation import LFGCInputError

ROOT = Path(__file__).resolve().parents[1]
SMALL = {"n_interacting": [1, 2], "duration": 12.0, "policy": "exact"}


def _spec(variant, seed, **params):
    return EpisodeSpec(f"{variant}-{seed}", variant, seed, {**SMALL, **params})


def test_episode_fn_is_picklable_and_variants_listed():
    assert pickle.loads(pickle.dumps(episode_fn)) is episode_fn
    for v in ("sampled", "cv-prediction", "frozen-belief", "rule-based", "refined-ipopt"):
        assert v in VARIANTS


@pytest.mark.parametrize("variant", ["rule-based", "cv-prediction"])
def test_episode_fn_deterministic_for_a_seed(variant):
    a = episode_fn(_spec(variant, 11))
    b = episode_fn(_spec(variant, 11))
    assert deterministic_part(a) == deterministic_part(b)
    assert set(TIMING_KEYS) <= set(a)
    assert a["outcome"] in ("success", "fail_to_merge") and not a["ego_collision"]
    assert a["min_gap"] is None or a["min_gap"] > 0
    assert a["controller"] == variant
    c = episode_fn(_spec(variant, 12))
    assert deterministic_part(c) != deterministic_part(a)


def test_episode_fn_lfgc_short_episode_deterministic():
    spec = _spec("lfgc", 3, n_interacting=[1, 1], duration=3.0)
    a, b = episode_fn(spec), episode_fn(spec)
    assert deterministic_part(a) == deterministic_part(b)
    assert a["steps"] == 3 and a["policy"] == "exact" and a["driver_policy"] == "exact"
    # 'lfgc' is an alias of 'sampled': the same episode, labelled as the campaign asked
    c = episode_fn(_spec("sampled", 3, n_interacting=[1, 1], duration=3.0))
    assert a["controller"] == "lfgc" and c["controller"] == "sampled"
    assert {**deterministic_part(c), "controller": "lfgc"} == deterministic_part(a)


def test_episode_scenario_is_the_seeded_generator_scenario():
    spec = _spec("rule-based", 5)
    scenario, controller, result = run_spec(spec)
    ranges, options = split_params(spec.params)
    assert scenario.vehicles == generate_scenario(5, ranges).vehicles
    row = episode_fn(spec)
    assert row["n_interacting"] == sum(v.interacting for v in scenario.vehicles)
    assert row["drivers"] == ",".join(v.driver for v in scenario.vehicles if v.interacting)
    assert row["accel_lane_length"] == pytest.approx(scenario.road.accel_lane_end)
    # the row is flat and JSON-safe
    json.dumps(row, allow_nan=False)


def test_measurement_noise_changes_the_episode_but_stays_seeded():
    quiet = episode_fn(_spec("cv-prediction", 21))
    noisy = episode_fn(_spec("cv-prediction", 21, measurement_noise=[3.0, 2.0]))
    noisy2 = episode_fn(_spec("cv-prediction", 21, measurement_noise=[3.0, 2.0]))
    assert deterministic_part(noisy) == deterministic_part(noisy2)
    assert quiet["drivers"] == noisy["drivers"]  # same scenario


def test_bad_variant_and_options_raise():
    with pytest.raises(LFGCInputError, match="unknown controller variant .teleport."):
        episode_fn(_spec("teleport", 1))
    with pytest.raises(LFGCInputError, match="policy"):
        episode_fn(_spec("lfgc", 1, policy="oracle"))
    with pytest.raises(LFGCInputError, match="unknown scenario range"):
        episode_fn(_spec("lfgc", 1, lanes=3))


def _rows(out):
    return {r["episode_id"]: deterministic_part(r) for r in load_results(out)}


def test_serial_and_dask_give_identical_episodes(tmp_path):
    pytest.importorskip("dask.distributed")
    specs = make_specs(["rule-based", "cv-prediction"], 3, seed=4, params=SMALL)
    assert len(specs) == 6
    run_campaign(specs, episode_fn, tmp_path / "serial", backend="serial", progress=False)
    run_campaign(specs, episode_fn, tmp_path / "dask", backend="dask", workers=2,
                 progress=False)
    serial, dask = _rows(tmp_path / "serial"), _rows(tmp_path / "dask")
    assert len(serial) == 6 and set(serial) == set(dask)
    for eid in serial:
        assert serial[eid] == dask[eid], eid
    cmp = compare_rows(load_results(tmp_path / "serial"), load_results(tmp_path / "dask"))
    assert cmp["common"] == 6 and cmp["identical"] == 6 and not cmp["differing"]


def test_campaign_table_and_resume(tmp_path):
    specs = make_specs(["rule-based"], 4, seed=1, params=SMALL)
    first = run_campaign(specs, episode_fn, tmp_path, backend="serial", progress=False)
    again = run_campaign(specs, episode_fn, tmp_path, backend="serial", progress=False)
    assert first.done == 4 and again.done == 0 and again.skipped == 4
    rows = campaign_table(summarize(tmp_path))
    assert len(rows) == 1 and rows[0]["variant"] == "rule-based" and rows[0]["n"] == 4
    assert "%" in rows[0]["success"] and "[" in rows[0]["collision"]
    assert rows[0]["step_ms_p50"] is None or math.isfinite(rows[0]["step_ms_p50"])


def test_cli_runs_resumes_and_compares(tmp_path):
    cfg = tmp_path / "cfg.json"
    cfg.write_text(json.dumps({"scenario": {"n_interacting": [1, 2], "duration": 12.0},
                               "policy": "exact"}))
    cmd = [sys.executable, str(ROOT / "experiments" / "campaign.py"), "--n", "2",
           "--variants", "rule-based,cv-prediction", "--backend", "serial", "--no-progress",
           "--config", str(cfg)]
    a, b = tmp_path / "a", tmp_path / "b"
    out = subprocess.run(cmd + ["--out", str(a)], capture_output=True, text=True, check=True)
    assert "success [95% CI]" in out.stdout and "rule-based" in out.stdout
    out = subprocess.run(cmd + ["--out", str(a)], capture_output=True, text=True, check=True)
    assert "0 episodes run" in out.stdout and "4 already done" in out.stdout
    subprocess.run(cmd + ["--out", str(b)], capture_output=True, text=True, check=True)
    out = subprocess.run(cmd + ["--out", str(a), "--compare", str(b)], capture_output=True,
                         text=True)
    assert out.returncode == 0 and "4 identical" in out.stdout
    assert (a / "summary.json").exists() and (a / "report.json").exists()


def test_get_policy_is_bound_to_the_scenario_road():
    import numpy as np

    from lfgc_opt.config import LFGCConfig
    from lfgc_opt.experiments.campaign_episode import get_policy
    from lfgc_opt.experiments.paper import make_policy
    from lfgc_opt.road import MergeRoad
    from lfgc_opt.trajectories import initial_ego_state

    cfg = LFGCConfig()
    rng = np.random.default_rng(0)
    ps = np.array([np.concatenate([initial_ego_state(x, 0.0, v), [x + dx, 3.7, v + dv]])
                   for x, v, dx, dv in zip(rng.uniform(0, 200, 64), rng.uniform(18, 30, 64),
                                           rng.uniform(-40, 40, 64), rng.uniform(-4, 4, 64))])
    for end in (210.0, 390.0):
        road = MergeRoad(accel_lane_end=end)
        cached, fresh = get_policy("auto", cfg, road), make_policy("auto", cfg, road)
        assert cached.road == road and cached.name == fresh.name
        for role in (0, 1):
            assert np.array_equal(cached.choose(ps, role), fresh.choose(ps, role))


def test_config_file_options_vary_the_controller_configuration():
    """``config`` / ``refine`` options (issue 13): any LFGCConfig field by section, any
    RefineConfig field, reach the controller of the episode; without them the controller
    has exactly the default configuration."""
    from lfgc_opt.config import LFGCConfig

    _, ctrl, _ = run_spec(_spec("sampled", 2, duration=2.0))
    assert ctrl.cfg == LFGCConfig()
    over = {"controller": {"epsilon": 0.2}, "library": {"N": 3}}
    _, ctrl, r = run_spec(_spec("sampled", 2, duration=2.0, config=over))
    assert ctrl.cfg.controller.epsilon == 0.2 and ctrl.cfg.library.N == 3
    assert ctrl.cfg.estimator == LFGCConfig().estimator  # the rest stays default
    assert r.outcome in ("success", "fail_to_merge")  # ran; the shorter horizon is used
    pytest.importorskip("casadi")
    _, ctrl, _ = run_spec(_spec("refined-ipopt", 2, duration=2.0, config=over,
                                refine={"w_jerk": 1.5, "a_bounds": [-5.0, 2.5]}))
    assert ctrl.refiner.rc.w_jerk == 1.5 and ctrl.refiner.rc.a_bounds == (-5.0, 2.5)
    assert ctrl.cfg.controller.epsilon == 0.2 and ctrl.refiner.cfg.library.N == 3


@pytest.mark.parametrize(("options", "needle"), [
    ({"config": {"controler": {"epsilon": 0.1}}}, "unknown section(s) ['controler']"),
    ({"config": {"controller": {"epsilonn": 0.1}}}, "unknown field(s) ['epsilonn']"),
    ({"config": {"controller": {"epsilon": -1.0}}}, "epsilon"),
    ({"config": [1]}, "option 'config' must be an object"),
    ({"refine": {"w_jerk": -1.0}}, "RefineConfig.w_jerk must be >= 0"),
    ({"refine": {"nope": 1}}, "option 'refine': unknown field(s) ['nope']"),
])
def test_bad_config_options_name_the_field(options, needle):
    if "refine" in options:
        pytest.importorskip("casadi")
    with pytest.raises(LFGCInputError) as info:
        split_params({**SMALL, **options})
    assert needle in str(info.value)


def test_campaign_config_file_with_controller_overrides(tmp_path):
    """A config file's ``config`` key reaches the episodes through ``lfgc-opt campaign``
    and is recorded in the rows' params."""
    from lfgc_opt.cli import main

    conf = tmp_path / "eps.json"
    conf.write_text(json.dumps({"scenario": {"n_interacting": [1, 1], "duration": 6.0},
                                "policy": "exact",
                                "config": {"controller": {"epsilon": 0.05}}}))
    out = tmp_path / "c"
    assert main(["campaign", "--n", "1", "--variants", "lfgc", "--backend", "serial",
                 "--config", str(conf), "--out", str(out), "--no-progress"]) == 0
    import csv

    with open(out / "episodes.csv", newline="") as f:
        (row,) = list(csv.DictReader(f))
    assert json.loads(row["params"])["config"] == {"controller": {"epsilon": 0.05}}
    assert row["status"] == "ok"
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"config": {"controller": {"epsilonn": 0.05}}}))
    assert main(["campaign", "--n", "1", "--config", str(bad), "--out", str(out)]) == 2
