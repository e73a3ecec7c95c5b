"""Readers of REVERIE files: episodes (``REVERIE_<split>.json``) and object visibility (``BBox``).

Object visibility lives in one file per viewpoint, ``reverie/BBox/<scan>_<viewpoint>.json``,
shaped ``{viewpoint: {objId: {name, visible_pos: [view indices], bbox2d: [[x, y, w, h], ...]}}}``.
A viewpoint without a file sees no annotated object (REVERIE ships no file for such viewpoints),
and an entry with an empty ``visible_pos`` is not a sighting, as in REVERIE's evaluation.
"""

from __future__ import annotations

import sys
from pathlib import Path

from harness.core import inputs
from harness.core.errors import WorldError
from harness.core.safepath import component, unsafe_reason
from harness.world.mp3d import read_json
from harness.world.types import N_VIEWS, ObjectSighting, ReverieEpisode

SPLITS = ("train", "val_seen", "val_unseen")


def episodes_path(root: Path, split: str) -> Path:
    component(split, "split")
    return root / "reverie" / "data_v2" / f"REVERIE_{split}.json"


def bbox_dir(root: Path) -> Path:
    return root / "reverie" / "BBox"


def load_reverie_episodes(path: Path) -> list[ReverieEpisode]:
    """Read one REVERIE split file; every field is type-checked, errors name the episode."""
    data = read_json(path)
    if not isinstance(data, list):
        raise WorldError(path, "expected a JSON list of episodes")
    out: list[ReverieEpisode] = []
    seen: set[str] = set()
    for i, item in enumerate(data):
        if not isinstance(item, dict):
            raise WorldError(path, f"entry {i} is not an object")
        eid = item.get("id")
        label = eid if isinstance(eid, str) else f"#{i}"
        scan = item.get("scan")
        if not isinstance(eid, str) or not eid:
            raise WorldError(path, "id must be a non-empty string", episode=label)
        if eid in seen:
            raise WorldError(path, "duplicate episode id", episode=eid)
        seen.add(eid)
        if not isinstance(scan, str) or not scan:
            raise WorldError(path, "scan must be a string", episode=eid)
        if unsafe_reason(scan):
            raise WorldError(path, f"scan id {scan!r} {unsafe_reason(scan)}; it cannot name a "
                             "file", episode=eid)
        p = item.get("path")
        if not isinstance(p, list) or not p or not all(isinstance(v, str) for v in p):
            raise WorldError(path, "path must be a non-empty list of viewpoint ids", scan=scan,
                             episode=eid)
        heading = item.get("heading")
        if not inputs.is_finite_number(heading):
            raise WorldError(path, "heading must be a finite number", scan=scan, episode=eid)
        obj = item.get("objId")
        if not _is_object_id(obj):
            raise WorldError(path, f"objId must be an integer (or a string of one), got "
                             f"{_short(obj)}", scan=scan, episode=eid)
        instr = item.get("instructions")
        if not isinstance(instr, list) or not instr or not all(
                isinstance(s, str) and s.strip() for s in instr):
            raise WorldError(path, "instructions must be a non-empty list of strings", scan=scan,
                             episode=eid)
        path_id = item.get("path_id", -1)
        if isinstance(path_id, bool) or not isinstance(path_id, int):
            raise WorldError(path, "path_id must be an integer", scan=scan, episode=eid)
        out.append(ReverieEpisode(id=eid, path_id=path_id, scan=scan, path=tuple(p),
                                  heading=float(heading), obj_id=str(obj),
                                  instructions=tuple(instr)))
    return out


def _is_object_id(x: object) -> bool:
    """REVERIE object ids are non-negative integers (in BBox files, their decimal strings)."""
    if isinstance(x, bool):
        return False
    if isinstance(x, int):
        return x >= 0
    return isinstance(x, str) and x.isascii() and x.isdigit() and len(x) <= 18


def _short(x: object) -> str:
    r = repr(x)
    return r if len(r) <= 40 else r[:37] + "..."


_NUMBER_TYPES = (int, float)  # exact types: a bool is not a pixel value
_FLOAT_MAX = sys.float_info.max


def _is_box(b: object) -> bool:
    """[x, y, w, h] of finite, non-negative pixel values (REVERIE's boxes all are).

    The same test as ``inputs.is_finite_number(x) and x >= 0``, written for the ~200k values
    of a scan's files: NaN fails both comparisons, and an integer beyond the largest float
    (which ``float()`` could not convert) compares above it exactly."""
    return (type(b) is list and len(b) == 4
            and all(type(x) in _NUMBER_TYPES and 0 <= x <= _FLOAT_MAX for x in b))


def load_bbox_file(path: Path, scan: str, viewpoint: str) -> dict[str, ObjectSighting]:
    """Read one viewpoint's visibility file into object id -> sighting."""
    data = read_json(path, scan=scan)
    if not isinstance(data, dict) or set(data) != {viewpoint}:
        raise WorldError(path, "expected one key, the viewpoint id of the file name", scan=scan,
                         viewpoint=viewpoint)
    objs = data[viewpoint]
    if not isinstance(objs, dict):
        raise WorldError(path, "objects must be a JSON object", scan=scan, viewpoint=viewpoint)
    out: dict[str, ObjectSighting] = {}
    for oid, rec in objs.items():
        where = f"object {str(oid)[:40]}"
        if not _is_object_id(oid):
            raise WorldError(path, f"{where}: object ids must be decimal integers", scan=scan,
                             viewpoint=viewpoint)
        if not isinstance(rec, dict) or not isinstance(rec.get("name"), str):
            raise WorldError(path, f"{where}: needs a string name", scan=scan, viewpoint=viewpoint)
        views = rec.get("visible_pos", [])
        boxes = rec.get("bbox2d", [])
        if not isinstance(views, list) or not all(
                isinstance(v, int) and not isinstance(v, bool) and 0 <= v < N_VIEWS for v in views):
            raise WorldError(path, f"{where}: visible_pos must be view indices 0..35", scan=scan,
                             viewpoint=viewpoint)
        if not isinstance(boxes, list) or len(boxes) != len(views) or not all(
                map(_is_box, boxes)):
            raise WorldError(path, f"{where}: bbox2d must hold one [x, y, w, h] of finite, "
                             "non-negative numbers per visible view", scan=scan,
                             viewpoint=viewpoint)
        if not views:
            # REVERIE's evaluation counts an object as visible only with a non-empty
            # visible_pos; about a quarter of the real entries have none.
            continue
        out[str(oid)] = ObjectSighting(
            obj_id=str(oid), name=rec["name"], views=tuple(views),
            boxes=tuple((float(b[0]), float(b[1]), float(b[2]), float(b[3])) for b in boxes))
    return out


def load_scan_sightings(root: Path, scan: str, viewpoints: list[str]
                        ) -> dict[str, dict[str, ObjectSighting]]:
    """Visibility of every viewpoint of a scan that has a BBox file."""
    d = bbox_dir(root)
    out: dict[str, dict[str, ObjectSighting]] = {}
    for vp in viewpoints:
        p = d / f"{component(scan, 'scan id')}_{component(vp, 'viewpoint id')}.json"
        if inputs.exists(p):
            sightings = load_bbox_file(p, scan, vp)
            if sightings:
                out[vp] = sightings
    return out
