"""Factories registered by name: agents, LLM backends and perception backends.

One ``Registry`` per role. A module registers a factory with ``@REGISTRY.register("name")``;
modules that register built-in factories are imported on first lookup (``modules``), or only
when their one name is asked for (``lazy``), so importing the registry stays light.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable, Mapping, Sequence
from typing import Any, Generic, TypeVar

from harness.core.errors import HarnessError

F = TypeVar("F", bound=Callable[..., Any])


class Registry(Generic[F]):
    """Name -> factory for one role.

    what: the role in messages ("agent", "LLM backend", ...).
    error: raised for an unknown name (a HarnessError subclass of the role's package).
    modules: imported before every lookup (they register the built-ins).
    lazy: name -> module that registers that name, imported only when it is asked for.
    """

    def __init__(self, what: str, error: type[HarnessError] = HarnessError,
                 modules: Sequence[str] = (), lazy: Mapping[str, str] | None = None) -> None:
        self.what = what
        self.error = error
        self.modules = tuple(modules)
        self.lazy = dict(lazy or {})
        self._factories: dict[str, F] = {}

    def register(self, name: str) -> Callable[[F], F]:
        """Decorator: register ``factory`` under ``name`` (a second, different one is an error)."""

        def deco(factory: F) -> F:
            if name in self._factories and self._factories[name] is not factory:
                raise ValueError(f"{self.what} {name!r} is registered twice")
            self._factories[name] = factory
            return factory

        return deco

    def _load(self, name: str | None = None) -> None:
        for mod in self.modules:
            importlib.import_module(mod)
        if name is not None and name not in self._factories and name in self.lazy:
            importlib.import_module(self.lazy[name])

    def names(self) -> list[str]:
        self._load()
        return sorted(set(self._factories) | set(self.lazy))

    def get(self, name: str) -> F:
        """The factory registered as ``name``; an unknown name raises ``error`` listing the
        known ones."""
        self._load(name)
        try:
            return self._factories[name]
        except KeyError:
            raise self.error(f"unknown {self.what} {name!r}; known {self.what}s: "
                             f"{', '.join(self.names())}") from None
