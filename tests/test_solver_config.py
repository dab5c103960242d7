"""A prebuilt solver belongs to one configuration; its grid caches stay bounded and exact."""

from __future__ import annotations

import dataclasses
import re

import numpy as np
import pytest

from ocptune.mpc import make_solver, transcribe
from ocptune.sim.errors import SimError, SolverMismatchError
from ocptune.sim.runner import simulate
from ocptune.sim.scenario import ControllerConfig, Scenario
from ocptune.sim.scenarios import get_scenario

#: 3 intervals over the pendulum's 0.099 s horizon; Δt = 0.011 s
BORDERS = (0.0, 0.022, 0.055, 0.099)
CONFIG = ControllerConfig(method="lgr_loc_star", n_nodes=2, borders=BORDERS)


@pytest.fixture(scope="module")
def scenario() -> Scenario:
    return get_scenario("pendulum1", n_runs=1)


def _build(scenario: Scenario, config: ControllerConfig, **option_changes):
    options = dataclasses.replace(config.solver_options(), **option_changes)
    nlp = transcribe(scenario.problem, config.discretization(scenario))
    return make_solver(nlp, config.solver, options)


@pytest.fixture(scope="module")
def solver(scenario):
    return _build(scenario, CONFIG)


@pytest.mark.parametrize(
    ("config", "message"),
    [
        (
            ControllerConfig(method="ms_euler", borders=BORDERS),
            "solver was built for method lgr_loc_star, config asks ms_euler",
        ),
        (
            dataclasses.replace(CONFIG, n_nodes=3),
            "solver was built for n_nodes=2, config asks n_nodes=3",
        ),
        (
            dataclasses.replace(CONFIG, solver="ipopt"),
            "solver was built as fatrop, config asks ipopt",
        ),
        (dataclasses.replace(CONFIG, max_iter=16), "max_iter=15, config asks max_iter=16"),
        (dataclasses.replace(CONFIG, tol=1e-5), "tol=0.0001, config asks tol=1e-05"),
        (dataclasses.replace(CONFIG, mu_init=0.1), "mu_init=0.001, config asks mu_init=0.1"),
        (
            dataclasses.replace(CONFIG, bound_push=None),
            "bound_push=1e-06, config asks bound_push=None",
        ),
        (dataclasses.replace(CONFIG, qpsol="osqp"), "qpsol='qrqp', config asks qpsol='osqp'"),
        (dataclasses.replace(CONFIG, jit=False), "jit='auto', config asks jit=False"),
    ],
    ids=["method", "n_nodes", "solver", "max_iter", "tol", "mu_init", "bound_push", "qpsol", "jit"],
)
def test_a_solver_of_another_configuration_is_refused(scenario, solver, config, message) -> None:
    with pytest.raises(SolverMismatchError, match=re.escape(message)) as info:
        simulate(scenario, config, sim_time=0.011, solver=solver)
    assert isinstance(info.value, SimError) and isinstance(info.value, ValueError)


def test_a_solver_with_extra_plugin_options_is_refused(scenario) -> None:
    solver = _build(scenario, CONFIG, plugin_options={"fatrop": {"print_level": 0}})
    with pytest.raises(SolverMismatchError, match="plugin_options="):
        simulate(scenario, CONFIG, sim_time=0.011, solver=solver)


def test_a_solver_of_another_problem_or_period_is_refused(scenario, solver) -> None:
    # an equal-looking scenario built again holds another problem object
    other = get_scenario("pendulum1", n_runs=1)
    with pytest.raises(SolverMismatchError, match="another OcpProblem object"):
        simulate(other, CONFIG, sim_time=0.011, solver=solver)
    slower = dataclasses.replace(scenario, control_period=0.02)
    with pytest.raises(SolverMismatchError, match=re.escape("control period 0.011 s, scenario")):
        simulate(slower, CONFIG, sim_time=0.02, solver=solver)


def test_every_difference_is_named_at_once(scenario, solver) -> None:
    config = dataclasses.replace(CONFIG, solver="ipopt", max_iter=3)
    with pytest.raises(SolverMismatchError) as info:
        simulate(scenario, config, sim_time=0.011, solver=solver)
    text = str(info.value)
    assert "config asks ipopt" in text and "config asks max_iter=3" in text


def test_the_default_n_nodes_is_the_effective_one(scenario) -> None:
    # N_l = None means the method's default (2 for lgr_loc_star): the same configuration
    solver = _build(scenario, dataclasses.replace(CONFIG, n_nodes=None))
    simulate(scenario, CONFIG, sim_time=0.022, solver=solver)


def test_same_configuration_on_new_borders_is_accepted_and_exact(scenario, solver) -> None:
    # the tuner's reuse: one solver, every grid of the same structure
    for borders in [(0.0, 0.03, 0.06, 0.12), (0.0, 0.011, 0.05, 0.08)]:
        config = dataclasses.replace(CONFIG, borders=borders)
        reused = simulate(scenario, config, sim_time=0.2, solver=solver)
        fresh = simulate(scenario, config, sim_time=0.2)
        np.testing.assert_allclose(reused.runs[0].x, fresh.runs[0].x, rtol=0, atol=1e-12)
        assert reused.closed_loop_cost == pytest.approx(fresh.closed_loop_cost, rel=1e-12)


def test_grid_caches_stay_bounded_and_exact_over_many_grids(scenario) -> None:
    solver = _build(scenario, CONFIG)
    nlp = solver.nlp
    x0 = np.asarray(scenario.initial_states[0])
    ref = scenario.reference
    rng = np.random.default_rng(7)
    grids = []
    for _ in range(200):
        t1 = rng.uniform(0.012, 0.04)
        t2 = t1 + rng.uniform(0.01, 0.05)
        grids.append((0.0, t1, t2, t2 + rng.uniform(0.01, 0.05)))
    first = {}
    previous = None
    maxsize = solver.cache_info()["maxsize"]
    for i, b in enumerate(grids):
        res = solver.solve(x0, ref, borders=b, warm_start=previous, shift=0.011)
        info = solver.cache_info()
        assert info["grids"] <= maxsize and info["shifts"] <= maxsize, (i, info)
        # parameters on a freshly cached grid are those the NLP assembles itself
        np.testing.assert_array_equal(res.p, nlp.parameters(x0, ref, borders=np.asarray(b)))
        if i < 3:
            first[b] = res
        previous = res
    assert solver.cache_info()["grids"] == maxsize
    # the first grids were evicted long ago; solving on them again rebuilds the same entries
    for b, res in first.items():
        again = solver.solve(x0, ref, borders=b)
        hit = solver.solve(x0, ref, borders=b)  # now from the cache
        for r in (again, hit):
            np.testing.assert_array_equal(r.p, res.p)
            np.testing.assert_array_equal(r.p, nlp.parameters(x0, ref, borders=np.asarray(b)))
        np.testing.assert_array_equal(again.x, hit.x)
        # and the cached sparse shift map is the NLP's own dense one
        guess = solver.shifted_guess(res, 0.011, b)
        np.testing.assert_allclose(guess, nlp.shift_matrix(0.011, b) @ res.x, rtol=0, atol=1e-15)
