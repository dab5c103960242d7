"""Workers on one PostgreSQL study: exact budget, retries of killed workers, pruned trials.

Cheap studies: ``pendulum1`` cut to a fraction of a second (trials of 20-300 ms), and for
the kill test ``oos_tracking`` on the RK4 plant (its first trial, which measures the
worker's own baseline, takes ~1-2 s). Storage options of 1 s heartbeats and a 3 s grace
period make a killed worker's trial stale quickly. Skipped without PostgreSQL
(``$OCPTUNE_TEST_PG_URL``, default the local server's database ``test``).
"""

from __future__ import annotations

import multiprocessing
import os
import signal
import threading
import time
import uuid
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import optuna
import pytest
from optuna.storages import RetryHeartbeatStaleTrialCallback
from optuna.trial import TrialState

from ocptune.storage import make_storage
from ocptune.tuner import runner
from ocptune.tuner.errors import InfeasibleCandidate
from ocptune.tuner.objective import Evaluator
from ocptune.tuner.space import SearchSpace
from ocptune.tuner.spec import StudySpec
from ocptune.tuner.study import create_study, load_study
from ocptune.tuner.worker import run_worker

pytestmark = [
    pytest.mark.filterwarnings("ignore::optuna.exceptions.ExperimentalWarning"),
    pytest.mark.filterwarnings("ignore:Heartbeat of storage:UserWarning"),
]

FAST = {"heartbeat_interval": 1, "grace_period": 3}
DONE = (TrialState.COMPLETE, TrialState.PRUNED)


def pendulum_spec(n_trials: int, sim_time: float = 0.1, **space: Any) -> StudySpec:
    bounds = {
        "nodes": (1, 2),
        "intervals": (1, 3),
        "length_bounds": (0.1, 1.0),
        "horizon_bounds": (0.3, 2.0),
    }
    return StudySpec(
        scenarios=("pendulum1",),
        sim_time=sim_time,
        space=SearchSpace(**{**bounds, **space}),
        n_trials=n_trials,
    )


@pytest.fixture
def study_name(pg_url: str) -> Iterator[str]:
    name = f"test-workers-{uuid.uuid4().hex[:12]}"
    yield name
    storage = make_storage(pg_url)
    try:
        optuna.delete_study(study_name=name, storage=storage)
    except KeyError:
        pass


def new_study(name: str, url: str, spec: StudySpec) -> optuna.Study:
    return create_study(name, make_storage(url, create_tables=True, **FAST), spec)


def trials_of(name: str, url: str) -> list[optuna.trial.FrozenTrial]:
    return load_study(name, make_storage(url), worker_seed=0).get_trials(deepcopy=False)


def param_key(trial: optuna.trial.FrozenTrial) -> tuple:
    return tuple(sorted(trial.params.items()))


def start_worker(ctx: Any, name: str, url: str, tmp_path: Path) -> Any:
    p = ctx.Process(
        target=run_worker,
        args=(name, url),
        kwargs={"artifact_dir": str(tmp_path / "artifacts"), "storage_options": FAST},
    )
    p.start()
    return p


def test_three_workers_meet_the_budget_exactly(pg_url: str, study_name: str, tmp_path) -> None:
    n = 12
    new_study(study_name, pg_url, pendulum_spec(n, sim_time=0.3))
    ctx = multiprocessing.get_context("spawn")
    procs = [start_worker(ctx, study_name, pg_url, tmp_path) for _ in range(3)]
    for p in procs:
        p.join(timeout=120)
    assert [p.exitcode for p in procs] == [0, 0, 0]

    trials = trials_of(study_name, pg_url)
    assert sorted(t.number for t in trials) == list(range(n))  # none beyond the budget
    assert all(t.state in DONE for t in trials)
    assert len({param_key(t) for t in trials}) == n  # no parameter set evaluated twice
    assert len({t.user_attrs["worker"] for t in trials}) >= 2  # they did work concurrently
    complete = [t for t in trials if t.state == TrialState.COMPLETE]
    assert complete and all(len(t.values) == 2 for t in complete)
    for t in complete:  # every scenario's trajectories are stored
        (artifact_id,) = t.user_attrs["artifacts"].values()
        assert (tmp_path / "artifacts" / artifact_id).is_file()


def oos_spec(n_trials: int) -> StudySpec:
    """Trials of ~0.3-1.5 s; a worker's first one measures its baseline too (~2 s)."""
    return StudySpec(
        scenarios=("oos_tracking",),
        scenario_options={"oos_tracking": {"plant": "rk4"}},
        sim_time=15.0,
        space=SearchSpace(intervals=(1, 3), length_bounds=(0.2, 1.0), horizon_bounds=(0.5, 2.0)),
        n_trials=n_trials,
    )


def kill_during_a_trial(name: str, url: str, tmp_path: Path) -> optuna.trial.FrozenTrial:
    """Start a worker, SIGKILL it while it evaluates a trial; return that trial.

    "Evaluates": RUNNING with the candidate sampled (the ``worker`` attr is set after
    sampling; a trial killed before has no parameters for its retry to repeat).
    """
    ctx = multiprocessing.get_context("spawn")
    for _attempt in range(3):  # the kill may land between two trials: then try again
        p = start_worker(ctx, name, url, tmp_path)
        deadline = time.monotonic() + 60
        running: list[optuna.trial.FrozenTrial] = []
        while not running and time.monotonic() < deadline and p.is_alive():
            time.sleep(0.02)
            running = [
                t
                for t in trials_of(name, url)
                if t.state == TrialState.RUNNING and "worker" in t.user_attrs
            ]
        os.kill(p.pid, signal.SIGKILL)
        p.join(timeout=10)
        assert p.exitcode == -signal.SIGKILL
        still = [t for t in trials_of(name, url) if t.state == TrialState.RUNNING]
        if still:
            (killed,) = still
            return killed
    pytest.fail("could not kill the worker during a trial")


def retries_of(trials: Any, number: int) -> list[optuna.trial.FrozenTrial]:
    return [t for t in trials if RetryHeartbeatStaleTrialCallback.retried_trial_number(t) == number]


def test_a_killed_workers_trial_is_failed_and_retried(
    pg_url: str, study_name: str, tmp_path
) -> None:
    n = 3
    new_study(study_name, pg_url, oos_spec(n))
    killed = kill_during_a_trial(study_name, pg_url, tmp_path)

    time.sleep(FAST["grace_period"] + 1.5)  # its heartbeat goes stale
    report = run_worker(
        study_name, pg_url, artifact_dir=tmp_path / "artifacts", storage_options=FAST
    )

    trials = {t.number: t for t in trials_of(study_name, pg_url)}
    assert trials[killed.number].state == TrialState.FAIL
    (retry,) = retries_of(trials.values(), killed.number)
    assert retry.params == killed.params and retry.state in DONE
    assert retry.number in report.trials  # evaluated by the other worker
    assert retry.system_attrs["failed_trial"] == killed.number
    assert sum(t.state in DONE for t in trials.values()) == n
    assert sum(t.state == TrialState.FAIL for t in trials.values()) == 1


def test_tune_finishes_the_trial_of_a_worker_that_died_last(
    pg_url: str, study_name: str, tmp_path, monkeypatch: pytest.MonkeyPatch
) -> None:
    # budget 1: the dead worker's RUNNING trial takes it all, so tune's worker stops at
    # once and tune itself must wait for the heartbeat to go stale and run the retry
    new_study(study_name, pg_url, oos_spec(1))
    killed = kill_during_a_trial(study_name, pg_url, tmp_path)
    # keep the dead trial's heartbeat fresh until tune's own workers have exited, so that
    # they cannot retry it themselves, however slowly they start
    storage = make_storage(pg_url, **FAST)
    beating = threading.Event()
    beating.set()

    def heartbeat() -> None:
        while beating.is_set():
            storage.record_heartbeat(killed._trial_id)
            time.sleep(0.3)

    beat = threading.Thread(target=heartbeat)
    beat.start()
    finish_leftovers = runner._finish_leftovers

    def after_the_workers(*args: Any, **kwargs: Any) -> Any:
        beating.clear()
        beat.join()
        return finish_leftovers(*args, **kwargs)

    monkeypatch.setattr(runner, "_finish_leftovers", after_the_workers)
    try:
        summary = runner.tune(
            study_name,
            pg_url,
            None,
            workers=1,
            artifact_dir=tmp_path / "artifacts",
            progress=False,
            storage_options=FAST,
        )
    finally:
        beating.clear()
        beat.join()
    assert summary["created"] is False and summary["budget_met"]
    assert (summary["done"], summary["failed"], summary["running"]) == (1, 1, 0)
    (retry,) = retries_of(trials_of(study_name, pg_url), killed.number)
    assert retry.params == killed.params and retry.state in DONE
    assert [w["evaluated"] for w in summary["workers"]] == [0, 1]  # spawned, in-process


def test_a_worker_started_after_the_budget_is_met_exits_at_once(
    pg_url: str, study_name: str, tmp_path, request: pytest.FixtureRequest
) -> None:
    new_study(study_name, pg_url, pendulum_spec(2))
    first = run_worker(study_name, pg_url, artifact_dir=tmp_path, storage_options=FAST)
    assert (first.evaluated, first.stop_reason) == (2, "budget met")

    request.getfixturevalue("no_evaluation")  # "at once": no evaluation process, no baseline
    late = run_worker(study_name, pg_url, artifact_dir=tmp_path, storage_options=FAST)
    assert late.stop_reason == "budget met"
    assert (late.evaluated, late.completed, late.pruned, late.failed) == (0, 0, 0, 0)
    assert len(trials_of(study_name, pg_url)) == 2


def test_infeasible_and_failing_trials_are_recorded_and_the_study_goes_on(
    pg_url: str, study_name: str, tmp_path, monkeypatch: pytest.MonkeyPatch
) -> None:
    n = 4
    new_study(study_name, pg_url, pendulum_spec(n))
    real = Evaluator.evaluate
    calls = []

    def evaluate(self: Evaluator, candidate: Any, baseline: Any, short_front: Any = None) -> Any:
        calls.append(candidate)
        if len(calls) == 1:
            raise InfeasibleCandidate("forced for the test", {"borders": [0.0, 1.0]})
        if len(calls) == 2:
            raise RuntimeError("boom")
        return real(self, candidate, baseline)

    monkeypatch.setattr(Evaluator, "evaluate", evaluate)
    report = run_worker(  # in this process: the patched evaluator is used
        study_name, pg_url, artifact_dir=tmp_path, storage_options=FAST, trial_timeout=None
    )

    trials = {t.number: t for t in trials_of(study_name, pg_url)}
    assert trials[0].state == TrialState.PRUNED
    assert trials[0].user_attrs["prune_reason"] == "forced for the test"
    assert trials[0].user_attrs["borders"] == [0.0, 1.0]
    assert trials[1].state == TrialState.FAIL
    assert trials[1].user_attrs["fail_reason"] == "RuntimeError: boom"
    assert sum(t.state in DONE for t in trials.values()) == n  # the failure was replaced
    assert (report.evaluated, report.failed) == (n + 1, 1) and report.pruned >= 1


def test_a_space_whose_mpc_fails_yields_pruned_trials(
    pg_url: str, study_name: str, tmp_path
) -> None:
    # one long interval and few nodes: the pendulum MPC loses most solves
    spec = pendulum_spec(3, intervals=(1, 1), length_bounds=(0.85, 1.0), horizon_bounds=(0.85, 1.0))
    new_study(study_name, pg_url, spec)
    report = run_worker(
        study_name, pg_url, artifact_dir=tmp_path, storage_options=FAST, worker_seed=0
    )
    trials = trials_of(study_name, pg_url)
    pruned = [t for t in trials if t.state == TrialState.PRUNED]
    assert pruned and all("fallbacks" in t.user_attrs["prune_reason"] for t in pruned)
    assert report.pruned == len(pruned) and sum(t.state in DONE for t in trials) == 3


def test_a_worker_whose_trials_keep_failing_stops(
    pg_url: str, study_name: str, tmp_path, monkeypatch: pytest.MonkeyPatch
) -> None:
    new_study(study_name, pg_url, pendulum_spec(10))

    def evaluate(self: Evaluator, candidate: Any, baseline: Any, short_front: Any = None) -> Any:
        raise OSError("disk full")

    monkeypatch.setattr(Evaluator, "evaluate", evaluate)
    report = run_worker(
        study_name,
        pg_url,
        artifact_dir=tmp_path,
        storage_options=FAST,
        max_consecutive_failures=2,
        trial_timeout=None,  # in this process: the patched evaluator is used
    )
    assert (report.evaluated, report.failed) == (2, 2)
    assert report.stop_reason == "2 trials in a row failed with OSError: disk full"
    assert report.gave_up
