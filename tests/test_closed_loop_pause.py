"""A closed loop that pauses (:class:`sim.runner.ClosedLoop`) is the uninterrupted one.

The truth is :func:`simulate`: paused at any time and finished, the loop must make the same
steps bit for bit (the plant, the warm start and the records stay alive in between), and
the result at the pause must be that of a simulation as long as the pause.
"""

from __future__ import annotations

import dataclasses
import warnings
from contextlib import contextmanager

import numpy as np
import pytest

from ocptune.sim.errors import InvalidScenarioError
from ocptune.sim.runner import ClosedLoop, StopRule, simulate
from ocptune.sim.scenario import ControllerConfig
from ocptune.sim.scenarios import get_scenario

# pendulum3 with IPOPT capped at one iteration: most solves fail, so the fallbacks' state
# (the last converged plan, the warm start) must survive a pause too
FAILING = ControllerConfig(solver="ipopt", max_iter=1)
MS = ControllerConfig(max_iter=15)


def _assert_same_runs(a, b) -> None:
    assert len(a.runs) == len(b.runs)
    for ra, rb in zip(a.runs, b.runs, strict=True):
        np.testing.assert_array_equal(ra.x, rb.x)
        np.testing.assert_array_equal(ra.u, rb.u)
        np.testing.assert_array_equal(ra.u_requested, rb.u_requested)
        np.testing.assert_array_equal(ra.iterations, rb.iterations)
        np.testing.assert_array_equal(ra.stage_cost, rb.stage_cost)
        assert ra.status == rb.status and ra.fallback == rb.fallback
        for name in ra.checks:
            np.testing.assert_array_equal(ra.checks[name], rb.checks[name])
    assert a.closed_loop_cost == b.closed_loop_cost
    assert a.outcome_counts() == b.outcome_counts()


@pytest.fixture(scope="module")
def pendulum3():
    return get_scenario("pendulum3")


def _counting(scenario):
    """``scenario`` with a plant factory that counts the plants it opens and closes."""
    counts = {"opened": 0, "open": 0}

    @contextmanager
    def factory():
        counts["opened"] += 1
        counts["open"] += 1
        try:
            with scenario.plant_factory() as plant:
                yield plant
        finally:
            counts["open"] -= 1

    return dataclasses.replace(scenario, plant_factory=factory), counts


@pytest.mark.parametrize("config", [MS, FAILING], ids=["fatrop", "ipopt-failing"])
def test_a_paused_loop_finishes_as_the_uninterrupted_one(pendulum3, config) -> None:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        whole = simulate(pendulum3, config)
        scenario, counts = _counting(pendulum3)
        with ClosedLoop(scenario, config) as loop:
            short = loop.run_until(0.5)
            assert counts["open"] == 3  # each of the 3 paused runs holds its own plant
            again = loop.run_until(0.3)  # earlier than the pause: nothing more is run
            middle = loop.run_until(1.2)
            finished = loop.finish()
            assert loop.done
        assert counts["open"] == 0
        shorter = simulate(pendulum3, config, sim_time=0.5)
    _assert_same_runs(finished, whole)
    # the result at a pause is a simulation that long
    _assert_same_runs(short, shorter)
    _assert_same_runs(again, short)
    k = round(1.2 / pendulum3.control_period)
    assert [r.t.size for r in middle.runs] == [k] * 3
    for cut, run in zip(middle.runs, whole.runs, strict=True):
        np.testing.assert_array_equal(cut.x, run.x[: k + 1])
    # the records of the pause are copies: finishing did not change them
    assert [r.t.size for r in short.runs] == [round(0.5 / pendulum3.control_period)] * 3


def test_an_uninterrupted_loop_shares_one_plant_between_its_runs(pendulum3) -> None:
    scenario, counts = _counting(pendulum3)
    simulate(scenario, MS, sim_time=0.2)
    assert counts == {"opened": 1, "open": 0}


def test_the_fmu_plant_pauses_and_goes_on() -> None:
    scenario = get_scenario("oos_tracking")
    config = ControllerConfig(max_iter=15)
    whole = simulate(scenario, config, sim_time=2.0)
    with ClosedLoop(scenario, config, sim_time=2.0) as loop:
        short = loop.run_until(0.7)
        finished = loop.finish()
    _assert_same_runs(finished, whole)
    _assert_same_runs(short, simulate(scenario, config, sim_time=0.7))


def test_a_stop_rule_ends_the_paused_loop_as_it_ends_simulate(pendulum3) -> None:
    rule = StopRule(max_fallbacks=10)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        with ClosedLoop(pendulum3, FAILING, stop=rule) as loop:
            short = loop.run_until(2.0)  # the whole duration: as simulate
            assert loop.done and short.stopped is not None
            finished = loop.finish()
        whole = simulate(pendulum3, FAILING, stop=rule)
    assert finished.stopped == whole.stopped
    _assert_same_runs(finished, whole)
    assert finished.fallbacks == 11


def test_a_pause_at_no_time_is_refused(pendulum3) -> None:
    with ClosedLoop(pendulum3, MS) as loop, pytest.raises(InvalidScenarioError, match="t > 0"):
        loop.run_until(0.0)
