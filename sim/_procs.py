"""Child processes that die with their parent (shared by ``sim.survey`` and ``tuner``)."""

from __future__ import annotations

import ctypes
import os
import signal

__all__ = ["die_with_parent"]

_PR_SET_PDEATHSIG = 1  # linux/prctl.h


def die_with_parent(parent_pid: int) -> None:
    """SIGKILL this process when its parent dies (Linux; elsewhere a no-op).

    Call it first thing in a child started by ``parent_pid``: a solve that never returns
    ignores every signal but SIGKILL, so a child must not outlive the process that would
    kill it.
    """
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(_PR_SET_PDEATHSIG, int(signal.SIGKILL), 0, 0, 0)
    except (OSError, AttributeError):  # not Linux
        return
    if os.getppid() != parent_pid:  # it died before prctl took effect
        os._exit(1)
