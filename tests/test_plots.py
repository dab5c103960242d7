"""sim/plots.py: the figures of ``ocptune simulate`` read back as numbers, not pixels.

The closed loops are short: pendulum3 with IPOPT capped at 3 iterations for 1 s has
converged, iteration-limit and failed solves (tests/test_outcomes.py has the cap at 2);
oos_hybrid built with a 3 s duration (its phases scale: approach, escape at 1.2 s, return
at 2 s) on the RK4 plant. Titles, axis labels and line data are read from the returned
Figure's Axes; lines the tests look for carry a ``gid``.
"""

from __future__ import annotations

import dataclasses
import re
from pathlib import Path

import numpy as np
import pytest

from ocptune.sim import runner
from ocptune.sim.plots import plot_closed_loop, plot_solve_times, write_plots
from ocptune.sim.scenario import ControllerConfig
from ocptune.sim.scenarios import get_scenario

PENDULUM_DT = 0.011
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


@pytest.fixture(scope="module")
def pendulum3():
    return get_scenario("pendulum3", n_runs=1)


@pytest.fixture(scope="module")
def capped(pendulum3) -> runner.ClosedLoopResult:
    config = ControllerConfig(method="ms_euler", solver="ipopt", max_iter=3)
    return runner.simulate(pendulum3, config, sim_time=1.0, predictions=(0, 40))


@pytest.fixture(scope="module")
def hybrid():
    return get_scenario("oos_hybrid", duration=3.0, plant="rk4")


@pytest.fixture(scope="module")
def hybrid_result(hybrid) -> runner.ClosedLoopResult:
    return runner.simulate(hybrid, predictions=(5, 15))


def _with_every_class(result: runner.ClosedLoopResult) -> runner.ClosedLoopResult:
    """The run with one failed solve turned into a fallback to the previous plan (which a
    1 s capped pendulum run does not have), so that all four classes are present."""
    r = result.runs[0]
    notes = list(r.fallback)
    notes[next(k for k, n in enumerate(notes) if n in ("iterate", "zero"))] = "previous_plan"
    return dataclasses.replace(result, runs=(dataclasses.replace(r, fallback=tuple(notes)),))


def _gids(ax, prefix: str) -> list:
    return [a for a in ax.get_children() if str(a.get_gid() or "").startswith(prefix)]


def _expected_counts(counts: dict[str, int]) -> str:
    return (
        f"converged {counts['converged']} · iteration limit {counts['iteration_limit']} · "
        f"previous plan {counts['previous_plan']} · failed {counts['failed']}"
        f" of {sum(counts.values())}"
    )


@pytest.mark.parametrize("doctored", [False, True], ids=["as_run", "every_class"])
def test_titles_and_markers_count_the_classes_of_the_summary(capped, pendulum3, doctored) -> None:
    result = _with_every_class(capped) if doctored else capped
    counts = result.summary()["outcomes"]
    assert counts["converged"] > 0 and counts["iteration_limit"] > 0 and counts["failed"] > 0
    assert (counts["previous_plan"] > 0) == doctored
    expected = _expected_counts(counts)
    fig = plot_closed_loop(result, None, scenario=pendulum3)
    title = fig.get_suptitle()
    assert expected in title
    assert f"Π = {result.closed_loop_cost:.4g}" in title
    assert expected in plot_solve_times(result, None, scenario=pendulum3).get_suptitle()
    # one marker per solve of each class on Π(t), each class in its own style
    cost = fig.axes[-1]
    styles = set()
    for cls in ("iteration_limit", "previous_plan", "failed"):
        lines = _gids(cost, f"outcome {cls}")
        assert sum(line.get_xdata().size for line in lines) == counts[cls]
        styles |= {(line.get_marker(), line.get_color()) for line in lines}
    assert len(styles) == 2 + doctored


def test_a_run_of_several_says_whose_counts_and_pi_and_gives_the_mean() -> None:
    scenario = get_scenario("pendulum1")
    result = runner.simulate(scenario, sim_time=0.1)
    assert len(result.runs) == 3
    title = plot_closed_loop(result, None, 1, scenario=scenario).get_suptitle()
    r = result.runs[1]
    assert "run 1 of 3" in title
    assert f"solves of run 1: {_expected_counts(r.outcome_counts())}" in title
    assert f"Π = {r.closed_loop_cost:.4g} (run 1)" in title
    mean = result.summary()["closed_loop_cost"]  # the table's number
    assert f"mean over the 3 runs {mean:.4g}" in title


def test_axes_carry_units_and_a_small_angle_error_fills_its_axis(capped, pendulum3) -> None:
    fig = plot_closed_loop(capped, None, scenario=pendulum3)
    labels = [ax.get_ylabel() for ax in fig.axes]
    assert labels[:3] == [
        r"$\theta - \theta_{\mathrm{ref}}$ [rad]",
        r"$\dot{\theta}$ [rad/s]",
        r"$\tau$ [N·m]",
    ]
    assert "[rad]" in labels[3] and labels[4] == "Π(t) [-]"
    assert fig.axes[-1].get_xlabel() == "t [s]"
    # θ₁ ≈ π beside θ₂, θ₃ ≈ 0: as deviations the mrad errors span the axis
    r = capped.runs[0]
    error = np.max(np.abs(r.x[:, :3] - r.reference[:, :3]))
    lo, hi = fig.axes[0].get_ylim()
    assert error < 3e-3 and hi - lo < 4 * error
    # the input panel states the runner's input_violation in the inputs' unit
    notes = [t.get_text() for note in _gids(fig.axes[2], "note") for t in note.get_texts()]
    worst = capped.summary()["input_violation_max"]
    assert any(
        f"input_violation {'' if worst == 0 else 'up to '}{worst:.2g} N·m" in n for n in notes
    )


def test_the_budget_line_is_at_the_control_period_and_overruns_are_counted(
    capped, pendulum3
) -> None:
    fig = plot_solve_times(capped, None, scenario=pendulum3)
    ax_t, ax_cdf, ax_it, _ = fig.axes  # no twin axis: iterations have their own
    assert capped.control_period == PENDULUM_DT
    for ax in (ax_t, ax_cdf):
        (budget,) = _gids(ax, "budget")
        np.testing.assert_allclose(budget.get_ydata(), 1e3 * PENDULUM_DT)
    assert _gids(ax_t, "budget")[0].get_label() == "Δt = 11 ms budget"
    rt = capped.real_time()
    n = capped.summary()["n_steps"]
    assert f"over Δt = 11 ms: {rt['overruns']} of {n} solves" in fig.get_suptitle()
    assert f"= {rt['q95_over_period']:.2f} Δt" in fig.get_suptitle()
    # the 5 % and 95 % lines at the summary's quantiles, in different styles
    stats = capped.summary()["solve_time"]
    by_label = {line.get_label().split(" ")[0]: line for line in ax_t.lines}
    for key, name in (("p05_s", "5"), ("q95_s", "95"), ("median_s", "median")):
        np.testing.assert_allclose(by_label[name].get_ydata(), 1e3 * stats[key])
    assert by_label["5"].get_linestyle() != by_label["95"].get_linestyle()
    assert ax_cdf.get_xlabel().startswith("share of warm solves")
    # iterations: max_iter as a line, the steps that stopped there without converging
    assert ax_it.get_ylabel() == "iterations [-]" and ax_t.get_ylabel().endswith("[ms]")
    (limit_line,) = [ln for ln in ax_it.lines if ln.get_label() == "max_iter = 3"]
    np.testing.assert_allclose(limit_line.get_ydata(), 3)
    r = capped.runs[0]
    (hits,) = _gids(ax_it, "limit reached")
    assert hits.get_xdata().size == int(np.sum(~r.success & (r.iterations >= 3))) > 0


def test_phases_constraints_and_predictions_of_a_servicer_run(hybrid, hybrid_result) -> None:
    assert [start for _, start in hybrid.phases] == pytest.approx([0.0, 1.2, 2.0])
    fig = plot_closed_loop(hybrid_result, None, scenario=hybrid)
    for ax in fig.axes:  # every time axis, the figure's and the solve times'
        for name, start in hybrid.phases[1:]:
            (line,) = _gids(ax, f"phase {name}")
            np.testing.assert_allclose(line.get_xdata(), start)
    times = plot_solve_times(hybrid_result, None, scenario=hybrid).axes
    for ax in (times[0], times[2]):
        assert [ln.get_xdata()[0] for ln in _gids(ax, "phase")] == pytest.approx([1.2, 2.0])
    # units from the model and the quantities
    labels = [ax.get_ylabel() for ax in fig.axes]
    assert labels[0] == "$p$ [m]"  # the approach: absolute, the reference is not the point
    for unit in ("[-]", "[m/s]", "[rad/s]", "[N]", "[N·m]", "[deg]"):
        assert any(unit in label for label in labels), unit
    # the field-of-view check: the off-axis angle against its 30° limit
    (fov,) = [ax for ax in fig.axes if ax.get_title() == "target off the camera axis"]
    (limit,) = _gids(fov, "limit")
    np.testing.assert_allclose(limit.get_ydata(), 30.0)
    angle = hybrid_result.runs[0].checks["fov_violation_deg"] + 30.0
    np.testing.assert_allclose(fov.lines[0].get_ydata(), angle)
    assert not _gids(fov, "violated")  # the baseline keeps the target in view
    # a run whose target left the pyramid by 5° at three steps: shaded there, and said
    r = hybrid_result.runs[0]
    check = r.checks["fov_violation_deg"].copy()
    check[10:13] = 5.0
    out = dataclasses.replace(r, checks={**r.checks, "fov_violation_deg": check})
    doctored = plot_closed_loop(
        dataclasses.replace(hybrid_result, runs=(out,)), None, scenario=hybrid
    )
    (fov,) = [ax for ax in doctored.axes if ax.get_title() == "target off the camera axis"]
    (shade,) = _gids(fov, "violated")
    (note,) = _gids(fov, "note")
    assert note.get_texts()[0].get_text() == "limit 30 deg\nviolated at 3 steps, by up to 5 deg"
    t_bad = np.arange(1, r.t.size + 1)[10:13] * hybrid.control_period  # measured after step
    (path,) = shade.get_paths()
    assert path.vertices[:, 0].min() == pytest.approx(t_bad[0])
    assert path.vertices[:, 0].max() == pytest.approx(t_bad[-1])
    # the plans of steps 5 and 15 on every state and input panel, from t = kΔt
    for ax in fig.axes[:6]:
        starts = sorted({ln.get_xdata()[0] for ln in _gids(ax, "prediction")})
        assert starts == pytest.approx([0.5, 1.5])
    plain = dataclasses.replace(hybrid_result.runs[0], predictions={})
    bare = plot_closed_loop(
        dataclasses.replace(hybrid_result, runs=(plain,)), None, scenario=hybrid
    )
    assert not any(_gids(ax, "prediction") for ax in bare.axes)


def test_no_panel_slot_is_left_empty(capped, pendulum3, hybrid, hybrid_result) -> None:
    for result, scenario in ((capped, pendulum3), (hybrid_result, hybrid)):
        fig = plot_closed_loop(result, None, scenario=scenario)
        grid = fig.axes[0].get_subplotspec().get_gridspec()
        covered = np.zeros(grid.get_geometry(), dtype=bool)
        for ax in fig.axes:
            assert ax.get_visible() and ax.lines
            spec = ax.get_subplotspec()
            covered[
                spec.rowspan.start : spec.rowspan.stop, spec.colspan.start : spec.colspan.stop
            ] = True
        assert covered.all()


def test_write_plots_names_files_by_the_configuration(tmp_path: Path) -> None:
    scenario = get_scenario("pendulum1", n_runs=2)
    a = runner.simulate(scenario, sim_time=0.05)
    b = runner.simulate(scenario, ControllerConfig(n_intervals=5), sim_time=0.05)
    paths = write_plots(a, tmp_path, scenario=scenario)
    stem = a.stem()
    assert re.fullmatch(r"pendulum1_ms_euler_[0-9a-f]{8}", stem)
    assert [p.name for p in paths] == [
        f"{stem}_closed_loop.png",
        f"{stem}_closed_loop_run1.png",
        f"{stem}_solve_times.png",
    ]
    other = write_plots(b, tmp_path, scenario=scenario)
    assert not {p.name for p in paths} & {p.name for p in other}  # two grids, no overwrite
    tagged = write_plots(a, tmp_path, scenario=scenario, tag="short")
    assert tagged[0].name == "pendulum1_ms_euler_short_closed_loop.png"
    for path in [*paths, *other, *tagged]:
        assert path.read_bytes().startswith(PNG_MAGIC)
