"""Model set-ups: terminal ingredients against an independent linearisation."""

from __future__ import annotations

import casadi as ca
import numpy as np

from ocptune.mpc.models import spacecraft
from ocptune.mpc.models.registry import spacecraft_error, spacecraft_ocp


def test_spacecraft_terminal_weight_solves_the_riccati_equation_of_the_error_dynamics():
    # Linearise ė = (∂e/∂x) f(x, u) of the real model and error at the reference by finite
    # differences — independent of how spacecraft_ocp builds its linear model.
    model = spacecraft()
    err = spacecraft_error()
    problem = spacecraft_ocp(model)
    x_ref = np.zeros(13)
    x_ref[3] = 1.0

    def e_dot(x, u):
        xs = ca.SX.sym("x", 13)
        de = ca.jacobian(err(xs, x_ref), xs) @ model.dynamics(xs, u)
        return np.array(ca.Function("de", [xs], [de])(x)).ravel()

    # a chart around the reference: x(e) with small-angle attitude
    def x_of(e):
        x = x_ref.copy()
        x[0:3] = e[0:3]
        x[3:7] = np.concatenate(([1.0], e[3:6] / 2))
        x[3:7] /= np.linalg.norm(x[3:7])
        x[7:10] = e[6:9]
        x[10:13] = e[9:12]
        return x

    h = 1e-6
    A = np.zeros((12, 12))
    B = np.zeros((12, 6))
    for i in range(12):
        d = np.zeros(12)
        d[i] = h
        A[:, i] = (e_dot(x_of(d), np.zeros(6)) - e_dot(x_of(-d), np.zeros(6))) / (2 * h)
    for j in range(6):
        d = np.zeros(6)
        d[j] = h
        B[:, j] = (e_dot(x_ref, d) - e_dot(x_ref, -d)) / (2 * h)
    P, Q, R = problem.P, problem.Q, problem.R
    residual = A.T @ P + P @ A - P @ B @ np.linalg.solve(R, B.T @ P) + Q
    assert np.max(np.abs(residual)) < 1e-5 * np.max(np.abs(Q))
    # translation and rotation decouple in the linearisation, so must they in P
    trans, rot = [0, 1, 2, 6, 7, 8], [3, 4, 5, 9, 10, 11]
    assert np.max(np.abs(P[np.ix_(trans, rot)])) < 1e-9
