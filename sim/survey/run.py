"""The survey end to end: alignment, closed-loop tasks, table, figures, findings.

:func:`run_survey` (what ``ocptune survey`` calls):

1. validates every name (scenarios, configuration codes, methods, solvers) before any work;
2. per scenario and configuration, the open-loop alignment (seed 3.2.1, :func:`align`) once,
   stored in ``DIR/<scenario>/alignment.json`` (and ``alignment.csv``/``.md``); a stored one
   is reused;
3. one task per method × solver × configuration (:mod:`.closed_loop`), plus the LGR-LOC*
   grids of seed table 3.5 when ``lgr_loc_star`` is among the methods; tasks whose record is
   stored already are skipped (``DIR/<scenario>/tasks/``), the others run in ``workers``
   processes (``spawn``, :mod:`._pool`), each writing its record atomically when done, so
   an interrupted survey resumes where it stopped; a task that exceeds ``task_timeout``
   (a solve that never returns) has its process killed and is stored as failed;
4. ``results.csv`` and ``summary.md`` over every scenario in ``DIR``, the figures per scenario
   (``DIR/<scenario>/solve_times.png``, ``q95_over_n.png``, ``cost.png``,
   ``lgr_loc_star.png``) and, with two scenarios in ``DIR``, ``models.png``; figures and
   tables are rewritten only when their bytes change, so a resumed survey with nothing new
   touches no file.

Each scenario is aligned on its own model (the seed took pendulum3's node counts for
pendulum1 in 3.3.5; here a user's model gets its own). Cost, measured 2026-12-15 on the
shared 2-core machine (``--jit off``, 1 worker; ``ocptune survey --scenario pendulum3
--configs 0110,0330 --solvers fatrop,ipopt --n-cl 2 --sim-time 0.5 --n-align 2 --jit off
--out DIR``): 244 s, of which the alignments 22 s (0110) and 84 s (0330) and the 36 tasks
138 s, MS-RK4 and HS of 0330 the longest (23 s, 13 s).
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

from ocptune.mpc import check_solver, get_method
from ocptune.sim.errors import InvalidScenarioError
from ocptune.sim.scenarios import get_scenario
from ocptune.sim.survey import store
from ocptune.sim.survey._pool import JobFailure, SurveyWorkerError, run_jobs
from ocptune.sim.survey.closed_loop import (
    LGR_LOC_STAR,
    RECORD_FORMAT,
    SurveyTask,
    disc_to_dict,
    failure_record,
    lgr_loc_star_discretization,
    run_task,
)

__all__ = [
    "DEFAULT_CONFIGS",
    "DEFAULT_SOLVERS",
    "DEFAULT_TASK_TIMEOUT",
    "SurveyReport",
    "SurveyWorkerError",
    "check_names",
    "default_methods",
    "plan_tasks",
    "run_survey",
]

logger = logging.getLogger(__name__)

DEFAULT_CONFIGS: tuple[str, ...] = ("0110", "0330", "0550")
DEFAULT_SOLVERS: tuple[str, ...] = ("fatrop", "ipopt", "sqp")
#: initial states of the open-loop alignment (seed 3.3.1: N_OL,init = 5)
ALIGN_INITIAL = 5
#: seconds an alignment or a task may take (``--task-timeout``): the longest tasks of a
#: pendulum3 survey took 213-229 s (0110 MS-RK4, 10 closed loops of 2 s, 2026-12-15), so
#: the limit ends only a solve that never returns, at 30 min of one worker's time
DEFAULT_TASK_TIMEOUT = 1800.0


def default_methods() -> tuple[str, ...]:
    """The seed's table 3.3 methods and LGR-LOC* (seed 3.4)."""
    from ocptune.sim.survey.alignment import SURVEY_METHODS

    return (*SURVEY_METHODS, LGR_LOC_STAR)


@dataclass(kw_only=True)
class SurveyReport:
    """What :func:`run_survey` did (``--json`` prints :meth:`as_dict`)."""

    out: Path
    scenarios: tuple[str, ...]
    tasks_total: int = 0
    tasks_skipped: int = 0
    tasks_run: int = 0
    tasks_failed: int = 0
    alignments_computed: int = 0
    alignments_reused: int = 0
    alignments_failed: list[str] = field(default_factory=list)
    files: list[Path] = field(default_factory=list)
    wall_time_s: float = 0.0

    def as_dict(self) -> dict[str, Any]:
        return {
            "out": str(self.out),
            "scenarios": list(self.scenarios),
            "tasks_total": self.tasks_total,
            "tasks_skipped": self.tasks_skipped,
            "tasks_run": self.tasks_run,
            "tasks_failed": self.tasks_failed,
            "alignments_computed": self.alignments_computed,
            "alignments_reused": self.alignments_reused,
            "alignments_failed": list(self.alignments_failed),
            "files": [str(p) for p in self.files],
            "wall_time_s": self.wall_time_s,
        }


def check_names(
    scenarios: Sequence[str], configs: Sequence[str], methods: Sequence[str], solvers: Sequence[str]
) -> None:
    """Refuse an unknown scenario, configuration code, method or solver, or one given twice
    (:class:`InvalidScenarioError`, or the registries' own errors, naming the value)."""
    from ocptune.sim.survey.alignment import SURVEY_METHODS, parse_config

    for label, values in (
        ("scenario", scenarios),
        ("config", configs),
        ("method", methods),
        ("solver", solvers),
    ):
        if not values:
            raise InvalidScenarioError(f"Give at least one {label}.")
        dup = sorted({v for v in values if list(values).count(v) > 1})
        if dup:
            raise InvalidScenarioError(f"The {label}s {dup} are given more than once.")
    for s in scenarios:
        get_scenario(s)
    for c in configs:
        parse_config(c)
    allowed = (*SURVEY_METHODS, LGR_LOC_STAR)
    for m in methods:
        get_method(m)
        if m not in allowed:
            raise InvalidScenarioError(
                f"Method {m!r} is not one the survey compares; choose from {', '.join(allowed)}."
            )
    for s in solvers:
        check_solver(s)


def alignment_key(code: str, n_initial: int, seed: int) -> str:
    """The key of an alignment in ``alignment.json``: what changes its result."""
    return f"{code} n_initial={n_initial} seed={seed}"


def _align_job(
    scenario: str, code: str, methods: tuple[str, ...], n_initial: int, seed: int
) -> tuple[list[dict[str, Any]], float]:
    from ocptune.sim.survey.alignment import align, parse_config

    t0 = time.perf_counter()
    rows = align(
        get_scenario(scenario), parse_config(code), methods, n_initial=n_initial, seed=seed
    )
    return [store.alignment_to_dict(r) for r in rows], time.perf_counter() - t0


def _task_job(task: SurveyTask, out: str) -> dict[str, Any]:
    record = run_task(task)
    store.save_task(Path(out), task, record)
    return record


def plan_tasks(
    scenario: str,
    configs: Sequence[str],
    methods: Sequence[str],
    solvers: Sequence[str],
    alignments: dict[str, list[Any]],
    *,
    n_cl: int,
    seed: int,
    sim_time: float,
    jit: bool | str = "auto",
) -> list[SurveyTask]:
    """The tasks of one scenario: every method × solver × configuration.

    A method's grid is its alignment's (``alignments[code]``), with the MPC's sampling
    period ``T/(N^MS − 1)`` as control period (the alignment solves its open-loop NLPs
    with a tenth of it, so no input is tied there; the closed loop ties the inputs inside
    the first period, seed eq. 3.9). LGR-LOC* takes the grid of seed table 3.5.
    """
    from ocptune.sim.survey.alignment import parse_config

    tasks = []
    for code in configs:
        cfg = parse_config(code)
        dt = cfg.control_period
        rows = {r.method: r for r in alignments.get(code, [])}
        for method in methods:
            if method == LGR_LOC_STAR:
                disc = lgr_loc_star_discretization(cfg.horizon, dt)
                n_nodes = (len(disc.borders) - 1) * int(disc.n_nodes or 0)
            else:
                row = rows.get(method)
                if row is None:
                    raise InvalidScenarioError(
                        f"The alignment of {scenario} {code} has no row for {method!r}."
                    )
                disc = replace(row.discretization, control_period=dt)
                n_nodes = int(row.n_nodes)
            for solver in solvers:
                tasks.append(
                    SurveyTask(
                        scenario=scenario,
                        config=code,
                        method=method,
                        solver=solver,
                        n_nodes=n_nodes,
                        discretization=disc_to_dict(disc),
                        n_cl=n_cl,
                        seed=seed,
                        sim_time=float(sim_time),
                        jit=jit,
                    )
                )
    return tasks


def _stored_records(out: Path, skip: Iterable[str]) -> list[dict[str, Any]]:
    """Task records of the scenarios in ``out`` that this run does not cover."""
    import json

    records = []
    skip = set(skip)
    for path in sorted(Path(out).glob("*/tasks/*.json")):
        if path.parent.parent.name in skip:
            continue
        try:
            data = json.loads(path.read_text(encoding="utf-8"))
        except (OSError, ValueError):
            continue
        if isinstance(data, dict) and data.get("format") == RECORD_FORMAT and "task" in data:
            records.append(data)
    return records


def run_survey(
    scenarios: Sequence[str],
    *,
    out: Path,
    configs: Sequence[str] = DEFAULT_CONFIGS,
    methods: Sequence[str] | None = None,
    solvers: Sequence[str] = DEFAULT_SOLVERS,
    n_cl: int = 10,
    sim_time: float = 2.0,
    workers: int = 1,
    seed: int = 0,
    n_align: int = ALIGN_INITIAL,
    jit: bool | str = "auto",
    task_timeout: float | None = DEFAULT_TASK_TIMEOUT,
    progress: bool = False,
    echo: Callable[[str], None] | None = None,
) -> SurveyReport:
    """Run (or resume) the survey into ``out``; see the module docstring.

    Parameters
    ----------
    scenarios : sequence of str
        Registered scenarios (``pendulum3``, ``pendulum1``, a user's own).
    configs : sequence of str
        Configuration codes (seed table 3.2: ``"0110"`` is T = 0.1 s, N^MS = 10).
    methods : sequence of str, optional
        Default: the eight methods of seed table 3.3 and ``lgr_loc_star``.
    solvers : sequence of str
        Every method runs on each.
    n_cl : int
        Closed loops per task, from initial states sampled in the terminal region.
    sim_time : float
        Simulated time of each closed loop [s] (seed: 2).
    workers : int
        Processes the alignments and tasks run in (1: in this process).
    seed : int
        Seed of the closed loops' and the alignment's initial states.
    n_align : int
        Initial states of the alignment (seed: 5).
    jit : bool or "auto"
        Compile the NLPs' functions (:class:`ocptune.mpc.SolverOptions`).
    task_timeout : float or None
        Seconds an alignment or a task may take before its process is killed (a solve
        that never returns, see :mod:`._pool`): the task is stored as failed with
        ``"timed out after N s"`` and a later survey with a longer limit computes it
        again; a timed-out alignment leaves its configuration out. ``None``: no limit
        (with one worker the jobs then run in this process).
    progress : bool
        Progress bars (tqdm) on stderr; otherwise ``echo`` gets one line per task.
    echo : callable, optional
        Receives the survey's lines (what was skipped, each task's end).
    """
    t_start = time.perf_counter()
    methods = default_methods() if methods is None else tuple(methods)
    scenarios, configs, solvers = tuple(scenarios), tuple(configs), tuple(solvers)
    check_names(scenarios, configs, methods, solvers)
    if n_cl < 1:
        raise InvalidScenarioError(f"`n_cl >= 1` must hold, but got {n_cl=}.")
    if not sim_time > 0:
        raise InvalidScenarioError(f"`sim_time > 0` must hold, but got {sim_time=}.")
    if workers < 1:
        raise InvalidScenarioError(f"`workers >= 1` must hold, but got {workers=}.")
    if task_timeout is not None and not task_timeout > 0:
        raise InvalidScenarioError(f"`task_timeout > 0` must hold, but got {task_timeout=}.")
    say = echo if echo is not None else (lambda text: logger.info("%s", text))
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    report = SurveyReport(out=out, scenarios=scenarios)
    aligned = tuple(m for m in methods if m != LGR_LOC_STAR)

    # 1. alignments
    alignments: dict[str, dict[str, list[Any]]] = {s: {} for s in scenarios}
    jobs = []
    for s in scenarios:
        for code in configs:
            rows = store.load_alignment(out, s, alignment_key(code, n_align, seed))
            if rows is not None and {r.method for r in rows} >= set(aligned):
                alignments[s][code] = rows
                report.alignments_reused += 1
            elif aligned:
                jobs.append((_align_job, (s, code, aligned, n_align, seed), f"{s}/{code}"))
    if report.alignments_reused:
        say(f"{report.alignments_reused} alignments stored before: reused")

    def aligned_done(name: str, result: tuple[list[dict[str, Any]], float]) -> None:
        rows, seconds = result
        s, code = name.split("/")
        objs = [store.alignment_from_dict(r) for r in rows]
        alignments[s][code] = objs
        store.save_alignment(out, s, alignment_key(code, n_align, seed), objs)
        report.alignments_computed += 1
        if not progress:
            say(f"aligned {name} in {seconds:.1f} s")

    def aligned_failed(name: str, failure: JobFailure) -> None:
        report.alignments_failed.append(name)
        say(f"alignment {name} {failure.reason}: its configuration is left out")

    run_jobs(
        jobs,
        workers,
        aligned_done,
        aligned_failed,
        timeout=task_timeout,
        progress=progress,
        desc="alignment",
    )
    from ocptune.sim.survey.alignment import write_alignment

    for s in scenarios:
        rows_all = [r for code in configs for r in alignments[s].get(code, [])]
        sdir = store.scenario_dir(out, s)
        fresh = report.alignments_computed or not (sdir / "alignment.csv").exists()
        if rows_all and fresh:  # else they are as written before (a resumed survey)
            report.files += write_alignment(rows_all, sdir)

    # 2. tasks
    tasks = [
        t
        for s in scenarios
        for t in plan_tasks(
            s,
            [c for c in configs if f"{s}/{c}" not in report.alignments_failed],
            methods,
            solvers,
            alignments[s],
            n_cl=n_cl,
            seed=seed,
            sim_time=sim_time,
            jit=jit,
        )
    ]
    records: dict[str, dict[str, Any]] = {}
    todo = []
    for t in tasks:
        rec = store.load_task(out, t, timeout=task_timeout)
        if rec is None:
            todo.append(t)
        else:
            records[f"{t.scenario}/{t.key}"] = rec
    report.tasks_total = len(tasks)
    report.tasks_skipped = len(tasks) - len(todo)
    say(f"{report.tasks_skipped} of {len(tasks)} tasks done before: skipped")
    n_todo = len(todo)

    def task_done(name: str, rec: dict[str, Any]) -> None:
        seconds = float(rec.get("wall_time_s", float("nan")))
        records[name] = rec
        report.tasks_run += 1
        if not rec.get("ok"):
            report.tasks_failed += 1
        if not progress:
            what = "ok" if rec.get("ok") else f"failed: {rec.get('error')}"
            say(f"task {report.tasks_run}/{n_todo} {name}: {what} ({seconds:.1f} s)")

    by_name = {f"{t.scenario}/{t.key}": t for t in todo}

    def task_failed(name: str, failure: JobFailure) -> None:
        task = by_name[name]
        rec = failure_record(task, failure, timeout=task_timeout)
        store.save_task(out, task, rec)
        task_done(name, rec)

    run_jobs(
        [(_task_job, (t, str(out)), name) for name, t in by_name.items()],
        workers,
        task_done,
        task_failed,
        timeout=task_timeout,
        progress=progress,
        desc="closed loops",
    )

    # 3. outputs
    from ocptune.sim.survey import plots, summary

    mine = [records[f"{t.scenario}/{t.key}"] for t in tasks]
    others = _stored_records(out, scenarios)
    every = mine + others
    all_scenarios = list(scenarios) + sorted({r["task"]["scenario"] for r in others})
    rows = summary.results_rows(every)
    report.files.append(summary.write_results_csv(out / "results.csv", rows))
    for s in scenarios:
        report.files += plots.write_scenario_figures(
            [r for r in mine if r["task"]["scenario"] == s], store.scenario_dir(out, s)
        )
    if len(all_scenarios) >= 2:
        report.files += plots.write_models_figure(every, all_scenarios, out / "models.png")
    settings = {
        "scenarios": ", ".join(all_scenarios),
        "configurations": ", ".join(configs),
        "methods": ", ".join(methods),
        "solvers": ", ".join(solvers),
        "N_CL": n_cl,
        "T_sim": f"{sim_time:g} s",
        "seed": seed,
        "alignment initial states": n_align,
    }
    report.files.append(
        summary.write_summary(
            out / "summary.md", rows, all_scenarios, settings=settings, records=every
        )
    )
    report.wall_time_s = time.perf_counter() - t_start
    return report
