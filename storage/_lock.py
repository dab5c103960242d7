"""A lock shared by every process and machine that uses one storage.

Workers take it around "count the study's trials and create one", which makes the trial
budget exact. It is the database's own lock where the database has one, so it needs no
extra service and dies with its holder:

* PostgreSQL: a session-level advisory lock (``pg_try_advisory_lock(key)``, polled, then
  ``pg_advisory_unlock(key)``) with a 64-bit key hashed from the lock's name, held on a
  connection of its own (not one of the storage's, whose sessions commit and roll back
  underneath). Advisory locks are per database; a holder that dies closes its connection
  and the server releases the lock.
* MySQL/MariaDB: ``GET_LOCK(name)``, likewise per connection.
* SQLite: ``fcntl.flock`` on ``<database file>.lock`` (one lock per database file, for all
  names; the kernel releases it when the holder dies). Local file systems only, as SQLite
  itself. (In-memory SQLite is refused by :func:`storage.parse_url`.)

Within one process the lock is re-entrant per thread (nested ``with`` blocks on the same
storage do not deadlock); other threads of the process wait like other processes do.
"""

from __future__ import annotations

import contextlib
import fcntl
import functools
import hashlib
import os
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import Any

import sqlalchemy
from sqlalchemy.engine import URL

from ocptune.storage._url import first_line, parse_url, redact, sqlite_path
from ocptune.storage.errors import LockTimeoutError, StorageUnavailableError

__all__ = ["budget_lock", "lock_key"]

_POLL_S = (0.005, 0.05)  # first and longest pause between attempts


def lock_key(name: str) -> int:
    """The signed 64-bit advisory-lock key of ``name`` (stable across processes)."""
    digest = hashlib.blake2b(f"ocptune:{name}".encode(), digest_size=8).digest()
    return int.from_bytes(digest, "big", signed=True)


@dataclass
class _Entry:
    """Per-process state of one lock: who holds it here, how often, and the OS/DB handle."""

    rlock: threading.RLock = field(default_factory=threading.RLock)
    depth: int = 0
    release: Any = None


_entries: dict[tuple[Any, ...], _Entry] = {}
_entries_guard = threading.Lock()


@contextlib.contextmanager
def budget_lock(url: str | None, name: str = "", *, timeout: float | None = None) -> Iterator[None]:
    """Hold the storage-wide lock ``name`` for the ``with`` block.

    Parameters
    ----------
    url : str or None
        Storage URL (None: :data:`storage.DEFAULT_URL`).
    name : str
        What is locked, e.g. the study name: PostgreSQL and MySQL lock each name on its own;
        SQLite has one lock per database file.
    timeout : float or None
        Seconds to wait at most [s]; None waits as long as it takes.

    Raises
    ------
    LockTimeoutError
        If the lock was not acquired within ``timeout``.
    StorageUnavailableError
        If the database cannot be reached.
    """
    parsed = parse_url(url)
    identity, acquire = _backend(parsed, name)
    deadline = None if timeout is None else time.monotonic() + max(0.0, timeout)
    with _entries_guard:
        entry = _entries.setdefault(identity, _Entry())
    if not entry.rlock.acquire(timeout=-1 if deadline is None else _remaining(deadline)):
        raise _timeout(parsed, name, timeout)
    try:
        if entry.depth == 0:
            entry.release = acquire(deadline)
            if entry.release is None:
                raise _timeout(parsed, name, timeout)
        entry.depth += 1
        try:
            yield
        finally:
            entry.depth -= 1
            if entry.depth == 0:
                release, entry.release = entry.release, None
                release()
    finally:
        entry.rlock.release()


def _remaining(deadline: float) -> float:
    return max(0.0, deadline - time.monotonic())


def _timeout(url: URL, name: str, timeout: float | None) -> LockTimeoutError:
    return LockTimeoutError(
        f"The lock {name!r} on {redact(url)} was not acquired within {timeout} s: another "
        "process holds it."
    )


def _poll(try_once: Any, deadline: float | None) -> Any:
    """Call ``try_once()`` until it returns a release function or the deadline passes."""
    pause = _POLL_S[0]
    while True:
        release = try_once()
        if release is not None:
            return release
        if deadline is not None and time.monotonic() >= deadline:
            return None
        wait = pause if deadline is None else min(pause, _remaining(deadline))
        time.sleep(wait)
        pause = min(2 * pause, _POLL_S[1])


def _backend(url: URL, name: str) -> tuple[tuple[Any, ...], Any]:
    """``(identity, acquire)``: a process-wide identity of the lock and its acquirer."""
    backend = url.get_backend_name()
    if backend == "sqlite":
        path = sqlite_path(url)
        assert path is not None  # parse_url refuses in-memory databases
        lock_path = os.path.abspath(f"{path}.lock")
        return ("file", lock_path), functools.partial(_acquire_file, lock_path)
    text = url.render_as_string(hide_password=False)
    if backend == "postgresql":
        key = lock_key(name)
        return ("pg", text, key), functools.partial(_acquire_pg, text, key)
    lock_name = f"ocptune:{hashlib.sha1(name.encode()).hexdigest()}"  # GET_LOCK: <= 64 chars
    return ("mysql", text, lock_name), functools.partial(_acquire_mysql, text, lock_name)


def _noop() -> None:
    pass


def _acquire_file(path: str, deadline: float | None) -> Any:
    try:
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o666)
    except OSError as exc:
        raise StorageUnavailableError(f"Cannot open the lock file {path!r}: {exc}") from exc

    def try_once() -> Any:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            return None

        def release() -> None:
            try:
                fcntl.flock(fd, fcntl.LOCK_UN)
            finally:
                os.close(fd)

        return release

    try:
        release = _poll(try_once, deadline)
    except BaseException:
        os.close(fd)
        raise
    if release is None:
        os.close(fd)
    return release


@functools.lru_cache(maxsize=16)
def _engine(url: str) -> sqlalchemy.Engine:
    # AUTOCOMMIT: the lock is held between statements, not inside an open transaction
    return sqlalchemy.create_engine(
        url, pool_pre_ping=True, pool_size=2, max_overflow=8, isolation_level="AUTOCOMMIT"
    )


def _connect(url: str) -> sqlalchemy.Connection:
    try:
        return _engine(url).connect()
    except sqlalchemy.exc.DBAPIError as exc:
        raise StorageUnavailableError(
            f"Cannot connect to {redact(url)} for the budget lock: {first_line(exc, url)}"
        ) from exc


def _acquire_pg(url: str, key: int, deadline: float | None) -> Any:
    conn = _connect(url)

    def try_once() -> Any:
        query = sqlalchemy.text("SELECT pg_try_advisory_lock(:k)")
        try:
            ok = conn.execute(query, {"k": key}).scalar()
        except sqlalchemy.exc.DBAPIError as exc:
            raise StorageUnavailableError(
                f"The budget lock on {redact(url)} failed: {first_line(exc, url)}"
            ) from exc
        return _noop if ok else None

    # polled rather than a blocking pg_advisory_lock(): a waiting worker stays interruptible
    try:
        got = _poll(try_once, deadline) is not None
    except BaseException:
        conn.invalidate()  # a half-done lock request: never hand this connection out again
        conn.close()
        raise
    if not got:
        conn.close()
        return None

    def release() -> None:
        try:
            conn.execute(sqlalchemy.text("SELECT pg_advisory_unlock(:k)"), {"k": key})
        except sqlalchemy.exc.DBAPIError:
            conn.invalidate()  # the server closed the session, and with it the lock
        finally:
            conn.close()

    return release


def _acquire_mysql(url: str, name: str, deadline: float | None) -> Any:
    conn = _connect(url)
    try:
        wait = -1 if deadline is None else _remaining(deadline)
        ok = conn.execute(
            sqlalchemy.text("SELECT GET_LOCK(:n, :t)"), {"n": name, "t": wait}
        ).scalar()
    except BaseException:
        conn.invalidate()
        conn.close()
        raise
    if ok != 1:
        conn.close()
        return None

    def release() -> None:
        try:
            conn.execute(sqlalchemy.text("SELECT RELEASE_LOCK(:n)"), {"n": name})
        except sqlalchemy.exc.DBAPIError:
            conn.invalidate()
        finally:
            conn.close()

    return release
