"""The closed loop's hot path gives what the plain calls give, bit for bit.

``Solver.solve`` writes its parameters and warm start into the arrays its CasADi call is
bound to and keeps its outputs as views of one copy; the plants step through preallocated
buffers. Each is checked here against the straightforward computation through public
interfaces: ``Nlp.parameters``, ``Solver.shifted_guess`` (``scipy`` ``S @ x``),
``nlpsol`` called with ``DM`` arguments, fmpy's ``getReal``, the RK4 ``Function`` called
on numbers.
"""

from __future__ import annotations

import dataclasses

import casadi as ca
import numpy as np
import pytest

from ocptune.mpc import SolveResult, make_solver, transcribe
from ocptune.mpc.models import spacecraft
from ocptune.sim.fmu import FmuPlant
from ocptune.sim.fmu.plant import APPLIED, INPUTS, STATE_OUTPUTS
from ocptune.sim.plant import Rk4Plant
from ocptune.sim.runner import simulate
from ocptune.sim.scenario import ControllerConfig
from ocptune.sim.scenarios import get_scenario


@pytest.mark.parametrize(
    "config",
    [ControllerConfig(), ControllerConfig(borders=(0.0, 0.6, 2.1, 4.6))],
    ids=["baseline", "ms_star"],
)
def test_closed_loop_solves_equal_plain_nlpsol_calls(config: ControllerConfig) -> None:
    scenario = get_scenario("oos_hybrid", plant="fmu")
    nlp = transcribe(scenario.problem, config.discretization(scenario))
    solver = make_solver(nlp, config.solver, config.solver_options())
    real_solve, real_call = solver.solve, solver._call
    guesses: list[np.ndarray] = []
    checked = []

    def call(guess, *args, **kwargs):
        guesses.append(guess.copy())
        return real_call(guess, *args, **kwargs)

    def solve(x0, reference, *, warm_start=None, shift=None, t0=0.0, stage_params=None, **kw):
        res = real_solve(
            x0,
            reference,
            warm_start=warm_start,
            shift=shift,
            t0=t0,
            stage_params=stage_params,
            **kw,
        )
        p = nlp.parameters(x0, reference, t0=t0, stage_params=stage_params)
        if warm_start is None:
            guess = solver.initial_guess(x0)
        else:
            guess = solver.shifted_guess(warm_start, shift or scenario.control_period)
        raw = solver._fn(
            x0=ca.DM(guess),
            p=ca.DM(p),
            lbx=solver._lbx,
            ubx=solver._ubx,
            lbg=solver._lbg,
            ubg=solver._ubg,
        )
        stats = solver._fn.stats()
        assert res.p.tobytes() == p.tobytes()
        assert guesses[-1].tobytes() == guess.tobytes()
        assert res.x.tobytes() == np.asarray(raw["x"]).ravel().tobytes()
        assert res.g.tobytes() == np.asarray(raw["g"]).ravel().tobytes()
        assert res.lam_g.tobytes() == np.asarray(raw["lam_g"]).ravel().tobytes()
        assert res.lam_x.tobytes() == np.asarray(raw["lam_x"]).ravel().tobytes()
        assert res.objective == float(raw["f"])
        assert res.success == bool(stats["success"])
        assert res.iterations == min(int(stats["iter_count"]), solver.options.max_iter)
        np.testing.assert_array_equal(res.solution.borders, nlp.discretization.borders)
        checked.append(warm_start is not None)
        return res

    solver._call = call  # type: ignore[method-assign]
    solver.solve = solve  # type: ignore[method-assign]
    simulate(scenario, config, sim_time=2.0, solver=solver)
    assert len(checked) == 20 and sum(checked) == 19  # one cold start, then warm starts


def test_results_do_not_share_memory_with_the_solver() -> None:
    """Every result keeps its own copy: the next solve does not change the previous one."""
    scenario = get_scenario("pendulum1", n_runs=1)
    config = ControllerConfig()
    solver = make_solver(
        transcribe(scenario.problem, config.discretization(scenario)),
        config.solver,
        config.solver_options(),
    )
    x0 = np.asarray(scenario.initial_states[0], float)
    first = solver.solve(x0, scenario.reference)
    kept = {k: np.array(getattr(first, k)) for k in ("x", "p", "g", "lam_g", "lam_x")}
    second = solver.solve(0.5 * x0, scenario.reference, warm_start=first)
    assert not np.array_equal(second.x, first.x)
    for name, value in kept.items():
        np.testing.assert_array_equal(getattr(first, name), value)
    with pytest.raises(ValueError):  # the grid's borders are shared by results: read-only
        first.solution.borders[0] = 1.0


def test_results_built_without_init_equal_results_built_with_it() -> None:
    scenario = get_scenario("pendulum1", n_runs=1)
    config = ControllerConfig()
    solver = make_solver(
        transcribe(scenario.problem, config.discretization(scenario)),
        config.solver,
        config.solver_options(),
    )
    res = solver.solve(np.asarray(scenario.initial_states[0], float), scenario.reference)
    fields = {f.name: getattr(res, f.name) for f in dataclasses.fields(SolveResult)}
    again = SolveResult(**fields)
    for name in fields:
        assert getattr(again, name) is getattr(res, name)
    assert repr(again) == repr(res)
    assert res.max_constraint_violation == again.max_constraint_violation
    replaced = dataclasses.replace(res, success=False)
    assert replaced.success is False and replaced.x is res.x
    with pytest.raises(dataclasses.FrozenInstanceError):
        res.success = False  # type: ignore[misc]
    # a field left out (one added later with a default) goes through __init__
    del fields["g"]
    partial = SolveResult._of(**fields)
    assert partial.g.shape == (0,)


def test_rk4_plant_steps_as_its_function_called_on_numbers() -> None:
    model = spacecraft()
    plant = Rk4Plant(model.dynamics, substeps=10, normalize=slice(3, 7))
    x = np.zeros(13)
    x[0], x[3], x[10:13] = 0.3, 1.0, [0.05, -0.02, 0.03]
    rng = np.random.default_rng(1)
    plant.reset(x)
    for _ in range(30):
        u = rng.uniform(-1.0, 1.0, 6)
        expected = np.array(plant._step(x, u, 0.1).nonzeros())
        expected[3:7] = expected[3:7] / np.linalg.norm(expected[3:7])
        x = plant.step(u, 0.1)
        assert x.tobytes() == expected.tobytes()
        assert plant.state().tobytes() == x.tobytes()


def test_fmu_plant_reads_what_fmpy_reads() -> None:
    with FmuPlant() as plant:
        fmu = plant._fmu
        assert fmu is not None
        vr = plant._vr
        x0 = np.zeros(13)
        x0[0], x0[3] = 4.0, 1.0
        plant.reset(x0)
        np.testing.assert_array_equal(plant.state(), fmu.getReal([vr[n] for n in STATE_OUTPUTS]))
        rng = np.random.default_rng(2)
        for _ in range(20):
            u = rng.uniform(-0.5, 0.5, 6)
            x = plant.step(u, 0.1)
            assert fmu.getReal([vr[n] for n in INPUTS]) == u.tolist()
            assert x.tolist() == fmu.getReal([vr[n] for n in STATE_OUTPUTS])
            assert plant.applied_input().tolist() == fmu.getReal([vr[n] for n in APPLIED])
            assert plant.state().tolist() == x.tolist()
        # outputs read before a reset are not served after it
        plant.reset(x0)
        assert plant.state().tolist() == fmu.getReal([vr[n] for n in STATE_OUTPUTS])
        assert plant.applied_input().tolist() == [0.0] * 6
