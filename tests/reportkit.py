"""Test helper (not a test module): hand-built run folders for the report tests (statistics,
breakdowns, taxonomy, plots, the HTML view), written with ``harness.runtime.records.write_run`` exactly
as a replay writes them, so ``harness.reports.tables.load_runs`` reads them back."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from harness.runtime.records import FORMAT_VERSION, EpisodeRecord, RunManifest, write_run
from harness.runtime.trace import StepEvent, StepRecord, steps_to_json
from harness.world import World


@dataclass(frozen=True)
class Ep:
    """One hand-built episode result: its trajectory, decision (None: none), outcome (default
    from the decision) and the event kinds of its steps (one tuple per step)."""

    trajectory: Sequence[str]
    decision: str | None
    outcome: str | None = None
    events: Sequence[Sequence[str]] = field(default_factory=tuple)


def steps_json(ep: Ep) -> str:
    steps = []
    traj = list(ep.trajectory)
    for i, kinds in enumerate(ep.events):
        vp = traj[min(i, len(traj) - 1)]
        action = f"move {traj[i + 1]}" if i + 1 < len(traj) else "-"
        evs = tuple(StepEvent(k, f"{k} at step {i}") for k in kinds)
        bad = [k for k in kinds if k != "ok"]
        steps.append(StepRecord(index=i, viewpoint=vp, action=action,
                                parsed=f"parsed {i}", kind=bad[0] if bad else "ok",
                                events=evs, observation=f"observation {i} at {vp}"))
    return steps_to_json(steps)


def write_hand_run(runs_dir: Path, root: Path, agent: str, episodes: Mapping[str, Ep], *,
                   split: str = "val_unseen", source: str = "reverie",
                   agent_config: dict[str, Any] | None = None,
                   models: dict[str, Any] | None = None, run_id: str | None = None) -> Path:
    """One run folder of ``agent`` with the given episode results."""
    records = []
    for iid, ep in episodes.items():
        outcome = ep.outcome or (ep.decision if ep.decision else "GAVE_UP")
        records.append(EpisodeRecord(instr_id=iid, trajectory=tuple(ep.trajectory),
                                     outcome=outcome, decision=ep.decision, pred_obj_id=None,
                                     steps=len(ep.trajectory) - 1, trace=steps_json(ep)))
    outcomes: dict[str, int] = {}
    for r in records:
        outcomes[r.outcome] = outcomes.get(r.outcome, 0) + 1
    rid = run_id or f"{agent}-{split}-hand{len(list(Path(runs_dir).glob('*')))}"
    manifest = RunManifest(
        format_version=FORMAT_VERSION, run_id=rid, agent=agent, agent_config=agent_config or {},
        config={"split": split, "source": source, "root": str(root), "dataset": None},
        config_hash="hand", data_version=World(root, source).version, code_version="hand",
        episodes=len(records), outcomes=outcomes, models=models or {})
    return write_run(Path(runs_dir) / rid, manifest, records)
