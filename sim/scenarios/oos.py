"""On-orbit servicing scenarios (seed ch. 4): tracking a tumbling target, hybrid manoeuvre.

The MPC (seed 4.1.2) predicts with the servicer base of ``mpc.models`` and tracks the
12-dimensional error (position, small-angle attitude, velocities) with the LQR terminal
ingredients of :func:`mpc.models.registry.spacecraft_ocp`, box limits on forces and
torques, and field-of-view constraints (a pyramid around the camera's body +x axis that
must contain the target) on 5 nodes of the horizon. The plant is the servicer FMU (CW
relative orbital dynamics, actuator lag and saturation, mass/inertia mismatch).

Physical sense of the scenarios. Within T = 1 s the servicer moves centimetres, so a hard
terminal region around a reference metres away is infeasible. The terminal region is
therefore softened by an exact penalty (weight 1e3), and the references are chosen so the
MPC can follow them: the tracking planner hands a reference that is dynamically
consistent (the circular motion of a point fixed to the tumbling target); the hybrid
manoeuvre's operational points jump by metres, which the soft terminal region turns into a
strongly weighted terminal cost rather than an infeasible constraint — the servicer then
accelerates at its limits and brakes as far as its horizon lets it see, which is exactly
why a longer horizon pays off there (seed 5.3-5.4).
"""

from __future__ import annotations

from typing import Any

import casadi as ca
import numpy as np

from ocptune.mpc import PathConstraint
from ocptune.mpc.models import spacecraft
from ocptune.mpc.models.registry import spacecraft_ocp
from ocptune.mpc.models.spacecraft import quat_error_angle, quat_multiply, quat_to_rotation_matrix
from ocptune.sim.errors import InvalidScenarioError
from ocptune.sim.planners import OperationalPointPlanner, Phase, TrackingPlanner, pointing_pose
from ocptune.sim.plant import Plant, Rk4Plant
from ocptune.sim.scenario import Quantity, Scenario
from ocptune.sim.target import TumblingTarget

__all__ = ["FOV_HALF_ANGLE_DEG", "hybrid_scenario", "tracking_scenario"]

FOV_HALF_ANGLE_DEG = 30.0
FOV_NODES = 5
PLANTS = ("fmu", "rk4")


def fov_constraint(half_angle_deg: float = FOV_HALF_ANGLE_DEG) -> PathConstraint:
    """Pyramid ``|d_y|, |d_z| <= tan(θ) d_x``, d the target direction in the body frame."""
    x = ca.SX.sym("x", 13)
    u = ca.SX.sym("u", 6)
    p_target = ca.SX.sym("p_target", 3)
    q = x[3:7]
    w, v = q[0], q[1:4]
    # R(q)ᵀ a for a unit quaternion: rotate by the conjugate
    a = p_target - x[0:3]
    t = 2 * ca.cross(-v, a)
    d = a + w * t + ca.cross(-v, t)
    c = float(np.tan(np.deg2rad(half_angle_deg)))
    g = ca.vertcat(d[1] - c * d[0], -d[1] - c * d[0], d[2] - c * d[0], -d[2] - c * d[0])
    fn = ca.Function("fov", [x, u, p_target], [g], ["x", "u", "p"], ["g"])
    return PathConstraint(name="field_of_view", function=fn, nodes=FOV_NODES)


def fov_violation_deg(
    X: np.ndarray, _U: Any, p_target: np.ndarray, half_angle_deg: float = FOV_HALF_ANGLE_DEG
) -> np.ndarray:
    """How far [deg] the target lies outside the camera pyramid (negative: inside).

    ``X`` (K, 13) measured states, ``p_target`` (K, 3); returns (K,).
    """
    X = np.atleast_2d(X)
    R = quat_to_rotation_matrix(X[:, 3:7])
    d = np.einsum("kji,kj->ki", R, np.asarray(p_target) - X[:, 0:3])
    off = np.degrees(np.arctan2(np.abs(d[:, 1:3]), d[:, 0:1]))
    return np.max(off, axis=1) - half_angle_deg


def same_hemisphere(x_meas: np.ndarray, rows: np.ndarray) -> np.ndarray:
    """Flip reference quaternions into the hemisphere of the measured one, row by row.

    A target that turns past 180° flips the sign of a scalar-positive quaternion; without
    this, the error ``vec(q_ref* ⊗ q)`` would see a spurious full turn. Row ``i`` is
    flipped when it points away from row ``i − 1`` (row −1 being the measured quaternion);
    the flips accumulate, which is a cumulative product of signs.
    """
    rows = np.array(rows, dtype=float)
    q = rows[:, 3:7]
    prev = np.empty_like(q)
    prev[0], prev[1:] = x_meas[3:7], q[:-1]
    away = np.einsum("ij,ij->i", q, prev) < 0
    # Called once per MPC step, after the solve has evicted the interpreter from the
    # caches, where each numpy call costs several µs: no flip is the common case (rows of
    # one phase or a slowly turning target), and multiplying by +1 changes no bit, so
    # return early; ``vstack`` was ``np.empty_like`` and two assignments (its Python
    # wrapper alone is more). Same results bit for bit on every OOS closed loop.
    if away.any():
        signs = np.cumprod(np.where(away, -1.0, 1.0))
        rows[:, 3:7] = q * signs[:, None]
    return rows


def _signals() -> dict[str, Any]:
    return {
        "position_error_m": lambda X, R: np.linalg.norm(X[:, 0:3] - R[:, 0:3], axis=1),
        "attitude_error_deg": lambda X, R: np.degrees(quat_error_angle(X[:, 3:7], R[:, 3:7])),
    }


def _plant_factory(plant: str, parameters: dict[str, float] | None) -> Any:
    if plant not in PLANTS:
        raise InvalidScenarioError(f"`plant` must be one of {PLANTS}, but got {plant!r}.")
    if plant == "rk4":
        if parameters:
            raise InvalidScenarioError("The rk4 plant has no parameters; use plant='fmu'.")
        model = spacecraft()
        return lambda: Rk4Plant(model.dynamics, substeps=10, normalize=slice(3, 7))

    def make() -> Plant:
        from ocptune.sim.fmu import FmuPlant

        return FmuPlant(parameters=parameters)

    return make


def _common(
    name: str,
    description: str,
    duration: float,
    x0: np.ndarray,
    reference: Any,
    plant: str,
    plant_parameters: dict[str, float] | None,
    checkpoints: tuple[tuple[str, float], ...] = (),
    phases: tuple[tuple[str, float], ...] = (),
) -> Scenario:
    model = spacecraft()
    problem = spacecraft_ocp(model, path_constraints=(fov_constraint(),), n_stage_params=3)
    return Scenario(
        name=name,
        description=description,
        model=model,
        problem=problem,
        control_period=0.1,
        baseline_intervals=10,
        duration=duration,
        initial_states=(x0,),
        reference=reference,
        stage_params=lambda t: np.zeros((np.size(t), 3)),  # the target sits at the origin
        plant_factory=_plant_factory(plant, plant_parameters),
        adjust_reference=same_hemisphere,
        signals=_signals(),
        plant_checks={"fov_violation_deg": fov_violation_deg},
        checkpoints=checkpoints,
        state_labels=model.state_names,
        input_labels=model.input_names,
        quantities={
            "position_error_m": Quantity(label="position error", unit="m"),
            "attitude_error_deg": Quantity(label="attitude error", unit="deg"),
            "fov_violation_deg": Quantity(
                label="target off the camera axis", unit="deg", limit=FOV_HALF_ANGLE_DEG
            ),
        },
        phases=phases,
    )


def tracking_scenario(
    *,
    duration: float = 120.0,
    distance: float = 1.5,
    plant: str = "fmu",
    plant_parameters: dict[str, float] | None = None,
) -> Scenario:
    """``oos_tracking``: synchronise with the tumbling target and hold 1.5 m (seed 4.2)."""
    target = TumblingTarget(duration=duration + 30.0)
    planner = TrackingPlanner(target=target, distance=distance)
    x0 = planner(0.0)[0]
    x0[7:13] = 0.0  # at the right pose, but not yet rotating with the target
    return _common(
        "oos_tracking",
        f"track the tumbling target at {distance} m for {duration:g} s (seed 4.2)",
        duration,
        x0,
        planner,
        plant,
        plant_parameters,
    )


def hybrid_scenario(
    *,
    offset: Any = None,
    duration: float = 150.0,
    plant: str = "fmu",
    plant_parameters: dict[str, float] | None = None,
    name: str = "oos_hybrid",
) -> Scenario:
    """``oos_hybrid``: approach 4 m → 1.5 m, escape on an anomaly, return (seed 4.3).

    The servicer starts at rest 4 m out on the target's docking axis, its attitude 15° off
    the target's (yawed, the target still inside the 30° camera pyramid). Phases
    (operational points, constant per phase, seed 4.3): approach to 1.5 m with the target's
    attitude (0-60 s); escape radially to 8 m at the anomaly (60-100 s); return to the 4 m
    pose (100-150 s). ``offset`` [m] shifts the initial position (seed 5.4.2).

    Measured while designing it: an approach pose on the docking axis as it will be at
    t = 20 s (70° of tumble later) makes the servicer fly round the target; with the 1 s
    horizon the baseline then violates the camera pyramid by 25° and a fifth of its solves
    do not converge, so the approach is radial.
    """
    target = TumblingTarget(duration=duration + 30.0)
    start = pointing_pose(target, 0.0, 4.0)
    phases = [
        Phase("approach", 0.0, pointing_pose(target, 0.0, 1.5)),
        Phase("escape", 0.4 * duration, pointing_pose(target, 0.0, 8.0)),
        Phase("return", 2.0 / 3.0 * duration, start),
    ]
    x0 = start.copy()
    yaw = np.deg2rad(15.0)
    x0[3:7] = quat_multiply(start[3:7], np.array([np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)]))
    if offset is not None:
        off = np.asarray(offset, dtype=float)
        if off.shape != (3,):
            raise InvalidScenarioError(f"`offset` must have shape (3,), but got {off.shape}.")
        x0[0:3] += off
    checkpoints = (
        ("approach_end", phases[1].start - 0.1),
        ("escape_end", phases[2].start - 0.1),
        ("return_end", duration - 0.1),
    )
    return _common(
        name,
        "approach 4 m -> 1.5 m, escape to 8 m, return to 4 m (seed 4.3)"
        + ("" if offset is None else f", initial offset {[round(float(v), 3) for v in offset]} m"),
        duration,
        x0,
        OperationalPointPlanner(phases=phases),
        plant,
        plant_parameters,
        checkpoints,
        tuple((p.name, float(p.start)) for p in phases),
    )
