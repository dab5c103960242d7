"""What stopping infeasible closed loops early saves (issue 11 item 5).

Run ``python bench/bench_early_stop.py [--candidates 40] [--seed 0] [--sim-time full|S]
[--plant fmu|rk4] [--scenarios a,b] [--json]`` from the repository root.

It samples ``--candidates`` configurations from the default study space with a seeded
random sampler (what a study's first, exploring trials look like; TPE later samples fewer
infeasible ones, so read the saving as that of a study's start), and evaluates each with
``tuner.objective.Evaluator`` twice in turn — ``StudySpec(stop_early=False)``, then
``stop_early=True`` — on the same worker process, so machine load affects both alike.
Per setting it prints the candidates' verdicts (they must agree: the script stops with an
error otherwise), the control steps simulated (deterministic) and the evaluation seconds,
and the ratios of the two.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import sys
import time
import warnings
from typing import Any

import optuna

from ocptune.sim.runner import planned_steps
from ocptune.tuner import StudySpec
from ocptune.tuner.errors import InfeasibleCandidate
from ocptune.tuner.objective import Evaluator


def _parse() -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--candidates", type=int, default=40, help="sampled configurations [40]")
    ap.add_argument("--seed", type=int, default=0, help="random sampler seed [0]")
    ap.add_argument(
        "--sim-time", default="full", help="'full' (the scenarios' duration) or seconds [full]"
    )
    ap.add_argument("--plant", choices=("fmu", "rk4"), default="fmu", help="OOS plant [fmu]")
    ap.add_argument(
        "--scenarios", default="oos_tracking,oos_hybrid", help="[oos_tracking,oos_hybrid]"
    )
    ap.add_argument("--json", action="store_true", help="one JSON object on stdout")
    return ap.parse_args()


def _evaluate(ev: Evaluator, candidate: Any, baseline: dict) -> tuple[str, int, float, str]:
    t0 = time.perf_counter()
    try:
        out = ev.evaluate(candidate, baseline)
        verdict, reason = "complete", ""
        steps = sum(out.attrs[s]["n_steps"] for s in ev.spec.scenarios)
    except InfeasibleCandidate as exc:
        verdict, reason = "pruned", exc.reason
        steps = sum(
            exc.attrs[s]["n_steps"] for s in ev.spec.scenarios if isinstance(exc.attrs.get(s), dict)
        )
    return verdict, steps, time.perf_counter() - t0, reason


def main() -> int:
    args = _parse()
    logging.basicConfig(level=logging.WARNING)
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    warnings.simplefilter("ignore")
    scenarios = tuple(args.scenarios.split(","))
    sim_time = None if args.sim_time == "full" else float(args.sim_time)
    base = StudySpec(
        scenarios=scenarios,
        sim_time=sim_time,
        scenario_options={s: {"plant": args.plant} for s in scenarios if s.startswith("oos")},
    )
    evaluators = {
        flag: Evaluator(dataclasses.replace(base, stop_early=flag)) for flag in (False, True)
    }
    period = next(iter(evaluators[True].scenarios.values())).control_period
    print(f"# baseline of {', '.join(scenarios)} ...", file=sys.stderr)
    baseline = evaluators[False].run_baseline()
    for ev in evaluators.values():
        ev.set_local_baseline(baseline)
    sampler = optuna.samplers.RandomSampler(seed=args.seed)
    study = optuna.create_study(directions=["minimize", "minimize"], sampler=sampler)
    rows = []
    for i in range(args.candidates):
        cand = base.space.suggest(study.ask(), period)
        row: dict[str, Any] = {"n_nodes": cand.n_nodes, "borders": list(cand.borders)}
        for flag in (False, True):
            verdict, steps, seconds, reason = _evaluate(evaluators[flag], cand, baseline)
            key = "stop" if flag else "full"
            row[key] = {"verdict": verdict, "steps": steps, "seconds": seconds, "reason": reason}
        if row["full"]["verdict"] != row["stop"]["verdict"]:
            raise SystemExit(f"verdicts differ for candidate {i}: {row}")
        rows.append(row)
        print(
            f"# {i + 1}/{args.candidates} N_l={cand.n_nodes} N_int={cand.n_intervals} "
            f"{row['full']['verdict']}: steps {row['full']['steps']} -> {row['stop']['steps']}, "
            f"{row['full']['seconds']:.2f} -> {row['stop']['seconds']:.2f} s",
            file=sys.stderr,
        )
    planned = sum(planned_steps(evaluators[True].scenarios[s], sim_time) for s in scenarios)
    tot = {
        k: {
            "steps": sum(r[k]["steps"] for r in rows),
            "seconds": sum(r[k]["seconds"] for r in rows),
        }
        for k in ("full", "stop")
    }
    pruned = [r for r in rows if r["full"]["verdict"] == "pruned"]
    summary = {
        "candidates": len(rows),
        "pruned": len(pruned),
        "planned_steps_per_candidate": planned,
        "full": tot["full"],
        "stop": tot["stop"],
        "steps_ratio": tot["stop"]["steps"] / tot["full"]["steps"],
        "seconds_ratio": tot["stop"]["seconds"] / tot["full"]["seconds"],
        "pruned_seconds_full": sum(r["full"]["seconds"] for r in pruned),
        "pruned_seconds_stop": sum(r["stop"]["seconds"] for r in pruned),
        "rows": rows,
    }
    if args.json:
        print(json.dumps(summary, indent=1))
        return 0
    print(
        f"{len(rows)} random candidates of the default space on {', '.join(scenarios)} "
        f"({args.plant} plant, sim time {args.sim_time}), {len(pruned)} pruned, same verdicts"
    )
    print(
        f"  without the stop: {tot['full']['steps']} steps, {tot['full']['seconds']:.1f} s; "
        f"with it: {tot['stop']['steps']} steps, {tot['stop']['seconds']:.1f} s"
    )
    print(
        f"  ratio with/without: steps {summary['steps_ratio']:.3f}, seconds "
        f"{summary['seconds_ratio']:.3f}; the pruned candidates alone: "
        f"{summary['pruned_seconds_full']:.1f} s -> {summary['pruned_seconds_stop']:.1f} s"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
