"""ocptune.storage — the study database and the trials' files (see ARCHITECTURE.md).

* :func:`make_storage` — an Optuna ``RDBStorage`` (SQLite file by default, PostgreSQL for
  workers on several machines) with heartbeats and retries of trials whose worker died;
  it opens existing study databases and creates nothing unless told ``create_tables``.
* :func:`budget_lock` — a lock across processes and machines, taken around "count the
  trials and create one" so that a study's trial budget is exact.
* :func:`artifact_store` — where each trial's closed-loop trajectories (``.npz``) go.
* :func:`redact` — a storage URL for messages: no message, log record or output of ocptune
  shows a URL's password.

Every exception raised here derives from :class:`StorageError`; bad input (the URL, an
option, a database that is not a study database) also from ``ValueError``.
"""

from ocptune.storage._artifacts import (
    DEFAULT_ARTIFACT_DIR,
    artifact_store,
    check_artifact_dir,
    default_artifact_dir,
)
from ocptune.storage._lock import budget_lock, lock_key
from ocptune.storage._rdb import has_schema, make_storage
from ocptune.storage._url import DEFAULT_URL, SUPPORTED_BACKENDS, parse_url, redact, resolve_url
from ocptune.storage.errors import (
    InvalidStorageOptionError,
    InvalidStorageUrlError,
    LockTimeoutError,
    NotAStudyDatabaseError,
    StorageError,
    StorageUnavailableError,
)

__all__ = [
    "DEFAULT_ARTIFACT_DIR",
    "DEFAULT_URL",
    "SUPPORTED_BACKENDS",
    "InvalidStorageOptionError",
    "InvalidStorageUrlError",
    "LockTimeoutError",
    "NotAStudyDatabaseError",
    "StorageError",
    "StorageUnavailableError",
    "artifact_store",
    "budget_lock",
    "check_artifact_dir",
    "default_artifact_dir",
    "has_schema",
    "lock_key",
    "make_storage",
    "parse_url",
    "redact",
    "resolve_url",
]
