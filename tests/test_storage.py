"""``storage``: RDB storages on SQLite and PostgreSQL, URL errors, the cross-process lock.

The PostgreSQL tests use ``$OCPTUNE_TEST_PG_URL`` (default: the local trust-auth server,
database ``test``, as ``postgresql://``); its absence fails them.
"""

from __future__ import annotations

import importlib.util
import multiprocessing
import os
import signal
import sys
import threading
import time
import uuid
from datetime import UTC
from pathlib import Path

import optuna
import pytest
import sqlalchemy
import sqlalchemy.exc
from optuna.artifacts import FileSystemArtifactStore
from optuna.storages import RDBStorage, RetryHeartbeatStaleTrialCallback
from optuna.trial import TrialState

from ocptune.storage import (
    DEFAULT_URL,
    InvalidStorageOptionError,
    InvalidStorageUrlError,
    LockTimeoutError,
    NotAStudyDatabaseError,
    StorageError,
    StorageUnavailableError,
    artifact_store,
    budget_lock,
    default_artifact_dir,
    has_schema,
    lock_key,
    make_storage,
    redact,
)
from ocptune.storage._url import first_line
from tests.conftest import PG_URL

pytestmark = pytest.mark.filterwarnings("ignore:Heartbeat of storage:UserWarning")


@pytest.fixture
def sqlite_url(tmp_path: Path) -> str:
    return f"sqlite:///{tmp_path / 'studies.db'}"


# ---- make_storage ----------------------------------------------------------------------------


def test_sqlite_storage_is_configured_for_workers(tmp_path: Path, sqlite_url: str) -> None:
    path = tmp_path / "studies.db"
    with pytest.raises(NotAStudyDatabaseError, match="create the study first") as info:
        make_storage(sqlite_url)  # a worker never creates a database
    assert isinstance(info.value, ValueError)  # bad input: the URL names no study database
    assert not path.exists()
    assert not has_schema(sqlite_url)

    storage = make_storage(sqlite_url, heartbeat_interval=2, grace_period=7, create_tables=True)
    assert isinstance(storage, RDBStorage) and path.is_file() and has_schema(sqlite_url)
    assert (storage.heartbeat_interval, storage.grace_period) == (2, 7)
    assert storage.engine_kwargs == {"connect_args": {"timeout": 60}}
    callback = storage.get_heartbeat_stale_trial_callback()
    assert isinstance(callback, RetryHeartbeatStaleTrialCallback) and callback._max_retry == 3

    worker = make_storage(sqlite_url, max_retry=1)  # the schema exists now
    study = optuna.create_study(study_name="s", storage=storage)
    study.tell(study.ask(), 1.0)
    assert optuna.load_study(study_name="s", storage=worker).trials[0].value == 1.0


def test_postgresql_storage_is_configured_for_workers(pg_url: str) -> None:
    storage = make_storage(pg_url, heartbeat_interval=1, grace_period=3)
    assert storage.engine_kwargs == {"pool_pre_ping": True}
    assert (storage.heartbeat_interval, storage.grace_period) == (1, 3)
    name = f"test-storage-{uuid.uuid4().hex}"
    study = optuna.create_study(study_name=name, storage=storage)
    try:
        trial = study.ask()
        storage.record_heartbeat(trial._trial_id)  # the worker's heartbeat, by the public API
        study.tell(trial, 2.0)
        assert study.trials[0].value == 2.0
    finally:
        optuna.delete_study(study_name=name, storage=storage)


def test_default_url_is_a_sqlite_file_in_the_working_directory(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.chdir(tmp_path)
    assert DEFAULT_URL == "sqlite:///ocptune.db"
    make_storage(create_tables=True)
    assert (tmp_path / "ocptune.db").is_file()
    assert default_artifact_dir() == Path("ocptune-artifacts")


@pytest.mark.parametrize(
    ("url", "message"),
    [
        ("not a url", "Cannot parse the storage URL"),
        ("nosuchdb://host/db", "'nosuchdb' .* is not supported"),
        ("postgresql+nosuchdriver://u@h/db", "no driver 'postgresql\\+nosuchdriver'"),
        ("mysql+mysqldb://u@localhost/db", "driver of 'mysql\\+mysqldb' is not installed"),
        ("", "non-empty string"),
        ("sqlite://", "in-memory SQLite"),
        ("sqlite:///:memory:", "in-memory SQLite"),
        ("sqlite:///file:studies?mode=memory&uri=true", "in-memory SQLite"),
    ],
)
def test_bad_urls_are_refused_with_a_clear_message(url: str, message: str) -> None:
    if url.startswith("mysql") and importlib.util.find_spec("MySQLdb") is not None:
        pytest.skip("MySQLdb is installed here")
    with pytest.raises(InvalidStorageUrlError, match=message) as info:
        make_storage(url)
    assert isinstance(info.value, ValueError)  # the CLI reports it as bad input


def test_in_memory_sqlite_is_refused_before_anything_is_created(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.chdir(tmp_path)
    for url in ("sqlite://", "sqlite:///:memory:"):
        with pytest.raises(InvalidStorageUrlError, match="only the process that opens it"):
            make_storage(url, create_tables=True)
        with pytest.raises(InvalidStorageUrlError, match="only the process that opens it"):
            with budget_lock(url):
                pass
        with pytest.raises(InvalidStorageUrlError, match="only the process that opens it"):
            has_schema(url)
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize(
    "url",
    [
        "postgresql://postgres@127.0.0.1:1/none",  # a closed port
        "postgresql+psycopg2://postgres@127.0.0.1:1/none",
        # refused: the test server, asked for a database it does not have
        sqlalchemy.make_url(PG_URL)
        .set(drivername="postgresql", database="ocptune_no_such_database")
        .render_as_string(hide_password=False),
    ],
)
def test_unreachable_database_is_an_environment_error(url: str) -> None:
    with pytest.raises(StorageUnavailableError, match="Cannot use the storage") as info:
        make_storage(url)
    assert not isinstance(info.value, ValueError)
    assert len(str(info.value).splitlines()) == 1  # the driver's first line, no SQL, no link


@pytest.mark.parametrize(
    ("options", "message"),
    [
        ({"heartbeat_interval": 0}, "heartbeat_interval >= 1"),
        ({"heartbeat_interval": 5, "grace_period": 5}, "grace_period > heartbeat_interval"),
        ({"max_retry": -1}, "max_retry >= 0"),
        ({"pool_size": 0}, "pool_size >= 1"),
        ({"pool_size": True}, "pool_size >= 1"),
    ],
)
def test_bad_heartbeat_options(sqlite_url: str, options: dict, message: str) -> None:
    with pytest.raises(InvalidStorageOptionError, match=message) as info:
        make_storage(sqlite_url, create_tables=True, **options)
    assert isinstance(info.value, StorageError) and isinstance(info.value, ValueError)


def _backends(storage: RDBStorage, n: int) -> set[int]:
    """The PostgreSQL backends (their pids) of ``n`` connections held at once."""
    barrier = threading.Barrier(n)
    pids: list[int] = []

    def hold() -> None:
        with storage.engine.connect() as conn:
            pids.append(conn.exec_driver_sql("SELECT pg_backend_pid()").scalar_one())
            barrier.wait(timeout=30)

    threads = [threading.Thread(target=hold) for _ in range(n)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    return set(pids)


@pytest.mark.parametrize("pool_size", [None, 12])
def test_a_pool_of_the_requests_at_once_keeps_their_connections(
    pg_url: str, pool_size: int | None
) -> None:
    """Twelve connections at once, twice: with ``pool_size=12`` the second time reuses the
    database sessions of the first; with SQLAlchemy's pool of 5 (and 10 more while in
    use), seven of them were closed and new ones started (a backend per request)."""
    storage = make_storage(pg_url, pool_size=pool_size)
    try:
        first, second = _backends(storage, 12), _backends(storage, 12)
    finally:
        storage.engine.dispose()
    assert len(first) == len(second) == 12
    if pool_size is None:
        assert len(second - first) == 7
    else:
        assert second == first


# ---- PostgreSQL drivers --------------------------------------------------------------------


def _held_elsewhere(key: int) -> bool:
    """Whether another session holds advisory lock ``key`` (asked on a connection of its own)."""
    import psycopg

    dsn = sqlalchemy.make_url(PG_URL).set(drivername="postgresql")
    with psycopg.connect(dsn.render_as_string(hide_password=False)) as conn:
        got = conn.execute("SELECT pg_try_advisory_lock(%s::bigint)", (key,)).fetchone()[0]
        if got:
            conn.execute("SELECT pg_advisory_unlock(%s::bigint)", (key,))
        return not got


@pytest.mark.parametrize(
    ("scheme", "driver"),
    [
        ("postgresql", "psycopg"),
        ("postgresql+psycopg", "psycopg"),
        ("postgresql+psycopg2", "psycopg2"),
    ],
)
def test_each_postgresql_url_form_opens_a_storage_and_takes_the_lock(
    pg_url: str, scheme: str, driver: str
) -> None:
    url = pg_url.replace("postgresql://", f"{scheme}://", 1)
    storage = make_storage(url)
    assert storage.engine.dialect.driver == driver
    assert isinstance(storage.get_all_studies(), list)  # a real query through the driver
    name = f"lock-{uuid.uuid4().hex}"
    with budget_lock(url, name, timeout=5):
        assert _held_elsewhere(lock_key(name))
    assert not _held_elsewhere(lock_key(name))


def test_plain_postgresql_url_takes_the_installed_driver(
    pg_url: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setitem(sys.modules, "psycopg", None)  # psycopg 3 "not installed"
    assert make_storage(pg_url).engine.dialect.driver == "psycopg2"
    monkeypatch.setitem(sys.modules, "psycopg2", None)
    with pytest.raises(InvalidStorageUrlError, match=r"not installed .*psycopg\[binary\]"):
        make_storage(pg_url)


# ---- redaction -----------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("url", "shown"),
    [
        ("postgresql://u:SECRET@h:5432/db", "postgresql://u:***@h:5432/db"),
        ("postgresql://u:SE%40CRET@h/db", "postgresql://u:***@h/db"),
        ("postgresql://u@h/db?password=SECRET&a=1", "postgresql://u@h/db?password=***&a=1"),
        ("postgresql://u:SECRET@h:notaport/db", "postgresql://u:***@h:notaport/db"),
        ("sqlite:////tmp/a b.db", "sqlite:////tmp/a b.db"),
    ],
)
def test_redact_masks_passwords(url: str, shown: str) -> None:
    assert redact(url) == shown


def test_driver_messages_are_scrubbed_of_the_password() -> None:
    # no driver we know echoes the password; should one ever do, first_line masks it
    url = "postgresql://u:SE%40CRET@h/db?sslpassword=OTHERSECRET"
    orig = Exception("auth failed for SE@CRET, SE%40CRET, OTHERSECRET\nsecond line")
    exc = sqlalchemy.exc.OperationalError("SELECT 1", {}, orig)
    assert first_line(exc, url) == "auth failed for ***, ***, ***"


def test_unparsable_url_error_shows_no_password() -> None:
    with pytest.raises(InvalidStorageUrlError, match="Cannot parse") as info:
        make_storage("postgresql://u:SECRET@h:notaport/db")
    assert "SECRET" not in str(info.value) and "u:***@h:notaport" in str(info.value)


# ---- artifact_store ------------------------------------------------------------------------


def test_artifact_store_defaults_next_to_the_sqlite_file(tmp_path: Path, sqlite_url: str) -> None:
    assert default_artifact_dir(sqlite_url) == tmp_path / "ocptune-artifacts"
    assert default_artifact_dir(PG_URL) == Path("ocptune-artifacts")
    store = artifact_store(tmp_path / "a" / "b")
    assert isinstance(store, FileSystemArtifactStore) and (tmp_path / "a" / "b").is_dir()


# ---- budget_lock -----------------------------------------------------------------------------


def _try_lock(url: str, name: str, timeout: float, results: multiprocessing.Queue) -> None:
    try:
        with budget_lock(url, name, timeout=timeout):
            results.put("acquired")
    except LockTimeoutError:
        results.put("timeout")


def _hold_lock(url: str, name: str, held: multiprocessing.Event) -> None:
    with budget_lock(url, name):
        held.set()
        time.sleep(60)


@pytest.fixture(params=["sqlite", "postgresql"])
def lock_url(request: pytest.FixtureRequest, sqlite_url: str) -> str:
    if request.param == "sqlite":
        make_storage(sqlite_url, create_tables=True)
        return sqlite_url
    return request.getfixturevalue("pg_url")


def test_budget_lock_excludes_another_process(lock_url: str) -> None:
    ctx = multiprocessing.get_context("spawn")
    results = ctx.Queue()
    name = f"lock-{uuid.uuid4().hex}"
    with budget_lock(lock_url, name):
        p = ctx.Process(target=_try_lock, args=(lock_url, name, 0.5, results))
        p.start()
        assert results.get(timeout=30) == "timeout"
        p.join(timeout=10)
    p = ctx.Process(target=_try_lock, args=(lock_url, name, 5.0, results))
    p.start()
    assert results.get(timeout=30) == "acquired"
    p.join(timeout=10)


def test_budget_lock_dies_with_its_holder(lock_url: str) -> None:
    ctx = multiprocessing.get_context("spawn")
    held = ctx.Event()
    name = f"lock-{uuid.uuid4().hex}"
    p = ctx.Process(target=_hold_lock, args=(lock_url, name, held))
    p.start()
    try:
        assert held.wait(timeout=30)
        with pytest.raises(LockTimeoutError, match="another process holds it"):
            with budget_lock(lock_url, name, timeout=0.2):
                pass
    finally:
        os.kill(p.pid, signal.SIGKILL)
        p.join(timeout=10)
    with budget_lock(lock_url, name, timeout=5):  # released by the kernel / the server
        pass


def test_budget_lock_is_reentrant_and_excludes_other_threads(lock_url: str) -> None:
    name = f"lock-{uuid.uuid4().hex}"
    outcome: list[str] = []

    def other_thread() -> None:
        try:
            with budget_lock(lock_url, name, timeout=0.2):
                outcome.append("acquired")
        except LockTimeoutError:
            outcome.append("timeout")

    with budget_lock(lock_url, name):
        with budget_lock(lock_url, name, timeout=0.1):  # the same thread: no deadlock
            pass
        t = threading.Thread(target=other_thread)
        t.start()
        t.join()
    assert outcome == ["timeout"]


def test_postgresql_locks_of_different_names_are_independent(pg_url: str) -> None:
    with budget_lock(pg_url, f"a-{uuid.uuid4().hex}"):
        with budget_lock(pg_url, f"b-{uuid.uuid4().hex}", timeout=0.5):
            pass


def test_a_sqlite_reader_does_not_block_a_writer(tmp_path: Path) -> None:
    """An open read transaction (a status page, the dashboard) and a worker's write: in
    WAL mode the write goes through at once; with SQLite's rollback journal it waits for
    the reader and fails after its timeout ("database is locked")."""
    import sqlite3

    url = f"sqlite:///{tmp_path / 'study.db'}"
    storage = make_storage(url, create_tables=True)
    study_id = storage.create_new_study([optuna.study.StudyDirection.MINIMIZE], "s")
    reader = sqlite3.connect(tmp_path / "study.db", timeout=0.5, isolation_level=None)
    reader.execute("BEGIN")
    reader.execute("SELECT COUNT(*) FROM trials").fetchall()  # holds its snapshot
    try:
        writer = sqlite3.connect(tmp_path / "study.db", timeout=0.5)
        with writer:
            writer.execute("UPDATE studies SET study_name = 't' WHERE study_id = ?", (study_id,))
        writer.close()
    finally:
        reader.execute("ROLLBACK")
        reader.close()
    assert storage.get_study_name_from_id(study_id) == "t"


# ---- the status page's queries ---------------------------------------------------------------


@pytest.fixture(params=["sqlite", "postgresql"])
def filled(request: pytest.FixtureRequest, sqlite_url: str) -> tuple[RDBStorage, optuna.Study]:
    """A study of trials of every state and kind of content, on either backend: COMPLETE
    ones with infinite and finite values, intermediate values and system attrs, PRUNED and
    FAIL ones, an enqueued WAITING one (its parameters in a system attr), RUNNING ones with
    categorical and float parameters; ``worker`` attrs of three workers, one trial with a
    ``worker`` that is not a name, one without; heartbeats of known ages (a finished
    trial's too: it keeps its last one; and of a trial without a worker)."""
    url = sqlite_url if request.param == "sqlite" else request.getfixturevalue("pg_url")
    storage = make_storage(url, create_tables=True)
    study = optuna.create_study(
        study_name=f"test-summary-{uuid.uuid4().hex[:8]}",
        storage=storage,
        directions=["minimize", "minimize"],
    )
    request.addfinalizer(lambda: optuna.delete_study(study_name=study.study_name, storage=storage))
    dists = {
        "n": optuna.distributions.CategoricalDistribution([1, 2, "three"]),
        "x": optuna.distributions.FloatDistribution(0.0, 1.0),
    }
    for k, (state, values, worker) in enumerate(
        [
            (TrialState.COMPLETE, [0.5, float("inf")], "host-a:1"),
            (TrialState.COMPLETE, [1.5, -2.0], "host-a:1"),
            (TrialState.PRUNED, None, "host-b:2"),
            (TrialState.FAIL, None, "host-b:2"),
            (TrialState.FAIL, None, 42),  # not a worker's name
            (TrialState.COMPLETE, [0.1, 0.2], None),
        ]
    ):
        study.add_trial(
            optuna.create_trial(
                state=state,
                values=values,
                params={"n": [1, 2, "three"][k % 3], "x": k / 10},
                distributions=dists,
                user_attrs={} if worker is None else {"worker": worker, "k": k},
                system_attrs={"sys": [k]},
                intermediate_values={0: 1.0, 3: float("-inf")} if k == 1 else {},
            )
        )
    for worker in ("host-a:1", "host-c:3", None):  # RUNNING: numbers 6, 7, 8
        trial = study.ask(dists)
        if worker is not None:
            trial.set_user_attr("worker", worker)
    study.enqueue_trial({"n": 2, "x": 0.5})  # WAITING: number 9
    back = (
        "datetime(heartbeat, '-' || :s || ' seconds')"
        if request.param == "sqlite"
        else "heartbeat - make_interval(secs => :s)"
    )
    for number, age_s in {0: 500, 2: 10, 6: 5, 7: 30, 8: 0}.items():
        trial_id = storage.get_trial_id_from_study_id_trial_number(study._study_id, number)
        storage.record_heartbeat(trial_id)
        with storage.engine.begin() as conn:
            conn.execute(
                sqlalchemy.text(
                    f"UPDATE trial_heartbeats SET heartbeat = {back} WHERE trial_id = :t"
                ),
                {"s": age_s, "t": trial_id},
            )
    return storage, study


def test_load_trials_reads_what_optuna_reads(filled: tuple[RDBStorage, optuna.Study]) -> None:
    from ocptune.storage import load_trials

    storage, study = filled
    want = storage.get_all_trials(study._study_id, deepcopy=False)
    assert {t.state for t in want} == set(TrialState) - {TrialState.WAITING} | {TrialState.WAITING}
    ids = [t._trial_id for t in want]
    got = load_trials(storage, study._study_id, [*reversed(ids), 10**8])  # one unknown
    assert [t._trial_id for t in got] == sorted(ids)
    assert [vars(t) for t in got] == [vars(t) for t in sorted(want, key=lambda t: t._trial_id)]
    assert load_trials(storage, study._study_id + 1, ids) == []  # another study's ids
    assert load_trials(storage, study._study_id, []) == []


def test_trial_summary_counts_and_ages_what_the_trials_hold(
    filled: tuple[RDBStorage, optuna.Study],
) -> None:
    from ocptune.storage import trial_summary

    storage, study = filled
    trials = storage.get_all_trials(study._study_id, deepcopy=False)
    s = trial_summary(storage, study._study_id)
    assert s.counts == {"COMPLETE": 3, "PRUNED": 1, "FAIL": 2, "WAITING": 1, "RUNNING": 3}
    starts = [t.datetime_start for t in trials if t.datetime_start is not None]
    completes = [t.datetime_complete for t in trials if t.datetime_complete is not None]
    assert s.first_start == min(starts).replace(tzinfo=UTC)
    assert s.last_start == max(starts).replace(tzinfo=UTC)
    assert s.last_complete == max(completes).replace(tzinfo=UTC)
    assert set(s.workers) == {"host-a:1", "host-b:2", "host-c:3"}
    a, b, c = (s.workers[w] for w in ("host-a:1", "host-b:2", "host-c:3"))
    # the database's clock has whole seconds on SQLite: ages within 2 s of those set
    assert (a.trials, a.running) == (3, (6,)) and a.heartbeat_age == pytest.approx(5, abs=2)
    assert (b.trials, b.running) == (2, ()) and b.heartbeat_age == pytest.approx(10, abs=2)
    assert (c.trials, c.running) == (1, (7,)) and c.heartbeat_age == pytest.approx(30, abs=2)
    assert s.heartbeat_age == pytest.approx(0, abs=2)  # of trial 8, which has no worker
