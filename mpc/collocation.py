"""Collocation mathematics: Legendre-Gauss-Radau/-Lobatto nodes, weights, Lagrange bases.

Everything here is computed, never typed in: nodes are roots of the defining Legendre
polynomials (found with numpy's Legendre class and polished by Newton steps), weights are
integrals of the Lagrange basis, differentiation matrices are derivatives of the Lagrange
basis. All functions work on the reference interval τ ∈ [−1, 1] (seed eq. 2.4).

The LGR family used throughout is the *left* one (Radau IA in the seed's words): the nodes
include τ = −1, so that one node per interval gives explicit Euler (seed B.1.1).
CasADi's ``collocation_points(d, "radau")`` is the right-end family (Radau IIA); with it
N_l = 1 would be implicit Euler, which is why we do not use it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.polynomial import legendre as npleg

from ocptune.mpc.errors import InvalidDiscretizationError

__all__ = [
    "CollocationScheme",
    "barycentric_weights",
    "differentiation_matrix",
    "interpolation_matrix",
    "lgl_points",
    "lgr_points",
    "quadrature_weights",
    "scheme",
]


def _check_n(n: int, minimum: int) -> None:
    if not isinstance(n, int | np.integer) or n < minimum:
        raise InvalidDiscretizationError(
            f"`n >= {minimum}` must hold for this node family, but got {n=}."
        )


def _polish_roots(poly: npleg.Legendre, roots: np.ndarray) -> np.ndarray:
    """A few Newton steps on the roots of a Legendre series (roots() alone loses digits)."""
    d = poly.deriv()
    r = np.sort(np.real(roots))
    for _ in range(3):
        dr = d(r)
        step = np.where(np.abs(dr) > 0, poly(r) / np.where(dr == 0, 1.0, dr), 0.0)
        r = r - step
    return r


def lgr_points(n: int) -> tuple[np.ndarray, np.ndarray]:
    """Legendre-Gauss-Radau nodes including τ = −1, and their quadrature weights.

    Parameters
    ----------
    n : int
        Number of nodes, ``n >= 1``.

    Returns
    -------
    tau : ndarray, shape (n,)
        Roots of ``P_n(τ) + P_{n−1}(τ)`` in increasing order, ``tau[0] == -1``.
    w : ndarray, shape (n,)
        Weights with ``∫_{−1}^{1} p(τ) dτ = w @ p(tau)`` for every polynomial of degree
        ``≤ 2n − 2``.
    """
    _check_n(n, 1)
    if n == 1:
        return np.array([-1.0]), np.array([2.0])
    coef = np.zeros(n + 1)
    coef[n] = 1.0
    coef[n - 1] = 1.0
    poly = npleg.Legendre(coef)
    interior = _polish_roots(poly, poly.roots())
    tau = np.concatenate(([-1.0], interior[1:]))  # the smallest root is −1 exactly
    tau.sort()
    return tau, quadrature_weights(tau)


def lgl_points(n: int) -> tuple[np.ndarray, np.ndarray]:
    """Legendre-Gauss-Lobatto nodes, including both ends, and their quadrature weights.

    Parameters
    ----------
    n : int
        Number of nodes, ``n >= 2``.

    Returns
    -------
    tau : ndarray, shape (n,)
        Roots of ``(1 − τ²) P'_{n−1}(τ)`` in increasing order.
    w : ndarray, shape (n,)
        Weights exact for polynomials of degree ``≤ 2n − 3``.
    """
    _check_n(n, 2)
    if n == 2:
        tau = np.array([-1.0, 1.0])
    else:
        coef = np.zeros(n)
        coef[n - 1] = 1.0
        dpoly = npleg.Legendre(coef).deriv()
        interior = _polish_roots(dpoly, dpoly.roots())
        tau = np.concatenate(([-1.0], interior, [1.0]))
    return tau, quadrature_weights(tau)


def barycentric_weights(tau: np.ndarray) -> np.ndarray:
    """Barycentric weights ``1 / Π_{j≠i}(τ_i − τ_j)`` of the Lagrange basis on ``tau``."""
    tau = np.asarray(tau, dtype=float)
    diff = tau[:, None] - tau[None, :]
    np.fill_diagonal(diff, 1.0)
    return 1.0 / np.prod(diff, axis=1)


def _check_distinct(tau: np.ndarray, name: str) -> np.ndarray:
    tau = np.asarray(tau, dtype=float).ravel()
    if tau.size == 0:
        raise InvalidDiscretizationError(
            f"`{name}` must contain at least one point, but got {tau!r}."
        )
    if np.unique(tau).size != tau.size:
        raise InvalidDiscretizationError(f"`{name}` must contain distinct points, but got {tau!r}.")
    return tau


def interpolation_matrix(tau_interp: np.ndarray, tau_eval: np.ndarray) -> np.ndarray:
    """Values of the Lagrange basis on ``tau_interp`` at ``tau_eval``.

    Returns
    -------
    L : ndarray, shape (len(tau_eval), len(tau_interp))
        ``L[k, i] = L_i(tau_eval[k])``, so ``L @ X`` interpolates node values ``X``.
    """
    tau_interp = _check_distinct(tau_interp, "tau_interp")
    tau_eval = np.asarray(tau_eval, dtype=float).ravel()
    n = tau_interp.size
    out = np.empty((tau_eval.size, n))
    for i in range(n):
        others = np.delete(tau_interp, i)
        out[:, i] = np.prod(
            (tau_eval[:, None] - others[None, :]) / (tau_interp[i] - others[None, :]), axis=1
        )
    return out


def differentiation_matrix(tau_interp: np.ndarray, tau_colloc: np.ndarray) -> np.ndarray:
    """Derivatives of the Lagrange basis on ``tau_interp`` at the points ``tau_colloc``.

    Parameters
    ----------
    tau_interp : ndarray, shape (m,)
        Distinct interpolation points (they define the basis ``L_1..L_m``).
    tau_colloc : ndarray, shape (k,)
        Points at which the derivatives are taken (collocation points).

    Returns
    -------
    D : ndarray, shape (k, m)
        ``D[j, i] = L_i'(tau_colloc[j])`` (seed eqs. 2.41 and 2.46); ``D @ X`` is exact for
        polynomial data of degree ``≤ m − 1``.
    """
    tau_interp = _check_distinct(tau_interp, "tau_interp")
    tau_colloc = np.asarray(tau_colloc, dtype=float).ravel()
    m = tau_interp.size
    out = np.zeros((tau_colloc.size, m))
    for i in range(m):
        # L_i' = L_i * Σ_{k≠i} 1/(τ − τ_k), written as a sum of products to stay exact at nodes.
        others = np.delete(tau_interp, i)
        denom = np.prod(tau_interp[i] - others)
        for k in range(others.size):
            rest = np.delete(others, k)
            out[:, i] += np.prod(tau_colloc[:, None] - rest[None, :], axis=1)
        out[:, i] /= denom
    return out


def quadrature_weights(tau: np.ndarray) -> np.ndarray:
    """Interpolatory quadrature weights ``w_i = ∫_{−1}^{1} L_i(τ) dτ`` (seed eq. 2.3)."""
    tau = _check_distinct(tau, "tau")
    n = tau.size
    # Gauss-Legendre with n points integrates the degree n−1 basis exactly.
    xg, wg = npleg.leggauss(max(n, 1))
    return wg @ interpolation_matrix(tau, xg)


@dataclass(frozen=True, kw_only=True)
class CollocationScheme:
    """One interval's collocation data on τ ∈ [−1, 1].

    Attributes
    ----------
    family : str
        ``"lgr"`` (nodes incl. τ = −1, plus the non-collocated end τ = 1) or ``"lgl"``.
    tau_colloc : ndarray, shape (n,)
        Collocation points, also the points of the cost quadrature.
    weights : ndarray, shape (n,)
        Quadrature weights on ``tau_colloc``.
    tau_interp : ndarray, shape (m,)
        Interpolation points of the state polynomial: ``tau_colloc`` plus τ = 1 for LGR
        (m = n + 1), ``tau_colloc`` for LGL (m = n).
    D : ndarray, shape (n, m)
        Differentiation matrix, ``(2 / h) D X = F`` are the defects.
    """

    family: str
    tau_colloc: np.ndarray
    weights: np.ndarray
    tau_interp: np.ndarray
    D: np.ndarray

    @property
    def n_colloc(self) -> int:
        return int(self.tau_colloc.size)

    @property
    def n_interp(self) -> int:
        return int(self.tau_interp.size)


def scheme(family: str, n: int) -> CollocationScheme:
    """Build the collocation scheme of ``family`` (``"lgr"`` or ``"lgl"``) with ``n`` nodes."""
    if family == "lgr":
        tau, w = lgr_points(n)
        interp = np.append(tau, 1.0)
    elif family == "lgl":
        tau, w = lgl_points(n)
        interp = tau
    else:
        raise InvalidDiscretizationError(
            f"`family` must be one of ('lgr', 'lgl'), but got {family=!r}."
        )
    return CollocationScheme(
        family=family,
        tau_colloc=tau,
        weights=w,
        tau_interp=interp,
        D=differentiation_matrix(interp, tau),
    )
