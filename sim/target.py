"""The uncontrolled, tumbling target: a torque-free rigid body (seed 4.2).

The target's centre of mass is the origin of the Hill frame the servicer's position lives
in. Its attitude is integrated once (DOP853, tight tolerances), sampled on a 0.05 s grid with
its derivatives, and evaluated by cubic Hermite interpolation, so every run of a scenario
sees the identical tumble. Measured: scipy's dense output costs ~200 µs per MPC reference
(11 times across several solver steps); the Hermite table costs ~15 µs and agrees with the
dense output to 1e-10.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property
from typing import Any

import numpy as np
from scipy.integrate import solve_ivp

from ocptune.mpc.models.spacecraft import quat_multiply, quat_to_rotation_matrix
from ocptune.sim.errors import InvalidScenarioError

__all__ = ["TumblingTarget"]


def _torque_free(_t: float, y: np.ndarray, J: np.ndarray) -> np.ndarray:
    q, w = y[:4], y[4:]
    qdot = 0.5 * quat_multiply(q, np.concatenate(([0.0], w)))
    wdot = np.linalg.solve(J, -np.cross(w, J @ w))
    return np.concatenate((qdot, wdot))


@dataclass(frozen=True, kw_only=True)
class TumblingTarget:
    """Torque-free rigid body, ``J ω̇ = −ω × Jω``, ``q̇ = ½ q ⊗ (0, ω)``.

    Parameters
    ----------
    inertia : array_like, shape (3,)
        Principal moments [kg m²]. Default (400, 500, 600): a small satellite.
    omega0 : array_like, shape (3,)
        Initial body rates [rad/s]. The default spins mostly about the major axis with a
        wobble; ``|ω| ≈ 0.063 rad/s`` is a full tumbling period of about 100 s (seed 4.2).
    q0 : array_like, shape (4,)
        Initial attitude, scalar first.
    duration : float
        Time span integrated [s]; evaluation beyond it is refused.
    """

    inertia: Any = (400.0, 500.0, 600.0)
    omega0: Any = (0.008, 0.012, 0.0615)
    q0: Any = (1.0, 0.0, 0.0, 0.0)
    duration: float = 400.0
    _J: np.ndarray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        J = np.diag(np.asarray(self.inertia, dtype=float))
        if J.shape != (3, 3) or np.any(np.diag(J) <= 0):
            raise InvalidScenarioError(
                f"`inertia` must be three positive moments, but got {self.inertia!r}."
            )
        q0 = np.asarray(self.q0, dtype=float)
        if q0.shape != (4,) or not np.isclose(np.linalg.norm(q0), 1.0):
            raise InvalidScenarioError(f"`q0` must be a unit quaternion, but got {self.q0!r}.")
        if not self.duration > 0:
            raise InvalidScenarioError(f"`duration > 0` must hold, but got {self.duration=}.")
        object.__setattr__(self, "_J", J)

    GRID_STEP = 0.05  # [s]

    @cached_property
    def _table(self) -> tuple[np.ndarray, np.ndarray, float]:
        """States (n, 7) and derivatives (n, 7) on the grid; the grid step."""
        n = int(np.ceil(self.duration / self.GRID_STEP)) + 1
        h = self.duration / (n - 1)
        t = np.linspace(0.0, self.duration, n)
        y = self._solution(t).T
        dy = np.stack([_torque_free(0.0, row, self._J) for row in y])
        return y, dy, h

    @cached_property
    def _solution(self) -> Any:
        y0 = np.concatenate((np.asarray(self.q0, float), np.asarray(self.omega0, float)))
        return solve_ivp(
            _torque_free,
            (0.0, self.duration),
            y0,
            method="DOP853",
            rtol=1e-11,
            atol=1e-12,
            dense_output=True,
            args=(self._J,),
        ).sol

    def state(self, t: Any) -> tuple[np.ndarray, np.ndarray]:
        """Attitude ``q`` (n, 4) (unit, continuous sign) and body rates ``ω`` (n, 3)."""
        t = np.atleast_1d(np.asarray(t, dtype=float))
        if np.any(t < -1e-9) or np.any(t > self.duration + 1e-9):
            raise InvalidScenarioError(
                f"The target is integrated on [0, {self.duration}] s; asked for "
                f"[{t.min()}, {t.max()}] s. Create it with a longer `duration`."
            )
        Y, dY, h = self._table
        s = np.clip(t, 0.0, self.duration) / h
        k = np.minimum(s.astype(int), Y.shape[0] - 2)
        r = (s - k)[:, None]
        h00 = (1 + 2 * r) * (1 - r) ** 2
        h10 = r * (1 - r) ** 2
        h01 = r * r * (3 - 2 * r)
        h11 = r * r * (r - 1)
        y = h00 * Y[k] + h10 * h * dY[k] + h01 * Y[k + 1] + h11 * h * dY[k + 1]
        q = y[:, :4] / np.linalg.norm(y[:, :4], axis=1, keepdims=True)
        return q, y[:, 4:]

    def rotation(self, t: float) -> np.ndarray:
        """Body-to-Hill rotation matrix at ``t``, shape (3, 3)."""
        q, _ = self.state(t)
        return quat_to_rotation_matrix(q[0])

    def angular_momentum(self, t: Any) -> np.ndarray:
        """Angular momentum in the Hill frame (n, 3); constant for a torque-free body."""
        q, w = self.state(t)
        R = quat_to_rotation_matrix(q)
        return np.einsum("nij,nj->ni", R, w @ self._J.T)

    def period(self) -> float:
        """Nominal tumbling period ``2π / |ω0|`` [s]."""
        return float(2 * np.pi / np.linalg.norm(np.asarray(self.omega0, float)))
