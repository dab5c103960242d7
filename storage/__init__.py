"""ocptune.storage — the study database and the trials' files (see ARCHITECTURE.md).

* :func:`make_storage` — an Optuna ``RDBStorage`` (SQLite file by default, PostgreSQL for
  workers on several machines) with heartbeats and retries of trials whose worker died;
  it opens existing study databases and creates nothing unless told ``create_tables``.
* :func:`budget_lock` — a lock across processes and machines, taken around "count the
  trials and create one" so that a study's trial budget is exact.
* :func:`artifact_store` — where each trial's closed-loop trajectories (``.npz``) go.
* :func:`redact` — a storage URL for messages: no message, log record or output of ocptune
  shows a URL's password; :func:`redact_text` — the same for any text, parsed or not (an
  unparseable URL, a libpq string, a driver's message).

Every exception raised here derives from :class:`StorageError`; bad input (the URL, an
option, a database that is not a study database) also from ``ValueError``.
* :class:`StorageRetry` — storage calls retried with back-off across an outage;
  :func:`fail_orphaned_trials` — trials whose worker lost them before their first heartbeat.
* :func:`heartbeat_ages`, :func:`trial_counts`, :func:`trial_rows`, :func:`study_snapshot`,
  :func:`complete_trial_ids`, :func:`trial_summary` — what a status page polls, one query
  each (the summary: a few aggregates in one connection); :func:`load_trials` — trials by
  id as Optuna reads them, without its ORM.
"""

from ocptune.storage._artifacts import (
    DEFAULT_ARTIFACT_DIR,
    artifact_store,
    check_artifact_dir,
    default_artifact_dir,
)
from ocptune.storage._lock import budget_lock, lock_key
from ocptune.storage._orphans import ORPHAN_REASON, fail_orphaned_trials
from ocptune.storage._queries import (
    StudySnapshot,
    TrialSummary,
    WorkerTrials,
    complete_trial_ids,
    heartbeat_ages,
    load_trials,
    study_snapshot,
    trial_counts,
    trial_rows,
    trial_summary,
)
from ocptune.storage._rdb import (
    DEFAULT_GRACE_PERIOD,
    DEFAULT_HEARTBEAT_INTERVAL,
    has_schema,
    make_storage,
)
from ocptune.storage._retry import DEFAULT_RETRY_WINDOW, StorageRetry, is_transient
from ocptune.storage._url import (
    DEFAULT_URL,
    SUPPORTED_BACKENDS,
    parse_url,
    redact,
    redact_text,
    resolve_url,
)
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
    "DEFAULT_GRACE_PERIOD",
    "DEFAULT_HEARTBEAT_INTERVAL",
    "DEFAULT_RETRY_WINDOW",
    "DEFAULT_URL",
    "ORPHAN_REASON",
    "SUPPORTED_BACKENDS",
    "InvalidStorageOptionError",
    "InvalidStorageUrlError",
    "LockTimeoutError",
    "NotAStudyDatabaseError",
    "StorageError",
    "StorageRetry",
    "StorageUnavailableError",
    "StudySnapshot",
    "TrialSummary",
    "WorkerTrials",
    "artifact_store",
    "budget_lock",
    "check_artifact_dir",
    "complete_trial_ids",
    "default_artifact_dir",
    "fail_orphaned_trials",
    "has_schema",
    "heartbeat_ages",
    "is_transient",
    "load_trials",
    "lock_key",
    "make_storage",
    "parse_url",
    "redact",
    "redact_text",
    "resolve_url",
    "study_snapshot",
    "trial_counts",
    "trial_rows",
    "trial_summary",
]
