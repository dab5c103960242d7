"""Exceptions of the ``storage`` package.

Bad input (the URL, or the database it names, is not usable as given: retrying does not
help) also subclasses ``ValueError``; the environment failing (a server down or refusing,
a file system error) subclasses ``ConnectionError``.
"""

from __future__ import annotations

__all__ = [
    "InvalidStorageOptionError",
    "InvalidStorageUrlError",
    "LockTimeoutError",
    "NotAStudyDatabaseError",
    "StorageError",
    "StorageUnavailableError",
]


class StorageError(Exception):
    """Root of every error raised by ``storage``."""


class InvalidStorageUrlError(StorageError, ValueError):
    """A storage URL cannot be parsed, names an unsupported database or a missing driver."""


class InvalidStorageOptionError(StorageError, ValueError):
    """An option of :func:`storage.make_storage` is out of range (heartbeats, retries)."""


class NotAStudyDatabaseError(StorageError, ValueError):
    """The URL names a database that is not an ocptune study database where one is needed.

    A missing SQLite file, a database without an Optuna schema (empty, or holding another
    application's tables), or a file that is not a SQLite database or is damaged.
    """


class StorageUnavailableError(StorageError, ConnectionError):
    """The database cannot be reached, refuses the connection, or fails underneath."""


class LockTimeoutError(StorageError, TimeoutError):
    """:func:`storage.budget_lock` was not acquired within its timeout."""
