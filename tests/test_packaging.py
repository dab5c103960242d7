"""ocptune installs one import namespace, ``ocptune``, and lives beside other packages.

PyPI has packages named ``mpc`` (a differentiable MPC solver for PyTorch), ``tuner``,
``storage`` and ``service``; a wheel with those top-level modules would overwrite them or be
overwritten. The wheel is built from this checkout and installed into a fresh virtual
environment next to a foreign top-level ``mpc``.
"""

from __future__ import annotations

import ast
import os
import subprocess
import sys
import sysconfig
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PIP = (sys.executable, "-m", "pip")


@pytest.fixture(scope="module")
def wheel(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("dist")
    subprocess.run(
        [*PIP, "wheel", "--no-deps", "--no-build-isolation", "-q", "-w", str(out), str(ROOT)],
        check=True,
        capture_output=True,
        text=True,
    )
    (path,) = out.glob("ocptune-*.whl")
    return path


def test_the_wheel_holds_only_the_ocptune_namespace(wheel: Path) -> None:
    names = zipfile.ZipFile(wheel).namelist()
    tops = {name.split("/")[0] for name in names}
    dist_info = next(t for t in tops if t.endswith(".dist-info"))
    assert tops == {"ocptune", dist_info}
    assert dist_info.startswith("ocptune-")
    for module in ("mpc", "sim", "tuner", "storage", "service"):
        assert f"ocptune/{module}/__init__.py" in names
    assert "ocptune/sim/fmu/servicer.c" in names  # the FMU's C source is package data


def test_it_installs_beside_a_foreign_top_level_mpc(wheel: Path, tmp_path: Path) -> None:
    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(venv)], check=True)
    python = venv / "bin" / "python"
    site = Path(
        subprocess.run(
            [str(python), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
            check=True,
            capture_output=True,
            text=True,
        ).stdout.strip()
    )
    foreign = site / "mpc"
    foreign.mkdir(parents=True)
    (foreign / "__init__.py").write_text('WHO = "a differentiable MPC solver"\n')
    subprocess.run(
        [*PIP, "install", "--no-deps", "-q", "--target", str(site), str(wheel)],
        check=True,
        capture_output=True,
        text=True,
    )
    # third-party dependencies (casadi, optuna, ...) from this environment: a plain path
    # entry, so this environment's own .pth files (the editable install) are not processed
    (site / "deps.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")
    code = (
        "import mpc, ocptune.mpc, ocptune.sim, ocptune.tuner, ocptune.storage, "
        "ocptune.service.cli\n"
        "assert mpc.WHO == 'a differentiable MPC solver', mpc.__file__\n"
        f"assert ocptune.mpc.__file__.startswith({str(site)!r}), ocptune.mpc.__file__\n"
        "assert callable(ocptune.mpc.transcribe) and callable(ocptune.service.cli.main)\n"
        "from ocptune.sim.fmu.build import C_SOURCE\n"
        "assert C_SOURCE.is_file(), C_SOURCE\n"
    )
    # from an empty directory: `python -c` puts the working directory first on sys.path
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}  # only the venv's paths
    proc = subprocess.run(
        [str(python), "-c", code], capture_output=True, text=True, cwd=tmp_path, env=env
    )
    assert proc.returncode == 0, proc.stderr


def test_nothing_imports_the_folders_by_their_bare_names() -> None:
    # pytest puts the checkout on sys.path, so `import mpc` would work in tests and hide a
    # module that is not the installed ocptune.mpc (a monkeypatch would miss it)
    bare = {"mpc", "sim", "tuner", "storage", "service"}
    offenders = []
    for folder in (*sorted(bare), "tests", "bench"):
        for path in sorted((ROOT / folder).rglob("*.py")):
            text = path.read_text(encoding="utf-8")
            for node in ast.walk(ast.parse(text)):
                names: list[str] = []
                if isinstance(node, ast.Import):
                    names = [a.name for a in node.names]
                elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                    names = [node.module]
                elif isinstance(node, ast.Constant) and isinstance(node.value, str):
                    # dotted module paths in strings, e.g. monkeypatch.setattr("tuner.x.y", ...)
                    value = node.value
                    if "." in value and " " not in value and value.split(".")[0] in bare:
                        names = [value]
                offenders += [
                    f"{path.relative_to(ROOT)}:{node.lineno}: {n}"
                    for n in names
                    if n.split(".")[0] in bare
                ]
    assert not offenders, "\n".join(offenders)
