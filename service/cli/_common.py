"""Helpers shared by the ``ocptune`` commands: text filling, parsing, JSON, exit codes."""

from __future__ import annotations

import contextlib
import logging
import math
import sys
import tempfile
import textwrap
from collections.abc import Iterator
from pathlib import Path
from typing import Any, TextIO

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


#: ``--jit`` choices and the ``SolverOptions.jit`` value of each
JIT_CHOICES: dict[str, bool | str] = {"auto": "auto", "on": True, "off": False}


def add_jit(parser: Any, default: str | None = "auto") -> None:
    """The ``--jit {auto,on,off}`` flag of the commands that build a solver."""
    parser.add_argument(
        "--jit",
        choices=tuple(JIT_CHOICES),
        default=default,
        help="compile the NLP functions to C (auto: where a C compiler is found, $CC or "
        "gcc/cc on PATH; on: fail without one; off: never); compiled once per NLP "
        "structure and cached in $OCPTUNE_CACHE or ~/.cache/ocptune, outside solve times "
        f"[{default or 'the stored study spec, else auto'}]",
    )


def jit_option(text: str) -> bool | str:
    """``SolverOptions.jit`` for a ``--jit`` value."""
    return JIT_CHOICES[text]


class _CompileProgress(logging.Handler):
    """Writes ``mpc``'s first-use compile events as one stderr line each:
    ``compiling the NLP of ms_euler/fatrop (first use on this machine) ... 3.2 s``."""

    def __init__(self, stream: TextIO) -> None:
        super().__init__(logging.INFO)
        self.stream = stream
        self.open = False

    def emit(self, record: logging.LogRecord) -> None:
        event = getattr(record, "jit_event", None)
        if event == "start":
            self.stream.write(
                f"compiling the NLP of {record.jit_label} (first use on this machine) ... "  # type: ignore[attr-defined]
            )
            self.open = True
        elif event == "done":
            self.stream.write(f"{record.jit_seconds:.1f} s\n")  # type: ignore[attr-defined]
            self.open = False
        self.stream.flush()

    def finish(self) -> None:
        if self.open:  # the compile failed: end the line before the error
            self.stream.write("failed\n")
            self.stream.flush()
            self.open = False


@contextlib.contextmanager
def compile_progress(stream: TextIO | None = None) -> Iterator[None]:
    """Show a progress line on stderr for every first-use compile of an NLP inside."""
    jit_logger = logging.getLogger("ocptune.mpc.jit")
    handler = _CompileProgress(stream or sys.stderr)
    saved = (jit_logger.level, jit_logger.propagate)
    jit_logger.addHandler(handler)
    jit_logger.setLevel(logging.INFO)
    jit_logger.propagate = False  # the line replaces the log records, not twice
    try:
        yield
    finally:
        handler.finish()
        jit_logger.removeHandler(handler)
        jit_logger.setLevel(saved[0])
        jit_logger.propagate = saved[1]
