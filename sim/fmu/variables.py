"""The one table of the servicer FMU's variables, and what is generated from it.

:data:`VARIABLES` is the single source of truth for names, value references, causality,
variability, start values, units and the ModelStructure dependencies of the servicer FMU.
Both the C header ``servicer_vr.h`` (value-reference ``#define``\\ s, start values, name and
settability tables, compiled into ``servicer.c``) and ``modelDescription.xml`` are generated
from it by :func:`header_text` and :func:`model_description_xml`, so the value references
in the binary and in the XML cannot drift apart.

Layout (value references, all in one namespace, Reals first)

* continuous states, in ME state-vector order: ``p_x..p_z`` [m], ``q_w..q_z`` [1],
  ``v_x..v_z`` [m/s], ``w_x..w_z`` [rad/s] (outputs: the measured state, same order as the
  ``mpc`` spacecraft model), then the actuator-lag states ``f_lag_x..z`` [N] and
  ``tau_lag_x..z`` [N m] (locals);
* outputs ``f_act_x..z`` [N], ``tau_act_x..z`` [N m]: the applied (saturated, lagged) input;
* ``der(...)`` of every state;
* inputs ``f_cmd_x..z`` [N] (LVLH frame), ``tau_cmd_x..z`` [N m] (body frame);
* parameters (see :data:`PARAMETER_DOCS` for the physics of each);
* Boolean switches ``orbital`` and ``lag``.
"""

from __future__ import annotations

import dataclasses
import hashlib
import re
import uuid
import xml.etree.ElementTree as ET
from typing import Literal

from ocptune.sim.errors import InvalidPlantError

__all__ = [
    "FMI_VERSION",
    "HEADER_NAME",
    "MODEL_IDENTIFIER",
    "SOURCE_FILES",
    "UNITS",
    "VARIABLES",
    "Variable",
    "generation_guid",
    "header_text",
    "model_description_xml",
    "variable",
]

MODEL_IDENTIFIER = "servicer"
"""``modelIdentifier`` of both interfaces: the shared library is ``servicer.so``."""
FMI_VERSION = "2.0"
SOURCE_FILES = ("servicer.c",)
"""C files compiled into the binary (listed in ``<SourceFiles>``)."""
HEADER_NAME = "servicer_vr.h"

Causality = Literal["parameter", "input", "output", "local"]
Variability = Literal["fixed", "tunable", "continuous"]
Initial = Literal["exact", "calculated"]


@dataclasses.dataclass(frozen=True, kw_only=True)
class Variable:
    """One ``ScalarVariable`` of the FMU.

    Parameters
    ----------
    name : str
        FMI name (flat naming convention), e.g. ``"p_x"``, ``"der(p_x)"``, ``"mass"``.
    value_reference : int
        FMI value reference; Reals are ``0 .. n_real - 1`` and index the C value array.
    type : {"Real", "Boolean"}
    causality, variability, initial : str
        FMI 2.0 attributes; ``initial=None`` leaves the FMI default.
    start : float or bool or None
        Start value (required for inputs and ``initial="exact"``).
    description : str
    unit : str or None
        A key of :data:`UNITS`.
    state : bool
        A continuous state of the ME interface.
    derivative_of : str or None
        For ``der(x)``: the name of the state ``x``.
    depends_on : tuple of str or None
        For outputs and derivatives: the inputs and states this unknown may depend on (for
        any setting of the switches), written into ``<ModelStructure>``.
    initial_value_of : str or None
        For the initial-state parameters ``p0_x`` ...: the state whose value they set.
    lower : float or None
        Lower bound checked by the FMU when the value is set (``fmi2Error`` otherwise).
    lower_open : bool
        ``value > lower`` instead of ``value >= lower``.
    """

    name: str
    value_reference: int
    type: Literal["Real", "Boolean"]
    causality: Causality
    variability: Variability
    initial: Initial | None
    start: float | bool | None
    description: str
    unit: str | None = None
    state: bool = False
    derivative_of: str | None = None
    depends_on: tuple[str, ...] | None = None
    initial_value_of: str | None = None
    lower: float | None = None
    lower_open: bool = False

    @property
    def macro(self) -> str:
        """C macro of the value reference, e.g. ``VR_DER_P_X`` for ``der(p_x)``."""
        return "VR_" + _c_ident(self.name)

    @property
    def settable(self) -> int:
        """0: never (calculated), 1: before ``fmi2ExitInitializationMode``, 2: any time."""
        if self.causality == "input":
            return 2
        if self.causality == "parameter" or self.initial == "exact":
            return 1
        return 0


def _c_ident(name: str) -> str:
    match = re.fullmatch(r"der\((\w+)\)", name)
    return ("DER_" + match.group(1) if match else name).upper()


UNITS: dict[str, dict[str, int]] = {
    "m": {"m": 1},
    "m/s": {"m": 1, "s": -1},
    "m/s2": {"m": 1, "s": -2},
    "1/s": {"s": -1},
    "rad/s": {"rad": 1, "s": -1},
    "rad/s2": {"rad": 1, "s": -2},
    "N": {"kg": 1, "m": 1, "s": -2},
    "N/s": {"kg": 1, "m": 1, "s": -3},
    "N.m": {"kg": 1, "m": 2, "s": -2},
    "N.m/s": {"kg": 1, "m": 2, "s": -3},
    "kg": {"kg": 1},
    "kg.m2": {"kg": 1, "m": 2},
    "s": {"s": 1},
}
"""FMI unit definitions (SI base-unit exponents) of every unit used in the table."""

_XYZ = ("x", "y", "z")
_WXYZ = ("w", "x", "y", "z")

# (block, components, unit, unit of the derivative, description, causality)
_STATE_BLOCKS = (
    ("p", _XYZ, "m", "m/s", "position of the centre of mass in the LVLH frame", "output"),
    ("q", _WXYZ, None, "1/s", "unit quaternion (scalar first), body to LVLH", "output"),
    ("v", _XYZ, "m/s", "m/s2", "velocity relative to the LVLH frame", "output"),
    ("w", _XYZ, "rad/s", "rad/s2", "angular velocity, body frame", "output"),
    ("f_lag", _XYZ, "N", "N/s", "actuator-lag state of the force, LVLH frame", "local"),
    ("tau_lag", _XYZ, "N.m", "N.m/s", "actuator-lag state of the torque, body frame", "local"),
)

PARAMETER_DOCS: tuple[tuple[str, float, str | None, float | None, bool, str], ...] = (
    # name, default, unit, lower bound, open bound, description
    ("mass", 150.0, "kg", 0.0, True, "nominal servicer mass (as in the prediction model)"),
    (
        "mass_mismatch",
        0.03,
        None,
        -1.0,
        True,
        "relative mass error: true mass = mass*(1 + mass_mismatch); default +3 percent",
    ),
    ("J_xx", 20.0, "kg.m2", 0.0, True, "nominal principal moment of inertia about body x"),
    ("J_yy", 25.0, "kg.m2", 0.0, True, "nominal principal moment of inertia about body y"),
    ("J_zz", 30.0, "kg.m2", 0.0, True, "nominal principal moment of inertia about body z"),
    (
        "inertia_mismatch",
        -0.04,
        None,
        -1.0,
        True,
        "relative inertia error: true J = J*(1 + inertia_mismatch); default -4 percent",
    ),
    (
        "n",
        0.0011,
        "rad/s",
        0.0,
        False,
        "mean motion of the target orbit (Clohessy-Wiltshire); 0.0011 rad/s is a 95 min LEO",
    ),
    (
        "T_lag",
        0.05,
        "s",
        0.0,
        False,
        "time constant of the first-order actuator lag; 0 means no lag",
    ),
    ("f_max", 10.0, "N", 0.0, True, "force saturation per LVLH axis, |f_act_i| <= f_max"),
    ("tau_max", 1.0, "N.m", 0.0, True, "torque saturation per body axis, |tau_act_i| <= tau_max"),
    (
        "cs_step",
        0.001,
        "s",
        0.0,
        True,
        "Co-Simulation: largest internal RK4 step; fmi2DoStep(h) takes ceil(h/cs_step) equal steps",
    ),
)
"""The physical and numerical parameters: (name, default, unit, lower, lower open, doc)."""

SWITCH_DOCS: tuple[tuple[str, bool, str], ...] = (
    ("orbital", True, "Clohessy-Wiltshire terms of the relative orbital motion on"),
    ("lag", True, "first-order actuator lag on (T_lag > 0); off: applied = sat(command)"),
)
"""The Boolean parameters: (name, default, description)."""


def _build_table() -> tuple[Variable, ...]:
    rows: list[Variable] = []

    def add(**kwargs: object) -> None:
        rows.append(Variable(value_reference=len(rows), **kwargs))  # type: ignore[arg-type]

    states: list[tuple[str, str | None, str, str]] = []
    for block, comps, unit, dunit, doc, causality in _STATE_BLOCKS:
        for c in comps:
            name = f"{block}_{c}"
            states.append((name, unit, dunit, doc))
            if causality == "output":
                add(
                    name=name,
                    type="Real",
                    causality="output",
                    variability="continuous",
                    initial="calculated",
                    start=None,
                    description=f"{doc} ({c}); initial value from parameter {block}0_{c}",
                    unit=unit,
                    state=True,
                    depends_on=(name,),
                )
            else:
                add(
                    name=name,
                    type="Real",
                    causality="local",
                    variability="continuous",
                    initial="exact",
                    start=0.0,
                    description=f"{doc} ({c}); actuators start at rest",
                    unit=unit,
                    state=True,
                )
    for block, sat, unit, frame in (("f", "f_max", "N", "LVLH"), ("tau", "tau_max", "N.m", "body")):
        for c in _XYZ:
            add(
                name=f"{block}_act_{c}",
                type="Real",
                causality="output",
                variability="continuous",
                initial="calculated",
                start=None,
                description=f"applied {'force' if block == 'f' else 'torque'} ({c}, {frame} "
                f"frame) after saturation to {sat} and actuator lag",
                unit=unit,
                depends_on=(f"{block}_lag_{c}", f"{block}_cmd_{c}"),
            )
    quat_and_rate = tuple(f"q_{c}" for c in _WXYZ) + tuple(f"w_{c}" for c in _XYZ)
    deps = {
        **{f"p_{c}": (f"v_{c}",) for c in _XYZ},
        **{f"q_{c}": quat_and_rate for c in _WXYZ},
        "v_x": ("p_x", "v_y", "f_lag_x", "f_cmd_x"),
        "v_y": ("v_x", "f_lag_y", "f_cmd_y"),
        "v_z": ("p_z", "f_lag_z", "f_cmd_z"),
        **{f"w_{c}": ("w_x", "w_y", "w_z", f"tau_lag_{c}", f"tau_cmd_{c}") for c in _XYZ},
        **{f"f_lag_{c}": (f"f_lag_{c}", f"f_cmd_{c}") for c in _XYZ},
        **{f"tau_lag_{c}": (f"tau_lag_{c}", f"tau_cmd_{c}") for c in _XYZ},
    }
    for name, _unit, dunit, _doc in states:
        add(
            name=f"der({name})",
            type="Real",
            causality="local",
            variability="continuous",
            initial="calculated",
            start=None,
            description=f"time derivative of {name}",
            unit=dunit,
            derivative_of=name,
            depends_on=deps[name],
        )
    for block, unit, doc in (
        ("f", "N", "commanded force, LVLH frame"),
        ("tau", "N.m", "commanded torque, body frame"),
    ):
        for c in _XYZ:
            add(
                name=f"{block}_cmd_{c}",
                type="Real",
                causality="input",
                variability="continuous",
                initial=None,
                start=0.0,
                description=f"{doc} ({c})",
                unit=unit,
            )
    for name, default, unit, lower, lower_open, doc in PARAMETER_DOCS:
        add(
            name=name,
            type="Real",
            causality="parameter",
            variability="fixed",
            initial="exact",
            start=default,
            description=doc,
            unit=unit,
            lower=lower,
            lower_open=lower_open,
        )
    for block, comps, unit, _dunit, doc, causality in _STATE_BLOCKS:
        if causality != "output":
            continue
        for c in comps:
            add(
                name=f"{block}0_{c}",
                type="Real",
                causality="parameter",
                variability="fixed",
                initial="exact",
                start=1.0 if (block, c) == ("q", "w") else 0.0,
                description=f"initial {doc} ({c})"
                + ("; normalised at initialisation" if block == "q" else ""),
                unit=unit,
                initial_value_of=f"{block}_{c}",
            )
    for name, default, doc in SWITCH_DOCS:
        add(
            name=name,
            type="Boolean",
            causality="parameter",
            variability="fixed",
            initial="exact",
            start=default,
            description=doc,
        )
    return tuple(rows)


VARIABLES: tuple[Variable, ...] = _build_table()
"""Every variable of the FMU, in ``ModelVariables`` order (index = position + 1)."""

_BY_NAME = {v.name: v for v in VARIABLES}


def variable(name: str) -> Variable:
    """The row of ``name``; :class:`~ocptune.sim.errors.InvalidPlantError` naming the valid
    names otherwise."""
    try:
        return _BY_NAME[name]
    except KeyError:
        raise InvalidPlantError(f"no FMU variable {name!r}; valid: {sorted(_BY_NAME)}") from None


def _check_table(rows: tuple[Variable, ...]) -> None:
    # Invariants the C code relies on; a violation is a programming error in this file.
    reals = [v for v in rows if v.type == "Real"]
    if [v.value_reference for v in reals] != list(range(len(reals))):
        raise RuntimeError("Real value references must be 0 .. n_real - 1 in table order")
    if rows[len(reals) :] != tuple(v for v in rows if v.type == "Boolean"):
        raise RuntimeError("Boolean variables must follow the Reals")
    if len({v.name for v in rows}) != len(rows):
        raise RuntimeError("variable names must be unique")
    states = [v.name for v in rows if v.state]
    ders = [v.derivative_of for v in rows if v.derivative_of is not None]
    if states != ders:
        raise RuntimeError("derivatives must be listed in state order")
    for v in rows:
        for dep in v.depends_on or ():
            d = _BY_NAME.get(dep)
            if d is None or not (d.state or d.causality == "input"):
                raise RuntimeError(f"{v.name} depends on {dep!r}, not a state or input")


_check_table(VARIABLES)


def _c_double(x: float) -> str:
    text = repr(float(x))
    return text if any(ch in text for ch in ".en") else text + ".0"


def _c_string(text: str) -> str:
    return '"' + text.replace("\\", "\\\\").replace('"', '\\"') + '"'


def _header_body() -> str:
    reals = [v for v in VARIABLES if v.type == "Real"]
    bools = [v for v in VARIABLES if v.type == "Boolean"]
    states = [v for v in VARIABLES if v.state]
    ders = [v for v in VARIABLES if v.derivative_of is not None]
    inputs = [v for v in VARIABLES if v.causality == "input"]
    applied = [v for v in VARIABLES if v.name.startswith(("f_act_", "tau_act_"))]
    init_param = {v.initial_value_of: v for v in VARIABLES if v.initial_value_of}

    def vr_list(vs: list[Variable]) -> str:
        return ", ".join(v.macro for v in vs)

    lines = [
        "/* Generated by sim/fmu/variables.py from the variable table -- do not edit. */",
        "#ifndef SERVICER_VR_H",
        "#define SERVICER_VR_H",
        "",
        '#include "fmi2TypesPlatform.h"',
        "",
        f"#define SERVICER_N_REAL {len(reals)}",
        f"#define SERVICER_N_BOOLEAN {len(bools)}",
        f"#define SERVICER_BOOLEAN_VR0 {bools[0].value_reference}",
        f"#define SERVICER_N_STATES {len(states)}",
        f"#define SERVICER_N_INPUTS {len(inputs)}",
        "",
        "/* value references */",
    ]
    for v in VARIABLES:
        unit = f" [{v.unit}]" if v.unit else ""
        lines.append(f"#define {v.macro} {v.value_reference} /* {v.name}{unit} */")
    lines += ["", "/* indices into the continuous-state vector */"]
    for i, v in enumerate(states):
        lines.append(f"#define SX_{_c_ident(v.name)} {i}")
    lines += [
        "",
        "static const fmi2ValueReference SERVICER_STATE_VR[SERVICER_N_STATES] = {"
        + vr_list(states)
        + "};",
        "static const fmi2ValueReference SERVICER_DERIVATIVE_VR[SERVICER_N_STATES] = {"
        + vr_list(ders)
        + "};",
        "/* (f_cmd, tau_cmd) and the applied (f_act, tau_act), same order */",
        "static const fmi2ValueReference SERVICER_INPUT_VR[SERVICER_N_INPUTS] = {"
        + vr_list(inputs)
        + "};",
        "static const fmi2ValueReference SERVICER_APPLIED_VR[SERVICER_N_INPUTS] = {"
        + vr_list(applied)
        + "};",
        "/* parameter giving each state its initial value, -1: the state's own start value */",
        "static const int SERVICER_STATE_INITIAL_VR[SERVICER_N_STATES] = {"
        + ", ".join(init_param[v.name].macro if v.name in init_param else "-1" for v in states)
        + "};",
        "",
        "static const fmi2Real SERVICER_REAL_START[SERVICER_N_REAL] = {",
    ]
    lines += [
        f"    {_c_double(v.start if v.start is not None else 0.0)}, /* {v.name} */" for v in reals
    ]
    lines += [
        "};",
        "static const fmi2Boolean SERVICER_BOOLEAN_START[SERVICER_N_BOOLEAN] = {"
        + ", ".join("fmi2True" if v.start else "fmi2False" for v in bools)
        + "};",
        "",
        "/* 0: calculated, never settable; 1: settable before fmi2ExitInitializationMode;"
        " 2: input, settable any time */",
        "static const unsigned char SERVICER_REAL_SETTABLE[SERVICER_N_REAL] = {"
        + ", ".join(str(v.settable) for v in reals)
        + "};",
        "static const unsigned char SERVICER_BOOLEAN_SETTABLE[SERVICER_N_BOOLEAN] = {"
        + ", ".join(str(v.settable) for v in bools)
        + "};",
        "/* lower bounds: kind 0 none, 1 value >= lower, 2 value > lower */",
        "static const unsigned char SERVICER_REAL_LOWER_KIND[SERVICER_N_REAL] = {"
        + ", ".join("0" if v.lower is None else ("2" if v.lower_open else "1") for v in reals)
        + "};",
        "static const fmi2Real SERVICER_REAL_LOWER[SERVICER_N_REAL] = {"
        + ", ".join(_c_double(v.lower if v.lower is not None else 0.0) for v in reals)
        + "};",
        "static const char *const SERVICER_REAL_NAME[SERVICER_N_REAL] = {"
        + ", ".join(_c_string(v.name) for v in reals)
        + "};",
        "static const char *const SERVICER_REAL_UNIT[SERVICER_N_REAL] = {"
        + ", ".join(_c_string(v.unit or "1") for v in reals)
        + "};",
        "static const char *const SERVICER_BOOLEAN_NAME[SERVICER_N_BOOLEAN] = {"
        + ", ".join(_c_string(v.name) for v in bools)
        + "};",
        "",
    ]
    return "\n".join(lines) + "\n"


def generation_guid(c_source: str) -> str:
    """GUID of the FMU: a name-based UUID of the SHA-256 of the C source and the header body."""
    digest = hashlib.sha256((c_source + "\0" + _header_body()).encode()).hexdigest()
    return "{" + str(uuid.uuid5(uuid.NAMESPACE_URL, f"urn:ocptune:servicer:{digest}")) + "}"


def header_text(guid: str) -> str:
    """The C header ``servicer_vr.h`` (value references, start values, tables, GUID)."""
    return (
        _header_body() + f"#define SERVICER_GUID {_c_string(guid)}\n\n#endif /* SERVICER_VR_H */\n"
    )


def _fmt(value: float | bool) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    return repr(float(value))


def model_description_xml(guid: str) -> str:
    """``modelDescription.xml`` for both interfaces, generated from :data:`VARIABLES`."""
    index = {v.name: i + 1 for i, v in enumerate(VARIABLES)}
    n_states = sum(v.state for v in VARIABLES)
    root = ET.Element(
        "fmiModelDescription",
        {
            "fmiVersion": FMI_VERSION,
            "modelName": "servicer",
            "guid": guid,
            "description": (
                "Free-flying servicer relative to a target: Clohessy-Wiltshire translation in "
                "the target's LVLH frame, rigid-body attitude, saturated first-order actuator "
                "lag, mass/inertia mismatch against the prediction model."
            ),
            "generationTool": "ocptune sim.fmu",
            "variableNamingConvention": "flat",
            "numberOfEventIndicators": "0",
        },
    )
    common = {
        "modelIdentifier": MODEL_IDENTIFIER,
        "canNotUseMemoryManagementFunctions": "true",
        "canGetAndSetFMUstate": "true",
        "canSerializeFMUstate": "true",
        "providesDirectionalDerivative": "false",
        "canBeInstantiatedOnlyOncePerProcess": "false",
    }
    me = ET.SubElement(
        root, "ModelExchange", {**common, "completedIntegratorStepNotNeeded": "true"}
    )
    cs = ET.SubElement(
        root,
        "CoSimulation",
        {
            **common,
            "canHandleVariableCommunicationStepSize": "true",
            "canInterpolateInputs": "false",
            "maxOutputDerivativeOrder": "0",
            "canRunAsynchronuously": "false",
        },
    )
    for interface in (me, cs):
        files = ET.SubElement(interface, "SourceFiles")
        for name in SOURCE_FILES:
            ET.SubElement(files, "File", {"name": name})

    used = {v.unit for v in VARIABLES if v.unit}
    units = ET.SubElement(root, "UnitDefinitions")
    for name, exponents in UNITS.items():
        if name in used:
            unit = ET.SubElement(units, "Unit", {"name": name})
            ET.SubElement(unit, "BaseUnit", {k: str(e) for k, e in exponents.items()})

    cats = ET.SubElement(root, "LogCategories")
    for name, doc in (
        ("logStatusError", "errors (always reported)"),
        ("logStatusWarning", "warnings (always reported)"),
        ("logCalls", "FMI calls (debug logging)"),
    ):
        ET.SubElement(cats, "Category", {"name": name, "description": doc})

    mv = ET.SubElement(root, "ModelVariables")
    for v in VARIABLES:
        attrs = {
            "name": v.name,
            "valueReference": str(v.value_reference),
            "description": v.description,
            "causality": v.causality,
            "variability": v.variability,
        }
        if v.initial is not None:
            attrs["initial"] = v.initial
        sv = ET.SubElement(mv, "ScalarVariable", attrs)
        typed: dict[str, str] = {}
        if v.unit:
            typed["unit"] = v.unit
        if v.lower is not None and not v.lower_open:
            typed["min"] = _fmt(v.lower)
        if v.start is not None:
            typed["start"] = _fmt(v.start)
        if v.derivative_of is not None:
            typed["derivative"] = str(index[v.derivative_of])
        ET.SubElement(sv, v.type, typed)

    def unknown(parent: ET.Element, v: Variable, with_deps: bool) -> None:
        attrs = {"index": str(index[v.name])}
        if with_deps and v.depends_on is not None:
            attrs["dependencies"] = " ".join(str(i) for i in sorted(index[d] for d in v.depends_on))
        ET.SubElement(parent, "Unknown", attrs)

    ms = ET.SubElement(root, "ModelStructure")
    outputs = ET.SubElement(ms, "Outputs")
    for v in VARIABLES:
        if v.causality == "output":
            unknown(outputs, v, True)
    derivatives = ET.SubElement(ms, "Derivatives")
    ders = [v for v in VARIABLES if v.derivative_of is not None]
    if len(ders) != n_states:
        raise RuntimeError("every state needs a derivative")
    for v in ders:
        unknown(derivatives, v, True)
    # Initial unknowns: outputs and states/derivatives with initial="calculated"; their
    # dependencies are left out, i.e. they may depend on every parameter and input.
    initial = ET.SubElement(ms, "InitialUnknowns")
    state_names = {v.name for v in VARIABLES if v.state}
    for v in VARIABLES:
        is_calc_output = v.causality == "output" and v.initial == "calculated"
        is_calc_state = (v.name in state_names or v.derivative_of) and v.initial == "calculated"
        if is_calc_output or is_calc_state:
            unknown(initial, v, False)

    ET.indent(root, space="  ")
    return '<?xml version="1.0" encoding="UTF-8"?>\n' + ET.tostring(root, encoding="unicode") + "\n"
