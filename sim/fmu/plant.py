"""The servicer FMU as a :class:`sim.plant.Plant`, driven through fmpy's Co-Simulation API."""

from __future__ import annotations

import contextlib
import math
import os
import pathlib
import shutil
import tempfile
import weakref
from collections.abc import Iterator, Mapping
from types import TracebackType
from typing import NoReturn

import fmpy
import numpy as np
from fmpy.fmi2 import (
    FMU2Slave,
    fmi2CallbackAllocateMemoryTYPE,
    fmi2CallbackFreeMemoryTYPE,
    fmi2CallbackFunctions,
    fmi2CallbackLoggerTYPE,
    fmi2Real,
    fmi2True,
    fmi2ValueReference,
)
from fmpy.model_description import ScalarVariable

from ocptune.sim.errors import FmuError, InvalidPlantError, SimError
from ocptune.sim.fmu.build import build_servicer_fmu

__all__ = ["FmuPlant"]

STATE_OUTPUTS = (
    "p_x", "p_y", "p_z", "q_w", "q_x", "q_y", "q_z",
    "v_x", "v_y", "v_z", "w_x", "w_y", "w_z",
)  # fmt: skip
"""The measured state, same order as the ``mpc`` spacecraft model."""
INITIAL_STATE_PARAMETERS = tuple(f"{n[0]}0_{n[2]}" for n in STATE_OUTPUTS)
INPUTS = ("f_cmd_x", "f_cmd_y", "f_cmd_z", "tau_cmd_x", "tau_cmd_y", "tau_cmd_z")
APPLIED = ("f_act_x", "f_act_y", "f_act_z", "tau_act_x", "tau_act_y", "tau_act_z")


def _start_value(v: ScalarVariable) -> float | bool:
    if v.type == "Boolean":  # fmpy keeps the XML text
        return str(v.start).lower() in ("true", "1")
    return float(v.start)


class _LogBuffer:
    """The FMU's logger callback: keeps the messages of the current FMI call."""

    def __init__(self) -> None:
        self.messages: list[str] = []

    def __call__(
        self, env: object, instance: bytes | None, status: int, category: bytes, message: bytes
    ) -> None:
        # The FMU pre-formats its messages and escapes "%" as "%%" (the logger takes a format).
        try:
            text = message.decode("utf-8", "replace").replace("%%", "%")
            label = ("OK", "Warning", "Discard", "Error", "Fatal", "Pending")[status]
            self.messages.append(f"[{label}] {text}")
        except Exception:  # a logger must never raise into C
            pass


class FmuPlant:
    """The servicer FMU (Co-Simulation) as a closed-loop plant.

    Parameters
    ----------
    fmu_path : path, optional
        An FMU built by :func:`sim.fmu.build_servicer_fmu` (or compatible); default: build or
        reuse the cached one.
    parameters : mapping of str to float, optional
        FMU parameters to override (see :meth:`default_parameters`), e.g.
        ``{"mass_mismatch": 0.0, "orbital": False}``. Booleans (``orbital``, ``lag``) take
        ``True``/``False`` or 0/1. The initial-state parameters ``p0_x`` ... may be given but
        are overridden by :meth:`reset`.
    cache_dir : path, optional
        Cache used when ``fmu_path`` is None.
    instance_name : str
        FMI instance name (appears in the FMU's log messages).

    Attributes
    ----------
    nx, nu : int
        13 and 6: ``x = (p [m], q, v [m/s], omega [rad/s])``, ``u = (f [N], tau [N m])``.
    t : float
        Current time [s].

    Raises
    ------
    InvalidPlantError
        Unknown parameter names (the message lists the valid ones) or values the FMU refuses.

    Notes
    -----
    One FMU instance serves every run: :meth:`reset` calls ``fmi2Reset``, sets the parameters
    and the initial state again and re-initialises. The extracted FMU lives in a temporary
    directory removed by :meth:`close` (also called by ``__exit__``, on every path).
    """

    nx = 13
    nu = 6

    def __init__(
        self,
        fmu_path: str | os.PathLike[str] | None = None,
        *,
        parameters: Mapping[str, float] | None = None,
        cache_dir: str | os.PathLike[str] | None = None,
        instance_name: str = "servicer",
    ) -> None:
        self._fmu: FMU2Slave | None = None
        self._unzipdir: str | None = None
        self._failed = False
        self.t = 0.0
        self._t_anchor, self._dt, self._k = 0.0, math.nan, 0

        path = pathlib.Path(fmu_path) if fmu_path is not None else build_servicer_fmu(cache_dir)
        try:
            md = fmpy.read_model_description(str(path))
        except Exception as e:  # fmpy raises plain Exceptions
            raise InvalidPlantError(f"cannot read the FMU {path}: {e}") from e
        if md.coSimulation is None:
            raise InvalidPlantError(f"the FMU {path} has no Co-Simulation interface.")
        self._vr = {v.name: v.valueReference for v in md.modelVariables}
        self._defaults: dict[str, float | bool] = {}
        self._bool_params: set[str] = set()
        for v in md.modelVariables:
            if v.causality == "parameter":
                self._defaults[v.name] = _start_value(v)
                if v.type == "Boolean":
                    self._bool_params.add(v.name)
        missing = [n for n in (*STATE_OUTPUTS, *INPUTS, *APPLIED) if n not in self._vr]
        if missing:
            raise InvalidPlantError(f"the FMU {path} is not a servicer FMU: no {missing}.")
        self._parameters = self._check_parameters(parameters or {})
        # The hot path (step) passes these ctypes arrays to fmi2SetReal/fmi2GetReal as they
        # are, and reads and writes their values through numpy views: one FMI call per
        # direction, no per-call ctypes arrays or lists (fmpy's setReal/getReal build both
        # every call). State and applied input come from one fmi2GetReal of 19 outputs.
        # Measured (``FmuPlant.step`` + ``applied_input()``, mean of 3000, CPython 3.11):
        # 46 µs through fmpy's setReal/doStep/getReal and four ``_fmi`` context managers
        # (fmpy's doStep alone 17 µs), 16 µs this way. Calling the library's functions
        # without fmpy's two Python frames per call (fmu.dll.fmi2GetReal and our own status
        # check) saved 0.1 µs of 1.0 µs a call (median of 5000, interleaved): not done.
        self._vr_in = (fmi2ValueReference * self.nu)(*self._vrs(INPUTS))
        self._val_in = (fmi2Real * self.nu)()
        self._u_in = np.frombuffer(self._val_in, dtype=float)
        self._vr_out = (fmi2ValueReference * (self.nx + self.nu))(
            *self._vrs((*STATE_OUTPUTS, *APPLIED))
        )
        self._val_out = (fmi2Real * (self.nx + self.nu))()
        self._outputs = np.frombuffer(self._val_out, dtype=float)
        self._outputs_read = False  # whether _outputs holds the FMU's current outputs

        self._log = _LogBuffer()
        self._callbacks = fmi2CallbackFunctions()
        self._callbacks.logger = fmi2CallbackLoggerTYPE(self._log)
        self._callbacks.allocateMemory = fmi2CallbackAllocateMemoryTYPE(fmpy.calloc)
        self._callbacks.freeMemory = fmi2CallbackFreeMemoryTYPE(fmpy.free)

        self._unzipdir = tempfile.mkdtemp(prefix="ocptune-fmu-")
        # Safety net if close() is never called; close() is the normal path.
        self._finalizer = weakref.finalize(self, shutil.rmtree, self._unzipdir, True)
        try:
            fmpy.extract(str(path), unzipdir=self._unzipdir)
            self._fmu = FMU2Slave(
                guid=md.guid,
                unzipDirectory=self._unzipdir,
                modelIdentifier=md.coSimulation.modelIdentifier,
                instanceName=instance_name,
            )
            with self._fmi("fmi2Instantiate", InvalidPlantError):
                self._fmu.instantiate(callbacks=self._callbacks)
            self._initialize(None, 0.0, reset=False)
        except BaseException:
            self.close()
            raise

    # ------------------------------------------------------------------ public API

    @classmethod
    def default_parameters(
        cls, fmu_path: str | os.PathLike[str] | None = None
    ) -> dict[str, float | bool]:
        """Every FMU parameter with its default (start) value, from the model description."""
        path = fmu_path if fmu_path is not None else build_servicer_fmu()
        md = fmpy.read_model_description(str(path))
        return {v.name: _start_value(v) for v in md.modelVariables if v.causality == "parameter"}

    @property
    def parameters(self) -> dict[str, float | bool]:
        """The parameter values in force (defaults updated by the constructor's overrides)."""
        return {**self._defaults, **self._parameters}

    def reset(self, x0: np.ndarray, t0: float = 0.0) -> None:
        """Restart from ``x0`` (13,) at ``t0`` [s] on the same FMU instance (``fmi2Reset``).

        The quaternion of ``x0`` is normalised by the FMU; the actuators start at rest.
        """
        x0 = np.asarray(x0, dtype=float).ravel()
        if x0.shape != (self.nx,):
            raise InvalidPlantError(f"`x0` must have shape ({self.nx},), but got {x0.shape}.")
        if not np.all(np.isfinite(x0)):
            raise InvalidPlantError(f"`x0` must be finite, but got {x0.tolist()}.")
        if not math.isfinite(t0):
            raise InvalidPlantError(f"`t0` must be finite, but got {t0=}.")
        self._initialize(x0, float(t0), reset=True)

    def step(self, u: np.ndarray, dt: float) -> np.ndarray:
        """Hold the command ``u`` (6,) [N, N m] for ``dt`` [s]; return the state (13,)."""
        fmu = self._require_ready()
        u = np.asarray(u, dtype=float).ravel()
        if u.shape != (self.nu,):
            raise InvalidPlantError(f"`u` must have shape ({self.nu},), but got {u.shape}.")
        if not (math.isfinite(dt) and dt > 0):
            raise InvalidPlantError(f"`dt > 0` must hold, but got {dt=}.")
        dt = float(dt)
        if dt != self._dt:  # times are anchor + k dt, not accumulated
            self._t_anchor, self._dt, self._k = self.t, dt, 0
        self._u_in[:] = u
        log = self._log.messages
        t = self.t
        stage = 0  # which call failed: the message is formatted only then
        self._outputs_read = False
        try:  # fmpy's fmi2* methods raise FMICallException on a status above warning
            log.clear()
            fmu.fmi2SetReal(fmu.component, self._vr_in, self.nu, self._val_in)
            stage = 1
            log.clear()
            fmu.fmi2DoStep(fmu.component, t, dt, fmi2True)
            self._k += 1
            self.t = self._t_anchor + self._k * dt
            stage = 2
            log.clear()
            fmu.fmi2GetReal(fmu.component, self._vr_out, self.nx + self.nu, self._val_out)
        except Exception as e:
            what = (
                f"fmi2SetReal(inputs) at t={t:g}",
                f"fmi2DoStep from t={t:g} over dt={dt:g}",
                "fmi2GetReal",
            )[stage]
            self._raise(what, FmuError, e)
        self._outputs_read = True
        return self._outputs[: self.nx].copy()

    def state(self) -> np.ndarray:
        """The measured state (13,): the FMU's outputs ``p, q, v, w``."""
        return self._read()[: self.nx].copy()

    def applied_input(self) -> np.ndarray:
        """The applied input (6,) ``(f_act [N], tau_act [N m])`` after saturation and lag."""
        return self._read()[self.nx :].copy()

    def close(self) -> None:
        """Free the FMU instance and the extracted files; idempotent."""
        fmu, self._fmu = self._fmu, None
        try:
            if fmu is not None:
                if fmu.component is not None:
                    fmu.freeInstance()  # fmi2FreeInstance + unload the library
                else:
                    fmu.freeLibrary()
        finally:
            if self._unzipdir is not None:
                self._finalizer()  # removes the directory once
                self._unzipdir = None

    def __enter__(self) -> FmuPlant:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    # ------------------------------------------------------------------ internals

    def _check_parameters(self, parameters: Mapping[str, float]) -> dict[str, float | bool]:
        unknown = sorted(set(parameters) - set(self._defaults))
        if unknown:
            raise InvalidPlantError(
                f"unknown FMU parameter(s) {unknown}; valid parameters are "
                f"{sorted(self._defaults)}."
            )
        checked: dict[str, float | bool] = {}
        for name, value in parameters.items():
            if name in self._bool_params:
                if value not in (0, 1):  # True, False, 0, 1, 0.0, 1.0
                    raise InvalidPlantError(
                        f"parameter `{name}` is a switch and takes True/False, but got {value!r}."
                    )
                checked[name] = bool(value)
            else:
                try:
                    checked[name] = float(value)
                except (TypeError, ValueError):
                    raise InvalidPlantError(
                        f"parameter `{name}` must be a number, but got {value!r}."
                    ) from None
        return checked

    def _vrs(self, names: tuple[str, ...] | list[str]) -> list[int]:
        return [self._vr[n] for n in names]

    def _read(self) -> np.ndarray:
        """The FMU's state and applied-input outputs (19,), read once after each change."""
        fmu = self._require_open()
        if not self._outputs_read:
            with self._fmi("fmi2GetReal"):
                fmu.fmi2GetReal(fmu.component, self._vr_out, self.nx + self.nu, self._val_out)
            self._outputs_read = True
        return self._outputs

    def _require_open(self) -> FMU2Slave:
        if self._fmu is None:
            raise FmuError("the FmuPlant is closed.")
        return self._fmu

    def _require_ready(self) -> FMU2Slave:
        fmu = self._require_open()
        if self._failed:
            raise FmuError("a previous FMU call failed; call reset() before stepping again.")
        return fmu

    @contextlib.contextmanager
    def _fmi(self, what: str, error: type[SimError] = FmuError) -> Iterator[None]:
        """Turn fmpy's exceptions into ``error`` carrying the FMU's log messages."""
        self._log.messages.clear()
        try:
            yield
        except Exception as e:
            self._raise(what, error, e)

    def _raise(self, what: str, error: type[SimError], e: Exception) -> NoReturn:
        """Raise ``error`` for the failed FMI call ``what`` (fmpy's exception ``e``), with the
        FMU's log messages; the plant refuses to step until :meth:`reset`. fmpy signals
        some failures (instantiate) with a plain Exception; our own errors pass as they are.
        """
        if isinstance(e, SimError):
            raise e
        self._failed = True
        detail = " ".join(self._log.messages) or str(e)
        raise error(f"{what} failed: {detail}") from e

    def _initialize(self, x0: np.ndarray | None, t0: float, *, reset: bool) -> None:
        fmu = self._require_open()
        if reset:
            with self._fmi("fmi2Reset"):
                fmu.reset()
        self._failed = False
        self._outputs_read = False
        reals = {k: v for k, v in self._parameters.items() if k not in self._bool_params}
        if x0 is not None:
            reals.update(zip(INITIAL_STATE_PARAMETERS, x0.tolist(), strict=True))
        bools = {k: v for k, v in self._parameters.items() if k in self._bool_params}
        with self._fmi("setting the FMU parameters", InvalidPlantError):
            if reals:
                fmu.setReal(self._vrs(list(reals)), list(reals.values()))
            if bools:
                fmu.setBoolean(self._vrs(list(bools)), list(bools.values()))
        with self._fmi("initialising the FMU", InvalidPlantError):
            fmu.setupExperiment(startTime=t0)
            fmu.enterInitializationMode()
            fmu.exitInitializationMode()
        self.t = t0
        self._t_anchor, self._dt, self._k = t0, math.nan, 0
