"""``ocptune survey``: every method × solver of seed chapter 3 over registered scenarios."""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path
from typing import Any

from ocptune.service.cli._common import (
    EXIT_OK,
    UsageError,
    _fill,
    _finite_or_none,
    add_jit,
    add_no_progress,
    check_writable_dir,
    jit_option,
)

_SURVEY_EPILOG = """\
What it does (seed ch. 3):
  1. alignment (seed 3.2.1): per scenario and configuration, each collocation method's node
     count N^m is grown until its cumulated Q-weighted open-loop error (eq. 3.7) is within
     10 % of MS's (eq. 3.8), against an MS-RK4 reference with 10x the nodes; MS and MS-RK4
     take N^MS. Computed once, stored as DIR/<scenario>/alignment.json, .csv and .md (the
     seed's table 3.3 beside it for pendulum3's configurations).
  2. closed loops (seed 3.2.2): one task per method x solver x configuration; --n-cl runs
     from initial states sampled uniformly in the terminal region, the MPC every
     Δt = T/(N^MS - 1) (the MS step: 11.1 ms for 0110), the RK4 plant at Δt/10, warm
     starts from the previous solution, a cold start per run, --sim-time seconds each.
     LGR-LOC* (method lgr_loc_star, in the default methods) runs on the grids of seed
     table 3.5: borders (0, Δt, T) for 0110, (0, Δt, 0.05, 0.1, T) for 0330,
     (0, Δt, 0.05, 0.1, 0.3, T) for 0550, N_l = 2 each.
  3. outputs: results.csv (one row per task; the header names say what each column counts,
     units in the name: _ms, _s), summary.md (the seed's remarks 3.3.1-3.4.2 checked on the
     data: seed claim, what was measured, verdict), and per scenario in DIR/<scenario>/:
     solve_times.png (fig. 3.3), q95_over_n.png (fig. 3.4), cost.png (fig. 3.5),
     lgr_loc_star.png (fig. 3.13); with two scenarios in DIR (given together, or a second
     run into the same DIR) models.png (fig. 3.10).

Resume: every task's result is written to DIR/<scenario>/tasks/<config>_<method>_<solver>.json
when it ends; a run into the same DIR skips the tasks stored there ("12 of 48 tasks done
before: skipped"), so an interrupted survey continues where it stopped. A task that fails
(a refused grid, a solver error) is stored with its error and listed in summary.md. A task
that takes longer than --task-timeout (a solve that never returns) has its worker process
killed and is stored as "timed out after N s"; a run with a longer limit computes it again,
and a task whose worker process died is tried again by the next run.

Configuration codes TTNN (seed table 3.2): T = TT/10 s, N^MS = NN; e.g. 0110 = 0.1 s, 10 nodes.

exit status:
  0  the survey ran (failed tasks are part of its results)
  2  bad input: unknown scenario/config/method/solver, a value out of range, DIR unwritable

examples:
  ocptune survey --scenario pendulum3 --workers 2 --out survey/
  ocptune survey --scenario pendulum1 --configs 0110 --methods ms_euler,hermite_simpson \\
      --solvers fatrop,ipopt --n-cl 2 --sim-time 0.5 --out quick/
  ocptune survey --scenario pendulum3,pendulum1 --configs 0330 --out models/ --json
"""


def register(commands: Any) -> None:
    """Add the ``survey`` subparser to ``commands``."""
    from ocptune.sim.survey.run import DEFAULT_CONFIGS, DEFAULT_SOLVERS, DEFAULT_TASK_TIMEOUT

    p = commands.add_parser(
        "survey",
        help="compare every method x solver in closed loop (seed ch. 3) and write its figures",
        description=_fill(
            "The survey of seed chapter 3 over registered scenarios: align each method's "
            "node count to the accuracy of MS, run closed loops for every method x solver x "
            "configuration, and write the solve-time and cost figures, a table and the "
            "seed's findings checked on the data into DIR. Resumable: a run into the same "
            "DIR does only what is not stored there yet."
        ),
        epilog=_SURVEY_EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument(
        "--scenario",
        required=True,
        metavar="NAMES",
        help="registered scenario(s), comma-separated (e.g. pendulum3 or pendulum3,pendulum1)",
    )
    p.add_argument(
        "--configs",
        default=",".join(DEFAULT_CONFIGS),
        metavar="CODES",
        help="configuration codes TTNN, comma-separated (T = TT/10 s, N^MS = NN) [%(default)s]",
    )
    p.add_argument(
        "--methods",
        default=None,
        metavar="NAMES",
        help="methods, comma-separated [the eight of seed table 3.3 and lgr_loc_star: "
        "ms_euler,ms_rk4,trapezoidal,hermite_simpson,lgl,lgl_loc,lgr,lgr_loc,lgr_loc_star]",
    )
    p.add_argument(
        "--solvers",
        default=",".join(DEFAULT_SOLVERS),
        metavar="NAMES",
        help="NLP solvers, comma-separated; every method runs on each [%(default)s]",
    )
    p.add_argument(
        "--n-cl",
        type=int,
        default=10,
        metavar="N",
        help="closed loops per task, from initial states in the terminal region [%(default)s]",
    )
    p.add_argument(
        "--sim-time",
        type=float,
        default=2.0,
        metavar="SECONDS",
        help="simulated time of each closed loop [%(default)s s]",
    )
    p.add_argument(
        "--n-align",
        type=int,
        default=5,
        metavar="N",
        help="initial states of the open-loop alignment (seed: 5) [%(default)s]",
    )
    p.add_argument(
        "--workers",
        type=int,
        default=1,
        metavar="K",
        help="worker processes the alignments and tasks run in [%(default)s]",
    )
    p.add_argument(
        "--task-timeout",
        type=float,
        default=DEFAULT_TASK_TIMEOUT,
        metavar="SECONDS",
        help="seconds an alignment or a task may take before its process is killed (a "
        "solve that never returns); the task is stored as failed, 'timed out after N s', "
        "and a run with a longer limit computes it again [%(default)g]",
    )
    p.add_argument(
        "--seed",
        type=int,
        default=0,
        help="seed of the sampled initial states [%(default)s]",
    )
    p.add_argument(
        "--out", required=True, type=Path, metavar="DIR", help="directory of the results"
    )
    p.add_argument(
        "--json",
        action="store_true",
        help="print what was done as JSON (tasks_total, tasks_skipped, tasks_run, "
        "tasks_failed, alignments_computed, alignments_reused, alignments_failed, files, "
        "wall_time_s)",
    )
    add_no_progress(p)
    add_jit(p)
    p.set_defaults(handler=_cmd_survey)


def _names(flag: str, text: str) -> list[str]:
    names = [n.strip() for n in text.split(",")]
    if not all(names):
        raise UsageError(f"`{flag}` must be comma-separated names, but got {text!r}.")
    return names


def _cmd_survey(args: argparse.Namespace) -> int:
    from ocptune.sim.survey.run import check_names, default_methods, run_survey

    for flag, value, low in (
        ("--n-cl", args.n_cl, 1),
        ("--n-align", args.n_align, 1),
        ("--workers", args.workers, 1),
    ):
        if value < low:
            raise UsageError(f"`{flag}` must be at least {low}, but got {value}.")
    if not 0 < args.sim_time < math.inf:  # inf: 81 tasks stored as failed (issue 26)
        raise UsageError(f"`--sim-time` must be a finite number > 0, but got {args.sim_time}.")
    if not args.task_timeout > 0:  # nan too
        raise UsageError(f"`--task-timeout` must be positive, but got {args.task_timeout}.")
    scenarios = _names("--scenario", args.scenario)
    configs = _names("--configs", args.configs)
    methods = default_methods() if args.methods is None else _names("--methods", args.methods)
    solvers = _names("--solvers", args.solvers)
    check_names(scenarios, configs, methods, solvers)  # before DIR is created
    check_writable_dir("--out", args.out)
    progress = sys.stderr.isatty() and not args.no_progress and not args.json

    def echo(text: str) -> None:
        print(text, file=sys.stderr, flush=True)

    report = run_survey(
        scenarios,
        out=args.out,
        configs=configs,
        methods=methods,
        solvers=solvers,
        n_cl=args.n_cl,
        sim_time=args.sim_time,
        workers=args.workers,
        seed=args.seed,
        n_align=args.n_align,
        jit=jit_option(args.jit),
        task_timeout=args.task_timeout,
        progress=progress,
        echo=echo,
    )
    if args.json:
        print(json.dumps(_finite_or_none(report.as_dict()), indent=2))
    else:
        print(
            f"survey in {report.out}: {report.tasks_run} tasks run ({report.tasks_failed} "
            f"failed), {report.tasks_skipped} of {report.tasks_total} stored before; "
            f"{report.wall_time_s:.1f} s. Findings: {report.out / 'summary.md'}"
        )
    return EXIT_OK
