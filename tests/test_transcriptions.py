"""Transcriptions against the seed's formulas and against each other.

* LGR-LOC* with N_l = 1 is explicit Euler multiple shooting (seed B.1.1, table 5.1).
* One interval with N_l = 2 / 3 satisfies the adapted trapezoidal / Hermite-Simpson rules
  (seed eqs. B.6, B.7).
* Convergence orders with a fixed input on a smooth ODE against scipy's solve_ivp.
* The MPC constraint (seed eq. 3.9) against the NLP without it plus explicit equalities.
"""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest
from scipy.integrate import solve_ivp

from ocptune.mpc import (
    Discretization,
    SolverOptions,
    make_solver,
    transcribe,
)
from ocptune.mpc.models.registry import get_model
from tests.conftest import smooth_ode_problem

TIGHT = SolverOptions(max_iter=300, tol=1e-12)
X0 = np.array([0.8, -0.3])


def _exact_final(T: float, u: float = 0.5) -> np.ndarray:
    sol = solve_ivp(
        lambda t, x: [x[1], -np.sin(x[0]) + u],
        (0.0, T),
        X0,
        rtol=1e-13,
        atol=1e-14,
        method="DOP853",
    )
    return sol.y[:, -1]


def _final_state(method: str, n_int: int, T: float, n_nodes: int | None = None) -> np.ndarray:
    problem = smooth_ode_problem()
    disc = Discretization.uniform(
        method, horizon=T, n_intervals=n_int, control_period=T / n_int / 2, n_nodes=n_nodes
    )
    res = make_solver(transcribe(problem, disc), "ipopt", TIGHT).solve(X0, np.zeros(2))
    assert res.success, res.message
    return res.solution.final_state


@pytest.mark.parametrize(
    ("method", "n_nodes", "order", "grids"),
    [
        ("ms_euler", None, 1, (16, 32, 64)),
        ("ms_rk4", None, 4, (4, 8, 16)),
        ("trapezoidal", None, 2, (8, 16, 32)),
        ("hermite_simpson", None, 4, (4, 8, 16)),
        ("lgr_loc_star", 1, 1, (16, 32, 64)),
        ("lgr_loc_star", 2, 3, (4, 8, 16)),
        ("lgr_loc_star", 3, 5, (2, 4, 8)),
        ("lgr_loc_star", 4, 7, (1, 2, 4)),
        ("lgr_loc", 2, 3, (4, 8, 16)),
    ],
    ids=lambda v: str(v),
)
def test_convergence_order(method: str, n_nodes: int | None, order: int, grids: tuple) -> None:
    T = 2.0
    exact = _exact_final(T)
    errors = [np.linalg.norm(_final_state(method, n, T, n_nodes) - exact) for n in grids]
    observed = np.log2(np.array(errors[:-1]) / np.array(errors[1:]))
    assert errors[-1] > 1e-13, "refine less: the error reached round-off"
    # measured on the finest pair: within 0.02 of the order, 7.16 for N_l = 4 (not yet
    # asymptotic); 0.2 still tells every order from its neighbours
    assert observed[-1] == pytest.approx(order, abs=0.2), (errors, observed)


def test_lgr_loc_star_one_node_is_multiple_shooting_euler() -> None:
    setup = get_model("pendulum1")
    borders = (0.0, 0.011, 0.03, 0.05, 0.08, 0.099)  # non-uniform on purpose
    results = {}
    for method, nodes in (("ms_euler", None), ("lgr_loc_star", 1)):
        disc = Discretization(method=method, borders=borders, control_period=0.011, n_nodes=nodes)
        res = make_solver(transcribe(setup.problem, disc), "ipopt", TIGHT).solve(
            setup.x0 + np.array([0.0, 0.01]), setup.reference
        )
        assert res.success
        results[method] = res
    a, b = results["ms_euler"], results["lgr_loc_star"]
    assert b.objective == pytest.approx(a.objective, rel=1e-8, abs=1e-12)
    np.testing.assert_allclose(b.solution.control_values, a.solution.control_values, atol=1e-8)
    t = np.linspace(0.0, borders[-1], 37)
    np.testing.assert_allclose(b.solution.state_at(t), a.solution.state_at(t), atol=1e-8)


def _one_interval(n_nodes: int) -> tuple[np.ndarray, np.ndarray, float]:
    h = 0.7
    problem = smooth_ode_problem()
    disc = Discretization(
        method="lgr_loc_star", borders=(0.0, h), control_period=h, n_nodes=n_nodes
    )
    res = make_solver(transcribe(problem, disc), "ipopt", TIGHT).solve(X0, np.zeros(2))
    assert res.success
    sol = res.solution
    return sol.states, sol.derivatives, h


def test_two_nodes_reproduce_adapted_trapezoidal_rule_b6() -> None:
    X, F, h = _one_interval(2)
    # points: x1 (τ=−1), x11 (τ=1/3), the interval end, the final state
    np.testing.assert_allclose(X[2] - X[0], h / 4 * (F[0] + 3 * F[1]), atol=1e-10)


def test_three_nodes_reproduce_adapted_hermite_simpson_rule_b7() -> None:
    X, F, h = _one_interval(3)
    s6 = np.sqrt(6.0)
    rhs = h / 36 * (4 * F[0] + (16 + s6) * F[1] + (16 - s6) * F[2])
    np.testing.assert_allclose(X[3] - X[0], rhs, atol=1e-10)


def test_predicted_trajectory_is_continuous_and_hits_nodes() -> None:
    setup = get_model("pendulum3")
    for method, nodes, n_int in (
        ("lgr_loc_star", 3, 3),
        ("hermite_simpson", None, 6),
        ("trapezoidal", None, 6),
        ("lgr", 6, 1),
        ("lgl_loc", 4, 2),
    ):
        disc = setup.discretization(method, n_nodes=nodes, n_intervals=n_int)
        res = make_solver(
            transcribe(setup.problem, disc), "ipopt", SolverOptions(max_iter=200)
        ).solve(setup.x0, setup.reference)
        sol = res.solution
        vars_ = res.solution.nlp.point_var >= 0
        np.testing.assert_allclose(
            sol.state_at(sol.point_times[vars_]),
            sol.states[vars_],
            atol=1e-7,
            err_msg=method,
        )
        b = np.asarray(disc.borders)[1:-1]
        left, right = sol.state_at(b - 1e-9), sol.state_at(b + 1e-9)
        np.testing.assert_allclose(left, right, atol=1e-6, err_msg=method)


# (method, borders, n_nodes, tie pattern): LGR's 8 nodes on (0, 0.099) s are at 0, 0.00557,
# 0.0178, ... s, trapezoidal's controls at the borders; only the second one (0.00557 s,
# 0.005 s) lies inside (0, Δt = 0.011 s)
TIE_CASES = [
    ("lgr", (0.0, 0.099), 8, (False, True) + (False,) * 6),
    ("trapezoidal", (0.0, 0.005, 0.05, 0.099), None, (False, True, False, False)),
]


@pytest.mark.parametrize(
    ("method", "borders", "n_nodes", "pattern"), TIE_CASES, ids=["lgr", "trap"]
)
def test_tied_inputs_solve_the_untied_nlp_with_the_inputs_constrained_equal(
    method: str, borders: tuple, n_nodes: int | None, pattern: tuple
) -> None:
    """Seed eq. 3.9 from outside: the tied NLP's optimum is that of the NLP without the tie
    (a control period too short to tie anything) plus the explicit equality u_2 = u_1 for the
    node inside (0, Δt); and the tie binds (the free optimum is lower, its u_2 differs).
    """
    setup = get_model("pendulum1")
    dt = 0.011
    x0 = setup.x0 + np.array([0.0, 0.3])
    tied_nlp = transcribe(
        setup.problem,
        Discretization(method=method, borders=borders, control_period=dt, n_nodes=n_nodes),
    )
    free_nlp = transcribe(
        setup.problem,
        Discretization(method=method, borders=borders, control_period=1e-6, n_nodes=n_nodes),
    )
    assert tied_nlp.tied == pattern
    assert not any(free_nlp.tied)
    tied = make_solver(tied_nlp, "ipopt", TIGHT).solve(x0, setup.reference)
    free = make_solver(free_nlp, "ipopt", TIGHT).solve(x0, setup.reference)
    assert tied.success and free.success

    # the untied NLP with u_2 − u_1 = 0 appended
    nu = setup.problem.nu
    times = free_nlp.control_times()
    assert times[1] < dt < times[2]  # only the second control node lies inside (0, Δt)
    u = [free_nlp.x[v : v + nu] for v in free_nlp.control_var]
    g = ca.vertcat(free_nlp.g, u[1] - u[0])
    lbg = np.concatenate([free_nlp.lbg, np.zeros(nu)])
    ubg = np.concatenate([free_nlp.ubg, np.zeros(nu)])
    p = free_nlp.parameters(x0, setup.reference)
    solver = ca.nlpsol(
        "constrained",
        "ipopt",
        {"x": free_nlp.x, "p": free_nlp.p, "f": free_nlp.f, "g": g},
        {"print_time": False, "ipopt": {"print_level": 0, "tol": 1e-12, "sb": "yes"}},
    )
    out = solver(
        x0=np.zeros(free_nlp.n_x), p=p, lbx=free_nlp.lbx, ubx=free_nlp.ubx, lbg=lbg, ubg=ubg
    )
    assert solver.stats()["success"]
    x_eq = np.asarray(out["x"]).ravel()
    u_eq = np.stack([x_eq[v : v + nu] for v in free_nlp.control_var])
    X_eq = np.asarray(free_nlp.eval_points(x_eq, p)[0]).T

    assert tied.objective == pytest.approx(float(out["f"]), rel=1e-8)
    np.testing.assert_allclose(tied.solution.control_values, u_eq, atol=1e-7)
    np.testing.assert_allclose(tied.solution.states, X_eq, atol=1e-9)
    # the tie is active: without it the optimum is lower and u_2 differs from u_1
    assert free.objective < (1 - 1e-3) * tied.objective
    assert abs(free.solution.control_values[1, 0] - free.solution.control_values[0, 0]) > 1e-3
