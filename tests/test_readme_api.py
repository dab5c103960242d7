"""The README's HTTP API walk-through, run as written.

The one ``bash`` block of the section "## The HTTP API" runs with bash in a temporary
directory, against the processes it starts itself (``ocptune serve``, a queue worker) and
with the venv's ``ocptune`` and ``python3`` first on PATH. Nothing in it is replaced: the
block reads its port from ``PORT`` (``PORT=${PORT:-8000}``), which the test sets to a free
one. The block kills its server and worker at its end; the test also kills its process
group, whatever happens. What the block promises is then checked from outside it: the
study in ``ocptune.db`` (read with Optuna) has its budget of trials evaluated, the
enqueued configuration first; ``pareto.json`` recommends one of its complete trials;
``pareto.png`` is a PNG.
"""

from __future__ import annotations

import json
import math
import os
import re
import socket
import subprocess
import sys
from pathlib import Path

import optuna
import pytest
from optuna.trial import TrialState

from tests._procs import kill_group, left_in_group

ROOT = Path(__file__).resolve().parents[1]
HEADING = "## The HTTP API"
TIMEOUT_S = 120

pytestmark = [
    pytest.mark.filterwarnings("ignore::optuna.exceptions.ExperimentalWarning"),
    pytest.mark.filterwarnings("ignore:Heartbeat of storage:UserWarning"),
]


def readme_block() -> str:
    """The only ``bash`` block of the README's HTTP API section."""
    text = (ROOT / "README.md").read_text()
    assert text.count(f"\n{HEADING}\n") == 1, f"README.md needs one section {HEADING!r}"
    section = text.split(f"\n{HEADING}\n", 1)[1].split("\n## ", 1)[0]
    blocks = re.findall(r"^```bash\n(.*?)^```$", section, re.S | re.M)
    assert len(blocks) == 1, f"{HEADING!r} must hold exactly one bash block, has {len(blocks)}"
    return blocks[0]


def submitted(block: str) -> dict:
    """The study the block submits: the JSON body of its ``curl -X POST``."""
    match = re.search(r"-X POST \S+/studies .*?-d '(\{.*?\})'", block, re.S)
    assert match, "the block submits no study with `curl -X POST .../studies ... -d '{...}'`"
    return json.loads(match.group(1))


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_the_block_is_self_contained() -> None:
    """What lets the test run it unchanged: its own port variable, its own clean-up."""
    block = readme_block()
    assert "PORT=${PORT:-8000}" in block
    assert re.search(r"^kill \$WORKER \$SERVER$", block, re.M)
    assert "ocptune serve --storage sqlite:///ocptune.db" in block
    assert "ocptune worker --storage sqlite:///ocptune.db &" in block
    assert "jq" not in block.split()  # python3 reads the JSON: jq is not on every machine
    study = submitted(block)
    assert study["scenarios"] == ["pendulum1"] and study["sim_time"] == 0.3
    assert len(study["enqueue"]) == 1


def test_the_readme_walk_through_runs(tmp_path: Path) -> None:
    block = readme_block()
    study = submitted(block)
    script = tmp_path / "walkthrough.sh"
    script.write_text(block)
    env = {k: v for k, v in os.environ.items() if not k.startswith("OCPTUNE_")}
    env["PATH"] = f"{Path(sys.executable).parent}{os.pathsep}{env.get('PATH', '')}"
    env["PORT"] = str(free_port())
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
            # after the block's `kill`, its server and worker get 20 s to exit cleanly
            left = left_in_group(proc.pid, wait=20) if code is not None else []
        finally:
            kill_group(proc.pid)
            proc.wait(timeout=30)

    logs = f"stdout:\n{out.read_text()[-3000:]}\nstderr:\n{err.read_text()[-5000:]}"
    assert code is not None, f"the block did not end within {TIMEOUT_S} s\n{logs}"
    assert code == 0, logs
    assert not left, f"the block left processes behind: {left}\n{logs}"
    lines = out.read_text().splitlines()
    assert f"done {study['n_trials']} of {study['n_trials']}" in lines, logs
    assert "Traceback" not in err.read_text(), logs

    # the study, read with Optuna from the database the block made
    storage = f"sqlite:///{tmp_path / 'ocptune.db'}"
    trials = optuna.load_study(study_name=study["name"], storage=storage).get_trials()
    evaluated = [t for t in trials if t.state in (TrialState.COMPLETE, TrialState.PRUNED)]
    assert len(evaluated) == study["n_trials"], [(t.number, t.state) for t in trials]
    first, enqueued = trials[0], study["enqueue"][0]
    assert first.params["n_nodes"] == enqueued["n_nodes"]
    assert first.params["n_intervals"] == len(enqueued["borders"]) - 1
    if first.state == TrialState.COMPLETE:
        assert first.user_attrs["borders"] == pytest.approx(enqueued["borders"])

    # the Pareto front and its recommendation
    pareto = json.loads((tmp_path / "pareto.json").read_text())
    assert pareto["study"] == study["name"]
    recommended = pareto["recommended"]
    assert recommended is not None, pareto
    complete = {t.number: t for t in trials if t.state == TrialState.COMPLETE}
    trial = complete[recommended["trial"]["number"]]
    assert [recommended["trial"]["J1"], recommended["trial"]["J2"]] == pytest.approx(trial.values)
    assert recommended["trial"]["number"] in {t["number"] for t in pareto["trials"]}
    assert all(math.isfinite(t["J1"]) and math.isfinite(t["J2"]) for t in pareto["trials"])
    assert any(line.startswith("recommended: trial") for line in lines), logs

    png = (tmp_path / "pareto.png").read_bytes()
    assert png.startswith(b"\x89PNG\r\n\x1a\n") and len(png) > 1000
