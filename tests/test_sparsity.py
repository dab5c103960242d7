"""Jacobian sparsity: counts derived by hand from the model, and the stage banding FATROP needs.

Expected values come from the model's own Jacobian and from the declared stage dimensions,
never from :mod:`mpc.sparsity` itself.
"""

from __future__ import annotations

import dataclasses
import subprocess
import sys

import casadi as ca
import numpy as np
import pytest
from matplotlib.colors import to_hex

from ocptune.mpc import Discretization, Nlp, PathConstraint, transcribe
from ocptune.mpc.models.registry import get_model
from ocptune.mpc.sparsity import (
    column_kinds,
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


def counts(kinds) -> dict[str, int]:
    values = list(kinds)
    return {k: values.count(k) for k in set(values)}


def with_path_rows(model: str, k: int) -> tuple[Nlp, int]:
    """The model's OCP plus a path constraint on ``k`` spread points (rows: k per point)."""
    setup = get_model(model)
    nx, nu = setup.problem.nx, setup.problem.nu
    x, u, p = ca.SX.sym("x", nx), ca.SX.sym("u", nu), ca.SX.sym("p", 0)
    g = ca.Function("g", [x, u, p], [ca.vertcat(x[0] - 10.0, -x[0] - 10.0)])
    pc = PathConstraint(name="box", function=g, nodes=k)
    problem = dataclasses.replace(setup.problem, path_constraints=(pc,))
    disc = setup.discretization("lgr_loc_star", n_nodes=2, n_intervals=3)
    return transcribe(problem, disc), 2 * k


@pytest.mark.parametrize("method", ["ms_euler", "ms_rk4", "trapezoidal", "hermite_simpson"])
def test_row_kinds_of_one_step_methods(method: str) -> None:
    setup = get_model("pendulum1")
    nx, nu, N = setup.problem.nx, setup.problem.nu, setup.n_intervals
    nlp = build("pendulum1", method)
    step = "dynamics" if method.startswith("ms_") else "collocation"
    # x(0) = x0, one block of nx rows per step, the terminal region's one row
    assert counts(nlp.row_kind) == {"initial": nx, step: N * nx, "terminal": 1}
    assert counts(column_kinds(nlp)) == {"state": (N + 1) * nx, "input": N * nu}
    summary = sparsity_summary(nlp)
    assert summary["rows"] == {"initial": nx, step: N * nx, "terminal": 1}
    assert summary["columns"] == {"state": (N + 1) * nx, "input": N * nu}


def test_row_kinds_of_lgr_loc_star_with_path_rows() -> None:
    nlp, n_path = with_path_rows("pendulum1", 5)
    nx, nu, N_int, N_l = 2, 1, 3, 2
    assert counts(nlp.row_kind) == {
        "initial": nx,
        "dynamics": N_int * nx,  # continuity x_1^{l+1} = x_{N_l+1}^l (eq. 3.17)
        "collocation": N_int * N_l * nx,  # defects at N_l nodes per interval
        "path": n_path,
        "terminal": 1,
    }
    # per interval: x_1, N_l − 1 inner nodes and the end; then x_final; one input each
    assert counts(column_kinds(nlp)) == {
        "state": (N_int * (N_l + 1) + 1) * nx,
        "input": N_int * nu,
    }
    # the dynamics rows are exactly FATROP's x_{k+1} = Θ(x_k, w_k) rows
    layout = stage_layout(nlp)
    assert layout is not None
    np.testing.assert_array_equal(np.asarray(nlp.row_kind) == "dynamics", layout.row_dynamics)


def test_slack_column_of_a_softened_terminal_region() -> None:
    nlp = build("spacecraft", "ms_euler")
    kinds = column_kinds(nlp)
    assert get_model("spacecraft").problem.terminal_penalty is not None
    assert kinds[nlp.slack_var] == "slack" and counts(kinds)["slack"] == 1


def test_title_names_method_grid_and_nnz() -> None:
    nlp = build("pendulum1", "ms_euler")
    title = plot_jacobian_pattern(nlp, label="pendulum1").axes[0].get_title()
    # nnz = 67 counted by hand in test_ms_euler_nonzeros_counted_by_hand
    assert title.startswith("pendulum1, ms_euler: N_l = –, N_int = 9, nnz = 67 in ")
    assert "21 constraints × 29 variables" in title
    borders = ", ".join(f"{0.011 * k:.4g}" for k in range(10))
    assert f"borders {borders} s" in title.replace("\n", " ")

    star = build("spacecraft", "lgr_loc_star", n_nodes=3, n_intervals=2)
    title = plot_jacobian_pattern(star).axes[0].get_title()
    assert "lgr_loc_star: N_l = 3, N_int = 2, " in title and "borders 0, 0.5, 1 s" in title
    assert f"nnz = {jacobian_pattern(star).nnz} in" in title
    setup = get_model("spacecraft")
    glob = transcribe(
        setup.problem,
        Discretization(method="lgr", borders=(0, 1.0), control_period=setup.control_period),
    )
    assert "lgr: N_l = 8 in total, N_int = 1" in plot_jacobian_pattern(glob).axes[0].get_title()


def strip_heights(strip) -> dict[str, float]:
    """Total height of the strip's patches per colour."""
    out: dict[str, float] = {}
    for patch in strip.patches:
        ys = patch.get_path().transformed(patch.get_patch_transform()).vertices[:, 1]
        colour = to_hex(patch.get_facecolor())
        out[colour] = out.get(colour, 0.0) + float(ys.max() - ys.min())
    return out


def test_row_strip_and_legend_count_the_rows_of_each_kind() -> None:
    nlp, n_path = with_path_rows("pendulum1", 5)
    fig = plot_jacobian_pattern(nlp)
    ax = fig.axes[0]
    legend = [t.get_text() for t in ax.get_legend().get_texts()]
    expected = counts(nlp.row_kind)
    assert expected["path"] == n_path
    for kind, n in expected.items():
        assert f"{kind}: {n} row{'s' * (n != 1)}" in legend
    assert f"input: {3} columns" in legend and "4 stages" in legend
    # the strip left of the matrix: one band per row, coloured as in the legend
    (row_strip,) = [a for a in ax.child_axes if a.get_ylim() == ax.get_ylim()]
    handles = {
        h.get_label().split(":")[0]: to_hex(h.get_facecolor())
        for h in ax.get_legend().legend_handles
    }
    heights = strip_heights(row_strip)
    assert {kind: heights[handles[kind]] for kind in expected} == pytest.approx(expected)


def test_plot_into_given_axes_and_import_stays_light() -> None:
    from matplotlib.figure import Figure

    fig = Figure()
    ax = fig.add_subplot()
    assert plot_jacobian_pattern(build("pendulum1", "ms_euler"), ax=ax) is fig
    code = "import sys, ocptune.mpc, ocptune.mpc.sparsity; sys.exit('matplotlib' in sys.modules)"
    assert subprocess.run([sys.executable, "-c", code], check=False).returncode == 0


@pytest.mark.parametrize(
    ("model", "method", "grid"),
    [("pendulum1", "ms_euler", {}), ("spacecraft", "ms_rk4", {})],
)
def test_the_matrix_shades_state_and_input_columns(tmp_path, model, method, grid) -> None:
    """Every column is shaded in the colour of its kind, read from the saved figure's Axes
    patches; the kinds from the declared stage dimensions (nx states, then nu inputs: so
    shooting methods, whose FATROP stages hold the inputs and nothing else as nu)."""
    nlp = build(model, method, **grid)
    s = nlp.structure
    assert s is not None
    # the terminal stage has no input: a variable there is the terminal region's slack
    # (spacecraft's region is softened, test_slack_column_of_a_softened_terminal_region)
    kinds = [("state", "input")] * (s.N) + [("state", "slack")]
    expected = np.concatenate(
        [[a] * nx + [b] * nu for (a, b), nx, nu in zip(kinds, s.nx, s.nu, strict=True)]
    )
    assert expected.size == nlp.n_x and {"state", "input"} <= set(expected)
    path = tmp_path / "jac.png"
    fig = plot_jacobian_pattern(nlp, path, label=model)
    assert path.read_bytes().startswith(b"\x89PNG")
    ax = fig.axes[0]
    colour_of = {
        h.get_label().split(":")[0]: to_hex(h.get_facecolor())
        for h in ax.get_legend().legend_handles
    }
    assert colour_of["state"] != colour_of["input"]
    shaded = np.full(nlp.n_x, "", dtype=object)
    for patch in ax.patches:
        box = patch.get_path().transformed(patch.get_patch_transform()).get_extents()
        assert patch.get_alpha() is not None and 0 < patch.get_alpha() < 1  # behind the dots
        kind = next(k for k, c in colour_of.items() if c == to_hex(patch.get_facecolor()))
        columns = np.arange(nlp.n_x)
        inside = (columns > box.x0) & (columns < box.x1)
        assert not any(shaded[inside]), "a column shaded twice"
        shaded[inside] = kind
    assert shaded.tolist() == expected.tolist()
