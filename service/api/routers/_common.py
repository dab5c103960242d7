"""What the routers share: a study's id by name (404 if unknown), links, time stamps."""

from __future__ import annotations

from datetime import UTC, datetime
from typing import Any
from urllib.parse import quote

from optuna.storages import RDBStorage

from ocptune.tuner.errors import UnknownStudyError


def study_id(storage: RDBStorage, name: str) -> int:
    """The storage's id of study ``name``; :class:`UnknownStudyError` (404) if none."""
    try:
        return storage.get_study_id_from_name(name)
    except KeyError:
        raise UnknownStudyError(f"No study named {name!r} in this storage.") from None


def study_path(name: str) -> str:
    return f"/studies/{quote(name, safe='')}"


def study_links(name: str) -> dict[str, str]:
    base = study_path(name)
    return {
        "self": base,
        "trials": f"{base}/trials",
        "pareto": f"{base}/pareto",
        "report": f"{base}/report",
        "pause": f"{base}/pause",
        "resume": f"{base}/resume",
        "stop": f"{base}/stop",
    }


def iso(value: datetime | None) -> str | None:
    """ISO 8601 in UTC; Optuna's naive trial times are the writer's local time."""
    if value is None:
        return None
    if value.tzinfo is None:
        value = value.astimezone()  # naive: local time of this process
    return value.astimezone(UTC).isoformat()


def finite(value: Any) -> Any:
    """JSON has no NaN or infinity: those become None, in nested containers too."""
    if isinstance(value, float):
        return value if value == value and abs(value) != float("inf") else None
    if isinstance(value, dict):
        return {str(k): finite(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [finite(v) for v in value]
    return value
