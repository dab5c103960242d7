"""Creating and loading ocptune studies (Optuna, multi-objective TPE).

Layout of what a study stores:

* study user attrs: ``ocptune_spec`` (``StudySpec.as_dict()``), ``baseline`` (per scenario
  the baseline's figures, measured once by whoever created the study), ``control_period``.
* trial params: ``n_nodes``, ``n_intervals``, ``horizon_k{N_int}`` [s] and
  ``share_k{N_int}_{i}`` (:mod:`tuner.space`; and ``solver``).
* trial values: ``(J1, J2)``; trial user attrs: :attr:`tuner.objective.Evaluation.attrs`
  (per-scenario metrics under the scenario's name, ``J1_study``, ``borders``, ...) and, for a
  pruned trial, ``prune_reason``.

The schema and the study are created once, before any worker starts (concurrent first-time
creation races, optuna#1092); workers only load.
"""

from __future__ import annotations

import json
import logging
import os
import warnings
from collections.abc import Mapping
from typing import Any

import optuna

from ocptune.storage import make_storage
from ocptune.tuner.errors import InvalidStudySpecError
from ocptune.tuner.objective import Evaluator
from ocptune.tuner.spec import StudySpec

__all__ = ["create_study", "load_study", "make_sampler", "spec_from_attrs", "study_spec"]

logger = logging.getLogger(__name__)

SPEC_ATTR = "ocptune_spec"
BASELINE_ATTR = "baseline"
PERIOD_ATTR = "control_period"


def make_sampler(seed: int) -> optuna.samplers.TPESampler:
    """Multi-objective TPE over a conditional space (seed 5.2).

    ``multivariate`` must be set explicitly: for several objectives Optuna 5 defaults it to
    False. ``group`` models each interval count's horizon and shares jointly;
    ``constant_liar`` keeps concurrent workers from sampling the same point.
    """
    with warnings.catch_warnings():  # `group` and `constant_liar` are "experimental"
        warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)
        return optuna.samplers.TPESampler(
            multivariate=True, group=True, constant_liar=True, seed=seed
        )


def create_study(
    name: str, storage: Any, spec: StudySpec, *, evaluator: Evaluator | None = None
) -> optuna.Study:
    """Create the study, run the baseline once and store it with the spec.

    Raises :class:`~tuner.errors.InvalidStudySpecError` if a study of that name exists.
    """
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
    try:
        with warnings.catch_warnings():  # set_metric_names is "experimental"
            warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)
            study.set_metric_names(["J1 solve-time ratio", "J2 cost ratio"])
        study.set_user_attr(SPEC_ATTR, spec.as_dict())
        study.set_user_attr(PERIOD_ATTR, period)
        logger.info("study %s: measuring the baseline on %s", name, ", ".join(spec.scenarios))
        baseline = _jsonable(evaluator.run_baseline())
        study.set_user_attr(BASELINE_ATTR, baseline)
    except BaseException:
        # a failed creation (a plant that does not start, an interrupt) leaves no study
        # behind: a half-made one would hold a spec but no baseline
        logger.info("study %s: creation failed; deleting it", name)
        try:
            optuna.delete_study(study_name=name, storage=storage)
        except Exception:
            logger.warning("study %s: could not delete the half-made study", name, exc_info=True)
        raise
    evaluator.set_local_baseline(baseline)  # measured on this machine: no second run
    return study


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
        raise InvalidStudySpecError(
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
