"""Compile ``servicer.c`` and package it as an FMI 2.0 FMU, cached by content hash.

The FMU holds ``modelDescription.xml``, ``binaries/<platform>/servicer<ext>`` and
``sources/`` (``servicer.c`` and the generated ``servicer_vr.h``). Its file name carries the
SHA-256 of the C source, the generated header and XML and the compiler command, so a cached
FMU is never stale and a second call returns it without compiling.

Concurrency: several processes may build into the same cache at once. A process takes an
exclusive ``fcntl`` lock on ``<cache>/.build.lock`` (the waiting processes then find the
finished FMU), builds in a private temporary directory inside the cache and moves the
finished ``.fmu`` into place with ``os.replace``, so a reader never sees a partial file, even
where ``flock`` is unavailable. The lock file is the only file left besides the FMUs.
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import logging
import os
import pathlib
import shutil
import subprocess
import tempfile
import time
import zipfile
from collections.abc import Iterator

import fmpy

from ocptune.sim.errors import FmuBuildError
from ocptune.sim.fmu.variables import (
    HEADER_NAME,
    MODEL_IDENTIFIER,
    SOURCE_FILES,
    generation_guid,
    header_text,
    model_description_xml,
)

__all__ = [
    "ServicerSources",
    "build_servicer_fmu",
    "default_cache_dir",
    "export_servicer_fmu",
    "servicer_sources",
]

_log = logging.getLogger(__name__)

C_SOURCE = pathlib.Path(__file__).with_name("servicer.c")
CFLAGS = ("-shared", "-fPIC", "-O2", "-std=c99", "-Wall", "-Wextra")
_SHARED_LIBRARY_EXTENSION = {"linux64": ".so", "darwin64": ".dylib"}
_ZIP_DATE = (2020, 1, 1, 0, 0, 0)  # fixed timestamps: same inputs, same archive bytes


@dataclasses.dataclass(frozen=True, kw_only=True)
class ServicerSources:
    """Everything the FMU is made from, and its content hash.

    Attributes
    ----------
    c_source, header, model_description : str
        ``servicer.c``, the generated ``servicer_vr.h`` and ``modelDescription.xml``.
    guid : str
        The generation GUID (from the hash of the C source and the variable table).
    digest : str
        SHA-256 (hex) of sources, XML, compiler flags and platform: the cache key.
    """

    c_source: str
    header: str
    model_description: str
    guid: str
    digest: str


def servicer_sources() -> ServicerSources:
    """Read ``servicer.c`` and generate header and model description from the table."""
    c_source = C_SOURCE.read_text(encoding="utf-8")
    guid = generation_guid(c_source)
    header = header_text(guid)
    xml = model_description_xml(guid)
    h = hashlib.sha256()
    for part in (c_source, header, xml, " ".join(CFLAGS), fmpy.platform):
        h.update(part.encode())
        h.update(b"\0")
    return ServicerSources(
        c_source=c_source, header=header, model_description=xml, guid=guid, digest=h.hexdigest()
    )


def default_cache_dir() -> pathlib.Path:
    """``$OCPTUNE_CACHE/fmu`` if ``OCPTUNE_CACHE`` is set, else ``~/.cache/ocptune/fmu``."""
    root = os.environ.get("OCPTUNE_CACHE")
    base = pathlib.Path(root) if root else pathlib.Path.home() / ".cache" / "ocptune"
    return base / "fmu"


@contextlib.contextmanager
def _build_lock(cache: pathlib.Path) -> Iterator[None]:
    try:
        import fcntl
    except ImportError:  # not POSIX: rely on the atomic os.replace alone
        yield
        return
    with open(cache / ".build.lock", "a+b") as fh:
        try:
            fcntl.flock(fh.fileno(), fcntl.LOCK_EX)
        except OSError:  # e.g. a file system without flock; os.replace keeps it correct
            yield
            return
        try:
            yield
        finally:
            fcntl.flock(fh.fileno(), fcntl.LOCK_UN)


def build_servicer_fmu(cache_dir: str | os.PathLike[str] | None = None) -> pathlib.Path:
    """Build the servicer FMU (or return the cached one).

    Parameters
    ----------
    cache_dir : path, optional
        Directory of the FMU cache; default :func:`default_cache_dir`. Created if missing.

    Returns
    -------
    pathlib.Path
        ``<cache_dir>/servicer-<hash>.fmu``.

    Raises
    ------
    FmuBuildError
        If ``gcc`` is not on ``PATH``, the platform is unsupported or compilation fails.
    """
    sources = servicer_sources()
    cache = pathlib.Path(cache_dir) if cache_dir is not None else default_cache_dir()
    target = cache / f"servicer-{sources.digest[:16]}.fmu"
    if target.is_file():
        return target
    try:
        cache.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise FmuBuildError(f"cannot create the FMU cache directory {cache}: {e}") from e
    with _build_lock(cache):
        if target.is_file():  # built by another process while we waited
            return target
        start = time.perf_counter()
        tmp = pathlib.Path(tempfile.mkdtemp(prefix=".build-", dir=cache))
        try:
            fmu = _build(sources, tmp)
            os.replace(fmu, target)
        finally:
            shutil.rmtree(tmp, ignore_errors=True)
        _log.info("built %s in %.2f s", target, time.perf_counter() - start)
    return target


def _build(sources: ServicerSources, work: pathlib.Path) -> pathlib.Path:
    gcc = shutil.which("gcc")
    if gcc is None:
        raise FmuBuildError(
            "building the servicer FMU needs the C compiler `gcc` on PATH, but it was not "
            "found; install gcc (e.g. `apt-get install gcc`) or pass an already built FMU "
            "via `FmuPlant(fmu_path=...)`."
        )
    ext = _SHARED_LIBRARY_EXTENSION.get(fmpy.platform)
    if ext is None:
        raise FmuBuildError(
            f"building the servicer FMU is supported on {sorted(_SHARED_LIBRARY_EXTENSION)}, "
            f"but this platform is {fmpy.platform!r}."
        )
    src = work / "sources"
    bin_dir = work / "binaries" / fmpy.platform
    src.mkdir()
    bin_dir.mkdir(parents=True)
    (src / SOURCE_FILES[0]).write_text(sources.c_source, encoding="utf-8")
    (src / HEADER_NAME).write_text(sources.header, encoding="utf-8")
    (work / "modelDescription.xml").write_text(sources.model_description, encoding="utf-8")
    library = bin_dir / (MODEL_IDENTIFIER + ext)
    fmi_headers = pathlib.Path(os.path.dirname(fmpy.__file__)) / "c-code"
    cmd = [
        gcc,
        *CFLAGS,
        f"-I{src}",
        f"-I{fmi_headers}",
        "-o",
        str(library),
        *(str(src / f) for f in SOURCE_FILES),
        "-lm",
    ]
    try:
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=120, check=False)
    except (OSError, subprocess.TimeoutExpired) as e:
        raise FmuBuildError(f"running {cmd[0]} failed: {e}") from e
    if proc.returncode != 0:
        raise FmuBuildError(
            f"compiling servicer.c failed (exit code {proc.returncode}):\n"
            f"$ {' '.join(cmd)}\n{proc.stderr.strip()}"
        )
    fmu = work / "servicer.fmu"
    with zipfile.ZipFile(fmu, "w", compression=zipfile.ZIP_DEFLATED) as zf:
        for path in (
            work / "modelDescription.xml",
            library,
            *(src / f for f in (*SOURCE_FILES, HEADER_NAME)),
        ):
            info = zipfile.ZipInfo(path.relative_to(work).as_posix(), date_time=_ZIP_DATE)
            info.compress_type = zipfile.ZIP_DEFLATED
            info.external_attr = 0o644 << 16
            zf.writestr(info, path.read_bytes())
    return fmu


def export_servicer_fmu(
    path: str | os.PathLike[str], *, cache_dir: str | os.PathLike[str] | None = None
) -> pathlib.Path:
    """Copy the (cached) servicer FMU to ``path``.

    Parameters
    ----------
    path : path
        Destination file, or an existing directory (then ``<path>/servicer.fmu``).
    cache_dir : path, optional
        As for :func:`build_servicer_fmu`.

    Returns
    -------
    pathlib.Path
        The written file.
    """
    built = build_servicer_fmu(cache_dir)
    dest = pathlib.Path(path)
    if dest.is_dir():
        dest = dest / "servicer.fmu"
    dest.parent.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(built, dest)
    return dest
