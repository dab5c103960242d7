"""Reference planners for the servicer (seed 4.1.1).

* :class:`TrackingPlanner` — a trajectory planner: hold a constant distance on a
  target-fixed axis and synchronise attitude, a time-varying reference over the whole horizon.
* :class:`OperationalPointPlanner` — a constant pose per phase, switching at given times.

Both return full 13-dimensional reference states ``(p, q, v, ω)`` in the prediction model's
layout. The servicer's camera looks along its body +x axis.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from functools import cached_property
from typing import Any

import numpy as np

from ocptune.mpc.models.spacecraft import quat_multiply, quat_to_rotation_matrix
from ocptune.sim.errors import InvalidScenarioError
from ocptune.sim.target import TumblingTarget

__all__ = ["OperationalPointPlanner", "Phase", "TrackingPlanner", "pointing_pose"]

# body +x of the servicer opposite to the target's +x axis: a half turn about z
Q_HALF_TURN_Z = np.array([0.0, 0.0, 0.0, 1.0])


def pointing_pose(
    target: TumblingTarget, t: float, distance: float, axis: Any = (1.0, 0.0, 0.0)
) -> np.ndarray:
    """Pose at rest ``distance`` m out on the target-fixed ``axis`` at time ``t``, camera on
    the target, attitude the target's turned half about z. Returns a state (13,)."""
    q_t, _ = target.state(t)
    R = quat_to_rotation_matrix(q_t[0])
    a = np.asarray(axis, dtype=float)
    a = a / np.linalg.norm(a)
    x = np.zeros(13)
    x[0:3] = distance * R @ a
    x[3:7] = quat_multiply(q_t[0], Q_HALF_TURN_Z)
    return x


@dataclass(frozen=True, kw_only=True)
class TrackingPlanner:
    """Synchronise with the tumbling target at ``distance`` on its body +x axis (seed 4.2).

    ``p_ref = d R_t e_x``, ``v_ref = R_t (ω_t × d e_x)``, ``q_ref = q_t ⊗ q_z(π)``,
    ``ω_ref = R_z(π)ᵀ ω_t``.

    Evaluated from a table on a 0.01 s grid by linear interpolation (quaternions
    renormalised): error below 1e-7 m / 1e-7 rad, and ~20 µs per MPC reference instead of
    ~200 µs for the closed form (measured on ``oos_tracking``).
    """

    target: TumblingTarget
    distance: float = 1.5

    def __post_init__(self) -> None:
        if not self.distance > 0:
            raise InvalidScenarioError(f"`distance > 0` must hold, but got {self.distance=}.")

    GRID_STEP = 0.01  # [s]

    @cached_property
    def _table(self) -> tuple[np.ndarray, float]:
        n = int(np.ceil(self.target.duration / self.GRID_STEP)) + 1
        grid = np.linspace(0.0, self.target.duration, n)
        return self.exact(grid), self.target.duration / (n - 1)

    def __call__(self, t: Any) -> np.ndarray:
        t = np.atleast_1d(np.asarray(t, dtype=float))
        table, h = self._table
        if np.any(t < -1e-9) or np.any(t > self.target.duration + 1e-9):
            self.target.state(t)  # raises the target's clear out-of-range error
        s = np.clip(t, 0.0, self.target.duration) / h
        k = np.minimum(s.astype(int), table.shape[0] - 2)
        r = (s - k)[:, None]
        out = (1.0 - r) * table[k] + r * table[k + 1]
        out[:, 3:7] /= np.linalg.norm(out[:, 3:7], axis=1, keepdims=True)
        return out

    def exact(self, t: Any) -> np.ndarray:
        """The closed-form reference (n, 13) at times ``t``."""
        t = np.atleast_1d(np.asarray(t, dtype=float))
        q_t, w_t = self.target.state(t)
        R = quat_to_rotation_matrix(q_t)
        d = np.array([self.distance, 0.0, 0.0])
        out = np.empty((t.size, 13))
        out[:, 0:3] = R @ d
        out[:, 3:7] = quat_multiply(q_t, np.broadcast_to(Q_HALF_TURN_Z, q_t.shape))
        out[:, 7:10] = np.einsum("nij,nj->ni", R, np.cross(w_t, d))
        out[:, 10:13] = w_t * np.array([-1.0, -1.0, 1.0])  # R_z(π)ᵀ ω
        return out


@dataclass(frozen=True)
class Phase:
    """A phase of an operational-point plan: from ``start`` [s] hold ``pose`` (13,)."""

    name: str
    start: float
    pose: np.ndarray


@dataclass(frozen=True, kw_only=True)
class OperationalPointPlanner:
    """A constant pose reference that switches by phase (seed 4.3)."""

    phases: Sequence[Phase]

    def __post_init__(self) -> None:
        starts = [p.start for p in self.phases]
        if not starts or starts[0] != 0.0 or np.any(np.diff(starts) <= 0):
            raise InvalidScenarioError(
                f"Phases must start at 0 and be in increasing order, but got starts {starts}."
            )

    def phase_index(self, t: Any) -> np.ndarray:
        starts = self._starts
        # The closed loop calls this once per MPC step with a 1-D array: the array's own
        # searchsorted and np.maximum give the same integers as np.searchsorted on
        # np.atleast_1d(t) and np.clip, without their Python wrappers (2.5 against 3.4 µs
        # for the call with the indexing, median of 20 000 interleaved)
        if not (type(t) is np.ndarray and t.ndim == 1):
            t = np.atleast_1d(t)
        return np.maximum(starts.searchsorted(t, side="right") - 1, 0)

    def __call__(self, t: Any) -> np.ndarray:
        return self._poses[self.phase_index(t)]

    @cached_property
    def _starts(self) -> np.ndarray:
        return np.array([p.start for p in self.phases])

    @cached_property
    def _poses(self) -> np.ndarray:
        return np.stack([p.pose for p in self.phases])
