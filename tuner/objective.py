"""Evaluating candidates: closed-loop runs on every scenario, scored against the baseline.

Objectives (seed eq. 5.1), means over the study's scenarios:

* ``J1 = mean(q95(solve time) / q95(baseline))`` — normalised by the baseline measured on
  *this worker's* machine (workers run on different, noisy machines); the ratio to the
  study's stored baseline is kept as ``J1_study``.
* ``J2 = mean(Π / Π(baseline))`` — Π is deterministic, so the study's baseline serves.

An :class:`Evaluator` lives in one worker process: it builds the scenarios once, keeps one
solver per (scenario, method, N_l, N_int, solver) — rebuilt only when new borders change the
NLP structure — and measures its local baseline once.

What becomes of a candidate whose closed loops go wrong (seed 5.2: "a simulation can also be
pruned ... if the optimizer does not find a solution"): only *numerical infeasibility* of the
candidate — too many fallbacks (solves of the classes ``previous_plan`` and ``failed``,
:data:`sim.runner.FALLBACK_CLASSES`), plant checks beyond their limit, non-finite metrics, or a
grid its method cannot represent (:class:`mpc.InvalidDiscretizationError`) — raises
:class:`~tuner.errors.InfeasibleCandidate` (the trial is PRUNED with the reason, which tells
the sampler "this region is bad"). Anything else — a FATROP structure mismatch, an FMU that
does not load, a bug — propagates, and the worker records the trial FAIL with the error: a
fault of the software or the machine says nothing about the candidate.

**Constraints** (``Evaluator(spec, constraints=True)``; a study's switch is
:func:`uses_constraints`): a candidate with too many fallbacks or plant checks beyond their
limit is not pruned but evaluated on every scenario and returned with its objectives and the
constraint values :data:`CONSTRAINT_NAMES` in the trial attr ``constraint`` (each <= 0
feasible, > 0 by how much it is infeasible, :meth:`Evaluator.constraint_values`) and the
reason in ``infeasible_reason``; the worker stores them as Optuna's constraints
(:func:`tuner.study.set_trial_constraints`), so TPE, NSGA-II and the GP sampler learn where the
border is, and ``study.best_trials`` leaves such a trial out. Numerical failures that give no
metrics — a grid the method cannot represent, non-finite metrics — stay PRUNED with their
reason. A run that its stop rule ended early (``spec.stop_early``) keeps the objectives of
the steps it ran: its J2 is the cost of a shorter run, lower than the whole run's would be,
which is why an infeasible trial never enters the Pareto front or a report's figures.

**Multi-fidelity** (``spec.short_time``, :mod:`tuner.fidelity`): :meth:`Evaluator.evaluate`
opens one paused closed loop per scenario (:class:`sim.runner.ClosedLoop`), runs each to
``short_time`` and scores that short run against the baseline's (measured in the same
baseline loops, :meth:`Evaluator.run_baseline`); a candidate whose short-run objectives a
front trial's dominate (given as ``short_front``) raises
:class:`~tuner.errors.DominatedCandidate`, otherwise the loops go on to the end.
"""

from __future__ import annotations

import dataclasses
import functools
import logging
import math
from collections.abc import Callable, Sequence
from contextlib import ExitStack
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ocptune.mpc import (
    GridStructureError,
    InvalidDiscretizationError,
    Solver,
    make_solver,
    transcribe,
)
from ocptune.sim.runner import ClosedLoop, ClosedLoopResult, StopRule, planned_steps
from ocptune.sim.scenario import ControllerConfig, Scenario
from ocptune.sim.scenarios import get_scenario
from ocptune.tuner import fidelity
from ocptune.tuner.errors import (
    DominatedCandidate,
    InfeasibleCandidate,
    InvalidStudySpecError,
)
from ocptune.tuner.space import Candidate
from ocptune.tuner.spec import CLOCK_KEYS, StudySpec

__all__ = [
    "CONSTRAINT_ATTR",
    "CONSTRAINT_NAMES",
    "INFEASIBLE_REASON_ATTR",
    "Evaluation",
    "Evaluator",
    "baseline_figures",
    "uses_constraints",
]

logger = logging.getLogger(__name__)

#: summary keys stored per scenario on every trial
METRIC_KEYS = (
    "closed_loop_cost",
    "outcomes",
    "fallbacks",
    "iteration_limit",
    "not_converged",
    "iterations_mean",
    "iterations_max",
    "n_steps",
    "n_x",
    "n_g",
    "loop_time_s",
    "loop_overhead_share",
    "real_time",
    "compiled",
)


#: trial user attr: the constraint values, in the order of :data:`CONSTRAINT_NAMES`
CONSTRAINT_ATTR = "constraint"
#: what each constraint value is (<= 0: feasible), see :meth:`Evaluator.constraint_values`
CONSTRAINT_NAMES = ("fallback_share", "check_violation")
#: trial user attr of a COMPLETE trial whose constraints are violated: why, in words
INFEASIBLE_REASON_ATTR = "infeasible_reason"


def uses_constraints(spec: StudySpec) -> bool:
    """Whether the candidates of ``spec``'s study report constraints instead of being
    pruned when infeasible: the spec's ``constraints`` (:meth:`StudySpec.from_dict` reads
    a spec stored without the field as False, the behaviour of every study created before
    it existed)."""
    return spec.constraints


def _metrics(summary: dict[str, Any]) -> dict[str, Any]:
    out = {k: summary.get(k) for k in METRIC_KEYS}
    for clock in ("solve_time", "solve_cpu_time", "solve_calibrated"):
        for q, v in summary.get(clock, {}).items():
            if q != "clock":
                out[f"{clock}_{q}"] = v
    for k, v in summary.items():
        if k.startswith(("max_", "final_")) or k.endswith("_max"):
            out[k] = v
    out["checkpoints"] = summary.get("checkpoints", {})
    out["stopped_early"] = summary.get("stopped_early")
    return out


def baseline_figures(result: ClosedLoopResult) -> dict[str, Any]:
    """The numbers of a baseline run that objectives are normalised by."""
    return _metrics(result.summary())


@dataclass
class _Scores:
    """What :meth:`Evaluator.evaluate` collects over the scenarios, one entry each."""

    j1: list[float] = field(default_factory=list)
    j1_study: list[float] = field(default_factory=list)
    j2: list[float] = field(default_factory=list)
    constraints: list[tuple[float, float]] = field(default_factory=list)
    #: why the candidate is infeasible (with constraints), every scenario's reasons
    infeasible: list[str] = field(default_factory=list)


@dataclass(frozen=True)
class Evaluation:
    """Objectives and everything stored on the trial."""

    values: tuple[float, float]
    attrs: dict[str, Any]
    results: dict[str, ClosedLoopResult] = field(repr=False)


class Evaluator:
    """Evaluates candidates of one study in one worker process."""

    def __init__(self, spec: StudySpec, *, constraints: bool | None = None) -> None:
        self.spec = spec
        #: report constraint values instead of pruning (None: the spec's, :func:`uses_constraints`)
        self.constraints = uses_constraints(spec) if constraints is None else bool(constraints)
        self.scenarios: dict[str, Scenario] = {
            name: get_scenario(name, **options) for name, options in spec.options_of.items()
        }
        self._solvers: dict[tuple[Any, ...], Solver] = {}
        self._calibrations: dict[str, Callable[[], float]] = {}
        self._local_baseline: dict[str, dict[str, Any]] | None = None
        if spec.short_time is not None:
            for name, scenario in self.scenarios.items():
                duration = min(scenario.duration, spec.sim_time or scenario.duration)
                if not spec.short_time < duration:
                    raise InvalidStudySpecError(
                        f"`short_time < {duration:g}` must hold for {name} (its duration"
                        f"{', cut to sim_time' if duration < scenario.duration else ''}): a "
                        f"short run of {spec.short_time:g} s would be its whole run."
                    )

    @property
    def _clock_key(self) -> str:
        """The baseline figure J1 is a ratio to: the q95 of the spec's clock."""
        return CLOCK_KEYS[self.spec.clock]

    def calibration(self, name: str) -> Callable[[], float] | None:
        """The calibration of scenario ``name``'s closed loops on the ``"calibrated"`` clock
        (None on the others): one cold-start solve of the baseline controller from the
        scenario's first initial state at t = 0, always the same inputs, returning its CPU
        time [s]. A fixed workload of the same kind as the solves it calibrates (a FATROP
        solve of the same problem), run beside each of them.

        Beside every solve, not every k-th: held over 4 steps it cost 1.1-1.2x a plain
        loop's wall time instead of 2.0-2.3x with the same spread, but moved J1 by candidate
        (N_l = 2 up 2-12 %, MS* down 5-8 %; ``python bench/decisions.py clock --every
        1,2,4,8``, bench/README.md "Design decisions")."""
        if self.spec.clock != "calibrated":
            return None
        run = self._calibrations.get(name)
        if run is None:
            scenario = self.scenarios[name]
            solver = self._solver(name, scenario, self.spec.baseline_config())
            x0 = np.asarray(scenario.initial_states[0], dtype=float)
            reference, params = scenario.reference, scenario.stage_params

            def run() -> float:
                return solver.solve(x0, reference, stage_params=params, t0=0.0).cpu_time

            self._calibrations[name] = run
        return run

    # ---- baseline ------------------------------------------------------------------------
    def run_baseline(self) -> dict[str, dict[str, Any]]:
        """Run the baseline on every scenario (on this machine). With ``spec.short_time``
        each scenario's figures hold those of its first ``short_time`` seconds under
        ``"short"``, from the same closed loop (paused there)."""
        out = {}
        short_time = self.spec.short_time
        for name, scenario in self.scenarios.items():
            with ClosedLoop(
                scenario,
                self.spec.baseline_config(),
                sim_time=self.spec.sim_time,
                calibration=self.calibration(name),
            ) as loop:
                short = None if short_time is None else loop.run_until(short_time)
                res = loop.finish()
            out[name] = baseline_figures(res)
            if short is not None:
                out[name]["short"] = baseline_figures(short)
            logger.info(
                "baseline %s: Π=%.6g, q95(cpu)=%.3g ms",
                name,
                out[name]["closed_loop_cost"],
                1e3 * out[name]["solve_cpu_time_q95_s"],
            )
        return out

    def set_local_baseline(self, baseline: dict[str, dict[str, Any]]) -> None:
        """Use figures measured on this machine already (the study creator's baseline)."""
        self._local_baseline = baseline

    def local_baseline(self) -> dict[str, dict[str, Any]]:
        """This worker's baseline, measured once per process."""
        if self._local_baseline is None:
            self._local_baseline = self.run_baseline()
        return self._local_baseline

    # ---- candidates ----------------------------------------------------------------------
    def star_config(self, candidate: Candidate) -> ControllerConfig:
        """The candidate in the searched method's own form (LGR-LOC* with its N_l)."""
        return ControllerConfig(
            method=self.spec.method,
            n_nodes=candidate.n_nodes,
            borders=candidate.borders,
            solver=candidate.solver or self.spec.solver,
            max_iter=self.spec.max_iter,
            jit=self.spec.jit,
        )

    def config(self, candidate: Candidate) -> ControllerConfig:
        """The configuration simulated and timed: with ``spec.n1_as_shooting`` an N_l = 1
        candidate of LGR-LOC* is plain ``ms_euler`` on the same borders (same NLP optimum,
        without the extra end states, seed 5.3.1); otherwise :meth:`star_config`."""
        star = self.star_config(candidate)
        if self.spec.n1_as_shooting and star.method == "lgr_loc_star" and star.n_nodes == 1:
            return dataclasses.replace(star, method="ms_euler", n_nodes=None)
        return star

    def _solver(
        self, name: str, scenario: Scenario, config: ControllerConfig, rebuild: bool = False
    ) -> Solver:
        key = (name, config.method, config.n_nodes, len(config.borders or ()), config.solver)
        solver = self._solvers.get(key)
        if solver is None or rebuild:
            nlp = transcribe(scenario.problem, config.discretization(scenario))
            solver = make_solver(nlp, config.solver, config.solver_options())
            info = solver.build_info
            if info.compiled and not info.cache_hit:  # first use on this machine
                logger.info(
                    "compiled the NLP of %s %s/%s N_l=%s N_int=%d in %.1f s (not timed)",
                    name,
                    config.method,
                    config.solver,
                    config.n_nodes,
                    len(config.borders or ()) - 1,
                    info.compile_time,
                )
            self._solvers[key] = solver
        return solver

    def allowed_fallbacks(self, name: str) -> int:
        """Fallbacks (``previous_plan + failed``) a candidate may have on scenario ``name``:
        ``max_failure_share`` of its steps, and at least one (short quick-check runs are
        not pruned for a single one)."""
        steps = planned_steps(self.scenarios[name], self.spec.sim_time)
        return max(1, int(self.spec.max_failure_share * steps))

    def constraint_values(self, name: str, metrics: dict[str, Any]) -> tuple[float, float]:
        """The constraints of one closed loop on scenario ``name`` (its ``_metrics``), each
        <= 0 exactly when the candidate is feasible there (:meth:`evaluate`'s rule).

        ``fallback_share``: the share of fallbacks beyond the allowed one
        (:meth:`allowed_fallbacks` of the planned steps). Within the allowance it is
        ``(fallbacks - allowed) / planned`` (<= 0); beyond it, ``fallbacks / simulated -
        allowed / planned`` — a run stopped early at its ``allowed + 1``-th fallback after
        k steps counts at its rate over those k steps, so a candidate that fails at once is
        worse than one that fails near the end. For a run to its end both read
        ``(fallbacks - allowed) / planned``, about ``share - max_failure_share``.

        ``check_violation``: the largest plant check of the scenario (``<check>_max``, e.g.
        the field-of-view violation [deg]) less ``spec.max_check_violation``, in the
        check's unit; a scenario without plant checks reads ``-max_check_violation``.
        """
        planned = planned_steps(self.scenarios[name], self.spec.sim_time)
        allowed = self.allowed_fallbacks(name)
        fallbacks = int(metrics.get("fallbacks") or 0)
        simulated = max(1, int(metrics.get("n_steps") or 0))
        if fallbacks <= allowed:
            share = (fallbacks - allowed) / planned
        else:
            share = fallbacks / simulated - allowed / planned
        checks = [
            float(metrics[f"{c}_max"])
            for c in self.scenarios[name].plant_checks
            if metrics.get(f"{c}_max") is not None
        ]
        violation = max(checks, default=0.0) - self.spec.max_check_violation
        return float(share), float(violation)

    def _loop(self, name: str, config: ControllerConfig) -> ClosedLoop:
        """A closed loop of ``config`` on scenario ``name``, not started."""
        scenario = self.scenarios[name]
        solver = self._solver(name, scenario, config)
        stop = (
            StopRule(
                max_fallbacks=self.allowed_fallbacks(name),
                check_limit=self.spec.max_check_violation,
            )
            if self.spec.stop_early
            else None
        )
        loop = functools.partial(
            ClosedLoop,
            scenario,
            config,
            sim_time=self.spec.sim_time,
            stop=stop,
            calibration=self.calibration(name),
        )
        try:
            return loop(solver=solver)
        except GridStructureError:
            # the borders move a control node across Δt: this grid needs its own NLP
            return loop(solver=self._solver(name, scenario, config, rebuild=True))

    def _short_rule(
        self,
        loops: dict[str, ClosedLoop],
        short_front: Sequence[tuple[int, Sequence[float]]],
        local: dict[str, dict[str, Any]],
        study_baseline: dict[str, dict[str, Any]],
        attrs: dict[str, Any],
    ) -> None:
        """Run every loop to ``spec.short_time``, store the short-run objectives in
        ``attrs`` and raise :class:`DominatedCandidate` if ``short_front`` dominates them.
        A short run that its stop rule ended, or whose metrics are not finite, decides
        nothing: the full run's verdict follows."""
        spec = self.spec
        assert spec.short_time is not None
        clock_key = self._clock_key
        j1, j2 = [], []
        detail: dict[str, Any] = {"time_s": spec.short_time}
        for name, loop in loops.items():
            short = loop.run_until(spec.short_time)
            if short.stopped is not None:
                return
            m = _metrics(short.summary())
            try:
                local_short = local[name]["short"]
                study_short = study_baseline[name]["short"]
            except KeyError:
                raise InvalidStudySpecError(
                    f"{name}: the baseline has no short run, but the study's spec has "
                    f"short_time={spec.short_time:g}: the baseline was measured without it"
                ) from None
            cost, q95 = m["closed_loop_cost"], m[clock_key]
            if not (
                cost is not None and math.isfinite(cost) and q95 is not None and math.isfinite(q95)
            ):
                return
            j1.append(q95 / local_short[clock_key])
            j2.append(cost / study_short["closed_loop_cost"])
            detail[name] = {
                "q95_ratio": j1[-1],
                "cost_ratio": j2[-1],
                "fallbacks": m["fallbacks"],
                "n_steps": m["n_steps"],
            }
        values = [float(np.mean(j1)), float(np.mean(j2))]
        attrs[fidelity.SHORT_VALUES_ATTR] = values
        attrs[fidelity.SHORT_RUN_ATTR] = detail
        hit = fidelity.dominating(short_front, values, spec.short_margin)
        if hit is not None:
            raise DominatedCandidate(fidelity.describe(hit[0], hit[1], values, spec), attrs)

    def _score(
        self,
        name: str,
        res: ClosedLoopResult,
        attrs: dict[str, Any],
        local: dict[str, dict[str, Any]],
        study_baseline: dict[str, dict[str, Any]],
        scores: _Scores,
    ) -> None:
        """Score one scenario's closed loop into ``attrs`` and ``scores``; raise
        :class:`InfeasibleCandidate` as :meth:`evaluate` says."""
        spec = self.spec
        clock_key = self._clock_key
        m = _metrics(res.summary())
        attrs[name] = m
        # the timed code ran compiled on every scenario so far (the baseline's too:
        # both are built with spec.jit on this machine)
        attrs["compiled"] = bool(attrs.get("compiled", True) and m["compiled"])
        planned = planned_steps(self.scenarios[name], spec.sim_time)
        stopped = "" if res.stopped is None else f"; {res.stopped.describe()}"
        reasons = []
        if (m["fallbacks"] or 0) > self.allowed_fallbacks(name):
            reasons.append(
                f"{name}: fallbacks {m['fallbacks']} of {planned} solves (previous plan "
                f"+ failed, > {spec.max_failure_share:.0%}){stopped}"
            )
        checks = [f"{c}_max" for c in self.scenarios[name].plant_checks]
        bad_checks = {
            k: m[k] for k in checks if m.get(k) is not None and m[k] > spec.max_check_violation
        }
        if bad_checks:
            reasons.append(
                f"{name}: plant checks beyond {spec.max_check_violation}: {bad_checks}{stopped}"
            )
        if reasons and not self.constraints:
            raise InfeasibleCandidate(reasons[0], attrs)
        if res.stopped is not None and not reasons:  # a stop rule is a verdict
            raise AssertionError(f"{name}: {res.stopped.describe()}, but the run is feasible")
        if self.constraints:
            scores.constraints.append(self.constraint_values(name, m))
            m[CONSTRAINT_ATTR] = list(scores.constraints[-1])  # this scenario's
            scores.infeasible.extend(reasons)
        cost = m["closed_loop_cost"]
        q95 = m[clock_key]
        if not (
            cost is not None and math.isfinite(cost) and q95 is not None and math.isfinite(q95)
        ):
            raise InfeasibleCandidate(f"{name}: non-finite closed-loop metrics", attrs)
        scores.j1.append(q95 / local[name][clock_key])
        scores.j1_study.append(q95 / study_baseline[name][clock_key])
        scores.j2.append(cost / study_baseline[name]["closed_loop_cost"])
        attrs[f"{name}_q95_ratio"] = scores.j1[-1]
        attrs[f"{name}_cost_ratio"] = scores.j2[-1]

    def evaluate(
        self,
        candidate: Candidate,
        study_baseline: dict[str, dict[str, Any]],
        short_front: Sequence[tuple[int, Sequence[float]]] | None = None,
    ) -> Evaluation:
        """Simulate ``candidate`` on every scenario.

        With ``spec.short_time``, the closed loops pause at ``short_time`` and go on only
        if no trial of ``short_front`` (``(number, short-run objectives)`` of the study's
        Pareto front, :func:`tuner.fidelity.front_short_values`) dominates the
        candidate's short run by the margin (:class:`~tuner.errors.DominatedCandidate`);
        without ``short_front`` (None) the short run is scored and stored but decides
        nothing.

        Raises :class:`~tuner.errors.InfeasibleCandidate` if the candidate is numerically
        infeasible (see the module docstring) — with :attr:`constraints` only if it gives no
        metrics, otherwise it is returned with ``attrs["constraint"]`` (the maximum of
        :meth:`constraint_values` over the scenarios) and, if one is > 0,
        ``attrs["infeasible_reason"]``. Any other error propagates.
        """
        spec = self.spec
        config = self.config(candidate)
        local = self.local_baseline()
        clock_key = self._clock_key
        attrs: dict[str, Any] = {
            "borders": list(candidate.borders),
            "horizon": candidate.horizon,
            "solver": config.solver,
            "clock": spec.clock,
            "timed_as": config.method,
        }
        results: dict[str, ClosedLoopResult] = {}
        scores = _Scores()
        with ExitStack() as plants:
            loops: dict[str, ClosedLoop] = {}
            for name in spec.scenarios:
                try:
                    loops[name] = plants.enter_context(self._loop(name, config))
                except InvalidDiscretizationError as exc:  # the method cannot represent this grid
                    raise InfeasibleCandidate(
                        f"{name}: {type(exc).__name__}: {exc}", attrs
                    ) from exc
            if spec.short_time is not None:
                self._short_rule(loops, short_front or (), local, study_baseline, attrs)
            for name in spec.scenarios:
                results[name] = loops[name].finish()
                self._score(name, results[name], attrs, local, study_baseline, scores)
        j1, j1_study, j2 = scores.j1, scores.j1_study, scores.j2
        constraints, infeasible = scores.constraints, scores.infeasible
        attrs["J1_study"] = float(np.mean(j1_study))
        attrs["J1_local"] = float(np.mean(j1))
        attrs["local_baseline_q95_s"] = {n: local[n][clock_key] for n in spec.scenarios}
        attrs["local_baseline_compiled"] = all(local[n].get("compiled") for n in spec.scenarios)
        if self.constraints:
            attrs[CONSTRAINT_ATTR] = [float(max(c)) for c in zip(*constraints, strict=True)]
            if infeasible:
                attrs[INFEASIBLE_REASON_ATTR] = "; ".join(infeasible)
        return Evaluation(
            values=(float(np.mean(j1)), float(np.mean(j2))), attrs=attrs, results=results
        )
