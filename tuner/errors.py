"""Exceptions of the ``tuner`` package."""

from __future__ import annotations

__all__ = [
    "AnalysisError",
    "DominatedCandidate",
    "InfeasibleCandidate",
    "InvalidOptionError",
    "InvalidStudySpecError",
    "InvalidTransitionError",
    "StudyBusyError",
    "TunerError",
    "UnknownStudyError",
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


class DominatedCandidate(InfeasibleCandidate):
    """A candidate whose short run the study's front dominates (``StudySpec.short_time``):
    not infeasible, but not worth the rest of its closed loops; recorded as a pruned trial
    with ``reason`` like every :class:`InfeasibleCandidate`."""


class AnalysisError(TunerError, ValueError):
    """An analysis asked for something the study does not have (a scenario, a trial)."""


class UnknownStudyError(InvalidStudySpecError, LookupError):
    """The storage has no study of that name (an HTTP API answers 404)."""


class InvalidTransitionError(TunerError, ValueError):
    """A lifecycle change (pause, resume, stop) the study's current state does not allow.

    ``study`` is its name, ``state`` the state it is in (:mod:`tuner.lifecycle`).
    """

    def __init__(self, message: str, *, study: str, state: str) -> None:
        super().__init__(message)
        self.study = study
        self.state = state


class StudyBusyError(TunerError, ValueError):
    """A study cannot be deleted while workers hold running trials (unless forced).

    ``running`` are the numbers of those trials.
    """

    def __init__(self, message: str, *, study: str, running: tuple[int, ...]) -> None:
        super().__init__(message)
        self.study = study
        self.running = running
