"""``service.api.cache.SharedReads``: concurrent requests share one read, never an older one.

Each read records when it started and is held open by the test (threading events), so
which caller got which read is known, not inferred from timing. ``ReadCache.snapshot``
(every read endpoint's first statement) is checked with its query held the same way.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from typing import Any

import pytest

from ocptune.service.api.cache import ReadCache, SharedReads


class Reads:
    """A read function whose calls are numbered and held until released."""

    def __init__(self) -> None:
        self.started: list[threading.Event] = []
        self.release: list[threading.Event] = []
        self.lock = threading.Lock()
        self.fail: set[int] = set()

    def __call__(self) -> int:
        with self.lock:
            k = len(self.started)
            self.started.append(threading.Event())
            self.release.append(threading.Event())
        self.started[k].set()
        assert self.release[k].wait(10), "the test never released the read"
        if k in self.fail:
            raise LookupError(f"read {k} failed")
        return k

    def wait_started(self, k: int) -> None:
        deadline = time.monotonic() + 10
        while len(self.started) <= k:
            assert time.monotonic() < deadline, f"read {k} never started"
            time.sleep(0.001)
        assert self.started[k].wait(10)


def _call(shared: SharedReads, key: Any, read: Callable[[], int], out: dict[str, Any], name: str):
    def run() -> None:
        try:
            out[name] = shared.get(key, read)
        except LookupError as exc:
            out[name] = exc

    t = threading.Thread(target=run)
    t.start()
    return t


def _joined(shared: SharedReads, key: Any, n: int) -> None:
    """Wait until ``n`` callers share the read of ``key`` that has not started yet."""
    deadline = time.monotonic() + 10
    while True:
        with shared._cond:
            pending = shared._waiting.get(key)
            if pending is not None and pending.callers == n:
                return
        assert time.monotonic() < deadline, "the callers never joined"
        time.sleep(0.002)


def test_callers_during_a_read_share_the_next_one_not_the_running_one() -> None:
    shared, read, out = SharedReads(), Reads(), {}
    first = _call(shared, "s", read, out, "first")
    read.wait_started(0)
    # five callers arrive while read 0 runs: read 0 may be older than they are
    late = [_call(shared, "s", read, out, f"late{i}") for i in range(5)]
    _joined(shared, "s", 5)
    assert len(read.started) == 1  # nothing more started while read 0 runs
    read.release[0].set()
    first.join(10)
    read.wait_started(1)
    read.release[1].set()
    for t in late:
        t.join(10)
    assert out["first"] == 0
    assert [out[f"late{i}"] for i in range(5)] == [1] * 5
    assert len(read.started) == 2  # six callers, two reads


def test_a_caller_alone_reads_at_once_and_keys_do_not_share() -> None:
    shared, read, out = SharedReads(), Reads(), {}
    a = _call(shared, "a", read, out, "a")
    read.wait_started(0)
    b = _call(shared, "b", read, out, "b")
    read.wait_started(1)  # b did not wait for a's read: another key
    read.release[1].set()
    b.join(10)
    read.release[0].set()
    a.join(10)
    assert (out["a"], out["b"]) == (0, 1)


def test_an_error_reaches_every_caller_that_shared_the_read_and_the_next_read_is_new() -> None:
    shared, read, out = SharedReads(), Reads(), {}
    read.fail = {1}
    first = _call(shared, "s", read, out, "first")
    read.wait_started(0)
    late = [_call(shared, "s", read, out, f"late{i}") for i in range(3)]
    _joined(shared, "s", 3)
    read.release[0].set()
    read.wait_started(1)
    read.release[1].set()
    for t in [first, *late]:
        t.join(10)
    assert out["first"] == 0
    assert all(isinstance(out[f"late{i}"], LookupError) for i in range(3))
    # nothing of the failed read is kept: the next caller reads anew
    after = _call(shared, "s", read, out, "after")
    read.wait_started(2)
    read.release[2].set()
    after.join(10)
    assert out["after"] == 2


def test_the_read_cache_shares_snapshot_reads_of_a_study(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    from ocptune.service.api import cache as cache_module

    read = Reads()
    monkeypatch.setattr(cache_module, "study_snapshot", lambda *a, **k: read())
    cache, storage, out = ReadCache(), object(), {}

    def get(name: str) -> None:
        out[name] = cache.snapshot(storage, "study")  # type: ignore[arg-type]

    threads = [threading.Thread(target=get, args=(f"r{i}",)) for i in range(4)]
    threads[0].start()
    read.wait_started(0)
    for t in threads[1:]:
        t.start()
    _joined(cache._reads, (id(storage), "study", False, False), 3)
    read.release[0].set()
    read.wait_started(1)
    read.release[1].set()
    for t in threads:
        t.join(10)
    assert out == {"r0": 0, "r1": 1, "r2": 1, "r3": 1}
