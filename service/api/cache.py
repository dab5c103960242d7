"""What the read endpoints derive from a study, kept while the study is unchanged.

Reads of a 1,000-trial study through Optuna's ORM took 0.7-1.3 s (every trial with its
params and attrs, ``bench/bench_api.py``), so the reads are built from one-statement
queries (:func:`storage.trial_summary`, :func:`storage.study_snapshot`) and from trials that
cannot change any more:

What is kept is the answer's JSON (validated once against its response model), so a hit
costs the queries that prove it current and no encoding:

* a study's **status** is kept with the study's version (trials created, started,
  finished, heartbeats) and its user attrs, for at most :data:`STATUS_MAX_AGE` seconds
  (the workers' "seconds ago" move on); a hit costs one statement, a new status a few
  aggregates over the trials (:func:`storage.trial_summary`), with the study's attrs
  kept per fingerprint;
* its **COMPLETE trials** are loaded and read (``pareto_front_of``'s ``memo``) once each
  (Optuna never changes a finished trial): a Pareto request loads only the trials
  completed since the last one, and the front is kept per budget while the number of
  COMPLETE trials is unchanged (a COMPLETE trial stays so, so a new one is a new number);
  requests that waited for another's new front take it;
* the **views of finished trials** (COMPLETE, PRUNED, FAIL) in pages are kept by trial
  number, and a whole page while the study is unchanged and nothing in it runs; a page of
  ``offset``/``limit`` (no ``state``) whose trials are all finished and kept is built from
  their views without a statement (:meth:`ReadCache.numbered`): the study's snapshot
  proves the trials numbered 0 … n − 1, so the page's trials are known by number.

Concurrent requests of one study share its **snapshot read** (:class:`SharedReads`): a
request joins the read that has not started yet, or starts one when none is running, so
each study costs one statement in flight plus one waiting, however many requests arrive,
and no request is answered from a read older than itself. Measured with
``bench/bench_api.py`` (8 clients on a 1,000-trial study and on one being written): see
bench/README.md "HTTP API".

One process's memory, per app; nothing here outlives the process or is shared between
API processes (each keeps its own, all read the same storage).
"""

from __future__ import annotations

import threading
import time
from collections import OrderedDict
from collections.abc import Callable, Hashable, Iterable
from dataclasses import dataclass, field
from typing import Any, TypeVar

from optuna.storages import RDBStorage
from optuna.trial import FrozenTrial, TrialState

from ocptune.storage import StudySnapshot, complete_trial_ids, load_trials, study_snapshot
from ocptune.tuner.errors import UnknownStudyError
from ocptune.tuner.lifecycle import study_status
from ocptune.tuner.report import pareto_front_of
from ocptune.tuner.spec import StudySpec
from ocptune.tuner.study import PERIOD_ATTR, spec_from_attrs

__all__ = ["STATUS_MAX_AGE", "ReadCache", "SharedReads"]

T = TypeVar("T")

#: [s] how old a kept status may be (its workers' heartbeat ages)
STATUS_MAX_AGE = 1.0
#: finished trials' views kept, over all studies (oldest dropped first)
MAX_VIEWS = 200_000
#: whole pages kept, over all studies (all dropped when full)
MAX_PAGES = 10_000
_FINISHED = (TrialState.COMPLETE, TrialState.PRUNED, TrialState.FAIL)
#: indices of the RUNNING, WAITING and COMPLETE counts in `StudySnapshot.version`
_N_RUNNING, _N_WAITING, _N_COMPLETE = 4, 5, 6


@dataclass
class _Read:
    done: threading.Event = field(default_factory=threading.Event)
    value: Any = None
    error: BaseException | None = None
    callers: int = 1  # the one that made it, and those that joined it


class SharedReads:
    """Concurrent calls for one key share one read, never one older than themselves.

    :meth:`get` joins the read of ``key`` that has not started yet; if there is none it
    makes one, which starts once no read of ``key`` is running (at once, mostly). So every
    caller gets a value read after it called — what it would have read alone — while the
    storage sees at most one read per key running and one waiting. An error of the read
    is raised to each caller that shared it.
    """

    def __init__(self) -> None:
        self._cond = threading.Condition()
        self._waiting: dict[Hashable, _Read] = {}
        self._running: dict[Hashable, _Read] = {}

    def get(self, key: Hashable, read: Callable[[], T]) -> T:
        with self._cond:
            shared = self._waiting.get(key)
            if shared is not None:
                shared.callers += 1
            else:
                mine = self._waiting[key] = _Read()
                while key in self._running:  # its read may have begun before this call
                    self._cond.wait()
                del self._waiting[key]
                self._running[key] = mine
        if shared is not None:
            shared.done.wait()
            if shared.error is not None:
                raise shared.error
            return shared.value
        try:
            mine.value = read()
        except BaseException as exc:
            mine.error = exc
            raise
        finally:
            with self._cond:
                del self._running[key]
                self._cond.notify_all()
            mine.done.set()
        return mine.value


class ReadCache:
    """Per app: statuses, COMPLETE trials, fronts and finished trials' views by study id."""

    def __init__(self) -> None:
        self._reads = SharedReads()
        self._guard = threading.Lock()
        self._locks: dict[int, threading.Lock] = {}
        self._status: dict[int, tuple[Any, float, bytes]] = {}
        self._complete: dict[int, dict[int, FrozenTrial]] = {}
        self._points: dict[int, dict[int, Any]] = {}  # their readings (pareto_front_of's memo)
        self._fronts: dict[tuple[int, float], tuple[int, bytes]] = {}
        self._pages: dict[tuple[int, Any], tuple[Any, bytes]] = {}
        # by (study id, trial number): (trial id, the view's JSON)
        self._views: OrderedDict[tuple[int, int], tuple[int, bytes]] = OrderedDict()
        # by study id: (attrs fingerprint, (spec, control period), attrs)
        self._specs: dict[int, tuple[Any, tuple[StudySpec, float], dict[str, Any]]] = {}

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

    def snapshot(
        self, storage: RDBStorage, name: str, *, complete: bool = False, numbers: bool = False
    ) -> StudySnapshot:
        """:func:`storage.study_snapshot`, shared by the requests that arrive while one
        is read (:class:`SharedReads`); :class:`UnknownStudyError` (404) if none."""
        snap = self._reads.get(
            (id(storage), name, complete, numbers),
            lambda: study_snapshot(storage, name, complete=complete, numbers=numbers),
        )
        if snap is None:
            raise UnknownStudyError(f"No study named {name!r} in this storage.")
        return snap

    def spec(self, storage: RDBStorage, snap: StudySnapshot, name: str) -> tuple[StudySpec, float]:
        """The study's spec and control period [s] (kept per attrs fingerprint: building a
        spec checks every field)."""
        return self._study(storage, snap, name)[1]

    def attrs(self, storage: RDBStorage, snap: StudySnapshot, name: str) -> dict[str, Any]:
        """The study's user attrs (kept per attrs fingerprint); not to be changed."""
        return self._study(storage, snap, name)[2]

    def _study(
        self, storage: RDBStorage, snap: StudySnapshot, name: str
    ) -> tuple[Any, tuple[StudySpec, float], dict[str, Any]]:
        hit = self._specs.get(snap.study_id)
        if hit is not None and hit[0] == snap.attrs:
            return hit
        attrs = storage.get_study_user_attrs(snap.study_id)
        made = (
            snap.attrs,
            (spec_from_attrs(name, attrs), float(attrs.get(PERIOD_ATTR) or 0.0)),
            attrs,
        )
        self._specs[snap.study_id] = made
        return made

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
            attrs = self.attrs(storage, snap, name)
            out = render(study_status(storage, name, study_id=snap.study_id, attrs=attrs).as_dict())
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
                for t in load_trials(storage, study_id, missing):
                    if t.state == TrialState.COMPLETE:  # as the ids were read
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
        trials: Iterable[tuple[int, int]],
        view: Callable[[FrozenTrial], bytes],
    ) -> list[bytes]:
        """The views (``view(trial)``, JSON) of the trials ``(trial id, number)``, in that
        order; those of finished trials kept, the others loaded
        (:func:`storage.load_trials`) and made anew."""
        given = list(trials)
        kept: dict[int, bytes] = {}
        for trial_id, number in given:
            hit = self._views.get((study_id, number))
            if hit is not None and hit[0] == trial_id:
                kept[trial_id] = hit[1]
        missing = {trial_id for trial_id, _ in given} - kept.keys()
        if missing:
            for t in load_trials(storage, study_id, missing):
                made = view(t)
                kept[t._trial_id] = made
                if t.state in _FINISHED:
                    with self._guard:
                        self._views[(study_id, t.number)] = (t._trial_id, made)
                        while len(self._views) > MAX_VIEWS:
                            self._views.popitem(last=False)
        return [v for trial_id, _ in given if (v := kept.get(trial_id)) is not None]

    def numbered(self, snap: StudySnapshot, numbers: range) -> list[bytes] | None:
        """The kept views of the trials numbered ``numbers``, or None unless every one is
        kept: the trials of a page, without a statement, when they are all finished.

        Exact: a kept view is a finished trial's (Optuna never changes one), and while the
        snapshot says the trials are numbered 0 … n − 1 each once (:attr:`StudySnapshot.
        numbered`), the trial numbered ``i`` is the ``i``-th by number and is the one kept
        (trials are not deleted one by one). A trial that is running or waiting has no kept
        view, so a page with one is made anew (its worker, its metrics as they change).
        """
        if not snap.numbered:
            return None
        out = []
        for number in numbers:
            hit = self._views.get((snap.study_id, number))
            if hit is None:
                return None
            out.append(hit[1])
        return out
