"""The HTTP API's contract, from outside: ``ocptune serve`` as a real process, over HTTP.

What a client relies on and can check without reading the code: status codes, error
bodies that name the field (``detail[i].loc``), the bearer token, 404/409/413, pages of
trials against what Optuna itself reads from the storage, the links and times a study and
a trial carry, the figure cache (drawn once per study state, older states removed), a 500
in words when a table of the storage is gone, the OpenAPI document against the app's
routes, ``/ready`` with the database down (and no password anywhere), and ``ocptune
serve``'s start-up line and its refusal of a non-loopback host without a token.

One server per configuration and module (``served``): PostgreSQL in a database of its own
(``own_database``: the queue workers of other tests must not take these studies; a small
body limit), SQLite with protected reads, and a PostgreSQL that is down, without a token.
Tests that touch the lock or the trial queries run on both backends. No worker runs here:
trials are made through Optuna on the same storage.

Bugs these tests found, each fixed with its test: an unknown scenario option located at a
spec field its message happened to name, a negative ``max_check_violation`` accepted,
JSON NaN/Infinity accepted (or a 422 that could not be encoded: 500), and every answer
after the first on a kept-alive connection ~40 ms late (Nagle: the listening socket did
not say it was TCP, so asyncio never set TCP_NODELAY).
"""

from __future__ import annotations

import contextlib
import copy
import json
import re
import socket
import threading
import time
import uuid
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from datetime import UTC, datetime, timedelta
from pathlib import Path
from typing import Any

import httpx
import optuna
import pytest
import sqlalchemy
from optuna.distributions import CategoricalDistribution, FloatDistribution, IntDistribution
from optuna.trial import TrialState

from ocptune.storage import make_storage
from ocptune.tuner import SearchSpace
from tests._api import own_database, served
from tests._procs import run, started

pytestmark = [
    pytest.mark.filterwarnings("ignore::optuna.exceptions.ExperimentalWarning"),
    pytest.mark.filterwarnings("ignore:Heartbeat of storage:UserWarning"),
]

TOKEN = "contract-token"
AUTH = {"Authorization": f"Bearer {TOKEN}"}
JSON = {"Content-Type": "application/json"}
BODY_LIMIT = 2048
SPACE = {
    "nodes": [1, 2],
    "intervals": [1, 3],
    "length_bounds": [0.1, 1.0],
    "horizon_bounds": [0.3, 2.0],
}
#: a cheap valid study (pendulum1, Δt = 0.011 s)
VALID = {"scenarios": ["pendulum1"], "sim_time": 0.3, "space": SPACE, "n_trials": 5}
PASSWORD = "s3cret-pw"
DOWN_URL = f"postgresql://postgres:{PASSWORD}@127.0.0.1:1/test"  # nothing listens on port 1


@dataclass
class Api:
    """A running server: base URL, its storage URL, its log; clients with and without the
    token."""

    base: str
    storage: str
    log: Path
    c: httpx.Client  # sends the token
    anon: httpx.Client  # sends none


@pytest.fixture(scope="module")
def pg_db(pg_url: str) -> Iterator[str]:
    with own_database(pg_url, "test_api_contract") as url:
        yield url


#: one connection per request: a kept-alive one waits 40 ms per answer for the delayed ACK
#: while `ocptune serve` leaves Nagle on (test_a_kept_alive_connection_answers_at_once)
FRESH = httpx.Limits(max_keepalive_connections=0)


def _api(storage: str, log: Path, **kwargs: Any) -> Iterator[Api]:
    with served(storage, log, **kwargs) as base:
        with (
            httpx.Client(base_url=base, headers=AUTH, timeout=60, limits=FRESH) as c,
            httpx.Client(base_url=base, timeout=60, limits=FRESH) as anon,
        ):
            yield Api(base, storage, log, c, anon)


@pytest.fixture(scope="module")
def postgresql_api(pg_db: str, tmp_path_factory: pytest.TempPathFactory) -> Iterator[Api]:
    """PostgreSQL, writes need the token, reads open, a 2 KiB body limit, an artifact dir
    and a figure cache of its own."""
    tmp = tmp_path_factory.mktemp("pg_api")
    env = {
        "OCPTUNE_MAX_BODY_BYTES": str(BODY_LIMIT),
        "OCPTUNE_PROTECT_READS": "false",
        "OCPTUNE_ARTIFACTS": str(tmp / "artifacts"),
        "OCPTUNE_FIGURE_CACHE": str(tmp / "figures"),
    }
    (tmp / "artifacts").mkdir()
    yield from _api(pg_db, tmp / "serve.log", token=TOKEN, env=env)


@pytest.fixture(scope="module")
def sqlite_api(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Api]:
    """SQLite, the token for writes and (OCPTUNE_PROTECT_READS) for reads."""
    tmp = tmp_path_factory.mktemp("sqlite_api")
    env = {"OCPTUNE_PROTECT_READS": "true"}
    yield from _api(f"sqlite:///{tmp / 'api.db'}", tmp / "serve.log", token=TOKEN, env=env)


@dataclass
class Down(Api):
    """A server without a token on a storage that is down; ``out``: its stdout so far."""

    out: list[str]


def _drain(stream: Any, lines: list[str]) -> None:
    with contextlib.suppress(ValueError, OSError):  # closed once the server is killed
        for line in stream:
            lines.append(line)


@pytest.fixture(scope="module")
def down_api(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Down]:
    """PostgreSQL with a password, where nothing listens; no OCPTUNE_API_TOKEN, so every
    write is refused. Started like ``served`` but its stdout (uvicorn's access lines) is
    kept, to be searched for the password too."""
    log = tmp_path_factory.mktemp("down_api") / "serve.log"
    env = {"OCPTUNE_API_TOKEN": "", "OCPTUNE_PROTECT_READS": "false"}
    argv = ["--log-level", "INFO", "serve", "--port", "0", "--storage", DOWN_URL]
    with started(argv, log=log, env=env) as proc:
        assert proc.stdout is not None
        first = proc.stdout.readline()
        match = re.search(r"ocptune API on (http://\S+?)/ ", first)
        assert match, (first, log.read_text())
        out = [first]
        threading.Thread(target=_drain, args=(proc.stdout, out), daemon=True).start()
        base = match.group(1)
        deadline = time.monotonic() + 60
        while True:
            try:
                if httpx.get(f"{base}/health", timeout=5).status_code == 200:
                    break
            except httpx.TransportError:
                assert time.monotonic() < deadline and proc.poll() is None, log.read_text()
                time.sleep(0.05)
        with httpx.Client(base_url=base, timeout=60, limits=FRESH) as anon:
            yield Down(base, DOWN_URL, log, anon, anon, out)


@pytest.fixture(params=["postgresql", "sqlite"])
def api(request: pytest.FixtureRequest) -> Api:
    """Either backend (both send the token on reads: SQLite protects them)."""
    return request.getfixturevalue(f"{request.param}_api")


# ---- helpers ---------------------------------------------------------------------------------


def unique(prefix: str) -> str:
    return f"{prefix}-{uuid.uuid4().hex[:8]}"


def create(api: Api, name: str | None = None, **fields: Any) -> str:
    """A new study of the cheap spec (``fields`` override it); its name."""
    name = name or unique("s")
    r = api.c.post("/studies", json={"name": name, **copy.deepcopy(VALID), **fields})
    assert r.status_code == 201, r.text
    assert r.headers["location"] == f"/studies/{name}"
    return name


def names(api: Api) -> set[str]:
    r = api.c.get("/studies")
    assert r.status_code == 200, r.text
    return {s["name"] for s in r.json()["studies"]}


def detail(r: httpx.Response) -> str:
    body = r.json()
    assert isinstance(body["detail"], str), body
    return body["detail"]


def lengths_of(k: int) -> list[float]:
    """A grid of 1..3 intervals inside SPACE (each 0.31-0.61 s, at most 1.83 s)."""
    return [0.31 + 0.1 * ((k + i) % 4) for i in range(1 + k % 3)]


def synthetic_trial(
    space: SearchSpace, period: float, k: int, *, state: TrialState = TrialState.COMPLETE, **attrs
) -> optuna.trial.FrozenTrial:
    """Trial ``k`` with the parameters a worker would leave for ``lengths_of(k)``
    (``SearchSpace.params_for``) with the distributions the space samples from."""
    lengths = lengths_of(k)
    n = len(lengths)
    params = space.params_for(lengths, period, n_nodes=1 + k % 2)
    t_lo, t_hi = space.horizon_range(n, period)
    dists: dict[str, Any] = {
        "n_nodes": CategoricalDistribution(list(space.nodes)),
        "n_intervals": IntDistribution(*space.intervals),
        f"horizon_k{n}": FloatDistribution(t_lo, t_hi),
        **{f"share_k{n}_{i}": FloatDistribution(0.0, 1.0) for i in range(n - 1)},
    }
    values = [0.5 + k / 100, 2.0 - k / 200] if state == TrialState.COMPLETE else None
    return optuna.trial.create_trial(
        state=state, params=params, distributions=dists, values=values, user_attrs=attrs
    )


def add_trials(api: Api, name: str, trials: list[optuna.trial.FrozenTrial]) -> None:
    storage = make_storage(api.storage)
    try:
        optuna.load_study(study_name=name, storage=storage).add_trials(trials)
    finally:
        storage.engine.dispose()


def period_of(api: Api, name: str) -> float:
    """The study's control period as the API reports it."""
    return float(api.c.get(f"/studies/{name}").json()["control_period"])


def study_space() -> SearchSpace:
    """SPACE as the tuner's `SearchSpace`."""
    return SearchSpace(**{k: tuple(v) for k, v in SPACE.items()})


def set_baseline(api: Api, name: str) -> None:
    """Store a baseline as the first worker does: the study is then ``running``."""
    from ocptune.tuner.study import BASELINE_ATTR, BASELINE_BY_ATTR

    storage = make_storage(api.storage)
    try:
        study = optuna.load_study(study_name=name, storage=storage)
        study.set_user_attr(BASELINE_ATTR, {"pendulum1": {"solve_cpu_time_q95_s": 1e-3}})
        study.set_user_attr(BASELINE_BY_ATTR, "contract-test:1")
    finally:
        storage.engine.dispose()


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("0.0.0.0", 0))
        return s.getsockname()[1]


# ---- 422: every invalid field, at its location, and nothing created --------------------------

_MISSING = object()
_OK_CONFIG = {"n_nodes": 1, "borders": [0, 0.2, 0.6]}

#: (case id "<field>-<what>", fields over the valid spec, the expected loc); every property
#: of StudyCreate and SpaceIn has a case (test_every_field_has_an_invalid_case)
INVALID: list[Any] = [
    ("name-pattern", {"name": "no spaces/or slashes"}, ("body", "name")),
    ("name-leading-dot", {"name": ".hidden"}, ("body", "name")),
    ("name-missing", {"name": _MISSING}, ("body", "name")),
    ("name-type", {"name": 3}, ("body", "name")),
    ("scenarios-unknown", {"scenarios": ["nope"]}, ("body", "scenarios")),
    ("scenarios-empty", {"scenarios": []}, ("body", "scenarios")),
    ("scenarios-type", {"scenarios": "pendulum1"}, ("body", "scenarios")),
    # fault testing: 10,000 copies (130 kB) held a thread 3.7 min and made the study
    ("scenarios-repeated", {"scenarios": ["pendulum1", "pendulum1"]}, ("body", "scenarios")),
    ("scenarios-too-many", {"scenarios": ["pendulum1"] * 40}, ("body", "scenarios")),
    (
        "scenario_options-unknown-scenario",
        {"scenario_options": {"pendulum3": {}}},
        ("body", "scenario_options"),
    ),
    (
        "scenario_options-unknown-option",
        {"scenario_options": {"pendulum1": {"nope": 1}}},
        ("body", "scenario_options"),
    ),
    (
        "scenario_options-deep",
        {"scenario_options": {"pendulum1": {"n_runs": json.loads("[" * 20 + "1" + "]" * 20)}}},
        ("body", "scenario_options"),
    ),
    (
        "scenario_options-type",
        {"scenario_options": {"pendulum1": 3}},
        ("body", "scenario_options", "pendulum1"),
    ),
    ("sim_time-zero", {"sim_time": 0}, ("body", "sim_time")),
    ("sim_time-negative", {"sim_time": -1.0}, ("body", "sim_time")),
    ("sim_time-one-control-period", {"sim_time": 0.015}, ("body", "sim_time")),
    ("sim_time-string", {"sim_time": "0.3"}, ("body", "sim_time")),
    (
        "sim_time-infinite",
        {"sim_time": float("inf")},
        ("body", "sim_time"),
    ),
    ("space-type", {"space": [1, 2]}, ("body", "space")),
    ("space-extra", {"space.bogus": 1}, ("body", "space", "bogus")),
    ("space.nodes-range", {"space.nodes": [5]}, ("body", "space", "nodes")),
    ("space.nodes-empty", {"space.nodes": []}, ("body", "space", "nodes")),
    ("space.nodes-duplicate", {"space.nodes": [1, 1]}, ("body", "space", "nodes")),
    ("space.nodes-float", {"space.nodes": [1.5]}, ("body", "space", "nodes", 0)),
    ("space.intervals-order", {"space.intervals": [3, 1]}, ("body", "space", "intervals")),
    ("space.intervals-too-many", {"space.intervals": [1, 101]}, ("body", "space", "intervals")),
    (
        "space.length_bounds-order",
        {"space.length_bounds": [1.0, 0.1]},
        ("body", "space", "length_bounds"),
    ),
    (
        "space.length_bounds-zero",
        {"space.length_bounds": [0, 1.0]},
        ("body", "space", "length_bounds"),
    ),
    (
        "space.horizon_bounds-order",
        {"space.horizon_bounds": [2.0, 0.3]},
        ("body", "space", "horizon_bounds"),
    ),
    (
        "space.horizon_bounds-string",
        {"space.horizon_bounds": "0.3-2"},
        ("body", "space", "horizon_bounds"),
    ),
    ("space.solvers-unknown", {"space.solvers": ["nope"]}, ("body", "space", "solvers")),
    ("space.solvers-empty", {"space.solvers": []}, ("body", "space", "solvers")),
    ("method-unknown", {"method": "nope"}, ("body", "method")),
    ("solver-unknown", {"solver": "nope"}, ("body", "solver")),
    ("max_iter-zero", {"max_iter": 0}, ("body", "max_iter")),
    ("max_iter-float", {"max_iter": 15.0}, ("body", "max_iter")),
    ("clock-unknown", {"clock": "sun"}, ("body", "clock")),
    ("n_trials-zero", {"n_trials": 0}, ("body", "n_trials")),
    ("n_trials-string", {"n_trials": "3"}, ("body", "n_trials")),
    ("n_trials-huge", {"n_trials": 10**30}, ("body", "n_trials")),
    ("max_iter-huge", {"max_iter": 2**31}, ("body", "max_iter")),
    ("seed-negative", {"seed": -1}, ("body", "seed")),
    ("seed-too-large", {"seed": 2**32}, ("body", "seed")),
    ("seed-bool", {"seed": True}, ("body", "seed")),
    ("max_failure_share-above-one", {"max_failure_share": 1.5}, ("body", "max_failure_share")),
    ("max_failure_share-negative", {"max_failure_share": -0.1}, ("body", "max_failure_share")),
    (
        "max_failure_share-nan",
        {"max_failure_share": float("nan")},
        ("body", "max_failure_share"),
    ),
    (
        "max_check_violation-negative",
        {"max_check_violation": -1.0},
        ("body", "max_check_violation"),
    ),
    (
        "max_check_violation-nan",
        {"max_check_violation": float("nan")},
        ("body", "max_check_violation"),
    ),
    ("max_check_violation-string", {"max_check_violation": "0.5"}, ("body", "max_check_violation")),
    ("n1_as_shooting-string", {"n1_as_shooting": "yes"}, ("body", "n1_as_shooting")),
    ("n1_as_shooting-int", {"n1_as_shooting": 1}, ("body", "n1_as_shooting")),
    ("stop_early-string", {"stop_early": "no"}, ("body", "stop_early")),
    ("constraints-string", {"constraints": "yes"}, ("body", "constraints")),
    ("constraints-int", {"constraints": 1}, ("body", "constraints")),
    ("short_time-not-below-sim_time", {"short_time": 0.3}, ("body", "short_time")),
    ("short_time-string", {"short_time": "5"}, ("body", "short_time")),
    ("short_margin-negative", {"short_margin": -0.1}, ("body", "short_margin")),
    ("short_margin-nan", {"short_margin": float("nan")}, ("body", "short_margin")),
    ("jit-word", {"jit": "yes"}, ("body", "jit")),
    ("jit-int", {"jit": 1}, ("body", "jit")),
    (
        "enqueue-outside-the-space",
        {"enqueue": [_OK_CONFIG, {"n_nodes": 3, "borders": [0, 0.2, 0.6]}]},
        ("body", "enqueue", 1),
    ),
    (
        "enqueue-interval-too-long",
        {"enqueue": [{"n_nodes": 1, "lengths": [1.5]}]},
        ("body", "enqueue", 0),
    ),
    (
        "enqueue-first-interval-below-the-control-period",
        {"enqueue": [_OK_CONFIG, {"n_nodes": 1, "borders": [0, 0.005, 0.6]}]},
        ("body", "enqueue", 1),
    ),
    (
        "enqueue-more-than-the-budget",
        {"n_trials": 1, "enqueue": [_OK_CONFIG, _OK_CONFIG]},
        ("body", "enqueue"),
    ),
    (
        "enqueue-without-n_nodes",
        {"enqueue": [{"borders": [0, 0.5]}]},
        ("body", "enqueue", 0, "n_nodes"),
    ),
    (
        "enqueue-extra-key",
        {"enqueue": [{**_OK_CONFIG, "bogus": 1}]},
        ("body", "enqueue", 0, "bogus"),
    ),
    ("enqueue-type", {"enqueue": _OK_CONFIG}, ("body", "enqueue")),
    ("extra-field", {"bogus": 1}, ("body", "bogus")),
]


def _values(case: Any) -> tuple[Any, ...]:
    return case.values if hasattr(case, "values") else case  # pytest.param or a tuple


def _case_id(case: Any) -> str:
    return _values(case)[0]


def invalid_body(case: str, fields: dict[str, Any]) -> dict[str, Any]:
    body: dict[str, Any] = {"name": f"bad-{case}", **copy.deepcopy(VALID)}
    for key, value in fields.items():
        target, key = (body["space"], key[6:]) if key.startswith("space.") else (body, key)
        if value is _MISSING:
            del target[key]
        else:
            target[key] = value
    return body


@pytest.mark.parametrize(("case", "fields", "loc"), INVALID, ids=[_case_id(c) for c in INVALID])
def test_an_invalid_field_is_a_422_at_that_field_and_creates_nothing(
    postgresql_api: Api, case: str, fields: dict[str, Any], loc: tuple[Any, ...]
) -> None:
    api = postgresql_api
    body = invalid_body(case, fields)
    # json.dumps writes NaN/Infinity as Python clients do (httpx's json= refuses them)
    r = api.c.post("/studies", content=json.dumps(body), headers=JSON)
    if r.status_code == 201:  # a bug: leave no study behind for the others
        api.c.delete(f"/studies/{body['name']}")
    assert r.status_code == 422, r.text
    errors = r.json()["detail"]
    assert isinstance(errors, list) and errors, errors
    assert all({"loc", "msg", "type"} <= set(e) for e in errors), errors
    assert list(loc) in [e["loc"] for e in errors], errors


def test_options_900_deep_are_a_422_not_a_500(sqlite_api: Api) -> None:
    """Fault testing: 'Maximum serialization depth exceeded' (500); then the 422's echo of
    the input was a RecursionError (issue 26, item 8). The default body limit takes it."""
    deep = json.loads("[" * 900 + "1" + "]" * 900)
    body = {"name": unique("deep"), **VALID, "scenario_options": {"pendulum1": {"n_runs": deep}}}
    r = sqlite_api.c.post("/studies", json=body)
    assert r.status_code == 422, r.text[:500]
    (error,) = r.json()["detail"]
    assert error["loc"] == ["body", "scenario_options"] and "levels deep" in error["msg"]
    assert sqlite_api.c.get(f"/studies/{body['name']}").status_code == 404


def test_no_invalid_request_created_a_study(postgresql_api: Api) -> None:
    """After every case above (also those without a usable name): none is listed. (Runs
    after them: pytest keeps the file's order.)"""
    tried = {invalid_body(*_values(c)[:2]).get("name") for c in INVALID}
    assert not names(postgresql_api) & tried


def test_every_field_has_an_invalid_case(postgresql_api: Api) -> None:
    """From the OpenAPI document: a field added to StudyCreate or SpaceIn needs a case."""
    schemas = postgresql_api.c.get("/openapi.json").json()["components"]["schemas"]
    fields = set(schemas["StudyCreate"]["properties"]) | {
        f"space.{f}" for f in schemas["SpaceIn"]["properties"]
    }
    covered = {_case_id(c).split("-")[0] for c in INVALID}
    assert fields - covered == set(), f"no invalid case for {sorted(fields - covered)}"


def test_a_valid_spec_is_created_as_given(postgresql_api: Api) -> None:
    """The counterpart of the 422s: the cheap spec with an enqueued grid is accepted, and
    the study reads it back (waiting for a worker, the grid queued)."""
    api = postgresql_api
    name = create(
        api, enqueue=[_OK_CONFIG], seed=7, clock="calibrated", constraints=True, short_time=0.1
    )
    s = api.c.get(f"/studies/{name}").json()
    assert s["state"] == "waiting" and s["budget"] == 5
    assert s["spec"]["seed"] == 7 and s["spec"]["clock"] == "calibrated"
    assert s["spec"]["constraints"] is True  # what a worker reads: StudySpec.from_dict
    assert (s["spec"]["short_time"], s["spec"]["short_margin"]) == (0.1, 0.05)
    assert s["spec"]["space"]["horizon_bounds"] == SPACE["horizon_bounds"]
    page = api.c.get(f"/studies/{name}/trials").json()
    assert [t["state"] for t in page["trials"]] == ["waiting"]  # the enqueued grid


def test_the_201_body_has_the_study_id_and_links_that_answer(postgresql_api: Api) -> None:
    api = postgresql_api
    name = unique("created")
    r = api.c.post("/studies", json={"name": name, **copy.deepcopy(VALID)})
    assert r.status_code == 201, r.text
    body = r.json()
    storage = make_storage(api.storage)
    try:
        assert body["id"] == storage.get_study_id_from_name(name)  # the storage's own id
    finally:
        storage.engine.dispose()
    assert (body["name"], body["state"]) == (name, "waiting")
    links = body["links"]
    assert links["self"] == r.headers["location"]
    for rel in ("self", "trials", "pareto", "report"):  # the reads answer
        got = api.c.get(links[rel])
        assert got.status_code == 200, (rel, got.text)
    status = api.c.get(links["self"]).json()
    assert status["name"] == name and status["links"] == links
    for rel in ("pause", "resume", "stop"):  # the writes exist: refused for the token only
        got = api.anon.post(links[rel])
        assert got.status_code == 401, (rel, got.text)
    assert api.c.get(links["self"]).json()["state"] == "waiting"


def utc_time(text: str) -> datetime:
    value = datetime.fromisoformat(text)
    assert value.utcoffset() == timedelta(0), text  # ISO 8601 in UTC
    return value


def test_a_status_says_when_the_study_was_created_and_last_changed(postgresql_api: Api) -> None:
    api = postgresql_api
    slack = timedelta(milliseconds=100)  # the server's clock is this machine's
    before = datetime.now(UTC)
    name = create(api, unique("times"))
    after = datetime.now(UTC)
    s = api.c.get(f"/studies/{name}").json()
    created = utc_time(s["created"])
    assert before - slack <= created <= after + slack
    assert created <= utc_time(s["updated"]) <= after + slack

    time.sleep(0.3)
    added = datetime.now(UTC)
    add_trials(api, name, [synthetic_trial(study_space(), period_of(api, name), 0)])
    s = api.c.get(f"/studies/{name}").json()
    assert utc_time(s["created"]) == created
    assert added - slack <= utc_time(s["updated"]) <= datetime.now(UTC) + slack  # the trial

    time.sleep(0.3)
    set_baseline(api, name)
    paused = datetime.now(UTC)
    assert api.c.post(f"/studies/{name}/pause").status_code == 200
    s = api.c.get(f"/studies/{name}").json()
    assert s["state"] == "paused" and utc_time(s["created"]) == created
    assert paused - slack <= utc_time(s["updated"]) <= datetime.now(UTC) + slack  # the pause


# ---- 401 -------------------------------------------------------------------------------------

BAD_AUTH = {
    "no-header": {},
    "wrong-token": {"Authorization": "Bearer not-the-token"},
    "wrong-scheme": {"Authorization": f"Basic {TOKEN}"},
    "scheme-only": {"Authorization": "Bearer"},
}
WRITES = [
    ("POST", "/studies"),
    ("POST", "/studies/{name}/pause"),
    ("POST", "/studies/{name}/resume"),
    ("POST", "/studies/{name}/stop"),
    ("DELETE", "/studies/{name}"),
]


@pytest.fixture(scope="module")
def victim(postgresql_api: Api) -> str:
    """A study the refused writes must leave as it is."""
    return create(postgresql_api, unique("victim"))


@pytest.mark.parametrize("auth", list(BAD_AUTH), ids=list(BAD_AUTH))
@pytest.mark.parametrize(("method", "path"), WRITES, ids=[f"{m} {p}" for m, p in WRITES])
def test_a_write_without_the_token_is_401_and_changes_nothing(
    postgresql_api: Api, victim: str, method: str, path: str, auth: str
) -> None:
    api = postgresql_api
    new = unique("unauthorised")
    body = {"name": new, **VALID} if path == "/studies" else None
    r = api.anon.request(method, path.format(name=victim), json=body, headers=BAD_AUTH[auth])
    assert r.status_code == 401, r.text
    assert r.headers["www-authenticate"].startswith("Bearer")
    assert "token" in detail(r).lower()
    assert TOKEN not in r.text
    if path == "/studies":
        assert api.c.get(f"/studies/{new}").status_code == 404
    else:  # not paused, stopped or deleted
        s = api.c.get(f"/studies/{victim}")
        assert s.status_code == 200 and s.json()["state"] == "waiting"


def test_the_scheme_is_case_insensitive(postgresql_api: Api, victim: str) -> None:
    r = postgresql_api.anon.post(
        f"/studies/{victim}/pause", headers={"Authorization": f"bearer {TOKEN}"}
    )
    assert r.status_code == 200, r.text
    assert postgresql_api.c.post(f"/studies/{victim}/resume").status_code == 200


@pytest.mark.parametrize(("method", "path"), WRITES, ids=[f"{m} {p}" for m, p in WRITES])
def test_without_a_configured_token_every_write_is_disabled(
    down_api: Down, method: str, path: str
) -> None:
    """Refused before the storage is asked (it is down here: no 503)."""
    api = down_api
    body = {"name": "never", **VALID} if path == "/studies" else None
    for headers in ({}, AUTH, {"Authorization": "Bearer"}):
        r = api.anon.request(method, path.format(name="never"), json=body, headers=headers)
        assert r.status_code == 401, r.text
        message = detail(r)
        assert "disabled" in message and "OCPTUNE_API_TOKEN" in message, message


READS = [
    "/studies",
    "/studies/{name}",
    "/studies/{name}/trials",
    "/studies/{name}/trials/0",
    "/studies/{name}/pareto",
    "/studies/{name}/report",
]


@pytest.fixture(scope="module")
def sqlite_study(sqlite_api: Api) -> str:
    return create(sqlite_api, unique("protected"))


@pytest.mark.parametrize("path", READS)
def test_protected_reads_need_the_token(sqlite_api: Api, sqlite_study: str, path: str) -> None:
    api, name = sqlite_api, sqlite_study
    for auth in ("no-header", "wrong-token"):
        r = api.anon.get(path.format(name=name), headers=BAD_AUTH[auth])
        assert r.status_code == 401, r.text
        assert r.headers["www-authenticate"].startswith("Bearer")
        assert name not in r.text
    r = api.c.get(path.format(name=name))
    assert r.status_code in (200, 404), r.text  # no trial 0 yet
    assert r.status_code == 200 or "trial 0" in detail(r)
    assert api.anon.get("/health").status_code == 200


def test_reads_are_open_without_protect_reads(postgresql_api: Api, victim: str) -> None:
    for path in READS:
        r = postgresql_api.anon.get(path.format(name=victim))
        assert r.status_code != 401, (path, r.text)


# ---- 404 -------------------------------------------------------------------------------------

#: every route with {name}: (method, path template)
STUDY_ROUTES = [
    ("GET", "/studies/{name}"),
    ("DELETE", "/studies/{name}"),
    ("POST", "/studies/{name}/pause"),
    ("POST", "/studies/{name}/resume"),
    ("POST", "/studies/{name}/stop"),
    ("GET", "/studies/{name}/trials"),
    ("GET", "/studies/{name}/trials/{number}"),
    ("GET", "/studies/{name}/trials/{number}/artifacts/{scenario}"),
    ("GET", "/studies/{name}/pareto"),
    ("GET", "/studies/{name}/report"),
    ("GET", "/studies/{name}/report/{figure}"),
]


def app_routes() -> set[tuple[str, str]]:
    """(method, path) of every route of ``create_app`` in the OpenAPI document's sense
    (HEAD and the routes left out of the schema not counted)."""
    from ocptune.service.api import Settings, create_app

    app = create_app(Settings(storage="sqlite://", api_token=None))
    try:
        from fastapi.routing import iter_route_contexts

        routes = [rc for rc in iter_route_contexts(app.routes)]
    except ImportError:  # FastAPI before included routers
        routes = list(app.routes)
    out = set()
    for route in routes:
        original = getattr(route, "original_route", route)
        if not getattr(original, "include_in_schema", True):
            continue
        for method in route.methods or ():
            if method != "HEAD":
                out.add((method, route.path))
    return out


def test_every_study_route_is_checked_for_404() -> None:
    routes = {r for r in app_routes() if "{name}" in r[1]}
    assert routes == set(STUDY_ROUTES)


@pytest.mark.parametrize(
    ("method", "path"), STUDY_ROUTES, ids=[f"{m} {p}" for m, p in STUDY_ROUTES]
)
def test_an_unknown_study_is_404_on_every_route(api: Api, method: str, path: str) -> None:
    url = path.format(name="no-such-study", number=0, scenario="pendulum1", figure="pareto")
    r = api.c.request(method, url)
    assert r.status_code == 404, r.text
    assert "no-such-study" in detail(r)


@pytest.fixture(scope="module")
def with_trials(postgresql_api: Api) -> dict[str, Any]:
    """A study with a COMPLETE trial whose trajectory file is in the artifact store, one
    whose file is missing, and a PRUNED one."""
    api = postgresql_api
    name = create(api, unique("trials"))
    period = period_of(api, name)
    artifacts = api.log.parent / "artifacts"  # the server's OCPTUNE_ARTIFACTS
    stored = f"{uuid.uuid4()}.npz"
    (artifacts / stored).write_bytes(b"PK\x03\x04 not really an npz")
    sp = study_space()
    add_trials(
        api,
        name,
        [
            synthetic_trial(sp, period, 0, artifacts={"pendulum1": stored}),
            synthetic_trial(sp, period, 1, artifacts={"pendulum1": f"{uuid.uuid4()}.npz"}),
            synthetic_trial(sp, period, 2, state=TrialState.PRUNED, prune_reason="too slow"),
        ],
    )
    return {"name": name, "stored": artifacts / stored}


def test_an_unknown_trial_is_404(postgresql_api: Api, with_trials: dict[str, Any]) -> None:
    api, name = postgresql_api, with_trials["name"]
    assert api.c.get(f"/studies/{name}/trials/2").status_code == 200
    for url in (f"/studies/{name}/trials/3", f"/studies/{name}/trials/3/artifacts/pendulum1"):
        r = api.c.get(url)
        assert r.status_code == 404, r.text
        assert "no trial 3" in detail(r)
    r = api.c.get(f"/studies/{name}/trials/first")
    assert r.status_code == 422 and r.json()["detail"][0]["loc"] == ["path", "number"]
    # numbers no column holds: 404 too, not the database's overflow as a 500 (fault testing)
    for number in ("-1", "2147483648", "99999999999999999999999"):
        for url in (
            f"/studies/{name}/trials/{number}",
            f"/studies/{name}/trials/{number}/artifacts/pendulum1",
        ):
            r = api.c.get(url)
            assert r.status_code == 404, (url, r.text)
            assert f"no trial {number}" in detail(r), r.text


def test_artifacts_by_scenario(postgresql_api: Api, with_trials: dict[str, Any]) -> None:
    api, name = postgresql_api, with_trials["name"]
    r = api.c.get(f"/studies/{name}/trials/0/artifacts/pendulum1")
    assert r.status_code == 200, r.text
    assert r.content == with_trials["stored"].read_bytes()
    r = api.c.get(f"/studies/{name}/trials/0/artifacts/oos_tracking")
    assert r.status_code == 404
    assert "oos_tracking" in detail(r) and "pendulum1" in detail(r)  # what it has
    r = api.c.get(f"/studies/{name}/trials/1/artifacts/pendulum1")  # the file is not there
    assert r.status_code == 404 and "artifact" in detail(r)
    r = api.c.get(f"/studies/{name}/trials/2/artifacts/pendulum1")  # a pruned trial has none
    assert r.status_code == 404 and "none" in detail(r)


def test_a_trial_view_links_its_trajectory_files(
    postgresql_api: Api, with_trials: dict[str, Any]
) -> None:
    api, name = postgresql_api, with_trials["name"]
    view = api.c.get(f"/studies/{name}/trials/0").json()
    assert set(view["artifacts"]) == {"pendulum1"}
    r = api.c.get(view["artifacts"]["pendulum1"])
    assert r.status_code == 200 and r.content == with_trials["stored"].read_bytes()
    assert api.c.get(view["links"]["self"]).json() == view
    assert api.c.get(view["links"]["study"]).json()["name"] == name
    # a page shows the same links; the trial whose file is gone links it (404), a pruned
    # trial has none
    page = api.c.get(f"/studies/{name}/trials").json()["trials"]
    assert page[0]["artifacts"] == view["artifacts"]
    assert api.c.get(page[1]["artifacts"]["pendulum1"]).status_code == 404
    assert page[2]["state"] == "pruned" and page[2]["artifacts"] == {}


def test_an_unknown_figure_is_404_listing_the_figures(
    postgresql_api: Api, with_trials: dict[str, Any]
) -> None:
    api = postgresql_api
    empty = create(api, unique("nofigures"))
    r = api.c.get(f"/studies/{empty}/report/pareto")
    assert r.status_code == 404 and "none yet" in detail(r), r.text

    name = with_trials["name"]
    listing = api.c.get(f"/studies/{name}/report")
    assert listing.status_code == 200, listing.text
    figures = listing.json()["figures"]
    assert "pareto" in figures, figures
    r = api.c.get(f"/studies/{name}/report/no_such_figure")
    assert r.status_code == 404
    message = detail(r)
    assert "no_such_figure" in message
    assert all(f in message for f in figures), (figures, message)
    png = api.c.get(figures["pareto"])
    assert png.status_code == 200 and png.headers["content-type"] == "image/png"
    assert png.content.startswith(b"\x89PNG\r\n\x1a\n")


def figure_dirs(api: Api, study: int) -> list[Path]:
    """The directories of study id ``study`` in the server's OCPTUNE_FIGURE_CACHE (one per
    study state, ``<id>-<state>``; ``.<id>-...`` while a report is drawn)."""
    root = api.log.parent / "figures"
    if not root.is_dir():
        return []
    return sorted(p for p in root.iterdir() if p.name.lstrip(".").startswith(f"{study}-"))


def test_a_figure_is_drawn_once_per_study_state_and_older_states_are_removed(
    postgresql_api: Api,
) -> None:
    api = postgresql_api
    name = unique("cache")
    r = api.c.post("/studies", json={"name": name, **copy.deepcopy(VALID)})
    assert r.status_code == 201, r.text
    sid = r.json()["id"]
    period, sp = period_of(api, name), study_space()
    add_trials(api, name, [synthetic_trial(sp, period, k) for k in range(2)])
    url = f"/studies/{name}/report/pareto"

    # four requests at once on a new state: one draws, the others wait for it
    with ThreadPoolExecutor(4) as pool:
        first = list(pool.map(lambda _: api.c.get(url), range(4)))
    assert [r.status_code for r in first] == [200] * 4, [r.text for r in first]
    assert len({r.content for r in first}) == 1 and first[0].content.startswith(b"\x89PNG")
    assert sorted(r.headers["x-ocptune-cache"] for r in first) == ["hit", "hit", "hit", "miss"]
    (drawn,) = figure_dirs(api, sid)  # no half-drawn directory left
    before = (drawn / "pareto.png").stat()

    again = api.c.get(url)  # the same state: served from the cache, not drawn again
    assert again.status_code == 200 and again.headers["x-ocptune-cache"] == "hit"
    assert again.content == first[0].content
    after = (drawn / "pareto.png").stat()
    assert (after.st_ino, after.st_mtime_ns) == (before.st_ino, before.st_mtime_ns)
    listing = api.c.get(f"/studies/{name}/report")
    assert listing.headers["x-ocptune-cache"] == "hit" and "pareto" in listing.json()["figures"]

    # a new finished trial is a new state: drawn anew, the older state's directory removed
    add_trials(api, name, [synthetic_trial(sp, period, 2)])
    redrawn = api.c.get(url)
    assert redrawn.status_code == 200 and redrawn.headers["x-ocptune-cache"] == "miss"
    assert redrawn.content != first[0].content
    (current,) = figure_dirs(api, sid)
    assert current != drawn and not drawn.exists()
    assert api.c.get(url).headers["x-ocptune-cache"] == "hit"

    # deleting the study removes its figures
    assert api.c.delete(f"/studies/{name}").status_code == 200
    assert figure_dirs(api, sid) == []


# ---- 409 -------------------------------------------------------------------------------------


def test_a_taken_name_is_409(api: Api) -> None:
    name = create(api)
    r = api.c.post("/studies", json={"name": name, **VALID, "n_trials": 9})
    assert r.status_code == 409, r.text
    assert name in detail(r)
    assert api.c.get(f"/studies/{name}").json()["budget"] == 5  # the first one stays


def test_transitions_that_the_state_does_not_allow_are_409_naming_it(api: Api) -> None:
    name = create(api)

    def act(action: str) -> httpx.Response:
        return api.c.post(f"/studies/{name}/{action}")

    r = act("resume")
    assert r.status_code == 409 and "is waiting" in detail(r), r.text
    set_baseline(api, name)
    assert api.c.get(f"/studies/{name}").json()["state"] == "running"
    r = act("resume")
    assert r.status_code == 409 and "is running" in detail(r), r.text
    r = act("pause")
    assert r.status_code == 200 and r.json()["state"] == "paused", r.text
    r = act("pause")
    assert r.status_code == 409 and "is paused" in detail(r), r.text
    r = act("resume")
    assert r.status_code == 200 and r.json()["state"] == "running", r.text
    r = act("stop")
    assert r.status_code == 200 and r.json()["state"] == "stopped", r.text
    for action in ("pause", "resume", "stop"):
        r = act(action)
        assert r.status_code == 409 and "is stopped" in detail(r), (action, r.text)
    assert api.c.get(f"/studies/{name}").json()["state"] == "stopped"


def test_a_done_study_takes_no_transition(api: Api) -> None:
    name = create(api, n_trials=1)
    add_trials(api, name, [synthetic_trial(study_space(), period_of(api, name), 0)])
    assert api.c.get(f"/studies/{name}").json()["state"] == "done"
    for action in ("pause", "resume", "stop"):
        r = api.c.post(f"/studies/{name}/{action}")
        assert r.status_code == 409 and "is done" in detail(r), (action, r.text)


def test_delete_with_a_running_trial_is_409_unless_forced(api: Api) -> None:
    name = create(api)
    storage = make_storage(api.storage)
    try:
        number = storage.get_trial_number_from_id(
            storage.create_new_trial(storage.get_study_id_from_name(name))
        )
    finally:
        storage.engine.dispose()
    assert api.c.get(f"/studies/{name}").json()["counts"]["running"] == 1
    r = api.c.delete(f"/studies/{name}")
    assert r.status_code == 409, r.text
    assert "running" in detail(r) and str(number) in detail(r)
    assert api.c.get(f"/studies/{name}").status_code == 200  # nothing deleted
    r = api.c.delete(f"/studies/{name}", params={"force": "true"})
    assert r.status_code == 200, r.text
    assert r.json()["running"] == [number] and r.json()["trials"] == 1
    assert api.c.get(f"/studies/{name}").status_code == 404
    r = api.c.delete(f"/studies/{name}", params={"force": "maybe"})
    assert r.status_code == 422 and r.json()["detail"][0]["loc"] == ["query", "force"]


# ---- 413 -------------------------------------------------------------------------------------


def _big_body(name: str, size: int) -> bytes:
    """A valid study whose JSON is ``size`` bytes or more (enqueued grids)."""
    body = {"name": name, **VALID, "n_trials": 600, "enqueue": []}
    while len(raw := json.dumps(body).encode()) < size:
        body["enqueue"].append(_OK_CONFIG)
    return raw


def test_a_body_over_the_limit_is_413_with_content_length_and_chunked(postgresql_api: Api) -> None:
    api = postgresql_api
    small = unique("small")
    raw = _big_body(small, BODY_LIMIT - 200)
    assert len(raw) <= BODY_LIMIT
    r = api.c.post("/studies", content=raw, headers=JSON)  # below the limit: created
    assert r.status_code == 201, r.text

    for how in ("content-length", "chunked"):
        name = unique(f"big-{how}")
        raw = _big_body(name, BODY_LIMIT + 1)

        def chunks(raw: bytes = raw) -> Iterator[bytes]:
            for i in range(0, len(raw), 512):
                yield raw[i : i + 512]

        content: Any = raw if how == "content-length" else chunks()
        r = api.c.post("/studies", content=content, headers=JSON)
        sent = r.request.headers
        assert ("content-length" in sent) == (how == "content-length"), sent
        assert (sent.get("transfer-encoding") == "chunked") == (how == "chunked"), sent
        assert r.status_code == 413, (how, r.text)
        assert str(BODY_LIMIT) in detail(r)
        assert api.c.get(f"/studies/{name}").status_code == 404


# ---- pages of trials -------------------------------------------------------------------------

#: trials of the paged study: three default pages on PostgreSQL, fewer on SQLite (the same
#: queries; Optuna adds a trial in ~15 ms)
N_PAGED = {"postgresql": 230, "sqlite": 45}


@pytest.fixture(scope="module")
def paged_postgresql(postgresql_api: Api) -> tuple[str, int]:
    return _paged(postgresql_api, N_PAGED["postgresql"])


@pytest.fixture(scope="module")
def paged_sqlite(sqlite_api: Api) -> tuple[str, int]:
    return _paged(sqlite_api, N_PAGED["sqlite"])


def _paged(api: Api, n: int) -> tuple[str, int]:
    """A study of ``n`` synthetic trials, every 7th PRUNED."""
    name = create(api, unique("paged"), n_trials=1000)
    period, sp = period_of(api, name), study_space()
    pruned = {k for k in range(n) if k % 7 == 3}
    trials = [
        synthetic_trial(
            sp, period, k, state=TrialState.PRUNED if k in pruned else TrialState.COMPLETE
        )
        for k in range(n)
    ]
    add_trials(api, name, trials)
    return name, n


@pytest.fixture
def paged(api: Api, request: pytest.FixtureRequest) -> tuple[str, int]:
    backend = "postgresql" if api.storage.startswith("postgresql") else "sqlite"
    return request.getfixturevalue(f"paged_{backend}")


def stored_trials(api: Api, name: str) -> list[optuna.trial.FrozenTrial]:
    """What Optuna itself reads from the storage."""
    storage = make_storage(api.storage)
    try:
        return optuna.load_study(study_name=name, storage=storage).get_trials()
    finally:
        storage.engine.dispose()


def walk(api: Api, url: str) -> list[dict[str, Any]]:
    """Every page from ``url`` on, by ``links.next``."""
    pages = []
    while url is not None:
        r = api.c.get(url)
        assert r.status_code == 200, r.text
        pages.append(r.json())
        url = pages[-1]["links"]["next"]
        assert len(pages) < 50
    return pages


def test_pages_walk_every_trial_by_links_next(api: Api, paged: tuple[str, int]) -> None:
    """Three pages: of the default size on PostgreSQL, of 20 on SQLite's smaller study."""
    name, n = paged
    first = api.c.get(f"/studies/{name}/trials").json()
    assert first["limit"] == 100 and len(first["trials"]) == min(n, 100)  # the default
    size = 100 if n > 200 else 20
    pages = walk(api, f"/studies/{name}/trials?limit={size}")
    assert len(pages) == 3
    assert [p["limit"] for p in pages] == [size] * len(pages)
    assert [p["offset"] for p in pages] == list(range(0, n, size))
    assert [len(p["trials"]) for p in pages] == [min(size, n - o) for o in range(0, n, size)]
    assert all(p["total"] == n for p in pages)
    assert pages[-1]["links"]["next"] is None
    got = [t for p in pages for t in p["trials"]]
    want = stored_trials(api, name)
    assert [t["number"] for t in got] == [t.number for t in want] == list(range(n))
    assert [t["state"] for t in got] == [t.state.name.lower() for t in want]
    assert [
        None if t["values"] is None else [t["values"]["J1"], t["values"]["J2"]] for t in got
    ] == [t.values for t in want]
    # the grid in seconds, read back from the parameters the space made of it
    for t in got[:12]:
        assert t["lengths"] == pytest.approx(lengths_of(t["number"]), abs=1e-9)
        assert t["n_nodes"] == 1 + t["number"] % 2


def test_a_page_of_one_state_and_other_offsets(api: Api, paged: tuple[str, int]) -> None:
    name, n = paged
    want = stored_trials(api, name)
    pruned = [t.number for t in want if t.state == TrialState.PRUNED]
    assert len(pruned) > 3
    pages = walk(api, f"/studies/{name}/trials?state=pruned&limit={len(pruned) // 2}")
    assert len(pages) in (2, 3)
    assert all(p["total"] == len(pruned) and p["state"] == "pruned" for p in pages)
    assert [t["number"] for p in pages for t in p["trials"]] == pruned
    assert all(t["state"] == "pruned" for p in pages for t in p["trials"])
    assert all("state=pruned" in p["links"]["next"] for p in pages[:-1])
    complete = api.c.get(f"/studies/{name}/trials", params={"state": "complete", "limit": 500})
    assert complete.json()["total"] == n - len(pruned)
    tail = api.c.get(f"/studies/{name}/trials", params={"offset": n - 5, "limit": 10}).json()
    assert [t["number"] for t in tail["trials"]] == list(range(n - 5, n))
    assert tail["links"]["next"] is None
    beyond = api.c.get(f"/studies/{name}/trials", params={"offset": 5000}).json()
    assert beyond["trials"] == [] and beyond["total"] == n
    past = api.c.get(f"/studies/{name}/trials", params={"state": "pruned", "offset": 5000})
    assert past.json()["trials"] == [] and past.json()["total"] == len(pruned)
    running = api.c.get(f"/studies/{name}/trials", params={"state": "running"}).json()
    assert running["total"] == 0 and running["trials"] == []


def test_pages_follow_the_trials_as_they_are_claimed_and_finished(api: Api) -> None:
    """Pages read again and again (the server keeps what it can) always say what Optuna
    reads: a trial claimed after the pages were kept shows as running with its worker,
    then complete with its values, in every page it falls in; trials renumbered behind
    the server's back (numbers no longer 0 … n − 1, which a page of finished trials
    relies on) are read anew."""
    name = create(api, unique("follow"), n_trials=100)
    period, sp = period_of(api, name), study_space()
    add_trials(api, name, [synthetic_trial(sp, period, k) for k in range(25)])

    def page(offset: int, limit: int = 10) -> dict[str, Any]:
        r = api.c.get(f"/studies/{name}/trials", params={"offset": offset, "limit": limit})
        assert r.status_code == 200, r.text
        return r.json()

    def as_stored() -> list[tuple[int, str, Any, Any]]:
        return [
            (t.number, t.state.name.lower(), t.values, t.user_attrs.get("worker"))
            for t in stored_trials(api, name)
        ]

    def as_served(pages: list[dict[str, Any]]) -> list[tuple[int, str, Any, Any]]:
        return [
            (
                t["number"],
                t["state"],
                None if t["values"] is None else [t["values"]["J1"], t["values"]["J2"]],
                t["worker"],
            )
            for p in pages
            for t in p["trials"]
        ]

    for _ in range(2):  # the second time from what the server kept
        pages = [page(o) for o in (0, 10, 20)]
        assert as_served(pages) == as_stored() and all(p["total"] == 25 for p in pages)
    storage = make_storage(api.storage)
    try:
        study = optuna.load_study(study_name=name, storage=storage)
        trial = study.ask()  # number 25, RUNNING
        trial.set_user_attr("worker", "host-x:1")
        for offsets in ((20,), (0, 10, 20), (15,)):
            pages = [page(o) for o in offsets]
            assert all(p["total"] == 26 for p in pages)
            assert as_served([page(20)])[-1] == (25, "running", None, "host-x:1")
        assert as_served([page(0, 30)]) == as_stored()
        study.tell(trial, [0.7, 1.1])
        assert as_served([page(20)])[-1] == (25, "complete", [0.7, 1.1], "host-x:1")
        assert as_served([page(0, 30)]) == as_stored()
        with storage.engine.begin() as conn:  # numbers 0 … 25 become 0 … 24, 40
            conn.execute(
                sqlalchemy.text(
                    "UPDATE trials SET number = 40 WHERE number = 20 AND study_id = :s"
                ),
                {"s": study._study_id},
            )
        again = [page(o) for o in (0, 10, 20)]
        assert [t["number"] for t in again[2]["trials"]] == [21, 22, 23, 24, 25, 40]
        assert as_served(again) == as_stored()
    finally:
        storage.engine.dispose()


@pytest.mark.parametrize(
    ("query", "loc"),
    [
        ({"limit": 501}, ["query", "limit"]),
        ({"limit": 0}, ["query", "limit"]),
        ({"offset": -1}, ["query", "offset"]),
        ({"limit": "ten"}, ["query", "limit"]),
        ({"state": "finished"}, ["query", "state"]),
    ],
    ids=["limit-501", "limit-0", "offset-negative", "limit-string", "state-unknown"],
)
def test_bad_page_parameters_are_422(
    postgresql_api: Api, victim: str, query: dict, loc: list
) -> None:
    r = postgresql_api.c.get(f"/studies/{victim}/trials", params=query)
    assert r.status_code == 422, r.text
    assert loc in [e["loc"] for e in r.json()["detail"]]


# ---- the OpenAPI document --------------------------------------------------------------------

WRITE_OPS = {("POST", "/studies"), *((m, p) for m, p in STUDY_ROUTES if m != "GET")}


def expected_errors(method: str, path: str, operation: dict[str, Any]) -> set[str]:
    """The error statuses an operation can answer, from its method and path alone."""
    if path == "/health":
        return set()
    codes = {"503"}  # everything but /health reads the storage
    if path.startswith(("/studies", "/problems")):
        codes.add("401")  # writes always, reads with protect_reads
    if "{name}" in path or "{id}" in path:
        codes.add("404")
    if (method, path) in WRITE_OPS:
        codes.add("409")
    if "requestBody" in operation:
        codes.add("413")
    if "application/zip" in operation.get("requestBody", {}).get("content", {}):
        codes.add("415")
    if operation.get("parameters") or "requestBody" in operation:
        codes.add("422")
    return codes


def test_the_openapi_document_describes_every_route(postgresql_api: Api) -> None:
    doc = postgresql_api.anon.get("/openapi.json").json()
    documented = {(m.upper(), p) for p, ops in doc["paths"].items() for m in ops}
    assert documented == app_routes()
    assert {("POST", "/studies"), ("GET", "/ready")} <= documented
    assert {("POST", "/problems"), ("GET", "/problems"), ("GET", "/problems/{id}")} <= documented


def test_every_operation_documents_its_errors_and_schemas(postgresql_api: Api) -> None:
    doc = postgresql_api.anon.get("/openapi.json").json()
    schemas = doc["components"]["schemas"]

    def resolve(ref: str) -> dict[str, Any]:
        assert ref.startswith("#/components/schemas/"), ref
        return schemas[ref.rsplit("/", 1)[1]]

    for path, ops in doc["paths"].items():
        for method, op in ops.items():
            where = f"{method.upper()} {path}"
            assert op.get("summary") and op.get("description"), where
            responses = op["responses"]
            missing = expected_errors(method.upper(), path, op) - set(responses)
            assert not missing, f"{where} does not document {sorted(missing)}"
            for code, response in responses.items():
                content = response.get("content", {})
                if code.startswith(("4", "5")):
                    ref = content["application/json"]["schema"]["$ref"]
                    assert "detail" in resolve(ref)["properties"], (where, code)
                elif path.startswith(("/studies", "/problems")) and "application/json" in content:
                    resolve(content["application/json"]["schema"]["$ref"])
            if "requestBody" in op:
                body = op["requestBody"]["content"]
                if "application/zip" in body:  # a problem package: the zip's bytes
                    assert body["application/zip"]["schema"]["format"] == "binary", where
                    continue
                ref = body["application/json"]["schema"]["$ref"]
                assert resolve(ref)["additionalProperties"] is False, where
    # the spec's fields, with the spec's defaults (those of `ocptune tune`)
    create = schemas["StudyCreate"]
    assert create["required"] == ["name"]
    assert create["properties"]["n_trials"]["default"] == 600
    assert create["properties"]["max_iter"]["default"] == 15


# ---- 500 -------------------------------------------------------------------------------------


@contextlib.contextmanager
def table_away(url: str, table: str) -> Iterator[None]:
    """The storage's ``table`` renamed while the block runs (a schema another program
    damaged under the server), renamed back afterwards."""
    engine = sqlalchemy.create_engine(url, isolation_level="AUTOCOMMIT")
    try:
        with engine.connect() as conn:
            conn.execute(sqlalchemy.text(f"ALTER TABLE {table} RENAME TO {table}_away"))
        try:
            yield
        finally:
            with engine.connect() as conn:
                conn.execute(sqlalchemy.text(f"ALTER TABLE {table}_away RENAME TO {table}"))
    finally:
        engine.dispose()


def test_an_internal_error_is_a_json_500_without_a_traceback(postgresql_api: Api) -> None:
    """A table of the storage gone in the middle of the server's life: not a database that
    is down (503), a query that cannot work (a bug, as far as the server knows): 500, JSON
    in words, the details in the server's log only."""
    api = postgresql_api
    name = create(api, unique("broken"))
    add_trials(api, name, [synthetic_trial(study_space(), period_of(api, name), 0)])
    logged = len(api.log.read_text())
    with table_away(api.storage, "trials"):
        r = api.c.get(f"/studies/{name}/trials")
    assert r.status_code == 500, r.text
    assert r.headers["content-type"] == "application/json"
    assert r.json() == {"detail": "Internal error; the server's log has the details."}
    for word in ("Traceback", "trials_away", "sqlalchemy", "psycopg", "SELECT", api.storage):
        assert word not in r.text, word
    log = api.log.read_text()[logged:]
    assert "Traceback" in log and "trials" in log, log[-2000:]
    assert api.c.get(f"/studies/{name}/trials").status_code == 200  # back once it is


# ---- the storage down ------------------------------------------------------------------------


def test_ready_is_503_without_the_password_while_the_storage_is_down(down_api: Down) -> None:
    api = down_api
    assert api.anon.get("/health").status_code == 200
    answers = [
        api.anon.get("/ready"),
        api.anon.get("/studies"),
        api.anon.get("/studies/x/trials"),
        api.anon.get("/ready"),  # a failed open is not cached: asked again, same answer
    ]
    for r in answers:
        assert r.status_code == 503, (r.request.url, r.text)
        message = detail(r)
        assert "storage" in message.lower(), message
        assert PASSWORD not in r.text and PASSWORD not in str(r.headers)
    assert api.anon.get("/health").status_code == 200
    deadline = time.monotonic() + 10
    while not any("GET /health" in line for line in api.out[1:]):  # the access lines
        assert time.monotonic() < deadline, api.out
        time.sleep(0.05)
    out, log = "".join(api.out), api.log.read_text()
    assert 'GET /ready HTTP/1.1" 503' in out, out
    assert "***" in api.out[0] and "127.0.0.1:1" in api.out[0]  # the URL shown, masked
    # and shown alike in the start line and a 503: user kept, password masked
    shown = "://postgres:***@127.0.0.1:1/test"
    assert shown in api.out[0], (shown, api.out[0])
    assert any(shown in detail(r) for r in answers), (shown, [detail(r) for r in answers])
    assert PASSWORD not in out and PASSWORD not in log


def test_a_kept_alive_connection_answers_at_once(postgresql_api: Api) -> None:
    """/health on one kept-alive connection: a few ms each, not the 40 ms of a delayed ACK.

    A delayed ACK makes every request take >= 40 ms; load only makes some slow, so the
    fastest of 15 decides (the median < 20 ms could be missed on a loaded machine)."""
    with httpx.Client(base_url=postgresql_api.base, timeout=60) as client:
        assert client.get("/health").status_code == 200
        times = []
        for _ in range(15):
            start = time.perf_counter()
            assert client.get("/health").status_code == 200
            times.append(time.perf_counter() - start)
    assert min(times) < 0.035, [round(t * 1000, 1) for t in times]


def test_ready_is_200_on_a_storage_that_is_up(postgresql_api: Api) -> None:
    r = postgresql_api.anon.get("/ready")
    assert r.status_code == 200 and r.json()["status"] == "ready", r.text


# ---- `ocptune serve` -------------------------------------------------------------------------


def test_serve_refuses_a_remote_host_without_a_token(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.delenv("OCPTUNE_API_TOKEN", raising=False)
    port = free_port()
    db = tmp_path / "never.db"
    args = ["serve", "--host", "0.0.0.0", "--port", str(port), "--storage", f"sqlite:///{db}"]
    code, out = run(args, timeout=60, log=tmp_path / "serve.log")
    err = (tmp_path / "serve.log").read_text()
    assert code == 2, err
    errors = [line for line in err.splitlines() if line.startswith("error:")]
    assert len(errors) == 1, err
    assert "OCPTUNE_API_TOKEN" in errors[0] and "0.0.0.0" in errors[0] and "loopback" in errors[0]
    assert "Traceback" not in err
    assert "ocptune API on" not in out
    with socket.socket() as s:  # the port was never taken
        s.bind(("0.0.0.0", port))
    assert not db.exists()


def test_serve_on_a_remote_host_with_a_token(tmp_path: Path) -> None:
    port = free_port()
    args = [
        "serve",
        "--host",
        "0.0.0.0",
        "--port",
        str(port),
        "--storage",
        f"sqlite:///{tmp_path / 'x.db'}",
    ]
    with started(args, log=tmp_path / "serve.log", env={"OCPTUNE_API_TOKEN": "t0k"}) as proc:
        assert proc.stdout is not None
        line = proc.stdout.readline()
        assert f"http://0.0.0.0:{port}/" in line, (line, (tmp_path / "serve.log").read_text())
        assert "t0k" not in line
        assert "writes need the bearer token" in line and "refused" not in line, line
        deadline = time.monotonic() + 30
        while True:
            try:
                r = httpx.get(f"http://127.0.0.1:{port}/health", timeout=5)
                break
            except httpx.TransportError:
                assert time.monotonic() < deadline and proc.poll() is None
                time.sleep(0.05)
        assert r.status_code == 200


def test_serve_without_a_token_says_at_start_that_writes_are_refused(down_api: Down) -> None:
    first = down_api.out[0]  # the start-up line, before any request
    assert first.startswith("ocptune API on http://127.0.0.1:"), first
    assert "writes refused (no OCPTUNE_API_TOKEN)" in first, first


def test_serve_help_names_the_token(capsys: pytest.CaptureFixture[str]) -> None:
    """In this process: ``--help`` only parses (the refusal above runs the real command)."""
    from ocptune.service.cli import main

    assert main(["serve", "--help"]) == 0
    out = capsys.readouterr().out
    assert "OCPTUNE_API_TOKEN" in out and "--host" in out and "OCPTUNE_PROTECT_READS" in out
