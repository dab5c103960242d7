"""ocptune.mpc — transcriptions of optimal-control problems and solver adapters.

The public surface::

    problem = OcpProblem(dynamics=f, Q=..., R=..., P=..., u_min=..., u_max=...)
    disc = Discretization(method="lgr_loc_star", n_nodes=2, borders=(0, 0.5, 1.0),
                          control_period=0.1)
    nlp = transcribe(problem, disc)
    solver = make_solver(nlp, "fatrop")
    result = solver.solve(x0, reference)      # a SolveResult, never an exception on failure

Nothing here knows about simulation, Optuna, HTTP or SQL.
"""

from mpc.errors import (
    GridStructureError,
    InvalidDiscretizationError,
    InvalidProblemError,
    MpcError,
    SolveFailedError,
    StructureMismatchError,
    UnknownMethodError,
    UnknownSolverError,
)
from mpc.nlp import Nlp, StageStructure
from mpc.problem import Discretization, OcpProblem, PathConstraint
from mpc.solution import Solution, SolveResult
from mpc.solvers import SOLVERS, Solver, SolverOptions, make_solver
from mpc.transcription import TRANSCRIPTIONS, MethodInfo, get_method, transcribe

__all__ = [
    "SOLVERS",
    "TRANSCRIPTIONS",
    "Discretization",
    "GridStructureError",
    "InvalidDiscretizationError",
    "InvalidProblemError",
    "MethodInfo",
    "MpcError",
    "Nlp",
    "OcpProblem",
    "PathConstraint",
    "SolveFailedError",
    "SolveResult",
    "Solution",
    "Solver",
    "SolverOptions",
    "StageStructure",
    "StructureMismatchError",
    "UnknownMethodError",
    "UnknownSolverError",
    "get_method",
    "make_solver",
    "transcribe",
]
