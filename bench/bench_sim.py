"""Closed-loop speed: the baseline OOS scenarios, and the seed's MS* grid against them.

Run ``python bench/bench_sim.py [--json] [--plant fmu|rk4] [--repeat N] [--jit
auto|on|off]``. For every
scenario × controller it runs the whole closed loop and prints:

* wall time of the loop per simulated second,
* solve-time quantiles (median, 95 %, max; wall and CPU; the cold first solve apart),
* the share of loop time spent outside the numerical solver (plant, reference, bookkeeping
  and the Python side of the adapter), and per control step the loop time split into the
  numerical solver (``SolveResult.solver_time``), the rest of ``Solver.solve`` (parameters,
  warm start, result: ``wall_time - solver_time``) and everything outside ``Solver.solve``
  (plant step, runner),
* Π and the ratios of q95 and Π to the baseline measured in the same run,
* a last line with issue 11's goal, met or not: at most 15 % of the loop outside the
  numerical solver for the baseline and the MS* grid (``goal_share_met`` in ``--json``).

Machines are shared and noisy: compare ratios, not absolute numbers; ``--repeat`` keeps the
fastest of N runs per configuration (the least disturbed one).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time

import numpy as np

from ocptune.sim.runner import simulate
from ocptune.sim.scenario import ControllerConfig
from ocptune.sim.scenarios import get_scenario

CONFIGS = {
    "baseline ms_euler N=10 T=1": ControllerConfig(),
    "MS* ms_euler (0,0.6,2.1,4.6)": ControllerConfig(borders=(0.0, 0.6, 2.1, 4.6)),
    "lgr_loc_star N_l=2 N_int=2": ControllerConfig(method="lgr_loc_star", n_nodes=2, n_intervals=2),
}

#: issue 11's goal: at most this share of the loop outside the numerical solver, for these
GOAL_SHARE = 0.15
GOAL_CONFIGS = ("baseline ms_euler N=10 T=1", "MS* ms_euler (0,0.6,2.1,4.6)")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--json", action="store_true", help="print a JSON list only")
    ap.add_argument("--plant", default="fmu", choices=("fmu", "rk4"))
    ap.add_argument("--repeat", type=int, default=1, help="keep the fastest of N runs")
    ap.add_argument("--scenarios", default="oos_tracking,oos_hybrid")
    ap.add_argument(
        "--jit",
        default="auto",
        choices=("auto", "on", "off"),
        help="ControllerConfig.jit: compiled NLP functions (auto: where gcc is found, the "
        "default of every configuration)",
    )
    args = ap.parse_args(argv)
    jit = {"auto": "auto", "on": True, "off": False}[args.jit]
    rows = []
    for name in args.scenarios.split(","):
        scenario = get_scenario(name, plant=args.plant)
        base = None
        for label, cfg in CONFIGS.items():
            cfg = dataclasses.replace(cfg, jit=jit)
            best = None
            for _ in range(args.repeat):
                t0 = time.perf_counter()
                res = simulate(scenario, cfg)
                elapsed = time.perf_counter() - t0
                if best is None or res.summary()["loop_time_s"] < best[0].summary()["loop_time_s"]:
                    best = (res, elapsed)
            assert best is not None
            s = best[0].summary()
            runs = best[0].runs
            steps = sum(r.t.size for r in runs)
            solver_s = sum(float(np.sum(r.solver_time)) for r in runs)
            call_s = sum(float(np.sum(r.solve_wall)) for r in runs)
            row = {
                "scenario": name,
                "config": label,
                "compiled": s["compiled"],
                "loop_time_s": s["loop_time_s"],
                "wall_per_simulated_s": s["wall_per_simulated_s"],
                "loop_overhead_share": s["loop_overhead_share"],
                "median_ms": 1e3 * s["solve_time"]["median_s"],
                "q95_ms": 1e3 * s["solve_time"]["q95_s"],
                "max_ms": 1e3 * s["solve_time"]["max_s"],
                "first_ms": 1e3 * s["solve_time"]["first_s"],
                "cpu_q95_ms": 1e3 * s["solve_cpu_time"]["q95_s"],
                "iterations_mean": s["iterations_mean"],
                "closed_loop_cost": s["closed_loop_cost"],
                "failures": s["fallbacks"],
                "iteration_limit": s["iteration_limit"],
                "step_us": 1e6 * s["loop_time_s"] / steps,
                "step_solver_us": 1e6 * solver_s / steps,
                "step_adapter_us": 1e6 * (call_s - solver_s) / steps,
                "step_outside_us": 1e6 * (s["loop_time_s"] - call_s) / steps,
            }
            if base is None:
                base = row
            row["ratio_q95"] = row["q95_ms"] / base["q95_ms"]
            row["ratio_cpu_q95"] = row["cpu_q95_ms"] / base["cpu_q95_ms"]
            row["ratio_cost"] = row["closed_loop_cost"] / base["closed_loop_cost"]
            rows.append(row)
            if not args.json:
                print(
                    f"{name:13s} {label:30s} loop {row['loop_time_s']:6.2f} s "
                    f"({row['wall_per_simulated_s'] * 1e3:5.1f} ms/sim-s, outside solver "
                    f"{100 * row['loop_overhead_share']:4.1f} %)  solve median "
                    f"{row['median_ms']:.3f} q95 {row['q95_ms']:.3f} max {row['max_ms']:.2f} "
                    f"ms  it {row['iterations_mean']:.2f}  Π {row['closed_loop_cost']:.4g}  "
                    f"q95/base {row['ratio_q95']:.2f}  Π/base {row['ratio_cost']:.2f}  "
                    f"fail {row['failures']} itlim {row['iteration_limit']}"
                    f"{'  compiled' if row['compiled'] else ''}\n"
                    f"{'':13s} {'':30s} per step {row['step_us']:.0f} µs = solver "
                    f"{row['step_solver_us']:.0f} + rest of Solver.solve "
                    f"{row['step_adapter_us']:.0f} + plant and runner "
                    f"{row['step_outside_us']:.0f} µs",
                    flush=True,
                )
    goal = [r for r in rows if r["config"] in GOAL_CONFIGS]
    for r in goal:
        r["goal_share_met"] = r["loop_overhead_share"] <= GOAL_SHARE
    if args.json:
        json.dump(rows, sys.stdout, indent=2)
        print()
        return 0
    parts = [
        f"{r['scenario']} {r['config'].split()[0]} {100 * r['loop_overhead_share']:.1f} % "
        f"{'met' if r['goal_share_met'] else 'NOT met'}"
        for r in goal
    ]
    print(
        f"# goal (issue 11): share outside the numerical solver (loop_overhead_share) <= "
        f"{100 * GOAL_SHARE:.0f} % for the baseline and MS* ({args.plant} plant, jit "
        f"{args.jit}): " + "; ".join(parts)
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
