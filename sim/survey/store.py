"""Where a survey keeps its results in its directory, so an interrupted survey resumes.

Layout of ``DIR`` (one sub-directory per scenario)::

    DIR/<scenario>/alignment.json              the open-loop alignment of every configuration
    DIR/<scenario>/alignment.csv, .md          written by ``write_alignment``
    DIR/<scenario>/tasks/<config>_<method>_<solver>.json   one closed-loop task each

Every file is written atomically (a temporary file in the same directory, then
``os.replace``), so an interrupted write leaves the old file or none, never half of one. A
task record that is missing, unreadable, of another format or of another task definition
(other initial states, grid, simulated time) counts as not done and is computed again, as
does one whose process died and one that timed out under a shorter limit than this
survey's.
"""

from __future__ import annotations

import json
import logging
import os
import tempfile
from collections.abc import Mapping, Sequence
from dataclasses import fields
from pathlib import Path
from typing import Any

from ocptune.sim.survey.closed_loop import (
    RECORD_FORMAT,
    SurveyTask,
    disc_from_dict,
    disc_to_dict,
)

__all__ = [
    "alignment_from_dict",
    "alignment_path",
    "alignment_to_dict",
    "load_alignment",
    "load_task",
    "save_alignment",
    "save_task",
    "scenario_dir",
    "task_path",
    "write_json_atomic",
]

logger = logging.getLogger(__name__)


def write_json_atomic(path: Path, data: Any) -> None:
    """Write ``data`` as JSON to ``path`` through a temporary file and ``os.replace``."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as fh:
            json.dump(data, fh, indent=1, allow_nan=True)
            fh.write("\n")
        os.chmod(tmp, 0o644)  # mkstemp's 0600 would hide the results from the user's group
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def _read_json(path: Path) -> Any | None:
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        return None
    except (OSError, ValueError) as exc:
        logger.warning("%s is unreadable (%s): computed again", path, exc)
        return None


def scenario_dir(out: Path, scenario: str) -> Path:
    return Path(out) / scenario


def task_path(out: Path, task: SurveyTask) -> Path:
    return scenario_dir(out, task.scenario) / "tasks" / f"{task.key}.json"


def save_task(out: Path, task: SurveyTask, record: Mapping[str, Any]) -> Path:
    path = task_path(out, task)
    write_json_atomic(path, dict(record))
    return path


def load_task(
    out: Path, task: SurveyTask, *, timeout: float | None = None
) -> dict[str, Any] | None:
    """The stored record of ``task``, or None when it must be computed (module docstring).

    A task that timed out is computed again when ``timeout`` (this survey's limit, None:
    none) is longer than the one it hit; a task whose process died, always.
    """
    path = task_path(out, task)
    data = _read_json(path)
    if data is None:
        return None
    if not isinstance(data, dict) or data.get("format") != RECORD_FORMAT:
        logger.warning("%s is not a task record of format %d: computed again", path, RECORD_FORMAT)
        return None
    stored = data.get("task")
    if not isinstance(stored, dict):
        logger.warning("%s has no task definition: computed again", path)
        return None
    stored = {k: v for k, v in stored.items() if k != "jit"}
    if json.dumps(stored, sort_keys=True) != json.dumps(task.identity(), sort_keys=True):
        logger.warning("%s was computed for another task definition: computed again", path)
        return None
    if "ok" not in data or (data["ok"] and "warm_solve_s" not in data):
        logger.warning("%s is incomplete: computed again", path)
        return None
    if data.get("crashed"):
        logger.info("%s: its process died (%s): computed again", path, data.get("error"))
        return None
    if data.get("timed_out"):
        before = data.get("timeout_s")
        if timeout is None or (isinstance(before, (int, float)) and timeout > before):
            logger.info(
                "%s timed out after %s s before: computed again with %s",
                path,
                before,
                "no limit" if timeout is None else f"a limit of {timeout:g} s",
            )
            return None
    return data


# ---- alignment ---------------------------------------------------------------------------


def alignment_path(out: Path, scenario: str) -> Path:
    return scenario_dir(out, scenario) / "alignment.json"


def alignment_to_dict(row: Any) -> dict[str, Any]:
    """An :class:`~ocptune.sim.survey.alignment.Alignment` as JSON-ready fields."""
    out: dict[str, Any] = {}
    for f in fields(row):
        value = getattr(row, f.name)
        if f.name == "discretization":
            value = disc_to_dict(value)
        elif hasattr(value, "item"):  # numpy scalars
            value = value.item()
        out[f.name] = value
    return out


def alignment_from_dict(data: Mapping[str, Any]) -> Any:
    from ocptune.sim.survey.alignment import Alignment

    kwargs = {f.name: data[f.name] for f in fields(Alignment) if f.name in data}
    kwargs["discretization"] = disc_from_dict(data["discretization"])
    return Alignment(**kwargs)


def load_alignment(out: Path, scenario: str, key: str) -> list[Any] | None:
    """The stored alignment rows of ``key`` (a configuration code and what it was computed
    with, see :func:`ocptune.sim.survey.run.alignment_key`), or None."""
    data = _read_json(alignment_path(out, scenario))
    if not isinstance(data, dict) or key not in data:
        return None
    try:
        return [alignment_from_dict(r) for r in data[key]]
    except (KeyError, TypeError, ValueError) as exc:
        logger.warning("the stored alignment %s is unusable (%s): computed again", key, exc)
        return None


def save_alignment(out: Path, scenario: str, key: str, rows: Sequence[Any]) -> Path:
    """Add (or replace) the rows of ``key`` in the scenario's ``alignment.json``."""
    path = alignment_path(out, scenario)
    data = _read_json(path)
    if not isinstance(data, dict):
        data = {}
    data[key] = [alignment_to_dict(r) for r in rows]
    write_json_atomic(path, data)
    return path
