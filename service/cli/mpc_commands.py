"""``ocptune methods`` and ``ocptune solve``: the transcription registry and one-off solves."""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import textwrap
import time
import warnings
from typing import Any

from ocptune.mpc import (
    SOLVERS,
    TRANSCRIPTIONS,
    SolveResult,
    SolverOptions,
    check_solver,
    default_solver,
    get_method,
    make_solver,
    transcribe,
)
from ocptune.mpc.models.registry import MODELS, get_model
from ocptune.mpc.transcription import check_grid
from ocptune.service.cli._common import (
    EXIT_NOT_CONVERGED,
    EXIT_OK,
    UsageError,
    _fill,
    _finite_or_none,
    _fmt_list,
    _parse_borders,
    add_jit,
    jit_option,
    logger,
)

_SOLVE_MAX_ITER = 100

_METHODS_EPILOG = """\
example:
  ocptune methods --json | python -m json.tool
"""

_SOLVE_EPILOG = f"""\
Without --intervals/--borders the model's default grid for the method is used: the
baseline's uniform steps of one control period for shooting and Newton-Cotes methods,
2 uniform intervals for local collocation, one interval for global methods.
Without --solver the method's default is used: ipopt, or fatrop where the method has
FATROP's stage structure ({", ".join(m for m, i in TRANSCRIPTIONS.items() if i.structured)}); \
see `ocptune methods`.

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


def register(commands: Any) -> None:
    """Add the ``methods`` and ``solve`` subparsers to ``commands``."""
    methods = commands.add_parser(
        "methods",
        help="list the registered transcription methods",
        description=_fill(
            "List every registered transcription with the grid parameters it takes, its "
            "default number of collocation nodes N_l (used when `--nodes` is not given), the "
            "solver used when `--solver` is not given (fatrop for methods with FATROP's stage "
            "structure, ipopt otherwise) and a description."
        ),
        epilog=_METHODS_EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    methods.add_argument(
        "--json",
        action="store_true",
        help="print a JSON list of objects (name, description, parameters, "
        "fatrop_structure, default_nodes, default_solver, ...) instead of a table",
    )
    methods.set_defaults(handler=_cmd_methods)

    solve = commands.add_parser(
        "solve",
        help="transcribe a registered model's OCP and solve it once (cold start)",
        description=_fill(
            "Transcribe the default OCP of a registered model with METHOD on the given "
            "grid, solve it once from a cold start at the model's default initial state and "
            "reference, and print the NLP's size (variables and constraints), status, "
            "objective, iterations, solve time and the first control (for FATROP also the "
            "detected stage structure and whether it was exploited)."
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
        metavar="NAME",
        help=f"{', '.join(SOLVERS)} (default: fatrop for methods with FATROP's stage "
        "structure, ipopt otherwise)",
    )
    solve.add_argument(
        "--max-iter",
        type=int,
        default=_SOLVE_MAX_ITER,
        metavar="K",
        help="iteration limit (default: %(default)s — generous for this one-off cold "
        f"solve; the MPC default of SolverOptions is {SolverOptions().max_iter})",
    )
    add_jit(solve)
    solve.add_argument(
        "--json", action="store_true", help="print one JSON object instead of the readable report"
    )
    solve.add_argument(
        "--sparsity",
        metavar="PNG",
        help="also write the spy plot of the constraint Jacobian to this file (rows and "
        "columns named by kind; the title gives method, N_l, N_int, borders and nnz)",
    )
    solve.set_defaults(handler=_cmd_solve)


# ------------------------------------------------------------------------------------------
# methods
# ------------------------------------------------------------------------------------------


def _cmd_methods(args: argparse.Namespace) -> int:
    entries = [
        {**info.as_dict(), "default_solver": default_solver(name)}
        for name, info in TRANSCRIPTIONS.items()
    ]
    if args.json:
        print(json.dumps(entries, indent=2))
        return EXIT_OK
    header = ("METHOD", "PARAMETERS", "DEFAULT N_l", "DEFAULT SOLVER", "DESCRIPTION")
    rows = [
        (
            e["name"],
            ", ".join(e["parameters"]),
            "-" if e["default_nodes"] is None else str(e["default_nodes"]),
            e["default_solver"] + (" (stages)" if e["fatrop_structure"] else ""),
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


def _cmd_solve(args: argparse.Namespace) -> int:
    setup = get_model(args.model)
    info = get_method(args.method)
    borders = None if args.borders is None else _parse_borders(args.borders)
    _check_options(args, borders)
    disc = setup.discretization(
        args.method, n_nodes=args.nodes, n_intervals=args.intervals, borders=borders
    )
    options = SolverOptions(max_iter=args.max_iter, jit=jit_option(args.jit))
    solver_name = check_solver(args.solver) if args.solver else default_solver(args.method)
    if not args.solver:  # say so: the choice depends on the method
        logger.info("no --solver given: %s for %s", solver_name, args.method)
    t = time.perf_counter()
    nlp = transcribe(setup.problem, disc)
    logger.info(
        "transcribed %s: %d variables, %d constraints in %.3f s",
        args.method,
        nlp.n_x,
        nlp.n_g,
        time.perf_counter() - t,
    )
    if args.sparsity:
        from ocptune.mpc.sparsity import plot_jacobian_pattern

        try:
            plot_jacobian_pattern(nlp, args.sparsity, label=args.model)
        except OSError as exc:
            raise UsageError(f"cannot write `--sparsity` file {args.sparsity!r}: {exc}") from exc
        logger.info("wrote the Jacobian pattern to %s", args.sparsity)
    t = time.perf_counter()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        solver = make_solver(nlp, solver_name, options)
    build_time = time.perf_counter() - t
    for w in caught:  # one line each, not Python's two with a source line
        print(f"warning: {w.message}", file=sys.stderr)
    logger.info("built %s in %.3f s", solver_name, build_time)
    result = solver.solve(setup.x0, setup.reference)
    report = {
        "model": args.model,
        "method": args.method,
        "solver": solver_name,
        "solver_given": bool(args.solver),
        "n_nodes": disc.n_nodes if disc.n_nodes is not None else info.default_nodes,
        "borders": list(disc.borders),
        "n_x": nlp.n_x,
        "n_g": nlp.n_g,
        "declared_structure": None if nlp.structure is None else nlp.structure.as_dict(),
        "max_iter": args.max_iter,
        "build_time_s": build_time,
        "build": solver.build_info.as_dict(),
        **result.summary(),
    }
    if args.json:
        print(json.dumps(_finite_or_none(report), indent=2))
    else:
        _print_solve(report, result)
    return EXIT_OK if result.success else EXIT_NOT_CONVERGED


def _check_options(args: argparse.Namespace, borders: tuple[float, ...] | None) -> None:
    """Refuse options that do not apply to the method, in the command line's words."""
    if args.intervals is not None and args.intervals < 1:
        raise UsageError(f"`--intervals >= 1` must hold, but got --intervals {args.intervals}.")
    if args.max_iter < 1:
        raise UsageError(f"`--max-iter >= 1` must hold, but got --max-iter {args.max_iter}.")
    given = {"n_nodes": f"--nodes {args.nodes}"}
    n_intervals = args.intervals
    if borders is not None:
        n_intervals = len(borders) - 1
        given["n_intervals"] = f"--borders {args.borders}"
    elif args.intervals is not None:
        given["n_intervals"] = f"--intervals {args.intervals}"
    check_grid(args.method, n_nodes=args.nodes, n_intervals=n_intervals, given=given)


def _print_solve(report: dict[str, Any], result: SolveResult) -> None:
    grid = f"{len(report['borders']) - 1} intervals, borders {_fmt_list(report['borders'])} s"
    chosen = ""
    if not report["solver_given"]:
        structure = "has" if report["declared_structure"] else "has no"
        chosen = f"default for {report['method']}, which {structure} FATROP's stage structure; "
    if report["n_nodes"] is not None:
        grid = f"N_l = {report['n_nodes']}, {grid}"
    lines = [
        ("model", report["model"]),
        ("method", f"{report['method']} ({grid})"),
        ("solver", f"{report['solver']} ({chosen}max_iter {report['max_iter']}, cold start)"),
        ("NLP", f"{report['n_x']} variables, {report['n_g']} constraints"),
        ("success", "yes" if result.success else "NO (not converged)"),
        ("status", f"{result.message} ({report['solver']} status {result.status!r})"),
        ("objective", f"{result.objective:.6g}"),
        ("iterations", str(result.iterations)),
        (
            "solve time",
            f"{1e3 * result.wall_time:.2f} ms wall, {1e3 * result.cpu_time:.2f} ms "
            f"CPU (solver build {1e3 * report['build_time_s']:.0f} ms, NLP functions "
            f"{'compiled' if report['build']['compiled'] else 'uncompiled'})",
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
