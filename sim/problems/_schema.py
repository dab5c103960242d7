"""``ocptune.toml`` schema v1: parsing and the static check (see the package docstring).

Everything here reads only the toml, the presence of the files it names, the reference CSV
and the FMU's ``modelDescription.xml``: no CasADi function is loaded, no user Python runs,
no native code is loaded.
"""

from __future__ import annotations

import collections
import csv
import difflib
import math
import os
import pathlib
import re
import tomllib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ocptune.sim.errors import InvalidPlantError, PackageError
from ocptune.sim.fmu.generic import FmuInfo, coerce_value
from ocptune.sim.problems._archive import TOML_NAME, package_fmu_info

__all__ = [
    "SCHEMA_VERSION",
    "ModelSpec",
    "OcpSpec",
    "PackageSpec",
    "PlantSpec",
    "ScenarioSpec",
    "parse_package",
]

SCHEMA_VERSION = 1

KEYS: dict[str, tuple[str, ...]] = {
    "": ("schema", "name", "description", "model", "ocp", "plant", "scenario", "search"),
    "model": ("function", "factory", "states", "inputs", "state_units", "input_units"),
    "ocp": (
        "Q", "R", "u_min", "u_max", "x_min", "x_max", "path", "path_min", "path_max",
        "path_nodes", "terminal", "terminal_penalty",
    ),
    "ocp.terminal": ("P", "alpha"),
    "plant": (
        "kind", "fmu", "inputs", "outputs", "initial_state", "start", "parameters", "substeps",
    ),
    "scenario": (
        "control_period", "duration", "baseline_intervals", "reference", "reference_input",
        "initial_states",
    ),
    "search": ("length_bounds", "horizon_bounds"),
}  # fmt: skip
REQUIRED: dict[str, tuple[str, ...]] = {
    "": ("model", "ocp", "scenario"),
    "model": ("states", "inputs"),
    "ocp": ("Q", "R"),
    "scenario": ("control_period", "duration", "initial_states"),
}
_FACTORY = re.compile(r"^[A-Za-z_]\w*(\.[A-Za-z_]\w*)*:[A-Za-z_]\w*(\.[A-Za-z_]\w*)*$")
_FMU_KEYS = ("fmu", "inputs", "outputs", "initial_state", "start", "parameters")


@dataclass(frozen=True, kw_only=True)
class ModelSpec:
    """``[model]``: where the dynamics come from, names and units."""

    function: str | None
    factory: str | None
    states: tuple[str, ...]
    inputs: tuple[str, ...]
    state_units: tuple[str, ...]
    input_units: tuple[str, ...]


@dataclass(frozen=True, kw_only=True)
class OcpSpec:
    """``[ocp]``: weights, bounds, path constraint, terminal ingredients (checked arrays)."""

    Q: np.ndarray
    R: np.ndarray
    u_min: np.ndarray
    u_max: np.ndarray
    x_min: np.ndarray
    x_max: np.ndarray
    path: str | None
    path_min: Any
    path_max: Any
    path_nodes: str | int
    terminal: str  # "lqr", "none" or "given"
    P: np.ndarray | None
    alpha: float | None
    terminal_penalty: float | None


@dataclass(frozen=True, kw_only=True)
class PlantSpec:
    """``[plant]``: ``kind`` ``"fmu"`` (with the mapping, FMU names in model order) or
    ``"model"`` (RK4 of the prediction model)."""

    kind: str
    fmu: str | None
    inputs: tuple[str, ...]
    outputs: tuple[str, ...]
    initial_state: tuple[str | None, ...]
    start: Mapping[str, Any]
    parameters: Mapping[str, Any]
    substeps: int
    fmi_version: str | None


@dataclass(frozen=True, kw_only=True)
class ScenarioSpec:
    """``[scenario]``: timing, reference (constant or table) and initial states."""

    control_period: float
    duration: float
    baseline_intervals: int
    reference_file: str | None
    reference_times: np.ndarray  # (m,), one row for a constant
    reference_values: np.ndarray  # (m, nx)
    reference_input: np.ndarray
    initial_states: tuple[np.ndarray, ...]

    def reference_at(self, t: Any) -> np.ndarray:
        """Reference states at the times ``t`` (n,) -> (n, nx): linear in t, held beyond the
        ends."""
        t = np.atleast_1d(np.asarray(t, dtype=float))
        vals = self.reference_values
        if vals.shape[0] == 1:
            return np.broadcast_to(vals[0], (t.size, vals.shape[1])).copy()
        return np.column_stack(
            [np.interp(t, self.reference_times, vals[:, j]) for j in range(vals.shape[1])]
        )


@dataclass(frozen=True, kw_only=True)
class PackageSpec:
    """A statically checked ``ocptune.toml``."""

    root: pathlib.Path
    toml_path: pathlib.Path
    label: str
    name: str
    description: str
    model: ModelSpec
    ocp: OcpSpec
    plant: PlantSpec
    scenario: ScenarioSpec
    search: dict[str, list[float]] | None = field(default=None)

    def file(self, rel: str) -> pathlib.Path:
        return self.root.joinpath(*rel.split("/"))

    def error(self, fld: str, detail: str) -> PackageError:
        return PackageError(self.label, fld, detail)


# ---- helpers ----------------------------------------------------------------------------


class _Ctx:
    def __init__(self, root: pathlib.Path, label: str) -> None:
        self.root, self.label = root, label

    def err(self, fld: str, detail: str) -> PackageError:
        return PackageError(self.label, fld, detail)


def _field(table: str, key: str) -> str:
    return f"[{table}] {key}" if table else key


def _table(ctx: _Ctx, doc: Mapping[str, Any], table: str) -> dict[str, Any]:
    """``doc`` checked for unknown (typo'd) and missing keys."""
    valid = KEYS[table]
    for key in doc:
        if key not in valid:
            close = difflib.get_close_matches(key, valid, n=1)
            hint = f"; did you mean {close[0]!r}?" if close else ""
            where = f"[{table}]" if table else "the top level"
            raise ctx.err(
                _field(table, key),
                f"unknown key{hint} Valid keys of {where}: {', '.join(valid)}.",
            )
    missing = [k for k in REQUIRED.get(table, ()) if k not in doc]
    if missing:
        what = f"[{missing[0]}]" if not table else _field(table, missing[0])
        raise ctx.err(what, "missing (required)")
    return dict(doc)


def _sub(ctx: _Ctx, doc: Mapping[str, Any], key: str) -> dict[str, Any]:
    value = doc.get(key, {})
    if not isinstance(value, dict):
        raise ctx.err(f"[{key}]", f"must be a table, but got {_words(value)}")
    return _table(ctx, value, key)


def _words(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, dict):
        return "a table"
    if isinstance(value, list):
        return f"a list of {len(value)}"
    if isinstance(value, str):
        return f"the text {value!r}"
    return repr(value)


def _is_number(v: Any) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool)


def _number(
    ctx: _Ctx,
    fld: str,
    value: Any,
    *,
    positive: bool = False,
    allow: str = "",
) -> float:
    """A finite number (``allow`` ``"+"``/``"-"``: +inf/-inf accepted too)."""
    if not _is_number(value):
        raise ctx.err(fld, f"must be a number, but got {_words(value)}")
    v = float(value)
    if math.isnan(v):
        raise ctx.err(fld, "is NaN; give a finite number")
    if math.isinf(v) and not ((v > 0 and "+" in allow) or (v < 0 and "-" in allow)):
        raise ctx.err(fld, f"must be finite, but got {v}")
    if positive and not v > 0:
        raise ctx.err(fld, f"must be positive, but got {value!r}")
    return v


def _integer(ctx: _Ctx, fld: str, value: Any, *, minimum: int = 1) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise ctx.err(fld, f"must be an integer, but got {_words(value)}")
    if value < minimum:
        raise ctx.err(fld, f"must be at least {minimum}, but got {value}")
    return int(value)


#: the most names a list of the toml may hold (states, inputs): an MPC model has tens; the
#: check was O(n^2) and 100,000 names took 2.5 min (issue 26, item 6)
MAX_NAMES = 10_000


def _names(ctx: _Ctx, fld: str, value: Any) -> tuple[str, ...]:
    if not isinstance(value, list) or not value:
        raise ctx.err(fld, f"must be a non-empty list of names, but got {_words(value)}")
    if len(value) > MAX_NAMES:
        raise ctx.err(fld, f"may hold at most {MAX_NAMES} names, but got {len(value)}")
    if not all(isinstance(v, str) and v.strip() for v in value):
        raise ctx.err(fld, f"must hold names (non-empty strings), but got {value!r}")
    dup = sorted(v for v, k in collections.Counter(value).items() if k > 1)
    if dup:
        raise ctx.err(fld, f"names must be unique, but {', '.join(map(repr, dup))} repeat")
    return tuple(value)


def _units(ctx: _Ctx, fld: str, value: Any, n: int) -> tuple[str, ...]:
    if value is None:
        return ("",) * n
    if not isinstance(value, list) or not all(isinstance(v, str) for v in value):
        raise ctx.err(fld, f"must be a list of unit strings, but got {_words(value)}")
    if len(value) != n:
        raise ctx.err(fld, f"must have {n} entries (one per name), but got {len(value)}")
    return tuple(value)


def _vector(
    ctx: _Ctx,
    fld: str,
    value: Any,
    names: Sequence[str],
    *,
    default: float | None = None,
    allow: str = "",
) -> np.ndarray:
    """A vector over ``names``: a list of ``len(names)`` numbers, one number for all, or a
    table by name (names left out take ``default``; without one they are required)."""
    n = len(names)
    if _is_number(value):
        return np.full(n, _number(ctx, fld, value, allow=allow))
    if isinstance(value, list):
        if len(value) != n:
            raise ctx.err(fld, f"must have {n} entries ({', '.join(names)}), but got {len(value)}")
        return np.array([_number(ctx, f"{fld}[{i}]", v, allow=allow) for i, v in enumerate(value)])
    if isinstance(value, dict):
        unknown = [k for k in value if k not in names]
        if unknown:
            raise ctx.err(
                f"{fld}.{unknown[0]}", f"is not a name of this model (names: {', '.join(names)})"
            )
        missing = [k for k in names if k not in value]
        if missing and default is None:
            raise ctx.err(fld, f"misses {', '.join(missing)} (give every name)")
        return np.array(
            [
                _number(ctx, f"{fld}.{k}", value[k], allow=allow) if k in value else default
                for k in names
            ],
            dtype=float,
        )
    raise ctx.err(fld, f"must be a list of {n} numbers or a table by name, but got {_words(value)}")


def _weights(
    ctx: _Ctx, fld: str, value: Any, names: Sequence[str], *, definite: bool
) -> np.ndarray:
    """A weight matrix: a diagonal (list or table by name, left-out names weigh 0), a full
    matrix (list of lists) or one number times the identity; symmetric, PSD (PD if
    ``definite``)."""
    n = len(names)
    if isinstance(value, list) and value and all(isinstance(r, list) for r in value):
        if len(value) != n or any(len(r) != n for r in value):
            shape = f"{len(value)} rows of lengths {[len(r) for r in value]}"
            raise ctx.err(fld, f"a full matrix must be {n} x {n}, but got {shape}")
        M = np.array(
            [
                [_number(ctx, f"{fld}[{i}][{j}]", v) for j, v in enumerate(row)]
                for i, row in enumerate(value)
            ]
        )
        if not np.allclose(M, M.T, rtol=1e-10, atol=1e-12):
            raise ctx.err(fld, "a full matrix must be symmetric")
        M = 0.5 * (M + M.T)
    else:
        d = _vector(ctx, fld, value, names, default=0.0)
        neg = [names[int(i)] for i in np.flatnonzero(d < 0)]
        if neg:
            raise ctx.err(fld, f"weights must be >= 0, but {', '.join(neg)} are negative")
        M = np.diag(d)
    eig = float(np.linalg.eigvalsh(M).min())
    scale = max(1.0, float(np.abs(M).max()))
    if definite and not eig > 1e-12 * scale:
        raise ctx.err(
            fld,
            f"must be positive definite (smallest eigenvalue {eig:.3g}): give every input a "
            "positive weight",
        )
    if eig < -1e-12 * scale:
        raise ctx.err(fld, f"must be positive semi-definite (smallest eigenvalue {eig:.3g})")
    return M


def _file(ctx: _Ctx, fld: str, value: Any, *, suffix: str | None = None) -> str:
    """A file inside the package (relative, ``/``-separated); returned as given."""
    if not isinstance(value, str) or not value.strip():
        raise ctx.err(fld, f"must be a file name in the package, but got {_words(value)}")
    rel = value.replace("\\", "/")
    if rel.startswith("/") or re.match(r"^[A-Za-z]:", rel) or ".." in rel.split("/"):
        raise ctx.err(fld, f"{value!r} must be a path inside the package (relative, no '..')")
    path = ctx.root.joinpath(*rel.split("/"))
    if not path.is_file():
        raise ctx.err(fld, f"{value!r}: no such file in the package")
    return rel


# ---- sections ---------------------------------------------------------------------------


def _model(ctx: _Ctx, doc: dict[str, Any]) -> ModelSpec:
    m = _sub(ctx, doc, "model")
    states = _names(ctx, "[model] states", m["states"])
    inputs = _names(ctx, "[model] inputs", m["inputs"])
    both = sorted(set(states) & set(inputs))
    if both:
        raise ctx.err("[model] inputs", f"{', '.join(both)} also name states; names must differ")
    function = factory = None
    if ("function" in m) == ("factory" in m):
        raise ctx.err(
            "[model]",
            "give exactly one of `function` (a casadi.Function.save file) and `factory` "
            "('module:function' in the package, returning a casadi.Function)",
        )
    if "function" in m:
        function = _file(ctx, "[model] function", m["function"])
    else:
        spec = m["factory"]
        if not isinstance(spec, str) or not _FACTORY.match(spec):
            raise ctx.err("[model] factory", f"must read 'module:function', but got {_words(spec)}")
        module = spec.split(":")[0]
        base = ctx.root.joinpath(*module.split("."))
        if not (base.with_suffix(".py").is_file() or (base / "__init__.py").is_file()):
            raise ctx.err(
                "[model] factory",
                f"no module {module!r} in the package ({module.replace('.', '/')}.py)",
            )
        factory = spec
    return ModelSpec(
        function=function,
        factory=factory,
        states=states,
        inputs=inputs,
        state_units=_units(ctx, "[model] state_units", m.get("state_units"), len(states)),
        input_units=_units(ctx, "[model] input_units", m.get("input_units"), len(inputs)),
    )


def _ocp(ctx: _Ctx, doc: dict[str, Any], model: ModelSpec) -> OcpSpec:
    o = _sub(ctx, doc, "ocp")
    xs, us = model.states, model.inputs
    Q = _weights(ctx, "[ocp] Q", o["Q"], xs, definite=False)
    R = _weights(ctx, "[ocp] R", o["R"], us, definite=True)
    bounds = {}
    for key, names, default, allow in (
        ("u_min", us, -math.inf, "-"),
        ("u_max", us, math.inf, "+"),
        ("x_min", xs, -math.inf, "-"),
        ("x_max", xs, math.inf, "+"),
    ):
        if key in o:
            bounds[key] = _vector(ctx, f"[ocp] {key}", o[key], names, default=default, allow=allow)
        else:
            bounds[key] = np.full(len(names), default)
    for lo, hi, names in (("u_min", "u_max", us), ("x_min", "x_max", xs)):
        bad = [names[i] for i in np.flatnonzero(~(bounds[lo] < bounds[hi]))]
        if bad:
            raise ctx.err(f"[ocp] {hi}", f"must exceed {lo} for every name, but not for {bad}")
    path = None
    path_min: Any = None
    path_max: Any = None
    if "path" in o:
        path = _file(ctx, "[ocp] path", o["path"])
        if "path_min" not in o and "path_max" not in o:
            raise ctx.err("[ocp] path", "needs `path_min` and/or `path_max` (bounds on g)")
        for key, allow in (("path_min", "-"), ("path_max", "+")):
            if key in o:
                value = o[key]
                if _is_number(value):
                    v: Any = _number(ctx, f"[ocp] {key}", value, allow=allow)
                elif isinstance(value, list):
                    v = [
                        _number(ctx, f"[ocp] {key}[{i}]", x, allow=allow)
                        for i, x in enumerate(value)
                    ]
                else:
                    raise ctx.err(
                        f"[ocp] {key}", f"must be a number or a list, but got {_words(value)}"
                    )
                if key == "path_min":
                    path_min = v
                else:
                    path_max = v
    else:
        for key in ("path_min", "path_max", "path_nodes"):
            if key in o:
                raise ctx.err(f"[ocp] {key}", "needs `path` (the saved (x, u) -> g function)")
    nodes: str | int = "all"
    if "path_nodes" in o:
        value = o["path_nodes"]
        if value == "all":
            nodes = "all"
        else:
            nodes = _integer(ctx, "[ocp] path_nodes", value)
    term = o.get("terminal", "lqr")
    P = alpha = None
    if isinstance(term, dict):
        t = _table(ctx, term, "ocp.terminal")
        if "P" not in t:
            raise ctx.err("[ocp.terminal] P", "missing (required in a given terminal)")
        P = _weights(ctx, "[ocp.terminal] P", t["P"], xs, definite=False)
        if "alpha" in t:
            alpha = _number(ctx, "[ocp.terminal] alpha", t["alpha"], positive=True)
        kind = "given"
    elif term in ("lqr", "none"):
        kind = str(term)
    else:
        raise ctx.err(
            "[ocp] terminal",
            f"must be 'lqr', 'none' or a table [ocp.terminal] with P (and alpha), but got "
            f"{_words(term)}",
        )
    penalty = None
    if "terminal_penalty" in o:
        penalty = _number(ctx, "[ocp] terminal_penalty", o["terminal_penalty"], positive=True)
        if kind == "none" or (kind == "given" and alpha is None):
            raise ctx.err(
                "[ocp] terminal_penalty",
                "softens the terminal region, so it needs one: terminal = 'lqr' or "
                "[ocp.terminal] alpha",
            )
    return OcpSpec(
        Q=Q,
        R=R,
        u_min=bounds["u_min"],
        u_max=bounds["u_max"],
        x_min=bounds["x_min"],
        x_max=bounds["x_max"],
        path=path,
        path_min=path_min,
        path_max=path_max,
        path_nodes=nodes,
        terminal=kind,
        P=P,
        alpha=alpha,
        terminal_penalty=penalty,
    )


def _mapping(
    ctx: _Ctx,
    table: str,
    value: Any,
    names: Sequence[str],
    info: FmuInfo,
    kind: str,
    *,
    complete: bool,
) -> dict[str, str]:
    fld = f"[plant] {table}"
    if not isinstance(value, dict):
        raise ctx.err(fld, f"must be a table (model name = FMU variable), but got {_words(value)}")
    for key, var in value.items():
        if key not in names:
            raise ctx.err(
                f"[plant.{table}] {key}",
                f"is not a {'state' if kind != 'inputs' else 'input'} of the model "
                f"({', '.join(names)})",
            )
        if not isinstance(var, str):
            raise ctx.err(f"[plant.{table}] {key}", f"must name an FMU variable, got {_words(var)}")
        try:
            info.check(kind, var)
        except ValueError as e:
            raise ctx.err(f"[plant.{table}] {key}", str(e)) from None
    if complete:
        missing = [n for n in names if n not in value]
        if missing:
            raise ctx.err(fld, f"misses {', '.join(missing)} (map every one to an FMU variable)")
    return dict(value)


def _values(ctx: _Ctx, table: str, value: Any, info: FmuInfo, kind: str) -> dict[str, Any]:
    if not isinstance(value, dict):
        raise ctx.err(
            f"[plant] {table}", f"must be a table (FMU variable = value), got {_words(value)}"
        )
    out = {}
    for name, v in value.items():
        try:
            out[name] = coerce_value(info.check(kind, name), v)
        except ValueError as e:
            raise ctx.err(f"[plant.{table}] {name}", str(e)) from None
    return out


def _plant(ctx: _Ctx, doc: dict[str, Any], model: ModelSpec) -> PlantSpec:
    p = _sub(ctx, doc, "plant")
    kind = p.get("kind", "fmu" if "fmu" in p else "model")
    if kind not in ("fmu", "model"):
        raise ctx.err(
            "[plant] kind",
            f"must be 'fmu' (an FMI 2.0/3.0 Co-Simulation FMU) or 'model' (RK4 of the "
            f"prediction model), but got {_words(kind)}",
        )
    if kind == "model":
        extra = [k for k in _FMU_KEYS if k in p]
        if extra:
            raise ctx.err(f"[plant] {extra[0]}", "belongs to kind = 'fmu', not 'model'")
        substeps = _integer(ctx, "[plant] substeps", p.get("substeps", 10))
        return PlantSpec(
            kind="model", fmu=None, inputs=(), outputs=(), initial_state=(), start={},
            parameters={}, substeps=substeps, fmi_version=None,
        )  # fmt: skip
    if "fmu" not in p:
        raise ctx.err("[plant] fmu", "missing (the FMU file of kind = 'fmu')")
    fmu = _file(ctx, "[plant] fmu", p["fmu"])
    for key in ("inputs", "outputs"):
        if key not in p:
            raise ctx.err(f"[plant] {key}", "missing (the mapping of model names to FMU variables)")
    substeps = _integer(ctx, "[plant] substeps", p.get("substeps", 1))
    try:
        info = package_fmu_info(ctx.root, fmu)
    except InvalidPlantError as e:
        raise ctx.err("[plant] fmu", str(e).rstrip(".")) from None
    ins = _mapping(ctx, "inputs", p["inputs"], model.inputs, info, "inputs", complete=True)
    outs = _mapping(ctx, "outputs", p["outputs"], model.states, info, "outputs", complete=True)
    init = _mapping(
        ctx, "initial_state", p.get("initial_state", {}), model.states, info, "initial_state",
        complete=False,
    )  # fmt: skip
    start = _values(ctx, "start", p.get("start", {}), info, "start")
    params = _values(ctx, "parameters", p.get("parameters", {}), info, "parameters")
    seen: dict[str, str] = {}
    for table, names in (
        ("initial_state", init.values()),
        ("start", start),
        ("parameters", params),
    ):
        for n in names:
            if n in seen:
                raise ctx.err(
                    f"[plant.{table}]",
                    f"the FMU variable {n!r} is set in [plant.{seen[n]}] already; set it once",
                )
            seen[n] = table
    return PlantSpec(
        kind="fmu",
        fmu=fmu,
        inputs=tuple(ins[n] for n in model.inputs),
        outputs=tuple(outs[n] for n in model.states),
        initial_state=tuple(init.get(n) for n in model.states),
        start=start,
        parameters=params,
        substeps=substeps,
        fmi_version=info.fmi_version,
    )


def _reference_csv(ctx: _Ctx, rel: str, states: Sequence[str]) -> tuple[np.ndarray, np.ndarray]:
    fld = "[scenario] reference"
    label = f"{ctx.root.name}/{rel}" if ctx.root.name else rel
    try:
        with open(ctx.root.joinpath(*rel.split("/")), newline="", encoding="utf-8") as f:
            reader = csv.reader(f)
            rows = [(reader.line_num, r) for r in reader if r and any(c.strip() for c in r)]
    except (OSError, UnicodeDecodeError, csv.Error) as e:
        raise ctx.err(fld, f"cannot read {rel!r}: {e}") from None
    if not rows:
        raise PackageError(label, "", "empty; it needs a header row (t, state names) and data")
    header = [c.strip() for c in rows[0][1]]
    if "t" not in header:
        raise PackageError(label, "header", f"no column 't' (the time [s]); columns: {header}")
    unknown = [c for c in header if c != "t" and c not in states]
    if unknown:
        raise PackageError(
            label, f"column {unknown[0]!r}", f"is not a state of the model ({', '.join(states)})"
        )
    missing = [s for s in states if s not in header]
    if missing:
        raise PackageError(label, "header", f"misses the state columns {', '.join(missing)}")
    if len(set(header)) != len(header):
        raise PackageError(label, "header", "a column name repeats")
    data = []
    for line, row in rows[1:]:
        where = f"line {line}"
        if len(row) != len(header):
            raise PackageError(
                label, where, f"has {len(row)} values, the header {len(header)} columns"
            )
        try:
            vals = [float(c) for c in row]
        except ValueError:
            raise PackageError(label, where, f"holds a value that is not a number: {row}") from None
        if not all(math.isfinite(v) for v in vals):
            raise PackageError(label, where, f"holds a non-finite value: {row}")
        data.append(vals)
    if not data:
        raise PackageError(label, "", "has a header but no data rows")
    arr = np.array(data)
    t = arr[:, header.index("t")]
    bad = np.flatnonzero(~(np.diff(t) > 0))
    if bad.size:
        i = int(bad[0])
        raise PackageError(
            label,
            f"line {rows[i + 2][0]}",
            f"t = {t[i + 1]:g} after t = {t[i]:g}: the times must increase strictly (sort the "
            "rows)",
        )
    values = np.column_stack([arr[:, header.index(s)] for s in states])
    return t, values


def _scenario(ctx: _Ctx, doc: dict[str, Any], model: ModelSpec) -> ScenarioSpec:
    s = _sub(ctx, doc, "scenario")
    xs, us = model.states, model.inputs
    dt = _number(ctx, "[scenario] control_period", s["control_period"], positive=True)
    duration = _number(ctx, "[scenario] duration", s["duration"], positive=True)
    if duration < dt:
        raise ctx.err(
            "[scenario] duration",
            f"must be at least the control period ({dt:g} s), got {duration:g}",
        )
    n_int = _integer(ctx, "[scenario] baseline_intervals", s.get("baseline_intervals", 10))
    ref = s.get("reference", [0.0] * len(xs))
    ref_file = None
    if isinstance(ref, str):
        ref_file = _file(ctx, "[scenario] reference", ref)
        times, values = _reference_csv(ctx, ref_file, xs)
    else:
        times = np.zeros(1)
        values = _vector(ctx, "[scenario] reference", ref, xs)[None, :]
    u_ref = _vector(ctx, "[scenario] reference_input", s.get("reference_input", 0.0), us)
    x0s = s["initial_states"]
    if isinstance(x0s, list) and x0s and all(_is_number(v) for v in x0s):
        x0s = [x0s]  # one initial state written flat
    if not isinstance(x0s, list) or not x0s:
        raise ctx.err(
            "[scenario] initial_states",
            f"must be a non-empty list of states (lists of {len(xs)} numbers or tables by "
            f"name), but got {_words(x0s)}",
        )
    initial = tuple(
        _vector(ctx, f"[scenario] initial_states[{i}]", x0, xs) for i, x0 in enumerate(x0s)
    )
    return ScenarioSpec(
        control_period=dt,
        duration=duration,
        baseline_intervals=n_int,
        reference_file=ref_file,
        reference_times=times,
        reference_values=values,
        reference_input=u_ref,
        initial_states=initial,
    )


def _search(ctx: _Ctx, doc: dict[str, Any]) -> dict[str, list[float]] | None:
    if "search" not in doc:
        return None
    s = _sub(ctx, doc, "search")
    out = {}
    for key, value in s.items():
        fld = f"[search] {key}"
        if not isinstance(value, list) or len(value) != 2:
            raise ctx.err(fld, f"must be [min, max] (seconds), but got {_words(value)}")
        lo, hi = (_number(ctx, f"{fld}[{i}]", v, positive=True) for i, v in enumerate(value))
        if not lo < hi:
            raise ctx.err(fld, f"must be [min, max] with min < max, but got {value}")
        out[key] = [lo, hi]
    return out


def parse_package(root: str | os.PathLike[str], *, default_name: str | None = None) -> PackageSpec:
    """Read and statically check ``root/ocptune.toml`` (see the module docstring).

    Raises
    ------
    PackageError
        The first invalid field, named with its file.
    """
    root = pathlib.Path(root)
    label = f"{root.name}/{TOML_NAME}" if root.name else TOML_NAME
    ctx = _Ctx(root, label)
    toml_path = root / TOML_NAME
    if not toml_path.is_file():
        raise PackageError(label, "", "missing: a problem package is a directory with this file")
    try:
        with open(toml_path, "rb") as f:
            doc = tomllib.load(f)
    except tomllib.TOMLDecodeError as e:
        raise ctx.err("", f"not valid TOML: {e}") from None
    except RecursionError:  # tomllib parses nested arrays recursively: 5,000 `[` (item 8)
        raise ctx.err("", "nests its arrays or tables too deep to read") from None
    except (OSError, UnicodeDecodeError) as e:
        raise ctx.err("", f"cannot read it: {e}") from None
    _table(ctx, doc, "")
    if "schema" in doc and doc["schema"] != SCHEMA_VERSION:
        raise ctx.err(
            "schema", f"this ocptune reads schema {SCHEMA_VERSION}, but got {doc['schema']!r}"
        )
    name = doc.get("name", default_name or root.name)
    if not isinstance(name, str) or not name.strip():
        raise ctx.err("name", f"must be a non-empty string, but got {_words(name)}")
    description = doc.get("description", f"problem package {name}")
    if not isinstance(description, str):
        raise ctx.err("description", f"must be a string, but got {_words(description)}")
    model = _model(ctx, doc)
    ocp = _ocp(ctx, doc, model)
    plant = _plant(ctx, doc, model)
    scenario = _scenario(ctx, doc, model)
    for i, x0 in enumerate(scenario.initial_states):
        out = np.flatnonzero((x0 < ocp.x_min) | (x0 > ocp.x_max))
        if out.size:
            raise ctx.err(
                f"[scenario] initial_states[{i}]",
                f"{model.states[out[0]]} = {x0[out[0]]:g} lies outside [ocp] x_min/x_max",
            )
    return PackageSpec(
        root=root,
        toml_path=toml_path,
        label=label,
        name=name,
        description=description,
        model=model,
        ocp=ocp,
        plant=plant,
        scenario=scenario,
        search=_search(ctx, doc),
    )
