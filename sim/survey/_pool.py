"""The survey's jobs in child processes it can kill: a time limit per job.

A FATROP solve that never returns (ARCHITECTURE.md, "A FATROP solve that never returns")
ignores ``max_iter`` and every signal but SIGKILL, so neither the thread that runs it nor a
``ProcessPoolExecutor`` (which cannot kill one worker) keeps a time limit. :func:`run_jobs`
keeps ``workers`` children (``spawn``), each running one job at a time and kept across
jobs; a job that does not return within ``timeout`` seconds has its child killed
(SIGKILL) and replaced, and is reported to ``on_failure`` as timed out, as is a job whose
child dies (a crash inside a solver): the survey records it and goes on.

* The clock of a job starts when it is sent to a child that has started (imports: 1-3 s
  here); starting a child is bounded by ``max(timeout, 300 s)``.
* Children ignore SIGINT (a Ctrl-C reaches the whole process group) and get SIGKILL from
  the kernel when the survey dies (``PR_SET_PDEATHSIG``); on an interrupt the survey kills
  them, and what ended before is stored.
* An exception a job raises (a stored alignment that cannot be reused, an unwritable
  ``DIR``) is raised again in the survey's process, as a ``ProcessPoolExecutor`` would.

``timeout=None`` with one worker runs the jobs in the calling process (no limit).
"""

from __future__ import annotations

import multiprocessing
import multiprocessing.connection
import os
import pickle
import signal
import sys
import time
import traceback
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

from ocptune.sim._procs import die_with_parent
from ocptune.sim.errors import SimError

__all__ = ["JobFailure", "SurveyWorkerError", "run_jobs", "timed_out_reason"]

_MIN_START_TIMEOUT_S = 300.0  # starting a child: imports [s]
_POLL_S = 1.0  # longest wait between looks at the clock [s]
_CLOSE_WAIT_S = 5.0  # how long a child gets to exit when asked [s]

Job = tuple[Callable[..., Any], tuple[Any, ...], str]


class SurveyWorkerError(SimError, RuntimeError):
    """A survey worker process could not be started."""


def timed_out_reason(seconds: float) -> str:
    """The error of a job that hit its time limit: ``"timed out after 1800 s"``."""
    return f"timed out after {seconds:g} s"


@dataclass(frozen=True, kw_only=True)
class JobFailure:
    """Why a job gave no result: it hit its time limit, or its process died.

    ``reason`` is the text a record keeps, ``seconds`` the job's time until then [s].
    """

    reason: str
    timed_out: bool
    seconds: float


class _Child:
    """One worker process and the job it runs."""

    def __init__(self, ctx: Any) -> None:
        ours, theirs = ctx.Pipe()
        self.proc = ctx.Process(
            target=_child_main, args=(theirs, os.getpid()), name="ocptune-survey"
        )
        self.proc.start()
        theirs.close()
        self.conn = ours
        self.started = time.monotonic()
        self.ready = False
        self.job: tuple[str, float] | None = None  # name, when it was sent

    def kill(self) -> None:
        if self.proc.is_alive():
            self.proc.kill()
        self.proc.join(_CLOSE_WAIT_S)
        self.conn.close()

    def close(self) -> None:
        """Ask an idle child to leave; kill it if it does not."""
        if self.job is None and self.proc.is_alive():
            try:
                self.conn.send(None)
            except OSError:
                pass
            self.proc.join(_CLOSE_WAIT_S)
        self.kill()

    def died(self) -> str:
        self.proc.join(_CLOSE_WAIT_S)
        code = self.proc.exitcode
        what = f"signal {-code}" if code is not None and code < 0 else f"exit code {code}"
        return f"the survey's worker process died ({what})"


def run_jobs(
    jobs: Sequence[Job],
    workers: int,
    on_done: Callable[[str, Any], None],
    on_failure: Callable[[str, JobFailure], None],
    *,
    timeout: float | None,
    progress: bool = False,
    desc: str = "",
) -> None:
    """Run ``(fn, args, name)`` jobs; ``on_done(name, result)`` after each that returns,
    ``on_failure(name, JobFailure)`` for each that timed out or whose process died, in
    completion order (see the module docstring). ``fn`` must be importable (``spawn``)."""
    bar = None
    if progress and jobs:
        from tqdm import tqdm

        bar = tqdm(total=len(jobs), desc=desc, unit="task", file=sys.stderr)
    try:
        if workers <= 1 and timeout is None:
            for fn, args, name in jobs:
                on_done(name, fn(*args))
                if bar is not None:
                    bar.update()
            return
        _run_in_children(jobs, workers, on_done, on_failure, timeout=timeout, bar=bar)
    finally:
        if bar is not None:
            bar.close()


def _run_in_children(
    jobs: Sequence[Job],
    workers: int,
    on_done: Callable[[str, Any], None],
    on_failure: Callable[[str, JobFailure], None],
    *,
    timeout: float | None,
    bar: Any,
) -> None:
    ctx = multiprocessing.get_context("spawn")
    queue = deque(jobs)
    children: list[_Child] = []
    start_limit = max(timeout or 0.0, _MIN_START_TIMEOUT_S)

    def deadline(child: _Child) -> float | None:
        if not child.ready:
            return child.started + start_limit
        if child.job is not None and timeout is not None:
            return child.job[1] + timeout
        return None

    def finished(child: _Child) -> None:
        child.job = None
        if bar is not None:
            bar.update()

    try:
        while queue or any(c.job is not None for c in children):
            busy = sum(c.job is not None for c in children)
            while len(children) < min(workers, busy + len(queue)):
                children.append(_Child(ctx))
            for child in children:
                if child.ready and child.job is None and queue:
                    fn, args, name = queue.popleft()
                    child.conn.send((fn, args))
                    child.job = (name, time.monotonic())
            now = time.monotonic()
            wait_s = min([_POLL_S, *(max(d - now, 0.0) for d in map(deadline, children) if d)])
            multiprocessing.connection.wait(
                [c.conn for c in children] + [c.proc.sentinel for c in children], wait_s
            )
            for child in list(children):
                message: Any = None
                gone = False
                if child.conn.poll():
                    try:
                        message = child.conn.recv()
                    except (EOFError, OSError):
                        gone = True
                elif not child.proc.is_alive():
                    gone = True
                if message is not None:
                    kind = message[0]
                    if kind == "ready":
                        child.ready = True
                    elif kind == "done":
                        assert child.job is not None
                        name = child.job[0]
                        finished(child)
                        on_done(name, message[1])
                    else:  # "raised": the job's own exception, raised here
                        exc, text = message[1], message[2]
                        raise exc from RuntimeError(f"in the survey's worker process:\n{text}")
                    continue
                now = time.monotonic()
                if gone:
                    reason = child.died()
                    children.remove(child)
                    child.kill()
                    if child.job is None:
                        raise SurveyWorkerError(f"A survey worker process did not start: {reason}.")
                    name, sent = child.job
                    finished(child)
                    on_failure(name, JobFailure(reason=reason, timed_out=False, seconds=now - sent))
                elif child.job is not None and timeout is not None and now - child.job[1] > timeout:
                    name, sent = child.job
                    children.remove(child)
                    child.kill()
                    finished(child)
                    on_failure(
                        name,
                        JobFailure(
                            reason=timed_out_reason(timeout), timed_out=True, seconds=now - sent
                        ),
                    )
                elif not child.ready and now - child.started > start_limit:
                    children.remove(child)
                    child.kill()
                    raise SurveyWorkerError(
                        f"A survey worker process did not start within {start_limit:g} s."
                    )
    finally:
        for child in children:
            child.close()


def _child_main(conn: Any, parent_pid: int) -> None:
    """Entry point of a survey worker process."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the survey decides about interrupts
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    die_with_parent(parent_pid)
    import ocptune.sim.survey.closed_loop  # noqa: F401  (the imports, off a job's clock)

    conn.send(("ready",))
    while True:
        try:
            message = conn.recv()
        except (EOFError, OSError):  # the survey is gone
            return
        if message is None:
            return
        fn, args = message
        try:
            result = fn(*args)
        except Exception as exc:
            text = traceback.format_exc()
            try:
                pickle.dumps(exc)
            except Exception:
                exc = RuntimeError(f"{type(exc).__name__}: {exc}")
            conn.send(("raised", exc, text))
            continue
        conn.send(("done", result))
