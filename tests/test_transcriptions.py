"""Transcriptions against the seed's formulas and against each other.

* LGR-LOC* with N_l = 1 is explicit Euler multiple shooting (seed B.1.1, table 5.1).
* One interval with N_l = 2 / 3 satisfies the adapted trapezoidal / Hermite-Simpson rules
  (seed eqs. B.6, B.7).
* Convergence orders with a fixed input on a smooth ODE against scipy's solve_ivp.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from mpc import (
    Discretization,
    SolverOptions,
    make_solver,
    transcribe,
)
from mpc.models.registry import get_model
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
    assert observed[-1] == pytest.approx(order, abs=0.35), (errors, observed)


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


def test_mpc_constraint_ties_inputs_inside_the_first_control_period() -> None:
    setup = get_model("pendulum1")
    disc = Discretization(method="lgr", borders=(0.0, 0.099), control_period=0.011, n_nodes=8)
    nlp = transcribe(setup.problem, disc)
    times = nlp.control_times()
    assert nlp.tied == tuple(bool(0 < t < 0.011) and i > 0 for i, t in enumerate(times))
    assert sum(nlp.tied) >= 1
    res = make_solver(nlp, "ipopt", SolverOptions(max_iter=100)).solve(setup.x0, setup.reference)
    u = res.solution.control_values
    for i, tied in enumerate(nlp.tied):
        if tied:
            np.testing.assert_array_equal(u[i], u[0])
