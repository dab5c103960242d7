"""Trapezoidal and compressed Hermite-Simpson collocation (seed NLP 2.3, 2.4, eq. 2.37).

One step per interval; the variables are the states at the interval borders and the
inputs, without FATROP stage structure.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import casadi as ca

from ocptune.mpc.nlp import Nlp
from ocptune.mpc.problem import Discretization, OcpProblem
from ocptune.mpc.transcription._builder import Builder, held, piecewise_linear

__all__ = ["newton_cotes_method"]


def newton_cotes_method(rule: str) -> Callable[[OcpProblem, Discretization], Nlp]:
    """Trapezoidal (NLP 2.3) or compressed Hermite-Simpson (NLP 2.4, eq. 2.37) collocation.

    Trapezoidal: inputs are node values, linearly interpolated, the last node reuses the last
    input (``u_N = u_{N−1}``), as in the seed. Hermite-Simpson: inputs are piecewise
    constant per interval (seed 2.3.3), so ``f_i``, ``f_{i+½}`` and ``f_{i+1}`` of interval
    ``i`` all use ``u_i``. Measured: with linearly interpolated inputs instead, the
    pendulum MPC exploits zig-zag inputs whose midpoint mean is small and does not
    stabilise the plant that holds ``u_0`` (tests/test_contract.py).
    """

    def build(problem: OcpProblem, disc: Discretization) -> Nlp:
        hs = rule == "hermite_simpson"
        b = Builder(problem, disc, structured=False, control_hold=hs)
        N = disc.n_intervals
        X, Xoff, U = [], [], []
        for k in range(N + 1):
            xk = b.state_var(f"x{k}", 0, "x", bounded=k > 0)
            X.append(xk.sym)
            Xoff.append(xk.offset)
            if k < N:
                U.append(b.control(k, -1.0, 0))
        U.append(U[-1])
        if not hs:
            # the last node's input is the previous one; record it as a control node
            b.repeat_control(N - 1, 1.0)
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
                b.add_cost(h / 2 * (b.L(pts[k]) + b.L(pts[k + 1])))
                b.segment(k, "trapezoidal", (pts[k], pts[k + 1]), (-1.0, 1.0))

                def quadratic(tau: float, k: int = k, fk: Any = fk, fk1: Any = fk1) -> ca.SX:
                    s = (tau + 1.0) / 2.0 * b.h[k]  # seed eq. 2.25
                    return X[k] + s * fk + s**2 / (2 * b.h[k]) * (fk1 - fk)

                b.interpolant(k, 0, quadratic, piecewise_linear((-1.0, 1.0), [U[k], U[k + 1]]))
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
            L1 = b.stage_cost(X[k + 1], U[k], b.reference(pts[k + 1]))
            b.add_cost(h / 6 * (b.L(pts[k]) + 4 * b.L(m) + L1))
            b.segment(k, "hermite", (pts[k], end), (-1.0, 1.0))

            def cubic(tau: float, k: int = k, fk: Any = fk, fk1: Any = fk1) -> ca.SX:
                r = (tau + 1.0) / 2.0  # cubic Hermite through (x_k, f_k), (x_k+1, f_k+1)
                h = b.h[k]
                return (
                    (2 * r**3 - 3 * r**2 + 1) * X[k]
                    + (r**3 - 2 * r**2 + r) * h * fk
                    + (-2 * r**3 + 3 * r**2) * X[k + 1]
                    + (r**3 - r**2) * h * fk1
                )

            b.interpolant(k, 0, cubic, held(U[k]))
        b.terminal(pts[N], stage=0)
        return b.finish()

    return build
