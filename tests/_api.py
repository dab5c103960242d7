"""``ocptune serve`` as a real process on a free port, and a database of its own.

:func:`served` starts the API (``--port 0``: the kernel picks a free port, which the
server prints in its first line), waits until ``/health`` answers, yields the base URL and
kills the server's process group whatever happens. :func:`own_database` makes a
PostgreSQL database on the test server for a test whose queue workers would otherwise
take other tests' studies, and drops it afterwards.
"""

from __future__ import annotations

import contextlib
import re
import threading
import time
import uuid
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import sqlalchemy

from ocptune.storage import make_storage
from tests._procs import started

_ADDRESS = re.compile(r"ocptune API on (http://\S+?)/ ")


@contextlib.contextmanager
def served(
    storage: str,
    log: Path,
    *,
    token: str | None = "test-token",
    env: dict[str, str] | None = None,
    args: tuple[str, ...] = (),
    timeout: float = 60.0,
    pids: list[int] | None = None,
) -> Iterator[str]:
    """The base URL (``http://127.0.0.1:PORT``) of ``ocptune serve`` on ``storage``; the
    server's process id is appended to ``pids`` (for a look at its ``/proc`` entry)."""
    environment = {"OCPTUNE_API_TOKEN": token or "", **(env or {})}
    argv = ["--log-level", "INFO", "serve", "--port", "0", "--storage", storage, *args]
    with started(argv, log=log, env=environment) as proc:
        if pids is not None:
            pids.append(proc.pid)
        assert proc.stdout is not None
        line = proc.stdout.readline()
        match = _ADDRESS.search(line)
        if match is None:
            proc.wait(timeout=30)
            raise AssertionError(f"the server did not start: {line!r}\n{log.read_text()[-3000:]}")
        base = match.group(1)
        # uvicorn's access lines go to stdout: a pipe nobody read filled after ~1,100
        # requests and the server stopped answering
        threading.Thread(
            target=_copy, args=(proc.stdout, log.with_suffix(".out")), daemon=True
        ).start()
        deadline = time.monotonic() + timeout
        while True:
            try:
                if httpx.get(f"{base}/health", timeout=5).status_code == 200:
                    break
            except httpx.TransportError:
                pass
            if time.monotonic() > deadline or proc.poll() is not None:
                raise AssertionError(f"no /health within {timeout} s:\n{log.read_text()[-3000:]}")
            time.sleep(0.05)
        yield base


def _copy(stream: Any, path: Path) -> None:
    with open(path, "w") as out, contextlib.suppress(ValueError, OSError):  # closed at exit
        for line in stream:
            out.write(line)
            out.flush()


@contextlib.contextmanager
def own_database(pg_url: str, prefix: str) -> Iterator[str]:
    """The URL of a new database ``<prefix>_<random>`` on ``pg_url``'s server, with the
    study schema; dropped (``WITH (FORCE)``) afterwards."""
    db = f"{prefix}_{uuid.uuid4().hex[:10]}"
    admin = sqlalchemy.create_engine(pg_url, isolation_level="AUTOCOMMIT")
    with admin.connect() as conn:
        conn.execute(sqlalchemy.text(f'CREATE DATABASE "{db}"'))
    url = sqlalchemy.make_url(pg_url).set(database=db).render_as_string(hide_password=False)
    try:
        make_storage(url, create_tables=True).engine.dispose()
        yield url
    finally:
        with admin.connect() as conn:
            conn.execute(sqlalchemy.text(f'DROP DATABASE IF EXISTS "{db}" WITH (FORCE)'))
        admin.dispose()
