"""Every main metric split by episode subsets (as EmbodiedBench reports per capability subset).

Three splits, each a property of the episode and the world alone (never of the agent), so every
run is cut the same way:

* **protocol**: the episode's reference exploration protocol: ``landmark-cued`` (the instruction
  has a landmark cue; exact TSP over the viewpoints that see it, Alg. 2) or ``coverage`` (no
  cue; greedy room coverage, Alg. 3).
* **room type**: the MP3D region type of the target room (the room of the gt path's last
  viewpoint), by name (``bedroom``, ``kitchen``, ...).
* **reference length**: the reference's total length l_reach + l_explore in metres, in fixed
  buckets ``< 10 m``, ``10-20 m`` and ``>= 20 m`` (fixed, not quantiles, so buckets mean the
  same across worlds; a REVERIE reach path is about 10 m).

Each group's metrics are ``harness.scoring.metrics.aggregate`` over its episodes, so Coverage and Len
(explore) are means over that group's room-reaching episodes, as in the main table.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import TYPE_CHECKING

import polars as pl

from harness.reports.tables import (
    LoadedRun,
    Table,
    _pct,
    label_notes,
    register_table,
    run_labels,
)
from harness.scoring.metrics import EpisodeScore, aggregate
from harness.world.types import Episode, Protocol

if TYPE_CHECKING:
    from harness.world.world import World

#: Bucket edges of the reference length (metres): [0, 10), [10, 20), [20, inf).
LENGTH_EDGES_M: tuple[float, ...] = (10.0, 20.0)
DIMENSIONS: tuple[str, ...] = ("protocol", "room type", "reference length")
PROTOCOL_NAMES = {Protocol.LOCALIZED: "landmark-cued", Protocol.COVERAGE: "coverage"}


def length_buckets(edges: Sequence[float] = LENGTH_EDGES_M) -> list[str]:
    """The bucket names, in order: ``< 10 m``, ``10-20 m``, ``>= 20 m`` for the default edges."""
    names = [f"< {edges[0]:g} m"]
    names += [f"{a:g}-{b:g} m" for a, b in zip(edges, edges[1:], strict=False)]
    return names + [f">= {edges[-1]:g} m"]


def length_bucket(total_m: float, edges: Sequence[float] = LENGTH_EDGES_M) -> str:
    """The bucket of a reference length: a length equal to an edge belongs to the upper one."""
    names = length_buckets(edges)
    for edge, name in zip(edges, names, strict=False):
        if total_m < edge:
            return name
    return names[-1]


def score_groups(score: EpisodeScore, episode: Episode, world: World) -> dict[str, str]:
    """The group of one scored episode under each split (``DIMENSIONS``)."""
    room = world.scan(episode.scan).room(episode.goal)
    return {"protocol": PROTOCOL_NAMES[episode.protocol], "room type": room.region_name,
            "reference length": length_bucket(score.ref_reach + score.ref_explore)}


def _order(dimension: str, groups: set[str]) -> list[str]:
    if dimension == "protocol":
        fixed = list(PROTOCOL_NAMES.values())
    elif dimension == "reference length":
        fixed = length_buckets()
    else:
        return sorted(groups)
    return [g for g in fixed if g in groups]


def breakdown(scores: Sequence[EpisodeScore], groups: Mapping[str, Mapping[str, str]]
              ) -> list[tuple[str, str, dict[str, float]]]:
    """(split, group, aggregate) for every split and every group that has episodes.

    ``groups``: instr_id -> split -> group, for every scored episode.
    """
    out = []
    for dim in DIMENSIONS:
        by_group: dict[str, list[EpisodeScore]] = {}
        for s in scores:
            by_group.setdefault(groups[s.instr_id][dim], []).append(s)
        for g in _order(dim, set(by_group)):
            out.append((dim, g, aggregate(by_group[g])))
    return out


def run_groups(run: LoadedRun) -> dict[str, dict[str, str]]:
    """instr_id -> split -> group for every scored episode of a run."""
    eps = {e.instr_id: e for e in run.world.episodes(run.manifest.config["split"])}
    return {s.instr_id: score_groups(s, eps[s.instr_id], run.world) for s in run.scored.scores}


def breakdown_table(runs: Sequence[LoadedRun]) -> pl.DataFrame:
    """Method, Split by, Group, Episodes and the main table's metrics (rates in %, lengths in
    metres) for every run and group."""
    from harness.reports.stats import LENGTH_METRICS, MAIN_METRICS

    rows = []
    for r, label in zip(runs, run_labels(runs), strict=True):
        for dim, group, agg in breakdown(r.scored.scores, run_groups(r)):
            row: dict[str, object] = {"Method": label, "Split by": dim, "Group": group,
                                      "Episodes": int(agg["episodes"])}
            for name, col in MAIN_METRICS:
                row[col] = round(agg[name], 1) if name in LENGTH_METRICS else _pct(agg[name])
            rows.append(row)
    return pl.DataFrame(rows)


def _breakdown_report(runs: Sequence[LoadedRun]) -> Table:
    return Table(breakdown_table(runs), (
        "Split by protocol (landmark-cued: Alg. 2's TSP reference; coverage: Alg. 3), target "
        "room type, and reference length l_reach + l_explore in the buckets "
        f"{', '.join(length_buckets())}. Coverage and Len (explore) are over each group's "
        "room-reaching episodes. Rates in %, lengths in metres.", *label_notes(runs)))


register_table("breakdown", "Every main metric by protocol, target room type and reference "
               "length.", _breakdown_report)
