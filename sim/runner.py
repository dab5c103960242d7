"""The closed-loop runner: scenario × controller configuration → metrics and trajectories.

Every control period the MPC is solved from the measured state, its first input is applied
to the plant for one period, and everything is recorded. Times are ``t_k = k Δt``, never
accumulated.

Warm start: the last plan that is a sound start, computed at step ``j`` and shifted
``(k - j) Δt`` ahead onto the new horizon (one period when every solve is sound). Sound:
converged, or stopped by the iteration cap with finite values — the cap interrupted a
solve under way, and its iterate carries that progress, even when it violates the
constraints too much for its input to be applied (below). A solve that failed otherwise
(restoration failure, infeasibility detected, non-finite values) is never a start: the
last sound plan is shifted in instead. Cold start (states at the measurement, inputs at
zero) when there is none yet or when ``(k - j) Δt`` reaches the end of its horizon.

Measured on ``oos_hybrid`` with the seed's MS* grid (0, 0.6, 2.1, 4.6) s, FATROP, FMU
plant (``ocptune simulate --scenario oos_hybrid --method ms_euler --borders
0,0.6,2.1,4.6 --json``): 1 fallback (previous plan), Π 2.12e5. Refusing iteration-limit
iterates too (only converged plans as starts) turned one cap hit at t = 95.4 s into a
streak of 78 fallbacks, Π 2.75e5: each solve restarted from an ever older plan. On
pendulum3 with IPOPT capped at 1 (2) iterations that rule gave 451 (277) fallbacks of 546
instead of 318 (131).

Every solve falls in one of four classes (:data:`OUTCOMES`), shown by the same words
(:data:`OUTCOME_WORDS`) with the same numbers in the table and JSON of ``ocptune
simulate``, the plot titles, the trials' attrs, the report and ``pareto.csv``:

* ``converged`` ("converged") — its first input is applied.
* ``iteration_limit`` ("iteration limit") — the solver stopped at its iteration cap (15 by
  default, as in the seed) with a usable iterate: finite and constraint violation ≤
  ``USABLE_VIOLATION``. Its first input is applied, as a real-time MPC with an iteration
  cap does. Not a failure.
* ``previous_plan`` ("previous plan") — a failed solve (anything else); the input of the
  last converged plan at the current time (that plan shifted by the time since it was
  computed) is applied while the current time is inside its horizon.
* ``failed`` ("failed") — a failed solve with no such plan: the iterate's first input if
  it is finite, otherwise zero.

Two totals, each with a name of its own: ``fallbacks`` (:data:`FALLBACK_CLASSES`:
``previous_plan + failed``, the solves whose own input was not applied; what a study's
``max_failure_share`` limits) and ``not_converged`` (everything but ``converged``).

Inputs sent to the plant are clipped to the problem's bounds; the MPC's unclipped request
is what ``input_violation_max`` measures.
"""

from __future__ import annotations

import json
import logging
import time
from collections.abc import Callable, Sequence
from contextlib import ExitStack
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import casadi as ca
import numpy as np

from ocptune.mpc import Solver, SolveResult, get_method, make_solver, transcribe
from ocptune.sim.errors import InvalidScenarioError, SolverMismatchError
from ocptune.sim.scenario import ControllerConfig, Scenario

__all__ = [
    "FALLBACK_CLASSES",
    "OUTCOMES",
    "OUTCOME_MEANINGS",
    "OUTCOME_WORDS",
    "ClosedLoop",
    "ClosedLoopResult",
    "EarlyStop",
    "RunRecord",
    "StopRule",
    "check_solver_matches",
    "planned_steps",
    "simulate",
]

logger = logging.getLogger(__name__)

USABLE_VIOLATION = (
    1e-2  # [constraint units: m, rad, m/s]; a first input of such an iterate is sound
)
#: the classes of a solve (module docstring), in this order wherever they are shown
OUTCOMES = ("converged", "iteration_limit", "previous_plan", "failed")
#: the word of each class, wherever a count of it is shown ("previous plan 1, failed 0")
OUTCOME_WORDS = {
    "converged": "converged",
    "iteration_limit": "iteration limit",
    "previous_plan": "previous plan",
    "failed": "failed",
}
#: what each class means, for help texts and JSON
OUTCOME_MEANINGS = {
    "converged": "the solve converged; its input applied",
    "iteration_limit": "stopped at max_iter with a usable iterate; its input applied",
    "previous_plan": "the solve failed; the last converged plan's input applied",
    "failed": "the solve failed with no plan to fall back on; its iterate's input (or zero)",
}
#: the classes counted as ``fallbacks``: solves whose own input was not applied
FALLBACK_CLASSES = ("previous_plan", "failed")
#: the fallback note a step records -> its class
_OUTCOME_OF_NOTE = {
    "": "converged",
    "iteration_limit": "iteration_limit",
    "previous_plan": "previous_plan",
    "iterate": "failed",
    "zero": "failed",
}


@dataclass(frozen=True, kw_only=True)
class StopRule:
    """When a closed loop may end before its duration: its verdict is already decided.

    A study prunes a candidate whose runs have more than ``max_fallbacks`` fallbacks or whose
    plant checks exceed ``check_limit``; once either has happened, simulating on cannot
    change the verdict, so :func:`simulate` ends there. Tried on ``pendulum3`` with the
    default space, one trial ran 546 steps of which 497 were fallbacks before it was pruned.

    Parameters
    ----------
    max_fallbacks : int, optional
        Fallbacks (``previous_plan + failed``, :data:`FALLBACK_CLASSES`) tolerated over all
        runs of the :func:`simulate` call; the step that makes one more ends it.
    check_limit : float, optional
        Limit on every plant check of the scenario (``Scenario.plant_checks``, the
        ``<check>_max`` of the summary); a value beyond it ends the run.
    check_every : int
        Steps between evaluations of the plant checks. They are vectorised functions of
        the recorded arrays, evaluated on the run so far (the final evaluation after the
        loop is unchanged); evaluating them every step would add their cost to the loop.
    """

    max_fallbacks: int | None = None
    check_limit: float | None = None
    check_every: int = 50

    def __post_init__(self) -> None:
        if self.max_fallbacks is not None and not self.max_fallbacks >= 0:
            raise InvalidScenarioError(
                f"`max_fallbacks >= 0` must hold, but got {self.max_fallbacks=}."
            )
        if self.check_limit is not None and not self.check_limit >= 0:
            raise InvalidScenarioError(
                f"`check_limit >= 0` must hold, but got {self.check_limit=}."
            )
        if not self.check_every >= 1:
            raise InvalidScenarioError(
                f"`check_every >= 1` must hold, but got {self.check_every=}."
            )


@dataclass(frozen=True, kw_only=True)
class EarlyStop:
    """Where and why :func:`simulate` ended before the scenario's duration."""

    #: ``"fallbacks"`` or ``"plant_check"``
    reason: str
    #: what was beyond its limit, in words (e.g. ``"3 fallbacks > 2"``)
    detail: str
    #: index of the run (initial state) it stopped in, and the steps that run made
    run: int
    step: int
    #: simulated time of that run at the stop [s]
    t: float
    #: steps the call would have made without the stop (all runs)
    planned_steps: int

    def as_dict(self) -> dict[str, Any]:
        return {
            "reason": self.reason,
            "detail": self.detail,
            "run": self.run,
            "step": self.step,
            "t": self.t,
            "planned_steps": self.planned_steps,
        }

    def describe(self) -> str:
        """``"stopped early at t = 3.2 s (run 1, step 32 of 546 planned): ..."``."""
        return (
            f"stopped early at t = {self.t:g} s (run {self.run}, step {self.step}; "
            f"{self.planned_steps} steps planned): {self.detail}"
        )


class _StopWatch:
    """The running state of a :class:`StopRule` over one :func:`simulate` call."""

    _FALLBACK = frozenset(n for n, c in _OUTCOME_OF_NOTE.items() if c in FALLBACK_CLASSES)

    def __init__(self, rule: StopRule, scenario: Scenario, planned_steps: int) -> None:
        self.rule = rule
        self.scenario = scenario
        self.planned_steps = planned_steps
        self.fallbacks = 0
        self.run = 0
        self.stopped: EarlyStop | None = None

    def after_step(self, k: int, note: str, xs: np.ndarray, applied: np.ndarray, dt: float) -> bool:
        """True if the run must end after step ``k`` (``xs[: k + 2]`` recorded)."""
        rule = self.rule
        if note in self._FALLBACK:
            self.fallbacks += 1
            if rule.max_fallbacks is not None and self.fallbacks > rule.max_fallbacks:
                return self._stop(
                    "fallbacks", f"{self.fallbacks} fallbacks > {rule.max_fallbacks}", k, dt
                )
        if (
            rule.check_limit is not None
            and self.scenario.plant_checks
            and (k + 1) % rule.check_every == 0
        ):
            n = k + 1
            t = np.arange(1, n + 1) * dt
            sp = self.scenario.stage_params
            params = np.asarray(sp(t)) if sp is not None else np.zeros((n, 0))
            for name, fn in self.scenario.plant_checks.items():
                value = float(np.max(np.asarray(fn(xs[1 : n + 1], applied[:n], params), float)))
                if value > rule.check_limit:
                    return self._stop(
                        "plant_check", f"{name} {value:.3g} > {rule.check_limit:g}", k, dt
                    )
        return False

    def _stop(self, reason: str, detail: str, k: int, dt: float) -> bool:
        self.stopped = EarlyStop(
            reason=reason,
            detail=detail,
            run=self.run,
            step=k + 1,
            t=(k + 1) * dt,
            planned_steps=self.planned_steps,
        )
        return True


@dataclass(frozen=True, kw_only=True)
class RunRecord:
    """One run from one initial state. Arrays have one row per control step ``k``."""

    t: np.ndarray  # (K,) [s]
    x: np.ndarray  # (K + 1, nx) measured states, x[k] at t[k]
    u: np.ndarray  # (K, nu) applied inputs
    u_requested: np.ndarray  # (K, nu) the MPC's first input before clipping / fallback
    reference: np.ndarray  # (K + 1, nx)
    solve_wall: np.ndarray  # (K,) [s] whole Solver.solve call
    solver_time: np.ndarray  # (K,) [s] the bare numerical solver inside it
    solve_cpu: np.ndarray  # (K,) [s]
    iterations: np.ndarray  # (K,)
    success: np.ndarray  # (K,) bool
    status: tuple[str, ...]
    fallback: tuple[str, ...]  # "", "previous_plan", "iterate", "zero"
    stage_cost: np.ndarray  # (K,) e_kᵀ Q e_k + u_kᵀ R u_k
    signals: dict[str, np.ndarray]
    checks: dict[str, np.ndarray]
    loop_time: float  # wall time of the whole loop [s]
    #: step k -> the plan solved there, sampled on its horizon: "t" (n,) absolute [s],
    #: "x" (n, nx) from the transcription's own interpolation, "u" (n, nu)
    predictions: dict[int, dict[str, np.ndarray]] = field(default_factory=dict)
    #: (K,) [s] CPU time of the calibration run right after each step's solve (the loop's
    #: ``calibration``), None without one
    solve_reference: np.ndarray | None = None

    @property
    def closed_loop_cost(self) -> float:
        """Π of seed eq. 3.10."""
        return float(np.sum(self.stage_cost))

    @property
    def outcomes(self) -> np.ndarray:
        """(K,) the class of each step's solve (:data:`OUTCOMES`)."""
        return np.array([_OUTCOME_OF_NOTE[n] for n in self.fallback], dtype=object)

    def outcome_counts(self) -> dict[str, int]:
        """Solves per class, every class of :data:`OUTCOMES` (zeros included)."""
        out = self.outcomes
        return {c: int(np.sum(out == c)) for c in OUTCOMES}


def _quantiles(values: np.ndarray) -> dict[str, float | None]:
    if values.size == 0:
        return {"p05_s": None, "median_s": None, "q95_s": None, "max_s": None}
    q = np.quantile(values, [0.05, 0.5, 0.95])
    return {
        "p05_s": float(q[0]),
        "median_s": float(q[1]),
        "q95_s": float(q[2]),
        "max_s": float(values.max()),
    }


@dataclass(frozen=True, kw_only=True)
class ClosedLoopResult:
    """All runs of a scenario under one controller configuration."""

    scenario: str
    config: ControllerConfig
    runs: tuple[RunRecord, ...]
    n_x: int
    n_g: int
    build_time: float
    #: the timed solves ran compiled NLP functions (``Solver.build_info.compiled``)
    compiled: bool = False
    #: why not, when not: ``BuildInfo.reason`` (:data:`mpc._jit.UNCOMPILED_REASONS`) and
    #: ``BuildInfo.note`` (in words)
    uncompiled_reason: str = ""
    uncompiled_note: str = ""
    #: seconds of ``build_time`` spent getting the compiled NLP (``BuildInfo.compile_time``:
    #: a compile on its first use on this machine, milliseconds from the cache); 0 when a
    #: prebuilt solver was passed
    compile_time: float = 0.0
    checkpoints: tuple[tuple[str, float], ...] = ()
    extra: dict[str, Any] = field(default_factory=dict)
    #: Δt [s], the real-time budget of one solve (0: unknown)
    control_period: float = 0.0
    #: names and units of the states and inputs (the model's), written into saved files
    state_names: tuple[str, ...] = ()
    state_units: tuple[str, ...] = ()
    input_names: tuple[str, ...] = ()
    input_units: tuple[str, ...] = ()
    #: set when a :class:`StopRule` ended the call early (the runs are cut there)
    stopped: EarlyStop | None = None
    #: the scenario's options other than its defaults (``Scenario.options``, e.g.
    #: ``{"plant": "rk4"}``)
    scenario_options: dict[str, Any] = field(default_factory=dict)

    def stem(self, tag: str | None = None) -> str:
        """A file-name stem that tells runs apart: ``<scenario>_<method>_<tag>``, the tag by
        default a short hash of the controller configuration (method, nodes, borders,
        solver and its options) and of the scenario's options other than its defaults
        (:attr:`scenario_options`: ``--plant rk4`` and the FMU plant are two runs), so two
        grids or plants never overwrite each other's files. Without such options the hash
        is of the configuration alone, as before the options were part of it."""
        if tag is None:
            import hashlib

            named: dict[str, Any] = self.config.as_dict()
            if self.scenario_options:
                named = {"config": named, "scenario_options": self.scenario_options}
            text = json.dumps(named, sort_keys=True, default=str)
            tag = hashlib.sha256(text.encode()).hexdigest()[:8]
        return f"{self.scenario}_{self.config.method}_{tag}"

    # ---- aggregates ---------------------------------------------------------------------
    def _cat(self, name: str, skip_first: bool = True) -> np.ndarray:
        parts = [getattr(r, name)[1:] if skip_first else getattr(r, name) for r in self.runs]
        return np.concatenate(parts) if parts else np.zeros(0)

    @property
    def closed_loop_cost(self) -> float:
        """Π (seed eq. 3.10); the mean over runs when there are several."""
        return float(np.mean([r.closed_loop_cost for r in self.runs]))

    def outcome_counts(self) -> dict[str, int]:
        """Solves per class (:data:`OUTCOMES`) over all runs."""
        counts = dict.fromkeys(OUTCOMES, 0)
        for r in self.runs:
            for c, n in r.outcome_counts().items():
                counts[c] += n
        return counts

    def at_iteration_cap(self) -> dict[str, int]:
        """Per class, the solves that did not converge within ``max_iter`` iterations (the
        adapters' own ``iteration_limit`` rule: not converged at ``max_iter``), whatever
        was applied then: every ``iteration_limit`` solve, and those of the fallback
        classes that the cap stopped with an unusable iterate. ``converged`` is 0."""
        cap = self.config.max_iter
        counts = dict.fromkeys(OUTCOMES, 0)
        for r in self.runs:
            hit = ~np.asarray(r.success, bool) & (np.asarray(r.iterations) >= cap)
            for c in r.outcomes[hit]:
                counts[str(c)] += 1
        return counts

    @property
    def not_converged(self) -> int:
        """Solves that did not converge: every class but ``converged``."""
        c = self.outcome_counts()
        return c["iteration_limit"] + c["previous_plan"] + c["failed"]

    @property
    def iteration_limit(self) -> int:
        """Solves stopped at the iteration cap with a usable iterate (applied)."""
        return self.outcome_counts()["iteration_limit"]

    @property
    def fallbacks(self) -> int:
        """Fallbacks: solves of :data:`FALLBACK_CLASSES` (``previous_plan + failed``), whose
        own input was not applied."""
        c = self.outcome_counts()
        return sum(c[k] for k in FALLBACK_CLASSES)

    def real_time(self) -> dict[str, Any]:
        """The solve times against the control period Δt, the real-time budget.

        ``period_s`` Δt; ``q95_over_period`` (``cpu_q95_over_period``) the warm solves'
        95 % quantile of wall-clock (CPU) time over Δt; ``overruns`` the solves of every
        step, the cold first ones included, whose wall-clock time exceeded Δt, and
        ``max_over_period`` the longest over Δt. None where Δt is unknown.
        """
        dt = self.control_period
        if not dt > 0:
            return {
                "period_s": None,
                "q95_over_period": None,
                "cpu_q95_over_period": None,
                "overruns": None,
                "max_over_period": None,
            }
        wall, cpu = self.solve_time_stats("wall"), self.solve_time_stats("cpu")
        every = np.concatenate([r.solve_wall for r in self.runs])
        return {
            "period_s": dt,
            "q95_over_period": None if wall["q95_s"] is None else wall["q95_s"] / dt,
            "cpu_q95_over_period": None if cpu["q95_s"] is None else cpu["q95_s"] / dt,
            "overruns": int(np.sum(every > dt)),
            "max_over_period": float(np.max(every)) / dt if every.size else None,
        }

    def solve_time_stats(self, clock: str = "wall") -> dict[str, Any]:
        """Quantiles (5 %, median, 95 %, max) without the cold first solve of each run.

        ``clock``: ``"wall"``, ``"cpu"`` [s], or ``"calibrated"``: each solve's CPU time
        over the calibration run beside it (dimensionless, keys without ``_s``; see
        :func:`simulate`'s ``calibration``), which a loop without one cannot give
        (:class:`InvalidScenarioError`).
        """
        if clock == "calibrated":
            return self._calibrated_stats()
        name = "solve_wall" if clock == "wall" else "solve_cpu"
        out: dict[str, Any] = _quantiles(self._cat(name))
        out["first_s"] = float(np.max([getattr(r, name)[0] for r in self.runs]))
        out["clock"] = clock
        return out

    @property
    def calibrated(self) -> bool:
        """Every run recorded a calibration beside its solves."""
        return bool(self.runs) and all(r.solve_reference is not None for r in self.runs)

    def _calibrated_stats(self) -> dict[str, Any]:
        if not self.calibrated:
            raise InvalidScenarioError(
                "The calibrated clock needs a closed loop run with a `calibration`."
            )
        ratios = [r.solve_cpu / r.solve_reference for r in self.runs if r.solve_cpu.size]
        q = _quantiles(np.concatenate([x[1:] for x in ratios]) if ratios else np.zeros(0))
        first = float(np.max([x[0] for x in ratios])) if ratios else None
        return {**{k[:-2]: v for k, v in q.items()}, "first": first, "clock": "calibrated"}

    def summary(self) -> dict[str, Any]:
        """JSON-ready metrics (``solve_calibrated`` only from a loop with a calibration)."""
        signals: dict[str, Any] = {}
        for key in self.runs[0].signals:
            all_v = np.concatenate([r.signals[key] for r in self.runs])
            signals[f"max_{key}"] = float(np.max(all_v))
            signals[f"final_{key}"] = float(np.max([r.signals[key][-1] for r in self.runs]))
        checks = {
            f"{key}_max": float(np.max([np.max(r.checks[key], initial=0.0) for r in self.runs]))
            for key in self.runs[0].checks
        }
        at_checkpoints = {}
        for name, tc in self.checkpoints:
            row = {}
            for key in self.runs[0].signals:
                vals = []
                for r in self.runs:
                    k = int(np.clip(np.searchsorted(r.t, tc), 0, r.t.size - 1))
                    vals.append(float(r.signals[key][k]))
                row[key] = max(vals)
            at_checkpoints[name] = row
        loop = float(sum(r.loop_time for r in self.runs))
        solve = float(sum(np.sum(r.solve_wall) for r in self.runs))
        bare = float(sum(np.sum(r.solver_time) for r in self.runs))
        sim_time = float(sum(r.t[-1] + (r.t[1] - r.t[0] if r.t.size > 1 else 0) for r in self.runs))
        iters = self._cat("iterations", skip_first=False)
        return {
            "scenario": self.scenario,
            "scenario_options": dict(self.scenario_options),
            **self.config.as_dict(),
            "n_runs": len(self.runs),
            "n_steps": int(sum(r.t.size for r in self.runs)),
            "n_x": self.n_x,
            "n_g": self.n_g,
            "solve_time": self.solve_time_stats("wall"),
            "solve_cpu_time": self.solve_time_stats("cpu"),
            **({"solve_calibrated": self._calibrated_stats()} if self.calibrated else {}),
            "iterations_mean": float(np.mean(iters)) if iters.size else None,
            "iterations_max": int(np.max(iters)) if iters.size else None,
            "closed_loop_cost": self.closed_loop_cost,
            "closed_loop_cost_runs": [r.closed_loop_cost for r in self.runs],
            "outcomes": self.outcome_counts(),
            "fallbacks": self.fallbacks,
            "iteration_limit": self.iteration_limit,
            "not_converged": self.not_converged,
            "real_time": self.real_time(),
            **signals,
            **checks,
            "checkpoints": at_checkpoints,
            "loop_time_s": loop,
            # strict: everything but the numerical solver (plant, reference, bookkeeping and
            # the Python side of the adapter); and outside the whole Solver.solve call
            "loop_overhead_share": (loop - bare) / loop if loop > 0 else None,
            "loop_outside_solve_call_share": (loop - solve) / loop if loop > 0 else None,
            "wall_per_simulated_s": loop / sim_time if sim_time > 0 else None,
            "build_time_s": self.build_time,
            "stopped_early": None if self.stopped is None else self.stopped.as_dict(),
            "compiled": self.compiled,
            "uncompiled_reason": self.uncompiled_reason,
            "uncompiled_note": self.uncompiled_note,
            "compile_time_s": self.compile_time,
            **self.extra,
        }

    def save(self, path: str | Path) -> Path:
        """Write every run's trajectories (``.npz``: ``run<i>_<name>`` arrays, and the names
        and units of the states and inputs as string arrays, which ``numpy.load`` reads
        without pickle) and the summary (``.json``)."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        arrays: dict[str, np.ndarray] = {}
        for i, r in enumerate(self.runs):
            for name in (
                "t",
                "x",
                "u",
                "u_requested",
                "reference",
                "solve_wall",
                "solve_cpu",
                "iterations",
                "success",
                "stage_cost",
            ):
                arrays[f"run{i}_{name}"] = np.asarray(getattr(r, name))
            if r.solve_reference is not None:
                arrays[f"run{i}_solve_reference"] = r.solve_reference
            for key, v in {**r.signals, **r.checks}.items():
                arrays[f"run{i}_{key}"] = v
        for name in ("state_names", "state_units", "input_names", "input_units"):
            arrays[name] = np.asarray(getattr(self, name), dtype=str)
        npz = path.with_suffix(".npz")
        np.savez_compressed(npz, **arrays)  # type: ignore[arg-type]
        path.with_suffix(".json").write_text(json.dumps(self.summary(), indent=2))
        return npz


#: SolverOptions fields a configuration sets; ``cache_dir`` is left out (it says where
#: compiled code lives, not what it computes)
_OPTION_FIELDS = ("max_iter", "tol", "mu_init", "bound_push", "qpsol", "jit", "plugin_options")


def _n_nodes(method: str, n_nodes: int | None) -> int | None:
    """Effective ``N_l``: the method's default when ``None``."""
    return get_method(method).default_nodes if n_nodes is None else n_nodes


def check_solver_matches(solver: Solver, scenario: Scenario, config: ControllerConfig) -> None:
    """Refuse a prebuilt ``solver`` that was not built for ``scenario`` under ``config``.

    Compared: the problem, the control period, the method, the effective ``N_l``, the
    solver name and the solver options (``max_iter, tol, mu_init, bound_push, qpsol, jit``
    and ``plugin_options``, which a configuration always leaves empty). The borders are
    not compared: the tuner reuses one solver for every grid of one structure, which
    ``Nlp.check_borders`` checks.

    The problem is compared by identity: an :class:`~mpc.OcpProblem` holds CasADi
    functions, which have no value equality, and a fingerprint of its arrays would miss a
    change in the dynamics. Build the solver from ``scenario.problem`` of the very scenario
    object that is simulated (the tuner's Evaluator does).

    Raises
    ------
    SolverMismatchError
        Naming every difference, e.g. "solver was built for method ms_euler, config asks
        lgr_loc_star".
    """
    nlp = solver.nlp
    built = nlp.discretization
    diffs = []
    if nlp.problem is not scenario.problem:
        diffs.append(
            f"solver was built for another OcpProblem object than scenario {scenario.name!r}'s"
        )
    if built.control_period != scenario.control_period:
        diffs.append(
            f"solver was built for control period {built.control_period} s, scenario "
            f"{scenario.name!r} has {scenario.control_period} s"
        )
    if nlp.method != config.method:
        diffs.append(f"solver was built for method {nlp.method}, config asks {config.method}")
    n_built, n_asked = _n_nodes(nlp.method, built.n_nodes), _n_nodes(config.method, config.n_nodes)
    if n_built != n_asked:
        diffs.append(f"solver was built for n_nodes={n_built}, config asks n_nodes={n_asked}")
    if solver.name != config.solver:
        diffs.append(f"solver was built as {solver.name}, config asks {config.solver}")
    asked = config.solver_options()
    for name in _OPTION_FIELDS:
        have, want = getattr(solver.options, name), getattr(asked, name)
        if name == "plugin_options":
            have, want = dict(have), dict(want)
        if have != want:
            diffs.append(f"solver was built with {name}={have!r}, config asks {name}={want!r}")
    if diffs:
        raise SolverMismatchError(
            "The prebuilt solver does not belong to this run: "
            + "; ".join(diffs)
            + ". Build it with make_solver(transcribe(scenario.problem, "
            "config.discretization(scenario)), config.solver, config.solver_options()), or "
            "pass no solver."
        )


def _stage_cost_fn(scenario: Scenario) -> ca.Function:
    p = scenario.problem
    x = ca.SX.sym("x", p.nx)
    r = ca.SX.sym("r", p.nx)
    u = ca.SX.sym("u", p.nu)
    e = p.tracking_error(x, r)
    cost = ca.bilin(ca.DM(p.Q), e, e) + ca.bilin(ca.DM(p.R), u, u)
    return ca.Function("stage_cost", [x, u, r], [cost])


def _warm_start(
    k: int, usable: tuple[int, SolveResult] | None, dt: float
) -> tuple[SolveResult | None, float | None]:
    """Warm start of the solve at step ``k``: the last usable plan and its shift [s].

    The plan computed at step ``j`` starts at ``t_j = j Δt``; its local time ``s`` is the
    new horizon's local time ``s - (k - j) Δt``, so it is moved ``(k - j) Δt`` ahead (one
    period in a loop without failures; ``(k - j)`` is an integer, so the shift is the same
    float every step and its map stays cached). ``(None, None)`` — a cold start — when
    there is no usable plan or the shift reaches the end of its horizon.
    """
    if usable is None:
        return None, None
    j, res = usable
    shift = (k - j) * dt
    if shift >= res.solution.borders[-1]:
        return None, None
    return res, shift


def _applied_input(
    res: SolveResult, k: int, last_good: tuple[int, SolveResult] | None, dt: float
) -> tuple[np.ndarray, str]:
    """The input to apply (before clipping) and the fallback note (module docstring)."""
    u_req = res.u0
    if res.success:
        return u_req, ""
    if (
        res.iteration_limit
        and res.max_constraint_violation <= USABLE_VIOLATION
        and np.all(np.isfinite(u_req))
    ):
        return u_req, "iteration_limit"
    if last_good is not None:
        j, good = last_good
        elapsed = (k - j) * dt
        if elapsed < good.solution.borders[-1]:
            return good.solution.control_at(elapsed)[0], "previous_plan"
    if np.all(np.isfinite(u_req)):
        return u_req, "iterate"
    return np.zeros(res.solution.nlp.problem.nu), "zero"


class _Run:
    """One run from one initial state, advanced in pieces (:meth:`advance`) and recorded
    at any step (:meth:`record`). The loop does only what a real controller does (solve,
    apply, measure); references, costs, signals, checks and the predictions of the steps
    ``predict_at`` are evaluated on the recorded results in :meth:`record`.
    """

    def __init__(
        self,
        scenario: Scenario,
        solver: Solver,
        plant: Any,
        x0: np.ndarray,
        n_steps: int,
        stage_cost: ca.Function,
        tick: Callable[[], None] | None,
        borders: Any = None,
        predict_at: frozenset[int] = frozenset(),
        watch: _StopWatch | None = None,
        calibration: Callable[[], float] | None = None,
    ) -> None:
        self.scenario, self.solver, self.plant = scenario, solver, plant
        self.calibration = calibration
        self.reference_l: list[float] = []
        self.stage_cost, self.tick, self.borders = stage_cost, tick, borders
        self.predict_at, self.watch = predict_at, watch
        problem = scenario.problem
        #: steps planned; ``k`` steps made so far; ``stopped``: its stop rule ended it
        self.n_steps = n_steps
        self.k = 0
        self.stopped = False
        # values the loop creates itself go into lists, made arrays in record() (the same
        # values): a list append 0.04 µs against 0.11 µs for a store into a numpy element
        # and 0.24 µs into a row (timeit, warm, the call included; seven per step, more
        # right after a solve with the interpreter's caches cold). What the plant returns
        # is copied into rows: a plant may reuse its arrays.
        self.xs = np.empty((n_steps + 1, problem.nx))
        self.applied = np.empty((n_steps, problem.nu))
        self.lists: tuple[list[Any], ...] = tuple([] for _ in range(9))
        self.loop_time = 0.0
        self.last_good: tuple[int, SolveResult] | None = None  # last converged (step, result)
        self.usable: tuple[int, SolveResult] | None = None  # ... or usable-limit solve
        self.kept: dict[int, SolveResult] = {}  # the solves whose plans are shown (predict_at)
        plant.reset(x0, 0.0)
        self.x = np.asarray(x0, dtype=float).copy()

    @property
    def done(self) -> bool:
        return self.stopped or self.k >= self.n_steps

    def advance(self, until: int) -> None:
        """Make the steps ``self.k .. until - 1`` (to at most :attr:`n_steps`), unless the
        stop rule ends the run first."""
        if self.done:
            return
        scenario, solver, plant, watch = self.scenario, self.solver, self.plant, self.watch
        problem = scenario.problem
        dt = scenario.control_period
        K = min(until, self.n_steps)
        xs, applied = self.xs, self.applied
        us_l, ureq_l, wall_l, bare_l, cpu_l, iters_l, ok_l, status, fallback = self.lists
        applied_input = getattr(plant, "applied_input", None)
        u_min, u_max = problem.u_min, problem.u_max
        tick, borders, predict_at, kept = self.tick, self.borders, self.predict_at, self.kept
        x, last_good, usable = self.x, self.last_good, self.usable
        adjust = scenario.adjust_reference
        reference_fn = scenario.reference
        stage_params = scenario.stage_params
        calibration, reference_l = self.calibration, self.reference_l
        t_start = time.perf_counter()
        for k in range(self.k, K):
            t = k * dt
            if adjust is None:
                reference: Any = reference_fn
            else:

                def reference(times: np.ndarray, x_meas: np.ndarray = x) -> np.ndarray:
                    return adjust(x_meas, reference_fn(times))

            warm, shift = _warm_start(k, usable, dt)
            res = solver.solve(
                x,
                reference,
                stage_params=stage_params,
                t0=t,
                warm_start=warm,
                shift=shift,
                borders=borders,
            )
            if calibration is not None:  # beside the solve, not in its time
                reference_l.append(calibration())
            u_req = res.u0
            if res.success:  # what _applied_input returns then, without calling it
                u, note = u_req, ""
                last_good = usable = (k, res)
            else:
                u, note = _applied_input(res, k, last_good, dt)
                if res.iteration_limit and np.all(np.isfinite(res.x)):
                    # the cap interrupted a solve under way: its iterate is progress
                    usable = (k, res)
                logger.debug(
                    "t=%.3f s: %s failed (%s); fallback %s", t, solver.name, res.status, note
                )
            u = np.minimum(np.maximum(u, u_min), u_max)
            xs[k] = x
            us_l.append(u)
            ureq_l.append(u_req)
            wall_l.append(res.wall_time)
            cpu_l.append(res.cpu_time)
            iters_l.append(res.iterations)
            ok_l.append(res.success)
            bare_l.append(res.solver_time)
            if k in predict_at:
                kept[k] = res
            status.append(res.status)
            fallback.append(note)
            x = plant.step(u, dt)
            applied[k] = u if applied_input is None else applied_input()
            if tick is not None:
                tick()
            if watch is not None:
                xs[k + 1] = x
                if watch.after_step(k, note, xs, applied, dt):
                    self.stopped = True  # the verdict is decided: the run ends here
                    K = k + 1
                    break
        self.loop_time += time.perf_counter() - t_start
        self.k = max(self.k, K)
        self.x, self.last_good, self.usable = x, last_good, usable

    def record(self) -> RunRecord:
        """The run so far: its :attr:`k` steps (all of them once it is :attr:`done`)."""
        scenario = self.scenario
        problem = scenario.problem
        dt = scenario.control_period
        nu = problem.nu
        u_min, u_max = problem.u_min, problem.u_max
        K = self.k
        xs, applied = self.xs[: K + 1].copy(), self.applied[:K].copy()
        xs[K] = self.x
        us_l, ureq_l, wall_l, bare_l, cpu_l, iters_l, ok_l, status, fallback = self.lists
        us = np.array(us_l, dtype=float).reshape(K, nu)
        ureq = np.array(ureq_l, dtype=float).reshape(K, nu)
        times = np.arange(K) * dt
        t_all = np.arange(K + 1) * dt
        reference_fn, adjust = scenario.reference, scenario.adjust_reference
        refs = np.asarray(reference_fn(t_all), dtype=float)
        if adjust is not None:
            refs = np.stack([adjust(xs[k], refs[k : k + 1])[0] for k in range(K + 1)])
        if K:
            costs = np.asarray(self.stage_cost.map(K)(xs[:K].T, us.T, refs[:K].T)).ravel()
        else:
            costs = np.zeros(0)
        checks: dict[str, np.ndarray] = {
            "input_violation": np.maximum(
                np.max(np.maximum(ureq - u_max, u_min - ureq), axis=1), 0.0
            )
        }
        params = (
            np.asarray(scenario.stage_params(t_all[1:]))
            if scenario.stage_params is not None and K
            else np.zeros((K, 0))
        )
        for name, fn in scenario.plant_checks.items():
            checks[name] = np.asarray(fn(xs[1:], applied, params), dtype=float)
        signals = {name: fn(xs[:K], refs[:K]) for name, fn in scenario.signals.items()}
        predictions = {}
        for k, res in self.kept.items():
            s = np.linspace(0.0, float(res.solution.borders[-1]), _PREDICTION_SAMPLES)
            predictions[k] = {
                "t": k * dt + s,
                "x": res.solution.state_at(s),
                "u": res.solution.control_at(s),
            }
        return RunRecord(
            t=times,
            x=xs,
            u=us,
            u_requested=ureq,
            reference=refs,
            solve_wall=np.array(wall_l, dtype=float),
            solver_time=np.array(bare_l, dtype=float),
            solve_cpu=np.array(cpu_l, dtype=float),
            iterations=np.array(iters_l, dtype=int),
            success=np.array(ok_l, dtype=bool),
            status=tuple(status),
            fallback=tuple(fallback),
            stage_cost=costs,
            signals=signals,
            checks=checks,
            loop_time=self.loop_time,
            predictions=predictions,
            solve_reference=(
                None if self.calibration is None else np.array(self.reference_l, dtype=float)
            ),
        )


def planned_steps(scenario: Scenario, sim_time: float | None = None) -> int:
    """Control steps :func:`simulate` makes over all runs of ``scenario`` (no early stop):
    ``round(duration / Δt)`` (at least 1) per initial state, the duration cut to
    ``sim_time`` if given."""
    duration = scenario.duration if sim_time is None else min(sim_time, scenario.duration)
    if not duration > 0:
        raise InvalidScenarioError(f"`sim_time > 0` must hold, but got {sim_time=}.")
    return max(1, round(duration / scenario.control_period)) * len(scenario.initial_states)


#: points per predicted trajectory (``simulate(predictions=...)``)
_PREDICTION_SAMPLES = 200


def simulate(
    scenario: Scenario,
    config: ControllerConfig | None = None,
    *,
    sim_time: float | None = None,
    progress: bool = False,
    solver: Solver | None = None,
    predictions: Sequence[int] = (),
    stop: StopRule | None = None,
    calibration: Callable[[], float] | None = None,
) -> ClosedLoopResult:
    """Run ``scenario`` in closed loop under ``config`` (default: the MS baseline).

    Parameters
    ----------
    sim_time : float, optional
        Simulate only the first ``sim_time`` seconds of each run (quick checks).
    progress : bool
        Show a progress bar on stderr.
    solver : Solver, optional
        A prebuilt solver of this configuration (the tuner reuses one per (scenario,
        method, N_l, N_int, solver)); it solves on the configuration's borders. One built
        for another configuration or problem raises :class:`SolverMismatchError` (see
        :func:`check_solver_matches`); borders that would change its structure raise
        :class:`mpc.GridStructureError`.
    predictions : sequence of int
        Control steps ``k`` whose open-loop plans are kept (``RunRecord.predictions``):
        the predicted trajectory over the horizon from ``t = k Δt``, from the
        transcription's own interpolation (:meth:`mpc.Solution.state_at`). Steps beyond
        the run are refused.
    stop : StopRule, optional
        End the call as soon as its verdict is decided (too many fallbacks, a plant
        check beyond its limit): the run is cut after that step, later runs are not made,
        and :attr:`ClosedLoopResult.stopped` says where and why. Without it every run
        goes to its end.
    calibration : callable, optional
        A fixed computation, run right after each step's solve (outside its timing), that
        returns its own CPU time [s] — e.g. one fixed solve of a baseline controller. Each
        run records it (``RunRecord.solve_reference``) and the result's
        ``solve_time_stats("calibrated")`` gives the quantiles of each solve's CPU time
        over the calibration beside it: a slowdown of the machine that lasts over a solve
        and the calibration right after it (another process, another virtual machine on
        the host) slows both and cancels. Measured on the OOS scenarios (30 s, FMU
        plant), three candidates' J1 spread (max - min over median) over four closed
        loops: 33 % on the CPU clock, 6 % calibrated, for 1.86x the wall time (median;
        ``python bench/decisions.py clock``).

    See :class:`ClosedLoop` for a closed loop that pauses at a time and goes on.
    """
    with ClosedLoop(
        scenario,
        config,
        sim_time=sim_time,
        progress=progress,
        solver=solver,
        predictions=predictions,
        stop=stop,
        calibration=calibration,
    ) as loop:
        return loop.finish()


class ClosedLoop:
    """A closed loop that can pause: :func:`simulate` in pieces.

    ``ClosedLoop(scenario, config, ...)`` takes :func:`simulate`'s arguments and builds the
    solver; :meth:`run_until` advances every run (one per initial state) to a time and
    returns the result so far, each run cut there; :meth:`finish` goes on to the end and
    returns what :func:`simulate` returns — the same steps, solves and plant as one
    uninterrupted call, because the plant, the solver's warm start and the records stay
    alive in between. A run that paused keeps its plant open, so a scenario of several
    initial states paused before its end holds one plant per started run (the FMU
    instantiated once for each); a run that ended hands its plant to the next.

    Used as a context manager (or :meth:`close`), which releases the plants. A study's
    multi-fidelity rule (``StudySpec.short_time``) decides on ``run_until(short_time)``
    whether the rest of a candidate's closed loops is worth simulating.
    """

    def __init__(
        self,
        scenario: Scenario,
        config: ControllerConfig | None = None,
        *,
        sim_time: float | None = None,
        progress: bool = False,
        solver: Solver | None = None,
        predictions: Sequence[int] = (),
        stop: StopRule | None = None,
        calibration: Callable[[], float] | None = None,
    ) -> None:
        config = ControllerConfig() if config is None else config
        self._calibration = calibration
        self.scenario, self.config = scenario, config
        self.duration = scenario.duration if sim_time is None else min(sim_time, scenario.duration)
        n_steps = planned_steps(scenario, sim_time) // len(scenario.initial_states)
        bad = [k for k in predictions if not 0 <= int(k) < n_steps]
        if bad:
            raise InvalidScenarioError(
                f"`predictions` must be control steps in 0..{n_steps - 1} (the run has "
                f"{n_steps} steps of {scenario.control_period:g} s), but got {bad}."
            )
        self.n_steps = n_steps
        self._predict_at = frozenset(int(k) for k in predictions)
        t0 = time.perf_counter()
        disc = config.discretization(scenario)
        self._borders = None
        self.compile_time = 0.0
        if solver is None:
            solver = make_solver(
                transcribe(scenario.problem, disc), config.solver, config.solver_options()
            )
            self.compile_time = solver.build_info.compile_time
        else:
            check_solver_matches(solver, scenario, config)
            self._borders = solver.nlp.check_borders(disc.borders)
        self.solver = solver
        self.build_time = time.perf_counter() - t0
        self._stage_cost = _stage_cost_fn(scenario)
        n_runs = len(scenario.initial_states)
        self._watch = None if stop is None else _StopWatch(stop, scenario, n_steps * n_runs)
        self._bar: Any = None
        self._tick: Callable[[], None] | None = None
        if progress:
            from tqdm import tqdm

            self._bar = tqdm(
                total=n_steps * n_runs,
                unit="solve",
                desc=f"{scenario.name} {config.method}/{config.solver}",
                leave=False,
            )
            self._tick = self._bar.update
        self._plants = ExitStack()
        self._idle: list[Any] = []  # plants of runs that ended, free for the next run
        self._runs: list[_Run] = []
        self._logged = False

    # ---- advancing ------------------------------------------------------------------------
    @property
    def stopped(self) -> EarlyStop | None:
        """Where and why the stop rule ended the call (None: it did not)."""
        return None if self._watch is None else self._watch.stopped

    @property
    def done(self) -> bool:
        """Every run is at its end, or the stop rule ended the call."""
        return self.stopped is not None or (
            len(self._runs) == len(self.scenario.initial_states) and all(r.done for r in self._runs)
        )

    def run_until(self, t: float) -> ClosedLoopResult:
        """Advance every run to ``t`` seconds (at most the duration), run after run, and
        return the result so far: each run cut at ``round(t / Δt)`` steps (at least one).
        Runs already past ``t`` stay where they are."""
        if not t > 0:
            raise InvalidScenarioError(f"`t > 0` must hold, but got {t=}.")
        until = min(self.n_steps, max(1, round(t / self.scenario.control_period)))
        self._advance(until)
        return self._result(min(t, self.duration))

    def finish(self) -> ClosedLoopResult:
        """Run to the end (or to the stop rule's verdict) and return the whole result."""
        self._advance(self.n_steps)
        result = self._result(self.duration)
        if not self._logged:
            self._logged = True
            self._log(result)
        return result

    def _advance(self, until: int) -> None:
        scenario = self.scenario
        for i, x0 in enumerate(scenario.initial_states):
            if self.stopped is not None:
                return
            if i == len(self._runs):
                self._runs.append(
                    _Run(
                        scenario,
                        self.solver,
                        self._plant(),
                        np.asarray(x0, float),
                        self.n_steps,
                        self._stage_cost,
                        self._tick,
                        self._borders,
                        self._predict_at,
                        self._watch,
                        self._calibration,
                    )
                )
            run = self._runs[i]
            if self._watch is not None:
                self._watch.run = i
            run.advance(until)
            if run.done and run.plant is not None:
                self._idle.append(run.plant)
                run.plant = None

    def _plant(self) -> Any:
        if self._idle:
            return self._idle.pop()
        return self._plants.enter_context(self.scenario.plant_factory())

    # ---- results --------------------------------------------------------------------------
    def _result(self, t: float) -> ClosedLoopResult:
        scenario, solver = self.scenario, self.solver
        return ClosedLoopResult(
            scenario=scenario.name,
            config=self.config,
            runs=tuple(r.record() for r in self._runs),
            n_x=solver.nlp.n_x,
            n_g=solver.nlp.n_g,
            build_time=self.build_time,
            compiled=solver.build_info.compiled,
            uncompiled_reason=solver.build_info.reason,
            uncompiled_note=solver.build_info.note,
            compile_time=self.compile_time,
            checkpoints=tuple((n, tc) for n, tc in scenario.checkpoints if tc <= t),
            control_period=scenario.control_period,
            state_names=tuple(scenario.model.state_names),
            state_units=tuple(scenario.model.state_units),
            input_names=tuple(scenario.model.input_names),
            input_units=tuple(scenario.model.input_units),
            stopped=self.stopped,
            scenario_options=dict(scenario.options),
        )

    def _log(self, result: ClosedLoopResult) -> None:
        config = self.config
        if result.stopped is not None:
            logger.info(
                "%s %s/%s: %s",
                self.scenario.name,
                config.method,
                config.solver,
                result.stopped.describe(),
            )
        logger.info(
            "%s %s/%s: Π=%.4g, fallbacks=%d, q95=%.3g ms",
            self.scenario.name,
            config.method,
            config.solver,
            result.closed_loop_cost,
            result.fallbacks,
            1e3 * (result.solve_time_stats()["q95_s"] or float("nan")),
        )

    # ---- resources ------------------------------------------------------------------------
    def close(self) -> None:
        """Release the plants and the progress bar (the results stay valid)."""
        for run in self._runs:
            run.plant = None
        self._idle.clear()
        try:
            self._plants.close()
        finally:
            if self._bar is not None:
                self._bar.close()
                self._bar = None

    def __enter__(self) -> ClosedLoop:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
