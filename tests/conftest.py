"""Shared problem factories for the mpc test suites."""

from __future__ import annotations

import os
from typing import Any

import casadi as ca
import numpy as np
import pytest
import scipy.linalg

from ocptune.mpc import OcpProblem, SolverOptions
from ocptune.mpc.models.registry import get_model
from tests._proxy import proxied  # noqa: F401 (a fixture: PostgreSQL behind a CutProxy)

# The suite builds hundreds of small NLPs and solves each a few times, so compiling them
# (jit="auto", the default) would cost more than it saves: CI starts from an empty cache
# and spent 2.6x the CPU time on tests/test_solvers.py, test_cli_simulate.py and
# test_cli_tune.py with it. tests/test_jit.py clears this (and checks that compiled and
# uncompiled solvers agree to 1e-10); `OCPTUNE_JIT=auto pytest` runs everything compiled.
os.environ.setdefault("OCPTUNE_JIT", "off")


def smooth_ode_problem(u_fixed: float = 0.5) -> OcpProblem:
    """ẋ = (x2, −sin x1 + u), input fixed by its bounds, zero cost: a pure integration."""
    x = ca.SX.sym("x", 2)
    u = ca.SX.sym("u", 1)
    f = ca.Function("f", [x, u], [ca.vertcat(x[1], -ca.sin(x[0]) + u)], ["x", "u"], ["xdot"])
    return OcpProblem(
        dynamics=f,
        Q=np.zeros((2, 2)),
        R=np.zeros((1, 1)),
        P=np.zeros((2, 2)),
        u_min=u_fixed,
        u_max=u_fixed,
    )


LQ_A = np.array([[0.0, 1.0], [2.0, -0.5]])  # unstable: eigenvalues 1.19 and −1.69
LQ_B = np.array([[0.0], [1.0]])
LQ_Q = np.diag([1.0, 0.5])
LQ_R = np.array([[0.2]])


def lq_problem() -> tuple[OcpProblem, np.ndarray]:
    """Linear-quadratic problem with terminal weight P = CARE solution.

    With ``V_f = xᵀPx`` the finite-horizon optimal cost from ``x0`` equals the infinite-
    horizon one, ``x0ᵀ P x0``, for every horizon (P is the value function).
    """
    P = scipy.linalg.solve_continuous_are(LQ_A, LQ_B, LQ_Q, LQ_R)
    x = ca.SX.sym("x", 2)
    u = ca.SX.sym("u", 1)
    f = ca.Function("f", [x, u], [ca.DM(LQ_A) @ x + ca.DM(LQ_B) @ u], ["x", "u"], ["xdot"])
    return OcpProblem(dynamics=f, Q=LQ_Q, R=LQ_R, P=P), P


@pytest.fixture
def lq() -> tuple[OcpProblem, np.ndarray]:
    return lq_problem()


PG_URL = os.environ.get("OCPTUNE_TEST_PG_URL", "postgresql://postgres@127.0.0.1:5432/test")


@pytest.fixture(scope="module")
def pg_url() -> str:
    """The real PostgreSQL of this machine and of CI; its absence is a failure, not a skip."""
    from ocptune.storage import StorageError, make_storage

    try:
        make_storage(PG_URL, create_tables=True)
    except StorageError as exc:
        pytest.fail(
            f"PostgreSQL is required at {PG_URL} (set OCPTUNE_TEST_PG_URL to another one): {exc}"
        )
    return PG_URL


#: converged solves for comparisons between methods and solvers
TIGHT_OPTIONS = SolverOptions(max_iter=200, tol=1e-9)


@pytest.fixture(scope="module")
def pendulum1():
    """The registered 1-joint pendulum set-up (model, OCP, x0, reference)."""
    return get_model("pendulum1")


@pytest.fixture(scope="session")
def cartpole_fmus(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    """The cart-pole plant exported by pythonfmu (``"2.0"``) and pythonfmu3 (``"3.0"``),
    built once per session (tests/_cartpole.py)."""
    from tests._cartpole import build_cartpole_fmus

    return build_cartpole_fmus(tmp_path_factory.mktemp("cartpole-fmus"))


@pytest.fixture
def no_evaluation(monkeypatch: pytest.MonkeyPatch) -> None:
    """Any evaluation process or in-process evaluator raises: a worker that must exit at
    once is shown to do no work, by count, not by a wall-clock limit a loaded machine can
    miss (issue 25)."""
    from ocptune.tuner import _sandbox, objective

    def refuse(*args: Any, **kwargs: Any) -> Any:
        raise AssertionError("the worker started an evaluation")

    monkeypatch.setattr(_sandbox.Sandbox, "_start", refuse)
    monkeypatch.setattr(_sandbox.Sandbox, "evaluate", refuse)
    monkeypatch.setattr(objective.Evaluator, "__init__", refuse)
