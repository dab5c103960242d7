"""Problem description: bad input is refused clearly; constraints do what they say."""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest

from ocptune.mpc import (
    Discretization,
    GridStructureError,
    InvalidDiscretizationError,
    InvalidProblemError,
    OcpProblem,
    PathConstraint,
    UnknownMethodError,
    UnknownSolverError,
    make_solver,
    transcribe,
)
from tests.conftest import TIGHT_OPTIONS

OPTS = TIGHT_OPTIONS


def test_zero_nodes_is_refused_with_a_hint() -> None:
    with pytest.raises(InvalidDiscretizationError, match=r"1 <= n_nodes.*N_l = 1 is explicit"):
        Discretization(method="lgr_loc_star", borders=(0, 1), control_period=0.1, n_nodes=0)


def test_a_node_count_beyond_the_bound_is_refused() -> None:
    """10^8 nodes was a MemoryError traceback (issue 26, item 10); 1000 is the bound."""
    with pytest.raises(InvalidDiscretizationError, match=r"`1 <= n_nodes <= 1000`"):
        Discretization(method="lgr", borders=(0, 1), control_period=0.1, n_nodes=100_000_000)
    Discretization(method="lgr", borders=(0, 1), control_period=0.1, n_nodes=1000)


@pytest.mark.parametrize("borders", [(0, 0.5, 0.4), (0, 0.5, 0.5), (0.1, 0.5)])
def test_borders_must_start_at_zero_and_increase(borders) -> None:
    with pytest.raises(InvalidDiscretizationError, match="borders"):
        Discretization(method="ms_euler", borders=borders, control_period=0.1)


@pytest.mark.parametrize("method", ["ms_euler", "ms_rk4", "lgr_loc_star"])
def test_structured_methods_refuse_a_first_interval_shorter_than_the_period(
    pendulum1, method: str
) -> None:
    disc = Discretization(
        method=method,
        borders=(0, 0.005, 0.099),
        control_period=0.011,
        n_nodes=2 if method == "lgr_loc_star" else None,
    )
    with pytest.raises(InvalidDiscretizationError, match=r"shorter than the control period"):
        transcribe(pendulum1.problem, disc)


def test_unstructured_methods_tie_inputs_instead(pendulum1) -> None:
    disc = Discretization(
        method="trapezoidal", borders=(0, 0.005, 0.05, 0.099), control_period=0.011
    )
    nlp = transcribe(pendulum1.problem, disc)
    assert nlp.tied[:3] == (False, True, False)


def test_unknown_method_and_solver_list_the_valid_ones(pendulum1) -> None:
    with pytest.raises(UnknownMethodError, match=r"Valid methods: .*lgr_loc_star"):
        transcribe(
            pendulum1.problem, Discretization(method="rk45", borders=(0, 1), control_period=0.1)
        )
    nlp = transcribe(pendulum1.problem, pendulum1.discretization("ms_euler"))
    with pytest.raises(UnknownSolverError, match=r"Valid solvers: fatrop, ipopt, sqp"):
        make_solver(nlp, "snopt")


def test_global_method_refuses_several_intervals(pendulum1) -> None:
    disc = Discretization(method="lgr", borders=(0, 0.05, 0.099), control_period=0.011, n_nodes=5)
    with pytest.raises(InvalidDiscretizationError, match="Use lgr_loc"):
        transcribe(pendulum1.problem, disc)


def test_methods_without_nodes_refuse_n_nodes(pendulum1) -> None:
    disc = Discretization(
        method="ms_euler", borders=(0, 0.05, 0.099), control_period=0.011, n_nodes=3
    )
    with pytest.raises(InvalidDiscretizationError, match="`n_nodes=3` does not apply to ms_euler"):
        transcribe(pendulum1.problem, disc)


def test_problem_validation_messages() -> None:
    x = ca.SX.sym("x", 2)
    u = ca.SX.sym("u")
    f = ca.Function("f", [x, u], [x])
    with pytest.raises(InvalidProblemError, match=r"`Q` must have shape \(2, 2\)"):
        OcpProblem(dynamics=f, Q=np.eye(3), R=1, P=np.eye(2))
    with pytest.raises(InvalidProblemError, match="u_min <= u_max"):
        OcpProblem(dynamics=f, Q=np.eye(2), R=[1], P=np.eye(2), u_min=1, u_max=0)
    with pytest.raises(InvalidProblemError, match="needs `terminal_alpha`"):
        OcpProblem(dynamics=f, Q=np.eye(2), R=[1], P=np.eye(2), terminal_penalty=10.0)
    with pytest.raises(InvalidProblemError, match="positive semi-definite"):
        OcpProblem(dynamics=f, Q=-np.eye(2), R=[1], P=np.eye(2))
    with pytest.raises(InvalidProblemError, match=r"casadi\.Function"):
        OcpProblem(dynamics=lambda x, u: x, Q=np.eye(2), R=[1], P=np.eye(2))


def test_changing_the_interval_count_of_a_built_nlp_is_refused(pendulum1) -> None:
    nlp = transcribe(pendulum1.problem, pendulum1.discretization("lgr_loc_star"))
    solver = make_solver(nlp, "fatrop")
    with pytest.raises(GridStructureError, match="Transcribe a new NLP"):
        solver.solve(pendulum1.x0, pendulum1.reference, borders=(0, 0.03, 0.06, 0.099))


def _double_integrator(**kw) -> OcpProblem:
    x = ca.SX.sym("x", 2)
    u = ca.SX.sym("u")
    f = ca.Function("f", [x, u], [ca.vertcat(x[1], u)], ["x", "u"], ["xdot"])
    return OcpProblem(
        dynamics=f, Q=np.diag([1.0, 0.1]), R=[0.01], P=np.diag([10.0, 1.0]), u_min=-5, u_max=5, **kw
    )


@pytest.mark.parametrize("method", ["ms_euler", "lgr_loc_star", "hermite_simpson", "lgr_loc"])
def test_path_constraint_holds_at_its_spread_points_only(method: str) -> None:
    # keep the position below 0.5 at 3 points spread over the horizon (t = 2/3, 4/3, 2 s on
    # this uniform grid); the reference pulls to 1
    x = ca.SX.sym("x", 2)
    u = ca.SX.sym("u")
    p = ca.SX.sym("p", 1)
    g = ca.Function("g", [x, u, p], [x[0] - p])
    problem = _double_integrator(
        path_constraints=(PathConstraint(name="ceiling", function=g, nodes=3),),
        n_stage_params=1,
    )
    free = _double_integrator(n_stage_params=1)
    disc = Discretization.uniform(
        method,
        horizon=2.0,
        n_intervals=8,
        control_period=0.25,
        n_nodes=2 if "lgr" in method else None,
    )
    nlp = transcribe(problem, disc)
    assert nlp.n_g - transcribe(free, disc).n_g == 3  # one row per point
    res = make_solver(nlp, "ipopt", OPTS).solve(
        np.zeros(2), np.array([1.0, 0.0]), stage_params=np.array([0.5])
    )
    assert res.success
    at_points = res.solution.state_at(np.array([2 / 3, 4 / 3, 2.0]))[:, 0]
    assert np.all(at_points <= 0.5 + 1e-7)
    assert at_points.max() > 0.5 - 1e-6  # active: the reference would take it to 1
    unconstrained = make_solver(transcribe(free, disc), "ipopt", OPTS).solve(
        np.zeros(2), np.array([1.0, 0.0]), stage_params=np.array([0.5])
    )
    assert unconstrained.solution.state_at(np.array([2.0]))[0, 0] > 0.5


def test_soft_terminal_region_penalises_instead_of_failing() -> None:
    hard = _double_integrator(terminal_alpha=1e-4)
    soft = _double_integrator(terminal_alpha=1e-4, terminal_penalty=1e3)
    disc = Discretization.uniform("ms_euler", horizon=0.3, n_intervals=3, control_period=0.1)
    far = np.array([3.0, 0.0])  # cannot reach the region in 0.3 s with |u| <= 5
    r_hard = make_solver(transcribe(hard, disc), "ipopt", OPTS).solve(far, np.zeros(2))
    r_soft = make_solver(transcribe(soft, disc), "ipopt", OPTS).solve(far, np.zeros(2))
    assert not r_hard.success
    assert r_soft.success
    slack = r_soft.x[r_soft.solution.nlp.slack_var]
    e = r_soft.solution.final_state
    assert slack == pytest.approx(e @ np.diag([10.0, 1.0]) @ e - 1e-4, rel=1e-6)


def test_state_bounds_are_respected() -> None:
    problem = _double_integrator(x_max=[np.inf, 0.4])
    disc = Discretization.uniform(
        "lgr_loc_star", horizon=2.0, n_intervals=4, control_period=0.25, n_nodes=3
    )
    res = make_solver(transcribe(problem, disc), "fatrop", OPTS).solve(
        np.zeros(2), np.array([1.0, 0.0])
    )
    assert res.success
    nlp = res.solution.nlp
    v = res.solution.states[nlp.point_var >= 0, 1]
    assert v.max() <= 0.4 + 1e-7 and v.max() > 0.39  # active
