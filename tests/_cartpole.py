"""The cart-pole of the problem-package tests: FMUs from third-party exporters, its package.

The cart-pole is README's worked example, ``examples/cartpole/`` (one copy for both, so the
example cannot drift from what the tests check). ``build_cartpole_fmus`` exports its
``CartPole2.py`` with ``pythonfmu`` (FMI 2.0 Co-Simulation) and ``CartPole3.py`` with
``pythonfmu3`` (FMI 3.0), each in a subprocess, as a user would on the command line; the
conftest's session fixture ``cartpole_fmus`` calls it once per test session.
``cartpole_package`` copies the package's own files (``ocptune.toml`` and the CasADi model
factory, not the slave classes or the README) with one of the FMUs as ``cartpole.fmu``
into a directory.

``cartpole_rhs`` is the third copy of the physics, in NumPy, for the tests' own
integrations (scipy): the FMUs' slave classes and the package's CasADi model are the other
two, so that a test compares code written apart.
"""

from __future__ import annotations

import math
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
#: the example package and the FMUs' slave classes
DATA = PACKAGE = ROOT / "examples" / "cartpole"
#: the package's own files (the rest of the folder is for building the FMU)
PACKAGE_FILES = ("ocptune.toml", "cartpole_model.py")
#: the slave classes' defaults (examples/cartpole/CartPole*.py)
M_CART, M_POLE, LENGTH, GRAVITY = 1.0, 0.1, 0.5, 9.81
FMU_STATES = ("x", "phi", "x_dot", "phi_dot")
FMU_INITIAL = ("x0", "phi0", "v0", "w0")


def build_cartpole_fmus(dest: Path) -> dict[str, Path]:
    """``{"2.0": .../CartPole2.fmu, "3.0": .../CartPole3.fmu}`` built into ``dest``."""
    out = {}
    for version, tool, script in (
        ("2.0", "pythonfmu", "CartPole2.py"),
        ("3.0", "pythonfmu3", "CartPole3.py"),
    ):
        work = dest / tool
        work.mkdir(parents=True)
        shutil.copy(DATA / script, work / script)  # the exporter imports it: no pycache here
        proc = subprocess.run(
            [sys.executable, "-m", tool, "build", "-f", script, "-d", str(work)],
            cwd=work,
            capture_output=True,
            text=True,
            timeout=120,
        )
        fmu = work / script.replace(".py", ".fmu")
        assert proc.returncode == 0 and fmu.is_file(), (
            f"{tool} build failed: {proc.stdout}\n{proc.stderr}"
        )
        out[version] = fmu
    return out


def cartpole_package(dest: Path, fmu: Path) -> Path:
    """The example package's files with ``fmu`` as its ``cartpole.fmu``, copied to ``dest``."""
    dest.mkdir(parents=True)
    for name in PACKAGE_FILES:
        shutil.copy(PACKAGE / name, dest / name)
    shutil.copy(fmu, dest / "cartpole.fmu")
    return dest


def cartpole_rhs(x: np.ndarray, force: float, m_pole: float = M_POLE) -> np.ndarray:
    """ẋ of the cart-pole (point mass ``m_pole`` at ``LENGTH`` on a cart of ``M_CART``)."""
    _, th, v, w = x
    s, c = math.sin(th), math.cos(th)
    # Lagrange: (M + m) a + m l (α c - w² s) = F,  l α + a c - g s = 0
    a = (force + m_pole * s * (LENGTH * w * w - GRAVITY * c)) / (M_CART + m_pole * s * s)
    alpha = (GRAVITY * s - a * c) / LENGTH
    return np.array([v, w, a, alpha])


def cartpole_linearisation() -> tuple[np.ndarray, np.ndarray]:
    """``A, B`` of the cart-pole at the upright rest (x = 0, u = 0), derived by hand."""
    m, M, l, g = M_POLE, M_CART, LENGTH, GRAVITY
    A = np.array(
        [
            [0.0, 0.0, 1.0, 0.0],
            [0.0, 0.0, 0.0, 1.0],
            [0.0, -m * g / M, 0.0, 0.0],
            [0.0, (M + m) * g / (M * l), 0.0, 0.0],
        ]
    )
    B = np.array([[0.0], [0.0], [1.0 / M], [-1.0 / (M * l)]])
    return A, B
