"""Trials claimed by a worker that never recorded their first heartbeat.

``study.ask()`` commits the new RUNNING trial and then reads the study for the sampler; when
the connection drops in between (an outage), the worker gets an error and no trial, and the
trial stays RUNNING without a heartbeat. Optuna's stale rule never fails such a trial (it
looks at heartbeats only), so it would hold a share of the budget for ever. A worker also
dies so between ``ask`` and its first heartbeat when it is killed there.

Workers record a trial's first heartbeat before they release the budget lock
(:mod:`tuner.worker`), so *under that lock* a RUNNING trial without a heartbeat has no
worker: :func:`fail_orphaned_trials` fails it. It has no parameters yet (they are sampled
after the first heartbeat), so there is nothing to retry.
"""

from __future__ import annotations

import contextlib

import optuna
import sqlalchemy
from optuna.storages import RDBStorage
from optuna.trial import TrialState

__all__ = ["ORPHAN_REASON", "fail_orphaned_trials"]

#: ``fail_reason`` of a trial failed by :func:`fail_orphaned_trials`
ORPHAN_REASON = "claimed by a worker that lost it before its first heartbeat"

# Optuna's own schema (tables `trials` and `trial_heartbeats`, states stored by name)
_ORPHANS = sqlalchemy.text(
    "SELECT t.trial_id FROM trials t LEFT JOIN trial_heartbeats h ON h.trial_id = t.trial_id "
    "WHERE t.study_id = :study_id AND t.state = 'RUNNING' AND h.trial_id IS NULL"
)


def fail_orphaned_trials(storage: RDBStorage, study_id: int) -> list[int]:
    """FAIL the study's RUNNING trials that have no heartbeat; their trial ids.

    Call it only while holding the study's :func:`storage.budget_lock`.
    """
    with storage.engine.connect() as conn:
        ids = [int(row[0]) for row in conn.execute(_ORPHANS, {"study_id": study_id})]
    failed = []
    for trial_id in ids:
        with contextlib.suppress(optuna.exceptions.UpdateFinishedTrialError):
            storage.set_trial_user_attr(trial_id, "fail_reason", ORPHAN_REASON)
            if storage.set_trial_state_values(trial_id, state=TrialState.FAIL):
                failed.append(trial_id)
    return failed
