"""``tuner.report.write_report`` and ``ocptune report`` on a small real study.

The study is built with a plain ask/tell loop over :class:`tuner.objective.Evaluator` (no
worker code): 12 trials of 3 s closed loops on the RK4 plant, about 10 s. What is checked
comes from outside the report: the Pareto set against ``study.best_trials`` and a brute
force dominance check, the filter against the stored ratios.
"""

from __future__ import annotations

import csv
import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

import optuna
import pytest
from optuna.trial import FrozenTrial, TrialState

from ocptune.service.cli import main
from ocptune.tuner.errors import InfeasibleCandidate
from ocptune.tuner.objective import Evaluator
from ocptune.tuner.report import HORIZON_PARAM, MIN_IMPORTANCE_TRIALS, AnalysisError, write_report
from ocptune.tuner.space import SearchSpace
from ocptune.tuner.spec import StudySpec
from ocptune.tuner.study import create_study

pytestmark = pytest.mark.filterwarnings("ignore::optuna.exceptions.ExperimentalWarning")

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
STUDY = "t"
SPACE = SearchSpace(nodes=(1, 2), intervals=(1, 3), horizon_bounds=(0.5, 3.0))
PERIOD = 0.1  # [s] Δt of the OOS scenarios
#: a known N_l = 1, 3-interval trial (seed remark 5.3.8 in miniature), enqueued first
KNOWN_MS3 = SPACE.params_for((0.3, 0.6, 0.9), PERIOD, n_nodes=1)


def build_study(
    directory: Path, *, n_trials: int = 12, enqueue: tuple[dict[str, Any], ...] = (KNOWN_MS3,)
) -> tuple[optuna.Study, str]:
    """A small ocptune study evaluated in this process; returns it and its storage URL."""
    storage = f"sqlite:///{directory}/s.db"
    spec = StudySpec(
        scenarios=("oos_tracking", "oos_hybrid"),
        scenario_options={"oos_tracking": {"plant": "rk4"}, "oos_hybrid": {"plant": "rk4"}},
        sim_time=3.0,
        n_trials=n_trials,
        space=SPACE,
    )
    evaluator = Evaluator(spec)
    study = create_study(STUDY, storage, spec, evaluator=evaluator)
    for params in enqueue:
        study.enqueue_trial(params)
    period = study.user_attrs["control_period"]
    assert period == PERIOD  # the enqueued parameters were made for it
    for _ in range(spec.n_trials):
        trial = study.ask()
        candidate = spec.space.suggest(trial, period)
        try:
            ev = evaluator.evaluate(candidate, study.user_attrs["baseline"])
        except InfeasibleCandidate as exc:
            for key, value in exc.attrs.items():
                trial.set_user_attr(key, value)
            trial.set_user_attr("prune_reason", exc.reason)
            study.tell(trial, state=TrialState.PRUNED)
            continue
        for key, value in ev.attrs.items():
            trial.set_user_attr(key, value)
        study.tell(trial, ev.values)
    return study, storage


@pytest.fixture(scope="module")
def built(tmp_path_factory: pytest.TempPathFactory) -> tuple[optuna.Study, str]:
    return build_study(tmp_path_factory.mktemp("study"))


@pytest.fixture(scope="module")
def report(
    built: tuple[optuna.Study, str], tmp_path_factory: pytest.TempPathFactory
) -> tuple[dict[str, Any], Path]:
    out = tmp_path_factory.mktemp("report")
    return write_report(built[0], out), out


def complete(study: optuna.Study) -> list[FrozenTrial]:
    return study.get_trials(states=(TrialState.COMPLETE,))


def dominates(a: FrozenTrial, b: FrozenTrial) -> bool:
    return all(x <= y for x, y in zip(a.values, b.values, strict=True)) and a.values != b.values


def copy_study(
    study: optuna.Study,
    keep: Callable[[FrozenTrial], bool] = lambda t: True,
    attrs: Callable[[FrozenTrial], dict[str, Any]] = lambda t: {},
    values: Callable[[FrozenTrial], list[float] | None] = lambda t: None,
    state: Callable[[FrozenTrial], TrialState] = lambda t: t.state,
) -> optuna.Study:
    """An in-memory copy with some trials, changed user attrs, states and (complete trials)
    values (finished trials are read-only in a storage, so they are recreated)."""
    new = optuna.create_study(directions=study.directions)
    for key, value in study.user_attrs.items():
        new.set_user_attr(key, value)
    for t in study.trials:
        if keep(t):
            new_state = state(t)
            new.add_trial(
                optuna.trial.create_trial(
                    state=new_state,
                    params=t.params,
                    distributions=t.distributions,
                    values=(values(t) or t.values) if new_state == TrialState.COMPLETE else None,
                    user_attrs={**t.user_attrs, **attrs(t)},
                )
            )
    return new


#: prune reasons set by hand in `hand_made`, and their kinds (numbers as #) written out
HAND_REASONS = (
    "3 of 30 solves failed",
    "12 of 30 solves failed",
    "the horizon 0.4 s is shorter than 0.5 s",
)
HAND_KINDS = {"# of # solves failed": 2, "the horizon # s is shorter than # s": 1}


@pytest.fixture(scope="module")
def hand_made(
    built: tuple[optuna.Study, str], tmp_path_factory: pytest.TempPathFactory
) -> tuple[optuna.Study, dict[str, Any], list[int], list[int]]:
    """The fixture's completed trials with values and states set by hand, and its report.

    The first six lie on a front (J1 = 1..6, J2 = 6..1), the first of them with a tracking
    cost ratio of 1.5 (removed by the filter, the others 0.9); the last three are PRUNED
    with HAND_REASONS; the rest are dominated (50, 50).
    """
    study, _ = built
    done = [t.number for t in complete(study)]
    assert len(done) >= 9, "the fixture study needs 9 completed trials"
    on_line, pruned = done[:6], done[-3:]
    reasons = dict(zip(pruned, HAND_REASONS, strict=True))

    def attrs(t: FrozenTrial) -> dict[str, Any]:
        out: dict[str, Any] = {"oos_tracking_cost_ratio": 1.5 if t.number == on_line[0] else 0.9}
        if t.number in reasons:
            out["prune_reason"] = reasons[t.number]
        return out

    copy = copy_study(
        study,
        keep=lambda t: t.number in done,
        attrs=attrs,
        values=lambda t: (
            [float(1 + on_line.index(t.number)), float(6 - on_line.index(t.number))]
            if t.number in on_line
            else [50.0, 50.0]
        ),
        state=lambda t: TrialState.PRUNED if t.number in reasons else TrialState.COMPLETE,
    )
    summary = write_report(copy, tmp_path_factory.mktemp("hand_made"))
    return copy, summary, on_line, pruned


# ------------------------------------------------------------------------------------------
# write_report
# ------------------------------------------------------------------------------------------


def test_the_fixture_study_has_the_known_trial(built) -> None:
    study, _ = built
    first = study.trials[0]
    assert first.params == KNOWN_MS3
    assert first.state == TrialState.COMPLETE, first.user_attrs.get("prune_reason")
    assert first.user_attrs["borders"] == pytest.approx([0.0, 0.3, 0.9, 1.8], abs=1e-12)


def test_files_are_written_and_pngs_are_pngs(report) -> None:
    summary, out = report
    assert summary["study"] == STUDY
    assert {"pareto.png", "horizon.png", "pareto.csv", "summary.json"} <= set(summary["files"])
    for name in summary["files"]:
        path = out / name
        assert path.is_file() and path.stat().st_size > 0, name
        if name.endswith(".png"):
            assert path.read_bytes()[:8] == PNG_MAGIC, name
    assert json.loads((out / "summary.json").read_text()) == summary
    assert sorted(p.name for p in out.iterdir()) == sorted(summary["files"])


def test_counts_and_prune_reasons_of_a_hand_made_study(built, hand_made) -> None:
    study, _ = built
    _, summary, _, pruned = hand_made
    n_done = len(complete(study))
    assert summary["counts"] == {
        **{s.name: 0 for s in TrialState},
        "COMPLETE": n_done - 3,
        "PRUNED": 3,
    }
    assert summary["pruned"] == [
        {"number": n, "reason": r} for n, r in zip(pruned, HAND_REASONS, strict=True)
    ]
    assert summary["prune_reasons"] == HAND_KINDS


def test_pareto_trials_are_optunas_best_trials_and_non_dominated(built, report) -> None:
    study, _ = built
    summary, out = report
    numbers = [row["number"] for row in summary["pareto_trials"]]
    assert sorted(numbers) == sorted(t.number for t in study.best_trials)
    done = complete(study)
    front = [t for t in done if t.number in numbers]
    for p in front:
        assert not any(dominates(q, p) for q in done), p.number
    for t in done:
        if t.number not in numbers:
            assert any(dominates(p, t) for p in front), t.number
    with (out / "pareto.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    assert [int(r["number"]) for r in rows] == numbers
    for row, t in zip(summary["pareto_trials"], front, strict=True):
        assert (row["J1"], row["J2"]) == tuple(t.values)
        assert row["borders"] == pytest.approx(t.user_attrs["borders"])
        assert row["oos_tracking_cost_ratio"] == t.user_attrs["oos_tracking_cost_ratio"]


def test_a_front_with_ties_is_optunas_best_trials() -> None:
    """``pareto_front_of`` on 600 trials whose objectives lie on a coarse grid (equal J1,
    equal J2, equal pairs, a J2 that stops falling as J1 grows), with and without a memo,
    and after trials were added: the trials Optuna calls best, and no other."""
    import random

    from optuna.distributions import CategoricalDistribution, FloatDistribution, IntDistribution

    from ocptune.tuner.report import pareto_front_of

    space, period = SearchSpace(intervals=(1, 1), length_bounds=(0.1, 1.0)), 0.1
    t_lo, t_hi = space.horizon_range(1, period)
    dists = {
        "n_nodes": CategoricalDistribution(list(space.nodes)),
        "n_intervals": IntDistribution(1, 1),
        "horizon_k1": FloatDistribution(t_lo, t_hi),
    }
    params = space.params_for([0.5], period, n_nodes=space.nodes[0])
    rng = random.Random(3)
    study = optuna.create_study(directions=["minimize", "minimize"])
    memo: dict[int, Any] = {}
    for n in (300, 300):
        study.add_trials(
            [
                optuna.trial.create_trial(
                    params=params, distributions=dists, values=[a / 4, (max(12 - a, 4) + b) / 4]
                )
                for a, b in ((rng.randint(0, 12), rng.randint(0, 3)) for _ in range(n))
            ]
        )
        trials = complete(study)
        best = sorted(t.number for t in study.best_trials)
        for kept in (None, memo):
            front = pareto_front_of("ties", trials, space, period, memo=kept)
            assert sorted(t.number for t in front.trials) == best
    values = [tuple(t.values) for t in study.best_trials]
    assert len(memo) == 600 and 1 < len(set(values)) < len(values)  # ties on the front


def test_best_group_has_the_most_filtered_pareto_trials(hand_made) -> None:
    """The best (N_l, N_int) from outside the report: the brute-force front of the trials
    the filter keeps, counted per group, ties to the lowest J2."""
    copy, summary, on_line, _ = hand_made
    done = complete(copy)
    kept = [t for t in done if t.user_attrs["oos_tracking_cost_ratio"] <= 1]
    front = [t for t in kept if not any(dominates(q, t) for q in kept)]
    assert sorted(t.number for t in front) == sorted(on_line[1:])

    def group(t: FrozenTrial) -> tuple[int, int]:
        return (t.params["n_nodes"], t.params["n_intervals"])

    members: dict[tuple[int, int], list[float]] = {}
    for t in front:
        members.setdefault(group(t), []).append(t.values[1])
    expected = min(members, key=lambda g: (-len(members[g]), min(members[g])))
    best = summary["best_group"]
    assert (best["n_nodes"], best["n_intervals"], best["basis"]) == (*expected, "filtered")
    assert (best["n_pareto"], best["min_J2"]) == (len(members[expected]), min(members[expected]))
    full = {t.number for t in done if not any(dominates(q, t) for q in done)}
    assert full == set(on_line)
    for g in summary["groups"]:
        key = (g["n_nodes"], g["n_intervals"])
        assert g["n_pareto"] == sum(group(t) == key for t in done if t.number in full)
        assert g["n_pareto_filtered"] == len(members.get(key, ()))
    # per-group figures for the groups with enough trials, the best one included (none for
    # the others: tests/test_report_budget.py)
    for g in summary["groups"]:
        tag = f"l{g['n_nodes']}_int{g['n_intervals']}"
        figures = {f"horizon_{tag}.png", f"lengths_{tag}_J1.png", f"lengths_{tag}_J2.png"}
        assert (figures <= set(summary["files"])) == (g["n_trials"] >= 3), tag


def test_importances_are_computed_or_skipped_with_a_reason(report) -> None:
    summary, _ = report
    for n_int, entry in summary["importances"].items():
        if "skipped" in entry:
            assert entry["n_trials"] < MIN_IMPORTANCE_TRIALS or len(entry["params"]) < 2
            assert any(f"N_int = {n_int} skipped" in note for note in summary["notes"])
        else:
            for objective in ("J1", "J2"):
                assert set(entry[objective]) == set(entry["params"])
                assert sum(entry[objective].values()) == pytest.approx(1.0)
        # N_l, T and the lengths in seconds, not the sampled horizon and shares
        lengths = {f"Δt_adp,{i} [s]" for i in range(1, int(n_int) + 1)} if n_int != "1" else set()
        assert set(entry["params"]) <= {"n_nodes", HORIZON_PARAM, *lengths}, entry["params"]


def test_the_tracking_filter_removes_exactly_the_trials_with_cost_ratio_above_one(
    built, tmp_path: Path
) -> None:
    study, _ = built
    done = [t.number for t in complete(study)]
    worse, even = done[1:3], done[3]  # ratios set by hand: 1.25 (two), 1.0 (one), 0.9
    ratio = {n: 1.25 if n in worse else 1.0 if n == even else 0.9 for n in done}
    # pruned trials (how many depends on the machine's load) have no ratio and stay out
    copy = copy_study(study, attrs=lambda t: {"oos_tracking_cost_ratio": ratio.get(t.number, 0.9)})
    summary = write_report(copy, tmp_path)
    assert summary["filter"]["scenario"] == "oos_tracking"  # the spec's first by default
    assert summary["filter"]["removed"] == sorted(worse)
    assert summary["filter"]["kept"] == sorted(set(done) - set(worse))  # 1.0 is kept
    kept = [t for t in complete(copy) if t.number in summary["filter"]["kept"]]
    front = set(summary["filter"]["pareto"])
    for t in kept:
        assert (t.number in front) == (not any(dominates(q, t) for q in kept))


def test_the_filter_scenario_is_configurable(built, tmp_path: Path) -> None:
    study, _ = built
    done = [t.number for t in complete(study)]
    worse = done[:2]  # by hand: hybrid ratio 1.1 for two trials; tracking 1.5 for all
    copy = copy_study(
        study,
        attrs=lambda t: {
            "oos_hybrid_cost_ratio": 1.1 if t.number in worse else 0.95,
            "oos_tracking_cost_ratio": 1.5,
        },
    )
    summary = write_report(copy, tmp_path, filter_scenario="oos_hybrid")
    assert summary["filter"]["rule"] == "oos_hybrid_cost_ratio <= 1"
    assert summary["filter"]["removed"] == sorted(worse)
    with pytest.raises(AnalysisError, match="oos_tracking"):
        write_report(study, tmp_path, filter_scenario="oos_hybrid_offset")


def test_too_few_trials_skip_importances_and_a_running_trial_is_counted(
    built, tmp_path: Path
) -> None:
    study, _ = built
    first = [t.number for t in complete(study)][: MIN_IMPORTANCE_TRIALS - 1]
    copy = copy_study(study, keep=lambda t: t.number in first)
    copy.ask()  # a running study: one trial in progress
    summary = write_report(copy, tmp_path)
    assert summary["counts"]["RUNNING"] == 1
    assert summary["counts"]["COMPLETE"] == len(first)
    assert summary["importances"] and all("skipped" in e for e in summary["importances"].values())
    assert "importances.png" not in summary["files"]
    assert (tmp_path / "pareto.png").read_bytes()[:8] == PNG_MAGIC


def test_a_study_without_completed_trials_gets_a_summary(built, tmp_path: Path) -> None:
    study, _ = built
    copy = copy_study(study, keep=lambda t: t.state != TrialState.COMPLETE)
    summary = write_report(copy, tmp_path)
    assert summary["pareto_trials"] == [] and summary["best_group"] is None
    assert "no completed trial: no figures" in summary["notes"]
    assert not any(name.endswith(".png") for name in summary["files"])
    assert (tmp_path / "summary.json").is_file()


# ------------------------------------------------------------------------------------------
# ocptune report
# ------------------------------------------------------------------------------------------


def run(capsys: pytest.CaptureFixture[str], *argv: str) -> tuple[int, str, str]:
    code = main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


def test_cli_report_json(built, tmp_path: Path, capsys) -> None:
    study, storage = built
    code, out, err = run(
        capsys, "report", "--study", STUDY, "--storage", storage, "--out", str(tmp_path), "--json"
    )
    assert code == 0, err
    summary = json.loads(out)
    assert sorted(r["number"] for r in summary["pareto_trials"]) == sorted(
        t.number for t in study.best_trials
    )
    assert (tmp_path / "pareto.png").read_bytes()[:8] == PNG_MAGIC


def test_cli_report_table(built, tmp_path: Path, capsys) -> None:
    _, storage = built
    code, out, err = run(
        capsys, "report", "--study", STUDY, "--storage", storage, "--out", str(tmp_path)
    )
    assert code == 0, err
    assert "Pareto trials" in out and "best (N_l, N_int)" in out


@pytest.mark.parametrize(
    ("study", "storage", "out", "extra", "message"),
    [
        ("nope", None, None, (), "No study named 'nope'"),
        (STUDY, "sqlite:///{tmp}/missing.db", None, (), "No database file"),
        (STUDY, None, "{tmp}/file.txt/sub", (), "cannot write into the `--out` directory"),
        (STUDY, None, None, ("--filter-scenario", "pendulum1"), "filter_scenario"),
    ],
    ids=["unknown-study", "missing-database", "out-not-writable", "unknown-filter-scenario"],
)
def test_cli_report_bad_input_exits_2(
    built, tmp_path: Path, capsys, study, storage, out, extra, message
) -> None:
    (tmp_path / "file.txt").write_text("not a directory")
    storage = built[1] if storage is None else storage.format(tmp=tmp_path)
    out = str(tmp_path / "out") if out is None else out.format(tmp=tmp_path)
    code, _, err = run(
        capsys, "report", "--study", study, "--storage", storage, "--out", out, *extra
    )
    assert code == 2
    assert err.startswith("error: ") and message in err
    assert not (tmp_path / "missing.db").exists()  # a mistyped path creates no database
