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

from ocptune.mpc._jit import BuildInfo, find_compiler
from ocptune.mpc.errors import (
    CompilationError,
    DenseFatropWarning,
    GridStructureError,
    InvalidDiscretizationError,
    InvalidInputError,
    InvalidModelError,
    InvalidProblemError,
    MpcError,
    SolveFailedError,
    StructureMismatchError,
    UnknownMethodError,
    UnknownModelError,
    UnknownSolverError,
)
from ocptune.mpc.nlp import Nlp, StageStructure
from ocptune.mpc.problem import Discretization, OcpProblem, PathConstraint
from ocptune.mpc.solution import Solution, SolveResult
from ocptune.mpc.solvers import SOLVERS, Solver, SolverOptions, check_solver, make_solver
from ocptune.mpc.sparsity import jacobian_pattern, plot_jacobian_pattern, sparsity_summary
from ocptune.mpc.transcription import (
    TRANSCRIPTIONS,
    MethodInfo,
    default_solver,
    get_method,
    transcribe,
)

__all__ = [
    "SOLVERS",
    "TRANSCRIPTIONS",
    "BuildInfo",
    "CompilationError",
    "DenseFatropWarning",
    "Discretization",
    "GridStructureError",
    "InvalidDiscretizationError",
    "InvalidInputError",
    "InvalidModelError",
    "InvalidProblemError",
    "MethodInfo",
    "MpcError",
    "Nlp",
    "OcpProblem",
    "PathConstraint",
    "Solution",
    "SolveFailedError",
    "SolveResult",
    "Solver",
    "SolverOptions",
    "StageStructure",
    "StructureMismatchError",
    "UnknownMethodError",
    "UnknownModelError",
    "UnknownSolverError",
    "check_solver",
    "default_solver",
    "find_compiler",
    "get_method",
    "jacobian_pattern",
    "make_solver",
    "plot_jacobian_pattern",
    "sparsity_summary",
    "transcribe",
]
