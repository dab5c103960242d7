"""Planar n-joint pendulum benchmark (thesis section 3.1.1).

Every link ``i`` has mass ``m`` concentrated in a point at its mid-point and
length ``l``. Joint angles are *relative*: ``theta_1`` is measured from the
downward vertical, ``theta_i`` (``i > 1``) from the previous link. With
``phi_i = theta_1 + ... + theta_i`` the point-mass positions are

    x_i = l * sum_{j<i} sin(phi_j) + l/2 * sin(phi_i)
    y_i = -l * sum_{j<i} cos(phi_j) - l/2 * cos(phi_i)

so ``theta = 0`` hangs down and ``theta = (pi, 0, ..., 0)`` is upright.
The state is ``x = (theta_1..theta_n, dtheta_1..dtheta_n)`` [rad, rad/s] and the
input ``u = (tau_1..tau_n)`` [N m] are the joint torques.
"""

from __future__ import annotations

import casadi
import numpy as np

from ocptune.mpc.errors import InvalidModelError
from ocptune.mpc.models._model import Model

__all__ = ["pendulum", "pendulum1", "pendulum3", "upright_equilibrium"]


def _check_positive(**values: float) -> None:
    for key, value in values.items():
        if not (np.isfinite(value) and value > 0):
            raise InvalidModelError(f"`{key}` must be a positive finite number, but got {value}.")


def pendulum1(*, mass: float = 2.5, length: float = 0.2, gravity: float = 9.81) -> Model:
    """Single inverted pendulum, eq. (3.2) of the thesis.

    ``thetadd_1 = -(2 g / l) sin(theta_1) + 4 / (m l^2) tau_1``

    Parameters
    ----------
    mass:
        Link mass ``m`` [kg] (point mass at the link mid-point).
    length:
        Link length ``l`` [m].
    gravity:
        Gravitational acceleration ``g`` [m/s^2].

    Returns
    -------
    Model
        ``nx = 2`` with ``x = (theta_1 [rad], dtheta_1 [rad/s])``,
        ``nu = 1`` with ``u = (tau_1 [N m])``.
    """
    _check_positive(mass=mass, length=length, gravity=gravity)
    x = casadi.SX.sym("x", 2)
    u = casadi.SX.sym("u", 1)
    xdot = casadi.vertcat(
        x[1],
        -(2.0 * gravity / length) * casadi.sin(x[0]) + 4.0 / (mass * length**2) * u[0],
    )
    dynamics = casadi.Function("pendulum1", [x, u], [xdot], ["x", "u"], ["xdot"])
    return Model(
        name="pendulum1",
        dynamics=dynamics,
        state_names=("theta1", "dtheta1"),
        input_names=("tau1",),
        state_units=("rad", "rad/s"),
        input_units=("N·m",),
        parameters={"n_joints": 1.0, "mass": mass, "length": length, "gravity": gravity},
    )


def pendulum(
    n_joints: int, *, mass: float = 2.5, length: float = 0.2, gravity: float = 9.81
) -> Model:
    """Planar ``n_joints``-link pendulum with relative angles, via Euler-Lagrange.

    The equations of motion ``M(theta) thetadd + C(theta, thetad) thetad + g(theta) = tau``
    are derived symbolically: ``T = sum_i m/2 (xd_i^2 + yd_i^2)``,
    ``U = sum_i m g y_i``, ``M = d^2 T / d thetad^2``, ``C`` from the Christoffel
    symbols ``c_ijk = 1/2 (dM_kj/dtheta_i + dM_ki/dtheta_j - dM_ij/dtheta_k)``
    with ``C_kj = sum_i c_ijk thetad_i``, and ``g = dU/dtheta``. The dynamics are
    ``thetadd = M^-1 (tau - C thetad - g)`` (linear solve, no explicit inverse).
    For ``n_joints = 1`` this coincides with :func:`pendulum1`.

    Parameters
    ----------
    n_joints:
        Number of links/joints ``n >= 1``.
    mass:
        Mass of every link [kg] (point mass at the link mid-point).
    length:
        Length of every link [m].
    gravity:
        Gravitational acceleration [m/s^2].

    Returns
    -------
    Model
        ``nx = 2 n`` with ``x = (theta_1..theta_n [rad], dtheta_1..dtheta_n [rad/s])``,
        ``nu = n`` with ``u = (tau_1..tau_n [N m])``.

    Raises
    ------
    InvalidModelError
        If ``n_joints < 1`` or a physical parameter is not positive.
    """
    if isinstance(n_joints, bool) or not isinstance(n_joints, (int, np.integer)) or n_joints < 1:
        raise InvalidModelError(f"`n_joints` must be an integer >= 1, but got {n_joints!r}.")
    _check_positive(mass=mass, length=length, gravity=gravity)
    n = int(n_joints)

    theta = casadi.SX.sym("theta", n)
    dtheta = casadi.SX.sym("dtheta", n)
    tau = casadi.SX.sym("tau", n)

    # Kinematics of the mid-point masses.
    phi = [casadi.sum1(theta[: i + 1]) for i in range(n)]
    xs, ys = [], []
    x_joint, y_joint = casadi.SX(0), casadi.SX(0)  # position of the joint of link i
    for i in range(n):
        xs.append(x_joint + 0.5 * length * casadi.sin(phi[i]))
        ys.append(y_joint - 0.5 * length * casadi.cos(phi[i]))
        x_joint = x_joint + length * casadi.sin(phi[i])
        y_joint = y_joint - length * casadi.cos(phi[i])
    pos_x = casadi.vertcat(*xs)
    pos_y = casadi.vertcat(*ys)
    vel_x = casadi.jtimes(pos_x, theta, dtheta)
    vel_y = casadi.jtimes(pos_y, theta, dtheta)

    kinetic = 0.5 * mass * (casadi.sumsqr(vel_x) + casadi.sumsqr(vel_y))
    potential = mass * gravity * casadi.sum1(pos_y)

    mass_matrix = casadi.hessian(kinetic, dtheta)[0]
    # dM[i][k, j] = dM_kj / dtheta_i
    dM = [casadi.jacobian(casadi.vec(mass_matrix), theta[i]).reshape((n, n)) for i in range(n)]
    coriolis = casadi.SX.zeros(n, n)
    for k in range(n):
        for j in range(n):
            for i in range(n):
                c_ijk = 0.5 * (dM[i][k, j] + dM[j][k, i] - dM[k][i, j])
                coriolis[k, j] += c_ijk * dtheta[i]
    grav = casadi.gradient(potential, theta)

    thetadd = casadi.solve(mass_matrix, tau - casadi.mtimes(coriolis, dtheta) - grav)

    x = casadi.vertcat(theta, dtheta)
    xdot = casadi.vertcat(dtheta, thetadd)
    name = f"pendulum{n}"
    dynamics = casadi.Function(name, [x, tau], [xdot], ["x", "u"], ["xdot"])
    return Model(
        name=name,
        dynamics=dynamics,
        state_names=tuple(f"theta{i + 1}" for i in range(n))
        + tuple(f"dtheta{i + 1}" for i in range(n)),
        input_names=tuple(f"tau{i + 1}" for i in range(n)),
        state_units=("rad",) * n + ("rad/s",) * n,
        input_units=("N·m",) * n,
        parameters={"n_joints": float(n), "mass": mass, "length": length, "gravity": gravity},
    )


def pendulum3(*, mass: float = 2.5, length: float = 0.2, gravity: float = 9.81) -> Model:
    """Three-joint pendulum of the thesis, ``pendulum(3, ...)``; see :func:`pendulum`."""
    return pendulum(3, mass=mass, length=length, gravity=gravity)


def upright_equilibrium(n_joints: int) -> tuple[np.ndarray, np.ndarray]:
    """Upright equilibrium for relative angles.

    Returns
    -------
    x_eq : ndarray, shape (2 n,)
        ``(pi, 0, ..., 0, 0, ..., 0)`` [rad, rad/s].
    u_eq : ndarray, shape (n,)
        Zero torques [N m].
    """
    if isinstance(n_joints, bool) or not isinstance(n_joints, (int, np.integer)) or n_joints < 1:
        raise InvalidModelError(f"`n_joints` must be an integer >= 1, but got {n_joints!r}.")
    x_eq = np.zeros(2 * n_joints)
    x_eq[0] = np.pi
    return x_eq, np.zeros(n_joints)
