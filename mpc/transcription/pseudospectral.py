"""LGL/LGR pseudospectral collocation on one or many intervals (seed NLP 2.5-2.8, 3.1).

"Global vs local", "shared vs duplicated interval end" and "input per node vs per
interval" are options of one builder; LGR-LOC* (NLP 3.1) is its configuration with
duplicated ends and one input per interval, in FATROP's stage form, expanded or condensed
(``Discretization.stage_form``).

**Condensed stages.** Expanded, LGR-LOC*'s interior and end states are FATROP "controls"
(nu = 13 N_l + 6 on the spacecraft). Condensed, every interval's collocation equations
are solved for them inside the NLP functions by CasADi's ``rootfinder`` (Newton's method;
derivatives by the implicit function theorem, :func:`interval_solver`), so FATROP sees
nx = 13, nu = 6 per stage as for shooting, and the optimum is the same
(``tests/test_condensed.py``: u0 and objective to 1e-8 with FATROP and IPOPT).

It is slower. Measured 2026-12-15 (spacecraft replay, FATROP, real-time settings, 150
recorded steps, budget 3 s per grid; the forms of one grid run one after the other, the
machine shared, so only these ratios carry over), median condensed / expanded per
(N_l, N_int), N_int = 1..5::

    N_l = 1: 2.25 2.65 5.97 5.31 3.90
    N_l = 2: 6.51 6.38 2.53 4.12 4.05
    N_l = 3: 2.49 3.38 4.01 4.54 5.93
    N_l = 4: 2.29 3.65 4.40 4.53 4.25

    python bench/bench_mpc.py --stage-forms expanded,condensed --solvers fatrop \
        --solves 150 --warmup 5 --budget 3

FATROP's own work does shrink as intended (N_l = 2, N_int = 3, tol 1e-8: 1.7-2.0 ms
against 5.3-5.8 ms expanded, FATROP's timing table at ``print_level`` 5), but the function
evaluations grow from 1.1 ms to 15 ms: every evaluation of g, its Jacobian and the
Lagrangian's Hessian runs the Newton iteration of every interval again and the derivative
calls refactorise its Jacobian, through CasADi's interpreter (a ``Newton`` rootfinder
cannot be code-generated, so ``SolverOptions(jit=True)`` does not compile such an NLP).
The condensed form also needs the interval equations to be regular: for ``ẋ = λx`` they
are singular at hλ = 3 (N_l = 2, the pole of R(z)), 4 ± 2i (N_l = 3) and 5.65,
4.68 ± 3.91i (N_l = 4); on pendulum3 (λ = 51 /s upright) one 0.11 s interval with
N_l = 4 lies on that pole and Newton fails, where the expanded NLP is solved.

Choices, measured the same way on N_l = 2 and 4, N_int = 3 (``--grid-nodes 2,4
--grid-intervals 3 --solves 60 --rootfinder PLUGIN --rootfinder-linsol LINSOL``, two runs
each): ``newton`` and ``kinsol`` cannot be told apart (condensed / expanded 3.1-5.0 with
``newton``, 2.9-5.2 with ``kinsol``); ``newton`` is kept, CasADi's own with the fewest
moving parts. ``fast_newton`` and ``newton`` with the default ``qr`` linear solver make
FATROP stop with "gap-closing constraints must be like this: x_{k+1}-F(xk,uk)": it
requires the ``x_{k+1}`` entries of ∂g/∂x to be exactly 1.0, and with a dense or QR
solve the implicit function's structurally zero derivatives come out as 1e-16 instead of
0, which CasADi's column compression of the Jacobian adds to those entries (17 to 118
of them off by an ulp at perturbed points for N_l = 2..4).
``csparse``'s sparse LU keeps structural zeros exact.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import casadi as ca
import numpy as np

from ocptune.mpc.collocation import scheme as collocation_scheme
from ocptune.mpc.nlp import Nlp
from ocptune.mpc.problem import Discretization, OcpProblem
from ocptune.mpc.transcription._builder import (
    Builder,
    Variable,
    held,
    lagrange,
    piecewise_linear,
)

__all__ = ["interval_solver", "pseudospectral_method"]


def pseudospectral_method(
    family: str, *, local: bool, default_nodes: int, star: bool = False
) -> Callable[[OcpProblem, Discretization], Nlp]:
    """LGL/LGR pseudospectral collocation on ``N_int`` intervals.

    ``local=False`` is the global method (one interval, NLP 2.5/2.6); ``local=True`` the
    local one with the interval end shared with the next interval's first node
    (NLP 2.7/2.8). ``star=True`` is LGR-LOC* (NLP 3.1): the end of every interval is an extra
    variable tied to the next interval's first state by ``x_1^{l+1} = x_{N_l+1}^l`` (eq. 3.17),
    the input is constant per interval (eq. 3.14), and the variables form FATROP stages
    ``x_l = x_1^l``, ``w_l = (u^l, x_2^l, ..., x_{N_l+1}^l)``, or ``w_l = u^l`` with the
    grid's ``stage_form="condensed"`` (:func:`_build_star`). ``default_nodes`` is ``N_l``
    when the grid leaves it open.
    """

    def build(problem: OcpProblem, disc: Discretization) -> Nlp:
        n = disc.n_nodes if disc.n_nodes is not None else default_nodes
        sch = collocation_scheme(family, n)
        D = ca.DM(sch.D)
        b = Builder(problem, disc, structured=star, control_hold=star)
        if star:
            return _build_star(b, sch, D, condensed=disc.stage_form == "condensed")
        return _build_ps(b, sch, D, family)

    return build


def _build_ps(b: Builder, sch: Any, D: ca.DM, family: str) -> Nlp:
    """Global and local LGL/LGR (shared interval ends, one input per collocation node)."""
    disc = b.disc
    n_int = disc.n_intervals
    n = sch.n_colloc
    first = b.state_var("x_0_0", 0, "x", bounded=False)
    start, start_off, start_u = first.sym, first.offset, None
    b.initial(first.sym)
    start_pt = -1
    for l in range(n_int):
        h = b.h[l]
        Xs, offs, Us = [start], [start_off], []
        # collocation nodes (their inputs); LGL shares the first node's input with the
        # previous interval's last node (seed eq. 2.52)
        u0 = start_u if (family == "lgl" and start_u is not None) else b.control(l, -1.0, 0)
        Us.append(u0)
        for i in range(1, n):
            xi = b.state_var(f"x_{l}_{i}", 0, "x")
            Xs.append(xi.sym)
            offs.append(xi.offset)
            Us.append(b.control(l, float(sch.tau_colloc[i]), 0))
        if family == "lgr":
            end_var = b.state_var(f"x_{l}_end", 0, "x")
            end, end_off = end_var.sym, end_var.offset
            interp_X = [*Xs, end]
        else:
            end, end_off = Xs[-1], offs[-1]
            interp_X = Xs
        # points
        if start_pt < 0:
            start_pt = b.point(l, -1.0, Xs[0], Us[0], var=offs[0], stage=0, eligible=True)
        else:
            b.share_point(start_pt, Us[0])  # the shared border node takes this interval's input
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
        b.add_cost(h / 2 * sum(float(sch.weights[i]) * b.L(colloc_pts[i]) for i in range(n)))
        b.segment(l, "lagrange", tuple(pts), tuple(float(t) for t in sch.tau_interp))
        b.interpolant(
            l,
            0,
            lagrange(sch.tau_interp, list(interp_X)),
            piecewise_linear(sch.tau_colloc[:n], list(Us)),
        )
        start, start_off, start_u, start_pt = end, end_off, end_u, end_pt
    b.terminal(start_pt, stage=0)
    return b.finish()


def _build_star(b: Builder, sch: Any, D: ca.DM, *, condensed: bool) -> Nlp:
    """LGR-LOC* (seed NLP 3.1) in FATROP's stage form, expanded or condensed.

    Expanded: stage ``l`` has the state ``x_l = x_1^l`` and ``w_l = (u^l, x_2^l, ...,
    x_{N_l+1}^l)``, the collocation defects are constraints of the stage and continuity
    ``x_{l+1} = x_{N_l+1}^l`` (eq. 3.17) is its dynamics. Condensed: ``w_l = u^l``; the
    interior and end states are the solution of the defects for given ``(x_l, u^l, h_l)``
    (:func:`interval_solver`), so continuity reads ``x_{l+1} = x_{N_l+1}^l(x_l, u^l, h_l)``
    and the stage is shooting's. Points, cost, segments and the prediction inside each
    interval are the same expressions of those states in both forms.
    """
    disc = b.disc
    n_int = disc.n_intervals
    n = sch.n_colloc
    stage: list[Variable] = []
    inner: list[list[Variable]] = []
    U = []
    for l in range(n_int):
        stage.append(b.state_var(f"x{l}", l, "x", bounded=l > 0))
        U.append(b.control(l, -1.0, l))
        if not condensed:
            row = [b.state_var(f"x{l}_{i}", l, "u") for i in range(1, n)]
            row.append(b.state_var(f"x{l}_end", l, "u"))
            inner.append(row)
    stage.append(b.state_var("x_final", n_int, "x"))
    b.initial(stage[0].sym)
    solve = interval_solver(b.problem, sch, D) if condensed else None
    for l in range(n_int):
        h = b.h[l]
        if solve is None:
            Xs = [stage[l].sym] + [v.sym for v in inner[l][:-1]]
            end = inner[l][-1].sym
            offs = [stage[l].offset] + [v.offset for v in inner[l]]
        else:
            Z = solve(stage[l].sym, U[l], h)
            Xs, end = [stage[l].sym, *Z[:-1]], Z[-1]
            offs = [stage[l].offset] + [-1] * n
        # x_{l+1} = Θ(x_l, w_l): the continuity constraint (seed eq. 3.17) is the stage dynamics
        b.eq(stage[l + 1].sym - end, stage=l, kind="dynamics")
        if solve is None:
            Xmat = ca.horzcat(*Xs, end).T
            F = ca.horzcat(*[b.f(Xs[i], U[l]) for i in range(n)]).T
            b.eq(ca.vec((2 / h * (D @ Xmat) - F).T), stage=l, kind="collocation")
        else:
            _state_bounds(b, [*Xs[1:], end], stage=l)
        pts = [
            b.point(l, float(sch.tau_colloc[i]), Xs[i], U[l], var=offs[i], stage=l, eligible=True)
            for i in range(n)
        ]
        end_pt = b.point(l, 1.0, end, None, var=offs[n], stage=l, eligible=False, reference=False)
        b.add_cost(h / 2 * sum(float(sch.weights[i]) * b.L(pts[i]) for i in range(n)))
        b.segment(l, "lagrange", (*pts, end_pt), tuple(float(t) for t in sch.tau_interp))
        b.interpolant(l, l, lagrange(sch.tau_interp, [*Xs, end]), held(U[l]))
    xf = stage[n_int]
    final = b.point(n_int - 1, 1.0, xf.sym, None, var=xf.offset, stage=n_int, eligible=False)
    b.terminal(final, stage=n_int)
    return b.finish()


#: CasADi rootfinder plugin and options of the condensed form's interval solve (why these:
#: the module docstring). A Newton iteration that fails raises (``error_on_fail``, CasADi's
#: default): its last iterate would let the NLP solver converge on equations that do not hold
ROOTFINDER = "newton"
ROOTFINDER_OPTIONS: dict[str, Any] = {
    "abstol": 1e-13,
    "abstolStep": 1e-14,
    "max_iter": 50,
    "linear_solver": "csparse",
}


def interval_solver(
    problem: OcpProblem, sch: Any, D: ca.DM
) -> Callable[[ca.SX, ca.SX, ca.SX], list[ca.SX]]:
    """``(x_l, u, h) ↦ [x_2, ..., x_{N_l}, x_{N_l+1}]``: one LGR-LOC* interval solved.

    The unknowns ``z`` are the interior and end states; the equations the collocation
    defects ``D [x_l; z] − (h/2) F(x_i, u) = 0`` at the ``N_l`` nodes (the expanded form's
    rows times ``h/2``, so that the Newton tolerance is in state units), ``N_l · nx``
    equations for ``N_l · nx`` unknowns. CasADi's ``rootfinder`` solves them by Newton's
    method from the explicit Euler prediction ``x_l + (τ_j + 1)/2 · h f(x_l, u)``, and its
    derivatives come from the implicit function theorem (``∂z/∂(x_l, u, h) = −G_z⁻¹
    G_(x,u,h)``, second order likewise), so the NLP solvers see exact sensitivities.
    """
    nx, nu, n = problem.nx, problem.nu, sch.n_colloc
    z = ca.SX.sym("z", n * nx)
    x = ca.SX.sym("x", nx)
    u = ca.SX.sym("u", nu)
    h = ca.SX.sym("h")
    X = [x] + [z[j * nx : (j + 1) * nx] for j in range(n)]
    F = ca.horzcat(*[problem.dynamics(X[i], u) for i in range(n)]).T
    residual = ca.vec((D @ ca.horzcat(*X).T - h / 2 * F).T)
    G = ca.Function("lgr_interval", [z, ca.vertcat(x, u, h)], [residual])
    rf = ca.rootfinder("lgr_interval_solve", ROOTFINDER, G, ROOTFINDER_OPTIONS)
    tau = np.asarray(sch.tau_interp[1:], dtype=float)

    def solve(xl: ca.SX, ul: ca.SX, hl: ca.SX) -> list[ca.SX]:
        fl = problem.dynamics(xl, ul)
        guess = ca.vertcat(*[xl + float((t + 1.0) / 2.0) * hl * fl for t in tau])
        zl = rf(guess, ca.vertcat(xl, ul, hl))
        return [zl[j * nx : (j + 1) * nx] for j in range(n)]

    return solve


def _state_bounds(b: Builder, states: list[ca.SX], *, stage: int) -> None:
    """``x_min <= x <= x_max`` on the interval's states where the expanded form bounds them.

    In the expanded form they are variable bounds; condensed, the states are expressions,
    so the finite bounds become path rows of the stage.
    """
    lo, hi = np.asarray(b.problem.x_min), np.asarray(b.problem.x_max)
    finite = np.flatnonzero(np.isfinite(lo) | np.isfinite(hi))
    if finite.size == 0:
        return
    idx = finite.tolist()
    for x in states:
        b.row(x[idx], lo[finite], hi[finite], stage=stage, kind="path")
