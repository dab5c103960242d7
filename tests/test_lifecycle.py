"""A study's lifecycle on the real PostgreSQL: creation without a baseline, enqueued
configurations, states and transitions, status, deletion; workers that honour the state.

The studies are cheap ``pendulum1`` ones; most tests make their trials by hand (states,
heartbeats, attrs set here), so what the status must show is known from outside. Workers
run in this process (``trial_timeout=None``) except in the ``tune`` test.
"""

from __future__ import annotations

import threading
import uuid
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import optuna
import pytest
import sqlalchemy
from optuna.trial import TrialState

from ocptune.storage import LockTimeoutError, budget_lock, make_storage
from ocptune.tuner import (
    InvalidStudySpecError,
    InvalidTransitionError,
    SearchSpace,
    StudyBusyError,
    StudySpec,
    UnknownStudyError,
    create_study,
    delete_study,
    pause_study,
    queue_studies,
    resume_study,
    runner,
    stop_study,
    study_status,
)
from ocptune.tuner.study import BASELINE_ATTR, SPEC_ATTR
from ocptune.tuner.worker import run_worker

pytestmark = [
    pytest.mark.filterwarnings("ignore::optuna.exceptions.ExperimentalWarning"),
    pytest.mark.filterwarnings("ignore:Heartbeat of storage:UserWarning"),
]

FAST = {"heartbeat_interval": 1, "grace_period": 3}
SPACE = SearchSpace(
    nodes=(1, 2), intervals=(1, 3), length_bounds=(0.1, 1.0), horizon_bounds=(0.3, 2.0)
)


def spec(n_trials: int = 4) -> StudySpec:
    return StudySpec(scenarios=("pendulum1",), sim_time=0.1, space=SPACE, n_trials=n_trials)


@pytest.fixture
def names(pg_url: str) -> Iterator[list[str]]:
    """Unique study names, deleted afterwards."""
    made: list[str] = []
    yield made
    storage = make_storage(pg_url)
    for name in made:
        try:
            optuna.delete_study(study_name=name, storage=storage)
        except KeyError:
            pass


def new_name(names: list[str]) -> str:
    names.append(f"test-life-{uuid.uuid4().hex[:12]}")
    return names[-1]


def waiting_study(url: str, names: list[str], **kwargs: Any) -> tuple[str, optuna.Study]:
    name = new_name(names)
    storage = make_storage(url, create_tables=True, **FAST)
    return name, create_study(
        name, storage, kwargs.pop("spec", spec()), measure_baseline=False, **kwargs
    )


def add_done(study: optuna.Study, n: int, state: TrialState = TrialState.COMPLETE) -> None:
    for _ in range(n):
        values = [1.0, 1.0] if state == TrialState.COMPLETE else None
        study.add_trial(optuna.create_trial(state=state, values=values))


# ---- creation --------------------------------------------------------------------------------


def test_a_study_created_without_a_baseline_simulates_nothing_and_waits(
    pg_url: str, names: list[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    def no_simulation(*args: Any, **kwargs: Any) -> None:
        raise AssertionError("simulated in the creating process")

    monkeypatch.setattr("ocptune.tuner.objective.ClosedLoop", no_simulation)
    name, study = waiting_study(pg_url, names)
    attrs = study.user_attrs
    assert BASELINE_ATTR not in attrs and SPEC_ATTR in attrs
    assert attrs["control_period"] == pytest.approx(0.011)  # pendulum1's Δt
    status = study_status(pg_url, name)
    assert status.state == "waiting" and "waiting for a worker" in status.message
    assert status.baseline is None and status.budget == 4
    assert status.counts == {"complete": 0, "pruned": 0, "running": 0, "waiting": 0, "failed": 0}
    assert status.created is not None and status.spec == spec().as_dict()
    assert status.as_dict()["state"] == "waiting"


def test_enqueued_configurations_become_waiting_trials_and_one_outside_is_refused_by_name(
    pg_url: str, names: list[str]
) -> None:
    ms3 = {"n_nodes": 1, "borders": [0, 0.2, 0.6, 1.2]}
    two = {"n_nodes": 2, "lengths": [0.3, 0.5]}
    name, study = waiting_study(pg_url, names, enqueue=[ms3, two])
    waiting = study.get_trials(states=(TrialState.WAITING,))
    assert [t.number for t in waiting] == [0, 1]
    period = study.user_attrs["control_period"]
    grids = [SPACE.candidate(t.system_attrs["fixed_params"], period) for t in waiting]
    assert [g.n_nodes for g in grids] == [1, 2]
    assert grids[0].borders == pytest.approx(ms3["borders"])
    assert grids[1].lengths == pytest.approx(two["lengths"])
    assert study_status(pg_url, name).counts["waiting"] == 2

    bad = {"n_nodes": 3, "borders": [0, 0.5]}
    other = new_name(names)
    storage = make_storage(pg_url, **FAST)
    with pytest.raises(InvalidStudySpecError, match=r"`enqueue\[1\]` \{'n_nodes': 3") as info:
        create_study(other, storage, spec(), measure_baseline=False, enqueue=[ms3, bad])
    assert "n_nodes in nodes" in str(info.value)
    with pytest.raises(InvalidStudySpecError, match=r"enqueue\[0\].*horizon_bounds"):
        create_study(
            other,
            storage,
            spec(),
            measure_baseline=False,
            enqueue=[{"n_nodes": 1, "lengths": [0.1]}],
        )
    with pytest.raises(InvalidStudySpecError, match=r"len\(enqueue\) <= n_trials"):
        create_study(other, storage, spec(n_trials=1), measure_baseline=False, enqueue=[ms3, two])
    with pytest.raises(KeyError):  # nothing was left behind
        storage.get_study_id_from_name(other)


def test_tune_resumes_a_waiting_study_instead_of_deleting_it(pg_url: str, names: list[str]) -> None:
    """``tune`` deletes a half-created study (spec, no baseline, no trials: its creator
    died measuring); one that waits for a worker to measure it is whole."""
    name, study = waiting_study(pg_url, names)
    storage = make_storage(pg_url, **FAST)
    resumed, created = runner._create_or_resume(name, storage, pg_url, None)
    assert created is False and resumed._study_id == study._study_id
    assert storage.get_study_id_from_name(name) == study._study_id
    assert study_status(storage, name).state == "waiting"


# ---- states and transitions ------------------------------------------------------------------


def test_transitions_and_the_states_they_refuse(pg_url: str, names: list[str]) -> None:
    name, study = waiting_study(pg_url, names)
    assert pause_study(pg_url, name).state == "paused"
    with pytest.raises(
        InvalidTransitionError, match=r"`pause` needs .* but study .* is paused"
    ) as info:
        pause_study(pg_url, name)
    assert info.value.state == "paused" and isinstance(info.value, ValueError)
    assert resume_study(pg_url, name).state == "waiting"  # no baseline yet
    with pytest.raises(InvalidTransitionError, match="is waiting"):
        resume_study(pg_url, name)
    study.set_user_attr(BASELINE_ATTR, {"pendulum1": {"loop_time_s": 0.1}})
    assert study_status(pg_url, name).state == "running"
    assert stop_study(pg_url, name).state == "stopped"
    for action in (pause_study, resume_study, stop_study):
        with pytest.raises(InvalidTransitionError, match="is stopped"):
            action(pg_url, name)

    done, finished = waiting_study(pg_url, names, spec=spec(n_trials=3))
    add_done(finished, 2)
    add_done(finished, 1, TrialState.PRUNED)
    add_done(finished, 2, TrialState.FAIL)  # not counted in the budget
    status = study_status(pg_url, done)
    assert status.state == "done" and status.done == 3
    assert status.counts == {"complete": 2, "pruned": 1, "running": 0, "waiting": 0, "failed": 2}
    with pytest.raises(InvalidTransitionError, match="is done"):
        pause_study(pg_url, done)
    with pytest.raises(UnknownStudyError):
        pause_study(pg_url, "no-such-study-" + uuid.uuid4().hex)


def test_a_transition_waits_for_the_budget_lock(pg_url: str, names: list[str]) -> None:
    """A worker reads the state and claims under the lock: a pause taken under the same
    lock cannot slip between the two."""
    name, _ = waiting_study(pg_url, names)
    errors: list[BaseException] = []

    def pause() -> None:
        try:
            pause_study(pg_url, name, lock_timeout=0.3)
        except BaseException as exc:
            errors.append(exc)

    with budget_lock(pg_url, name):
        thread = threading.Thread(target=pause)
        thread.start()
        thread.join(10)
    assert len(errors) == 1 and isinstance(errors[0], LockTimeoutError)
    assert study_status(pg_url, name).state == "waiting"  # unchanged


def test_a_worker_claims_nothing_from_a_paused_or_stopped_study(
    pg_url: str, names: list[str]
) -> None:
    name, _ = waiting_study(pg_url, names, enqueue=[{"n_nodes": 1, "lengths": [0.3]}])
    pause_study(pg_url, name)
    report = run_worker(name, pg_url, trial_timeout=None, storage_options=FAST)
    assert (report.stop_reason, report.evaluated, report.baseline_measured) == ("paused", 0, False)
    stop_study(pg_url, name)
    report = run_worker(name, pg_url, trial_timeout=None, storage_options=FAST)
    assert (report.stop_reason, report.evaluated) == ("stopped", 0)
    status = study_status(pg_url, name)
    assert status.baseline is None and status.counts["waiting"] == 1  # the retry is left
    assert name not in queue_studies(pg_url)


def test_a_baseline_that_fails_leaves_the_study_waiting(
    pg_url: str, names: list[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    def broken(self: Any) -> None:
        raise RuntimeError("the plant does not start on this machine")

    monkeypatch.setattr("ocptune.tuner.objective.Evaluator.run_baseline", broken)
    name, _ = waiting_study(pg_url, names)
    report = run_worker(name, pg_url, trial_timeout=None, storage_options=FAST)
    assert report.gave_up and report.evaluated == 0
    assert "baseline could not be measured" in report.stop_reason
    assert "the plant does not start" in report.stop_reason
    status = study_status(pg_url, name)
    assert status.state == "waiting" and sum(status.counts.values()) == 0


# ---- status and deletion ---------------------------------------------------------------------


def running_trial(storage: Any, study: optuna.Study, worker: str, age_s: float | None) -> int:
    """A RUNNING trial of ``worker`` with a heartbeat ``age_s`` old (None: no heartbeat)."""
    trial_id = storage.create_new_trial(study._study_id)
    storage.set_trial_user_attr(trial_id, "worker", worker)
    if age_s is not None:
        storage.record_heartbeat(trial_id)
        with storage.engine.begin() as conn:
            conn.execute(
                sqlalchemy.text(
                    "UPDATE trial_heartbeats SET heartbeat = heartbeat - make_interval(secs => :s) "
                    "WHERE trial_id = :t"
                ),
                {"s": age_s, "t": trial_id},
            )
    return storage.get_trial(trial_id).number


def test_status_lists_the_workers_seen_recently(pg_url: str, names: list[str]) -> None:
    name, study = waiting_study(pg_url, names, spec=spec(n_trials=10))
    storage = make_storage(pg_url, **FAST)
    fresh = running_trial(storage, study, "host-a:1", 0.0)
    running_trial(storage, study, "host-b:2", 3600.0)  # its worker died an hour ago
    running_trial(storage, study, "host-c:3", None)  # claimed, never beat: not seen
    status = study_status(storage, name, recent_s=60)
    assert [w.name for w in status.workers] == ["host-a:1"]
    (seen,) = status.workers
    assert seen.running == (fresh,) and seen.trials == 1 and 0 <= seen.seconds_ago < 30
    assert status.counts["running"] == 3
    assert [w["name"] for w in status.as_dict()["workers"]] == ["host-a:1"]
    assert {w.name for w in study_status(storage, name, recent_s=7200).workers} == {
        "host-a:1",
        "host-b:2",
    }


def test_delete_is_refused_while_trials_run_unless_forced_and_removes_artifacts(
    pg_url: str, names: list[str], tmp_path: Path
) -> None:
    name, study = waiting_study(pg_url, names)
    storage = make_storage(pg_url, **FAST)
    artifacts = tmp_path / "artifacts"
    artifacts.mkdir()
    ids = [str(uuid.uuid4()) for _ in range(3)]
    for artifact_id in ids[:2]:
        (artifacts / artifact_id).write_bytes(b"npz")
    (tmp_path / "outside").write_bytes(b"keep")
    study.add_trial(
        optuna.create_trial(
            state=TrialState.COMPLETE,
            values=[1.0, 1.0],
            user_attrs={"artifacts": {"pendulum1": ids[0]}},
        )
    )
    study.add_trial(
        optuna.create_trial(
            state=TrialState.PRUNED,
            user_attrs={"artifacts": {"a": ids[1], "b": ids[2], "c": "../outside"}},
        )
    )
    number = running_trial(storage, study, "host-a:1", 0.0)
    with pytest.raises(
        StudyBusyError, match=rf"1 running trials \(trial {number}, workers host-a:1\)"
    ):
        delete_study(storage, name, artifact_dir=artifacts)
    assert storage.get_study_id_from_name(name) == study._study_id  # nothing deleted
    assert all((artifacts / i).exists() for i in ids[:2])

    deleted = delete_study(storage, name, force=True, artifact_dir=artifacts)
    assert deleted.as_dict() == {
        "name": name,
        "trials": 3,
        "running": [number],
        "artifacts_removed": 2,
        "artifacts_missing": 1,
    }
    assert list(artifacts.iterdir()) == [] and (tmp_path / "outside").exists()
    with pytest.raises(UnknownStudyError):
        study_status(storage, name)


def test_the_queue_lists_running_and_waiting_studies_below_budget_oldest_first(
    pg_url: str, names: list[str]
) -> None:
    waiting, _ = waiting_study(pg_url, names)
    running, study = waiting_study(pg_url, names)
    study.set_user_attr(BASELINE_ATTR, {"pendulum1": {"loop_time_s": 0.1}})
    paused, _ = waiting_study(pg_url, names)
    pause_study(pg_url, paused)
    _, finished = waiting_study(pg_url, names, spec=spec(n_trials=1))
    add_done(finished, 1)
    half = new_name(names)  # a creator that died measuring: spec, no baseline, no marker
    half_study = optuna.create_study(
        study_name=half, storage=make_storage(pg_url), directions=["minimize"] * 2
    )
    half_study.set_user_attr("control_period", 0.011)
    half_study.set_user_attr(SPEC_ATTR, spec().as_dict())
    listed = [n for n in queue_studies(pg_url) if n in names]
    assert listed == [waiting, running]
