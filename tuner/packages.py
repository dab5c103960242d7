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
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from optuna.artifacts.exceptions import ArtifactNotFound

from ocptune.sim.errors import UnknownScenarioError
from ocptune.sim.scenarios import is_package_name

__all__ = [
    "PACKAGE_PREFIX",
    "artifact_id",
    "fetch",
    "fetch_all",
    "publish",
    "publish_names",
    "sha_of",
]

logger = logging.getLogger(__name__)

#: a study names a package by ``package:<sha256>`` of its canonical archive
PACKAGE_PREFIX = "package:"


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
