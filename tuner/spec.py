"""The study specification: what a study optimises, stored with the study as JSON."""

from __future__ import annotations

import collections
import dataclasses
import json
import math
import re
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

from ocptune.mpc import check_solver, get_method
from ocptune.mpc.solvers import MAX_ITER
from ocptune.sim.errors import InvalidScenarioError
from ocptune.sim.scenario import ControllerConfig
from ocptune.sim.scenarios import SCENARIOS, check_options, is_package_name, scenario_options
from ocptune.tuner.errors import InvalidStudySpecError
from ocptune.tuner.packages import (
    PACKAGE_PREFIX,
    check_options_static,
    is_package_ref,
    option_names,
    static_spec,
)
from ocptune.tuner.space import SearchSpace

__all__ = ["StudySpec", "shorten_packages"]

CLOCKS = ("cpu", "wall", "calibrated")
#: per clock, the closed-loop figure J1 is a ratio of (the trial's over the baseline's):
#: the 95 % quantile of the solve times [s], or on ``"calibrated"`` of each solve's CPU time
#: over a fixed calibration solve run beside it (:meth:`tuner.objective.Evaluator.calibration`)
CLOCK_KEYS = {
    "cpu": "solve_cpu_time_q95_s",
    "wall": "solve_time_q95_s",
    "calibrated": "solve_calibrated_q95",
}
_HEX = frozenset("0123456789abcdef")
#: documented bounds of a spec, checked before anything of it is evaluated (issue 26: a
#: POST /studies with 10,000 copies of a scenario held a thread at full CPU for 3.7 min and
#: created the study; n_trials 10^30 was accepted)
MAX_SCENARIOS = 32
MAX_TRIALS = 1_000_000


_PACKAGE_NAME = re.compile(r"package:([0-9a-f]{12})[0-9a-f]{52}")


def shorten_packages(text: str) -> str:
    """``text`` with every ``package:<sha256>`` shortened to ``package:<first 12 hex>``, for
    tables and messages (JSON keeps the full names)."""
    return _PACKAGE_NAME.sub(r"package:\1", text)


def _check_scenario_name(name: Any) -> None:
    """A study's scenario: a registered name (also an ``ocptune.scenarios`` entry point)
    or ``package:<sha256>``; never a path, which means nothing on another machine."""
    if not isinstance(name, str) or not name:
        raise InvalidStudySpecError(
            f"`scenarios` must be scenario names (strings), but got {name!r}."
        )
    if name.startswith(PACKAGE_PREFIX):
        sha = name[len(PACKAGE_PREFIX) :]
        if len(sha) != 64 or not set(sha) <= _HEX:
            raise InvalidStudySpecError(
                f"`scenarios` names {name!r}, which is not a problem package name: "
                "package:<sha256> takes the package's checksum, 64 lower-case hex digits."
            )
        return
    if name in SCENARIOS:
        return
    if is_package_name(name):
        raise InvalidStudySpecError(
            f"`scenarios` names the problem package path {name!r}, but a study stores no "
            "path of one machine (its workers run elsewhere): publish the package into the "
            "study's storage first and name it package:<sha256>. `ocptune tune --scenarios "
            "PATH` does so, and so does POST /problems."
        )
    raise InvalidStudySpecError(
        f"`scenarios` names {name!r}, which is not a scenario: valid are {sorted(SCENARIOS)}, "
        "or a problem package (package:<sha256>)."
    )


def _installed(name: str) -> bool:
    from ocptune.sim.problems import installed

    return installed(name.split(":", 1)[1]) is not None


def _option_names(name: str) -> Any:
    """The options scenario ``name`` takes; of a problem package read statically (its
    model is not loaded), none if it is not in this machine's cache."""
    if is_package_ref(name):
        return option_names(static_spec(name)) if _installed(name) else ()
    return scenario_options(name) or {}


#: the options of a package's scenario (:meth:`ProblemPackage.scenario`)
_PACKAGE_OPTIONS = ("plant", "duration", "plant_parameters")


def _check_package_options(name: str, options: Mapping[str, Any]) -> None:
    """The options of a package's scenario, checked without loading the package.

    The scenario of a package takes ``plant`` (``"fmu"`` or ``"rk4"``), ``duration`` and
    ``plant_parameters`` (:meth:`ocptune.sim.problems.ProblemPackage.scenario`), a package
    with ``[plant] kind = "model"`` only ``duration``. Where the package is in this
    machine's cache its kind is read from its ``ocptune.toml`` (the static check: no code
    of the package runs, so this is safe in an API process); elsewhere — a worker that has
    not fetched it yet — every option a package may take passes, and the worker checks
    them again when it builds the scenario.
    """
    from ocptune.sim.problems import PLANT_CHOICES, installed, validate_static

    allowed: tuple[str, ...] = _PACKAGE_OPTIONS
    root = installed(name[len(PACKAGE_PREFIX) :])
    if root is not None and validate_static(root).plant.kind != "fmu":
        allowed = ("duration",)  # its plant is the model's RK4: no choice, no FMU
    unknown = sorted(set(options) - set(allowed))
    if unknown:
        raise InvalidScenarioError(
            f"Scenario {name!r} takes no option {', '.join(map(repr, unknown))}; its options: "
            f"{', '.join(sorted(allowed))}."
        )
    plant = options.get("plant", PLANT_CHOICES[0])
    if plant not in PLANT_CHOICES:
        raise InvalidScenarioError(
            f"option `plant` must be one of {', '.join(map(repr, PLANT_CHOICES))}, but got "
            f"{plant!r}."
        )
    duration = options.get("duration")
    if duration is not None and not (
        isinstance(duration, int | float)
        and not isinstance(duration, bool)
        and math.isfinite(duration)
        and duration > 0
    ):
        raise InvalidScenarioError(
            f"option `duration` must be a positive number of seconds, but got {duration!r}."
        )
    params = options.get("plant_parameters")
    if params is not None and not (
        isinstance(params, Mapping) and all(isinstance(k, str) for k in params)
    ):
        raise InvalidScenarioError(
            f"option `plant_parameters` must map FMU parameter names to values, but got {params!r}."
        )


def _check_options(name: str, options: Mapping[str, Any]) -> None:
    """:func:`sim.scenarios.check_options`; a problem package's statically (no model, no
    user Python, no native code: safe in the API process) against its toml and FMU where
    this machine's cache holds it, else against what any package takes (the worker that
    fetches it checks them again when it builds the scenario)."""
    if is_package_ref(name):
        if _installed(name):
            check_options_static(name, options)
        else:
            _check_package_options(name, options)
        return
    check_options(name, options)


@dataclass(frozen=True, kw_only=True)
class StudySpec:
    """Everything a worker needs to evaluate trials of a study.

    Parameters
    ----------
    scenarios : tuple of str
        Scenarios each candidate is simulated on (J1, J2 are means over them, seed eq. 5.1):
        registered names (:data:`sim.scenarios.SCENARIOS`, with the ``ocptune.scenarios``
        entry points) and problem packages by checksum, ``package:<sha256>`` (stored in
        the study's artifact store by :func:`tuner.packages.publish`; each process fetches
        them before it builds the scenarios). A package's path is refused: it means nothing
        on another machine.
    scenario_options : dict
        Options per scenario, ``{scenario: {option: value}}``, e.g.
        ``{"oos_tracking": {"plant": "rk4"}}``; a scenario not named takes its defaults.
        Every scenario must be one of ``scenarios`` and every option one its factory takes
        (:func:`sim.scenarios.scenario_options`); values must be JSON (the spec is stored so).
    sim_time : float or None
        Simulate only the first seconds of each scenario (quick studies).
    space : SearchSpace
        The search space; the default is the seed's (the OOS servicer's). ``ocptune tune``
        and ``POST /studies`` give a new study the bounds of its scenarios instead
        (:func:`tuner.space.derive_space`); do the same when building a spec for other
        scenarios: ``StudySpec(scenarios=s, space=derive_space(s))``.
    method : str
        The transcription searched (LGR-LOC*).
    solver : str
        Solver unless the space samples it.
    max_iter : int
        Solver iterations per MPC step (seed: 15).
    clock : str
        The solve times J1 is made of: ``"cpu"`` (default, less disturbed on shared nodes
        than ``"wall"``), ``"wall"``, or ``"calibrated"``: each solve's CPU time over that
        of a fixed baseline solve run right after it, so that the machine's speed changes
        cancel (the same candidate's J1 spread 6 % over four closed loops instead of 33 %
        on ``"cpu"``, for 1.86x the wall time: ``python bench/decisions.py clock``).
    n_trials : int
        Study-wide budget of evaluated trials (COMPLETE or PRUNED; retries of crashed
        trials do not count).
    seed : int
        TPE sampler seed.
    max_failure_share : float
        A candidate with more fallbacks (solves of the classes ``previous_plan`` and
        ``failed``, :data:`sim.runner.FALLBACK_CLASSES`) than this share of its steps (and
        more than one) is infeasible.
    max_check_violation : float
        A candidate whose plant checks (e.g. field of view [deg]) exceed this is infeasible.
    n1_as_shooting : bool
        Simulate and time an N_l = 1 candidate of ``lgr_loc_star`` as plain ``ms_euler`` on
        its borders (default). Both solve the same NLP optimum, but LGR-LOC*'s FATROP form
        carries an extra end state per interval and is 2.2-2.6× slower (seed 5.3.1, measured
        in bench/); a user deploys the plain form, so that is what J1 should time. False
        reproduces the seed literally. Trials record the form in ``timed_as``.
    stop_early : bool
        End a candidate's closed loop as soon as it is infeasible — one fallback more
        than ``max_failure_share`` allows, or a plant check beyond ``max_check_violation``
        (:class:`sim.runner.StopRule`) — instead of simulating to the end and pruning then
        (default). The verdict and every completed trial are the same either way; the
        pruned trial records where it stopped (``stopped_early``).
    jit : bool or "auto"
        :class:`mpc.SolverOptions` ``jit`` of the baseline and of every candidate (default
        ``"auto"``: compiled NLP functions where the worker finds a C compiler), so both
        sides of J1 are timed the same way; each trial records ``compiled``. A spec stored
        before the field existed reads as False: its trials were timed uncompiled.
    constraints : bool
        Report an infeasible candidate's constraints instead of pruning it
        (:func:`tuner.objective.uses_constraints`): a candidate with more fallbacks than
        ``max_failure_share`` allows or plant checks beyond ``max_check_violation`` is a
        COMPLETE trial with its constraint values (fallback share and check violation over
        their limits, each <= 0 when feasible), which the sampler reads (Optuna's
        ``constraints_func``) to learn where the border of the feasible region lies; the
        report leaves such trials out of the Pareto front. A candidate that gives no
        metrics (the method cannot represent its grid, non-finite results) is PRUNED with
        its reason either way. Default False: infeasible candidates are PRUNED, as in
        every study created before the field existed (bench/README.md "Samplers": on the
        OOS bench the two variants reach the same front within the evaluation's noise).
    short_time : float or None
        Multi-fidelity (:mod:`tuner.fidelity`): simulate each candidate first for this many
        seconds on every scenario (its *short run*, scored against the baseline's first
        ``short_time`` seconds) and go on to the end only if no trial of the study's
        current Pareto front has short-run objectives that, times ``1 + short_margin``,
        dominate the candidate's; otherwise it is PRUNED as dominated. The closed loops
        pause there and go on (:class:`sim.runner.ClosedLoop`), so a kept candidate costs
        what it costs without the rule. Must be shorter than ``sim_time``. Default None:
        every candidate runs to the end (the rule judges a candidate by its first seconds;
        a scenario whose hard part comes late needs a ``short_time`` that reaches it). On
        the OOS bench (30 s, ``short_time`` 10 s) it stopped a third of the candidates,
        none a Pareto trial, in 0.83x the evaluation time (bench/README.md "Samplers").
    short_margin : float
        The margin of the multi-fidelity rule (default 0.05): a front trial's short-run
        objectives are multiplied by ``1 + short_margin`` before they are compared, so a
        candidate within 5 % of the front on its short run goes on.
    """

    scenarios: tuple[str, ...] = ("oos_tracking", "oos_hybrid")
    scenario_options: dict[str, Any] = field(default_factory=dict)
    sim_time: float | None = None
    space: SearchSpace = field(default_factory=SearchSpace)
    method: str = "lgr_loc_star"
    solver: str = "fatrop"
    max_iter: int = 15
    clock: str = "cpu"
    n_trials: int = 600
    seed: int = 0
    max_failure_share: float = 0.02
    max_check_violation: float = 0.5
    n1_as_shooting: bool = True
    stop_early: bool = True
    jit: bool | str = "auto"
    constraints: bool = False
    short_time: float | None = None
    short_margin: float = 0.05

    def __post_init__(self) -> None:
        scenarios = tuple(self.scenarios)
        if not scenarios:
            raise InvalidStudySpecError(
                f"`scenarios` must be non-empty names from {sorted(SCENARIOS)} or problem "
                "packages (package:<sha256>), but got []."
            )
        if len(scenarios) > MAX_SCENARIOS:
            raise InvalidStudySpecError(
                f"`scenarios` may name at most {MAX_SCENARIOS} scenarios, but got {len(scenarios)}."
            )
        for name in scenarios:
            _check_scenario_name(name)
        repeated = sorted({n for n, k in collections.Counter(scenarios).items() if k > 1})
        if repeated:
            raise InvalidStudySpecError(
                f"`scenarios` must name each scenario once, but {repeated} repeat."
            )
        object.__setattr__(self, "scenarios", scenarios)
        get_method(self.method)
        check_solver(self.solver)
        if self.clock not in CLOCKS:
            raise InvalidStudySpecError(f"`clock` must be one of {CLOCKS}, but got {self.clock!r}.")
        if not isinstance(self.n_trials, int) or not 1 <= self.n_trials <= MAX_TRIALS:
            raise InvalidStudySpecError(
                f"`1 <= n_trials <= {MAX_TRIALS}` must hold, but got {self.n_trials=}."
            )
        if self.sim_time is not None and not 0 < self.sim_time < math.inf:
            raise InvalidStudySpecError(
                f"`sim_time` must be a finite number > 0, but got {self.sim_time=}."
            )
        if not 0 <= self.max_failure_share <= 1:
            raise InvalidStudySpecError(
                f"`0 <= max_failure_share <= 1` must hold, but got {self.max_failure_share=}."
            )
        if not self.max_check_violation >= 0:
            raise InvalidStudySpecError(
                "`max_check_violation >= 0` must hold (a limit on the plant checks' "
                f"violation), but got {self.max_check_violation=}."
            )
        if not isinstance(self.max_iter, int) or not 1 <= self.max_iter <= MAX_ITER:
            raise InvalidStudySpecError(
                f"`1 <= max_iter <= {MAX_ITER}` must hold, but got {self.max_iter=}."
            )
        if isinstance(self.seed, bool) or not isinstance(self.seed, int):
            raise InvalidStudySpecError(f"`seed` must be an integer, but got {self.seed!r}.")
        if not 0 <= self.seed < 2**32:
            raise InvalidStudySpecError(
                f"`0 <= seed <= 2**32 - 1` must hold (the sampler's range), but got "
                f"seed={self.seed}."
            )
        if not isinstance(self.n1_as_shooting, bool):
            raise InvalidStudySpecError(
                f"`n1_as_shooting` must be True or False, but got {self.n1_as_shooting!r}."
            )
        if not isinstance(self.stop_early, bool):
            raise InvalidStudySpecError(
                f"`stop_early` must be True or False, but got {self.stop_early!r}."
            )
        if not isinstance(self.constraints, bool):
            raise InvalidStudySpecError(
                f"`constraints` must be True or False, but got {self.constraints!r}."
            )
        if self.short_time is not None:
            if isinstance(self.short_time, bool) or not isinstance(self.short_time, (int, float)):
                raise InvalidStudySpecError(
                    f"`short_time` must be a number of seconds or None, but got "
                    f"{self.short_time!r}."
                )
            if not self.short_time > 0:
                raise InvalidStudySpecError(
                    f"`short_time > 0` must hold, but got {self.short_time=}."
                )
            if self.sim_time is not None and not self.short_time < self.sim_time:
                raise InvalidStudySpecError(
                    "`short_time < sim_time` must hold (the short run is a part of the "
                    f"closed loop), but got short_time={self.short_time}, "
                    f"sim_time={self.sim_time}."
                )
        if (
            isinstance(self.short_margin, bool)
            or not isinstance(self.short_margin, (int, float))
            or not self.short_margin >= 0
        ):
            raise InvalidStudySpecError(
                f"`short_margin >= 0` must hold, but got short_margin={self.short_margin!r}."
            )
        if not (isinstance(self.jit, bool) or self.jit == "auto"):
            raise InvalidStudySpecError(
                f"`jit` must be True, False or 'auto', but got jit={self.jit!r}."
            )
        object.__setattr__(self, "scenario_options", self._checked_options())

    def _checked_options(self) -> dict[str, dict[str, Any]]:
        given = self.scenario_options
        if not isinstance(given, Mapping):
            raise InvalidStudySpecError(
                "`scenario_options` must map scenario names to options, e.g. "
                f"{{'oos_tracking': {{'plant': 'rk4'}}}}, but got {given!r}."
            )
        out: dict[str, dict[str, Any]] = {}
        for name, options in given.items():
            if name not in self.scenarios:
                hint = ""
                if name not in SCENARIOS and any(name in _option_names(s) for s in self.scenarios):
                    hint = (
                        f" {name!r} is an option, and options are given per scenario: "
                        f"{{{self.scenarios[0]!r}: {{{name!r}: ...}}}}."
                    )
                raise InvalidStudySpecError(
                    f"`scenario_options` names {name!r}, which is not a scenario of this study "
                    f"({', '.join(self.scenarios)}).{hint}"
                )
            if not isinstance(options, Mapping):
                raise InvalidStudySpecError(
                    f"`scenario_options[{name!r}]` must map option names to values, but got "
                    f"{options!r}."
                )
            try:
                _check_options(name, options)
            except InvalidScenarioError as exc:
                raise InvalidStudySpecError(f"`scenario_options[{name!r}]`: {exc}") from None
            try:
                json.dumps(dict(options))
            except (TypeError, ValueError) as exc:
                raise InvalidStudySpecError(
                    f"`scenario_options[{name!r}]` must be JSON (the spec is stored so): {exc}."
                ) from None
            out[name] = dict(options)
        return out

    @property
    def options_of(self) -> dict[str, dict[str, Any]]:
        """Options of every scenario of the study (``{}`` for those given none)."""
        return {name: dict(self.scenario_options.get(name, {})) for name in self.scenarios}

    def baseline_config(self) -> ControllerConfig:
        """The seed's baseline (4.1.2): MS Euler on each scenario's uniform baseline grid."""
        return ControllerConfig(
            method="ms_euler", solver="fatrop", max_iter=self.max_iter, jit=self.jit
        )

    def as_dict(self) -> dict[str, Any]:
        return {
            "scenarios": list(self.scenarios),
            "scenario_options": dict(self.scenario_options),
            "sim_time": self.sim_time,
            "space": self.space.as_dict(),
            "method": self.method,
            "solver": self.solver,
            "max_iter": self.max_iter,
            "clock": self.clock,
            "n_trials": self.n_trials,
            "seed": self.seed,
            "max_failure_share": self.max_failure_share,
            "max_check_violation": self.max_check_violation,
            "n1_as_shooting": self.n1_as_shooting,
            "stop_early": self.stop_early,
            "jit": self.jit,
            "constraints": self.constraints,
            "short_time": self.short_time,
            "short_margin": self.short_margin,
        }

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> StudySpec:
        """The spec of :meth:`as_dict` (e.g. stored with a study).

        Unknown keys are refused with their names. A spec stored before ``n1_as_shooting``
        existed was evaluated in LGR-LOC*'s literal form, so it reads as False; one stored
        before ``jit`` existed was timed uncompiled, so it reads as False too (a resumed
        study goes on timing as its baseline was timed); one stored before ``constraints``
        existed pruned its infeasible candidates: False.
        """
        if not isinstance(d, Mapping):
            raise InvalidStudySpecError(f"A study spec must be a mapping, but got {d!r}.")
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise InvalidStudySpecError(
                f"Unknown study spec keys {unknown}; valid keys: {sorted(known)}."
            )
        d = dict(d)
        d.setdefault("n1_as_shooting", False)
        d.setdefault("jit", False)
        d.setdefault("constraints", False)
        if "space" in d:
            d["space"] = SearchSpace.from_dict(d["space"])
        if "scenarios" in d:
            d["scenarios"] = tuple(d["scenarios"])
        return cls(**d)
