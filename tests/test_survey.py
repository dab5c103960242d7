"""``ocptune survey`` end to end on a reduced pendulum1 survey, its resume, its outputs.

The reduced survey: pendulum1, configuration 0110, MS, HS and LGR-LOC* on FATROP and IPOPT,
2 closed loops of 0.3 s, alignment from 2 initial states, 2 worker processes (the real
``align`` of ``sim/survey/alignment.py``, nothing mocked). A second scenario (pendulum3, MS
on FATROP only) goes into the same directory for the model comparison.
"""

from __future__ import annotations

import contextlib
import csv
import io
import json
import re
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from ocptune.service.cli import main
from ocptune.sim.survey import parse_config, plots, store, summary
from ocptune.sim.survey.closed_loop import (
    SurveyTask,
    disc_to_dict,
    lgr_loc_star_discretization,
    run_task,
)

N_CL, SIM_TIME = 2, 0.3
BASE = [
    "survey",
    "--scenario",
    "pendulum1",
    "--configs",
    "0110",
    "--methods",
    "ms_euler,hermite_simpson,lgr_loc_star",
    "--solvers",
    "fatrop,ipopt",
    "--n-cl",
    str(N_CL),
    "--sim-time",
    str(SIM_TIME),
    "--n-align",
    "2",
    "--no-progress",
    "--json",
]
N_TASKS = 3 * 2


def _run(argv: list[str]) -> tuple[int, str, str]:
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = main(argv)
    return code, out.getvalue(), err.getvalue()


def _mtimes(directory: Path) -> dict[str, int]:
    return {str(p): p.stat().st_mtime_ns for p in sorted(directory.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def survey(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    out = tmp_path_factory.mktemp("survey")
    code, stdout, stderr = _run([*BASE, "--workers", "2", "--out", str(out)])
    assert code == 0, stderr
    first = json.loads(stdout)
    return {"out": out, "first": first, "stderr": stderr}


def _records(out: Path, scenario: str = "pendulum1") -> list[dict[str, Any]]:
    return [json.loads(p.read_text()) for p in sorted((out / scenario / "tasks").glob("*.json"))]


def test_end_to_end_writes_every_output(survey: dict[str, Any]) -> None:
    out: Path = survey["out"]
    first = survey["first"]
    assert (first["tasks_total"], first["tasks_run"], first["tasks_skipped"]) == (
        N_TASKS,
        N_TASKS,
        0,
    )
    assert first["tasks_failed"] == 0
    assert first["alignments_computed"] == 1
    for name in ("results.csv", "summary.md"):
        assert (out / name).stat().st_size > 0, name
    for name in (
        "alignment.json",
        "alignment.csv",
        "alignment.md",
        "solve_times.png",
        "q95_over_n.png",
        "cost.png",
        "lgr_loc_star.png",
    ):
        assert (out / "pendulum1" / name).stat().st_size > 0, name
    assert len(list((out / "pendulum1" / "tasks").glob("*.json"))) == N_TASKS
    assert "0 of 6 tasks done before: skipped" in survey["stderr"]


def test_task_records_follow_the_seed_scheme(survey: dict[str, Any]) -> None:
    """Seed 3.2.2: Δt = T/(N^MS − 1) of 0110, N_CL runs, one cold solve per run, the rest
    warm; MS's Π against itself is 0; the stored tasks carry their grids."""
    cfg = parse_config("0110")
    dt = cfg.horizon / (cfg.n_steps - 1)
    steps = round(SIM_TIME / dt)
    for rec in _records(survey["out"]):
        assert rec["ok"], rec.get("error")
        assert rec["control_period_s"] == pytest.approx(dt)
        assert len(rec["cold_solve_s"]) == len(rec["cost"]) == N_CL
        assert [len(w) for w in rec["warm_solve_s"]] == [steps - 1] * N_CL
        assert sum(rec["outcomes"].values()) == N_CL * steps
        assert rec["n_x"] > 0 and rec["n_g"] > 0
        # how far the state moved before each warm solve, one value per warm solve
        assert [len(v) for v in rec["state_step"]] == [steps - 1] * N_CL
        assert all(v >= 0 and np.isfinite(v) for run in rec["state_step"] for v in run)
        disc = rec["task"]["discretization"]
        assert disc["control_period"] == pytest.approx(dt)
        if rec["task"]["method"] == "lgr_loc_star":
            assert disc["borders"] == pytest.approx([0.0, dt, 0.1])
            assert rec["task"]["n_nodes"] == 4  # ΣN of seed table 3.5
    rel = summary.relative_costs(_records(survey["out"]))
    for key, values in rel.items():
        if key[2] == "ms_euler":
            np.testing.assert_allclose(values, 0.0, atol=1e-12)


def test_results_csv_columns_say_what_they_count(survey: dict[str, Any]) -> None:
    with (survey["out"] / "results.csv").open() as fh:
        reader = csv.DictReader(fh)
        rows = list(reader)
        header = reader.fieldnames
    assert header == list(summary.COLUMNS)
    for name, what in summary.COLUMNS.items():
        unit = re.search(r"\[(.+?)\]\s*$", what)
        if name.endswith("_ms"):
            assert unit and unit.group(1) == "ms", name
        elif name.endswith("_s"):
            assert unit and unit.group(1) == "s", name
    assert len(rows) == N_TASKS
    text = (survey["out"] / "summary.md").read_text()
    for name, what in summary.COLUMNS.items():  # each column explained beside the findings
        assert f"| `{name}` | {what} |" in text
    # the table's q95 is the task record's: 95 % quantile of the warm solves, in ms
    by_key = {(r["config"], r["method"], r["solver"]): r for r in rows}
    for rec in _records(survey["out"]):
        t = rec["task"]
        row = by_key[(t["config"], t["method"], t["solver"])]
        warm = np.concatenate([np.asarray(w) for w in rec["warm_solve_s"]])
        assert float(row["solve_q95_ms"]) == pytest.approx(1e3 * np.quantile(warm, 0.95), rel=1e-5)
        assert int(row["warm_solves"]) == warm.size
        assert float(row["cost_mean"]) == pytest.approx(np.mean(rec["cost"]), rel=1e-5)


def test_summary_states_seed_claim_and_verdict(survey: dict[str, Any]) -> None:
    text = (survey["out"] / "summary.md").read_text()
    for remark in (
        "3.3.1",
        "3.3.2",
        "3.3.3",
        "3.3.4",
        "3.3.5",
        "3.3.6",
        "3.3.7",
        "3.3.10",
        "3.4.1",
        "3.4.2",
    ):
        assert f"### Remark {remark}: " in text, remark
    verdicts = re.findall(r"### Remark [\d.]+: (.+)", text)
    assert set(verdicts) <= {
        "reproduced",
        "partly reproduced",
        "not reproduced",
        "cannot be decided",
    }
    assert text.count("**Seed:**") == len(verdicts)
    # one configuration cannot show scaling over N: said, not guessed
    assert re.search(
        r"Remark 3\.3\.3: cannot be decided\n\n.*\n- \*\*Here:\*\* one configuration", text
    )


def _axes_labelled(fig: Any) -> None:
    axes = [ax for ax in fig.axes if ax.get_visible()]
    assert axes
    for ax in axes:
        xl, yl = ax.get_xlabel(), ax.get_ylabel()
        if not yl and ax.get_shared_y_axes().get_siblings(ax) != [ax]:
            yl = next(
                a.get_ylabel() for a in ax.get_shared_y_axes().get_siblings(ax) if a.get_ylabel()
            )
        assert xl and yl, (xl, yl)
        assert re.search(r"\[[^\]]+\]", yl), yl  # every quantity axis has its unit
        assert re.search(r"\[[^\]]+\]", xl) or xl.startswith("method"), xl


def test_every_figure_has_labelled_axes_with_units(survey: dict[str, Any]) -> None:
    records = _records(survey["out"])
    figures = {
        "solve_times": plots.plot_solve_times(records),
        "q95_over_n": plots.plot_q95_over_n(records),
        "cost": plots.plot_cost(records),
        "lgr_loc_star": plots.plot_lgr_loc_star(records),
        "models": plots.plot_models(records, ["pendulum1"]),
    }
    for name, fig in figures.items():
        _axes_labelled(fig)
        if name != "cost":  # every solve-time figure draws the Δt budget
            assert any(line.get_gid() == "budget" for ax in fig.axes for line in ax.get_lines()), (
                name
            )
    # the budget is Δt of 0110 in ms
    ax = figures["solve_times"].axes[0]
    budget = next(line for line in ax.get_lines() if line.get_gid() == "budget")
    assert budget.get_ydata()[0] == pytest.approx(1e3 * 0.1 / 9)


def test_second_run_does_no_work_and_touches_no_file(survey: dict[str, Any]) -> None:
    out: Path = survey["out"]
    before = _mtimes(out)
    code, stdout, stderr = _run([*BASE, "--out", str(out)])
    assert code == 0, stderr
    again = json.loads(stdout)
    assert (again["tasks_run"], again["tasks_skipped"]) == (0, N_TASKS)
    assert (again["alignments_computed"], again["alignments_reused"]) == (0, 1)
    assert "6 of 6 tasks done before: skipped" in stderr
    assert _mtimes(out) == before


def test_corrupted_and_missing_tasks_are_computed_again(survey: dict[str, Any]) -> None:
    out: Path = survey["out"]
    tasks = sorted((out / "pendulum1" / "tasks").glob("*.json"))
    corrupt, missing = tasks[0], tasks[1]
    corrupt.write_text(corrupt.read_text()[:50])  # an interrupted write of another tool
    missing.unlink()
    untouched = {p: p.stat().st_mtime_ns for p in tasks[2:]}
    code, stdout, stderr = _run([*BASE, "--out", str(out)])
    assert code == 0, stderr
    report = json.loads(stdout)
    assert (report["tasks_run"], report["tasks_skipped"]) == (2, N_TASKS - 2)
    for p in (corrupt, missing):
        assert json.loads(p.read_text())["ok"]
    assert {p: p.stat().st_mtime_ns for p in tasks[2:]} == untouched


def test_second_scenario_adds_the_model_comparison(survey: dict[str, Any]) -> None:
    out: Path = survey["out"]
    argv = [
        "survey",
        "--scenario",
        "pendulum3",
        "--configs",
        "0110",
        "--methods",
        "ms_euler",
        "--solvers",
        "fatrop",
        "--n-cl",
        "1",
        "--sim-time",
        "0.1",
        "--n-align",
        "1",
        "--no-progress",
        "--json",
        "--out",
        str(out),
    ]
    code, stdout, stderr = _run(argv)
    assert code == 0, stderr
    assert json.loads(stdout)["tasks_run"] == 1
    assert (out / "models.png").stat().st_size > 0
    with (out / "results.csv").open() as fh:
        scenarios = {r["scenario"] for r in csv.DictReader(fh)}
    assert scenarios == {"pendulum1", "pendulum3"}
    records = _records(out) + _records(out, "pendulum3")
    fig = plots.plot_models(records, ["pendulum3", "pendulum1"])
    _axes_labelled(fig)
    # the FATROP panel: MS of 0110 for each model, its height that model's q95 [ms]
    ms_bars = sorted((p.get_x(), p.get_height()) for p in fig.axes[0].patches if p.get_x() < 0.5)
    expected = []
    for scenario in ("pendulum3", "pendulum1"):
        rec = next(
            r
            for r in records
            if r["task"]["scenario"] == scenario
            and (r["task"]["method"], r["task"]["solver"]) == ("ms_euler", "fatrop")
        )
        warm = np.concatenate([np.asarray(w) for w in rec["warm_solve_s"]])
        expected.append(1e3 * np.quantile(warm, 0.95))
    assert [h for _x, h in ms_bars] == pytest.approx(expected)


@pytest.mark.parametrize(
    ("flag", "value", "expected"),
    [
        ("--configs", "01x0", "'01x0'"),
        ("--methods", "ms_euler,shooting", "'shooting'"),
        ("--methods", "lgr_loc_star,lgr_loc_star", "more than once"),
        ("--solvers", "fatrop,knitro", "'knitro'"),
        ("--scenario", "pendulum7", "'pendulum7'"),
        ("--n-cl", "0", "--n-cl"),
    ],
)
def test_invalid_input_is_refused_with_exit_2(
    tmp_path: Path, flag: str, value: str, expected: str
) -> None:
    args = {"--scenario": "pendulum1", "--configs": "0110", "--methods": "ms_euler"}
    args[flag] = value
    argv = ["survey", *[x for kv in args.items() for x in kv], "--out", str(tmp_path / "d")]
    code, stdout, stderr = _run(argv)
    assert code == 2
    assert stderr.startswith("error: ") and expected in stderr, stderr
    assert stdout == ""
    assert not (tmp_path / "d").exists()  # refused before anything is written


def test_a_failing_task_is_stored_with_its_error(tmp_path: Path) -> None:
    """A grid the method refuses (MS takes no node count) is a failed task with its error,
    not an exception that would lose the survey."""
    disc = lgr_loc_star_discretization(0.1, 0.1 / 9)
    bad = {**disc_to_dict(disc), "method": "ms_euler"}
    task = SurveyTask(
        scenario="pendulum1",
        config="0110",
        method="ms_euler",
        solver="fatrop",
        n_nodes=4,
        discretization=bad,
        n_cl=1,
        seed=0,
        sim_time=0.05,
    )
    record = run_task(task)
    assert not record["ok"]
    assert "n_nodes" in record["error"]
    store.save_task(tmp_path, task, record)
    assert store.load_task(tmp_path, task) == json.loads(json.dumps(record))
    rows = summary.results_rows([record])
    assert rows[0]["error"] == record["error"]


def test_lgr_loc_star_grids_are_the_seed_table_3_5() -> None:
    dt = 0.011
    assert lgr_loc_star_discretization(0.1, dt).borders == pytest.approx((0, dt, 0.1))
    assert lgr_loc_star_discretization(0.3, dt).borders == pytest.approx((0, dt, 0.05, 0.1, 0.3))
    assert lgr_loc_star_discretization(0.5, dt).borders == pytest.approx(
        (0, dt, 0.05, 0.1, 0.3, 0.5)
    )
    assert lgr_loc_star_discretization(0.5, dt).n_nodes == 2


def _record(config: str, method: str, solver: str, warm: list[float], **extra: Any) -> dict:
    """A task record as run_task writes it, with given warm solve times [s] (one run)."""
    return {
        "format": 1,
        "ok": True,
        "task": {
            "scenario": extra.pop("scenario", "pendulum3"),
            "config": config,
            "method": method,
            "solver": solver,
            "n_nodes": extra.pop("n_nodes", 10),
            "discretization": {"borders": [0.0, 0.05, 0.1], "control_period": 0.0111},
        },
        "control_period_s": 0.0111,
        "n_x": extra.pop("n_x", 60),
        "n_g": 50,
        "cold_solve_s": [0.01],
        "warm_solve_s": [warm],
        "cost": [1.0],
        "outcomes": {"converged": len(warm) + 1},
        **extra,
    }


def _finding(records: list[dict], remark: str, scenarios: tuple[str, ...] = ("pendulum3",)):
    rows = summary.results_rows(records)
    (f,) = [f for f in summary.findings(rows, scenarios, records) if f.remark == remark]
    return f


def test_remark_3_3_4_compares_lgl_and_lgr_node_counts_and_times() -> None:
    ms = 1e-3
    finer_slower = [
        _record("0330", "lgl", "ipopt", [2 * ms] * 5, n_nodes=10),
        _record("0330", "lgr", "ipopt", [3 * ms] * 5, n_nodes=16),
    ]
    f = _finding(finer_slower, "3.3.4")
    assert f.verdict == "reproduced", f.detail
    assert "N^LGL = 10, N^LGR = 16 (seed 10, 16)" in f.detail and "LGR/LGL q95" in f.detail
    finer_faster = [
        _record("0330", "lgl", "ipopt", [4 * ms] * 5, n_nodes=10),
        _record("0330", "lgr", "ipopt", [3 * ms] * 5, n_nodes=16),
    ]
    assert _finding(finer_faster, "3.3.4").verdict == "partly reproduced"
    same = [
        _record("0330", "lgl", "ipopt", [2 * ms] * 5, n_nodes=12),
        _record("0330", "lgr", "ipopt", [2 * ms] * 5, n_nodes=12),
    ]
    assert _finding(same, "3.3.4").verdict == "not reproduced"
    assert _finding(same[:1], "3.3.4").verdict == "cannot be decided"


def test_remark_3_3_7_correlates_solve_times_with_the_state_steps() -> None:
    rng = np.random.default_rng(0)
    moved = rng.uniform(0.0, 1.0, 200)
    follows = 1e-3 * (1.0 + 5.0 * moved)  # SQP: its time grows with the state's step
    flat = 1e-3 * (1.0 + 0.01 * rng.uniform(size=200))  # FATROP: constant level
    sqp = _record("0110", "ms_euler", "sqp", list(follows), state_step=[list(moved)])
    fat = _record("0110", "ms_euler", "fatrop", list(flat), state_step=[list(moved)])
    f = _finding([sqp, fat], "3.3.7")
    assert f.verdict == "reproduced", f.detail
    assert "ρ +1.00 SQP" in f.detail
    swapped_sqp = {**sqp, "warm_solve_s": [list(flat)]}
    swapped_fat = {**fat, "warm_solve_s": [list(follows)]}
    assert _finding([swapped_sqp, swapped_fat], "3.3.7").verdict == "not reproduced"
    without = {k: v for k, v in sqp.items() if k != "state_step"}  # a record of before
    assert _finding([without, fat], "3.3.7").verdict == "cannot be decided"


def test_remark_3_3_10_checks_median_q95_and_worst_case_of_sqp_on_the_simpler_model() -> None:
    ms = 1e-3

    def three(scenario: str, n_x: int, sqp: list[float]) -> list[dict]:
        return [
            _record(
                "0110", "ms_euler", "fatrop", [2 * ms] * 19 + [4 * ms], scenario=scenario, n_x=n_x
            ),
            _record(
                "0110", "ms_euler", "ipopt", [3 * ms] * 19 + [9 * ms], scenario=scenario, n_x=n_x
            ),
            _record("0110", "ms_euler", "sqp", sqp, scenario=scenario, n_x=n_x),
        ]

    good = [1 * ms] * 19 + [6 * ms]  # lowest median, q95 within 1.5x, max between 4 and 9
    bad = [5 * ms] * 19 + [20 * ms]
    records = three("pendulum1", 20, good) + three("pendulum3", 60, bad)
    f = _finding(records, "3.3.10", ("pendulum3", "pendulum1"))
    assert f.verdict == "reproduced", f.detail
    assert f.detail.startswith("[pendulum1] 0110, 3 of 3 checks hold")
    records = three("pendulum1", 20, bad) + three("pendulum3", 60, good)
    assert _finding(records, "3.3.10", ("pendulum3", "pendulum1")).verdict == "not reproduced"
    # one model alone: which is the simpler one cannot be said
    alone = _finding(three("pendulum3", 60, good), "3.3.10", ("pendulum3",))
    assert alone.verdict == "cannot be decided"


def test_summary_says_where_the_time_went(survey: dict[str, Any]) -> None:
    text = (survey["out"] / "summary.md").read_text()
    m = re.search(r"Tasks' wall time: (\d+) s in all \((\d+) tasks\)", text)
    assert m, text
    # every task in DIR (a test above adds a pendulum3 one)
    records = [json.loads(p.read_text()) for p in sorted(survey["out"].glob("*/tasks/*.json"))]
    assert int(m.group(2)) == len(records) >= N_TASKS
    assert abs(int(m.group(1)) - sum(r["wall_time_s"] for r in records)) <= 1
    assert "- by configuration: 0110 " in text and "- by solver: " in text
