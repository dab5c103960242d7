"""README's worked example "Your own problem", run as written.

The section's one ``bash`` block runs with bash in a temporary directory that holds a copy
of the repository's ``examples/`` (without a built FMU), with the venv's ``ocptune`` and
``pythonfmu`` first on PATH and nothing of the block replaced. Its own FMU is built by the
block's ``pythonfmu`` command. What the section promises is then checked from outside:
every line of its ``text`` blocks is a line the block printed (so every number README shows
is one the commands print); the study in ``ocptune.db`` (read with Optuna) has its 20
trials, names the package by the sha256 of the artifact it stored and searches the
package's own ``[search]`` bounds (read from the toml with tomllib); the check and the
report wrote their figures.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import shutil
import subprocess
import sys
import tomllib
from pathlib import Path

import optuna
import pytest
from optuna.trial import TrialState

from tests._procs import kill_group, left_in_group

ROOT = Path(__file__).resolve().parents[1]
HEADING = "## Your own problem"
TIMEOUT_S = 300

pytestmark = pytest.mark.filterwarnings("ignore::optuna.exceptions.ExperimentalWarning")


def section() -> str:
    text = (ROOT / "README.md").read_text()
    assert text.count(f"\n{HEADING}\n") == 1, f"README.md needs one section {HEADING!r}"
    return text.split(f"\n{HEADING}\n", 1)[1].split("\n## ", 1)[0]


def blocks(kind: str) -> list[str]:
    return re.findall(rf"^```{kind}\n(.*?)^```$", section(), re.S | re.M)


def test_the_section_names_the_commands_of_the_issue() -> None:
    (block,) = blocks("bash")
    commands = [line.split("#")[0].strip() for line in block.splitlines() if line.strip()]
    assert "ocptune scenario check examples/cartpole/ --out check/" in commands
    assert "ocptune tune --study cartpole --scenarios examples/cartpole/ --trials 20" in commands
    assert "ocptune report --study cartpole --out report/" in commands
    assert commands[0].startswith("pythonfmu build -f examples/cartpole/CartPole2.py")
    assert len(blocks("text")) >= 2  # output the commands print


def test_the_worked_example_runs_as_written(tmp_path: Path) -> None:
    (block,) = blocks("bash")
    shutil.copytree(
        ROOT / "examples",
        tmp_path / "examples",
        ignore=shutil.ignore_patterns("__pycache__", "*.fmu"),
    )
    script = tmp_path / "example.sh"
    script.write_text("set -e\n" + block)
    env = {k: v for k, v in os.environ.items() if not k.startswith("OCPTUNE_")}
    env["PATH"] = f"{Path(sys.executable).parent}{os.pathsep}{env.get('PATH', '')}"
    env["OCPTUNE_CACHE"] = str(tmp_path / "cache")  # not the user's ~/.cache
    env["OCPTUNE_JIT"] = "off"  # the suite's setting (tests/conftest.py)
    out, err = tmp_path / "stdout.txt", tmp_path / "stderr.txt"
    with open(out, "w") as stdout, open(err, "w") as stderr:
        proc = subprocess.Popen(
            ["bash", script.name],
            cwd=tmp_path,
            stdout=stdout,
            stderr=stderr,
            env=env,
            start_new_session=True,
        )
        try:
            try:
                code = proc.wait(timeout=TIMEOUT_S)
            except subprocess.TimeoutExpired:
                code = None
            left = left_in_group(proc.pid) if code is not None else []
        finally:
            kill_group(proc.pid)
            proc.wait(timeout=30)
    logs = f"stdout:\n{out.read_text()[-4000:]}\nstderr:\n{err.read_text()[-4000:]}"
    assert code == 0, logs
    assert not left, logs
    assert "Traceback" not in err.read_text(), logs

    printed = [line.rstrip() for line in out.read_text().splitlines()]
    for text in blocks("text"):
        for line in text.splitlines():
            assert line.rstrip() in printed, f"README shows {line!r}, not printed\n{logs}"

    # the study, read with Optuna from the database the block made
    storage = f"sqlite:///{tmp_path / 'ocptune.db'}"
    study = optuna.load_study(study_name="cartpole", storage=storage)
    done = [t for t in study.trials if t.state in (TrialState.COMPLETE, TrialState.PRUNED)]
    assert len(done) == 20
    assert any(t.state == TrialState.COMPLETE for t in done)
    spec = study.user_attrs["ocptune_spec"]
    (name,) = spec["scenarios"]
    assert re.fullmatch(r"package:[0-9a-f]{64}", name), name
    stored = tmp_path / "ocptune-artifacts" / f"package-{name.split(':')[1]}"
    assert hashlib.sha256(stored.read_bytes()).hexdigest() == name.split(":")[1]
    search = tomllib.loads((ROOT / "examples/cartpole/ocptune.toml").read_text())["search"]
    assert spec["space"]["length_bounds"] == search["length_bounds"]
    assert spec["space"]["horizon_bounds"] == search["horizon_bounds"]
    assert (tmp_path / "cache" / "packages" / name.split(":")[1] / "ocptune.toml").is_file()

    for png in ("check/cartpole_ms_euler_baseline_closed_loop.png", "report/pareto.png"):
        assert (tmp_path / png).read_bytes().startswith(b"\x89PNG"), png
    summary = json.loads((tmp_path / "report" / "summary.json").read_text())
    assert summary["study"] == "cartpole" and summary["recommended"] is not None
