"""Explicit multiple shooting, ``x_{k+1} = Φ(x_k, u_k, h_k)`` (seed NLP 2.2/2.20).

Φ is one explicit Euler or classic RK4 step per interval, one input per interval. The
variables form FATROP stages ``x_k``, ``u_k`` with the step as the stage dynamics.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import casadi as ca

from ocptune.mpc.nlp import Nlp
from ocptune.mpc.problem import Discretization, OcpProblem
from ocptune.mpc.transcription._builder import Builder, held

__all__ = ["euler", "rk4", "shooting_method"]


def euler(f: Callable[[Any, Any], Any], x: Any, u: Any, h: Any) -> Any:
    """One explicit Euler step of ``ẋ = f(x, u)`` of length ``h``."""
    return x + h * f(x, u)


def rk4(f: Callable[[Any, Any], Any], x: Any, u: Any, h: Any) -> Any:
    """One classic RK4 step of ``ẋ = f(x, u)`` of length ``h`` (seed eq. 2.8)."""
    k1 = f(x, u)
    k2 = f(x + h / 2 * k1, u)
    k3 = f(x + h / 2 * k2, u)
    k4 = f(x + h * k3, u)
    return x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)


def shooting_method(integrator: Callable[..., Any]) -> Callable[[OcpProblem, Discretization], Nlp]:
    """Multiple shooting with one input per interval (seed NLP 2.20)."""

    def build(problem: OcpProblem, disc: Discretization) -> Nlp:
        b = Builder(problem, disc, structured=True)
        N = disc.n_intervals
        X, Xoff, U = [], [], []
        for k in range(N):
            xk = b.state_var(f"x{k}", k, "x", bounded=k > 0)
            X.append(xk.sym)
            Xoff.append(xk.offset)
            U.append(b.control(k, -1.0, k))
        xN = b.state_var(f"x{N}", N, "x")
        X.append(xN.sym)
        Xoff.append(xN.offset)
        b.initial(X[0])
        for k in range(N):
            b.eq(X[k + 1] - integrator(b.f, X[k], U[k], b.h[k]), stage=k, kind="dynamics")
        pts = [b.point(k, -1.0, X[k], U[k], var=Xoff[k], stage=k, eligible=True) for k in range(N)]
        pts.append(b.point(N - 1, 1.0, X[N], None, var=Xoff[N], stage=N, eligible=False))
        for k in range(N):
            b.add_cost(b.h[k] * b.L(pts[k]))
            b.segment(k, "linear", (pts[k], pts[k + 1]), (-1.0, 1.0))

            def partial_step(tau: float, k: int = k) -> ca.SX:
                # from x_k only, so stage-local; at τ = 1 it is x_{k+1} (the dynamics row)
                return integrator(b.f, X[k], U[k], (tau + 1.0) / 2.0 * b.h[k])

            b.interpolant(k, k, partial_step, held(U[k]))
        b.terminal(pts[N], stage=N)
        return b.finish()

    return build
