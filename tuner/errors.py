"""Exceptions of the ``tuner`` package."""

from __future__ import annotations

__all__ = [
    "AnalysisError",
    "InfeasibleCandidate",
    "InvalidOptionError",
    "InvalidStudySpecError",
    "TunerError",
]


class TunerError(Exception):
    """Root of every error raised by ``tuner``."""


class InvalidStudySpecError(TunerError, ValueError):
    """A study specification (search space, scenarios, budget) is invalid."""


class InvalidOptionError(TunerError, ValueError):
    """An option of a tuner function (worker count, trial limits) is invalid."""


class InfeasibleCandidate(TunerError):
    """A candidate whose MPC fails; recorded as a pruned trial with ``reason``."""

    def __init__(self, reason: str, attrs: dict | None = None) -> None:
        super().__init__(reason)
        self.reason = reason
        self.attrs = attrs or {}


class AnalysisError(TunerError, ValueError):
    """An analysis asked for something the study does not have (a scenario, a trial)."""
