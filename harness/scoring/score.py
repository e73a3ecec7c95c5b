"""Scoring: run records or foreign predictions -> per-episode scores -> aggregates.

Scoring only reads: it never runs an agent or a model (STYLE 4). It scores the *evaluable*
episodes (``harness.references.episodes``: their reference paths can be built and pass the
minimum-coverage filter at the chosen threshold, 0.85 by default, the paper's; 0.90 / 0.95 for
the sensitivity table); the others are listed with their reason and left out of every mean, as
the paper's dataset leaves them out.

Episode sets, explicitly:

* ``threshold=None`` applies no coverage filter: every episode with a reference is scored.
  This is the default on a world without a VLN-NF dataset (REVERIE's own FOUND-only
  episodes), as REVERIE's official evaluation scores every episode (``default_threshold``).
* ``scope`` says which protocols the filter applies to: ``both`` (the default: landmark-cued
  and coverage episodes alike, as the harness has always done) or ``coverage`` (only the
  coverage / no-landmark protocol, as Alg. 3 states the filter; landmark-cued episodes are
  then kept whatever their coverage).
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any
from weakref import WeakKeyDictionary

from harness.core import inputs
from harness.core.errors import InputError, PredictionError
from harness.references.episodes import FilterScope, References
from harness.references.paths import DEFAULT_COVERAGE_THRESHOLD
from harness.runtime.records import EpisodeRecord
from harness.scoring.metrics import EpisodeScore, FoundRule, aggregate, score_episode
from harness.world.types import Decision, Episode
from harness.world.world import World


@dataclass(frozen=True)
class Scored:
    """Scores of one set of trajectories.

    scores: per evaluable episode. excluded: instr_id -> why it was left out.
    summary: ``aggregate(scores)`` plus ``excluded`` (count).
    """

    scores: tuple[EpisodeScore, ...]
    excluded: dict[str, str]
    summary: dict[str, float]


@dataclass(frozen=True)
class Trajectory:
    """What is scored of one episode, from a run record or a predictions file."""

    instr_id: str
    viewpoints: tuple[str, ...]
    decision: Decision | None
    pred_obj_id: str | None


def from_record(r: EpisodeRecord) -> Trajectory:
    return Trajectory(r.instr_id, r.trajectory, Decision(r.decision) if r.decision else None,
                      r.pred_obj_id)


_WORLD_REFERENCES: WeakKeyDictionary[World, References] = WeakKeyDictionary()


def references_of(world: World) -> References:
    """The References every scoring of ``world`` shares in this process (a table scores the
    same episodes for every run and filter threshold)."""
    refs = _WORLD_REFERENCES.get(world)
    if refs is None:
        refs = _WORLD_REFERENCES[world] = References(world)
    return refs


def score_trajectories(world: World, episodes: Sequence[Episode],
                       trajectories: Iterable[Trajectory], *,
                       threshold: float | None = DEFAULT_COVERAGE_THRESHOLD,
                       found_rule: FoundRule = "decision",
                       references: References | None = None,
                       scope: FilterScope = "both") -> Scored:
    """Score trajectories against episodes; every trajectory must be a valid walk.
    ``threshold`` / ``scope``: the coverage filter (see the module docstring)."""
    refs = references or references_of(world)
    by_id = {t.instr_id: t for t in trajectories}
    scores: list[EpisodeScore] = []
    excluded: dict[str, str] = {}
    for ep in episodes:
        reason = refs.excluded_reason(ep, threshold, scope)
        if reason is not None:
            excluded[ep.instr_id] = reason
            continue
        t = by_id[ep.instr_id]
        scores.append(score_episode(ep, t.viewpoints, t.decision, t.pred_obj_id,
                                    world.scan(ep.scan), refs(ep), found_rule))
    summary = aggregate(scores)
    summary["excluded"] = float(len(excluded))
    return Scored(tuple(scores), excluded, summary)


# ---- predictions made elsewhere (REVERIE submission format + decision) -----------------------

def load_predictions(path: Path, require_decision: bool = False) -> list[Trajectory]:
    """Read ``[{"instr_id", "trajectory": [[vp, heading, elevation], ...], "predObjId" (or
    VLN-DUET's "pred_objid"; see ``prediction_object``), "decision"}]``. A trajectory entry
    whose items are all strings is VLN-DUET's: one move's path of viewpoints, ``[["a"],
    ["b", "c"]]``, which VLN-DUET's evaluation joins (``sum(path, [])``); any other entry is
    REVERIE's ``[viewpoint, heading, elevation]``. Consecutive repeats of a viewpoint
    (turning in place) collapse to one. ``require_decision`` (VLN-NF episodes,
    whose score needs it): a prediction without the ``decision`` key is an error naming it;
    ``"decision": null`` is an explicit no-decision, scored as a wrong one. REVERIE's own
    files carry none, and REVERIE's own episodes need none."""
    try:
        data = inputs.read_json(path)
    except InputError as e:
        raise PredictionError(str(e)) from None
    if not isinstance(data, list):
        raise PredictionError(f"{path}: expected a JSON list of predictions")
    out: list[Trajectory] = []
    problems: list[str] = []
    seen: set[str] = set()
    for i, item in enumerate(data):
        iid = item.get("instr_id") if isinstance(item, dict) else None
        if not isinstance(iid, str):
            problems.append(f"entry {i}: instr_id must be a string")
            continue
        if iid in seen:
            problems.append(f"{iid}: predicted twice")
            continue
        seen.add(iid)
        traj = item.get("trajectory")
        if not isinstance(traj, list) or not traj or not all(
                isinstance(s, list | tuple) and s and isinstance(s[0], str) for s in traj):
            problems.append(f"{iid}: trajectory must be a non-empty list of [viewpoint, heading, "
                            "elevation] (or of VLN-DUET's lists of viewpoints)")
            continue
        vps: list[str] = []
        for s in traj:
            for vp in (s if all(isinstance(v, str) for v in s) else s[:1]):
                if not vps or vps[-1] != vp:
                    vps.append(vp)
        if require_decision and "decision" not in item:
            problems.append(f"{iid}: no decision (FOUND, NOT-FOUND, or null for none); "
                            "VLN-NF episodes are scored on it")
            continue
        dec = item.get("decision")
        if dec is not None and dec not in ("FOUND", "NOT-FOUND", "NOT_FOUND"):
            problems.append(f"{iid}: decision must be FOUND or NOT-FOUND, got {dec!r}")
            continue
        decision = None if dec is None else (Decision.FOUND if dec == "FOUND"
                                             else Decision.NOT_FOUND)
        try:
            pred = prediction_object(item)
        except ValueError as e:
            problems.append(f"{iid}: {e}")
            continue
        out.append(Trajectory(iid, tuple(vps), decision, pred))
    if problems:
        raise PredictionError(_problem_report(str(path), problems, "bad predictions"))
    return out


#: The keys a prediction may name its object by: REVERIE's submission format (``predObjId``)
#: and VLN-DUET's output (``pred_objid``).
OBJECT_KEYS = ("predObjId", "pred_objid")


def prediction_object(item: dict[str, Any]) -> str | None:
    """The object id a prediction grounds, as REVERIE's evaluation compares it
    (``str(pred) == str(target)``): a finite number is its ``str`` (so ``2.0`` or ``-2`` never
    equals a target's id, as there), a string of digits is that id; -1 or null (or no key) is
    no object, which is never a grounding success. ValueError for anything else (a bool, a
    list, an object, other text, a non-finite number) and for both keys given with different
    values."""
    given = [(k, item[k]) for k in OBJECT_KEYS if k in item]
    if len(given) == 2 and _object_id(*given[0]) != _object_id(*given[1]):
        raise ValueError(f"predObjId {given[0][1]!r} and pred_objid {given[1][1]!r} differ")
    return _object_id(*given[0]) if given else None


def _object_id(key: str, x: object) -> str | None:
    if x is None or (type(x) is int and x == -1):
        return None
    # REVERIE's evaluation compares str(pred); an integer too long for Python's json (read
    # here as inf) or another non-finite number is no id it could read
    if type(x) is int or (type(x) is float and math.isfinite(x)):
        return str(x)
    if isinstance(x, str) and x.isascii() and x.isdigit():
        return x
    raise ValueError(f"{key} must be an object id (a finite number or a string of digits), -1 "
                     f"or null; got {type(x).__name__} {str(x)[:30]}")


def _problem_report(source: str, problems: list[str], what: str = "problems",
                    shown: int = 20) -> str:
    """One error message: the count, then the first ``shown`` problems by id (a single
    problem on the one line)."""
    if len(problems) == 1:
        return f"{source}: {problems[0]}"
    head = f"{source}: {len(problems)} {what}:\n  " + "\n  ".join(problems[:shown])
    return head + (f"\n  ... and {len(problems) - shown} more" if len(problems) > shown else "")


def check_trajectories(world: World, episodes: Sequence[Episode],
                       trajectories: Sequence[Trajectory], source: str,
                       required: Iterable[str] | None = None) -> None:
    """Report, by id, unknown and missing episodes and any non-edge move or wrong start.

    ``required``: the episodes a complete set must predict (default: all of ``episodes``); the
    CLI passes the evaluable ones, so a set that leaves out filtered episodes is complete.
    """
    by_ep = {e.instr_id: e for e in episodes}
    problems: list[str] = []
    for t in trajectories:
        ep = by_ep.get(t.instr_id)
        if ep is None:
            problems.append(f"{t.instr_id}: unknown episode")
            continue
        scan = world.scan(ep.scan)
        if t.viewpoints[0] != ep.start:
            problems.append(f"{t.instr_id}: starts at {t.viewpoints[0]}, not the episode start "
                            f"{ep.start}")
            continue
        for a, b in zip(t.viewpoints, t.viewpoints[1:], strict=False):
            if not scan.graph.has_edge(a, b):
                problems.append(f"{t.instr_id}: move {a} -> {b} is not an edge of scan {scan.id}")
                break
    need = set(by_ep) if required is None else set(required)
    missing = sorted(need - {t.instr_id for t in trajectories})
    problems += [f"{m}: missing episode" for m in missing]
    if problems:
        raise PredictionError(_problem_report(source, problems))
