"""Problem packages (ocptune.sim.problems) on a cart-pole whose plant FMU a third-party
exporter built in the test set-up (pythonfmu: FMI 2.0, pythonfmu3: FMI 3.0).

Truths from outside the code under test: the closed loop on the FMU stabilises the pole and
agrees with the closed loop on the RK4 plant to a bound set by the two plants' measured
one-step difference; the terminal weight solves the continuous Riccati equation of the
linearisation derived by hand (scipy); archives are compared byte for byte; a subprocess
sees an entry point declared by a dist-info folder on its path.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import textwrap
import zipfile
from collections.abc import Callable
from pathlib import Path

import casadi as ca
import numpy as np
import pytest
import scipy.linalg

from ocptune.sim.errors import InvalidScenarioError, PackageError, UnknownScenarioError
from ocptune.sim.plant import Rk4Plant
from ocptune.sim.problems import (
    archive,
    cache_dir,
    checksum,
    install_archive,
    installed,
    load_package,
    validate_static,
)
from ocptune.sim.runner import simulate
from ocptune.sim.scenarios import (
    check_options,
    get_scenario,
    plant_info,
    scenario_names,
    scenario_options,
)
from tests._cartpole import cartpole_linearisation, cartpole_package, cartpole_rhs


@pytest.fixture(autouse=True)
def _own_cache(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """Every test installs into its own cache, never the user's."""
    monkeypatch.setenv("OCPTUNE_CACHE", str(tmp_path / "cache"))
    return tmp_path / "cache"


@pytest.fixture
def pkg_dir(tmp_path: Path, cartpole_fmus: dict[str, Path]) -> Path:
    return cartpole_package(tmp_path / "cartpole", cartpole_fmus["2.0"])


def _edit(root: Path, old: str, new: str, name: str = "ocptune.toml") -> None:
    path = root / name
    text = path.read_text()
    assert old in text, f"{old!r} not in {name}"
    path.write_text(text.replace(old, new, 1))


def _rewrite_fmu(
    path: Path, *, drop: str | None = None, xml: Callable[[str], str] | None = None
) -> None:
    data = path.read_bytes()
    tmp = path.with_suffix(".tmp")
    tmp.write_bytes(data)
    with zipfile.ZipFile(tmp) as zin, zipfile.ZipFile(path, "w") as zout:
        for info in zin.infolist():
            if drop is not None and info.filename.startswith(drop):
                continue
            body = zin.read(info)
            if xml is not None and info.filename == "modelDescription.xml":
                body = xml(body.decode()).encode()
            zout.writestr(info, body)
    tmp.unlink()


# ---- closed loop ------------------------------------------------------------------------


@pytest.mark.parametrize("version", ["2.0", "3.0"])
def test_closed_loop_on_the_fmu_stabilises_and_matches_the_model_plant(
    tmp_path: Path, cartpole_fmus: dict[str, Path], version: str
) -> None:
    """The MS baseline swings the pole up from 0.2 rad and 0.15 rad off upright to within
    0.05 of the reference in 3 s on the FMU. The RK4 plant integrates the same physics
    (written apart) at 5 ms instead of 1 ms: their one-step difference from the FMU run's
    own states and inputs, δ, bounds how far the two closed loops may drift apart, at most
    δ per step accumulated over the 60 steps (the loop is stable, so in fact far less)."""
    pkg = load_package(cartpole_package(tmp_path / "cartpole", cartpole_fmus[version]))
    assert pkg.spec.plant.fmi_version is not None
    assert pkg.spec.plant.fmi_version.startswith(version[0])
    on_fmu = simulate(pkg.scenario())
    on_rk4 = simulate(pkg.scenario(plant="rk4"))
    assert on_fmu.fallbacks == 0 and on_rk4.fallbacks == 0
    ref = pkg.spec.scenario.reference_values[0]
    for run in on_fmu.runs:
        assert abs(run.x[0, 1]) >= 0.15
        assert np.abs(run.x[-1] - ref).max() < 0.05, run.x[-1]
    # δ: one held input on each plant from the FMU run's own states
    delta = 0.0
    with pkg.plant_factory("fmu")() as fmu, Rk4Plant(pkg.model.dynamics, substeps=10) as rk4:
        for run in on_fmu.runs:
            for x, u in zip(run.x[:-1], run.u, strict=True):
                fmu.reset(x)
                rk4.reset(x)
                delta = max(delta, float(np.abs(fmu.step(u, 0.05) - rk4.step(u, 0.05)).max()))
    assert 0 < delta < 1e-6
    n_steps = on_fmu.runs[0].u.shape[0]
    for a, b in zip(on_fmu.runs, on_rk4.runs, strict=True):
        assert np.abs(a.x - b.x).max() <= n_steps * delta
    # a plant that differs (a 20 % heavier pole) still stabilises, and visibly differs
    heavy = simulate(pkg.scenario(plant_parameters={"m_pole": 0.12}))
    assert heavy.fallbacks == 0
    assert np.abs(heavy.runs[0].x[-1] - ref).max() < 0.05
    assert np.abs(heavy.runs[0].x - on_fmu.runs[0].x).max() > 1e3 * n_steps * delta


def test_lqr_terminal_weight_solves_the_riccati_equation(pkg_dir: Path) -> None:
    pkg = load_package(pkg_dir)
    A, B = cartpole_linearisation()
    Q, R = np.diag([1.0, 10.0, 0.1, 0.1]), np.array([[0.01]])  # the test package's
    P = scipy.linalg.solve_continuous_are(A, B, Q, R)
    np.testing.assert_allclose(pkg.problem.P, P, rtol=1e-8)
    residual = A.T @ P + P @ A - P @ B @ np.linalg.solve(R, B.T) @ P + Q
    assert np.abs(residual).max() < 1e-6 * np.abs(P).max()
    assert pkg.terminal is not None and pkg.problem.terminal_alpha == pytest.approx(
        pkg.terminal.alpha
    )
    assert pkg.problem.terminal_penalty == 1e3


def test_given_and_no_terminal_ingredients(pkg_dir: Path) -> None:
    text = (pkg_dir / "ocptune.toml").read_text()
    given = text.replace("[plant]", "[ocp.terminal]\nP = {theta = 50.0}\nalpha = 0.5\n\n[plant]")
    (pkg_dir / "ocptune.toml").write_text(given)
    pkg = load_package(pkg_dir)
    np.testing.assert_array_equal(pkg.problem.P, np.diag([0.0, 50.0, 0.0, 0.0]))
    assert (pkg.problem.terminal_alpha, pkg.problem.terminal_penalty) == (0.5, 1e3)
    assert pkg.terminal is None and pkg.describe()["terminal"]["kind"] == "given"
    (pkg_dir / "ocptune.toml").write_text(
        text.replace("terminal_penalty = 1e3", 'terminal = "none"').replace(
            "reference = [0.0, 0.0, 0.0, 0.0]", "reference = [0.0, 0.1, 0.0, 0.0]"
        )
    )  # no LQR: the reference need not be an equilibrium
    pkg = load_package(pkg_dir)
    assert not np.asarray(pkg.problem.P).any() and pkg.problem.terminal_alpha is None


def test_path_constraint_bounds_the_cart_speed(pkg_dir: Path) -> None:
    """g(x, u) = v saved with Function.save, -0.6 <= g <= 0.6: unconstrained the cart
    reaches 0.84 m/s; constrained it stays at 0.6 on the plant (up to the MS Euler
    prediction's error between nodes, 1e-3 measured), and the plant check measures it."""
    x = ca.SX.sym("x", 4)
    u = ca.SX.sym("u", 1)
    ca.Function("speed", [x, u], [x[2]]).save(str(pkg_dir / "speed.casadi"))
    free = simulate(load_package(pkg_dir).scenario(plant="rk4"))
    assert max(np.abs(r.x[:, 2]).max() for r in free.runs) > 0.8
    _edit(
        pkg_dir,
        "terminal_penalty = 1e3",
        'terminal_penalty = 1e3\npath = "speed.casadi"\npath_min = -0.6\npath_max = [0.6]',
    )
    pkg = load_package(pkg_dir)
    assert pkg.problem.path_constraints[0].size == 2  # v - 0.6 <= 0 and -0.6 - v <= 0
    bound = simulate(pkg.scenario(plant="rk4"))
    assert bound.fallbacks == 0
    for r in bound.runs:
        assert np.abs(r.x[:, 2]).max() < 0.6 + 0.01
        violation = r.checks["path_violation"]
        assert violation.max() < 0.01
        np.testing.assert_allclose(violation, np.abs(r.x[1:, 2]) - 0.6, atol=1e-12)


def test_csv_reference_is_linear_and_held(pkg_dir: Path) -> None:
    (pkg_dir / "ref.csv").write_text("t,x,theta,v,omega\n0,0,0,0,0\n1,0.5,0,0,0\n2,0.5,0,0,0\n")
    _edit(pkg_dir, "reference = [0.0, 0.0, 0.0, 0.0]", 'reference = "ref.csv"')
    sc = load_package(pkg_dir).scenario()
    rows = sc.reference(np.array([-1.0, 0.0, 0.25, 1.0, 1.5, 9.0]))
    np.testing.assert_allclose(rows[:, 0], [0.0, 0.0, 0.125, 0.5, 0.5, 0.5])
    assert rows.shape == (6, 4) and not rows[:, 1:].any()


# ---- names, options, lazy plant ------------------------------------------------------


def test_get_scenario_takes_paths_zips_and_installed_names(
    pkg_dir: Path, tmp_path: Path, _own_cache: Path
) -> None:
    sc = get_scenario(str(pkg_dir))
    assert sc.name == "cartpole" and sc.model.state_units == ("m", "rad", "m/s", "rad/s")
    assert scenario_options(str(pkg_dir)) == {
        "plant": "fmu",
        "duration": None,
        "plant_parameters": None,
    }
    info = plant_info(str(pkg_dir))
    assert (info.default, info.choices) == ("fmu", ("fmu", "rk4"))
    check_options(str(pkg_dir), {"plant": "rk4", "duration": 1.0})
    with pytest.raises(InvalidScenarioError, match=r"option `plant` must be a string"):
        check_options(str(pkg_dir), {"plant": 3})
    with pytest.raises(InvalidScenarioError, match="takes no option 'n_runs'"):
        get_scenario(str(pkg_dir), n_runs=2)
    with pytest.raises(InvalidScenarioError, match="'m_stick'"):
        get_scenario(str(pkg_dir), plant_parameters={"m_stick": 1.0})
    assert get_scenario(str(pkg_dir), duration=1.0).duration == 1.0

    name = install_archive(archive(pkg_dir))
    sha = name.split(":", 1)[1]
    assert name == f"package:{checksum(pkg_dir)}"
    assert installed(sha) == cache_dir() / sha and cache_dir() == _own_cache / "packages"
    assert install_archive(archive(pkg_dir)) == name  # idempotent
    from_cache = get_scenario(name, plant="rk4")
    assert from_cache.name == "cartpole"
    assert plant_info(name).default == "fmu"

    shutil.make_archive(str(tmp_path / "cp"), "zip", tmp_path, "cartpole")  # a top folder
    assert get_scenario(str(tmp_path / "cp.zip")).name == "cartpole"
    assert checksum(tmp_path / "cp.zip") == sha

    missing = "package:" + "0" * 64
    with pytest.raises(UnknownScenarioError, match="000000000000 is not in this machine's cache"):
        get_scenario(missing)
    with pytest.raises(UnknownScenarioError, match="no such problem package"):
        get_scenario(str(tmp_path / "nowhere") + "/")
    assert str(pkg_dir) not in scenario_names()


def test_a_model_plant_package_has_no_plant_option(pkg_dir: Path) -> None:
    text = (pkg_dir / "ocptune.toml").read_text()
    start, end = text.index("[plant]"), text.index("[scenario]")
    (pkg_dir / "ocptune.toml").write_text(
        text[:start] + '[plant]\nkind = "model"\nsubsteps = 20\n\n' + text[end:]
    )
    assert scenario_options(str(pkg_dir)) == {"duration": None}
    info = plant_info(str(pkg_dir))
    assert (info.default, info.choices) == ("rk4", ())
    assert simulate(get_scenario(str(pkg_dir)), sim_time=0.2).fallbacks == 0


def test_the_plant_is_lazy_and_its_errors_name_the_field(pkg_dir: Path) -> None:
    """With the FMU's binaries gone the package still checks and builds its scenario (the
    static check and the scenario never load native code); the plant fails when built."""
    _rewrite_fmu(pkg_dir / "cartpole.fmu", drop="binaries/")
    validate_static(pkg_dir)
    pkg = load_package(pkg_dir)
    pkg.scenario()
    with pytest.raises(PackageError, match=r"^cartpole/ocptune.toml: \[plant\] fmu: .*no binary"):
        pkg.check_plant()
    with pytest.raises(PackageError, match=r"\[plant\] fmu: .*no binary"):
        simulate(pkg.scenario(), sim_time=0.1)


def test_a_wrong_initial_state_mapping_is_caught_when_the_plant_starts(pkg_dir: Path) -> None:
    _edit(pkg_dir, 'theta = "phi0", ', "")
    pkg = load_package(pkg_dir)
    with pytest.raises(PackageError, match=r"\[plant\] initial_state: .*phi=0 \(x0: 0\.2\)"):
        pkg.check_plant()
    assert np.all(np.isfinite(pkg.check_plant("rk4")))


def test_two_packages_with_the_same_module_name_do_not_mix(
    tmp_path: Path, cartpole_fmus: dict[str, Path]
) -> None:
    a = cartpole_package(tmp_path / "a", cartpole_fmus["2.0"])
    b = cartpole_package(tmp_path / "b", cartpole_fmus["3.0"])
    _edit(b, "M_CART, M_POLE, LENGTH, GRAVITY = 1.0, 0.1, 0.5, 9.81",
          "M_CART, M_POLE, LENGTH, GRAVITY = 2.0, 0.1, 0.5, 9.81", "cartpole_model.py")  # fmt: skip
    path_before, modules_before = list(sys.path), set(sys.modules)
    pa, pb = load_package(a), load_package(b)
    x, u = np.array([0.1, 0.3, -0.2, 0.5]), np.array([2.0])
    fa = np.array(pa.model.dynamics(x, u)).ravel()
    fb = np.array(pb.model.dynamics(x, u)).ravel()
    np.testing.assert_allclose(fa, cartpole_rhs(x, 2.0), rtol=1e-12)
    assert np.abs(fa - fb).max() > 0.1  # b's cart is twice as heavy
    assert sys.path == path_before
    assert not [m for m in set(sys.modules) - modules_before if m.startswith("cartpole")]
    assert not (a / "__pycache__").exists()


# ---- archives and the cache -----------------------------------------------------------


def test_archive_is_canonical(pkg_dir: Path, tmp_path: Path) -> None:
    copy = tmp_path / "elsewhere" / "cartpole"
    shutil.copytree(pkg_dir, copy)
    for i, p in enumerate(sorted(copy.rglob("*"))):
        os.utime(p, (1e9 + i, 1.5e9 + 7 * i))  # other mtimes
        os.chmod(p, 0o755 if p.is_dir() else 0o600)
    (copy / "__pycache__").mkdir()
    (copy / "__pycache__" / "cartpole_model.cpython-311.pyc").write_bytes(b"junk")
    (copy / ".git").mkdir()
    (copy / ".git" / "HEAD").write_text("ref: x\n")
    one, two = archive(pkg_dir), archive(copy)
    assert one == two
    assert checksum(pkg_dir) == checksum(copy)
    with zipfile.ZipFile(pkg_dir.parent / "x.zip", "w") as zf:  # an arbitrary zip of it
        for p in sorted(pkg_dir.iterdir(), reverse=True):
            zf.write(p, p.name, compress_type=zipfile.ZIP_DEFLATED)
    assert archive(pkg_dir.parent / "x.zip") == one
    names = zipfile.ZipFile(__import__("io").BytesIO(one)).namelist()
    assert names == sorted(names) == ["cartpole.fmu", "cartpole_model.py", "ocptune.toml"]
    _edit(copy, "duration = 3.0", "duration = 3.5")
    assert checksum(copy) != checksum(pkg_dir)


def _zip(entries: dict[str, bytes], *, link: str | None = None) -> bytes:
    buf = __import__("io").BytesIO()
    with zipfile.ZipFile(buf, "w") as zf:
        for name, data in entries.items():
            zf.writestr(name, data)
        if link is not None:
            info = zipfile.ZipInfo(link)
            info.external_attr = (0o120777) << 16
            zf.writestr(info, "/etc/passwd")
    return buf.getvalue()


TOML = b'name = "x"\n'


@pytest.mark.parametrize(
    ("entries", "kw", "words"),
    [
        ({"ocptune.toml": TOML, "../x": b"evil"}, {}, "leaves the package ('..')"),
        ({"ocptune.toml": TOML, "a/../../x": b"evil"}, {}, "leaves the package"),
        ({"ocptune.toml": TOML, "/etc/x": b"evil"}, {}, "absolute path"),
        ({"ocptune.toml": TOML, "C:/x": b"evil"}, {}, "absolute path"),
        ({"model.py": b""}, {}, "no ocptune.toml"),
        ({"a/ocptune.toml": TOML, "b/x": b""}, {}, "no ocptune.toml"),
        ({"ocptune.toml": TOML, "big": b"0" * 5000}, {"max_unpacked": 4096}, "unpacks to 50"),
        ({"ocptune.toml": TOML, "big": b"0" * 5000}, {"max_bytes": 4096}, "the archive is"),
        ({"ocptune.toml": TOML, "a": b"", "b": b""}, {"max_files": 2}, "holds 3 files"),
        ({"ocptune.toml": TOML, "link": None}, {}, "symbolic link"),
    ],
)
def test_install_archive_refuses_unsafe_archives(
    entries: dict[str, bytes | None], kw: dict[str, int], words: str, _own_cache: Path
) -> None:
    link = "link" if "link" in entries else None
    data = _zip({k: v for k, v in entries.items() if v is not None}, link=link)
    with pytest.raises(PackageError) as err:
        install_archive(data, **kw)
    assert words in str(err.value)
    left = list((_own_cache / "packages").iterdir()) if (_own_cache / "packages").exists() else []
    assert left == []  # nothing unpacked stays, not even the temporary folder
    assert not (_own_cache.parent / "x").exists() and not Path("/etc/x").exists()


def test_install_refuses_a_damaged_archive(_own_cache: Path) -> None:
    """A zip whose directory understates an entry's size: refused, not a zipfile error."""
    data = bytearray(_zip({"ocptune.toml": TOML, "big": b"0" * 9000}))
    cd = data.rfind(b"PK\x01\x02")  # the central directory's entry of "big"
    assert data[cd + 46 : cd + 49] == b"big"
    data[cd + 20 : cd + 28] = (10).to_bytes(4, "little") * 2  # compressed and real size
    with pytest.raises(PackageError, match="the entry 'big' cannot be unpacked"):
        install_archive(bytes(data))
    assert list((_own_cache / "packages").iterdir()) == []


# ---- every invalid field: one clear error naming it -----------------------------------


def _sub(old: str, new: str, name: str = "ocptune.toml") -> Callable[[Path], None]:
    return lambda root: _edit(root, old, new, name)


def _write(
    name: str, text: str, then: Callable[[Path], None] | None = None
) -> Callable[[Path], None]:
    def edit(root: Path) -> None:
        (root / name).write_text(textwrap.dedent(text))
        if then is not None:
            then(root)

    return edit


def _non_cs(root: Path) -> None:
    _rewrite_fmu(
        root / "cartpole.fmu",
        xml=lambda s: s.replace("<CoSimulation", "<ModelExchange").replace(
            "</CoSimulation>", "</ModelExchange>"
        ),
    )


_CSV = 'reference = "ref.csv"'
_REF = "reference = [0.0, 0.0, 0.0, 0.0]"
_FACTORY = 'factory = "cartpole_model:make"'
_BAD_MODEL = """
import casadi as ca

def make():
    x = ca.SX.sym("x", 4)
    u = ca.SX.sym("u", 1)
    return ca.Function("f", [x, u], [ca.vertcat(x[2], x[3], ca.log(x[0] - 1), u[0])])
"""

# (id, edit, file, field, words, static): static cases also fail validate_static; the
# others pass it (it loads no model, runs no package Python) and fail load_package
CASES = [
    ("typo", _sub("Q = [", "Qx = ["), "ocptune.toml", "[ocp] Qx", "did you mean 'Q'?", True),
    ("top-typo", _sub("[scenario]", "[scenarios]"), "ocptune.toml", "scenarios",
     "did you mean 'scenario'?", True),
    ("q-length", _sub("Q = [1.0, 10.0, 0.1, 0.1]", "Q = [1.0, 10.0, 0.1]"), "ocptune.toml",
     "[ocp] Q", "must have 4 entries (x, theta, v, omega), but got 3", True),
    ("q-asym", _sub("Q = [1.0, 10.0, 0.1, 0.1]", "Q = [[1,0,0,0],[1,1,0,0],[0,0,1,0],[0,0,0,1]]"),
     "ocptune.toml", "[ocp] Q", "symmetric", True),
    ("q-name", _sub("Q = [1.0, 10.0, 0.1, 0.1]", "Q = {angle = 1.0}"), "ocptune.toml",
     "[ocp] Q.angle", "is not a name of this model", True),
    ("r-negative", _sub("R = [0.01]", "R = [-0.01]"), "ocptune.toml", "[ocp] R",
     "F are negative", True),
    ("r-zero", _sub("R = [0.01]", "R = [0.0]"), "ocptune.toml", "[ocp] R",
     "positive definite", True),
    ("nan-bound", _sub("u_max = [20.0]", "u_max = [nan]"), "ocptune.toml", "[ocp] u_max[0]",
     "NaN", True),
    ("inf-lower", _sub("u_min = [-20.0]", "u_min = [inf]"), "ocptune.toml", "[ocp] u_min[0]",
     "finite", True),
    ("bounds-crossed", _sub("u_min = [-20.0]", "u_min = [30.0]"), "ocptune.toml",
     "[ocp] u_max", "must exceed u_min", True),
    ("bound-name", _sub("x_min = {x = -2.0}", "x_min = {pos = -2.0}"), "ocptune.toml",
     "[ocp] x_min.pos", "is not a name", True),
    ("terminal", _sub("terminal_penalty = 1e3", 'terminal = "quadratic"'), "ocptune.toml",
     "[ocp] terminal", "must be 'lqr', 'none'", True),
    ("penalty-none", _sub("terminal_penalty = 1e3", 'terminal = "none"\nterminal_penalty = 1.0'),
     "ocptune.toml", "[ocp] terminal_penalty", "needs one", True),
    ("path-missing", _sub("terminal_penalty = 1e3", 'terminal_penalty = 1e3\npath = "g.casadi"\n'
     "path_max = 1.0"), "ocptune.toml", "[ocp] path", "'g.casadi': no such file", True),
    ("fmu-var", _sub('theta = "phi"', 'theta = "theta"'), "ocptune.toml", "[plant.outputs] theta",
     "the FMU has no variable 'theta' (its outputs: x, phi, x_dot, phi_dot)", True),
    ("fmu-input", _sub('F = "force"', 'F = "push"'), "ocptune.toml", "[plant.inputs] F",
     "no variable 'push' (its inputs: force)", True),
    ("fmu-unmapped", _sub('theta = "phi", ', ""), "ocptune.toml", "[plant] outputs",
     "misses theta", True),
    ("fmu-model-name", _sub('v = "x_dot"', 'speed = "x_dot"'), "ocptune.toml",
     "[plant.outputs] speed", "is not a state of the model", True),
    ("fmu-param", _sub("m_pole = 0.1", "m_stick = 0.1"), "ocptune.toml",
     "[plant.parameters] m_stick", "no variable 'm_stick' (its parameters:", True),
    ("fmu-param-type", _sub("m_pole = 0.1", 'm_pole = "heavy"'), "ocptune.toml",
     "[plant.parameters] m_pole", "takes a number", True),
    ("fmu-twice", _sub("m_pole = 0.1", "phi0 = 0.1"), "ocptune.toml", "[plant.parameters]",
     "'phi0' is set in [plant.initial_state] already", True),
    ("fmu-file", _sub('fmu = "cartpole.fmu"', 'fmu = "missing.fmu"'), "ocptune.toml",
     "[plant] fmu", "'missing.fmu': no such file", True),
    ("fmu-outside", _sub('fmu = "cartpole.fmu"', 'fmu = "../cartpole.fmu"'), "ocptune.toml",
     "[plant] fmu", "inside the package", True),
    ("fmu-non-cs", _non_cs, "ocptune.toml", "[plant] fmu", "no Co-Simulation interface", True),
    ("fmu-junk", _write("cartpole.fmu", "junk"), "ocptune.toml", "[plant] fmu",
     "cannot read cartpole.fmu as an FMU", True),
    ("plant-kind", _sub("[plant]\n", '[plant]\nkind = "simulink"\n'), "ocptune.toml",
     "[plant] kind", "must be 'fmu'", True),
    ("substeps", _sub("[plant]\n", "[plant]\nsubsteps = 0\n"), "ocptune.toml",
     "[plant] substeps", "at least 1", True),
    ("x0-length", _sub("[0.3, 0.2, 0.0, 0.0]", "[0.3, 0.2, 0.0]"), "ocptune.toml",
     "[scenario] initial_states[0]", "must have 4 entries", True),
    ("x0-outside", _sub("[0.3, 0.2, 0.0, 0.0]", "[3.0, 0.2, 0.0, 0.0]"), "ocptune.toml",
     "[scenario] initial_states[0]", "x = 3 lies outside", True),
    # fault testing: a traceback (tomllib's RecursionError), a 500 over the API
    ("toml-deep", _sub("[model]\n", "deep = " + "[" * 5000 + "]" * 5000 + "\n[model]\n"),
     "ocptune.toml", "", "nests its arrays or tables too deep", True),
    # fault testing: 100,000 names took 2.5 min (an O(n^2) duplicate check)
    ("states-too-many", _sub('states = ["x", "theta", "v", "omega"]',
     "states = [" + ", ".join(f'"s{i}"' for i in range(100_000)) + "]"), "ocptune.toml",
     "[model] states", "at most 10000 names, but got 100000", True),
    ("x0-none", _sub("initial_states = [[0.3, 0.2, 0.0, 0.0], [-0.2, -0.15, 0.0, 0.0]]",
     "initial_states = []"), "ocptune.toml", "[scenario] initial_states", "non-empty", True),
    ("ref-length", _sub(_REF, "reference = [0.0, 0.0]"), "ocptune.toml",
     "[scenario] reference", "must have 4 entries", True),
    ("ref-name", _sub(_REF, "reference = {x = 0.0, angle = 0.0}"), "ocptune.toml",
     "[scenario] reference.angle", "is not a name", True),
    ("dt", _sub("control_period = 0.05", "control_period = -0.05"), "ocptune.toml",
     "[scenario] control_period", "must be positive", True),
    ("duration", _sub("duration = 3.0", "duration = 0.01"), "ocptune.toml",
     "[scenario] duration", "at least the control period", True),
    ("intervals", _sub("baseline_intervals = 10", "baseline_intervals = 2.5"), "ocptune.toml",
     "[scenario] baseline_intervals", "must be an integer", True),
    ("required", _sub("control_period = 0.05\n", ""), "ocptune.toml",
     "[scenario] control_period", "missing (required)", True),
    ("search", _sub("length_bounds = [0.05, 1.0]", "length_bounds = [1.0, 0.05]"),
     "ocptune.toml", "[search] length_bounds", "min < max", True),
    ("schema", _sub('name = "cartpole"', 'schema = 2\nname = "cartpole"'), "ocptune.toml",
     "schema", "reads schema 1", True),
    ("toml-syntax", _sub("R = [0.01]", "R = [0.01"), "ocptune.toml", "not valid TOML", "", True),
    ("module", _sub(_FACTORY, 'factory = "nomodule:make"'), "ocptune.toml", "[model] factory",
     "no module 'nomodule'", True),
    ("function-and-factory", _sub(_FACTORY, _FACTORY + '\nfunction = "f.casadi"'),
     "ocptune.toml", "[model]", "give exactly one of `function`", True),
    ("csv-unsorted", _write("ref.csv", "t,x,theta,v,omega\n0,0,0,0,0\n1,0,0,0,0\n0.5,0,0,0,0\n",
     _sub(_REF, _CSV)), "ref.csv", "line 4", "the times must increase strictly", True),
    ("csv-no-t", _write("ref.csv", "time,x,theta,v,omega\n0,0,0,0,0\n", _sub(_REF, _CSV)),
     "ref.csv", "header", "no column 't'", True),
    ("csv-names", _write("ref.csv", "t,x,theta\n0,0,0\n", _sub(_REF, _CSV)), "ref.csv",
     "header", "misses the state columns v, omega", True),
    ("csv-value", _write("ref.csv", "t,x,theta,v,omega\n0,0,0,zero,0\n", _sub(_REF, _CSV)),
     "ref.csv", "line 2", "not a number", True),
    # full check only: the model is loaded and evaluated
    ("not-equilibrium", _sub(_REF, "reference = [0.0, 0.1, 0.0, 0.0]"), "ocptune.toml",
     "[ocp] terminal", "need an equilibrium", False),
    ("model-nan", _write("cartpole_model.py", _BAD_MODEL), "ocptune.toml", "[model] factory",
     "non-finite derivatives of v", False),
    ("model-import", _write("cartpole_model.py", "raise RuntimeError('boom')\n"),
     "ocptune.toml", "[model] factory", "importing 'cartpole_model' failed: RuntimeError: boom",
     False),
    ("model-size", _write("cartpole_model.py", "import casadi as ca\n\ndef make():\n    x = "
     "ca.SX.sym('x', 3)\n    return ca.Function('f', [x, ca.SX.sym('u')], [x])\n"),
     "ocptune.toml", "[model] factory", "must have 4 elements", False),
    ("model-type", _write("cartpole_model.py", "def make():\n    return 42\n"), "ocptune.toml",
     "[model] factory", "must return a casadi.Function, but returned int", False),
    ("function-corrupt", _write("f.casadi", "garbage", _sub(_FACTORY, 'function = "f.casadi"')),
     "ocptune.toml", "[model] function", "cannot load 'f.casadi' as a casadi.Function", False),
]  # fmt: skip


@pytest.mark.parametrize(
    ("edit", "file", "field", "words", "static"), [c[1:] for c in CASES], ids=[c[0] for c in CASES]
)
def test_each_invalid_field_gives_one_error_naming_it(
    pkg_dir: Path,
    edit: Callable[[Path], None],
    file: str,
    field: str,
    words: str,
    static: bool,
) -> None:
    edit(pkg_dir)
    if static:
        with pytest.raises(PackageError) as err:
            validate_static(pkg_dir)
    else:
        validate_static(pkg_dir)
        with pytest.raises(PackageError) as err:
            load_package(pkg_dir)
    text = str(err.value)
    assert text.startswith(f"cartpole/{file}: {field}"), text
    assert words in text, text
    assert "Traceback" not in text and "/tmp" not in text
    assert isinstance(err.value, InvalidScenarioError)  # the CLI's invalid input, exit 2
    with pytest.raises(PackageError):
        get_scenario(str(pkg_dir))


def test_the_valid_package_passes_both_checks(pkg_dir: Path) -> None:
    spec = validate_static(pkg_dir)
    assert (spec.name, spec.plant.outputs) == ("cartpole", ("x", "phi", "x_dot", "phi_dot"))
    pkg = load_package(pkg_dir)
    assert pkg.space_hint == {"length_bounds": [0.05, 1.0], "horizon_bounds": [0.25, 3.0]}
    d = pkg.describe()
    json.dumps(d)
    assert d["checksum"] == checksum(pkg_dir) and d["plant"]["fmi_version"] == "2.0"
    assert validate_static(archive(pkg_dir)).name == "cartpole"


# ---- entry points -------------------------------------------------------------------


def test_entry_points_are_seen_in_a_fresh_process(tmp_path: Path) -> None:
    site = tmp_path / "site"
    (site / "ep_demo").mkdir(parents=True)
    (site / "ep_demo" / "__init__.py").write_text(
        textwrap.dedent(
            """
            from ocptune.mpc.models.registry import get_model
            from ocptune.sim.scenarios import get_scenario

            def demo(*, duration: float = 1.0):
                return get_scenario("pendulum1", duration=duration, n_runs=1)

            def model():
                return get_model("pendulum1")

            def not_a_scenario():
                return 42
            """
        )
    )
    dist = site / "ep_demo-0.1.dist-info"
    dist.mkdir()
    (dist / "METADATA").write_text("Metadata-Version: 2.1\nName: ep-demo\nVersion: 0.1\n")
    (dist / "entry_points.txt").write_text(
        "[ocptune.scenarios]\nep_demo = ep_demo:demo\nep_broken = ep_missing:nothing\n"
        "ep_wrong = ep_demo:not_a_scenario\n\n[ocptune.models]\nep_model = ep_demo:model\n"
    )
    script = textwrap.dedent(
        """
        import json
        from ocptune.mpc.models.registry import MODELS, get_model
        from ocptune.sim.errors import InvalidScenarioError
        from ocptune.sim.scenarios import get_scenario, scenario_names, scenario_options

        out = {"names": scenario_names(), "models": list(MODELS)}
        sc = get_scenario("ep_demo", duration=0.5)
        out["demo"] = [sc.name, sc.duration, len(sc.initial_states)]
        out["options"] = scenario_options("ep_demo")
        for name in ("ep_broken", "ep_wrong"):
            try:
                get_scenario(name)
            except InvalidScenarioError as e:
                out[name] = str(e)
        out["still"] = get_scenario("pendulum1").name
        out["model"] = get_model("ep_model").name
        print(json.dumps(out))
        """
    )
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(site), env.get("PYTHONPATH", "")])
    proc = subprocess.run(
        [sys.executable, "-c", script], env=env, capture_output=True, text=True, timeout=120
    )
    assert proc.returncode == 0, proc.stderr
    out = json.loads(proc.stdout.strip().splitlines()[-1])
    assert {"pendulum1", "ep_demo", "ep_broken", "ep_wrong"} <= set(out["names"])
    assert out["names"][:5] == ["oos_tracking", "oos_hybrid", "oos_hybrid_offset", "pendulum1",
                                "pendulum3"]  # fmt: skip
    assert "ep_model" in out["models"]
    assert out["demo"] == ["pendulum1", 0.5, 1]
    assert out["options"] == {"duration": 1.0}
    assert "entry point 'ep_broken' = 'ep_missing:nothing'" in out["ep_broken"]
    assert "ep-demo 0.1" in out["ep_broken"] and "failed to load" in out["ep_broken"]
    assert "returned int, not a Scenario" in out["ep_wrong"]
    assert out["still"] == "pendulum1" and out["model"] == "pendulum1"
    assert "ep_demo" not in scenario_names()  # not on this process's path
