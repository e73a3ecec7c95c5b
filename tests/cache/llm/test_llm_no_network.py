"""A ``--llm-cache`` replay makes no network call: the openai backend is warmed against a local
fake server, the server is shut and every socket connection of the process refused and counted;
the replay from the cache then connects nowhere and writes the same episodes."""

from __future__ import annotations

import json
import shutil
import socket
from collections.abc import Iterator
from http.server import BaseHTTPRequestHandler
from pathlib import Path
from typing import Any

import pyarrow.parquet as pq
import pytest
from click.testing import CliRunner
from fake_http import send_json, serving

from harness.cli.main import main

ANSWER = "Thought: nothing here fits the instruction.\nFinal Answer: Not found"


@pytest.fixture()
def fake_openai() -> Iterator[tuple[str, list[int]]]:
    seen = [0]

    class Handler(BaseHTTPRequestHandler):
        def do_POST(self) -> None:  # noqa: N802 (http.server's naming)
            self.rfile.read(int(self.headers.get("Content-Length", "0")))
            seen[0] += 1
            data = json.dumps({
                "id": "x", "object": "chat.completion",
                "choices": [{"index": 0, "finish_reason": "stop",
                             "message": {"role": "assistant", "content": ANSWER}}],
                "usage": {"prompt_tokens": 50, "completion_tokens": 10}}).encode()
            send_json(self, 200, data)

        def log_message(self, *args: Any) -> None:
            pass

    with serving(Handler) as port:
        yield f"http://127.0.0.1:{port}/v1", seen


def _replay(world: Path, cache: Path, runs: Path, *extra: str) -> Path:
    r = CliRunner().invoke(main, ["replay", "--agent", "navgpt", "--perception", "sim",
                                  "--llm-backend", "openai", "--llm-model", "fake-gpt",
                                  "--source", "fixture", "--root", str(world), "--cache-dir",
                                  str(cache), "--runs-dir", str(runs), "--limit", "2", *extra])
    assert r.exit_code == 0, r.output
    (run,) = [p for p in runs.iterdir() if p.is_dir() and not p.name.startswith(".")]
    return run


def test_llm_cache_replay_connects_nowhere(small_world: Path, small_perception: Path,
                                           tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                           fake_openai: tuple[str, list[int]]) -> None:
    url, seen = fake_openai
    for name in ("HTTP_PROXY", "HTTPS_PROXY", "ALL_PROXY", "http_proxy", "https_proxy",
                 "all_proxy", "OPENAI_API_KEY", "OPENAI_BASE_URL"):
        monkeypatch.delenv(name, raising=False)
    monkeypatch.setenv("HARNESS_LLM_BASE_URL", url)
    monkeypatch.setenv("HARNESS_LLM_API_KEY", "sk-test-not-a-key")
    cache = tmp_path / "cache"
    shutil.copytree(small_perception, cache)
    warm = _replay(small_world, cache, tmp_path / "runs1")
    assert seen[0] > 0  # the first replay did ask the server

    # the server is gone; any connection attempt is counted and refused
    attempts: list[Any] = []
    real_connect = socket.socket.connect

    def guard(self: socket.socket, address: Any) -> Any:
        attempts.append(address)
        raise ConnectionRefusedError(f"test: no network ({address})")

    monkeypatch.setattr(socket.socket, "connect", guard)
    monkeypatch.setattr(socket.socket, "connect_ex", guard)
    monkeypatch.setattr(socket, "create_connection", lambda *a, **k: guard(None, a))  # type: ignore[arg-type]
    # the guard does stop the openai backend's own transport (one attempt, no retry)
    from cache.llm import LLMBackendError, LLMRequest, Message, OpenAIBackend

    be = OpenAIBackend("fake-gpt", max_retries=0, sleep=lambda s: None)
    with pytest.raises(LLMBackendError, match="no network"):
        be.complete(LLMRequest(backend="openai", model="fake-gpt", endpoint=be.endpoint,
                               messages=(Message.user("hello"),)))
    assert attempts
    attempts.clear()
    asked = seen[0]
    cached = _replay(small_world, cache, tmp_path / "runs2", "--llm-cache")
    monkeypatch.setattr(socket.socket, "connect", real_connect)
    assert attempts == [] and seen[0] == asked
    assert (cached / "episodes.parquet").read_bytes() == (warm / "episodes.parquet").read_bytes()
    status = pq.read_table(cached / "calls.parquet").to_pylist()
    assert status and all(row["cache"] == "hit" for row in status), status[:3]
