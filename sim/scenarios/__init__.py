"""The scenario registry. Register your own with :func:`register_scenario`."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from sim.errors import InvalidScenarioError, UnknownScenarioError
from sim.scenario import Scenario
from sim.scenarios.oos import hybrid_scenario, tracking_scenario
from sim.scenarios.pendulum import pendulum_scenario

__all__ = ["SCENARIOS", "get_scenario", "register_scenario"]

SCENARIOS: dict[str, Callable[..., Scenario]] = {
    "oos_tracking": tracking_scenario,
    "oos_hybrid": hybrid_scenario,
    "oos_hybrid_offset": lambda **kw: hybrid_scenario(
        offset=(0.4, -0.3, 0.25), name="oos_hybrid_offset", **kw
    ),
    "pendulum1": lambda **kw: pendulum_scenario("pendulum1", **kw),
    "pendulum3": lambda **kw: pendulum_scenario("pendulum3", **kw),
}


def register_scenario(name: str, factory: Callable[..., Scenario]) -> None:
    """Register a scenario factory under ``name`` (refuses to overwrite)."""
    if name in SCENARIOS:
        raise InvalidScenarioError(f"A scenario named {name!r} is already registered.")
    SCENARIOS[name] = factory


def get_scenario(name: str, **options: Any) -> Scenario:
    """Build scenario ``name`` with ``options`` (e.g. ``plant="rk4"``)."""
    try:
        factory = SCENARIOS[name]
    except KeyError:
        raise UnknownScenarioError(
            f"Unknown scenario {name!r}. Valid scenarios: {', '.join(sorted(SCENARIOS))}."
        ) from None
    try:
        return factory(**options)
    except TypeError as exc:  # an option the factory does not take
        raise InvalidScenarioError(f"Scenario {name!r}: {exc}") from None
