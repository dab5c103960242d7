"""Riding out a storage outage: retry a storage call with back-off for a bounded window.

A worker that loses its database (server restart, network cut) must not lose the trial it
has evaluated, nor exit: each of its storage calls goes through :meth:`StorageRetry.call`,
which retries *transient* failures (the connection was refused, closed or reset) with
exponential back-off — 0.5 s, 1 s, 2 s, ... at most 5 s apart, each pause ±20 % at random
so that workers that lost the same server do not reconnect in lockstep — until the call
passes or ``window`` seconds have gone by since its first failure. Then it raises
:class:`~storage.errors.StorageUnavailableError` saying how long it tried and the last
error. Other errors (a constraint violated, a trial finished by another process) are not
retried: they are answers, not outages.

The object remembers when a call last failed and when the storage answered again after a
failure (:meth:`StorageRetry.quiet_for` counts from the later): after an outage, heartbeats
of *other* workers are late only because of it — and they reconnect on their own back-off,
up to ``max_pause`` after this one — so the worker must not take their trials for stale
until they had time to beat again.
"""

from __future__ import annotations

import logging
import random
import threading
import time
from collections.abc import Callable
from typing import Any, TypeVar

import optuna
import sqlalchemy.exc

from ocptune.storage._url import redact, resolve_url
from ocptune.storage.errors import InvalidStorageOptionError, StorageUnavailableError

__all__ = ["DEFAULT_RETRY_WINDOW", "StorageRetry", "is_transient"]

logger = logging.getLogger(__name__)

#: seconds a worker keeps retrying a storage call before it gives up [s]
DEFAULT_RETRY_WINDOW = 600.0

_T = TypeVar("_T")


def is_transient(exc: BaseException) -> bool:
    """Whether ``exc`` (or an error it was raised from) means "the database is out of reach".

    True for SQLAlchemy's ``OperationalError``/``InterfaceError`` (refused, closed or reset
    connections; a server shutting down) and DBAPI errors that invalidated their connection,
    also when wrapped by Optuna's ``StorageInternalError`` or by
    :class:`~storage.errors.StorageUnavailableError` (the budget lock's connect).
    """
    seen: set[int] = set()
    current: BaseException | None = exc
    while current is not None and id(current) not in seen:
        seen.add(id(current))
        if isinstance(current, sqlalchemy.exc.OperationalError | sqlalchemy.exc.InterfaceError):
            return True
        if isinstance(current, sqlalchemy.exc.DBAPIError) and current.connection_invalidated:
            return True
        if not isinstance(
            current,
            optuna.exceptions.StorageInternalError
            | StorageUnavailableError
            | sqlalchemy.exc.SQLAlchemyError,
        ):
            return False
        current = current.__cause__ or current.__context__
    return False


def _describe(exc: BaseException) -> str:
    """The first line of the driver's message, found along the chain of causes."""
    current: BaseException | None = exc
    while current is not None:
        if isinstance(current, sqlalchemy.exc.DBAPIError) and current.orig is not None:
            exc = current.orig
            break
        current = current.__cause__
    lines = str(exc).strip().splitlines()
    return lines[0] if lines else type(exc).__name__


class StorageRetry:
    """Retries storage calls of one process across an outage of at most ``window`` seconds.

    Parameters
    ----------
    url : str or None
        The storage, for messages only (shown without its password).
    window : float
        Seconds a call is retried after its first failure before
        :class:`~storage.errors.StorageUnavailableError` is raised [s]; 0 does not retry.
    stop : threading.Event or None
        When set, a call that is waiting for the next attempt gives up at once and raises
        its last error (an interrupted worker does not wait out an outage).
    first_pause, max_pause : float
        The back-off: first pause and longest pause between attempts [s].

    Thread-safe: the heartbeat thread and the main thread of a worker share one.
    """

    def __init__(
        self,
        url: str | None,
        window: float = DEFAULT_RETRY_WINDOW,
        *,
        stop: threading.Event | None = None,
        first_pause: float = 0.5,
        max_pause: float = 5.0,
    ) -> None:
        if not (window >= 0):
            raise InvalidStorageOptionError(f"`window >= 0` must hold, but got {window=}.")
        self.url = resolve_url(url)
        self.window = float(window)
        self.stop = stop or threading.Event()
        self.first_pause = first_pause
        self.max_pause = max_pause
        self._last_failure: float | None = None
        self._recovered: float | None = None
        self._guard = threading.Lock()

    def note_failure(self) -> None:
        """Record that a storage call failed now (also for calls made without :meth:`call`)."""
        with self._guard:
            self._last_failure = time.monotonic()

    def note_recovery(self) -> None:
        """Record that a storage call passed again after failures (the outage ended)."""
        with self._guard:
            self._recovered = time.monotonic()

    def quiet_for(self) -> float:
        """Seconds since a storage call of this process last failed or, later, the storage
        answered again after failing (inf: it never failed)."""
        with self._guard:
            marks = [m for m in (self._last_failure, self._recovered) if m is not None]
        return float("inf") if not marks else time.monotonic() - max(marks)

    def call(self, fn: Callable[..., _T], *args: Any, what: str = "", **kwargs: Any) -> _T:
        """``fn(*args, **kwargs)``, retried on transient failures for at most ``window`` s.

        ``what`` names the operation in log messages (e.g. ``"tell trial 3"``). Raises
        :class:`~storage.errors.StorageUnavailableError` once the window has passed, the
        last transient error if :attr:`stop` is set while waiting, and any other error at
        once.
        """
        first: float | None = None
        pause = self.first_pause
        attempt = 0
        while True:
            try:
                result = fn(*args, **kwargs)
            except Exception as exc:
                if not is_transient(exc):
                    raise
                self.note_failure()
                now = time.monotonic()
                if first is None:
                    first = now
                    logger.warning(
                        "storage %s unreachable (%s: %s); retrying %s for up to %.0f s",
                        redact(self.url),
                        type(exc).__name__,
                        _describe(exc),
                        what or getattr(fn, "__name__", "the call"),
                        self.window,
                    )
                if now - first >= self.window:
                    raise StorageUnavailableError(
                        f"The storage {redact(self.url)} could not be reached for "
                        f"{now - first:.0f} s (the retry window is {self.window:.0f} s) while "
                        f"trying to {what or 'use it'}: {_describe(exc)}"
                    ) from exc
                wait = min(pause * random.uniform(0.8, 1.2), self.window - (now - first))
                if self.stop.wait(max(wait, 0.0)):
                    raise
                pause = min(2 * pause, self.max_pause)
                attempt += 1
                continue
            if first is not None:
                self.note_recovery()
                logger.warning(
                    "storage %s reachable again after %.1f s (%d retries of %s)",
                    redact(self.url),
                    time.monotonic() - first,
                    attempt,
                    what or getattr(fn, "__name__", "the call"),
                )
            return result
