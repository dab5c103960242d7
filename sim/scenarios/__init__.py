"""The scenario registry. Register your own with :func:`register_scenario`.

Options (the keyword parameters of a scenario's factory, e.g. ``plant="rk4"`` or
``n_runs=1``) are checked here, before the factory runs, so that a wrong one is reported in
the words of the scenario — which option, which scenario, which options it takes and of
what type — and never as a Python ``TypeError`` from inside the factory.

Besides the registered names, every function here takes

- ``package:<sha256>``: a problem package in this machine's cache
  (:func:`ocptune.sim.problems.install_archive`; a worker fetches it from the study's
  storage), and
- a path to a problem package: anything with a ``/``, ending in ``.zip``, or an existing
  directory (:func:`ocptune.sim.problems.load_package`).

A package's scenario takes the options ``plant`` (``"fmu"`` or ``"rk4"``; a package with
``kind = "model"`` has no such option), ``duration`` and ``plant_parameters``.

Installed packages add scenarios in every process through the ``ocptune.scenarios``
entry-point group (``name = "module:factory"``, a factory returning a :class:`Scenario`,
keyword options allowed); they are listed by name and imported when first looked up, and a
broken one raises an error naming it (see :mod:`ocptune.mpc._entry_points`).
"""

from __future__ import annotations

import dataclasses
import functools
import inspect
import logging
import os
import pathlib
import types
import typing
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

from ocptune.mpc._entry_points import Registry
from ocptune.sim.errors import (
    InvalidScenarioError,
    PackageError,
    SimError,
    UnknownScenarioError,
)
from ocptune.sim.scenario import Scenario
from ocptune.sim.scenarios.oos import PLANTS, hybrid_scenario, tracking_scenario
from ocptune.sim.scenarios.pendulum import pendulum_scenario

__all__ = [
    "PLANT_WORDS",
    "SCENARIOS",
    "PlantInfo",
    "check_options",
    "get_scenario",
    "is_package_name",
    "package_of",
    "plant_info",
    "register_scenario",
    "scenario_names",
    "scenario_options",
]

logger = logging.getLogger(__name__)

#: the builtin and registered scenarios, then the ``ocptune.scenarios`` entry points;
#: partials, not lambdas: their signatures tell which options a scenario takes
SCENARIOS: Registry = Registry(
    "ocptune.scenarios",
    {
        "oos_tracking": tracking_scenario,
        "oos_hybrid": hybrid_scenario,
        "oos_hybrid_offset": functools.partial(
            hybrid_scenario, offset=(0.4, -0.3, 0.25), name="oos_hybrid_offset"
        ),
        "pendulum1": functools.partial(pendulum_scenario, "pendulum1"),
        "pendulum3": functools.partial(pendulum_scenario, "pendulum3"),
    },
    broken=InvalidScenarioError,
    what="scenario",
)

#: the plant of each scenario without a ``plant`` option, by the name ``--plant`` would
#: give it (``rk4``: the prediction model integrated by RK4)
_FIXED_PLANTS: dict[str, str] = {"pendulum1": "rk4", "pendulum3": "rk4"}

#: what each plant name means, for tables
PLANT_WORDS = {
    "fmu": "the servicer FMU: actuator lag and saturation, mass/inertia mismatch",
    "rk4": "the prediction model integrated by RK4, 10 steps per control period",
}


def register_scenario(
    name: str, factory: Callable[..., Scenario], *, plant: str | None = None
) -> None:
    """Register a scenario factory under ``name`` (refuses to overwrite).

    ``plant`` names the plant of a factory without a ``plant`` option, for listings (e.g.
    ``"rk4"``); a factory with the option tells its default itself.
    """
    if name in SCENARIOS:
        raise InvalidScenarioError(f"A scenario named {name!r} is already registered.")
    SCENARIOS[name] = factory
    if plant is not None:
        _FIXED_PLANTS[name] = plant


def scenario_names() -> list[str]:
    """Every scenario name to list: builtin, registered, then entry points (by name only:
    nothing is imported)."""
    return list(SCENARIOS)


def _is_entry_point(name: str) -> bool:
    return isinstance(SCENARIOS, Registry) and SCENARIOS.is_entry_point(name)


def is_package_name(name: str) -> bool:
    """Whether ``name`` names a problem package rather than a registered scenario:
    ``package:<sha256>``, a path (with ``/``, or ending in ``.zip``), or an existing
    directory. A registered name wins."""
    if not isinstance(name, str) or name in SCENARIOS:
        return False
    return (
        name.startswith("package:")
        or "/" in name
        or os.sep in name
        or name.endswith(".zip")
        or os.path.isdir(name)
    )


_PACKAGES: dict[Any, Any] = {}  # loaded packages: by checksum, or by path and file stamps


def _stamp(path: pathlib.Path) -> tuple[Any, ...]:
    """What changes when a package's files change (names, sizes, modification times)."""
    if path.is_file():
        st = path.stat()
        return (st.st_size, st.st_mtime_ns)
    out = []
    for dirpath, dirs, files in os.walk(path):
        dirs[:] = sorted(d for d in dirs if d not in ("__pycache__", ".git"))
        for f in sorted(files):
            try:
                st = os.stat(os.path.join(dirpath, f))
            except OSError:
                continue
            out.append(
                (os.path.relpath(os.path.join(dirpath, f), path), st.st_size, st.st_mtime_ns)
            )
    return tuple(out)


def package_of(name: str) -> Any:
    """The :class:`~ocptune.sim.problems.ProblemPackage` a package name or path stands for
    (loaded once per process while its files stay the same).

    Raises
    ------
    UnknownScenarioError
        ``package:<sha256>`` not in this machine's cache, or a path that does not exist.
    PackageError
        The package is invalid (the message names the file and the field).
    """
    from ocptune.sim.problems import cache_dir, installed, load_package

    if name.startswith("package:"):
        sha = name.split(":", 1)[1].strip().lower()
        if len(sha) != 64 or any(c not in "0123456789abcdef" for c in sha):
            raise UnknownScenarioError(
                f"{name!r} is not a problem package name: `package:` takes the package's "
                "sha256 checksum (64 hex digits)."
            )
        key: Any = ("sha", sha)
        if key in _PACKAGES:
            return _PACKAGES[key]
        root = installed(sha)
        if root is None:
            raise UnknownScenarioError(
                f"problem package {sha[:12]} is not in this machine's cache ({cache_dir()}): a "
                "worker fetches it from the study's storage; elsewhere, give the package's "
                "path instead."
            )
        pkg = load_package(root)
        if pkg.checksum != sha:
            raise PackageError(
                pkg.spec.label,
                "",
                f"the cached copy of package {sha[:12]} was changed (its checksum is now "
                f"{pkg.checksum[:12]}); delete {root} so that it is fetched again",
            )
        _PACKAGES[key] = pkg
        return pkg
    path = pathlib.Path(name).expanduser()
    if not path.exists():
        raise UnknownScenarioError(
            f"Unknown scenario {name!r}: no such problem package (a directory with "
            "ocptune.toml, or a .zip of one)."
        )
    key = ("path", str(path.resolve()), _stamp(path))
    if key not in _PACKAGES:
        _PACKAGES[key] = load_package(path)
    return _PACKAGES[key]


def _package_factory(pkg: Any) -> Callable[..., Scenario]:
    """A factory with the package scenario's options as its signature (checked here)."""
    if pkg.spec.plant.kind == "fmu":

        def package_scenario(
            *,
            plant: str = "fmu",
            duration: float | None = None,
            plant_parameters: dict[str, float] | None = None,
        ) -> Scenario:
            return pkg.scenario(plant=plant, duration=duration, plant_parameters=plant_parameters)

        return package_scenario

    def model_package_scenario(*, duration: float | None = None) -> Scenario:
        return pkg.scenario(duration=duration)

    return model_package_scenario


def _factory(name: str) -> Callable[..., Scenario]:
    try:
        return SCENARIOS[name]
    except KeyError:
        pass
    if is_package_name(name):
        return _package_factory(package_of(name))
    raise UnknownScenarioError(
        f"Unknown scenario {name!r}. Valid scenarios: {', '.join(sorted(SCENARIOS))}; or a "
        "problem package: its path (a directory with ocptune.toml, or a .zip) or "
        "package:<sha256>."
    ) from None


def _parameters(name: str) -> list[inspect.Parameter] | None:
    """The keyword parameters of the factory (its options); None for ``**kwargs``."""
    params = inspect.signature(_factory(name)).parameters.values()
    if any(p.kind is inspect.Parameter.VAR_KEYWORD for p in params):
        return None
    return [
        p
        for p in params
        if p.kind in (inspect.Parameter.KEYWORD_ONLY, inspect.Parameter.POSITIONAL_OR_KEYWORD)
    ]


def scenario_options(name: str) -> dict[str, Any] | None:
    """The options scenario ``name`` takes, with their defaults (keyword parameters of its
    factory); ``None`` if the factory takes ``**kwargs`` and so cannot tell.

    Raises :class:`~sim.errors.UnknownScenarioError` for an unregistered name.
    """
    params = _parameters(name)
    if params is None:
        return None
    return {p.name: None if p.default is inspect.Parameter.empty else p.default for p in params}


@dataclass(frozen=True, kw_only=True)
class PlantInfo:
    """The plant of a scenario: ``default`` its name (``fmu``, ``rk4``; None: not known),
    ``choices`` the names its ``plant`` option takes (empty: the plant is fixed)."""

    default: str | None
    choices: tuple[str, ...]

    def describe(self) -> str:
        """E.g. ``"fmu (or rk4)"``, ``"rk4"``, ``"its own"``."""
        if self.default is None:
            return "its own"
        others = [c for c in self.choices if c != self.default]
        return self.default + (f" (or {', '.join(others)})" if others else "")


def plant_info(name: str) -> PlantInfo:
    """Which plant scenario ``name`` runs against and whether its ``plant`` option chooses.

    Raises :class:`~sim.errors.UnknownScenarioError` for an unregistered name.
    """
    if is_package_name(name):
        pkg = package_of(name)
        others = pkg.plant_choices if len(pkg.plant_choices) > 1 else ()
        return PlantInfo(default=pkg.default_plant, choices=tuple(others))
    options = scenario_options(name)
    if options is not None and "plant" in options:
        default = options["plant"]
        return PlantInfo(default=default, choices=tuple(PLANTS))
    return PlantInfo(default=_FIXED_PLANTS.get(name), choices=())


# ---- option types -----------------------------------------------------------------------


def _hints(name: str) -> dict[str, Any]:
    """The factory's type hints by option name; {} where they cannot be resolved."""
    factory: Any = _factory(name)
    while isinstance(factory, functools.partial):
        factory = factory.func
    try:
        return typing.get_type_hints(factory)
    except Exception:  # a user's factory with unresolvable annotations: types unchecked
        logger.debug("type hints of scenario %r not resolved", name, exc_info=True)
        return {}


def _accepts(hint: Any, value: Any) -> bool:
    """Whether ``value`` fits ``hint`` at its outer level (element types are not checked:
    JSON-ness is the spec's business, meaning the factory's)."""
    if hint is Any or hint is inspect.Parameter.empty:
        return True
    if hint is None or hint is type(None):
        return value is None
    origin = typing.get_origin(hint)
    if origin is typing.Union or origin is types.UnionType:
        return any(_accepts(arg, value) for arg in typing.get_args(hint))
    base = origin or hint
    if base is typing.Literal:
        return value in typing.get_args(hint)
    if base is bool:
        return isinstance(value, bool)
    if base is int:
        return isinstance(value, int) and not isinstance(value, bool)
    if base is float:
        return isinstance(value, int | float) and not isinstance(value, bool)
    if base in (dict, Mapping):
        return isinstance(value, Mapping)
    if base in (tuple, list, Sequence):
        return isinstance(value, list | tuple)
    if isinstance(base, type):
        return isinstance(value, base)
    return True  # a hint this check does not read: the factory judges


def _in_words(hint: Any) -> str:
    """A type hint as a user reads it: ``an integer``, ``a number or null``."""
    if hint is None or hint is type(None):
        return "null"
    origin = typing.get_origin(hint)
    if origin is typing.Union or origin is types.UnionType:
        return " or ".join(_in_words(arg) for arg in typing.get_args(hint))
    base = origin or hint
    words = {
        bool: "true or false",
        int: "an integer",
        float: "a number",
        str: "a string",
        dict: "a mapping of names to values",
        Mapping: "a mapping of names to values",
        tuple: "a list of values",
        list: "a list of values",
        Sequence: "a list of values",
    }
    return words.get(base, getattr(base, "__name__", str(base)))


def _value_in_words(value: Any) -> str:
    kind = {
        bool: "true/false",
        int: "an integer",
        float: "a number",
        str: "a string",
        dict: "a mapping",
        list: "a list",
        tuple: "a list",
        type(None): "null",
    }.get(type(value), type(value).__name__)
    return f"{value!r} ({kind})"


def check_options(name: str, options: Mapping[str, Any]) -> None:
    """Refuse an option scenario ``name`` does not take, or a value of the wrong type
    (:class:`InvalidScenarioError` naming the option, the scenario and its options with
    their types); a ``**kwargs`` factory is not checked here."""
    params = _parameters(name)
    if params is None:
        return
    accepted = {p.name: p for p in params}
    unknown = sorted(set(options) - set(accepted))
    if unknown:
        raise InvalidScenarioError(
            f"Scenario {name!r} takes no option {', '.join(map(repr, unknown))}; its options: "
            f"{_options_in_words(name) or 'none'}."
        )
    hints = _hints(name)
    for key, value in options.items():
        hint = hints.get(key, inspect.Parameter.empty)
        if hint is inspect.Parameter.empty:
            default = accepted[key].default
            if isinstance(default, bool | int | float | str):
                hint = type(default)  # an unannotated option: the type of its default
        if not _accepts(hint, value):
            raise InvalidScenarioError(
                f"Scenario {name!r}: option `{key}` must be {_in_words(hint)}, but got "
                f"{_value_in_words(value)}."
            )


def _options_in_words(name: str) -> str:
    """``duration (a number, default 2.0), n_runs (an integer, default 3), ...``."""
    params = _parameters(name) or []
    hints = _hints(name)
    parts = []
    for p in sorted(params, key=lambda p: p.name):
        hint = hints.get(p.name)
        kind = "" if hint is None or hint is Any else _in_words(hint)
        default = "" if p.default is inspect.Parameter.empty else f"default {p.default!r}"
        detail = ", ".join(s for s in (kind, default) if s)
        parts.append(f"{p.name} ({detail})" if detail else p.name)
    return ", ".join(parts)


def get_scenario(name: str, /, **options: Any) -> Scenario:
    """Build scenario ``name`` with ``options`` (e.g. ``plant="rk4"``).

    ``name`` is a registered name, an ``ocptune.scenarios`` entry point, a problem
    package's path or ``package:<sha256>`` (see the module docstring). A package's plant
    is not started here (the plant factory is lazy).

    Raises
    ------
    UnknownScenarioError
        ``name`` is not registered (the message lists the registered ones), or names a
        package that is not in this machine's cache or a path that does not exist.
    PackageError
        The problem package is invalid (the message names the file and the field).
    InvalidScenarioError
        An option the scenario does not take, a value of the wrong type, or one the
        scenario refuses; the message names the scenario and the options given. A broken
        entry point (the message names it).
    """
    factory = _factory(name)
    check_options(name, options)
    if _is_entry_point(name):
        return _from_entry_point(name, factory, options)
    if not options:
        return factory()  # an error now is a bug of the factory: let it show
    given = ", ".join(f"{k}={v!r}" for k, v in options.items())
    defaults = scenario_options(name) or {}
    # the options that make it another scenario than the default one (Scenario.options)
    other = {k: v for k, v in options.items() if k not in defaults or defaults[k] != v}
    try:
        scenario = factory(**options)
        return dataclasses.replace(scenario, options=other) if other else scenario
    except PackageError:
        raise
    except InvalidScenarioError as exc:
        text = str(exc).rstrip().rstrip(".")
        if name in text:  # "Scenario 'pendulum1' has no initial state"
            raise InvalidScenarioError(f"{text} (options given: {given}).") from None
        raise InvalidScenarioError(f"Scenario {name!r} with {given}: {text}.") from None
    except SimError:
        raise
    except (TypeError, ValueError) as exc:  # a value of the right type the factory refuses
        logger.debug("scenario %r refused %s", name, given, exc_info=True)
        text = str(exc).rstrip().rstrip(".")
        raise InvalidScenarioError(
            f"Scenario {name!r} cannot be built with {given}: {text}."
        ) from None


def _from_entry_point(name: str, factory: Callable[..., Scenario], options: Any) -> Scenario:
    where = SCENARIOS.describe_entry_point(name)
    try:
        scenario = factory(**options)
    except SimError:
        raise
    except Exception as exc:
        raise InvalidScenarioError(f"{where} failed: {type(exc).__name__}: {exc}") from exc
    if not isinstance(scenario, Scenario):
        raise InvalidScenarioError(
            f"{where} returned {type(scenario).__name__}, not a Scenario "
            "(ocptune.sim.scenario.Scenario)."
        )
    return scenario
