"""Evaluating a worker's trials in a child process that it can kill.

A solve that never returns (FATROP 1.1.8's inertia correction in the restoration phase
loops without bound, see ARCHITECTURE.md) ignores ``max_iter`` and every signal but
SIGKILL, so a time limit per trial cannot be kept by the thread that runs it. The worker
therefore keeps the storage, the heartbeat and the signal handling, and sends each candidate
to a child process (``spawn``) that evaluates it:

* one child per worker, kept across trials with its :class:`~tuner.objective.Evaluator`
  (built solvers, the worker's own baseline), replaced only when it was killed or died; the
  replacement gets the first child's baseline, so J1 stays normalised by one measurement;
* a trial that does not return within ``timeout`` seconds: the child is killed (SIGKILL)
  and the outcome is FAIL with reason ``"timed out after N s"``. Starting a child (imports,
  scenarios, its baseline: 0.6-5.6 s on this machine) is not counted against a trial's
  limit; it is bounded by ``max(timeout, 300 s)``;
* the child ignores SIGINT (a Ctrl-C reaches the whole process group): an interrupt must not
  surface inside CasADi as ``SystemError`` and be recorded as a fault. The worker decides and
  kills the child. A child whose worker dies gets SIGKILL from the kernel
  (``PR_SET_PDEATHSIG``), so no evaluation outlives its worker;
* the child writes each scenario's trajectories (``.npz``) into a directory of the worker's
  choice and returns only the objectives, attrs and file names: the worker uploads them.

Measured (``ocptune --log-level DEBUG tune`` on pendulum1, 0.3 s simulated, 20 trials of
30-90 ms; the log line "N s in the evaluator, M s in the worker"): the hop — pickling the
candidate and the outcome through a pipe, plus writing the ``.npz`` in the child, which the
worker did itself before — costs 3.9 ms per trial on average, 6 ms at most. Starting a
child costs 0.6-5.6 s once per worker on this loaded 2-core machine (imports, scenarios,
the baseline), about what the worker spent on its baseline before.
"""

from __future__ import annotations

import logging
import multiprocessing
import multiprocessing.connection
import os
import signal
import threading
import time
import traceback
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ocptune.sim._procs import die_with_parent
from ocptune.tuner.errors import InfeasibleCandidate, InvalidOptionError
from ocptune.tuner.objective import Evaluator
from ocptune.tuner.space import Candidate
from ocptune.tuner.spec import StudySpec

__all__ = ["Outcome", "Sandbox", "evaluate_candidate", "timed_out_reason"]

logger = logging.getLogger(__name__)

_POLL_S = 0.2  # how often a waiting worker looks at its stop flag [s]
_MIN_START_TIMEOUT_S = 300.0  # starting a child: imports, scenarios, the baseline [s]
_CLOSE_WAIT_S = 5.0  # how long a child gets to exit when asked [s]


def timed_out_reason(seconds: float) -> str:
    """The fail reason of a trial that hit its time limit: ``"timed out after 30 s"``."""
    return f"timed out after {seconds:g} s"


@dataclass(frozen=True, kw_only=True)
class Outcome:
    """What became of one candidate; made in the child (or in process) and sent back.

    ``kind`` is ``"complete"`` (``values`` = (J1, J2), ``files`` = scenario → ``.npz``
    path), ``"pruned"`` (``reason`` = why the candidate is infeasible) or ``"failed"``
    (``reason`` = the error, ``error`` = its traceback; ``timed_out`` if it hit the limit).
    ``attrs`` are the trial's user attrs; ``seconds`` the evaluation time in the evaluator
    [s].
    """

    kind: str
    values: tuple[float, float] | None = None
    attrs: dict[str, Any] = field(default_factory=dict)
    reason: str = ""
    files: dict[str, str] = field(default_factory=dict)
    artifact_error: str = ""
    error: str = ""
    timed_out: bool = False
    seconds: float = 0.0


def evaluate_candidate(
    evaluator: Evaluator,
    candidate: Candidate,
    study_baseline: dict[str, dict[str, Any]],
    out_dir: Path,
    stem: str,
    short_front: Sequence[tuple[int, Sequence[float]]] | None = None,
) -> Outcome:
    """Evaluate ``candidate`` and save its trajectories as ``out_dir/{stem}_{scenario}.npz``.
    ``short_front``: the study's front for the multi-fidelity rule (:meth:`Evaluator.evaluate`).

    Every ``Exception`` becomes an :class:`Outcome`; ``KeyboardInterrupt`` propagates.
    """
    t0 = time.perf_counter()
    try:
        evaluation = evaluator.evaluate(candidate, study_baseline, short_front)
    except InfeasibleCandidate as exc:
        return Outcome(
            kind="pruned", attrs=exc.attrs, reason=exc.reason, seconds=time.perf_counter() - t0
        )
    except Exception as exc:
        return Outcome(
            kind="failed",
            reason=f"{type(exc).__name__}: {exc}",
            error=traceback.format_exc(),
            seconds=time.perf_counter() - t0,
        )
    seconds = time.perf_counter() - t0
    files: dict[str, str] = {}
    artifact_error = ""
    try:
        for name, result in evaluation.results.items():
            files[name] = str(result.save(out_dir / f"{stem}_{name}"))
    except Exception as exc:  # the values still count; the worker records the error
        logger.exception("saving the trajectories of %s failed", stem)
        artifact_error = f"{type(exc).__name__}: {exc}"
    return Outcome(
        kind="complete",
        values=evaluation.values,
        attrs=evaluation.attrs,
        files=files,
        artifact_error=artifact_error,
        seconds=seconds,
    )


class Sandbox:
    """A worker's child process that evaluates candidates, killed when one takes too long.

    Parameters
    ----------
    spec : StudySpec
        The study's spec (the child builds its own :class:`~tuner.objective.Evaluator`).
    timeout : float
        Time limit of one evaluation, and of starting a child [s].
    stop : threading.Event
        Set by the worker's signal handler: a waiting :meth:`evaluate` kills the child and
        returns None.
    """

    def __init__(self, spec: StudySpec, *, timeout: float, stop: threading.Event) -> None:
        if not timeout > 0:
            raise InvalidOptionError(f"`timeout > 0` must hold, but got {timeout=}.")
        self.spec = spec
        self.timeout = float(timeout)
        self.stop = stop
        self.local_baseline: dict[str, dict[str, Any]] | None = None
        self._ctx = multiprocessing.get_context("spawn")
        self._proc: Any = None
        self._conn: Any = None

    # ---- the child's life -----------------------------------------------------------------
    def _start(self) -> Outcome | None:
        """Start a child and wait until it is ready; an Outcome if that failed."""
        parent, child = self._ctx.Pipe()
        self._proc = self._ctx.Process(
            target=_child_main,
            args=(
                child,
                self.spec.as_dict(),
                self.local_baseline,
                logging.getLogger().getEffectiveLevel(),
                os.getpid(),
            ),
            name=f"{multiprocessing.current_process().name}-evaluator",
            daemon=True,
        )
        # started with SIGINT ignored, which exec keeps (a blocked mask it does not): a
        # Ctrl-C while the child imports would print a KeyboardInterrupt traceback. The
        # worker misses a SIGINT in these few milliseconds; `tune` passes it on again.
        main = threading.current_thread() is threading.main_thread()
        previous = signal.signal(signal.SIGINT, signal.SIG_IGN) if main else None
        try:
            self._proc.start()
        finally:
            if main:
                signal.signal(signal.SIGINT, previous)
        child.close()
        self._conn = parent
        t0 = time.perf_counter()
        limit = max(self.timeout, _MIN_START_TIMEOUT_S)
        message = self._receive(t0 + limit, limit)
        if isinstance(message, Outcome) and message.timed_out:
            return Outcome(  # not the candidate's fault: no retry of its own
                kind="failed", reason=f"the evaluation process did not start within {limit:g} s"
            )
        if message is None or isinstance(message, Outcome):
            return message
        if message[0] == "error":
            self.kill()
            return Outcome(kind="failed", reason=message[1], error=message[2])
        self.local_baseline = message[1]
        logger.info(
            "evaluation process %s ready in %.1f s", self._proc.pid, time.perf_counter() - t0
        )
        return None

    def start(self) -> Outcome | None:
        """Start the child unless one runs, and wait until it is ready (it has measured its
        baseline, now :attr:`local_baseline`); an Outcome if that failed, None when ready
        or when :attr:`stop` was set meanwhile (no child is left then).

        Bounded by ``max(timeout, 300 s)``: a waiting study's baseline is measured so
        (:mod:`tuner.worker`), in the child, before a time limit follows from it.
        """
        if self._proc is not None and self._proc.is_alive():
            return None
        self.kill()
        failed = self._start()
        if failed is not None or self.stop.is_set():
            self.kill()
            return None if self.stop.is_set() else failed
        return None

    def kill(self) -> None:
        """Kill the child (if any) and forget it; the next evaluation starts a new one."""
        proc, self._proc = self._proc, None
        if self._conn is not None:
            self._conn.close()
            self._conn = None
        if proc is not None:
            if proc.is_alive():
                proc.kill()
            proc.join(_CLOSE_WAIT_S)

    def close(self) -> None:
        """Ask the child to exit, kill it if it does not."""
        if self._proc is not None and self._proc.is_alive() and self._conn is not None:
            try:
                self._conn.send(("stop",))
            except OSError:
                pass
            self._proc.join(_CLOSE_WAIT_S)
        self.kill()

    def __enter__(self) -> Sandbox:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ---- one evaluation -------------------------------------------------------------------
    def evaluate(
        self,
        candidate: Candidate,
        study_baseline: dict[str, dict[str, Any]],
        out_dir: Path,
        stem: str,
        short_front: Sequence[tuple[int, Sequence[float]]] | None = None,
    ) -> Outcome | None:
        """Evaluate ``candidate`` in the child within the time limit (see
        :func:`evaluate_candidate`); None if :attr:`stop` was set meanwhile."""
        failed = self.start()
        if failed is not None or self.stop.is_set():
            return None if self.stop.is_set() else failed
        t0 = time.perf_counter()
        try:
            self._conn.send(
                ("evaluate", candidate, study_baseline, str(out_dir), stem, short_front)
            )
        except OSError as exc:
            self.kill()
            return Outcome(kind="failed", reason=f"the evaluation process is gone: {exc}")
        message = self._receive(t0 + self.timeout, self.timeout)
        if message is None or isinstance(message, Outcome):
            return message
        outcome: Outcome = message[1]
        logger.debug(
            "%s: %.3f s in the evaluator, %.3f s in the worker",
            stem,
            outcome.seconds,
            time.perf_counter() - t0,
        )
        return outcome

    def _receive(self, deadline: float, limit: float) -> tuple[Any, ...] | Outcome | None:
        """The child's next message; an Outcome if it timed out or died; None if stopped."""
        conn, proc = self._conn, self._proc
        while True:
            if self.stop.is_set():
                self.kill()
                return None
            remaining = deadline - time.perf_counter()
            if remaining <= 0:
                self.kill()
                reason = timed_out_reason(limit)
                logger.warning("evaluation process %s killed: %s", proc.pid, reason)
                return Outcome(kind="failed", reason=reason, timed_out=True)
            ready = multiprocessing.connection.wait(
                [conn, proc.sentinel], timeout=min(_POLL_S, remaining)
            )
            if conn in ready:
                try:
                    message: tuple[Any, ...] = conn.recv()
                except (EOFError, OSError):
                    pass  # it died while sending; reported below
                else:
                    return message
            if proc.sentinel in ready or conn in ready:
                proc.join(_CLOSE_WAIT_S)
                code = proc.exitcode
                self.kill()
                what = f"signal {-code}" if code is not None and code < 0 else f"code {code}"
                return Outcome(kind="failed", reason=f"the evaluation process died ({what})")


def _child_main(
    conn: Any,
    spec: dict[str, Any],
    local_baseline: dict[str, dict[str, Any]] | None,
    log_level: int,
    parent_pid: int,
) -> None:
    """Entry point of the evaluation process."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the worker decides about interrupts
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    die_with_parent(parent_pid)
    logging.basicConfig(
        level=log_level, format="%(asctime)s %(levelname)s %(processName)s %(name)s: %(message)s"
    )
    try:
        evaluator = Evaluator(StudySpec.from_dict(spec))
        if local_baseline is not None:
            evaluator.set_local_baseline(local_baseline)
        baseline = evaluator.local_baseline()
    except Exception as exc:
        conn.send(("error", f"{type(exc).__name__}: {exc}", traceback.format_exc()))
        return
    conn.send(("ready", baseline))
    while True:
        try:
            message = conn.recv()
        except (EOFError, OSError):  # the worker is gone
            return
        if message[0] != "evaluate":
            return
        _, candidate, study_baseline, out_dir, stem, short_front = message
        outcome = evaluate_candidate(
            evaluator, candidate, study_baseline, Path(out_dir), stem, short_front
        )
        conn.send(("done", outcome))
