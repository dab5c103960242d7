"""Early stop (issue 11 item 5): a closed loop ends at the step that decides its verdict.

The truth is the same loop run to its end: the stopped run must be that run's prefix, bit
for bit, cut exactly after the failed solve (or the plant-check evaluation) that passes the
limit, and the tuner's verdict must be the one it reaches without the stop.
"""

from __future__ import annotations

import dataclasses
import math
import warnings

import numpy as np
import pytest

from ocptune.sim.errors import InvalidScenarioError
from ocptune.sim.runner import StopRule, planned_steps, simulate
from ocptune.sim.scenario import ControllerConfig
from ocptune.sim.scenarios import get_scenario
from ocptune.tuner import SearchSpace, StudySpec
from ocptune.tuner.errors import InfeasibleCandidate
from ocptune.tuner.objective import Evaluator
from ocptune.tuner.space import Candidate

# pendulum3 with IPOPT capped at one iteration: 318 of its 546 solves fail (sim/runner.py)
FAILING = ControllerConfig(solver="ipopt", max_iter=1)
FAILED = ("previous_plan", "failed")


@pytest.fixture(scope="module")
def pendulum3():
    return get_scenario("pendulum3")


@pytest.fixture(scope="module")
def full_run(pendulum3):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return simulate(pendulum3, FAILING)


def _assert_prefix(cut, full) -> None:
    assert cut.t.size <= full.t.size
    k = cut.t.size
    np.testing.assert_array_equal(cut.x, full.x[: k + 1])
    np.testing.assert_array_equal(cut.u, full.u[:k])
    np.testing.assert_array_equal(cut.stage_cost, full.stage_cost[:k])
    assert cut.fallback == full.fallback[:k]


def test_too_many_fallbacks_end_the_call_at_the_fallback_that_decides(pendulum3, full_run) -> None:
    limit = 10
    outcomes = np.concatenate([r.outcomes for r in full_run.runs])
    decisive = int(np.flatnonzero(np.isin(outcomes, FAILED))[limit])  # the 11th failure
    res = simulate(pendulum3, FAILING, stop=StopRule(max_fallbacks=limit))
    stop = res.stopped
    assert stop is not None and stop.reason == "fallbacks"
    assert res.fallbacks == limit + 1
    steps = [r.t.size for r in full_run.runs]
    run = int(np.searchsorted(np.cumsum(steps), decisive, side="right"))
    assert (stop.run, stop.step) == (run, decisive - sum(steps[:run]) + 1)
    assert len(res.runs) == run + 1
    assert stop.planned_steps == sum(steps) == planned_steps(pendulum3)
    assert stop.t == pytest.approx(stop.step * pendulum3.control_period)
    for cut, full in zip(res.runs, full_run.runs, strict=False):
        _assert_prefix(cut, full)
    assert res.summary()["stopped_early"]["step"] == stop.step
    assert "stopped early at t = " in stop.describe()


def test_a_rule_that_never_triggers_changes_nothing(pendulum3, full_run) -> None:
    res = simulate(pendulum3, FAILING, stop=StopRule(max_fallbacks=10_000, check_limit=1e9))
    assert res.stopped is None
    assert res.closed_loop_cost == full_run.closed_loop_cost
    for cut, full in zip(res.runs, full_run.runs, strict=True):
        _assert_prefix(cut, full)
        assert cut.t.size == full.t.size


def test_a_plant_check_beyond_its_limit_ends_the_run_at_the_next_evaluation() -> None:
    """A user's own check (|angle| in rad) on pendulum1: the run ends at the first
    evaluation (every 7 steps) after the step where the full run first exceeds the limit."""
    base = get_scenario("pendulum1")
    scenario = dataclasses.replace(
        base, plant_checks={"angle_abs": lambda x, u, p: np.abs(x[:, 0])}
    )
    full = simulate(scenario)
    check = full.runs[0].checks["angle_abs"]
    limit = float(np.quantile(check, 0.3))
    first = int(np.argmax(check > limit))  # check[i] is the state after step i
    every = 7
    res = simulate(scenario, stop=StopRule(check_limit=limit, check_every=every))
    stop = res.stopped
    assert stop is not None and stop.reason == "plant_check" and stop.run == 0
    assert stop.step == every * math.ceil((first + 1) / every)
    assert "angle_abs" in stop.detail
    _assert_prefix(res.runs[0], full.runs[0])
    # the check evaluated after the loop on the cut run agrees with the full run's values
    np.testing.assert_array_equal(res.runs[0].checks["angle_abs"], check[: stop.step])


@pytest.mark.parametrize(
    "kwargs", [{"max_fallbacks": -1}, {"check_limit": -0.1}, {"check_every": 0}]
)
def test_invalid_rules_are_refused_with_the_field(kwargs) -> None:
    with pytest.raises(InvalidScenarioError, match=next(iter(kwargs))):
        StopRule(**kwargs)


def _spec(stop_early: bool) -> StudySpec:
    return StudySpec(
        scenarios=("pendulum3",),
        space=SearchSpace(nodes=(1,), intervals=(1, 3)),
        n_trials=2,
        stop_early=stop_early,
    )


def test_the_tuner_prunes_the_same_candidate_with_and_without_the_stop() -> None:
    """Same verdict, same reason up to the counts; the stopped one says where, and
    simulated fewer steps."""
    candidate = Candidate(n_nodes=1, lengths=(0.5, 0.5), solver="ipopt")
    reasons, steps = {}, {}
    for stop_early in (False, True):
        ev = Evaluator(dataclasses.replace(_spec(stop_early), max_iter=1))
        ev.set_local_baseline({"pendulum3": {"solve_cpu_time_q95_s": 1e-3}})
        with pytest.raises(InfeasibleCandidate) as info, warnings.catch_warnings():
            warnings.simplefilter("ignore")
            ev.evaluate(candidate, {"pendulum3": {"closed_loop_cost": 1.0}})
        reasons[stop_early] = str(info.value)
        steps[stop_early] = info.value.attrs["pendulum3"]["n_steps"]
    allowed = max(1, int(0.02 * planned_steps(get_scenario("pendulum3"))))
    assert reasons[False].startswith("pendulum3: fallbacks ")
    assert "of 546 solves (previous plan + failed, > 2%)" in reasons[False]
    assert (
        f"pendulum3: fallbacks {allowed + 1} of 546 solves (previous plan + failed, > 2%); "
        "stopped early at" in reasons[True]
    )
    assert "stopped early" not in reasons[False]
    assert steps[True] < steps[False] == 546
