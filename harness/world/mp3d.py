"""Reader of Matterport3D navigation graphs (``connectivity/<scan>_connectivity.json``).

Builds the graph as Matterport3DSimulator's evaluation does: nodes are the *included*
viewpoints, an edge joins two included viewpoints whose ``unobstructed`` flags are set, and its
weight is the Euclidean distance between their pose translations. Anything malformed fails with
a ``WorldError`` that names the file and the viewpoint.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import networkx as nx

from harness.core import inputs
from harness.core.errors import InputError, WorldError
from harness.core.safepath import component, unsafe_reason
from harness.world.types import Viewpoint


def connectivity_path(root: Path, scan: str) -> Path:
    component(scan, "scan id")  # an id from a file never reaches outside the world folder
    return root / "mp3d" / "connectivity" / f"{scan}_connectivity.json"


def read_json(path: Path, *, scan: str | None = None) -> Any:
    """Parse a JSON world file (``harness.core.inputs.read_json``); any failure is a WorldError
    naming the file and the scan."""
    try:
        return inputs.read_json(path)
    except InputError as e:
        raise WorldError(path, e.reason, scan=scan) from None


def list_scans(root: Path) -> list[str]:
    """Scans named by ``connectivity/scans.txt``, or every ``*_connectivity.json`` if absent."""
    conn = root / "mp3d" / "connectivity"
    if not inputs.exists(conn):
        raise WorldError(conn, "no connectivity folder (expected <root>/mp3d/connectivity/)")
    inputs.check_dir(conn)
    listed = conn / "scans.txt"
    if inputs.exists(listed):
        try:
            lines = inputs.read_text(listed).splitlines()
        except InputError as e:
            raise WorldError(listed, e.reason) from None
        scans = [s.strip() for s in lines if s.strip()]
        for s in scans:
            if unsafe_reason(s):
                raise WorldError(listed, f"scan id {s!r} {unsafe_reason(s)}; it cannot name "
                                 "a file")
        return scans
    return sorted(p.name[: -len("_connectivity.json")] for p in conn.glob("*_connectivity.json"))


#: Largest coordinate of a pose translation, in metres (a Matterport house spans tens of
#: metres): beyond it distances lose all precision or overflow to inf.
MAX_COORDINATE = 1e5


def _is_number(x: object) -> bool:
    return inputs.is_finite_number(x)


def load_connectivity(path: Path, scan: str) -> tuple[dict[str, Viewpoint], nx.Graph]:
    """Read one connectivity file into viewpoints and the navigation graph."""
    data = read_json(path, scan=scan)
    if not isinstance(data, list) or not data:
        raise WorldError(path, "expected a non-empty JSON list of viewpoints", scan=scan)
    n = len(data)
    ids: list[str] = []
    vps: dict[str, Viewpoint] = {}
    for i, item in enumerate(data):
        if not isinstance(item, dict):
            raise WorldError(path, f"entry {i} is not an object", scan=scan)
        vid = item.get("image_id")
        if not isinstance(vid, str) or not vid:
            raise WorldError(path, f"entry {i}: image_id must be a non-empty string", scan=scan)
        if unsafe_reason(vid):
            raise WorldError(path, f"entry {i}: image_id {vid!r} {unsafe_reason(vid)}; it "
                             "cannot name a file", scan=scan)
        if vid in vps:
            raise WorldError(path, "duplicate image_id", scan=scan, viewpoint=vid)
        pose = item.get("pose")
        if not isinstance(pose, list) or len(pose) != 16 or not all(map(_is_number, pose)):
            raise WorldError(path, "pose must be 16 finite numbers", scan=scan, viewpoint=vid)
        if any(abs(float(pose[k])) > MAX_COORDINATE for k in (3, 7, 11)):
            raise WorldError(path, f"pose translation beyond {MAX_COORDINATE:g} m", scan=scan,
                             viewpoint=vid)
        height = item.get("height", 0.0)
        if not _is_number(height):
            raise WorldError(path, "height must be a number", scan=scan, viewpoint=vid)
        included = item.get("included")
        if not isinstance(included, bool):
            raise WorldError(path, "included must be true/false", scan=scan, viewpoint=vid)
        for key in ("unobstructed", "visible"):
            flags = item.get(key)
            if not isinstance(flags, list) or len(flags) != n or not all(
                    isinstance(f, bool) for f in flags):
                raise WorldError(path, f"{key} must be a list of {n} booleans", scan=scan,
                                 viewpoint=vid)
        ids.append(vid)
        vps[vid] = Viewpoint(id=vid, position=(float(pose[3]), float(pose[7]), float(pose[11])),
                             height=float(height), included=included,
                             pose=tuple(float(p) for p in pose))
    graph = nx.Graph()
    for vid in ids:
        if vps[vid].included:
            graph.add_node(vid)
    for i, item in enumerate(data):
        for j, linked in enumerate(item["unobstructed"]):
            if j <= i:
                continue
            back = data[j]["unobstructed"][i]
            if linked != back:
                raise WorldError(path, f"asymmetric unobstructed link with {ids[j]}", scan=scan,
                                 viewpoint=ids[i])
            if linked and vps[ids[i]].included and vps[ids[j]].included:
                a, b = vps[ids[i]].position, vps[ids[j]].position
                graph.add_edge(ids[i], ids[j], weight=math.dist(a, b))
    return vps, graph
