"""Running ``ocptune`` as a real subprocess in its own process group, and cleaning up.

Shared by the hang, interrupt and outage tests: each starts the command in a new session
(so that a signal can go to the whole group, as a terminal sends it), bounds it by its own
timeout and, whatever happens, kills the group in a ``finally`` — no process is left
behind.
"""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
import time
from collections.abc import Iterator, Sequence
from pathlib import Path

#: ``ocptune`` run by this interpreter (the worktree's code, as in the tests' process)
OCPTUNE = (
    sys.executable,
    "-c",
    "import sys; from ocptune.service.cli import main; sys.exit(main())",
)
ROOT = Path(__file__).resolve().parents[1]


def group_members(pgid: int) -> list[int]:
    """Live (not zombie) processes of process group ``pgid``, from /proc."""
    pids = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            stat = (entry / "stat").read_text()
        except OSError:
            continue
        # "pid (comm) state ppid pgrp ...": comm may hold spaces and parentheses
        fields = stat[stat.rindex(")") + 2 :].split()
        if int(fields[2]) == pgid and fields[0] not in ("Z", "X"):
            pids.append(int(entry.name))
    return pids


def left_in_group(pgid: int, wait: float = 10.0) -> list[int]:
    """Members of group ``pgid`` still alive after ``wait`` s (dying ones get that long)."""
    deadline = time.monotonic() + wait
    while True:
        left = group_members(pgid)
        if not left or time.monotonic() > deadline:
            return left
        time.sleep(0.05)


def kill_group(pgid: int) -> None:
    with contextlib.suppress(ProcessLookupError, PermissionError):
        os.killpg(pgid, signal.SIGKILL)


@contextlib.contextmanager
def started(
    args: Sequence[str],
    *,
    log: Path,
    env: dict[str, str] | None = None,
    cwd: Path | None = None,
) -> Iterator[subprocess.Popen[str]]:
    """``ocptune *args`` in a new session (in ``cwd``, default the repository), stdout
    piped, stderr to ``log``; killed on exit."""
    with open(log, "w") as err:
        proc = subprocess.Popen(
            [*OCPTUNE, *args],
            stdout=subprocess.PIPE,
            stderr=err,
            text=True,
            cwd=ROOT if cwd is None else cwd,
            env={**os.environ, **(env or {})},
            start_new_session=True,
        )
        try:
            yield proc
        finally:
            kill_group(proc.pid)
            proc.wait(timeout=30)
            if proc.stdout is not None:
                proc.stdout.close()


def run(args: Sequence[str], *, timeout: float, log: Path) -> tuple[int, str]:
    """``ocptune *args`` to its end (at most ``timeout`` s): exit status and stdout.

    Asserts that no process of its group is left once it exited.
    """
    with started(args, log=log) as proc:
        try:
            out, _ = proc.communicate(timeout=timeout)
        except subprocess.TimeoutExpired:
            raise AssertionError(
                f"`ocptune {' '.join(args)}` did not end within {timeout} s; its log:\n"
                + log.read_text()[-3000:]
            ) from None
        left = left_in_group(proc.pid)
        assert not left, f"processes left behind: {left}"
        return proc.returncode, out
