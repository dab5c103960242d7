"""FmuMappedPlant on FMUs that ocptune did not write: a cart-pole exported by pythonfmu (FMI
2.0) and pythonfmu3 (FMI 3.0) in the session's set-up (tests/_cartpole.py).

The truth is an integration of the cart-pole's ODE written in this test suite (NumPy) by
scipy's DOP853 at tight tolerances, not anything of ocptune.
"""

from __future__ import annotations

import re
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from ocptune.sim.errors import FmuError, InvalidPlantError
from ocptune.sim.fmu.generic import FmuMappedPlant, describe_fmu
from tests._cartpole import FMU_INITIAL, FMU_STATES, cartpole_rhs

VERSIONS = ["2.0", "3.0"]
DT = 0.05
X0 = np.array([0.1, 0.3, -0.2, 0.5])
#: a force sequence under which the pole falls and swings round (|phi| up to 5.7 rad)
FORCES = 3.0 * np.sin(0.7 * np.arange(40)) + 1.0


def _truth(x0: np.ndarray, forces: np.ndarray, dt: float, m_pole: float = 0.1) -> np.ndarray:
    """States after each held force, scipy DOP853 at rtol 1e-12 (the reference)."""
    x = np.array(x0, dtype=float)
    out = []
    for f in forces:
        sol = solve_ivp(
            lambda _t, s, f=f: cartpole_rhs(s, f, m_pole),
            (0.0, dt),
            x,
            method="DOP853",
            rtol=1e-12,
            atol=1e-12,
        )
        x = sol.y[:, -1]
        out.append(x)
    return np.array(out)


def _plant(fmu: Path, **kw: object) -> FmuMappedPlant:
    kw.setdefault("initial_state", FMU_INITIAL)
    return FmuMappedPlant(fmu, ["force"], FMU_STATES, **kw)  # type: ignore[arg-type]


def _run(plant: FmuMappedPlant, x0: np.ndarray, forces: np.ndarray, dt: float = DT) -> np.ndarray:
    plant.reset(x0)
    return np.array([plant.step(np.array([f]), dt) for f in forces])


def _rewrite(src: Path, dest: Path, *, drop: str | None = None, xml: object = None) -> Path:
    """A copy of the FMU without the entries under ``drop`` / with its XML edited."""
    with zipfile.ZipFile(src) as zin, zipfile.ZipFile(dest, "w") as zout:
        for info in zin.infolist():
            if drop is not None and info.filename.startswith(drop):
                continue
            data = zin.read(info)
            if info.filename == "modelDescription.xml" and callable(xml):
                data = xml(data.decode()).encode()
            zout.writestr(info, data)
    return dest


@pytest.mark.parametrize("version", VERSIONS)
def test_trajectory_matches_an_independent_integration(
    cartpole_fmus: dict[str, Path], version: str
) -> None:
    """40 held forces (2 s): the FMU's RK4 at h = 1 ms (global error O(h⁴)) agrees with
    DOP853 to 1e-8 (1.2e-10 measured); against a 1 % heavier pole it is 7e-3 off, so the
    agreement is not loose. Substeps split the period without changing the result."""
    truth = _truth(X0, FORCES, DT)
    assert np.abs(truth[:, 1]).max() > 0.8  # the pole really swings
    for substeps in (1, 5):
        with _plant(cartpole_fmus[version], substeps=substeps) as plant:
            xs = _run(plant, X0, FORCES)
            assert plant.t == pytest.approx(len(FORCES) * DT, abs=1e-12)
            assert plant.info.fmi_version.startswith(version[0])
        assert np.abs(xs - truth).max() < 1e-8, (substeps, np.abs(xs - truth).max())
    heavier = _truth(X0, FORCES, DT, m_pole=0.101)
    assert np.abs(xs - heavier).max() > 1e-5


@pytest.mark.parametrize("version", VERSIONS)
def test_parameters_start_values_and_reset(cartpole_fmus: dict[str, Path], version: str) -> None:
    """Parameters reach the physics; start values are set; every reset starts a fresh
    instance from its own x0 (the same run twice is the same bit for bit)."""
    fmu = cartpole_fmus[version]
    with _plant(fmu, parameters={"m_pole": 0.2}, start={"h_max": 0.0005}) as plant:
        first = _run(plant, X0, FORCES[:10])
        again = _run(plant, X0, FORCES[:10])
        other = _run(plant, -X0, FORCES[:10])
    np.testing.assert_array_equal(first, again)
    assert np.abs(first - _truth(X0, FORCES[:10], DT, m_pole=0.2)).max() < 1e-8
    assert np.abs(other - _truth(-X0, FORCES[:10], DT, m_pole=0.2)).max() < 1e-8


@pytest.mark.parametrize("version", VERSIONS)
def test_a_failing_step_carries_the_fmus_log(cartpole_fmus: dict[str, Path], version: str) -> None:
    """The slave logs an error and fails past ``fail_after``: FmuError with the FMU's text;
    the plant refuses to step until reset, and runs again after it."""
    with _plant(cartpole_fmus[version], parameters={"fail_after": 0.12}) as plant:
        plant.reset(X0)
        plant.step(np.array([1.0]), DT)
        plant.step(np.array([1.0]), DT)
        with pytest.raises(FmuError, match=r"doStep from t=0\.1 .*the cart left its rail"):
            plant.step(np.array([1.0]), DT)
        with pytest.raises(FmuError, match="call reset"):
            plant.step(np.array([1.0]), DT)
        plant.reset(X0)
        assert np.all(np.isfinite(plant.step(np.array([1.0]), DT)))


@pytest.mark.parametrize(
    ("kw", "pattern"),
    [
        ({"inputs": ["push"]}, re.escape("no variable 'push' (its inputs: force)")),
        (
            {"outputs": ["x", "theta", "x_dot", "phi_dot"]},
            re.escape("no variable 'theta' (its outputs: x, phi, x_dot, phi_dot)"),
        ),
        (
            {"outputs": ["x", "force", "x_dot", "phi_dot"]},
            r"'force' \(Real, causality input.*cannot serve here \(its outputs: x, phi",
        ),
        ({"parameters": {"mass": 1.0}}, r"no variable 'mass' \(its parameters: x0, phi0"),
        ({"parameters": {"m_pole": "heavy"}}, "'m_pole' is a Real and takes a number"),
        ({"start": {"x": 1.0}}, "'x' .*cannot serve here"),
        ({"substeps": 0}, "substeps >= 1"),
    ],
)
def test_mapping_errors_name_the_variable(
    cartpole_fmus: dict[str, Path], kw: dict[str, object], pattern: str
) -> None:
    args = {"inputs": ["force"], "outputs": list(FMU_STATES), **kw}
    inputs, outputs = args.pop("inputs"), args.pop("outputs")
    with pytest.raises(InvalidPlantError, match=pattern):
        FmuMappedPlant(cartpole_fmus["2.0"], inputs, outputs, **args)  # type: ignore[arg-type]


def test_an_unmapped_initial_state_is_refused_at_reset(cartpole_fmus: dict[str, Path]) -> None:
    """Without the initial-state mapping the FMU starts at its own defaults (0): the reset
    says which states do not follow x0, instead of a run from the wrong state."""
    with _plant(cartpole_fmus["3.0"], initial_state=["x0", None, "v0", "w0"]) as plant:
        with pytest.raises(InvalidPlantError, match=r"phi=0 \(x0: 0\.3\).*initial-state"):
            plant.reset(X0)
        plant.reset(np.array([0.1, 0.0, -0.2, 0.5]))  # phi = 0 is its default: fine


@pytest.mark.parametrize("version", VERSIONS)
def test_no_binary_and_no_co_simulation(
    cartpole_fmus: dict[str, Path], version: str, tmp_path: Path
) -> None:
    src = cartpole_fmus[version]
    bare = _rewrite(src, tmp_path / "bare.fmu", drop="binaries/")
    describe_fmu(bare)  # the model description alone is fine
    with pytest.raises(InvalidPlantError, match="no binary for this platform"):
        _plant(bare)
    me = _rewrite(
        src,
        tmp_path / "me.fmu",
        xml=lambda s: s.replace("<CoSimulation", "<ModelExchange").replace(
            "</CoSimulation>", "</ModelExchange>"
        ),
    )
    with pytest.raises(InvalidPlantError, match="no Co-Simulation interface"):
        describe_fmu(me)
    junk = tmp_path / "junk.fmu"
    junk.write_bytes(b"not a zip")
    with pytest.raises(InvalidPlantError, match=r"cannot read junk\.fmu as an FMU"):
        describe_fmu(junk)


def test_close_frees_everything_and_is_idempotent(cartpole_fmus: dict[str, Path]) -> None:
    plant = _plant(cartpole_fmus["2.0"])
    unzipped = Path(plant._unzipdir or "")
    assert unzipped.is_dir()
    _run(plant, X0, FORCES[:3])
    plant.close()
    plant.close()
    assert not unzipped.exists()
    with pytest.raises(FmuError, match="closed"):
        plant.step(np.array([0.0]), DT)
    with _plant(cartpole_fmus["3.0"]) as p3:
        with pytest.raises(FmuError, match="reset"):
            p3.step(np.array([0.0]), DT)  # not initialised yet


def test_an_fmu_that_does_not_instantiate_says_why(tmp_path: Path) -> None:
    """A slave whose constructor fails once it runs outside the exporter (a licence check,
    say): the plant fails when built, with the FMU's own message."""
    (tmp_path / "Broken2.py").write_text(
        "from pythonfmu import Fmi2Causality, Fmi2Slave, Real\n\n\n"
        "class Broken2(Fmi2Slave):\n"
        "    def __init__(self, **kwargs):\n"
        "        super().__init__(**kwargs)\n"
        "        self.y, self.u = 0.0, 0.0\n"
        '        self.register_variable(Real("y", causality=Fmi2Causality.output))\n'
        '        self.register_variable(Real("u", causality=Fmi2Causality.input))\n'
        '        if kwargs["instance_name"] != "dummyInstance":  # the exporter\'s own call\n'
        '            raise RuntimeError("no licence for this machine")\n\n'
        "    def do_step(self, t, dt):\n"
        "        return True\n"
    )
    subprocess.run(
        [sys.executable, "-m", "pythonfmu", "build", "-f", "Broken2.py"],
        cwd=tmp_path,
        check=True,
        capture_output=True,
        timeout=120,
    )
    describe_fmu(tmp_path / "Broken2.fmu")
    with pytest.raises(
        InvalidPlantError, match=r"(?s)instantiating Broken2\.fmu failed: .*no licence"
    ):
        FmuMappedPlant(tmp_path / "Broken2.fmu", ["u"], ["y"])


# ---- a model description is bounded before it is parsed (issue 26, item 2) ---------------

#: 2,000,000 empty elements: 8 MB of XML in an 8 kB zip (fault testing's upload: 210 KiB)
_BOMB_ELEMENTS = 2_000_000


def _with_description(src: Path, dest: Path, body: bytes, *, declared: int | None = None) -> Path:
    """A copy of the FMU whose ``modelDescription.xml`` is ``body`` (its size in the zip's
    directory set to ``declared``, a lie, where given)."""
    with zipfile.ZipFile(src) as zin, zipfile.ZipFile(dest, "w", zipfile.ZIP_DEFLATED) as zout:
        for info in zin.infolist():
            if info.filename != "modelDescription.xml":
                zout.writestr(info, zin.read(info))
        zout.writestr("modelDescription.xml", body)
    if declared is not None:  # the central directory's uncompressed size, rewritten
        data = bytearray(dest.read_bytes())
        at = data.rfind(b"PK\x01\x02")
        while data[at + 46 : at + 46 + 20] != b"modelDescription.xml":
            at = data.rfind(b"PK\x01\x02", 0, at)
        data[at + 24 : at + 28] = declared.to_bytes(4, "little")
        dest.write_bytes(bytes(data))
    return dest


def _xml(inner: bytes) -> bytes:
    return (
        b'<?xml version="1.0"?><fmiModelDescription fmiVersion="2.0" modelName="m" guid="g">'
        + inner
        + b"</fmiModelDescription>"
    )


BOMBS = {
    "elements": (_xml(b"<a/>" * _BOMB_ELEMENTS), None, "holds more than 200000 elements"),
    "depth": (_xml(b"<a>" * 5000 + b"</a>" * 5000), None, "nests more than 64 levels deep"),
    "attribute": (_xml(b'<a b="' + b"x" * 100_000 + b'"/>'), None, "attribute 'b' of <a>"),
    "entities": (
        b'<?xml version="1.0"?><!DOCTYPE m [<!ENTITY a "aaaaaaaaaa"><!ENTITY b "&a;&a;&a;">]>'
        + b'<fmiModelDescription fmiVersion="2.0">&b;</fmiModelDescription>',
        None,
        "declares entities",
    ),
    "size": (
        _xml(b" " * (33 * 2**20)),
        None,
        f"is {len(_xml(b' ' * (33 * 2**20)))} bytes, more than 33554432",
    ),
    # a zip whose directory understates the size: zipfile reads no more than it declares
    "size, declared small": (_xml(b" " * (33 * 2**20)), 1000, "Bad CRC-32"),
}


@pytest.mark.parametrize("bomb", list(BOMBS))
def test_a_model_description_over_its_bounds_is_refused_before_it_is_parsed(
    cartpole_fmus: dict[str, Path], tmp_path: Path, bomb: str
) -> None:
    body, declared, words = BOMBS[bomb]
    fmu = _with_description(cartpole_fmus["2.0"], tmp_path / "bomb.fmu", body, declared=declared)
    with pytest.raises(InvalidPlantError, match=re.escape(words)) as info:
        describe_fmu(fmu)
    assert "bomb.fmu" in str(info.value) and "modelDescription.xml" in str(info.value)
    # and the real one, rewritten the same way, still reads
    with zipfile.ZipFile(cartpole_fmus["2.0"]) as z:
        real = z.read("modelDescription.xml")
    describe_fmu(_with_description(cartpole_fmus["2.0"], tmp_path / "ok.fmu", real))


def test_refusing_a_bomb_takes_little_memory(
    cartpole_fmus: dict[str, Path], tmp_path: Path
) -> None:
    """The peak memory of a process that reads the 2,000,000-element bomb: fault testing saw
    the API go from 239 MB to 1.2 GB; fmpy alone peaks at 283 MB on it."""
    fmu = _with_description(cartpole_fmus["2.0"], tmp_path / "bomb.fmu", BOMBS["elements"][0])
    code = (
        "import resource, sys\n"
        "from ocptune.sim.fmu.generic import describe_fmu\n"
        "before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss\n"
        "try:\n    describe_fmu(sys.argv[1])\nexcept ValueError as e:\n    print(e)\n"
        "print((resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - before) // 1024)\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", code, str(fmu)], capture_output=True, text=True, timeout=120
    )
    message, grown_mb = out.stdout.strip().splitlines()
    assert "more than 200000 elements" in message, out.stdout + out.stderr
    assert int(grown_mb) < 50, f"the peak grew by {grown_mb} MB reading the bomb"
