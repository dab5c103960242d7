"""``ocptune simulate``, ``scenarios`` and ``plant export``, run in-process.

Closed loops are cut to a few tenths of a second (``--sim-time``) and the OOS ones use the
RK4 plant, so the module runs in well under a minute and needs no C compiler except for the
FMU export test.
"""

from __future__ import annotations

import contextlib
import io
import json
import math
import os
import re
import subprocess
import zipfile
from pathlib import Path

import numpy as np
import pytest

from ocptune.service.cli import _scenario_with_plant, main
from ocptune.sim.scenarios import SCENARIOS
from tests._procs import OCPTUNE

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
GUARANTEED = (
    "scenario",
    "method",
    "solver",
    "solve_time",
    "closed_loop_cost",
    "max_position_error_m",
    "fallbacks",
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
    # the pendulum scenarios take no plant option: their one plant is the model by RK4
    assert (report["plant"], report["plant_choices"]) == ("rk4", [])
    assert report["fallbacks"] == 0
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
        "solver choice",
        "NLP",
        "solve time",
        "real time",
        "iterations",
        "solves",
        "closed-loop cost Π",
        "max_position_error_m",
        "final_attitude_error_deg",
        "fov_violation_deg_max",
        "loop time",
    ):
        assert key in fields, key
    assert fields["plant"].startswith("rk4 = the prediction model")
    assert fields["solve time"].startswith("median ") and "first (cold)" in fields["solve time"]
    assert re.fullmatch(
        r"\d+ variables / \d+ constraints \(solver built in \d+ ms\)", fields["NLP"]
    )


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
        (
            ["--scenario", "pendulum1", "--plant", "rk4"],
            "`--plant` does not apply to scenario 'pendulum1': its only plant is rk4",
        ),
        (["--scenario", "pendulum1", "--sim-time", "-1"], "`--sim-time > 0` must hold"),
        (["--scenario", "pendulum1", "--sim-time", "nan"], "`--sim-time > 0` must hold"),
        (["--scenario", "pendulum1", "--method", "no_such"], "Unknown method 'no_such'"),
        (["--scenario", "pendulum1", "--solver", "snopt"], "Unknown solver 'snopt'"),
        (["--scenario", "pendulum1", "--borders", "0,0.1", "--horizon", "1"], "not both"),
        (["--scenario", "pendulum1", "--borders", "0;0.1"], "comma-separated numbers"),
        (["--scenario", "pendulum1", "--intervals", "0"], "`--intervals >= 1` must hold"),
        (["--scenario", "pendulum1", "--horizon", "-2"], "`--horizon > 0` must hold"),
        (["--scenario", "pendulum1", "--max-iter", "0"], "`--max-iter >= 1` must hold"),
        (
            ["--scenario", "pendulum1", "--nodes", "3"],
            "`--nodes` does not apply to method ms_euler: it has no collocation nodes",
        ),
        (
            ["--scenario", "pendulum1", "--method", "lgr_loc_star", "--nodes", "0"],
            "`--nodes >= 1` must hold for lgr_loc_star, but got --nodes 0",
        ),
        (
            ["--scenario", "pendulum1", "--method", "lgl", "--intervals", "3"],
            "`--intervals` does not apply to global method lgl",
        ),
        (["--scenario", "pendulum1", "--out", "x", "--tag", "a/b"], "`--tag` must be letters"),
        (["--scenario", "pendulum1", "--tag", "x"], "`--tag` names the output files"),
        (["--scenario", "pendulum1", "--out", "x", "--save", "y"], "not both"),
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
        "nodes-for-shooting",
        "nodes0",
        "intervals-for-global",
        "tag-with-slash",
        "tag-without-files",
        "out-and-save",
    ],
)
def test_bad_input_exits_2_with_message(capsys, args: list[str], expected: str) -> None:
    code, out, err = run(capsys, "simulate", *args)
    assert code == 2
    assert out == ""
    assert err.startswith("error: ") and expected in err
    assert "Traceback" not in err
    # in the words of the command line, not of Python
    for internal in ("self.", "disc.", "unexpected keyword", "n_nodes", "n_intervals="):
        assert internal not in err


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
        assert entry["baseline_horizon_s"] == pytest.approx(
            entry["baseline_intervals"] * entry["control_period_s"]
        )
    by_name = {e["name"]: e for e in entries}
    assert by_name["oos_tracking"]["signals"] == ["position_error_m", "attitude_error_deg"]
    assert (by_name["oos_hybrid"]["plant"], by_name["oos_hybrid"]["plant_choices"]) == (
        "fmu",
        ["fmu", "rk4"],
    )
    assert (by_name["pendulum3"]["plant"], by_name["pendulum3"]["plant_choices"]) == ("rk4", [])
    assert (
        by_name["pendulum3"]["control_period_s"],
        by_name["pendulum3"]["baseline_intervals"],
    ) == (
        0.011,
        9,
    )


def test_scenarios_table_shows_period_horizon_duration_and_plant(capsys) -> None:
    code, out, _ = run(capsys, "scenarios")
    assert code == 0
    table = out.split("\n\n")[0].splitlines()  # a note on the columns follows
    starts = [line.split()[0] for line in table if line and not line[0].isspace()]
    assert starts == ["SCENARIO", *SCENARIOS]
    assert table[0].split()[:6] == ["SCENARIO", "RUNS", "Δt", "HORIZON", "DURATION", "PLANT"]
    rows = {line.split()[0]: line for line in table[1:] if not line[0].isspace()}
    assert re.search(r"pendulum3\s+3\s+11 ms\s+0\.099 s \(9 Δt\)\s+2 s\s+rk4\s", rows["pendulum3"])
    assert re.search(r"100 ms\s+1 s \(10 Δt\)\s+120 s\s+fmu \(or rk4\)", rows["oos_tracking"])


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


# ---- the solver chosen per method -------------------------------------------------------


@pytest.mark.parametrize(
    ("method", "solver", "why"),
    [
        ("ms_euler", "fatrop", "which has FATROP's stage structure"),
        ("trapezoidal", "ipopt", "which has no stage structure: FATROP would solve it densely"),
    ],
    ids=["ms_euler", "trapezoidal"],
)
def test_without_solver_the_method_chooses_and_the_choice_is_said(
    capsys, method: str, solver: str, why: str
) -> None:
    argv = ["simulate", "--scenario", "pendulum1", "--method", method, "--sim-time", "0.022"]
    code, out, err = run(capsys, *argv)
    assert (code, err) == (0, "")
    fields = {k.strip(): v.strip() for k, v in (ln.split("  ", 1) for ln in out.splitlines())}
    assert fields["solver"].startswith(f"{solver} (")
    assert fields["solver choice"].startswith(f"the default for {method}, {why}")
    report = simulate_json(capsys, *argv[1:])
    assert report["solver"] == solver
    assert report["solver_choice"]["given"] is False and why in report["solver_choice"]["reason"]


def _subprocess(*argv: str) -> subprocess.CompletedProcess[str]:
    """``ocptune ARGV`` as a real process: Python's own warnings reach its stderr (pytest
    captures them only in its own process)."""
    return subprocess.run(
        [*OCPTUNE, *argv], capture_output=True, text=True, timeout=120, check=False
    )


def test_fatrop_given_for_a_method_without_stage_structure_warns() -> None:
    argv = ["--scenario", "pendulum1", "--sim-time", "0.022", "--solver", "fatrop", "--json"]
    done = _subprocess("simulate", *argv, "--method", "trapezoidal")
    assert done.returncode == 0, done.stderr
    assert json.loads(done.stdout)["solver"] == "fatrop"
    lines = done.stderr.splitlines()
    assert len(lines) == 1, done.stderr  # the CLI's line, no Python warning after it
    assert lines[0].startswith("warning: trapezoidal has no stage structure")
    assert "densely" in lines[0] and "IPOPT is usually faster" in lines[0]
    done = _subprocess("simulate", *argv, "--method", "ms_euler")
    assert (done.returncode, done.stderr) == (0, "")


# ---- predictions, file names --------------------------------------------------------------


def test_predictions_outside_the_run_name_the_range(capsys, tmp_path: Path) -> None:
    # 1 s of pendulum3: 91 steps of 11 ms, t = 0 ... 0.99 s
    base = ["simulate", "--scenario", "pendulum3", "--sim-time", "1", "--out", str(tmp_path)]
    for bad, shown in (("0,91", "91 (t = 1.001 s)"), ("-1", "-1 (t = -0.011 s)")):
        code, out, err = run(capsys, *base, "--predictions", bad)
        assert code == 2 and out == ""
        assert err.startswith("error: `--predictions` must be control steps in 0..90, i.e. ")
        assert "t = 0 to 0.99 s at Δt = 0.011 s" in err and shown in err
    code, _, err = run(capsys, *base, "--predictions", "0.5")
    assert code == 2 and "comma-separated control steps in 0..90" in err
    code, _, err = run(capsys, *base[:-2], "--predictions", "3")  # no figure to draw them on
    assert code == 2 and "give `--out DIR` or `--plot DIR`" in err
    assert list(tmp_path.iterdir()) == []  # refused before anything ran or was written


def test_predictions_reach_the_run(capsys, monkeypatch, tmp_path: Path) -> None:
    from ocptune.service.cli import sim_commands

    results = []

    def spy(*args, **kwargs):
        results.append(real(*args, **kwargs))
        return results[-1]

    real = sim_commands.simulate
    monkeypatch.setattr(sim_commands, "simulate", spy)
    monkeypatch.setattr("ocptune.sim.plots.write_plots", lambda *args, **kwargs: [])
    report = simulate_json(
        capsys,
        *("--scenario", "pendulum1", "--sim-time", "0.1", "--out", str(tmp_path)),
        *("--predictions", "5,2,5"),
    )
    assert report["predictions"] == [{"step": 2, "t_s": 0.022}, {"step": 5, "t_s": 0.055}]
    for run_ in results[0].runs:
        assert sorted(run_.predictions) == [2, 5]
        assert run_.predictions[5]["t"][0] == pytest.approx(0.055)


@pytest.fixture(scope="module")
def two_grids(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, list[dict]]:
    """Two runs of pendulum1 on two grids into one ``--out`` directory: their reports."""
    out_dir = tmp_path_factory.mktemp("out")
    reports = []
    for borders in ("0,0.033,0.099", "0,0.011,0.099"):
        argv = ["simulate", "--scenario", "pendulum1", "--sim-time", "0.05", "--json"]
        with contextlib.redirect_stdout(io.StringIO()) as out:
            assert main([*argv, "--out", str(out_dir), "--borders", borders]) == 0
        reports.append(json.loads(out.getvalue()))
    return out_dir, reports


def test_two_grids_into_one_out_keep_both_sets_of_files(two_grids) -> None:
    out_dir, reports = two_grids
    assert reports[0]["stem"] != reports[1]["stem"]
    for report in reports:
        npz, meta = map(Path, report["saved"])
        assert (npz.parent, npz.name) == (out_dir, report["stem"] + ".npz")
        assert meta == npz.with_suffix(".json")
        assert npz.is_file() and meta.is_file()  # the second run left the first's files
        assert json.loads(meta.read_text())["borders"] == report["borders"]
        for path in report["plots"]:
            assert Path(path).parent == out_dir and Path(path).is_file()


def test_a_tag_names_the_files(capsys, tmp_path: Path) -> None:
    report = simulate_json(
        capsys,
        *("--scenario", "pendulum1", "--sim-time", "0.05", "--save", str(tmp_path)),
        *("--tag", "coarse"),
    )
    assert report["stem"] == "pendulum1_ms_euler_coarse"
    assert report["saved"] == [
        str(tmp_path / f"pendulum1_ms_euler_coarse{s}") for s in (".npz", ".json")
    ]
    assert all(Path(p).is_file() for p in report["saved"])


def test_two_grids_into_one_out_keep_both_sets_of_figures(two_grids) -> None:
    _, reports = two_grids
    first, second = (set(r["plots"]) for r in reports)
    assert first and second and not first & second
    assert all(Path(p).is_file() for p in first | second)


# ---- why the NLP ran uncompiled ---------------------------------------------------------


def _solver_row(stdout: str) -> str:
    (row,) = [line for line in stdout.splitlines() if re.match(r"solver {2,}\S", line)]
    return row


@pytest.mark.parametrize(
    ("env", "flags", "said"),
    [
        ({"OCPTUNE_JIT": "off"}, (), "(OCPTUNE_JIT=off in the environment turns --jit auto off)"),
        ({}, ("--jit", "off"), "(--jit off)"),
        ({"CC": "nowhere-cc"}, (), "(no C compiler: CC='nowhere-cc' is not an executable"),
    ],
    ids=["env_off", "jit_off", "no_compiler"],
)
def test_the_table_says_why_the_nlp_ran_uncompiled(env, flags, said) -> None:
    """Each reason made for real: the environment of a real `ocptune simulate` process."""
    environ = {k: v for k, v in os.environ.items() if k not in ("OCPTUNE_JIT", "CC")}
    done = subprocess.run(
        [*OCPTUNE, "simulate", "--scenario", "pendulum1", "--sim-time", "0.022", *flags],
        capture_output=True, text=True, timeout=120, check=False, env={**environ, **env},
    )  # fmt: skip
    assert done.returncode == 0, done.stderr
    row = _solver_row(done.stdout)
    assert f"uncompiled NLP functions {said}" in row, row
    if "CC" not in env:
        assert "no C compiler" not in row


def test_the_table_says_the_code_was_too_large_to_compile(capsys, monkeypatch) -> None:
    from ocptune.mpc import find_compiler

    if find_compiler()[0] is None:
        pytest.skip("no C compiler here: the size limit is checked on generated code only")
    monkeypatch.delenv("OCPTUNE_JIT", raising=False)
    monkeypatch.setattr("ocptune.mpc.solvers.AUTO_MAX_CODE_BYTES", 1000)  # pendulum1: ~100 kB
    code, out, err = run(capsys, "simulate", "--scenario", "pendulum1", "--sim-time", "0.022")
    assert code == 0, err
    row = _solver_row(out)
    assert "uncompiled NLP functions (its generated C code is over what --jit auto" in row, row
    assert "no C compiler" not in row


# ---- output names: the scenario's options are part of them --------------------------------


def test_runs_with_different_plants_into_one_directory_keep_both(capsys, tmp_path: Path) -> None:
    base = ["simulate", "--scenario", "oos_tracking", "--sim-time", "0.3", "--json"]
    stems = {}
    for plant in ("rk4", "fmu", None):
        flags = [] if plant is None else ["--plant", plant]
        code, out, err = run(capsys, *base, *flags, "--out", str(tmp_path))
        assert code == 0, err
        report = json.loads(out)
        assert report["plant"] == (plant or "fmu")
        stems[plant] = report["stem"]
    assert stems["rk4"] != stems["fmu"]
    assert stems[None] == stems["fmu"]  # the default plant named or not: one run, one name
    written = sorted(p.name for p in tmp_path.iterdir() if p.suffix == ".json")
    assert written == sorted({f"{stems['rk4']}.json", f"{stems['fmu']}.json"})
    for plant in ("rk4", "fmu"):
        saved = json.loads((tmp_path / f"{stems[plant]}.json").read_text())
        assert saved["scenario_options"] == ({"plant": "rk4"} if plant == "rk4" else {})
