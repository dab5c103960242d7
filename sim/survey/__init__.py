"""The survey: every method x solver of seed chapter 3 over a registered scenario.

The package uses :mod:`ocptune.mpc` and :mod:`ocptune.sim` only (no Optuna, no tuner, no storage).
Its public names are resolved lazily (PEP 562) so that importing the package does not import
CasADi-heavy submodules, and so that a submodule being written does not break the others.
"""

from __future__ import annotations

import importlib
from typing import Any

_EXPORTS: dict[str, str] = {
    "SurveyConfig": "alignment",
    "parse_config": "alignment",
    "SURVEY_METHODS": "alignment",
    "SEED_TABLE_3_3": "alignment",
    "sample_terminal_region": "alignment",
    "discretization_for": "alignment",
    "Alignment": "alignment",
    "align": "alignment",
    "write_alignment": "alignment",
    "SurveyTask": "closed_loop",
    "run_task": "closed_loop",
    "SurveyReport": "run",
    "run_survey": "run",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    """Import the submodule defining ``name`` on first access."""
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(f"{__name__}.{module}"), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))
