"""The search space reaches every grid in its bounds and no other (property tests).

The truth is the definition of the feasible set: lengths in ``length_bounds``, the first at
least the control period (seed 3.4), their sum in ``horizon_bounds``; and the seed's grids
(remark 5.3.8 and MS*, 5.4), which a default study must be able to sample.
"""

from __future__ import annotations

import math
import warnings

import optuna
import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from ocptune.tuner.errors import InvalidStudySpecError
from ocptune.tuner.space import Candidate, SearchSpace
from ocptune.tuner.study import make_sampler

optuna.logging.set_verbosity(optuna.logging.WARNING)

PERIOD = 0.1  # [s] Δt of the OOS scenarios
#: the seed's grids [s]: remark 5.3.8's region (a long third interval, T ≈ 4-7 s), a short
#: first interval of two, the corner of the bounds, and MS* (borders 0, 0.6, 2.1, 4.6)
SEED_GRIDS = [(0.6, 1.5, 4.0), (0.2, 2.0), (0.1, 0.1, 5.0), (0.6, 1.5, 2.5)]
#: [s] a sum of lengths may miss a horizon bound by rounding, no more
SUM_TOL = 1e-12


def assert_in_bounds(space: SearchSpace, c: Candidate, period: float) -> None:
    """The feasible set, written out (no tolerance on the lengths: they are clipped)."""
    lmin, lmax = space.length_bounds
    tmin, tmax = space.horizon_bounds
    assert all(lmin <= x <= lmax for x in c.lengths), c
    assert c.lengths[0] >= period, c
    assert tmin - SUM_TOL <= c.horizon <= tmax + SUM_TOL, c
    assert c.n_nodes in space.nodes
    assert space.intervals[0] <= c.n_intervals <= space.intervals[1]
    assert space.contains(c, period)


@st.composite
def spaces(draw):
    lo = draw(st.integers(1, 4))
    hi = draw(st.integers(lo, 5))
    lmin = draw(st.floats(0.05, 0.5))
    lmax = draw(st.floats(lmin + 0.1, 6.0))
    tmin = draw(st.floats(0.1, lmin * lo + 0.05))
    tmax = draw(st.floats(max(tmin + 0.1, lmin * hi + 0.1), 12.0))
    nodes = tuple(sorted(draw(st.sets(st.integers(1, 4), min_size=1))))
    return SearchSpace(
        nodes=nodes, intervals=(lo, hi), length_bounds=(lmin, lmax), horizon_bounds=(tmin, tmax)
    )


#: a share or horizon fraction: the extremes, inside, and outside (a FixedTrial or an
#: enqueued trial passes out-of-range values through)
unit = st.one_of(
    st.sampled_from([0.0, 1.0, 0.0, 1.0, 1e-17, 1 - 1e-16]),
    st.floats(0.0, 1.0),
    st.floats(-0.5, 1.5),
)


@st.composite
def space_and_params(draw):
    space = draw(spaces())
    period = draw(st.floats(0.01, 0.3))
    try:
        space.check(period)
    except InvalidStudySpecError:
        assume(False)  # a space the study refuses up front
    n = draw(st.integers(*space.intervals))
    t_lo, t_hi = space.horizon_range(n, period)
    params = {
        "n_nodes": draw(st.sampled_from(space.nodes)),
        "n_intervals": n,
        f"horizon_k{n}": t_lo + draw(unit) * (t_hi - t_lo),
    }
    params.update({f"share_k{n}_{i}": draw(unit) for i in range(n - 1)})
    return space, period, params


# ------------------------------------------------------------------------------------------
# reachability
# ------------------------------------------------------------------------------------------


@pytest.mark.parametrize("grid", SEED_GRIDS, ids=str)
def test_the_seeds_grids_are_produced_by_some_parameters(grid) -> None:
    space = SearchSpace()
    params = space.params_for(grid, PERIOD, n_nodes=1)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # FixedTrial warns of values outside a distribution
        c = space.suggest(optuna.trial.FixedTrial(params), PERIOD)
    assert c.lengths == pytest.approx(grid, abs=1e-12)
    assert c.n_nodes == 1
    assert_in_bounds(space, c, PERIOD)
    assert space.candidate(params, PERIOD) == c


def test_an_enqueued_seed_grid_is_the_trials_grid() -> None:
    space = SearchSpace()
    study = optuna.create_study(directions=["minimize", "minimize"], sampler=make_sampler(0))
    params = space.params_for((0.6, 1.5, 2.5), PERIOD, n_nodes=1)
    study.enqueue_trial(params)
    trial = study.ask()
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # an enqueued value outside its distribution warns
        c = space.suggest(trial, PERIOD)
    assert trial.params == params
    assert c.borders == pytest.approx((0.0, 0.6, 2.1, 4.6), abs=1e-12)  # MS* (seed 5.4)


def test_random_search_reaches_the_long_last_intervals_of_the_seeds_region() -> None:
    # remark 5.3.8: Δt_3 up to 5 s with T in 4-7 s; the old per-interval box held every
    # length of a 3-interval grid below T_max / 3 = 8/3 s
    space = SearchSpace()
    study = optuna.create_study(sampler=optuna.samplers.RandomSampler(seed=0))
    region = []
    for _ in range(300):
        trial = study.ask()
        c = space.suggest(trial, PERIOD)
        assert_in_bounds(space, c, PERIOD)
        if c.n_intervals == 3 and c.lengths[2] > 8 / 3 and 4 <= c.horizon <= 7:
            region.append(c)
        study.tell(trial, 0.0)
    assert len(region) >= 3


# ------------------------------------------------------------------------------------------
# bounds and round trip
# ------------------------------------------------------------------------------------------


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.filter_too_much])
@given(case=space_and_params())
def test_no_parameters_give_a_grid_outside_the_bounds(case) -> None:
    space, period, params = case
    c = space.candidate(params, period)
    assert_in_bounds(space, c, period)
    n = params["n_intervals"]
    t_lo, t_hi = space.horizon_range(n, period)
    # the grid has the sampled horizon (clipped into its range)
    assert c.horizon == pytest.approx(min(max(params[f"horizon_k{n}"], t_lo), t_hi), abs=1e-12)


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.filter_too_much])
@given(case=space_and_params())
def test_params_for_inverts_suggest(case) -> None:
    space, period, params = case
    c = space.candidate(params, period)
    back = space.params_for(c.lengths, period, n_nodes=c.n_nodes)
    assert space.candidate(back, period).lengths == pytest.approx(c.lengths, abs=1e-12)
    n = params["n_intervals"]
    t_lo, t_hi = space.horizon_range(n, period)
    assert back[f"horizon_k{n}"] == pytest.approx(
        min(max(params[f"horizon_k{n}"], t_lo), t_hi), abs=1e-12
    )
    for i in range(n - 1):
        key = f"share_k{n}_{i}"
        # a share is only determined where its length's range is not (nearly) a point
        ends = [space.candidate({**params, key: s}, period).lengths[i] for s in (0.0, 1.0)]
        if ends[1] - ends[0] > 1e-6:
            assert back[key] == pytest.approx(min(max(params[key], 0.0), 1.0), abs=1e-7)
    assert set(back) == set(params)


def test_a_remainder_past_the_upper_bound_is_clipped() -> None:
    # T = 3 · len_max = 3.9000000000000004: after two lengths of 1.3 the rest is
    # 1.3000000000000005 in floating point, above len_max
    space = SearchSpace(length_bounds=(0.1, 1.3))
    t_hi = space.horizon_range(3, PERIOD)[1]
    assert t_hi - 1.3 - 1.3 > 1.3
    for shares in ((0.0, 0.0), (1.0, 1.0)):
        params = {"n_nodes": 1, "n_intervals": 3, "horizon_k3": t_hi}
        params.update({f"share_k3_{i}": s for i, s in enumerate(shares)})
        c = space.candidate(params, PERIOD)
        assert c.lengths == (1.3, 1.3, 1.3)
        assert_in_bounds(space, c, PERIOD)


@pytest.mark.parametrize(
    ("grid", "period", "kwargs", "message"),
    [
        ((0.05, 1.0), 0.01, {}, r"`lengths\[0\] >= length_bounds\[0\]`"),
        ((0.15, 1.0), 0.2, {}, "`lengths\\[0\\] >= control_period`"),
        ((0.2, 5.5), PERIOD, {}, r"`lengths\[1\] <= length_bounds\[1\]`"),
        ((5.0, 4.0), PERIOD, {}, "horizon_bounds"),
        ((0.2,), PERIOD, {}, "horizon_bounds"),
        ((1.0,) * 6, PERIOD, {}, "intervals"),
        ((1.0, 1.0), PERIOD, {"n_nodes": 3}, "nodes"),
        ((1.0, math.nan), PERIOD, {}, "finite"),
    ],
    ids=["short", "below-period", "long", "horizon-long", "horizon-short", "count", "nodes", "nan"],
)
def test_a_grid_outside_the_space_is_refused_naming_the_bound(grid, period, kwargs, message):
    space = SearchSpace()
    with pytest.raises(InvalidStudySpecError, match=message):
        space.params_for(grid, period, **kwargs)
    if "n_nodes" not in kwargs and not any(math.isnan(x) for x in grid):
        assert not space.contains(Candidate(n_nodes=1, lengths=grid), period)


# ------------------------------------------------------------------------------------------
# with Optuna's TPE
# ------------------------------------------------------------------------------------------


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(space=spaces(), period=st.floats(0.01, 0.1), seed=st.integers(0, 10_000))
def test_every_sampled_candidate_satisfies_the_constraints(space, period, seed) -> None:
    try:
        space.check(period)
    except InvalidStudySpecError:
        return  # a space the study refuses up front
    study = optuna.create_study(directions=["minimize", "minimize"], sampler=make_sampler(seed))
    for _ in range(15):  # TPE's startup trials and some model-based ones
        trial = study.ask()
        c = space.suggest(trial, period)
        assert_in_bounds(space, c, period)
        study.tell(trial, (c.horizon, float(c.n_intervals)))


def test_tpe_samples_in_bounds_and_each_interval_count_has_its_own_parameters() -> None:
    space = SearchSpace(intervals=(2, 3))
    study = optuna.create_study(directions=["minimize", "minimize"], sampler=make_sampler(1))
    for _ in range(40):  # 10 startup trials, 30 from the model
        trial = study.ask()
        c = space.suggest(trial, PERIOD)
        assert_in_bounds(space, c, PERIOD)
        # near the seed's MS* in the long run, and cheap
        j2 = (c.horizon - 4.6) ** 2 + (c.lengths[0] - 0.6) ** 2
        study.tell(trial, (float(c.n_intervals), j2))
    # the parameters come in one group per interval count (what a grouped TPE would model
    # jointly): the space's names keep N_int = 2 and 3 apart
    groups = optuna.search_space._GroupDecomposedSearchSpace().calculate(study).search_spaces
    names = sorted(sorted(g) for g in groups)
    assert names == [
        ["horizon_k2", "share_k2_0"],
        ["horizon_k3", "share_k3_0", "share_k3_1"],
        ["n_intervals", "n_nodes"],
    ]


# ------------------------------------------------------------------------------------------
# stored parameters and specs
# ------------------------------------------------------------------------------------------


def test_parameter_names_carry_the_interval_count() -> None:
    space = SearchSpace()
    trial = optuna.trial.FixedTrial(space.params_for((0.6, 1.5, 2.5), PERIOD, n_nodes=1))
    space.suggest(trial, PERIOD)
    assert set(trial.params) == {"n_nodes", "n_intervals", "horizon_k3", "share_k3_0", "share_k3_1"}


def test_stored_lengths_of_the_earlier_parametrisation_are_read() -> None:
    params = {"n_nodes": 1, "n_intervals": 3, "len_k3_0": 0.6, "len_k3_1": 1.5, "len_k3_2": 2.5}
    c = SearchSpace().candidate(params, PERIOD)
    assert c == Candidate(n_nodes=1, lengths=(0.6, 1.5, 2.5))
    with pytest.raises(InvalidStudySpecError, match="horizon_k2"):
        SearchSpace().candidate({"n_nodes": 1, "n_intervals": 2, "len_k2_0": 0.6}, PERIOD)


def test_the_spec_dict_is_unchanged() -> None:
    space = SearchSpace(solvers=("fatrop",))
    d = space.as_dict()
    assert set(d) == {"nodes", "intervals", "length_bounds", "horizon_bounds", "solvers"}
    assert SearchSpace.from_dict(d) == space
    assert d["length_bounds"] == [0.1, 5.0] and d["horizon_bounds"] == [0.5, 8.0]


def test_impossible_spaces_are_refused() -> None:
    with pytest.raises(InvalidStudySpecError, match="nodes"):
        SearchSpace(nodes=(0, 5))
    with pytest.raises(InvalidStudySpecError, match="no lengths"):
        SearchSpace(intervals=(5, 5), length_bounds=(0.1, 0.2), horizon_bounds=(3.0, 8.0))
    with pytest.raises(InvalidStudySpecError, match="control period"):
        SearchSpace(length_bounds=(0.01, 0.05), horizon_bounds=(0.01, 0.25)).check(0.1)
    with pytest.raises(InvalidStudySpecError, match="control period"):
        # each length may be Δt, but not five of them within T_max
        SearchSpace(length_bounds=(0.01, 1.0), horizon_bounds=(0.01, 0.12)).check(0.1)
    with pytest.raises(InvalidStudySpecError, match="subset"):
        SearchSpace(solvers=("snopt",))


def test_one_worker_samples_as_optunas_default_tpe() -> None:
    """The study's sampler is Optuna's default TPE with constant liar, which acts only on
    RUNNING trials: told one by one, it samples what ``TPESampler(seed)`` samples — so
    the bench's ``tpe`` runs measure the study's default (bench/bench_sampler.py)."""
    space = SearchSpace()
    sampled = []
    for sampler in (make_sampler(7), optuna.samplers.TPESampler(seed=7)):
        study = optuna.create_study(directions=["minimize", "minimize"], sampler=sampler)
        for _ in range(30):  # 10 startup trials, 20 from the model
            trial = study.ask()
            c = space.suggest(trial, PERIOD)
            study.tell(trial, ((c.horizon - 4.6) ** 2, float(c.n_intervals * c.n_nodes)))
        sampled.append([t.params for t in study.trials])
    assert sampled[0] == sampled[1]
