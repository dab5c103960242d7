"""Helpers shared by the ``ocptune`` commands: text filling, parsing, JSON, exit codes."""

from __future__ import annotations

import logging
import math
import sys
import tempfile
import textwrap
from pathlib import Path
from typing import Any

import numpy as np

from ocptune.mpc import Discretization

# the name of the former single module, so log records read as before the split
logger = logging.getLogger("ocptune.service.cli")

#: the environment variable every ``--storage`` defaults to (also the API's and the
#: containers')
STORAGE_ENV = "OCPTUNE_STORAGE"

#: exit codes: 1 is also "a solve ran but did not converge" (``ocptune solve``)
EXIT_OK, EXIT_NOT_CONVERGED, EXIT_ENVIRONMENT, EXIT_USAGE = 0, 1, 1, 2
_PLANTS = ("fmu", "rk4")


class UsageError(ValueError):
    """Bad command-line input found by the CLI itself (exit 2)."""


def _fill(text: str) -> str:
    # the raw formatter keeps the epilogs' layout, so descriptions are wrapped here
    return textwrap.fill(text, 88)


def _error(message: str) -> int:
    """Report bad input: one ``error:`` line on stderr, exit 2."""
    print(f"error: {message}", file=sys.stderr)
    return EXIT_USAGE


def _sentence(exc: BaseException) -> str:
    """An exception's message ending in exactly one full stop, to continue a sentence."""
    return str(exc).rstrip().rstrip(".") + "."


def _env_error(message: str) -> int:
    """Report an error of the environment (FMU build, database down): exit 1."""
    print(f"error: {message}", file=sys.stderr)
    return EXIT_ENVIRONMENT


def check_writable_dir(flag: str, directory: Path) -> None:
    """Create ``directory`` and prove it takes a file, before a long run writes into it."""
    try:
        directory.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=directory, prefix=".ocptune-probe-"):
            pass
    except OSError as exc:
        raise UsageError(
            f"cannot write into the `{flag}` directory {str(directory)!r}: {exc}"
        ) from None


def _parse_borders(text: str) -> tuple[float, ...]:
    parts = [p.strip() for p in text.split(",")]
    try:
        values = tuple(float(p) for p in parts)
    except ValueError:
        raise UsageError(
            f"`--borders` must be comma-separated numbers such as 0,0.05,0.1, but got {text!r}."
        ) from None
    if not all(math.isfinite(v) for v in values):
        raise UsageError(f"`--borders` must be finite numbers, but got {text!r}.")
    if max(values) > Discretization.MAX_HORIZON:
        raise UsageError(
            f"`--borders` must lie within [0, {Discretization.MAX_HORIZON:g}] s (the longest "
            f"horizon accepted), but got {text!r}."
        )
    return values


def _fmt_list(values: Any) -> str:
    return "[" + ", ".join(f"{float(v):.6g}" for v in np.ravel(values)) + "]"


def _finite_or_none(value: Any) -> Any:
    """JSON has no NaN/inf: non-finite floats become null."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: _finite_or_none(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_finite_or_none(v) for v in value]
    return value


def add_no_progress(parser: Any) -> None:
    """The ``--no-progress`` flag of the long-running commands."""
    parser.add_argument(
        "--no-progress",
        action="store_true",
        help="no progress bar (there is none anyway with --json or when stderr is not a terminal)",
    )
