"""The ``ocptune`` command line: inspect the registries, run one-off solves and closed loops.

Commands: ``methods`` and ``scenarios`` list the registries, ``solve`` solves a model's OCP
once, ``simulate`` runs a scenario in closed loop, ``plant export`` writes the servicer FMU,
``tune`` creates or resumes a study and runs it with local workers, ``worker`` joins one.

Exit codes: 0 success; 1 a ``solve`` ran but did not converge; 2 bad input (unknown model,
scenario, method or solver, an invalid grid, unparsable options) or a plant that cannot be
provided (the FMU cannot be built or imported). Errors are reported on stderr as one line
starting with ``error: ``, never as a traceback. A closed loop whose solves partly fail
still exits 0: the failures are part of its metrics.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import math
import shutil
import sys
import textwrap
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from mpc import (
    SOLVERS,
    TRANSCRIPTIONS,
    MpcError,
    SolveResult,
    SolverOptions,
    check_solver,
    get_method,
    make_solver,
    transcribe,
)
from mpc.models.registry import MODELS, get_model
from sim.errors import FmuBuildError, InvalidScenarioError
from sim.runner import ClosedLoopResult, simulate
from sim.scenario import ControllerConfig, Scenario
from sim.scenarios import SCENARIOS, get_scenario
from tuner.spec import CLOCKS, StudySpec

__all__ = ["build_parser", "main"]

logger = logging.getLogger(__name__)

EXIT_OK, EXIT_NOT_CONVERGED, EXIT_USAGE = 0, 1, 2
_LOG_LEVELS = ("DEBUG", "INFO", "WARNING", "ERROR", "CRITICAL")
_SOLVE_MAX_ITER = 100
_PLANTS = ("fmu", "rk4")

_TOP_EPILOG = """\
examples:
  ocptune methods
  ocptune solve --model pendulum1 --method lgr_loc_star --nodes 2 --intervals 3
  ocptune scenarios
  ocptune simulate --scenario oos_tracking --plant rk4 --sim-time 20
  ocptune plant export servicer.fmu
  ocptune tune --study quick --scenarios pendulum1 --sim-time 0.2 --trials 20 --workers 2
  ocptune worker --study quick --storage sqlite:///ocptune.db

Run `ocptune COMMAND --help` for the options of a command.
"""

_METHODS_EPILOG = """\
example:
  ocptune methods --json | python -m json.tool
"""

_SOLVE_EPILOG = f"""\
Without --intervals/--borders the model's default grid for the method is used: the
baseline's uniform steps of one control period for shooting and Newton-Cotes methods,
2 uniform intervals for local collocation, one interval for global methods.

exit status:
  0  the solver converged
  1  the solve ran but did not converge (status and message are printed; in --json
     mode "success" is false)
  2  bad input: unknown model/method/solver, invalid grid or options

examples:
  ocptune solve --model pendulum1 --method ms_euler
  ocptune solve --model spacecraft --method lgr_loc_star --nodes 2 --intervals 2 --json
  ocptune solve --model pendulum1 --method lgr_loc_star --borders 0,0.033,0.066,0.099 \\
      --solver ipopt --sparsity jacobian.png

models:  {", ".join(MODELS)}
methods: {", ".join(TRANSCRIPTIONS)}
solvers: {", ".join(SOLVERS)}
"""


_SCENARIOS_EPILOG = """\
examples:
  ocptune scenarios
  ocptune scenarios --json | python -m json.tool
"""

_SIMULATE_EPILOG = f"""\
The controller is METHOD on the grid of --borders, or of --intervals uniform intervals over
--horizon seconds (default: the scenario's baseline horizon; without --intervals the
baseline's steps of one control period for shooting and Newton-Cotes methods, 2 intervals
for local collocation, one for global methods), solved by SOLVER with at most K iterations
per control step, warm-started from the previous solution.

Metrics (the table, or --json): solve time median/95 % quantile/max of the warm solves and
the cold first one [ms], closed-loop cost Π (seed eq. 3.10; mean over runs), the scenario's
error signals (max_* over the run, final_* at its end), failed solves, plant checks (e.g.
fov_violation_deg_max: how far the target left the camera pyramid [deg]), loop time and
the share of it spent outside the solver.

exit status:
  0  the closed loop ran; solves that did not converge are counted in "failures"
  2  bad input: unknown scenario/method/solver, invalid grid or options, --plant for a
     scenario without a choice of plant; or the FMU plant cannot be built or imported
     (--plant rk4 runs without it)

examples:
  ocptune simulate --scenario pendulum1
  ocptune simulate --scenario oos_tracking --plant rk4 --sim-time 20
  ocptune simulate --scenario oos_hybrid --method lgr_loc_star --nodes 3 --intervals 2 \\
      --horizon 2 --json
  ocptune simulate --scenario oos_hybrid --plot plots/ --save runs/hybrid_ms.npz

scenarios: {", ".join(SCENARIOS)}
methods:   {", ".join(TRANSCRIPTIONS)}
solvers:   {", ".join(SOLVERS)}
"""

_PLANT_EPILOG = """\
exit status:
  0  the FMU was written
  2  the FMU cannot be provided: sim.fmu is not importable, the build failed (a C
     compiler is needed) or PATH cannot be written

examples:
  ocptune plant export servicer.fmu
  ocptune plant export build/     # writes build/servicer.fmu
"""


def _fill(text: str) -> str:
    # the raw formatter keeps the epilogs' layout, so descriptions are wrapped here
    return textwrap.fill(text, 88)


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

    methods = commands.add_parser(
        "methods",
        help="list the registered transcription methods",
        description=_fill(
            "List every registered transcription with the grid parameters it takes, "
            "whether it has FATROP's stage structure, its default number of collocation "
            "nodes N_l and a description."
        ),
        epilog=_METHODS_EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    methods.add_argument(
        "--json",
        action="store_true",
        help="print a JSON list of objects (name, description, parameters, "
        "fatrop_structure, default_nodes) instead of a table",
    )
    methods.set_defaults(handler=_cmd_methods)

    solve = commands.add_parser(
        "solve",
        help="transcribe a registered model's OCP and solve it once (cold start)",
        description=_fill(
            "Transcribe the default OCP of a registered model with METHOD on the given "
            "grid, solve it once from a cold start at the model's default initial state and "
            "reference, and print status, objective, iterations, solve time and the first "
            "control (for FATROP also the detected stage structure and whether it was "
            "exploited)."
        ),
        epilog=_SOLVE_EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    solve.add_argument(
        "--model",
        required=True,
        metavar="NAME",
        help=f"registered model set-up ({', '.join(MODELS)})",
    )
    solve.add_argument(
        "--method",
        required=True,
        metavar="NAME",
        help="transcription method (see `ocptune methods`)",
    )
    solve.add_argument(
        "--nodes",
        type=int,
        metavar="N_l",
        help="collocation nodes per interval (global methods: in total); only for methods "
        "with the n_nodes parameter; default the method's own",
    )
    grid = solve.add_mutually_exclusive_group()
    grid.add_argument(
        "--intervals",
        type=int,
        metavar="N_int",
        help="number of uniform intervals over the model's horizon",
    )
    grid.add_argument(
        "--borders",
        metavar="t0,t1,...",
        help="explicit interval borders in seconds, comma-separated, starting at 0 and "
        "strictly increasing, e.g. 0,0.05,0.1",
    )
    solve.add_argument(
        "--solver",
        default="fatrop",
        metavar="NAME",
        help=f"{', '.join(SOLVERS)} (default: %(default)s)",
    )
    solve.add_argument(
        "--max-iter",
        type=int,
        default=_SOLVE_MAX_ITER,
        metavar="K",
        help="iteration limit (default: %(default)s — generous for this one-off cold "
        f"solve; the MPC default of SolverOptions is {SolverOptions().max_iter})",
    )
    solve.add_argument(
        "--json", action="store_true", help="print one JSON object instead of the readable report"
    )
    solve.add_argument(
        "--sparsity",
        metavar="PNG",
        help="also write the spy plot of the constraint Jacobian to this file",
    )
    solve.set_defaults(handler=_cmd_solve)
    _add_scenarios(commands)
    _add_simulate(commands)
    _add_plant(commands)
    _add_report(commands)
    _add_validate(commands)
    _add_tune(commands)
    _add_worker(commands)
    return parser


def _add_scenarios(commands: Any) -> None:
    scenarios = commands.add_parser(
        "scenarios",
        help="list the registered closed-loop scenarios",
        description=_fill(
            "List every registered closed-loop scenario with its number of runs (initial "
            "states), simulated duration, control period and description."
        ),
        epilog=_SCENARIOS_EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    scenarios.add_argument(
        "--json",
        action="store_true",
        help="print a JSON list of objects (name, description, n_runs, duration_s, "
        "control_period_s, nx, nu, signals) instead of a table",
    )
    scenarios.set_defaults(handler=_cmd_scenarios)


def _add_simulate(commands: Any) -> None:
    simulate_ = commands.add_parser(
        "simulate",
        help="run a registered scenario in closed loop and print its metrics",
        description=_fill(
            "Run scenario NAME in closed loop: every control period the MPC is solved from "
            "the measured plant state and its first input is applied to the plant. Prints "
            "solve-time statistics, the closed-loop cost, the scenario's error signals and "
            "checks, and optionally writes plots and trajectories."
        ),
        epilog=_SIMULATE_EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    defaults = ControllerConfig()
    simulate_.add_argument(
        "--scenario",
        required=True,
        metavar="NAME",
        help="registered scenario (see `ocptune scenarios`)",
    )
    simulate_.add_argument(
        "--method",
        default=defaults.method,
        metavar="NAME",
        help="transcription method (see `ocptune methods`; default: %(default)s, the baseline)",
    )
    simulate_.add_argument(
        "--nodes",
        type=int,
        metavar="N_l",
        help="collocation nodes per interval (global methods: in total); only for methods "
        "with the n_nodes parameter; default the method's own",
    )
    grid = simulate_.add_mutually_exclusive_group()
    grid.add_argument(
        "--intervals",
        type=int,
        metavar="N_int",
        help="number of uniform intervals over the horizon",
    )
    grid.add_argument(
        "--borders",
        metavar="t0,t1,...",
        help="explicit interval borders in seconds, comma-separated, starting at 0 and "
        "strictly increasing, e.g. 0,0.1,0.5,1 (not with --intervals/--horizon)",
    )
    simulate_.add_argument(
        "--horizon",
        type=float,
        metavar="T",
        help="prediction horizon [s] of the uniform grid (default: the scenario's baseline "
        "horizon)",
    )
    simulate_.add_argument(
        "--solver",
        default=defaults.solver,
        metavar="NAME",
        help=f"{', '.join(SOLVERS)} (default: %(default)s)",
    )
    simulate_.add_argument(
        "--max-iter",
        type=int,
        default=defaults.max_iter,
        metavar="K",
        help="iteration limit per control step (default: %(default)s, seed 4.1.3)",
    )
    simulate_.add_argument(
        "--sim-time",
        type=float,
        metavar="SECONDS",
        help="simulate only the first SECONDS of each run (default: the scenario's duration)",
    )
    simulate_.add_argument(
        "--plant",
        choices=_PLANTS,
        help="for scenarios with a choice of plant (the OOS ones): fmu = the servicer FMU "
        "(actuator lag and saturation, mass/inertia mismatch), rk4 = the prediction model "
        "integrated by RK4 (default: fmu where the scenario takes the option)",
    )
    simulate_.add_argument(
        "--json", action="store_true", help="print one JSON object instead of the table"
    )
    simulate_.add_argument(
        "--plot",
        metavar="DIR",
        help="write the closed-loop and solve-time PNGs into DIR (created if missing)",
    )
    simulate_.add_argument(
        "--save",
        metavar="PATH",
        help="write the trajectories to PATH with suffix .npz and the metrics to .json",
    )
    simulate_.add_argument(
        "--no-progress",
        action="store_true",
        help="no progress bar (there is none anyway with --json or when stderr is not a terminal)",
    )
    simulate_.set_defaults(handler=_cmd_simulate)


def _add_plant(commands: Any) -> None:
    plant = commands.add_parser(
        "plant",
        help="the servicer plant FMU (export)",
        description=_fill("Work with the servicer plant FMU of the OOS scenarios."),
        epilog=_PLANT_EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    actions = plant.add_subparsers(dest="plant_command", metavar="ACTION", required=True)
    export = actions.add_parser(
        "export",
        help="write the FMI 2.0 servicer FMU to PATH",
        description=_fill(
            "Build the servicer FMU (FMI 2.0 co-simulation, cached by content hash) if "
            "needed and copy it to PATH, e.g. to run the plant in another FMI tool."
        ),
        epilog=_PLANT_EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    export.add_argument("path", metavar="PATH", help="destination file, or a directory")
    export.set_defaults(handler=_cmd_plant_export)


def main(argv: Sequence[str] | None = None) -> int:
    """Run ``ocptune`` with ``argv`` (default ``sys.argv[1:]``); returns the exit status."""
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:  # --help (0) and argparse's own usage errors (2)
        return exc.code if isinstance(exc.code, int) else EXIT_USAGE
    logging.basicConfig(
        level=args.log_level, format="%(asctime)s %(levelname)s %(name)s: %(message)s"
    )
    try:
        return int(args.handler(args))
    except (MpcError, ValueError) as exc:
        logger.debug("bad input", exc_info=True)
        return _error(str(exc))
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130


def _error(message: str) -> int:
    print(f"error: {message}", file=sys.stderr)
    return EXIT_USAGE


# ------------------------------------------------------------------------------------------
# methods
# ------------------------------------------------------------------------------------------


def _cmd_methods(args: argparse.Namespace) -> int:
    entries = [info.as_dict() for info in TRANSCRIPTIONS.values()]
    if args.json:
        print(json.dumps(entries, indent=2))
        return EXIT_OK
    header = ("METHOD", "PARAMETERS", "FATROP", "N_l", "DESCRIPTION")
    rows = [
        (
            e["name"],
            ", ".join(e["parameters"]),
            "yes" if e["fatrop_structure"] else "no",
            "-" if e["default_nodes"] is None else str(e["default_nodes"]),
            e["description"],
        )
        for e in entries
    ]
    widths = [max(len(r[i]) for r in [header, *rows]) for i in range(4)]
    indent = sum(widths) + 2 * 4
    width = max(40, shutil.get_terminal_size((120, 24)).columns - indent)
    for row in [header, *rows]:
        lead = "  ".join(cell.ljust(w) for cell, w in zip(row[:4], widths, strict=True))
        lines = textwrap.wrap(row[4], width) or [""]
        print(f"{lead}  {lines[0]}".rstrip())
        for line in lines[1:]:
            print(" " * indent + line)
    return EXIT_OK


# ------------------------------------------------------------------------------------------
# solve
# ------------------------------------------------------------------------------------------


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
    return values


def _cmd_solve(args: argparse.Namespace) -> int:
    setup = get_model(args.model)
    info = get_method(args.method)
    borders = None if args.borders is None else _parse_borders(args.borders)
    disc = setup.discretization(
        args.method, n_nodes=args.nodes, n_intervals=args.intervals, borders=borders
    )
    options = SolverOptions(max_iter=args.max_iter)
    check_solver(args.solver)  # fail before the (possibly slow) transcription
    t = time.perf_counter()
    nlp = transcribe(setup.problem, disc)
    logger.info(
        "transcribed %s: n_x=%d, n_g=%d in %.3f s",
        args.method,
        nlp.n_x,
        nlp.n_g,
        time.perf_counter() - t,
    )
    if args.sparsity:
        from mpc.sparsity import plot_jacobian_pattern

        try:
            plot_jacobian_pattern(nlp, args.sparsity, title=f"{args.model}, {args.method}")
        except OSError as exc:
            raise ValueError(f"cannot write `--sparsity` file {args.sparsity!r}: {exc}") from exc
        logger.info("wrote the Jacobian pattern to %s", args.sparsity)
    t = time.perf_counter()
    solver = make_solver(nlp, args.solver, options)
    build_time = time.perf_counter() - t
    logger.info("built %s in %.3f s", args.solver, build_time)
    result = solver.solve(setup.x0, setup.reference)
    report = {
        "model": args.model,
        "method": args.method,
        "solver": args.solver,
        "n_nodes": disc.n_nodes if disc.n_nodes is not None else info.default_nodes,
        "borders": list(disc.borders),
        "n_x": nlp.n_x,
        "n_g": nlp.n_g,
        "declared_structure": None if nlp.structure is None else nlp.structure.as_dict(),
        "max_iter": args.max_iter,
        "build_time_s": build_time,
        **result.summary(),
    }
    if args.json:
        print(json.dumps(_finite_or_none(report), indent=2))
    else:
        _print_solve(report, result)
    return EXIT_OK if result.success else EXIT_NOT_CONVERGED


def _print_solve(report: dict[str, Any], result: SolveResult) -> None:
    grid = f"{len(report['borders']) - 1} intervals, borders {_fmt_list(report['borders'])} s"
    if report["n_nodes"] is not None:
        grid = f"N_l = {report['n_nodes']}, {grid}"
    lines = [
        ("model", report["model"]),
        ("method", f"{report['method']} ({grid})"),
        ("solver", f"{report['solver']} (max_iter {report['max_iter']}, cold start)"),
        ("NLP", f"n_x = {report['n_x']}, n_g = {report['n_g']}"),
        ("success", "yes" if result.success else "NO (not converged)"),
        ("status", f"{result.message} ({report['solver']} status {result.status!r})"),
        ("objective", f"{result.objective:.6g}"),
        ("iterations", str(result.iterations)),
        (
            "solve time",
            f"{1e3 * result.wall_time:.2f} ms wall, {1e3 * result.cpu_time:.2f} ms "
            f"CPU (solver build {1e3 * report['build_time_s']:.0f} ms)",
        ),
        ("max violation", f"{result.max_constraint_violation:.2e}"),
        ("u0", _fmt_list(result.u0)),
    ]
    if report["solver"] == "fatrop":
        s = result.structure
        if s is None:
            detected = "none reported"
        else:
            detected = f"N = {s.N}, nx = {list(s.nx)}, nu = {list(s.nu)}, ng = {list(s.ng)}"
        exploited = (
            "exploited"
            if result.structured
            else "NOT exploited (the method has no stage structure)"
        )
        lines.append(("structure", f"{detected}; {exploited}"))
    width = max(len(k) for k, _ in lines)
    for key, value in lines:
        print(f"{key.ljust(width)}  {value}")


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


# ------------------------------------------------------------------------------------------
# scenarios
# ------------------------------------------------------------------------------------------


def _cmd_scenarios(args: argparse.Namespace) -> int:
    entries: list[dict[str, Any]] = []
    for name in SCENARIOS:
        sc = get_scenario(name)  # the plant factory is lazy: no FMU is built or started
        entries.append(
            {
                "name": name,
                "description": sc.description,
                "n_runs": len(sc.initial_states),
                "duration_s": sc.duration,
                "control_period_s": sc.control_period,
                "nx": sc.model.nx,
                "nu": sc.model.nu,
                "signals": list(sc.signals),
            }
        )
    if args.json:
        print(json.dumps(entries, indent=2))
        return EXIT_OK
    header = ("SCENARIO", "RUNS", "DURATION", "DESCRIPTION")
    rows = [
        (e["name"], str(e["n_runs"]), f"{e['duration_s']:g} s", e["description"]) for e in entries
    ]
    widths = [max(len(r[i]) for r in [header, *rows]) for i in range(3)]
    indent = sum(widths) + 2 * 3
    width = max(40, shutil.get_terminal_size((120, 24)).columns - indent)
    for row in [header, *rows]:
        lead = "  ".join(cell.ljust(w) for cell, w in zip(row[:3], widths, strict=True))
        lines = textwrap.wrap(row[3], width) or [""]
        print(f"{lead}  {lines[0]}".rstrip())
        for line in lines[1:]:
            print(" " * indent + line)
    return EXIT_OK


# ------------------------------------------------------------------------------------------
# simulate
# ------------------------------------------------------------------------------------------


def _scenario_with_plant(name: str, plant: str | None) -> tuple[Scenario, str | None]:
    """Build scenario ``name``; returns it and the plant option passed (None: not taken).

    Whether a scenario has a choice of plant is found by asking it, not from its name:
    with ``--plant`` the option is passed and a scenario that does not take it is an error;
    without, ``plant="fmu"`` is tried and the scenario built without the option if it
    refuses it.
    """
    if plant is not None:
        try:
            return get_scenario(name, plant=plant), plant
        except InvalidScenarioError as exc:
            if name not in SCENARIOS:
                raise
            raise InvalidScenarioError(
                f"{exc} (`--plant` is only for scenarios with a choice of plant; run "
                f"without it for {name!r}.)"
            ) from None
    if name not in SCENARIOS:
        return get_scenario(name), None  # raises UnknownScenarioError with the valid names
    try:
        return get_scenario(name, plant="fmu"), "fmu"
    except InvalidScenarioError:
        return get_scenario(name), None


def _prepare_outputs(args: argparse.Namespace) -> None:
    """Create the output directories before the (possibly long) run, so a typo fails fast."""
    for flag, directory in (
        ("--plot", None if args.plot is None else Path(args.plot)),
        ("--save", None if args.save is None else Path(args.save).parent),
    ):
        if directory is None:
            continue
        try:
            directory.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise ValueError(
                f"cannot create the `{flag}` directory {str(directory)!r}: {exc}"
            ) from exc
    if args.save is not None and Path(args.save).is_dir():
        raise ValueError(f"`--save` must be a file path, but {args.save!r} is a directory.")


def _cmd_simulate(args: argparse.Namespace) -> int:
    if args.sim_time is not None and not (math.isfinite(args.sim_time) and args.sim_time > 0):
        raise ValueError(f"`--sim-time > 0` must hold, but got {args.sim_time}.")
    borders = None if args.borders is None else _parse_borders(args.borders)
    config = ControllerConfig(
        method=args.method,
        n_nodes=args.nodes,
        n_intervals=args.intervals,
        horizon=args.horizon,
        borders=borders,
        solver=args.solver,
        max_iter=args.max_iter,
    )
    scenario, plant = _scenario_with_plant(args.scenario, args.plant)
    disc = config.discretization(scenario)  # grid errors before the solver is built
    _prepare_outputs(args)
    progress = sys.stderr.isatty() and not args.no_progress and not args.json
    try:
        result = simulate(scenario, config, sim_time=args.sim_time, progress=progress)
    except (ImportError, FmuBuildError) as exc:
        logger.debug("plant unavailable", exc_info=True)
        hint = " Use `--plant rk4` to run without the FMU." if plant == "fmu" else ""
        return _error(f"the plant of scenario {scenario.name!r} cannot be started: {exc}.{hint}")
    report = _simulate_report(result, scenario, plant, disc.borders)
    write_error = None
    try:
        if args.plot is not None:
            from sim.plots import write_plots

            report["plots"] = [str(p) for p in write_plots(result, args.plot, scenario=scenario)]
        if args.save is not None:
            npz = result.save(args.save)
            report["saved"] = [str(npz), str(npz.with_suffix(".json"))]
    except OSError as exc:
        write_error = f"cannot write the output files: {exc}"
    if args.json:
        print(json.dumps(_finite_or_none(report), indent=2))
    else:
        _print_simulate(report, result)
    if write_error is not None:
        return _error(write_error)
    return EXIT_OK


def _simulate_report(
    result: ClosedLoopResult, scenario: Scenario, plant: str | None, borders: Sequence[float]
) -> dict[str, Any]:
    summary = result.summary()
    fallbacks: dict[str, int] = {}
    for run in result.runs:
        for note in run.fallback:
            if note:
                fallbacks[note] = fallbacks.get(note, 0) + 1
    return {
        **summary,
        "scenario": result.scenario,
        "description": scenario.description,
        "plant": plant,
        "method": result.config.method,
        "solver": result.config.solver,
        "grid_borders": list(borders),
        "control_period_s": scenario.control_period,
        "duration_s": scenario.duration,
        "simulated_s": round(result.runs[0].t.size * scenario.control_period, 9),
        "solve_time": summary["solve_time"],
        "closed_loop_cost": summary["closed_loop_cost"],
        "max_position_error_m": summary.get("max_position_error_m"),
        "failures": summary["failures"],
        "fallbacks": fallbacks,
        "fov_violation_max": summary.get("fov_violation_deg_max"),
        "signals": list(result.runs[0].signals),
        "checks": list(result.runs[0].checks),
        "plots": None,
        "saved": None,
    }


def _ms(seconds: float | None) -> str:
    return "-" if seconds is None else f"{1e3 * seconds:.2f} ms"


def _print_simulate(report: dict[str, Any], result: ClosedLoopResult) -> None:
    n_runs = report["n_runs"]
    st = report["solve_time"]
    grid = f"{len(report['grid_borders']) - 1} intervals, borders "
    grid += f"{_fmt_list(report['grid_borders'])} s"
    if report["n_nodes"] is not None:
        grid = f"N_l = {report['n_nodes']}, {grid}"
    failures = f"{report['failures']} of {report['n_steps']} solves"
    if report["fallbacks"]:
        failures += (
            " (fallback: "
            + ", ".join(f"{k} {v}" for k, v in sorted(report["fallbacks"].items()))
            + ")"
        )
    lines = [
        ("scenario", f"{report['scenario']}: {report['description']}"),
        ("plant", report["plant"] or "the scenario's own"),
        (
            "simulated",
            f"{report['simulated_s']:g} s of {report['duration_s']:g} s "
            f"({report['n_steps'] // n_runs} steps of {report['control_period_s']:g} s)"
            + (f" × {n_runs} runs" if n_runs > 1 else ""),
        ),
        ("method", f"{report['method']} ({grid})"),
        (
            "solver",
            f"{report['solver']} (max_iter {report['max_iter']}, tol {report['tol']:g}, "
            "warm-started)",
        ),
        (
            "NLP",
            f"n_x = {report['n_x']}, n_g = {report['n_g']} "
            f"(solver built in {1e3 * report['build_time_s']:.0f} ms)",
        ),
        (
            "solve time",
            f"median {_ms(st['median_s'])}, q95 {_ms(st['q95_s'])}, max {_ms(st['max_s'])}, "
            f"first (cold) {_ms(st['first_s'])}",
        ),
        (
            "iterations",
            f"mean {report['iterations_mean']:.1f}, max {report['iterations_max']}",
        ),
        (
            "closed-loop cost Π",
            f"{report['closed_loop_cost']:.6g}" + (" (mean over runs)" if n_runs > 1 else ""),
        ),
        ("failures", failures),
    ]
    for key in report["signals"]:
        lines += [
            (f"max_{key}", f"{report[f'max_{key}']:.4g}"),
            (f"final_{key}", f"{report[f'final_{key}']:.4g}"),
        ]
    lines += [(f"{key}_max", f"{report[f'{key}_max']:.4g}") for key in report["checks"]]
    for name, values in report["checkpoints"].items():
        lines.append((f"at {name}", ", ".join(f"{k} {v:.4g}" for k, v in values.items())))
    loop = report["loop_time_s"]
    share = report["loop_overhead_share"]
    lines.append(
        (
            "loop time",
            f"{loop:.3g} s ({report['wall_per_simulated_s']:.3g} s per simulated s), "
            + ("-" if share is None else f"{100 * share:.0f} %")
            + " outside the solver",
        )
    )
    if report["plots"]:
        lines.append(("plots", ", ".join(report["plots"])))
    if report["saved"]:
        lines.append(("saved", ", ".join(report["saved"])))
    width = max(len(k) for k, _ in lines)
    for key, value in lines:
        print(f"{key.ljust(width)}  {value}")


# ------------------------------------------------------------------------------------------
# plant export
# ------------------------------------------------------------------------------------------


def _cmd_plant_export(args: argparse.Namespace) -> int:
    try:
        from sim.fmu import export_servicer_fmu
    except ImportError as exc:
        logger.debug("sim.fmu unavailable", exc_info=True)
        return _error(f"the servicer FMU is not available in this installation: {exc}.")
    try:
        path = Path(export_servicer_fmu(args.path))
    except FmuBuildError as exc:
        return _error(f"cannot build the servicer FMU: {exc}")
    except OSError as exc:
        return _error(f"cannot write the FMU to {args.path!r}: {exc}")
    print(f"wrote {path} ({path.stat().st_size} bytes)")
    return EXIT_OK


# ------------------------------------------------------------------------------------------
# report and validate: analysis of a study (seed table 5.2, table 5.3)
# ------------------------------------------------------------------------------------------

_REPORT_EPILOG = """\
Writes into DIR (created if missing): pareto.png (J2 over J1 by (N_l, N_int), the Pareto
front highlighted; left only the trials whose cost on the filter scenario is not worse than
the baseline's, right all), horizon.png, per (N_l, N_int) the objectives over the horizon and
the interval lengths, importances.png, pareto.csv, HTML figures if plotly is installed, and
summary.json (counts by state, prune reasons, Pareto trials, best (N_l, N_int), files).
Only COMPLETE trials are plotted; a running study can be reported.

exit status:
  0  the report was written
  2  bad input: unknown study or storage, --filter-scenario not a scenario of the study,
     DIR cannot be created or written

examples:
  ocptune report --study oos --storage sqlite:///studies.db --out report/
  ocptune report --study oos --storage sqlite:///studies.db --out report/ --json
"""

_VALIDATE_EPILOG = """\
Rows: the baseline (MS Euler on the baseline grid), MS* (for N_l = 1: plain Euler multiple
shooting on the trial's borders, without LGR-LOC*'s extra variables) and the trial's
LGR-LOC* configuration; per scenario the 95 % quantile of the solve time on the study's
clock [ms] and the closed-loop cost Π, with their change relative to the baseline. For
N_l = 1 MS* and LGR-LOC* solve the same NLP: their Π must agree within the solver
tolerance (printed). Scenario options (e.g. the plant) are the study's; oos_hybrid_offset
takes those of oos_hybrid.

exit status:
  0  the validation ran (solves that fail are counted in the rows)
  2  bad input: unknown study, storage or scenario, a trial number that is not a COMPLETE
     trial of the study; or the FMU plant cannot be provided

examples:
  ocptune validate --study oos --storage sqlite:///studies.db --trial 42
  ocptune validate --study oos --storage sqlite:///studies.db --trial 42 \\
      --scenarios oos_tracking --sim-time 20 --json
"""


def _add_report(commands: Any) -> None:
    report = commands.add_parser(
        "report",
        help="write the analysis of a study (Pareto front, horizon, interval lengths)",
        description=_fill(
            "Analyse study NAME along the seed's workflow (table 5.2): Pareto front of the "
            "solve-time ratio J1 and the closed-loop-cost ratio J2 by (N_l, N_int), the "
            "objectives over the horizon and over the interval lengths, parameter "
            "importances and the table of Pareto trials."
        ),
        epilog=_REPORT_EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    report.add_argument("--study", required=True, metavar="NAME", help="study name")
    report.add_argument(
        "--storage", required=True, metavar="URL", help="Optuna storage, e.g. sqlite:///s.db"
    )
    report.add_argument("--out", required=True, metavar="DIR", help="output directory")
    report.add_argument(
        "--filter-scenario",
        metavar="NAME",
        help="scenario whose cost must not be worse than the baseline's for the filtered "
        "Pareto panel (default: the study's first scenario, the nominal tracking one)",
    )
    report.add_argument(
        "--json", action="store_true", help="print summary.json instead of the readable summary"
    )
    report.set_defaults(handler=_cmd_report)


def _add_validate(commands: Any) -> None:
    validate = commands.add_parser(
        "validate",
        help="re-run a trial as a plain method against the baseline (seed table 5.3)",
        description=_fill(
            "Re-run COMPLETE trial N of study NAME on validation scenarios: the baseline, "
            "for N_l = 1 the plain multiple shooting MS* on the trial's borders, and the "
            "trial's LGR-LOC* configuration; print solve-time quantiles and closed-loop "
            "costs relative to the baseline."
        ),
        epilog=_VALIDATE_EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    validate.add_argument("--study", required=True, metavar="NAME", help="study name")
    validate.add_argument(
        "--storage", required=True, metavar="URL", help="Optuna storage, e.g. sqlite:///s.db"
    )
    validate.add_argument("--trial", required=True, type=int, metavar="N", help="trial number")
    validate.add_argument(
        "--scenarios",
        metavar="a,b",
        help="comma-separated validation scenarios (default: oos_tracking,oos_hybrid_offset)",
    )
    validate.add_argument(
        "--sim-time",
        type=float,
        metavar="SECONDS",
        help="simulate only the first SECONDS of each run (default: the study's sim_time)",
    )
    validate.add_argument(
        "--json", action="store_true", help="print one JSON object instead of the table"
    )
    validate.set_defaults(handler=_cmd_validate)


def _open_study(name: str, storage: str) -> Any:
    """Load study ``name`` for analysis; a missing study or storage raises ValueError."""
    import sqlalchemy.exc

    from tuner.study import load_study

    if storage.startswith("sqlite:///"):
        path = storage[len("sqlite:///") :].split("?", 1)[0]
        # optuna would create an empty database for a mistyped path
        if path and path != ":memory:" and not Path(path).is_file():
            raise ValueError(f"`--storage` {storage!r}: no database file {path!r}.")
    try:
        return load_study(name, storage)
    except KeyError:  # optuna's answer for a storage without any study
        raise ValueError(f"No study named {name!r} in {storage!r}: it holds no studies.") from None
    except sqlalchemy.exc.SQLAlchemyError as exc:
        raise ValueError(f"cannot open the storage {storage!r}: {exc}") from None


def _cmd_report(args: argparse.Namespace) -> int:
    import tempfile

    from tuner.report import write_report

    study = _open_study(args.study, args.storage)
    out = Path(args.out)
    try:
        out.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=out):
            pass
    except OSError as exc:
        return _error(f"cannot write to the `--out` directory {args.out!r}: {exc}")
    try:
        summary = write_report(study, out, filter_scenario=args.filter_scenario)
    except OSError as exc:
        return _error(f"cannot write the report to {args.out!r}: {exc}")
    if args.json:
        print(json.dumps(summary, indent=2))
        return EXIT_OK
    counts = summary["counts"]
    states = ", ".join(f"{n} {s.lower()}" for s, n in counts.items() if n)
    filt = summary["filter"]
    lines = [
        ("study", f"{summary['study']} ({sum(counts.values())} trials: {states or 'none'})"),
        ("filter", f"{filt['rule']}: {len(filt['kept'])} kept, {len(filt['removed'])} removed"),
    ]
    best = summary["best_group"]
    if best is not None:
        lines.append(
            (
                "best (N_l, N_int)",
                f"({best['n_nodes']}, {best['n_intervals']}): {best['n_pareto']} Pareto "
                f"trials ({best['basis']}), min J2 {best['min_J2']:.4g}",
            )
        )
    for reason, n in summary["prune_reasons"].items():
        lines.append(("pruned", f"{n} × {reason}"))
    width = max(len(k) for k, _ in lines)
    for key, value in lines:
        print(f"{key.ljust(width)}  {value}")
    print("\nPareto trials (J1: solve-time ratio, J2: closed-loop-cost ratio):")
    print(f"  {'#':>5}  N_l  N_int  {'T [s]':>6}  {'J1':>6}  {'J2':>6}  borders [s]")
    for row in summary["pareto_trials"]:
        print(
            f"  {row['number']:>5}  {row['n_nodes']:>3}  {row['n_intervals']:>5}  "
            f"{row['horizon']:>6.3g}  {row['J1']:>6.3f}  {row['J2']:>6.3f}  "
            f"{_fmt_list(row['borders'])}"
        )
    for note in summary["notes"]:
        print(f"note: {note}")
    print(f"wrote {len(summary['files'])} files to {out}: {', '.join(summary['files'])}")
    return EXIT_OK


def _cmd_validate(args: argparse.Namespace) -> int:
    from tuner.validate import format_table, validate_trial

    study = _open_study(args.study, args.storage)
    kwargs: dict[str, Any] = {"sim_time": args.sim_time}
    if args.scenarios is not None:
        kwargs["scenarios"] = tuple(s.strip() for s in args.scenarios.split(",") if s.strip())
    try:
        result = validate_trial(study, args.trial, **kwargs)
    except (ImportError, FmuBuildError) as exc:
        logger.debug("plant unavailable", exc_info=True)
        return _error(f"a plant of the validation scenarios cannot be started: {exc}")
    if args.json:
        print(json.dumps(_finite_or_none(result), indent=2))
        return EXIT_OK
    sim = "full runs" if result["sim_time"] is None else f"first {result['sim_time']:g} s"
    print(
        f"study {result['study']}, trial {result['trial']}: N_l = {result['n_nodes']}, "
        f"{result['n_intervals']} intervals, borders {_fmt_list(result['borders'])} s "
        f"({sim}, {result['clock']} clock)\n"
    )
    print(format_table(result["rows"]))
    eq = result["equivalence"]
    if eq is not None:
        print(
            "\nMS* vs LGR-LOC* (the same NLP for N_l = 1): relative difference of Π "
            + ", ".join(f"{k} {v:.1e}" for k, v in eq["cost_rel_diff"].items())
            + "; MS* has "
            + ", ".join(f"{v}" for v in sorted(set(eq["n_x_saved"].values())))
            + " fewer variables"
        )
    return EXIT_OK


# ------------------------------------------------------------------------------------------
# tune and worker: running a study
# ------------------------------------------------------------------------------------------

_TUNE_EPILOG = f"""\
A new study is created with the spec given by the options (defaults in brackets are those
of a new study: the seed's space and scenarios, 600 trials) and its baseline is measured
once; then K worker processes evaluate trials until the budget of --trials COMPLETE or
PRUNED trials is met (failed trials are replaced; trials of workers that die are retried).
Running `ocptune tune` again on an existing study resumes it with its stored spec; options
given then must agree with it (a study's trials are only comparable under one spec: the
options that differ are named). Workers on other machines join with
`ocptune worker` (PostgreSQL storage, artifacts on a shared file system).

The storage default sqlite:///ocptune.db is a file in the working directory; artifacts
(each trial's trajectories, .npz) default to ocptune-artifacts/ next to a SQLite file.

exit status:
  0  the budget is met (or the rest runs in workers elsewhere)
  1  the workers stopped early: trials failed repeatedly (the log has the tracebacks)
  2  bad input: malformed or inconsistent options, unknown scenario, a study of that name
     with another spec, an unusable storage URL or database; or the FMU plant cannot be
     provided (--plant rk4 runs without it)

examples:
  ocptune tune --study quick --scenarios pendulum1 --sim-time 0.2 --trials 20 --workers 2
  ocptune tune --study oos --storage sqlite:///studies.db --scenarios oos_tracking,oos_hybrid \\
      --plant rk4 --sim-time 30 --trials 200 --workers 4 --json
  ocptune tune --study oos --storage sqlite:///studies.db      # resume it
  ocptune tune --study big --storage postgresql+psycopg2://user@db:5432/ocptune \\
      --artifacts /shared/ocptune-artifacts --nodes 1,2 --intervals 1,5 --solvers fatrop,sqp

scenarios: {", ".join(SCENARIOS)}
solvers:   {", ".join(SOLVERS)}
"""

_WORKER_EPILOG = """\
The worker loads the study's spec and baseline from the storage, measures its own baseline
once (J1 is normalised on the machine that ran the trial) and evaluates trials until the
study's budget is met; started on a study whose budget is met it exits at once. Start as
many as you like, on as many machines as share the storage (and --artifacts directory).

exit status:
  0  the budget is met, or --max-trials were evaluated
  1  the worker stopped early: trials failed repeatedly (the log has the tracebacks)
  2  bad input: unknown study, an unusable storage URL or database

examples:
  ocptune worker --study oos --storage postgresql+psycopg2://user@db:5432/ocptune \\
      --artifacts /shared/ocptune-artifacts
  ocptune worker --study quick --storage sqlite:///ocptune.db --max-trials 5 --json
"""

_EXIT_STOPPED = 1  # `tune`/`worker`: the workers stopped early after repeated failures


def _add_tune(commands: Any) -> None:
    spec = StudySpec()
    space = spec.space
    tune = commands.add_parser(
        "tune",
        help="create or resume a study and run it to its budget with local workers",
        description=_fill(
            "Search the LGR-LOC* transcriptions (N_l, N_int, interval lengths) for the "
            "Pareto front of solve time and closed-loop cost relative to the baseline "
            "(multi-objective TPE): create study NAME, or resume it, and evaluate trials "
            "with K worker processes on this machine until its budget is met; print the "
            "counts and the Pareto trials."
        ),
        epilog=_TUNE_EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    tune.add_argument("--study", required=True, metavar="NAME", help="study name")
    tune.add_argument(
        "--storage",
        metavar="URL",
        help="SQLAlchemy URL of the study database (default: sqlite:///ocptune.db, in the "
        "working directory)",
    )
    tune.add_argument(
        "--trials",
        type=int,
        metavar="N",
        help=f"budget: COMPLETE + PRUNED trials of the study [{spec.n_trials}]",
    )
    tune.add_argument(
        "--workers", type=int, default=1, metavar="K", help="worker processes (default: 1)"
    )
    tune.add_argument(
        "--artifacts",
        metavar="DIR",
        help="directory of the trials' trajectory files (default: ocptune-artifacts/ next to "
        "a SQLite database, else in the working directory)",
    )
    group = tune.add_argument_group("search space")
    group.add_argument(
        "--nodes",
        metavar="a,b",
        help=f"allowed N_l, comma-separated, each in 1..4 [{_csv(space.nodes)}]",
    )
    group.add_argument(
        "--intervals",
        metavar="MIN,MAX",
        help=f"range of N_int (one number: exactly that many) [{_csv(space.intervals)}]",
    )
    group.add_argument(
        "--length-bounds",
        metavar="MIN,MAX",
        help=f"bounds of each interval length [s] [{_csv(space.length_bounds)}]",
    )
    group.add_argument(
        "--horizon-bounds",
        metavar="MIN,MAX",
        help=f"bounds of the horizon, the sum of the lengths [s] [{_csv(space.horizon_bounds)}]",
    )
    group.add_argument(
        "--solvers",
        metavar="a,b",
        help=f"also search the solver among these ({', '.join(SOLVERS)}) [off: {spec.solver}]",
    )
    group = tune.add_argument_group("scenarios and objectives")
    group.add_argument(
        "--scenarios",
        metavar="a,b",
        help=f"comma-separated scenarios; J1, J2 are means over them [{_csv(spec.scenarios)}]",
    )
    group.add_argument(
        "--sim-time",
        type=float,
        metavar="SECONDS",
        help="simulate only the first SECONDS of each run [the scenario's duration]",
    )
    group.add_argument(
        "--plant",
        choices=_PLANTS,
        help="plant of the scenarios that have a choice (the OOS ones): fmu = the servicer "
        "FMU, rk4 = the prediction model integrated by RK4 [the scenario's default, fmu]",
    )
    group.add_argument(
        "--clock",
        choices=CLOCKS,
        help=f"solve time of J1: CPU or wall-clock time [{spec.clock}]",
    )
    group.add_argument("--seed", type=int, metavar="N", help=f"TPE sampler seed [{spec.seed}]")
    tune.add_argument(
        "--json", action="store_true", help="print one JSON object instead of the summary"
    )
    tune.add_argument(
        "--no-progress",
        action="store_true",
        help="no progress bar (there is none anyway with --json or when stderr is not a terminal)",
    )
    tune.set_defaults(handler=_cmd_tune)


def _add_worker(commands: Any) -> None:
    worker = commands.add_parser(
        "worker",
        help="join an existing study and evaluate trials until its budget is met",
        description=_fill(
            "Join study NAME (created by `ocptune tune`) in the storage at URL and evaluate "
            "its trials until the study's budget is met, together with any other workers; "
            "print what this worker did and the study's counts."
        ),
        epilog=_WORKER_EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    worker.add_argument("--study", required=True, metavar="NAME", help="study name")
    worker.add_argument(
        "--storage", required=True, metavar="URL", help="SQLAlchemy URL of the study database"
    )
    worker.add_argument(
        "--artifacts",
        metavar="DIR",
        help="directory of the trials' trajectory files, the same for every worker (default: "
        "ocptune-artifacts/ next to a SQLite database, else in the working directory)",
    )
    worker.add_argument(
        "--max-trials",
        type=int,
        metavar="N",
        help="stop after evaluating N trials even if budget is left",
    )
    worker.add_argument(
        "--worker-seed",
        type=int,
        metavar="N",
        help="offset of this worker's sampler seed (default: the process id); every "
        "concurrent worker needs its own",
    )
    worker.add_argument(
        "--json", action="store_true", help="print one JSON object instead of the summary"
    )
    worker.set_defaults(handler=_cmd_worker)


def _csv(values: Sequence[Any]) -> str:
    return ",".join(f"{v:g}" if isinstance(v, float) else str(v) for v in values)


def _parse_csv(text: str, flag: str, kind: type, example: str, count: int | None = None) -> tuple:
    parts = [p.strip() for p in text.split(",")]
    expected = f"{count} comma-separated" if count else "comma-separated"
    what = "integers" if kind is int else "numbers" if kind is float else "names"
    bad = ValueError(f"`{flag}` must be {expected} {what} such as {example}, but got {text!r}.")
    if not parts or any(not p for p in parts) or (count is not None and len(parts) != count):
        raise bad
    if kind is str:
        return tuple(parts)
    try:
        values = tuple(kind(p) for p in parts)
    except ValueError:
        raise bad from None
    if kind is float and not all(math.isfinite(v) for v in values):
        raise bad
    return values


def _spec_changes(args: argparse.Namespace) -> tuple[dict[str, Any], dict[str, Any]]:
    """Parse `tune`'s spec options: ``(StudySpec changes, SearchSpace changes)``.

    Only syntax and ranges are checked here (before any storage is opened); the changes
    are applied to a base spec by :func:`_tune_spec`.
    """
    if args.trials is not None and args.trials < 1:
        raise ValueError(f"`--trials >= 1` must hold, but got {args.trials}.")
    if args.sim_time is not None and not (math.isfinite(args.sim_time) and args.sim_time > 0):
        raise ValueError(f"`--sim-time > 0` must hold, but got {args.sim_time}.")
    space: dict[str, Any] = {}
    if args.nodes is not None:
        space["nodes"] = _parse_csv(args.nodes, "--nodes", int, "1,2")
    if args.intervals is not None:
        intervals = _parse_csv(args.intervals, "--intervals", int, "1,5")
        if len(intervals) > 2:
            raise ValueError(
                f"`--intervals` must be MIN,MAX (or one number) such as 1,5, but got "
                f"{args.intervals!r}."
            )
        space["intervals"] = (intervals[0], intervals[-1])
    if args.length_bounds is not None:
        space["length_bounds"] = _parse_csv(
            args.length_bounds, "--length-bounds", float, "0.1,3", 2
        )
    if args.horizon_bounds is not None:
        space["horizon_bounds"] = _parse_csv(
            args.horizon_bounds, "--horizon-bounds", float, "0.5,8", 2
        )
    if args.solvers is not None:
        space["solvers"] = _parse_csv(args.solvers, "--solvers", str, "fatrop,sqp")
    changes: dict[str, Any] = {}
    if args.scenarios is not None:
        changes["scenarios"] = _parse_csv(
            args.scenarios, "--scenarios", str, "oos_tracking,oos_hybrid"
        )
        for name in changes["scenarios"]:
            get_scenario(name)  # an unknown name fails here, listing the valid ones
    for flag, key in (("sim_time", "sim_time"), ("clock", "clock"), ("trials", "n_trials")):
        if getattr(args, flag) is not None:
            changes[key] = getattr(args, flag)
    if args.seed is not None:
        changes["seed"] = args.seed
    return changes, space


def _tune_spec(args: argparse.Namespace, base: StudySpec) -> StudySpec:
    """``base`` (a stored spec, or the defaults of a new study) changed by the options."""
    changes, space = _spec_changes(args)
    scenarios = changes.get("scenarios", base.scenarios)
    if args.plant is not None:
        changes["scenario_options"] = _plant_options(scenarios, args.plant)
    elif "scenarios" in changes:
        changes["scenario_options"] = {
            k: v for k, v in base.scenario_options.items() if k in scenarios
        }
    if space:
        changes["space"] = dataclasses.replace(base.space, **space)
    return dataclasses.replace(base, **changes)


def _plant_options(scenarios: Sequence[str], plant: str | None) -> dict[str, dict[str, Any]]:
    """``{"plant": plant}`` for each scenario that takes the option (found by asking it)."""
    options: dict[str, dict[str, Any]] = {}
    for name in scenarios:
        try:
            get_scenario(name, plant=plant)
        except InvalidScenarioError:
            continue  # the scenario has no choice of plant (UnknownScenarioError propagates)
        options[name] = {"plant": plant}
    if not options:
        raise ValueError(
            f"`--plant` is only for scenarios with a choice of plant, and none of "
            f"{', '.join(scenarios)} has one; run without it."
        )
    return options


def _cmd_tune(args: argparse.Namespace) -> int:
    import optuna

    from storage import StorageError
    from tuner.runner import WorkerError, existing_spec, tune

    if args.workers < 1:
        raise ValueError(f"`--workers >= 1` must hold, but got {args.workers}.")
    _spec_changes(args)  # malformed options fail before the storage is opened
    optuna.logging.set_verbosity(logging.WARNING)  # tuner.worker logs each trial
    progress = sys.stderr.isatty() and not args.no_progress and not args.json
    try:
        # options change the stored spec of an existing study: equal means resume, and
        # tune() names the fields that differ
        stored = existing_spec(args.study, args.storage)
        spec = _tune_spec(args, stored if stored is not None else StudySpec())
        summary = tune(
            args.study,
            args.storage,
            spec,
            workers=args.workers,
            artifact_dir=args.artifacts,
            progress=progress,
        )
    except StorageError as exc:
        return _error(str(exc))
    except (ImportError, FmuBuildError) as exc:
        logger.debug("plant unavailable", exc_info=True)
        return _error(
            f"a plant of the study's scenarios cannot be started: {exc}. Use `--plant rk4` to "
            "run without the FMU."
        )
    except WorkerError as exc:
        return _error(str(exc))
    if args.json:
        print(json.dumps(_finite_or_none(summary), indent=2))
    else:
        _print_tune(summary)
    stopped = any(w.get("gave_up") for w in summary["workers"])
    return _EXIT_STOPPED if stopped and not summary["budget_met"] else EXIT_OK


def _cmd_worker(args: argparse.Namespace) -> int:
    import optuna

    from storage import StorageError, make_storage
    from tuner.runner import summarize_study
    from tuner.study import load_study
    from tuner.worker import run_worker

    if args.max_trials is not None and args.max_trials < 1:
        raise ValueError(f"`--max-trials >= 1` must hold, but got {args.max_trials}.")
    optuna.logging.set_verbosity(logging.WARNING)
    try:
        report = run_worker(
            args.study,
            args.storage,
            artifact_dir=args.artifacts,
            worker_seed=args.worker_seed,
            stop_after=args.max_trials,
        )
        study = load_study(args.study, make_storage(args.storage), worker_seed=0)
        summary = {**summarize_study(study), "worker": report.as_dict()}
    except StorageError as exc:
        return _error(str(exc))
    except (ImportError, FmuBuildError) as exc:
        logger.debug("plant unavailable", exc_info=True)
        return _error(f"a plant of the study's scenarios cannot be started: {exc}.")
    if args.json:
        print(json.dumps(_finite_or_none(summary), indent=2))
    else:
        _print_worker(summary)
    return _EXIT_STOPPED if report.gave_up and not summary["budget_met"] else EXIT_OK


def _study_lines(summary: dict[str, Any]) -> list[tuple[str, str]]:
    others = ", ".join(
        f"{summary[k]} {k}" for k in ("failed", "running", "waiting") if summary.get(k)
    )
    return [
        (
            "budget",
            f"{summary['done']} of {summary['budget']} trials done: {summary['complete']} "
            f"complete, {summary['pruned']} pruned"
            + (f" ({others})" if others else "")
            + ("" if summary["budget_met"] else " — budget not met"),
        ),
        ("pareto", f"{len(summary['pareto'])} trials (J1 solve-time ratio, J2 cost ratio)"),
    ]


def _print_study(lines: list[tuple[str, str]], summary: dict[str, Any]) -> None:
    width = max(len(k) for k, _ in lines)
    for key, value in lines:
        print(f"{key.ljust(width)}  {value}")
    if summary["pareto"]:
        print(f"\n  {'#':>5}  {'J1':>7}  {'J2':>7}  params")
        for t in summary["pareto"]:
            params = ", ".join(
                f"{k}={v:.3g}" if isinstance(v, float) else f"{k}={v}"
                for k, v in t["params"].items()
            )
            j1, j2 = t["values"]
            print(f"  {t['number']:>5}  {j1:>7.4f}  {j2:>7.4f}  {params}")


def _print_tune(summary: dict[str, Any]) -> None:
    lines = [
        (
            "study",
            f"{summary['study']} ({'created' if summary['created'] else 'resumed'}) in "
            f"{summary['storage']}",
        ),
        *_study_lines(summary),
        (
            "this run",
            f"{summary['evaluated']} trials evaluated in {summary['elapsed_s']:.1f} s "
            f"({summary['trials_per_minute']:.1f} trials/min)",
        ),
    ]
    _print_study(lines, summary)


def _print_worker(summary: dict[str, Any]) -> None:
    w = summary["worker"]
    lines = [
        ("study", summary["study"]),
        (
            "this worker",
            f"{w['evaluated']} trials ({w['completed']} complete, {w['pruned']} pruned, "
            f"{w['failed']} failed) in {w['seconds']:.1f} s; stopped: {w['stop_reason']}",
        ),
        *_study_lines(summary),
    ]
    _print_study(lines, summary)
