"""The LLM cache key: sha256 of the canonical JSON of everything that changes a model's answer.

Owns the canonical form of a request (``request_payload``), its key (``request_key``) and the
human-readable parts of a key for error messages (``key_parts``). In: backend, model, endpoint
(the server's base URL without credentials, or the local model file's name), messages (images
by their sha256, never raw bytes), temperature, max_tokens, stop, seed, prompt_version,
sample_index, choices. Out: timeouts, retries, concurrency, credentials -- none of them is a
field of ``LLMRequest``, so none can leak in.
"""

from __future__ import annotations

import hashlib
from typing import Any

from cache.llm.types import ImagePart, LLMRequest, Message, TextPart
from harness.core.canonical import canonical_json as canonical_json  # the project's one writer

#: Bumped only if the canonical form itself changes (that invalidates every cached answer).
#: 2: ``endpoint`` and ``choices`` joined the payload.
KEY_FORMAT = 3


def _part_payload(part: TextPart | ImagePart) -> dict[str, Any]:
    if isinstance(part, TextPart):
        return {"type": "text", "text": part.text}
    return {"type": "image", "sha256": part.sha256, "mime_type": part.mime_type}


def _message_payload(message: Message) -> dict[str, Any]:
    return {"role": message.role, "content": [_part_payload(p) for p in message.content]}


def request_payload(request: LLMRequest) -> dict[str, Any]:
    """The JSON-able form of a request that the key is the hash of."""
    return {
        "key_format": KEY_FORMAT,
        "backend": request.backend,
        "model": request.model,
        "endpoint": request.endpoint,
        "messages": [_message_payload(m) for m in request.messages],
        "temperature": request.temperature,
        "max_tokens": request.max_tokens,
        "stop": list(request.stop),
        "seed": request.seed,
        "prompt_version": request.prompt_version,
        "sample_index": request.sample_index,
        "choices": list(request.choices),
        "choice_norm": request.choice_norm,
    }


def payload_key(payload: Any) -> str:
    """sha256 hex of a payload's canonical JSON (used to verify imported rows too)."""
    return hashlib.sha256(canonical_json(payload).encode("ascii")).hexdigest()


def request_key(request: LLMRequest) -> str:
    """The cache key of a request."""
    return payload_key(request_payload(request))


def key_parts(request: LLMRequest, *, max_chars: int = 200) -> dict[str, Any]:
    """The parts of a request a person needs to recognise it in an error message."""
    return {
        "key": request_key(request),
        "backend": request.backend,
        "model": request.model,
        "endpoint": request.endpoint,
        "prompt_version": request.prompt_version,
        "sample_index": request.sample_index,
        "choices": list(request.choices),
        "last_message": request.last_text[:max_chars],
    }
