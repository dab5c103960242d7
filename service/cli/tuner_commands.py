"""``ocptune tune``, ``worker``, ``report`` and ``validate``: running and analysing studies."""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import math
import sys
import textwrap
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from ocptune.mpc import SOLVERS
from ocptune.service.cli._common import (
    _PLANTS,
    EXIT_OK,
    STORAGE_ENV,
    UsageError,
    _env_error,
    _error,
    _fill,
    _finite_or_none,
    _fmt_list,
    _sentence,
    add_jit,
    add_no_progress,
    check_writable_dir,
    jit_option,
    logger,
)
from ocptune.sim.errors import FmuBuildError, InvalidScenarioError
from ocptune.sim.scenarios import SCENARIOS, get_scenario, is_package_name
from ocptune.storage import (
    DEFAULT_GRACE_PERIOD,
    DEFAULT_HEARTBEAT_INTERVAL,
    DEFAULT_URL,
    StorageError,
)
from ocptune.tuner.packages import PACKAGE_PREFIX
from ocptune.tuner.space import SearchSpace, derive_space
from ocptune.tuner.spec import CLOCKS, StudySpec, shorten_packages

# ------------------------------------------------------------------------------------------
# report and validate: analysis of a study (seed table 5.2, table 5.3)
# ------------------------------------------------------------------------------------------

_REPORT_EPILOG = """\
Writes into DIR (created if missing): pareto.png (J2 over J1 by (N_l, N_int), the Pareto
front highlighted, the recommended trial starred; left only the trials whose cost on the
filter scenario is not worse than the baseline's, right all), horizon.png, real_time.png
(per scenario each trial's q95 and longest solve [ms] against the control period Δt), per
(N_l, N_int) with at least 3 completed trials the objectives over the horizon and the
interval lengths, importances.png, pareto.csv (borders as --borders takes them and the
`ocptune simulate` command that reruns each Pareto trial), HTML figures if plotly is
installed, and summary.json (counts by state, prune reasons, Pareto trials with their
solves per class and overruns of Δt, the recommendation and why, best (N_l, N_int),
files). Every J1 axis has milliseconds beside it (J1 × the baseline's q95) and Δt where
it is in reach. Only COMPLETE trials are plotted; a running study can be reported.

The report recommends the completed trial with the lowest J2 among those with J1 <= the
real-time budget (--budget, default 1: not slower than the baseline), else the knee of the
Pareto front, and says why that trial won. "best (N_l, N_int)" is the seed's pick (the
group with the most Pareto trials), shown beside it.

The storage default is tune's: sqlite:///ocptune.db in the working directory.

exit status:
  0  the report was written
  2  bad input: unknown study or storage, --filter-scenario not a scenario of the study,
     DIR cannot be created or written

examples:
  ocptune report --study demo --out report/
  ocptune report --study oos --storage sqlite:///studies.db --out report/ --json
  ocptune report --study oos --storage sqlite:///studies.db --out report/ --budget 0.8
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
     trial of the study, a problem package of the study that is not in --artifacts; or
     the FMU plant cannot be provided

The storage default is tune's: sqlite:///ocptune.db in the working directory.

examples:
  ocptune validate --study demo --trial 42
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
    _add_storage(report)
    report.add_argument("--out", required=True, metavar="DIR", help="output directory")
    _add_artifacts(report)
    report.add_argument(
        "--filter-scenario",
        metavar="NAME",
        help="scenario whose cost must not be worse than the baseline's for the filtered "
        "Pareto panel (default: the study's first scenario, the nominal tracking one)",
    )
    report.add_argument(
        "--budget",
        type=float,
        default=1.0,
        metavar="J1",
        help="real-time budget of the recommendation: the largest J1 (solve-time ratio to "
        "the baseline) it may have (default: %(default)g)",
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
    _add_storage(validate)
    validate.add_argument("--trial", required=True, type=int, metavar="N", help="trial number")
    _add_artifacts(validate)
    validate.add_argument(
        "--scenarios",
        metavar="a,b",
        help="comma-separated validation scenarios (default: oos_tracking,oos_hybrid_offset "
        "for a study of the OOS servicer, else the study's own scenarios)",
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


def _add_storage(parser: Any) -> None:
    """``--storage`` of ``tune``, ``report`` and ``validate``: one default for the three
    (``$OCPTUNE_STORAGE``, filled in by :func:`service.cli.main`; else None, which
    :func:`storage.resolve_url` turns into :data:`storage.DEFAULT_URL`)."""
    parser.add_argument(
        "--storage",
        metavar="URL",
        help=f"SQLAlchemy URL of the study database (default: ${STORAGE_ENV} if set, else "
        f"{DEFAULT_URL} in the working directory)",
    )


def _add_artifacts(parser: Any) -> None:
    """``--artifacts`` of ``report`` and ``validate``: where a study's problem packages are
    fetched from."""
    parser.add_argument(
        "--artifacts",
        metavar="DIR",
        help="the study's artifact directory, from which the problem packages it names are "
        "fetched (default: ocptune-artifacts/ next to a SQLite database, else in the working "
        "directory; only read for a study of problem packages)",
    )


def _open_study(name: str, storage: str | None) -> Any:
    """Load study ``name`` for analysis from an existing study database (creates nothing).

    Raises :class:`~storage.StorageError` for a storage that cannot be used (bad URL, not
    a study database, unreachable) and InvalidStudySpecError for an unknown study or one
    whose stored spec is malformed.
    """
    from ocptune.storage import make_storage
    from ocptune.tuner.study import load_study

    return load_study(name, make_storage(storage))


def _fetch_packages(args: argparse.Namespace, study: Any, *, required: bool) -> None:
    """Fetch the problem packages study ``study`` names (``package:<sha256>``) from its
    artifact store (``--artifacts``) into this machine's package cache; nothing to do (and
    no directory made) for a study without packages. Not ``required`` (``report``, which
    only names them in its rerun commands): a package that cannot be fetched is a warning.
    """
    from ocptune.storage import artifact_store, resolve_url
    from ocptune.tuner.packages import fetch_all
    from ocptune.tuner.study import study_spec

    names = [n for n in study_spec(study).scenarios if n.startswith(PACKAGE_PREFIX)]
    if not names:
        return
    try:
        fetch_all(artifact_store(args.artifacts, url=resolve_url(args.storage)), names)
    except (InvalidScenarioError, StorageError) as exc:
        if required:
            raise
        print(
            f"warning: {_sentence(exc)} The report is written; its `ocptune simulate` "
            "commands need the package in this machine's cache.",
            file=sys.stderr,
        )


def _cmd_report(args: argparse.Namespace) -> int:
    from ocptune.tuner.report import write_report

    if not (math.isfinite(args.budget) and args.budget > 0):
        raise UsageError(f"`--budget > 0` must hold, but got {args.budget}.")
    study = _open_study(args.study, args.storage)
    _fetch_packages(args, study, required=False)
    out = Path(args.out)
    check_writable_dir("--out", out)
    try:
        summary = write_report(study, out, filter_scenario=args.filter_scenario, budget=args.budget)
    except OSError as exc:
        return _error(f"cannot write the report to {args.out!r}: {exc}")
    if args.json:
        print(json.dumps(summary, indent=2))
    else:
        _print_report(summary, out)
    return EXIT_OK


def _print_report(summary: dict[str, Any], out: Path) -> None:
    counts = summary["counts"]
    states = ", ".join(f"{n} {s.lower()}" for s, n in counts.items() if n)
    filt = summary["filter"]
    rt = summary["real_time"]
    lines = [
        ("study", f"{summary['study']} ({sum(counts.values())} trials: {states or 'none'})"),
        ("filter", f"{filt['rule']}: {len(filt['kept'])} kept, {len(filt['removed'])} removed"),
        ("rule", f"{summary['recommendation_rule']} (--budget)"),
    ]
    rec = summary["recommended"]
    if rec is not None:
        t = rec["trial"]
        # its own measured q95, not J1 × a baseline: J1 is relative to its worker's baseline
        own = ", ".join(f"{v:.3g} ms on {s}" for s, v in t["q95_ms"].items())
        ms = f": q95 {own}" if own else ""
        lines.append(
            (
                "recommended",
                f"trial {t['number']}: {t['description']} (J1 {t['J1']:.3g}{ms}; J2 {t['J2']:.3g})",
            )
        )
        lines.append(("why", rec["reason"]))
    lines.append(("real time", _sentence_case(rt["explanation"])))
    best = summary["best_group"]
    if best is not None:
        lines.append(
            (
                "best (N_l, N_int)",
                f"({best['n_nodes']}, {best['n_intervals']}): {best['n_pareto']} Pareto "
                f"trials ({best['basis']}), min J2 {best['min_J2']:.4g} (the seed's pick; "
                "the report recommends the trial above)",
            )
        )
    for reason, n in summary["prune_reasons"].items():
        lines.append(("pruned", f"{n} × {reason}"))
    _print_lines(lines)
    _print_pareto_table(summary)
    print()
    _print_lines([(k, _sentence_case(v)) for k, v in summary["objectives"].items()])
    for note in summary["notes"]:
        print(f"note: {shorten_packages(note)}")
    print(f"wrote {len(summary['files'])} files to {out}: {', '.join(summary['files'])}")


def _print_lines(lines: Sequence[tuple[str, str]]) -> None:
    """``key  value`` lines, values aligned and wrapped under themselves (problem package
    names shortened to 12 hex digits)."""
    width = max(len(k) for k, _ in lines)
    for key, value in lines:
        wrapped = textwrap.wrap(shorten_packages(value), max(40, 100 - width - 2)) or [""]
        print(f"{key.ljust(width)}  {wrapped[0]}")
        for more in wrapped[1:]:
            print(f"{' ' * width}  {more}")


def _sentence_case(text: str) -> str:
    return text[:1].upper() + text[1:] + ("" if text.endswith(".") else ".")


def _print_pareto_table(summary: dict[str, Any]) -> None:
    """The Pareto trials; under each, per scenario its solve times against Δt and its
    solves per class (the words of :data:`sim.runner.OUTCOME_WORDS`, as ``simulate``)."""
    from ocptune.sim.runner import OUTCOME_WORDS, OUTCOMES
    from ocptune.tuner.report import cli_borders

    scenarios = summary["scenarios"]
    period = summary["real_time"]["control_period_ms"]
    print("\nPareto trials (J1 solve-time ratio, J2 closed-loop-cost ratio; lower is better):")
    print(
        f"  {'#':>5}  N_l  N_int  {'T [s]':>6}  {'J1':>6}  {'J1_study':>8}  {'J2':>6}  borders [s]"
    )
    width = max(len(shorten_packages(s)) for s in scenarios)
    for row in summary["pareto_trials"]:
        j1_study = "-" if row["J1_study"] is None else f"{row['J1_study']:.3f}"
        print(
            f"  {row['number']:>5}  {row['n_nodes']:>3}  {row['n_intervals']:>5}  "
            f"{row['horizon']:>6.3g}  {row['J1']:>6.3f}  {j1_study:>8}  {row['J2']:>6.3f}  "
            f"{cli_borders(row['borders'], exact=False)}"
        )
        for s in scenarios:
            parts = []
            times = []
            if row[f"{s}_q95_ms"] is not None:
                times.append(f"q95 {row[f'{s}_q95_ms']:.3g} ms")
            if row[f"{s}_max_ms"] is not None:
                times.append(f"longest {row[f'{s}_max_ms']:.3g} ms")
            if times:
                if period is not None:
                    times[-1] += f" of Δt {period:.3g} ms"
                parts.append(", ".join(times))
            if row[f"{s}_overruns"] is not None:
                parts.append(f"{row[f'{s}_overruns']} overruns")
            solves = [
                f"{OUTCOME_WORDS[c]} {row[f'{s}_{c}']}"
                for c in OUTCOMES
                if row[f"{s}_{c}"] is not None
            ]
            if solves:
                parts.append("solves " + ", ".join(solves))
            detail = "; ".join(parts)
            label = shorten_packages(s).ljust(width)
            print(f"  {'':>5}  {label}  {detail or 'no metrics stored'}")


def _cmd_validate(args: argparse.Namespace) -> int:
    from ocptune.tuner.validate import format_table, validate_trial

    study = _open_study(args.study, args.storage)
    _fetch_packages(args, study, required=True)
    kwargs: dict[str, Any] = {"sim_time": args.sim_time}
    if args.scenarios is not None:
        kwargs["scenarios"] = tuple(s.strip() for s in args.scenarios.split(",") if s.strip())
    try:
        result = validate_trial(study, args.trial, **kwargs)
    except (ImportError, FmuBuildError) as exc:
        logger.debug("plant unavailable", exc_info=True)
        return _env_error(f"a plant of the validation scenarios cannot be started: {exc}")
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

A problem package given to --scenarios (a directory with ocptune.toml, or a .zip) is
checked in full first (nothing is stored for an invalid one: the error names its file and
field), then stored in the artifact store as package-<sha256> and named package:<sha256> in
the study's spec: workers fetch it from there into their package cache ($OCPTUNE_CACHE,
else ~/.cache/ocptune), so they need the same --artifacts directory, not the package's
path. The same files give the same name: `tune` with the same path resumes the study.

--enqueue FILE evaluates known configurations first — the seed's MS* grid, the controller
a user runs today — before the sampler's own: FILE is a JSON list of objects such as
  [{{"n_nodes": 1, "borders": [0, 0.6, 2.1, 4.6]}}, {{"n_nodes": 2, "lengths": [0.6, 1.5, 2.5]}}]
(borders [s] from 0, or interval lengths [s]; "solver" too if --solvers searches them), the
format of the HTTP API's "enqueue". Each must lie in the study's search space (the error
names the entry and the bound); they take budget like any other trial. A resumed study
enqueues only those it has no trial of yet: the same command again adds nothing.

--constraints completes an infeasible candidate (fallbacks beyond the allowed share, plant
checks beyond their limit) with its constraint values instead of pruning it, so the
sampler learns where the feasible region ends; `ocptune report` counts them and leaves
them out of the Pareto front.

--short-time SECONDS stops a candidate after its first SECONDS on every scenario if a trial
of the current Pareto front was better on its own first SECONDS, in both objectives, by more
than --short-margin (default 5 %): the trial is pruned as dominated; otherwise its closed
loops go on from there, so a kept candidate costs nothing extra (bench/README.md
"Samplers": on the OOS bench it stopped a third of the candidates, none a Pareto trial, in
0.83x the evaluation time).

exit status:
  0  the budget is met (or the rest runs in workers elsewhere)
  1  the workers stopped early: trials failed repeatedly (the log has the tracebacks); or
     the storage is out of reach (down, refusing, no such database; during the study:
     after --storage-retry seconds of retrying)
  2  bad input: malformed or inconsistent options, unknown scenario, a study of that name
     with another spec, an unusable storage URL, a database of another application (its
     tables but no study schema: see --force); or the FMU plant cannot be provided
     (--plant rk4 runs without it)
  130, 143  interrupted by SIGINT (Ctrl-C), SIGTERM: every worker stopped, their running
     trials are FAIL "interrupted" and retried when the study is resumed

examples:
  ocptune tune --study quick --scenarios pendulum1 --sim-time 0.2 --trials 20 --workers 2
  ocptune tune --study oos --storage sqlite:///studies.db --scenarios oos_tracking,oos_hybrid \\
      --plant rk4 --sim-time 30 --trials 200 --workers 4 --json
  ocptune tune --study oos --storage sqlite:///studies.db      # resume it
  ocptune tune --study cartpole --scenarios examples/cartpole/ --trials 20
  ocptune tune --study big --storage postgresql://user@db:5432/ocptune \\
      --artifacts /shared/ocptune-artifacts --nodes 1,2 --intervals 1,5 --solvers fatrop,sqp

scenarios: {", ".join(SCENARIOS)}
solvers:   {", ".join(SOLVERS)}
"""

_WORKER_EPILOG = """\
The worker loads the study's spec and baseline from the storage, measures its own baseline
once (J1 is normalised on the machine that ran the trial) and evaluates trials until the
study's budget is met; started on a study whose budget is met it exits at once. A study
created without a baseline (it shows "waiting") has it measured by the first worker that
takes it, and stored for the others. Before each trial the worker reads the study's state:
it claims nothing from a paused or stopped study (with --study it then exits). Start as
many as you like, on as many machines as share the storage (and --artifacts directory).

A study of problem packages (package:<sha256> scenarios) needs nothing of the machine
that submitted it: the worker fetches each package from the artifact store (--artifacts,
the study's) into its package cache ($OCPTUNE_CACHE, else ~/.cache/ocptune) before it
builds the scenarios.

Without --study the worker serves the queue: every study in the storage that is running
or waiting and below its budget, the oldest first, one at a time; it moves on when a study
is done, paused or stopped, and waits (1 s, doubling to 30 s) while there is nothing to
do: for ever, or until idle for --idle-exit seconds.

exit status:
  0  the budget is met, or --max-trials were evaluated, or the study is paused or
     stopped; without --study: idle for --idle-exit seconds, or --max-trials evaluated
  1  the worker stopped early: trials failed repeatedly, or it could not measure a
     waiting study's baseline (the log has the tracebacks); or the storage is out of
     reach (down, refusing, no such database; once it had it: after --storage-retry
     seconds of retrying)
  2  bad input: unknown study, an unusable storage URL, a problem package of the study
     that is not in --artifacts (without --study such a study is left to other workers)
  130, 143  interrupted by SIGINT (Ctrl-C), SIGTERM: the running trial is FAIL
     "interrupted" and enqueued again

examples:
  ocptune worker --study oos --storage postgresql://user@db:5432/ocptune \\
      --artifacts /shared/ocptune-artifacts
  ocptune worker --study quick --storage sqlite:///ocptune.db --max-trials 5 --json
  ocptune worker --storage postgresql://user@db:5432/ocptune --idle-exit 600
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
    _add_storage(tune)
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
    tune.add_argument(
        "--force",
        action="store_true",
        help="create the study's tables also in a database that holds other tables (by "
        "default refused: it is likely another application's database)",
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
        help="bounds of each interval length [s] [derived from the scenarios: Δt to 5 T_b, T_b "
        f"the baseline's horizon; on the OOS servicer {_csv(space.length_bounds)}, the seed's]",
    )
    group.add_argument(
        "--horizon-bounds",
        metavar="MIN,MAX",
        help="bounds of the horizon, the sum of the lengths [s] [derived: T_b/2 to 8 T_b; on the "
        f"OOS servicer {_csv(space.horizon_bounds)}]",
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
        help="comma-separated scenarios, or problem packages (a directory with ocptune.toml, "
        "or a .zip of one: stored in the study's artifact store and named package:<sha256>); "
        f"J1, J2 are means over them [{_csv(spec.scenarios)}]",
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
        help="solve time of J1: CPU or wall-clock time, or calibrated: each solve's CPU time "
        "over a fixed baseline solve run right after it, so that a shared machine's speed "
        f"changes cancel (one more solve per step) [{spec.clock}]",
    )
    group.add_argument("--seed", type=int, metavar="N", help=f"TPE sampler seed [{spec.seed}]")
    group.add_argument(
        "--constraints",
        action="store_const",
        const=True,
        default=None,
        help="complete infeasible candidates with their constraint values (fallback share, "
        "plant-check violation) for the sampler to learn from [off: they are pruned]",
    )
    group.add_argument(
        "--short-time",
        type=float,
        metavar="SECONDS",
        help="multi-fidelity: stop a candidate after its first SECONDS if the front's short "
        "runs dominate it by --short-margin; shorter than --sim-time [off]",
    )
    group.add_argument(
        "--short-margin",
        type=float,
        metavar="SHARE",
        help=f"margin of --short-time's rule: the front's short-run objectives × (1 + SHARE) "
        f"[{spec.short_margin:g}]",
    )
    group.add_argument(
        "--no-stop-early",
        dest="stop_early",
        action="store_false",
        default=None,
        help="simulate an infeasible candidate to the end before pruning it [off: a closed "
        "loop ends at the fallback or plant check that decides its verdict; the "
        "verdict is the same]",
    )
    add_jit(group, default=None)
    tune.add_argument(
        "--enqueue",
        metavar="FILE",
        type=Path,
        help='JSON list of configurations evaluated first, e.g. [{"n_nodes": 1, '
        '"borders": [0, 0.6, 2.1, 4.6]}] (see below)',
    )
    _add_fault_options(tune)
    tune.add_argument(
        "--json", action="store_true", help="print one JSON object instead of the summary"
    )
    add_no_progress(tune)
    tune.set_defaults(handler=_cmd_tune)


def _read_enqueue(path: Path | None) -> list[dict[str, Any]]:
    """The configurations of ``--enqueue FILE`` (their syntax only: create_study checks
    each against the study's space and names the entry that does not fit)."""
    if path is None:
        return []
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise UsageError(f"`--enqueue {path}` cannot be read: {exc}.") from None
    try:
        data = json.loads(text)
    except json.JSONDecodeError as exc:
        raise UsageError(
            f"`--enqueue {path}` is not JSON: {exc.msg} at line {exc.lineno}, column {exc.colno}."
        ) from None
    except RecursionError:  # json parses nested lists recursively (issue 26, item 8)
        raise UsageError(f"`--enqueue {path}` nests its JSON too deep to read.") from None
    example = '[{"n_nodes": 1, "borders": [0, 0.6, 2.1, 4.6]}]'
    if not isinstance(data, list) or not data:
        raise UsageError(
            f"`--enqueue {path}` must hold a non-empty JSON list of configurations such as "
            f"{example}, but holds {type(data).__name__ if data else data!r}."
        )
    for i, entry in enumerate(data):
        if not isinstance(entry, dict):
            raise UsageError(
                f"`--enqueue {path}`: entry {i} must be an object such as "
                f'{{"n_nodes": 1, "lengths": [0.6, 1.5, 2.5]}}, but got {entry!r}.'
            )
    return data


def _add_worker(commands: Any) -> None:
    worker = commands.add_parser(
        "worker",
        help="evaluate trials of a study (or of every study waiting for work) in the storage",
        description=_fill(
            "Join study NAME (created by `ocptune tune` or an API) in the storage at URL and "
            "evaluate its trials until the study's budget is met, together with any other "
            "workers; without --study, serve every running study of the storage, oldest "
            "first. Print what this worker did and the studies' counts."
        ),
        epilog=_WORKER_EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    worker.add_argument(
        "--study", metavar="NAME", help="study name (default: serve the queue of studies)"
    )
    worker.add_argument(
        "--storage",
        metavar="URL",
        help=f"SQLAlchemy URL of the study database, the one every worker shares (default: "
        f"${STORAGE_ENV}; one of the two is required)",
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
        "--idle-exit",
        type=float,
        metavar="SECONDS",
        help="without --study: exit after finding nothing to do for SECONDS (default: wait "
        "for work for ever)",
    )
    worker.add_argument(
        "--worker-seed",
        type=int,
        metavar="N",
        help="offset of this worker's sampler seed (default: the process id); every "
        "concurrent worker needs its own",
    )
    _add_fault_options(worker)
    worker.add_argument(
        "--json", action="store_true", help="print one JSON object instead of the summary"
    )
    worker.set_defaults(handler=_cmd_worker)


def _add_fault_options(parser: Any) -> None:
    """``--trial-timeout`` and ``--storage-retry`` of ``tune`` and ``worker``."""
    parser.add_argument(
        "--trial-timeout",
        type=float,
        metavar="SECONDS",
        help="end a trial that runs longer (FAIL 'timed out after N s', retried once) "
        "[30 × the baseline's closed-loop time, at least 60 s]",
    )
    parser.add_argument(
        "--storage-retry",
        type=float,
        default=600.0,
        metavar="SECONDS",
        help="keep retrying the storage this long when it is unreachable before giving up "
        "(default: %(default)g)",
    )
    parser.add_argument(
        "--heartbeat-interval",
        type=int,
        metavar="SECONDS",
        help=f"seconds between the heartbeats a running trial records "
        f"[{DEFAULT_HEARTBEAT_INTERVAL}]",
    )
    parser.add_argument(
        "--grace-period",
        type=int,
        metavar="SECONDS",
        help="a RUNNING trial whose heartbeat is older than this is taken for a dead "
        f"worker's: FAILed and its parameters retried, once [{DEFAULT_GRACE_PERIOD}; more "
        "than --heartbeat-interval]",
    )


def _fault_kwargs(args: argparse.Namespace) -> dict[str, Any]:
    if args.trial_timeout is not None and not (
        math.isfinite(args.trial_timeout) and args.trial_timeout > 0
    ):
        raise UsageError(f"`--trial-timeout > 0` must hold, but got {args.trial_timeout}.")
    if not (math.isfinite(args.storage_retry) and args.storage_retry >= 0):
        raise UsageError(f"`--storage-retry >= 0` must hold, but got {args.storage_retry}.")
    out: dict[str, Any] = {
        "trial_timeout": "auto" if args.trial_timeout is None else args.trial_timeout,
        "storage_retry": args.storage_retry,
    }
    beats = {
        key: getattr(args, key)
        for key in ("heartbeat_interval", "grace_period")
        if getattr(args, key, None) is not None
    }
    if beats:
        heartbeat = beats.get("heartbeat_interval", DEFAULT_HEARTBEAT_INTERVAL)
        grace = beats.get("grace_period", DEFAULT_GRACE_PERIOD)
        if heartbeat < 1:
            raise UsageError(f"`--heartbeat-interval >= 1` must hold, but got {heartbeat}.")
        if not grace > heartbeat:
            raise UsageError(
                "`--grace-period > --heartbeat-interval` must hold (else live trials are "
                f"taken for stale), but got {grace} and {heartbeat}."
            )
        out["storage_options"] = {"heartbeat_interval": heartbeat, "grace_period": grace}
    return out


def _csv(values: Sequence[Any]) -> str:
    return ",".join(f"{v:g}" if isinstance(v, float) else str(v) for v in values)


def _parse_csv(text: str, flag: str, kind: type, example: str, count: int | None = None) -> tuple:
    parts = [p.strip() for p in text.split(",")]
    expected = f"{count} comma-separated" if count else "comma-separated"
    what = "integers" if kind is int else "numbers" if kind is float else "names"
    bad = UsageError(f"`{flag}` must be {expected} {what} such as {example}, but got {text!r}.")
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
        raise UsageError(f"`--trials >= 1` must hold, but got {args.trials}.")
    if args.sim_time is not None and not (math.isfinite(args.sim_time) and args.sim_time > 0):
        raise UsageError(f"`--sim-time > 0` must hold, but got {args.sim_time}.")
    space: dict[str, Any] = {}
    if args.nodes is not None:
        space["nodes"] = _parse_csv(args.nodes, "--nodes", int, "1,2")
    if args.intervals is not None:
        intervals = _parse_csv(args.intervals, "--intervals", int, "1,5")
        if len(intervals) > 2:
            raise UsageError(
                f"`--intervals` must be MIN,MAX (or one number) such as 1,5, but got "
                f"{args.intervals!r}."
            )
        space["intervals"] = (intervals[0], intervals[-1])
    if args.length_bounds is not None:
        space["length_bounds"] = _parse_csv(
            args.length_bounds, "--length-bounds", float, "0.1,5", 2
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
            if not name.startswith(PACKAGE_PREFIX):  # those are fetched from the storage
                # an unknown name fails here, listing the valid ones; a package path is
                # checked in full (PackageError) before anything is stored
                get_scenario(name)
    for flag, key in (("sim_time", "sim_time"), ("clock", "clock"), ("trials", "n_trials")):
        if getattr(args, flag) is not None:
            changes[key] = getattr(args, flag)
    if args.seed is not None:
        changes["seed"] = args.seed
    if getattr(args, "constraints", None) is not None:
        changes["constraints"] = args.constraints
    for key in ("short_time", "short_margin"):
        if getattr(args, key, None) is not None:
            value = getattr(args, key)
            if not math.isfinite(value):
                raise UsageError(f"`--{key.replace('_', '-')}` must be finite, but got {value}.")
            changes[key] = value
    if getattr(args, "stop_early", None) is not None:
        changes["stop_early"] = args.stop_early
    if args.jit is not None:
        changes["jit"] = jit_option(args.jit)
    return changes, space


def _tune_spec(
    args: argparse.Namespace,
    base: StudySpec,
    *,
    new: bool = False,
    scenarios: Sequence[str] | None = None,
) -> StudySpec:
    """``base`` (a stored spec, or the defaults of a ``new`` study) changed by the options;
    a new study's space bounds not given are derived from its scenarios
    (:func:`tuner.space.derive_space`). ``scenarios``: ``--scenarios`` with each package
    path replaced by its published name (:func:`_publish_packages`)."""
    changes, space = _spec_changes(args)
    if scenarios is not None:
        changes["scenarios"] = tuple(scenarios)
    scenarios = changes.get("scenarios", base.scenarios)
    if args.plant is not None:
        changes["scenario_options"] = _plant_options(scenarios, args.plant)
    elif "scenarios" in changes:
        changes["scenario_options"] = {
            k: v for k, v in base.scenario_options.items() if k in scenarios
        }
    if new:
        options = changes.get("scenario_options", base.scenario_options)
        changes["space"] = derive_space(scenarios, options, {**_space_fields(base.space), **space})
    elif space:
        changes["space"] = dataclasses.replace(base.space, **space)
    return dataclasses.replace(base, **changes)


def _publish_packages(args: argparse.Namespace) -> tuple[str, ...] | None:
    """``--scenarios`` with every problem package path stored in the study's artifact store
    and replaced by its name ``package:<sha256>`` (:func:`tuner.packages.publish_names`;
    ``package:`` names are fetched, proving the store holds them); None without
    ``--scenarios``. The same files give the same name, so a resumed study's spec is
    equal. Only called once the packages passed their full check."""
    if args.scenarios is None:
        return None
    names = _parse_csv(args.scenarios, "--scenarios", str, "oos_tracking,oos_hybrid")
    if not any(is_package_name(n) for n in names):
        return names
    from ocptune.sim.scenarios import package_of
    from ocptune.storage import artifact_store, resolve_url
    from ocptune.tuner.packages import publish_names

    for name in names:
        if is_package_name(name) and not name.startswith(PACKAGE_PREFIX):
            # the last check before anything is stored: the plant is built once (an FMU
            # that does not instantiate is a PackageError naming [plant] fmu)
            pkg = package_of(name)
            pkg.check_plant(args.plant if args.plant in pkg.plant_choices else None)

    store = artifact_store(args.artifacts, url=resolve_url(args.storage))
    published = publish_names(store, names)
    for path, name in zip(names, published, strict=True):
        if path != name:
            logger.info("problem package %s stored as %s", path, name)
    return published


def _space_fields(space: SearchSpace) -> dict[str, Any]:
    """The fields of ``space`` that are not bounds (those a new study derives)."""
    return {"nodes": space.nodes, "intervals": space.intervals, "solvers": space.solvers}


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
        raise UsageError(
            f"`--plant` is only for scenarios with a choice of plant, and none of "
            f"{', '.join(scenarios)} has one; run without it."
        )
    return options


def _cmd_tune(args: argparse.Namespace) -> int:
    import optuna

    from ocptune.tuner.runner import existing_spec, tune

    if args.workers < 1:
        raise UsageError(f"`--workers >= 1` must hold, but got {args.workers}.")
    _spec_changes(args)  # malformed options fail before the storage is opened
    enqueue = _read_enqueue(args.enqueue)
    faults = _fault_kwargs(args)
    optuna.logging.set_verbosity(logging.WARNING)  # tuner.worker logs each trial
    progress = sys.stderr.isatty() and not args.no_progress and not args.json
    try:
        # options change the stored spec of an existing study: equal means resume, and
        # tune() names the fields that differ
        stored = existing_spec(args.study, args.storage)
        # package paths become package:<sha256> names, stored with the study's artifacts
        # (the spec of a study never holds a path of this machine)
        scenarios = _publish_packages(args)
        spec = (
            _tune_spec(args, stored, scenarios=scenarios)
            if stored is not None
            else _tune_spec(args, StudySpec(), new=True, scenarios=scenarios)
        )
        summary = tune(
            args.study,
            args.storage,
            spec,
            workers=args.workers,
            artifact_dir=args.artifacts,
            progress=progress,
            force=args.force,
            enqueue=enqueue,
            **faults,
        )
    except (ImportError, FmuBuildError) as exc:
        logger.debug("plant unavailable", exc_info=True)
        return _env_error(
            f"a plant of the study's scenarios cannot be started: {_sentence(exc)} Use "
            "`--plant rk4` to run without the FMU."
        )
    if args.json:
        print(json.dumps(_finite_or_none(summary), indent=2))
    else:
        _print_tune(summary)
    stopped = any(w.get("gave_up") for w in summary["workers"])
    return _EXIT_STOPPED if stopped and not summary["budget_met"] else EXIT_OK


def _cmd_worker(args: argparse.Namespace) -> int:
    import optuna

    from ocptune.storage import make_storage
    from ocptune.tuner.runner import summarize_study
    from ocptune.tuner.study import load_study
    from ocptune.tuner.worker import run_worker

    if args.storage is None:
        raise UsageError(
            f"`--storage URL` is required (or set {STORAGE_ENV}): a worker joins the study "
            "database its other workers share, e.g. postgresql://user@db:5432/ocptune."
        )
    if args.max_trials is not None and args.max_trials < 1:
        raise UsageError(f"`--max-trials >= 1` must hold, but got {args.max_trials}.")
    if args.idle_exit is not None:
        if args.study is not None:
            raise UsageError(
                "`--idle-exit` is for a worker without --study (one that serves the queue); "
                f"a worker of one study exits when its budget is met, but got --study "
                f"{args.study} --idle-exit {args.idle_exit:g}."
            )
        if not (math.isfinite(args.idle_exit) and args.idle_exit >= 0):
            raise UsageError(f"`--idle-exit >= 0` must hold, but got {args.idle_exit}.")
    faults = _fault_kwargs(args)
    optuna.logging.set_verbosity(logging.WARNING)
    try:
        report = run_worker(
            args.study,
            args.storage,
            artifact_dir=args.artifacts,
            worker_seed=args.worker_seed,
            stop_after=args.max_trials,
            idle_exit=args.idle_exit,
            **faults,
        )
        if args.study is None:
            summary: dict[str, Any] = {"worker": report.as_dict()}
        else:
            study = load_study(args.study, make_storage(args.storage), worker_seed=0)
            summary = {**summarize_study(study), "worker": report.as_dict()}
    except (ImportError, FmuBuildError) as exc:
        logger.debug("plant unavailable", exc_info=True)
        return _env_error(f"a plant of the study's scenarios cannot be started: {_sentence(exc)}")
    if args.json:
        print(json.dumps(_finite_or_none(summary), indent=2))
    elif args.study is None:
        _print_queue_worker(summary["worker"])
    else:
        _print_worker(summary)
    if args.study is None:
        return EXIT_OK  # a study it gave up on is left to other workers (logged, reported)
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
            + ("" if summary["budget_met"] else " — budget not met")
            + (
                f"; the study is {summary['state']}"
                if summary.get("state") in ("waiting", "paused", "stopped")
                else ""
            ),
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


def _scenario_label(name: str) -> str:
    """A scenario as a table shows it: a problem package by its own name and short
    checksum, ``cartpole (package:504d8bf8cc14)`` (read from this machine's cache)."""
    if not name.startswith(PACKAGE_PREFIX):
        return name
    from ocptune.sim.problems import installed, validate_static

    root = installed(name[len(PACKAGE_PREFIX) :])
    short = shorten_packages(name)
    if root is None:
        return short
    try:
        return f"{validate_static(root).name} ({short})"
    except InvalidScenarioError:
        return short


def _space_line(space: dict[str, Any]) -> str:
    """The search space in one line: ``N_l 1,2; N_int 1..5; lengths 0.05..1 s; ...``."""
    lo, hi = space["intervals"]
    text = (
        f"N_l {_csv(space['nodes'])}; N_int {lo}..{hi}; interval lengths "
        f"{space['length_bounds'][0]:g}..{space['length_bounds'][1]:g} s; horizon "
        f"{space['horizon_bounds'][0]:g}..{space['horizon_bounds'][1]:g} s"
    )
    if space.get("solvers"):
        text += f"; solvers {_csv(space['solvers'])}"
    return text


def _print_tune(summary: dict[str, Any]) -> None:
    lines = [
        (
            "study",
            f"{summary['study']} ({'created' if summary['created'] else 'resumed'}) in "
            f"{summary['storage']}",
        ),
        ("scenarios", ", ".join(_scenario_label(n) for n in summary["scenarios"])),
        ("space", _space_line(summary["space"])),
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


def _print_queue_worker(w: dict[str, Any]) -> None:
    print(
        f"this worker  {w['evaluated']} trials ({w['completed']} complete, {w['pruned']} "
        f"pruned, {w['failed']} failed) of {len(w['served'])} studies in {w['seconds']:.1f} s; "
        f"stopped: {w['stop_reason']}"
    )
    for r in w["served"]:
        measured = "; measured the baseline" if r["baseline_measured"] else ""
        print(
            f"  {r['study']}: {r['evaluated']} trials ({r['completed']} complete, "
            f"{r['pruned']} pruned, {r['failed']} failed){measured}; left it: "
            f"{r['stop_reason']}"
        )


def register(commands: Any) -> None:
    """Add the ``report``, ``validate``, ``tune`` and ``worker`` subparsers to ``commands``."""
    _add_report(commands)
    _add_validate(commands)
    _add_tune(commands)
    _add_worker(commands)
