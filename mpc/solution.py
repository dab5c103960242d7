"""Solve results: status as data, and the continuous predicted trajectory."""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property
from typing import Any, TypeVar

import numpy as np

from ocptune.mpc.collocation import interpolation_matrix
from ocptune.mpc.errors import SolveFailedError
from ocptune.mpc.nlp import Nlp, StageStructure

__all__ = ["Solution", "SolveResult"]

_T = TypeVar("_T")


def _of(cls: type[_T], fields: dict[str, Any]) -> _T:
    """An instance of the frozen dataclass ``cls`` from *every* field, without ``__init__``.

    A frozen dataclass sets each field through ``object.__setattr__`` in its ``__init__``:
    3.7 µs for :class:`SolveResult`'s 18 fields and 1.5 µs for :class:`Solution`
    (CPython 3.11, 100 000 calls), against 0.5 µs for filling ``__dict__`` at once, which
    gives the same object (neither class has ``__post_init__``; equality, ``repr`` and
    ``dataclasses.replace`` see the same fields). Given fewer fields than the class has
    (one added later with a default), it falls back to ``cls(**fields)``.
    """
    if len(fields) != len(cls.__dataclass_fields__):  # type: ignore[attr-defined]
        return cls(**fields)
    obj = object.__new__(cls)
    obj.__dict__.update(fields)
    return obj


@dataclass(frozen=True, kw_only=True)
class Solution:
    """The primal solution of one solve, with the continuous predicted trajectory.

    Everything but the first input is computed on first access (an MPC step needs only
    ``u0``; closed-loop bookkeeping must not pay for trajectories it does not read).

    Attributes
    ----------
    borders : ndarray, shape (N_int + 1,)
        Interval borders of this solve [s], relative to the horizon start.
    point_times : ndarray, shape (n_points,)
        Times of every state point [s].
    states : ndarray, shape (n_points, nx)
        State at every point.
    controls : ndarray, shape (n_points, nu)
        Input active at every point (zeros where a point has none, e.g. the final one).
    derivatives : ndarray, shape (n_points, nx)
        ``f(x, u)`` at every point.
    control_times, control_values : ndarray, shapes (n_ctrl,), (n_ctrl, nu)
        The input parametrisation.
    """

    nlp: Nlp = field(repr=False)
    x: np.ndarray = field(repr=False)
    p: np.ndarray = field(repr=False)
    borders: np.ndarray

    @classmethod
    def _of(cls, **fields: Any) -> Solution:
        """The solver's constructor: every field given, no ``__init__`` (see :func:`_of`)."""
        return _of(cls, fields)

    @cached_property
    def _evaluated(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        X, U, F = self.nlp.eval_points(self.x, self.p)
        return np.asarray(X).T, np.asarray(U).T, np.asarray(F).T

    @property
    def states(self) -> np.ndarray:
        return self._evaluated[0]

    @property
    def controls(self) -> np.ndarray:
        return self._evaluated[1]

    @property
    def derivatives(self) -> np.ndarray:
        return self._evaluated[2]

    @cached_property
    def point_times(self) -> np.ndarray:
        return self.nlp.point_times(self.borders)

    @cached_property
    def control_times(self) -> np.ndarray:
        return self.nlp.control_times(self.borders)

    @cached_property
    def control_values(self) -> np.ndarray:
        nu = self.nlp.problem.nu
        return np.stack([self.x[v : v + nu] for v in self.nlp.control_var])

    @property
    def u0(self) -> np.ndarray:
        """First input, the one an MPC applies, shape (nu,)."""
        _, nu, v = self.nlp._dims
        return self.x[v : v + nu].copy()

    @property
    def final_state(self) -> np.ndarray:
        return self.states[self.nlp.terminal_point].copy()

    def state_at(self, t: Any) -> np.ndarray:
        """Continuous predicted state at times ``t`` [s] (shape (n,) -> (n, nx)).

        Linear between shooting nodes, the Lagrange polynomial inside collocation intervals
        (condensed LGR-LOC*: through the interior and end states its interval solve gives at
        ``x``, which :attr:`states` holds like any other point's), the quadratic (eq. 2.25)
        / cubic (eq. 2.35) for trapezoidal / Hermite-Simpson.
        """
        t = np.atleast_1d(np.asarray(t, dtype=float))
        b = self.borders
        out = np.empty((t.size, self.states.shape[1]))
        seg_of = {s.interval: s for s in self.nlp.segments}
        idx = np.clip(np.searchsorted(b, t, side="right") - 1, 0, b.size - 2)
        for l in np.unique(idx):
            seg = seg_of[int(l)]
            mask = idx == l
            h = b[l + 1] - b[l]
            tau = 2.0 * (t[mask] - b[l]) / h - 1.0
            X = self.states[list(seg.points)]
            if seg.kind == "lagrange":
                out[mask] = interpolation_matrix(np.asarray(seg.tau), tau) @ X
                continue
            s = (tau + 1.0) / 2.0 * h  # time since the interval start
            x0, x1 = X[0], X[-1]
            f0, f1 = self.derivatives[seg.points[0]], self.derivatives[seg.points[-1]]
            if seg.kind == "linear":
                out[mask] = x0 + np.outer(s / h, x1 - x0)
            elif seg.kind == "trapezoidal":
                out[mask] = x0 + np.outer(s, f0) + np.outer(s**2 / (2 * h), f1 - f0)
            else:  # cubic Hermite through (x0, f0), (x1, f1): seed eq. 2.35
                r = s / h
                h00 = 2 * r**3 - 3 * r**2 + 1
                h10 = r**3 - 2 * r**2 + r
                h01 = -2 * r**3 + 3 * r**2
                h11 = r**3 - r**2
                out[mask] = (
                    np.outer(h00, x0)
                    + np.outer(h10 * h, f0)
                    + np.outer(h01, x1)
                    + np.outer(h11 * h, f1)
                )
        return out

    def control_at(self, t: Any) -> np.ndarray:
        """Input at times ``t`` [s], held or linear as the method parametrises it."""
        t = np.atleast_1d(np.asarray(t, dtype=float))
        ct, cv = self.control_times, self.control_values
        if self.nlp.control_hold:
            k = np.clip(np.searchsorted(ct, t + 1e-12, side="right") - 1, 0, ct.size - 1)
            return cv[k]
        return np.stack([np.interp(t, ct, cv[:, j]) for j in range(cv.shape[1])], axis=1)


@dataclass(frozen=True, kw_only=True)
class SolveResult:
    """Outcome of one solve. Non-convergence is a result, not an exception.

    Attributes
    ----------
    success : bool
        The solver reports convergence.
    status : str
        The solver's return status.
    message : str
        A sentence for logs and users.
    iterations : int
        Solver iterations, at most ``max_iter`` (FATROP's count of ``max_iter + 1`` at its
        cap is reported as ``max_iter``; ``iteration_limit`` says the cap was reached).
    iteration_limit : bool
        The solver stopped at the iteration limit (not converged; the iterate may still be
        usable, see ``max_constraint_violation``).
    wall_time, cpu_time : float
        Wall-clock and process CPU time of the whole :meth:`~mpc.Solver.solve` call [s]:
        parameter assembly, warm start, conversions, the solver, result extraction.
    solver_time : float
        Wall-clock time of the bare CasADi solver call [s].
    objective : float
        Objective value at the returned point.
    max_constraint_violation : float
        Largest violation of constraints and bounds at the returned point.
    x, p : ndarray
        Primal values and the parameter vector of this solve.
    lam_g, lam_x : ndarray
        Multipliers (converted on access).
    structure : StageStructure or None
        FATROP's detected structure (``None`` for other solvers or unstructured runs).
    structured : bool
        Whether the solver exploited a stage structure.
    solution : Solution
        The trajectory at ``x``.
    """

    success: bool
    status: str
    message: str
    iterations: int
    iteration_limit: bool
    wall_time: float
    cpu_time: float
    solver_time: float
    objective: float
    x: np.ndarray = field(repr=False)
    p: np.ndarray = field(repr=False)
    g: np.ndarray = field(repr=False, default_factory=lambda: np.zeros(0))
    raw_lam_g: Any = field(repr=False, default=None)
    raw_lam_x: Any = field(repr=False, default=None)
    structure: StageStructure | None
    structured: bool
    solver: str
    solution: Solution = field(repr=False)

    @classmethod
    def _of(cls, **fields: Any) -> SolveResult:
        """The solver's constructor: every field given, no ``__init__`` (see :func:`_of`)."""
        return _of(cls, fields)

    @property
    def u0(self) -> np.ndarray:
        return self.solution.u0

    @cached_property
    def max_constraint_violation(self) -> float:
        """Largest violation of constraints and bounds at ``x`` (computed on first access:
        the closed loop reads it only for solves that did not converge)."""
        nlp = self.solution.nlp
        x, g = self.x, self.g
        viol = max(float(np.max(nlp.lbx - x)), float(np.max(x - nlp.ubx)), 0.0)
        if g.size:
            viol = max(viol, float(np.max(nlp.lbg - g)), float(np.max(g - nlp.ubg)))
        return viol

    @property
    def lam_g(self) -> np.ndarray:
        """Constraint multipliers, shape (n_g,)."""
        return np.asarray(self.raw_lam_g, dtype=float).ravel()

    @property
    def lam_x(self) -> np.ndarray:
        """Bound multipliers, shape (n_x,)."""
        return np.asarray(self.raw_lam_x, dtype=float).ravel()

    def raise_for_status(self) -> SolveResult:
        """Return ``self`` if successful, else raise :class:`~mpc.errors.SolveFailedError`."""
        if not self.success:
            raise SolveFailedError(f"{self.solver} failed: {self.status}. {self.message}")
        return self

    def summary(self) -> dict[str, Any]:
        """JSON-ready summary."""
        return {
            "success": self.success,
            "status": self.status,
            "message": self.message,
            "objective": self.objective,
            "iterations": self.iterations,
            "solve_time_s": self.wall_time,
            "cpu_time_s": self.cpu_time,
            "solver_time_s": self.solver_time,
            "max_constraint_violation": self.max_constraint_violation,
            "u0": self.u0.tolist(),
            "structured": self.structured,
            "structure": None if self.structure is None else self.structure.as_dict(),
        }
