"""No storage password in any message, log record, output or stored attribute.

Every ``ocptune`` command that takes ``--storage`` (tune, worker, report, validate) runs as a
real subprocess at ``--log-level DEBUG`` against a server that refuses the connection (the
local PostgreSQL, asked for a database it does not have), one that does not exist (a closed
port), an unparsable URL and a URL with the password in its query; stdout and stderr must not
show the password, decoded or URL-encoded. (The local server uses trust auth, so it does not
check passwords: a missing database is how it refuses. A host name that does not resolve is
not used: resolving it would ask the machine's DNS server; a socket directory that does not
exist stands for it, in-process.) The library functions are called in-process with every log
record captured at DEBUG, SQLAlchemy's own included. A successful run with a password in the
URL (trust auth accepts any) stores none in the study and prints none.
"""

from __future__ import annotations

import json
import logging
import os
import signal
import subprocess
import sys
import traceback
import uuid
from collections.abc import Iterator, Sequence
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import optuna
import pytest

from ocptune.storage import StorageError, budget_lock, has_schema, make_storage
from ocptune.tuner.runner import existing_spec, tune
from ocptune.tuner.spec import StudySpec
from tests.conftest import PG_URL

pytestmark = pytest.mark.filterwarnings("ignore:Heartbeat of storage:UserWarning")

SECRET = "S3CRET"  # what must never be shown: the password contains it
PASSWORD = f"{SECRET}@pw/1"  # '@' and '/' must be quoted in a URL
QUOTED = f"{SECRET}%40pw%2F1"

_PG = PG_URL.split("://", 1)[1].split("@", 1)[1]  # host:port/database of the test server
_HOST = _PG.split("/", 1)[0]
_AUTH = f"postgres:{QUOTED}"
REFUSED = f"postgresql://{_AUTH}@{_HOST}/ocptune_no_such_database"
CLOSED = f"postgresql://{_AUTH}@127.0.0.1:1/test"
NO_SOCKET = f"postgresql://{_AUTH}@/test?host=/nonexistent-ocptune-socket-dir"
UNPARSABLE = f"postgresql://{_AUTH}@{_HOST.split(':')[0]}:notaport/test"
IN_QUERY = f"postgresql://postgres@{_HOST}/ocptune_no_such_database?password={QUOTED}"
PSYCOPG2 = f"postgresql+psycopg2://{_AUTH}@{_HOST}/ocptune_no_such_database"
FAILING = {"refused": REFUSED, "closed-port": CLOSED, "unparsable": UNPARSABLE, "query": IN_QUERY}
ALL_FAILING = [*FAILING.values(), NO_SOCKET, PSYCOPG2]
#: a URL that works: the server's trust auth accepts any password for `postgres`
WORKING = f"postgresql://{_AUTH}@{_PG}"

QUICK = ("--scenarios", "pendulum1", "--sim-time", "0.2", "--horizon-bounds", "3,6")
_TIMEOUT_S = 240


def _no_secret(*texts: str) -> None:
    for text in texts:
        assert SECRET not in text and QUOTED not in text, text


def run_cli(argv: Sequence[str], cwd: Path, timeout: float = _TIMEOUT_S) -> tuple[int, str, str]:
    """``python -m ocptune.service *argv`` in its own process group, killed whole on timeout."""
    proc = subprocess.Popen(
        [sys.executable, "-m", "ocptune.service", *argv],
        cwd=cwd,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,
    )
    try:
        out, err = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.communicate()
        raise
    return proc.returncode, out, err


def _argv(command: str, url: str, study: str, out: Path, trial: int = 0) -> list[str]:
    tail = {
        "tune": ["--trials", "2", *QUICK],
        "worker": [],
        "report": ["--out", str(out)],
        "validate": ["--trial", str(trial), "--scenarios", "pendulum1", "--sim-time", "0.2"],
    }[command]
    return [command, "--study", study, "--storage", url, *tail]


COMMANDS = ("tune", "worker", "report", "validate")


def test_failing_storages_show_no_password_in_any_command(tmp_path: Path) -> None:
    """Every command × every failing URL at DEBUG, with --json for every other pair; and
    each command at the default log level, against the refusing server: one error line."""
    debug = []
    for i, command in enumerate(COMMANDS):
        for j, url in enumerate(FAILING.values()):
            json_flag = ["--json"] if (i + j) % 2 else []
            argv = _argv(command, url, "s", tmp_path / "out")
            debug.append(["--log-level", "DEBUG", *argv, *json_flag])
    plain = [_argv(command, REFUSED, "s", tmp_path / "out") for command in COMMANDS]
    with ThreadPoolExecutor(max_workers=3) as pool:
        results = list(pool.map(lambda a: run_cli(a, tmp_path, timeout=120), debug + plain))
    for argv, (code, out, err) in zip(debug + plain, results, strict=True):
        _no_secret(out, err)
        assert code != 0 and out == "", (argv, err)
        assert err.strip().splitlines()[-1].startswith("error: "), (argv, err)
    for argv, (code, _, err) in zip(plain, results[len(debug) :], strict=True):
        assert err.startswith("error: ") and len(err.strip().splitlines()) == 1, (argv, err)
        assert "ocptune_no_such_database" in err and "does not exist" in err
        # 2 today (the commands map StorageError to 2); 1 once the environment-error
        # contract lands (StorageUnavailableError is a ConnectionError, not bad input)
        assert code in (1, 2)
    assert list(tmp_path.iterdir()) == []  # nothing was created, not even a SQLite file


# ---- in-process: every record at DEBUG, every exception with its whole chain ---------------


@pytest.fixture
def records(caplog: pytest.LogCaptureFixture) -> pytest.LogCaptureFixture:
    caplog.set_level(logging.DEBUG)
    caplog.set_level(logging.DEBUG, logger="sqlalchemy")  # the pool logs each connection
    return caplog


def _records_have_no_secret(caplog: pytest.LogCaptureFixture) -> None:
    formatter = logging.Formatter()
    for r in caplog.records:
        exc = formatter.formatException(r.exc_info) if r.exc_info else ""
        _no_secret(r.getMessage(), repr(r.args), r.exc_text or "", exc)


def _raises_without_secret(call: Any) -> StorageError:
    with pytest.raises(StorageError) as info:
        call()
    _no_secret("".join(traceback.format_exception(info.value)))  # the causes too
    return info.value


@pytest.mark.parametrize("url", ALL_FAILING)
def test_library_openers_show_no_password(
    url: str, records: pytest.LogCaptureFixture, tmp_path: Path
) -> None:
    from ocptune.service.cli.tuner_commands import _open_study  # report's and validate's

    _raises_without_secret(lambda: make_storage(url))
    _raises_without_secret(lambda: make_storage(url, create_tables=True))
    _raises_without_secret(lambda: has_schema(url))
    _raises_without_secret(lambda: existing_spec("s", url))
    _raises_without_secret(lambda: _open_study("s", url))
    _raises_without_secret(lambda: tune("s", url, StudySpec(), artifact_dir=tmp_path))

    def lock() -> None:
        with budget_lock(url, "s", timeout=5):
            pass

    _raises_without_secret(lock)
    _records_have_no_secret(records)


def test_a_working_url_logs_no_password(pg_url: str, records: pytest.LogCaptureFixture) -> None:
    for url in (WORKING, WORKING.replace("postgresql://", "postgresql+psycopg2://")):
        storage = make_storage(url, create_tables=True)
        assert isinstance(storage.get_all_studies(), list)
        with budget_lock(url, f"lock-{uuid.uuid4().hex}", timeout=5):
            pass
    assert any(r.name.startswith("sqlalchemy.pool") for r in records.records)  # it did log
    _records_have_no_secret(records)


# ---- a successful run with a password in the URL -----------------------------------------


@pytest.fixture
def study_name(pg_url: str) -> Iterator[str]:
    name = f"secrets-{uuid.uuid4().hex[:8]}"
    yield name
    try:
        optuna.delete_study(study_name=name, storage=make_storage(pg_url))
    except KeyError:
        pass


#: evaluated first, so one trial is COMPLETE whatever the sampler draws for the other (the
#: worker's sampler seed is its process id): a drawn N_int = 1, a fifth of the first draws,
#: fails its first solves and is PRUNED, so both trials were in 1 run of 25; this one converged
#: in all 54 solves, where 1 fallback is tolerated
KNOWN_GOOD = [{"n_nodes": 1, "borders": [0, 0.5, 1.5, 3.5]}]


def test_a_successful_run_stores_and_prints_no_password(tmp_path: Path, study_name: str) -> None:
    out_dir = tmp_path / "report"
    enqueue = tmp_path / "enqueue.json"
    enqueue.write_text(json.dumps(KNOWN_GOOD))
    code, out, err = run_cli(
        [
            *("--log-level", "DEBUG", *_argv("tune", WORKING, study_name, out_dir)),
            *("--workers", "1", "--artifacts", str(tmp_path / "art"), "--json"),
            *("--enqueue", str(enqueue)),
        ],
        tmp_path,
    )
    assert code == 0, err
    _no_secret(out, err)
    summary = json.loads(out)
    assert summary["storage"] == f"postgresql://postgres:***@{_PG}"

    storage = make_storage(PG_URL)
    study = optuna.load_study(study_name=study_name, storage=storage)
    stored = [study.user_attrs, storage.get_study_system_attrs(study._study_id)]
    for t in study.get_trials(deepcopy=False):
        stored += [t.user_attrs, t.system_attrs, t.params]
    _no_secret(json.dumps(stored, default=str))
    complete = [t.number for t in study.trials if t.state.name == "COMPLETE"]
    assert complete, "the enqueued known-good trial must complete"

    calls = [
        [*_argv("tune", WORKING, study_name, out_dir), "--workers", "1"],  # resumes; readable
        [*_argv("worker", WORKING, study_name, out_dir), "--json"],  # the budget is met
        [*_argv("report", WORKING, study_name, out_dir), "--json"],
        [*_argv("validate", WORKING, study_name, out_dir, trial=complete[0]), "--json"],
    ]
    with ThreadPoolExecutor(max_workers=2) as pool:
        results = list(pool.map(lambda a: run_cli(["--log-level", "DEBUG", *a], tmp_path), calls))
    for argv, (code, out, err) in zip(calls, results, strict=True):
        assert code == 0, (argv, err)
        _no_secret(out, err)
    assert f"in postgresql://postgres:***@{_PG}" in results[0][1]  # the readable summary
    files = [p for p in out_dir.rglob("*") if p.is_file()]
    assert any(p.name == "summary.json" for p in files)
    for path in files:
        _no_secret(path.read_bytes().decode("utf-8", "replace"))
