"""What ``ocptune report`` says about the real-time budget, the recommendation and its
reasons, one-trial groups and the commands that rerun a Pareto trial (issue 10, items 1,
3, 8, 9, 10).

The study is made by hand (no closed loop is run): pendulum1 (Δt = 11 ms), a baseline
stored with known q95 solve times, and trials whose objectives, solve times and solves per
class are set here. So every number the report should show is computed in this file from
those inputs: the milliseconds of J1, where Δt lies on the J1 scale, which trial wins, how
many trials were within the budget, which one came second.
"""

from __future__ import annotations

import contextlib
import csv
import io
import json
import re
import shlex
import warnings
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import optuna
import pytest
from optuna.trial import FrozenTrial, TrialState

from ocptune.service.cli import build_parser, main
from ocptune.service.cli._common import _parse_borders
from ocptune.sim.runner import OUTCOMES
from ocptune.tuner import SearchSpace, StudySpec, configuration_params, create_study
from ocptune.tuner.report import (
    PERIOD_GID,
    cli_borders,
    recommend,
    recommendation_rule,
    report_figures,
    write_report,
)

pytestmark = pytest.mark.filterwarnings("ignore::optuna.exceptions.ExperimentalWarning")

SCENARIO = "pendulum1"
SPACE = SearchSpace(
    nodes=(1, 2), intervals=(1, 3), length_bounds=(0.1, 1.0), horizon_bounds=(0.3, 2.0)
)
#: the stored baseline's q95 solve time [s], CPU clock (the study's)
BASELINE_Q95 = 0.005
#: (N_l, borders [s], J1, J2): three trials of (1, 2) with one J2 (a degenerate colour
#: scale), and three groups of one trial each
TRIALS = [
    (1, [0, 0.3, 0.8], 0.6, 0.9),
    (1, [0, 0.2, 0.7], 0.7, 0.9),
    (1, [0, 0.4, 0.9], 0.8, 0.9),
    (2, [0, 0.5], 0.9, 0.85),  # the lowest J2 with J1 <= 1
    (2, [0, 0.4, 0.9, 1.5], 1.9, 0.7),  # the lowest J2 of all, too slow
    (1, [0, 0.5], 0.5, 1.2),
]
MANY = (1, 2)  # the only group with three trials
#: solves per class of every trial: each class present, 40 steps
OUTCOME_COUNTS = {"converged": 34, "iteration_limit": 3, "previous_plan": 2, "failed": 1}


def metrics(j1: float, number: int, period: float) -> dict[str, Any]:
    """The per-scenario attrs a worker stores (tuner.objective.METRIC_KEYS and more)."""
    q95 = j1 * BASELINE_Q95
    longest = (2 + number) * q95
    return {
        "closed_loop_cost": 1.0,
        "outcomes": dict(OUTCOME_COUNTS),
        "fallbacks": OUTCOME_COUNTS["previous_plan"] + OUTCOME_COUNTS["failed"],
        "n_steps": sum(OUTCOME_COUNTS.values()),
        "solve_cpu_time_q95_s": q95,
        "solve_time_q95_s": q95,
        "real_time": {
            "period_s": period,
            "q95_over_period": q95 / period,
            "cpu_q95_over_period": q95 / period,
            "overruns": number % 2,  # every other trial overran Δt once
            "max_over_period": longest / period,
        },
    }


def hand_study(
    directory: Path,
    points: Sequence[tuple[int, list[float], float, float]] = TRIALS,
    *,
    url: str | None = None,
    name: str = "hand",
) -> tuple[optuna.Study, str]:
    url = url or f"sqlite:///{directory}/{name}.db"
    spec = StudySpec(scenarios=(SCENARIO,), sim_time=0.1, space=SPACE, n_trials=20)
    study = create_study(name, url, spec, measure_baseline=False)
    study.set_user_attr(
        "baseline",
        {
            SCENARIO: {
                "solve_cpu_time_q95_s": BASELINE_Q95,
                "solve_time_q95_s": 2 * BASELINE_Q95,  # not the study's clock
                "closed_loop_cost": 1.0,
            }
        },
    )
    period = study.user_attrs["control_period"]
    for n_nodes, borders, j1, j2 in points:
        study.enqueue_trial(
            configuration_params(SPACE, period, {"n_nodes": n_nodes, "borders": borders})
        )
        trial = study.ask()
        candidate = SPACE.suggest(trial, period)
        attrs = {
            "borders": list(candidate.borders),
            "horizon": candidate.horizon,
            "J1_study": j1,
            "solver": "fatrop",
            "timed_as": "ms_euler" if n_nodes == 1 else "lgr_loc_star",
            SCENARIO: metrics(j1, trial.number, period),
            f"{SCENARIO}_q95_ratio": j1,
            f"{SCENARIO}_cost_ratio": j2,
        }
        for key, value in attrs.items():
            trial.set_user_attr(key, value)
        study.tell(trial, [j1, j2])
    return study, url


@pytest.fixture(scope="module")
def built(tmp_path_factory: pytest.TempPathFactory) -> tuple[optuna.Study, str]:
    return hand_study(tmp_path_factory.mktemp("hand"))


@pytest.fixture(scope="module")
def printed(
    built: tuple[optuna.Study, str], tmp_path_factory: pytest.TempPathFactory
) -> tuple[dict[str, Any], Path, str]:
    """``ocptune report`` on the study: summary.json, the directory, the printed text."""
    out = tmp_path_factory.mktemp("report")
    text = io.StringIO()
    with contextlib.redirect_stdout(text):
        code = main(["report", "--study", "hand", "--storage", built[1], "--out", str(out)])
    assert code == 0
    return json.loads((out / "summary.json").read_text()), out, text.getvalue()


@pytest.fixture(scope="module")
def report(printed: tuple[dict[str, Any], Path, str]) -> tuple[dict[str, Any], Path]:
    return printed[0], printed[1]


@pytest.fixture(scope="module")
def figures(built: tuple[optuna.Study, str]) -> dict[str, Any]:
    return report_figures(built[0])


def group(t: FrozenTrial) -> tuple[int, int]:
    return (t.params["n_nodes"], t.params["n_intervals"])


def period_line(ax: Any) -> Any:
    (line,) = [line for line in ax.lines if line.get_gid() == PERIOD_GID]
    return line


# ------------------------------------------------------------------------------------------
# item 9: no figures for groups below the minimum trial count
# ------------------------------------------------------------------------------------------


def test_groups_with_one_trial_get_no_figures_and_a_note(built, report) -> None:
    study, _ = built
    summary, out = report
    counts: dict[tuple[int, int], int] = {}
    for t in study.get_trials(states=(TrialState.COMPLETE,)):
        counts[group(t)] = counts.get(group(t), 0) + 1
    few = sorted(g for g, n in counts.items() if n < 3)
    assert few and MANY not in few  # the study is what the test needs
    written = set(summary["files"])
    assert {p.name for p in out.iterdir()} == written
    for n_nodes, n_int in few:
        assert not [f for f in written if f"_l{n_nodes}_int{n_int}" in f], (n_nodes, n_int)
    tag = f"l{MANY[0]}_int{MANY[1]}"
    assert {f"horizon_{tag}.png", f"lengths_{tag}_J1.png", f"lengths_{tag}_J2.png"} <= written
    (note,) = [n for n in summary["notes"] if n.startswith("no per-group figures")]
    assert str([tuple(g) for g in few]) in note and "fewer than 3 completed trials" in note
    assert {(g["n_nodes"], g["n_intervals"]): g["figures"] for g in summary["groups"]} == {
        g: g not in few for g in counts
    }
    # the best (N_l, N_int) of the seed's rule is one of them here: no exception for it
    best = summary["best_group"]
    assert (best["n_nodes"], best["n_intervals"]) in few


def test_a_colour_scale_of_equal_values_spans_them_without_an_offset(built, figures) -> None:
    """Before: Normalize(v, v + 1e-12), a colour bar reading "1e-12 + 0.9" with ticks of
    0.0004-0.8 (the offset). All three (1, 2) trials have J2 = 0.9."""
    study, _ = built
    j2 = {t.values[1] for t in study.get_trials(states=(TrialState.COMPLETE,)) if group(t) == MANY}
    assert j2 == {0.9}
    fig = figures[f"lengths_l{MANY[0]}_int{MANY[1]}_J2.png"]
    fig.canvas.draw()
    colourbar = next(ax for ax in fig.axes if "J_2" in ax.get_ylabel())
    lo, hi = colourbar.get_ylim()
    assert lo < 0.9 < hi and hi - lo > 0.01  # a span a reader sees, around the value
    assert colourbar.yaxis.get_offset_text().get_text() == ""
    ticks = [t for t in colourbar.get_yticks() if lo <= t <= hi]
    assert ticks and all(abs(t - 0.9) < 0.1 for t in ticks)


def test_figures_of_a_single_trial_draw(tmp_path: Path) -> None:
    """Degenerate input for every figure family: one trial (one point, one value)."""
    study, _ = hand_study(tmp_path, TRIALS[:1])
    figures = report_figures(study, min_group_trials=1)
    assert set(figures) == {
        "pareto.png",
        "horizon.png",
        "real_time.png",
        "horizon_l1_int2.png",
        "lengths_l1_int2_J1.png",
        "lengths_l1_int2_J2.png",
    }
    for name, fig in figures.items():
        with warnings.catch_warnings():
            warnings.simplefilter("error")  # e.g. matplotlib's singular limits
            fig.canvas.draw()
        for ax in fig.axes:
            lo, hi = ax.get_ylim()
            assert np.isfinite([lo, hi]).all() and hi > lo, name
    colourbar = next(
        ax for ax in figures["lengths_l1_int2_J1.png"].axes if "J_1" in ax.get_ylabel()
    )
    assert colourbar.get_ylim()[0] < TRIALS[0][2] < colourbar.get_ylim()[1]
    assert colourbar.yaxis.get_offset_text().get_text() == ""


def test_objectives_equal_in_every_trial_get_no_importances(tmp_path: Path) -> None:
    """Before: PED-ANOVA gave each of the four parameters 0.25, drawn as if it meant
    something. Here five trials of N_int = 2 all have J1 = 0.5, J2 = 0.9."""
    same = [(n, b, 0.5, 0.9) for n, b in ((1, [0, 0.3, 0.8]), (2, [0, 0.2, 0.7]))]
    same += [(n, b, 0.5, 0.9) for n, b in ((1, [0, 0.4, 0.9]), (2, [0, 0.5, 0.6]))]
    same += [(1, [0, 0.3, 1.0], 0.5, 0.9)]
    study, _ = hand_study(tmp_path, same)
    summary = write_report(study, tmp_path / "out", min_group_trials=10)
    assert summary["importances"]["2"]["n_trials"] == 5
    assert "importances.png" not in summary["files"]
    for objective, value in (("J1", 0.5), ("J2", 0.9)):
        assert objective not in summary["importances"]["2"]
        note = f"importances of {objective} for N_int = 2 skipped: every trial has "
        assert f"{note}{objective} = {value:g}" in summary["notes"]
    # a tie in both objectives: the reason says what decided
    assert summary["recommended"]["trial"]["number"] == 0
    assert summary["recommended"]["reason"].endswith(
        "next best trial 1: J2 0.9 and J1 0.5 as well: the lower trial number wins"
    )


# ------------------------------------------------------------------------------------------
# items 3 and 8: milliseconds beside the ratios, Δt, "lower is better"
# ------------------------------------------------------------------------------------------


def test_the_summary_gives_milliseconds_and_the_control_period(built, report) -> None:
    study, _ = built
    summary, _ = report
    rt = summary["real_time"]
    period_ms = 1e3 * study.user_attrs["control_period"]
    assert rt["control_period_ms"] == pytest.approx(period_ms) == pytest.approx(11.0)
    assert rt["baseline_q95_ms"] == {SCENARIO: pytest.approx(1e3 * BASELINE_Q95)}
    # no J1 -> ms factor: J1 is relative to each trial's own worker's baseline
    assert not {"ms_per_J1", "budget_ms", "control_period_as_J1"} & set(rt)
    assert "J1 = 1" in rt["explanation"] and "Δt = 11 ms" in rt["explanation"]
    assert "its own measured q95" in rt["explanation"]
    assert {"J1", "J1_study", "J2"} <= set(summary["objectives"])
    assert "worker that ran the trial" in summary["objectives"]["J1"]
    assert "study's stored baseline" in summary["objectives"]["J1_study"]


def own_ms(t: FrozenTrial) -> float:
    return 1e3 * t.user_attrs[SCENARIO]["solve_cpu_time_q95_s"]


def test_j1_axes_give_each_trials_own_milliseconds_and_the_control_period(built, figures) -> None:
    study, _ = built
    period_ms = 1e3 * study.user_attrs["control_period"]
    done = study.get_trials(states=(TrialState.COMPLETE,))
    assert max(own_ms(t) for t in done) < period_ms  # no trial is ringed
    pareto = figures["pareto.png"]
    panels = [ax for ax in pareto.axes if "J_1" in ax.get_xlabel()]
    assert len(panels) == 2
    labels = {}
    for ax in panels:
        assert not ax.child_axes  # no axis that maps J1 to ms by one factor
        assert [ln for ln in ax.collections if ln.get_gid() == PERIOD_GID] == []
        assert ax.get_title().endswith("\nevery trial's own q95 < Δt = 11 ms")
    for text in [t.get_text() for t in pareto.legends[0].get_texts()]:
        m = re.fullmatch(r"(\d+): ([\d.]+) ms", text)
        if m:
            labels[int(m.group(1))] = float(m.group(2))
    assert {t.number for t in study.best_trials} <= set(labels)
    for number, ms in labels.items():
        assert ms == pytest.approx(own_ms(study.trials[number]), rel=5e-3)
    # horizon.png: the own q95 [ms] over T, Δt at its value
    q95 = next(ax for ax in figures["horizon.png"].axes if "own q95" in ax.get_ylabel())
    assert period_line(q95).get_ydata() == pytest.approx([period_ms, period_ms])
    drawn = sorted(y for c in q95.collections for y in np.asarray(c.get_offsets())[:, 1])
    assert drawn == pytest.approx(sorted(own_ms(t) for t in done))


def test_a_trial_whose_own_q95_reaches_dt_is_ringed(tmp_path) -> None:
    slow = [(1, [0, 0.3, 0.8], 0.6, 0.9), (2, [0, 0.5], 2.4, 0.7)]  # 2.4 × 5 ms > 11 ms
    study, _ = hand_study(tmp_path, slow, name="slow")
    fig = report_figures(study)["pareto.png"]
    for ax in [ax for ax in fig.axes if "J_1" in ax.get_xlabel()]:
        (rings,) = [c for c in ax.collections if c.get_gid() == PERIOD_GID]
        assert np.asarray(rings.get_offsets()).tolist() == [[2.4, 0.7]]
        assert ax.get_title().endswith("\nringed: own q95 ≥ Δt = 11 ms (1 trials)")


def test_the_real_time_figure_draws_dt_at_the_control_period(built, figures) -> None:
    study, _ = built
    fig = figures["real_time.png"]
    (ax,) = fig.axes
    period_ms = 1e3 * study.user_attrs["control_period"]
    assert period_line(ax).get_ydata() == pytest.approx([period_ms, period_ms])
    assert "[ms]" in ax.get_ylabel() and ax.get_yscale() == "log"
    done = study.get_trials(states=(TrialState.COMPLETE,))
    overran = [t for t in done if t.user_attrs[SCENARIO]["real_time"]["overruns"] > 0]
    solves = sum(t.user_attrs[SCENARIO]["real_time"]["overruns"] for t in done)
    assert ax.get_title() == (
        f"{SCENARIO}: {len(overran)} of {len(done)} trials overran Δt ({solves} solves)"
    )
    # the trials' own q95 [ms] are the points
    q95 = sorted(1e3 * t.user_attrs[SCENARIO]["solve_cpu_time_q95_s"] for t in done)
    drawn = sorted(
        y
        for c in ax.collections
        if not c.get_label().startswith("_") and len(c.get_offsets())
        for y in np.asarray(c.get_offsets())[:, 1]
    )
    assert drawn == pytest.approx(q95)


def test_every_objective_axis_says_lower_is_better(figures) -> None:
    labels = []
    for name, fig in figures.items():
        if name == "importances.png":
            continue
        for ax in fig.axes:
            for label in (ax.get_xlabel(), ax.get_ylabel()):
                if "J_1" in label or "J_2" in label or "Pi" in label or "q95 of" in label:
                    labels.append((name, label))
    assert {name for name, _ in labels} == set(figures) - {"importances.png"}
    for name, label in labels:
        assert "lower is better" in label, (name, label)


# ------------------------------------------------------------------------------------------
# item 8: the rule and the reason
# ------------------------------------------------------------------------------------------


def numbers_after(word: str, text: str) -> list[float]:
    return [float(v) for v in re.findall(rf"{word} (\d+(?:\.\d+)?)", text)]


def test_the_summary_states_the_rule_and_why_the_trial_won(built, report) -> None:
    study, _ = built
    summary, _ = report
    assert summary["recommendation_rule"] == (
        "the lowest J2 among the completed trials with J1 ≤ 1 (the real-time budget, not "
        "slower than the baseline), else the knee of the Pareto front"
    )
    # from the trials: the completed ones within the budget, by J2 (ties: J1, number)
    done = study.get_trials(states=(TrialState.COMPLETE,))
    within = sorted(
        (t for t in done if t.values[0] <= 1), key=lambda t: (t.values[1], t.values[0], t.number)
    )
    best, second = within[0], within[1]
    rec = summary["recommended"]
    assert rec["rule"] == "budget" and rec["trial"]["number"] == best.number
    reason = rec["reason"]
    assert f"lowest of the {len(within)} completed trials with J1 ≤ 1" in reason
    assert f"next best trial {second.number}:" in reason
    j2_best, j2_second = numbers_after("J2", reason)
    assert j2_best == pytest.approx(best.values[1], abs=5e-3)
    assert j2_second == pytest.approx(second.values[1], abs=5e-3)


def test_without_a_trial_within_the_budget_the_reason_names_the_knee(built) -> None:
    study, _ = built
    rec = recommend(study, budget=0.4)  # what the summary holds (test_recommend.py)
    assert rec is not None and rec.rule == "knee"
    assert "J1 ≤ 0.4" in recommendation_rule(0.4)
    done = study.get_trials(states=(TrialState.COMPLETE,))
    fastest = min(done, key=lambda t: (t.values[0], t.number))
    assert f"no completed trial has J1 ≤ 0.4 (the fastest, trial {fastest.number}, has" in (
        rec.reason
    )
    assert numbers_after("has J1", rec.reason) == [pytest.approx(fastest.values[0])]
    assert f"the knee of the Pareto front of {len(study.best_trials)} trials" in rec.reason


def test_the_printed_report_states_the_rule_the_reason_and_the_outcomes(built, printed) -> None:
    study, _ = built
    summary, _, out = printed
    text = " ".join(out.split())  # the printed lines wrap
    assert summary["recommendation_rule"] in text
    assert summary["recommended"]["reason"] in text
    for word in ("J1", "J1_study", "J2"):
        assert any(line.startswith(f"{word} ") for line in out.splitlines()), word
    # under each Pareto trial: its solves per class, in the words `simulate` shows them by
    words = ("converged", "iteration limit", "previous plan", "failed")
    counts = ", ".join(f"{w} {OUTCOME_COUNTS[c]}" for c, w in zip(OUTCOMES, words, strict=True))
    rows = [line for line in out.splitlines() if line.strip().startswith(SCENARIO)]
    assert len(rows) == len(study.best_trials)
    assert all(f"solves {counts}" in row for row in rows)


def test_pareto_rows_carry_outcomes_and_solve_times_per_scenario(built, report) -> None:
    study, _ = built
    summary, _ = report
    by_number = {t.number: t for t in study.trials}
    for row in summary["pareto_trials"]:
        m = by_number[row["number"]].user_attrs[SCENARIO]
        for c in OUTCOMES:
            assert row[f"{SCENARIO}_{c}"] == m["outcomes"][c]
        assert row[f"{SCENARIO}_overruns"] == m["real_time"]["overruns"]
        assert row[f"{SCENARIO}_q95_ms"] == pytest.approx(1e3 * m["solve_cpu_time_q95_s"])
        longest = m["real_time"]["max_over_period"] * m["real_time"]["period_s"]
        assert row[f"{SCENARIO}_max_ms"] == pytest.approx(1e3 * longest)


# ------------------------------------------------------------------------------------------
# item 10: pareto.csv in the CLI's own form
# ------------------------------------------------------------------------------------------


def test_pareto_csv_borders_parse_with_the_simulate_parser(built, report) -> None:
    study, _ = built
    _, out = report
    with (out / "pareto.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    assert sorted(int(r["number"]) for r in rows) == sorted(t.number for t in study.best_trials)
    parser = build_parser()
    for row in rows:
        trial = study.trials[int(row["number"])]
        assert "[" not in row["borders"] and ";" not in row["borders"]
        borders = _parse_borders(row["borders"])
        # the very floats the trial ran: rounded to 1 µs, Π of a closed loop that meets the
        # iteration cap moves by up to 10 % (pendulum1, single-interval grids)
        assert list(borders) == trial.user_attrs["borders"]
        argv = shlex.split(row[f"simulate_{SCENARIO}"])
        assert argv[:2] == ["ocptune", "simulate"]
        args = parser.parse_args(argv[1:])  # every flag is one of `ocptune simulate`'s
        assert (args.scenario, args.method) == (SCENARIO, trial.user_attrs["timed_as"])
        assert args.nodes == (None if args.method == "ms_euler" else trial.params["n_nodes"])
        assert _parse_borders(args.borders) == borders
        assert (args.solver, args.max_iter, args.sim_time) == ("fatrop", 15, 0.1)


def test_a_pasted_simulate_command_runs(built, report, capsys: pytest.CaptureFixture[str]) -> None:
    summary, _ = report
    row = next(r for r in summary["pareto_trials"] if r["n_nodes"] == 2)  # LGR-LOC*, --nodes
    argv = shlex.split(row["simulate"][SCENARIO])[1:]
    i = argv.index("--sim-time")
    argv[i + 1] = "0.05"  # a short run
    code = main([*argv, "--json"])
    out, err = capsys.readouterr()
    assert code == 0, err
    ran = json.loads(out)
    assert ran["grid_borders"] == pytest.approx(row["borders"], abs=1e-6)
    assert ran["method"] == "lgr_loc_star"


# ------------------------------------------------------------------------------------------
# item 12: report and validate open the storage tune opens by default
# ------------------------------------------------------------------------------------------


def test_report_and_validate_default_to_the_storage_of_tune(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    monkeypatch.chdir(tmp_path)
    monkeypatch.delenv("OCPTUNE_STORAGE", raising=False)
    parser = build_parser()
    defaults = {
        cmd: parser.parse_args([cmd, "--study", "x", *extra]).storage
        for cmd, extra in (
            ("tune", []),
            ("report", ["--out", "r"]),
            ("validate", ["--trial", "0"]),
        )
    }
    assert set(defaults.values()) == {None}  # one default, resolved as tune resolves it
    quick = ("--scenarios", SCENARIO, "--sim-time", "0.05", "--intervals", "1")
    quick += ("--length-bounds", "0.1,1", "--horizon-bounds", "0.3,1")
    code = main(["tune", "--study", "d", "--trials", "1", *quick])
    assert code == 0, capsys.readouterr().err
    assert (tmp_path / "ocptune.db").is_file()  # tune's default, in the working directory
    capsys.readouterr()
    # the study is found there (its scenarios are named; a report would draw for seconds)
    code = main(["report", "--study", "d", "--out", "r", "--filter-scenario", "oos_tracking"])
    err = capsys.readouterr().err
    assert code == 2 and "the study's scenarios ['pendulum1']" in err, err
    code = main(["validate", "--study", "d", "--trial", "7"])
    err = capsys.readouterr().err
    assert code == 2 and "Study 'd' has no trial 7; its trials are numbered 0..0" in err, err
    code = main(["report", "--study", "nope", "--out", "r"])
    assert code == 2 and "No study named 'nope'" in capsys.readouterr().err


def test_cli_borders_give_back_the_very_floats() -> None:
    """A command rebuilt from ``cli_borders`` runs the trial's own grid: every float parses
    back to itself (sampled borders are sums of sampled shares, not round numbers)."""
    rng = np.random.default_rng(7)
    for _ in range(200):
        borders = [0.0, *np.cumsum(rng.uniform(0.01, 3.0, rng.integers(1, 6))).tolist()]
        assert list(_parse_borders(cli_borders(borders))) == borders
    assert cli_borders([0, 0.6, 2.1, 4.6]) == "0,0.6,2.1,4.6"  # round numbers stay short
    assert cli_borders([0, 1 / 3], exact=False) == "0,0.333333"


# ------------------------------------------------------------------------------------------
# the pruned summary: numbers counted together, scenario names intact
# ------------------------------------------------------------------------------------------


def test_prune_reasons_are_grouped_with_scenario_names_kept(tmp_path) -> None:
    study, url = hand_study(tmp_path, TRIALS[:1], name="pruned")
    reasons = [
        "pendulum1: fallbacks 3 of 30 solves (previous plan + failed, > 2%)",
        "pendulum1: fallbacks 12 of 30 solves (previous plan + failed, > 2%)",
        "pendulum3: fallbacks 40 of 546 solves (previous plan + failed, > 2%); stopped early "
        "at t = 0.451 s (run 0, step 41; 546 steps planned): 12 fallbacks > 10",
    ]
    for reason in reasons:
        trial = study.ask()
        trial.set_user_attr("prune_reason", reason)
        study.tell(trial, state=TrialState.PRUNED)
    out = tmp_path / "report"
    summary = write_report(study, out)
    kind = "pendulum1: fallbacks # of # solves (previous plan + failed, > #%)"
    stopped = (
        "pendulum3: fallbacks # of # solves (previous plan + failed, > #%); stopped early at "
        "t = # s (run #, step #; # steps planned): # fallbacks > #"
    )
    assert summary["prune_reasons"] == {kind: 2, stopped: 1}
    text = io.StringIO()
    with contextlib.redirect_stdout(text):
        assert main(["report", "--study", "pruned", "--storage", url, "--out", str(out)]) == 0
    printed = " ".join(text.getvalue().split())
    assert f"pruned 2 × {kind}" in printed and f"pruned 1 × {stopped}" in printed
