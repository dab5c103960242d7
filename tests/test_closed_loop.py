"""Closed-loop acceptance on the on-orbit-servicing scenarios against the servicer FMU.

Bounds stated here are the contract of the scenarios (issue 3):

* ``oos_tracking`` baseline: after a 30 s transient the position error stays within 2 cm
  (the seed reports ±2 cm) and the attitude error ends below 0.5°.
* ``oos_hybrid`` baseline: each phase's pose is reached (5 cm at the end of the approach,
  1 cm at the end of the return; the escape gets beyond 7 m of the target).
* The camera pyramid is never left by more than 0.5° on the plant.
* No solve fails (iteration-limit hits with a usable iterate are allowed and reported).
* LGR-LOC* with N_l = 1 on the baseline grid is the baseline (seed B.1.1): the same Π
  within the solver tolerance.
* LGR-LOC* with N_l = 2, N_int = 2 does the baseline's job at a Π no higher than the
  baseline's (the seed, 4.2-4.3: within 0.5 % on tracking, 8 % lower on the hybrid).
* The seed's central finding: on ``oos_hybrid`` a longer, non-uniform horizon lowers Π
  markedly (solve times are compared in bench/, not here).

The closed loop is deterministic (repeated runs are bit-identical), so the bounds on Π
are not for noise: each states the measured value and what moves it.
"""

from __future__ import annotations

import numpy as np
import pytest

from ocptune.sim.runner import simulate
from ocptune.sim.scenario import ControllerConfig
from ocptune.sim.scenarios import get_scenario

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
    assert s["fallbacks"] == 0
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
    assert s["fallbacks"] == 0
    assert s["fov_violation_deg_max"] <= FOV_TOL_DEG


def test_lgr_loc_star_with_one_node_on_the_baseline_grid_is_the_baseline(
    tracking, baseline_tracking
) -> None:
    # the same NLP plus N_int · n_x interval ends; both solves stop at tol 1e-4, so Π agrees
    # to that tolerance (measured: 1.4e-8 relative). The first 30 s hold the
    # transient, 87 % of Π; the baseline's first 300 steps are those of a 30 s run.
    config = ControllerConfig(method="lgr_loc_star", n_nodes=1, n_intervals=10)
    star = simulate(tracking, config, sim_time=30.0)
    base = baseline_tracking.runs[0].stage_cost[:300].sum()
    assert star.closed_loop_cost == pytest.approx(base, rel=1e-4)


# Measured Π ratios of LGR-LOC* 2×2 to the baseline (FMU plant, FATROP, defaults): tracking
# 0.867, hybrid 0.985. The 2×2 grid is another controller, not a finer one: its inputs are
# held for 0.5 s in the prediction, so in the spin-up of the first 10 s of tracking it asks
# for less input (input part of Π 37.7 against 47.4) and afterwards tracks a little worse
# (10 s to the end: 11.4 against 10.4). On the hybrid the approach paths differ (seed 4.3:
# different local minima); on the RK4 plant the same ratio is 1.008, hence 2 % there.
MAX_RATIO = {"tracking": 1.005, "hybrid": 1.02}


@pytest.mark.parametrize("which", ["tracking", "hybrid"])
def test_lgr_loc_star_2x2_does_the_baselines_job_at_no_higher_cost(which, request) -> None:
    scenario = request.getfixturevalue(which)
    base = request.getfixturevalue(f"baseline_{which}")
    star = simulate(scenario, ControllerConfig(method="lgr_loc_star", n_nodes=2, n_intervals=2))
    assert star.fallbacks == 0
    run, s = star.runs[0], star.summary()
    if which == "tracking":
        assert np.max(run.signals["position_error_m"][run.t >= 30.0]) <= 0.02
    else:
        assert s["checkpoints"]["approach_end"]["position_error_m"] < 0.05
        assert s["checkpoints"]["return_end"]["position_error_m"] < 0.01
    assert s["fov_violation_deg_max"] <= FOV_TOL_DEG
    ratio = star.closed_loop_cost / base.closed_loop_cost
    assert ratio < MAX_RATIO[which], ratio


def test_longer_non_uniform_horizon_lowers_hybrid_cost(hybrid, baseline_hybrid) -> None:
    # the seed's MS* (table 5.3): −43.9 %; measured here 0.452 of the baseline
    ms_star = simulate(hybrid, ControllerConfig(borders=(0.0, 0.6, 2.1, 4.6)))
    assert ms_star.closed_loop_cost < 0.6 * baseline_hybrid.closed_loop_cost
