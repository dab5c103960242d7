"""The survey's figures (seed figs. 3.3, 3.4, 3.5, 3.10, 3.13), drawn from task records.

Conventions of :mod:`ocptune.sim.plots`: every quantitative axis carries its unit, solve
times are in ms on a log axis with the control period Δt drawn as the real-time budget (red,
``gid="budget"``), figures are drawn on an Agg canvas (pyplot's global state untouched).
Each ``plot_*`` function returns its :class:`~matplotlib.figure.Figure`; the ``write_*``
functions save them, replacing a file only when its bytes change (a resumed survey with
nothing new leaves its files as they were).
"""

from __future__ import annotations

import io
import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from ocptune.sim.survey.alignment import SEED_NAMES
from ocptune.sim.survey.closed_loop import LGR_LOC_STAR, warm_times
from ocptune.sim.survey.summary import BASELINE, relative_costs

if TYPE_CHECKING:
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure

__all__ = [
    "plot_cost",
    "plot_lgr_loc_star",
    "plot_models",
    "plot_q95_over_n",
    "plot_solve_times",
    "write_models_figure",
    "write_scenario_figures",
]

_DPI = 100
_BUDGET_COLOUR = "tab:red"
_SOLVER_COLOURS = {"fatrop": "tab:blue", "ipopt": "tab:orange", "sqp": "tab:green"}
#: the seed's name of each method (its table 3.3), in the table's order
_LABELS = SEED_NAMES
SOLVE_TIME_LABEL = "wall-clock solve time [ms]"
Q95_LABEL = "95 % quantile of the solve time [ms]"
N_MS_LABEL = "MS nodes N^MS [-]"
COST_LABEL = "(Π^m − Π^MS)/Π^MS [%]"


#: line colours of the methods: matplotlib's cycle without its red, which is the budget's
_METHOD_COLOURS = (
    "tab:blue",
    "tab:orange",
    "tab:green",
    "tab:purple",
    "tab:brown",
    "tab:pink",
    "tab:gray",
    "tab:olive",
    "tab:cyan",
)


def _method_colour(method: str) -> str:
    names = list(_LABELS)
    i = names.index(method) if method in names else len(names)
    return _METHOD_COLOURS[i % len(_METHOD_COLOURS)]


def _label(method: str) -> str:
    return _LABELS.get(method, method)


def _colour(solver: str) -> str:
    return _SOLVER_COLOURS.get(solver, "tab:gray")


def _new_figure(width: float, height: float) -> Figure:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width, height), layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def save_if_changed(fig: Figure, path: Path) -> Path:
    """Save ``fig`` as PNG to ``path`` unless the file holds these bytes already."""
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=_DPI, metadata={"Software": None})
    data = buf.getvalue()
    path = Path(path)
    if path.exists() and path.read_bytes() == data:
        return path
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_bytes(data)
    tmp.replace(path)
    return path


def _ok(records: Sequence[Mapping[str, Any]]) -> list[Mapping[str, Any]]:
    return [r for r in records if r.get("ok")]


def _order(values: Sequence[str], reference: Sequence[str]) -> list[str]:
    ref = list(reference)
    return sorted(set(values), key=lambda v: (ref.index(v) if v in ref else len(ref), v))


def _configs(records: Sequence[Mapping[str, Any]]) -> list[str]:
    from ocptune.sim.survey.alignment import parse_config

    codes = {r["task"]["config"] for r in records}
    return sorted(codes, key=lambda c: (parse_config(c).n_steps, c))


def _n_ms(code: str) -> int:
    from ocptune.sim.survey.alignment import parse_config

    return parse_config(code).n_steps


def _methods(records: Sequence[Mapping[str, Any]]) -> list[str]:
    return _order([r["task"]["method"] for r in records], list(_LABELS))


def _solvers(records: Sequence[Mapping[str, Any]]) -> list[str]:
    return _order([r["task"]["solver"] for r in records], list(_SOLVER_COLOURS))


def _period(records: Sequence[Mapping[str, Any]], config: str) -> float:
    for r in records:
        if r["task"]["config"] == config:
            return float(r["task"]["discretization"]["control_period"])
    return math.nan


def _budget(ax: Axes, dt: float, *, label: bool) -> None:
    if dt > 0:
        ax.axhline(
            1e3 * dt,
            color=_BUDGET_COLOUR,
            lw=1.6,
            gid="budget",
            label=f"Δt = {1e3 * dt:.3g} ms budget" if label else None,
        )


def _empty(ax: Axes, text: str) -> None:
    ax.text(0.5, 0.5, text, ha="center", va="center", transform=ax.transAxes, color="0.4")


def plot_solve_times(records: Sequence[Mapping[str, Any]]) -> Figure:
    """Fig. 3.3: per configuration, a box per method × solver — the box from the 5 % to
    the 95 % quantile of the warm solves with the median, whiskers to min and max — the cold
    first solves as grey crosses, the Δt budget, the node count N^m above each method."""
    recs = _ok(records)
    configs = _configs(records) or ["-"]
    methods, solvers = _methods(records), _solvers(records)
    fig = _new_figure(max(6.0, 0.9 * len(methods) * max(1, len(solvers)) / 1.5), 2.6 * len(configs))
    axes = fig.subplots(len(configs), 1, squeeze=False)[:, 0]
    width = 0.8 / max(1, len(solvers))
    for i, (ax, code) in enumerate(zip(axes, configs, strict=True)):
        stats, pos, cols, cold_x, cold_y = [], [], [], [], []
        nodes: dict[str, int] = {}
        for j, m in enumerate(methods):
            for k, s in enumerate(solvers):
                rec = next(
                    (
                        r
                        for r in recs
                        if r["task"]["config"] == code
                        and r["task"]["method"] == m
                        and r["task"]["solver"] == s
                    ),
                    None,
                )
                if rec is None:
                    continue
                nodes[m] = int(rec["task"]["n_nodes"])
                x = j + (k - (len(solvers) - 1) / 2) * width
                cold = 1e3 * np.asarray(rec["cold_solve_s"], dtype=float)
                cold_x += [x] * cold.size
                cold_y += cold.tolist()
                w = 1e3 * warm_times(rec)
                if w.size == 0:
                    continue
                q05, med, q95 = np.quantile(w, [0.05, 0.5, 0.95])
                stats.append(
                    {
                        "med": med,
                        "q1": q05,
                        "q3": q95,
                        "whislo": w.min(),
                        "whishi": w.max(),
                        "fliers": [],
                    }
                )
                pos.append(x)
                cols.append(_colour(s))
        if stats:
            boxes = ax.bxp(
                stats,
                positions=pos,
                widths=0.8 * width,
                patch_artist=True,
                showfliers=False,
                medianprops={"color": "k"},
            )
            for patch, c in zip(boxes["boxes"], cols, strict=True):
                patch.set_facecolor(c)
                patch.set_alpha(0.6)
            ax.set_yscale("log")
        else:
            _empty(ax, "no task of this configuration ran")
        if cold_x:
            ax.plot(cold_x, cold_y, "x", color="0.5", ms=5, label="cold first solve", gid="cold")
        _budget(ax, _period(records, code), label=i == 0)
        ax.set_xticks(range(len(methods)))
        ax.set_xticklabels([_label(m) for m in methods])
        ax.set_xlim(-0.6, len(methods) - 0.4)
        for j, m in enumerate(methods):
            if m in nodes:
                ax.annotate(
                    f"N={nodes[m]}",
                    (j, 1.0),
                    xycoords=("data", "axes fraction"),
                    ha="center",
                    va="bottom",
                    fontsize="x-small",
                )
        ax.set_ylabel(SOLVE_TIME_LABEL)
        ax.set_xlabel(f"method (configuration {code}; box colour: solver)")
    from matplotlib.patches import Patch

    handles = [Patch(color=_colour(s), alpha=0.6, label=s) for s in solvers]
    h, lab = axes[0].get_legend_handles_labels()
    axes[0].legend(
        handles + h,
        [s for s in solvers] + lab,
        fontsize="x-small",
        loc="upper left",
        ncol=len(solvers) + 2,
    )
    fig.suptitle(
        "Solve times per method × solver (box: 5–95 %, line: median, whiskers: min/max)",
        fontsize="small",
    )
    return fig


def _q95(rec: Mapping[str, Any]) -> float:
    w = warm_times(rec)
    return float(np.quantile(w, 0.95)) if w.size else math.nan


def plot_q95_over_n(records: Sequence[Mapping[str, Any]]) -> Figure:
    """Fig. 3.4: the 95 % quantile of the warm solve times over N^MS, a line per method,
    one panel per solver, the Δt budget of each configuration."""
    recs = _ok(records)
    solvers = _solvers(records) or ["-"]
    methods = _methods(records)
    configs = _configs(records)
    fig = _new_figure(4.2 * len(solvers), 3.6)
    axes = fig.subplots(1, len(solvers), squeeze=False, sharey=True)[0]
    for ax, s in zip(axes, solvers, strict=True):
        drawn = False
        for m in methods:
            pts = sorted(
                (_n_ms(r["task"]["config"]), 1e3 * _q95(r))
                for r in recs
                if r["task"]["method"] == m and r["task"]["solver"] == s
            )
            pts = [p for p in pts if not math.isnan(p[1])]
            if pts:
                xs, ys = zip(*pts, strict=True)
                ax.plot(
                    xs,
                    ys,
                    marker="o",
                    color=_method_colour(m),
                    label=_label(m),
                    ls="--" if m == LGR_LOC_STAR else "-",
                )
                drawn = True
        dts = [(_n_ms(c), _period(records, c)) for c in configs]
        if dts:
            xs2, ys2 = zip(*dts, strict=True)
            ax.plot(
                xs2,
                1e3 * np.asarray(ys2),
                color=_BUDGET_COLOUR,
                lw=1.6,
                gid="budget",
                label="Δt budget",
            )
        if drawn:
            ax.set_yscale("log")
        else:
            _empty(ax, f"no task ran on {s}")
        ax.set_title(s, fontsize="small")
        ax.set_xlabel(N_MS_LABEL)
        ax.set_xticks(sorted({_n_ms(c) for c in configs}))
    axes[0].set_ylabel(Q95_LABEL)
    axes[-1].legend(fontsize="x-small", loc="center left", bbox_to_anchor=(1.0, 0.5))
    return fig


def plot_cost(records: Sequence[Mapping[str, Any]]) -> Figure:
    """Fig. 3.5: ``(Π^m − Π^MS)/Π^MS`` over the runs per method × solver (box: 25–75 %,
    line: median, whiskers: min/max), one panel per configuration."""
    rel = relative_costs(records)
    configs = _configs(records) or ["-"]
    methods = [m for m in _methods(records) if m != BASELINE]
    solvers = _solvers(records)
    fig = _new_figure(max(6.0, 0.7 * len(methods) * max(1, len(solvers)) / 1.5), 2.4 * len(configs))
    axes = fig.subplots(len(configs), 1, squeeze=False)[:, 0]
    width = 0.8 / max(1, len(solvers))
    for ax, code in zip(axes, configs, strict=True):
        any_box = False
        for j, m in enumerate(methods):
            for k, s in enumerate(solvers):
                key = next((kk for kk in rel if kk[1:] == (code, m, s)), None)
                if key is None:
                    continue
                x = j + (k - (len(solvers) - 1) / 2) * width
                b = ax.boxplot(
                    [100 * rel[key]],
                    positions=[x],
                    widths=0.8 * width,
                    whis=(0, 100),
                    patch_artist=True,
                    showfliers=False,
                    medianprops={"color": "k"},
                )
                b["boxes"][0].set_facecolor(_colour(s))
                b["boxes"][0].set_alpha(0.6)
                any_box = True
        if not any_box:
            _empty(ax, "no cost relative to MS (MS did not run, or nothing else did)")
        ax.axhline(0.0, color="k", lw=0.8, ls="--", gid="reference")
        ax.set_xticks(range(len(methods)))
        ax.set_xticklabels([_label(m) for m in methods])
        ax.set_xlim(-0.6, max(0, len(methods) - 1) + 0.6)
        ax.set_ylabel(COST_LABEL)
        ax.set_xlabel(f"method (configuration {code}; box colour: solver)")
    from matplotlib.patches import Patch

    axes[0].legend(
        handles=[Patch(color=_colour(s), alpha=0.6, label=s) for s in solvers],
        fontsize="x-small",
        loc="upper left",
        ncol=max(1, len(solvers)),
    )
    fig.suptitle("Closed-loop cost against MS (positive: worse than MS)", fontsize="small")
    return fig


def plot_lgr_loc_star(records: Sequence[Mapping[str, Any]]) -> Figure:
    """Fig. 3.13: LGR-LOC* against MS and MS-RK4 on FATROP (LGR-LOC* on the other solvers
    dashed): q95 over N^MS, and the median cost relative to MS over N^MS."""
    recs = _ok(records)
    rel = relative_costs(records)
    configs = _configs(records)
    fig = _new_figure(9.0, 3.6)
    ax_t, ax_c = fig.subplots(1, 2)
    lines = [("ms_euler", "fatrop", "-"), ("ms_rk4", "fatrop", "-"), (LGR_LOC_STAR, "fatrop", "-")]
    lines += [(LGR_LOC_STAR, s, "--") for s in _solvers(records) if s != "fatrop"]
    drawn = False
    for m, s, ls in lines:
        sel = [r for r in recs if r["task"]["method"] == m and r["task"]["solver"] == s]
        pts = sorted((_n_ms(r["task"]["config"]), 1e3 * _q95(r)) for r in sel)
        if not pts:
            continue
        drawn = True
        xs, ys = zip(*pts, strict=True)
        ax_t.plot(xs, ys, marker="o", ls=ls, color=_method_colour(m), label=f"{_label(m)} + {s}")
        cpts = sorted(
            (_n_ms(r["task"]["config"]), 100 * float(np.median(rel[k])))
            for r in sel
            if (k := (r["task"]["scenario"], r["task"]["config"], m, s)) in rel
        )
        if cpts:
            cx, cy = zip(*cpts, strict=True)
            ax_c.plot(
                cx, cy, marker="o", ls=ls, color=_method_colour(m), label=f"{_label(m)} + {s}"
            )
    dts = [(_n_ms(c), 1e3 * _period(records, c)) for c in configs]
    if dts:
        bx, by = zip(*dts, strict=True)
        ax_t.plot(bx, by, color=_BUDGET_COLOUR, lw=1.6, gid="budget", label="Δt budget")
    if drawn:
        ax_t.set_yscale("log")
    else:
        _empty(ax_t, "LGR-LOC*, MS and MS-RK4 did not run")
    ax_c.axhline(0.0, color="k", lw=0.8, ls="--", gid="reference")
    for ax in (ax_t, ax_c):
        ax.set_xlabel(N_MS_LABEL)
        ax.set_xticks(sorted({_n_ms(c) for c in configs}))
    ax_t.set_ylabel(Q95_LABEL)
    ax_c.set_ylabel("median " + COST_LABEL)
    ax_t.legend(fontsize="x-small")
    fig.suptitle("LGR-LOC* (seed table 3.5 grids) against MS and MS-RK4", fontsize="small")
    return fig


def plot_models(
    records: Sequence[Mapping[str, Any]], scenarios: Sequence[str], config: str | None = None
) -> Figure:
    """Fig. 3.10: q95 of one configuration (default 0330, else the middle one both share)
    per method, the scenarios side by side, one panel per solver."""
    recs = _ok(records)
    per = [{r["task"]["config"] for r in recs if r["task"]["scenario"] == s} for s in scenarios]
    common = sorted(set.intersection(*per) if per else set(), key=lambda c: (_n_ms(c), c))
    if config is None:
        config = "0330" if "0330" in common else (common[len(common) // 2] if common else "")
    sel = [r for r in recs if r["task"]["config"] == config]
    solvers = _solvers(sel) or ["-"]
    methods = _methods(sel)
    fig = _new_figure(max(6.0, 4.0 * len(solvers)), 3.6)
    axes = fig.subplots(1, len(solvers), squeeze=False, sharey=True)[0]
    width = 0.8 / max(1, len(scenarios))
    for ax, s in zip(axes, solvers, strict=True):
        for i, scen in enumerate(scenarios):
            xs, ys = [], []
            for j, m in enumerate(methods):
                rec = next(
                    (
                        r
                        for r in sel
                        if r["task"]["scenario"] == scen
                        and r["task"]["method"] == m
                        and r["task"]["solver"] == s
                    ),
                    None,
                )
                if rec is not None and not math.isnan(_q95(rec)):
                    xs.append(j + (i - (len(scenarios) - 1) / 2) * width)
                    ys.append(1e3 * _q95(rec))
            ax.bar(xs, ys, width=0.9 * width, label=scen)
        if sel:
            _budget(ax, _period(sel, config), label=True)
            ax.set_yscale("log")
        else:
            _empty(ax, f"no configuration ran for every scenario ({', '.join(scenarios)})")
        ax.set_xticks(range(len(methods)))
        ax.set_xticklabels([_label(m) for m in methods], rotation=30)
        ax.set_title(s, fontsize="small")
        ax.set_xlabel(f"method (configuration {config})")
    axes[0].set_ylabel(Q95_LABEL)
    axes[-1].legend(fontsize="x-small")
    fig.suptitle("Solve time (q95) by model", fontsize="small")
    return fig


def write_scenario_figures(records: Sequence[Mapping[str, Any]], directory: Path) -> list[Path]:
    """``solve_times.png``, ``q95_over_n.png``, ``cost.png`` and, with LGR-LOC* tasks,
    ``lgr_loc_star.png`` of one scenario's records into ``directory``."""
    directory = Path(directory)
    out = [
        save_if_changed(plot_solve_times(records), directory / "solve_times.png"),
        save_if_changed(plot_q95_over_n(records), directory / "q95_over_n.png"),
        save_if_changed(plot_cost(records), directory / "cost.png"),
    ]
    if any(r["task"]["method"] == LGR_LOC_STAR for r in records):
        out.append(save_if_changed(plot_lgr_loc_star(records), directory / "lgr_loc_star.png"))
    return out


def write_models_figure(
    records: Sequence[Mapping[str, Any]], scenarios: Sequence[str], path: Path
) -> list[Path]:
    """``models.png`` (fig. 3.10) of two or more scenarios."""
    return [save_if_changed(plot_models(records, scenarios), Path(path))]
