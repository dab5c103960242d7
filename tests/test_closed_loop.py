"""Closed-loop acceptance on the on-orbit-servicing scenarios against the servicer FMU.

Bounds stated here are the contract of the scenarios (issue 3):

* ``oos_tracking`` baseline: after a 30 s transient the position error stays within 2 cm
  (the seed reports ±2 cm) and the attitude error ends below 0.5°.
* ``oos_hybrid`` baseline: each phase's pose is reached (5 cm at the end of the approach,
  1 cm at the end of the return; the escape gets beyond 7 m of the target).
* The camera pyramid is never left by more than 0.5° on the plant.
* No solve fails (iteration-limit hits with a usable iterate are allowed and reported).
* LGR-LOC* with N_l = 2, N_int = 2 has a closed-loop cost close to the baseline's.
* The seed's central finding: on ``oos_hybrid`` a longer, non-uniform horizon lowers Π
  markedly (solve times are compared in bench/, not here).
"""

from __future__ import annotations

import numpy as np
import pytest

from sim.runner import simulate
from sim.scenario import ControllerConfig
from sim.scenarios import get_scenario

PLANT = "fmu"
FOV_TOL_DEG = 0.5


@pytest.fixture(scope="module")
def tracking():
    return get_scenario("oos_tracking", plant=PLANT)


@pytest.fixture(scope="module")
def hybrid():
    return get_scenario("oos_hybrid", plant=PLANT)


@pytest.fixture(scope="module")
def baseline_tracking(tracking):
    return simulate(tracking)


@pytest.fixture(scope="module")
def baseline_hybrid(hybrid):
    return simulate(hybrid)


def test_tracking_baseline_converges_and_holds_2_cm(baseline_tracking) -> None:
    run = baseline_tracking.runs[0]
    after = run.t >= 30.0
    assert np.max(run.signals["position_error_m"][after]) <= 0.02
    assert run.signals["attitude_error_deg"][-1] < 0.5
    s = baseline_tracking.summary()
    assert s["failures"] == 0
    assert s["fov_violation_deg_max"] <= FOV_TOL_DEG
    assert s["input_violation_max"] <= 1e-6


def test_hybrid_baseline_reaches_each_phase(baseline_hybrid) -> None:
    s = baseline_hybrid.summary()
    cp = s["checkpoints"]
    assert cp["approach_end"]["position_error_m"] < 0.05
    assert cp["approach_end"]["attitude_error_deg"] < 0.5
    assert cp["return_end"]["position_error_m"] < 0.01
    run = baseline_hybrid.runs[0]
    escape = (run.t >= 60.0) & (run.t < 100.0)
    assert np.max(np.linalg.norm(run.x[:-1][escape, 0:3], axis=1)) > 7.0
    assert s["failures"] == 0
    assert s["fov_violation_deg_max"] <= FOV_TOL_DEG


@pytest.mark.parametrize("which", ["tracking", "hybrid"])
def test_lgr_loc_star_2x2_is_close_to_the_baseline(which, request) -> None:
    scenario = request.getfixturevalue(which)
    base = request.getfixturevalue(f"baseline_{which}")
    star = simulate(scenario, ControllerConfig(method="lgr_loc_star", n_nodes=2, n_intervals=2))
    ratio = star.closed_loop_cost / base.closed_loop_cost
    assert star.failures == 0
    assert abs(ratio - 1.0) < 0.2, ratio


def test_longer_non_uniform_horizon_lowers_hybrid_cost(hybrid, baseline_hybrid) -> None:
    ms_star = simulate(hybrid, ControllerConfig(borders=(0.0, 0.6, 2.1, 4.6)))
    assert ms_star.closed_loop_cost < 0.7 * baseline_hybrid.closed_loop_cost
