"""A study's problem packages: stored as Optuna artifacts, fetched into each worker's cache.

A study that names a user's problem package (``ocptune tune --scenarios ./cartpole/``, or
``POST /problems`` then a study naming ``package:<sha256>``) stores the name
``package:<sha256>`` in its spec, never a path of the submitter's machine. The package's
canonical archive (:func:`ocptune.sim.problems.archive`) is written to the study's artifact
store under :func:`artifact_id` (content-addressed: the same package twice is stored once);
each process that builds the scenario — a worker, ``report``, ``validate`` — first calls
:func:`fetch`, which unpacks it into the machine's package cache
(:func:`ocptune.sim.problems.install_archive`, checked again by checksum) unless it is there
already. From then on ``get_scenario("package:<sha256>")`` finds it in any process.
"""

from __future__ import annotations

import hashlib
import io
import logging
import math
import os
import re
import threading
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from optuna.artifacts.exceptions import ArtifactNotFound

from ocptune.sim.errors import InvalidPlantError, InvalidScenarioError, UnknownScenarioError
from ocptune.sim.scenarios import is_package_name

__all__ = [
    "PACKAGE_PREFIX",
    "artifact_id",
    "check_options_static",
    "fetch",
    "fetch_all",
    "is_package_ref",
    "option_names",
    "publish",
    "publish_names",
    "sha_of",
    "static_spec",
    "stored",
]

logger = logging.getLogger(__name__)

#: a study names a package by ``package:<sha256>`` of its canonical archive
PACKAGE_PREFIX = "package:"


_REF = re.compile(r"package:[0-9a-f]{64}")


def is_package_ref(name: Any) -> bool:
    """Whether ``name`` is a stored package's name, ``package:<sha256>`` (64 hex digits)."""
    return isinstance(name, str) and _REF.fullmatch(name) is not None


def sha_of(name: str) -> str:
    """The sha256 of ``package:<sha256>``."""
    return name[len(PACKAGE_PREFIX) :].strip().lower()


def artifact_id(sha: str) -> str:
    """The artifact id of the package with checksum ``sha``: ``package-<sha256>``."""
    return f"package-{sha}"


def _exists(store: Any, aid: str) -> bool:
    try:
        with store.open_reader(aid):
            return True
    except ArtifactNotFound:
        return False


def stored(store: Any, name: str) -> bool:
    """Whether ``store`` holds package ``name`` (``package:<sha256>``)."""
    return _exists(store, artifact_id(sha_of(name)))


def publish(store: Any, source: str | os.PathLike[str] | bytes) -> str:
    """Store a package (a directory, a ``.zip`` or archive bytes) in ``store`` and in this
    machine's cache; return its name ``package:<sha256>``.

    The package is checked statically first (:func:`ocptune.sim.problems.validate_static`:
    no native code, no user Python), so an invalid one is refused with a
    :class:`~ocptune.sim.errors.PackageError` before anything is stored.
    """
    from ocptune.sim.problems import archive, install_archive, installed, validate_static

    data = bytes(source) if isinstance(source, bytes | bytearray) else archive(source)
    validate_static(data)
    name = install_archive(data)  # refuses unsafe archives; canonical name by checksum
    sha = sha_of(name)
    root = installed(sha)
    assert root is not None
    data = archive(root)  # the canonical archive, whose sha256 is the name (any zip given)
    aid = artifact_id(sha)
    if not _exists(store, aid):
        store.write(aid, io.BytesIO(data))
        logger.info("problem package %s stored as artifact %s", name, aid)
    return name


def publish_names(store: Any, names: Sequence[str]) -> tuple[str, ...]:
    """``names`` with every package path replaced by its stored ``package:<sha256>``;
    registered names and package names pass through (each package name is fetched to
    check that ``store`` holds it)."""
    out = []
    for name in names:
        if name.startswith(PACKAGE_PREFIX):
            fetch(store, name)
            out.append(name)
        elif is_package_name(name):
            out.append(publish(store, Path(name)))
        else:
            out.append(name)
    return tuple(out)


def fetch(store: Any, name: str) -> Path:
    """Make package ``name`` (``package:<sha256>``) available in this machine's cache,
    reading it from ``store`` if it is not there yet; return its directory.

    Raises
    ------
    UnknownScenarioError
        ``store`` holds no such package, or what it holds has another checksum.
    """
    from ocptune.sim.problems import install_archive, installed

    sha = sha_of(name)
    have = installed(sha)
    if have is not None:
        return have
    aid = artifact_id(sha)
    try:
        with store.open_reader(aid) as fh:
            data = fh.read()
    except ArtifactNotFound:
        raise UnknownScenarioError(
            f"Problem package {sha[:12]} is not in the study's artifact store (no artifact "
            f"{aid}): give this process the artifact directory the study was created with "
            "(--artifacts)."
        ) from None
    got = hashlib.sha256(data).hexdigest()
    if got != sha:
        raise UnknownScenarioError(
            f"The artifact {aid} holds a package with checksum {got[:12]}, not {sha[:12]}: "
            "the artifact store is damaged."
        )
    installed_name = install_archive(data)
    assert sha_of(installed_name) == sha
    logger.info("problem package %s fetched from the artifact store", sha[:12])
    path = installed(sha)
    assert path is not None
    return path


def fetch_all(store: Any, names: Sequence[str]) -> None:
    """:func:`fetch` every package name among ``names``."""
    for name in names:
        if name.startswith(PACKAGE_PREFIX):
            fetch(store, name)


# ---- what a study needs to know of a package, read statically ---------------------------

_STATIC: dict[str, Any] = {}
_STATIC_LOCK = threading.Lock()


def static_spec(name: str) -> Any:
    """The statically checked toml (:class:`~ocptune.sim.problems.PackageSpec`) of package
    ``name`` (``package:<sha256>``) in this machine's cache, kept per checksum.

    :func:`~ocptune.sim.problems.validate_static` only: the toml, the files' presence and
    the FMU's ``modelDescription.xml`` are read; no CasADi function, no Python of the
    package and no native code is loaded. So a process that must not run a user's code (the
    API) learns a package's timing, search bounds and options from this.

    Raises
    ------
    UnknownScenarioError
        The package is not in this machine's cache (:func:`fetch` it first).
    """
    from ocptune.sim.problems import cache_dir, installed, validate_static

    sha = sha_of(name)
    with _STATIC_LOCK:
        hit = _STATIC.get(sha)
    if hit is not None:
        return hit
    root = installed(sha)
    if root is None:
        raise UnknownScenarioError(
            f"problem package {sha[:12]} is not in this machine's cache ({cache_dir()}): "
            "fetch it from the study's artifact store first."
        )
    spec = validate_static(root)
    with _STATIC_LOCK:
        _STATIC[sha] = spec
    return spec


def option_names(spec: Any) -> tuple[str, ...]:
    """The scenario options a package takes (``plant`` and ``plant_parameters`` only with an
    FMU plant), as :func:`ocptune.sim.scenarios.scenario_options` lists them."""
    return ("plant", "duration", "plant_parameters") if spec.plant.kind == "fmu" else ("duration",)


def _options_in_words(spec: Any) -> str:
    from ocptune.sim.problems import PLANT_CHOICES

    words = {
        "plant": f"{' or '.join(map(repr, PLANT_CHOICES))}, default 'fmu'",
        "duration": f"a number of seconds, default {spec.scenario.duration:g}",
        "plant_parameters": "FMU parameters by name, default none",
    }
    return ", ".join(f"{k} ({words[k]})" for k in option_names(spec))


def check_options_static(name: str, options: Mapping[str, Any]) -> None:
    """Check the scenario options of package ``name`` (``plant``, ``duration``,
    ``plant_parameters``) against its static spec (:func:`static_spec`: no model, no
    user Python, no native code); the FMU parameters by its ``modelDescription.xml``.

    Raises
    ------
    InvalidScenarioError
        An option the package does not take or a value it refuses, in words naming the
        package and the option.
    UnknownScenarioError
        The package is not in this machine's cache.
    """
    from ocptune.sim.fmu.generic import coerce_value, describe_fmu
    from ocptune.sim.problems import PLANT_CHOICES

    spec = static_spec(name)
    who = f"Problem package {spec.name!r} ({name[:20]}…)"
    unknown = sorted(set(options) - set(option_names(spec)))
    if unknown:
        raise InvalidScenarioError(
            f"{who} takes no option {', '.join(map(repr, unknown))}; its options: "
            f"{_options_in_words(spec)}."
        )
    plant = options.get("plant", "fmu" if spec.plant.kind == "fmu" else "rk4")
    if not isinstance(plant, str) or plant not in PLANT_CHOICES:
        raise InvalidScenarioError(
            f"{who}: option `plant` must be one of {', '.join(map(repr, PLANT_CHOICES))}, "
            f"but got {plant!r}."
        )
    duration = options.get("duration")
    if duration is not None:
        period = spec.scenario.control_period
        if (
            isinstance(duration, bool)
            or not isinstance(duration, int | float)
            or not math.isfinite(duration)
            or duration < period
        ):
            raise InvalidScenarioError(
                f"{who}: option `duration` must be a number of seconds of at least one "
                f"control period ({period:g} s), but got {duration!r}."
            )
    given = options.get("plant_parameters")
    if given is None:
        return
    if not isinstance(given, Mapping):
        raise InvalidScenarioError(
            f"{who}: option `plant_parameters` must map FMU parameter names to values, but "
            f"got {given!r}."
        )
    if given and plant != "fmu":
        raise InvalidScenarioError(
            f"{who}: option `plant_parameters` sets FMU parameters, but `plant` is {plant!r}: "
            "use plant 'fmu'."
        )
    assert spec.plant.fmu is not None
    try:
        info = describe_fmu(spec.file(spec.plant.fmu))
    except InvalidPlantError as exc:  # read when the package was checked: not expected
        raise InvalidScenarioError(f"{who}: {exc}") from None
    for key, value in given.items():
        try:
            coerce_value(info.check("parameters", key), value)
        except ValueError as exc:
            raise InvalidScenarioError(
                f"{who}: option `plant_parameters` {key!r}: {exc}."
            ) from None
