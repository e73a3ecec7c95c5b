"""Ids from files never become paths outside the cache or output root: a scan, viewpoint or
split id that is not one plain file name is refused where it is read, with the file named, and
every path built from an id checks it again."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

from cache.perception.store import shard_relpath
from harness.core.errors import HarnessError, WorldError
from harness.core.safepath import UnsafeIdError, component, inside
from harness.world import World
from harness.world.world import load_dataset

BAD = ["../../x", "a/b", "..", ".", "", ".hidden", "a\\b", "x\x00y"]


@pytest.mark.parametrize("value", BAD)
def test_unsafe_ids_are_refused(value: str) -> None:
    with pytest.raises(UnsafeIdError, match="cannot name a file"):
        component(value, "scan id", "f.json")
    with pytest.raises(UnsafeIdError):
        shard_relpath("sim", "captions", value, "all")


def test_plain_ids_pass_and_containment(tmp_path: Path) -> None:
    for ok in ("oOvKjNo2wmV", "45_16_0", "val_unseen", "a1b2c3.d4", "labels-0f3a"):
        assert component(ok, "id") == ok
    assert inside(tmp_path, tmp_path / "a" / "b") == tmp_path / "a" / "b"
    with pytest.raises(UnsafeIdError, match="outside"):
        inside(tmp_path / "cache", tmp_path / "cache" / ".." / "elsewhere")


def _copy(small_world: Path, tmp_path: Path) -> Path:
    root = tmp_path / "world"
    shutil.copytree(small_world, root)
    return root


def test_a_scan_id_with_a_path_in_scans_txt_is_refused_naming_the_file(small_world: Path,
                                                                      tmp_path: Path) -> None:
    root = _copy(small_world, tmp_path)
    listed = root / "mp3d" / "connectivity" / "scans.txt"
    listed.write_text(listed.read_text() + "../../../outside\n")
    with pytest.raises(WorldError, match=r"scans.txt: scan id '\.\./\.\./\.\./outside' holds a "
                                         "path separator"):
        World(root, "fixture").scan_ids  # noqa: B018 (reading it is the test)


def test_a_scan_id_with_a_path_in_an_episode_is_refused_naming_the_file(small_world: Path,
                                                                       tmp_path: Path) -> None:
    root = _copy(small_world, tmp_path)
    path = root / "reverie" / "data_v2" / "REVERIE_val_unseen.json"
    eps = json.loads(path.read_text())
    eps[0]["scan"] = "../" + eps[0]["scan"]
    path.write_text(json.dumps(eps))
    with pytest.raises(WorldError, match=rf"REVERIE_val_unseen.json: episode {eps[0]['id']}: "
                                         "scan id '../"):
        World(root, "fixture").reverie_episodes("val_unseen")


def test_a_dataset_scan_id_and_a_split_with_a_path_are_refused(small_world: Path,
                                                               tmp_path: Path) -> None:
    f = tmp_path / "VLNNF_val_unseen.json"
    item = {"instr_id": "1_0", "pair_id": "1", "reverie_id": "1", "scan": "a/../../b",
            "start": "v", "instruction": "go", "target": "t", "obj_id": "3", "label": "FOUND",
            "protocol": "coverage", "path": ["v"], "heading": 0.0}
    f.write_text(json.dumps([item]))
    with pytest.raises(WorldError, match="episode 1_0: scan id 'a/../../b' holds a path"):
        load_dataset(f, "val_unseen")
    with pytest.raises(HarnessError, match="split '../../etc' holds a path separator"):
        World(small_world, "fixture").episodes("../../etc")
