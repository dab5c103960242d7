"""Transcriptions: one registry, a few shared builders, one configuration per method.

Every method of the seed's survey (ch. 2.3, 3.4, 5.1) is a configuration of three builders:

* :func:`_shooting` — explicit multiple shooting, ``x_{k+1} = Φ(x_k, u_k, h_k)`` with Φ
  Euler or RK4 (NLP 2.2/2.20);
* :func:`_newton_cotes` — trapezoidal and compressed Hermite-Simpson collocation
  (NLP 2.3, 2.4, eq. 2.37);
* :func:`_pseudospectral` — LGL/LGR collocation on one or many intervals (NLP 2.5-2.8) and
  LGR-LOC* (NLP 3.1): "global vs local", "shared vs duplicated interval end" and "input per
  node vs per interval" are its options.

Structured methods (``ms_euler``, ``ms_rk4``, ``lgr_loc_star``) order variables stage by
stage and each stage's dynamics rows before its other rows; that is what CasADi's FATROP
interface needs to detect ``x_{k+1} = Θ(x_k, w_k)`` (measured with CasADi 3.8.2: with the
path rows first the detection fails or finds a different N). They declare the structure
they have, so the FATROP adapter can check what FATROP detected.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any, NamedTuple

import casadi as ca
import numpy as np

from ocptune.mpc.collocation import interpolation_matrix
from ocptune.mpc.collocation import scheme as collocation_scheme
from ocptune.mpc.errors import InvalidDiscretizationError, UnknownMethodError
from ocptune.mpc.nlp import Nlp, RowKind, Segment, StageStructure, _tie_pattern
from ocptune.mpc.problem import Discretization, OcpProblem

__all__ = ["TRANSCRIPTIONS", "MethodInfo", "check_grid", "get_method", "transcribe"]


@dataclass(frozen=True)
class MethodInfo:
    """A registry entry: what a method is, which parameters it takes, how it is built."""

    name: str
    description: str
    parameters: tuple[str, ...]
    structured: bool
    default_nodes: int | None
    build: Callable[[OcpProblem, Discretization], Nlp]
    min_nodes: int = 1
    is_global: bool = False

    def as_dict(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "description": self.description,
            "parameters": list(self.parameters),
            "fatrop_structure": self.structured,
            "default_nodes": self.default_nodes,
            "min_nodes": self.min_nodes if "n_nodes" in self.parameters else None,
            "global": self.is_global,
        }


# ------------------------------------------------------------------------------------------
# The builder context
# ------------------------------------------------------------------------------------------


class _Builder:
    """Accumulates variables, constraints, points and cost for one transcription."""

    def __init__(self, problem: OcpProblem, disc: Discretization, structured: bool) -> None:
        self.problem = problem
        self.disc = disc
        self.structured = structured
        nx, nu = problem.nx, problem.nu
        self.nx, self.nu = nx, nu
        self.x0 = ca.SX.sym("x0", nx)
        self.h = ca.SX.sym("h", disc.n_intervals)
        self.w: list[ca.SX] = []
        self.lbw: list[np.ndarray] = []
        self.ubw: list[np.ndarray] = []
        self.var_stage: list[tuple[int, str, int]] = []  # (stage, role, size)
        self.offset = 0
        self.rows: list[_Row] = []
        self.cost: ca.SX = ca.SX(0)
        # points
        self.pt_interval: list[int] = []
        self.pt_tau: list[float] = []
        self.pt_state: list[ca.SX] = []
        self.pt_control: list[ca.SX] = []
        self.pt_var: list[int] = []
        self.pt_stage: list[int] = []
        self.pt_eligible: list[bool] = []
        self.pt_ref: list[ca.SX | None] = []
        self.pt_par: list[ca.SX | None] = []
        self.ref_syms: list[ca.SX] = []
        self.par_syms: list[ca.SX] = []
        # controls
        self.c_interval: list[int] = []
        self.c_tau: list[float] = []
        self.c_var: list[int] = []
        self.c_sym: list[ca.SX] = []
        self.tied: list[bool] = []
        self.segments: list[Segment] = []
        self.slack_var: int | None = None
        self.terminal_point: int | None = None
        self._row_counter = 0
        # per interval: the method's own prediction inside it, from its variables only
        self.interpolants: dict[int, _Interpolant] = {}

    # -- variables --------------------------------------------------------------------------
    def var(self, name: str, size: int, stage: int, role: str, lb: Any, ub: Any) -> ca.SX:
        sym = ca.SX.sym(name, size)
        self.w.append(sym)
        self.lbw.append(np.broadcast_to(np.asarray(lb, float), (size,)).copy())
        self.ubw.append(np.broadcast_to(np.asarray(ub, float), (size,)).copy())
        self.var_stage.append((stage, role, size))
        sym_offset = self.offset
        self.offset += size
        self._last_offset = sym_offset
        return sym

    def state_var(
        self, name: str, stage: int, role: str, bounded: bool = True
    ) -> tuple[ca.SX, int]:
        p = self.problem
        sym = self.var(
            name,
            self.nx,
            stage,
            role,
            p.x_min if bounded else -np.inf,
            p.x_max if bounded else np.inf,
        )
        return sym, self._last_offset

    def control(self, interval: int, tau: float, stage: int) -> ca.SX:
        """A control node; tied to the first input when it lies inside (0, Δt)."""
        t = self._nominal_time(interval, tau)
        index = len(self.c_interval)
        tie = index > 0 and _tie_pattern(np.array([0.0, t]), self.disc.control_period)[1]
        self.c_interval.append(interval)
        self.c_tau.append(tau)
        self.tied.append(tie)
        if tie:
            if self.structured:
                raise InvalidDiscretizationError(
                    f"The first interval ({self.disc.borders[1]} s) is shorter than the control "
                    f"period ({self.disc.control_period} s). {self.disc.method} keeps FATROP's "
                    "stage structure only if t_1 >= Δt (seed 3.4); lengthen the first interval "
                    "or choose a method without stage structure."
                )
            self.c_var.append(self.c_var[0])
            self.c_sym.append(self.c_sym[0])
            return self.c_sym[0]
        sym = self.var(f"u{index}", self.nu, stage, "u", self.problem.u_min, self.problem.u_max)
        self.c_var.append(self._last_offset)
        self.c_sym.append(sym)
        return sym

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
        idx = len(self.pt_interval)
        self.pt_interval.append(interval)
        self.pt_tau.append(float(tau))
        self.pt_state.append(state)
        self.pt_control.append(control if control is not None else ca.SX.zeros(self.nu))
        self.pt_var.append(var)
        self.pt_stage.append(stage)
        self.pt_eligible.append(eligible and control is not None)
        if reference:
            r = ca.SX.sym(f"r{idx}", self.nx)
            self.ref_syms.append(r)
            self.pt_ref.append(r)
            q = ca.SX.sym(f"q{idx}", self.problem.n_stage_params)
            self.par_syms.append(q)
            self.pt_par.append(q)
        else:
            self.pt_ref.append(None)
            self.pt_par.append(None)
        return idx

    def L(self, point: int) -> ca.SX:
        """Stage cost eᵀQe + uᵀRu at a point (seed eq. 2.56)."""
        p = self.problem
        ref = self.pt_ref[point]
        assert ref is not None
        e = p.tracking_error(self.pt_state[point], ref)
        u = self.pt_control[point]
        return ca.bilin(ca.DM(p.Q), e, e) + ca.bilin(ca.DM(p.R), u, u)

    def f(self, x: ca.SX, u: ca.SX) -> ca.SX:
        return self.problem.dynamics(x, u)

    # -- constraints --------------------------------------------------------------------------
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
        self.rows.append(_Row(stage, order, self._row_counter, expr, lo, hi, eq, kind))
        self._row_counter += 1

    def eq(self, expr: ca.SX, *, stage: int, kind: RowKind) -> None:
        self.row(expr, 0.0, 0.0, stage=stage, kind=kind)

    # -- common pieces ------------------------------------------------------------------------
    def initial(self, state: ca.SX) -> None:
        self.eq(state - self.x0, stage=0, kind="initial")

    def terminal(self, point: int, stage: int) -> None:
        """Terminal cost and (hard or softened) terminal region at ``point``."""
        p = self.problem
        self.terminal_point = point
        ref = self.pt_ref[point]
        assert ref is not None
        e = p.tracking_error(self.pt_state[point], ref)
        vf = ca.bilin(ca.DM(p.P), e, e)
        self.cost += vf
        if p.terminal_alpha is None:
            return
        if p.terminal_penalty is None:
            self.row(vf, -np.inf, p.terminal_alpha, stage=stage, kind="terminal")
        else:
            s = self.var("s_terminal", 1, stage, "u", 0.0, np.inf)
            self.slack_var = self._last_offset
            self.row(vf - s, -np.inf, p.terminal_alpha, stage=stage, kind="terminal")
            self.cost += p.terminal_penalty * s

    def interpolant(
        self,
        interval: int,
        stage: int,
        state: Callable[[float], ca.SX],
        control: Callable[[float], ca.SX],
    ) -> None:
        """Register how the method predicts state and input inside ``interval`` (τ → SX)."""
        self.interpolants[interval] = _Interpolant(stage=stage, state=state, control=control)

    def path_constraints(self) -> None:
        eligible = [i for i, ok in enumerate(self.pt_eligible) if ok and i > 0]
        eligible = [i for i in eligible if i != self.terminal_point]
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
                par = self.pt_par[i]
                assert par is not None
                g = pc.function(self.pt_state[i], self.pt_control[i], par)
                self.row(g, -np.inf, 0.0, stage=self.pt_stage[i], kind="path")

    def _spread_point(self, interval: int, fraction: float) -> int:
        """A reference point at ``fraction`` of ``interval``, on the method's own prediction."""
        ip = self.interpolants[interval]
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
        self.path_constraints()
        rows = sorted(self.rows, key=lambda r: (r.stage, r.order, r.seq))
        g = ca.vertcat(*[r.expr for r in rows]) if rows else ca.SX(0, 1)
        lbg = np.concatenate([r.lb for r in rows]) if rows else np.zeros(0)
        ubg = np.concatenate([r.ub for r in rows]) if rows else np.zeros(0)
        equality = tuple(r.equality for r in rows for _ in range(int(r.expr.numel())))
        row_kind = tuple(r.kind for r in rows for _ in range(int(r.expr.numel())))
        p_parts = [self.x0, self.h, *self.ref_syms]
        if self.problem.n_stage_params:
            p_parts += self.par_syms
        p = ca.vertcat(*p_parts)
        x = ca.vertcat(*self.w)
        structure = self._structure(rows) if self.structured else None
        X = ca.horzcat(*self.pt_state)
        U = ca.horzcat(*self.pt_control)
        F = ca.horzcat(
            *[self.f(self.pt_state[i], self.pt_control[i]) for i in range(len(self.pt_state))]
        )
        eval_points = ca.Function("eval_points", [x, p], [X, U, F], ["x", "p"], ["X", "U", "F"])
        ref_points = np.array([i for i, r in enumerate(self.pt_ref) if r is not None], dtype=int)
        return Nlp(
            method=self.disc.method,
            problem=self.problem,
            discretization=self.disc,
            x=x,
            p=p,
            f=self.cost,
            g=g,
            lbx=np.concatenate(self.lbw),
            ubx=np.concatenate(self.ubw),
            lbg=lbg,
            ubg=ubg,
            equality=equality,
            row_kind=row_kind,
            structure=structure,
            point_interval=np.asarray(self.pt_interval, dtype=int),
            point_tau=np.asarray(self.pt_tau, dtype=float),
            point_var=np.asarray(self.pt_var, dtype=int),
            ref_points=ref_points,
            control_interval=np.asarray(self.c_interval, dtype=int),
            control_tau=np.asarray(self.c_tau, dtype=float),
            control_var=np.asarray(self.c_var, dtype=int),
            control_hold=self.control_hold,
            segments=tuple(self.segments),
            tied=tuple(self.tied),
            slack_var=self.slack_var,
            terminal_point=int(self.terminal_point if self.terminal_point is not None else -1),
            eval_points=eval_points,
        )

    control_hold: bool = True

    def _structure(self, rows: list[_Row]) -> StageStructure:
        n_stages = max(s for s, _, _ in self.var_stage) + 1
        nx = [0] * n_stages
        nu = [0] * n_stages
        ng = [0] * n_stages
        for stage, role, size in self.var_stage:
            if role == "x":
                nx[stage] += size
            else:
                nu[stage] += size
        for r in rows:
            if r.kind != "dynamics":
                ng[r.stage] += int(r.expr.numel())
        return StageStructure(N=n_stages - 1, nx=tuple(nx), nu=tuple(nu), ng=tuple(ng))


class _Row(NamedTuple):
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


def _lagrange(tau_nodes: Any, values: list[ca.SX]) -> Callable[[float], ca.SX]:
    """τ ↦ the Lagrange polynomial through ``values`` at ``tau_nodes``."""
    nodes = np.asarray(tau_nodes, dtype=float)

    def at(tau: float) -> ca.SX:
        w = interpolation_matrix(nodes, np.array([tau]))[0]
        out = float(w[0]) * values[0]
        for wi, v in zip(w[1:], values[1:], strict=True):
            out = out + float(wi) * v
        return out

    return at


def _held(value: ca.SX) -> Callable[[float], ca.SX]:
    """τ ↦ ``value``: an input held over the interval."""
    return lambda tau: value


def _piecewise_linear(tau_nodes: Any, values: list[ca.SX]) -> Callable[[float], ca.SX]:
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


# ------------------------------------------------------------------------------------------
# Shared builders
# ------------------------------------------------------------------------------------------


def _euler(f: Callable[[Any, Any], Any], x: Any, u: Any, h: Any) -> Any:
    return x + h * f(x, u)


def _rk4(f: Callable[[Any, Any], Any], x: Any, u: Any, h: Any) -> Any:
    k1 = f(x, u)
    k2 = f(x + h / 2 * k1, u)
    k3 = f(x + h / 2 * k2, u)
    k4 = f(x + h * k3, u)
    return x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)


def _shooting(integrator: Callable[..., Any]) -> Callable[[OcpProblem, Discretization], Nlp]:
    """Multiple shooting with one input per interval (seed NLP 2.20)."""

    def build(problem: OcpProblem, disc: Discretization) -> Nlp:
        _check(disc)
        b = _Builder(problem, disc, structured=True)
        N = disc.n_intervals
        X, Xoff, U = [], [], []
        for k in range(N):
            xk, off = b.state_var(f"x{k}", k, "x", bounded=k > 0)
            X.append(xk)
            Xoff.append(off)
            U.append(b.control(k, -1.0, k))
        xN, offN = b.state_var(f"x{N}", N, "x")
        X.append(xN)
        Xoff.append(offN)
        b.initial(X[0])
        for k in range(N):
            b.eq(X[k + 1] - integrator(b.f, X[k], U[k], b.h[k]), stage=k, kind="dynamics")
        pts = [b.point(k, -1.0, X[k], U[k], var=Xoff[k], stage=k, eligible=True) for k in range(N)]
        pts.append(b.point(N - 1, 1.0, X[N], None, var=Xoff[N], stage=N, eligible=False))
        for k in range(N):
            b.cost += b.h[k] * b.L(pts[k])
            b.segments.append(Segment(k, "linear", (pts[k], pts[k + 1]), (-1.0, 1.0)))

            def partial_step(tau: float, k: int = k) -> ca.SX:
                # from x_k only, so stage-local; at τ = 1 it is x_{k+1} (the dynamics row)
                return integrator(b.f, X[k], U[k], (tau + 1.0) / 2.0 * b.h[k])

            b.interpolant(k, k, partial_step, _held(U[k]))
        b.terminal(pts[N], stage=N)
        return b.finish()

    return build


def _newton_cotes(rule: str) -> Callable[[OcpProblem, Discretization], Nlp]:
    """Trapezoidal (NLP 2.3) or compressed Hermite-Simpson (NLP 2.4, eq. 2.37) collocation.

    Trapezoidal: inputs are node values, linearly interpolated, the last node reuses the last
    input (``u_N = u_{N−1}``), as in the seed. Hermite-Simpson: inputs are piecewise
    constant per interval (seed 2.3.3), so ``f_i``, ``f_{i+½}`` and ``f_{i+1}`` of interval
    ``i`` all use ``u_i``. Measured: with linearly interpolated inputs instead, the
    pendulum MPC exploits zig-zag inputs whose midpoint mean is small and does not
    stabilise the plant that holds ``u_0`` (tests/test_contract.py).
    """

    def build(problem: OcpProblem, disc: Discretization) -> Nlp:
        _check(disc)
        b = _Builder(problem, disc, structured=False)
        hs = rule == "hermite_simpson"
        b.control_hold = hs
        N = disc.n_intervals
        X, Xoff, U = [], [], []
        for k in range(N + 1):
            xk, off = b.state_var(f"x{k}", 0, "x", bounded=k > 0)
            X.append(xk)
            Xoff.append(off)
            if k < N:
                U.append(b.control(k, -1.0, 0))
        U.append(U[-1])
        if not hs:
            # the last node's input is the previous one; record it as a control node
            b.c_interval.append(N - 1)
            b.c_tau.append(1.0)
            b.c_var.append(b.c_var[-1])
            b.c_sym.append(b.c_sym[-1])
            b.tied.append(False)
        b.initial(X[0])
        pts = []
        for k in range(N + 1):
            interval, tau = (k, -1.0) if k < N else (N - 1, 1.0)
            pts.append(b.point(interval, tau, X[k], U[k], var=Xoff[k], stage=0, eligible=k < N))
        for k in range(N):
            h = b.h[k]
            if not hs:
                fk, fk1 = b.f(X[k], U[k]), b.f(X[k + 1], U[k + 1])
                b.eq(X[k + 1] - X[k] - h / 2 * (fk + fk1), stage=0, kind="collocation")
                b.cost += h / 2 * (b.L(pts[k]) + b.L(pts[k + 1]))
                b.segments.append(Segment(k, "trapezoidal", (pts[k], pts[k + 1]), (-1.0, 1.0)))

                def quadratic(tau: float, k: int = k, fk: Any = fk, fk1: Any = fk1) -> ca.SX:
                    s = (tau + 1.0) / 2.0 * b.h[k]  # seed eq. 2.25
                    return X[k] + s * fk + s**2 / (2 * b.h[k]) * (fk1 - fk)

                b.interpolant(k, 0, quadratic, _piecewise_linear((-1.0, 1.0), [U[k], U[k + 1]]))
                continue
            # interval end seen from inside interval k (input u_k): a point without reference
            end = b.point(
                k, 1.0, X[k + 1], U[k], var=Xoff[k + 1], stage=0, eligible=False, reference=False
            )
            fk, fk1 = b.f(X[k], U[k]), b.f(X[k + 1], U[k])
            xm = (X[k] + X[k + 1]) / 2 + h / 8 * (fk - fk1)
            m = b.point(k, 0.0, xm, U[k], var=-1, stage=0, eligible=False)
            fm = b.f(xm, U[k])
            b.eq(X[k + 1] - X[k] - h / 6 * (fk + 4 * fm + fk1), stage=0, kind="collocation")
            ref_end = b.pt_ref[pts[k + 1]]
            assert ref_end is not None
            e1 = problem.tracking_error(X[k + 1], ref_end)
            L1 = ca.bilin(ca.DM(problem.Q), e1, e1) + ca.bilin(ca.DM(problem.R), U[k], U[k])
            b.cost += h / 6 * (b.L(pts[k]) + 4 * b.L(m) + L1)
            b.segments.append(Segment(k, "hermite", (pts[k], end), (-1.0, 1.0)))

            def cubic(tau: float, k: int = k, fk: Any = fk, fk1: Any = fk1) -> ca.SX:
                r = (tau + 1.0) / 2.0  # cubic Hermite through (x_k, f_k), (x_k+1, f_k+1)
                h = b.h[k]
                return (
                    (2 * r**3 - 3 * r**2 + 1) * X[k]
                    + (r**3 - 2 * r**2 + r) * h * fk
                    + (-2 * r**3 + 3 * r**2) * X[k + 1]
                    + (r**3 - r**2) * h * fk1
                )

            b.interpolant(k, 0, cubic, _held(U[k]))
        b.terminal(pts[N], stage=0)
        return b.finish()

    return build


def _pseudospectral(
    family: str, *, local: bool, star: bool = False
) -> Callable[[OcpProblem, Discretization], Nlp]:
    """LGL/LGR pseudospectral collocation on ``N_int`` intervals.

    ``local=False`` is the global method (one interval, NLP 2.5/2.6); ``local=True`` the
    local one with the interval end shared with the next interval's first node
    (NLP 2.7/2.8). ``star=True`` is LGR-LOC* (NLP 3.1): the end of every interval is an extra
    variable tied to the next interval's first state by ``x_1^{l+1} = x_{N_l+1}^l`` (eq. 3.17),
    the input is constant per interval (eq. 3.14), and the variables form FATROP stages
    ``x_l = x_1^l``, ``w_l = (u^l, x_2^l, ..., x_{N_l+1}^l)``.
    """

    def build(problem: OcpProblem, disc: Discretization) -> Nlp:
        _check(disc)
        n = disc.n_nodes if disc.n_nodes is not None else TRANSCRIPTIONS[disc.method].default_nodes
        assert n is not None
        sch = collocation_scheme(family, n)
        D = ca.DM(sch.D)
        b = _Builder(problem, disc, structured=star)
        b.control_hold = star
        if star:
            return _build_star(b, sch, D)
        return _build_ps(b, sch, D, family)

    return build


def _build_ps(b: _Builder, sch: Any, D: ca.DM, family: str) -> Nlp:
    """Global and local LGL/LGR (shared interval ends, one input per collocation node)."""
    disc = b.disc
    n_int = disc.n_intervals
    n = sch.n_colloc
    first, first_off = b.state_var("x_0_0", 0, "x", bounded=False)
    start, start_off, start_u = first, first_off, None
    b.initial(first)
    start_pt = -1
    for l in range(n_int):
        h = b.h[l]
        Xs, offs, Us, pts = [start], [start_off], [], []
        # collocation nodes (their inputs); LGL shares the first node's input with the
        # previous interval's last node (seed eq. 2.52)
        u0 = start_u if (family == "lgl" and start_u is not None) else b.control(l, -1.0, 0)
        Us.append(u0)
        for i in range(1, n):
            xi, off = b.state_var(f"x_{l}_{i}", 0, "x")
            Xs.append(xi)
            offs.append(off)
            Us.append(b.control(l, float(sch.tau_colloc[i]), 0))
        if family == "lgr":
            end, end_off = b.state_var(f"x_{l}_end", 0, "x")
            interp_X = [*Xs, end]
        else:
            end, end_off = Xs[-1], offs[-1]
            interp_X = Xs
        # points
        if start_pt < 0:
            start_pt = b.point(l, -1.0, Xs[0], Us[0], var=offs[0], stage=0, eligible=True)
        else:
            b.pt_control[start_pt] = Us[0]  # the shared border node takes this interval's input
            b.pt_eligible[start_pt] = True
        pts = [start_pt]
        last = n - 1 if family == "lgl" else n
        for i in range(1, n):
            if family == "lgl" and i == last:
                break
            pts.append(
                b.point(
                    l, float(sch.tau_colloc[i]), Xs[i], Us[i], var=offs[i], stage=0, eligible=True
                )
            )
        end_u = Us[-1] if family == "lgl" else None
        end_pt = b.point(l, 1.0, end, end_u, var=end_off, stage=0, eligible=False)
        pts.append(end_pt)
        # defects (2/h) D X = F at the collocation nodes
        Xmat = ca.horzcat(*interp_X).T  # (m, nx)
        F = ca.horzcat(*[b.f(Xs[i], Us[i]) for i in range(n)]).T  # (n, nx)
        b.eq(ca.vec((2 / h * (D @ Xmat) - F).T), stage=0, kind="collocation")
        # cost: (h/2) Σ w_i L(x_i, u_i) over the collocation nodes
        colloc_pts = pts[:n] if family == "lgr" else pts
        b.cost += h / 2 * sum(float(sch.weights[i]) * b.L(colloc_pts[i]) for i in range(n))
        b.segments.append(
            Segment(l, "lagrange", tuple(pts), tuple(float(t) for t in sch.tau_interp))
        )
        b.interpolant(
            l,
            0,
            _lagrange(sch.tau_interp, list(interp_X)),
            _piecewise_linear(sch.tau_colloc[:n], list(Us)),
        )
        start, start_off, start_u, start_pt = end, end_off, end_u, end_pt
    b.terminal(start_pt, stage=0)
    return b.finish()


def _build_star(b: _Builder, sch: Any, D: ca.DM) -> Nlp:
    """LGR-LOC* (seed NLP 3.1) in FATROP's stage form."""
    disc = b.disc
    n_int = disc.n_intervals
    n = sch.n_colloc
    stage_x, stage_off = [], []
    inner: list[list[Any]] = []
    U = []
    for l in range(n_int):
        xl, off = b.state_var(f"x{l}", l, "x", bounded=l > 0)
        stage_x.append(xl)
        stage_off.append(off)
        U.append(b.control(l, -1.0, l))
        row = []
        for i in range(1, n):
            row.append(b.state_var(f"x{l}_{i}", l, "u"))
        row.append(b.state_var(f"x{l}_end", l, "u"))
        inner.append(row)
    xf, offf = b.state_var("x_final", n_int, "x")
    stage_x.append(xf)
    stage_off.append(offf)
    b.initial(stage_x[0])
    for l in range(n_int):
        h = b.h[l]
        Xs = [stage_x[l]] + [v for v, _ in inner[l][:-1]]
        end, end_off = inner[l][-1]
        # x_{l+1} = Θ(x_l, w_l): the continuity constraint (seed eq. 3.17) is the stage dynamics
        b.eq(stage_x[l + 1] - end, stage=l, kind="dynamics")
        Xmat = ca.horzcat(*Xs, end).T
        F = ca.horzcat(*[b.f(Xs[i], U[l]) for i in range(n)]).T
        b.eq(ca.vec((2 / h * (D @ Xmat) - F).T), stage=l, kind="collocation")
        pts = [
            b.point(
                l,
                float(sch.tau_colloc[i]),
                Xs[i],
                U[l],
                var=stage_off[l] if i == 0 else inner[l][i - 1][1],
                stage=l,
                eligible=True,
            )
            for i in range(n)
        ]
        end_pt = b.point(l, 1.0, end, None, var=end_off, stage=l, eligible=False, reference=False)
        b.cost += h / 2 * sum(float(sch.weights[i]) * b.L(pts[i]) for i in range(n))
        b.segments.append(
            Segment(l, "lagrange", (*pts, end_pt), tuple(float(t) for t in sch.tau_interp))
        )
        b.interpolant(l, l, _lagrange(sch.tau_interp, [*Xs, end]), _held(U[l]))
    final = b.point(n_int - 1, 1.0, xf, None, var=offf, stage=n_int, eligible=False)
    b.terminal(final, stage=n_int)
    return b.finish()


# ------------------------------------------------------------------------------------------
# Registry
# ------------------------------------------------------------------------------------------

TRANSCRIPTIONS: dict[str, MethodInfo] = {
    info.name: info
    for info in [
        MethodInfo(
            "ms_euler",
            "Multiple shooting, explicit Euler (seed NLP 2.20), one input per step.",
            ("borders",),
            True,
            None,
            _shooting(_euler),
        ),
        MethodInfo(
            "ms_rk4",
            "Multiple shooting, classic RK4 (seed eq. 2.8), one input per step.",
            ("borders",),
            True,
            None,
            _shooting(_rk4),
        ),
        MethodInfo(
            "trapezoidal",
            "Trapezoidal collocation (seed NLP 2.3), linearly interpolated inputs.",
            ("borders",),
            False,
            None,
            _newton_cotes("trapezoidal"),
        ),
        MethodInfo(
            "hermite_simpson",
            "Hermite-Simpson collocation, compressed form (seed NLP 2.4, eq. 2.37), "
            "input held per step.",
            ("borders",),
            False,
            None,
            _newton_cotes("hermite_simpson"),
        ),
        MethodInfo(
            "lgl",
            "Global Legendre-Gauss-Lobatto pseudospectral (seed NLP 2.5); borders = (0, T).",
            ("n_nodes", "borders"),
            False,
            9,
            _pseudospectral("lgl", local=False),
            2,
            True,
        ),
        MethodInfo(
            "lgr",
            "Global Legendre-Gauss-Radau (incl. τ=−1) pseudospectral (seed NLP 2.6); "
            "borders = (0, T).",
            ("n_nodes", "borders"),
            False,
            8,
            _pseudospectral("lgr", local=False),
            1,
            True,
        ),
        MethodInfo(
            "lgl_loc",
            "Local LGL pseudospectral on N_int intervals (seed NLP 2.7).",
            ("n_nodes", "borders"),
            False,
            7,
            _pseudospectral("lgl", local=True),
            2,
        ),
        MethodInfo(
            "lgr_loc",
            "Local LGR pseudospectral on N_int intervals (seed NLP 2.8).",
            ("n_nodes", "borders"),
            False,
            6,
            _pseudospectral("lgr", local=True),
        ),
        MethodInfo(
            "lgr_loc_star",
            "LGR-LOC* (seed NLP 3.1): N_l LGR nodes per interval, constant input per interval, "
            "FATROP stage structure; N_l=1 is explicit Euler multiple shooting.",
            ("n_nodes", "borders"),
            True,
            2,
            _pseudospectral("lgr", local=True, star=True),
        ),
    ]
}


def get_method(name: str) -> MethodInfo:
    """Look up a transcription; unknown names raise with the list of valid ones."""
    try:
        return TRANSCRIPTIONS[name]
    except KeyError:
        raise UnknownMethodError(
            f"Unknown method {name!r}. Valid methods: {', '.join(sorted(TRANSCRIPTIONS))}."
        ) from None


def default_solver(method: str) -> str:
    """The solver for ``method`` when none is given: FATROP where the transcription declares
    FATROP's stage structure, IPOPT otherwise.

    FATROP on an NLP without stage structure solves it as one stage, densely: the
    trapezoidal baseline took 98 ms per solve on FATROP against 13 ms on IPOPT
    (issue "What a control engineer sees", measured on main).
    """
    return "fatrop" if get_method(method).structured else "ipopt"


def check_grid(
    method: str,
    *,
    n_nodes: int | None = None,
    n_intervals: int | None = None,
    given: Mapping[str, str] | None = None,
) -> None:
    """Refuse a node or interval count that does not apply to ``method``, in words.

    Parameters
    ----------
    method : str
        A key of :data:`TRANSCRIPTIONS`.
    n_nodes, n_intervals : int or None
        The grid asked for; ``None`` is the method's default (always valid).
    given : mapping, optional
        How the caller's user wrote each value, by parameter name, e.g.
        ``{"n_nodes": "--nodes 3"}`` for a command line; default ``n_nodes=3``.

    Raises
    ------
    UnknownMethodError
        For an unknown method.
    InvalidDiscretizationError
        Naming the value as given, the method, why it does not apply and what does.
    """
    info = get_method(method)
    spelled = {
        name: f"`{(given or {}).get(name, f'{name}={value}')}`"
        for name, value in (("n_nodes", n_nodes), ("n_intervals", n_intervals))
    }
    with_nodes = [m for m, i in TRANSCRIPTIONS.items() if "n_nodes" in i.parameters]
    if n_nodes is not None and "n_nodes" not in info.parameters:
        raise InvalidDiscretizationError(
            f"{spelled['n_nodes']} does not apply to {method}: it makes one step per "
            f"interval and has no collocation node count to choose. Methods with a node "
            f"count N_l: {', '.join(with_nodes)}."
        )
    if n_nodes is not None and n_nodes < info.min_nodes:
        why = (
            "N_l = 1 is explicit Euler"
            if info.min_nodes == 1
            else "its nodes include both interval ends"
        )
        raise InvalidDiscretizationError(
            f"{method} needs at least {info.min_nodes} collocation "
            f"node{'s' * (info.min_nodes != 1)} ({why}), but got {spelled['n_nodes']}."
        )
    if n_intervals is not None and info.is_global and n_intervals != 1:
        # the local methods of the same family: lgr -> lgr_loc, lgr_loc_star
        local = [m for m, i in TRANSCRIPTIONS.items() if m.startswith(method) and not i.is_global]
        raise InvalidDiscretizationError(
            f"{spelled['n_intervals']} does not apply to {method}: a global method has "
            f"one interval over the whole horizon. Use {' or '.join(local) or 'a local method'} "
            "for several intervals, or leave the interval count out (one interval)."
        )


def _check(disc: Discretization) -> None:
    check_grid(disc.method, n_nodes=disc.n_nodes, n_intervals=disc.n_intervals)


def transcribe(problem: OcpProblem, discretization: Discretization) -> Nlp:
    """Transcribe ``problem`` on ``discretization`` into an :class:`~mpc.nlp.Nlp`.

    Stateless: the same inputs give an equivalent NLP, and nothing is cached on objects.
    """
    return get_method(discretization.method).build(problem, discretization)
