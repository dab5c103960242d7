"""The ``calibrated`` clock: each solve's CPU time over a fixed solve run beside it.

The truth is what the clock is for: a machine that slows down (another process, another
virtual machine on the host) slows the solve and the calibration beside it alike, so their
ratio — and J1 made of it — does not move, while the CPU time does. The slowdown here is
injected into the clock the solver reads (a virtual CPU clock that runs k times faster
during the slow steps), so it is exactly known; the solves themselves are real.
"""

from __future__ import annotations

import time
import warnings
from types import SimpleNamespace

import numpy as np
import pytest

from ocptune.mpc import solvers
from ocptune.sim.errors import InvalidScenarioError
from ocptune.sim.runner import ClosedLoop, simulate
from ocptune.sim.scenario import ControllerConfig
from ocptune.sim.scenarios import get_scenario
from ocptune.tuner.objective import Evaluator
from ocptune.tuner.space import Candidate, derive_space
from ocptune.tuner.spec import InvalidStudySpecError, StudySpec

pytestmark = pytest.mark.filterwarnings("ignore::RuntimeWarning")

SCENARIO = "pendulum1"
MS = ControllerConfig(max_iter=15)


class VirtualCPU:
    """``time.process_time`` that runs ``factor`` times as fast as the real one."""

    def __init__(self) -> None:
        self.factor = 1.0
        self.last = time.process_time()
        self.now = 0.0

    def process_time(self) -> float:
        real = time.process_time()
        self.now += (real - self.last) * self.factor
        self.last = real
        return self.now


@pytest.fixture(scope="module")
def scenario():
    return get_scenario(SCENARIO)


def _calibration(scenario):
    """What :meth:`Evaluator.calibration` does: one fixed solve of the baseline."""
    from ocptune.mpc import make_solver, transcribe

    solver = make_solver(
        transcribe(scenario.problem, MS.discretization(scenario)), MS.solver, MS.solver_options()
    )
    x0 = np.asarray(scenario.initial_states[0], float)
    return lambda: solver.solve(x0, scenario.reference, stage_params=scenario.stage_params).cpu_time


def test_a_slowdown_of_the_machine_cancels_on_the_calibrated_clock(scenario, monkeypatch) -> None:
    cpu = VirtualCPU()
    monkeypatch.setattr(
        solvers,
        "time",
        SimpleNamespace(perf_counter=time.perf_counter, process_time=cpu.process_time),
    )
    inner = _calibration(scenario)

    def run(slow: float) -> dict:
        step = iter(range(10**6))

        def calibration() -> float:
            seconds = inner()  # at the speed of this step, as its solve
            k = next(step) + 1  # the next step is slow in blocks of 5 (half of the steps)
            cpu.factor = slow if (k // 5) % 2 else 1.0
            return seconds

        cpu.factor = 1.0
        res = simulate(scenario, MS, sim_time=2.0, calibration=calibration)
        return {
            c: res.solve_time_stats(c)["q95" + ("" if c == "calibrated" else "_s")]
            for c in ("cpu", "calibrated")
        }

    steady, slowed = run(1.0), run(20.0)
    # the CPU clock sees the slow steps (more than 5 % of them: its q95 is one of them) ...
    assert slowed["cpu"] > 5 * steady["cpu"]
    # ... the calibrated one does not: only the solves' own noise is left
    assert 0.5 < slowed["calibrated"] / steady["calibrated"] < 2.0


def test_the_calibration_runs_beside_each_solve_not_in_its_time(scenario) -> None:
    calls = []

    def burn() -> float:  # 20 ms of CPU after each solve: not the solve's
        t0 = time.process_time()
        while time.process_time() - t0 < 0.02:
            pass
        calls.append(1)
        return 0.5

    with ClosedLoop(scenario, MS, sim_time=1.0, calibration=burn) as loop:
        part = loop.run_until(0.4)  # a pause keeps the records in step
        whole = loop.finish()
    for res in (part, whole):
        for r in res.runs:
            assert r.solve_reference is not None and r.solve_reference.shape == r.solve_cpu.shape
    assert len(calls) == sum(r.t.size for r in whole.runs)
    cpu = whole.solve_time_stats("cpu")
    assert cpu["q95_s"] < 0.02  # the burn is not in the solve's CPU time
    cal = whole.solve_time_stats("calibrated")
    assert cal["clock"] == "calibrated"
    assert cal["q95"] == pytest.approx(cpu["q95_s"] / 0.5) and cal["max"] == pytest.approx(
        cpu["max_s"] / 0.5
    )
    assert whole.summary()["solve_calibrated"]["q95"] == cal["q95"]


def test_a_loop_without_calibration_has_no_calibrated_clock(scenario) -> None:
    res = simulate(scenario, MS, sim_time=0.3)
    assert res.runs[0].solve_reference is None and "solve_calibrated" not in res.summary()
    with pytest.raises(InvalidScenarioError, match="calibration"):
        res.solve_time_stats("calibrated")


def _spec(**kwargs) -> StudySpec:
    return StudySpec(scenarios=(SCENARIO,), space=derive_space((SCENARIO,)), sim_time=1.0, **kwargs)


def test_a_study_on_the_calibrated_clock_times_the_baseline_at_one(scenario) -> None:
    spec = _spec(clock="calibrated")
    assert StudySpec.from_dict(spec.as_dict()).clock == "calibrated"
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        ev = Evaluator(spec)
        baseline = ev.local_baseline()
        assert baseline[SCENARIO]["solve_calibrated_q95"] > 0
        # the baseline's own grid, N_l = 1: timed as MS Euler, the baseline itself
        borders = spec.baseline_config().discretization(scenario).borders
        ev_res = ev.evaluate(Candidate(n_nodes=1, lengths=tuple(np.diff(borders))), baseline)
    assert ev_res.attrs["clock"] == "calibrated"
    # the same controller against itself: J1 about 1 (CPU times over 3x apart would not be)
    assert 0.5 < ev_res.values[0] < 2.0
    assert ev_res.values[1] == pytest.approx(1.0, rel=1e-6)  # the same closed loop


def test_an_unknown_clock_is_refused_naming_the_clocks() -> None:
    with pytest.raises(InvalidStudySpecError, match="calibrated"):
        _spec(clock="calibrate")


def test_a_calibrated_study_reports_cpu_milliseconds_and_says_its_clock() -> None:
    from ocptune.tuner.report import RealTime, q95_key

    # J1 is made of ratios, but a trial's milliseconds are its CPU ones, not wall-clock
    assert q95_key("calibrated") == q95_key("cpu") == "solve_cpu_time_q95_s"
    words = RealTime(period=0.1, clock="calibrated", baseline_q95={}).explanation()
    assert "calibrated CPU clock" in words


def test_the_figures_name_the_clock_of_j1() -> None:
    from ocptune.tuner.report import _objective_label

    assert "calibrated CPU clock" in _objective_label("J1", "calibrated")
    assert "(solve time, wall clock)" in _objective_label("J1", "wall")
    assert "clock" not in _objective_label("J2", "calibrated")
