"""``ocptune serve``: the HTTP API (:mod:`ocptune.service.api`) under uvicorn."""

from __future__ import annotations

import argparse
import logging
import socket
from typing import Any

from ocptune.service.cli._common import UsageError, _env_error, _fill
from ocptune.service.cli.dashboard_commands import STORAGE_ENV, is_loopback

__all__ = ["TOKEN_ENV", "register"]

#: the bearer token of writes (never taken from the command line: `ps` would show it)
TOKEN_ENV = "OCPTUNE_API_TOKEN"

_EPILOG = f"""\
Writes (create, pause, resume, stop, delete a study) need the header
`Authorization: Bearer <token>` with the token of ${TOKEN_ENV}. Without a token every
write is refused, and the server listens on the loopback interface only: any other --host
is refused at start. Reads are open unless OCPTUNE_PROTECT_READS=true.

The web process never simulates: a study submitted here reads `waiting` until a worker
(`ocptune worker --storage URL`, which serves every study of the storage) measured its
baseline. Other settings from the environment: OCPTUNE_ARTIFACTS (the workers' artifact
directory, for the trajectory files), OCPTUNE_MAX_BODY_BYTES, OCPTUNE_FIGURE_CACHE.
OpenAPI: /docs and /openapi.json.

exit status:
  1    the port cannot be taken (in use, not permitted)
  2    bad input: a non-loopback --host without {TOKEN_ENV}, a port outside 0..65535, a
       storage URL that does not parse, a bad OCPTUNE_* setting
  130, 143  stopped by SIGINT (Ctrl-C), SIGTERM (uvicorn finishes the open requests first)

examples:
  ocptune serve --storage sqlite:///ocptune.db
  {TOKEN_ENV}=$(python -c "import secrets; print(secrets.token_urlsafe(32))") \\
      ocptune serve --host 0.0.0.0 --port 8000 --storage postgresql://user@db/ocptune
"""


def register(commands: Any) -> None:
    """Add the ``serve`` subparser to ``commands``."""
    serve = commands.add_parser(
        "serve",
        help="serve the HTTP API (submit studies, read trials and the Pareto front)",
        description=_fill(
            "Serve ocptune's HTTP API on the study storage at URL: submit studies, read "
            "their status, trials, Pareto front and report figures, pause, resume, stop and "
            "delete them. Prints the address it serves on and runs until stopped."
        ),
        epilog=_EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    serve.add_argument(
        "--storage",
        metavar="URL",
        help=f"SQLAlchemy URL of the study database (default: ${STORAGE_ENV} if set, else "
        "sqlite:///ocptune.db in the working directory)",
    )
    serve.add_argument(
        "--host",
        default="127.0.0.1",
        metavar="HOST",
        help="interface to listen on (default: %(default)s; another needs the token)",
    )
    serve.add_argument(
        "--port",
        type=int,
        default=8000,
        metavar="PORT",
        help="port (default: %(default)s; 0: any free port, printed at start)",
    )
    serve.set_defaults(handler=_cmd_serve)


def _settings(cls: Any) -> Any:
    """The API's settings from the environment; a bad value is one line naming its variable
    (fault testing: ``OCPTUNE_MAX_BODY_BYTES=abc`` was a pydantic traceback and exit 1)."""
    import pydantic

    try:
        settings = cls()
    except pydantic.ValidationError as exc:
        err = exc.errors()[0]
        field = str(err["loc"][0]) if err["loc"] else ""
        secret = field in ("api_token", "storage")  # never echoed
        got = "" if secret else f", but got {err.get('input')!r}"
        raise UsageError(f"`OCPTUNE_{field.upper()}`: {err['msg'].rstrip('.')}{got}.") from None
    token = settings.api_token
    if token is not None and token.get_secret_value() != token.get_secret_value().strip():
        raise UsageError(
            f"`{TOKEN_ENV}` has leading or trailing white space (or is only white space): no "
            "request's bearer token could match it; set it without."
        )
    return settings


def _cmd_serve(args: argparse.Namespace) -> int:
    import uvicorn

    from ocptune.service.api import Settings, create_app
    from ocptune.storage import parse_url, redact, resolve_url

    if not 0 <= args.port <= 65535:
        raise UsageError(f"`0 <= --port <= 65535` must hold, but got {args.port}.")
    settings = _settings(Settings)
    if args.storage:
        settings = settings.model_copy(update={"storage": args.storage})
    token = settings.api_token.get_secret_value() if settings.api_token else ""
    if not token and not is_loopback(args.host):
        raise UsageError(
            f"`--host {args.host}` is not a loopback address, and {TOKEN_ENV} is not set: "
            "without a token anyone who reaches the port could read every study, so the API "
            f"listens on 127.0.0.1 only. Set {TOKEN_ENV} (writes then need it) or use "
            "--host 127.0.0.1."
        )
    # a URL that does not parse is bad input: one line and exit 2, before the port is
    # taken, rather than an API that answers 503 to every request (a storage that is down
    # is another matter: the API serves, and recovers when it is back)
    parse_url(settings.storage)
    host = args.host.strip("[]")
    try:
        # IPPROTO_TCP named: asyncio turns Nagle off (TCP_NODELAY) only on sockets that
        # say they are TCP; else every answer after the first on a kept-alive connection
        # waited ~40 ms for the client's delayed ACK (tests/test_api_contract.py)
        family = socket.AF_INET6 if ":" in host else socket.AF_INET
        sock = socket.socket(family, socket.SOCK_STREAM, socket.IPPROTO_TCP)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        sock.bind((host, args.port))
    except OSError as exc:
        return _env_error(f"cannot listen on {args.host}:{args.port}: {exc.strerror or exc}.")
    port = sock.getsockname()[1]
    shown = f"[{host}]" if ":" in host else host
    writes = "writes need the bearer token" if token else f"writes refused (no {TOKEN_ENV})"
    print(
        f"ocptune API on http://{shown}:{port}/ — storage {redact(resolve_url(settings.storage))}, "
        f"{writes}; OpenAPI at /docs; Ctrl-C to stop",
        flush=True,
    )
    level = logging.getLogger().getEffectiveLevel()
    config = uvicorn.Config(
        create_app(settings),
        log_level=logging.getLevelName(level).lower(),
        access_log=level <= logging.INFO,
        timeout_graceful_shutdown=10,
    )
    uvicorn.Server(config).run(sockets=[sock])
    return 0
