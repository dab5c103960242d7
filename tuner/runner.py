"""Running a study on this machine: create or resume it, start K worker processes, watch.

:func:`tune` is what ``ocptune tune`` calls. Workers on other machines join the same study
with :func:`tuner.worker.run_worker` (``ocptune worker``); nothing here is needed for that.
"""

from __future__ import annotations

import contextlib
import logging
import math
import multiprocessing
import multiprocessing.connection
import os
import queue as queue_module
import signal
import sys
import threading
import time
import warnings
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any, Literal

import optuna
from optuna.storages import RDBStorage
from optuna.trial import TrialState
from tqdm import tqdm

from ocptune.storage import (
    DEFAULT_RETRY_WINDOW,
    StorageRetry,
    artifact_store,
    budget_lock,
    check_artifact_dir,
    fail_orphaned_trials,
    has_schema,
    make_storage,
    redact,
    resolve_url,
)
from ocptune.tuner.errors import InvalidOptionError, InvalidStudySpecError, TunerError
from ocptune.tuner.lifecycle import study_state
from ocptune.tuner.packages import fetch_all
from ocptune.tuner.spec import StudySpec
from ocptune.tuner.study import (
    BASELINE_ATTR,
    BASELINE_BY_ATTR,
    BASELINE_BY_WORKER,
    PERIOD_ATTR,
    SPEC_ATTR,
    _jsonable,
    configuration_params,
    create_study,
    load_study,
    spec_from_attrs,
    study_spec,
)
from ocptune.tuner.worker import Interrupted, WorkerReport, fail_stale_trials, run_worker

__all__ = ["WorkerError", "existing_spec", "study_counts", "summarize_study", "tune"]

logger = logging.getLogger(__name__)

_POLL_S = 1.0  # progress refresh period [s]
_STOP_WAIT_S = 10.0  # how long interrupted workers get to record their trial as failed [s]


class WorkerError(TunerError, RuntimeError):
    """The worker processes could not run the study (each stopped with an error)."""


def tune(
    study_name: str,
    storage_url: str | None = None,
    spec: StudySpec | None = None,
    *,
    workers: int = 1,
    artifact_dir: str | Path | None = None,
    progress: bool = True,
    storage_options: Mapping[str, Any] | None = None,
    force: bool = False,
    trial_timeout: float | Literal["auto"] | None = "auto",
    storage_retry: float = DEFAULT_RETRY_WINDOW,
    enqueue: Sequence[Mapping[str, Any]] = (),
) -> dict[str, Any]:
    """Create (or resume) a study and evaluate it to its budget with local worker processes.

    Parameters
    ----------
    study_name : str
        Name of the study in the storage.
    storage_url : str or None
        Default :data:`storage.DEFAULT_URL` (``sqlite:///ocptune.db`` in the working
        directory).
    spec : StudySpec or None
        For a new study, what it optimises (the baseline is measured here, once). An
        existing study is resumed if ``spec`` is None or equal to its stored spec; another
        spec is refused (:class:`~tuner.errors.InvalidStudySpecError`) — a study's trials
        are only comparable under one spec. Problem packages it names
        (``package:<sha256>``) must be in ``artifact_dir``'s store
        (:func:`tuner.packages.publish`; ``ocptune tune --scenarios PATH`` publishes them);
        they are fetched into this machine's cache first.
    workers : int
        Worker processes (``spawn``ed, each :func:`tuner.worker.run_worker`).
    artifact_dir : path or None
        Trajectory files (default :func:`storage.default_artifact_dir`).
    progress : bool
        Show a progress bar on stderr (trials done / budget, pruned, failed, Pareto size).
    storage_options : mapping or None
        ``heartbeat_interval``, ``grace_period``, ``max_retry`` (see
        :func:`storage.make_storage`), used by this process and every worker.
    force : bool
        Create the Optuna schema also in a database that holds other tables and no schema
        (refused by default: :class:`~storage.NotAStudyDatabaseError`).
    trial_timeout, storage_retry
        Time limit of one trial [s] and how long a storage call is retried across an
        outage [s]: see :func:`tuner.worker.run_worker`.
    enqueue : sequence of mappings
        Configurations evaluated first (:func:`tuner.study.create_study`'s ``enqueue``:
        the seed's MS* grid, a user's current controller). A resumed study enqueues those
        it has no trial of yet (the same call again adds nothing); more new ones than its
        remaining budget are refused (:class:`~tuner.errors.InvalidStudySpecError`).

    Returns
    -------
    dict
        JSON-able: :func:`summarize_study` plus ``created``, ``scenarios`` and ``space``
        (the study's, :meth:`SearchSpace.as_dict`), ``elapsed_s`` (wall time of
        this call [s]), ``workers`` (one :class:`~tuner.worker.WorkerReport` dict each, and
        in-process runs), ``evaluated`` (trials evaluated by this call) and
        ``trials_per_minute`` (evaluated / worker phase).

    After the workers exit, trials left WAITING (retries) or RUNNING in a dead worker are
    finished in this process (once their heartbeat is stale) so that the budget is met.

    SIGINT or SIGTERM while the workers run stops them all (each records its running trial
    FAIL ``"interrupted"`` and re-enqueues it) and raises
    :class:`~tuner.worker.Interrupted` with the signal: nothing new is claimed.
    """
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise InvalidOptionError(f"`workers >= 1` must hold, but got {workers=}.")
    t_start = time.perf_counter()
    url = resolve_url(storage_url)
    options = {k: v for k, v in dict(storage_options or {}).items() if k != "create_tables"}
    check_artifact_dir(artifact_dir, url=url)  # a bad directory fails before anything is made
    storage = make_storage(url, create_tables=True, force=force, **options)
    store = artifact_store(artifact_dir, url=url)
    if spec is not None:  # a new study's baseline is measured here: its packages first
        fetch_all(store, spec.scenarios)
    study, created = _create_or_resume(study_name, storage, url, spec, enqueue)
    spec = study_spec(study)
    run_kwargs: dict[str, Any] = {
        "artifact_dir": artifact_dir,
        "storage_options": options,
        "trial_timeout": trial_timeout,
        "storage_retry": storage_retry,
    }

    counts = study_counts(study)
    remaining = spec.n_trials - counts["complete"] - counts["pruned"]
    n_procs = min(workers, max(remaining, 0))
    t_workers = time.perf_counter()
    reports: list[dict[str, Any]] = []
    bar = tqdm(
        total=spec.n_trials,
        desc=study_name,
        unit="trial",
        file=sys.stderr,
        dynamic_ncols=True,
        disable=not progress,
    )
    try:
        _show(bar, study)
        with _interrupt_on_signals():
            reports += _run_workers(study, storage, url, spec, run_kwargs, n_procs, bar)
        _show(bar, study)
    finally:
        bar.close()
    worker_seconds = time.perf_counter() - t_workers
    evaluated = sum(r.get("evaluated", 0) for r in reports)
    summary = summarize_study(study)
    summary.update(
        storage=redact(url),
        created=created,
        scenarios=list(spec.scenarios),
        space=spec.space.as_dict(),
        elapsed_s=time.perf_counter() - t_start,
        evaluated=evaluated,
        trials_per_minute=60.0 * evaluated / worker_seconds if evaluated else 0.0,
        workers=reports,
    )
    return summary


def existing_spec(study_name: str, storage_url: str | None = None) -> StudySpec | None:
    """The stored spec of study ``study_name``, or None if the storage has no such study.

    A missing database file or schema counts as "no such study" (nothing is created).
    Raises :class:`~tuner.errors.InvalidStudySpecError` for a study of that name without
    a spec (not created by ocptune) or with a malformed one.
    """
    if not has_schema(storage_url):
        return None
    storage = make_storage(storage_url, create_tables=False)
    try:
        study_id = storage.get_study_id_from_name(study_name)
    except KeyError:
        return None
    return spec_from_attrs(study_name, storage.get_study_user_attrs(study_id))


def study_counts(study: optuna.Study) -> dict[str, int]:
    """Trials per state (``complete``, ``pruned``, ``failed``, ``running``, ``waiting``)."""
    counts = {s.name.lower(): 0 for s in TrialState}
    for t in study.get_trials(deepcopy=False):
        counts[t.state.name.lower()] += 1
    counts["failed"] = counts.pop("fail")
    return counts


def summarize_study(study: optuna.Study) -> dict[str, Any]:
    """Counts, budget, state (:mod:`tuner.lifecycle`) and the Pareto front of a study
    (JSON-able)."""
    spec = study_spec(study)
    counts = study_counts(study)
    done = counts["complete"] + counts["pruned"]
    pareto = sorted(study.best_trials, key=lambda t: tuple(t.values))
    return {
        "study": study.study_name,
        "state": study_state(study.user_attrs, done, spec.n_trials),
        "budget": spec.n_trials,
        "done": done,
        "budget_met": done >= spec.n_trials,
        "trials": sum(counts.values()),
        **counts,
        "metric_names": study.metric_names,
        "pareto": [
            _jsonable(
                {
                    "number": t.number,
                    "values": list(t.values),
                    "params": t.params,
                    "J1_study": t.user_attrs.get("J1_study"),
                }
            )
            for t in pareto
        ],
    }


# ------------------------------------------------------------------------------------------


def _create_or_resume(
    name: str,
    storage: RDBStorage,
    url: str,
    spec: StudySpec | None,
    enqueue: Sequence[Mapping[str, Any]] = (),
) -> tuple[optuna.Study, bool]:
    # under the study's lock: a concurrent `tune` of the same name, or a worker that joins
    # early, waits until the spec and the baseline are stored
    with budget_lock(url, name):
        try:
            study_id: int | None = storage.get_study_id_from_name(name)
        except KeyError:
            study_id = None
        if study_id is not None:
            attrs = storage.get_study_user_attrs(study_id)
            if (
                SPEC_ATTR in attrs
                and BASELINE_ATTR not in attrs
                and attrs.get(BASELINE_BY_ATTR) != BASELINE_BY_WORKER
                and not storage.get_all_trials(study_id, deepcopy=False)
            ):
                # its creator died measuring the baseline (it would still hold the lock);
                # a study that waits for a worker to measure it is whole
                logger.warning("study %s was left half-created; creating it anew", name)
                storage.delete_study(study_id)
                study_id = None
        if study_id is None:
            if spec is None:
                raise InvalidStudySpecError(
                    f"No study named {name!r} in {redact(url)}; give a spec to create it."
                )
            logger.info("creating study %s in %s", name, redact(url))
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)
                return create_study(name, storage, spec, enqueue=enqueue), True
        study = load_study(name, storage, worker_seed=0)  # this process samples nothing
        stored = study_spec(study)
        if spec is not None:
            diff = _spec_diff(stored, spec)
            if diff:
                raise InvalidStudySpecError(
                    f"Study {name!r} exists with another spec ({'; '.join(diff)}). Resume it "
                    "with its stored spec (from the command line: leave those options out), "
                    "or choose another study name."
                )
        logger.info("resuming study %s in %s", name, redact(url))
        if enqueue:
            _enqueue_on_resume(study, enqueue)
        return study, False


def _same_params(a: Mapping[str, Any], b: Mapping[str, Any]) -> bool:
    if a.keys() != b.keys():
        return False
    return all(
        math.isclose(v, b[k], rel_tol=1e-12, abs_tol=0.0)
        if isinstance(v, float) and isinstance(b[k], int | float)
        else v == b[k]
        for k, v in a.items()
    )


def _enqueue_on_resume(study: optuna.Study, enqueue: Sequence[Mapping[str, Any]]) -> None:
    """Enqueue the configurations a resumed study has no trial of yet (the same command
    run again adds nothing); refused beyond the study's remaining budget."""
    spec = study_spec(study)
    period = float(study.user_attrs[PERIOD_ATTR])
    params = [
        configuration_params(spec.space, period, config, where=f"enqueue[{i}]")
        for i, config in enumerate(enqueue)
    ]
    trials = study.get_trials(deepcopy=False)
    known = [t.system_attrs.get("fixed_params", t.params) for t in trials]  # WAITING: fixed
    new = [p for p in params if not any(_same_params(p, k) for k in known)]
    counts = study_counts(study)
    # trials done, claimed or queued all take budget
    taken = counts["complete"] + counts["pruned"] + counts["running"] + counts["waiting"]
    remaining = spec.n_trials - taken
    if len(new) > remaining:
        raise InvalidStudySpecError(
            f"Study {study.study_name!r} has budget for {max(remaining, 0)} more trials, but "
            f"{len(new)} of the {len(params)} enqueued configurations are new to it: raise "
            "--trials or enqueue fewer."
        )
    for p in new:
        study.enqueue_trial(p)
    logger.info(
        "study %s: %d configurations enqueued (%d of them in the study already)",
        study.study_name,
        len(new),
        len(params) - len(new),
    )


def _spec_diff(stored: StudySpec, given: StudySpec) -> list[str]:
    a = _flatten(_jsonable(stored.as_dict()))
    b = _flatten(_jsonable(given.as_dict()))
    return [
        f"{key}: stored {a.get(key)!r}, given {b.get(key)!r}"
        for key in sorted(set(a) | set(b))
        if a.get(key) != b.get(key)
    ]


def _flatten(d: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for key, value in d.items():
        if isinstance(value, Mapping) and value:
            out.update(_flatten(value, f"{prefix}{key}."))
        else:
            out[f"{prefix}{key}"] = value
    return out


def _show(bar: tqdm, study: optuna.Study) -> None:
    if bar.disable:
        return
    try:
        counts = study_counts(study)
        pareto = len(study.best_trials)
    except Exception:  # a hiccup of the database must not stop the run
        logger.debug("progress poll failed", exc_info=True)
        return
    bar.n = counts["complete"] + counts["pruned"]
    bar.set_postfix(  # a dict keeps this order; keyword arguments would be sorted
        {
            "pruned": counts["pruned"],
            "failed": counts["failed"],
            "running": counts["running"],
            "pareto": pareto,
        }
    )


def _run_workers(
    study: optuna.Study,
    storage: RDBStorage,
    url: str,
    spec: StudySpec,
    run_kwargs: dict[str, Any],
    n_procs: int,
    bar: tqdm,
) -> list[dict[str, Any]]:
    """The worker phase of :func:`tune`: ``n_procs`` processes, then the leftovers here."""
    name = study.study_name
    reports: list[dict[str, Any]] = []
    if n_procs > 0:
        reports += _run_processes(name, url, run_kwargs, n_procs, study, bar)
        if any("error" in r for r in reports) and not any(r.get("evaluated") for r in reports):
            errors = sorted({r["error"] for r in reports if "error" in r})
            raise WorkerError(f"The workers of study {name!r} failed: {'; '.join(errors)}")
    if not any(r.get("gave_up") for r in reports):  # else the leftovers would fail too
        reports += [
            r.as_dict() for r in _finish_leftovers(study, storage, url, spec, run_kwargs, bar)
        ]
    return reports


@contextlib.contextmanager
def _interrupt_on_signals() -> Iterator[None]:
    """SIGINT and SIGTERM raise :class:`~tuner.worker.Interrupted` (in the main thread).

    Without it SIGTERM would end ``tune`` at once and leave its workers running the study
    unattended; with it :func:`_run_processes` stops them first.
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def interrupt(signum: int, frame: Any) -> None:
        raise Interrupted(signum)

    previous = {s: signal.signal(s, interrupt) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for signum, handler in previous.items():
            signal.signal(signum, handler)


def _run_processes(
    name: str,
    url: str,
    run_kwargs: dict[str, Any],
    n: int,
    study: optuna.Study,
    bar: tqdm,
) -> list[dict[str, Any]]:
    ctx = multiprocessing.get_context("spawn")
    results: Any = ctx.Queue()
    level = logging.getLogger().getEffectiveLevel()
    procs = [
        ctx.Process(
            target=_worker_main,
            args=(name, url, run_kwargs, level, results),
            name=f"ocptune-worker-{i}",
        )
        for i in range(n)
    ]
    reports: list[dict[str, Any]] = []
    try:
        for p in procs:
            p.start()
        logger.info("study %s: started %d workers (pids %s)", name, n, [p.pid for p in procs])
        while any(p.is_alive() for p in procs):
            multiprocessing.connection.wait([p.sentinel for p in procs], timeout=_POLL_S)
            _drain(results, reports)
            _show(bar, study)
    except BaseException as exc:
        _stop(procs, getattr(exc, "signum", signal.SIGINT))
        raise
    finally:
        for p in procs:
            p.join()
        _drain(results, reports)
    for p in procs:
        if p.exitcode != 0:
            logger.warning(
                "%s (pid %s) exited with code %s; its running trial, if any, is retried once "
                "its heartbeat is stale",
                p.name,
                p.pid,
                p.exitcode,
            )
    return reports


def _drain(results: Any, into: list[dict[str, Any]]) -> None:
    while True:
        try:
            into.append(results.get_nowait())
        except queue_module.Empty:
            return


def _stop(procs: list[Any], signum: int = signal.SIGINT) -> None:
    """Interrupted: pass the signal on to every worker and give them time to record their
    trials (FAIL "interrupted", re-enqueued); kill those that do not stop.

    A terminal's Ctrl-C reached the workers already (one process group); a SIGTERM to
    ``tune`` alone did not. Killed workers' evaluation processes die with them
    (``PR_SET_PDEATHSIG``), and their trials are retried once their heartbeat is stale.
    """
    for p in procs:
        if p.is_alive() and p.pid is not None:
            with contextlib.suppress(ProcessLookupError):
                os.kill(p.pid, signum)
    deadline = time.monotonic() + _STOP_WAIT_S
    for p in procs:
        p.join(timeout=max(0.0, deadline - time.monotonic()))
    for p in procs:
        if p.is_alive():
            logger.warning(
                "%s (pid %s) did not stop in %.0f s: killed", p.name, p.pid, _STOP_WAIT_S
            )
            p.kill()
    for p in procs:
        p.join(timeout=5)


def _worker_main(
    name: str, url: str, run_kwargs: dict[str, Any], log_level: int, results: Any
) -> None:
    """Entry point of a spawned worker process."""
    logging.basicConfig(
        level=log_level, format="%(asctime)s %(levelname)s %(processName)s %(name)s: %(message)s"
    )
    optuna.logging.set_verbosity(max(logging.WARNING, log_level))  # tuner.worker logs trials
    signal.signal(signal.SIGTERM, _exit_on_sigterm)
    try:
        report = run_worker(name, url, **run_kwargs)
    except KeyboardInterrupt as exc:  # Interrupted (SIGINT, SIGTERM) or a bare Ctrl-C
        raise SystemExit(128 + getattr(exc, "signum", signal.SIGINT)) from None
    except Exception as exc:
        logger.exception("worker of study %s stopped", name)
        results.put({"error": f"{type(exc).__name__}: {exc}"})
        raise SystemExit(1) from None
    results.put(report.as_dict())


def _exit_on_sigterm(signum: int, frame: Any) -> None:
    # before and after run_worker, which handles SIGTERM itself while it runs
    raise SystemExit(128 + signum)


def _finish_leftovers(
    study: optuna.Study,
    storage: RDBStorage,
    url: str,
    spec: StudySpec,
    run_kwargs: dict[str, Any],
    bar: tqdm,
) -> list[WorkerReport]:
    """Evaluate, in this process, what dead workers left: retries and unclaimed budget.

    RUNNING trials are waited for until their heartbeat is stale (then they are retried)
    or they finish — at most a grace period and two heartbeats: a trial still running
    after that belongs to a live worker elsewhere.
    """
    options = run_kwargs["storage_options"]
    grace = float(options.get("grace_period", 20))
    interval = float(options.get("heartbeat_interval", 5))
    deadline = time.monotonic() + grace + 2 * interval + 2.0
    retry = StorageRetry(url, float(run_kwargs.get("storage_retry", DEFAULT_RETRY_WINDOW)))
    reports: list[WorkerReport] = []

    study_id = storage.get_study_id_from_name(study.study_name)

    def fail_stale() -> None:
        with budget_lock(url, study.study_name):
            fail_orphaned_trials(storage, study_id)
            # after an outage, other machines' heartbeats may be late for the same reason
            if retry.quiet_for() >= grace + 2 * interval:
                fail_stale_trials(study)

    while True:
        retry.call(fail_stale, what="fail stale trials")
        counts = retry.call(study_counts, study, what="count the trials")
        taken = counts["complete"] + counts["pruned"] + counts["running"] + counts["waiting"]
        if counts["waiting"] or taken < spec.n_trials:
            logger.warning(
                "study %s: %d trials waiting, %d unclaimed after the workers exited; "
                "evaluating them in this process",
                study.study_name,
                counts["waiting"],
                max(0, spec.n_trials - taken),
            )
            # its start is not retried by run_worker (a bad URL fails at once): here the
            # storage answered a moment ago, so an outage is waited out
            report = retry.call(
                run_worker, study.study_name, url, worker_seed=0, **run_kwargs, what="run a worker"
            )
            reports.append(report)
            _show(bar, study)
            if report.evaluated == 0 or report.gave_up:
                break
            continue
        if not counts["running"] or time.monotonic() > deadline:
            if counts["running"]:
                logger.info(
                    "study %s: %d trials still running elsewhere",
                    study.study_name,
                    counts["running"],
                )
            break
        time.sleep(_POLL_S)
        _show(bar, study)
    return reports
