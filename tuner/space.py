"""The search space over LGR-LOC* (seed 5.2): N_l, N_int and the interval lengths.

Parameters, conditional on N_int = n: ``n_nodes`` (N_l), ``n_intervals`` (n), the horizon
``horizon_k{n}`` [s] and n - 1 shares ``share_k{n}_{i}`` in [0, 1]; optionally ``solver``.
The n in every name keeps the parameters of each interval count apart (a grouped,
multivariate TPE models one count's horizon and shares jointly; the study's default,
``tuner.study.make_sampler``, is the independent TPE, see below).

The feasible grids of n intervals are the lengths ``Δt_i ∈ [len_min, len_max]`` with the
first one at least the control period (seed 3.4: ``t_adp,2 >= Δt``) and ``T = Σ Δt_i ∈
[T_min, T_max]``. A trial samples T in the exact range those bounds allow, then for
``i = 0 .. n-2`` a share that maps linearly onto the exact range Δt_i can take given the
part of T left and the bounds of the intervals after it; the last length is the rest of T.
That map is onto the feasible set (any feasible grid has its parameters,
:meth:`SearchSpace.params_for`) and never leaves it, so no sample is rejected (a rejected
sample would spend the budget on nothing) and none is out of reach.

Why not the lengths as parameters: a parameter has one range in every trial (the TPE
models it on that range), so lengths could only be sampled in a fixed box, and the box
that keeps T in bounds, ``[max(len_min, T_min/n), min(len_max, T_max/n)]``, cut the seed's
region (remark 5.3.8: Δt_adp,3 ∈ [0.1, 5] s, T ≈ 4-7 s) to 30 % of its volume for
n = 3 (Monte Carlo, 2e6 points) and held every interval of a 3-interval grid below
8/3 s; in a 600-trial default study the best 3-interval trials piled up at that cap
(second and third lengths 2.58-2.67 s).

What a user gives up: the parameters are not lengths in seconds, so Optuna's own plots
and importances of raw parameters show T and shares (``tuner.report`` converts to seconds;
:meth:`SearchSpace.candidate` rebuilds the grid of stored parameters), and a known grid is
enqueued through :meth:`SearchSpace.params_for`. A share means a length only given T and
the earlier lengths, which a joint (multivariate, grouped) TPE models and the independent
one does not; on the OOS bench the independent TPE reached the front sooner all the same
(bench/README.md "Samplers": 98.5 % of the union front's hypervolume after 100 trials
against 95.1 %, 5 seeds). The prior of the random startup trials is uniform in T and the shares, not
in the lengths: earlier intervals get the wider ranges (default space, n = 3, 1e5 uniform
parameter draws: mean lengths 1.80, 1.23, 1.23 s), and the larger space is explored more
thinly (2.4 % of those draws fall in the seed's region, against 6.2 % of uniform draws
from the old, smaller box).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from ocptune.mpc import SOLVERS
from ocptune.tuner.errors import InvalidStudySpecError

__all__ = [
    "HORIZON_PER_BASELINE",
    "LENGTH_MAX_PER_BASELINE",
    "MAX_INTERVALS",
    "Candidate",
    "ScenarioTiming",
    "SearchSpace",
    "bounds_for",
    "default_bounds",
    "derive_space",
    "scenario_timing",
]

#: Upper bound of N_int: the seed samples 1..5; a study of 100 intervals per candidate is
#: already far beyond an MPC's budget, and each interval count is one TPE group.
MAX_INTERVALS = 100

#: A study's default bounds, as multiples of its scenarios' baseline horizon T_b (the MS
#: grid's N_b Δt): each length in [Δt, 5 T_b], the horizon in [T_b / 2, 8 T_b]. On the OOS
#: servicer (Δt = 0.1 s, 10 steps: T_b = 1 s) these are the seed's bounds (5.2: lengths
#: 0.1-5 s, horizons 0.5-8 s); on pendulum3 (Δt = 0.011 s, 9 steps: T_b = 0.099 s) they
#: are 0.011-0.495 s and 0.0495-0.792 s, which hold the seed's horizons of ch. 3 (0.1, 0.3,
#: 0.5 s), where the seed's seconds-long OOS bounds had put almost every sample at a
#: multi-second horizon whose solves fail.
LENGTH_MAX_PER_BASELINE = 5.0
HORIZON_PER_BASELINE = (0.5, 8.0)

#: [s] how far a grid given from outside (``params_for``, ``contains``) may stray from a
#: bound: lengths read back from rounded borders or summed in another order
_TOL = 1e-9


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


class _Given:
    """The ``suggest_*`` of a trial answered from a dict of stored parameters."""

    def __init__(self, params: Mapping[str, Any]) -> None:
        self._params = params

    def _get(self, name: str) -> Any:
        if name not in self._params:
            raise InvalidStudySpecError(
                f"`params` must hold {name!r} (parameters of this search space), but got "
                f"the keys {sorted(self._params)}."
            )
        return self._params[name]

    def suggest_categorical(self, name: str, choices: Sequence[Any]) -> Any:
        return self._get(name)

    def suggest_int(self, name: str, low: int, high: int) -> int:
        return int(self._get(name))

    def suggest_float(self, name: str, low: float, high: float) -> float:
        return float(self._get(name))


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
        ``(len_min, len_max)`` per interval [s]; the first interval is also at least the
        control period.
    horizon_bounds : tuple of float
        ``(T_min, T_max)`` [s].
    solvers : tuple of str or None
        If given, the solver is one more categorical parameter (off by default, as in the
        seed).
    """

    nodes: tuple[int, ...] = (1, 2)
    intervals: tuple[int, int] = (1, 5)
    length_bounds: tuple[float, float] = (0.1, 5.0)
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
        if hi > MAX_INTERVALS:
            raise InvalidStudySpecError(
                f"`intervals` max <= {MAX_INTERVALS} must hold (an MPC horizon of more "
                f"intervals is built and solved every trial), but got {self.intervals!r}."
            )
        object.__setattr__(self, "intervals", (lo, hi))
        lmin, lmax = (float(v) for v in self.length_bounds)
        tmin, tmax = (float(v) for v in self.horizon_bounds)
        if not 0 < lmin < lmax < math.inf:
            raise InvalidStudySpecError(
                f"`length_bounds` must be (min, max) with 0 < min < max, but got "
                f"{self.length_bounds!r}."
            )
        if not 0 < tmin < tmax < math.inf:
            raise InvalidStudySpecError(
                f"`horizon_bounds` must be (min, max) with 0 < min < max, but got "
                f"{self.horizon_bounds!r}."
            )
        object.__setattr__(self, "length_bounds", (lmin, lmax))
        object.__setattr__(self, "horizon_bounds", (tmin, tmax))
        for k in range(lo, hi + 1):
            t_lo, t_hi = self.horizon_range(k, 0.0)
            if t_lo > t_hi:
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

    # ---- the feasible set ----------------------------------------------------------------
    def _lower(self, i: int, control_period: float) -> float:
        """The lower bound of length ``i`` [s] (the first one's includes the control period)."""
        return max(self.length_bounds[0], control_period) if i == 0 else self.length_bounds[0]

    def horizon_range(self, n_intervals: int, control_period: float) -> tuple[float, float]:
        """``(T_lo, T_hi)`` [s]: the horizons some feasible grid of ``n_intervals`` has.

        Empty (``T_lo > T_hi``) if the bounds admit no such grid.
        """
        lmin, lmax = self.length_bounds
        tmin, tmax = self.horizon_bounds
        shortest = self._lower(0, control_period) + (n_intervals - 1) * lmin
        return max(tmin, shortest), min(tmax, n_intervals * lmax)

    def _length_range(
        self, n_intervals: int, i: int, rest: float, control_period: float
    ) -> tuple[float, float]:
        """``(lo, hi)`` [s] of length ``i`` when ``rest`` [s] is left for intervals i..n-1."""
        lmin, lmax = self.length_bounds
        after = n_intervals - 1 - i
        lo = max(self._lower(i, control_period), rest - after * lmax)
        hi = min(lmax, rest - after * lmin)
        return lo, max(lo, hi)  # rounding may cross them by an ulp

    def _place(self, i: int, lo: float, hi: float, share: float, control_period: float) -> float:
        """Length ``i`` [s] at ``share`` of ``[lo, hi]``, clipped to its own bounds exactly."""
        length = lo + min(max(share, 0.0), 1.0) * (hi - lo)
        return min(max(length, self._lower(i, control_period)), self.length_bounds[1])

    def _lengths(
        self, horizon: float, shares: Sequence[float], control_period: float
    ) -> tuple[float, ...]:
        """The grid [s] of ``horizon`` [s] and ``len(shares)`` + 1 intervals."""
        if not all(math.isfinite(v) for v in (horizon, *shares)):
            raise InvalidStudySpecError(
                f"The horizon and the shares must be finite, but got {horizon=}, {shares=}."
            )
        n = len(shares) + 1
        t_lo, t_hi = self.horizon_range(n, control_period)
        # a FixedTrial or an enqueued trial hands out-of-range values through (with a warning)
        rest = min(max(horizon, t_lo), t_hi)
        lengths = []
        for i, share in enumerate(shares):
            lo, hi = self._length_range(n, i, rest, control_period)
            lengths.append(self._place(i, lo, hi, share, control_period))
            rest -= lengths[-1]
        lmax = self.length_bounds[1]
        # the rest may miss [lower, len_max] by rounding errors of the subtractions
        lengths.append(min(max(rest, self._lower(n - 1, control_period)), lmax))
        return tuple(lengths)

    def check(self, control_period: float) -> None:
        """Refuse a space whose first interval cannot be as long as the control period."""
        lmax = self.length_bounds[1]
        for k in range(self.intervals[0], self.intervals[1] + 1):
            t_lo, t_hi = self.horizon_range(k, control_period)
            if control_period > lmax or t_lo > t_hi:
                raise InvalidStudySpecError(
                    f"With {k} intervals the first length must be >= the control period "
                    f"{control_period} s and at most {lmax} s, and the horizon in "
                    f"{self.horizon_bounds} s, but the shortest grid is {t_lo} s long and the "
                    f"longest {t_hi} s; widen the bounds."
                )

    # ---- trials and parameters -----------------------------------------------------------
    def suggest(self, trial: Any, control_period: float) -> Candidate:
        """Sample a candidate with an Optuna trial (a ``FixedTrial`` works too).

        ``control_period`` [s] is the lower bound of the first length.
        """
        n_nodes = int(trial.suggest_categorical("n_nodes", list(self.nodes)))
        lo, hi = self.intervals
        n_int = int(trial.suggest_int("n_intervals", lo, hi))
        t_lo, t_hi = self.horizon_range(n_int, control_period)
        horizon = float(trial.suggest_float(f"horizon_k{n_int}", t_lo, t_hi))
        shares = [
            float(trial.suggest_float(f"share_k{n_int}_{i}", 0.0, 1.0)) for i in range(n_int - 1)
        ]
        solver = None
        if self.solvers is not None:
            solver = str(trial.suggest_categorical("solver", list(self.solvers)))
        lengths = self._lengths(horizon, shares, control_period)
        return Candidate(n_nodes=n_nodes, lengths=lengths, solver=solver)

    def candidate(self, params: Mapping[str, Any], control_period: float) -> Candidate:
        """The candidate of stored trial parameters (``FrozenTrial.params``).

        Also reads studies sampled before the horizon/share parameters, whose params are
        the lengths ``len_k{n}_{i}`` [s] themselves.

        Raises
        ------
        InvalidStudySpecError
            A parameter of the space is missing, or ``n_nodes``, ``n_intervals`` or
            ``solver`` is not one the space allows.
        """
        given = _Given(params)
        n_nodes = int(given.suggest_categorical("n_nodes", self.nodes))
        n_int = int(given.suggest_int("n_intervals", *self.intervals))
        solver = None if self.solvers is None else str(given.suggest_categorical("solver", ()))
        self._check_choices(n_nodes=n_nodes, n_intervals=n_int, solver=solver)
        legacy = [f"len_k{n_int}_{i}" for i in range(n_int)]
        if f"horizon_k{n_int}" not in params and all(k in params for k in legacy):
            lengths = tuple(float(params[k]) for k in legacy)
            return Candidate(n_nodes=n_nodes, lengths=lengths, solver=solver)
        return self.suggest(given, control_period)

    def _check_choices(
        self,
        *,
        n_nodes: int | None = None,
        n_intervals: int | None = None,
        solver: str | None = None,
    ) -> None:
        """Raise unless each given choice is one the space allows."""
        if n_nodes is not None and n_nodes not in self.nodes:
            raise InvalidStudySpecError(
                f"`n_nodes in nodes` must hold, but got {n_nodes=} (nodes={self.nodes})."
            )
        lo, hi = self.intervals
        if n_intervals is not None and not lo <= n_intervals <= hi:
            raise InvalidStudySpecError(
                f"`intervals[0] <= n_intervals <= intervals[1]` must hold, but got "
                f"{n_intervals=} (intervals={self.intervals})."
            )
        if solver is not None and (self.solvers is None or solver not in self.solvers):
            raise InvalidStudySpecError(
                f"`solver in solvers` must hold, but got {solver=} (solvers={self.solvers})."
            )

    def params_for(
        self,
        lengths: Sequence[float],
        control_period: float,
        *,
        n_nodes: int | None = None,
        solver: str | None = None,
    ) -> dict[str, Any]:
        """The trial parameters of a grid: the inverse of :meth:`suggest`.

        For ``study.enqueue_trial(space.params_for((0.6, 1.5, 2.5), 0.1, n_nodes=1))`` (the
        seed's MS*, 5.4). A bound missed by at most 1e-9 s counts as met (the grid that the
        parameters give is then clipped onto it).

        Parameters
        ----------
        lengths : sequence of float, shape (N_int,)
            Interval lengths [s].
        control_period : float
            Δt [s]: the lower bound of the first length.
        n_nodes, solver : optional
            Included in the parameters if given.

        Returns
        -------
        dict
            ``n_intervals``, ``horizon_k{n}`` [s], ``share_k{n}_{i}`` for i < n - 1, and
            ``n_nodes`` / ``solver`` if given.

        Raises
        ------
        InvalidStudySpecError
            The grid is not in the space; the message names the bound it violates.
        """
        lengths = tuple(float(v) for v in lengths)
        n = len(lengths)
        self._check_choices(
            n_nodes=None if n_nodes is None else int(n_nodes), n_intervals=n, solver=solver
        )
        self._check_lengths(lengths, control_period)
        t_lo, t_hi = self.horizon_range(n, control_period)
        horizon = min(max(math.fsum(lengths), t_lo), t_hi)
        params: dict[str, Any] = {} if n_nodes is None else {"n_nodes": int(n_nodes)}
        params.update({"n_intervals": n, f"horizon_k{n}": horizon})
        rest = horizon
        for i in range(n - 1):
            lo, hi = self._length_range(n, i, rest, control_period)
            # a range of width 0 fixes the length: any share gives it, take 0
            share = (lengths[i] - lo) / (hi - lo) if hi > lo else 0.0
            share = min(max(share, 0.0), 1.0)
            params[f"share_k{n}_{i}"] = share
            rest -= self._place(i, lo, hi, share, control_period)  # as suggest will
        if solver is not None:
            params["solver"] = solver
        return params

    def _check_lengths(self, lengths: tuple[float, ...], control_period: float) -> None:
        lmin, lmax = self.length_bounds
        for i, length in enumerate(lengths):
            if not math.isfinite(length):
                raise InvalidStudySpecError(
                    f"`lengths` must be finite, but got lengths[{i}]={length}."
                )
            if i == 0 and control_period > lmin and length < control_period - _TOL:
                raise InvalidStudySpecError(
                    f"`lengths[0] >= control_period` must hold (seed 3.4: t_adp,2 >= Δt), but "
                    f"got lengths[0]={length} and {control_period=}."
                )
            if length < lmin - _TOL:
                raise InvalidStudySpecError(
                    f"`lengths[{i}] >= length_bounds[0]` must hold, but got lengths[{i}]={length} "
                    f"(length_bounds={self.length_bounds})."
                )
            if length > lmax + _TOL:
                raise InvalidStudySpecError(
                    f"`lengths[{i}] <= length_bounds[1]` must hold, but got lengths[{i}]={length} "
                    f"(length_bounds={self.length_bounds})."
                )
        tmin, tmax = self.horizon_bounds
        horizon = math.fsum(lengths)
        if not tmin - _TOL <= horizon <= tmax + _TOL:
            raise InvalidStudySpecError(
                f"`horizon_bounds[0] <= sum(lengths) <= horizon_bounds[1]` must hold, but got "
                f"sum(lengths)={horizon} (horizon_bounds={self.horizon_bounds})."
            )

    def contains(self, candidate: Candidate, control_period: float) -> bool:
        """Whether ``candidate`` satisfies every constraint of the space (to 1e-9 s)."""
        try:
            self._check_choices(
                n_nodes=candidate.n_nodes,
                n_intervals=candidate.n_intervals,
                solver=candidate.solver,
            )
            self._check_lengths(candidate.lengths, control_period)
        except InvalidStudySpecError:
            return False
        return True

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
        """The space of :meth:`as_dict`; an unknown or missing key is refused by name (an
        unknown one was silently ignored in a hand-edited stored spec)."""
        if not isinstance(d, Mapping):
            raise InvalidStudySpecError(f"A search space must be a mapping, but got {d!r}.")
        required = ("nodes", "intervals", "length_bounds", "horizon_bounds")
        known = (*required, "solvers")
        unknown = sorted(set(d) - set(known))
        missing = [k for k in required if k not in d]
        if unknown or missing:
            raise InvalidStudySpecError(
                f"The search space's keys are {list(known)} ('solvers' optional), but got "
                + "; ".join(
                    ([f"unknown {unknown}"] if unknown else [])
                    + ([f"missing {missing}"] if missing else [])
                )
                + "."
            )
        return cls(
            nodes=tuple(d["nodes"]),
            intervals=tuple(d["intervals"]),
            length_bounds=tuple(d["length_bounds"]),
            horizon_bounds=tuple(d["horizon_bounds"]),
            solvers=None if d.get("solvers") is None else tuple(d["solvers"]),
        )


def default_bounds(
    control_period: float, baseline_horizon: float
) -> dict[str, tuple[float, float]]:
    """The derived bounds of one scenario (see :data:`LENGTH_MAX_PER_BASELINE`) [s]."""
    t_b = float(baseline_horizon)

    def clean(v: float) -> float:  # 0.495, not 0.49499999999999994
        return float(f"{v:.12g}")

    return {
        "length_bounds": (clean(control_period), clean(LENGTH_MAX_PER_BASELINE * t_b)),
        "horizon_bounds": (
            clean(HORIZON_PER_BASELINE[0] * t_b),
            clean(HORIZON_PER_BASELINE[1] * t_b),
        ),
    }


def bounds_for(scenarios: Sequence[Any]) -> dict[str, tuple[float, float]]:
    """The bounds of a study of ``scenarios`` (:class:`ocptune.sim.scenario.Scenario` or
    :class:`ScenarioTiming`):
    each scenario's own ``search_bounds`` where it states them, else :func:`default_bounds`;
    over several scenarios the smallest interval that holds every scenario's."""
    if not scenarios:
        raise InvalidStudySpecError("A study needs at least one scenario to derive its space.")
    out: dict[str, tuple[float, float]] = {}
    for sc in scenarios:
        own = dict(default_bounds(sc.control_period, sc.baseline_horizon))
        own.update({k: tuple(v) for k, v in (sc.search_bounds or {}).items()})
        for key, (lo, hi) in own.items():
            if key in out:
                lo, hi = min(lo, out[key][0]), max(hi, out[key][1])
            out[key] = (float(lo), float(hi))
    return out


@dataclass(frozen=True, kw_only=True)
class ScenarioTiming:
    """What a study's space and budget need of a scenario: its control period [s], its
    baseline horizon T_b [s] and its own search bounds (or None)."""

    control_period: float
    baseline_horizon: float
    search_bounds: Mapping[str, Sequence[float]] | None = None


def scenario_timing(name: str, options: Mapping[str, Any] | None = None) -> ScenarioTiming:
    """The timing of scenario ``name`` with ``options``.

    A stored problem package (``package:<sha256>``, in this machine's cache) is read
    statically: its toml's ``[scenario] control_period``, ``baseline_intervals`` and
    ``[search]`` (:func:`tuner.packages.static_spec`), its options checked the same way —
    its model, its Python and its FMU are not loaded (so the API process may call this).
    Any other name is built (its model and OCP; nothing is simulated).
    """
    from ocptune.tuner.packages import check_options_static, is_package_ref, static_spec

    options = dict(options or {})
    if is_package_ref(name):
        check_options_static(name, options)
        s = static_spec(name)
        return ScenarioTiming(
            control_period=s.scenario.control_period,
            baseline_horizon=s.scenario.control_period * s.scenario.baseline_intervals,
            search_bounds=None if s.search is None else {k: tuple(v) for k, v in s.search.items()},
        )
    from ocptune.sim.scenarios import get_scenario

    sc = get_scenario(name, **options)
    return ScenarioTiming(
        control_period=sc.control_period,
        baseline_horizon=sc.baseline_horizon,
        search_bounds=sc.search_bounds,
    )


def derive_space(
    scenarios: Sequence[str],
    scenario_options: Mapping[str, Mapping[str, Any]] | None = None,
    given: Mapping[str, Any] | None = None,
) -> SearchSpace:
    """A new study's space: the fields ``given``, the bounds not given from the scenarios
    (:func:`bounds_for` of each :func:`scenario_timing`: building a registered scenario
    builds its model and OCP, it simulates nothing; a problem package is read statically).

    A bound derived beside one given that no grid of one interval could meet is widened
    to fit it: ``--horizon-bounds 3,6`` on pendulum3 (derived lengths up to 0.495 s) gets
    lengths up to 6 s; lengths given outside the derived horizons get horizons from
    ``N_min`` shortest to ``N_max`` longest intervals.
    """
    fields = dict(given or {})
    missing = {"length_bounds", "horizon_bounds"} - set(fields)
    if missing:
        options = scenario_options or {}
        timings = [scenario_timing(name, options.get(name)) for name in scenarios]
        derived = bounds_for(timings)
        if missing == {"length_bounds"}:
            lo, hi = derived["length_bounds"]
            tmin, tmax = (float(v) for v in fields["horizon_bounds"])
            if tmin > hi:  # no interval could reach the horizons given
                derived["length_bounds"] = (lo, tmax)
        elif missing == {"horizon_bounds"}:
            lo, hi = derived["horizon_bounds"]
            lmin, lmax = (float(v) for v in fields["length_bounds"])
            k_lo, k_hi = (int(v) for v in fields.get("intervals", SearchSpace().intervals))
            if lmin > hi or lmax < lo:  # no horizon of these lengths in the bounds
                derived["horizon_bounds"] = (min(lo, k_lo * lmin), max(hi, k_hi * lmax))
        for key in missing:
            fields[key] = derived[key]
    return SearchSpace(**fields)
