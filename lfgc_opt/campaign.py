"""Crash-safe, resumable runner for randomised scenario campaigns.

A *campaign* runs one episode function over many :class:`EpisodeSpec` (id, controller
variant, RNG seed, JSON parameters) and records one row per finished episode. It knows
nothing about the simulator: anything callable as ``episode_fn(spec) -> dict`` that
returns a flat dict of scalars (``{"outcome": "success", "merge_time": 4.2, ...}``) works.

On-disk layout of ``out_dir``::

    episodes.csv     one row per finished episode (see below), append-only
    summary.json     per-variant rates and metric quantiles (:func:`write_summary`)
    .campaign.lock   POSIX lock held while a run_campaign call writes to out_dir

``episodes.csv`` has fixed columns, so rows with different result keys still line up::

    episode_id, variant, seed, params, status, error, result

``params`` and ``result`` are compact JSON objects (``result`` may hold ``NaN``, e.g. the
merge time of an episode that never merged, written as Python's ``json`` does);
``status`` is ``"ok"`` or ``"error"``;
``error`` is ``"ExceptionType: message"`` for failed episodes (newlines / backslashes are
backslash-escaped so that every record is exactly one physical line) and empty
otherwise; the full traceback of a failed episode is kept as ``result["traceback"]``.
The ``params`` column is stored next to ``seed`` so that any row -- in particular a failed
one -- can be re-run on its own (:func:`replay_episode`) and so that re-using an
``out_dir`` with different specs is detected. :func:`load_results` flattens the rows into
dicts for analysis.

Durability and resume
---------------------
Only the parent process writes the file: each row is written with a single ``write`` and
``fsync``-ed before the next one, so killing a campaign (Ctrl-C, ``SIGKILL``, a cluster
pre-emption) loses at most the episodes still running. Calling :func:`run_campaign` again
with the same ``out_dir`` skips every episode whose id already has a row, re-runs the
rest, and repairs a torn last line left by a kill in the middle of a write (the line is
dropped with a :class:`CampaignRepairWarning` and its episode is re-run). Only the last
line can legitimately be incomplete; a damaged line elsewhere raises ``ValueError``
naming the line, since that indicates external modification.

Determinism
-----------
Rows depend only on ``episode_fn`` and the spec, never on the backend, the number of
workers or the completion order (which decides the *order* of rows in the file, nothing
else). Make ``episode_fn`` derive all randomness from ``spec.seed``. (The traceback kept
for a failed episode names source files, so it can differ between machines.)
"""

from __future__ import annotations

import csv
import io
import json
import math
import numbers
import os
import pickle
import re
import sys
import tempfile
import time
import traceback
import uuid
import warnings
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from .stats import DEFAULT_CATEGORIES, bootstrap_ci, quantiles, rate_summary
from .validation import LFGCInputError

try:  # POSIX only; without it (Windows) concurrent runs on one out_dir are not detected.
    import fcntl
except ImportError:  # pragma: no cover - non-POSIX
    fcntl = None  # type: ignore[assignment]

__all__ = [
    "BACKENDS",
    "COLUMNS",
    "CampaignRepairWarning",
    "CampaignResult",
    "EPISODES_FILE",
    "EpisodeSpec",
    "SUMMARY_FILE",
    "load_results",
    "load_spec",
    "make_specs",
    "replay_episode",
    "run_campaign",
    "summarize",
    "write_summary",
]

EPISODES_FILE = "episodes.csv"
SUMMARY_FILE = "summary.json"
LOCK_FILE = ".campaign.lock"
#: Columns of ``episodes.csv``, in file order.
COLUMNS: tuple[str, ...] = ("episode_id", "variant", "seed", "params", "status", "error", "result")
BACKENDS: tuple[str, ...] = ("serial", "processes", "dask")
STATUS_OK = "ok"
STATUS_ERROR = "error"
#: Result keys an episode_fn may not use: they are the fixed columns of a flattened row.
RESERVED_RESULT_KEYS = frozenset({"episode_id", "variant", "seed", "status", "error"})
PARAM_PREFIX = "param."

_HEADER = (",".join(COLUMNS) + "\n").encode("ascii")
_FORBIDDEN_ID_CHARS = re.compile(r"[\r\n\x00]")
_SEED_RE = re.compile(r"-?[0-9]+")


class CampaignRepairWarning(UserWarning):
    """An incomplete last row of ``episodes.csv`` (left by a killed run) was dropped."""


# --------------------------------------------------------------------------- specs


def _json_default(obj: object) -> object:
    """Let numpy scalars / arrays pass through ``json.dumps`` as plain Python values."""
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    raise TypeError(f"object of type {type(obj).__name__} is not JSON serialisable")


def _canonical_json(obj: object) -> str:
    """Compact, key-sorted, ASCII-only, strict (no NaN/inf) JSON: one text per value."""
    return json.dumps(
        obj, sort_keys=True, separators=(",", ":"), allow_nan=False, default=_json_default
    )


def _check_label(name: str, value: object) -> str:
    if not isinstance(value, str) or not value:
        raise ValueError(f"{name} must be a non-empty str, got {value!r}")
    if _FORBIDDEN_ID_CHARS.search(value):
        raise ValueError(f"{name} must not contain newlines or NUL characters, got {value!r}")
    return value


@dataclass(frozen=True, eq=False)
class EpisodeSpec:
    """Everything needed to run (and re-run) one episode.

    Attributes
    ----------
    episode_id:
        Unique key within a campaign (``out_dir``); a row with this id means "done".
        Non-empty, without newlines.
    variant:
        Name of the controller / configuration being compared (e.g. ``"lfgc"``,
        ``"lfgc_casadi"``); :func:`summarize` groups by it.
    seed:
        Non-negative integer from which the episode derives *all* its randomness
        (``numpy.random.default_rng(spec.seed)``), so that the episode is reproducible.
    params:
        JSON-serialisable scenario parameters (traffic density, initial gaps [m], ...).
        They are normalised to their JSON form on construction (tuples become lists,
        numpy scalars become Python numbers, dicts are deep-copied), so the episode
        function sees exactly the same values in a fresh run, a worker process and a
        :func:`replay_episode`. NaN / infinity are rejected (not valid JSON).

    Equality and hashing use the canonical JSON form (:meth:`to_json`), so
    ``EpisodeSpec.from_json(s.to_json()) == s`` and specs can be used in sets.
    """

    episode_id: str
    variant: str
    seed: int
    params: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        _check_label("episode_id", self.episode_id)
        _check_label("variant", self.variant)
        seed = self.seed
        if isinstance(seed, bool | np.bool_) or not isinstance(seed, numbers.Integral):
            raise ValueError(f"seed of episode {self.episode_id!r} must be an int, got {seed!r}")
        if int(seed) < 0:
            raise ValueError(
                f"seed of episode {self.episode_id!r} must be >= 0 (numpy seeds are "
                f"non-negative), got {seed!r}"
            )
        object.__setattr__(self, "seed", int(seed))
        if not isinstance(self.params, Mapping):
            raise ValueError(
                f"params of episode {self.episode_id!r} must be a dict, "
                f"got {type(self.params).__name__}"
            )
        for key in self.params:
            if not isinstance(key, str):
                raise ValueError(
                    f"params of episode {self.episode_id!r} must have str keys, got {key!r}"
                )
        try:
            text = _canonical_json(dict(self.params))
        except (TypeError, ValueError) as exc:
            raise ValueError(
                f"params of episode {self.episode_id!r} must be JSON-serialisable "
                f"(no NaN/inf): {exc}"
            ) from None
        object.__setattr__(self, "params", json.loads(text))

    @property
    def params_json(self) -> str:
        """Canonical JSON text of :attr:`params` (as stored in ``episodes.csv``)."""
        return _canonical_json(self.params)

    def to_dict(self) -> dict:
        """Plain-dict form ``{"episode_id", "variant", "seed", "params"}``."""
        return {
            "episode_id": self.episode_id,
            "variant": self.variant,
            "seed": self.seed,
            "params": json.loads(self.params_json),
        }

    def to_json(self) -> str:
        """One-line canonical JSON text; inverse of :meth:`from_json`."""
        return _canonical_json(self.to_dict())

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> EpisodeSpec:
        """Build a spec from :meth:`to_dict` output; unknown or missing keys raise."""
        expected = {"episode_id", "variant", "seed", "params"}
        keys = set(data)
        if keys != expected:
            raise ValueError(
                f"EpisodeSpec needs exactly the keys {sorted(expected)}, got {sorted(keys)}"
            )
        return cls(data["episode_id"], data["variant"], data["seed"], data["params"])

    @classmethod
    def from_json(cls, text: str) -> EpisodeSpec:
        """Parse :meth:`to_json` output."""
        data = json.loads(text)
        if not isinstance(data, dict):
            raise ValueError(f"EpisodeSpec JSON must be an object, got {text!r}")
        return cls.from_dict(data)

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, EpisodeSpec):
            return NotImplemented
        return self.to_json() == other.to_json()

    def __hash__(self) -> int:
        return hash(self.to_json())


def make_specs(
    variants: Mapping[str, Mapping[str, Any]] | Sequence[str],
    n_per_variant: int,
    *,
    seed: int = 0,
    params: Mapping[str, Any] | None = None,
    id_format: str = "{variant}-{index:05d}",
) -> list[EpisodeSpec]:
    """Build a paired (common-random-numbers) design: episode ``i`` of every variant
    gets the same seed, so variants are compared on identical random scenarios.

    Parameters
    ----------
    variants:
        Variant names, or ``{variant: params}`` with variant-specific parameters that
        update the shared ``params``.
    n_per_variant:
        Episodes per variant.
    seed:
        Master seed; episode seeds are ``SeedSequence(seed).generate_state(n, uint64) >> 1``
        (63-bit), a prefix-stable sequence: raising ``n_per_variant`` later keeps the ids and seeds
        of the existing episodes, so the campaign can be extended by resuming it.
    params:
        Parameters shared by all episodes.
    id_format:
        ``str.format`` pattern with fields ``variant`` and ``index``.

    Returns
    -------
    list[EpisodeSpec]
        Ordered by episode index, then variant (pairs run close together in time).
    """
    if isinstance(variants, Mapping):
        per_variant = {str(k): dict(v) for k, v in variants.items()}
    else:
        if isinstance(variants, str):
            raise LFGCInputError(f"variants must be a sequence of names, got the str {variants!r}")
        per_variant = {str(v): {} for v in variants}
    if not per_variant:
        raise LFGCInputError("variants must name at least one variant")
    if isinstance(n_per_variant, bool) or not isinstance(n_per_variant, numbers.Integral):
        raise LFGCInputError(f"n_per_variant must be a non-negative int, got {n_per_variant!r}")
    if n_per_variant < 0:
        raise LFGCInputError(f"n_per_variant must be a non-negative int, got {n_per_variant!r}")
    if isinstance(seed, bool) or not isinstance(seed, numbers.Integral) or seed < 0:
        raise LFGCInputError(f"seed must be a non-negative int (numpy's SeedSequence), "
                             f"got {seed!r}")
    # 63-bit seeds: distinct in practice, and they fit int64 columns (pandas, Arrow).
    seeds = np.random.SeedSequence(seed).generate_state(int(n_per_variant), dtype=np.uint64) >> 1
    shared = dict(params or {})
    return [
        EpisodeSpec(
            id_format.format(variant=name, index=i),
            name,
            int(seeds[i]),
            {**shared, **extra},
        )
        for i in range(int(n_per_variant))
        for name, extra in per_variant.items()
    ]


# ----------------------------------------------------------------- episode execution


def _validate_result(raw: object) -> dict:
    """Check that an episode returned a flat ``{str: scalar}`` dict; numpy scalars are
    converted to Python scalars. Raises ``TypeError``/``ValueError`` naming the key."""
    if not isinstance(raw, Mapping):
        raise TypeError(f"episode_fn must return a dict, got {type(raw).__name__}")
    out: dict = {}
    for key, value in raw.items():
        if not isinstance(key, str):
            raise TypeError(f"episode_fn result keys must be str, got {key!r}")
        if key in RESERVED_RESULT_KEYS or key.startswith(PARAM_PREFIX):
            raise ValueError(
                f"episode_fn result key {key!r} is reserved (the fixed columns "
                f"{sorted(RESERVED_RESULT_KEYS)} and the {PARAM_PREFIX!r} prefix); rename it"
            )
        if isinstance(value, np.generic):
            value = value.item()
        if value is not None and not isinstance(value, bool | int | float | str):
            raise TypeError(
                f"episode_fn result {key!r} must be a scalar (str, int, float, bool or None), "
                f"got {type(value).__name__}"
            )
        out[key] = value
    return out


def _run_one(episode_fn: Callable[[EpisodeSpec], Mapping], spec: EpisodeSpec) -> tuple:
    """Run one episode and encode its outcome as ``(status, error, result_json)``.

    Runs in the worker; exceptions are turned into text here, so that exception objects
    never need to be pickled back to the parent and the campaign goes on. NaN results
    (e.g. the merge time of an episode that never merged) are kept.
    """
    try:
        result = _validate_result(episode_fn(spec))
        return (STATUS_OK, "", json.dumps(result, separators=(",", ":")))
    except (Exception, SystemExit) as exc:  # a failing episode is data, not a crash
        tb = traceback.format_exc()
        return (
            STATUS_ERROR,
            f"{type(exc).__name__}: {exc}",
            json.dumps({"traceback": tb}, separators=(",", ":")),
        )


def _iter_serial(
    to_run: Sequence[EpisodeSpec], episode_fn: Callable, **_: Any
) -> Iterator[tuple[EpisodeSpec, tuple]]:
    for spec in to_run:
        yield spec, _run_one(episode_fn, spec)


def _iter_processes(
    to_run: Sequence[EpisodeSpec],
    episode_fn: Callable,
    *,
    workers: int | None,
    mp_start_method: str | None,
    **_: Any,
) -> Iterator[tuple[EpisodeSpec, tuple]]:
    try:
        pickle.dumps(episode_fn)
    except Exception as exc:
        raise TypeError(
            "episode_fn must be picklable for backend='processes' (a function defined at "
            f"module top level, not a lambda, closure or nested function): {exc}"
        ) from None
    n_workers = min(workers or os.cpu_count() or 1, len(to_run))
    ctx = None
    if mp_start_method is not None:
        import multiprocessing

        ctx = multiprocessing.get_context(mp_start_method)
    max_in_flight = 4 * n_workers
    pending: dict = {}
    queue = iter(to_run)
    executor = ProcessPoolExecutor(max_workers=n_workers, mp_context=ctx)
    clean_exit = False
    try:

        def refill() -> None:
            while len(pending) < max_in_flight:
                spec = next(queue, None)
                if spec is None:
                    return
                pending[executor.submit(_run_one, episode_fn, spec)] = spec

        refill()
        while pending:
            finished, _ = wait(pending, return_when=FIRST_COMPLETED)
            broken: list[tuple[EpisodeSpec, BaseException]] = []
            for fut in finished:
                spec = pending.pop(fut)
                try:
                    row = fut.result()
                except BrokenProcessPool as exc:
                    broken.append((spec, exc))
                    continue
                yield spec, row
            if broken:
                unfinished = sorted(
                    [s.episode_id for s, _ in broken] + [s.episode_id for s in pending.values()]
                )
                raise RuntimeError(
                    "a worker process died abruptly (segfault, out-of-memory kill, os._exit, "
                    f"...) while running one of these unfinished episodes: {unfinished}. "
                    "Finished episodes are saved; re-run run_campaign to resume, and use "
                    "replay_episode or backend='serial' to find the culprit."
                ) from broken[0][1]
            refill()
        clean_exit = True
    finally:
        # On an error / Ctrl-C / generator close, do not wait for queued episodes.
        executor.shutdown(wait=clean_exit, cancel_futures=True)


def _iter_dask(
    to_run: Sequence[EpisodeSpec],
    episode_fn: Callable,
    *,
    workers: int | None,
    address: Any,
    **_: Any,
) -> Iterator[tuple[EpisodeSpec, tuple]]:
    try:
        from dask.distributed import Client, LocalCluster, as_completed
        from distributed import KilledWorker
    except ImportError as exc:
        raise ImportError(
            "backend='dask' needs dask.distributed: pip install 'lfgc-opt[dask]'"
        ) from exc

    own: list = []  # client / cluster objects created here, closed at the end
    pending: dict = {}
    try:
        if address is None:
            n_workers = min(workers or os.cpu_count() or 1, len(to_run))
            cluster = LocalCluster(
                n_workers=n_workers,
                threads_per_worker=1,
                processes=True,
                dashboard_address=":0",  # any free port: never clashes with another cluster
            )
            own.append(cluster)
            client = Client(cluster)
            own.append(client)
        elif isinstance(address, Client):
            client = address
        else:  # scheduler address "tcp://host:8786" or a cluster object (LocalCluster, ...)
            client = Client(address)
            own.append(client)
        n_threads = sum(client.nthreads().values()) or 1
        max_in_flight = max(4 * n_threads, _DASK_MIN_IN_FLIGHT)
        queue = iter(to_run)
        completed = as_completed()

        def submit_next() -> None:
            spec = next(queue, None)
            if spec is not None:
                key = f"lfgc-episode-{spec.episode_id}-{uuid.uuid4().hex[:8]}"
                fut = client.submit(_run_one, episode_fn, spec, key=key, pure=False)
                pending[fut] = spec
                completed.add(fut)

        for _ in range(max_in_flight):
            submit_next()
        for fut in completed:
            spec = pending.pop(fut)
            try:
                row = fut.result()
            except KilledWorker as exc:
                # The scheduler gave up on this task after repeated worker deaths: record
                # it against this episode (re-run it with retry_errors=True).
                row = (
                    STATUS_ERROR,
                    f"dask.KilledWorker: {exc}",
                    json.dumps({"traceback": traceback.format_exc()}, separators=(",", ":")),
                )
            except Exception as exc:  # _run_one catches episode errors: this is dask itself
                raise RuntimeError(
                    f"dask could not run episode {spec.episode_id!r} ({type(exc).__name__}: "
                    f"{exc}); finished episodes are saved, re-run run_campaign to resume"
                ) from exc
            fut.release()
            yield spec, row
            submit_next()
        if pending:  # pragma: no cover - as_completed drained, nothing may be left
            raise RuntimeError(f"dask lost {len(pending)} episode futures")
    finally:
        for fut in list(pending):
            fut.cancel()
        for obj in reversed(own):
            obj.close()


#: Lower bound on the number of episodes submitted to dask ahead of completion (the
#: window keeps memory and cancellation cost bounded for very large campaigns).
_DASK_MIN_IN_FLIGHT = 64

_BACKEND_ITERS = {"serial": _iter_serial, "processes": _iter_processes, "dask": _iter_dask}


# ------------------------------------------------------------------------ file format


def _escape(text: str) -> str:
    """Make ``text`` single-line and reversible: ``\\`` ``\\n`` ``\\r`` NUL -> escapes."""
    return text.replace("\\", "\\\\").replace("\n", "\\n").replace("\r", "\\r").replace("\0", "\\0")


_UNESCAPES = {"\\": "\\", "n": "\n", "r": "\r", "0": "\0"}


def _unescape(text: str) -> str:
    return re.sub(r"\\([\\nr0])", lambda m: _UNESCAPES[m.group(1)], text)


def _encode_row(spec: EpisodeSpec, status: str, error: str, result_json: str) -> bytes:
    buf = io.StringIO()
    csv.writer(buf, lineterminator="\n").writerow(
        [
            spec.episode_id,
            spec.variant,
            str(spec.seed),
            spec.params_json,
            status,
            _escape(error),
            result_json,
        ]
    )
    line = buf.getvalue()
    if line.count("\n") != 1 or "\r" in line:  # pragma: no cover - guarded by escaping
        raise AssertionError(f"episode row is not a single line: {line!r}")
    return line.encode("utf-8")


@dataclass(frozen=True)
class _Row:
    spec: EpisodeSpec
    status: str
    error: str
    result: dict
    line_no: int  # 1-based physical line in episodes.csv (header = 1)
    raw: bytes  # the line without its newline, for verbatim rewrites


class _BadLine(ValueError):
    pass


def _parse_line(raw: bytes, line_no: int) -> _Row:
    try:
        text = raw.decode("utf-8")
        fields = next(csv.reader([text], strict=True))
    except (UnicodeDecodeError, csv.Error, StopIteration) as exc:
        raise _BadLine(f"not a CSV record ({exc or 'empty line'})") from None
    if len(fields) != len(COLUMNS):
        raise _BadLine(f"{len(fields)} fields instead of {len(COLUMNS)}")
    episode_id, variant, seed_s, params_s, status, error_s, result_s = fields
    if not _SEED_RE.fullmatch(seed_s):
        raise _BadLine(f"seed {seed_s!r} is not an integer")
    if status not in (STATUS_OK, STATUS_ERROR):
        raise _BadLine(f"status {status!r} is neither {STATUS_OK!r} nor {STATUS_ERROR!r}")
    try:
        params = json.loads(params_s)
        result = json.loads(result_s)
    except json.JSONDecodeError as exc:
        raise _BadLine(f"invalid JSON ({exc})") from None
    if not isinstance(result, dict):
        raise _BadLine("result is not a JSON object")
    try:
        spec = EpisodeSpec(episode_id, variant, int(seed_s), params)
    except ValueError as exc:
        raise _BadLine(str(exc)) from None
    return _Row(spec, status, _unescape(error_s), result, line_no, raw)


@dataclass
class _Scan:
    rows: list[_Row]
    valid_bytes: int  # length of the valid prefix of the file (0: header missing/torn)
    torn_tail: bytes  # bytes after the valid prefix (b"" if none)


def _scan(path: Path) -> _Scan:
    """Parse ``episodes.csv``; tolerate (report) a torn last line, reject other damage."""
    data = path.read_bytes()
    if not data:
        return _Scan([], 0, b"")
    lines = data.split(b"\n")
    partial = lines.pop()  # text after the last newline; b"" if the file ends cleanly
    header = _HEADER.rstrip(b"\n")
    if not lines:  # not even one complete line
        if header.startswith(partial):  # killed while writing the header
            return _Scan([], 0, partial)
        raise ValueError(
            f"{path} is not a campaign episodes file (expected the header {header!r}); "
            "use another out_dir"
        )
    if lines[0] != header:
        raise ValueError(
            f"{path} is not a campaign episodes file: header {lines[0][:200]!r}, expected "
            f"{header!r}; use another out_dir"
        )
    rows: list[_Row] = []
    offset = len(lines[0]) + 1
    seen: dict[str, int] = {}
    last_index = len(lines) - 1
    for index in range(1, len(lines)):
        raw = lines[index]
        line_no = index + 1
        try:
            row = _parse_line(raw, line_no)
        except _BadLine as exc:
            if index == last_index and not partial:
                # Complete-looking but unparsable last line (e.g. a blank line, or
                # zero bytes after a power loss): same as a torn write.
                return _Scan(rows, offset, raw + b"\n")
            raise ValueError(
                f"{path}: line {line_no} is damaged ({exc}); only the last line can be "
                "incomplete after a killed run, so the file was modified or corrupted. "
                "Fix or delete that line, then re-run."
            ) from None
        eid = row.spec.episode_id
        if eid in seen:
            raise ValueError(
                f"{path}: episode_id {eid!r} appears twice (lines {seen[eid]} and {line_no}); "
                "remove one of the rows"
            )
        seen[eid] = line_no
        rows.append(row)
        offset += len(raw) + 1
    return _Scan(rows, offset, partial)


def _fsync_dir(directory: Path) -> None:
    try:
        fd = os.open(directory, os.O_RDONLY)
    except OSError:  # pragma: no cover - e.g. Windows
        return
    try:
        os.fsync(fd)
    except OSError:  # pragma: no cover - some filesystems refuse directory fsync
        pass
    finally:
        os.close(fd)


def _atomic_write_bytes(path: Path, data: bytes) -> None:
    """Write ``data`` to a temp file next to ``path``, fsync it, then ``os.replace``.

    Readers see either the old or the new file, never a partial one.
    """
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise
    _fsync_dir(path.parent)


def _read_rows(out_dir: str | os.PathLike) -> list[_Row]:
    path = Path(out_dir) / EPISODES_FILE
    if not path.is_file():
        raise FileNotFoundError(
            f"no {EPISODES_FILE} in {Path(out_dir)}: run_campaign has not written there yet"
        )
    return _scan(path).rows  # read-only: a torn tail (e.g. a run in progress) is ignored


class _CampaignLock:
    """Exclusive POSIX record lock on ``out_dir/.campaign.lock``.

    Record locks (``lockf``) belong to the process, are not inherited by forked worker
    processes and vanish when the process dies, so a killed campaign never leaves a
    stale lock behind.
    """

    def __init__(self, out_dir: Path) -> None:
        self.path = out_dir / LOCK_FILE
        self.fd: int | None = None

    def __enter__(self) -> _CampaignLock:
        self.fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        if fcntl is not None:
            try:
                fcntl.lockf(self.fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError:
                os.close(self.fd)
                self.fd = None
                raise RuntimeError(
                    f"another run_campaign process is writing to {self.path.parent} "
                    f"(lock {self.path} is held); wait for it or stop it first"
                ) from None
            os.ftruncate(self.fd, 0)
            os.write(self.fd, f"{os.getpid()}\n".encode())
        return self

    def __exit__(self, *exc: object) -> None:
        if self.fd is not None:
            if fcntl is not None:
                fcntl.lockf(self.fd, fcntl.LOCK_UN)
            os.close(self.fd)
            self.fd = None


class _RowWriter:
    """Append-only writer: one ``write`` + ``fsync`` per row."""

    def __init__(self, path: Path) -> None:
        self.fd = os.open(path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)

    def write(self, data: bytes) -> None:
        view = memoryview(data)
        while view:
            view = view[os.write(self.fd, view) :]
        os.fsync(self.fd)

    def close(self) -> None:
        os.close(self.fd)


def _prepare_file(path: Path) -> tuple[list[_Row], bool]:
    """Create ``episodes.csv`` or repair its torn tail; return (rows, repaired)."""
    if not path.exists():
        _atomic_write_bytes(path, _HEADER)
        return [], False
    scan = _scan(path)
    repaired = False
    if scan.torn_tail:
        preview = scan.torn_tail[:120]
        warnings.warn(
            f"{path}: dropped an incomplete last line ({len(scan.torn_tail)} bytes, starting "
            f"{preview!r}), probably left by a run killed mid-write; that episode is re-run",
            CampaignRepairWarning,
            stacklevel=3,
        )
        with open(path, "r+b") as fh:
            fh.truncate(scan.valid_bytes)
            fh.flush()
            os.fsync(fh.fileno())
        repaired = True
    if scan.valid_bytes == 0:  # empty file or torn header
        _atomic_write_bytes(path, _HEADER)
    return scan.rows, repaired


def _spec_diff(stored: EpisodeSpec, given: EpisodeSpec) -> str:
    diffs = []
    if stored.variant != given.variant:
        diffs.append(f"variant: stored {stored.variant!r}, given {given.variant!r}")
    if stored.seed != given.seed:
        diffs.append(f"seed: stored {stored.seed}, given {given.seed}")
    if stored.params_json != given.params_json:
        diffs.append(f"params: stored {stored.params_json}, given {given.params_json}")
    return "; ".join(diffs)


# ---------------------------------------------------------------------------- runner


@dataclass(frozen=True)
class CampaignResult:
    """What one :func:`run_campaign` call did.

    Attributes
    ----------
    out_dir, episodes_path, summary_path:
        Campaign directory, its ``episodes.csv`` and ``summary.json`` (``None`` if the
        summary was not written).
    total:
        Number of specs passed in.
    done:
        Episodes run by this call (successful or not).
    skipped:
        Specs whose id already had a row in ``episodes.csv`` (finished earlier).
    errors:
        Episodes of this call that raised (``status == "error"``); a subset of ``done``.
    retried:
        Earlier error rows removed and re-run because of ``retry_errors=True``.
    repaired:
        Whether a torn last line left by a killed run was dropped.
    elapsed_s:
        Wall-clock duration of the call [s].
    """

    out_dir: Path
    episodes_path: Path
    summary_path: Path | None
    total: int
    done: int
    skipped: int
    errors: int
    retried: int
    repaired: bool
    elapsed_s: float

    @property
    def ok(self) -> int:
        """Episodes of this call that finished without raising."""
        return self.done - self.errors


def _stderr_is_tty() -> bool:
    try:
        return sys.stderr.isatty()
    except (AttributeError, ValueError):
        return False


def run_campaign(
    specs: Iterable[EpisodeSpec],
    episode_fn: Callable[[EpisodeSpec], Mapping[str, Any]],
    out_dir: str | os.PathLike,
    *,
    backend: str = "processes",
    workers: int | None = None,
    address: Any = None,
    progress: bool = True,
    retry_errors: bool = False,
    summary: bool = True,
    mp_start_method: str | None = None,
) -> CampaignResult:
    """Run ``episode_fn`` for every spec not yet recorded in ``out_dir``; resumable.

    Parameters
    ----------
    specs:
        Episodes to run; ids must be unique. Specs whose id already has a row in
        ``out_dir/episodes.csv`` are skipped (after checking that the stored variant,
        seed and params are the same), so calling again after a crash, or with more
        specs, only runs what is missing.
    episode_fn:
        ``episode_fn(spec) -> dict`` returning a flat dict of scalars (str, int, float,
        bool, None; numpy scalars are converted), e.g. ``{"outcome": "success",
        "merge_time": 4.2, "step_time_median": 0.004}``. :func:`summarize` expects an
        ``"outcome"`` key. Keys must not be one of the fixed columns (episode_id, variant,
        seed, status, error) or start with ``"param."``. If it raises (or returns
        something invalid) the episode is recorded with ``status="error"``, the exception
        text and traceback, and the campaign goes on. For ``"processes"`` it must be
        picklable (a module-level function); for ``"dask"`` it must be importable or
        cloudpickle-able on the workers.
    out_dir:
        Campaign directory (created if needed).
    backend:
        ``"serial"`` (in this process, easiest to debug), ``"processes"`` (a
        ``ProcessPoolExecutor`` on this machine) or ``"dask"`` (``dask.distributed``).
        The rows are the same for every backend; only their order in the file differs.
    workers:
        Worker processes for ``"processes"`` and for the local dask cluster; default
        ``os.cpu_count()`` (never more than the number of episodes to run).
    address:
        ``"dask"`` only: a scheduler address (``"tcp://host:8786"``), a cluster object
        (e.g. ``LocalCluster(...)``) or an existing ``Client``. ``None`` starts a
        ``LocalCluster`` with ``workers`` single-threaded worker processes for this call.
        Clients/clusters passed in are not closed. (A ``processes=False`` cluster runs
        episodes in threads of this process, so ``episode_fn`` must be thread-safe.)
    progress:
        Show a tqdm progress bar on stderr (only if stderr is a terminal).
    retry_errors:
        Re-run episodes of ``specs`` whose stored row has ``status == "error"`` (their
        old rows are removed first, atomically). Default: keep them, since a seeded
        episode that raised will normally raise again; use :func:`replay_episode`.
    summary:
        Write ``out_dir/summary.json`` (:func:`write_summary`) at the end.
    mp_start_method:
        ``"processes"`` only: multiprocessing start method (``"fork"``, ``"spawn"``,
        ``"forkserver"``); ``None`` uses the platform default.

    Returns
    -------
    CampaignResult
        Counts of this call and the paths of the files.

    Raises
    ------
    ValueError
        Duplicate ids in ``specs``; ``out_dir`` already holds a row for an id with a
        different variant/seed/params (the message names the id); unknown backend;
        a damaged ``episodes.csv`` (other than a torn last line).
    RuntimeError
        Another process is running a campaign in ``out_dir``, or a worker process died
        abruptly (finished rows are kept; call again to resume).
    """
    t0 = time.perf_counter()
    if backend not in _BACKEND_ITERS:
        raise LFGCInputError(f"backend must be one of {BACKENDS}, got {backend!r}")
    if workers is not None and (
        isinstance(workers, bool) or not isinstance(workers, numbers.Integral) or workers < 1
    ):
        raise LFGCInputError(f"workers must be a positive int or None, got {workers!r}")
    if not callable(episode_fn):
        raise TypeError(f"episode_fn must be callable, got {type(episode_fn).__name__}")
    spec_list = list(specs)
    first_index: dict[str, int] = {}
    for i, spec in enumerate(spec_list):
        if not isinstance(spec, EpisodeSpec):
            raise TypeError(f"specs[{i}] must be an EpisodeSpec, got {type(spec).__name__}")
        if spec.episode_id in first_index:
            raise ValueError(
                f"episode_id {spec.episode_id!r} is used by specs[{first_index[spec.episode_id]}] "
                f"and specs[{i}]; ids must be unique"
            )
        first_index[spec.episode_id] = i

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    path = out / EPISODES_FILE
    with _CampaignLock(out):
        rows, repaired = _prepare_file(path)
        stored = {row.spec.episode_id: row for row in rows}
        for spec in spec_list:
            row = stored.get(spec.episode_id)
            if row is not None and row.spec != spec:
                raise ValueError(
                    f"{path} already holds episode_id {spec.episode_id!r} with a different "
                    f"spec ({_spec_diff(row.spec, spec)}); use a new out_dir or a new id"
                )
        retried = 0
        if retry_errors:
            retry_ids = {
                s.episode_id
                for s in spec_list
                if s.episode_id in stored and stored[s.episode_id].status == STATUS_ERROR
            }
            if retry_ids:
                kept = [r.raw + b"\n" for r in rows if r.spec.episode_id not in retry_ids]
                _atomic_write_bytes(path, _HEADER + b"".join(kept))
                for eid in retry_ids:
                    del stored[eid]
                retried = len(retry_ids)
        to_run = [s for s in spec_list if s.episode_id not in stored]
        skipped = len(spec_list) - len(to_run)

        done = errors = 0
        if to_run:
            writer = _RowWriter(path)
            bar = tqdm(
                total=len(to_run),
                desc=f"campaign {out.name}",
                unit="ep",
                disable=not (progress and _stderr_is_tty()),
            )
            results = None
            try:
                results = _BACKEND_ITERS[backend](
                    to_run,
                    episode_fn,
                    workers=workers,
                    address=address,
                    mp_start_method=mp_start_method,
                )
                for spec, (status, error, result_json) in results:
                    writer.write(_encode_row(spec, status, error, result_json))
                    done += 1
                    errors += status == STATUS_ERROR
                    bar.update(1)
                    if errors:
                        bar.set_postfix(errors=errors, refresh=False)
            finally:
                if results is not None:
                    results.close()  # stop workers now, also on errors / Ctrl-C
                bar.close()
                writer.close()

        summary_path = write_summary(out) if summary else None
    return CampaignResult(
        out_dir=out,
        episodes_path=path,
        summary_path=summary_path,
        total=len(spec_list),
        done=done,
        skipped=skipped,
        errors=errors,
        retried=retried,
        repaired=repaired,
        elapsed_s=time.perf_counter() - t0,
    )


# -------------------------------------------------------------------------- reading


def load_results(out_dir: str | os.PathLike, *, include_params: bool = True) -> list[dict]:
    """All recorded episodes as flat dicts, in file (= completion) order.

    Each dict has ``episode_id``, ``variant``, ``seed``, ``status`` (``"ok"``/``"error"``),
    ``error`` (``None`` for successful episodes), the params as ``"param.<name>"`` keys
    (unless ``include_params=False``) and the keys of the episode's result dict (for
    failed episodes: ``traceback``). Sort by ``episode_id`` if you need a stable order;
    ``pandas.DataFrame(load_results(d))`` gives a table. An incomplete last line (a run in
    progress or killed) is ignored, not repaired.
    """
    out = []
    for row in _read_rows(out_dir):
        flat: dict = {
            "episode_id": row.spec.episode_id,
            "variant": row.spec.variant,
            "seed": row.spec.seed,
            "status": row.status,
            "error": row.error if row.status == STATUS_ERROR else None,
        }
        if include_params:
            flat.update({PARAM_PREFIX + k: v for k, v in row.spec.params.items()})
        flat.update(row.result)
        out.append(flat)
    return out


def load_spec(out_dir: str | os.PathLike, episode_id: str) -> EpisodeSpec:
    """The :class:`EpisodeSpec` recorded for ``episode_id`` in ``out_dir``.

    Raises ``KeyError`` naming the id if it has no row.
    """
    rows = _read_rows(out_dir)
    for row in rows:
        if row.spec.episode_id == episode_id:
            return row.spec
    raise KeyError(
        f"episode_id {episode_id!r} has no row in {Path(out_dir) / EPISODES_FILE} "
        f"({len(rows)} rows)"
    )


def replay_episode(
    out_dir: str | os.PathLike,
    episode_id: str,
    episode_fn: Callable[[EpisodeSpec], Mapping[str, Any]],
) -> Mapping[str, Any]:
    """Re-run one recorded episode in this process, e.g. to debug a failure.

    Rebuilds the spec (variant, seed, params) from ``episodes.csv`` and calls
    ``episode_fn(spec)`` directly: exceptions propagate (use ``pdb``/breakpoints), nothing
    is written to ``out_dir``. Returns whatever ``episode_fn`` returns.
    """
    return episode_fn(load_spec(out_dir, episode_id))


def _is_number(value: object) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool)


def _quantile_key(q: float) -> str:
    return f"p{q * 100:g}"


def summarize(
    out_dir: str | os.PathLike,
    *,
    outcome_key: str = "outcome",
    categories: Sequence[str] = DEFAULT_CATEGORIES,
    qs: Sequence[float] = (0.5, 0.9),
    metrics: Sequence[str] | None = None,
    n_boot: int = 2000,
) -> dict:
    """Per-variant outcome rates and metric distributions of a campaign.

    Only ``status == "ok"`` rows enter the rates and metrics; failed episodes are counted
    (``n_error``, ``error_ids``) but are not outcomes. Rows are processed sorted by
    ``episode_id`` so the summary does not depend on the backend / completion order.

    Parameters
    ----------
    outcome_key:
        Result key holding the outcome label.
    categories:
        Outcome categories always reported (see :func:`lfgc_opt.stats.rate_summary`).
    qs:
        Quantile levels reported for each metric, as keys ``"p50"``, ``"p90"``, ...
    metrics:
        Result keys to summarise; default: every key whose values are numbers (bools and
        strings excluded) in the successful rows, in first-seen order.
    n_boot:
        Bootstrap resamples for the median interval (seed 0, reproducible).

    Returns
    -------
    dict
        ``{"n_episodes", "n_ok", "n_error", "variants": {variant: {"n_episodes", "n_ok",
        "n_error", "n_missing_outcome", "error_ids", "outcomes": rate_summary(...),
        "metrics": {name: {"n", "mean", "p50", "p90", "median_ci_low",
        "median_ci_high"}}}}}``. Metric values are in the unit the episode reported
        (e.g. seconds); ``n`` counts non-NaN values; NaN where no value exists.
    """
    rows = sorted(_read_rows(out_dir), key=lambda r: r.spec.episode_id)
    by_variant: dict[str, list[_Row]] = {}
    for row in rows:
        by_variant.setdefault(row.spec.variant, []).append(row)

    variants: dict[str, dict] = {}
    for name in sorted(by_variant):
        vrows = by_variant[name]
        ok = [r for r in vrows if r.status == STATUS_OK]
        labels = [r.result[outcome_key] for r in ok if isinstance(r.result.get(outcome_key), str)]
        if metrics is None:
            names: list[str] = []
            for r in ok:
                for key in r.result:
                    if key != outcome_key and key not in names:
                        names.append(key)
            names = [
                key
                for key in names
                if any(_is_number(r.result.get(key)) for r in ok)
                and all(r.result.get(key) is None or _is_number(r.result.get(key)) for r in ok)
            ]
        else:
            names = list(metrics)
        metric_summary = {}
        for key in names:
            vals = np.array(
                [r.result[key] if _is_number(r.result.get(key)) else math.nan for r in ok],
                dtype=float,
            )
            finite = vals[~np.isnan(vals)]
            entry: dict = {"n": int(finite.size)}
            entry["mean"] = float(finite.mean()) if finite.size else math.nan
            entry.update({_quantile_key(q): v for q, v in quantiles(finite, qs).items()})
            low, high = bootstrap_ci(finite, np.median, n_boot=n_boot, seed=0)
            entry["median_ci_low"], entry["median_ci_high"] = low, high
            metric_summary[key] = entry
        variants[name] = {
            "n_episodes": len(vrows),
            "n_ok": len(ok),
            "n_error": len(vrows) - len(ok),
            "n_missing_outcome": len(ok) - len(labels),
            "error_ids": [r.spec.episode_id for r in vrows if r.status == STATUS_ERROR],
            "outcomes": rate_summary(labels, categories),
            "metrics": metric_summary,
        }
    n_ok = sum(v["n_ok"] for v in variants.values())
    return {
        "n_episodes": len(rows),
        "n_ok": n_ok,
        "n_error": len(rows) - n_ok,
        "variants": variants,
    }


def _json_safe(obj: object) -> object:
    """Replace NaN/inf by None (JSON ``null``) so the output is strict JSON."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, Mapping):
        return {str(k): _json_safe(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_json_safe(v) for v in obj]
    return obj


def write_summary(out_dir: str | os.PathLike, **summarize_kwargs: Any) -> Path:
    """Write :func:`summarize` output to ``out_dir/summary.json`` atomically.

    The JSON goes to a temporary file in ``out_dir`` that is fsync-ed and then
    ``os.replace``-d over ``summary.json``, so readers never see a half-written file.
    NaN values are written as ``null``. Returns the path.
    """
    path = Path(out_dir) / SUMMARY_FILE
    data = _json_safe(summarize(out_dir, **summarize_kwargs))
    text = json.dumps(data, indent=2, allow_nan=False) + "\n"
    _atomic_write_bytes(path, text.encode("utf-8"))
    return path


# ------------------------------------------------------------------ test / demo episode


def _toy_episode(spec: EpisodeSpec) -> dict:
    """Deterministic stand-in for a simulator episode (tests, demos, benchmarks).

    Draws everything from ``numpy.random.default_rng(spec.seed)``. Recognised params:
    ``sleep_s`` (wall-clock sleep [s] emulating work), ``fail`` (raise ``RuntimeError``),
    ``p_collision`` (default 0.05) and ``p_fail`` (fail_to_merge probability, default 0.15).
    Returns ``outcome``, ``merge_time`` [s] (NaN unless the merge succeeded),
    ``step_time_median`` [s] and ``min_gap`` [m].
    """
    p = spec.params
    if p.get("sleep_s"):
        time.sleep(float(p["sleep_s"]))
    if p.get("fail"):
        raise RuntimeError(f"toy failure in episode {spec.episode_id} (seed={spec.seed})")
    rng = np.random.default_rng(spec.seed)
    u = rng.random()
    p_col = float(p.get("p_collision", 0.05))
    p_fail = float(p.get("p_fail", 0.15))
    if u < p_col:
        outcome = "collision"
    elif u < p_col + p_fail:
        outcome = "fail_to_merge"
    else:
        outcome = "success"
    merge_time = float(rng.uniform(2.0, 8.0))
    return {
        "outcome": outcome,
        "merge_time": merge_time if outcome == "success" else math.nan,
        "step_time_median": float(rng.lognormal(math.log(0.004), 0.2)),
        "min_gap": float(rng.uniform(0.5, 20.0)),
    }
