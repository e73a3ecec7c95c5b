"""Errors of the LLM layer.

Owns the exception types raised by backends and the cache. None of them is ever cached; each
message says what failed and, where one exists, which request (by its key parts).
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from harness.core.errors import CacheMiss, HarnessError

if TYPE_CHECKING:
    from cache.llm.types import LLMEvent


class LLMError(HarnessError):
    """Base class of the LLM layer's errors."""


class LLMBackendError(LLMError):
    """A backend could not produce an answer (HTTP error, connection failure, bad reply).

    Attributes:
        retryable: whether the failure was of a kind that was retried (429/5xx/connection).
        status: HTTP status when there was one.
    """

    def __init__(self, message: str, *, retryable: bool = False, status: int | None = None
                 ) -> None:
        super().__init__(message)
        self.retryable = retryable
        self.status = status


class LLMRefusalError(LLMBackendError):
    """The model refused or was filtered (e.g. ``finish_reason == "content_filter"``)."""


class UnknownBackendError(LLMError, KeyError):
    """No backend is registered under the requested name."""

    def __str__(self) -> str:  # KeyError would quote the message
        return str(self.args[0]) if self.args else ""


class CacheMissError(LLMError, CacheMiss):
    """Replay-only mode found no cached answer. The message prints the key and its parts."""

    def __init__(self, parts: dict[str, Any]) -> None:
        self.parts = parts
        lines = [f"LLM cache miss in replay-only mode: key {parts.get('key')}"]
        for name in ("backend", "model", "endpoint", "prompt_version", "sample_index",
                     "choices"):
            lines.append(f"  {name}: {parts.get(name)!r}")
        lines.append(f"  last message (first 200 chars): {parts.get('last_message')!r}")
        lines.append("Run once with --llm-cache-mode read-write, the default (or `harness llm "
                     "import` a cache export), to fill it. A replay of a `make tables` row "
                     "needs the suite's dataset and world: `harness tables --commands` prints "
                     "each row's command.")
        super().__init__("\n".join(lines))


class ModelNotFoundError(LLMError, FileNotFoundError):
    """The hf backend's model folder does not exist (it loads local folders only)."""


class CorruptCacheError(LLMError, CacheMiss):
    """The LLM cache's database, or an entry in it, cannot be read. Like a miss it stops a
    replay (every later call may meet it; recording it as one episode's agent error would
    score a broken cache as a bad agent); the message names the file or key."""


class CacheImportError(LLMError):
    """A cache export cannot be imported; the message names the offending row."""


class LLMCallError(LLMError):
    """A cached call failed; ``event`` is the call's event (with ``error`` set) for the record.

    The backend's exception is the ``__cause__``.
    """

    def __init__(self, message: str, event: LLMEvent) -> None:
        super().__init__(message)
        self.event = event
