"""``harness reference``: per-episode reference paths written to one Parquet file.

One row per episode of a split: reach path and its length, exploration path and its length
(metres), coverage, whether it passes the minimum-coverage filter, or why no reference exists.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq
from tqdm import tqdm

from harness.core.tempfiles import clean_stale, remove, temp_path
from harness.references.episodes import episode_reference
from harness.world.types import Protocol
from harness.world.world import World

_SCHEMA = pa.schema([
    ("instr_id", pa.string()), ("scan", pa.string()), ("label", pa.string()),
    ("protocol", pa.string()), ("reach_path", pa.list_(pa.string())),
    ("reach_length", pa.float64()), ("explore_path", pa.list_(pa.string())),
    ("explore_length", pa.float64()), ("coverage", pa.float64()), ("passes", pa.bool_()),
    ("error", pa.string()),
])


def write_references(world: World, split: str, protocol: str, threshold: float, out: Path,
                     progress: bool = False) -> dict[str, int]:
    """Compute and write references; ``protocol`` 'auto' keeps each episode's own protocol."""
    rows: list[dict[str, object]] = []
    for ep in tqdm(world.episodes(split), desc="references", disable=not progress):
        if protocol != "auto":
            ep = dataclasses.replace(ep, protocol=Protocol(protocol))
        row: dict[str, object] = {"instr_id": ep.instr_id, "scan": ep.scan,
                                  "label": str(ep.label), "protocol": str(ep.protocol)}
        try:
            ref = episode_reference(world.scan(ep.scan), ep)
        except (ValueError, KeyError) as e:
            row.update(reach_path=None, reach_length=None, explore_path=None,
                       explore_length=None, coverage=None, passes=False, error=str(e))
        else:
            row.update(reach_path=list(ref.reach_path), reach_length=ref.reach_length,
                       explore_path=list(ref.explore_path), explore_length=ref.explore_length,
                       coverage=ref.coverage, passes=ref.passes(threshold), error=None)
        rows.append(row)
    out.parent.mkdir(parents=True, exist_ok=True)
    clean_stale(out.parent, out.name)  # a killed export's temporary
    tmp = temp_path(out)
    try:
        pq.write_table(pa.Table.from_pylist(rows, schema=_SCHEMA), tmp)
        tmp.replace(out)
    finally:
        remove(tmp)
    return {"episodes": len(rows), "passes": sum(bool(r["passes"]) for r in rows),
            "failed": sum(r["error"] is not None for r in rows)}
