"""What becomes of a trial: numerical infeasibility is PRUNED, a fault is FAIL.

The workers here evaluate in their own process (``trial_timeout=None``): the tests patch
the evaluator's closed loops (``objective.ClosedLoop``: a fault while it runs, in
``finish``), which an evaluation process would not see.

A PRUNED trial tells the sampler "this region of the space is bad"; a structure mismatch,
an FMU that does not load or a bug says nothing about the candidate, so it must not be
recorded as one. Cheap studies on ``pendulum1`` (a fraction of a second per trial) in a
SQLite file.
"""

from __future__ import annotations

from typing import Any

import pytest
from optuna.trial import TrialState

from ocptune.mpc import InvalidDiscretizationError, StructureMismatchError
from ocptune.sim.errors import FmuError
from ocptune.storage import make_storage
from ocptune.tuner import objective
from ocptune.tuner.errors import InfeasibleCandidate
from ocptune.tuner.objective import Evaluator
from ocptune.tuner.space import Candidate, SearchSpace
from ocptune.tuner.spec import StudySpec
from ocptune.tuner.study import create_study, load_study
from ocptune.tuner.worker import run_worker

pytestmark = [
    pytest.mark.filterwarnings("ignore::optuna.exceptions.ExperimentalWarning"),
    pytest.mark.filterwarnings("ignore:Heartbeat of storage:UserWarning"),
]

FAST = {"heartbeat_interval": 1, "grace_period": 3}


def spec(n_trials: int = 3) -> StudySpec:
    return StudySpec(
        scenarios=("pendulum1",),
        sim_time=0.1,
        space=SearchSpace(
            nodes=(1, 2), intervals=(1, 3), length_bounds=(0.1, 1.0), horizon_bounds=(0.3, 2.0)
        ),
        n_trials=n_trials,
    )


CANDIDATE = Candidate(n_nodes=2, lengths=(0.3, 0.4))


def raising(exc: BaseException):
    def simulate(*args: Any, **kwargs: Any) -> Any:
        raise exc

    return simulate


@pytest.fixture(scope="module")
def evaluator() -> Evaluator:
    ev = Evaluator(spec())
    ev.local_baseline()
    return ev


@pytest.mark.parametrize(
    "exc",
    [
        StructureMismatchError("FATROP detected N=3 but lgr_loc_star declares N=2"),
        FmuError("fmi2Instantiate returned NULL"),
        RuntimeError("a bug"),
    ],
    ids=lambda e: type(e).__name__,
)
def test_a_fault_propagates_instead_of_pruning(
    evaluator: Evaluator, exc: BaseException, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(objective.ClosedLoop, "finish", raising(exc))
    with pytest.raises(type(exc)):
        evaluator.evaluate(CANDIDATE, evaluator.local_baseline())


def test_a_grid_the_method_cannot_represent_is_infeasible(
    evaluator: Evaluator, monkeypatch: pytest.MonkeyPatch
) -> None:
    # raised where the method first sees the grid: building the candidate's closed loop
    monkeypatch.setattr(objective, "ClosedLoop", raising(InvalidDiscretizationError("t_1 < Δt")))
    with pytest.raises(InfeasibleCandidate, match="InvalidDiscretizationError: t_1 < Δt"):
        evaluator.evaluate(CANDIDATE, evaluator.local_baseline())


def _study(tmp_path, name: str, n_trials: int):
    url = f"sqlite:///{tmp_path / 'study.db'}"
    create_study(name, make_storage(url, create_tables=True, **FAST), spec(n_trials))
    return url


def _trials(name: str, url: str):
    return load_study(name, make_storage(url), worker_seed=0).get_trials(deepcopy=False)


def test_a_structure_mismatch_fails_the_trial_with_its_error(
    tmp_path, monkeypatch: pytest.MonkeyPatch
) -> None:
    url = _study(tmp_path, "mismatch", 2)
    real = objective.ClosedLoop.finish
    calls = []

    def simulate(*args: Any, **kwargs: Any) -> Any:
        calls.append(1)
        if len(calls) == 1:
            raise StructureMismatchError("FATROP detected another structure")
        return real(*args, **kwargs)

    monkeypatch.setattr(objective.ClosedLoop, "finish", simulate)
    report = run_worker(
        "mismatch", url, artifact_dir=tmp_path / "a", storage_options=FAST, trial_timeout=None
    )
    first = _trials("mismatch", url)[0]
    assert first.state == TrialState.FAIL
    assert first.user_attrs["fail_reason"] == (
        "StructureMismatchError: FATROP detected another structure"
    )
    assert "prune_reason" not in first.user_attrs
    assert (report.failed, report.completed + report.pruned) == (1, 2)


def test_a_worker_stops_after_the_same_error_in_a_row_and_says_which(
    tmp_path, monkeypatch: pytest.MonkeyPatch
) -> None:
    url = _study(tmp_path, "same", 10)
    count = iter(range(100))

    def simulate(*args: Any, **kwargs: Any) -> Any:
        # the same fault on every candidate; only a number in the message changes
        raise FmuError(f"fmi2DoStep failed at t={next(count)}.5 s")

    monkeypatch.setattr(objective.ClosedLoop, "finish", simulate)
    report = run_worker(
        "same",
        url,
        artifact_dir=tmp_path / "a",
        storage_options=FAST,
        max_consecutive_failures=3,
        trial_timeout=None,
    )
    assert (report.evaluated, report.failed) == (3, 3) and report.gave_up
    assert report.stop_reason.startswith("3 trials in a row failed with FmuError: fmi2DoStep")


def test_different_errors_in_a_row_do_not_stop_a_worker(
    tmp_path, monkeypatch: pytest.MonkeyPatch
) -> None:
    url = _study(tmp_path, "different", 3)
    real = objective.ClosedLoop.finish
    faults = iter([RuntimeError("one"), OSError("two"), FmuError("three")])

    def simulate(*args: Any, **kwargs: Any) -> Any:
        exc = next(faults, None)
        if exc is not None:
            raise exc
        return real(*args, **kwargs)

    monkeypatch.setattr(objective.ClosedLoop, "finish", simulate)
    report = run_worker(
        "different",
        url,
        artifact_dir=tmp_path / "a",
        storage_options=FAST,
        max_consecutive_failures=2,
        trial_timeout=None,
    )
    assert not report.gave_up and report.stop_reason == "budget met"
    assert report.failed == 3 and report.completed + report.pruned == 3
