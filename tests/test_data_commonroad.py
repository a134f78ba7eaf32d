"""CommonRoad 2020a US-101 loader on the real scenarios (skipped without data or commonroad-io).

Data directory: ``$LFGC_US101_DIR`` or ``<repo>/../shared/data/us101-commonroad``.
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip(
    "commonroad", reason="commonroad-io not installed (pip install lfgc-opt[commonroad])"
)

from lfgc_opt.data.commonroad import (  # noqa: E402
    load_commonroad_scenarios,
    planning_problems,
    read_commonroad,
)
from lfgc_opt.data.replay import find_merges  # noqa: E402

DATA_DIR = Path(
    os.environ.get(
        "LFGC_US101_DIR", Path(__file__).resolve().parents[2] / "shared/data/us101-commonroad"
    )
)

if not DATA_DIR.is_dir():
    pytest.skip(
        f"US-101 CommonRoad scenarios not found at {DATA_DIR} (set LFGC_US101_DIR)",
        allow_module_level=True,
    )

# Recorded merges (auxiliary / ramp lane -> lane 5) per scenario, from the reference notes.
EXPECTED_MERGES = {
    9: [434],
    12: [284, 296],
    13: [97, 118],
    14: [63],
    18: [352],
    20: [441],
    22: [668, 679],
    23: [118],
    25: [441],
}


def scenario_number(name: str) -> int:
    return int(name.split("US101-")[1].split("_")[0])


@pytest.fixture(scope="module")
def recordings():
    files = sorted(DATA_DIR.glob("USA_US101-*.xml"), key=lambda p: scenario_number(p.name))
    return {scenario_number(p.name): read_commonroad(p) for p in files}


@pytest.fixture(scope="module")
def loaded():
    return load_commonroad_scenarios(DATA_DIR)


def test_all_files_load(loaded, recordings):
    scenarios, errors = loaded
    assert errors == []
    assert sorted(recordings) == sorted(EXPECTED_MERGES)
    assert {scenario_number(s.name) for s in scenarios} == set(EXPECTED_MERGES)
    for rec in recordings.values():
        assert rec.dt == pytest.approx(0.1)
        assert len(rec.tracks) > 20


def test_merges_match_reference_list(recordings):
    found = {
        n: sorted(m.vehicle_id for m in find_merges(rec.tracks)) for n, rec in recordings.items()
    }
    assert found == EXPECTED_MERGES


def test_scenarios_match_merges(loaded):
    scenarios, _ = loaded
    got: dict[int, list[int]] = {}
    for s in scenarios:
        got.setdefault(scenario_number(s.name), []).append(s.ego.vehicle_id)
        assert s.name.endswith(f":{s.ego.vehicle_id}")
        assert s.frame_start <= s.human_merge_frame <= s.frame_end
        assert s.ego.frames[0] == s.frame_start
        ids = [t.vehicle_id for t in (*s.interacting, *s.environment)]
        assert s.ego.vehicle_id not in ids and len(ids) == len(set(ids))
        assert 1 <= len(s.interacting) <= 3
        assert all(t.lane[0] == 5 for t in s.interacting)  # all present at frame_start
    assert {k: sorted(v) for k, v in got.items()} == EXPECTED_MERGES


def test_lane_ids_and_road_frame(recordings):
    for n, rec in recordings.items():
        lanes = set(rec.lanelet_lanes.values())
        assert {1, 2, 3, 4, 5, 6} <= lanes <= {1, 2, 3, 4, 5, 6, 7, 8}, n
        w = rec.road.lane_width
        assert 3.5 < w < 3.9, n
        assert rec.road.n_main_lanes == 5
        y = np.concatenate([t.y for t in rec.tracks.values()])
        lane = np.concatenate([t.lane for t in rec.tracks.values()])
        psi = np.concatenate([t.psi for t in rec.tracks.values()])
        # straightened frame: the auxiliary-lane centre line at y = 0, lane 5 at +w, and
        # lanes 1..6 ordered from the median (left, larger y) to the right
        centre_y = {}
        for lid, c in rec.lanelet_centers.items():
            centre_y.setdefault(rec.lanelet_lanes[lid], []).append(c[:, 1])
        centre_y = {k: np.concatenate(v) for k, v in centre_y.items()}
        assert np.all(np.abs(centre_y[6]) < 0.3), n
        assert np.all(np.abs(centre_y[5] - w) < 0.3), n
        med = [np.median(centre_y[k]) for k in range(1, 7)]
        assert all(3.2 < a - b < 3.9 for a, b in zip(med, med[1:])), n
        # recorded vehicles agree: lane-5 traffic drives near the lane-5 centre (the
        # trajectories sit ~0.2-0.7 m right of the OSM lanelets in every lane of these files)
        assert -0.8 < np.median(y[lane == 5]) - w < 0.3, n
        # every lane-5/6 sample lies within its lane band (polygon assignment vs frame)
        tol = 0.3
        assert np.all(np.abs(y[lane == 6]) < 0.5 * w + tol), n
        assert np.all(np.abs(y[lane == 5] - w) < 0.5 * w + tol), n
        # headings are relative to the road: traffic drives along +x
        assert np.median(np.abs(psi)) < 0.05, n
        # the merge lane ends where lane 6 ends: off-ramp start or the end of the mapped road
        x_end = max(c[:, 0].max() for c in rec.lanelet_centers.values())
        aux_end = max(
            c[:, 0].max() for lid, c in rec.lanelet_centers.items() if rec.lanelet_lanes[lid] == 6
        )
        assert rec.road.merge_lane_end_x == pytest.approx(aux_end), n
        assert 0.0 < rec.road.merge_lane_end_x <= x_end + 0.5, n


def test_merging_vehicles_move_from_merge_lane_to_target_lane(recordings):
    for n, ids in EXPECTED_MERGES.items():
        rec = recordings[n]
        w = rec.road.lane_width
        merges = {m.vehicle_id: m for m in find_merges(rec.tracks)}
        for vid in ids:
            tr = rec.tracks[vid]
            m = merges[vid]
            start = tr.frames == m.frame_start
            # starts in the merge lane (right of the lane-5/6 marking), possibly already
            # drifting towards it (vehicles recorded from mid-lane-change on)
            assert -0.75 * w < tr.y[start][0] < 0.6 * w, (n, vid)
            after = tr.frames >= m.frame_merge
            # ends in the target lane, left of the marking and near its centre
            assert 0.5 * w - 0.1 < tr.y[-1] < 1.5 * w + 0.1, (n, vid)
            assert np.all(tr.y[after] > 0.4 * w), (n, vid)
            assert tr.y[-1] - tr.y[start][0] > 0.1, (n, vid)


def test_planning_problems_start_on_ramp(recordings):
    for n in (22, 23, 25):
        pp = recordings[n].planning_problems
        assert len(pp) == 1, n
        (x, y, v, psi), w = next(iter(pp.values())), recordings[n].road.lane_width
        assert abs(y) < 0.5 * w, n  # on the auxiliary lane
        assert 5.0 < v < 30.0 and abs(psi) < 0.2, n
        assert 0.0 <= x < recordings[n].road.merge_lane_end_x, n
    path = DATA_DIR / "USA_US101-22_1_T-1.xml"
    (state,) = planning_problems(path).values()
    np.testing.assert_allclose(state, next(iter(recordings[22].planning_problems.values())))


def test_truncated_file_reported_others_load(tmp_path, loaded):
    names = ["USA_US101-9_1_T-1.xml", "USA_US101-14_1_T-1.xml", "USA_US101-25_1_T-1.xml"]
    for name in names:
        shutil.copyfile(DATA_DIR / name, tmp_path / name)
    bad = tmp_path / names[1]
    data = bad.read_bytes()
    bad.write_bytes(data[: len(data) // 2])
    scenarios, errors = load_commonroad_scenarios(tmp_path)
    assert [e.file for e in errors] == [names[1]]
    assert errors[0].reason and names[1] in str(errors[0])
    assert sorted(s.name for s in scenarios) == sorted(
        s.name for s in loaded[0] if scenario_number(s.name) in (9, 25)
    )


def test_missing_directory_raises(tmp_path):
    with pytest.raises(FileNotFoundError):
        load_commonroad_scenarios(tmp_path / "nope")


def test_missing_commonroad_gives_install_hint(monkeypatch):
    import sys

    for mod in ("commonroad", "commonroad.common", "commonroad.common.file_reader"):
        monkeypatch.setitem(sys.modules, mod, None)
    with pytest.raises(ImportError, match=r"pip install lfgc-opt\[commonroad\]"):
        load_commonroad_scenarios(DATA_DIR)
    with pytest.raises(ImportError, match=r"pip install lfgc-opt\[commonroad\]"):
        read_commonroad(DATA_DIR / "USA_US101-9_1_T-1.xml")


def test_one_default_folder_for_the_us101_recordings(monkeypatch, tmp_path):
    """The replay experiment and the SUMO path's non-reactive replays share one default:
    ``$LFGC_US101_DIR``, else ../shared/data/us101-commonroad next to the checkout (the
    SUMO path used to need the variable and reported ``no_recording`` without it)."""
    from lfgc_opt.data.commonroad import REPO, default_us101_dir
    from lfgc_opt.experiments.replay_us101 import default_data_dir

    monkeypatch.setenv("LFGC_US101_DIR", str(tmp_path))
    assert default_us101_dir() == tmp_path == default_data_dir()
    monkeypatch.delenv("LFGC_US101_DIR")
    expect = (REPO / ".." / "shared" / "data" / "us101-commonroad").resolve()
    assert default_us101_dir() == expect == default_data_dir()
    assert (REPO / "lfgc_opt" / "data" / "commonroad.py").is_file()
