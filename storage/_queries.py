"""Read-only queries the Optuna storage API has no call for: heartbeat ages, trial counts.

Both read Optuna's own schema (tables ``trials`` and ``trial_heartbeats``, states stored by
name) in one statement each, so a status page or a queue worker that polls many studies
does not load every trial of every study.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from datetime import UTC, datetime
from typing import Any

import sqlalchemy
from optuna.storages import RDBStorage

__all__ = [
    "StudySnapshot",
    "complete_trial_ids",
    "heartbeat_ages",
    "study_snapshot",
    "trial_counts",
    "trial_rows",
]

_HEARTBEATS = sqlalchemy.text(
    "SELECT h.trial_id, h.heartbeat FROM trial_heartbeats h "
    "JOIN trials t ON t.trial_id = h.trial_id WHERE t.study_id = :study_id"
).columns(
    sqlalchemy.column("trial_id", sqlalchemy.Integer),
    sqlalchemy.column("heartbeat", sqlalchemy.DateTime),
)
_COUNTS = sqlalchemy.text(
    "SELECT study_id, state, COUNT(*) FROM trials GROUP BY study_id, state"
).columns(
    sqlalchemy.column("study_id", sqlalchemy.Integer),
    sqlalchemy.column("state", sqlalchemy.String),
    sqlalchemy.column("n", sqlalchemy.Integer),
)


_ROWS = sqlalchemy.text(
    "SELECT t.trial_id, t.number, t.state, t.datetime_start, t.datetime_complete, a.value_json "
    "FROM trials t LEFT JOIN trial_user_attributes a "
    "ON a.trial_id = t.trial_id AND a.key = 'worker' "
    "WHERE t.study_id = :study_id ORDER BY t.number"
).columns(
    sqlalchemy.column("trial_id", sqlalchemy.Integer),
    sqlalchemy.column("number", sqlalchemy.Integer),
    sqlalchemy.column("state", sqlalchemy.String),
    sqlalchemy.column("datetime_start", sqlalchemy.DateTime),
    sqlalchemy.column("datetime_complete", sqlalchemy.DateTime),
    sqlalchemy.column("worker", sqlalchemy.String),
)


_COMPLETE_IDS = sqlalchemy.text(
    "SELECT trial_id FROM trials WHERE study_id = :study_id AND state = 'COMPLETE'"
)


# the study's id by name and its version: a value that changes whenever a trial of it is
# created, starts, finishes or records a heartbeat (trial count, newest id, latest start
# and completion, RUNNING, WAITING and COMPLETE counts, latest heartbeat), and the
# fingerprint of its attrs (their number, the last lifecycle transition)
_SNAPSHOT = sqlalchemy.text(
    "SELECT s.study_id, COUNT(t.trial_id), MAX(t.trial_id), MAX(t.datetime_start), "
    "MAX(t.datetime_complete), "
    "SUM(CASE WHEN t.state = 'RUNNING' THEN 1 ELSE 0 END), "
    "SUM(CASE WHEN t.state = 'WAITING' THEN 1 ELSE 0 END), "
    "SUM(CASE WHEN t.state = 'COMPLETE' THEN 1 ELSE 0 END), "
    "(SELECT MAX(h.heartbeat) FROM trial_heartbeats h JOIN trials u "
    "ON u.trial_id = h.trial_id WHERE u.study_id = s.study_id), "
    "(SELECT COUNT(*) FROM study_user_attributes a WHERE a.study_id = s.study_id), "
    "(SELECT MAX(a.value_json) FROM study_user_attributes a WHERE a.study_id = s.study_id "
    "AND a.key = :changed) "
    "FROM studies s LEFT JOIN trials t ON t.study_id = s.study_id "
    "WHERE s.study_name = :name GROUP BY s.study_id"
)
#: the study attr every lifecycle transition sets (tuner.study.STATE_CHANGED_ATTR)
_CHANGED_ATTR = "ocptune_state_changed"


@dataclass(frozen=True)
class StudySnapshot:
    """What proves a kept answer about a study current, read in one statement (and the
    COMPLETE trials' ids in a second, if asked): ``study_id``; ``version`` that of
    the trial count, newest id, latest start and completion, RUNNING, WAITING and COMPLETE
    counts and latest heartbeat; a cache of what is derived from the trials is valid while
    it is unchanged; ``attrs`` a fingerprint of the study's user attrs — their number
    and the time of the last lifecycle transition (``ocptune_state_changed``, set with
    every state change; a baseline adds attrs) — not the attrs themselves."""

    study_id: int
    attrs: tuple[Any, ...]
    version: tuple[Any, ...]
    complete: frozenset[int] | None


def study_snapshot(
    storage: RDBStorage, name: str, *, complete: bool = False
) -> StudySnapshot | None:
    """The :class:`StudySnapshot` of study ``name`` (None: no such study): a status page's
    hit then costs one statement instead of Optuna's session per call (3-7 ms each on a
    loaded machine, ``bench/bench_api.py``)."""
    with storage.engine.connect() as conn:
        row = conn.execute(_SNAPSHOT, {"name": name, "changed": _CHANGED_ATTR}).first()
        if row is None:
            return None
        ids = (
            frozenset(int(i) for (i,) in conn.execute(_COMPLETE_IDS, {"study_id": row[0]}))
            if complete
            else None
        )
    values = tuple(str(v) if isinstance(v, datetime) else v for v in row[1:])
    return StudySnapshot(int(row[0]), values[-2:], values[:-2], ids)


def complete_trial_ids(storage: RDBStorage, study_id: int) -> frozenset[int]:
    """The ids of the study's COMPLETE trials (which Optuna never changes again)."""
    with storage.engine.connect() as conn:
        return frozenset(int(i) for (i,) in conn.execute(_COMPLETE_IDS, {"study_id": study_id}))


def trial_rows(
    storage: RDBStorage, study_id: int
) -> list[tuple[int, int, str, datetime | None, datetime | None, str | None]]:
    """Every trial of a study as ``(trial_id, number, state name, start, complete,
    worker)``, by number, in one statement: what a status page needs of 1,000 trials,
    without loading their params and attrs (Optuna's ``get_all_trials`` read a 1,000-trial
    study in 0.7-1.3 s, ``bench/bench_api.py``).

    Times are aware UTC datetimes (Optuna stores naive UTC); ``worker`` is the trial's
    ``worker`` user attr (``host:pid``) or None.
    """
    with storage.engine.connect() as conn:
        rows = conn.execute(_ROWS, {"study_id": study_id}).all()
    out = []
    for trial_id, number, state, start, complete, worker in rows:
        try:
            name = json.loads(worker) if worker is not None else None
        except ValueError:
            name = None
        out.append(
            (
                int(trial_id),
                int(number),
                str(state),
                _utc(start),
                _utc(complete),
                name if isinstance(name, str) else None,
            )
        )
    return out


def heartbeat_ages(storage: RDBStorage, study_id: int) -> dict[int, float]:
    """Seconds since each trial's last heartbeat [s], by trial id (trials that have one).

    Ages are taken on the database's clock, as Optuna's stale rule takes them (heartbeats
    are the server's ``now()``), so the clocks of the machines do not enter. A finished
    trial keeps its last heartbeat: its age is about the time since it finished.
    """
    with storage.engine.connect() as conn:
        now = conn.execute(sqlalchemy.select(sqlalchemy.func.now())).scalar_one()
        rows = conn.execute(_HEARTBEATS, {"study_id": study_id}).all()
    now = _naive(now)
    return {int(trial_id): (now - _naive(beat)).total_seconds() for trial_id, beat in rows}


def trial_counts(storage: RDBStorage) -> dict[int, dict[str, int]]:
    """Trials per state name (``"COMPLETE"``, ``"RUNNING"``, ...) of every study, by study id."""
    out: dict[int, dict[str, int]] = {}
    with storage.engine.connect() as conn:
        for study_id, state, n in conn.execute(_COUNTS):
            out.setdefault(int(study_id), {})[str(state)] = int(n)
    return out


def _utc(value: datetime | None) -> datetime | None:
    return None if value is None else value.replace(tzinfo=UTC)


def _naive(value: datetime) -> datetime:
    # PostgreSQL's now() is aware, the heartbeat column naive in the session's zone (Optuna
    # compares them the same way)
    return value.replace(tzinfo=None)
