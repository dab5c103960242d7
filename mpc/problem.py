"""The frozen description of an optimal-control problem and of its discretisation grid.

An :class:`OcpProblem` says *what* is optimised (dynamics, cost, constraints); a
:class:`Discretization` says *how* it is transcribed (method, nodes, interval borders).
Neither holds per-solve state.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, ClassVar

import casadi as ca
import numpy as np

from ocptune.mpc.errors import InvalidDiscretizationError, InvalidProblemError

__all__ = ["Discretization", "OcpProblem", "PathConstraint"]


def _as_matrix(value: Any, shape: tuple[int, int], name: str) -> np.ndarray:
    arr = np.asarray(value, dtype=float)
    if arr.ndim == 1 and arr.size == shape[0] and shape[0] == shape[1]:
        arr = np.diag(arr)
    if arr.shape != shape:
        raise InvalidProblemError(f"`{name}` must have shape {shape}, but got {arr.shape}.")
    if not np.allclose(arr, arr.T, atol=1e-12):
        raise InvalidProblemError(f"`{name}` must be symmetric.")
    if np.min(np.linalg.eigvalsh(arr)) < -1e-12:
        raise InvalidProblemError(f"`{name}` must be positive semi-definite.")
    arr.setflags(write=False)
    return arr


def _as_vector(value: Any, n: int, name: str, fill: float) -> np.ndarray:
    if value is None:
        arr = np.full(n, fill)
    else:
        arr = np.broadcast_to(np.asarray(value, dtype=float), (n,)).copy()
    if arr.shape != (n,):
        raise InvalidProblemError(f"`{name}` must have shape ({n},), but got {arr.shape}.")
    arr.setflags(write=False)
    return arr


def _function_io(fn: ca.Function) -> tuple[list[str], list[str]]:
    return list(fn.name_in()), list(fn.name_out())


#: the most collocation nodes per interval (or of a global method): the nodes are roots
#: of a Legendre polynomial of that degree, whose dense matrices 10^8 nodes made a
#: MemoryError traceback (issue 26, item 10); pseudospectral methods use tens
MAX_NODES = 1000


@dataclass(frozen=True, kw_only=True)
class PathConstraint:
    """An inequality ``g(x, u, p) <= 0`` imposed on chosen nodes of the horizon.

    Parameters
    ----------
    name : str
        Used in messages and in the constraint layout.
    function : casadi.Function
        Inputs ``(x (nx,), u (nu,), p (n_stage_params,))``, one output ``(ng,)``.
    nodes : "all" or int or tuple of int
        ``"all"``: every node of the horizon that carries a decision state and a control,
        except the initial node (its state is measured, not optimised) and the terminal node
        (the terminal region governs it). A tuple: explicit indices into that list
        (0-based). An int ``k``: ``k`` points spread over the horizon, the same number for
        every method and grid (see below).

    Notes
    -----
    **k points spread over the horizon.** Point ``j = 1..k`` lies at position
    ``p_j = j N_int / k`` of the grid's interval index: in interval ``ceil(p_j) − 1`` at the
    fraction ``p_j − ceil(p_j) + 1`` of its length. On a uniform grid these are the times
    ``j T / k`` (the seed's MS baseline, 10 × 0.1 s with ``k = 5``: 0.2, 0.4, ..., 1.0 s,
    all shooting nodes); on a non-uniform grid they follow its spacing. The rule depends on
    the interval count only, not on the borders, so one built NLP keeps its rows when the
    tuner moves the borders. Each point is evaluated on the method's own prediction inside
    its interval, from that interval's variables only, so FATROP's stage structure is kept:
    the integrator's partial step from the interval start for shooting (at the interval
    end it equals the next node), the interval's Lagrange polynomial for pseudospectral
    methods, the quadratic / cubic of eqs. 2.25 / 2.35 for trapezoidal / Hermite-Simpson.
    The input at a point is the interval's (held) input, or the linear interpolation of
    the control nodes where the method interpolates inputs.

    Why: the seed imposes the camera pyramid on 5 prediction nodes for MS *and* LGR-LOC*
    (4.1.2). Taking "the first k eligible nodes" instead constrained 3 nodes of LGR-LOC*
    2 × 2, 2 of N_l = 1 on 3 intervals and none on one interval, so a candidate could look
    better only because it was less constrained.
    """

    name: str
    function: ca.Function
    nodes: str | int | tuple[int, ...] = "all"

    def __post_init__(self) -> None:
        if self.function.n_in() != 3 or self.function.n_out() != 1:
            raise InvalidProblemError(
                f"Path constraint {self.name!r}: `function` must map (x, u, p) to one output, "
                f"but got {self.function.n_in()} inputs and {self.function.n_out()} outputs."
            )
        if isinstance(self.nodes, str) and self.nodes != "all":
            raise InvalidProblemError(
                f"Path constraint {self.name!r}: `nodes` must be 'all', an int or a tuple of "
                f"ints, but got {self.nodes!r}."
            )
        if isinstance(self.nodes, int) and self.nodes < 1:
            raise InvalidProblemError(
                f"Path constraint {self.name!r}: `nodes >= 1` must hold, but got "
                f"nodes={self.nodes}."
            )

    @property
    def size(self) -> int:
        return int(self.function.size1_out(0))

    @property
    def spread(self) -> int | None:
        """``k`` if the constraint is imposed on ``k`` points spread over the horizon."""
        return None if isinstance(self.nodes, str | tuple) else int(self.nodes)

    def positions(self, n_intervals: int) -> list[tuple[int, float]]:
        """``(interval, fraction of its length)`` of the ``k`` spread points, in time order."""
        k = self.spread
        if k is None:
            raise InvalidProblemError(
                f"Path constraint {self.name!r} is imposed on nodes {self.nodes!r}, not on "
                "spread points."
            )
        out = []
        for j in range(1, k + 1):
            # exact rational arithmetic: position j N / k, interval ceil(.) - 1
            interval = -(-j * n_intervals // k) - 1
            fraction = (j * n_intervals - interval * k) / k
            out.append((interval, float(fraction)))
        return out

    def select(self, n_available: int) -> list[int]:
        """Indices (into the eligible nodes) at which a node-wise constraint is imposed."""
        if self.nodes == "all":
            return list(range(n_available))
        if isinstance(self.nodes, int):
            raise InvalidProblemError(
                f"Path constraint {self.name!r} is imposed on {self.nodes} spread points, "
                "not on nodes; use `positions`."
            )
        idx = sorted(set(int(i) for i in self.nodes))
        bad = [i for i in idx if not 0 <= i < n_available]
        if bad:
            raise InvalidProblemError(
                f"Path constraint {self.name!r}: node indices {bad} are outside the "
                f"{n_available} eligible nodes of this grid."
            )
        return idx


@dataclass(frozen=True, kw_only=True)
class OcpProblem:
    """A tracking optimal-control problem (seed eqs. 2.9-2.13, 2.56-2.58).

    ``min ∫ eᵀQe + uᵀRu dt + e(T)ᵀ P e(T)``, ``e = error(x, x_ref)``, subject to
    ``ẋ = f(x, u)``, ``x(0) = x0``, input (and optional state) bounds, path constraints and
    the ellipsoidal terminal region ``e(T)ᵀ P e(T) <= alpha``.

    Parameters
    ----------
    dynamics : casadi.Function
        Continuous dynamics, inputs ``x (nx,)``, ``u (nu,)``, output ``xdot (nx,)`` [SI].
    Q : array_like, shape (ne, ne) or (ne,)
        Stage weight on the tracking error (a vector means a diagonal).
    R : array_like, shape (nu, nu) or (nu,)
        Stage weight on the input.
    P : array_like, shape (ne, ne) or (ne,)
        Terminal weight, also the metric of the terminal region.
    terminal_alpha : float or None
        Level of the terminal region; ``None`` imposes none.
    terminal_penalty : float or None
        ``None``: the terminal region is a hard constraint. A positive number softens it by a
        slack ``s >= 0``, ``eᵀPe <= alpha + s``, with the exact penalty ``terminal_penalty * s``
        in the cost (exact once larger than the constraint's multiplier).
    u_min, u_max : array_like, shape (nu,)
        Input bounds [SI]; ``None`` is unbounded.
    x_min, x_max : array_like, shape (nx,) or None
        Optional state bounds, imposed on every optimised state node.
    path_constraints : tuple of PathConstraint
        Inequalities ``g(x, u, p) <= 0``.
    n_stage_params : int
        Size of the per-node parameter ``p`` given to path constraints (e.g. a target's
        position), supplied at solve time like the reference.
    error : casadi.Function or None
        Tracking error ``e(x, x_ref) -> (ne,)``; ``None`` means ``x - x_ref``.
    """

    dynamics: ca.Function
    Q: Any
    R: Any
    P: Any
    terminal_alpha: float | None = None
    terminal_penalty: float | None = None
    u_min: Any = None
    u_max: Any = None
    x_min: Any = None
    x_max: Any = None
    path_constraints: tuple[PathConstraint, ...] = ()
    n_stage_params: int = 0
    error: ca.Function | None = None

    def __post_init__(self) -> None:
        fn = self.dynamics
        if not isinstance(fn, ca.Function):
            raise InvalidProblemError(
                f"`dynamics` must be a casadi.Function, but got {type(fn).__name__}."
            )
        if fn.n_in() != 2 or fn.n_out() != 1:
            raise InvalidProblemError(
                "`dynamics` must have two inputs (x, u) and one output (xdot), but got "
                f"inputs {fn.name_in()} and outputs {fn.name_out()}."
            )
        nx, nu = fn.size1_in(0), fn.size1_in(1)
        if fn.size1_out(0) != nx or fn.size2_out(0) != 1:
            raise InvalidProblemError(
                f"`dynamics` output must have shape ({nx}, 1), but got {fn.size_out(0)}."
            )
        if self.error is not None:
            if self.error.n_in() != 2 or self.error.size1_in(0) != nx:
                raise InvalidProblemError(
                    f"`error` must map (x ({nx},), x_ref ({nx},)) to e, but got inputs "
                    f"{[self.error.size_in(i) for i in range(self.error.n_in())]}."
                )
            ne = int(self.error.size1_out(0))
        else:
            ne = nx
        object.__setattr__(self, "Q", _as_matrix(self.Q, (ne, ne), "Q"))
        object.__setattr__(self, "R", _as_matrix(self.R, (nu, nu), "R"))
        object.__setattr__(self, "P", _as_matrix(self.P, (ne, ne), "P"))
        object.__setattr__(self, "u_min", _as_vector(self.u_min, nu, "u_min", -np.inf))
        object.__setattr__(self, "u_max", _as_vector(self.u_max, nu, "u_max", np.inf))
        object.__setattr__(self, "x_min", _as_vector(self.x_min, nx, "x_min", -np.inf))
        object.__setattr__(self, "x_max", _as_vector(self.x_max, nx, "x_max", np.inf))
        if np.any(self.u_min > self.u_max):
            raise InvalidProblemError(
                f"`u_min <= u_max` must hold, but got u_min={self.u_min}, u_max={self.u_max}."
            )
        if np.any(self.x_min > self.x_max):
            raise InvalidProblemError("`x_min <= x_max` must hold elementwise.")
        if self.terminal_alpha is not None and not self.terminal_alpha > 0:
            raise InvalidProblemError(
                f"`terminal_alpha > 0` must hold, but got terminal_alpha={self.terminal_alpha}."
            )
        if self.terminal_penalty is not None:
            if self.terminal_alpha is None:
                raise InvalidProblemError(
                    "`terminal_penalty` softens the terminal region, so it needs "
                    "`terminal_alpha`; got terminal_alpha=None."
                )
            if not self.terminal_penalty > 0:
                raise InvalidProblemError(
                    "`terminal_penalty > 0` must hold, but got "
                    f"terminal_penalty={self.terminal_penalty}."
                )
        if self.n_stage_params < 0:
            raise InvalidProblemError(
                f"`n_stage_params >= 0` must hold, but got n_stage_params={self.n_stage_params}."
            )
        object.__setattr__(self, "path_constraints", tuple(self.path_constraints))
        for pc in self.path_constraints:
            sizes = [pc.function.size1_in(i) for i in range(3)]
            if sizes != [nx, nu, self.n_stage_params]:
                raise InvalidProblemError(
                    f"Path constraint {pc.name!r}: inputs must have sizes "
                    f"(nx={nx}, nu={nu}, n_stage_params={self.n_stage_params}), but got "
                    f"{tuple(sizes)}."
                )

    @property
    def nx(self) -> int:
        return int(self.dynamics.size1_in(0))

    @property
    def nu(self) -> int:
        return int(self.dynamics.size1_in(1))

    @property
    def ne(self) -> int:
        return int(self.Q.shape[0])

    def tracking_error(self, x: Any, x_ref: Any) -> Any:
        return x - x_ref if self.error is None else self.error(x, x_ref)


@dataclass(frozen=True, kw_only=True)
class Discretization:
    """How the horizon is cut: method, nodes per interval and interval borders.

    Parameters
    ----------
    method : str
        A key of :data:`mpc.TRANSCRIPTIONS`.
    borders : sequence of float
        Interval borders ``0 = t_0 < t_1 < ... < t_Nint = T`` [s] (``t_adp`` of the seed).
        Shooting and Newton-Cotes methods use each interval as one step; local collocation
        methods place ``n_nodes`` nodes in each; global methods take one interval ``(0, T)``.
    n_nodes : int or None
        Collocation nodes per interval ``N_l`` (global methods: ``N``); ``None`` takes the
        method's default. Methods without nodes refuse any value other than ``None``.
    control_period : float
        Sampling period ``Δt`` of the MPC loop [s]. Control nodes inside ``(0, Δt)`` are tied
        to the first input (seed eq. 3.9) or, where that would break the stage structure, the
        grid is refused.
    stage_form : str
        One of :attr:`STAGE_FORMS`. ``"expanded"`` (default): every collocation state is a
        decision variable and the collocation equations are constraints. ``"condensed"``
        (``lgr_loc_star`` only, see ``MethodInfo.stage_forms``): inside each interval the
        collocation equations are solved for the interior and end states by a Newton
        iteration, so the NLP keeps only the stage states and inputs (the same optimum).

    A horizon beyond :attr:`MAX_HORIZON` (10⁶ s, 11.6 days) is refused: no MPC looks that far,
    and in double precision the NLP's numbers overflow. Measured with CasADi 3.8.2 (FATROP
    1.1.8, ``ocptune solve``, pendulum3 and spacecraft, ``ms_euler``): borders ``0,1e200``
    never return, ``0,1e20`` and ``0,1e6`` do.
    """

    #: the longest horizon accepted [s]
    MAX_HORIZON: ClassVar[float] = 1e6
    #: how a collocation interval enters the NLP (see ``stage_form``)
    STAGE_FORMS: ClassVar[tuple[str, ...]] = ("expanded", "condensed")

    method: str
    borders: Sequence[float]
    control_period: float
    n_nodes: int | None = None
    stage_form: str = "expanded"

    def __post_init__(self) -> None:
        if self.stage_form not in self.STAGE_FORMS:
            raise InvalidDiscretizationError(
                f"`stage_form` must be one of {', '.join(map(repr, self.STAGE_FORMS))}, but got "
                f"{self.stage_form!r}."
            )
        b = np.asarray(self.borders, dtype=float).ravel()
        if b.size < 2:
            raise InvalidDiscretizationError(
                f"`borders` needs at least two values (0 and T), but got {b.tolist()}."
            )
        if abs(b[0]) > 1e-12:
            raise InvalidDiscretizationError(
                f"`borders` must start at 0, but got borders[0]={b[0]}. Give times relative to "
                "the start of the horizon."
            )
        if not np.all(np.diff(b) > 0):
            raise InvalidDiscretizationError(
                f"`borders` must be strictly increasing, but got {b.tolist()}. Sort them and drop "
                "duplicates."
            )
        if not np.all(np.isfinite(b)):
            raise InvalidDiscretizationError(f"`borders` must be finite, but got {b.tolist()}.")
        if b[-1] > self.MAX_HORIZON:
            raise InvalidDiscretizationError(
                f"`borders[-1] <= {self.MAX_HORIZON:g}` must hold (the horizon [s]), but got "
                f"borders[-1]={b[-1]:g}."
            )
        object.__setattr__(self, "borders", tuple(float(v) for v in b))
        if not self.control_period > 0:
            raise InvalidDiscretizationError(
                f"`control_period > 0` must hold, but got control_period={self.control_period}."
            )
        if self.n_nodes is not None and (
            not isinstance(self.n_nodes, int | np.integer) or not 1 <= self.n_nodes <= MAX_NODES
        ):
            raise InvalidDiscretizationError(
                f"`1 <= n_nodes <= {MAX_NODES}` must hold (N_l = 1 is explicit Euler), but got "
                f"n_nodes={self.n_nodes}."
            )

    @classmethod
    def uniform(
        cls,
        method: str,
        *,
        horizon: float,
        n_intervals: int,
        control_period: float,
        n_nodes: int | None = None,
        stage_form: str = "expanded",
    ) -> Discretization:
        """``n_intervals`` equal intervals over ``[0, horizon]``."""
        if not isinstance(n_intervals, int | np.integer) or n_intervals < 1:
            raise InvalidDiscretizationError(
                f"`n_intervals >= 1` must hold, but got {n_intervals=}."
            )
        if not horizon > 0:
            raise InvalidDiscretizationError(f"`horizon > 0` must hold, but got {horizon=}.")
        borders = tuple(float(v) for v in np.linspace(0.0, horizon, n_intervals + 1))
        return cls(
            method=method,
            borders=borders,
            control_period=control_period,
            n_nodes=n_nodes,
            stage_form=stage_form,
        )

    @property
    def n_intervals(self) -> int:
        return len(self.borders) - 1

    @property
    def horizon(self) -> float:
        return float(self.borders[-1])

    @property
    def lengths(self) -> np.ndarray:
        return np.diff(np.asarray(self.borders))
