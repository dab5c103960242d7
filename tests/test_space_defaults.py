"""A new study's search space fits its scenarios (issue 13, item 5).

The bounds not given are derived from the scenarios' control period Δt and baseline
horizon T_b: lengths in [Δt, 5 T_b], horizons in [T_b/2, 8 T_b]. Checked against the seed:
on the OOS servicer they are the seed's own bounds (5.2: lengths 0.1-5 s, horizons
0.5-8 s); on pendulum3 they hold the seed's ch. 3 horizons (0.1, 0.3, 0.5 s) and no
multi-second horizon.
"""

from __future__ import annotations

import dataclasses

import pytest

from ocptune.service.api.models import StudyCreate
from ocptune.service.cli import build_parser
from ocptune.service.cli.tuner_commands import _tune_spec
from ocptune.sim.scenarios import SCENARIOS, get_scenario
from ocptune.tuner.space import SearchSpace, bounds_for, derive_space
from ocptune.tuner.spec import StudySpec

SEED_OOS = {"length_bounds": (0.1, 5.0), "horizon_bounds": (0.5, 8.0)}


def test_the_oos_servicer_gets_the_seeds_bounds() -> None:
    space = derive_space(["oos_tracking", "oos_hybrid"])
    assert (space.length_bounds, space.horizon_bounds) == tuple(SEED_OOS.values())
    # and so the library's default space is still the seed's
    assert (SearchSpace().length_bounds, SearchSpace().horizon_bounds) == tuple(SEED_OOS.values())


@pytest.mark.parametrize("name", ["pendulum1", "pendulum3"])
def test_a_pendulum_gets_bounds_around_its_own_horizons(name: str) -> None:
    sc = get_scenario(name)
    space = derive_space([name])
    lmin = space.length_bounds[0]
    tmin, tmax = space.horizon_bounds
    assert lmin == pytest.approx(sc.control_period)  # the first interval is at least Δt
    for horizon in (0.1, 0.3, 0.5):  # the seed's configurations 0110, 0330, 0550
        assert tmin < horizon < tmax
    assert tmax < 1.0  # not the OOS servicer's seconds-long horizons
    # every interval count of the default space has feasible grids
    space.check(sc.control_period)


def test_a_scenarios_own_bounds_win_and_several_scenarios_get_the_union() -> None:
    own = {"length_bounds": (0.02, 0.2), "horizon_bounds": (0.05, 0.6)}
    custom = dataclasses.replace(get_scenario("pendulum1"), search_bounds=own)
    assert bounds_for([custom]) == own
    both = bounds_for([custom, get_scenario("oos_tracking")])
    assert both == {"length_bounds": (0.02, 5.0), "horizon_bounds": (0.05, 8.0)}
    SCENARIOS["test_own_bounds"] = lambda: custom
    try:
        space = derive_space(["test_own_bounds"], given={"horizon_bounds": (0.1, 0.4)})
    finally:
        del SCENARIOS["test_own_bounds"]
    assert space.length_bounds == own["length_bounds"]  # the scenario's
    assert space.horizon_bounds == (0.1, 0.4)  # what the user gave


def _tune_args(*extra: str):
    return build_parser().parse_args(["tune", "--study", "s", *extra])


def test_tune_derives_a_new_studys_bounds_and_keeps_the_given_ones() -> None:
    spec = _tune_spec(_tune_args("--scenarios", "pendulum3"), StudySpec(), new=True)
    assert spec.space == derive_space(["pendulum3"])
    spec = _tune_spec(
        _tune_args("--scenarios", "pendulum3", "--horizon-bounds", "0.1,0.3", "--nodes", "2"),
        StudySpec(),
        new=True,
    )
    assert spec.space.horizon_bounds == (0.1, 0.3)
    assert spec.space.length_bounds == derive_space(["pendulum3"]).length_bounds
    assert spec.space.nodes == (2,)
    # a stored study keeps its stored space
    stored = StudySpec(scenarios=("pendulum3",), space=SearchSpace())
    assert _tune_spec(_tune_args(), stored).space == SearchSpace()


def test_the_api_derives_the_bounds_it_is_not_given() -> None:
    body = StudyCreate.model_validate({"name": "s", "scenarios": ["pendulum1"]})
    assert body.to_spec().space == derive_space(["pendulum1"])
    body = StudyCreate.model_validate(
        {"name": "s", "scenarios": ["pendulum1"], "space": {"length_bounds": [0.02, 0.3]}}
    )
    space = body.to_spec().space
    assert space.length_bounds == (0.02, 0.3)
    assert space.horizon_bounds == derive_space(["pendulum1"]).horizon_bounds
    assert StudyCreate.model_validate({"name": "s"}).to_spec().space == SearchSpace()


def test_a_bound_derived_beside_a_given_one_fits_it() -> None:
    # pendulum3's own lengths end at 0.495 s: a horizon of 3-6 s needs longer ones
    space = derive_space(["pendulum3"], given={"horizon_bounds": (3.0, 6.0)})
    assert space.length_bounds == (0.011, 6.0)
    space.check(0.011)  # one interval of 3-6 s is a feasible grid
    space = derive_space(["pendulum3"], given={"length_bounds": (1.0, 2.0)})
    assert space.horizon_bounds[1] >= 1.0
    space.check(0.011)
