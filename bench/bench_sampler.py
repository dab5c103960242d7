"""Search efficiency: how close to the final Pareto front each sampler gets in N trials.

Run ``python bench/bench_sampler.py [--trials 100] [--seeds 3] [--samplers a,b]
[--variants plain,constraints,seeded] [--sim-time 30] [--plant fmu|rk4] [--out DIR]
[--workers 2] [--clock cpu|calibrated] [--json] [--smoke]`` from the repository root.

For each sampler of :data:`SAMPLERS` x variant x seed it runs one study of ``--trials``
trials on a fixed, cheap but real evaluation — :class:`tuner.objective.Evaluator` on the
two OOS scenarios (``oos_tracking``, ``oos_hybrid``) shortened to ``--sim-time`` seconds,
FMU plant, the default search space and spec of ``ocptune tune`` — and records after every
trial the hypervolume (HV) of the feasible completed trials so far. The samplers:

* ``ocptune``: the study's default, :func:`tuner.study.make_sampler` (since this bench:
  Optuna's TPE defaults with constant liar, which acts only between concurrent workers);
* ``tpe_mv``: the default before this bench — multivariate, grouped TPE with constant liar
  (``TPESampler(multivariate=True, group=True, constant_liar=True)``);
* ``tpe``: ``optuna.samplers.TPESampler()`` with Optuna's defaults (independent TPE) — what
  a user's own Optuna script would use;
* ``nsga2``: ``NSGAIISampler()`` (population 50);
* ``gp``: ``GPSampler()`` (needs torch: the ``bench`` extra);
* ``random``: ``RandomSampler()``;
* ``tpe_mv1``: multivariate TPE without ``group`` (with constant liar), and ``tpe_ei``: the
  default with ``n_ei_candidates=96`` instead of 24 — candidates for a default that beats
  ``TPESampler()``;
* ``tpe_ls3``, ``tpe_ls5``: TPE beside a Pareto local search (:func:`_local_tpe`: 30 % /
  50 % of the trials after the startup a step from a front trial), another such candidate.

Each gets the run's seed. NSGA-II and the GP sampler model only the parameters every trial
has (Optuna's intersection search space: ``n_nodes``, ``n_intervals``); the conditional
horizon and shares of each interval count they sample at random (Optuna logs it for the
GP sampler). That is what a user gets from them on this space.

Variants: ``plain`` — today's study, infeasible candidates PRUNED; ``constraints`` — the
candidates report constraints instead (``Evaluator(constraints=True)``, every sampler but
each trial's values stored by :func:`tuner.study.set_trial_constraints` before it is
told, as the worker does, which every sampler but ``random`` reads);
``seeded`` — as ``plain`` with :data:`SEED_GRIDS` (the seed's MS* grid and three more
known-good grids) enqueued first, through :func:`tuner.study.configuration_params` as
``create_study(enqueue=...)`` does. Enqueued trials take budget like any other;
``fidelity`` — the multi-fidelity experiment: as ``plain``, but each candidate is first
simulated for ``--short-time`` seconds (against a baseline of that length) and then for
``--sim-time``; the sampler is told the full run, both are recorded, and the bench replays
the rule "stop a candidate after its short run if the short-run objectives of a trial on the
current front, times 1 + margin, dominate its own" (:data:`MARGINS`) over the recorded runs:
the share of the run's final Pareto trials the rule would have stopped, and the evaluation
time it needs to reach the full run's hypervolume (a stopped candidate costs its short run,
a kept one its full run: a real implementation continues the closed loop from the short
run). The replay tells the sampler every full run, which a study with the rule would not:
it measures the rule's verdicts, not the changed search;
``short`` — the rule as a study runs it (``StudySpec.short_time = --short-time``, margin
5 %, :mod:`tuner.fidelity`): each candidate's closed loops pause after ``--short-time``
seconds and go on only if the front's short runs do not dominate it; a stopped candidate
is PRUNED and the sampler never sees its full run. Compare it with ``plain`` by the
evaluation time each run needs to reach a share of the union front's HV (the table
"time to ..."): run both in one bench, so that the machine's load is the same for both.
``parallel`` — two workers' pipeline in one process: each trial is asked (and sampled) while
the one before it is still being evaluated, so that the sampler sees one RUNNING trial at
every ask, as a second worker's does; ``constant_liar`` (the default's) acts only here.

**Normalisation and reference point.** The objectives are the study's: J1 the mean ratio of
the 95 % quantile of the CPU solve time to the baseline's, J2 the mean ratio of the
closed-loop cost Π to the baseline's; the baseline (MS Euler, seed 4.1.2) is (1, 1). So
both axes are already dimensionless on one scale and no further normalisation is applied.
HV is measured against the fixed reference point :data:`REFERENCE` = (3, 3): three times
the baseline's solve time or cost is of no use to a user (the recommendation's default
budget is J1 <= 1), and a point fixed in advance — not taken from the data — keeps every
run, sampler and later run comparable. A trial beyond the reference in either objective
adds nothing (as in Optuna's ``plot_hypervolume_history``); the largest possible HV is 9.
HV is Optuna's ``optuna._hypervolume.compute_hypervolume`` (what
``plot_hypervolume_history`` uses); IGD is pymoo's ``pymoo.indicators.igd.IGD``: the mean
distance from each point of the reference front — here the non-dominated set of the
feasible trials of every run of this output directory — to the nearest point of a run's
front (lower is better; 0 = the union front found).

One baseline, measured in this process before the runs (the median of three measurements
of each scenario) and stored in the output directory, is every run's J1 and J2 reference,
so runs differ only by their candidates (and the load of the machine while they ran).
``--clock calibrated`` (``StudySpec.clock``) makes J1 of each solve's CPU time over a fixed
baseline solve run beside it, so that the machine's load cancels (``python
bench/decisions.py clock``); an output directory holds runs of one clock.

Both cores: ``--workers`` processes each run whole studies, one at a time, in process (no
storage, no worker loop: ask, evaluate, tell), so trials of one study are sequential and
TPE's constant liar never engages (but in ``parallel``). ``--interleave``: a process runs
the samplers and variants of one seed together, a trial of each in turn, so that their J1
(a measured time, against the one baseline) drift with the machine's load together; a comparison of
variants, above all by evaluation time, needs it (J1 of the same candidate differed by
0.6-2x between runs made minutes apart on a shared machine). Each finished run is stored as
``DIR/runs/<sampler>-<variant>-seed<k>-n<trials>.json``; a run found there is not run
again, so an interrupted bench resumes where it stopped. The figure of HV over trials (one
line per sampler, the median over seeds, the band between the quartiles; one panel per
variant) is ``DIR/hypervolume.png``. ``--smoke``: 2 samplers, 1 seed, 20 trials, 5 s
scenarios, every variant (a check that everything runs, not a measurement).
``--trials-of SAMPLER=N`` gives one sampler more trials than ``--trials`` (e.g. the default
to the seed's 600, for the goal "at 150 trials >= 98 % of today's default at 600").
"""

from __future__ import annotations

import argparse
import datetime
import json
import math
import multiprocessing as mp
import os
import subprocess
import sys
import time
import warnings
from collections.abc import Generator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

SAMPLERS = (
    "ocptune",
    "tpe_mv",
    "tpe",
    "nsga2",
    "gp",
    "random",
    "tpe_mv1",
    "tpe_ei",
    "tpe_ls3",
    "tpe_ls5",
)
#: share of the trials after TPE's startup that ``tpe_ls3`` / ``tpe_ls5`` sample as a
#: neighbour of a Pareto trial (:class:`_LocalTPE`)
LOCAL_SHARES = {"tpe_ls3": 0.3, "tpe_ls5": 0.5}
VARIANTS = (
    "plain",
    "constraints",
    "seeded",
    "fidelity",
    "short",
    "parallel",
    "pool_h",
    "pool_hs",
    "classic",
)
#: HV reference point (J1, J2): see the module docstring
REFERENCE = (3.0, 3.0)
#: trial counts the tables report (those up to --trials, and --trials itself)
CHECKPOINTS = (50, 100, 150, 300, 600)
#: stop margins of the multi-fidelity replay (``fidelity`` variant): a candidate is stopped
#: after its short run if a front trial's short-run objectives, times 1 + margin, dominate
#: the candidate's short-run objectives
MARGINS = (0.0, 0.05, 0.1, 0.2, 0.5)
#: variants that pool the space's parameters over interval counts (``_Pooled``)
POOLED = ("pool_h", "pool_hs")
#: variants that change the space's parametrisation or its start (``classic``), not the
#: sampler: counted against ``TPESampler()``'s ``plain`` runs
SPACE_VARIANTS = (*POOLED, "classic")
SCENARIOS = ("oos_tracking", "oos_hybrid")
#: known-good grids enqueued first by the ``seeded`` variant: the seed's MS* grid (borders
#: 0, 0.6, 2.1, 4.6 s, N_l = 1, seed 5.4), remark 5.3.8's long third interval, a short first
#: interval, and MS*'s lengths with N_l = 2 (the seed's best group, N_l = 2, N_int = 3)
SEED_GRIDS = (
    {"n_nodes": 1, "borders": [0.0, 0.6, 2.1, 4.6]},
    {"n_nodes": 1, "lengths": [0.6, 1.5, 4.0]},
    {"n_nodes": 1, "lengths": [0.2, 2.0]},
    {"n_nodes": 2, "lengths": [0.6, 1.5, 2.5]},
)
SMOKE = {
    "samplers": "ocptune,random",
    "seeds": 1,
    "trials": 20,
    "sim_time": 5.0,
    "short_time": 2.0,
}


def _log(msg: str) -> None:
    print(f"[{time.strftime('%H:%M:%S')}] {msg}", file=sys.stderr, flush=True)


# ------------------------------------------------------------------------------------------
# indicators
# ------------------------------------------------------------------------------------------


def non_dominated(points: np.ndarray) -> np.ndarray:
    """The non-dominated rows of ``points`` (shape (n, 2), both minimised), unique."""
    from optuna.study._multi_objective import _is_pareto_front

    if len(points) == 0:
        return np.zeros((0, 2))
    unique = np.unique(np.asarray(points, dtype=float), axis=0)
    return unique[_is_pareto_front(unique, assume_unique_lexsorted=True)]


def hypervolume(points: np.ndarray, reference: Sequence[float] = REFERENCE) -> float:
    """HV of ``points`` (shape (n, 2)) against ``reference``, by Optuna's implementation;
    points beyond the reference in any objective add nothing."""
    from optuna._hypervolume import compute_hypervolume

    ref = np.asarray(reference, dtype=float)
    pts = np.asarray(points, dtype=float).reshape(-1, len(ref))
    inside = pts[np.all(pts <= ref, axis=1)]
    return float(compute_hypervolume(inside, ref)) if len(inside) else 0.0


def igd(front: np.ndarray, reference_front: np.ndarray) -> float:
    """pymoo's IGD: the mean over ``reference_front``'s points of the Euclidean distance to
    the nearest point of ``front``; inf for an empty front."""
    from pymoo.indicators.igd import IGD

    if len(front) == 0:
        return math.inf
    return float(IGD(np.asarray(reference_front, dtype=float))(np.asarray(front, dtype=float)))


# ------------------------------------------------------------------------------------------
# one run
# ------------------------------------------------------------------------------------------


class _Pooled:
    """A trial whose ``suggest_*`` pool the per-interval-count parameters (``pool_h``,
    ``pool_hs`` variants): ``horizon_k{n}`` is one ``horizon`` over the union of the counts'
    ranges (clipped to count n's range by the space), and with ``shares`` also
    ``share_k{n}_{i}`` is one ``share_{i}``, so the independent TPE learns them from every
    trial instead of only the trials of the same count."""

    def __init__(self, trial: Any, horizon_range: tuple[float, float], shares: bool) -> None:
        self._trial = trial
        self._range = horizon_range
        self._shares = shares

    def suggest_categorical(self, name: str, choices: Any) -> Any:
        return self._trial.suggest_categorical(name, choices)

    def suggest_int(self, name: str, low: int, high: int) -> int:
        return int(self._trial.suggest_int(name, low, high))

    def suggest_float(self, name: str, low: float, high: float) -> float:
        if name.startswith("horizon_k"):  # the space clips it to count n's range
            return float(self._trial.suggest_float("horizon", *self._range))
        if self._shares and name.startswith("share_k"):
            return float(self._trial.suggest_float(f"share_{name.rsplit('_', 1)[1]}", low, high))
        return float(self._trial.suggest_float(name, low, high))


def _local_tpe(seed: int, share: float) -> Any:
    """:class:`_LocalTPE` (built here: the class needs Optuna's ``BaseSampler``, which this
    module imports only in the worker processes)."""
    import optuna

    class _LocalTPE(optuna.samplers.BaseSampler):
        """``TPESampler(constant_liar=True)`` that samples a share of its trials (after
        TPE's startup trials) as a neighbour of a Pareto trial picked at random: each
        parameter the parent has is kept or moved a step (``n_nodes`` to another choice
        with probability 0.2, ``n_intervals`` by one with probability 0.3, a float by a
        normal step of a tenth of its range, folded back into it); a parameter the parent
        lacks (the horizon and shares of another interval count) TPE samples. A Pareto
        local search beside TPE's model: TPE's density of good trials widens as the front
        fills, the neighbours stay close to the front's own points."""

        def __init__(self) -> None:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)
                self._tpe = optuna.samplers.TPESampler(seed=seed, constant_liar=True)
            self._rng = np.random.RandomState(seed + 7919)
            self._parents: dict[int, Any] = {}

        def reseed_rng(self) -> None:
            self._tpe.reseed_rng()
            self._rng = np.random.RandomState()

        def infer_relative_search_space(self, study: Any, trial: Any) -> dict[str, Any]:
            return self._tpe.infer_relative_search_space(study, trial)

        def sample_relative(self, study: Any, trial: Any, search_space: Any) -> dict[str, Any]:
            return self._tpe.sample_relative(study, trial, search_space)

        def before_trial(self, study: Any, trial: Any) -> None:
            self._tpe.before_trial(study, trial)
            states = (optuna.trial.TrialState.COMPLETE,)
            done = study.get_trials(deepcopy=False, states=states)
            if len(done) < 10 or self._rng.random_sample() >= share:
                return
            front = study.best_trials
            if front:
                self._parents[trial.number] = front[self._rng.randint(len(front))]

        def sample_independent(
            self, study: Any, trial: Any, param_name: str, param_distribution: Any
        ) -> Any:
            parent = self._parents.get(trial.number)
            if parent is None or param_name not in parent.params:
                return self._tpe.sample_independent(study, trial, param_name, param_distribution)
            value = parent.params[param_name]
            d = param_distribution
            rng = self._rng
            if isinstance(d, optuna.distributions.CategoricalDistribution):
                others = [c for c in d.choices if c != value]
                if others and rng.random_sample() < 0.2:
                    return others[rng.randint(len(others))]
                return value
            if isinstance(d, optuna.distributions.IntDistribution):
                if rng.random_sample() < 0.3:
                    value = int(np.clip(value + rng.choice((-1, 1)), d.low, d.high))
                return value
            lo, hi = d.low, d.high
            x = value + rng.normal(0.0, 0.1 * (hi - lo))
            while x < lo or x > hi:  # fold back into [lo, hi]
                x = 2 * lo - x if x < lo else 2 * hi - x
            return float(x)

        def after_trial(self, study: Any, trial: Any, state: Any, values: Any) -> None:
            self._parents.pop(trial.number, None)
            self._tpe.after_trial(study, trial, state, values)

    return _LocalTPE()


@dataclass(frozen=True)
class Task:
    sampler: str
    variant: str
    seed: int
    trials: int

    @property
    def key(self) -> str:
        return f"{self.sampler}-{self.variant}-seed{self.seed}-n{self.trials}"


def make_sampler(name: str, seed: int) -> Any:
    """The sampler ``name`` of :data:`SAMPLERS` with ``seed``. Each reads the trials'
    constraints where they have any (Optuna 5's ``Trial.set_constraint``; ``random``
    ignores them)."""
    import optuna

    from ocptune.tuner.study import make_sampler as ocptune_sampler

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)
        if name == "ocptune":
            return ocptune_sampler(seed)
        if name == "tpe_mv":  # ocptune's default before this bench
            return optuna.samplers.TPESampler(
                multivariate=True, group=True, constant_liar=True, seed=seed
            )
        if name == "tpe":
            return optuna.samplers.TPESampler(seed=seed)
        if name == "tpe_mv1":  # multivariate without group (conditional params independent)
            return optuna.samplers.TPESampler(multivariate=True, constant_liar=True, seed=seed)
        if name == "tpe_ei":  # more candidates per sample: exploits its model harder
            return optuna.samplers.TPESampler(n_ei_candidates=96, constant_liar=True, seed=seed)
        if name in LOCAL_SHARES:  # TPE beside a Pareto local search
            return _local_tpe(seed, LOCAL_SHARES[name])
        if name == "nsga2":
            return optuna.samplers.NSGAIISampler(seed=seed)
        if name == "gp":
            return optuna.samplers.GPSampler(seed=seed)
        if name == "random":
            return optuna.samplers.RandomSampler(seed=seed)
    raise ValueError(f"unknown sampler {name!r}; choose from {', '.join(SAMPLERS)}")


def suggest_for(variant: str, space: Any, period: float) -> Any:
    """``space.suggest``, or for the :data:`POOLED` variants the same through
    :class:`_Pooled` (one horizon over the union of the interval counts' ranges)."""
    if variant not in POOLED:
        return space.suggest
    lo, hi = space.intervals
    ranges = [space.horizon_range(n, period) for n in range(lo, hi + 1)]
    union = (min(r[0] for r in ranges), max(r[1] for r in ranges))

    def suggest(trial: Any, period: float) -> Any:
        return space.suggest(_Pooled(trial, union, shares=variant == "pool_hs"), period)

    return suggest


def classic_grids(space: Any, period: float) -> list[dict[str, Any]]:
    """The ``classic`` variant's start, from the space alone (any scenario's): the classical
    transcriptions, each N_l of the space (1: multiple shooting, 2: trapezoidal, ...) on
    uniform borders with the fewest, the middle and the most intervals, at the middle of
    the horizons that interval count allows; TPE's 10 startup trials count them."""
    lo, hi = space.intervals
    out = []
    for n_nodes in space.nodes:
        for n in sorted({lo, (lo + hi) // 2, hi}):
            t_lo, t_hi = space.horizon_range(n, period)
            out.append({"n_nodes": n_nodes, "lengths": [(t_lo + t_hi) / 2 / n] * n})
    return out


def _spec(config: Mapping[str, Any]) -> Any:
    from ocptune.tuner.spec import StudySpec

    opts = {"plant": config["plant"]}
    return StudySpec(
        scenarios=SCENARIOS,
        scenario_options={s: opts for s in SCENARIOS},
        sim_time=config["sim_time"],
        n_trials=config["trials"],
        clock=config.get("clock", "cpu"),
    )


def run_task(task: Task, config: Mapping[str, Any], baseline: dict[str, Any]) -> dict[str, Any]:
    """Run one study in this process and return its record (every trial's outcome)."""
    return run_together([task], config, baseline)[0]


def run_together(
    tasks: Sequence[Task], config: Mapping[str, Any], baseline: dict[str, Any]
) -> list[dict[str, Any]]:
    """Run the studies of ``tasks`` in this process, one trial of each in turn (the first
    of a round alternating), and return their records: interleaved, they see the same
    load of the machine, so their J1 drift together (``--interleave``)."""
    steps = [_steps(task, config, baseline) for task in tasks]
    records: list[dict[str, Any] | None] = [None] * len(tasks)
    turn = 0
    while any(r is None for r in records):
        order = list(range(len(steps)))
        for i in order if turn % 2 == 0 else order[::-1]:
            if records[i] is not None:
                continue
            try:
                next(steps[i])
            except StopIteration as done:
                records[i] = done.value
        turn += 1
    return [r for r in records if r is not None]


def _steps(
    task: Task, config: Mapping[str, Any], baseline: dict[str, Any]
) -> Generator[None, None, dict[str, Any]]:
    """One study, a trial per step; its record is the generator's return value."""
    import optuna
    from optuna.trial import TrialState

    from ocptune.tuner import fidelity
    from ocptune.tuner.errors import InfeasibleCandidate
    from ocptune.tuner.objective import CONSTRAINT_ATTR, CONSTRAINT_NAMES, Evaluator
    from ocptune.tuner.study import configuration_params, set_trial_constraints

    optuna.logging.set_verbosity(optuna.logging.ERROR)  # GP's fallback note, every trial
    warnings.simplefilter("ignore")
    spec = _spec(config)
    constraints = task.variant == "constraints"
    evaluator = Evaluator(spec, constraints=constraints)
    evaluator.set_local_baseline(baseline)  # the bench's one baseline: J1 and J2 alike
    short = None
    if task.variant == "fidelity":  # the short run, against a baseline of its own length
        short = Evaluator(_spec({**config, "sim_time": config["short_time"]}))
        # the same scenarios and NLPs (a spec differing only in sim_time): built once
        short.scenarios = evaluator.scenarios
        short._solvers = evaluator._solvers
        short.set_local_baseline(config["short_baseline"])
    period = next(iter(evaluator.scenarios.values())).control_period
    study = optuna.create_study(
        directions=["minimize", "minimize"],
        sampler=make_sampler(task.sampler, task.seed),
    )
    rule = task.variant == "short"
    if rule:  # the shipped rule: the evaluator pauses its loops at short_time
        import dataclasses

        spec = dataclasses.replace(spec, short_time=config["short_time"])
        evaluator = Evaluator(spec)
        baseline = {n: {**baseline[n], "short": config["short_baseline"][n]} for n in baseline}
        evaluator.set_local_baseline(baseline)
    if task.variant == "classic":
        for i, grid in enumerate(classic_grids(spec.space, period)):
            study.enqueue_trial(
                configuration_params(spec.space, period, grid, where=f"classic {i}")
            )
    if task.variant == "seeded":
        for i, grid in enumerate(SEED_GRIDS):
            study.enqueue_trial(configuration_params(spec.space, period, grid, where=f"seed {i}"))
    suggest = suggest_for(task.variant, spec.space, period)
    trials: list[dict[str, Any]] = []
    t_run = time.perf_counter()
    own = 0.0  # this study's own seconds (interleaved studies share the wall time)
    # parallel: two workers' pipeline, each trial asked (and sampled) while the one before
    # it is still being evaluated, as a second worker asks while the first computes
    ahead: tuple[Any, Any, int] | None = None
    for k in range(task.trials):
        if k:
            yield
        t0 = time.perf_counter()
        if ahead is None:
            running = len(study.get_trials(deepcopy=False, states=(TrialState.RUNNING,)))
            trial = study.ask()
            candidate = suggest(trial, period)
        else:
            trial, candidate, running = ahead
        if task.variant == "parallel" and k + 1 < task.trials:
            # `trial` is RUNNING now: constant liar sees it when the next is sampled
            ahead_running = len(study.get_trials(deepcopy=False, states=(TrialState.RUNNING,)))
            nxt = study.ask()
            ahead = (nxt, suggest(nxt, period), ahead_running)
        else:
            ahead = None
        t1 = time.perf_counter()
        row: dict[str, Any] = {
            "number": trial.number,
            # other trials RUNNING when it was sampled (parallel: the one before it)
            "running_at_ask": running,
            "n_nodes": candidate.n_nodes,
            "lengths": [round(v, 6) for v in candidate.lengths],
        }
        if short is not None:
            row["short"] = _short_run(short, candidate, config["short_baseline"])
        front = fidelity.front_short_values(study) if rule else None
        t_full = time.perf_counter()
        try:
            evaluation = evaluator.evaluate(candidate, baseline, front)
        except InfeasibleCandidate as exc:
            t2 = time.perf_counter()
            study.tell(trial, state=TrialState.PRUNED)
            row.update(state="pruned", reason=exc.reason)
            if rule and "short_values" in exc.attrs:
                row["short_values"] = exc.attrs["short_values"]
        except Exception as exc:  # a fault, not the candidate's: the worker records FAIL
            t2 = time.perf_counter()
            study.tell(trial, state=TrialState.FAIL)
            row.update(state="failed", reason=f"{type(exc).__name__}: {exc}")
        else:
            t2 = time.perf_counter()
            if CONSTRAINT_ATTR in evaluation.attrs:
                trial.set_user_attr(CONSTRAINT_ATTR, evaluation.attrs[CONSTRAINT_ATTR])
                set_trial_constraints(trial, evaluation.attrs[CONSTRAINT_ATTR])
            if rule and "short_values" in evaluation.attrs:
                trial.set_user_attr("short_values", evaluation.attrs["short_values"])
                row["short_values"] = evaluation.attrs["short_values"]
            values = list(evaluation.values)
            if config.get("repeats", 1) > 1:  # --repeats: the median of R closed loops
                values = _repeated(evaluator, candidate, baseline, values, config["repeats"])
                row["repeat_values"] = values[2:]
                values = values[:2]
                t2 = time.perf_counter()
            study.tell(trial, values)
            row.update(state="complete", values=values)
            if CONSTRAINT_ATTR in evaluation.attrs:
                row["constraint"] = evaluation.attrs[CONSTRAINT_ATTR]
                # what the sampler read back (Optuna's trial.constraints)
                stored = study.get_trials(deepcopy=False)[trial.number].constraints
                row["stored_constraints"] = [stored[n] for n in CONSTRAINT_NAMES]
        row["sample_s"] = t1 - t0
        row["evaluate_s"] = t2 - t_full
        trials.append(row)
        own += time.perf_counter() - t0
        if (k + 1) % 25 == 0 or k + 1 == task.trials:
            done = sum(r["state"] == "complete" for r in trials)
            _log(
                f"{task.key}: {k + 1}/{task.trials} trials ({done} complete) in "
                f"{time.perf_counter() - t_run:.0f} s"
            )
    return {
        "task": task.__dict__,
        "commit": config["commit"],
        "seconds": own,
        "trials": trials,
    }


def _repeated(
    evaluator: Any, candidate: Any, baseline: dict[str, Any], first: list[float], repeats: int
) -> list[float]:
    """``[median J1, median J2, *each repeat's (J1, J2)]`` of ``first`` and ``repeats`` - 1
    more closed loops of ``candidate`` (a repeat that fails is left out)."""
    from ocptune.tuner.errors import InfeasibleCandidate

    runs = [first]
    for _ in range(repeats - 1):
        try:
            runs.append(list(evaluator.evaluate(candidate, baseline).values))
        except InfeasibleCandidate:
            continue
    med = np.median(np.asarray(runs, dtype=float), axis=0)
    return [float(med[0]), float(med[1]), *(v for r in runs for v in r)]


def _short_run(evaluator: Any, candidate: Any, baseline: dict[str, Any]) -> dict[str, Any]:
    """The ``fidelity`` variant's short run of ``candidate``: its state, values, seconds."""
    from ocptune.tuner.errors import InfeasibleCandidate

    t0 = time.perf_counter()
    try:
        evaluation = evaluator.evaluate(candidate, baseline)
    except InfeasibleCandidate as exc:
        return {"state": "pruned", "reason": exc.reason, "evaluate_s": time.perf_counter() - t0}
    except Exception as exc:
        reason = f"{type(exc).__name__}: {exc}"
        return {"state": "failed", "reason": reason, "evaluate_s": time.perf_counter() - t0}
    # per scenario too (J1, J2 ratios): for rules that decide on the first scenario alone
    per = {
        n: [evaluation.attrs[f"{n}_q95_ratio"], evaluation.attrs[f"{n}_cost_ratio"]]
        for n in SCENARIOS
    }
    return {
        "state": "complete",
        "values": list(evaluation.values),
        "scenarios": per,
        "evaluate_s": time.perf_counter() - t0,
    }


def _worker(args: tuple[tuple[Task, ...], dict[str, Any], dict[str, Any], str]) -> str:
    tasks, config, baseline, out = args
    records = run_together(tasks, config, baseline)
    for task, record in zip(tasks, records, strict=True):
        path = Path(out) / "runs" / f"{task.key}.json"
        tmp = path.with_suffix(".tmp")
        tmp.write_text(json.dumps(record))
        os.replace(tmp, path)  # atomic: a run file is whole or absent
    return ", ".join(t.key for t in tasks)


def _check_worker(args: tuple[str, dict[str, Any], dict[str, Any], str]) -> str:
    """``--check-stopped``: evaluate in full the candidates a ``short`` run stopped as
    dominated (as ``plain`` evaluates them) and store their outcomes in
    ``DIR/stopped/<key>.json``."""
    key, config, baseline, out = args
    from ocptune.tuner.errors import InfeasibleCandidate
    from ocptune.tuner.objective import Evaluator
    from ocptune.tuner.space import Candidate

    warnings.simplefilter("ignore")
    record = json.loads((Path(out) / "runs" / f"{key}.json").read_text())
    evaluator = Evaluator(_spec(config))
    evaluator.set_local_baseline(baseline)
    rows = []
    for t in record["trials"]:
        if t["state"] != "pruned" or "dominated" not in t.get("reason", ""):
            continue
        candidate = Candidate(n_nodes=t["n_nodes"], lengths=tuple(t["lengths"]))
        try:
            values = list(evaluator.evaluate(candidate, baseline).values)
        except InfeasibleCandidate as exc:
            rows.append({"number": t["number"], "state": "pruned", "reason": exc.reason})
            continue
        rows.append({"number": t["number"], "state": "complete", "values": values})
    path = Path(out) / "stopped" / f"{key}.json"
    path.parent.mkdir(exist_ok=True)
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(rows))
    os.replace(tmp, path)
    return key


def check_stopped(
    records: Sequence[Mapping[str, Any]], checks: Mapping[str, Sequence[Mapping[str, Any]]]
) -> dict[str, Any] | None:
    """How many of the candidates the ``short`` runs stopped would have been Pareto trials:
    each stopped candidate evaluated in full (``checks[key]``) against its run's final front
    (its completed trials and the other stopped ones) and against the union front of every
    run of the directory."""
    everything = [p for r in records for p in _feasible_points(r["trials"]) if p is not None]
    if not checks or not everything:
        return None
    union = non_dominated(np.asarray(everything))
    evaluated = on_run = on_union = 0
    seeds_losing = 0
    runs = 0
    for r in records:
        key = Task(**r["task"]).key
        if r["task"]["variant"] != "short" or key not in checks:
            continue
        runs += 1
        mine = [p for p in _feasible_points(r["trials"]) if p is not None]
        full = [
            np.asarray(c["values"], dtype=float) for c in checks[key] if c["state"] == "complete"
        ]
        evaluated += len(checks[key])
        pool = mine + full
        lost = [q for q in full if not any(_dominates(o, q) for o in pool)]
        on_run += len(lost)
        seeds_losing += bool(lost)
        on_union += sum(1 for q in full if not any(_dominates(o, q) for o in union))
    return {
        "runs": runs,
        "evaluated": evaluated,
        "on_run_front": on_run,
        "runs_losing": seeds_losing,
        "on_union_front": on_union,
    }


# ------------------------------------------------------------------------------------------
# the baseline and the output directory
# ------------------------------------------------------------------------------------------


def measure_baseline(config: Mapping[str, Any], repeats: int = 3) -> dict[str, Any]:
    """Per scenario the figures of the median (by J1's figure, the q95 of the clock's
    solve times) of ``repeats`` baseline measurements."""
    from ocptune.tuner.objective import Evaluator
    from ocptune.tuner.spec import CLOCK_KEYS

    ev = Evaluator(_spec(config))
    runs = [ev.run_baseline() for _ in range(repeats)]
    key = CLOCK_KEYS[ev.spec.clock]
    out = {}
    for name in SCENARIOS:
        ranked = sorted(runs, key=lambda r: r[name][key])
        out[name] = ranked[len(ranked) // 2][name]
    return json.loads(json.dumps(out, default=float))


def _prepare(out: Path, config: dict[str, Any]) -> dict[str, Any]:
    """The output directory's baseline, measured now if it has none; refuses a directory
    made for another evaluation."""
    (out / "runs").mkdir(parents=True, exist_ok=True)
    cfg_path, base_path = out / "config.json", out / "baseline.json"
    fixed = {k: config[k] for k in ("sim_time", "plant")}
    if config.get("repeats", 1) != 1:  # an evaluation of its own (older dirs have 1)
        fixed["repeats"] = config["repeats"]
    if config.get("clock", "cpu") != "cpu":  # likewise (older dirs are on the CPU clock)
        fixed["clock"] = config["clock"]
    if cfg_path.exists():
        stored = json.loads(cfg_path.read_text())
        if stored != fixed:
            raise SystemExit(
                f"{out} holds runs of another evaluation ({stored}, asked: {fixed}): give "
                "another --out, or delete it."
            )
    else:
        cfg_path.write_text(json.dumps(fixed))
    if base_path.exists():
        return dict(json.loads(base_path.read_text()))
    _log("measuring the baseline (3 times per scenario) ...")
    baseline = measure_baseline(config)
    base_path.write_text(json.dumps(baseline))
    return baseline


def _prepare_short(out: Path, config: dict[str, Any]) -> dict[str, Any]:
    """The baseline of the ``fidelity`` variant's short runs (``--short-time`` seconds)."""
    path = out / f"baseline_short-{config['short_time']:g}s.json"
    if path.exists():
        return dict(json.loads(path.read_text()))
    _log(f"measuring the {config['short_time']:g} s baseline (3 times per scenario) ...")
    baseline = measure_baseline({**config, "sim_time": config["short_time"]})
    path.write_text(json.dumps(baseline))
    return baseline


# ------------------------------------------------------------------------------------------
# analysis
# ------------------------------------------------------------------------------------------


def _feasible_points(trials: Sequence[Mapping[str, Any]]) -> list[np.ndarray | None]:
    """Per trial its (J1, J2) if it is a feasible completed trial, else None."""
    out: list[np.ndarray | None] = []
    for r in trials:
        ok = r["state"] == "complete" and max(r.get("constraint") or [0.0]) <= 0
        out.append(np.asarray(r["values"], dtype=float) if ok else None)
    return out


def hv_history(trials: Sequence[Mapping[str, Any]]) -> list[float]:
    """HV of the feasible completed trials after each trial."""
    hv, front = [], np.zeros((0, 2))
    for p in _feasible_points(trials):
        if p is not None:
            front = non_dominated(np.vstack([front, p]))
        hv.append(hypervolume(front) if len(front) else 0.0)
    return hv


def recommended_j2(trials: Sequence[Mapping[str, Any]], n: int, budget: float = 1.0) -> float:
    """What a user is recommended after ``n`` trials (``ocptune report``'s rule): the
    lowest J2 among the feasible completed trials with J1 <= ``budget``; nan if none."""
    j2 = [p[1] for p in _feasible_points(trials[:n]) if p is not None and p[0] <= budget]
    return float(min(j2)) if j2 else math.nan


def front_after(trials: Sequence[Mapping[str, Any]], n: int) -> np.ndarray:
    pts = [p for p in _feasible_points(trials[:n]) if p is not None]
    return non_dominated(np.asarray(pts)) if pts else np.zeros((0, 2))


def _quartiles(values: Sequence[float]) -> dict[str, float]:
    q = np.percentile(np.asarray(values, dtype=float), [25, 50, 75])
    return {"q25": float(q[0]), "median": float(q[1]), "q75": float(q[2]), "n": len(values)}


def analyse(records: Sequence[dict[str, Any]], trials: int) -> dict[str, Any]:
    """HV and IGD per (sampler, variant) at the checkpoints (those a row's runs reach);
    wins of ``ocptune``; the goal's ratio; the multi-fidelity replay."""
    longest = max([trials, *(len(r["trials"]) for r in records)])
    checkpoints = sorted({c for c in CHECKPOINTS if c <= longest} | {trials, longest})
    everything = [p for r in records for p in _feasible_points(r["trials"]) if p is not None]
    union = non_dominated(np.asarray(everything)) if everything else np.zeros((0, 2))
    inside = union[np.all(union <= np.asarray(REFERENCE), axis=1)] if len(union) else union
    union_hv = hypervolume(union)
    groups: dict[tuple[str, str], list[dict[str, Any]]] = {}
    for r in records:
        groups.setdefault((r["task"]["sampler"], r["task"]["variant"]), []).append(r)
    rows = []
    for (sampler, variant), runs in sorted(groups.items(), key=lambda kv: _order(kv[0])):
        runs = sorted(runs, key=lambda r: r["task"]["seed"])
        histories = [hv_history(r["trials"]) for r in runs]
        row: dict[str, Any] = {
            "sampler": sampler,
            "variant": variant,
            "seeds": [r["task"]["seed"] for r in runs],
            "hv": {},
            "igd": {},
            "recommended": {},
            "history": histories,
            "spent": [np.cumsum([t["evaluate_s"] for t in r["trials"]]).tolist() for r in runs],
        }
        for c in checkpoints:
            if any(len(h) < c for h in histories):
                continue
            row["hv"][c] = _quartiles([h[c - 1] for h in histories])
            if len(inside):
                row["igd"][c] = _quartiles([igd(front_after(r["trials"], c), inside) for r in runs])
            row["recommended"][c] = _quartiles([recommended_j2(r["trials"], c) for r in runs])
        states = [t["state"] for r in runs for t in r["trials"]]
        row["pruned"] = states.count("pruned")
        row["failed"] = states.count("failed")
        row["infeasible_complete"] = sum(
            1
            for r in runs
            for t in r["trials"]
            if t["state"] == "complete" and max(t.get("constraint") or [0.0]) > 0
        )
        row["sample_s_median"] = float(
            np.median([t["sample_s"] for r in runs for t in r["trials"]])
        )
        row["evaluate_s_median"] = float(
            np.median([t["evaluate_s"] for r in runs for t in r["trials"]])
        )
        row["run_minutes_median"] = float(np.median([r["seconds"] for r in runs]) / 60)
        row["dominated"] = sum(
            1
            for r in runs
            for t in r["trials"]
            if t["state"] == "pruned" and "dominated" in t.get("reason", "")
        )
        row["evaluate_s_total"] = _quartiles(
            [sum(t["evaluate_s"] for t in r["trials"]) for r in runs]
        )
        row["reach_s"] = {}
        for share in REACH:
            times = [
                _reach_s(r["trials"], h, share * union_hv)
                for r, h in zip(runs, histories, strict=True)
            ]
            got = [t for t in times if t is not None]
            row["reach_s"][share] = {
                **(_quartiles(got) if got else {"median": math.nan}),
                "reached": len(got),
                "runs": len(runs),
            }
        rows.append(row)
    return {
        "reference": list(REFERENCE),
        "checkpoints": checkpoints,
        "repeats": _repeats(records),
        "loop_spread": loop_spread(records),
        "twins": twin_runs(records),
        "union_front": union.tolist(),
        "union_hv": union_hv,
        "rows": rows,
        "wins": _wins(groups, trials, union_hv),
        "wins_over_tpe": _wins_over_tpe(groups, trials, union_hv),
        "goal": _goal(groups),
        "fidelity": [
            {"sampler": sampler, **fidelity_replay(r, m)}
            for m in MARGINS
            for (sampler, variant), runs in sorted(groups.items())
            if variant == "fidelity"
            for r in runs
        ],
        "fidelity_ranks": fidelity_ranks(records),
        "paired": paired(groups),
    }


def paired(groups: Mapping[tuple[str, str], list[dict[str, Any]]]) -> list[dict[str, Any]]:
    """Per sampler and seed with a ``plain`` and a ``short`` run: the evaluation seconds
    each needs to reach the ``plain`` run's final HV (``short_s`` None if it never does),
    and the ``short`` run's final HV over the ``plain`` run's."""
    out = []
    for (sampler, variant), runs in sorted(groups.items()):
        if variant != "short":
            continue
        plain = {r["task"]["seed"]: r for r in groups.get((sampler, "plain"), [])}
        for r in sorted(runs, key=lambda r: r["task"]["seed"]):
            base = plain.get(r["task"]["seed"])
            if base is None:
                continue
            hp, hs = hv_history(base["trials"]), hv_history(r["trials"])
            target = hp[-1]
            out.append(
                {
                    "sampler": sampler,
                    "seed": r["task"]["seed"],
                    "plain_s": _reach_s(base["trials"], hp, target),
                    "short_s": _reach_s(r["trials"], hs, target),
                    "hv_ratio": hs[-1] / target if target else math.nan,
                    "seconds_ratio": sum(t["evaluate_s"] for t in r["trials"])
                    / sum(t["evaluate_s"] for t in base["trials"]),
                }
            )
    return out


#: shares of the union front's HV whose evaluation time to reach is reported per row
REACH = (0.95, 0.98, 0.99)


def _reach_s(
    trials: Sequence[Mapping[str, Any]], history: Sequence[float], hv: float
) -> float | None:
    """Evaluation seconds (the trials' ``evaluate_s`` summed) until the run's HV reaches
    ``hv``; None if it never does."""
    spent = 0.0
    for t, h in zip(trials, history, strict=True):
        spent += t["evaluate_s"]
        if h >= hv:
            return spent
    return None


def _goal(groups: Mapping[tuple[str, str], list[dict[str, Any]]]) -> dict[str, Any] | None:
    """The issue's goal: the default's median HV at 150 trials against the previous
    default's (``tpe_mv``) median at 600, the seed's budget (plain variant; where the
    default's own runs reach 600, against those)."""
    before = "tpe_mv" if ("tpe_mv", "plain") in groups else "ocptune"
    long = [r for r in groups.get((before, "plain"), []) if len(r["trials"]) >= 600]
    mine = [r for r in groups.get(("ocptune", "plain"), []) if len(r["trials"]) >= 150]
    if not long or not mine:
        return None
    at150 = float(np.median([hv_history(r["trials"])[149] for r in mine]))
    at600 = float(np.median([hv_history(r["trials"])[599] for r in long]))
    return {
        "seeds": len(mine),
        "against": before,
        "against_seeds": len(long),
        "hv150": at150,
        "hv600": at600,
        "ratio": at150 / at600,
    }


def _dominates(a: np.ndarray, b: np.ndarray) -> bool:
    return bool(np.all(a <= b) and np.any(a < b))


def fidelity_replay(record: Mapping[str, Any], margin: float) -> dict[str, Any]:
    """Replay the multi-fidelity rule on one ``fidelity`` run (see the module docstring).

    In trial order: a candidate whose short run is not complete, or whose short-run
    objectives are dominated by those of a trial on the current front (the kept feasible
    trials' non-dominated set, by their full runs) times ``1 + margin``, is stopped and
    costs its short run's seconds; otherwise it is kept and costs its full run's (a rule
    that continues the closed loop from the short run; ``*_rerun``: one that runs the
    kept candidate again from the start, short + full: the two bound the saving). Returns
    the stopped trials, the final Pareto trials (of the run without the rule) among them,
    the seconds with and without the rule, and when each reaches the run's final HV.
    """
    trials = record["trials"]
    points = _feasible_points(trials)
    feasible = [(i, p) for i, p in enumerate(points) if p is not None]
    final = {i for i, p in feasible if not any(_dominates(q, p) for _, q in feasible)}
    front: list[int] = []  # the kept trials' non-dominated set, by their full runs
    stopped: set[int] = set()
    t_plain = t_rule = t_rerun = 0.0
    plain_pts: list[np.ndarray] = []
    curve_plain: list[tuple[float, float]] = []
    curve_rule: list[tuple[float, float]] = []
    curve_rerun: list[tuple[float, float]] = []
    for i, r in enumerate(trials):
        s = r.get("short") or {"state": "failed", "evaluate_s": 0.0}
        stop = s["state"] != "complete"
        if not stop:
            mine = np.asarray(s["values"], dtype=float)
            for k in front:
                theirs = trials[k].get("short") or {}
                if theirs.get("state") == "complete" and _dominates(
                    (1 + margin) * np.asarray(theirs["values"], dtype=float), mine
                ):
                    stop = True
                    break
        t_plain += r["evaluate_s"]
        if stop:
            stopped.add(i)
            t_rule += s["evaluate_s"]
            t_rerun += s["evaluate_s"]
        else:
            t_rule += r["evaluate_s"]
            t_rerun += s["evaluate_s"] + r["evaluate_s"]
            p = points[i]
            if p is not None and not any(_dominates(points[k], p) for k in front):  # type: ignore[arg-type]
                front = [k for k in front if not _dominates(p, points[k])]  # type: ignore[arg-type]
                front.append(i)
        if points[i] is not None:
            plain_pts.append(points[i])  # type: ignore[arg-type]
        hv_p = hypervolume(non_dominated(np.asarray(plain_pts))) if plain_pts else 0.0
        hv_r = hypervolume(np.asarray([points[k] for k in front])) if front else 0.0
        curve_plain.append((t_plain, hv_p))
        curve_rule.append((t_rule, hv_r))
        curve_rerun.append((t_rerun, hv_r))
    target = curve_plain[-1][1]

    def reach(curve: list[tuple[float, float]], share: float) -> float | None:
        return next((t for t, hv in curve if target and hv >= share * target), None)

    return {
        "seed": record["task"]["seed"],
        "margin": margin,
        "trials": len(trials),
        "stopped": len(stopped),
        "pareto": len(final),
        "pareto_stopped": len(final & stopped),
        "seconds_plain": t_plain,
        "seconds_rule": t_rule,
        "seconds_rerun": t_rerun,
        "hv_plain": target,
        "hv_rule": curve_rule[-1][1],
        "reach99_plain_s": reach(curve_plain, 0.99),
        "reach99_rule_s": reach(curve_rule, 0.99),
        "reach99_rerun_s": reach(curve_rerun, 0.99),
        "reach100_plain_s": reach(curve_plain, 1.0),
        "reach100_rule_s": reach(curve_rule, 1.0),
        "reach100_rerun_s": reach(curve_rerun, 1.0),
    }


def loop_spread(records: Sequence[dict[str, Any]]) -> dict[str, Any] | None:
    """How far the J1 of one candidate's repeated closed loops (``--repeats``) spread:
    quartiles of (max - min) / median over the candidates whose loops all ran, and in how
    many of them J2 was the same every time (None without repeats)."""
    runs = [
        (np.asarray(rv[0::2], dtype=float), np.asarray(rv[1::2], dtype=float))
        for r in records
        for t in r["trials"]
        if len(rv := t.get("repeat_values") or []) >= 4
    ]
    loops = max((len(j1) for j1, _ in runs), default=0)
    full = [(j1, j2) for j1, j2 in runs if len(j1) == loops]  # not those with a failed loop
    spreads = [float((j1.max() - j1.min()) / np.median(j1)) for j1, _ in full]
    same = sum(bool(np.all(j2 == j2[0])) for _, j2 in full)
    if not spreads:
        return None
    return {**_quartiles(spreads), "loops": loops, "j2_same": same}


def twin_runs(records: Sequence[dict[str, Any]]) -> dict[str, Any] | None:
    """The same sampler twice: ``ocptune`` and ``tpe`` sample alike with one worker, so
    their runs of one seed and variant ask the same candidates until a told value differs
    enough to change a sample. Per such pair the first trial whose candidate differs, and
    the J1 difference |a - b| / b of the candidates both evaluated before it (the
    evaluation's own noise); None without such pairs."""
    runs = {(r["task"]["sampler"], r["task"]["variant"], r["task"]["seed"]): r for r in records}
    first, noise = [], []
    for (sampler, variant, seed), a in sorted(runs.items()):
        b = runs.get(("tpe", variant, seed))
        if sampler != "ocptune" or b is None or variant == "parallel":  # parallel: liar acts
            continue
        k = 0
        for x, y in zip(a["trials"], b["trials"], strict=False):
            if (x["n_nodes"], x["lengths"]) != (y["n_nodes"], y["lengths"]):
                break
            if x["state"] == y["state"] == "complete":
                noise.append(abs(x["values"][0] - y["values"][0]) / y["values"][0])
            k += 1
        first.append(k)
    if not first:
        return None
    return {
        "pairs": len(first),
        "first_differing": _quartiles(first),
        "j1_difference": _quartiles(noise) if noise else None,
    }


def _repeats(records: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
    """The noise of the evaluation: the ``seeded`` runs all start with :data:`SEED_GRIDS`,
    so each grid is evaluated once per such run; per grid its J1 and J2 over those runs
    (J2 is deterministic, J1 a measured time on a shared machine)."""
    seeded = [r for r in records if r["task"]["variant"] == "seeded"]
    out = []
    for i, grid in enumerate(SEED_GRIDS):
        done = [r["trials"][i] for r in seeded if len(r["trials"]) > i]
        values = [t["values"] for t in done if t["state"] == "complete"]
        if not values:
            continue
        j1, j2 = (np.asarray(v, dtype=float) for v in zip(*values, strict=True))
        out.append(
            {
                "grid": grid,
                "runs": len(done),
                "complete": len(values),
                "J1": {"min": j1.min(), "median": float(np.median(j1)), "max": j1.max()},
                "J2": {"min": j2.min(), "median": float(np.median(j2)), "max": j2.max()},
            }
        )
    return json.loads(json.dumps(out, default=float))


def _order(key: tuple[str, str]) -> tuple[int, int]:
    sampler, variant = key
    return (
        VARIANTS.index(variant) if variant in VARIANTS else 99,
        SAMPLERS.index(sampler) if sampler in SAMPLERS else 99,
    )


def _differences(
    mine: Mapping[int, float], theirs: Mapping[int, float], seeds: Sequence[int], union_hv: float
) -> dict[str, float]:
    """The paired HV differences ``mine - theirs`` over ``seeds``, in points (per cent) of
    the union front's HV: their median and mean absolute value (what a difference between
    two samplers is to be read against: the same sampler twice, ``ocptune`` against ``tpe``
    with one worker, gives the evaluation's own spread)."""
    d = np.asarray([mine[k] - theirs[k] for k in seeds], dtype=float) * 100 / union_hv
    if not len(d):
        return {"diff_median": math.nan, "diff_abs_mean": math.nan}
    return {"diff_median": float(np.median(d)), "diff_abs_mean": float(np.mean(np.abs(d)))}


def _wins(
    groups: Mapping[tuple[str, str], list[dict[str, Any]]], trials: int, union_hv: float
) -> list[dict]:
    """Per variant, in how many seeds ``ocptune`` has a higher HV than each other sampler
    at 100 trials (or at --trials if fewer), paired by seed."""
    at = min([100, trials, *(len(r["trials"]) for rs in groups.values() for r in rs)])
    out = []
    for (sampler, variant), runs in groups.items():
        if sampler == "ocptune" or ("ocptune", variant) not in groups:
            continue
        mine, theirs = _hv_at(groups[("ocptune", variant)], at), _hv_at(runs, at)
        seeds = sorted(set(mine) & set(theirs))
        out.append(
            {
                "variant": variant,
                "against": sampler,
                "at": at,
                "seeds": len(seeds),
                "ocptune_higher": sum(mine[s] > theirs[s] for s in seeds),
                **_differences(mine, theirs, seeds, union_hv),
            }
        )
    return sorted(out, key=lambda w: _order((w["against"], w["variant"])))


def _hv_at(runs: Sequence[Mapping[str, Any]], at: int) -> dict[int, float]:
    """Seed -> HV after ``at`` trials."""
    return {r["task"]["seed"]: hv_history(r["trials"])[at - 1] for r in runs}


def _wins_over_tpe(
    groups: Mapping[tuple[str, str], list[dict[str, Any]]], trials: int, union_hv: float
) -> list[dict[str, Any]]:
    """Per variant and sampler but ``tpe`` and ``ocptune``: in how many seeds it has a
    higher HV than ``TPESampler()`` (``tpe``) at 100 trials (or fewer), paired by seed —
    the candidates for a default that beats Optuna's."""
    at = min([100, trials, *(len(r["trials"]) for rs in groups.values() for r in rs)])
    out = []
    for (sampler, variant), runs in sorted(groups.items(), key=lambda kv: _order(kv[0])):
        # a sampler against TPESampler() in the same variant; a change of the space or
        # its start (SPACE_VARIANTS) of either TPE against TPESampler()'s plain runs
        space_change = variant in SPACE_VARIANTS
        against = ("tpe", "plain") if space_change else ("tpe", variant)
        if (sampler in ("tpe", "ocptune") and not space_change) or against not in groups:
            continue
        tpe, mine = _hv_at(groups[against], at), _hv_at(runs, at)
        seeds = sorted(set(mine) & set(tpe))
        out.append(
            {
                "sampler": sampler,
                "variant": variant,
                "at": at,
                "seeds": len(seeds),
                "against": against[1],
                "higher": sum(mine[k] > tpe[k] for k in seeds),
                **_differences(mine, tpe, seeds, union_hv),
            }
        )
    return out


def plot(result: dict[str, Any], path: Path) -> None:
    """HV over trials as the gap to the union front's HV (log scale, lower is better): the
    samplers differ by a few per cent of HV, which a linear HV axis from 0 hides."""
    hv_figure(result).savefig(path, dpi=110)


def hv_figure(result: dict[str, Any]) -> Any:
    """:func:`plot`'s figure: a panel per variant, the title wrapped to the figure's width."""
    import textwrap

    from matplotlib.figure import Figure

    variants = [v for v in VARIANTS if any(r["variant"] == v for r in result["rows"])]
    fig = Figure(figsize=(5.2 * len(variants), 4.2), layout="constrained")
    axes = fig.subplots(1, len(variants), squeeze=False, sharey=True)[0]
    colours = dict(
        zip(SAMPLERS, ("C3", "C1", "C0", "C2", "C4", "C7", "C5", "C6", "C8", "C9"), strict=True)
    )
    floor = 1e-3  # a gap of 0 (the run found the whole union front) drawn here
    for ax, variant in zip(axes, variants, strict=True):
        for row in (r for r in result["rows"] if r["variant"] == variant):
            gap = np.maximum(result["union_hv"] - np.asarray(row["history"], dtype=float), floor)
            x = np.arange(1, gap.shape[1] + 1)
            q25, med, q75 = np.percentile(gap, [25, 50, 75], axis=0)
            c = colours.get(row["sampler"], "k")
            ax.plot(x, med, color=c, label=f"{row['sampler']} ({gap.shape[0]} seeds)")
            ax.fill_between(x, q25, q75, color=c, alpha=0.2, linewidth=0)
        # a change of the space or its start is counted against TPESampler()'s plain runs
        ref = [r for r in result["rows"] if (r["sampler"], r["variant"]) == ("tpe", "plain")]
        if variant in SPACE_VARIANTS and ref:
            gap = np.maximum(result["union_hv"] - np.asarray(ref[0]["history"], float), floor)
            x = np.arange(1, gap.shape[1] + 1)
            ax.plot(x, np.median(gap, axis=0), color="0.4", linestyle="--", linewidth=1,
                    label="tpe plain (what it is counted against)")  # fmt: skip
        ax.set_yscale("log")
        ax.set_title(f"variant: {variant}")
        ax.set_xlabel("trials")
        ax.set_ylabel(f"HV of the union front ({result['union_hv']:.3f}) - HV, lower is better")
        ax.legend(fontsize=8, loc="upper right")
        ax.grid(alpha=0.3, which="both")
    title = (
        f"hypervolume to (J1, J2) = {tuple(result['reference'])}, J1 on the "
        f"{result.get('clock', 'cpu')} clock: median over seeds, band between the quartiles"
    )
    # about 12 characters of 9-point text to the inch: one line per panel's width
    fig.suptitle(textwrap.fill(title, width=int(12 * 5.2 * len(variants))), fontsize=9)
    return fig


def plot_time(result: dict[str, Any], path: Path) -> bool:
    """HV gap to the union front over the evaluation time (minutes), one line per sampler
    and variant, for comparing ``short`` with ``plain``; False (no figure) without a
    ``short`` row."""
    from matplotlib.figure import Figure

    rows = [r for r in result["rows"] if r["variant"] in ("plain", "short")]
    if not any(r["variant"] == "short" for r in rows):
        return False
    fig = Figure(figsize=(6.4, 4.2), layout="constrained")
    ax = fig.subplots()
    end = max(s[-1] for r in rows for s in r["spent"])
    grid = np.linspace(0.0, end, 400)
    floor = 1e-3
    for i, row in enumerate(rows):
        gaps = []
        for spent, hv in zip(row["spent"], row["history"], strict=True):
            k = np.searchsorted(np.asarray(spent), grid, side="right") - 1
            have = np.where(k >= 0, np.asarray(hv)[np.maximum(k, 0)], 0.0)
            gaps.append(np.maximum(result["union_hv"] - have, floor))
        q25, med, q75 = np.percentile(np.asarray(gaps), [25, 50, 75], axis=0)
        c = f"C{i}"
        label = f"{row['sampler']} {row['variant']} ({len(gaps)} seeds)"
        ax.plot(grid / 60, med, color=c, label=label)
        ax.fill_between(grid / 60, q25, q75, color=c, alpha=0.2, linewidth=0)
    ax.set_yscale("log")
    ax.set_xlabel("evaluation time [min] (the trials' evaluations, summed)")
    ax.set_ylabel(f"HV of the union front ({result['union_hv']:.3f}) - HV, lower is better")
    ax.legend(fontsize=8, loc="upper right")
    ax.grid(alpha=0.3, which="both")
    ax.set_title(
        "hypervolume over evaluation time: median over seeds, band between the quartiles",
        fontsize=9,
    )
    fig.savefig(path, dpi=110)
    return True


def _front_range(front: Sequence[Sequence[float]]) -> str:
    if not len(front):
        return ""
    a = np.asarray(front, dtype=float)
    return (
        f" (J1 {a[:, 0].min():.3f}-{a[:, 0].max():.3f}, J2 {a[:, 1].min():.4f}-{a[:, 1].max():.4f})"
    )


def fidelity_ranks(records: Sequence[Mapping[str, Any]]) -> dict[str, Any] | None:
    """How the short runs rank the candidates against their full runs: Spearman's rho of
    J1 and of J2 over the trials of the ``fidelity`` runs complete in both."""
    from scipy.stats import spearmanr

    pairs = [
        (t["short"]["values"], t["values"])
        for r in records
        if r["task"]["variant"] == "fidelity"
        for t in r["trials"]
        if t["state"] == "complete" and (t.get("short") or {}).get("state") == "complete"
    ]
    if len(pairs) < 3:
        return None
    short, full = (np.asarray(v, dtype=float) for v in zip(*pairs, strict=True))
    return {
        "trials": len(pairs),
        "J1": float(spearmanr(short[:, 0], full[:, 0]).statistic),
        "J2": float(spearmanr(short[:, 1], full[:, 1]).statistic),
    }


def _spread(w: Mapping[str, Any]) -> str:
    """A win count's paired differences, as a line's tail ("" for records without them)."""
    if not math.isfinite(w.get("diff_median", math.nan)):
        return ""
    return (
        f"; difference median {w['diff_median']:+.2f}, mean |difference| "
        f"{w['diff_abs_mean']:.2f} points of the union front's HV"
    )


def text(result: dict[str, Any], header: str) -> str:
    cps = result["checkpoints"]
    lines = [header]
    lines.append(
        f"hypervolume to reference (J1, J2) = {tuple(result['reference'])} (objectives are "
        "ratios to the baseline, no further normalisation; max 9); union front of all runs: "
        f"{len(result['union_front'])} points, HV {result['union_hv']:.4f}"
        + _front_range(result["union_front"])
    )
    lines.append("HV: median [q25, q75] over seeds after N trials (% of the union front's HV)")
    head = f"{'sampler':<9} {'variant':<12}" + "".join(f"{'N=' + str(c):>29}" for c in cps)
    lines.append(head)
    for r in result["rows"]:
        cells = []
        for c in cps:
            if c not in r["hv"]:
                cells.append("-")
                continue
            q = r["hv"][c]
            pct = 100 * q["median"] / result["union_hv"] if result["union_hv"] else float("nan")
            cells.append(f"{q['median']:.3f} [{q['q25']:.3f}, {q['q75']:.3f}] {pct:4.1f}%")
        lines.append(f"{r['sampler']:<9} {r['variant']:<12}" + "".join(f"{c:>29}" for c in cells))
    lines.append(
        "IGD to the union front: median [q25, q75] over seeds after N trials (lower is better)"
    )
    lines.append(f"{'sampler':<9} {'variant':<12}" + "".join(f"{'N=' + str(c):>26}" for c in cps))
    for r in result["rows"]:
        cells = [
            f"{r['igd'][c]['median']:.4f} [{r['igd'][c]['q25']:.4f}, {r['igd'][c]['q75']:.4f}]"
            if c in r["igd"]
            else "-"
            for c in cps
        ]
        lines.append(f"{r['sampler']:<9} {r['variant']:<12}" + "".join(f"{c:>26}" for c in cells))
    lines.append(
        "recommended J2 (the report's rule: lowest J2 with J1 <= 1): median [q25, q75] over "
        "seeds after N trials"
    )
    lines.append(f"{'sampler':<9} {'variant':<12}" + "".join(f"{'N=' + str(c):>26}" for c in cps))
    for r in result["rows"]:
        cells = [
            f"{q['median']:.4f} [{q['q25']:.4f}, {q['q75']:.4f}]"
            if (q := r["recommended"].get(c))
            else "-"
            for c in cps
        ]
        lines.append(f"{r['sampler']:<9} {r['variant']:<12}" + "".join(f"{c:>26}" for c in cells))
    lines.append(
        "per run: trials pruned / failed / completed infeasible (all seeds), medians of the"
    )
    lines.append("sampler's time per trial and the evaluation's, and of a run's minutes")
    for r in result["rows"]:
        lines.append(
            f"  {r['sampler']:<9} {r['variant']:<12} {r['pruned']:>4} / {r['failed']} / "
            f"{r['infeasible_complete']:<4} sample {1e3 * r['sample_s_median']:7.1f} ms, "
            f"evaluate {r['evaluate_s_median']:.2f} s, run {r['run_minutes_median']:.1f} min"
        )
    lines.append(
        "evaluation time to reach a share of the union front's HV: median [q25, q75] over "
        "the seeds that reach it, in minutes (reached/runs); the whole run's evaluation time; "
        "trials pruned as dominated (short variant)"
    )
    lines.append(
        f"{'sampler':<9} {'variant':<12}"
        + "".join(f"{f'{100 * s:.0f} %':>24}" for s in REACH)
        + f"{'all trials':>24}{'dominated':>11}"
    )
    for r in result["rows"]:
        cells = []
        for share in REACH:
            q = r["reach_s"][share]
            if not q["reached"]:
                cells.append(f"never (0/{q['runs']})")
                continue
            cells.append(
                f"{q['median'] / 60:.1f} [{q['q25'] / 60:.1f}, {q['q75'] / 60:.1f}] "
                f"({q['reached']}/{q['runs']})"
            )
        tot = r["evaluate_s_total"]
        cells.append(f"{tot['median'] / 60:.1f} [{tot['q25'] / 60:.1f}, {tot['q75'] / 60:.1f}]")
        lines.append(
            f"{r['sampler']:<9} {r['variant']:<12}"
            + "".join(f"{c:>24}" for c in cells)
            + f"{r['dominated']:>11}"
        )
    for sampler in dict.fromkeys(p["sampler"] for p in result.get("paired", [])):
        pairs = [p for p in result["paired"] if p["sampler"] == sampler]
        reached = [p["short_s"] / p["plain_s"] for p in pairs if p["short_s"] is not None]
        lines.append(
            f"{sampler} short against plain, seed by seed ({len(pairs)} seeds): short "
            f"reaches plain's final HV in {len(reached)} (evaluation time to it over "
            f"plain's: median {np.median(reached) if reached else math.nan:.2f}x, "
            f"{', '.join(f'{x:.2f}' for x in sorted(reached))}); final HV short/plain "
            f"median {np.median([p['hv_ratio'] for p in pairs]):.4f} "
            f"(min {min(p['hv_ratio'] for p in pairs):.4f}); all trials' evaluation time "
            f"short/plain median {np.median([p['seconds_ratio'] for p in pairs]):.2f}x"
        )
    c = result.get("stopped_check")
    if c:
        lines.append(
            f"the candidates the short runs stopped, evaluated in full (--check-stopped): "
            f"{c['evaluated']} ({c['runs']} runs); on their run's final front "
            f"{c['on_run_front']} (runs losing one: {c['runs_losing']} of {c['runs']}); on "
            f"the union front {c['on_union_front']}"
        )
    twins = result.get("twins")
    if twins:
        f, d = twins["first_differing"], twins["j1_difference"]
        lines.append(
            f"the same sampler twice (ocptune and tpe, {twins['pairs']} seed pairs): the same "
            f"candidates until trial {f['median']:.0f} (median; q25 {f['q25']:.0f}, q75 "
            f"{f['q75']:.0f}), then apart"
            + (
                ""
                if d is None
                else f"; J1 of the same candidate in the two runs |a - b| / b median "
                f"{d['median']:.3f}, q75 {d['q75']:.3f} ({d['n']} candidates)"
            )
        )
    spread = result.get("loop_spread")
    if spread:
        lines.append(
            f"J1 of one candidate over its {spread['loops']} closed loops (--repeats), "
            f"(max - min) / median: median {spread['median']:.3f}, q75 {spread['q75']:.3f} "
            f"over {spread['n']} candidates; J2 the same in {spread['j2_same']} of them"
        )
    if result["repeats"]:
        lines.append(
            "the same configuration in every seeded run (the evaluation's noise): J1 and J2 "
            "min / median / max"
        )
    for r in result["repeats"]:
        g = r["grid"]
        grid = f"N_l={g['n_nodes']} " + (
            f"borders {g['borders']}" if "borders" in g else f"lengths {g['lengths']}"
        )
        lines.append(
            f"  {grid:<36} {r['complete']}/{r['runs']} complete: J1 "
            f"{r['J1']['min']:.3f} / {r['J1']['median']:.3f} / {r['J1']['max']:.3f}, J2 "
            f"{r['J2']['min']:.4f} / {r['J2']['median']:.4f} / {r['J2']['max']:.4f}"
        )
    for w in result["wins"]:
        lines.append(
            f"ocptune vs {w['against']} ({w['variant']}), HV at {w['at']} trials: higher in "
            f"{w['ocptune_higher']} of {w['seeds']} seeds{_spread(w)}"
        )
    for w in result.get("wins_over_tpe", []):
        lines.append(
            f"{w['sampler']} ({w['variant']}) vs tpe ({w.get('against', w['variant'])}), "
            f"HV at {w['at']} trials: higher in "
            f"{w['higher']} of {w['seeds']} seeds{_spread(w)}"
        )
    g = result.get("goal")
    if g:
        lines.append(
            f"goal: the default's median HV at 150 trials {g['hv150']:.4f} ({g['seeds']} "
            f"seeds) = {100 * g['ratio']:.1f} % of {g['against']}'s median at 600 "
            f"({g['hv600']:.4f}, {g['against_seeds']} seeds; goal >= 98 %)"
        )
    if result.get("fidelity"):
        lines.append(
            "multi-fidelity replay (fidelity variant), per sampler and stop margin: trials "
            "stopped and final Pareto trials among them (sums over seeds); evaluation time "
            "with the rule over without (sums), a kept candidate's closed loop continued "
            "from its short run / run again; time to 99 % of the run's final HV, and to "
            "all of it, over without (median over seeds)"
        )
    ranks = result.get("fidelity_ranks")
    if ranks:
        lines.append(
            f"  the short runs rank the candidates as their full runs do: Spearman rho J1 "
            f"{ranks['J1']:.3f}, J2 {ranks['J2']:.3f} ({ranks['trials']} trials complete in both)"
        )
    fidelity = result.get("fidelity", [])
    for sampler, margin in [
        (s, m) for s in dict.fromkeys(f["sampler"] for f in fidelity) for m in MARGINS
    ]:
        reps = [f for f in fidelity if f["margin"] == margin and f["sampler"] == sampler]
        if not reps:
            continue
        plain = sum(f["seconds_plain"] for f in reps)
        ratio = sum(f["seconds_rule"] for f in reps) / plain
        rerun = sum(f["seconds_rerun"] for f in reps) / plain
        kept = [f["hv_rule"] / f["hv_plain"] if f["hv_plain"] else math.nan for f in reps]

        def to99(key: str, reps: list[dict[str, Any]] = reps, base: str = "reach99_plain_s") -> str:
            r = [f[key] / f[base] for f in reps if f[key] is not None and f[base]]
            return f"{np.median(r):.2f}x" if r else "never"

        n_reached = sum(f["reach99_rule_s"] is not None for f in reps)
        lines.append(
            f"  {sampler} margin {margin:4.0%}: stopped {sum(f['stopped'] for f in reps)} of "
            f"{sum(f['trials'] for f in reps)}; final Pareto trials stopped "
            f"{sum(f['pareto_stopped'] for f in reps)} of {sum(f['pareto'] for f in reps)} "
            f"(seeds losing one: {sum(f['pareto_stopped'] > 0 for f in reps)} of {len(reps)}); "
            f"time {ratio:.2f}x continued / {rerun:.2f}x rerun; final HV "
            f"{min(kept):.3f}-{max(kept):.3f} of the run's; to 99 % of it "
            f"{to99('reach99_rule_s')} / {to99('reach99_rerun_s')} ({n_reached} of {len(reps)} "
            "seeds reach it), to all of it "
            f"{to99('reach100_rule_s', base='reach100_plain_s')} / "
            f"{to99('reach100_rerun_s', base='reach100_plain_s')}"
        )
    return "\n".join(lines)


# ------------------------------------------------------------------------------------------
# main
# ------------------------------------------------------------------------------------------


def _parse(argv: Sequence[str] | None = None) -> argparse.Namespace:
    doc = __doc__ or ""
    ap = argparse.ArgumentParser(
        description=doc.split("\n\n")[0],
        epilog="\n\n".join(doc.split("\n\n")[1:]),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    ap.add_argument("--trials", type=int, default=100, help="trials per study [100]")
    ap.add_argument("--seeds", type=int, default=3, help="seeds 0..N-1 per sampler [3]")
    ap.add_argument(
        "--samplers", default=",".join(SAMPLERS), help=f"comma-separated [{','.join(SAMPLERS)}]"
    )
    ap.add_argument(
        "--variants",
        default=",".join(v for v in VARIANTS if v not in SPACE_VARIANTS),
        help=f"comma-separated [{','.join(VARIANTS)}] (default: all but "
        f"{','.join(SPACE_VARIANTS)})",
    )
    ap.add_argument(
        "--sim-time", type=float, default=30.0, help="seconds simulated per scenario [30]"
    )
    ap.add_argument(
        "--short-time",
        type=float,
        default=10.0,
        help="seconds of the fidelity variant's short runs [10]",
    )
    ap.add_argument(
        "--trials-of",
        action="append",
        default=[],
        metavar="SAMPLER=N",
        help="trials of one sampler's runs instead of --trials (e.g. ocptune=600); repeatable",
    )
    ap.add_argument("--plant", choices=("fmu", "rk4"), default="fmu", help="OOS plant [fmu]")
    ap.add_argument(
        "--out", type=Path, default=Path("out/bench_sampler"), help="results [out/bench_sampler]"
    )
    ap.add_argument("--workers", type=int, default=2, help="processes running studies [2]")
    ap.add_argument(
        "--repeats",
        type=int,
        default=1,
        help="closed loops per candidate [1]: the study is told the median of their J1 and "
        "J2, a bench-only way to lower the noise of the measured solve time (R times the cost)",
    )
    ap.add_argument(
        "--clock",
        choices=("cpu", "calibrated"),
        default="cpu",
        help="J1's clock (StudySpec.clock) [cpu]; calibrated: each solve's CPU time over a "
        "fixed baseline solve run beside it, so that the machine's speed changes cancel",
    )
    ap.add_argument("--json", action="store_true", help="print the result as JSON on stdout")
    ap.add_argument(
        "--found",
        action="store_true",
        help="print the table of every run found in --out (any sampler, variant, seed, "
        "length: several benches' runs together) and run nothing",
    )
    ap.add_argument(
        "--check-stopped",
        action="store_true",
        help="after the runs, evaluate in full every candidate a short run stopped as "
        "dominated, and count those that would have been Pareto trials",
    )
    ap.add_argument(
        "--interleave",
        action="store_true",
        help="run the samplers and variants of one seed in one process, a trial of each in "
        "turn, so that they see the same load of the machine (J1 is a measured time)",
    )
    ap.add_argument(
        "--smoke",
        action="store_true",
        help="samplers ocptune,random, 1 seed, 20 trials, 5 s scenarios (overrides those)",
    )
    args = ap.parse_args(argv)
    if args.smoke:
        for k, v in SMOKE.items():
            setattr(args, k, v)
    if args.repeats < 1:
        ap.error(f"--repeats takes a count >= 1, got {args.repeats}")
    bad = [s for s in args.samplers.split(",") if s not in SAMPLERS]
    bad += [v for v in args.variants.split(",") if v not in VARIANTS]
    if bad:
        ap.error(f"unknown samplers or variants {bad}: samplers {SAMPLERS}, variants {VARIANTS}")
    if args.trials < 1 or args.seeds < 1 or args.workers < 1 or not args.sim_time > 0:
        ap.error("--trials, --seeds and --workers must be >= 1 and --sim-time > 0")
    fidelity = any(v in ("fidelity", "short") for v in args.variants.split(",")) and not args.found
    if fidelity and not 0 < args.short_time < args.sim_time:
        ap.error("0 < --short-time < --sim-time must hold")
    trials_of = {}
    for item in args.trials_of:
        name, _, n = item.partition("=")
        if name not in SAMPLERS or not n.isdigit() or int(n) < 1:
            ap.error(f"--trials-of takes SAMPLER=N with a sampler of {SAMPLERS}, got {item!r}")
        trials_of[name] = int(n)
    args.trials_of = trials_of
    return args


def tasks_of(args: argparse.Namespace) -> list[Task]:
    """Seed by seed, so an interrupted bench has every sampler of the first seeds."""
    out = []
    for seed in range(args.seeds):
        for variant in args.variants.split(","):
            for sampler in args.samplers.split(","):
                if variant == "constraints" and sampler == "random":
                    continue  # random ignores constraints: the same candidates as plain
                n = args.trials_of.get(sampler, args.trials) if variant == "plain" else args.trials
                out.append(Task(sampler, variant, seed, n))
    # the longest runs first: two workers then end together
    return sorted(out, key=lambda t: -t.trials)


def _groups(tasks: Sequence[Task], interleave: bool) -> list[tuple[Task, ...]]:
    """The tasks each worker process runs together: with ``interleave`` those of one seed
    (its samplers and variants, a trial of each in turn), else one each."""
    if not interleave:
        return [(t,) for t in tasks]
    groups: dict[int, list[Task]] = {}
    for t in tasks:
        groups.setdefault(t.seed, []).append(t)
    return [tuple(g) for g in groups.values()]


def _commit() -> str:
    try:
        return subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, check=True
        ).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def main(argv: Sequence[str] | None = None) -> int:
    args = _parse(argv)
    # one thread per process (torch in the GP sampler, BLAS): the workers share 2 cores
    for var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
        os.environ.setdefault(var, "1")
    # the code's commit when the bench started (runs in progress keep theirs)
    config = {
        "sim_time": args.sim_time,
        "plant": args.plant,
        "trials": args.trials,
        "short_time": args.short_time,
        "repeats": args.repeats,
        "clock": args.clock,
        "commit": _commit(),
    }
    baseline = _prepare(args.out, config)
    if args.found:
        return _report_found(args, config, baseline)
    if any(v in ("fidelity", "short") for v in args.variants.split(",")):
        config["short_baseline"] = _prepare_short(args.out, config)
    tasks = tasks_of(args)
    todo = [t for t in tasks if not (args.out / "runs" / f"{t.key}.json").exists()]
    found = len(tasks) - len(todo)
    _log(f"{len(tasks)} runs, {found} found in {args.out / 'runs'}; running {len(todo)}")
    t0 = time.perf_counter()
    jobs = [(group, config, baseline, str(args.out)) for group in _groups(todo, args.interleave)]
    if jobs:
        with mp.get_context("spawn").Pool(min(args.workers, len(jobs)), maxtasksperchild=1) as pool:
            for i, key in enumerate(pool.imap_unordered(_worker, jobs), 1):
                _log(f"run {key} done ({i}/{len(jobs)}, {time.perf_counter() - t0:.0f} s)")
    records = [json.loads((args.out / "runs" / f"{t.key}.json").read_text()) for t in tasks]
    if args.check_stopped:
        keys = [t.key for t in tasks if t.variant == "short"]
        todo_keys = [k for k in keys if not (args.out / "stopped" / f"{k}.json").exists()]
        _log(f"evaluating the stopped candidates of {len(todo_keys)} short runs in full ...")
        if todo_keys:
            with mp.get_context("spawn").Pool(min(args.workers, len(todo_keys))) as pool:
                jobs2 = [(k, config, baseline, str(args.out)) for k in todo_keys]
                for key in pool.imap_unordered(_check_worker, jobs2):
                    _log(f"stopped candidates of {key} evaluated")
    what = (
        f"{len(tasks)} runs ({args.samplers} x {args.variants} x {args.seeds} seeds) of "
        f"{args.trials} trials"
        + "".join(f" ({k}: {n} in plain)" for k, n in args.trials_of.items())
    )
    return _print_result(args, config, baseline, records, what)


def _report_found(args: argparse.Namespace, config: dict[str, Any], baseline: Any) -> int:
    """``--found``: the table of every run in ``DIR/runs``; nothing is run."""
    paths = sorted((args.out / "runs").glob("*.json"))
    if not paths:
        raise SystemExit(f"no runs in {args.out / 'runs'}")
    records = [json.loads(p.read_text()) for p in paths]
    groups: dict[tuple[str, str, int], int] = {}
    for r in records:
        key = (r["task"]["sampler"], r["task"]["variant"], len(r["trials"]))
        groups[key] = groups.get(key, 0) + 1
    what = (
        f"{len(records)} runs found ("
        + ", ".join(
            f"{s} {v} {k} x {n}"
            for (s, v, n), k in sorted(groups.items(), key=lambda kv: _order(kv[0][:2]))
        )
        + " trials)"
    )
    return _print_result(args, config, baseline, records, what)


def _print_result(
    args: argparse.Namespace,
    config: dict[str, Any],
    baseline: Any,
    records: list[dict[str, Any]],
    what: str,
) -> int:
    # --found: the checkpoints of the shortest runs found, not of --trials
    trials = min(len(r["trials"]) for r in records) if args.found else args.trials
    result = analyse(records, trials)
    checks = {
        p.stem: json.loads(p.read_text()) for p in sorted((args.out / "stopped").glob("*.json"))
    }
    result["stopped_check"] = check_stopped(records, checks)
    result["clock"] = args.clock
    plot(result, args.out / "hypervolume.png")
    plot_time(result, args.out / "hypervolume_time.png")
    stamp = datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%d %H:%M UTC")
    commits = sorted({str(r.get("commit")) for r in records})
    header = (
        f"{stamp}, commit {config['commit']} (runs made on {', '.join(commits)}): "
        f"{what} on {', '.join(SCENARIOS)} "
        f"({args.plant} plant, {args.sim_time:g} s each), {args.workers} worker processes; "
        f"J1 on the {args.clock} clock; baseline q95 CPU "
        + ", ".join(f"{1e3 * baseline[s]['solve_cpu_time_q95_s']:.2f} ms" for s in SCENARIOS)
        + f"; figure {args.out / 'hypervolume.png'}"
    )
    if args.json:
        result.update(
            header=header, baseline=baseline, args={k: str(v) for k, v in vars(args).items()}
        )
        for row in result["rows"]:
            row.pop("history")
        print(json.dumps(result, indent=1))
    else:
        print(text(result, header))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
