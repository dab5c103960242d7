"""Storage URLs: the default, parsing, the supported databases and their drivers."""

from __future__ import annotations

from pathlib import Path

import sqlalchemy
import sqlalchemy.exc
from sqlalchemy.engine import URL, make_url

from ocptune.storage.errors import InvalidStorageUrlError

__all__ = [
    "DEFAULT_URL",
    "SUPPORTED_BACKENDS",
    "first_line",
    "parse_url",
    "redact",
    "resolve_url",
    "sqlite_path",
]

#: default storage: a SQLite file in the current working directory
DEFAULT_URL = "sqlite:///ocptune.db"

#: databases whose locks :func:`storage.budget_lock` knows (and Optuna's RDBStorage supports)
SUPPORTED_BACKENDS = ("sqlite", "postgresql", "mysql", "mariadb")

_EXAMPLES = "sqlite:///ocptune.db or postgresql+psycopg2://user@host:5432/dbname"


def resolve_url(url: str | None) -> str:
    """``url``, or :data:`DEFAULT_URL` if it is None."""
    return DEFAULT_URL if url is None else url


def parse_url(url: str | None) -> URL:
    """Parse and check a storage URL: known database, importable driver.

    Raises :class:`~storage.errors.InvalidStorageUrlError` with what is wrong and an example
    of a valid URL.
    """
    text = resolve_url(url)
    if not isinstance(text, str) or not text.strip():
        raise InvalidStorageUrlError(
            f"A storage URL must be a non-empty string such as {_EXAMPLES}, but got {url!r}."
        )
    try:
        parsed = make_url(text)
    except (sqlalchemy.exc.ArgumentError, ValueError) as exc:
        raise InvalidStorageUrlError(
            f"Cannot parse the storage URL {text!r} ({exc}); expected a SQLAlchemy URL such "
            f"as {_EXAMPLES}."
        ) from None
    backend = parsed.get_backend_name()
    if backend not in SUPPORTED_BACKENDS:
        raise InvalidStorageUrlError(
            f"Storage database {backend!r} (in {redact(parsed)!r}) is not supported; ocptune "
            f"needs one of {', '.join(SUPPORTED_BACKENDS)} (workers serialise the trial "
            "budget with the database's own locks)."
        )
    try:
        dialect = parsed.get_dialect()
    except sqlalchemy.exc.NoSuchModuleError:
        raise InvalidStorageUrlError(
            f"SQLAlchemy has no driver {parsed.drivername!r} (in {redact(parsed)!r}); use e.g. "
            f"{_EXAMPLES}."
        ) from None
    try:
        dialect.import_dbapi()
    except ImportError as exc:
        raise InvalidStorageUrlError(
            f"The database driver of {parsed.drivername!r} is not installed ({exc}); install "
            "it (e.g. psycopg2-binary for postgresql+psycopg2://, PyMySQL for "
            "mysql+pymysql://) or name an installed driver in the URL."
        ) from None
    return parsed


def redact(url: str | URL) -> str:
    """The URL with its password masked, for messages and summaries."""
    try:
        parsed = make_url(url) if isinstance(url, str) else url
    except (sqlalchemy.exc.ArgumentError, ValueError):
        return "<unparsable URL>"
    return parsed.render_as_string(hide_password=True)


def sqlite_path(url: URL) -> Path | None:
    """The database file of a SQLite URL (relative to the cwd as given); None for in-memory."""
    if url.get_backend_name() != "sqlite":
        return None
    database = url.database
    if database and database.startswith("file:"):  # URI filename (``?uri=true``)
        if "mode=memory" in database:
            return None
        database = database[len("file:") :].split("?", 1)[0]
    if not database or database == ":memory:":
        return None
    return Path(database)


def first_line(exc: sqlalchemy.exc.DBAPIError) -> str:
    """The driver's own message of a database error, without SQLAlchemy's background link."""
    text = str(exc.orig if exc.orig is not None else exc).strip()
    return text.splitlines()[0] if text else type(exc).__name__
