"""What ``ocptune simulate`` prints against what the run measured.

One pendulum3 closed loop (FATROP capped at 2 iterations, 1 s, the scenario's 3 runs) has
every class of solve: converged, stopped at the cap with its iterate applied, failed with
the previous plan applied and failed with no plan to fall back on. The command is run
twice on that one result (the table and ``--json``), so the table, the JSON and the
result's own counts must agree number for number — timing included, which differs from
run to run.
"""

from __future__ import annotations

import dataclasses
import json
import re

import numpy as np
import pytest

from ocptune.service.cli import main, sim_commands
from ocptune.sim import runner
from ocptune.sim.scenario import ControllerConfig
from ocptune.sim.scenarios import get_scenario

FLAGS = ("--scenario", "pendulum3", "--solver", "fatrop", "--max-iter", "2", "--sim-time", "1")


@pytest.fixture(scope="module")
def capped() -> runner.ClosedLoopResult:
    config = ControllerConfig(method="ms_euler", solver="fatrop", max_iter=2)
    return runner.simulate(get_scenario("pendulum3"), config, sim_time=1.0)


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
    r"(\d+): converged (\d+), iteration limit (\d+) \(iterate applied\), failed (\d+) "
    r"\(previous plan applied (\d+), no plan to fall back on (\d+)\)"
)


def test_table_json_and_result_count_the_same_solves(monkeypatch, capsys, capped) -> None:
    counts = capped.outcome_counts()
    assert all(counts[c] > 0 for c in runner.OUTCOMES), counts  # the premise of the test
    n = sum(r.t.size for r in capped.runs)
    assert n == 3 * 91

    m = SOLVES.fullmatch(table_of(monkeypatch, capsys, capped)["solves"])
    assert m, "the solves line is not in the four classes"
    total, converged, limit, failed, previous, none = map(int, m.groups())
    assert total == n == converged + limit + failed
    assert failed == previous + none
    assert (converged, limit, previous, none) == tuple(counts[c] for c in runner.OUTCOMES)

    report = json_of(monkeypatch, capsys, capped)
    assert report["outcomes"] == counts
    assert sum(report["outcomes"].values()) == report["n_steps"] == n
    assert report["failures"] == failed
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
    assert re.search(rf"max 2 \(limit 2 reached {at_cap}×", line), line
    report = json_of(monkeypatch, capsys, capped)
    assert report["iterations_max"] == 2 and report["iterations_at_limit"] == at_cap
