"""Plots of closed-loop runs in the style of the seed's figs. 4.3/4.7 and 4.4.

:func:`plot_closed_loop` draws one run: the states grouped by label (servicer: position
``p``, quaternion ``q``, velocity ``v``, angular rate ``w``; pendulum: θ and θ̇) with the
reference dashed, the applied inputs with their bounds dashed, every scenario signal (e.g.
``position_error_m``) and the cumulative closed-loop cost Π(t). :func:`plot_solve_times`
draws the solve time of every step with the median and the 5 %/95 % quantiles, and the
iterations on a second axis. :func:`write_plots` writes both for a result.

matplotlib is imported inside the functions only, so ``import sim`` stays light; figures
are drawn on an Agg canvas without touching pyplot's global backend.
"""

from __future__ import annotations

import re
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from ocptune.sim.errors import InvalidScenarioError
from ocptune.sim.runner import ClosedLoopResult, RunRecord
from ocptune.sim.scenario import Scenario

if TYPE_CHECKING:
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure

__all__ = ["MAX_RUN_PLOTS", "plot_closed_loop", "plot_solve_times", "write_plots"]

MAX_RUN_PLOTS = 5  # closed-loop PNGs written per result by :func:`write_plots`
_DPI = 120
_GREEK = frozenset(
    "alpha beta gamma delta epsilon zeta eta theta iota kappa lambda mu nu xi pi rho sigma "
    "tau upsilon phi chi psi omega".split()
)
_UNITS = {"m": "m", "deg": "deg", "rad": "rad", "s": "s", "ms": "ms", "mps": "m/s"}


# ------------------------------------------------------------------------------------------
# labels
# ------------------------------------------------------------------------------------------


def _split_label(label: str) -> tuple[str, str]:
    """``"theta1" -> ("theta", "1")``, ``"qw" -> ("q", "w")``, ``"yaw" -> ("yaw", "")``."""
    m = re.fullmatch(r"([A-Za-z]+?)(\d+)", label)
    if m:
        return m.group(1), m.group(2)
    m = re.fullmatch(r"([A-Za-z]+?)([xyzw])", label)
    if m and (len(m.group(1)) == 1 or _greek_base(m.group(1)) is not None):
        return m.group(1), m.group(2)
    return label, ""


def _greek_base(base: str) -> str | None:
    if base in _GREEK:
        return rf"\{base}"
    if base.startswith("d") and base[1:] in _GREEK:  # dtheta: the time derivative of θ
        return rf"\dot{{\{base[1:]}}}"
    return None


def _tex_base(base: str) -> str | None:
    greek = _greek_base(base)
    if greek is not None:
        return greek
    if re.fullmatch(r"[A-Za-z]", base):
        return base
    return None


def _pretty(label: str) -> str:
    """A state or input name as mathtext where it has the usual form, else unchanged."""
    base, sub = _split_label(label)
    tex = _tex_base(base)
    if tex is None:
        return label
    return f"${tex}_{{{sub}}}$" if sub else f"${tex}$"


def _groups(labels: Sequence[str]) -> list[tuple[str, list[int]]]:
    """Consecutive labels sharing their first character, with a title per group."""
    groups: list[list[int]] = []
    for i, label in enumerate(labels):
        if groups and labels[groups[-1][0]][:1] == label[:1]:
            groups[-1].append(i)
        else:
            groups.append([i])
    out = []
    for idx in groups:
        bases = {_split_label(labels[i])[0] for i in idx}
        if len(idx) > 1 and len(bases) == 1:
            base = bases.pop()
            tex = _tex_base(base)
            title = base if tex is None else f"${tex}$"
        else:
            title = ", ".join(_pretty(labels[i]) for i in idx)
        out.append((title, idx))
    return out


def _signal_label(name: str) -> str:
    """``"position_error_m" -> "position error [m]"``."""
    head, _, unit = name.rpartition("_")
    if head and unit in _UNITS:
        return f"{head.replace('_', ' ')} [{_UNITS[unit]}]"
    return name.replace("_", " ")


# ------------------------------------------------------------------------------------------
# figures
# ------------------------------------------------------------------------------------------


def _new_figure(width: float, height: float) -> Figure:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width, height), layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def _save(fig: Figure, path: str | Path | None) -> None:
    if path is not None:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(path, dpi=_DPI)


def _resolve_scenario(result: ClosedLoopResult, scenario: Scenario | None) -> Scenario:
    if scenario is not None:
        if scenario.name != result.scenario:
            raise InvalidScenarioError(
                f"`scenario` must be the one the result was simulated with "
                f"({result.scenario!r}), but got {scenario.name!r}."
            )
        return scenario
    from ocptune.sim.scenarios import SCENARIOS, get_scenario

    if result.scenario not in SCENARIOS:
        raise InvalidScenarioError(
            f"Scenario {result.scenario!r} is not registered, so its labels and input bounds "
            "are unknown; pass `scenario=` (the Scenario the result was simulated with)."
        )
    return get_scenario(result.scenario)  # the plant factory is lazy: nothing is started


def _state_times(r: RunRecord) -> np.ndarray:
    """Times of ``r.x`` (K + 1 rows); with a single step only ``x[0]`` has a known time."""
    if r.t.size > 1:
        return np.append(r.t, r.t[-1] + (r.t[1] - r.t[0]))
    return r.t


def _legend_right(ax: Axes) -> None:
    if len(ax.get_legend_handles_labels()[0]) < 2:
        return  # a single curve is named by the panel title
    # outside the axes: the curves fill the whole panel, any inside place hides some
    ax.legend(
        fontsize="x-small",
        loc="upper left",
        bbox_to_anchor=(1.0, 1.0),
        frameon=False,
        handlelength=1.5,
        borderaxespad=0.3,
    )


def _input_limits(ax: Axes, u: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> None:
    """Dashed bound lines; a bound far outside the applied inputs is named, not drawn."""
    data_lo, data_hi = float(np.min(u)), float(np.max(u))
    span = max(data_hi - data_lo, 1e-12)
    shown: list[float] = []
    hidden: list[float] = []
    for b in sorted({float(v) for v in np.concatenate([lo, hi]) if np.isfinite(v)}):
        gap = abs(b - float(np.clip(b, data_lo, data_hi)))
        # if the inputs stay far inside their bounds, drawing the bounds flattens them
        (shown if gap <= max(span, 0.25 * abs(b)) else hidden).append(b)
    for i, b in enumerate(shown):
        ax.axhline(b, color="0.35", ls="--", lw=0.9, label="bounds" if i == 0 else None)
    if hidden:
        ax.text(
            0.99,
            0.02,
            "bounds " + ", ".join(f"{b:g}" for b in hidden) + " off scale",
            transform=ax.transAxes,
            ha="right",
            va="bottom",
            fontsize="x-small",
            color="0.35",
        )


def plot_closed_loop(
    result: ClosedLoopResult,
    path: str | Path | None,
    run: int = 0,
    *,
    scenario: Scenario | None = None,
) -> Figure:
    """Closed-loop plot of one run (seed figs. 4.3 and 4.7).

    Parameters
    ----------
    result : ClosedLoopResult
        The simulated result.
    path : str or Path or None
        Write a PNG there (parent directories are created); None: only return the figure.
    run : int
        Index into ``result.runs``.
    scenario : Scenario, optional
        The scenario the result was simulated with, for the state/input labels and the
        input bounds; default the registered scenario of that name, built with defaults.

    Returns
    -------
    matplotlib.figure.Figure
        Panels: one per state group (reference dashed), one per input group (applied
        inputs as held, bounds dashed), one per scenario signal, and Π(t) = Σ stage cost
        [-] with failed solves marked by red crosses.
    """
    if not 0 <= run < len(result.runs):
        raise InvalidScenarioError(f"`0 <= run < {len(result.runs)}` must hold, but got {run=}.")
    sc = _resolve_scenario(result, scenario)
    r = result.runs[run]
    problem = sc.problem
    state_labels = tuple(sc.state_labels) or tuple(sc.model.state_names)
    input_labels = tuple(sc.input_labels) or tuple(sc.model.input_names)
    state_groups = _groups(state_labels)
    input_groups = _groups(input_labels)
    n_panels = len(state_groups) + len(input_groups) + len(r.signals) + 1
    ncols = 1 if n_panels <= 2 else 2 if n_panels <= 6 else 3
    nrows = -(-n_panels // ncols)
    fig = _new_figure(4.6 * ncols, 2.7 * nrows + 0.5)
    axes = fig.subplots(nrows, ncols, sharex=True, squeeze=False).ravel()
    panels = iter(axes)
    tx = _state_times(r)
    nx_t = tx.size
    for title, idx in state_groups:
        ax = next(panels)
        for c, i in enumerate(idx):
            colour = f"C{c % 10}"
            ax.plot(tx, r.x[:nx_t, i], color=colour, lw=1.3, label=_pretty(state_labels[i]))
            ax.plot(tx, r.reference[:nx_t, i], color=colour, lw=0.9, ls="--")
        ax.set_title(f"state {title}  (reference dashed)", fontsize="medium")
        _legend_right(ax)
    for title, idx in input_groups:
        ax = next(panels)
        for c, i in enumerate(idx):
            ax.step(
                r.t,
                r.u[:, i],
                where="post",
                color=f"C{c % 10}",
                lw=1.2,
                label=_pretty(input_labels[i]),
            )
        _input_limits(ax, r.u[:, idx], problem.u_min[idx], problem.u_max[idx])
        ax.set_title(f"input {title}  (applied)", fontsize="medium")
        _legend_right(ax)
    for name, values in r.signals.items():
        ax = next(panels)
        ax.plot(r.t, values, color="C3", lw=1.2)
        ax.set_title(_signal_label(name), fontsize="medium")
        ax.set_ylim(bottom=min(0.0, float(np.min(values))))
    ax = next(panels)
    pi = np.cumsum(r.stage_cost)
    ax.step(r.t, pi, where="post", color="k", lw=1.3)
    failed = ~r.success
    if np.any(failed):
        ax.plot(
            r.t[failed],
            pi[failed],
            "x",
            color="tab:red",
            ms=6,
            label=f"failed solve ({int(np.sum(failed))})",
        )
        # Π rises from the lower left: its lower right corner is free
        ax.legend(fontsize="x-small", loc="lower right")
    ax.set_title(f"closed-loop cost Π(t), Π = {r.closed_loop_cost:.4g}", fontsize="medium")
    for ax in panels:  # unused cells of the grid
        ax.set_visible(False)
    for ax in axes:
        ax.grid(True, lw=0.4, alpha=0.5)
    for k, ax in enumerate(axes[:n_panels]):
        if k + ncols >= n_panels:  # the lowest panel of its column carries the time axis
            ax.set_xlabel("t [s]")
            ax.xaxis.set_tick_params(labelbottom=True)
    cfg = result.config
    runs = f", run {run} of {len(result.runs)}" if len(result.runs) > 1 else ""
    fig.suptitle(
        f"{result.scenario}: {cfg.method} / {cfg.solver}{runs}: Π = {r.closed_loop_cost:.4g}, "
        f"failed solves {int(np.sum(failed))}/{r.t.size}"
    )
    _save(fig, path)
    return fig


def plot_solve_times(result: ClosedLoopResult, path: str | Path | None) -> Figure:
    """Solve time over time for every run (seed fig. 4.4).

    The cold first solve of each run is a grey cross (clipped to the top of the axis, with
    its value written, when it is far above the rest); the horizontal lines are the median
    (dashed) and the 5 %/95 % quantiles (dotted) of the warm solves of all runs, the same
    statistics as ``result.summary()["solve_time"]``. Iterations are on the right axis;
    failed solves are red crosses.

    Parameters
    ----------
    result : ClosedLoopResult
        The simulated result.
    path : str or Path or None
        Write a PNG there (parent directories are created); None: only return the figure.

    Returns
    -------
    matplotlib.figure.Figure
    """
    stats = result.solve_time_stats("wall")
    fig = _new_figure(9.0, 4.2)
    ax = fig.subplots()
    ax_it = ax.twinx()
    many = len(result.runs) > 1
    warm_max = 0.0
    for i, r in enumerate(result.runs):
        colour = f"C{i % 10}"
        ms = 1e3 * r.solve_wall
        label = f"run {i}" if many else "solve time (warm)"
        ax.plot(r.t[1:], ms[1:], ".-", color=colour, ms=2.5, lw=0.7, label=label)
        ax_it.step(r.t, r.iterations, where="post", color=colour, lw=0.7, alpha=0.3)
        bad = np.flatnonzero(~r.success)
        if bad.size:
            ax.plot(
                r.t[bad],
                ms[bad],
                "x",
                color="tab:red",
                ms=6,
                label="failed solve" if i == 0 or not many else None,
            )
        if ms.size > 1:
            warm_max = max(warm_max, float(np.max(ms[1:])))
    top = 1.15 * warm_max if warm_max > 0 else None
    clipped = []
    for i, r in enumerate(result.runs):
        first = 1e3 * float(r.solve_wall[0])
        y = first if top is None or first <= top else top
        if y != first:
            clipped.append(first)
        ax.plot(
            [r.t[0]],
            [y],
            "x",
            color="0.5",
            ms=8,
            mew=1.5,
            label="first (cold) solve" if i == 0 else None,
        )
    if clipped:
        ax.annotate(
            f"cold: {max(clipped):.1f} ms",
            (result.runs[0].t[0], top),
            xytext=(6, -10),
            textcoords="offset points",
            fontsize="x-small",
            color="0.4",
        )
    for key, ls, name in (
        ("median_s", "--", "median"),
        ("p05_s", ":", "5 %"),
        ("q95_s", ":", "95 %"),
    ):
        value = stats[key]
        if value is not None:
            ax.axhline(1e3 * value, color="k", ls=ls, lw=1.0, label=f"{name} {1e3 * value:.2f} ms")
    if top is not None:
        ax.set_ylim(0.0, top)
    else:
        ax.set_ylim(bottom=0.0)
    ax_it.set_ylim(0, max(result.config.max_iter, 1) * 1.05 + 0.5)
    ax_it.set_ylabel("iterations (shaded steps)", color="0.4")
    ax_it.tick_params(axis="y", colors="0.4")
    ax.set_xlabel("t [s]")
    ax.set_ylabel("wall-clock solve time [ms]")
    ax.grid(True, lw=0.4, alpha=0.5)
    ax.legend(fontsize="x-small", ncols=3, loc="upper right")
    cfg = result.config
    ax.set_title(
        f"{result.scenario}: {cfg.method} / {cfg.solver}, solve time per control step "
        f"(max_iter {cfg.max_iter})",
        fontsize="medium",
    )
    _save(fig, path)
    return fig


def write_plots(
    result: ClosedLoopResult, out_dir: str | Path, *, scenario: Scenario | None = None
) -> list[Path]:
    """Write the closed-loop and solve-time PNGs of ``result`` into ``out_dir``.

    Files: ``<scenario>_<method>_closed_loop.png`` (``result.runs[0]``),
    ``..._solve_times.png`` (all runs) and, with several runs, ``..._closed_loop_run<i>.png``
    for ``result.runs[i]``, ``1 <= i < MAX_RUN_PLOTS`` (0-based like the keys written by
    ``result.save``).

    Parameters
    ----------
    result : ClosedLoopResult
        The simulated result.
    out_dir : str or Path
        Directory, created if missing.
    scenario : Scenario, optional
        As for :func:`plot_closed_loop`.

    Returns
    -------
    list of Path
        The written files, closed-loop plots first.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    sc = _resolve_scenario(result, scenario)
    stem = f"{result.scenario}_{result.config.method}"
    written = []
    for run in range(min(len(result.runs), MAX_RUN_PLOTS)):
        path = out / (f"{stem}_closed_loop.png" if run == 0 else f"{stem}_closed_loop_run{run}.png")
        plot_closed_loop(result, path, run, scenario=sc)
        written.append(path)
    path = out / f"{stem}_solve_times.png"
    plot_solve_times(result, path)
    written.append(path)
    return written
