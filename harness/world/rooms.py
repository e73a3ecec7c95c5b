"""Room labels and room instances.

Room *types* come per viewpoint as an index into ``orist/region_label.txt`` (MP3D region codes:
``a,bathroom``, ``b,bedroom``, ...), stored in ``orist/house_panos_gt.json``. Room *instances*
are not published, so a room instance is taken as a connected component of same-type
viewpoints on the navigation graph (measured against MP3D's true region ids in
``sample_room_paths.json``: 85.7% of same-region pairs share a component, 96.8% of
different-region pairs do not; see ``../shared/data/README.md``).
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

import networkx as nx

from harness.core import inputs
from harness.core.errors import InputError, WorldError
from harness.world.mp3d import read_json
from harness.world.types import Room


def labels_path(root: Path) -> Path:
    return root / "orist" / "region_label.txt"


def panos_path(root: Path) -> Path:
    return root / "orist" / "house_panos_gt.json"


def load_region_labels(path: Path) -> list[str]:
    """Region codes in class-index order, from ``region_label.txt`` (``code,name`` lines)."""
    try:
        lines = [ln.strip() for ln in inputs.read_text(path).splitlines() if ln.strip()]
    except InputError as e:
        raise WorldError(path, e.reason) from None
    if not lines:
        raise WorldError(path, "no region labels (expected one 'code,name' line per class)")
    codes: list[str] = []
    for k, ln in enumerate(lines):
        code, sep, _name = ln.partition(",")
        if not sep or not code:
            raise WorldError(path, f"line {k + 1} is not 'code,name': {ln[:60]!r}")
        if code in codes:
            raise WorldError(path, f"line {k + 1}: region code {code!r} listed twice")
        codes.append(code)
    return codes


def load_room_types(path: Path, codes: list[str]) -> dict[str, dict[str, str]]:
    """{scan: {viewpoint: region code}} from ``house_panos_gt.json``."""
    data = read_json(path)
    if not isinstance(data, dict):
        raise WorldError(path, "expected {scan: {viewpoint: class index}}")
    out: dict[str, dict[str, str]] = {}
    for scan, vps in data.items():
        if not isinstance(vps, dict):
            raise WorldError(path, "expected {viewpoint: class index}", scan=scan)
        m: dict[str, str] = {}
        for vp, idx in vps.items():
            if isinstance(idx, bool) or not isinstance(idx, int) or not 0 <= idx < len(codes):
                raise WorldError(path, f"class index {str(idx)[:40]} outside 0..{len(codes) - 1}"
                                 f" (the classes of {labels_path(path.parent.parent).name})",
                                 scan=scan, viewpoint=vp)
            m[vp] = codes[idx]
        out[scan] = m
    return out


def room_instances(scan: str, graph: nx.Graph, types: Mapping[str, str]
                   ) -> tuple[dict[str, Room], dict[str, str]]:
    """Split labelled viewpoints into rooms: connected components of same-type viewpoints.

    Returns (rooms by id, viewpoint -> room id). Unlabelled viewpoints belong to no room. Room
    ids are ``f"{scan}/{code}{k}"`` with k ordered by each component's smallest viewpoint id.
    """
    by_type: dict[str, list[str]] = {}
    for vp, code in types.items():
        if vp in graph:
            by_type.setdefault(code, []).append(vp)
    rooms: dict[str, Room] = {}
    room_of: dict[str, str] = {}
    for code in sorted(by_type):
        sub = graph.subgraph(by_type[code])
        comps = sorted((sorted(c) for c in nx.connected_components(sub)), key=lambda c: c[0])
        for k, comp in enumerate(comps):
            rid = f"{scan}/{code}{k}"
            rooms[rid] = Room(id=rid, region=code, viewpoints=frozenset(comp))
            for vp in comp:
                room_of[vp] = rid
    return rooms, room_of
