"""Scenarios and controller configurations: what a closed-loop run is made of.

A :class:`Scenario` bundles a prediction model with its OCP, a plant, initial states, a
reference and the checks measured on the plant. The runner only calls these hooks, so a
user's own problem (any CasADi model, any FMU, any reference) is one more registry entry;
nothing in ``sim.runner`` or above knows which scenario it runs.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ocptune.mpc import Discretization, OcpProblem, SolverOptions, check_solver, get_method
from ocptune.mpc.models import Model
from ocptune.sim.errors import InvalidScenarioError
from ocptune.sim.plant import Plant

__all__ = ["ControllerConfig", "Quantity", "Scenario"]

Signal = Callable[[np.ndarray, np.ndarray], np.ndarray]


@dataclass(frozen=True, kw_only=True)
class Quantity:
    """How to show a signal or a plant check of a scenario.

    ``label`` in words, ``unit`` (``"m"``, ``"deg"``, ...). A plant check is a violation,
    its value minus ``limit``: with ``limit`` given, plots show the quantity itself (check
    + limit) with a line at the limit and the violations shaded (the field-of-view angle
    with its 30° limit); a signal with a ``limit`` gets the line.
    """

    label: str
    unit: str
    limit: float | None = None


@dataclass(frozen=True, kw_only=True)
class Scenario:
    """One closed-loop experiment (possibly several runs from several initial states).

    Attributes
    ----------
    model, problem : Model, OcpProblem
        Prediction model and the OCP the MPC solves.
    control_period : float
        MPC sampling period Δt [s].
    baseline_intervals : int
        Intervals of the baseline MS grid (Δt each).
    duration : float
        Simulated time of one run [s].
    initial_states : sequence of ndarray (nx,)
        One run per initial state.
    reference : callable
        Absolute times (n,) -> reference states (n, nx).
    stage_params : callable or None
        Absolute times (n,) -> path-constraint parameters (n, n_stage_params).
    plant_factory : callable
        ``() -> Plant``; called once per scenario run batch, reset per initial state.
    adjust_reference : callable or None
        ``(x_measured (nx,), rows (n, nx)) -> rows``, e.g. to keep a reference quaternion in
        the measured hemisphere.
    signals : mapping of str to callable
        ``(states (n, nx), references (n, nx)) -> (n,)`` error signals reported per step,
        e.g. ``position_error_m``.
    plant_checks : mapping of str to callable
        ``(X (K, nx), U_applied (K, nu), stage_params (K, n_p)) -> violations (K,)``
        (positive is violated), evaluated on the states measured on the plant after each
        step and the inputs the plant applied.
    checkpoints : sequence of (str, float)
        Named times whose errors are reported (e.g. the end of each phase).
    quantities : mapping of str to Quantity
        Label, unit and limit of each signal and plant check by name, for plots and tables
        (``input_violation``, added by the runner, is described there).
    phases : sequence of (str, float)
        Named phases by their start time [s] (``oos_hybrid``: approach, escape, return),
        marked on plots.
    search_bounds : mapping or None
        The scenario's own bounds of a tuner's search space, ``{"length_bounds": (min,
        max), "horizon_bounds": (min, max)}`` [s] (either may be left out); None: the tuner
        derives them from ``control_period`` and ``baseline_horizon``
        (:func:`ocptune.tuner.space.default_bounds`).
    options : mapping
        The options :func:`sim.scenarios.get_scenario` built it with that differ from the
        factory's defaults (e.g. ``{"plant": "rk4"}``; empty for the defaults): part of
        the names of a run's files (:meth:`sim.runner.ClosedLoopResult.stem`).
    """

    name: str
    description: str
    model: Model
    problem: OcpProblem
    control_period: float
    baseline_intervals: int
    duration: float
    initial_states: Sequence[np.ndarray]
    reference: Callable[[np.ndarray], np.ndarray]
    plant_factory: Callable[[], Plant]
    stage_params: Callable[[np.ndarray], np.ndarray] | None = None
    adjust_reference: Callable[[np.ndarray, np.ndarray], np.ndarray] | None = None
    signals: Mapping[str, Signal] = field(default_factory=dict)
    plant_checks: Mapping[str, Callable[..., np.ndarray]] = field(default_factory=dict)
    checkpoints: Sequence[tuple[str, float]] = ()
    state_labels: Sequence[str] = ()
    input_labels: Sequence[str] = ()
    quantities: Mapping[str, Quantity] = field(default_factory=dict)
    phases: Sequence[tuple[str, float]] = ()
    search_bounds: Mapping[str, tuple[float, float]] | None = None
    options: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if not self.control_period > 0 or not self.duration >= self.control_period:
            raise InvalidScenarioError(
                f"Scenario {self.name!r}: need 0 < control_period <= duration, but got "
                f"control_period={self.control_period}, duration={self.duration}."
            )
        for x0 in self.initial_states:
            if np.shape(x0) != (self.model.nx,):
                raise InvalidScenarioError(
                    f"Scenario {self.name!r}: initial states must have shape "
                    f"({self.model.nx},), but got {np.shape(x0)}."
                )
        if not self.initial_states:
            raise InvalidScenarioError(f"Scenario {self.name!r} has no initial state.")
        for key, bounds in (self.search_bounds or {}).items():
            if key not in ("length_bounds", "horizon_bounds"):
                raise InvalidScenarioError(
                    f"Scenario {self.name!r}: `search_bounds` takes length_bounds and "
                    f"horizon_bounds, but got {key!r}."
                )
            lo, hi = (float(v) for v in bounds)
            if not 0 < lo < hi < np.inf:
                raise InvalidScenarioError(
                    f"Scenario {self.name!r}: `search_bounds[{key!r}]` must be (min, max) "
                    f"with 0 < min < max, but got {tuple(bounds)!r}."
                )

    @property
    def baseline_horizon(self) -> float:
        return self.control_period * self.baseline_intervals


@dataclass(frozen=True, kw_only=True)
class ControllerConfig:
    """An MPC configuration: any method, grid and solver of ``mpc``.

    The grid is ``borders`` if given, else ``n_intervals`` uniform intervals over
    ``horizon`` (defaults: the scenario's baseline grid).

    Solver defaults are for warm-started real-time solves: 15 iterations (seed 4.1.3),
    tolerance 1e-4, interior-point start ``mu_init=1e-3``, ``bound_push=1e-6``. On the 120 s
    ``oos_tracking`` baseline (FATROP, RK4 plant) they stop 2 instead of 13 of 1200 solves at
    the iteration cap, with 4.2 instead of 13.1 iterations on average, against the solvers'
    defaults (``python bench/decisions.py settings``, 2026-12-15).

    ``jit`` is :class:`mpc.SolverOptions`' (``"auto"``: compiled NLP functions where a C
    compiler is found); a run's summary says whether the timed code was ``compiled``.
    """

    method: str = "ms_euler"
    n_nodes: int | None = None
    n_intervals: int | None = None
    horizon: float | None = None
    borders: tuple[float, ...] | None = None
    solver: str = "fatrop"
    max_iter: int = 15
    tol: float = 1e-4
    mu_init: float | None = 1e-3
    bound_push: float | None = 1e-6
    qpsol: str = "qrqp"
    jit: bool | str = "auto"

    def __post_init__(self) -> None:
        get_method(self.method)
        check_solver(self.solver)
        if self.borders is not None:
            if self.n_intervals is not None or self.horizon is not None:
                raise InvalidScenarioError(
                    "Give either `borders` or `n_intervals`/`horizon`, not both."
                )
            object.__setattr__(self, "borders", tuple(float(b) for b in self.borders))
        if self.horizon is not None and not self.horizon > 0:
            raise InvalidScenarioError(f"`horizon > 0` must hold, but got {self.horizon=}.")
        if self.n_intervals is not None and self.n_intervals < 1:
            raise InvalidScenarioError(
                f"`n_intervals >= 1` must hold, but got {self.n_intervals=}."
            )
        SolverOptions(max_iter=self.max_iter, tol=self.tol, qpsol=self.qpsol, jit=self.jit)

    def discretization(self, scenario: Scenario) -> Discretization:
        if self.borders is not None:
            return Discretization(
                method=self.method,
                borders=self.borders,
                control_period=scenario.control_period,
                n_nodes=self.n_nodes,
            )
        info = get_method(self.method)
        n_int = self.n_intervals
        if n_int is None:
            n_int = (
                1
                if info.is_global
                else (scenario.baseline_intervals if "n_nodes" not in info.parameters else 2)
            )
        horizon = scenario.baseline_horizon if self.horizon is None else self.horizon
        return Discretization.uniform(
            self.method,
            horizon=horizon,
            n_intervals=n_int,
            control_period=scenario.control_period,
            n_nodes=self.n_nodes,
        )

    def solver_options(self) -> SolverOptions:
        return SolverOptions(
            max_iter=self.max_iter,
            tol=self.tol,
            qpsol=self.qpsol,
            jit=self.jit,
            mu_init=self.mu_init,
            bound_push=self.bound_push,
        )

    def as_dict(self) -> dict[str, Any]:
        return {
            "method": self.method,
            "n_nodes": self.n_nodes,
            "n_intervals": self.n_intervals,
            "horizon": self.horizon,
            "borders": None if self.borders is None else list(self.borders),
            "solver": self.solver,
            "max_iter": self.max_iter,
            "tol": self.tol,
            "jit": self.jit,
        }
