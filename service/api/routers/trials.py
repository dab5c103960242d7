"""``/studies/{name}/trials``: pages of trials, one trial, a trial's trajectory file.

A page is read as one query for its trial ids and the total (a window count), and
:func:`storage.load_trials` (two statements) for those of its trials whose views are not
kept (:mod:`..cache`: finished trials never change): never the whole study
(``RDBStorage.get_all_trials`` reads every trial with its params and attrs, 1,000 trials
for a page of 100). A page (without ``state``) whose trials are all finished and kept
needs neither query: the study's snapshot numbers them.
"""

from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Annotated, Any

import numpy as np
import sqlalchemy as sa
from fastapi import APIRouter, Query, Request, Response
from fastapi.responses import FileResponse
from optuna.storages import RDBStorage
from optuna.storages._rdb import models
from optuna.trial import FrozenTrial, TrialState

from ocptune.service.api.deps import CacheDep, ReadAccess, SettingsDep, StorageDep
from ocptune.service.api.errors import ApiError, responses
from ocptune.service.api.models import TRIAL_STATES, TrialOut, TrialPage
from ocptune.service.api.routers._common import finite, iso, study_id, study_path
from ocptune.service.api.routers.problems import problem_refs
from ocptune.storage import default_artifact_dir
from ocptune.tuner.objective import CONSTRAINT_ATTR, INFEASIBLE_REASON_ATTR
from ocptune.tuner.report import describe_configuration, named_constraints
from ocptune.tuner.spec import StudySpec
from ocptune.tuner.study import PERIOD_ATTR, spec_from_attrs

router = APIRouter(prefix="/studies/{name}/trials", tags=["trials"])

MAX_LIMIT, DEFAULT_LIMIT = 500, 100
_STATES = {s.lower(): TrialState[s.upper()] for s in TRIAL_STATES}
# the attrs a trial view lifts out of `attrs`
_LIFTED = {
    "worker",
    "artifacts",
    "prune_reason",
    "fail_reason",
    "borders",
    "horizon",
    CONSTRAINT_ATTR,
    INFEASIBLE_REASON_ATTR,
}
# an artifact id as Optuna writes it (uuid4); the file name is never taken from a request
_ARTIFACT_ID = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]*")


def _context(storage: RDBStorage, name: str) -> tuple[int, StudySpec, float]:
    sid = study_id(storage, name)
    attrs = storage.get_study_user_attrs(sid)
    return sid, spec_from_attrs(name, attrs), float(attrs.get(PERIOD_ATTR) or 0.0)


def trial_view(
    name: str,
    t: FrozenTrial,
    spec: StudySpec,
    period: float,
    problems: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """A trial as the API shows it (:class:`models.TrialOut`); ``problems`` the study's
    problem packages (:func:`.problems.problem_refs`)."""
    attrs = dict(t.user_attrs)
    # an enqueued (WAITING) trial has its parameters in Optuna's `fixed_params` until a
    # worker takes it
    params = dict(t.params) or dict(t.system_attrs.get("fixed_params") or {})
    grid: dict[str, Any] = {
        "n_nodes": None,
        "n_intervals": None,
        "borders": None,
        "lengths": None,
        "horizon": None,
        "description": None,
    }
    borders = attrs.get("borders")
    n_nodes = params.get("n_nodes")
    if not borders and period > 0:
        try:
            borders = list(spec.space.candidate(params, period).borders)
        except (KeyError, ValueError):  # a retry without params yet, a foreign trial
            borders = None
    if borders and n_nodes is not None:
        lengths = [float(v) for v in np.diff(borders)]
        grid = {
            "n_nodes": int(n_nodes),
            "n_intervals": len(lengths),
            "borders": [float(b) for b in borders],
            "lengths": lengths,
            "horizon": float(attrs.get("horizon", borders[-1])),
            "description": describe_configuration(int(n_nodes), borders),
        }
    base = f"{study_path(name)}/trials/{t.number}"
    stored = attrs.get("artifacts")
    artifacts: dict[str, Any] = stored if isinstance(stored, dict) else {}
    duration = (
        (t.datetime_complete - t.datetime_start).total_seconds()
        if t.datetime_complete and t.datetime_start
        else None
    )
    view = {
        "number": t.number,
        "state": t.state.name.lower(),
        "values": None if not t.values else dict(zip(("J1", "J2"), t.values, strict=False)),
        "params": params,
        **grid,
        "reason": attrs.get("prune_reason")
        or attrs.get("fail_reason")
        or attrs.get(INFEASIBLE_REASON_ATTR),
        "constraints": named_constraints(t) or None,
        "worker": attrs.get("worker"),
        "started": iso(t.datetime_start),
        "completed": iso(t.datetime_complete),
        "duration_s": duration,
        "metrics": {k: v for k, v in attrs.items() if k in spec.scenarios and isinstance(v, dict)},
        "attrs": {
            k: v
            for k, v in attrs.items()
            if k not in _LIFTED and not (k in spec.scenarios and isinstance(v, dict))
        },
        "artifacts": {s: f"{base}/artifacts/{s}" for s in artifacts},
        "problems": problems or {},
        "links": {"self": base, "study": study_path(name)},
    }
    return finite(view)


@router.get(
    "",
    summary="A page of a study's trials",
    dependencies=[ReadAccess],
    response_model=TrialPage,
    responses=responses(401, 404, 503),
)
def get_trials(
    name: str,
    request: Request,
    storage: StorageDep,
    cache: CacheDep,
    state: Annotated[
        str | None, Query(pattern="^(" + "|".join(TRIAL_STATES) + ")$", description="one state")
    ] = None,
    offset: Annotated[int, Query(ge=0)] = 0,
    limit: Annotated[int, Query(ge=1, le=MAX_LIMIT)] = DEFAULT_LIMIT,
) -> Response:
    """Trials by number, `limit` (at most 500, default 100) from `offset` on, optionally of
    one `state`; `links.next` is the next page (null on the last)."""
    snap = cache.snapshot(storage, name, numbers=state is None)
    sid = snap.study_id
    if state is None:
        # all finished and kept: the page from the snapshot alone (ReadCache.numbered)
        total = snap.n_trials
        kept = cache.numbered(snap, range(offset, min(offset + limit, total)))
        if kept is not None:
            body = _page(name, state, offset, limit, total, kept)
            return Response(body, media_type="application/json")
    spec, period = cache.spec(storage, snap, name)
    problems = problem_refs(request.app.state, spec.scenarios)

    def make() -> bytes:
        t = models.TrialModel.__table__.c
        where = [t.study_id == sid]
        if state is not None:
            where.append(t.state == _STATES[state])
        with storage.engine.connect() as conn:
            # the page and the total in one statement (a window count); a page past the
            # end has no row to carry the total: counted alone
            rows = conn.execute(
                sa.select(t.trial_id, t.number, sa.func.count().over().label("total"))
                .where(*where)
                .order_by(t.number)
                .offset(offset)
                .limit(limit)
            ).all()
            if rows:
                total = rows[0].total
            else:
                total = conn.execute(
                    sa.select(sa.func.count()).select_from(models.TrialModel).where(*where)
                ).scalar()
        trials = [(r.trial_id, r.number) for r in rows]

        def render(tr: FrozenTrial) -> bytes:
            return (
                TrialOut.model_validate(trial_view(name, tr, spec, period, problems))
                .model_dump_json()
                .encode()
            )

        views = cache.views(storage, sid, [(i, n) for i, n in trials], render)
        return _page(name, state, offset, limit, int(total or 0), views)

    body = cache.page(snap, (state, offset, limit), make)
    return Response(body, media_type="application/json")


def _page(
    name: str, state: str | None, offset: int, limit: int, total: int, views: list[bytes]
) -> bytes:
    """A :class:`TrialPage`'s JSON: its envelope, the trials' JSON as kept (each validated
    as :class:`TrialOut`)."""
    base = f"{study_path(name)}/trials?" + (f"state={state}&" if state else "")
    nxt = offset + limit
    envelope = {
        "study": name,
        "state": state,
        "total": total,
        "offset": offset,
        "limit": limit,
        "links": {
            "self": f"{base}offset={offset}&limit={limit}",
            "next": f"{base}offset={nxt}&limit={limit}" if nxt < total else None,
        },
    }
    head = json.dumps(envelope, separators=(",", ":"))[:-1].encode()
    return head + b',"trials":[' + b",".join(views) + b"]}"


#: the largest trial number a database column holds (PostgreSQL's INTEGER): a larger one
#: cannot exist, and asking the database for it failed with 500 (fault testing: 2147483648)
_MAX_NUMBER = 2**31 - 1


def _trial(storage: RDBStorage, sid: int, name: str, number: int) -> FrozenTrial:
    if not 0 <= number <= _MAX_NUMBER:
        raise ApiError(404, f"Study {name!r} has no trial {number}.")
    try:
        trial_id = storage.get_trial_id_from_study_id_trial_number(sid, number)
    except KeyError:
        raise ApiError(404, f"Study {name!r} has no trial {number}.") from None
    return storage.get_trial(trial_id)


@router.get(
    "/{number}",
    summary="One trial",
    dependencies=[ReadAccess],
    responses=responses(401, 404, 503),
)
def get_trial(name: str, number: int, request: Request, storage: StorageDep) -> TrialOut:
    """Parameters, borders, objective values, per-scenario metrics, the prune or fail
    reason, links to the trajectory files and the names of the study's problem packages."""
    sid, spec, period = _context(storage, name)
    problems = problem_refs(request.app.state, spec.scenarios)
    return TrialOut.model_validate(
        trial_view(name, _trial(storage, sid, name, number), spec, period, problems)
    )


@router.get(
    "/{number}/artifacts/{scenario}",
    summary="A trial's closed-loop trajectories on one scenario (.npz)",
    dependencies=[ReadAccess],
    response_class=FileResponse,
    responses={
        200: {"content": {"application/octet-stream": {}}, "description": "the .npz file"},
        **responses(401, 404, 503),
    },
)
def get_artifact(
    name: str, number: int, scenario: str, storage: StorageDep, settings: SettingsDep
) -> FileResponse:
    """The trajectory file a worker stored for the trial's closed loop on `scenario`
    (`numpy.load` reads it), streamed from the artifact store."""
    sid = study_id(storage, name)
    trial = _trial(storage, sid, name, number)
    ids = trial.user_attrs.get("artifacts")
    ids = ids if isinstance(ids, dict) else {}
    artifact_id = ids.get(scenario)
    if not isinstance(artifact_id, str):
        have = ", ".join(sorted(ids)) or "none"
        raise ApiError(
            404, f"Trial {number} of {name!r} has no trajectory of {scenario!r} (it has: {have})."
        )
    directory = (
        Path(settings.artifacts)
        if settings.artifacts is not None
        else default_artifact_dir(storage.url)
    )
    path = directory / artifact_id
    if not _ARTIFACT_ID.fullmatch(artifact_id) or not path.is_file():
        raise ApiError(
            404,
            f"The trajectory file of trial {number} on {scenario!r} is not in this server's "
            "artifact store (OCPTUNE_ARTIFACTS must be the workers' artifact directory).",
        )
    return FileResponse(
        path,
        media_type="application/octet-stream",
        filename=f"{name}-trial{number}-{scenario}.npz",
    )
