"""Every method builds the same NLP as the code the fixture was taken from.

The fixture (``transcription_fingerprints.json``) was written from the transcriptions
*before* they were split into one module per builder family (issue 11, item 3); each case
is a sha256 over everything an :class:`~mpc.nlp.Nlp` carries: the CasADi expressions of
``f``, ``g`` and the point evaluation serialised, the bounds, the row flags and kinds, the
declared stage structure and the point, control and segment metadata. A refactoring that
keeps the NLPs bit for bit keeps the hashes.

Regenerate (only when an NLP is meant to change, and say why in the commit)::

    python -m tests.test_transcription_fingerprint --write
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import casadi as ca
import numpy as np
import pytest

from ocptune.mpc import TRANSCRIPTIONS, Discretization, Nlp, OcpProblem, PathConstraint, transcribe
from ocptune.mpc.models.registry import get_model, spacecraft_ocp
from ocptune.sim.scenarios.oos import fov_constraint

FIXTURE = Path(__file__).with_name("transcription_fingerprints.json")


def _node_wise(problem: OcpProblem) -> OcpProblem:
    """``problem`` with two node-wise path constraints (every eligible node; the first)."""
    x = ca.SX.sym("x", problem.nx)
    u = ca.SX.sym("u", problem.nu)
    p = ca.SX.sym("p", 0)
    every = ca.Function("g", [x, u, p], [ca.vertcat(x[0] ** 2 - 4.0, u[0] - 0.5)])
    first = ca.Function("g1", [x, u, p], [x[1] + u[0]])
    return dataclasses.replace(
        problem,
        path_constraints=(
            PathConstraint(name="every", function=every, nodes="all"),
            PathConstraint(name="first", function=first, nodes=(0,)),
        ),
    )


def _problems() -> dict[str, tuple[OcpProblem, float, int]]:
    """Name -> (problem, control period, baseline interval count)."""
    out = {}
    for name in ("pendulum1", "pendulum3", "spacecraft"):
        setup = get_model(name)
        out[name] = (setup.problem, setup.control_period, setup.n_intervals)
    p1 = get_model("pendulum1")
    out["pendulum1_path"] = (_node_wise(p1.problem), p1.control_period, p1.n_intervals)
    oos = spacecraft_ocp(path_constraints=(fov_constraint(),), n_stage_params=3)
    out["oos_fov"] = (oos, 0.1, 10)
    return out


def _borders(dt: float, lengths: list[float]) -> tuple[float, ...]:
    return tuple(float(v) for v in np.concatenate(([0.0], np.cumsum(np.asarray(lengths) * dt))))


def cases() -> Iterator[tuple[str, str, Discretization]]:
    """(case id, problem name, grid) for every method on every problem."""
    for pname, (_, dt, n_base) in _problems().items():
        for method, info in TRANSCRIPTIONS.items():
            grids: list[tuple[int | None, tuple[float, ...]]] = []
            if "n_nodes" not in info.parameters:
                grids += [
                    (None, _borders(dt, [1.0] * n_base)),
                    (None, _borders(dt, [1.0, 1.5, 3.5])),
                    (None, _borders(dt, [2.0])),
                ]
                if not info.structured:  # a node inside (0, Δt): tied to the first input
                    grids.append((None, _borders(dt, [0.5, 1.5, 2.0])))
            elif info.is_global:
                for n in sorted({info.min_nodes, 3, 4}):
                    grids.append((n, _borders(dt, [n_base])))
            else:
                for n in range(max(1, info.min_nodes), 5):
                    grids += [
                        (n, _borders(dt, [3.0])),
                        (n, _borders(dt, [1.0, 2.5])),
                        (n, _borders(dt, [1.5, 1.0, 4.0])),
                        (n, _borders(dt, [n_base / 2] * 2)),
                    ]
                    if not info.structured:
                        grids.append((n, _borders(dt, [0.5, 1.5, 2.0])))
            for n, borders in grids:
                if pname.endswith("_path") and len(borders) == 2:
                    continue  # one interval may have no eligible node for `nodes=(0,)`
                disc = Discretization(method=method, borders=borders, control_period=dt, n_nodes=n)
                lengths = ",".join(f"{v:.6g}" for v in np.diff(borders))
                yield f"{pname}/{method}/N{n}/{lengths}", pname, disc


def _array(a: Any) -> bytes:
    arr = np.ascontiguousarray(np.asarray(a))
    return f"{arr.dtype.str}{arr.shape}".encode() + arr.tobytes()


def fingerprint(nlp: Nlp) -> str:
    """sha256 over the expressions, bounds and metadata of ``nlp``."""
    h = hashlib.sha256()

    def put(label: str, data: bytes) -> None:
        h.update(label.encode() + b"\0" + str(len(data)).encode() + b"\0" + data)

    put("fg", ca.Function("fg", [nlp.x, nlp.p], [nlp.f, nlp.g]).serialize().encode())
    put("eval_points", nlp.eval_points.serialize().encode())
    for name in ("lbx", "ubx", "lbg", "ubg"):
        put(name, _array(getattr(nlp, name)))
    put("equality", repr(tuple(bool(e) for e in nlp.equality)).encode())
    put("row_kind", repr(nlp.row_kind).encode())
    put("structure", repr(None if nlp.structure is None else nlp.structure.as_dict()).encode())
    for name in (
        "point_interval",
        "point_tau",
        "point_var",
        "ref_points",
        "control_interval",
        "control_tau",
        "control_var",
    ):
        put(name, _array(getattr(nlp, name)))
    put("control_hold", repr(nlp.control_hold).encode())
    put("segments", repr(nlp.segments).encode())
    put("tied", repr(tuple(bool(t) for t in nlp.tied)).encode())  # numpy or Python bools
    put("slack_var", repr(nlp.slack_var).encode())
    put("terminal_point", repr(nlp.terminal_point).encode())
    return h.hexdigest()


def compute() -> dict[str, str]:
    problems = _problems()
    return {cid: fingerprint(transcribe(problems[p][0], d)) for cid, p, d in cases()}


@pytest.fixture(scope="module")
def stored() -> dict[str, str]:
    return json.loads(FIXTURE.read_text())


def test_every_method_builds_the_stored_nlp(stored: dict[str, str]) -> None:
    now = compute()
    assert sorted(now) == sorted(stored), "the set of cases changed; regenerate deliberately"
    changed = [cid for cid in now if now[cid] != stored[cid]]
    assert not changed, f"{len(changed)} of {len(now)} NLPs changed, e.g. {changed[:5]}"


def test_the_fingerprint_sees_a_changed_bound() -> None:
    problem, dt, _ = _problems()["pendulum1"]
    disc = Discretization(method="ms_euler", borders=(0.0, dt, 3 * dt), control_period=dt)
    nlp = transcribe(problem, disc)
    moved = dataclasses.replace(nlp, ubx=nlp.ubx + np.where(np.isfinite(nlp.ubx), 1e-15, 0))
    assert fingerprint(moved) != fingerprint(nlp)
    assert fingerprint(transcribe(problem, disc)) == fingerprint(nlp)


if __name__ == "__main__":  # pragma: no cover
    if sys.argv[1:] != ["--write"]:
        sys.exit("usage: python -m tests.test_transcription_fingerprint --write")
    data = compute()
    FIXTURE.write_text(json.dumps(data, indent=1, sort_keys=True) + "\n")
    print(f"{len(data)} fingerprints written to {FIXTURE.name}")
