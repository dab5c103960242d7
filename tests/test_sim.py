"""sim/: target, planners, plants, scenario plumbing, runner bookkeeping (fast checks)."""

from __future__ import annotations

import dataclasses
import json

import casadi as ca
import numpy as np
import pytest
from scipy.integrate import solve_ivp

from ocptune.mpc import OcpProblem, Solver, SolveResult, make_solver, transcribe
from ocptune.mpc.models import Model, spacecraft
from ocptune.mpc.models.spacecraft import quat_multiply
from ocptune.sim.errors import InvalidScenarioError, UnknownScenarioError
from ocptune.sim.planners import TrackingPlanner
from ocptune.sim.plant import Rk4Plant
from ocptune.sim.runner import simulate
from ocptune.sim.scenario import ControllerConfig, Scenario
from ocptune.sim.scenarios import SCENARIOS, get_scenario
from ocptune.sim.scenarios.oos import fov_violation_deg, same_hemisphere
from ocptune.sim.target import TumblingTarget


def test_target_is_torque_free_and_tumbles_in_about_100_s() -> None:
    target = TumblingTarget(duration=200.0)
    L = target.angular_momentum(np.linspace(0.0, 200.0, 21))
    np.testing.assert_allclose(L, np.broadcast_to(L[0], L.shape), rtol=1e-8)
    assert 90.0 < target.period() < 110.0
    q, _ = target.state(np.linspace(0, 200, 50))
    np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-12)
    with pytest.raises(InvalidScenarioError, match="longer `duration`"):
        target.state(250.0)


def test_tracking_reference_is_dynamically_consistent() -> None:
    planner = TrackingPlanner(target=TumblingTarget(duration=100.0), distance=1.5)
    t, h = 37.0, 1e-5
    r0, r1 = planner.exact(np.array([t - h, t + h]))
    mid = planner.exact(t)[0]
    # the tabulated reference the MPC reads agrees with the closed form
    ts = np.linspace(0.0, 99.0, 997)
    np.testing.assert_allclose(planner(ts), planner.exact(ts), atol=2e-7)
    np.testing.assert_allclose((r1[0:3] - r0[0:3]) / (2 * h), mid[7:10], atol=1e-7)
    qdot = 0.5 * quat_multiply(mid[3:7], np.concatenate(([0.0], mid[10:13])))
    np.testing.assert_allclose((r1[3:7] - r0[3:7]) / (2 * h), qdot, atol=1e-7)
    assert np.linalg.norm(mid[0:3]) == pytest.approx(1.5)
    # the camera (body +x) looks at the target at the origin
    assert fov_violation_deg(mid[None, :], None, np.zeros((1, 3)))[0] == pytest.approx(-30.0)


def test_fov_violation_measures_the_off_axis_angle() -> None:
    x = np.zeros(13)
    x[3] = 1.0  # identity attitude: camera along +x
    x[0:3] = [-1.0, -1.0, 0.0]  # target 45° off the boresight in the x-y plane
    assert fov_violation_deg(x[None, :], None, np.zeros((1, 3)))[0] == pytest.approx(15.0)


def test_reference_quaternions_follow_the_measured_hemisphere() -> None:
    x = np.zeros(13)
    x[3:7] = [0.0, 0.0, 0.0, 1.0]
    rows = np.zeros((3, 13))
    rows[:, 3:7] = [[0.0, 0.0, 0.0, -1.0], [0.0, 0.0, 0.1, -0.99], [0.0, 0.0, 0.2, 0.98]]
    out = same_hemisphere(x, rows)
    assert out[0, 6] == 1.0 and out[1, 6] == 0.99  # flipped into the measured hemisphere
    assert out[2, 6] == 0.98  # continuous with the previous row already
    assert rows[0, 6] == -1.0  # the input is not modified


def test_rk4_plant_matches_a_tight_ode_solution() -> None:
    model = spacecraft()
    plant = Rk4Plant(model.dynamics, substeps=50, normalize=slice(3, 7))
    x0 = np.zeros(13)
    x0[3] = 1.0
    x0[10:13] = [0.05, -0.02, 0.03]
    u = np.array([0.5, -0.2, 0.1, 0.01, 0.02, -0.01])
    with plant:
        plant.reset(x0)
        for _ in range(20):
            x = plant.step(u, 0.1)
    f = model.dynamics
    ref = solve_ivp(
        lambda t, y: np.array(f(y, u)).ravel(),
        (0, 2.0),
        x0,
        rtol=1e-12,
        atol=1e-12,
        method="DOP853",
    ).y[:, -1]
    np.testing.assert_allclose(x, ref, atol=1e-8)


def test_registry_errors_are_clear() -> None:
    with pytest.raises(UnknownScenarioError, match=r"Valid scenarios: .*oos_tracking"):
        get_scenario("docking")
    with pytest.raises(InvalidScenarioError, match="plant"):
        get_scenario("oos_tracking", plant="gazebo")
    with pytest.raises(InvalidScenarioError, match="pendulum1"):
        get_scenario("pendulum1", plant="rk4")
    with pytest.raises(InvalidScenarioError, match="offset"):
        get_scenario("oos_hybrid", offset=(1.0, 2.0))
    assert {"oos_tracking", "oos_hybrid", "oos_hybrid_offset", "pendulum1", "pendulum3"} <= set(
        SCENARIOS
    )


def test_controller_config_refuses_bad_combinations() -> None:
    with pytest.raises(ValueError, match="Valid methods"):
        ControllerConfig(method="collocation")
    with pytest.raises(ValueError, match="Valid solvers"):
        ControllerConfig(solver="acados")
    with pytest.raises(InvalidScenarioError, match="not both"):
        ControllerConfig(borders=(0, 0.5, 1.0), n_intervals=2)
    with pytest.raises(ValueError, match="max_iter"):
        ControllerConfig(max_iter=0)
    scenario = get_scenario("pendulum1", n_runs=1)
    with pytest.raises(InvalidScenarioError, match="sim_time > 0"):
        simulate(scenario, sim_time=-1.0)


def test_pendulum_baselines_stabilise_every_sampled_state() -> None:
    for name in ("pendulum1", "pendulum3"):
        scenario = get_scenario(name, n_runs=2, seed=3)
        result = simulate(scenario)
        summary = result.summary()
        assert summary["fallbacks"] == 0, name
        assert summary["final_angle_error_rad"] < 1e-3, name
        assert summary["n_runs"] == 2
        # cold first solves are reported apart from the warm quantiles
        assert summary["solve_time"]["first_s"] > 0


def test_a_configuration_that_always_fails_is_reported_not_raised() -> None:
    scenario = get_scenario("pendulum3", n_runs=1)
    result = simulate(scenario, ControllerConfig(solver="ipopt", max_iter=1), sim_time=0.2)
    run = result.runs[0]
    # every raw status is IPOPT's iteration cap, and every solve is counted as not converged
    assert set(run.status) == {"Maximum_Iterations_Exceeded"}
    assert result.summary()["not_converged"] == len(run.status) == 18
    assert all(f for f in run.fallback)


#: the raw status a ScriptedSolver reports per script entry ("ok": the solver's own)
SCRIPTED_STATUS = {
    "cap": "Maximum_Iterations_Exceeded",
    "cap_bad": "Maximum_Iterations_Exceeded",
    "error": "Restoration_Failed",
}


class ScriptedSolver:
    """A real solver whose results are relabelled by a script, one entry per solve.

    ``"ok"`` passes the result through; ``"cap"`` is an iteration-limit stop at the
    (converged, hence usable) iterate; ``"cap_bad"`` the same with every constraint off by
    1 (unusable: beyond ``USABLE_VIOLATION``); ``"error"`` a failure of another kind.
    """

    def __init__(self, inner: Solver, script: list[str]) -> None:
        self._inner, self._script = inner, list(script)
        self.results: list[SolveResult] = []

    def __getattr__(self, name: str):
        return getattr(self._inner, name)

    def solve(self, *args, **kwargs) -> SolveResult:
        res = self._inner.solve(*args, **kwargs)
        kind = self._script[len(self.results)]
        if kind != "ok":
            res = dataclasses.replace(
                res,
                success=False,
                status=SCRIPTED_STATUS[kind],
                iteration_limit=kind.startswith("cap"),
                g=res.g + (1.0 if kind == "cap_bad" else 0.0),
            )
        self.results.append(res)
        return res


def test_non_converged_solves_are_classified_by_their_raw_status_and_iterate() -> None:
    scenario = get_scenario("pendulum1", n_runs=1)
    config = ControllerConfig()
    script = ["ok", "ok", "cap", "cap_bad", "ok", "error", "error", "ok"]
    nlp = transcribe(scenario.problem, config.discretization(scenario))
    solver = ScriptedSolver(make_solver(nlp, config.solver, config.solver_options()), script)
    dt = scenario.control_period
    result = simulate(scenario, config, sim_time=len(script) * dt, solver=solver)
    run = result.runs[0]
    assert list(run.status) == [r.status for r in solver.results]  # the raw statuses
    # by hand from the script: 4 not converged, one of them a usable iteration-limit stop
    s = result.summary()
    assert (s["not_converged"], s["iteration_limit"], s["fallbacks"]) == (4, 1, 3)
    plan, cap = "previous_plan", "iteration_limit"
    assert run.fallback == ("", "", cap, plan, "", plan, plan, "")
    # a usable iterate is applied; a failure applies the last converged plan at the current
    # time (steps 3 and 5, 6: the plans of steps 1 and 4)
    u_min, u_max = scenario.problem.u_min, scenario.problem.u_max
    np.testing.assert_array_equal(run.u[2], np.clip(solver.results[2].u0, u_min, u_max))
    for k, good in ((3, 1), (5, 4), (6, 4)):
        planned = solver.results[good].solution.control_at((k - good) * dt)[0]
        np.testing.assert_allclose(run.u[k], np.clip(planned, u_min, u_max), atol=1e-12)


def test_closed_loop_cost_of_a_three_step_run_computed_by_hand() -> None:
    """Π (seed eq. 3.10) = Σ_k e_kᵀQe_k + u_kᵀRu_k over the closed-loop steps k = 0, 1, 2.

    ẋ = (x2, u) with u fixed to 1 by its bounds, so the plant (RK4, exact for this
    quadratic motion) follows x1 = x1(0) + x2(0) t + t²/2, x2 = x2(0) + t; reference (t, 0);
    Q = diag(2, 1), R = 3, Δt = 0.5 s. From x(0) = (1, 0):
    k = 0: e = (1, 0) → 2 + 3; k = 1: x = (1.125, 0.5), e = (0.625, 0.5) → 1.03125 + 3;
    k = 2: x = (1.5, 1), e = (0.5, 1) → 1.5 + 3; Π = 13.53125.
    From x(0) = (0, 1): e = (0, 1), (0.125, 1.5), (0.5, 2) → 4 + 5.28125 + 7.5 = 16.78125.
    """
    x, u = ca.SX.sym("x", 2), ca.SX.sym("u", 1)
    f = ca.Function("f", [x, u], [ca.vertcat(x[1], u)], ["x", "u"], ["xdot"])
    model = Model(name="di", dynamics=f, state_names=("p", "v"), input_names=("a",))
    Q = np.diag([2.0, 1.0])
    problem = OcpProblem(dynamics=f, Q=Q, R=[[3.0]], P=Q, u_min=1.0, u_max=1.0)
    scenario = Scenario(
        name="by_hand",
        description="three steps of a double integrator under a fixed input",
        model=model,
        problem=problem,
        control_period=0.5,
        baseline_intervals=2,
        duration=1.5,
        initial_states=(np.array([1.0, 0.0]), np.array([0.0, 1.0])),
        reference=lambda t: np.stack([np.asarray(t, float), np.zeros(np.size(t))], axis=1),
        plant_factory=lambda: Rk4Plant(f, substeps=10),
    )
    result = simulate(scenario, ControllerConfig(solver="ipopt"))
    first, second = result.runs
    np.testing.assert_allclose(first.x[:3], [[1.0, 0.0], [1.125, 0.5], [1.5, 1.0]], atol=1e-12)
    np.testing.assert_allclose(first.u, np.ones((3, 1)), atol=1e-12)
    np.testing.assert_allclose(first.stage_cost, [5.0, 4.03125, 4.5], atol=1e-10)
    assert first.closed_loop_cost == pytest.approx(13.53125, abs=1e-10)
    assert second.closed_loop_cost == pytest.approx(16.78125, abs=1e-10)
    # several runs: the mean (the tuner's J2 compares these)
    assert result.closed_loop_cost == pytest.approx((13.53125 + 16.78125) / 2, abs=1e-10)


def test_runs_are_deterministic_and_savable(tmp_path) -> None:
    scenario = get_scenario("oos_hybrid", plant="rk4")
    a = simulate(scenario, sim_time=3.0)
    b = simulate(scenario, sim_time=3.0)
    assert a.closed_loop_cost == b.closed_loop_cost
    np.testing.assert_array_equal(a.runs[0].x, b.runs[0].x)
    npz = a.save(tmp_path / "run")
    data = np.load(npz)
    assert data["run0_x"].shape == (31, 13)
    np.testing.assert_array_equal(data["run0_x"], a.runs[0].x)
    np.testing.assert_array_equal(data["run0_stage_cost"], a.runs[0].stage_cost)
    summary = json.loads((tmp_path / "run.json").read_text())
    assert summary["closed_loop_cost"] == pytest.approx(a.closed_loop_cost)
