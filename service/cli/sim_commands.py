"""``ocptune scenarios``, ``simulate`` and ``plant export``: closed loops and the plant FMU."""

from __future__ import annotations

import argparse
import json
import math
import re
import shutil
import sys
import textwrap
import warnings
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from ocptune.mpc import (
    SOLVERS,
    TRANSCRIPTIONS,
    DenseFatropWarning,
    check_solver,
    default_solver,
    get_method,
)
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
    add_jit,
    add_no_progress,
    check_writable_dir,
    jit_option,
    logger,
)
from ocptune.sim.errors import FmuBuildError, InvalidScenarioError, UnknownScenarioError
from ocptune.sim.runner import (
    FALLBACK_CLASSES,
    OUTCOME_MEANINGS,
    OUTCOME_WORDS,
    OUTCOMES,
    ClosedLoopResult,
    simulate,
)
from ocptune.sim.scenario import ControllerConfig, Scenario
from ocptune.sim.scenarios import (
    PLANT_WORDS,
    SCENARIOS,
    PlantInfo,
    get_scenario,
    is_package_name,
    package_of,
    plant_info,
    scenario_options,
)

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
per control step, warm-started from the previous solution. Without --solver: FATROP for a
method with FATROP's stage structure, IPOPT otherwise (FATROP solves an NLP without it
densely); the table says which and why.

Metrics (the table, or --json): solve time median/95 % quantile/max of the warm solves and
the cold first one [ms]; real time: q95 against the control period Δt (q95/Δt) and the
overruns (solves longer than Δt, the cold first ones included), flagged NOT REAL-TIME when
q95/Δt >= 1 or a solve overran; iterations on the scale of K; the solves in four classes,
named so in the table, --json, the figures and a study's report: "converged", "iteration
limit" (stopped at K iterations, its iterate applied), "previous plan" (the solve failed,
the last converged plan applied) and "failed" (the solve failed with no plan to fall back
on), and "fallbacks" = previous plan + failed; closed-loop cost Π (seed
eq. 3.10; with several runs the mean, and each run's); the scenario's error signals (max_*
over the run, final_* at its end), plant checks (e.g. fov_violation_deg_max: how far the
target left the camera pyramid [deg]), loop time and the share of it spent outside the
solver.

Files: --out DIR writes the figures and the trajectories (.npz) and metrics (.json) into
DIR, named <scenario>_<method>_<tag>, the tag a hash of the controller configuration and
of the scenario's options other than its defaults (--plant rk4) unless --tag gives one, so
runs of two grids or two plants into one DIR keep both.

exit status:
  0  the closed loop ran; solves that did not converge are counted in "solves"
  1  the FMU plant cannot be built or imported (--plant rk4 runs without it)
  2  bad input: unknown scenario/method/solver, invalid grid or options, --plant for a
     scenario without a choice of plant, --predictions outside the run

examples:
  ocptune simulate --scenario pendulum1
  ocptune simulate --scenario oos_tracking --plant rk4 --sim-time 20
  ocptune simulate --scenario oos_hybrid --method lgr_loc_star --nodes 3 --intervals 2 \\
      --horizon 2 --json
  ocptune simulate --scenario oos_hybrid --method ms_euler --borders 0,0.6,2.1,4.6 \\
      --out runs/ --predictions 500,600
  ocptune simulate --scenario pendulum3 --method trapezoidal --out runs/ --tag trap
  ocptune simulate --scenario examples/cartpole/ --sim-time 1 --out runs/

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
            "states), control period Δt, baseline horizon, simulated duration, plant and "
            "description: the builtin ones, then those installed Python packages declare as "
            "`ocptune.scenarios` entry points (one that fails to load is listed as BROKEN "
            "with its error, naming the entry point). A problem package (a directory with "
            "ocptune.toml) is not registered: give its path wherever a scenario is asked "
            "for, and check it with `ocptune scenario check PATH`."
        ),
        epilog=_SCENARIOS_EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    scenarios.add_argument(
        "--json",
        action="store_true",
        help="print a JSON list of objects (name, description, n_runs, duration_s, "
        "control_period_s, baseline_horizon_s, baseline_intervals, plant, plant_choices, nx, "
        "nu, signals; a broken entry point: name and broken, the error) instead of a table",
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
        help="registered scenario (see `ocptune scenarios`), or a problem package: its "
        "directory (with ocptune.toml) or .zip, or package:<sha256> from this machine's cache",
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
        metavar="NAME",
        help=f"{', '.join(SOLVERS)} (default: fatrop for methods with FATROP's stage "
        "structure, ipopt otherwise)",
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
    add_jit(simulate_)
    simulate_.add_argument(
        "--plant",
        choices=_PLANTS,
        help="for scenarios with a choice of plant (the OOS ones): fmu = the servicer FMU "
        "(actuator lag and saturation, mass/inertia mismatch), rk4 = the prediction model "
        "integrated by RK4 (default: fmu where the scenario takes the option)",
    )
    simulate_.add_argument(
        "--predictions",
        metavar="K1,K2,...",
        help="control steps (0 is t = 0, k is t = k Δt) whose open-loop predictions are "
        "drawn over the closed loop in the closed-loop figure (needs --out or --plot)",
    )
    simulate_.add_argument(
        "--json", action="store_true", help="print one JSON object instead of the table"
    )
    simulate_.add_argument(
        "--out",
        metavar="DIR",
        help="write the figures, trajectories (.npz) and metrics (.json) into DIR (created "
        "if missing), named <scenario>_<method>_<tag>",
    )
    simulate_.add_argument(
        "--tag",
        metavar="TEXT",
        help="the <tag> of the file names (default: a short hash of the controller "
        "configuration and the scenario's options, so two grids or plants never overwrite "
        "each other's files)",
    )
    simulate_.add_argument(
        "--plot",
        metavar="DIR",
        help="write only the closed-loop and solve-time PNGs into DIR (created if missing)",
    )
    simulate_.add_argument(
        "--save",
        metavar="PATH",
        help="write the trajectories to PATH with suffix .npz and the metrics to .json; "
        "PATH a directory: <scenario>_<method>_<tag>.npz/.json in it",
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
    plants: dict[str, PlantInfo] = {}
    broken: dict[str, str] = {}  # entry points that fail to load or to build
    for name in SCENARIOS:
        try:
            plant = plants[name] = plant_info(name)
            sc = get_scenario(name)  # the plant factory is lazy: no FMU is built or started
        except (InvalidScenarioError, UnknownScenarioError) as exc:
            if not SCENARIOS.is_entry_point(name):
                raise  # a builtin or registered scenario that fails is a bug: let it show
            logger.debug("scenario %r is broken", name, exc_info=True)
            broken[name] = str(exc)
            entries.append({"name": name, "broken": str(exc)})
            continue
        entries.append(
            {
                "name": name,
                "description": sc.description,
                "n_runs": len(sc.initial_states),
                "duration_s": sc.duration,
                "control_period_s": sc.control_period,
                "baseline_horizon_s": sc.baseline_horizon,
                "baseline_intervals": sc.baseline_intervals,
                "plant": plant.default,
                "plant_choices": list(plant.choices),
                "nx": sc.model.nx,
                "nu": sc.model.nu,
                "signals": list(sc.signals),
            }
        )
    if args.json:
        print(json.dumps(entries, indent=2))
        return EXIT_OK
    header = ("SCENARIO", "RUNS", "Δt", "HORIZON", "DURATION", "PLANT", "DESCRIPTION")
    rows = [
        (e["name"], "-", "-", "-", "-", "-", f"BROKEN: {e['broken']}")
        if "broken" in e
        else (
            e["name"],
            str(e["n_runs"]),
            f"{1e3 * e['control_period_s']:.4g} ms",
            f"{e['baseline_horizon_s']:.4g} s ({e['baseline_intervals']} Δt)",
            f"{e['duration_s']:g} s",
            plants[e["name"]].describe(),
            e["description"],
        )
        for e in entries
    ]
    n_lead = len(header) - 1
    widths = [max(len(r[i]) for r in [header, *rows]) for i in range(n_lead)]
    indent = sum(widths) + 2 * n_lead
    width = max(40, shutil.get_terminal_size((120, 24)).columns - indent)
    for row in [header, *rows]:
        lead = "  ".join(cell.ljust(w) for cell, w in zip(row[:n_lead], widths, strict=True))
        lines = textwrap.wrap(row[-1], width) or [""]
        print(f"{lead}  {lines[0]}".rstrip())
        for line in lines[1:]:
            print(" " * indent + line)
    print()
    print(
        _fill(
            "HORIZON: the baseline grid (multiple shooting, one interval per Δt). PLANT: "
            f"fmu = {PLANT_WORDS['fmu']}, rk4 = {PLANT_WORDS['rk4']}; choose with "
            "`ocptune simulate --plant`."
        )
    )
    return EXIT_OK


# ------------------------------------------------------------------------------------------
# simulate
# ------------------------------------------------------------------------------------------


def _scenario_with_plant(name: str, plant: str | None) -> tuple[Scenario, str | None]:
    """Build scenario ``name``; returns it and the plant option passed (None: not taken).

    Whether a scenario has a choice of plant is found by asking the registry
    (:func:`sim.scenarios.plant_info`), not from its name: ``--plant`` for a scenario
    without the choice is refused in the words of the command line; without ``--plant``
    the scenario's own default is passed. A factory that takes ``**kwargs`` cannot tell,
    so it is tried with the option (``plant="fmu"`` without ``--plant``).
    """
    if scenario_options(name) is None:  # raises UnknownScenarioError with the valid names
        if plant is not None:
            return get_scenario(name, plant=plant), plant
        try:
            return get_scenario(name, plant="fmu"), "fmu"
        except InvalidScenarioError:
            return get_scenario(name), None
    info = plant_info(name)
    if plant is None:
        if info.choices:
            return get_scenario(name, plant=info.default), info.default
        return get_scenario(name), None
    if not info.choices:
        with_choice = [n for n in SCENARIOS if plant_info(n).choices]
        own = (
            f"its only plant is {info.default} ({PLANT_WORDS.get(info.default, info.default)})"
            if info.default
            else "it has one plant of its own"
        )
        raise UsageError(
            f"`--plant` does not apply to scenario {name!r}: {own}; run without `--plant`. "
            f"Scenarios with a choice of plant: {', '.join(with_choice) or 'none'}."
        )
    return get_scenario(name, plant=plant), plant


def _n_steps(scenario: Scenario, sim_time: float | None) -> int:
    """Control steps of one run, as :func:`sim.runner.simulate` counts them."""
    duration = scenario.duration if sim_time is None else min(sim_time, scenario.duration)
    return max(1, round(duration / scenario.control_period))


def _check_controller_flags(args: argparse.Namespace) -> None:
    """Refuse out-of-range values in the flags' own names, before the configuration's
    checks (which speak of its fields) see them."""
    if args.sim_time is not None and not (math.isfinite(args.sim_time) and args.sim_time > 0):
        raise UsageError(f"`--sim-time > 0` must hold, but got --sim-time {args.sim_time}.")
    if args.intervals is not None and args.intervals < 1:
        raise UsageError(f"`--intervals >= 1` must hold, but got --intervals {args.intervals}.")
    if args.horizon is not None and not (math.isfinite(args.horizon) and args.horizon > 0):
        raise UsageError(f"`--horizon > 0` must hold [s], but got --horizon {args.horizon}.")
    if args.max_iter < 1:
        raise UsageError(f"`--max-iter >= 1` must hold, but got --max-iter {args.max_iter}.")
    info = get_method(args.method)  # an unknown method: its error lists the valid ones
    if args.nodes is not None:
        if "n_nodes" not in info.parameters:
            with_nodes = [m for m, i in TRANSCRIPTIONS.items() if "n_nodes" in i.parameters]
            raise UsageError(
                f"`--nodes` does not apply to method {args.method}: it has no collocation "
                f"nodes. Methods with nodes: {', '.join(with_nodes)}."
            )
        if args.nodes < info.min_nodes:
            raise UsageError(
                f"`--nodes >= {info.min_nodes}` must hold for {args.method}, but got "
                f"--nodes {args.nodes}."
            )
    if info.is_global and args.intervals not in (None, 1):
        raise UsageError(
            f"`--intervals` does not apply to global method {args.method}: it has one "
            f"interval over the horizon. Use {args.method}_loc for several intervals."
        )
    if args.tag is not None and not _TAG.fullmatch(args.tag):
        raise UsageError(
            "`--tag` must be letters, digits, '.', '_', '-' or '+' (it goes into file "
            f"names), but got {args.tag!r}."
        )


#: what ``--tag`` may hold: it becomes part of file names
_TAG = re.compile(r"[A-Za-z0-9._+-]+")


def _choose_solver(method: str, given: str | None) -> tuple[str, dict[str, Any]]:
    """The solver and why: ``given`` if any, else :func:`mpc.default_solver`.

    Returns the solver name and ``{"given": bool, "reason": str}``. FATROP given for a
    method without stage structure is warned about on stderr (one line).
    """
    structured = get_method(method).structured
    if given is None:
        solver = default_solver(method)
        if structured:
            reason = (
                f"the default for {method}, which has FATROP's stage structure "
                "(`--solver` to choose another)"
            )
        else:
            reason = (
                f"the default for {method}, which has no stage structure: FATROP would solve "
                "it densely as one stage (`--solver` to choose another)"
            )
        return solver, {"given": False, "reason": reason}
    check_solver(given)
    reason = "given with `--solver`"
    if given == "fatrop" and not structured:
        reason += f"; {method} has no stage structure, so FATROP solves it densely"
        print(
            f"warning: {method} has no stage structure, so FATROP solves its NLP densely as "
            f"one stage; IPOPT is usually faster (`--solver ipopt`, or no `--solver`).",
            file=sys.stderr,
        )
    return given, {"given": True, "reason": reason}


def _parse_predictions(text: str, scenario: Scenario, sim_time: float | None) -> tuple[int, ...]:
    """``--predictions K1,K2,...``: control steps of the run, sorted, without repeats."""
    dt = scenario.control_period
    n = _n_steps(scenario, sim_time)
    valid = (
        f"control steps in 0..{n - 1}, i.e. t = 0 to {(n - 1) * dt:.4g} s at Δt = {dt:g} s "
        f"(the run has {n} steps)"
    )
    try:
        steps = [int(part) for part in text.split(",")]
    except ValueError:
        raise UsageError(
            f"`--predictions` must be comma-separated {valid}, e.g. 0,{n // 2}, but got {text!r}."
        ) from None
    bad = [k for k in steps if not 0 <= k < n]
    if bad:
        raise UsageError(
            f"`--predictions` must be {valid}, but got "
            + ", ".join(f"{k} (t = {k * dt:.4g} s)" for k in bad)
            + "."
        )
    return tuple(sorted(set(steps)))


def _prepare_outputs(args: argparse.Namespace) -> None:
    """Refuse flag combinations without effect, create the output directories and prove
    they take files before the (possibly long) run, so a typo or a read-only place fails
    fast."""
    if args.out is not None and (args.plot is not None or args.save is not None):
        raise UsageError(
            "Give `--out DIR` (figures, trajectories and metrics) or `--plot`/`--save`, not both."
        )
    figures = args.out is not None or args.plot is not None
    if args.predictions is not None and not figures:
        raise UsageError(
            "`--predictions` are drawn on the closed-loop figure: give `--out DIR` or "
            "`--plot DIR` too."
        )
    named_by_stem = figures or (args.save is not None and Path(args.save).is_dir())
    if args.tag is not None and not named_by_stem:
        raise UsageError(
            "`--tag` names the output files: give `--out DIR`, `--plot DIR` or a directory "
            "as `--save` too."
        )
    for flag, value in (("--out", args.out), ("--plot", args.plot)):
        if value is not None:
            check_writable_dir(flag, Path(value))
    if args.save is not None:
        save = Path(args.save)
        check_writable_dir("--save", save if save.is_dir() else save.parent)


def _write_outputs(
    args: argparse.Namespace, result: ClosedLoopResult, scenario: Scenario
) -> tuple[list[str] | None, list[str] | None]:
    """Write the figures and the trajectories; returns their paths (None: not asked).

    Files named by :meth:`ClosedLoopResult.stem` (``--out``, ``--plot``, a directory as
    ``--save``) carry the grid's hash or ``--tag``, so runs of two grids side by side keep
    both; ``--save FILE`` writes the name given.
    """
    plot_dir = args.out if args.out is not None else args.plot
    plots = saved = None
    if plot_dir is not None:
        from ocptune.sim.plots import write_plots

        # named by result.stem(tag), as the saved trajectories
        plots = [str(p) for p in write_plots(result, plot_dir, scenario=scenario, tag=args.tag)]
    save = args.out if args.out is not None else args.save
    if save is not None:
        target = Path(save)
        if args.out is not None or target.is_dir():
            target = target / result.stem(args.tag)
        npz = result.save(target)
        saved = [str(npz), str(npz.with_suffix(".json"))]
    return plots, saved


def _cmd_simulate(args: argparse.Namespace) -> int:
    _check_controller_flags(args)
    solver, solver_choice = _choose_solver(args.method, args.solver)
    borders = None if args.borders is None else _parse_borders(args.borders)
    config = ControllerConfig(
        method=args.method,
        n_nodes=args.nodes,
        n_intervals=args.intervals,
        horizon=args.horizon,
        borders=borders,
        solver=solver,
        max_iter=args.max_iter,
        jit=jit_option(args.jit),
    )
    scenario, plant = _scenario_with_plant(args.scenario, args.plant)
    disc = config.discretization(scenario)  # grid errors before the solver is built
    predictions = (
        ()
        if args.predictions is None
        else _parse_predictions(args.predictions, scenario, args.sim_time)
    )
    _prepare_outputs(args)
    progress = sys.stderr.isatty() and not args.no_progress and not args.json
    try:
        # Python's warnings as one line each, not two with a source line (as `solve`);
        # FATROP on an unstructured NLP was said above, in the CLI's words
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("ignore", DenseFatropWarning)
            result = simulate(
                scenario, config, sim_time=args.sim_time, progress=progress, predictions=predictions
            )
        for message in dict.fromkeys(str(w.message) for w in caught):
            print(f"warning: {message}", file=sys.stderr)
    except (ImportError, FmuBuildError) as exc:
        logger.debug("plant unavailable", exc_info=True)
        hint = " Use `--plant rk4` to run without the FMU." if plant == "fmu" else ""
        return _env_error(
            f"the plant of scenario {scenario.name!r} cannot be started: {_sentence(exc)}{hint}"
        )
    report = _simulate_report(result, scenario, plant, disc.borders, name=args.scenario)
    report["solver_choice"] = solver_choice
    report["predictions"] = [
        {"step": k, "t_s": round(k * scenario.control_period, 9)} for k in predictions
    ]
    report["tag"] = args.tag
    report["stem"] = result.stem(args.tag)
    write_error = None
    try:
        report["plots"], report["saved"] = _write_outputs(args, result, scenario)
    except OSError as exc:
        write_error = f"cannot write the output files: {exc}"
    if args.json:
        print(json.dumps(_finite_or_none(report), indent=2))
    else:
        _print_simulate(report)
    if write_error is not None:
        return _error(write_error)
    return EXIT_OK


def _real_time(result: ClosedLoopResult) -> dict[str, Any]:
    """``result.real_time()`` with the 95 % quantile itself, the overruns that were a cold
    first solve, the longest solve in CPU time, and whether the budget was kept (q95 < Δt
    and no overrun)."""
    rt = dict(result.real_time())
    q95 = result.solve_time_stats("wall")["q95_s"]
    rt["q95_s"] = q95
    dt = rt["period_s"]
    if dt is None:
        rt["cold_overruns"] = rt["cpu_max_over_period"] = rt["within_budget"] = None
        return rt
    rt["cold_overruns"] = int(sum(r.solve_wall[0] > dt for r in result.runs if r.t.size))
    # the longest solve in CPU time: a wall-clock overrun far above it was the machine's
    # load (scheduling), not the solver's work
    cpu = np.concatenate([r.solve_cpu for r in result.runs])
    rt["cpu_max_over_period"] = float(np.max(cpu)) / dt if cpu.size else None
    ratio = rt["q95_over_period"]
    rt["within_budget"] = bool(rt["overruns"] == 0 and (ratio is None or ratio < 1.0))
    return rt


def plant_words(name: str) -> dict[str, str]:
    """What each plant name of scenario ``name`` means, for tables: for a problem package
    ``fmu`` is its own FMU, else :data:`sim.scenarios.PLANT_WORDS` (the servicer's)."""
    if not is_package_name(name):
        return dict(PLANT_WORDS)
    pkg = package_of(name)
    p = pkg.spec.plant
    substeps = p.substeps if p.kind == "model" else 10
    words = {"rk4": f"the prediction model integrated by RK4, {substeps} steps per control period"}
    if p.kind == "fmu":
        words["fmu"] = f"the package's FMU {p.fmu} (FMI {p.fmi_version} Co-Simulation)"
    return words


def _simulate_report(
    result: ClosedLoopResult,
    scenario: Scenario,
    plant: str | None,
    borders: Sequence[float],
    *,
    name: str | None = None,
) -> dict[str, Any]:
    summary = result.summary()
    name = scenario.name if name is None else name  # as given: a package's path or name
    known = name in SCENARIOS or is_package_name(name)
    info = plant_info(name) if known else None
    n_runs = len(result.runs)
    return {
        **summary,
        "scenario": result.scenario,
        "description": scenario.description,
        # the plant run against: the option passed, or the scenario's fixed one
        "plant": plant if plant is not None else (info.default if info else None),
        "plant_choices": list(info.choices) if info else [],
        "plant_words": plant_words(name) if known else dict(PLANT_WORDS),
        "method": result.config.method,
        "solver": result.config.solver,
        "grid_borders": list(borders),
        "control_period_s": scenario.control_period,
        "duration_s": scenario.duration,
        "simulated_s": round(result.runs[0].t.size * scenario.control_period, 9),
        "nlp_variables": result.n_x,
        "nlp_constraints": result.n_g,
        "solve_time": summary["solve_time"],
        "iterations_at_limit": sum(result.at_iteration_cap().values()),
        "iterations_at_limit_by_class": result.at_iteration_cap(),
        "closed_loop_cost": summary["closed_loop_cost"],
        "closed_loop_cost_is": "the mean over runs" if n_runs > 1 else "the run's",
        "outcomes": result.outcome_counts(),
        "outcome_words": dict(OUTCOME_WORDS),
        "outcome_meanings": dict(OUTCOME_MEANINGS),
        "max_position_error_m": summary.get("max_position_error_m"),
        "fallbacks": summary["fallbacks"],
        "real_time": _real_time(result),
        "fov_violation_max": summary.get("fov_violation_deg_max"),
        "signals": list(result.runs[0].signals),
        "checks": list(result.runs[0].checks),
        "plots": None,
        "saved": None,
    }


#: why the NLP ran uncompiled (``BuildInfo.reason``), in the CLI's words
_UNCOMPILED_WORDS = {
    "jit_off": "--jit off",
    "env_off": "OCPTUNE_JIT={value} in the environment turns --jit auto off",
    "no_compiler": "{note}",
    "too_large": "its generated C code is over what --jit auto compiles; --jit on compiles it",
    "condensed": "condensed stages: CasADi generates no C code for their rootfinder",
    "compile_failed": "compiling failed: {note}",
}


def _compiled_words(report: dict[str, Any]) -> str:
    """How the timed NLP functions ran, and if uncompiled why (``BuildInfo.reason``; a
    compile is part of the solver build, not of a solve time)."""
    if report["compiled"]:
        return "compiled NLP functions"
    note = str(report.get("uncompiled_note") or "")
    words = _UNCOMPILED_WORDS.get(str(report.get("uncompiled_reason") or ""))
    if words is None:  # a prebuilt solver of unknown origin
        return "uncompiled NLP functions" + (f" ({note})" if note else "")
    value = note.partition("=")[2] or "off"
    return f"uncompiled NLP functions ({words.format(note=note, value=value)})"


def _ms(seconds: float | None) -> str:
    return "-" if seconds is None else f"{1e3 * seconds:.2f} ms"


def _outcomes_line(counts: dict[str, int]) -> str:
    """``273: converged 95, iteration limit 174, previous plan 1, failed 3; fallbacks 4
    (previous plan + failed)``: every class of :data:`OUTCOMES` by its word
    (:data:`OUTCOME_WORDS`), then the total of :data:`FALLBACK_CLASSES`."""
    parts = ", ".join(f"{OUTCOME_WORDS[c]} {counts[c]}" for c in OUTCOMES)
    fallbacks = sum(counts[c] for c in FALLBACK_CLASSES)
    words = " + ".join(OUTCOME_WORDS[c] for c in FALLBACK_CLASSES)
    return f"{sum(counts.values())}: {parts}; fallbacks {fallbacks} ({words})"


def _real_time_line(rt: dict[str, Any], n_solves: int) -> str:
    dt = rt["period_s"]
    if dt is None:
        return "- (no control period)"
    overruns = f"{rt['overruns']} of {n_solves} solves longer than Δt = {1e3 * dt:.4g} ms"
    if rt["overruns"] and rt["cold_overruns"]:
        overruns += f" ({rt['cold_overruns']} of them a cold first solve)"
    q95 = (
        f"q95 {_ms(rt['q95_s'])} = {rt['q95_over_period']:.2f} Δt (CPU "
        f"{rt['cpu_q95_over_period']:.2f} Δt), longest {rt['max_over_period']:.2f} Δt (CPU "
        f"{rt['cpu_max_over_period']:.2f} Δt)"
    )
    if rt["within_budget"]:
        return f"{q95}, {overruns}"
    return f"NOT REAL-TIME: {overruns}; {q95}"


def _cost_line(report: dict[str, Any]) -> str:
    runs = report["closed_loop_cost_runs"]
    text = f"{report['closed_loop_cost']:.6g}"
    if len(runs) > 1:
        each = ", ".join(f"run {i} {c:.4g}" for i, c in enumerate(runs))
        text += f", the mean of {len(runs)} runs ({each})"
    return text


def _iterations_line(report: dict[str, Any]) -> str:
    """``mean 3.8, max 15 (max_iter 15 reached without converging by 3 solves: iteration
    limit 2, previous plan 1)``: the solves the cap stopped, of any class."""
    cap, at = report["max_iter"], report["iterations_at_limit"]
    text = f"mean {report['iterations_mean']:.1f}, max {report['iterations_max']} "
    if not at:
        return text + f"(max_iter {cap}, never reached without converging)"
    by_class = report["iterations_at_limit_by_class"]
    classes = ", ".join(f"{OUTCOME_WORDS[c]} {n}" for c, n in by_class.items() if n)
    return text + f"(max_iter {cap} reached without converging by {at} solves: {classes})"


def _plant_line(report: dict[str, Any]) -> str:
    plant = report["plant"]
    if plant is None:
        return "the scenario's own"
    words = report.get("plant_words") or PLANT_WORDS
    text = f"{plant} = {words.get(plant, plant)}"
    others = [c for c in report["plant_choices"] if c != plant]
    if others:
        return text + "; or " + ", ".join(f"`--plant {c}`" for c in others)
    return text + "; the scenario's only plant"


def _print_simulate(report: dict[str, Any]) -> None:
    n_runs = report["n_runs"]
    st = report["solve_time"]
    grid = f"{len(report['grid_borders']) - 1} intervals, borders "
    grid += f"{_fmt_list(report['grid_borders'])} s"
    if report["n_nodes"] is not None:
        grid = f"N_l = {report['n_nodes']}, {grid}"
    lines = [
        ("scenario", f"{report['scenario']}: {report['description']}"),
        ("plant", _plant_line(report)),
        (
            "simulated",
            f"{report['simulated_s']:g} s of {report['duration_s']:g} s "
            f"({report['n_steps'] // n_runs} steps of Δt = {report['control_period_s']:g} s)"
            + (f" × {n_runs} runs" if n_runs > 1 else ""),
        ),
        ("method", f"{report['method']} ({grid})"),
        (
            "solver",
            f"{report['solver']} (max_iter {report['max_iter']}, tol {report['tol']:g}, "
            f"warm-started, {_compiled_words(report)})",
        ),
        ("solver choice", report["solver_choice"]["reason"]),
        (
            "NLP",
            f"{report['nlp_variables']} variables / {report['nlp_constraints']} constraints "
            f"(solver built in {1e3 * report['build_time_s']:.0f} ms)",
        ),
        (
            "solve time",
            f"median {_ms(st['median_s'])}, q95 {_ms(st['q95_s'])}, max {_ms(st['max_s'])}, "
            f"first (cold) {_ms(st['first_s'])}",
        ),
        ("real time", _real_time_line(report["real_time"], report["n_steps"])),
        ("iterations", _iterations_line(report)),
        ("solves", _outcomes_line(report["outcomes"])),
        ("closed-loop cost Π", _cost_line(report)),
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
    if report["predictions"]:
        steps = ", ".join(f"{p['step']} (t = {p['t_s']:g} s)" for p in report["predictions"])
        lines.append(("predictions", f"steps {steps}, drawn on the closed-loop figure"))
    written = [*(report["plots"] or []), *(report["saved"] or [])]
    lines += [("wrote" if i == 0 else "", path) for i, path in enumerate(written)]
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
