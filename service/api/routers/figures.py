"""``/studies/{name}/report``: the figures of ``ocptune report`` (PNG), drawn on demand.

A report is drawn once per study state — the key is the study id, its trial count, its
newest trial id and the latest completion time, read in one query — into the figure cache
(``OCPTUNE_FIGURE_CACHE``, default a temporary directory of the process, removed when the
server stops) and served from there until a trial is created or finishes. Each state is
a directory ``<study id>-<state>``, drawn into a hidden ``.<study id>-<state>-*``
directory and renamed when complete (a rename is atomic: a reader sees a whole report or
none, also between API processes sharing the cache). One request per key draws (a lock
per key); the others wait for it. Once a state is drawn, the study's directories of
older states are removed (unless the study changed again meanwhile: then the newer
state's draw removes them), and ``DELETE /studies/{name}`` removes all of them
(:func:`forget_figures`). A request whose directory was removed under it by a newer draw
reads the newer one. The answer's ``X-Ocptune-Cache`` header says ``miss`` when this
request drew the report, ``hit`` when it was drawn already (or by a concurrent request).
Drawing is analysis of the stored trials (matplotlib on an Agg canvas), not simulation.
"""

from __future__ import annotations

import contextlib
import hashlib
import re
import shutil
import tempfile
import threading
import time
import uuid
from collections.abc import Callable
from pathlib import Path
from typing import Annotated, TypeVar

import sqlalchemy as sa
from fastapi import APIRouter, Request, Response
from fastapi import Path as PathParam
from optuna.storages import RDBStorage
from optuna.storages._rdb import models

from ocptune.service.api.deps import ReadAccess, StorageDep
from ocptune.service.api.errors import ApiError, responses
from ocptune.service.api.models import FigureList
from ocptune.service.api.routers._common import study_id, study_path
from ocptune.service.api.routers.pareto import load
from ocptune.tuner.report import write_report

router = APIRouter(prefix="/studies/{name}/report", tags=["report"])

_T = TypeVar("_T")
_LOCKS: dict[str, threading.Lock] = {}
_LOCKS_GUARD = threading.Lock()
#: [s] a hidden directory this old is left over by a process that died drawing
_STALE_S = 3600.0
#: a report directory removed under a request (by a newer state's draw) is looked up again
_ATTEMPTS = 3
#: the OpenAPI description of the ``X-Ocptune-Cache`` header
CACHE_HEADER = {
    "X-Ocptune-Cache": {
        "description": "`miss`: this request drew the report (the study changed since it "
        "was last drawn); `hit`: served from the figure cache, drawn for the same study "
        "state before (or by a concurrent request).",
        "schema": {"type": "string", "enum": ["hit", "miss"]},
    }
}


def _cache_root(request: Request) -> Path:
    state = request.app.state
    if state.settings.figure_cache is not None:
        return Path(state.settings.figure_cache)
    root = getattr(state, "figure_tmp", None)
    if root is None:
        with _LOCKS_GUARD:
            root = getattr(state, "figure_tmp", None)
            if root is None:
                root = state.figure_tmp = Path(tempfile.mkdtemp(prefix="ocptune-figures-"))
    return Path(root)


def _version(storage: RDBStorage, sid: int) -> str:
    t = models.TrialModel.__table__.c
    with storage.engine.connect() as conn:
        row = conn.execute(
            sa.select(
                sa.func.count(), sa.func.max(t.trial_id), sa.func.max(t.datetime_complete)
            ).where(t.study_id == sid)
        ).one()
    return hashlib.sha256(repr((sid, *row)).encode()).hexdigest()[:16]


def _report_dir(request: Request, storage: RDBStorage, name: str) -> tuple[Path, bool]:
    """The directory of the study's report as it is now, and whether this call drew it."""
    sid = study_id(storage, name)
    key = f"{sid}-{_version(storage, sid)}"
    root = _cache_root(request)
    out = root / key
    if (out / "summary.json").is_file():
        return out, False
    with _LOCKS_GUARD:
        lock = _LOCKS.setdefault(key, threading.Lock())
    drawn = False
    with lock:
        if not (out / "summary.json").is_file():
            root.mkdir(parents=True, exist_ok=True)
            tmp = Path(tempfile.mkdtemp(prefix=f".{key}-", dir=root))
            try:
                write_report(load(storage, name), tmp)
                tmp.rename(out)
                drawn = True
            except OSError:  # another process drew the same key meanwhile
                shutil.rmtree(tmp, ignore_errors=True)
                if not (out / "summary.json").is_file():
                    raise
            except BaseException:
                shutil.rmtree(tmp, ignore_errors=True)
                raise
    with _LOCKS_GUARD:
        _LOCKS.pop(key, None)
    if drawn and _version(storage, sid) == key.partition("-")[2]:
        _remove(root, sid, keep=key)  # still the newest state: the older ones are stale
    return out, drawn


def _remove(root: Path, sid: int, keep: str | None = None) -> None:
    """Remove the study's drawn states but ``keep`` (not those being drawn: their drawing
    request renames them when done). Each is renamed to a hidden name first, so that a
    reader finds a whole directory or none. Hidden ones older than :data:`_STALE_S` go too
    (a process died drawing or removing them)."""
    for path in root.glob(f"{sid}-*"):
        if path.name != keep:
            gone = root / f".{path.name}-gone-{uuid.uuid4().hex[:8]}"
            try:
                path.rename(gone)
            except OSError:  # removed by another request meanwhile
                continue
            shutil.rmtree(gone, ignore_errors=True)
    for path in root.glob(f".{sid}-*"):
        with contextlib.suppress(OSError):
            if time.time() - path.stat().st_mtime > _STALE_S:
                shutil.rmtree(path, ignore_errors=True)


def forget_figures(request: Request, sid: int) -> None:
    """Remove every drawn state of study id ``sid`` (the study was deleted)."""
    _remove(_cache_root(request), sid)


def _cached(
    request: Request, storage: RDBStorage, name: str, read: Callable[[Path], _T]
) -> tuple[_T, str]:
    """``read(the report's directory)`` and ``hit`` or ``miss``; again on a directory
    that a newer state's draw removed under this request."""
    for _ in range(_ATTEMPTS):
        out, drawn = _report_dir(request, storage, name)
        try:
            value = read(out)
        except FileNotFoundError:
            continue
        if out.is_dir():
            return value, "miss" if drawn else "hit"
    raise ApiError(503, f"The report of study {name!r} changed while it was read; ask again.")


def _figures(out: Path) -> list[str]:
    return sorted(p.stem for p in out.glob("*.png"))


@router.get(
    "",
    summary="The report's figures",
    dependencies=[ReadAccess],
    responses={200: {"headers": CACHE_HEADER}, **responses(401, 404, 503)},
)
def get_report(name: str, request: Request, response: Response, storage: StorageDep) -> FigureList:
    """The names of the figures `ocptune report` draws for the study as it is now (the
    Pareto front, J1 and J2 over the horizon and the interval lengths, importances), with
    their links; none before a trial completed."""
    figures, cache = _cached(request, storage, name, _figures)
    response.headers["X-Ocptune-Cache"] = cache
    base = f"{study_path(name)}/report"
    return FigureList(study=name, figures={f: f"{base}/{f}" for f in figures})


@router.get(
    "/{figure}",
    summary="One figure of the report (PNG)",
    dependencies=[ReadAccess],
    response_class=Response,
    responses={
        200: {"content": {"image/png": {}}, "description": "the PNG", "headers": CACHE_HEADER},
        **responses(401, 404, 503),
    },
)
def get_figure(
    name: str,
    figure: Annotated[str, PathParam(pattern=r"^[A-Za-z0-9_]+(\.png)?$")],
    request: Request,
    storage: StorageDep,
) -> Response:
    """A figure by its name (`pareto`, `horizon`, `importances`, ...; `.png` may be
    appended), drawn for the study as it is now."""
    stem = re.sub(r"\.png$", "", figure)

    def read(out: Path) -> tuple[list[str], bytes | None]:
        names = _figures(out)
        return names, (out / f"{stem}.png").read_bytes() if stem in names else None

    (names, png), cache = _cached(request, storage, name, read)
    if png is None:
        have = ", ".join(names) or "none yet (no trial completed)"
        raise ApiError(404, f"Study {name!r} has no figure {stem!r}; its figures: {have}.")
    return Response(png, media_type="image/png", headers={"X-Ocptune-Cache": cache})
