"""Quadrature and differentiation: exactness degrees and defining polynomials."""

from __future__ import annotations

import numpy as np
import pytest
from numpy.polynomial import legendre as L
from numpy.polynomial import polynomial as P

from ocptune.mpc.collocation import (
    differentiation_matrix,
    interpolation_matrix,
    lgl_points,
    lgr_points,
    scheme,
)

RNG = np.random.default_rng(0)


def _exact_integral(coef: np.ndarray) -> float:
    antider = P.polyint(coef)
    return float(P.polyval(1.0, antider) - P.polyval(-1.0, antider))


@pytest.mark.parametrize("n", range(1, 12))
def test_lgr_nodes_are_roots_and_include_minus_one(n: int) -> None:
    tau, _ = lgr_points(n)
    assert tau[0] == -1.0
    assert np.all(np.diff(tau) > 0)
    c = np.zeros(n + 1)
    c[n] = c[n - 1] = 1.0
    assert np.max(np.abs(L.legval(tau, c))) < 1e-12


@pytest.mark.parametrize("n", range(2, 12))
def test_lgl_nodes_are_roots_of_defining_polynomial(n: int) -> None:
    tau, _ = lgl_points(n)
    assert tau[0] == -1.0 and tau[-1] == 1.0
    c = np.zeros(n)
    c[n - 1] = 1.0
    dP = L.legder(c)
    interior = tau[1:-1]
    if interior.size:
        assert np.max(np.abs(L.legval(interior, dP))) < 1e-11


@pytest.mark.parametrize("n", range(1, 10))
def test_lgr_exact_to_degree_2n_minus_2_not_beyond(n: int) -> None:
    tau, w = lgr_points(n)
    for deg in range(2 * n - 1):
        coef = np.zeros(deg + 1)
        coef[deg] = 1.0
        assert w @ P.polyval(tau, coef) == pytest.approx(_exact_integral(coef), abs=1e-12)
    coef = np.zeros(2 * n)
    coef[2 * n - 1] = 1.0  # degree 2n − 1 is odd: use a shifted monomial to avoid symmetry
    shifted = P.polyfromroots([0.3] * (2 * n - 1))
    assert abs(w @ P.polyval(tau, shifted) - _exact_integral(shifted)) > 1e-8


@pytest.mark.parametrize("n", range(2, 10))
def test_lgl_exact_to_degree_2n_minus_3_not_beyond(n: int) -> None:
    tau, w = lgl_points(n)
    for deg in range(2 * n - 2):
        coef = RNG.standard_normal(deg + 1)
        assert w @ P.polyval(tau, coef) == pytest.approx(_exact_integral(coef), abs=1e-11)
    even = P.polyfromroots([0.0] * (2 * n - 2))  # τ^(2n−2): not integrated exactly
    assert abs(w @ P.polyval(tau, even) - _exact_integral(even)) > 1e-8


@pytest.mark.parametrize("m", range(1, 9))
def test_differentiation_matrix_exact_for_degree_m_minus_1(m: int) -> None:
    tau_i = np.sort(RNG.uniform(-1, 1, m))
    tau_c = RNG.uniform(-1, 1, 5)
    D = differentiation_matrix(tau_i, tau_c)
    assert D.shape == (5, m)
    for deg in range(m):
        coef = RNG.standard_normal(deg + 1)
        np.testing.assert_allclose(
            D @ P.polyval(tau_i, coef), P.polyval(tau_c, P.polyder(coef)), atol=1e-9
        )


def test_lgr_two_node_differentiation_matrix_rows_sum_to_zero() -> None:
    # Seed eq. B.3 prints the first row as (−5/4, 5/4, −1), whose sum is not 0; the
    # derivative of the Lagrange basis on (−1, 1/3, 1) at −1 is (−5/4, 9/4, −1).
    s = scheme("lgr", 2)
    np.testing.assert_allclose(s.tau_colloc, [-1.0, 1.0 / 3.0])
    np.testing.assert_allclose(s.D, [[-1.25, 2.25, -1.0], [-0.25, -0.75, 1.0]], atol=1e-13)
    np.testing.assert_allclose(s.D.sum(axis=1), 0.0, atol=1e-13)


def test_interpolation_matrix_reproduces_polynomials() -> None:
    tau, _ = lgr_points(5)
    interp = np.append(tau, 1.0)
    coef = RNG.standard_normal(6)
    t = np.linspace(-1, 1, 11)
    np.testing.assert_allclose(
        interpolation_matrix(interp, t) @ P.polyval(interp, coef),
        P.polyval(t, coef),
        atol=1e-11,
    )


@pytest.mark.parametrize("bad", [0, -1])
def test_invalid_node_counts_are_refused(bad: int) -> None:
    with pytest.raises(ValueError, match="n >= 1"):
        lgr_points(bad)
    with pytest.raises(ValueError, match="n >= 2"):
        lgl_points(1)
    with pytest.raises(ValueError, match="family"):
        scheme("gauss", 3)
    with pytest.raises(ValueError, match="distinct"):
        differentiation_matrix(np.array([0.0, 0.0]), np.array([0.5]))
