"""The HTTP API end to end: ``ocptune serve`` and ``ocptune worker`` as real processes on
the real PostgreSQL, every read compared with what Optuna itself reads from the storage.

* submit a study over HTTP → two queue workers run it to its budget → status, every page
  of trials, one trial, its trajectory file, the Pareto front with its recommendation and
  the report's figures read back equal ``optuna.load_study`` (and ``write_report`` of the
  same study);
* pause stops new trials from starting, resume restarts them, stop ends the study;
* a worker SIGKILLed during a trial of an API-submitted study: the trial ends FAIL, is
  retried, and the API's counts never exceed the budget.

Queue workers serve every study of their storage, so each test has a database of its own
(:func:`tests._api.own_database`). A thread polls ``GET /studies/{name}`` while workers run
and keeps the largest counts it saw.
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import threading
import time
from collections.abc import Callable, Iterator
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import optuna
import pytest
from optuna.storages import RetryHeartbeatStaleTrialCallback
from optuna.trial import TrialState

from ocptune.storage import make_storage
from ocptune.tuner.report import write_report
from tests._api import own_database, served
from tests._procs import left_in_group, started

pytestmark = [
    pytest.mark.filterwarnings("ignore::optuna.exceptions.ExperimentalWarning"),
    pytest.mark.filterwarnings("ignore:Heartbeat of storage:UserWarning"),
]

TOKEN = "test-token"
AUTH = {"Authorization": f"Bearer {TOKEN}"}
MS3 = {"n_nodes": 1, "borders": [0.0, 0.2, 0.6, 1.2]}
#: a cheap study: pendulum1, 0.3 s simulated, trials of 50-150 ms
PENDULUM = {
    "scenarios": ["pendulum1"],
    "sim_time": 0.3,
    "space": {
        "nodes": [1, 2],
        "intervals": [1, 3],
        "length_bounds": [0.1, 1.0],
        "horizon_bounds": [0.3, 2.0],
    },
}
#: trials of 0.4-1.5 s on an idle machine (15 s simulated gave 0.2-0.6 s there)
OOS = {
    "scenarios": ["oos_tracking"],
    "scenario_options": {"oos_tracking": {"plant": "rk4"}},
    "sim_time": 30.0,
    "space": {"intervals": [1, 3], "length_bounds": [0.2, 1.0], "horizon_bounds": [0.5, 2.0]},
}
DONE = ("complete", "pruned")


@pytest.fixture
def db(pg_url: str) -> Iterator[str]:
    with own_database(pg_url, "ocptune_test_api") as url:
        yield url


def worker_args(url: str, artifacts: Path, *extra: str) -> list[str]:
    return [
        "--log-level",
        "INFO",
        "worker",
        "--storage",
        url,
        "--artifacts",
        str(artifacts),
        "--json",
        *extra,
    ]


def submit(client: httpx.Client, name: str, **fields: Any) -> dict[str, Any]:
    r = client.post("/studies", json={"name": name, **fields}, headers=AUTH)
    assert r.status_code == 201, r.text
    assert r.headers["location"] == f"/studies/{name}"
    return r.json()


def wait_for(what: str, condition: Callable[[], bool], timeout: float, log: Path) -> None:
    deadline = time.monotonic() + timeout
    while not condition():
        if time.monotonic() > deadline:
            raise AssertionError(f"not within {timeout} s: {what}\n{log.read_text()[-3000:]}")
        time.sleep(0.05)


@contextlib.contextmanager
def watched(base: str, name: str) -> Iterator[dict[str, int]]:
    """Poll the study's status over HTTP; yields the largest ``done`` and ``taken`` (also
    RUNNING and WAITING trials) seen, and how often it polled."""
    seen = {"done": 0, "taken": 0, "polls": 0}
    stop = threading.Event()

    def poll() -> None:
        with httpx.Client(base_url=base, timeout=10) as client:
            while not stop.is_set():
                c = client.get(f"/studies/{name}").json()["counts"]
                done = c["complete"] + c["pruned"]
                seen["done"] = max(seen["done"], done)
                seen["taken"] = max(seen["taken"], done + c["running"] + c["waiting"])
                seen["polls"] += 1
                stop.wait(0.1)

    thread = threading.Thread(target=poll, daemon=True)
    thread.start()
    try:
        yield seen
    finally:
        stop.set()
        thread.join(30)


def all_pages(client: httpx.Client, name: str, limit: int) -> list[dict[str, Any]]:
    trials: list[dict[str, Any]] = []
    link: str | None = f"/studies/{name}/trials?limit={limit}"
    while link is not None:
        page = client.get(link).json()
        assert len(page["trials"]) <= limit
        trials += page["trials"]
        link = page["links"]["next"]
    return trials


def utc(text: str | None) -> datetime | None:
    return None if text is None else datetime.fromisoformat(text)


def local_to_utc(value: datetime | None) -> datetime | None:
    return None if value is None else value.astimezone(UTC)


def stop_in_a_trial(pid: int, client: httpx.Client, timeout: float, log: Path) -> None:
    """SIGSTOP worker ``pid`` while it holds a trial of study ``kill`` in evaluation
    (RUNNING, its worker recorded: past the baseline). Stopped, it can neither tell a
    result nor record a heartbeat, so what the API shows stays true until the kill (a
    trial caught just before it ended made poll-then-kill racy on a loaded machine)."""

    def running() -> bool:
        trials = client.get("/studies/kill/trials").json()["trials"]
        return any(t["state"] == "running" and t["worker"] for t in trials)

    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if running():
            os.kill(pid, signal.SIGSTOP)
            if running():
                return
            os.kill(pid, signal.SIGCONT)
        time.sleep(0.05)
    raise AssertionError(
        f"not within {timeout} s: a trial in evaluation\n{log.read_text()[-3000:]}"
    )


# ------------------------------------------------------------------------------------------


def test_a_study_submitted_over_http_and_run_by_two_workers_reads_back_as_optuna_stores_it(
    db: str, tmp_path: Path
) -> None:
    n, artifacts = 10, tmp_path / "artifacts"
    with (
        served(db, tmp_path / "api.log", env={"OCPTUNE_ARTIFACTS": str(artifacts)}) as base,
        httpx.Client(base_url=base, timeout=60) as client,
    ):
        created = submit(client, "e2e", **PENDULUM, n_trials=n, enqueue=[MS3])
        assert created["state"] == "waiting"
        status = client.get("/studies/e2e").json()
        assert (status["state"], status["baseline"], status["budget"]) == ("waiting", None, n)
        assert status["counts"]["waiting"] == 1  # the enqueued configuration

        args = worker_args(db, artifacts, "--idle-exit", "3")
        with (
            watched(base, "e2e") as seen,
            started(args, log=tmp_path / "a.log") as a,
            started(args, log=tmp_path / "b.log") as b,
        ):
            reports = {}
            for proc, log in ((a, "a.log"), (b, "b.log")):
                out, _ = proc.communicate(timeout=180)
                assert proc.returncode == 0, (tmp_path / log).read_text()[-3000:]
                reports[proc.pid] = json.loads(out)["worker"]
                assert not left_in_group(proc.pid)
        assert (seen["done"], seen["taken"]) == (n, n) and seen["polls"] > 3
        assert sum(r["baseline_measured"] for r in reports.values()) == 1, reports

        study = optuna.load_study(study_name="e2e", storage=make_storage(db))
        stored = {t.number: t for t in study.get_trials(deepcopy=False)}

        # the status
        status = client.get("/studies/e2e").json()
        assert status["state"] == "done" and status["done"] == n
        counts = {
            k: sum(t.state == s for t in stored.values())
            for k, s in (
                ("complete", TrialState.COMPLETE),
                ("pruned", TrialState.PRUNED),
                ("failed", TrialState.FAIL),
            )
        }
        assert {k: status["counts"][k] for k in counts} == counts
        assert status["baseline"] == study.user_attrs["baseline"]
        assert status["spec"] == study.user_attrs["ocptune_spec"]
        workers = {w["name"]: w for w in status["workers"]}
        assert set(workers) == {t.user_attrs["worker"] for t in stored.values()}
        assert sum(w["trials"] for w in workers.values()) == len(stored)

        # every page, and one trial
        listed = all_pages(client, "e2e", limit=3)
        assert [t["number"] for t in listed] == sorted(stored)
        for view in listed:
            t = stored[view["number"]]
            assert view["state"] == t.state.name.lower()
            assert view["params"] == t.params
            assert (view["values"] is None) == (t.values is None)
            if t.values is not None:
                assert [view["values"]["J1"], view["values"]["J2"]] == t.values
            assert view["worker"] == t.user_attrs["worker"]
            assert view["reason"] == t.user_attrs.get("prune_reason")
            assert utc(view["started"]) == local_to_utc(t.datetime_start)
            assert view["metrics"]["pendulum1"] == t.user_attrs["pendulum1"]
        first = client.get("/studies/e2e/trials/0").json()
        assert first == listed[0]
        # the enqueued configuration was evaluated first, on its borders, and said in words
        assert (first["n_nodes"], first["borders"]) == (1, pytest.approx(MS3["borders"]))
        assert first["description"] == "multiple shooting, 3 intervals: 0.2 s, 0.4 s, 0.6 s"
        pruned = client.get("/studies/e2e/trials", params={"state": "pruned"}).json()
        assert pruned["total"] == counts["pruned"]
        assert all(t["state"] == "pruned" and t["reason"] for t in pruned["trials"])

        # the trajectory file is the one the worker stored
        r = client.get("/studies/e2e/trials/0/artifacts/pendulum1")
        assert r.status_code == 200 and r.headers["content-type"] == "application/octet-stream"
        on_disk = artifacts / stored[0].user_attrs["artifacts"]["pendulum1"]
        assert r.content == on_disk.read_bytes()
        (tmp_path / "got.npz").write_bytes(r.content)
        with np.load(tmp_path / "got.npz", allow_pickle=False) as got:
            assert "run0_x" in got.files and got["run0_x"].shape[0] > 1

        # the Pareto front: Optuna's own non-dominated trials, and the budget rule
        front = client.get("/studies/e2e/pareto").json()
        best = sorted(study.best_trials, key=lambda t: (t.values[0], t.values[1], t.number))
        assert [t["number"] for t in front["trials"]] == [t.number for t in best]
        for row, t in zip(front["trials"], best, strict=True):
            assert [row["J1"], row["J2"]] == t.values
        complete = [t for t in stored.values() if t.state == TrialState.COMPLETE]
        within = [t for t in complete if t.values[0] <= 1.0]
        rec = front["recommended"]
        if within:
            expect = min(within, key=lambda t: (t.values[1], t.values[0], t.number))
            assert (rec["rule"], rec["trial"]["number"]) == ("budget", expect.number)
        else:
            assert rec["rule"] == "knee" and rec["trial"]["number"] in {t.number for t in best}
        # a budget no trial meets: the knee, a member of the front
        tight = min(t.values[0] for t in complete) / 2
        knee = client.get("/studies/e2e/pareto", params={"budget": tight}).json()
        assert knee["recommended"]["rule"] == "knee"
        assert knee["recommended"]["trial"]["number"] in {t.number for t in best}

        # the report's figures: those write_report draws for the same study
        figures = client.get("/studies/e2e/report").json()["figures"]
        write_report(study, tmp_path / "report")
        drawn = sorted(p.stem for p in (tmp_path / "report").glob("*.png"))
        assert sorted(figures) == drawn and "pareto" in drawn
        png = client.get(figures["pareto"])
        assert png.status_code == 200 and png.headers["content-type"] == "image/png"
        assert png.content[:8] == b"\x89PNG\r\n\x1a\n"
        (tmp_path / "pareto.png").write_bytes(png.content)  # kept for a look


def test_pause_stops_new_trials_resume_restarts_them_and_stop_ends_the_study(
    db: str, tmp_path: Path
) -> None:
    n = 400  # more than the test lets it run
    with (
        served(db, tmp_path / "api.log") as base,
        httpx.Client(base_url=base, timeout=60) as client,
    ):
        submit(client, "life", **PENDULUM, n_trials=n)
        log = tmp_path / "w.log"
        with started(worker_args(db, tmp_path / "artifacts", "--idle-exit", "4"), log=log) as w:

            def started_trials() -> list[dict[str, Any]]:
                return all_pages(client, "life", limit=500)

            wait_for(
                "3 finished trials",
                lambda: client.get("/studies/life").json()["done"] >= 3,
                120,
                log,
            )
            r = client.post("/studies/life/pause", headers=AUTH)
            assert r.status_code == 200 and r.json()["state"] == "paused", r.text
            paused_at = datetime.now(UTC)
            wait_for(
                "the running trial to finish",
                lambda: client.get("/studies/life").json()["counts"]["running"] == 0,
                60,
                log,
            )
            time.sleep(2.0)  # a worker that ignored the pause would start trials now
            during = started_trials()
            late = [t["number"] for t in during if utc(t["started"]) > paused_at]
            assert late == [], f"trials started while paused: {late}"
            assert client.get("/studies/life").json()["state"] == "paused"

            r = client.post("/studies/life/resume", headers=AUTH)
            assert r.status_code == 200 and r.json()["state"] == "running", r.text
            wait_for(
                "a trial after resume",
                lambda: len(started_trials()) > len(during),
                60,
                log,
            )
            r = client.post("/studies/life/stop", headers=AUTH)
            assert r.status_code == 200 and r.json()["state"] == "stopped", r.text
            stopped_at = datetime.now(UTC)
            out, _ = w.communicate(timeout=120)  # idle once nothing can be claimed
            assert w.returncode == 0, log.read_text()[-3000:]
        trials = started_trials()
        assert [t["number"] for t in trials if utc(t["started"]) > stopped_at] == []
        final = client.get("/studies/life").json()
        assert final["state"] == "stopped" and 3 < final["done"] < n
        assert final["counts"]["running"] == 0
        # a stopped study takes no transition
        for action in ("pause", "resume", "stop"):
            r = client.post(f"/studies/life/{action}", headers=AUTH)
            assert r.status_code == 409 and "stopped" in r.json()["detail"], r.text
        assert json.loads(out)["worker"]["evaluated"] == final["done"]


def test_a_worker_killed_during_a_trial_is_retried_and_the_counts_never_exceed_the_budget(
    db: str, tmp_path: Path
) -> None:
    n = 2
    with (
        served(db, tmp_path / "api.log") as base,
        httpx.Client(base_url=base, timeout=60) as client,
    ):
        submit(client, "kill", **OOS, n_trials=n)
        # 1 s heartbeats, stale after 3 s (the storage's defaults: 5 s and 20 s)
        beats = ("--heartbeat-interval", "1", "--grace-period", "3")
        args = worker_args(db, tmp_path / "artifacts", *beats)
        with watched(base, "kill") as seen:
            log = tmp_path / "first.log"
            with started(args, log=log) as first:
                stop_in_a_trial(first.pid, client, 120, log)
                os.killpg(first.pid, signal.SIGKILL)  # the worker and its evaluation process
                killed_at = datetime.now()
                first.wait(10)
            assert first.returncode == -signal.SIGKILL
            (killed,) = [
                t
                for t in client.get("/studies/kill/trials").json()["trials"]
                if t["state"] == "running"
            ]
            # a queue worker takes over: it fails the stale trial (after the grace period,
            # --grace-period) and evaluates its retry. It starts once the last heartbeat
            # (at most 1 s before the kill) is older than the grace period, so its first
            # claim must fail the trial
            time.sleep(max(0.0, 3 + 1.5 - (datetime.now() - killed_at).total_seconds()))
            log = tmp_path / "second.log"
            with started(args, log=log) as second:
                wait_for(
                    "the study done",
                    lambda: client.get("/studies/kill").json()["state"] == "done",
                    240,
                    log,
                )
                second.send_signal(signal.SIGTERM)  # it would wait for more studies
                assert second.wait(30) == 128 + signal.SIGTERM, log.read_text()[-3000:]
        trials = {t["number"]: t for t in client.get("/studies/kill/trials").json()["trials"]}
        assert trials[killed["number"]]["state"] == "fail"
        study = optuna.load_study(study_name="kill", storage=make_storage(db))
        # failed as stale after --grace-period 3, not the storage's default of 20 s: at the
        # second worker's first claim, before it started any trial (with 20 s the stale
        # trial would still run then). An order, not a wall-clock limit a loaded machine
        # can miss (it was `< 15 s` after the kill: the worker's start and a trial count)
        failed_at = study.get_trials(deepcopy=False)[killed["number"]].datetime_complete
        later = [t.datetime_start for t in study.get_trials(deepcopy=False)]
        first_claim = min(d for d in later if d is not None and d > killed_at)
        assert failed_at is not None and failed_at <= first_claim, (failed_at, first_claim)
        (retry,) = [
            t
            for t in study.get_trials(deepcopy=False)
            if RetryHeartbeatStaleTrialCallback.retried_trial_number(t) == killed["number"]
        ]
        assert retry.params == killed["params"] and trials[retry.number]["state"] in DONE
        status = client.get("/studies/kill").json()
        assert (status["state"], status["done"], status["counts"]["failed"]) == ("done", n, 1)
        assert (seen["done"], seen["taken"]) == (n, n) and seen["polls"] > 10
