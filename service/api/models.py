"""The API's request and response bodies (pydantic).

One source of truth for a study's spec: :class:`StudyCreate` takes the fields of
:class:`tuner.StudySpec` with the spec's own defaults (those of ``ocptune tune``) and only
their JSON types (strict: ``"3"`` is not an integer); :meth:`StudyCreate.to_spec` builds
the ``StudySpec``, whose own checks (ranges, names, the space) are the constraints — their
errors become 422 at the field they name (:func:`errors.spec_error`).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator
from pydantic_core import PydanticCustomError

from ocptune.tuner import SearchSpace, StudySpec
from ocptune.tuner.lifecycle import STATES
from ocptune.tuner.space import derive_space

__all__ = [
    "Configuration",
    "DeletedOut",
    "Links",
    "PackageErrorResponse",
    "ParetoOut",
    "ProblemList",
    "ProblemOut",
    "ProblemRef",
    "SpaceIn",
    "StudyCreate",
    "StudyCreated",
    "StudyList",
    "StudyOut",
    "TrialOut",
    "TrialPage",
]

_SPEC = StudySpec()
_SPACE = SearchSpace()
#: a study name: what fits in a URL path segment and a file name
NAME_PATTERN = r"^[A-Za-z0-9][A-Za-z0-9._-]{0,127}$"
TRIAL_STATES = ("complete", "pruned", "running", "waiting", "fail")


class _In(BaseModel):
    # strict: "3" is no integer; no NaN or infinity (JSON has none, and a spec holds none)
    model_config = ConfigDict(extra="forbid", strict=True, allow_inf_nan=False)


class SpaceIn(_In):
    """The search space (:class:`tuner.SearchSpace`); every field defaults as in ``tune``."""

    nodes: list[int] = Field(default=list(_SPACE.nodes), description="N_l values searched")
    intervals: list[int] = Field(default=list(_SPACE.intervals), description="[min, max] of N_int")
    length_bounds: list[float] | None = Field(
        default=None,
        description="[min, max] interval length [s]; null: derived from the scenarios, "
        "[Δt, 5 T_b] with T_b the baseline's horizon (the OOS servicer: "
        f"{list(_SPACE.length_bounds)}, the seed's), or a problem package's own",
    )
    horizon_bounds: list[float] | None = Field(
        default=None,
        description="[min, max] horizon T [s]; null: derived from the scenarios, "
        f"[T_b/2, 8 T_b] (the OOS servicer: {list(_SPACE.horizon_bounds)})",
    )
    solvers: list[str] | None = Field(
        default=None, description="solvers searched (null: the spec's `solver` only)"
    )

    def to_space(
        self, scenarios: Sequence[str], options: Mapping[str, Mapping[str, Any]]
    ) -> SearchSpace:
        """The space, its bounds not given derived from ``scenarios``
        (:func:`tuner.space.derive_space`)."""
        given: dict[str, Any] = {
            "nodes": tuple(self.nodes),
            "intervals": tuple(self.intervals),
            "solvers": None if self.solvers is None else tuple(self.solvers),
        }
        for key in ("length_bounds", "horizon_bounds"):
            value = getattr(self, key)
            if value is not None:
                given[key] = tuple(value)
        return derive_space(scenarios, options, given)


class Configuration(_In):
    """A grid evaluated first (before the sampler's): N_l and either the borders [s] from 0
    or the lengths [s]; ``solver`` if the space searches solvers."""

    n_nodes: int
    borders: list[float] | None = None
    lengths: list[float] | None = None
    solver: str | None = None

    def as_mapping(self) -> dict[str, Any]:
        return self.model_dump(exclude_none=True)


#: the deepest ``scenario_options`` a study may give: scenario -> option -> a list of lists
_MAX_OPTION_DEPTH = 8


def nesting_depth(value: Any, limit: int = _MAX_OPTION_DEPTH + 1) -> int:
    """How deep ``value`` nests (0: a scalar), counted no further than ``limit``, iteratively
    (a recursion would itself hit Python's limit on the input it must refuse)."""
    deepest = 0
    stack = [(value, 0)]
    while stack:
        item, level = stack.pop()
        if isinstance(item, dict | list | tuple):
            level += 1
            deepest = max(deepest, level)
            if deepest > limit:
                return deepest
            stack.extend((v, level) for v in (item.values() if isinstance(item, dict) else item))
    return deepest


class StudyCreate(_In):
    """A study to create: its name and the fields of ``tuner.StudySpec``.

    Example: ``{"name": "quick", "scenarios": ["pendulum1"], "sim_time": 0.3,
    "n_trials": 20}``; every field but ``name`` defaults as in ``ocptune tune``.
    """

    model_config = ConfigDict(
        extra="forbid",
        strict=True,
        allow_inf_nan=False,
        json_schema_extra={
            "examples": [
                {
                    "name": "quick",
                    "scenarios": ["pendulum1"],
                    "sim_time": 0.3,
                    "space": {"nodes": [1, 2], "intervals": [1, 3]},
                    "n_trials": 20,
                    "enqueue": [{"n_nodes": 1, "borders": [0, 0.2, 0.6, 1.2]}],
                }
            ]
        },
    )

    name: str = Field(pattern=NAME_PATTERN, description="new in the storage; 409 if taken")
    scenarios: list[str] = Field(
        default=list(_SPEC.scenarios),
        description="registered scenarios (e.g. pendulum1) or uploaded problem packages by "
        "the id `POST /problems` answered (package:<sha256>)",
    )
    scenario_options: dict[str, dict[str, Any]] = Field(
        default_factory=dict, description='per scenario, e.g. {"oos_tracking": {"plant": "rk4"}}'
    )
    sim_time: float | None = Field(default=_SPEC.sim_time, description="[s] of each scenario")
    space: SpaceIn = Field(default_factory=SpaceIn)
    method: str = _SPEC.method
    solver: str = _SPEC.solver
    max_iter: int = Field(default=_SPEC.max_iter, description="solver iterations per MPC step")
    clock: Literal["cpu", "wall", "calibrated"] = _SPEC.clock  # type: ignore[assignment]
    n_trials: int = Field(default=_SPEC.n_trials, description="the budget of evaluated trials")
    seed: int = _SPEC.seed
    max_failure_share: float = _SPEC.max_failure_share
    max_check_violation: float = _SPEC.max_check_violation
    n1_as_shooting: bool = _SPEC.n1_as_shooting
    jit: bool | str = Field(
        default=_SPEC.jit,
        description='true, false or "auto": compile the NLPs (where the worker finds a C compiler)',
    )
    stop_early: bool = Field(
        default=_SPEC.stop_early,
        description="end an infeasible candidate's closed loop at the step that decides it",
    )
    constraints: bool = Field(
        default=_SPEC.constraints,
        description="complete an infeasible candidate with its constraint values (fallback "
        "share, plant-check violation; <= 0 feasible) for the sampler to learn from, instead "
        "of pruning it",
    )
    short_time: float | None = Field(
        default=_SPEC.short_time,
        description="[s] multi-fidelity: stop a candidate after its first seconds if a "
        "front trial's first seconds dominate it by short_margin (shorter than sim_time)",
    )
    short_margin: float = Field(
        default=_SPEC.short_margin,
        description="the margin of short_time's rule: the front's short-run objectives × "
        "(1 + short_margin)",
    )
    enqueue: list[Configuration] = Field(
        default_factory=list, description="configurations evaluated first, in this order"
    )

    @field_validator("scenario_options", mode="before")
    @classmethod
    def _shallow_options(cls, value: Any) -> Any:
        # a scenario option is a number, a string or a short list; 900 levels of nesting
        # failed with "Maximum serialization depth exceeded" as a 500 (issue 26, item 8)
        if nesting_depth(value) > _MAX_OPTION_DEPTH:
            raise PydanticCustomError(
                "too_deep",
                "nests more than {limit} levels deep (options are numbers, strings or lists)",
                {"limit": _MAX_OPTION_DEPTH},
            )
        return value

    @field_validator("jit", mode="before")
    @classmethod
    def _jit_value(cls, value: Any) -> Any:
        # one error at the field, not one per member of the union; 1 is not true
        if value is True or value is False or value == "auto":
            return value
        raise PydanticCustomError(
            "jit_value", 'must be true, false or "auto", but got {value}', {"value": repr(value)}
        )

    def spec_fields(self) -> list[str]:
        """Every field an error may name: the spec's and ``space.<field>``."""
        return [*type(self).model_fields, *(f"space.{f}" for f in SpaceIn.model_fields)]

    def to_spec(self) -> StudySpec:
        """The ``StudySpec`` (raises the spec's own errors)."""
        fields = self.model_dump(exclude={"name", "space", "enqueue"})
        fields["scenarios"] = tuple(fields["scenarios"])
        spec = StudySpec(**fields)  # the scenarios and their options checked first
        return dataclasses.replace(
            spec, space=self.space.to_space(spec.scenarios, spec.scenario_options)
        )


class Links(BaseModel):
    """Where to read more (paths of this API)."""

    model_config = ConfigDict(extra="allow")

    self: str


class StudyCreated(BaseModel):
    name: str
    id: int = Field(description="the storage's study id")
    state: str
    message: str
    links: dict[str, str]


class ProblemRef(BaseModel):
    """A problem package a study names: its own name and where to read it."""

    name: str | None = Field(description="the package's name (null: not in the artifact store)")
    links: dict[str, str]


class Worker(BaseModel):
    name: str = Field(description="host:pid")
    last_seen: str
    seconds_ago: float
    running: list[int]
    trials: int


class StudyOut(BaseModel):
    """A study's status (:class:`tuner.lifecycle.StudyStatus`)."""

    name: str
    state: Literal[STATES]  # type: ignore[valid-type]
    message: str
    counts: dict[str, int] = Field(description="complete, pruned, running, waiting, failed")
    budget: int
    done: int = Field(description="complete + pruned, never above the budget")
    baseline: dict[str, Any] | None = Field(description="per scenario; null while waiting")
    baseline_by: str | None
    control_period: float | None = Field(description="Δt [s]")
    spec: dict[str, Any]
    created: str | None
    updated: str | None
    workers: list[Worker]
    problems: dict[str, ProblemRef] = Field(
        default_factory=dict, description="each problem package of `spec.scenarios`, by its id"
    )
    links: dict[str, str]


class StudyList(BaseModel):
    studies: list[StudyOut]


class TrialOut(BaseModel):
    """A trial: its grid, objectives, per-scenario metrics, reason, artifact links."""

    number: int
    state: Literal[TRIAL_STATES]  # type: ignore[valid-type]
    values: dict[str, float] | None = Field(description="J1, J2 (complete trials)")
    params: dict[str, Any] = Field(
        description="as sampled (horizon and shares); of a waiting trial, those enqueued"
    )
    n_nodes: int | None
    n_intervals: int | None
    borders: list[float] | None = Field(description="[s], from 0")
    lengths: list[float] | None = Field(description="[s]")
    horizon: float | None = Field(description="T [s]")
    description: str | None = Field(description="the configuration in words")
    reason: str | None = Field(
        description="why it was pruned or failed, or (a study with constraints) why a "
        "complete trial is infeasible"
    )
    constraints: dict[str, float] | None = Field(
        default=None,
        description="a study with constraints: the values the sampler read, by name "
        "(fallback_share, check_violation; each <= 0 when feasible)",
    )
    worker: str | None
    started: str | None
    completed: str | None
    duration_s: float | None
    metrics: dict[str, dict[str, Any]] = Field(description="per scenario")
    attrs: dict[str, Any] = Field(description="the other user attrs (ratios, J1_study, ...)")
    artifacts: dict[str, str] = Field(description="scenario -> trajectory file (.npz) link")
    problems: dict[str, ProblemRef] = Field(
        default_factory=dict, description="each problem package of the study, by its id"
    )
    links: dict[str, str]


class TrialPage(BaseModel):
    study: str
    state: str | None
    total: int = Field(description="trials in the study (of that state)")
    offset: int
    limit: int
    trials: list[TrialOut]
    links: dict[str, str | None]


class ParetoTrialOut(BaseModel):
    number: int
    n_nodes: int
    n_intervals: int
    borders: list[float]
    lengths: list[float]
    horizon: float
    J1: float
    J2: float
    J1_study: float | None
    description: str
    q95_ms: dict[str, float] = Field(
        default_factory=dict,
        description="per scenario the trial's own 95 % solve-time quantile [ms] (J1 is "
        "relative to its worker's baseline: not J1 × a baseline)",
    )


class RecommendationOut(BaseModel):
    trial: ParetoTrialOut
    rule: Literal["budget", "knee"]
    budget: float
    reason: str


class ParetoOut(BaseModel):
    """The Pareto-optimal trials (by increasing J1) and the recommended one."""

    study: str
    budget: float = Field(description="the real-time budget on J1 of the recommendation")
    trials: list[ParetoTrialOut]
    recommended: RecommendationOut | None
    links: dict[str, str]


class DeletedOut(BaseModel):
    name: str
    trials: int
    running: list[int]
    artifacts_removed: int
    artifacts_missing: int


class FigureList(BaseModel):
    study: str
    figures: dict[str, str] = Field(description="figure name -> PNG link")


# ---- problem packages ---------------------------------------------------------------------


class VariableOut(BaseModel):
    name: str
    unit: str


class PlantOut(BaseModel):
    """A package's plant: its FMU (file, model name, FMI version, variable mapping) or the
    prediction model integrated by RK4 (``kind = "model"``)."""

    kind: Literal["fmu", "model"]
    fmu: str | None = Field(description="the FMU file in the package")
    model_name: str | None = Field(description="the FMU's modelName (its modelDescription.xml)")
    fmi_version: str | None
    inputs: dict[str, str] = Field(description="model input -> FMU input variable")
    outputs: dict[str, str] = Field(description="model state -> FMU output read as measured")
    initial_state: dict[str, str] = Field(description="model state -> FMU variable set to x0")
    parameters: dict[str, Any]
    start: dict[str, Any]
    substeps: int = Field(description="doStep calls (RK4 steps) per control period")
    choices: list[str] = Field(description="values of the scenario option `plant`")


class ProblemOut(BaseModel):
    """An uploaded problem package, as its static check read it (toml and the FMU's
    modelDescription.xml: nothing of it was run)."""

    id: str = Field(description="package:<sha256>: the name a study's `scenarios` give it")
    name: str
    description: str
    checksum: str = Field(description="sha256 of the package's canonical archive")
    size_bytes: int = Field(description="of the stored canonical archive")
    uploaded: str | None
    states: list[VariableOut]
    inputs: list[VariableOut]
    control_period: float = Field(description="Δt [s]")
    duration: float = Field(description="[s] of each run")
    baseline_intervals: int
    baseline_horizon: float = Field(description="T_b [s]: baseline_intervals Δt")
    n_runs: int = Field(description="initial states, one closed-loop run each")
    reference: str = Field(description='"constant" or the reference table\'s file')
    plant: PlantOut
    search: dict[str, list[float]] | None = Field(description="the package's own space bounds")
    options: dict[str, Any] = Field(
        description="the scenario options a study may give it (`scenario_options`), defaults"
    )
    files: list[str]
    links: dict[str, str]


class ProblemList(BaseModel):
    total: int
    offset: int
    limit: int
    problems: list[ProblemOut]
    links: dict[str, str | None]


class PackageErrorContext(BaseModel):
    file: str = Field(description="the package's file, e.g. ocptune.toml")
    field: str = Field(description='the field in it, e.g. "[plant.outputs] theta"')


class PackageErrorItem(BaseModel):
    loc: list[str | int]
    msg: str
    type: str
    ctx: PackageErrorContext | None = None


class PackageErrorResponse(BaseModel):
    """422 of ``POST /problems``: what is wrong with the package, naming file and field."""

    detail: list[PackageErrorItem]
