"""Storage URLs: the default, parsing, the supported databases and their drivers, redaction.

No message, log record or summary of ocptune shows a storage URL's password: they show
:func:`redact`'s form, and driver messages pass through :func:`first_line`, which masks
the password should a driver ever echo it.
"""

from __future__ import annotations

import importlib
import re
import urllib.parse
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
    "redact_text",
    "resolve_url",
    "sqlite_path",
]

#: default storage: a SQLite file in the current working directory
DEFAULT_URL = "sqlite:///ocptune.db"

#: databases whose locks :func:`storage.budget_lock` knows (and Optuna's RDBStorage supports)
SUPPORTED_BACKENDS = ("sqlite", "postgresql", "mysql", "mariadb")

#: PostgreSQL drivers for a URL without one (``postgresql://``), in order of preference:
#: psycopg 3 is the maintained one (and SQLAlchemy 2.1's default); psycopg2 is used where
#: only it is installed (SQLAlchemy 2.0's default)
_PG_DRIVERS = ("psycopg", "psycopg2")

_EXAMPLES = "sqlite:///ocptune.db or postgresql://user@host:5432/dbname"
_MASK = "***"
#: query parameters that carry secrets (libpq's ``password``, ``sslpassword``, ...)
_SECRET_KEY = re.compile(r"pass|secret|token", re.IGNORECASE)
_SECRET_PARAM = re.compile(r"([?&][^=&#]*(?:pass|secret|token)[^=&#]*=)[^&#]*", re.IGNORECASE)
#: a secret shorter than this is not searched for in driver messages: it would mask
#: ordinary words, and no driver we know echoes passwords anyway
_MIN_SCRUB = 3
#: ``user:secret@`` in any text, URL-shaped or not (``postgresql//u:pw@h``, ``postgresql:/``,
#: ``postgres:pw@h``): a scheme is only taken as one when slashes follow it (so the ``pw``
#: of ``postgres:pw@h`` is masked), and the secret runs to the *last* ``@`` before a space,
#: so a password holding ``@ : / % =`` is masked whole
_USERINFO = re.compile(
    r"(?<![A-Za-z0-9+.-])"  # at the start of a word: not the tail of a scheme taken as a user
    r"(?P<scheme>(?>(?:[A-Za-z][A-Za-z0-9+.-]*(?::/{1,2}|/{1,2}))?))"  # once taken, kept
    r"(?P<user>[^\s'\"<>()@:/]*)"
    r":(?P<secret>\S*)@"
)
#: ``password=...`` (libpq's key/value strings, ``?password=`` queries): the value, quoted
#: or up to a separator
_SECRET_VALUE = re.compile(
    r"(?P<key>[A-Za-z_.-]*(?:pass|pwd|secret|token)[A-Za-z_.-]*\s*=\s*)"
    r"(?P<value>'(?:[^'\\]|\\.)*'?|\"[^\"]*\"?|[^\s&;#]*)",
    re.IGNORECASE,
)


def resolve_url(url: str | None) -> str:
    """``url``, or :data:`DEFAULT_URL` if it is None."""
    return DEFAULT_URL if url is None else url


def parse_url(url: str | None) -> URL:
    """Parse and check a storage URL: known database, importable driver, not in memory.

    A PostgreSQL URL without a driver (``postgresql://``) gets the first installed of
    psycopg (3) and psycopg2; ``postgresql+psycopg://`` and ``postgresql+psycopg2://``
    name one.

    Raises :class:`~storage.errors.InvalidStorageUrlError` with what is wrong and an example
    of a valid URL; no message shows the URL's password.
    """
    text = resolve_url(url)
    if not isinstance(text, str) or not text.strip():
        raise InvalidStorageUrlError(
            f"A storage URL must be a non-empty string such as {_EXAMPLES}, but got "
            f"{type(url).__name__ if not isinstance(url, str) else repr(url)}."
        )
    try:
        parsed = make_url(text)
    except (sqlalchemy.exc.ArgumentError, ValueError) as exc:
        reason = _scrub_text(str(exc), text)
        raise InvalidStorageUrlError(
            f"Cannot parse the storage URL {redact_text(text)!r} ({reason}); expected a "
            f"SQLAlchemy URL such as {_EXAMPLES}."
        ) from None
    backend = parsed.get_backend_name()
    if backend not in SUPPORTED_BACKENDS:
        raise InvalidStorageUrlError(
            f"Storage database {backend!r} (in {redact(text)!r}) is not supported; ocptune "
            f"needs one of {', '.join(SUPPORTED_BACKENDS)} (workers serialise the trial "
            "budget with the database's own locks)."
        )
    if backend == "sqlite" and sqlite_path(parsed) is None:
        raise InvalidStorageUrlError(
            f"The storage {redact_text(text)!r} is an in-memory SQLite database, which only the "
            "process that opens it sees (ocptune's workers are other processes); name a "
            "file, e.g. sqlite:///ocptune.db."
        )
    if parsed.drivername == "postgresql":
        parsed = _with_installed_pg_driver(parsed)
    try:
        dialect = parsed.get_dialect()
    except sqlalchemy.exc.NoSuchModuleError:
        raise InvalidStorageUrlError(
            f"SQLAlchemy has no driver {parsed.drivername!r} (in {redact(text)!r}); use e.g. "
            f"{_EXAMPLES}."
        ) from None
    try:
        dialect.import_dbapi()
    except ImportError as exc:
        raise InvalidStorageUrlError(
            f"The database driver of {parsed.drivername!r} is not installed ({exc}); install "
            "it (psycopg[binary] for postgresql:// and postgresql+psycopg://, psycopg2-binary "
            "for postgresql+psycopg2://, PyMySQL for mysql+pymysql://) or name an installed "
            "driver in the URL."
        ) from None
    return parsed


def _with_installed_pg_driver(url: URL) -> URL:
    """``url`` with the first importable of :data:`_PG_DRIVERS` (unchanged if none is)."""
    for driver in _PG_DRIVERS:
        try:
            importlib.import_module(driver)
        except ImportError:
            continue
        return url.set(drivername=f"postgresql+{driver}")
    return url  # SQLAlchemy's default; its import error names what to install


def redact(url: str | URL) -> str:
    """The URL with its password (and secret query parameters) masked, for messages.

    A string is redacted as written, before it is parsed (:func:`redact_text`): SQLAlchemy
    ends a password at its first ``@``, and would show the rest of it as the host.
    """
    if isinstance(url, str):
        return redact_text(url)
    return _SECRET_PARAM.sub(rf"\1{_MASK}", url.render_as_string(hide_password=True))


def redact_text(text: str) -> str:
    """``text`` with whatever may be a secret masked, without parsing it as a URL.

    For any text: a URL that does not parse (``postgresql//user:pw@host``,
    ``postgres:pw@host/db``), a libpq string (``host=h password=pw``), a driver's message
    quoting either. ``user:secret@`` keeps the user; ``password=``, ``*pass*=``,
    ``*secret*=``, ``*token*=`` values are masked, quoted or not. What :func:`redact`
    returned passes unchanged.
    """
    text = _SECRET_VALUE.sub(lambda m: m["key"] + _MASK, text)
    return _USERINFO.sub(lambda m: f"{m['scheme'] or ''}{m['user']}:{_MASK}@", text)


def _secrets(url: str | URL) -> list[str]:
    """The password and secret query values of ``url``, decoded and as they may be quoted."""
    values: list[str] = []
    parsed: URL | None = None
    if isinstance(url, str):
        raw = [m["secret"] for m in _USERINFO.finditer(url)]
        raw += [m["value"].strip("'\"") for m in _SECRET_VALUE.finditer(url)]
        for password in raw:
            # SQLAlchemy ends a password at its first `@` (and a port at `:` or `/`): a
            # driver or the parser may show the rest as the host or the port, so each piece
            # is masked too
            values += [password, urllib.parse.unquote(password), *re.split(r"[@:/]", password)]
        try:
            parsed = make_url(url)
        except (sqlalchemy.exc.ArgumentError, ValueError):
            pass
    else:
        parsed = url
    if parsed is not None:
        if parsed.password is not None:
            values.append(str(parsed.password))
        for key, value in parsed.query.items():
            if _SECRET_KEY.search(key):
                values.extend([value] if isinstance(value, str) else list(value))
    forms = set()
    for v in values:
        forms.update({v, urllib.parse.quote(v, safe=""), urllib.parse.quote_plus(v)})
    return sorted((f for f in forms if len(f) >= _MIN_SCRUB), key=len, reverse=True)


def _scrub_text(text: str, url: str | URL) -> str:
    for secret in _secrets(url):
        text = text.replace(secret, _MASK)
    return text


def sqlite_path(url: URL) -> Path | None:
    """The database file of a SQLite URL (relative to the cwd as given); None for in-memory."""
    if url.get_backend_name() != "sqlite":
        return None
    database = url.database
    if database and database.startswith("file:"):  # URI filename (``?uri=true``)
        if "mode=memory" in database or url.query.get("mode") == "memory":
            return None
        database = database[len("file:") :].split("?", 1)[0]
    if not database or database == ":memory:":
        return None
    return Path(database)


def first_line(exc: BaseException, url: str | URL) -> str:
    """The driver's own message of a database error: its first line, the password masked.

    SQLAlchemy's wrapper adds the statement, its parameters and a link; the driver's
    message says what went wrong.
    """
    orig = getattr(exc, "orig", None)
    text = str(orig if orig is not None else exc).strip()
    line = text.splitlines()[0].strip() if text else type(exc).__name__
    return _scrub_text(line, url)
