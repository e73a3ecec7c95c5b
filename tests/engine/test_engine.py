"""The engine seam (harness.engine): shards by scan run in local processes or as Ray tasks,
with progress, bounded retries of failures that may be transient, and the harness's own errors
stopping the run at once; replay and precompute write the same bytes on either engine."""

from __future__ import annotations

import os
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import engine_jobs
import pytest
from where import REPO, TESTS

from harness.core.errors import CacheMiss, HarnessError
from harness.engine import EngineConfig, EngineError, Job, Shard, run_shards, start_helpers

HERE = TESTS


def _shards(marker: Path, behaviours: dict[int, str], n: int = 5) -> list[Shard]:
    return [Shard(f"scan s{v}", (v, behaviours.get(v, "ok"), str(marker)), 2) for v in range(n)]


def _run(cfg: EngineConfig, shards: list[Shard], here: bool = False
         ) -> tuple[dict[int, Any], list[int]]:
    ticks: list[int] = []
    job = Job(engine_jobs.setup, (10,), engine_jobs.run)
    kw = {"here": engine_jobs.setup(10)} if here else {}
    out = dict(run_shards(job, shards, cfg, ticks.append, "test run", **kw))
    return out, ticks


def _attempts(marker: Path, v: int) -> int:
    return int((marker / f"shard-{v}").read_text())


# (workers, whether this process works too): one worker here; two helper processes; this
# process and one helper (replay and precompute hand over their state: ``here``)
LOCAL = [(EngineConfig(workers=1, retries=2), False), (EngineConfig(workers=2, retries=2), False),
         (EngineConfig(workers=2, retries=2), True)]
LOCAL_IDS = ["inline", "two-processes", "here-and-a-helper"]


@pytest.mark.parametrize("cfg,here", LOCAL, ids=LOCAL_IDS)
def test_every_shard_once_with_its_progress(cfg: EngineConfig, here: bool,
                                            tmp_path: Path) -> None:
    out, ticks = _run(cfg, _shards(tmp_path, {}), here)
    assert out == {v: 10 * v for v in range(5)}
    assert sum(ticks) == 5 * 2  # each shard's weight, counted once
    assert all(_attempts(tmp_path, v) == 1 for v in range(5))


@pytest.mark.parametrize("cfg,here", LOCAL, ids=LOCAL_IDS)
def test_a_flaky_shard_is_retried_and_counted_once(cfg: EngineConfig, here: bool,
                                                   tmp_path: Path) -> None:
    out, ticks = _run(cfg, _shards(tmp_path, {3: "flaky"}), here)
    assert out == {v: 10 * v for v in range(5)}
    assert _attempts(tmp_path, 3) == 2 and _attempts(tmp_path, 2) == 1
    assert sum(ticks) == 10  # the failed attempt's progress is taken back


@pytest.mark.parametrize("cfg,here", LOCAL, ids=LOCAL_IDS)
def test_a_shard_that_keeps_failing_is_named(cfg: EngineConfig, here: bool,
                                             tmp_path: Path) -> None:
    with pytest.raises(EngineError, match=r"test run: scan s1 failed after 3 attempt\(s\): "
                                          r"RuntimeError: shard 1 is broken"):
        _run(cfg, _shards(tmp_path, {1: "broken"}), here)
    assert _attempts(tmp_path, 1) == 3


@pytest.mark.parametrize("cfg,here", LOCAL, ids=LOCAL_IDS)
@pytest.mark.parametrize("behaviour,error", [("harness", HarnessError), ("miss", CacheMiss)])
def test_the_harness_errors_stop_at_once(cfg: EngineConfig, here: bool, behaviour: str,
                                         error: type[HarnessError], tmp_path: Path) -> None:
    with pytest.raises(error, match="shard 0: ") as info:
        _run(cfg, _shards(tmp_path, {0: behaviour}), here)
    assert not isinstance(info.value, EngineError)
    assert _attempts(tmp_path, 0) == 1  # deterministic: never retried


def test_here_and_a_helper_both_take_shards(tmp_path: Path) -> None:
    # two shards, two workers: this process takes one, the spawned helper is handed the other
    out, ticks = _run(EngineConfig(workers=2), _shards(tmp_path, {0: "pid", 1: "pid"}, n=2),
                      here=True)
    assert os.getpid() in out.values() and len(set(out.values())) == 2
    assert sum(ticks) == 4


def test_a_short_run_does_not_wait_for_its_helper(tmp_path: Path) -> None:
    # the helper needs five seconds to get ready; this process does the quick shards alone
    # meanwhile and the run ends without waiting for it
    t0 = time.monotonic()
    job = Job(engine_jobs.slow_setup, (10,), engine_jobs.run)
    out = dict(run_shards(job, _shards(tmp_path, {}), EngineConfig(workers=2),
                          here=engine_jobs.setup(10)))
    assert out == {v: 10 * v for v in range(5)}
    assert time.monotonic() - t0 < 4.0


def _until(what: Any, seconds: float = 15.0) -> Any:
    deadline = time.monotonic() + seconds
    while not (got := what()) and time.monotonic() < deadline:
        time.sleep(0.05)
    return got


def _ahead(marker: Path) -> set[int]:
    """The pids of the helpers started ahead (each left a mark as it preloaded)."""
    return {int(p.name.split("-")[1]) for p in marker.glob("preloaded-*")}


def _gone(pids: set[int]) -> bool:
    return not any(Path(f"/proc/{p}").exists() for p in pids)


PRELOAD = ("engine_preload",)


@pytest.mark.skipif(not Path("/proc/self").is_dir(), reason="reads /proc")
def test_helpers_run_their_exit_hooks_and_skip_their_teardown(tmp_path: Path) -> None:
    # once the run is done its helpers end at once, without the interpreter's teardown (the
    # caller's own exit waits for them; here that teardown would take 30 s), and their exit
    # hooks still run first (the reference memo is written by one)
    job = Job(engine_jobs.slow_teardown_setup, (10, str(tmp_path)), engine_jobs.run)
    out = dict(run_shards(job, _shards(tmp_path, {0: "pid", 1: "pid"}, n=2),
                          EngineConfig(workers=2)))
    pids = set(out.values())
    assert os.getpid() not in pids
    assert _until(lambda: _gone(pids))  # well before the 30 s
    assert {p.name for p in tmp_path.glob("exit-hook-*")} >= {f"exit-hook-{p}" for p in pids}


@pytest.mark.skipif(not Path("/proc/self").is_dir(), reason="reads /proc")
def test_helpers_started_ahead_run_the_shards_they_fit(tmp_path: Path) -> None:
    env = (("ENGINE_TEST_MARKER", str(tmp_path)),)
    cfg = EngineConfig(workers=2)
    with start_helpers(cfg, env, PRELOAD) as helpers:
        assert helpers.running and _until(lambda: _ahead(tmp_path))  # preloaded before the job
        job = Job(engine_jobs.setup, (10,), engine_jobs.run, env=env)
        out = dict(run_shards(job, _shards(tmp_path, {v: "pid" for v in range(4)}, n=4), cfg,
                              here=engine_jobs.setup(10), helpers=helpers))
        assert not helpers.running  # the run took them
    ahead = _ahead(tmp_path)
    assert len(ahead) == 1  # workers - 1: this process is the other worker
    assert set(out.values()) == {os.getpid(), *ahead}  # no other process was started
    assert _until(lambda: _gone(ahead))


@pytest.mark.skipif(not Path("/proc/self").is_dir(), reason="reads /proc")
def test_helpers_started_ahead_build_the_jobs_state_before_its_run(tmp_path: Path) -> None:
    # warmed for the job, the helper builds its state while the caller still gets its shards
    # ready, and the run keeps that state (built once per process)
    env = (("ENGINE_TEST_MARKER", str(tmp_path)),)
    cfg = EngineConfig(workers=2)
    job = Job(engine_jobs.marked_setup, (10, str(tmp_path)), engine_jobs.run, env=env)
    with start_helpers(cfg, env, PRELOAD) as helpers:
        helpers.warm(job)
        (ahead,) = _until(lambda: _ahead(tmp_path))
        assert _until(lambda: list(tmp_path.glob(f"setup-{ahead}-*")))  # before any shard
        out = dict(run_shards(job, _shards(tmp_path, {v: "pid" for v in range(4)}, n=4), cfg,
                              here=engine_jobs.setup(10), helpers=helpers))
    assert set(out.values()) == {os.getpid(), ahead}
    assert len(list(tmp_path.glob(f"setup-{ahead}-*"))) == 1


@pytest.mark.skipif(not Path("/proc/self").is_dir(), reason="reads /proc")
def test_helpers_started_ahead_that_do_not_fit_the_run_are_ended(tmp_path: Path) -> None:
    # started with another environment than the job's (a thread count read as numpy loads):
    # the run starts helpers of its own and the ones started ahead go
    env = (("ENGINE_TEST_MARKER", str(tmp_path)),)
    cfg = EngineConfig(workers=2)
    with start_helpers(cfg, env, PRELOAD) as helpers:
        assert _until(lambda: _ahead(tmp_path))
        job = Job(engine_jobs.setup, (10,), engine_jobs.run,
                  env=(*env, ("VLN_NF_TEST_OTHER", "1")))
        out = dict(run_shards(job, _shards(tmp_path, {v: "pid" for v in range(4)}, n=4), cfg,
                              here=engine_jobs.setup(10), helpers=helpers))
    ahead = _ahead(tmp_path)
    assert len(out) == 4 and not ahead & set(out.values())
    assert _until(lambda: _gone(ahead))


@pytest.mark.skipif(not Path("/proc/self").is_dir(), reason="reads /proc")
def test_helpers_started_ahead_that_no_run_takes_end_with_their_block(tmp_path: Path) -> None:
    env = (("ENGINE_TEST_MARKER", str(tmp_path)),)
    with pytest.raises(HarnessError, match="no world"):
        with start_helpers(EngineConfig(workers=3), env, PRELOAD) as helpers:
            assert _until(lambda: len(_ahead(tmp_path)) == 2)
            raise HarnessError("no world")  # the caller's inputs were bad, say
    assert not helpers.running
    assert _until(lambda: _gone(_ahead(tmp_path)))


def _results_folders(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> Path:
    """Where the engine's results folders go in this test (the system's temp folder, made
    this test's own)."""
    import tempfile

    folder = tmp_path / "tmp"
    folder.mkdir()
    monkeypatch.setattr(tempfile, "tempdir", str(folder))
    return folder


def test_large_results_come_back_through_files_that_go_with_the_run(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from harness.engine import base, local

    temp = _results_folders(monkeypatch, tmp_path)
    seen: list[bool] = []
    received = base._received

    def spy(out: Any, what: str, shard: Shard) -> Any:
        seen.append(isinstance(out, base._InFile))
        return received(out, what, shard)

    monkeypatch.setattr(local, "_received", spy)  # where the local engine looks it up
    behaviours = {0: "big", 1: "big", 2: "big", 3: "ok"}
    out, _ = _run(EngineConfig(workers=2), _shards(tmp_path, behaviours, n=4))
    for v in range(3):
        value, pid, text = out[v]
        assert (value, text) == (v, f"{v}:" + "x" * 3_000_000) and pid != os.getpid()
    assert out[3] == 30
    assert sorted(seen) == [False, True, True, True]  # the 3 MB results came in files
    assert list(temp.iterdir()) == []  # read and removed, and the run's folder with them


def test_a_stopped_run_leaves_no_results_behind(tmp_path: Path,
                                                monkeypatch: pytest.MonkeyPatch) -> None:
    temp = _results_folders(monkeypatch, tmp_path)
    behaviours = {0: "big", 1: "big", 2: "big", 3: "harness", 4: "big"}
    with pytest.raises(HarnessError, match="shard 3: bad input"):
        _run(EngineConfig(workers=2), _shards(tmp_path, behaviours, n=5))
    assert list(temp.iterdir()) == []
    with start_helpers(EngineConfig(workers=2), ()) as helpers:  # ended before any run
        assert helpers.running and len(list(temp.iterdir())) == 1
    assert list(temp.iterdir()) == []


def test_a_temp_folder_that_takes_no_results_leaves_them_to_the_pipe(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import tempfile

    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path / "absent"))  # mkdtemp fails
    out, _ = _run(EngineConfig(workers=2), _shards(tmp_path, {0: "big", 1: "big"}, n=2))
    assert [out[v][0] for v in range(2)] == [0, 1]
    assert out[1][2] == "1:" + "x" * 3_000_000


def test_results_of_a_killed_run_go_when_the_next_one_starts(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    temp = _results_folders(monkeypatch, tmp_path)
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"],
                          capture_output=True, text=True, check=True).stdout.strip()
    killed = temp / f".harness-results.tmp-{dead}-abc"  # its run was killed (SIGKILL)
    live = temp / f".harness-results.tmp-{os.getppid()}-def"  # another run, still going
    for folder in (killed, live):
        folder.mkdir()
        (folder / "shard-0-0-1.pickle").write_bytes(b"x" * 1000)
    other = temp / "harness-results-of-someone-else"
    other.mkdir()
    out, _ = _run(EngineConfig(workers=2), _shards(tmp_path, {}, n=2))
    assert out == {0: 0, 1: 10}
    assert sorted(p.name for p in temp.iterdir()) == sorted([live.name, other.name])


def test_one_worker_or_ray_starts_no_helpers_ahead() -> None:
    assert not start_helpers(EngineConfig(workers=1), ()).running
    assert not start_helpers(EngineConfig(name="ray", workers=4), ()).running
    with start_helpers(EngineConfig(workers=2), (), with_here=False) as two:
        assert two.running and two.count == 2  # no worker here: both are helpers


def test_a_fatal_error_stops_the_shard_running_here(tmp_path: Path) -> None:
    # one shard of ten seconds and one failing at once: whichever worker runs the slow one
    # (this process: it stops at its next report; the helper: terminated), the error comes
    # back in well under its ten seconds
    t0 = time.monotonic()
    with pytest.raises(HarnessError, match="shard 1: bad input"):
        _run(EngineConfig(workers=2), _shards(tmp_path, {0: "slow", 1: "harness"}, n=2),
             here=True)
    assert time.monotonic() - t0 < 8.0


def test_a_dead_worker_is_replaced_and_its_shard_rerun(tmp_path: Path) -> None:
    out, ticks = _run(EngineConfig(workers=2), _shards(tmp_path, {2: "die"}))
    assert out == {v: 10 * v for v in range(5)} and sum(ticks) == 10
    assert _attempts(tmp_path, 2) == 2


@pytest.mark.parametrize("here", [False, True], ids=["two-processes", "here-and-a-helper"])
def test_a_pool_found_broken_when_handing_out_a_shard_is_replaced(
        here: bool, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    # A helper can die between the look at the running shards and the hand-out of the next
    # one: the hand-out itself then fails. Here it is made to, on the third hand-out.
    from concurrent.futures import ProcessPoolExecutor
    from concurrent.futures.process import BrokenProcessPool

    submit = ProcessPoolExecutor.submit
    calls = {"n": 0}

    def flaky_submit(self: Any, fn: Any, /, *args: Any, **kwargs: Any) -> Any:
        calls["n"] += 1
        if calls["n"] == 3:
            raise BrokenProcessPool("a child process terminated abruptly")
        return submit(self, fn, *args, **kwargs)

    monkeypatch.setattr(ProcessPoolExecutor, "submit", flaky_submit)
    # half a second a shard, so that a helper (ready after about a second) takes some
    slow = {v: "pid" for v in range(6)}
    out, ticks = _run(EngineConfig(workers=2), _shards(tmp_path, slow, n=6), here)
    assert sorted(out) == list(range(6)) and sum(ticks) == 12
    assert calls["n"] > 3  # the pool was made anew and handed shards again


def test_a_shard_whose_worker_always_dies_is_named(tmp_path: Path) -> None:
    with pytest.raises(EngineError, match=r"scan s4 failed after 2 attempt\(s\): its worker "
                                          r"process died"):
        _run(EngineConfig(workers=2, retries=1), _shards(tmp_path, {4: "always-die"}))
    assert _attempts(tmp_path, 4) == 2


def test_a_script_without_a_main_guard_is_told_why_its_helpers_died(tmp_path: Path) -> None:
    """A script that starts helpers at import (no ``__main__`` guard) makes every helper run
    it again as it starts, and die: the error says so, with the guard to add."""
    script = tmp_path / "unguarded.py"
    script.write_text(
        "import engine_jobs\n"
        "from harness.engine import EngineConfig, Job, Shard, run_shards\n"
        f"shards = [Shard(f'scan s{{v}}', (v, 'ok', {str(tmp_path)!r}), 1) for v in range(4)]\n"
        "job = Job(engine_jobs.setup, (10,), engine_jobs.run)\n"
        "print(dict(run_shards(job, shards, EngineConfig(workers=2, retries=1), "
        "lambda n: None, 'test run')))\n")
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(REPO), str(HERE)]))
    r = subprocess.run([sys.executable, str(script)], env=env, capture_output=True, text=True,
                       timeout=120)
    assert r.returncode != 0
    # the error's line (the resource tracker may warn after it about the helpers' semaphores)
    (last,) = [line for line in r.stderr.splitlines() if line.startswith("harness.engine.")]
    assert ("test run: scan s0 failed after 2 attempt(s): its worker process died before it "
            "started the shard (killed, out of memory, or started again by the script") in last
    assert 'under `if __name__ == "__main__":`' in last
    # what the helpers printed as they died: Python's own word on the missing guard
    assert "bootstrapping phase" in r.stderr


def test_bad_engine_settings_are_one_line_errors() -> None:
    with pytest.raises(EngineError, match="--engine 'spark': engines are local, ray"):
        EngineConfig("spark")
    with pytest.raises(EngineError, match="--workers must be >= 1, got 0"):
        EngineConfig(workers=0)


def test_ray_absent_is_an_error_saying_what_to_install(tmp_path: Path,
                                                       monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "ray", None)  # import ray raises ImportError
    with pytest.raises(EngineError, match=r"pip install 'vln-nf-harness\[ray\]'"):
        _run(EngineConfig("ray"), _shards(tmp_path, {}))


# ---- Ray: a local cluster of two CPUs ---------------------------------------------------------

@pytest.fixture(scope="module")
def ray_cluster() -> Iterator[EngineConfig]:
    ray = pytest.importorskip("ray", reason="Ray is not installed (pip install "
                                            "'vln-nf-harness[ray]')")
    path = os.pathsep.join([str(REPO), str(HERE), os.environ.get("PYTHONPATH", "")])
    cfg = EngineConfig("ray", ray_init={"num_cpus": 2, "runtime_env": {
        "env_vars": {"PYTHONPATH": path}}})
    from harness.engine import ray_connect

    ray_connect(cfg)
    yield cfg
    ray.shutdown()


@pytest.mark.slow
def test_ray_runs_retries_and_names_shards(ray_cluster: EngineConfig, tmp_path: Path) -> None:
    (tmp_path / "a").mkdir()
    out, ticks = _run(ray_cluster, _shards(tmp_path / "a", {}))
    assert out == {v: 10 * v for v in range(5)} and sum(ticks) == 10
    (tmp_path / "b").mkdir()
    out, _ = _run(ray_cluster, _shards(tmp_path / "b", {1: "flaky", 3: "die"}))
    assert out == {v: 10 * v for v in range(5)}
    assert _attempts(tmp_path / "b", 1) == 2 and _attempts(tmp_path / "b", 3) == 2
    (tmp_path / "c").mkdir()
    with pytest.raises(EngineError, match=r"scan s2 failed after 3 attempt\(s\): "
                                          r"RuntimeError: shard 2 is broken"):
        _run(ray_cluster, _shards(tmp_path / "c", {2: "broken"}))
    (tmp_path / "d").mkdir()
    with pytest.raises(CacheMiss, match="shard 0: not cached"):
        _run(ray_cluster, _shards(tmp_path / "d", {0: "miss"}))
    assert _attempts(tmp_path / "d", 0) == 1


def _run_files(run: Path) -> dict[str, bytes]:
    return {n: (run / n).read_bytes() for n in ("manifest.json", "episodes.parquet", "steps.parquet")}


@pytest.mark.slow
def test_ray_replay_and_precompute_write_the_local_bytes(ray_cluster: EngineConfig,
                                                         small_world: Path,
                                                         tmp_path: Path) -> None:
    from cache.perception import PrecomputeConfig, precompute
    from cache.perception.store import CATALOG_NAME, Catalog, perception_dir
    from harness.runtime.replay import ReplayConfig, replay
    from harness.world import World

    w = World(small_world)
    cfg = ReplayConfig(split="val_unseen", source="fixture", root=str(small_world), seed=3)
    local = replay(w, cfg, "random", {}, tmp_path / "local", progress=False, workers=2)
    on_ray = replay(w, cfg, "random", {}, tmp_path / "ray", progress=False, engine=ray_cluster)
    assert local.name == on_ray.name and _run_files(local) == _run_files(on_ray)

    scans = sorted({e.scan for e in w.episodes("val_unseen")})[:2]
    shards = {}
    for name, eng in (("local", EngineConfig(workers=2)), ("ray", ray_cluster)):
        cache = tmp_path / f"cache-{name}"
        precompute(w, cache, PrecomputeConfig(kinds=("captions", "detections"),
                                              scans=tuple(scans), progress=False,
                                              options={"similarity": "fallback"}, engine=eng))
        pdir = perception_dir(cache)
        recs = Catalog(pdir / CATALOG_NAME).records()
        shards[name] = sorted((r.kind, r.scan, r.sha256, (pdir / r.path).read_bytes())
                              for r in recs)
    assert len(shards["local"]) == 4 and shards["local"] == shards["ray"]


@pytest.mark.slow
def test_replay_cli_takes_engine_ray(ray_cluster: EngineConfig, small_world: Path,
                                     tmp_path: Path) -> None:
    from click.testing import CliRunner

    from harness.cli.main import main

    args = ["replay", "--root", str(small_world), "--agent", "oracle", "--limit", "20"]
    runs = []
    for extra in (["--workers", "2"], ["--engine", "ray"]):
        res = CliRunner().invoke(main, [*args, *extra, "--runs-dir", str(tmp_path / extra[1])])
        assert res.exit_code == 0, res.output
        runs.append(Path(res.output.strip().splitlines()[-1]))
    assert _run_files(runs[0]) == _run_files(runs[1])


def test_an_unreachable_cluster_address_is_a_one_line_error() -> None:
    import socket

    from harness.engine import check_reachable

    with socket.socket() as s:  # a port that was free a moment ago: nothing listens there
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    with pytest.raises(EngineError, match=rf"--ray-address 127.0.0.1:{port}: no Ray cluster "
                                          "answers there"):
        check_reachable(f"127.0.0.1:{port}", timeout=2)
    check_reachable("ray://head:10001")  # Ray Client addresses are Ray's own to check
    check_reachable("auto")


def test_a_helper_gets_no_shard_that_this_process_would_finish_first() -> None:
    from harness.engine import worth_a_helper

    # this process did 300 episodes in 1 s: 60 left take it 0.2 s (< 0.3 s), 120 take 0.4 s
    assert not worth_a_helper(60, 300, 1.0)
    assert worth_a_helper(120, 300, 1.0)
    assert worth_a_helper(90, 300, 1.0) and not worth_a_helper(89, 300, 1.0)
    # no pace yet (nothing done, or no time passed): the helper gets it
    assert worth_a_helper(1, 0, 2.0) and worth_a_helper(1, 5, 0.0)
