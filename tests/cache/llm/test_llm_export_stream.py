"""``harness llm export`` / ``import`` stream the cache a batch at a time: the Python memory
they hold stays well under the cache's size, and a round trip gives the same file."""

from __future__ import annotations

import random
import tracemalloc
from pathlib import Path

import pytest

import cache.llm.cache as llm_cache
from cache.llm.cache import _count_answers, _open_store, _put, export_cache, import_cache
from cache.llm.key import canonical_json, request_key, request_payload
from cache.llm.types import LLMRequest, LLMResponse, Message

WORDS = ["left", "right", "kitchen", "sofa", "door", "hallway", "stairs", "towel"]


def _fill(directory: Path, n: int, words: int = 1500) -> int:
    rng = random.Random(0)
    size = 0
    with _open_store(directory) as store:
        for i in range(n):
            text = f"episode {i}: " + " ".join(rng.choice(WORDS) for _ in range(words))
            req = LLMRequest(backend="mock", model="m", messages=(Message.user(text),))
            resp = LLMResponse(text=f"answer {i}", prompt_tokens=1, completion_tokens=1,
                               latency_s=0.0, created=0.0, cost_usd=None)
            payload = request_payload(req)
            # The answers' full size, as an export (or a format-1 cache) holds them.
            size += len(canonical_json(payload)) + len(canonical_json(resp.to_json_dict()))
            assert _put(store, request_key(req), payload, resp)
    return size


def test_export_and_import_hold_one_batch(tmp_path: Path, monkeypatch: pytest.MonkeyPatch
                                         ) -> None:
    monkeypatch.setattr(llm_cache, "EXPORT_BATCH", 50)
    size = _fill(tmp_path / "a", 800)  # about 7 MB of answers
    tracemalloc.start()
    try:
        assert export_cache(tmp_path / "a.parquet", tmp_path / "a") == 800
        export_peak = tracemalloc.get_traced_memory()[1]
        tracemalloc.reset_peak()
        stats = import_cache(tmp_path / "a.parquet", tmp_path / "b")
        import_peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert stats.added == 800 and stats.skipped == 0
    # the whole cache held at once would be more than its size (every answer as a string)
    assert export_peak < size / 2 and import_peak < size / 2, (export_peak, import_peak, size)
    export_cache(tmp_path / "b.parquet", tmp_path / "b")
    assert (tmp_path / "a.parquet").read_bytes() == (tmp_path / "b.parquet").read_bytes()


def test_a_bad_row_in_a_late_batch_writes_nothing(tmp_path: Path,
                                                 monkeypatch: pytest.MonkeyPatch) -> None:
    import pyarrow as pa
    import pyarrow.parquet as pq

    monkeypatch.setattr(llm_cache, "EXPORT_BATCH", 10)
    _fill(tmp_path / "a", 35, words=5)
    export_cache(tmp_path / "a.parquet", tmp_path / "a")
    t = pq.read_table(tmp_path / "a.parquet")
    keys = t.column("key").to_pylist()
    keys[33] = "0" * 64  # the last batch: checked before anything is stored
    pq.write_table(t.set_column(0, "key", pa.array(keys)), tmp_path / "bad.parquet")
    with pytest.raises(llm_cache.CacheImportError, match="row 33"):
        import_cache(tmp_path / "bad.parquet", tmp_path / "b")
    with _open_store(tmp_path / "b") as store:
        assert len(store) == 0 and _count_answers(store) == 0
