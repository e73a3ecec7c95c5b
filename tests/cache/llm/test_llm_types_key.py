"""LLM layer: request types, the cache key, prices and the Usage accumulator."""

from __future__ import annotations

import dataclasses
import hashlib
import json

import pytest

from cache.llm import (
    ImagePart,
    LLMEvent,
    LLMRequest,
    LLMResponse,
    Message,
    TextPart,
    Usage,
    cost_usd,
    key_parts,
    price_of,
    request_key,
    request_payload,
)
from cache.llm.key import canonical_json, payload_key

PNG_BYTES = b"\x89PNG\r\n\x1a\nnot really a png but bytes are bytes"


def make_request(**overrides: object) -> LLMRequest:
    fields: dict[str, object] = dict(
        backend="openai", model="gpt-4o",
        messages=(Message.system("You are terse."), Message.user("Describe:", ImagePart(PNG_BYTES))),
        temperature=0.0, max_tokens=64, stop=("\nObservation:",), seed=7,
        prompt_version="explorer-v1", sample_index=0)
    fields.update(overrides)
    return LLMRequest(**fields)  # type: ignore[arg-type]


def test_types_are_frozen_and_normalised() -> None:
    msg = Message("user", "hello")  # type: ignore[arg-type]
    assert msg.content == (TextPart("hello"),)
    with pytest.raises(dataclasses.FrozenInstanceError):
        msg.role = "system"  # type: ignore[misc]
    req = make_request(stop="STOP", temperature=0)
    assert req.stop == ("STOP",) and isinstance(req.temperature, float)
    with pytest.raises(ValueError):
        Message("robot", "hi")  # type: ignore[arg-type]
    with pytest.raises(ValueError):
        make_request(max_tokens=0)
    with pytest.raises(ValueError):
        make_request(messages=())


def test_image_part_hash_and_repr() -> None:
    part = ImagePart(PNG_BYTES)
    assert part.sha256 == hashlib.sha256(PNG_BYTES).hexdigest()
    assert "PNG" not in repr(part)  # raw bytes are never printed


def test_key_is_sha256_of_canonical_json_worked_out_by_hand() -> None:
    req = LLMRequest(backend="mock", model="m", messages=(Message.user("hi"),))
    # Written out independently of request_payload: sorted keys, no spaces.
    expected_json = (
        '{"backend":"mock","choice_norm":"sum","choices":[],"endpoint":"","key_format":3,'
        '"max_tokens":256,'
        '"messages":[{"content":[{"text":"hi","type":"text"}],"role":"user"}],'
        '"model":"m","prompt_version":"","sample_index":0,"seed":0,"stop":[],'
        '"temperature":0.0}')
    assert request_key(req) == hashlib.sha256(expected_json.encode()).hexdigest()
    with_both = LLMRequest(backend="hf", model="m", messages=(Message.user("hi"),),
                           endpoint="tiny/model.gguf", choices=("yes", "no"),
                           choice_norm="per_char")
    expected_json = (
        '{"backend":"hf","choice_norm":"per_char","choices":["yes","no"],'
        '"endpoint":"tiny/model.gguf","key_format":3,'
        '"max_tokens":256,'
        '"messages":[{"content":[{"text":"hi","type":"text"}],"role":"user"}],'
        '"model":"m","prompt_version":"","sample_index":0,"seed":0,"stop":[],'
        '"temperature":0.0}')
    assert request_key(with_both) == hashlib.sha256(expected_json.encode()).hexdigest()


def test_key_is_stable_across_dict_ordering() -> None:
    payload = request_payload(make_request())
    reordered = dict(reversed(list(payload.items())))
    assert list(reordered) != list(payload)
    assert payload_key(reordered) == payload_key(payload) == request_key(make_request())
    # json.dumps without sort_keys would differ: the canonical form is what makes it stable.
    assert json.dumps(reordered) != json.dumps(payload)


@pytest.mark.parametrize("field,value", [
    ("temperature", 0.7), ("model", "gpt-4o-mini"), ("backend", "mock"), ("max_tokens", 65),
    ("stop", ()), ("seed", 8), ("seed", None), ("prompt_version", "explorer-v2"),
    ("sample_index", 1), ("endpoint", "http://127.0.0.1:8000/v1"),
    ("choices", ("with landmark", "without landmark")),
    ("choices", ("without landmark", "with landmark")),  # order matters: ties go to the first
    ("messages", (Message.system("You are terse."), Message.user("Describe:"))),
    ("messages", (Message.system("You are terse."),
                  Message.user("Describe:", ImagePart(PNG_BYTES + b"!")))),
])
def test_key_changes_with_every_output_relevant_field(field: str, value: object) -> None:
    assert request_key(make_request(**{field: value})) != request_key(make_request())


def test_the_key_written_piece_by_piece_is_the_payloads_hash() -> None:
    # request_key writes the canonical JSON itself (messages by hand, a long text's JSON
    # kept): on random requests -- quotes, backslashes, control characters, non-ASCII,
    # characters beyond the BMP, lone surrogates, images, long and repeated texts, seeds
    # None, float and int temperatures -- it must hash exactly what the payload's does
    import random

    rng = random.Random(3)
    alphabet = ['a', 'Z', '0', ' ', '"', "\\", '\n', '\t', '\x00', '\x1f', '\x7f', 'é',
                '\u2028', '中', '\U0001f600', '\ud800', '\udfff', '{', '}', ':', ',',
                '"messages":0', '\\"']
    long_text = "".join(rng.choice(alphabet) for _ in range(600))  # one object, reused

    def text() -> str:
        if rng.random() < 0.3:
            return long_text
        return "".join(rng.choice(alphabet) for _ in range(rng.choice([0, 1, 5, 300])))

    def part() -> TextPart | ImagePart:
        if rng.random() < 0.2:
            return ImagePart(text().encode("utf-8", "surrogatepass"),
                             rng.choice(["image/png", "image/jpeg"]))
        return TextPart(text())

    for _ in range(300):
        messages = tuple(Message(rng.choice(["system", "user", "assistant"]),
                                 tuple(part() for _ in range(rng.randint(1, 3))))
                         for _ in range(rng.randint(1, 3)))
        request = make_request(
            messages=messages, temperature=rng.choice([0, 0.0, 0.7, 1e-7, 2]),
            max_tokens=rng.randint(1, 4096), stop=tuple(text() for _ in range(rng.randint(0, 2))),
            seed=rng.choice([None, 0, 7]), prompt_version=text(), sample_index=rng.randint(0, 3),
            endpoint=rng.choice(["", "http://127.0.0.1:8000/v1", text()]),
            choices=tuple(dict.fromkeys("c" + text() for _ in range(rng.randint(0, 3)))),
            choice_norm=rng.choice(["sum", "per_char"]), backend="x" + text(), model="m" + text())
        assert request_key(request) == payload_key(request_payload(request))


def test_key_uses_image_hash_not_bytes() -> None:
    text = canonical_json(request_payload(make_request()))
    assert hashlib.sha256(PNG_BYTES).hexdigest() in text
    assert "PNG" not in text and "not really" not in text


def test_key_parts_for_messages() -> None:
    long = "x" * 500
    parts = key_parts(make_request(messages=(Message.user(long),)))
    assert parts["backend"] == "openai" and parts["model"] == "gpt-4o"
    assert parts["prompt_version"] == "explorer-v1"
    assert parts["last_message"] == "x" * 200
    assert parts["endpoint"] == "" and parts["choices"] == []
    assert parts["key"] == request_key(make_request(messages=(Message.user(long),)))


def test_prices() -> None:
    # 1M input + 1M output tokens of gpt-4o at 2.50 + 10.00 USD.
    assert cost_usd("openai", "gpt-4o", 1_000_000, 1_000_000) == pytest.approx(12.5)
    assert cost_usd("openai", "gpt-3.5-turbo", 2000, 1000) == pytest.approx(0.0025)
    # Dated snapshots use their family; the longest family wins.
    assert price_of("gpt-4o-mini-2024-07-18") == price_of("gpt-4o-mini")
    assert price_of("gpt-4o-2024-08-06") == price_of("gpt-4o")
    assert cost_usd("mock", "anything", 10, 10) == 0.0
    assert cost_usd("hf", "SmolLM2", 10, 10) == 0.0
    assert cost_usd("openai", "Qwen/Qwen2.5-7B-Instruct", 10, 10) is None


def event(cache: str, cost: float | None, p: int = 10, c: int = 5,
          error: str | None = None) -> LLMEvent:
    return LLMEvent(key="k", backend="openai", model="gpt-4o", prompt_version="v", cache=cache,  # type: ignore[arg-type]
                    prompt_tokens=p, completion_tokens=c, cost_usd=cost, latency_s=1.0,
                    error=error)


def test_usage_sums_episode_and_run() -> None:
    ep1 = Usage.of([event("miss", 0.25), event("hit", 0.25)])
    ep2 = Usage.of([event("off", None), event("miss", None, p=0, c=0, error="boom")])
    run = ep1 + ep2
    assert (ep1.calls, ep1.hits, ep1.misses, ep1.total_tokens) == (2, 1, 1, 30)
    assert ep1.cost_usd == pytest.approx(0.5) and ep1.spent_usd == pytest.approx(0.25)
    assert (ep2.errors, ep2.unpriced_calls, ep2.cost_usd) == (1, 1, 0.0)
    assert run.calls == 4 and run.prompt_tokens == 30 and run.completion_tokens == 15
    assert run.cost_usd == pytest.approx(0.5) and run.spent_usd == pytest.approx(0.25)
    assert run.unpriced_calls == 1 and run.errors == 1 and run.uncached == 1
    assert ep1.calls == 2  # __add__ does not change its operands


def test_response_and_event_round_trip() -> None:
    resp = LLMResponse("hi", 3, 1, 0.5, 1700000000.0, None, "miss")
    back = LLMResponse.from_json_dict(json.loads(json.dumps(resp.to_json_dict())), cache="miss")
    assert back == resp
    ev = event("hit", 0.1)
    assert LLMEvent.from_dict(json.loads(json.dumps(ev.to_dict()))) == ev
    with pytest.raises(ValueError):
        LLMResponse.from_json_dict({"text": 3})


def test_choices_are_validated() -> None:
    assert make_request(choices=["a", "b"]).choices == ("a", "b")
    with pytest.raises(TypeError, match="not one string"):
        make_request(choices="ab")
    with pytest.raises(ValueError, match="duplicates"):
        make_request(choices=("a", "a"))
    with pytest.raises(ValueError, match="non-empty"):
        make_request(choices=("a", ""))
    with pytest.raises(TypeError):
        make_request(endpoint=None)


def test_choice_scores_round_trip_and_old_entries_still_read() -> None:
    resp = LLMResponse("yes", 3, 1, 0.5, 1700000000.0, 0.0, "miss", choice_scores=(-1.5, -2))
    assert resp.choice_scores == (-1.5, -2.0)
    stored = json.loads(json.dumps(resp.to_json_dict()))
    assert stored["choice_scores"] == [-1.5, -2.0]
    assert LLMResponse.from_json_dict(stored, cache="miss") == resp
    # A free-text answer is stored exactly as before the field existed, and such an entry
    # (no "choice_scores" key) reads back with None.
    plain = LLMResponse("hi", 3, 1, 0.5, 1700000000.0, None)
    assert set(plain.to_json_dict()) == {"text", "prompt_tokens", "completion_tokens",
                                         "latency_s", "created", "cost_usd"}
    assert LLMResponse.from_json_dict(plain.to_json_dict()).choice_scores is None
    with pytest.raises(ValueError):
        LLMResponse.from_json_dict({**stored, "choice_scores": "high"})
    with pytest.raises(ValueError, match="finite"):
        LLMResponse("yes", 1, 1, 0.0, 0.0, None, choice_scores=(float("-inf"),))
