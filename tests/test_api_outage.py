"""The API through a database outage: every route answers 503 with ``Retry-After`` while the
storage is down, and the same routes answer as before once it is back (issue 26, item 3).

``ocptune serve`` runs on the real PostgreSQL behind a loopback proxy (tests/_proxy.py).
Fault testing found 500 "Internal error" on ``GET``/``POST /studies``, ``DELETE``, ``pause``,
a trial and the report's figures once the API had its storage open: Optuna's RDB storage
wraps a lost connection in ``StorageInternalError``.
"""

from __future__ import annotations

import contextlib
import time
import uuid
from pathlib import Path

import httpx
import pytest

from tests._api import served
from tests._proxy import CutProxy

pytestmark = pytest.mark.filterwarnings("ignore::optuna.exceptions.ExperimentalWarning")

TOKEN = "outage-token"
AUTH = {"Authorization": f"Bearer {TOKEN}"}
SPEC = {
    "scenarios": ["pendulum1"],
    "sim_time": 0.3,
    "space": {"intervals": [1, 3], "length_bounds": [0.1, 1.0], "horizon_bounds": [0.3, 2.0]},
}


def _routes(name: str) -> list[tuple[str, str, dict]]:
    other = f"{name}-b"
    return [
        ("GET", "/ready", {}),
        ("GET", "/studies", {}),
        ("GET", f"/studies/{name}", {}),
        ("GET", f"/studies/{name}/trials", {}),
        ("GET", f"/studies/{name}/trials/0", {}),
        ("GET", f"/studies/{name}/pareto", {}),
        ("GET", f"/studies/{name}/report", {}),
        ("POST", "/studies", {"json": {"name": other, **SPEC}, "headers": AUTH}),
        ("POST", f"/studies/{name}/pause", {"headers": AUTH}),
        ("POST", f"/studies/{name}/resume", {"headers": AUTH}),
        ("DELETE", f"/studies/{other}", {"headers": AUTH}),
    ]


def test_every_route_answers_503_while_the_storage_is_down_and_recovers(
    proxied: tuple[str, CutProxy], tmp_path: Path
) -> None:
    url, proxy = proxied
    name = f"outage-{uuid.uuid4().hex[:8]}"
    with (
        served(url, tmp_path / "api.log", token=TOKEN) as base,
        httpx.Client(base_url=base, timeout=120) as c,
    ):
        try:
            r = c.post("/studies", json={"name": name, **SPEC}, headers=AUTH)
            assert r.status_code == 201, r.text
            up = {(m, p): c.request(m, p, **kw).status_code for m, p, kw in _routes(name)}
            assert all(code < 500 for code in up.values()), up

            proxy.cut()
            for method, path, kwargs in _routes(name) * 2:  # the first and a later request
                r = c.request(method, path, **kwargs)
                assert r.status_code == 503, (method, path, r.status_code, r.text)
                assert r.headers.get("retry-after"), (method, path, dict(r.headers))
                assert "storage" in r.json()["detail"], (method, path, r.text)

            proxy.restore()
            deadline = time.monotonic() + 60
            while c.get("/ready").status_code != 200:
                assert time.monotonic() < deadline, "the API did not recover"
                time.sleep(0.2)
            for method, path, kwargs in _routes(name):
                code = c.request(method, path, **kwargs).status_code
                assert code < 500, (method, path, code)
        finally:
            proxy.restore()
            for study in (name, f"{name}-b"):
                with contextlib.suppress(httpx.HTTPError):  # the test's own failure shows
                    c.delete(f"/studies/{study}", headers=AUTH)
    assert "Traceback" not in (tmp_path / "api.log").read_text()
