"""The on-disk LLM answer cache, its strict replay mode, and its Parquet export/import.

Owns ``CachedLLM`` (the one door every model call of the project goes through), the stored
value format (JSON, never pickles), and ``export_cache``/``import_cache`` (one Parquet file with
columns ``key, request_json, response_json``, so one user's paid run replays for another).

Modes: ``off`` (no cache at all), ``read-write`` (hit, else call and store), ``replay`` (hit,
else ``CacheMissError``). Entries never expire (no eviction); failed calls are never stored.
The store is ``diskcache`` (SQLite underneath), safe for several processes sharing one
directory; when two processes miss the same key at once, the first stored answer wins and both
return it, so every process sees the answer the cache will replay.

Stored values (canonical JSON text; readers accept formats 1 and 2, writers write 2):

- An answer lives under its request key (``payload_key``: 64 lowercase hex digits).
  Format 1: ``{"format": 1, "request": <request payload>, "response": <response>}``.
  Format 2: ``{"format": 2, "request": <payload>, "request_text": [[m, p, [id, ...]], ...],
  "response": <response>}``, where the text of part ``p`` of message ``m`` is left out of
  ``request`` (that part keeps only its other fields) and is the concatenation of the
  segments ``id, ...``. Text parts under ``SEGMENT_MIN_CHARS`` stay inline.
- A segment lives under ``SEGMENT_PREFIX + id`` (never a request key: it holds a ``:``); its
  value is the segment's text as a JSON string and ``id`` is the first ``SEGMENT_ID_HEX`` hex
  digits of that value's sha256. Segments are whole lines grouped into blocks whose ends
  depend only on the lines' own content (see ``_split_text``), so prompts that share a
  prefix -- a history that grows within an episode, one system prompt for every call --
  share its segments and store that text once.

Writing: segments first (``add``: the first writer's copy stays, and it is the same text),
then the answer (``add``). A kill between leaves orphan segments, which are harmless; a reader
never sees an answer before its segments. Nothing deletes single segments (only
``clear_cache`` deletes, and it deletes everything; run while another process stores, it can
leave that process's last answer without its segments: a hit still answers, an export says
the entry is corrupt).

Reading: a hit parses only the value's ``response`` (its last member), never the request. Any
reader that returns the request (export, ``_read_entry``) rebuilds it from its segments and
checks that ``payload_key`` of the rebuilt payload is the entry's key; a missing or altered
segment is a ``CorruptCacheError`` naming the cache file and the key, never a wrong request.
Counts (``len(CachedLLM)``, ``cache_stats``, ``clear_cache``) are of answers, not segments.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import time
from collections.abc import Collection, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal, NamedTuple, TypeAlias

import diskcache

from cache.llm.backends import LLMBackend, backend_endpoint, request_target
from cache.llm.errors import (
    CacheImportError,
    CacheMissError,
    CorruptCacheError,
    LLMBackendError,
    LLMCallError,
    LLMError,
)
from cache.llm.key import canonical_json, key_parts, payload_key, request_key, request_payload
from cache.llm.types import CacheStatus, LLMEvent, LLMRequest, LLMResponse, Message
from harness.core.paths import cache_root
from harness.core.tempfiles import clean_stale, temp_path

CacheMode: TypeAlias = Literal["off", "read-write", "replay"]
CACHE_MODES: tuple[str, ...] = ("off", "read-write", "replay")

#: Version of the stored value's JSON layout written now; bump if it changes. (The response's
#: optional ``choice_scores`` key did not bump it: readers ignore keys they do not know, and
#: ``LLMResponse.from_json_dict`` reads entries without it.) 2: request text in segments.
VALUE_FORMAT = 2

#: Value formats readers accept (see the module docstring).
READ_FORMATS: tuple[int, ...] = (1, 2)

#: Key prefix of a stored text segment; the ``:`` keeps it apart from every request key.
SEGMENT_PREFIX = "seg:"

#: Hex digits of a segment id (128 bits). A segment id only finds text: the rebuilt request is
#: checked against its full sha256 key, so even a collision could not give a wrong request.
SEGMENT_ID_HEX = 32

#: Text parts shorter than this stay inline: a reference and a row of their own cost more.
SEGMENT_MIN_CHARS = 64

#: A line ends a segment when the first 4 bytes of its sha256 are 0 modulo this (blocks of
#: about 16 lines), or once the segment holds ``SEGMENT_MAX_CHARS``. Chosen by measuring
#: NavGPT/MapGPT answers (commit message): a segment per line stores more references than it
#: saves text; much longer blocks re-store too much of a history that grew by a few lines.
#: Changing either only changes how much is shared, never what a stored value means.
SEGMENT_BOUNDARY_ONE_IN = 16
SEGMENT_MAX_CHARS = 2048

#: Column names of a cache export.
EXPORT_COLUMNS: tuple[str, str, str] = ("key", "request_json", "response_json")


#: The LLM answer stores under a cache root: the agents' answers (``<root>/llm``) and the
#: dataset builder's (``<root>/llm-dataset``: its rewriter answers hold the NOT-FOUND labels,
#: the original targets and the target rooms' objects, so no agent's store may hold them).
STORES: dict[str, str] = {"agents": "llm", "dataset": "llm-dataset"}


def default_cache_dir(root: str | Path | None = None, store: str = "agents") -> Path:
    """The folder of LLM answer store ``store`` (``STORES``) under the cache root (see
    ``harness.core.paths.cache_root``): ``<root>/llm`` for the agents."""
    try:
        return cache_root(root) / STORES[store]
    except KeyError:
        raise ValueError(f"unknown LLM store {store!r}; expected one of "
                         f"{', '.join(STORES)}") from None


def _open_store(directory: Path) -> diskcache.Cache:
    """The diskcache at ``directory``; a folder that is a file, or a database that is not a
    readable SQLite file (garbled, truncated), is an LLMError naming it."""
    import sqlite3

    if directory.exists() and not directory.is_dir():
        raise LLMError(f"{directory}: the LLM cache folder is a file, expected a folder")
    try:
        # eviction_policy "none": benchmark answers never expire or get culled for size.
        store = diskcache.Cache(str(directory), eviction_policy="none", statistics=False)
        store.get("\0probe", default=None)  # a query: a truncated database fails here
    except sqlite3.DatabaseError as exc:
        raise _unreadable(directory, exc) from None
    return store


def _unreadable(directory: Path, exc: Exception) -> CorruptCacheError:
    return CorruptCacheError(f"{directory / 'cache.db'}: not a readable LLM cache ({exc}); "
                             "move the folder away to start an empty one")


def _corrupt(where: Path, key: str, why: object) -> CorruptCacheError:
    return CorruptCacheError(f"{where / 'cache.db'}: corrupt LLM cache entry {key}: {why}")


def _split_text(text: str) -> list[str]:
    """``text`` cut at line ends into segments (joined, they give ``text`` back).

    Whether a line ends a segment depends on that line alone (and on the length since the
    last end), so two texts that share a prefix are cut the same way up to the last end
    inside it: an episode's next prompt reuses every segment of its history but the last.
    """
    pieces: list[str] = []
    start = pos = 0
    while pos < len(text):
        nl = text.find("\n", pos)
        end = len(text) if nl < 0 else nl + 1
        line = hashlib.sha256(text[pos:end].encode("utf-8", "surrogatepass")).digest()
        if (int.from_bytes(line[:4], "big") % SEGMENT_BOUNDARY_ONE_IN == 0
                or end - start >= SEGMENT_MAX_CHARS):
            pieces.append(text[start:end])
            start = end
        pos = end
    if start < len(text):
        pieces.append(text[start:])
    return pieces


def _segment(piece: str) -> tuple[str, str]:
    """(segment id, stored value) of one piece of text."""
    value = canonical_json(piece)  # JSON, ASCII: any str (lone surrogates too) stores safely
    return hashlib.sha256(value.encode("ascii")).hexdigest()[:SEGMENT_ID_HEX], value


def _stored_value(payload: Any, response: LLMResponse) -> tuple[str, dict[str, str]]:
    """The format-2 value of an answer and the segments it refers to (key -> value).

    Only text parts of the shape ``request_payload`` writes (``{"type": "text", "text":
    str}``) are cut; anything else (an imported payload of another shape) stays inline.
    """
    segments: dict[str, str] = {}
    request_text: list[list[Any]] = []
    skeleton = payload
    messages = payload.get("messages") if isinstance(payload, dict) else None
    if isinstance(messages, list):
        new_messages: list[Any] = []
        for m, message in enumerate(messages):
            content = message.get("content") if isinstance(message, dict) else None
            if not isinstance(content, list):
                new_messages.append(message)
                continue
            new_content: list[Any] = []
            for p, part in enumerate(content):
                text = part.get("text") if isinstance(part, dict) else None
                if (not isinstance(text, str) or len(text) < SEGMENT_MIN_CHARS
                        or part.get("type") != "text"):
                    new_content.append(part)
                    continue
                ids = []
                for piece in _split_text(text):
                    seg_id, value = _segment(piece)
                    segments[SEGMENT_PREFIX + seg_id] = value
                    ids.append(seg_id)
                request_text.append([m, p, ids])
                new_content.append({k: v for k, v in part.items() if k != "text"})
            new_messages.append({**message, "content": new_content})
        skeleton = {**payload, "messages": new_messages}
    value = canonical_json({"format": VALUE_FORMAT, "request": skeleton,
                            "request_text": request_text, "response": response.to_json_dict()})
    return value, segments


def _put(store: diskcache.Cache, key: str, payload: Any, response: LLMResponse, *,
         replace: bool = False) -> bool:
    """Store an answer: its segments, then its value (``add``, or ``set`` with ``replace``);
    whether the value was stored (``False``: ``add`` found one there)."""
    value, segments = _stored_value(payload, response)
    if segments:
        # One transaction for all of them; committed before the value that refers to them.
        with store.transact(retry=True):
            for seg_key, seg_value in segments.items():
                store.add(seg_key, seg_value, retry=True)
    if replace:
        store.set(key, value, retry=True)
        return True
    return bool(store.add(key, value, retry=True))


#: In canonical JSON this text occurs only where the top-level ``response`` member starts: a
#: string holds a quote only as ``\"``, and no other object of a value has a ``response`` key.
_RESPONSE_AT = ',"response":{'
_FAST_PREFIXES = tuple(f'{{"format":{f},"request":' for f in READ_FORMATS)


def _read_response(raw: Any, key: str, where: Path) -> LLMResponse:
    """The response of a stored value, parsing neither its request nor its segments (the hit
    path): ``response`` is the last member of a canonical value, so only that tail is parsed.
    A value of another layout is parsed whole; a malformed one is a CorruptCacheError."""
    try:
        if not isinstance(raw, str):
            raise ValueError(f"value is {type(raw).__name__}, not JSON text")
        obj: Any = None
        if raw.startswith(_FAST_PREFIXES) and raw.endswith("}"):
            at = raw.rfind(_RESPONSE_AT)
            if at > 0:
                try:  # a wrong cut would leave an unbalanced brace: it never parses
                    obj = json.loads(raw[at + len(_RESPONSE_AT) - 1:-1])
                except ValueError:
                    obj = None
        if obj is None:
            whole = json.loads(raw)
            if not isinstance(whole, dict) or whole.get("format") not in READ_FORMATS:
                raise ValueError(f"unknown value format {_format_of(whole)!r}")
            obj = whole["response"]
        return LLMResponse.from_json_dict(obj, cache="hit")
    except (ValueError, KeyError, AttributeError, TypeError) as exc:
        raise _corrupt(where, key, exc) from None


def _format_of(obj: Any) -> Any:
    return obj.get("format") if isinstance(obj, dict) else None


def _read_entry(store: diskcache.Cache, raw: Any, key: str, where: Path
                ) -> tuple[Any, LLMResponse]:
    """(request payload, response) of a stored value, the request rebuilt from its segments
    and checked against the key; a malformed entry, a missing segment or a rebuilt request
    whose sha256 is not ``key`` is a CorruptCacheError naming the cache file and the key."""
    import sqlite3

    try:
        if not isinstance(raw, str):
            raise ValueError(f"value is {type(raw).__name__}, not JSON text")
        obj = json.loads(raw)
        fmt = _format_of(obj)
        if fmt not in READ_FORMATS:
            raise ValueError(f"unknown value format {fmt!r}")
        response = LLMResponse.from_json_dict(obj["response"], cache="hit")
        request = obj["request"]
        if fmt == 1:
            return request, response
        for m, p, ids in obj["request_text"]:
            part = request["messages"][m]["content"][p]
            if not isinstance(part, dict) or "text" in part:
                raise ValueError(f"request_text names message {m} part {p}, which is not a "
                                 "text part without its text")
            pieces = []
            for seg_id in ids:
                seg = store.get(SEGMENT_PREFIX + str(seg_id), default=None, retry=True)
                if seg is None:
                    raise ValueError(f"segment {SEGMENT_PREFIX}{seg_id} is missing")
                piece = json.loads(seg) if isinstance(seg, str) else None
                if not isinstance(piece, str):
                    raise ValueError(f"segment {SEGMENT_PREFIX}{seg_id} is not a JSON string")
                pieces.append(piece)
            part["text"] = "".join(pieces)
    except sqlite3.DatabaseError as exc:
        raise _unreadable(where, exc) from None
    except (ValueError, KeyError, IndexError, AttributeError, TypeError) as exc:
        raise _corrupt(where, key, exc) from None
    rebuilt = payload_key(request)
    if rebuilt != key:
        raise _corrupt(where, key, f"the request rebuilt from its segments hashes to "
                                   f"{rebuilt}, not to its key")
    return request, response


def _answer_keys(store: diskcache.Cache) -> Iterator[str]:
    """The store's answer keys in key order (segments left out), read lazily (bounded
    memory: diskcache pages through its keys)."""
    for key in store.iterkeys():
        if not (isinstance(key, str) and key.startswith(SEGMENT_PREFIX)):
            yield key


def _count_answers(store: diskcache.Cache) -> int:
    return sum(1 for _ in _answer_keys(store))


class LLMResult(NamedTuple):
    """What one call returns: the answer and the event to record."""

    response: LLMResponse
    event: LLMEvent


def _event(request: LLMRequest, key: str, status: CacheStatus,
           response: LLMResponse | None = None, error: str | None = None) -> LLMEvent:
    return LLMEvent(
        key=key, backend=request.backend, model=request.model,
        prompt_version=request.prompt_version, cache=status,
        prompt_tokens=response.prompt_tokens if response else 0,
        completion_tokens=response.completion_tokens if response else 0,
        cost_usd=response.cost_usd if response else None,
        latency_s=response.latency_s if response else 0.0, error=error)


class CachedLLM:
    """A backend behind the disk cache.

    Args:
        backend: any ``LLMBackend``.
        cache_dir: the cache directory; default ``<cache root>/llm``. Not created in ``off``.
        mode: ``"off"``, ``"read-write"`` or ``"replay"``.
    """

    def __init__(self, backend: LLMBackend, cache_dir: str | Path | None = None,
                 mode: CacheMode = "read-write") -> None:
        if mode not in CACHE_MODES:
            raise ValueError(f"LLM cache mode must be one of {CACHE_MODES}, got {mode!r}")
        self.backend = backend
        self.mode: CacheMode = mode
        self.cache_dir = Path(cache_dir) if cache_dir is not None else default_cache_dir()
        self._store: diskcache.Cache | None = None
        if mode != "off":
            if self.cache_dir.exists() and not self.cache_dir.is_dir():
                raise LLMError(f"{self.cache_dir}: the LLM cache folder is a file, expected a "
                               "folder")
            self.cache_dir.mkdir(parents=True, exist_ok=True)
            self._store = _open_store(self.cache_dir)

    @property
    def name(self) -> str:
        return self.backend.name

    @property
    def model(self) -> str:
        return self.backend.model

    @property
    def endpoint(self) -> str:
        """The backend's endpoint, as every request of this CachedLLM carries it."""
        return backend_endpoint(self.backend)

    def describe(self) -> dict[str, Any]:
        """Backend spec plus cache settings, for a run manifest."""
        return {**self.backend.describe(), "cache_mode": self.mode,
                "cache_dir": str(self.cache_dir)}

    def request(self, messages: Sequence[Message] | Message, *, temperature: float = 0.0,
                max_tokens: int = 256, stop: Sequence[str] = (), seed: int | None = 0,
                prompt_version: str = "", sample_index: int = 0,
                choices: Sequence[str] = (), choice_norm: str = "sum") -> LLMRequest:
        """A request for this backend's name, model and endpoint (``choices``,
        ``choice_norm``: see ``LLMRequest``)."""
        msgs = (messages,) if isinstance(messages, Message) else tuple(messages)
        if isinstance(choices, str):
            raise TypeError("choices must be a sequence of strings, not one string")
        return LLMRequest(backend=self.backend.name, model=self.backend.model, messages=msgs,
                          temperature=temperature, max_tokens=max_tokens, stop=tuple(stop),
                          seed=seed, prompt_version=prompt_version, sample_index=sample_index,
                          endpoint=self.endpoint, choices=tuple(choices),
                          choice_norm=choice_norm)

    def chat(self, messages: Sequence[Message] | Message, **options: Any) -> LLMResult:
        """``complete(self.request(messages, **options))``."""
        return self.complete(self.request(messages, **options))

    def _call_backend(self, request: LLMRequest, key: str, status: CacheStatus) -> LLMResponse:
        try:
            response = self.backend.complete(request)
            if request.choices and response.text not in request.choices:
                # Checked here, at the one door, so no backend can store an off-list answer.
                raise LLMBackendError(f"answer {response.text[:100]!r} is not one of the "
                                      f"request's choices {list(request.choices)}")
            return response
        except Exception as exc:
            event = _event(request, key, status, error=f"{type(exc).__name__}: {exc}")
            raise LLMCallError(f"{request.backend}/{request.model} call failed for key {key}: "
                               f"{type(exc).__name__}: {exc}", event) from exc

    def complete(self, request: LLMRequest) -> LLMResult:
        """Answer a request through the cache; raises ``CacheMissError`` in replay on a miss,
        ``LLMCallError`` (with ``.event``) when the backend fails.

        A request for another backend, model or endpoint is refused (``ValueError``): its
        answer would be stored under a key that names a server that did not give it.
        """
        mine = (self.backend.name, self.backend.model, self.endpoint)
        if (request.backend, request.model, request.endpoint) != mine:
            raise ValueError(f"request is for "
                             f"{request_target(request.backend, request.model, request.endpoint)}"
                             f", this CachedLLM wraps {request_target(*mine)}")
        key = request_key(request)
        if self._store is None:
            response = self._call_backend(request, key, "off")
            response = _with_status(response, "off")
            return LLMResult(response, _event(request, key, "off", response))

        import sqlite3

        try:
            raw = self._store.get(key, default=None, retry=True)
        except sqlite3.DatabaseError as exc:  # damaged after it was opened
            raise _unreadable(self.cache_dir, exc) from None
        if raw is not None:
            # Only the response: the request is the key's, so it is neither read nor rebuilt.
            response = _read_response(raw, key, self.cache_dir)
            return LLMResult(response, _event(request, key, "hit", response))
        if self.mode == "replay":
            raise CacheMissError(key_parts(request))

        response = self._call_backend(request, key, "miss")
        if not _put(self._store, key, request_payload(request), response):
            # Another process stored this key first: use its answer, the one that will replay.
            raw = self._store.get(key, default=None, retry=True)
            if raw is not None:
                response = _read_response(raw, key, self.cache_dir)
        response = _with_status(response, "miss")
        return LLMResult(response, _event(request, key, "miss", response))

    def contains(self, request: LLMRequest) -> bool:
        """Whether the request has a cached answer (always ``False`` in ``off``)."""
        return self._store is not None and request_key(request) in self._store

    def __len__(self) -> int:
        """Stored answers (segments are not answers)."""
        return 0 if self._store is None else _count_answers(self._store)

    def close(self) -> None:
        if self._store is not None:
            self._store.close()

    def __enter__(self) -> CachedLLM:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def open_llm(backend: str, model: str | None = None, mode: CacheMode | str = "read-write",
             cache_root_dir: str | Path | None = None, store: str = "agents") -> CachedLLM:
    """The cached LLM every command opens from its options (``--llm-backend``, ``--llm-model``,
    ``--llm-cache-mode`` / ``--llm-cache``, ``--cache-dir``). For ``hf`` the model is the model
    directory or a ``.gguf`` file in one (in ``replay`` mode it need not exist); for the others
    it is the model id (default: the backend's own). ``store``: whose answers (``STORES``):
    the agents' (replays) or the dataset builder's."""
    from cache.llm.backends import create_backend

    if mode not in CACHE_MODES:
        raise ValueError(f"unknown LLM cache mode {mode!r}; expected one of {CACHE_MODES}")
    if backend == "hf":
        if not model:
            raise ValueError("the hf backend needs a model directory or .gguf file "
                             "(--llm-model)")
        from cache.llm.backends import hf_model_spec

        path, gguf = hf_model_spec(model)
        # A replay answers from the cache alone: the model files need not be there (a miss
        # is a CacheMissError before the backend is asked).
        be = create_backend("hf", path=path, require_files=mode != "replay",
                            **({"gguf_file": gguf} if gguf else {}))
    else:
        be = create_backend(backend, **({"model": model} if model else {}))
    directory = default_cache_dir(cache_root_dir, store)
    return CachedLLM(be, directory, mode=mode)  # type: ignore[arg-type]


def _with_status(response: LLMResponse, status: CacheStatus) -> LLMResponse:
    return dataclasses.replace(response, cache=status)


# ----------------------------------------------------------------------- maintenance, export


@dataclass(frozen=True)
class CacheStats:
    """Size of an LLM cache directory.

    Attributes:
        directory: the cache directory.
        entries: number of stored answers (text segments not counted).
        volume_bytes: bytes on disk (SQLite file plus any value files), segments included.
    """

    directory: Path
    entries: int
    volume_bytes: int


def cache_stats(cache_dir: str | Path | None = None) -> CacheStats:
    """Entries and size of a cache directory (an absent directory has 0 of both)."""
    directory = Path(cache_dir) if cache_dir is not None else default_cache_dir()
    if not directory.exists():
        return CacheStats(directory, 0, 0)
    import sqlite3

    with _open_store(directory) as store:
        try:
            return CacheStats(directory, _count_answers(store), int(store.volume()))
        except sqlite3.DatabaseError as exc:
            raise _unreadable(directory, exc) from None


def clear_cache(cache_dir: str | Path | None = None) -> int:
    """Delete every entry of a cache directory, segments included; returns how many answers
    were removed."""
    directory = Path(cache_dir) if cache_dir is not None else default_cache_dir()
    if not directory.exists():
        return 0
    with _open_store(directory) as store:
        answers = _count_answers(store)
        store.clear(retry=True)
        return answers


def _iter_entries(store: diskcache.Cache, where: Path, only: Collection[str] | None = None
                  ) -> Iterator[tuple[str, str, str]]:
    wanted = set(only) if only is not None else None
    for key in _answer_keys(store):  # key order, as sorted() of str keys gives it
        if wanted is not None and key not in wanted:
            continue
        raw = store.get(key, default=None, retry=True)
        if raw is None:  # removed while iterating
            continue
        request_obj, response = _read_entry(store, raw, str(key), where)
        yield (str(key), canonical_json(request_obj), canonical_json(response.to_json_dict()))


#: Rows per Parquet row group of an export, and per batch read back by an import: both hold
#: one batch in memory at a time, never the whole cache (hundreds of MB for a paid run).
EXPORT_BATCH = 1000


def _export_table(rows: list[tuple[str, str, str]]) -> Any:
    import pyarrow as pa

    return pa.table({name: pa.array([r[i] for r in rows], type=pa.string())
                     for i, name in enumerate(EXPORT_COLUMNS)})


def export_cache(out_path: str | Path, cache_dir: str | Path | None = None,
                 keys: Collection[str] | None = None) -> int:
    """Write every entry (or only those under ``keys``) to one zstd-compressed Parquet file,
    sorted by key; returns the row count. A key in ``keys`` that the cache lacks is an
    ``LLMError`` naming it (an export for someone's replay must not silently miss answers).

    Streamed: entries are read and written ``EXPORT_BATCH`` at a time (one row group each).
    Written to a temporary name and renamed, so a failed export leaves no half-written file.
    """
    import pyarrow.parquet as pq

    directory = Path(cache_dir) if cache_dir is not None else default_cache_dir()
    out = Path(out_path)
    out.parent.mkdir(parents=True, exist_ok=True)
    clean_stale(out.parent, out.name)  # a killed export's temporary
    tmp = temp_path(out, suffix=f"-{time.monotonic_ns()}")
    n = 0
    found: set[str] = set()
    try:
        # zstd: prompts repeat a lot, so a shipped export stays small.
        with pq.ParquetWriter(str(tmp), _export_table([]).schema,
                              compression="zstd") as writer:
            batch: list[tuple[str, str, str]] = []
            if directory.exists():
                with _open_store(directory) as store:
                    for row in _iter_entries(store, directory, keys):
                        batch.append(row)
                        if keys is not None:
                            found.add(row[0])
                        if len(batch) == EXPORT_BATCH:
                            writer.write_table(_export_table(batch))
                            n += len(batch)
                            batch = []
            if keys is not None:
                missing = sorted(set(keys) - found)
                if missing:
                    raise LLMError(f"{directory}: {len(missing)} requested answer(s) not in "
                                   f"the cache, first key {missing[0]}")
            if batch or n == 0:
                writer.write_table(_export_table(batch))
                n += len(batch)
        os.replace(tmp, out)
    finally:
        tmp.unlink(missing_ok=True)
    return n


@dataclass(frozen=True)
class ImportStats:
    """Outcome of ``import_cache``.

    Attributes:
        added: rows stored that were absent.
        replaced: rows that overwrote a different stored answer (only with ``overwrite``).
        skipped: rows whose key was already present (kept as it was).
    """

    added: int
    replaced: int
    skipped: int


def import_cache(in_path: str | Path, cache_dir: str | Path | None = None, *,
                 overwrite: bool = False) -> ImportStats:
    """Load a Parquet export into a cache directory.

    Every row is checked before anything is written: its key must be the sha256 of its
    request's canonical JSON and its response must be well formed; otherwise
    ``CacheImportError`` names the file and the row, and the cache is left untouched.
    Existing keys are kept unless ``overwrite``. Streamed: the file is read twice, a batch at
    a time (once to check every row, once to store them), so memory stays bounded.
    """
    import pyarrow.parquet as pq

    src = Path(in_path)
    try:
        pf = pq.ParquetFile(str(src))
    except Exception as exc:
        raise CacheImportError(f"{src}: not a readable Parquet file: {exc}") from None
    names = pf.schema_arrow.names
    missing = [c for c in EXPORT_COLUMNS if c not in names]
    if missing:
        raise CacheImportError(f"{src}: missing column(s) {missing}; "
                               f"expected {list(EXPORT_COLUMNS)}")

    def checked() -> Iterator[tuple[str, Any, LLMResponse]]:
        i = 0
        batches = pf.iter_batches(batch_size=EXPORT_BATCH, columns=list(EXPORT_COLUMNS))
        while True:
            try:
                b = next(batches)
            except StopIteration:
                return
            except Exception as exc:
                raise CacheImportError(f"{src}: not a readable Parquet file: {exc}") from None
            cols = [b.column(c).to_pylist() for c in EXPORT_COLUMNS]
            for key, req_text, resp_text in zip(*cols, strict=True):
                yield _checked_row(src, i, key, req_text, resp_text)
                i += 1

    for _ in checked():  # the first pass only checks: nothing is written unless all is good
        pass
    directory = Path(cache_dir) if cache_dir is not None else default_cache_dir()
    directory.mkdir(parents=True, exist_ok=True)
    added = replaced = skipped = 0
    with _open_store(directory) as store:
        for key, request_obj, response in checked():
            if _put(store, key, request_obj, response):
                added += 1
            elif overwrite and not _same_answer(store, key, response, directory):
                _put(store, key, request_obj, response, replace=True)
                replaced += 1
            else:
                skipped += 1
    return ImportStats(added, replaced, skipped)


def _same_answer(store: diskcache.Cache, key: str, response: LLMResponse, where: Path) -> bool:
    """Whether the stored entry under ``key`` reads whole and holds this response (a format-1
    entry of the same answer is the same answer; a damaged entry is not)."""
    raw = store.get(key, default=None, retry=True)
    try:
        _, stored = _read_entry(store, raw, key, where)
    except CorruptCacheError:
        return False
    return stored.to_json_dict() == response.to_json_dict()


def _checked_row(src: Path, i: int, key: Any, req_text: Any, resp_text: Any
                 ) -> tuple[str, Any, LLMResponse]:
    """(key, request payload, response) of export row ``i``; CacheImportError naming it when
    it is bad."""
    where = f"{src}: row {i} (key {key})"
    if not isinstance(key, str) or not isinstance(req_text, str) \
            or not isinstance(resp_text, str):
        raise CacheImportError(f"{where}: null or non-string cell")
    try:
        request_obj = json.loads(req_text)
        response_obj = json.loads(resp_text)
    except ValueError as exc:
        raise CacheImportError(f"{where}: invalid JSON: {exc}") from None
    expected = payload_key(request_obj)
    if key != expected:
        raise CacheImportError(f"{where}: key does not match the sha256 of its request_json "
                               f"(that is {expected}); refusing the import")
    try:
        response = LLMResponse.from_json_dict(response_obj)
    except ValueError as exc:
        raise CacheImportError(f"{where}: {exc}") from None
    return key, request_obj, response
