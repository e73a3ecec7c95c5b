"""Per-process memos of what an agent derives from an observation's perception alone.

Episodes of a split start where others started and walk where others walked, so an agent sees
the same viewpoint from the same heading again and again (on 300 paper-fixture episodes, 331
different (viewpoint, heading) pairs among 2,301 DUET decisions). What it derives from that
perception and a few plain values -- NavGPT's eight-direction summary and its text, MapGPT's
object list -- is the same each time. ``PerceptionMemo.get`` returns it from an LRU keyed by
the perception object (held by a weak reference, so a memo never keeps a scan the perception
cache let go alive, and a reused id is never taken for a dead object) and the caller's other
arguments, which must be everything else the function reads (the heading, the candidates, a
threshold). A replay with a memo writes the same bytes as one without (each agent's tests).
"""

from __future__ import annotations

import weakref
from collections.abc import Callable, Hashable
from typing import Any, Generic, TypeVar

from cachetools import LRUCache

T = TypeVar("T")


class PerceptionMemo(Generic[T]):
    """The values of one pure function of a perception object and ``args``: at most
    ``entries`` of them, or with ``size`` (a value's size) at most ``entries`` in total of
    that size (a larger value is not kept). ``entries`` 0 keeps nothing."""

    def __init__(self, entries: int = 4096, size: Callable[[T], int] | None = None) -> None:
        self._size = size
        self._values: LRUCache[tuple[int, Hashable], tuple[weakref.ref[Any], T]] | None = None
        if entries > 0:
            self._values = (LRUCache(entries) if size is None else
                            LRUCache(entries, getsizeof=lambda held: size(held[1])))

    def get(self, perception: Any, args: Hashable, compute: Callable[[], T]) -> T:
        """``compute()``'s value for ``perception`` and ``args``, computed once while it
        stays in the memo; with no perception (None) nothing is kept."""
        if perception is None or self._values is None:
            return compute()
        key = (id(perception), args)
        hit = self._values.get(key)
        if hit is not None and hit[0]() is perception:
            return hit[1]
        value = compute()
        if self._size is None or self._size(value) <= self._values.maxsize:
            self._values[key] = (weakref.ref(perception), value)
        return value
