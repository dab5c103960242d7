"""The measurements behind ARCHITECTURE.md's design decisions, on today's code.

Run from the repository root, ``python bench/decisions.py SUBCOMMAND [options] [--json]``.
Each subcommand measures a decision and the alternative it was taken against in the same
run, so the comparison does not depend on how loaded the (shared, noisy) machine is at
the moment: timed solves of the two sides are interleaved one by one on the same states,
or closed loops alternate ``--repeat`` times. Times are medians and 95 % quantiles [ms] of
``SolveResult.wall_time`` (the whole ``Solver.solve`` call) unless a line says otherwise.

subcommands:
  structure  FATROP on the ms_euler baseline NLP of get_model("spacecraft") with and
             without its stage structure (structure_detection "auto" vs "none"), on the
             warm-started solves of bench_mpc.py's recorded sequence
  weights    steady tracking offset on the 120 s oos_tracking baseline (RK4 plant) with the
             chosen SPACECRAFT_Q/R and with an alternative weighting (default: R ten times
             larger), both through mpc.models.registry.spacecraft_ocp
  settings   the real-time solver settings of sim.ControllerConfig against the solvers'
             defaults (SolverOptions: tol 1e-6, no mu_init/bound_push) on the 120 s
             oos_tracking baseline: iteration-cap hits, mean iterations, solve time
  buffer     the adapter's casadi Function.buffer() call (numpy arrays bound once) against
             calling its nlpsol with DM arguments, on the same guesses and parameters of
             the baseline replay of bench_mpc.py's sequence
  n1         LGR-LOC* with N_l = 1 against ms_euler on the same grid (the baseline's 10
             intervals and MS* (0, 0.6, 2.1, 4.6) s) on the recorded oos_tracking baseline
             states: median and q95 ratios (wall and CPU clock)
  jit        the compiler flags of compiled NLPs (mpc._jit.JIT_FLAGS): gcc's time for
             -O0/-O1/-O2 on the ms_euler baseline NLP and LGR-LOC* N_l = 2 of
             get_model("spacecraft") (FATROP, fresh cache), and their bare solver call
             against the uncompiled one on bench_mpc.py's recorded sequence, interleaved
  clock      J1's clock (tuner.spec.CLOCKS): J1 of three fixed candidates on the OOS
             scenarios (30 s, FMU plant) over --repeat closed loops each, on the CPU clock
             and on the calibrated one (each solve's CPU time over a fixed baseline solve
             run beside it), and how far each spreads over the loops ((max - min) /
             median); the CPU clock both from the calibrated loops themselves and from
             plain loops alternating with them, and what the calibration costs in wall time;
             --every K,...: also the calibration solved at every K-th step only (the steps
             between hold the last one), a cheaper calibration
  all        every subcommand with its defaults, in this order

Progress goes to stderr; stdout carries the results only (with ``--json``: one JSON object,
subcommand -> figures).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from collections.abc import Callable, Sequence
from typing import Any

import casadi as ca
import numpy as np

# bench_mpc.py lies beside this file (sys.path[0] when run as a script)
from bench_mpc import BASELINE, MovingReference, record, replay, stdout_to_stderr

from ocptune.mpc import Solver, SolveResult, SolverOptions, make_solver, transcribe
from ocptune.mpc.models.registry import SPACECRAFT_Q, SPACECRAFT_R, get_model, spacecraft_ocp
from ocptune.sim.runner import ClosedLoopResult, simulate
from ocptune.sim.scenario import ControllerConfig, Scenario
from ocptune.sim.scenarios import get_scenario

MS_STAR = (0.0, 0.6, 2.1, 4.6)  # the seed's MS* grid [s] (5.4)


# ------------------------------------------------------------------------------------------
# shared pieces
# ------------------------------------------------------------------------------------------


def _log(msg: str) -> None:
    print(f"decisions: {msg}", file=sys.stderr, flush=True)


def _q(values: Sequence[float], scale: float = 1e3) -> dict[str, float]:
    """Median and 95 % quantile of ``values`` [s], in ms."""
    a = scale * np.asarray(values, dtype=float)
    return {"median_ms": float(np.median(a)), "q95_ms": float(np.percentile(a, 95))}


def realtime_options() -> SolverOptions:
    """The solver options the closed loop uses (``sim.ControllerConfig``'s defaults)."""
    return ControllerConfig().solver_options()


@dataclasses.dataclass(frozen=True)
class Step:
    """One measured state to solve from: ``solver.solve(x, reference, t0=t0, ...)``."""

    x: np.ndarray  # (nx,)
    reference: Any  # callable of absolute times or rows
    t0: float  # [s]
    stage_params: Any = None


def interleaved(solvers: Sequence[Solver], steps: Sequence[Step], desc: str) -> list[dict]:
    """Solve ``steps`` with every solver in turn, each warm-started from its own last usable
    result (shifted by the time since), as the closed loop does.

    The first step is a cold solve and is not timed. Returns per solver the wall and CPU
    times [s], iterations, success flags and first inputs of steps 1 .. n-1.
    """
    out: list[dict[str, list[Any]]] = [
        {"wall": [], "cpu": [], "solver": [], "iterations": [], "success": [], "u0": []}
        for _ in solvers
    ]
    last: list[tuple[float, SolveResult] | None] = [None] * len(solvers)
    t_start = time.perf_counter()
    for k, step in enumerate(steps):
        for i, solver in enumerate(solvers):
            prev = last[i]
            warm, shift = (None, None) if prev is None else (prev[1], step.t0 - prev[0])
            res = solver.solve(
                step.x,
                step.reference,
                stage_params=step.stage_params,
                t0=step.t0,
                warm_start=warm,
                shift=shift,
            )
            if np.all(np.isfinite(res.x)) and (res.success or res.iteration_limit):
                last[i] = (step.t0, res)
            if k == 0:
                continue
            rec = out[i]
            rec["wall"].append(res.wall_time)
            rec["cpu"].append(res.cpu_time)
            rec["solver"].append(res.solver_time)
            rec["iterations"].append(res.iterations)
            rec["success"].append(res.success)
            rec["u0"].append(res.u0)
        if k and k % 100 == 0:
            _log(f"{desc}: {k}/{len(steps)} steps, {time.perf_counter() - t_start:.0f} s")
    return out


def spacecraft_steps(n: int) -> list[Step]:
    """bench_mpc.py's sequence: the baseline MPC closing the loop on its RK4 plant from a
    state away from the moving reference, ``n`` measured states (Δt = 0.1 s)."""
    setup = get_model("spacecraft")
    reference = MovingReference()
    rec = record(setup, reference, n, realtime_options())
    return [
        Step(x=rec.states[k], reference=rec.reference_at(reference, k), t0=float(rec.times[k]))
        for k in range(n)
    ]


def scenario_steps(scenario: Scenario, run: ClosedLoopResult) -> list[Step]:
    """The measured states of a closed loop of ``scenario`` with its reference as the
    runner passes it (adjusted to each measured state) and its stage parameters."""
    rec = run.runs[0]
    fn, adjust = scenario.reference, scenario.adjust_reference
    steps = []
    for k in range(rec.t.size):
        x = rec.x[k]
        ref: Any = fn
        if adjust is not None:

            def ref(times: np.ndarray, x_meas: np.ndarray = x) -> np.ndarray:
                return adjust(x_meas, fn(times))

        steps.append(
            Step(x=x, reference=ref, t0=float(rec.t[k]), stage_params=scenario.stage_params)
        )
    return steps


def _build(scenario: Scenario, config: ControllerConfig) -> Solver:
    nlp = transcribe(scenario.problem, config.discretization(scenario))
    return make_solver(nlp, config.solver, config.solver_options())


def _ratio(a: float, b: float) -> float:
    return a / b if b else float("nan")


# ------------------------------------------------------------------------------------------
# structure
# ------------------------------------------------------------------------------------------


def cmd_structure(args: argparse.Namespace) -> tuple[dict[str, Any], list[str]]:
    setup = get_model("spacecraft")
    nlp = transcribe(setup.problem, setup.discretization(BASELINE[0]))
    options = realtime_options()
    with_structure = make_solver(nlp, "fatrop", options)
    # the same NLP declaring no structure: the adapter passes structure_detection="none"
    without = make_solver(dataclasses.replace(nlp, structure=None), "fatrop", options)
    steps = spacecraft_steps(args.solves)
    _log(f"structure: {len(steps) - 1} interleaved solves with and without the structure")
    a, b = interleaved([with_structure, without], steps, "structure")
    det = with_structure.detected_structure
    fig: dict[str, Any] = {
        "n_x": nlp.n_x,
        "n_g": nlp.n_g,
        "solves": len(a["wall"]),
        "detected_N": None if det is None else det.N,
        "with": {**_q(a["wall"]), "iterations_mean": float(np.mean(a["iterations"]))},
        "without": {**_q(b["wall"]), "iterations_mean": float(np.mean(b["iterations"]))},
    }
    fig["ratio_median"] = _ratio(fig["without"]["median_ms"], fig["with"]["median_ms"])
    fig["ratio_q95"] = _ratio(fig["without"]["q95_ms"], fig["with"]["q95_ms"])
    w, o = fig["with"], fig["without"]
    lines = [
        f"structure: ms_euler/fatrop, get_model('spacecraft') (n_x {nlp.n_x}, n_g {nlp.n_g}), "
        f"{fig['solves']} warm-started solves of the bench_mpc sequence, interleaved",
        f"  structure_detection auto (N = {fig['detected_N']} detected): median "
        f"{w['median_ms']:.2f} ms, q95 {w['q95_ms']:.2f} ms, iterations {w['iterations_mean']:.1f}",
        f"  structure_detection none:                  median {o['median_ms']:.2f} ms, q95 "
        f"{o['q95_ms']:.2f} ms, iterations {o['iterations_mean']:.1f}",
        f"  without / with: median {fig['ratio_median']:.0f}x, q95 {fig['ratio_q95']:.0f}x",
    ]
    return fig, lines


# ------------------------------------------------------------------------------------------
# weights
# ------------------------------------------------------------------------------------------


def _offsets(run: ClosedLoopResult, t_from: float) -> dict[str, float]:
    rec = run.runs[0]
    steady = rec.t >= t_from
    pos = 1e3 * rec.signals["position_error_m"][steady]
    att = rec.signals["attitude_error_deg"][steady]
    return {
        "position_mm_median": float(np.median(pos)),
        "position_mm_max": float(np.max(pos)),
        "attitude_deg_median": float(np.median(att)),
        "attitude_deg_max": float(np.max(att)),
        "failures": run.fallbacks,
    }


def cmd_weights(args: argparse.Namespace) -> tuple[dict[str, Any], list[str]]:
    scenario = get_scenario("oos_tracking", plant=args.plant)
    problem = scenario.problem

    def with_weights(Q: np.ndarray, R: np.ndarray) -> Scenario:
        # as sim.scenarios.oos builds it: spacecraft_ocp with the FoV path constraint
        return dataclasses.replace(
            scenario,
            problem=spacecraft_ocp(
                scenario.model,
                Q=Q,
                R=R,
                path_constraints=problem.path_constraints,
                n_stage_params=problem.n_stage_params,
            ),
        )

    chosen = with_weights(SPACECRAFT_Q, SPACECRAFT_R)
    if not (
        np.array_equal(chosen.problem.Q, problem.Q) and np.array_equal(chosen.problem.P, problem.P)
    ):
        raise RuntimeError(
            "spacecraft_ocp no longer builds the oos_tracking OCP; update cmd_weights"
        )
    alt = with_weights(args.q_scale * SPACECRAFT_Q, args.r_scale * SPACECRAFT_R)
    sim_time = min(args.sim_time, scenario.duration)
    t_from = args.steady_from if args.steady_from is not None else sim_time / 2
    figs: dict[str, Any] = {
        "sim_time_s": sim_time,
        "steady_from_s": t_from,
        "plant": args.plant,
        "alternative_is": f"Q x {args.q_scale:g}, R x {args.r_scale:g}",
    }
    for label, sc in (("chosen", chosen), ("alternative", alt)):
        _log(f"weights: {label} weights, {sim_time:g} s closed loop")
        figs[label] = _offsets(simulate(sc, ControllerConfig(), sim_time=sim_time), t_from)
    lines = [
        f"weights: oos_tracking baseline (ms_euler/fatrop), {args.plant} plant, {sim_time:g} s; "
        f"tracking error for t >= {t_from:g} s, median (max)",
        *(
            f"  {label:<26s} position {f['position_mm_median']:.2f} ({f['position_mm_max']:.2f}) "
            f"mm, attitude {f['attitude_deg_median']:.2g} ({f['attitude_deg_max']:.2g}) deg, "
            f"failed solves {f['failures']}"
            for label, f in (
                ("chosen SPACECRAFT_Q/R", figs["chosen"]),
                (f"alternative {figs['alternative_is']}", figs["alternative"]),
            )
        ),
    ]
    return figs, lines


# ------------------------------------------------------------------------------------------
# settings
# ------------------------------------------------------------------------------------------


def _loop_figures(run: ClosedLoopResult) -> dict[str, Any]:
    s = run.summary()
    return {
        "solves": s["n_steps"],
        "not_converged": s["not_converged"],
        "iteration_limit": s["iteration_limit"],
        "failures": s["fallbacks"],
        "iterations_mean": s["iterations_mean"],
        "median_ms": 1e3 * s["solve_time"]["median_s"],
        "q95_ms": 1e3 * s["solve_time"]["q95_s"],
    }


def cmd_settings(args: argparse.Namespace) -> tuple[dict[str, Any], list[str]]:
    scenario = get_scenario("oos_tracking", plant=args.plant)
    sim_time = min(args.sim_time, scenario.duration)
    realtime = ControllerConfig()
    plain = SolverOptions(max_iter=realtime.max_iter)
    defaults = dataclasses.replace(
        realtime, tol=plain.tol, mu_init=plain.mu_init, bound_push=plain.bound_push
    )
    runs: dict[str, list[dict[str, Any]]] = {"realtime": [], "defaults": []}
    for r in range(args.repeat):
        for label, cfg in (("realtime", realtime), ("defaults", defaults)):
            _log(f"settings: {label}, run {r + 1}/{args.repeat}, {sim_time:g} s closed loop")
            runs[label].append(_loop_figures(simulate(scenario, cfg, sim_time=sim_time)))
    figs: dict[str, Any] = {"sim_time_s": sim_time, "plant": args.plant, "repeat": args.repeat}
    for label, cfg in (("realtime", realtime), ("defaults", defaults)):
        first = runs[label][0]  # iterations and outcomes are deterministic; times are not
        figs[label] = {
            **{k: first[k] for k in ("solves", "not_converged", "iteration_limit", "failures")},
            "iterations_mean": first["iterations_mean"],
            "median_ms": float(np.median([r["median_ms"] for r in runs[label]])),
            "q95_ms": float(np.median([r["q95_ms"] for r in runs[label]])),
            "tol": cfg.tol,
            "mu_init": cfg.mu_init,
            "bound_push": cfg.bound_push,
        }
    pairs = list(zip(runs["defaults"], runs["realtime"], strict=True))
    figs["ratio_median"] = float(np.median([d["median_ms"] / r["median_ms"] for d, r in pairs]))
    figs["ratio_q95"] = float(np.median([d["q95_ms"] / r["q95_ms"] for d, r in pairs]))
    lines = [
        f"settings: oos_tracking baseline (ms_euler/fatrop, max_iter {realtime.max_iter}), "
        f"{args.plant} plant, {sim_time:g} s; times: median of {args.repeat} alternating runs"
    ]
    for label, name in (("realtime", "real-time"), ("defaults", "solver defaults")):
        f = figs[label]
        lines.append(
            f"  {name:15s} (tol {f['tol']:g}, mu_init {f['mu_init']}, bound_push "
            f"{f['bound_push']}): {f['not_converged']} of {f['solves']} solves not converged "
            f"({f['iteration_limit']} at the iteration cap with a usable iterate, "
            f"{f['failures']} failed), iterations {f['iterations_mean']:.2f}, median "
            f"{f['median_ms']:.2f} ms, q95 {f['q95_ms']:.2f} ms"
        )
    lines.append(
        f"  defaults / real-time: median {figs['ratio_median']:.2f}x, q95 {figs['ratio_q95']:.2f}x"
    )
    return figs, lines


# ------------------------------------------------------------------------------------------
# buffer
# ------------------------------------------------------------------------------------------


def cmd_buffer(args: argparse.Namespace) -> tuple[dict[str, Any], list[str]]:
    setup = get_model("spacecraft")
    reference = MovingReference()
    options = realtime_options()
    recording = record(setup, reference, args.solves, options)
    solver = make_solver(
        transcribe(setup.problem, setup.discretization(BASELINE[0])), "fatrop", options
    )
    rep = replay(
        solver,
        recording,
        reference,
        warmup=0,
        budget=0,
        keep_results=True,
        desc="buffer: baseline replay",
        progress=True,
    )
    dt = solver.nlp.discretization.control_period
    prevs = [rep.first, *rep.results[:-1]]
    guesses = [solver.shifted_guess(prev, dt) for prev in prevs]
    params = [r.p for r in rep.results]
    # diagnostic access to the adapter's CasADi function and its bound buffers
    fn, buf = solver._fn, solver._buffers
    lbx, ubx, lbg, ubg = solver._lbx, solver._ubx, solver._lbg, solver._ubg

    def via_buffer(g: np.ndarray, p: np.ndarray) -> tuple[np.ndarray, int]:
        np.copyto(buf.x0, g)
        np.copyto(buf.p, p)
        buf.evaluate()
        stats = buf.stats()
        x = buf.x.copy()
        buf.g.copy(), buf.lam_g.copy(), buf.lam_x.copy()
        return x, int(stats["iter_count"])

    def via_dm(g: np.ndarray, p: np.ndarray) -> tuple[np.ndarray, int]:
        res = fn(x0=ca.DM(g), p=ca.DM(p), lbx=lbx, ubx=ubx, lbg=lbg, ubg=ubg)
        stats = fn.stats()
        x = np.asarray(res["x"]).ravel()
        np.asarray(res["g"]).ravel(), np.asarray(res["lam_g"]).ravel()
        np.asarray(res["lam_x"]).ravel(), float(res["f"])
        return x, int(stats["iter_count"])

    calls: list[Callable[[np.ndarray, np.ndarray], tuple[np.ndarray, int]]] = [via_buffer, via_dm]
    times: list[list[float]] = [[], []]
    iters: list[list[int]] = [[], []]
    xs: list[list[np.ndarray]] = [[], []]
    _log(f"buffer: {len(params)} solves, each both ways in turn")
    perf = time.perf_counter
    for g, p in zip(guesses, params, strict=True):
        for i, call in enumerate(calls):
            t0 = perf()
            x, it = call(g, p)
            times[i].append(perf() - t0)
            iters[i].append(it)
            xs[i].append(x)
    diff = max(float(np.max(np.abs(a - b))) for a, b in zip(xs[0], xs[1], strict=True))
    figs: dict[str, Any] = {
        "solves": len(params),
        "buffer": {**_q(times[0]), "iterations_mean": float(np.mean(iters[0]))},
        "dm": {**_q(times[1]), "iterations_mean": float(np.mean(iters[1]))},
        "max_abs_x_difference": diff,
        "solve_call_median_ms": _q([r.wall_time for r in rep.results])["median_ms"],
    }
    figs["ratio_median"] = _ratio(figs["dm"]["median_ms"], figs["buffer"]["median_ms"])
    figs["saved_median_ms"] = figs["dm"]["median_ms"] - figs["buffer"]["median_ms"]
    b, d = figs["buffer"], figs["dm"]
    lines = [
        f"buffer: ms_euler/fatrop, get_model('spacecraft'), {figs['solves']} solves of the "
        "bench_mpc sequence (the adapter's own guesses and parameters), both ways in turn",
        f"  Function.buffer(), numpy in and out: median {b['median_ms']:.3f} ms, q95 "
        f"{b['q95_ms']:.3f} ms, iterations {b['iterations_mean']:.2f}",
        f"  nlpsol with DM arguments and results: median {d['median_ms']:.3f} ms, q95 "
        f"{d['q95_ms']:.3f} ms, iterations {d['iterations_mean']:.2f}",
        f"  DM / buffer: median {figs['ratio_median']:.2f}x ({1e3 * figs['saved_median_ms']:.0f} "
        f"µs per call); max |Δx| {diff:.1e}; whole Solver.solve median "
        f"{figs['solve_call_median_ms']:.3f} ms",
    ]
    return figs, lines


# ------------------------------------------------------------------------------------------
# n1
# ------------------------------------------------------------------------------------------


def _form(solver: Solver, rec: dict[str, list[Any]]) -> dict[str, Any]:
    return {
        "n_x": solver.nlp.n_x,
        **_q(rec["wall"]),
        "cpu_q95_ms": _q(rec["cpu"])["q95_ms"],
        "not_converged": int(np.sum(~np.asarray(rec["success"]))),
    }


def cmd_n1(args: argparse.Namespace) -> tuple[dict[str, Any], list[str]]:
    scenario = get_scenario("oos_tracking", plant=args.plant)
    sim_time = min(args.sim_time, scenario.duration)
    _log(f"n1: recording the oos_tracking baseline, {sim_time:g} s")
    steps = scenario_steps(scenario, simulate(scenario, ControllerConfig(), sim_time=sim_time))
    baseline_grid = tuple(float(b) for b in ControllerConfig().discretization(scenario).borders)
    figs: dict[str, Any] = {"sim_time_s": sim_time, "plant": args.plant, "grids": []}
    lines = [
        f"n1: oos_tracking baseline states ({args.plant} plant, {sim_time:g} s, "
        f"{len(steps) - 1} warm-started solves per form, interleaved), FATROP, real-time settings"
    ]
    for grid in (baseline_grid, MS_STAR):
        ms = ControllerConfig(method="ms_euler", borders=grid)
        star = ControllerConfig(method="lgr_loc_star", n_nodes=1, borders=grid)
        solvers = [_build(scenario, ms), _build(scenario, star)]
        _log(f"n1: grid with {len(grid) - 1} intervals")
        a, b = interleaved(solvers, steps, f"n1 {len(grid) - 1} intervals")
        du = np.max(np.abs(np.asarray(a["u0"]) - np.asarray(b["u0"])), axis=1)
        row: dict[str, Any] = {
            "borders": list(grid),
            "ms_euler": _form(solvers[0], a),
            "lgr_loc_star_n1": _form(solvers[1], b),
            "abs_u0_difference_median": float(np.median(du)),
            "abs_u0_difference_max": float(np.max(du)),
        }
        m, s = row["ms_euler"], row["lgr_loc_star_n1"]
        row["ratio_median"] = _ratio(s["median_ms"], m["median_ms"])
        row["ratio_q95"] = _ratio(s["q95_ms"], m["q95_ms"])
        row["ratio_cpu_q95"] = _ratio(s["cpu_q95_ms"], m["cpu_q95_ms"])
        figs["grids"].append(row)
        label = "baseline 10 x 0.1 s" if grid == baseline_grid else f"MS* {grid}"
        lines.append(
            f"  {label}: ms_euler (n_x {m['n_x']}) median {m['median_ms']:.2f} q95 "
            f"{m['q95_ms']:.2f} ms; lgr_loc_star N_l=1 (n_x {s['n_x']}) median "
            f"{s['median_ms']:.2f} q95 {s['q95_ms']:.2f} ms; ratio median "
            f"{row['ratio_median']:.2f}x, q95 {row['ratio_q95']:.2f}x (CPU q95 "
            f"{row['ratio_cpu_q95']:.2f}x); not converged {m['not_converged']} / "
            f"{s['not_converged']}; |Δu0| median {np.median(du):.1e}, max {np.max(du):.1e}"
        )
    return figs, lines


# ------------------------------------------------------------------------------------------
# jit
# ------------------------------------------------------------------------------------------

_JIT_LEVELS = ("-O0", "-O1", "-O2")


def cmd_jit(args: argparse.Namespace) -> tuple[dict[str, Any], list[str]]:
    import tempfile

    from ocptune.mpc import _jit

    setup = get_model("spacecraft")
    steps = spacecraft_steps(args.solves)
    base = realtime_options()
    default_flags = _jit.JIT_FLAGS
    figs: dict[str, Any] = {"solves": args.solves, "flags": list(default_flags), "methods": {}}
    lines = [
        f"jit: spacecraft, FATROP, real-time settings, {args.solves - 1} warm-started solves "
        "per variant interleaved; compile = gcc in a fresh cache; ratio = median bare "
        "solver call / uncompiled"
    ]
    for method in ("ms_euler", "lgr_loc_star"):
        nlp = transcribe(setup.problem, setup.discretization(method))
        solvers = [make_solver(nlp, "fatrop", dataclasses.replace(base, jit=False))]
        compile_s = []
        with tempfile.TemporaryDirectory() as cache:
            try:
                for level in _JIT_LEVELS:
                    _jit.JIT_FLAGS = (level, *default_flags[1:])
                    opts = dataclasses.replace(base, jit=True, cache_dir=cache)
                    solvers.append(make_solver(nlp, "fatrop", opts))
                    compile_s.append(solvers[-1].build_info.compile_time)
                    _log(f"jit: {method} {level} compiled in {compile_s[-1]:.1f} s")
            finally:
                _jit.JIT_FLAGS = default_flags
            runs = interleaved(solvers, steps, f"jit {method}")
        medians = [float(np.median(r["solver"])) for r in runs]  # the bare solver call
        row = {
            "n_x": nlp.n_x,
            "uncompiled_median_ms": 1e3 * medians[0],
            **{
                level: {
                    "compile_s": compile_s[i],
                    "median_ms": 1e3 * medians[i + 1],
                    "ratio": _ratio(medians[i + 1], medians[0]),
                    "same_iterations": runs[i + 1]["iterations"] == runs[0]["iterations"],
                }
                for i, level in enumerate(_JIT_LEVELS)
            },
        }
        figs["methods"][method] = row
        lines.append(
            f"  {method} (n_x {nlp.n_x}): uncompiled median {row['uncompiled_median_ms']:.3f} ms; "
            + "; ".join(
                f"{lv} {row[lv]['ratio']:.2f}x (compile {row[lv]['compile_s']:.1f} s)"
                for lv in _JIT_LEVELS
            )
        )
    return figs, lines


def cmd_calls(args: argparse.Namespace) -> tuple[dict[str, Any], list[str]]:
    import tempfile

    from ocptune.mpc import Discretization
    from ocptune.mpc.transcription._builder import dynamics_as_calls

    T, n = 0.3, 29  # the survey's configuration 0330
    dt = T / n
    sc = dataclasses.replace(get_scenario("pendulum3"), control_period=dt)
    sc = dataclasses.replace(sc, initial_states=sc.initial_states[:1])
    base = realtime_options()
    figs: dict[str, Any] = {"horizon_s": T, "steps": n, "solves": args.solves, "methods": {}}
    lines = [
        f"calls: pendulum3, T = {T} s in {n} steps (survey 0330), FATROP, real-time settings, "
        f"{args.solves - 1} warm-started solves of one closed loop interleaved; ratio = "
        "median bare solver call / inlined uncompiled (what jit='auto' ran before)"
    ]
    for method in ("ms_euler", "ms_rk4"):
        disc = Discretization.uniform(method, horizon=T, n_intervals=n, control_period=dt)
        nlp = transcribe(sc.problem, disc)
        with dynamics_as_calls():
            calls_nlp = transcribe(sc.problem, disc)
        config = ControllerConfig(method=method, borders=disc.borders, jit=False)
        run = simulate(sc, config, sim_time=(args.solves + 1) * dt)
        steps = scenario_steps(sc, run)[: args.solves]
        with tempfile.TemporaryDirectory() as cache:
            t0 = time.perf_counter()
            auto = make_solver(
                nlp, "fatrop", dataclasses.replace(base, jit="auto", cache_dir=cache)
            )
            build_s = time.perf_counter() - t0
            solvers = [
                make_solver(nlp, "fatrop", dataclasses.replace(base, jit=False)),
                make_solver(calls_nlp, "fatrop", dataclasses.replace(base, jit=False)),
                auto,
            ]
            runs = interleaved(solvers, steps, f"calls {method}")
        med = [float(np.median(r["solver"])) for r in runs]
        info = auto.build_info
        row = {
            "inlined_bytes": info.inlined_bytes,
            "auto_compiled": info.compiled,
            "auto_dynamics_calls": info.dynamics_calls,
            "auto_build_s": build_s,
            "inlined_uncompiled_median_ms": 1e3 * med[0],
            "calls_uncompiled_median_ms": 1e3 * med[1],
            "calls_compiled_median_ms": 1e3 * med[2],
            "calls_uncompiled_ratio": _ratio(med[1], med[0]),
            "calls_compiled_ratio": _ratio(med[2], med[0]),
            "same_iterations": runs[2]["iterations"] == runs[0]["iterations"],
        }
        figs["methods"][method] = row
        lines.append(
            f"  {method}: inlined {info.inlined_bytes / 1e6:.0f} MB of C, uncompiled median "
            f"{row['inlined_uncompiled_median_ms']:.1f} ms; as calls uncompiled "
            f"{row['calls_uncompiled_ratio']:.2f}x, compiled by jit='auto' "
            f"{row['calls_compiled_ratio']:.2f}x (build {build_s:.0f} s, same iterations: "
            f"{row['same_iterations']})"
        )
    return figs, lines


#: the clock subcommand's candidates: (label, N_l, interval lengths [s])
CLOCK_CANDIDATES = (
    ("N_l=2, 3 intervals", 2, (0.6, 1.5, 2.5)),
    ("MS* (N_l=1)", 1, (0.6, 1.5, 2.5)),
    ("N_l=2, 5 intervals", 2, (0.3, 0.5, 1.0, 1.5, 2.0)),
)


def _spread(values: Sequence[float]) -> float:
    v = np.asarray(values, dtype=float)
    return float((v.max() - v.min()) / np.median(v))


def cmd_clock(args: argparse.Namespace) -> tuple[dict[str, Any], list[str]]:
    from ocptune.tuner.objective import Evaluator
    from ocptune.tuner.space import Candidate
    from ocptune.tuner.spec import StudySpec

    class Every(Evaluator):
        """The calibrated clock with the calibration solved at every k-th step only; the
        steps between hold the last one measured (a cheaper calibration: a burst shorter
        than k steps is not cancelled)."""

        def __init__(self, spec: Any, every: int) -> None:
            super().__init__(spec)
            self.every = every

        def calibration(self, name: str) -> Any:
            inner = super().calibration(name)
            if inner is None or self.every == 1:
                return inner
            state = {"k": 0, "last": 0.0}

            def run() -> float:
                if state["k"] % self.every == 0:
                    state["last"] = inner()
                state["k"] += 1
                return state["last"]

            return run

    names = ("oos_tracking", "oos_hybrid")
    calibrated = StudySpec(
        scenarios=names,
        scenario_options={n: {"plant": args.plant} for n in names},
        sim_time=args.sim_time,
        clock="calibrated",
    )
    # "calibrated" calibrates every step; "calibrated_k<K>" every K-th (--every)
    kinds = {f"calibrated_k{k}": k for k in args.every if k != 1}  # label: K
    evaluators = {
        "calibrated": Evaluator(calibrated),
        "cpu": Evaluator(dataclasses.replace(calibrated, clock="cpu")),
        **{kind: Every(calibrated, k) for kind, k in kinds.items()},
    }
    base = {k: ev.local_baseline() for k, ev in evaluators.items()}
    order = ["calibrated", "cpu", *kinds]
    rows: dict[str, dict[str, list[float]]] = {
        label: {
            "cpu_same_loops": [],
            "calibrated": [],
            "cpu": [],
            "wall_calibrated": [],
            "wall_cpu": [],
            **{k: [] for kind in kinds for k in (kind, f"wall_{kind}")},
        }
        for label, _, _ in CLOCK_CANDIDATES
    }

    def mean_ratio(results: Any, baseline: Any) -> float:
        return float(
            np.mean(
                [
                    results[n].solve_time_stats("cpu")["q95_s"]
                    / baseline[n]["solve_cpu_time_q95_s"]
                    for n in names
                ]
            )
        )

    for loop in range(args.repeat):
        for label, n_nodes, lengths in CLOCK_CANDIDATES:
            cand = Candidate(n_nodes=n_nodes, lengths=lengths)
            _log(f"clock: loop {loop + 1}/{args.repeat}, {label}")
            for kind in order if loop % 2 == 0 else order[::-1]:
                t0 = time.perf_counter()
                ev = evaluators[kind].evaluate(cand, base[kind])
                rows[label][f"wall_{kind}"].append(time.perf_counter() - t0)
                rows[label][kind].append(float(ev.values[0]))
                if kind == "calibrated":
                    rows[label]["cpu_same_loops"].append(mean_ratio(ev.results, base[kind]))
    figs: dict[str, Any] = {"sim_time_s": args.sim_time, "loops": args.repeat, "candidates": {}}
    lines = [
        f"clock: OOS scenarios ({args.plant} plant, {args.sim_time:g} s), {args.repeat} closed "
        "loops per candidate, calibrated and plain loops alternating; J1 per loop and its "
        "spread (max - min) / median over the loops"
    ]
    spreads: dict[str, list[float]] = {
        k: [] for k in ("calibrated", "cpu_same_loops", "cpu", *kinds)
    }
    costs: dict[str, list[float]] = {k: [] for k in ("calibrated", *kinds)}
    for label, r in rows.items():
        row: dict[str, Any] = dict(r)
        for k in spreads:
            row[f"{k}_spread"] = _spread(r[k])
            spreads[k].append(row[f"{k}_spread"])
        for k in costs:
            ratio = float(np.median(r[f"wall_{k}"]) / np.median(r["wall_cpu"]))
            row["wall_ratio" if k == "calibrated" else f"wall_ratio_{k}"] = ratio
            costs[k].append(ratio)
        figs["candidates"][label] = row
        every = "".join(
            f"; calibrated every {k} steps {np.round(r[kind], 3).tolist()} "
            f"({row[f'{kind}_spread']:.0%}, {row[f'wall_ratio_{kind}']:.2f}x)"
            for kind, k in kinds.items()
        )
        lines.append(
            f"  {label}: J1 calibrated {np.round(r['calibrated'], 3).tolist()} "
            f"({row['calibrated_spread']:.0%}), CPU in the same loops "
            f"{np.round(r['cpu_same_loops'], 3).tolist()} ({row['cpu_same_loops_spread']:.0%}), "
            f"CPU in plain loops {np.round(r['cpu'], 3).tolist()} ({row['cpu_spread']:.0%}); "
            f"a calibrated loop takes {row['wall_ratio']:.2f}x a plain one's wall time"
            f"{every}"
        )
    figs["median_spread"] = {k: float(np.median(v)) for k, v in spreads.items()}
    figs["median_wall_ratio"] = float(np.median(costs["calibrated"]))
    figs["median_wall_ratio_every"] = {k: float(np.median(costs[k])) for k in kinds}
    m = figs["median_spread"]
    every = "".join(
        f"; calibrated every {k} steps: spread {m[kind]:.0%}, "
        f"{figs['median_wall_ratio_every'][kind]:.2f}x the wall time"
        for kind, k in kinds.items()
    )
    lines.append(
        f"  median spread: calibrated {m['calibrated']:.0%}, CPU same loops "
        f"{m['cpu_same_loops']:.0%}, CPU plain loops {m['cpu']:.0%}; calibrated loops cost "
        f"{figs['median_wall_ratio']:.2f}x the wall time (median){every}"
    )
    return figs, lines


# ------------------------------------------------------------------------------------------
# CLI
# ------------------------------------------------------------------------------------------

COMMANDS: dict[str, Callable[[argparse.Namespace], tuple[dict[str, Any], list[str]]]] = {
    "structure": cmd_structure,
    "weights": cmd_weights,
    "settings": cmd_settings,
    "buffer": cmd_buffer,
    "n1": cmd_n1,
    "jit": cmd_jit,
    "calls": cmd_calls,
    "clock": cmd_clock,
}


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="decisions.py",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    sub = ap.add_subparsers(dest="command", required=True, metavar="SUBCOMMAND")

    def add(name: str, help_: str) -> argparse.ArgumentParser:
        p = sub.add_parser(name, help=help_, description=help_)
        p.add_argument("--json", action="store_true", help="print one JSON object only")
        return p

    def plant(p: argparse.ArgumentParser) -> None:
        p.add_argument(
            "--plant", default="rk4", choices=("rk4", "fmu"), help="oos_tracking plant (rk4)"
        )

    def sim_time(p: argparse.ArgumentParser) -> None:
        p.add_argument(
            "--sim-time",
            type=float,
            default=120.0,
            help="simulated seconds (default 120, the whole scenario)",
        )

    p = add("structure", "FATROP with and without structure detection, same NLP and solves")
    p.add_argument("--solves", type=int, default=100, help="recorded steps (default 100)")
    p = add("weights", "steady tracking offset: chosen Q/R against an alternative")
    plant(p)
    sim_time(p)
    p.add_argument("--q-scale", type=float, default=1.0, help="alternative Q = scale x Q (1)")
    p.add_argument("--r-scale", type=float, default=10.0, help="alternative R = scale x R (10)")
    p.add_argument(
        "--steady-from",
        type=float,
        default=None,
        help="start of the steady part [s] (default: half the simulated time)",
    )
    p = add("settings", "real-time solver settings against the solvers' defaults")
    plant(p)
    sim_time(p)
    p.add_argument("--repeat", type=int, default=3, help="alternating runs per setting (3)")
    p = add("buffer", "Function.buffer() against nlpsol with DM arguments, same solves")
    p.add_argument("--solves", type=int, default=600, help="recorded steps (default 600)")
    p = add("n1", "LGR-LOC* N_l = 1 against ms_euler on the same grids")
    plant(p)
    sim_time(p)
    p = add("jit", "compiler flags of compiled NLPs: compile time and solve time")
    p.add_argument("--solves", type=int, default=300, help="recorded steps (default 300)")
    p = add("calls", "pendulum3's large NLPs: dynamics inlined uncompiled against calls compiled")
    p.add_argument("--solves", type=int, default=60, help="recorded steps (default 60)")
    p = add("clock", "J1 on the CPU clock against the calibrated one: spread over loops")
    p.add_argument("--plant", default="fmu", choices=("rk4", "fmu"), help="OOS plant (fmu)")
    p.add_argument("--sim-time", type=float, default=30.0, help="simulated seconds (30)")
    p.add_argument("--repeat", type=int, default=4, help="closed loops per candidate (4)")
    p.add_argument(
        "--every",
        type=lambda v: [int(k) for k in v.split(",")],
        default=[1],
        help="also calibrate at every K-th step only, holding the last calibration between "
        "(comma-separated K; default 1: every step, as the calibrated clock does)",
    )
    add("all", "every subcommand with its defaults")
    return ap


def main(argv: Sequence[str] | None = None) -> int:
    ap = _parser()
    args = ap.parse_args(argv)
    if getattr(args, "solves", 2) < 2:
        ap.error(f"`--solves >= 2` must hold, but got {args.solves}.")
    if getattr(args, "repeat", 1) < 1:
        ap.error(f"`--repeat >= 1` must hold, but got {args.repeat}.")
    if min(getattr(args, "every", [1])) < 1:
        ap.error(f"`--every` takes step counts >= 1, but got {args.every}.")
    if not getattr(args, "sim_time", 1.0) > 0:
        ap.error(f"`--sim-time > 0` must hold, but got {args.sim_time}.")
    if args.command == "all":
        jobs = [
            (name, ap.parse_args([name, *(["--json"] if args.json else [])])) for name in COMMANDS
        ]
    else:
        jobs = [(args.command, args)]
    results: dict[str, Any] = {}
    for name, job_args in jobs:
        t0 = time.perf_counter()
        if args.json:
            with stdout_to_stderr():
                figs, _ = COMMANDS[name](job_args)
        else:
            figs, lines = COMMANDS[name](job_args)
            print("\n".join(lines), flush=True)
        figs["elapsed_s"] = time.perf_counter() - t0
        results[name] = figs
        _log(f"{name} took {figs['elapsed_s']:.0f} s")
    if args.json:
        print(json.dumps(results, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
