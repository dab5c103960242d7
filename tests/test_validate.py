"""``tuner.validate.validate_trial`` and ``ocptune validate`` (seed 5.3.1, 5.4, table 5.3).

The study is the one of ``tests/test_report.py`` with fewer trials: the known N_l = 1,
3-interval trial, a known N_l = 2 one, one sampled trial and one left running. The truth is
from outside the validation: LGR-LOC* with N_l = 1 is the NLP of Euler multiple shooting
(seed B.1.1), so both give the same closed loop, and MS* drops N_int · n_x variables
(seed 5.3.1); the costs are those of closed loops run apart; ratios and changes are checked
on a table of numbers chosen by hand.
"""

from __future__ import annotations

import dataclasses
import json

import optuna
import pytest
from optuna.trial import TrialState

from ocptune.service.cli import main
from ocptune.sim.runner import OUTCOMES, simulate
from ocptune.sim.scenarios import get_scenario
from ocptune.tuner.report import AnalysisError
from ocptune.tuner.study import study_spec
from ocptune.tuner.validate import BASELINE, PLAIN, STAR, format_table, validate_trial
from tests.test_report import KNOWN_MS3, PERIOD, SPACE, STUDY, build_study

pytestmark = pytest.mark.filterwarnings("ignore::optuna.exceptions.ExperimentalWarning")

KNOWN_LGR2 = SPACE.params_for((0.4, 0.8), PERIOD, n_nodes=2)
SIM_TIME = 1.0  # [s]; the equivalence holds from the first step


@pytest.fixture(scope="module")
def built(tmp_path_factory: pytest.TempPathFactory) -> tuple[optuna.Study, str, int]:
    study, storage = build_study(
        tmp_path_factory.mktemp("study"), n_trials=3, enqueue=(KNOWN_MS3, KNOWN_LGR2)
    )
    running = study.ask()  # a trial in progress cannot be validated
    return study, storage, running.number


@pytest.fixture(scope="module")
def ms3(built) -> dict:
    study, _, _ = built
    number = next(t.number for t in study.trials if t.params == KNOWN_MS3)
    return validate_trial(study, number, sim_time=SIM_TIME)


def test_the_study_holds_what_the_module_expects(built) -> None:
    study, _, running = built
    states = {t.params.get("n_nodes"): t.state for t in study.trials[:2]}
    assert states == {1: TrialState.COMPLETE, 2: TrialState.COMPLETE}
    assert study.trials[running].state == TrialState.RUNNING


def test_scenario_options_default_to_the_studys(ms3) -> None:
    # oos_hybrid_offset has none in the spec: it takes those of oos_hybrid (the RK4 plant)
    assert ms3["scenarios"] == ["oos_tracking", "oos_hybrid_offset"]
    assert ms3["scenario_options"] == {
        "oos_tracking": {"plant": "rk4"},
        "oos_hybrid_offset": {"plant": "rk4"},
    }
    assert ms3["sim_time"] == SIM_TIME


def test_rows_are_baseline_ms_star_and_lgr_loc_star(built, ms3) -> None:
    study, _, _ = built
    trial = study.trials[ms3["trial"]]
    rows = {r["label"]: r for r in ms3["rows"]}
    assert [r["label"] for r in ms3["rows"]] == [BASELINE, PLAIN, STAR]
    assert (rows[BASELINE]["method"], rows[BASELINE]["borders"]) == ("ms_euler", None)
    assert (rows[PLAIN]["method"], rows[PLAIN]["n_nodes"]) == ("ms_euler", None)
    assert (rows[STAR]["method"], rows[STAR]["n_nodes"]) == ("lgr_loc_star", 1)
    assert (
        rows[PLAIN]["borders"]
        == rows[STAR]["borders"]
        == pytest.approx(trial.user_attrs["borders"])
    )
    assert ms3["borders"] == pytest.approx([0.0, 0.3, 0.9, 1.8])


def test_ms_star_and_lgr_loc_star_with_one_node_give_the_same_closed_loop(ms3) -> None:
    rows = {r["label"]: r for r in ms3["rows"]}
    for name in ms3["scenarios"]:
        ms, star = rows[PLAIN]["scenarios"][name], rows[STAR]["scenarios"][name]
        # the same NLP solved to the solvers' tolerance 1e-4: measured 1e-16 (tracking) and
        # 1.4e-5 (hybrid offset) relative
        assert ms["cost"] == pytest.approx(star["cost"], rel=1e-4), name
        assert ms3["equivalence"]["cost_rel_diff"][name] < 1e-4, name
        assert ms["fallbacks"] == star["fallbacks"] == 0
        # the interval ends LGR-LOC* adds for FATROP's stage structure: N_int · n_x
        nx = get_scenario(name, plant="rk4").model.nx
        assert star["n_x"] - ms["n_x"] == ms3["n_intervals"] * nx
        assert ms3["equivalence"]["n_x_saved"][name] == ms3["n_intervals"] * nx


def test_costs_are_those_of_separate_closed_loops(built, ms3) -> None:
    """Π of the baseline and of MS* (ms_euler on the trial's borders, seed 5.4) against
    closed loops run here; the loop is deterministic, so they agree to round-off."""
    study, _, _ = built
    baseline = study_spec(study).baseline_config()
    ms_star = dataclasses.replace(baseline, borders=tuple(ms3["borders"]))
    scenario = get_scenario("oos_tracking", plant="rk4")
    base_cost = simulate(scenario, baseline, sim_time=SIM_TIME).closed_loop_cost
    ms_cost = simulate(scenario, ms_star, sim_time=SIM_TIME).closed_loop_cost
    rows = {r["label"]: r["scenarios"]["oos_tracking"] for r in ms3["rows"]}
    assert rows[BASELINE]["cost"] == pytest.approx(base_cost, rel=1e-12)
    assert rows[PLAIN]["cost"] == pytest.approx(ms_cost, rel=1e-12)
    assert rows[PLAIN]["cost_ratio"] == pytest.approx(ms_cost / base_cost, rel=1e-12)
    assert abs(ms_cost / base_cost - 1) > 1e-3  # the ratio is not trivially 1
    # solve times are measured (their ratios: test_ratios_and_changes_of_a_hand_made_table)
    assert all(m["q95_ms"] > 0 for r in ms3["rows"] for m in r["scenarios"].values())


class FakeRun:
    """What validate_trial reads of a closed loop, with numbers chosen by hand."""

    def __init__(self, q95_ms: float, cost: float, n_x: int) -> None:
        self._summary = {
            "solve_time": {"q95_s": q95_ms / 1e3},  # both clocks: the spec picks one
            "solve_cpu_time": {"q95_s": q95_ms / 1e3},
            "closed_loop_cost": cost,
            "outcomes": dict.fromkeys(OUTCOMES, 0),
            "fallbacks": 0,
            "not_converged": 0,
            "n_x": n_x,
            "n_g": 0,
        }

    def summary(self) -> dict:
        return self._summary


def test_ratios_and_changes_of_a_hand_made_table(built, monkeypatch) -> None:
    # per configuration (q95 [ms], Π on oos_tracking, n_x); oos_hybrid_offset has 10 × Π
    numbers = {BASELINE: (2.0, 4.0, 100), PLAIN: (1.0, 3.0, 100), STAR: (3.0, 2.5, 139)}

    def label(config) -> str:
        if config.method == "lgr_loc_star":
            return STAR
        return BASELINE if config.borders is None else PLAIN

    def fake_simulate(scenario, config, *, sim_time=None):
        q95, cost, n_x = numbers[label(config)]
        return FakeRun(q95, cost * (10 if scenario.name == "oos_hybrid_offset" else 1), n_x)

    monkeypatch.setattr("ocptune.tuner.validate.simulate", fake_simulate)
    study, _, _ = built
    number = next(t.number for t in study.trials if t.params == KNOWN_MS3)
    result = validate_trial(study, number)
    rows = {r["label"]: r["scenarios"] for r in result["rows"]}
    for name in ("oos_tracking", "oos_hybrid_offset"):
        # by hand: MS* 1/2 and 3/4 of the baseline, LGR-LOC* 3/2 and 5/8
        assert (rows[BASELINE][name]["q95_ratio"], rows[BASELINE][name]["cost_ratio"]) == (1, 1)
        assert (rows[PLAIN][name]["q95_ratio"], rows[PLAIN][name]["cost_ratio"]) == (0.5, 0.75)
        assert (rows[PLAIN][name]["q95_change"], rows[PLAIN][name]["cost_change"]) == (-0.5, -0.25)
        assert (rows[STAR][name]["q95_ratio"], rows[STAR][name]["cost_ratio"]) == (1.5, 0.625)
        assert (rows[STAR][name]["q95_change"], rows[STAR][name]["cost_change"]) == (0.5, -0.375)
        assert result["equivalence"]["cost_rel_diff"][name] == pytest.approx(0.2)  # |3 − 2.5|/2.5
        assert result["equivalence"]["n_x_saved"][name] == 39
    text = format_table(result["rows"])
    for cell in ("-50.00 %", "-25.00 %", "+50.00 %", "-37.50 %", "2.000", "25"):
        assert cell in text, cell


def test_rows_count_solves_in_the_four_classes(ms3) -> None:
    for row in ms3["rows"]:
        for name, m in row["scenarios"].items():
            assert list(m["outcomes"]) == list(OUTCOMES), (row["label"], name)
            outcomes = m["outcomes"]
            assert m["fallbacks"] == outcomes["previous_plan"] + outcomes["failed"]
            assert m["not_converged"] == sum(v for k, v in outcomes.items() if k != "converged")


def test_format_table_shows_every_row_and_the_changes(ms3) -> None:
    text = format_table(ms3["rows"])
    lines = text.splitlines()
    assert "oos_tracking" in lines[0] and "oos_hybrid_offset" in lines[0]
    assert "q95 cpu [ms]" in lines[1] and "Π" in lines[1]
    assert [line.split("  ")[0] for line in lines[2:] if line[:1] != " "] == [
        BASELINE,
        PLAIN,
        STAR,
    ]
    star = ms3["rows"][2]["scenarios"]["oos_hybrid_offset"]
    assert f"{100 * star['cost_change']:+.2f} %" in text
    assert f"{star['q95_ms']:.3f}" in text


def test_a_collocation_trial_is_validated_as_itself(built) -> None:
    study, _, _ = built
    number = next(t.number for t in study.trials if t.params == KNOWN_LGR2)
    result = validate_trial(study, number, scenarios=("oos_tracking",), sim_time=0.5)
    assert [r["label"] for r in result["rows"]] == [BASELINE, STAR]
    assert (result["rows"][1]["method"], result["rows"][1]["n_nodes"]) == ("lgr_loc_star", 2)
    assert result["equivalence"] is None


def test_trials_that_cannot_be_validated_raise(built) -> None:
    study, _, running = built
    with pytest.raises(AnalysisError, match="no trial 99"):
        validate_trial(study, 99)
    with pytest.raises(AnalysisError, match="RUNNING"):
        validate_trial(study, running)


# ------------------------------------------------------------------------------------------
# ocptune validate
# ------------------------------------------------------------------------------------------


def run(capsys: pytest.CaptureFixture[str], *argv: str) -> tuple[int, str, str]:
    code = main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


def test_cli_validate_json(built, capsys) -> None:
    study, storage, _ = built
    number = next(t.number for t in study.trials if t.params == KNOWN_MS3)
    argv = ["validate", "--study", STUDY, "--storage", storage, "--trial", str(number)]
    code, out, err = run(
        capsys, *argv, "--scenarios", "oos_tracking", "--sim-time", "0.5", "--json"
    )
    assert code == 0, err
    result = json.loads(out)
    assert [r["label"] for r in result["rows"]] == [BASELINE, PLAIN, STAR]
    assert result["scenarios"] == ["oos_tracking"] and result["sim_time"] == 0.5
    assert result["equivalence"]["cost_rel_diff"]["oos_tracking"] < 1e-3


def test_cli_validate_table(built, capsys) -> None:
    study, storage, _ = built
    number = next(t.number for t in study.trials if t.params == KNOWN_LGR2)
    code, out, err = run(
        capsys,
        *("validate", "--study", STUDY, "--storage", storage, "--trial", str(number)),
        *("--scenarios", "oos_tracking", "--sim-time", "0.3"),
    )
    assert code == 0, err
    assert "N_l = 2" in out and STAR in out and BASELINE in out


@pytest.mark.parametrize(
    ("trial", "extra", "message"),
    [
        ("99", (), "no trial 99"),
        ("running", (), "is RUNNING"),
        ("0", ("--scenarios", "oos_tracking,nope"), "Unknown scenario 'nope'"),
        ("0", ("--sim-time", "-1"), "sim_time > 0"),
    ],
    ids=["not-in-study", "not-complete", "unknown-scenario", "bad-sim-time"],
)
def test_cli_validate_bad_input_exits_2(built, capsys, trial, extra, message) -> None:
    _, storage, running = built
    number = str(running) if trial == "running" else trial
    code, out, err = run(
        capsys, "validate", "--study", STUDY, "--storage", storage, "--trial", number, *extra
    )
    assert code == 2 and out == ""
    assert err.startswith("error: ") and message in err


def test_cli_validate_unknown_study_exits_2(built, capsys) -> None:
    _, storage, _ = built
    code, _, err = run(capsys, "validate", "--study", "x", "--storage", storage, "--trial", "0")
    assert code == 2 and "No study named 'x'" in err
