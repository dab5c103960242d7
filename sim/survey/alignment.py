"""Open-loop alignment of the node counts (seed section 3.2.1, table 3.3).

Every collocation method gets the smallest node count whose open-loop prediction is as
accurate as the multiple-shooting baseline's (``ms_euler`` with the configuration's
``N^MS``), measured against a fine MS-RK4 reference:

1. ``n_initial`` initial states uniform in the OCP's terminal region
   (:func:`sample_terminal_region`);
2. per initial state the reference solution: the same OCP by ``ms_rk4`` with ten times
   the MS steps over the same horizon;
3. the cumulated Q-weighted error of a method (seed eq. 3.7),
   ``e = Σ_i (x^m(t_i) − x^ref_i)ᵀ Q (x^m(t_i) − x^ref_i)`` over the reference's nodes
   ``t_i``, where ``x^m`` is the method's own continuous prediction
   (:meth:`mpc.Solution.state_at`: linear between shooting nodes, the interpolating
   polynomial of a collocation method); ``e`` and ``e_MS`` are the **means over the
   initial states**;
4. from the method's minimum node count, ``N ← N + 1`` (local methods: one node more in
   every interval) until ``|e − e_MS| / e_MS <= 0.1`` (seed eq. 3.8), see :func:`align`.

Run on pendulum3 (5 initial states, seed 0; '0330' likewise)::

    python -c "import pathlib; from ocptune.sim.scenarios import get_scenario; \\
    from ocptune.sim.survey.alignment import align, parse_config, write_alignment; \\
    rows = align(get_scenario('pendulum3'), parse_config('0110'), progress=True); \\
    write_alignment(rows, pathlib.Path('out'))"

gave (2026-12-15, 36 s for 0110 and 118 s for 0330 on a shared 2-core machine; † = the
first ``N`` at least as accurate as MS lies below the band of eq. 3.8, see :func:`align`)::

    config  MS       MS-RK4   TC       HS       LGL      LGL-LOC    LGR       LGR-LOC
    0110    10 (10)  10 (10)  6 (11)   8 (6)    6 (9)    14 † (14)  5 † (8)   6 (12)
    0330    30 (30)  30 (30)  17 (23)  23 (13)  10 (10)  22 (22)    9 (16)    12 (22)

(the seed's table 3.3 in parentheses). LGL-LOC agrees at both, LGL at 0330; the other
methods need fewer nodes than the seed found, except HS, which needs more, and more than
TC, the reverse of the seed's order. Without the MPC constraint (``mpc_constraint=False``)
every count is the same except LGL-LOC's, 10 and 16.

What the error measures explains a good part of the differences: MS-RK4 at ``N^MS`` has 2.1×
(0110) and 1.6× (0330) the error of MS-Euler, and at the MS nodes alone 4.3× (0110: 0.0189
against 0.0044, the sum of eq. 3.7 over every tenth reference time); the reference's own
nodes, interpolated linearly, already give 0.085 of MS-Euler's 0.087. So ``e`` is dominated
by the linear interpolation between shooting nodes and by what the reference's ten times
finer inputs do, not by the integrator's error. A likely reading (not tested here): a method
whose inputs are finer (TC: linear inputs; LGR/LGL: one input per node, dense near t = 0)
follows the reference with few nodes, while HS holds one input per step as MS does. The
seed's pendulum parameters and solver tolerances are not known here, so the remaining
difference is not accounted for.
"""

from __future__ import annotations

import csv
import dataclasses
import math
import sys
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ocptune.mpc import (
    Discretization,
    OcpProblem,
    Solution,
    SolverOptions,
    get_method,
    make_solver,
    transcribe,
)
from ocptune.mpc.terminal import sample_in_ellipsoid
from ocptune.sim.errors import InvalidScenarioError
from ocptune.sim.scenario import Scenario

__all__ = [
    "SEED_TABLE_3_3",
    "SURVEY_METHODS",
    "Alignment",
    "Reference",
    "SurveyConfig",
    "align",
    "discretization_for",
    "method_error",
    "parse_config",
    "reference_solution",
    "sample_terminal_region",
    "write_alignment",
]

#: the survey's methods in the column order of seed table 3.3 (registry names)
SURVEY_METHODS: tuple[str, ...] = (
    "ms_euler",
    "ms_rk4",
    "trapezoidal",
    "hermite_simpson",
    "lgl",
    "lgl_loc",
    "lgr",
    "lgr_loc",
)

#: what seed table 3.3 calls each method
SEED_NAMES: dict[str, str] = {
    "ms_euler": "MS",
    "ms_rk4": "MS-RK4",
    "trapezoidal": "TC",
    "hermite_simpson": "HS",
    "lgl": "LGL",
    "lgl_loc": "LGL-LOC",
    "lgr": "LGR",
    "lgr_loc": "LGR-LOC",
    "lgr_loc_star": "LGR-LOC*",
}

#: seed table 3.3 (three-joint pendulum): configuration -> method -> the seed's N^m
SEED_TABLE_3_3: dict[str, dict[str, int]] = {
    code: dict(zip(SURVEY_METHODS, counts, strict=True))
    for code, counts in {
        "0110": (10, 10, 11, 6, 9, 14, 8, 12),
        "0330": (30, 30, 23, 13, 10, 22, 16, 22),
        "0550": (50, 50, 39, 21, 13, 28, 20, 30),
    }.items()
}

#: baseline methods: N^MS by definition (seed table 3.3), not aligned
BASELINES: tuple[str, ...] = ("ms_euler", "ms_rk4")

#: the reference has this many times the MS steps (seed: N^ref = 10 N^MS)
REFERENCE_REFINEMENT = 10

#: open-loop solves: converged tightly, so that the error measured is the discretisation's
OPEN_LOOP_OPTIONS = SolverOptions(max_iter=3000, tol=1e-10, jit=False)


@dataclass(frozen=True, kw_only=True)
class SurveyConfig:
    """A baseline configuration of seed table 3.2: horizon and MS node count.

    ``"0110"``: the first two digits are the horizon ``T`` in tenths of a second, the last
    two the MS node count ``N^MS``.

    Attributes
    ----------
    code : str
        The seed's acronym, e.g. ``"0110"``.
    horizon : float
        Prediction horizon ``T`` [s].
    n_steps : int
        The seed's ``N^MS``: the MS shooting nodes ``x_1 .. x_N`` of NLP 2.20, the measured
        initial state included, so ``N^MS − 1`` steps (see :attr:`n_intervals`).

    Notes
    -----
    Why nodes, not steps: NLP 2.20 optimises ``x_1..x_N, u_1..u_{N-1}`` (``N − 1`` steps),
    and table 3.2 gives ``Δt = 0.011 s`` for 0110, which is ``0.1 s / 9``, not
    ``0.1 s / 10``; the project's ``pendulum3`` setup reads it the same way (10 nodes,
    9 steps of 0.011 s). The MPC sampling period is :attr:`control_period` ``= T/(N−1)``.
    """

    code: str
    horizon: float
    n_steps: int

    def __post_init__(self) -> None:
        if not self.horizon > 0:
            raise InvalidScenarioError(
                f"`horizon > 0` must hold, but got horizon={self.horizon} (config {self.code!r})."
            )
        if not isinstance(self.n_steps, int) or self.n_steps < 2:
            raise InvalidScenarioError(
                f"`n_steps >= 2` must hold (N^MS counts the shooting nodes, the initial one "
                f"included), but got n_steps={self.n_steps} (config {self.code!r})."
            )

    @property
    def n_intervals(self) -> int:
        """MS steps ``N^MS − 1``."""
        return self.n_steps - 1

    @property
    def control_period(self) -> float:
        """The MS step ``Δt = T / (N^MS − 1)`` [s], the MPC's sampling period."""
        return self.horizon / self.n_intervals


def parse_config(code: str) -> SurveyConfig:
    """The :class:`SurveyConfig` of a seed acronym such as ``"0110"`` (T 0.1 s, N^MS 10).

    Raises
    ------
    InvalidScenarioError
        For anything but four digits with ``T > 0`` and ``N^MS >= 2``.
    """
    if not isinstance(code, str) or len(code) != 4 or not code.isascii() or not code.isdigit():
        raise InvalidScenarioError(
            f"A survey configuration is four digits TTNN (T in tenths of a second, then the "
            f"MS node count, e.g. '0110' = 0.1 s with 10 nodes), but got {code!r}."
        )
    tenths, nodes = int(code[:2]), int(code[2:])
    if tenths == 0:
        raise InvalidScenarioError(
            f"Configuration {code!r}: the horizon (first two digits, tenths of a second) "
            "must be positive, but it is 00."
        )
    if nodes < 2:
        raise InvalidScenarioError(
            f"Configuration {code!r}: the MS node count (last two digits) must be at least 2 "
            f"(the initial node and one more), but it is {nodes}."
        )
    return SurveyConfig(code=code, horizon=tenths / 10.0, n_steps=nodes)


def sample_terminal_region(problem: OcpProblem, n: int, seed: int, center: Any) -> np.ndarray:
    """``n`` states uniform in the terminal region ``{x: (x−c)ᵀ P (x−c) <= alpha}``.

    Parameters
    ----------
    problem : OcpProblem
        Its ``P`` and ``terminal_alpha`` define the region (on the tracking error; only
        ``error = x − x_ref`` problems, ``ne == nx``, have it in state space).
    n : int
        Number of samples.
    seed : int
        Seed of :func:`numpy.random.default_rng`.
    center : array_like, shape (nx,)
        The equilibrium the region is centred on (the scenario's constant reference).

    Returns
    -------
    ndarray, shape (n, nx)
    """
    if problem.terminal_alpha is None:
        raise InvalidScenarioError(
            "The OCP has no terminal region (terminal_alpha=None) to sample initial states "
            "from; give the problem a terminal_alpha."
        )
    if problem.error is not None or problem.ne != problem.nx:
        raise InvalidScenarioError(
            "The terminal region is on a tracking error other than x − x_ref "
            f"(ne={problem.ne}, nx={problem.nx}), so it is not an ellipsoid of states to "
            "sample from."
        )
    rng = np.random.default_rng(seed)
    return sample_in_ellipsoid(problem.P, problem.terminal_alpha, center, n, rng)


def discretization_for(
    method: str, config: SurveyConfig, n_nodes: int, control_period: float
) -> Discretization:
    """The grid of ``method`` with the seed's node count ``N^m = n_nodes`` over ``config.horizon``.

    What the seed's ``N`` counts (table 3.3, NLPs 2.3-2.8):

    * ``ms_euler``, ``ms_rk4``, ``trapezoidal``, ``hermite_simpson``: the state nodes
      ``x_1..x_N`` on a uniform grid, so ``N − 1`` equal steps of ``T/(N−1)`` (NLPs 2.20,
      2.3, 2.4; Hermite-Simpson in compressed form, whose midpoints are no variables);
    * ``lgl``, ``lgr`` (global): one interval ``(0, T)`` with ``N`` collocation nodes
      (``n_nodes = N``; the registry's defaults 9 and 8 are the seed's 0110 values);
    * ``lgl_loc``, ``lgr_loc`` (and other local methods): two intervals split at ``T/2``
      (seed 3.1) with ``N/2`` nodes each, so ``N`` must be even: the seed's local counts
      (14, 12, 22, 28, 30) all are, and the registry's defaults 7 and 6 are half the
      seed's 0110 values.

    Parameters
    ----------
    method : str
        A registry name.
    config : SurveyConfig
        The horizon.
    n_nodes : int
        The seed's ``N^m``.
    control_period : float
        The MPC sampling period [s] (inputs at control nodes inside ``(0, Δt)`` are tied to
        the first one, seed eq. 3.9).
    """
    info = get_method(method)
    T = config.horizon
    if "n_nodes" not in info.parameters:
        if n_nodes < 2:
            raise InvalidScenarioError(
                f"{method} needs N >= 2 state nodes (N − 1 steps), but got N={n_nodes}."
            )
        return Discretization.uniform(
            method, horizon=T, n_intervals=n_nodes - 1, control_period=control_period
        )
    if info.is_global:
        return Discretization(
            method=method, borders=(0.0, T), n_nodes=n_nodes, control_period=control_period
        )
    if n_nodes % 2:
        raise InvalidScenarioError(
            f"{method} has two intervals with the same nodes in each, so its N counts both "
            f"and must be even, but got N={n_nodes}."
        )
    return Discretization(
        method=method,
        borders=(0.0, T / 2.0, T),
        n_nodes=n_nodes // 2,
        control_period=control_period,
    )


def _node_step(method: str) -> int:
    """How much the seed's N grows per refinement: 1, or 1 node in each of 2 intervals."""
    info = get_method(method)
    return 2 if "n_nodes" in info.parameters and not info.is_global else 1


def _min_nodes(method: str) -> int:
    info = get_method(method)
    if "n_nodes" not in info.parameters:
        return 2
    return info.min_nodes * _node_step(method)


@dataclass(frozen=True, kw_only=True)
class Alignment:
    """The aligned node count of one method in one configuration.

    Attributes
    ----------
    method, config : str
        Registry name and configuration code.
    n_nodes : int
        The seed's ``N^m`` (see :func:`discretization_for`).
    discretization : Discretization
        The grid it means.
    error : float
        Cumulated Q-weighted error to the reference, eq. 3.7, mean over the initial states
        (``inf`` if a solve failed).
    ms_error : float
        The MS error it is compared with (eq. 3.8), same mean.
    met : bool
        ``|e − e_MS| / e_MS <= tolerance``.
    """

    method: str
    config: str
    n_nodes: int
    discretization: Discretization
    error: float
    ms_error: float
    met: bool

    @property
    def relative_difference(self) -> float:
        """``(e − e_MS) / e_MS`` (signed: negative is more accurate than MS)."""
        return (self.error - self.ms_error) / self.ms_error


def _weighted_error(problem: OcpProblem, X: np.ndarray, X_ref: np.ndarray) -> float:
    """``Σ_i (x_i − x^ref_i)ᵀ Q (x_i − x^ref_i)`` over rows (eq. 3.7 summed)."""
    if problem.error is None:
        D = X - X_ref
    else:
        D = np.stack(
            [np.asarray(problem.error(x, r)).ravel() for x, r in zip(X, X_ref, strict=True)]
        )
    return float(np.einsum("ij,jk,ik->", D, problem.Q, D))


@dataclass(frozen=True)
class Reference:
    """The reference solutions of step 2.

    Attributes
    ----------
    times : ndarray, shape (n_ref,)
        The reference's nodes [s], ``0 .. T``.
    states : list of ndarray, shape (n_ref, nx)
        Its states there, one array per initial state.
    """

    times: np.ndarray
    states: list[np.ndarray]


def overconstrained(nlp: Any) -> tuple[int, int] | None:
    """``(equality rows, variables)`` of a transcription with more equality constraints
    than variables, else None.

    The smallest node counts of some methods give such NLPs (pendulum3, 0110: LGL-LOC with
    2 nodes per interval has 30 equality rows on 27 variables): no grid of them can meet
    its collocation equations, so IPOPT would only fail (and CasADi warn "NLP is
    overconstrained"); the alignment counts them as failed (``e = inf``) without solving.
    """
    lbg = np.asarray(nlp.lbg, dtype=float).ravel()
    ubg = np.asarray(nlp.ubg, dtype=float).ravel()
    n_eq = int(np.count_nonzero(lbg == ubg))
    n_x = int(nlp.n_x)
    return (n_eq, n_x) if n_eq > n_x else None


def _solve_all(
    problem: OcpProblem,
    disc: Discretization,
    x0s: np.ndarray,
    reference: Callable[[np.ndarray], np.ndarray] | np.ndarray,
) -> list[Solution | None]:
    """The open-loop OCP from every initial state, cold-started; ``None`` where it failed
    (every one for an :func:`overconstrained` NLP, which is not solved)."""
    nlp = transcribe(problem, disc)
    if overconstrained(nlp) is not None:
        return [None] * len(x0s)
    solver = make_solver(nlp, "ipopt", OPEN_LOOP_OPTIONS)
    out: list[Solution | None] = []
    for x0 in x0s:
        res = solver.solve(x0, reference)
        out.append(res.solution if res.success else None)
    return out


def method_error(
    problem: OcpProblem,
    disc: Discretization,
    x0s: np.ndarray,
    reference: Callable[[np.ndarray], np.ndarray] | np.ndarray,
    ref: Reference,
) -> float:
    """Mean over the initial states of the cumulated error (eq. 3.7) of the grid ``disc``
    to ``ref`` at ``ref.times``; ``inf`` if a solve fails (step 3)."""
    total = 0.0
    for sol, X_ref in zip(_solve_all(problem, disc, x0s, reference), ref.states, strict=True):
        if sol is None:
            return math.inf
        total += _weighted_error(problem, sol.state_at(ref.times), X_ref)
    return total / len(ref.states)


def reference_solution(
    problem: OcpProblem,
    config: SurveyConfig,
    x0s: np.ndarray,
    reference: Callable[[np.ndarray], np.ndarray] | np.ndarray,
) -> Reference:
    """The MS-RK4 solutions with ``10 (N^MS − 1)`` steps, at their nodes (step 2).

    The seed says ``N^ref = 10 N^MS`` shooting points; ten times the MS *steps* is taken
    instead so that every MS node is a reference node (91 points for 0110 instead of 100).
    On the test's linear system it is within 1e-7 (relative) of the exact solution under
    its own inputs (``tests/test_survey_alignment.py``).
    Raises :class:`~sim.errors.InvalidScenarioError` if a reference solve fails.
    """
    n_steps = REFERENCE_REFINEMENT * config.n_intervals
    disc = discretization_for("ms_rk4", config, n_steps + 1, config.horizon / n_steps)
    times = np.asarray(disc.borders, dtype=float)
    states = []
    for x0, sol in zip(x0s, _solve_all(problem, disc, x0s, reference), strict=True):
        if sol is None:
            raise InvalidScenarioError(
                f"The MS-RK4 reference ({n_steps} steps over {config.horizon} s) failed from "
                f"x0={np.asarray(x0).tolist()}; the alignment needs it to converge."
            )
        states.append(sol.state_at(times))
    return Reference(times=times, states=states)


def align(
    scenario: Scenario,
    config: SurveyConfig,
    methods: Sequence[str] = SURVEY_METHODS,
    *,
    n_initial: int = 5,
    seed: int = 0,
    tolerance: float = 0.10,
    max_nodes: int | None = None,
    progress: bool = False,
    mpc_constraint: bool = True,
) -> list[Alignment]:
    """Aligned node counts of ``methods`` in ``config`` (seed 3.2.1, table 3.3).

    Parameters
    ----------
    scenario : Scenario
        Its OCP (``scenario.problem``) and constant reference (the equilibrium the terminal
        region is centred on, ``scenario.reference(0)``).
    config : SurveyConfig
        Horizon and ``N^MS``.
    methods : sequence of str
        Registry names; ``ms_euler`` and ``ms_rk4`` get ``N^MS`` (not aligned).
    n_initial : int
        Initial states sampled in the terminal region (seed: 5).
    seed : int
        Their random seed.
    tolerance : float
        The 0.1 of eq. 3.8.
    max_nodes : int or None
        Largest ``N^m`` tried; default ``3 N^MS``.
    progress : bool
        One line per tried grid on stderr.
    mpc_constraint : bool
        Align the grids the closed loop runs: inputs at control nodes inside
        ``(0, Δt^MS)`` tied to the first one (seed eq. 3.9). ``False``: the seed's NLPs as
        they stand (see Notes).

    Returns
    -------
    list of Alignment
        One per method, in the order of ``methods``.

    Notes
    -----
    **Stopping rule.** From the minimum, the first ``N`` with ``e <= (1 + tol) e_MS``
    is kept; ``met`` is eq. 3.8, ``|e − e_MS| / e_MS <= tol``. The two agree whenever the
    error falls from above ``e_MS`` in steps smaller than the band; where one more node
    jumps from above ``(1 + tol) e_MS`` to below ``(1 − tol) e_MS`` (spectral convergence
    on a coarse grid), eq. 3.8 taken literally would be met by no ``N`` at all, since
    more nodes only lower ``e``. The first ``N`` at least as accurate as MS (within tol) is
    then reported with ``met=False`` and its signed relative difference, rather than
    refining to ``max_nodes`` in vain. The seed's own reasoning is one-sided ("less than
    or equal to 10 % of the cumulated shooting error"). It happens on pendulum3 (see the
    module docstring): at 0110, LGR from 4 to 5 nodes goes from e/e_MS = 1.29 to 0.83 and
    LGL-LOC from 12 to 14 from 1.23 to 0.85 (``mpc_constraint=False``: from 8 to 10, 1.91
    to 0.88, and at 0330 from 14 to 16, 1.27 to 0.88); eq. 3.8 taken literally is met by
    no N of these. The error need not fall monotonically: with eq. 3.9 LGL-LOC at 0330
    goes 1.27, 1.95, 1.58, 1.28, 1.03 for N = 14..22, when its first node comes below
    ``Δt^MS`` and its input is tied; the first N is kept, as the seed's procedure does.

    **Which OCP is aligned.** By default each method's grid carries the MPC constraint (eq.
    3.9) at the configuration's ``Δt^MS``, as in the closed loop that uses the counts: the
    alignment then measures the accuracy of the OCP the MPC solves. The seed introduces eq.
    3.9 after the alignment, which can be read either way; ``mpc_constraint=False`` gives
    every grid the reference's step ``Δt^MS / 10`` as control period, so no input is tied
    (except one closer than that to 0). On pendulum3 the two differ only for LGL-LOC: 14 and
    22 nodes with eq. 3.9 at 0110 and 0330 (the seed's 14 and 22), 10 and 16 without; every
    other count is the same. The reference (MS-RK4, ten times the steps) never ties: its
    inputs are the fine ones of the seed's reference, and a structured method cannot tie
    inputs inside a stage.

    Solves: IPOPT, tol 1e-10, up to 3000 iterations, cold-started (states at ``x0``,
    inputs 0); a failed solve makes that ``N``'s error ``inf`` (not met).
    """
    if not 0 < tolerance < 1:
        raise InvalidScenarioError(f"`0 < tolerance < 1` must hold, but got {tolerance=}.")
    if n_initial < 1:
        raise InvalidScenarioError(f"`n_initial >= 1` must hold, but got {n_initial=}.")
    for m in methods:
        get_method(m)
    problem = scenario.problem
    center = np.asarray(scenario.reference(np.zeros(1)), dtype=float)[0]
    x0s = sample_terminal_region(problem, n_initial, seed, center)
    reference = scenario.reference
    ref = reference_solution(problem, config, x0s, reference)
    period = (
        config.control_period
        if mpc_constraint
        else config.horizon / (REFERENCE_REFINEMENT * config.n_intervals)
    )
    cap = 3 * config.n_steps if max_nodes is None else max_nodes

    def say(text: str) -> None:
        if progress:
            print(f"[align {config.code}] {text}", file=sys.stderr, flush=True)

    def error_of(method: str, n: int) -> tuple[Discretization, float]:
        disc = discretization_for(method, config, n, period)
        return disc, method_error(problem, disc, x0s, reference, ref)

    ms_disc, e_ms = error_of("ms_euler", config.n_steps)
    if not (math.isfinite(e_ms) and e_ms > 0):
        raise InvalidScenarioError(
            f"The MS baseline's error to the reference is {e_ms}; the alignment needs a "
            "positive finite one (did an MS solve fail?)."
        )
    say(f"ms_euler N={config.n_steps}: e_MS={e_ms:.4e}")

    def row(method: str, n: int, disc: Discretization, e: float) -> Alignment:
        return Alignment(
            method=method,
            config=config.code,
            n_nodes=n,
            discretization=disc,
            error=e,
            ms_error=e_ms,
            met=bool(abs(e - e_ms) <= tolerance * e_ms),
        )

    rows: list[Alignment] = []
    for method in methods:
        if method == "ms_euler":
            rows.append(row(method, config.n_steps, ms_disc, e_ms))
            continue
        if method in BASELINES:
            disc, e = error_of(method, config.n_steps)
            say(f"{method} N={config.n_steps}: e={e:.4e} (baseline, not aligned)")
            rows.append(row(method, config.n_steps, disc, e))
            continue
        step = _node_step(method)
        n = _min_nodes(method)
        found: Alignment | None = None
        last: Alignment | None = None
        while n <= cap:
            disc, e = error_of(method, n)
            last = row(method, n, disc, e)
            sizes = (
                overconstrained(transcribe(problem, disc)) if progress and math.isinf(e) else None
            )
            if sizes is not None:
                say(f"{method} N={n}: {sizes[0]} equality rows on {sizes[1]} variables, skipped")
            else:
                say(f"{method} N={n}: e={e:.4e}, e/e_MS={e / e_ms:.3f}")
            if e <= (1.0 + tolerance) * e_ms:
                found = last
                break
            n += step
        if found is None:
            if last is None:
                raise InvalidScenarioError(
                    f"max_nodes={cap} is below {method}'s minimum node count {_min_nodes(method)}."
                )
            found = dataclasses.replace(last, met=False)
        rows.append(found)
    return rows


def _stopping_rule(a: Alignment, tolerance_met: bool) -> str:
    if a.method in BASELINES:
        return "N^MS by definition"
    if tolerance_met:
        return "first N meeting eq. 3.8"
    if a.error <= a.ms_error:
        return "first N with e <= (1+tol) e_MS, below the band"
    return "not met up to max_nodes"


def write_alignment(
    rows: Sequence[Alignment],
    out_dir: Path,
    *,
    seed_table: Mapping[str, Mapping[str, int]] = SEED_TABLE_3_3,
) -> list[Path]:
    """Write ``alignment.csv`` and ``alignment.md`` (seed table 3.3's layout) to ``out_dir``.

    The Markdown table has one row per configuration and one column per method, each cell
    ``N (seed N)`` where the seed has a value (``seed_table``), a ``†`` where eq. 3.8 was
    not met.

    Returns
    -------
    list of Path
        ``[alignment.csv, alignment.md]``.
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    csv_path = out_dir / "alignment.csv"
    with csv_path.open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(
            [
                "method",
                "config",
                "nodes_N",
                "intervals",
                "nodes_per_interval",
                "error_e",
                "ms_error_e_MS",
                "relative_difference",
                "met_eq_3_8",
                "rule",
                "seed_N",
            ]
        )
        for a in rows:
            d = a.discretization
            per = d.n_nodes if d.n_nodes is not None else ""
            seed_n = seed_table.get(a.config, {}).get(a.method, "")
            w.writerow(
                [
                    a.method,
                    a.config,
                    a.n_nodes,
                    d.n_intervals,
                    per,
                    f"{a.error:.6e}",
                    f"{a.ms_error:.6e}",
                    f"{a.relative_difference:.4f}",
                    a.met,
                    _stopping_rule(a, a.met),
                    seed_n,
                ]
            )
    methods = list(dict.fromkeys(a.method for a in rows))
    configs = list(dict.fromkeys(a.config for a in rows))
    cell = {(a.config, a.method): a for a in rows}
    lines = [
        "# Open-loop alignment: node counts N per method (seed table 3.3)",
        "",
        "Each cell: the node count N found here, the seed's (pendulum3) in parentheses. "
        "N counts state nodes for MS/MS-RK4/TC/HS (N − 1 steps), collocation nodes for "
        "LGL/LGR, and the nodes of both intervals for the local methods. MS and MS-RK4 use "
        "N^MS by definition; every other method the first N whose cumulated Q-weighted "
        "error to the MS-RK4 reference (eq. 3.7, mean over the initial states) is within "
        "10 % of MS's (eq. 3.8). † marks a count that does not meet eq. 3.8 (see "
        "alignment.csv).",
        "",
        "| config | " + " | ".join(f"N^{SEED_NAMES.get(m, m)}" for m in methods) + " |",
        "|---|" + "---:|" * len(methods),
    ]
    for c in configs:
        cells = []
        for m in methods:
            hit = cell.get((c, m))
            if hit is None:
                cells.append("")
                continue
            text = f"{hit.n_nodes}{'' if hit.met or hit.method in BASELINES else ' †'}"
            seed_value = seed_table.get(c, {}).get(m)
            if seed_value is not None:
                text += f" (seed {seed_value})"
            cells.append(text)
        lines.append(f"| {c} | " + " | ".join(cells) + " |")
    md_path = out_dir / "alignment.md"
    md_path.write_text("\n".join(lines) + "\n")
    return [csv_path, md_path]
