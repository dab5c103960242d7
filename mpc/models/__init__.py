"""Continuous-time system models (CasADi) for the MPC benchmarks."""

from __future__ import annotations

from ocptune.mpc.models._model import Model
from ocptune.mpc.models.pendulum import pendulum, pendulum1, pendulum3
from ocptune.mpc.models.spacecraft import spacecraft

__all__ = ["Model", "pendulum", "pendulum1", "pendulum3", "spacecraft"]
