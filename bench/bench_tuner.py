"""Study throughput: trials per minute for 1 and 2 local workers, and where a trial's time goes.

Run ``python bench/bench_tuner.py [--trials 20] [--sim-time 20|full] [--plant fmu|rk4]
[--storage sqlite|postgresql] [--pg-url URL] [--json]`` from the repository root (as a
script: see "Timers" below). Each worker count runs a fresh study of the same spec (the
seed's space, ``oos_tracking`` + ``oos_hybrid``) through ``tuner.runner.tune`` and reports:

* trials per minute from the first trial's start to the last trial's end. The study's
  baseline (measured once, at creation) is outside that span; each worker's *own* baseline
  (a worker measures one for J1 before its first candidate) and the building of its
  scenarios are inside it, in the worker's first trial, so the line also gives the rate
  without them (the span less the longest such one-off time of a worker: the workers
  start together). Both worker counts evaluate the same candidates (sampled once with a
  seeded random sampler and enqueued), so the ratio compares equal work — with TPE each
  run would pick other candidates of other cost;
* the 1 → 2 worker scaling ratio (measured, and without the one-off times);
* per trial (medians): its duration in the database (start → complete) split into the
  evaluation — the closed loops, the solver builds the evaluator does lazily for a new
  (scenario, N_l, N_int), and the rest (plant start, metrics; the first trial also the
  worker's baseline and scenarios) — and the **storage overhead**: duration minus the
  whole evaluation, i.e. claiming the trial under the budget lock, sampling, heartbeats,
  writing attributes and the trajectory artifacts, and ``tell``.

Timers: the trial attributes hold the closed-loop time per scenario (``loop_time_s``) but
not how long the evaluation took, so this script wraps ``tuner.objective.Evaluator``'s
``__init__``, ``_solver``, ``run_baseline`` and ``evaluate`` with timers that store their
seconds on the trial (attribute ``bench_seconds``). ``tune`` starts its workers with
``spawn``, and a spawned child runs the parent's main script again (as ``__mp_main__``)
before it starts, so the wrappers reach the workers only when this file is run as the
main script; without them the bench stops with an error.

``--sim-time full`` simulates the whole scenarios (120 s + 150 s per trial) and adds the
time of a 600-trial study with 2 workers (the seed's budget).
"""

from __future__ import annotations

import argparse
import datetime
import functools
import json
import resource
import sys
import tempfile
import time
import uuid
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import optuna
from optuna.trial import FrozenTrial, TrialState

from ocptune.storage import make_storage
from ocptune.tuner.errors import InfeasibleCandidate
from ocptune.tuner.objective import Evaluator
from ocptune.tuner.runner import tune
from ocptune.tuner.spec import StudySpec
from ocptune.tuner.study import create_study

PG_URL = "postgresql://postgres@127.0.0.1:5432/test"
TIMER_ATTR = "bench_seconds"

# ------------------------------------------------------------------------------------------
# Timers (installed at import: see the module docstring)
# ------------------------------------------------------------------------------------------

_clock = {"init": 0.0, "builds": 0.0, "baseline": 0.0}


def _timed(key: str, method: Callable[..., Any]) -> Callable[..., Any]:
    @functools.wraps(method)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        t0 = time.perf_counter()
        try:
            return method(*args, **kwargs)
        finally:
            _clock[key] += time.perf_counter() - t0

    return wrapper


def _timed_evaluate(method: Callable[..., Any]) -> Callable[..., Any]:
    @functools.wraps(method)
    def evaluate(self: Evaluator, *args: Any, **kwargs: Any) -> Any:
        # the Evaluator is built just before its first evaluate (worker.py's lazy property)
        _clock["builds"] = _clock["baseline"] = 0.0
        t0 = time.perf_counter()
        try:
            evaluation = method(self, *args, **kwargs)
        except InfeasibleCandidate as exc:  # pruned: its attrs are stored all the same
            exc.attrs[TIMER_ATTR] = _seconds(time.perf_counter() - t0)
            raise
        evaluation.attrs[TIMER_ATTR] = _seconds(time.perf_counter() - t0)
        return evaluation

    return evaluate


def _seconds(evaluate_s: float) -> dict[str, float]:
    out = {
        "evaluation": evaluate_s + _clock["init"],
        "evaluator_init": _clock["init"],
        "solver_builds": _clock["builds"],
        "baseline": _clock["baseline"],
        # peak resident memory of the evaluating process so far [MiB] (Linux: KiB)
        "max_rss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,
    }
    _clock["init"] = 0.0
    return out


def _install_timers() -> None:
    if getattr(Evaluator.evaluate, "_bench_timer", False):
        return
    Evaluator.__init__ = _timed("init", Evaluator.__init__)  # type: ignore[method-assign]
    Evaluator._solver = _timed("builds", Evaluator._solver)  # type: ignore[method-assign]
    Evaluator.run_baseline = _timed("baseline", Evaluator.run_baseline)  # type: ignore[method-assign]
    Evaluator.evaluate = _timed_evaluate(Evaluator.evaluate)  # type: ignore[method-assign]
    Evaluator.evaluate._bench_timer = True  # type: ignore[attr-defined]


_install_timers()


# ------------------------------------------------------------------------------------------
# One study
# ------------------------------------------------------------------------------------------


def _spec(args: argparse.Namespace) -> StudySpec:
    opts = {"plant": args.plant}
    return StudySpec(
        scenarios=("oos_tracking", "oos_hybrid"),
        scenario_options={"oos_tracking": opts, "oos_hybrid": opts},
        sim_time=args.sim_time,
        n_trials=args.trials,
        seed=1,
    )


def compile_first(spec: StudySpec, n: int) -> dict[str, Any]:
    """Build (and so compile, ``jit="auto"``) every solver the ``n`` candidates need, once,
    in this process: the NLP cache on disk is then warm for every worker of both runs, so
    neither run's trials pay a first-use compile and the two compare. What it cost is the
    one-off time of a first study on a machine."""
    ev = Evaluator(spec)
    period = next(iter(ev.scenarios.values())).control_period
    t0 = time.perf_counter()
    built = compiled = 0
    for params in _candidates(spec, n):
        config = ev.config(spec.space.candidate(params, period))
        for name, scenario in ev.scenarios.items():
            key = len(ev._solvers)
            solver = ev._solver(name, scenario, config)
            if len(ev._solvers) > key:
                built += 1
                info = solver.build_info
                compiled += bool(info.compiled and not info.cache_hit)
    return {"structures": built, "compiled": compiled, "seconds": time.perf_counter() - t0}


def _one(workers: int, args: argparse.Namespace, tmp: Path) -> dict[str, Any]:
    spec = _spec(args)
    url = f"sqlite:///{tmp}/bench_{workers}.db" if args.storage == "sqlite" else args.pg_url
    name = f"bench-{workers}-{uuid.uuid4().hex[:8]}"
    print(f"bench_tuner: {workers} worker(s), study {name}", file=sys.stderr, flush=True)
    study = create_study(name, make_storage(url, create_tables=True), spec)
    try:
        for params in _candidates(spec, args.trials):
            study.enqueue_trial(params)
        t0 = time.perf_counter()
        tune(name, url, spec, workers=workers, artifact_dir=tmp / f"art_{workers}", progress=False)
        wall = time.perf_counter() - t0
        trials = optuna.load_study(study_name=name, storage=url).trials
    finally:
        if args.storage != "sqlite":  # leave the shared database as it was
            optuna.delete_study(study_name=name, storage=url)
    return {"workers": workers, "wall_s": wall, "storage": args.storage, **figures(trials, spec)}


def figures(trials: list[FrozenTrial], spec: StudySpec) -> dict[str, Any]:
    """Throughput and the split of a trial's time, from a finished study's trials."""
    done = [t for t in trials if t.state in (TrialState.COMPLETE, TrialState.PRUNED)]
    missing = [t.number for t in done if TIMER_ATTR not in t.user_attrs]
    if missing:
        raise RuntimeError(
            f"trials {missing} carry no {TIMER_ATTR!r}: the timers did not reach the workers "
            "(run this file as a script: python bench/bench_tuner.py)"
        )
    times = {t.number: _start_end(t) for t in done}
    start = min(a for a, _ in times.values())
    span = (max(b for _, b in times.values()) - start).total_seconds()
    one_off: dict[str, float] = {}  # per worker: its own baseline and scenarios
    rows = []
    for t in done:
        sec = t.user_attrs[TIMER_ATTR]
        duration = (times[t.number][1] - times[t.number][0]).total_seconds()
        loops = sum(
            float(t.user_attrs[s].get("loop_time_s") or 0.0)
            for s in spec.scenarios
            if isinstance(t.user_attrs.get(s), dict)
        )
        once = sec["baseline"] + sec["evaluator_init"]
        if once > 0:
            worker = t.user_attrs.get("worker", "?")
            one_off[worker] = one_off.get(worker, 0.0) + once
        rows.append(
            {
                "first": once > 0,
                "duration": duration,
                "evaluation": sec["evaluation"],
                "loops": loops,
                "solver_builds": sec["solver_builds"],
                "rest": sec["evaluation"] - loops - sec["solver_builds"] - once,
                "storage": duration - sec["evaluation"],
            }
        )
    rss: dict[str, list[float]] = {}  # per worker, in trial order: its peak RSS so far
    for t in sorted(done, key=lambda t: t.number):
        value = t.user_attrs[TIMER_ATTR].get("max_rss_mib")
        if value is not None:
            rss.setdefault(str(t.user_attrs.get("worker", "?")), []).append(float(value))
    steady = span - max(one_off.values(), default=0.0)
    later = [r for r in rows if not r["first"]]
    among_first = not later  # every trial was a worker's first: split those
    later = later or rows

    def med(key: str, among: list[dict[str, Any]] = later) -> float:
        return float(np.median([r[key] for r in among]))

    return {
        "trials": len(done),
        "pruned": sum(t.state == TrialState.PRUNED for t in done),
        "span_s": span,
        "trials_per_min": 60.0 * len(done) / span if span > 0 else None,
        "one_off_s_per_worker": one_off,
        "trials_per_min_without_one_off": 60.0 * len(done) / steady if steady > 0 else None,
        "trial_s_median": med("duration"),
        "evaluation_s_median": med("evaluation"),
        "loops_s_median": med("loops"),
        "solver_builds_s_median": med("solver_builds"),
        "rest_s_median": med("rest"),
        "split_over_trials": len(later),
        "split_includes_first_trials": among_first,
        "storage_overhead_s_median": med("storage", rows),
        "storage_overhead_s_max": float(max(r["storage"] for r in rows)),
        # per worker: peak RSS after its first trial, after its 10th (or last) and last
        "rss_mib": {
            w: {"first": v[0], "tenth": v[min(9, len(v) - 1)], "last": v[-1], "trials": len(v)}
            for w, v in rss.items()
        },
    }


def _start_end(trial: FrozenTrial) -> tuple[datetime.datetime, datetime.datetime]:
    start, end = trial.datetime_start, trial.datetime_complete
    if start is None or end is None:  # a finished trial has both
        raise RuntimeError(f"trial {trial.number} has no start or completion time")
    return start, end


def _candidates(spec: StudySpec, n: int) -> list[dict]:
    """``n`` parameter sets of the spec's space, the same for every run (seeded)."""
    sampler = optuna.samplers.RandomSampler(seed=123)
    study = optuna.create_study(directions=["minimize", "minimize"], sampler=sampler)
    out = []
    for _ in range(n):
        trial = study.ask()
        spec.space.suggest(trial, 0.1)
        out.append(dict(trial.params))
        study.tell(trial, (0.0, 0.0))
    return out


# ------------------------------------------------------------------------------------------
# CLI
# ------------------------------------------------------------------------------------------


def _sim_time(text: str) -> float | None:
    if text == "full":
        return None
    value = float(text)
    if not value > 0:
        raise argparse.ArgumentTypeError(f"`--sim-time > 0` must hold, but got {text}.")
    return value


def _line(r: dict[str, Any]) -> str:
    one_off = r["one_off_s_per_worker"]
    once = f"{max(one_off.values()):.1f} s" if one_off else "none"
    return (
        f"{r['workers']} worker(s): {r['trials']} trials ({r['pruned']} pruned) in "
        f"{r['span_s']:.1f} s = {r['trials_per_min']:.1f} trials/min "
        f"({r['trials_per_min_without_one_off']:.1f} without the workers' own baseline and "
        f"scenarios, {once} per worker)\n"
        f"  medians of the {r['split_over_trials']} trials "
        + (
            "(each a worker's first)"
            if r["split_includes_first_trials"]
            else "after each worker's first"
        )
        + f": trial "
        f"{r['trial_s_median']:.2f} s, evaluation {r['evaluation_s_median']:.2f} s "
        f"(closed loops {r['loops_s_median']:.2f}, solver builds "
        f"{r['solver_builds_s_median']:.3f}, rest {r['rest_s_median']:.3f})\n"
        f"  storage overhead per trial (all trials): median "
        f"{r['storage_overhead_s_median']:.3f} s, max {r['storage_overhead_s_max']:.3f} s\n"
        "  peak RSS of each evaluation process after its 1st / 10th / last trial: "
        + "; ".join(
            f"{v['first']:.0f} / {v['tenth']:.0f} / {v['last']:.0f} MiB ({v['trials']} trials)"
            for v in r["rss_mib"].values()
        )
    )


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--trials", type=int, default=20, help="trials per study (default 20)")
    ap.add_argument(
        "--sim-time",
        type=_sim_time,
        default=20.0,
        help="simulated seconds per scenario run, or 'full' (default 20)",
    )
    ap.add_argument("--plant", default="fmu", choices=("fmu", "rk4"))
    ap.add_argument("--storage", default="sqlite", choices=("sqlite", "postgresql"))
    ap.add_argument("--pg-url", default=PG_URL, help=f"with --storage postgresql ({PG_URL})")
    ap.add_argument(
        "--workers",
        default="1,2",
        help="worker counts, one study each (default 1,2; the scaling needs both)",
    )
    ap.add_argument("--json", action="store_true", help="print one JSON object only")
    args = ap.parse_args(argv)
    if args.trials < 2:
        ap.error(f"`--trials >= 2` must hold, but got {args.trials}.")
    try:
        counts = [int(v) for v in args.workers.split(",")]
    except ValueError:
        ap.error(f"`--workers` must be comma-separated integers such as 1,2, not {args.workers!r}.")
    if not counts or min(counts) < 1:
        ap.error(f"`--workers` must be positive integers, but got {args.workers!r}.")
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    rows = []
    first = compile_first(_spec(args), args.trials)
    if not args.json:
        print(
            f"solvers of the {first['structures']} structures the candidates need built first "
            f"in {first['seconds']:.1f} s ({first['compiled']} compiled now, the rest from the "
            "machine's NLP cache): neither run below pays a first-use compile",
            flush=True,
        )
    with tempfile.TemporaryDirectory() as d:
        for workers in counts:
            rows.append(_one(workers, args, Path(d)))
            if not args.json:
                print(_line(rows[-1]), flush=True)
    out: dict[str, Any] = {"rows": rows, "compile_first": first}
    by = {r["workers"]: r for r in rows}
    if 1 in by and 2 in by:
        out["scaling_1_to_2"] = by[2]["trials_per_min"] / by[1]["trials_per_min"]
        out["scaling_1_to_2_without_one_off"] = (
            by[2]["trials_per_min_without_one_off"] / by[1]["trials_per_min_without_one_off"]
        )
    if args.sim_time is None and 2 in by:
        two = by[2]
        out["minutes_600_trials_2_workers"] = (
            max(two["one_off_s_per_worker"].values(), default=0.0) / 60.0
            + 600 / two["trials_per_min_without_one_off"]
        )
    if args.json:
        json.dump(out, sys.stdout, indent=2)
        print()
        return 0
    if "scaling_1_to_2" in out:
        print(
            f"scaling 1 -> 2 workers: {out['scaling_1_to_2']:.2f}x "
            f"({out['scaling_1_to_2_without_one_off']:.2f}x without the one-off times)"
        )
    if "minutes_600_trials_2_workers" in out:
        print(
            f"600 trials with 2 workers: {out['minutes_600_trials_2_workers']:.0f} min "
            "(the workers' one-off time + 600 at the rate without it; the study's own "
            "baseline at creation not included)"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
