"""The canonical archive of a problem package, its checksum and the local package cache."""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import io
import json
import os
import pathlib
import shutil
import stat
import tempfile
import zipfile
import zlib
from collections.abc import Iterator
from typing import TYPE_CHECKING, Any

from ocptune.sim.errors import PackageError

if TYPE_CHECKING:
    from ocptune.sim.fmu.generic import FmuInfo

__all__ = [
    "MAX_ARCHIVE_BYTES",
    "MAX_FILES",
    "MAX_UNPACKED_BYTES",
    "TOML_NAME",
    "archive",
    "cache_dir",
    "checksum",
    "install_archive",
    "installed",
    "package_fmu_info",
]

TOML_NAME = "ocptune.toml"
#: the largest archive :func:`install_archive` takes [bytes]
MAX_ARCHIVE_BYTES = 64 * 2**20
#: the largest unpacked content (sum of the files' sizes) [bytes]: no more than the archive
#: limit, as the canonical archive stores its files uncompressed. At 256 MiB a zip of 250 MiB
#: of zeros unpacked into the cache and was only refused when published, its files left
#: there (issue 26, item 4)
MAX_UNPACKED_BYTES = MAX_ARCHIVE_BYTES
#: the most files a package may hold
MAX_FILES = 2000
#: folders and files left out of the archive (caches, version control)
SKIPPED_DIRS = frozenset(
    {"__pycache__", ".git", ".hg", ".svn", ".ipynb_checkpoints", ".pytest_cache", ".mypy_cache",
     ".ruff_cache"}
)  # fmt: skip
SKIPPED_FILES = frozenset({".DS_Store", "Thumbs.db"})
SKIPPED_SUFFIXES = (".pyc", ".pyo")
_EPOCH = (1980, 1, 1, 0, 0, 0)  # the earliest time a zip entry can carry


def _files(root: pathlib.Path) -> Iterator[tuple[str, pathlib.Path]]:
    """``(archive name, path)`` of every file under ``root``, sorted by name."""
    found = []
    for folder, dirs, files in os.walk(root):
        dirs[:] = [d for d in dirs if d not in SKIPPED_DIRS]
        for f in files:
            if f in SKIPPED_FILES or f.endswith(SKIPPED_SUFFIXES):
                continue
            path = pathlib.Path(folder, f)
            if not path.is_file():  # a dangling link, a socket, ...
                continue
            found.append((path.relative_to(root).as_posix(), path))
    return iter(sorted(found))


def _label(root: pathlib.Path, name: str = TOML_NAME) -> str:
    return f"{root.name}/{name}" if root.name else name


def archive(path: str | os.PathLike[str]) -> bytes:
    """The canonical zip of the package at ``path`` (a directory or a ``.zip``).

    Entries sorted by name with ``/`` separators, every timestamp 1980-01-01, every mode
    0644, stored without compression (deflate's output depends on the zlib build), and no
    ``__pycache__``, ``.git`` or other caches: the same files give the same bytes, and so
    the same :func:`checksum`, on every machine. A ``.zip`` is read (through the checks of
    :func:`install_archive`) and rewritten canonically.
    """
    path = pathlib.Path(path)
    if path.is_file():
        with tempfile.TemporaryDirectory(prefix="ocptune-pkg-") as tmp:
            root = _unpack(path.read_bytes(), pathlib.Path(tmp), source=path.name)
            return archive(root)
    if not path.is_dir():
        raise PackageError(str(path.name or path), "", "no such package directory or .zip file")
    if not (path / TOML_NAME).is_file():
        raise PackageError(_label(path), "", f"missing: a problem package holds {TOML_NAME}")
    buf = io.BytesIO()
    n = 0
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_STORED) as zf:
        for name, file in _files(path):
            n += 1
            if n > MAX_FILES:
                raise PackageError(
                    _label(path), "", f"the package holds more than {MAX_FILES} files"
                )
            info = zipfile.ZipInfo(name, date_time=_EPOCH)
            info.create_system = 3  # unix, whatever the machine
            info.external_attr = (stat.S_IFREG | 0o644) << 16
            info.compress_type = zipfile.ZIP_STORED
            zf.writestr(info, file.read_bytes())
    return buf.getvalue()


def checksum(path: str | os.PathLike[str]) -> str:
    """sha256 (hex) of :func:`archive` ``(path)``: the package's identity everywhere."""
    return hashlib.sha256(archive(path)).hexdigest()


def cache_dir() -> pathlib.Path:
    """The local package cache: ``$OCPTUNE_CACHE/packages``, else
    ``~/.cache/ocptune/packages`` (not created here)."""
    base = os.environ.get("OCPTUNE_CACHE")
    root = pathlib.Path(base) if base else pathlib.Path.home() / ".cache" / "ocptune"
    return root / "packages"


def _is_sha(sha: str) -> bool:
    return len(sha) == 64 and all(c in "0123456789abcdef" for c in sha)


def installed(sha: str) -> pathlib.Path | None:
    """The cached package of checksum ``sha`` (its directory), or None."""
    sha = sha.lower()
    if not _is_sha(sha):
        return None
    root = cache_dir() / sha
    return root if (root / TOML_NAME).is_file() else None


def _unpack(
    data: bytes,
    dest: pathlib.Path,
    *,
    source: str = "the archive",
    max_bytes: int = MAX_ARCHIVE_BYTES,
    max_unpacked: int = MAX_UNPACKED_BYTES,
    max_files: int = MAX_FILES,
) -> pathlib.Path:
    """Check the zip ``data`` and unpack it into ``dest``; return the package root (``dest``,
    or its single top folder where the zip holds one folder with the toml)."""

    def refuse(why: str) -> PackageError:
        return PackageError(source, "", why)

    if len(data) > max_bytes:
        raise refuse(f"the archive is {len(data)} bytes, more than the limit of {max_bytes}")
    try:
        zf = zipfile.ZipFile(io.BytesIO(data))
    except (zipfile.BadZipFile, OSError, ValueError) as e:
        raise refuse(f"not a zip archive ({e})") from None
    with zf:
        infos = [i for i in zf.infolist() if not i.is_dir()]
        if len(infos) > max_files:
            raise refuse(f"the archive holds {len(infos)} files, more than {max_files}")
        names: dict[str, zipfile.ZipInfo] = {}
        for info in zf.infolist():
            name = info.filename
            parts = name.replace("\\", "/").split("/")
            if name.startswith(("/", "\\")) or (len(name) > 1 and name[1] == ":"):
                raise refuse(f"the entry {name!r} has an absolute path")
            if ".." in parts:
                raise refuse(f"the entry {name!r} leaves the package ('..')")
            if "\\" in name or "\x00" in name:
                raise refuse(f"the entry {name!r} has a backslash or NUL in its name")
            mode = info.external_attr >> 16
            if stat.S_ISLNK(mode):
                raise refuse(f"the entry {name!r} is a symbolic link; packages hold files only")
            if info.is_dir():
                continue
            key = name.rstrip("/")
            if key in names:
                raise refuse(f"the entry {name!r} appears twice")
            names[key] = info
        declared = sum(i.file_size for i in infos)
        if declared > max_unpacked:
            raise refuse(
                f"the archive unpacks to {declared} bytes, more than the limit of {max_unpacked}"
            )
        if TOML_NAME in names:
            prefix = ""
        else:
            tops = {n.split("/", 1)[0] for n in names}
            top = next(iter(tops)) if len(tops) == 1 else None
            if top is None or f"{top}/{TOML_NAME}" not in names:
                raise refuse(
                    f"no {TOML_NAME} at the top of the archive (nor in its one top folder)"
                )
            prefix = top + "/"
        written = 0
        for key, info in sorted(names.items()):
            rel = key[len(prefix) :] if prefix else key
            if prefix and not key.startswith(prefix):
                continue
            target = dest.joinpath(*rel.split("/"))
            target.parent.mkdir(parents=True, exist_ok=True)
            try:
                with zf.open(info) as src, open(target, "wb") as out:
                    while chunk := src.read(1 << 20):
                        written += len(chunk)
                        if written > max_unpacked:  # sizes declared in the zip can lie
                            raise refuse(
                                f"the archive unpacks to more than the limit of {max_unpacked} "
                                "bytes"
                            )
                        out.write(chunk)
            except (
                zipfile.BadZipFile,
                zlib.error,
                EOFError,
                NotImplementedError,
                RuntimeError,
            ) as e:
                # a wrong CRC or size, an unknown compression, an encrypted entry
                raise refuse(f"the entry {info.filename!r} cannot be unpacked: {e}") from None
    return dest


def install_archive(
    data: bytes,
    *,
    max_bytes: int = MAX_ARCHIVE_BYTES,
    max_unpacked: int = MAX_UNPACKED_BYTES,
    max_files: int = MAX_FILES,
) -> str:
    """Check a package archive, unpack it into ``cache_dir()/<sha256>/`` and return its
    scenario name ``package:<sha256>``.

    The checksum is that of the canonical archive of the unpacked files (:func:`archive`),
    so any zip of the same files installs once. The zip is refused (:class:`PackageError`)
    with an absolute path, a ``..`` component, a link, a duplicate entry, more than
    ``max_bytes`` bytes, more than ``max_unpacked`` bytes unpacked, more than ``max_files``
    files, or no ``ocptune.toml`` (at its top, or in its one top folder). Unpacking is
    atomic: a temporary folder in the cache renamed into place; an existing copy stays.
    """
    cache = cache_dir()
    cache.mkdir(parents=True, exist_ok=True)
    tmp = pathlib.Path(tempfile.mkdtemp(prefix=".incoming-", dir=cache))
    try:
        root = _unpack(
            data,
            tmp / "package",
            max_bytes=max_bytes,
            max_unpacked=max_unpacked,
            max_files=max_files,
        )
        canonical = archive(root)
        if len(canonical) > max_bytes:  # what publish would refuse is not installed
            raise PackageError(
                "the archive",
                "",
                f"its canonical archive is {len(canonical)} bytes, more than the limit of "
                f"{max_bytes}",
            )
        sha = hashlib.sha256(canonical).hexdigest()
        del canonical
        final = cache / sha
        if installed(sha) is None:
            try:
                os.replace(root, final)
            except OSError:
                if installed(sha) is None:  # not another process's copy: a real failure
                    if final.exists():  # a broken leftover: replace it
                        shutil.rmtree(final, ignore_errors=True)
                        os.replace(root, final)
                    else:
                        raise
        return f"package:{sha}"
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def package_fmu_info(root: pathlib.Path, fmu: str) -> FmuInfo:
    """The model description of the FMU ``fmu`` (a path in the package) of package ``root``.

    For a package in the cache it is parsed once (bounded: :func:`sim.fmu.generic.
    check_model_description`) and kept beside the package (``<sha>.fmu.json``): a package
    never changes under its checksum, and a restarted API or a worker reads it back instead
    of parsing the FMU again (issue 26: a read after a restart parsed an uploaded FMU again,
    161 -> 1,160 MB). Elsewhere (a package being written) it is parsed each time.
    """
    from ocptune.sim.fmu.generic import describe_fmu

    path = root.joinpath(*fmu.split("/"))
    try:
        kept = cache_dir() / f"{root.name}.fmu.json" if _in_cache(root) else None
    except OSError:
        kept = None
    if kept is not None and (found := _read_kept(kept, fmu, path)) is not None:
        return found
    info = describe_fmu(path)
    if kept is not None:
        _write_atomically(kept, json.dumps({"fmu": fmu, "info": _info_to_json(info)}))
    return info


def _read_kept(kept: pathlib.Path, fmu: str, path: pathlib.Path) -> FmuInfo | None:
    """The description kept for ``fmu``; None if there is none yet, it is of another FMU
    file, or it does not read (then the FMU is parsed and the file written anew)."""
    try:
        data = json.loads(kept.read_text(encoding="utf-8"))
        return _info_from_json(data["info"], path) if data["fmu"] == fmu else None
    except (OSError, ValueError, KeyError, TypeError):
        return None


def _in_cache(root: pathlib.Path) -> bool:
    return _is_sha(root.name) and root.resolve().parent == cache_dir().resolve()


def _info_to_json(info: FmuInfo) -> dict[str, Any]:
    out = dataclasses.asdict(info)
    del out["path"]
    return out


def _info_from_json(data: dict[str, Any], path: pathlib.Path) -> FmuInfo:
    from ocptune.sim.fmu.generic import FmuInfo, FmuVariable

    variables = {name: FmuVariable(**v) for name, v in data.pop("variables").items()}
    return FmuInfo(path=path, variables=variables, **data)


def _write_atomically(path: pathlib.Path, text: str) -> None:
    """``text`` into ``path`` by a rename; nothing (and no temporary file) if that fails."""
    try:
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    except OSError:  # a read-only cache: parsed again next time
        return
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            f.write(text)
        os.replace(tmp, path)
    except OSError:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
