"""The recommendation (``tuner.report.recommend``) on hand-made studies.

Each study's trials are configurations of its space with objectives set by hand, so the
expected pick is computed here from the values alone: the brute-force Pareto front, the
lowest J2 within the J1 budget, and — when no trial meets it — the knee as the front point
farthest from the line through the front's extremes (perpendicular distance, normalised
objectives). ``ocptune report`` and ``pareto_front`` must recommend the same trial.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from pathlib import Path

import optuna
import pytest
from optuna.trial import TrialState

from ocptune.service.cli import main
from ocptune.tuner import (
    AnalysisError,
    SearchSpace,
    StudySpec,
    configuration_params,
    create_study,
    describe_configuration,
    pareto_front,
    recommend,
)

pytestmark = pytest.mark.filterwarnings("ignore::optuna.exceptions.ExperimentalWarning")

SPACE = SearchSpace(
    nodes=(1, 2), intervals=(1, 3), length_bounds=(0.1, 1.0), horizon_bounds=(0.3, 2.0)
)
#: (N_l, borders [s], J1, J2): a tracking study in miniature
WITHIN = [
    (1, [0, 0.3, 0.8], 0.6, 0.95),
    (2, [0, 0.5], 0.9, 0.90),  # the lowest J2 with J1 <= 1
    (2, [0, 0.4, 0.9, 1.5], 1.9, 0.70),  # the lowest J2 of all, twice the baseline's time
    (1, [0, 0.5], 0.5, 1.2),
    (1, [0, 0.2, 0.7], 0.95, 0.99),  # dominated by trial 1
]
#: every J1 above the budget: the knee decides
SLOW = [
    (1, [0, 0.5], 1.1, 1.0),
    (2, [0, 0.3, 0.8], 1.3, 0.5),
    (2, [0, 0.4, 0.9, 1.5], 2.0, 0.45),
    (1, [0, 0.6, 1.2], 3.0, 0.4),
    (2, [0, 0.7], 2.5, 0.9),  # dominated
]


def hand_study(
    directory: Path, points: Sequence[tuple[int, list[float], float, float]], name: str = "hand"
) -> tuple[optuna.Study, str]:
    """A study whose trials are ``points`` (COMPLETE), plus one PRUNED and one FAIL trial
    with better values than any (they must be ignored)."""
    url = f"sqlite:///{directory}/{name}.db"
    spec = StudySpec(scenarios=("pendulum1",), sim_time=0.1, space=SPACE, n_trials=20)
    study = create_study(name, url, spec, measure_baseline=False)
    period = study.user_attrs["control_period"]
    for n_nodes, borders, j1, j2 in [*points, (1, [0, 0.5], 0.1, 0.1), (1, [0, 0.4], 0.1, 0.1)]:
        study.enqueue_trial(
            configuration_params(SPACE, period, {"n_nodes": n_nodes, "borders": borders})
        )
        trial = study.ask()
        candidate = SPACE.suggest(trial, period)
        trial.set_user_attr("borders", list(candidate.borders))
        trial.set_user_attr("J1_study", j1)
        done = len(study.trials) - 1
        if done < len(points):
            study.tell(trial, [j1, j2])
        else:
            study.tell(trial, state=TrialState.PRUNED if done == len(points) else TrialState.FAIL)
    return study, url


def front(points: Sequence[tuple[int, list[float], float, float]]) -> list[int]:
    """Indices (= trial numbers) of the non-dominated points, brute force."""
    return [
        i
        for i, (_, _, a1, a2) in enumerate(points)
        if not any(b1 <= a1 and b2 <= a2 and (b1, b2) != (a1, a2) for _, _, b1, b2 in points)
    ]


def test_the_lowest_j2_within_the_real_time_budget(tmp_path: Path) -> None:
    study, _ = hand_study(tmp_path, WITHIN)
    for budget in (1.0, 0.7, 2.0):
        expected = min(
            (i for i, p in enumerate(WITHIN) if p[2] <= budget), key=lambda i: WITHIN[i][3]
        )
        rec = recommend(study, budget=budget)
        assert rec is not None and (rec.trial.number, rec.rule) == (expected, "budget"), budget
        assert rec.trial.number in front(WITHIN)
    rec = recommend(study)
    assert rec is not None and rec.trial.number == 1
    assert rec.trial.description == "LGR-LOC* N_l = 2 (adapted trapezoidal), 1 interval: 0.5 s"
    assert (rec.trial.J1, rec.trial.J2) == (0.9, 0.9)
    assert "J1 ≤ 1" in rec.reason
    assert rec.as_dict()["trial"]["borders"] == pytest.approx([0.0, 0.5])
    with pytest.raises(AnalysisError, match="budget > 0"):
        recommend(study, budget=0)


def perpendicular_knee(points: Sequence[tuple[int, list[float], float, float]]) -> int:
    """The front point farthest from the line through the front's two extremes, on the
    side of the ideal point, both objectives scaled to [0, 1] over the front."""
    members = front(points)
    j1 = {i: points[i][2] for i in members}
    j2 = {i: points[i][3] for i in members}
    x = {i: (j1[i] - min(j1.values())) / (max(j1.values()) - min(j1.values())) for i in members}
    y = {i: (j2[i] - min(j2.values())) / (max(j2.values()) - min(j2.values())) for i in members}
    a = min(members, key=lambda i: j1[i])  # fastest end
    b = min(members, key=lambda i: j2[i])  # cheapest end
    (ax, ay), (bx, by) = (x[a], y[a]), (x[b], y[b])

    def below(i: int) -> float:  # signed distance, positive on the origin's side
        cross = (bx - ax) * (y[i] - ay) - (by - ay) * (x[i] - ax)
        origin = (bx - ax) * (0 - ay) - (by - ay) * (0 - ax)
        return math.copysign(1.0, origin) * cross / math.hypot(bx - ax, by - ay)

    return max(members, key=below)


def test_without_a_trial_within_the_budget_the_knee_of_the_front(tmp_path: Path) -> None:
    study, _ = hand_study(tmp_path, SLOW)
    expected = perpendicular_knee(SLOW)
    assert expected == 1  # by eye: (1.3, 0.5) is where the front bends
    rec = recommend(study)
    assert rec is not None and (rec.trial.number, rec.rule) == (expected, "knee")
    assert "knee" in rec.reason
    # with a budget the rule comes back
    rec = recommend(study, budget=2.0)
    assert rec is not None and (rec.trial.number, rec.rule) == (2, "budget")

    # two points on the front are both on the line: the one nearest the budget
    pair, _ = hand_study(tmp_path, [SLOW[0], SLOW[3]], name="pair")
    rec = recommend(pair)
    assert rec is not None and (rec.trial.number, rec.rule) == (0, "knee")


def test_configurations_in_words() -> None:
    assert (
        describe_configuration(1, [0, 0.6, 2.1, 4.6])
        == "multiple shooting, 3 intervals: 0.6 s, 1.5 s, 2.5 s"
    )
    assert describe_configuration(3, [0, 0.123456, 1.0]) == (
        "LGR-LOC* N_l = 3 (adapted Hermite-Simpson), 2 intervals: 0.123 s, 0.877 s"
    )
    assert (
        describe_configuration(4, [0.0, 2.5])
        == "LGR-LOC* N_l = 4 (pseudospectral), 1 interval: 2.5 s"
    )


def test_the_report_and_the_front_recommend_by_the_same_rule(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    study, url = hand_study(tmp_path, WITHIN)
    pf = pareto_front(study)
    assert [t.number for t in pf.trials] == sorted(front(WITHIN), key=lambda i: WITHIN[i][2])
    assert pf.recommended is not None and pf.recommended.trial.number == 1
    assert pf.as_dict()["trials"][0]["description"] == "multiple shooting, 1 interval: 0.5 s"

    out_dir = tmp_path / "report"
    argv = ["report", "--study", "hand", "--storage", url, "--out", str(out_dir), "--budget", "2"]
    code = main(argv)
    out = capsys.readouterr().out
    assert code == 0
    (line,) = [row for row in out.splitlines() if row.startswith("recommended")]
    assert (
        "trial 2: LGR-LOC* N_l = 2 (adapted trapezoidal), 3 intervals: 0.4 s, 0.5 s, 0.6 s" in line
    )
    summary = json.loads((out_dir / "summary.json").read_text())
    expected = recommend(study, budget=2.0)
    assert expected is not None and summary["recommended"] == expected.as_dict()
    descriptions = {row["number"]: row["description"] for row in summary["pareto_trials"]}
    assert descriptions[0] == "multiple shooting, 2 intervals: 0.3 s, 0.5 s"
