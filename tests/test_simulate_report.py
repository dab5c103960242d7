"""What ``ocptune simulate`` prints against what the run measured.

One pendulum3 closed loop (FATROP capped at 2 iterations, 1 s, the scenario's 3 runs) has
every class of solve: converged, stopped at the cap with its iterate applied, failed with
the previous plan applied and failed with no plan to fall back on, the two rare ones made
certain by relabelling the solves of a few steps (:data:`FORCED`). The command is run
twice on that one result (the table and ``--json``), so the table, the JSON and the
result's own counts must agree number for number — timing included, which differs from
run to run.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import re

import numpy as np
import pytest

from ocptune.mpc import Solver, SolveResult, make_solver, transcribe
from ocptune.service.cli import main, sim_commands
from ocptune.sim import runner
from ocptune.sim.scenario import ControllerConfig
from ocptune.sim.scenarios import get_scenario

FLAGS = ("--scenario", "pendulum3", "--solver", "fatrop", "--max-iter", "2", "--sim-time", "1")


#: step of each run -> what its solve is made to report. Left alone, the loop has 1
#: previous-plan and 2 failed solves of 273, which last-bit differences move (another CPU's
#: BLAS kernels): 1e-11 relative off the initial states makes it 0 failed. Steps 0-4 fail
#: with no converged plan yet (failed), step 5 converges and 6-10 fail inside its 9-step
#: horizon (previous plan), whatever the floats; the other steps keep the solver's own
#: result, 162-167 at the cap and 73-80 converged under three OpenBLAS kernels.
FORCED = {**dict.fromkeys(range(5), "error"), 5: "ok", **dict.fromkeys(range(6, 11), "error")}
FORCED_STATUS = {"ok": "SOLVER_RET_SUCCESS", "error": "SOLVER_RET_INFEASIBLE"}


class ForcedSolver:
    """A real solver whose result at the steps of :data:`FORCED` is relabelled."""

    def __init__(self, inner: Solver, dt: float) -> None:
        self._inner, self._dt = inner, dt

    def __getattr__(self, name: str):
        return getattr(self._inner, name)

    def solve(self, *args, t0: float, **kwargs) -> SolveResult:
        res = self._inner.solve(*args, t0=t0, **kwargs)
        kind = FORCED.get(round(t0 / self._dt))
        if kind is None:
            return res
        return dataclasses.replace(
            res, success=kind == "ok", status=FORCED_STATUS[kind], iteration_limit=False
        )


@pytest.fixture(scope="module")
def capped() -> runner.ClosedLoopResult:
    scenario = get_scenario("pendulum3")
    config = ControllerConfig(method="ms_euler", solver="fatrop", max_iter=2)
    nlp = transcribe(scenario.problem, config.discretization(scenario))
    inner = make_solver(nlp, config.solver, config.solver_options())
    solver = ForcedSolver(inner, scenario.control_period)
    return runner.simulate(scenario, config, sim_time=1.0, solver=solver)


def test_the_forced_steps_are_of_their_class(capped) -> None:
    """The premise of the tests below, by construction rather than by the solver's luck."""
    for run in capped.runs:
        assert list(run.outcomes[:11]) == 5 * ["failed"] + ["converged"] + 5 * ["previous_plan"]
    counts = capped.outcome_counts()
    assert counts["failed"] >= 15 and counts["previous_plan"] >= 15, counts
    assert counts["converged"] >= 3 and counts["iteration_limit"] > 0, counts


def _run_on(monkeypatch, capsys, result, *extra: str) -> tuple[int, str, str]:
    """``ocptune simulate FLAGS extra`` reporting ``result`` instead of simulating."""
    monkeypatch.setattr(sim_commands, "simulate", lambda *args, **kwargs: result)
    code = main(["simulate", *FLAGS, *extra])
    out, err = capsys.readouterr()
    return code, out, err


def table_of(monkeypatch, capsys, result) -> dict[str, str]:
    code, out, err = _run_on(monkeypatch, capsys, result)
    assert code == 0, err
    rows = [line.split("  ", 1) for line in out.splitlines()]
    return {key.strip(): value.strip() for key, value in rows if key.strip()}


def json_of(monkeypatch, capsys, result) -> dict:
    code, out, err = _run_on(monkeypatch, capsys, result, "--json")
    assert code == 0, err
    return json.loads(out)


SOLVES = re.compile(
    r"(\d+): converged (\d+), iteration limit (\d+), previous plan (\d+), failed (\d+); "
    r"fallbacks (\d+) \(previous plan \+ failed\)"
)


def test_table_json_and_result_count_the_same_solves(monkeypatch, capsys, capped) -> None:
    counts = capped.outcome_counts()
    assert all(counts[c] > 0 for c in runner.OUTCOMES), counts  # the premise of the test
    n = sum(r.t.size for r in capped.runs)
    assert n == 3 * 91

    m = SOLVES.fullmatch(table_of(monkeypatch, capsys, capped)["solves"])
    assert m, "the solves line is not in the four classes"
    total, converged, limit, previous, failed, fallbacks = map(int, m.groups())
    assert total == n == converged + limit + previous + failed
    assert fallbacks == previous + failed
    assert (converged, limit, previous, failed) == tuple(counts[c] for c in runner.OUTCOMES)

    report = json_of(monkeypatch, capsys, capped)
    assert report["outcomes"] == counts
    assert sum(report["outcomes"].values()) == report["n_steps"] == n
    assert report["fallbacks"] == fallbacks
    assert report["outcome_words"] == runner.OUTCOME_WORDS


def _number(pattern: str, text: str) -> float:
    m = re.search(pattern, text)
    assert m, f"{pattern!r} not in {text!r}"
    return float(m.group(1))


def test_real_time_in_the_table_is_the_jsons(monkeypatch, capsys, capped) -> None:
    line = table_of(monkeypatch, capsys, capped)["real time"]
    rt = json_of(monkeypatch, capsys, capped)["real_time"]
    dt = get_scenario("pendulum3").control_period
    wall = np.concatenate([r.solve_wall for r in capped.runs])
    warm = np.concatenate([r.solve_wall[1:] for r in capped.runs])
    # from the run's own arrays, not from the code under test
    assert rt["period_s"] == dt
    assert rt["overruns"] == int(np.sum(wall > dt))
    assert rt["q95_over_period"] == pytest.approx(np.quantile(warm, 0.95) / dt)
    assert rt["q95_s"] == pytest.approx(np.quantile(warm, 0.95))
    assert _number(r"= ([\d.]+) Δt \(CPU", line) == round(rt["q95_over_period"], 2)
    assert _number(r"(\d+) of \d+ solves longer than Δt", line) == rt["overruns"]
    assert _number(r"Δt = ([\d.]+) ms", line) == pytest.approx(1e3 * dt)
    assert _number(r"longest ([\d.]+) Δt", line) == round(float(np.max(wall)) / dt, 2)
    cpu = np.concatenate([r.solve_cpu for r in capped.runs])
    assert rt["cpu_max_over_period"] == pytest.approx(np.max(cpu) / dt)
    assert line.startswith("NOT REAL-TIME") == (not rt["within_budget"])


def _timed(result: runner.ClosedLoopResult, seconds: np.ndarray) -> runner.ClosedLoopResult:
    """``result`` with every run's wall-clock solve times replaced by ``seconds``."""
    runs = tuple(dataclasses.replace(r, solve_wall=seconds[: r.t.size].copy()) for r in result.runs)
    return dataclasses.replace(result, runs=runs)


def test_an_overrun_is_flagged_and_a_kept_budget_is_not(monkeypatch, capsys, capped) -> None:
    dt = capped.control_period
    k = capped.runs[0].t.size
    within = np.full(k, 0.5 * dt)
    over = within.copy()
    over[[10, 20]] = 1.3 * dt  # two warm solves per run overrun; q95 stays below Δt

    line = table_of(monkeypatch, capsys, _timed(capped, over))["real time"]
    rt = json_of(monkeypatch, capsys, _timed(capped, over))["real_time"]
    assert line.startswith("NOT REAL-TIME: 6 of 273 solves longer than Δt = 11 ms")
    assert (rt["overruns"], rt["within_budget"]) == (6, False)
    assert rt["q95_over_period"] == pytest.approx(0.5)

    line = table_of(monkeypatch, capsys, _timed(capped, within))["real time"]
    rt = json_of(monkeypatch, capsys, _timed(capped, within))["real_time"]
    assert "NOT REAL-TIME" not in line and "0 of 273 solves longer than Δt" in line
    assert (rt["overruns"], rt["within_budget"]) == (0, True)


def test_pi_is_said_to_be_the_mean_and_each_run_is_shown(monkeypatch, capsys, capped) -> None:
    line = table_of(monkeypatch, capsys, capped)["closed-loop cost Π"]
    each = [r.closed_loop_cost for r in capped.runs]
    assert len(set(each)) == 3  # three different runs: a mix-up would show
    assert line.startswith(f"{np.mean(each):.6g}, the mean of 3 runs")
    for i, cost in enumerate(each):
        assert f"run {i} {cost:.4g}" in line


def test_iterations_are_on_the_scale_of_max_iter(monkeypatch, capsys, capped) -> None:
    line = table_of(monkeypatch, capsys, capped)["iterations"]
    at_cap = sum(int(np.sum(~r.success & (r.iterations >= 2))) for r in capped.runs)
    assert at_cap >= capped.outcome_counts()["iteration_limit"] > 0
    assert re.search(rf"max 2 \(max_iter 2 reached without converging by {at_cap} solves", line)
    report = json_of(monkeypatch, capsys, capped)
    assert report["iterations_max"] == 2 and report["iterations_at_limit"] == at_cap
    assert sum(report["iterations_at_limit_by_class"].values()) == at_cap


# ------------------------------------------------------------------------------------------
# one name, one number: the classes' words in every output of the same run
# ------------------------------------------------------------------------------------------

#: the words each class is shown by (written here, not read from the code under test)
WORDS = {
    "converged": "converged",
    "iteration_limit": "iteration limit",
    "previous_plan": "previous plan",
    "failed": "failed",
}


def numbers_by_word(text: str) -> dict[str, int]:
    """Class -> the number written after its word in ``text``; each word at most once."""
    out = {}
    for cls, word in WORDS.items():
        found = re.findall(rf"(?<![\w-]){word} (\d+)\b", text)
        assert len(found) <= 1, f"{word!r} twice in {text!r}"
        if found:
            out[cls] = int(found[0])
    return out


def fallbacks_in(text: str) -> int | None:
    m = re.search(r"\bfallbacks (\d+)\b", text)
    return None if m is None else int(m.group(1))


def test_every_output_shows_the_same_number_under_each_class_word(
    monkeypatch, capsys, capped, tmp_path
) -> None:
    from ocptune.sim.plots import plot_closed_loop, plot_solve_times
    from ocptune.tuner import SearchSpace, StudySpec, configuration_params, create_study
    from ocptune.tuner.objective import baseline_figures

    counts = capped.outcome_counts()
    assert all(counts[c] > 0 for c in runner.OUTCOMES), counts  # the premise
    fallbacks = counts["previous_plan"] + counts["failed"]

    # the table and the JSON of `ocptune simulate`
    line = table_of(monkeypatch, capsys, capped)["solves"]
    assert numbers_by_word(line) == counts, line
    assert fallbacks_in(line) == fallbacks, line
    report = json_of(monkeypatch, capsys, capped)
    assert report["outcomes"] == counts
    assert report["fallbacks"] == fallbacks
    assert "failures" not in report  # no second name beside `failed` and `fallbacks`

    # the figures' titles: the closed loop's counts run 0, the solve times' every run
    fig = plot_closed_loop(capped, None)
    assert numbers_by_word(fig.get_suptitle()) == capped.runs[0].outcome_counts()
    fig = plot_solve_times(capped, None)
    assert numbers_by_word(fig.get_suptitle()) == counts
    # the iterations panel counts the solves at max_iter that did not converge, of any
    # class: it names them by class, and the iteration-limit ones are all of that class
    labels = [t.get_text() for t in fig.axes[2].get_legend().get_texts()]
    (at_cap,) = [t for t in labels if "max_iter" in t and "=" not in t]
    hits = numbers_by_word(at_cap)
    assert hits["iteration_limit"] == counts["iteration_limit"], at_cap
    assert all(hits[c] <= counts[c] for c in hits) and "converged" not in hits

    # a trial's attrs (the objective stores baseline_figures' keys per scenario)
    attrs = baseline_figures(capped)
    assert attrs["outcomes"] == counts and attrs["fallbacks"] == fallbacks
    assert "failures" not in attrs

    # the report's text and pareto.csv of a study holding that trial
    space = SearchSpace(
        nodes=(1, 2), intervals=(1, 3), length_bounds=(0.1, 1.0), horizon_bounds=(0.3, 2.0)
    )
    spec = StudySpec(scenarios=("pendulum3",), sim_time=1.0, space=space, max_iter=2)
    url = f"sqlite:///{tmp_path / 'classes.db'}"
    study = create_study("classes", url, spec, measure_baseline=False)
    study.set_user_attr("baseline", {"pendulum3": attrs})
    period = study.user_attrs["control_period"]
    study.enqueue_trial(configuration_params(space, period, {"n_nodes": 1, "borders": [0, 0.5]}))
    trial = study.ask()
    candidate = space.suggest(trial, period)
    for key, value in {
        "borders": list(candidate.borders),
        "horizon": candidate.horizon,
        "solver": "fatrop",
        "timed_as": "ms_euler",
        "pendulum3": attrs,
        "pendulum3_q95_ratio": 1.0,
        "pendulum3_cost_ratio": 1.0,
    }.items():
        trial.set_user_attr(key, value)
    study.tell(trial, [1.0, 1.0])
    code = main(["report", "--study", "classes", "--storage", url, "--out", str(tmp_path / "r")])
    out, err = capsys.readouterr()
    assert code == 0, err
    rows = [line for line in out.splitlines() if line.strip().startswith("pendulum3 ")]
    assert len(rows) == 1, out
    assert numbers_by_word(rows[0]) == counts, rows[0]
    with (tmp_path / "r" / "pareto.csv").open() as fh:
        (csv_row,) = list(csv.DictReader(fh))
    assert {c: int(csv_row[f"pendulum3_{c}"]) for c in runner.OUTCOMES} == counts
