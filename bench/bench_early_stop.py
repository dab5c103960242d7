"""What stopping infeasible closed loops early saves (issue 11 item 5).

Run ``python bench/bench_early_stop.py [--candidates 40] [--seed 0] [--sim-time full|S]
[--plant fmu|rk4] [--scenarios a,b] [--timeout S] [--json]`` from the repository root.

It samples ``--candidates`` configurations from the default study space with a seeded
random sampler (what a study's first, exploring trials look like; TPE later samples fewer
infeasible ones, so read the saving as that of a study's start), and evaluates each twice
in turn — ``StudySpec(stop_early=False)``, then ``stop_early=True`` — so machine load
affects both alike. Each setting evaluates in its own child process, as a worker does
(``tuner._sandbox.Sandbox``), killed after ``--timeout`` seconds: a FATROP solve can loop
forever (ARCHITECTURE.md); every structure's solver is built once first, so that the JIT
cache is warm and neither setting pays a first-use compile. It prints the candidates'
verdicts (they must agree, except that a candidate which times out when run to its end may
be pruned before it reaches the hang; the script stops with an error otherwise), the
control steps simulated (deterministic) and the evaluation seconds (a timed-out evaluation
counts its time limit), and their ratios.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import tempfile
import threading
import warnings
from pathlib import Path
from typing import Any

import optuna

from ocptune.sim.runner import planned_steps
from ocptune.sim.scenarios import get_scenario
from ocptune.tuner import StudySpec
from ocptune.tuner._sandbox import Outcome, Sandbox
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
    ap.add_argument(
        "--timeout", type=float, default=120.0, help="seconds per evaluation before a kill [120]"
    )
    ap.add_argument("--json", action="store_true", help="one JSON object on stdout")
    return ap.parse_args()


def _row(outcome: Outcome, scenarios: tuple[str, ...], timeout: float) -> dict[str, Any]:
    steps = sum(
        outcome.attrs[s]["n_steps"] for s in scenarios if isinstance(outcome.attrs.get(s), dict)
    )
    return {
        "verdict": "timed_out" if outcome.timed_out else outcome.kind,
        "steps": steps,
        "seconds": timeout if outcome.timed_out else outcome.seconds,
        "reason": outcome.reason,
    }


def main() -> int:
    args = _parse()
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    warnings.simplefilter("ignore")
    scenarios = tuple(args.scenarios.split(","))
    sim_time = None if args.sim_time == "full" else float(args.sim_time)
    base = StudySpec(
        scenarios=scenarios,
        sim_time=sim_time,
        scenario_options={s: {"plant": args.plant} for s in scenarios if s.startswith("oos")},
    )
    objs = {s: get_scenario(s, **base.options_of[s]) for s in scenarios}
    period = next(iter(objs.values())).control_period
    stop = threading.Event()
    boxes = {
        flag: Sandbox(dataclasses.replace(base, stop_early=flag), timeout=args.timeout, stop=stop)
        for flag in (False, True)
    }
    sampler = optuna.samplers.RandomSampler(seed=args.seed)
    study = optuna.create_study(directions=["minimize", "minimize"], sampler=sampler)
    candidates = [base.space.suggest(study.ask(), period) for _ in range(args.candidates)]
    # every structure's NLP built (compiled, jit="auto") once here first: the cache on disk
    # is then warm for both children, or the first to meet a structure would pay its compile
    warm = Evaluator(base)
    for cand in candidates:
        for name, scenario in warm.scenarios.items():
            warm._solver(name, scenario, warm.config(cand))
    rows = []
    with tempfile.TemporaryDirectory() as tmp, boxes[False], boxes[True]:
        print(f"# baselines of {', '.join(scenarios)} ...", file=sys.stderr)
        for box in boxes.values():
            failed = box.start()
            if failed is not None:
                raise SystemExit(f"the evaluation process did not start: {failed.reason}")
        baseline = boxes[False].local_baseline
        assert baseline is not None
        for i, cand in enumerate(candidates):
            row: dict[str, Any] = {"n_nodes": cand.n_nodes, "borders": list(cand.borders)}
            for flag in (False, True):
                outcome = boxes[flag].evaluate(cand, baseline, Path(tmp), f"c{i}_{flag}")
                assert outcome is not None
                row["stop" if flag else "full"] = _row(outcome, scenarios, args.timeout)
            a, b = row["full"]["verdict"], row["stop"]["verdict"]
            if a != b and not (a == "timed_out" and b == "pruned"):
                raise SystemExit(f"verdicts differ for candidate {i}: {row}")
            rows.append(row)
            print(
                f"# {i + 1}/{args.candidates} N_l={cand.n_nodes} N_int={cand.n_intervals} "
                f"{a}{'' if a == b else ' -> ' + b}: steps {row['full']['steps']} -> "
                f"{row['stop']['steps']}, {row['full']['seconds']:.2f} -> "
                f"{row['stop']['seconds']:.2f} s",
                file=sys.stderr,
            )
    tot = {
        k: {
            "steps": sum(r[k]["steps"] for r in rows),
            "seconds": sum(r[k]["seconds"] for r in rows),
        }
        for k in ("full", "stop")
    }
    pruned = [r for r in rows if r["stop"]["verdict"] == "pruned"]
    summary = {
        "candidates": len(rows),
        "pruned": len(pruned),
        "timed_out_full": sum(r["full"]["verdict"] == "timed_out" for r in rows),
        "timed_out_stop": sum(r["stop"]["verdict"] == "timed_out" for r in rows),
        "planned_steps_per_candidate": sum(planned_steps(o, sim_time) for o in objs.values()),
        "full": tot["full"],
        "stop": tot["stop"],
        "steps_ratio": tot["stop"]["steps"] / max(1, tot["full"]["steps"]),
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
        f"({args.plant} plant, sim time {args.sim_time}): {len(pruned)} pruned; timed out "
        f"(> {args.timeout:g} s, counted at the limit) {summary['timed_out_full']} run to "
        f"the end, {summary['timed_out_stop']} with the stop"
    )
    print(
        f"  without the stop: {tot['full']['steps']} steps, {tot['full']['seconds']:.1f} s; "
        f"with it: {tot['stop']['steps']} steps, {tot['stop']['seconds']:.1f} s"
    )
    print(
        f"  ratio with/without: steps {summary['steps_ratio']:.3f}, seconds "
        f"{summary['seconds_ratio']:.3f}; the candidates pruned with the stop: "
        f"{summary['pruned_seconds_full']:.1f} s -> {summary['pruned_seconds_stop']:.1f} s"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
