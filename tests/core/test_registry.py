"""The one registry behind agents, LLM backends and perception backends."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

from cache.llm import UnknownBackendError, create_backend
from cache.perception.backends.base import backend_names as perception_backends
from cache.perception.errors import BackendError
from harness.core.errors import HarnessError
from harness.core.registry import Registry
from harness.runtime.agent_api import agent_names


def test_register_get_and_duplicates() -> None:
    reg: Registry = Registry("widget")

    @reg.register("a")
    def make_a() -> str:
        return "A"

    assert reg.get("a")() == "A"
    assert reg.register("a")(make_a) is make_a  # the same factory again is fine
    with pytest.raises(ValueError, match="widget 'a' is registered twice"):
        reg.register("a")(lambda: "other")
    with pytest.raises(HarnessError, match="unknown widget 'b'; known widgets: a"):
        reg.get("b")


def test_lazy_module_is_imported_only_when_its_name_is_asked(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    reg: Registry = Registry("widget", lazy={"late": "late_widgets"})
    (tmp_path / "late_widgets.py").write_text(
        "import test_registry as t\n"
        "t.LATE.register('late')(lambda: 'L')\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.setattr(sys.modules[__name__], "LATE", reg, raising=False)
    monkeypatch.delitem(sys.modules, "late_widgets", raising=False)
    assert reg.names() == ["late"] and "late_widgets" not in sys.modules
    assert reg.get("late")() == "L"
    assert "late_widgets" in sys.modules


def test_each_role_has_its_builtins_and_its_error() -> None:
    assert {"oracle", "random"} <= set(agent_names())
    assert {"sim", "hf"} <= set(perception_backends())
    with pytest.raises(UnknownBackendError, match="unknown LLM backend 'nope'"):
        create_backend("nope")
    from cache.perception.backends.base import make_backend

    with pytest.raises(BackendError, match="unknown perception backend 'nope'"):
        make_backend("nope")
