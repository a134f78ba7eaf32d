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

Modules
-------
:mod:`~lfgc_opt.campaign.specs` (specs and the layout's constants),
:mod:`~lfgc_opt.campaign.backends` (serial / processes / dask),
:mod:`~lfgc_opt.campaign.store` (the CSV store, its lock and repair, reading),
:mod:`~lfgc_opt.campaign.runner` (:func:`run_campaign`, :func:`replay_episode`),
:mod:`~lfgc_opt.campaign.summary` (rates and quantiles). The simulator's episode for a
campaign is :mod:`lfgc_opt.experiments.campaign_episode`.
"""

from __future__ import annotations

from .runner import CampaignResult, replay_episode, run_campaign
from .specs import (
    BACKENDS,
    COLUMNS,
    EPISODES_FILE,
    SUMMARY_FILE,
    CampaignRepairWarning,
    EpisodeSpec,
    make_specs,
)
from .store import load_results, load_spec
from .summary import summarize, write_summary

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
