"""Sparsity of the constraint Jacobian ∂g/∂x of a transcribed NLP (seed figs. 2.3, 3.12).

The pattern is CasADi's structural one: an entry is non-zero when ``g[i]`` depends on
``x[j]`` in the expression graph, whatever the numbers. Every row has a kind
(:attr:`Nlp.row_kind`: initial, dynamics, collocation, path, terminal) and every column one
of :data:`COLUMN_KINDS` (:func:`column_kinds`: a state, an input or the terminal slack).
For structured NLPs (FATROP stage form) the rows are ordered stage by stage, each stage's
``nx[k+1]`` dynamics rows first, then its ``ng[k]`` other rows, and the variables stage by
stage, ``nx[k]`` states then ``nu[k]`` controls; :func:`stage_layout` recovers that map
from :attr:`Nlp.structure`.

matplotlib is imported inside :func:`plot_jacobian_pattern` only, so ``import mpc`` stays
light; the figure is drawn on an Agg canvas without touching pyplot's global backend.
"""

from __future__ import annotations

import textwrap
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import casadi as ca
import numpy as np
import scipy.sparse as sps

from ocptune.mpc.errors import StructureMismatchError
from ocptune.mpc.nlp import ROW_KINDS, Nlp
from ocptune.mpc.transcription import get_method

if TYPE_CHECKING:  # pragma: no cover
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure

__all__ = [
    "COLUMN_KINDS",
    "StageLayout",
    "column_kinds",
    "jacobian_pattern",
    "pattern_title",
    "plot_jacobian_pattern",
    "sparsity_summary",
    "stage_layout",
]


#: what a decision variable is: part of a state at a point of the transcription, part of
#: an input at a control node, or the slack of a softened terminal region
COLUMN_KINDS = ("state", "input", "slack")

# one colour per kind, the same in every figure
_ROW_COLOURS = {
    "initial": "0.45",
    "dynamics": "tab:red",
    "collocation": "tab:blue",
    "path": "tab:green",
    "terminal": "tab:purple",
}
_COLUMN_COLOURS = {"state": "tab:cyan", "input": "tab:orange", "slack": "tab:olive"}


def jacobian_pattern(nlp: Nlp) -> sps.csr_matrix:
    """Structural non-zeros of ``∂g/∂x``.

    Returns
    -------
    scipy.sparse.csr_matrix, dtype bool, shape (n_g, n_x)
        ``True`` where constraint row ``i`` depends on decision variable ``j``.
    """
    sp = ca.jacobian(nlp.g, nlp.x).sparsity()
    rows, cols = sp.get_triplet()
    data = np.ones(len(rows), dtype=bool)
    return sps.csr_matrix((data, (rows, cols)), shape=(nlp.n_g, nlp.n_x), dtype=bool)


@dataclass(frozen=True)
class StageLayout:
    """Stage membership of every row and column of a structured NLP.

    Attributes
    ----------
    row_stage : ndarray of int, shape (n_g,)
        Stage ``k`` (0..N) of each constraint row.
    row_dynamics : ndarray of bool, shape (n_g,)
        Whether the row is one of stage ``k``'s dynamics rows ``x_{k+1} = Θ(x_k, u_k)``
        (for LGR-LOC* the continuity constraints, seed eq. 3.17).
    col_stage : ndarray of int, shape (n_x,)
        Stage of each decision variable.
    col_state : ndarray of bool, shape (n_x,)
        Whether the variable is a stage state ``x_k`` (else part of ``u_k``/``w_k``).
    """

    row_stage: np.ndarray
    row_dynamics: np.ndarray
    col_stage: np.ndarray
    col_state: np.ndarray


def stage_layout(nlp: Nlp) -> StageLayout | None:
    """Row and column stage map from :attr:`Nlp.structure`; ``None`` without a structure.

    Raises
    ------
    StructureMismatchError
        If the declared structure does not add up to the NLP's ``n_g`` rows and ``n_x``
        variables (a transcription bug, not a user error).
    """
    s = nlp.structure
    if s is None:
        return None
    row_stage, row_dyn, col_stage, col_state = [], [], [], []
    for k in range(s.N + 1):
        n_dyn = s.nx[k + 1] if k < s.N else 0
        row_stage += [k] * (n_dyn + s.ng[k])
        row_dyn += [True] * n_dyn + [False] * s.ng[k]
        col_stage += [k] * (s.nx[k] + s.nu[k])
        col_state += [True] * s.nx[k] + [False] * s.nu[k]
    if len(row_stage) != nlp.n_g or len(col_stage) != nlp.n_x:
        raise StructureMismatchError(
            f"{nlp.method} declares {s.as_dict()}, which gives {len(row_stage)} rows and "
            f"{len(col_stage)} variables, but the NLP has n_g={nlp.n_g} and n_x={nlp.n_x}."
        )
    return StageLayout(
        row_stage=np.asarray(row_stage, dtype=int),
        row_dynamics=np.asarray(row_dyn, dtype=bool),
        col_stage=np.asarray(col_stage, dtype=int),
        col_state=np.asarray(col_state, dtype=bool),
    )


def column_kinds(nlp: Nlp) -> np.ndarray:
    """The :data:`COLUMN_KINDS` entry of every decision variable, shape (n_x,).

    States are the variables behind the transcription's state points
    (:attr:`Nlp.point_var`, ``nx`` each), inputs those behind its control nodes
    (:attr:`Nlp.control_var`, ``nu`` each), the slack :attr:`Nlp.slack_var`.

    Raises
    ------
    StructureMismatchError
        If a variable is none of these, or more than one (a transcription bug).
    """
    nx, nu = nlp.problem.nx, nlp.problem.nu
    kinds = np.full(nlp.n_x, "", dtype=object)
    blocks = [(int(v), nx, "state") for v in set(nlp.point_var.tolist()) if v >= 0]
    blocks += [(int(v), nu, "input") for v in set(nlp.control_var.tolist())]
    if nlp.slack_var is not None:
        blocks.append((nlp.slack_var, 1, "slack"))
    for start, size, kind in blocks:
        if np.any(kinds[start : start + size] != ""):
            raise StructureMismatchError(
                f"{nlp.method}: variables {start}..{start + size - 1} are claimed twice."
            )
        kinds[start : start + size] = kind
    missing = np.flatnonzero(kinds == "")
    if missing.size:
        raise StructureMismatchError(
            f"{nlp.method}: variables {missing.tolist()} are neither state, input nor slack."
        )
    return kinds


def sparsity_summary(nlp: Nlp) -> dict[str, Any]:
    """JSON-ready sizes of the Jacobian pattern.

    Keys ``method``, ``n_x``, ``n_g``, ``nnz``, ``density`` (nnz / (n_g n_x), 0 for an
    empty matrix), ``structure`` (the declared stage structure as a dict, or ``None``),
    ``rows`` (number of rows per kind present, in :data:`~mpc.nlp.ROW_KINDS` order) and
    ``columns`` (likewise per :data:`COLUMN_KINDS`).
    """
    J = jacobian_pattern(nlp)
    size = nlp.n_g * nlp.n_x
    return {
        "method": nlp.method,
        "n_x": nlp.n_x,
        "n_g": nlp.n_g,
        "nnz": int(J.nnz),
        "density": float(J.nnz / size) if size else 0.0,
        "structure": None if nlp.structure is None else nlp.structure.as_dict(),
        "rows": _counts(nlp.row_kind, ROW_KINDS),
        "columns": _counts(column_kinds(nlp), COLUMN_KINDS),
    }


def _counts(values: Any, order: tuple[str, ...]) -> dict[str, int]:
    values = list(values)
    return {k: values.count(k) for k in order if k in values}


def pattern_title(nlp: Nlp, label: str | None = None, *, width: int = 80) -> str:
    """What the figure shows, for its title: method, N_l, N_int, borders and nnz.

    ``"pendulum1, lgr_loc_star: N_l = 2, N_int = 3, nnz = 61 in 23 constraints × 26
    variables"`` and, on the next line(s), ``"borders 0, 0.033, 0.066, 0.099 s"``.
    ``N_l`` is the method's default when the grid leaves it open, ``–`` for methods
    without collocation nodes (shooting, trapezoidal, Hermite-Simpson); global methods
    have one interval and ``N_l`` nodes in total.
    """
    disc = nlp.discretization
    info = get_method(nlp.method)
    n_l = disc.n_nodes if disc.n_nodes is not None else info.default_nodes
    nodes = "N_l = –" if n_l is None else f"N_l = {n_l}" + (" in total" if info.is_global else "")
    nnz = int(jacobian_pattern(nlp).nnz)
    first = (
        f"{nlp.method}: {nodes}, N_int = {disc.n_intervals}, nnz = {nnz} in "
        f"{nlp.n_g} constraints × {nlp.n_x} variables"
    )
    if label:
        first = f"{label}, {first}"
    borders = "borders " + ", ".join(f"{b:.4g}" for b in disc.borders) + " s"
    return "\n".join([first, *textwrap.wrap(borders, width)])


def plot_jacobian_pattern(
    nlp: Nlp,
    path: str | Path | None = None,
    ax: Axes | None = None,
    title: str | None = None,
    *,
    label: str | None = None,
) -> Figure:
    """Spy plot of ``∂g/∂x`` in the style of seed figs. 2.3 and 3.12, its blocks named.

    Black dots are structural non-zeros. A strip left of the matrix colours every row by
    its kind (initial state, dynamics, collocation, path, terminal; the legend counts the
    rows of each), a strip above it every column (state, input, slack), and the columns
    are shaded in the matrix in the same colours. With a declared stage structure thin
    grey lines separate FATROP's stages.

    Parameters
    ----------
    nlp : Nlp
        Any transcribed NLP.
    path : str or Path, optional
        Write a PNG there (150 dpi).
    ax : matplotlib Axes, optional
        Draw into this axes; default a new figure sized to the matrix.
    title : str, optional
        Replaces the default title, :func:`pattern_title` (method, N_l, N_int, borders and
        nnz).
    label : str, optional
        What the NLP is of (e.g. the model's name), put before the method in the default
        title.

    Returns
    -------
    matplotlib.figure.Figure
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
    from matplotlib.patches import Patch
    from matplotlib.ticker import MaxNLocator

    J = jacobian_pattern(nlp).tocoo()
    n_g, n_x = J.shape
    if ax is None:
        scale = 6.0 / max(n_g, n_x, 1)
        fig = Figure(
            figsize=(max(4.5, n_x * scale + 3.2), max(3.5, n_g * scale + 1.6)),
            layout="constrained",
        )
        FigureCanvasAgg(fig)
        ax = fig.add_subplot()
    else:
        parent = ax.figure
        fig = parent if isinstance(parent, Figure) else parent.figure  # root of a SubFigure
    rows = np.asarray(nlp.row_kind, dtype=object)
    cols = column_kinds(nlp)
    # columns shaded in the matrix; a strip per axis names the kinds
    for kind, colour in _COLUMN_COLOURS.items():
        for start, stop in _runs(cols == kind):
            ax.axvspan(start - 0.5, stop - 0.5, color=colour, alpha=0.12, lw=0)
    # not shared with `ax`: clearing a strip's ticks would clear the matrix's
    row_strip = ax.inset_axes((-0.04, 0.0, 0.025, 1.0))
    col_strip = ax.inset_axes((0.0, 1.015, 1.0, 0.025))
    for kind, colour in _ROW_COLOURS.items():
        for start, stop in _runs(rows == kind):
            row_strip.axhspan(start - 0.5, stop - 0.5, color=colour, lw=0)
    for kind, colour in _COLUMN_COLOURS.items():
        for start, stop in _runs(cols == kind):
            col_strip.axvspan(start - 0.5, stop - 0.5, color=colour, lw=0)
    row_strip.set_xticks([])
    col_strip.set_xticks([])
    col_strip.set_yticks([])
    for strip in (row_strip, col_strip):
        for spine in strip.spines.values():
            spine.set_visible(False)
    layout = stage_layout(nlp)
    if layout is not None:
        for edges, line in ((layout.row_stage, ax.axhline), (layout.col_stage, ax.axvline)):
            for b in np.flatnonzero(np.diff(edges)):
                line(b + 0.5, color="0.55", lw=0.6)
    # marker area shrinks with the matrix so that neighbours stay apart
    size = float(np.clip(2000.0 / max(n_g, n_x, 1) ** 1.2, 0.5, 40.0))
    ax.scatter(J.col, J.row, s=size, c="k", marker="o", linewidths=0, zorder=3)
    for a in (ax, col_strip):
        a.set_xlim(-0.5, n_x - 0.5)
    for a in (ax, row_strip):
        a.set_ylim(n_g - 0.5, -0.5)
    ax.set_aspect("equal")
    # the row numbers go beside the row strip, left of it
    row_strip.yaxis.set_major_locator(MaxNLocator(integer=True))
    ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    ax.tick_params(axis="y", left=False, labelleft=False)
    ax.set_xlabel("decision variable (column of ∂g/∂x)")
    row_strip.set_ylabel("constraint row")
    ax.set_title(title or pattern_title(nlp, label), fontsize="medium", pad=14)
    row_counts = _counts(rows, ROW_KINDS)
    col_counts = _counts(cols, COLUMN_KINDS)
    handles = [
        Patch(color=_ROW_COLOURS[k], label=f"{k}: {n} row{'s' * (n != 1)}")
        for k, n in row_counts.items()
    ]
    handles += [
        Patch(color=_COLUMN_COLOURS[k], alpha=0.6, label=f"{k}: {n} column{'s' * (n != 1)}")
        for k, n in col_counts.items()
    ]
    if layout is not None:
        handles.append(
            Patch(facecolor="none", edgecolor="0.55", label=f"{layout.row_stage.max() + 1} stages")
        )
    ax.legend(
        handles=handles,
        loc="upper left",
        bbox_to_anchor=(1.02, 1.0),
        fontsize="small",
        frameon=False,
        title="rows (left strip), columns (top)",
        title_fontsize="small",
    )
    if path is not None:
        fig.savefig(Path(path), dpi=150, bbox_inches="tight")
    return fig


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """Half-open index ranges ``[start, stop)`` where ``mask`` is True."""
    padded = np.concatenate([[False], mask, [False]]).astype(np.int8)
    edges = np.flatnonzero(np.diff(padded))
    return [(int(a), int(b)) for a, b in zip(edges[::2], edges[1::2], strict=True)]
