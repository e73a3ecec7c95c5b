"""Where the project finds its agents: plugin packages named by entry points.

A plugin package holds one folder per agent (``<package>/<name>/``). The harness looks in each
folder for a module per role, found by file name without importing anything:

* ``agent.py``: the agent (``harness.runtime.agent_api.agent`` registers it);
* ``mock.py``: the mock LLM's reader of the agent's prompts (``cache.llm.mock_kit``);
* ``train.py``: its trainers (``TRAINERS``: name -> function, the ones the suite calls);
* ``cli.py``: its commands (``COMMANDS``, ``TRAIN``: click commands of ``harness``).

The built-in agents are the package ``agents``, declared in ``pyproject.toml`` under
``[project.entry-points."vln_nf_harness.plugins"]``. Another installed distribution adds its
package the same way (``my_agents = "my_agents"``), and its agents replay, get goldens and
table rows with no file of this project edited. Nothing below the command line names a
plugin package: this module reads their names from the installed distributions.
"""

from __future__ import annotations

import importlib
import importlib.util
from functools import cache, lru_cache
from importlib.metadata import entry_points
from pathlib import Path
from typing import Any

from harness.core.errors import HarnessError

#: The entry-point group whose values are plugin package names.
GROUP = "vln_nf_harness.plugins"


@lru_cache(maxsize=1)
def plugin_packages() -> tuple[str, ...]:
    """The plugin packages of every installed distribution, in entry-point name order."""
    eps = sorted(entry_points(group=GROUP), key=lambda ep: (ep.name, ep.value))
    pkgs = tuple(dict.fromkeys(ep.value.strip() for ep in eps))
    if not pkgs:
        raise HarnessError(f"no agent packages are installed (entry-point group {GROUP!r} is "
                           "empty): install the project, e.g. `pip install -e .`")
    return pkgs


def _folders(package: str) -> list[Path]:
    spec = importlib.util.find_spec(package)
    if spec is None or not spec.submodule_search_locations:
        raise HarnessError(f"plugin package {package!r} (entry point of {GROUP!r}) cannot be "
                           "found on the Python path")
    return [Path(loc) for loc in spec.submodule_search_locations]


@cache
def role_modules(role: str) -> dict[str, str]:
    """Agent folder name -> ``<package>.<name>.<role>`` for every folder of every plugin
    package that has ``<role>.py`` (folders starting with ``_`` are private). Two packages
    with a folder of one name is an error naming both."""
    out: dict[str, str] = {}
    for pkg in plugin_packages():
        for loc in _folders(pkg):
            for p in sorted(loc.iterdir()):
                if not p.is_dir() or p.name.startswith(("_", ".")):
                    continue
                if not (p / f"{role}.py").is_file():
                    continue
                mod = f"{pkg}.{p.name}.{role}"
                if p.name in out and out[p.name] != mod:
                    raise HarnessError(f"agent {p.name!r} is defined twice: {out[p.name]} and "
                                       f"{mod}")
                out[p.name] = mod
    return out


def role_files(role: str) -> list[Path]:
    """The files of ``role_modules(role)``, in module order (what a hash of them covers)."""
    files = []
    for mod in sorted(role_modules(role).values()):
        spec = importlib.util.find_spec(mod)
        if spec is None or spec.origin is None:
            raise HarnessError(f"{mod} cannot be found on the Python path")
        files.append(Path(spec.origin))
    return files


def collect(role: str, attr: str) -> dict[str, Any]:
    """The name -> value maps that the ``role`` modules export as ``attr`` (``TRAINERS`` of
    ``train.py``, ``COMMANDS`` of ``cli.py``), merged; a name two agents define is an
    error naming the second module. Imports those modules."""
    out: dict[str, Any] = {}
    for mod in role_modules(role).values():
        for name, value in getattr(importlib.import_module(mod), attr, {}).items():
            if name in out:
                raise HarnessError(f"{attr} {name!r} is defined by two agents ({mod})")
            out[name] = value
    return out


def clear() -> None:
    """Forget what was found (a test that installs a plugin package calls this)."""
    plugin_packages.cache_clear()
    role_modules.cache_clear()
