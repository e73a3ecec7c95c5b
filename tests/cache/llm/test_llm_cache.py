"""The disk cache: modes, events, strict replay, errors never cached, export/import, processes.

Kept free of torch imports: the multiprocessing test spawns workers that import this module.
"""

from __future__ import annotations

import json
import multiprocessing
import sqlite3
from pathlib import Path
from typing import Any

import diskcache
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from proc_kit import run_together

from cache.llm import (
    CachedLLM,
    CacheImportError,
    CacheMissError,
    LLMCallError,
    LLMRequest,
    LLMResponse,
    Message,
    Usage,
    cache_stats,
    clear_cache,
    default_cache_dir,
    export_cache,
    import_cache,
    request_key,
)
from cache.llm.cache import SEGMENT_PREFIX


class CountingBackend:
    """Answers with a text derived from the request; counts calls; can fail on demand."""

    name = "count"

    def __init__(self, model: str = "c1", fail_times: int = 0, tag: str = "") -> None:
        self.model = model
        self.calls = 0
        self.fail_times = fail_times
        self.tag = tag

    def describe(self) -> dict[str, Any]:
        return {"backend": self.name, "model": self.model}

    def complete(self, request: LLMRequest) -> LLMResponse:
        self.calls += 1
        if self.fail_times > 0:
            self.fail_times -= 1
            raise RuntimeError("server said no")
        text = f"answer to {request.last_text} at t={request.temperature}{self.tag}"
        return LLMResponse(text=text, prompt_tokens=4, completion_tokens=len(text.split()),
                           latency_s=0.25, created=1700000000.0, cost_usd=0.001, cache="off")


def req(text: str, **kw: Any) -> LLMRequest:
    return LLMRequest(backend="count", model="c1", messages=(Message.user(text),), **kw)


def test_read_write_miss_then_hit_visible_in_events(tmp_path: Path) -> None:
    be = CountingBackend()
    with CachedLLM(be, tmp_path / "llm", "read-write") as llm:
        r1, e1 = llm.complete(req("hello"))
        r2, e2 = llm.complete(req("hello"))
        r3, e3 = llm.complete(req("hello", temperature=0.5))
    assert (e1.cache, e2.cache, e3.cache) == ("miss", "hit", "miss")
    assert (r1.cache, r2.cache) == ("miss", "hit")
    assert be.calls == 2
    assert r1.text == r2.text == "answer to hello at t=0.0"
    # A hit replays the stored answer whole, so a replayed record equals the original.
    assert (r2.latency_s, r2.created, r2.cost_usd) == (0.25, 1700000000.0, 0.001)
    assert e1.key == e2.key == request_key(req("hello")) != e3.key
    usage = Usage.of([e1, e2, e3])
    assert usage.hits == 1 and usage.misses == 2
    assert usage.spent_usd == pytest.approx(0.002) and usage.cost_usd == pytest.approx(0.003)


def test_off_mode_never_touches_disk(tmp_path: Path) -> None:
    be = CountingBackend()
    llm = CachedLLM(be, tmp_path / "llm", "off")
    events = [llm.complete(req("x")).event for _ in range(2)]
    assert [e.cache for e in events] == ["off", "off"] and be.calls == 2
    assert not (tmp_path / "llm").exists() and len(llm) == 0


def test_replay_hits_and_raises_on_miss_with_key_parts(tmp_path: Path) -> None:
    with CachedLLM(CountingBackend(), tmp_path, "read-write") as llm:
        llm.complete(req("cached one", prompt_version="rewriter-v1"))
    be = CountingBackend()
    with CachedLLM(be, tmp_path, "replay") as llm:
        assert llm.complete(req("cached one", prompt_version="rewriter-v1")).event.cache == "hit"
        long_prompt = "Go to the bedroom " + "and look around " * 30 + "END-MARKER"
        missing = req(long_prompt, prompt_version="rewriter-v1", sample_index=2)
        with pytest.raises(CacheMissError) as info:
            llm.complete(missing)
    assert be.calls == 0  # replay never calls the model
    msg = str(info.value)
    assert request_key(missing) in msg
    assert "'count'" in msg and "'c1'" in msg and "'rewriter-v1'" in msg and "2" in msg
    assert long_prompt[:200] in msg and "END-MARKER" not in msg
    assert info.value.parts["last_message"] == long_prompt[:200]


def test_errors_are_never_cached(tmp_path: Path) -> None:
    be = CountingBackend(fail_times=1)
    with CachedLLM(be, tmp_path) as llm:
        with pytest.raises(LLMCallError) as info:
            llm.complete(req("q"))
        assert info.value.event.error == "RuntimeError: server said no"
        assert info.value.event.cache == "miss"
        assert isinstance(info.value.__cause__, RuntimeError)
        assert len(llm) == 0
        assert llm.complete(req("q")).event.cache == "miss"  # not a cached failure
        assert llm.complete(req("q")).event.cache == "hit"
    assert be.calls == 2


def test_values_are_json_never_pickles_and_never_evicted(tmp_path: Path) -> None:
    with CachedLLM(CountingBackend(), tmp_path) as llm:
        llm.complete(req("a"))
        llm.complete(req("b" * 50_000))  # large enough for diskcache to use a value file
    answers = 0
    with diskcache.Cache(str(tmp_path)) as store:
        assert store.eviction_policy == "none"
        for key in store.iterkeys():
            value = json.loads(store.get(key))
            if key.startswith(SEGMENT_PREFIX):  # a piece of a prompt's text: a JSON string
                assert isinstance(value, str)
                continue
            answers += 1
            assert value["format"] == 2
            assert value["response"]["text"].startswith("answer to ")
            assert value["request"]["backend"] == "count"
        n_rows = len(store)
    # diskcache's mode column: 4 is MODE_PICKLE; 3 (MODE_TEXT) is the 50 KB segment's file.
    with sqlite3.connect(tmp_path / "cache.db") as db:
        modes = [m for (m,) in db.execute("SELECT mode FROM Cache")]
    assert answers == 2 and len(modes) == n_rows == 3 and 4 not in modes and 3 in modes
    stats = cache_stats(tmp_path)
    assert stats.entries == 2 and stats.volume_bytes > 50_000  # answers, not segments
    assert clear_cache(tmp_path) == 2 and cache_stats(tmp_path).entries == 0
    with diskcache.Cache(str(tmp_path)) as store:
        assert len(store) == 0  # the segments went too


def test_default_dir_follows_cache_root(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("HARNESS_CACHE_DIR", str(tmp_path / "root"))
    assert default_cache_dir() == tmp_path / "root" / "llm"
    with CachedLLM(CountingBackend()) as llm:
        llm.complete(req("x"))
    assert cache_stats().entries == 1 and (tmp_path / "root" / "llm" / "cache.db").exists()


def test_request_for_another_backend_is_refused(tmp_path: Path) -> None:
    llm = CachedLLM(CountingBackend(), tmp_path, "off")
    with pytest.raises(ValueError, match="wraps count/c1"):
        llm.complete(LLMRequest(backend="count", model="other", messages=(Message.user("x"),)))
    assert llm.chat(Message.user("y"), seed=3).event.key == request_key(req("y", seed=3))
    with pytest.raises(ValueError):
        CachedLLM(CountingBackend(), tmp_path, "sometimes")  # type: ignore[arg-type]


def test_export_import_round_trip_replays_elsewhere(tmp_path: Path) -> None:
    prompts = [f"prompt {i}" for i in range(5)]
    with CachedLLM(CountingBackend(), tmp_path / "a") as llm:
        originals = {p: llm.complete(req(p)).response.text for p in prompts}
    out = tmp_path / "export" / "llm.parquet"
    assert export_cache(out, tmp_path / "a") == 5
    table = pq.read_table(out)
    assert table.column_names == ["key", "request_json", "response_json"]
    assert table.column("key").to_pylist() == sorted(request_key(req(p)) for p in prompts)
    assert not list(out.parent.glob("*.tmp"))

    stats = import_cache(out, tmp_path / "b")
    assert (stats.added, stats.replaced, stats.skipped) == (5, 0, 0)
    be = CountingBackend()
    with CachedLLM(be, tmp_path / "b", "replay") as llm:
        for p in prompts:
            result = llm.complete(req(p))
            assert result.event.cache == "hit" and result.response.text == originals[p]
    assert be.calls == 0
    again = import_cache(out, tmp_path / "b")
    assert (again.added, again.skipped) == (0, 5)


def test_import_refuses_a_row_whose_key_does_not_match(tmp_path: Path) -> None:
    with CachedLLM(CountingBackend(), tmp_path / "a") as llm:
        for i in range(3):
            llm.complete(req(f"p{i}"))
    out = tmp_path / "x.parquet"
    export_cache(out, tmp_path / "a")
    rows = pq.read_table(out).to_pylist()
    tampered = json.loads(rows[1]["request_json"])
    tampered["temperature"] = 1.0  # the answer now claims to be for another request
    rows[1]["request_json"] = json.dumps(tampered)
    bad = tmp_path / "bad.parquet"
    pq.write_table(pa.Table.from_pylist(rows), bad)
    with pytest.raises(CacheImportError, match=r"row 1 \(key " + rows[1]["key"]):
        import_cache(bad, tmp_path / "b")
    assert cache_stats(tmp_path / "b").entries == 0  # nothing half-imported

    pq.write_table(pa.table({"key": ["k"], "request_json": ["{}"]}), bad)
    with pytest.raises(CacheImportError, match="missing column"):
        import_cache(bad, tmp_path / "b")


# ------------------------------------------------------------------- two processes, one dir

N_KEYS = 300
OVERLAP_START = 150


def _worker(cache_dir: str, order: list[int], tag: str, barrier: Any, out: str) -> None:
    be = CountingBackend(tag=f" by {tag}")
    got: dict[str, str] = {}
    first: list[str] = []
    second: list[str] = []
    with CachedLLM(be, cache_dir) as llm:
        barrier.wait()
        for i in order:
            r, e = llm.complete(req(f"k{i}"))
            got[e.key] = r.text
            first.append(e.cache)
        for i in order:
            r, e = llm.complete(req(f"k{i}"))
            assert r.text == got[e.key]
            second.append(e.cache)
    Path(out).write_text(json.dumps({"got": got, "first": first, "second": second}))


def test_two_processes_share_one_directory(tmp_path: Path) -> None:
    ctx = multiprocessing.get_context("spawn")
    barrier = ctx.Barrier(2)
    cache_dir = str(tmp_path / "llm")
    jobs = {"A": (0, N_KEYS), "B": (OVERLAP_START, OVERLAP_START + N_KEYS)}
    # Both walk the shared keys first, in the same order, so they race on the same key.
    shared = list(range(OVERLAP_START, N_KEYS))
    orders = {"A": shared + list(range(0, OVERLAP_START)),
              "B": shared + list(range(N_KEYS, OVERLAP_START + N_KEYS))}
    procs = [ctx.Process(target=_worker, args=(cache_dir, orders[tag], tag, barrier,
                                               str(tmp_path / f"{tag}.json")))
             for tag in jobs]
    assert run_together(procs) == [0, 0]

    results = {tag: json.loads((tmp_path / f"{tag}.json").read_text()) for tag in jobs}
    for r in results.values():
        assert set(r["second"]) == {"hit"}
    assert cache_stats(cache_dir).entries == OVERLAP_START + N_KEYS
    with diskcache.Cache(cache_dir) as store:
        for i in range(OVERLAP_START + N_KEYS):
            key = request_key(req(f"k{i}"))
            stored = json.loads(store.get(key))["response"]["text"]
            writers = [t for t, (lo, hi) in jobs.items() if lo <= i < hi]
            assert stored in {f"answer to k{i} at t=0.0 by {t}" for t in writers}, (i, stored)
            # Every process returned the answer the cache keeps (first writer wins).
            for t in writers:
                assert results[t]["got"][key] == stored
