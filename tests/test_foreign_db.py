"""Databases that are not ocptune study databases: another application's, damaged ones,
and studies whose stored spec is missing or malformed.

The truth is read from outside ocptune: the table lists through sqlite3 (read-only) and
psycopg, the files' bytes. The PostgreSQL case uses a throwaway database of its own
(created and dropped here), so that its ``public`` schema holds only the application's table.
"""

from __future__ import annotations

import sqlite3
import uuid
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import optuna
import psycopg
import pytest
from sqlalchemy import make_url

from ocptune.service.cli import main
from ocptune.storage import NotAStudyDatabaseError, has_schema, make_storage
from ocptune.tuner.errors import InvalidStudySpecError
from ocptune.tuner.runner import existing_spec
from ocptune.tuner.study import load_study
from tests.conftest import PG_URL

pytestmark = [
    pytest.mark.filterwarnings("ignore::optuna.exceptions.ExperimentalWarning"),
    pytest.mark.filterwarnings("ignore:Heartbeat of storage:UserWarning"),
]

QUICK = ("--scenarios", "pendulum1", "--sim-time", "0.2", "--horizon-bounds", "3,6")
OPTUNA_TABLES = {"studies", "trials", "version_info", "alembic_version", "trial_values"}


def run(capsys: pytest.CaptureFixture[str], *argv: str) -> tuple[int, str, str]:
    code = main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


def commands(url: str, study: str, out: Path) -> dict[str, list[str]]:
    """The argv of each command that opens ``url``."""
    return {
        "tune": ["tune", "--study", study, "--storage", url, "--trials", "1", *QUICK],
        "worker": ["worker", "--study", study, "--storage", url],
        "report": ["report", "--study", study, "--storage", url, "--out", str(out)],
        "validate": ["validate", "--study", study, "--storage", url, "--trial", "0"],
    }


def one_error_line(code: int, out: str, err: str) -> str:
    assert code == 2 and out == "", err
    assert err.startswith("error: ") and len(err.strip().splitlines()) == 1, err
    return err


# ---- another application's database -------------------------------------------------------


def _sqlite_tables(path: Path) -> list[str]:
    with sqlite3.connect(f"file:{path}?mode=ro", uri=True) as conn:  # creates nothing
        rows = conn.execute("SELECT name FROM sqlite_master WHERE type = 'table'").fetchall()
    return sorted(r[0] for r in rows)


def _pg_url(database: str) -> str:
    """PG_URL with another database: the server, user and options OCPTUNE_TEST_PG_URL names."""
    return make_url(PG_URL).set(database=database).render_as_string(hide_password=False)


def _libpq(url: str) -> str:
    """``url`` as psycopg takes it: the same URL without SQLAlchemy's driver name."""
    return make_url(url).set(drivername="postgresql").render_as_string(hide_password=False)


def _admin() -> psycopg.Connection:
    return psycopg.connect(_libpq(PG_URL))


@pytest.fixture(params=["sqlite", "postgresql"])
def foreign(request: pytest.FixtureRequest, tmp_path: Path) -> Iterator[dict[str, Any]]:
    """A database holding an application's table ``customers`` (one row) and nothing else."""
    create = "CREATE TABLE customers (id INTEGER PRIMARY KEY, name TEXT)"
    insert = "INSERT INTO customers (id, name) VALUES (1, 'Ada')"
    if request.param == "sqlite":
        path = tmp_path / "app.db"
        with sqlite3.connect(path) as conn:
            conn.execute(create)
            conn.execute(insert)
        conn.close()

        def customers() -> list[tuple]:
            with sqlite3.connect(f"file:{path}?mode=ro", uri=True) as conn:
                return conn.execute("SELECT id, name FROM customers").fetchall()

        yield {
            "url": f"sqlite:///{path}",
            "tables": lambda: _sqlite_tables(path),
            "customers": customers,
        }
        return
    name = f"ocptune_foreign_{uuid.uuid4().hex[:10]}"
    with _admin() as admin:
        admin.autocommit = True
        admin.execute(f"CREATE DATABASE {name}")
    url = _pg_url(name)
    dsn = _libpq(url)
    with psycopg.connect(dsn) as conn:
        conn.execute(create)
        conn.execute(insert)

    def tables() -> list[str]:
        with psycopg.connect(dsn) as conn:
            rows = conn.execute(
                "SELECT table_name FROM information_schema.tables WHERE table_schema = 'public'"
            ).fetchall()
        return sorted(r[0] for r in rows)

    def pg_customers() -> list[tuple]:
        with psycopg.connect(dsn) as conn:
            return conn.execute("SELECT id, name FROM customers").fetchall()

    try:
        yield {
            "url": url,
            "tables": tables,
            "customers": pg_customers,
        }
    finally:
        with _admin() as admin:
            admin.autocommit = True
            admin.execute(f"DROP DATABASE IF EXISTS {name} WITH (FORCE)")


def test_every_command_refuses_a_foreign_database_and_creates_nothing(
    foreign: dict[str, Any], tmp_path: Path, capsys, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.chdir(tmp_path)
    before = sorted(p.name for p in tmp_path.iterdir())
    for command, argv in commands(foreign["url"], "s", tmp_path / "out").items():
        err = one_error_line(*run(capsys, *argv))
        assert "customers" in err, err  # says what it found
        if command == "tune":
            assert "another application's database" in err and "--force" in err
        else:
            assert "holds no Optuna schema" in err and "not an ocptune study database" in err
    assert foreign["tables"]() == ["customers"]
    assert sorted(p.name for p in tmp_path.iterdir()) == before  # no lock file, no artifacts
    assert not has_schema(foreign["url"])


def test_force_creates_the_schema_beside_the_applications_table(foreign: dict[str, Any]) -> None:
    with pytest.raises(NotAStudyDatabaseError, match="force=True"):
        make_storage(foreign["url"], create_tables=True)
    storage = make_storage(foreign["url"], create_tables=True, force=True)
    assert storage.get_all_studies() == []
    tables = foreign["tables"]()
    assert "customers" in tables and OPTUNA_TABLES <= set(tables)
    assert foreign["customers"]() == [(1, "Ada")]  # untouched
    make_storage(foreign["url"])  # now a study database: workers open it


def test_tune_force_runs_a_study_in_a_foreign_sqlite_file(
    tmp_path: Path, capsys, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.chdir(tmp_path)
    path = tmp_path / "app.db"
    with sqlite3.connect(path) as conn:
        conn.execute("CREATE TABLE customers (id INTEGER PRIMARY KEY)")
    conn.close()
    argv = commands(f"sqlite:///{path}", "s", tmp_path)["tune"]
    code, _, err = run(capsys, *argv, "--workers", "1", "--force", "--json")
    assert code == 0, err
    assert "customers" in _sqlite_tables(path) and "studies" in _sqlite_tables(path)
    assert len(optuna.load_study(study_name="s", storage=make_storage(f"sqlite:///{path}")).trials)


# ---- damaged SQLite files ------------------------------------------------------------------


def _real_database(path: Path) -> None:
    storage = make_storage(f"sqlite:///{path}", create_tables=True)
    study = optuna.create_study(study_name="s", storage=storage, directions=["minimize"] * 2)
    study.set_user_attr("ocptune_spec", {"scenarios": ["pendulum1"]})
    for i in range(3):
        trial = study.ask()
        trial.suggest_float("x", 0, 1)
        trial.set_user_attr("note", "x" * 2000)
        study.tell(trial, [float(i), 1.0])
    storage.engine.dispose()


def _damage(path: Path, how: str) -> None:
    data = path.read_bytes() if path.exists() else b""
    if how == "random":
        path.write_bytes(bytes(range(256)) * 40)
    elif how == "truncated":
        path.write_bytes(data[: len(data) // 2])
    else:  # every page after the first (the schema's) overwritten: tables list, pages fail
        page = int.from_bytes(data[16:18], "big")
        path.write_bytes(data[:page] + b"\xff" * (len(data) - page))


@pytest.mark.parametrize("how", ["random", "truncated", "pages"])
def test_a_damaged_sqlite_file_is_one_error_line(
    tmp_path: Path, capsys, monkeypatch: pytest.MonkeyPatch, how: str
) -> None:
    monkeypatch.chdir(tmp_path)
    path = tmp_path / "s.db"
    _real_database(path)
    _damage(path, how)
    damaged = path.read_bytes()
    before = sorted(p.name for p in tmp_path.iterdir())  # s.db and its lock file
    for argv in commands(f"sqlite:///{path}", "s", tmp_path / "out").values():
        err = one_error_line(*run(capsys, *argv))
        assert "s.db" in err and ("damaged" in err or "not a SQLite database" in err), err
    assert path.read_bytes() == damaged  # nothing written into it
    assert sorted(p.name for p in tmp_path.iterdir()) == before


# ---- studies that ocptune did not create, or whose spec was changed ----------------------


@pytest.fixture
def odd_studies(tmp_path: Path) -> str:
    """Studies made with Optuna directly: one without a spec, three with broken ones."""
    url = f"sqlite:///{tmp_path / 's.db'}"
    storage = make_storage(url, create_tables=True)
    optuna.create_study(study_name="plain", storage=storage)
    for name, spec in {
        "garbage": "garbage",
        "no-space-keys": {"scenarios": ["pendulum1"], "space": {"nodes": [1]}},
        "wrong-type": {"space": "x"},
    }.items():
        study = optuna.create_study(study_name=name, storage=storage)
        study.set_user_attr("ocptune_spec", spec)
    return url


@pytest.mark.parametrize(
    ("study", "message"),
    [
        ("garbage", "A study spec must be a mapping"),
        ("no-space-keys", "missing ['intervals', 'length_bounds', 'horizon_bounds']"),
        ("wrong-type", "A search space must be a mapping, but got 'x'"),
    ],
)
def test_a_malformed_stored_spec_is_one_clear_error(
    odd_studies: str, tmp_path: Path, capsys, study: str, message: str
) -> None:
    for argv in commands(odd_studies, study, tmp_path / "out").values():
        err = one_error_line(*run(capsys, *argv))
        assert f"Study {study!r} has a malformed stored spec" in err and message in err, err
    for call in (
        lambda: existing_spec(study, odd_studies),
        lambda: load_study(study, make_storage(odd_studies)),
    ):
        with pytest.raises(InvalidStudySpecError, match="malformed stored spec"):
            call()


def test_a_study_not_created_by_ocptune_is_named_as_such(
    odd_studies: str, tmp_path: Path, capsys
) -> None:
    for argv in commands(odd_studies, "plain", tmp_path / "out").values():
        err = one_error_line(*run(capsys, *argv))
        assert "Study 'plain' exists but was not created by ocptune" in err, err
        assert "No study named" not in err
    code, _, err = run(capsys, *commands(odd_studies, "nope", tmp_path / "out")["report"])
    assert "No study named 'nope'" in one_error_line(code, "", err)
    assert "garbage, no-space-keys, plain, wrong-type" in err  # the studies it has
