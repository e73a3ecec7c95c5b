"""``harness show``: one episode of a run as text, from the run folder alone.

Each step (the run's ``steps.parquet``, with its model calls from the episode's trace) prints
where the agent stood, the observation its model saw, every model call (role,
model, cache status, tokens, the input's tail and the raw answer), the agent's parsed action,
the step's events and the action the environment executed.
"""

from __future__ import annotations

import textwrap
from dataclasses import dataclass
from pathlib import Path

from harness.core.errors import HarnessError, RunRecordError
from harness.runtime.records import (
    EpisodeRecord,
    RunManifest,
    read_calls,
    read_manifest,
    read_records,
    read_steps,
)
from harness.runtime.trace import StepEvent, StepRecord, steps_from_json

#: Characters of a model input shown without --full (its end: the current observation).
INPUT_TAIL = 1200


def list_episodes(run_dir: Path, cache_dir: str | None = None) -> str:
    """The run's episodes, with the command that replays it (naming ``cache_dir`` when
    given)."""
    from harness.scoring.export import replay_command, run_world

    m = read_manifest(run_dir)
    lines = [f"run {m.run_id}: agent {m.agent}, {m.episodes} episodes "
             f"({', '.join(f'{k} {v}' for k, v in m.outcomes.items())})"]
    try:
        lines.append(f"replay it with: {replay_command(m, run_world(run_dir, m), cache_dir)}")
    except HarnessError as e:
        lines.append(f"(no replay command: {e})")
    for r in read_records(run_dir):
        lines.append(f"  {r.instr_id:<24} {r.outcome:<9} {r.steps:>3} moves")
    lines.append("show one with: harness show RUN --episode ID")
    return "\n".join(lines)


def _indent(text: str, prefix: str = "      ") -> str:
    return textwrap.indent(text.rstrip("\n") or "(empty)", prefix)


@dataclass(frozen=True)
class LoadedEpisode:
    """One episode of a run as ``show`` and ``view`` print it: the run's manifest, the
    episode's record, its steps (from steps.parquet, each with its model calls from the trace)
    and the run's cache status per model call."""

    manifest: RunManifest
    record: EpisodeRecord
    steps: tuple[StepRecord, ...]
    cache: dict[tuple[str, int, int], str]


def load_episode(run_dir: Path, instr_id: str) -> LoadedEpisode:
    """One episode of a run (``LoadedEpisode``); an unknown episode names similar ids, and a
    trace that does not hold the steps steps.parquet lists is an error naming the episode."""
    m = read_manifest(run_dir)
    recs = {r.instr_id: r for r in read_records(run_dir)}
    r = recs.get(instr_id)
    if r is None:
        near = sorted(i for i in recs if i.startswith(instr_id.split("_")[0]))[:5]
        raise HarnessError(f"{run_dir}: run {m.run_id} has no episode {instr_id!r}"
                           + (f" (similar: {', '.join(near)})" if near else ""))
    where = f"{Path(run_dir) / 'episodes.parquet'}: episode {instr_id}"
    try:  # the trace is read here, not by read_records (tables never needs it)
        traced = steps_from_json(r.trace)
    except (ValueError, TypeError, KeyError, AttributeError, RecursionError) as e:
        raise RunRecordError(f"{where}: the trace is not a list of steps ({type(e).__name__}: "
                             f"{str(e).splitlines()[0][:120]})") from None
    rows = read_steps(run_dir, instr_id)
    if [row["step"] for row in rows] != [t.index for t in traced]:
        raise RunRecordError(f"{where}: its trace holds steps {[t.index for t in traced][:8]}, "
                             f"steps.parquet {[row['step'] for row in rows][:8]}")
    steps = tuple(StepRecord(
        index=row["step"], viewpoint=row["viewpoint"], action=row["action"],
        parsed=row["parsed"] or "", kind=row["kind"],
        events=tuple(StepEvent(e["kind"], e["detail"] or "") for e in row["events"] or ()),
        calls=t.calls, observation=row["observation"] or "") for row, t in zip(rows, traced,
                                                                                  strict=True))
    return LoadedEpisode(m, r, steps, read_calls(run_dir))


def show_episode(run_dir: Path, instr_id: str, full: bool = False) -> str:
    loaded = load_episode(run_dir, instr_id)
    m, r, cache = loaded.manifest, loaded.record, loaded.cache
    out = [f"run {m.run_id}  agent {m.agent}  episode {r.instr_id}",
           f"outcome {r.outcome}  decision {r.decision or '-'}  grounded "
           f"{r.pred_obj_id or '-'}  moves {r.steps}  tokens "
           f"{r.prompt_tokens}+{r.completion_tokens}  cost ${r.cost_usd:.4f}"]
    if r.error:
        out.append(f"error: {r.error}")
    for step in loaded.steps:
        out.append(f"\n-- step {step.index} at {step.viewpoint}  [{step.kind}]")
        if step.observation:
            out.append("   observation:")
            out.append(_indent(step.observation))
        for k, c in enumerate(step.calls):
            status = cache.get((r.instr_id, step.index, k), "?")
            out.append(f"   call {k}: {c.role} {c.backend}/{c.model}  cache {status}  "
                       f"tokens {c.prompt_tokens}+{c.completion_tokens}  key {c.key[:12]}")
            shown = c.input if full or len(c.input) <= INPUT_TAIL \
                else "..." + c.input[-INPUT_TAIL:]
            out.append("    input:")
            out.append(_indent(shown))
            if c.choices:
                out.append(f"    choices: {' | '.join(c.choices)}")
            out.append("    answer:")
            out.append(_indent(c.output if not c.error else f"(failed: {c.error})"))
        for e in step.events:
            out.append(f"   event {e.kind}" + (f": {e.detail}" if e.detail else ""))
        if step.parsed:
            out.append(f"   parsed: {step.parsed}")
        out.append(f"   action: {step.action}")
    return "\n".join(out)
