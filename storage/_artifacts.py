"""Where trials' trajectory files go: an Optuna file-system artifact store."""

from __future__ import annotations

import tempfile
from pathlib import Path

from optuna.artifacts import FileSystemArtifactStore

from ocptune.storage._url import parse_url, sqlite_path
from ocptune.storage.errors import InvalidStorageOptionError, StorageUnavailableError

__all__ = ["DEFAULT_ARTIFACT_DIR", "artifact_store", "check_artifact_dir", "default_artifact_dir"]

DEFAULT_ARTIFACT_DIR = "ocptune-artifacts"


def default_artifact_dir(url: str | None = None) -> Path:
    """``ocptune-artifacts/`` next to a SQLite database file, else in the working directory."""
    if url is not None:
        path = sqlite_path(parse_url(url))
        if path is not None:
            return path.parent / DEFAULT_ARTIFACT_DIR
    return Path(DEFAULT_ARTIFACT_DIR)


def check_artifact_dir(directory: str | Path | None = None, *, url: str | None = None) -> Path:
    """Prove that the artifact directory can be created and takes files, leaving no trace.

    For checks before anything is created (``ocptune tune`` refuses a read-only place before
    it writes a study): the directories this creates for the probe are removed again.
    Returns the directory; raises :class:`~storage.StorageUnavailableError`.
    """
    path = Path(directory) if directory is not None else default_artifact_dir(url)
    missing = [p for p in (path, *path.parents) if not p.exists()]
    try:
        _probe(path)
    finally:
        for created in missing:  # deepest first
            try:
                created.rmdir()
            except OSError:
                pass
    return path


def artifact_store(
    directory: str | Path | None = None, *, url: str | None = None
) -> FileSystemArtifactStore:
    """A file-system artifact store in ``directory`` (created if missing, and proven to take
    a file, so a read-only place fails before any work).

    Parameters
    ----------
    directory : path or None
        Default :func:`default_artifact_dir` of ``url``. Workers on several machines must
        see the same directory (a shared file system), as they share the database.
    url : str or None
        Storage URL, only used for the default directory.
    """
    path = Path(directory) if directory is not None else default_artifact_dir(url)
    _probe(path)
    return FileSystemArtifactStore(path)


def _probe(path: Path) -> None:
    """Create ``path`` and write a file into it, or raise StorageUnavailableError (a path
    that names a file, or is under one, is bad input: InvalidStorageOptionError, as a
    report's ``--out FILE`` is; fault testing saw exit 1 for one and 2 for the other)."""
    for p in (path, *path.parents):
        if p.exists() and not p.is_dir():
            raise InvalidStorageOptionError(
                f"The artifact directory {str(path)!r} cannot be made: {str(p)!r} is a file; "
                "name a directory."
            )
    try:
        path.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=path, prefix=".ocptune-probe-"):
            pass
    except OSError as exc:
        raise StorageUnavailableError(
            f"Cannot write into the artifact directory {str(path)!r}: {exc}"
        ) from exc
