"""A worker: evaluates trials of a stored study until the study's budget is met.

Any number of workers, on any number of machines, may join a study; they share nothing but
the storage. Each iteration of :func:`run_worker`

1. under :func:`storage.budget_lock` (one process at a time, study-wide): fails *stale*
   trials — RUNNING trials whose heartbeat is older than the storage's grace period, i.e.
   whose worker died — which the storage's retry callback re-enqueues as WAITING trials
   with the same parameters; counts the trials that take or will take budget (COMPLETE,
   PRUNED, RUNNING, WAITING); stops if the budget ``spec.n_trials`` is taken and nothing
   waits; else claims a trial with ``study.ask()`` (a WAITING retry first), starts its
   heartbeat and samples the candidate (under the lock, so that TPE's constant liar sees
   the parameters of every running trial);
2. without the lock: evaluates the candidate on every scenario in the worker's evaluation
   process (:mod:`tuner._sandbox`) within the trial's time limit, stores its attrs and
   trajectories and tells the objectives — or PRUNED with ``prune_reason`` if the
   candidate is infeasible, or FAIL with ``fail_reason`` if anything else went wrong.

So no trial is created beyond the budget except to replace failed ones: a study of
``n_trials`` ends with exactly ``n_trials`` COMPLETE + PRUNED trials, numbered 0..n-1
unless some failed.

Also under the lock, before it claims: the worker reads the study's state
(:mod:`tuner.lifecycle`) and claims nothing from a paused or stopped (or deleted) study;
and if the study has no baseline yet (created with ``measure_baseline=False``, state
``waiting``), the first worker measures it in its evaluation process — bounded like the
start of that process, by ``max(trial_timeout, 300 s)`` — and stores it; that measurement
is also its own local baseline, and the trial time limit ``"auto"`` follows from it. A
worker that comes later finds it stored. A baseline that cannot be measured is this
worker's environment's fault: it is logged, the study stays waiting, and the worker stops
(``gave_up``; without ``--study`` it moves on to other studies).

Without a study name :func:`run_worker` serves a queue: any study that
:func:`tuner.lifecycle.queue_studies` lists (running or waiting, below budget), the oldest
first, one at a time with its own evaluation process; it moves on when that study is done,
paused, stopped or its remaining budget is all running elsewhere, and goes back to the
oldest after every study it served. With nothing to do it waits (1 s, doubling to 30 s)
and with ``idle_exit`` returns once idle that long.

Faults the worker rides out:

* **A trial that does not return** (a native solver loop that ignores ``max_iter`` and
  signals): its evaluation process is killed after ``trial_timeout`` seconds, the trial is
  FAIL with ``fail_reason`` ``"timed out after N s"`` and re-enqueued once (system attr
  ``ocptune_timeouts`` counts its timeouts; a retry that times out again is not retried).
* **A storage outage** (server restart, network cut): every storage call is retried with
  back-off for ``storage_retry`` seconds (:class:`storage.StorageRetry`); an evaluated
  result waits in memory meanwhile, heartbeats are recorded again as soon as the database
  answers. After an outage the worker does not fail stale trials for a grace period plus two
  heartbeats: other workers' heartbeats are late only because of the same outage. Only
  after the window does the worker give up, with
  :class:`~storage.errors.StorageUnavailableError` saying how long it tried.
* **SIGINT and SIGTERM** (Ctrl-C reaches the whole process group): the worker claims
  nothing new, kills its evaluation, records the running trial FAIL with ``fail_reason``
  ``"interrupted"``, re-enqueues it (a resumed study retries it) and raises
  :class:`Interrupted` (exit status 128 + signal number).

Trial user attrs written here besides :attr:`tuner.objective.Evaluation.attrs`:
``worker`` (``host:pid``), ``seconds`` (evaluation time [s]), ``artifacts`` (scenario →
artifact id of its ``.npz`` trajectories, see :func:`storage.artifact_store`) and either
``prune_reason`` or ``fail_reason`` (and ``interrupt_signal`` for an interrupted trial).
"""

from __future__ import annotations

import dataclasses
import logging
import math
import re
import shutil
import signal
import tempfile
import threading
import time
import warnings
from collections.abc import Callable, Mapping
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Literal

import optuna
from optuna.artifacts import FileSystemArtifactStore
from optuna.storages import RDBStorage, RetryHeartbeatStaleTrialCallback
from optuna.trial import TrialState

from ocptune.sim.errors import PackageError, UnknownScenarioError
from ocptune.storage import (
    DEFAULT_RETRY_WINDOW,
    LockTimeoutError,
    StorageRetry,
    artifact_store,
    budget_lock,
    fail_orphaned_trials,
    is_transient,
    make_storage,
)
from ocptune.tuner import fidelity
from ocptune.tuner._sandbox import Outcome, Sandbox, evaluate_candidate
from ocptune.tuner.errors import InvalidOptionError, InvalidStudySpecError, TunerError
from ocptune.tuner.lifecycle import queue_studies
from ocptune.tuner.objective import CONSTRAINT_ATTR, Evaluator
from ocptune.tuner.packages import fetch_all
from ocptune.tuner.space import Candidate
from ocptune.tuner.spec import StudySpec
from ocptune.tuner.study import (
    BASELINE_ATTR,
    BASELINE_BY_ATTR,
    BASELINE_BY_WORKER,
    PERIOD_ATTR,
    _jsonable,
    load_study,
    set_trial_constraints,
    stored_state,
    study_spec,
    worker_name,
)

__all__ = [
    "BUDGET_STATES",
    "INTERRUPTED",
    "TIMEOUTS_ATTR",
    "Interrupted",
    "WorkerReport",
    "default_trial_timeout",
    "fail_stale_trials",
    "run_worker",
]

logger = logging.getLogger(__name__)

#: states of trials that hold a share of the study's budget
BUDGET_STATES = (TrialState.COMPLETE, TrialState.PRUNED, TrialState.RUNNING, TrialState.WAITING)
#: ``fail_reason`` of a trial whose worker was interrupted (SIGINT, SIGTERM)
INTERRUPTED = "interrupted"
#: system attr: how often this trial's parameters timed out (its retries carry it on)
TIMEOUTS_ATTR = "ocptune_timeouts"

_COMPLETE, _PRUNED, _FAILED = "complete", "pruned", "failed"
_MIN_TRIAL_TIMEOUT_S = 60.0
_TRIAL_TIMEOUT_FACTOR = 30.0
_STOP_RETRY_S = 5.0  # an interrupted worker's storage window to record its trial [s]
_IDLE_FIRST_S, _IDLE_MAX_S = 1.0, 30.0  # a queue worker's back-off when nothing is to do [s]


class Interrupted(KeyboardInterrupt):
    """A worker stopped by a signal; ``signum`` is SIGINT or SIGTERM.

    A ``KeyboardInterrupt`` (not a :class:`~tuner.errors.TunerError`): like Ctrl-C it must
    pass through ``except Exception``. Exit status by convention: ``128 + signum``.
    """

    def __init__(self, signum: int) -> None:
        super().__init__(signal.Signals(signum).name)
        self.signum = int(signum)


class _BaselineFailed(TunerError):
    """This worker could not measure a waiting study's baseline (its environment's fault)."""


@dataclass(frozen=True, kw_only=True)
class WorkerReport:
    """What one :func:`run_worker` call did.

    ``evaluated = completed + pruned + failed``; ``seconds`` is the worker's wall time [s]
    from start to stop; ``trials`` the numbers of the trials it evaluated; ``stop_reason``
    why it stopped: ``"budget met"``, ``"paused"``, ``"stopped"``, ``"deleted"`` (the
    study's state, :mod:`tuner.lifecycle`), ``"stop_after"``, ``"idle"`` (a queue worker
    after ``idle_exit``), or — when ``gave_up`` is True — the repeated failure or the
    baseline that could not be measured. ``baseline_measured``: this worker measured and
    stored the study's baseline.

    A queue worker's report has ``study=None``, the sums over the studies it served and in
    ``served`` one report per study it took (that it evaluated trials of, measured the
    baseline of, or gave up on), in the order served.
    """

    study: str | None
    evaluated: int
    completed: int
    pruned: int
    failed: int
    seconds: float
    trials: tuple[int, ...] = ()
    stop_reason: str = "budget met"
    gave_up: bool = False
    baseline_measured: bool = False
    served: tuple[WorkerReport, ...] = ()

    def as_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["trials"] = list(self.trials)
        d["served"] = [r.as_dict() for r in self.served]
        return d


def default_trial_timeout(baseline: Mapping[str, Mapping[str, Any]]) -> float:
    """The time limit of a trial when none is given: 30 × the baseline's closed loops, ≥ 60 s.

    ``baseline`` is the study's stored baseline (per scenario its figures, with
    ``loop_time_s`` [s]); a trial runs one closed loop per scenario, like the baseline.
    Measured (``oos_tracking`` on RK4, 20 s simulated, N_l ≤ 4, N_int ≤ 5, 16 trials): the
    slowest trial (N_l = 4, N_int = 5) took 5.4× the baseline's loop; 30× leaves room for a
    slower or busier machine than the one that measured the baseline.
    """
    loops = sum(float(b.get("loop_time_s") or 0.0) for b in baseline.values())
    return max(_MIN_TRIAL_TIMEOUT_S, _TRIAL_TIMEOUT_FACTOR * loops)


def run_worker(
    study_name: str | None,
    storage_url: str | None,
    *,
    artifact_dir: str | Path | None = None,
    worker_seed: int | None = None,
    stop_after: int | None = None,
    storage_options: Mapping[str, Any] | None = None,
    max_consecutive_failures: int = 5,
    trial_timeout: float | Literal["auto"] | None = "auto",
    storage_retry: float = DEFAULT_RETRY_WINDOW,
    idle_exit: float | None = None,
) -> WorkerReport:
    """Evaluate trials of study ``study_name`` until its budget is met, or serve the queue.

    Parameters
    ----------
    study_name : str or None
        A study created by :func:`tuner.study.create_study` (e.g. by ``ocptune tune``).
        None: serve every study :func:`tuner.lifecycle.queue_studies` lists, oldest first
        (see the module docstring), until interrupted, ``stop_after`` or ``idle_exit``.
    storage_url : str or None
        Its storage (None: :data:`storage.DEFAULT_URL`).
    artifact_dir : path or None
        Where trajectories go (default :func:`storage.default_artifact_dir`).
    worker_seed : int or None
        Offset of this worker's sampler seed (default: the process id); see
        :func:`tuner.study.load_study`.
    stop_after : int or None
        Evaluate at most this many trials (in all studies), then return even if budget is
        left.
    storage_options : mapping or None
        ``heartbeat_interval``, ``grace_period``, ``max_retry`` for
        :func:`storage.make_storage` (every process of a study should use the same).
    max_consecutive_failures : int
        Stop after this many trials in a row FAILED (not pruned) with the same error (its
        type and message, numbers aside): something is wrong with this worker, its machine
        or the code, not with the candidates. Different errors in a row do not stop it. A
        queue worker then leaves that study to others and serves the rest.
    trial_timeout : float, "auto" or None
        Time limit of one trial [s], enforced by evaluating in a child process that is
        killed when it passes; ``"auto"``: :func:`default_trial_timeout` of the study's
        baseline. None: no limit, and the trials are evaluated in this process (for
        debugging, and tests that patch the evaluator).
    storage_retry : float
        How long a storage call is retried across an outage before the worker gives up [s].
    idle_exit : float or None
        Queue worker only: return after finding nothing to do for this long [s] (None:
        wait for work for ever).

    Returns
    -------
    WorkerReport
        Counts of what this worker evaluated. With a study name it returns at once,
        having evaluated nothing, if the budget is already taken or the study is paused
        or stopped (``stop_reason``).

    Raises
    ------
    Interrupted
        On SIGINT or SIGTERM (caught while this runs in the main thread): the running trial
        is recorded FAIL ``"interrupted"`` and re-enqueued first.
    StorageUnavailableError
        The storage stayed out of reach for ``storage_retry`` seconds.
    UnknownScenarioError
        With a study name: a problem package the study names is neither in this machine's
        cache nor in the artifact store (``artifact_dir`` is not the study's). A queue
        worker leaves such a study to other workers (``gave_up``, the reason in its
        ``served`` report) and serves the others.

    Before it builds a study's scenarios the worker fetches the problem packages the study
    names (``package:<sha256>``) from the artifact store into this machine's package cache
    (:func:`tuner.packages.fetch_all`; ``$OCPTUNE_CACHE``), so nothing depends on the
    submitter's paths or working directory.

    A failing trial never stops the worker (it is recorded FAIL with ``fail_reason`` and the
    next one is claimed).
    """
    if stop_after is not None and (not isinstance(stop_after, int) or stop_after < 1):
        raise InvalidOptionError(f"`stop_after >= 1` must hold (or None), but got {stop_after=}.")
    if max_consecutive_failures < 1:
        raise InvalidOptionError(
            f"`max_consecutive_failures >= 1` must hold, but got {max_consecutive_failures=}."
        )
    if not (
        trial_timeout is None
        or trial_timeout == "auto"
        or (
            isinstance(trial_timeout, int | float)
            and not isinstance(trial_timeout, bool)
            and math.isfinite(trial_timeout)
            and trial_timeout > 0
        )
    ):
        raise InvalidOptionError(
            f'`trial_timeout > 0` must hold (seconds, "auto" or None), but got {trial_timeout=}.'
        )
    if not (isinstance(storage_retry, int | float) and storage_retry >= 0):
        raise InvalidOptionError(f"`storage_retry >= 0` must hold, but got {storage_retry=}.")
    if idle_exit is not None:
        if study_name is not None:
            raise InvalidOptionError(
                "`idle_exit` is for a worker that serves the queue (study_name=None); a "
                f"worker of one study returns when its budget is met, but got {idle_exit=} "
                f"with study_name={study_name!r}."
            )
        if not (
            isinstance(idle_exit, int | float)
            and not isinstance(idle_exit, bool)
            and math.isfinite(idle_exit)
            and idle_exit >= 0
        ):
            raise InvalidOptionError(f"`idle_exit >= 0` must hold (or None), but got {idle_exit=}.")
    t_start = time.perf_counter()
    options = dict(storage_options or {})
    options.pop("create_tables", None)
    with _StopOnSignals() as stop:
        storage = make_storage(storage_url, create_tables=False, **options)
        serve = _Serve(
            storage=storage,
            url=storage_url,
            artifacts=artifact_store(artifact_dir, url=storage_url),
            retry=StorageRetry(storage_url, storage_retry, stop=stop.event),
            stop=stop,
            worker_seed=worker_seed,
            trial_timeout=trial_timeout,
            max_consecutive_failures=max_consecutive_failures,
        )
        if study_name is None:
            report = _serve_queue(serve, stop_after, idle_exit)
        else:
            report = _serve_study(serve, study_name, stop_after)
    report = dataclasses.replace(report, seconds=time.perf_counter() - t_start)
    logger.info(
        "%s: worker stops (%s) after %d trials (%d complete, %d pruned, %d failed) in %.1f s",
        f"study {study_name}" if study_name is not None else "queue",
        report.stop_reason,
        report.evaluated,
        report.completed,
        report.pruned,
        report.failed,
        report.seconds,
    )
    return report


@dataclass(frozen=True, kw_only=True)
class _Serve:
    """What a worker keeps across the studies it serves: storage, signals, options."""

    storage: RDBStorage
    url: str | None
    artifacts: FileSystemArtifactStore
    retry: StorageRetry
    stop: _StopOnSignals
    worker_seed: int | None
    trial_timeout: float | Literal["auto"] | None
    max_consecutive_failures: int
    #: this worker's baseline per study id, measured once: J1 keeps one normalisation
    #: when the worker comes back to a study with a new evaluation process
    local_baselines: dict[int, dict[str, dict[str, Any]]] = field(default_factory=dict)


def _serve_study(serve: _Serve, study_name: str, stop_after: int | None) -> WorkerReport:
    """Evaluate trials of one study (with its own evaluation process) until it stops."""
    with budget_lock(serve.url, study_name):  # the creator holds it until the baseline
        study = load_study(study_name, serve.storage, worker_seed=serve.worker_seed)
    # the study's problem packages into this machine's cache, before any process of this
    # worker builds its scenarios (the evaluation process reads them from the same cache:
    # it inherits $OCPTUNE_CACHE)
    fetch_all(serve.artifacts, study_spec(study).scenarios)
    worker = _Worker(
        study,
        serve.storage,
        serve.url,
        serve.artifacts,
        retry=serve.retry,
        stop=serve.stop,
        trial_timeout=serve.trial_timeout,
        local_baseline=serve.local_baselines.get(study._study_id),
    )
    with worker:
        report = _loop(worker, study_name, stop_after, serve.max_consecutive_failures)
    if worker.local_baseline is not None:
        serve.local_baselines[study._study_id] = worker.local_baseline
    return report


def _serve_queue(serve: _Serve, stop_after: int | None, idle_exit: float | None) -> WorkerReport:
    """Serve the studies of :func:`tuner.lifecycle.queue_studies`, oldest first."""
    served: list[WorkerReport] = []
    left: dict[str, str] = {}  # studies this worker gave up on, and why
    evaluated = 0
    pause = _IDLE_FIRST_S
    idle_since = time.monotonic()
    stop_reason = "idle"
    while True:
        if stop_after is not None and evaluated >= stop_after:
            stop_reason = "stop_after"
            break
        names = serve.retry.call(queue_studies, serve.storage, what="list the studies")
        worked = False
        for name in (n for n in names if n not in left):
            try:
                report = _serve_study(
                    serve, name, None if stop_after is None else stop_after - evaluated
                )
            except (InvalidStudySpecError, KeyError) as exc:  # deleted since it was listed
                logger.warning("queue: study %s not served: %s", name, exc)
                continue
            except (UnknownScenarioError, PackageError) as exc:  # its package: not fetched
                reason = f"its problem package cannot be fetched: {exc}"
                logger.error("queue: study %s is left to other workers: %s", name, reason)
                left[name] = reason
                served.append(
                    WorkerReport(
                        study=name,
                        evaluated=0,
                        completed=0,
                        pruned=0,
                        failed=0,
                        seconds=0.0,
                        stop_reason=reason,
                        gave_up=True,
                    )
                )
                continue
            evaluated += report.evaluated
            if report.evaluated or report.baseline_measured or report.gave_up:
                served.append(report)
            if report.gave_up:
                left[name] = report.stop_reason
                logger.error("queue: study %s is left to other workers", name)
            if report.evaluated or report.baseline_measured:
                worked = True
                break  # back to the oldest study
        if worked:
            pause, idle_since = _IDLE_FIRST_S, time.monotonic()
            continue
        idle = time.monotonic() - idle_since
        if idle_exit is not None and idle >= idle_exit:
            break
        wait = pause if idle_exit is None else min(pause, idle_exit - idle)
        logger.debug("queue: nothing to do; looking again in %.0f s", wait)
        if serve.stop.event.wait(wait):
            raise serve.stop.interrupted()
        pause = min(2 * pause, _IDLE_MAX_S)
    return WorkerReport(
        study=None,
        evaluated=evaluated,
        completed=sum(r.completed for r in served),
        pruned=sum(r.pruned for r in served),
        failed=sum(r.failed for r in served),
        seconds=0.0,
        stop_reason=stop_reason,
        baseline_measured=any(r.baseline_measured for r in served),
        served=tuple(served),
    )


def _loop(
    worker: _Worker, study_name: str, stop_after: int | None, max_consecutive_failures: int
) -> WorkerReport:
    counts = {_COMPLETE: 0, _PRUNED: 0, _FAILED: 0}
    numbers: list[int] = []
    stop_reason = "budget met"
    failures_in_a_row = 0
    last_error: str | None = None
    gave_up = False
    while True:
        if stop_after is not None and len(numbers) >= stop_after:
            stop_reason = "stop_after"
            break
        try:
            done = worker.run_one()
        except _BaselineFailed as exc:
            stop_reason = f"the baseline could not be measured: {exc}"
            gave_up = True
            break
        if isinstance(done, str):
            stop_reason = done
            break
        number, outcome, reason = done
        numbers.append(number)
        counts[outcome] += 1
        if outcome == _FAILED:
            key = _error_key(reason)
            failures_in_a_row = failures_in_a_row + 1 if key == last_error else 1
            last_error = key
        else:
            failures_in_a_row, last_error = 0, None
        if failures_in_a_row >= max_consecutive_failures:
            stop_reason = f"{failures_in_a_row} trials in a row failed with {reason}"
            gave_up = True
            logger.error(
                "study %s: %s; this worker stops (see the tracebacks above)",
                study_name,
                stop_reason,
            )
            break
    return WorkerReport(
        study=study_name,
        evaluated=len(numbers),
        completed=counts[_COMPLETE],
        pruned=counts[_PRUNED],
        failed=counts[_FAILED],
        seconds=0.0,
        trials=tuple(numbers),
        stop_reason=stop_reason,
        gave_up=gave_up,
        baseline_measured=worker.measured_baseline,
    )


def fail_stale_trials(study: optuna.Study) -> None:
    """Fail the study's stale trials; the storage's retry callback re-enqueues them."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)
        optuna.storages.fail_stale_trials(study)


# ---- signals ---------------------------------------------------------------------------------


class _StopOnSignals:
    """While entered (in the main thread): SIGINT and SIGTERM set :attr:`event`.

    Nothing is raised where the signal lands — an exception inside a CasADi call comes out
    as ``SystemError`` and would be recorded as a fault — except while :attr:`raise_now` is
    set (a trial evaluated in this process). Outside the main thread nothing is installed.
    """

    def __init__(self) -> None:
        self.event = threading.Event()
        self.signum: int | None = None
        self.raise_now = False
        self._previous: dict[int, Any] = {}

    def __enter__(self) -> _StopOnSignals:
        if threading.current_thread() is threading.main_thread():
            for signum in (signal.SIGINT, signal.SIGTERM):
                self._previous[signum] = signal.signal(signum, self._handle)
        return self

    def __exit__(self, *exc: object) -> None:
        for signum, handler in self._previous.items():
            signal.signal(signum, handler)
        self._previous.clear()

    def _handle(self, signum: int, frame: Any) -> None:
        if self.signum is None:
            self.signum = signum
        self.event.set()
        if self.raise_now:
            self.raise_now = False
            raise KeyboardInterrupt

    def interrupted(self) -> Interrupted:
        return Interrupted(self.signum or signal.SIGINT)


# ---- heartbeats ------------------------------------------------------------------------------


class _Heartbeat:
    """Records a trial's heartbeat now and then every ``interval`` seconds until stopped.

    With ask/tell Optuna starts none. The first one is recorded synchronously (an outage
    raises): a RUNNING trial without any heartbeat is never taken for stale. A beat that
    fails is tried again every second, so that the heartbeat is recorded again as soon as
    the database answers after an outage.
    """

    def __init__(
        self, storage: RDBStorage, trial_id: int, interval: float, retry: StorageRetry
    ) -> None:
        self._storage = storage
        self._trial_id = trial_id
        self._interval = interval
        self._retry = retry
        self._stop = threading.Event()
        self._thread = threading.Thread(
            target=self._beat, name=f"heartbeat-trial-{trial_id}", daemon=True
        )

    def start(self) -> None:
        self._storage.record_heartbeat(self._trial_id)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join()

    def _beat(self) -> None:
        failing_since: float | None = None
        pause = min(1.0, self._interval)
        while not self._stop.wait(self._interval if failing_since is None else pause):
            try:
                self._storage.record_heartbeat(self._trial_id)
            except Exception as exc:
                self._retry.note_failure()
                if failing_since is None:
                    failing_since = time.monotonic()
                    logger.warning(
                        "heartbeat of trial id %d failed (%s); retrying every %.0f s",
                        self._trial_id,
                        type(exc).__name__,
                        pause,
                        exc_info=not is_transient(exc),
                    )
                continue
            if failing_since is not None:
                self._retry.note_recovery()
                logger.warning(
                    "heartbeat of trial id %d recorded again after %.1f s",
                    self._trial_id,
                    time.monotonic() - failing_since,
                )
                failing_since = None


# ---- the worker ------------------------------------------------------------------------------


@dataclass
class _Claim:
    """A trial this worker holds: its heartbeat, candidate (or the error sampling it)."""

    trial: optuna.Trial
    heartbeat: _Heartbeat
    t0: float = field(default_factory=time.perf_counter)
    candidate: Candidate | None = None
    error: Exception | None = None


class _Worker:
    """The state of one worker process: its study, storage, evaluation process, signals."""

    def __init__(
        self,
        study: optuna.Study,
        storage: RDBStorage,
        url: str | None,
        artifacts: FileSystemArtifactStore,
        *,
        retry: StorageRetry,
        stop: _StopOnSignals,
        trial_timeout: float | Literal["auto"] | None,
        local_baseline: dict[str, dict[str, Any]] | None = None,
    ) -> None:
        self.study = study
        self.storage = storage
        self.url = url
        self.artifacts = artifacts
        self.retry = retry
        self.signals = stop
        self.spec: StudySpec = study_spec(study)
        # the study's problem packages into this machine's cache (from the artifact store)
        fetch_all(artifacts, self.spec.scenarios)
        self.study_id = storage.get_study_id_from_name(study.study_name)
        attrs = study.user_attrs
        awaited = attrs.get(BASELINE_BY_ATTR) == BASELINE_BY_WORKER
        missing = [
            k
            for k in (BASELINE_ATTR, PERIOD_ATTR)
            if k not in attrs and not (awaited and k == BASELINE_ATTR)
        ]
        if missing:
            raise InvalidStudySpecError(
                f"Study {study.study_name!r} has no {' or '.join(map(repr, missing))}: its "
                "creation did not finish. Create it anew (another name) with `ocptune tune`."
            )
        # None: the study waits for a worker to measure it (at the first claim)
        self.baseline: dict[str, dict[str, Any]] | None = attrs.get(BASELINE_ATTR)
        self.measured_baseline = False  # this worker measured and stored it
        self._measured: dict[str, dict[str, Any]] | None = None
        self.period = float(attrs[PERIOD_ATTR])
        self.interval = float(storage.heartbeat_interval or 5)
        # after an outage, others' heartbeats may be late by up to this much [s]: their
        # grace period, one back-off pause (they reconnect on their own schedule, up to
        # max_pause after this worker) and two heartbeats
        self.stale_quiet = (
            float(storage.grace_period or 2 * self.interval)
            + 1.2 * retry.max_pause
            + 2 * self.interval
        )
        self.name = worker_name()
        self.trial_timeout = trial_timeout
        self.timeout: float | None = None
        # the start of an evaluation process (and a waiting study's baseline) is bounded
        # by max(timeout, 300 s); the placeholder before the baseline is known is 60 s
        self.sandbox = (
            None
            if trial_timeout is None
            else Sandbox(self.spec, timeout=_MIN_TRIAL_TIMEOUT_S, stop=stop.event)
        )
        self._local_baseline = local_baseline
        if self.sandbox is not None:
            self.sandbox.local_baseline = local_baseline
        if self.baseline is not None:
            self._set_timeout(self.baseline)
        self._evaluator: Evaluator | None = None
        self._abandoned: optuna.Trial | None = None  # created, then the storage was lost
        self._out_dirs: list[Path] = []

    def __enter__(self) -> _Worker:
        return self

    def __exit__(self, *exc: object) -> None:
        if self.sandbox is not None:
            self.sandbox.close()

    def _set_timeout(self, baseline: dict[str, dict[str, Any]]) -> None:
        if self.trial_timeout is None:
            return
        auto = self.trial_timeout == "auto"
        self.timeout = default_trial_timeout(baseline) if auto else float(self.trial_timeout)
        if self.sandbox is not None:
            self.sandbox.timeout = self.timeout
        logger.info("study %s: trials time out after %g s", self.study.study_name, self.timeout)

    @property
    def evaluator(self) -> Evaluator:
        # in-process evaluation, built at the first trial
        if self._evaluator is None:
            self._evaluator = Evaluator(self.spec)
            if self._local_baseline is not None:
                self._evaluator.set_local_baseline(self._local_baseline)
        return self._evaluator

    @property
    def local_baseline(self) -> dict[str, dict[str, Any]] | None:
        """This worker's own baseline of the study, once measured (None before)."""
        if self.sandbox is not None:
            return self.sandbox.local_baseline
        if self._evaluator is not None:
            return self._evaluator._local_baseline
        return self._local_baseline

    def _call(self, fn: Callable[..., Any], *args: Any, what: str, **kwargs: Any) -> Any:
        return self.retry.call(fn, *args, what=what, **kwargs)

    # ---- one trial -----------------------------------------------------------------------
    def run_one(self) -> tuple[int, str, str] | str:
        """Claim, evaluate and record one trial: ``(number, outcome, fail reason or "")``;
        or why nothing was claimed (``"budget met"``, ``"paused"``, ``"stopped"``,
        ``"deleted"``). Raises :class:`Interrupted` after a signal, :class:`_BaselineFailed`
        if the study's baseline could not be measured."""
        if self.signals.event.is_set():
            raise self.signals.interrupted()
        try:
            claim = self._call(self._claim_once, what="claim a trial")
        except Exception:
            if self.signals.event.is_set():
                raise self.signals.interrupted() from None
            raise
        if isinstance(claim, str):
            return claim
        trial = claim.trial
        outcome: Outcome | None
        try:
            if claim.error is not None:
                exc = claim.error
                outcome = Outcome(kind="failed", reason=f"{type(exc).__name__}: {exc}")
                logger.error("trial %d failed while sampling", trial.number, exc_info=exc)
            else:
                self._call(trial.set_user_attr, "worker", self.name, what="store the worker")
                assert claim.candidate is not None
                outcome = self._evaluate(trial, claim.candidate)
            if outcome is None or (outcome.kind == _FAILED and self.signals.event.is_set()):
                # a finished result is kept; a failure after the signal is the interrupt's
                # (CasADi turns a KeyboardInterrupt into SystemError)
                raise self._end_interrupted(claim) from None
            kind = self._record(trial, outcome, time.perf_counter() - claim.t0)
            return trial.number, kind, outcome.reason if kind == _FAILED else ""
        except optuna.exceptions.UpdateFinishedTrialError:
            logger.warning(
                "trial %d was finished by another process while this worker evaluated it "
                "(taken for stale: were its heartbeats late?); its result is dropped, a "
                "retry carries on",
                trial.number,
            )
            return trial.number, _FAILED, "finished by another process"
        except Interrupted:
            raise
        except KeyboardInterrupt:  # in-process evaluation only
            raise self._end_interrupted(claim) from None
        except Exception as exc:
            if self.signals.event.is_set():
                raise self._end_interrupted(claim) from None
            if is_transient(exc):  # the storage stayed away for the whole retry window
                raise
            # recording the outcome failed (e.g. an attr the database refuses)
            logger.exception("trial %d could not be recorded", trial.number)
            reason = f"{type(exc).__name__}: {exc}"
            self._fail_quietly(trial, reason, claim.t0)
            return trial.number, _FAILED, reason
        finally:
            claim.heartbeat.stop()

    def _fail_quietly(self, trial: optuna.Trial, reason: str, t0: float) -> None:
        try:
            self._call(trial.set_user_attr, "fail_reason", reason, what="record the failure")
            self._call(trial.set_user_attr, "seconds", time.perf_counter() - t0, what="attrs")
            self._tell(trial, TrialState.FAIL)
        except optuna.exceptions.UpdateFinishedTrialError:
            # another worker failed it as stale meanwhile (its heartbeat was late)
            logger.debug("trial %d was finished by another process: %s", trial.number, reason)
        except Exception:
            logger.warning("could not record trial %d as failed", trial.number, exc_info=True)

    def _claim_once(self) -> _Claim | str:
        """Under the budget lock: fail stale trials, read the state, measure the baseline
        if the study waits for it, count, ask, first heartbeat, sample. A str: why nothing
        was claimed (:meth:`run_one`).

        Retried as a whole across an outage: the lock is gone with its connection, so the
        count is redone (a baseline measured already is not measured again). A trial this
        worker had created when the outage struck (its budget counted already) is taken up
        again if it is still RUNNING, whatever the state: its heartbeat recorded and its
        sampling completed (parameters sampled before are kept). If it had no heartbeat
        yet another worker may have failed it as an orphan meanwhile.
        """
        with budget_lock(self.url, self.study.study_name):
            if self.signals.event.is_set():
                raise self.signals.interrupted()
            trial = self._take_up_abandoned()
            if trial is None:
                try:
                    attrs = self.storage.get_study_user_attrs(self.study_id)
                except KeyError:
                    logger.warning("study %s was deleted", self.study.study_name)
                    return "deleted"
                self._fail_stale_trials()
                state = stored_state(attrs)
                if state != "running":
                    logger.info("study %s is %s: nothing is claimed", self.study.study_name, state)
                    return state
                if self.baseline is None:
                    self._take_baseline(attrs)
                trial = self._ask_within_budget()
                if trial is None:
                    return "budget met"
            claim = _Claim(
                trial=trial,
                heartbeat=_Heartbeat(self.storage, trial._trial_id, self.interval, self.retry),
            )
            try:
                claim.heartbeat.start()
                self._log_retry(trial)
                claim.candidate = self.spec.space.suggest(trial, self.period)
            except Exception as exc:
                if not is_transient(exc):
                    claim.error = exc  # recorded as the trial's failure
                    return claim
                claim.heartbeat.stop()
                self._abandoned = trial
                raise
            return claim

    def _take_baseline(self, attrs: Mapping[str, Any]) -> None:
        """Under the lock: the study's stored baseline; if there is none, measure it in the
        evaluation process (also this worker's local baseline) and store it."""
        stored = attrs.get(BASELINE_ATTR)
        if stored is None:
            measured = self._measure_baseline()
            self.storage.set_study_user_attr(self.study_id, BASELINE_BY_ATTR, self.name)
            self.storage.set_study_user_attr(self.study_id, BASELINE_ATTR, measured)
            self.measured_baseline = True
            logger.info("study %s: baseline measured and stored", self.study.study_name)
            stored = measured
        self.baseline = stored
        self._set_timeout(stored)

    def _measure_baseline(self) -> dict[str, dict[str, Any]]:
        if self._measured is not None:  # measured before an outage cut the claim short
            return self._measured
        name = self.study.study_name
        logger.info("study %s has no baseline yet: this worker measures it", name)
        t0 = time.perf_counter()
        if self.sandbox is not None:
            failed = self.sandbox.start()
            if self.signals.event.is_set():
                raise self.signals.interrupted()
            if failed is not None:
                logger.error(
                    "study %s: the baseline could not be measured: %s%s",
                    name,
                    failed.reason,
                    f"\n{failed.error.rstrip()}" if failed.error else "",
                )
                raise _BaselineFailed(failed.reason)
            measured = self.sandbox.local_baseline
            assert measured is not None
        else:
            try:
                measured = self.evaluator.local_baseline()
            except Exception as exc:
                logger.exception("study %s: the baseline could not be measured", name)
                raise _BaselineFailed(f"{type(exc).__name__}: {exc}") from exc
        self._measured = _jsonable(measured)
        logger.info("study %s: baseline measured in %.1f s", name, time.perf_counter() - t0)
        return self._measured

    def _take_up_abandoned(self) -> optuna.Trial | None:
        trial = self._abandoned
        if trial is None:
            return None
        state = self.storage.get_trial(trial._trial_id).state  # an outage: retried later
        self._abandoned = None
        if state != TrialState.RUNNING:
            logger.info("trial %d was failed while this worker was cut off", trial.number)
            return None
        logger.info("trial %d: claimed again after the outage", trial.number)
        return trial

    def _fail_stale_trials(self) -> None:
        """Under the lock: fail orphans (no heartbeat: no worker) and, unless this worker's
        storage failed lately, stale trials."""
        for trial_id in fail_orphaned_trials(self.storage, self.study_id):
            logger.warning("trial id %d was orphaned (no heartbeat): failed", trial_id)
        quiet = self.retry.quiet_for()
        if quiet < self.stale_quiet:
            logger.info(
                "not failing stale trials for %.0f s more: this worker's storage was "
                "unreachable %.0f s ago, others' heartbeats may be late for the same reason",
                self.stale_quiet - quiet,
                quiet,
            )
            return
        fail_stale_trials(self.study)

    def _ask_within_budget(self) -> optuna.Trial | None:
        study = self.study
        trials = study.get_trials(deepcopy=False, states=BUDGET_STATES)
        waiting = sum(t.state == TrialState.WAITING for t in trials)
        if len(trials) >= self.spec.n_trials and not waiting:
            return None
        with warnings.catch_warnings():
            # Optuna warns that heartbeats are meant for optimize(); ours are _Heartbeat's
            warnings.filterwarnings("ignore", "Heartbeat of storage", UserWarning)
            return study.ask()  # pops a WAITING retry first

    def _log_retry(self, trial: optuna.Trial) -> None:
        frozen = self.storage.get_trial(trial._trial_id)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)
            original = RetryHeartbeatStaleTrialCallback.retried_trial_number(frozen)
        if original is not None:
            logger.info(
                "trial %d retries trial %d; params %s",
                trial.number,
                original,
                _fmt_params(frozen.params),
            )

    # ---- evaluation ----------------------------------------------------------------------
    def _evaluate(self, trial: optuna.Trial, candidate: Candidate) -> Outcome | None:
        """The candidate's outcome; None if interrupted. Trajectories go to a temp dir that
        :meth:`_record` uploads and removes."""
        assert self.baseline is not None  # taken under the lock before any claim
        out_dir = Path(tempfile.mkdtemp(prefix="ocptune-trial-"))
        self._out_dirs.append(out_dir)
        stem = f"trial{trial.number}"
        # the multi-fidelity rule compares with the front as it stands when the trial starts
        front = None if self.spec.short_time is None else self._short_front()
        if self.sandbox is not None:
            return self.sandbox.evaluate(candidate, self.baseline, out_dir, stem, front)
        self.signals.raise_now = True
        try:
            if self.signals.event.is_set():
                return None
            return evaluate_candidate(
                self.evaluator, candidate, self.baseline, out_dir, stem, front
            )
        finally:
            self.signals.raise_now = False

    def _short_front(self) -> list[tuple[int, tuple[float, float]]]:
        """The short-run objectives of the study's current front (:mod:`tuner.fidelity`),
        read across an outage like every storage call."""
        return self._call(fidelity.front_short_values, self.study, what="read the front")

    def _record(self, trial: optuna.Trial, outcome: Outcome, seconds: float) -> str:
        """Store the outcome (retried across an outage) and return its kind."""
        try:
            if outcome.kind == "pruned":
                self._set_attrs(
                    trial, {**outcome.attrs, "prune_reason": outcome.reason, "seconds": seconds}
                )
                self._tell(trial, TrialState.PRUNED)
                logger.info(
                    "trial %d pruned in %.1f s: %s; params %s",
                    trial.number,
                    seconds,
                    outcome.reason,
                    _fmt_params(trial.params),
                )
                return _PRUNED
            if outcome.kind == "complete":
                assert outcome.values is not None
                self._set_attrs(trial, {**outcome.attrs, "seconds": seconds})
                self._set_constraints(trial, outcome.attrs.get(CONSTRAINT_ATTR))
                self._store_artifacts(trial, outcome)
                self._tell(trial, TrialState.COMPLETE, list(outcome.values))
                logger.info(
                    "trial %d complete in %.1f s: J1 %.4g, J2 %.4g; params %s",
                    trial.number,
                    seconds,
                    *outcome.values,
                    _fmt_params(trial.params),
                )
                return _COMPLETE
            logger.error(
                "trial %d failed after %.1f s: %s; params %s%s",
                trial.number,
                seconds,
                outcome.reason,
                _fmt_params(trial.params),
                f"\n{outcome.error.rstrip()}" if outcome.error else "",
            )
            attrs: dict[str, Any] = {**outcome.attrs, "fail_reason": outcome.reason}
            self._set_attrs(trial, {**attrs, "seconds": seconds})
            if outcome.timed_out:
                self._call(self._fail_and_retry, trial, "timeout", what="fail a timed-out trial")
            else:
                self._tell(trial, TrialState.FAIL)
            return _FAILED
        finally:
            self._remove_out_dirs()

    def _remove_out_dirs(self) -> None:
        for path in self._out_dirs:
            shutil.rmtree(path, ignore_errors=True)
        self._out_dirs.clear()

    def _set_attrs(self, trial: optuna.Trial, attrs: Mapping[str, Any]) -> None:
        for key, value in _jsonable(dict(attrs)).items():
            self._call(trial.set_user_attr, key, value, what=f"store attrs of trial {trial.number}")

    def _set_constraints(self, trial: optuna.Trial, values: Any) -> None:
        """A study with constraints: the trial's values as Optuna's constraints by name
        (:func:`tuner.study.set_trial_constraints`), before it is told."""
        if values is not None:
            self._call(
                set_trial_constraints, trial, values, what=f"store constraints of {trial.number}"
            )

    def _tell(
        self, trial: optuna.Trial, state: TrialState, values: list[float] | None = None
    ) -> None:
        """``study.tell``, retried; a retry finds the trial finished in ``state`` if the
        earlier attempt committed but its answer was lost."""
        attempts = 0

        def once() -> None:
            nonlocal attempts
            attempts += 1
            if attempts > 1 and self.storage.get_trial(trial._trial_id).state == state:
                return
            if self.storage.get_trial(trial._trial_id).state.is_finished():
                raise optuna.exceptions.UpdateFinishedTrialError(
                    f"trial {trial.number} is finished already"
                )
            self.study.tell(trial, values, state=state)

        self._call(once, what=f"tell trial {trial.number}")

    def _fail_and_retry(self, trial: optuna.Trial, why: Literal["timeout", "interrupt"]) -> None:
        """Under the budget lock (like stale trials): FAIL the trial and re-enqueue its
        parameters as WAITING — once for a timeout, always for an interrupt."""
        with budget_lock(self.url, self.study.study_name, timeout=_STOP_RETRY_S):
            self._fail_and_enqueue(trial, why)

    def _fail_and_enqueue(self, trial: optuna.Trial, why: Literal["timeout", "interrupt"]) -> None:
        frozen = self.storage.get_trial(trial._trial_id)
        if frozen.state != TrialState.FAIL:
            if frozen.state.is_finished():
                raise optuna.exceptions.UpdateFinishedTrialError(
                    f"trial {trial.number} is finished already"
                )
            self.study.tell(trial, state=TrialState.FAIL)
        system_attrs = {
            k: v for k, v in frozen.system_attrs.items() if not k.startswith("artifacts:")
        }
        history = [*system_attrs.get("retry_history", []), frozen.number]
        timeouts = int(system_attrs.get(TIMEOUTS_ATTR, 0)) + (why == "timeout")
        if why == "timeout" and timeouts > 1:
            logger.warning(
                "trial %d timed out again (a retry of trial %s): not retried",
                frozen.number,
                system_attrs.get("failed_trial"),
            )
            return
        if not frozen.params:
            return  # nothing sampled: nothing to repeat
        system_attrs.update(
            failed_trial=system_attrs.get("failed_trial", frozen.number),
            retry_history=history,
            **{TIMEOUTS_ATTR: timeouts},
        )
        self.study.add_trial(
            optuna.create_trial(
                state=TrialState.WAITING,
                params=frozen.params,
                distributions=frozen.distributions,
                system_attrs=system_attrs,
            )
        )
        logger.info("trial %d (%s) is enqueued again", frozen.number, why)

    def _end_interrupted(self, claim: _Claim) -> Interrupted:
        """Record the held trial FAIL "interrupted" and re-enqueue it; the exception to
        raise."""
        trial = claim.trial
        signum = self.signals.signum or signal.SIGINT
        if self.sandbox is not None:
            self.sandbox.kill()
        self._remove_out_dirs()
        # a short window of its own: a stopping worker does not wait out an outage
        retry = StorageRetry(self.url, _STOP_RETRY_S)
        try:
            for key, value in (
                ("fail_reason", INTERRUPTED),
                ("interrupt_signal", signal.Signals(signum).name),
                ("seconds", time.perf_counter() - claim.t0),
            ):
                retry.call(trial.set_user_attr, key, value, what="record the interrupt")
            try:
                retry.call(self._fail_and_retry, trial, "interrupt", what="fail the trial")
            except LockTimeoutError:
                retry.call(self._fail_and_enqueue, trial, "interrupt", what="fail the trial")
            logger.warning("trial %d interrupted (%s)", trial.number, signal.Signals(signum).name)
        except optuna.exceptions.UpdateFinishedTrialError:
            logger.debug("trial %d was finished by another process meanwhile", trial.number)
        except Exception:
            logger.warning(
                "could not record trial %d as interrupted; it is retried once its heartbeat "
                "is stale",
                trial.number,
                exc_info=True,
            )
        return Interrupted(signum)

    def _store_artifacts(self, trial: optuna.Trial, outcome: Outcome) -> None:
        """Upload each scenario's trajectories; a failure is logged, the values still count."""
        error = outcome.artifact_error
        ids: dict[str, str] = {}
        if not error:
            try:
                for name, path in outcome.files.items():
                    ids[name] = self._call(
                        self._upload, trial, path, what=f"store the trajectories of {name}"
                    )
            except Exception as exc:
                if is_transient(exc):
                    raise
                logger.exception("trial %d: storing the trajectories failed", trial.number)
                error = f"{type(exc).__name__}: {exc}"
        if error:
            self._call(trial.set_user_attr, "artifact_error", error, what="store attrs")
            return
        self._call(trial.set_user_attr, "artifacts", ids, what="store attrs")

    def _upload(self, trial: optuna.Trial, path: str) -> str:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)
            return optuna.artifacts.upload_artifact(
                artifact_store=self.artifacts, file_path=path, study_or_trial=trial
            )


def _error_key(reason: str) -> str:
    """A fail reason without its numbers: the same fault on other candidates matches."""
    return re.sub(r"(package:[0-9a-f]{64})|[-+]?\d[\d.eE+-]*", lambda m: m.group(1) or "#", reason)


def _fmt_params(params: Mapping[str, Any]) -> str:
    return ", ".join(
        f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}" for k, v in params.items()
    )
