"""The crash-safe, resumable campaign runner :func:`run_campaign` and
:func:`replay_episode` (see :mod:`lfgc_opt.campaign`)."""

from __future__ import annotations

import numbers
import os
import sys
import time
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from tqdm import tqdm

from ..validation import LFGCInputError
from .backends import _BACKEND_ITERS
from .specs import _HEADER, BACKENDS, EPISODES_FILE, STATUS_ERROR, EpisodeSpec
from .store import (
    _atomic_write_bytes,
    _CampaignLock,
    _encode_row,
    _prepare_file,
    _RowWriter,
    _spec_diff,
    load_spec,
)
from .summary import write_summary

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
