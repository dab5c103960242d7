"""LQR-based terminal ingredients (terminal cost and region) for stabilising MPC.

Implements the construction of Chen & Allgöwer (thesis section 2.4.1): the
terminal region is the ellipsoid ``{x : (x - x_eq)^T P (x - x_eq) <= alpha}``
and the terminal cost ``(x - x_eq)^T P (x - x_eq)``.
"""

from __future__ import annotations

import dataclasses

import casadi
import numpy as np
import scipy.linalg
from numpy.typing import ArrayLike

from ocptune.mpc.errors import InvalidProblemError
from ocptune.mpc.models._model import Model

__all__ = ["TerminalIngredients", "linearize", "lqr_terminal_ingredients", "sample_in_ellipsoid"]


@dataclasses.dataclass(frozen=True, kw_only=True)
class TerminalIngredients:
    """Terminal cost/region from an LQR design.

    Attributes
    ----------
    P : ndarray, shape (nx, nx)
        Symmetric positive definite solution of the continuous-time algebraic
        Riccati equation; terminal cost ``(x - x_eq)^T P (x - x_eq)``.
    K : ndarray, shape (nu, nx)
        LQR gain, local control law ``u = u_eq - K (x - x_eq)``.
    alpha : float
        Level of the terminal region ``(x - x_eq)^T P (x - x_eq) <= alpha``
        (``inf`` if the input box is unbounded in every direction).
    """

    P: np.ndarray
    K: np.ndarray
    alpha: float


def linearize(model: Model, x_eq: ArrayLike, u_eq: ArrayLike) -> tuple[np.ndarray, np.ndarray]:
    """Jacobians ``A = df/dx`` (nx, nx) and ``B = df/du`` (nx, nu) at ``(x_eq, u_eq)``."""
    x = casadi.MX.sym("x", model.nx)  # MX works for SX- and MX-based dynamics
    u = casadi.MX.sym("u", model.nu)
    xdot = model.dynamics(x, u)
    jac = casadi.Function(
        f"{model.name}_linearization",
        [x, u],
        [casadi.jacobian(xdot, x), casadi.jacobian(xdot, u)],
    )
    A, B = jac(np.asarray(x_eq, dtype=float), np.asarray(u_eq, dtype=float))
    return np.array(A, dtype=float), np.array(B, dtype=float)


def _vector(value: ArrayLike, n: int, name: str) -> np.ndarray:
    arr = np.asarray(value, dtype=float)
    if arr.ndim == 0:
        arr = np.full(n, float(arr))
    arr = arr.reshape(-1) if arr.shape in ((n, 1), (1, n)) else arr
    if arr.shape != (n,):
        raise InvalidProblemError(f"`{name}` must have shape ({n},), but got {np.shape(value)}.")
    return arr


def _matrix(value: ArrayLike, n: int, name: str) -> np.ndarray:
    arr = np.atleast_2d(np.asarray(value, dtype=float))
    if arr.shape != (n, n):
        raise InvalidProblemError(
            f"`{name}` must have shape ({n}, {n}), but got {np.shape(value)}."
        )
    if not np.allclose(arr, arr.T):
        raise InvalidProblemError(f"`{name}` must be symmetric.")
    return 0.5 * (arr + arr.T)


def lqr_terminal_ingredients(
    model: Model,
    x_eq: ArrayLike,
    u_eq: ArrayLike,
    Q: ArrayLike,
    R: ArrayLike,
    *,
    u_max: ArrayLike,
    u_min: ArrayLike | None = None,
) -> TerminalIngredients:
    """Terminal cost ``P``, LQR gain ``K`` and region level ``alpha``.

    ``model.dynamics`` is linearised at the equilibrium ``(x_eq, u_eq)`` with
    CasADi jacobians, ``P`` solves ``A^T P + P A - P B R^-1 B^T P + Q = 0`` and
    ``K = R^-1 B^T P``. ``alpha`` is the largest level such that the LQR law
    ``u = u_eq - K (x - x_eq)`` satisfies ``u_min <= u <= u_max`` on the whole
    ellipsoid ``(x - x_eq)^T P (x - x_eq) <= alpha``::

        alpha = min_i margin_i^2 / (K_i P^-1 K_i^T),
        margin_i = min(u_max_i - u_eq_i, u_eq_i - u_min_i).

    This is the input-constraint part of the Chen & Allgöwer construction; the
    ellipsoid is not shrunk further to dominate the linearisation error, so the
    nonlinear invariance of the region is not certified here.

    Works for any model whose linearisation ``(A, B)`` is stabilisable (and
    ``(Q^1/2, A)`` has no unobservable modes on the imaginary axis); no model is
    special-cased. Models with redundant coordinates, such as the 13-state
    spacecraft with a unit quaternion, have a marginal direction (the quaternion
    norm, here ``qw`` at ``q = (1, 0, 0, 0)``) that no input can move. No choice
    of ``Q`` makes such a linearisation stabilisable; the caller must pass a
    reduced model (e.g. with the quaternion vector part as attitude error) or
    otherwise regularised dynamics, and this function raises ``InvalidProblemError`` for
    the full model.

    Parameters
    ----------
    model:
        Continuous-time model.
    x_eq : array_like, shape (nx,)
        Equilibrium state (``f(x_eq, u_eq) = 0``, not checked).
    u_eq : array_like, shape (nu,)
        Equilibrium input, strictly inside the input box.
    Q : array_like, shape (nx, nx)
        Symmetric positive semi-definite state weight.
    R : array_like, shape (nu, nu)
        Symmetric positive definite input weight.
    u_max : array_like, shape (nu,) or scalar
        Upper input bounds (same units as ``u``); ``inf`` allowed.
    u_min : array_like, shape (nu,) or scalar, optional
        Lower input bounds; defaults to ``-u_max``.

    Returns
    -------
    TerminalIngredients

    Raises
    ------
    InvalidProblemError
        On wrong shapes, if ``u_eq`` is not strictly inside the bounds or if no
        stabilising Riccati solution exists (``(A, B)`` not stabilisable).
    """
    nx, nu = model.nx, model.nu
    x_eq = _vector(x_eq, nx, "x_eq")
    u_eq = _vector(u_eq, nu, "u_eq")
    Q = _matrix(Q, nx, "Q")
    R = _matrix(R, nu, "R")
    u_max = _vector(u_max, nu, "u_max")
    u_min = -u_max if u_min is None else _vector(u_min, nu, "u_min")
    if np.linalg.eigvalsh(R).min() <= 0:
        raise InvalidProblemError("`R` must be positive definite.")
    if np.linalg.eigvalsh(Q).min() < -1e-12 * max(1.0, np.abs(Q).max()):
        raise InvalidProblemError("`Q` must be positive semi-definite.")
    margin = np.minimum(u_max - u_eq, u_eq - u_min)
    if np.any(~(margin > 0)):
        raise InvalidProblemError(
            f"`u_eq` must lie strictly inside [u_min, u_max], but got margins {margin.tolist()}."
        )

    A, B = linearize(model, x_eq, u_eq)
    not_stabilisable = InvalidProblemError(
        f"No stabilising solution of the Riccati equation for model {model.name!r}: "
        "the linearisation (A, B) is not stabilisable (or Q leaves an imaginary-axis "
        "mode unobservable)."
    )
    try:
        P = scipy.linalg.solve_continuous_are(A, B, Q, R)
    except (np.linalg.LinAlgError, ValueError) as exc:
        raise not_stabilisable from exc
    P = 0.5 * (P + P.T)
    K = np.linalg.solve(R, B.T @ P)
    if (
        not np.all(np.isfinite(P))
        or np.linalg.eigvalsh(P).min() <= 0
        or np.linalg.eigvals(A - B @ K).real.max() >= 0
    ):
        raise not_stabilisable

    # K_i P^-1 K_i^T for every input row i.
    gain_norm = np.einsum("ij,ji->i", K, np.linalg.solve(P, K.T))
    with np.errstate(divide="ignore"):
        levels = np.where(gain_norm > 0, margin**2 / gain_norm, np.inf)
    alpha = float(np.min(levels))

    P.setflags(write=False)
    K.setflags(write=False)
    return TerminalIngredients(P=P, K=K, alpha=alpha)


def sample_in_ellipsoid(
    P: ArrayLike,
    alpha: float,
    center: ArrayLike,
    n: int,
    rng: np.random.Generator,
) -> np.ndarray:
    """Uniform samples in ``{x : (x - center)^T P (x - center) <= alpha}``.

    A uniform point ``w`` in the unit ball (normalised Gaussian direction,
    radius ``U^(1/nx)``) is mapped through ``x = center + L^-T w`` with
    ``L L^T = P / alpha`` (Cholesky).

    Parameters
    ----------
    P : array_like, shape (nx, nx)
        Symmetric positive definite matrix.
    alpha : float
        Positive, finite level.
    center : array_like, shape (nx,)
    n : int
        Number of samples.
    rng : numpy.random.Generator

    Returns
    -------
    ndarray, shape (n, nx)
    """
    P = np.atleast_2d(np.asarray(P, dtype=float))
    nx = P.shape[0]
    if P.shape != (nx, nx):
        raise InvalidProblemError(f"`P` must be square, but got shape {P.shape}.")
    center = _vector(center, nx, "center")
    if not (np.isfinite(alpha) and alpha > 0):
        raise InvalidProblemError(f"`alpha` must be positive and finite, but got {alpha}.")
    if n < 0:
        raise InvalidProblemError(f"`n` must be non-negative, but got {n}.")
    try:
        L = np.linalg.cholesky(0.5 * (P + P.T) / alpha)
    except np.linalg.LinAlgError as exc:
        raise InvalidProblemError("`P` must be positive definite.") from exc
    direction = rng.standard_normal((n, nx))
    direction /= np.linalg.norm(direction, axis=1, keepdims=True)
    w = direction * rng.random((n, 1)) ** (1.0 / nx)
    z = scipy.linalg.solve_triangular(L.T, w.T, lower=False).T
    return center + z
