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

Why the rule and this margin: ``python bench/bench_sampler.py --variants fidelity`` (OOS,
30 s runs, short runs of 10 s, 5 seeds × 150 trials, bench/README.md "Samplers") replayed it
on 750 trials: 268 stopped, none of the 45 final Pareto trials among them, the same final
hypervolume, 0.80× the evaluation time and 0.76× the time to reach the whole final front
(run again from the start instead of continued: 1.08× and 1.01×, no gain). The short runs
rank the candidates as the full runs do (Spearman ρ 0.883 for J1, 0.977 for J2).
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
