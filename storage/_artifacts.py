"""Where trials' trajectory files go: an Optuna file-system artifact store."""

from __future__ import annotations

import tempfile
from pathlib import Path

from optuna.artifacts import FileSystemArtifactStore

from ocptune.storage._url import parse_url, sqlite_path
from ocptune.storage.errors import StorageUnavailableError

__all__ = ["DEFAULT_ARTIFACT_DIR", "artifact_store", "default_artifact_dir"]

DEFAULT_ARTIFACT_DIR = "ocptune-artifacts"


def default_artifact_dir(url: str | None = None) -> Path:
    """``ocptune-artifacts/`` next to a SQLite database file, else in the working directory."""
    if url is not None:
        path = sqlite_path(parse_url(url))
        if path is not None:
            return path.parent / DEFAULT_ARTIFACT_DIR
    return Path(DEFAULT_ARTIFACT_DIR)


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
    try:
        path.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=path, prefix=".ocptune-probe-"):
            pass
    except OSError as exc:
        raise StorageUnavailableError(
            f"Cannot write into the artifact directory {str(path)!r}: {exc}"
        ) from exc
    return FileSystemArtifactStore(path)
