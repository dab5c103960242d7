"""The builder every transcription family shares: records added through one method each.

A family (:mod:`.shooting`, :mod:`.newton_cotes`, :mod:`.pseudospectral`) creates a
:class:`Builder`, adds to it

* decision variables (:meth:`Builder.var`, :meth:`Builder.state_var`), each a
  :class:`Variable` of a FATROP stage and role;
* control nodes (:meth:`Builder.control`, :meth:`Builder.repeat_control`), each a
  :class:`ControlNode`;
* state points (:meth:`Builder.point`), each a :class:`StatePoint`: where the method has
  a state (and the input active there), with a reference if the cost is evaluated there;
* constraint blocks (:meth:`Builder.row`, :meth:`Builder.eq`), each a
  :class:`ConstraintBlock` of rows of one :data:`~mpc.nlp.RowKind`;
* cost terms (:meth:`Builder.add_cost`), reconstruction segments (:meth:`Builder.segment`)
  and its prediction inside each interval (:meth:`Builder.interpolant`);

and calls :meth:`Builder.finish`, which adds the path constraints and assembles the
:class:`~mpc.nlp.Nlp`. Nothing outside this module touches the builder's lists.
"""

from __future__ import annotations

import contextlib
import contextvars
import dataclasses
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Any, NamedTuple

import casadi as ca
import numpy as np

from ocptune.mpc.collocation import interpolation_matrix
from ocptune.mpc.errors import InvalidDiscretizationError
from ocptune.mpc.nlp import Nlp, RowKind, Segment, StageStructure, _tie_pattern
from ocptune.mpc.problem import Discretization, OcpProblem

__all__ = [
    "Builder",
    "ConstraintBlock",
    "ControlNode",
    "StatePoint",
    "Variable",
    "dynamics_as_calls",
    "held",
    "lagrange",
    "piecewise_linear",
]

#: whether ``Builder.f`` inlines the dynamics (see :func:`dynamics_as_calls`)
_INLINE: contextvars.ContextVar[bool] = contextvars.ContextVar("ocptune_inline", default=True)


@contextlib.contextmanager
def dynamics_as_calls() -> Iterator[None]:
    """Transcriptions built inside this block evaluate the dynamics as calls of one CasADi
    function (``never_inline``) instead of inlining its expression at every node.

    The NLP is the same (same variables, rows and values); its expression graph holds one
    call per node, so generated code holds the dynamics and their derivatives once instead
    of once per node: pendulum3's MS-RK4 NLP on 29 steps is 116 MB of C inlined and a few
    hundred kB so (``mpc.solvers``, ``jit="auto"``, uses it where the inlined code is too
    large to compile). Uncompiled, calls are slower than inlined expressions.
    """
    token = _INLINE.set(False)
    try:
        yield
    finally:
        _INLINE.reset(token)


@dataclass(frozen=True)
class Variable:
    """A block of decision variables: its symbol, offset in ``x``, FATROP stage and role.

    ``role`` is ``"x"`` for a FATROP stage state and ``"u"`` for everything else of the
    stage (inputs, LGR-LOC*'s interior and end states, the terminal slack).
    """

    sym: ca.SX
    offset: int
    stage: int
    role: str
    lb: np.ndarray
    ub: np.ndarray

    @property
    def size(self) -> int:
        return int(self.lb.size)


@dataclass(frozen=True)
class ControlNode:
    """An input node: where it lies, its variable (offset, symbol), tied to ``u_0`` or not."""

    interval: int
    tau: float
    var: int
    sym: ca.SX
    tied: bool


@dataclass(frozen=True)
class StatePoint:
    """A point of the transcription with a state and the input active there.

    ``var`` is the state's offset in ``x`` (−1 if the state is an expression of other
    variables). ``eligible`` points may carry node-wise path constraints; ``reference`` and
    ``params`` are the point's reference and stage-parameter symbols (``None`` for a point
    where the cost is not evaluated).
    """

    interval: int
    tau: float
    state: ca.SX
    control: ca.SX
    var: int
    stage: int
    eligible: bool
    reference: ca.SX | None
    params: ca.SX | None


class ConstraintBlock(NamedTuple):
    """Constraint rows as a builder added them (sorted by stage, order, seq in the NLP)."""

    stage: int
    order: int  # 0 for FATROP's dynamics rows, which lead their stage; 1 for the others
    seq: int
    expr: ca.SX
    lb: np.ndarray
    ub: np.ndarray
    equality: bool
    kind: RowKind


@dataclass(frozen=True)
class _Interpolant:
    """State and input inside one interval as functions of τ ∈ [−1, 1] (CasADi SX)."""

    stage: int
    state: Callable[[float], ca.SX]
    control: Callable[[float], ca.SX]


class Builder:
    """Accumulates variables, control nodes, points, constraints and cost of one NLP.

    Parameters
    ----------
    problem, disc : OcpProblem, Discretization
        What is transcribed, on which grid.
    structured : bool
        Whether the method keeps FATROP's stage structure (then :meth:`finish` declares
        it, and a control node inside ``(0, Δt)`` is refused instead of tied).
    control_hold : bool
        Whether the inputs are held between control nodes (else linearly interpolated).
    """

    def __init__(
        self,
        problem: OcpProblem,
        disc: Discretization,
        *,
        structured: bool,
        control_hold: bool = True,
    ) -> None:
        self.problem = problem
        self.disc = disc
        self.structured = structured
        self.control_hold = control_hold
        self._f_call: ca.Function | None = None
        if not _INLINE.get():
            d = problem.dynamics
            xs, us = ca.SX.sym("x", d.size1_in(0)), ca.SX.sym("u", d.size1_in(1))
            self._f_call = ca.Function(
                "ocptune_dynamics", [xs, us], [d(xs, us)], {"never_inline": True}
            )
        self.nx, self.nu = problem.nx, problem.nu
        self.x0 = ca.SX.sym("x0", problem.nx)
        self.h = ca.SX.sym("h", disc.n_intervals)
        self._variables: list[Variable] = []
        self._offset = 0
        self._controls: list[ControlNode] = []
        self._points: list[StatePoint] = []
        self._blocks: list[ConstraintBlock] = []
        self._segments: list[Segment] = []
        self._cost: ca.SX = ca.SX(0)
        self._slack_var: int | None = None
        self._terminal_point: int | None = None
        # per interval: the method's own prediction inside it, from its variables only
        self._interpolants: dict[int, _Interpolant] = {}

    # -- variables --------------------------------------------------------------------------
    def var(self, name: str, size: int, stage: int, role: str, lb: Any, ub: Any) -> Variable:
        """A new block of ``size`` decision variables ``lb <= name <= ub`` of ``stage``."""
        v = Variable(
            sym=ca.SX.sym(name, size),
            offset=self._offset,
            stage=stage,
            role=role,
            lb=np.broadcast_to(np.asarray(lb, float), (size,)).copy(),
            ub=np.broadcast_to(np.asarray(ub, float), (size,)).copy(),
        )
        self._variables.append(v)
        self._offset += size
        return v

    def state_var(self, name: str, stage: int, role: str, bounded: bool = True) -> Variable:
        """A state (``nx``) variable, within the problem's state bounds if ``bounded``."""
        p = self.problem
        lo, hi = (p.x_min, p.x_max) if bounded else (-np.inf, np.inf)
        return self.var(name, self.nx, stage, role, lo, hi)

    # -- control nodes ----------------------------------------------------------------------
    def control(self, interval: int, tau: float, stage: int) -> ca.SX:
        """A control node; tied to the first input when it lies inside (0, Δt)."""
        t = self._nominal_time(interval, tau)
        index = len(self._controls)
        tie = index > 0 and _tie_pattern(np.array([0.0, t]), self.disc.control_period)[1]
        if tie:
            if self.structured:
                raise InvalidDiscretizationError(
                    f"The first interval ({self.disc.borders[1]} s) is shorter than the control "
                    f"period ({self.disc.control_period} s). {self.disc.method} keeps FATROP's "
                    "stage structure only if t_1 >= Δt (seed 3.4); lengthen the first interval "
                    "or choose a method without stage structure."
                )
            first = self._controls[0]
            self._controls.append(ControlNode(interval, tau, first.var, first.sym, True))
            return first.sym
        v = self.var(f"u{index}", self.nu, stage, "u", self.problem.u_min, self.problem.u_max)
        self._controls.append(ControlNode(interval, tau, v.offset, v.sym, False))
        return v.sym

    def repeat_control(self, interval: int, tau: float) -> ca.SX:
        """A control node at ``(interval, tau)`` that reuses the previous node's variable."""
        last = self._controls[-1]
        self._controls.append(ControlNode(interval, tau, last.var, last.sym, False))
        return last.sym

    def _nominal_time(self, interval: int, tau: float) -> float:
        b = self.disc.borders
        return b[interval] + (tau + 1.0) / 2.0 * (b[interval + 1] - b[interval])

    # -- points -----------------------------------------------------------------------------
    def point(
        self,
        interval: int,
        tau: float,
        state: ca.SX,
        control: ca.SX | None,
        *,
        var: int,
        stage: int,
        eligible: bool,
        reference: bool = True,
    ) -> int:
        """A state point (its index); with ``reference`` it gets reference symbols."""
        idx = len(self._points)
        ref = par = None
        if reference:
            ref = ca.SX.sym(f"r{idx}", self.nx)
            par = ca.SX.sym(f"q{idx}", self.problem.n_stage_params)
        self._points.append(
            StatePoint(
                interval=interval,
                tau=float(tau),
                state=state,
                control=control if control is not None else ca.SX.zeros(self.nu),
                var=var,
                stage=stage,
                eligible=eligible and control is not None,
                reference=ref,
                params=par,
            )
        )
        return idx

    def share_point(self, idx: int, control: ca.SX) -> None:
        """Point ``idx`` (an interval border) takes ``control``, the next interval's input."""
        self._points[idx] = dataclasses.replace(self._points[idx], control=control, eligible=True)

    def reference(self, idx: int) -> ca.SX:
        """The reference symbol of point ``idx`` (which must have one)."""
        ref = self._points[idx].reference
        assert ref is not None
        return ref

    def L(self, point: int) -> ca.SX:
        """Stage cost eᵀQe + uᵀRu at a point (seed eq. 2.56)."""
        pt = self._points[point]
        return self.stage_cost(pt.state, pt.control, self.reference(point))

    def stage_cost(self, x: ca.SX, u: ca.SX, ref: ca.SX) -> ca.SX:
        """eᵀQe + uᵀRu for state ``x``, input ``u`` and reference ``ref``."""
        p = self.problem
        e = p.tracking_error(x, ref)
        return ca.bilin(ca.DM(p.Q), e, e) + ca.bilin(ca.DM(p.R), u, u)

    def f(self, x: ca.SX, u: ca.SX) -> ca.SX:
        if self._f_call is None:
            return self.problem.dynamics(x, u)
        return self._f_call(x, u)

    # -- constraints, cost, segments ----------------------------------------------------------
    def row(self, expr: ca.SX, lb: Any, ub: Any, *, stage: int, kind: RowKind) -> None:
        """Constraint rows ``lb <= expr <= ub`` of ``stage``, of one of :data:`ROW_KINDS`.

        ``"dynamics"`` rows are FATROP's ``x_{k+1} = Θ(x_k, w_k)`` and come first in their
        stage; all other kinds follow in the order they were added.
        """
        n = int(expr.numel())
        lo = np.broadcast_to(np.asarray(lb, float), (n,)).copy()
        hi = np.broadcast_to(np.asarray(ub, float), (n,)).copy()
        eq = bool(np.all(lo == hi))
        order = 0 if kind == "dynamics" else 1
        seq = len(self._blocks)
        self._blocks.append(ConstraintBlock(stage, order, seq, expr, lo, hi, eq, kind))

    def eq(self, expr: ca.SX, *, stage: int, kind: RowKind) -> None:
        self.row(expr, 0.0, 0.0, stage=stage, kind=kind)

    def add_cost(self, term: ca.SX) -> None:
        self._cost += term

    def segment(
        self, interval: int, kind: str, points: tuple[int, ...], tau: tuple[float, ...]
    ) -> None:
        """How the continuous state is recovered on ``interval`` (see :class:`Segment`)."""
        self._segments.append(Segment(interval, kind, points, tau))

    def interpolant(
        self,
        interval: int,
        stage: int,
        state: Callable[[float], ca.SX],
        control: Callable[[float], ca.SX],
    ) -> None:
        """Register how the method predicts state and input inside ``interval`` (τ → SX)."""
        self._interpolants[interval] = _Interpolant(stage=stage, state=state, control=control)

    # -- common pieces ------------------------------------------------------------------------
    def initial(self, state: ca.SX) -> None:
        self.eq(state - self.x0, stage=0, kind="initial")

    def terminal(self, point: int, stage: int) -> None:
        """Terminal cost and (hard or softened) terminal region at ``point``."""
        p = self.problem
        self._terminal_point = point
        e = p.tracking_error(self._points[point].state, self.reference(point))
        vf = ca.bilin(ca.DM(p.P), e, e)
        self.add_cost(vf)
        if p.terminal_alpha is None:
            return
        if p.terminal_penalty is None:
            self.row(vf, -np.inf, p.terminal_alpha, stage=stage, kind="terminal")
        else:
            s = self.var("s_terminal", 1, stage, "u", 0.0, np.inf)
            self._slack_var = s.offset
            self.row(vf - s.sym, -np.inf, p.terminal_alpha, stage=stage, kind="terminal")
            self.add_cost(p.terminal_penalty * s.sym)

    def _path_constraints(self) -> None:
        eligible = [i for i, pt in enumerate(self._points) if pt.eligible and i > 0]
        eligible = [i for i in eligible if i != self._terminal_point]
        spread: dict[tuple[int, float], int] = {}  # one point per position for all constraints
        for pc in self.problem.path_constraints:
            if pc.spread is None:
                targets = [eligible[k] for k in pc.select(len(eligible))]
            else:
                targets = []
                for interval, fraction in pc.positions(self.disc.n_intervals):
                    key = (interval, fraction)
                    if key not in spread:
                        spread[key] = self._spread_point(interval, fraction)
                    targets.append(spread[key])
            for i in targets:
                pt = self._points[i]
                assert pt.params is not None
                g = pc.function(pt.state, pt.control, pt.params)
                self.row(g, -np.inf, 0.0, stage=pt.stage, kind="path")

    def _spread_point(self, interval: int, fraction: float) -> int:
        """A reference point at ``fraction`` of ``interval``, on the method's own prediction."""
        ip = self._interpolants[interval]
        tau = 2.0 * fraction - 1.0
        return self.point(
            interval,
            tau,
            ip.state(tau),
            ip.control(tau),
            var=-1,
            stage=ip.stage,
            eligible=False,
        )

    # -- assembly -----------------------------------------------------------------------------
    def finish(self) -> Nlp:
        self._path_constraints()
        rows = sorted(self._blocks, key=lambda r: (r.stage, r.order, r.seq))
        g = ca.vertcat(*[r.expr for r in rows]) if rows else ca.SX(0, 1)
        lbg = np.concatenate([r.lb for r in rows]) if rows else np.zeros(0)
        ubg = np.concatenate([r.ub for r in rows]) if rows else np.zeros(0)
        equality = tuple(r.equality for r in rows for _ in range(int(r.expr.numel())))
        row_kind = tuple(r.kind for r in rows for _ in range(int(r.expr.numel())))
        points = self._points
        ref_syms = [pt.reference for pt in points if pt.reference is not None]
        p_parts = [self.x0, self.h, *ref_syms]
        if self.problem.n_stage_params:
            p_parts += [pt.params for pt in points if pt.params is not None]
        p = ca.vertcat(*p_parts)
        x = ca.vertcat(*[v.sym for v in self._variables])
        structure = self._structure(rows) if self.structured else None
        X = ca.horzcat(*[pt.state for pt in points])
        U = ca.horzcat(*[pt.control for pt in points])
        F = ca.horzcat(*[self.f(pt.state, pt.control) for pt in points])
        eval_points = ca.Function("eval_points", [x, p], [X, U, F], ["x", "p"], ["X", "U", "F"])
        ref_points = np.array([i for i, pt in enumerate(points) if pt.reference is not None])
        controls = self._controls
        return Nlp(
            method=self.disc.method,
            problem=self.problem,
            discretization=self.disc,
            x=x,
            p=p,
            f=self._cost,
            g=g,
            lbx=np.concatenate([v.lb for v in self._variables]),
            ubx=np.concatenate([v.ub for v in self._variables]),
            lbg=lbg,
            ubg=ubg,
            equality=equality,
            row_kind=row_kind,
            structure=structure,
            point_interval=np.asarray([pt.interval for pt in points], dtype=int),
            point_tau=np.asarray([pt.tau for pt in points], dtype=float),
            point_var=np.asarray([pt.var for pt in points], dtype=int),
            ref_points=ref_points.astype(int),
            control_interval=np.asarray([c.interval for c in controls], dtype=int),
            control_tau=np.asarray([c.tau for c in controls], dtype=float),
            control_var=np.asarray([c.var for c in controls], dtype=int),
            control_hold=self.control_hold,
            segments=tuple(self._segments),
            tied=tuple(c.tied for c in controls),
            slack_var=self._slack_var,
            terminal_point=int(self._terminal_point if self._terminal_point is not None else -1),
            eval_points=eval_points,
        )

    def _structure(self, rows: list[ConstraintBlock]) -> StageStructure:
        n_stages = max(v.stage for v in self._variables) + 1
        nx = [0] * n_stages
        nu = [0] * n_stages
        ng = [0] * n_stages
        for v in self._variables:
            if v.role == "x":
                nx[v.stage] += v.size
            else:
                nu[v.stage] += v.size
        for r in rows:
            if r.kind != "dynamics":
                ng[r.stage] += int(r.expr.numel())
        return StageStructure(N=n_stages - 1, nx=tuple(nx), nu=tuple(nu), ng=tuple(ng))


# ------------------------------------------------------------------------------------------
# Predictions inside an interval (τ → SX)
# ------------------------------------------------------------------------------------------


def lagrange(tau_nodes: Any, values: list[ca.SX]) -> Callable[[float], ca.SX]:
    """τ ↦ the Lagrange polynomial through ``values`` at ``tau_nodes``."""
    nodes = np.asarray(tau_nodes, dtype=float)

    def at(tau: float) -> ca.SX:
        w = interpolation_matrix(nodes, np.array([tau]))[0]
        out = float(w[0]) * values[0]
        for wi, v in zip(w[1:], values[1:], strict=True):
            out = out + float(wi) * v
        return out

    return at


def held(value: ca.SX) -> Callable[[float], ca.SX]:
    """τ ↦ ``value``: an input held over the interval."""
    return lambda tau: value


def piecewise_linear(tau_nodes: Any, values: list[ca.SX]) -> Callable[[float], ca.SX]:
    """τ ↦ linear interpolation of ``values`` at increasing ``tau_nodes``, held outside."""
    nodes = np.asarray(tau_nodes, dtype=float)

    def at(tau: float) -> ca.SX:
        if tau <= nodes[0] or nodes.size == 1:
            return values[0]
        if tau >= nodes[-1]:
            return values[-1]
        k = int(np.searchsorted(nodes, tau, side="right") - 1)
        r = (tau - nodes[k]) / (nodes[k + 1] - nodes[k])
        return (1.0 - r) * values[k] + r * values[k + 1]

    return at
