"""``/studies/{name}/pareto``: the Pareto front in words and the recommended trial."""

from __future__ import annotations

from typing import Annotated, Any

import optuna
from fastapi import APIRouter, Query, Response

from ocptune.service.api.deps import CacheDep, ReadAccess, StorageDep
from ocptune.service.api.errors import responses
from ocptune.service.api.models import ParetoOut
from ocptune.service.api.routers._common import finite, study_id, study_links

router = APIRouter(prefix="/studies/{name}", tags=["pareto"])


def load(storage: optuna.storages.RDBStorage, name: str) -> optuna.Study:
    """The study, for reading (a random sampler: nothing is sampled here)."""
    study_id(storage, name)  # 404 for an unknown name
    return optuna.load_study(
        study_name=name, storage=storage, sampler=optuna.samplers.RandomSampler()
    )


@router.get(
    "/pareto",
    summary="The Pareto front and the recommended trial",
    dependencies=[ReadAccess],
    response_model=ParetoOut,
    responses=responses(401, 404, 503),
)
def get_pareto(
    name: str,
    storage: StorageDep,
    cache: CacheDep,
    budget: Annotated[
        float,
        Query(
            gt=0,
            allow_inf_nan=False,
            description="real-time budget on J1 (1: not slower than the baseline)",
        ),
    ] = 1.0,
) -> Response:
    """The Pareto-optimal completed trials by increasing J1, each configuration also in
    words ("multiple shooting, 3 intervals: 0.6 s, 1.5 s, 2.5 s"), and the recommended
    one: the lowest J2 among the trials with J1 ≤ `budget`, else the knee of the front
    (the rule of `ocptune report`)."""

    def render(front: dict[str, Any]) -> bytes:
        out = ParetoOut.model_validate({**finite(front), "links": study_links(name)})
        return out.model_dump_json().encode()

    body = cache.pareto(storage, name, budget, render)
    return Response(body, media_type="application/json")
