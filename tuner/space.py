"""The search space over LGR-LOC* (seed 5.2): N_l, N_int and the interval lengths.

Parameter names: ``n_nodes`` (N_l), ``n_intervals`` (N_int), and conditional on N_int one
length per interval, ``len_k{N_int}_{i}``, so that the grouped multivariate TPE models each
interval count's lengths jointly. Optionally ``solver``.

Constraints hold by construction, not by rejection (a rejected sample would spend the
budget on nothing): for N_int intervals every length lies in
``[max(len_min, T_min / N_int), min(len_max, T_max / N_int)]``, so the horizon
``T = Σ len`` lies in ``[T_min, T_max]``, and the first length is at least the control
period (seed 3.4: ``t_adp,2 >= Δt``). The price is that for N_int > 1 a single interval
cannot take more than ``T_max / N_int``; with the defaults (T_max = 8 s) that still admits
the seed's best grids (e.g. 0.6 / 1.5 / 2.5 s).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from mpc import SOLVERS
from tuner.errors import InvalidStudySpecError

__all__ = ["Candidate", "SearchSpace"]


@dataclass(frozen=True, kw_only=True)
class Candidate:
    """One point of the search space: an LGR-LOC* configuration (and maybe a solver)."""

    n_nodes: int
    lengths: tuple[float, ...]
    solver: str | None = None

    @property
    def n_intervals(self) -> int:
        return len(self.lengths)

    @property
    def borders(self) -> tuple[float, ...]:
        return tuple(float(v) for v in np.concatenate(([0.0], np.cumsum(self.lengths))))

    @property
    def horizon(self) -> float:
        return float(sum(self.lengths))


@dataclass(frozen=True, kw_only=True)
class SearchSpace:
    """Configurable per study; defaults follow the seed (N_l ∈ {1, 2}, N_int ∈ 1..5).

    Parameters
    ----------
    nodes : tuple of int
        Allowed N_l (each in 1..4).
    intervals : tuple of int
        ``(min, max)`` N_int, ``1 <= min <= max``.
    length_bounds : tuple of float
        ``(len_min, len_max)`` per interval [s].
    horizon_bounds : tuple of float
        ``(T_min, T_max)`` [s].
    solvers : tuple of str or None
        If given, the solver is one more categorical parameter (off by default, as in the
        seed).
    """

    nodes: tuple[int, ...] = (1, 2)
    intervals: tuple[int, int] = (1, 5)
    length_bounds: tuple[float, float] = (0.1, 3.0)
    horizon_bounds: tuple[float, float] = (0.5, 8.0)
    solvers: tuple[str, ...] | None = None

    def __post_init__(self) -> None:
        nodes = tuple(int(n) for n in self.nodes)
        if not nodes or any(not 1 <= n <= 4 for n in nodes) or len(set(nodes)) != len(nodes):
            raise InvalidStudySpecError(
                f"`nodes` must be distinct values in 1..4, but got {self.nodes!r}."
            )
        object.__setattr__(self, "nodes", nodes)
        lo, hi = (int(v) for v in self.intervals)
        if not 1 <= lo <= hi:
            raise InvalidStudySpecError(
                f"`intervals` must be (min, max) with 1 <= min <= max, but got {self.intervals!r}."
            )
        object.__setattr__(self, "intervals", (lo, hi))
        lmin, lmax = (float(v) for v in self.length_bounds)
        tmin, tmax = (float(v) for v in self.horizon_bounds)
        if not 0 < lmin < lmax:
            raise InvalidStudySpecError(
                f"`length_bounds` must be (min, max) with 0 < min < max, but got "
                f"{self.length_bounds!r}."
            )
        if not 0 < tmin < tmax:
            raise InvalidStudySpecError(
                f"`horizon_bounds` must be (min, max) with 0 < min < max, but got "
                f"{self.horizon_bounds!r}."
            )
        object.__setattr__(self, "length_bounds", (lmin, lmax))
        object.__setattr__(self, "horizon_bounds", (tmin, tmax))
        for k in range(lo, hi + 1):
            a, b = self._bounds(k, 0, 0.0)
            if a > b:
                raise InvalidStudySpecError(
                    f"With {k} intervals no lengths satisfy length_bounds {self.length_bounds} "
                    f"and horizon_bounds {self.horizon_bounds}; widen them or restrict "
                    "`intervals`."
                )
        if self.solvers is not None:
            solvers = tuple(self.solvers)
            bad = [s for s in solvers if s not in SOLVERS]
            if not solvers or bad:
                raise InvalidStudySpecError(
                    f"`solvers` must be a non-empty subset of {sorted(SOLVERS)}, but got "
                    f"{self.solvers!r}."
                )
            object.__setattr__(self, "solvers", solvers)

    def _bounds(self, n_int: int, i: int, control_period: float) -> tuple[float, float]:
        lmin, lmax = self.length_bounds
        tmin, tmax = self.horizon_bounds
        lo = max(lmin, tmin / n_int)
        hi = min(lmax, tmax / n_int)
        if i == 0:
            lo = max(lo, control_period)
        return lo, hi

    def check(self, control_period: float) -> None:
        """Refuse a space whose first interval cannot be as long as the control period."""
        for k in range(self.intervals[0], self.intervals[1] + 1):
            lo, hi = self._bounds(k, 0, control_period)
            if lo > hi:
                raise InvalidStudySpecError(
                    f"With {k} intervals the first length must be >= the control period "
                    f"{control_period} s but at most {hi} s; widen the bounds."
                )

    def suggest(self, trial: Any, control_period: float) -> Candidate:
        """Sample a candidate with an Optuna trial (a ``FixedTrial`` works too)."""
        n_nodes = int(trial.suggest_categorical("n_nodes", list(self.nodes)))
        lo, hi = self.intervals
        n_int = int(trial.suggest_int("n_intervals", lo, hi))
        lengths = []
        for i in range(n_int):
            a, b = self._bounds(n_int, i, control_period)
            lengths.append(float(trial.suggest_float(f"len_k{n_int}_{i}", a, b)))
        solver = None
        if self.solvers is not None:
            solver = str(trial.suggest_categorical("solver", list(self.solvers)))
        return Candidate(n_nodes=n_nodes, lengths=tuple(lengths), solver=solver)

    def contains(self, candidate: Candidate, control_period: float) -> bool:
        """Whether ``candidate`` satisfies every constraint of the space."""
        n = candidate.n_intervals
        if candidate.n_nodes not in self.nodes or not self.intervals[0] <= n <= self.intervals[1]:
            return False
        tmin, tmax = self.horizon_bounds
        eps = 1e-9
        if not tmin - eps <= candidate.horizon <= tmax + eps:
            return False
        for i, length in enumerate(candidate.lengths):
            a, b = self._bounds(n, i, control_period)
            if not a - eps <= length <= b + eps:
                return False
        return candidate.lengths[0] >= control_period - eps

    def as_dict(self) -> dict[str, Any]:
        return {
            "nodes": list(self.nodes),
            "intervals": list(self.intervals),
            "length_bounds": list(self.length_bounds),
            "horizon_bounds": list(self.horizon_bounds),
            "solvers": None if self.solvers is None else list(self.solvers),
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> SearchSpace:
        return cls(
            nodes=tuple(d["nodes"]),
            intervals=tuple(d["intervals"]),
            length_bounds=tuple(d["length_bounds"]),
            horizon_bounds=tuple(d["horizon_bounds"]),
            solvers=None if d.get("solvers") is None else tuple(d["solvers"]),
        )
