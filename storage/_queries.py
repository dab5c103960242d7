"""Read-only queries the Optuna storage API has no call for: heartbeat ages, trial counts,
a study's version and what a status page shows of its trials.

They read Optuna's own schema (tables ``trials``, ``trial_user_attributes`` and
``trial_heartbeats``, states stored by name) in one statement each (or a few, in one
connection), so a status page or a queue worker that polls many studies does not load
every trial of every study.
"""

from __future__ import annotations

import json
from collections import namedtuple
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from datetime import UTC, datetime
from typing import Any

import sqlalchemy
from optuna.storages import RDBStorage
from optuna.storages._rdb import models
from optuna.trial import FrozenTrial

__all__ = [
    "StudySnapshot",
    "TrialSummary",
    "WorkerTrials",
    "complete_trial_ids",
    "heartbeat_ages",
    "load_trials",
    "study_snapshot",
    "trial_counts",
    "trial_rows",
    "trial_summary",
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
# and completion, RUNNING, WAITING and COMPLETE counts, latest heartbeat) and how its
# trials are numbered (distinct numbers, the smallest and the largest: only if asked,
# about a fifth of the statement's time) and the fingerprint of its attrs (their number, the
# last lifecycle transition)
_SNAPSHOT_SQL = (
    "SELECT s.study_id, COUNT(t.trial_id), MAX(t.trial_id), MAX(t.datetime_start), "
    "MAX(t.datetime_complete), "
    "SUM(CASE WHEN t.state = 'RUNNING' THEN 1 ELSE 0 END), "
    "SUM(CASE WHEN t.state = 'WAITING' THEN 1 ELSE 0 END), "
    "SUM(CASE WHEN t.state = 'COMPLETE' THEN 1 ELSE 0 END), "
    "(SELECT MAX(h.heartbeat) FROM trial_heartbeats h JOIN trials u "
    "ON u.trial_id = h.trial_id WHERE u.study_id = s.study_id), "
    "{numbers}, "
    "(SELECT COUNT(*) FROM study_user_attributes a WHERE a.study_id = s.study_id), "
    "(SELECT MAX(a.value_json) FROM study_user_attributes a WHERE a.study_id = s.study_id "
    "AND a.key = :changed) "
    "FROM studies s LEFT JOIN trials t ON t.study_id = s.study_id "
    "WHERE s.study_name = :name GROUP BY s.study_id"
)
_SNAPSHOT = {
    True: sqlalchemy.text(
        _SNAPSHOT_SQL.format(numbers="COUNT(DISTINCT t.number), MIN(t.number), MAX(t.number)")
    ),
    False: sqlalchemy.text(_SNAPSHOT_SQL.format(numbers="NULL, NULL, NULL")),
}
#: the study attr every lifecycle transition sets (tuner.study.STATE_CHANGED_ATTR)
_CHANGED_ATTR = "ocptune_state_changed"


@dataclass(frozen=True)
class StudySnapshot:
    """What proves a kept answer about a study current, read in one statement (and the
    COMPLETE trials' ids in a second, if asked): ``study_id``; ``version`` that of the
    trial count, newest id, latest start and completion, RUNNING, WAITING and COMPLETE
    counts, latest heartbeat, and the distinct, smallest and largest trial numbers; a
    cache of what is derived from the trials is valid while it is unchanged; ``attrs`` a
    fingerprint of the study's user attrs — their number and the time of the last
    lifecycle transition (``ocptune_state_changed``, set with every state change; a
    baseline adds attrs) — not the attrs themselves; ``numbered`` whether the trials are
    numbered 0 … n − 1, each number once (read only if asked; Optuna numbers them so,
    under a lock of the study's row): then the trial at position ``i`` by number is the
    one numbered ``i``."""

    study_id: int
    attrs: tuple[Any, ...]
    version: tuple[Any, ...]
    complete: frozenset[int] | None
    numbered: bool = False

    @property
    def n_trials(self) -> int:
        """How many trials the study has."""
        return int(self.version[0] or 0)


def study_snapshot(
    storage: RDBStorage, name: str, *, complete: bool = False, numbers: bool = False
) -> StudySnapshot | None:
    """The :class:`StudySnapshot` of study ``name`` (None: no such study): a status page's
    hit then costs one statement instead of Optuna's session per call (3-7 ms each on a
    loaded machine, ``bench/bench_api.py``). ``complete``: with the COMPLETE trials' ids;
    ``numbers``: with how the trials are numbered (``numbered``; else False)."""
    with storage.engine.connect() as conn:
        row = conn.execute(_SNAPSHOT[numbers], {"name": name, "changed": _CHANGED_ATTR}).first()
        if row is None:
            return None
        ids = (
            frozenset(conn.execute(_COMPLETE_IDS, {"study_id": row[0]}).scalars().all())
            if complete
            else None
        )
    values = tuple(str(v) if isinstance(v, datetime) else v for v in row[1:])
    version, attrs = values[:11], values[11:]
    n, (distinct, least, largest) = int(version[0] or 0), version[8:11]
    # n distinct integers from 0 to n - 1: each of 0 … n - 1 once
    numbered = numbers and int(distinct or 0) == n and (n == 0 or (least, largest) == (0, n - 1))
    return StudySnapshot(int(row[0]), attrs, version, ids, numbered)


def complete_trial_ids(storage: RDBStorage, study_id: int) -> frozenset[int]:
    """The ids of the study's COMPLETE trials (which Optuna never changes again)."""
    with storage.engine.connect() as conn:
        return frozenset(conn.execute(_COMPLETE_IDS, {"study_id": study_id}).scalars().all())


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
    return [
        (int(trial_id), int(number), str(state), _utc(start), _utc(complete), _worker_name(w))
        for trial_id, number, state, start, complete, w in rows
    ]


_BY_STATE = sqlalchemy.text(
    "SELECT state, COUNT(*), MIN(datetime_start), MAX(datetime_start), MAX(datetime_complete) "
    "FROM trials WHERE study_id = :study_id GROUP BY state"
).columns(
    sqlalchemy.column("state", sqlalchemy.String),
    sqlalchemy.column("n", sqlalchemy.Integer),
    sqlalchemy.column("first_start", sqlalchemy.DateTime),
    sqlalchemy.column("last_start", sqlalchemy.DateTime),
    sqlalchemy.column("last_complete", sqlalchemy.DateTime),
)
# per `worker` attr (NULL: trials without one): trials, latest heartbeat (one row per trial)
_BY_WORKER = sqlalchemy.text(
    "SELECT a.value_json, COUNT(t.trial_id), MAX(h.heartbeat) FROM trials t "
    "LEFT JOIN trial_user_attributes a ON a.trial_id = t.trial_id AND a.key = 'worker' "
    "LEFT JOIN trial_heartbeats h ON h.trial_id = t.trial_id "
    "WHERE t.study_id = :study_id GROUP BY a.value_json"
).columns(
    sqlalchemy.column("worker", sqlalchemy.String),
    sqlalchemy.column("n", sqlalchemy.Integer),
    sqlalchemy.column("heartbeat", sqlalchemy.DateTime),
)
_RUNNING_BY_WORKER = sqlalchemy.text(
    "SELECT t.number, a.value_json FROM trials t JOIN trial_user_attributes a "
    "ON a.trial_id = t.trial_id AND a.key = 'worker' "
    "WHERE t.study_id = :study_id AND t.state = 'RUNNING'"
).columns(
    sqlalchemy.column("number", sqlalchemy.Integer),
    sqlalchemy.column("worker", sqlalchemy.String),
)


@dataclass(frozen=True)
class WorkerTrials:
    """A worker's trials in a study (:class:`TrialSummary`): how many it took, the age of
    its latest heartbeat on any of them [s] (None: none recorded) and the numbers of those
    RUNNING, ascending."""

    trials: int
    heartbeat_age: float | None
    running: tuple[int, ...]


@dataclass(frozen=True)
class TrialSummary:
    """What a status page shows of a study's trials (:func:`trial_summary`).

    ``counts`` trials by state name (``"COMPLETE"``, ``"RUNNING"``, ...; states without
    trials left out); ``first_start``, ``last_start``, ``last_complete`` the earliest and
    latest start and the latest completion (aware UTC datetimes, as :func:`trial_rows`,
    None without any); ``heartbeat_age`` the age of the study's latest heartbeat [s] on
    the database's clock (None: none recorded); ``workers`` by ``worker`` attr
    (``host:pid``).
    """

    counts: dict[str, int]
    first_start: datetime | None
    last_start: datetime | None
    last_complete: datetime | None
    heartbeat_age: float | None
    workers: dict[str, WorkerTrials]


def trial_summary(storage: RDBStorage, study_id: int) -> TrialSummary:
    """The :class:`TrialSummary` of a study: the database aggregates its trials (by state,
    by worker) and returns the RUNNING ones only, so its cost in this process does not grow
    with the study (a status page built from :func:`trial_rows` and
    :func:`heartbeat_ages` spent 20-25 ms of Python on 1,000 trials,
    ``bench/bench_api.py``). Ages are taken as :func:`heartbeat_ages` takes them."""
    params = {"study_id": study_id}
    with storage.engine.connect() as conn:
        now = _naive(conn.execute(sqlalchemy.select(sqlalchemy.func.now())).scalar_one())
        by_state = conn.execute(_BY_STATE, params).all()
        by_worker = conn.execute(_BY_WORKER, params).all()
        running = conn.execute(_RUNNING_BY_WORKER, params).all()
    counts = {str(state): int(n) for state, n, *_ in by_state}
    firsts = [_utc(r[2]) for r in by_state]
    lasts = [_utc(r[3]) for r in by_state]
    completes = [_utc(r[4]) for r in by_state]
    taken: dict[str, int] = {}
    beats: dict[str, datetime] = {}
    latest: datetime | None = None
    for raw, n, beat in by_worker:
        beat = None if beat is None else _naive(beat)
        if beat is not None and (latest is None or beat > latest):
            latest = beat
        name = _worker_name(raw)
        if name is None:
            continue
        taken[name] = taken.get(name, 0) + int(n)
        if beat is not None and (name not in beats or beat > beats[name]):
            beats[name] = beat
    numbers: dict[str, list[int]] = {}
    for number, raw in running:
        name = _worker_name(raw)
        if name is not None:
            numbers.setdefault(name, []).append(int(number))
    return TrialSummary(
        counts=counts,
        first_start=min((v for v in firsts if v is not None), default=None),
        last_start=max((v for v in lasts if v is not None), default=None),
        last_complete=max((v for v in completes if v is not None), default=None),
        heartbeat_age=None if latest is None else (now - latest).total_seconds(),
        workers={
            name: WorkerTrials(
                trials=n,
                heartbeat_age=(now - beats[name]).total_seconds() if name in beats else None,
                running=tuple(sorted(numbers.get(name, ()))),
            )
            for name, n in taken.items()
        },
    )


def _worker_name(raw: str | None) -> str | None:
    """A ``worker`` attr's stored JSON as the name it holds (None: none, or not a string)."""
    if raw is None:
        return None
    try:
        name = json.loads(raw)
    except ValueError:
        return None
    return name if isinstance(name, str) else None


#: ids per IN (...) of `load_trials` (SQLite takes at most 32,766 parameters)
_CHUNK = 500


@dataclass
class _Loaded:
    """A trial's rows, shaped as the ``TrialModel`` that Optuna builds a ``FrozenTrial``
    from (``RDBStorage._build_frozen_trial_from_trial_model``)."""

    trial_id: int
    number: int
    state: Any
    datetime_start: datetime | None
    datetime_complete: datetime | None
    params: list[Any] = field(default_factory=list)
    values: list[Any] = field(default_factory=list)
    user_attributes: list[Any] = field(default_factory=list)
    system_attributes: list[Any] = field(default_factory=list)
    intermediate_values: list[Any] = field(default_factory=list)


def load_trials(storage: RDBStorage, study_id: int, trial_ids: Iterable[int]) -> list[FrozenTrial]:
    """The study's trials of ``trial_ids`` (those that exist), by trial id, as Optuna reads
    them (``RDBStorage._get_trials``, whose own conversion builds them), in two statements
    on one connection without the ORM: the trials' rows, and their params, values,
    intermediate values and both kinds of attrs as one ``UNION ALL`` (each kind's columns
    in the same five slots). A page's two running trials on PostgreSQL, old and new
    interleaved in one process: 4.3-6.2 ms in the five statements of one per table before,
    1.6-2.5 ms now (100 trials about 30 ms either way: Optuna's FrozenTrial building);
    Optuna's session with its eager loads took three times the five statements
    (``bench/bench_api.py``, bench/README.md "HTTP API")."""
    ids = sorted(set(trial_ids))
    out: dict[int, _Loaded] = {}
    with storage.engine.connect() as conn:
        for k in range(0, len(ids), _CHUNK):
            chunk = ids[k : k + _CHUNK]
            for row in conn.execute(_TRIAL_ROWS, {"study_id": study_id, "ids": chunk}):
                out[row.trial_id] = _Loaded(*row)
            found = [i for i in chunk if i in out]
            if not found:
                continue
            for row in conn.execute(_RELATED_ROWS, {"ids": found}):
                kind, make = _RELATED[row.kind]
                getattr(out[row.trial_id], kind).append(make(row))
    return [
        storage._build_frozen_trial_from_trial_model(out[i])  # type: ignore[arg-type]
        for i in ids
        if i in out
    ]


# what `_build_frozen_trial_from_trial_model` reads of each related row
_Param = namedtuple("_Param", "param_id param_name param_value distribution_json")
_Value = namedtuple("_Value", "objective value value_type")
_Intermediate = namedtuple("_Intermediate", "step intermediate_value intermediate_value_type")
_Attr = namedtuple("_Attr", "key value_json")
_VALUE_TYPE: Any = models.TrialValueModel.TrialValueType
_INTERMEDIATE_TYPE: Any = models.TrialIntermediateValueModel.TrialIntermediateValueType

#: kind code -> (_Loaded's list, the row's object from the union's slots n, key, x, text)
_RELATED: dict[int, tuple[str, Callable[[Any], Any]]] = {
    0: ("params", lambda r: _Param(r.n, r.key, r.x, r.text)),
    1: ("values", lambda r: _Value(r.n, r.x, _VALUE_TYPE[r.text])),
    2: ("intermediate_values", lambda r: _Intermediate(r.n, r.x, _INTERMEDIATE_TYPE[r.text])),
    3: ("user_attributes", lambda r: _Attr(r.key, r.text)),
    4: ("system_attributes", lambda r: _Attr(r.key, r.text)),
}


def _related() -> Any:
    """One statement for the related rows of the trials ``:ids`` (an expanding parameter):
    ``(trial_id, kind, n, key, x, text)`` with ``kind`` a key of :data:`_RELATED` (the enums
    as their names, as SQLAlchemy stores them). Built once: building and keying it took a
    fifth of a call's time."""
    ids: Any = sqlalchemy.bindparam("ids", expanding=True)
    int_null = sqlalchemy.cast(sqlalchemy.null(), sqlalchemy.Integer)
    str_null = sqlalchemy.cast(sqlalchemy.null(), sqlalchemy.String)
    float_null = sqlalchemy.cast(sqlalchemy.null(), sqlalchemy.Float)
    p = models.TrialParamModel.__table__.c
    v = models.TrialValueModel.__table__.c
    i = models.TrialIntermediateValueModel.__table__.c
    u = models.TrialUserAttributeModel.__table__.c
    a = models.TrialSystemAttributeModel.__table__.c

    def text(column: Any) -> Any:
        return sqlalchemy.cast(column, sqlalchemy.String)

    parts = [
        (p.trial_id, 0, p.param_id, p.param_name, p.param_value, p.distribution_json),
        (v.trial_id, 1, v.objective, str_null, v.value, text(v.value_type)),
        (i.trial_id, 2, i.step, str_null, i.intermediate_value, text(i.intermediate_value_type)),
        (u.trial_id, 3, int_null, u.key, float_null, u.value_json),
        (a.trial_id, 4, int_null, a.key, float_null, a.value_json),
    ]
    return sqlalchemy.union_all(
        *(
            sqlalchemy.select(
                trial_id.label("trial_id"),
                sqlalchemy.literal(kind, sqlalchemy.Integer).label("kind"),
                n.label("n"),
                key.label("key"),
                x.label("x"),
                txt.label("text"),
            ).where(trial_id.in_(ids))
            for trial_id, kind, n, key, x, txt in parts
        )
    )


_T = models.TrialModel.__table__.c
_TRIAL_ROWS = sqlalchemy.select(
    _T.trial_id, _T.number, _T.state, _T.datetime_start, _T.datetime_complete
).where(
    _T.study_id == sqlalchemy.bindparam("study_id"),
    _T.trial_id.in_(sqlalchemy.bindparam("ids", expanding=True)),
)
_RELATED_ROWS = _related()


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
