"""Study throughput: trials per minute for 1 and 2 local workers, storage overhead per trial.

Run ``python bench/bench_tuner.py [--trials 20] [--sim-time 20] [--plant fmu|rk4]
[--storage sqlite|postgresql] [--json]``. Each worker count runs a fresh study of the same
spec (seed's space, ``oos_tracking`` + ``oos_hybrid``) in a temporary directory and reports:

* trials per minute from the first trial's start to the last trial's end (baseline
  measurement excluded — it runs once per study, at creation). Both worker counts evaluate
  the same candidates (sampled once with a seeded random sampler and enqueued), so the
  ratio compares equal work — with TPE sampling each run would pick other candidates of
  other cost (measured: a 1.67× and a 2.37× "scaling" from two such runs),
* the 1 → 2 worker scaling ratio,
* storage overhead per trial: a trial's duration in the database (start → complete) minus
  the closed-loop time its scenarios report (loop and solver build), i.e. sampling, lock,
  heartbeats, writing attributes and artifacts.

Extrapolation to the seed's 600 trials uses the full-length rate: run with ``--sim-time``
unset for that (a trial then simulates 120 s + 150 s).
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
import uuid
from pathlib import Path

import numpy as np
import optuna
from optuna.trial import TrialState

from ocptune.storage import make_storage
from ocptune.tuner.runner import tune
from ocptune.tuner.spec import StudySpec
from ocptune.tuner.study import create_study

PG_URL = "postgresql+psycopg2://postgres@127.0.0.1:5432/test"


def _one(workers: int, args: argparse.Namespace, tmp: Path) -> dict:
    opts = {"plant": args.plant}
    spec = StudySpec(
        scenarios=("oos_tracking", "oos_hybrid"),
        scenario_options={"oos_tracking": opts, "oos_hybrid": opts},
        sim_time=args.sim_time,
        n_trials=args.trials,
        seed=1,
    )
    url = f"sqlite:///{tmp}/bench_{workers}.db" if args.storage == "sqlite" else PG_URL
    name = f"bench-{workers}-{uuid.uuid4().hex[:8]}"
    study = create_study(name, make_storage(url, create_tables=True), spec)
    for params in _candidates(spec, args.trials):
        study.enqueue_trial(params)
    t0 = time.perf_counter()
    tune(name, url, spec, workers=workers, artifact_dir=tmp / f"art_{workers}", progress=False)
    wall = time.perf_counter() - t0
    study = optuna.load_study(study_name=name, storage=url)
    done = [t for t in study.trials if t.state in (TrialState.COMPLETE, TrialState.PRUNED)]
    starts = [t.datetime_start for t in done]
    ends = [t.datetime_complete for t in done]
    span = (max(ends) - min(starts)).total_seconds()
    overhead = []
    for t in done:
        dur = (t.datetime_complete - t.datetime_start).total_seconds()
        inner = sum(
            float(t.user_attrs[s]["loop_time_s"] or 0.0)
            for s in spec.scenarios
            if isinstance(t.user_attrs.get(s), dict)
        )
        if inner > 0:
            overhead.append(dur - inner)
    return {
        "workers": workers,
        "trials": len(done),
        "span_s": span,
        "wall_s": wall,
        "trials_per_min": 60.0 * len(done) / span if span > 0 else None,
        "trial_s_median": float(
            np.median([(e - s).total_seconds() for s, e in zip(starts, ends, strict=True)])
        ),
        "overhead_per_trial_s_median": float(np.median(overhead)) if overhead else None,
        "storage": args.storage,
    }


def _candidates(spec: StudySpec, n: int) -> list[dict]:
    """``n`` parameter sets of the spec's space, the same for every run (seeded)."""
    sampler = optuna.samplers.RandomSampler(seed=123)
    study = optuna.create_study(directions=["minimize", "minimize"], sampler=sampler)
    out = []
    for _ in range(n):
        trial = study.ask()
        spec.space.suggest(trial, 0.1)
        out.append(dict(trial.params))
        study.tell(trial, (0.0, 0.0))
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--trials", type=int, default=20)
    ap.add_argument("--sim-time", type=float, default=20.0)
    ap.add_argument("--plant", default="fmu", choices=("fmu", "rk4"))
    ap.add_argument("--storage", default="sqlite", choices=("sqlite", "postgresql"))
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    rows = []
    with tempfile.TemporaryDirectory() as d:
        for workers in (1, 2):
            rows.append(_one(workers, args, Path(d)))
            if not args.json:
                r = rows[-1]
                print(
                    f"{workers} worker(s): {r['trials']} trials in {r['span_s']:.1f} s = "
                    f"{r['trials_per_min']:.1f} trials/min; trial median "
                    f"{r['trial_s_median']:.2f} s,"
                    f" storage overhead per trial {r['overhead_per_trial_s_median']:.3f} s",
                    flush=True,
                )
    scaling = rows[1]["trials_per_min"] / rows[0]["trials_per_min"]
    if args.json:
        json.dump({"rows": rows, "scaling_1_to_2": scaling}, sys.stdout, indent=2)
        print()
    else:
        print(f"scaling 1 -> 2 workers: {scaling:.2f}x")
        if args.sim_time is None:
            print(f"600 trials with 2 workers: {600 / rows[1]['trials_per_min']:.1f} min")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
