"""Workers on studies created the way an HTTP API creates them (no baseline, enqueued
configurations), as real processes on the real PostgreSQL.

* two ``ocptune worker --study`` processes on a waiting study: one measures the baseline,
  once, and both use it;
* one ``ocptune worker`` without ``--study`` serving two studies: the oldest first, pause,
  resume and stop honoured, the enqueued configurations first, exit when idle;
* a worker SIGKILLed during a trial of such a study: the trial ends FAIL and is retried;
* a queue worker on an empty storage: growing waits, then it leaves after --idle-exit.

A queue worker serves every study of its storage, and the shared test database holds
other tests' studies: those tests get a database of their own on the same server. While
workers run, a thread polls the studies' status and records the largest counts it saw:
never more than the budget. Cheap studies (``pendulum1``, 0.3 s simulated: trials of
50-150 ms); the kill test uses ``oos_tracking`` on the RK4 plant (trials of 0.3-1.5 s), stopped
(SIGSTOP) while it holds a trial, then killed.
"""

from __future__ import annotations

import contextlib
import itertools
import json
import multiprocessing
import os
import re
import signal
import socket
import threading
import time
import uuid
from collections.abc import Callable, Iterator
from datetime import datetime
from pathlib import Path
from typing import Any

import optuna
import pytest
from optuna.storages import RetryHeartbeatStaleTrialCallback
from optuna.trial import FrozenTrial, TrialState

from ocptune.storage import make_storage
from ocptune.tuner import (
    SearchSpace,
    StudySpec,
    create_study,
    pause_study,
    resume_study,
    stop_study,
    study_status,
)
from ocptune.tuner.study import load_study
from ocptune.tuner.worker import run_worker
from tests._api import own_database
from tests._procs import left_in_group, run, started

pytestmark = [
    pytest.mark.filterwarnings("ignore::optuna.exceptions.ExperimentalWarning"),
    pytest.mark.filterwarnings("ignore:Heartbeat of storage:UserWarning"),
]

FAST = {"heartbeat_interval": 1, "grace_period": 3}
DONE = (TrialState.COMPLETE, TrialState.PRUNED)
TAKEN = (*DONE, TrialState.RUNNING, TrialState.WAITING)
MS3 = {"n_nodes": 1, "borders": [0.0, 0.2, 0.6, 1.2]}
TWO = {"n_nodes": 2, "lengths": [0.3, 0.5]}


def pendulum_spec(n_trials: int) -> StudySpec:
    return StudySpec(
        scenarios=("pendulum1",),
        sim_time=0.3,
        space=SearchSpace(
            nodes=(1, 2), intervals=(1, 3), length_bounds=(0.1, 1.0), horizon_bounds=(0.3, 2.0)
        ),
        n_trials=n_trials,
    )


def api_study(url: str, spec: StudySpec, enqueue: Any = ()) -> str:
    """A study as an HTTP API creates it: nothing simulated, the baseline left to a worker."""
    name = f"test-queue-{uuid.uuid4().hex[:12]}"
    create_study(
        name, make_storage(url, create_tables=True), spec, measure_baseline=False, enqueue=enqueue
    )
    return name


def trials_of(url: str, name: str) -> list[FrozenTrial]:
    return load_study(name, make_storage(url), worker_seed=0).get_trials(deepcopy=False)


def wait_for(
    what: str, condition: Callable[[], bool], timeout: float, log: Path | None = None
) -> None:
    deadline = time.monotonic() + timeout
    while not condition():
        if time.monotonic() > deadline:
            tail = f"; the worker's log:\n{log.read_text()[-3000:]}" if log else ""
            raise AssertionError(f"not within {timeout} s: {what}{tail}")
        time.sleep(0.05)


@contextlib.contextmanager
def counts_watched(url: str, names: list[str]) -> Iterator[dict[str, dict[str, int]]]:
    """Poll the studies' status while the block runs; yields, per study, the largest
    ``done`` (COMPLETE + PRUNED) and ``taken`` (also RUNNING and WAITING) seen."""
    seen = {n: {"done": 0, "taken": 0, "polls": 0} for n in names}
    stop = threading.Event()

    def poll() -> None:
        storage = make_storage(url)
        while not stop.is_set():
            for n in names:
                c = study_status(storage, n).counts
                done = c["complete"] + c["pruned"]
                seen[n]["done"] = max(seen[n]["done"], done)
                seen[n]["taken"] = max(seen[n]["taken"], done + c["running"] + c["waiting"])
                seen[n]["polls"] += 1
            stop.wait(0.1)

    thread = threading.Thread(target=poll, daemon=True)
    thread.start()
    try:
        yield seen
    finally:
        stop.set()
        thread.join(30)


@pytest.fixture
def own_db(pg_url: str) -> Iterator[str]:
    """A database of its own on the test server (dropped afterwards)."""
    with own_database(pg_url, "ocptune_test_queue") as url:
        yield url


@pytest.fixture
def shared_names(pg_url: str) -> Iterator[list[str]]:
    made: list[str] = []
    yield made
    storage = make_storage(pg_url)
    for name in made:
        with contextlib.suppress(KeyError):
            optuna.delete_study(study_name=name, storage=storage)


def worker_args(url: str, tmp_path: Path, *extra: str) -> list[str]:
    return [
        "--log-level",
        "INFO",  # a failure shows the worker's log
        "worker",
        "--storage",
        url,
        "--artifacts",
        str(tmp_path / "artifacts"),
        "--json",
        *extra,
    ]


# ------------------------------------------------------------------------------------------


def test_the_first_of_two_workers_measures_the_baseline_once_and_both_use_it(
    pg_url: str, shared_names: list[str], tmp_path: Path
) -> None:
    n = 12
    name = api_study(pg_url, pendulum_spec(n))
    shared_names.append(name)
    assert study_status(pg_url, name).state == "waiting"
    args = worker_args(pg_url, tmp_path, "--study", name)
    with (
        started(args, log=tmp_path / "a.log") as a,
        started(args, log=tmp_path / "b.log") as b,
        counts_watched(pg_url, [name]) as seen,
    ):
        outs = {}
        for proc, log in ((a, "a.log"), (b, "b.log")):
            out, _ = proc.communicate(timeout=120)
            assert proc.returncode == 0, (tmp_path / log).read_text()[-3000:]
            outs[proc.pid] = json.loads(out)["worker"]
        for proc in (a, b):
            assert not left_in_group(proc.pid)
    measured = [pid for pid, report in outs.items() if report["baseline_measured"]]
    assert len(measured) == 1, outs
    assert all(r["evaluated"] >= 1 for r in outs.values()), outs  # both took trials
    status = study_status(pg_url, name)
    assert status.baseline_by == f"{socket.gethostname()}:{measured[0]}"
    assert (status.state, status.done, seen[name]["taken"]) == ("done", n, n)

    stored = status.baseline["pendulum1"]["solve_cpu_time_q95_s"]
    trials = trials_of(pg_url, name)
    assert sorted(t.number for t in trials) == list(range(n))
    complete = [t for t in trials if t.state == TrialState.COMPLETE]
    assert complete
    for t in complete:  # every trial's J1_study is against the one stored baseline
        q95 = t.user_attrs["pendulum1"]["solve_cpu_time_q95_s"]
        assert t.user_attrs["J1_study"] == pytest.approx(q95 / stored, rel=1e-12)
        if t.user_attrs["worker"] == status.baseline_by:  # its measurement is its local one
            assert t.user_attrs["local_baseline_q95_s"]["pendulum1"] == stored


def test_a_queue_worker_serves_the_oldest_study_first_and_honours_pause_resume_stop(
    own_db: str, tmp_path: Path
) -> None:
    url = own_db
    older = api_study(url, pendulum_spec(60))
    newer = api_study(url, pendulum_spec(3), enqueue=[MS3, TWO])
    log = tmp_path / "worker.log"
    with (
        started(worker_args(url, tmp_path, "--idle-exit", "3"), log=log) as worker,
        counts_watched(url, [older, newer]) as seen,
    ):
        wait_for("3 trials of the older study", lambda: study_status(url, older).done >= 3, 90, log)
        assert study_status(url, newer).counts["complete"] == 0  # the oldest is served first
        pause_study(url, older)
        paused_at = len(trials_of(url, older))

        wait_for("the newer study done", lambda: study_status(url, newer).state == "done", 60, log)
        after_pause = trials_of(url, older)
        assert len(after_pause) == paused_at  # no trial started after the pause
        assert not [t for t in after_pause if t.state == TrialState.RUNNING]  # they finished
        assert study_status(url, older).state == "paused"

        resume_study(url, older)
        wait_for("trials again", lambda: len(trials_of(url, older)) > paused_at, 30, log)
        stop_study(url, older)
        stopped_at = len(trials_of(url, older))
        out, _ = worker.communicate(timeout=60)
        assert worker.returncode == 0, log.read_text()[-3000:]
        assert not left_in_group(worker.pid)

    report = json.loads(out)["worker"]
    assert report["stop_reason"] == "idle" and report["study"] is None
    assert [(r["study"], r["stop_reason"]) for r in report["served"]] == [
        (older, "paused"),
        (newer, "budget met"),
        (older, "stopped"),
    ]
    assert [r["baseline_measured"] for r in report["served"]] == [True, True, False]
    final = trials_of(url, older)
    assert len(final) == stopped_at and not [t for t in final if t.state == TrialState.RUNNING]
    status = study_status(url, older)
    assert status.state == "stopped" and status.done < status.budget
    assert seen[older]["taken"] <= 60 and seen[newer]["done"] == seen[newer]["taken"] == 3
    assert seen[newer]["polls"] > 10

    trials = sorted(trials_of(url, newer), key=lambda t: t.number)
    assert [t.number for t in trials] == [0, 1, 2] and all(t.state in DONE for t in trials)
    assert trials[0].user_attrs["borders"] == pytest.approx(MS3["borders"])  # enqueued first
    assert trials[0].params["n_nodes"] == 1
    assert trials[1].user_attrs["borders"] == pytest.approx([0.0, 0.3, 0.8])
    assert trials[1].params["n_nodes"] == 2
    last_older = max(t.datetime_start for t in after_pause)
    assert min(t.datetime_start for t in trials) > last_older  # it moved on after the pause


_WAIT = re.compile(
    r"^(\d{4}-\d\d-\d\d \d\d:\d\d:\d\d,\d{3}) DEBUG \S+: queue: nothing to do; "
    r"looking again in (\d+) s$",
    re.MULTILINE,
)


def test_a_queue_worker_with_nothing_to_do_backs_off_and_leaves_after_idle_exit(
    own_db: str, tmp_path: Path
) -> None:
    """An empty storage: the worker looks again after growing waits, the last one cut to
    end at --idle-exit (its DEBUG log, whole seconds; each wait as long as it says: the
    log's time stamps), and exits 0 then."""
    idle_exit, log = 4.0, tmp_path / "worker.log"
    args = worker_args(own_db, tmp_path, "--idle-exit", f"{idle_exit:g}")
    args[args.index("--log-level") + 1] = "DEBUG"
    start = time.monotonic()
    code, out = run(args, timeout=60, log=log)
    took = time.monotonic() - start
    text = log.read_text()
    assert code == 0, text[-3000:]
    report = json.loads(out)["worker"]
    assert (report["stop_reason"], report["evaluated"], report["served"]) == ("idle", 0, [])
    found = _WAIT.findall(text)
    waits = [float(w) for _, w in found]
    grown = waits[:-1]
    assert len(grown) >= 2 and all(b > a for a, b in itertools.pairwise(grown)), waits
    assert sum(waits) <= idle_exit + 0.5, waits  # it leaves once idle that long
    stamps = [datetime.strptime(t, "%Y-%m-%d %H:%M:%S,%f") for t, _ in found]
    for wait, (a, b) in zip(waits, itertools.pairwise(stamps), strict=False):
        assert (b - a).total_seconds() >= wait - 0.5, (waits, stamps)  # it did wait
    assert idle_exit <= took < idle_exit + 30, took  # (+ the start of the process)


def oos_spec(n_trials: int) -> StudySpec:
    return StudySpec(
        scenarios=("oos_tracking",),
        scenario_options={"oos_tracking": {"plant": "rk4"}},
        sim_time=15.0,
        space=SearchSpace(intervals=(1, 3), length_bounds=(0.2, 1.0), horizon_bounds=(0.5, 2.0)),
        n_trials=n_trials,
    )


def stop_in_a_trial(pid: int, running: Callable[[], bool], timeout: float) -> None:
    """SIGSTOP worker ``pid`` at a moment when ``running()`` says it holds a trial in
    evaluation. Stopped, the worker can neither tell a result nor record a heartbeat, so
    what the storage shows stays true until the kill (a trial caught just before it ended
    made a plain poll-then-kill racy on a loaded machine)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if running():
            os.kill(pid, signal.SIGSTOP)
            if running():
                return
            os.kill(pid, signal.SIGCONT)
        time.sleep(0.05)
    raise AssertionError(f"not within {timeout} s: a trial in evaluation")


def test_a_worker_killed_during_a_trial_of_an_api_study_is_retried_within_the_budget(
    own_db: str, tmp_path: Path
) -> None:
    url, n = own_db, 2
    name = api_study(url, oos_spec(n))
    ctx = multiprocessing.get_context("spawn")
    kwargs = {"artifact_dir": str(tmp_path / "artifacts"), "storage_options": FAST}
    with counts_watched(url, [name]) as seen:
        first = ctx.Process(target=run_worker, args=(name, url), kwargs=kwargs)
        first.start()
        try:
            # evaluating: RUNNING with its parameters sampled (the worker attr comes after)
            stop_in_a_trial(
                first.pid,
                lambda: any(
                    t.state == TrialState.RUNNING and "worker" in t.user_attrs
                    for t in trials_of(url, name)
                ),
                90,
            )
            os.kill(first.pid, signal.SIGKILL)
        finally:
            first.join(10)
        (killed,) = [t for t in trials_of(url, name) if t.state == TrialState.RUNNING]
        assert first.exitcode == -signal.SIGKILL
        # a queue worker takes over; it must still be there when the dead trial turns stale
        # (the grace period after its last heartbeat), or nobody retries it: idle_exit
        # above grace + heartbeat (1 s raced that on a loaded machine)
        idle = FAST["grace_period"] + 2 * FAST["heartbeat_interval"]
        report = run_worker(None, url, idle_exit=float(idle), **kwargs)
    trials = {t.number: t for t in trials_of(url, name)}
    assert trials[killed.number].state == TrialState.FAIL
    (retry,) = [
        t
        for t in trials.values()
        if RetryHeartbeatStaleTrialCallback.retried_trial_number(t) == killed.number
    ]
    assert retry.params == killed.params and retry.state in DONE
    assert sum(t.state in DONE for t in trials.values()) == n
    assert (seen[name]["done"], seen[name]["taken"]) == (n, n)
    # served once or twice (it moves on while the dead trial holds the last budget, and
    # comes back when that trial is stale); it found the baseline stored by the first
    assert {r.study for r in report.served} == {name}
    assert not any(r.baseline_measured for r in report.served)
    assert retry.number in {number for r in report.served for number in r.trials}
    assert study_status(url, name).state == "done"
