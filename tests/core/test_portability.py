"""The same inputs give the same bytes wherever they lie: one canonical JSON writer (whose
form is the LLM cache keys' own, so no cached answer changed), dataset manifests that name
folders relative to their root, and run ids and records free of paths."""

from __future__ import annotations

import json
import math
import shutil
from pathlib import Path

import pytest
from click.testing import CliRunner
from where import REPO

from cache.llm.key import request_key
from cache.llm.types import ImagePart, LLMRequest, Message
from harness.cli.main import main
from harness.core.canonical import canonical_hash, canonical_json
from harness.core.paths import portable_path
from harness.runtime.records import read_manifest
from harness.runtime.replay import ReplayConfig, replay
from harness.world import World


def test_llm_cache_keys_keep_their_bytes() -> None:
    # Computed with key.py's own writer before it became harness.core.canonical's: a changed key
    # would orphan every cached answer (and the goldens' replays).
    req = LLMRequest(backend="openai", model="gpt-4o",
                     messages=(Message.system("You are terse. café ü"),
                               Message.user("Describe:", ImagePart(b"\x89PNG fake"))),
                     temperature=0.0, max_tokens=64, stop=("\nObservation:",), seed=7,
                     prompt_version="explorer-v1", sample_index=0)
    assert request_key(req) == "97e8130bd4f507ab68d1aee74d3dae3ef00a8abb1c79a6f2f3732652c8dbf340"


def test_canonical_json_form() -> None:
    assert canonical_json({"b": [1, 2.5], "a": "é"}) == '{"a":"\\u00e9","b":[1,2.5]}'
    assert canonical_json({"b": 1, "a": None}, indent=1) == '{\n "a": null,\n "b": 1\n}'
    assert canonical_hash([1]) == canonical_hash([1]) != canonical_hash([2])
    with pytest.raises(ValueError):
        canonical_json({"x": math.nan})
    with pytest.raises(TypeError):  # no str() of objects: a Path is refused, not stringified
        canonical_json({"x": Path("/tmp")})


def test_portable_path(tmp_path: Path) -> None:
    cache = tmp_path / "cache"
    assert portable_path(cache / "worlds" / "w", cache) == "<cache>/worlds/w"
    assert portable_path(cache, cache) == "<cache>"
    here = Path(__file__).resolve()
    assert portable_path(here, cache) == f"<checkout>/{here.relative_to(REPO).as_posix()}"
    assert portable_path(tmp_path / "data", cache) == (tmp_path / "data").resolve().as_posix()


def _world_in(small_world: Path, cache: Path) -> Path:
    root = cache / "worlds" / "fixture-small-s0"
    shutil.copytree(small_world, root)
    return root


def test_a_dataset_built_under_two_cache_roots_is_the_same_bytes(small_world: Path,
                                                                  tmp_path: Path) -> None:
    outs = []
    for name in ("a", "b"):
        cache = tmp_path / name / "cache"
        root = _world_in(small_world, cache)
        out = tmp_path / name / "out"
        res = CliRunner().invoke(main, ["build-dataset", "--source", "fixture", "--root",
                                        str(root), "--cache-dir", str(cache), "--split",
                                        "val_unseen", "--verifier", "annotations", "--out",
                                        str(out)])
        assert res.exit_code == 0, res.output
        outs.append({p.name: p.read_bytes() for p in sorted(out.iterdir())})
    assert outs[0] == outs[1]
    manifest = json.loads(outs[0]["manifest.json"])
    assert manifest["world"]["root"] == "<cache>/worlds/fixture-small-s0"
    assert str(tmp_path) not in outs[0]["manifest.json"].decode()


def test_a_replay_under_two_cache_roots_is_the_same_run(small_world: Path,
                                                         small_perception: Path,
                                                         tmp_path: Path) -> None:
    runs = []
    for name in ("a", "b"):
        cache = tmp_path / name / "cache"
        shutil.copytree(small_perception, cache)
        root = _world_in(small_world, cache)
        world = World(root, "fixture")
        cfg = ReplayConfig(split="val_unseen", source="fixture", root=str(root), limit=3,
                           perception="sim")
        runs.append(replay(world, cfg, "navgpt", {}, tmp_path / name / "runs",
                           progress=False, cache_dir=str(cache)))
    a, b = runs
    assert a.name == b.name  # the run id: no path in it
    assert (a / "episodes.parquet").read_bytes() == (b / "episodes.parquet").read_bytes()
    ma, mb = read_manifest(a), read_manifest(b)
    assert ma.config_hash == mb.config_hash and ma.inputs == mb.inputs
    assert ma.inputs["llm_answers"] is not None
    # Only the world folder itself (what `harness tables` reopens) names this machine.
    assert {k for k in ma.config if ma.config[k] != mb.config[k]} == {"root"}
