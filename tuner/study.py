"""Creating and loading ocptune studies (Optuna, multi-objective TPE).

Layout of what a study stores:

* study user attrs: ``ocptune_spec`` (``StudySpec.as_dict()``), ``baseline`` (per scenario
  the baseline's figures, measured once: by whoever created the study, or — a study created
  with ``measure_baseline=False`` — by the first worker that takes it), ``control_period``
  [s], ``ocptune_state`` (``"running"``, ``"paused"`` or ``"stopped"``, see
  :mod:`tuner.lifecycle`), ``ocptune_created`` and ``ocptune_state_changed`` (ISO 8601,
  UTC) and ``ocptune_baseline_by`` (who measured the baseline, ``host:pid``; while a worker
  is awaited: :data:`BASELINE_BY_WORKER`).
* trial params: ``n_nodes``, ``n_intervals``, ``horizon_k{N_int}`` [s] and
  ``share_k{N_int}_{i}`` (:mod:`tuner.space`; and ``solver``).
* trial values: ``(J1, J2)``; trial user attrs: :attr:`tuner.objective.Evaluation.attrs`
  (per-scenario metrics under the scenario's name, ``J1_study``, ``borders``, ...) and, for a
  pruned trial, ``prune_reason``.
* in a study with constraints (:func:`tuner.objective.uses_constraints`): trial user attr
  ``constraint`` (:data:`tuner.objective.CONSTRAINT_NAMES`, each <= 0 feasible) and, if it
  is violated, ``infeasible_reason``; the worker stores the values as Optuna's constraints
  by name before it tells the trial (:func:`set_trial_constraints`), which is what TPE,
  NSGA-II, the GP sampler and ``study.best_trials`` read (``trial.constraints``). A study
  created without constraints has neither.

The schema and the study are created once, before any worker starts (concurrent first-time
creation races, optuna#1092); workers only load. A study created to wait for a worker
(``measure_baseline=False``) writes its spec last: a worker that lists the storage sees it
only once everything else is stored.
"""

from __future__ import annotations

import itertools
import json
import logging
import math
import os
import socket
import warnings
from collections.abc import Mapping, Sequence
from datetime import UTC, datetime
from typing import Any

import optuna

from ocptune.storage import make_storage
from ocptune.tuner.errors import InvalidOptionError, InvalidStudySpecError, UnknownStudyError
from ocptune.tuner.objective import CONSTRAINT_NAMES, Evaluator
from ocptune.tuner.space import SearchSpace, scenario_timing
from ocptune.tuner.spec import StudySpec

__all__ = [
    "STORED_STATES",
    "configuration_params",
    "create_study",
    "load_study",
    "make_sampler",
    "now_iso",
    "set_trial_constraints",
    "spec_from_attrs",
    "stored_state",
    "study_spec",
    "worker_name",
]

logger = logging.getLogger(__name__)

SPEC_ATTR = "ocptune_spec"
BASELINE_ATTR = "baseline"
PERIOD_ATTR = "control_period"
STATE_ATTR = "ocptune_state"
CREATED_ATTR = "ocptune_created"
STATE_CHANGED_ATTR = "ocptune_state_changed"
BASELINE_BY_ATTR = "ocptune_baseline_by"
#: ``ocptune_baseline_by`` of a study whose baseline the first worker measures
BASELINE_BY_WORKER = "the first worker"
#: states stored in ``ocptune_state``; ``waiting`` and ``done`` are derived (tuner.lifecycle)
STORED_STATES = ("running", "paused", "stopped")


def set_trial_constraints(trial: optuna.Trial, values: Sequence[float]) -> None:
    """Store a candidate's constraint values (its ``constraint`` attr, in the order of
    :data:`tuner.objective.CONSTRAINT_NAMES`, each <= 0 feasible) as Optuna's
    constraints by name (``Trial.set_constraint``), before the trial is told.

    TPE, NSGA-II and the GP sampler read them back as ``trial.constraints`` and split
    infeasible trials from feasible ones by their violation; a trial without them (a
    PRUNED one, or any trial of a study without constraints) has none. Optuna 5 replaced
    the samplers' ``constraints_func`` by this (removal planned for Optuna 7); studies
    stored with it (values as a list, keys ``"0"``, ``"1"``) read the same
    (:func:`tuner.report.named_constraints`). A value set already is kept (a retry
    across an outage sets it again: Optuna keeps the first and warns, which is dropped).
    """
    if len(values) != len(CONSTRAINT_NAMES):
        raise InvalidOptionError(
            f"expected {len(CONSTRAINT_NAMES)} constraint values {CONSTRAINT_NAMES}, got {values!r}"
        )
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # "already set": a retried call
        for name, value in zip(CONSTRAINT_NAMES, values, strict=True):
            trial.set_constraint(name, float(value))


def make_sampler(seed: int) -> optuna.samplers.TPESampler:
    """The study's sampler: multi-objective TPE (seed 5.2) with Optuna's defaults and
    ``constant_liar``, which keeps concurrent workers from sampling the same point (it acts
    only on RUNNING trials: one worker samples exactly as ``TPESampler(seed=seed)``).

    Independent, not multivariate and grouped TPE (the default before issue 14):
    ``bench/bench_sampler.py`` on the OOS scenarios (30 s, 5 seeds; bench/README.md
    "Samplers") found Optuna's default TPE at 98.5 % of the union front's hypervolume after
    100 trials (a replicate of it 99.3 %), above the multivariate grouped TPE in 5 of 5 seeds
    (95.1 %; 98.6 % only after 600 trials). In a study with constraints the trials carry them
    (:func:`set_trial_constraints`) and the sampler reads them from there.
    """
    with warnings.catch_warnings():  # `constant_liar` was "experimental" before Optuna 5.1
        warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)
        return optuna.samplers.TPESampler(seed=seed, constant_liar=True)


def create_study(
    name: str,
    storage: Any,
    spec: StudySpec,
    *,
    evaluator: Evaluator | None = None,
    measure_baseline: bool = True,
    enqueue: Sequence[Mapping[str, Any]] = (),
) -> optuna.Study:
    """Create study ``name`` with its spec; measure its baseline here, or leave it to a worker.

    Parameters
    ----------
    name : str
        Study name, new in ``storage``.
    storage : str or optuna storage
        Where the study goes (a URL or an ``RDBStorage``).
    spec : StudySpec
        What the study optimises.
    evaluator : Evaluator or None
        The evaluator that measures the baseline (default: a new one of ``spec``).
    measure_baseline : bool
        True (``ocptune tune``): run the baseline here, once, and store it. False (an HTTP
        API, which never simulates): store the study without a baseline, marked
        ``ocptune_baseline_by = BASELINE_BY_WORKER``; its state reads ``waiting`` until the
        first worker that takes it measures the baseline (:func:`tuner.worker.run_worker`).
        Nothing is simulated then; the scenarios' control periods are read
        (:func:`tuner.space.scenario_timing`: a problem package's from its toml, without
        loading its model, its Python or its FMU).
    enqueue : sequence of mappings
        Configurations evaluated first, in this order, each
        ``{"n_nodes": 1, "borders": [0, 0.6, 2.1, 4.6]}`` (borders [s], from 0) or
        ``{"n_nodes": 1, "lengths": [0.6, 1.5, 2.5]}`` (lengths [s]), with ``"solver"`` if
        the space searches solvers (:func:`configuration_params`). They are WAITING trials
        and take budget like any other trial.

    Raises
    ------
    InvalidStudySpecError
        A study of that name exists; the scenarios do not share one control period; the
        space or ``sim_time`` does not fit it; a configuration of ``enqueue`` is outside
        the space (the message names it) or there are more than ``spec.n_trials``.
    """
    if evaluator is None and not measure_baseline:
        # nothing is simulated here: the control periods are all it needs of the scenarios
        # (a problem package's read statically: its model, Python and FMU are not loaded)
        periods = {scenario_timing(n, o).control_period for n, o in spec.options_of.items()}
    else:
        evaluator = evaluator or Evaluator(spec)
        periods = {s.control_period for s in evaluator.scenarios.values()}
    if len(periods) != 1:
        raise InvalidStudySpecError(
            f"All scenarios of a study must share one control period, but got {sorted(periods)}."
        )
    period = periods.pop()
    spec.space.check(period)
    if spec.sim_time is not None and spec.sim_time < 2 * period - 1e-9:
        raise InvalidStudySpecError(
            f"`sim_time >= 2 control periods` must hold ({2 * period:g} s here), but got "
            f"sim_time={spec.sim_time:g} s: the first solve of a run is cold and not counted "
            "in the solve-time quantiles, so a run needs a second one."
        )
    if isinstance(enqueue, Mapping | str):
        raise InvalidStudySpecError(
            f"`enqueue` must be a sequence of configurations, but got {enqueue!r}."
        )
    enqueued = [
        configuration_params(spec.space, period, config, where=f"enqueue[{i}]")
        for i, config in enumerate(enqueue)
    ]
    if len(enqueued) > spec.n_trials:
        raise InvalidStudySpecError(
            f"`len(enqueue) <= n_trials` must hold (enqueued trials take budget), but got "
            f"{len(enqueued)} configurations for n_trials={spec.n_trials}."
        )
    try:
        study = optuna.create_study(
            study_name=name,
            storage=storage,
            sampler=make_sampler(spec.seed),
            directions=["minimize", "minimize"],
            load_if_exists=False,
        )
    except optuna.exceptions.DuplicatedStudyError:
        raise InvalidStudySpecError(
            f"A study named {name!r} exists already in this storage; join it with "
            "`ocptune worker`, or choose another name."
        ) from None
    baseline: dict[str, dict[str, Any]] | None = None
    try:
        with warnings.catch_warnings():  # set_metric_names is "experimental"
            warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)
            study.set_metric_names(["J1 solve-time ratio", "J2 cost ratio"])
        created = now_iso()
        study.set_user_attr(STATE_ATTR, "running")
        study.set_user_attr(CREATED_ATTR, created)
        study.set_user_attr(STATE_CHANGED_ATTR, created)
        study.set_user_attr(PERIOD_ATTR, period)
        if measure_baseline:
            assert evaluator is not None
            study.set_user_attr(SPEC_ATTR, spec.as_dict())
            logger.info("study %s: measuring the baseline on %s", name, ", ".join(spec.scenarios))
            baseline = _jsonable(evaluator.run_baseline())
            study.set_user_attr(BASELINE_ATTR, baseline)
            study.set_user_attr(BASELINE_BY_ATTR, worker_name())
        else:
            study.set_user_attr(BASELINE_BY_ATTR, BASELINE_BY_WORKER)
        for params in enqueued:
            study.enqueue_trial(params)
        if not measure_baseline:
            study.set_user_attr(SPEC_ATTR, spec.as_dict())  # last: now workers see it
            logger.info("study %s: created; its baseline is measured by a worker", name)
    except BaseException:
        # a failed creation (a plant that does not start, an interrupt) leaves no study
        # behind: a half-made one would hold a spec but no baseline
        logger.info("study %s: creation failed; deleting it", name)
        try:
            optuna.delete_study(study_name=name, storage=storage)
        except Exception:
            logger.warning("study %s: could not delete the half-made study", name, exc_info=True)
        raise
    if baseline is not None and evaluator is not None:
        evaluator.set_local_baseline(baseline)  # measured on this machine: no second run
    return study


def configuration_params(
    space: SearchSpace,
    control_period: float,
    configuration: Mapping[str, Any],
    *,
    where: str = "configuration",
) -> dict[str, Any]:
    """The trial parameters of one configuration given in seconds (for ``enqueue_trial``).

    Parameters
    ----------
    space : SearchSpace
        The study's space.
    control_period : float
        Δt [s] of the study's scenarios.
    configuration : mapping
        ``n_nodes`` (N_l) and either ``borders`` (shape (N_int + 1,) [s], from 0,
        increasing) or ``lengths`` (shape (N_int,) [s]); ``solver`` if the space searches
        solvers, else not.
    where : str
        How messages name the configuration (e.g. ``"enqueue[2]"``).

    Raises
    ------
    InvalidStudySpecError
        The configuration is malformed or outside the space; the message names it and
        the bound it violates.
    """

    def bad(reason: str) -> InvalidStudySpecError:
        return InvalidStudySpecError(
            f"`{where}` {_shorten(repr(configuration), 200)} is not a configuration of the "
            f"study's search space: {reason.rstrip('.')}."
        )

    if not isinstance(configuration, Mapping):
        raise bad("it must map 'n_nodes' and 'borders' (or 'lengths') to values")
    unknown = sorted(set(configuration) - {"n_nodes", "borders", "lengths", "solver"})
    if unknown:
        raise bad(f"unknown keys {unknown}; valid keys: n_nodes, borders or lengths, solver")
    n_nodes = configuration.get("n_nodes")
    if isinstance(n_nodes, bool) or not isinstance(n_nodes, int):
        raise bad(f"'n_nodes' must be an integer N_l, but got {n_nodes!r}")
    if ("borders" in configuration) == ("lengths" in configuration):
        raise bad("give exactly one of 'borders' and 'lengths'")
    key = "borders" if "borders" in configuration else "lengths"
    values = configuration[key]
    if isinstance(values, str | bytes) or not isinstance(values, Sequence):
        raise bad(f"{key!r} must be a list of numbers [s], but got {values!r}")
    try:
        numbers = [float(v) for v in values]
    except (TypeError, ValueError):
        raise bad(f"{key!r} must be a list of numbers [s], but got {values!r}") from None
    if not all(math.isfinite(v) for v in numbers):
        raise bad(f"{key!r} must be finite, but got {values!r}")
    if key == "borders":
        if len(numbers) < 2 or abs(numbers[0]) > 1e-9:
            raise bad(f"'borders' must start at 0 and hold at least two values, got {values!r}")
        lengths = [b - a for a, b in itertools.pairwise(numbers)]
    else:
        lengths = numbers
    if not lengths or min(lengths) <= 0:
        raise bad(f"{key!r} must give positive interval lengths, but got {values!r}")
    solver = configuration.get("solver")
    if solver is not None and not isinstance(solver, str):
        raise bad(f"'solver' must be a solver name, but got {solver!r}")
    if space.solvers is not None and solver is None:
        raise bad(f"the space searches the solver: give 'solver', one of {list(space.solvers)}")
    try:
        return space.params_for(lengths, control_period, n_nodes=n_nodes, solver=solver)
    except InvalidStudySpecError as exc:
        raise bad(str(exc)) from None


def stored_state(attrs: Mapping[str, Any]) -> str:
    """The stored lifecycle state of a study's user attrs: one of :data:`STORED_STATES`.

    A study created before states were stored (no ``ocptune_state``) is running. Derived
    states (``waiting``, ``done``) are :func:`tuner.lifecycle.study_state`'s.
    """
    state = attrs.get(STATE_ATTR, "running")
    return state if state in STORED_STATES else "running"


def now_iso() -> str:
    """The current time, UTC, ISO 8601 to the millisecond: ``2026-12-15T10:04:05.123+00:00``."""
    return datetime.now(UTC).isoformat(timespec="milliseconds")


def worker_name() -> str:
    """``host:pid`` of this process, as trials record it in their ``worker`` attr."""
    return f"{socket.gethostname()}:{os.getpid()}"


def study_spec(study: optuna.Study) -> StudySpec:
    """The stored spec of ``study``.

    Raises :class:`~tuner.errors.InvalidStudySpecError` naming the study if it has none
    (it was not created by ocptune) or if the stored one is malformed.
    """
    return spec_from_attrs(study.study_name, study.user_attrs)


def spec_from_attrs(name: str, attrs: Mapping[str, Any]) -> StudySpec:
    """The :class:`StudySpec` stored in the user attributes ``attrs`` of study ``name``.

    The attributes are data from a database that anything can have written: every way
    they can be wrong is one :class:`~tuner.errors.InvalidStudySpecError` naming the study
    and what is wrong.
    """
    if SPEC_ATTR not in attrs:
        raise InvalidStudySpecError(
            f"Study {name!r} exists but was not created by ocptune (it has no {SPEC_ATTR!r} "
            "attribute); ocptune cannot run or analyse it. Choose another study name."
        )
    stored = attrs[SPEC_ATTR]
    try:
        return StudySpec.from_dict(stored)
    except KeyError as exc:
        reason = f"the key {exc.args[0]!r} is missing"
    except (InvalidStudySpecError, TypeError, ValueError, AttributeError) as exc:
        reason = str(exc).rstrip(".") or type(exc).__name__
    raise InvalidStudySpecError(
        f"Study {name!r} has a malformed stored spec (its {SPEC_ATTR!r} attribute is "
        f"{_shorten(repr(stored), 120)}): {_shorten(reason, 300)}. It was changed outside "
        "ocptune; restore it, or create the study anew under another name."
    )


def load_study(name: str, storage: Any, *, worker_seed: int | None = None) -> optuna.Study:
    """Load an existing ocptune study with the project's sampler.

    Every worker process needs its own sampler seed (``spec.seed + worker_seed``; default
    the process id): two workers with one seed asking at the same moment would sample the
    same point.

    Raises :class:`~tuner.errors.InvalidStudySpecError` if the storage has no study
    ``name`` (listing those it has), or the study was not created by ocptune, or its stored
    spec is malformed.
    """
    if isinstance(storage, str):
        storage = make_storage(storage)  # opens the study database, creates nothing
    try:
        study_id = storage.get_study_id_from_name(name)
    except KeyError:
        names = sorted(s.study_name for s in storage.get_all_studies())
        raise UnknownStudyError(
            f"No study named {name!r} in this storage; studies: {', '.join(names) or 'none'}. "
            "Create it with `ocptune tune`."
        ) from None
    spec = spec_from_attrs(name, storage.get_study_user_attrs(study_id))
    study = optuna.load_study(study_name=name, storage=storage, sampler=make_sampler(0))
    offset = os.getpid() if worker_seed is None else worker_seed
    # modulo: TPE's seed must lie in 0..2**32 - 1 whatever the study seed and the offset
    study.sampler = make_sampler((spec.seed + 1 + offset) % 2**32)
    return study


def _shorten(text: str, limit: int) -> str:
    return text if len(text) <= limit else f"{text[: limit - 4]} ..."


def _jsonable(value: Any) -> Any:
    return json.loads(json.dumps(value, default=float))
