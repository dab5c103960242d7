"""A study of a user's problem package, end to end, as real processes on the real PostgreSQL.

The cart-pole package (``examples/cartpole``) with its plant exported by third-party
exporters in the session's set-up — ``pythonfmu`` (FMI 2.0) and ``pythonfmu3`` (FMI 3.0),
tests/_cartpole.py — is checked with ``ocptune scenario check`` and submitted with
``ocptune tune --scenarios <its path>`` from a working directory of its own. The submitter
is stopped (SIGTERM) once the study is stored with its baseline; then the package directory
is deleted and a worker started in another, empty working directory with a fresh
``$OCPTUNE_CACHE`` finishes the 4-trial study (``--study``, and a queue worker serving the
storage): everything it needs comes from the storage and the artifact store. What is
checked, from outside: the study in the database (its spec names ``package:<sha256>``, the
sha256 of the artifact file; its budget met, trials complete on the FMU plant), the
worker's cache (the package unpacked there), its working directory (untouched).

And for a package that fails validation, every field of tests/test_problem_package.py's
list: ``tune`` and ``scenario check`` exit 2 with one line naming the file and the field,
and nothing is stored — no study in the database, no artifact directory. A queue worker
whose artifact store lacks a study's package leaves that study to others and says why.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import signal
import subprocess
import sys
import time
import uuid
from collections.abc import Callable, Iterator
from pathlib import Path

import optuna
import pytest
from optuna.trial import TrialState

from ocptune.service.cli import main
from ocptune.storage import artifact_store, make_storage
from ocptune.tuner import SearchSpace, StudySpec, create_study
from tests._api import own_database
from tests._cartpole import PACKAGE, cartpole_package
from tests._procs import OCPTUNE, left_in_group, started
from tests.test_problem_package import CASES

pytestmark = [
    pytest.mark.filterwarnings("ignore::optuna.exceptions.ExperimentalWarning"),
    pytest.mark.filterwarnings("ignore:Heartbeat of storage:UserWarning"),
]

SIM_TIME = "0.5"  # [s] of the package's 3 s: 20 steps per run, trials of tens of ms
TIMEOUT_S = 180


@pytest.fixture
def own_db(pg_url: str) -> Iterator[str]:
    """A database of its own (a queue worker serves every study of its storage)."""
    with own_database(pg_url, "ocptune_test_pkg") as url:
        yield url


def run(args: list[str], *, cwd: Path, env: dict[str, str]) -> subprocess.CompletedProcess:
    return subprocess.run(
        [*OCPTUNE, *args],
        cwd=cwd,
        env={**os.environ, **env},
        capture_output=True,
        text=True,
        timeout=TIMEOUT_S,
    )


def wait_for(what: str, condition: Callable[[], bool], timeout: float, log: Path) -> None:
    deadline = time.monotonic() + timeout
    while not condition():
        if time.monotonic() > deadline:
            raise AssertionError(f"not within {timeout} s: {what}\n{log.read_text()[-3000:]}")
        time.sleep(0.05)


def stored_with_baseline(url: str, name: str) -> bool:
    storage = make_storage(url)
    try:
        attrs = storage.get_study_user_attrs(storage.get_study_id_from_name(name))
    except KeyError:
        return False
    finally:
        storage.engine.dispose()
    return "baseline" in attrs


#: the submitter's budget is far more than it can evaluate before its SIGTERM (a trial here
#: is 0.1-0.5 s): with 4 it evaluated all of them once on a quiet machine, and the worker
#: elsewhere had nothing left; that worker evaluates LEFT of them (--max-trials)
BUDGET, LEFT = 40, 2


@pytest.mark.parametrize(("version", "mode"), [("2.0", "study"), ("3.0", "queue")])
def test_a_package_study_needs_nothing_of_the_submitter(
    own_db: str, tmp_path: Path, cartpole_fmus: dict[str, Path], version: str, mode: str
) -> None:
    submit, elsewhere, shared = tmp_path / "submit", tmp_path / "elsewhere", tmp_path / "shared"
    submit.mkdir()
    elsewhere.mkdir()
    pkg = cartpole_package(submit / "cartpole", cartpole_fmus[version])
    env = {"OCPTUNE_CACHE": str(tmp_path / "submitter-cache")}

    check = run(["scenario", "check", "cartpole/", "--sim-time", SIM_TIME, "--json"], cwd=submit,
                env=env)  # fmt: skip
    assert check.returncode == 0, check.stderr
    report = json.loads(check.stdout)
    assert report["usable"] and report["plant"] == "fmu"
    assert report["package"]["plant"]["fmi_version"] == version
    assert report["plant_vs_model"]["agree"], report["plant_vs_model"]
    assert report["baseline"]["fallbacks"] == 0

    name = f"pkg-{uuid.uuid4().hex[:10]}"
    tune = ["tune", "--study", name, "--storage", own_db, "--scenarios", "cartpole/",
            "--trials", str(BUDGET), "--sim-time", SIM_TIME,
            "--artifacts", str(shared)]  # fmt: skip
    with started(tune, log=tmp_path / "tune.log", env=env, cwd=submit) as proc:
        # the submitter stores the spec and the baseline, then starts its worker process:
        # stopped then, it leaves the trials to the worker below
        wait_for("the study stored", lambda: stored_with_baseline(own_db, name), 60,
                 tmp_path / "tune.log")  # fmt: skip
        os.killpg(proc.pid, signal.SIGTERM)
        proc.communicate(timeout=60)
        assert not left_in_group(proc.pid)
    study = optuna.load_study(study_name=name, storage=own_db)
    done_before = sum(t.state in (TrialState.COMPLETE, TrialState.PRUNED) for t in study.trials)
    assert done_before < BUDGET - LEFT, "the submitter evaluated the budget: nothing left to test"

    spec = study.user_attrs["ocptune_spec"]
    (scenario,) = spec["scenarios"]
    sha = scenario.removeprefix("package:")
    artifact = shared / f"package-{sha}"
    assert hashlib.sha256(artifact.read_bytes()).hexdigest() == sha
    assert "cartpole" not in json.dumps(spec)  # no path, no name of the submitter's
    assert spec["space"]["length_bounds"] == [0.05, 1.0]  # the package's [search] table

    shutil.rmtree(pkg)  # nothing of the submitter's is needed from here on
    worker_cache = tmp_path / "worker-cache"
    target = ["--study", name] if mode == "study" else ["--idle-exit", "1"]
    worker = ["--log-level", "INFO", "worker", "--storage", own_db, "--artifacts", str(shared),
              "--json", "--max-trials", str(LEFT), *target]  # fmt: skip
    done = run(worker, cwd=elsewhere, env={"OCPTUNE_CACHE": str(worker_cache)})
    assert done.returncode == 0, done.stderr[-3000:]
    out = json.loads(done.stdout)["worker"]
    reports = [out] if mode == "study" else out["served"]
    assert [r["study"] for r in reports] == [name], out
    assert reports[0]["evaluated"] == LEFT, out
    assert not reports[0]["gave_up"], out

    trials = optuna.load_study(study_name=name, storage=own_db).trials
    evaluated = [t for t in trials if t.state in (TrialState.COMPLETE, TrialState.PRUNED)]
    assert len(evaluated) == done_before + LEFT
    complete = [t for t in trials if t.state == TrialState.COMPLETE]
    assert complete, [(t.number, t.state, t.user_attrs.get("prune_reason")) for t in trials]
    assert all(t.user_attrs[scenario]["n_steps"] == 20 for t in complete)  # 2 runs × 0.5 s
    assert (worker_cache / "packages" / sha / "ocptune.toml").is_file()
    assert (worker_cache / "packages" / sha / "cartpole.fmu").is_file()
    assert list(elsewhere.iterdir()) == []


def test_a_queue_worker_without_the_package_leaves_the_study_to_others(
    own_db: str, tmp_path: Path, cartpole_fmus: dict[str, Path], monkeypatch: pytest.MonkeyPatch
) -> None:
    """A study as the HTTP API creates it (the package published, no baseline): a queue
    worker given another artifact directory cannot fetch the package and says so; one
    given the study's measures the baseline and evaluates its trials."""
    from ocptune.tuner.packages import publish

    monkeypatch.setenv("OCPTUNE_CACHE", str(tmp_path / "api-cache"))
    store = tmp_path / "store"
    pkg = cartpole_package(tmp_path / "p", cartpole_fmus["2.0"])
    name_of_pkg = publish(artifact_store(store), pkg)
    spec = StudySpec(
        scenarios=(name_of_pkg,),
        scenario_options={name_of_pkg: {"plant": "rk4"}},
        sim_time=0.3,
        space=SearchSpace(length_bounds=(0.05, 1.0), horizon_bounds=(0.25, 3.0)),
        n_trials=2,
    )
    name = f"pkg-{uuid.uuid4().hex[:10]}"
    create_study(name, make_storage(own_db, create_tables=True), spec, measure_baseline=False)

    args = ["worker", "--storage", own_db, "--idle-exit", "0", "--json"]
    env = {"OCPTUNE_CACHE": str(tmp_path / "worker-cache")}
    lost = run([*args, "--artifacts", str(tmp_path / "other")], cwd=tmp_path, env=env)
    assert lost.returncode == 0, lost.stderr[-3000:]
    (served,) = json.loads(lost.stdout)["worker"]["served"]
    assert served["study"] == name and served["gave_up"] and served["evaluated"] == 0
    assert "cannot be fetched" in served["stop_reason"]
    assert f"package-{name_of_pkg.removeprefix('package:')}" in served["stop_reason"]
    assert "--artifacts" in served["stop_reason"]

    found = run([*args, "--artifacts", str(store)], cwd=tmp_path, env=env)
    assert found.returncode == 0, found.stderr[-3000:]
    (served,) = json.loads(found.stdout)["worker"]["served"]
    assert served["baseline_measured"] and served["evaluated"] == 2, served


# ---- invalid packages store nothing ------------------------------------------------------


@pytest.fixture
def bad_pkg(tmp_path: Path, cartpole_fmus: dict[str, Path]) -> Path:
    return cartpole_package(tmp_path / "cartpole", cartpole_fmus["2.0"])


def _nothing_stored(url: str, name: str, artifacts: Path) -> None:
    assert name not in optuna.get_all_study_names(storage=make_storage(url))
    assert not artifacts.exists()


@pytest.mark.parametrize(
    ("edit", "file", "field", "words"),
    [pytest.param(c[1], c[2], c[3], c[4], id=c[0]) for c in CASES],
)
def test_an_invalid_field_is_named_once_and_nothing_is_stored(
    pg_url: str,
    bad_pkg: Path,
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    monkeypatch: pytest.MonkeyPatch,
    edit: Callable[[Path], None],
    file: str,
    field: str,
    words: str,
) -> None:
    monkeypatch.setenv("OCPTUNE_CACHE", str(tmp_path / "cache"))
    edit(bad_pkg)
    name, artifacts = f"pkg-{uuid.uuid4().hex[:10]}", tmp_path / "artifacts"
    for argv in (
        ["tune", "--study", name, "--storage", pg_url, "--scenarios", str(bad_pkg),
         "--trials", "4", "--artifacts", str(artifacts)],
        ["scenario", "check", str(bad_pkg)],
    ):  # fmt: skip
        code = main(argv)
        out, err = capsys.readouterr()
        lines = err.splitlines()
        assert code == 2, (argv[0], out, err)
        assert len(lines) == 1, err
        assert lines[0].startswith(f"error: cartpole/{file}: {field}"), lines[0]
        assert words in lines[0], lines[0]
        _nothing_stored(pg_url, name, artifacts)


def test_an_fmu_that_does_not_instantiate_is_refused_before_anything_is_stored(
    pg_url: str, tmp_path: Path
) -> None:
    """Statically fine (its modelDescription.xml maps), but its slave fails when built:
    ``tune`` builds the plant once before it stores the package."""
    src = (PACKAGE / "CartPole2.py").read_text()
    src = src.replace(
        "        super().__init__(**kwargs)\n",
        "        super().__init__(**kwargs)\n"
        '        if kwargs["instance_name"] != "dummyInstance":  # not the exporter\'s call\n'
        '            raise RuntimeError("no licence for this machine")\n',
        1,
    )
    (tmp_path / "build").mkdir()
    (tmp_path / "build" / "CartPole2.py").write_text(src)
    subprocess.run(
        [sys.executable, "-m", "pythonfmu", "build", "-f", "CartPole2.py"],
        cwd=tmp_path / "build",
        check=True,
        capture_output=True,
        timeout=120,
    )
    pkg = cartpole_package(tmp_path / "cartpole", tmp_path / "build" / "CartPole2.fmu")
    name, artifacts = f"pkg-{uuid.uuid4().hex[:10]}", tmp_path / "artifacts"
    env = {"OCPTUNE_CACHE": str(tmp_path / "cache")}
    for args in (
        ["tune", "--study", name, "--storage", pg_url, "--scenarios", "cartpole",
         "--artifacts", str(artifacts)],
        ["scenario", "check", "cartpole"],
    ):  # fmt: skip
        proc = run(args, cwd=tmp_path, env=env)
        assert proc.returncode == 2, proc.stderr
        # one error, with the FMU's own log text (its lines kept) after file and field
        assert proc.stderr.startswith("error: cartpole/ocptune.toml: [plant] fmu: "), proc.stderr
        assert proc.stderr.count("error:") == 1, proc.stderr
        assert "no licence for this machine" in proc.stderr, proc.stderr
        assert "Traceback" not in proc.stderr
        _nothing_stored(pg_url, name, artifacts)
    assert pkg.is_dir()
