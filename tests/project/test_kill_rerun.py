"""SIGKILL at seeded random points of precompute, build-dataset, train and replay: after a
rerun the outputs are byte-identical to an uninterrupted run's and no temporary is left.

Each command runs in a subprocess through a small wrapper that kills its own process either
after a delay (measured from the end of the imports, so no kill point is wasted on them) or
just before its N-th file-system operation (rename, replace, fsync, unlink, mkdir, rmtree,
write_text/bytes): those are the moments a half-written or moved-aside file exists. The
uninterrupted baseline counts the operations and times the work, and the points are drawn
over those ranges. What each command must give back is its output (the perception files and
catalogue rows, the dataset folder, the selected checkpoint and the history, the run's
manifest and episodes) and nothing else beside it.
"""

from __future__ import annotations

import json
import os
import random
import shutil
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest

pytestmark = pytest.mark.slow

SEED = 9
#: Kill points per command (20 in all).
POINTS = {"precompute": 6, "build-dataset": 5, "train": 3, "replay": 6}

WRAPPER = r"""
import os, pathlib, shutil, signal, sys, threading, time
mode, arg, report = os.environ["KILL_MODE"], os.environ["KILL_ARG"], os.environ["KILL_REPORT"]
from harness.cli.main import main
ops = [0]
def hook(owner, name):
    real = getattr(owner, name)
    def wrapped(*a, **k):
        ops[0] += 1
        if mode == "op" and ops[0] == int(arg):
            os.kill(os.getpid(), signal.SIGKILL)
        return real(*a, **k)
    setattr(owner, name, wrapped)
for owner, names in ((os, ("replace", "rename", "fsync", "unlink", "mkdir")),
                     (shutil, ("rmtree",)),
                     (pathlib.Path, ("rename", "replace", "write_text", "write_bytes",
                                     "unlink", "mkdir"))):
    for n in names:
        hook(owner, n)
t0 = time.perf_counter()
if mode == "time":
    threading.Timer(float(arg), lambda: os.kill(os.getpid(), signal.SIGKILL)).start()
try:
    main(sys.argv[1:], standalone_mode=False)
finally:
    with open(report, "w") as f:
        f.write(f"{ops[0]} {time.perf_counter() - t0}")
"""


def _run(args: list[str], tmp: Path, mode: str = "none", arg: float | int = 0
         ) -> tuple[int, int, float]:
    """(exit code, file operations, work seconds) of one wrapped ``harness`` command."""
    report = tmp / "report.txt"
    report.unlink(missing_ok=True)
    env = {**os.environ, "KILL_MODE": mode, "KILL_ARG": str(arg), "KILL_REPORT": str(report),
           "OMP_NUM_THREADS": "1"}
    p = subprocess.run([sys.executable, "-c", WRAPPER, *args], env=env, capture_output=True,
                       text=True, timeout=300)
    if mode == "none":
        assert p.returncode == 0, p.stderr[-2000:]
    if report.exists():
        n, secs = report.read_text().split()
        return p.returncode, int(n), float(secs)
    return p.returncode, 0, 0.0


def _files(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*"))
            if p.is_file()}


def _temporaries(root: Path) -> list[str]:
    return [str(p.relative_to(root)) for p in root.rglob("*")
            if ".tmp-" in p.name or ".old-" in p.name or p.name.endswith(".partial")]


def _points(rng: random.Random, n: int, ops: int, secs: float) -> list[tuple[str, float | int]]:
    """Half before a random file operation, half at a random time of the work."""
    return [("op", rng.randint(1, max(ops, 1))) if k % 2 == 0
            else ("time", round(rng.uniform(0.0, secs), 3)) for k in range(n)]


def _kill_and_rerun(name: str, args: list[str], tmp: Path, fresh: Any, output: Any,
                    rng: random.Random, rerun: Any = None) -> None:
    """Baseline in a fresh state, then per kill point: fresh state, killed run, rerun; the
    output must equal the baseline's and nothing temporary may be left under the state."""
    state = fresh(tmp / f"{name}-base")
    _, ops, secs = _run(args(state), tmp)
    want = output(state)
    assert not _temporaries(state)
    killed = 0
    for k, (mode, arg) in enumerate(_points(rng, POINTS[name], ops, secs)):
        state = fresh(tmp / f"{name}-{k}")
        code, _, _ = _run(args(state), tmp, mode, arg)
        killed += code == -9
        _run(rerun(state) if rerun else args(state), tmp)
        assert output(state) == want, f"{name} killed at {mode} {arg}: output differs"
        assert not _temporaries(state), f"{name} killed at {mode} {arg}: left {_temporaries(state)}"
    assert killed >= POINTS[name] // 2, f"{name}: only {killed} kill points hit the run"


def _world(small_world: Path) -> list[str]:
    return ["--source", "fixture", "--root", str(small_world)]


def _rng(name: str) -> random.Random:
    """Each command's kill points from a seed of its own (its test may run in any process)."""
    return random.Random(f"{SEED}-{name}")


def test_sigkill_anywhere_in_precompute_then_rerun_gives_its_outputs(
        small_world: Path, tmp_path: Path) -> None:
    from harness.world import World

    scans = ",".join(sorted({e.scan for e in World(small_world, "fixture").episodes(
        "val_unseen")}))

    # precompute: two scans, the cheap kinds (every shard write and catalogue row counts).
    def pre_fresh(d: Path) -> Path:
        d.mkdir()
        return d

    def pre_out(d: Path) -> Any:
        from cache.perception.store import CATALOG_NAME, Catalog, perception_dir

        pdir = perception_dir(d)
        rows = [(r.backend, r.kind, r.scan, r.part, r.status, r.rows, r.sha256, r.spec_hash)
                for r in Catalog(pdir / CATALOG_NAME).records()]
        return rows, {k: v for k, v in _files(pdir / "data").items()}

    _kill_and_rerun("precompute", lambda d: ["precompute", *_world(small_world), "--cache-dir",
                                             str(d), "--scans", scans, "--kinds",
                                             "captions,detections", "--similarity",
                                             "fallback"],
                    tmp_path, pre_fresh, pre_out, _rng("precompute"))


def test_sigkill_anywhere_in_build_dataset_then_rerun_gives_its_outputs(
        small_world: Path, tmp_path: Path) -> None:
    # build-dataset: val_unseen with the mock rewriter and the annotation verifier.
    def bd_fresh(d: Path) -> Path:
        d.mkdir()
        return d

    _kill_and_rerun("build-dataset", lambda d: ["build-dataset", *_world(small_world),
                                                "--cache-dir", str(d / "cache"), "--split",
                                                "val_unseen", "--verifier", "annotations",
                                                "--out", str(d / "out")],
                    tmp_path, bd_fresh, lambda d: _files(d / "out"), _rng("build-dataset"))


def test_sigkill_anywhere_in_train_then_rerun_gives_its_outputs(
        small_world: Path, small_perception: Path, tmp_path: Path) -> None:
    # train: DUET's tiny recipe, smaller still, on the session perception cache.
    def tr_fresh(d: Path) -> Path:
        shutil.copytree(small_perception, d)
        return d

    def tr_out(d: Path) -> Any:
        hist = json.loads((d / "run" / "history.json").read_text())
        for row in hist:  # wall-clock seconds are the one thing a rerun may change
            row.pop("train_s")
            row.pop("val_s")
        names = sorted(p.name for p in (d / "run").iterdir())
        return (d / "run" / "selected.pt").read_bytes(), hist, names

    _kill_and_rerun("train", lambda d: ["train", "duet", *_world(small_world), "--cache-dir",
                                        str(d), "--split", "val_unseen", "--set", "epochs=2",
                                        "--set", "limit=4", "--set", "batch_size=4",
                                        "--set", "val_split=val_unseen", "--set", "val_limit=2",
                                        "--set", "threads=1", "--out", str(d / "run")],
                    tmp_path, tr_fresh, tr_out, _rng("train"))


def test_sigkill_anywhere_in_replay_then_rerun_gives_its_outputs(
        small_world: Path, small_perception: Path, tmp_path: Path) -> None:
    rng = _rng("replay")

    # replay: NavGPT on the mock LLM over the cached perception, answers written to the cache.
    def rp_fresh(d: Path) -> Path:
        shutil.copytree(small_perception, d / "cache")
        return d

    def rp_args(d: Path) -> list[str]:
        return ["replay", *_world(small_world), "--cache-dir", str(d / "cache"), "--agent",
                "navgpt", "--perception", "sim", "--limit", "6", "--runs-dir", str(d / "runs")]

    def rp_out(d: Path) -> Any:
        runs = sorted((d / "runs").iterdir())
        assert len(runs) == 1, runs
        return runs[0].name, {k: v for k, v in _files(runs[0]).items() if k != "calls.parquet"}

    def rp_rerun(d: Path) -> list[str]:
        partial = [p for p in (d / "runs").glob(".*.partial") if (p / "spec.json").is_file()
                   ] if (d / "runs").is_dir() else []
        if partial and rng.random() < 0.5:  # continue the killed run instead of redoing it
            return ["replay", "--resume", partial[0].name[1:-len(".partial")], "--runs-dir",
                    str(d / "runs")]
        return rp_args(d)

    _kill_and_rerun("replay", rp_args, tmp_path, rp_fresh, rp_out, rng, rerun=rp_rerun)
