"""Choice-constrained requests on the mock and scripted backends, the cache's check that an
answer is one of the choices, and the endpoint that every request carries (torch-free)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest

from cache.llm import (
    CachedLLM,
    CacheMissError,
    LLMBackendError,
    LLMCallError,
    LLMRequest,
    LLMResponse,
    Message,
    request_key,
)
from cache.llm.mock import MockLLM, ScriptedLLM
from cache.llm.prompts import build_landmark_prompt

LANDMARK = build_landmark_prompt("Go to the bedroom and turn on the lamp next to the bed")


def test_mock_returns_its_answer_when_it_is_a_choice() -> None:
    llm = CachedLLM(MockLLM(), mode="off")
    normal = llm.chat(Message.user(LANDMARK)).response.text
    assert normal == "with landmark"
    both = ("without landmark", "with landmark")
    assert llm.chat(Message.user(LANDMARK), choices=both).response.text == "with landmark"
    # Not a choice itself: the first choice that starts it ("without" does not start it).
    assert llm.chat(Message.user(LANDMARK), choices=("without", "with", "with landmark!")
                    ).response.text == "with"
    # Nothing fits: the first choice.
    resp = llm.chat(Message.user(LANDMARK), choices=("yes", "no")).response
    assert resp.text == "yes" and resp.choice_scores is None and resp.completion_tokens == 1


def test_mock_choice_mode_ignores_stop_and_max_tokens() -> None:
    llm = CachedLLM(MockLLM(), mode="off")
    assert llm.chat(Message.user(LANDMARK), max_tokens=1).response.text == "with"
    assert llm.chat(Message.user(LANDMARK), max_tokens=1, stop=["land"],
                    choices=("without landmark", "with landmark")).response.text == \
        "with landmark"


def test_scripted_answer_must_be_a_choice() -> None:
    be = ScriptedLLM(["Found", "maybe"])
    llm = CachedLLM(be, mode="off")
    assert llm.chat(Message.user("q"), choices=["Found", "Not found"]).response.text == "Found"
    with pytest.raises(LLMCallError) as info:
        llm.chat(Message.user("q"), choices=["Found", "Not found"])
    assert isinstance(info.value.__cause__, ValueError)
    assert "'maybe' is not one of" in str(info.value.__cause__)
    assert len(be.calls) == 1  # the refused answer was not consumed


class FixedBackend:
    """Answers every request with one text; has an endpoint, like a real server."""

    name = "fixed"

    def __init__(self, text: str, endpoint: str = "http://127.0.0.1:8000/v1",
                 model: str = "m") -> None:
        self.text, self.endpoint, self.model = text, endpoint, model
        self.calls = 0

    def describe(self) -> dict[str, Any]:
        return {"backend": self.name, "model": self.model}

    def complete(self, request: LLMRequest) -> LLMResponse:
        self.calls += 1
        return LLMResponse(self.text, 1, 1, 0.0, 1700000000.0, 0.0)


def test_an_off_list_answer_is_an_error_and_never_cached(tmp_path: Path) -> None:
    be = FixedBackend("perhaps")
    with CachedLLM(be, tmp_path) as llm:
        with pytest.raises(LLMCallError, match="not one of the request's choices") as info:
            llm.chat(Message.user("q"), choices=["yes", "no"])
        assert isinstance(info.value.__cause__, LLMBackendError)
        assert info.value.event.error is not None and len(llm) == 0
        # The same backend's free-text answer is fine.
        assert llm.chat(Message.user("q")).response.text == "perhaps" and len(llm) == 1


def test_requests_carry_the_backend_endpoint_and_mismatches_are_refused(tmp_path: Path) -> None:
    a = CachedLLM(FixedBackend("x", "http://127.0.0.1:8000/v1"), tmp_path / "a")
    b = CachedLLM(FixedBackend("x", "http://127.0.0.1:8001/v1"), tmp_path / "b")
    ra, rb = a.request(Message.user("q")), b.request(Message.user("q"))
    assert (ra.endpoint, rb.endpoint) == ("http://127.0.0.1:8000/v1", "http://127.0.0.1:8001/v1")
    assert request_key(ra) != request_key(rb)
    assert request_key(ra) == request_key(a.request(Message.user("q")))
    with pytest.raises(ValueError, match=r"fixed/m@http://127.0.0.1:8001/v1, this CachedLLM "
                                         r"wraps fixed/m@http://127.0.0.1:8000/v1"):
        a.complete(rb)
    assert a.backend.calls == 0 and len(a) == 0  # type: ignore[attr-defined]
    # The mock names the hash of its own sources (an edited prompt reader is another model);
    # backends without an endpoint (scripted) give "".
    from cache.llm.mock import ScriptedLLM
    from cache.llm.mock_kit import mock_sources_hash

    assert CachedLLM(MockLLM(), mode="off").request(Message.user("q")).endpoint == \
        f"mock-sources-{mock_sources_hash()}"
    assert CachedLLM(ScriptedLLM([]), mode="off").request(Message.user("q")).endpoint == ""
    a.close()
    b.close()


def test_replay_miss_names_endpoint_and_choices(tmp_path: Path) -> None:
    with CachedLLM(FixedBackend("yes"), tmp_path, "replay") as llm:
        with pytest.raises(CacheMissError) as info:
            llm.chat(Message.user("q"), choices=["yes", "no"])
    text = str(info.value)
    assert "endpoint: 'http://127.0.0.1:8000/v1'" in text and "choices: ['yes', 'no']" in text


def test_choices_must_be_a_sequence_of_strings() -> None:
    llm = CachedLLM(MockLLM(), mode="off")
    with pytest.raises(TypeError):
        llm.request(Message.user("q"), choices="yes")
