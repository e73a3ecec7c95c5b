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
from json.encoder import encode_basestring_ascii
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
    """The cache key of a request: ``payload_key(request_payload(request))``, the same
    text hashed, written without building and re-encoding the payload (``_key_text``)."""
    text = _key_text(request)
    if text is None:
        return payload_key(request_payload(request))
    return hashlib.sha256(text.encode("ascii")).hexdigest()


#: The last long texts' JSON, by id (each entry holds its text, so an id is not reused while
#: it is here): an agent's system prompt is one string for a whole run, encoded once.
_ENCODED: dict[int, tuple[str, str]] = {}
_ENCODED_KEPT = 8
_ENCODE_MEMO_MIN = 256
_MESSAGES_AT = '"messages":0'


def _encoded(text: str) -> str:
    if len(text) < _ENCODE_MEMO_MIN:
        return encode_basestring_ascii(text)
    hit = _ENCODED.get(id(text))
    if hit is not None and hit[0] is text:
        return hit[1]
    out = encode_basestring_ascii(text)
    if len(_ENCODED) >= _ENCODED_KEPT:
        del _ENCODED[next(iter(_ENCODED))]
    _ENCODED[id(text)] = (text, out)
    return out


def _key_text(request: LLMRequest) -> str | None:
    """``canonical_json(request_payload(request))`` built piece by piece: the payload without
    its messages through ``canonical_json`` (``"messages":0`` in their place: in canonical
    JSON a quote inside a string is escaped, so only the key itself reads so), and each
    message as that encoder writes it (keys sorted, compact, ``ensure_ascii``'s escaping);
    None for a part of a type this does not know (the caller then takes the general way)."""
    messages: list[str] = []
    for m in request.messages:
        parts: list[str] = []
        for part in m.content:
            if type(part) is TextPart and type(part.text) is str:
                parts.append(f'{{"text":{_encoded(part.text)},"type":"text"}}')
            elif (type(part) is ImagePart and type(part.sha256) is str
                  and type(part.mime_type) is str):
                parts.append(f'{{"mime_type":{encode_basestring_ascii(part.mime_type)},'
                             f'"sha256":{encode_basestring_ascii(part.sha256)},'
                             '"type":"image"}')
            else:
                return None
        if type(m.role) is not str:
            return None
        messages.append(f'{{"content":[{",".join(parts)}],"role":'
                        f'{encode_basestring_ascii(m.role)}}}')
    payload = request_payload(request)
    payload["messages"] = 0
    rest = canonical_json(payload)
    at = rest.index(_MESSAGES_AT) + len(_MESSAGES_AT) - 1
    return f"{rest[:at]}[{','.join(messages)}]{rest[at + 1:]}"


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
