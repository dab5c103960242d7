"""The transcribed NLP: symbols, bounds, layout and the declared stage structure.

An :class:`Nlp` is what every transcription returns and every solver adapter consumes. It
is immutable; solving never changes it. Its parameter vector is

``p = [x0 (nx), h (N_int), x_ref at every reference node (n_ref × nx),
stage parameters at every reference node (n_ref × n_stage_params)]``

so that one built NLP serves every grid with the same structure (only ``h`` changes).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from functools import cached_property
from typing import Any, Literal, get_args

import casadi as ca
import numpy as np

from ocptune.mpc.collocation import interpolation_matrix
from ocptune.mpc.errors import GridStructureError, InvalidDiscretizationError, InvalidInputError
from ocptune.mpc.problem import Discretization, OcpProblem

__all__ = ["ROW_KINDS", "Nlp", "RowKind", "Segment", "StageStructure"]

#: what a constraint row is: the initial state ``x(0) = x0``, a step of the dynamics
#: (FATROP's ``x_{k+1} = Θ(x_k, w_k)``: a shooting step, LGR-LOC*'s continuity), a
#: collocation defect, a path constraint, or the terminal region
RowKind = Literal["initial", "dynamics", "collocation", "path", "terminal"]
ROW_KINDS: tuple[RowKind, ...] = get_args(RowKind)


@dataclass(frozen=True)
class StageStructure:
    """Stage dimensions in FATROP's form ``x_{k+1} = Θ(x_k, u_k)``, k = 0..N−1.

    ``nx[k]``, ``nu[k]`` and ``ng[k]`` (path rows, bounds excluded) for k = 0..N, as
    ``solver.stats()`` of CasADi's FATROP interface reports them.
    """

    N: int
    nx: tuple[int, ...]
    nu: tuple[int, ...]
    ng: tuple[int, ...]

    def as_dict(self) -> dict[str, Any]:
        return {"N": self.N, "nx": list(self.nx), "nu": list(self.nu), "ng": list(self.ng)}


@dataclass(frozen=True)
class Segment:
    """How the continuous state is recovered on one interval.

    ``kind`` is ``"linear"`` (shooting), ``"lagrange"`` (polynomial through ``points`` at
    ``tau``), ``"trapezoidal"`` (quadratic of seed eq. 2.25) or ``"hermite"`` (cubic of
    seed eq. 2.35). ``points`` index :attr:`Nlp.point_var`.
    """

    interval: int
    kind: str
    points: tuple[int, ...]
    tau: tuple[float, ...]


@dataclass(frozen=True, kw_only=True)
class Nlp:
    """A transcribed optimal-control problem, ready for a solver adapter.

    Attributes
    ----------
    x, p : casadi.SX
        Decision variables (n_x,) and parameters (n_p,).
    f, g : casadi.SX
        Objective (scalar) and constraints (n_g,).
    lbx, ubx, lbg, ubg : ndarray
        Bounds. ``lbg == ubg`` exactly on the rows flagged in ``equality``.
    row_kind : tuple of str, length n_g
        The :data:`RowKind` of every constraint row.
    structure : StageStructure or None
        The stage structure the transcription has (``None``: no FATROP structure).
    point_interval, point_tau : ndarray, shape (n_points,)
        Every state point of the transcription: interval index and local τ ∈ [−1, 1].
    point_var : ndarray, shape (n_points,)
        Offset of the point's state in ``x`` (−1 for points that are expressions, e.g.
        Hermite-Simpson midpoints and the interior and end states of condensed LGR-LOC*;
        :meth:`shift_matrix` interpolates linearly between the variable-backed states where
        a segment has such points).
    ref_points : ndarray, shape (n_ref,)
        Points at which a reference (and stage parameters) is supplied.
    control_interval, control_tau : ndarray, shape (n_ctrl,)
        Every control node; ``control_var`` its offset in ``x``; ``control_hold`` says
        whether the input is held (piecewise constant) or linearly interpolated.
    segments : tuple of Segment
        Continuous-state reconstruction per interval.
    tied : tuple of bool
        Per control node, whether it is tied to the first input (seed eq. 3.9).
    """

    method: str
    problem: OcpProblem
    discretization: Discretization
    x: ca.SX
    p: ca.SX
    f: ca.SX
    g: ca.SX
    lbx: np.ndarray
    ubx: np.ndarray
    lbg: np.ndarray
    ubg: np.ndarray
    equality: tuple[bool, ...]
    row_kind: tuple[RowKind, ...]
    structure: StageStructure | None
    point_interval: np.ndarray
    point_tau: np.ndarray
    point_var: np.ndarray
    ref_points: np.ndarray
    control_interval: np.ndarray
    control_tau: np.ndarray
    control_var: np.ndarray
    control_hold: bool
    segments: tuple[Segment, ...]
    tied: tuple[bool, ...]
    slack_var: int | None
    terminal_point: int
    eval_points: ca.Function  # (x, p) -> (X (nx, n_points), U (nu, n_points), F (nx, n_points))

    # ---- sizes -------------------------------------------------------------------------
    @cached_property
    def _dims(self) -> tuple[int, int, int]:
        """``(nx, nu, offset of the first input in x)``, read once: ``problem.nx`` and
        ``problem.nu`` ask the CasADi dynamics each time (0.9 µs a call), and a closed-loop
        step needs them three to four times (parameters, the applied input)."""
        return self.problem.nx, self.problem.nu, int(self.control_var[0])

    @property
    def n_x(self) -> int:
        return int(self.x.numel())

    @property
    def n_p(self) -> int:
        return int(self.p.numel())

    @property
    def n_g(self) -> int:
        return int(self.g.numel())

    @property
    def n_intervals(self) -> int:
        return self.discretization.n_intervals

    @property
    def n_ref(self) -> int:
        return int(self.ref_points.size)

    # ---- grid --------------------------------------------------------------------------
    def times(self, interval: np.ndarray, tau: np.ndarray, borders: Any = None) -> np.ndarray:
        b = np.asarray(self.discretization.borders if borders is None else borders, float)
        interval = np.asarray(interval, dtype=int)
        return b[interval] + (np.asarray(tau) + 1.0) / 2.0 * (b[interval + 1] - b[interval])

    def point_times(self, borders: Any = None) -> np.ndarray:
        """Times [s] of every state point for ``borders`` (default: the built grid)."""
        return self.times(self.point_interval, self.point_tau, borders)

    def reference_times(self, borders: Any = None) -> np.ndarray:
        """Times [s] at which :meth:`parameters` needs the reference, shape (n_ref,)."""
        return self.point_times(borders)[self.ref_points]

    def control_times(self, borders: Any = None) -> np.ndarray:
        return self.times(self.control_interval, self.control_tau, borders)

    def check_borders(self, borders: Any) -> np.ndarray:
        """Validate new interval borders against the built structure; return them as array.

        The number of intervals must match, and the MPC constraint pattern (which control
        nodes lie inside the first control period) must not change.
        """
        b = np.asarray(borders, dtype=float).ravel()
        ref = self.discretization
        if b.size != len(ref.borders):
            raise GridStructureError(
                f"This NLP was built for {ref.n_intervals} intervals, but got borders with "
                f"{b.size - 1} intervals. Transcribe a new NLP for another interval count."
            )
        Discretization(method=ref.method, borders=tuple(b), control_period=ref.control_period)
        tied = _tie_pattern(self.control_times(b), ref.control_period)
        if tuple(tied) != self.tied:
            raise GridStructureError(
                "These borders move control nodes across the first control period "
                f"({ref.control_period} s), which changes the NLP structure (seed eq. 3.9). "
                "Transcribe a new NLP for this grid."
            )
        if self.structure is not None and b[1] < ref.control_period - 1e-12:
            raise InvalidDiscretizationError(
                f"The first interval ({b[1]} s) is shorter than the control period "
                f"({ref.control_period} s); {self.method} needs t_1 >= Δt."
            )
        return b

    # ---- parameters ----------------------------------------------------------------------
    def parameters(
        self,
        x0: Any,
        reference: Any,
        *,
        borders: Any = None,
        stage_params: Any = None,
        t0: float = 0.0,
        _checked_times: np.ndarray | None = None,
    ) -> np.ndarray:
        """Assemble the parameter vector.

        Parameters
        ----------
        x0 : array_like, shape (nx,)
            Measured initial state.
        reference : array_like or callable
            ``(nx,)`` constant, ``(n_ref, nx)`` per reference node, or a callable mapping
            absolute times ``(n_ref,)`` to ``(n_ref, nx)``.
        borders : array_like, optional
            Interval borders for this solve (same structure); default the built grid.
        stage_params : array_like or callable, optional
            As ``reference`` with ``n_stage_params`` columns.
        t0 : float
            Absolute time of the start of the horizon (passed to callables).
        """
        if _checked_times is not None:  # the caller validated `borders` already
            b, times = np.asarray(borders, dtype=float), t0 + _checked_times
        else:
            b = (
                np.asarray(self.discretization.borders)
                if borders is None
                else self.check_borders(borders)
            )
            times = t0 + self.reference_times(b)
        out = np.empty(self.n_p)
        self._fill_parameters(out, x0, reference, stage_params, times, np.diff(b))
        return out

    def _fill_parameters(
        self,
        out: np.ndarray,
        x0: Any,
        reference: Any,
        stage_params: Any,
        times: np.ndarray,
        steps: np.ndarray,
    ) -> None:
        """Write the parameter vector into ``out`` (n_p,): :meth:`parameters` without
        allocating it, for a solver that keeps ``out`` bound to its CasADi call.

        ``times`` are the absolute reference times (n_ref,) and ``steps`` the interval
        lengths of validated borders. Each block is copied into its slice of ``out``: the
        same bits as concatenating the blocks. Measured on the OOS baseline and MS* (2000 calls
        of each interleaved, median, CPython 3.11): building the blocks, ``np.concatenate``
        and copying into the buffer 12.0 µs, this 10.4 µs, of which ``oos_hybrid``'s
        reference and stage-parameter callables take 7.9 µs.
        """
        nx, npar = self._dims[0], self.problem.n_stage_params
        o = nx + steps.size
        out[:nx] = np.asarray(x0, dtype=float).reshape(nx)
        out[nx:o] = steps
        o = _per_node_into(reference, times, nx, "reference", out, o)
        if npar:
            if stage_params is None:
                raise InvalidInputError(
                    f"This problem has n_stage_params={npar}; pass `stage_params`."
                )
            _per_node_into(stage_params, times, npar, "stage_params", out, o)

    # ---- solution evaluation ---------------------------------------------------------------
    def shift_matrix(self, shift: float, borders: Any = None) -> np.ndarray:
        """Linear map ``x_guess = S @ x_prev`` moving a solution ``shift`` seconds ahead.

        States are interpolated on the previous solution's segments at ``t + shift`` (held
        beyond the horizon), inputs likewise on the control nodes; slacks are kept.
        """
        b = np.asarray(self.discretization.borders if borders is None else borders, float)
        n = self.n_x
        S = np.zeros((n, n))
        nx, nu = self.problem.nx, self.problem.nu
        T = b[-1]
        pts_t = self.point_times(b)
        # state rows (a variable may back several points: fill its row once)
        filled: set[int] = set()
        for j, var in enumerate(self.point_var):
            if var < 0 or var in filled:
                continue
            filled.add(int(var))
            t = min(pts_t[j] + shift, T)
            seg = self._segment_at(t, b)
            tau = 2.0 * (t - b[seg.interval]) / (b[seg.interval + 1] - b[seg.interval]) - 1.0
            seg_vars = self.point_var[list(seg.points)]
            if np.any(seg_vars < 0):  # states that are expressions (condensed LGR-LOC*)
                cols, w = _between_variables(self.point_var, pts_t, t)
            elif seg.kind == "lagrange":
                cols = seg_vars
                w = interpolation_matrix(np.asarray(seg.tau), np.array([tau]))[0]
            else:  # linear guess also for trapezoidal/hermite segments
                cols = seg_vars
                w = _pad(np.array([(1.0 - tau) / 2.0, (1.0 + tau) / 2.0]), len(seg.points))
            for wk, col in zip(w, cols, strict=True):
                S[var : var + nx, col : col + nx] += wk * np.eye(nx)
        # control rows
        ct = self.control_times(b)
        seen: set[int] = set()
        for i, var in enumerate(self.control_var):
            if var in seen:
                continue
            seen.add(int(var))
            t = min(ct[i] + shift, T)
            w = _control_weights(ct, t, self.control_hold)
            for k, wk in enumerate(w):
                if wk != 0.0:
                    cv = self.control_var[k]
                    S[var : var + nu, cv : cv + nu] += wk * np.eye(nu)
        if self.slack_var is not None:
            S[self.slack_var, self.slack_var] = 1.0
        return S

    def _segment_at(self, t: float, b: np.ndarray) -> Segment:
        l = int(np.clip(np.searchsorted(b, t, side="right") - 1, 0, self.n_intervals - 1))
        cands = [s for s in self.segments if s.interval == l]
        if len(cands) == 1:
            return cands[0]
        # several segments per interval cannot happen with the builders of this package
        raise RuntimeError(f"ambiguous segments for interval {l}")  # pragma: no cover


def _between_variables(
    point_var: np.ndarray, times: np.ndarray, t: float
) -> tuple[np.ndarray, np.ndarray]:
    """Offsets and weights of the linear interpolation at ``t`` between the two points
    whose states are decision variables around it (held outside their span)."""
    keep = point_var >= 0
    order = np.argsort(times[keep], kind="stable")
    tv, var = times[keep][order], point_var[keep][order]
    k = int(np.clip(np.searchsorted(tv, t, side="right") - 1, 0, tv.size - 1))
    if k == tv.size - 1 or tv[k + 1] <= tv[k]:
        return var[k : k + 1], np.ones(1)
    s = float(np.clip((t - tv[k]) / (tv[k + 1] - tv[k]), 0.0, 1.0))
    return var[k : k + 2], np.array([1.0 - s, s])


def _pad(w: np.ndarray, n: int) -> np.ndarray:
    if n == 2:
        return w
    out = np.zeros(n)
    out[0], out[-1] = w
    return out


def _control_weights(times: np.ndarray, t: float, hold: bool) -> np.ndarray:
    w = np.zeros(times.size)
    if hold or times.size == 1:
        k = int(np.clip(np.searchsorted(times, t + 1e-12, side="right") - 1, 0, times.size - 1))
        w[k] = 1.0
        return w
    if t >= times[-1]:
        w[-1] = 1.0
        return w
    k = int(np.clip(np.searchsorted(times, t, side="right") - 1, 0, times.size - 2))
    s = (t - times[k]) / (times[k + 1] - times[k])
    w[k], w[k + 1] = 1.0 - s, s
    return w


def _tie_pattern(control_times: np.ndarray, control_period: float) -> list[bool]:
    eps = 1e-9 * max(1.0, control_period)
    return [i > 0 and t < control_period - eps for i, t in enumerate(control_times)]


def _per_node_into(
    value: Any, times: np.ndarray, width: int, name: str, out: np.ndarray, start: int
) -> int:
    """Write ``value`` per reference node into ``out[start:]`` row by row; return the end."""
    arr = np.asarray(value(times) if callable(value) else value, dtype=float)
    end = start + times.size * width
    if arr.shape == (times.size, width):
        out[start:end] = arr.ravel()
    elif arr.shape == (width,):  # one row for every node
        out[start:end].reshape(times.size, width)[...] = arr
    else:
        raise InvalidInputError(
            f"`{name}` must have shape ({width},) or ({times.size}, {width}) — one row per "
            f"reference node — but got {arr.shape}."
        )
    return end


EvalFn = Callable[[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray, np.ndarray]]
