"""Continuous-time system models (CasADi) for the MPC benchmarks."""

from __future__ import annotations

from mpc.models._model import Model
from mpc.models.pendulum import pendulum, pendulum1, pendulum3
from mpc.models.spacecraft import spacecraft

__all__ = ["Model", "pendulum", "pendulum1", "pendulum3", "spacecraft"]
