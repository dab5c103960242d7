"""A solve that never returns ends its trial; an absurd horizon is refused up front.

FATROP 1.1.8 (CasADi 3.8.2) loops without end in the inertia correction of its restoration
phase on the pendulum3 MPC below (ARCHITECTURE.md, "A FATROP solve that never returns").
Each test runs real subprocesses in their own process group with their own timeout and
kills the group in a ``finally``.

The reproducer, also for FATROP's authors (needs ocptune): ``python -m tests.test_hang``.
"""

from __future__ import annotations

import json
import select
import subprocess
import sys
import time
import uuid
from pathlib import Path

import numpy as np
import pytest
from optuna.trial import TrialState

from ocptune.storage import make_storage
from ocptune.tuner.space import SearchSpace
from ocptune.tuner.spec import StudySpec
from ocptune.tuner.study import create_study, load_study
from tests._procs import ROOT, kill_group, left_in_group, run

pytestmark = [
    pytest.mark.hang,
    pytest.mark.filterwarnings("ignore::optuna.exceptions.ExperimentalWarning"),
]

#: the hanging step: lgr_loc_star, N_l = 2 on these borders, 73rd solve of
#: `ocptune simulate --scenario pendulum3 ... --sim-time 2` (measured state and warm start)
BORDERS = (0.0, 2.1379392473537586, 4.07731321)
REFERENCE = (np.pi, 0.0, 0.0, 0.0, 0.0, 0.0)
X0 = [
    8.850315513189683,
    -7.740379322774653,
    -9.960498812574375,
    -3.220711447717992,
    14.361825617687733,
    -17.850579479066766,
]
GUESS = [
    6.115716959476934,
    -7.794850187168548,
    -0.6050168432145461,
    -3.655400405463239,
    15.877603198475452,
    -25.79204742101653,
    -16.276865938748237,
    -5.411938156981845,
    0.08713268181745581,
    -12.524699586210499,
    -4.0928939583631525,
    3.6525452013239716,
    -19.993376801852424,
    -17.21047423761528,
    35.91210067764866,
    -37.99914149272235,
    12.08278704758537,
    10.961304491731626,
    425.95710593339777,
    -1346.4591086045161,
    1494.0343565468731,
    -37.99914149272235,
    12.08278704758537,
    10.961304491731626,
    425.95710593339777,
    -1346.4591086045161,
    1494.0343565468731,
    -28.151906325863184,
    28.643281647781123,
    -0.04704824873173246,
    -37.17930192443451,
    -5.841882340331415,
    -8.941588948109125,
    -516.351485974635,
    1611.5493488670131,
    -1816.92866495394,
    -8.230776856026473,
    -51.340594331157455,
    -30.391595947165726,
    -5531.220871263252,
    16104.479100043176,
    -18229.912016937902,
    -8.230776856026473,
    -51.340594331157455,
    -30.391595947165726,
    -5531.220871263252,
    16104.479100043176,
    -18229.912016937902,
]


def reproduce(solver: str = "fatrop") -> None:
    """Build the pendulum3 MPC and solve it once from the recorded state and warm start."""
    from ocptune.mpc import make_solver, transcribe
    from ocptune.sim.scenario import ControllerConfig
    from ocptune.sim.scenarios import get_scenario

    scenario = get_scenario("pendulum3")
    config = ControllerConfig(method="lgr_loc_star", n_nodes=2, borders=BORDERS, solver=solver)
    nlp = transcribe(scenario.problem, config.discretization(scenario))
    mpc = make_solver(nlp, solver, config.solver_options())
    print("solving", flush=True)
    t0 = time.perf_counter()
    result = mpc.solve(np.array(X0), np.array(REFERENCE), warm_start=np.array(GUESS))
    print(f"returned after {time.perf_counter() - t0:.3f} s: {result.message}", flush=True)


def test_fatrop_still_loops_on_the_reproducer() -> None:
    # when this fails, FATROP returns: update ARCHITECTURE.md (the time limit stays useful)
    code = "from tests.test_hang import reproduce; reproduce()"
    proc = subprocess.Popen(
        [sys.executable, "-c", code],
        stdout=subprocess.PIPE,
        text=True,
        cwd=ROOT,
        start_new_session=True,
    )
    try:
        assert proc.stdout is not None
        ready, _, _ = select.select([proc.stdout], [], [], 120)
        assert ready and proc.stdout.readline().strip() == "solving"
        # the solve takes milliseconds when it returns (IPOPT: 27 ms on this guess)
        ready, _, _ = select.select([proc.stdout], [], [], 3.0)
        assert not ready and proc.poll() is None, proc.stdout.read()
    finally:
        kill_group(proc.pid)
        proc.wait(timeout=30)
        proc.stdout.close()  # type: ignore[union-attr]
    assert not left_in_group(proc.pid)


def test_a_trial_that_never_returns_times_out_and_is_retried_once(tmp_path: Path) -> None:
    url = f"sqlite:///{tmp_path / 'hang.db'}"
    name = f"hang-{uuid.uuid4().hex[:8]}"
    space = SearchSpace(
        nodes=(2,), intervals=(2, 2), length_bounds=(0.5, 3.0), horizon_bounds=(1.0, 6.0)
    )
    # stop_early=False: with it, this candidate is pruned for its failed solves before it
    # reaches the solve that hangs (what early stop is for; here the hang is under test)
    spec = StudySpec(
        scenarios=("pendulum3",), sim_time=1.0, space=space, n_trials=1, stop_early=False
    )
    study = create_study(name, make_storage(url, create_tables=True), spec)
    lengths = np.diff(BORDERS)
    study.enqueue_trial(space.params_for(lengths, study.user_attrs["control_period"], n_nodes=2))

    # run()'s 120 s is the guard against a hang; the two limits are shown by the reasons
    code, out = run(
        [
            "--log-level",
            "INFO",
            "worker",
            "--study",
            name,
            "--storage",
            url,
            "--artifacts",
            str(tmp_path / "art"),
            "--trial-timeout",
            "2",
            "--max-trials",
            "2",
            "--json",
        ],
        timeout=120,
        log=tmp_path / "worker.log",
    )
    assert code == 0, (tmp_path / "worker.log").read_text()[-3000:]
    assert json.loads(out)["worker"]["failed"] == 2

    trials = load_study(name, make_storage(url), worker_seed=0).get_trials(deepcopy=False)
    first, retry = trials  # one retry of the timed-out trial, and no second one
    for t in (first, retry):
        assert t.state == TrialState.FAIL
        assert t.user_attrs["fail_reason"] == "timed out after 2 s"
        assert t.params == first.params
    assert retry.system_attrs["failed_trial"] == first.number
    assert retry.system_attrs["ocptune_timeouts"] == 1


def test_solve_refuses_a_horizon_beyond_a_million_seconds(tmp_path: Path) -> None:
    code, _ = run(
        ["solve", "--model", "pendulum3", "--method", "ms_euler", "--borders", "0,1e200"],
        timeout=60,
        log=tmp_path / "solve.log",
    )
    err = (tmp_path / "solve.log").read_text()
    assert code == 2, err
    assert err.startswith("error: `--borders` must lie within [0, 1e+06] s")


if __name__ == "__main__":
    reproduce(*sys.argv[1:])
