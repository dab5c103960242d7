"""Helpers shared by the ``ocptune`` commands: text filling, parsing, JSON, exit codes."""

from __future__ import annotations

import logging
import math
import sys
import textwrap
from typing import Any

import numpy as np

from ocptune.mpc import Discretization

# the name of the former single module, so log records read as before the split
logger = logging.getLogger("ocptune.service.cli")

EXIT_OK, EXIT_NOT_CONVERGED, EXIT_USAGE = 0, 1, 2
_PLANTS = ("fmu", "rk4")


def _fill(text: str) -> str:
    # the raw formatter keeps the epilogs' layout, so descriptions are wrapped here
    return textwrap.fill(text, 88)


def _error(message: str) -> int:
    print(f"error: {message}", file=sys.stderr)
    return EXIT_USAGE


def _parse_borders(text: str) -> tuple[float, ...]:
    parts = [p.strip() for p in text.split(",")]
    try:
        values = tuple(float(p) for p in parts)
    except ValueError:
        raise ValueError(
            f"`--borders` must be comma-separated numbers such as 0,0.05,0.1, but got {text!r}."
        ) from None
    if not all(math.isfinite(v) for v in values):
        raise ValueError(f"`--borders` must be finite numbers, but got {text!r}.")
    if max(values) > Discretization.MAX_HORIZON:
        raise ValueError(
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
