"""The seed's benchmark (ch. 3): stabilise the 1- and 3-joint inverted pendulum.

Initial states are sampled uniformly in the terminal region (seed 3.2.2), the plant is the
model integrated by RK4 at a step ten times finer than the control period (0.011 s), 2 s.
"""

from __future__ import annotations

import numpy as np

from ocptune.mpc.models.registry import get_model
from ocptune.mpc.terminal import sample_in_ellipsoid
from ocptune.sim.plant import Rk4Plant
from ocptune.sim.scenario import Quantity, Scenario

__all__ = ["pendulum_scenario"]


def pendulum_scenario(
    name: str, *, n_runs: int = 3, seed: int = 0, duration: float = 2.0
) -> Scenario:
    setup = get_model(name)
    problem = setup.problem
    assert problem.terminal_alpha is not None
    x_eq = setup.reference
    rng = np.random.default_rng(seed)
    x0s = sample_in_ellipsoid(problem.P, problem.terminal_alpha, x_eq, n_runs, rng)
    n_joints = setup.model.nx // 2

    def angle_error(states: np.ndarray, refs: np.ndarray) -> np.ndarray:
        return np.max(np.abs(states[:, :n_joints] - refs[:, :n_joints]), axis=1)

    return Scenario(
        name=name,
        description=f"stabilise the {n_joints}-joint inverted pendulum from {n_runs} states "
        "sampled in the terminal region (seed ch. 3)",
        model=setup.model,
        problem=problem,
        control_period=setup.control_period,
        baseline_intervals=setup.n_intervals,
        duration=duration,
        initial_states=tuple(np.asarray(x) for x in x0s),
        reference=lambda t: np.broadcast_to(x_eq, (np.size(t), x_eq.size)),
        plant_factory=lambda: Rk4Plant(setup.model.dynamics, substeps=10),
        signals={"angle_error_rad": angle_error},
        quantities={"angle_error_rad": Quantity(label="largest joint-angle error", unit="rad")},
        state_labels=setup.model.state_names,
        input_labels=setup.model.input_names,
    )
