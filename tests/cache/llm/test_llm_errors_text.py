"""The LLM cache-miss message tells the user what to run, and every flag and command it names
exists (it once named ``--llm-cache read-write``, which does not)."""

from __future__ import annotations

import re

from click.testing import CliRunner

from cache.llm.errors import CacheMissError
from harness.cli.main import main


def _help(*command: str) -> str:
    res = CliRunner().invoke(main, [*command, "--help"])
    assert res.exit_code == 0, (command, res.output)
    return res.output


def test_the_miss_message_names_only_flags_and_commands_that_exist() -> None:
    text = str(CacheMissError({"key": "k" * 64, "backend": "mock", "model": "mock-llm-v1"}))
    # the commands it names, each with the flags it gives them
    assert "--llm-cache-mode read-write" in text and "`harness llm import`" in text
    assert "`harness tables --commands`" in text
    replay, tables = _help("replay"), _help("tables")
    assert re.search(r"--llm-cache-mode \[[^\]]*\bread-write\b", replay)
    assert "--commands" in tables
    _help("llm", "import")
    named = set(re.findall(r"--[a-z][a-z-]+", text))
    assert named <= set(re.findall(r"--[a-z][a-z-]+", replay + tables)), named
