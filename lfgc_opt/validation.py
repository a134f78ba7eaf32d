"""Input checks shared by every module: each error names the field and the value."""

from __future__ import annotations

import argparse
import math
import os
import sys
from collections.abc import Callable, Iterable
from pathlib import Path

import numpy as np


class LFGCInputError(ValueError):
    """Raised for bad user input (configuration, states, scenarios)."""


def require_finite(name: str, value) -> np.ndarray:
    """Return ``value`` as a float array; raise if any entry is NaN or infinite."""
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError) as exc:
        raise LFGCInputError(f"{name} must be numeric, got {fmt(value)} ({exc})") from None
    if not np.all(np.isfinite(arr)):
        bad = arr[~np.isfinite(arr)].ravel()[0]
        raise LFGCInputError(f"{name} must be finite, got {fmt(bad)} in {np.array2string(arr)}")
    return arr


def require_positive(name: str, value: float) -> float:
    if not is_number(value) or not math.isfinite(value):
        raise LFGCInputError(f"{name} must be a finite number, got {fmt(value)}")
    if value <= 0:
        raise LFGCInputError(f"{name} must be > 0, got {fmt(value)}")
    return float(value)


def require_nonnegative(name: str, value: float) -> float:
    if not is_number(value) or not math.isfinite(value):
        raise LFGCInputError(f"{name} must be a finite number, got {fmt(value)}")
    if value < 0:
        raise LFGCInputError(f"{name} must be >= 0, got {fmt(value)}")
    return float(value)


def require_in_range(name: str, value: float, low: float, high: float) -> float:
    if not is_number(value) or not math.isfinite(value):
        raise LFGCInputError(f"{name} must be a finite number, got {fmt(value)}")
    if not low <= value <= high:
        raise LFGCInputError(f"{name} must lie in [{low}, {high}], got {fmt(value)}")
    return float(value)


def require_choice(name: str, value: str, choices: Iterable[str]) -> str:
    choices = tuple(choices)
    if value not in choices:
        raise LFGCInputError(f"unknown {name} {fmt(value)}; expected one of {', '.join(choices)}")
    return value


# ----------------------------------------------------------------- more field checks
def fmt(value) -> str:
    """``repr`` of a user value with numpy scalars shown as plain numbers (``5.5``, not
    ``np.float64(5.5)``) and arrays as nested lists (short ones in full)."""
    if isinstance(value, np.generic):
        value = value.item()
    elif isinstance(value, np.ndarray):
        if value.size > 12:
            return f"array of shape {value.shape}"
        value = value.tolist()
    elif isinstance(value, (list, tuple)) and len(value) <= 12:
        inner = ", ".join(fmt(v) for v in value)
        return f"({inner}{',' if len(value) == 1 else ''})" if isinstance(value, tuple) \
            else f"[{inner}]"
    return repr(value)


def is_number(value) -> bool:
    """A real number (int / float / numpy scalar), not a bool or a string."""
    return (isinstance(value, (int, float, np.integer, np.floating))
            and not isinstance(value, (bool, np.bool_)))


def require_number(name: str, value) -> float:
    """A finite real number (bools and strings are refused, not coerced)."""
    if not is_number(value) or not math.isfinite(value):
        raise LFGCInputError(f"{name} must be a finite number, got {fmt(value)}")
    return float(value)


def require_int(name: str, value, low: int | None = None, high: int | None = None) -> int:
    """An integer (int or numpy integer; not a bool, not a float) in [low, high]."""
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, np.integer)):
        raise LFGCInputError(f"{name} must be an integer, got {fmt(value)}")
    if (low is not None and value < low) or (high is not None and value > high):
        lo = "-inf" if low is None else low
        hi = "inf" if high is None else high
        raise LFGCInputError(f"{name} must be an integer in [{lo}, {hi}], got {fmt(value)}")
    return int(value)


def require_bool(name: str, value) -> bool:
    """A real bool (the string 'no' is truthy, so it is refused rather than read as True)."""
    if not isinstance(value, (bool, np.bool_)):
        raise LFGCInputError(f"{name} must be True or False, got {fmt(value)}")
    return bool(value)


def require_pair(name: str, value, what: str = "a pair (min, max)") -> tuple[float, float]:
    """A 2-tuple of finite numbers."""
    if isinstance(value, (str, bytes)) or not hasattr(value, "__len__") or len(value) != 2:
        raise LFGCInputError(f"{name} must be {what}, got {fmt(value)}")
    return (require_number(f"{name}[0]", value[0]), require_number(f"{name}[1]", value[1]))


def require_array(name: str, value, shape: tuple, what: str = "") -> np.ndarray:
    """``value`` as a finite float array of ``shape`` (``None`` entries: any size). Never
    reshaped: a (3, m) array given for (m, 3) is an error, not a silent reinterpretation.
    An empty input (``[]``, ``()``, any shape with 0 entries) is the empty ``(0, ...)``."""
    if value is None or isinstance(value, (str, bytes)):
        raise LFGCInputError(f"{name} must be an array of shape {_shape_str(shape)}{what}, "
                             f"got {fmt(value)}")
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError) as exc:
        raise LFGCInputError(f"{name} must be a numeric array of shape {_shape_str(shape)}"
                             f"{what}, got {fmt(value)} ({exc})") from None
    if arr.size == 0 and shape[0] is None:
        return np.zeros((0, *shape[1:]))
    if arr.ndim != len(shape) or any(s is not None and s != n for s, n in zip(shape, arr.shape)):
        raise LFGCInputError(f"{name} must have shape {_shape_str(shape)}{what}, got shape "
                             f"{arr.shape}: {fmt(arr)}")
    if not np.isfinite(arr).all():
        bad = arr[~np.isfinite(arr)].ravel()[0]
        raise LFGCInputError(f"{name} must be finite, got {fmt(bad)} in {np.array2string(arr)}")
    return arr


def _shape_str(shape) -> str:
    names = iter("mnkpq")
    return "(" + ", ".join(next(names) if s is None else str(s) for s in shape) + \
        ("," if len(shape) == 1 else "") + ")"


def require_sorted_unique(name: str, values) -> tuple:
    """Strictly increasing values (no duplicates)."""
    vals = tuple(values)
    for i in range(1, len(vals)):
        if not vals[i] > vals[i - 1]:
            raise LFGCInputError(f"{name} must be strictly increasing (sorted, no duplicates), "
                                 f"got {fmt(vals)}")
    return vals


def check_memory(name: str, n_bytes: float, limit: float = 2e9) -> None:
    """Refuse a configuration whose arrays would need more than ``limit`` bytes."""
    if n_bytes > limit:
        raise LFGCInputError(f"{name} would need about {n_bytes / 1e9:.3g} GB of memory per "
                             f"control step (limit {limit / 1e9:g} GB)")


# ------------------------------------------------------------------- command lines
DEBUG_ENV = "LFGC_DEBUG"


class CLIError(LFGCInputError):
    """A bad command-line argument found after parsing (exit status 2)."""


class ArgumentParser(argparse.ArgumentParser):
    """``argparse.ArgumentParser`` whose usage errors are one line ``error: ...`` on
    stderr (exit status 2), the convention of every lfgc-opt entry point."""

    def error(self, message):  # noqa: D102 - argparse API
        self.exit(2, f"error: {message} (see {self.prog} --help)\n")


def debug_requested(argv) -> bool:
    return "--debug" in argv or os.environ.get(DEBUG_ENV, "") not in ("", "0")


def run_cli(main: Callable[[list], int], argv=None) -> int:
    """Run an entry point ``main(argv) -> exit status`` with the error convention:

    - a bad input (:class:`LFGCInputError`, an unreadable / unwritable path) prints one
      line ``error: ...`` on stderr and returns 2;
    - any other exception prints one line ``error: internal error ...`` and returns 1;
    - ``--debug`` anywhere in ``argv`` (it is removed before ``main`` sees it) or the
      environment variable ``LFGC_DEBUG=1`` lets the exception propagate (traceback).
    """
    argv = list(sys.argv[1:] if argv is None else argv)
    debug = debug_requested(argv)
    argv = [a for a in argv if a != "--debug"]
    if debug:
        os.environ[DEBUG_ENV] = "1"  # nested entry points (lfgc-opt train-policies) too
        return int(main(argv) or 0)
    try:
        return int(main(argv) or 0)
    except KeyboardInterrupt:
        print("error: interrupted", file=sys.stderr)
        return 130
    except (LFGCInputError, OSError) as exc:
        msg = str(exc).strip().replace("\n", " ") or type(exc).__name__
        print(f"error: {msg}", file=sys.stderr)
        return 2
    except Exception as exc:  # noqa: BLE001 - the convention: one line, no traceback
        msg = str(exc).strip().splitlines()[0] if str(exc).strip() else ""
        print(f"error: internal error {type(exc).__name__}: {msg} (re-run with --debug or "
              f"{DEBUG_ENV}=1 for the traceback)", file=sys.stderr)
        return 1


def _int_at_least(text: str, low: int) -> int:
    """argparse type body: an integer >= ``low``."""
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer >= {low}, got {text!r}") from None
    if v < low:
        raise argparse.ArgumentTypeError(f"expected an integer >= {low}, got {text!r}")
    return v


def positive_int(text: str) -> int:
    """argparse type: an integer >= 1."""
    return _int_at_least(text, 1)


def nonnegative_int(text: str) -> int:
    """argparse type: an integer >= 0 (seeds)."""
    return _int_at_least(text, 0)


def positive_float(text: str) -> float:
    """argparse type: a finite number > 0."""
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number > 0, got {text!r}") from None
    if not (math.isfinite(v) and v > 0):
        raise argparse.ArgumentTypeError(f"expected a finite number > 0, got {text!r}")
    return v


def writable_dir(name: str, path) -> Path:
    """Check before a run that the output folder ``path`` can be created and written
    (creating it), so that a long run does not fail at its end."""
    p = Path(path)
    try:
        p.mkdir(parents=True, exist_ok=True)
        probe = p / f".lfgc-write-test-{os.getpid()}"
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as exc:
        raise CLIError(f"{name} {str(path)!r} is not a writable folder "
                       f"({exc.strerror or exc})") from None
    return p


def writable_file(name: str, path) -> Path:
    """Check before a run that the file ``path`` can be written (its folder created)."""
    p = Path(path)
    if p.is_dir():
        raise CLIError(f"{name} {str(path)!r} is a folder, expected a file path")
    writable_dir(f"the folder of {name}", p.parent if str(p.parent) else ".")
    return p


def existing_dir(name: str, path) -> Path:
    p = Path(path)
    if not p.is_dir():
        raise CLIError(f"{name} {str(path)!r} is not an existing folder")
    return p


def parse_cases(text: str, valid, flag: str = "--cases") -> str:
    """A non-empty string of case letters (commas and spaces ignored), each in ``valid``."""
    cases = "".join(text.split()).replace(",", "")
    if not cases:
        raise CLIError(f"{flag} {text!r} selects no case; expected letters from "
                       f"{''.join(sorted(valid))}")
    bad = sorted({c for c in cases if c not in valid})
    if bad:
        raise CLIError(f"{flag} {text!r}: unknown case(s) {', '.join(bad)}; expected letters "
                       f"from {''.join(sorted(valid))}")
    return cases


def parse_names(text: str, valid, flag: str) -> list[str]:
    """A non-empty comma-separated list of names, each in ``valid``."""
    names = [v.strip() for v in text.split(",") if v.strip()]
    if not names:
        raise CLIError(f"{flag} {text!r} names nothing; expected some of {', '.join(valid)}")
    bad = [v for v in names if v not in valid]
    if bad:
        raise CLIError(f"{flag} {text!r}: unknown name(s) {', '.join(bad)}; expected some of "
                       f"{', '.join(valid)}")
    return names
