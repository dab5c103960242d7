"""The ``ocptune`` command's entry point: light, so that a Ctrl-C while the command line's
modules load (CasADi, Optuna, NumPy: the first ~2 s of every command) is the same
``interrupted (SIGINT)`` line and exit 130 as one during the work, not a traceback of
whatever import it fell in (issue 26, item 12)."""

from __future__ import annotations

import signal
import sys


def interrupt_of(exc: BaseException) -> KeyboardInterrupt | None:
    """The interrupt ``exc`` is or comes from, if any: a Ctrl-C inside a C extension's
    import or call surfaces as its ``ImportError: initialization failed`` (SciPy's HiGHS)
    or ``SystemError: ... returned a result with an exception set`` (CasADi)."""
    seen: set[int] = set()
    current: BaseException | None = exc
    while current is not None and id(current) not in seen:
        if isinstance(current, KeyboardInterrupt):
            return current
        seen.add(id(current))
        current = current.__cause__ or current.__context__
    return None


def interrupted(exc: KeyboardInterrupt) -> int:
    """Say so in one line; the exit status ``128 + signal``."""
    signum = int(getattr(exc, "signum", signal.SIGINT))
    print(f"interrupted ({signal.Signals(signum).name})", file=sys.stderr)
    return 128 + signum


def main() -> int:
    try:
        from ocptune.service.cli import main as cli_main

        return cli_main()
    except BaseException as exc:  # in an import, or before the command's own handler
        interrupt = interrupt_of(exc)
        if interrupt is None:
            raise
        return interrupted(interrupt)
