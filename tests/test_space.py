"""The search space respects its constraints in every sampled trial (property tests)."""

from __future__ import annotations

import optuna
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from tuner.errors import InvalidStudySpecError
from tuner.space import Candidate, SearchSpace
from tuner.study import make_sampler

optuna.logging.set_verbosity(optuna.logging.WARNING)


@st.composite
def spaces(draw):
    lo = draw(st.integers(1, 4))
    hi = draw(st.integers(lo, 5))
    lmin = draw(st.floats(0.05, 0.5))
    lmax = draw(st.floats(lmin + 0.1, 4.0))
    tmin = draw(st.floats(0.1, lmin * lo + 0.05))
    tmax = draw(st.floats(max(tmin + 0.1, lmin * hi + 0.1), 12.0))
    nodes = tuple(sorted(draw(st.sets(st.integers(1, 4), min_size=1))))
    return SearchSpace(
        nodes=nodes, intervals=(lo, hi), length_bounds=(lmin, lmax), horizon_bounds=(tmin, tmax)
    )


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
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
        assert space.contains(c, period), c
        tmin, tmax = space.horizon_bounds
        assert tmin - 1e-9 <= c.horizon <= tmax + 1e-9
        assert c.lengths[0] >= period - 1e-12
        assert c.n_nodes in space.nodes
        assert all(
            space.length_bounds[0] - 1e-9 <= x <= space.length_bounds[1] + 1e-9 for x in c.lengths
        )
        study.tell(trial, (c.horizon, float(c.n_intervals)))


def test_parameter_names_are_per_interval_count() -> None:
    space = SearchSpace()
    trial = optuna.trial.FixedTrial(
        {"n_nodes": 1, "n_intervals": 3, "len_k3_0": 0.6, "len_k3_1": 1.5, "len_k3_2": 2.5}
    )
    c = space.suggest(trial, 0.1)
    assert c == Candidate(n_nodes=1, lengths=(0.6, 1.5, 2.5))
    assert c.borders == (0.0, 0.6, 2.1, 4.6)  # the seed's MS* (5.4)


def test_impossible_spaces_are_refused() -> None:
    with pytest.raises(InvalidStudySpecError, match="nodes"):
        SearchSpace(nodes=(0, 5))
    with pytest.raises(InvalidStudySpecError, match="no lengths"):
        SearchSpace(intervals=(5, 5), length_bounds=(0.1, 0.2), horizon_bounds=(3.0, 8.0))
    with pytest.raises(InvalidStudySpecError, match="control period"):
        SearchSpace(length_bounds=(0.01, 0.05), horizon_bounds=(0.01, 0.25)).check(0.1)
    with pytest.raises(InvalidStudySpecError, match="subset"):
        SearchSpace(solvers=("snopt",))
