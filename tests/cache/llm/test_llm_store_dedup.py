"""Stored answers do not repeat their prompts' shared text (value format 2, issue 10).

Prompts that grow within an episode are stored as content-addressed segments; these tests pin
that nothing a user sees changes (answers, exports byte for byte, old format-1 entries), that
a damaged segment is a CorruptCacheError naming the key (never a wrong request), that two
processes sharing one directory leave what one process would, and that the stored bytes of a
growing history are far below the sum of its prompts.

Kept free of torch imports: the multiprocessing test spawns workers that import this module.
"""

from __future__ import annotations

import json
import multiprocessing
import random
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import diskcache
import pytest
from click.testing import CliRunner
from proc_kit import run_together

import cache.llm.cache as llm_cache
from cache.llm import (
    CachedLLM,
    LLMRequest,
    LLMResponse,
    Message,
    cache_stats,
    clear_cache,
    export_cache,
    import_cache,
    request_key,
    request_payload,
)
from cache.llm.cache import (
    SEGMENT_MAX_CHARS,
    SEGMENT_PREFIX,
    _answer_keys,
    _open_store,
    _read_entry,
    _split_text,
)
from cache.llm.errors import CorruptCacheError
from cache.llm.key import canonical_json

# ---- a growing-history workload ------------------------------------------------------------

#: Characters per line, "\n" included. Above SEGMENT_MAX_CHARS / 2, so no segment holds more
#: than two lines: the bound of the size test follows from that alone.
LINE = 1100
SYSTEM_LINES = 4  # the system prompt, the same in every call
HISTORY_LINES = 2  # lines a step adds to the history
VIEW_LINES = 1  # the current view: in one prompt only
TAIL = "Thought: "  # every prompt ends with this partial line


def _line(rng: random.Random, label: str) -> str:
    # Letters and spaces only: JSON escapes nothing but the newline.
    body = "".join(rng.choice("abcdefghij klmnop") for _ in range(LINE - len(label) - 3))
    return f"{label}: {body}\n"


def episode(e: int, steps: int) -> list[LLMRequest]:
    """The requests of one episode: system prompt, instruction, the history so far (grown by
    HISTORY_LINES each step), the current view, then ``Thought: ``."""
    rng = random.Random("system")
    system = "".join(_line(rng, f"rule {i}") for i in range(SYSTEM_LINES))
    rng = random.Random(f"episode {e}")
    instruction = _line(rng, f"instruction of episode {e}")
    history = ""
    out = []
    for k in range(steps):
        view = "".join(_line(rng, f"view {e}.{k}.{j}") for j in range(VIEW_LINES))
        user = instruction + history + view + TAIL
        out.append(LLMRequest(backend="count", model="c1",
                              messages=(Message.system(system), Message.user(user))))
        history += "".join(_line(rng, f"step {e}.{k}.{j}") for j in range(HISTORY_LINES))
    return out


class EchoBackend:
    """A deterministic answer per request (the same in every process); counts calls."""

    name = "count"
    model = "c1"

    def __init__(self) -> None:
        self.calls = 0

    def describe(self) -> dict[str, Any]:
        return {"backend": self.name, "model": self.model}

    def complete(self, request: LLMRequest) -> LLMResponse:
        self.calls += 1
        text = f"answer {request_key(request)[:12]} to a prompt of {len(request.prompt_text)}"
        return LLMResponse(text=text, prompt_tokens=len(request.prompt_text) // 4,
                           completion_tokens=6, latency_s=0.5, created=1700000000.0,
                           cost_usd=0.002, cache="off")


def _fill(directory: Path, requests: list[LLMRequest]) -> dict[str, str]:
    with CachedLLM(EchoBackend(), directory) as llm:
        return {request_key(r): llm.complete(r).response.text for r in requests}


def _export_bytes(directory: Path, out: Path) -> bytes:
    export_cache(out, directory)
    return out.read_bytes()


def _format1_value(request: LLMRequest, response: LLMResponse) -> str:
    """A value exactly as format 1 wrote it (before segments)."""
    return canonical_json({"format": 1, "request": request_payload(request),
                           "response": response.to_json_dict()})


def _value(store: diskcache.Cache, key: str) -> dict[str, Any]:
    value: dict[str, Any] = json.loads(store.get(key))
    return value


# ---- round trip ----------------------------------------------------------------------------


def test_shared_prefixes_round_trip_through_complete_export_import(tmp_path: Path) -> None:
    requests = [r for e in range(3) for r in episode(e, 8)]
    texts = _fill(tmp_path / "a", requests)
    with _open_store(tmp_path / "a") as store:
        value = _value(store, request_key(requests[-1]))
        n_rows = len(store)
    assert value["format"] == 2 and value["request_text"]  # stored as segments
    assert "Thought" not in json.dumps(value["request"])  # the text is not in the value
    assert n_rows > len(requests)  # answers plus segments ...
    assert cache_stats(tmp_path / "a").entries == len(requests)  # ... but counts are answers

    # A second pass is all hits with the same answers; a replay-only cache too.
    be = EchoBackend()
    with CachedLLM(be, tmp_path / "a", "replay") as llm:
        assert len(llm) == len(requests)
        for r in requests:
            res = llm.complete(r)
            assert res.event.cache == "hit" and res.response.text == texts[request_key(r)]
    assert be.calls == 0

    first = _export_bytes(tmp_path / "a", tmp_path / "a.parquet")
    import pyarrow.parquet as pq

    rows = pq.read_table(tmp_path / "a.parquet").to_pylist()
    by_key = {request_key(r): r for r in requests}
    assert [row["key"] for row in rows] == sorted(by_key)
    for row in rows:  # the full request, as format 1 exported it
        assert row["request_json"] == canonical_json(request_payload(by_key[row["key"]]))

    stats = import_cache(tmp_path / "a.parquet", tmp_path / "b")
    assert (stats.added, stats.replaced, stats.skipped) == (len(requests), 0, 0)
    assert _export_bytes(tmp_path / "b", tmp_path / "b.parquet") == first
    again = import_cache(tmp_path / "a.parquet", tmp_path / "b", overwrite=True)
    assert (again.added, again.replaced, again.skipped) == (0, 0, len(requests))
    assert _export_bytes(tmp_path / "b", tmp_path / "b2.parquet") == first
    with CachedLLM(EchoBackend(), tmp_path / "b", "replay") as llm:
        assert [llm.complete(r).response.text for r in requests] == \
            [texts[request_key(r)] for r in requests]

    assert clear_cache(tmp_path / "b") == len(requests)
    with _open_store(tmp_path / "b") as store:
        assert len(store) == 0


def test_segments_join_back_to_the_text_and_share_a_prefix() -> None:
    (r0, r1) = episode(0, 2)
    a, b = r0.messages[1].text, r1.messages[1].text
    assert "".join(_split_text(a)) == a and "".join(_split_text(b)) == b
    assert all(len(s) < SEGMENT_MAX_CHARS + LINE for s in _split_text(b))
    shared = [s for s in _split_text(a) if s in _split_text(b)]
    assert sum(map(len, shared)) >= len(a) - len(TAIL) - (VIEW_LINES + 1) * LINE
    assert _split_text("") == [] and _split_text("no newline") == ["no newline"]
    odd = "x\ud800y\n" * 3 + "\u00e9 end"  # a lone surrogate, non-ASCII: stored as JSON
    assert "".join(_split_text(odd)) == odd


def test_an_odd_text_round_trips(tmp_path: Path) -> None:
    odd = ("line with \"quotes\", a \\ and \u00e9\n" * 40) + "lone \ud800 surrogate"
    req = LLMRequest(backend="count", model="c1", messages=(Message.user(odd),))
    _fill(tmp_path / "a", [req])
    with _open_store(tmp_path / "a") as store:
        request, _ = _read_entry(store, store.get(request_key(req)), request_key(req),
                                 tmp_path / "a")
    assert request == json.loads(canonical_json(request_payload(req)))


# ---- format 1 still reads, and exports unchanged --------------------------------------------


def test_a_format_1_entry_answers_and_exports_as_before(tmp_path: Path) -> None:
    from harness.cli.main import main

    requests = episode(0, 4)
    be = EchoBackend()
    responses = [be.complete(r) for r in requests]
    old, new = tmp_path / "old" / "llm", tmp_path / "new" / "llm"
    old.mkdir(parents=True)
    with diskcache.Cache(str(old)) as store:  # the old layout, written by hand
        for r, resp in zip(requests, responses, strict=True):
            store.set(request_key(r), _format1_value(r, resp))
    with CachedLLM(EchoBackend(), old, "replay") as llm:
        got = [llm.complete(r) for r in requests]
    assert [g.event.cache for g in got] == ["hit"] * 4
    assert [g.response.to_json_dict() for g in got] == [r.to_json_dict() for r in responses]

    out_old = tmp_path / "old.parquet"
    res = CliRunner().invoke(main, ["llm", "export", str(out_old), "--cache-dir",
                                    str(old.parent)])
    assert res.exit_code == 0 and "4 answers" in res.output, res.output
    import pyarrow.parquet as pq

    rows = pq.read_table(out_old).to_pylist()
    expected = sorted((request_key(r), canonical_json(request_payload(r)),
                       canonical_json(resp.to_json_dict()))
                      for r, resp in zip(requests, responses, strict=True))
    assert [(x["key"], x["request_json"], x["response_json"]) for x in rows] == expected
    # The same answers stored as format 2 export to the very same bytes.
    _fill(new, requests)
    with _open_store(new) as store:
        assert {_value(store, k)["format"] for k in _answer_keys(store)} == {2}
    assert _export_bytes(new, tmp_path / "new.parquet") == out_old.read_bytes()
    # A cache of both formats: still the same export.
    with diskcache.Cache(str(new)) as store:
        store.set(request_key(requests[0]), _format1_value(requests[0], responses[0]))
    assert _export_bytes(new, tmp_path / "mixed.parquet") == out_old.read_bytes()
    # Importing over a format-1 entry of the same answer keeps it (not "replaced").
    s = import_cache(out_old, new, overwrite=True)
    assert (s.added, s.replaced, s.skipped) == (0, 0, 4)


def test_a_hit_parses_only_the_response(tmp_path: Path, monkeypatch: pytest.MonkeyPatch
                                        ) -> None:
    requests = episode(1, 3)
    _fill(tmp_path / "a", requests)
    parsed: list[str] = []
    real_loads = json.loads

    def loads(text: str, *a: Any, **k: Any) -> Any:
        parsed.append(text)
        return real_loads(text, *a, **k)

    # cache.llm.cache's own json only (it uses nothing of it but loads)
    monkeypatch.setattr(llm_cache, "json", SimpleNamespace(loads=loads))
    monkeypatch.setattr(llm_cache, "_read_entry", None)  # a hit must not rebuild
    with CachedLLM(EchoBackend(), tmp_path / "a", "replay") as llm:
        for r in requests:
            assert llm.complete(r).event.cache == "hit"
    assert len(parsed) == len(requests)
    assert all(p.startswith('{"completion_tokens":') and len(p) < 300 for p in parsed)


# ---- a damaged segment is an error naming the key --------------------------------------------


def _segment_of(store: diskcache.Cache, key: str) -> str:
    """The key of a segment that only this answer uses (its current view's)."""
    def ids(k: str) -> set[str]:
        return {i for _, _, seg_ids in _value(store, k)["request_text"] for i in seg_ids}

    others = set().union(*(ids(k) for k in _answer_keys(store) if k != key))
    return SEGMENT_PREFIX + sorted(ids(key) - others)[0]


@pytest.mark.parametrize("damage", ["deleted", "altered", "not a string"])
def test_a_damaged_segment_is_a_corrupt_cache_error_naming_the_key(tmp_path: Path,
                                                                    damage: str) -> None:
    requests = episode(2, 3)
    texts = _fill(tmp_path / "a", requests)
    key = request_key(requests[-1])
    with _open_store(tmp_path / "a") as store:
        seg = _segment_of(store, key)
        if damage == "deleted":
            del store[seg]
        elif damage == "altered":
            text = json.loads(store[seg])
            store[seg] = canonical_json(text.replace("a", "b", 1))
        else:
            store[seg] = '{"text": 1}'
    out = tmp_path / "out" / "a.parquet"
    with pytest.raises(CorruptCacheError) as err:
        export_cache(out, tmp_path / "a")
    msg = str(err.value)
    assert key in msg and str(tmp_path / "a" / "cache.db") in msg
    assert {"deleted": "missing", "altered": "hashes to",
            "not a string": "not a JSON string"}[damage] in msg
    assert not out.exists() and not list(out.parent.iterdir())  # no half-written export
    with pytest.raises(CorruptCacheError, match=key):
        export_cache(out, tmp_path / "a", keys=[key])
    # The answer is stored whole under its key: a hit (which never rebuilds) still gives it.
    with CachedLLM(EchoBackend(), tmp_path / "a", "replay") as llm:
        assert llm.complete(requests[-1]).response.text == texts[key]


def test_a_value_whose_request_text_is_garbled_is_corrupt(tmp_path: Path) -> None:
    (req,) = episode(0, 1)
    _fill(tmp_path / "a", [req])
    key = request_key(req)
    with _open_store(tmp_path / "a") as store:
        value = _value(store, key)
        value["request_text"][0][1] = 5  # no such part
        store[key] = canonical_json(value)
        with pytest.raises(CorruptCacheError, match=f"corrupt LLM cache entry {key}"):
            _read_entry(store, store[key], key, tmp_path / "a")
        store[key] = '{"format": 9}'
        with pytest.raises(CorruptCacheError, match="unknown value format 9"):
            _read_entry(store, store[key], key, tmp_path / "a")


# ---- two processes, one directory -----------------------------------------------------------


def _worker(cache_dir: str, episodes: list[int], barrier: Any) -> None:
    requests = [r for e in episodes for r in episode(e, 6)]
    with CachedLLM(EchoBackend(), cache_dir) as llm:
        barrier.wait()
        for r in requests:
            llm.complete(r)


def test_two_processes_storing_overlapping_prompts_export_as_one_would(tmp_path: Path
                                                                       ) -> None:
    ctx = multiprocessing.get_context("spawn")
    barrier = ctx.Barrier(2)
    shared = str(tmp_path / "shared")
    # Both start with episode 1 (the same keys and segments, at the same time), then differ;
    # every prompt shares the system prompt's segments.
    procs = [ctx.Process(target=_worker, args=(shared, eps, barrier))
             for eps in ([1, 0], [1, 2])]
    assert run_together(procs) == [0, 0]
    _fill(tmp_path / "serial", [r for e in range(3) for r in episode(e, 6)])
    assert cache_stats(shared).entries == cache_stats(tmp_path / "serial").entries == 18
    assert _export_bytes(Path(shared), tmp_path / "shared.parquet") == \
        _export_bytes(tmp_path / "serial", tmp_path / "serial.parquet")
    with _open_store(Path(shared)) as a, _open_store(tmp_path / "serial") as b:
        assert sorted(a.iterkeys()) == sorted(b.iterkeys())  # no segment twice, none lost


# ---- stored size of a growing history ------------------------------------------------------

EPISODES, STEPS = 2, 30
#: The part of a value that is not text: key, request fields, response, the request_text
#: list's brackets and indices. By hand: the request fields of ``episode`` are about 330
#: characters of canonical JSON, the response about 150, the key 64.
VALUE_FIXED = 600
REF = 35  # a segment id in a value: 32 hex digits, two quotes, a comma
SEGMENT_ROW = 40  # a segment's key (4 + 32) and the two quotes of its JSON string


def test_a_growing_history_stores_far_less_than_its_prompts(tmp_path: Path) -> None:
    requests = [r for e in range(EPISODES) for r in episode(e, STEPS)]
    _fill(tmp_path / "a", requests)
    total_prompts = sum(len(r.messages[0].text) + len(r.messages[1].text) for r in requests)
    with diskcache.Cache(str(tmp_path / "a")) as store:
        stored = sum(len(k) + len(store.get(k)) for k in store.iterkeys())
        value = _value(store, request_key(requests[0]))
        value_fixed = len(canonical_json({**value, "request_text": []})) + 64
    assert value_fixed + 2 * len('[0,0,[]],') < VALUE_FIXED  # the hand estimate holds

    # The bound: a segment is at most two lines (LINE > SEGMENT_MAX_CHARS / 2), and where a
    # line ends one depends on that line and its segment's start only. So the prompt of step
    # k+1 has every segment of step k's up to the last end inside their shared prefix
    # (instruction + history), and the segment after that end holds at most one line of it.
    # New per answer: that line, the step's history and view lines, the tail -- each a line
    # plus one escape for its newline and a segment row -- and one reference per segment,
    # at most one per line of the prompt. The system prompt: stored once.
    system = SYSTEM_LINES * (LINE + 1 + SEGMENT_ROW)
    new_lines = 1 + HISTORY_LINES + VIEW_LINES
    per_answer = [VALUE_FIXED + new_lines * (LINE + 1 + SEGMENT_ROW) + len(TAIL) + SEGMENT_ROW
                  + REF * (SYSTEM_LINES + 1 + HISTORY_LINES * k + VIEW_LINES + 1)
                  for k in range(STEPS)]
    bound = system + EPISODES * sum(per_answer)
    assert stored <= bound, (stored, bound)
    # by hand: prompts of about (SYSTEM + 2 + 2k) lines summed over 30 steps, against about 5
    # new lines and 20 references an answer -- more than 5 times less
    assert bound * 5 < total_prompts, (bound, total_prompts)
    # and on disk (SQLite's pages and index included) it stays far below the prompts too
    assert cache_stats(tmp_path / "a").volume_bytes * 3 < total_prompts
