"""bench/bench_sampler.py: its indicators on fronts known by hand, and a tiny run end to end.

Hypervolume is Optuna's (``optuna._hypervolume.compute_hypervolume``), IGD pymoo's
(``pymoo.indicators.igd.IGD``, the ``bench`` extra: its tests skip without it); the tests
check the bench's use of them against areas and distances worked out by hand. The
end-to-end run is the bench as a separate process on 2 s scenarios, 6 trials per run: the
same code path as a measurement, about as long as a few closed loops.
"""

from __future__ import annotations

import importlib.util
import json
import math
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

SCRIPT = Path(__file__).resolve().parents[1] / "bench" / "bench_sampler.py"


def needs_pymoo() -> None:
    """IGD is pymoo's: the ``bench`` extra (``pip install -e '.[bench]'``)."""
    pytest.importorskip("pymoo", reason="IGD is pymoo's: install the bench extra")


@pytest.fixture(scope="module")
def bench() -> Iterator[Any]:
    spec = importlib.util.spec_from_file_location("bench_sampler", SCRIPT)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules["bench_sampler"] = module  # its dataclass looks itself up there
    try:
        spec.loader.exec_module(module)
        yield module
    finally:
        del sys.modules["bench_sampler"]


def test_hypervolume_of_two_rectangles(bench: Any) -> None:
    # [1,3]x[2,3] and [2,3]x[1,3]: 2 + 2 - the overlap [2,3]x[2,3] = 3
    assert bench.hypervolume(np.array([[1.0, 2.0], [2.0, 1.0]]), (3, 3)) == pytest.approx(3.0)
    # a dominated point and one beyond the reference add nothing
    pts = np.array([[1.0, 2.0], [2.0, 1.0], [2.5, 2.5], [0.5, 4.0]])
    assert bench.hypervolume(pts, (3, 3)) == pytest.approx(3.0)
    assert bench.hypervolume(np.array([[0.0, 0.0]]), (3, 3)) == pytest.approx(9.0)
    assert bench.hypervolume(np.zeros((0, 2)), (3, 3)) == 0.0
    # a staircase (0,2), (1,1), (2,0) to (3, 3): columns of heights 1, 2 and 3
    stairs = np.array([[0.0, 2.0], [1.0, 1.0], [2.0, 0.0]])
    assert bench.hypervolume(stairs, (3, 3)) == pytest.approx(1 + 2 + 3)


def test_igd_of_fronts_known_by_hand(bench: Any) -> None:
    needs_pymoo()
    ref = np.array([[0.0, 1.0], [1.0, 0.0]])
    assert bench.igd(ref, ref) == pytest.approx(0.0)
    # one end found: distances 0 and sqrt(2)
    assert bench.igd(np.array([[0.0, 1.0]]), ref) == pytest.approx(math.sqrt(2) / 2)
    # the middle: sqrt(0.5) from both ends
    assert bench.igd(np.array([[0.5, 0.5]]), ref) == pytest.approx(math.sqrt(0.5))
    assert bench.igd(np.zeros((0, 2)), ref) == math.inf


def test_only_feasible_completed_trials_count(bench: Any) -> None:
    trials = [
        {"state": "pruned"},
        {"state": "complete", "values": [1.0, 2.0]},
        {"state": "complete", "values": [0.0, 0.0], "constraint": [0.1, -0.5]},  # infeasible
        {"state": "failed"},
        {"state": "complete", "values": [2.0, 1.0], "constraint": [-0.01, -0.5]},
    ]
    assert bench.hv_history(trials) == pytest.approx([0.0, 2.0, 2.0, 2.0, 3.0])
    front = bench.front_after(trials, 5)
    assert sorted(map(tuple, front)) == [(1.0, 2.0), (2.0, 1.0)]


def _run(out: Path) -> subprocess.CompletedProcess[str]:
    args = ["--samplers", "ocptune,random", "--seeds", "1", "--trials", "6", "--sim-time", "2"]
    return subprocess.run(
        [sys.executable, str(SCRIPT), *args, "--out", str(out), "--json"],
        capture_output=True,
        text=True,
        check=True,
        timeout=300,
    )


def test_a_tiny_bench_runs_end_to_end_and_resumes(tmp_path: Path) -> None:
    needs_pymoo()
    first = _run(tmp_path)
    result = json.loads(first.stdout)
    runs = sorted(p.name for p in (tmp_path / "runs").glob("*.json"))
    # random takes no constraints: its constraints variant would be its plain one
    assert runs == [
        f"{s}-{v}-seed0-n6.json"
        for s, v in [
            ("ocptune", "constraints"),
            ("ocptune", "plain"),
            ("ocptune", "seeded"),
            ("random", "plain"),
            ("random", "seeded"),
        ]
    ]
    assert (tmp_path / "hypervolume.png").read_bytes()[:4] == b"\x89PNG"
    assert result["reference"] == [3.0, 3.0] and result["checkpoints"] == [6]
    rows = {(r["sampler"], r["variant"]): r for r in result["rows"]}
    assert set(rows) == {tuple(n.split("-")[:2]) for n in runs}
    for r in rows.values():
        assert 0 <= r["hv"]["6"]["median"] <= result["union_hv"] + 1e-12
    seeded = json.loads((tmp_path / "runs" / "ocptune-seeded-seed0-n6.json").read_text())
    # the seed's MS* grid first: borders 0, 0.6, 2.1, 4.6 s, N_l = 1
    assert seeded["trials"][0]["lengths"] == pytest.approx([0.6, 1.5, 2.5])
    assert seeded["trials"][0]["n_nodes"] == 1
    constrained = json.loads((tmp_path / "runs" / "ocptune-constraints-seed0-n6.json").read_text())
    for t in constrained["trials"]:
        if t["state"] == "complete":  # what Optuna stored is what the evaluator gave
            assert t["stored_constraints"] == pytest.approx(t["constraint"])
    again = _run(tmp_path)
    assert "5 runs, 5 found" in again.stderr and "running 0" in again.stderr
    assert json.loads(again.stdout)["rows"] == result["rows"]
