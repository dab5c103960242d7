"""``/health`` (the process is up) and ``/ready`` (the storage is reachable and holds the
study schema)."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, Request
from fastapi.concurrency import run_in_threadpool

from ocptune.service.api.deps import get_storage
from ocptune.service.api.errors import responses

router = APIRouter(tags=["health"])


@router.get("/health", summary="The process is up")
async def health() -> dict[str, str]:
    """Answers as long as the process serves requests; touches no storage."""
    return {"status": "ok"}


@router.get("/ready", summary="The storage is reachable", responses=responses(503))
async def ready(request: Request) -> dict[str, Any]:
    """200 once the study storage answers and holds the schema (created on first use in an
    empty database); 503 saying why not (database down, a database of another
    application, an unusable URL)."""
    storage = await get_storage(request)
    await run_in_threadpool(storage.get_current_version)  # one round trip to the database
    # the backend only: /ready is open (for probes) even where reads need the token
    return {"status": "ready", "backend": storage.engine.dialect.name}
