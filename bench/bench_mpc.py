"""Closed-loop replay benchmark: solve time of every transcription × solver on one MPC run.

Run from the repository root::

    python bench/bench_mpc.py [--json] [--solves 600] [--methods a,b] \
        [--solvers fatrop,ipopt,sqp] [--jit] [--max-iter 15] [--solver-defaults] \
        [--warmup 20] [--budget 60] [--stage-forms expanded,condensed \
        [--grid-nodes 1,2,3,4] [--grid-intervals 1,2,3,4,5]]

1. **Record.** The spacecraft servicer (``get_model("spacecraft")``) starts farther from its
   reference than the set-up's ``x0`` (position offset (0.5, -0.3, 0.2) m, 20° attitude
   error) and tracks a moving reference (:class:`MovingReference`). The baseline MPC
   (``ms_euler`` + FATROP, N = 10, T = 1 s) closes the loop on a plant that is the prediction
   model integrated by RK4 with 10 substeps per control period. The measured states
   ``x_k`` at ``t_k = k Δt`` are stored.
2. **Replay.** Every method × solver builds its NLP and solver once and solves the *same*
   recorded sequence: a cold solve at ``x_0``, then ``x_k`` at ``t0 = t_k`` warm-started from
   the previous result. The cold solve is reported apart (``first_ms``); the statistics are
   over the warm-started solves ``k = 1 .. n-1``. Before timing, each combination runs
   ``--warmup`` untimed solves along the start of the sequence.

The time of a solve is :attr:`mpc.SolveResult.wall_time`, which the adapter measures
around its whole ``Solver.solve`` call (parameters, shifted guess, the CasADi call, the
result). ``call_ms`` is the median of the same round trip timed from outside (it adds the
call itself). The "raw nlpsol" line times the adapter's CasADi function called with
prebuilt ``DM`` arguments on the same guesses and parameters as the baseline replay,
interleaved with ``Solver.solve``: their difference is what the adapter adds per solve.

Solver options are the closed loop's (``sim.ControllerConfig().solver_options()``: the
real-time settings) with ``--max-iter`` and ``--jit``; ``--solver-defaults`` gives the
solvers' own tolerance and interior-point start instead.

Ratios are relative to ``ms_euler``/``fatrop`` measured in the same run (always measured,
whatever ``--methods``/``--solvers`` select).

**Stage forms.** ``--stage-forms expanded,condensed`` replaces the variants by LGR-LOC* on
uniform grids of ``--grid-nodes`` × ``--grid-intervals`` (default N_l = 1..4, N_int = 1..5)
in each form (labels ``lgr_loc_star[N_l=2,N_int=3,condensed]``), the forms of one grid
run one after the other so that machine load hits them alike, and prints the ratio
condensed / expanded of the median and q95 per grid (``Discretization.stage_form``).
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import os
import platform
import re
import sys
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from typing import Any

import casadi as ca
import numpy as np

from ocptune.mpc import (
    TRANSCRIPTIONS,
    Discretization,
    Solver,
    SolveResult,
    SolverOptions,
    get_method,
    make_solver,
    transcribe,
)
from ocptune.mpc.models.registry import ModelSetup, get_model
from ocptune.mpc.models.spacecraft import quat_error_angle
from ocptune.sim.scenario import ControllerConfig

try:
    from tqdm import tqdm
except ImportError:  # pragma: no cover - tqdm is a dependency, but the bench must not need it
    tqdm = None

BASELINE = ("ms_euler", "fatrop")
SOLVER_NAMES = ("fatrop", "ipopt", "sqp")


# ------------------------------------------------------------------------------------------
# Scenario: start state, moving reference, plant
# ------------------------------------------------------------------------------------------


def _quat_axis_angle(axis: Sequence[float], angle: float) -> np.ndarray:
    a = np.asarray(axis, dtype=float)
    a = a / np.linalg.norm(a)
    return np.concatenate([[np.cos(angle / 2.0)], np.sin(angle / 2.0) * a])


def initial_state(setup: ModelSetup) -> np.ndarray:
    """The set-up's ``x0`` moved away: offset (0.5, -0.3, 0.2) m, 20° about (1, 1, 1)/√3.

    Returns
    -------
    ndarray, shape (13,)
    """
    x0 = np.array(setup.x0, dtype=float)
    x0[0:3] = [0.5, -0.3, 0.2]
    x0[3:7] = _quat_axis_angle((1.0, 1.0, 1.0), np.deg2rad(20.0))
    x0[7:13] = 0.0
    return x0


@dataclass(frozen=True, kw_only=True)
class MovingReference:
    """A reference moving on a horizontal circle while turning about z.

    ``p_ref(t) = radius (cos ωt, sin ωt, 0)`` with ``ω = 2π / period``, ``v_ref = ṗ_ref``;
    ``q_ref(t)`` is the rotation by ``yaw_rate · t`` about z and ``ω_ref = (0, 0, yaw_rate)``
    (for a rotation about z the body and inertial z axes coincide). Positions, velocities,
    attitude and rate are mutually consistent; holding the circle needs a centripetal force
    of ``m radius ω²`` (0.5 mN for the defaults).

    Parameters
    ----------
    radius : float
        Circle radius [m].
    period : float
        Time of one revolution [s].
    yaw_rate : float
        Turn rate about z [rad/s].
    """

    radius: float = 0.3
    period: float = 60.0
    yaw_rate: float = float(np.deg2rad(2.0))

    def __call__(self, t: Any) -> np.ndarray:
        """Reference rows at absolute times ``t`` [s], shape (n,) -> (n, 13)."""
        t = np.atleast_1d(np.asarray(t, dtype=float))
        w = 2.0 * np.pi / self.period
        rows = np.zeros((t.size, 13))
        rows[:, 0] = self.radius * np.cos(w * t)
        rows[:, 1] = self.radius * np.sin(w * t)
        half = 0.5 * self.yaw_rate * t
        rows[:, 3] = np.cos(half)
        rows[:, 6] = np.sin(half)
        rows[:, 7] = -self.radius * w * np.sin(w * t)
        rows[:, 8] = self.radius * w * np.cos(w * t)
        rows[:, 12] = self.yaw_rate
        return rows

    def aligned(self, q_measured: np.ndarray) -> Callable[[Any], np.ndarray]:
        """The reference as a callable of ``t`` whose quaternions lie in the hemisphere of
        ``q_measured`` (shape (4,)); the tracking error needs that (see
        ``mpc.models.registry.spacecraft_error``)."""
        q_measured = np.asarray(q_measured, dtype=float)

        def reference(t: Any) -> np.ndarray:
            rows = self(t)
            flip = rows[:, 3:7] @ q_measured < 0.0
            rows[flip, 3:7] *= -1.0
            return rows

        return reference


def rk4_plant(setup: ModelSetup, substeps: int = 10) -> ca.Function:
    """One control period of the prediction model by RK4, ``(x (13,), u (6,)) -> x⁺ (13,)``,
    built once as a single CasADi function (``substeps`` RK4 steps of ``Δt / substeps``)."""
    f = setup.model.dynamics
    x = ca.SX.sym("x", f.size1_in(0))
    u = ca.SX.sym("u", f.size1_in(1))
    h = setup.control_period / substeps
    xk = x
    for _ in range(substeps):
        k1 = f(xk, u)
        k2 = f(xk + h / 2 * k1, u)
        k3 = f(xk + h / 2 * k2, u)
        k4 = f(xk + h * k3, u)
        xk = xk + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return ca.Function("plant_rk4", [x, u], [xk], ["x", "u"], ["x_next"])


@dataclass(frozen=True, kw_only=True)
class Recording:
    """The measured closed-loop sequence the replay solves again.

    Attributes
    ----------
    times : ndarray, shape (n,)
        ``t_k = k Δt`` [s].
    states : ndarray, shape (n, 13)
        Measured states ``x_k``.
    failures : int
        Baseline solves that did not report success while recording.
    position_error, attitude_error : ndarray, shape (n,)
        Distance [m] and rotation angle [deg] of ``x_k`` from the reference at ``t_k``.
    """

    times: np.ndarray
    states: np.ndarray
    failures: int
    position_error: np.ndarray
    attitude_error: np.ndarray

    def tracking(self, transient: float = 5.0) -> dict[str, float]:
        """Tracking error at ``t = transient`` [s], and its median (position also its
        maximum) after it."""
        k = int(np.searchsorted(self.times, transient))
        if k >= self.times.size:
            return {}
        return {
            "transient_s": float(self.times[k]),
            "position_mm_at": 1e3 * float(self.position_error[k]),
            "attitude_deg_at": float(self.attitude_error[k]),
            "position_mm_median_after": 1e3 * float(np.median(self.position_error[k:])),
            "attitude_deg_median_after": float(np.median(self.attitude_error[k:])),
            "position_mm_max_after": 1e3 * float(self.position_error[k:].max()),
        }

    def reference_at(self, reference: MovingReference, k: int) -> Callable[[Any], np.ndarray]:
        return reference.aligned(self.states[k, 3:7])


def record(
    setup: ModelSetup,
    reference: MovingReference,
    n: int,
    options: SolverOptions,
    progress: bool = True,
) -> Recording:
    """Run the baseline MPC ``n`` steps on the RK4 plant and record ``x_k``, ``t_k``."""
    disc = setup.discretization(BASELINE[0])
    solver = make_solver(
        transcribe(setup.problem, disc),
        BASELINE[1],
        SolverOptions(
            max_iter=options.max_iter,
            tol=options.tol,
            mu_init=options.mu_init,
            bound_push=options.bound_push,
        ),
    )
    plant = rk4_plant(setup)
    dt = setup.control_period
    u_min, u_max = setup.problem.u_min, setup.problem.u_max
    times = dt * np.arange(n)
    states = np.empty((n, setup.problem.nx))
    x = initial_state(setup)
    previous: SolveResult | None = None
    failures = 0
    for k in _progress(range(n), "record ms_euler/fatrop", progress):
        states[k] = x
        result = solver.solve(x, reference.aligned(x[3:7]), t0=float(times[k]), warm_start=previous)
        failures += not result.success
        u = result.u0
        if not np.all(np.isfinite(u)):
            u = np.zeros_like(u)
            previous = None
        else:
            previous = result
        x = np.asarray(plant(x, np.clip(u, u_min, u_max))).ravel()
        x[3:7] /= np.linalg.norm(x[3:7])  # keep the measured quaternion unit
    if progress and not _use_tqdm():
        print(
            f"recorded {n} steps with ms_euler/fatrop, {failures} failures",
            file=sys.stderr,
            flush=True,
        )
    refs = reference(times)
    return Recording(
        times=times,
        states=states,
        failures=failures,
        position_error=np.linalg.norm(states[:, 0:3] - refs[:, 0:3], axis=1),
        attitude_error=np.degrees(quat_error_angle(states[:, 3:7], refs[:, 3:7])),
    )


# ------------------------------------------------------------------------------------------
# Combinations
# ------------------------------------------------------------------------------------------


@dataclass(frozen=True, kw_only=True)
class Variant:
    """A labelled grid of one method."""

    label: str
    method: str
    discretization: Discretization
    aliases: tuple[str, ...] = ()

    @property
    def key(self) -> tuple[str, tuple[float, ...], int | None, str]:
        d = self.discretization
        nodes = d.n_nodes or get_method(self.method).default_nodes
        return (self.method, tuple(d.borders), nodes, d.stage_form)


def variants(setup: ModelSetup) -> list[Variant]:
    """Every registered method on its default grid, plus LGR-LOC* with N_l = 1 on the
    baseline's 10 intervals and N_l = 2 on 2 intervals (duplicates of a default dropped)."""
    out = [
        Variant(label=m, method=m, discretization=setup.discretization(m)) for m in TRANSCRIPTIONS
    ]
    for n_nodes, n_intervals in ((1, setup.n_intervals), (2, 2)):
        out.append(
            Variant(
                label=f"lgr_loc_star[N_l={n_nodes},N_int={n_intervals}]",
                method="lgr_loc_star",
                discretization=setup.discretization(
                    "lgr_loc_star", n_nodes=n_nodes, n_intervals=n_intervals
                ),
            )
        )
    unique: dict[Any, Variant] = {}
    for v in out:
        kept = unique.get(v.key)
        if kept is None:
            unique[v.key] = v
        else:  # e.g. lgr_loc_star's default is N_l = 2 on 2 intervals
            unique[v.key] = Variant(
                label=kept.label,
                method=kept.method,
                discretization=kept.discretization,
                aliases=(*kept.aliases, v.label),
            )
    return list(unique.values())


def stage_form_variants(
    setup: ModelSetup,
    forms: Sequence[str],
    nodes: Sequence[int],
    intervals: Sequence[int],
) -> list[Variant]:
    """LGR-LOC* on uniform grids of the set-up's horizon, each grid in every stage form
    (adjacent, in the order of ``forms``)."""
    out = []
    for n_nodes in nodes:
        for n_int in intervals:
            for form in forms:
                disc = Discretization.uniform(
                    "lgr_loc_star",
                    horizon=setup.horizon,
                    n_intervals=n_int,
                    control_period=setup.control_period,
                    n_nodes=n_nodes,
                    stage_form=form,
                )
                label = f"lgr_loc_star[N_l={n_nodes},N_int={n_int},{form}]"
                out.append(Variant(label=label, method="lgr_loc_star", discretization=disc))
    return out


def stage_form_ratios(rows: list[dict[str, Any]], forms: Sequence[str]) -> list[dict[str, Any]]:
    """Per grid and solver: median and q95 of every form over the first form's."""
    by: dict[tuple[int, int, str], dict[str, dict[str, Any]]] = {}
    for r in rows:
        form = r.get("stage_form")
        if form is None or r["method"] == BASELINE[0]:
            continue
        by.setdefault((r["n_nodes"], r["n_intervals"], r["solver"]), {})[form] = r
    out = []
    ref = forms[0]
    for (n_nodes, n_int, solver), cells in sorted(by.items()):
        base = cells.get(ref)
        for form in forms[1:]:
            r = cells.get(form)
            ok = base and r and base["median_ms"] and r["median_ms"]
            out.append(
                {
                    "n_nodes": n_nodes,
                    "n_intervals": n_int,
                    "solver": solver,
                    "form": form,
                    "over": ref,
                    "ratio_median": r["median_ms"] / base["median_ms"] if ok else None,
                    "ratio_q95": r["q95_ms"] / base["q95_ms"] if ok else None,
                    "iterations": (base["iterations_mean"], r["iterations_mean"]) if ok else None,
                }
            )
    return out


def _use_tqdm() -> bool:
    return tqdm is not None and sys.stderr.isatty()


def _progress(iterable: Any, desc: str, enabled: bool, total: int | None = None) -> Any:
    """A tqdm bar on a terminal; otherwise the bare iterable (callers print one line)."""
    if enabled and _use_tqdm():
        return tqdm(
            iterable,
            desc=desc,
            total=total,
            file=sys.stderr,
            leave=True,
            mininterval=0.5,
            dynamic_ncols=True,
        )
    return iterable


@dataclass
class Replay:
    """What one combination measured (times in seconds)."""

    first: SolveResult
    wall: list[float]
    call: list[float]
    iterations: list[int]
    failures: int
    truncated: bool
    results: list[SolveResult]


def replay(
    solver: Solver,
    recording: Recording,
    reference: MovingReference,
    *,
    warmup: int,
    budget: float,
    keep_results: bool,
    desc: str,
    progress: bool,
) -> Replay:
    """Solve the recorded sequence: cold at k = 0, then warm-started k = 1 .. n-1.

    ``warmup`` untimed solves along k = 1 .. warmup follow the cold solve (stopped after
    10 s). The timed loop stops once it has spent ``budget`` seconds (``budget <= 0``: no
    limit).
    """
    X, T = recording.states, recording.times
    n = X.shape[0]
    first = solver.solve(X[0], recording.reference_at(reference, 0), t0=float(T[0]))
    # warm-up: not recorded
    start, prev = time.perf_counter(), first
    for k in range(1, min(warmup, n - 1) + 1):
        prev = solver.solve(
            X[k], recording.reference_at(reference, k), t0=float(T[k]), warm_start=prev
        )
        if time.perf_counter() - start > 10.0:
            break
    # timed pass over the same sequence as the recording, again from the cold solve (the
    # solvers are deterministic, so re-solving k = 0 would give the same result)
    prev = first
    wall: list[float] = []
    call: list[float] = []
    iters: list[int] = []
    results: list[SolveResult] = []
    failures = 0
    truncated = False
    start = time.perf_counter()
    for k in _progress(range(1, n), desc, progress, total=n - 1):
        ref = recording.reference_at(reference, k)
        c0 = time.perf_counter()
        result = solver.solve(X[k], ref, t0=float(T[k]), warm_start=prev)
        call.append(time.perf_counter() - c0)
        wall.append(result.wall_time)
        iters.append(result.iterations)
        failures += not result.success
        if keep_results:
            results.append(result)
        prev = result
        if budget > 0 and time.perf_counter() - start > budget and k < n - 1:
            truncated = True
            break
    return Replay(
        first=first,
        wall=wall,
        call=call,
        iterations=iters,
        failures=failures,
        truncated=truncated,
        results=results,
    )


def raw_nlpsol_vs_adapter(
    solver: Solver, first: SolveResult, results: list[SolveResult], warmup: int
) -> dict[str, float]:
    """Time the bare CasADi ``nlpsol`` against the adapter on the same solves.

    The guesses are the adapter's own shifted guesses of a replay's previous results and
    the parameters its parameter vectors, so both do the same numerical work. Each solve
    is run both ways in turn (raw ``nlpsol`` with prebuilt ``DM`` arguments, then
    ``Solver.solve`` with that guess) so machine load hits both alike. Returns medians
    [ms] and the mean iterations of the raw calls.
    """
    fn = solver._fn  # diagnostic only: the adapter's CasADi function
    dt = solver.nlp.discretization.control_period
    prevs = [first, *results[:-1]]
    guesses = [solver.shifted_guess(prev, dt) for prev in prevs]
    args = [(ca.DM(g), ca.DM(r.p)) for g, r in zip(guesses, results, strict=True)]
    lbx, ubx, lbg, ubg = solver._lbx, solver._ubx, solver._lbg, solver._ubg
    for x0, p in args[:warmup]:
        fn(x0=x0, p=p, lbx=lbx, ubx=ubx, lbg=lbg, ubg=ubg)
    n = len(args)
    raw, wall, call, iters = np.empty(n), np.empty(n), np.empty(n), np.empty(n)
    bare = np.empty(n)
    perf = time.perf_counter
    for i, (x0, p) in enumerate(args):
        t0 = perf()
        fn(x0=x0, p=p, lbx=lbx, ubx=ubx, lbg=lbg, ubg=ubg)
        raw[i] = perf() - t0
        iters[i] = fn.stats().get("iter_count", -1)
        r = results[i]
        ref_x0 = r.p[: solver.nlp.problem.nx]
        t0 = perf()
        # the parameter vector is passed through unchanged: a constant (n_ref, nx)
        # reference reproduces it exactly
        res = solver.solve(ref_x0, _reference_rows(solver, r.p), warm_start=guesses[i])
        call[i] = perf() - t0
        wall[i] = res.wall_time
        bare[i] = res.solver_time
    return {
        "raw_median_ms": float(1e3 * np.median(raw)),
        "raw_q95_ms": float(1e3 * np.percentile(raw, 95)),
        "adapter_wall_median_ms": float(1e3 * np.median(wall)),
        "adapter_call_median_ms": float(1e3 * np.median(call)),
        "adapter_solver_median_ms": float(1e3 * np.median(bare)),
        "raw_iterations_mean": float(iters.mean()),
        # goal of issue 11: Solver.solve (timed from outside) <= 1.10 x the raw call; the
        # median of the per-solve ratios (each pair ran back to back, so load hits both)
        "solve_over_raw": float(np.median(call / raw)),
        # stricter: Solver.solve against its own CasADi call (Function.buffer(), no DM)
        "solve_over_solver_time": float(np.median(call / bare)),
    }


def _reference_rows(solver: Solver, p: np.ndarray) -> np.ndarray:
    """The ``(n_ref, nx)`` reference block of a parameter vector (see ``Nlp.parameters``)."""
    nlp = solver.nlp
    nx = nlp.problem.nx
    start = nx + nlp.n_intervals
    return p[start : start + nlp.n_ref * nx].reshape(nlp.n_ref, nx)


def bench_combination(
    setup: ModelSetup,
    variant: Variant,
    solver_name: str,
    options: SolverOptions,
    recording: Recording,
    reference: MovingReference,
    *,
    warmup: int,
    budget: float,
    keep_results: bool,
    progress: bool,
) -> tuple[dict[str, Any], Any]:
    """Build and replay one combination; an exception becomes the row's ``error``."""
    row: dict[str, Any] = {
        "method": variant.label,
        "solver": solver_name,
        "base_method": variant.method,
        "n_intervals": variant.discretization.n_intervals,
        "n_nodes": variant.discretization.n_nodes or get_method(variant.method).default_nodes,
        "stage_form": variant.discretization.stage_form,
        "n_x": None,
        "n_g": None,
        "n_solves": 0,
        "build_s": None,
        "first_ms": None,
        "first_success": None,
        "median_ms": None,
        "q95_ms": None,
        "max_ms": None,
        "call_median_ms": None,
        "iterations_mean": None,
        "failures": None,
        "truncated": False,
        "ratio_median": None,
        "ratio_q95": None,
        "error": None,
    }
    desc = f"{variant.label}/{solver_name}"
    try:
        t0 = time.perf_counter()
        nlp = transcribe(setup.problem, variant.discretization)
        row["n_x"], row["n_g"] = nlp.n_x, nlp.n_g
        solver = make_solver(nlp, solver_name, options)
        row["build_s"] = time.perf_counter() - t0
        rep = replay(
            solver,
            recording,
            reference,
            warmup=warmup,
            budget=budget,
            keep_results=keep_results,
            desc=desc,
            progress=progress,
        )
    except Exception as exc:  # robustness: report, keep going
        row["error"] = f"{type(exc).__name__}: {exc}".replace("\n", " ")
        if progress:
            print(f"{desc}: ERROR {row['error']}", file=sys.stderr)
        return row, None
    wall = 1e3 * np.asarray(rep.wall)
    row.update(
        n_solves=len(rep.wall),
        first_ms=1e3 * rep.first.wall_time,
        first_success=rep.first.success,
        median_ms=float(np.median(wall)),
        q95_ms=float(np.percentile(wall, 95)),
        max_ms=float(wall.max()),
        call_median_ms=float(1e3 * np.median(rep.call)),
        iterations_mean=float(np.mean(rep.iterations)),
        failures=rep.failures,
        truncated=rep.truncated,
    )
    if progress and not _use_tqdm():
        print(
            f"{desc}: median {row['median_ms']:.2f} ms, {row['n_solves']} solves, "
            f"{row['failures']} failures",
            file=sys.stderr,
            flush=True,
        )
    return row, (solver, rep)


# ------------------------------------------------------------------------------------------
# Output
# ------------------------------------------------------------------------------------------


def _fmt(value: Any, spec: str) -> str:
    if value is None:
        return "-"
    return format(value, spec)


_COLUMNS = (  # header, row key, format
    ("method", "method", "s"),
    ("solver", "solver", "s"),
    ("n_x", "n_x", "d"),
    ("n_g", "n_g", "d"),
    ("first_ms", "first_ms", ".2f"),
    ("median_ms", "median_ms", ".2f"),
    ("q95_ms", "q95_ms", ".2f"),
    ("max_ms", "max_ms", ".2f"),
    ("call_ms", "call_median_ms", ".2f"),
    ("iters", "iterations_mean", ".1f"),
    ("fail", "failures", "d"),
    ("n", "n_solves", "d"),
    ("r_med", "ratio_median", ".2f"),
    ("r_q95", "ratio_q95", ".2f"),
)


def format_table(rows: list[dict[str, Any]]) -> str:
    """Fixed-width table; a row with an error shows it after method and solver."""
    table = [[h for h, _, _ in _COLUMNS]]
    errors: list[str | None] = [None]
    for r in rows:
        if r["error"] is not None:
            table.append([r["method"], r["solver"]] + [""] * (len(_COLUMNS) - 2))
            errors.append(f"ERROR {r['error']}")
            continue
        cells = ["-" if r[key] is None else format(r[key], spec) for _, key, spec in _COLUMNS]
        cells[4] += "*" if r["first_success"] is False else ""
        cells[11] += "+" if r["truncated"] else ""
        table.append(cells)
        errors.append(None)
    widths = [
        max(len(row[i]) for row, e in zip(table, errors, strict=True) if e is None)
        for i in range(len(_COLUMNS))
    ]
    widths[0] = max(len(row[0]) for row in table)
    widths[1] = max(len(row[1]) for row in table)
    lines = []
    for row, err in zip(table, errors, strict=True):
        if err is not None:
            lines.append(f"{row[0]:<{widths[0]}}  {row[1]:<{widths[1]}}  {err}")
            continue
        left = [f"{c:<{w}}" for c, w in zip(row[:2], widths[:2], strict=True)]
        right = [f"{c:>{w}}" for c, w in zip(row[2:], widths[2:], strict=True)]
        lines.append("  ".join(left + right))
        if len(lines) == 1:
            lines.append("  ".join("-" * w for w in widths))
    return "\n".join(lines)


@contextlib.contextmanager
def stdout_to_stderr() -> Iterator[None]:
    """Send fd 1 (also C-level prints of solver plugins) to stderr, so ``--json`` is clean."""
    sys.stdout.flush()
    saved = os.dup(1)
    try:
        os.dup2(2, 1)
        yield
    finally:
        sys.stdout.flush()
        os.dup2(saved, 1)
        os.close(saved)


# ------------------------------------------------------------------------------------------
# CLI
# ------------------------------------------------------------------------------------------


def _parse(
    argv: Sequence[str] | None, setup: ModelSetup
) -> tuple[argparse.Namespace, list[Variant]]:
    parser = argparse.ArgumentParser(
        prog="bench_mpc.py",
        description=__doc__.split("\n\n")[0],
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--json", action="store_true", help="print only a JSON list of rows")
    parser.add_argument(
        "--solves", type=int, default=600, help="recorded closed-loop steps (default 600 = 60 s)"
    )
    parser.add_argument(
        "--methods",
        default=None,
        help="comma-separated methods or variant labels (default: all); a "
        "method name selects all its variants",
    )
    parser.add_argument(
        "--solvers",
        default=",".join(SOLVER_NAMES),
        help="comma-separated solvers (default fatrop,ipopt,sqp)",
    )
    parser.add_argument("--jit", action="store_true", help="SolverOptions(jit=True)")
    parser.add_argument("--max-iter", type=int, default=15, help="solver iteration limit")
    parser.add_argument(
        "--solver-defaults",
        action="store_true",
        help="the solvers' own tol/mu_init/bound_push instead of the real-time "
        "settings the closed loop uses (sim.ControllerConfig)",
    )
    parser.add_argument(
        "--warmup",
        type=int,
        default=20,
        help="untimed solves before timing each combination (default 20)",
    )
    parser.add_argument(
        "--budget",
        type=float,
        default=60.0,
        help="seconds of timed solving per combination before it is cut "
        "short (default 60; 0 = no limit)",
    )
    parser.add_argument(
        "--stage-forms",
        default=None,
        help="comma-separated Discretization.stage_form values, e.g. expanded,condensed: "
        "time LGR-LOC* on the --grid-nodes × --grid-intervals grids in each form instead "
        "of the variants, and print the ratios to the first form",
    )
    parser.add_argument(
        "--rootfinder",
        default=None,
        help="the condensed form's CasADi rootfinder plugin (newton, kinsol, fast_newton); "
        "default that of mpc.transcription.pseudospectral.ROOTFINDER",
    )
    parser.add_argument(
        "--rootfinder-linsol",
        default=None,
        help="its linear solver (csparse, qr, ...; not for fast_newton)",
    )
    parser.add_argument("--grid-nodes", default="1,2,3,4", help="N_l for --stage-forms")
    parser.add_argument("--grid-intervals", default="1,2,3,4,5", help="N_int for --stage-forms")
    args = parser.parse_args(argv)
    if args.solves < 2:
        parser.error(f"`--solves >= 2` must hold, but got {args.solves}.")
    args.form_list = None
    if args.stage_forms is not None:
        forms = [f.strip() for f in args.stage_forms.split(",") if f.strip()]
        bad = [f for f in forms if f not in Discretization.STAGE_FORMS]
        if bad or not forms:
            parser.error(
                f"unknown stage forms {bad or forms}; valid: "
                + ", ".join(Discretization.STAGE_FORMS)
            )
        if args.methods is not None:
            parser.error("--stage-forms times LGR-LOC* grids; it does not combine with --methods")
        try:
            nodes = [int(v) for v in args.grid_nodes.split(",")]
            intervals = [int(v) for v in args.grid_intervals.split(",")]
        except ValueError:
            parser.error("--grid-nodes and --grid-intervals take comma-separated integers")
        args.form_list = forms
        args.solver_list = _solvers(parser, args)
        _set_rootfinder(args.rootfinder, args.rootfinder_linsol)
        return args, stage_form_variants(setup, forms, nodes, intervals)
    all_variants = variants(setup)
    if args.methods is None:
        chosen = all_variants
    else:
        # labels such as lgr_loc_star[N_l=1,N_int=10] contain commas: split outside brackets
        names = [s.strip() for s in re.split(r",(?![^\[]*\])", args.methods) if s.strip()]
        valid = sorted(
            {v.method for v in all_variants}
            | {v.label for v in all_variants}
            | {a for v in all_variants for a in v.aliases}
        )
        bad = [n for n in names if n not in valid]
        if bad:
            parser.error(f"unknown methods {bad}; valid: {', '.join(valid)}")
        chosen = [v for v in all_variants if {v.label, v.method, *v.aliases} & set(names)]
    args.solver_list = _solvers(parser, args)
    return args, chosen


def _set_rootfinder(plugin: str | None, linsol: str | None) -> None:
    """Select the condensed form's interval solver for this process (a measurement knob)."""
    from ocptune.mpc.transcription import pseudospectral

    if plugin is not None:
        pseudospectral.ROOTFINDER = plugin
        if plugin == "fast_newton":  # takes no linear solver
            pseudospectral.ROOTFINDER_OPTIONS.pop("linear_solver", None)
        if plugin == "kinsol":  # its step tolerance has another name
            pseudospectral.ROOTFINDER_OPTIONS.pop("abstolStep", None)
    if linsol is not None:
        pseudospectral.ROOTFINDER_OPTIONS["linear_solver"] = linsol


def _solvers(parser: argparse.ArgumentParser, args: argparse.Namespace) -> list[str]:
    solvers = [s.strip() for s in args.solvers.split(",") if s.strip()]
    bad = [s for s in solvers if s not in SOLVER_NAMES]
    if bad:
        parser.error(f"unknown solvers {bad}; valid: {', '.join(SOLVER_NAMES)}")
    return solvers


def run(
    args: argparse.Namespace, setup: ModelSetup, chosen: list[Variant]
) -> tuple[list[dict[str, Any]], dict[str, Any]]:
    if args.solver_defaults:
        options = SolverOptions(max_iter=args.max_iter, jit=args.jit)
    else:  # what the closed loop uses for warm-started real-time solves
        options = dataclasses.replace(
            ControllerConfig().solver_options(), max_iter=args.max_iter, jit=args.jit
        )
    reference = MovingReference()
    t_start = time.perf_counter()
    recording = record(setup, reference, args.solves, options)
    combos = [(v, s) for v in chosen for s in args.solver_list]
    baseline_variant = next(v for v in variants(setup) if v.label == BASELINE[0])
    if (baseline_variant, BASELINE[1]) not in combos:
        combos.insert(0, (baseline_variant, BASELINE[1]))
    rows: list[dict[str, Any]] = []
    info: dict[str, Any] = {
        "recording_failures": recording.failures,
        "recording_tracking": recording.tracking(),
        "settings": f"tol {options.tol:g}, mu_init {options.mu_init}, bound_push "
        f"{options.bound_push}" + (" (solver defaults)" if args.solver_defaults else ""),
    }
    for variant, solver_name in combos:
        is_base = (variant.label, solver_name) == BASELINE
        row, extra = bench_combination(
            setup,
            variant,
            solver_name,
            options,
            recording,
            reference,
            warmup=args.warmup,
            budget=args.budget,
            keep_results=is_base and not args.json,
            progress=True,
        )
        rows.append(row)
        if is_base and extra is not None and not args.json:
            solver, rep = extra
            info.update(raw_nlpsol_vs_adapter(solver, rep.first, rep.results, args.warmup))
    base = next((r for r in rows if (r["method"], r["solver"]) == BASELINE), None)
    if base is not None and base["median_ms"]:
        for r in rows:
            if r["median_ms"] is not None:
                r["ratio_median"] = r["median_ms"] / base["median_ms"]
                r["ratio_q95"] = r["q95_ms"] / base["q95_ms"]
    if args.form_list:
        info["stage_form_ratios"] = stage_form_ratios(rows, args.form_list)
    info["total_s"] = time.perf_counter() - t_start
    return rows, info


def main(argv: Sequence[str] | None = None) -> int:
    setup = get_model("spacecraft")
    args, chosen = _parse(argv, setup)
    if args.json:
        with stdout_to_stderr():
            rows, info = run(args, setup, chosen)
        if args.form_list:
            print(json.dumps({"rows": rows, "stage_form_ratios": info["stage_form_ratios"]}))
        else:
            print(json.dumps(rows, indent=1))
        return 0
    rows, info = run(args, setup, chosen)
    print(
        f"# bench_mpc: spacecraft, {args.solves} recorded steps (Δt = "
        f"{setup.control_period} s), max_iter = {args.max_iter}, jit = {args.jit}, "
        f"warm-up {args.warmup}, budget {args.budget:g} s; {info['settings']}"
    )
    print(
        f"# casadi {ca.CasadiMeta.version()}, numpy {np.__version__}, Python "
        f"{platform.python_version()}, {os.cpu_count()} CPUs"
    )
    tr = info["recording_tracking"]
    tracking = (
        f"; error at t = {tr['transient_s']:g} s {tr['position_mm_at']:.1f} mm / "
        f"{tr['attitude_deg_at']:.2f}°, after it median {tr['position_mm_median_after']:.1f} mm "
        f"/ {tr['attitude_deg_median_after']:.2g}° (position at most "
        f"{tr['position_mm_max_after']:.1f} mm)"
        if tr
        else ""
    )
    print(
        f"# recording: baseline ms_euler/fatrop failures {info['recording_failures']}/"
        f"{args.solves}{tracking}"
    )
    print(format_table(rows))
    print(
        "# times: SolveResult.wall_time (the whole Solver.solve) over warm-started solves "
        "k = 1..n-1; call_ms: the same call timed from outside; '*' cold first solve failed; "
        "'+' cut short by --budget"
    )
    if "raw_median_ms" in info:
        print(
            f"ms_euler/fatrop raw nlpsol: median {info['raw_median_ms']:.2f} ms "
            f"(q95 {info['raw_q95_ms']:.2f} ms, iterations mean "
            f"{info['raw_iterations_mean']:.1f}); Solver.solve interleaved with it on the same "
            f"solves: SolveResult.wall_time median {info['adapter_wall_median_ms']:.2f} ms, "
            f"timed from outside {info['adapter_call_median_ms']:.2f} ms"
        )
        ratio = info["solve_over_raw"]
        print(
            f"# goal Solver.solve / raw nlpsol <= 1.10 (median of per-solve ratios, timed from "
            f"outside): {ratio:.3f} -> {'met' if ratio <= 1.10 else 'NOT met'}; Solver.solve / "
            f"its own CasADi call (SolveResult.solver_time, Function.buffer()): "
            f"{info['solve_over_solver_time']:.3f} (buffer call median "
            f"{info['adapter_solver_median_ms']:.3f} ms)"
        )
    if args.form_list:
        print(format_ratios(info["stage_form_ratios"]))
    print(f"# total {info['total_s']:.0f} s")
    return 0


def format_ratios(ratios: list[dict[str, Any]]) -> str:
    """The ``--stage-forms`` ratios as a table, one line per grid, solver and form."""
    lines = ["N_l  N_int  solver  form / over            r_median  r_q95  iterations"]
    for r in ratios:
        it = r["iterations"]
        lines.append(
            f"{r['n_nodes']:>3}  {r['n_intervals']:>5}  {r['solver']:<6}  "
            f"{r['form'] + ' / ' + r['over']:<22}  {_fmt(r['ratio_median'], '8.2f')}  "
            f"{_fmt(r['ratio_q95'], '5.2f')}  "
            + ("-" if it is None else f"{it[0]:.1f} / {it[1]:.1f}")
        )
    return "\n".join(lines)


if __name__ == "__main__":
    sys.exit(main())
