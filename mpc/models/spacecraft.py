"""Free-flying spacecraft servicer base (thesis section 4.1.2).

State ``x = (p, q, v, omega) in R^13``:

* ``p`` [m], position of the centre of mass in the inertial (orbital) frame,
* ``q = (qw, qx, qy, qz)``, scalar-first unit quaternion rotating body-frame
  vectors into the inertial frame (``a_I = R(q) a_B``),
* ``v`` [m/s], inertial velocity,
* ``omega`` [rad/s], angular velocity expressed in the body frame.

Input ``u = (f, tau) in R^6``: force ``f`` [N] in the inertial frame and torque
``tau`` [N m] in the body frame. Dynamics::

    pdot     = v
    qdot     = 1/2 q (x) (0, omega)          (Hamilton product)
    vdot     = f / m
    omegadot = J^-1 (tau - omega x J omega)

The quaternion helpers operate on numpy arrays of shape ``(..., 4)``.
"""

from __future__ import annotations

from collections.abc import Sequence

import casadi
import numpy as np
from numpy.typing import ArrayLike

from ocptune.mpc.errors import InvalidModelError
from ocptune.mpc.models._model import Model

__all__ = [
    "quat_conjugate",
    "quat_error_angle",
    "quat_multiply",
    "quat_to_rotation_matrix",
    "spacecraft",
]

DEFAULT_MASS = 150.0
"""Default servicer mass [kg]."""
DEFAULT_INERTIA = (20.0, 25.0, 30.0)
"""Default principal moments of inertia ``(Jxx, Jyy, Jzz)`` [kg m^2]."""


def _inertia_matrix(inertia: Sequence[float] | ArrayLike) -> np.ndarray:
    J = np.asarray(inertia, dtype=float)
    if J.shape == (3,):
        J = np.diag(J)
    if J.shape != (3, 3):
        raise InvalidModelError(f"`inertia` must have shape (3,) or (3, 3), but got {J.shape}.")
    if not np.allclose(J, J.T, rtol=0.0, atol=1e-12 * np.abs(J).max()):
        raise InvalidModelError("`inertia` must be symmetric.")
    if not np.all(np.isfinite(J)) or np.linalg.eigvalsh(J).min() <= 0:
        raise InvalidModelError(f"`inertia` must be positive definite, but got {J.tolist()}.")
    return J


def spacecraft(
    *,
    mass: float = DEFAULT_MASS,
    inertia: Sequence[float] | ArrayLike = DEFAULT_INERTIA,
) -> Model:
    """Rigid-body servicer base with force and torque actuation.

    Parameters
    ----------
    mass:
        Servicer mass ``m`` [kg]. Default 150 kg (small servicer).
    inertia:
        Inertia tensor ``J`` about the centre of mass in the body frame
        [kg m^2], either the principal moments, shape (3,), or a symmetric
        positive definite matrix, shape (3, 3). Default ``diag(20, 25, 30)``.

    Returns
    -------
    Model
        ``nx = 13`` with ``x = (px, py, pz, qw, qx, qy, qz, vx, vy, vz, wx, wy, wz)``
        and ``nu = 6`` with ``u = (fx, fy, fz, taux, tauy, tauz)``; see the
        module docstring for frames and units.

    Notes
    -----
    The quaternion kinematics preserve ``|q|`` exactly in continuous time;
    discretisations only do so approximately, so integrators/OCPs should
    renormalise or constrain ``|q| = 1``.
    """
    if not (np.isfinite(mass) and mass > 0):
        raise InvalidModelError(f"`mass` must be a positive finite number, but got {mass}.")
    J = _inertia_matrix(inertia)

    x = casadi.SX.sym("x", 13)
    u = casadi.SX.sym("u", 6)
    q, v, w = x[3:7], x[7:10], x[10:13]
    f, tau = u[0:3], u[3:6]

    qw, qv = q[0], q[1:4]
    qdot = 0.5 * casadi.vertcat(-casadi.dot(qv, w), qw * w + casadi.cross(qv, w))
    Jdm = casadi.DM(J)
    wdot = casadi.solve(Jdm, tau - casadi.cross(w, casadi.mtimes(Jdm, w)))
    xdot = casadi.vertcat(v, qdot, f / mass, wdot)

    dynamics = casadi.Function("spacecraft", [x, u], [xdot], ["x", "u"], ["xdot"])
    return Model(
        name="spacecraft",
        dynamics=dynamics,
        state_names=("px", "py", "pz", "qw", "qx", "qy", "qz", "vx", "vy", "vz", "wx", "wy", "wz"),
        input_names=("fx", "fy", "fz", "taux", "tauy", "tauz"),
        state_units=("m",) * 3 + ("-",) * 4 + ("m/s",) * 3 + ("rad/s",) * 3,
        input_units=("N",) * 3 + ("N·m",) * 3,
        parameters={
            "mass": float(mass),
            "Jxx": J[0, 0],
            "Jyy": J[1, 1],
            "Jzz": J[2, 2],
            "Jxy": J[0, 1],
            "Jxz": J[0, 2],
            "Jyz": J[1, 2],
        },
    )


def quat_multiply(a: ArrayLike, b: ArrayLike) -> np.ndarray:
    """Hamilton product ``a (x) b`` of scalar-first quaternions.

    Parameters
    ----------
    a, b : array_like, shape (..., 4)

    Returns
    -------
    ndarray, shape (..., 4)
    """
    qa = np.asarray(a, dtype=float)
    qb = np.asarray(b, dtype=float)
    aw, av = qa[..., :1], qa[..., 1:]
    bw, bv = qb[..., :1], qb[..., 1:]
    w = aw * bw - np.sum(av * bv, axis=-1, keepdims=True)
    vec = aw * bv + bw * av + np.cross(av, bv)
    return np.concatenate([w, vec], axis=-1)


def quat_conjugate(q: ArrayLike) -> np.ndarray:
    """Conjugate ``(qw, -qx, -qy, -qz)``; the inverse for unit quaternions.

    Parameters
    ----------
    q : array_like, shape (..., 4)

    Returns
    -------
    ndarray, shape (..., 4)
    """
    out = np.array(q, dtype=float)
    out[..., 1:] *= -1.0
    return out


def quat_to_rotation_matrix(q: ArrayLike) -> np.ndarray:
    """Rotation matrix ``R(q)`` mapping body-frame to inertial-frame vectors.

    The quaternion is normalised first.

    Parameters
    ----------
    q : array_like, shape (..., 4)
        Scalar-first quaternion.

    Returns
    -------
    ndarray, shape (..., 3, 3)
    """
    qn = np.asarray(q, dtype=float)
    qn = qn / np.linalg.norm(qn, axis=-1, keepdims=True)
    w, x, y, z = qn[..., 0], qn[..., 1], qn[..., 2], qn[..., 3]
    rows = [
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ]
    return np.stack([np.stack(r, axis=-1) for r in rows], axis=-2)


def quat_error_angle(q: ArrayLike, q_ref: ArrayLike) -> np.ndarray | float:
    """Rotation angle of ``q_ref^-1 (x) q`` [rad], in ``[0, pi]``.

    Invariant to the sign of either quaternion (``q`` and ``-q`` describe the
    same attitude) and to their norms.

    Parameters
    ----------
    q, q_ref : array_like, shape (..., 4)

    Returns
    -------
    float or ndarray, shape (...)
    """
    e = quat_multiply(quat_conjugate(q_ref), q)
    angle = 2.0 * np.arctan2(np.linalg.norm(e[..., 1:], axis=-1), np.abs(e[..., 0]))
    return float(angle) if angle.ndim == 0 else angle
