"""The four classes of a solve (``sim.runner.OUTCOMES``) partition the steps, and the
real-time figures are read against the control period.

A pendulum3 closed loop with IPOPT capped at 2 iterations has converged, iteration-limit
and failed solves (seed ch. 3 set-up; the cap makes the solver stop early on purpose).
"""

from __future__ import annotations

import numpy as np
import pytest

from ocptune.sim import runner
from ocptune.sim.scenario import ControllerConfig
from ocptune.sim.scenarios import get_scenario


@pytest.fixture(scope="module")
def capped() -> runner.ClosedLoopResult:
    scenario = get_scenario("pendulum3", n_runs=1)
    config = ControllerConfig(method="ms_euler", solver="ipopt", max_iter=2)
    return runner.simulate(scenario, config, sim_time=1.0, predictions=(0, 40))


def test_the_classes_partition_the_steps_and_fallbacks_are_previous_plan_and_failed(capped) -> None:
    s = capped.summary()
    counts = s["outcomes"]
    assert list(counts) == list(runner.OUTCOMES)
    assert sum(counts.values()) == s["n_steps"]
    assert counts["converged"] == int(sum(np.sum(r.success) for r in capped.runs))
    assert counts["iteration_limit"] > 0 and counts["previous_plan"] + counts["failed"] > 0
    assert s["fallbacks"] == counts["previous_plan"] + counts["failed"]
    assert s["not_converged"] == s["n_steps"] - counts["converged"]


def test_iterations_are_on_the_scale_of_max_iter() -> None:
    """FATROP counts max_iter + 1 at its cap; reported, it is max_iter and limit reached."""
    scenario = get_scenario("pendulum3", n_runs=1)
    res = runner.simulate(
        scenario, ControllerConfig(solver="fatrop", max_iter=1, tol=1e-12), sim_time=0.2
    )
    r = res.runs[0]
    assert r.iterations.max() == 1
    assert res.summary()["outcomes"]["converged"] < r.t.size


def test_real_time_figures_against_the_control_period(capped) -> None:
    rt = capped.summary()["real_time"]
    dt = get_scenario("pendulum3", n_runs=1).control_period
    assert rt["period_s"] == dt
    wall = np.concatenate([r.solve_wall for r in capped.runs])
    assert rt["overruns"] == int(np.sum(wall > dt))
    warm = np.concatenate([r.solve_wall[1:] for r in capped.runs])
    assert rt["q95_over_period"] == pytest.approx(np.quantile(warm, 0.95) / dt)


def test_predictions_start_at_their_step_from_the_measured_state(capped) -> None:
    r = capped.runs[0]
    dt = get_scenario("pendulum3", n_runs=1).control_period
    assert sorted(r.predictions) == [0, 40]
    for k, p in r.predictions.items():
        assert p["t"][0] == pytest.approx(k * dt)
        # the plan's first state is the measured one (the initial-value constraint)
        np.testing.assert_allclose(p["x"][0], r.x[k], atol=1e-6)
        assert p["x"].shape == (p["t"].size, r.x.shape[1])
    with pytest.raises(ValueError, match=r"control steps in 0\.\.8 \(the run has 9 steps"):
        runner.simulate(get_scenario("pendulum3", n_runs=1), sim_time=0.1, predictions=(10,))
