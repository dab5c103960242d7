"""The scenario registry. Register your own with :func:`register_scenario`."""

from __future__ import annotations

import functools
import inspect
from collections.abc import Callable, Mapping
from typing import Any

from ocptune.sim.errors import InvalidScenarioError, UnknownScenarioError
from ocptune.sim.scenario import Scenario
from ocptune.sim.scenarios.oos import hybrid_scenario, tracking_scenario
from ocptune.sim.scenarios.pendulum import pendulum_scenario

__all__ = [
    "SCENARIOS",
    "check_options",
    "get_scenario",
    "register_scenario",
    "scenario_options",
]

# partials, not lambdas: their signatures tell which options a scenario takes
SCENARIOS: dict[str, Callable[..., Scenario]] = {
    "oos_tracking": tracking_scenario,
    "oos_hybrid": hybrid_scenario,
    "oos_hybrid_offset": functools.partial(
        hybrid_scenario, offset=(0.4, -0.3, 0.25), name="oos_hybrid_offset"
    ),
    "pendulum1": functools.partial(pendulum_scenario, "pendulum1"),
    "pendulum3": functools.partial(pendulum_scenario, "pendulum3"),
}


def register_scenario(name: str, factory: Callable[..., Scenario]) -> None:
    """Register a scenario factory under ``name`` (refuses to overwrite)."""
    if name in SCENARIOS:
        raise InvalidScenarioError(f"A scenario named {name!r} is already registered.")
    SCENARIOS[name] = factory


def scenario_options(name: str) -> dict[str, Any] | None:
    """The options scenario ``name`` takes, with their defaults (keyword parameters of its
    factory); ``None`` if the factory takes ``**kwargs`` and so cannot tell.

    Raises :class:`~sim.errors.UnknownScenarioError` for an unregistered name.
    """
    factory = _factory(name)
    params = inspect.signature(factory).parameters.values()
    if any(p.kind is inspect.Parameter.VAR_KEYWORD for p in params):
        return None
    return {
        p.name: None if p.default is inspect.Parameter.empty else p.default
        for p in params
        if p.kind in (inspect.Parameter.KEYWORD_ONLY, inspect.Parameter.POSITIONAL_OR_KEYWORD)
    }


def _factory(name: str) -> Callable[..., Scenario]:
    try:
        return SCENARIOS[name]
    except KeyError:
        raise UnknownScenarioError(
            f"Unknown scenario {name!r}. Valid scenarios: {', '.join(sorted(SCENARIOS))}."
        ) from None


def check_options(name: str, options: Mapping[str, Any]) -> None:
    """Refuse an option scenario ``name`` does not take (:class:`InvalidScenarioError`
    naming it and the valid ones); a ``**kwargs`` factory is not checked here."""
    accepted = scenario_options(name)
    unknown = sorted(set(options) - set(accepted)) if accepted is not None else []
    if unknown:
        raise InvalidScenarioError(
            f"Scenario {name!r} takes no option {', '.join(map(repr, unknown))}; its options: "
            f"{', '.join(sorted(accepted or ())) or 'none'}."
        )


def get_scenario(name: str, **options: Any) -> Scenario:
    """Build scenario ``name`` with ``options`` (e.g. ``plant="rk4"``)."""
    factory = _factory(name)
    check_options(name, options)
    if scenario_options(name) is not None:
        return factory(**options)  # a TypeError now is a bug of the factory: let it show
    try:
        return factory(**options)
    except TypeError as exc:  # a **kwargs factory refusing an option
        raise InvalidScenarioError(f"Scenario {name!r}: {exc}") from None
