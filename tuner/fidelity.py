"""Multi-fidelity: stop a candidate after a short run that the study's front dominates.

With ``StudySpec.short_time`` set, every candidate's closed loops first run that many
seconds (:meth:`sim.runner.ClosedLoop.run_until`); its *short-run objectives* ``(J1, J2)``
are scored against the baseline's first ``short_time`` seconds and stored on the trial
(:data:`SHORT_VALUES_ATTR`). The worker hands the evaluation the short-run objectives of the
study's current Pareto front (:func:`front_short_values`, from ``study.best_trials``: the
complete, feasible, non-dominated trials by their full runs); if one of them, times
``1 + short_margin``, dominates the candidate's (:func:`dominating`), the candidate is PRUNED
as dominated (:class:`~tuner.errors.DominatedCandidate`); otherwise its closed loops go on
from where they paused, so a kept candidate costs what it costs without the rule.

Why the rule and this margin (bench/README.md "Samplers", OOS scenarios at 30 s, short runs
of 10 s, 150 trials): replayed on 5 seeds' recorded runs, the rule stopped 268 of 750
candidates and none of the 45 final Pareto trials, 0.76x the time to the whole final front
if the loops continue (run again from the start instead: 1.01x, no gain, hence the paused
loops). As a study runs it (``bench_sampler.py --variants plain,short --interleave
--check-stopped``, 10 seeds, each beside a plain run of the same seed): 540 of 1500
candidates stopped, none of them a Pareto trial when evaluated in full, 0.83x the
evaluation time, a higher hypervolume at 50, 100 and 150 trials (99.2 % of the union
front's against 98.6 % at 150), 99 % of it reached in 6 of 10 seeds against 2 of 10.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import optuna

__all__ = ["SHORT_RUN_ATTR", "SHORT_VALUES_ATTR", "describe", "dominating", "front_short_values"]

#: trial user attr: the short-run objectives ``[J1, J2]``
SHORT_VALUES_ATTR = "short_values"
#: trial user attr: the short run in detail (its length, per scenario its ratios)
SHORT_RUN_ATTR = "short_run"


def front_short_values(study: optuna.Study) -> list[tuple[int, tuple[float, float]]]:
    """``(number, short-run objectives)`` of the trials on ``study``'s Pareto front that
    have a short run (``study.best_trials``: COMPLETE, constraints satisfied, not dominated
    by their full-run objectives)."""
    out = []
    for trial in study.best_trials:
        values = trial.user_attrs.get(SHORT_VALUES_ATTR)
        if values is not None and len(values) == 2:
            out.append((trial.number, (float(values[0]), float(values[1]))))
    return out


def _dominates(a: Sequence[float], b: Sequence[float]) -> bool:
    return all(x <= y for x, y in zip(a, b, strict=True)) and any(
        x < y for x, y in zip(a, b, strict=True)
    )


def dominating(
    front: Sequence[tuple[int, Sequence[float]]], values: Sequence[float], margin: float
) -> tuple[int, tuple[float, ...]] | None:
    """The first front trial ``(number, short values)`` whose short-run objectives times
    ``1 + margin`` dominate ``values`` (minimised: no worse in both, better in one), or
    None: the candidate goes on."""
    for number, theirs in front:
        if _dominates([(1.0 + margin) * v for v in theirs], values):
            return number, tuple(float(v) for v in theirs)
    return None


def describe(number: int, theirs: Sequence[float], mine: Sequence[float], spec: Any) -> str:
    """The prune reason of a dominated candidate, in words."""
    return (
        f"dominated after its {spec.short_time:g} s short run: (J1, J2) = "
        f"({mine[0]:.4g}, {mine[1]:.4g}) against trial {number}'s ({theirs[0]:.4g}, "
        f"{theirs[1]:.4g}) × {1 + spec.short_margin:g}"
    )
