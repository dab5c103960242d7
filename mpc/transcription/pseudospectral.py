"""LGL/LGR pseudospectral collocation on one or many intervals (seed NLP 2.5-2.8, 3.1).

"Global vs local", "shared vs duplicated interval end" and "input per node vs per
interval" are options of one builder; LGR-LOC* (NLP 3.1) is its configuration with
duplicated ends and one input per interval, in FATROP's stage form.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import casadi as ca

from ocptune.mpc.collocation import scheme as collocation_scheme
from ocptune.mpc.nlp import Nlp
from ocptune.mpc.problem import Discretization, OcpProblem
from ocptune.mpc.transcription._builder import Builder, held, lagrange, piecewise_linear

__all__ = ["pseudospectral"]


def pseudospectral(
    family: str, *, local: bool, default_nodes: int, star: bool = False
) -> Callable[[OcpProblem, Discretization], Nlp]:
    """LGL/LGR pseudospectral collocation on ``N_int`` intervals.

    ``local=False`` is the global method (one interval, NLP 2.5/2.6); ``local=True`` the
    local one with the interval end shared with the next interval's first node
    (NLP 2.7/2.8). ``star=True`` is LGR-LOC* (NLP 3.1): the end of every interval is an extra
    variable tied to the next interval's first state by ``x_1^{l+1} = x_{N_l+1}^l`` (eq. 3.17),
    the input is constant per interval (eq. 3.14), and the variables form FATROP stages
    ``x_l = x_1^l``, ``w_l = (u^l, x_2^l, ..., x_{N_l+1}^l)``. ``default_nodes`` is ``N_l``
    when the grid leaves it open.
    """

    def build(problem: OcpProblem, disc: Discretization) -> Nlp:
        n = disc.n_nodes if disc.n_nodes is not None else default_nodes
        sch = collocation_scheme(family, n)
        D = ca.DM(sch.D)
        b = Builder(problem, disc, structured=star, control_hold=star)
        if star:
            return _build_star(b, sch, D)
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


def _build_star(b: Builder, sch: Any, D: ca.DM) -> Nlp:
    """LGR-LOC* (seed NLP 3.1) in FATROP's stage form."""
    disc = b.disc
    n_int = disc.n_intervals
    n = sch.n_colloc
    stage_x, stage_off = [], []
    inner: list[list[Any]] = []
    U = []
    for l in range(n_int):
        xl = b.state_var(f"x{l}", l, "x", bounded=l > 0)
        stage_x.append(xl.sym)
        stage_off.append(xl.offset)
        U.append(b.control(l, -1.0, l))
        row = [b.state_var(f"x{l}_{i}", l, "u") for i in range(1, n)]
        row.append(b.state_var(f"x{l}_end", l, "u"))
        inner.append(row)
    xf = b.state_var("x_final", n_int, "x")
    stage_x.append(xf.sym)
    stage_off.append(xf.offset)
    b.initial(stage_x[0])
    for l in range(n_int):
        h = b.h[l]
        Xs = [stage_x[l]] + [v.sym for v in inner[l][:-1]]
        end, end_off = inner[l][-1].sym, inner[l][-1].offset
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
                var=stage_off[l] if i == 0 else inner[l][i - 1].offset,
                stage=l,
                eligible=True,
            )
            for i in range(n)
        ]
        end_pt = b.point(l, 1.0, end, None, var=end_off, stage=l, eligible=False, reference=False)
        b.add_cost(h / 2 * sum(float(sch.weights[i]) * b.L(pts[i]) for i in range(n)))
        b.segment(l, "lagrange", (*pts, end_pt), tuple(float(t) for t in sch.tau_interp))
        b.interpolant(l, l, lagrange(sch.tau_interp, [*Xs, end]), held(U[l]))
    final = b.point(n_int - 1, 1.0, xf.sym, None, var=xf.offset, stage=n_int, eligible=False)
    b.terminal(final, stage=n_int)
    return b.finish()
