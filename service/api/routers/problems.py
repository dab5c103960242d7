"""``/problems``: upload a user's problem package, list and read the uploaded ones.

A problem package is a zip of a directory with ``ocptune.toml`` (:mod:`ocptune.sim.problems`):
a prediction model, an OCP, a plant FMU, a scenario. ``POST /problems`` checks it
**statically only** (:func:`~ocptune.sim.problems.validate_static`: the toml, the files'
presence and the FMU's ``modelDescription.xml``) and stores its canonical archive in the
workers' artifact store (:func:`tuner.packages.publish`) under its checksum; a study then
names it ``package:<sha256>``, and each worker fetches it into its own cache.

An uploaded FMU is native code and a package's model may be Python: this process never
loads either (no FMU library, no package module, no saved CasADi function). It unpacks
the zip and reads text and XML; workers load the rest, when they simulate.
"""

from __future__ import annotations

import re
import threading
from datetime import UTC, datetime
from pathlib import Path
from typing import Annotated, Any

from fastapi import APIRouter, Query, Request, Response, status
from fastapi.concurrency import run_in_threadpool
from fastapi.exceptions import RequestValidationError

from ocptune.service.api.deps import ArtifactsDep, ReadAccess, WriteAccess, open_artifacts
from ocptune.service.api.errors import ApiError, logger, responses
from ocptune.service.api.models import PackageErrorResponse, ProblemList, ProblemOut
from ocptune.sim.errors import PackageError, UnknownScenarioError
from ocptune.tuner.packages import (
    PACKAGE_PREFIX,
    artifact_id,
    fetch,
    is_package_ref,
    option_names,
    publish,
    sha_of,
    static_spec,
    stored,
)

__all__ = ["problem_refs", "router"]

router = APIRouter(prefix="/problems", tags=["problems"])

MAX_LIMIT, DEFAULT_LIMIT = 500, 100
#: the media types of a zip body (the second is what some Windows clients send)
ZIP_TYPES = ("application/zip", "application/x-zip-compressed")
_ARTIFACT = re.compile(r"package-([0-9a-f]{64})")
#: the name of a zip's package folder while it is checked (sim.problems.validate_static)
_UNPACKED_LABEL = "package/"

_PACKAGE_422: dict[int | str, dict[str, Any]] = {
    422: {
        "model": PackageErrorResponse,
        "description": "The package is invalid: `detail[0].msg` names the file and the "
        "field (`ctx`), e.g. `ocptune.toml: [plant.outputs] theta: the FMU has no variable "
        "'theta' (its outputs: x, phi, x_dot, phi_dot)`. Nothing is stored.",
    }
}


def problem_path(name: str) -> str:
    return f"/problems/{name}"


def _label(file: str) -> str:
    # a zip is checked unpacked into a folder `package`: the user's file is the part after it
    return file[len(_UNPACKED_LABEL) :] if file.startswith(_UNPACKED_LABEL) else file


def package_error(exc: PackageError) -> RequestValidationError:
    """The 422 of an invalid package: its message, file and field."""
    file = _label(exc.file)
    msg = f"{file}: {exc.field}: {exc.detail}" if exc.field else f"{file}: {exc.detail}"
    return RequestValidationError(
        [
            {
                "loc": ("body",),
                "msg": msg,
                "type": "package_error",
                "ctx": {"file": file, "field": exc.field},
            }
        ]
    )


# ---- views --------------------------------------------------------------------------------

_VIEWS: dict[str, dict[str, Any]] = {}  # by checksum: a stored package never changes
_VIEWS_LOCK = threading.Lock()


def _iso_mtime(path: Path) -> str | None:
    try:
        return datetime.fromtimestamp(path.stat().st_mtime, UTC).isoformat()
    except OSError:
        return None


def problem_view(name: str, directory: Path) -> dict[str, Any]:
    """The view (:class:`models.ProblemOut`) of stored package ``name``, from its static
    spec in this process's package cache (nothing of it is run)."""
    from ocptune.sim.problems import PLANT_CHOICES, installed, package_fmu_info

    sha = sha_of(name)
    with _VIEWS_LOCK:
        hit = _VIEWS.get(sha)
    if hit is not None:
        return hit
    spec = static_spec(name)
    root = installed(sha)
    assert root is not None
    m, s, p = spec.model, spec.scenario, spec.plant
    plant: dict[str, Any] = {
        "kind": p.kind,
        "fmu": p.fmu,
        "model_name": None,
        "fmi_version": p.fmi_version,
        "inputs": {},
        "outputs": {},
        "initial_state": {},
        "parameters": dict(p.parameters),
        "start": dict(p.start),
        "substeps": p.substeps,
        "choices": list(PLANT_CHOICES) if p.kind == "fmu" else ["rk4"],
    }
    if p.kind == "fmu" and p.fmu is not None:
        plant.update(
            model_name=package_fmu_info(root, p.fmu).model_name,
            inputs=dict(zip(m.inputs, p.inputs, strict=True)),
            outputs=dict(zip(m.states, p.outputs, strict=True)),
            initial_state={k: v for k, v in zip(m.states, p.initial_state, strict=True) if v},
        )
    defaults = {"plant": "fmu", "duration": s.duration, "plant_parameters": None}
    archive_file = directory / artifact_id(sha)
    view = {
        "id": name,
        "name": spec.name,
        "description": spec.description,
        "checksum": sha,
        "size_bytes": archive_file.stat().st_size if archive_file.is_file() else 0,
        "uploaded": _iso_mtime(archive_file),
        "states": [{"name": n, "unit": u} for n, u in zip(m.states, m.state_units, strict=True)],
        "inputs": [{"name": n, "unit": u} for n, u in zip(m.inputs, m.input_units, strict=True)],
        "control_period": s.control_period,
        "duration": s.duration,
        "baseline_intervals": s.baseline_intervals,
        "baseline_horizon": s.control_period * s.baseline_intervals,
        "n_runs": len(s.initial_states),
        "reference": s.reference_file or "constant",
        "plant": plant,
        "search": None if spec.search is None else {k: list(v) for k, v in spec.search.items()},
        "options": {k: defaults[k] for k in option_names(spec)},
        "files": sorted(f.relative_to(root).as_posix() for f in root.rglob("*") if f.is_file()),
        "links": {"self": problem_path(name), "studies": "/studies"},
    }
    with _VIEWS_LOCK:
        _VIEWS[sha] = view
    return view


def problem_refs(state: Any, scenarios: Any) -> dict[str, dict[str, Any]]:
    """``{id: {"name", "links"}}`` of the problem packages among ``scenarios`` (a study's),
    their names read statically from the artifact store of the app ``state``."""
    refs: dict[str, dict[str, Any]] = {}
    for scenario in scenarios or ():
        if not is_package_ref(scenario):
            continue
        name: str | None = None
        try:
            store = open_artifacts(state)
            fetch(store, scenario)  # into this process's cache: unpacked, nothing loaded
            name = static_spec(scenario).name
        except (UnknownScenarioError, PackageError, OSError) as exc:
            logger.warning("problem package %s not read: %s", scenario[:20], exc)
        refs[scenario] = {"name": name, "links": {"self": problem_path(scenario)}}
    return refs


def _directory(state: Any) -> Path:
    open_artifacts(state)
    return Path(state.artifacts_dir)


# ---- routes -------------------------------------------------------------------------------


def _publish(store: Any, directory: Path, data: bytes) -> tuple[dict[str, Any], bool]:
    """Check, store and describe the package zip ``data``; whether it is new."""
    from ocptune.sim.problems import install_archive, installed, validate_static

    try:
        validate_static(data)  # before anything is written
        name = install_archive(data)  # the canonical name, by the unpacked files
        root = installed(sha_of(name))
        assert root is not None
        new = not stored(store, name)
        publish(store, root)
    except PackageError as exc:
        raise package_error(exc) from None
    if new:
        logger.info("problem package %s uploaded", name)
    return problem_view(name, directory), new


@router.post(
    "",
    status_code=status.HTTP_201_CREATED,
    summary="Upload a problem package",
    dependencies=[WriteAccess],
    response_model=ProblemOut,
    responses={
        200: {"model": ProblemOut, "description": "The same package was uploaded before."},
        201: {"description": "The package is stored; a study may name its `id`."},
        **responses(401, 413, 415, 503),
        **_PACKAGE_422,
    },
    openapi_extra={
        "requestBody": {
            "required": True,
            "description": "The package as a zip archive: `ocptune.toml` at its top (or in "
            "its one top folder) and the files it names (the FMU, the model). At most the "
            "server's `OCPTUNE_MAX_PACKAGE_BYTES` (default 64 MiB).",
            "content": {"application/zip": {"schema": {"type": "string", "format": "binary"}}},
        }
    },
)
async def post_problem(request: Request, response: Response, artifacts: ArtifactsDep) -> Any:
    """Upload a problem package (`Content-Type: application/zip`): checked statically (the
    toml, the files it names, the FMU's modelDescription.xml: **this server never loads an
    uploaded FMU or runs a package's Python**), stored under its checksum in the workers'
    artifact store, and answered with its `id` (`package:<sha256>`), which a study names in
    `scenarios`. The same package again is 200 with the same id. An invalid package is a
    422 naming the file and the field, and nothing is stored."""
    media = request.headers.get("content-type", "").split(";", 1)[0].strip().lower()
    if media not in ZIP_TYPES:
        raise ApiError(
            415,
            f"A problem package is sent as a zip archive with `Content-Type: application/zip`, "
            f"not {media or 'no content type'}.",
        )
    data = await request.body()
    directory = _directory(request.app.state)
    view, new = await run_in_threadpool(_publish, artifacts, directory, data)
    response.status_code = status.HTTP_201_CREATED if new else status.HTTP_200_OK
    response.headers["Location"] = problem_path(view["id"])
    return ProblemOut.model_validate(view)


@router.get(
    "",
    summary="The uploaded problem packages",
    dependencies=[ReadAccess],
    responses=responses(401, 503),
)
def get_problems(
    request: Request,
    artifacts: ArtifactsDep,
    offset: Annotated[int, Query(ge=0)] = 0,
    limit: Annotated[int, Query(ge=1, le=MAX_LIMIT)] = DEFAULT_LIMIT,
) -> ProblemList:
    """The packages in the artifact store, oldest upload first, `limit` (at most 500,
    default 100) from `offset` on; `links.next` is the next page (null on the last)."""
    directory = _directory(request.app.state)
    found = []
    for entry in directory.iterdir():
        match = _ARTIFACT.fullmatch(entry.name)
        if match and entry.is_file():
            found.append((entry.stat().st_mtime, match.group(1)))
    found.sort()
    page = found[offset : offset + limit]
    views = []
    for _, sha in page:
        name = PACKAGE_PREFIX + sha
        fetch(artifacts, name)
        views.append(problem_view(name, directory))
    nxt = offset + limit
    return ProblemList.model_validate(
        {
            "total": len(found),
            "offset": offset,
            "limit": limit,
            "problems": views,
            "links": {
                "self": f"/problems?offset={offset}&limit={limit}",
                "next": f"/problems?offset={nxt}&limit={limit}" if nxt < len(found) else None,
            },
        }
    )


@router.get(
    "/{id}",
    summary="One uploaded problem package",
    dependencies=[ReadAccess],
    responses=responses(401, 404, 503),
)
def get_problem(id: str, request: Request, artifacts: ArtifactsDep) -> ProblemOut:
    """The package `id` (`package:<sha256>`, or the bare sha256) as its static check read
    it: states, inputs, timing, the plant's FMU and mapping, the scenario options."""
    name = id if id.startswith(PACKAGE_PREFIX) else PACKAGE_PREFIX + id
    if not is_package_ref(name) or not stored(artifacts, name):
        raise ApiError(
            404,
            f"No problem package {id!r} on this server: upload it with POST /problems (the "
            "answer's `id` names it).",
        )
    try:
        fetch(artifacts, name)
    except UnknownScenarioError as exc:  # the artifact is damaged
        raise ApiError(404, str(exc)) from None
    return ProblemOut.model_validate(problem_view(name, _directory(request.app.state)))
