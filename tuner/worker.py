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
2. without the lock: simulates the candidate on every scenario, stores its attrs and
   trajectories and tells the objectives — or PRUNED with ``prune_reason`` if the
   candidate is infeasible, or FAIL with ``fail_reason`` if anything else went wrong.

So no trial is created beyond the budget except to replace failed ones: a study of
``n_trials`` ends with exactly ``n_trials`` COMPLETE + PRUNED trials, numbered 0..n-1
unless some failed.

Trial user attrs written here besides :attr:`tuner.objective.Evaluation.attrs`:
``worker`` (``host:pid``), ``seconds`` (evaluation time [s]), ``artifacts`` (scenario →
artifact id of its ``.npz`` trajectories, see :func:`storage.artifact_store`) and either
``prune_reason`` or ``fail_reason``.
"""

from __future__ import annotations

import logging
import os
import re
import socket
import tempfile
import threading
import time
import warnings
from collections.abc import Mapping
from contextlib import ExitStack
from dataclasses import asdict, dataclass
from pathlib import Path
from types import TracebackType
from typing import Any

import optuna
from optuna.artifacts import FileSystemArtifactStore
from optuna.storages import RDBStorage, RetryHeartbeatStaleTrialCallback
from optuna.trial import TrialState

from ocptune.sim.runner import ClosedLoopResult
from ocptune.storage import artifact_store, budget_lock, make_storage
from ocptune.tuner.errors import InfeasibleCandidate, InvalidStudySpecError
from ocptune.tuner.objective import Evaluation, Evaluator
from ocptune.tuner.spec import StudySpec
from ocptune.tuner.study import BASELINE_ATTR, PERIOD_ATTR, _jsonable, load_study, study_spec

__all__ = ["BUDGET_STATES", "WorkerReport", "fail_stale_trials", "run_worker"]

logger = logging.getLogger(__name__)

#: states of trials that hold a share of the study's budget
BUDGET_STATES = (TrialState.COMPLETE, TrialState.PRUNED, TrialState.RUNNING, TrialState.WAITING)

_COMPLETE, _PRUNED, _FAILED = "complete", "pruned", "failed"


@dataclass(frozen=True, kw_only=True)
class WorkerReport:
    """What one :func:`run_worker` call did.

    ``evaluated = completed + pruned + failed``; ``seconds`` is the worker's wall time [s]
    from start to stop; ``trials`` the numbers of the trials it evaluated; ``stop_reason``
    why it stopped (``"budget met"``, ``"stop_after"`` or the repeated failure, when
    ``gave_up`` is True).
    """

    study: str
    evaluated: int
    completed: int
    pruned: int
    failed: int
    seconds: float
    trials: tuple[int, ...] = ()
    stop_reason: str = "budget met"
    gave_up: bool = False

    def as_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["trials"] = list(self.trials)
        return d


def run_worker(
    study_name: str,
    storage_url: str | None,
    *,
    artifact_dir: str | Path | None = None,
    worker_seed: int | None = None,
    stop_after: int | None = None,
    storage_options: Mapping[str, Any] | None = None,
    max_consecutive_failures: int = 5,
) -> WorkerReport:
    """Evaluate trials of the existing study ``study_name`` until its budget is met.

    Parameters
    ----------
    study_name : str
        A study created by :func:`tuner.study.create_study` (e.g. by ``ocptune tune``).
    storage_url : str or None
        Its storage (None: :data:`storage.DEFAULT_URL`).
    artifact_dir : path or None
        Where trajectories go (default :func:`storage.default_artifact_dir`).
    worker_seed : int or None
        Offset of this worker's sampler seed (default: the process id); see
        :func:`tuner.study.load_study`.
    stop_after : int or None
        Evaluate at most this many trials, then return even if budget is left.
    storage_options : mapping or None
        ``heartbeat_interval``, ``grace_period``, ``max_retry`` for
        :func:`storage.make_storage` (every process of a study should use the same).
    max_consecutive_failures : int
        Stop after this many trials in a row FAILED (not pruned) with the same error (its
        type and message, numbers aside): something is wrong with this worker, its machine
        or the code, not with the candidates. Different errors in a row do not stop it.

    Returns
    -------
    WorkerReport
        Counts of what this worker evaluated. It returns at once, having evaluated nothing,
        if the budget is already taken.

    A failing trial never stops the worker (it is recorded FAIL with ``fail_reason`` and the
    next one is claimed); ``KeyboardInterrupt``/``SystemExit`` record the running trial as
    FAIL and propagate.
    """
    if stop_after is not None and (not isinstance(stop_after, int) or stop_after < 1):
        raise ValueError(f"`stop_after >= 1` must hold (or None), but got {stop_after=}.")
    if max_consecutive_failures < 1:
        raise ValueError(
            f"`max_consecutive_failures >= 1` must hold, but got {max_consecutive_failures=}."
        )
    t_start = time.perf_counter()
    options = dict(storage_options or {})
    options.pop("create_tables", None)
    storage = make_storage(storage_url, create_tables=False, **options)
    with budget_lock(storage_url, study_name):  # the creator holds it until the baseline is in
        study = load_study(study_name, storage, worker_seed=worker_seed)
    worker = _Worker(study, storage, storage_url, artifact_store(artifact_dir, url=storage_url))
    counts = {_COMPLETE: 0, _PRUNED: 0, _FAILED: 0}
    numbers: list[int] = []
    stop_reason = "budget met"
    failures_in_a_row = 0
    last_error: str | None = None
    while True:
        if stop_after is not None and len(numbers) >= stop_after:
            stop_reason = "stop_after"
            break
        done = worker.run_one()
        if done is None:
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
            logger.error(
                "study %s: %s; this worker stops (see the tracebacks above)",
                study_name,
                stop_reason,
            )
            break
    report = WorkerReport(
        study=study_name,
        evaluated=len(numbers),
        completed=counts[_COMPLETE],
        pruned=counts[_PRUNED],
        failed=counts[_FAILED],
        seconds=time.perf_counter() - t_start,
        trials=tuple(numbers),
        stop_reason=stop_reason,
        gave_up=failures_in_a_row >= max_consecutive_failures,
    )
    logger.info(
        "study %s: worker stops (%s) after %d trials (%d complete, %d pruned, %d failed) in %.1f s",
        study_name,
        stop_reason,
        report.evaluated,
        report.completed,
        report.pruned,
        report.failed,
        report.seconds,
    )
    return report


def fail_stale_trials(study: optuna.Study) -> None:
    """Fail the study's stale trials; the storage's retry callback re-enqueues them."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)
        optuna.storages.fail_stale_trials(study)


class _Heartbeat:
    """Records a trial's heartbeat now and then every ``interval`` seconds until exit.

    With ask/tell Optuna starts none. The first one is recorded synchronously: a RUNNING
    trial without any heartbeat is never taken for stale.
    """

    def __init__(self, storage: RDBStorage, trial_id: int, interval: float) -> None:
        self._storage = storage
        self._trial_id = trial_id
        self._interval = interval
        self._stop = threading.Event()
        self._thread = threading.Thread(
            target=self._beat, name=f"heartbeat-trial-{trial_id}", daemon=True
        )

    def __enter__(self) -> _Heartbeat:
        self._storage.record_heartbeat(self._trial_id)
        self._thread.start()
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self._stop.set()
        self._thread.join()

    def _beat(self) -> None:
        while not self._stop.wait(self._interval):
            try:
                self._storage.record_heartbeat(self._trial_id)
            except Exception:  # a hiccup of the database; the next beat may pass
                logger.warning("heartbeat of trial id %d failed", self._trial_id, exc_info=True)


class _Worker:
    """The state of one worker process: its study, storage, evaluator and baseline."""

    def __init__(
        self,
        study: optuna.Study,
        storage: RDBStorage,
        url: str | None,
        artifacts: FileSystemArtifactStore,
    ) -> None:
        self.study = study
        self.storage = storage
        self.url = url
        self.artifacts = artifacts
        self.spec: StudySpec = study_spec(study)
        attrs = study.user_attrs
        missing = [k for k in (BASELINE_ATTR, PERIOD_ATTR) if k not in attrs]
        if missing:
            raise InvalidStudySpecError(
                f"Study {study.study_name!r} has no {' or '.join(map(repr, missing))}: its "
                "creation did not finish. Create it anew (another name) with `ocptune tune`."
            )
        self.baseline: dict[str, dict[str, Any]] = attrs[BASELINE_ATTR]
        self.period = float(attrs[PERIOD_ATTR])
        self.interval = float(storage.heartbeat_interval or 5)
        self.name = f"{socket.gethostname()}:{os.getpid()}"
        self._evaluator: Evaluator | None = None

    @property
    def evaluator(self) -> Evaluator:
        # built at the first trial: a worker that finds the budget met builds nothing
        if self._evaluator is None:
            self._evaluator = Evaluator(self.spec)
        return self._evaluator

    # ---- one trial -----------------------------------------------------------------------
    def run_one(self) -> tuple[int, str, str] | None:
        """Claim, evaluate and record one trial: ``(number, outcome, fail reason or "")``;
        None: budget met."""
        study = self.study
        with ExitStack() as trial_scope:
            locked = trial_scope.enter_context(ExitStack())
            locked.enter_context(budget_lock(self.url, study.study_name))
            fail_stale_trials(study)
            trial = self._ask_within_budget()
            if trial is None:
                return None
            t0 = time.perf_counter()
            try:
                trial_scope.enter_context(_Heartbeat(self.storage, trial._trial_id, self.interval))
                self._log_retry(trial)
                try:
                    candidate = self.spec.space.suggest(trial, self.period)
                finally:
                    locked.close()  # claimed and sampled: other workers may go on
                trial.set_user_attr("worker", self.name)
                return trial.number, self._evaluate(trial, candidate, t0), ""
            except optuna.exceptions.UpdateFinishedTrialError:
                logger.warning(
                    "trial %d was finished by another process while this worker evaluated it "
                    "(taken for stale: were its heartbeats late?); its result is dropped, a "
                    "retry carries on",
                    trial.number,
                )
                return trial.number, _FAILED, "finished by another process"
            except (KeyboardInterrupt, SystemExit) as exc:
                self._tell_failed(trial, f"interrupted ({type(exc).__name__})", t0)
                raise
            except Exception as exc:
                logger.exception(
                    "trial %d failed after %.1f s; params %s",
                    trial.number,
                    time.perf_counter() - t0,
                    _fmt_params(trial.params),
                )
                reason = f"{type(exc).__name__}: {exc}"
                self._tell_failed(trial, reason, t0)
                return trial.number, _FAILED, reason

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
                "trial %d retries trial %d (its worker stopped sending heartbeats); params %s",
                trial.number,
                original,
                _fmt_params(frozen.params),
            )

    def _evaluate(self, trial: optuna.Trial, candidate: Any, t0: float) -> str:
        study = self.study
        try:
            evaluation = self.evaluator.evaluate(candidate, self.baseline)
        except InfeasibleCandidate as exc:
            seconds = time.perf_counter() - t0
            self._set_attrs(trial, {**exc.attrs, "prune_reason": exc.reason, "seconds": seconds})
            study.tell(trial, state=TrialState.PRUNED)
            logger.info(
                "trial %d pruned in %.1f s: %s; params %s",
                trial.number,
                seconds,
                exc.reason,
                _fmt_params(trial.params),
            )
            return _PRUNED
        seconds = time.perf_counter() - t0
        self._set_attrs(trial, {**evaluation.attrs, "seconds": seconds})
        self._store_artifacts(trial, evaluation)
        study.tell(trial, list(evaluation.values))
        logger.info(
            "trial %d complete in %.1f s: J1 %.4g, J2 %.4g; params %s",
            trial.number,
            seconds,
            *evaluation.values,
            _fmt_params(trial.params),
        )
        return _COMPLETE

    @staticmethod
    def _set_attrs(trial: optuna.Trial, attrs: Mapping[str, Any]) -> None:
        for key, value in _jsonable(dict(attrs)).items():
            trial.set_user_attr(key, value)

    def _store_artifacts(self, trial: optuna.Trial, evaluation: Evaluation) -> None:
        """Upload each scenario's trajectories; a failure is logged, the values still count."""
        try:
            ids = self._upload(trial, evaluation.results)
        except Exception as exc:
            logger.exception("trial %d: storing the trajectories failed", trial.number)
            trial.set_user_attr("artifact_error", f"{type(exc).__name__}: {exc}")
            return
        trial.set_user_attr("artifacts", ids)

    def _upload(self, trial: optuna.Trial, results: Mapping[str, ClosedLoopResult]) -> dict:
        ids = {}
        with tempfile.TemporaryDirectory(prefix="ocptune-trial-") as tmp:
            for name, result in results.items():
                npz = result.save(Path(tmp) / f"trial{trial.number}_{name}")
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)
                    ids[name] = optuna.artifacts.upload_artifact(
                        artifact_store=self.artifacts, file_path=str(npz), study_or_trial=trial
                    )
        return ids

    def _tell_failed(self, trial: optuna.Trial, reason: str, t0: float) -> None:
        try:
            trial.set_user_attr("fail_reason", reason)
            trial.set_user_attr("seconds", time.perf_counter() - t0)
            self.study.tell(trial, state=TrialState.FAIL)
        except optuna.exceptions.UpdateFinishedTrialError:
            pass  # already finished by another process
        except Exception:
            logger.warning("could not record trial %d as failed", trial.number, exc_info=True)


def _error_key(reason: str) -> str:
    """A fail reason without its numbers: the same fault on other candidates matches."""
    return re.sub(r"[-+]?\d[\d.eE+-]*", "#", reason)


def _fmt_params(params: Mapping[str, Any]) -> str:
    return ", ".join(
        f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}" for k, v in params.items()
    )
