"""Read latency of the HTTP API (`ocptune serve`) under concurrent clients while workers write.

Run ``python bench/bench_api.py [--backend sqlite|postgresql|both] [--clients 8]
[--seconds 15] [--requests 2000] [--trials 1000] [--writers 2] [--write-rate 4]
[--pg-url URL] [--json]`` from the repository root. Everything stays on the loopback
interface: the server binds 127.0.0.1 on a free port, the clients and the writers run on
this machine, and nothing is left behind (the SQLite file lives in a temporary directory;
on PostgreSQL the bench creates a database of its own, ``ocptune_bench_api_<hex>``, and
drops it at the end, also after an error or Ctrl-C).

Per backend:

1. **A synthetic study** of ``--trials`` COMPLETE trials, made the way ocptune makes one:
   ``tuner.create_study(..., measure_baseline=False)`` with a cheap spec (``pendulum1``,
   the small space of ``tests/test_queue.py``), then a baseline stored as a worker stores
   it (so the study is not ``waiting``), then the trials through Optuna's API
   (``optuna.trial.create_trial`` + ``study.add_trials``): random valid grids of the space
   (``SearchSpace.horizon_range``; ``tuner.report`` reads them back), objectives with a
   real trade-off (J1 0.5-3, J2 0.5-2.5, tens of Pareto points) and the user attrs a worker
   writes (``worker``, ``seconds``, the per-scenario metrics, ``J1_study``, ``borders``,
   ...), each finished trial with its last heartbeat. Nothing is simulated. The bench
   checks ``tuner.report.pareto_front`` on it and times ``study_status`` and
   ``pareto_front`` in its own process, one call at a time (no HTTP): the floor of the
   matching endpoints.
2. **Writers**: ``--writers`` processes that write like ``ocptune worker`` does, into a
   second study of the same database (**the study being written**: built as the first,
   ``--trials`` synthetic COMPLETE trials, but with a budget it never reaches, so it stays
   ``running``), together ``--write-rate`` trials per second: per
   trial, under the budget lock, the study attrs, orphaned and stale trials, the trial
   counts, ``ask`` and the first heartbeat, the sampled parameters; then the ``worker``
   attr, the "evaluation" (a sleep), each user attr in its own transaction, ``tell``.
   They run for the whole measurement. Real ``ocptune worker`` processes would spend the
   2 cores of this machine on CasADi and sample with TPE (CPU in the worker); a writer that
   does a worker's storage writes at a realistic rate, and not its computing, is the
   bounded choice: the reads contend with the writes (SQLite's file lock, PostgreSQL's
   row locks and WAL), not with simulations. The first study keeps exactly ``--trials``
   trials.
3. **The server**: ``ocptune serve --host 127.0.0.1 --port P --storage URL`` as a
   subprocess (without ``OCPTUNE_API_TOKEN``: reads are open and it binds loopback only),
   started after the study is built, ready when ``GET /ready`` answers 200.
4. **Per endpoint**, one after another: ``--clients`` threads, each with its own keep-alive
   HTTP/1.1 connection, send requests back to back (a closed loop: a client sends its next
   request when the answer to the last one has arrived) until ``--requests`` requests were
   sent in all or ``--seconds`` passed. Each client first sends ``--warmup`` requests that
   are not counted, then waits for the others and opens its connection anew; the first
   answer of each endpoint is checked (JSON, the study's trial count, 100 trials per page,
   the size of the Pareto front). A request is timed from sending it to having read the
   whole body; an error is a non-200 answer or a failed connection (the client
   reconnects). ``GET /health`` is measured first, as the floor of the server and of this
   harness. The trials endpoint is read page by page (``offset`` 0, 100, ..., ``limit``
   100), so no single page is favoured.
5. **The study being written** (with writers only): the same three endpoints (rows
   ``written: ...``) on the study the writers write into, whose status, trials and front
   change while it is read: a status is made anew on each change of the study's version
   (a trial claimed, finished, a heartbeat), the front on each new COMPLETE trial; a page
   whose trials are all finished is built from their kept views, and a page with a
   running trial (``?state=running``) is read anew on every request. Its pages: ``offset``
   0, 100, ..., of the synthetic trials and ``?state=running`` (the trials the writers
   hold). The first answers are checked
   against at least ``--trials`` COMPLETE trials, ``running``, and a non-empty front.

Printed per backend: requests, errors, requests per second (counted requests over the
measurement's wall time), p50, p95 and max latency [ms], the mean size of an answer [kB],
and whether the goal holds (p95 < 50 ms and no error; ``/health`` is not part of it). With
closed-loop clients the latency includes the wait in the server's queue: with C clients and
a server that answers one request at a time in s ms, the latency is about C × s (Little's
law), so 8 clients need s < ~6 ms for p95 < 50 ms.
"""

from __future__ import annotations

import argparse
import contextlib
import http.client
import json
import multiprocessing
import os
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
import uuid
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

PG_URL = "postgresql://postgres@127.0.0.1:5432/test"
HOST = "127.0.0.1"
GOAL_MS = 50.0
#: how the bench runs ``ocptune serve`` (the installed CLI, with this interpreter)
SERVER_CODE = "import sys; from ocptune.service.cli import main; sys.exit(main())"
SCENARIO = "pendulum1"
BENCH_WORKER = "bench-api"
PAGE = 100

#: one ``pendulum1`` baseline's figures (0.3 s simulated), as ``Evaluator.run_baseline``
#: stores them: the synthetic trials scale these
_BASE_METRICS: dict[str, Any] = {
    "closed_loop_cost": 0.0034222,
    "fallbacks": 0,
    "iteration_limit": 0,
    "not_converged": 0,
    "iterations_mean": 5.395,
    "iterations_max": 7,
    "n_steps": 81,
    "n_x": 29,
    "n_g": 21,
    "loop_time_s": 0.02241,
    "loop_overhead_share": 0.486,
    "solve_time_p05_s": 0.000176,
    "solve_time_median_s": 0.000195,
    "solve_time_q95_s": 0.000313,
    "solve_time_max_s": 0.000999,
    "solve_time_first_s": 0.000539,
    "solve_cpu_time_p05_s": 0.000176,
    "solve_cpu_time_median_s": 0.000195,
    "solve_cpu_time_q95_s": 0.003904,
    "solve_cpu_time_max_s": 0.004346,
    "solve_cpu_time_first_s": 0.000538,
    "max_iter": 15,
    "max_angle_error_rad": 0.002659,
    "final_angle_error_rad": 0.000743,
    "input_violation_max": 0.0,
    "checkpoints": {},
}


def _progress(text: str) -> None:
    print(f"bench_api: {text}", file=sys.stderr, flush=True)


# ------------------------------------------------------------------------------------------
# The synthetic study
# ------------------------------------------------------------------------------------------


def bench_spec(n_trials: int) -> Any:
    """The cheap spec of ``tests/test_queue.py`` (``pendulum_spec``)."""
    from ocptune.tuner import SearchSpace, StudySpec

    return StudySpec(
        scenarios=(SCENARIO,),
        sim_time=0.3,
        space=SearchSpace(
            nodes=(1, 2), intervals=(1, 3), length_bounds=(0.1, 1.0), horizon_bounds=(0.3, 2.0)
        ),
        n_trials=n_trials,
    )


def _params(space: Any, period: float, rng: np.random.Generator) -> tuple[dict, dict]:
    """Random valid parameters of ``space`` and their distributions (as ``suggest`` makes)."""
    from optuna.distributions import CategoricalDistribution, FloatDistribution, IntDistribution

    n = int(rng.integers(space.intervals[0], space.intervals[1] + 1))
    t_lo, t_hi = space.horizon_range(n, period)
    params: dict[str, Any] = {
        "n_nodes": int(rng.choice(space.nodes)),
        "n_intervals": n,
        f"horizon_k{n}": float(rng.uniform(t_lo, t_hi)),
    }
    dists: dict[str, Any] = {
        "n_nodes": CategoricalDistribution(list(space.nodes)),
        "n_intervals": IntDistribution(*space.intervals),
        f"horizon_k{n}": FloatDistribution(t_lo, t_hi),
    }
    for i in range(n - 1):
        params[f"share_k{n}_{i}"] = float(rng.uniform())
        dists[f"share_k{n}_{i}"] = FloatDistribution(0.0, 1.0)
    return params, dists


def _objectives(rng: np.random.Generator) -> tuple[float, float]:
    """(J1, J2) on a trade-off: the faster, the costlier, with a spread above the curve."""
    u = float(rng.uniform())
    j1 = 0.5 + 2.5 * u
    j2 = min(0.5 + 1.2 * (1.0 - u) ** 2 + float(rng.gamma(3.0, 0.1)), 2.5)
    return j1, j2


def _trial_attrs(candidate: Any, j1: float, j2: float, worker: str, seconds: float) -> dict:
    """The user attrs a worker stores on a COMPLETE trial (``Evaluation.attrs`` + its own)."""
    metrics = dict(_BASE_METRICS)
    for key in ("solve_cpu_time_q95_s", "solve_time_q95_s", "solve_time_median_s"):
        metrics[key] = _BASE_METRICS[key] * j1
    metrics["closed_loop_cost"] = _BASE_METRICS["closed_loop_cost"] * j2
    metrics["n_x"] = 8 * candidate.n_nodes * candidate.n_intervals
    return {
        "worker": worker,
        "borders": list(candidate.borders),
        "horizon": candidate.horizon,
        "solver": "fatrop",
        "clock": "cpu",
        "timed_as": "ms_euler" if candidate.n_nodes == 1 else "lgr_loc_star",
        SCENARIO: metrics,
        f"{SCENARIO}_q95_ratio": j1,
        f"{SCENARIO}_cost_ratio": j2,
        "J1_study": j1,
        "J1_local": j1,
        "local_baseline_q95_s": {SCENARIO: _BASE_METRICS["solve_cpu_time_q95_s"]},
        "artifacts": {SCENARIO: f"{uuid.uuid4()}.npz"},
        "seconds": seconds,
    }


def create_bench_study(url: str, name: str, n_trials: int) -> tuple[Any, Any]:
    """An ocptune study as the API creates it, with its baseline stored as a worker does."""
    import optuna

    from ocptune.storage import make_storage
    from ocptune.tuner import create_study
    from ocptune.tuner.study import BASELINE_ATTR, BASELINE_BY_ATTR

    storage = make_storage(url, create_tables=True)
    study = create_study(name, storage, bench_spec(n_trials), measure_baseline=False)
    study.set_user_attr(BASELINE_BY_ATTR, f"{BENCH_WORKER}:0")
    study.set_user_attr(BASELINE_ATTR, {SCENARIO: dict(_BASE_METRICS)})
    return optuna.load_study(study_name=name, storage=storage), storage


def build_study(
    url: str, name: str, n: int, seed: int, *, budget: int | None = None, timed_calls: bool = True
) -> dict[str, Any]:
    """Study ``name`` with ``n`` COMPLETE synthetic trials (of a budget of ``budget``,
    default ``n``); what it holds, and (``timed_calls``) in-process times of the library
    calls behind the endpoints."""
    import optuna
    import sqlalchemy

    from ocptune.tuner import pareto_front, study_status
    from ocptune.tuner.study import PERIOD_ATTR

    t0 = time.perf_counter()
    study, rdb = create_bench_study(url, name, budget or n)
    period = float(study.user_attrs[PERIOD_ATTR])
    space = bench_spec(n).space
    rng = np.random.default_rng(seed)
    workers = [f"{BENCH_WORKER}-host:{1000 + i}" for i in range(2)]
    trials = []
    for k in range(n):
        params, dists = _params(space, period, rng)
        j1, j2 = _objectives(rng)
        attrs = _trial_attrs(
            space.candidate(params, period), j1, j2, workers[k % 2], float(rng.uniform(0.05, 0.3))
        )
        trials.append(
            optuna.trial.create_trial(
                params=params, distributions=dists, values=[j1, j2], user_attrs=attrs
            )
        )
    study.add_trials(trials)
    # a finished trial keeps its worker's last heartbeat (the status reads them all)
    study_id = rdb.get_study_id_from_name(name)
    with rdb.engine.begin() as conn:
        conn.execute(
            sqlalchemy.text(
                "INSERT INTO trial_heartbeats (trial_id, heartbeat) SELECT trial_id, "
                "datetime_complete FROM trials WHERE study_id = :sid"
            ),
            {"sid": study_id},
        )
    built_s = time.perf_counter() - t0

    def timed(fn: Any) -> tuple[float, Any]:
        times, out = [], None
        for _ in range(3):
            t = time.perf_counter()
            out = fn()
            times.append(time.perf_counter() - t)
        return 1e3 * float(np.median(times)), out

    if not timed_calls:
        status = study_status(rdb, name).as_dict()
        front = pareto_front(optuna.load_study(study_name=name, storage=rdb)).as_dict()
        status_ms = front_ms = trials_ms = float("nan")
    else:
        status_ms, status = timed(lambda: study_status(rdb, name).as_dict())
        front_ms, front = timed(
            lambda: pareto_front(optuna.load_study(study_name=name, storage=rdb)).as_dict()
        )
        trials_ms, _ = timed(lambda: rdb.get_all_trials(study_id, deepcopy=False))
    if status["counts"].get("complete") != n:
        raise RuntimeError(f"the synthetic study holds {status['counts']}, not {n} COMPLETE trials")
    if len(front["trials"]) < 2:
        raise RuntimeError(f"the synthetic study's Pareto front is trivial: {front['trials']}")
    return {
        "trials": n,
        "front": len(front["trials"]),
        "state": status["state"],
        "built_s": built_s,
        "in_process_ms": {
            "study_status": status_ms,
            "pareto_front": front_ms,
            "get_all_trials": trials_ms,
        },
    }


# ------------------------------------------------------------------------------------------
# Writers (separate processes)
# ------------------------------------------------------------------------------------------


def _writer(url: str, name: str, rate: float, seed: int, stop: Any, ready: Any, out: Any) -> None:
    """Write trials into study ``name`` like ``ocptune worker`` does, ``rate`` per second."""
    import warnings

    import optuna
    from optuna.storages import fail_stale_trials

    from ocptune.storage import budget_lock, fail_orphaned_trials, make_storage, trial_counts
    from ocptune.tuner.study import PERIOD_ATTR

    warnings.simplefilter("ignore")  # Optuna's experimental / heartbeat warnings
    optuna.logging.set_verbosity(optuna.logging.ERROR)
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent stops us through `stop`
    storage = make_storage(url)
    study = optuna.load_study(
        study_name=name, storage=storage, sampler=optuna.samplers.RandomSampler(seed=seed)
    )
    study_id = storage.get_study_id_from_name(name)
    space = bench_spec(1).space
    period = float(study.user_attrs[PERIOD_ATTR])
    me = f"{BENCH_WORKER}-writer:{os.getpid()}"
    rng = np.random.default_rng(seed)
    period_s = 1.0 / rate  # one trial per period: claim, evaluate (sleep), record
    done = errors = 0
    last_error = ""
    storage_s: list[float] = []  # per trial: its time in storage calls (all but the sleep)
    beat_errors: list[str] = []

    def beat(trial_id: int, halt: threading.Event) -> None:  # a worker's _Heartbeat
        while not halt.wait(storage.heartbeat_interval or 5):
            try:
                storage.record_heartbeat(trial_id)
            except Exception as exc:
                beat_errors.append(f"heartbeat: {type(exc).__name__}: {exc}"[:300])

    while not stop.is_set():
        t0 = time.monotonic()
        halt = threading.Event()
        try:
            with budget_lock(url, name):
                storage.get_study_user_attrs(study_id)
                fail_orphaned_trials(storage, study_id)
                fail_stale_trials(study)
                trial_counts(storage)
                trial = study.ask()
                storage.record_heartbeat(trial._trial_id)
                threading.Thread(target=beat, args=(trial._trial_id, halt), daemon=True).start()
                candidate = space.suggest(trial, period)
            trial.set_user_attr("worker", me)
            j1, j2 = _objectives(rng)
            t_eval = time.monotonic()
            stop.wait(max(0.0, t0 + 0.8 * period_s - t_eval))  # the evaluation
            t_eval = time.monotonic() - t_eval
            attrs = _trial_attrs(candidate, j1, j2, me, time.monotonic() - t0)
            del attrs["worker"]
            for key, value in attrs.items():  # one transaction each, as a worker
                trial.set_user_attr(key, value)
            study.tell(trial, [j1, j2])
            done += 1
            if ready.is_set():  # the first trial (imports, connections) is not counted
                storage_s.append(time.monotonic() - t0 - t_eval)
            ready.set()
        except Exception as exc:  # counted and reported; the writer carries on
            errors += 1
            last_error = f"{type(exc).__name__}: {exc}"[:300]
        finally:
            halt.set()
        stop.wait(max(0.0, t0 + period_s - time.monotonic()))
    if beat_errors:
        errors += len(beat_errors)
        last_error = last_error or beat_errors[-1]
    out.put(
        {
            "pid": os.getpid(),
            "trials": done,
            "errors": errors,
            "last_error": last_error,
            "storage_s": storage_s,
        }
    )


class Writers:
    """``n`` writer processes (``spawn``) on study ``name``, ``rate`` trials/s together."""

    def __init__(self, url: str, name: str, n: int, rate: float, seed: int) -> None:
        ctx = multiprocessing.get_context("spawn")
        self._stop = ctx.Event()
        self._out = ctx.Queue()
        self._ready = [ctx.Event() for _ in range(n)]
        self._procs = [
            ctx.Process(
                target=_writer,
                args=(url, name, rate / n, seed + 1 + i, self._stop, self._ready[i], self._out),
                name=f"bench-api-writer-{i}",
                daemon=True,
            )
            for i in range(n)
        ]
        self._url, self._name = url, name
        self._t0 = self._t1 = 0.0
        self._count0 = 0

    def start(self, timeout: float = 120.0) -> None:
        for p in self._procs:
            p.start()
        deadline = time.monotonic() + timeout
        for p, ready in zip(self._procs, self._ready, strict=True):
            while not ready.wait(0.2):
                if not p.is_alive() or time.monotonic() > deadline:
                    raise RuntimeError(f"writer {p.name} did not write its first trial")
        self._count0 = self._complete()
        self._t0 = time.perf_counter()

    def _complete(self) -> int:
        from ocptune.tuner import study_status

        return int(study_status(self._url, self._name).counts.get("complete", 0))

    def stop(self) -> dict[str, Any]:
        """Stop them (also if some never started); what they wrote while measured."""
        self._t1 = time.perf_counter()
        written = None
        if self._t0 and all(p.is_alive() for p in self._procs):
            with contextlib.suppress(Exception):
                written = self._complete() - self._count0
        self._stop.set()
        stats: list[dict[str, Any]] = []
        for p in self._procs:
            if p.pid is None:
                continue
            p.join(15)
            if p.is_alive():
                p.kill()
                p.join(5)
        with contextlib.suppress(Exception):
            while len(stats) < len(self._procs):
                stats.append(self._out.get(timeout=1))
        span = self._t1 - self._t0 if self._t0 else 0.0
        per_trial = [v for st in stats for v in st["storage_s"]]
        return {
            "processes": len(self._procs),
            "trials_while_measured": written,
            "seconds": span,
            "trials_per_s": written / span if written is not None and span > 0 else None,
            "errors": sum(s["errors"] for s in stats),
            "storage_ms_per_trial_p50": 1e3 * float(np.median(per_trial)) if per_trial else None,
            "storage_ms_per_trial_p95": (
                1e3 * float(np.percentile(per_trial, 95)) if per_trial else None
            ),
            "storage_ms_per_trial_max": 1e3 * max(per_trial) if per_trial else None,
            "last_errors": [s["last_error"] for s in stats if s["last_error"]],
        }


# ------------------------------------------------------------------------------------------
# The server
# ------------------------------------------------------------------------------------------


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((HOST, 0))
        return int(s.getsockname()[1])


class Server:
    """``ocptune serve`` on a free loopback port, its output in ``log``."""

    def __init__(self, url: str, log: Path) -> None:
        self.port = _free_port()
        self.log = log
        env = {k: v for k, v in os.environ.items() if k not in ("OCPTUNE_API_TOKEN",)}
        env["OCPTUNE_STORAGE"] = url
        cmd = [sys.executable, "-c", SERVER_CODE, "serve", "--host", HOST]
        cmd += ["--port", str(self.port), "--storage", url]
        with log.open("wb") as f:
            self.proc = subprocess.Popen(
                cmd, stdout=f, stderr=subprocess.STDOUT, env=env, start_new_session=True
            )

    def wait_ready(self, timeout: float) -> float:
        t0 = time.perf_counter()
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise RuntimeError(
                    f"`ocptune serve` exited with {self.proc.returncode}:\n{self.tail()}"
                )
            with contextlib.suppress(OSError, http.client.HTTPException):
                conn = http.client.HTTPConnection(HOST, self.port, timeout=5)
                try:
                    conn.request("GET", "/ready")
                    resp = conn.getresponse()
                    resp.read()
                    if resp.status == 200:
                        return time.perf_counter() - t0
                finally:
                    conn.close()
            time.sleep(0.1)
        raise RuntimeError(f"`ocptune serve` not ready after {timeout:g} s:\n{self.tail()}")

    def tail(self, lines: int = 30) -> str:
        try:
            text = self.log.read_text(errors="replace").splitlines()
        except OSError:
            return ""
        return "\n".join(text[-lines:])

    def log_errors(self) -> int:
        """Lines of the server's output that report an error or a traceback."""
        try:
            text = self.log.read_text(errors="replace").splitlines()
        except OSError:
            return 0
        return sum(("Traceback" in t or " ERROR" in t or t.startswith("ERROR")) for t in text)

    def stop(self) -> None:
        if self.proc.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(self.proc.pid, signal.SIGTERM)
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(self.proc.pid, signal.SIGKILL)
                self.proc.wait(5)


# ------------------------------------------------------------------------------------------
# Clients
# ------------------------------------------------------------------------------------------


#: the study being written: the writers' study, ``<name>-writes``
WRITTEN = "-writes"


def _paths(endpoint: str, name: str, n_trials: int) -> list[str]:
    kind, written = endpoint.removesuffix("_written"), endpoint.endswith("_written")
    name = name + WRITTEN if written else name
    if kind == "health":
        return ["/health"]
    if kind == "status":
        return [f"/studies/{name}"]
    if kind == "trials":
        pages = max(1, -(-n_trials // PAGE))
        paths = [f"/studies/{name}/trials?offset={k * PAGE}&limit={PAGE}" for k in range(pages)]
        # the study being written: also the page of its running trials
        running = f"/studies/{name}/trials?state=running&limit={PAGE}"
        return [*paths, running] if written else paths
    return [f"/studies/{name}/pareto"]


LABELS = {
    "health": "GET /health",
    "status": "GET /studies/{name}",
    "trials": f"GET /studies/{{name}}/trials (limit {PAGE})",
    "pareto": "GET /studies/{name}/pareto",
    "status_written": "written: GET /studies/{name}",
    "trials_written": f"written: GET .../trials (limit {PAGE})",
    "pareto_written": "written: GET /studies/{name}/pareto",
}


def _check(endpoint: str, body: bytes, name: str, n_trials: int, front: int) -> str | None:
    """Why the first answer of ``endpoint`` is wrong, or None. The study being written
    has at least ``n_trials`` COMPLETE trials, and a front of its own."""
    try:
        data = json.loads(body)
    except ValueError:
        return f"not JSON: {body[:200]!r}"
    kind, written = endpoint.removesuffix("_written"), endpoint.endswith("_written")
    name = name + WRITTEN if written else name
    if kind == "health":
        return None if data.get("status") == "ok" else f"/health answered {data!r}"
    if kind == "status":
        complete = (data.get("counts") or {}).get("complete") or 0
        if data.get("name") != name or not (
            complete >= n_trials if written else complete == n_trials
        ):
            return f"status of {data.get('name')!r} counts {data.get('counts')!r}"
        if written and data.get("state") != "running":
            return f"the study being written is {data.get('state')!r}, not running"
    if kind == "trials":
        got, total = len(data.get("trials") or ()), data.get("total") or 0
        if not (total > n_trials if written else total == n_trials) or got != min(PAGE, n_trials):
            return f"page total {data.get('total')!r}, {got} trials"
    if kind == "pareto":
        got = len(data.get("trials") or ())
        if not (got >= 1 if written else got == front):
            return f"{got} Pareto trials, expected {front} (tuner.report.pareto_front)"
    return None


def _client(
    port: int,
    paths: list[str],
    offset: int,
    warmup: int,
    start: threading.Barrier,
    stop_at: list[float],
    budget: Any,
    lat: list[float],
    sizes: list[int],
    errors: dict[str, int],
    first: list[tuple[int, bytes]],
) -> None:
    conn = http.client.HTTPConnection(HOST, port, timeout=60)
    k = offset

    def one() -> tuple[int, bytes] | str:
        nonlocal conn, k
        path = paths[k % len(paths)]
        k += 1
        try:
            conn.request("GET", path, headers={"Accept": "application/json"})
            resp = conn.getresponse()
            return resp.status, resp.read()
        except (OSError, http.client.HTTPException) as exc:
            conn.close()
            conn = http.client.HTTPConnection(HOST, port, timeout=60)
            return type(exc).__name__

    try:
        for i in range(warmup):
            got = one()
            if i == 0 and offset == 0 and not isinstance(got, str):
                first.append(got)  # client 0's first answer: the first page
        start.wait()
        # a fresh connection: the server closes one idle for its keep-alive timeout (uvicorn:
        # 5 s), which a client waiting here for slower ones may have been
        conn.close()
        conn = http.client.HTTPConnection(HOST, port, timeout=60)
        conn.connect()
        while time.perf_counter() < stop_at[0] and budget():
            t = time.perf_counter()
            got = one()
            lat.append(time.perf_counter() - t)
            if isinstance(got, str) or got[0] != 200:
                key = got if isinstance(got, str) else str(got[0])
                errors[key] = errors.get(key, 0) + 1
            else:
                sizes.append(len(got[1]))
    finally:
        conn.close()


def measure(
    endpoint: str, port: int, name: str, info: dict[str, Any], args: argparse.Namespace
) -> dict[str, Any]:
    """``args.clients`` closed-loop clients on one endpoint; its row of the table."""
    paths = _paths(endpoint, name, info["trials"])
    lock = threading.Lock()
    left = [args.requests]

    def budget() -> bool:
        with lock:
            left[0] -= 1
            return left[0] >= 0

    start = threading.Barrier(args.clients + 1)
    stop_at = [float("inf")]
    lats: list[list[float]] = [[] for _ in range(args.clients)]
    sizes: list[list[int]] = [[] for _ in range(args.clients)]
    errs: list[dict[str, int]] = [{} for _ in range(args.clients)]
    first: list[tuple[int, bytes]] = []
    threads = [
        threading.Thread(
            target=_client,
            args=(
                port,
                paths,
                i,
                max(1, args.warmup),
                start,
                stop_at,
                budget,
                lats[i],
                sizes[i],
                errs[i],
                first,
            ),
            daemon=True,
        )
        for i in range(args.clients)
    ]
    for t in threads:
        t.start()
    start.wait(timeout=max(120.0, 10 * args.seconds))
    t0 = time.perf_counter()
    stop_at[0] = t0 + args.seconds
    for t in threads:
        t.join()
    wall = time.perf_counter() - t0
    lat_ms = 1e3 * np.array([v for lat in lats for v in lat])
    errors: dict[str, int] = {}
    for e in errs:
        for key, n in e.items():
            errors[key] = errors.get(key, 0) + n
    check = None
    if not first:
        check = "no answer during the warm-up"
    elif first[0][0] != 200:
        check = f"warm-up answer {first[0][0]}: {first[0][1][:200]!r}"
    else:
        check = _check(endpoint, first[0][1], name, info["trials"], info["front"])
    n = int(lat_ms.size)
    n_err = sum(errors.values())
    body = [v for size in sizes for v in size]
    p95 = float(np.percentile(lat_ms, 95)) if n else None
    return {
        "endpoint": endpoint,
        "label": LABELS[endpoint],
        "path": paths[0] if len(paths) == 1 else paths[0].replace("offset=0", "offset=k*100"),
        "requests": n,
        "errors": n_err,
        "error_kinds": errors,
        "wall_s": wall,
        "requests_per_s": n / wall if wall > 0 else None,
        "p50_ms": float(np.percentile(lat_ms, 50)) if n else None,
        "p95_ms": p95,
        "max_ms": float(lat_ms.max()) if n else None,
        "kb_per_answer": float(np.mean(body)) / 1e3 if body else None,
        "goal_met": (
            None
            if endpoint == "health"
            else bool(p95 is not None and p95 < GOAL_MS and n_err == 0 and check is None)
        ),
        "check": check,
    }


# ------------------------------------------------------------------------------------------
# Backends
# ------------------------------------------------------------------------------------------


@contextlib.contextmanager
def _sqlite(tmp: Path) -> Iterator[str]:
    yield f"sqlite:///{tmp}/bench_api.db"


@contextlib.contextmanager
def _postgresql(base: str) -> Iterator[str]:
    """A database of its own on the server of ``base``, dropped at the end."""
    import sqlalchemy

    from ocptune.storage import parse_url

    parsed = parse_url(base)
    db = f"ocptune_bench_api_{uuid.uuid4().hex[:12]}"
    admin = sqlalchemy.create_engine(parsed, isolation_level="AUTOCOMMIT")
    try:
        with admin.connect() as conn:
            conn.execute(sqlalchemy.text(f'CREATE DATABASE "{db}"'))
        try:
            yield parsed.set(database=db).render_as_string(hide_password=False)
        finally:
            with admin.connect() as conn:
                conn.execute(sqlalchemy.text(f'DROP DATABASE IF EXISTS "{db}" WITH (FORCE)'))
    finally:
        admin.dispose()


ENDPOINTS = ("health", "status", "trials", "pareto")
#: on the study the writers write into (only with writers)
WRITTEN_ENDPOINTS = ("status_written", "trials_written", "pareto_written")


def run_backend(backend: str, args: argparse.Namespace) -> dict[str, Any]:
    import optuna

    from ocptune.storage import redact

    with contextlib.ExitStack() as stack:
        tmp = Path(stack.enter_context(tempfile.TemporaryDirectory(prefix="bench_api_")))
        url = stack.enter_context(_sqlite(tmp) if backend == "sqlite" else _postgresql(args.pg_url))
        optuna.logging.set_verbosity(optuna.logging.WARNING)
        name = f"bench-api-{uuid.uuid4().hex[:8]}"
        _progress(f"{backend}: building study {name}: {args.trials} trials ({redact(url)})")
        info = build_study(url, name, args.trials, args.seed)
        ms = info["in_process_ms"]
        _progress(
            f"{backend}: built in {info['built_s']:.1f} s, Pareto front {info['front']} trials; "
            f"in-process study_status {ms['study_status']:.0f} ms, pareto_front "
            f"{ms['pareto_front']:.0f} ms"
        )
        writes: dict[str, Any] | None = None
        written: dict[str, Any] | None = None
        writers = None
        if args.writers and args.write_rate > 0:
            # the study being written: as many synthetic trials, a budget the writers never
            # reach (it stays running), its trials read while they write
            _progress(f"{backend}: building study {name}{WRITTEN}: {args.trials} trials")
            built = build_study(
                url, name + WRITTEN, args.trials, args.seed + 1, budget=10**6, timed_calls=False
            )
            written = {"trials": built["trials"], "front": built["front"]}
            writers = Writers(url, name + WRITTEN, args.writers, args.write_rate, args.seed)
        server = Server(url, tmp / "server.log")
        try:
            ready_s = server.wait_ready(args.startup_timeout)
            _progress(f"{backend}: server ready on {HOST}:{server.port} after {ready_s:.1f} s")
            if writers is not None:
                writers.start()
                _progress(
                    f"{backend}: {args.writers} writer(s) writing {args.write_rate:g} trials/s"
                )
            rows = []
            for endpoint in ENDPOINTS + (WRITTEN_ENDPOINTS if writers is not None else ()):
                _progress(f"{backend}: {LABELS[endpoint]}, {args.clients} clients")
                rows.append(measure(endpoint, server.port, name, info, args))
                if rows[-1]["check"]:
                    _progress(f"{backend}: {LABELS[endpoint]}: WRONG ANSWER: {rows[-1]['check']}")
            if written is not None:
                from ocptune.tuner import study_status

                counts = study_status(url, name + WRITTEN).counts
                written.update(complete_at_end=counts["complete"], running_at_end=counts["running"])
        finally:
            if writers is not None:
                writes = writers.stop()
            server.stop()
        log_errors = server.log_errors()
        if log_errors:
            _progress(f"{backend}: the server logged {log_errors} error lines; its tail:")
            print(server.tail(), file=sys.stderr, flush=True)
        return {
            "backend": backend,
            "study": info,
            "clients": args.clients,
            "rows": rows,
            "writers": writes,
            "written_study": written,
            "server_log_error_lines": log_errors,
        }


# ------------------------------------------------------------------------------------------
# Output and CLI
# ------------------------------------------------------------------------------------------


def _f(v: float | None, spec: str) -> str:
    return "-" if v is None else format(v, spec)


def table(r: dict[str, Any], args: argparse.Namespace) -> str:
    info, w = r["study"], r["writers"]
    ms = info["in_process_ms"]
    width = max(len(row["label"]) for row in r["rows"])
    lines = [
        f"# bench_api: {r['backend']}, study of {info['trials']} COMPLETE trials (Pareto "
        f"front {info['front']}, state {info['state']}), {r['clients']} clients, "
        f"{args.seconds:g} s or {args.requests} requests per endpoint, warm-up "
        f"{args.warmup} per client",
        f"{'endpoint':<{width}}  {'requests':>8}  {'errors':>6}  {'req/s':>7}  {'p50_ms':>7}  "
        f"{'p95_ms':>7}  {'max_ms':>8}  {'kB':>6}  goal",
        f"{'-' * width}  {'-' * 8}  {'-' * 6}  {'-' * 7}  {'-' * 7}  {'-' * 7}  {'-' * 8}  "
        f"{'-' * 6}  ----",
    ]
    for row in r["rows"]:
        goal = {None: "-", True: "yes", False: "NO"}[row["goal_met"]]
        lines.append(
            f"{row['label']:<{width}}  {row['requests']:>8}  {row['errors']:>6}  "
            f"{_f(row['requests_per_s'], '.1f'):>7}  {_f(row['p50_ms'], '.1f'):>7}  "
            f"{_f(row['p95_ms'], '.1f'):>7}  {_f(row['max_ms'], '.1f'):>8}  "
            f"{_f(row['kb_per_answer'], '.1f'):>6}  {goal}"
        )
    for row in r["rows"]:
        if row["error_kinds"]:
            lines.append(f"# {row['label']}: errors {row['error_kinds']}")
        if row["check"]:
            lines.append(f"# {row['label']}: WRONG ANSWER: {row['check']}")
    lines.append(
        f"# goal: p95 < {GOAL_MS:g} ms and 0 errors (/health is the floor, not part of it)"
    )
    if w is None:
        lines.append("# writers: none")
    else:
        rate = w["trials_per_s"]
        lines.append(
            f"# writers: {w['processes']} processes, {w['trials_while_measured']} trials written "
            f"into the study being written during the {w['seconds']:.0f} s measured "
            f"({_f(rate, '.1f')}/s of {args.write_rate:g}), {w['errors']} errors; a trial's "
            f"storage calls took p50 {_f(w['storage_ms_per_trial_p50'], '.0f')} ms, p95 "
            f"{_f(w['storage_ms_per_trial_p95'], '.0f')} ms, max "
            f"{_f(w['storage_ms_per_trial_max'], '.0f')} ms"
            + (f" (last: {'; '.join(w['last_errors'])})" if w["last_errors"] else "")
        )
    ws = r.get("written_study")
    if ws is not None:
        lines.append(
            f"# written: the study the writers write into, {ws['trials']} synthetic COMPLETE "
            f"trials at the start (Pareto front {ws['front']}); after its reads "
            f"{ws.get('complete_at_end', '-')} COMPLETE, {ws.get('running_at_end', '-')} "
            "running; its trial pages: offsets 0-"
            f"{(max(1, -(-info['trials'] // PAGE)) - 1) * PAGE} and ?state=running"
        )
    lines.append(
        f"# in-process, no HTTP, one call at a time (median of 3): study_status "
        f"{ms['study_status']:.0f} ms, pareto_front(load_study) {ms['pareto_front']:.0f} ms, "
        f"get_all_trials {ms['get_all_trials']:.0f} ms"
    )
    if r["server_log_error_lines"]:
        lines.append(f"# the server logged {r['server_log_error_lines']} error lines")
    return "\n".join(lines)


def _positive(kind: type) -> Any:
    def parse(text: str) -> Any:
        value = kind(text)
        if not value > 0:
            raise argparse.ArgumentTypeError(f"must be > 0, but got {text}")
        return value

    return parse


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument(
        "--backend", default="both", choices=("sqlite", "postgresql", "both"), help="(both)"
    )
    ap.add_argument(
        "--clients", type=_positive(int), default=8, help="concurrent clients per endpoint (8)"
    )
    ap.add_argument(
        "--seconds", type=_positive(float), default=15.0, help="at most this long per endpoint (15)"
    )
    ap.add_argument(
        "--requests",
        type=_positive(int),
        default=2000,
        help="at most this many counted requests per endpoint (2000)",
    )
    ap.add_argument(
        "--warmup", type=int, default=2, help="uncounted requests per client and endpoint (2)"
    )
    ap.add_argument(
        "--trials", type=_positive(int), default=1000, help="trials of the study (1000)"
    )
    ap.add_argument("--writers", type=int, default=2, help="writer processes (2; 0: none)")
    ap.add_argument(
        "--write-rate",
        type=float,
        default=4.0,
        help="trials per second the writers write together (4)",
    )
    default_pg = os.environ.get("OCPTUNE_BENCH_PG_URL") or PG_URL
    ap.add_argument(
        "--pg-url",
        default=default_pg,
        help="a database on the PostgreSQL server to use; the bench creates and drops its own "
        f"next to it ($OCPTUNE_BENCH_PG_URL or {PG_URL})",
    )
    ap.add_argument(
        "--startup-timeout", type=_positive(float), default=60.0, help="seconds for /ready (60)"
    )
    ap.add_argument("--seed", type=int, default=0, help="of the synthetic trials (0)")
    ap.add_argument("--json", action="store_true", help="print one JSON object only")
    args = ap.parse_args(argv)
    if args.warmup < 0 or args.writers < 0 or args.write_rate < 0:
        ap.error("`--warmup`, `--writers` and `--write-rate` must be >= 0")
    backends = ("sqlite", "postgresql") if args.backend == "both" else (args.backend,)

    def terminated(signum: int, frame: Any) -> None:
        raise SystemExit(128 + signum)  # unwinds: the server, writers and database go

    signal.signal(signal.SIGTERM, terminated)
    t0 = time.perf_counter()
    results = []
    for backend in backends:
        results.append(run_backend(backend, args))
        if not args.json:
            print(table(results[-1], args), flush=True)
    met = all(row["goal_met"] is not False for r in results for row in r["rows"])
    if args.json:
        out = {"goal_p95_ms": GOAL_MS, "goal_met": met, "backends": results}
        json.dump(out, sys.stdout, indent=2)
        print()
    else:
        print(f"# goal {'met' if met else 'MISSED'}; total {time.perf_counter() - t0:.0f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
