"""What the mock LLM needs to read agents' prompts: named profiles, and the reader registry.

A *profile* is a mock "model" (its model id): how thorough it explores, how much commonsense it
uses (preferring candidates whose captions name the instructed room or object), how soon it
stops, and how often it answers badly (a malformed answer or an invented viewpoint id), so
every failure path of an agent runs in tests. ``mock-llm-v1`` is the error-free default the
dataset builder and the ROAM explorer prompt were written against.

A *reader* answers one agent's prompt: ``agents/<name>/mock.py`` registers
``@prompt_reader("<name>", marker)``; the mock imports every such module on first use and hands
a prompt containing ``marker`` to its reader. Readers parse everything they use out of the
prompt text (never from ground truth) and draw every choice from ``MockDraw``, a hash of the
prompt, so the same prompt always gets the same answer and a changed caption changes it.
"""

from __future__ import annotations

import hashlib
import importlib
import importlib.util
import re
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path


@dataclass(frozen=True)
class MockProfile:
    """One mock model.

    name: its model id (``--llm-model``).
    thoroughness: 0..1; how much of the reachable space it explores before it may say
        NOT-FOUND (readers compare it with the share of unvisited candidates left, and use it
        as the minimum number of moves: ``round(thoroughness * 10)``).
    commonsense: 0..1; chance of picking the candidate whose description best matches the
        instruction's words, instead of the first unvisited one.
    stop_bias: 0..1; chance, at each step once ``thoroughness`` is met, of stopping early.
    error_rate: 0..1; chance that an answer is malformed (no parseable action) or names an
        invented viewpoint id (half each).
    """

    name: str
    thoroughness: float
    commonsense: float
    stop_bias: float
    error_rate: float

    def min_moves(self) -> int:
        return round(self.thoroughness * 10)


PROFILES: dict[str, MockProfile] = {p.name: p for p in (
    MockProfile("mock-llm-v1", thoroughness=0.6, commonsense=0.7, stop_bias=0.05,
                error_rate=0.0),
    MockProfile("mock-careful", thoroughness=0.9, commonsense=0.9, stop_bias=0.0,
                error_rate=0.02),
    MockProfile("mock-hasty", thoroughness=0.2, commonsense=0.4, stop_bias=0.3,
                error_rate=0.05),
    MockProfile("mock-noisy", thoroughness=0.5, commonsense=0.5, stop_bias=0.1,
                error_rate=0.3),
)}
DEFAULT_PROFILE = "mock-llm-v1"


def profile(name: str) -> MockProfile:
    try:
        return PROFILES[name]
    except KeyError:
        raise ValueError(f"unknown mock model {name!r}; mock profiles: "
                         f"{', '.join(sorted(PROFILES))}") from None


class MockDraw:
    """Deterministic draws from a prompt: ``uniform(salt)`` in [0, 1), ``pick(salt, items)``.

    The seed and sample index of the request are mixed in, so a resample differs."""

    def __init__(self, prompt: str, seed: int | None = 0, sample_index: int = 0) -> None:
        self._base = hashlib.sha256(f"{seed}\x1f{sample_index}\x1f{prompt}".encode()).digest()

    def uniform(self, salt: str) -> float:
        h = hashlib.sha256(self._base + salt.encode()).digest()
        return int.from_bytes(h[:8], "big") / 2 ** 64

    def pick(self, salt: str, items: list[str]) -> str:
        return items[int(self.uniform(salt) * len(items)) % len(items)]

    def failure(self, p: MockProfile) -> str | None:
        """``"malformed"``, ``"invented"`` or None, at the profile's error rate."""
        u = self.uniform("failure")
        if u >= p.error_rate:
            return None
        return "malformed" if u < p.error_rate / 2 else "invented"


def listed_choices(prompt: str, marker: str) -> list[str]:
    """The allowed answers a choice-constrained prompt lists after its last ``marker``, one
    per blank-line-separated block ([] when the prompt has no such list)."""
    at = prompt.rfind(marker)
    if at == -1:
        return []
    return [c.strip() for c in prompt[at + len(marker):].split("\n\n") if c.strip()]


def invented_id(draw: MockDraw) -> str:
    """A viewpoint id that looks real and is not in any prompt (32 hex digits)."""
    return hashlib.sha256(draw._base + b"invented").hexdigest()[:32]


_WORD = re.compile(r"[a-z]+")
_STOP = frozenset("the a an of to and in on at go walk find then with for from is it this "
                  "that there into up down by near".split())


def words(text: str) -> set[str]:
    out = set()
    for w in _WORD.findall(text.lower()):
        if w in _STOP or len(w) < 3:
            continue
        out.add(w[:-1] if len(w) > 3 and w.endswith("s") and not w.endswith("ss") else w)
    return out


def relevance(description: str, instruction: str) -> int:
    """How many of the instruction's content words a description names (commonsense)."""
    return len(words(description) & words(instruction))


Reader = Callable[[str, MockProfile, MockDraw], str]


@dataclass(frozen=True)
class _Entry:
    name: str
    marker: str
    reader: Reader


_READERS: dict[str, _Entry] = {}
_loaded = False


def prompt_reader(name: str, marker: str) -> Callable[[Reader], Reader]:
    """Register how the mock answers the prompt of agent ``name`` (recognised by ``marker``,
    a sentence only that prompt contains)."""

    def deco(fn: Reader) -> Reader:
        old = _READERS.get(name)
        if old is not None and old.reader is not fn:
            raise ValueError(f"mock prompt reader {name!r} is registered twice")
        _READERS[name] = _Entry(name, marker, fn)
        return fn

    return deco


def _discover() -> Iterable[str]:
    from harness.core.plugins import role_modules

    return list(role_modules("mock").values())


_SOURCES_HASH: str | None = None


def mock_sources_hash() -> str:
    """sha256 (12 hex digits) of the mock's own sources and every agent's ``mock.py``."""
    global _SOURCES_HASH
    if _SOURCES_HASH is None:
        here = Path(__file__).resolve().parent
        h = hashlib.sha256()
        from harness.core.plugins import role_files

        named = [(f"{p.parent.name}/{p.name}", p) for p in role_files("mock")]
        for name, p in [("mock_kit.py", here / "mock_kit.py"), ("mock.py", here / "mock.py"),
                        *sorted(named)]:
            h.update(name.encode() + b"\0" + p.read_bytes())
        _SOURCES_HASH = h.hexdigest()[:12]
    return _SOURCES_HASH


def reader_for(prompt: str) -> _Entry | None:
    """The registered reader whose marker the prompt contains (the longest marker wins)."""
    global _loaded
    if not _loaded:
        for mod in _discover():
            importlib.import_module(mod)
        _loaded = True
    hits = [e for e in _READERS.values() if e.marker in prompt]
    return max(hits, key=lambda e: len(e.marker)) if hits else None
