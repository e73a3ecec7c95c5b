"""Per-process memos of what agents derive from a perception (``agents.perception_memo``): a
value is computed once per (perception object, arguments), never for another object, even
one of equal content or at a reused id; NavGPT's and MapGPT's replays are byte-identical with
and without their memos and compute less with them."""

from __future__ import annotations

import gc
from pathlib import Path
from typing import Any

import pytest
from where import REPO

from agents.perception_memo import PerceptionMemo
from harness.runtime.replay import ReplayConfig, replay
from harness.world import World


class _P:
    """A stand-in perception object (the memo only needs its identity)."""


def test_a_value_is_computed_once_per_object_and_arguments() -> None:
    memo: PerceptionMemo[int] = PerceptionMemo()
    calls: list[int] = []

    def value(v: int) -> Any:
        return lambda: calls.append(v) or v

    p, q = _P(), _P()
    assert memo.get(p, ("a", 1), value(1)) == 1
    assert memo.get(p, ("a", 1), value(9)) == 1 and calls == [1]  # memoised
    assert memo.get(p, ("a", 2), value(2)) == 2  # other arguments
    assert memo.get(q, ("a", 1), value(3)) == 3  # another object, same arguments
    assert memo.get(None, ("a", 1), value(4)) == 4  # no perception: never kept
    assert memo.get(None, ("a", 1), value(5)) == 5
    assert calls == [1, 2, 3, 4, 5]
    off: PerceptionMemo[int] = PerceptionMemo(0)
    assert off.get(p, 1, value(6)) == 6 and off.get(p, 1, value(7)) == 7


def test_a_size_bounded_memo_keeps_at_most_its_budget() -> None:
    memo: PerceptionMemo[bytes] = PerceptionMemo(100, size=len)
    calls: list[int] = []
    p = _P()

    def value(n: int) -> Any:
        return lambda: calls.append(n) or bytes(n)

    memo.get(p, "big", value(150))  # larger than the budget: not kept
    memo.get(p, "big", value(150))
    for n in (40, 41, 42):
        memo.get(p, n, value(n))
    memo.get(p, 42, value(42))  # the newest is kept
    memo.get(p, 40, value(40))  # the oldest went: 40 + 41 + 42 > 100
    assert calls == [150, 150, 40, 41, 42, 40]


def test_a_dead_objects_entry_is_never_returned_for_a_new_one_at_its_id() -> None:
    memo: PerceptionMemo[str] = PerceptionMemo()
    for _ in range(1000):
        old = _P()
        memo.get(old, "k", lambda: "old")
        address = id(old)
        del old
        gc.collect()
        new = _P()
        if id(new) == address:
            break
    else:
        pytest.skip("CPython did not reuse an address here")
    assert memo.get(new, "k", lambda: "new") == "new"


def test_the_memo_keeps_no_perception_alive() -> None:
    import weakref

    memo: PerceptionMemo[int] = PerceptionMemo()
    p = _P()
    ref = weakref.ref(p)
    memo.get(p, 1, lambda: 1)
    del p
    gc.collect()
    assert ref() is None


ROAM_SINGLE = REPO / "agents/roam/configs/ablation-single.toml"


@pytest.mark.parametrize("agent, module, memo_name, inner", [
    ("navgpt", "agents.navgpt.agent", "_SEEN", "summarise"),
    ("mapgpt", "agents.mapgpt.agent", "_OBJECTS", "objects_here"),
    ("roam", "agents.roam.explorer", "_SEEN", "describe"),  # the explorer from the start
])
def test_replays_are_byte_identical_with_and_without_the_memo(
        agent: str, module: str, memo_name: str, inner: str, small_world: Path,
        small_perception: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import importlib

    from harness.runtime.agent_config import read_config_file

    mod = importlib.import_module(module)
    computed: list[int] = []
    real = getattr(mod, inner)

    def counted(*args: Any, **kw: Any) -> Any:
        computed.append(1)
        return real(*args, **kw)

    monkeypatch.setattr(mod, inner, counted)
    world = World(small_world, "fixture")
    cfg = ReplayConfig(split="val_unseen", source="fixture", root=str(small_world), limit=12,
                       perception="sim", llm_backend="mock", llm_model="mock-llm-v1")
    out = []
    for entries in (4096, 0):
        monkeypatch.setattr(mod, memo_name, PerceptionMemo(entries))
        computed.clear()
        run = replay(world, cfg, agent,
                     read_config_file(ROAM_SINGLE) if agent == "roam" else None,
                     tmp_path / str(entries), progress=False, cache_dir=str(small_perception))
        out.append(((run / "episodes.parquet").read_bytes(), len(computed)))
    (with_memo, fewer), (without, every) = out
    assert with_memo == without
    assert 0 < fewer < every
