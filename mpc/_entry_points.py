"""Registries that also hold the entry points of installed packages, loaded lazily.

An installed Python package may declare, in its ``pyproject.toml``::

    [project.entry-points."ocptune.scenarios"]
    cartpole = "my_package.scenarios:cartpole"      # a factory returning a Scenario
    [project.entry-points."ocptune.models"]
    cartpole = "my_package.models:cartpole_setup"   # a factory returning a ModelSetup

:class:`Registry` is a mapping of names to factories: the entries registered in this
process first, then the entry points of the group (their names are listed without importing
anything; an entry point is imported when it is first looked up, and a broken one raises an
error naming it, never hiding the others). The entry points are read again when
``sys.path`` changes.
"""

from __future__ import annotations

import importlib.metadata
import logging
import sys
from collections.abc import Callable, Iterator, MutableMapping
from typing import Any

__all__ = ["Registry"]

logger = logging.getLogger(__name__)


class Registry(MutableMapping[str, Any]):
    """Names -> factories: own entries, then the entry points of ``group``.

    Parameters
    ----------
    group : str
        The entry-point group, e.g. ``"ocptune.scenarios"``.
    own : dict
        The entries registered in code (builtin ones first).
    broken : callable
        ``(message) -> Exception`` raised when an entry point fails to load.
    what : str
        ``"scenario"`` or ``"model"``, for messages.
    """

    def __init__(
        self,
        group: str,
        own: dict[str, Any],
        *,
        broken: Callable[[str], Exception],
        what: str,
    ) -> None:
        self.group = group
        self._own = own
        self._broken = broken
        self._what = what
        self._eps: dict[str, importlib.metadata.EntryPoint] = {}
        self._eps_path: tuple[str, ...] | None = None
        self._loaded: dict[str, Any] = {}

    # ---- entry points -------------------------------------------------------------

    def entry_points(self) -> dict[str, importlib.metadata.EntryPoint]:
        """The group's entry points by name (read again when ``sys.path`` changed)."""
        path = tuple(sys.path)
        if path != self._eps_path:
            found: dict[str, importlib.metadata.EntryPoint] = {}
            try:
                eps = importlib.metadata.entry_points(group=self.group)
            except Exception:  # a broken distribution's metadata must not hide the others
                logger.warning("reading the %s entry points failed", self.group, exc_info=True)
                eps = importlib.metadata.EntryPoints(())
            for ep in eps:
                if ep.name in found and found[ep.name].value != ep.value:
                    logger.warning(
                        "two %s entry points named %r (%s, %s): the first is used",
                        self.group, ep.name, found[ep.name].value, ep.value,
                    )  # fmt: skip
                found.setdefault(ep.name, ep)
            self._eps, self._eps_path = found, path
            self._loaded = {k: v for k, v in self._loaded.items() if k in found}
        return self._eps

    def describe_entry_point(self, name: str) -> str:
        """``'name = module:attr' (entry point of the installed package dist 1.0)``."""
        ep = self.entry_points()[name]
        dist = getattr(ep, "dist", None)
        origin = f" of the installed package {dist.name} {dist.version}" if dist else ""
        return f"the {self.group} entry point {name!r} = {ep.value!r}{origin}"

    def is_entry_point(self, name: str) -> bool:
        return name not in self._own and name in self.entry_points()

    def _load(self, name: str) -> Any:
        if name in self._loaded:
            return self._loaded[name]
        ep = self.entry_points()[name]
        try:
            obj = ep.load()
        except Exception as e:
            raise self._broken(
                f"{self.describe_entry_point(name)} failed to load ({type(e).__name__}: {e}); "
                f"fix or uninstall that package to use {self._what} {name!r}."
            ) from e
        if not callable(obj):
            raise self._broken(
                f"{self.describe_entry_point(name)} is not a function returning a "
                f"{self._what}; fix or uninstall that package."
            )
        self._loaded[name] = obj
        return obj

    # ---- mapping ------------------------------------------------------------------

    def __getitem__(self, name: str) -> Any:
        if name in self._own:
            return self._own[name]
        if name in self.entry_points():
            return self._load(name)
        raise KeyError(name)

    def __contains__(self, name: object) -> bool:
        return isinstance(name, str) and (name in self._own or name in self.entry_points())

    def __iter__(self) -> Iterator[str]:
        yield from self._own
        for name in self.entry_points():
            if name not in self._own:
                yield name

    def __len__(self) -> int:
        return sum(1 for _ in self)

    def __setitem__(self, name: str, factory: Any) -> None:
        self._own[name] = factory

    def __delitem__(self, name: str) -> None:
        del self._own[name]

    def __repr__(self) -> str:
        return f"Registry({self.group!r}, {list(self)!r})"
