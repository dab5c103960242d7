"""The camera field of view is imposed on the same 5 points for every method (seed 4.1.2).

The seed constrains the FoV pyramid on 5 prediction nodes for the MS baseline *and* for
LGR-LOC*. Counted from outside the transcription: the rows the FoV adds are the rows of the
OCP with the constraint minus the rows of the same OCP without it.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from ocptune.mpc import TRANSCRIPTIONS, Discretization, make_solver, transcribe
from ocptune.sim.scenarios import get_scenario
from ocptune.sim.scenarios.oos import fov_constraint
from tests.conftest import TIGHT_OPTIONS

FOV_ROWS_PER_POINT = 4  # the four faces of the pyramid


@pytest.fixture(scope="module")
def oos():
    return get_scenario("oos_tracking", plant="rk4")


def _fov_points(problem, disc: Discretization) -> int:
    free = dataclasses.replace(problem, path_constraints=())
    extra = transcribe(problem, disc).n_g - transcribe(free, disc).n_g
    assert extra % FOV_ROWS_PER_POINT == 0
    return extra // FOV_ROWS_PER_POINT


def _grids():
    # the study's space (N_l 1-2, N_int 1-5), the baseline, MS* and every other method
    for n_nodes in (1, 2):
        for n_int in range(1, 6):
            lengths = np.linspace(0.6, 1.8, n_int)
            borders = tuple(np.concatenate(([0.0], np.cumsum(lengths))))
            yield "lgr_loc_star", n_nodes, borders
    yield "ms_euler", None, tuple(np.linspace(0.0, 1.0, 11))
    yield "ms_euler", None, (0.0, 0.6, 2.1, 4.6)
    yield "ms_euler", None, (0.0, 2.0)
    for name, info in TRANSCRIPTIONS.items():
        borders = (0.0, 1.0) if info.is_global else (0.0, 0.4, 1.0)
        yield name, None, borders


@pytest.mark.parametrize(("method", "n_nodes", "borders"), list(_grids()))
def test_every_transcription_of_the_oos_problem_has_five_fov_points(
    oos, method, n_nodes, borders
) -> None:
    disc = Discretization(method=method, borders=borders, control_period=0.1, n_nodes=n_nodes)
    assert _fov_points(oos.problem, disc) == 5


def test_the_baseline_is_constrained_at_every_other_node() -> None:
    # 10 × 0.1 s: positions j·10/5 -> the ends of intervals 2, 4, ..., 10 (t = 0.2, ..., 1.0)
    assert fov_constraint().positions(10) == [(1, 1.0), (3, 1.0), (5, 1.0), (7, 1.0), (9, 1.0)]
    # MS* and LGR-LOC* 2 × 2 follow their own grids
    assert fov_constraint().positions(3) == [
        (0, 0.6),
        (1, pytest.approx(0.2)),
        (1, pytest.approx(0.8)),
        (2, pytest.approx(0.4)),
        (2, 1.0),
    ]
    assert fov_constraint().positions(1) == [(0, pytest.approx(f)) for f in (0.2, 0.4, 0.6, 0.8, 1)]


@pytest.mark.parametrize(("n_nodes", "n_int"), [(1, 1), (1, 3), (2, 2), (2, 5), (3, 2)])
def test_fov_points_keep_fatrops_stage_structure(oos, n_nodes, n_int) -> None:
    borders = tuple(np.linspace(0.0, 0.5 * n_int, n_int + 1))
    disc = Discretization(
        method="lgr_loc_star", borders=borders, control_period=0.1, n_nodes=n_nodes
    )
    solver = make_solver(transcribe(oos.problem, disc), "fatrop")  # probes, raises on mismatch
    assert solver.detected_structure == solver.nlp.structure
    # every point lives in its interval's stage: 4 rows each besides the N_l·nx collocation
    # rows; the initial state in stage 0, the terminal region in the last
    nx = oos.problem.nx
    ng = list(solver.nlp.structure.ng)
    points = [i for i, _ in fov_constraint().positions(n_int)]
    expected = [n_nodes * nx + FOV_ROWS_PER_POINT * points.count(k) for k in range(n_int)] + [1]
    expected[0] += nx
    assert ng == expected


@pytest.mark.parametrize(
    ("method", "n_nodes"),
    [
        ("ms_euler", None),
        ("lgr_loc_star", 1),
        ("lgr_loc_star", 2),
        ("trapezoidal", None),
        ("hermite_simpson", None),
        ("lgr_loc", 3),
    ],
)
def test_the_fov_holds_on_the_predicted_trajectory_at_its_points(oos, method, n_nodes) -> None:
    # a yaw rate of 0.2 rad/s turns the camera away from the target within the 4.6 s of the
    # seed's MS* grid unless the FoV is imposed: without it the pyramid is left (g > 0)
    x0 = np.array(oos.initial_states[0], dtype=float)
    x0[10:13] = [0.0, 0.0, 0.2]
    ref = oos.reference(np.array([0.0]))[0]
    borders = (0.0, 0.6, 2.1, 4.6)
    disc = Discretization(method=method, borders=borders, control_period=0.1, n_nodes=n_nodes)
    b = np.asarray(borders)
    times = np.array([b[i] + f * (b[i + 1] - b[i]) for i, f in fov_constraint().positions(3)])
    fov = fov_constraint().function

    def worst(problem) -> float:
        res = make_solver(transcribe(problem, disc), "ipopt", TIGHT_OPTIONS).solve(
            x0, ref, stage_params=np.zeros(3)
        )
        assert res.success, (method, res.status)
        X = res.solution.state_at(times)
        return max(float(np.max(np.asarray(fov(x, np.zeros(6), np.zeros(3))))) for x in X)

    assert worst(dataclasses.replace(oos.problem, path_constraints=())) > 0.05
    assert worst(oos.problem) <= 1e-6
