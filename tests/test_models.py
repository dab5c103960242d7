from __future__ import annotations

import casadi
import numpy as np
import pytest
from scipy.integrate import solve_ivp

from ocptune.mpc.models import Model, pendulum, pendulum1, pendulum3, spacecraft
from ocptune.mpc.models.spacecraft import (
    quat_conjugate,
    quat_error_angle,
    quat_multiply,
    quat_to_rotation_matrix,
)

MASS, LENGTH, GRAVITY = 2.5, 0.2, 9.81


def f(model: Model, x: np.ndarray, u: np.ndarray) -> np.ndarray:
    return np.asarray(model.dynamics(x, u), dtype=float).ravel()


def integrate(model: Model, x0: np.ndarray, u: np.ndarray, t_end: float, tol: float = 1e-10):
    sol = solve_ivp(
        lambda t, x: f(model, x, u),
        (0.0, t_end),
        x0,
        method="DOP853",
        rtol=tol,
        atol=tol,
        dense_output=False,
    )
    assert sol.success
    return sol.t, sol.y.T


def pendulum_energy(x: np.ndarray, n: int) -> tuple[float, float]:
    """T and U from the thesis kinematics (mid-point point masses), plain numpy."""
    theta, dtheta = x[:n], x[n:]
    phi, dphi = np.cumsum(theta), np.cumsum(dtheta)
    T = U = 0.0
    yj = vxj = vyj = 0.0  # joint position/velocity at the start of link i
    for i in range(n):
        yi = yj - 0.5 * LENGTH * np.cos(phi[i])
        vxi = vxj + 0.5 * LENGTH * np.cos(phi[i]) * dphi[i]
        vyi = vyj + 0.5 * LENGTH * np.sin(phi[i]) * dphi[i]
        T += 0.5 * MASS * (vxi**2 + vyi**2)
        U += MASS * GRAVITY * yi
        yj -= LENGTH * np.cos(phi[i])
        vxj += LENGTH * np.cos(phi[i]) * dphi[i]
        vyj += LENGTH * np.sin(phi[i]) * dphi[i]
    return T, U


# --------------------------------------------------------------------------- pendulum


def test_pendulum_n1_equals_pendulum1() -> None:
    rng = np.random.default_rng(0)
    p1, pn = pendulum1(), pendulum(1)
    assert (p1.nx, p1.nu) == (pn.nx, pn.nu) == (2, 1)
    for _ in range(50):
        x = rng.uniform(-2 * np.pi, 2 * np.pi, 2)
        u = rng.uniform(-30, 30, 1)
        np.testing.assert_allclose(f(pn, x, u), f(p1, x, u), rtol=1e-12, atol=1e-12)


def test_pendulum1_is_eq_3_2() -> None:
    x, u = np.array([0.3, -1.2]), np.array([0.7])
    expected = [-1.2, -(2 * GRAVITY / LENGTH) * np.sin(0.3) + 4 / (MASS * LENGTH**2) * 0.7]
    np.testing.assert_allclose(f(pendulum1(), x, u), expected, rtol=1e-14)


def test_pendulum3_mass_matrix_spd() -> None:
    """M(theta) = d xdot_dd / d tau inverse; check symmetry and positive definiteness."""
    model = pendulum3()
    x_sym, u_sym = casadi.SX.sym("x", 6), casadi.SX.sym("u", 3)
    # thetadd = M^-1 (tau - ...), so d thetadd / d tau = M^-1.
    minv = casadi.Function(
        "minv", [x_sym, u_sym], [casadi.jacobian(model.dynamics(x_sym, u_sym)[3:], u_sym)]
    )
    rng = np.random.default_rng(1)
    for _ in range(20):
        x = np.r_[rng.uniform(-np.pi, np.pi, 3), rng.normal(size=3)]
        M = np.linalg.inv(np.array(minv(x, np.zeros(3))))
        np.testing.assert_allclose(M, M.T, atol=1e-12)
        assert np.linalg.eigvalsh(M).min() > 0


def test_pendulum3_kinetic_energy_matches_mass_matrix() -> None:
    """T computed independently equals 1/2 thetad^T M thetad with M from the model."""
    model = pendulum3()
    x_sym, u_sym = casadi.SX.sym("x", 6), casadi.SX.sym("u", 3)
    minv = casadi.Function(
        "minv", [x_sym, u_sym], [casadi.jacobian(model.dynamics(x_sym, u_sym)[3:], u_sym)]
    )
    rng = np.random.default_rng(2)
    x = np.r_[rng.uniform(-np.pi, np.pi, 3), rng.normal(size=3)]
    M = np.linalg.inv(np.array(minv(x, np.zeros(3))))
    T, _ = pendulum_energy(x, 3)
    assert 0.5 * x[3:] @ M @ x[3:] == pytest.approx(T, rel=1e-12)


@pytest.mark.parametrize("n", [1, 3])
def test_energy_conservation_without_torque(n: int) -> None:
    model = pendulum(n)
    rng = np.random.default_rng(3 + n)
    x0 = np.r_[rng.uniform(-np.pi, np.pi, n), rng.uniform(-2, 2, n)]
    _, xs = integrate(model, x0, np.zeros(n), 1.0)
    energy = np.array([sum(pendulum_energy(x, n)) for x in xs])
    scale = max(abs(energy[0]), MASS * GRAVITY * LENGTH)
    assert np.max(np.abs(energy - energy[0])) / scale < 1e-6


def test_work_energy_theorem_constant_torque() -> None:
    """d/dt (T + U) = tau^T thetad, so E(t) - E(0) = tau^T (theta(t) - theta(0))."""
    n = 3
    model = pendulum3()
    rng = np.random.default_rng(7)
    x0 = np.r_[rng.uniform(-np.pi, np.pi, n), rng.uniform(-1, 1, n)]
    tau = np.array([0.8, -0.5, 0.3])
    _, xs = integrate(model, x0, tau, 1.0)
    energy = np.array([sum(pendulum_energy(x, n)) for x in xs])
    work = (xs[:, :n] - x0[:n]) @ tau
    scale = max(abs(energy[0]), np.max(np.abs(work)), MASS * GRAVITY * LENGTH)
    assert np.max(np.abs(energy - energy[0] - work)) / scale < 1e-6
    assert np.max(np.abs(work)) > 1e-2  # the torque did do work


@pytest.mark.parametrize("n", [1, 3])
def test_upright_and_hanging_are_equilibria(n: int) -> None:
    model = pendulum(n)
    upright = np.zeros(2 * n)
    upright[0] = np.pi
    np.testing.assert_allclose(f(model, upright, np.zeros(n)), 0.0, atol=1e-12)
    np.testing.assert_allclose(f(model, np.zeros(2 * n), np.zeros(n)), 0.0, atol=1e-12)


def test_pendulum_metadata() -> None:
    model = pendulum3()
    assert model.name == "pendulum3"
    assert (model.nx, model.nu) == (6, 3)
    assert model.state_names == ("theta1", "theta2", "theta3", "dtheta1", "dtheta2", "dtheta3")
    assert model.input_names == ("tau1", "tau2", "tau3")
    assert model.parameters["mass"] == 2.5 and model.parameters["length"] == 0.2
    assert model.dynamics.is_a("SXFunction")


@pytest.mark.parametrize("n", [0, -1, 1.5, True])
def test_pendulum_invalid_n_joints(n) -> None:
    with pytest.raises(ValueError, match="n_joints"):
        pendulum(n)


def test_pendulum_invalid_parameters() -> None:
    with pytest.raises(ValueError, match="mass"):
        pendulum(2, mass=0.0)
    with pytest.raises(ValueError, match="length"):
        pendulum1(length=-1.0)


# --------------------------------------------------------------------------- spacecraft

J = np.diag([20.0, 25.0, 30.0])
SC_MASS = 150.0


def random_unit_quaternion(rng: np.random.Generator) -> np.ndarray:
    q = rng.normal(size=4)
    return q / np.linalg.norm(q)


def test_spacecraft_metadata() -> None:
    model = spacecraft()
    assert (model.nx, model.nu) == (13, 6)
    assert model.parameters["mass"] == SC_MASS
    assert [model.parameters[k] for k in ("Jxx", "Jyy", "Jzz")] == [20.0, 25.0, 30.0]


def test_quaternion_norm_preserved_constant_omega() -> None:
    model = spacecraft()
    rng = np.random.default_rng(10)
    w = np.array([0.3, -0.2, 0.5])
    tau = np.cross(w, J @ w)  # cancels the gyroscopic term -> omega stays constant
    x0 = np.r_[np.zeros(3), random_unit_quaternion(rng), np.zeros(3), w]
    _, xs = integrate(model, x0, np.r_[np.zeros(3), tau], 10.0, tol=1e-12)
    np.testing.assert_allclose(xs[:, 10:], np.tile(w, (len(xs), 1)), atol=1e-10)
    np.testing.assert_allclose(np.linalg.norm(xs[:, 3:7], axis=1), 1.0, atol=1e-8)


def test_angular_momentum_conserved_without_torque() -> None:
    model = spacecraft()
    rng = np.random.default_rng(11)
    x0 = np.r_[np.zeros(3), random_unit_quaternion(rng), np.zeros(3), [0.4, -0.3, 0.2]]
    _, xs = integrate(model, x0, np.zeros(6), 20.0, tol=1e-12)
    H = np.einsum("tij,jk,tk->ti", quat_to_rotation_matrix(xs[:, 3:7]), J, xs[:, 10:])
    assert np.linalg.norm(np.ptp(xs[:, 10:], axis=0)) > 0.1  # body rates do change
    tol = 1e-8 * float(np.linalg.norm(H[0]))
    np.testing.assert_allclose(H, np.tile(H[0], (len(H), 1)), atol=tol)


def test_constant_force_translation() -> None:
    model = spacecraft()
    rng = np.random.default_rng(12)
    p0, v0, force = rng.normal(size=3), rng.normal(size=3), np.array([2.0, -1.0, 0.5])
    x0 = np.r_[p0, random_unit_quaternion(rng), v0, [0.1, 0.2, -0.1]]
    ts, xs = integrate(model, x0, np.r_[force, np.zeros(3)], 5.0)
    np.testing.assert_allclose(xs[:, 7:10], v0 + np.outer(ts, force) / SC_MASS, atol=1e-9)
    np.testing.assert_allclose(
        xs[:, 0:3], p0 + np.outer(ts, v0) + 0.5 * np.outer(ts**2, force) / SC_MASS, atol=1e-9
    )


@pytest.mark.parametrize("axis", [0, 1, 2])
def test_principal_axis_rotation_matches_quaternion_exp(axis: int) -> None:
    model = spacecraft()
    rng = np.random.default_rng(13 + axis)
    rate = 0.7
    w = np.zeros(3)
    w[axis] = rate
    q0 = random_unit_quaternion(rng)
    x0 = np.r_[np.zeros(3), q0, np.zeros(3), w]
    ts, xs = integrate(model, x0, np.zeros(6), 4.0, tol=1e-12)
    e = np.zeros((len(ts), 4))
    e[:, 0] = np.cos(0.5 * rate * ts)
    e[:, 1 + axis] = np.sin(0.5 * rate * ts)
    np.testing.assert_allclose(xs[:, 3:7], quat_multiply(q0, e), atol=1e-9)
    np.testing.assert_allclose(
        quat_error_angle(xs[:, 3:7], q0), np.abs(np.angle(np.exp(1j * rate * ts))), atol=1e-8
    )


def test_spacecraft_invalid_parameters() -> None:
    with pytest.raises(ValueError, match="mass"):
        spacecraft(mass=-1.0)
    with pytest.raises(ValueError, match="inertia"):
        spacecraft(inertia=(1.0, -2.0, 3.0))
    with pytest.raises(ValueError, match="inertia"):
        spacecraft(inertia=(1.0, 2.0))


def test_spacecraft_full_inertia_matrix() -> None:
    Jfull = np.array([[20.0, 1.0, 0.5], [1.0, 25.0, -0.3], [0.5, -0.3, 30.0]])
    model = spacecraft(inertia=Jfull)
    w, tau = np.array([0.1, -0.4, 0.3]), np.array([0.2, 0.1, -0.3])
    xdot = f(model, np.r_[np.zeros(3), 1, 0, 0, 0, np.zeros(3), w], np.r_[np.zeros(3), tau])
    np.testing.assert_allclose(Jfull @ xdot[10:] + np.cross(w, Jfull @ w), tau, atol=1e-12)


# --------------------------------------------------------------------------- quaternions


def test_quaternion_helpers() -> None:
    rng = np.random.default_rng(20)
    a, b, c = (random_unit_quaternion(rng) for _ in range(3))
    identity = np.array([1.0, 0, 0, 0])
    np.testing.assert_allclose(quat_multiply(a, quat_conjugate(a)), identity, atol=1e-15)
    np.testing.assert_allclose(
        quat_multiply(quat_multiply(a, b), c), quat_multiply(a, quat_multiply(b, c)), atol=1e-15
    )
    # R is a homomorphism, orthonormal with det 1
    Ra, Rb = quat_to_rotation_matrix(a), quat_to_rotation_matrix(b)
    np.testing.assert_allclose(quat_to_rotation_matrix(quat_multiply(a, b)), Ra @ Rb, atol=1e-14)
    np.testing.assert_allclose(Ra @ Ra.T, np.eye(3), atol=1e-14)
    assert np.linalg.det(Ra) == pytest.approx(1.0)
    # rotation by +90 deg about z maps x to y
    qz = np.array([np.cos(np.pi / 4), 0, 0, np.sin(np.pi / 4)])
    np.testing.assert_allclose(quat_to_rotation_matrix(qz) @ [1, 0, 0], [0, 1, 0], atol=1e-15)
    # v' = q (x) (0, v) (x) q*  agrees with R(q) v
    v = rng.normal(size=3)
    rotated = quat_multiply(quat_multiply(a, np.r_[0, v]), quat_conjugate(a))
    np.testing.assert_allclose(rotated[1:], Ra @ v, atol=1e-14)


def test_quat_error_angle() -> None:
    rng = np.random.default_rng(21)
    q_ref = random_unit_quaternion(rng)
    for angle in [0.0, 0.3, 2.0, np.pi - 1e-6, np.pi, 4.0]:
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        dq = np.r_[np.cos(angle / 2), np.sin(angle / 2) * axis]
        q = quat_multiply(q_ref, dq)
        expected = 2 * np.pi - angle if angle > np.pi else angle
        for sq, sr in [(1, 1), (-1, 1), (1, -1), (-1, -1)]:
            assert quat_error_angle(sq * q, sr * q_ref) == pytest.approx(expected, abs=1e-7)
    assert isinstance(quat_error_angle(q_ref, q_ref), float)


# --------------------------------------------------------------------------- Model validation


def _fn(nx: int, nu: int, names_in=("x", "u"), names_out=("xdot",), nout: int | None = None):
    x, u = casadi.SX.sym("x", nx), casadi.SX.sym("u", nu)
    out = casadi.vertcat(x, casadi.SX.zeros(max((nout or nx) - nx, 0)))[: (nout or nx)]
    return casadi.Function("fn", [x, u], [out], list(names_in), list(names_out))


def test_model_valid() -> None:
    m = Model(
        name="m",
        dynamics=_fn(2, 1),
        state_names=("a", "b"),
        input_names=("c",),
        parameters={"k": 1.0},
    )
    assert (m.nx, m.nu) == (2, 1)
    with pytest.raises(TypeError):
        m.parameters["k"] = 2.0  # type: ignore[index]  # read-only


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"dynamics": _fn(2, 1, names_in=("u", "x"))}, r"inputs \('x', 'u'\)"),
        ({"dynamics": _fn(2, 1, names_out=("f",))}, r"outputs \('xdot',\)"),
        ({"dynamics": _fn(3, 1)}, "input 'x' must have shape"),
        ({"dynamics": _fn(2, 2)}, "input 'u' must have shape"),
        ({"dynamics": _fn(2, 1, nout=3)}, "output 'xdot' must have shape"),
        ({"state_names": ("a", "a")}, "unique"),
        ({"input_names": ()}, "empty"),
        ({"dynamics": "not a function"}, "casadi.Function"),
    ],
)
def test_model_validation_errors(kwargs, match) -> None:
    base = dict(name="m", dynamics=_fn(2, 1), state_names=("a", "b"), input_names=("c",))
    with pytest.raises(ValueError, match=match):
        Model(**{**base, **kwargs})


def test_model_extra_inputs_rejected() -> None:
    x, u, p = casadi.SX.sym("x", 2), casadi.SX.sym("u", 1), casadi.SX.sym("p")
    fn = casadi.Function("fn", [x, u, p], [x * p], ["x", "u", "p"], ["xdot"])
    with pytest.raises(ValueError, match=r"`dynamics` must have inputs \('x', 'u'\), but got"):
        Model(name="m", dynamics=fn, state_names=("a", "b"), input_names=("c",))
