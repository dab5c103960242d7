"""A loaded problem package: its model, its OCP and the scenarios it builds."""

from __future__ import annotations

import contextlib
import importlib
import os
import pathlib
import sys
import tempfile
from collections.abc import Callable, Iterator, Mapping
from typing import Any

import casadi as ca
import numpy as np

from ocptune.mpc import OcpProblem, PathConstraint
from ocptune.mpc.errors import MpcError
from ocptune.mpc.models import Model
from ocptune.mpc.terminal import TerminalIngredients, lqr_terminal_ingredients
from ocptune.sim.errors import FmuError, InvalidPlantError, InvalidScenarioError, PackageError
from ocptune.sim.plant import Plant, Rk4Plant
from ocptune.sim.problems._archive import (
    _files,
    _unpack,
    cache_dir,
    checksum,
    install_archive,
    installed,
)
from ocptune.sim.problems._schema import PackageSpec, parse_package
from ocptune.sim.scenario import Quantity, Scenario

__all__ = ["PLANT_CHOICES", "ProblemPackage", "load_package", "validate_static"]

#: the ``plant`` option of a package's scenario: its FMU, or RK4 of the prediction model
PLANT_CHOICES = ("fmu", "rk4")
#: |f(x_ref, u_ref)| up to this (times max(1, |x_ref|)) counts as an equilibrium
EQUILIBRIUM_TOL = 1e-6


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip() or type(exc).__name__
    lines = [ln.strip() for ln in text.splitlines() if ln.strip()]
    # CasADi's messages end with the useful line after its source location
    return lines[-1] if len(lines) > 1 and ".cpp" in lines[0] else " ".join(lines)[:500]


def _cache_default_name(root: pathlib.Path) -> str | None:
    """``package-<sha12>`` for a package unpacked in the cache (its folder name is no name)."""
    try:
        in_cache = root.resolve().parent == cache_dir().resolve()
    except OSError:
        in_cache = False
    return f"package-{root.name[:12]}" if in_cache else None


@contextlib.contextmanager
def _package_imports(root: pathlib.Path, top: str) -> Iterator[None]:
    """Import from ``root`` without leaving a trace: ``root`` on ``sys.path`` and the
    package's modules in ``sys.modules`` only while inside; modules of the same top-level
    name imported before are set aside and put back (two packages may both have a
    ``model.py``), and no ``__pycache__`` is written into the package."""
    saved = {k: v for k, v in sys.modules.items() if k == top or k.startswith(top + ".")}
    for k in saved:
        del sys.modules[k]
    before = set(sys.modules)
    entry = str(root)
    sys.path.insert(0, entry)
    bytecode = sys.dont_write_bytecode
    sys.dont_write_bytecode = True
    importlib.invalidate_caches()
    try:
        yield
    finally:
        sys.dont_write_bytecode = bytecode
        with contextlib.suppress(ValueError):
            sys.path.remove(entry)
        base = os.path.realpath(entry) + os.sep
        for k in set(sys.modules) - before:
            f = getattr(sys.modules[k], "__file__", None)
            if k == top or k.startswith(top + ".") or (f and os.path.realpath(f).startswith(base)):
                del sys.modules[k]
        sys.modules.update(saved)


def _call_factory(spec: PackageSpec) -> Any:
    assert spec.model.factory is not None
    module, attr = spec.model.factory.split(":")
    fld = "[model] factory"
    with _package_imports(spec.root, module.split(".")[0]):
        try:
            obj: Any = importlib.import_module(module)
        except Exception as e:
            raise spec.error(fld, f"importing {module!r} failed: {type(e).__name__}: {e}") from e
        for part in attr.split("."):
            if not hasattr(obj, part):
                raise spec.error(fld, f"module {module!r} has no {attr!r}")
            obj = getattr(obj, part)
        if not callable(obj):
            raise spec.error(fld, f"{spec.model.factory} is not a function")
        try:
            return obj()
        except Exception as e:
            raise spec.error(fld, f"{spec.model.factory}() failed: {type(e).__name__}: {e}") from e


def _load_function(spec: PackageSpec, fld: str, rel: str) -> ca.Function:
    try:
        return ca.Function.load(str(spec.file(rel)))
    except Exception as e:  # CasADi raises RuntimeError with its C++ context
        raise spec.error(
            fld, f"cannot load {rel!r} as a casadi.Function (Function.save): {_first_line(e)}"
        ) from None


def _wrap(
    fn: ca.Function, sizes: tuple[int, ...], n_out: int, name: str, in_names: list[str],
    out_name: str, what: str,
) -> ca.Function:  # fmt: skip
    """``fn`` as a function of column vectors of ``sizes`` with the given names; raises
    ``ValueError`` saying what does not fit."""
    if fn.n_in() != len(sizes) or fn.n_out() != 1:
        raise InvalidScenarioError(
            f"{what} must map ({', '.join(in_names)}) to one output, but it has "
            f"{fn.n_in()} inputs and {fn.n_out()} outputs"
        )
    for i, n in enumerate(sizes):
        if fn.numel_in(i) != n:
            raise InvalidScenarioError(
                f"{what}: input {i + 1} ({in_names[i]}) must have {n} elements, but has shape "
                f"{fn.size_in(i)}"
            )
    if n_out >= 0 and fn.numel_out(0) != n_out:
        raise InvalidScenarioError(
            f"{what}: the output must have {n_out} elements, but has shape {fn.size_out(0)}"
        )
    for sym in (ca.SX, ca.MX):
        args: list[Any] = [sym.sym(nm, n) for nm, n in zip(in_names, sizes, strict=True)]
        try:
            out = fn.call([ca.reshape(a, fn.size_in(i)) for i, a in enumerate(args)])[0]
        except Exception:
            if sym is ca.MX:
                raise
            continue  # a function that cannot be evaluated on SX (external, callback)
        return ca.Function(name, args, [ca.vec(out)], in_names, [out_name])
    raise AssertionError("unreachable")


def _dynamics(spec: PackageSpec) -> ca.Function:
    m = spec.model
    fld = "[model] function" if m.function is not None else "[model] factory"
    if m.function is not None:
        fn = _load_function(spec, fld, m.function)
    else:
        fn = _call_factory(spec)
        if not isinstance(fn, ca.Function):
            raise spec.error(
                fld, f"{m.factory}() must return a casadi.Function, but returned "
                f"{type(fn).__name__}",
            )  # fmt: skip
    try:
        return _wrap(
            fn, (len(m.states), len(m.inputs)), len(m.states), f"{spec.name}_dynamics",
            ["x", "u"], "xdot", "the dynamics (x, u) -> xdot",
        )  # fmt: skip
    except Exception as e:
        raise spec.error(fld, _first_line(e)) from None


def _evaluate(spec: PackageSpec, dyn: ca.Function, x: np.ndarray, u: np.ndarray) -> np.ndarray:
    fld = "[model] function" if spec.model.function is not None else "[model] factory"
    try:
        f = np.array(dyn(x, u), dtype=float).ravel()
    except Exception as e:
        raise spec.error(
            fld, f"the dynamics do not evaluate at (x_ref, u_ref): {_first_line(e)}"
        ) from None
    if not np.all(np.isfinite(f)):
        bad = [spec.model.states[i] for i in np.flatnonzero(~np.isfinite(f))]
        raise spec.error(
            fld,
            f"the dynamics evaluate to non-finite derivatives of {', '.join(bad)} at (x_ref, "
            f"u_ref) = ({x.tolist()}, {u.tolist()})",
        )
    return f


_Path = tuple[PathConstraint, ca.Function, np.ndarray, np.ndarray]


def _path(spec: PackageSpec, nx: int, nu: int) -> _Path | None:
    o = spec.ocp
    if o.path is None:
        return None
    fn = _load_function(spec, "[ocp] path", o.path)
    try:
        g = _wrap(fn, (nx, nu), -1, "path", ["x", "u"], "g", "the path function (x, u) -> g")
    except Exception as e:
        raise spec.error("[ocp] path", _first_line(e)) from None
    ng = int(g.numel_out(0))
    bounds = []
    for key, value, default in (
        ("path_min", o.path_min, -np.inf),
        ("path_max", o.path_max, np.inf),
    ):
        if value is None:
            bounds.append(np.full(ng, default))
        elif isinstance(value, list):
            if len(value) != ng:
                raise spec.error(
                    f"[ocp] {key}", f"must have {ng} entries (the size of g), but got {len(value)}"
                )
            bounds.append(np.array(value, dtype=float))
        else:
            bounds.append(np.full(ng, float(value)))
    lo, hi = bounds
    if np.any(~(lo <= hi)):
        raise spec.error("[ocp] path_max", "must be at least path_min for every entry of g")
    # mpc's form g(x, u, p) <= 0: rows g - max where max is finite, min - g where min is
    x = ca.SX.sym("x", nx)
    u = ca.SX.sym("u", nu)
    p = ca.SX.sym("p", 0)
    gx = g(x, u)
    rows = [gx[i] - hi[i] for i in range(ng) if np.isfinite(hi[i])]
    rows += [lo[i] - gx[i] for i in range(ng) if np.isfinite(lo[i])]
    if not rows:
        raise spec.error("[ocp] path", "every bound on g is infinite: nothing to constrain")
    le = ca.Function("path_le", [x, u, p], [ca.vertcat(*rows)], ["x", "u", "p"], ["g"])
    pc = PathConstraint(name="path", function=le, nodes=o.path_nodes)
    return pc, g, lo, hi


def _terminal(
    spec: PackageSpec, model: Model, dyn: ca.Function
) -> tuple[np.ndarray, float | None, TerminalIngredients | None]:
    o = spec.ocp
    nx = model.nx
    if o.terminal == "none":
        return np.zeros((nx, nx)), None, None
    if o.terminal == "given":
        assert o.P is not None
        return o.P, o.alpha, None
    x_ref = spec.scenario.reference_values[0]
    u_ref = spec.scenario.reference_input
    f = _evaluate(spec, dyn, x_ref, u_ref)
    worst = int(np.argmax(np.abs(f)))
    if abs(f[worst]) > EQUILIBRIUM_TOL * max(1.0, float(np.abs(x_ref).max())):
        where = "its first row" if spec.scenario.reference_file else "[scenario] reference"
        raise spec.error(
            "[ocp] terminal",
            "the LQR terminal ingredients (the default) need an equilibrium, but the reference "
            f"({where}) with [scenario] reference_input is none: f(x_ref, u_ref) = "
            f"{np.round(f, 6).tolist()} (d{model.state_names[worst]}/dt = {f[worst]:.3g}). "
            "Give the input that holds the reference in [scenario] reference_input, a "
            "reference that is an equilibrium, terminal = 'none', or [ocp.terminal] P",
        )
    try:
        term = lqr_terminal_ingredients(model, x_ref, u_ref, o.Q, o.R, u_max=o.u_max, u_min=o.u_min)
    except MpcError as e:
        raise spec.error("[ocp] terminal", f"the LQR terminal ingredients: {e}") from None
    alpha = term.alpha if np.isfinite(term.alpha) else None
    return np.array(term.P), alpha, term


def _weighted_error(Q: np.ndarray) -> Callable[[np.ndarray, np.ndarray], np.ndarray]:
    def tracking_error(X: np.ndarray, R: np.ndarray) -> np.ndarray:
        e = np.asarray(X) - np.asarray(R)
        return np.sqrt(np.maximum(np.einsum("ki,ij,kj->k", e, Q, e), 0.0))

    return tracking_error


class ProblemPackage:
    """A loaded, fully checked problem package (see :func:`load_package`).

    Attributes
    ----------
    name, description : str
        From the toml (``name`` defaults to the directory's name).
    root : Path
        The directory it was read from (the cache folder for a ``.zip``).
    toml_path : Path
        ``root / "ocptune.toml"``.
    checksum : str
        sha256 hex of the canonical archive (:func:`archive`).
    spec : PackageSpec
        The checked toml.
    model : Model
        The prediction model, with names and units.
    problem : OcpProblem
        The OCP the MPC solves.
    terminal : TerminalIngredients or None
        The LQR design when ``terminal = "lqr"`` (``P``, gain ``K``, level ``alpha``).
    """

    def __init__(
        self,
        spec: PackageSpec,
        checksum: str,
        model: Model,
        problem: OcpProblem,
        terminal: TerminalIngredients | None,
        path: tuple[ca.Function, np.ndarray, np.ndarray] | None,
    ) -> None:
        self.spec = spec
        self.checksum = checksum
        self.model = model
        self.problem = problem
        self.terminal = terminal
        self._path = path

    @property
    def name(self) -> str:
        return self.spec.name

    @property
    def description(self) -> str:
        return self.spec.description

    @property
    def root(self) -> pathlib.Path:
        return self.spec.root

    @property
    def toml_path(self) -> pathlib.Path:
        return self.spec.toml_path

    @property
    def space_hint(self) -> dict[str, list[float]] | None:
        """The ``[search]`` table (``length_bounds``, ``horizon_bounds`` [s]) or None."""
        return (
            None if self.spec.search is None else {k: list(v) for k, v in self.spec.search.items()}
        )

    @property
    def default_plant(self) -> str:
        """``"fmu"`` or ``"rk4"`` (kind = 'model')."""
        return "fmu" if self.spec.plant.kind == "fmu" else "rk4"

    @property
    def plant_choices(self) -> tuple[str, ...]:
        return PLANT_CHOICES if self.spec.plant.kind == "fmu" else ("rk4",)

    def __repr__(self) -> str:
        return f"ProblemPackage({self.name!r}, checksum={self.checksum[:12]})"

    # ---- scenarios ------------------------------------------------------------------

    def plant_factory(
        self, plant: str | None = None, plant_parameters: Mapping[str, Any] | None = None
    ) -> Callable[[], Plant]:
        """``() -> Plant``: nothing is loaded until it is called."""
        plant = self.default_plant if plant is None else plant
        if plant not in self.plant_choices:
            raise InvalidScenarioError(
                f"`plant` must be one of {', '.join(map(repr, self.plant_choices))} for "
                f"problem package {self.name!r}, but got {plant!r}."
            )
        spec = self.spec
        if plant == "rk4":
            substeps = spec.plant.substeps if spec.plant.kind == "model" else 10
            dynamics = self.model.dynamics
            return lambda: Rk4Plant(dynamics, substeps=substeps)
        p = spec.plant
        assert p.fmu is not None
        params = dict(p.parameters)
        if plant_parameters:
            from ocptune.sim.fmu.generic import coerce_value
            from ocptune.sim.problems._archive import package_fmu_info

            info = package_fmu_info(spec.root, p.fmu)
            for key, value in plant_parameters.items():
                try:
                    params[key] = coerce_value(info.check("parameters", key), value)
                except ValueError as e:
                    raise InvalidScenarioError(f"`plant_parameters` {key!r}: {e}.") from None
        path = spec.file(p.fmu)
        label, name = spec.label, spec.name

        def make() -> Plant:
            from ocptune.sim.fmu.generic import FmuMappedPlant

            class PackagePlant(FmuMappedPlant):
                def reset(self, x0: np.ndarray, t0: float = 0.0) -> None:
                    try:
                        super().reset(x0, t0)
                    except (InvalidPlantError, FmuError) as e:
                        raise PackageError(label, "[plant] initial_state", str(e)) from e

            try:
                return PackagePlant(
                    path,
                    p.inputs,
                    p.outputs,
                    start=p.start,
                    parameters=params,
                    initial_state=p.initial_state,
                    substeps=p.substeps,
                    instance_name=name,
                )
            except (InvalidPlantError, FmuError) as e:
                raise PackageError(label, "[plant] fmu", str(e)) from e

        return make

    def scenario(
        self,
        *,
        plant: str | None = None,
        duration: float | None = None,
        plant_parameters: Mapping[str, Any] | None = None,
    ) -> Scenario:
        """The package's closed-loop scenario.

        Parameters
        ----------
        plant : {"fmu", "rk4"}, optional
            The package's FMU (its default with ``kind = "fmu"``) or the prediction model
            integrated by RK4 (10 steps per control period; ``[plant] substeps`` for
            ``kind = "model"``).
        duration : float, optional
            Simulated time of each run [s] (default ``[scenario] duration``).
        plant_parameters : mapping, optional
            FMU parameters set on top of ``[plant] parameters`` (e.g. a mass mismatch).
        """
        s = self.spec.scenario
        if duration is not None and not (
            isinstance(duration, int | float) and np.isfinite(duration) and duration > 0
        ):
            raise InvalidScenarioError(f"`duration` must be a positive number, got {duration!r}.")
        if plant_parameters and (plant or self.default_plant) != "fmu":
            raise InvalidScenarioError("`plant_parameters` are FMU parameters: use plant='fmu'.")
        factory = self.plant_factory(plant, plant_parameters)
        model, problem = self.model, self.problem
        quantities = {
            "tracking_error": Quantity(label="Q-weighted tracking error √(eᵀQe)", unit="-")
        }
        checks: dict[str, Callable[..., np.ndarray]] = {}
        o = self.spec.ocp
        bounded = np.isfinite(o.x_min) | np.isfinite(o.x_max)
        if bounded.any():
            x_min, x_max = o.x_min, o.x_max

            def state_bound_violation(X: np.ndarray, _U: Any, _p: Any) -> np.ndarray:
                X = np.atleast_2d(X)
                with np.errstate(invalid="ignore"):
                    v = np.maximum(X - x_max, x_min - X)
                return np.max(np.where(bounded, v, -np.inf), axis=1)

            checks["state_bound_violation"] = state_bound_violation
            quantities["state_bound_violation"] = Quantity(
                label="state bound violation (in the state's unit)", unit=""
            )
        if self._path is not None:
            g, lo, hi = self._path

            def path_violation(X: np.ndarray, U: np.ndarray, _p: Any) -> np.ndarray:
                X, U = np.atleast_2d(X), np.atleast_2d(U)
                G = np.array(g.map(X.shape[0])(X.T, U.T), dtype=float).T  # (K, ng)
                with np.errstate(invalid="ignore"):
                    v = np.maximum(G - hi, lo - G)
                return np.max(v, axis=1)

            checks["path_violation"] = path_violation
            quantities["path_violation"] = Quantity(label="path constraint violation", unit="")
        return Scenario(
            name=self.name,
            description=self.description,
            model=model,
            problem=problem,
            control_period=s.control_period,
            baseline_intervals=s.baseline_intervals,
            duration=s.duration if duration is None else float(duration),
            initial_states=tuple(np.array(x) for x in s.initial_states),
            reference=s.reference_at,
            plant_factory=factory,
            signals={"tracking_error": _weighted_error(np.asarray(problem.Q))},
            plant_checks=checks,
            state_labels=model.state_names,
            input_labels=model.input_names,
            quantities=quantities,
            # [search]: the package's own search-space bounds (tuner.space.derive_space)
            search_bounds={k: (v[0], v[1]) for k, v in (self.space_hint or {}).items()} or None,
        )

    def check_plant(self, plant: str | None = None) -> np.ndarray:
        """Build the plant, start it from the first initial state, hold the reference input
        for one control period and close it; return the state it reached. Errors (an FMU
        that does not load or instantiate, a wrong initial-state mapping) are
        :class:`PackageError`."""
        s = self.spec.scenario
        with self.plant_factory(plant)() as p:
            p.reset(np.array(s.initial_states[0]))
            try:
                x = p.step(s.reference_input, s.control_period)
            except FmuError as e:
                raise self.spec.error("[plant] fmu", str(e)) from e
        if not np.all(np.isfinite(x)):
            raise self.spec.error("[plant] outputs", f"the plant reports non-finite states {x}")
        return x

    def describe(self) -> dict[str, Any]:
        """A JSON-ready summary: names, units, timing, plant, terminal, files, checksum."""
        spec, s, p, o = self.spec, self.spec.scenario, self.spec.plant, self.spec.ocp
        m = self.model
        plant: dict[str, Any] = {
            "kind": p.kind,
            "default": self.default_plant,
            "choices": list(self.plant_choices),
            "substeps": p.substeps,
        }
        if p.kind == "fmu":
            plant.update(
                fmu=p.fmu,
                fmi_version=p.fmi_version,
                inputs=dict(zip(m.input_names, p.inputs, strict=True)),
                outputs=dict(zip(m.state_names, p.outputs, strict=True)),
                initial_state={
                    k: v for k, v in zip(m.state_names, p.initial_state, strict=True) if v
                },
                parameters=dict(p.parameters),
                start=dict(p.start),
            )
        alpha = self.problem.terminal_alpha
        return {
            "name": self.name,
            "description": self.description,
            "checksum": self.checksum,
            "scenario_name": f"package:{self.checksum}",
            "states": [
                {"name": n, "unit": u} for n, u in zip(m.state_names, m.state_units, strict=True)
            ],
            "inputs": [
                {"name": n, "unit": u} for n, u in zip(m.input_names, m.input_units, strict=True)
            ],
            "control_period_s": s.control_period,
            "duration_s": s.duration,
            "baseline_intervals": s.baseline_intervals,
            "baseline_horizon_s": s.control_period * s.baseline_intervals,
            "n_runs": len(s.initial_states),
            "reference": s.reference_file or "constant",
            "plant": plant,
            "terminal": {
                "kind": o.terminal,
                "alpha": None if alpha is None else float(alpha),
                "penalty": o.terminal_penalty,
            },
            "path_constraint": o.path,
            "search": self.space_hint,
            "files": [name for name, _ in _files(spec.root)],
        }


def _root_of(path: str | os.PathLike[str]) -> pathlib.Path:
    """The package directory of ``path``; a ``.zip`` is installed into the cache first."""
    p = pathlib.Path(path)
    if p.is_dir():
        return p
    if p.is_file():
        name = install_archive(p.read_bytes())
        root = installed(name.split(":", 1)[1])
        assert root is not None
        return root
    raise PackageError(str(p.name or p), "", "no such package directory or .zip file")


def validate_static(path: str | os.PathLike[str] | bytes) -> PackageSpec:
    """The static check of a package (a directory, a ``.zip`` or the bytes of one).

    Reads the toml, the presence of the files it names, the reference CSV and the FMU's
    ``modelDescription.xml`` (fmpy): it loads no CasADi function, runs no Python of the
    package and loads no native code, so it is safe where the package is not trusted (an
    API process). For a zip, the returned spec's ``root`` was a temporary folder, removed.

    Raises
    ------
    PackageError
        The first invalid field, naming the file and the field.
    """
    if isinstance(path, bytes | bytearray):
        data: bytes | None = bytes(path)
        source = "the archive"
    elif pathlib.Path(path).is_file():
        data, source = pathlib.Path(path).read_bytes(), pathlib.Path(path).name
    else:
        data = None
    if data is None:
        root = pathlib.Path(path)  # type: ignore[arg-type]
        if not root.is_dir():
            raise PackageError(str(root.name or root), "", "no such package directory or .zip file")
        return parse_package(root, default_name=_cache_default_name(root))
    with tempfile.TemporaryDirectory(prefix="ocptune-pkg-") as tmp:
        root = _unpack(data, pathlib.Path(tmp, "package"), source=source)
        return parse_package(root, default_name="package")


def load_package(path: str | os.PathLike[str]) -> ProblemPackage:
    """Load and fully check the problem package at ``path`` (a directory or a ``.zip``).

    Beyond :func:`validate_static` this loads the model (the saved CasADi function, or the
    package's Python factory), evaluates it at the reference ``(x_ref, u_ref)``, loads the
    path function, designs the LQR terminal ingredients (``terminal = "lqr"``, at the
    reference, which must be an equilibrium) and builds the OCP. The plant is not started
    (:meth:`ProblemPackage.check_plant` does). A ``.zip`` is installed into the local cache
    (:func:`install_archive`) and read from there.

    Raises
    ------
    PackageError
        The first invalid field, naming the file and the field.
    """
    root = _root_of(path)
    spec = parse_package(root, default_name=_cache_default_name(root))
    digest = checksum(root)
    dyn = _dynamics(spec)
    m = spec.model
    try:
        model = Model(
            name=spec.name,
            dynamics=dyn,
            state_names=m.states,
            input_names=m.inputs,
            state_units=m.state_units,
            input_units=m.input_units,
        )
    except MpcError as e:
        raise spec.error("[model]", str(e)) from None
    _evaluate(spec, dyn, spec.scenario.reference_values[0], spec.scenario.reference_input)
    for i, x0 in enumerate(spec.scenario.initial_states):
        try:
            _evaluate(spec, dyn, x0, spec.scenario.reference_input)
        except PackageError as e:
            raise spec.error(
                f"[scenario] initial_states[{i}]", e.detail.replace("(x_ref, u_ref)", "this state")
            ) from None
    pc = _path(spec, model.nx, model.nu)
    P, alpha, term = _terminal(spec, model, dyn)
    o = spec.ocp
    try:
        problem = OcpProblem(
            dynamics=dyn,
            Q=o.Q,
            R=o.R,
            P=P,
            terminal_alpha=alpha,
            terminal_penalty=o.terminal_penalty if alpha is not None else None,
            u_min=o.u_min,
            u_max=o.u_max,
            x_min=o.x_min if np.isfinite(o.x_min).any() else None,
            x_max=o.x_max if np.isfinite(o.x_max).any() else None,
            path_constraints=() if pc is None else (pc[0],),
        )
    except MpcError as e:
        raise spec.error("[ocp]", str(e)) from None
    return ProblemPackage(
        spec, digest, model, problem, term, None if pc is None else (pc[1], pc[2], pc[3])
    )
