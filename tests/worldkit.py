"""Test helper (not a test module): writes tiny hand-built worlds in the real on-disk layout.

A world is described compactly (positions, edges, a room type per viewpoint, the objects each
viewpoint sees, episodes) and written the way ``../shared/data`` lays it out:

    mp3d/connectivity/<scan>_connectivity.json, mp3d/connectivity/scans.txt
    reverie/data_v2/REVERIE_<split>.json, reverie/BBox/<scan>_<vp>.json
    orist/region_label.txt, orist/house_panos_gt.json
    vlnnf/VLNNF_<split>.json (optional)

``HOUSE`` is the shared hand world of the metric, score and replay tests; its numbers are worked
out by hand in the comments below, so the tests never take them from the code under test.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

# region_label.txt of ORIST, in class-index order (house_panos_gt.json stores these indices).
REGION_LINES = (
    "a,bathroom", "b,bedroom", "c,closet", "d,dining room", "e,entryway/foyer/lobby",
    "f,familyroom/family room", "g,garage", "h,hallway", "i,library",
    "j,laundryroom/mudroom/laundry room", "k,kitchen", "l,living room",
    "m,meetingroom/conferenceroom/meeting room/conference room", "n,lounge", "o,office",
    "p,porch/terrace/deck/driveway", "r,rec/game", "s,stairs", "t,toilet",
    "u,utilityroom/toolroom/utility room/tool room", "v,tv", "w,workout/gym/exercise",
    "x,outdoor", "y,balcony", "z,other room", "B,bar", "C,classroom", "D,dining booth",
    "S,spa/sauna", "Z,junk", "-,no-label",
)
REGION_CODES = tuple(line.split(",", 1)[0] for line in REGION_LINES)

Pos = tuple[float, float, float]
# objId -> name (seen in view 0), or (name, [view indices]); an empty list writes an entry with
# an empty visible_pos, which REVERIE's evaluation does not count as a sighting.
Objects = Mapping[str, str | tuple[str, Sequence[int]]]


@dataclass(frozen=True)
class ScanSpec:
    """One scan: viewpoint positions (x, y, z), undirected edges, room code per viewpoint,
    objects per viewpoint, viewpoints written with ``included: false``, camera heights."""

    positions: Mapping[str, Pos]
    edges: Sequence[tuple[str, str]]
    rooms: Mapping[str, str] = field(default_factory=dict)
    objects: Mapping[str, Objects] = field(default_factory=dict)
    excluded: frozenset[str] = frozenset()
    heights: Mapping[str, float] = field(default_factory=dict)


def pose(x: float, y: float, z: float) -> list[float]:
    """A row-major 4x4 camera-to-world matrix with translation at indices 3, 7, 11.

    The rotation is a quarter turn about z, so neither row 4 nor the rotation looks like a
    translation to a reader that takes the wrong entries.
    """
    return [0.0, -1.0, 0.0, x, 1.0, 0.0, 0.0, y, 0.0, 0.0, 1.0, z, 0.0, 0.0, 0.0, 1.0]


def connectivity(spec: ScanSpec) -> list[dict[str, Any]]:
    ids = list(spec.positions)
    index = {v: i for i, v in enumerate(ids)}
    n = len(ids)
    links = [[False] * n for _ in range(n)]
    for a, b in spec.edges:
        links[index[a]][index[b]] = links[index[b]][index[a]] = True
    return [{"image_id": v, "pose": pose(*spec.positions[v]), "height": spec.heights.get(v, 1.5),
             "included": v not in spec.excluded, "visible": list(links[i]),
             "unobstructed": list(links[i])} for i, v in enumerate(ids)]


def bbox(viewpoint: str, objects: Objects) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for oid, o in objects.items():
        name, views = (o, [0]) if isinstance(o, str) else (o[0], list(o[1]))
        out[str(oid)] = {"name": name, "visible_pos": views,
                         "bbox2d": [[10 + v, 20, 30, 40] for v in views]}
    return {viewpoint: out}


def reverie_episode(path_id: int, obj_id: int, scan: str, path: Sequence[str],
                    instructions: Sequence[str], heading: float = 0.0) -> dict[str, Any]:
    """One REVERIE v2 entry; its id is ``f"{path_id}_{obj_id}"`` as in the real files."""
    return {"id": f"{path_id}_{obj_id}", "path_id": path_id, "scan": scan, "path": list(path),
            "heading": heading, "objId": obj_id, "instructions": list(instructions)}


def vlnnf_episode(instr_id: str, scan: str, path: Sequence[str], obj_id: str, label: str,
                  protocol: str = "coverage", *, pair_id: str | None = None,
                  reverie_id: str | None = None, instruction: str = "find it",
                  target: str = "thing", heading: float = 0.0,
                  has_landmark: bool | None = None) -> dict[str, Any]:
    """One VLNNF_<split>.json entry (the fields ``harness.world.world.load_dataset`` reads)."""
    return {"instr_id": instr_id, "pair_id": pair_id or instr_id.removesuffix("_nf"),
            "reverie_id": reverie_id or instr_id.rsplit("_", 2 if instr_id.endswith("_nf")
                                                      else 1)[0],
            "scan": scan, "start": path[0], "path": list(path), "heading": heading,
            "instruction": instruction, "target": target, "obj_id": obj_id, "label": label,
            "protocol": protocol, "has_landmark": has_landmark, "provenance": {"by": "worldkit"}}


def write_json(path: Path, obj: Any) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(obj, indent=1))


def read_json(path: Path) -> Any:
    return json.loads(path.read_text())


def conn_path(root: Path, scan: str) -> Path:
    return root / "mp3d" / "connectivity" / f"{scan}_connectivity.json"


def reverie_path(root: Path, split: str) -> Path:
    return root / "reverie" / "data_v2" / f"REVERIE_{split}.json"


def vlnnf_path(root: Path, split: str) -> Path:
    return root / "vlnnf" / f"VLNNF_{split}.json"


def panos_path(root: Path) -> Path:
    return root / "orist" / "house_panos_gt.json"


def write_world(root: Path, scans: Mapping[str, ScanSpec],
                reverie: Mapping[str, Sequence[Mapping[str, Any]]] | None = None,
                vlnnf: Mapping[str, Sequence[Mapping[str, Any]]] | None = None) -> Path:
    """Write a world folder under ``root`` (created); returns ``root``."""
    root = Path(root)
    conn = root / "mp3d" / "connectivity"
    conn.mkdir(parents=True, exist_ok=True)
    (conn / "scans.txt").write_text("".join(f"{s}\n" for s in scans))
    panos: dict[str, dict[str, int]] = {}
    bdir = root / "reverie" / "BBox"
    bdir.mkdir(parents=True, exist_ok=True)
    for sid, spec in scans.items():
        write_json(conn_path(root, sid), connectivity(spec))
        panos[sid] = {v: REGION_CODES.index(code) for v, code in spec.rooms.items()}
        for vp, objs in spec.objects.items():
            write_json(bdir / f"{sid}_{vp}.json", bbox(vp, objs))
    orist = root / "orist"
    orist.mkdir(parents=True, exist_ok=True)
    (orist / "region_label.txt").write_text("\n".join(REGION_LINES) + "\n")
    write_json(panos_path(root), panos)
    for split, eps in (reverie or {}).items():
        write_json(reverie_path(root, split), list(eps))
    for split, eps in (vlnnf or {}).items():
        write_json(vlnnf_path(root, split), list(eps))
    return root


# ---------------------------------------------------------------------------------------------
# HOUSE: the shared hand world (scan "house1"); every position has z = 1.5, so edge lengths are
# planar distances.
#
#            L1(6,-3)
#   b4 --3-- h0 --3-- h1 --3-- L0 --3-- L2        h0-x0 also linked, but x0 is included: false
#   (-3,0)  (0,0)    (3,0)    (6,0)    (9,0)
#             |4       |4
#            k0 --3-- b0 --2-- b1               bedroom loop b0-b1-b2-b3 (2, 4, 2, 4)
#           (0,4)    (3,4)    (5,4)
#             |3       |4       |4
#            k1       b3 --2-- b2
#           (0,7)    (3,8)    (5,8)
#
# Rooms: hallway {h0, h1}; bedroom {b0, b1, b2, b3} = "house1/b0" and a second bedroom
# component {b4} = "house1/b1" (smallest id b0 < b4); kitchen {k0, k1}; living {L0, L1, L2}.
# Objects: h1 sees 3 (through the doorway); b0: 1; b1: 2 (and 7 with an empty visible_pos, not a
# sighting); b2: 3, 4; b3: 4; k0, k1: 9; L1: 11..16; L2: 17; b4, L0, h0: nothing.
# Bedroom objects O = {1, 2, 3, 4}; kitchen {9}; living {11..17}; room {b4} has none.
HOUSE = ScanSpec(
    positions={
        "h0": (0.0, 0.0, 1.5), "h1": (3.0, 0.0, 1.5), "b0": (3.0, 4.0, 1.5),
        "b1": (5.0, 4.0, 1.5), "b2": (5.0, 8.0, 1.5), "b3": (3.0, 8.0, 1.5),
        "k0": (0.0, 4.0, 1.5), "k1": (0.0, 7.0, 1.5), "b4": (-3.0, 0.0, 1.5),
        "L0": (6.0, 0.0, 1.5), "L1": (6.0, -3.0, 1.5), "L2": (9.0, 0.0, 1.5),
        "x0": (0.0, -2.0, 1.5),
    },
    edges=[("h0", "h1"), ("h1", "b0"), ("b0", "b1"), ("b1", "b2"), ("b2", "b3"), ("b3", "b0"),
           ("h0", "k0"), ("k0", "b0"), ("k0", "k1"), ("h0", "b4"), ("h1", "L0"), ("L0", "L1"),
           ("L0", "L2"), ("h0", "x0")],
    rooms={"h0": "h", "h1": "h", "b0": "b", "b1": "b", "b2": "b", "b3": "b", "b4": "b",
           "k0": "k", "k1": "k", "L0": "l", "L1": "l", "L2": "l", "x0": "h"},
    objects={
        "h1": {"3": "chair"},
        "b0": {"1": "bed"},
        "b1": {"2": ("lamp", [3, 15]), "7": ("ghost", [])},
        "b2": {"3": "chair", "4": "rug"},
        "b3": {"4": "rug"},
        "k0": {"9": "fridge"},
        "k1": {"9": ("fridge", [0, 1, 2])},
        "L1": {str(o): f"thing{o}" for o in range(11, 17)},
        "L2": {"17": "sofa"},
    },
    excluded=frozenset({"x0"}),
)
HOUSE_SCAN = "house1"

# REVERIE episodes (val_unseen); instruction ids are f"{id}_{k}".
#   1_2  path h0 h1 b0 b1, target 2 (lamp, seen only from b1), 2 instructions.
#        Reach path h0 h1 b0 (l_reach = 3 + 4 = 7). Coverage explorer from b0: sees {1}; b1 and b3
#        both add one object, tie -> b1 (sees {1,2}); from b1 only b2 is unvisited, adds {3,4}:
#        walk b0 b1 b2, l = 2 + 4 = 6, coverage 4/4. REVERIE: sp(h0 -> b1) = 9 (either way).
#   2_9  path h0 k0, target 9. Reach h0 k0 (l_reach 4). Coverage: k0 already sees all of {9}:
#        walk (k0,), l = 0, coverage 1. Localized: candidates k0, k1 -> walk k0 k1, l = 3.
#        REVERIE: sp(h0 -> k0) = 4, success set {k0, k1}.
#   3_5  path h0 b4, target 5 (seen nowhere): room {b4} has no objects -> no reference, excluded.
#   4_11 path h0 h1 L0 L1, target 11. Reach h0 h1 L0 (6). Explorer from L0 (sees nothing): L1 adds
#        6, L2 adds 1 -> L1; L1 is a dead end: walk L0 L1, l = 3, coverage 6/7 (passes 0.85).
#        REVERIE: sp(h0 -> L1) = 9, success set {L1}.
HOUSE_REVERIE = [
    reverie_episode(1, 2, HOUSE_SCAN, ["h0", "h1", "b0", "b1"],
                    ["go to the bedroom and find the lamp", "the lamp in the bedroom"]),
    reverie_episode(2, 9, HOUSE_SCAN, ["h0", "k0"], ["open the fridge in the kitchen"]),
    reverie_episode(3, 5, HOUSE_SCAN, ["h0", "b4"], ["find the cot in the small bedroom"]),
    reverie_episode(4, 11, HOUSE_SCAN, ["h0", "h1", "L0", "L1"], ["dust the shelf in the lounge"]),
]

# The paired VLN-NF dataset (val_unseen). Evaluable at 0.85: all but 3_5_0 (six episodes), with
# reference coverages 1, 1, 1, 1, 6/7, 6/7 -> mean (4 + 12/7) / 6 = 20/21.
HOUSE_VLNNF = [
    vlnnf_episode("1_2_0", HOUSE_SCAN, ["h0", "h1", "b0", "b1"], "2", "FOUND",
                  target="lamp"),
    vlnnf_episode("1_2_0_nf", HOUSE_SCAN, ["h0", "h1", "b0", "b1"], "2", "NOT_FOUND",
                  target="piano"),
    vlnnf_episode("2_9_0", HOUSE_SCAN, ["h0", "k0"], "9", "FOUND", "localized",
                  target="fridge", has_landmark=True),
    vlnnf_episode("2_9_0_nf", HOUSE_SCAN, ["h0", "k0"], "9", "NOT_FOUND", "localized",
                  target="oven", has_landmark=True),
    vlnnf_episode("3_5_0", HOUSE_SCAN, ["h0", "b4"], "5", "FOUND", target="cot"),
    vlnnf_episode("4_11_0", HOUSE_SCAN, ["h0", "h1", "L0", "L1"], "11", "FOUND",
                  target="shelf"),
    vlnnf_episode("4_11_0_nf", HOUSE_SCAN, ["h0", "h1", "L0", "L1"], "11", "NOT_FOUND",
                  target="harp"),
]
HOUSE_MEAN_REF_COVERAGE = 20 / 21


def write_house(root: Path, *, with_vlnnf: bool = True) -> Path:
    """The HOUSE world (REVERIE val_unseen, plus the VLN-NF pairs unless ``with_vlnnf=False``)."""
    return write_world(root, {HOUSE_SCAN: HOUSE}, reverie={"val_unseen": HOUSE_REVERIE},
                       vlnnf={"val_unseen": HOUSE_VLNNF} if with_vlnnf else None)


def dist2(a: str, b: str) -> float:
    """Distance between two HOUSE viewpoints (for the few non-integer checks)."""
    return math.dist(HOUSE.positions[a], HOUSE.positions[b])


def independent_coverages(world: Any, split: str = "val_unseen", threshold: float = 0.85
                          ) -> dict[str, float]:
    """instr_id -> reference coverage of every evaluable episode, straight from
    ``compute_reference`` (not through harness.scoring.score), to check the oracle's REV-SPL against."""
    from harness.references.paths import compute_reference

    covs: dict[str, float] = {}
    for ep in world.episodes(split):
        scan = world.scan(ep.scan)
        try:
            ref = compute_reference(scan.graph, ep.gt_path, scan.room(ep.gt_path[-1]).viewpoints,
                                    scan.visibility, protocol=ep.protocol.value,
                                    target_obj_id=ep.obj_id)
        except (ValueError, KeyError):
            continue
        if ref.coverage >= threshold:
            covs[ep.instr_id] = ref.coverage
    return covs
