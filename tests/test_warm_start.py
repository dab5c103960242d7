"""The closed loop warm-starts only from a sound plan, shifted onto the new horizon.

Sound: converged, or stopped by the iteration cap with finite values (sim/runner.py).
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np
import pytest

from ocptune.mpc import make_solver, transcribe
from ocptune.sim.runner import USABLE_VIOLATION, simulate
from ocptune.sim.scenario import ControllerConfig, Scenario
from ocptune.sim.scenarios import get_scenario


@dataclasses.dataclass
class Call:
    warm_start: Any
    shift: float | None
    guess: np.ndarray
    result: Any


def _recorded_run(
    scenario: Scenario, config: ControllerConfig, fail_at=(), sim_time=0.3, limit=False
):
    """Run the loop on a real solver that records every solve; the solves at the steps in
    ``fail_at`` are reported as failed (``limit``: at the iteration cap), with a finite
    iterate far from the solution."""
    nlp = transcribe(scenario.problem, config.discretization(scenario))
    solver = make_solver(nlp, config.solver, config.solver_options())
    calls: list[Call] = []
    guesses: list[np.ndarray] = []
    real_solve, real_call = solver.solve, solver._call

    def call(guess, *args, **kwargs):
        guesses.append(guess.copy())
        return real_call(guess, *args, **kwargs)

    def solve(x0, reference, *, warm_start=None, shift=None, **kwargs):
        res = real_solve(x0, reference, warm_start=warm_start, shift=shift, **kwargs)
        if len(calls) in fail_at:
            res = dataclasses.replace(
                res,
                success=False,
                iteration_limit=limit,
                status="forced",
                x=res.x + 0.5,
                g=res.g + 1.0,
            )
        calls.append(Call(warm_start, shift, guesses[-1], res))
        return res

    solver._call = call  # type: ignore[method-assign]
    solver.solve = solve  # type: ignore[method-assign]
    result = simulate(scenario, config, sim_time=sim_time, solver=solver)
    return solver, calls, result.runs[0]


@pytest.fixture(scope="module")
def pendulum1() -> Scenario:
    return get_scenario("pendulum1", n_runs=1)


def test_after_a_failure_the_last_good_plan_is_shifted_in(pendulum1) -> None:
    dt = pendulum1.control_period
    solver, calls, run = _recorded_run(pendulum1, ControllerConfig(), fail_at={3, 4})
    assert run.fallback[3:5] == ("previous_plan", "previous_plan")
    good = calls[2].result
    for k, periods in ((4, 2), (5, 3)):
        assert calls[k].warm_start is good, k
        assert calls[k].shift == periods * dt
        # the guess is the good plan moved (k - 2) Δt ahead, not the failed iterate
        S = solver.nlp.shift_matrix(periods * dt)
        np.testing.assert_allclose(calls[k].guess, S @ good.x, rtol=0, atol=1e-14)
    # a converged solve is the warm start of the next one again, one period ahead
    assert calls[6].warm_start is calls[5].result and calls[6].shift == dt
    np.testing.assert_allclose(
        calls[6].guess, solver.nlp.shift_matrix(dt) @ calls[5].result.x, rtol=0, atol=1e-14
    )


def test_cold_start_once_the_good_plan_is_used_up(pendulum1) -> None:
    dt = pendulum1.control_period
    horizon = ControllerConfig().discretization(pendulum1).horizon  # 9 Δt
    solver, calls, run = _recorded_run(pendulum1, ControllerConfig(), fail_at=set(range(3, 15)))
    for k in range(3, 16):
        shift = (k - 2) * dt
        if abs(shift - horizon) < 1e-9:
            continue  # the plan's end: either start is defensible
        if shift < horizon:
            assert calls[k].warm_start is calls[2].result and calls[k].shift == shift, k
        else:
            assert calls[k].warm_start is None, k
            np.testing.assert_array_equal(calls[k].guess, solver.initial_guess(run.x[k]))
    assert calls[16].warm_start is calls[15].result


def test_an_iterate_stopped_by_the_cap_seeds_the_next_solve(pendulum1) -> None:
    # its constraint violation is far too large to apply its input, but it is progress
    dt = pendulum1.control_period
    solver, calls, run = _recorded_run(pendulum1, ControllerConfig(), fail_at={3}, limit=True)
    assert calls[3].result.max_constraint_violation > USABLE_VIOLATION
    assert run.fallback[3] == "previous_plan"  # not applied
    assert calls[4].warm_start is calls[3].result and calls[4].shift == dt
    np.testing.assert_allclose(
        calls[4].guess, solver.nlp.shift_matrix(dt) @ calls[3].result.x, rtol=0, atol=1e-14
    )


def _sound(res: Any) -> bool:
    return bool(res.success or (res.iteration_limit and np.all(np.isfinite(res.x))))


def test_real_failures_never_seed_the_next_solve() -> None:
    # IPOPT stopped after one iteration fails on the 3-joint pendulum at many steps, some
    # with an iterate whose input is not applied (fallback "iterate")
    scenario = get_scenario("pendulum3", n_runs=1)
    config = ControllerConfig(solver="ipopt", max_iter=1)
    dt = scenario.control_period
    horizon = config.discretization(scenario).horizon
    _, calls, run = _recorded_run(scenario, config)
    failed = [k for k, note in enumerate(run.fallback) if note == "iterate"]
    assert len(failed) >= 5 and failed[0] + 1 < len(calls)
    for k, c in enumerate(calls):
        usable = [j for j in range(k) if _sound(calls[j].result)]
        if not usable or (k - usable[-1]) * dt >= horizon:
            assert c.warm_start is None, k
        else:
            j = usable[-1]
            assert c.warm_start is calls[j].result and c.shift == (k - j) * dt, k
