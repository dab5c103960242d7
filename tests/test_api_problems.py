"""Problem packages over the HTTP API, from outside: ``ocptune serve`` and ``ocptune worker``
as real processes on the real PostgreSQL, over a real socket.

* ``POST /problems`` with the cart-pole package (its plant an FMI 2.0 FMU exported by
  pythonfmu, an FMI 3.0 one by pythonfmu3): 201 with what its toml and the FMU's
  modelDescription.xml say, the canonical archive in the artifact store under its sha256;
  the same package again (also zipped differently): 200 with the same id;
* invalid packages (a typo'd key, an unknown FMU variable, a missing file, not a zip, a
  zip-slip entry): 422 naming the file and the field, nothing stored, no study; a body over
  the package limit: 413 (while the JSON limit stays small); no token: 401; not a zip's
  media type: 415;
* a study naming ``package:<sha256>`` gets its space's bounds from the package's
  ``[search]``, runs to its budget with an ``ocptune worker`` started in another working
  directory with an empty package cache (it fetches the package from the artifact store),
  and reads back over HTTP as Optuna stores it, the package's name beside its id;
* the API process never loads the package's native code or Python: its memory maps
  (``/proc/<pid>/maps``) hold no FMU library, and the package's model module — which
  writes a file named by its process id when imported, ``OCPTUNE_TEST_IMPORT_MARKER`` —
  was imported by the worker's processes, never by the server's.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import shutil
import subprocess
import sys
import tomllib
import xml.etree.ElementTree as ET
import zipfile
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import httpx
import optuna
import pytest
from optuna.trial import TrialState

from ocptune.sim.problems import archive
from ocptune.storage import make_storage
from tests._api import own_database, served
from tests._cartpole import cartpole_package
from tests._procs import OCPTUNE, kill_group, left_in_group

pytestmark = [
    pytest.mark.filterwarnings("ignore::optuna.exceptions.ExperimentalWarning"),
    pytest.mark.filterwarnings("ignore:Heartbeat of storage:UserWarning"),
]

TOKEN = "problems-token"
AUTH = {"Authorization": f"Bearer {TOKEN}"}
ZIP = {"Content-Type": "application/zip"}
#: the JSON limit, below the cart-pole package's zip (~650 kB): the package limit is its own
BODY_LIMIT = 64 * 1024
PACKAGE_LIMIT = 4 * 2**20
MARKER_ENV = "OCPTUNE_TEST_IMPORT_MARKER"
#: appended to the package's model module: its import leaves a file named by the pid
MARKER_CODE = f"""

import os as _os
import pathlib as _pathlib

if _os.environ.get({MARKER_ENV!r}):
    _pathlib.Path(_os.environ[{MARKER_ENV!r}], str(_os.getpid())).touch()
"""


@dataclass
class Server:
    base: str
    pid: int
    db: str
    artifacts: Path
    cache: Path  # the server's package cache ($OCPTUNE_CACHE/packages)
    markers: Path
    tmp: Path
    c: httpx.Client  # sends the token
    anon: httpx.Client


@pytest.fixture(scope="module")
def db(pg_url: str) -> Iterator[str]:
    with own_database(pg_url, "test_api_problems") as url:
        yield url


@pytest.fixture(scope="module")
def server(db: str, tmp_path_factory: pytest.TempPathFactory) -> Iterator[Server]:
    tmp = tmp_path_factory.mktemp("problems_api")
    artifacts, cache, markers = tmp / "artifacts", tmp / "api-cache", tmp / "markers"
    markers.mkdir()
    env = {
        "OCPTUNE_ARTIFACTS": str(artifacts),
        "OCPTUNE_CACHE": str(cache),
        "OCPTUNE_MAX_BODY_BYTES": str(BODY_LIMIT),
        "OCPTUNE_MAX_PACKAGE_BYTES": str(PACKAGE_LIMIT),
        MARKER_ENV: str(markers),
    }
    pids: list[int] = []
    with (
        served(db, tmp / "serve.log", token=TOKEN, env=env, pids=pids) as base,
        httpx.Client(base_url=base, headers=AUTH, timeout=120) as c,
        httpx.Client(base_url=base, timeout=120) as anon,
    ):
        yield Server(base, pids[0], db, artifacts, cache / "packages", markers, tmp, c, anon)


def marked_package(dest: Path, fmu: Path) -> Path:
    """The cart-pole test package with ``fmu`` and the import marker in its model module."""
    root = cartpole_package(dest, fmu)
    with open(root / "cartpole_model.py", "a") as f:
        f.write(MARKER_CODE)
    return root


@pytest.fixture(scope="module")
def packages(cartpole_fmus: dict[str, Path], tmp_path_factory: pytest.TempPathFactory) -> dict:
    tmp = tmp_path_factory.mktemp("packages")
    return {v: marked_package(tmp / f"cartpole-fmi{v[0]}", fmu) for v, fmu in cartpole_fmus.items()}


def upload(server: Server, data: bytes, headers: dict[str, str] | None = None) -> httpx.Response:
    return server.c.post("/problems", content=data, headers={**ZIP, **(headers or {})})


@pytest.fixture(scope="module")
def fmi2(server: Server, packages: dict[str, Path]) -> dict[str, Any]:
    r = upload(server, archive(packages["2.0"]))
    assert r.status_code in (200, 201), r.text
    return r.json()


@pytest.fixture(scope="module")
def fmi3(server: Server, packages: dict[str, Path]) -> dict[str, Any]:
    r = upload(server, archive(packages["3.0"]))
    assert r.status_code in (200, 201), r.text
    return r.json()


def stored_files(server: Server) -> set[str]:
    """The artifact store's files (without the store's own probe files)."""
    if not server.artifacts.is_dir():
        return set()
    return {p.name for p in server.artifacts.iterdir() if not p.name.startswith(".")}


def cached(server: Server) -> set[str]:
    return set(os.listdir(server.cache)) if server.cache.is_dir() else set()


def study_names(server: Server) -> list[str]:
    return [s["name"] for s in server.c.get("/studies").json()["studies"]]


def model_description(fmu: Path) -> ET.Element:
    with zipfile.ZipFile(fmu) as z:
        return ET.fromstring(z.read("modelDescription.xml"))


def detail(r: httpx.Response) -> Any:
    return r.json()["detail"]


# ---- upload ---------------------------------------------------------------------------------


def test_the_cartpole_package_uploads_once_as_its_toml_and_fmu_describe_it(
    server: Server, packages: dict[str, Path]
) -> None:
    root = packages["2.0"]
    data = archive(root)
    assert len(data) > BODY_LIMIT  # the package limit let it through, not the JSON one
    sha = hashlib.sha256(data).hexdigest()
    r = upload(server, data)
    assert r.status_code == 201, r.text
    body = r.json()
    assert body["id"] == f"package:{sha}" and body["checksum"] == sha
    assert r.headers["location"] == f"/problems/package:{sha}" == body["links"]["self"]
    # the canonical archive, stored under its checksum
    on_disk = server.artifacts / f"package-{sha}"
    assert hashlib.sha256(on_disk.read_bytes()).hexdigest() == sha
    assert body["size_bytes"] == on_disk.stat().st_size

    toml = tomllib.loads((root / "ocptune.toml").read_text())
    assert body["name"] == toml["name"] and body["description"] == toml["description"]
    m, sc, pl = toml["model"], toml["scenario"], toml["plant"]
    assert [s["name"] for s in body["states"]] == m["states"]
    assert [s["unit"] for s in body["states"]] == m["state_units"]
    assert [s["name"] for s in body["inputs"]] == m["inputs"]
    assert body["control_period"] == sc["control_period"]
    assert body["baseline_intervals"] == sc["baseline_intervals"]
    assert body["baseline_horizon"] == pytest.approx(
        sc["control_period"] * sc["baseline_intervals"]
    )
    assert body["n_runs"] == len(sc["initial_states"])
    assert body["search"] == toml["search"]
    md = model_description(root / pl["fmu"])
    plant = body["plant"]
    assert (plant["kind"], plant["fmu"]) == ("fmu", pl["fmu"])
    assert (plant["fmi_version"], plant["model_name"]) == ("2.0", md.get("modelName"))
    assert md.get("fmiVersion") == "2.0" and md.get("modelName") == "CartPole2"
    assert plant["inputs"] == pl["inputs"] and plant["outputs"] == pl["outputs"]
    assert plant["initial_state"] == pl["initial_state"]
    assert plant["parameters"] == pl["parameters"]
    assert set(body["options"]) == {"plant", "duration", "plant_parameters"}
    assert set(body["files"]) == {"ocptune.toml", "cartpole_model.py", "cartpole.fmu"}

    # the same package again: 200, the same id, nothing stored twice
    again = upload(server, data)
    assert again.status_code == 200, again.text
    assert again.json() == body
    # the same files zipped otherwise (a top folder, other order, times, compression)
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_STORED) as z:
        for f in sorted(root.iterdir(), reverse=True):
            z.write(f, f"cartpole/{f.name}")
    other = upload(server, buf.getvalue())
    assert other.status_code == 200, other.text
    assert other.json()["id"] == body["id"]
    assert (
        sorted(n for n in stored_files(server) if n.startswith("package-")).count(f"package-{sha}")
        == 1
    )

    # read back: by id, by the bare sha256, in the list
    assert server.anon.get(f"/problems/package:{sha}").json() == body
    assert server.anon.get(f"/problems/{sha}").json() == body
    listed = server.anon.get("/problems").json()
    assert body in listed["problems"]


def test_the_uploaded_packages_page_by_links_next(
    server: Server, fmi2: dict[str, Any], fmi3: dict[str, Any]
) -> None:
    pages, link = [], "/problems?limit=1"
    while link is not None:
        page = server.anon.get(link).json()
        assert len(page["problems"]) <= 1
        pages.append(page)
        link = page["links"]["next"]
    ids = [p["id"] for page in pages for p in page["problems"]]
    on_disk = {n for n in stored_files(server) if n.startswith("package-")}
    assert len(ids) == len(set(ids)) == len(on_disk) == pages[0]["total"]
    assert {fmi2["id"], fmi3["id"]} <= set(ids)
    assert {i.replace("package:", "package-") for i in ids} == on_disk
    assert server.anon.get("/problems", params={"limit": 501}).status_code == 422


def _edit_toml(old: str, new: str) -> Any:
    def edit(root: Path) -> None:
        text = (root / "ocptune.toml").read_text()
        assert old in text
        (root / "ocptune.toml").write_text(text.replace(old, new))

    return edit


def _xml_bomb(root: Path) -> None:
    """The FMU's modelDescription.xml made 2,000,000 empty elements (8 MB; the upload's zip
    stays small): fault testing's 210 KiB upload of such an FMU got 201 and took the API
    from 239 MB to 1.2 GB."""
    fmu = root / "cartpole.fmu"
    with zipfile.ZipFile(fmu) as z:
        entries = {i.filename: z.read(i) for i in z.infolist()}
    head = b'<?xml version="1.0"?><fmiModelDescription fmiVersion="2.0" modelName="m" guid="g">'
    entries["modelDescription.xml"] = head + b"<a/>" * 2_000_000 + b"</fmiModelDescription>"
    with zipfile.ZipFile(fmu, "w", zipfile.ZIP_DEFLATED) as z:
        for name, data in entries.items():
            z.writestr(name, data)


def _zeros(root: Path) -> bytes:
    """The package and 65 MiB of zeros, deflated to a small zip: fault testing's 457 KiB zip
    of 250 MiB of zeros was refused (422) only when published, its files left in the
    package cache and the API's memory 373 MB higher."""
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as z:
        for path in sorted(root.rglob("*")):
            if path.is_file():
                z.write(path, path.relative_to(root).as_posix())
        z.writestr("zeros.bin", bytes(65 * 2**20))
    return buf.getvalue()


def _zip_slip(_: Path) -> bytes:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as z:
        z.writestr("ocptune.toml", (_ / "ocptune.toml").read_text())
        z.writestr("../escaped.py", "raise SystemExit('unpacked outside the package')\n")
    return buf.getvalue()


#: mutation -> (edit of a copy of the package, or the body; file; field; words of the message)
INVALID: dict[str, tuple[Any, str, str, str]] = {
    "typo-key": (
        _edit_toml("control_period", "control_periode"),
        "ocptune.toml",
        "[scenario] control_periode",
        "did you mean 'control_period'",
    ),
    "unknown-fmu-variable": (
        _edit_toml('theta = "phi"', 'theta = "phi_angle"'),
        "ocptune.toml",
        "[plant.outputs] theta",
        "the FMU has no variable 'phi_angle' (its outputs: x, phi, x_dot, phi_dot)",
    ),
    "missing-file": (
        lambda root: (root / "cartpole.fmu").unlink(),
        "ocptune.toml",
        "[plant] fmu",
        "'cartpole.fmu': no such file in the package",
    ),
    "not-a-zip": (lambda _: b"ocptune.toml is in here, honest", "the archive", "", "not a zip"),
    "zip-slip": (_zip_slip, "the archive", "", "'../escaped.py' leaves the package"),
    "zeros": (_zeros, "the archive", "", "more than the limit of 67108864"),
    "xml-bomb": (_xml_bomb, "ocptune.toml", "[plant] fmu", "holds more than 200000 elements"),
}


@pytest.mark.parametrize("mutation", list(INVALID))
def test_an_invalid_package_is_a_422_naming_file_and_field_and_stores_nothing(
    server: Server, packages: dict[str, Path], tmp_path: Path, mutation: str
) -> None:
    edit, file, field, words = INVALID[mutation]
    root = shutil.copytree(packages["2.0"], tmp_path / "pkg")
    made = edit(root)
    data = made if isinstance(made, bytes) else archive(root)
    before = (stored_files(server), cached(server), study_names(server))
    r = upload(server, data)
    assert r.status_code == 422, r.text
    (error,) = detail(r)
    assert error["loc"] == ["body"] and error["type"] == "package_error"
    assert error["ctx"] == {"file": file, "field": field}
    assert error["msg"].startswith(f"{file}: {field}: " if field else f"{file}: ")
    assert words in error["msg"], error["msg"]
    assert (stored_files(server), cached(server), study_names(server)) == before
    assert not list(server.tmp.parent.rglob("escaped.py"))


def test_a_package_over_its_limit_is_413_and_json_keeps_its_own_limit(server: Server) -> None:
    before = stored_files(server)
    big = os.urandom(PACKAGE_LIMIT + 1)
    r = upload(server, big)
    assert r.status_code == 413, r.text
    assert str(PACKAGE_LIMIT) in detail(r)

    def chunks() -> Iterator[bytes]:
        step = 1 << 16
        for i in range(0, len(big), step):
            yield big[i : i + step]

    r = server.c.post("/problems", content=chunks(), headers=ZIP)
    assert r.request.headers.get("transfer-encoding") == "chunked"
    assert r.status_code == 413, r.text
    assert stored_files(server) == before
    # a JSON body is still held to OCPTUNE_MAX_BODY_BYTES
    name = "too-big-json"
    r = server.c.post(
        "/studies", json={"name": name, "scenarios": ["pendulum1"], "x": "y" * BODY_LIMIT}
    )
    assert r.status_code == 413 and str(BODY_LIMIT) in detail(r), r.text


def test_an_upload_without_the_token_is_401_and_stores_nothing(
    server: Server, packages: dict[str, Path], tmp_path: Path
) -> None:
    root = shutil.copytree(packages["2.0"], tmp_path / "pkg")
    _edit_toml("bring the cart back", "bring the cart (never uploaded) back")(root)
    data = archive(root)
    sha = hashlib.sha256(data).hexdigest()
    before = (stored_files(server), cached(server))
    for headers in ({}, {"Authorization": "Bearer wrong"}, {"Authorization": TOKEN}):
        r = server.anon.post("/problems", content=data, headers={**ZIP, **headers})
        assert r.status_code == 401, r.text
        assert r.headers["www-authenticate"].startswith("Bearer")
    assert (stored_files(server), cached(server)) == before
    assert server.anon.get(f"/problems/package:{sha}").status_code == 404


def test_a_body_that_is_not_a_zip_media_type_is_415(
    server: Server, packages: dict[str, Path]
) -> None:
    data = archive(packages["2.0"])
    for media in ("application/json", "application/octet-stream", "text/plain"):
        r = upload(server, data, {"Content-Type": media})
        assert r.status_code == 415, r.text
        assert "application/zip" in detail(r)


def test_an_unknown_problem_is_404(server: Server) -> None:
    for ident in ("package:" + "0" * 64, "0" * 64, "package:nonsense", "cartpole"):
        r = server.anon.get(f"/problems/{ident}")
        assert r.status_code == 404, r.text
        assert "POST /problems" in detail(r)


# ---- studies on a package -------------------------------------------------------------------


@pytest.mark.parametrize(
    ("scenarios", "options", "loc", "words"),
    [
        (
            ["package:" + "ab" * 32],
            {},
            ["body", "scenarios", 0],
            "upload it first with POST /problems",
        ),
        (["pendulum1", "package:" + "ab" * 32], {}, ["body", "scenarios", 1], "POST /problems"),
        (["package:abc"], {}, ["body", "scenarios", 0], "not a problem package id"),
        (["./cartpole/"], {}, ["body", "scenarios", 0], "is a path"),
        (
            ["{id}"],
            {"{id}": {"plnt": "rk4"}},
            ["body", "scenario_options"],
            "takes no option 'plnt'",
        ),
        (["{id}"], {"{id}": {"plant": "model"}}, ["body", "scenario_options"], "`plant` must be"),
        (["{id}"], {"{id}": {"duration": 0.01}}, ["body", "scenario_options"], "`duration`"),
        (
            ["{id}"],
            {"{id}": {"plant_parameters": {"m_polex": 0.2}}},
            ["body", "scenario_options"],
            "the FMU has no variable 'm_polex'",
        ),
        (
            ["{id}"],
            {"{id}": {"plant_parameters": {"m_pole": "heavy"}}},
            ["body", "scenario_options"],
            "'m_pole'",
        ),
    ],
    ids=[
        "not-uploaded",
        "second-not-uploaded",
        "malformed-id",
        "a-path",
        "unknown-option",
        "bad-plant",
        "short-duration",
        "unknown-fmu-parameter",
        "parameter-not-a-number",
    ],
)
def test_a_study_on_an_unknown_package_or_with_bad_options_is_a_422_at_the_field(
    server: Server,
    fmi2: dict[str, Any],
    scenarios: list[str],
    options: dict[str, Any],
    loc: list[Any],
    words: str,
) -> None:
    pid = fmi2["id"]
    body = {
        "name": "refused",
        "scenarios": [s.replace("{id}", pid) for s in scenarios],
        "scenario_options": {k.replace("{id}", pid): v for k, v in options.items()},
        "n_trials": 2,
    }
    r = server.c.post("/studies", json=body)
    assert r.status_code == 422, r.text
    (error,) = detail(r)
    assert error["loc"] == loc and words in error["msg"], error
    assert server.c.get("/studies/refused").status_code == 404


def run_worker(server: Server, study: str, tmp: Path, *, timeout: float = 300) -> dict:
    """``ocptune worker --study`` in another working directory (empty) with an empty package
    cache, to its end; its ``--json`` report."""
    cwd, cache = tmp / "elsewhere", tmp / "worker-cache"
    cwd.mkdir()
    env = {**os.environ, "OCPTUNE_CACHE": str(cache), MARKER_ENV: str(server.markers)}
    args = ["--log-level", "INFO", "worker", "--study", study, "--storage", server.db]
    args += ["--artifacts", str(server.artifacts), "--json"]
    log = tmp / "worker.log"
    with open(log, "w") as err:
        proc = subprocess.Popen(
            [*OCPTUNE, *args],
            stdout=subprocess.PIPE,
            stderr=err,
            text=True,
            cwd=cwd,
            env=env,
            start_new_session=True,
        )
        try:
            out, _ = proc.communicate(timeout=timeout)
        finally:
            kill_group(proc.pid)
            proc.wait(timeout=30)
    assert proc.returncode == 0, log.read_text()[-4000:]
    assert not left_in_group(proc.pid)
    assert list(cwd.iterdir()) == []  # nothing written where it was started
    assert (cache / "packages").is_dir()  # it fetched the package into its empty cache
    return json.loads(out)


def native_and_user_code_of(pid: int, markers: Path, fmu_names: tuple[str, ...]) -> list[str]:
    """What of the package process ``pid`` holds: memory-mapped FMU libraries (anything of
    an unpacked FMU), open files of the package's model or FMU, and its import marker."""
    maps = Path(f"/proc/{pid}/maps").read_text()
    found = [
        line
        for line in maps.splitlines()
        if any(n in line for n in fmu_names) or "pythonfmu" in line
    ]
    for fd in Path(f"/proc/{pid}/fd").iterdir():
        try:
            target = os.readlink(fd)
        except OSError:
            continue
        if "cartpole_model" in target or any(n in target for n in fmu_names):
            found.append(target)
    if (markers / str(pid)).exists():
        found.append("the package's model module was imported")
    return found


#: a process that loads the package and builds its FMU plant, then waits
_LOADS_THE_PLANT = """
import sys
from ocptune.sim.problems import load_package
plant = load_package(sys.argv[1]).plant_factory()()
print("loaded", flush=True)
sys.stdin.read()
"""


def check_sees_a_loaded_plant(root: Path, markers: Path, fmu_name: str, tmp: Path) -> None:
    """The check of :func:`native_and_user_code_of` finds the FMU's library and the import
    marker in a process that did load them (so its empty answer for the API means
    something)."""
    markers.mkdir(exist_ok=True)
    env = {**os.environ, "OCPTUNE_CACHE": str(tmp / "probe-cache"), MARKER_ENV: str(markers)}
    proc = subprocess.Popen(
        [sys.executable, "-c", _LOADS_THE_PLANT, str(root)],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
        env=env,
        start_new_session=True,
    )
    try:
        assert proc.stdout is not None and proc.stdout.readline() == "loaded\n"
        found = native_and_user_code_of(proc.pid, markers, (fmu_name, ".fmu"))
        assert any(line.endswith(f"{fmu_name}.so") for line in found), found
        assert "the package's model module was imported" in found
    finally:
        kill_group(proc.pid)
        proc.wait(timeout=30)


def stored_study(server: Server, name: str) -> optuna.Study:
    storage = make_storage(server.db)
    return optuna.load_study(study_name=name, storage=storage)


def all_trials(server: Server, name: str) -> list[dict[str, Any]]:
    trials: list[dict[str, Any]] = []
    link: str | None = f"/studies/{name}/trials?limit=2"
    while link is not None:
        page = server.anon.get(link).json()
        trials += page["trials"]
        link = page["links"]["next"]
    return trials


def run_study_on(
    server: Server, problem: dict[str, Any], name: str, n: int, tmp: Path
) -> tuple[dict[str, Any], list[dict[str, Any]], optuna.Study]:
    """Create a study of ``n`` trials on ``problem`` over HTTP, run a worker to its budget;
    the status before, every trial over HTTP, and Optuna's study."""
    pid = problem["id"]
    r = server.c.post(
        "/studies",
        json={
            "name": name,
            "scenarios": [pid],
            "sim_time": 0.5,
            "space": {"intervals": [1, 2]},  # the bounds: the package's [search]
            "n_trials": n,
            "seed": 3,
        },
    )
    assert r.status_code == 201, r.text
    before = server.anon.get(f"/studies/{name}").json()
    assert before["state"] == "waiting" and before["baseline"] is None
    assert before["problems"] == {pid: {"name": "cartpole", "links": {"self": f"/problems/{pid}"}}}
    assert before["control_period"] == problem["control_period"]
    space = before["spec"]["space"]
    assert space["length_bounds"] == problem["search"]["length_bounds"]
    assert space["horizon_bounds"] == problem["search"]["horizon_bounds"]

    report = run_worker(server, name, tmp)
    assert report["worker"]["stop_reason"] == "budget met", report["worker"]
    study = stored_study(server, name)
    return before, all_trials(server, name), study


def check_read_back(
    server: Server, problem: dict[str, Any], name: str, n: int, trials: list, study: optuna.Study
) -> None:
    pid = problem["id"]
    status = server.anon.get(f"/studies/{name}").json()
    assert status["state"] == "done" and status["done"] == n, status
    assert status["baseline"] == study.user_attrs["baseline"] and pid in status["baseline"]
    stored = {t.number: t for t in study.get_trials(deepcopy=False)}
    assert [t["number"] for t in trials] == sorted(stored)
    finished = [t for t in trials if t["state"] in ("complete", "pruned")]
    assert len(finished) == n
    for view in trials:
        t = stored[view["number"]]
        assert view["state"] == t.state.name.lower()
        assert view["params"] == t.params
        assert view["values"] == (
            None if t.values is None else {"J1": t.values[0], "J2": t.values[1]}
        )
        assert view["problems"][pid]["name"] == "cartpole"
        if t.state in (TrialState.COMPLETE, TrialState.PRUNED):
            assert view["metrics"][pid] == t.user_attrs[pid]
    one = server.anon.get(f"/studies/{name}/trials/{trials[0]['number']}").json()
    assert one == trials[0]


def test_a_study_on_the_fmi2_package_runs_through_a_worker_that_fetches_it(
    server: Server, fmi2: dict[str, Any], packages: dict[str, Path], tmp_path: Path
) -> None:
    n = 4
    _, trials, study = run_study_on(server, fmi2, "cartpole-fmi2", n, tmp_path)
    check_read_back(server, fmi2, "cartpole-fmi2", n, trials, study)
    assert any(t["state"] == "complete" for t in trials)
    # the worker's processes imported the package's model; the server never did, nor did
    # it map the FMU's library
    imported = {p.name for p in server.markers.iterdir()}
    assert imported and str(server.pid) not in imported
    assert native_and_user_code_of(server.pid, server.markers, ("CartPole2", ".fmu")) == []
    check_sees_a_loaded_plant(packages["2.0"], tmp_path / "markers", "CartPole2", tmp_path)


def test_a_study_on_the_fmi3_package_runs_too(
    server: Server, fmi3: dict[str, Any], packages: dict[str, Path], tmp_path: Path
) -> None:
    md = model_description(packages["3.0"] / "cartpole.fmu")
    assert md.get("fmiVersion").startswith("3.") and md.get("modelName") == "CartPole3"
    plant = fmi3["plant"]
    assert (plant["fmi_version"], plant["model_name"]) == (md.get("fmiVersion"), "CartPole3")
    n = 2
    _, trials, study = run_study_on(server, fmi3, "cartpole-fmi3", n, tmp_path)
    check_read_back(server, fmi3, "cartpole-fmi3", n, trials, study)
    assert native_and_user_code_of(server.pid, server.markers, ("CartPole3", ".fmu")) == []
    check_sees_a_loaded_plant(packages["3.0"], tmp_path / "markers", "CartPole3", tmp_path)


def test_a_restarted_api_reads_a_packages_view_without_parsing_its_fmu(
    server: Server, packages: dict[str, Path], db: str, tmp_path: Path
) -> None:
    """The FMU's model description is parsed at upload and what the view needs kept: a
    restarted API answers ``GET /problems`` from it (fault testing: after a restart one
    unauthenticated read parsed an uploaded FMU again, 161 -> 1,160 MB). Shown by an FMU
    that is no longer readable when the second server starts."""
    r = upload(server, archive(packages["3.0"]))
    assert r.status_code in (200, 201), r.text
    view = r.json()
    sha = view["checksum"]
    fmu = server.cache / sha / view["plant"]["fmu"]
    fmu.write_bytes(b"no longer a zip")  # any parse of it now fails
    env = {"OCPTUNE_ARTIFACTS": str(server.artifacts), "OCPTUNE_CACHE": str(server.cache.parent)}
    with (
        served(db, tmp_path / "second.log", token=TOKEN, env=env) as base,
        httpx.Client(base_url=base, timeout=120) as anon,
    ):
        again = anon.get(f"/problems/{view['id']}")
        assert again.status_code == 200, again.text
        assert again.json()["plant"]["model_name"] == view["plant"]["model_name"]
        listed = anon.get("/problems")
        assert listed.status_code == 200, listed.text
