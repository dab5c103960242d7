"""Container for continuous-time system models used by the MPC layer."""

from __future__ import annotations

import dataclasses
import types
from collections.abc import Mapping

import casadi

from ocptune.mpc.errors import InvalidModelError

__all__ = ["Model"]


@dataclasses.dataclass(frozen=True, kw_only=True)
class Model:
    """A continuous-time dynamical system ``xdot = f(x, u)``.

    Parameters
    ----------
    name:
        Human readable identifier, e.g. ``"pendulum3"``.
    dynamics:
        CasADi function (SX-based, so that it can be inlined and differentiated
        cheaply) with exactly two named inputs ``x`` of shape ``(nx, 1)`` and
        ``u`` of shape ``(nu, 1)`` and one named output ``xdot`` of shape
        ``(nx, 1)``. The output is the time derivative of the state in
        state units per second.
    state_names:
        ``nx`` names, one per state component, in the order used by ``x``.
    input_names:
        ``nu`` names, one per input component, in the order used by ``u``.
    state_units, input_units:
        The unit of each state and input component (``"m"``, ``"m/s"``, ``"rad"``,
        ``"N"``, ``"N·m"``, ``"-"`` for dimensionless), shown on plot axes; default
        ``""`` (unknown) for each. Same length as the names when given.
    parameters:
        Physical constants used to build ``dynamics`` in SI units (kg, m, s,
        kg m^2, ...). For documentation and logging only; changing it does not
        change ``dynamics``. Stored as a read-only mapping.

    Raises
    ------
    InvalidModelError
        If ``dynamics`` does not have the inputs ``('x', 'u')`` and output
        ``('xdot',)`` with shapes consistent with ``state_names`` and
        ``input_names``.
    """

    name: str
    dynamics: casadi.Function
    state_names: tuple[str, ...]
    input_names: tuple[str, ...]
    state_units: tuple[str, ...] = ()
    input_units: tuple[str, ...] = ()
    parameters: Mapping[str, float] = dataclasses.field(default_factory=dict)

    def __post_init__(self) -> None:
        if not isinstance(self.dynamics, casadi.Function):
            raise InvalidModelError(
                f"`dynamics` must be a casadi.Function, but got {type(self.dynamics).__name__}."
            )
        object.__setattr__(self, "state_names", tuple(self.state_names))
        object.__setattr__(self, "input_names", tuple(self.input_names))
        object.__setattr__(self, "parameters", types.MappingProxyType(dict(self.parameters)))
        for field, units, names in (
            ("state_units", self.state_units, self.state_names),
            ("input_units", self.input_units, self.input_names),
        ):
            units = tuple(units) or ("",) * len(names)
            if len(units) != len(names) or not all(isinstance(u, str) for u in units):
                raise InvalidModelError(
                    f"`{field}` must hold one string per name ({len(names)}), but got {units}."
                )
            object.__setattr__(self, field, units)
        for field, names in (("state_names", self.state_names), ("input_names", self.input_names)):
            if len(names) == 0:
                raise InvalidModelError(f"`{field}` must not be empty.")
            if len(set(names)) != len(names):
                raise InvalidModelError(f"`{field}` must be unique, but got {names}.")

        in_names = tuple(self.dynamics.name_in())
        if in_names != ("x", "u"):
            raise InvalidModelError(f"`dynamics` must have inputs ('x', 'u'), but got {in_names}.")
        out_names = tuple(self.dynamics.name_out())
        if out_names != ("xdot",):
            raise InvalidModelError(f"`dynamics` must have outputs ('xdot',), but got {out_names}.")

        expected = {
            ("input", "x"): (self.nx, 1),
            ("input", "u"): (self.nu, 1),
            ("output", "xdot"): (self.nx, 1),
        }
        shapes = {
            ("input", "x"): tuple(self.dynamics.size_in(0)),
            ("input", "u"): tuple(self.dynamics.size_in(1)),
            ("output", "xdot"): tuple(self.dynamics.size_out(0)),
        }
        for (kind, arg), shape in expected.items():
            if shapes[(kind, arg)] != shape:
                raise InvalidModelError(
                    f"`dynamics` {kind} {arg!r} must have shape {shape} to match "
                    f"`state_names`/`input_names`, but got {shapes[(kind, arg)]}."
                )

    @property
    def nx(self) -> int:
        """Number of states."""
        return len(self.state_names)

    @property
    def nu(self) -> int:
        """Number of inputs."""
        return len(self.input_names)
