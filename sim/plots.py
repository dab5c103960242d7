"""Plots of closed-loop runs in the style of the seed's figs. 4.3/4.7 and 4.4.

:func:`plot_closed_loop` draws one run as a control engineer reads it: the states grouped
by label (servicer: position ``p``, quaternion ``q``, velocity ``v``, angular rate ``w``;
pendulum: θ and θ̇) against their reference, or as the tracking error ``x − x_ref`` where
the reference would hide it; the applied inputs with their bounds dashed and the MPC's
requests beyond them; every scenario signal (e.g. the position error) and plant check
(e.g. the target's angle off the camera axis against its 30° limit, violations shaded);
and Π(t) with every solve that did not converge marked by its class
(:data:`sim.runner.OUTCOMES`). Every axis carries its unit (the model's
``state_units``/``input_units``, the scenario's ``quantities``), every time axis the
scenario's phases, and the open-loop plans kept by ``simulate(predictions=...)`` are drawn
over the closed loop from ``t = kΔt``.

:func:`plot_solve_times` draws the solve time of every step against the control period Δt
(the real-time budget), the median and the 5 %/95 % quantiles of the warm solves, their
ECDF, and the iterations in a panel of their own with ``max_iter`` and the steps that
reached it. :func:`write_plots` writes both for a result, named by ``result.stem(tag)``.

matplotlib is imported inside the functions only, so ``import sim`` stays light; figures
are drawn on an Agg canvas without touching pyplot's global backend.
"""

from __future__ import annotations

import math
import re
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from ocptune.sim.errors import InvalidScenarioError
from ocptune.sim.runner import OUTCOME_WORDS, OUTCOMES, ClosedLoopResult, RunRecord
from ocptune.sim.scenario import Quantity, Scenario

if TYPE_CHECKING:
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure

__all__ = ["MAX_RUN_PLOTS", "plot_closed_loop", "plot_solve_times", "write_plots"]

MAX_RUN_PLOTS = 5  # closed-loop PNGs written per result by :func:`write_plots`
#: a state group is drawn as its deviation from the reference when the largest deviation
#: is below this share of the axis an absolute plot would need (the reference's offset,
#: e.g. θ₁ ≈ π beside θ₂ ≈ 0, or its own motion, e.g. the tracking circle of 3 m): there a
#: 0.003 rad error would be a fraction of a pixel
DEVIATION_SHARE = 0.25
_DPI = 100  # the figures stay small (docs/figures keeps examples) and readable
_GREEK = frozenset(
    "alpha beta gamma delta epsilon zeta eta theta iota kappa lambda mu nu xi pi rho sigma "
    "tau upsilon phi chi psi omega".split()
)
_UNITS = {"m": "m", "deg": "deg", "rad": "rad", "s": "s", "ms": "ms", "mps": "m/s"}
#: how each class other than ``converged`` is marked on Π(t): (marker, colour, size)
_OUTCOME_MARKERS = {
    "iteration_limit": ("v", "tab:orange", 5.0),
    "previous_plan": ("x", "tab:red", 6.0),
    "failed": ("X", "tab:purple", 7.0),
}
_LIMIT_COLOUR = "tab:red"
_BUDGET_COLOUR = "tab:red"


# ------------------------------------------------------------------------------------------
# words: outcomes, units, labels
# ------------------------------------------------------------------------------------------


def _outcome_text(counts: Mapping[str, int]) -> str:
    """The classes of :data:`sim.runner.OUTCOMES` in one line, each by its word
    (:data:`sim.runner.OUTCOME_WORDS`): ``"converged 1497 · iteration limit 2 · previous
    plan 1 · failed 0 of 1500"``.
    """
    text = " · ".join(f"{OUTCOME_WORDS[c]} {counts[c]}" for c in OUTCOMES)
    return f"{text} of {sum(counts[c] for c in OUTCOMES)}"


#: what a marker of a class other than ``converged`` means, beside its word in a legend
_OUTCOME_NOTES = {
    "iteration_limit": "iterate applied",
    "previous_plan": "solve failed, last plan applied",
    "failed": "solve failed, no plan to fall back on",
}


def _outcome_label(cls: str, n: int) -> str:
    """``"previous plan 1 (solve failed, last plan applied)"``: the class's word and count
    as in the titles, what it means in parentheses."""
    return f"{OUTCOME_WORDS[cls]} {n} ({_OUTCOME_NOTES[cls]})"


def _unit(units: Iterable[str]) -> str:
    """``" [m]"`` for a group in one unit, ``" [N, N·m]"`` for a mixed one, ``""`` if unknown."""
    distinct = list(dict.fromkeys(u for u in units if u))
    return f" [{', '.join(distinct)}]" if distinct else ""


def _in(unit: str) -> str:
    """A bracketed axis unit (:func:`_unit`) for prose: ``" [m]" -> " m"``."""
    return unit.replace("[", "").replace("]", "")


def _axis_label(label: str, unit: str) -> str:
    """``label [unit]``, on two lines when it is too long for a panel's height."""
    import textwrap

    unit = unit.strip().replace(" ", "\u00a0")  # textwrap does not break a unit apart
    return "\n".join(textwrap.wrap(f"{label} {unit}".strip(), 20))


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


@dataclass(frozen=True)
class _Group:
    """Consecutive components shown in one panel: their indices and their symbol."""

    idx: list[int]
    symbol: str  # "$p$", "$\theta_{1}$", "yaw"
    deviation: str  # the symbol of x − x_ref: "$p - p_\mathrm{ref}$"


def _groups(labels: Sequence[str]) -> list[_Group]:
    """Consecutive labels sharing their first character, with a symbol per group."""
    runs: list[list[int]] = []
    for i, label in enumerate(labels):
        if runs and labels[runs[-1][0]][:1] == label[:1]:
            runs[-1].append(i)
        else:
            runs.append([i])
    return [_group(labels, idx) for idx in runs]


def _group(labels: Sequence[str], idx: list[int]) -> _Group:
    bases = {_split_label(labels[i])[0] for i in idx}
    if len(bases) != 1:
        symbol = ", ".join(_pretty(labels[i]) for i in idx)
        return _Group(idx, symbol, "state − reference")
    base = bases.pop()
    tex = _tex_base(base)
    sub = _split_label(labels[idx[0]])[1] if len(idx) == 1 else ""
    if tex is None:
        name = labels[idx[0]] if len(idx) == 1 else base
        return _Group(idx, name, f"{name} − {name}_ref")
    body = f"{tex}_{{{sub}}}" if sub else tex
    ref_sub = f"{sub},\\mathrm{{ref}}" if sub else "\\mathrm{ref}"
    return _Group(idx, f"${body}$", f"${body} - {tex}_{{{ref_sub}}}$")


def _signal_label(name: str) -> tuple[str, str]:
    """``"position_error_m" -> ("position error", "m")`` for a name without a Quantity."""
    head, _, unit = name.rpartition("_")
    if head and unit in _UNITS:
        return head.replace("_", " "), _UNITS[unit]
    return name.replace("_", " "), ""


def _quantity(scenario: Scenario, name: str) -> Quantity:
    q = scenario.quantities.get(name)
    if q is not None:
        return q
    label, unit = _signal_label(name)
    return Quantity(label=label, unit=unit)


def _ms(seconds: float) -> str:
    return f"{1e3 * seconds:.3g} ms"


# ------------------------------------------------------------------------------------------
# figure plumbing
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


def _panel_grid(fig: Figure, n_panels: int, ncols: int) -> list[Axes]:
    """``n_panels`` axes sharing the time axis, ``ncols`` per row; the panels of the last
    row widen to fill it (no empty slot), and only they carry the time tick labels."""
    nrows = -(-n_panels // ncols)
    last = n_panels - (nrows - 1) * ncols
    sub = math.lcm(ncols, last)
    gs = fig.add_gridspec(nrows, sub)
    axes: list[Axes] = []
    for k in range(n_panels):
        row, pos = divmod(k, ncols)
        width = sub // (last if row == nrows - 1 else ncols)
        axes.append(
            fig.add_subplot(
                gs[row, pos * width : (pos + 1) * width], sharex=axes[0] if axes else None
            )
        )
    for ax in axes[: n_panels - last]:
        ax.tick_params(labelbottom=False)
    for ax in axes[n_panels - last :]:
        ax.set_xlabel("t [s]")
    for ax in axes:
        ax.grid(True, lw=0.4, alpha=0.5)
    return axes


def _legend_right(ax: Axes, *, force: bool = False) -> None:
    if not force and len(ax.get_legend_handles_labels()[0]) < 2:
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


def _mark_phases(ax: Axes, phases: Sequence[tuple[str, float]], *, names: bool) -> None:
    """A vertical line at the start of each phase after t = 0 (``gid`` ``"phase <name>"``)
    and, with ``names``, each phase's name at the top of the axes where it begins."""
    for name, start in phases:
        if start > 0:
            ax.axvline(start, color="0.25", lw=0.9, ls="-.", gid=f"phase {name}", zorder=1.5)
        if names:
            ax.text(
                start,
                0.98,
                f" {name}",
                transform=ax.get_xaxis_transform(),
                ha="left",
                va="top",
                fontsize="x-small",
                color="0.25",
            )


def _headroom(ax: Axes, share: float) -> None:
    """Free ``share`` of the data's height above it, for notes and phase names."""
    lo, hi = ax.get_ylim()
    ax.set_ylim(lo, hi + share * (hi - lo))


def _state_times(r: RunRecord, dt: float) -> np.ndarray:
    """Times of ``r.x`` (K + 1 rows): ``t_k = k Δt``."""
    return np.arange(r.x.shape[0]) * dt


def _control_period(result: ClosedLoopResult, scenario: Scenario) -> float:
    return result.control_period if result.control_period > 0 else scenario.control_period


# ------------------------------------------------------------------------------------------
# closed loop
# ------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class _Prediction:
    """A kept open-loop plan: times from ``kΔt``, states (absolute and x − x_ref), inputs."""

    k: int
    t: np.ndarray
    x: np.ndarray
    x_dev: np.ndarray
    u: np.ndarray


def _predictions(r: RunRecord, scenario: Scenario) -> list[_Prediction]:
    out = []
    for k in sorted(r.predictions):
        p = r.predictions[k]
        t = np.asarray(p["t"], dtype=float)
        ref = np.asarray(scenario.reference(t), dtype=float)
        if scenario.adjust_reference is not None:  # as the MPC saw it at step k
            ref = scenario.adjust_reference(r.x[k], ref)
        x = np.asarray(p["x"], dtype=float)
        out.append(_Prediction(k, t, x, x - ref, np.asarray(p["u"], dtype=float)))
    return out


def _as_deviation(x: np.ndarray, ref: np.ndarray) -> bool:
    """Whether the group reads better as x − x_ref (:data:`DEVIATION_SHARE`)."""
    dev = float(np.max(np.abs(x - ref), initial=0.0))
    axis = max(float(np.ptp(np.concatenate([x.ravel(), ref.ravel()]))), float(np.max(np.abs(ref))))
    return dev < DEVIATION_SHARE * axis


def _draw_prediction(ax: Axes, p: _Prediction, y: np.ndarray, colour: str) -> None:
    from matplotlib import patheffects

    # thin, on a white halo: it stays apart from the closed loop where the two coincide
    halo = [patheffects.Stroke(linewidth=2.4, foreground="white"), patheffects.Normal()]
    (line,) = ax.plot(p.t, y, color=colour, lw=0.9, zorder=3, path_effects=halo)
    line.set_gid(f"prediction k={p.k}")
    ax.plot(p.t[:1], y[:1], "o", color=colour, mec="white", mew=0.6, ms=3.5, zorder=3)


def _note(ax: Axes, text: str) -> None:
    """A small note where it hides the fewest curves (a legend without handles, placed
    "best" when drawn), beside the panel's own legend; ``gid`` ``"note"``."""
    from matplotlib.legend import Legend
    from matplotlib.lines import Line2D

    note = Legend(
        ax,
        [Line2D([], [], ls="none")],
        [text],
        loc="best",
        fontsize="x-small",
        handlelength=0,
        handletextpad=0,
        borderpad=0.3,
        framealpha=0.8,
        edgecolor="none",
    )
    note.set_gid("note")
    ax.add_artist(note)


def _state_panel(
    ax: Axes,
    group: _Group,
    tx: np.ndarray,
    r: RunRecord,
    units: Sequence[str],
    labels: Sequence[str],
    preds: Sequence[_Prediction],
) -> None:
    idx = group.idx
    x, ref = r.x[:, idx], r.reference[:, idx]
    unit = _unit(units[i] for i in idx)
    deviation = _as_deviation(x, ref)
    if deviation:
        ax.axhline(0.0, color="k", lw=0.8, ls="--", gid="reference")
    y = x - ref if deviation else x
    for c, i in enumerate(idx):
        colour = f"C{c % 10}"
        ax.plot(tx, y[:, c], color=colour, lw=1.3, label=_pretty(labels[i]))
        if not deviation:
            ax.plot(tx, ref[:, c], color=colour, lw=0.9, ls="--", gid="reference")
        for p in preds:
            _draw_prediction(ax, p, (p.x_dev if deviation else p.x)[:, i], colour)
    if deviation:
        ax.set_title(f"tracking error {group.deviation}", fontsize="medium")
        ax.set_ylabel(f"{group.deviation}{unit}")
    else:
        ax.set_title(f"state {group.symbol}", fontsize="medium")
        ax.set_ylabel(f"{group.symbol}{unit}")
    _legend_right(ax)


def _input_limits(ax: Axes, u: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> str:
    """Dashed bound lines; a bound far outside the inputs is named (returned), not drawn."""
    data_lo, data_hi = float(np.min(u)), float(np.max(u))
    span = max(data_hi - data_lo, 1e-12)
    hidden: list[float] = []
    for b in sorted({float(v) for v in np.concatenate([lo, hi]) if np.isfinite(v)}):
        gap = abs(b - float(np.clip(b, data_lo, data_hi)))
        # if the inputs stay far inside their bounds, drawing the bounds flattens them
        if gap <= max(span, 0.25 * abs(b)):
            ax.axhline(b, color="0.35", ls="--", lw=0.9, gid="bounds")
        else:
            hidden.append(b)
    return "bounds " + ", ".join(f"{b:g}" for b in hidden) + " off scale" if hidden else ""


def _input_panel(
    ax: Axes,
    group: _Group,
    r: RunRecord,
    bounds: tuple[np.ndarray, np.ndarray],
    units: Sequence[str],
    labels: Sequence[str],
    preds: Sequence[_Prediction],
    dt: float,
) -> None:
    idx = group.idx
    lo, hi = bounds[0][idx], bounds[1][idx]
    unit = _unit(units[i] for i in idx)
    t_hold = np.append(r.t, r.t[-1] + dt)  # each input is held for its period
    for c, i in enumerate(idx):
        colour = f"C{c % 10}"
        u = np.append(r.u[:, i], r.u[-1, i])
        ax.step(t_hold, u, where="post", color=colour, lw=1.2, label=_pretty(labels[i]))
        for p in preds:
            _draw_prediction(ax, p, p.u[:, i], colour)
    shown = np.concatenate([r.u[:, idx].ravel(), *(p.u[:, idx].ravel() for p in preds)])
    notes = [_input_limits(ax, shown, lo, hi)]
    # the runner's input_violation restricted to this group, in the group's own unit;
    # circled where it is visible, beyond 1 % of the bounds' range (a solver's tolerance,
    # 1e-7 N on 10 N, is not)
    req = r.u_requested[:, idx]
    beyond = np.maximum(np.maximum(req - hi, lo - req), 0.0)
    worst = float(np.max(beyond, initial=0.0))
    seen = np.flatnonzero(beyond.max(axis=1) > 0.01 * float(np.max(hi - lo)))
    if worst == 0:
        notes.append(f"input_violation 0{_in(unit)}: requests within bounds")
    else:
        circled = f", {seen.size} steps beyond 1 % of the range" if seen.size else ""
        notes.append(f"input_violation up to {worst:.2g}{_in(unit)}{circled}")
    if seen.size:
        out = np.argmax(beyond[seen], axis=1)  # the component furthest out at each step
        ax.plot(
            r.t[seen],
            req[seen, out],
            "o",
            mfc="none",
            color=_LIMIT_COLOUR,
            ms=4,
            ls="none",
            gid="request beyond bounds",
        )
    _note(ax, "\n".join(n for n in notes if n))
    _headroom(ax, 0.3)
    ax.set_title(f"input {group.symbol}", fontsize="medium")
    ax.set_ylabel(f"{group.symbol}{unit}")
    _legend_right(ax)


def _signal_panel(ax: Axes, t: np.ndarray, values: np.ndarray, q: Quantity) -> None:
    unit = _unit([q.unit])
    ax.plot(t, values, color="C3", lw=1.2)
    if q.limit is not None:
        ax.axhline(q.limit, color=_LIMIT_COLOUR, ls="--", lw=1.0, gid="limit")
        _note(ax, f"limit {q.limit:g}{_in(unit)}")
    ax.set_title(q.label, fontsize="medium")
    ax.set_ylabel(_axis_label(q.label, unit))
    ax.set_ylim(bottom=min(0.0, float(np.min(values))))


def _check_panel(ax: Axes, t: np.ndarray, check: np.ndarray, q: Quantity) -> None:
    """A plant check (value − limit, positive violated): the quantity itself against its
    limit when the limit is known, else the violation against 0; violations shaded."""
    unit = _unit([q.unit])
    limit = 0.0 if q.limit is None else q.limit
    value = check + limit
    bad = check > 0
    ax.plot(t, value, color="C3", lw=1.2)
    ax.axhline(limit, color=_LIMIT_COLOUR, ls="--", lw=1.0, gid="limit")
    if np.any(bad):
        ax.fill_between(
            t, limit, value, where=bad, color=_LIMIT_COLOUR, alpha=0.3, lw=0, gid="violated"
        )
        status = (
            f"violated at {int(np.sum(bad))} steps, by up to {float(np.max(check)):.3g}{_in(unit)}"
        )
    else:
        status = f"never violated (max {float(np.max(value)):.3g}{_in(unit)})"
    head = f"limit {limit:g}{_in(unit)}" if q.limit is not None else "violation: above 0"
    _note(ax, f"{head}\n{status}")
    ax.set_title(q.label, fontsize="medium")
    ax.set_ylabel(_axis_label(q.label, unit))
    top = max(float(np.max(value)), limit)
    ax.set_ylim(
        bottom=min(0.0, float(np.min(value))),
        top=top + 0.45 * (top - min(0.0, float(np.min(value)))),
    )


def _cost_panel(ax: Axes, r: RunRecord) -> None:
    pi = np.cumsum(r.stage_cost)
    ax.step(r.t, pi, where="post", color="k", lw=1.3)
    outcomes = r.outcomes
    for cls, (marker, colour, size) in _OUTCOME_MARKERS.items():
        hit = outcomes == cls
        if np.any(hit):
            ax.plot(
                r.t[hit],
                pi[hit],
                marker,
                color=colour,
                ms=size,
                ls="none",
                label=_outcome_label(cls, int(np.sum(hit))),
                gid=f"outcome {cls}",
            )
    ax.set_title("closed-loop cost Π(t) = Σ stage cost", fontsize="medium")
    ax.set_ylabel("Π(t) [-]")
    _legend_right(ax, force=len(ax.get_legend_handles_labels()[0]) > 0)


def _figure_legend(fig: Figure, preds: Sequence[_Prediction]) -> None:
    """What each line style means, once for all panels: the styles drawn (by ``gid``)."""
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch

    drawn = {
        str(a.get_gid()).split(" k=")[0].split(" ")[0]
        for ax in fig.axes
        for a in ax.get_children()
        if a.get_gid()
    }
    ks = ", ".join(str(p.k) for p in preds)
    styles: list[tuple[str, Any]] = [
        (
            "reference",
            Line2D([], [], color="0.3", ls="--", lw=0.9, label="reference (0 for an error)"),
        ),
        ("bounds", Line2D([], [], color="0.35", ls="--", lw=0.9, label="input bounds")),
        (
            "request",
            Line2D(
                [],
                [],
                color=_LIMIT_COLOUR,
                marker="o",
                mfc="none",
                ls="none",
                ms=4,
                label="request beyond bounds",
            ),
        ),
        ("limit", Line2D([], [], color=_LIMIT_COLOUR, ls="--", lw=1.0, label="limit")),
        ("violated", Patch(color=_LIMIT_COLOUR, alpha=0.3, label="violated")),
        ("phase", Line2D([], [], color="0.25", ls="-.", lw=0.9, label="phase start")),
        (
            "prediction",
            Line2D(
                [],
                [],
                color="0.3",
                lw=0.8,
                marker="o",
                ms=2.5,
                label=f"open-loop plans from t = kΔt, k = {ks}",
            ),
        ),
    ]
    handles = [h for key, h in styles if key in drawn]
    if handles:
        fig.legend(
            handles=handles,
            loc="outside lower center",
            ncols=len(handles),
            fontsize="small",
            frameon=False,
        )


def _closed_loop_title(result: ClosedLoopResult, run: int) -> str:
    cfg = result.config
    r = result.runs[run]
    n = len(result.runs)
    head = f"{result.scenario}: {cfg.method} / {cfg.solver} (max_iter {cfg.max_iter})"
    counts = _outcome_text(r.outcome_counts())
    if n == 1:
        return f"{head}\nsolves: {counts} · Π = {r.closed_loop_cost:.4g}"
    return (
        f"{head}, run {run} of {n} (0-based)\n"
        f"solves of run {run}: {counts}\n"
        f"Π = {r.closed_loop_cost:.4g} (run {run}); mean over the {n} runs "
        f"{result.closed_loop_cost:.4g}"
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
        The scenario the result was simulated with, for the labels, input bounds,
        quantities, phases and the reference of the predictions; default the registered
        scenario of that name, built with defaults (pass the one you simulated when you
        built it with options that move its phases, e.g. ``duration``).

    Returns
    -------
    matplotlib.figure.Figure
        Panels, none left empty (the last row widens): one per state group — absolute
        with the reference dashed, or as the tracking error ``x − x_ref`` where the
        deviation is below :data:`DEVIATION_SHARE` of the absolute axis; one per input
        group (applied inputs as held, bounds dashed, the MPC's requests beyond the bounds,
        i.e. the runner's ``input_violation``, in the group's unit); one per scenario
        signal; one per plant check (the quantity against its limit, violations shaded);
        and Π(t) with the solves of each class but ``converged`` marked. The scenario's
        phases are marked on every panel; the plans of ``result.runs[run].predictions``
        are thin lines of the component's colour on a white halo from a dot at
        ``t = kΔt`` (``gid`` ``"prediction k=<k>"``). The title
        counts the run's solves per class and gives its Π (and, with several runs, the
        mean Π over runs, the table's number).
    """
    if not 0 <= run < len(result.runs):
        raise InvalidScenarioError(f"`0 <= run < {len(result.runs)}` must hold, but got {run=}.")
    sc = _resolve_scenario(result, scenario)
    r = result.runs[run]
    dt = _control_period(result, sc)
    model = sc.model
    state_labels = tuple(sc.state_labels) or tuple(model.state_names)
    input_labels = tuple(sc.input_labels) or tuple(model.input_names)
    state_units = result.state_units if len(result.state_units) == model.nx else model.state_units
    input_units = result.input_units if len(result.input_units) == model.nu else model.input_units
    state_groups, input_groups = _groups(state_labels), _groups(input_labels)
    checks = {k: v for k, v in r.checks.items() if k != "input_violation"}  # on the inputs
    n_panels = len(state_groups) + len(input_groups) + len(r.signals) + len(checks) + 1
    ncols = 1 if n_panels <= 2 else 2 if n_panels <= 6 else 3
    nrows = -(-n_panels // ncols)
    fig = _new_figure(4.8 * ncols, 2.6 * nrows + 0.8)
    axes = _panel_grid(fig, n_panels, ncols)
    panels = iter(axes)
    tx = _state_times(r, dt)
    preds = _predictions(r, sc)
    for group in state_groups:
        _state_panel(next(panels), group, tx, r, state_units, state_labels, preds)
    problem = sc.problem
    for group in input_groups:
        bounds = (problem.u_min, problem.u_max)
        _input_panel(next(panels), group, r, bounds, input_units, input_labels, preds, dt)
    for name, values in r.signals.items():
        _signal_panel(next(panels), r.t, values, _quantity(sc, name))
    for name, values in checks.items():
        _check_panel(next(panels), tx[1:], values, _quantity(sc, name))  # measured after step
    _cost_panel(next(panels), r)
    t_end = max([float(tx[-1]), *(float(p.t[-1]) for p in preds)])
    axes[0].set_xlim(0.0, t_end)
    for k, ax in enumerate(axes):
        if k < ncols and sc.phases:
            _headroom(ax, 0.12)
        _mark_phases(ax, sc.phases, names=k < ncols)
    _figure_legend(fig, preds)
    fig.suptitle(_closed_loop_title(result, run))
    _save(fig, path)
    return fig


# ------------------------------------------------------------------------------------------
# solve times
# ------------------------------------------------------------------------------------------


def _solve_time_axis(ax: Axes, result: ClosedLoopResult, dt: float) -> None:
    """The solve times of every run against time, the fallbacks marked by class, solves
    over Δt circled; logarithmic when Δt lies more than three times above the slowest
    warm solve (a linear axis would squash them to its floor)."""
    many = len(result.runs) > 1
    warm = np.concatenate([1e3 * r.solve_wall[1:] for r in result.runs])
    for i, r in enumerate(result.runs):
        ms = 1e3 * r.solve_wall
        label = f"run {i}" if many else "warm solves"
        ax.plot(r.t[1:], ms[1:], ".-", color=f"C{i % 10}", ms=2.5, lw=0.7, label=label)
    warm_max = float(np.max(warm)) if warm.size else 0.0
    budget = 1e3 * dt
    if budget > 3.0 * warm_max > 0:
        bottom, top = 0.7 * float(np.min(warm[warm > 0])), 1.5 * budget
        ax.set_yscale("log")
    else:
        bottom, top = 0.0, max(1.15 * warm_max, 1.1 * budget, 1e-3)
    for cls in ("previous_plan", "failed"):
        marker, colour, size = _OUTCOME_MARKERS[cls]
        t = np.concatenate([r.t[r.outcomes == cls] for r in result.runs])
        y = np.concatenate([1e3 * r.solve_wall[r.outcomes == cls] for r in result.runs])
        if t.size:
            label = _outcome_label(cls, t.size)
            ax.plot(t, np.minimum(y, top), marker, color=colour, ms=size, ls="none", label=label)
    _cold_solves(ax, result, top)
    if dt > 0:
        t_over = np.concatenate([r.t[r.solve_wall > dt] for r in result.runs])
        y_over = np.concatenate([1e3 * r.solve_wall[r.solve_wall > dt] for r in result.runs])
        if t_over.size:
            n = sum(r.t.size for r in result.runs)
            ax.plot(
                t_over,
                np.minimum(y_over, top),
                "o",
                mfc="none",
                color=_BUDGET_COLOUR,
                ms=7,
                ls="none",
                label=f"over Δt: {t_over.size} of {n}",
            )
    ax.set_ylim(bottom, top)
    ax.set_ylabel("wall-clock solve time [ms]")


def _cold_solves(ax: Axes, result: ClosedLoopResult, top: float) -> None:
    """The cold first solve of each run: a grey cross, clipped to ``top`` with its value."""
    clipped = []
    for i, r in enumerate(result.runs):
        first = 1e3 * float(r.solve_wall[0])
        if first > top:
            clipped.append(first)
        label = "first (cold) solve" if i == 0 else None
        ax.plot([r.t[0]], [min(first, top)], "x", color="0.5", ms=8, mew=1.5, label=label)
    if clipped:
        ax.annotate(
            f"cold: {max(clipped):.1f} ms",
            (float(result.runs[0].t[0]), top),
            xytext=(6, -10),
            textcoords="offset points",
            fontsize="x-small",
            color="0.4",
        )


def _time_lines(axes: Sequence[Axes], stats: Mapping[str, Any], dt: float) -> None:
    """Δt (the budget) and the warm solves' median and 5 %/95 % quantiles, across ``axes``;
    only the first axes' lines are labelled."""
    lines: list[tuple[float, dict[str, Any], str]] = [
        (stats[key], {"color": "k", "ls": ls, "lw": 1.0}, f"{name} {1e3 * stats[key]:.2f} ms")
        for key, ls, name in (
            ("p05_s", ":", "5 %"),
            ("median_s", "--", "median"),
            ("q95_s", "-.", "95 %"),
        )
        if stats[key] is not None
    ]
    if dt > 0:
        budget: dict[str, Any] = {"color": _BUDGET_COLOUR, "lw": 1.6, "gid": "budget"}
        lines.append((dt, budget, f"Δt = {_ms(dt)} budget"))
    for k, ax in enumerate(axes):
        for value, style, label in lines:
            ax.axhline(1e3 * value, label=label if k == 0 else None, **style)


def _ecdf_panel(ax: Axes, result: ClosedLoopResult, dt: float) -> None:
    """The ECDF of the warm solves of all runs, its value axis shared with the solve times."""
    warm = np.sort(np.concatenate([1e3 * r.solve_wall[1:] for r in result.runs]))
    if warm.size:
        share = np.arange(1, warm.size + 1) / warm.size
        ax.plot(share, warm, color="k", lw=1.2, drawstyle="steps-pre")
        if dt > 0:
            within = float(np.mean(warm <= 1e3 * dt))
            _note(ax, f"{100 * within:.1f} % within Δt")
    ax.set_xlim(0.0, 1.0)
    ax.set_xlabel("share of warm solves ≤ y [-]")
    ax.tick_params(labelleft=False)
    ax.set_title("ECDF of warm solves", fontsize="medium")


def _iterations_panels(ax: Axes, ax_hist: Axes, result: ClosedLoopResult) -> None:
    """Iterations per step with ``max_iter`` and the steps that reached it without
    converging (of any class: :meth:`ClosedLoopResult.at_iteration_cap`, named by class in
    the legend), and their histogram beside."""
    mi = result.config.max_iter
    t_hit, y_hit = [], []
    for i, r in enumerate(result.runs):
        ax.step(r.t, r.iterations, where="post", color=f"C{i % 10}", lw=0.8)
        hit = (~r.success) & (r.iterations >= mi)
        t_hit.append(r.t[hit])
        y_hit.append(r.iterations[hit])
    ax.axhline(mi, color="0.3", ls="--", lw=1.0, label=f"max_iter = {mi}")
    t, y = np.concatenate(t_hit), np.concatenate(y_hit)
    if t.size:
        by_class = ", ".join(
            f"{OUTCOME_WORDS[c]} {n}" for c, n in result.at_iteration_cap().items() if n
        )
        label = f"max_iter reached without converging: {t.size} ({by_class})"
        ax.plot(t, y, "v", color=_LIMIT_COLOUR, ms=4, ls="none", label=label, gid="limit reached")
    ax.legend(
        fontsize="x-small",
        loc="lower left",
        bbox_to_anchor=(0.0, 1.0),
        ncols=2,
        frameon=False,
        borderaxespad=0.1,
    )
    ax.set_ylim(0, 1.2 * mi + 0.5)
    ax.set_ylabel("iterations [-]")
    ax.set_xlabel("t [s]")
    values, counts = np.unique(
        np.concatenate([r.iterations for r in result.runs]), return_counts=True
    )
    ax_hist.barh(values, counts, height=0.8, color="0.55")
    ax_hist.axhline(mi, color="0.3", ls="--", lw=1.0)
    ax_hist.set_xlabel("steps [-]")
    ax_hist.tick_params(labelleft=False)


def _solve_time_title(result: ClosedLoopResult) -> str:
    cfg = result.config
    stats = result.solve_time_stats("wall")
    rt = result.real_time()
    runs = f", {len(result.runs)} runs" if len(result.runs) > 1 else ""
    lines = [
        f"{result.scenario}: {cfg.method} / {cfg.solver} (max_iter {cfg.max_iter}), "
        f"solve time per control step{runs}"
    ]
    parts = []
    if stats["median_s"] is not None:
        q95 = f"95 % {1e3 * stats['q95_s']:.2f} ms"
        if rt["q95_over_period"] is not None:
            q95 += f" = {rt['q95_over_period']:.2f} Δt"
        parts.append(f"warm solves: median {1e3 * stats['median_s']:.2f} ms, {q95}")
    if rt["overruns"] is not None:
        n = sum(r.t.size for r in result.runs)
        parts.append(f"over Δt = {_ms(rt['period_s'])}: {rt['overruns']} of {n} solves")
    if parts:
        lines.append("; ".join(parts))
    lines.append(f"solves: {_outcome_text(result.outcome_counts())}")
    return "\n".join(lines)


def plot_solve_times(
    result: ClosedLoopResult, path: str | Path | None, *, scenario: Scenario | None = None
) -> Figure:
    """Solve time over time for every run against the control period (seed fig. 4.4).

    The solve-time panel shows the wall-clock time of every warm solve, the cold first
    solve of each run as a grey cross (clipped to the top of the axis, with its value
    written, when it is far above the rest), the fallbacks by class (``previous_plan``,
    ``failed``, as on the closed-loop figure) and the solves over Δt circled (cold ones
    included, as ``result.real_time()["overruns"]`` counts them). Horizontal lines: Δt,
    the budget (solid red, labelled ``"Δt = 11 ms budget"``, ``gid`` ``"budget"``), and the
    median (dashed), 5 % (dotted) and 95 % (dash-dotted) quantiles of the warm solves of
    all runs, the statistics of ``result.summary()["solve_time"]``. The axis is
    logarithmic when Δt lies more than three times above the slowest warm solve. Beside
    it the ECDF of the warm solves on the same axis; below it the iterations of each step
    with ``max_iter`` dashed and the steps that reached it without converging marked, their
    histogram beside. The title gives q95/Δt, the overruns and the solves per class.

    Parameters
    ----------
    result : ClosedLoopResult
        The simulated result.
    path : str or Path or None
        Write a PNG there (parent directories are created); None: only return the figure.
    scenario : Scenario, optional
        For the phases marked on the time axes; default the registered scenario of that
        name (no phases for an unregistered one).

    Returns
    -------
    matplotlib.figure.Figure
        Axes in this order: solve time, ECDF, iterations, iteration histogram.
    """
    if scenario is not None:
        sc: Scenario | None = _resolve_scenario(result, scenario)
    else:
        from ocptune.sim.scenarios import SCENARIOS

        sc = _resolve_scenario(result, None) if result.scenario in SCENARIOS else None
    dt = result.control_period
    if not dt > 0 and sc is not None:
        dt = sc.control_period
    fig = _new_figure(10.0, 6.6)
    gs = fig.add_gridspec(2, 2, height_ratios=(3.0, 1.2), width_ratios=(4.0, 1.1))
    ax = fig.add_subplot(gs[0, 0])
    ax_cdf = fig.add_subplot(gs[0, 1], sharey=ax)
    ax_it = fig.add_subplot(gs[1, 0], sharex=ax)
    ax_hist = fig.add_subplot(gs[1, 1], sharey=ax_it)
    _solve_time_axis(ax, result, dt)
    _time_lines((ax, ax_cdf), result.solve_time_stats("wall"), dt)
    _ecdf_panel(ax_cdf, result, dt)
    _iterations_panels(ax_it, ax_hist, result)
    ax.tick_params(labelbottom=False)
    # above the panel: inside, any place hides solves, phase names or the Δt line
    ax.legend(
        fontsize="x-small",
        ncols=4,
        loc="lower left",
        bbox_to_anchor=(0.0, 1.0),
        frameon=False,
        borderaxespad=0.2,
    )
    for a in (ax, ax_cdf, ax_it, ax_hist):
        a.grid(True, lw=0.4, alpha=0.5)
    if sc is not None:
        _mark_phases(ax, sc.phases, names=True)
        _mark_phases(ax_it, sc.phases, names=False)
    fig.suptitle(_solve_time_title(result))
    _save(fig, path)
    return fig


def write_plots(
    result: ClosedLoopResult,
    out_dir: str | Path,
    *,
    scenario: Scenario | None = None,
    tag: str | None = None,
) -> list[Path]:
    """Write the closed-loop and solve-time PNGs of ``result`` into ``out_dir``.

    Files, named by ``stem = result.stem(tag)`` (``<scenario>_<method>_<tag>``, the tag by
    default a short hash of the configuration and the scenario's options, so two grids or
    plants never overwrite each other):
    ``<stem>_closed_loop.png`` (``result.runs[0]``), ``<stem>_solve_times.png`` (all runs)
    and, with several runs, ``<stem>_closed_loop_run<i>.png`` for ``result.runs[i]``,
    ``1 <= i < MAX_RUN_PLOTS`` (0-based like the keys written by ``result.save``).

    Parameters
    ----------
    result : ClosedLoopResult
        The simulated result.
    out_dir : str or Path
        Directory, created if missing.
    scenario : Scenario, optional
        As for :func:`plot_closed_loop`.
    tag : str, optional
        The name part after ``<scenario>_<method>_`` (``ocptune simulate --tag``).

    Returns
    -------
    list of Path
        The written files, closed-loop plots first.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    sc = _resolve_scenario(result, scenario)
    stem = result.stem(tag)
    written = []
    for run in range(min(len(result.runs), MAX_RUN_PLOTS)):
        path = out / (f"{stem}_closed_loop.png" if run == 0 else f"{stem}_closed_loop_run{run}.png")
        plot_closed_loop(result, path, run, scenario=sc)
        written.append(path)
    path = out / f"{stem}_solve_times.png"
    plot_solve_times(result, path, scenario=sc)
    written.append(path)
    return written
