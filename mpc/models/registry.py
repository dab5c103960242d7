"""Registered model set-ups: a prediction model with its default OCP, state and reference.

``MODELS`` is the first entry point for users' own problems: register a function that
returns a :class:`ModelSetup` and every layer above (CLI, simulation, tuner) can use it by
name. Nothing above ``mpc`` special-cases the entries registered here. Installed packages
add theirs in every process through the ``ocptune.models`` entry-point group
(``name = "module:factory"``, loaded when first looked up; see :mod:`mpc._entry_points`).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import casadi as ca
import numpy as np

from ocptune.mpc._entry_points import Registry
from ocptune.mpc.errors import InvalidDiscretizationError, InvalidModelError, UnknownModelError
from ocptune.mpc.models._model import Model
from ocptune.mpc.models.pendulum import pendulum1, pendulum3, upright_equilibrium
from ocptune.mpc.models.spacecraft import spacecraft
from ocptune.mpc.problem import Discretization, OcpProblem, PathConstraint
from ocptune.mpc.terminal import lqr_terminal_ingredients
from ocptune.mpc.transcription import get_method

__all__ = [
    "MODELS",
    "ModelSetup",
    "get_model",
    "register_model",
    "spacecraft_error",
    "spacecraft_ocp",
]


@dataclass(frozen=True, kw_only=True)
class ModelSetup:
    """A model with the OCP and grid an MPC for it uses by default.

    Attributes
    ----------
    model : Model
        The prediction model.
    problem : OcpProblem
        Default weights, limits and terminal ingredients.
    x0 : ndarray, shape (nx,)
        Default initial state (inside the terminal region where one exists).
    reference : ndarray, shape (nx,)
        Default constant reference.
    control_period : float
        MPC sampling period Δt [s].
    n_intervals : int
        Intervals of the baseline grid (uniform, each Δt long).
    """

    name: str
    model: Model
    problem: OcpProblem
    x0: np.ndarray
    reference: np.ndarray
    control_period: float
    n_intervals: int
    notes: str = ""

    @property
    def horizon(self) -> float:
        return self.control_period * self.n_intervals

    def discretization(
        self,
        method: str,
        *,
        n_nodes: int | None = None,
        n_intervals: int | None = None,
        borders: Any = None,
    ) -> Discretization:
        """The default grid for ``method`` (uniform, Δt per step), or the given one.

        Shooting and Newton-Cotes methods default to the baseline's ``n_intervals`` steps;
        local collocation methods to 2 intervals (seed table 3.1); global methods to one.
        """
        info = get_method(method)
        if borders is not None and n_intervals is not None:
            raise InvalidDiscretizationError(
                "Give either `borders` or `n_intervals`, not both: borders already fix the "
                f"interval count ({len(tuple(borders)) - 1})."
            )
        if borders is not None:
            return Discretization(
                method=method,
                borders=tuple(borders),
                control_period=self.control_period,
                n_nodes=n_nodes,
            )
        if n_intervals is None:
            if "n_nodes" not in info.parameters:
                n_intervals = self.n_intervals
            elif info.is_global:
                n_intervals = 1
            else:
                n_intervals = 2
        return Discretization.uniform(
            method,
            horizon=self.horizon,
            n_intervals=n_intervals,
            control_period=self.control_period,
            n_nodes=n_nodes,
        )


def _pendulum_setup(
    name: str, model: Model, n_joints: int, Q: Any, R: Any, u_max: float, notes: str
) -> ModelSetup:
    x_eq, u_eq = upright_equilibrium(n_joints)
    term = lqr_terminal_ingredients(model, x_eq, u_eq, Q, R, u_max=u_max)
    problem = OcpProblem(
        dynamics=model.dynamics,
        Q=Q,
        R=R,
        P=term.P,
        terminal_alpha=term.alpha,
        u_min=-u_max,
        u_max=u_max,
    )
    # default start: 80 % of the terminal region's extent along the first angle
    direction = np.zeros(model.nx)
    direction[0] = 1.0
    scale = np.sqrt(0.8 * term.alpha / (direction @ term.P @ direction))
    return ModelSetup(
        name=name,
        model=model,
        problem=problem,
        x0=x_eq + scale * direction,
        reference=np.asarray(x_eq, dtype=float),
        control_period=0.011,
        n_intervals=9,
        notes=notes,
    )


def _pendulum1() -> ModelSetup:
    return _pendulum_setup(
        "pendulum1",
        pendulum1(),
        1,
        np.diag([10.0, 1.0]),
        np.array([[30.0 / 2500.0]]),
        1.0,
        "seed table 3.4 (config 0110: N = 10 nodes, Δt = 0.011 s, |u| <= 1 Nm)",
    )


def _pendulum3() -> ModelSetup:
    # Angles weighted 10, rates 1: the seed's stated intent ("greater emphasis on angular
    # positions"); its indices Q11 = Q33 = Q55 refer to an interleaved state order.
    return _pendulum_setup(
        "pendulum3",
        pendulum3(),
        3,
        np.diag([10.0, 10.0, 10.0, 1.0, 1.0, 1.0]),
        np.eye(3) / 2500.0,
        30.0,
        "seed table 3.2 (config 0110: N = 10 nodes, Δt = 0.011 s, |u_i| <= 30 Nm)",
    )


def spacecraft_error() -> ca.Function:
    """Tracking error of the servicer, ``(x, x_ref) -> e (12,)``.

    ``e = (p − p_ref, 2 vec(q_ref* ⊗ q), v − v_ref, ω − ω_ref)``: the attitude part is the
    small-angle rotation vector, so the quadratic cost is well defined on the unit sphere
    (a plain ``q − q_ref`` would weight the redundant norm direction). Callers keep the
    reference quaternion in the hemisphere of the measured one.
    """
    x = ca.SX.sym("x", 13)
    r = ca.SX.sym("x_ref", 13)
    q, qr = x[3:7], r[3:7]
    # vector part of conj(qr) ⊗ q
    w1, v1 = qr[0], -qr[1:4]
    w2, v2 = q[0], q[1:4]
    vec = w1 * v2 + w2 * v1 + ca.cross(v1, v2)
    e = ca.vertcat(x[0:3] - r[0:3], 2 * vec, x[7:10] - r[7:10], x[10:13] - r[10:13])
    return ca.Function("spacecraft_error", [x, r], [e], ["x", "x_ref"], ["e"])


SPACECRAFT_Q = np.diag([100.0] * 3 + [100.0] * 3 + [10.0] * 3 + [10.0] * 3)
SPACECRAFT_R = np.diag([0.01] * 3 + [0.1] * 3)


def spacecraft_ocp(
    model: Model | None = None,
    *,
    f_max: float = 10.0,
    tau_max: float = 1.0,
    Q: Any = None,
    R: Any = None,
    terminal_penalty: float | None = 1e3,
    path_constraints: tuple[PathConstraint, ...] = (),
    n_stage_params: int = 0,
) -> OcpProblem:
    """The servicer's tracking OCP (seed 4.1.2): quadratic cost on the 12-dim error.

    Terminal ingredients by the LQR construction on the linearised error dynamics
    ``ė_p = e_v, ė_θ = ω, ė_v = f/m, ω̇ = J⁻¹τ`` (the 12-dimensional error is a minimal
    coordinate set, so the Riccati equation is well posed where the 13-state model with a
    unit quaternion is not): ``P`` from the CARE, ``α`` the largest level set on which the
    LQR law respects the force/torque box. The region is softened by an exact penalty by
    default: within a 1 s horizon the servicer moves centimetres, so a hard region around a
    reference metres away is infeasible.
    """
    model = spacecraft() if model is None else model
    Q = SPACECRAFT_Q if Q is None else np.asarray(Q, dtype=float)
    R = SPACECRAFT_R if R is None else np.asarray(R, dtype=float)
    mass = float(model.parameters["mass"])
    inertia = np.array(
        [
            [
                model.parameters[f"J{a}{b}" if f"J{a}{b}" in model.parameters else f"J{b}{a}"]
                for b in "xyz"
            ]
            for a in "xyz"
        ],
        dtype=float,
    )
    e = ca.SX.sym("e", 12)
    u = ca.SX.sym("u", 6)
    # e = (e_p, e_θ, e_v, e_ω): ė_p = e_v, ė_θ = e_ω, ė_v = f/m, ė_ω = J⁻¹τ
    de = ca.vertcat(e[6:9], e[9:12], u[0:3] / mass, ca.solve(ca.DM(inertia), u[3:6]))
    lin = Model(
        name="spacecraft_error_linear",
        dynamics=ca.Function("f", [e, u], [de], ["x", "u"], ["xdot"]),
        state_names=tuple(f"e{i}" for i in range(12)),
        input_names=model.input_names,
    )
    u_max = np.array([f_max] * 3 + [tau_max] * 3)
    term = lqr_terminal_ingredients(lin, np.zeros(12), np.zeros(6), Q, R, u_max=u_max)
    return OcpProblem(
        dynamics=model.dynamics,
        Q=Q,
        R=R,
        P=term.P,
        terminal_alpha=term.alpha,
        terminal_penalty=terminal_penalty,
        u_min=-u_max,
        u_max=u_max,
        error=spacecraft_error(),
        path_constraints=path_constraints,
        n_stage_params=n_stage_params,
    )


def _spacecraft() -> ModelSetup:
    model = spacecraft()
    problem = spacecraft_ocp(model)
    angle = np.deg2rad(5.0)
    x0 = np.zeros(13)
    x0[0:3] = [0.05, -0.03, 0.02]
    x0[3:7] = [np.cos(angle / 2), 0.0, 0.0, np.sin(angle / 2)]
    ref = np.zeros(13)
    ref[3] = 1.0
    return ModelSetup(
        name="spacecraft",
        model=model,
        problem=problem,
        x0=x0,
        reference=ref,
        control_period=0.1,
        n_intervals=10,
        notes="seed 4.1.2 baseline: MS, N = 10, T = 1 s; soft terminal region (penalty 1e3)",
    )


#: the builtin and registered set-ups, then the ``ocptune.models`` entry points
MODELS: Registry = Registry(
    "ocptune.models",
    {
        "pendulum1": _pendulum1,
        "pendulum3": _pendulum3,
        "spacecraft": _spacecraft,
    },
    broken=InvalidModelError,
    what="model",
)


def register_model(name: str, factory: Callable[[], ModelSetup]) -> None:
    """Register a user's model set-up under ``name`` (refuses to overwrite)."""
    if name in MODELS:
        raise InvalidModelError(f"A model named {name!r} is already registered.")
    MODELS[name] = factory


def get_model(name: str) -> ModelSetup:
    """Build the registered set-up ``name``; unknown names list the valid ones."""
    try:
        factory = MODELS[name]
    except KeyError:
        raise UnknownModelError(
            f"Unknown model {name!r}. Valid models: {', '.join(sorted(MODELS))}."
        ) from None
    if not MODELS.is_entry_point(name):
        return factory()
    try:
        setup = factory()
    except Exception as e:
        raise InvalidModelError(
            f"{MODELS.describe_entry_point(name)} failed: {type(e).__name__}: {e}"
        ) from e
    if not isinstance(setup, ModelSetup):
        raise InvalidModelError(
            f"{MODELS.describe_entry_point(name)} returned {type(setup).__name__}, not a "
            "ModelSetup (ocptune.mpc.models.registry.ModelSetup)."
        )
    return setup
