"""No output shows a storage URL's password, whatever the URL's shape (issue 26, items 1, 7).

Fault testing found the whole text of a storage URL that does not parse printed, password
included, in the API's 503 bodies, its start-up warning, the CLI and ``ocptune dashboard``:
``postgresql//postgres:<password>@…``, ``postgresql:/…``, ``postgres:PW@host/db`` and a libpq
``host=… password=…`` string. Here every such shape, with passwords holding ``@ : / % =``, goes
through :func:`storage.redact_text`, :func:`storage.redact`, the storage's own messages,
every command that takes ``--storage`` and ``ocptune serve`` (exit 2, one line).
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from ocptune.storage import StorageError, make_storage, parse_url, redact, redact_text

#: the secret is MARK + what hypothesis draws + MARK_END: neither marker is in any URL's
#: other parts, so finding either in an output is a leak of (a part of) the secret
MARK, MARK_END = "Kq7", "Wz3"
SPECIAL = "@:/%="


def shapes(password: str) -> dict[str, str]:
    """Storage URLs carrying ``password``: unparseable shapes first, then valid ones."""
    return {
        "no colon": f"postgresql//postgres:{password}@127.0.0.1:5432/test",
        "one slash": f"postgresql:/postgres:{password}@127.0.0.1:5432/test",
        "no scheme": f"postgres:{password}@127.0.0.1/test",
        "libpq": f"host=127.0.0.1 port=5432 user=postgres password={password} dbname=test",
        "libpq quoted": f"host=127.0.0.1 password='{password}' dbname=test",
        "unknown scheme": f"mongodb://postgres:{password}@127.0.0.1/test",
        "query": f"postgresql://postgres@127.0.0.1:1/test?password={password}",
        "valid": f"postgresql://postgres:{password}@127.0.0.1:1/test",
    }


def leaks(text: str) -> bool:
    return MARK in text or MARK_END in text


passwords = st.text(alphabet=SPECIAL + "aZ09", min_size=0, max_size=12).map(
    lambda middle: MARK + middle + MARK_END
)


@settings(max_examples=150, deadline=None)
@given(password=passwords)
def test_no_shape_shows_its_password(password: str) -> None:
    for name, url in shapes(password).items():
        for shown in (redact_text(url), redact(url), redact_text(f"error: '{url}' (x)")):
            assert not leaks(shown), (name, url, shown)
        try:
            parse_url(url)
        except StorageError as exc:
            assert not leaks(str(exc)), (name, url, str(exc))


def test_the_user_and_the_host_stay_readable() -> None:
    pw = f"{MARK}@:/%={MARK_END}"
    got = {name: redact_text(url) for name, url in shapes(pw).items()}
    assert got["no colon"] == "postgresql//postgres:***@127.0.0.1:5432/test"
    assert got["one slash"] == "postgresql:/postgres:***@127.0.0.1:5432/test"
    assert got["no scheme"] == "postgres:***@127.0.0.1/test"
    assert got["libpq"] == "host=127.0.0.1 port=5432 user=postgres password=*** dbname=test"
    assert got["valid"] == "postgresql://postgres:***@127.0.0.1:1/test"
    # what has no password is left as it is, and a redacted URL passes unchanged
    for plain in ("postgresql://postgres@127.0.0.1/test", "sqlite:///ocptune.db"):
        assert redact_text(plain) == plain
    assert redact_text(got["valid"]) == got["valid"]


def test_the_storage_refuses_each_shape_without_its_password() -> None:
    """Refused at parsing, or (``query``, ``valid``: port 1) by the driver, whose message
    quotes the host: SQLAlchemy ends the password at its first ``@`` and takes the rest as
    the host name."""
    pw = f"{MARK}@:/%={MARK_END}"
    for name, url in shapes(pw).items():
        with pytest.raises(StorageError) as info:
            make_storage(url)
        assert not leaks(str(info.value)), (name, str(info.value))
        assert "***" in str(info.value), (name, str(info.value))


def _cli(args: list[str], cwd: Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "ocptune.service", "--log-level", "DEBUG", *args],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=cwd,
    )


# every command reads the URL through storage.parse_url: two shapes here, all of them above
@pytest.mark.parametrize("shape", ["no colon", "libpq"])
def test_every_command_refuses_an_unparseable_url_in_one_line_without_its_password(
    shape: str, tmp_path: Path
) -> None:
    """``serve`` too: exit 2 and one line, not an API that answers 503 with the URL."""
    url = shapes(f"{MARK}@:/%={MARK_END}")[shape]
    calls = [
        ["serve", "--port", "0", "--storage", url],
        ["tune", "--study", "s", "--storage", url, "--trials", "1"],
        ["worker", "--study", "s", "--storage", url],
        ["report", "--study", "s", "--storage", url, "--out", str(tmp_path / "r")],
        ["validate", "--study", "s", "--storage", url, "--trial", "0"],
        ["dashboard", "--storage", url, "--port", "0"],
    ]
    for argv in calls:
        proc = _cli(argv, tmp_path)
        assert not leaks(proc.stdout + proc.stderr), (argv, proc.stdout, proc.stderr)
        assert proc.returncode == 2, (argv, proc.returncode, proc.stderr)
        # at DEBUG the traceback of the refusal may follow; the last line is the error
        assert proc.stderr.strip().splitlines()[-1].startswith("error: "), (argv, proc.stderr)
    assert list(tmp_path.iterdir()) == [], "a refused command created files"
    # at the default level, one line
    proc = subprocess.run(
        [sys.executable, "-m", "ocptune.service", *calls[0]],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 2 and proc.stdout == "", (proc.stdout, proc.stderr)
    (line,) = proc.stderr.strip().splitlines()
    assert line.startswith("error: Cannot parse the storage URL") and "***" in line, line


_APP = """
import sys, uvicorn
from ocptune.service.api import Settings, create_app
app = create_app(Settings(storage=sys.argv[1], api_token="tok-{mark}"))
uvicorn.run(app, host="127.0.0.1", port=int(sys.argv[2]), log_level="debug")
"""


def test_an_app_built_on_an_unparseable_url_shows_its_password_nowhere(tmp_path: Path) -> None:
    """``create_app`` on such a URL (``serve`` refuses it; an embedding or ``uvicorn
    --factory`` does not): every route's body and headers, of every status, the OpenAPI
    document and the server's log, over a real socket."""
    import socket
    import time

    import httpx

    url = shapes(f"{MARK}@:/%={MARK_END}")["no colon"]
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    log = tmp_path / "api.log"
    with log.open("w") as out:
        proc = subprocess.Popen(
            [sys.executable, "-c", _APP.format(mark="x"), url, str(port)],
            stdout=out,
            stderr=subprocess.STDOUT,
            cwd=tmp_path,
        )
    try:
        base = f"http://127.0.0.1:{port}"
        deadline = time.monotonic() + 60
        while True:
            try:
                httpx.get(f"{base}/health", timeout=5)
                break
            except httpx.TransportError:
                assert proc.poll() is None and time.monotonic() < deadline, log.read_text()
                time.sleep(0.2)
        auth = {"Authorization": "Bearer tok-x"}
        calls = [
            ("GET", "/health", {}),
            ("GET", "/ready", {}),
            ("GET", "/studies", {}),
            ("GET", "/studies/s", {}),
            ("GET", "/studies/s/trials", {}),
            ("GET", "/studies/s/trials/0", {}),
            ("GET", "/studies/s/trials/99999999999999999999", {}),
            ("POST", "/studies", {"json": {"name": "s"}, "headers": auth}),
            ("POST", "/studies", {"json": {"name": "s", "n_trials": 1}, "headers": auth}),
            ("DELETE", "/studies/s", {"headers": auth}),
            ("POST", "/studies/s/pause", {"headers": auth}),
            ("GET", "/problems", {}),
            ("GET", "/openapi.json", {}),
            ("GET", "/docs", {}),
            ("GET", "/no-such-route", {}),
        ]
        statuses = set()
        with httpx.Client(base_url=base, timeout=60) as client:
            for method, path, kwargs in calls:
                r = client.request(method, path, **kwargs)
                statuses.add(r.status_code)
                text = r.text + "".join(f"{k}: {v}" for k, v in r.headers.items())
                assert not leaks(text), (method, path, r.status_code, text)
        assert {200, 404, 503} <= statuses, statuses  # it answered, and said it was down
    finally:
        proc.terminate()
        proc.wait(timeout=30)
    text = log.read_text()
    assert "***" in text and not leaks(text), text[-3000:]
