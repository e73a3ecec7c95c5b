"""The on-disk LLM answer cache, its strict replay mode, and its Parquet export/import.

Owns ``CachedLLM`` (the one door every model call of the project goes through), the stored
value format (JSON, never pickles), and ``export_cache``/``import_cache`` (one Parquet file with
columns ``key, request_json, response_json``, so one user's paid run replays for another).

Modes: ``off`` (no cache at all), ``read-write`` (hit, else call and store), ``replay`` (hit,
else ``CacheMissError``). Entries never expire (no eviction); failed calls are never stored.
The store is ``diskcache`` (SQLite underneath), safe for several processes sharing one
directory; when two processes miss the same key at once, the first stored answer wins and both
return it, so every process sees the answer the cache will replay.
"""

from __future__ import annotations

import dataclasses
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
from harness.config import cache_root
from harness.tempfiles import clean_stale, temp_path

CacheMode: TypeAlias = Literal["off", "read-write", "replay"]
CACHE_MODES: tuple[str, ...] = ("off", "read-write", "replay")

#: Version of the stored value's JSON layout; bump if it changes. (The response's optional
#: ``choice_scores`` key did not bump it: readers ignore keys they do not know, and
#: ``LLMResponse.from_json_dict`` reads entries without it.)
VALUE_FORMAT = 1

#: Column names of a cache export.
EXPORT_COLUMNS: tuple[str, str, str] = ("key", "request_json", "response_json")


def default_cache_dir(root: str | Path | None = None) -> Path:
    """``<cache root>/llm`` (see ``harness.config.cache_root``)."""
    return cache_root(root) / "llm"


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


def _stored_value(request_obj: Any, response: LLMResponse) -> str:
    return canonical_json({"format": VALUE_FORMAT, "request": request_obj,
                           "response": response.to_json_dict()})


def _parse_stored(raw: Any, key: str, where: Path) -> tuple[dict[str, Any], LLMResponse]:
    """(request payload, response) of a stored value; a malformed entry is an error."""
    try:
        if not isinstance(raw, str):
            raise ValueError(f"value is {type(raw).__name__}, not JSON text")
        obj = json.loads(raw)
        if obj.get("format") != VALUE_FORMAT:
            raise ValueError(f"unknown value format {obj.get('format')!r}")
        return obj["request"], LLMResponse.from_json_dict(obj["response"], cache="hit")
    except (ValueError, KeyError, AttributeError, TypeError) as exc:
        raise CorruptCacheError(f"{where}: corrupt LLM cache entry {key}: {exc}") from None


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
        payload = request_payload(request)
        key = payload_key(payload)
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
            _, response = _parse_stored(raw, key, self.cache_dir)
            return LLMResult(response, _event(request, key, "hit", response))
        if self.mode == "replay":
            raise CacheMissError(key_parts(request))

        response = self._call_backend(request, key, "miss")
        stored = _stored_value(payload, response)
        if not self._store.add(key, stored, retry=True):
            # Another process stored this key first: use its answer, the one that will replay.
            raw = self._store.get(key, default=None, retry=True)
            if raw is not None:
                _, response = _parse_stored(raw, key, self.cache_dir)
        response = _with_status(response, "miss")
        return LLMResult(response, _event(request, key, "miss", response))

    def contains(self, request: LLMRequest) -> bool:
        """Whether the request has a cached answer (always ``False`` in ``off``)."""
        return self._store is not None and request_key(request) in self._store

    def __len__(self) -> int:
        return 0 if self._store is None else len(self._store)

    def close(self) -> None:
        if self._store is not None:
            self._store.close()

    def __enter__(self) -> CachedLLM:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def open_llm(backend: str, model: str | None = None, mode: CacheMode | str = "read-write",
             cache_root_dir: str | Path | None = None) -> CachedLLM:
    """The cached LLM every command opens from its options (``--llm-backend``, ``--llm-model``,
    ``--llm-cache-mode`` / ``--llm-cache``, ``--cache-dir``). For ``hf`` the model is the model
    directory or a ``.gguf`` file in one (in ``replay`` mode it need not exist); for the others
    it is the model id (default: the backend's own)."""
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
    return CachedLLM(be, default_cache_dir(cache_root_dir), mode=mode)  # type: ignore[arg-type]


def _with_status(response: LLMResponse, status: CacheStatus) -> LLMResponse:
    return dataclasses.replace(response, cache=status)


# ----------------------------------------------------------------------- maintenance, export


@dataclass(frozen=True)
class CacheStats:
    """Size of an LLM cache directory.

    Attributes:
        directory: the cache directory.
        entries: number of stored answers.
        volume_bytes: bytes on disk (SQLite file plus any value files).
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
            return CacheStats(directory, len(store), int(store.volume()))
        except sqlite3.DatabaseError as exc:
            raise _unreadable(directory, exc) from None


def clear_cache(cache_dir: str | Path | None = None) -> int:
    """Delete every entry of a cache directory; returns how many were removed."""
    directory = Path(cache_dir) if cache_dir is not None else default_cache_dir()
    if not directory.exists():
        return 0
    with _open_store(directory) as store:
        return int(store.clear(retry=True))


def _iter_entries(store: diskcache.Cache, where: Path, only: Collection[str] | None = None
                  ) -> Iterator[tuple[str, str, str]]:
    wanted = set(only) if only is not None else None
    for key in sorted(store.iterkeys()):
        if wanted is not None and key not in wanted:
            continue
        raw = store.get(key, default=None, retry=True)
        if raw is None:  # removed while iterating
            continue
        request_obj, response = _parse_stored(raw, str(key), where)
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

    def checked() -> Iterator[tuple[str, str]]:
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
        for key, value in checked():
            if store.add(key, value, retry=True):
                added += 1
            elif overwrite and store.get(key, retry=True) != value:
                store.set(key, value, retry=True)
                replaced += 1
            else:
                skipped += 1
    return ImportStats(added, replaced, skipped)


def _checked_row(src: Path, i: int, key: Any, req_text: Any, resp_text: Any) -> tuple[str, str]:
    """(key, stored value) of export row ``i``; CacheImportError naming it when it is bad."""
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
    return key, _stored_value(request_obj, response)
