"""The survey's time limit per job: a job that never returns has its process killed, the
survey records why and goes on (``sim/survey/_pool.py``).

Real child processes throughout: a job that sleeps stands for a solve that never returns
(FATROP's, ``tests/test_hang.py``: like it, the sleep is left only by SIGKILL here, as
the child ignores SIGINT), ``os.abort`` for a crash inside a solver.
"""

from __future__ import annotations

import json
import math
import multiprocessing
import os
import time
from pathlib import Path
from typing import Any

import pytest

from ocptune.sim.survey import store
from ocptune.sim.survey._pool import JobFailure, run_jobs, timed_out_reason
from ocptune.sim.survey.run import run_survey


def _collect(jobs: list[Any], workers: int, timeout: float | None) -> tuple[dict, dict, float]:
    done: dict[str, Any] = {}
    failed: dict[str, JobFailure] = {}
    t0 = time.monotonic()
    run_jobs(jobs, workers, done.__setitem__, failed.__setitem__, timeout=timeout)
    return done, failed, time.monotonic() - t0


def test_a_job_that_never_returns_is_killed_and_the_others_still_run() -> None:
    jobs = [
        (time.sleep, (600,), "hangs"),
        (os.abort, (), "crashes"),
        (math.sqrt, (4.0,), "four"),
        (math.sqrt, (9.0,), "nine"),
    ]
    done, failed, elapsed = _collect(jobs, workers=1, timeout=2.0)
    assert done == {"four": 2.0, "nine": 3.0}
    assert set(failed) == {"hangs", "crashes"}
    assert failed["hangs"].timed_out and failed["hangs"].reason == "timed out after 2 s"
    # killed at its limit, not left to the 120 s guard below (10 s was little room for the
    # poll loop's latency on a loaded machine)
    assert 2.0 <= failed["hangs"].seconds < 60.0
    assert not failed["crashes"].timed_out
    assert failed["crashes"].reason == "the survey's worker process died (signal 6)"
    # one worker, three children (the first killed, the second crashed) started in turn
    assert elapsed < 120
    assert not multiprocessing.active_children()


def test_two_workers_run_side_by_side_and_a_timeout_blocks_only_its_own() -> None:
    jobs = [(time.sleep, (600,), "hangs")] + [
        (math.sqrt, (float(k * k),), f"sqrt{k}") for k in range(6)
    ]
    done, failed, _ = _collect(jobs, workers=2, timeout=8.0)
    assert done == {f"sqrt{k}": float(k) for k in range(6)}
    assert list(failed) == ["hangs"] and failed["hangs"].timed_out
    assert not multiprocessing.active_children()


def test_a_jobs_own_exception_is_raised_in_the_survey() -> None:
    with pytest.raises(ValueError, match="math domain error"):
        _collect([(math.sqrt, (-1.0,), "negative")], workers=1, timeout=60.0)
    assert not multiprocessing.active_children()


def test_no_limit_with_one_worker_runs_in_this_process() -> None:
    done, failed, _ = _collect([(os.getpid, (), "pid")], workers=1, timeout=None)
    assert done == {"pid": os.getpid()} and not failed


def _survey(out: Path, sim_time: float, timeout: float | None) -> Any:
    lines: list[str] = []
    report = run_survey(
        ["pendulum1"],
        out=out,
        configs=["0110"],
        methods=["ms_euler"],
        solvers=["fatrop"],
        n_cl=1,
        sim_time=sim_time,
        n_align=1,
        jit=False,
        task_timeout=timeout,
        echo=lines.append,
    )
    return report, lines


def test_a_survey_task_over_its_limit_is_stored_as_timed_out_and_resumed(tmp_path: Path) -> None:
    # the alignment first, without a limit (it is reused below: its key has no sim_time)
    report, _ = _survey(tmp_path, 0.05, None)
    assert report.tasks_run == 1 and report.tasks_failed == 0
    # 20 000 s of closed loop (1.8 million MPC steps) cannot end within 3 s
    report, lines = _survey(tmp_path, 20_000.0, 3.0)
    assert report.alignments_reused == 1 and report.tasks_run == 1
    assert report.tasks_failed == 1
    (path,) = (tmp_path / "pendulum1" / "tasks").glob("*.json")
    record = json.loads(path.read_text())
    assert record["error"] == timed_out_reason(3.0) == "timed out after 3 s"
    assert record["timed_out"] and record["timeout_s"] == 3.0 and not record["ok"]
    assert any("timed out after 3 s" in line for line in lines), lines
    with open(tmp_path / "results.csv", encoding="utf-8") as fh:
        assert "timed out after 3 s" in fh.read()
    assert "timed out after 3 s" in (tmp_path / "summary.md").read_text(encoding="utf-8")
    # the same limit again: a result, not redone
    report, lines = _survey(tmp_path, 20_000.0, 3.0)
    assert report.tasks_skipped == 1 and report.tasks_run == 0
    # a longer limit: computed again (and, here, timed out again at its own limit)
    report, _ = _survey(tmp_path, 20_000.0, 4.0)
    assert report.tasks_run == 1
    assert json.loads(path.read_text())["timeout_s"] == 4.0
    assert not multiprocessing.active_children()


def test_a_task_whose_process_died_is_tried_again(tmp_path: Path) -> None:
    report, _ = _survey(tmp_path, 0.05, None)
    (path,) = (tmp_path / "pendulum1" / "tasks").glob("*.json")
    record = json.loads(path.read_text())
    task = store.load_task(tmp_path, _task_of(record))
    assert task is not None
    crashed = {**record, "ok": False, "crashed": True, "error": "died (signal 11)"}
    store.write_json_atomic(path, crashed)
    assert store.load_task(tmp_path, _task_of(record)) is None
    report, _ = _survey(tmp_path, 0.05, None)
    assert report.tasks_run == 1 and json.loads(path.read_text())["ok"]


def _task_of(record: dict[str, Any]) -> Any:
    from ocptune.sim.survey.closed_loop import SurveyTask

    return SurveyTask(**record["task"])
