"""The FastAPI application: routers, error handlers, the body-size limit."""

from __future__ import annotations

import json
import shutil
from collections.abc import AsyncIterator, Mapping
from contextlib import asynccontextmanager
from importlib.metadata import PackageNotFoundError, version
from typing import Any

from fastapi import FastAPI
from fastapi.concurrency import run_in_threadpool

from ocptune.service.api.cache import ReadCache
from ocptune.service.api.deps import open_storage
from ocptune.service.api.errors import install_handlers, logger
from ocptune.service.api.routers import figures, health, pareto, problems, studies, trials
from ocptune.service.api.settings import Settings, get_settings
from ocptune.storage import StorageError

__all__ = ["create_app"]

_DESCRIPTION = """\
Submit ocptune studies, read their trials and Pareto front, pause, resume, stop and delete
them. Workers (`ocptune worker --storage URL`) run the studies; this process never
simulates: a new study reads `waiting` until the first worker measured its baseline.

A user's own MPC problem is uploaded as a problem package (`POST /problems`, a zip with
`ocptune.toml`) and named by a study as `package:<sha256>`. An uploaded FMU is native code:
this process only reads its modelDescription.xml and never loads it, nor runs the
package's Python; workers do, when they simulate.

Writes need `Authorization: Bearer <token>` (the server's `OCPTUNE_API_TOKEN`); reads are
open unless the server sets `OCPTUNE_PROTECT_READS`. Errors are JSON `{"detail": ...}`
(422: a list naming each field that was wrong).
"""


def _version() -> str:
    try:
        return version("ocptune")
    except PackageNotFoundError:  # pragma: no cover - run from a source tree
        return "0+unknown"


class BodyLimit:
    """Refuse a request body larger than ``limit`` bytes with 413, by its Content-Length
    or, for a chunked body, once that much has arrived (pure ASGI: nothing is buffered).

    ``routes`` maps ``(method, path)`` to a limit of its own (``POST /problems``: a
    package's zip, larger than any JSON body)."""

    def __init__(
        self, app: Any, limit: int, routes: Mapping[tuple[str, str], int] | None = None
    ) -> None:
        self.app = app
        self.limit = limit
        self.routes = dict(routes or {})

    async def __call__(self, scope: dict, receive: Any, send: Any) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        limit = self.routes.get((scope.get("method", ""), scope.get("path", "")), self.limit)
        length = dict(scope.get("headers") or ()).get(b"content-length")
        if length is not None and (not length.isdigit() or int(length) > limit):
            await self._refuse(send, limit)
            return
        seen = 0
        refused = False

        async def limited() -> Any:
            nonlocal seen, refused
            message = await receive()
            if message["type"] == "http.request":
                seen += len(message.get("body", b""))
                if seen > limit:
                    refused = True
                    raise _TooLarge
            return message

        started = False

        async def tracking_send(message: dict) -> None:
            nonlocal started
            if refused:  # the app's answer to a cut-off body (FastAPI: 400) is dropped
                return
            started = started or message["type"] == "http.response.start"
            await send(message)

        try:
            await self.app(scope, limited, tracking_send)
        except _TooLarge:
            pass
        if refused and not started:
            await self._refuse(send, limit)

    async def _refuse(self, send: Any, limit: int) -> None:
        body = json.dumps(
            {"detail": f"The request body exceeds this server's limit of {limit} bytes."}
        ).encode()
        await send(
            {
                "type": "http.response.start",
                "status": 413,
                "headers": [
                    (b"content-type", b"application/json"),
                    (b"content-length", str(len(body)).encode()),
                ],
            }
        )
        await send({"type": "http.response.body", "body": body})


class _TooLarge(Exception):
    pass


def create_app(settings: Settings | None = None) -> FastAPI:
    """The API on ``settings`` (default: from the environment, :func:`get_settings`)."""
    settings = settings or get_settings()

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        # open the storage now (creating the schema in an empty database, so that workers
        # find it); if the database is not there yet, the first request that needs it tries
        try:
            await run_in_threadpool(open_storage, app.state)
        except StorageError as exc:
            logger.warning("storage not opened at start (retried per request): %s", exc)
        yield
        storage = getattr(app.state, "storage", None)
        if storage is not None:
            storage.engine.dispose()
        figures_tmp = getattr(app.state, "figure_tmp", None)  # not OCPTUNE_FIGURE_CACHE
        if figures_tmp is not None:
            shutil.rmtree(figures_tmp, ignore_errors=True)

    app = FastAPI(
        title="ocptune",
        version=_version(),
        description=_DESCRIPTION,
        lifespan=lifespan,
    )
    app.state.settings = settings
    app.state.storage = None
    app.state.artifacts = None  # opened on first use (deps.open_artifacts)
    app.state.artifacts_dir = None
    app.state.cache = ReadCache()
    install_handlers(app)
    for module in (health, studies, trials, pareto, figures, problems):
        app.include_router(module.router)
    app.add_middleware(
        BodyLimit,
        limit=settings.max_body_bytes,
        routes={("POST", "/problems"): settings.max_package_bytes},
    )
    return app
