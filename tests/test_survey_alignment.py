"""The open-loop alignment of seed 3.2.1 (``sim.survey.alignment``), checked from outside.

On a linear system ``ẋ = A x + B u`` the exact state under a piecewise-constant input is
known (matrix exponential), so the test recomputes every error ``e(N)`` of eq. 3.7 itself,
against an exact reference, and checks that :func:`align` stops at the first ``N`` that
meets the criterion.
"""

from __future__ import annotations

import csv

import casadi as ca
import numpy as np
import pytest
import scipy.linalg

from ocptune.mpc import Discretization, OcpProblem, SolverOptions, make_solver, transcribe
from ocptune.mpc.models import Model
from ocptune.sim.errors import InvalidScenarioError
from ocptune.sim.plant import Rk4Plant
from ocptune.sim.scenario import Scenario
from ocptune.sim.scenarios import get_scenario
from ocptune.sim.survey.alignment import (
    SEED_TABLE_3_3,
    SURVEY_METHODS,
    Alignment,
    SurveyConfig,
    align,
    discretization_for,
    overconstrained,
    parse_config,
    sample_terminal_region,
    write_alignment,
)

A = np.array([[0.0, 1.0], [2.0, -0.5]])  # unstable: eigenvalues 1.19 and −1.69
B = np.array([[0.0], [1.0]])
Q = np.diag([1.0, 0.5])
R = np.array([[0.2]])
TIGHT = SolverOptions(max_iter=3000, tol=1e-10, jit=False)


def linear_scenario() -> Scenario:
    """The LQ problem of ``tests/conftest.py`` with an input box and a terminal region."""
    P = scipy.linalg.solve_continuous_are(A, B, Q, R)
    x = ca.SX.sym("x", 2)
    u = ca.SX.sym("u", 1)
    f = ca.Function("f", [x, u], [ca.DM(A) @ x + ca.DM(B) @ u], ["x", "u"], ["xdot"])
    problem = OcpProblem(dynamics=f, Q=Q, R=R, P=P, terminal_alpha=1.0, u_min=-50.0, u_max=50.0)
    model = Model(name="linear", dynamics=f, state_names=("x1", "x2"), input_names=("u",))
    return Scenario(
        name="linear",
        description="linear test system",
        model=model,
        problem=problem,
        control_period=0.2,
        baseline_intervals=5,
        duration=1.0,
        initial_states=(np.zeros(2),),
        reference=lambda t: np.zeros((np.size(t), 2)),
        plant_factory=lambda: Rk4Plant(f),
    )


def exact_states(x0: np.ndarray, borders: np.ndarray, controls: np.ndarray) -> np.ndarray:
    """``x(t)`` at ``borders`` under the input ``controls[k]`` held on step k (exact)."""
    nx = A.shape[0]
    out = [np.asarray(x0, dtype=float)]
    for h, u in zip(np.diff(borders), controls, strict=False):
        M = np.zeros((nx + 1, nx + 1))
        M[:nx, :nx], M[:nx, nx:] = A * h, B @ np.atleast_2d(u).reshape(-1, 1) * h
        E = scipy.linalg.expm(M)
        out.append(E[:nx, :nx] @ out[-1] + E[:nx, nx])
    return np.array(out)


def solve(problem: OcpProblem, disc: Discretization, x0: np.ndarray):
    res = make_solver(transcribe(problem, disc), "ipopt", TIGHT).solve(x0, np.zeros(2))
    assert res.success, res.status
    return res.solution


N_INITIAL = 3
METHODS = ("trapezoidal", "hermite_simpson", "lgr", "lgl_loc")
#: "1006" (T 1 s, 5 MS steps of 0.2 s): every method grows; "0608": the trapezoidal count
#: lands inside the band of eq. 3.8 (e/e_MS = 1.094), the others below it
CASES = ("1006", "0608")


@pytest.fixture(
    scope="module",
    params=[("1006", True), ("0608", True), ("1006", False)],
    ids=["1006", "0608", "1006-untied"],
)
def case(request) -> tuple[SurveyConfig, list[Alignment], tuple, float]:
    """A configuration, what :func:`align` found, the exact reference of the test, and the
    control period of the aligned grids (Δt^MS with eq. 3.9, else the reference step)."""
    code, tied = request.param
    config = parse_config(code)
    sc = linear_scenario()
    rows = align(
        sc,
        config,
        ("ms_euler", "ms_rk4", *METHODS),
        n_initial=N_INITIAL,
        seed=3,
        max_nodes=30,
        mpc_constraint=tied,
    )
    x0s = sample_terminal_region(sc.problem, N_INITIAL, 3, np.zeros(2))
    n_ref = 10 * config.n_intervals
    disc = Discretization.uniform(
        "ms_rk4",
        horizon=config.horizon,
        n_intervals=n_ref,
        control_period=config.horizon / n_ref,
    )
    times = np.asarray(disc.borders)
    exact = []
    for x0 in x0s:
        sol = solve(sc.problem, disc, x0)
        exact.append(exact_states(x0, times, sol.control_values))
    period = config.control_period if tied else config.horizon / n_ref
    return config, rows, (x0s, times, exact), period


def error_of(disc: Discretization, reference) -> float:
    """Eq. 3.7 summed over the reference times, mean over the initial states."""
    x0s, times, exact = reference
    problem = linear_scenario().problem
    total = 0.0
    for x0, X_ref in zip(x0s, exact, strict=True):
        D = solve(problem, disc, x0).state_at(times) - X_ref
        total += float(np.einsum("ij,jk,ik->", D, Q, D))
    return total / len(x0s)


def test_reference_converges_to_the_exact_solution(case) -> None:
    """MS-RK4 with 10 (N^MS − 1) steps vs the matrix exponential under its own inputs."""
    config, _, (x0s, times, exact), _ = case
    sc = linear_scenario()
    disc = Discretization.uniform(
        "ms_rk4", horizon=config.horizon, n_intervals=times.size - 1, control_period=times[1]
    )
    for x0, X in zip(x0s, exact, strict=True):
        rk4 = solve(sc.problem, disc, x0).state_at(times)
        # RK4's local error (h |λ|)^5 / 120 per step with h |λ| <= 0.04: ~1e-9 relative
        assert np.max(np.abs(rk4 - X)) <= 1e-7 * max(1.0, np.max(np.abs(X)))


def test_align_stops_at_the_first_node_count_that_meets_the_criterion(case) -> None:
    config, found_rows, reference, period = case
    rows = {a.method: a for a in found_rows}
    ms = discretization_for("ms_euler", config, config.n_steps, period)
    e_ms = error_of(ms, reference)
    assert rows["ms_euler"].error == pytest.approx(e_ms, rel=1e-4)
    assert rows["ms_euler"].n_nodes == rows["ms_rk4"].n_nodes == config.n_steps
    for method in METHODS:
        found = rows[method]
        step = 2 if method == "lgl_loc" else 1
        start = {"trapezoidal": 2, "hermite_simpson": 2, "lgr": 1, "lgl_loc": 4}[method]
        for n in range(start, found.n_nodes, step):
            disc = discretization_for(method, config, n, period)
            try:
                e = error_of(disc, reference)
            except AssertionError:  # a coarse grid whose OCP does not solve: not met
                continue
            # no smaller N meets eq. 3.8, not even its upper side (and not borderline)
            assert e > 1.1 * e_ms * (1 + 1e-3), (method, n, e / e_ms)
        e = error_of(found.discretization, reference)
        assert found.error == pytest.approx(e, rel=1e-4)
        assert e <= 1.1 * e_ms, (method, found.n_nodes, e / e_ms)
        assert found.met == (abs(e - e_ms) / e_ms <= 0.1), (method, e / e_ms)
        assert found.n_nodes > start or config.code == "0608"  # the cases do grow


def test_both_sides_of_the_band_are_exercised() -> None:
    """One count inside the band of eq. 3.8 (met) and one below it (first N past e_MS)."""
    rows = [
        a
        for code in CASES
        for a in align(
            linear_scenario(), parse_config(code), METHODS[:2], n_initial=N_INITIAL, seed=3
        )
    ]
    assert any(a.met for a in rows)
    assert any(not a.met and a.error < 0.9 * a.ms_error for a in rows)


def test_local_methods_grow_every_interval_together(case) -> None:
    config, rows, _, _ = case
    lgl_loc = next(a for a in rows if a.method == "lgl_loc")
    d = lgl_loc.discretization
    assert d.borders == (0.0, config.horizon / 2, config.horizon)
    assert lgl_loc.n_nodes == 2 * d.n_nodes


def test_discretization_for_counts_nodes_as_the_seed() -> None:
    cfg = parse_config("0110")
    assert cfg.horizon == 0.1 and cfg.n_steps == 10 and cfg.n_intervals == 9
    assert cfg.control_period == pytest.approx(0.1 / 9)
    ms = discretization_for("ms_euler", cfg, 10, cfg.control_period)
    assert ms.n_intervals == 9
    tc = discretization_for("trapezoidal", cfg, 11, cfg.control_period)
    assert tc.n_intervals == 10
    lgr = discretization_for("lgr", cfg, 8, cfg.control_period)
    assert (lgr.n_intervals, lgr.n_nodes) == (1, 8)
    loc = discretization_for("lgr_loc", cfg, 12, cfg.control_period)
    assert (loc.borders, loc.n_nodes) == ((0.0, 0.05, 0.1), 6)
    with pytest.raises(InvalidScenarioError, match="even"):
        discretization_for("lgl_loc", cfg, 13, cfg.control_period)


def test_sample_terminal_region_is_uniform_in_the_ellipsoid() -> None:
    rng = np.random.default_rng(1)
    M = rng.standard_normal((3, 3))
    P = M @ M.T + 0.5 * np.eye(3)
    alpha, c = 0.7, np.array([1.0, -2.0, 0.5])
    x = ca.SX.sym("x", 3)
    u = ca.SX.sym("u", 1)
    f = ca.Function("f", [x, u], [ca.vertcat(x[1], x[2], u)])
    problem = OcpProblem(dynamics=f, Q=np.eye(3), R=np.eye(1), P=P, terminal_alpha=alpha)
    n = 20000
    X = sample_terminal_region(problem, n, 0, c)
    assert X.shape == (n, 3)
    level = np.einsum("ij,jk,ik->i", X - c, P, X - c)
    assert np.all(level <= alpha * (1 + 1e-12))
    # uniform: the half-radius ellipsoid holds 0.5^nx of the volume
    frac = np.mean(level <= alpha / 4)
    assert abs(frac - 0.125) <= 4 * np.sqrt(0.125 * 0.875 / n)
    # covariance of the uniform ellipsoid {z: zᵀ (P/alpha) z <= 1}: (P/alpha)^-1 / (nx + 2)
    cov = np.cov((X - c).T)
    expected = np.linalg.inv(P / alpha) / 5
    assert np.max(np.abs(cov - expected)) <= 0.05 * np.max(np.abs(expected))
    assert np.array_equal(X, sample_terminal_region(problem, n, 0, c))  # the seed decides


def test_sample_terminal_region_needs_a_region() -> None:
    problem = linear_scenario().problem
    free = OcpProblem(dynamics=problem.dynamics, Q=Q, R=R, P=problem.P)
    with pytest.raises(InvalidScenarioError, match="terminal_alpha"):
        sample_terminal_region(free, 3, 0, np.zeros(2))


@pytest.mark.parametrize(
    ("code", "match"),
    [
        ("011", "four digits"),
        ("01100", "four digits"),
        ("01a0", "four digits"),
        ("0010", "horizon"),
        ("0101", "at least 2"),
    ],
)
def test_parse_config_refuses_bad_codes(code: str, match: str) -> None:
    with pytest.raises(InvalidScenarioError, match=match):
        parse_config(code)


def test_seed_table_is_in_the_seed_column_order() -> None:
    assert tuple(SEED_TABLE_3_3["0110"]) == SURVEY_METHODS
    assert [SEED_TABLE_3_3[c]["lgr_loc"] for c in ("0110", "0330", "0550")] == [12, 22, 30]
    assert [SEED_TABLE_3_3[c]["hermite_simpson"] for c in ("0110", "0330", "0550")] == [6, 13, 21]


def _row(method: str, n: int, e: float, met: bool) -> Alignment:
    return Alignment(
        method=method,
        config="0110",
        n_nodes=n,
        discretization=discretization_for(method, parse_config("0110"), n, 0.011),
        error=e,
        ms_error=1.0,
        met=met,
    )


def test_write_alignment_outputs(tmp_path) -> None:
    rows = [
        _row("ms_euler", 10, 1.0, True),
        _row("lgr_loc", 12, 1.05, True),
        _row("hermite_simpson", 7, 0.8, False),
    ]
    paths = write_alignment(rows, tmp_path)
    assert [p.name for p in paths] == ["alignment.csv", "alignment.md"]
    with paths[0].open() as fh:
        table = list(csv.DictReader(fh))
    assert list(table[0]) == [
        "method",
        "config",
        "nodes_N",
        "intervals",
        "nodes_per_interval",
        "error_e",
        "ms_error_e_MS",
        "relative_difference",
        "met_eq_3_8",
        "rule",
        "seed_N",
    ]
    loc = table[1]
    assert (loc["nodes_N"], loc["intervals"], loc["nodes_per_interval"]) == ("12", "2", "6")
    assert float(loc["relative_difference"]) == pytest.approx(0.05)
    assert loc["seed_N"] == "12"
    assert table[2]["met_eq_3_8"] == "False"
    md = paths[1].read_text()
    assert "| config | N^MS | N^LGR-LOC | N^HS |" in md
    assert "| 0110 | 10 (seed 10) | 12 (seed 12) | 7 † (seed 6) |" in md


def test_pendulum1_two_methods_quick() -> None:
    """The real model, one configuration, two methods: 0.3 s (shared 2-core machine, 2026-12-15)."""
    rows = align(get_scenario("pendulum1"), parse_config("0110"), ("ms_euler", "lgr"), n_initial=2)
    assert [a.method for a in rows] == ["ms_euler", "lgr"]
    ms, lgr = rows
    assert ms.n_nodes == 10 and ms.met and np.isfinite(ms.error) and ms.error > 0
    assert lgr.error <= 1.1 * ms.error and 2 <= lgr.n_nodes < 10


def test_node_counts_with_more_equality_rows_than_variables_are_skipped_unsolved(capfd) -> None:
    """pendulum3, 0110: LGL-LOC's smallest count (2 nodes in each of 2 intervals) has more
    equality rows than variables; IPOPT cannot solve it and CasADi warns "NLP is
    overconstrained". The alignment skips it without a solve (no warning) and goes on."""
    scenario, cfg = get_scenario("pendulum3"), parse_config("0110")
    small = transcribe(scenario.problem, discretization_for("lgl_loc", cfg, 4, cfg.control_period))
    n_eq = int(np.sum(np.asarray(small.lbg) == np.asarray(small.ubg)))
    assert n_eq > small.n_x  # what CasADi's check compares
    assert overconstrained(small) == (n_eq, small.n_x)
    capfd.readouterr()
    (row,) = align(scenario, cfg, ("lgl_loc",), n_initial=1, max_nodes=6)
    err = capfd.readouterr().err
    assert "overconstrained" not in err, err
    assert row.n_nodes == 6 and np.isfinite(row.error)  # the next count was solved
