"""Every method builds the same NLP as the code the fixture was taken from.

The fixture (``transcription_fingerprints.json``) was first written from the
transcriptions *before* they were split into one module per builder family (issue 11,
item 3). It holds, per case, what is meaningful on any machine (issue 25):

* **structure, exactly** — a sha256 over the integers and strings of an
  :class:`~mpc.nlp.Nlp`: the sizes of ``x``, ``p``, ``g``, the sparsity patterns of
  ``∂g/∂x``, ``∇f`` and ``∇²f``, which bounds are infinite, the equality flags, row kinds,
  declared stage structure, point, control and segment layout, ties, slack and terminal
  point;
* **numbers, to a tolerance** — for every floating-point quantity ``v`` (the finite
  bounds, the points' and controls' τ, and at two fixed points ``(x, p)``: ``f``, ``∇f``,
  ``g``, the nonzeros of ``∂g/∂x`` and the states, inputs and state derivatives of
  ``eval_points``; ``x`` and ``x0``, reference, stage parameters random, ``h`` the grid's),
  its length, ``‖v‖₁`` and two fixed random projections ``wᵀv``
  (``w`` in ±[0.5, 1.5]). Each number matches when it is within ``RTOL · 1.5 ‖v‖₁``:
  a change anywhere in ``v`` larger than about ``1e-10 ‖v‖₁`` is caught, while the last
  bits that another CPU's BLAS/LAPACK kernels move (the CARE solution of the terminal
  ingredients and what is computed from it: up to 7.7e-13 of that scale) are not.

The old fixture, a sha256 over the serialised CasADi expressions and the bytes of the
bounds, passed on one machine only: on this project's machines ``OPENBLAS_CORETYPE=Haswell``
changed all 334 hashes against ``SkylakeX`` (and an unset variable), with the same code.

Regenerate (only when an NLP is meant to change, and say why in the commit)::

    python -m tests.test_transcription_fingerprint --write
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import sys
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import casadi as ca
import numpy as np
import pytest

from ocptune.mpc import TRANSCRIPTIONS, Discretization, Nlp, OcpProblem, PathConstraint, transcribe
from ocptune.mpc.models.registry import get_model, spacecraft_ocp
from ocptune.sim.scenarios.oos import fov_constraint

FIXTURE = Path(__file__).with_name("transcription_fingerprints.json")

#: a number matches its stored value within RTOL · 1.5 ‖v‖₁ (see the module docstring).
#: Measured with the same code under eleven OpenBLAS kernels (OPENBLAS_CORETYPE=Haswell,
#: Zen, SkylakeX, Cooperlake, SapphireRapids, Sandybridge, Excavator, Nehalem, Core2,
#: Prescott, Atom; unset) and numpy's SIMD levels (NPY_DISABLE_CPU_FEATURES): the largest
#: drift was 7.7e-13 of that scale (ubg of pendulum3/lgl_loc, the terminal region's level
#: computed from the CARE solution); RTOL leaves 130x that. Caught: an RK4 coefficient
#: 1e-5 off (relative) in all 14 ms_rk4 cases, 1e-6 off in 13 of them
RTOL = 1e-10
#: below this a number counts as zero (a vector of zeros has no scale of its own)
ATOL = 1e-14

#: quantity name -> its values; ``Jitter`` is applied to every one before it is summarised
Jitter = Callable[[str, np.ndarray], np.ndarray]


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


def _seed(text: str) -> int:
    """A seed from ``text`` that is the same on every machine and Python (not ``hash``)."""
    return int.from_bytes(hashlib.sha256(text.encode()).digest()[:8], "little")


def _point(n: int, label: str) -> np.ndarray:
    """A fixed point in ±[0.2, 1]^n: away from 0, where a changed term could vanish."""
    rng = np.random.default_rng(_seed(f"point/{label}/{n}"))
    return rng.uniform(0.2, 1.0, n) * rng.choice([-1.0, 1.0], n)


def _weights(n: int, label: str) -> np.ndarray:
    """Two projection vectors in ±[0.5, 1.5]^n, shape (2, n)."""
    rng = np.random.default_rng(_seed(f"weights/{label}/{n}"))
    return rng.uniform(0.5, 1.5, (2, n)) * rng.choice([-1.0, 1.0], (2, n))


def _parameters(nlp: Nlp, label: str) -> np.ndarray:
    """A fixed ``p``: random ``x0``, reference and stage parameters, the grid's own ``h``.

    (A random ``h`` of order 1 would make RK4 stages of the pendulums explode to 1e11, and
    a change of a coefficient would drown in that scale.)
    """
    nx, n_ref, n_sp = nlp.problem.nx, nlp.n_ref, nlp.problem.n_stage_params
    return nlp.parameters(
        _point(nx, f"{label}/x0"),
        _point(n_ref * nx, f"{label}/ref").reshape(n_ref, nx),
        stage_params=_point(n_ref * n_sp, f"{label}/sp").reshape(n_ref, n_sp) if n_sp else None,
    )


def _sparsity(sp: ca.Sparsity) -> list[Any]:
    return [sp.size1(), sp.size2(), list(sp.colind()), list(sp.row())]


def _finite(name: str, v: np.ndarray) -> tuple[list[int], np.ndarray]:
    """Where ``v`` is ±inf (structure, exact) and the finite values (numbers)."""
    inf = np.isinf(v)
    if np.isnan(v).any():
        raise AssertionError(f"{name} holds NaN: choose another evaluation point")
    return [int(i) * (1 if v[i] > 0 else -1) for i in np.flatnonzero(inf)], np.where(inf, 0.0, v)


def quantities(nlp: Nlp) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    """The structure of ``nlp`` (integers and strings) and its floating-point quantities."""
    jac_g = ca.jacobian(nlp.g, nlp.x)
    grad_f = ca.gradient(nlp.f, nlp.x)
    hess_f = ca.jacobian(grad_f, nlp.x)
    structure: dict[str, Any] = {
        "n_x": nlp.n_x,
        "n_p": nlp.n_p,
        "n_g": nlp.n_g,
        "jac_g": _sparsity(jac_g.sparsity()),
        "grad_f": _sparsity(grad_f.sparsity()),
        "hess_f": _sparsity(hess_f.sparsity()),
        "eval_points": [list(nlp.eval_points.size_out(i)) for i in range(3)],
        "equality": [bool(e) for e in nlp.equality],
        "row_kind": list(nlp.row_kind),
        "structure": None if nlp.structure is None else nlp.structure.as_dict(),
        "point_interval": nlp.point_interval.tolist(),
        "point_var": nlp.point_var.tolist(),
        "ref_points": nlp.ref_points.tolist(),
        "control_interval": nlp.control_interval.tolist(),
        "control_var": nlp.control_var.tolist(),
        "control_hold": bool(nlp.control_hold),
        "segments": [[s.interval, s.kind, list(s.points)] for s in nlp.segments],
        "tied": [bool(t) for t in nlp.tied],
        "slack_var": nlp.slack_var,
        "terminal_point": nlp.terminal_point,
    }
    numbers: dict[str, np.ndarray] = {}
    for name in ("lbx", "ubx", "lbg", "ubg"):
        structure[f"{name}_inf"], numbers[name] = _finite(name, np.asarray(getattr(nlp, name)))
    numbers["point_tau"] = np.asarray(nlp.point_tau, dtype=float)
    numbers["control_tau"] = np.asarray(nlp.control_tau, dtype=float)
    numbers["segment_tau"] = np.array([t for s in nlp.segments for t in s.tau], dtype=float)
    fg = ca.Function("fg", [nlp.x, nlp.p], [nlp.f, grad_f, nlp.g, jac_g])
    for k in range(2):
        x, p = _point(nlp.n_x, f"x{k}"), _parameters(nlp, f"p{k}")
        f, gf, g, jg = fg(x, p)
        at = {"f": f, "grad_f": gf, "g": g, "jac_g": jg.nonzeros()}
        at.update(zip(("X", "U", "F"), nlp.eval_points(x, p), strict=True))
        for name, value in at.items():
            v = np.asarray(ca.DM(value).full() if not isinstance(value, list) else value)
            numbers[f"{name}@{k}"] = np.asarray(v, dtype=float).ravel(order="F")
    return structure, numbers


def _summary(name: str, v: np.ndarray) -> list[float]:
    """``[n, ‖v‖₁, w₁ᵀv, w₂ᵀv]``, each sum correctly rounded (``math.fsum``: no BLAS)."""
    w = _weights(v.size, name)
    return [float(v.size), math.fsum(np.abs(v)), *(math.fsum(wk * v) for wk in w)]


def fingerprint(nlp: Nlp, jitter: Jitter | None = None) -> dict[str, Any]:
    """The fixture's record of ``nlp``: a structure hash and every quantity's summary.

    ``jitter(name, values)`` replaces each quantity's values before they are summarised
    (tests: what another CPU's kernels do to the last bits).
    """
    structure, numbers = quantities(nlp)
    if jitter is not None:
        numbers = {name: jitter(name, v) for name, v in numbers.items()}
    blob = json.dumps(structure, sort_keys=True, separators=(",", ":")).encode()
    return {
        "structure": hashlib.sha256(blob).hexdigest(),
        "sizes": [structure["n_x"], structure["n_p"], structure["n_g"]],
        "numbers": {name: _summary(name, v) for name, v in sorted(numbers.items())},
    }


def differences(now: dict[str, Any], stored: dict[str, Any]) -> list[str]:
    """What of ``now`` does not match ``stored``, in words (empty: the same NLP)."""
    if now["structure"] != stored["structure"]:
        return [f"structure changed (n_x, n_p, n_g {stored['sizes']} -> {now['sizes']})"]
    out = []
    if sorted(now["numbers"]) != sorted(stored["numbers"]):
        return [f"quantities {sorted(stored['numbers'])} -> {sorted(now['numbers'])}"]
    for name, (n, l1, *proj) in now["numbers"].items():
        n0, l1_0, *proj0 = stored["numbers"][name]
        if n != n0:
            out.append(f"{name}: length {n0:g} -> {n:g}")
            continue
        # |wᵀv| <= 1.5 ‖v‖₁: the scale of every number of this quantity
        scale = 1.5 * max(l1, l1_0)
        worst = max(abs(a - b) for a, b in zip((l1, *proj), (l1_0, *proj0), strict=True))
        if worst > RTOL * scale + ATOL:
            out.append(f"{name}: moved by {worst:.2g}, {worst / scale:.2g} of its scale")
    return out


def compute(jitter: Jitter | None = None, only: str = "") -> dict[str, dict[str, Any]]:
    """Every case's record (``only``: the case ids that start with it)."""
    problems = _problems()
    return {
        cid: fingerprint(transcribe(problems[p][0], d), jitter)
        for cid, p, d in cases()
        if cid.startswith(only)
    }


@pytest.fixture(scope="module")
def stored() -> dict[str, dict[str, Any]]:
    return json.loads(FIXTURE.read_text())


def _changed(now: dict[str, Any], stored: dict[str, Any]) -> dict[str, list[str]]:
    return {cid: d for cid in now if (d := differences(now[cid], stored[cid]))}


def test_every_method_builds_the_stored_nlp(stored: dict[str, dict[str, Any]]) -> None:
    now = compute()
    assert sorted(now) == sorted(stored), "the set of cases changed; regenerate deliberately"
    changed = _changed(now, stored)
    shown = "\n".join(f"{cid}: {'; '.join(d[:3])}" for cid, d in list(changed.items())[:5])
    assert not changed, f"{len(changed)} of {len(now)} NLPs changed, e.g.\n{shown}"


def _ulps(seed: str, most: int) -> Jitter:
    """Moves every value by 1..``most`` ulps up or down, at random."""

    def jitter(name: str, v: np.ndarray) -> np.ndarray:
        rng = np.random.default_rng(_seed(f"{seed}/{name}/{v.size}"))
        steps = rng.integers(1, most + 1, v.size) * rng.choice([-1, 1], v.size)
        return v + steps * np.spacing(v)

    return jitter


def test_a_few_ulps_everywhere_still_match(stored: dict[str, dict[str, Any]]) -> None:
    """What another CPU's kernels do to the last bits leaves every case matched.

    Up to 64 ulps on every number of every spacecraft case (the problem whose terminal
    ingredients move most between kernels), on top of this machine's own kernels.
    """
    now = compute(jitter=_ulps("ulps", 64), only="spacecraft/")
    assert len(now) > 50
    assert all(now[cid]["numbers"] != stored[cid]["numbers"] for cid in now)  # it moved
    assert not _changed(now, stored)


def test_a_changed_constant_of_one_transcription_is_caught(
    stored: dict[str, dict[str, Any]],
) -> None:
    """RK4 with one coefficient 1e-5 off (relative): every ``ms_rk4`` case is caught."""
    from ocptune.mpc.transcription.shooting import rk4, shooting_method

    def rk4_changed(f: Any, x: Any, u: Any, h: Any) -> Any:
        k1 = f(x, u)
        k2 = f(x + h / 2 * k1, u)
        k3 = f(x + h / 2 * k2, u)
        k4 = f(x + h * k3, u)
        return x + h / 6 * (k1 + 2 * (1 + 1e-5) * k2 + 2 * k3 + k4)

    build = shooting_method(rk4_changed)
    problems = _problems()
    ms_rk4 = [(cid, p, d) for cid, p, d in cases() if d.method == "ms_rk4"]
    assert len(ms_rk4) >= 14
    for cid, p, d in ms_rk4:
        diff = differences(fingerprint(build(problems[p][0], d)), stored[cid])
        assert diff and not diff[0].startswith("structure"), (cid, diff)
        assert any(line.startswith(("g@", "jac_g@", "F@", "X@")) for line in diff), (cid, diff)
    # and the same builder with the right coefficient matches, so it is the coefficient
    cid, p, d = ms_rk4[0]
    assert not differences(fingerprint(shooting_method(rk4)(problems[p][0], d)), stored[cid])


def test_a_changed_bound_is_caught(stored: dict[str, dict[str, Any]]) -> None:
    """One finite bound 1e-8 (relative) off is caught; an infinite one made finite too."""
    cid, pname, disc = next((c, p, d) for c, p, d in cases() if d.method == "ms_euler")
    nlp = transcribe(_problems()[pname][0], disc)
    assert not differences(fingerprint(nlp), stored[cid])
    i = int(np.flatnonzero(np.isfinite(nlp.ubx) & (nlp.ubx != 0))[0])
    moved = nlp.ubx.copy()
    moved[i] *= 1 + 1e-8
    diff = differences(fingerprint(dataclasses.replace(nlp, ubx=moved)), stored[cid])
    assert [line.split(":")[0] for line in diff] == ["ubx"]
    j = int(np.flatnonzero(np.isinf(nlp.ubx))[0])
    opened = nlp.ubx.copy()
    opened[j] = 1e3
    diff = differences(fingerprint(dataclasses.replace(nlp, ubx=opened)), stored[cid])
    assert diff and diff[0].startswith("structure")


if __name__ == "__main__":  # pragma: no cover
    if sys.argv[1:] != ["--write"]:
        sys.exit("usage: python -m tests.test_transcription_fingerprint --write")
    data = compute()
    lines = (f"{json.dumps(cid)}: {json.dumps(data[cid], sort_keys=True)}" for cid in sorted(data))
    FIXTURE.write_text("{\n" + ",\n".join(lines) + "\n}\n")  # a case a line: diffs by case
    print(f"{len(data)} fingerprints written to {FIXTURE.name}")
