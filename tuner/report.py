"""Analysis of a study along the seed's workflow (table 5.2), written as PNG, CSV and JSON.

:func:`write_report` reads a finished or running study and writes into ``out_dir``
(:func:`report_figures` gives the same figures unsaved):

* ``pareto.png`` — steps 1-2 (seed fig. 5.2): J2 over J1, coloured by (N_l, N_int), the
  Pareto front highlighted, the recommended trial starred; the left panel keeps only the
  trials that do not worsen tracking (``<filter scenario>_cost_ratio <= 1``, by
  convention the spec's first, nominal scenario), the right panel shows every completed
  trial;
* ``horizon.png`` — step 3 (fig. 5.3): J2 (Π ratio), J1 (q95 ratio) and the trials' own
  q95 [ms] against Δt over the horizon T;
* ``real_time.png`` — per scenario each trial's own 95 % quantile and longest solve [ms]
  (log scale) over its cost ratio there, against the control period Δt and the stored
  baseline's q95; trials with a solve longer than Δt ringed;
* ``horizon_l{N_l}_int{N_int}.png`` and ``lengths_l{N_l}_int{N_int}_J2.png`` / ``_J1.png``
  — steps 4-6 (figs. 5.4-5.8) for every (N_l, N_int) with at least ``min_group_trials``
  completed trials (none for the others, the seed's best group included: a note names
  them): the objectives over T and over the interval lengths (one interval: scatter over
  the length; two: ``len_0`` against ``len_1`` coloured by the objective; three or more:
  parallel coordinates of the absolute and the relative lengths);
* ``importances.png`` — Optuna's importances per N_int and objective of N_l, the horizon
  and the interval lengths in seconds (not of the sampled horizon and shares, see
  :mod:`tuner.space`: a copy of the trials carries the grid as parameters);
* ``pareto.csv`` — the Pareto trials (number, N_l, N_int, borders in the form of
  ``ocptune simulate --borders``, T, J1, J2, per scenario ratios, solve times [ms],
  overruns of Δt and solves per class of :data:`sim.runner.OUTCOMES`, and the
  ``ocptune simulate`` command that reruns the trial, ``simulate_<scenario>``);
* ``*.html`` — Optuna's plotly figures (of the same copy), only if plotly is importable;
* ``summary.json`` — what :func:`write_report` returns.

Milliseconds are always a trial's own measured q95 (per scenario, in its attrs), never J1
× a baseline: J1 is relative to the baseline of the worker that ran the trial, which is
not the study's stored one (two measurements differ by run-to-run noise even on one
machine). So the Pareto front's labels give each trial's own q95, the J1 panels ring the
trials whose own q95 reached the control period Δt, and ``horizon.png`` and the group
horizon figures have a panel of the own q95 [ms] with Δt drawn at its value. Every
objective axis says "lower is better".

The configuration the report recommends is ``recommended`` (:func:`recommend`, the rule
``ocptune report`` and an HTTP API's ``/pareto`` share, in words
:func:`recommendation_rule`): the COMPLETE trial with the lowest J2 among those with
J1 <= a real-time budget (default 1: not slower than the baseline), else the knee of the
Pareto front; its ``reason`` says why it won (how many trials met the budget, the
runner-up). ``best_group`` is the seed's own pick (the (N_l, N_int) with the most Pareto
trials, fig. 5.2), kept beside it: on a 600-trial study it was N_l = 2, N_int = 3 at
J1 ≈ 1.9, twice the baseline's solve time, while the budget rule picks N_l = 1,
N_int = 2, which validated as MS* at −43 %/−66 % q95 and −18 %/−23 % Π.

Only COMPLETE trials enter plots and tables; pruned and failed trials are counted, with
their reasons, in the summary. Objectives are ratios to the baseline (seed eq. 5.1), so 1
is the baseline and lower is better for both.

In a study with constraints (:func:`tuner.objective.uses_constraints`) an infeasible
candidate is a COMPLETE trial with a constraint value > 0 (Optuna's ``trial.constraints``):
it enters no plot, table, Pareto front or recommendation (as ``study.best_trials`` leaves it
out; its J2 may be that of a run stopped early) and is counted in the summary's
``constraints`` with its values and reason; a note says how many. A study created without
constraints has no such trial and reports as before.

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
import shlex
import warnings
from collections import Counter
from collections.abc import Callable, Collection, Iterable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import optuna
from optuna.trial import FrozenTrial, TrialState

from ocptune.mpc import TRANSCRIPTIONS
from ocptune.sim.runner import OUTCOMES
from ocptune.tuner.errors import AnalysisError
from ocptune.tuner.objective import CONSTRAINT_NAMES, INFEASIBLE_REASON_ATTR
from ocptune.tuner.space import SearchSpace
from ocptune.tuner.spec import StudySpec
from ocptune.tuner.study import BASELINE_ATTR, PERIOD_ATTR, study_spec

if TYPE_CHECKING:
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure

__all__ = [
    "PERIOD_GID",
    "AnalysisError",
    "ParetoFront",
    "ParetoTrial",
    "RealTime",
    "Recommendation",
    "cli_borders",
    "describe_configuration",
    "pareto_front",
    "pareto_front_of",
    "recommend",
    "recommendation_rule",
    "report_figures",
    "write_report",
]

#: objectives, in the order of ``trial.values``
OBJECTIVES = ("J1", "J2")
_OBJECTIVE_LABELS = {
    "J1": r"$J_1$ = mean $q_{95} / q_{95,\mathrm{ref}}$ (solve time), lower is better",
    "J2": r"$J_2$ = mean $\Pi / \Pi_{\mathrm{ref}}$ (closed-loop cost), lower is better",
}


def _objective_label(objective: str, clock: str) -> str:
    """An objective's axis label; J1's names the study's clock."""
    label = _OBJECTIVE_LABELS[objective]
    return label.replace("(solve time), ", f"(solve time, {clock_words(clock)} clock),\n")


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
    #: the trial's constraint values by name (:func:`named_constraints`; empty without)
    constraints: dict[str, float] = field(default_factory=dict)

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

    @property
    def q95_ms(self) -> dict[str, float]:
        """Per scenario the trial's own 95 % quantile of the solve time on the clock of J1
        (its ``clock`` attr) [ms], as its worker measured it; scenarios without one left
        out."""
        key = q95_key(str(self.attrs.get("clock", "cpu")))
        out = {}
        for name, m in self.attrs.items():
            value = m.get(key) if isinstance(m, dict) else None
            if value is not None and _positive(value):
                out[name] = 1e3 * float(value)
        return out

    @property
    def mean_q95_ms(self) -> float | None:
        """The mean of :attr:`q95_ms` over the scenarios (None without any)."""
        q = self.q95_ms
        return float(np.mean(list(q.values()))) if q else None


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
        constraints=named_constraints(trial),
    )


def named_constraints(trial: FrozenTrial) -> dict[str, float]:
    """Optuna's ``trial.constraints`` (what the sampler read) by the names of
    :data:`tuner.objective.CONSTRAINT_NAMES`, in their order; ``{}`` for a trial
    without constraint values (every trial of a study created without constraints)."""
    values = trial.constraints
    keys = sorted(values, key=_constraint_order)
    if keys == [str(i) for i in range(len(CONSTRAINT_NAMES))]:  # constraints_func's list
        return {n: float(values[k]) for n, k in zip(CONSTRAINT_NAMES, keys, strict=True)}
    # Trial.set_constraint's names: ours in their order (a storage may sort them), then others
    ordered = [n for n in CONSTRAINT_NAMES if n in values] + [
        k for k in keys if k not in CONSTRAINT_NAMES
    ]
    return {k: float(values[k]) for k in ordered}


def _pareto(points: Sequence[_Point]) -> list[_Point]:
    """The non-dominated points (both objectives minimised), in the order given.

    ``q`` dominates ``p`` if it is no worse in both and better in one: by increasing J1, a
    point is dominated if a point of a lower J1 has a J2 as low, or one of the same J1 a
    lower J2 (one sort, not a comparison of every pair).
    """
    if any(math.isnan(p.j1) or math.isnan(p.j2) for p in points):  # no order: every pair
        return [
            p
            for p in points
            if not any(
                q.j1 <= p.j1 and q.j2 <= p.j2 and (q.j1 < p.j1 or q.j2 < p.j2) for q in points
            )
        ]
    order = sorted(range(len(points)), key=lambda i: (points[i].j1, points[i].j2))
    dominated = [False] * len(points)
    lowest_before = math.inf  # the lowest J2 of the points of a lower J1
    for _, same in itertools.groupby(order, key=lambda i: points[i].j1):
        group = list(same)
        lowest = points[group[0]].j2  # of this J1 (sorted by J2 within it)
        for i in group:
            dominated[i] = lowest_before <= points[i].j2 or lowest < points[i].j2
        lowest_before = min(lowest_before, lowest)
    return [p for p, d in zip(points, dominated, strict=True) if not d]


#: a number standing on its own: not the digits of a name (``pendulum1``, ``N_l2``)
_NUMBER = re.compile(r"(?<![A-Za-z0-9_.])[-+]?\d+(\.\d+)?(e[-+]?\d+)?")


def _reason_kind(reason: str) -> str:
    """A prune reason with its numbers replaced by ``#``, so equal causes count together;
    digits inside names (``pendulum1: ...``, a problem package's ``package:<sha256>``) are
    kept."""
    return re.sub(
        r"(package:[0-9a-f]{64})|" + _NUMBER.pattern,
        lambda m: m.group(1) or "#",
        reason,
    )


def _reason(trial: FrozenTrial) -> str:
    for key in ("prune_reason", "fail_reason"):
        if key in trial.user_attrs:
            return str(trial.user_attrs[key])
    if "fail_reason" in trial.system_attrs:
        return str(trial.system_attrs["fail_reason"])
    return "no reason recorded"


def _dict(value: Any) -> dict[str, Any]:
    return value if isinstance(value, dict) else {}


def _metrics_of(p: _Point, scenario: str) -> dict[str, Any]:
    """The closed-loop metrics the trial stored for ``scenario`` (empty if none)."""
    return _dict(p.attrs.get(scenario))


def _row(p: _Point, scenarios: Sequence[str], timing: RealTime) -> dict[str, Any]:
    """A Pareto trial as a row of ``summary.json`` and ``pareto.csv``.

    Per scenario: the ratios of its objectives, its own 95 % solve-time quantile on the
    study's clock [ms], the longest solve (wall clock, the cold first ones included) [ms],
    q95 over Δt, the solves longer than Δt (``overruns``) and its solves per class of
    :data:`sim.runner.OUTCOMES`, named as there. In a study with constraints,
    ``constraints``: the trial's values by name (each <= 0: feasible; pareto.csv's
    ``constraints_<name>`` columns), how far the trial is from the border.
    """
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
    if p.constraints:  # a study with constraints: how far from infeasible (<= 0)
        row["constraints"] = dict(p.constraints)
    for s in scenarios:
        m = _metrics_of(p, s)
        real_time = _dict(m.get("real_time"))
        outcomes = _dict(m.get("outcomes"))
        q95 = m.get(timing.q95_key)
        longest = real_time.get("max_over_period")
        row[f"{s}_q95_ratio"] = p.attrs.get(f"{s}_q95_ratio")
        row[f"{s}_cost_ratio"] = p.attrs.get(f"{s}_cost_ratio")
        row[f"{s}_q95_ms"] = None if q95 is None else 1e3 * q95
        row[f"{s}_max_ms"] = (
            None
            if longest is None or real_time.get("period_s") is None
            else 1e3 * longest * real_time["period_s"]
        )
        row[f"{s}_q95_over_period"] = real_time.get(
            "q95_over_period" if timing.clock == "wall" else "cpu_q95_over_period"
        )
        row[f"{s}_overruns"] = real_time.get("overruns")
        for c in OUTCOMES:
            row[f"{s}_{c}"] = outcomes.get(c)
    return row


def _best_group(front: Sequence[_Point]) -> Group | None:
    """Most Pareto trials; ties by the lowest J2 among them."""
    if not front:
        return None
    counts = Counter(p.group for p in front)
    best_j2 = {g: min(p.j2 for p in front if p.group == g) for g in counts}
    return min(counts, key=lambda g: (-counts[g], best_j2[g], g))


# ------------------------------------------------------------------------------------------
# the real-time budget, and the command that reruns a trial
# ------------------------------------------------------------------------------------------


@dataclass(frozen=True, kw_only=True)
class RealTime:
    """The control period a solve must fit, and the study's stored baseline.

    ``period`` is the control period Δt [s] (None: not stored on the study), ``clock`` the
    study's clock of J1 (:data:`tuner.spec.CLOCKS`), ``baseline_q95`` the 95 % quantile of
    the solve time of the study's stored baseline on that clock [s], per scenario (empty
    if the study has no baseline yet). J1 is not relative to that baseline but to the one
    the trial's worker measured, so a trial's milliseconds are its own q95
    (:attr:`_Point.q95_ms`), never J1 × ``baseline_q95``.
    """

    period: float | None
    clock: str
    baseline_q95: dict[str, float]

    @classmethod
    def of(cls, study: optuna.Study, spec: StudySpec) -> RealTime:
        """The budget of ``study``: its ``control_period`` and ``baseline`` attrs."""
        period = study.user_attrs.get(PERIOD_ATTR)
        baseline = study.user_attrs.get(BASELINE_ATTR)
        key = q95_key(spec.clock)
        q95: dict[str, float] = {}
        for s in spec.scenarios:
            value = _dict(_dict(baseline).get(s)).get(key)
            if value is not None and _positive(value):
                q95[s] = float(value)
        return cls(
            period=float(period) if period is not None and _positive(period) else None,
            clock=spec.clock,
            baseline_q95=q95 if len(q95) == len(spec.scenarios) else {},
        )

    @property
    def q95_key(self) -> str:
        return q95_key(self.clock)

    @property
    def period_ms(self) -> float | None:
        return None if self.period is None else 1e3 * self.period

    def explanation(self) -> str:
        """J1, the milliseconds and Δt, in words."""
        clock = clock_words(self.clock)
        parts = [
            f"J1 = 1 is the 95 % quantile of the solve time ({clock} clock) of the baseline "
            "measured by the worker that ran the trial; the milliseconds given for a trial "
            "are its own measured q95"
        ]
        if self.baseline_q95:
            each = ", ".join(f"{s} {1e3 * v:.3g} ms" for s, v in self.baseline_q95.items())
            parts.append(f"the study's stored baseline has q95 {each}")
        if self.period_ms is not None:
            parts.append(
                f"the control period Δt = {self.period_ms:.3g} ms is the time a solve has in "
                "real time"
            )
        return "; ".join(parts)

    def as_dict(self, budget: float) -> dict[str, Any]:
        return {
            "clock": self.clock,
            "control_period_ms": self.period_ms,
            "baseline_q95_ms": {s: 1e3 * v for s, v in self.baseline_q95.items()},
            "budget_J1": budget,
            "explanation": self.explanation(),
        }


def clock_words(clock: str) -> str:
    """The clock of J1 in words."""
    if clock == "calibrated":  # each solve's CPU time over a fixed solve run beside it
        return "calibrated CPU"
    return "CPU" if clock == "cpu" else "wall"  # "(wall clock)", not "(wall-clock clock)"


def q95_key(clock: str) -> str:
    """The trial and baseline solve time [s] shown for ``clock``: the wall-clock q95 on
    ``"wall"``, else the CPU q95 (``"calibrated"`` makes J1 of CPU times over a calibration
    solve, :data:`tuner.spec.CLOCK_KEYS`; its milliseconds are the CPU ones)."""
    return "solve_time_q95_s" if clock == "wall" else "solve_cpu_time_q95_s"


def _positive(value: Any) -> bool:
    return (
        isinstance(value, int | float)
        and not isinstance(value, bool)
        and math.isfinite(value)
        and value > 0
    )


def cli_borders(borders: Sequence[float], *, exact: bool = True) -> str:
    """Borders [s] in the form of ``ocptune simulate --borders``: ``0,0.6,2.1,4.6``.

    ``exact`` (default): each float's shortest decimal that parses back to the same float,
    so a command rebuilt from it runs the very grid a trial ran. Rounded to the microsecond,
    Π of 0.1 s ``pendulum1`` runs moved by up to 10 % on single-interval grids (150 random
    grids, 2026-12-15; a CI run of commit a387ca9 saw 0.00757 for the trial's 0.00810): the
    warm-started, iteration-capped closed loop amplifies a 1e-7 s change. ``exact=False``:
    to the microsecond, trailing zeros dropped, for tables a person reads.
    """
    if exact:
        return ",".join(
            np.format_float_positional(float(b), unique=True, trim="-") for b in borders
        )
    return ",".join(
        np.format_float_positional(round(float(b), 6), precision=6, trim="-") for b in borders
    )


def _simulate_command(p: _Point, spec: StudySpec, scenario: str) -> str | None:
    """``ocptune simulate ...`` that runs trial ``p``'s configuration as it was timed on
    ``scenario``; None if the trial does not record the method and solver it ran."""
    method, solver = p.attrs.get("timed_as"), p.attrs.get("solver")
    if not (isinstance(method, str) and isinstance(solver, str)):
        return None
    argv = ["ocptune", "simulate", "--scenario", scenario, "--method", method]
    if method in TRANSCRIPTIONS and "n_nodes" in TRANSCRIPTIONS[method].parameters:
        argv += ["--nodes", str(p.n_nodes)]
    argv += ["--borders", cli_borders(p.borders), "--solver", solver]
    argv += ["--max-iter", str(spec.max_iter)]
    plant = spec.options_of.get(scenario, {}).get("plant")
    if plant is not None:
        argv += ["--plant", str(plant)]
    if spec.sim_time is not None:
        argv += ["--sim-time", f"{spec.sim_time:g}"]
    return shlex.join(argv)


def _command_notes(spec: StudySpec) -> list[str]:
    """What the simulate commands cannot say: scenario options other than the plant."""
    notes = []
    for scenario, options in spec.options_of.items():
        other = sorted(set(options) - {"plant"})
        if other:
            notes.append(
                f"the simulate commands of {scenario} run it without its option(s) "
                f"{', '.join(other)} (no flag of `ocptune simulate`)"
            )
    return notes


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
    study's baseline), ``q95_ms`` (per scenario its own measured 95 % solve-time quantile
    on the study's clock [ms]) and the configuration in words
    (:func:`describe_configuration`)."""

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
    q95_ms: dict[str, float]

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
    *,
    memo: dict[int, Any] | None = None,
) -> ParetoFront:
    """:func:`pareto_front` of given COMPLETE ``trials`` of a study (for a reader that keeps
    them: COMPLETE trials never change, so an HTTP API loads each once).

    ``memo``: a dict the caller keeps with the study's trials (and drops with them), in
    which each trial's reading by ``space`` and ``control_period`` is kept by trial id, so
    that a later call reads only the trials it has not seen (most of a call's time).
    """
    trials = [t for t in trials if _feasible(t)]
    if memo is None:
        points = [p for p in (_point(t, space, control_period) for t in trials) if p is not None]
    else:
        points = []
        for t in trials:
            if t._trial_id not in memo:
                memo[t._trial_id] = _point(t, space, control_period)
            if (p := memo[t._trial_id]) is not None:
                points.append(p)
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


def recommendation_rule(budget: float = 1.0) -> str:
    """The rule of :func:`recommend` in words, for a budget on J1 of ``budget``."""
    budget = _checked_budget(budget)
    meaning = (
        "not slower than the baseline"
        if budget == 1
        else f"at most {budget:g} × the baseline's solve time"
    )
    return (
        f"the lowest J2 among the completed trials with J1 ≤ {budget:g} (the real-time "
        f"budget, {meaning}), else the knee of the Pareto front"
    )


def _checked_budget(budget: float) -> float:
    if isinstance(budget, bool) or not isinstance(budget, int | float) or not budget > 0:
        raise AnalysisError(f"`budget > 0` must hold (a J1 ratio), but got {budget=}.")
    if not math.isfinite(budget):
        raise AnalysisError(f"`budget` must be finite, but got {budget=}.")
    return float(budget)


def _distinct(a: float, b: float) -> tuple[str, str]:
    """``a`` and ``b`` to 3 significant digits, or with as many more (trailing zeros kept:
    0.8590 against 0.8591) as it takes to tell them apart."""
    fa, fb = f"{a:.3g}", f"{b:.3g}"
    if fa != fb or a == b:
        return fa, fb
    for digits in range(4, 10):
        fa, fb = f"{a:#.{digits}g}", f"{b:#.{digits}g}"
        if fa != fb:
            break
    return fa, fb


def _recommend(points: Sequence[_Point], budget: float) -> Recommendation | None:
    budget = _checked_budget(budget)
    if not points:
        return None
    within = sorted((p for p in points if p.j1 <= budget), key=lambda p: (p.j2, p.j1, p.number))
    if within:
        best = within[0]
        reason = (
            f"J2 {best.j2:.3g} is the lowest of the {len(within)} completed "
            f"trial{'s' if len(within) != 1 else ''} with J1 ≤ {budget:g}"
        )
        if len(within) > 1:
            runner = within[1]
            j2, j2_next = _distinct(best.j2, runner.j2)
            reason = (
                f"J2 {j2} is the lowest of the {len(within)} completed trials with "
                f"J1 ≤ {budget:g}; next best trial {runner.number}: J2 {j2_next}"
            )
            if best.j2 == runner.j2 and best.j1 != runner.j1:
                reason += f" as well, at J1 {runner.j1:.3g} against {best.j1:.3g}"
            elif best.j2 == runner.j2:
                reason += f" and J1 {runner.j1:.3g} as well: the lower trial number wins"
        return Recommendation(
            trial=_pareto_trial(best), rule="budget", budget=budget, reason=reason
        )
    front = _pareto(points)
    lo1, hi1 = min(p.j1 for p in front), max(p.j1 for p in front)
    lo2, hi2 = min(p.j2 for p in front), max(p.j2 for p in front)

    def normalised(v: float, lo: float, hi: float) -> float:
        return (v - lo) / (hi - lo) if hi > lo else 0.0

    def score(p: _Point) -> float:
        return normalised(p.j1, lo1, hi1) + normalised(p.j2, lo2, hi2)

    ranked = sorted(front, key=lambda p: (score(p), p.j1, p.number))
    knee = ranked[0]
    if len(ranked) > 1:
        s, s_next = _distinct(score(knee), score(ranked[1]))
        scores = f"{s}; next trial {ranked[1].number}: {s_next}"
    else:
        scores = f"{score(knee):.3g}"
    fastest = min(points, key=lambda p: (p.j1, p.number))
    reason = (
        f"no completed trial has J1 ≤ {budget:g} (the fastest, trial {fastest.number}, has "
        f"J1 {fastest.j1:.3g}): the knee of the Pareto front of {len(front)} "
        f"trial{'s' if len(front) != 1 else ''}, the smallest sum of J1 and J2 scaled to "
        f"[0, 1] over the front ({scores})"
    )
    return Recommendation(trial=_pareto_trial(knee), rule="knee", budget=budget, reason=reason)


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
        q95_ms=p.q95_ms,
    )


def _feasible(trial: FrozenTrial) -> bool:
    """No constraint value of ``trial`` is > 0 (Optuna's rule; a trial without constraint
    values, as in every study created without constraints, is feasible)."""
    return all(v <= 0 for v in trial.constraints.values())


def _points(study: optuna.Study) -> tuple[list[_Point], list[str]]:
    """The study's feasible COMPLETE trials as points, and notes on those that are not."""
    spec = study_spec(study)
    period = float(study.user_attrs.get(PERIOD_ATTR, 0.0))
    points: list[_Point] = []
    notes: list[str] = []
    for t in study.get_trials(deepcopy=False, states=(TrialState.COMPLETE,)):
        if not _feasible(t):
            continue  # counted by _constraints
        p = _point(t, spec.space, period)
        if p is None:
            notes.append(f"trial {t.number} lacks the parameters of the search space; skipped")
        else:
            points.append(p)
    return points, notes


# ------------------------------------------------------------------------------------------
# the report
# ------------------------------------------------------------------------------------------


@dataclass(kw_only=True)
class _Analysis:
    """What the summary, the table and the figures of a report are drawn from."""

    study: str
    spec: StudySpec
    scenario: str  # the filter's
    min_group_trials: int
    budget: float  # on J1
    timing: RealTime
    trials: list[FrozenTrial]
    constraints: dict[str, Any] | None  # _constraints
    points: list[_Point]  # feasible COMPLETE trials
    front: list[_Point]  # Optuna's best trials
    kept: list[_Point]  # the filter's
    front_kept: list[_Point]
    recommended: Recommendation | None
    notes: list[str]

    @property
    def ratio_key(self) -> str:
        return f"{self.scenario}_cost_ratio"

    @property
    def kept_numbers(self) -> set[int]:
        return {p.number for p in self.kept}

    @property
    def groups(self) -> list[Group]:
        return sorted({p.group for p in self.points})

    def members(self, g: Group) -> list[_Point]:
        return [p for p in self.points if p.group == g]

    @property
    def figure_groups(self) -> list[Group]:
        """The (N_l, N_int) with enough completed trials for figures of their own."""
        return [g for g in self.groups if len(self.members(g)) >= self.min_group_trials]

    @property
    def best_basis(self) -> tuple[list[_Point], str]:
        # the seed picks (N_l, N_int) on the filtered front (fig. 5.2); all trials if empty
        return (self.front_kept, "filtered") if self.front_kept else (self.front, "all")


def _analyse(
    study: optuna.Study,
    filter_scenario: str | None,
    min_group_trials: int,
    budget: float,
) -> _Analysis:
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
    points, notes = _points(study)
    by_number = {p.number: p for p in points}
    ratio_key = f"{scenario}_cost_ratio"
    kept = [p for p in points if p.attrs.get(ratio_key) is not None and p.attrs[ratio_key] <= 1]
    missing = [p.number for p in points if p.attrs.get(ratio_key) is None]
    if missing:
        notes.append(f"trials {missing} have no {ratio_key!r}; the filter removes them")
    timing = RealTime.of(study, spec)
    trials = study.get_trials(deepcopy=False)
    constraints = _constraints(trials)
    if constraints is not None:
        notes.append(_constraints_note(constraints))
    notes.extend(_command_notes(spec))
    return _Analysis(
        study=study.study_name,
        spec=spec,
        scenario=scenario,
        min_group_trials=min_group_trials,
        budget=budget,
        timing=timing,
        trials=trials,
        constraints=constraints,
        points=points,
        front=[by_number[t.number] for t in study.best_trials if t.number in by_number],
        kept=kept,
        front_kept=_pareto(kept),
        recommended=_recommend(points, budget),
        notes=notes,
    )


def _constraints(trials: Sequence[FrozenTrial]) -> dict[str, Any] | None:
    """The constraints of a study's trials for the summary; None if no trial has
    constraint values (a study created without constraints).

    ``names`` (what the values are, :data:`tuner.objective.CONSTRAINT_NAMES` where the
    trials hold as many), ``rule``, the counts of COMPLETE trials ``feasible`` and
    ``infeasible`` (and ``without_values``: COMPLETE trials without constraint values),
    ``infeasible_reasons`` (histogram, numbers as ``#``) and ``infeasible_trials`` (number,
    values, reason), ``max`` (the largest value of each constraint over the COMPLETE
    trials).
    """
    complete = [t for t in trials if t.state == TrialState.COMPLETE]
    with_values = [t for t in complete if t.constraints]
    if not with_values:
        return None
    named = {t.number: named_constraints(t) for t in with_values}
    names = list(dict.fromkeys(n for values in named.values() for n in values))
    infeasible = [t for t in with_values if not _feasible(t)]
    reasons = [str(t.user_attrs.get(INFEASIBLE_REASON_ATTR, "")) for t in infeasible]
    return {
        "names": names,
        "rule": "a completed trial is feasible when every constraint value is <= 0",
        "feasible": len(with_values) - len(infeasible),
        "infeasible": len(infeasible),
        "without_values": len(complete) - len(with_values),
        "max": {n: max(v[n] for v in named.values() if n in v) for n in names},
        "infeasible_reasons": dict(Counter(_reason_kind(r) for r in reasons).most_common()),
        "infeasible_trials": [
            {
                "number": t.number,
                "constraints": named[t.number],
                "reason": r,
            }
            for t, r in zip(infeasible, reasons, strict=True)
        ],
    }


def _constraint_order(key: str) -> tuple[int, str]:
    return (int(key), "") if key.isdigit() else (1 << 30, key)


def _constraints_note(c: dict[str, Any]) -> str:
    """The constraints of :func:`_constraints` in one sentence."""
    names = ", ".join(c["names"])
    text = (
        f"constraints ({names}; <= 0 feasible): {c['feasible']} completed trials feasible, "
        f"{c['infeasible']} infeasible"
    )
    if c["infeasible"]:
        worst = ", ".join(f"{n} {v:.3g}" for n, v in c["max"].items())
        top = "; ".join(f"{n} × {r}" for r, n in list(c["infeasible_reasons"].items())[:3])
        text += (
            " — left out of the Pareto front, the figures and the recommendation (largest "
            f"values: {worst}): {top}"
        )
    if c["without_values"]:
        text += f"; {c['without_values']} completed trials have no constraint values"
    return text


#: J1, J1_study and J2 in words, for the summary
OBJECTIVES_IN_WORDS = {
    "J1": (
        "solve time: the mean over the study's scenarios of the 95 % quantile of the solve "
        "time ({clock} clock) over that of the baseline measured on the worker that ran the "
        "trial (the same machine, so workers of different speed compare); 1 = as fast as "
        "the baseline, lower is better"
    ),
    "J1_study": (
        "the same trial's q95 over that of the study's stored baseline (measured once, when "
        "the study was created or by its first worker) instead of its worker's: two "
        "baseline measurements differ by run-to-run noise even on one machine (and by the "
        "machines' speed across machines), so J1_study differs from J1; the milliseconds "
        "the report gives for a trial are its own measured q95, not a ratio times a baseline"
    ),
    "J2": (
        "closed-loop cost: the mean over the study's scenarios of Π over the baseline's Π "
        "(Π is deterministic: the study's baseline); 1 = the baseline's tracking, lower is "
        "better"
    ),
}


def _summary(a: _Analysis) -> dict[str, Any]:
    """The report's summary (:func:`write_report`'s return value, before JSON cleaning)."""
    pruned = [t for t in a.trials if t.state == TrialState.PRUNED]
    failed = [t for t in a.trials if t.state == TrialState.FAIL]
    basis, basis_name = a.best_basis
    best = _best_group(basis)
    rec = a.recommended
    summary: dict[str, Any] = {
        "study": a.study,
        "scenarios": list(a.spec.scenarios),
        "budget": a.spec.n_trials,
        "counts": {s.name: sum(t.state == s for t in a.trials) for s in TrialState},
        "prune_reasons": dict(Counter(_reason_kind(_reason(t)) for t in pruned).most_common()),
        "pruned": [{"number": t.number, "reason": _reason(t)} for t in pruned],
        "failed": [{"number": t.number, "reason": _reason(t)} for t in failed],
        "constraints": a.constraints,
        "objectives": {
            k: v.format(clock=clock_words(a.spec.clock)) for k, v in OBJECTIVES_IN_WORDS.items()
        },
        "real_time": a.timing.as_dict(a.budget),
        "pareto_trials": [_pareto_row(a, p) for p in a.front],
        "filter": {
            "scenario": a.scenario,
            "rule": f"{a.ratio_key} <= 1",
            "kept": [p.number for p in a.kept],
            "removed": [p.number for p in a.points if p.number not in a.kept_numbers],
            "pareto": [p.number for p in a.front_kept],
        },
        "recommendation_rule": recommendation_rule(a.budget),
        "recommended": None if rec is None else rec.as_dict(),
        "best_group": None,
        "groups": [],
        "importances": {},
        "notes": a.notes,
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
    for g in a.groups:
        members = a.members(g)
        summary["groups"].append(
            {
                "n_nodes": g[0],
                "n_intervals": g[1],
                "n_trials": len(members),
                "n_pareto": sum(p.group == g for p in a.front),
                "n_pareto_filtered": sum(p.group == g for p in a.front_kept),
                "min_J1": min(p.j1 for p in members),
                "min_J2": min(p.j2 for p in members),
                "figures": g in a.figure_groups,
            }
        )
    summary["importances"] = _importances(a.points, a.spec.space, a.notes)
    return summary


def _pareto_row(a: _Analysis, p: _Point) -> dict[str, Any]:
    row = _row(p, a.spec.scenarios, a.timing)
    row["simulate"] = {s: _simulate_command(p, a.spec, s) for s in a.spec.scenarios}
    return row


def report_figures(
    study: optuna.Study,
    *,
    filter_scenario: str | None = None,
    min_group_trials: int = 3,
    budget: float = 1.0,
) -> dict[str, Figure]:
    """The figures :func:`write_report` saves, by file name, drawn but not saved.

    Parameters and errors as :func:`write_report`'s.
    """
    return _draw(_analyse(study, filter_scenario, min_group_trials, budget))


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
        completed trials on; one with fewer gets none (a note says which).
    budget : float
        The real-time budget on J1 of the recommendation (:func:`recommend`).

    Returns
    -------
    dict
        JSON-ready: ``study``, ``counts`` (trials by state), ``prune_reasons`` (histogram of
        reasons with numbers replaced by ``#``), ``pruned`` and ``failed`` (number and
        reason), ``constraints`` (None for a study without constraint values; else the
        counts of feasible and infeasible completed trials, the infeasible ones with their
        values and reasons: :func:`_constraints`), ``objectives`` (J1, J1_study and J2 in
        words), ``real_time`` (:meth:`RealTime.as_dict`: Δt, the stored baseline's q95 [ms],
        the budget on J1, what J1 = 1 is), ``pareto_trials`` (the rows of
        ``study.best_trials``, with per scenario the solve times [ms], overruns of Δt,
        solves per class of :data:`sim.runner.OUTCOMES` and the ``ocptune simulate`` command
        that reruns it), ``filter`` (its scenario, the trials kept and removed, the filtered
        Pareto front), ``recommendation_rule`` (:func:`recommendation_rule`),
        ``recommended`` (:meth:`Recommendation.as_dict`, its ``reason`` says why it won;
        None without completed trials), ``best_group`` (the seed's pick), ``groups``,
        ``importances``, ``notes`` and ``files`` (names in ``out_dir``).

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
    analysis = _analyse(study, filter_scenario, min_group_trials, budget)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    summary = _summary(analysis)
    files: list[str] = summary["files"]
    files.append(_write_csv(out / "pareto.csv", summary["pareto_trials"]))
    for name, fig in _draw(analysis, summary["importances"]).items():
        files.append(_save(fig, out / name))
    files.extend(_write_html(out, analysis))
    files.append("summary.json")
    summary = _jsonable(summary)
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    return summary


def _draw(a: _Analysis, importances: dict[str, Any] | None = None) -> dict[str, Figure]:
    """Every figure of the report by file name; notes say what is left out and why."""
    if not a.points:
        a.notes.append("no completed trial: no figures")
        return {}
    colours = _colours(a.groups)
    t = a.timing
    figures = {
        "pareto.png": _plot_pareto(a, colours),
        "horizon.png": _plot_horizon(a, colours),
    }
    real_time = _plot_real_time(a, colours)
    if real_time is not None:
        figures["real_time.png"] = real_time
    for g in a.figure_groups:
        members = a.members(g)
        tag = f"l{g[0]}_int{g[1]}"
        figures[f"horizon_{tag}.png"] = _plot_group_horizon(
            members, g, colours, t, len(a.spec.scenarios)
        )
        for objective in reversed(OBJECTIVES):
            figures[f"lengths_{tag}_{objective}.png"] = _plot_lengths(members, g, objective, t)
    skipped = [g for g in a.groups if g not in a.figure_groups]
    if skipped:
        a.notes.append(
            f"no per-group figures for (N_l, N_int) {skipped}: fewer than "
            f"{a.min_group_trials} completed trials"
        )
    if importances is None:
        importances = _importances(a.points, a.spec.space, [])
    if any(_computed(v) for v in importances.values()):
        figures["importances.png"] = _plot_importances(importances)
    return figures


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
            if len({p.value(objective) for p in members}) == 1:
                # nothing to explain: PED-ANOVA would give every parameter the same share
                notes.append(
                    f"importances of {objective} for N_int = {n_int} skipped: every trial "
                    f"has {objective} = {members[0].value(objective):.6g}"
                )
                continue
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
    """The Pareto rows: borders as ``ocptune simulate --borders`` takes them, the
    commands in one column per scenario (``simulate_<scenario>``)."""
    flat = [_csv_row(row) for row in rows]
    columns = (
        list(flat[0])
        if flat
        else ["number", "n_nodes", "n_intervals", "borders", "horizon", "J1", "J2"]
    )
    with path.open("w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=columns)
        writer.writeheader()
        writer.writerows(flat)
    return path.name


def _csv_row(row: dict[str, Any]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for key, value in row.items():
        if key == "borders":
            out[key] = cli_borders(value)
        elif isinstance(value, dict):
            out.update({f"{key}_{k}": v for k, v in value.items()})
        else:
            out[key] = value
    return out


def _write_html(out: Path, a: _Analysis) -> list[str]:
    """Optuna's interactive plotly figures, if plotly is installed (it is not required)."""
    points, space, notes = a.points, a.spec.space, a.notes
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
    for g in a.figure_groups:
        members = a.members(g)
        if g[1] < 2:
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


#: reference lines: the baseline (J = 1), the control period Δt and the J1 budget
_BASELINE_STYLE: dict[str, Any] = {"color": "0.45", "linestyle": "--", "linewidth": 0.8}
_PERIOD_STYLE: dict[str, Any] = {"color": "tab:red", "linestyle": "-", "linewidth": 1.3}
_BUDGET_STYLE: dict[str, Any] = {"color": "tab:red", "linestyle": ":", "linewidth": 1.1}
#: gid of the Δt line of a figure (tests and readers of the Figure find it by it)
PERIOD_GID = "control_period"
#: Δt is drawn on a J1 axis if it lies at most this share of the axis span beyond it
_PERIOD_REACH = 0.25


def _baseline_lines(ax: Axes, *, x: bool = True, y: bool = True) -> None:
    if x:
        ax.axvline(1.0, zorder=0, **_BASELINE_STYLE)
    if y:
        ax.axhline(1.0, zorder=0, **_BASELINE_STYLE)


def _period_rings(
    ax: Axes, shown: Sequence[_Point], t: RealTime, xy: Callable[[_Point], tuple[float, float]]
) -> None:
    """On a panel with J1 on an axis (a trial at ``xy(p)``): ring the trials whose own q95
    (any scenario) reached the control period Δt, and say so on a line added to the
    panel's title (call it after ``set_title``). Δt has no place on the J1 axis: a trial's
    J1 is relative to its own worker's baseline."""
    if t.period_ms is None:
        return
    period = t.period_ms
    over = [p for p in shown if any(v >= period for v in p.q95_ms.values())]
    if over:
        xs, ys = zip(*(xy(p) for p in over), strict=True)
        ax.scatter(
            xs, ys, s=150, facecolors="none", edgecolors=_PERIOD_STYLE["color"],
            linewidths=1.2, zorder=5, label="_over_period", gid=PERIOD_GID,
        )  # fmt: skip
        text = f"ringed: own q95 ≥ Δt = {period:.3g} ms ({len(over)} trials)"
    else:
        text = f"every trial's own q95 < Δt = {period:.3g} ms"
    title = ax.get_title()
    ax.set_title(f"{title}\n{text}" if title else text, fontsize="medium")


def _q95_panel(
    ax: Axes,
    points: Sequence[_Point],
    colours: dict[Group, Any],
    t: RealTime,
    scenarios: int,
    hollow: Collection[int] = (),
) -> None:
    """Each trial's own q95 [ms] (the mean over the scenarios) over the horizon T, against
    Δt (at its value, ``gid`` :data:`PERIOD_GID`) and the stored baseline's q95; the
    trials numbered in ``hollow`` drawn hollow (as the panels beside)."""
    q95 = {p.number: p.mean_q95_ms for p in points}
    shown = [p for p in points if q95[p.number] is not None]
    for g in sorted({p.group for p in shown}):
        for empty in (False, True):
            members = [p for p in shown if p.group == g and (p.number in hollow) == empty]
            if not members:
                continue
            ax.scatter(
                [p.horizon for p in members],
                [float(q95[p.number] or 0.0) for p in members],
                s=26,
                facecolors="none" if empty else colours[g],
                edgecolors=[colours[g]] if empty else "none",
                marker=_MARKERS.get(g[0], "o"),
                alpha=0.8,
                linewidths=1.0 if empty else 0,
                label="_q95",
            )
    ax.set_yscale("log")
    _plain_log_ticks(ax)
    if t.period_ms is not None:
        ax.axhline(t.period_ms, zorder=1, **_PERIOD_STYLE).set_gid(PERIOD_GID)
        ax.annotate(
            f"Δt = {t.period_ms:.3g} ms", (0.01, t.period_ms), xycoords=("axes fraction", "data"),
            xytext=(0, 3), textcoords="offset points", color=_PERIOD_STYLE["color"],
            fontsize="small",
        )  # fmt: skip
    if t.baseline_q95:
        base = 1e3 * float(np.mean(list(t.baseline_q95.values())))
        ax.axhline(base, zorder=1, **_BASELINE_STYLE)
        ax.annotate(
            f"stored baseline q95 {base:.3g} ms", (0.01, base),
            xycoords=("axes fraction", "data"), xytext=(0, 3), textcoords="offset points",
            color="0.35", fontsize="small",
        )  # fmt: skip
    clock = "wall-clock" if t.clock == "wall" else "CPU"
    mean = ", mean over the scenarios" if scenarios > 1 else ""
    ax.set_ylabel(f"the trial's own q95 [ms]\n({clock}{mean}), lower is better")
    ax.set_xlabel("horizon T [s]")
    ax.grid(True, which="both", linewidth=0.3, alpha=0.5)


def _budget_line(ax: Axes, budget: float) -> None:
    """The recommendation's budget on a J1 x axis (J1 = 1 is the baseline's line)."""
    if budget != 1.0:
        ax.axvline(budget, zorder=1, **_BUDGET_STYLE)


def _mark_recommended(ax: Axes, x: float, y: float) -> None:
    ax.scatter(
        [x], [y], s=260, marker="*", facecolors="none", edgecolors="tab:red",
        linewidths=1.4, zorder=6, label="_recommended",
    )  # fmt: skip


def _plot_pareto(a: _Analysis, colours: dict[Group, Any]) -> Figure:
    fig, axes = _new_figure(12.0, 5.4, ncols=2, sharex=True, sharey=True)
    points, kept = a.points, a.kept
    panels = (
        (
            axes[0],
            kept,
            a.front_kept,
            f"tracking not worse: $\\Pi/\\Pi_\\mathrm{{ref}} \\leq 1$ on {a.scenario}\n"
            f"({len(kept)} of {len(points)} completed trials)",
        ),
        (axes[1], points, a.front, f"all completed trials ({len(points)})"),
    )
    all_j1 = [p.j1 for p in points]
    all_j2 = [p.j2 for p in points]
    rec = a.recommended
    chosen = next((p for p in points if rec is not None and p.number == rec.trial.number), None)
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
            _draw_front(ax, pareto, colours)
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
        if chosen is not None and chosen.number in {p.number for p in shown}:
            _mark_recommended(ax, chosen.j1, chosen.j2)
        _baseline_lines(ax)
        _budget_line(ax, a.budget)
        ax.set_title(title, fontsize="medium")
        ax.set_xlabel(_objective_label("J1", a.spec.clock))
        ax.grid(True, linewidth=0.3, alpha=0.5)
    axes[0].set_ylabel(_OBJECTIVE_LABELS["J2"])
    for ax, (_, shown, _, _) in zip(axes, panels, strict=True):
        _period_rings(ax, shown, a.timing, lambda p: (p.j1, p.j2))
    extras = [
        (_marker_handle(color="k", markerfacecolor="w", markeredgewidth=1.2), "Pareto front"),
        (_marker_handle(color="0.82"), "other completed"),
    ]
    if chosen is not None:
        extras.append(
            (
                _marker_handle(marker="*", markersize=13, markerfacecolor="none", color="tab:red"),
                f"recommended: trial {chosen.number}",
            )
        )
    if a.budget != 1.0:
        extras.append((_line_handle(**_BUDGET_STYLE), f"budget $J_1$ = {a.budget:g}"))
    # each Pareto trial's own q95 (a front's points are often too close for long labels)
    front = sorted({p.number: p for p in (*a.front, *a.front_kept)}.values(), key=_by_j1)
    timed = [p for p in front if p.mean_q95_ms is not None]
    if timed:
        mean = ", mean over\nthe scenarios" if len(a.spec.scenarios) > 1 else ""
        extras.append((_line_handle(linestyle="none"), f"Pareto trials' own q95{mean}:"))
        for p in timed[:_MAX_LISTED]:
            extras.append((_line_handle(linestyle="none"), f"{p.number}: {p.mean_q95_ms:.3g} ms"))
        if len(timed) > _MAX_LISTED:
            more = len(timed) - _MAX_LISTED
            extras.append((_line_handle(linestyle="none"), f"(+{more} more: pareto.csv)"))
    _legend(fig, axes[1], extras)
    fig.suptitle(
        "Pareto front (black edges, numbers = trials), lower is better on both axes; "
        "dashed: the baseline"
    )
    return fig


#: Pareto trials whose own q95 the Pareto figure's legend lists
_MAX_LISTED = 12


def _by_j1(p: _Point) -> tuple[float, float, int]:
    return (p.j1, p.j2, p.number)


def _draw_front(ax: Axes, pareto: Sequence[_Point], colours: dict[Group, Any]) -> None:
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

    style.setdefault("marker", "o")
    return Line2D([], [], linestyle="", **style)


def _line_handle(**style: Any) -> Any:
    from matplotlib.lines import Line2D

    return Line2D([], [], **style)


def _plot_horizon(a: _Analysis, colours: dict[Group, Any]) -> Figure:
    points, kept_numbers, scenario, t = a.points, a.kept_numbers, a.scenario, a.timing
    fig, axes = _new_figure(17.0, 4.8, ncols=3, sharex=True)
    for ax, objective in zip(axes, reversed(OBJECTIVES), strict=False):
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
        ax.set_ylabel(_objective_label(objective, a.spec.clock))
        ax.grid(True, linewidth=0.3, alpha=0.5)
    worse = {p.number for p in points if p.number not in kept_numbers}
    _q95_panel(axes[2], points, colours, t, len(a.spec.scenarios), worse)
    axes[0].set_title("closed-loop cost over the horizon (lower is better)", fontsize="medium")
    axes[1].set_title("solve-time ratio over the horizon (lower is better)", fontsize="medium")
    axes[2].set_title("the trials' own solve times [ms] against Δt", fontsize="medium")
    _period_rings(axes[1], points, t, lambda p: (p.horizon, p.j1))
    _legend(
        fig,
        axes[0],
        [(_marker_handle(color="0.3", markerfacecolor="none"), f"worse tracking\non {scenario}")],
    )
    return fig


def _plot_real_time(a: _Analysis, colours: dict[Group, Any]) -> Figure | None:
    """Per scenario the trials' own q95 [ms] over their cost ratio there, against Δt."""
    t = a.timing
    rows = {p.number: _row(p, a.spec.scenarios, t) for p in a.points}
    scenarios = [
        s for s in a.spec.scenarios if any(r[f"{s}_q95_ms"] is not None for r in rows.values())
    ]
    if not scenarios:
        a.notes.append("no trial stored its solve times per scenario: no real_time.png")
        return None
    ncols = min(len(scenarios), 3)
    nrows = math.ceil(len(scenarios) / ncols)
    fig, axes = _new_figure(5.4 * ncols + 3.0, 4.4 * nrows, ncols=ncols, nrows=nrows, squeeze=False)
    flat = list(axes.flat)
    for ax in flat[len(scenarios) :]:
        fig.delaxes(ax)  # no empty panel slots
    clock = "wall-clock" if t.clock == "wall" else "CPU"
    for ax, s in zip(flat, scenarios, strict=False):
        _real_time_panel(ax, a, s, rows, colours)
        ax.set_xlabel(f"$\\Pi / \\Pi_\\mathrm{{ref}}$ on {s} (closed-loop cost, lower is better)")
        ax.set_ylabel(f"q95 of the solve time ({clock}) [ms], lower is better")
    extras = [
        (
            _line_handle(color="0.35", marker="_", markersize=8, linewidth=0.8),
            "q95 up to the longest solve (wall)",
        ),
        (
            _marker_handle(markerfacecolor="none", color="tab:red", markersize=9),
            "overran Δt (a solve > Δt)",
        ),
        (_line_handle(**_PERIOD_STYLE), "Δt, the control period"),
        (_line_handle(**_BASELINE_STYLE), "the stored baseline's q95"),
    ]
    _legend(fig, flat[0], extras)
    fig.suptitle(
        "real time: the solve times of each completed trial (on its worker) against Δt",
        fontsize="medium",
    )
    return fig


def _real_time_panel(
    ax: Axes, a: _Analysis, s: str, rows: dict[int, dict[str, Any]], colours: dict[Group, Any]
) -> None:
    t = a.timing
    shown = [p for p in a.points if rows[p.number][f"{s}_q95_ms"] is not None]
    x: dict[int, float] = {
        p.number: float(p.attrs[f"{s}_cost_ratio"])
        for p in shown
        if p.attrs.get(f"{s}_cost_ratio") is not None
    }
    shown = [p for p in shown if p.number in x]
    for g in sorted({p.group for p in shown}):
        members = [p for p in shown if p.group == g]
        ax.scatter(
            [x[p.number] for p in members],
            [rows[p.number][f"{s}_q95_ms"] for p in members],
            s=26,
            color=colours[g],
            marker=_MARKERS.get(g[0], "o"),
            alpha=0.8,
            linewidths=0,
            label=_group_label(g),
            zorder=3,
        )
    longest = [p for p in shown if rows[p.number][f"{s}_max_ms"] is not None]
    # a thin stem from each trial's q95 up to its longest solve
    ax.vlines(
        [x[p.number] for p in longest],
        [rows[p.number][f"{s}_q95_ms"] for p in longest],
        [rows[p.number][f"{s}_max_ms"] for p in longest],
        colors=[colours[p.group] for p in longest],
        linewidths=0.8,
        alpha=0.6,
        zorder=2,
    )
    ax.scatter(
        [x[p.number] for p in longest],
        [rows[p.number][f"{s}_max_ms"] for p in longest],
        s=30,
        marker="_",
        color="0.35",
        linewidths=1.0,
        zorder=2,
        label="_longest",
    )
    over = [p for p in shown if (rows[p.number][f"{s}_overruns"] or 0) > 0]
    ax.scatter(
        [x[p.number] for p in over],
        [rows[p.number][f"{s}_q95_ms"] for p in over],
        s=90,
        facecolors="none",
        edgecolors="tab:red",
        linewidths=1.2,
        zorder=4,
        label="_overrun",
    )
    ax.set_yscale("log")
    _plain_log_ticks(ax)
    if t.period_ms is not None:
        ax.axhline(t.period_ms, zorder=1, **_PERIOD_STYLE).set_gid(PERIOD_GID)
        ax.annotate(
            f"Δt = {t.period_ms:.3g} ms", (0.01, t.period_ms), xycoords=("axes fraction", "data"),
            xytext=(0, 3), textcoords="offset points", color=_PERIOD_STYLE["color"],
            fontsize="small",
        )  # fmt: skip
    base = t.baseline_q95.get(s)
    if base is not None:
        ax.axhline(1e3 * base, zorder=1, **_BASELINE_STYLE)
        ax.annotate(
            f"stored baseline q95 {1e3 * base:.3g} ms", (0.01, 1e3 * base),
            xycoords=("axes fraction", "data"), xytext=(0, 3), textcoords="offset points",
            color="0.35", fontsize="small",
        )  # fmt: skip
    ax.axvline(1.0, zorder=0, **_BASELINE_STYLE)
    ax.grid(True, which="both", linewidth=0.3, alpha=0.5)
    overruns = sum(rows[p.number][f"{s}_overruns"] or 0 for p in shown)
    ax.set_title(
        f"{s}: {len(over)} of {len(shown)} trials overran Δt ({overruns} solves)",
        fontsize="medium",
    )


def _plain_log_ticks(ax: Axes) -> None:
    """Ticks 1, 2, 5 per decade written as plain numbers (0.5, 1, 2, ..., 100)."""
    from matplotlib.ticker import FuncFormatter, LogLocator, NullFormatter

    ax.yaxis.set_major_locator(LogLocator(subs=(1.0, 2.0, 5.0)))
    ax.yaxis.set_major_formatter(FuncFormatter(lambda v, _: f"{v:g}"))
    ax.yaxis.set_minor_formatter(NullFormatter())


def _plot_group_horizon(
    members: Sequence[_Point], g: Group, colours: dict[Group, Any], t: RealTime, scenarios: int
) -> Figure:
    colour = colours[g]
    fig, axes = _new_figure(15.0, 4.2, ncols=3, sharex=True)
    for ax, objective in zip(axes, reversed(OBJECTIVES), strict=False):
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
        ax.set_ylabel(_objective_label(objective, t.clock))
        ax.grid(True, linewidth=0.3, alpha=0.5)
    _period_rings(axes[1], members, t, lambda p: (p.horizon, p.j1))
    _q95_panel(axes[2], members, colours, t, scenarios)
    fig.suptitle(
        f"{_GROUP_TEX} = {_group_label(g)}: objectives over the horizon ({len(members)} trials)"
    )
    return fig


def _value_norm(values: np.ndarray) -> Any:
    """A colour scale over ``values``; equal values get a span around them (not 1e-12)."""
    from matplotlib.colors import Normalize

    lo, hi = float(values.min()), float(values.max())
    if hi - lo <= 1e-9 * max(1.0, abs(lo)):
        pad = max(0.05 * abs(lo), 1e-3)
        return Normalize(lo - pad, hi + pad)
    return Normalize(lo, hi)


def _colorbar(fig: Figure, mappable: Any, ax: Any, objective: str, t: RealTime) -> None:
    from matplotlib.ticker import ScalarFormatter

    cb = fig.colorbar(mappable, ax=ax, label=_objective_label(objective, t.clock))
    cb.formatter = ScalarFormatter(useOffset=False)
    cb.update_ticks()


def _plot_lengths(members: Sequence[_Point], g: Group, objective: str, t: RealTime) -> Figure:
    values = np.array([p.value(objective) for p in members])
    lengths = np.array([p.lengths for p in members])  # (n, N_int)
    norm = _value_norm(values)
    cmap = "viridis"
    label = _objective_label(objective, t.clock)
    symbol = f"${objective[0]}_{objective[1]}$"
    title = f"{_GROUP_TEX} = {_group_label(g)}: {symbol} over the interval lengths"
    if g[1] == 1:
        fig, ax = _new_figure(7.0, 4.4)
        ax.scatter(lengths[:, 0], values, s=30, c=values, cmap=cmap, norm=norm, linewidths=0)
        _baseline_lines(ax, x=False)
        ax.set_xlabel(r"interval length $\Delta t_{\mathrm{adp},1}$ = T [s]")
        ax.set_ylabel(label)
        ax.grid(True, linewidth=0.3, alpha=0.5)
        if objective == "J1":
            _period_rings(ax, members, t, lambda p: (p.lengths[0], p.j1))
    elif g[1] == 2:
        fig, ax = _new_figure(7.0, 5.0)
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
        _colorbar(fig, sc, ax, objective, t)
        ax.set_xlabel(r"$\Delta t_{\mathrm{adp},1}$ [s]")
        ax.set_ylabel(r"$\Delta t_{\mathrm{adp},2}$ [s]")
        ax.grid(True, linewidth=0.3, alpha=0.5)
    else:
        from matplotlib import colormaps
        from matplotlib.cm import ScalarMappable

        fig, axes = _new_figure(11.5, 4.6, ncols=2)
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
        _colorbar(fig, ScalarMappable(norm=norm, cmap=cmap), axes, objective, t)
    fig.suptitle(f"{title} ({len(members)} trials)", fontsize="medium")
    return fig


def _plot_importances(importances: dict[str, dict[str, Any]]) -> Figure:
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
    fig.suptitle("what the objectives depend on (a longer bar: more influence)", fontsize="medium")
    return fig
