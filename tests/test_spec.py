"""The study spec: options are checked, not dropped; N_l = 1 is timed as plain shooting."""

from __future__ import annotations

import re

import numpy as np
import pytest

from ocptune.sim.errors import InvalidScenarioError
from ocptune.sim.runner import simulate
from ocptune.sim.scenario import ControllerConfig
from ocptune.sim.scenarios import get_scenario, scenario_options
from ocptune.tuner.errors import InvalidStudySpecError
from ocptune.tuner.objective import Evaluator
from ocptune.tuner.space import Candidate, SearchSpace
from ocptune.tuner.spec import StudySpec

# ---- scenario options -------------------------------------------------------------------


def test_the_flat_form_is_refused_with_the_per_scenario_form_as_hint() -> None:
    with pytest.raises(InvalidStudySpecError, match=r"'plant' is an option.*'oos_tracking'"):
        StudySpec(scenario_options={"plant": "rk4"})


def test_an_option_the_scenario_does_not_take_is_refused_by_name() -> None:
    with pytest.raises(InvalidStudySpecError, match=r"'oos_hybrid' takes no option 'plnt'"):
        StudySpec(scenario_options={"oos_hybrid": {"plnt": "rk4"}})


def test_options_of_a_scenario_outside_the_study_are_refused() -> None:
    with pytest.raises(InvalidStudySpecError, match="'pendulum1', which is not a scenario"):
        StudySpec(scenario_options={"pendulum1": {"n_runs": 1}})
    with pytest.raises(InvalidStudySpecError, match="'nowhere', which is not a scenario"):
        StudySpec(scenario_options={"nowhere": {}})


def test_options_must_be_json() -> None:
    with pytest.raises(InvalidStudySpecError, match="must be JSON"):
        StudySpec(scenario_options={"oos_tracking": {"plant_parameters": {"m": object()}}})


def test_per_scenario_options_reach_the_scenarios() -> None:
    spec = StudySpec(
        scenarios=("pendulum1", "pendulum3"),
        scenario_options={"pendulum1": {"n_runs": 1, "duration": 0.5}},
    )
    ev = Evaluator(spec)
    assert len(ev.scenarios["pendulum1"].initial_states) == 1
    assert ev.scenarios["pendulum1"].duration == 0.5
    assert len(ev.scenarios["pendulum3"].initial_states) == 3  # its defaults


def test_registered_scenarios_tell_their_options() -> None:
    assert set(scenario_options("oos_tracking")) == {
        "duration",
        "distance",
        "plant",
        "plant_parameters",
    }
    assert scenario_options("oos_hybrid_offset")["offset"] == (0.4, -0.3, 0.25)
    assert set(scenario_options("pendulum3")) == {"n_runs", "seed", "duration"}
    with pytest.raises(InvalidScenarioError, match="takes no option 'plant'"):
        get_scenario("pendulum1", plant="rk4")


def test_from_dict_refuses_unknown_keys_and_reads_old_specs_literally() -> None:
    d = StudySpec().as_dict()
    assert StudySpec.from_dict(d) == StudySpec()
    with pytest.raises(InvalidStudySpecError, match=r"Unknown study spec keys \['colour'\]"):
        StudySpec.from_dict({**d, "colour": "red"})
    old = {k: v for k, v in d.items() if k != "n1_as_shooting"}
    assert StudySpec.from_dict(old).n1_as_shooting is False  # evaluated as LGR-LOC* then
    # inside `space` too (fault testing: an unknown key there was silently ignored)
    space = d["space"]
    with pytest.raises(InvalidStudySpecError, match=r"unknown \['nodez'\]"):
        StudySpec.from_dict({**d, "space": {**space, "nodez": [1]}})
    without = {k: v for k, v in space.items() if k != "intervals"}
    with pytest.raises(InvalidStudySpecError, match=r"missing \['intervals'\]"):
        StudySpec.from_dict({**d, "space": without})
    with pytest.raises(InvalidStudySpecError, match="must be a mapping"):
        StudySpec.from_dict({**d, "space": [1, 2]})
    no_solvers = {k: v for k, v in space.items() if k != "solvers"}
    assert StudySpec.from_dict({**d, "space": no_solvers}) == StudySpec()


# ---- N_l = 1 as plain multiple shooting (seed 5.3.1) -----------------------------------------


def test_n1_candidates_are_timed_as_plain_shooting_unless_told_otherwise() -> None:
    space = SearchSpace(intervals=(1, 3), length_bounds=(0.1, 1.0), horizon_bounds=(0.3, 2.0))
    base = {"scenarios": ("pendulum1",), "sim_time": 0.1, "space": space}
    n1 = Candidate(n_nodes=1, lengths=(0.2, 0.3, 0.5))
    plain = Evaluator(StudySpec(**base))
    literal = Evaluator(StudySpec(**base, n1_as_shooting=False))
    assert plain.config(n1).method == "ms_euler" and plain.config(n1).n_nodes is None
    assert plain.config(n1).borders == n1.borders
    assert literal.config(n1).method == "lgr_loc_star"
    n2 = Candidate(n_nodes=2, lengths=(0.2, 0.3))
    assert plain.config(n2).method == "lgr_loc_star"  # N_l >= 2 is collocation: unchanged

    for ev, form in ((plain, "ms_euler"), (literal, "lgr_loc_star")):
        ev.local_baseline()
        result = ev.evaluate(n1, ev.local_baseline())
        assert result.attrs["timed_as"] == form
        nx = 4  # pendulum1: 2 states, 1 input; LGR-LOC* carries an end state per interval
        expected_n_x = {"ms_euler": 4 * 2 + 3 * 1, "lgr_loc_star": 4 * 2 + 3 * 1 + 3 * 2}
        assert result.attrs["pendulum1"]["n_x"] == expected_n_x[form], nx


def test_plain_shooting_and_lgr_loc_star_n1_apply_the_same_inputs_in_closed_loop() -> None:
    # the same NLP optimum: with tight tolerances the closed loops agree step by step (measured
    # max |Δu| 6e-14 over these 100 steps). Not on oos_hybrid: far from its first operational
    # point the optimum is flat in the forces (Π's objective agrees to 12 digits while f_y
    # differs by 2e-6), so no KKT tolerance pins u to 1e-8 there.
    scenario = get_scenario("oos_tracking", plant="rk4")
    borders = (0.0, 0.6, 2.1, 4.6)
    tight = {"max_iter": 300, "tol": 1e-10, "mu_init": None, "bound_push": None}
    runs = [
        simulate(
            scenario,
            ControllerConfig(method=m, n_nodes=n, borders=borders, solver="ipopt", **tight),
            sim_time=10.0,
        ).runs[0]
        for m, n in (("ms_euler", None), ("lgr_loc_star", 1))
    ]
    assert all(r.success.all() for r in runs)
    np.testing.assert_allclose(runs[0].u_requested, runs[1].u_requested, rtol=0, atol=1e-8)


def test_a_spec_is_bounded_before_anything_of_it_is_evaluated() -> None:
    """Fault testing (issue 26, items 6 and 10): 10,000 copies of a scenario made a study
    after 3.7 min of one thread's CPU; n_trials 10^30 and an infinite sim_time passed."""
    cases = {
        "at most 32 scenarios": {"scenarios": ["pendulum1"] * 10_000},
        "each scenario once": {"scenarios": ["pendulum1", "pendulum3", "pendulum1"]},
        "n_trials <= 1000000": {"n_trials": 10**30},
        "finite number > 0": {"sim_time": float("inf")},
        "max_iter <= 100000": {"max_iter": 2**31},
    }
    for words, fields in cases.items():
        with pytest.raises(InvalidStudySpecError, match=re.escape(words)):
            StudySpec(**fields)
    StudySpec(scenarios=("pendulum1", "pendulum3"), n_trials=1_000_000)  # the bounds hold
