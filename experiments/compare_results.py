"""Compare two result folders of the reproduction commands on their deterministic fields.

    python experiments/compare_results.py BEFORE_DIR AFTER_DIR [--renamed OLD=NEW ...]

Walks every ``*.json`` (and a campaign's ``episodes.csv``, row by row and the result
JSON inside) present in BEFORE_DIR, drops the wall-clock fields (:data:`TIMING`: step
and solve times, wall times, load averages, dates, and the output paths that name the
folder), and reports every other value that differs. Exit status 0 if none differs. Used
to show that a redesign left the experiment results bitwise identical (issue #13).
``--renamed OLD=NEW`` compares the key NEW of AFTER with the key OLD of BEFORE (a field
renamed with its value unchanged, e.g. ``jerk_rms=jerk_x_rms`` in session 6).
"""

from __future__ import annotations

import csv
import json
import re
import sys
from pathlib import Path

#: keys measured on the wall clock or naming the machine / output folder
TIMING = re.compile(r"(step_time|step_ms|_ms_|_ms$|wall|solve_time|sampled_time|loadavg|"
                    r"compute_time|elapsed|timestamp|started|finished|date|host|"
                    r"^out$|out_dir|^command$|plots?$|figure|runtime|seconds|^time_)")


def _walk(a, b, path, diffs, counts, renamed=None):
    if isinstance(a, dict) and isinstance(b, dict):
        if renamed:
            back = {new: old for old, new in renamed.items()}
            b = {back.get(k, k): v for k, v in b.items()}
        for k in sorted(set(a) | set(b)):
            if TIMING.search(str(k)):
                continue
            if k not in a or k not in b:
                diffs.append(f"{path}/{k}: only in {'after' if k not in a else 'before'}")
                continue
            _walk(a[k], b[k], f"{path}/{k}", diffs, counts, renamed)
    elif isinstance(a, list) and isinstance(b, list):
        if len(a) != len(b):
            diffs.append(f"{path}: length {len(a)} vs {len(b)}")
        for i, (x, y) in enumerate(zip(a, b)):
            _walk(x, y, f"{path}[{i}]", diffs, counts, renamed)
    else:
        counts[0] += 1
        if a != b and not (a != a and b != b):  # NaN == NaN here
            diffs.append(f"{path}: {a!r} vs {b!r}")


def _csv_rows(path: Path) -> dict:
    csv.field_size_limit(1 << 28)
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    out = {}
    for r in rows:
        r = dict(r)
        for k in ("params", "result"):
            if r.get(k):
                r[k] = json.loads(r[k])
        out[r["episode_id"]] = r
    return out


def compare(before: Path, after: Path, renamed: dict | None = None) -> tuple[list, int, int]:
    diffs, counts, files = [], [0], 0
    for fb in sorted(before.rglob("*")):
        if fb.suffix not in (".json", ".csv") or fb.name.endswith(".lock"):
            continue
        if fb.suffix == ".csv" and fb.name != "episodes.csv":
            continue
        fa = after / fb.relative_to(before)
        rel = str(fb.relative_to(before))
        if not fa.exists():
            diffs.append(f"{rel}: missing after")
            continue
        files += 1
        if fb.suffix == ".json":
            a, b = json.loads(fb.read_text()), json.loads(fa.read_text())
        else:
            a, b = _csv_rows(fb), _csv_rows(fa)
        _walk(a, b, rel, diffs, counts, renamed)
    return diffs, counts[0], files


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    renamed, dirs, it = {}, [], iter(argv)
    for a in it:
        if a == "--renamed":
            old, sep, new = next(it, "").partition("=")
            if not (sep and old and new):
                print(f"--renamed wants OLD=NEW, got {old}{sep}{new!r}")
                return 2
            renamed[old] = new
        else:
            dirs.append(a)
    if len(dirs) != 2:
        print(__doc__)
        return 2
    diffs, n, files = compare(Path(dirs[0]), Path(dirs[1]), renamed)
    for d in diffs[:200]:
        print(d)
    print(f"{files} files, {n} deterministic values compared, {len(diffs)} differ")
    return 0 if not diffs else 1


if __name__ == "__main__":
    sys.exit(main())
