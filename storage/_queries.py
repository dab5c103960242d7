"""Read-only queries the Optuna storage API has no call for: heartbeat ages, trial counts.

Both read Optuna's own schema (tables ``trials`` and ``trial_heartbeats``, states stored by
name) in one statement each, so a status page or a queue worker that polls many studies
does not load every trial of every study.
"""

from __future__ import annotations

from datetime import datetime

import sqlalchemy
from optuna.storages import RDBStorage

__all__ = ["heartbeat_ages", "trial_counts"]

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


def _naive(value: datetime) -> datetime:
    # PostgreSQL's now() is aware, the heartbeat column naive in the session's zone (Optuna
    # compares them the same way)
    return value.replace(tzinfo=None)
