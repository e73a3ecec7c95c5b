"""harness/core/inputs.py, the one reader of input files: what each OS or format failure becomes."""

from __future__ import annotations

import errno
import json
import os
from pathlib import Path

import pytest

from harness.core import inputs
from harness.core.errors import InputError


def test_permission_denied_names_the_file(tmp_path: Path, monkeypatch: pytest.MonkeyPatch
                                          ) -> None:
    # Simulated (the suite may run as root, where chmod 0 does not bite).
    p = tmp_path / "a.json"
    p.write_text("[]")

    def denied(*a: object, **k: object) -> None:
        raise PermissionError(errno.EACCES, "Permission denied", str(p))

    monkeypatch.setattr("builtins.open", denied)
    with pytest.raises(InputError, match=f"^{p}: permission denied$"):
        inputs.read_json(p)


@pytest.mark.skipif(os.geteuid() == 0, reason="root reads files whatever their mode")
def test_unreadable_file(tmp_path: Path) -> None:
    p = tmp_path / "a.json"
    p.write_text("[]")
    p.chmod(0)
    with pytest.raises(InputError, match="permission denied"):
        inputs.read_json(p)


def test_json_nested_too_deep(tmp_path: Path) -> None:
    p = tmp_path / "a.json"
    p.write_text("[" * 200_000 + "]" * 200_000)
    with pytest.raises(InputError, match=f"^{p}: JSON nested too deep$"):
        inputs.read_json(p)
    p.write_text(json.dumps({"instruction": "[" * 200_000}))  # brackets in a string: text
    assert len(inputs.read_json(p)["instruction"]) == 200_000


def test_numbers() -> None:
    assert inputs.is_finite_number(3) and inputs.is_finite_number(-2.5)
    assert not inputs.is_finite_number(True)
    assert not inputs.is_finite_number(float("nan"))
    assert not inputs.is_finite_number(10**400)  # an int too large for a float
    assert not inputs.is_finite_number("3")


def test_file_kinds(tmp_path: Path) -> None:
    with pytest.raises(InputError, match="file not found"):
        inputs.read_text(tmp_path / "absent")
    with pytest.raises(InputError, match="is a folder, expected a file"):
        inputs.read_text(tmp_path)
    os.mkfifo(tmp_path / "fifo")
    with pytest.raises(InputError, match="is a FIFO, expected a file"):
        inputs.read_text(tmp_path / "fifo")
    os.symlink("loop", tmp_path / "loop")
    with pytest.raises(InputError, match="symlink loop"):
        inputs.exists(tmp_path / "loop")
    assert not inputs.exists(tmp_path / "absent")
    (tmp_path / "f").write_text("x")
    assert not inputs.exists(tmp_path / "f" / "under-a-file")


def test_size_limit(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    p = tmp_path / "a.json"
    p.write_text("[1, 2, 3]")
    monkeypatch.setenv("HARNESS_MAX_INPUT_BYTES", "4")
    with pytest.raises(InputError, match=r"too large to be an input \(9 bytes; the limit is 4"):
        inputs.read_json(p)
    monkeypatch.setenv("HARNESS_MAX_INPUT_BYTES", "9")
    assert inputs.read_json(p) == [1, 2, 3]


def test_not_utf8_says_where(tmp_path: Path) -> None:
    p = tmp_path / "a.txt"
    p.write_bytes(b"ok\xff")
    with pytest.raises(InputError, match=r"not UTF-8 text \(byte 0xff at offset 2\)"):
        inputs.read_text(p)
