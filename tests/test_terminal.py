from __future__ import annotations

from typing import Any

import casadi
import numpy as np
import pytest

from ocptune.mpc.models import Model, pendulum1, pendulum3, spacecraft
from ocptune.mpc.terminal import TerminalIngredients, lqr_terminal_ingredients, sample_in_ellipsoid


def linear_model(A: np.ndarray, B: np.ndarray, name: str = "linear") -> Model:
    nx, nu = B.shape
    x, u = casadi.SX.sym("x", nx), casadi.SX.sym("u", nu)
    fn = casadi.Function(
        name, [x, u], [casadi.mtimes(A, x) + casadi.mtimes(B, u)], ["x", "u"], ["xdot"]
    )
    return Model(
        name=name,
        dynamics=fn,
        state_names=tuple(f"x{i}" for i in range(nx)),
        input_names=tuple(f"u{i}" for i in range(nu)),
    )


A_DI = np.array([[0.0, 1.0], [0.0, 0.0]])
B_DI = np.array([[0.0], [1.0]])
Q_DI = np.diag([2.0, 0.5])
R_DI = np.array([[0.3]])


@pytest.fixture
def double_integrator() -> tuple[Model, TerminalIngredients]:
    model = linear_model(A_DI, B_DI, "double_integrator")
    return model, lqr_terminal_ingredients(model, [1.0, 0.0], [0.2], Q_DI, R_DI, u_max=1.5)


def test_care_residual(double_integrator) -> None:
    _, ti = double_integrator
    P, K = ti.P, ti.K
    residual = A_DI.T @ P + P @ A_DI - P @ B_DI @ np.linalg.solve(R_DI, B_DI.T @ P) + Q_DI
    np.testing.assert_allclose(residual, 0.0, atol=1e-10)
    # the double integrator's CARE by hand: entries (1,1), (1,2), (2,2) of the residual give
    # p12 = √(q1 r), p11 = p12 p22 / r, p22 = √(r (q2 + 2 p12)); the LQR gain is (p12, p22)/r
    (q1, q2), r = np.diag(Q_DI), R_DI[0, 0]
    p12 = np.sqrt(q1 * r)
    p22 = np.sqrt(r * (q2 + 2 * p12))
    np.testing.assert_allclose(P, [[p12 * p22 / r, p12], [p12, p22]], rtol=1e-10)
    np.testing.assert_allclose(K, [[p12 / r, p22 / r]], rtol=1e-10)
    assert P.shape == (2, 2) and K.shape == (1, 2)
    np.testing.assert_allclose(P, P.T)
    assert np.linalg.eigvalsh(P).min() > 0
    assert np.linalg.eigvals(A_DI - B_DI @ K).real.max() < 0
    assert not P.flags.writeable


def test_alpha_is_tight_and_inputs_within_bounds(double_integrator) -> None:
    _, ti = double_integrator
    P, K, alpha = ti.P, ti.K, ti.alpha
    x_eq, u_eq, u_max, u_min = np.array([1.0, 0.0]), np.array([0.2]), 1.5, -1.5
    margin = min(u_max - u_eq[0], u_eq[0] - u_min)  # = 1.3, the upper bound is active
    # worst-case direction for input 0: dx = P^-1 K_0^T scaled onto the boundary
    d = np.linalg.solve(P, K[0])
    dx = d * np.sqrt(alpha / (d @ P @ d))
    assert dx @ P @ dx == pytest.approx(alpha, rel=1e-12)
    assert (u_eq - K @ (-dx))[0] == pytest.approx(u_max, rel=1e-12)  # exactly on the bound
    assert (u_eq - K @ dx)[0] == pytest.approx(u_eq[0] - margin, rel=1e-12)  # inside [-1.5, .]

    rng = np.random.default_rng(0)
    xs = sample_in_ellipsoid(P, alpha, x_eq, 1000, rng)
    us = u_eq - (xs - x_eq) @ K.T
    assert np.all(us <= u_max) and np.all(us >= u_min)
    # points on the boundary too
    dirs = rng.standard_normal((1000, 2))
    dirs *= np.sqrt(alpha / np.einsum("ij,jk,ik->i", dirs, P, dirs))[:, None]
    us = u_eq - dirs @ K.T
    assert np.all(us <= u_max + 1e-12) and np.all(us >= u_min - 1e-12)
    assert np.max(np.abs(us - u_eq)) > 0.99 * margin  # and nearly reaches it


def test_alpha_multi_input_asymmetric_box() -> None:
    rng = np.random.default_rng(1)
    A = rng.normal(size=(3, 3))
    B = rng.normal(size=(3, 2))
    model = linear_model(A, B)
    u_eq, u_max, u_min = np.array([0.5, -0.1]), np.array([2.0, 1.0]), np.array([-1.0, -3.0])
    ti = lqr_terminal_ingredients(
        model, np.zeros(3), u_eq, np.eye(3), np.eye(2), u_max=u_max, u_min=u_min
    )
    xs = sample_in_ellipsoid(ti.P, ti.alpha, np.zeros(3), 1000, rng)
    us = u_eq - xs @ ti.K.T
    assert np.all(us <= u_max) and np.all(us >= u_min)

    # the largest such level: on the boundary xᵀPx = alpha the box holds, at 1.01 alpha it
    # is left. Boundary points uniform in the whitened coordinates (P = L Lᵀ, x = L⁻ᵀ s):
    # the 0.5 % cap where an input is within 1 % of its extreme gets ~100 of 20 000 points
    s = rng.standard_normal((20_000, 3))
    s /= np.linalg.norm(s, axis=1, keepdims=True)
    boundary = np.linalg.solve(np.linalg.cholesky(ti.P).T, s.T).T * np.sqrt(ti.alpha)

    def box_violation(x: np.ndarray) -> float:
        u = u_eq - x @ ti.K.T
        return float(np.max(np.maximum(u - u_max, u_min - u)))

    assert box_violation(boundary) <= 1e-12
    assert box_violation(np.sqrt(1.01) * boundary) > 0


@pytest.mark.parametrize("nx", [1, 2, 4])
def test_sample_in_ellipsoid_distribution(nx: int) -> None:
    rng = np.random.default_rng(2 + nx)
    L = rng.normal(size=(nx, nx))
    P = L @ L.T + nx * np.eye(nx)
    alpha, center, n = 0.7, rng.normal(size=nx), 4000
    xs = sample_in_ellipsoid(P, alpha, center, n, rng)
    assert xs.shape == (n, nx)
    level = np.einsum("ij,jk,ik->i", xs - center, P, xs - center) / alpha
    assert np.all(level <= 1.0 + 1e-12)
    # uniform in volume: P(radius <= 1/2) = P(level <= 1/4) = 0.5**nx
    p = 0.5**nx
    frac = np.mean(level <= 0.25)
    assert abs(frac - p) <= 3 * np.sqrt(p * (1 - p) / n)
    # the mean of a uniform ellipsoid is its centre
    cov = np.linalg.inv(P) * alpha / (nx + 2)  # covariance of the uniform ellipsoid
    se = np.sqrt(np.diag(cov) / n)
    assert np.all(np.abs(xs.mean(axis=0) - center) <= 4 * se)


def test_pendulum1_thesis_weights() -> None:
    ti = lqr_terminal_ingredients(
        pendulum1(), [np.pi, 0.0], [0.0], np.diag([10.0, 1.0]), [[30 / 2500]], u_max=1.0
    )
    assert 0 < ti.alpha < np.inf
    assert ti.P.shape == (2, 2) and ti.K.shape == (1, 2)


def test_pendulum3_thesis_weights() -> None:
    x_eq = np.r_[np.pi, np.zeros(5)]
    Q = np.diag([10.0, 1.0, 10.0, 1.0, 10.0, 1.0])
    ti = lqr_terminal_ingredients(pendulum3(), x_eq, np.zeros(3), Q, np.eye(3) / 2500, u_max=30.0)
    assert 0 < ti.alpha < np.inf
    assert ti.K.shape == (3, 6)


def test_not_stabilisable_raises() -> None:
    # the second state is uncontrollable and unstable
    model = linear_model(np.array([[0.0, 0.0], [0.0, 1.0]]), np.array([[1.0], [0.0]]))
    with pytest.raises(ValueError, match="stabilis"):
        lqr_terminal_ingredients(model, np.zeros(2), np.zeros(1), np.eye(2), np.eye(1), u_max=1.0)


@pytest.mark.parametrize("q_ww", [1.0, 0.0])
def test_full_quaternion_spacecraft_is_not_stabilisable(q_ww: float) -> None:
    """The quaternion-norm direction is uncontrollable; no Q fixes that."""
    Q = np.eye(13)
    Q[3, 3] = q_ww
    x_eq = np.r_[np.zeros(3), 1.0, np.zeros(9)]
    with pytest.raises(ValueError, match="stabilis"):
        lqr_terminal_ingredients(spacecraft(), x_eq, np.zeros(6), Q, np.eye(6), u_max=1.0)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"x_eq": np.zeros(3)}, "x_eq"),
        ({"u_eq": np.zeros(2)}, "u_eq"),
        ({"Q": np.eye(3)}, "Q"),
        ({"Q": np.array([[1.0, 1.0], [0.0, 1.0]])}, "symmetric"),
        ({"Q": -np.eye(2)}, "semi-definite"),
        ({"R": np.zeros((1, 1))}, "positive definite"),
        ({"u_max": [1.0, 2.0]}, "u_max"),
        ({"u_eq": [2.0]}, "strictly inside"),
        ({"u_min": [0.0]}, "strictly inside"),
    ],
)
def test_invalid_inputs(kwargs, match) -> None:
    model = linear_model(A_DI, B_DI)
    args: dict[str, Any] = {
        "x_eq": np.zeros(2),
        "u_eq": np.zeros(1),
        "Q": np.eye(2),
        "R": np.eye(1),
        "u_max": 1.0,
    }
    args.update(kwargs)
    with pytest.raises(ValueError, match=match):
        lqr_terminal_ingredients(
            model, args.pop("x_eq"), args.pop("u_eq"), args.pop("Q"), args.pop("R"), **args
        )


def test_sample_in_ellipsoid_invalid() -> None:
    rng = np.random.default_rng(0)
    with pytest.raises(ValueError, match="alpha"):
        sample_in_ellipsoid(np.eye(2), 0.0, np.zeros(2), 5, rng)
    with pytest.raises(ValueError, match="positive definite"):
        sample_in_ellipsoid(-np.eye(2), 1.0, np.zeros(2), 5, rng)
    with pytest.raises(ValueError, match="center"):
        sample_in_ellipsoid(np.eye(2), 1.0, np.zeros(3), 5, rng)
