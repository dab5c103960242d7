"""The cart-pole's prediction model (``[model] factory = "cartpole_model:make"``).

The same equations as the FMUs' slave classes (CartPole2.py, CartPole3.py), written in
CasADi: x = (x [m], theta [rad] from upright, v [m/s], omega [rad/s]), u = (F [N]).
"""

import casadi as ca

M_CART, M_POLE, LENGTH, GRAVITY = 1.0, 0.1, 0.5, 9.81


def make() -> ca.Function:
    x = ca.SX.sym("x", 4)
    u = ca.SX.sym("u", 1)
    th, v, w = x[1], x[2], x[3]
    s, c = ca.sin(th), ca.cos(th)
    a = (u[0] + M_POLE * s * (LENGTH * w**2 - GRAVITY * c)) / (M_CART + M_POLE * s**2)
    alpha = (GRAVITY * s - a * c) / LENGTH
    return ca.Function("cartpole", [x, u], [ca.vertcat(v, w, a, alpha)])
