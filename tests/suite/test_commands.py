"""Every run's replay command (``harness tables --commands``, ``harness show RUN``) rebuilds
the run: the same run id and the same bytes, the LLM agents' from the cached answers alone."""

from __future__ import annotations

import shlex
import shutil
from pathlib import Path

from click.testing import CliRunner

from harness.cli.main import main


def _cli(*args: str) -> str:
    res = CliRunner().invoke(main, list(args), catch_exceptions=False)
    assert res.exit_code == 0, res.output
    return res.output


def test_each_runs_command_rebuilds_it(small_world: Path, small_perception: Path,
                                       tmp_path: Path) -> None:
    cache = tmp_path / "cache"
    shutil.copytree(small_perception, cache)
    runs = tmp_path / "runs"
    base = ["replay", "--source", "fixture", "--root", str(small_world), "--runs-dir",
            str(runs), "--cache-dir", str(cache)]
    made = [_cli(*base, "--agent", "random", "--set", "stop_prob=0.3", "--limit", "3",
                 "--seed", "2", "--all-episodes"),
            _cli(*base, "--agent", "navgpt", "--perception", "sim", "--llm-model",
                 "mock-careful", "--limit", "2", "--set", "use_plan=true",
                 "--max-steps", "12")]
    made_dirs = sorted(Path(m.strip().splitlines()[-1]) for m in made)
    listing = _cli("tables", "--runs-dir", str(runs), "--cache-dir", str(cache), "--commands")
    commands = [line.strip() for line in listing.splitlines() if line.startswith("  ")]
    assert len(commands) == 2
    assert any("--set stop_prob=0.3" in c and "--all-episodes" in c and "--seed 2" in c
               for c in commands)
    assert any("--set use_plan=true" in c and c.endswith("--llm-cache") for c in commands)
    again = tmp_path / "again"
    rebuilt = []
    for c in commands:
        argv = shlex.split(c)
        assert argv[:2] == ["harness", "replay"]
        out = _cli(*argv[1:], "--runs-dir", str(again))  # replay-only: no answer computed
        rebuilt.append(Path(out.strip().splitlines()[-1]))
    assert sorted(p.name for p in rebuilt) == [p.name for p in made_dirs]
    for d in made_dirs:
        assert (d / "episodes.parquet").read_bytes() == \
            (again / d.name / "episodes.parquet").read_bytes()
    # show names the same command
    shown = _cli("show", str(made_dirs[0]))
    assert any(line.startswith("replay it with: harness replay") for line in shown.splitlines())


def test_a_label_made_unique_by_its_run_id_names_it_once(small_world: Path,
                                                         tmp_path: Path) -> None:
    """Two runs alike but for their episode limit share a label, which then carries the run
    id; the --commands header names that id once, not twice."""
    runs = tmp_path / "runs"
    for limit in ("2", "3"):
        _cli("replay", "--source", "fixture", "--root", str(small_world), "--runs-dir",
             str(runs), "--cache-dir", str(tmp_path / "cache"), "--agent", "random",
             "--limit", limit)
    listing = _cli("tables", "--runs-dir", str(runs), "--commands")
    heads = [line for line in listing.splitlines() if line and not line.startswith("  ")]
    assert len(heads) == 2
    for d in runs.iterdir():
        (head,) = [h for h in heads if d.name in h]
        assert head == f"Random walk ({d.name}):"
