"""The ``ocptune`` command line, run in-process (plus one ``python -m service`` round trip)."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from ocptune.mpc import TRANSCRIPTIONS
from ocptune.mpc.models.registry import get_model
from ocptune.service.cli import main


def run(capsys: pytest.CaptureFixture[str], *argv: str) -> tuple[int, str, str]:
    code = main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


def test_methods_json_lists_the_registry(capsys) -> None:
    code, out, err = run(capsys, "methods", "--json")
    assert (code, err) == (0, "")
    entries = {e["name"]: e for e in json.loads(out)}
    assert list(entries) == list(TRANSCRIPTIONS)
    for name, info in TRANSCRIPTIONS.items():
        assert entries[name]["parameters"] == list(info.parameters)
        assert entries[name]["description"] == info.description


def test_methods_table_has_one_line_per_method(capsys) -> None:
    code, out, _ = run(capsys, "methods")
    assert code == 0
    starts = [line.split()[0] for line in out.splitlines() if line and not line[0].isspace()]
    assert starts == ["METHOD", *TRANSCRIPTIONS]


def test_solve_json_ms_euler_fatrop(capsys) -> None:
    code, out, err = run(capsys, "solve", "--model", "pendulum1", "--method", "ms_euler", "--json")
    assert (code, err) == (0, "")
    report = json.loads(out)
    for key in (
        "success",
        "status",
        "objective",
        "iterations",
        "solve_time_s",
        "u0",
        "structure",
        "model",
        "method",
        "solver",
        "n_x",
        "n_g",
    ):
        assert key in report
    assert report["success"] is True
    assert (report["model"], report["method"], report["solver"]) == (
        "pendulum1",
        "ms_euler",
        "fatrop",
    )
    n_intervals = get_model("pendulum1").n_intervals
    assert report["structure"]["N"] == n_intervals == 9
    assert report["structure"]["nx"] == [2] * (n_intervals + 1)
    assert len(report["u0"]) == 1 and abs(report["u0"][0]) <= 1.0
    assert report["iterations"] > 0 and report["solve_time_s"] > 0


def test_solve_lgr_loc_star_reports_intervals_as_stages(capsys, tmp_path) -> None:
    png = tmp_path / "jac.png"
    code, out, _ = run(
        capsys,
        "solve",
        "--model",
        "pendulum1",
        "--method",
        "lgr_loc_star",
        "--nodes",
        "2",
        "--intervals",
        "3",
        "--json",
        "--sparsity",
        str(png),
    )
    assert code == 0
    report = json.loads(out)
    assert report["structure"]["N"] == 3
    assert report["structure"] == report["declared_structure"]
    assert png.read_bytes().startswith(b"\x89PNG")


def test_solve_plain_report(capsys) -> None:
    code, out, _ = run(capsys, "solve", "--model", "pendulum1", "--method", "ms_rk4")
    assert code == 0
    fields = dict(line.split(None, 1) for line in out.splitlines())
    assert fields["success"] == "yes"
    assert fields["structure"].startswith("N = 9, nx = [2, 2,")
    assert fields["structure"].endswith("exploited")


def test_not_converged_exits_1(capsys) -> None:
    code, out, _ = run(
        capsys,
        "solve",
        "--model",
        "pendulum1",
        "--method",
        "ms_euler",
        "--solver",
        "ipopt",
        "--max-iter",
        "1",
        "--json",
    )
    assert code == 1
    report = json.loads(out)
    assert report["success"] is False and report["structure"] is None


@pytest.mark.parametrize(
    ("args", "expected"),
    [
        (["--method", "lgr_loc_star", "--nodes", "0"], "at least 1 collocation node"),
        (["--method", "ms_euler", "--borders", "0,0.05,0.04"], "strictly increasing"),
        (["--method", "ms_euler", "--borders", "0;0.05"], "comma-separated numbers"),
        (["--method", "no_such_method"], "Unknown method 'no_such_method'"),
        (["--method", "ms_euler", "--solver", "snopt"], "Unknown solver 'snopt'"),
        (
            ["--method", "lgr_loc_star", "--borders", "0,0.005,0.099"],
            "shorter than the control period (0.011 s)",
        ),
        (["--method", "ms_euler", "--max-iter", "0"], "`--max-iter >= 1` must hold"),
    ],
    ids=[
        "nodes0",
        "borders-decreasing",
        "borders-syntax",
        "method",
        "solver",
        "first-interval",
        "max-iter",
    ],
)
def test_bad_input_exits_2_with_message(capsys, args: list[str], expected: str) -> None:
    code, out, err = run(capsys, "solve", "--model", "pendulum1", *args)
    assert code == 2
    assert out == ""
    assert err.startswith("error: ") and expected in err
    assert "Traceback" not in err


def test_unknown_model_exits_2(capsys) -> None:
    code, _, err = run(capsys, "solve", "--model", "rocket", "--method", "ms_euler")
    assert code == 2 and err.startswith("error: Unknown model 'rocket'")


@pytest.mark.parametrize(
    "argv",
    [
        [],
        ["solve", "--model", "pendulum1"],
        [
            "solve",
            "--model",
            "pendulum1",
            "--method",
            "ms_euler",
            "--intervals",
            "3",
            "--borders",
            "0,1",
        ],
        ["frobnicate"],
    ],
    ids=["no-command", "missing-method", "intervals-and-borders", "unknown-command"],
)
def test_argparse_errors_exit_2(capsys, argv: list[str]) -> None:
    code, _, err = run(capsys, *argv)
    assert code == 2 and "usage: ocptune" in err


@pytest.mark.parametrize("command", [[], ["methods"], ["solve"]])
def test_every_help_has_an_example(capsys, command: list[str]) -> None:
    code, out, _ = run(capsys, *command, "--help")
    assert code == 0
    assert "example" in out and "ocptune " in out.split("example", 1)[1]


def test_python_m_service() -> None:
    proc = subprocess.run(
        [sys.executable, "-m", "ocptune.service", "methods", "--json"],
        capture_output=True,
        text=True,
        check=False,
        timeout=60,
    )
    assert proc.returncode == 0, proc.stderr
    assert [e["name"] for e in json.loads(proc.stdout)] == list(TRANSCRIPTIONS)
