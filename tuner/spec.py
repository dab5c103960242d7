"""The study specification: what a study optimises, stored with the study as JSON."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from mpc import check_solver, get_method
from sim.scenario import ControllerConfig
from sim.scenarios import SCENARIOS
from tuner.errors import InvalidStudySpecError
from tuner.space import SearchSpace

__all__ = ["StudySpec"]

CLOCKS = ("cpu", "wall")


@dataclass(frozen=True, kw_only=True)
class StudySpec:
    """Everything a worker needs to evaluate trials of a study.

    Parameters
    ----------
    scenarios : tuple of str
        Scenarios each candidate is simulated on (J1, J2 are means over them, seed eq. 5.1).
    scenario_options : dict
        Options passed to every scenario factory that takes them (e.g. ``{"plant": "fmu"}``).
    sim_time : float or None
        Simulate only the first seconds of each scenario (quick studies).
    space : SearchSpace
        The search space.
    method : str
        The transcription searched (LGR-LOC*).
    solver : str
        Solver unless the space samples it.
    max_iter : int
        Solver iterations per MPC step (seed: 15).
    clock : str
        ``"cpu"`` (default, less disturbed on shared nodes) or ``"wall"`` solve times for J1.
    n_trials : int
        Study-wide budget of evaluated trials (COMPLETE or PRUNED; retries of crashed
        trials do not count).
    seed : int
        TPE sampler seed.
    max_failure_share : float
        A candidate with more failed solves than this share of its steps (and more than
        one) is infeasible.
    max_check_violation : float
        A candidate whose plant checks (e.g. field of view [deg]) exceed this is infeasible.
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

    def __post_init__(self) -> None:
        scenarios = tuple(self.scenarios)
        unknown = [s for s in scenarios if s not in SCENARIOS]
        if not scenarios or unknown:
            raise InvalidStudySpecError(
                f"`scenarios` must be non-empty names from {sorted(SCENARIOS)}, but got "
                f"{list(scenarios)}."
            )
        object.__setattr__(self, "scenarios", scenarios)
        get_method(self.method)
        check_solver(self.solver)
        if self.clock not in CLOCKS:
            raise InvalidStudySpecError(f"`clock` must be one of {CLOCKS}, but got {self.clock!r}.")
        if not isinstance(self.n_trials, int) or self.n_trials < 1:
            raise InvalidStudySpecError(f"`n_trials >= 1` must hold, but got {self.n_trials=}.")
        if self.sim_time is not None and not self.sim_time > 0:
            raise InvalidStudySpecError(f"`sim_time > 0` must hold, but got {self.sim_time=}.")
        if not 0 <= self.max_failure_share <= 1:
            raise InvalidStudySpecError(
                f"`0 <= max_failure_share <= 1` must hold, but got {self.max_failure_share=}."
            )
        if not isinstance(self.max_iter, int) or self.max_iter < 1:
            raise InvalidStudySpecError(f"`max_iter >= 1` must hold, but got {self.max_iter=}.")

    def baseline_config(self) -> ControllerConfig:
        """The seed's baseline (4.1.2): MS Euler on each scenario's uniform baseline grid."""
        return ControllerConfig(method="ms_euler", solver="fatrop", max_iter=self.max_iter)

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
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> StudySpec:
        d = dict(d)
        d["space"] = SearchSpace.from_dict(d["space"])
        d["scenarios"] = tuple(d["scenarios"])
        return cls(**d)
