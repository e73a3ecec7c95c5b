"""``harness --help`` stays light: the stage commands are imported only when used."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

from click.testing import CliRunner
from where import REPO

from harness.cli.main import LAZY_COMMANDS, _lazy_command, main

HEAVY = ("torch", "polars", "duckdb", "numpy", "pyarrow", "transformers", "diskcache")


def test_help_imports_no_heavy_module() -> None:
    code = ("import sys\n"
            "from harness.cli.main import main\n"
            "try:\n"
            "    main(['--help'])\n"
            "except SystemExit:\n"
            "    pass\n"
            f"heavy = sorted({{m.split('.')[0] for m in sys.modules}} & set({HEAVY!r}))\n"
            "print('HEAVY', ','.join(heavy))\n")
    env = dict(os.environ, PYTHONPATH=str(REPO))
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True,
                         text=True, timeout=60, check=True).stdout
    assert "precompute" in out and "build-dataset" in out  # the lazy commands are listed
    assert out.strip().splitlines()[-1] == "HEAVY"


def test_lazy_help_lines_are_the_commands_own() -> None:
    for name, (_, _, line) in LAZY_COMMANDS.items():
        cmd = _lazy_command(name)
        assert cmd is not None and cmd.name == name
        assert line == cmd.get_short_help_str(1000), name


def test_lazy_command_runs_and_lists() -> None:
    r = CliRunner().invoke(main, ["--help"])
    assert r.exit_code == 0
    for name in LAZY_COMMANDS:
        assert f"  {name} " in r.output
    r = CliRunner().invoke(main, ["precompute", "--help"])
    assert r.exit_code == 0 and "--workers" in r.output


def test_cli_threshold_is_the_reference_default() -> None:
    from harness.cli import main as cli
    from harness.references.paths import DEFAULT_COVERAGE_THRESHOLD

    assert cli.DEFAULT_COVERAGE_THRESHOLD == DEFAULT_COVERAGE_THRESHOLD


def test_console_script_keeps_the_status_and_freezes_the_heap_only_at_its_end(
        tmp_path: Path) -> None:
    """``entry`` (the console script) exits with the command's status and its one error line,
    and freezes the heap only after the command (``main``, which tests call, never does)."""
    code = ("import gc, sys\n"
            "from harness.cli.main import entry\n"
            "sys.argv = ['harness', *sys.argv[1:]]\n"
            "before = gc.get_freeze_count()\n"
            "try:\n"
            "    entry()\n"
            "except SystemExit as e:\n"
            "    print('STATUS', e.code, before, gc.get_freeze_count() > 0)\n")
    env = dict(os.environ, PYTHONPATH=str(REPO))

    def run(*args: str) -> subprocess.CompletedProcess[str]:
        return subprocess.run([sys.executable, "-c", code, *args], env=env, capture_output=True,
                              text=True, timeout=60)

    ok = run("--help")
    assert ok.stdout.strip().splitlines()[-1] == "STATUS 0 0 True"
    bad = run("score", "--run", str(tmp_path / "none"))
    assert bad.stdout.strip().splitlines()[-1] == "STATUS 1 0 True"
    assert bad.stderr.strip() == f"error: {tmp_path / 'none' / 'episodes.parquet'}: file not found"
    import gc

    frozen = gc.get_freeze_count()
    assert CliRunner().invoke(main, ["--help"]).exit_code == 0
    assert gc.get_freeze_count() == frozen  # in-process callers keep a collectable heap


def test_arrow_allocator_is_mimalloc_unless_the_user_chose_one() -> None:
    """The harness's processes write runs through Arrow's mimalloc pool (the write of a real
    replay's traces took half the time of the C library's allocator); a pool the user set in
    ``ARROW_DEFAULT_MEMORY_POOL`` is kept."""
    code = ("import harness.cli.main\n"
            "import pyarrow as pa\n"
            "print('POOL', pa.default_memory_pool().backend_name)\n")

    def pool(chosen: str | None) -> str:
        env = dict(os.environ, PYTHONPATH=str(REPO))
        env.pop("ARROW_DEFAULT_MEMORY_POOL", None)
        if chosen is not None:
            env["ARROW_DEFAULT_MEMORY_POOL"] = chosen
        out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True,
                             text=True, timeout=60, check=True).stdout
        return out.strip().splitlines()[-1]

    assert pool(None) == "POOL mimalloc"
    assert pool("system") == "POOL system"
