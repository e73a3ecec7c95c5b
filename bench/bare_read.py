"""The bare-read loop: the replay benchmark's own baseline.

It reads what a replay with ``--perception sim`` must read, and nothing else, without the
harness: for each episode in order and each viewpoint it visited, that viewpoint's rows of
every perception kind's Parquet shards of its scan (every part) and its row of the scan's MP3D
connectivity file (its neighbours). Each scan's shards are read and decoded once (text as
Python strings, numbers as numpy arrays, never Python lists of numbers) and each visit takes
its viewpoint's slices of them: the cheapest way to read the same rows. It imports only
pyarrow, numpy and the standard library, so its time is the floor a replay is compared with.

    python -m bench.bare_read VISITS.json PERCEPTION_DIR WORLD_ROOT [KIND,KIND...]

VISITS.json: ``[[scan, [viewpoint, ...]], ...]``, one entry per episode. Prints one JSON
line: episodes, visits, rows read, scans loaded.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

KINDS = ("captions", "detections", "masks", "free", "features")


class _Kind:
    """One kind's rows of one scan, decoded once: text columns as Python lists, numeric ones
    as numpy arrays (list columns as offsets + flat values), rows grouped by viewpoint."""

    def __init__(self, table: pa.Table) -> None:
        table = table.sort_by("viewpoint")
        vps = table.column("viewpoint").to_pylist()
        self.ranges: dict[str, tuple[int, int]] = {}
        for i, vp in enumerate(vps):
            lo, _ = self.ranges.get(vp, (i, i))
            self.ranges[vp] = (lo, i + 1)
        self.columns: list[Any] = []
        for col in table.columns:
            arr = col.combine_chunks()
            offsets = []
            while pa.types.is_list(arr.type) or pa.types.is_fixed_size_list(arr.type):
                if pa.types.is_list(arr.type):
                    offsets.append(arr.offsets.to_numpy())
                else:
                    offsets.append(np.arange(len(arr) + 1) * arr.type.list_size)
                arr = arr.flatten()
            if pa.types.is_string(arr.type) or pa.types.is_large_string(arr.type):
                values: Any = arr.to_pylist()
            else:
                values = arr.to_numpy(zero_copy_only=False)
            self.columns.append((offsets, values))

    def rows(self, vp: str) -> int:
        """Take the viewpoint's rows out of every column (slices, as a reader would)."""
        lo, hi = self.ranges.get(vp, (0, 0))
        for offsets, values in self.columns:
            a, b = lo, hi
            for off in offsets:
                a, b = int(off[a]), int(off[b])
            values[a:b]
        return hi - lo


def _scan_kinds(pdir: Path, scan: str, kinds: tuple[str, ...]) -> list[_Kind]:
    out = []
    for kind in kinds:
        parts = sorted((pdir / "data" / "backend=sim" / f"kind={kind}" / f"scan={scan}")
                       .glob("part-*.parquet"))
        if not parts:
            continue  # not cached (real data has no masks or FREE): nothing to read
        out.append(_Kind(pa.concat_tables([pq.read_table(p) for p in parts])))
    return out


def _graph(root: Path, scan: str) -> dict[str, Any]:
    nodes = json.loads((root / "mp3d" / "connectivity" / f"{scan}_connectivity.json")
                       .read_text())
    return {n["image_id"]: n for n in nodes}


def bare_read(visits: list[tuple[str, list[str]]], pdir: Path, root: Path,
              kinds: tuple[str, ...] = KINDS) -> dict[str, int]:
    tables: dict[str, list[_Kind]] = {}
    graphs: dict[str, dict[str, Any]] = {}
    rows = n_visits = 0
    for scan, viewpoints in visits:
        if scan not in tables:
            tables[scan] = _scan_kinds(pdir, scan, kinds)
            graphs[scan] = _graph(root, scan)
        for vp in viewpoints:
            n_visits += 1
            node = graphs[scan][vp]
            rows += sum(1 for linked in node["unobstructed"] if linked)
            for kind in tables[scan]:
                rows += kind.rows(vp)
    return {"episodes": len(visits), "visits": n_visits, "rows": rows, "scans": len(tables)}


def main(argv: list[str]) -> None:
    visits = [(s, list(v)) for s, v in json.loads(Path(argv[0]).read_text())]
    kinds = tuple(argv[3].split(",")) if len(argv) > 3 else KINDS
    print(json.dumps(bare_read(visits, Path(argv[1]), Path(argv[2]), kinds), sort_keys=True))


if __name__ == "__main__":
    main(sys.argv[1:])
