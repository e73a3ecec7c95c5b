"""The pipeline as a user runs it, checked for trust: three runs of every stage give the same
bytes, two replays at once over one cache corrupt and lose nothing, and an API key never
reaches a written file or a log."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from collections.abc import Iterator
from http.server import BaseHTTPRequestHandler
from pathlib import Path
from typing import Any

import pytest
from click.testing import CliRunner
from fake_http import send_json, serving

from harness.cli.main import main

HARNESS = [sys.executable, "-c", "import sys; from harness.cli.main import main; sys.exit(main())"]


def _harness(*args: str, env: dict[str, str] | None = None) -> str:
    """One ``harness`` command in its own process (its own hash seed); its stdout."""
    p = subprocess.run([*HARNESS, *args], capture_output=True, text=True, timeout=300,
                       env={**os.environ, "OMP_NUM_THREADS": "1", **(env or {})})
    assert p.returncode == 0, p.stderr[-2000:]
    return p.stdout


def _files(root: Path, skip: tuple[str, ...] = ()) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*"))
            if p.is_file() and not any(s in p.name for s in skip)}


# ---- three runs of the whole pipeline --------------------------------------------------------


def _pipeline(top: Path) -> dict[str, Any]:
    """fixtures build -> precompute -> build-dataset -> replay on the built dataset -> score,
    under ``top``; what each stage wrote. (The annotation verifier keeps it cheap: the
    perception verifier would load the MiniLM label embedder, ~20 s a run.)"""
    cache = top / "cache"
    root = Path(_harness("fixtures", "build", "--size", "small", "--seed", "0",
                         "--cache-dir", str(cache)).strip().splitlines()[-1])
    world = ["--source", "fixture", "--root", str(root), "--cache-dir", str(cache)]
    from harness.world import World

    eps = World(root, "fixture").episodes("val_unseen")
    scans = ",".join(sorted({e.scan for e in eps}))
    _harness("precompute", *world, "--scans", scans, "--kinds", "captions,detections",
             "--similarity", "fallback")
    _harness("build-dataset", *world, "--split", "val_unseen", "--verifier", "annotations",
             "--out", str(top / "vlnnf"))
    run = Path(_harness("replay", *world, "--dataset", str(top / "vlnnf"), "--agent", "random",
                        "--limit", "20", "--runs-dir", str(top / "runs")).strip())
    scored = _harness("score", *world, "--dataset", str(top / "vlnnf"), "--run", str(run),
                      "--json")
    from cache.perception.store import CATALOG_NAME, Catalog, perception_dir

    pdir = perception_dir(cache)
    catalogue = [(r.backend, r.kind, r.scan, r.part, r.status, r.rows, r.sha256, r.spec_hash,
                  r.input_hash) for r in Catalog(pdir / CATALOG_NAME).records()]
    return {"world": _files(root), "perception": _files(pdir / "data"), "catalogue": catalogue,
            "dataset": _files(top / "vlnnf"), "run": (run.name, _files(run)),
            "score": scored}


@pytest.mark.slow
def test_three_runs_of_the_whole_pipeline_are_byte_identical(tmp_path: Path) -> None:
    # Each stage's paths are the same in every run (one folder, emptied between runs), so
    # even the records that name the world folder must match byte for byte.
    top = tmp_path / "p"
    first = None
    for _ in range(3):
        got = _pipeline(top)
        assert got["run"][1] and got["dataset"] and got["perception"]
        if first is None:
            first = got
        else:
            assert got == first
        shutil.rmtree(top)


# ---- two replays at once over one cache ------------------------------------------------------


def _check_llm_cache(directory: Path) -> int:
    """Every answer parses, its request rebuilds from its segments, and it is stored under
    the hash of its own request; the count of answers."""
    import diskcache

    from cache.llm.cache import _answer_keys, _read_entry
    from cache.llm.key import payload_key

    with diskcache.Cache(str(directory)) as store:
        keys = list(_answer_keys(store))
        for key in keys:
            request, _ = _read_entry(store, store.get(key), str(key), directory)
            assert payload_key(request) == key  # _read_entry checks it too
    return len(keys)


@pytest.mark.slow
def test_two_replays_at_once_over_one_cache(small_world: Path, small_perception: Path,
                                            tmp_path: Path) -> None:
    cache = tmp_path / "cache"
    shutil.copytree(small_perception, cache)
    world = ["--source", "fixture", "--root", str(small_world), "--cache-dir", str(cache),
             "--perception", "sim", "--limit", "8"]
    jobs = [["--agent", "navgpt", "--llm-model", "mock-llm-v1"],
            ["--agent", "navgpt", "--llm-model", "mock-careful"],
            ["--agent", "mapgpt", "--llm-model", "mock-llm-v1"]]
    procs = [subprocess.Popen([*HARNESS, "replay", *world, *job, "--runs-dir",
                               str(tmp_path / f"runs{k}")], stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True,
                              env={**os.environ, "OMP_NUM_THREADS": "1"})
             for k, job in enumerate(jobs)]
    runs = []
    for p in procs:
        out, err = p.communicate(timeout=300)
        assert p.returncode == 0, err[-2000:]
        runs.append(Path(out.strip()))
    assert _check_llm_cache(cache / "llm") > 0
    # No lost write: replay-only reruns of all three find every answer, and give the same runs.
    for k, (job, run) in enumerate(zip(jobs, runs, strict=True)):
        again = Path(_harness("replay", *world, *job, "--llm-cache", "--runs-dir",
                              str(tmp_path / f"again{k}")).strip())
        assert again.name == run.name
        assert _files(again, skip=("calls",)) == _files(run, skip=("calls",))
        import pyarrow.parquet as pq

        assert set(pq.read_table(again / "calls.parquet").column("cache").to_pylist()) == {"hit"}


# ---- no API key in any written file or log ---------------------------------------------------

KEY = "sk-LEAKCHECK-4f1d2e3c9b8a7f6e5d4c"
URL_PASSWORD = "pw-LEAKCHECK-0a9b8c"


@pytest.fixture()
def echo_server() -> Iterator[str]:
    """An OpenAI-compatible server that answers every second call with an error whose body
    echoes the request's Authorization header (as a careless proxy would)."""
    calls = [0]

    class Handler(BaseHTTPRequestHandler):
        def do_POST(self) -> None:  # noqa: N802 (http.server's naming)
            self.rfile.read(int(self.headers.get("Content-Length", "0")))
            calls[0] += 1
            if calls[0] % 2 == 0:
                status = 400
                body: Any = {"error": {"message": "bad request from "
                                       f"{self.headers.get('Authorization')}"}}
            else:
                status = 200
                body = {"id": "x", "object": "chat.completion",
                        "choices": [{"index": 0, "finish_reason": "stop",
                                     "message": {"role": "assistant",
                                                 "content": "Final Answer: Not found"}}],
                        "usage": {"prompt_tokens": 10, "completion_tokens": 3}}
            data = json.dumps(body).encode()
            send_json(self, status, data)

        def log_message(self, *args: Any) -> None:
            pass

    with serving(Handler) as port:
        yield f"http://user:{URL_PASSWORD}@127.0.0.1:{port}/v1"


def test_no_api_key_in_any_written_file_or_log(small_world: Path, small_perception: Path,
                                               tmp_path: Path, echo_server: str,
                                               monkeypatch: pytest.MonkeyPatch) -> None:
    for name in ("HARNESS_LLM_API_KEY", "HTTP_PROXY", "HTTPS_PROXY", "ALL_PROXY",
                 "http_proxy", "https_proxy", "all_proxy", "OPENAI_BASE_URL"):
        monkeypatch.delenv(name, raising=False)
    monkeypatch.setenv("OPENAI_API_KEY", KEY)
    monkeypatch.setenv("HARNESS_LLM_BASE_URL", echo_server)
    cache = tmp_path / "cache"
    shutil.copytree(small_perception, cache)
    runs = tmp_path / "runs"
    res = CliRunner().invoke(main, ["replay", "--source", "fixture", "--root", str(small_world),
                                    "--cache-dir", str(cache), "--perception", "sim",
                                    "--limit", "2", "--max-steps", "3", "--agent", "navgpt",
                                    "--llm-backend", "openai", "--llm-model", "gpt-4o",
                                    "--runs-dir", str(runs)])
    assert res.exit_code == 0, res.output
    (run,) = [p for p in runs.iterdir() if not p.name.startswith(".")]
    import pyarrow.parquet as pq

    calls = pq.read_table(run / "calls.parquet").num_rows
    errors = [c for r in pq.read_table(run / "episodes.parquet").column("trace").to_pylist()
              for s in json.loads(r) for c in s["calls"] if c.get("error")]
    assert calls >= 2 and errors  # the echoed error bodies did reach the records
    # The errors named the server; the logs too (one `show`): still no secret.
    first = pq.read_table(run / "episodes.parquet").column("instr_id").to_pylist()[0]
    show = CliRunner().invoke(main, ["show", str(run), "--episode", first])
    assert show.exit_code == 0, show.output
    logs = res.output + show.output
    for secret in (KEY, URL_PASSWORD):
        assert secret not in logs
        for where in (runs, cache):
            leaked = [str(p) for p in where.rglob("*") if p.is_file()
                      and secret.encode() in p.read_bytes()]
            assert leaked == [], f"{secret} written to {leaked}"
