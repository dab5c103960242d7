"""``ocptune tune`` and ``ocptune worker``, in-process, on a SQLite study of ``pendulum1``.

Trials are cut to 0.1 s of simulated time (tens of ms each); `tune` spawns real worker
processes.
"""

from __future__ import annotations

import contextlib
import csv
import io
import json
import shlex
import uuid
from pathlib import Path

import numpy as np
import optuna
import pytest

from ocptune.service.cli import main
from ocptune.sim.scenarios import get_scenario
from ocptune.storage import make_storage

pytestmark = [
    pytest.mark.filterwarnings("ignore::optuna.exceptions.ExperimentalWarning"),
    pytest.mark.filterwarnings("ignore:Heartbeat of storage:UserWarning"),
]

QUICK = (
    "--scenarios",
    "pendulum1",
    "--sim-time",
    "0.1",
    "--intervals",
    "1,3",
    "--length-bounds",
    "0.1,1",
    "--horizon-bounds",
    "0.3,2",
)


def run(capsys: pytest.CaptureFixture[str], *argv: str) -> tuple[int, str, str]:
    code = main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


@pytest.fixture(scope="module")
def finished(tmp_path_factory: pytest.TempPathFactory) -> dict:
    """A study of 6 trials run by `ocptune tune --workers 2` (module-wide: it spawns)."""
    tmp = tmp_path_factory.mktemp("tune")
    url = f"sqlite:///{tmp / 'studies.db'}"
    name = f"cli-{uuid.uuid4().hex[:8]}"
    argv = ["tune", "--study", name, "--storage", url, "--trials", "6", "--workers", "2"]
    argv += [*QUICK, "--artifacts", str(tmp / "art"), "--json"]
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        code = main(argv)
    summary = json.loads(out.getvalue()) if code == 0 else None
    return {"code": code, "summary": summary, "url": url, "name": name, "tmp": tmp, "argv": argv}


def test_tune_runs_a_study_to_its_budget_with_two_workers(
    finished: dict, capsys: pytest.CaptureFixture[str]
) -> None:
    assert finished["code"] == 0
    first = finished["summary"]
    assert first["created"] is True and first["evaluated"] == 6
    assert (first["budget"], first["done"], first["budget_met"]) == (6, 6, True)
    assert len(first["workers"]) == 2  # one report per worker process
    assert sum(w["evaluated"] for w in first["workers"]) == 6
    study = optuna.load_study(study_name=finished["name"], storage=make_storage(finished["url"]))
    trials = study.get_trials()
    states = [t.state.name for t in trials]
    assert len(trials) == 6 and set(states) <= {"COMPLETE", "PRUNED"}
    for t in trials:
        if t.state.name == "COMPLETE":
            (artifact,) = t.user_attrs["artifacts"].values()
            assert (finished["tmp"] / "art" / artifact).is_file()

    # resuming with the same options evaluates nothing and prints the same counts
    code, out, err = run(capsys, *finished["argv"])
    assert code == 0, err
    summary = json.loads(out)
    assert summary["created"] is False and summary["evaluated"] == 0
    assert (summary["budget"], summary["done"], summary["budget_met"]) == (6, 6, True)
    assert summary["complete"] == states.count("COMPLETE")
    assert summary["pruned"] == states.count("PRUNED")
    assert summary["failed"] == summary["running"] == summary["waiting"] == 0
    pareto = {t.number for t in study.best_trials}
    assert {p["number"] for p in summary["pareto"]} == pareto
    assert all(len(p["values"]) == 2 for p in summary["pareto"])


def test_tune_json_summary_of_a_new_study(tmp_path: Path, capsys) -> None:
    url = f"sqlite:///{tmp_path / 's.db'}"
    code, out, err = run(
        capsys, "tune", "--study", "one", "--storage", url, "--trials", "3", *QUICK, "--json"
    )
    assert code == 0, err
    summary = json.loads(out)
    assert summary["created"] is True and summary["evaluated"] == 3
    assert summary["complete"] + summary["pruned"] == 3 and summary["budget_met"]
    assert summary["trials_per_minute"] > 0
    assert [w["evaluated"] for w in summary["workers"]] == [3]
    assert (tmp_path / "ocptune-artifacts").is_dir()  # the default: next to the database


def test_worker_on_a_finished_study_exits_at_once(
    finished: dict, capsys, no_evaluation: None
) -> None:
    # "at once": no evaluation process, no baseline (no_evaluation), not a wall-clock limit
    code, out, err = run(
        capsys, "worker", "--study", finished["name"], "--storage", finished["url"], "--json"
    )
    assert code == 0, err
    summary = json.loads(out)
    assert summary["worker"]["evaluated"] == 0 and summary["budget_met"]

    code, out, err = run(
        capsys, "worker", "--study", finished["name"], "--storage", finished["url"]
    )
    assert code == 0 and "budget met" in out and "6 of 6 trials done" in out


def test_tune_refuses_to_change_the_spec_of_a_study(finished: dict, capsys) -> None:
    code, _, err = run(
        capsys, "tune", "--study", finished["name"], "--storage", finished["url"], "--trials", "9"
    )
    assert code == 2
    assert err.startswith("error: ") and "n_trials: stored 6, given 9" in err
    assert "Traceback" not in err


@pytest.mark.parametrize(
    ("options", "message"),
    [
        (["--trials", "0"], "`--trials >= 1` must hold, but got 0"),
        (["--scenarios", "nope"], "Unknown scenario 'nope'"),
        (["--length-bounds", "0.1"], "`--length-bounds` must be 2 comma-separated numbers"),
        (["--length-bounds", "a,b"], "`--length-bounds` must be 2 comma-separated numbers"),
        (["--length-bounds", "3,1"], "`length_bounds` must be (min, max)"),
        (["--intervals", "1,2,3"], "`--intervals` must be MIN,MAX"),
        (["--workers", "0"], "`--workers >= 1` must hold"),
        (["--sim-time", "-1"], "`--sim-time > 0` must hold"),
        (["--short-time", "0.1"], "`short_time < sim_time` must hold"),
        (["--short-time", "nan"], "`--short-time` must be finite"),
        (["--short-margin", "-1"], "`short_margin >= 0` must hold"),
        (["--grace-period", "5"], "`--grace-period > --heartbeat-interval` must hold"),
        (["--heartbeat-interval", "0"], "`--heartbeat-interval >= 1` must hold"),
        (["--plant", "rk4"], "`--plant` is only for scenarios with a choice of plant"),
        (["--storage", "nosuchdb://x/y"], "'nosuchdb' (in 'nosuchdb://x/y') is not supported"),
    ],
)
def test_tune_bad_input_exits_2(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys, options: list, message: str
) -> None:
    monkeypatch.chdir(tmp_path)
    argv = ["tune", "--study", "bad", "--scenarios", "pendulum1", "--sim-time", "0.1", *options]
    code, out, err = run(capsys, *argv)
    assert code == 2 and out == ""
    assert err.startswith("error: ") and message in err and "Traceback" not in err
    assert list(tmp_path.iterdir()) == []  # no database was created


def test_worker_bad_input_exits_2(finished: dict, tmp_path: Path, capsys) -> None:
    code, _, err = run(capsys, "worker", "--study", "nope", "--storage", finished["url"])
    assert code == 2 and "No study named 'nope'" in err
    missing = f"sqlite:///{tmp_path / 'missing.db'}"
    code, _, err = run(capsys, "worker", "--study", "x", "--storage", missing)
    assert code == 2 and "No database file" in err and not (tmp_path / "missing.db").exists()
    code, _, err = run(capsys, "worker", "--study", "x")  # --storage is required
    assert code == 2


def test_help_has_examples(capsys) -> None:
    for command in ("tune", "worker"):
        code, out, _ = run(capsys, command, "--help")
        assert code == 0 and "examples:" in out and f"ocptune {command} --study" in out


def test_the_cli_study_gets_its_report(finished: dict, capsys) -> None:
    """End to end from the CLI: the study `tune` ran is analysed by `report`."""
    out_dir = finished["tmp"] / "report"
    code, out, err = run(
        capsys,
        "report",
        "--study",
        finished["name"],
        "--storage",
        finished["url"],
        "--out",
        str(out_dir),
        "--json",
    )
    assert code == 0, err
    summary = json.loads(out)
    assert summary["study"] == finished["name"]
    assert (out_dir / "summary.json").is_file()
    pngs = list(out_dir.glob("*.png"))
    assert pngs and all(p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" for p in pngs)


def test_a_pareto_trials_simulate_command_reproduces_its_closed_loop(
    finished: dict, capsys
) -> None:
    """The command pareto.csv gives for a Pareto trial runs the configuration the trial
    timed: its closed-loop cost Π (deterministic) is the one the trial stored, exactly."""
    out_dir = finished["tmp"] / "report-commands"
    code, _, err = run(
        capsys, "report", "--study", finished["name"], "--storage", finished["url"],
        "--out", str(out_dir), "--json",
    )  # fmt: skip
    assert code == 0, err
    with (out_dir / "pareto.csv").open() as fh:
        row = next(csv.DictReader(fh))
    study = optuna.load_study(study_name=finished["name"], storage=make_storage(finished["url"]))
    trial = study.trials[int(row["number"])]
    argv = shlex.split(row["simulate_pendulum1"])
    assert argv[:2] == ["ocptune", "simulate"] and "--sim-time" in argv  # the study's 0.1 s
    code, out, err = run(capsys, *argv[1:], "--json")
    assert code == 0, err
    ran = json.loads(out)
    stored = trial.user_attrs["pendulum1"]
    # bit for bit: the command carries the trial's very borders (rounded to 1 µs, Π moved
    # by 7 % once in CI)
    assert ran["closed_loop_cost"] == stored["closed_loop_cost"]
    assert ran["grid_borders"] == trial.user_attrs["borders"]


def test_trial_artifacts_are_npz_files_with_names_and_units(finished: dict) -> None:
    """What optuna-dashboard and the API offer for download: ``<stem>_<scenario>.npz``,
    the file ``ClosedLoopResult.save`` wrote, with the model's state and input names and
    units inside."""
    model = get_scenario("pendulum1").model
    study = optuna.load_study(study_name=finished["name"], storage=make_storage(finished["url"]))
    complete = [t for t in study.trials if t.state.name == "COMPLETE"]
    assert complete
    for t in complete:
        (artifact_id,) = t.user_attrs["artifacts"].values()
        meta = json.loads(t.system_attrs[f"artifacts:{artifact_id}"])
        assert meta["filename"] == f"trial{t.number}_pendulum1.npz"
        with np.load(finished["tmp"] / "art" / artifact_id) as data:
            assert list(data["state_names"]) == list(model.state_names)
            assert list(data["state_units"]) == list(model.state_units)
            assert list(data["input_names"]) == list(model.input_names)
            assert list(data["input_units"]) == list(model.input_units)
            assert data["run0_x"].shape[1] == len(model.state_names)


def test_every_command_opens_the_storage_of_ocptune_storage(
    finished: dict, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    """``$OCPTUNE_STORAGE`` is the default of ``--storage`` in report, validate, tune and
    worker, as in serve and dashboard (the containers pass the URL so, not in argv)."""
    monkeypatch.setenv("OCPTUNE_STORAGE", finished["url"])
    code, out, err = run(capsys, "worker", "--study", finished["name"], "--json")
    assert code == 0, err
    report = json.loads(out)
    assert (report["study"], report["done"], report["budget_met"]) == (finished["name"], 6, True)
    out_dir = finished["tmp"] / "report-env"
    code, out, err = run(
        capsys, "report", "--study", finished["name"], "--out", str(out_dir), "--json"
    )
    assert code == 0, err
    assert json.loads(out)["study"] == finished["name"]
    monkeypatch.delenv("OCPTUNE_STORAGE")
    code, _, err = run(capsys, "worker", "--study", finished["name"])
    assert code == 2 and "`--storage URL` is required (or set OCPTUNE_STORAGE)" in err
