"""Jacobian sparsity: counts derived by hand from the model, and the stage banding FATROP needs.

Expected values come from the model's own Jacobian and from the declared stage dimensions,
never from :mod:`mpc.sparsity` itself.
"""

from __future__ import annotations

import subprocess
import sys

import casadi as ca
import numpy as np
import pytest

from ocptune.mpc import Nlp, transcribe
from ocptune.mpc.models.registry import get_model
from ocptune.mpc.sparsity import (
    jacobian_pattern,
    plot_jacobian_pattern,
    sparsity_summary,
    stage_layout,
)


def build(model: str, method: str, **grid: int) -> Nlp:
    setup = get_model(model)
    return transcribe(setup.problem, setup.discretization(method, **grid))


def dense_pattern(expr: ca.SX, wrt: ca.SX) -> np.ndarray:
    return np.asarray(ca.DM(ca.jacobian(expr, wrt).sparsity(), 1)) != 0


def stages_from_structure(nlp: Nlp) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(row stage, row is dynamics, column stage), straight from the declared dimensions."""
    s = nlp.structure
    assert s is not None
    n_dyn = np.append(s.nx[1:], 0)  # stage k has nx[k+1] dynamics rows, the last none
    row_stage = np.repeat(np.arange(s.N + 1), n_dyn + np.asarray(s.ng))
    row_dyn = np.concatenate(
        [np.r_[np.ones(d, bool), np.zeros(g, bool)] for d, g in zip(n_dyn, s.ng, strict=True)]
    )
    col_stage = np.repeat(np.arange(s.N + 1), np.asarray(s.nx) + np.asarray(s.nu))
    return row_stage, row_dyn, col_stage


def test_ms_euler_nonzeros_counted_by_hand() -> None:
    setup = get_model("pendulum1")
    nlp = build("pendulum1", "ms_euler")
    problem = setup.problem
    nx, nu, N = problem.nx, problem.nu, nlp.n_intervals
    assert problem.path_constraints == ()
    x, u = ca.SX.sym("x", nx), ca.SX.sym("u", nu)
    xdot = problem.dynamics(x, u)
    # x_{k+1} − x_k − h f(x_k, u_k): I for x_{k+1}, I ∪ pattern(∂f/∂x) for x_k, ∂f/∂u for u_k
    per_step = nx + int((np.eye(nx, dtype=bool) | dense_pattern(xdot, x)).sum())
    per_step += int(dense_pattern(xdot, u).sum())
    initial = nx  # x_0 − x0
    terminal = int(np.any(problem.P != 0, axis=0).sum())  # ∇(eᵀPe) = 2Pe
    expected = N * per_step + initial + terminal
    assert (N, per_step, expected) == (9, 7, 67)  # pendulum1: f = (ω, −(2g/L) sin θ + c u)

    J = jacobian_pattern(nlp)
    assert J.shape == (nlp.n_g, nlp.n_x) == (N * nx + nx + 1, (N + 1) * nx + N * nu)
    assert J.dtype == bool
    assert J.nnz == expected
    summary = sparsity_summary(nlp)
    assert summary["nnz"] == expected
    assert summary["density"] == pytest.approx(expected / (nlp.n_g * nlp.n_x))
    assert summary["structure"] == nlp.structure.as_dict()


@pytest.mark.parametrize("model", ["pendulum1", "spacecraft"])
def test_lgr_loc_star_is_block_banded(model: str) -> None:
    nlp = build(model, "lgr_loc_star", n_nodes=3, n_intervals=4)
    row_stage, row_dyn, col_stage = stages_from_structure(nlp)
    assert (row_stage.size, col_stage.size) == (nlp.n_g, nlp.n_x)
    J = jacobian_pattern(nlp).tocoo()
    gap = col_stage[J.col] - row_stage[J.row]
    assert np.all(np.abs(gap) <= 1)
    # stronger, FATROP's form: a row of stage k sees stages k and k+1, and only the
    # dynamics rows x_{k+1} = Θ(x_k, w_k) reach forward
    assert set(np.unique(gap)) == {0, 1}
    assert np.all(row_dyn[J.row[gap == 1]])
    layout = stage_layout(nlp)
    assert layout is not None
    np.testing.assert_array_equal(layout.row_stage, row_stage)
    np.testing.assert_array_equal(layout.row_dynamics, row_dyn)
    np.testing.assert_array_equal(layout.col_stage, col_stage)


def max_row_span(nlp: Nlp) -> int:
    J = jacobian_pattern(nlp).tocsr()
    return max(
        int(J.indices[a:b].max() - J.indices[a:b].min())
        for a, b in zip(J.indptr[:-1], J.indptr[1:], strict=True)
        if b > a
    )


def test_global_method_has_wider_band_than_local() -> None:
    """Seed fig. 2.3: same 6 collocation nodes, one global interval vs two local ones."""
    global_ = build("pendulum1", "lgr", n_nodes=6)
    local = build("pendulum1", "lgr_loc", n_nodes=3, n_intervals=2)
    # same state points (n_x differs: a global node inside (0, Δt) is tied to u_0, eq. 3.9)
    assert global_.point_var.size == local.point_var.size == 7
    assert max_row_span(global_) > max_row_span(local)
    assert sparsity_summary(global_)["density"] > sparsity_summary(local)["density"]
    assert stage_layout(global_) is None and sparsity_summary(global_)["structure"] is None


@pytest.mark.parametrize("method", ["lgr_loc_star", "trapezoidal"])
def test_plot_writes_png(tmp_path, method: str) -> None:
    nlp = build("pendulum1", method)
    path = tmp_path / f"{method}.png"
    fig = plot_jacobian_pattern(nlp, path, title="pattern")
    data = path.read_bytes()
    assert data.startswith(b"\x89PNG") and len(data) > 1000
    assert fig.axes[0].get_title() == "pattern"


def test_plot_into_given_axes_and_import_stays_light() -> None:
    from matplotlib.figure import Figure

    fig = Figure()
    ax = fig.add_subplot()
    assert plot_jacobian_pattern(build("pendulum1", "ms_euler"), ax=ax) is fig
    code = "import sys, ocptune.mpc, ocptune.mpc.sparsity; sys.exit('matplotlib' in sys.modules)"
    assert subprocess.run([sys.executable, "-c", code], check=False).returncode == 0
