"""The ``harness`` command line.

Every option that selects the world has a ``HARNESS_*`` environment variable; commands that read
a world share one decorator. ``harness --help`` and ``harness COMMAND --help`` explain each one.
"""

from __future__ import annotations

import json
import math
import os
import sys
from pathlib import Path
from typing import Any

import click
from click.core import ParameterSource

# Arrow's allocator in the harness's processes (its helpers inherit it), unless the user chose
# one: mimalloc (the pyarrow wheels' default). A replay writes its traces in row groups of 256
# episodes (harness.runtime.records), and of the three allocators mimalloc page-faults least
# on that pattern, so the write is fastest under it (docs/measurements.md has the figures); the
# bytes are the same under any. Arrow reads this at its first allocation.
os.environ.setdefault("ARROW_DEFAULT_MEMORY_POOL", "mimalloc")

from harness.cli.options import (
    DEFAULT_FIXTURE_SEED,
    DEFAULT_FIXTURE_SIZE,
    FRACTION,
    cache_dir_option,
    engine_config,
    engine_options,
    llm_options,
    open_world,
    world_options,
)
from harness.cli.options import llm_cache_mode as llm_cache_mode_of
from harness.core.errors import HarnessError
from harness.core.paths import cache_root

#: harness.references.paths's minimum coverage, spelled here so ``harness --help`` does not import
#: numpy and networkx with it (tests/cli/test_cli_lazy.py checks that the two agree).
DEFAULT_COVERAGE_THRESHOLD = 0.85


def agent_commands(attr: str) -> dict[str, click.Command]:
    """The commands agents contribute under ``attr`` (``COMMANDS``: top level, ``TRAIN``:
    ``harness train ...``): each agent's ``cli.py`` maps names to click commands and keeps
    its heavy imports (torch) inside them, so ``harness --help`` stays light."""
    from harness.core.plugins import collect

    return collect("cli", attr)


def _debug(ctx: click.Context) -> bool:
    return bool(ctx.find_root().params.get("debug"))


class HarnessGroup(click.Group):
    """The one error path of every command: at the top-level group, a ``HarnessError`` (and an
    OS error on a named file that no loader caught) becomes one line ``error: ...`` on stderr
    and exit status 1; ``--debug`` / ``HARNESS_DEBUG=1`` prints the traceback first. Also adds
    the commands agents ship (``agents/<name>/cli.py``: ``COMMANDS``)."""

    plugin_attr = "COMMANDS"
    #: Subcommand modules that wrap HarnessError themselves re-raise it under this group.
    handles_harness_errors = True

    def invoke(self, ctx: click.Context) -> Any:
        if ctx.parent is not None:  # a nested group: the root reports
            return super().invoke(ctx)
        try:
            return super().invoke(ctx)
        except HarnessError as e:
            self._report(ctx, str(e))
        except BrokenPipeError:
            # `harness tables | head`: the reader left; stop quietly, as other tools do
            # (stdout pointed at devnull so the interpreter's final flush cannot fail again).
            os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
            sys.exit(141)
        except OSError as e:
            # Outside the loaders' checks (an output folder, a cache file): still one line
            # naming the file, never a traceback. OS errors without a file are bugs: re-raised.
            if e.filename is None:
                raise
            from harness.core.inputs import os_reason

            self._report(ctx, f"{e.filename}: {os_reason(e)}")

    @staticmethod
    def _report(ctx: click.Context, message: str) -> None:
        if _debug(ctx):
            import traceback

            traceback.print_exc()
        click.echo(f"error: {message}", err=True)
        sys.exit(1)

    def list_commands(self, ctx: click.Context) -> list[str]:
        lazy = set(LAZY_COMMANDS) if self.plugin_attr == "COMMANDS" else set()
        return sorted(set(super().list_commands(ctx)) | set(agent_commands(self.plugin_attr))
                      | lazy)

    def get_command(self, ctx: click.Context, name: str) -> click.Command | None:
        return (super().get_command(ctx, name) or agent_commands(self.plugin_attr).get(name)
                or (_lazy_command(name) if self.plugin_attr == "COMMANDS" else None))

    def format_commands(self, ctx: click.Context, formatter: click.HelpFormatter) -> None:
        # as click's, but the stage commands' help lines come from LAZY_COMMANDS (no import)
        if self.plugin_attr != "COMMANDS":
            super().format_commands(ctx, formatter)
            return
        names = self.list_commands(ctx)
        limit = formatter.width - 6 - max((len(n) for n in names), default=0)
        rows = []
        for name in names:
            if name in LAZY_COMMANDS and name not in self.commands:
                line = click.Command(name, help=LAZY_COMMANDS[name][2]).get_short_help_str(limit)
                rows.append((name, line))
                continue
            cmd = self.get_command(ctx, name)
            if cmd is not None and not cmd.hidden:
                rows.append((name, cmd.get_short_help_str(limit)))
        if rows:
            with formatter.section("Commands"):
                formatter.write_dl(rows)


class TrainGroup(HarnessGroup):
    plugin_attr = "TRAIN"


#: ``--cache-dir`` of a command that reads runs.
RUNS_CACHE_HELP = ("The cache root the runs were made with (default: ./.harness-cache): the "
                   "memos of their worlds' digests and references lie under it.")


@click.group(cls=HarnessGroup)
@click.option("--debug", is_flag=True, envvar="HARNESS_DEBUG",
              help="On an error, print the traceback too (also HARNESS_DEBUG=1).")
def main(debug: bool) -> None:
    """VLN-NF replay harness: worlds, reference paths, replays, scores and the paper's tables."""


def entry() -> None:
    """The ``harness`` console script: ``main`` as a command line, then the interpreter's exit
    without its last collections' walk over every object the command left (0.8 s after a
    real val_unseen replay). The heap is frozen only here, where the process ends: in-process
    callers (tests, ``CliRunner``) call ``main`` itself. Files are closed and runs renamed
    into place before this, and the interpreter's exit still runs every ``atexit`` hook."""
    import gc

    try:
        main()  # standalone: ends in SystemExit with the command's status
    finally:
        gc.freeze()


@main.group(cls=TrainGroup)
def train() -> None:
    """Train the supervised agents (DUET, ROAM's room navigator) on the fixture world or real
    data; each subcommand is shipped by its agent's folder."""


# ---- fixtures --------------------------------------------------------------------------------
@main.group()
def fixtures() -> None:
    """The generated fixture world (Matterport3D cannot be shipped)."""


@fixtures.command("build")
@click.option("--size", type=click.Choice(["small", "paper"]), default=DEFAULT_FIXTURE_SIZE,
              show_default=True, help="small: seconds, for tests; paper: val_unseen-sized.")
@click.option("--seed", type=int, default=DEFAULT_FIXTURE_SEED, show_default=True)
@click.option("--out", type=click.Path(file_okay=False), default=None,
              help="Output folder (default: <cache dir>/worlds/fixture-<size>-s<seed>).")
@cache_dir_option
def fixtures_build(size: str, seed: int, out: str | None, cache_dir: str | None) -> None:
    """Generate the fixture world in the real MP3D/REVERIE formats (deterministic per seed)."""
    from fixtures import build_fixture_world, default_world_dir

    dest = Path(out) if out else default_world_dir(cache_root(cache_dir), size, seed)
    path = build_fixture_world(dest, size, seed)
    click.echo(str(path))


# ---- world -----------------------------------------------------------------------------------
@main.group()
def world() -> None:
    """Inspect a world folder."""


@world.command("check")
@world_options
def world_check(source: str, root: str | None, dataset: str | None, cache_dir: str | None
                ) -> None:
    """Load every scan and episode, cross-check them and print counts; fails on the first
    inconsistency with the file and the scan / viewpoint / episode it is about."""
    w = open_world(source, root, dataset, cache_dir)
    s = w.check(progress=sys.stderr.isatty())
    click.echo(f"world: {s.source} at {s.root}")
    click.echo(f"scans: {s.scans}   viewpoints (included): {s.viewpoints}   edges: {s.edges}   "
               f"rooms: {s.rooms}")
    click.echo(f"viewpoints seeing objects: {s.viewpoints_with_objects}   objects: {s.objects}")
    for split, n in s.episodes.items():
        nf = f"   VLN-NF episodes: {s.vlnnf_episodes[split]}" if split in s.vlnnf_episodes else ""
        click.echo(f"{split}: REVERIE episodes {n}, instructions {s.instructions[split]}{nf}")
    for warn in s.warnings:
        click.echo(f"warning: {warn}")
    click.echo("ok")


# ---- reference -------------------------------------------------------------------------------
@main.command()
@world_options
@click.option("--split", default="val_unseen", show_default=True)
@click.option("--protocol", type=click.Choice(["auto", "localized", "coverage"]), default="auto",
              show_default=True, help="auto: each episode's own protocol (landmark cue -> "
                                      "localized).")
@click.option("--threshold", type=FRACTION, default=DEFAULT_COVERAGE_THRESHOLD, show_default=True,
              help="Minimum reference coverage of the filter.")
@click.option("--out", type=click.Path(dir_okay=False), required=True,
              help="Parquet file to write (atomically).")
def reference(source: str, root: str | None, dataset: str | None, cache_dir: str | None,
              split: str, protocol: str, threshold: float, out: str) -> None:
    """Write each episode's reference reach and exploration paths, lengths and coverage."""
    from harness.scoring.reference_export import write_references

    w = open_world(source, root, dataset, cache_dir)
    stats = write_references(w, split, protocol, threshold, Path(out),
                             progress=sys.stderr.isatty())
    click.echo(f"{out}: {stats['episodes']} episodes, {stats['passes']} pass the {threshold} "
               f"filter, {stats['failed']} without a reference")


# ---- replay ----------------------------------------------------------------------------------
@main.command()
@world_options
@click.option("--agent", "agent_name", default=None,
              help="Registered agent: oracle, random, navgpt, mapgpt, som, duet, roam (one folder "
                   "agents/<name>/ each).")
@click.option("--config", "config_file", type=click.Path(dir_okay=False), default=None,
              help="The agent's config as a .toml or .json table (validated against the "
                   "agent's config dataclass).")
@click.option("--set", "sets", multiple=True, metavar="KEY=VALUE",
              help="One agent config value, repeatable; wins over --config. An unknown key or "
                   "a wrong type is an error naming the key.")
@click.option("--split", default="val_unseen", show_default=True,
              help="Dataset split (train, val_seen, val_unseen).")
@click.option("--max-steps", type=click.IntRange(min=0), default=None,
              help="Step budget per episode (moves; default 40; 0: decide at the start).")
@click.option("--seed", type=int, default=0, show_default=True)
@click.option("--limit", type=click.IntRange(min=1), default=None,
              help="Replay only the first N episodes.")
@click.option("--all-episodes", is_flag=True,
              help=f"Also replay episodes that fail the {DEFAULT_COVERAGE_THRESHOLD} "
                   "reference-coverage filter (the default on a VLN-NF dataset; REVERIE's "
                   "own episodes are all replayed, as REVERIE's evaluation scores them).")
@click.option("--runs-dir", envvar="HARNESS_RUNS_DIR", default="runs", show_default=True,
              type=click.Path(file_okay=False))
@click.option("--perception", envvar="HARNESS_PERCEPTION", default=None, metavar="BACKEND",
              help="Attach the perception cache of BACKEND (sim, hf) to every observation "
                   "(default: sim for an agent that reads perception, none otherwise); a "
                   "viewpoint not cached stops the run with the precompute command to run.")
@click.option("--workers", type=click.IntRange(min=1), default=1, show_default=True,
              help="Processes running chunks of one scan's episodes each; the output does not "
                   "depend on it.")
@click.option("--resume", "resume_run", default=None, metavar="RUN",
              help="Continue the killed run RUN (its id as printed, e.g. navgpt-val_unseen-"
                   "1a2b3c4d5e) from its finished episodes; every other option comes from it.")
@click.option("--overwrite", is_flag=True,
              help="Replace an existing different run of the same id (by default it is kept "
                   "and the replay stops; an identical rerun needs no flag).")
@click.option("--isolate", is_flag=True, envvar="HARNESS_ISOLATE",
              help="Run the agent in a process of its own that gets no path to the caches, "
                   "the world or the runs, and talks to the harness in JSON lines "
                   "(docs/isolation.md); the run is the same bytes.")
@click.option("--fresh", is_flag=True, envvar="HARNESS_FRESH",
              help="With --isolate: play each episode in a fresh fork of the agent's process, "
                   "made before its first episode and walled in (no file writes, no inherited "
                   "pipes, memo entries kept to the episode), so that what an agent keeps "
                   "(a twin's instruction, say) does not reach another episode; not a sandbox "
                   "against code written to defeat it (docs/isolation.md). Batch agents need "
                   "batch 1. Linux with Landlock. Same bytes.")
@click.option("--agent-cmd", default=None, metavar="COMMAND",
              help="Replay an external agent: COMMAND starts a process that speaks the agent "
                   "protocol (docs/agent-protocol.md; agents/external/client.py is one). The "
                   "run's agent is `external`, the command part of its config and run id.")
@click.option("--timings", is_flag=True,
              help="Print to stderr where the replay's wall time went: start-up, config, "
                   "world, runtime, selection, the episodes, the write.")
@engine_options
@llm_options
def replay(source: str, root: str | None, dataset: str | None, cache_dir: str | None,
           agent_name: str | None, config_file: str | None, sets: tuple[str, ...], split: str,
           max_steps: int | None, seed: int, limit: int | None, all_episodes: bool,
           runs_dir: str, perception: str | None, workers: int, resume_run: str | None,
           overwrite: bool, isolate: bool, fresh: bool, agent_cmd: str | None,
           timings: bool, llm_backend: str,
           llm_model: str | None, llm_cache_mode: str, llm_replay: bool, engine: str,
           ray_address: str | None) -> None:
    """Run an agent over a split and write one run (manifest + one Parquet row per episode,
    each with its per-step trace). Episodes are kept as they finish, so a killed run continues
    with --resume."""
    from harness.core.timings import TIMINGS

    if timings:
        TIMINGS.start()
        click.get_current_context().call_on_close(TIMINGS.stop)
    if fresh and not isolate:
        raise click.UsageError("--fresh plays each episode in a fresh fork of the agent's "
                               "own process: give --isolate too")
    if fresh and agent_cmd is not None:
        raise click.UsageError("--fresh forks the harness's own agent process; an --agent-cmd "
                               "process is the command's own, and keeps what it keeps")
    from harness.runtime.agent_config import parse_sets, read_config_file, resolve_config
    from harness.runtime.env import DEFAULT_MAX_STEPS
    from harness.runtime.replay import ReplayConfig, replay_helpers, resume_replay
    from harness.runtime.replay import replay as do_replay

    TIMINGS.lap("imports")

    eng = engine_config(engine, workers, ray_address)
    if resume_run is not None:
        click.echo(str(resume_replay(Path(runs_dir), resume_run, progress=sys.stderr.isatty(),
                                     workers=workers, overwrite=overwrite, engine=eng)))
        return
    if agent_cmd is not None:
        if agent_name not in (None, "external"):
            raise click.UsageError("give --agent or --agent-cmd, not both")
        agent_name = "external"
    if agent_name is None:
        raise click.UsageError("give --agent, --agent-cmd (or --resume RUN)")
    from harness.references.episodes import default_threshold
    from harness.runtime.agent_api import agent_entry
    from harness.runtime.agent_config import config_dict

    # the helper processes start now, and import what they need while this one loads
    with replay_helpers(eng, agent_name) as helpers:
        entry = agent_entry(agent_name)
        values = read_config_file(config_file) if config_file else {}
        if agent_cmd is not None:
            values = {**values, "command": agent_cmd}
        agent_cfg = config_dict(resolve_config(entry.config, values, parse_sets(sets),
                                               where=f"agent {agent_name}"))
        TIMINGS.lap("config")
        w = open_world(source, root, dataset, cache_dir)
        TIMINGS.lap("world")
        suites = dataset is None and w.dataset_dir != w.root / "vlnnf"
        if suites:  # the suite's dataset, by default: replayed as the suite replays it
            dataset = str(w.dataset_dir)
            all_episodes = True
        if perception is None and entry.perception:
            perception = "sim"
            click.echo(f"perception: sim ({agent_name} reads perception; --perception BACKEND "
                       "for another)", err=True)
        cfg = ReplayConfig(split=split, source=source, root=str(w.root.resolve()),
                           dataset=str(Path(dataset).resolve()) if dataset else None,
                           max_steps=DEFAULT_MAX_STEPS if max_steps is None else max_steps,
                           seed=seed,
                           threshold=None if all_episodes else default_threshold(w, split),
                           limit=limit,
                           llm_backend=llm_backend, llm_model=llm_model, perception=perception)
        path = do_replay(w, cfg, agent_name, agent_cfg, Path(runs_dir),
                         progress=sys.stderr.isatty(),
                         llm_cache_mode=llm_cache_mode_of(llm_replay, llm_cache_mode),
                         cache_dir=cache_dir, workers=workers, overwrite=overwrite,
                         engine=eng, helpers=helpers, isolate=isolate, fresh=fresh)
    TIMINGS.lap("helpers")
    click.echo(str(path))
    if timings:
        click.echo(TIMINGS.report(), err=True)


@main.command()
@click.argument("run_dir", type=click.Path(file_okay=False))
@click.option("--episode", "instr_id", default=None,
              help="The episode's instr_id (default: list the run's episodes).")
@click.option("--full", is_flag=True, help="Print every model input whole (default: the last "
                                           "part of each, where the step's observation is).")
@cache_dir_option(help=RUNS_CACHE_HELP)
def show(run_dir: str, instr_id: str | None, full: bool, cache_dir: str | None) -> None:
    """Print a run's episode step by step: observation, model input and answer, parsed action,
    event kind and the executed action (from the run folder alone)."""
    from harness.reports.show import list_episodes, show_episode

    click.echo(show_episode(Path(run_dir), instr_id, full=full) if instr_id
               else list_episodes(Path(run_dir), cache_dir))


@main.command()
@click.argument("run_dir", type=click.Path(file_okay=False))
@click.option("--episode", "instr_id", required=True, help="The episode's instr_id "
              "(`harness show RUN` lists them).")
@click.option("--out", type=click.Path(dir_okay=False), default=None,
              help="The HTML file to write (default: <run id>-<episode>.html here).")
@click.option("--root", type=click.Path(file_okay=False), default=None,
              help="Read the scan from this world folder instead of the one the run names.")
@cache_dir_option(help=RUNS_CACHE_HELP)
def view(run_dir: str, instr_id: str, out: str | None, root: str | None,
         cache_dir: str | None) -> None:
    """Write one episode as a self-contained HTML page: the floor plan with the agent's and
    the reference path and the target room, and every step's observation, model answer and
    parsed action."""
    from harness.reports.view import view_episode

    target = Path(out) if out else Path(f"{Path(run_dir).resolve().name}-{instr_id}.html")
    click.echo(str(view_episode(Path(run_dir), instr_id, target, root)))


@main.command("export")
@click.argument("run_dir", type=click.Path(file_okay=False, exists=True))
@click.option("--out", type=click.Path(dir_okay=False), required=True,
              help="The JSON file to write (REVERIE's submission format, plus the decision).")
@click.option("--root", type=click.Path(file_okay=False), default=None,
              help="Read the world from this folder instead of the one the run names.")
@cache_dir_option(help=RUNS_CACHE_HELP)
def export_run(run_dir: str, out: str, root: str | None, cache_dir: str | None) -> None:
    """Write a run as REVERIE-format predictions (instr_id, trajectory of [viewpoint,
    heading, elevation], predObjId) with each episode's decision: what REVERIE's evaluation
    and leaderboards take, and what `harness score --predictions` reads."""
    from harness.scoring.export import export_predictions

    n = export_predictions(Path(run_dir), Path(out), root)
    click.echo(f"{out}: {n} predictions")


@main.command("sql")
@click.argument("query")
@click.option("--runs-dir", envvar="HARNESS_RUNS_DIR", default="runs", show_default=True,
              type=click.Path(file_okay=False))
@click.option("--format", "fmt", type=click.Choice(["table", "csv", "json", "parquet"]),
              default="table", show_default=True)
@click.option("--out", type=click.Path(dir_okay=False), default=None,
              help="Write the result to this file (needed for --format parquet).")
@cache_dir_option(help=RUNS_CACHE_HELP)
def sql_command(query: str, runs_dir: str, fmt: str, out: str | None,
                cache_dir: str | None) -> None:
    """Run a DuckDB SQL QUERY over every run under --runs-dir, through the views runs,
    episodes, steps, calls and scores (their columns: harness.reports.sql; worked queries:
    docs/sql.md). For example: harness sql "SELECT agent, count(*) FROM runs GROUP BY 1"."""
    from harness.reports.sql import render, run_query

    click.echo(render(run_query(Path(runs_dir), query), fmt, Path(out) if out else None))


# ---- score -----------------------------------------------------------------------------------
@main.command()
@world_options
@click.option("--predictions", type=click.Path(dir_okay=False), default=None,
              help="REVERIE-format predictions with a decision field, from any codebase.")
@click.option("--run", "run_dir", type=click.Path(file_okay=False), default=None,
              help="A run folder written by `harness replay`, scored on the world and split "
                   "it names (unless --source, --root, --dataset or --split say otherwise).")
@click.option("--split", default="val_unseen", show_default=True)
@click.option("--threshold", type=FRACTION, default=None,
              help="Minimum reference coverage of the scored set (default: 0.85 on a VLN-NF "
                   "dataset; none, i.e. every episode, on REVERIE's own episodes, as "
                   "REVERIE's official evaluation).")
@click.option("--no-filter", is_flag=True, help="Score every episode (no coverage filter).")
@click.option("--filter-scope", type=click.Choice(["both", "coverage"]), default="both",
              show_default=True, help="Protocols the coverage filter applies to: both, or "
                                      "the coverage protocol alone (as Alg. 3 states it).")
@click.option("--found-rule", type=click.Choice(["decision", "visible", "grounded"]),
              default="decision", show_default=True,
              help="What a correct FOUND needs beyond the decision (see harness.scoring.metrics).")
@click.option("--json", "as_json", is_flag=True, help="Print one JSON object of the metrics.")
def score(source: str, root: str | None, dataset: str | None, cache_dir: str | None,
          predictions: str | None, run_dir: str | None, split: str, threshold: float | None,
          no_filter: bool, filter_scope: str, found_rule: str, as_json: bool) -> None:
    """Score predictions (or a run) with the VLN-NF and REVERIE metrics."""
    from harness.references.episodes import (
        References,
        default_threshold,
        episode_set,
        evaluable_ids,
    )
    from harness.runtime.records import read_records
    from harness.scoring.score import (
        check_trajectories,
        from_record,
        load_predictions,
        score_trajectories,
    )

    if (predictions is None) == (run_dir is None):
        raise click.UsageError("give exactly one of --predictions and --run")
    ctx = click.get_current_context()
    named = any(ctx.get_parameter_source(p) not in (ParameterSource.DEFAULT, None)
                for p in ("source", "root", "dataset"))
    records: list[Any] = []
    if run_dir is not None:
        # the run is read first, so that a missing run is named before any world is opened
        from harness.runtime.records import read_manifest

        records = read_records(Path(run_dir))
        m = read_manifest(Path(run_dir))
    if run_dir is not None and not named:
        # a run knows its world and split: score it there
        from harness.scoring.export import run_world

        w = run_world(Path(run_dir), m)
        if ctx.get_parameter_source("split") in (ParameterSource.DEFAULT, None):
            split = m.config["split"]
    else:
        w = open_world(source, root, dataset, cache_dir)
    episodes = w.episodes(split)
    refs = References(w)
    if no_filter and threshold is not None:
        raise click.UsageError("give at most one of --threshold and --no-filter")
    if threshold is None and not no_filter:
        threshold = default_threshold(w, split)
    scope: Any = filter_scope
    evaluable = evaluable_ids(refs, episodes, threshold, scope)
    if predictions:
        # Complete = every evaluable episode predicted; predictions of filtered-out episodes
        # are allowed and left out of the means, like the episodes themselves.
        trajs = load_predictions(Path(predictions), require_decision=w.has_dataset(split))
        check_trajectories(w, episodes, trajs, predictions, required=evaluable)
    else:
        errors = [r.instr_id for r in records if r.outcome == "ERROR"]
        if errors:
            click.echo(f"warning: {len(errors)} episode(s) ended in an agent ERROR and score as "
                       f"failures: {', '.join(errors[:5])}{' ...' if len(errors) > 5 else ''}"
                       f" (see `harness show {run_dir} --episode ID`)", err=True)
        trajs = [from_record(r) for r in records]
        have = {t.instr_id for t in trajs}
        held = sum(1 for i in evaluable if i in have)
        if held < len(evaluable):
            click.echo(f"warning: the run holds {held} of the {len(evaluable)} evaluable "
                       f"episodes of {split}; scoring those only", err=True)
        episodes = [e for e in episodes if e.instr_id in have]
        check_trajectories(w, episodes, trajs, str(run_dir))
    scored = score_trajectories(w, episodes, trajs, threshold=threshold,
                                found_rule=found_rule, references=refs,  # type: ignore[arg-type]
                                scope=scope)
    if run_dir:
        scored.summary["errors"] = float(sum(1 for r in records if r.outcome == "ERROR"))
    covered = episode_set(threshold, scope)
    from harness.scoring.metrics import shown, undefined_reason

    if as_json:
        # JSON has no NaN: an undefined metric is null, and "undefined" says why
        values = {k: None if math.isnan(v) else v for k, v in scored.summary.items()}
        why = {k: undefined_reason(k) for k, v in scored.summary.items() if math.isnan(v)}
        click.echo(json.dumps({**values, "undefined": why, "episode_set": covered,
                               "threshold": threshold, "filter_scope": filter_scope},
                              sort_keys=True, allow_nan=False))
        return
    click.echo(f"{'scored':>22}: {covered}")
    for k, v in scored.summary.items():
        click.echo(f"{k:>22}: {shown(k, v)}")


# ---- tables ----------------------------------------------------------------------------------
@main.command()
@click.option("--runs-dir", envvar="HARNESS_RUNS_DIR", default="runs", show_default=True,
              type=click.Path(file_okay=False))
@click.option("--split", default=None, help="Only runs of this split.")
@click.option("--table", "names", multiple=True, metavar="NAME",
              help="Which tables or plots (default: all; see harness.reports.tables for the "
                   "registered names).")
@click.option("--format", "fmt", type=click.Choice(["md", "latex", "csv"]), default="md",
              show_default=True)
@click.option("--out", type=click.Path(file_okay=False), default=None,
              help="Also write every table in all three formats (and every plot) into this "
                   "folder.")
@click.option("--root", type=click.Path(file_okay=False), default=None,
              help="Rescore on this world folder instead of the one the runs name (it moved, "
                   "or the runs came from another machine).")
@cache_dir_option(help=RUNS_CACHE_HELP + " The --commands it prints name it.")
@click.option("--paper", is_flag=True,
              help="Add the paper's reported numbers (its Table 2) beside each method's row of "
                   "the main table, labelled as the paper's.")
@click.option("--commands", is_flag=True,
              help="Print each run's table label and the replay command that rebuilds it "
                   "(with --llm-cache: from the cached answers), instead of the tables.")
def tables(runs_dir: str, split: str | None, names: tuple[str, ...], fmt: str,
           out: str | None, root: str | None, cache_dir: str | None, paper: bool,
           commands: bool) -> None:
    """Print the paper's tables over the runs present (reads run records only)."""
    from harness.reports import tables as T
    specs = {s.name: s for s in T.table_specs()}
    plots = {s.name for s in T.plot_specs()}
    for n in names:
        if n not in specs and n not in plots:
            raise click.UsageError(f"unknown table {n!r}; known: "
                                   f"{', '.join([*specs, *sorted(plots)])}")
    runs = T.load_runs(Path(runs_dir), split, root)
    if not runs:
        raise click.UsageError(f"no runs under {runs_dir}; run `harness replay` first")
    for r in runs:
        if r.stale:
            click.echo(f"warning: run {r.manifest.run_id} was replayed on other files of "
                       f"{r.manifest.config['root']} (data version {r.manifest.data_version}, "
                       f"now {r.world.version}); replay it again", err=True)
    if commands:
        from harness.scoring.export import replay_command

        for r, label in zip(runs, T.run_labels(runs), strict=True):
            # a label that had to name its run id to be unique names it once
            named = label if label.endswith(f"({r.manifest.run_id})") \
                else f"{label} ({r.manifest.run_id})"
            click.echo(f"{named}:\n  {replay_command(r.manifest, r.world, cache_dir)}")
        return
    chosen = [n for n in (names or tuple(specs)) if n in specs]
    for name in chosen:
        t = T.build_table(specs[name], runs)
        if paper and name == "main":
            t = T.with_paper(t, runs)
        click.echo(f"## {name}\n")
        if fmt == "md":
            click.echo(T.render_markdown(t))
        elif fmt == "latex":
            click.echo(T.to_latex(t.frame, caption=" ".join([specs[name].caption, *t.notes])))
        else:
            click.echo(T.to_csv(t.frame))
        if out:
            T.write_table(specs[name], t, Path(out))
    if out:
        wanted = [n for n in (names or tuple(plots)) if n in plots]
        if wanted:
            T.write_outputs(runs, Path(out), wanted)


@main.command()
@click.option("--source", envvar="HARNESS_SOURCE", default="fixture", show_default=True,
              type=click.Choice(["fixture", "reverie"]),
              help="fixture: the generated world of --size; reverie: real data at --root.")
@click.option("--size", type=click.Choice(["small", "paper"]), default=DEFAULT_FIXTURE_SIZE,
              show_default=True, help="Fixture world size (small: CI minutes).")
@click.option("--seed", type=int, default=DEFAULT_FIXTURE_SEED, show_default=True)
@click.option("--root", envvar="HARNESS_ROOT", default=None, type=click.Path(file_okay=False),
              help="World folder (needed with --source reverie, e.g. ../shared/data).")
@cache_dir_option
@click.option("--runs-dir", envvar="HARNESS_RUNS_DIR", default="runs", show_default=True,
              type=click.Path(file_okay=False))
@click.option("--split", default="val_unseen", show_default=True)
@click.option("--limit", type=click.IntRange(min=1), default=None,
              help="Replay only the first N episodes of each run (a quick look at real data).")
@click.option("--workers", type=click.IntRange(min=1), default=1, show_default=True,
              help="Processes of the perception precompute and of each replay (this one among "
                   "them); the outputs are the same bytes for any number.")
@click.option("--out", type=click.Path(file_okay=False), default=None,
              help="Tables folder (default: <runs dir>/tables).")
@click.option("--isolate", is_flag=True, envvar="HARNESS_ISOLATE",
              help="Replay every agent in a process of its own (docs/isolation.md); the runs "
                   "are the same bytes, so runs already there are reused.")
def suite(source: str, size: str, seed: int, root: str | None, cache_dir: str | None,
          runs_dir: str, split: str, limit: int | None, workers: int, out: str | None,
          isolate: bool) -> None:
    """Build what the paper's tables need (world, perception, VLN-NF dataset, DUET and ROAM
    navigator checkpoints, every run), reusing what is valid-cached, then write every table
    into --out and print the main one and what was built / reused."""
    from harness import suite as S
    from harness.reports import tables as T
    cfg = S.SuiteConfig(source=source, size=size, seed=seed, root=root, cache_dir=cache_dir,
                        runs_dir=runs_dir, split=split, limit=limit, workers=workers,
                        isolate=isolate)
    # a progress bar on a terminal; elsewhere (a log file, CI) one line per step as it ends
    tty = sys.stderr.isatty()
    res = S.build_suite(cfg, progress=tty,
                        log=None if tty else (lambda line: click.echo(line, err=True)))
    dest = Path(out) if out else Path(runs_dir) / "tables"
    import time

    t0 = time.perf_counter()
    runs = T.load_runs(Path(runs_dir), split, only={p.name for p in res.run_dirs})
    T.write_outputs(runs, dest)
    if res.dataset_dir is not None:
        S.copy_dataset_tables(res.dataset_dir, dest)
    main_spec = next(s for s in T.table_specs() if s.name == "main")
    click.echo(T.render_markdown(T.build_table(main_spec, runs)))
    click.echo(res.summary())
    click.echo(f"tables: {dest} (scored and written in {time.perf_counter() - t0:.0f} s)")


#: Commands owned by later stages, each defined beside the code it drives: name -> (module,
#: attribute, the one-line help ``harness --help`` lists). Imported only when run or asked for
#: help, so ``harness --help`` loads no numpy/pyarrow/duckdb/torch (a test checks each line
#: against the command's own short help).
LAZY_COMMANDS: dict[str, tuple[str, str, str]] = {
    "build-dataset": ("harness.cli.dataset", "build_dataset_command",
                      "Build VLN-NF: paired FOUND/NF episodes by rewrite-and-verify (paper, "
                      "section 3)."),
    "cache": ("harness.cli.perception", "cache_group",
              "The on-disk caches: perception (Parquet + DuckDB catalogue) and the others "
              "beside it."),
    "llm": ("harness.cli.llm", "llm_group", "The LLM answer caches (<cache dir>/llm: agents; "
            "llm-dataset: the dataset builder)."),
    "precompute": ("harness.cli.perception", "precompute_command",
                   "Fill the perception cache for every viewpoint (36 views each) of the "
                   "chosen scans."),
}


def _lazy_command(name: str) -> click.Command | None:
    import importlib

    if name not in LAZY_COMMANDS:
        return None
    mod, attr, _ = LAZY_COMMANDS[name]
    cmd: click.Command = getattr(importlib.import_module(mod), attr)
    return cmd

if __name__ == "__main__":
    entry()
