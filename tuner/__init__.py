"""ocptune.tuner — the multi-objective Bayesian optimisation over LGR-LOC* (seed ch. 5).

A study (:func:`create_study`) stores its :class:`StudySpec` and the baseline's figures;
workers evaluate candidates of the :class:`SearchSpace` with an :class:`Evaluator` (closed
loops on every scenario); :func:`write_report` runs the seed's analysis workflow and
:func:`validate_trial` re-runs a chosen trial as a plain method.
"""

from ocptune.tuner.errors import (
    AnalysisError,
    InfeasibleCandidate,
    InvalidStudySpecError,
    TunerError,
)
from ocptune.tuner.objective import Evaluation, Evaluator
from ocptune.tuner.report import write_report
from ocptune.tuner.space import Candidate, SearchSpace
from ocptune.tuner.spec import StudySpec
from ocptune.tuner.study import create_study, load_study, make_sampler, study_spec
from ocptune.tuner.validate import format_table, validate_trial

__all__ = [
    "AnalysisError",
    "Candidate",
    "Evaluation",
    "Evaluator",
    "InfeasibleCandidate",
    "InvalidOptionError",
    "InvalidStudySpecError",
    "SearchSpace",
    "StudySpec",
    "TunerError",
    "create_study",
    "format_table",
    "load_study",
    "make_sampler",
    "study_spec",
    "validate_trial",
    "write_report",
]
