"""The API's settings, read from the environment (``OCPTUNE_*``) by pydantic-settings.

``ocptune serve`` passes ``--storage`` over ``OCPTUNE_STORAGE``; docker/compose.yaml and
docker/k8s/ set the same names. Tests build a :class:`Settings` directly and hand it to
:func:`~ocptune.service.api.create_app`.
"""

from __future__ import annotations

from functools import lru_cache
from pathlib import Path

from pydantic import Field, SecretStr
from pydantic_settings import BaseSettings, SettingsConfigDict

__all__ = ["Settings", "get_settings"]

#: 1 MiB: a study spec with a few hundred enqueued configurations is ~50 kB
DEFAULT_MAX_BODY_BYTES = 1 << 20
#: 64 MiB: a problem package's zip (``POST /problems``), FMU binaries included; the most
#: a package archive may hold (:data:`ocptune.sim.problems.MAX_ARCHIVE_BYTES`)
DEFAULT_MAX_PACKAGE_BYTES = 64 << 20


class Settings(BaseSettings):
    """What the API process needs; every field from ``OCPTUNE_<NAME>``.

    Attributes
    ----------
    storage : str or None
        SQLAlchemy URL of the study database (``OCPTUNE_STORAGE``; default
        ``sqlite:///ocptune.db`` in the working directory, as every ocptune command).
    api_token : SecretStr or None
        The bearer token writes require (``OCPTUNE_API_TOKEN``). None: every write is
        refused (401) and ``ocptune serve`` binds to the loopback interface only.
    artifacts : Path or None
        The workers' artifact directory (``OCPTUNE_ARTIFACTS``; default: the storage's,
        :func:`storage.default_artifact_dir`): their trajectory files, and the problem
        packages ``POST /problems`` stores for them.
    protect_reads : bool
        Reads need the token too (``OCPTUNE_PROTECT_READS``; default False: open reads).
    max_body_bytes : int
        Larger request bodies are refused with 413 (``OCPTUNE_MAX_BODY_BYTES``).
    max_package_bytes : int
        The limit of a problem package's zip, ``POST /problems`` (``OCPTUNE_MAX_PACKAGE_BYTES``;
        413 over it). A package may not be larger than 64 MiB whatever this says.
    figure_cache : Path or None
        Where report figures are cached, one directory per study state (a study's older
        states and a deleted study's are removed, :mod:`service.api.routers.figures`)
        (``OCPTUNE_FIGURE_CACHE``; default a temporary directory of the process, removed
        when it stops).
    """

    model_config = SettingsConfigDict(env_prefix="OCPTUNE_", extra="ignore")

    storage: str | None = None
    api_token: SecretStr | None = None
    artifacts: Path | None = None
    protect_reads: bool = False
    max_body_bytes: int = Field(default=DEFAULT_MAX_BODY_BYTES, ge=1024)
    max_package_bytes: int = Field(default=DEFAULT_MAX_PACKAGE_BYTES, ge=1024)
    figure_cache: Path | None = None


@lru_cache
def get_settings() -> Settings:
    """The settings of the environment, read once per process."""
    return Settings()
