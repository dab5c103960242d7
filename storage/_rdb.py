"""The Optuna RDB storage of ocptune studies: heartbeats, retries, one schema creator.

Only the process that creates a study creates the schema (``create_tables=True``), and only
in a database that holds no other tables, unless told ``force``: ``ocptune tune`` pointed at
an application's own database would otherwise add Optuna's twelve tables to it. Everything
else (workers, ``report``, ``validate``) opens an existing study database and creates
nothing: a database without Optuna's schema is refused before Optuna sees it (Optuna's
``RDBStorage`` writes its version row and an ``alembic_version`` table into any database it
opens).
"""

from __future__ import annotations

import sqlite3
import warnings
from pathlib import Path
from typing import Any

import optuna
import sqlalchemy
import sqlalchemy.exc
from optuna.storages import RDBStorage, RetryHeartbeatStaleTrialCallback
from optuna.storages._rdb import models as _optuna_models
from sqlalchemy.engine import URL

from ocptune.storage._lock import budget_lock
from ocptune.storage._url import first_line, parse_url, redact, resolve_url, sqlite_path
from ocptune.storage.errors import (
    InvalidStorageOptionError,
    NotAStudyDatabaseError,
    StorageError,
    StorageUnavailableError,
)

__all__ = ["has_schema", "make_storage"]

#: tables whose presence means "an Optuna schema exists" (``alembic_version`` too: Optuna
#: would create it in a database that lacks it)
_SCHEMA_TABLES = ("studies", "trials", "version_info", "alembic_version")
#: every table an Optuna schema consists of: others are a foreign application's
_OPTUNA_TABLES = frozenset(_optuna_models.BaseModel.metadata.tables) | {"alembic_version"}
#: name of the lock around first-time schema creation (optuna#1092)
_SCHEMA_LOCK = "ocptune-schema"
#: SQLite's primary result codes of a file that is no database, or a damaged one
_SQLITE_NOTADB_OR_CORRUPT = (26, 11)


#: seconds between a running trial's heartbeats, and the age of the last one after which
#: the trial is taken for a dead worker's (``make_storage``'s defaults)
DEFAULT_HEARTBEAT_INTERVAL = 5
DEFAULT_GRACE_PERIOD = 20


def make_storage(
    url: str | None = None,
    *,
    heartbeat_interval: int = DEFAULT_HEARTBEAT_INTERVAL,
    grace_period: int = DEFAULT_GRACE_PERIOD,
    max_retry: int | None = 3,
    create_tables: bool = False,
    force: bool = False,
    pool_size: int | None = None,
) -> RDBStorage:
    """An Optuna ``RDBStorage`` configured for ocptune's workers.

    Parameters
    ----------
    url : str or None
        SQLAlchemy URL; default :data:`storage.DEFAULT_URL`, ``sqlite:///ocptune.db`` — a
        file ``ocptune.db`` in the *current working directory*. PostgreSQL:
        ``postgresql://user@host:5432/dbname`` (psycopg 3, or psycopg2 where only it is
        installed; ``postgresql+psycopg://`` and ``postgresql+psycopg2://`` name one);
        MySQL/MariaDB work as Optuna's RDBStorage supports them. In-memory SQLite is
        refused: workers in other processes could not see it.
    heartbeat_interval : int
        Seconds between the heartbeats a worker records for its running trial [s].
    grace_period : int
        A running trial whose last heartbeat is older than this is stale [s]: its worker is
        taken for dead, the trial is failed and re-enqueued. Must exceed
        ``heartbeat_interval``; every process of a study should use the same values.
    max_retry : int or None
        How often the parameters of a stale trial are re-enqueued (None: always).
    create_tables : bool
        Create the schema if missing. Only the process that creates the study does this
        (serialised by a storage-wide lock): concurrent first-time creation races
        (optuna#1092). With False (workers, analysis) nothing is created, and a database
        without the schema is an error.
    force : bool
        With ``create_tables``: create the schema also in a database that holds other
        tables (by default refused: it is likely another application's database).
    pool_size : int or None
        Connections the storage keeps open once opened, and as many more it opens while
        that many are in use (None: SQLAlchemy's 5 and 10). A server answering many
        requests at once (``ocptune serve``) keeps as many as it answers: beyond the pool,
        SQLAlchemy opens a connection per request and closes it after (a PostgreSQL
        backend started per request, ``bench/bench_api.py``).

    Raises
    ------
    InvalidStorageUrlError
        The URL cannot be parsed, names an unsupported database, an in-memory SQLite
        database or a driver that is not installed (a ``ValueError``).
    InvalidStorageOptionError
        A heartbeat option is out of range (a ``ValueError``).
    NotAStudyDatabaseError
        No database file, no Optuna schema (``create_tables=False``), other tables and no
        schema (``create_tables`` without ``force``), or a file that is not a SQLite
        database or is damaged (a ``ValueError``).
    StorageUnavailableError
        The database cannot be reached or refuses the connection.
    """
    for name, value in (("heartbeat_interval", heartbeat_interval), ("grace_period", grace_period)):
        if isinstance(value, bool) or not isinstance(value, int) or value < 1:
            raise InvalidStorageOptionError(
                f"`{name} >= 1` must hold (an int), but got {name}={value!r}."
            )
    if pool_size is not None and (
        isinstance(pool_size, bool) or not isinstance(pool_size, int) or pool_size < 1
    ):
        raise InvalidStorageOptionError(
            f"`pool_size >= 1` must hold (an int, or None), but got {pool_size=}."
        )
    if grace_period <= heartbeat_interval:
        raise InvalidStorageOptionError(
            "`grace_period > heartbeat_interval` must hold (else live trials are taken for "
            f"stale), but got {grace_period=}, {heartbeat_interval=}."
        )
    if max_retry is not None and (
        isinstance(max_retry, bool) or not isinstance(max_retry, int) or max_retry < 0
    ):
        raise InvalidStorageOptionError(
            f"`max_retry >= 0` must hold (or None), but got {max_retry=}."
        )
    parsed = parse_url(url)
    text = parsed.render_as_string(hide_password=False)
    shown = redact(resolve_url(url))  # as the user wrote it (parse_url may add the driver)
    engine_kwargs: dict[str, Any]
    if parsed.get_backend_name() == "sqlite":
        # concurrent writers wait for each other instead of failing with "database is locked"
        engine_kwargs = {"connect_args": {"timeout": 60}}
        _check_sqlite_file(parsed, shown, create=create_tables)
    else:
        engine_kwargs = {"pool_pre_ping": True}
    if pool_size is not None:
        engine_kwargs.update(pool_size=pool_size, max_overflow=pool_size)

    def build(create: bool) -> RDBStorage:
        with warnings.catch_warnings():
            # heartbeats and the retry callback are "experimental" in Optuna: we rely on them
            warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)
            return RDBStorage(
                text,
                engine_kwargs=engine_kwargs,
                heartbeat_interval=heartbeat_interval,
                grace_period=grace_period,
                heartbeat_stale_trial_callback=RetryHeartbeatStaleTrialCallback(
                    max_retry=max_retry
                ),
                skip_table_creation=not create,
            )

    try:
        tables = _tables(parsed, engine_kwargs, shown)
        if _is_schema(tables):
            return _wal(build(create=False), parsed)
        if not create_tables:
            raise NotAStudyDatabaseError(
                f"The storage {shown} holds no Optuna schema"
                + _found(tables)
                + "; it is not an ocptune study database. Name the database of the study, "
                "or create the study first, e.g. with `ocptune tune`."
            )
        foreign = sorted(set(tables) - _OPTUNA_TABLES)
        if foreign and not force:
            raise NotAStudyDatabaseError(
                f"The storage {shown} holds no Optuna schema but other tables"
                + _found(tables)
                + ": it looks like another application's database, and ocptune would add "
                "Optuna's tables to it. Name another database (an empty one, or a new SQLite "
                "file), or pass force=True (`ocptune tune --force`) to add them anyway."
            )
        with budget_lock(text, _SCHEMA_LOCK):
            # re-checks under the lock: create_all skips tables
            return _wal(build(create=True), parsed)
    except StorageError:
        raise
    except sqlalchemy.exc.DBAPIError as exc:
        raise _database_error(exc, parsed, shown) from exc
    except optuna.exceptions.StorageInternalError as exc:
        cause = exc.__cause__
        raise _database_error(cause if cause is not None else exc, parsed, shown) from exc
    except RuntimeError as exc:  # schema of another Optuna version; the message says what to do
        raise StorageUnavailableError(f"The storage {shown}: {exc}") from exc


def _wal(storage: RDBStorage, parsed: URL) -> RDBStorage:
    """SQLite in write-ahead-log mode: readers (the API, the dashboard, a status poll) no
    longer block the workers' writes. Persistent in the file, so every process of the study
    then uses it. Measured with ``bench/bench_api.py`` (8 readers of a 1,000-trial study, 2
    writers at 4 trials/s): with the rollback journal the writers managed 0.6 trials/s and
    one trial's storage calls took up to 13-21 s (beyond the 20 s grace period a live
    trial is taken for stale); in WAL mode 3.9/s, at most 0.6 s. WAL needs a local file
    system (not NFS), as SQLite's locking does anyway."""
    if parsed.get_backend_name() == "sqlite":
        with storage.engine.connect() as conn:
            conn.exec_driver_sql("PRAGMA journal_mode=WAL")
    return storage


def has_schema(url: str | None = None) -> bool:
    """Whether the storage holds an Optuna schema (False for a missing SQLite file).

    Creates nothing. Raises :class:`~storage.errors.StorageUnavailableError` if the
    database cannot be reached, :class:`~storage.errors.NotAStudyDatabaseError` for a
    file that is not a SQLite database.
    """
    parsed = parse_url(url)
    shown = redact(resolve_url(url))
    path = sqlite_path(parsed)
    if path is not None and not path.exists():
        return False
    if path is not None:
        _check_sqlite_file(parsed, shown, create=False)
    try:
        return _is_schema(_tables(parsed, {}, shown))
    except sqlalchemy.exc.DBAPIError as exc:
        raise _database_error(exc, parsed, shown) from exc


def _check_sqlite_file(url: URL, shown: str, *, create: bool) -> None:
    """A SQLite database file that exists (or, with ``create``, whose directory does)."""
    path = sqlite_path(url)
    assert path is not None  # parse_url refuses in-memory databases
    if path.is_dir():
        raise NotAStudyDatabaseError(
            f"The storage {shown} names {str(path)!r}, a directory, not a database file."
        )
    if path.exists():
        return
    if not create:
        where = "" if path.is_absolute() else f" in the working directory {Path.cwd()}"
        raise NotAStudyDatabaseError(
            f"No database file {str(path)!r}{where} (storage {shown}); create the "
            "study first, e.g. with `ocptune tune`."
        )
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise StorageUnavailableError(
            f"Cannot create the directory of the database {str(path)!r}: {exc}"
        ) from exc


def _tables(url: URL, engine_kwargs: dict[str, Any], shown: str) -> list[str]:
    """The tables of the database's default schema (``public`` on PostgreSQL).

    A SQLite file is checked first (``PRAGMA quick_check``): damage inside a data page is
    otherwise found only when Optuna reads that page, as an Optuna error with a traceback.
    Measured on a 6.6 MB study (1257 trials, 30 attributes each): 12-38 ms.
    """
    engine = sqlalchemy.create_engine(url, **engine_kwargs)
    try:
        with engine.connect() as conn:
            if url.get_backend_name() == "sqlite":
                problems = [str(r[0]) for r in conn.exec_driver_sql("PRAGMA quick_check")]
                if problems != ["ok"]:
                    raise NotAStudyDatabaseError(
                        f"The file {str(sqlite_path(url))!r} (storage {shown}) is a damaged "
                        f"SQLite database: {problems[0]}"
                        + (f" (and {len(problems) - 1} more problems)." if problems[1:] else ".")
                    )
            return list(sqlalchemy.inspect(conn).get_table_names())
    finally:
        engine.dispose()


def _is_schema(tables: list[str]) -> bool:
    return all(t in tables for t in _SCHEMA_TABLES)


def _found(tables: list[str]) -> str:
    if not tables:
        return " (it holds no tables)"
    shown = sorted(tables)[:8]
    more = f" and {len(tables) - len(shown)} more" if len(tables) > len(shown) else ""
    return f" (it holds the tables {', '.join(shown)}{more})"


def _database_error(exc: BaseException, url: URL, shown: str) -> StorageError:
    """The error of a failed database operation: a damaged SQLite file or an unusable server."""
    orig = getattr(exc, "orig", exc)
    code = getattr(orig, "sqlite_errorcode", None)
    if (
        isinstance(orig, sqlite3.DatabaseError)
        and code is not None
        and code & 0xFF in (_SQLITE_NOTADB_OR_CORRUPT)
    ):
        return NotAStudyDatabaseError(
            f"The file {str(sqlite_path(url))!r} (storage {shown}) is not a SQLite "
            f"database, or is damaged: {first_line(exc, url)}."
        )
    return StorageUnavailableError(f"Cannot use the storage {shown}: {first_line(exc, url)}")
