"""What the read endpoints derive from a study, kept while the study is unchanged.

Reads of a 1,000-trial study through Optuna's ORM took 0.7-1.3 s (every trial with its
params and attrs, ``bench/bench_api.py``), so the reads are built from one-statement
queries (:func:`storage.trial_rows`, :func:`storage.study_snapshot`) and from trials that
cannot change any more:

What is kept is the answer's JSON (validated once against its response model), so a hit
costs the queries that prove it current and no encoding:

* a study's **status** is kept with the study's version (trials created, started,
  finished, heartbeats) and its user attrs, for at most :data:`STATUS_MAX_AGE` seconds
  (the workers' "seconds ago" move on); a hit costs two small queries;
* its **COMPLETE trials** are loaded and read (``pareto_front_of``'s ``memo``) once each
  (Optuna never changes a finished trial): a Pareto request loads only the trials
  completed since the last one, and the front is kept per budget while the number of
  COMPLETE trials is unchanged (a COMPLETE trial stays so, so a new one is a new number);
  requests that waited for another's new front take it;
* the **views of finished trials** (COMPLETE, PRUNED, FAIL) in pages are kept by trial id,
  and a whole page while the study is unchanged and nothing in it runs.

One process's memory, per app; nothing here outlives the process or is shared between
API processes (each keeps its own, all read the same storage).
"""

from __future__ import annotations

import threading
import time
from collections import OrderedDict
from collections.abc import Callable, Iterable
from typing import Any

from optuna.storages import RDBStorage
from optuna.trial import FrozenTrial, TrialState

from ocptune.storage import StudySnapshot, complete_trial_ids, study_snapshot
from ocptune.tuner.errors import UnknownStudyError
from ocptune.tuner.lifecycle import study_status
from ocptune.tuner.report import pareto_front_of
from ocptune.tuner.spec import StudySpec
from ocptune.tuner.study import PERIOD_ATTR, spec_from_attrs

__all__ = ["STATUS_MAX_AGE", "ReadCache"]

#: [s] how old a kept status may be (its workers' heartbeat ages)
STATUS_MAX_AGE = 1.0
#: finished trials' views kept, over all studies (oldest dropped first)
MAX_VIEWS = 200_000
#: whole pages kept, over all studies (all dropped when full)
MAX_PAGES = 10_000
#: the largest trial id (an INTEGER column): `_get_trials` then reads exactly the ids given
_NO_NEWER = 2**31 - 1
_FINISHED = (TrialState.COMPLETE, TrialState.PRUNED, TrialState.FAIL)
#: indices of the RUNNING, WAITING and COMPLETE counts in `StudySnapshot.version`
_N_RUNNING, _N_WAITING, _N_COMPLETE = 4, 5, 6


class ReadCache:
    """Per app: statuses, COMPLETE trials, fronts and finished trials' views by study id."""

    def __init__(self) -> None:
        self._guard = threading.Lock()
        self._locks: dict[int, threading.Lock] = {}
        self._status: dict[int, tuple[Any, float, bytes]] = {}
        self._complete: dict[int, dict[int, FrozenTrial]] = {}
        self._points: dict[int, dict[int, Any]] = {}  # their readings (pareto_front_of's memo)
        self._fronts: dict[tuple[int, float], tuple[int, bytes]] = {}
        self._pages: dict[tuple[int, Any], tuple[Any, bytes]] = {}
        self._views: OrderedDict[tuple[int, int], bytes] = OrderedDict()
        self._specs: dict[int, tuple[Any, tuple[StudySpec, float]]] = {}

    def _lock(self, study_id: int) -> threading.Lock:
        with self._guard:
            return self._locks.setdefault(study_id, threading.Lock())

    def forget(self, study_id: int) -> None:
        """Drop what is kept of a study (deleted, or changed by this API)."""
        with self._guard:
            self._status.pop(study_id, None)
            self._complete.pop(study_id, None)
            self._points.pop(study_id, None)
            for key in [k for k in self._fronts if k[0] == study_id]:
                del self._fronts[key]
            for key in [k for k in self._views if k[0] == study_id]:
                del self._views[key]
            for key in [k for k in self._pages if k[0] == study_id]:
                del self._pages[key]

    def snapshot(self, storage: RDBStorage, name: str, *, complete: bool = False) -> StudySnapshot:
        """:func:`storage.study_snapshot`; :class:`UnknownStudyError` (404) if none."""
        snap = study_snapshot(storage, name, complete=complete)
        if snap is None:
            raise UnknownStudyError(f"No study named {name!r} in this storage.")
        return snap

    def spec(self, storage: RDBStorage, snap: StudySnapshot, name: str) -> tuple[StudySpec, float]:
        """The study's spec and control period [s] (kept per attrs fingerprint: building a
        spec checks every field)."""
        hit = self._specs.get(snap.study_id)
        if hit is not None and hit[0] == snap.attrs:
            return hit[1]
        attrs = storage.get_study_user_attrs(snap.study_id)
        out = (spec_from_attrs(name, attrs), float(attrs.get(PERIOD_ATTR) or 0.0))
        self._specs[snap.study_id] = (snap.attrs, out)
        return out

    def status(
        self, storage: RDBStorage, name: str, render: Callable[[dict[str, Any]], bytes]
    ) -> bytes:
        """``render(study_status(storage, name).as_dict())``, kept while the study and its
        attrs are unchanged (and for at most :data:`STATUS_MAX_AGE`)."""
        snap = self.snapshot(storage, name)
        key = (snap.attrs, snap.version)
        hit = self._status.get(snap.study_id)
        if hit is not None and hit[0] == key and time.monotonic() - hit[1] < STATUS_MAX_AGE:
            return hit[2]
        with self._lock(snap.study_id):
            hit = self._status.get(snap.study_id)  # another request may have made it
            if hit is not None and hit[0] == key and time.monotonic() - hit[1] < STATUS_MAX_AGE:
                return hit[2]
            out = render(study_status(storage, name).as_dict())
            self._status[snap.study_id] = (key, time.monotonic(), out)
            return out

    def pareto(
        self,
        storage: RDBStorage,
        name: str,
        budget: float,
        render: Callable[[dict[str, Any]], bytes],
    ) -> bytes:
        """``render(pareto_front(study, budget).as_dict())`` from the kept COMPLETE trials."""
        # a COMPLETE trial stays so: their number tells whether the front is current
        snap = self.snapshot(storage, name)
        study_id, n_complete = snap.study_id, snap.version[_N_COMPLETE]
        hit = self._fronts.get((study_id, budget))
        if hit is not None and hit[0] == n_complete:
            return hit[1]
        spec, period = self.spec(storage, snap, name)
        with self._lock(study_id):
            ids = complete_trial_ids(storage, study_id)
            hit = self._fronts.get((study_id, budget))
            if hit is not None and hit[0] == len(ids):  # made while this request waited
                return hit[1]
            trials = self._complete.setdefault(study_id, {})
            missing = ids - trials.keys()
            if missing:
                for t in storage._get_trials(
                    study_id, (TrialState.COMPLETE,), set(missing), _NO_NEWER
                ):
                    trials[t._trial_id] = t
            points = self._points.setdefault(study_id, {})
            for gone in trials.keys() - ids:  # not expected: a COMPLETE trial stays so
                del trials[gone]
                points.pop(gone, None)
            front = render(
                pareto_front_of(
                    name, [trials[i] for i in sorted(ids)], spec.space, period, budget, memo=points
                ).as_dict()
            )
            self._fronts[(study_id, budget)] = (len(ids), front)
            return front

    def page(self, snap: StudySnapshot, query: Any, make: Callable[[], bytes]) -> bytes:
        """A whole page (``make()``), kept while the study is unchanged and has no running
        or waiting trial; ``query`` the page's parameters."""
        # running trials change their attrs between versions (their worker, their metrics):
        # a page of a study that has any is made anew (its finished trials' views are kept)
        if snap.version[_N_RUNNING] or snap.version[_N_WAITING]:
            return make()
        key = (snap.attrs, snap.version)
        hit = self._pages.get((snap.study_id, query))
        if hit is not None and hit[0] == key:
            return hit[1]
        body = make()
        with self._guard:
            if len(self._pages) > MAX_PAGES:
                self._pages.clear()
            self._pages[(snap.study_id, query)] = (key, body)
        return body

    def views(
        self,
        storage: RDBStorage,
        study_id: int,
        trial_ids: Iterable[int],
        view: Callable[[FrozenTrial], bytes],
    ) -> list[bytes]:
        """The views (``view(trial)``, JSON) of the trials ``trial_ids``, in that order;
        those of finished trials kept, the others loaded (in one query) and made anew."""
        ids = list(trial_ids)
        kept = {i: self._views.get((study_id, i)) for i in ids}
        missing = {i for i, v in kept.items() if v is None}
        if missing:
            for t in storage._get_trials(study_id, None, missing, _NO_NEWER):
                made = view(t)
                kept[t._trial_id] = made
                if t.state in _FINISHED:
                    with self._guard:
                        self._views[(study_id, t._trial_id)] = made
                        while len(self._views) > MAX_VIEWS:
                            self._views.popitem(last=False)
        return [v for i in ids if (v := kept.get(i)) is not None]
