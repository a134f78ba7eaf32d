"""The campaign store: ``episodes.csv`` (one escaped line per episode, fsync-ed), its
lock, crash repair and reading (:func:`load_results`, :func:`load_spec`); the format
is described in :mod:`lfgc_opt.campaign`."""

from __future__ import annotations

import csv
import io
import json
import os
import re
import tempfile
import warnings
from dataclasses import dataclass
from pathlib import Path

try:  # POSIX only; without it (Windows) concurrent runs on one out_dir are not detected.
    import fcntl
except ImportError:  # pragma: no cover - non-POSIX
    fcntl = None  # type: ignore[assignment]
from .specs import (
    _HEADER,
    _SEED_RE,
    COLUMNS,
    EPISODES_FILE,
    LOCK_FILE,
    PARAM_PREFIX,
    STATUS_ERROR,
    STATUS_OK,
    CampaignRepairWarning,
    EpisodeSpec,
)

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
