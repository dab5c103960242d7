"""Plants: what the closed loop applies inputs to and measures states from.

A plant holds an input for one control period and returns the measured state. Two kinds:
:class:`Rk4Plant` integrates an ``mpc`` model with RK4 at a step ten times finer than the
control period (seed 3.2.2); :class:`sim.fmu.FmuPlant` drives an FMI 2.0 FMU through fmpy.
Plants are context managers and free their resources on every path.
"""

from __future__ import annotations

from types import TracebackType
from typing import Protocol, runtime_checkable

import casadi as ca
import numpy as np

from ocptune.sim.errors import InvalidPlantError

__all__ = ["Plant", "Rk4Plant"]


@runtime_checkable
class Plant(Protocol):
    """The interface every plant implements.

    Attributes
    ----------
    nx, nu : int
        Sizes of the measured state and of the input (same layout as the prediction model).
    """

    nx: int
    nu: int

    def reset(self, x0: np.ndarray, t0: float = 0.0) -> None:
        """Restart from state ``x0`` (nx,) at time ``t0`` [s]."""

    def step(self, u: np.ndarray, dt: float) -> np.ndarray:
        """Hold ``u`` (nu,) for ``dt`` [s]; return the measured state (nx,) afterwards."""

    def state(self) -> np.ndarray:
        """The current measured state (nx,)."""

    def close(self) -> None:
        """Free every resource; idempotent."""

    def __enter__(self) -> Plant: ...

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None: ...


class Rk4Plant:
    """A CasADi model integrated by classic RK4 with ``substeps`` steps per control period.

    Parameters
    ----------
    dynamics : casadi.Function
        ``(x (nx,), u (nu,)) -> xdot (nx,)``.
    substeps : int
        RK4 steps per :meth:`step` call (the seed uses ten per control period).
    normalize : slice or None
        A slice of the state holding a unit quaternion that is renormalised after each
        step (integration drift), e.g. ``slice(3, 7)`` for the servicer.
    """

    def __init__(
        self, dynamics: ca.Function, *, substeps: int = 10, normalize: slice | None = None
    ) -> None:
        if not isinstance(substeps, int) or substeps < 1:
            raise InvalidPlantError(f"`substeps >= 1` must hold, but got {substeps=}.")
        self.nx = int(dynamics.size1_in(0))
        self.nu = int(dynamics.size1_in(1))
        x = ca.SX.sym("x", self.nx)
        u = ca.SX.sym("u", self.nu)
        dt = ca.SX.sym("dt")
        h = dt / substeps
        xs = x
        for _ in range(substeps):
            k1 = dynamics(xs, u)
            k2 = dynamics(xs + h / 2 * k1, u)
            k3 = dynamics(xs + h / 2 * k2, u)
            k4 = dynamics(xs + h * k3, u)
            xs = xs + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        self._step = ca.Function("rk4_plant_step", [x, u, dt], [xs])
        self._normalize = normalize
        self._x = np.zeros(self.nx)
        self.t = 0.0
        # Evaluated through ``Function.buffer()`` from and into these arrays: calling the
        # Function on numpy arguments converts each to DM and the result back. Servicer,
        # 10 substeps, fastest of 3000: the old call alone 33 µs, the whole step (copies
        # and the quaternion's renormalisation included) 7.6 µs this way, bit for bit the
        # same states over 50 steps (the same SX evaluation).
        self._in_x, self._in_u, self._in_dt = np.zeros(self.nx), np.zeros(self.nu), np.zeros(1)
        self._out = np.zeros(self.nx)
        self._buf, self._eval = self._step.buffer()
        for i, arr in enumerate((self._in_x, self._in_u, self._in_dt)):
            self._buf.set_arg(i, memoryview(arr))  # type: ignore[call-arg, arg-type]
        self._buf.set_res(0, memoryview(self._out))  # type: ignore[call-arg, arg-type]

    def reset(self, x0: np.ndarray, t0: float = 0.0) -> None:
        x0 = np.asarray(x0, dtype=float).ravel()
        if x0.shape != (self.nx,):
            raise InvalidPlantError(f"`x0` must have shape ({self.nx},), but got {x0.shape}.")
        self._x = x0.copy()
        self.t = float(t0)

    def step(self, u: np.ndarray, dt: float) -> np.ndarray:
        self._in_u[:] = np.asarray(u, dtype=float).reshape(self.nu)
        self._in_x[:] = self._x
        self._in_dt[0] = dt
        self._eval()
        x = self._out.copy()
        if self._normalize is not None:
            q = x[self._normalize]
            x[self._normalize] = q / np.linalg.norm(q)
        self._x = x
        self.t += dt
        return x.copy()

    def state(self) -> np.ndarray:
        return self._x.copy()

    def close(self) -> None:
        pass

    def __enter__(self) -> Rk4Plant:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
