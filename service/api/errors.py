"""Errors as JSON: what was wrong, in words, never a traceback or a storage password.

Every error response is ``{"detail": "..."}`` (422 responses: FastAPI's list of
``{"loc", "msg", "type"}``, also for the study spec's own checks, :func:`spec_error`).

=====================================================  ======
the error                                              status
=====================================================  ======
the spec's own checks, a bad query parameter           422
an invalid problem package (naming file and field)     422
no token, a wrong token                                401
unknown study, trial, scenario of a trial, figure      404
unknown problem package                                404
duplicate name, transition not allowed, study busy     409
request body too large                                 413
a package body that is not application/zip             415
storage down or unusable, lock not had in time         503
anything else (a bug: logged with its traceback)       500
=====================================================  ======
"""

from __future__ import annotations

import logging
import math
import re
from collections.abc import Iterable
from typing import Any

import optuna
import sqlalchemy.exc
from fastapi import FastAPI, Request
from fastapi.encoders import jsonable_encoder
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from pydantic import BaseModel

from ocptune.service.api.models import nesting_depth
from ocptune.storage import (
    InvalidStorageOptionError,
    InvalidStorageUrlError,
    LockTimeoutError,
    NotAStudyDatabaseError,
    StorageUnavailableError,
    is_transient,
)
from ocptune.storage import redact_text as storage_redact_text
from ocptune.tuner.errors import (
    AnalysisError,
    InvalidStudySpecError,
    InvalidTransitionError,
    StudyBusyError,
    UnknownStudyError,
)

__all__ = ["ApiError", "ErrorResponse", "install_handlers", "spec_error"]

logger = logging.getLogger("ocptune.service.api")


class ErrorResponse(BaseModel):
    """The body of every error but 422."""

    detail: str


#: for ``responses=`` of the routes: the errors they document
def responses(*codes: int) -> dict[int | str, dict[str, Any]]:
    words = {
        401: "No token, or a wrong one (writes; reads with `protect_reads`).",
        404: "Unknown study, trial, scenario, figure or problem package.",
        409: "Conflict with the study's state or name.",
        413: "Request body too large.",
        415: "The body is not of the media type the operation takes.",
        503: "The study storage is down or unusable, or its lock was not had in time.",
    }
    return {c: {"model": ErrorResponse, "description": words[c]} for c in codes}


class ApiError(Exception):
    """An error response of status ``status`` saying ``detail``."""

    def __init__(self, status: int, detail: str, *, headers: dict[str, str] | None = None):
        super().__init__(detail)
        self.status = status
        self.detail = detail
        self.headers = headers


def spec_error(message: str, fields: Iterable[str], body: Any = None) -> RequestValidationError:
    """A 422 for a check of the spec (``tuner.StudySpec``, ``SearchSpace``,
    ``create_study``) that failed with ``message``, located at the field it names.

    The spec's messages name the field in backticks (``"`n_trials >= 1` must hold, ..."``)
    or, for an enqueued configuration, as ``enqueue[i]``; ``fields`` are the body's field
    names (``space.<name>`` for the search space's); ``body`` the request body as JSON,
    whose value at the location is the error's ``input``.
    """
    loc = spec_error_location(message, fields)
    value = body
    for key in loc[1:]:
        try:
            value = value[key]
        except (KeyError, IndexError, TypeError):
            value = None
            break
    return RequestValidationError(
        [{"loc": loc, "msg": message, "type": "value_error", "input": value}]
    )


def spec_error_location(message: str, fields: Iterable[str]) -> tuple[str | int, ...]:
    """``("body", field, ...)`` of the first body field ``message`` names (see
    :func:`spec_error`); ``("body",)`` if it names none."""
    known = set(fields)
    enqueued = re.search(r"enqueue\[(\d+)\]", message)
    if enqueued:
        return ("body", "enqueue", int(enqueued.group(1)))
    candidates = [m for quoted in re.findall(r"`([^`]+)`", message) for m in _names(quoted)]
    candidates += _names(message)
    for name in candidates:
        if f"space.{name}" in known:
            return ("body", "space", name)
        if name in known:
            return ("body", name)
    return ("body",)


def _names(text: str) -> list[str]:
    return re.findall(r"[A-Za-z_][A-Za-z0-9_]*", text)


def safe_message(exc: BaseException) -> str:
    """The first line of ``exc``'s message with any URL's password masked."""
    text = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
    return redact_text(text)


def redact_text(text: str) -> str:
    """``text`` with whatever may be a secret masked (storage messages are redacted at
    their source; a driver's may not be): :func:`storage.redact_text`."""
    return storage_redact_text(text)


def _shallow_input(error: dict[str, Any]) -> dict[str, Any]:
    """A validation error whose echoed ``input`` nests too deep to encode (the 422 of a
    900-deep ``scenario_options`` was a RecursionError, 500) says so instead."""
    if "input" in error and nesting_depth(error["input"], limit=16) > 16:
        return {**error, "input": "(not shown: nested more than 16 levels deep)"}
    return error


def _json_safe(value: Any) -> Any:
    if isinstance(value, float) and not math.isfinite(value):
        return str(value)
    if isinstance(value, dict):
        return {k: _json_safe(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_json_safe(v) for v in value]
    return value


def _json(status: int, detail: str, headers: dict[str, str] | None = None) -> JSONResponse:
    return JSONResponse({"detail": detail}, status_code=status, headers=headers)


def install_handlers(app: FastAPI) -> None:
    """Map the packages' errors to JSON responses (the module docstring's table)."""

    @app.exception_handler(RequestValidationError)
    async def _invalid(request: Request, exc: RequestValidationError) -> JSONResponse:
        # FastAPI's own handler, but an echoed NaN or infinity (Python's JSON parser reads
        # them) cannot be encoded: say them as strings
        errors = [_shallow_input(e) for e in exc.errors()]
        return JSONResponse({"detail": _json_safe(jsonable_encoder(errors))}, 422)

    @app.exception_handler(ApiError)
    async def _api(request: Request, exc: ApiError) -> JSONResponse:
        return _json(exc.status, exc.detail, exc.headers)

    for error, (status, prefix, headers) in _MAPPED.items():
        app.add_exception_handler(error, _mapped(status, prefix, headers))

    async def _db(request: Request, exc: Exception) -> JSONResponse:
        # the database went away after the storage was opened (pool_pre_ping reconnects
        # on the next request once it is back)
        logger.warning("%s %s: storage error %s", request.method, request.url.path, type(exc))
        return _json(503, "The study storage is unavailable (the database did not answer).", _RETRY)

    for lost in _CONNECTION_ERRORS:
        app.add_exception_handler(lost, _db)

    @app.exception_handler(optuna.exceptions.StorageInternalError)
    async def _optuna_db(request: Request, exc: Exception) -> JSONResponse:
        # Optuna's RDB storage wraps every SQLAlchemy error of a session in this, the
        # database's absence included (fault testing: GET/POST /studies, DELETE, pause, a
        # trial, report figures answered 500 once the API had its storage open). Lost
        # connections are 503 like the unwrapped ones; anything else stays a bug
        if is_transient(exc):
            return await _db(request, exc)
        return await _bug(request, exc)

    @app.exception_handler(Exception)
    async def _bug(request: Request, exc: Exception) -> JSONResponse:
        logger.error(
            "%s %s failed: %s: %s",
            request.method,
            request.url.path,
            type(exc).__name__,
            safe_message(exc),
            exc_info=exc,
        )
        return _json(500, "Internal error; the server's log has the details.")


_RETRY = {"Retry-After": "5"}
#: the packages' errors by what they answer: status, words before the message, headers.
#: The most specific class wins (an UnknownStudyError is also an InvalidStudySpecError).
#: InvalidStudySpecError here comes from reading a stored study whose spec is not
#: ocptune's or is malformed; the request's own spec errors are 422 (spec_error).
_MAPPED: dict[type[Exception], tuple[int, str, dict[str, str] | None]] = {
    UnknownStudyError: (404, "", None),
    InvalidTransitionError: (409, "", None),
    StudyBusyError: (409, "", None),
    InvalidStudySpecError: (409, "", None),
    AnalysisError: (409, "", None),
    LockTimeoutError: (503, "", _RETRY),
    StorageUnavailableError: (503, "The study storage is unavailable: ", _RETRY),
    NotAStudyDatabaseError: (503, "The server's study storage is not usable: ", None),
    InvalidStorageUrlError: (503, "The server's storage URL is not usable: ", None),
    # the server's own settings (OCPTUNE_ARTIFACTS naming a file): not the client's request
    InvalidStorageOptionError: (503, "The server's storage settings are not usable: ", None),
}


def _mapped(status: int, prefix: str, headers: dict[str, str] | None) -> Any:
    async def handler(request: Request, exc: Exception) -> JSONResponse:
        return _json(status, prefix + safe_message(exc), headers)

    return handler


#: the database is away (not: the query is wrong, which is a bug and 500)
_CONNECTION_ERRORS = (
    sqlalchemy.exc.OperationalError,
    sqlalchemy.exc.InterfaceError,
    sqlalchemy.exc.TimeoutError,
)
