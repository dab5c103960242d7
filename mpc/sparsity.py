"""Sparsity of the constraint Jacobian ∂g/∂x of a transcribed NLP (seed figs. 2.3, 3.12).

The pattern is CasADi's structural one: an entry is non-zero when ``g[i]`` depends on
``x[j]`` in the expression graph, whatever the numbers. For structured NLPs (FATROP stage
form) the rows are ordered stage by stage, each stage's ``nx[k+1]`` dynamics rows first,
then its ``ng[k]`` other rows, and the variables stage by stage, ``nx[k]`` states then
``nu[k]`` controls; :func:`stage_layout` recovers that map from :attr:`Nlp.structure`.

matplotlib is imported inside :func:`plot_jacobian_pattern` only, so ``import mpc`` stays
light; the figure is drawn on an Agg canvas without touching pyplot's global backend.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import casadi as ca
import numpy as np
import scipy.sparse as sps

from ocptune.mpc.errors import StructureMismatchError
from ocptune.mpc.nlp import Nlp

if TYPE_CHECKING:  # pragma: no cover
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure

__all__ = [
    "StageLayout",
    "jacobian_pattern",
    "plot_jacobian_pattern",
    "sparsity_summary",
    "stage_layout",
]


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


def sparsity_summary(nlp: Nlp) -> dict[str, Any]:
    """JSON-ready sizes of the Jacobian pattern.

    Keys ``method``, ``n_x``, ``n_g``, ``nnz``, ``density`` (nnz / (n_g n_x), 0 for an
    empty matrix) and ``structure`` (the declared stage structure as a dict, or ``None``).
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
    }


def plot_jacobian_pattern(
    nlp: Nlp,
    path: str | Path | None = None,
    ax: Axes | None = None,
    title: str | None = None,
) -> Figure:
    """Spy plot of ``∂g/∂x`` in the style of seed figs. 2.3 and 3.12.

    Black dots are structural non-zeros. With a declared stage structure the rows are
    shaded: dynamics/continuity rows red, the other constraint rows (initial state,
    collocation defects, path and terminal constraints) green, and thin lines separate
    the stages.

    Parameters
    ----------
    nlp : Nlp
        Any transcribed NLP.
    path : str or Path, optional
        Write a PNG there (150 dpi).
    ax : matplotlib Axes, optional
        Draw into this axes; default a new figure sized to the matrix.
    title : str, optional
        Default ``"<method>: ∂g/∂x, n_g × n_x, nnz"``.

    Returns
    -------
    matplotlib.figure.Figure
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
    from matplotlib.patches import Patch

    J = jacobian_pattern(nlp).tocoo()
    n_g, n_x = J.shape
    if ax is None:
        scale = 6.0 / max(n_g, n_x, 1)
        fig = Figure(figsize=(max(3.0, n_x * scale + 1.0), max(3.0, n_g * scale + 1.0)))
        FigureCanvasAgg(fig)
        ax = fig.add_subplot()
    else:
        parent = ax.figure
        fig = parent if isinstance(parent, Figure) else parent.figure  # root of a SubFigure
    layout = stage_layout(nlp)
    handles = []
    if layout is not None:
        for dyn, colour, label in (
            (True, "tab:red", "dynamics / continuity rows"),
            (False, "tab:green", "other constraint rows"),
        ):
            for start, stop in _runs(layout.row_dynamics == dyn):
                ax.axhspan(start - 0.5, stop - 0.5, color=colour, alpha=0.25, lw=0)
            handles.append(Patch(color=colour, alpha=0.25, label=label))
        for edges, line in ((layout.row_stage, ax.axhline), (layout.col_stage, ax.axvline)):
            for b in np.flatnonzero(np.diff(edges)):
                line(b + 0.5, color="0.6", lw=0.5)
    # marker area shrinks with the matrix so that neighbours stay apart
    size = float(np.clip(2000.0 / max(n_g, n_x, 1) ** 1.2, 0.5, 40.0))
    ax.scatter(J.col, J.row, s=size, c="k", marker="o", linewidths=0)
    ax.set_xlim(-0.5, n_x - 0.5)
    ax.set_ylim(n_g - 0.5, -0.5)
    ax.set_aspect("equal")
    ax.set_xlabel("decision variable")
    ax.set_ylabel("constraint row")
    ax.set_title(title or f"{nlp.method}: ∂g/∂x, {n_g} × {n_x}, nnz = {J.nnz}")
    if handles:
        ax.legend(
            handles=handles,
            loc="upper left",
            bbox_to_anchor=(1.02, 1.0),
            fontsize="small",
            frameon=False,
        )
    if path is not None:
        fig.savefig(Path(path), dpi=150, bbox_inches="tight")
    return fig


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """Half-open index ranges ``[start, stop)`` where ``mask`` is True."""
    padded = np.concatenate([[False], mask, [False]]).astype(np.int8)
    edges = np.flatnonzero(np.diff(padded))
    return [(int(a), int(b)) for a, b in zip(edges[::2], edges[1::2], strict=True)]
