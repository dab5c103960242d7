"""The Optuna RDB storage of ocptune studies: heartbeats, retries, one schema creator."""

from __future__ import annotations

import warnings
from pathlib import Path
from typing import Any

import optuna
import sqlalchemy
import sqlalchemy.exc
from optuna.storages import RDBStorage, RetryHeartbeatStaleTrialCallback
from sqlalchemy.engine import URL

from ocptune.storage._lock import budget_lock
from ocptune.storage._url import first_line, parse_url, redact, sqlite_path
from ocptune.storage.errors import StorageUnavailableError

__all__ = ["has_schema", "make_storage"]

#: tables whose presence means "an Optuna schema exists"
_SCHEMA_TABLES = ("studies", "trials", "version_info")
#: name of the lock around first-time schema creation (optuna#1092)
_SCHEMA_LOCK = "ocptune-schema"


def make_storage(
    url: str | None = None,
    *,
    heartbeat_interval: int = 5,
    grace_period: int = 20,
    max_retry: int | None = 3,
    create_tables: bool = False,
) -> RDBStorage:
    """An Optuna ``RDBStorage`` configured for ocptune's workers.

    Parameters
    ----------
    url : str or None
        SQLAlchemy URL; default :data:`storage.DEFAULT_URL`, ``sqlite:///ocptune.db`` — a
        file ``ocptune.db`` in the *current working directory*. PostgreSQL:
        ``postgresql+psycopg2://user@host:5432/dbname``; MySQL/MariaDB work as Optuna's
        RDBStorage supports them.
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
        (optuna#1092). With False (workers) a missing schema is an error.

    Raises
    ------
    InvalidStorageUrlError
        The URL cannot be parsed, names an unsupported database or a driver that is not
        installed (a ``ValueError``).
    StorageUnavailableError
        The database cannot be reached, or (``create_tables=False``) holds no schema.
    """
    for name, value in (("heartbeat_interval", heartbeat_interval), ("grace_period", grace_period)):
        if isinstance(value, bool) or not isinstance(value, int) or value < 1:
            raise ValueError(f"`{name} >= 1` must hold (an int), but got {name}={value!r}.")
    if grace_period <= heartbeat_interval:
        raise ValueError(
            "`grace_period > heartbeat_interval` must hold (else live trials are taken for "
            f"stale), but got {grace_period=}, {heartbeat_interval=}."
        )
    if max_retry is not None and (not isinstance(max_retry, int) or max_retry < 0):
        raise ValueError(f"`max_retry >= 0` must hold (or None), but got {max_retry=}.")
    parsed = parse_url(url)
    text = parsed.render_as_string(hide_password=False)
    engine_kwargs: dict[str, Any]
    path = sqlite_path(parsed)
    if parsed.get_backend_name() == "sqlite":
        # concurrent writers wait for each other instead of failing with "database is locked"
        engine_kwargs = {"connect_args": {"timeout": 60}}
        if path is not None and not path.exists():
            if not create_tables:
                where = "" if path.is_absolute() else f" in the working directory {Path.cwd()}"
                raise StorageUnavailableError(
                    f"No database file {str(path)!r}{where} (storage {redact(parsed)}); create "
                    "the study first, e.g. with `ocptune tune`."
                )
            try:
                path.parent.mkdir(parents=True, exist_ok=True)
            except OSError as exc:
                raise StorageUnavailableError(
                    f"Cannot create the directory of the database {str(path)!r}: {exc}"
                ) from exc
    else:
        engine_kwargs = {"pool_pre_ping": True}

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
        if _has_schema(parsed, engine_kwargs):
            return build(create=False)
        if not create_tables:
            raise StorageUnavailableError(
                f"The storage {redact(parsed)} holds no Optuna schema; create the study first, "
                "e.g. with `ocptune tune`."
            )
        with budget_lock(text, _SCHEMA_LOCK):
            return build(create=True)  # re-checks under the lock: create_all skips tables
    except sqlalchemy.exc.DBAPIError as exc:
        raise StorageUnavailableError(
            f"Cannot use the storage {redact(parsed)}: {first_line(exc)}"
        ) from exc
    except optuna.exceptions.StorageInternalError as exc:
        raise StorageUnavailableError(f"Cannot use the storage {redact(parsed)}: {exc}") from exc
    except RuntimeError as exc:  # schema of another Optuna version; the message says what to do
        raise StorageUnavailableError(str(exc)) from exc


def has_schema(url: str | None = None) -> bool:
    """Whether the storage holds an Optuna schema (False for a missing SQLite file).

    Creates nothing. Raises :class:`~storage.errors.StorageUnavailableError` if the
    database cannot be reached.
    """
    parsed = parse_url(url)
    path = sqlite_path(parsed)
    if path is not None and not path.exists():
        return False
    try:
        return _has_schema(parsed, {})
    except sqlalchemy.exc.DBAPIError as exc:
        raise StorageUnavailableError(
            f"Cannot use the storage {redact(parsed)}: {first_line(exc)}"
        ) from exc


def _has_schema(url: URL, engine_kwargs: dict[str, Any]) -> bool:
    engine = sqlalchemy.create_engine(url, **engine_kwargs)
    try:
        with engine.connect() as conn:
            inspector = sqlalchemy.inspect(conn)
            return all(inspector.has_table(t) for t in _SCHEMA_TABLES)
    finally:
        engine.dispose()
