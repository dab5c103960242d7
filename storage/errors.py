"""Exceptions of the ``storage`` package."""

from __future__ import annotations

__all__ = [
    "InvalidStorageUrlError",
    "LockTimeoutError",
    "StorageError",
    "StorageUnavailableError",
]


class StorageError(Exception):
    """Root of every error raised by ``storage``."""


class InvalidStorageUrlError(StorageError, ValueError):
    """A storage URL cannot be parsed, names an unsupported database or a missing driver."""


class StorageUnavailableError(StorageError, ConnectionError):
    """The database cannot be reached, or holds no study schema where one is required."""


class LockTimeoutError(StorageError, TimeoutError):
    """:func:`storage.budget_lock` was not acquired within its timeout."""
