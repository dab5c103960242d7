"""Validating a chosen trial as a plain method against the baseline (seed 5.3.1, 5.4, table 5.3).

LGR-LOC* with N_l = 1 is explicit Euler multiple shooting written in an implicit form: it
carries N_int · n_x extra variables (the interval ends) so that FATROP sees its stage
structure, and the study measures its solve time with them (a worst case, seed 5.3.1).
:func:`validate_trial` re-runs the trial as the plain method — for N_l = 1 ``ms_euler`` on
the same non-uniform borders (MS*), for N_l >= 2 LGR-LOC* itself — together with the
trial's own LGR-LOC* configuration and the baseline (``spec.baseline_config()``), on
validation scenarios that need not be the study's (by default, for a study of the OOS
servicer, ``oos_tracking`` and ``oos_hybrid_offset``, the hybrid manoeuvre from an offset
start, seed 5.4.2; for any other study its own scenarios).

For N_l = 1, MS* and LGR-LOC* solve the same NLP, so their closed-loop costs Π agree within
the solver tolerance; the relative difference is returned as a check of that equivalence.
Solve times are measured on this machine, with the study's clock.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping, Sequence
from typing import Any

import optuna
from optuna.trial import TrialState

from ocptune.sim.runner import simulate
from ocptune.sim.scenario import ControllerConfig
from ocptune.sim.scenarios import get_scenario
from ocptune.tuner.errors import AnalysisError
from ocptune.tuner.objective import Evaluator
from ocptune.tuner.spec import shorten_packages
from ocptune.tuner.study import PERIOD_ATTR, study_spec

__all__ = ["format_table", "validate_trial"]

#: row labels, in table order
BASELINE, PLAIN, STAR = "baseline MS", "MS*", "LGR-LOC*"
#: the seed's validation scenarios (5.4.2), the default for a study of the OOS servicer
SEED_SCENARIOS = ("oos_tracking", "oos_hybrid_offset")
#: validation scenarios that take another scenario's options when they have none
_OPTIONS_FROM = {"oos_hybrid_offset": "oos_hybrid"}


def validate_trial(
    study: optuna.Study,
    trial_number: int,
    *,
    scenarios: Sequence[str] | None = None,
    sim_time: float | None = None,
    scenario_options: Mapping[str, Mapping[str, Any]] | None = None,
) -> dict[str, Any]:
    """Re-run COMPLETE trial ``trial_number`` as a plain method against the baseline.

    Parameters
    ----------
    study : optuna.Study
        An ocptune study.
    trial_number : int
        A COMPLETE trial of ``study``.
    scenarios : sequence of str, optional
        Scenarios to validate on (they need the study's control period). Default: for a
        study of the OOS servicer ``oos_tracking`` and ``oos_hybrid_offset`` (seed 5.4.2),
        for any other the study's own scenarios (a problem package's among them must be in
        this machine's cache: ``ocptune validate`` fetches them).
    sim_time : float, optional
        Simulated seconds per run; default the study's ``sim_time`` (None there: each
        scenario's full duration).
    scenario_options : mapping, optional
        Options per scenario (e.g. ``{"oos_tracking": {"plant": "rk4"}}``); a scenario
        named here takes exactly these. The others take the study spec's options for them,
        and ``oos_hybrid_offset`` without options of its own those of ``oos_hybrid``.

    Returns
    -------
    dict
        ``study``, ``trial``, ``n_nodes``, ``n_intervals``, ``borders`` [s], ``horizon``
        [s], ``clock``, ``sim_time`` [s], ``scenarios``, ``scenario_options``, ``rows``
        (:func:`format_table`'s input: per configuration ``label``, ``method``,
        ``n_nodes``, ``borders``, ``solver``, ``clock`` and per scenario ``q95_ms`` (95 %
        quantile of the solve time [ms]), ``cost`` (Π), their ratios to the baseline and
        changes (ratio − 1), ``outcomes`` (solves per class of
        :data:`sim.runner.OUTCOMES`), ``fallbacks``, ``not_converged``, ``n_x``, ``n_g``) and
        ``equivalence`` (for N_l = 1: per scenario the relative difference of Π between
        MS* and LGR-LOC*, and the variables MS* saves; None otherwise).

    Raises
    ------
    AnalysisError
        ``trial_number`` is not a trial of ``study`` or not COMPLETE.
    """
    spec = study_spec(study)
    trial = _complete_trial(study, trial_number)
    if sim_time is not None and not (math.isfinite(sim_time) and sim_time > 0):
        raise AnalysisError(f"`sim_time > 0` must hold, but got {sim_time=}.")
    sim_time = spec.sim_time if sim_time is None else sim_time
    period = float(study.user_attrs.get(PERIOD_ATTR, 0.0))
    candidate = spec.space.candidate(trial.params, period)
    star = Evaluator(spec).star_config(candidate)  # LGR-LOC* itself, whatever was timed
    configs: list[tuple[str, ControllerConfig]] = [(BASELINE, spec.baseline_config())]
    explicit = candidate.n_nodes == 1 and spec.method == "lgr_loc_star"
    if explicit:
        configs.append((PLAIN, dataclasses.replace(star, method="ms_euler", n_nodes=None)))
    configs.append((STAR, star))

    scenarios = _default_scenarios(spec.scenarios) if scenarios is None else tuple(scenarios)
    if not scenarios:
        raise AnalysisError("`scenarios` must name at least one registered scenario.")
    options = _options(spec.scenario_options, scenarios, scenario_options)
    # every name and option is checked before the first (long) run; plants start lazily
    built = {name: get_scenario(name, **options[name]) for name in scenarios}
    for scenario in built.values():
        for _, config in configs:
            config.discretization(scenario)  # e.g. a first interval shorter than its Δt
    clock_key = "solve_time" if spec.clock == "wall" else "solve_cpu_time"
    measured: dict[str, dict[str, dict[str, Any]]] = {label: {} for label, _ in configs}
    for name, scenario in built.items():
        for label, config in configs:
            s = simulate(scenario, config, sim_time=sim_time).summary()
            q95 = s[clock_key]["q95_s"]  # None with a single (cold) solve per run
            measured[label][name] = {
                "q95_ms": math.nan if q95 is None else 1e3 * q95,
                "cost": s["closed_loop_cost"],
                "outcomes": s["outcomes"],
                "fallbacks": s["fallbacks"],
                "not_converged": s["not_converged"],
                "n_x": s["n_x"],
                "n_g": s["n_g"],
            }

    rows = []
    for label, config in configs:
        per = {}
        for name in scenarios:
            m = dict(measured[label][name])
            base = measured[BASELINE][name]
            for key, value in (("q95", "q95_ms"), ("cost", "cost")):
                ratio = m[value] / base[value] if base[value] else math.nan
                m[f"{key}_ratio"] = ratio
                m[f"{key}_change"] = ratio - 1.0
            per[name] = m
        rows.append(
            {
                "label": label,
                "method": config.method,
                "n_nodes": config.n_nodes,
                "borders": None if config.borders is None else list(config.borders),
                "solver": config.solver,
                "clock": spec.clock,
                "scenarios": per,
            }
        )

    equivalence = None
    if explicit:
        equivalence = {
            "cost_rel_diff": {
                name: abs(measured[PLAIN][name]["cost"] - measured[STAR][name]["cost"])
                / abs(measured[STAR][name]["cost"])
                for name in scenarios
            },
            "n_x_saved": {
                name: measured[STAR][name]["n_x"] - measured[PLAIN][name]["n_x"]
                for name in scenarios
            },
        }
    return {
        "study": study.study_name,
        "trial": trial.number,
        "n_nodes": candidate.n_nodes,
        "n_intervals": candidate.n_intervals,
        "borders": list(candidate.borders),
        "horizon": candidate.horizon,
        "clock": spec.clock,
        "sim_time": sim_time,
        "scenarios": list(scenarios),
        "scenario_options": {k: dict(v) for k, v in options.items()},
        "rows": rows,
        "equivalence": equivalence,
    }


def _default_scenarios(study_scenarios: Sequence[str]) -> tuple[str, ...]:
    """The seed's validation scenarios for an OOS study, else the study's own."""
    if all(name.startswith("oos_") for name in study_scenarios):
        return SEED_SCENARIOS
    return tuple(study_scenarios)


def _complete_trial(study: optuna.Study, number: int) -> optuna.trial.FrozenTrial:
    trials = study.get_trials(deepcopy=False)
    by_number = {t.number: t for t in trials}
    if number not in by_number:
        raise AnalysisError(
            f"Study {study.study_name!r} has no trial {number}; its trials are numbered "
            f"0..{len(trials) - 1}."
            if trials
            else f"Study {study.study_name!r} has no trials."
        )
    trial = by_number[number]
    if trial.state != TrialState.COMPLETE:
        complete = [t.number for t in trials if t.state == TrialState.COMPLETE]
        raise AnalysisError(
            f"Trial {number} of study {study.study_name!r} is {trial.state.name}, but only a "
            f"COMPLETE trial can be validated; complete trials: "
            f"{_short_list(complete) or 'none'}."
        )
    return trial


def _short_list(numbers: Sequence[int], limit: int = 20) -> str:
    text = ", ".join(str(n) for n in numbers[:limit])
    return text + (f", ... ({len(numbers)} in all)" if len(numbers) > limit else "")


def _options(
    spec_options: Mapping[str, Mapping[str, Any]],
    scenarios: Sequence[str],
    given: Mapping[str, Mapping[str, Any]] | None,
) -> dict[str, dict[str, Any]]:
    out = {}
    for name in scenarios:
        if given is not None and name in given:
            out[name] = dict(given[name])
        elif name in spec_options:
            out[name] = dict(spec_options[name])
        elif _OPTIONS_FROM.get(name) in spec_options:
            out[name] = dict(spec_options[_OPTIONS_FROM[name]])
        else:
            out[name] = {}
    return out


def format_table(rows: Sequence[Mapping[str, Any]]) -> str:
    """The rows of :func:`validate_trial` as a plain-text table in the form of seed table 5.3.

    Per scenario two columns, the 95 % solve-time quantile [ms] and Π; under every row but
    the baseline its change relative to the baseline [%].
    """
    if not rows:
        return ""
    scenarios = list(rows[0]["scenarios"])
    heads = {s: shorten_packages(s) for s in scenarios}
    clock = rows[0].get("clock")
    q_head = f"q95 {clock} [ms]" if clock else "q95 [ms]"
    body: list[tuple[str, list[tuple[str, str]]]] = []
    for row in rows:
        per = row["scenarios"]
        body.append(
            (
                row["label"],
                [(f"{per[s]['q95_ms']:.3f}", f"{per[s]['cost']:.6g}") for s in scenarios],
            )
        )
        if row["label"] != BASELINE:
            body.append(
                ("", [(_pct(per[s]["q95_change"]), _pct(per[s]["cost_change"])) for s in scenarios])
            )
    w0 = max(len(label) for label, _ in body)
    widths = []
    for j, name in enumerate(scenarios):
        wq = max(len(q_head), *(len(c[j][0]) for _, c in body))
        wp = max(len("Π"), *(len(c[j][1]) for _, c in body))
        widths.append((wq, max(wp, len(heads[name]) - wq - 2)))
    sep = "    "

    def line(label: str, pairs: Sequence[tuple[str, str]]) -> str:
        cols = (
            f"{q.rjust(wq)}  {p.rjust(wp)}" for (q, p), (wq, wp) in zip(pairs, widths, strict=True)
        )
        return f"{label.ljust(w0)}{sep}{sep.join(cols)}".rstrip()

    head = (
        " " * w0
        + sep
        + sep.join(
            heads[name].ljust(wq + 2 + wp) for name, (wq, wp) in zip(scenarios, widths, strict=True)
        )
    )
    lines = [head.rstrip(), line("", [(q_head, "Π")] * len(scenarios))]
    lines += [line(label, pairs) for label, pairs in body]
    return "\n".join(lines)


def _pct(change: float) -> str:
    return "-" if not math.isfinite(change) else f"{100 * change:+.2f} %"
