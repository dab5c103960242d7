"""Constraints instead of pruning: infeasible candidates COMPLETE with constraint values.

``pendulum3`` shortened to 0.5 s (135 control steps, 2 fallbacks allowed) with two
candidates known to run without a fallback too many and two known to exceed it (the
runs are deterministic: the fallbacks do not depend on timing). Each test checks the
candidates' fate from outside the evaluator: the verdict of the same evaluator without
constraints, Optuna's own reading of the stored trials (``trial.constraints``,
``study.best_trials``), and ``ocptune report`` run as a separate process.

A study's switch is ``StudySpec.constraints`` (:func:`tuner.objective.uses_constraints`);
a study stored before the field existed (its spec without the key) loads, prunes and
reports as a study without constraints.
"""

from __future__ import annotations

import json
import subprocess
import sys
import warnings
from pathlib import Path
from typing import Any

import httpx
import optuna
import pytest
from optuna.trial import TrialState

from ocptune.storage import make_storage
from ocptune.tuner.errors import InfeasibleCandidate
from ocptune.tuner.objective import Evaluator
from ocptune.tuner.report import named_constraints, pareto_front
from ocptune.tuner.space import Candidate, derive_space
from ocptune.tuner.spec import StudySpec
from ocptune.tuner.study import (
    SPEC_ATTR,
    create_study,
    load_study,
    make_sampler,
    set_trial_constraints,
)
from ocptune.tuner.worker import run_worker
from tests._api import served

pytestmark = [
    pytest.mark.filterwarnings("ignore::optuna.exceptions.ExperimentalWarning"),
    pytest.mark.filterwarnings("ignore:Heartbeat of storage:UserWarning"),
    pytest.mark.filterwarnings("ignore::RuntimeWarning"),
]

FAST = {"heartbeat_interval": 1, "grace_period": 3}
SCENARIO = "pendulum3"
#: (lengths [s], N_l, feasible): random draws of the derived space, verdicts measured
CANDIDATES = (
    ((0.03, 0.04, 0.06, 0.02), 1, True),
    ((0.09,), 2, False),  # 3 fallbacks by step 23 of 135
    ((0.48,), 2, False),  # 3 fallbacks by step 4
    ((0.05, 0.1), 2, True),
)


def spec(n_trials: int = len(CANDIDATES), constraints: bool = False) -> StudySpec:
    return StudySpec(
        scenarios=(SCENARIO,),
        space=derive_space((SCENARIO,)),
        sim_time=0.5,
        n_trials=n_trials,
        constraints=constraints,
    )


@pytest.fixture(scope="module")
def evaluators() -> dict[bool, Evaluator]:
    out = {}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for constraints in (False, True):
            ev = Evaluator(spec(), constraints=constraints)
            ev.local_baseline()
            out[constraints] = ev
    return out


def _evaluate(ev: Evaluator, lengths: tuple[float, ...], n_nodes: int) -> Any:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return ev.evaluate(Candidate(n_nodes=n_nodes, lengths=lengths), ev.local_baseline())


@pytest.mark.parametrize(("lengths", "n_nodes", "feasible"), CANDIDATES)
def test_a_constraint_is_violated_exactly_when_the_candidate_is_pruned_without_them(
    evaluators: dict[bool, Evaluator], lengths: tuple[float, ...], n_nodes: int, feasible: bool
) -> None:
    with_constraints = _evaluate(evaluators[True], lengths, n_nodes)
    share, violation = with_constraints.attrs["constraint"]
    m = with_constraints.attrs[SCENARIO]
    allowed = evaluators[True].allowed_fallbacks(SCENARIO)
    assert (m["fallbacks"] > allowed) == (share > 0)
    assert violation == pytest.approx(-spec().max_check_violation)  # pendulum3 has no checks
    if feasible:
        plain = _evaluate(evaluators[False], lengths, n_nodes)
        assert share <= 0 and "infeasible_reason" not in with_constraints.attrs
        assert share == pytest.approx((m["fallbacks"] - allowed) / 135)
        # Π is deterministic: the same J2 either way
        assert with_constraints.values[1] == pytest.approx(plain.values[1], rel=1e-9)
        assert "constraint" not in plain.attrs
    else:
        with pytest.raises(InfeasibleCandidate) as pruned:
            _evaluate(evaluators[False], lengths, n_nodes)
        assert with_constraints.attrs["infeasible_reason"] == pruned.value.reason
        # stopped at the fallback over the allowance: its rate over the steps it ran
        assert m["fallbacks"] == allowed + 1
        assert share == pytest.approx(m["fallbacks"] / m["n_steps"] - allowed / 135)


def _enqueue() -> list[dict[str, Any]]:
    return [{"n_nodes": n, "lengths": list(lengths)} for lengths, n, _ in CANDIDATES]


def _run(
    tmp_path: Path, name: str, constraints: bool = False, *, legacy: bool = False
) -> tuple[str, list[optuna.trial.FrozenTrial]]:
    """Create and run the study; ``legacy``: its stored spec without the ``constraints``
    key, as every study created before the field existed."""
    url = f"sqlite:///{tmp_path / 'study.db'}"
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        storage = make_storage(url, create_tables=True, **FAST)
        study = create_study(name, storage, spec(constraints=constraints), enqueue=_enqueue())
        if legacy:
            stored = dict(study.user_attrs[SPEC_ATTR])
            del stored["constraints"]
            study.set_user_attr(SPEC_ATTR, stored)
        run_worker(name, url, artifact_dir=tmp_path / "a", storage_options=FAST, trial_timeout=None)
    trials = load_study(name, make_storage(url), worker_seed=0).get_trials(deepcopy=False)
    return url, sorted(trials, key=lambda t: t.number)


def _cli_report(url: str, name: str, out: Path) -> tuple[str, dict[str, Any]]:
    cmd = [sys.executable, "-m", "ocptune.service", "report", "--study", name, "--storage", url]
    text = subprocess.run([*cmd, "--out", str(out)], capture_output=True, text=True, check=True)
    return text.stdout, json.loads((out / "summary.json").read_text())


def test_a_worker_completes_infeasible_candidates_with_their_constraints(tmp_path: Path) -> None:
    url, trials = _run(tmp_path, "constrained", constraints=True)
    assert [t.state for t in trials] == [TrialState.COMPLETE] * len(CANDIDATES)
    for t, (_, _, feasible) in zip(trials, CANDIDATES, strict=True):
        # Optuna's reading of what the worker stored, by name, the trial's attr's values
        assert t.constraints == dict(
            zip(("fallback_share", "check_violation"), t.user_attrs["constraint"], strict=True)
        )
        assert all(v <= 0 for v in t.constraints.values()) == feasible
        assert ("infeasible_reason" in t.user_attrs) == (not feasible)
    study = optuna.load_study(study_name="constrained", storage=url)
    best = {t.number for t in study.best_trials}
    infeasible = {t.number for t, c in zip(trials, CANDIDATES, strict=True) if not c[2]}
    assert best and not best & infeasible
    assert {t.number for t in pareto_front(study).trials} <= best

    stdout, summary = _cli_report(url, "constrained", tmp_path / "report")
    c = summary["constraints"]
    assert (c["feasible"], c["infeasible"], c["without_values"]) == (2, 2, 0)
    assert c["names"] == ["fallback_share", "check_violation"]
    assert [t["number"] for t in c["infeasible_trials"]] == sorted(infeasible)
    assert {n for t in summary["pareto_trials"] for n in [t["number"]]}.isdisjoint(infeasible)
    # each Pareto trial with the values the sampler read, by name, in summary and CSV
    by_number = {t.number: t for t in trials}
    for row in summary["pareto_trials"]:
        assert row["constraints"] == pytest.approx(by_number[row["number"]].constraints)
        assert list(row["constraints"]) == ["fallback_share", "check_violation"]
    with (tmp_path / "report" / "pareto.csv").open() as fh:
        header = fh.readline().strip().split(",")
    assert {"constraints_fallback_share", "constraints_check_violation"} <= set(header)

    # the API shows each trial's values by name, and why an infeasible one is so
    with served(url, tmp_path / "api.log") as base:
        page = httpx.get(f"{base}/studies/constrained/trials", timeout=30).json()
    by_view = {v["number"]: v for v in page["trials"]}
    for t, (_, _, feasible) in zip(trials, CANDIDATES, strict=True):
        view = by_view[t.number]
        assert view["state"] == "complete"
        assert list(view["constraints"]) == ["fallback_share", "check_violation"]
        assert view["constraints"] == pytest.approx(t.constraints)
        assert (view["reason"] is None) == feasible
        if not feasible:
            assert view["reason"] == t.user_attrs["infeasible_reason"]
        assert "constraint" not in view["attrs"] and "infeasible_reason" not in view["attrs"]
    assert "note: constraints (fallback_share, check_violation; <= 0 feasible): 2 completed " in (
        stdout
    )
    assert "2 infeasible — left out of the Pareto front" in stdout


@pytest.mark.parametrize("legacy", [False, True], ids=["new", "stored-before-the-field"])
def test_a_study_without_constraints_prunes_and_reports_as_before(
    tmp_path: Path, legacy: bool
) -> None:
    url, trials = _run(tmp_path, "plain", legacy=legacy)
    stored = load_study("plain", make_storage(url), worker_seed=0).user_attrs[SPEC_ATTR]
    assert ("constraints" in stored) is not legacy
    assert [t.state == TrialState.COMPLETE for t in trials] == [c[2] for c in CANDIDATES]
    assert all(t.constraints == {} for t in trials)
    assert all("constraint" not in t.user_attrs for t in trials)
    stdout, summary = _cli_report(url, "plain", tmp_path / "report")
    assert summary["constraints"] is None
    assert summary["counts"]["PRUNED"] == 2 and summary["counts"]["COMPLETE"] == 2
    assert "constraints (" not in stdout
    assert all("constraints" not in row for row in summary["pareto_trials"])


def test_constraints_are_stored_by_name_and_every_sampler_reads_them() -> None:
    """Optuna's own readings: ``trial.constraints`` and the split of TPE (the default
    sampler, nothing configured) into infeasible and feasible trials."""
    from optuna.samplers._tpe.sampler import _get_infeasible_trial_score

    study = optuna.create_study(directions=["minimize", "minimize"], sampler=make_sampler(0))
    trial = study.ask()
    set_trial_constraints(trial, [0.25, -0.5])
    study.tell(trial, [1.0, 1.0])
    ok = study.ask()
    set_trial_constraints(ok, [-0.1, -0.5])
    study.tell(ok, [2.0, 2.0])
    pruned = study.ask()
    study.tell(pruned, state=TrialState.PRUNED)
    a, b, c = study.get_trials(deepcopy=False)
    assert a.constraints == {"fallback_share": 0.25, "check_violation": -0.5}
    assert _get_infeasible_trial_score(a) == pytest.approx(0.25)
    assert _get_infeasible_trial_score(b) == 0 and c.constraints == {}
    # the infeasible trial dominates by its values, but is not on Optuna's front
    assert [t.number for t in study.best_trials] == [1]
    with pytest.raises(ValueError, match="expected 2 constraint values"):
        set_trial_constraints(study.ask(), [0.1])


def test_a_study_stored_with_constraints_func_reads_by_name() -> None:
    """Before Trial.set_constraint, the values were one list (keys "0", "1")."""
    from optuna.study._constrained_optimization import _CONSTRAINTS_KEY

    study = optuna.create_study(directions=["minimize", "minimize"])
    trial = study.ask()
    study._storage.set_trial_system_attr(trial._trial_id, _CONSTRAINTS_KEY, (0.25, -0.5))
    study.tell(trial, [1.0, 1.0])
    (t,) = study.get_trials(deepcopy=False)
    assert t.constraints == {"0": 0.25, "1": -0.5}
    assert named_constraints(t) == {"fallback_share": 0.25, "check_violation": -0.5}
