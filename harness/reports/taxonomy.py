"""Error taxonomy per agent (in the spirit of Embodied Agent Interface): what went wrong, counted
from each episode's per-step records (``harness.runtime.trace``), its scores and the world.

Two families. **Step failures** are counted from the step events the runtime recorded:

* ``unparseable``: the number of ``parse_error`` events (an answer the agent's parser could
  not read; each re-ask that follows is a ``retry`` event, not counted again).
* ``invented_viewpoint``: the number of ``invalid_viewpoint`` events (the answer named a
  viewpoint id that is not a candidate; the agent stayed).
* ``iteration_cap``: the episode has an ``iteration_cap`` event (the agent gave up without a
  decision after its model-call cap).
* ``gave_up``: the episode's outcome is GAVE_UP without an ``iteration_cap`` event (the agent
  ended it without a decision for another reason its trace names: re-asks exhausted after
  unreadable answers or invented viewpoints, ROAM's navigator budget without hand-off).
* ``step_budget``: the episode's outcome is BUDGET (the replay's step budget ended it without a
  decision). ROAM's explore-budget NOT-FOUND is a ``budget`` *event* with a decision, so the
  outcome, not the event, is what counts here.
* ``agent_error``: the episode's outcome is ERROR (the agent raised).

**Decision errors** classify each episode that ended with a decision into at most one class,
the first rule that holds, in this order (the target object is the episode's REVERIE object;
on a NOT-FOUND episode the instructed object is absent from the room):

1. ``wrong_room``: the agent decided (FOUND or NOT-FOUND) without ever entering the target room
   (S_reach = 0: the room-reaching failure of the paper's decomposition).
2. ``hallucinated_found``: FOUND on a NOT-FOUND episode (the instructed object is absent), or
   FOUND on a FOUND episode although no viewpoint of the trajectory sees the target.
3. ``missed_detection``: NOT-FOUND on a FOUND episode although some viewpoint of the trajectory
   sees the target (it was in view and not recognised).
4. ``premature_not_found``: NOT-FOUND before the reference coverage was reached: the agent's
   in-room coverage C is below the reference exploration's coverage. On a FOUND episode it is
   a wrong decision; on a NOT-FOUND episode the decision is right but unsupported by evidence
   (REV-SPL scales it down by C), and it is counted too.

A FOUND on a FOUND episode whose trajectory saw the target, and a NOT-FOUND after reaching the
reference coverage without the target in view, are not errors of this taxonomy.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, fields

import polars as pl

from harness.reports.tables import LoadedRun, Table, label_notes, register_table, run_labels
from harness.runtime.records import EpisodeRecord
from harness.runtime.trace import steps_from_json
from harness.scoring.metrics import EpisodeScore
from harness.world.types import Decision, Episode, Scan

#: Coverage below the reference's by less than this is "reached" (float sums of equal sets).
_COVERAGE_TOL = 1e-9

DECISION_ERRORS: tuple[str, ...] = ("wrong_room", "hallucinated_found", "missed_detection",
                                    "premature_not_found")


@dataclass(frozen=True)
class EpisodeErrors:
    """The taxonomy of one episode (rules in the module docstring).

    unparseable, invented_viewpoint: event counts. iteration_cap, gave_up, step_budget,
    agent_error: whether the episode ended that way. decision_error: one of ``DECISION_ERRORS`` or None.
    """

    instr_id: str
    unparseable: int
    invented_viewpoint: int
    iteration_cap: bool
    gave_up: bool
    step_budget: bool
    agent_error: bool
    decision_error: str | None


def sees_target(trajectory: Sequence[str], obj_id: str, scan: Scan) -> bool:
    """Whether any viewpoint of the trajectory sees ``obj_id`` (per the visibility files)."""
    return any(obj_id in scan.objects_visible(vp) for vp in trajectory)


def decision_error(record: EpisodeRecord, score: EpisodeScore, episode: Episode, scan: Scan
                   ) -> str | None:
    """The episode's decision error: the first of rules 1-4 that holds, else None."""
    if record.decision is None:
        return None
    decision = Decision(record.decision)
    if not score.reached:
        return "wrong_room"
    seen = sees_target(record.trajectory, episode.obj_id, scan)
    if decision is Decision.FOUND:
        if episode.label is Decision.NOT_FOUND or not seen:
            return "hallucinated_found"
        return None
    if episode.label is Decision.FOUND and seen:
        return "missed_detection"
    if score.coverage < score.ref_coverage - _COVERAGE_TOL:
        return "premature_not_found"
    return None


def classify(record: EpisodeRecord, score: EpisodeScore, episode: Episode, scan: Scan
             ) -> EpisodeErrors:
    """Every rule of the taxonomy on one episode."""
    kinds = [e.kind for step in steps_from_json(record.trace) for e in step.events]
    return EpisodeErrors(
        instr_id=record.instr_id, unparseable=kinds.count("parse_error"),
        invented_viewpoint=kinds.count("invalid_viewpoint"),
        iteration_cap="iteration_cap" in kinds,
        gave_up=record.outcome == "GAVE_UP" and "iteration_cap" not in kinds,
        step_budget=record.outcome == "BUDGET",
        agent_error=record.outcome == "ERROR",
        decision_error=decision_error(record, score, episode, scan))


def run_taxonomy(run: LoadedRun) -> list[EpisodeErrors]:
    """The taxonomy of every scored episode of a run (episodes left out by the coverage
    filter are left out here too)."""
    recs = {r.instr_id: r for r in run.records}
    eps = {e.instr_id: e for e in run.world.episodes(run.manifest.config["split"])}
    out = []
    for s in run.scored.scores:
        ep = eps[s.instr_id]
        out.append(classify(recs[s.instr_id], s, ep, run.world.scan(ep.scan)))
    return out


#: Table columns: EpisodeErrors field (or decision error) -> column name.
COLUMNS: tuple[tuple[str, str], ...] = (
    ("unparseable", "Unparseable answers"), ("invented_viewpoint", "Invented viewpoints"),
    ("iteration_cap", "Iteration cap"), ("gave_up", "Gave up (other)"), ("step_budget", "Step budget"),
    ("agent_error", "Agent error"), ("wrong_room", "Wrong room"),
    ("hallucinated_found", "Hallucinated FOUND"), ("missed_detection", "Missed detection"),
    ("premature_not_found", "Premature NOT-FOUND"))


def counts(errors: Sequence[EpisodeErrors]) -> dict[str, int]:
    """Totals: event counts for the two event fields, episode counts for the rest."""
    out = {}
    for f in fields(EpisodeErrors):
        if f.name in ("instr_id", "decision_error"):
            continue
        out[f.name] = sum(int(getattr(e, f.name)) for e in errors)
    for d in DECISION_ERRORS:
        out[d] = sum(1 for e in errors if e.decision_error == d)
    return out


def taxonomy_table(runs: Sequence[LoadedRun]) -> pl.DataFrame:
    """Per run: Episodes, then every class of the taxonomy (Unparseable answers and Invented
    viewpoints count events; the other columns count episodes)."""
    rows = []
    for r, label in zip(runs, run_labels(runs), strict=True):
        c = counts(run_taxonomy(r))
        rows.append({"Method": label, "Episodes": len(r.scored.scores),
                     **{col: c[name] for name, col in COLUMNS}})
    return pl.DataFrame(rows)


def _taxonomy_report(runs: Sequence[LoadedRun]) -> Table:
    return Table(taxonomy_table(runs), (
        "Unparseable answers and Invented viewpoints count step events; the other columns "
        "count episodes. Iteration cap, Gave up (other) and Step budget end an episode without "
        "a decision. Each decided episode takes at most one decision error, the first that "
        "holds: Wrong room (never entered the target room), Hallucinated FOUND (FOUND on a "
        "NOT-FOUND episode, or with the target never in view), Missed detection (NOT-FOUND "
        "with the target in view), Premature NOT-FOUND (in-room coverage below the "
        "reference's). Rules: harness/reports/taxonomy.py.", *label_notes(runs)))


register_table("taxonomy", "Error taxonomy per run, counted from the per-step records.",
               _taxonomy_report)
