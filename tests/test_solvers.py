"""Solver adapters: FATROP's detected structure, agreement between solvers, failures as data."""

from __future__ import annotations

import numpy as np
import pytest

from ocptune.mpc import (
    DenseFatropWarning,
    Discretization,
    SolveFailedError,
    SolverOptions,
    StageStructure,
    make_solver,
    transcribe,
)
from ocptune.mpc.models.registry import get_model
from tests.conftest import TIGHT_OPTIONS

OPTS = TIGHT_OPTIONS


@pytest.mark.parametrize("method", ["ms_euler", "ms_rk4"])
def test_fatrop_detects_shooting_structure_and_matches_ipopt(pendulum1, method: str) -> None:
    disc = pendulum1.discretization(method)
    nlp = transcribe(pendulum1.problem, disc)
    fat = make_solver(nlp, "fatrop", OPTS).solve(pendulum1.x0, pendulum1.reference)
    ipo = make_solver(nlp, "ipopt", OPTS).solve(pendulum1.x0, pendulum1.reference)
    assert fat.structured and fat.structure == nlp.structure
    assert fat.structure.N == disc.n_intervals
    assert fat.success and ipo.success
    assert fat.objective == pytest.approx(ipo.objective, rel=1e-6)
    np.testing.assert_allclose(fat.x, ipo.x, atol=1e-6)


@pytest.mark.parametrize("n_int", range(1, 6))
@pytest.mark.parametrize("n_nodes", range(1, 5))
def test_fatrop_detects_lgr_loc_star_structure(pendulum1, n_nodes: int, n_int: int) -> None:
    disc = Discretization.uniform(
        "lgr_loc_star", horizon=0.099, n_intervals=n_int, control_period=0.011, n_nodes=n_nodes
    )
    nlp = transcribe(pendulum1.problem, disc)
    nx, nu = 2, 1
    expected = StageStructure(
        N=n_int,
        nx=(nx,) * (n_int + 1),
        nu=(nu + n_nodes * nx,) * n_int + (0,),
        # stage 0: initial condition; every stage: N_l·nx defects; last: terminal region
        ng=(nx + n_nodes * nx,) + (n_nodes * nx,) * (n_int - 1) + (1,),
    )
    assert nlp.structure == expected
    fat = make_solver(nlp, "fatrop", OPTS).solve(pendulum1.x0, pendulum1.reference)
    assert fat.structure == expected  # the adapter would have raised on a mismatch
    ipo = make_solver(nlp, "ipopt", OPTS).solve(pendulum1.x0, pendulum1.reference)
    assert fat.success and ipo.success
    assert fat.objective == pytest.approx(ipo.objective, rel=1e-6, abs=1e-10)
    np.testing.assert_allclose(fat.u0, ipo.u0, atol=1e-6)


def test_unstructured_methods_run_on_fatrop_and_say_so(pendulum1) -> None:
    nlp = transcribe(pendulum1.problem, pendulum1.discretization("hermite_simpson"))
    assert nlp.structure is None
    with pytest.warns(DenseFatropWarning, match="declares no stage structure"):
        solver = make_solver(nlp, "fatrop", OPTS)
    res = solver.solve(pendulum1.x0, pendulum1.reference)
    assert res.success and not res.structured


def test_sqp_with_qrqp_and_osqp_agree_with_ipopt(pendulum1) -> None:
    nlp = transcribe(pendulum1.problem, pendulum1.discretization("lgr_loc_star"))
    ref = make_solver(nlp, "ipopt", OPTS).solve(pendulum1.x0, pendulum1.reference)
    for qp in ("qrqp", "osqp"):
        res = make_solver(nlp, "sqp", SolverOptions(max_iter=50, tol=1e-9, qpsol=qp)).solve(
            pendulum1.x0, pendulum1.reference
        )
        assert res.success, (qp, res.message)
        np.testing.assert_allclose(res.u0, ref.u0, atol=1e-5, err_msg=qp)


def test_iteration_limit_is_a_result_not_an_exception() -> None:
    setup = get_model("pendulum3")
    nlp = transcribe(setup.problem, setup.discretization("ms_euler"))
    res = make_solver(nlp, "ipopt", SolverOptions(max_iter=1)).solve(setup.x0, setup.reference)
    assert not res.success
    assert "iteration limit" in res.message
    assert res.iterations == 1
    assert np.isfinite(res.max_constraint_violation) and res.max_constraint_violation > 0
    with pytest.raises(SolveFailedError, match="ipopt failed"):
        res.raise_for_status()


def test_warm_start_shift_is_exact_on_uniform_grid(pendulum1) -> None:
    nlp = transcribe(pendulum1.problem, pendulum1.discretization("ms_euler"))
    solver = make_solver(nlp, "fatrop", OPTS)
    first = solver.solve(pendulum1.x0, pendulum1.reference)
    guess = solver.shifted_guess(first, pendulum1.control_period)
    nx = 2
    offs = nlp.point_var
    # node k of the guess is node k+1 of the previous solution; the last one is held
    for k in range(len(offs) - 1):
        np.testing.assert_allclose(
            guess[offs[k] : offs[k] + nx], first.x[offs[k + 1] : offs[k + 1] + nx]
        )
    warm = solver.solve(pendulum1.x0, pendulum1.reference, warm_start=first, shift=0.0)
    assert warm.success


def test_new_borders_with_the_same_structure_reuse_the_nlp(pendulum1) -> None:
    disc = Discretization(
        method="lgr_loc_star", borders=(0, 0.03, 0.099), control_period=0.011, n_nodes=2
    )
    nlp = transcribe(pendulum1.problem, disc)
    solver = make_solver(nlp, "fatrop", OPTS)
    new = (0.0, 0.05, 0.12)
    reused = solver.solve(pendulum1.x0, pendulum1.reference, borders=new)
    fresh_nlp = transcribe(
        pendulum1.problem,
        Discretization(method="lgr_loc_star", borders=new, control_period=0.011, n_nodes=2),
    )
    fresh = make_solver(fresh_nlp, "fatrop", OPTS).solve(pendulum1.x0, pendulum1.reference)
    assert reused.objective == pytest.approx(fresh.objective, rel=1e-9)
    np.testing.assert_allclose(reused.solution.point_times, fresh.solution.point_times)
