"""``docker/``: what can be checked without a container engine.

The YAML parses; every command that compose and Kubernetes run is an ``ocptune``
subcommand whose own parser accepts its arguments (the queue worker: ``ocptune worker``
without ``--study``; the Kubernetes Job's with an ``--idle-exit``, or the Job never
completes); no command line holds the storage URL (it has the database password, and
argv is visible to ``ps``: every command reads ``$OCPTUNE_STORAGE``); ports, environment
names, volumes and the database credentials agree between ``compose.yaml``, ``k8s/``,
``.env.example``, the Dockerfile, the CLI and the API's settings class
``ocptune.service.api.settings``; the Dockerfile copies every package folder that
``pyproject.toml`` installs.
"""

from __future__ import annotations

import argparse
import importlib
import math
import re
import tomllib
from pathlib import Path
from typing import Any

import pytest
import sqlalchemy
import yaml

from ocptune.service.cli import build_parser
from ocptune.service.cli.dashboard_commands import STORAGE_ENV, is_loopback

ROOT = Path(__file__).resolve().parents[1]
DOCKER = ROOT / "docker"
API_PORT, DASHBOARD_PORT = 8000, 8080
#: environment names the API's settings read (docker/README.md)
API_ENV = {"OCPTUNE_STORAGE", "OCPTUNE_API_TOKEN", "OCPTUNE_ARTIFACTS"}
OCPTUNE_SERVICES = ("api", "worker", "dashboard")
_COMPOSE_VAR = re.compile(r"(?<!\$)\$\{(\w+)\}")  # ${VAR}, not $${VAR}
_K8S_VAR = re.compile(r"\$\((\w+)\)")  # $(VAR)


def _env_example() -> dict[str, str]:
    values = {}
    for line in (DOCKER / ".env.example").read_text().splitlines():
        if line.strip() and not line.lstrip().startswith("#"):
            key, sep, value = line.partition("=")
            assert sep and re.fullmatch(r"[A-Z_][A-Z0-9_]*", key), f"not KEY=VALUE: {line!r}"
            values[key] = value
    return values


@pytest.fixture(scope="module")
def compose() -> dict[str, Any]:
    return yaml.safe_load((DOCKER / "compose.yaml").read_text())


@pytest.fixture(scope="module")
def k8s() -> dict[tuple[str, str], dict[str, Any]]:
    """Every k8s object by (kind, name)."""
    objects: dict[tuple[str, str], dict[str, Any]] = {}
    for path in sorted((DOCKER / "k8s").glob("*.yaml")):
        for doc in yaml.safe_load_all(path.read_text()):
            assert {"apiVersion", "kind", "metadata"} <= set(doc), f"{path.name}: {doc}"
            objects[doc["kind"], doc["metadata"]["name"]] = doc
    return objects


def _container(obj: dict[str, Any]) -> dict[str, Any]:
    (container,) = obj["spec"]["template"]["spec"]["containers"]
    return container


def _subcommands() -> dict[str, argparse.ArgumentParser]:
    parser = build_parser()
    (sub,) = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
    return dict(sub.choices)


def _parse(argv: list[str], capsys: pytest.CaptureFixture[str]) -> argparse.Namespace:
    try:
        return build_parser().parse_args(argv)
    except SystemExit:
        error = capsys.readouterr().err.strip().splitlines()[-1:]
        pytest.fail(f"`ocptune {' '.join(argv)}` is refused: {error}")


def _check_command(argv: list[str], capsys: pytest.CaptureFixture[str]) -> None:
    """``argv`` is a command line ``ocptune`` accepts (a dashboard on a non-loopback host
    only with ``--allow-remote``)."""
    commands = _subcommands()
    name = argv[0]
    assert name in commands, f"{name!r} is no ocptune command ({', '.join(commands)})"
    if name == "worker":
        assert "--study" not in argv, "the queue worker takes no --study"
    args = _parse(argv, capsys)
    if name == "dashboard":
        assert args.allow_remote or is_loopback(args.host), argv


def _expand(argv: list[str], values: dict[str, str], pattern: re.Pattern[str]) -> list[str]:
    return [pattern.sub(lambda m: values[m.group(1)], a) for a in argv]


# ---- compose ------------------------------------------------------------------------------


def test_compose_interpolates_only_what_env_example_defines(compose: dict[str, Any]) -> None:
    used = set(_COMPOSE_VAR.findall((DOCKER / "compose.yaml").read_text()))
    defined = set(_env_example())
    assert used <= defined, f"used in compose.yaml, missing in .env.example: {used - defined}"
    assert defined <= used, f"in .env.example, used nowhere: {defined - used}"


@pytest.mark.parametrize("service", OCPTUNE_SERVICES)
def test_compose_commands_are_ocptune_commands(
    compose: dict[str, Any], service: str, capsys: pytest.CaptureFixture[str]
) -> None:
    spec = compose["services"][service]
    assert spec["build"]["dockerfile"] == "docker/Dockerfile"
    argv = _expand(spec["command"], _env_example(), _COMPOSE_VAR)
    _check_command(argv, capsys)


def test_compose_services_share_the_database_and_the_artifacts(compose: dict[str, Any]) -> None:
    services = compose["services"]
    health = services["postgres"]["healthcheck"]
    assert "pg_isready" in " ".join(health["test"])
    assert "artifacts" in compose["volumes"]
    for name in OCPTUNE_SERVICES:
        spec = services[name]
        assert spec["depends_on"]["postgres"]["condition"] == "service_healthy", name
        assert "artifacts:/artifacts" in spec["volumes"], name
        assert "--artifacts" not in spec["command"] or "/artifacts" in spec["command"], name
        env = spec["environment"]
        assert env["OCPTUNE_STORAGE"] == "${OCPTUNE_STORAGE}", name
    assert STORAGE_ENV == "OCPTUNE_STORAGE"  # every command opens it without --storage
    for name in OCPTUNE_SERVICES:  # the URL holds the password; argv is visible to `ps`
        assert not any("STORAGE" in str(a) for a in services[name]["command"]), name
    # a service to scale must not pin a name or a host port
    worker = services["worker"]
    assert "container_name" not in worker and "ports" not in worker


def test_compose_ports(compose: dict[str, Any]) -> None:
    services = compose["services"]
    assert services["api"]["ports"] == [f"{API_PORT}:{API_PORT}"]
    # the dashboard: published on the host's loopback only, at the port it listens on
    dashboard = services["dashboard"]
    argv = dashboard["command"]
    assert argv[argv.index("--port") + 1] == str(DASHBOARD_PORT)
    assert dashboard["ports"] == [f"127.0.0.1:{DASHBOARD_PORT}:{DASHBOARD_PORT}"]
    assert _subcommands()["dashboard"].get_default("port") == DASHBOARD_PORT
    api = services["api"]["command"]
    assert api[api.index("--port") + 1] == str(API_PORT)


def test_env_example_storage_url_matches_the_postgres_service(compose: dict[str, Any]) -> None:
    env = _env_example()
    url = sqlalchemy.make_url(env["OCPTUNE_STORAGE"])
    assert url.get_backend_name() == "postgresql"
    assert url.host in compose["services"], "the URL's host must be a compose service"
    assert (url.username, url.password, url.database, url.port) == (
        env["POSTGRES_USER"],
        env["POSTGRES_PASSWORD"],
        env["POSTGRES_DB"],
        5432,
    )


# ---- Kubernetes ----------------------------------------------------------------------------


def test_k8s_objects(k8s: dict[tuple[str, str], dict[str, Any]]) -> None:
    kinds = {kind for kind, _ in k8s}
    assert {"Deployment", "Service", "Job", "Secret", "PersistentVolumeClaim"} <= kinds
    job = k8s["Job", "ocptune-worker"]
    assert job["spec"]["parallelism"] >= 1


@pytest.mark.parametrize(
    ("kind", "name"), [("Deployment", "ocptune-api"), ("Job", "ocptune-worker")]
)
def test_k8s_commands_are_ocptune_commands(
    k8s: dict[tuple[str, str], dict[str, Any]],
    kind: str,
    name: str,
    capsys: pytest.CaptureFixture[str],
) -> None:
    container = _container(k8s[kind, name])
    assert "command" not in container, "the image's ENTRYPOINT is ocptune: only args"
    assert not any("STORAGE" in a for a in container["args"]), "the URL's password in argv"
    env = {e["name"] for e in container["env"]}
    used = set(_K8S_VAR.findall(" ".join(container["args"])))
    assert used <= env, f"$(...) of names the container does not have: {used - env}"
    argv = _expand(container["args"], {v: "value" for v in used}, _K8S_VAR)
    _check_command(argv, capsys)
    if kind == "Job":
        # a Job completes when its pods have ended: a queue worker ends only when idle
        idle_exit = _parse(argv, capsys).idle_exit
        assert idle_exit is not None, f"the Job's workers wait for ever: no --idle-exit in {argv}"
        assert math.isfinite(idle_exit) and idle_exit > 0, argv


def test_k8s_env_and_ports_agree_with_compose(
    k8s: dict[tuple[str, str], dict[str, Any]], compose: dict[str, Any]
) -> None:
    secret = k8s["Secret", "ocptune"]
    keys = set(secret["stringData"])
    assert keys <= set(_env_example()), keys
    for kind, name, service in (
        ("Deployment", "ocptune-api", "api"),
        ("Job", "ocptune-worker", "worker"),
    ):
        container = _container(k8s[kind, name])
        env = {e["name"]: e for e in container["env"]}
        # the same names as the compose service, the secrets from the Secret
        assert set(env) >= set(compose["services"][service]["environment"]), name
        for item in env.values():
            ref = item.get("valueFrom", {}).get("secretKeyRef")
            if ref is not None:
                assert ref["name"] == "ocptune" and ref["key"] in keys, item
        mount = {m["name"]: m["mountPath"] for m in container["volumeMounts"]}
        assert mount["artifacts"] == "/artifacts"
        assert env.get("OCPTUNE_ARTIFACTS", {"value": "/artifacts"})["value"] == "/artifacts"
    api = _container(k8s["Deployment", "ocptune-api"])
    assert set(e["name"] for e in api["env"]) == API_ENV
    assert api["args"][api["args"].index("--port") + 1] == str(API_PORT)
    (port,) = api["ports"]
    assert port["containerPort"] == API_PORT
    (service_port,) = k8s["Service", "ocptune-api"]["spec"]["ports"]
    assert service_port["port"] == API_PORT and service_port["targetPort"] == port["name"]
    assert set(compose["services"]["api"]["environment"]) == API_ENV


def test_api_settings_read_the_agreed_names() -> None:
    """The API's settings class reads the names compose and k8s set."""
    settings = importlib.import_module("ocptune.service.api.settings")
    names = set()
    for value in vars(settings).values():
        fields = getattr(value, "model_fields", None)
        if (
            isinstance(value, type)
            and fields
            and "env_prefix" in getattr(value, "model_config", {})
        ):
            prefix = value.model_config.get("env_prefix", "")
            for field, info in fields.items():
                alias = info.validation_alias if isinstance(info.validation_alias, str) else None
                names.add((alias or prefix + field).upper())
    assert API_ENV <= names, f"the API's settings read {sorted(names)}, not all of {API_ENV}"


# ---- the image -----------------------------------------------------------------------------


def test_dockerfile_installs_every_package_and_runs_ocptune_as_non_root() -> None:
    text = (DOCKER / "Dockerfile").read_text()
    lines = [line.strip() for line in text.splitlines() if line.strip() and line[0] != "#"]
    assert lines[0] == "FROM python:3.11-slim"
    copied = {line.split()[1] for line in lines if line.startswith("COPY ")}
    copied |= {p for line in lines if line.startswith("COPY ") for p in line.split()[1:-1]}
    pyproject = tomllib.loads((ROOT / "pyproject.toml").read_text())
    folders = set(pyproject["tool"]["setuptools"]["package-dir"].values())
    assert folders | {"pyproject.toml", pyproject["project"]["readme"]} <= copied
    # the README's install step (`pip install -e .`) without -e: no source tree to edit
    assert "pip install -e ." in (ROOT / "README.md").read_text()
    assert any(re.search(r"\bpip install (--\S+ )*\.(\s|$)", line) for line in lines), lines
    users = [line.split()[1] for line in lines if line.startswith("USER ")]
    assert users and users[-1] not in ("root", "0")
    assert 'ENTRYPOINT ["ocptune"]' in lines
    exposed = {int(p) for line in lines if line.startswith("EXPOSE ") for p in line.split()[1:]}
    assert exposed == {API_PORT, DASHBOARD_PORT}
