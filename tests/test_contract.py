"""Contract suite: every registered transcription × every solver.

1. A linear-quadratic problem whose optimal cost is known from the Riccati equation: with
   the terminal weight P of the continuous algebraic Riccati equation the optimal cost from
   x0 is x0ᵀPx0 for any horizon, so each transcription's optimal cost must converge to it
   as its grid is refined.
2. The MPC built on it stabilises the 1-joint inverted pendulum in closed loop (the plant is
   the model integrated by RK4 at a ten times finer step, seed 3.2.2).
"""

from __future__ import annotations

import numpy as np
import pytest

from ocptune.mpc import (
    SOLVERS,
    TRANSCRIPTIONS,
    Discretization,
    SolverOptions,
    make_solver,
    transcribe,
)
from ocptune.mpc.models.registry import get_model
from ocptune.sim.plant import Rk4Plant
from tests.conftest import lq_problem

# FATROP on the methods without stage structure is part of the contract grid; its
# warning (mpc.solvers: solved as one dense stage) is expected here
pytestmark = pytest.mark.filterwarnings("ignore:FATROP on .*no stage structure:UserWarning")

T = 1.0
DT = 0.02
#               coarse grid    fine grid     (n_intervals, n_nodes); bound on the fine grid's
#                                            relative error (measured × ~2, floor 1e-9 for
#                                            the solver tolerance 1e-10)
GRIDS = {
    # inputs held over each interval h: the cost converges as O(h) (measured 1.2 %, 2.0 %)
    "ms_euler": ((10, None), (50, None), 0.02),
    "ms_rk4": ((5, None), (20, None), 0.03),
    # measured 8.7e-4, 9.5e-4
    "trapezoidal": ((5, None), (20, None), 2e-3),
    "hermite_simpson": ((3, None), (10, None), 2e-3),
    # spectral: measured 2e-14, 4e-15, 1.8e-7, 3.1e-9
    "lgl": ((1, 4), (1, 10), 1e-9),
    "lgr": ((1, 4), (1, 10), 1e-9),
    "lgl_loc": ((2, 3), (4, 5), 5e-7),
    "lgr_loc": ((2, 2), (4, 4), 1e-8),
    # inputs held over each interval (measured 3.8e-3)
    "lgr_loc_star": ((2, 2), (5, 3), 1e-2),
}
X0 = np.array([0.6, -0.4])


def test_every_method_has_a_grid() -> None:
    assert set(GRIDS) == set(TRANSCRIPTIONS)


def _cost(method: str, solver: str, n_int: int, n_nodes: int | None) -> float:
    problem, _ = lq_problem()
    disc = Discretization.uniform(
        method, horizon=T, n_intervals=n_int, control_period=DT, n_nodes=n_nodes
    )
    res = make_solver(transcribe(problem, disc), solver, SolverOptions(max_iter=100, tol=1e-10))
    out = res.solve(X0, np.zeros(2))
    assert out.success, out.message
    return out.objective


@pytest.mark.parametrize("solver", sorted(SOLVERS))
@pytest.mark.parametrize("method", sorted(TRANSCRIPTIONS))
def test_lq_cost_converges_to_riccati_value(method: str, solver: str) -> None:
    _, P = lq_problem()
    exact = float(X0 @ P @ X0)
    (nc, kc), (nf, kf), bound = GRIDS[method]
    err_coarse = abs(_cost(method, solver, nc, kc) - exact) / exact
    err_fine = abs(_cost(method, solver, nf, kf) - exact) / exact
    assert err_fine < err_coarse or err_fine < 1e-6, (err_coarse, err_fine)
    assert err_fine < bound, (err_coarse, err_fine)


@pytest.fixture(scope="module")
def pendulum():
    setup = get_model("pendulum1")
    return setup, Rk4Plant(setup.model.dynamics, substeps=10)


@pytest.mark.parametrize("solver", sorted(SOLVERS))
@pytest.mark.parametrize("method", sorted(TRANSCRIPTIONS))
def test_closed_loop_stabilises_pendulum1(pendulum, method: str, solver: str) -> None:
    setup, plant = pendulum
    nlp = transcribe(setup.problem, setup.discretization(method))
    mpc = make_solver(nlp, solver, SolverOptions(max_iter=30))
    x = setup.x0.copy()
    x[1] = 0.05  # moving away from upright
    e0 = abs(x[0] - np.pi)
    previous = None
    failures = 0
    steps = 91  # 1 s at 0.011 s
    for _ in range(steps):
        res = mpc.solve(x, setup.reference, warm_start=previous)
        failures += not res.success
        u = np.clip(res.u0, setup.problem.u_min, setup.problem.u_max)
        plant.reset(x)
        x = plant.step(u, setup.control_period)
        previous = res
    # measured on every method × solver: no failure, the angle error down to 0.044-0.090 of
    # e0 (LGR-LOC* slowest: inputs held per interval) and |ω| <= 7.7e-4 rad/s after 1 s
    assert failures == 0
    assert abs(x[0] - np.pi) < 0.12 * e0
    assert abs(x[1]) < 2e-3
