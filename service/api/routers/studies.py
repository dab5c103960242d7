"""``/studies``: create a study, read its status, pause, resume, stop, delete.

The web process never simulates: a study is created without its baseline
(``create_study(measure_baseline=False)``, which only reads the scenarios' control
period: a problem package's from its toml), and reads ``waiting`` until the first worker
that takes it measured the baseline. It never loads a problem package's model, Python or
FMU either (:mod:`.problems`).
"""

from __future__ import annotations

from typing import Annotated, Any

from fastapi import APIRouter, Query, Request, Response, status
from fastapi.exceptions import RequestValidationError

from ocptune.service.api.deps import (
    CacheDep,
    ReadAccess,
    SettingsDep,
    StorageDep,
    WriteAccess,
    open_artifacts,
)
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
from ocptune.service.api.routers.problems import problem_refs
from ocptune.sim.errors import UnknownScenarioError
from ocptune.sim.scenarios import SCENARIOS, is_package_name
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
from ocptune.tuner.packages import PACKAGE_PREFIX, fetch, is_package_ref

__all__ = ["router"]

router = APIRouter(prefix="/studies", tags=["studies"])


def _out(s: StudyStatus | dict[str, Any], state: Any) -> dict[str, Any]:
    d = s if isinstance(s, dict) else s.as_dict()
    problems = problem_refs(state, (d.get("spec") or {}).get("scenarios"))
    return {**finite(d), "problems": problems, "links": study_links(d["name"])}


def _packages(body: StudyCreate, state: Any) -> None:
    """Every problem package the study names is one uploaded here (in the artifact store,
    fetched into this process's cache: unpacked and read, nothing of it run); a path is
    refused (the server's files are not the client's). A 422 at ``scenarios[i]`` if not."""
    for i, scenario in enumerate(body.scenarios):
        if scenario in SCENARIOS:
            continue
        if scenario.startswith(PACKAGE_PREFIX):
            if not is_package_ref(scenario):
                why = (
                    f"{scenario!r} is not a problem package id: package:<sha256> (64 hex "
                    "digits), as POST /problems answered it."
                )
            else:
                try:
                    fetch(open_artifacts(state), scenario)
                    continue
                except UnknownScenarioError:
                    why = (
                        f"No problem package {scenario} on this server: upload it first "
                        "with POST /problems (its answer's `id` names it here)."
                    )
        elif is_package_name(scenario):
            why = (
                f"{scenario!r} is a path: over the API a problem package is uploaded with "
                "POST /problems and named by the `id` it answers (package:<sha256>)."
            )
        else:
            continue  # an unknown name: the spec says which ones it takes
        raise RequestValidationError(
            [
                {
                    "loc": ("body", "scenarios", i),
                    "msg": why,
                    "type": "value_error",
                    "input": scenario,
                }
            ]
        )


def _exists(storage: Any, name: str) -> bool:
    try:
        storage.get_study_id_from_name(name)
    except KeyError:
        return False
    return True


@router.get("", summary="Every study", dependencies=[ReadAccess], responses=responses(401, 503))
def get_studies(request: Request, storage: StorageDep) -> StudyList:
    """The status of every study ocptune created in the storage, oldest first."""
    state = request.app.state
    return StudyList.model_validate({"studies": [_out(s, state) for s in list_studies(storage)]})


@router.post(
    "",
    status_code=status.HTTP_201_CREATED,
    summary="Create a study",
    dependencies=[WriteAccess],
    responses=responses(401, 409, 413, 503),
)
def post_study(
    body: StudyCreate, request: Request, storage: StorageDep, response: Response
) -> StudyCreated:
    """Create a study from a name and the fields of `tuner.StudySpec` (defaults as in
    `ocptune tune`), with `enqueue`d configurations evaluated first.

    Nothing is simulated here: the study reads `waiting` until a worker (`ocptune worker
    --storage URL`, with or without `--study`) takes it and measures its baseline. An
    invalid field is a 422 naming it; a name that is taken, 409.

    A scenario may be an uploaded problem package, by the `id` `POST /problems` answered
    (`package:<sha256>`; an id not uploaded is a 422 at `scenarios`). Its options and the
    space's bounds are read from its `ocptune.toml` (control period, baseline intervals,
    `[search]`): its model, its Python and its FMU are not loaded here.
    """
    _packages(body, request.app.state)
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


def _renderer(state: Any) -> Any:
    def render(status: dict[str, Any]) -> bytes:
        return StudyOut.model_validate(_out(status, state)).model_dump_json().encode()

    return render


@router.get(
    "/{name}",
    summary="A study's status",
    dependencies=[ReadAccess],
    response_model=StudyOut,
    responses=responses(401, 404, 503),
)
def get_study(name: str, request: Request, storage: StorageDep, cache: CacheDep) -> Response:
    """State (`waiting`, `running`, `paused`, `stopped`, `done`), trial counts by state,
    budget, baseline figures, spec, created/updated times, the workers seen lately and the
    names of its problem packages (`problems`)."""
    body = cache.status(storage, name, _renderer(request.app.state))
    return Response(body, media_type="application/json")


def _transition(action: str) -> Any:
    change = {"pause": pause_study, "resume": resume_study, "stop": stop_study}[action]
    words = {
        "pause": "no new trial starts (running ones finish) until it is resumed",
        "resume": "workers claim trials again",
        "stop": "for good: no trial starts again; running ones finish",
    }[action]

    def endpoint(name: str, request: Request, storage: StorageDep, cache: CacheDep) -> StudyOut:
        changed = change(storage, name)
        cache.forget(study_id(storage, name))
        return StudyOut.model_validate(_out(changed, request.app.state))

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
