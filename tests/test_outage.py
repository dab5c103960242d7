"""Workers ride out a database outage: a real PostgreSQL behind a loopback proxy, cut 15 s.

`ocptune tune --workers 2` runs as a subprocess on a ``pendulum1`` study whose storage URL
points at a TCP proxy on 127.0.0.1 in front of the real PostgreSQL. Mid-study the proxy is
cut for 15 s — every open connection closed, new ones refused (its port closed) — and then
restored. The study must meet its budget exactly, with nothing RUNNING, no parameter set
evaluated twice, no trial failed as stale, and `tune` must exit 0. A second test makes the
stale rule's case certain: a trial whose heartbeat only the outage delayed beyond the grace
period is not failed by a worker back from the same outage.
"""

from __future__ import annotations

import contextlib
import threading
import time
import uuid
from collections.abc import Iterator
from pathlib import Path

import optuna
import pytest
from optuna.trial import TrialState

from ocptune.storage import ORPHAN_REASON, make_storage
from ocptune.tuner.space import SearchSpace
from ocptune.tuner.spec import StudySpec
from ocptune.tuner.study import create_study
from ocptune.tuner.worker import run_worker
from tests._procs import left_in_group, started
from tests._proxy import CutProxy

pytestmark = [
    pytest.mark.hang,
    pytest.mark.filterwarnings("ignore::optuna.exceptions.ExperimentalWarning"),
    pytest.mark.filterwarnings("ignore:Heartbeat of storage:UserWarning"),
]

N_TRIALS = 14
CUT_S = 15.0
DONE = (TrialState.COMPLETE, TrialState.PRUNED)


@pytest.fixture
def study_name(pg_url: str) -> Iterator[str]:
    name = f"test-outage-{uuid.uuid4().hex[:12]}"
    yield name
    with contextlib.suppress(KeyError):
        optuna.delete_study(study_name=name, storage=make_storage(pg_url))


def states(name: str, url: str) -> list[optuna.trial.FrozenTrial]:
    return optuna.load_study(study_name=name, storage=make_storage(url)).get_trials()


def test_tune_rides_out_a_15_s_database_outage(
    pg_url: str, proxied: tuple[str, CutProxy], study_name: str, tmp_path: Path
) -> None:
    url, proxy = proxied
    spec = StudySpec(
        scenarios=("pendulum1",),
        sim_time=0.5,
        space=SearchSpace(
            nodes=(1, 2), intervals=(1, 3), length_bounds=(0.1, 1.0), horizon_bounds=(0.3, 2.0)
        ),
        n_trials=N_TRIALS,
    )
    create_study(study_name, make_storage(pg_url, create_tables=True), spec)
    log = tmp_path / "tune.log"
    args = ["--log-level", "INFO", "tune", "--study", study_name, "--storage", url,
            "--workers", "2", "--artifacts", str(tmp_path / "art")]  # fmt: skip
    with started(args, log=log) as proc:
        deadline = time.monotonic() + 120
        while sum(t.state in DONE for t in states(study_name, pg_url)) < 2:
            assert proc.poll() is None and time.monotonic() < deadline, log.read_text()[-3000:]
            time.sleep(0.05)
        proxy.cut()
        time.sleep(CUT_S)
        during = states(study_name, pg_url)
        proxy.restore()
        code = proc.wait(timeout=120)
        left = left_in_group(proc.pid)
    text = log.read_text()
    assert code == 0, text[-3000:]
    assert not left
    assert "unreachable" in text and "reachable again" in text  # the outage was noticed
    assert sum(t.state in DONE for t in during) < N_TRIALS  # and struck mid-study

    trials = states(study_name, pg_url)
    done = [t for t in trials if t.state in DONE]
    assert len(done) == N_TRIALS
    assert not [t for t in trials if t.state in (TrialState.RUNNING, TrialState.WAITING)]
    assert len({tuple(sorted(t.params.items())) for t in done}) == N_TRIALS  # none twice
    # no trial was taken for stale (its worker was only cut off); a trial that `ask()` had
    # created when the cut struck, before its first heartbeat, may be failed as an orphan
    # (unsampled: nothing lost) and replaced
    failed = [t for t in trials if t.state == TrialState.FAIL]
    assert all(t.user_attrs.get("fail_reason") == ORPHAN_REASON and not t.params for t in failed), [
        (t.number, t.user_attrs, t.params) for t in failed
    ]


def test_a_worker_back_from_an_outage_leaves_trials_whose_heartbeat_it_delayed(
    pg_url: str, proxied: tuple[str, CutProxy], study_name: str, tmp_path: Path
) -> None:
    # This test plays a second worker whose connection was cut too: it holds trial `held`
    # and beats for it directly, but not during the cut, nor until the worker under test
    # has claimed its first trial after the outage — by then the heartbeat is older than
    # the grace period, and only the outage made it so.
    url, proxy = proxied
    fast = {"heartbeat_interval": 1, "grace_period": 3}
    n = 8
    storage = make_storage(pg_url, create_tables=True, **fast)
    spec = StudySpec(
        scenarios=("pendulum1",),
        sim_time=0.2,
        space=SearchSpace(
            nodes=(1, 2), intervals=(1, 3), length_bounds=(0.1, 1.0), horizon_bounds=(0.3, 2.0)
        ),
        n_trials=n,
    )
    study = create_study(study_name, storage, spec)
    held = study.ask()
    spec.space.suggest(held, study.user_attrs["control_period"])
    storage.record_heartbeat(held._trial_id)
    beating, stop = threading.Event(), threading.Event()
    beating.set()
    errors: list[BaseException] = []

    def beat() -> None:
        while not stop.wait(0.5):
            if beating.is_set():
                storage.record_heartbeat(held._trial_id)

    def outage() -> None:
        try:
            deadline = time.monotonic() + 120
            while sum(t.state in DONE for t in states(study_name, pg_url)) < 1:
                assert time.monotonic() < deadline
                time.sleep(0.02)
            beating.clear()
            proxy.cut()
            time.sleep(2 * fast["grace_period"])
            last = max(t.number for t in states(study_name, pg_url))
            proxy.restore()
            while max(t.number for t in states(study_name, pg_url)) == last:
                assert time.monotonic() < deadline
                time.sleep(0.02)
            beating.set()  # the held trial's worker is back as well
        except BaseException as exc:
            errors.append(exc)
            proxy.restore()

    threads = [threading.Thread(target=beat), threading.Thread(target=outage)]
    for t in threads:
        t.start()
    try:
        report = run_worker(
            study_name,
            url,
            artifact_dir=tmp_path / "art",
            storage_options=fast,
            trial_timeout=None,  # this test is about the storage; evaluate in this process
        )
    finally:
        stop.set()
        beating.set()
        proxy.restore()
        for t in threads:
            t.join()
    assert not errors, errors
    frozen = storage.get_trial(held._trial_id)
    assert frozen.state == TrialState.RUNNING, frozen.user_attrs  # not taken for stale
    assert report.evaluated == n - 1 and report.stop_reason == "budget met"
