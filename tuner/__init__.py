"""ocptune.tuner — the multi-objective Bayesian optimisation over LGR-LOC* (seed ch. 5).

A study (:func:`create_study`) stores its :class:`StudySpec` and the baseline's figures
(measured at creation, or by the first worker that takes it); workers evaluate candidates
of the :class:`SearchSpace` with an :class:`Evaluator` (closed loops on every scenario);
:mod:`tuner.lifecycle` reads a study's state and pauses, resumes, stops or deletes it;
:func:`write_report` runs the seed's analysis workflow, :func:`recommend` picks the
configuration to use and :func:`validate_trial` re-runs a chosen trial as a plain method.
"""

from ocptune.tuner.errors import (
    AnalysisError,
    InfeasibleCandidate,
    InvalidOptionError,
    InvalidStudySpecError,
    InvalidTransitionError,
    StudyBusyError,
    TunerError,
    UnknownStudyError,
)
from ocptune.tuner.lifecycle import (
    STATES,
    DeletedStudy,
    StudyStatus,
    WorkerSeen,
    delete_study,
    list_studies,
    pause_study,
    queue_studies,
    resume_study,
    stop_study,
    study_status,
)
from ocptune.tuner.objective import Evaluation, Evaluator
from ocptune.tuner.report import (
    ParetoFront,
    ParetoTrial,
    Recommendation,
    describe_configuration,
    pareto_front,
    recommend,
    write_report,
)
from ocptune.tuner.space import Candidate, SearchSpace
from ocptune.tuner.spec import StudySpec
from ocptune.tuner.study import (
    configuration_params,
    create_study,
    load_study,
    make_sampler,
    study_spec,
)
from ocptune.tuner.validate import format_table, validate_trial

__all__ = [
    "STATES",
    "AnalysisError",
    "Candidate",
    "DeletedStudy",
    "Evaluation",
    "Evaluator",
    "InfeasibleCandidate",
    "InvalidOptionError",
    "InvalidStudySpecError",
    "InvalidTransitionError",
    "ParetoFront",
    "ParetoTrial",
    "Recommendation",
    "SearchSpace",
    "StudyBusyError",
    "StudySpec",
    "StudyStatus",
    "TunerError",
    "UnknownStudyError",
    "WorkerSeen",
    "configuration_params",
    "create_study",
    "delete_study",
    "describe_configuration",
    "format_table",
    "list_studies",
    "load_study",
    "make_sampler",
    "pareto_front",
    "pause_study",
    "queue_studies",
    "recommend",
    "resume_study",
    "stop_study",
    "study_spec",
    "study_status",
    "validate_trial",
    "write_report",
]
