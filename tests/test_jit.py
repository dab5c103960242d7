"""Compiled NLPs: same solutions as uncompiled, one shared cache per machine that two
processes fill at once without harm, invalidated by a CasADi upgrade, rebuilt when a file
in it is corrupt, and ``jit="auto"`` without a compiler runs uncompiled and says so.

Real gcc, real compiles of pendulum1's small NLPs (about 0.3 s each).
"""

from __future__ import annotations

import json
import logging
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import casadi
import numpy as np
import pytest

from ocptune.mpc import (
    CompilationError,
    Discretization,
    InvalidProblemError,
    SolverOptions,
    make_solver,
    transcribe,
)
from ocptune.mpc.models.registry import get_model
from ocptune.sim.errors import InvalidScenarioError
from ocptune.sim.runner import simulate
from ocptune.sim.scenario import ControllerConfig
from ocptune.sim.scenarios import get_scenario
from ocptune.tuner.errors import InvalidStudySpecError
from ocptune.tuner.spec import StudySpec

TIGHT = {"max_iter": 200, "tol": 1e-9}
REPO = Path(__file__).resolve().parents[1]


@pytest.fixture
def cache(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """An empty cache of this test (``$OCPTUNE_CACHE``); returns its ``nlp`` directory."""
    monkeypatch.setenv("OCPTUNE_CACHE", str(tmp_path / "cache"))
    monkeypatch.delenv("OCPTUNE_JIT", raising=False)  # conftest turns "auto" off elsewhere
    return tmp_path / "cache" / "nlp"


def _pendulum_nlp(method: str = "ms_euler", **grid):
    setup = get_model("pendulum1")
    disc = (
        Discretization.uniform(method, control_period=0.011, **grid)
        if grid
        else setup.discretization(method)
    )
    return setup, transcribe(setup.problem, disc)


def _libraries(cache: Path) -> list[Path]:
    return sorted(cache.glob("*.so"))


# ---- same solution -------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("method", "solver", "grid"),
    [
        ("ms_euler", "fatrop", {}),
        ("lgr_loc_star", "fatrop", {"horizon": 0.099, "n_intervals": 3, "n_nodes": 2}),
        ("lgr_loc_star", "ipopt", {"horizon": 0.099, "n_intervals": 3, "n_nodes": 2}),
    ],
    ids=["ms_euler-fatrop", "lgr_loc_star-fatrop", "lgr_loc_star-ipopt"],
)
def test_compiled_and_uncompiled_solvers_give_the_same_solution(
    cache: Path, method: str, solver: str, grid: dict
) -> None:
    setup, nlp = _pendulum_nlp(method, **grid)
    plain = make_solver(nlp, solver, SolverOptions(**TIGHT, jit=False))
    compiled = make_solver(nlp, solver, SolverOptions(**TIGHT, jit=True))
    assert not plain.build_info.compiled
    info = compiled.build_info
    assert info.compiled and not info.cache_hit and info.compile_time > 0
    assert info.compiler and "gcc" in info.compiler.lower()
    assert Path(info.library or "") in _libraries(cache)
    previous = {}
    for step in range(2):  # a cold solve, then one warm-started from it
        for name, s in (("plain", plain), ("compiled", compiled)):
            previous[name] = s.solve(
                setup.x0, setup.reference, warm_start=previous.get(name), shift=0.011 * step
            )
        a, b = previous["plain"], previous["compiled"]
        assert a.success and b.success
        assert b.iterations == a.iterations
        assert b.objective == pytest.approx(a.objective, rel=1e-10, abs=1e-14)
        np.testing.assert_allclose(b.x, a.x, rtol=0, atol=1e-10)
        assert b.structured == a.structured == (solver == "fatrop")


def test_a_second_solver_loads_the_library_and_leaves_no_temporary_files(cache: Path) -> None:
    _, nlp = _pendulum_nlp()
    first = make_solver(nlp, "fatrop", SolverOptions(**TIGHT))  # jit="auto"
    [lib] = _libraries(cache)
    stamp = lib.stat().st_mtime_ns
    again = make_solver(nlp, "fatrop", SolverOptions(**TIGHT))
    assert first.build_info.compiled and not first.build_info.cache_hit
    assert again.build_info.compiled and again.build_info.cache_hit
    assert again.build_info.library == str(lib) and lib.stat().st_mtime_ns == stamp
    stem = lib.stem
    assert sorted(p.name for p in cache.iterdir()) == [f"{stem}.json", f"{stem}.lock", lib.name]


def test_one_library_per_structure_whatever_the_borders(cache: Path) -> None:
    # the borders are NLP parameters: the tuner's new lengths reuse the compiled code
    setup = get_model("pendulum1")
    infos = []
    for borders in ((0.0, 0.03, 0.099), (0.0, 0.05, 0.12)):
        disc = Discretization(
            method="lgr_loc_star", borders=borders, control_period=0.011, n_nodes=2
        )
        nlp = transcribe(setup.problem, disc)
        infos.append(make_solver(nlp, "fatrop", SolverOptions(jit=True)).build_info)
    assert [i.cache_hit for i in infos] == [False, True]
    assert len(_libraries(cache)) == 1


# ---- the cache across processes, versions and damage ----------------------------------------

_CHILD = textwrap.dedent(
    """
    import json, sys
    from ocptune.mpc import SolverOptions, make_solver, transcribe
    from ocptune.mpc.models.registry import get_model
    setup = get_model("pendulum1")
    nlp = transcribe(setup.problem, setup.discretization("ms_euler"))
    print("ready", flush=True)
    sys.stdin.readline()  # both processes start building at the same moment
    solver = make_solver(nlp, "fatrop", SolverOptions(max_iter=200, tol=1e-9, jit=True))
    res = solver.solve(setup.x0, setup.reference)
    print(json.dumps({"x": res.x.tolist(), "hit": solver.build_info.cache_hit,
                      "library": solver.build_info.library, "success": res.success}))
    """
)


def test_two_processes_that_start_at_once_share_one_library(cache: Path) -> None:
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(p for p in sys.path if p)}
    procs = [
        subprocess.Popen(
            [sys.executable, "-c", _CHILD],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            env=env,
            cwd=REPO,
        )
        for _ in range(2)
    ]
    try:
        for p in procs:
            assert p.stdout is not None and p.stdout.readline().strip() == "ready"
        for p in procs:
            assert p.stdin is not None
            p.stdin.write("go\n")
            p.stdin.flush()
        outs = [p.communicate(timeout=120) for p in procs]
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
    assert [p.returncode for p in procs] == [0, 0], [err for _, err in outs]
    results = [json.loads(out.strip().splitlines()[-1]) for out, _ in outs]
    assert all(r["success"] for r in results)
    assert sorted(r["hit"] for r in results) == [False, True]  # one compiled, one waited
    [lib] = _libraries(cache)
    assert {r["library"] for r in results} == {str(lib)}
    np.testing.assert_array_equal(results[0]["x"], results[1]["x"])
    assert not [p for p in cache.iterdir() if p.name.startswith(".build-")]


def test_a_casadi_upgrade_compiles_a_new_library(
    cache: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    _, nlp = _pendulum_nlp()
    old = make_solver(nlp, "fatrop", SolverOptions(jit=True)).build_info
    monkeypatch.setattr(casadi, "__version__", "99.0.0")
    new = make_solver(nlp, "fatrop", SolverOptions(jit=True)).build_info
    assert not new.cache_hit and new.library != old.library
    assert len(_libraries(cache)) == 2
    assert json.loads(Path(new.library or "").with_suffix(".json").read_text())["casadi"] == (
        "99.0.0"
    )


@pytest.mark.parametrize("damage", ["truncated", "foreign"])
def test_a_corrupt_or_foreign_library_in_the_cache_is_rebuilt_not_loaded(
    cache: Path, damage: str
) -> None:
    setup, nlp = _pendulum_nlp()
    first = make_solver(nlp, "fatrop", SolverOptions(**TIGHT, jit=True))
    [lib] = _libraries(cache)
    good = lib.read_bytes()
    if damage == "truncated":  # e.g. a disk full during a copy
        bad = good[: len(good) // 2]
    else:  # a whole, loadable library of another NLP (IPOPT's functions of the same OCP)
        other = make_solver(nlp, "ipopt", SolverOptions(**TIGHT, jit=True)).build_info
        bad = Path(other.library or "").read_bytes()
    damaged = lib.with_name("damaged")
    damaged.write_bytes(bad)
    os.replace(damaged, lib)  # a new file: the loaded library's mapping stays intact
    again = make_solver(nlp, "fatrop", SolverOptions(**TIGHT, jit=True))
    assert again.build_info.compiled and not again.build_info.cache_hit
    assert lib.read_bytes() == good  # the same compiler and flags give the same bytes
    np.testing.assert_array_equal(
        again.solve(setup.x0, setup.reference).x, first.solve(setup.x0, setup.reference).x
    )


# ---- no compiler ----------------------------------------------------------------------------


def test_auto_without_a_compiler_runs_uncompiled_and_says_so_once(
    cache: Path,
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    caplog: pytest.LogCaptureFixture,
) -> None:
    setup, nlp = _pendulum_nlp()
    monkeypatch.setattr("ocptune.mpc.solvers._REPORTED", set())  # said before in this process?
    monkeypatch.setenv("PATH", str(tmp_path / "empty"))
    monkeypatch.delenv("CC", raising=False)
    with caplog.at_level(logging.WARNING, logger="ocptune.mpc.solvers"):
        solvers = [make_solver(nlp, "fatrop", SolverOptions(**TIGHT)) for _ in range(2)]
    for s in solvers:
        assert not s.build_info.compiled and "neither gcc nor cc" in s.build_info.note
    said = [r for r in caplog.records if "uncompiled" in r.getMessage()]
    assert len(said) == 1 and "no C compiler" in said[0].getMessage()
    assert solvers[0].solve(setup.x0, setup.reference).success
    assert not cache.exists()
    with pytest.raises(CompilationError, match=r"no C compiler.*neither gcc nor cc"):
        make_solver(nlp, "fatrop", SolverOptions(jit=True))


def test_ocptune_jit_off_turns_auto_off_but_not_true(
    cache: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    _, nlp = _pendulum_nlp()
    monkeypatch.setenv("OCPTUNE_JIT", "off")
    auto = make_solver(nlp, "fatrop", SolverOptions(**TIGHT))
    assert not auto.build_info.compiled and auto.build_info.note == "OCPTUNE_JIT=off"
    assert not cache.exists()  # nothing was generated or compiled
    assert make_solver(nlp, "fatrop", SolverOptions(jit=True, **TIGHT)).build_info.compiled


def test_auto_does_not_compile_code_beyond_its_size_limit(
    cache: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """gcc takes minutes on huge generated code (pendulum3's ms_rk4 on 29 steps: 115 MB,
    not compiled after 600 s): "auto" runs such an NLP uncompiled at once, True compiles."""
    _, nlp = _pendulum_nlp()
    monkeypatch.setattr("ocptune.mpc.solvers.AUTO_MAX_CODE_BYTES", 10_000)  # pendulum1: ~70 kB
    auto = make_solver(nlp, "fatrop", SolverOptions(**TIGHT))
    assert not auto.build_info.compiled and "MB of C" in auto.build_info.note
    assert not cache.exists() or not any(cache.glob("*.so"))
    assert make_solver(nlp, "fatrop", SolverOptions(jit=True, **TIGHT)).build_info.compiled


def test_auto_compiles_a_large_model_with_its_dynamics_as_calls(
    cache: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """pendulum3's MS on 9 steps is 3.5 MB of C inlined and 0.5 MB with the dynamics as
    calls: under a 1 MB limit "auto" compiles the calls form, which solves as the inlined
    NLP does uncompiled (pendulum1's calls form is larger than its inlined one, 89 kB
    against 67 kB: there the limit leaves the NLP uncompiled, as the test above shows)."""
    setup = get_model("pendulum3")
    disc = Discretization.uniform("ms_euler", horizon=0.1, n_intervals=9, control_period=0.1 / 9)
    nlp = transcribe(setup.problem, disc)
    monkeypatch.setattr("ocptune.mpc.solvers.AUTO_MAX_CODE_BYTES", 1_000_000)
    auto = make_solver(nlp, "fatrop", SolverOptions(**TIGHT))
    info = auto.build_info
    assert info.compiled and info.dynamics_calls and info.inlined_bytes > 1_000_000
    plain = make_solver(nlp, "fatrop", SolverOptions(**TIGHT, jit=False))
    a, b = plain.solve(setup.x0, setup.reference), auto.solve(setup.x0, setup.reference)
    assert a.success and b.success and b.iterations == a.iterations
    assert b.objective == pytest.approx(a.objective, rel=1e-9)
    np.testing.assert_allclose(b.x, a.x, rtol=0, atol=1e-8)
    assert b.structured and a.structured


def test_condensed_stages_are_not_compiled_and_jit_true_says_why(
    cache: Path, caplog: pytest.LogCaptureFixture
) -> None:
    """CasADi has no C code for the Newton rootfinder of the condensed form: "auto" runs it
    uncompiled at once (no gcc run that fails at its #error lines), True refuses."""
    setup = get_model("pendulum1")
    disc = Discretization(
        method="lgr_loc_star",
        borders=(0.0, 0.3, 0.6),
        control_period=0.011,
        n_nodes=2,
        stage_form="condensed",
    )
    nlp = transcribe(setup.problem, disc)
    with caplog.at_level(logging.WARNING, logger="ocptune.mpc.solvers"):
        solver = make_solver(nlp, "fatrop", SolverOptions(**TIGHT))
    assert not solver.build_info.compiled and "condensed" in solver.build_info.note
    assert not cache.exists()
    assert solver.solve(setup.x0, setup.reference).success
    with pytest.raises(CompilationError, match="condensed stages"):
        make_solver(nlp, "fatrop", SolverOptions(jit=True))


def test_cc_names_the_compiler(cache: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch):
    log = tmp_path / "cc.log"
    wrapper = tmp_path / "mycc"
    wrapper.write_text(f'#!/bin/sh\necho "$@" >> {log}\nexec gcc "$@"\n')
    wrapper.chmod(0o755)
    monkeypatch.setenv("CC", str(wrapper))
    _, nlp = _pendulum_nlp()
    assert make_solver(nlp, "fatrop", SolverOptions(jit=True)).build_info.compiled
    calls = log.read_text().splitlines()
    assert calls[0] == "--version" and "-O1" in calls[1].split()
    monkeypatch.setenv("CC", str(tmp_path / "nowhere-cc"))
    with pytest.raises(CompilationError, match="is not an executable"):
        make_solver(nlp, "fatrop", SolverOptions(jit=True))


# ---- the option through the layers ---------------------------------------------------------


def test_jit_values_are_checked_everywhere() -> None:
    for bad in ("yes", 1, None):
        with pytest.raises(InvalidProblemError, match=r"`jit` must be True, False or 'auto'"):
            SolverOptions(jit=bad)  # type: ignore[arg-type]
        with pytest.raises(InvalidStudySpecError, match=r"`jit` must be True, False or 'auto'"):
            StudySpec(jit=bad)  # type: ignore[arg-type]
    with pytest.raises((InvalidProblemError, InvalidScenarioError), match="`jit`"):
        ControllerConfig(jit="on")
    assert SolverOptions().jit == ControllerConfig().jit == StudySpec().jit == "auto"


def test_a_spec_stores_jit_and_an_old_one_reads_as_uncompiled() -> None:
    """A study stored before ``jit`` existed timed its baseline uncompiled: resumed, it
    must go on so, or J1 would compare compiled candidates with an uncompiled baseline."""
    spec = StudySpec()
    assert StudySpec.from_dict(json.loads(json.dumps(spec.as_dict()))).jit == "auto"
    old = {k: v for k, v in StudySpec().as_dict().items() if k != "jit"}
    assert StudySpec.from_dict(old).jit is False
    spec = StudySpec(jit=False)
    assert spec.baseline_config().jit is False


def test_a_run_and_a_trial_record_whether_the_timed_code_was_compiled(cache: Path) -> None:
    from ocptune.tuner.objective import Evaluator
    from ocptune.tuner.space import Candidate

    scenario = get_scenario("pendulum1", n_runs=1)
    for jit in (False, "auto"):
        summary = simulate(scenario, ControllerConfig(jit=jit), sim_time=0.033).summary()
        assert summary["compiled"] is (jit == "auto") and summary["jit"] == jit
    for jit in (False, "auto"):
        ev = Evaluator(StudySpec(scenarios=("pendulum1",), sim_time=0.033, jit=jit))
        attrs = ev.evaluate(Candidate(n_nodes=2, lengths=(0.05, 0.1)), ev.local_baseline()).attrs
        assert attrs["compiled"] is (jit == "auto")
        assert attrs["local_baseline_compiled"] is (jit == "auto")
        assert attrs["pendulum1"]["compiled"] is (jit == "auto")


def test_the_cli_shows_a_first_use_compile_as_one_line(
    cache: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    from ocptune.service.cli import main

    argv = ["simulate", "--scenario", "pendulum1", "--sim-time", "0.022", "--no-progress"]
    assert main(argv) == 0  # not a terminal, or --no-progress: no line
    assert capsys.readouterr().err == ""
    argv = ["solve", "--model", "pendulum1", "--method", "lgr_loc_star"]
    monkeypatch.setattr(sys.stderr, "isatty", lambda: True)  # a terminal
    assert main(argv) == 0
    err = capsys.readouterr().err
    assert (
        re_line(err) == "compiling the NLP of lgr_loc_star/fatrop (first use on this machine) ..."
    )
    assert main(argv) == 0  # from the cache: nothing to say
    assert "compiling" not in capsys.readouterr().err
    assert main([*argv, "--jit", "off", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["build"]["compiled"] is False


def re_line(err: str) -> str:
    """The progress line without its seconds (``... 0.3 s``)."""
    [line] = [x for x in err.splitlines() if x.startswith("compiling")]
    head, _, seconds = line.rpartition(" ... ")
    assert seconds.endswith(" s") and float(seconds[:-2]) > 0, line
    return head + " ..."
