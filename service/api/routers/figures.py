"""``/studies/{name}/report``: the figures of ``ocptune report`` (PNG), drawn on demand.

A report is drawn once per study state — the key is the study id, its trial count, its
newest trial id and the latest completion time, read in one query — into the figure cache
(``OCPTUNE_FIGURE_CACHE``, default a temporary directory of the process) and served from
there until a trial starts or ends. One request per key draws (a lock per key); the others
wait for it. Drawing is analysis of the stored trials (matplotlib on an Agg canvas), not
simulation.
"""

from __future__ import annotations

import hashlib
import re
import shutil
import tempfile
import threading
from pathlib import Path
from typing import Annotated

import sqlalchemy as sa
from fastapi import APIRouter, Request
from fastapi import Path as PathParam
from fastapi.responses import FileResponse
from optuna.storages import RDBStorage
from optuna.storages._rdb import models

from ocptune.service.api.deps import ReadAccess, StorageDep
from ocptune.service.api.errors import ApiError, responses
from ocptune.service.api.models import FigureList
from ocptune.service.api.routers._common import study_id, study_path
from ocptune.service.api.routers.pareto import load
from ocptune.tuner.report import write_report

router = APIRouter(prefix="/studies/{name}/report", tags=["report"])

_LOCKS: dict[str, threading.Lock] = {}
_LOCKS_GUARD = threading.Lock()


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


def _report_dir(request: Request, storage: RDBStorage, name: str) -> Path:
    sid = study_id(storage, name)
    key = f"{sid}-{_version(storage, sid)}"
    out = _cache_root(request) / key
    if (out / "summary.json").is_file():
        return out
    with _LOCKS_GUARD:
        lock = _LOCKS.setdefault(key, threading.Lock())
    with lock:
        if not (out / "summary.json").is_file():
            out.parent.mkdir(parents=True, exist_ok=True)
            tmp = Path(tempfile.mkdtemp(prefix=f".{key}-", dir=out.parent))
            try:
                write_report(load(storage, name), tmp)
                tmp.rename(out)
            except OSError:  # another process drew the same key meanwhile
                shutil.rmtree(tmp, ignore_errors=True)
                if not (out / "summary.json").is_file():
                    raise
            except BaseException:
                shutil.rmtree(tmp, ignore_errors=True)
                raise
    with _LOCKS_GUARD:
        _LOCKS.pop(key, None)
    return out


def _figures(out: Path) -> list[str]:
    return sorted(p.stem for p in out.glob("*.png"))


@router.get(
    "",
    summary="The report's figures",
    dependencies=[ReadAccess],
    responses=responses(401, 404, 503),
)
def get_report(name: str, request: Request, storage: StorageDep) -> FigureList:
    """The names of the figures `ocptune report` draws for the study as it is now (the
    Pareto front, J1 and J2 over the horizon and the interval lengths, importances), with
    their links; none before a trial completed."""
    out = _report_dir(request, storage, name)
    base = f"{study_path(name)}/report"
    return FigureList(study=name, figures={f: f"{base}/{f}" for f in _figures(out)})


@router.get(
    "/{figure}",
    summary="One figure of the report (PNG)",
    dependencies=[ReadAccess],
    response_class=FileResponse,
    responses={
        200: {"content": {"image/png": {}}, "description": "the PNG"},
        **responses(401, 404, 503),
    },
)
def get_figure(
    name: str,
    figure: Annotated[str, PathParam(pattern=r"^[A-Za-z0-9_]+(\.png)?$")],
    request: Request,
    storage: StorageDep,
) -> FileResponse:
    """A figure by its name (`pareto`, `horizon`, `importances`, ...; `.png` may be
    appended), drawn for the study as it is now."""
    out = _report_dir(request, storage, name)
    stem = re.sub(r"\.png$", "", figure)
    names = _figures(out)
    if stem not in names:
        have = ", ".join(names) or "none yet (no trial completed)"
        raise ApiError(404, f"Study {name!r} has no figure {stem!r}; its figures: {have}.")
    return FileResponse(out / f"{stem}.png", media_type="image/png")
