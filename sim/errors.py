"""Exceptions of the ``sim`` package."""

from __future__ import annotations

__all__ = [
    "FmuBuildError",
    "FmuError",
    "InvalidPlantError",
    "InvalidScenarioError",
    "PackageError",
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


class PackageError(InvalidScenarioError):
    """A problem package (``ocptune.toml`` and its files) is invalid.

    The message starts with the file and the field, e.g. ``cartpole/ocptune.toml: [ocp] Q:
    ...``; :attr:`file`, :attr:`field` and :attr:`detail` hold the three parts.
    """

    def __init__(self, file: str, field: str, detail: str) -> None:
        self.file, self.field, self.detail = file, field, detail
        super().__init__(f"{file}: {field}: {detail}" if field else f"{file}: {detail}")

    def __reduce__(self) -> tuple[type, tuple[str, str, str]]:  # picklable across processes
        return (type(self), (self.file, self.field, self.detail))


class UnknownScenarioError(SimError, ValueError):
    """A scenario name is not in the registry."""


class SolverMismatchError(SimError, ValueError):
    """A prebuilt solver was built for another configuration or problem than the run's."""
