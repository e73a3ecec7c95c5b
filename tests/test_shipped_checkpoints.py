"""The checkpoints shipped with the fixtures (``fixtures.checkpoints``): what the DUET and ROAM
goldens replay on every machine."""

from __future__ import annotations

import hashlib
import shutil
from pathlib import Path
from types import SimpleNamespace

import pytest

from fixtures import checkpoints as C
from harness.core.errors import HarnessError


def _world(version: str | None = None) -> SimpleNamespace:
    return SimpleNamespace(version=version or C.provenance()["data_version"])


def test_shipped_files_match_their_provenance() -> None:
    prov = C.provenance()
    assert set(prov["files"]) == set(C.SHIPPED)
    for name, facts in prov["files"].items():
        data = (C.CHECKPOINT_DIR / name).read_bytes()
        assert hashlib.sha256(data).hexdigest() == facts["sha256"], name
        assert facts["train_config"]["model"] == C.TRAIN_CONFIG
    assert prov["command"] == "python -m fixtures.checkpoints"


def test_installed_where_each_agents_default_lookup_finds_it(small_world: Path,
                                                           tmp_path: Path) -> None:
    from agents.duet.checkpoint import find_selected as duet_selected
    from agents.duet.checkpoint import load_checkpoint
    from agents.roam.navigator import find_selected as navigator_selected
    from harness.world import World

    world = World(small_world, "fixture")
    duet = C.install_duet(world, tmp_path)
    nav = C.install_navigator(world, tmp_path)
    assert duet_selected(C.TRAIN_CONFIG, tmp_path) == duet
    assert navigator_selected(C.TRAIN_CONFIG, tmp_path) == nav
    assert duet.read_bytes() == (C.CHECKPOINT_DIR / "duet-tiny.pt").read_bytes()
    assert load_checkpoint(duet).model.config.hidden_size == 16
    before = duet.stat().st_mtime_ns
    assert C.install_duet(world, tmp_path) == duet  # a second install leaves the copy alone
    assert duet.stat().st_mtime_ns == before


def test_a_damaged_copy_in_the_cache_is_replaced(tmp_path: Path) -> None:
    dst = C.install_duet(_world(), tmp_path)
    dst.write_bytes(b"not a checkpoint")
    assert C.install_duet(_world(), tmp_path) == dst
    assert dst.read_bytes() == (C.CHECKPOINT_DIR / "duet-tiny.pt").read_bytes()


def test_refuses_another_world_and_a_damaged_shipped_file(tmp_path: Path,
                                                          monkeypatch: pytest.MonkeyPatch) -> None:
    with pytest.raises(HarnessError, match="trained on world data .* not feedbeef"):
        C.install_duet(_world("feedbeef"), tmp_path)
    fake = tmp_path / "shipped"
    shutil.copytree(C.CHECKPOINT_DIR, fake)
    with (fake / "duet-tiny.pt").open("r+b") as f:
        f.seek(1000)
        f.write(b"\x00\x01\x02")
    monkeypatch.setattr(C, "CHECKPOINT_DIR", fake)
    with pytest.raises(HarnessError, match="duet-tiny.pt: its SHA-256 is not the one"):
        C.install_duet(_world(), tmp_path / "cache")
    assert not (tmp_path / "cache" / "checkpoints").exists() or \
        not any((tmp_path / "cache" / "checkpoints").rglob("*.pt"))
