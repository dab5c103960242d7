"""Dependencies of the routes: settings, the study storage, the bearer token.

The storage is opened once per app, at its start or, if the database is not reachable
then, on the first request that needs it (so the server starts and ``/health`` answers
with the database down), with
``create_tables=True``: the API creates studies, so like ``ocptune tune`` it creates the
Optuna schema in an empty database (and refuses a database that holds another
application's tables, :func:`storage.make_storage`). A failed open is not cached: the next
request tries again.

The dependencies are ``async``: FastAPI runs a plain ``def`` dependency in its thread pool,
a hand-over to another thread and back per dependency and request (five for a read);
none of them waits on anything but the one-time open, which runs in the pool.
"""

from __future__ import annotations

import hmac
import threading
from pathlib import Path
from typing import Annotated, Any

from fastapi import Depends, Request, Security
from fastapi.concurrency import run_in_threadpool
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer
from optuna.artifacts import FileSystemArtifactStore
from optuna.storages import RDBStorage

from ocptune.service.api.cache import ReadCache
from ocptune.service.api.errors import ApiError
from ocptune.service.api.settings import Settings
from ocptune.storage import artifact_store, default_artifact_dir, make_storage

__all__ = [
    "ArtifactsDep",
    "CacheDep",
    "ReadAccess",
    "SettingsDep",
    "StorageDep",
    "WriteAccess",
    "artifact_dir",
    "open_artifacts",
]

_OPEN_LOCK = threading.Lock()
#: database connections kept open (and as many more while in use): about the requests
#: answered at once (the thread pool runs 40 at most); with SQLAlchemy's 5, the requests
#: beyond them opened and closed a connection each (8 clients on PostgreSQL: 168 opened
#: for 2,400 requests, profiled with ``bench/bench_api.py``'s studies)
POOL_SIZE = 20


async def get_app_settings(request: Request) -> Settings:
    return request.app.state.settings


SettingsDep = Annotated[Settings, Depends(get_app_settings)]


async def get_storage(request: Request) -> RDBStorage:
    """The app's ``RDBStorage``, opened on first use (see the module docstring) in a
    worker thread (opening connects to the database)."""
    storage = getattr(request.app.state, "storage", None)
    if storage is not None:
        return storage
    return await run_in_threadpool(open_storage, request.app.state)


def open_storage(state: Any) -> RDBStorage:
    """The storage of an app's ``state``, opened (and cached there) if it is not yet."""
    storage = getattr(state, "storage", None)
    if storage is None:
        with _OPEN_LOCK:
            storage = getattr(state, "storage", None)
            if storage is None:
                storage = make_storage(
                    state.settings.storage, create_tables=True, pool_size=POOL_SIZE
                )
                state.storage = storage
    return storage


StorageDep = Annotated[RDBStorage, Depends(get_storage)]


def artifact_dir(settings: Settings, storage: RDBStorage) -> Path:
    """The workers' artifact directory: ``OCPTUNE_ARTIFACTS``, else the storage's default
    (:func:`storage.default_artifact_dir`)."""
    if settings.artifacts is not None:
        return Path(settings.artifacts)
    return default_artifact_dir(storage.url)


def open_artifacts(state: Any) -> FileSystemArtifactStore:
    """The artifact store of an app's ``state`` (the workers': trajectory files, problem
    packages), opened once (and proven to take a file: :func:`storage.artifact_store`);
    its directory is ``state.artifacts_dir``."""
    store = getattr(state, "artifacts", None)
    if store is None:
        storage = open_storage(state)
        with _OPEN_LOCK:
            store = getattr(state, "artifacts", None)
            if store is None:
                directory = artifact_dir(state.settings, storage)
                store = artifact_store(directory)
                state.artifacts_dir = directory
                state.artifacts = store
    return store


async def get_artifacts(request: Request) -> FileSystemArtifactStore:
    store = getattr(request.app.state, "artifacts", None)
    if store is not None:
        return store
    return await run_in_threadpool(open_artifacts, request.app.state)


ArtifactsDep = Annotated[FileSystemArtifactStore, Depends(get_artifacts)]


async def get_cache(request: Request) -> ReadCache:
    return request.app.state.cache


CacheDep = Annotated[ReadCache, Depends(get_cache)]


def _bearer(request: Request) -> str | None:
    header = request.headers.get("authorization")
    if header is None:
        return None
    scheme, _, token = header.partition(" ")
    return token.strip() if scheme.lower() == "bearer" and token.strip() else ""


def _check_token(settings: Settings, request: Request, what: str) -> None:
    expected = settings.api_token
    if expected is None or not expected.get_secret_value():
        raise ApiError(
            401,
            f"{what} are disabled: this server has no API token (set OCPTUNE_API_TOKEN and "
            "restart it).",
            headers={"WWW-Authenticate": "Bearer"},
        )
    given = _bearer(request)
    if given is None:
        raise ApiError(
            401,
            f"{what} need the header `Authorization: Bearer <token>`.",
            headers={"WWW-Authenticate": "Bearer"},
        )
    # constant time: how much of a wrong token matched must not show in the response time
    if not hmac.compare_digest(given.encode(), expected.get_secret_value().encode()):
        raise ApiError(
            401,
            "The bearer token is not this server's (or the header is not `Bearer <token>`).",
            headers={"WWW-Authenticate": 'Bearer error="invalid_token"'},
        )


#: declares the scheme in the OpenAPI document (the header is checked by _check_token)
_SCHEME = HTTPBearer(auto_error=False, description="the server's OCPTUNE_API_TOKEN")
_Declared = Annotated[HTTPAuthorizationCredentials | None, Security(_SCHEME)]


async def require_write(request: Request, settings: SettingsDep, _: _Declared) -> None:
    """Writes (create, pause, resume, stop, delete) need the bearer token."""
    _check_token(settings, request, "Writes")


async def require_read(request: Request, settings: SettingsDep, _: _Declared) -> None:
    """Reads need the token only with ``protect_reads``."""
    if settings.protect_reads:
        _check_token(settings, request, "Reads on this server")


WriteAccess = Depends(require_write)
ReadAccess = Depends(require_read)
