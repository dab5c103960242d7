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
    "study_version",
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


_VERSION = sqlalchemy.text(
    "SELECT COUNT(*), MAX(t.trial_id), MAX(t.datetime_start), MAX(t.datetime_complete), "
    "SUM(CASE WHEN t.state = 'RUNNING' THEN 1 ELSE 0 END), "
    "SUM(CASE WHEN t.state = 'WAITING' THEN 1 ELSE 0 END), "
    "(SELECT MAX(h.heartbeat) FROM trial_heartbeats h JOIN trials u "
    "ON u.trial_id = h.trial_id WHERE u.study_id = :study_id) "
    "FROM trials t WHERE t.study_id = :study_id"
)
_COMPLETE_IDS = sqlalchemy.text(
    "SELECT trial_id FROM trials WHERE study_id = :study_id AND state = 'COMPLETE'"
)


_STUDY_ID = sqlalchemy.text("SELECT study_id FROM studies WHERE study_name = :name")
_STUDY_ATTRS = sqlalchemy.text(
    "SELECT key, value_json FROM study_user_attributes WHERE study_id = :study_id ORDER BY key"
)


@dataclass(frozen=True)
class StudySnapshot:
    """What proves a kept answer about a study current, read in one connection:
    ``study_id``; ``attrs`` the study's user attrs as stored (key, JSON text) by key;
    ``version`` (:func:`study_version`); ``complete`` the COMPLETE trials' ids if asked."""

    study_id: int
    attrs: tuple[tuple[str, str], ...]
    version: tuple[Any, ...]
    complete: frozenset[int] | None

    def user_attrs(self) -> dict[str, Any]:
        return {k: json.loads(v) for k, v in self.attrs}


def study_snapshot(
    storage: RDBStorage, name: str, *, complete: bool = False
) -> StudySnapshot | None:
    """The :class:`StudySnapshot` of study ``name`` (None: no such study), in one
    connection: a status page's hit then costs one round of small statements instead of
    Optuna's session per call (3-7 ms each on a loaded machine, ``bench/bench_api.py``)."""
    with storage.engine.connect() as conn:
        study_id = conn.execute(_STUDY_ID, {"name": name}).scalar()
        if study_id is None:
            return None
        params = {"study_id": study_id}
        attrs = tuple((str(k), str(v)) for k, v in conn.execute(_STUDY_ATTRS, params))
        row = conn.execute(_VERSION, params).one()
        ids = (
            frozenset(int(i) for (i,) in conn.execute(_COMPLETE_IDS, params)) if complete else None
        )
    version = tuple(str(v) if isinstance(v, datetime) else v for v in row)
    return StudySnapshot(int(study_id), attrs, version, ids)


def study_version(storage: RDBStorage, study_id: int) -> tuple[Any, ...]:
    """A value that changes whenever a trial of the study is created, starts, finishes or
    records a heartbeat (trial count, newest id, latest start and completion, RUNNING and
    WAITING counts, latest heartbeat), in one statement: a cache of what is derived from
    the trials is valid while it is unchanged. Study attrs are not part of it."""
    with storage.engine.connect() as conn:
        row = conn.execute(_VERSION, {"study_id": study_id}).one()
    return tuple(str(v) if isinstance(v, datetime) else v for v in row)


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
