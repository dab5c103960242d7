"""The servicer FMU: FMI validity, CS vs ME, agreement with the prediction model, analytic CW
motion, actuators, restarts, concurrent builds and clean failure."""

from __future__ import annotations

import multiprocessing
import pathlib
import re
import shutil
import tempfile
import zipfile

import fmpy
import numpy as np
import pytest
from fmpy.fmi1 import FMICallException
from fmpy.fmi2 import FMU2Slave
from fmpy.validation import validate_fmu

from ocptune.mpc.models import spacecraft
from ocptune.sim.errors import FmuBuildError, FmuError, InvalidPlantError
from ocptune.sim.fmu import FmuPlant, build_servicer_fmu, export_servicer_fmu, servicer_sources
from ocptune.sim.fmu import build as fmu_build
from ocptune.sim.plant import Plant, Rk4Plant

STATE = ("p_x", "p_y", "p_z", "q_w", "q_x", "q_y", "q_z", "v_x", "v_y", "v_z", "w_x", "w_y", "w_z")
INPUTS = ("f_cmd_x", "f_cmd_y", "f_cmd_z", "tau_cmd_x", "tau_cmd_y", "tau_cmd_z")
BLOCKS = {"p": slice(0, 3), "q": slice(3, 7), "v": slice(7, 10), "w": slice(10, 13)}
N_DEFAULT = 0.0011
DT, T_END, SEGMENT = 0.1, 20.0, 2.0
# The prediction model with everything the FMU adds switched off.
IDEAL = {"mass_mismatch": 0.0, "inertia_mismatch": 0.0, "orbital": False, "lag": False}


@pytest.fixture(scope="session")
def fmu_path(tmp_path_factory: pytest.TempPathFactory) -> pathlib.Path:
    return build_servicer_fmu(tmp_path_factory.mktemp("fmu-cache"))


def x0_default() -> np.ndarray:
    q = np.array([0.9, 0.1, -0.2, 0.3])
    return np.concatenate(
        [[10.0, -5.0, 2.0], q / np.linalg.norm(q), [0.1, -0.05, 0.02], [0.02, -0.01, 0.03]]
    )


def input_segments(scale_f: float, scale_tau: float, seed: int = 0) -> np.ndarray:
    """Piecewise-constant commands, one row (6,) per 2 s segment over 20 s."""
    rng = np.random.default_rng(seed)
    n = round(T_END / SEGMENT)
    return np.hstack(
        [rng.uniform(-scale_f, scale_f, (n, 3)), rng.uniform(-scale_tau, scale_tau, (n, 3))]
    )


def command(segments: np.ndarray, k: int) -> np.ndarray:
    """The command held over control step k (times k*DT .. (k+1)*DT)."""
    return segments[int(k * DT / SEGMENT + 1e-9)]


def run(plant, x0: np.ndarray, segments: np.ndarray) -> np.ndarray:
    """States at t = 0, DT, ..., T_END, shape (201, 13)."""
    plant.reset(x0)
    xs = [plant.state()]
    for k in range(round(T_END / DT)):
        xs.append(plant.step(command(segments, k), DT))
    return np.array(xs)


def block_errors(a: np.ndarray, b: np.ndarray) -> dict[str, float]:
    """max |a - b| / max(1, max |b|) per state block."""
    return {
        name: float(np.abs(a[:, s] - b[:, s]).max() / max(1.0, np.abs(b[:, s]).max()))
        for name, s in BLOCKS.items()
    }


# ----------------------------------------------------------------------------- FMI validity


def test_fmu_validates(fmu_path: pathlib.Path) -> None:
    assert validate_fmu(str(fmu_path)) == []
    with zipfile.ZipFile(fmu_path) as zf:
        names = set(zf.namelist())
    assert names == {
        "modelDescription.xml",
        f"binaries/{fmpy.platform}/servicer.so",
        "sources/servicer.c",
        "sources/servicer_vr.h",
    }


def test_header_and_model_description_share_value_references(fmu_path: pathlib.Path) -> None:
    sources = servicer_sources()
    md = fmpy.read_model_description(str(fmu_path))
    assert md.guid == sources.guid
    assert f'#define SERVICER_GUID "{sources.guid}"' in sources.header
    pattern = r"#define VR_\w+ (\d+) /\* (\S+)"
    defines = {name: int(vr) for vr, name in re.findall(pattern, sources.header)}
    assert defines == {v.name: v.valueReference for v in md.modelVariables}
    assert md.numberOfContinuousStates == 19
    assert [d.variable.name for d in md.derivatives][:13] == [f"der({n})" for n in STATE]


# ----------------------------------------------------------------------------- agreement


def test_co_simulation_agrees_with_model_exchange(fmu_path: pathlib.Path) -> None:
    """Default physics (CW, lag, mismatch, saturation hit): CS RK4 vs ME with CVode."""
    x0 = x0_default()
    segments = input_segments(14.0, 1.3)  # beyond f_max = 10 N and tau_max = 1 N m
    with FmuPlant(fmu_path) as plant:
        cs = run(plant, x0, segments)

    times = np.arange(len(segments) + 1) * SEGMENT
    rows = []
    for i, u in enumerate(segments):  # duplicate time points make the steps exact
        rows += [(times[i], *u), (times[i + 1], *u)]
    table = np.array(rows, dtype=[("time", float)] + [(n, float) for n in INPUTS])
    start = dict(zip([f"{n[0]}0_{n[2]}" for n in STATE], x0.tolist(), strict=True))
    result = fmpy.simulate_fmu(
        str(fmu_path),
        fmi_type="ModelExchange",
        solver="CVode",
        relative_tolerance=1e-10,
        stop_time=T_END,
        output_interval=DT,
        record_events=False,
        start_values=start,
        input=table,
        output=list(STATE),
    )
    assert np.allclose(result["time"], np.arange(len(cs)) * DT)
    me = np.column_stack([result[n] for n in STATE])
    errors = block_errors(cs, me)
    assert max(errors.values()) < 1e-6, errors


@pytest.mark.parametrize(
    "no_lag", [{"lag": False}, {"lag": True, "T_lag": 0.0}], ids=["lag_off", "T_lag_0"]
)
def test_ideal_fmu_equals_prediction_model(fmu_path: pathlib.Path, no_lag: dict) -> None:
    """Mismatch 0, orbital and lag off: the FMU is the mpc spacecraft model (RK4, same h)."""
    x0 = x0_default()
    segments = input_segments(8.0, 0.8)  # within the saturation limits
    with FmuPlant(fmu_path, parameters={**IDEAL, **no_lag}) as plant:
        fmu = run(plant, x0, segments)
    with Rk4Plant(spacecraft().dynamics, substeps=100, normalize=slice(3, 7)) as model:
        ref = run(model, x0, segments)
    errors = block_errors(fmu, ref)
    assert max(errors.values()) < 1e-9, errors


def cw_solution(x0: np.ndarray, n: float, t: np.ndarray) -> np.ndarray:
    """Closed-form Clohessy-Wiltshire solution, rows (x, y, z, vx, vy, vz) at times t."""
    x, y, z, vx, vy, vz = x0
    c, s = np.cos(n * t), np.sin(n * t)
    return np.column_stack(
        [
            (4 - 3 * c) * x + s / n * vx + 2 / n * (1 - c) * vy,
            6 * (s - n * t) * x + y - 2 / n * (1 - c) * vx + (4 * s - 3 * n * t) / n * vy,
            z * c + vz / n * s,
            3 * n * s * x + c * vx + 2 * s * vy,
            -6 * n * (1 - c) * x - 2 * s * vx + (4 * c - 3) * vy,
            -z * n * s + vz * c,
        ]
    )


def test_cw_free_drift_matches_analytic_solution(fmu_path: pathlib.Path) -> None:
    """vy0 = -2 n x0 cancels the along-track drift: a closed 2:1 ellipse, plus z oscillation."""
    n, x_0 = N_DEFAULT, 100.0
    rel0 = np.array([x_0, 0.0, 5.0, 0.05, -2 * n * x_0, 0.01])
    x0 = np.zeros(13)
    x0[0:3], x0[3], x0[7:10] = rel0[:3], 1.0, rel0[3:]
    period = 2 * np.pi / n  # 5712 s
    dt, n_steps = period / 500, 600  # step 500 is exactly one orbit
    with FmuPlant(fmu_path, parameters={"cs_step": 0.5, "lag": False}) as plant:
        plant.reset(x0)
        xs = np.array([plant.state()] + [plant.step(np.zeros(6), dt) for _ in range(n_steps)])
    exact = cw_solution(rel0, n, np.arange(n_steps + 1) * dt)
    assert np.abs(xs[:, 0:3] - exact[:, 0:3]).max() < 1e-6  # m, amplitudes ~ 100 m
    assert np.abs(xs[:, 7:10] - exact[:, 3:6]).max() < 1e-9  # m/s
    # closed orbit: back at the start after one period (no along-track drift)
    np.testing.assert_allclose(xs[500, [0, 1, 2, 7, 8, 9]], rel0, rtol=0, atol=1e-6)
    np.testing.assert_array_equal(xs[:, 3:7], np.tile([1.0, 0, 0, 0], (n_steps + 1, 1)))


# ----------------------------------------------------------------------------- actuators


def test_saturation_without_lag(fmu_path: pathlib.Path) -> None:
    with FmuPlant(fmu_path, parameters={"lag": False}) as plant:
        plant.reset(x0_default())
        plant.step(np.array([25.0, -25.0, 3.0, 3.0, -3.0, 0.5]), 0.1)
        np.testing.assert_array_equal(plant.applied_input(), [10.0, -10.0, 3.0, 1.0, -1.0, 0.5])


def test_lag_reaches_one_minus_inverse_e_after_one_time_constant(
    fmu_path: pathlib.Path,
) -> None:
    T = 0.05
    u = np.array([5.0, 20.0, -3.0, 0.4, -2.0, 0.0])  # y force and y torque saturate
    u_sat = np.clip(u, [-10, -10, -10, -1, -1, -1], [10, 10, 10, 1, 1, 1])
    with FmuPlant(fmu_path, parameters={"T_lag": T}) as plant:
        plant.reset(x0_default())
        np.testing.assert_array_equal(plant.applied_input(), np.zeros(6))  # at rest
        plant.step(u, T)
        np.testing.assert_allclose(plant.applied_input(), (1 - np.exp(-1)) * u_sat, rtol=1e-9)
        plant.step(u, 20 * T)
        np.testing.assert_allclose(plant.applied_input(), u_sat, rtol=1e-8)


# ----------------------------------------------------------------------------- restarts


def test_reset_is_deterministic_and_reuses_the_instance(
    fmu_path: pathlib.Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    calls = {"instantiate": 0, "reset": 0}
    for name in calls:
        original = getattr(FMU2Slave, name)

        def spy(self, *args, _original=original, _name=name, **kwargs):
            calls[_name] += 1
            return _original(self, *args, **kwargs)

        monkeypatch.setattr(FMU2Slave, name, spy)

    segments = input_segments(14.0, 1.3, seed=1)
    with FmuPlant(fmu_path) as plant:
        assert isinstance(plant, Plant)
        first = run(plant, x0_default(), segments)
        other = run(plant, np.r_[np.ones(3), 1.0, np.zeros(9)], segments)  # another run between
        second = run(plant, x0_default(), segments)
    assert plant.parameters["lag"] is True and plant.parameters["mass_mismatch"] == 0.03
    np.testing.assert_array_equal(first, second)  # bit-identical
    assert not np.array_equal(first, other)
    assert calls == {"instantiate": 1, "reset": 3}


def test_fmu_state_get_set_and_serialize(fmu_path: pathlib.Path) -> None:
    md = fmpy.read_model_description(str(fmu_path))
    vrs = {v.name: v.valueReference for v in md.modelVariables}
    unzipdir = fmpy.extract(str(fmu_path))
    fmu = FMU2Slave(guid=md.guid, unzipDirectory=unzipdir, modelIdentifier="servicer")
    try:
        fmu.instantiate()
        fmu.setReal([vrs["w0_x"], vrs["v0_y"]], [0.1, 0.2])
        fmu.setupExperiment(startTime=0.0)
        fmu.enterInitializationMode()
        fmu.exitInitializationMode()
        fmu.setReal([vrs["f_cmd_x"], vrs["tau_cmd_z"]], [3.0, 0.2])
        fmu.doStep(0.0, 1.0)
        saved = fmu.getFMUstate()
        fmu.doStep(1.0, 1.0)
        expected = fmu.getReal([vrs[n] for n in STATE])
        for state in (saved, fmu.deSerializeFMUstate(fmu.serializeFMUstate(saved))):
            fmu.setFMUstate(state)
            fmu.doStep(1.0, 1.0)
            assert fmu.getReal([vrs[n] for n in STATE]) == expected
            fmu.freeFMUstate(state)
        # refused calls return fmi2Error and leave the instance usable
        for refused in (
            lambda: fmu.getReal([9999]),
            lambda: fmu.setReal([vrs["p_x"]], [1.0]),  # calculated: set p0_x instead
            lambda: fmu.setReal([vrs["mass"]], [100.0]),  # fixed, after initialisation
            lambda: fmu.setBoolean([vrs["orbital"]], [False]),
            lambda: fmu.getInteger([0]),
            lambda: fmu.doStep(2.0, -1.0),
        ):
            with pytest.raises(FMICallException):
                refused()
        fmu.doStep(2.0, 1.0)
    finally:
        fmu.freeInstance()
        shutil.rmtree(unzipdir, ignore_errors=True)


# ----------------------------------------------------------------------------- builds


def _build_worker(cache_dir: str, barrier, queue) -> None:
    barrier.wait()
    queue.put(str(build_servicer_fmu(cache_dir)))


def test_concurrent_builds_leave_one_valid_fmu(tmp_path: pathlib.Path) -> None:
    cache = tmp_path / "cache"
    ctx = multiprocessing.get_context("spawn")
    barrier, queue = ctx.Barrier(2), ctx.Queue()
    workers = [ctx.Process(target=_build_worker, args=(str(cache), barrier, queue)) for _ in "ab"]
    for w in workers:
        w.start()
    for w in workers:
        w.join(timeout=120)
    assert [w.exitcode for w in workers] == [0, 0]
    paths = {queue.get(timeout=5) for _ in workers}
    fmus = sorted(cache.glob("*.fmu"))
    assert len(fmus) == 1
    assert paths == {str(fmus[0])}
    assert validate_fmu(str(fmus[0])) == []
    assert sorted(p.name for p in cache.iterdir()) == sorted([fmus[0].name, ".build.lock"])


def test_cached_fmu_is_returned_without_rebuilding(
    fmu_path: pathlib.Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    def no_build(*args, **kwargs):
        raise AssertionError("rebuilt although cached")

    monkeypatch.setattr(fmu_build, "_build", no_build)
    assert build_servicer_fmu(fmu_path.parent) == fmu_path


def test_missing_gcc_is_a_clear_build_error(
    tmp_path: pathlib.Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(fmu_build.shutil, "which", lambda name: None)
    with pytest.raises(FmuBuildError, match="`gcc`"):
        build_servicer_fmu(tmp_path)
    assert [p.name for p in tmp_path.iterdir()] == [".build.lock"]  # no temp dirs left


def test_export_copies_the_fmu(fmu_path: pathlib.Path, tmp_path: pathlib.Path) -> None:
    out = export_servicer_fmu(tmp_path, cache_dir=fmu_path.parent)
    assert out == tmp_path / "servicer.fmu"
    assert out.read_bytes() == fmu_path.read_bytes()


# ----------------------------------------------------------------------------- failure


@pytest.mark.parametrize(
    ("parameters", "message"),
    [
        ({"mas": 150.0}, r"unknown FMU parameter\(s\) \['mas'\]; valid parameters are .*'mass'"),
        ({"mass": -1.0}, r"`mass > 0` \[kg\] must hold, but got mass=-1"),
        ({"T_lag": -0.1}, r"`T_lag >= 0` \[s\] must hold"),
        ({"cs_step": 0.0}, r"`cs_step > 0` \[s\] must hold"),
        ({"mass_mismatch": float("nan")}, r"`mass_mismatch` must be finite"),
        ({"orbital": 0.5}, r"`orbital` is a switch"),
        ({"cs_step": 0.1}, r"`cs_step <= T_lag` must hold"),
    ],
)
def test_invalid_parameters_are_refused(
    fmu_path: pathlib.Path,
    parameters: dict,
    message: str,
    monkeypatch: pytest.MonkeyPatch,
    tmp_path: pathlib.Path,
) -> None:
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))
    with pytest.raises(InvalidPlantError, match=message):
        FmuPlant(fmu_path, parameters=parameters)
    assert list(tmp_path.iterdir()) == []  # the extracted FMU is removed


def test_failed_step_frees_everything_and_close_is_idempotent(
    fmu_path: pathlib.Path, monkeypatch: pytest.MonkeyPatch, tmp_path: pathlib.Path
) -> None:
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))
    frees = []
    original = FMU2Slave.freeInstance
    monkeypatch.setattr(FMU2Slave, "freeInstance", lambda self: (frees.append(1), original(self)))

    with pytest.raises(FmuError, match=r"`f_cmd_x` must be finite"):
        with FmuPlant(fmu_path) as plant:
            plant.reset(x0_default())
            assert len(list(tmp_path.iterdir())) == 1  # the extracted FMU
            plant.step(np.array([np.nan, 0, 0, 0, 0, 0]), 0.1)
    assert frees == [1]
    assert list(tmp_path.iterdir()) == []
    plant.close()
    assert frees == [1]
    with pytest.raises(FmuError, match="closed"):
        plant.state()


def test_reset_recovers_after_a_failed_step(fmu_path: pathlib.Path) -> None:
    with FmuPlant(fmu_path) as plant:
        plant.reset(x0_default())
        with pytest.raises(FmuError, match="must be finite"):
            plant.step(np.array([0, 0, 0, np.inf, 0, 0]), 0.1)
        with pytest.raises(FmuError, match="call reset"):
            plant.step(np.zeros(6), 0.1)
        plant.reset(x0_default())
        assert np.all(np.isfinite(plant.step(np.zeros(6), 0.1)))
        with pytest.raises(InvalidPlantError, match="shape"):
            plant.step(np.zeros(5), 0.1)
        with pytest.raises(InvalidPlantError, match="non-zero"):
            plant.reset(np.zeros(13))


def _fmi_unit(unit: str | None) -> str:
    """A model's display unit in FMI's spelling: ``N·m`` is ``N.m``, ``-`` no unit."""
    return "" if unit in (None, "", "-") else unit.replace("·", ".")


def test_the_models_units_are_the_fmus(fmu_path: pathlib.Path) -> None:
    """Axis labels read the model's units: they must be those the FMU declares for the
    variables the plant connects to each state and input (modelDescription.xml)."""
    from ocptune.sim.scenarios import get_scenario

    md = fmpy.read_model_description(str(fmu_path))
    declared = {v.name: v.unit or "" for v in md.modelVariables}
    applied = tuple(name.replace("_cmd_", "_act_") for name in INPUTS)
    for name in ("oos_tracking", "oos_hybrid"):
        model = get_scenario(name, plant="rk4").model
        assert len(model.state_units) == len(STATE) and len(model.input_units) == len(INPUTS)
        for names, units in ((STATE, model.state_units), (INPUTS, model.input_units)):
            assert [declared[n] for n in names] == [_fmi_unit(u) for u in units], name
        assert [declared[n] for n in applied] == [_fmi_unit(u) for u in model.input_units]
    # the spelling is not vacuous: the FMU declares units, and N.m among them
    assert declared["p_x"] == "m" and declared["tau_cmd_x"] == "N.m" and declared["q_w"] == ""
