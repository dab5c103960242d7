"""The CLI's error contract, and the checks a command makes before it creates anything.

* bad input → one ``error:`` line on stderr, exit 2;
* an error of the environment (an FMU that does not build or load, a database that is down)
  → one ``error:`` line, exit 1, no traceback;
* a bug → its traceback, never disguised as bad input.
"""

from __future__ import annotations

import ast
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import optuna
import pytest

from ocptune.service.cli import main
from ocptune.sim.errors import FmuError
from ocptune.tuner.errors import InvalidStudySpecError
from ocptune.tuner.spec import StudySpec
from ocptune.tuner.study import load_study

ROOT = Path(__file__).resolve().parents[1]
OCPTUNE = [sys.executable, "-m", "ocptune.service"]


def run(
    *args: str, env: dict[str, str] | None = None, timeout: float = 120
) -> subprocess.CompletedProcess:
    return subprocess.run(
        [*OCPTUNE, *args],
        capture_output=True,
        text=True,
        timeout=timeout,
        env={**os.environ, **(env or {})},
    )


def one_error_line(proc: subprocess.CompletedProcess) -> str:
    lines = [line for line in proc.stderr.splitlines() if line.strip()]
    assert "Traceback" not in proc.stderr, proc.stderr
    assert len(lines) == 1 and lines[0].startswith("error: "), proc.stderr
    return lines[0]


# ---- every exception raised on purpose derives from its package's root -------------------

#: internal invariants (a failure is a bug of ours and should show its traceback)
_INVARIANTS = {
    ("sim/fmu/variables.py", "RuntimeError"),
    ("mpc/nlp.py", "RuntimeError"),
    ("mpc/_entry_points.py", "KeyError"),  # Registry.__getitem__: the Mapping protocol's
}
_BUILTINS = {"ValueError", "TypeError", "KeyError", "RuntimeError", "Exception", "OSError"}


def test_no_package_raises_a_bare_builtin_on_purpose() -> None:
    offenders = []
    for folder in ("mpc", "sim", "tuner", "storage", "service"):
        for path in sorted((ROOT / folder).rglob("*.py")):
            rel = str(path.relative_to(ROOT))
            for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
                if not isinstance(node, ast.Raise) or node.exc is None:
                    continue
                call = node.exc.func if isinstance(node.exc, ast.Call) else node.exc
                name = call.id if isinstance(call, ast.Name) else None
                if name in _BUILTINS and (rel, name) not in _INVARIANTS:
                    offenders.append(f"{rel}:{node.lineno}: raise {name}")
    assert not offenders, "\n".join(offenders)


# ---- bad input, environment, bug ----------------------------------------------------------


def test_bad_input_exits_2() -> None:
    proc = run("simulate", "--scenario", "nowhere")
    assert proc.returncode == 2
    assert "Unknown scenario 'nowhere'" in one_error_line(proc)


def test_an_fmu_that_cannot_be_built_is_an_error_of_the_environment(tmp_path: Path) -> None:
    # a fresh cache and no gcc on PATH: the servicer FMU cannot be built
    env = {"PATH": str(tmp_path), "OCPTUNE_CACHE": str(tmp_path / "cache")}
    # --jit off: without gcc jit="auto" would add its warning that the NLP runs uncompiled
    proc = run(
        "simulate", "--scenario", "oos_tracking", "--sim-time", "0.3", "--jit", "off", env=env
    )
    assert proc.returncode == 1
    assert "gcc" in one_error_line(proc)


def test_an_fmu_error_mid_run_is_an_error_of_the_environment(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    from ocptune.sim.fmu import FmuPlant

    real = FmuPlant.step
    calls = []

    def step(self, u, dt):
        calls.append(1)
        if len(calls) == 3:
            raise FmuError("fmi2DoStep failed: the solver diverged")
        return real(self, u, dt)

    monkeypatch.setattr(FmuPlant, "step", step)
    status = main(["simulate", "--scenario", "oos_tracking", "--sim-time", "0.5"])
    err = capsys.readouterr().err
    assert status == 1
    assert err.strip() == "error: fmi2DoStep failed: the solver diverged"


def test_a_database_that_is_down_is_an_error_of_the_environment() -> None:
    proc = run("worker", "--study", "s", "--storage", "postgresql://postgres@127.0.0.1:1/test")
    assert proc.returncode == 1
    one_error_line(proc)


def test_a_bug_shows_its_traceback(monkeypatch: pytest.MonkeyPatch) -> None:
    # an internal ValueError is not bad input: it must not become "error: ..." with exit 2
    from ocptune.service.cli import mpc_commands

    def broken(args):
        raise ValueError("an internal inconsistency")

    monkeypatch.setattr(mpc_commands, "_cmd_methods", broken)
    with pytest.raises(ValueError, match="internal inconsistency"):
        main(["methods"])


# ---- the rest of the contract -------------------------------------------------------------


def test_a_closed_pipe_ends_quietly() -> None:
    # `ocptune methods | head -1`: the reader is gone before the writer writes
    read, write = os.pipe()
    os.close(read)
    try:
        proc = subprocess.run(
            [*OCPTUNE, "methods"], stdout=write, stderr=subprocess.PIPE, text=True, timeout=60
        )
    finally:
        os.close(write)
    assert proc.returncode == 141
    assert proc.stderr == ""


@pytest.mark.parametrize(
    "args",
    [
        ["tune", "--study", ""],
        ["worker", "--study", "", "--storage", "sqlite:///x.db"],
        ["simulate", "--scenario", "pendulum1", "--plot", ""],
        ["simulate", "--scenario", "pendulum1", "--save", ""],
        ["report", "--study", "s", "--storage", "sqlite:///x.db", "--out", ""],
        ["plant", "export", ""],
    ],
    ids=lambda a: " ".join(a[:2]),
)
def test_empty_names_and_paths_are_refused(
    args: list[str], capsys: pytest.CaptureFixture[str], tmp_path: Path, monkeypatch
) -> None:
    monkeypatch.chdir(tmp_path)
    assert main(args) == 2
    assert "must not be empty" in capsys.readouterr().err
    assert list(tmp_path.iterdir()) == []  # nothing created


@pytest.mark.parametrize("flag", ["--plot", "--save"])
def test_output_paths_are_checked_before_the_run(flag: str) -> None:
    # /proc takes no new files (not even for root): refused before a single solve
    target = "/proc/ocptune-out" if flag == "--plot" else "/proc/ocptune-out.npz"
    proc = run("simulate", "--scenario", "pendulum3", flag, target)  # 3 runs of 2 s otherwise
    assert proc.returncode == 2
    assert f"`{flag}`" in one_error_line(proc)
    # before the run: no closed loop reported (a run prints its table on stdout), counted
    # rather than timed (a wall-clock limit is what a loaded machine misses)
    assert proc.stdout == ""


# ---- check before creating ----------------------------------------------------------------


def _studies(db: Path) -> list[str]:
    if not db.exists():
        return []
    return [s.study_name for s in optuna.get_all_study_summaries(f"sqlite:///{db}")]


def test_a_sim_time_shorter_than_two_periods_is_refused_and_leaves_no_study(
    tmp_path: Path,
) -> None:
    db = tmp_path / "s.db"
    proc = run(
        "tune",
        "--study",
        "short",
        "--storage",
        f"sqlite:///{db}",
        "--scenarios",
        "oos_tracking",
        "--plant",
        "rk4",
        "--sim-time",
        "0.15",
        "--trials",
        "2",
        "--artifacts",
        str(tmp_path / "a"),
    )
    assert proc.returncode == 2
    assert "sim_time >= 2 control periods" in one_error_line(proc)
    assert _studies(db) == []


def test_a_failed_baseline_leaves_no_study(tmp_path: Path) -> None:
    # no gcc: the FMU plant of the baseline cannot start once the study exists
    db = tmp_path / "s.db"
    env = {"PATH": str(tmp_path), "OCPTUNE_CACHE": str(tmp_path / "cache")}
    proc = run(
        "tune",
        "--study",
        "nofmu",
        "--storage",
        f"sqlite:///{db}",
        "--scenarios",
        "oos_tracking",
        "--sim-time",
        "0.3",
        "--trials",
        "2",
        "--artifacts",
        str(tmp_path / "a"),
        "--jit",  # without gcc jit="auto" would add its warning that NLPs run uncompiled
        "off",
        env=env,
    )
    assert proc.returncode == 1
    one_error_line(proc)
    assert _studies(db) == []


def test_seeds_are_checked_and_every_valid_seed_gives_workers_a_sampler() -> None:
    with pytest.raises(InvalidStudySpecError, match="0 <= seed <= 2\\*\\*32 - 1"):
        StudySpec(seed=2**32)
    with pytest.raises(InvalidStudySpecError, match="0 <= seed"):
        StudySpec(seed=-1)
    # the largest seed plus a worker's offset must still seed TPE
    spec = StudySpec(scenarios=("pendulum1",), seed=2**32 - 1)
    storage = optuna.storages.InMemoryStorage()
    study = optuna.create_study(storage=storage, study_name="s", directions=["minimize"] * 2)
    study.set_user_attr("ocptune_spec", spec.as_dict())
    loaded = load_study("s", storage, worker_seed=4_194_304)  # the largest Linux pid
    loaded.sampler.reseed_rng()


def test_an_unwritable_artifact_directory_fails_before_anything_is_created(
    tmp_path: Path,
) -> None:
    db = tmp_path / "s.db"
    proc = run(
        "tune",
        "--study",
        "art",
        "--storage",
        f"sqlite:///{db}",
        "--scenarios",
        "pendulum1",
        "--sim-time",
        "0.2",
        "--trials",
        "2",
        "--artifacts",
        "/proc/ocptune-artifacts",
    )
    assert proc.returncode != 0
    assert "artifact directory" in one_error_line(proc)
    assert not db.exists()


def test_an_interval_count_without_bound_is_refused_at_once() -> None:
    # enumerating 10^9 interval counts would hang: run()'s 120 s guard tells that from a
    # refusal (a `< 15 s` bound failed once at 15.6 s on a loaded machine)
    proc = run("tune", "--study", "x", "--intervals", "1,1000000000")
    assert proc.returncode == 2
    assert "intervals" in one_error_line(proc)


@pytest.mark.parametrize(
    ("variable", "value", "words"),
    [
        ("OCPTUNE_MAX_BODY_BYTES", "abc", "valid integer"),
        ("OCPTUNE_MAX_BODY_BYTES", "-1", "greater than or equal to 1024"),
        ("OCPTUNE_PROTECT_READS", "maybe", "valid boolean"),
        ("OCPTUNE_API_TOKEN", "   ", "white space"),
    ],
)
def test_a_bad_api_setting_is_one_line_naming_its_variable(
    variable: str, value: str, words: str
) -> None:
    """Fault testing: a pydantic traceback and exit 1; a blank token made `serve` listen
    although no request could match it (issue 26, items 11 and 15)."""
    proc = run("serve", "--port", "0", env={variable: value})
    assert proc.returncode == 2, (proc.returncode, proc.stderr)
    line = one_error_line(proc)
    assert f"`{variable}`" in line and words in line, line


@pytest.mark.parametrize("delay", [0.8, 1.2, 1.6, 3.0])
def test_ctrl_c_at_any_moment_is_one_line_and_exit_130(delay: float) -> None:
    """Fault testing: Ctrl-C in the first ~2 s of a command (its imports) printed a
    KeyboardInterrupt traceback, exit 1 (issue 26, item 12). Whatever the command is doing
    when the signal comes (importing, building, solving), the answer is the same. Not
    before 0.8 s: a signal before the interpreter runs ocptune's code (its start, slow on a
    loaded machine) is CPython's to handle."""
    proc = subprocess.Popen(
        [*OCPTUNE, "simulate", "--scenario", "pendulum3", "--sim-time", "30"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    time.sleep(delay)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=120)
    # -SIGINT: CPython ends itself by the signal when the interrupt fell in code a C
    # extension's import ran (its _Py_UnhandledKeyboardInterrupt), though the command
    # handled it; a shell reports 130 for both (seen at 0.9 s, SciPy's HiGHS import)
    assert proc.returncode in (130, -signal.SIGINT), (proc.returncode, err)
    assert "Traceback" not in err, err
    assert err.strip().splitlines()[-1] == "interrupted (SIGINT)", err


@pytest.mark.parametrize(
    ("argv", "words"),
    [
        (["solve", "--model", "pendulum1", "--method", "lgr", "--nodes", "100000000"],
         "`1 <= n_nodes <= 1000`"),
        (["simulate", "--scenario", "pendulum1", "--max-iter", "2147483648", "--sim-time", "0.1"],
         "`1 <= max_iter <= 100000`"),
        (["survey", "--scenario", "pendulum1", "--sim-time", "inf", "--out", "survey-out"],
         "finite number > 0"),
    ],
    ids=["nodes", "max-iter", "survey-sim-time"],
)  # fmt: skip
def test_huge_values_are_refused_where_they_are_parsed(argv: list[str], words: str) -> None:
    """Fault testing (issue 26, item 10): 10^8 nodes was a MemoryError traceback; 2^31
    solver iterations made every solve fail and `simulate` exit 0."""
    proc = run(*argv)
    assert proc.returncode == 2, (proc.returncode, proc.stderr[-2000:])
    assert words in one_error_line(proc)


@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM])
def test_serve_exits_as_its_help_says_on_a_signal(signum: int, tmp_path: Path) -> None:
    """`serve --help` said exit 0 on a signal; 130 and 143 were seen (issue 26, item 15)."""
    helped = run("serve", "--help").stdout
    assert "130, 143 stopped by SIGINT (Ctrl-C), SIGTERM" in " ".join(helped.split())
    proc = subprocess.Popen(
        [*OCPTUNE, "serve", "--port", "0", "--storage", f"sqlite:///{tmp_path / 's.db'}"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    assert proc.stdout is not None
    assert "ocptune API on http://" in proc.stdout.readline()  # it listens
    proc.send_signal(signum)
    proc.communicate(timeout=60)
    # uvicorn re-raises the signal once it has shut down: the process ends by it (-signum
    # here) or by the exit status 128 + signum, which a shell shows alike
    assert proc.returncode in (128 + signum, -signum), proc.returncode


def test_a_storage_out_of_reach_exits_as_the_help_says() -> None:
    """`worker --help` put a storage that stays unreachable under exit 2; it is an error of
    the environment, exit 1, as the CLI's contract says (issue 26, item 15)."""
    assert "the storage is out of reach" in " ".join(run("worker", "--help").stdout.split())
    refused = "postgresql://postgres@127.0.0.1:1/test"  # nothing listens on port 1
    proc = run("worker", "--study", "s", "--storage", refused, "--storage-retry", "0")
    assert proc.returncode == 1, proc.stderr
    assert "Connection refused" in one_error_line(proc)


def test_artifacts_naming_a_file_is_bad_input_as_a_reports_out_is(tmp_path: Path) -> None:
    """`tune --artifacts FILE` exited 1 where `report --out FILE` exits 2 (issue 26, item
    15): a path that names a file is the user's to change, not the environment's."""
    file = tmp_path / "afile"
    file.write_text("")
    db = tmp_path / "s.db"
    for artifacts in (file, file / "sub"):
        proc = run("tune", "--study", "s", "--storage", f"sqlite:///{db}", "--scenarios",
                   "pendulum1", "--sim-time", "0.2", "--trials", "1",
                   "--artifacts", str(artifacts))  # fmt: skip
        assert proc.returncode == 2, proc.stderr
        assert f"{str(file)!r} is a file" in one_error_line(proc)
        assert not db.exists()
