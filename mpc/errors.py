"""Exceptions of the ``mpc`` package: one root, specific subclasses (also builtin subclasses)."""

from __future__ import annotations

__all__ = [
    "CompilationError",
    "DenseFatropWarning",
    "GridStructureError",
    "InvalidDiscretizationError",
    "InvalidInputError",
    "InvalidModelError",
    "InvalidProblemError",
    "MpcError",
    "SolveFailedError",
    "StructureMismatchError",
    "UnknownMethodError",
    "UnknownModelError",
    "UnknownSolverError",
]


class MpcError(Exception):
    """Root of every error raised by ``mpc``."""


class InvalidProblemError(MpcError, ValueError):
    """An :class:`~mpc.OcpProblem` is inconsistent (shapes, bounds, weights)."""


class InvalidModelError(MpcError, ValueError):
    """A model's parameters or names are invalid (mass, inertia, joints, duplicates)."""


class InvalidInputError(MpcError, ValueError):
    """Solve-time inputs (reference, stage parameters) do not fit the NLP."""


class InvalidDiscretizationError(MpcError, ValueError):
    """A :class:`~mpc.Discretization` does not fit its method (nodes, borders, periods)."""


class UnknownMethodError(MpcError, ValueError):
    """A transcription name is not in :data:`~mpc.TRANSCRIPTIONS`."""


class UnknownModelError(MpcError, ValueError):
    """A model name is not in :data:`~mpc.models.registry.MODELS`."""


class UnknownSolverError(MpcError, ValueError):
    """A solver name is not in :data:`~mpc.SOLVERS`."""


class GridStructureError(MpcError, ValueError):
    """New interval borders would change the structure of an already built NLP."""


class StructureMismatchError(MpcError, RuntimeError):
    """FATROP detected another stage structure than the transcription declares."""


class SolveFailedError(MpcError, RuntimeError):
    """Raised by :meth:`~mpc.SolveResult.raise_for_status` for an unsuccessful solve."""


class DenseFatropWarning(UserWarning):
    """FATROP was chosen for an NLP without stage structure: it solves it densely."""


class CompilationError(MpcError, RuntimeError):
    """The C code of an NLP could not be compiled or cached (``SolverOptions(jit=True)``)."""
