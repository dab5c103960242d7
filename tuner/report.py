"""Analysis of a study along the seed's workflow (table 5.2), written as PNG, CSV and JSON.

:func:`write_report` reads a finished or running study and writes into ``out_dir``:

* ``pareto.png`` — steps 1-2 (seed fig. 5.2): J2 over J1, coloured by (N_l, N_int), the
  Pareto front highlighted; the left panel keeps only the trials that do not worsen
  tracking (``<filter scenario>_cost_ratio <= 1``, by convention the spec's first, nominal
  scenario), the right panel shows every completed trial;
* ``horizon.png`` — step 3 (fig. 5.3): J2 (Π ratio) and J1 (q95 ratio) over the horizon T;
* ``horizon_l{N_l}_int{N_int}.png`` and ``lengths_l{N_l}_int{N_int}_J2.png`` / ``_J1.png``
  — steps 4-6 (figs. 5.4-5.8) for the best (N_l, N_int) and every (N_l, N_int) with enough
  trials: the objectives over T and over the interval lengths (one interval: scatter over
  the length; two: ``len_0`` against ``len_1`` coloured by the objective; three or more:
  parallel coordinates of the absolute and the relative lengths);
* ``importances.png`` — Optuna's importances per N_int and objective of N_l, the horizon
  and the interval lengths in seconds (not of the sampled horizon and shares, see
  :mod:`tuner.space`: a copy of the trials carries the grid as parameters);
* ``pareto.csv`` — the Pareto trials (number, N_l, N_int, borders, T, J1, J2, ratios);
* ``*.html`` — Optuna's plotly figures (of the same copy), only if plotly is importable;
* ``summary.json`` — what :func:`write_report` returns.

The configuration the report recommends is ``recommended`` (:func:`recommend`, the rule
``ocptune report`` and an HTTP API's ``/pareto`` share): the COMPLETE trial with the lowest
J2 among those with J1 <= a real-time budget (default 1: not slower than the baseline),
else the knee of the Pareto front. ``best_group`` is the seed's own pick (the (N_l, N_int)
with the most Pareto trials, fig. 5.2), kept beside it: on a 600-trial study it was
N_l = 2, N_int = 3 at J1 ≈ 1.9, twice the baseline's solve time, while the budget rule
picks N_l = 1, N_int = 2, which validated as MS* at −43 %/−66 % q95 and −18 %/−23 % Π.

Only COMPLETE trials enter plots and tables; pruned and failed trials are counted, with
their reasons, in the summary. Objectives are ratios to the baseline (seed eq. 5.1), so 1
is the baseline and lower is better for both.

matplotlib (and plotly) are imported inside the functions, so ``import tuner`` stays
light; figures are drawn on an Agg canvas without touching pyplot's global backend.
"""

from __future__ import annotations

import csv
import itertools
import json
import logging
import math
import re
import warnings
from collections import Counter
from collections.abc import Callable, Iterable, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import optuna
from optuna.trial import FrozenTrial, TrialState

from ocptune.tuner.errors import AnalysisError
from ocptune.tuner.space import SearchSpace
from ocptune.tuner.study import PERIOD_ATTR, study_spec

if TYPE_CHECKING:
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure

__all__ = [
    "AnalysisError",
    "ParetoFront",
    "ParetoTrial",
    "Recommendation",
    "describe_configuration",
    "pareto_front",
    "pareto_front_of",
    "recommend",
    "write_report",
]

#: objectives, in the order of ``trial.values``
OBJECTIVES = ("J1", "J2")
_OBJECTIVE_LABELS = {
    "J1": r"$J_1$ = mean $q_{95} / q_{95,\mathrm{ref}}$ (solve time)",
    "J2": r"$J_2$ = mean $\Pi / \Pi_{\mathrm{ref}}$ (closed-loop cost)",
}
_MARKERS = {1: "o", 2: "s", 3: "^", 4: "D"}  # by N_l
_GROUP_TEX = r"($N_l$, $N_\mathrm{int}$)"
_DPI = 120
#: an importance needs at least this many trials and varying parameters
MIN_IMPORTANCE_TRIALS = 4
MIN_IMPORTANCE_PARAMS = 2


Group = tuple[int, int]  # (N_l, N_int)


@dataclass(frozen=True, kw_only=True)
class _Point:
    """One COMPLETE trial, reduced to what the analysis plots."""

    number: int
    n_nodes: int
    solver: str | None  # None: the spec's solver
    lengths: tuple[float, ...]  # [s]
    horizon: float  # [s]
    j1: float
    j2: float
    attrs: dict[str, Any]

    @property
    def n_intervals(self) -> int:
        return len(self.lengths)

    @property
    def group(self) -> Group:
        return (self.n_nodes, self.n_intervals)

    @property
    def borders(self) -> list[float]:
        return [0.0, *(float(v) for v in np.cumsum(self.lengths))]

    def value(self, objective: str) -> float:
        return self.j1 if objective == "J1" else self.j2


# ------------------------------------------------------------------------------------------
# reading the study
# ------------------------------------------------------------------------------------------


def _point(trial: FrozenTrial, space: SearchSpace, period: float) -> _Point | None:
    """``None`` if the trial lacks the parameters of the space (not sampled by ocptune)."""
    try:
        candidate = space.candidate(trial.params, period)
    except (KeyError, ValueError):
        return None
    # the grid as evaluated, in seconds; the params give it only through the space
    borders = trial.user_attrs.get("borders")
    lengths = tuple(float(v) for v in np.diff(borders)) if borders else candidate.lengths
    j1, j2 = (float(v) for v in trial.values)
    return _Point(
        number=trial.number,
        n_nodes=candidate.n_nodes,
        solver=candidate.solver,
        lengths=lengths,
        horizon=float(trial.user_attrs.get("horizon", candidate.horizon)),
        j1=j1,
        j2=j2,
        attrs=dict(trial.user_attrs),
    )


def _pareto(points: Sequence[_Point]) -> list[_Point]:
    """The non-dominated points (both objectives minimised), in the order given."""
    out = []
    for p in points:
        dominated = any(
            q.j1 <= p.j1 and q.j2 <= p.j2 and (q.j1 < p.j1 or q.j2 < p.j2) for q in points
        )
        if not dominated:
            out.append(p)
    return out


def _reason_kind(reason: str) -> str:
    """A prune reason with its numbers replaced by ``#``, so equal causes count together."""
    return re.sub(r"[-+]?\d+(\.\d+)?(e[-+]?\d+)?", "#", reason)


def _reason(trial: FrozenTrial) -> str:
    for key in ("prune_reason", "fail_reason"):
        if key in trial.user_attrs:
            return str(trial.user_attrs[key])
    if "fail_reason" in trial.system_attrs:
        return str(trial.system_attrs["fail_reason"])
    return "no reason recorded"


def _row(p: _Point, scenarios: Sequence[str]) -> dict[str, Any]:
    row: dict[str, Any] = {
        "number": p.number,
        "n_nodes": p.n_nodes,
        "n_intervals": p.n_intervals,
        "borders": p.borders,
        "horizon": p.horizon,
        "J1": p.j1,
        "J2": p.j2,
        "J1_study": p.attrs.get("J1_study"),
        "description": describe_configuration(p.n_nodes, p.borders),
    }
    for s in scenarios:
        row[f"{s}_q95_ratio"] = p.attrs.get(f"{s}_q95_ratio")
        row[f"{s}_cost_ratio"] = p.attrs.get(f"{s}_cost_ratio")
    return row


def _best_group(front: Sequence[_Point]) -> Group | None:
    """Most Pareto trials; ties by the lowest J2 among them."""
    if not front:
        return None
    counts = Counter(p.group for p in front)
    best_j2 = {g: min(p.j2 for p in front if p.group == g) for g in counts}
    return min(counts, key=lambda g: (-counts[g], best_j2[g], g))


# ------------------------------------------------------------------------------------------
# the recommendation
# ------------------------------------------------------------------------------------------

#: N_l of LGR-LOC* in words (seed 2.3: N_l = 2 and 3 are adapted Newton-Cotes schemes)
_NODES_IN_WORDS = {
    1: "multiple shooting",
    2: "LGR-LOC* N_l = 2 (adapted trapezoidal)",
    3: "LGR-LOC* N_l = 3 (adapted Hermite-Simpson)",
}


def describe_configuration(n_nodes: int, borders: Sequence[float]) -> str:
    """An LGR-LOC* configuration in words.

    ``n_nodes`` is N_l, ``borders`` the interval borders [s], shape (N_int + 1,), from 0.
    ``describe_configuration(1, [0, 0.6, 2.1, 4.6])`` gives ``"multiple shooting, 3
    intervals: 0.6 s, 1.5 s, 2.5 s"`` (lengths to 3 significant digits). N_l = 1 is plain
    multiple shooting (the same NLP optimum, :attr:`tuner.spec.StudySpec.n1_as_shooting`);
    N_l >= 4 reads ``"LGR-LOC* N_l = k (pseudospectral)"``.
    """
    method = _NODES_IN_WORDS.get(n_nodes, f"LGR-LOC* N_l = {n_nodes} (pseudospectral)")
    lengths = [float(b) - float(a) for a, b in itertools.pairwise(borders)]
    n = len(lengths)
    words = ", ".join(f"{v:.3g} s" for v in lengths)
    return f"{method}, {n} interval{'s' if n != 1 else ''}: {words}"


@dataclass(frozen=True, kw_only=True)
class ParetoTrial:
    """A COMPLETE trial on the Pareto front: its grid ([s]; ``borders`` shape (N_int + 1,),
    ``lengths`` (N_int,)), objectives ``J1`` (solve-time ratio to the worker's own
    baseline), ``J2`` (closed-loop-cost ratio), ``J1_study`` (solve-time ratio to the
    study's baseline) and the configuration in words (:func:`describe_configuration`)."""

    number: int
    n_nodes: int
    n_intervals: int
    borders: tuple[float, ...]
    lengths: tuple[float, ...]
    horizon: float
    J1: float
    J2: float
    J1_study: float | None
    description: str

    def as_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["borders"], d["lengths"] = list(self.borders), list(self.lengths)
        return _jsonable(d)


@dataclass(frozen=True, kw_only=True)
class Recommendation:
    """The trial :func:`recommend` picks: ``rule`` is ``"budget"`` (the lowest J2 among the
    trials with J1 <= ``budget``) or ``"knee"`` (no trial met the budget); ``reason`` says
    it in words."""

    trial: ParetoTrial
    rule: str
    budget: float
    reason: str

    def as_dict(self) -> dict[str, Any]:
        return {**asdict(self), "trial": self.trial.as_dict()}


@dataclass(frozen=True, kw_only=True)
class ParetoFront:
    """The Pareto-optimal COMPLETE trials of ``study``, by increasing J1, and the
    recommended one (None: no COMPLETE trial)."""

    study: str
    budget: float
    trials: tuple[ParetoTrial, ...]
    recommended: Recommendation | None

    def as_dict(self) -> dict[str, Any]:
        return {
            "study": self.study,
            "budget": self.budget,
            "trials": [t.as_dict() for t in self.trials],
            "recommended": None if self.recommended is None else self.recommended.as_dict(),
        }


def pareto_front(study: optuna.Study, budget: float = 1.0) -> ParetoFront:
    """The Pareto front of ``study`` with each configuration in words, and the recommendation.

    ``budget`` is the real-time budget on J1 (see :func:`recommend`). Raises
    :class:`AnalysisError` for a budget that is not a positive number,
    :class:`~tuner.errors.InvalidStudySpecError` if the study was not created by ocptune.
    """
    points, _ = _points(study)
    front = sorted(_pareto(points), key=lambda p: (p.j1, p.j2, p.number))
    return ParetoFront(
        study=study.study_name,
        budget=_checked_budget(budget),
        trials=tuple(_pareto_trial(p) for p in front),
        recommended=_recommend(points, budget),
    )


def pareto_front_of(
    study_name: str,
    trials: Iterable[FrozenTrial],
    space: SearchSpace,
    control_period: float,
    budget: float = 1.0,
) -> ParetoFront:
    """:func:`pareto_front` of given COMPLETE ``trials`` of a study (for a reader that keeps
    them: COMPLETE trials never change, so an HTTP API loads each once)."""
    points = [p for p in (_point(t, space, control_period) for t in trials) if p is not None]
    front = sorted(_pareto(points), key=lambda p: (p.j1, p.j2, p.number))
    return ParetoFront(
        study=study_name,
        budget=_checked_budget(budget),
        trials=tuple(_pareto_trial(p) for p in front),
        recommended=_recommend(points, budget),
    )


def recommend(study: optuna.Study, budget: float = 1.0) -> Recommendation | None:
    """The configuration to use: the lowest J2 within a real-time budget, else the knee.

    The rule: among the COMPLETE trials with ``J1 <= budget`` (``budget`` 1: not slower
    than the baseline on the worker that ran it), the one with the lowest J2 (ties: lower
    J1, then the lower number) — a member of the Pareto front, since a trial that
    dominated it would have J1 within the budget and a lower J2. If no trial meets the
    budget: the knee of the front, the point of the front farthest from the line through
    its two extremes on the side of the ideal point, both objectives normalised to [0, 1]
    over the front. The extremes (lowest J1, lowest J2) normalise to (0, 1) and (1, 0), so
    that is the point with the smallest sum of normalised objectives; with a front of one
    or two points, or several as far, the one with the lowest J1 (nearest the budget). None
    if the study has no COMPLETE trial.

    Raises :class:`AnalysisError` for a budget that is not a positive number.
    """
    points, _ = _points(study)
    return _recommend(points, budget)


def _checked_budget(budget: float) -> float:
    if isinstance(budget, bool) or not isinstance(budget, int | float) or not budget > 0:
        raise AnalysisError(f"`budget > 0` must hold (a J1 ratio), but got {budget=}.")
    if not math.isfinite(budget):
        raise AnalysisError(f"`budget` must be finite, but got {budget=}.")
    return float(budget)


def _recommend(points: Sequence[_Point], budget: float) -> Recommendation | None:
    budget = _checked_budget(budget)
    if not points:
        return None
    within = [p for p in points if p.j1 <= budget]
    if within:
        best = min(within, key=lambda p: (p.j2, p.j1, p.number))
        return Recommendation(
            trial=_pareto_trial(best),
            rule="budget",
            budget=budget,
            reason=f"the lowest J2 of the {len(within)} completed trials with J1 <= {budget:g}",
        )
    front = _pareto(points)
    lo1, hi1 = min(p.j1 for p in front), max(p.j1 for p in front)
    lo2, hi2 = min(p.j2 for p in front), max(p.j2 for p in front)

    def normalised(v: float, lo: float, hi: float) -> float:
        return (v - lo) / (hi - lo) if hi > lo else 0.0

    knee = min(
        front,
        key=lambda p: (
            normalised(p.j1, lo1, hi1) + normalised(p.j2, lo2, hi2),
            p.j1,
            p.number,
        ),
    )
    return Recommendation(
        trial=_pareto_trial(knee),
        rule="knee",
        budget=budget,
        reason=(
            f"no completed trial has J1 <= {budget:g}: the knee of the Pareto front "
            f"({len(front)} trials)"
        ),
    )


def _pareto_trial(p: _Point) -> ParetoTrial:
    return ParetoTrial(
        number=p.number,
        n_nodes=p.n_nodes,
        n_intervals=p.n_intervals,
        borders=tuple(p.borders),
        lengths=p.lengths,
        horizon=p.horizon,
        J1=p.j1,
        J2=p.j2,
        J1_study=p.attrs.get("J1_study"),
        description=describe_configuration(p.n_nodes, p.borders),
    )


def _points(study: optuna.Study) -> tuple[list[_Point], list[str]]:
    """The study's COMPLETE trials as points, and notes on those that are not."""
    spec = study_spec(study)
    period = float(study.user_attrs.get(PERIOD_ATTR, 0.0))
    points: list[_Point] = []
    notes: list[str] = []
    for t in study.get_trials(deepcopy=False, states=(TrialState.COMPLETE,)):
        p = _point(t, spec.space, period)
        if p is None:
            notes.append(f"trial {t.number} lacks the parameters of the search space; skipped")
        else:
            points.append(p)
    return points, notes


# ------------------------------------------------------------------------------------------
# the report
# ------------------------------------------------------------------------------------------


def write_report(
    study: optuna.Study,
    out_dir: str | Path,
    *,
    filter_scenario: str | None = None,
    min_group_trials: int = 3,
    budget: float = 1.0,
) -> dict[str, Any]:
    """Write the analysis of ``study`` into ``out_dir`` and return the summary.

    Parameters
    ----------
    study : optuna.Study
        An ocptune study (created by :func:`tuner.study.create_study`), finished or running.
    out_dir : str or Path
        Created if missing; files of an earlier report of the same names are overwritten.
    filter_scenario : str, optional
        The scenario whose cost may not get worse than the baseline's for a trial to be
        kept in the filtered Pareto panel (``<scenario>_cost_ratio <= 1``, seed fig. 5.2).
        Default: the spec's first scenario (by convention the nominal tracking one).
    min_group_trials : int
        A (N_l, N_int) gets its own horizon and interval-length figures from this many
        completed trials on (the best one always does).
    budget : float
        The real-time budget on J1 of the recommendation (:func:`recommend`).

    Returns
    -------
    dict
        JSON-ready: ``study``, ``counts`` (trials by state), ``prune_reasons`` (histogram
        of reasons with numbers replaced by ``#``), ``pruned`` and ``failed`` (number and
        reason), ``pareto_trials`` (the rows of ``study.best_trials``), ``filter`` (its
        scenario, the trials kept and removed, the filtered Pareto front),
        ``recommended`` (:meth:`Recommendation.as_dict`: the configuration the report
        recommends; None without completed trials), ``best_group`` (the seed's pick),
        ``groups``, ``importances``, ``notes`` and ``files`` (names in ``out_dir``).

    Raises
    ------
    AnalysisError
        ``filter_scenario`` is not one of the study's scenarios, or ``budget`` is not a
        positive number.
    InvalidStudySpecError
        The study was not created by ocptune.
    OSError
        ``out_dir`` cannot be created or written.
    """
    spec = study_spec(study)
    scenario = spec.scenarios[0] if filter_scenario is None else filter_scenario
    if scenario not in spec.scenarios:
        raise AnalysisError(
            f"`filter_scenario` must be one of the study's scenarios {list(spec.scenarios)}, "
            f"but got {scenario!r}."
        )
    if not isinstance(min_group_trials, int) or min_group_trials < 1:
        raise AnalysisError(f"`min_group_trials >= 1` must hold, but got {min_group_trials=}.")
    budget = _checked_budget(budget)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    trials = study.get_trials(deepcopy=False)
    points, notes = _points(study)
    recommended = _recommend(points, budget)
    by_number = {p.number: p for p in points}
    front = [by_number[t.number] for t in study.best_trials if t.number in by_number]

    ratio_key = f"{scenario}_cost_ratio"
    kept = [p for p in points if p.attrs.get(ratio_key) is not None and p.attrs[ratio_key] <= 1]
    missing = [p.number for p in points if p.attrs.get(ratio_key) is None]
    if missing:
        notes.append(f"trials {missing} have no {ratio_key!r}; the filter removes them")
    kept_numbers = {p.number for p in kept}
    front_kept = _pareto(kept)
    # the seed picks (N_l, N_int) on the filtered front (fig. 5.2); all trials if it is empty
    basis, basis_name = (front_kept, "filtered") if front_kept else (front, "all")
    best = _best_group(basis)
    groups = sorted({p.group for p in points})

    pruned = [t for t in trials if t.state == TrialState.PRUNED]
    failed = [t for t in trials if t.state == TrialState.FAIL]
    summary: dict[str, Any] = {
        "study": study.study_name,
        "scenarios": list(spec.scenarios),
        "budget": spec.n_trials,
        "counts": {s.name: sum(t.state == s for t in trials) for s in TrialState},
        "prune_reasons": dict(Counter(_reason_kind(_reason(t)) for t in pruned).most_common()),
        "pruned": [{"number": t.number, "reason": _reason(t)} for t in pruned],
        "failed": [{"number": t.number, "reason": _reason(t)} for t in failed],
        "pareto_trials": [_row(p, spec.scenarios) for p in front],
        "filter": {
            "scenario": scenario,
            "rule": f"{ratio_key} <= 1",
            "kept": [p.number for p in kept],
            "removed": [p.number for p in points if p.number not in kept_numbers],
            "pareto": [p.number for p in front_kept],
        },
        "recommended": None if recommended is None else recommended.as_dict(),
        "best_group": None,
        "groups": [],
        "importances": {},
        "notes": notes,
        "files": [],
    }
    if best is not None:
        members = [p for p in basis if p.group == best]
        summary["best_group"] = {
            "n_nodes": best[0],
            "n_intervals": best[1],
            "n_pareto": len(members),
            "min_J2": min(p.j2 for p in members),
            "basis": basis_name,
        }
    for g in groups:
        members = [p for p in points if p.group == g]
        summary["groups"].append(
            {
                "n_nodes": g[0],
                "n_intervals": g[1],
                "n_trials": len(members),
                "n_pareto": sum(p.group == g for p in front),
                "n_pareto_filtered": sum(p.group == g for p in front_kept),
                "min_J1": min(p.j1 for p in members),
                "min_J2": min(p.j2 for p in members),
            }
        )
    summary["importances"] = _importances(points, spec.space, notes)

    files: list[str] = summary["files"]
    files.append(_write_csv(out / "pareto.csv", summary["pareto_trials"]))
    if not points:
        notes.append("no completed trial: no figures")
    else:
        colours = _colours(groups)
        files.append(
            _plot_pareto(out / "pareto.png", points, kept, front, front_kept, scenario, colours)
        )
        files.append(_plot_horizon(out / "horizon.png", points, kept_numbers, colours, scenario))
        chosen = [
            g for g in groups if g == best or sum(p.group == g for p in points) >= min_group_trials
        ]
        for g in chosen:
            members = [p for p in points if p.group == g]
            tag = f"l{g[0]}_int{g[1]}"
            files.append(_plot_group_horizon(out / f"horizon_{tag}.png", members, g, colours[g]))
            for objective in reversed(OBJECTIVES):
                files.append(
                    _plot_lengths(out / f"lengths_{tag}_{objective}.png", members, g, objective)
                )
        skipped = [g for g in groups if g not in chosen]
        if skipped:
            notes.append(
                f"no per-group figures for (N_l, N_int) {skipped}: fewer than "
                f"{min_group_trials} completed trials"
            )
        if any(_computed(v) for v in summary["importances"].values()):
            files.append(_plot_importances(out / "importances.png", summary["importances"]))
    files.extend(_write_html(out, points, spec.space, notes))
    files.append("summary.json")
    summary = _jsonable(summary)
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    return summary


# ------------------------------------------------------------------------------------------
# importances
# ------------------------------------------------------------------------------------------


#: parameter names of the copies in seconds (:func:`_seconds_study`)
HORIZON_PARAM = "T [s]"


def length_param(i: int) -> str:
    """The name of length ``i`` (from 0) in the copies in seconds: ``Δt_adp,{i + 1} [s]``."""
    return f"Δt_adp,{i + 1} [s]"


def _seconds_study(points: Sequence[_Point], space: SearchSpace, name: str) -> optuna.Study:
    """An in-memory study of ``points`` whose parameters are the grid in seconds.

    Parameters: ``n_nodes``, ``n_intervals``, ``solver`` (if searched), :data:`HORIZON_PARAM`
    and for N_int >= 2 :func:`length_param` per interval; values (J1, J2). The sampled
    horizon and shares (:mod:`tuner.space`) are not what a reader of importances and
    parallel coordinates thinks in. Trial numbers are the copy's own.
    """
    from optuna.distributions import (
        CategoricalDistribution,
        FloatDistribution,
        IntDistribution,
    )

    storage = optuna.storages.InMemoryStorage()
    # the in-memory storage logs every study it creates at INFO; these are internal copies
    logger = logging.getLogger(optuna.storages.InMemoryStorage.__module__)
    level = logger.level
    logger.setLevel(logging.WARNING)
    try:
        study_id = storage.create_new_study(
            [optuna.study.StudyDirection.MINIMIZE] * len(OBJECTIVES), name
        )
    finally:
        logger.setLevel(level)
    study = optuna.load_study(study_name=storage.get_study_name_from_id(study_id), storage=storage)
    lengths = [x for p in points for x in p.lengths]
    horizons = [p.horizon for p in points]
    # the ranges hold every value (a create_trial outside its distribution is refused)
    length_dist = FloatDistribution(
        min(space.length_bounds[0], *lengths), max(space.length_bounds[1], *lengths)
    )
    dist: dict[str, Any] = {
        "n_nodes": CategoricalDistribution(sorted({*space.nodes, *(p.n_nodes for p in points)})),
        "n_intervals": IntDistribution(
            min(space.intervals[0], *(p.n_intervals for p in points)),
            max(space.intervals[1], *(p.n_intervals for p in points)),
        ),
        "solver": CategoricalDistribution(
            sorted({p.solver for p in points if p.solver is not None}) or [""]
        ),
        HORIZON_PARAM: FloatDistribution(
            min(space.horizon_bounds[0], *horizons), max(space.horizon_bounds[1], *horizons)
        ),
    }
    trials = []
    for p in points:
        params: dict[str, Any] = {
            "n_nodes": p.n_nodes,
            "n_intervals": p.n_intervals,
            HORIZON_PARAM: p.horizon,
        }
        if p.solver is not None:
            params["solver"] = p.solver
        if p.n_intervals > 1:  # one interval: its length is T
            params.update({length_param(i): x for i, x in enumerate(p.lengths)})
        trials.append(
            optuna.trial.create_trial(
                params=params,
                distributions={k: dist.get(k, length_dist) for k in params},
                values=[p.j1, p.j2],
                user_attrs={"trial": p.number},
            )
        )
    study.add_trials(trials)
    return study


def _importances(
    points: Sequence[_Point], space: SearchSpace, notes: list[str]
) -> dict[str, dict[str, Any]]:
    """Per N_int and objective, Optuna's importances of N_l, T and the lengths [s] that vary."""
    out: dict[str, dict[str, Any]] = {}
    for n_int in sorted({p.n_intervals for p in points}):
        members = [p for p in points if p.n_intervals == n_int]
        sub = _seconds_study(members, space, f"N_int={n_int}")
        params = _varying_params(sub)
        entry: dict[str, Any] = {"n_trials": len(members), "params": params}
        out[str(n_int)] = entry
        if len(members) < MIN_IMPORTANCE_TRIALS or len(params) < MIN_IMPORTANCE_PARAMS:
            entry["skipped"] = (
                f"{len(members)} trials and {len(params)} varying parameters; importances "
                f"need >= {MIN_IMPORTANCE_TRIALS} trials and >= {MIN_IMPORTANCE_PARAMS} "
                "varying parameters"
            )
            notes.append(f"importances for N_int = {n_int} skipped: {entry['skipped']}")
            continue
        entry["evaluator"] = "PedAnovaImportanceEvaluator"
        for i, objective in enumerate(OBJECTIVES):
            with warnings.catch_warnings(record=True) as caught:
                warnings.simplefilter("always")
                try:
                    values = optuna.importance.get_param_importances(
                        sub, params=params, target=_objective_target(i)
                    )
                except (ValueError, RuntimeError) as exc:  # a degenerate subset; the rest stands
                    notes.append(f"importances of {objective} for N_int = {n_int} failed: {exc}")
                    continue
            entry[objective] = {k: float(v) for k, v in values.items()}
            # both objectives are minimised, which is what PED-ANOVA assumes of a target
            messages = sorted(
                {str(w.message) for w in caught if "to achieve low `target`" not in str(w.message)}
            )
            if messages:
                entry.setdefault("warnings", {})[objective] = messages
    return out


def _computed(entry: dict[str, Any]) -> bool:
    return all(objective in entry for objective in OBJECTIVES)


def _objective_target(i: int) -> Callable[[FrozenTrial], float]:
    return lambda t: float(t.values[i])


def _varying_params(study: optuna.Study) -> list[str]:
    values: dict[str, set[Any]] = {}
    for t in study.get_trials(deepcopy=False):
        for k, v in t.params.items():
            values.setdefault(k, set()).add(v)
    return sorted(k for k, v in values.items() if len(v) > 1)


# ------------------------------------------------------------------------------------------
# files
# ------------------------------------------------------------------------------------------


def _write_csv(path: Path, rows: Sequence[dict[str, Any]]) -> str:
    columns = (
        list(rows[0])
        if rows
        else ["number", "n_nodes", "n_intervals", "borders", "horizon", "J1", "J2"]
    )
    with path.open("w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=columns)
        writer.writeheader()
        for row in rows:
            writer.writerow(
                {
                    k: ";".join(f"{b:.6g}" for b in v) if k == "borders" else v
                    for k, v in row.items()
                }
            )
    return path.name


def _write_html(
    out: Path, points: Sequence[_Point], space: SearchSpace, notes: list[str]
) -> list[str]:
    """Optuna's interactive plotly figures, if plotly is installed (it is not required)."""
    try:
        import plotly  # noqa: F401
    except ImportError:
        notes.append("plotly is not installed: no HTML figures (PNG only)")
        return []
    if not points:
        return []
    import optuna.visualization as vis

    written = []
    complete = _seconds_study(points, space, "complete")
    figures: list[tuple[str, Callable[..., Any], dict[str, Any]]] = [
        ("pareto.html", vis.plot_pareto_front, {"target_names": list(OBJECTIVES)})
    ]
    for i, objective in enumerate(OBJECTIVES):
        figures.append(
            (
                f"importances_{objective}.html",
                vis.plot_param_importances,
                {"target": _objective_target(i), "target_name": objective},
            )
        )
    for g in sorted({p.group for p in points}):
        members = [p for p in points if p.group == g]
        if g[1] < 2 or len(members) < 2:
            continue
        figures.append(
            (
                f"lengths_l{g[0]}_int{g[1]}_J2.html",
                vis.plot_parallel_coordinate,
                {
                    "study": _seconds_study(members, space, _group_label(g)),
                    "params": [length_param(i) for i in range(g[1])],
                    "target": _objective_target(1),
                    "target_name": "J2",
                },
            )
        )
    for name, plot, kwargs in figures:
        kwargs.setdefault("study", complete)
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")  # experimental-API notes of optuna
                fig = plot(**kwargs)
        except (ValueError, RuntimeError) as exc:
            notes.append(f"{name} not written: {exc}")
            continue
        # one plotly.min.js beside the pages: they work offline and stay small
        fig.write_html(out / name, include_plotlyjs="directory")
        written.append(name)
    if written:
        written.append("plotly.min.js")
    return written


def _jsonable(value: Any) -> Any:
    """JSON has no NaN/inf: non-finite floats become null."""
    if isinstance(value, float | np.floating):
        return float(value) if math.isfinite(value) else None
    if isinstance(value, np.integer):
        return int(value)
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_jsonable(v) for v in value]
    return value


# ------------------------------------------------------------------------------------------
# figures
# ------------------------------------------------------------------------------------------


def _new_figure(width: float, height: float, **subplots: Any) -> tuple[Figure, Any]:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width, height), layout="constrained")
    FigureCanvasAgg(fig)
    return fig, fig.subplots(**subplots)


def _save(fig: Figure, path: Path) -> str:
    fig.savefig(path, dpi=_DPI)
    return path.name


def _colours(groups: Sequence[Group]) -> dict[Group, Any]:
    from matplotlib import colormaps

    cmap = colormaps["tab10" if len(groups) <= 10 else "tab20"]
    return {g: cmap(i % cmap.N) for i, g in enumerate(groups)}


def _group_label(g: Group) -> str:
    return f"({g[0]}, {g[1]})"


def _baseline_lines(ax: Axes, *, x: bool = True, y: bool = True) -> None:
    style: dict[str, Any] = {"color": "0.45", "linestyle": "--", "linewidth": 0.8, "zorder": 0}
    if x:
        ax.axvline(1.0, **style)
    if y:
        ax.axhline(1.0, **style)


def _plot_pareto(
    path: Path,
    points: Sequence[_Point],
    kept: Sequence[_Point],
    front: Sequence[_Point],
    front_kept: Sequence[_Point],
    scenario: str,
    colours: dict[Group, Any],
) -> str:
    fig, axes = _new_figure(12.0, 5.0, ncols=2, sharex=True, sharey=True)
    panels = (
        (
            axes[0],
            kept,
            front_kept,
            f"tracking not worse: $\\Pi/\\Pi_\\mathrm{{ref}} \\leq 1$ on {scenario}\n"
            f"({len(kept)} of {len(points)} completed trials)",
        ),
        (axes[1], points, front, f"all completed trials ({len(points)})"),
    )
    all_j1 = [p.j1 for p in points]
    all_j2 = [p.j2 for p in points]
    for ax, shown, pareto, title in panels:
        ax.scatter(all_j1, all_j2, s=14, color="0.82", linewidths=0, label="_all", zorder=1)
        for g in sorted({p.group for p in shown}):
            members = [p for p in shown if p.group == g]
            ax.scatter(
                [p.j1 for p in members],
                [p.j2 for p in members],
                s=26,
                color=colours[g],
                marker=_MARKERS.get(g[0], "o"),
                alpha=0.75,
                linewidths=0,
                label=_group_label(g),
                zorder=2,
            )
        if pareto:
            ordered = sorted(pareto, key=lambda p: (p.j1, p.j2))
            ax.step(
                [p.j1 for p in ordered],
                [p.j2 for p in ordered],
                where="post",
                color="k",
                linewidth=0.9,
                zorder=3,
                label="_front",
            )
            for g in sorted({p.group for p in ordered}):
                members = [p for p in ordered if p.group == g]
                ax.scatter(
                    [p.j1 for p in members],
                    [p.j2 for p in members],
                    s=70,
                    color=colours[g],
                    marker=_MARKERS.get(g[0], "o"),
                    edgecolors="k",
                    linewidths=1.2,
                    zorder=4,
                    label="_pareto",
                )
            for k, p in enumerate(ordered):
                # alternate sides: neighbours on a front are often closer than a label
                right = k % 2 == 0
                ax.annotate(
                    str(p.number),
                    (p.j1, p.j2),
                    textcoords="offset points",
                    xytext=(6, 3) if right else (-6, -3),
                    ha="left" if right else "right",
                    va="bottom" if right else "top",
                    fontsize="x-small",
                    zorder=5,
                )
        else:
            ax.text(
                0.5,
                0.5,
                "no trial passes the filter",
                transform=ax.transAxes,
                ha="center",
                va="center",
                color="0.4",
            )
        _baseline_lines(ax)
        ax.set_title(title, fontsize="medium")
        ax.set_xlabel(_OBJECTIVE_LABELS["J1"])
        ax.grid(True, linewidth=0.3, alpha=0.5)
    axes[0].set_ylabel(_OBJECTIVE_LABELS["J2"])
    _legend(
        fig,
        axes[1],
        [
            (_marker_handle(color="k", markerfacecolor="w", markeredgewidth=1.2), "Pareto front"),
            (_marker_handle(color="0.82"), "other completed"),
        ],
    )
    fig.suptitle("Pareto front (black edges, numbers = trials); dashed: the baseline")
    return _save(fig, path)


def _legend(fig: Figure, ax: Axes, extras: Sequence[tuple[Any, str]] = ()) -> None:
    """The (N_l, N_int) legend of ``ax`` and ``extras`` outside the panels, on the right."""
    handles, labels = ax.get_legend_handles_labels()
    handles = [*handles, *(h for h, _ in extras)]
    labels = [*labels, *(label for _, label in extras)]
    fig.legend(
        handles,
        labels,
        title=_GROUP_TEX,
        loc="outside right upper",
        fontsize="small",
        title_fontsize="small",
        frameon=False,
    )


def _marker_handle(**style: Any) -> Any:
    from matplotlib.lines import Line2D

    return Line2D([], [], marker="o", linestyle="", **style)


def _plot_horizon(
    path: Path,
    points: Sequence[_Point],
    kept_numbers: set[int],
    colours: dict[Group, Any],
    scenario: str,
) -> str:
    fig, axes = _new_figure(12.0, 4.6, ncols=2, sharex=True)
    for ax, objective in zip(axes, reversed(OBJECTIVES), strict=True):
        for g in sorted({p.group for p in points}):
            members = [p for p in points if p.group == g]
            full = [p for p in members if p.number in kept_numbers]
            hollow = [p for p in members if p.number not in kept_numbers]
            marker = _MARKERS.get(g[0], "o")
            ax.scatter(
                [p.horizon for p in full],
                [p.value(objective) for p in full],
                s=26,
                color=colours[g],
                marker=marker,
                alpha=0.8,
                linewidths=0,
                label=_group_label(g),
            )
            if hollow:
                ax.scatter(
                    [p.horizon for p in hollow],
                    [p.value(objective) for p in hollow],
                    s=26,
                    facecolors="none",
                    edgecolors=[colours[g]],
                    marker=marker,
                    linewidths=1.0,
                    label="_hollow",
                )
        _baseline_lines(ax, x=False)
        ax.set_xlabel("horizon T [s]")
        ax.set_ylabel(_OBJECTIVE_LABELS[objective])
        ax.grid(True, linewidth=0.3, alpha=0.5)
    axes[0].set_title("closed-loop cost over the horizon", fontsize="medium")
    axes[1].set_title("solve time over the horizon", fontsize="medium")
    _legend(
        fig,
        axes[0],
        [(_marker_handle(color="0.3", markerfacecolor="none"), f"worse tracking\non {scenario}")],
    )
    return _save(fig, path)


def _plot_group_horizon(path: Path, members: Sequence[_Point], g: Group, colour: Any) -> str:
    fig, axes = _new_figure(10.0, 4.0, ncols=2, sharex=True)
    for ax, objective in zip(axes, reversed(OBJECTIVES), strict=True):
        ax.scatter(
            [p.horizon for p in members],
            [p.value(objective) for p in members],
            s=30,
            color=colour,
            marker=_MARKERS.get(g[0], "o"),
            linewidths=0,
        )
        _baseline_lines(ax, x=False)
        ax.set_xlabel("horizon T [s]")
        ax.set_ylabel(_OBJECTIVE_LABELS[objective])
        ax.grid(True, linewidth=0.3, alpha=0.5)
    fig.suptitle(
        f"{_GROUP_TEX} = {_group_label(g)}: objectives over the horizon ({len(members)} trials)"
    )
    return _save(fig, path)


def _plot_lengths(path: Path, members: Sequence[_Point], g: Group, objective: str) -> str:
    from matplotlib.colors import Normalize

    values = np.array([p.value(objective) for p in members])
    lengths = np.array([p.lengths for p in members])  # (n, N_int)
    lo, hi = float(values.min()), float(values.max())
    norm = Normalize(lo, hi if hi > lo else lo + 1e-12)
    cmap = "viridis"
    label = _OBJECTIVE_LABELS[objective]
    symbol = f"${objective[0]}_{objective[1]}$"
    title = f"{_GROUP_TEX} = {_group_label(g)}: {symbol} over the interval lengths"
    if g[1] == 1:
        fig, ax = _new_figure(6.5, 4.2)
        ax.scatter(lengths[:, 0], values, s=30, c=values, cmap=cmap, norm=norm, linewidths=0)
        _baseline_lines(ax, x=False)
        ax.set_xlabel(r"interval length $\Delta t_{\mathrm{adp},1}$ = T [s]")
        ax.set_ylabel(label)
        ax.grid(True, linewidth=0.3, alpha=0.5)
    elif g[1] == 2:
        fig, ax = _new_figure(6.5, 5.0)
        order = np.argsort(-values)  # the best drawn last, on top
        sc = ax.scatter(
            lengths[order, 0],
            lengths[order, 1],
            s=40,
            c=values[order],
            cmap=cmap,
            norm=norm,
            edgecolors="k",
            linewidths=0.3,
        )
        fig.colorbar(sc, ax=ax, label=label)
        ax.set_xlabel(r"$\Delta t_{\mathrm{adp},1}$ [s]")
        ax.set_ylabel(r"$\Delta t_{\mathrm{adp},2}$ [s]")
        ax.grid(True, linewidth=0.3, alpha=0.5)
    else:
        from matplotlib import colormaps

        fig, axes = _new_figure(11.0, 4.6, ncols=2)
        relative = lengths / lengths.sum(axis=1, keepdims=True)
        x = np.arange(g[1])
        colour = colormaps[cmap]
        order = np.argsort(-values)
        for ax, data, ylabel in (
            (axes[0], lengths, "interval length [s]"),
            (axes[1], relative, "relative length  $\\Delta t_{\\mathrm{adp},i}$ / T"),
        ):
            for k in order:
                ax.plot(
                    x,
                    data[k],
                    color=colour(norm(values[k])),
                    linewidth=1.2,
                    alpha=0.85,
                    marker="o",
                    markersize=3,
                )
            ax.set_xticks(x, [rf"$\Delta t_{{\mathrm{{adp}},{i + 1}}}$" for i in x])
            ax.set_ylabel(ylabel)
            ax.grid(True, axis="y", linewidth=0.3, alpha=0.5)
            for xi in x:
                ax.axvline(xi, color="0.6", linewidth=0.6, zorder=0)
        axes[0].set_title("absolute spacing", fontsize="medium")
        axes[1].set_title("relative spacing", fontsize="medium")
        from matplotlib.cm import ScalarMappable

        fig.colorbar(ScalarMappable(norm=norm, cmap=cmap), ax=axes, label=label)
    fig.suptitle(f"{title} ({len(members)} trials)")
    return _save(fig, path)


def _plot_importances(path: Path, importances: dict[str, dict[str, Any]]) -> str:
    computed = [(k, v) for k, v in importances.items() if _computed(v)]
    fig, axes = _new_figure(4.2 * len(computed) + 1.0, 3.8, ncols=len(computed), squeeze=False)
    for ax, (n_int, entry) in zip(axes[0], computed, strict=True):
        params = entry["params"]
        y = np.arange(len(params))
        for j, objective in enumerate(OBJECTIVES):
            ax.barh(
                y + (j - 0.5) * 0.38,
                [entry[objective].get(p, 0.0) for p in params],
                height=0.36,
                label=objective,
            )
        ax.set_yticks(y, params)
        ax.invert_yaxis()
        ax.set_xlabel("importance (PED-ANOVA, normalised)")
        ax.set_title(f"N_int = {n_int} ({entry['n_trials']} trials)", fontsize="medium")
        ax.grid(True, axis="x", linewidth=0.3, alpha=0.5)
    axes[0][0].legend(fontsize="small", frameon=False)
    return _save(fig, path)
