"""The survey's closed-loop tasks (seed 3.2.2): one method × solver × configuration each.

A task simulates ``n_cl`` closed loops of a scenario, each from an initial state sampled
uniformly in the OCP's terminal region, with the MPC at the scenario's control period Δt
(the sampling period of the MS baseline), the scenario's plant (the pendulums' ``Rk4Plant``
takes ten RK4 steps per Δt, the seed's Δt_sim = Δt/10), warm starts from the previous
solution and a cold start (states at the measurement, inputs zero) per run — what
:func:`ocptune.sim.runner.simulate` does. Its record keeps every solve time (the cold first
one of each run apart), Π per run (eq. 3.10), the solves per class
(:data:`ocptune.sim.runner.OUTCOMES`) and the NLP's size.

:func:`run_task` never raises for the task's own failures (a grid the method refuses, a
solver that throws): the record carries the error, so a survey loses no task.
"""

from __future__ import annotations

import dataclasses
import time
import traceback
import warnings
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from ocptune.mpc import Discretization
from ocptune.sim.runner import OUTCOMES, simulate
from ocptune.sim.scenario import ControllerConfig, Scenario
from ocptune.sim.scenarios import get_scenario

__all__ = [
    "LGR_LOC_STAR",
    "LGR_LOC_STAR_LADDER",
    "RECORD_FORMAT",
    "SurveyTask",
    "disc_from_dict",
    "disc_to_dict",
    "failure_record",
    "lgr_loc_star_discretization",
    "run_task",
    "state_steps",
    "survey_scenario",
    "warm_times",
]

#: the FATROP-structured method of seed 3.4, run on the grids of seed table 3.5
LGR_LOC_STAR = "lgr_loc_star"
#: interval borders of seed table 3.5 after the first one at Δt [s]: 0110 has none (2
#: intervals), 0330 takes 0.05 and 0.1 (4), 0550 also 0.3 (5). A horizon beyond 0.1 s
#: takes every ladder value below it; longer horizons than the seed's extend the ladder.
LGR_LOC_STAR_LADDER = (0.05, 0.1, 0.3, 1.0, 3.0, 10.0)
#: collocation nodes per interval of every LGR-LOC* grid of table 3.5
LGR_LOC_STAR_NODES = 2
#: version of the task record; a stored record of another version is computed again
RECORD_FORMAT = 1


def lgr_loc_star_discretization(horizon: float, control_period: float) -> Discretization:
    """The LGR-LOC* grid of seed table 3.5 for horizon ``T``: borders ``(0, Δt, ..., T)``,
    ``N_l = 2`` in each interval.

    ``T = 0.1`` gives ``(0, Δt, T)``, ``0.3`` gives ``(0, Δt, 0.05, 0.1, T)``, ``0.5`` gives
    ``(0, Δt, 0.05, 0.1, 0.3, T)`` (the seed's 0110, 0330, 0550); a horizon of at most
    0.1 s keeps the two intervals of 0110.
    """
    inner = [b for b in LGR_LOC_STAR_LADDER if control_period < b < horizon - 1e-12]
    if horizon <= 0.1 + 1e-12:
        inner = []
    borders = (0.0, control_period, *inner, horizon) if horizon > control_period else (0.0, horizon)
    return Discretization(
        method=LGR_LOC_STAR,
        borders=borders,
        control_period=control_period,
        n_nodes=LGR_LOC_STAR_NODES,
    )


def disc_to_dict(disc: Discretization) -> dict[str, Any]:
    """A :class:`Discretization` as JSON-ready fields."""
    return {
        "method": disc.method,
        "borders": [float(b) for b in disc.borders],
        "control_period": float(disc.control_period),
        "n_nodes": None if disc.n_nodes is None else int(disc.n_nodes),
        "stage_form": disc.stage_form,
    }


def disc_from_dict(data: Mapping[str, Any]) -> Discretization:
    """The inverse of :func:`disc_to_dict`."""
    return Discretization(
        method=str(data["method"]),
        borders=tuple(float(b) for b in data["borders"]),
        control_period=float(data["control_period"]),
        n_nodes=None if data.get("n_nodes") is None else int(data["n_nodes"]),
        stage_form=str(data.get("stage_form", "expanded")),
    )


@dataclass(frozen=True, kw_only=True)
class SurveyTask:
    """One closed-loop task: ``n_cl`` runs of ``scenario`` under one grid and solver.

    ``n_nodes`` is the node count the survey reports for the method (seed table 3.3:
    ``N^m``; LGR-LOC*: ``ΣN`` of table 3.5), ``discretization`` the grid it is solved on.
    """

    scenario: str
    config: str
    method: str
    solver: str
    n_nodes: int
    discretization: Mapping[str, Any]
    n_cl: int
    seed: int
    sim_time: float
    jit: bool | str = "auto"

    @property
    def key(self) -> str:
        """File stem of the task's record: ``<config>_<method>_<solver>``."""
        return f"{self.config}_{self.method}_{self.solver}"

    def as_dict(self) -> dict[str, Any]:
        out = dataclasses.asdict(self)
        out["discretization"] = dict(self.discretization)
        return out

    def identity(self) -> dict[str, Any]:
        """What a stored record must match to stand for this task (everything that
        changes its result; ``jit`` changes only its timing and is recorded)."""
        out = self.as_dict()
        out.pop("jit")
        return out


def survey_scenario(
    name: str, n_cl: int, seed: int, sim_time: float, control_period: float | None = None
) -> Scenario:
    """Scenario ``name`` with ``n_cl`` initial states sampled uniformly in its terminal
    region (seed 3.2.2 step 1) around its reference at t = 0, each run ``sim_time`` long,
    the MPC sampled at ``control_period`` (default: the scenario's).

    The survey samples at the configuration's MS step ``T/(N^MS − 1)``
    (:attr:`SurveyConfig.control_period`: 0.0111 s for 0110, 0.0103 s for 0330, 0.0102 s
    for 0550), not at the scenario's rounded 0.011 s: the structured methods refuse a first
    interval shorter than Δt, and MS's steps are its intervals. The plant takes its RK4
    substeps per period (the pendulums' ``Rk4Plant``: ten, Δt_sim = Δt/10).
    """
    from ocptune.sim.survey.alignment import sample_terminal_region

    base = get_scenario(name)
    center = np.asarray(base.reference(np.zeros(1)), dtype=float)[0]
    x0s = np.asarray(sample_terminal_region(base.problem, n_cl, seed, center), dtype=float)
    dt = base.control_period if control_period is None else float(control_period)
    return dataclasses.replace(
        base,
        control_period=dt,
        initial_states=tuple(np.array(x) for x in x0s),
        duration=max(float(sim_time), dt),
    )


def run_task(task: SurveyTask) -> dict[str, Any]:
    """Simulate ``task`` and return its record (JSON-ready); an error is recorded, not raised.

    Record fields: ``task`` (its definition), ``ok``, ``error`` (``"Type: message"``) and
    ``traceback`` when not ok; otherwise ``control_period_s``, ``n_x``/``n_g`` (NLP
    variables/constraints), ``compiled``, ``build_time_s``, per run ``cold_solve_s`` (the
    first solve of the run, from the cold start), ``warm_solve_s`` (the others) and
    ``iterations``, ``state_step`` (per warm solve, :func:`state_steps`), ``cost`` (Π per
    run, eq. 3.10), ``outcomes`` (solves per class over
    all runs), ``warnings`` (e.g. FATROP on an NLP without stage structure) and
    ``wall_time_s`` of the whole task.
    """
    t0 = time.perf_counter()
    record: dict[str, Any] = {"format": RECORD_FORMAT, "task": task.as_dict(), "ok": False}
    try:
        disc = disc_from_dict(task.discretization)
        scenario = survey_scenario(
            task.scenario, task.n_cl, task.seed, task.sim_time, disc.control_period
        )
        config = ControllerConfig(
            method=disc.method,
            borders=tuple(disc.borders),
            n_nodes=disc.n_nodes,
            solver=task.solver,
            jit=task.jit,
        )
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            result = simulate(scenario, config, sim_time=task.sim_time)
    except Exception as exc:  # a task's failure is data of the survey (module docstring)
        record["error"] = f"{type(exc).__name__}: {exc}"
        record["traceback"] = traceback.format_exc(limit=8)
        record["wall_time_s"] = time.perf_counter() - t0
        return record
    Q = np.asarray(scenario.problem.Q, dtype=float)
    outcomes = dict.fromkeys(OUTCOMES, 0)
    for run in result.runs:
        for c, n in run.outcome_counts().items():
            outcomes[c] += n
    record.update(
        ok=True,
        control_period_s=float(scenario.control_period),
        n_x=int(result.n_x),
        n_g=int(result.n_g),
        compiled=bool(result.compiled),
        build_time_s=float(result.build_time),
        cold_solve_s=[float(r.solve_wall[0]) for r in result.runs],
        warm_solve_s=[[float(v) for v in r.solve_wall[1:]] for r in result.runs],
        iterations=[[int(v) for v in r.iterations] for r in result.runs],
        state_step=[state_steps(r.x, Q, len(r.solve_wall)) for r in result.runs],
        cost=[float(r.closed_loop_cost) for r in result.runs],
        outcomes=outcomes,
        warnings=sorted({str(w.message) for w in caught}),
        wall_time_s=time.perf_counter() - t0,
    )
    return record


def state_steps(x: np.ndarray, Q: np.ndarray, n_solves: int) -> list[float]:
    """How far the measured state moved before each warm solve: ``‖x_k − x_{k−1}‖_Q`` for
    the solves ``k = 1 .. n_solves − 1`` (the Q of the OCP weighs the states' units, the
    identity if Q weighs another error; seed remark 3.3.7 relates SQP's solve times to it)."""
    X = np.asarray(x, dtype=float)[:n_solves]
    D = np.diff(X, axis=0)
    if Q.shape != (X.shape[1], X.shape[1]):  # Q weighs a tracking error other than x − x_ref
        Q = np.eye(X.shape[1])
    return [float(v) for v in np.sqrt(np.einsum("ij,jk,ik->i", D, Q, D))]


def failure_record(task: SurveyTask, failure: Any, *, timeout: float | None) -> dict[str, Any]:
    """The record of a task that gave no result: it hit its time limit or its process died
    (a :class:`~ocptune.sim.survey._pool.JobFailure`).

    ``timed_out`` and ``timeout_s`` let a later survey with a longer limit compute it
    again; ``crashed`` makes the next survey try it again (the crash may be the machine's).
    """
    return {
        "format": RECORD_FORMAT,
        "task": task.as_dict(),
        "ok": False,
        "error": failure.reason,
        "timed_out": bool(failure.timed_out),
        "timeout_s": timeout,
        "crashed": not failure.timed_out,
        "wall_time_s": float(failure.seconds),
    }


def warm_times(record: Mapping[str, Any]) -> np.ndarray:
    """Every warm solve time of a task record [s] (all runs, the cold first ones left out)."""
    runs: Sequence[Sequence[float]] = record.get("warm_solve_s") or []
    parts = [np.asarray(r, dtype=float) for r in runs]
    return np.concatenate(parts) if parts else np.zeros(0)
