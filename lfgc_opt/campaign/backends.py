"""Execution backends of a campaign: serial, a process pool (crash-tolerant), dask.

Each yields ``(spec, status, error, result_json)`` as episodes finish; the runner
(:mod:`lfgc_opt.campaign.runner`) writes them."""

from __future__ import annotations

import json
import os
import pickle
import traceback
import uuid
from collections.abc import Callable, Iterator, Mapping, Sequence
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from typing import Any

import numpy as np

try:  # POSIX only; without it (Windows) concurrent runs on one out_dir are not detected.
    import fcntl
except ImportError:  # pragma: no cover - non-POSIX
    fcntl = None  # type: ignore[assignment]
from .specs import PARAM_PREFIX, RESERVED_RESULT_KEYS, STATUS_ERROR, STATUS_OK, EpisodeSpec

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
