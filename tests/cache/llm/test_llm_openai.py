"""The ``openai`` backend (the official ``openai`` client) against a local fake
OpenAI-compatible server on 127.0.0.1: nothing here reaches any other host."""

from __future__ import annotations

import base64
import email.utils
import json
import socket
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from http.server import BaseHTTPRequestHandler
from pathlib import Path
from typing import Any

import pytest
from fake_http import send_json, serving

from cache.llm import (
    CachedLLM,
    ImagePart,
    LLMBackendError,
    LLMCallError,
    LLMRefusalError,
    LLMRequest,
    Message,
    OpenAIBackend,
    create_backend,
    export_cache,
    request_key,
)

SECRET = "sk-test-7c1d9e0f-never-store-me"


@dataclass
class Script:
    """What the fake server answers, in order, and what it received.

    A reply is ``(status, headers, body)`` or ``(status, headers, body, delay_s)``: the server
    waits ``delay_s`` before answering (to make the client time out).
    """

    replies: list[tuple[Any, ...]] = field(default_factory=list)
    received: list[dict[str, Any]] = field(default_factory=list)
    auth: list[str | None] = field(default_factory=list)
    paths: list[str] = field(default_factory=list)
    headers: list[dict[str, str]] = field(default_factory=list)  # names lower-cased


def ok_body(text: str = "Final Answer: Found", prompt: int = 100, completion: int = 20) -> Any:
    return {"id": "x", "object": "chat.completion",
            "choices": [{"index": 0, "finish_reason": "stop",
                         "message": {"role": "assistant", "content": text}}],
            "usage": {"prompt_tokens": prompt, "completion_tokens": completion}}


@pytest.fixture()
def server() -> Iterator[tuple[str, Script]]:
    script = Script()

    class Handler(BaseHTTPRequestHandler):
        def do_POST(self) -> None:  # noqa: N802 (http.server's naming)
            length = int(self.headers.get("Content-Length", "0"))
            script.received.append(json.loads(self.rfile.read(length)))
            script.auth.append(self.headers.get("Authorization"))
            script.paths.append(self.path)
            script.headers.append({k.lower(): v for k, v in self.headers.items()})
            status, headers, body, *delay = script.replies.pop(0)
            if delay:
                time.sleep(delay[0])
            data = body.encode() if isinstance(body, str) else json.dumps(body).encode()
            try:
                send_json(self, status, data, headers)
            except OSError:  # the client gave up waiting (the timeout tests)
                pass

        def log_message(self, *args: Any) -> None:
            pass

    with serving(Handler) as port:
        yield f"http://127.0.0.1:{port}/v1", script


@pytest.fixture()
def env(monkeypatch: pytest.MonkeyPatch) -> pytest.MonkeyPatch:
    for name in ("HARNESS_LLM_API_KEY", "OPENAI_API_KEY", "HARNESS_LLM_BASE_URL",
                 "HARNESS_LLM_MODEL", "OPENAI_BASE_URL", "OPENAI_ADMIN_KEY",
                 "OPENAI_CUSTOM_HEADERS", "OPENAI_ORG_ID", "OPENAI_PROJECT_ID",
                 # A proxy would take loopback requests elsewhere.
                 "HTTP_PROXY", "HTTPS_PROXY", "ALL_PROXY", "http_proxy", "https_proxy",
                 "all_proxy"):
        monkeypatch.delenv(name, raising=False)
    monkeypatch.setenv("HARNESS_LLM_API_KEY", SECRET)
    return monkeypatch


def test_retries_429_twice_then_200_and_key_never_stored(
        server: tuple[str, Script], env: pytest.MonkeyPatch, tmp_path: Path) -> None:
    url, script = server
    script.replies = [(429, {"Retry-After": "3"}, {"error": "slow down"}),
                      (429, {}, {"error": "slow down"}),
                      (200, {}, ok_body("Final Answer: Not found!", 120, 7))]
    sleeps: list[float] = []
    be = create_backend("openai", model="gpt-4o", base_url=url, backoff_s=0.5,
                        sleep=sleeps.append)
    with CachedLLM(be, tmp_path / "llm") as llm:
        result = llm.chat([Message.system("sys"), Message.user("find the lamp")],
                          temperature=0.0, max_tokens=50, stop=["\nObservation:"], seed=3,
                          prompt_version="explorer-v1")
        again = llm.chat([Message.system("sys"), Message.user("find the lamp")],
                         temperature=0.0, max_tokens=50, stop=["\nObservation:"], seed=3,
                         prompt_version="explorer-v1")
    # Retry-After (3 s) honoured on the first 429; plain backoff 0.5 * 2**1 on the second.
    assert sleeps == [3.0, 1.0]
    assert len(script.received) == 3 and again.event.cache == "hit"
    assert script.auth == [f"Bearer {SECRET}"] * 3
    assert script.paths == ["/v1/chat/completions"] * 3
    # The official client sent it.
    assert all(h.get("user-agent", "").startswith("OpenAI/Python") for h in script.headers)
    assert script.received[0] == {
        "model": "gpt-4o", "temperature": 0.0, "max_tokens": 50, "stop": ["\nObservation:"],
        "seed": 3, "messages": [{"role": "system", "content": "sys"},
                                {"role": "user", "content": "find the lamp"}]}
    resp, ev = result
    assert resp.text == "Final Answer: Not found!" and ev.cache == "miss"
    assert (ev.prompt_tokens, ev.completion_tokens) == (120, 7)
    assert ev.cost_usd == pytest.approx((120 * 2.50 + 7 * 10.00) / 1e6)

    # The key appears nowhere: cache files, export, events, manifest spec, repr.
    for f in (tmp_path / "llm").rglob("*"):
        if f.is_file():
            assert SECRET.encode() not in f.read_bytes(), f
    export_cache(tmp_path / "e.parquet", tmp_path / "llm")
    assert SECRET.encode() not in (tmp_path / "e.parquet").read_bytes()
    assert SECRET not in json.dumps([ev.to_dict(), again.event.to_dict(), be.describe()])
    assert SECRET not in repr(be) and SECRET not in repr(llm.describe())


def test_images_go_as_base64_data_urls(server: tuple[str, Script],
                                       env: pytest.MonkeyPatch) -> None:
    url, script = server
    script.replies = [(200, {}, ok_body("a bed"))]
    png = b"\x89PNG fake image bytes"
    be = OpenAIBackend(model="gpt-4o", base_url=url)
    llm = CachedLLM(be, mode="off")
    llm.chat(Message.user("What is this?", ImagePart(png, "image/png")))
    content = script.received[0]["messages"][0]["content"]
    assert content == [{"type": "text", "text": "What is this?"},
                       {"type": "image_url", "image_url": {
                           "url": "data:image/png;base64," + base64.b64encode(png).decode()}}]


def test_key_is_scrubbed_from_errors_and_4xx_not_retried(
        server: tuple[str, Script], env: pytest.MonkeyPatch, tmp_path: Path) -> None:
    url, script = server
    script.replies = [(401, {}, f'{{"error": "invalid key {SECRET}"}}')]
    sleeps: list[float] = []
    be = OpenAIBackend(model="gpt-4o", base_url=url, sleep=sleeps.append)
    with CachedLLM(be, tmp_path) as llm:
        with pytest.raises(LLMCallError) as info:
            llm.chat(Message.user("hi"))
        assert len(llm) == 0  # errors are never cached
    assert sleeps == [] and len(script.received) == 1
    text = str(info.value) + str(info.value.__cause__) + str(info.value.event.error)
    assert "HTTP 401" in text and "invalid key ***" in text and SECRET not in text
    assert isinstance(info.value.__cause__, LLMBackendError)
    assert info.value.__cause__.status == 401


def test_refusal_and_missing_usage(server: tuple[str, Script], env: pytest.MonkeyPatch) -> None:
    url, script = server
    filtered = ok_body("")
    filtered["choices"][0]["finish_reason"] = "content_filter"
    no_usage = ok_body("fine")
    del no_usage["usage"]
    script.replies = [(200, {}, filtered), (200, {}, no_usage), (200, {}, "not json")]
    be = OpenAIBackend(model="my-local-model", base_url=url)
    llm = CachedLLM(be, mode="off")
    with pytest.raises(LLMCallError) as info:
        llm.chat(Message.user("x"))
    assert isinstance(info.value.__cause__, LLMRefusalError)
    resp = llm.chat(Message.user("y")).response
    assert (resp.text, resp.prompt_tokens, resp.cost_usd) == ("fine", 0, None)  # unpriced
    with pytest.raises(LLMCallError, match="non-JSON"):
        llm.chat(Message.user("z"))


def test_connection_errors_are_retried_then_reported(env: pytest.MonkeyPatch) -> None:
    with socket.socket() as s:  # a free loopback port with nothing listening
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    sleeps: list[float] = []
    be = OpenAIBackend(model="gpt-4o", base_url=f"http://user:pw@127.0.0.1:{port}/v1",
                       max_retries=2, backoff_s=0.25, timeout_s=2, sleep=sleeps.append)
    with pytest.raises(LLMBackendError, match="gave up after 3 attempts") as info:
        be.complete(CachedLLM(be, mode="off").request(Message.user("x")))
    assert sleeps == [0.25, 0.5] and info.value.retryable
    assert "pw" not in str(info.value) and be.describe()["base_url"] == f"http://127.0.0.1:{port}/v1"


def test_configuration_from_env(env: pytest.MonkeyPatch) -> None:
    env.setenv("HARNESS_LLM_MODEL", "gpt-3.5-turbo")
    env.setenv("HARNESS_LLM_BASE_URL", "http://127.0.0.1:1/v1/")
    env.delenv("HARNESS_LLM_API_KEY")
    env.setenv("OPENAI_API_KEY", "fallback-key")
    be = OpenAIBackend()
    assert (be.model, be.url) == ("gpt-3.5-turbo", "http://127.0.0.1:1/v1/chat/completions")
    assert "fallback-key" not in repr(be) and "api_key=set" in repr(be)
    env.delenv("HARNESS_LLM_MODEL")
    with pytest.raises(ValueError, match="HARNESS_LLM_MODEL"):
        OpenAIBackend()
    # The key comes from the environment only: there is no option for it.
    with pytest.raises(TypeError):
        OpenAIBackend(model="gpt-4o", api_key="sk-x")  # type: ignore[call-arg]


def test_server_errors_back_off_exponentially(server: tuple[str, Script],
                                              env: pytest.MonkeyPatch) -> None:
    url, script = server
    script.replies = [(500, {}, "oops"), (503, {}, "busy"), (502, {}, "bad gateway"),
                      (200, {}, ok_body("ok"))]
    sleeps: list[float] = []
    be = OpenAIBackend(model="gpt-4o", base_url=url, backoff_s=1.0, max_backoff_s=3.0,
                       sleep=sleeps.append)
    assert CachedLLM(be, mode="off").chat(Message.user("x")).response.text == "ok"
    assert sleeps == [1.0, 2.0, 3.0]  # doubling, capped at max_backoff_s


def test_text_only_request_body_and_endpoint_in_the_request(server: tuple[str, Script],
                                                           env: pytest.MonkeyPatch) -> None:
    url, script = server
    script.replies = [(200, {}, ok_body("ok", 11, 2))]
    be = OpenAIBackend(model="gpt-4o", base_url=url + "/")
    llm = CachedLLM(be, mode="off")
    req = llm.request([Message.user("a", "b")], seed=None)
    assert req.endpoint == url == be.endpoint
    resp = llm.complete(req).response
    assert (resp.text, resp.prompt_tokens, resp.completion_tokens) == ("ok", 11, 2)
    # Several text parts still go as one plain string; no seed/stop keys when unset.
    assert script.received[0] == {"model": "gpt-4o", "temperature": 0.0, "max_tokens": 256,
                                  "messages": [{"role": "user", "content": "ab"}]}


def test_no_authorization_header_without_a_key(server: tuple[str, Script],
                                               env: pytest.MonkeyPatch) -> None:
    url, script = server
    env.delenv("HARNESS_LLM_API_KEY")
    # Credentials the openai client would otherwise pick up by itself are never sent.
    env.setenv("OPENAI_ADMIN_KEY", "admin-secret")
    env.setenv("OPENAI_CUSTOM_HEADERS", "Authorization: Bearer ambient-secret\nX-Extra: 1")
    script.replies = [(200, {}, ok_body("ok"))]
    be = OpenAIBackend(model="local-model", base_url=url)
    assert "api_key=unset" in repr(be)
    assert CachedLLM(be, mode="off").chat(Message.user("x")).response.text == "ok"
    assert script.auth == [None]
    assert "authorization" not in script.headers[0]
    assert script.headers[0].get("x-extra") == "1"  # the env's other headers still apply


def test_url_credentials_are_never_sent_or_shown(server: tuple[str, Script],
                                                 env: pytest.MonkeyPatch) -> None:
    url, script = server
    with_creds = url.replace("http://", "http://user:hunter2@")
    script.replies = [(401, {}, "bad"), (200, {}, ok_body("ok"))]
    be = OpenAIBackend(model="gpt-4o", base_url=with_creds)
    llm = CachedLLM(be, mode="off")
    with pytest.raises(LLMCallError) as info:
        llm.chat(Message.user("x"))
    assert llm.chat(Message.user("x")).response.text == "ok"
    # The key goes as the bearer token, not replaced by Basic auth from the URL.
    assert script.auth == [f"Bearer {SECRET}"] * 2
    shown = [str(info.value), str(info.value.__cause__), repr(be), json.dumps(be.describe()),
             be.endpoint, be.url]
    assert not any("hunter2" in t or "user:" in t for t in shown)


def test_retry_after_forms_and_cap(server: tuple[str, Script],
                                   env: pytest.MonkeyPatch) -> None:
    url, script = server
    soon = email.utils.formatdate(time.time() + 120, usegmt=True)
    script.replies = [(503, {"Retry-After": "9999"}, "busy"),        # capped at 30
                      (429, {"Retry-After": soon}, "later"),          # HTTP date: ~120 s
                      (429, {"retry-after-ms": "250", "Retry-After": "7"}, "ms wins"),
                      (408, {"Retry-After": "soon-ish"}, "unparseable: plain backoff"),
                      (200, {}, ok_body("ok"))]
    sleeps: list[float] = []
    be = OpenAIBackend(model="gpt-4o", base_url=url, backoff_s=0.5, max_retry_after_s=30,
                       sleep=sleeps.append)
    assert CachedLLM(be, mode="off").chat(Message.user("x")).response.text == "ok"
    assert len(sleeps) == 4 and len(script.received) == 5
    assert sleeps[0] == 30.0
    assert 25.0 <= sleeps[1] <= 30.0  # 120 s asked, capped at 30
    assert sleeps[2] == 0.25
    assert sleeps[3] == 0.5 * 2 ** 3


def test_timeout_is_per_attempt_and_retried(server: tuple[str, Script],
                                            env: pytest.MonkeyPatch) -> None:
    url, script = server
    script.replies = [(200, {}, ok_body("too late"), 1.5), (200, {}, ok_body("on time"))]
    sleeps: list[float] = []
    be = OpenAIBackend(model="gpt-4o", base_url=url, timeout_s=0.3, backoff_s=0.1,
                       sleep=sleeps.append)
    start = time.monotonic()
    assert CachedLLM(be, mode="off").chat(Message.user("x")).response.text == "on time"
    assert time.monotonic() - start < 1.4  # the first attempt was cut at its timeout
    assert sleeps == [0.1] and len(script.received) == 2


def test_a_timeout_that_persists_is_reported(server: tuple[str, Script],
                                             env: pytest.MonkeyPatch) -> None:
    url, script = server
    script.replies = [(200, {}, ok_body("late"), 1.0)] * 2
    sleeps: list[float] = []
    be = OpenAIBackend(model="gpt-4o", base_url=url, timeout_s=0.2, max_retries=1,
                       backoff_s=0.1, sleep=sleeps.append)
    with pytest.raises(LLMBackendError, match=r"timeout.*gave up after 2 attempts") as info:
        be.complete(CachedLLM(be, mode="off").request(Message.user("x")))
    assert info.value.retryable and info.value.status is None and sleeps == [0.1]


def test_a_persistent_500_gives_up_and_is_not_cached(server: tuple[str, Script],
                                                     env: pytest.MonkeyPatch,
                                                     tmp_path: Path) -> None:
    url, script = server
    script.replies = [(500, {}, f"internal error, your key was {SECRET}")] * 3
    sleeps: list[float] = []
    be = OpenAIBackend(model="gpt-4o", base_url=url, max_retries=2, backoff_s=0.5,
                       sleep=sleeps.append)
    with CachedLLM(be, tmp_path) as llm:
        with pytest.raises(LLMCallError) as info:
            llm.chat(Message.user("x"))
        assert len(llm) == 0
    cause = info.value.__cause__
    assert isinstance(cause, LLMBackendError) and cause.retryable and cause.status == 500
    assert sleeps == [0.5, 1.0] and len(script.received) == 3
    text = str(info.value) + str(cause) + str(info.value.event.error)
    assert "HTTP 500" in text and "gave up after 3 attempts" in text
    assert "your key was ***" in text and SECRET not in text


@pytest.mark.parametrize("body,message", [
    ({"id": "x", "object": "chat.completion"}, "reply without choices"),
    ({"choices": []}, "reply without choices"),
    ([1, 2, 3], "not a JSON object"),
    ({"choices": [{"message": {"role": "assistant"}, "finish_reason": "stop"}]},
     "no text content"),
    ({"choices": [{"message": {"content": "x"}}], "usage": {"prompt_tokens": "many"}},
     "malformed usage"),
    ("{truncated", "non-JSON"),
])
def test_malformed_bodies_are_clear_backend_errors(server: tuple[str, Script],
                                                   env: pytest.MonkeyPatch, body: Any,
                                                   message: str) -> None:
    url, script = server
    script.replies = [(200, {}, body)]
    sleeps: list[float] = []
    be = OpenAIBackend(model="gpt-4o", base_url=url, sleep=sleeps.append)
    with pytest.raises(LLMBackendError, match=message) as info:
        be.complete(CachedLLM(be, mode="off").request(Message.user("x")))
    assert not isinstance(info.value, LLMRefusalError) and not info.value.retryable
    assert sleeps == []  # a malformed body is not retried


def test_refusal_field(server: tuple[str, Script], env: pytest.MonkeyPatch) -> None:
    url, script = server
    refused = ok_body("")
    refused["choices"][0]["message"] = {"role": "assistant", "content": None,
                                        "refusal": "I can't help with that."}
    script.replies = [(200, {}, refused)]
    be = OpenAIBackend(model="gpt-4o", base_url=url)
    with pytest.raises(LLMRefusalError, match="can't help"):
        be.complete(CachedLLM(be, mode="off").request(Message.user("x")))


def test_choice_mode_is_refused_before_any_request(server: tuple[str, Script],
                                                   env: pytest.MonkeyPatch) -> None:
    url, script = server
    be = OpenAIBackend(model="gpt-4o", base_url=url)
    llm = CachedLLM(be, mode="off")
    with pytest.raises(LLMCallError, match="needs a local model") as info:
        llm.chat(Message.user("Found or not?"), choices=["Found", "Not found"])
    assert isinstance(info.value.__cause__, LLMBackendError)
    assert script.received == []


def test_endpoint_is_in_the_key(env: pytest.MonkeyPatch) -> None:
    def key(base_url: str) -> str:
        return request_key(CachedLLM(OpenAIBackend(model="qwen2.5-7b", base_url=base_url),
                                     mode="off").request(Message.user("hello")))

    a, b = "http://127.0.0.1:8000/v1", "http://127.0.0.1:8001/v1"
    assert key(a) != key(b)  # same model id, two servers: two keys
    # One server, however its URL is written: one key (credentials never part of it).
    assert key(a) == key(a + "/") == key(a + "/chat/completions") \
        == key("http://someone:pw@127.0.0.1:8000/v1") == key("HTTP://127.0.0.1:8000/v1")
    # Transport settings and the key stay out of it.
    env.setenv("HARNESS_LLM_API_KEY", "another-key")
    fast = OpenAIBackend(model="qwen2.5-7b", base_url=a, timeout_s=1, max_retries=0)
    assert request_key(CachedLLM(fast, mode="off").request(Message.user("hello"))) == key(a)


def test_a_request_for_another_endpoint_is_refused(env: pytest.MonkeyPatch,
                                                   tmp_path: Path) -> None:
    be = OpenAIBackend(model="gpt-4o", base_url="http://127.0.0.1:9/v1")
    other = LLMRequest(backend="openai", model="gpt-4o", messages=(Message.user("x"),),
                       endpoint="http://127.0.0.1:10/v1")
    with CachedLLM(be, tmp_path) as llm:
        with pytest.raises(ValueError, match="127.0.0.1:10.*wraps openai/gpt-4o@"):
            llm.complete(other)
        with pytest.raises(ValueError, match="127.0.0.1:10"):
            be.complete(other)
        assert len(llm) == 0
