"""The ``ocptune`` command line: inspect the registries, run one-off solves and closed loops.

Commands: ``methods`` and ``scenarios`` list the registries, ``solve`` solves a model's OCP
once, ``simulate`` runs a scenario in closed loop, ``scenario check`` checks a problem
package (a user's own MPC problem), ``plant export`` writes the servicer FMU,
``tune`` creates or resumes a study and runs it with local workers, ``worker`` joins one,
``dashboard`` serves optuna-dashboard on a study storage, ``serve`` the HTTP API.

Exit codes: 0 success; 1 a ``solve`` ran but did not converge, or an error of the
environment (the FMU cannot be built or loaded, the database is down or refuses); 2 bad
input (unknown model, scenario, method or solver, an invalid grid, unparsable options or
URL); 130 / 143 interrupted (SIGINT / SIGTERM); 141 the reader of stdout went away. Errors
are reported on stderr as one line starting with ``error: ``; a traceback means a bug. A
closed loop whose solves partly fail still exits 0: the failures are part of its metrics.
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import os
import sys
from collections.abc import Sequence

from ocptune.mpc import MpcError
from ocptune.service._entry import interrupt_of, interrupted
from ocptune.service.cli import (
    api_commands,
    dashboard_commands,
    mpc_commands,
    scenario_commands,
    sim_commands,
    survey_commands,
    tuner_commands,
)
from ocptune.service.cli._common import EXIT_NOT_CONVERGED as EXIT_NOT_CONVERGED
from ocptune.service.cli._common import EXIT_OK as EXIT_OK
from ocptune.service.cli._common import (
    EXIT_USAGE,
    STORAGE_ENV,
    UsageError,
    _env_error,
    _error,
    _fill,
    compile_progress,
)
from ocptune.service.cli.sim_commands import _scenario_with_plant as _scenario_with_plant
from ocptune.sim.errors import SimError
from ocptune.storage import StorageError
from ocptune.tuner.errors import TunerError

__all__ = ["build_parser", "main"]

logger = logging.getLogger(__name__)

_LOG_LEVELS = ("DEBUG", "INFO", "WARNING", "ERROR", "CRITICAL")

#: the roots of every error the packages raise on purpose
PACKAGE_ERRORS = (MpcError, SimError, TunerError, StorageError)
#: positional arguments (named without dashes in messages)
_POSITIONALS = ("path",)
#: 128 + SIGPIPE, what a shell reports for a writer whose reader went away
EXIT_BROKEN_PIPE = 141

_TOP_EPILOG = """\
examples:
  ocptune methods
  ocptune solve --model pendulum1 --method lgr_loc_star --nodes 2 --intervals 3
  ocptune scenarios
  ocptune simulate --scenario oos_tracking --plant rk4 --sim-time 20
  ocptune scenario check examples/cartpole/
  ocptune plant export servicer.fmu
  ocptune survey --scenario pendulum3 --workers 2 --out survey/
  ocptune tune --study quick --scenarios pendulum1 --sim-time 0.2 --trials 20 --workers 2
  ocptune worker --study quick --storage sqlite:///ocptune.db

Run `ocptune COMMAND --help` for the options of a command.
"""


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of ``ocptune`` (exposed for documentation and tests)."""
    parser = argparse.ArgumentParser(
        prog="ocptune",
        description=_fill(
            "Transcriptions of optimal-control problems for MPC: list the registered "
            "methods and scenarios, solve a registered model's OCP once, run a scenario in "
            "closed loop and export the servicer plant FMU."
        ),
        epilog=_TOP_EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument(
        "--log-level",
        default="WARNING",
        choices=_LOG_LEVELS,
        type=str.upper,
        help="logging threshold on stderr (default: %(default)s)",
    )
    commands = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    # in this order in `ocptune --help`
    mpc_commands.register(commands)  # methods, solve
    sim_commands.register(commands)  # scenarios, simulate, plant
    scenario_commands.register(commands)  # scenario check
    survey_commands.register(commands)  # survey
    tuner_commands.register(commands)  # report, validate, tune, worker
    dashboard_commands.register(commands)  # dashboard
    api_commands.register(commands)  # serve
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Run ``ocptune`` with ``argv`` (default ``sys.argv[1:]``); returns the exit status.

    The error contract: bad input (a :class:`UsageError` of the CLI, or an error of the
    packages that is also a ``ValueError``: unknown names, invalid grids, specs, URLs) is one
    ``error:`` line and exit 2; any other error the packages raise on purpose is an error of
    the environment (an FMU that does not build or load, a database that is down or refuses)
    — one ``error:`` line and exit 1; everything else is a bug and shows its traceback.
    """
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:  # --help (0) and argparse's own usage errors (2)
        return exc.code if isinstance(exc.code, int) else EXIT_USAGE
    logging.basicConfig(
        level=args.log_level, format="%(asctime)s %(levelname)s %(name)s: %(message)s"
    )
    if getattr(args, "storage", "") is None and os.environ.get(STORAGE_ENV):
        args.storage = os.environ[STORAGE_ENV]  # every command's --storage defaults to it
    empty = [name for name, value in vars(args).items() if isinstance(value, str) and not value]
    if empty:  # an empty path would mean the working directory, an empty name nothing
        flag = empty[0] if empty[0] in _POSITIONALS else "--" + empty[0].replace("_", "-")
        return _error(f"`{flag}` must not be empty.")
    try:
        # a first-use compile of an NLP shows as one line where progress is shown (a
        # terminal, no --no-progress); elsewhere it is an INFO record of ocptune.mpc.jit
        show = sys.stderr.isatty() and not getattr(args, "no_progress", False)
        with compile_progress() if show else contextlib.nullcontext():
            status = int(args.handler(args))
        sys.stdout.flush()  # a closed pipe shows here, not at interpreter exit
        return status
    except BrokenPipeError:  # `ocptune methods | head -1`: the reader is gone, quietly
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        return EXIT_BROKEN_PIPE
    except UsageError as exc:
        logger.debug("bad input", exc_info=True)
        return _error(str(exc))
    except PACKAGE_ERRORS as exc:
        if isinstance(exc, ValueError):
            logger.debug("bad input", exc_info=True)
            return _error(str(exc))
        logger.debug("error of the environment", exc_info=True)
        return _env_error(str(exc))
    except KeyboardInterrupt as exc:  # SIGINT; `tune`/`worker` raise it for SIGTERM too
        return interrupted(exc)
    except Exception as exc:  # an interrupt inside a C extension (see interrupt_of)
        interrupt = interrupt_of(exc)
        if interrupt is None:
            raise
        return interrupted(interrupt)
