"""``ocptune dashboard``: optuna-dashboard on a study that real workers filled, in a browser.

A study is created and filled by ``ocptune tune`` with two worker processes (SQLite in a
temporary directory); ``ocptune dashboard`` serves it as a subprocess on a port the system
picks (``--port 0``, the address read from its output); headless Chromium (Debian's
``/usr/bin/chromium``, driven by playwright) opens it and must find the study, its two
metric names and its trials, and the dashboard must hand out a trial's trajectory file
byte for byte as the artifact store holds it. The screenshots are kept in
``$OCPTUNE_TEST_ARTIFACTS`` (default ``.ocptune/test-artifacts/``). The browser test is
skipped only where Chromium or playwright is missing (``.ci/run`` installs both).

Also: a non-loopback ``--host`` is refused without ``--allow-remote`` before anything is
opened; a taken port is an error of the environment (exit 1); a storage password shows
nowhere; SIGTERM ends the server with 143.
"""

from __future__ import annotations

import contextlib
import os
import re
import select
import shutil
import signal
import socket
import subprocess
import time
import urllib.error
import urllib.parse
import urllib.request
import uuid
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import optuna
import pytest
import sqlalchemy

from ocptune.service.cli import main
from ocptune.service.cli.dashboard_commands import is_loopback
from ocptune.storage import make_storage
from tests._procs import ROOT, left_in_group, run, started

CHROMIUM = Path("/usr/bin/chromium")
#: what headless Chromium needs on this machine (root, no GPU, no network but loopback)
CHROMIUM_FLAGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
]
METRIC_NAMES = ("J1 solve-time ratio", "J2 cost ratio")
N_TRIALS = 6
_SERVED = re.compile(r"on (http://\S+/dashboard/) ")
_WAIT_S = 60.0  # start-up of a subprocess [s]


def _test_artifacts() -> Path:
    return Path(os.environ.get("OCPTUNE_TEST_ARTIFACTS", ROOT / ".ocptune" / "test-artifacts"))


def _served_url(proc: subprocess.Popen[str], log: Path) -> tuple[str, str]:
    """The address the dashboard prints once it listens, and that line (its first)."""
    assert proc.stdout is not None
    ready, _, _ = select.select([proc.stdout], [], [], _WAIT_S)
    line = proc.stdout.readline() if ready else ""
    match = _SERVED.search(line)
    assert match, f"no address printed within {_WAIT_S} s: {line!r}; log:\n{log.read_text()}"
    return match.group(1), line


def _get(url: str, timeout: float = 10.0) -> bytes:
    with urllib.request.urlopen(url, timeout=timeout) as response:
        return bytes(response.read())


def _wait_until_it_answers(url: str) -> None:
    deadline = time.monotonic() + _WAIT_S
    while True:
        try:
            _get(url, timeout=2.0)
            return
        except (urllib.error.URLError, OSError):
            if time.monotonic() > deadline:
                raise
            time.sleep(0.1)


@pytest.fixture(scope="module")
def filled(tmp_path_factory: pytest.TempPathFactory) -> tuple[str, str]:
    """(storage URL, study name) of a study that ``ocptune tune`` ran with two workers."""
    tmp = tmp_path_factory.mktemp("dashboard-study")
    url, name = f"sqlite:///{tmp / 'study.db'}", f"dash-{uuid.uuid4().hex[:8]}"
    status, out = run(
        [
            *("tune", "--study", name, "--storage", url, "--scenarios", "pendulum1"),
            *("--sim-time", "0.2", "--trials", str(N_TRIALS), "--workers", "2"),
        ],
        timeout=240,
        log=tmp / "tune.log",
    )
    assert status == 0, out + (tmp / "tune.log").read_text()
    return url, name


@contextlib.contextmanager
def _browser(user_data_dir: Path) -> Iterator[Any]:
    """A playwright page in headless Chromium with a fresh profile; skips if either is missing."""
    if not CHROMIUM.exists():
        pytest.skip(f"{CHROMIUM} is missing (apt-get install chromium; .ci/run installs it)")
    try:
        from playwright.sync_api import sync_playwright
    except ImportError:
        pytest.skip("playwright is not installed (pip install -e '.[test]')")
    with sync_playwright() as pw:
        context = pw.chromium.launch_persistent_context(
            str(user_data_dir),
            executable_path=str(CHROMIUM),
            headless=True,
            args=CHROMIUM_FLAGS,
            viewport={"width": 1400, "height": 900},
        )
        try:
            page = context.new_page()
            page.set_default_timeout(30_000)  # one page's content [ms]
            yield page
        finally:
            context.close()


def _processes_using(marker: str) -> list[int]:
    """Live processes whose command line contains ``marker`` (the browser's profile dir)."""
    pids = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            with contextlib.suppress(OSError):
                if marker.encode() in (entry / "cmdline").read_bytes():
                    pids.append(int(entry.name))
    return pids


def _keep(shot: Path) -> None:
    kept = _test_artifacts()
    kept.mkdir(parents=True, exist_ok=True)
    shutil.copy2(shot, kept / shot.name)


@pytest.mark.browser
def test_the_dashboard_shows_a_study_that_workers_filled_in_a_browser(
    filled: tuple[str, str], tmp_path: Path
) -> None:
    url, name = filled
    storage = make_storage(url)
    study = optuna.load_study(study_name=name, storage=storage)
    trials = study.get_trials(deepcopy=False)
    assert len(trials) >= N_TRIALS
    profile = tmp_path / "chromium-profile"
    log = tmp_path / "dashboard.log"
    with started(["dashboard", "--storage", url, "--port", "0"], log=log) as proc:
        base, _ = _served_url(proc, log)
        _wait_until_it_answers(base.replace("/dashboard/", "/api/meta"))
        with _browser(profile) as page:
            page.goto(base)
            page.get_by_text(name, exact=False).first.wait_for()
            page.screenshot(path=tmp_path / "dashboard-studies.png")

            page.get_by_text(name, exact=False).first.click()
            page.wait_for_url(re.compile(r"/dashboard/studies/\d+$"))
            study_url = page.url
            for metric in METRIC_NAMES:  # the Pareto front's axis selectors
                page.get_by_text(metric, exact=True).first.wait_for()
            page.screenshot(path=tmp_path / "dashboard-study.png")

            page.goto(study_url + "/trials")
            page.get_by_text(f"{len(trials)} Trials", exact=True).wait_for()
            for trial in trials:
                assert page.get_by_text(f"Trial {trial.number}", exact=True).count() >= 1
            page.screenshot(path=tmp_path / "dashboard-trials.png")
        study_id = int(study_url.rsplit("/", 1)[1])
        assert study_id == storage.get_study_id_from_name(name)
        # a trajectory file through the dashboard, as the store holds it: the artifact
        # store reached the dashboard
        first = next(t for t in trials if t.user_attrs.get("artifacts"))
        artifact_id = next(iter(first.user_attrs["artifacts"].values()))
        body = _get(
            base.replace("/dashboard/", f"/artifacts/{study_id}/{first._trial_id}/") + artifact_id
        )
        on_disk = Path(url.removeprefix("sqlite:///")).parent / "ocptune-artifacts" / artifact_id
        assert body == on_disk.read_bytes()
    assert not left_in_group(proc.pid), "the dashboard left processes behind"
    assert not _processes_using(str(profile)), "Chromium left processes behind"
    for shot in ("dashboard-studies.png", "dashboard-study.png", "dashboard-trials.png"):
        assert (tmp_path / shot).stat().st_size > 10_000
        _keep(tmp_path / shot)


# ---- what it refuses, and how it ends ---------------------------------------------------


@pytest.mark.parametrize(
    ("host", "loopback"),
    [
        ("localhost", True),
        ("127.0.0.1", True),
        ("127.3.2.1", True),
        ("::1", True),
        ("[::1]", True),
        ("0.0.0.0", False),
        ("::", False),
        ("192.168.1.10", False),
        ("dashboard.example.org", False),
    ],
)
def test_loopback_hosts(host: str, loopback: bool) -> None:
    assert is_loopback(host) is loopback


def test_a_remote_host_is_refused_before_the_storage_is_opened(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    missing = f"sqlite:///{tmp_path / 'none.db'}"
    status = main(["dashboard", "--storage", missing, "--host", "0.0.0.0"])
    err = capsys.readouterr().err
    assert status == 2
    assert "--allow-remote" in err and "no authentication" in err, err
    assert not (tmp_path / "none.db").exists()


@pytest.mark.parametrize(
    ("args", "expected"),
    [
        (["--port", "70000"], "`0 <= --port <= 65535` must hold, but got 70000."),
        (["--artifacts", "not-a-dir"], "`--artifacts` must name a directory"),
    ],
)
def test_bad_input_exits_2(
    filled: tuple[str, str],
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    args: list[str],
    expected: str,
) -> None:
    args = [a.replace("not-a-dir", str(tmp_path / "none")) for a in args]
    assert main(["dashboard", "--storage", filled[0], *args]) == 2
    assert expected in capsys.readouterr().err


def test_a_taken_port_is_an_error_of_the_environment(
    filled: tuple[str, str], tmp_path: Path
) -> None:
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        log = tmp_path / "err.log"
        status, out = run(
            ["dashboard", "--storage", filled[0], "--port", str(port)], timeout=60, log=log
        )
    err = log.read_text()
    assert status == 1, out + err
    assert err.startswith(f"error: cannot listen on 127.0.0.1:{port}: ") and "Traceback" not in err


SECRET = "S3CRET"
PASSWORD = f"{SECRET}@pw/1"


def test_no_password_shown_and_sigterm_ends_it(pg_url: str, tmp_path: Path) -> None:
    # the local server's trust auth accepts any password
    with_password = sqlalchemy.make_url(pg_url).set(password=PASSWORD)
    url = with_password.render_as_string(hide_password=False)
    log = tmp_path / "dashboard.log"
    args = ["--log-level", "DEBUG", "dashboard", "--storage", url, "--port", "0"]
    with started(args, log=log) as proc:
        base, line = _served_url(proc, log)
        _wait_until_it_answers(base)
        proc.send_signal(signal.SIGTERM)
        out, _ = proc.communicate(timeout=30)
        assert proc.returncode == 143, log.read_text()
    shown = line + out + log.read_text()
    assert "interrupted (SIGTERM)" in shown
    assert SECRET not in shown and "S3CRET%40" not in shown
    assert "postgres:***@" in shown

    refused = with_password.set(database="ocptune_no_such_database")
    refused_url = refused.render_as_string(hide_password=False)
    status, out = run(
        ["--log-level", "DEBUG", "dashboard", "--storage", refused_url, "--port", "0"],
        timeout=60,
        log=log,
    )
    assert status == 1
    assert SECRET not in out + log.read_text() and "ocptune_no_such_database" in log.read_text()


def test_a_request_naming_another_host_is_refused(tmp_path: Path) -> None:
    """DNS rebinding (issue 26, item 16): a page of evil.example that resolves to 127.0.0.1
    reached optuna-dashboard's unauthenticated API, DELETE included. Only localhost, IP
    addresses and --allowed-host names are answered."""
    url = f"sqlite:///{tmp_path / 'd.db'}"
    make_storage(url, create_tables=True)
    log = tmp_path / "dashboard.log"
    args = ["dashboard", "--storage", url, "--port", "0", "--allowed-host", "dash.example"]
    with started(args, log=log) as proc:
        base, _ = _served_url(proc, log)
        _wait_until_it_answers(base)
        parts = urllib.parse.urlsplit(base)
        port, origin = parts.port, f"{parts.scheme}://{parts.netloc}"
        for host, status in [
            ("evil.example", 403),
            (f"evil.example:{port}", 403),
            (f"localhost:{port}", 200),
            (f"127.0.0.1:{port}", 200),
            (f"dash.example:{port}", 200),
        ]:
            request = urllib.request.Request(f"{origin}/api/studies", headers={"Host": host})
            try:
                with urllib.request.urlopen(request, timeout=10) as response:
                    got = response.status
            except urllib.error.HTTPError as exc:
                got = exc.code
                assert b"not allowed" in exc.read()
            assert got == status, (host, got)
        delete = urllib.request.Request(
            f"{origin}/api/studies/0", method="DELETE", headers={"Host": "evil.example"}
        )
        with pytest.raises(urllib.error.HTTPError) as info:
            urllib.request.urlopen(delete, timeout=10)
        assert info.value.code == 403
