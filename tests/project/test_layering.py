"""The floors of the code base import one way (``docs/layout.md``).

Every module of ``harness``, ``cache``, ``agents`` and ``fixtures`` sits on one floor; an
import (at module level, inside a function, or under ``TYPE_CHECKING``: every ``import``
statement counts) may name its own floor or one below, never one above, and no set of modules
imports itself round in a circle. click is imported only by the command-line floor.
"""

from __future__ import annotations

import ast
from pathlib import Path

import networkx as nx
import pytest
from where import REPO

TOP = REPO
PACKAGES = ("harness", "cache", "agents", "fixtures")

#: From the ground up. A module's floor is that of the longest prefix naming it (``=name``:
#: that module alone, not the modules below it).
FLOORS: tuple[tuple[str, tuple[str, ...]], ...] = (
    ("core", ("=harness", "harness.core")),
    ("world", ("harness.world", "fixtures", "fixtures.generate", "fixtures.geometry",
               "fixtures.layout", "fixtures.render", "fixtures.vocab")),
    ("references", ("harness.references",)),
    ("engine", ("harness.engine",)),
    ("cache", ("cache",)),
    ("runtime", ("harness.runtime", "fixtures.shipped")),
    ("agents", ("agents",)),
    ("scoring", ("harness.scoring",)),
    ("dataset", ("harness.dataset",)),
    ("reports", ("harness.reports",)),
    # an agent's trainer runs replays and scores them, as the suite does
    ("suite", ("harness.suite", "fixtures.golden", "fixtures.checkpoints",
               "fixtures.real_llm", "agents.duet.train",
               "agents.roam.train")),
    ("cli", ("harness.cli", "agents.duet.cli", "agents.roam.cli")),
)
RANK = {name: i for i, (name, _) in enumerate(FLOORS)}


def _modules() -> dict[str, Path]:
    mods = {}
    for pkg in PACKAGES:
        for p in sorted((TOP / pkg).rglob("*.py")):
            parts = p.relative_to(TOP).with_suffix("").parts
            name = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
            mods[name] = p
    return mods


def floor_of(module: str) -> str:
    best, floor = -1, None
    for name, prefixes in FLOORS:
        for pre in prefixes:
            exact = pre.startswith("=")
            pre = pre.lstrip("=")
            hit = module == pre or (not exact and module.startswith(pre + "."))
            if hit and len(pre) > best:
                best, floor = len(pre), name
    assert floor is not None, f"{module} sits on no floor: add it to FLOORS"
    return floor


def imports(path: Path, module: str, known: dict[str, Path]) -> list[tuple[int, str]]:
    """(line, imported project module) of every import statement in ``path``."""
    package = module if path.name == "__init__.py" else module.rpartition(".")[0]

    def resolve(name: str) -> str | None:
        while name and name not in known:
            name = name.rpartition(".")[0]
        return name or None

    out = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            for a in node.names:
                if (m := resolve(a.name)) and m != module:
                    out.append((node.lineno, m))
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                up = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join([*up, base] if base else up)
            for a in node.names:
                m = resolve(f"{base}.{a.name}") or resolve(base)
                if m and m != module:
                    out.append((node.lineno, m))
    return out


def _graph() -> tuple[dict[str, Path], dict[str, list[tuple[int, str]]]]:
    mods = _modules()
    return mods, {m: imports(p, m, mods) for m, p in mods.items()}


def test_every_import_runs_down_or_level() -> None:
    mods, edges = _graph()
    up = [f"{mods[m].relative_to(TOP)}:{line}: {m} ({floor_of(m)}) imports {t} ({floor_of(t)})"
          for m, targets in edges.items() for line, t in targets
          if RANK[floor_of(t)] > RANK[floor_of(m)] and not t.startswith(m + ".")]
    assert up == [], "imports that run back up:\n" + "\n".join(up)


def test_no_circles() -> None:
    _, edges = _graph()
    g = nx.DiGraph()
    for m, targets in edges.items():
        for _, t in targets:
            # a package's __init__ naming its own modules is its table of contents
            if not t.startswith(m + "."):
                g.add_edge(m, t)
    circles = [sorted(c) for c in nx.strongly_connected_components(g) if len(c) > 1]
    assert circles == [], f"import circles: {circles}"


def test_only_the_command_line_imports_click() -> None:
    mods = _modules()
    users = []
    for m, p in mods.items():
        for node in ast.walk(ast.parse(p.read_text())):
            names = ([a.name for a in node.names] if isinstance(node, ast.Import)
                     else [node.module or ""] if isinstance(node, ast.ImportFrom) else [])
            if any(n == "click" or n.startswith("click.") for n in names):
                users.append(m)
    assert sorted({u for u in users if floor_of(u) != "cli"}) == []


def test_the_harness_never_names_an_agent() -> None:
    """Agents are found through the registry, never imported by the floors below them."""
    mods, edges = _graph()
    named = [f"{m} imports {t}" for m, targets in edges.items() for _, t in targets
             if t.split(".")[0] == "agents" and m.split(".")[0] in ("harness", "cache")]
    assert named == []


@pytest.mark.parametrize("planted", ["harness.world.types", "cache.llm.cache"])
def test_a_planted_upward_import_is_caught(planted: str, tmp_path: Path) -> None:
    """The walk sees function-level and TYPE_CHECKING imports, as a planted one shows."""
    mods = _modules()
    src = mods[planted].read_text() + ("\n\ndef _planted() -> None:\n"
                                       "    from harness.reports.tables import TABLES  # noqa\n")
    p = tmp_path / "planted.py"
    p.write_text(src)
    found = [t for _, t in imports(p, planted, mods)]
    assert "harness.reports.tables" in found
    assert RANK[floor_of("harness.reports.tables")] > RANK[floor_of(planted)]
