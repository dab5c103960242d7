"""``ocptune dashboard``: optuna-dashboard on a study storage, as its own process.

optuna-dashboard runs beside the API, not mounted under it: its front end requests
root-absolute paths (``/api/studies``, ``/static/...``), so it cannot live under a
sub-path. It has no authentication and write endpoints (delete or rename a study, tell a
trial, set user attributes, upload and delete artifacts), so it listens on the loopback
interface unless ``--allow-remote`` is given.
"""

from __future__ import annotations

import argparse
import ipaddress
import os
import signal
import socket
from collections.abc import Sequence
from pathlib import Path
from socketserver import ThreadingMixIn
from typing import Any
from wsgiref.simple_server import WSGIRequestHandler, WSGIServer, make_server

from ocptune.service.cli._common import STORAGE_ENV, UsageError, _env_error, _fill, logger

__all__ = ["STORAGE_ENV", "is_loopback", "register"]


_EPILOG = f"""\
optuna-dashboard has no authentication, and anyone who reaches its port can change the
storage: delete or rename studies, tell trials, set user attributes, upload and delete
artifacts. So it listens on the loopback interface (127.0.0.1) by default, and any other
--host (0.0.0.0, a public address, a host name) is refused unless --allow-remote is given;
then put it behind something that authenticates, or publish its port on localhost only (as
docker/compose.yaml does). It runs as its own process, not under the API: its front end
uses root-absolute paths and cannot be served under a sub-path.

The storage is opened as every ocptune command opens it (nothing is created; a URL's
password is never shown). The trials' trajectory files are shown from --artifacts (default:
ocptune-artifacts/ next to a SQLite database, else in the working directory) if that
directory exists.

exit status:
  1    the port cannot be taken (in use, not permitted), or the storage cannot be reached
  2    bad input: a non-loopback --host without --allow-remote, a port outside 0..65535, an
       unusable storage URL or a database that is not a study database, an --artifacts
       path that is not a directory
  130, 143  stopped by SIGINT (Ctrl-C), SIGTERM — the normal way to end it

examples:
  ocptune dashboard --storage sqlite:///ocptune.db
  ocptune dashboard --storage postgresql://user@db:5432/ocptune --port 8081
  {STORAGE_ENV}=postgresql://user@db/ocptune ocptune dashboard --host 0.0.0.0 --allow-remote
"""


def register(commands: Any) -> None:
    """Add the ``dashboard`` subparser to ``commands``."""
    dashboard = commands.add_parser(
        "dashboard",
        help="serve optuna-dashboard on a study storage (localhost only by default)",
        description=_fill(
            "Serve optuna-dashboard on the study storage at URL: studies, their objectives "
            "J1 (solve-time ratio) and J2 (cost ratio), trials, Pareto front and the trials' "
            "trajectory files, live while workers run. Prints the address it serves on and "
            "runs until stopped."
        ),
        epilog=_EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    dashboard.add_argument(
        "--storage",
        metavar="URL",
        help=f"SQLAlchemy URL of the study database (default: ${STORAGE_ENV} if set, else "
        "sqlite:///ocptune.db in the working directory)",
    )
    dashboard.add_argument(
        "--host",
        default="127.0.0.1",
        metavar="HOST",
        help="address to listen on (default: %(default)s; others need --allow-remote)",
    )
    dashboard.add_argument(
        "--port",
        type=int,
        default=8080,
        metavar="PORT",
        help="port to listen on (default: %(default)s; 0: a free port, printed)",
    )
    dashboard.add_argument(
        "--allow-remote",
        action="store_true",
        help="allow a --host other than a loopback address, knowing that the dashboard has "
        "no authentication and can delete studies",
    )
    dashboard.add_argument(
        "--allowed-host",
        action="append",
        default=[],
        metavar="NAME",
        help="a host name the dashboard answers to besides localhost and IP addresses "
        "(repeatable; a request naming any other host is refused: DNS rebinding)",
    )
    dashboard.add_argument(
        "--artifacts",
        metavar="DIR",
        help="directory of the trials' trajectory files (default: ocptune-artifacts/ next to "
        "a SQLite database, else in the working directory; not shown if missing)",
    )
    dashboard.set_defaults(handler=_cmd_dashboard)


def is_loopback(host: str) -> bool:
    """Whether ``host`` names only this machine: ``localhost`` or an address in 127.0.0.0/8
    or ``::1``. Other host names count as remote: they may resolve to any interface."""
    if host.lower() == "localhost":
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False


class _ThreadingServer(ThreadingMixIn, WSGIServer):
    # the front end fires several requests at once; daemon threads do not hold up the exit
    daemon_threads = True


class _IPv6Server(_ThreadingServer):
    address_family = socket.AF_INET6


class _QuietHandler(WSGIRequestHandler):
    """Request lines go to the log at INFO (shown with ``--log-level INFO``), not stderr."""

    def log_message(self, format: str, *args: Any) -> None:
        logger.info("dashboard %s " + format, self.address_string(), *args)


class _Stopped(KeyboardInterrupt):
    """SIGTERM, raised in the main thread like Ctrl-C; ``main`` exits 128 + ``signum``."""

    def __init__(self, signum: int) -> None:
        super().__init__(signal.Signals(signum).name)
        self.signum = int(signum)


def _check_args(args: argparse.Namespace) -> None:
    if not 0 <= args.port <= 65535:
        raise UsageError(f"`0 <= --port <= 65535` must hold, but got {args.port}.")
    if not is_loopback(args.host) and not args.allow_remote:
        raise UsageError(
            f"`--host {args.host}` is not a loopback address, and optuna-dashboard has no "
            "authentication and write endpoints (anyone who reaches it can delete studies): "
            "pass --allow-remote to listen there anyway, or use --host 127.0.0.1."
        )


def _artifact_store(args: argparse.Namespace, url: str | None) -> tuple[Any, str]:
    """The trials' artifact store for the dashboard, or None; and a line saying which."""
    from optuna.artifacts import FileSystemArtifactStore

    from ocptune.storage import default_artifact_dir

    path = Path(args.artifacts) if args.artifacts is not None else default_artifact_dir(url)
    if path.is_dir():
        # not storage.artifact_store(): its write probe would refuse a directory mounted
        # read-only for the dashboard, and a viewer has no business creating one
        return FileSystemArtifactStore(path), f"artifacts from {path}"
    if args.artifacts is not None:
        raise UsageError(f"`--artifacts` must name a directory, but {str(path)!r} is none.")
    return None, f"no artifacts shown ({path} does not exist)"


def host_guard(app: Any, allowed: Sequence[str]) -> Any:
    """``app`` answering only requests whose ``Host`` is an IP address, ``localhost`` or one
    of ``allowed``; any other host is a 403.

    optuna-dashboard checks no Host header, so a page of another site whose name resolves
    to 127.0.0.1 (DNS rebinding) could read every study and call its unauthenticated
    ``DELETE /api/studies/N`` (fault testing, issue 26 item 16). A browser sends the name
    it resolved in ``Host``; an IP address there is one the user typed.
    """
    names = {"localhost", *(h.lower().strip("[]") for h in allowed)}

    def guarded(environ: dict[str, Any], start_response: Any) -> Any:
        host = _host_name(environ.get("HTTP_HOST") or environ.get("SERVER_NAME", ""))
        if host in names or _is_ip(host):
            return app(environ, start_response)
        body = (
            f"Host {host!r} is not allowed: the dashboard answers to localhost, IP addresses "
            "and --allowed-host names.\n"
        ).encode()
        start_response(
            "403 Forbidden",
            [("Content-Type", "text/plain; charset=utf-8"), ("Content-Length", str(len(body)))],
        )
        return [body]

    return guarded


def _host_name(header: str) -> str:
    """The name of a ``Host`` header, without its port (``[::1]:8080`` -> ``::1``)."""
    header = header.strip().lower()
    if header.startswith("["):
        return header[1 : header.find("]")] if "]" in header else header
    return header.rsplit(":", 1)[0] if header.count(":") == 1 else header


def _is_ip(name: str) -> bool:
    try:
        ipaddress.ip_address(name)
    except ValueError:
        return False
    return True


def _server(host: str, port: int, app: Any) -> WSGIServer:
    server_class = _IPv6Server if ":" in host else _ThreadingServer
    return make_server(
        host.strip("[]"), port, app, server_class=server_class, handler_class=_QuietHandler
    )


def _cmd_dashboard(args: argparse.Namespace) -> int:
    _check_args(args)  # before the storage is opened: a refused host opens nothing
    import optuna_dashboard

    from ocptune.storage import make_storage, redact, resolve_url

    url = args.storage or os.environ.get(STORAGE_ENV) or None
    storage = make_storage(url)
    store, artifacts_line = _artifact_store(args, url)
    app = host_guard(optuna_dashboard.wsgi(storage, artifact_store=store), args.allowed_host)
    try:
        server = _server(args.host, args.port, app)
    except OSError as exc:
        return _env_error(f"cannot listen on {args.host}:{args.port}: {exc.strerror or exc}.")
    previous = signal.signal(signal.SIGTERM, _raise_stopped)
    try:
        port = server.server_address[1]
        shown_host = f"[{args.host.strip('[]')}]" if ":" in args.host else args.host
        n = len(storage.get_all_studies())
        print(
            f"optuna-dashboard on http://{shown_host}:{port}/dashboard/ — storage "
            f"{redact(resolve_url(url))}, {n} {'study' if n == 1 else 'studies'}, "
            f"{artifacts_line}; Ctrl-C to stop",
            flush=True,
        )
        server.serve_forever()
    finally:
        signal.signal(signal.SIGTERM, previous)
        server.server_close()
        storage.remove_session()
    return 0  # not reached: serve_forever returns only through an exception


def _raise_stopped(signum: int, frame: Any) -> None:
    raise _Stopped(signum)
