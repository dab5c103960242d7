"""Exceptions of the ``sim`` package."""

from __future__ import annotations

__all__ = [
    "FmuBuildError",
    "FmuError",
    "InvalidPlantError",
    "InvalidScenarioError",
    "SimError",
    "SolverMismatchError",
    "UnknownScenarioError",
]


class SimError(Exception):
    """Root of every error raised by ``sim``."""


class InvalidPlantError(SimError, ValueError):
    """Plant parameters or states are invalid."""


class FmuBuildError(SimError, RuntimeError):
    """The servicer FMU could not be built (compiler missing or failing)."""


class FmuError(SimError, RuntimeError):
    """An FMU call failed; the message carries what the FMU logged."""


class InvalidScenarioError(SimError, ValueError):
    """Scenario or controller options are invalid."""


class UnknownScenarioError(SimError, ValueError):
    """A scenario name is not in the registry."""


class SolverMismatchError(SimError, ValueError):
    """A prebuilt solver was built for another configuration or problem than the run's."""
