"""A study's lifecycle: its state, pausing, resuming, stopping, deleting; the workers' queue.

What an HTTP API (which never simulates) and the workers (which do) share. Importing it
has no side effects; every function takes a storage (a URL, or an ``RDBStorage`` of
:func:`storage.make_storage`) and a study name, reads or writes only the storage (nothing
is simulated), and returns plain frozen dataclasses with ``as_dict()`` (JSON-ready).

States (:data:`STATES`) — three are stored in the study's ``ocptune_state`` user attr, two
are derived from what the study holds:

============  ======================================================================
``waiting``   derived: no baseline yet; the first worker that takes the study measures it
``running``   stored: workers claim trials until the budget is met
``paused``    stored: no new trial starts (running ones finish); :func:`resume_study`
``stopped``   stored, final: nothing is claimed again; WAITING retries stay, running
              trials finish
``done``      derived: COMPLETE + PRUNED >= the budget ``n_trials``
============  ======================================================================

Precedence when several hold: ``stopped``, ``done``, ``paused``, ``waiting``, ``running``
(:func:`study_state`). Transitions:

==========  ======================================  ====================================
action      from                                    to
==========  ======================================  ====================================
pause       ``running``, ``waiting``                ``paused``
resume      ``paused``                              ``running`` (``waiting`` until a
                                                    worker measured the baseline)
stop        ``running``, ``waiting``, ``paused``    ``stopped``
==========  ======================================  ====================================

A ``done`` or ``stopped`` study takes no transition; any other transition raises
:class:`~tuner.errors.InvalidTransitionError` naming the current state. A transition is
made under the study's budget lock (:func:`storage.budget_lock`), the lock a worker holds
while it reads the state and claims a trial: once :func:`pause_study` returns, no trial of
the study starts until it is resumed. A worker holds the lock only for a claim
(milliseconds) or while it measures a waiting study's baseline (one closed loop per
scenario): ``lock_timeout`` bounds the wait (:class:`~storage.errors.LockTimeoutError`).
"""

from __future__ import annotations

import logging
import re
from collections.abc import Iterable, Mapping
from dataclasses import asdict, dataclass, field
from datetime import UTC, datetime, timedelta
from pathlib import Path
from typing import Any

from optuna.storages import RDBStorage
from optuna.trial import FrozenTrial, TrialState

from ocptune.storage import (
    TrialSummary,
    budget_lock,
    default_artifact_dir,
    make_storage,
    trial_counts,
    trial_summary,
)
from ocptune.tuner.errors import (
    InvalidStudySpecError,
    InvalidTransitionError,
    StudyBusyError,
    UnknownStudyError,
)
from ocptune.tuner.study import (
    BASELINE_ATTR,
    BASELINE_BY_ATTR,
    BASELINE_BY_WORKER,
    CREATED_ATTR,
    PERIOD_ATTR,
    SPEC_ATTR,
    STATE_ATTR,
    STATE_CHANGED_ATTR,
    now_iso,
    spec_from_attrs,
    stored_state,
)

__all__ = [
    "STATES",
    "DeletedStudy",
    "StudyStatus",
    "WorkerSeen",
    "delete_study",
    "list_studies",
    "pause_study",
    "queue_studies",
    "resume_study",
    "stop_study",
    "study_state",
    "study_status",
]

logger = logging.getLogger(__name__)

#: every state a study can be in, in the order of its life
STATES = ("waiting", "running", "paused", "stopped", "done")
#: the keys of :attr:`StudyStatus.counts`
COUNT_KEYS = ("complete", "pruned", "running", "waiting", "failed")
_DEFAULT_LOCK_TIMEOUT_S = 30.0
_MESSAGES = {
    "waiting": "waiting for a worker (it measures the baseline first)",
    "running": "running",
    "paused": "paused: no new trial starts until it is resumed",
    "stopped": "stopped: no trial starts again",
    "done": "done: the budget is met",
}
# a worker's artifact ids are Optuna's uuid4 strings; anything else is not removed
_ARTIFACT_ID = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]*")


@dataclass(frozen=True, kw_only=True)
class WorkerSeen:
    """A worker that recorded a heartbeat for a trial of the study lately.

    ``name`` is its ``host:pid`` (the trials' ``worker`` attr); ``seconds_ago`` the age of
    its latest heartbeat on the database's clock [s] and ``last_seen`` that moment (ISO
    8601, UTC, on this process's clock); ``running`` the numbers of its RUNNING trials;
    ``trials`` how many trials of the study it took in all.
    """

    name: str
    last_seen: str
    seconds_ago: float
    running: tuple[int, ...]
    trials: int

    def as_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["running"] = list(self.running)
        return d


@dataclass(frozen=True, kw_only=True)
class StudyStatus:
    """What a study is and holds, for a status page.

    Attributes
    ----------
    name : str
    state : str
        One of :data:`STATES`; ``message`` says it in words.
    counts : dict of str to int
        Trials by state: ``complete``, ``pruned``, ``running``, ``waiting``, ``failed``.
        ``complete + pruned`` never exceeds ``budget`` (workers claim under the budget
        lock; failed trials are replaced, not counted).
    budget : int
        ``n_trials`` of the spec; ``done = complete + pruned``.
    baseline : dict or None
        Per scenario the baseline's figures (:func:`tuner.objective.baseline_figures`:
        ``closed_loop_cost``, ``solve_cpu_time_q95_s`` [s], ``loop_time_s`` [s], ...);
        None while ``waiting``. ``baseline_by``: who measured it (``host:pid``).
    control_period : float or None
        Δt of the scenarios [s].
    spec : dict
        ``StudySpec.as_dict()``.
    created, updated : str or None
        ISO 8601, UTC: when the study was created (None for a study from before that was
        stored: then its first trial's start), and its latest change (a trial started or
        finished, a heartbeat, a state change). Optuna stores trial times in the worker's
        local time without a zone; they are read as this process's local time.
    workers : tuple of WorkerSeen
        Workers whose latest heartbeat on a trial of the study is at most ``recent_s`` old.
    """

    name: str
    state: str
    message: str
    counts: dict[str, int]
    budget: int
    done: int
    baseline: dict[str, Any] | None
    baseline_by: str | None
    control_period: float | None
    spec: dict[str, Any]
    created: str | None
    updated: str | None
    workers: tuple[WorkerSeen, ...] = field(default_factory=tuple)

    def as_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["workers"] = [w.as_dict() for w in self.workers]
        return d


@dataclass(frozen=True, kw_only=True)
class DeletedStudy:
    """What :func:`delete_study` removed: the study with ``trials`` trials (``running`` the
    numbers of those that were RUNNING, forced), and ``artifacts_removed`` trajectory files
    (``artifacts_missing`` named by its trials but not found in the artifact directory)."""

    name: str
    trials: int
    running: tuple[int, ...]
    artifacts_removed: int
    artifacts_missing: int

    def as_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["running"] = list(self.running)
        return d


# ---- states ----------------------------------------------------------------------------------


def study_state(attrs: Mapping[str, Any], done: int, budget: int) -> str:
    """The state of a study with user attrs ``attrs`` and ``done`` COMPLETE + PRUNED trials
    of ``budget``; precedence ``stopped``, ``done``, ``paused``, ``waiting``, ``running``."""
    stored = stored_state(attrs)
    if stored == "stopped":
        return "stopped"
    if done >= budget:
        return "done"
    if stored == "paused":
        return "paused"
    if BASELINE_ATTR not in attrs:
        return "waiting"
    return "running"


def study_status(
    storage: str | RDBStorage | None,
    name: str,
    *,
    recent_s: float | None = None,
    study_id: int | None = None,
    attrs: Mapping[str, Any] | None = None,
) -> StudyStatus:
    """The :class:`StudyStatus` of study ``name``.

    ``recent_s`` [s]: how old a worker's latest heartbeat may be for it to count as seen
    (default: two grace periods of the storage, see :func:`storage.make_storage`).
    ``study_id`` and ``attrs``: the study's id and user attrs, for a caller that has read
    them (the API's cache, which proves them current with the study's snapshot); both or
    neither. The trials are read in any case, as aggregates (:func:`storage.trial_summary`:
    the cost does not grow with the study).

    Raises
    ------
    UnknownStudyError
        No study of that name.
    InvalidStudySpecError
        The study was not created by ocptune, or its spec is malformed.
    """
    rdb = _storage(storage)
    if study_id is None or attrs is None:
        study_id = _study_id(rdb, name)
        attrs = rdb.get_study_user_attrs(study_id)
    spec_from_attrs(name, attrs)  # before the trials: not a study of ocptune's
    return _status(name, attrs, trial_summary(rdb, study_id), _recent(rdb, recent_s))


def list_studies(
    storage: str | RDBStorage | None, *, recent_s: float | None = None
) -> list[StudyStatus]:
    """The status of every study in ``storage`` created by ocptune, oldest first.

    Studies without a spec (not ocptune's, or a creation that is under way) and those
    whose stored spec is malformed are left out (logged).
    """
    rdb = _storage(storage)
    recent = _recent(rdb, recent_s)
    out = []
    for frozen in rdb.get_all_studies():  # ordered by study id: oldest first
        if SPEC_ATTR not in frozen.user_attrs:
            continue
        try:
            spec_from_attrs(frozen.study_name, frozen.user_attrs)
            trials = trial_summary(rdb, frozen._study_id)
        except InvalidStudySpecError as exc:
            logger.warning("study %s left out: %s", frozen.study_name, exc)
            continue
        out.append(_status(frozen.study_name, frozen.user_attrs, trials, recent))
    return out


def queue_studies(storage: str | RDBStorage | None) -> list[str]:
    """Studies a worker without ``--study`` may take, oldest first.

    Those created by ocptune whose stored state is ``running``, whose baseline is stored
    or awaited from a worker (``waiting``; a study whose creator is still measuring it, or
    died doing so, is not taken) and whose COMPLETE + PRUNED trials are below the budget.
    A study whose remaining budget is all RUNNING elsewhere is listed too: its worker may
    have died, and only a worker that takes the study fails its stale trials.
    """
    rdb = _storage(storage)
    counts = trial_counts(rdb)
    names = []
    for frozen in rdb.get_all_studies():  # ordered by study id: oldest first
        attrs = frozen.user_attrs
        if SPEC_ATTR not in attrs or PERIOD_ATTR not in attrs:
            continue
        if BASELINE_ATTR not in attrs and attrs.get(BASELINE_BY_ATTR) != BASELINE_BY_WORKER:
            continue
        if stored_state(attrs) != "running":
            continue
        try:
            spec = spec_from_attrs(frozen.study_name, attrs)
        except InvalidStudySpecError as exc:
            logger.debug("study %s is not taken: %s", frozen.study_name, exc)
            continue
        n = counts.get(frozen._study_id, {})
        if n.get("COMPLETE", 0) + n.get("PRUNED", 0) < spec.n_trials:
            names.append(frozen.study_name)
    return names


# ---- transitions -----------------------------------------------------------------------------


def pause_study(
    storage: str | RDBStorage | None,
    name: str,
    *,
    lock_timeout: float | None = _DEFAULT_LOCK_TIMEOUT_S,
) -> StudyStatus:
    """``running`` or ``waiting`` → ``paused``: no new trial starts; running ones finish.

    Returns the new status. Raises :class:`~tuner.errors.InvalidTransitionError` from any
    other state, :class:`~tuner.errors.UnknownStudyError`, and
    :class:`~storage.errors.LockTimeoutError` if the budget lock was not had within
    ``lock_timeout`` seconds.
    """
    return _transition(storage, name, "pause", ("running", "waiting"), "paused", lock_timeout)


def resume_study(
    storage: str | RDBStorage | None,
    name: str,
    *,
    lock_timeout: float | None = _DEFAULT_LOCK_TIMEOUT_S,
) -> StudyStatus:
    """``paused`` → ``running`` (``waiting`` if no worker measured the baseline yet).

    Errors as :func:`pause_study`.
    """
    return _transition(storage, name, "resume", ("paused",), "running", lock_timeout)


def stop_study(
    storage: str | RDBStorage | None,
    name: str,
    *,
    lock_timeout: float | None = _DEFAULT_LOCK_TIMEOUT_S,
) -> StudyStatus:
    """``running``, ``waiting`` or ``paused`` → ``stopped``, for good: nothing is claimed
    again (WAITING retries stay where they are); trials running now finish.

    Errors as :func:`pause_study`.
    """
    return _transition(
        storage, name, "stop", ("running", "waiting", "paused"), "stopped", lock_timeout
    )


def delete_study(
    storage: str | RDBStorage | None,
    name: str,
    *,
    force: bool = False,
    artifact_dir: str | Path | None = None,
    lock_timeout: float | None = _DEFAULT_LOCK_TIMEOUT_S,
) -> DeletedStudy:
    """Delete study ``name`` with its trials, and its trials' trajectory files.

    Parameters
    ----------
    force : bool
        Delete also while trials are RUNNING (their workers' results are then lost: they
        find the study gone and move on). Default: refused.
    artifact_dir : path or None
        The workers' artifact directory (default :func:`storage.default_artifact_dir` of
        the storage). Files named by the trials' ``artifacts`` attrs are removed from it;
        those not there are counted as missing (a worker on another machine may have
        written them elsewhere).

    Raises
    ------
    StudyBusyError
        Trials are RUNNING and ``force`` is False (nothing is deleted).
    UnknownStudyError
        No study of that name.
    LockTimeoutError
        The budget lock was not had within ``lock_timeout`` seconds.
    """
    rdb = _storage(storage)
    study_id = _study_id(rdb, name)
    with budget_lock(rdb.url, name, timeout=lock_timeout):
        trials = rdb.get_all_trials(study_id, deepcopy=False)
        running = tuple(t.number for t in trials if t.state == TrialState.RUNNING)
        if running and not force:
            workers = sorted(
                {str(t.user_attrs.get("worker", "?")) for t in trials if t.number in running}
            )
            raise StudyBusyError(
                f"Study {name!r} has {len(running)} running trials ({_numbers(running)}, "
                f"workers {', '.join(workers)}): stop it and wait until they finish, or "
                "delete it with force.",
                study=name,
                running=running,
            )
        ids = sorted(_artifact_ids(trials))
        rdb.delete_study(study_id)
    logger.info("study %s deleted (%d trials)", name, len(trials))
    directory = Path(artifact_dir) if artifact_dir is not None else default_artifact_dir(rdb.url)
    removed = missing = 0
    for artifact_id in ids:
        try:
            (directory / artifact_id).unlink()
        except FileNotFoundError:
            missing += 1
        except OSError as exc:
            logger.warning("artifact %s of study %s not removed: %s", artifact_id, name, exc)
            missing += 1
        else:
            removed += 1
    return DeletedStudy(
        name=name,
        trials=len(trials),
        running=running,
        artifacts_removed=removed,
        artifacts_missing=missing,
    )


# ---- helpers ---------------------------------------------------------------------------------


def _storage(storage: str | RDBStorage | None) -> RDBStorage:
    if isinstance(storage, RDBStorage):
        return storage
    return make_storage(storage)  # opens the database, creates nothing


def _study_id(rdb: RDBStorage, name: str) -> int:
    try:
        return rdb.get_study_id_from_name(name)
    except KeyError:
        raise UnknownStudyError(f"No study named {name!r} in this storage.") from None


def _recent(rdb: RDBStorage, recent_s: float | None) -> float:
    if recent_s is not None:
        return float(recent_s)
    interval = float(rdb.heartbeat_interval or 5)
    return 2.0 * float(rdb.grace_period or 2 * interval)


def _transition(
    storage: str | RDBStorage | None,
    name: str,
    action: str,
    allowed: tuple[str, ...],
    to: str,
    lock_timeout: float | None,
) -> StudyStatus:
    rdb = _storage(storage)
    study_id = _study_id(rdb, name)
    with budget_lock(rdb.url, name, timeout=lock_timeout):
        attrs = rdb.get_study_user_attrs(study_id)
        spec = spec_from_attrs(name, attrs)
        done = len(
            rdb.get_all_trials(
                study_id, deepcopy=False, states=(TrialState.COMPLETE, TrialState.PRUNED)
            )
        )
        state = study_state(attrs, done, spec.n_trials)
        if state not in allowed:
            raise InvalidTransitionError(
                f"`{action}` needs a study that is {' or '.join(allowed)}, but study {name!r} "
                f"is {state}.",
                study=name,
                state=state,
            )
        rdb.set_study_user_attr(study_id, STATE_CHANGED_ATTR, now_iso())
        rdb.set_study_user_attr(study_id, STATE_ATTR, to)
    logger.info("study %s: %s (was %s)", name, to, state)
    return study_status(rdb, name)


def _status(
    name: str,
    attrs: Mapping[str, Any],
    trials: TrialSummary,
    recent_s: float,
) -> StudyStatus:
    spec = spec_from_attrs(name, attrs)
    counts = dict.fromkeys(COUNT_KEYS, 0)
    for state, n in trials.counts.items():
        key = "failed" if state == TrialState.FAIL.name else state.lower()
        counts[key] = counts.get(key, 0) + n
    done = counts["complete"] + counts["pruned"]
    state = study_state(attrs, done, spec.n_trials)
    now = datetime.now(UTC)
    # a study from before the creation time was stored: its first trial's start
    created = _parse(attrs.get(CREATED_ATTR)) or _local(trials.first_start)
    times = [created, _parse(attrs.get(STATE_CHANGED_ATTR))]
    times += [_local(trials.last_start), _local(trials.last_complete)]
    if trials.heartbeat_age is not None:
        times.append(now - timedelta(seconds=trials.heartbeat_age))
    known = [t for t in times if t is not None]
    period = attrs.get(PERIOD_ATTR)
    return StudyStatus(
        name=name,
        state=state,
        message=_MESSAGES[state],
        counts=counts,
        budget=spec.n_trials,
        done=done,
        baseline=attrs.get(BASELINE_ATTR),
        baseline_by=attrs.get(BASELINE_BY_ATTR) if BASELINE_ATTR in attrs else None,
        control_period=None if period is None else float(period),
        spec=spec.as_dict(),
        created=_iso(created),
        updated=_iso(max(known, default=None)),
        workers=_workers(trials, recent_s, now),
    )


def _workers(trials: TrialSummary, recent_s: float, now: datetime) -> tuple[WorkerSeen, ...]:
    seen = [
        WorkerSeen(
            name=worker,
            last_seen=_iso(now - timedelta(seconds=w.heartbeat_age)) or "",
            seconds_ago=max(0.0, w.heartbeat_age),
            running=w.running,
            trials=w.trials,
        )
        for worker, w in trials.workers.items()
        if w.heartbeat_age is not None and w.heartbeat_age <= recent_s
    ]
    return tuple(sorted(seen, key=lambda w: (w.seconds_ago, w.name)))


def _artifact_ids(trials: Iterable[FrozenTrial]) -> set[str]:
    """Artifact ids named by the trials: their ``artifacts`` attrs (scenario → id) and
    Optuna's ``artifacts:<id>`` system attrs; only plain file names."""
    ids: set[str] = set()
    for t in trials:
        named = t.user_attrs.get("artifacts")
        if isinstance(named, Mapping):
            ids.update(v for v in named.values() if isinstance(v, str))
        ids.update(k.split(":", 1)[1] for k in t.system_attrs if k.startswith("artifacts:"))
    return {i for i in ids if _ARTIFACT_ID.fullmatch(i)}


def _numbers(numbers: tuple[int, ...]) -> str:
    """``"trial 4"``, ``"trials 4, 7"``; at most ten numbers, then ``", ..."``."""
    shown = ", ".join(str(n) for n in numbers[:10]) + (", ..." if len(numbers) > 10 else "")
    return f"trial {shown}" if len(numbers) == 1 else f"trials {shown}"


def _parse(value: Any) -> datetime | None:
    if not isinstance(value, str):
        return None
    try:
        parsed = datetime.fromisoformat(value)
    except ValueError:
        return None
    return parsed if parsed.tzinfo is not None else parsed.replace(tzinfo=UTC)


def _local(value: datetime | None) -> datetime | None:
    if value is None:
        return None
    return value.astimezone(UTC)  # a naive value is taken as this process's local time


def _iso(value: datetime | None) -> str | None:
    return None if value is None else value.astimezone(UTC).isoformat(timespec="milliseconds")
