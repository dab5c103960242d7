"""``ocptune scenarios``, ``simulate`` and ``plant export``: closed loops and the plant FMU."""

from __future__ import annotations

import argparse
import json
import math
import shutil
import sys
import textwrap
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from ocptune.mpc import SOLVERS, TRANSCRIPTIONS
from ocptune.service.cli._common import (
    _PLANTS,
    EXIT_OK,
    UsageError,
    _env_error,
    _error,
    _fill,
    _finite_or_none,
    _fmt_list,
    _parse_borders,
    _sentence,
    add_no_progress,
    check_writable_dir,
    logger,
)
from ocptune.sim.errors import FmuBuildError, InvalidScenarioError
from ocptune.sim.runner import ClosedLoopResult, simulate
from ocptune.sim.scenario import ControllerConfig, Scenario
from ocptune.sim.scenarios import SCENARIOS, get_scenario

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


def register(commands: Any) -> None:
    """Add the ``scenarios``, ``simulate`` and ``plant`` subparsers to ``commands``."""
    _add_scenarios(commands)
    _add_simulate(commands)
    _add_plant(commands)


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
    add_no_progress(simulate_)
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
    """Create the output directories and prove they take files before the (possibly long)
    run, so a typo or a read-only place fails fast."""
    if args.plot is not None:
        check_writable_dir("--plot", Path(args.plot))
    if args.save is not None:
        if Path(args.save).is_dir():
            raise UsageError(f"`--save` must be a file path, but {args.save!r} is a directory.")
        check_writable_dir("--save", Path(args.save).parent)


def _cmd_simulate(args: argparse.Namespace) -> int:
    if args.sim_time is not None and not (math.isfinite(args.sim_time) and args.sim_time > 0):
        raise UsageError(f"`--sim-time > 0` must hold, but got {args.sim_time}.")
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
        return _env_error(
            f"the plant of scenario {scenario.name!r} cannot be started: {_sentence(exc)}{hint}"
        )
    report = _simulate_report(result, scenario, plant, disc.borders)
    write_error = None
    try:
        if args.plot is not None:
            from ocptune.sim.plots import write_plots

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
        from ocptune.sim.fmu import export_servicer_fmu
    except ImportError as exc:
        logger.debug("sim.fmu unavailable", exc_info=True)
        return _env_error(
            f"the servicer FMU is not available in this installation: {_sentence(exc)}"
        )
    try:
        path = Path(export_servicer_fmu(args.path))
    except FmuBuildError as exc:
        return _env_error(f"cannot build the servicer FMU: {exc}")
    except OSError as exc:
        return _error(f"cannot write the FMU to {args.path!r}: {exc}")
    print(f"wrote {path} ({path.stat().st_size} bytes)")
    return EXIT_OK
