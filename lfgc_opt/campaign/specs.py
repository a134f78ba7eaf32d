"""Episode specs of a campaign: :class:`EpisodeSpec` (id, variant, seed, JSON params),
:func:`make_specs`, and the constants of the on-disk layout (see :mod:`lfgc_opt.campaign`)."""

from __future__ import annotations

import json
import numbers
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ..validation import LFGCInputError

try:  # POSIX only; without it (Windows) concurrent runs on one out_dir are not detected.
    import fcntl
except ImportError:  # pragma: no cover - non-POSIX
    fcntl = None  # type: ignore[assignment]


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
