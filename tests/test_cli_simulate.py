"""``ocptune simulate``, ``scenarios`` and ``plant export``, run in-process.

Closed loops are cut to a few tenths of a second (``--sim-time``) and the OOS ones use the
RK4 plant, so the module runs in well under a minute and needs no C compiler except for the
FMU export test.
"""

from __future__ import annotations

import json
import math
import re
import zipfile
from pathlib import Path

import numpy as np
import pytest

from ocptune.service.cli import _scenario_with_plant, main
from ocptune.sim.scenarios import SCENARIOS

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
GUARANTEED = (
    "scenario",
    "method",
    "solver",
    "solve_time",
    "closed_loop_cost",
    "max_position_error_m",
    "failures",
    "fov_violation_max",
)


def run(capsys: pytest.CaptureFixture[str], *argv: str) -> tuple[int, str, str]:
    code = main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


def simulate_json(capsys: pytest.CaptureFixture[str], *argv: str) -> dict:
    code, out, err = run(capsys, "simulate", *argv, "--json")
    assert code == 0, err
    assert "error" not in err
    return json.loads(out)  # one object and nothing else on stdout


def test_pendulum_json_has_the_guaranteed_keys(capsys) -> None:
    report = simulate_json(capsys, "--scenario", "pendulum1", "--sim-time", "0.2")
    for key in GUARANTEED:
        assert key in report
    assert (report["scenario"], report["method"], report["solver"]) == (
        "pendulum1",
        "ms_euler",
        "fatrop",
    )
    st = report["solve_time"]
    assert st["median_s"] > 0 and st["first_s"] > 0
    assert report["max_position_error_m"] is None  # the pendulum has no position signal
    assert report["fov_violation_max"] is None
    assert report["plant"] is None  # the pendulum scenarios take no plant option
    assert report["failures"] == 0
    assert report["closed_loop_cost"] > 0
    # the whole summary is there too: 3 runs of 0.2 s / 0.011 s = 18 steps each
    assert report["n_runs"] == 3 and report["n_steps"] == 3 * 18
    assert math.isfinite(report["max_angle_error_rad"])


def test_oos_tracking_json_reports_position_error_and_fov(capsys, tmp_path: Path) -> None:
    report = simulate_json(
        capsys,
        *("--scenario", "oos_tracking", "--plant", "rk4", "--sim-time", "2"),
        *("--save", str(tmp_path / "run")),
    )
    assert report["plant"] == "rk4"
    assert report["n_steps"] == 20
    assert math.isfinite(report["fov_violation_max"])
    assert report["fov_violation_max"] == report["fov_violation_deg_max"]
    # the position error at each step, from the saved measured states and references
    with np.load(tmp_path / "run.npz") as arrays:
        x, ref = arrays["run0_x"][:-1], arrays["run0_reference"][:-1]
    error = np.linalg.norm(x[:, 0:3] - ref[:, 0:3], axis=1)
    assert error[0] < 1e-9  # the run starts at the tracking pose
    assert report["max_position_error_m"] == pytest.approx(error.max(), rel=1e-12)
    assert report["final_position_error_m"] == pytest.approx(error[-1], rel=1e-12)
    assert error.max() > error[-1]  # the two differ on this run: a mix-up would show


def test_controller_options_reach_the_controller(capsys) -> None:
    report = simulate_json(
        capsys,
        "--scenario",
        "pendulum1",
        "--sim-time",
        "0.05",
        "--method",
        "lgr_loc_star",
        "--nodes",
        "2",
        "--intervals",
        "3",
        "--horizon",
        "0.099",
        "--max-iter",
        "7",
    )
    assert (report["method"], report["n_nodes"], report["n_intervals"]) == ("lgr_loc_star", 2, 3)
    assert report["max_iter"] == 7
    assert report["grid_borders"] == pytest.approx([0, 0.033, 0.066, 0.099])


def test_plain_table_lists_the_metrics(capsys) -> None:
    code, out, err = run(
        capsys, "simulate", "--scenario", "oos_hybrid", "--plant", "rk4", "--sim-time", "0.5"
    )
    assert code == 0, err
    fields = dict(line.split("  ", 1) for line in out.splitlines())
    fields = {k.strip(): v.strip() for k, v in fields.items()}
    for key in (
        "scenario",
        "method",
        "solver",
        "solve time",
        "closed-loop cost Π",
        "failures",
        "max_position_error_m",
        "final_attitude_error_deg",
        "fov_violation_deg_max",
        "loop time",
    ):
        assert key in fields, key
    assert fields["plant"] == "rk4"
    assert fields["solve time"].startswith("median ") and "first (cold)" in fields["solve time"]


def test_plot_writes_png_files(capsys, tmp_path: Path) -> None:
    out_dir = tmp_path / "plots" / "new"  # created by the command
    report = simulate_json(
        capsys, "--scenario", "pendulum1", "--sim-time", "0.1", "--plot", str(out_dir)
    )
    names = sorted(Path(p).name for p in report["plots"])
    # named by the configuration (a short hash of it); three runs: run 0 in the main
    # closed-loop file, runs 1 and 2 in their own
    stem = re.match(r"pendulum1_ms_euler_[0-9a-f]{8}", names[0])
    assert stem is not None
    assert names == [
        f"{stem.group()}_closed_loop.png",
        f"{stem.group()}_closed_loop_run1.png",
        f"{stem.group()}_closed_loop_run2.png",
        f"{stem.group()}_solve_times.png",
    ]
    for path in map(Path, report["plots"]):
        assert path.parent == out_dir
        data = path.read_bytes()
        assert data.startswith(PNG_MAGIC) and len(data) > 10_000


def test_save_writes_trajectories_and_metrics(capsys, tmp_path: Path) -> None:
    target = tmp_path / "runs" / "tracking"
    report = simulate_json(
        capsys,
        "--scenario",
        "oos_tracking",
        "--plant",
        "rk4",
        "--sim-time",
        "0.3",
        "--save",
        str(target),
    )
    npz, meta = (Path(p) for p in report["saved"])
    assert (npz, meta) == (target.with_suffix(".npz"), target.with_suffix(".json"))
    with np.load(npz) as arrays:
        assert arrays["run0_t"].shape == (3,)
        assert arrays["run0_x"].shape == (4, 13)
        assert arrays["run0_u"].shape == (3, 6)
    saved = json.loads(meta.read_text())
    assert saved["closed_loop_cost"] == pytest.approx(report["closed_loop_cost"])


@pytest.mark.parametrize(
    ("args", "expected"),
    [
        (["--scenario", "nope"], "Unknown scenario 'nope'"),
        (["--scenario", "pendulum1", "--plant", "rk4"], "`--plant` is only for scenarios"),
        (["--scenario", "pendulum1", "--sim-time", "-1"], "`--sim-time > 0` must hold"),
        (["--scenario", "pendulum1", "--sim-time", "nan"], "`--sim-time > 0` must hold"),
        (["--scenario", "pendulum1", "--method", "no_such"], "Unknown method 'no_such'"),
        (["--scenario", "pendulum1", "--solver", "snopt"], "Unknown solver 'snopt'"),
        (["--scenario", "pendulum1", "--borders", "0,0.1", "--horizon", "1"], "not both"),
        (["--scenario", "pendulum1", "--borders", "0;0.1"], "comma-separated numbers"),
        (["--scenario", "pendulum1", "--intervals", "0"], "n_intervals >= 1"),
        (["--scenario", "pendulum1", "--horizon", "-2"], "horizon > 0"),
        (["--scenario", "pendulum1", "--max-iter", "0"], "max_iter >= 1"),
    ],
    ids=[
        "unknown-scenario",
        "plant-for-pendulum",
        "negative-sim-time",
        "nan-sim-time",
        "method",
        "solver",
        "borders-and-horizon",
        "borders-syntax",
        "intervals0",
        "negative-horizon",
        "max-iter0",
    ],
)
def test_bad_input_exits_2_with_message(capsys, args: list[str], expected: str) -> None:
    code, out, err = run(capsys, "simulate", *args)
    assert code == 2
    assert out == ""
    assert err.startswith("error: ") and expected in err
    assert "Traceback" not in err


def test_borders_with_intervals_is_a_usage_error(capsys) -> None:
    argv = ["--scenario", "pendulum1", "--borders", "0,0.1", "--intervals", "3"]
    code, out, err = run(capsys, "simulate", *argv)
    assert code == 2 and out == ""
    assert "usage: ocptune simulate" in err
    assert "--intervals: not allowed with argument --borders" in err


def test_unwritable_plot_dir_fails_before_the_run(capsys, tmp_path: Path) -> None:
    blocker = tmp_path / "file"
    blocker.write_text("not a directory")
    code, out, err = run(
        capsys, "simulate", "--scenario", "pendulum1", "--plot", str(blocker / "plots")
    )
    assert code == 2 and out == ""
    assert err.startswith("error: cannot write into the `--plot` directory")


def test_plant_option_is_found_by_asking_the_scenario() -> None:
    # building a scenario does not start its plant, so this needs no FMU
    assert _scenario_with_plant("oos_tracking", None)[1] == "fmu"
    assert _scenario_with_plant("oos_hybrid", "rk4")[1] == "rk4"
    assert _scenario_with_plant("pendulum3", None)[1] is None


def test_scenarios_json_lists_the_registry(capsys) -> None:
    code, out, err = run(capsys, "scenarios", "--json")
    assert (code, err) == (0, "")
    entries = json.loads(out)
    assert [e["name"] for e in entries] == list(SCENARIOS)
    for entry in entries:
        assert entry["description"] and entry["n_runs"] >= 1 and entry["duration_s"] > 0
    by_name = {e["name"]: e for e in entries}
    assert by_name["oos_tracking"]["signals"] == ["position_error_m", "attitude_error_deg"]


def test_scenarios_table_has_one_line_per_scenario(capsys) -> None:
    code, out, _ = run(capsys, "scenarios")
    assert code == 0
    starts = [line.split()[0] for line in out.splitlines() if line and not line[0].isspace()]
    assert starts == ["SCENARIO", *SCENARIOS]


def test_plant_export_writes_the_fmu(capsys, tmp_path: Path) -> None:
    target = tmp_path / "out" / "servicer.fmu"
    code, out, err = run(capsys, "plant", "export", str(target))
    assert code == 0, err
    assert out.startswith(f"wrote {target}")
    assert zipfile.is_zipfile(target)
    with zipfile.ZipFile(target) as zf:
        assert zf.testzip() is None
        assert "modelDescription.xml" in zf.namelist()


@pytest.mark.parametrize(
    "command",
    [["simulate"], ["scenarios"], ["plant"], ["plant", "export"]],
    ids=lambda c: "-".join(c),
)
def test_every_new_help_has_an_example(capsys, command: list[str]) -> None:
    code, out, _ = run(capsys, *command, "--help")
    assert code == 0
    assert "example" in out and "ocptune " in out.split("example", 1)[1]


def test_a_plant_that_cannot_start_is_an_error_not_a_traceback(capsys, monkeypatch) -> None:
    import dataclasses

    from ocptune.sim.errors import FmuBuildError
    from ocptune.sim.scenarios import get_scenario

    def no_compiler():
        raise FmuBuildError("no C compiler found")

    def factory(**options):
        sc = get_scenario("oos_tracking", **options)
        return dataclasses.replace(sc, name="broken_plant", plant_factory=no_compiler)

    monkeypatch.setitem(SCENARIOS, "broken_plant", factory)
    code, out, err = run(capsys, "simulate", "--scenario", "broken_plant", "--sim-time", "0.1")
    assert code == 1 and out == ""  # an error of the environment, not bad input
    assert err.startswith("error: the plant of scenario 'broken_plant' cannot be started")
    assert "no C compiler found" in err and "--plant rk4" in err
