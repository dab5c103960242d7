"""Multi-fidelity (``StudySpec.short_time``): a candidate stops after a dominated short run.

The truth is outside the evaluator: a short run must be the closed loop simulated that long
(:func:`simulate` with ``sim_time = short_time``), a candidate that goes on must score as
it scores in a study without the rule (its J2 is deterministic), and the rule must stop
exactly the candidates that a front trial's short-run objectives, times ``1 + margin``,
dominate. ``pendulum1`` shortened to 0.3 s with short runs of 0.1 s.
"""

from __future__ import annotations

import dataclasses
import warnings

import optuna
import pytest
from optuna.trial import TrialState

from ocptune.sim.runner import ClosedLoop, simulate
from ocptune.storage import make_storage
from ocptune.tuner import fidelity
from ocptune.tuner.errors import DominatedCandidate, InvalidStudySpecError
from ocptune.tuner.objective import Evaluator
from ocptune.tuner.space import Candidate, derive_space
from ocptune.tuner.spec import StudySpec
from ocptune.tuner.study import create_study, load_study
from ocptune.tuner.worker import run_worker

pytestmark = [
    pytest.mark.filterwarnings("ignore::optuna.exceptions.ExperimentalWarning"),
    pytest.mark.filterwarnings("ignore:Heartbeat of storage:UserWarning"),
    pytest.mark.filterwarnings("ignore::RuntimeWarning"),
]

SCENARIO = "pendulum1"
SHORT = 0.1
CANDIDATE = Candidate(n_nodes=2, lengths=(0.05, 0.1))
FAST = {"heartbeat_interval": 1, "grace_period": 3}


def spec(short_time: float | None = SHORT, **kwargs) -> StudySpec:
    return StudySpec(
        scenarios=(SCENARIO,),
        space=derive_space((SCENARIO,)),
        sim_time=0.3,
        short_time=short_time,
        **kwargs,
    )


@pytest.fixture(scope="module")
def evaluators() -> dict[str, Evaluator]:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        short, plain = Evaluator(spec()), Evaluator(spec(None))
        short.local_baseline()
        plain.local_baseline()
    return {"short": short, "plain": plain}


def test_the_baseline_has_its_short_run_from_the_same_loop(evaluators) -> None:
    ev = evaluators["short"]
    base = ev.local_baseline()[SCENARIO]
    scenario = ev.scenarios[SCENARIO]
    config = ev.spec.baseline_config()
    whole, short = (
        simulate(scenario, config, sim_time=0.3),
        simulate(scenario, config, sim_time=SHORT),
    )
    assert base["closed_loop_cost"] == whole.closed_loop_cost
    assert base["short"]["closed_loop_cost"] == short.closed_loop_cost
    assert base["short"]["n_steps"] == short.summary()["n_steps"] < base["n_steps"]
    assert "short" not in evaluators["plain"].local_baseline()[SCENARIO]


def test_a_candidate_that_goes_on_scores_as_without_the_rule(evaluators) -> None:
    ev, plain = evaluators["short"], evaluators["plain"]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        kept = ev.evaluate(CANDIDATE, ev.local_baseline(), short_front=[])
        reference = plain.evaluate(CANDIDATE, plain.local_baseline())
        short = simulate(ev.scenarios[SCENARIO], ev.config(CANDIDATE), sim_time=SHORT)
    # J2 is deterministic: the continued loop is the uninterrupted one
    assert kept.values[1] == reference.values[1]
    assert kept.attrs[SCENARIO]["closed_loop_cost"] == reference.attrs[SCENARIO]["closed_loop_cost"]
    j1_short, j2_short = kept.attrs[fidelity.SHORT_VALUES_ATTR]
    base_short = ev.local_baseline()[SCENARIO]["short"]
    assert j2_short == short.closed_loop_cost / base_short["closed_loop_cost"]
    assert j1_short > 0 and kept.attrs[fidelity.SHORT_RUN_ATTR]["time_s"] == SHORT


def test_the_rule_stops_exactly_what_the_front_dominates_by_the_margin(
    evaluators, monkeypatch: pytest.MonkeyPatch
) -> None:
    ev = evaluators["short"]
    baseline = ev.local_baseline()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        j2 = ev.evaluate(CANDIDATE, baseline, short_front=[]).attrs[fidelity.SHORT_VALUES_ATTR][1]
        finished = []
        real = ClosedLoop.finish

        def finish(self):
            finished.append(self.scenario.name)
            return real(self)

        monkeypatch.setattr(ClosedLoop, "finish", finish)
        # J1 of the front trial far below (timing is noisy), J2 × 1.05 just inside or out
        inside = [(3, (1e-9, j2 / 1.05 * 1.001))]
        assert ev.evaluate(CANDIDATE, baseline, short_front=inside).values[1] > 0
        assert finished == [SCENARIO]
        finished.clear()
        beyond = [(3, (1e-9, j2 / 1.05 * 0.999))]
        with pytest.raises(DominatedCandidate, match=r"short run.*trial 3's") as info:
            ev.evaluate(CANDIDATE, baseline, short_front=beyond)
    assert finished == []  # stopped at the short run: the rest of the loop never ran
    assert info.value.attrs[fidelity.SHORT_VALUES_ATTR][1] == pytest.approx(j2)
    assert "0.1 s short run" in info.value.reason


def test_dominating_is_pareto_dominance_after_the_margin() -> None:
    front = [(1, (1.0, 2.0)), (2, (2.0, 1.0))]
    assert fidelity.dominating(front, (1.2, 2.2), 0.1) == (1, (1.0, 2.0))
    assert fidelity.dominating(front, (2.3, 1.2), 0.1) == (2, (2.0, 1.0))
    assert fidelity.dominating(front, (1.05, 2.5), 0.1) is None  # J1 within the margin
    assert fidelity.dominating(front, (1.5, 2.0), 0.1) is None  # J2 within the margin
    assert fidelity.dominating(front, (1.1, 2.3), 0.1) == (1, (1.0, 2.0))
    assert fidelity.dominating([], (9.0, 9.0), 0.0) is None


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"short_time": 0.3}, "short_time < sim_time"),
        ({"short_time": 0.0}, "short_time > 0"),
        ({"short_time": "5"}, "number of seconds"),
        ({"short_margin": -0.1}, "short_margin >= 0"),
        ({"short_margin": True}, "short_margin >= 0"),
    ],
)
def test_bad_short_run_options_are_refused(kwargs, match) -> None:
    with pytest.raises(InvalidStudySpecError, match=match):
        spec(**{"short_time": SHORT, **kwargs})


def test_a_short_run_as_long_as_a_scenario_is_refused() -> None:
    # pendulum1 lasts 2 s: without sim_time a short run of 2 s would be the whole run
    whole = StudySpec(scenarios=(SCENARIO,), space=derive_space((SCENARIO,)), short_time=2.0)
    with pytest.raises(InvalidStudySpecError, match=r"short_time < 2.*pendulum1.*whole run"):
        Evaluator(whole)
    Evaluator(dataclasses.replace(whole, short_time=1.5))  # shorter: fine


def test_a_spec_stored_before_the_option_reads_without_it() -> None:
    stored = spec().as_dict()
    assert StudySpec.from_dict(stored) == spec()
    del stored["short_time"], stored["short_margin"]
    old = StudySpec.from_dict(stored)
    assert old.short_time is None and old.short_margin == 0.05


def test_a_study_prunes_the_dominated_and_names_the_trial_that_dominated(tmp_path) -> None:
    url = f"sqlite:///{tmp_path / 'study.db'}"
    storage = make_storage(url, create_tables=True, **FAST)
    # a candidate known to run clean first, then the sampler's
    known = [{"n_nodes": CANDIDATE.n_nodes, "lengths": list(CANDIDATE.lengths)}]
    study = create_study("mf", storage, spec(n_trials=6), enqueue=known)
    # a front trial whose short run no real candidate can match: every candidate whose
    # short run ends (not stopped as infeasible) must be stopped as dominated by it
    study.add_trial(
        optuna.trial.create_trial(
            values=[0.01, 0.01], user_attrs={fidelity.SHORT_VALUES_ATTR: [0.01, 0.01]}
        )
    )
    (front,) = [t.number for t in study.get_trials() if t.state == TrialState.COMPLETE]
    # the evaluation process of a worker (the default trial time limit): the front goes
    # to it with each candidate
    report = run_worker("mf", url, artifact_dir=tmp_path / "a", storage_options=FAST)
    assert report.failed == 0 and report.completed == 0, report
    trials = load_study("mf", make_storage(url), worker_seed=0).get_trials(deepcopy=False)
    evaluated = [t for t in trials if t.number != front]
    assert len(evaluated) == 5 and all(t.state == TrialState.PRUNED for t in evaluated)
    first = next(t for t in evaluated if t.params == study.trials[0].params)
    for t in evaluated:
        reason = t.user_attrs["prune_reason"]
        if "dominated" not in reason:
            assert t is not first and ("fallbacks" in reason or "plant checks" in reason)
            continue
        assert f"trial {front}'s (0.01, 0.01)" in reason
        assert len(t.user_attrs[fidelity.SHORT_VALUES_ATTR]) == 2
        assert SCENARIO not in t.user_attrs  # nothing of the full run: it never ran
    assert "dominated" in first.user_attrs["prune_reason"]  # the known-clean candidate


def test_tune_short_time_stores_the_rule_and_runs_it(tmp_path, capsys) -> None:
    from ocptune.service.cli import main
    from ocptune.tuner.study import study_spec

    url = f"sqlite:///{tmp_path / 'cli.db'}"
    argv = ["tune", "--study", "cli-mf", "--storage", url, "--scenarios", SCENARIO]
    argv += ["--sim-time", "0.2", "--short-time", "0.05", "--short-margin", "0.1"]
    argv += ["--trials", "3", "--artifacts", str(tmp_path / "a"), "--json"]
    assert main(argv) == 0, capsys.readouterr().err
    study = load_study("cli-mf", make_storage(url), worker_seed=0)
    stored = study_spec(study)
    assert (stored.short_time, stored.short_margin) == (0.05, 0.1)
    # every candidate that went on, or was stopped as dominated, has its short run (one
    # pruned as infeasible within it, by its stop rule, has none)
    for t in study.trials:
        reason = t.user_attrs.get("prune_reason", "")
        if t.state == TrialState.COMPLETE or "dominated" in reason:
            assert len(t.user_attrs[fidelity.SHORT_VALUES_ATTR]) == 2, reason
