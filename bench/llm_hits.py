"""Hit latency of the LLM cache: every cached request answered once per pass by
``CachedLLM.complete`` in replay mode (what a ``--llm-cache`` replay does per model call).

``python -m bench.llm_hits CACHE_ROOT [PASSES]`` prints one line: the median over passes of
the mean microseconds per hit, then the number of requests. The requests are rebuilt from an
export of the cache (outside the timing), through public names only, so the same script times
an older checkout too (``PYTHONPATH=<checkout> python bench/llm_hits.py ...``).
"""

from __future__ import annotations

import statistics
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from cache.llm import (
    CachedLLM,
    LLMRequest,
    LLMResponse,
    Message,
    TextPart,
    default_cache_dir,
    export_cache,
    request_key,
)


class _NoCalls:
    """A backend that must never be asked: every timed call is a hit."""

    def __init__(self, name: str, model: str, endpoint: str) -> None:
        self.name = name
        self.model = model
        self.endpoint = endpoint

    def describe(self) -> dict[str, Any]:
        return {"backend": self.name, "model": self.model}

    def complete(self, request: LLMRequest) -> LLMResponse:
        raise AssertionError("a cache miss in the hit benchmark")


def _request(payload: dict[str, Any]) -> LLMRequest:
    msgs = []
    for m in payload["messages"]:
        parts = [TextPart(p["text"]) for p in m["content"] if p["type"] == "text"]
        if len(parts) != len(m["content"]):
            raise SystemExit("llm_hits: image parts are not supported")
        msgs.append(Message(m["role"], tuple(parts)))
    return LLMRequest(backend=payload["backend"], model=payload["model"], messages=tuple(msgs),
                      temperature=payload["temperature"], max_tokens=payload["max_tokens"],
                      stop=tuple(payload["stop"]), seed=payload["seed"],
                      prompt_version=payload["prompt_version"],
                      sample_index=payload["sample_index"], endpoint=payload["endpoint"],
                      choices=tuple(payload["choices"]), choice_norm=payload["choice_norm"])


def main(argv: list[str]) -> int:
    import json

    import pyarrow.parquet as pq

    cache_dir = default_cache_dir(argv[0])
    passes = int(argv[1]) if len(argv) > 1 else 5
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "answers.parquet"
        export_cache(out, cache_dir)
        rows = pq.read_table(out, columns=["key", "request_json"]).to_pylist()
    requests = [_request(json.loads(r["request_json"])) for r in rows]
    if not requests:
        raise SystemExit(f"llm_hits: {cache_dir} holds no answers")
    assert [request_key(r) for r in requests] == [r["key"] for r in rows]
    by_target: dict[tuple[str, str, str], list[LLMRequest]] = {}
    for r in requests:
        by_target.setdefault((r.backend, r.model, r.endpoint), []).append(r)
    llms = [(CachedLLM(_NoCalls(*t), cache_dir, "replay"), reqs)
            for t, reqs in by_target.items()]
    per_pass = []
    for _ in range(passes + 1):  # the first pass warms SQLite's pages: not counted
        t0 = time.perf_counter()
        for llm, reqs in llms:
            for r in reqs:
                llm.complete(r)
        per_pass.append((time.perf_counter() - t0) / len(requests) * 1e6)
    for llm, _ in llms:
        llm.close()
    print(f"{statistics.median(per_pass[1:]):.2f} {len(requests)}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
