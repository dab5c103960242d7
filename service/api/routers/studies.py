"""``/studies``: create a study, read its status, pause, resume, stop, delete.

The web process never simulates: a study is created without its baseline
(``create_study(measure_baseline=False)``, which only builds the scenarios to read their
control period), and reads ``waiting`` until the first worker that takes it measured the
baseline.
"""

from __future__ import annotations

from typing import Annotated, Any

from fastapi import APIRouter, Query, Request, Response, status

from ocptune.service.api.deps import CacheDep, ReadAccess, SettingsDep, StorageDep, WriteAccess
from ocptune.service.api.errors import ApiError, responses, spec_error
from ocptune.service.api.models import (
    DeletedOut,
    StudyCreate,
    StudyCreated,
    StudyList,
    StudyOut,
)
from ocptune.service.api.routers._common import finite, study_id, study_links, study_path
from ocptune.service.api.routers.figures import forget_figures
from ocptune.tuner import create_study
from ocptune.tuner.lifecycle import (
    StudyStatus,
    delete_study,
    list_studies,
    pause_study,
    resume_study,
    stop_study,
    study_status,
)

__all__ = ["router"]

router = APIRouter(prefix="/studies", tags=["studies"])


def _out(s: StudyStatus | dict[str, Any]) -> dict[str, Any]:
    d = s if isinstance(s, dict) else s.as_dict()
    return {**finite(d), "links": study_links(d["name"])}


def _exists(storage: Any, name: str) -> bool:
    try:
        storage.get_study_id_from_name(name)
    except KeyError:
        return False
    return True


@router.get("", summary="Every study", dependencies=[ReadAccess], responses=responses(401, 503))
def get_studies(storage: StorageDep) -> StudyList:
    """The status of every study ocptune created in the storage, oldest first."""
    return StudyList.model_validate({"studies": [_out(s) for s in list_studies(storage)]})


@router.post(
    "",
    status_code=status.HTTP_201_CREATED,
    summary="Create a study",
    dependencies=[WriteAccess],
    responses=responses(401, 409, 413, 503),
)
def post_study(body: StudyCreate, storage: StorageDep, response: Response) -> StudyCreated:
    """Create a study from a name and the fields of `tuner.StudySpec` (defaults as in
    `ocptune tune`), with `enqueue`d configurations evaluated first.

    Nothing is simulated here: the study reads `waiting` until a worker (`ocptune worker
    --storage URL`, with or without `--study`) takes it and measures its baseline. An
    invalid field is a 422 naming it; a name that is taken, 409.
    """
    try:
        spec = body.to_spec()
    except ValueError as exc:
        raise spec_error(str(exc), body.spec_fields(), body.model_dump(mode="json")) from None
    if _exists(storage, body.name):
        raise ApiError(409, f"A study named {body.name!r} exists already; choose another name.")
    try:
        study = create_study(
            body.name,
            storage,
            spec,
            measure_baseline=False,
            enqueue=[c.as_mapping() for c in body.enqueue],
        )
    except ValueError as exc:
        if _exists(storage, body.name):  # created meanwhile by another request
            raise ApiError(409, f"A study named {body.name!r} exists already.") from None
        raise spec_error(str(exc), body.spec_fields(), body.model_dump(mode="json")) from None
    s = study_status(storage, body.name)
    response.headers["Location"] = study_path(body.name)
    return StudyCreated(
        name=body.name,
        id=study._study_id,
        state=s.state,
        message=s.message,
        links=study_links(body.name),
    )


def _render(status: dict[str, Any]) -> bytes:
    return StudyOut.model_validate(_out(status)).model_dump_json().encode()


@router.get(
    "/{name}",
    summary="A study's status",
    dependencies=[ReadAccess],
    response_model=StudyOut,
    responses=responses(401, 404, 503),
)
def get_study(name: str, storage: StorageDep, cache: CacheDep) -> Response:
    """State (`waiting`, `running`, `paused`, `stopped`, `done`), trial counts by state,
    budget, baseline figures, spec, created/updated times and the workers seen lately."""
    body = cache.status(storage, name, _render)
    return Response(body, media_type="application/json")


def _transition(action: str) -> Any:
    change = {"pause": pause_study, "resume": resume_study, "stop": stop_study}[action]
    words = {
        "pause": "no new trial starts (running ones finish) until it is resumed",
        "resume": "workers claim trials again",
        "stop": "for good: no trial starts again; running ones finish",
    }[action]

    def endpoint(name: str, storage: StorageDep, cache: CacheDep) -> StudyOut:
        changed = change(storage, name)
        cache.forget(study_id(storage, name))
        return StudyOut.model_validate(_out(changed))

    endpoint.__doc__ = (
        f"{action.capitalize()} the study: {words}. 409 from a state that does not allow "
        "it (the message names the state)."
    )
    endpoint.__name__ = f"{action}_study"
    router.post(
        f"/{{name}}/{action}",
        summary=f"{action.capitalize()} a study",
        dependencies=[WriteAccess],
        responses=responses(401, 404, 409, 503),
    )(endpoint)


for _action in ("pause", "resume", "stop"):
    _transition(_action)


@router.delete(
    "/{name}",
    summary="Delete a study",
    dependencies=[WriteAccess],
    responses=responses(401, 404, 409, 503),
)
def remove_study(
    name: str,
    request: Request,
    storage: StorageDep,
    settings: SettingsDep,
    cache: CacheDep,
    force: Annotated[
        bool, Query(description="also while trials run (their results are lost)")
    ] = False,
) -> DeletedOut:
    """Delete the study, its trials and their trajectory files. Refused (409) while workers
    hold running trials, unless `force=true`. Its cached report figures go too."""
    sid = study_id(storage, name)
    deleted = delete_study(storage, name, force=force, artifact_dir=settings.artifacts)
    cache.forget(sid)
    forget_figures(request, sid)
    return DeletedOut.model_validate(deleted.as_dict())
