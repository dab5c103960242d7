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
import socket
import threading
import time
import uuid
from collections.abc import Iterator
from pathlib import Path

import optuna
import pytest
from optuna.trial import TrialState
from sqlalchemy.engine import make_url

from ocptune.storage import ORPHAN_REASON, make_storage
from ocptune.tuner.space import SearchSpace
from ocptune.tuner.spec import StudySpec
from ocptune.tuner.study import create_study
from ocptune.tuner.worker import run_worker
from tests._procs import left_in_group, started

pytestmark = [
    pytest.mark.hang,
    pytest.mark.filterwarnings("ignore::optuna.exceptions.ExperimentalWarning"),
    pytest.mark.filterwarnings("ignore:Heartbeat of storage:UserWarning"),
]

N_TRIALS = 14
CUT_S = 15.0
DONE = (TrialState.COMPLETE, TrialState.PRUNED)


class CutProxy:
    """A threaded TCP proxy from a free loopback port to ``target``; :meth:`cut` drops it.

    Cut: the listening socket is closed (new connections are refused) and every open
    connection is shut down on both sides; :meth:`restore` listens on the same port again.
    """

    def __init__(self, target: tuple[str, int]) -> None:
        self.target = target
        self._lock = threading.Lock()
        self._conns: set[socket.socket] = set()
        self._closed = threading.Event()
        self._listener: socket.socket | None = None
        self.port = 0
        self._listen()

    def _listen(self) -> None:
        sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        sock.bind(("127.0.0.1", self.port))
        sock.listen(64)
        self.port = sock.getsockname()[1]
        self._listener = sock
        threading.Thread(target=self._accept, args=(sock,), daemon=True).start()

    def _accept(self, listener: socket.socket) -> None:
        while True:
            try:
                client, _ = listener.accept()
            except OSError:  # closed by cut() or close()
                return
            if self._listener is not listener:  # accepted as the cut began
                client.close()
                return
            try:
                upstream = socket.create_connection(self.target, timeout=5)
            except OSError:
                client.close()
                continue
            upstream.settimeout(None)
            with self._lock:
                self._conns |= {client, upstream}
            for a, b in ((client, upstream), (upstream, client)):
                threading.Thread(target=self._pump, args=(a, b), daemon=True).start()

    def _pump(self, src: socket.socket, dst: socket.socket) -> None:
        try:
            while data := src.recv(65536):
                dst.sendall(data)
        except OSError:
            pass
        for s in (src, dst):
            with contextlib.suppress(OSError):
                s.shutdown(socket.SHUT_RDWR)

    def cut(self) -> None:
        with self._lock:
            if self._listener is not None:
                # shutdown wakes the thread blocked in accept(); close alone would not, and
                # the port would go on accepting
                with contextlib.suppress(OSError):
                    self._listener.shutdown(socket.SHUT_RDWR)
                self._listener.close()
                self._listener = None
            conns, self._conns = self._conns, set()
        for s in conns:
            with contextlib.suppress(OSError):
                s.shutdown(socket.SHUT_RDWR)
            s.close()

    def restore(self) -> None:
        with self._lock:
            if self._listener is None:
                self._listen()

    def close(self) -> None:
        self.cut()


@pytest.fixture
def proxied(pg_url: str) -> Iterator[tuple[str, CutProxy]]:
    url = make_url(pg_url)
    proxy = CutProxy((url.host or "127.0.0.1", url.port or 5432))
    try:
        yield url.set(port=proxy.port).render_as_string(hide_password=False), proxy
    finally:
        proxy.close()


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
