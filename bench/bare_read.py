"""The bare-read loop: the replay benchmark's own baseline.

It reads what a replay with ``--perception sim`` must read, and nothing else, without the
harness: for each episode in order and each viewpoint it visited, that viewpoint's rows of
every perception kind's Parquet shards of its scan (every part) and its row of the scan's MP3D
connectivity file (its neighbours), turned into Python values. Each scan's shards and graph are
read once and kept (the cheapest possible cache). It imports only pyarrow and the standard
library, so its time is the floor a replay is compared with.

    python -m bench.bare_read VISITS.json PERCEPTION_DIR WORLD_ROOT [KIND,KIND...]

VISITS.json: ``[[scan, [viewpoint, ...]], ...]``, one entry per episode. Prints one JSON
line: episodes, visits, rows read, scans loaded.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.parquet as pq

KINDS = ("captions", "detections", "masks", "free", "features")


def _scan_tables(pdir: Path, scan: str, kinds: tuple[str, ...]
                 ) -> dict[str, tuple[pa.Table, dict[str, list[int]]]]:
    out = {}
    for kind in kinds:
        parts = sorted((pdir / "data" / "backend=sim" / f"kind={kind}" / f"scan={scan}")
                       .glob("part-*.parquet"))
        if not parts:
            continue  # not cached (real data has no masks or FREE): nothing to read
        table = pa.concat_tables([pq.read_table(p) for p in parts])
        index: dict[str, list[int]] = {}
        for i, vp in enumerate(table.column("viewpoint").to_pylist()):
            index.setdefault(vp, []).append(i)
        out[kind] = (table, index)
    return out


def _graph(root: Path, scan: str) -> dict[str, Any]:
    nodes = json.loads((root / "mp3d" / "connectivity" / f"{scan}_connectivity.json")
                       .read_text())
    return {n["image_id"]: n for n in nodes}


def bare_read(visits: list[tuple[str, list[str]]], pdir: Path, root: Path,
              kinds: tuple[str, ...] = KINDS) -> dict[str, int]:
    tables: dict[str, dict[str, tuple[pa.Table, dict[str, list[int]]]]] = {}
    graphs: dict[str, dict[str, Any]] = {}
    rows = n_visits = 0
    for scan, viewpoints in visits:
        if scan not in tables:
            tables[scan] = _scan_tables(pdir, scan, kinds)
            graphs[scan] = _graph(root, scan)
        for vp in viewpoints:
            n_visits += 1
            node = graphs[scan][vp]
            rows += sum(1 for linked in node["unobstructed"] if linked)
            for table, index in tables[scan].values():
                took = table.take(index.get(vp, [])).to_pylist()
                rows += len(took)
    return {"episodes": len(visits), "visits": n_visits, "rows": rows, "scans": len(tables)}


def main(argv: list[str]) -> None:
    visits = [(s, list(v)) for s, v in json.loads(Path(argv[0]).read_text())]
    kinds = tuple(argv[3].split(",")) if len(argv) > 3 else KINDS
    print(json.dumps(bare_read(visits, Path(argv[1]), Path(argv[2]), kinds), sort_keys=True))


if __name__ == "__main__":
    main(sys.argv[1:])
