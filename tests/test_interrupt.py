"""Ctrl-C and SIGTERM stop every worker of a `tune`; the interrupted trials are retried.

`ocptune tune --workers 2` runs as a real subprocess in its own process group on a SQLite
study of ``pendulum1`` (its whole 2 s, N_l = 2, IPOPT: trials of 0.6-0.8 s, so a trial
that just began is still computing when the signal lands — FATROP's 0.1 s trials had both
finished before it in CI; the signal is sent
when both workers hold a trial, one of them past its first). SIGTERM goes to `tune` alone
(as a service manager sends it), SIGINT to the whole group (as a terminal sends Ctrl-C);
then `tune` resumes the study to its budget. Every run has its own timeout and its group
is killed in a ``finally``.
"""

from __future__ import annotations

import datetime
import os
import signal
import subprocess
import time
import uuid
from pathlib import Path

import optuna
import pytest
from optuna.trial import TrialState

from ocptune.storage import make_storage
from tests._procs import left_in_group, run, started

pytestmark = [
    pytest.mark.hang,
    pytest.mark.filterwarnings("ignore::optuna.exceptions.ExperimentalWarning"),
]

N_TRIALS = 30  # enough that neither interrupted run meets the budget first
DONE = (TrialState.COMPLETE, TrialState.PRUNED)
# Both bounds only tell a hang (or a worker that goes on claiming) from a stop; what shows the
# stop is check_interrupted. 10.5 s to exit was seen with the suite's two processes sharing
# the 2 cores with this test's `tune --workers 2`, so a loaded machine needs far more room
STOP_BOUND_S = 120.0  # [s] from the signal to `tune`'s exit
SIGNAL_DELIVERY_S = 5.0  # [s] from sending the signal to a worker's handler, at most


def tune_args(name: str, url: str, tmp: Path) -> list[str]:
    return [
        "--log-level", "INFO", "tune", "--study", name, "--storage", url,
        "--trials", str(N_TRIALS), "--workers", "2", "--scenarios", "pendulum1",
        "--sim-time", "8", "--nodes", "2", "--intervals", "1,3",
        "--length-bounds", "0.1,1", "--horizon-bounds", "0.3,2",
        "--artifacts", str(tmp / "art"),
        # trials must outlast the signal's handling: with FATROP a trial of these runs
        # 0.1 s since the hot-path work (CI saw both held trials finish before the
        # signal), with IPOPT 0.6-0.8 s; and a candidate stopped early could end at once
        "--solvers", "ipopt", "--no-stop-early",
    ]  # fmt: skip


def trials_of(name: str, url: str) -> list[optuna.trial.FrozenTrial]:
    return optuna.load_study(study_name=name, storage=make_storage(url)).get_trials()


def wait_for_two_running(name: str, url: str, proc, log: Path, timeout: float = 120):
    """The trials both workers hold: RUNNING with their worker stored, one of them by a
    worker that finished a trial before (so it computes, past starting its evaluation
    process; the other may still be starting it)."""
    deadline = time.monotonic() + timeout
    # a reader during the schema's creation makes it fail (UNIQUE alembic_version): wait
    while "started 2 workers" not in log.read_text() and time.monotonic() < deadline:
        time.sleep(0.05)
    while time.monotonic() < deadline and proc.poll() is None:
        t0 = time.monotonic()
        trials = trials_of(name, url)
        read = time.monotonic() - t0
        warm = {t.user_attrs.get("worker") for t in trials if t.state in DONE}
        running = [t for t in trials if t.state == TrialState.RUNNING and "worker" in t.user_attrs]
        workers = {t.user_attrs["worker"] for t in running}
        # one of them just begun, so it is still computing when the signal arrives (a
        # warm trial takes 0.4-4 s; two trials about to finish made the check racy).
        # "Just" is 0.1 s, or the time this read of the trials took on a loaded machine
        # (0.3 s and more seen with other jobs on both cores: the window was missed)
        now = datetime.datetime.now()
        window = max(0.1, 1.5 * read)
        fresh = [t for t in running if (now - t.datetime_start).total_seconds() < window]
        if len(workers) == 2 and workers & warm and fresh:
            return running
        time.sleep(0.02)
    pytest.fail("the two workers were never both evaluating a trial")


def interrupt(name: str, url: str, tmp: Path, signum: int, *, group: bool):
    """Start `tune`, signal it mid-trial; return (exit status, seconds to exit, trials
    RUNNING at the signal, the signal's time)."""
    log = tmp / f"tune-{signal.Signals(signum).name}.log"
    with started(tune_args(name, url, tmp), log=log) as proc:
        running = wait_for_two_running(name, url, proc, log)
        sent = datetime.datetime.now()
        t0 = time.monotonic()
        if group:
            os.killpg(proc.pid, signum)
        else:
            os.kill(proc.pid, signum)
        try:
            code = proc.wait(timeout=STOP_BOUND_S)
        except subprocess.TimeoutExpired:
            pytest.fail(f"`tune` did not exit within {STOP_BOUND_S:g} s of {signum!r}: a hang")
        seconds = time.monotonic() - t0
        left = left_in_group(proc.pid)
    assert not left, f"processes left behind: {left}"
    assert code == 128 + signum, log.read_text()[-3000:]
    return seconds, running, sent


def retries_of(trials, number: int) -> list[optuna.trial.FrozenTrial]:
    """Trials enqueued again from trial ``number`` (the last entry of their history)."""
    return [t for t in trials if t.system_attrs.get("retry_history", [])[-1:] == [number]]


def check_interrupted(name: str, url: str, running, sent, signum: int) -> None:
    trials = trials_of(name, url)
    by_number = {t.number: t for t in trials}
    assert not [t for t in trials if t.state == TrialState.RUNNING]
    interrupted = [
        t
        for t in trials
        if t.user_attrs.get("fail_reason") == "interrupted"
        and t.user_attrs["interrupt_signal"] == signal.Signals(signum).name
    ]
    # each trial running at the signal ended FAIL "interrupted" (or had just finished)
    assert interrupted
    for t in running:
        now = by_number[t.number]
        assert now.state in DONE or now.user_attrs["fail_reason"] == "interrupted"
    for t in interrupted:
        assert t.state == TrialState.FAIL
        (retry,) = retries_of(trials, t.number)
        assert retry.params == t.params
    # nothing was evaluated after the signal: the newer trials are the retries, WAITING, and
    # a trial a worker claimed while the signal was on its way, FAIL "interrupted" at once.
    # The handler runs between two bytecodes of the worker's main thread, so a claim in a C
    # call (a SQLite commit) ends first: CI saw a trial start 9 ms after the signal was sent
    late = [t for t in trials if t.datetime_start and t.datetime_start > sent]
    for t in late:
        assert t.number in {i.number for i in interrupted}, (t.number, t.state, t.user_attrs)
        assert t.datetime_start - sent < datetime.timedelta(seconds=SIGNAL_DELIVERY_S), (
            t.number,
            t.datetime_start,
            sent,
        )


def test_sigterm_and_ctrl_c_stop_the_workers_and_the_study_resumes(tmp_path: Path) -> None:
    url = f"sqlite:///{tmp_path / 'study.db'}"
    name = f"interrupt-{uuid.uuid4().hex[:8]}"

    # SIGTERM to `tune` alone: it stops its workers too, and exits 143
    seconds, running, sent = interrupt(name, url, tmp_path, signal.SIGTERM, group=False)
    # a bound against a hang; that nothing was claimed after the signal (check_interrupted)
    # is what shows the workers stopped
    assert seconds < STOP_BOUND_S
    check_interrupted(name, url, running, sent, signal.SIGTERM)

    # Ctrl-C (SIGINT to the group) on the resumed study: exit 130
    seconds, running, sent = interrupt(name, url, tmp_path, signal.SIGINT, group=True)
    assert seconds < STOP_BOUND_S
    check_interrupted(name, url, running, sent, signal.SIGINT)

    # resumed once more, the study meets its budget; the interrupted trials were retried
    code, _ = run(tune_args(name, url, tmp_path), timeout=180, log=tmp_path / "resume.log")
    assert code == 0, (tmp_path / "resume.log").read_text()[-3000:]
    trials = trials_of(name, url)
    assert sum(t.state in DONE for t in trials) == N_TRIALS
    assert not [t for t in trials if t.state in (TrialState.RUNNING, TrialState.WAITING)]
    for t in trials:
        if t.user_attrs.get("fail_reason") == "interrupted":
            (retry,) = retries_of(trials, t.number)
            assert retry.state in DONE or retry.user_attrs["fail_reason"] == "interrupted"
