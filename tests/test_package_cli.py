"""Problem packages on the command line: the study spec's names, ``scenario check``'s
findings, ``scenarios`` with a broken entry point, ``tune`` resuming by checksum, and
``validate``/``report`` on a machine that has only the storage.

``scenario check``'s numbers are checked against other routes to the same truth: the failed
solves against ``ocptune simulate`` of the same package, the plant/model difference against
the tests' own SciPy integration of the cart-pole (tests/_cartpole.py, written apart from
the FMU's slave class and the package's CasADi model).
"""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import textwrap
from pathlib import Path
from typing import Any

import numpy as np
import optuna
import pytest
from scipy.integrate import solve_ivp

from ocptune.sim.problems import checksum
from ocptune.tuner import StudySpec
from ocptune.tuner.errors import InvalidStudySpecError
from ocptune.tuner.space import derive_space
from tests._cartpole import cartpole_package, cartpole_rhs
from tests._procs import OCPTUNE

pytestmark = pytest.mark.filterwarnings("ignore::optuna.exceptions.ExperimentalWarning")

TIMEOUT_S = 180


def run(args: list[str], *, cwd: Path, env: dict[str, str] | None = None) -> Any:
    return subprocess.run(
        [*OCPTUNE, *args],
        cwd=cwd,
        env={**os.environ, **(env or {})},
        capture_output=True,
        text=True,
        timeout=TIMEOUT_S,
    )


@pytest.fixture
def pkg(tmp_path: Path, cartpole_fmus: dict[str, Path]) -> Path:
    return cartpole_package(tmp_path / "cartpole", cartpole_fmus["2.0"])


def edit(pkg: Path, old: str, new: str) -> None:
    toml = pkg / "ocptune.toml"
    text = toml.read_text()
    assert old in text, old
    toml.write_text(text.replace(old, new))


# ---- the study spec ----------------------------------------------------------------------


def test_a_spec_names_a_package_by_checksum_never_by_path(pkg: Path) -> None:
    with pytest.raises(InvalidStudySpecError, match="publish the package") as err:
        StudySpec(scenarios=(str(pkg),))
    assert "ocptune tune --scenarios PATH" in str(err.value)
    for bad in ("package:1234", "package:" + "G" * 64):
        with pytest.raises(InvalidStudySpecError, match="64 lower-case hex digits"):
            StudySpec(scenarios=(bad,))
    # a package this process has never seen: the spec is whole (a worker loads it before
    # fetching the package); options any package takes pass, others are refused by name
    name = "package:" + "0" * 64
    spec = StudySpec(scenarios=(name,), scenario_options={name: {"plant": "rk4"}})
    assert spec.options_of == {name: {"plant": "rk4"}}
    with pytest.raises(InvalidStudySpecError, match=r"no option 'mass'.*duration, plant"):
        StudySpec(scenarios=(name,), scenario_options={name: {"mass": 1.0}})
    with pytest.raises(InvalidStudySpecError, match="option `plant` must be one of"):
        StudySpec(scenarios=(name,), scenario_options={name: {"plant": "simulink"}})


def test_a_cached_model_plant_package_takes_no_plant_option(
    pkg: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from ocptune.sim.problems import archive, install_archive

    monkeypatch.setenv("OCPTUNE_CACHE", str(tmp_path / "cache"))
    text = (pkg / "ocptune.toml").read_text()
    start, end = text.index("[plant]"), text.index("[scenario]")
    (pkg / "ocptune.toml").write_text(text[:start] + '[plant]\nkind = "model"\n\n' + text[end:])
    name = install_archive(archive(pkg))
    StudySpec(scenarios=(name,), scenario_options={name: {"duration": 1.0}})
    with pytest.raises(InvalidStudySpecError, match=r"no option 'plant'; its options: duration"):
        StudySpec(scenarios=(name,), scenario_options={name: {"plant": "rk4"}})


def test_the_search_space_comes_from_the_package(pkg: Path) -> None:
    space = derive_space([str(pkg)])  # its [search] table
    assert (space.length_bounds, space.horizon_bounds) == ((0.05, 1.0), (0.25, 3.0))
    text = (pkg / "ocptune.toml").read_text()
    (pkg / "ocptune.toml").write_text(text[: text.index("[search]")])
    space = derive_space([str(pkg)])  # Δt = 0.05 s, T_b = 10 Δt: Δt..5 T_b, T_b/2..8 T_b
    assert (space.length_bounds, space.horizon_bounds) == ((0.05, 2.5), (0.25, 4.0))


# ---- scenarios, simulate ------------------------------------------------------------------


def test_scenarios_lists_a_broken_entry_point_and_all_the_others(tmp_path: Path) -> None:
    site = tmp_path / "site"
    (site / "ep_good").mkdir(parents=True)
    (site / "ep_good" / "__init__.py").write_text(
        textwrap.dedent(
            """
            from ocptune.sim.scenarios import get_scenario

            def cart(*, duration: float = 1.0):
                return get_scenario("pendulum1", duration=duration, n_runs=1)
            """
        )
    )
    dist = site / "ep_good-0.1.dist-info"
    dist.mkdir()
    (dist / "METADATA").write_text("Metadata-Version: 2.1\nName: ep-good\nVersion: 0.1\n")
    (dist / "entry_points.txt").write_text(
        "[ocptune.scenarios]\nep_broken = ep_missing:nothing\nep_cart = ep_good:cart\n"
    )
    env = {"PYTHONPATH": os.pathsep.join([str(site), os.environ.get("PYTHONPATH", "")])}
    proc = run(["scenarios"], cwd=tmp_path, env=env)
    assert proc.returncode == 0, proc.stderr
    rows = {line.split()[0]: line for line in proc.stdout.splitlines() if line.strip()}
    assert {"oos_tracking", "pendulum1", "pendulum3", "ep_cart", "ep_broken"} <= set(rows)
    assert "BROKEN" not in rows["ep_cart"] and "11 ms" in rows["ep_cart"]  # pendulum1's Δt
    words = " ".join(proc.stdout.split())  # the description column wraps
    assert (
        "ep_broken - - - - - BROKEN: the ocptune.scenarios entry point 'ep_broken' = "
        "'ep_missing:nothing' of the installed package ep-good 0.1 failed to load"
    ) in words, proc.stdout
    assert proc.stdout.count("BROKEN") == 1
    listed = json.loads(run(["scenarios", "--json"], cwd=tmp_path, env=env).stdout)
    by_name = {e["name"]: e for e in listed}
    assert "ep_missing" in by_name["ep_broken"]["broken"] and by_name["ep_cart"]["n_runs"] == 1


def test_simulate_takes_a_package_path_and_names_its_fmu(pkg: Path) -> None:
    proc = run(["simulate", "--scenario", "cartpole/", "--sim-time", "0.2", "--json"],
               cwd=pkg.parent)  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    out = json.loads(proc.stdout)
    assert (out["plant"], out["plant_choices"]) == ("fmu", ["fmu", "rk4"])
    assert out["plant_words"]["fmu"] == "the package's FMU cartpole.fmu (FMI 2.0 Co-Simulation)"
    assert out["n_steps"] == 8  # 0.2 s of Δt = 0.05 s × 2 runs


# ---- scenario check ----------------------------------------------------------------------


def test_check_says_the_baseline_fails_and_exits_1(pkg: Path) -> None:
    """Bounds too tight to reach the (hard) terminal region within the horizon."""
    edit(pkg, "u_min = [-20.0]", "u_min = [-2.0]")
    edit(pkg, "u_max = [20.0]", "u_max = [2.0]")
    edit(pkg, "terminal_penalty = 1e3", "")
    proc = run(["scenario", "check", "cartpole", "--sim-time", "1"], cwd=pkg.parent)
    assert proc.returncode == 1, proc.stdout + proc.stderr
    sim = run(["simulate", "--scenario", "cartpole", "--sim-time", "1", "--json"], cwd=pkg.parent)
    failed = json.loads(sim.stdout)["fallbacks"]
    assert failed > 1
    share = round(100 * failed / 40)
    text = " ".join(proc.stdout.split())
    assert (
        f"fix: the baseline fails {share} % of its solves ({failed} fallbacks of 40: previous "
        "plan + failed; a study allows 1): loosen the input bounds ([ocp] u_min, u_max) or "
        "lengthen the horizon"
    ) in text, proc.stdout
    assert "outside the terminal region" in text and "[ocp] terminal_penalty" in text
    assert "unusable:" in text and "Traceback" not in proc.stderr


def test_check_finds_a_plant_that_differs_from_its_model(pkg: Path, tmp_path: Path) -> None:
    """The FMU's pole three times the model's mass: after one control period from the first
    initial state, plant and model differ as two SciPy integrations of the cart-pole say."""
    edit(pkg, "parameters = {m_pole = 0.1}", "parameters = {m_pole = 0.3}")
    proc = run(["scenario", "check", "cartpole", "--sim-time", "0.5", "--json", "--out",
                str(tmp_path / "out")], cwd=pkg.parent)  # fmt: skip
    assert proc.returncode == 0, proc.stderr  # usable: a plant may differ on purpose
    report = json.loads(proc.stdout)
    worst = report["plant_vs_model"]["worst"]
    assert not report["plant_vs_model"]["agree"]
    x0 = {"initial state 0": [0.3, 0.2, 0.0, 0.0], "initial state 1": [-0.2, -0.15, 0.0, 0.0]}
    start = np.array(x0[worst["start"]])

    def one_step(m_pole: float) -> np.ndarray:
        sol = solve_ivp(lambda t, x: cartpole_rhs(x, 0.0, m_pole), (0, 0.05), start,
                        rtol=1e-11, atol=1e-12)  # fmt: skip
        return sol.y[:, -1]

    i = ["x", "theta", "v", "omega"].index(worst["state"])
    assert worst["plant"] == pytest.approx(one_step(0.3)[i], abs=1e-8)
    assert worst["model"] == pytest.approx(one_step(0.1)[i], abs=1e-8)
    (note,) = [f for f in report["findings"] if f["topic"] == "plant_model"]
    assert note["level"] == "note" and f"in {worst['state']} after one step" in note["message"]
    assert "check the [plant] inputs/outputs mapping and the units" in note["message"]
    written = {Path(p).name for p in report["files"]}
    assert "cartpole_ms_euler_baseline_closed_loop.png" in written
    assert "cartpole_ms_euler_baseline_solve_times.png" in written
    for p in report["files"]:
        assert Path(p).is_file()


# ---- tune, validate, report --------------------------------------------------------------


def test_a_package_study_resumes_by_checksum_and_is_validated_elsewhere(
    pkg: Path, tmp_path: Path
) -> None:
    db = tmp_path / "studies.db"
    url = f"sqlite:///{db}"
    shared = tmp_path / "shared"
    tune = ["tune", "--study", "cp", "--storage", url, "--scenarios", "cartpole/", "--trials",
            "3", "--sim-time", "0.3", "--artifacts", str(shared), "--json"]  # fmt: skip
    env = {"OCPTUNE_CACHE": str(tmp_path / "cache-a")}
    first = run(tune, cwd=pkg.parent, env=env)
    assert first.returncode == 0, first.stderr
    assert json.loads(first.stdout)["created"]
    name = f"package:{checksum(pkg)}"
    assert json.loads(first.stdout)["scenarios"] == [name]
    again = run(tune, cwd=pkg.parent, env=env)  # the same files: the same spec
    assert again.returncode == 0, again.stderr
    assert not json.loads(again.stdout)["created"] and json.loads(again.stdout)["evaluated"] == 0
    edit(pkg, "R = [0.01]", "R = [0.02]")  # another package: another study
    changed = run(tune, cwd=pkg.parent, env=env)
    assert changed.returncode == 2
    assert re.search(r"another spec \(scenarios: stored \['package:[0-9a-f]{64}'\], given",
                     changed.stderr), changed.stderr  # fmt: skip

    shutil.rmtree(pkg)
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    study = optuna.load_study(study_name="cp", storage=url)
    number = next(t.number for t in study.trials if t.state.name == "COMPLETE")
    env_b = {"OCPTUNE_CACHE": str(tmp_path / "cache-b")}
    validate = run(["validate", "--study", "cp", "--storage", url, "--trial", str(number),
                    "--artifacts", str(shared), "--json"], cwd=elsewhere, env=env_b)  # fmt: skip
    assert validate.returncode == 0, validate.stderr
    assert json.loads(validate.stdout)["scenarios"] == [name]  # the study's own, by default
    env_c = {"OCPTUNE_CACHE": str(tmp_path / "cache-c")}
    report = run(["report", "--study", "cp", "--storage", url, "--out", "rep", "--artifacts",
                  str(shared)], cwd=elsewhere, env=env_c)  # fmt: skip
    assert report.returncode == 0, report.stderr
    assert (elsewhere / "rep" / "pareto.png").is_file()
    sha = name.removeprefix("package:")
    for cache in ("cache-b", "cache-c"):
        assert (tmp_path / cache / "packages" / sha / "ocptune.toml").is_file()
    # without the artifact store: validate cannot build the scenario and says where to look
    lost = run(["validate", "--study", "cp", "--storage", url, "--trial", str(number),
                "--artifacts", str(tmp_path / "none")], cwd=elsewhere,
               env={"OCPTUNE_CACHE": str(tmp_path / "cache-d")})  # fmt: skip
    assert lost.returncode == 2
    assert "not in the study's artifact store" in lost.stderr and "--artifacts" in lost.stderr
