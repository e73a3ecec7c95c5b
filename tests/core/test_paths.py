"""The cache root: an option, else $HARNESS_CACHE_DIR, else .harness-cache in the working
directory (never inside the installed package); a file there is refused up front."""

from __future__ import annotations

from pathlib import Path

import pytest

import harness
from harness.core.errors import HarnessError
from harness.core.paths import CACHE_DIR_ENV, cache_root, checkpoints_dir


def test_default_is_the_working_directory(tmp_path: Path, monkeypatch: pytest.MonkeyPatch
                                          ) -> None:
    monkeypatch.delenv(CACHE_DIR_ENV, raising=False)
    monkeypatch.chdir(tmp_path)
    assert cache_root() == tmp_path / ".harness-cache"
    assert checkpoints_dir() == tmp_path / ".harness-cache" / "checkpoints"
    package = Path(harness.__file__).resolve().parent
    assert package not in cache_root().resolve().parents


def test_option_then_environment(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv(CACHE_DIR_ENV, str(tmp_path / "env"))
    assert cache_root() == tmp_path / "env"
    assert cache_root(tmp_path / "opt") == tmp_path / "opt"
    monkeypatch.setenv(CACHE_DIR_ENV, "")
    monkeypatch.chdir(tmp_path)
    assert cache_root() == tmp_path / ".harness-cache"


def test_a_file_is_refused(tmp_path: Path) -> None:
    f = tmp_path / "afile"
    f.write_text("")
    with pytest.raises(HarnessError, match="is a file"):
        cache_root(f)
