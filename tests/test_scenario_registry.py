"""Scenario options are refused in the scenario's words: which option, which scenario,
what it takes — never a Python ``TypeError`` from inside a factory."""

from __future__ import annotations

import pytest

from ocptune.sim.errors import InvalidScenarioError
from ocptune.sim.scenarios import get_scenario, plant_info, register_scenario
from ocptune.tuner.errors import InvalidStudySpecError
from ocptune.tuner.spec import StudySpec

#: what Python says when a factory meets a value it cannot use
PYTHON_INTERNALS = (
    "unexpected keyword",
    "not supported between",
    "cannot be interpreted",
    "can only concatenate",
    "multiple values for argument",
    "SeedSequence",
)


@pytest.mark.parametrize(
    ("name", "options", "expected"),
    [
        ("pendulum1", {"n_runs": "3"}, "option `n_runs` must be an integer, but got '3'"),
        ("pendulum1", {"n_runs": 2.5}, "option `n_runs` must be an integer, but got 2.5"),
        ("pendulum1", {"n_runs": True}, "option `n_runs` must be an integer, but got True"),
        ("pendulum1", {"seed": "a"}, "option `seed` must be an integer"),
        ("pendulum3", {"duration": "2"}, "option `duration` must be a number, but got '2'"),
        ("oos_tracking", {"distance": "far"}, "option `distance` must be a number"),
        ("oos_tracking", {"duration": "x"}, "option `duration` must be a number"),
        ("oos_tracking", {"plant": 3}, "option `plant` must be a string, but got 3"),
        (
            "oos_tracking",
            {"plant_parameters": [1.0]},
            "option `plant_parameters` must be a mapping of names to values or null",
        ),
        ("oos_hybrid", {"name": 3}, "option `name` must be a string"),
    ],
    ids=[
        "n_runs-str",
        "n_runs-float",
        "n_runs-bool",
        "seed-str",
        "duration-str",
        "distance-str",
        "oos-duration-str",
        "plant-int",
        "plant_parameters-list",
        "name-int",
    ],
)
def test_a_value_of_the_wrong_type_is_refused_by_option_and_scenario(
    name: str, options: dict, expected: str
) -> None:
    with pytest.raises(InvalidScenarioError) as info:
        get_scenario(name, **options)
    message = str(info.value)
    assert message.startswith(f"Scenario {name!r}: ") and expected in message
    assert not any(internal in message for internal in PYTHON_INTERNALS)


def test_an_unknown_option_lists_the_options_with_types_and_defaults() -> None:
    with pytest.raises(InvalidScenarioError) as info:
        get_scenario("pendulum1", plant="rk4")
    assert str(info.value) == (
        "Scenario 'pendulum1' takes no option 'plant'; its options: duration (a number, "
        "default 2.0), n_runs (an integer, default 3), seed (an integer, default 0)."
    )


@pytest.mark.parametrize(
    ("name", "options", "expected"),
    [
        (
            "oos_hybrid",
            {"offset": "abc"},
            "Scenario 'oos_hybrid' cannot be built with offset='abc': could not convert",
        ),
        (
            "oos_hybrid",
            {"offset": (1.0, 2.0)},
            "Scenario 'oos_hybrid' with offset=(1.0, 2.0): `offset` must have shape (3,)",
        ),
        ("oos_tracking", {"plant": "gazebo"}, "with plant='gazebo': `plant` must be one of"),
        ("pendulum1", {"n_runs": 0}, "has no initial state (options given: n_runs=0)."),
    ],
    ids=["offset-text", "offset-shape", "plant-unknown", "n_runs-0"],
)
def test_a_value_the_scenario_refuses_names_the_scenario_and_option(
    name: str, options: dict, expected: str
) -> None:
    with pytest.raises(InvalidScenarioError, match=r"^Scenario") as info:
        get_scenario(name, **options)
    assert expected in str(info.value)


def test_a_study_spec_refuses_a_wrong_type_before_any_run() -> None:
    with pytest.raises(InvalidStudySpecError, match=r"option `n_runs` must be an integer"):
        StudySpec(scenarios=("pendulum1",), scenario_options={"pendulum1": {"n_runs": "1"}})


def test_the_registry_tells_each_scenarios_plant() -> None:
    for name in ("oos_tracking", "oos_hybrid", "oos_hybrid_offset"):
        info = plant_info(name)
        assert (info.default, info.choices) == ("fmu", ("fmu", "rk4"))
        assert info.describe() == "fmu (or rk4)"
    for name in ("pendulum1", "pendulum3"):
        info = plant_info(name)
        assert (info.default, info.choices, info.describe()) == ("rk4", (), "rk4")


def test_a_registered_scenario_can_name_its_fixed_plant(monkeypatch) -> None:
    from ocptune.sim import scenarios

    # the registry's own dicts, restored after the test
    monkeypatch.setattr(scenarios, "SCENARIOS", dict(scenarios.SCENARIOS))
    monkeypatch.setattr(scenarios, "_FIXED_PLANTS", dict(scenarios._FIXED_PLANTS))
    factory = scenarios.SCENARIOS["pendulum1"]
    register_scenario("told", factory, plant="rk4")
    register_scenario("untold", factory)
    assert plant_info("told").default == "rk4"
    assert (plant_info("untold").default, plant_info("untold").describe()) == (None, "its own")
