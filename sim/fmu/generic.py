"""Any FMI 2.0 or 3.0 Co-Simulation FMU as a :class:`sim.plant.Plant`, by a variable mapping.

A user's plant is usually an FMU exported from Modelica, Simulink, Dymola, OpenModelica or
Python (pythonfmu). :class:`FmuMappedPlant` drives one through fmpy's low-level API: the
inputs ``u`` are written to the FMU variables named in ``inputs``, the measured state ``x``
is read from those named in ``outputs``, each in the prediction model's order.

Reading the model description (:func:`describe_fmu`) loads no native code: a problem
package's static check (and the API process) uses it alone. Only :class:`FmuMappedPlant`
loads the FMU's shared library, in the process that runs the closed loop.

Life cycle. The FMU is unzipped once per plant into a temporary directory and its library
loaded once; the constructor instantiates it (so that an FMU that does not instantiate fails
when the plant is built). :meth:`FmuMappedPlant.reset` sets the start values, the parameters
and the mapped initial state, then enters and exits initialisation; a later reset frees that
instance and instantiates a new one (``fmi2Reset``/``fmi3Reset`` are not relied on: exporters
implement them unevenly). :meth:`~FmuMappedPlant.step` writes the inputs once, calls
``doStep`` ``substeps`` times over the control period, and reads the outputs once, on
preallocated value-reference arrays. :meth:`~FmuMappedPlant.close` terminates, frees the
instance, unloads the library and removes the directory.

Errors carry the FMU's log text: the FMU is instantiated with logging on (pythonfmu's FMI 2.0
FMUs pass even their error messages to the logger only then); the messages of each FMI call
are kept until the next one, and only read when the call fails.
"""

from __future__ import annotations

import contextlib
import ctypes
import math
import os
import pathlib
import shutil
import tempfile
import weakref
import xml.parsers.expat
import zipfile
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass
from types import TracebackType
from typing import IO, Any, NoReturn

import fmpy
import numpy as np

from ocptune.sim.errors import FmuError, InvalidPlantError, SimError
from ocptune.sim.fmu.plant import _LogBuffer

__all__ = ["FmuInfo", "FmuMappedPlant", "FmuVariable", "coerce_value", "describe_fmu"]

#: FMU variable types that carry a real number (inputs, outputs, initial states)
REAL_TYPES = ("Real", "Float64")
#: causalities whose value may be read as a measured state
READABLE = ("output", "local")
#: ``initial`` attributes of variables whose start value may be set before initialisation
_SETTABLE_INITIAL = ("exact", "approx")


@dataclass(frozen=True, kw_only=True)
class FmuVariable:
    """One scalar variable of an FMU's model description."""

    name: str
    value_reference: int
    type: str
    causality: str
    variability: str
    initial: str | None
    start: str | None
    scalar: bool

    @property
    def is_real(self) -> bool:
        return self.type in REAL_TYPES and self.scalar

    @property
    def settable(self) -> bool:
        """Whether a value may be set before initialisation (start value or parameter)."""
        if not self.scalar or self.variability == "constant":
            return False
        if self.causality in ("parameter", "input"):
            return True
        return self.causality not in ("independent", "calculatedParameter") and (
            self.initial in _SETTABLE_INITIAL
        )


@dataclass(frozen=True, kw_only=True)
class FmuInfo:
    """What the model description of an FMU says, read without loading native code."""

    path: pathlib.Path
    fmi_version: str
    model_name: str
    model_identifier: str
    guid: str
    variables: Mapping[str, FmuVariable]

    @property
    def major(self) -> int:
        return 3 if self.fmi_version.startswith("3") else 2

    def names(self, kind: str) -> list[str]:
        """Candidate names for a mapping ``kind``: ``inputs``, ``outputs``, ``initial_state``,
        ``parameters`` or ``start`` (sorted as in the model description)."""
        vs = self.variables.values()
        if kind == "inputs":
            return [v.name for v in vs if v.causality == "input" and v.is_real]
        if kind == "outputs":
            return [v.name for v in vs if v.causality == "output" and v.is_real]
        if kind == "initial_state":
            return [v.name for v in vs if v.is_real and v.settable and v.causality != "input"]
        if kind == "parameters":
            return [v.name for v in vs if v.causality == "parameter" and v.settable]
        if kind == "start":
            return [v.name for v in vs if v.settable]
        raise InvalidPlantError(f"unknown mapping kind {kind!r}")

    def check(self, kind: str, name: str) -> FmuVariable:
        """The variable ``name`` if it can serve as ``kind``; ``ValueError`` saying why not,
        with the candidates, otherwise."""
        var = self.variables.get(name)
        candidates = self.names(kind)
        listed = ", ".join(candidates) if candidates else "none"
        words = {
            "inputs": "inputs",
            "outputs": "outputs",
            "initial_state": "settable real variables",
            "parameters": "parameters",
            "start": "variables with a settable start value",
        }[kind]
        if var is None:
            raise InvalidPlantError(f"the FMU has no variable {name!r} (its {words}: {listed})")
        if not var.scalar:
            raise InvalidPlantError(
                f"the FMU variable {name!r} is an array; map scalar variables only"
            )
        ok = {
            "inputs": var.causality == "input" and var.is_real,
            "outputs": var.causality in READABLE and var.is_real,
            "initial_state": var.is_real and var.settable,
            "parameters": var.causality == "parameter" and var.settable,
            "start": var.settable,
        }[kind]
        if not ok:
            raise InvalidPlantError(
                f"the FMU variable {name!r} ({var.type}, causality {var.causality}, "
                f"variability {var.variability}) cannot serve here (its {words}: {listed})"
            )
        return var


#: what an FMU's ``modelDescription.xml`` may hold, checked by a streaming pass that builds
#: no tree before fmpy parses it (issue 26: 2,000,000 small elements in a 210 KiB upload took
#: the API to a 1.2 GB peak). fmpy's parse of 100,000 variables (200,000 elements) peaks at
#: 220 MB (250,000 variables: 489 MB); the servicer's description has 111 elements
MAX_DESCRIPTION_BYTES = 32 * 2**20  # decompressed
MAX_DESCRIPTION_ELEMENTS = 200_000
MAX_DESCRIPTION_DEPTH = 64
MAX_ATTRIBUTE_CHARS = 1 << 16
_DESCRIPTION = "modelDescription.xml"
_CHUNK = 1 << 16


class _DescriptionTooLarge(Exception):
    pass


def check_model_description(path: str | os.PathLike[str]) -> None:
    """Refuse a ``modelDescription.xml`` over the limits above, in constant memory.

    Its size is checked as declared in the zip and as decompressed, streamed (a zip entry
    can lie about its size); its elements, depth and attribute sizes by expat, counting;
    a DTD with entity declarations is refused (no FMI exporter writes one).

    Raises
    ------
    InvalidPlantError
        With what was over which limit.
    """
    path = pathlib.Path(path)
    name = path.name
    try:
        with contextlib.ExitStack() as stack:
            stream: IO[bytes]
            if path.is_dir():
                stream = stack.enter_context((path / _DESCRIPTION).open("rb"))
            else:
                archive = stack.enter_context(zipfile.ZipFile(path))
                info = archive.getinfo(_DESCRIPTION)
                if info.file_size > MAX_DESCRIPTION_BYTES:
                    raise _DescriptionTooLarge(
                        f"is {info.file_size} bytes, more than {MAX_DESCRIPTION_BYTES}"
                    )
                stream = stack.enter_context(archive.open(info))
            _scan(stream)
    except _DescriptionTooLarge as e:
        raise InvalidPlantError(
            f"{name}: its {_DESCRIPTION} {e}; an FMU's model description here may hold at "
            f"most {MAX_DESCRIPTION_BYTES} bytes, {MAX_DESCRIPTION_ELEMENTS} elements, "
            f"{MAX_DESCRIPTION_DEPTH} levels and {MAX_ATTRIBUTE_CHARS} characters an attribute"
        ) from None
    except (OSError, KeyError, zipfile.BadZipFile, xml.parsers.expat.ExpatError) as e:
        raise InvalidPlantError(f"cannot read {name} as an FMU (its {_DESCRIPTION}): {e}") from e


def _scan(stream: Any) -> None:
    parser = xml.parsers.expat.ParserCreate()
    parser.SetParamEntityParsing(xml.parsers.expat.XML_PARAM_ENTITY_PARSING_NEVER)
    count = depth = 0

    def start(tag: str, attrs: dict[str, str]) -> None:
        nonlocal count, depth
        count += 1
        depth += 1
        if count > MAX_DESCRIPTION_ELEMENTS:
            raise _DescriptionTooLarge(f"holds more than {MAX_DESCRIPTION_ELEMENTS} elements")
        if depth > MAX_DESCRIPTION_DEPTH:
            raise _DescriptionTooLarge(f"nests more than {MAX_DESCRIPTION_DEPTH} levels deep")
        for key, value in attrs.items():
            if len(value) > MAX_ATTRIBUTE_CHARS:
                raise _DescriptionTooLarge(
                    f"has an attribute {key!r} of <{tag}> longer than {MAX_ATTRIBUTE_CHARS} "
                    "characters"
                )

    def end(tag: str) -> None:
        nonlocal depth
        depth -= 1

    def entity(*args: Any) -> None:
        raise _DescriptionTooLarge("declares entities (a DTD), which no FMU needs")

    parser.StartElementHandler = start
    parser.EndElementHandler = end
    parser.EntityDeclHandler = entity
    total = 0
    while chunk := stream.read(_CHUNK):
        total += len(chunk)
        if total > MAX_DESCRIPTION_BYTES:
            raise _DescriptionTooLarge(f"decompresses to more than {MAX_DESCRIPTION_BYTES} bytes")
        parser.Parse(chunk, False)
    parser.Parse(b"", True)


def describe_fmu(path: str | os.PathLike[str]) -> FmuInfo:
    """Read an FMU's ``modelDescription.xml`` (fmpy; no native code is loaded), once it
    passed :func:`check_model_description`'s bounds.

    Raises
    ------
    InvalidPlantError
        The file is not a readable FMU, its model description is over the bounds, it is
        neither FMI 2.0 nor 3.0, or it has no Co-Simulation interface.
    """
    path = pathlib.Path(path)
    check_model_description(path)
    try:
        md = fmpy.read_model_description(str(path), validate=False)
    except Exception as e:  # fmpy raises plain Exceptions (and zipfile/XML errors)
        raise InvalidPlantError(
            f"cannot read {path.name} as an FMU (its modelDescription.xml): {e}"
        ) from e
    version = str(md.fmiVersion)
    if not (version.startswith("2.") or version.startswith("3.")):
        raise InvalidPlantError(
            f"{path.name} is an FMI {version} FMU; FMI 2.0 and 3.0 Co-Simulation FMUs are "
            "supported (export it as FMI 2.0 or 3.0)."
        )
    if md.coSimulation is None:
        kinds = [k for k in ("modelExchange", "scheduledExecution") if getattr(md, k, None)]
        raise InvalidPlantError(
            f"{path.name} has no Co-Simulation interface (it offers "
            f"{', '.join(kinds) or 'none'}); export it as a Co-Simulation FMU (with a solver)."
        )
    variables = {}
    for v in md.modelVariables:
        variables[v.name] = FmuVariable(
            name=v.name,
            value_reference=int(v.valueReference),
            type=str(v.type),
            causality=str(v.causality or "local"),
            variability=str(v.variability or "continuous"),
            initial=None if v.initial is None else str(v.initial),
            start=None if v.start is None else str(v.start),
            scalar=not getattr(v, "dimensions", None),
        )
    return FmuInfo(
        path=path,
        fmi_version=version,
        model_name=str(md.modelName),
        model_identifier=str(md.coSimulation.modelIdentifier),
        guid=str(md.guid),
        variables=variables,
    )


_FLOAT_TYPES = ("Real", "Float64", "Float32")
_INT_TYPES = (
    "Integer", "Enumeration", "Int8", "UInt8", "Int16", "UInt16", "Int32", "UInt32", "Int64",
    "UInt64",
)  # fmt: skip


def coerce_value(var: FmuVariable, value: Any) -> float | int | bool | str:
    """``value`` as the type of ``var`` (a number for a real, an integer, true/false, a
    string); ``ValueError`` in words otherwise."""
    if var.type in _FLOAT_TYPES:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise InvalidPlantError(
                f"{var.name!r} is a {var.type} and takes a number, not {value!r}"
            )
        if not math.isfinite(value):
            raise InvalidPlantError(f"{var.name!r} must be finite, but got {value!r}")
        return float(value)
    if var.type in _INT_TYPES:
        if isinstance(value, float) and value.is_integer():
            value = int(value)
        if isinstance(value, bool) or not isinstance(value, int):
            raise InvalidPlantError(
                f"{var.name!r} is an {var.type} and takes an integer, not {value!r}"
            )
        return value
    if var.type == "Boolean":
        if value not in (0, 1):  # True, False, 0, 1
            raise InvalidPlantError(
                f"{var.name!r} is a Boolean and takes true/false, not {value!r}"
            )
        return bool(value)
    if var.type == "String":
        if not isinstance(value, str):
            raise InvalidPlantError(f"{var.name!r} is a String and takes text, not {value!r}")
        return value
    raise InvalidPlantError(
        f"{var.name!r} is of type {var.type}, which cannot be set from a package"
    )


# fmpy's typed setters by FMI version and variable type
_SETTERS = {
    2: {"Real": "setReal", "Integer": "setInteger", "Enumeration": "setInteger",
        "Boolean": "setBoolean", "String": "setString"},
    3: {"Float64": "setFloat64", "Float32": "setFloat32", "Int8": "setInt8", "UInt8": "setUInt8",
        "Int16": "setInt16", "UInt16": "setUInt16", "Int32": "setInt32", "UInt32": "setUInt32",
        "Int64": "setInt64", "UInt64": "setUInt64", "Enumeration": "setInt64",
        "Boolean": "setBoolean", "String": "setString"},
}  # fmt: skip


class _Log3(_LogBuffer):
    """The FMI 3.0 logger ``(env, status, category, message)`` into the same buffer."""

    def __call__(self, env: object, status: int, category: bytes, message: bytes) -> None:  # type: ignore[override]
        super().__call__(env, None, status, category, message)


class FmuMappedPlant:
    """An FMI 2.0 or 3.0 Co-Simulation FMU as a closed-loop plant.

    Parameters
    ----------
    path : path
        The ``.fmu`` file.
    inputs : sequence of str
        The FMU input variable of each model input ``u_i`` (``nu`` names, real).
    outputs : sequence of str
        The FMU variable (output or local, real) read as each model state ``x_i`` (``nx``).
    start : mapping of str to value, optional
        Start values set before initialisation (numbers, integers, booleans, strings by the
        variable's type).
    parameters : mapping of str to value, optional
        FMU parameters, set before initialisation.
    initial_state : sequence of str or None, optional
        ``nx`` entries: the FMU variable set to ``x0_i`` on :meth:`reset` (a parameter or a
        start value), or None where the FMU starts the state by itself. After initialisation
        the outputs must equal ``x0`` (else :class:`InvalidPlantError` names the states that
        differ: the mapping is wrong or missing).
    substeps : int
        ``doStep`` calls per :meth:`step` (the control period split evenly).
    instance_name : str
        FMI instance name (appears in the FMU's log messages).

    Raises
    ------
    InvalidPlantError
        The FMU cannot be read, is not Co-Simulation, lacks a mapped variable, has no binary
        for this platform, or refuses a value.
    FmuError
        An FMI call failed (the message carries the FMU's log).
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        inputs: Sequence[str],
        outputs: Sequence[str],
        *,
        start: Mapping[str, Any] | None = None,
        parameters: Mapping[str, Any] | None = None,
        initial_state: Sequence[str | None] | None = None,
        substeps: int = 1,
        instance_name: str = "plant",
    ) -> None:
        self._fmu: Any = None
        self._unzipdir: str | None = None
        self._instantiated = False
        self._initialized = False
        self._failed = False
        self.t = 0.0
        self._t_anchor, self._dt, self._k = 0.0, math.nan, 0
        if isinstance(substeps, bool) or not isinstance(substeps, int) or substeps < 1:
            raise InvalidPlantError(f"`substeps >= 1` must hold, but got {substeps=}.")
        self.substeps = substeps
        self.info = info = describe_fmu(path)
        self.path = info.path
        self.nu, self.nx = len(inputs), len(outputs)
        if self.nu < 1 or self.nx < 1:
            raise InvalidPlantError("`inputs` and `outputs` must each name at least one variable.")
        init = list(initial_state) if initial_state is not None else [None] * self.nx
        if len(init) != self.nx:
            raise InvalidPlantError(
                f"`initial_state` must have one entry per output ({self.nx}), but got {len(init)}."
            )
        try:
            vr_in = [info.check("inputs", n).value_reference for n in inputs]
            vr_out = [info.check("outputs", n).value_reference for n in outputs]
            self._init_vars = [None if n is None else info.check("initial_state", n) for n in init]
            self._values = self._typed(start or {}, "start") + self._typed(
                parameters or {}, "parameters"
            )
        except ValueError as e:
            raise InvalidPlantError(f"{info.path.name}: {e}.") from None
        self._mapped_init = [i for i, v in enumerate(self._init_vars) if v is not None]

        if info.major == 2:
            from fmpy.fmi2 import fmi2Real, fmi2ValueReference

            real_t, vr_t = fmi2Real, fmi2ValueReference
        else:
            from fmpy.fmi3 import fmi3Float64, fmi3ValueReference

            real_t, vr_t = fmi3Float64, fmi3ValueReference
        self._vr_in = (vr_t * self.nu)(*vr_in)
        self._val_in = (real_t * self.nu)()
        self._u_in = np.frombuffer(self._val_in, dtype=float)
        self._vr_out = (vr_t * self.nx)(*vr_out)
        self._val_out = (real_t * self.nx)()
        self._x_out = np.frombuffer(self._val_out, dtype=float)

        self._unzipdir = tempfile.mkdtemp(prefix="ocptune-fmu-")
        # Safety net if close() is never called; close() is the normal path.
        self._finalizer = weakref.finalize(self, shutil.rmtree, self._unzipdir, True)
        try:
            self._load(instance_name)
            self._instantiate()
        except BaseException:
            self.close()
            raise

    # ------------------------------------------------------------------ public API

    def reset(self, x0: np.ndarray, t0: float = 0.0) -> None:
        """Restart from ``x0`` (nx,) at ``t0`` [s] on a fresh FMU instance."""
        x0 = np.asarray(x0, dtype=float).ravel()
        if x0.shape != (self.nx,):
            raise InvalidPlantError(f"`x0` must have shape ({self.nx},), but got {x0.shape}.")
        if not np.all(np.isfinite(x0)):
            raise InvalidPlantError(f"`x0` must be finite, but got {x0.tolist()}.")
        if not math.isfinite(t0):
            raise InvalidPlantError(f"`t0` must be finite, but got {t0=}.")
        self._require_open()
        if self._initialized or not self._instantiated:
            self._free_instance()
            self._instantiate()
        fmu = self._fmu
        self._failed = False
        with self._fmi("setting the start values and parameters", InvalidPlantError):
            values = list(self._values)
            for i in self._mapped_init:
                var = self._init_vars[i]
                assert var is not None
                values.append((var, float(x0[i])))
            for var, value in values:
                getattr(fmu, _SETTERS[self.info.major][var.type])([var.value_reference], [value])
        with self._fmi("initialising the FMU", InvalidPlantError):
            if self.info.major == 2:
                fmu.setupExperiment(startTime=t0)
                fmu.enterInitializationMode()
            else:
                fmu.enterInitializationMode(startTime=t0)
            fmu.exitInitializationMode()
        self._initialized = True
        self.t = float(t0)
        self._t_anchor, self._dt, self._k = self.t, math.nan, 0
        x = self._read("reading the outputs after initialisation")
        off = ~np.isclose(x, x0, rtol=1e-6, atol=1e-9)
        if off.any():
            self._failed = True
            rows = ", ".join(
                f"{self.info_outputs[i]}={x[i]:.6g} (x0: {x0[i]:.6g})" for i in np.flatnonzero(off)
            )
            raise InvalidPlantError(
                f"{self.path.name}: after initialisation the FMU reports {rows}: its initial "
                "state does not follow x0. Map each such state to the FMU variable that sets "
                "it (a parameter or a start value) in the initial-state mapping."
            )

    def step(self, u: np.ndarray, dt: float) -> np.ndarray:
        """Hold ``u`` (nu,) for ``dt`` [s] (``substeps`` doStep calls); return ``x`` (nx,)."""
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
        h = dt / self.substeps
        stage = 0
        try:  # fmpy's fmi* methods raise FMICallException on a status above warning
            log.clear()
            self._set_real(fmu.component, self._vr_in, self.nu, self._val_in)
            stage = 1
            for j in range(self.substeps):
                log.clear()
                self._do_step(fmu, t + j * h, h)
            self._k += 1
            self.t = self._t_anchor + self._k * dt
            stage = 2
            log.clear()
            self._get_real(fmu.component, self._vr_out, self.nx, self._val_out)
        except Exception as e:
            what = (
                f"setting the inputs at t={t:g}",
                f"doStep from t={t:g} over dt={dt:g}",
                "reading the outputs",
            )[stage]
            self._raise(what, FmuError, e)
        return self._x_out.copy()

    def state(self) -> np.ndarray:
        """The measured state (nx,): the mapped outputs' current values."""
        self._require_open()
        return self._x_out.copy()

    def close(self) -> None:
        """Terminate and free the FMU, unload its library, remove the files; idempotent."""
        fmu, self._fmu = self._fmu, None
        try:
            if fmu is not None:
                try:
                    if self._instantiated and fmu.component is not None:
                        if self._initialized:
                            with contextlib.suppress(Exception):
                                fmu.terminate()
                        self._free_component(fmu)
                finally:
                    self._instantiated = self._initialized = False
                    fmu.freeLibrary()
        finally:
            if self._unzipdir is not None:
                self._finalizer()  # removes the directory once
                self._unzipdir = None

    def __enter__(self) -> FmuMappedPlant:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    # ------------------------------------------------------------------ internals

    @property
    def info_outputs(self) -> list[str]:
        by_vr = {v.value_reference: v.name for v in self.info.variables.values()}
        return [by_vr.get(int(vr), str(vr)) for vr in self._vr_out]

    def _typed(self, values: Mapping[str, Any], kind: str) -> list[tuple[FmuVariable, Any]]:
        out = []
        for name, value in values.items():
            var = self.info.check(kind, name)
            if var.type not in _SETTERS[self.info.major]:
                raise InvalidPlantError(f"{name!r} is of type {var.type}, which cannot be set")
            out.append((var, coerce_value(var, value)))
        return out

    def _load(self, instance_name: str) -> None:
        info = self.info
        assert self._unzipdir is not None
        try:
            fmpy.extract(str(info.path), unzipdir=self._unzipdir)
        except Exception as e:
            raise InvalidPlantError(f"cannot unzip {info.path.name}: {e}") from e
        if info.major == 2:
            from fmpy.fmi2 import (
                FMU2Slave,
                fmi2CallbackAllocateMemoryTYPE,
                fmi2CallbackFreeMemoryTYPE,
                fmi2CallbackFunctions,
                fmi2CallbackLoggerTYPE,
            )

            folder, cls = fmpy.platform, FMU2Slave
            self._log = _LogBuffer()
            self._callbacks = fmi2CallbackFunctions()
            self._callbacks.logger = fmi2CallbackLoggerTYPE(self._log)
            self._callbacks.allocateMemory = fmi2CallbackAllocateMemoryTYPE(fmpy.calloc)
            self._callbacks.freeMemory = fmi2CallbackFreeMemoryTYPE(fmpy.free)
        else:
            from fmpy.fmi3 import FMU3Slave

            folder, cls = fmpy.platform_tuple, FMU3Slave
            self._log = _Log3()
        binaries = pathlib.Path(self._unzipdir, "binaries")
        library = binaries / folder / (info.model_identifier + fmpy.sharedLibraryExtension)
        if not library.is_file():
            present = sorted(p.name for p in binaries.iterdir()) if binaries.is_dir() else []
            raise InvalidPlantError(
                f"{info.path.name} has no binary for this platform ({folder}/"
                f"{library.name}); it holds binaries for: {', '.join(present) or 'none'}. "
                "Export the FMU for this platform (or with its C sources compiled here)."
            )
        try:
            self._fmu = cls(
                guid=info.guid,
                unzipDirectory=self._unzipdir,
                modelIdentifier=info.model_identifier,
                instanceName=instance_name,
            )
        except Exception as e:  # OSError from ctypes, or a missing FMI function
            raise InvalidPlantError(f"cannot load the library of {info.path.name}: {e}") from e
        fmu = self._fmu
        if info.major == 2:
            from fmpy.fmi2 import fmi2True

            self._set_real, self._get_real = fmu.fmi2SetReal, fmu.fmi2GetReal

            def do_step(fmu: Any, t: float, h: float) -> None:
                fmu.fmi2DoStep(fmu.component, t, h, fmi2True)

            self._do_step = do_step
        else:
            from fmpy.fmi3 import fmi3Boolean, fmi3Float64

            event, terminate, early = fmi3Boolean(), fmi3Boolean(), fmi3Boolean()
            last = fmi3Float64()
            refs = (ctypes.byref(event), ctypes.byref(terminate), ctypes.byref(early))
            last_ref = ctypes.byref(last)

            def set3(c: Any, vr: Any, n: int, values: Any) -> None:
                fmu.fmi3SetFloat64(c, vr, n, values, n)

            def get3(c: Any, vr: Any, n: int, values: Any) -> None:
                fmu.fmi3GetFloat64(c, vr, n, values, n)

            def do_step3(fmu: Any, t: float, h: float) -> None:
                fmu.fmi3DoStep(fmu.component, t, h, True, *refs, last_ref)
                if terminate.value:
                    raise FmuError(
                        f"{info.path.name}: the FMU asked to end the simulation at t={last.value:g}"
                    )
                if early.value:
                    raise FmuError(f"{info.path.name}: the FMU returned early, at t={last.value:g}")

            self._set_real, self._get_real, self._do_step = set3, get3, do_step3

    def _instantiate(self) -> None:
        fmu = self._require_open()
        with self._fmi(f"instantiating {self.info.path.name}", InvalidPlantError):
            if self.info.major == 2:
                fmu.instantiate(callbacks=self._callbacks, loggingOn=True)
            else:
                fmu.instantiate(logMessage=self._log, loggingOn=True)
        self._instantiated = True
        self._initialized = False

    def _free_component(self, fmu: Any) -> None:
        if self.info.major == 2:
            fmu.fmi2FreeInstance(fmu.component)
        else:
            fmu.fmi3FreeInstance(fmu.component)
        fmu.component = None

    def _free_instance(self) -> None:
        fmu = self._require_open()
        if self._instantiated and fmu.component is not None:
            if self._initialized:
                with contextlib.suppress(Exception):
                    fmu.terminate()
            self._free_component(fmu)
        self._instantiated = self._initialized = False

    def _read(self, what: str) -> np.ndarray:
        fmu = self._require_open()
        with self._fmi(what):
            self._get_real(fmu.component, self._vr_out, self.nx, self._val_out)
        return self._x_out.copy()

    def _require_open(self) -> Any:
        if self._fmu is None:
            raise FmuError("the FMU plant is closed.")
        return self._fmu

    def _require_ready(self) -> Any:
        fmu = self._require_open()
        if not self._initialized:
            raise FmuError("the FMU plant is not initialised; call reset(x0) first.")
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
        """Raise ``error`` for the failed call ``what`` with the FMU's log messages; the plant
        refuses to step until :meth:`reset`. Our own errors pass as they are."""
        self._failed = True
        if isinstance(e, SimError):
            raise e
        detail = " ".join(self._log.messages) or str(e)
        raise error(f"{self.path.name}: {what} failed: {detail}") from e
