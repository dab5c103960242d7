"""LGR-LOC* with condensed stages is the same NLP optimum as the expanded form.

Condensed, the collocation equations of every interval are solved for its interior and end
states inside the NLP functions (Newton, derivatives by the implicit function theorem), so
the NLP has shooting's variables. Checked from outside: both forms are solved to a tight
tolerance by FATROP and by IPOPT and must give the same first input and objective; the
continuous trajectories, path-constraint values and warm starts are compared between them.
"""

from __future__ import annotations

import dataclasses
from functools import cache

import casadi as ca
import numpy as np
import pytest

from ocptune.mpc import (
    TRANSCRIPTIONS,
    Discretization,
    InvalidDiscretizationError,
    Nlp,
    SolveResult,
    SolverOptions,
    make_solver,
    sparsity_summary,
    transcribe,
)
from ocptune.mpc.collocation import scheme
from ocptune.mpc.models.registry import get_model
from ocptune.mpc.sparsity import column_kinds, plot_jacobian_pattern
from ocptune.mpc.transcription import check_grid
from ocptune.sim.scenarios import get_scenario

TIGHT = SolverOptions(tol=1e-10, max_iter=500)

# interval lengths in control periods: one to four intervals, uniform and not
LENGTHS = [(8.0,), (4.0, 6.0), (1.0, 2.5, 6.5), (2.0, 3.0, 2.0, 3.0)]


@cache
def _setup(model: str):  # type: ignore[no-untyped-def]
    return get_model(model)


def _disc(model: str, n_nodes: int, lengths: tuple[float, ...], form: str) -> Discretization:
    dt = _setup(model).control_period
    borders = tuple(np.concatenate(([0.0], np.cumsum(lengths) * dt)).tolist())
    return Discretization(
        method="lgr_loc_star", borders=borders, control_period=dt, n_nodes=n_nodes, stage_form=form
    )


@cache
def _nlp(model: str, n_nodes: int, lengths: tuple[float, ...], form: str) -> Nlp:
    return transcribe(_setup(model).problem, _disc(model, n_nodes, lengths, form))


@cache
def _solve(model: str, n_nodes: int, lengths: tuple[float, ...], form: str, solver: str):  # type: ignore[no-untyped-def]
    s = _setup(model)
    res = make_solver(_nlp(model, n_nodes, lengths, form), solver, TIGHT).solve(s.x0, s.reference)
    assert res.success, (model, n_nodes, lengths, form, solver, res.status)
    return res


CASES = [
    (model, n, lengths)
    for model in ("spacecraft", "pendulum1", "pendulum3")
    for n in (2, 3, 4)
    for lengths in LENGTHS
]


@pytest.mark.parametrize("solver", ["fatrop", "ipopt"])
@pytest.mark.parametrize(("model", "n_nodes", "lengths"), CASES)
def test_condensed_and_expanded_have_the_same_optimum(
    model: str, n_nodes: int, lengths: tuple[float, ...], solver: str
) -> None:
    exp = _solve(model, n_nodes, lengths, "expanded", solver)
    con = _solve(model, n_nodes, lengths, "condensed", solver)
    np.testing.assert_allclose(con.u0, exp.u0, rtol=0, atol=1e-8)
    assert con.objective == pytest.approx(exp.objective, rel=1e-8, abs=1e-10)


@pytest.mark.parametrize("n_nodes", [1, 2, 3, 4])
def test_fatrop_sees_shooting_stages_on_the_spacecraft(n_nodes: int) -> None:
    nlp = _nlp("spacecraft", n_nodes, (1.0, 2.5, 6.5), "condensed")
    s = nlp.structure
    assert s is not None and s.N == 3
    assert s.nx == (13, 13, 13, 13)
    assert s.nu == (6, 6, 6, 1)  # the terminal slack lives in the last stage
    solver = make_solver(nlp, "fatrop", TIGHT)  # raises StructureMismatchError otherwise
    assert solver.detected_structure == s
    # the same as multiple shooting on the same borders
    ms = transcribe(
        _setup("spacecraft").problem,
        dataclasses.replace(
            _disc("spacecraft", n_nodes, (1.0, 2.5, 6.5), "expanded"),
            method="ms_euler",
            n_nodes=None,
        ),
    )
    assert ms.structure == s


@pytest.mark.parametrize("model", ["spacecraft", "pendulum3"])
def test_the_continuous_prediction_uses_the_implicit_interior_states(model: str) -> None:
    exp = _solve(model, 3, (1.0, 2.5, 6.5), "expanded", "ipopt")
    con = _solve(model, 3, (1.0, 2.5, 6.5), "condensed", "ipopt")
    T = float(exp.solution.borders[-1])
    t = np.linspace(0.0, T, 97)
    np.testing.assert_allclose(con.solution.state_at(t), exp.solution.state_at(t), atol=1e-7)
    np.testing.assert_allclose(con.solution.control_at(t), exp.solution.control_at(t), atol=1e-7)
    np.testing.assert_allclose(con.solution.point_times, exp.solution.point_times)
    np.testing.assert_allclose(con.solution.states, exp.solution.states, atol=1e-7)
    np.testing.assert_allclose(con.solution.final_state, exp.solution.final_state, atol=1e-7)
    # the interior states are not decision variables: NLP is shooting-sized
    nx, nu = _setup(model).problem.nx, _setup(model).problem.nu
    slack = int(con.solution.nlp.slack_var is not None)
    assert con.solution.nlp.n_x == 4 * nx + 3 * nu + slack


def _path_values(res: SolveResult) -> np.ndarray:
    nlp = res.solution.nlp
    rows = np.array(nlp.row_kind) == "path"
    return res.g[rows]


@pytest.mark.parametrize("n_nodes", [2, 4])
def test_the_field_of_view_is_evaluated_where_the_expanded_form_evaluates_it(n_nodes: int) -> None:
    sc = get_scenario("oos_tracking", plant="rk4")
    x0 = _setup("spacecraft").x0
    ref = _setup("spacecraft").reference
    target = np.array([2.0, 0.3, -0.2])
    out = {}
    for form in ("expanded", "condensed"):
        disc = Discretization(
            method="lgr_loc_star",
            borders=(0.0, 0.2, 0.45, 1.0),
            control_period=0.1,
            n_nodes=n_nodes,
            stage_form=form,
        )
        nlp = transcribe(sc.problem, disc)
        res = make_solver(nlp, "fatrop", TIGHT).solve(x0, ref, stage_params=target)
        assert res.success, res.status
        out[form] = res
    e, c = out["expanded"], out["condensed"]
    assert _path_values(c).size == _path_values(e).size == 5 * 4
    np.testing.assert_allclose(_path_values(c), _path_values(e), atol=1e-7)
    np.testing.assert_allclose(c.u0, e.u0, atol=1e-8)


def test_a_warm_start_shifted_on_the_condensed_plan_reaches_the_same_optimum() -> None:
    s = _setup("spacecraft")
    nlp = _nlp("spacecraft", 2, (1.0, 2.5, 6.5), "condensed")
    np.testing.assert_array_equal(nlp.shift_matrix(0.0), np.eye(nlp.n_x))
    solver = make_solver(nlp, "fatrop", TIGHT)
    first = solver.solve(s.x0, s.reference)
    x1 = first.solution.state_at(np.array([s.control_period]))[0]
    guess = solver.shifted_guess(first, s.control_period)
    # the shifted stage states lie on the previous plan, linearly between its stage states
    var = nlp.point_var[nlp.point_var >= 0]
    assert np.all(np.isfinite(guess))
    np.testing.assert_allclose(guess[var[0] : var[0] + 13], x1, atol=5e-3)
    warm = solver.solve(x1, s.reference, warm_start=guess)
    cold = solver.solve(x1, s.reference)
    assert warm.success and cold.success
    np.testing.assert_allclose(warm.u0, cold.u0, atol=1e-8)
    assert warm.iterations <= cold.iterations


def test_the_sparsity_plot_names_the_condensed_blocks(tmp_path) -> None:  # type: ignore[no-untyped-def]
    nlp = _nlp("spacecraft", 3, (1.0, 2.5, 6.5), "condensed")
    summary = sparsity_summary(nlp)
    assert summary["rows"] == {"initial": 13, "dynamics": 39, "terminal": 1}
    assert summary["columns"] == {"state": 52, "input": 18, "slack": 1}
    assert set(column_kinds(nlp)) == {"state", "input", "slack"}
    plot_jacobian_pattern(nlp, tmp_path / "condensed.png")
    assert (tmp_path / "condensed.png").stat().st_size > 0


def test_state_bounds_of_the_interior_states_become_path_rows() -> None:
    s = _setup("pendulum1")
    # unbounded, the rate peaks at 0.0105 rad/s on this grid: the bound is active
    bounded = dataclasses.replace(s.problem, x_min=[-np.inf, -0.006], x_max=[np.inf, 0.006])
    out = {}
    for form in ("expanded", "condensed"):
        disc = _disc("pendulum1", 3, (4.0, 6.0), form)
        res = make_solver(transcribe(bounded, disc), "ipopt", TIGHT).solve(s.x0, s.reference)
        assert res.success
        out[form] = res
    con = out["condensed"].solution.nlp
    # 2 intervals × 3 states (2 interior + end) × 1 bounded component
    assert list(con.row_kind).count("path") == 6
    np.testing.assert_allclose(out["condensed"].u0, out["expanded"].u0, atol=1e-8)
    for res in out.values():  # interior states included: the condensed ones are expressions
        assert np.max(np.abs(res.solution.states[:, 1])) == pytest.approx(0.006, abs=1e-7)


def test_the_stage_form_is_checked_in_words() -> None:
    with pytest.raises(InvalidDiscretizationError, match=r"'expanded', 'condensed'.*'dense'"):
        Discretization(
            method="lgr_loc_star", borders=(0, 1), control_period=0.1, stage_form="dense"
        )
    with pytest.raises(
        InvalidDiscretizationError, match=r"does not apply to lgr_loc,.*lgr_loc_star"
    ):
        check_grid("lgr_loc", stage_form="condensed")
    disc = Discretization(
        method="ms_euler", borders=(0, 1), control_period=0.1, stage_form="condensed"
    )
    with pytest.raises(InvalidDiscretizationError, match="stage_form=condensed"):
        transcribe(_setup("pendulum1").problem, disc)
    takes = [m for m, i in TRANSCRIPTIONS.items() if "condensed" in i.stage_forms]
    assert takes == ["lgr_loc_star"]
    assert TRANSCRIPTIONS["lgr_loc_star"].as_dict()["stage_forms"] == ["expanded", "condensed"]


def _poles(n_nodes: int) -> np.ndarray:
    """``hλ`` at which one interval's collocation equations for ``ẋ = λx`` are singular.

    The Jacobian of ``D [x_1; z] − (hλ/2) [x_1; z_1..z_{N_l−1}]`` in ``z`` is
    ``D[:, 1:] − (hλ/2) E`` (E the shift): singular at the generalised eigenvalues.
    """
    import scipy.linalg

    D = np.asarray(scheme("lgr", n_nodes).D)
    E = np.eye(n_nodes, k=-1)
    mu = scipy.linalg.eigvals(D[:, 1:], E)
    return 2.0 * mu[np.isfinite(mu)]


def test_the_condensed_form_needs_a_regular_interval_solve() -> None:
    # pendulum3's fastest unstable mode is λ = 51 /s at the upright equilibrium; one
    # 0.11 s interval with N_l = 4 puts hλ = 5.6 next to the real pole 5.65 of the
    # collocation equations: the interval has no (well-conditioned) solution, Newton fails
    # and the condensed NLP cannot be evaluated, while the expanded NLP is solved
    s = _setup("pendulum3")
    x = ca.SX.sym("x", 6)
    u = ca.SX.sym("u", 3)
    A = ca.Function("A", [x, u], [ca.jacobian(s.problem.dynamics(x, u), x)])
    lam = float(np.max(np.real(np.linalg.eigvals(np.asarray(A(s.x0, np.zeros(3)))))))
    assert lam == pytest.approx(51.0, abs=0.5)
    h = 10 * s.control_period
    real_poles = [float(z.real) for z in _poles(4) if abs(z.imag) < 1e-9]
    assert min(abs(h * lam - z) for z in real_poles) < 0.1
    exp = make_solver(_nlp("pendulum3", 4, (10.0,), "expanded"), "ipopt", TIGHT)
    assert exp.solve(s.x0, s.reference).success
    con = make_solver(_nlp("pendulum3", 4, (10.0,), "condensed"), "ipopt", TIGHT)
    with pytest.raises(RuntimeError, match="rootfinder process failed"):
        con.solve(s.x0, s.reference)


def test_the_poles_are_those_of_the_stability_function() -> None:
    # N_l = 2: R(z) = (1 + 2z/3 + z²/6) / (1 − z/3) (tests/test_stability.py): pole z = 3
    np.testing.assert_allclose(_poles(2), [3.0])


@pytest.mark.parametrize("n_nodes", [2, 3, 4])
def test_the_continuity_rows_keep_fatrops_exact_identity_at_any_point(n_nodes: int) -> None:
    # FATROP stops ("gap-closing constraints must be like this") unless every ∂g/∂x_{k+1}
    # entry of a dynamics row is exactly 1.0, at every iterate; with the rootfinder's
    # default QR solve 17-118 of them were off by an ulp at such points
    from ocptune.mpc.sparsity import stage_layout

    s = _setup("spacecraft")
    nlp = _nlp("spacecraft", n_nodes, (1.0, 2.5, 6.5), "condensed")
    jac = ca.Function("jac_g", [nlp.x, nlp.p], [ca.jacobian(nlp.g, nlp.x)])
    layout = stage_layout(nlp)
    assert layout is not None
    rows = np.flatnonzero(layout.row_dynamics)
    cols = np.concatenate(
        [np.flatnonzero((layout.col_stage == k + 1) & layout.col_state) for k in range(3)]
    )
    guess = make_solver(nlp, "ipopt", TIGHT).initial_guess(s.x0)
    p = nlp.parameters(s.x0, s.reference)
    rng = np.random.default_rng(1)
    for _ in range(10):
        J = np.asarray(ca.densify(jac(guess + 0.05 * rng.standard_normal(nlp.n_x), p)))
        np.testing.assert_array_equal(J[rows, cols], 1.0)
