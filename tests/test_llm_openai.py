"""The ``openai`` backend against a local fake OpenAI-compatible server (loopback only)."""

from __future__ import annotations

import base64
import json
import socket
import threading
from collections.abc import Iterator
from dataclasses import dataclass, field
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from typing import Any

import pytest

from cache.llm import (
    CachedLLM,
    ImagePart,
    LLMBackendError,
    LLMCallError,
    LLMRefusalError,
    Message,
    OpenAIBackend,
    create_backend,
    export_cache,
)

SECRET = "sk-test-7c1d9e0f-never-store-me"


@dataclass
class Script:
    """What the fake server answers, in order, and what it received."""

    replies: list[tuple[int, dict[str, str], Any]] = field(default_factory=list)
    received: list[dict[str, Any]] = field(default_factory=list)
    auth: list[str | None] = field(default_factory=list)
    paths: list[str] = field(default_factory=list)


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
            status, headers, body = script.replies.pop(0)
            data = body.encode() if isinstance(body, str) else json.dumps(body).encode()
            self.send_response(status)
            for k, v in headers.items():
                self.send_header(k, v)
            self.send_header("Content-Type", "application/json")
            self.send_header("Content-Length", str(len(data)))
            self.end_headers()
            self.wfile.write(data)

        def log_message(self, *args: Any) -> None:
            pass

    httpd = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
    thread = threading.Thread(target=httpd.serve_forever, daemon=True)
    thread.start()
    try:
        yield f"http://127.0.0.1:{httpd.server_address[1]}/v1", script
    finally:
        httpd.shutdown()
        httpd.server_close()


@pytest.fixture()
def env(monkeypatch: pytest.MonkeyPatch) -> pytest.MonkeyPatch:
    for name in ("HARNESS_LLM_API_KEY", "OPENAI_API_KEY", "HARNESS_LLM_BASE_URL",
                 "HARNESS_LLM_MODEL"):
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
