"""Arrow schemas of the eight shard kinds, and conversions between rows and data types.

One Parquet file holds one (backend, kind, scan[, label set]) shard; rows are sorted so the bytes
are a pure function of the content (resume and fresh runs give identical files).

    captions    viewpoint, view, caption
    detections  viewpoint, view, label, score, x, y, w, h (a detector's output: no annotation id)
    masks       viewpoint, view, height, width, floor (RLE), door (RLE), door_boxes, door_scores
    free        viewpoint, neighbour, clearance, steps, stop, view
    features    viewpoint, view, vector (list<float32>, one length per shard)
    images      viewpoint, view, format, width, height, data (the encoded file), one Parquet row
                group per viewpoint so a lookup reads one viewpoint's images alone
    objects     viewpoint, index (the object's place in the viewpoint's list), obj_id, view,
                x, y, w, h, heading, elevation, vector (list<float32>, one length per shard)
    summaries   viewpoint, heading (the column's index 0..11), summary
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import pyarrow as pa

from cache.perception.types import (
    CAPTIONS,
    DETECTIONS,
    FEATURES,
    FREE,
    IMAGES,
    MASKS,
    OBJECTS,
    SUMMARIES,
    Detection,
    FreeRay,
    ObjectFeatures,
    ViewImage,
    ViewMasks,
)

SCHEMAS: dict[str, pa.Schema] = {
    CAPTIONS: pa.schema([("viewpoint", pa.string()), ("view", pa.int8()),
                         ("caption", pa.string())]),
    DETECTIONS: pa.schema([("viewpoint", pa.string()), ("view", pa.int8()),
                           ("label", pa.string()), ("score", pa.float32()),
                           ("x", pa.float32()), ("y", pa.float32()), ("w", pa.float32()),
                           ("h", pa.float32())]),
    MASKS: pa.schema([("viewpoint", pa.string()), ("view", pa.int8()), ("height", pa.int16()),
                      ("width", pa.int16()), ("floor", pa.list_(pa.int32())),
                      ("door", pa.list_(pa.int32())),
                      ("door_boxes", pa.list_(pa.list_(pa.float32(), 4))),
                      ("door_scores", pa.list_(pa.float32()))]),
    FREE: pa.schema([("viewpoint", pa.string()), ("neighbour", pa.string()),
                     ("clearance", pa.float32()), ("steps", pa.int16()), ("stop", pa.string()),
                     ("view", pa.int8())]),
    FEATURES: pa.schema([("viewpoint", pa.string()), ("view", pa.int8()),
                         ("vector", pa.list_(pa.float32()))]),
    IMAGES: pa.schema([("viewpoint", pa.string()), ("view", pa.int8()), ("format", pa.string()),
                       ("width", pa.int16()), ("height", pa.int16()), ("data", pa.binary())]),
    OBJECTS: pa.schema([("viewpoint", pa.string()), ("index", pa.int16()),
                        ("obj_id", pa.string()), ("view", pa.int8()), ("x", pa.float32()),
                        ("y", pa.float32()), ("w", pa.float32()), ("h", pa.float32()),
                        ("heading", pa.float32()), ("elevation", pa.float32()),
                        ("vector", pa.list_(pa.float32()))]),
    SUMMARIES: pa.schema([("viewpoint", pa.string()), ("heading", pa.int8()),
                          ("summary", pa.string())]),
}


def captions_table(rows: Sequence[tuple[str, int, str]]) -> pa.Table:
    rows = sorted(rows)
    return pa.table({"viewpoint": [r[0] for r in rows], "view": [r[1] for r in rows],
                     "caption": [r[2] for r in rows]}, schema=SCHEMAS[CAPTIONS])


def detections_table(rows: Sequence[tuple[str, Detection]]) -> pa.Table:
    rows = sorted(rows, key=lambda r: (r[0], r[1].view, r[1].label, -r[1].score, r[1].box))
    d = [r[1] for r in rows]
    return pa.table({"viewpoint": [r[0] for r in rows], "view": [x.view for x in d],
                     "label": [x.label for x in d], "score": [x.score for x in d],
                     "x": [x.box[0] for x in d], "y": [x.box[1] for x in d],
                     "w": [x.box[2] for x in d], "h": [x.box[3] for x in d]},
                    schema=SCHEMAS[DETECTIONS])


def masks_table(rows: Sequence[tuple[str, ViewMasks]]) -> pa.Table:
    rows = sorted(rows, key=lambda r: (r[0], r[1].view))
    m = [r[1] for r in rows]
    return pa.table({"viewpoint": [r[0] for r in rows], "view": [x.view for x in m],
                     "height": [x.height for x in m], "width": [x.width for x in m],
                     "floor": [list(x.floor) for x in m], "door": [list(x.door) for x in m],
                     "door_boxes": [[list(b) for b in x.door_boxes] for x in m],
                     "door_scores": [list(x.door_scores) for x in m]}, schema=SCHEMAS[MASKS])


def free_table(rows: Sequence[tuple[str, str, FreeRay]]) -> pa.Table:
    rows = sorted(rows, key=lambda r: (r[0], r[1]))
    f = [r[2] for r in rows]
    return pa.table({"viewpoint": [r[0] for r in rows], "neighbour": [r[1] for r in rows],
                     "clearance": [x.clearance for x in f], "steps": [x.steps for x in f],
                     "stop": [x.stop for x in f], "view": [x.view for x in f]},
                    schema=SCHEMAS[FREE])


def features_table(rows: Sequence[tuple[str, int, np.ndarray]]) -> pa.Table:
    rows = sorted(rows, key=lambda r: (r[0], r[1]))
    return pa.table({"viewpoint": [r[0] for r in rows], "view": [r[1] for r in rows],
                     "vector": [np.asarray(r[2], dtype=np.float32).tolist() for r in rows]},
                    schema=SCHEMAS[FEATURES])


def images_table(rows: Sequence[tuple[str, ViewImage]]) -> pa.Table:
    rows = sorted(rows, key=lambda r: (r[0], r[1].view))
    m = [r[1] for r in rows]
    return pa.table({"viewpoint": [r[0] for r in rows], "view": [x.view for x in m],
                     "format": [x.format for x in m], "width": [x.width for x in m],
                     "height": [x.height for x in m], "data": [x.data for x in m]},
                    schema=SCHEMAS[IMAGES])


def objects_table(rows: Sequence[tuple[str, ObjectFeatures]]) -> pa.Table:
    """One row per object of each viewpoint, in the viewpoint's order."""
    vps: list[str] = []
    index: list[int] = []
    ids: list[str] = []
    views: list[int] = []
    boxes: list[np.ndarray] = []
    dirs: list[np.ndarray] = []
    vecs: list[list[float]] = []
    for vp, objs in sorted(rows, key=lambda r: r[0]):
        for i in range(len(objs)):
            vps.append(vp)
            index.append(i)
            ids.append(objs.ids[i])
            views.append(int(objs.views[i]))
            boxes.append(objs.boxes[i])
            dirs.append(objs.directions[i])
            vecs.append(objs.features[i].tolist())
    b = np.asarray(boxes, dtype=np.float32).reshape(-1, 4)
    d = np.asarray(dirs, dtype=np.float32).reshape(-1, 2)
    return pa.table({"viewpoint": vps, "index": index, "obj_id": ids, "view": views,
                     "x": b[:, 0], "y": b[:, 1], "w": b[:, 2], "h": b[:, 3],
                     "heading": d[:, 0], "elevation": d[:, 1], "vector": vecs},
                    schema=SCHEMAS[OBJECTS])


def summaries_table(rows: Sequence[tuple[str, int, str]]) -> pa.Table:
    """(viewpoint, heading column, summary) rows."""
    rows = sorted(rows)
    return pa.table({"viewpoint": [r[0] for r in rows], "heading": [r[1] for r in rows],
                     "summary": [r[2] for r in rows]}, schema=SCHEMAS[SUMMARIES])


# ---- back to data types (used by the lookup) ---------------------------------------------------

def captions_by_viewpoint(t: pa.Table) -> dict[str, dict[int, str]]:
    out: dict[str, dict[int, str]] = {}
    for vp, view, cap in zip(t.column("viewpoint").to_pylist(), t.column("view").to_pylist(),
                             t.column("caption").to_pylist(), strict=True):
        out.setdefault(vp, {})[view] = cap
    return out


def summaries_by_viewpoint(t: pa.Table) -> dict[str, dict[int, str]]:
    out: dict[str, dict[int, str]] = {}
    for vp, h, text in zip(t.column("viewpoint").to_pylist(), t.column("heading").to_pylist(),
                           t.column("summary").to_pylist(), strict=True):
        out.setdefault(vp, {})[h] = text
    return out


def detections_by_viewpoint(t: pa.Table) -> dict[str, list[Detection]]:
    out: dict[str, list[Detection]] = {}
    vps, views, labels, scores, x, y, w, h = (
        t.column(c).to_pylist() for c in ("viewpoint", "view", "label", "score", "x", "y", "w",
                                          "h"))
    # columns to Python in C (float32 -> float), one map over the constructor (a replay turns
    # every visited viewpoint's detections into objects: this is the lookup's hot loop)
    dets = list(map(Detection, views, labels, scores, zip(x, y, w, h, strict=True)))
    if len(set(vps)) == 1:  # one viewpoint's rows (what the lookup asks for)
        return {vps[0]: dets}
    for vp, d in zip(vps, dets, strict=True):
        out.setdefault(vp, []).append(d)
    return out


def masks_by_viewpoint(t: pa.Table) -> dict[str, dict[int, ViewMasks]]:
    out: dict[str, dict[int, ViewMasks]] = {}
    cols = [t.column(c).to_pylist() for c in ("viewpoint", "view", "height", "width", "floor",
                                               "door", "door_boxes", "door_scores")]
    for vp, view, h, w, fl, dr, boxes, scores in zip(*cols, strict=True):
        out.setdefault(vp, {})[view] = ViewMasks(
            view, h, w, tuple(fl), tuple(dr), tuple(map(tuple, boxes)), tuple(scores))
    return out


def free_by_viewpoint(t: pa.Table) -> dict[str, dict[str, FreeRay]]:
    out: dict[str, dict[str, FreeRay]] = {}
    cols = [t.column(c).to_pylist() for c in ("viewpoint", "neighbour", "clearance", "steps",
                                               "stop", "view")]
    for vp, nb, cl, steps, stop, view in zip(*cols, strict=True):
        out.setdefault(vp, {})[nb] = FreeRay(round(float(cl), 6), steps, stop, view)
    return out


def features_by_viewpoint(t: pa.Table) -> dict[str, np.ndarray]:
    vps = t.column("viewpoint").to_pylist()
    views = t.column("view").to_pylist()
    vec = t.column("vector").combine_chunks()
    if len(vec) == 0:
        return {}
    lengths = np.diff(vec.offsets.to_numpy())
    if lengths.min() != lengths.max():
        raise ValueError("feature vectors of one shard differ in length")
    dim = int(lengths[0])
    flat = vec.values.to_numpy(zero_copy_only=False).astype(np.float32).reshape(-1, dim)
    out: dict[str, np.ndarray] = {}
    idx: dict[str, list[tuple[int, int]]] = {}
    for i, (vp, view) in enumerate(zip(vps, views, strict=True)):
        idx.setdefault(vp, []).append((view, i))
    for vp, pairs in idx.items():
        pairs.sort()
        arr = flat[[i for _, i in pairs]].copy()
        arr.setflags(write=False)
        out[vp] = arr
    return out


def images_by_viewpoint(t: pa.Table) -> dict[str, list[ViewImage]]:
    out: dict[str, list[ViewImage]] = {}
    cols = [t.column(c).to_pylist() for c in ("viewpoint", "view", "format", "width", "height",
                                               "data")]
    for vp, view, fmt, w, h, data in zip(*cols, strict=True):
        out.setdefault(vp, []).append(ViewImage(view, fmt, w, h, data))
    return out


def objects_by_viewpoint(t: pa.Table, viewpoints: Sequence[str], dim: int
                         ) -> dict[str, ObjectFeatures]:
    """Every viewpoint of ``viewpoints`` -> its objects (empty, width ``dim``, when it has
    none)."""
    vps = t.column("viewpoint").to_pylist()
    vec = t.column("vector").combine_chunks()
    if len(vec):
        lengths = np.diff(vec.offsets.to_numpy())
        if lengths.min() != lengths.max():
            raise ValueError("object feature vectors of one shard differ in length")
        dim = int(lengths[0])
    flat = vec.values.to_numpy(zero_copy_only=False).astype(np.float32).reshape(-1, dim)
    cols = {c: t.column(c).to_numpy(zero_copy_only=False) for c in
            ("index", "view", "x", "y", "w", "h", "heading", "elevation")}
    ids = t.column("obj_id").to_pylist()
    rows: dict[str, list[int]] = {}
    for i, vp in enumerate(vps):
        rows.setdefault(vp, []).append(i)
    out: dict[str, ObjectFeatures] = {}
    for vp in sorted(set(viewpoints) | set(rows)):
        r = sorted(rows.get(vp, []), key=lambda i: int(cols["index"][i]))
        out[vp] = ObjectFeatures.make(
            [ids[i] for i in r], flat[r], cols["view"][r],
            np.stack([cols[c][r] for c in ("x", "y", "w", "h")], axis=1),
            np.stack([cols["heading"][r], cols["elevation"][r]], axis=1), dim=dim)
    return out
