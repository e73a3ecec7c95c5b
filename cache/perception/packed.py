"""A viewpoint's detections and masks as packed rows: numpy columns and plain lists, the form
a lookup copies out of a scan's shards, and the one code that turns them into objects.

A lookup's ``Deferred`` detections and masks hold their viewpoint's rows this way and build
the objects only when the agent reads them. The agent protocol (``harness.runtime.wire``)
carries those rows to an isolated agent's process as they are (``Deferred.packed``) and builds
them there with the same functions (``unpack``), so the objects are equal to the harness's,
and an agent that never reads a kind pays for neither building nor encoding it.

Packed forms (a tuple per shard part, catalogue order):

- detections: ``(view, code, labels, num)``: per row its view (int array), its label as a code
  into ``labels`` (int32 array; a tuple of strings), and ``(score, x, y, w, h)`` (float32
  array of shape (n, 5));
- masks: ``(view, height, width, floor, door, scores, boxes)``: three lists of ints, then per
  list column ``(offsets, values)``, offsets rebased to the part (``boxes``' values of shape
  (m, 4)).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from cache.perception.types import N_VIEWS, Deferred, Detection, ViewMasks

DETECTIONS_PACKED = "detections"
MASKS_PACKED = "masks"

DetectionPart = tuple[np.ndarray, np.ndarray, tuple[str, ...], np.ndarray]
MaskPart = tuple[list[Any], list[Any], list[Any], tuple[list[int], np.ndarray],
                 tuple[list[int], np.ndarray], tuple[list[int], np.ndarray],
                 tuple[list[int], np.ndarray]]


def detection_rows(view: np.ndarray, code: np.ndarray, labels: Sequence[str],
                   num: np.ndarray) -> list[Detection]:
    """One part's detections, in row order (numpy's ``tolist`` gives Arrow's Python values)."""
    score, x, y, w, h = (num[:, i].tolist() for i in range(5))
    return list(map(Detection, view.tolist(), [labels[i] for i in code.tolist()],
                    score, zip(x, y, w, h, strict=True)))


def build_detections(parts: Sequence[DetectionPart]) -> list[Detection]:
    """A viewpoint's detections from its parts, sorted by (view, label, best score first)."""
    out: list[Detection] = []
    for view, code, labels, num in parts:
        out += detection_rows(view, code, labels, num)
    out.sort(key=lambda d: (d.view, d.label, -d.score))
    return out


def mask_rows(part: MaskPart) -> list[ViewMasks]:
    """One part's view masks, in row order."""
    view, height, width, (fo, fv), (do, dv), (so, sv), (bo, bv) = part
    return [ViewMasks(view[i], height[i], width[i],
                      tuple(fv[fo[i]:fo[i + 1]].tolist()), tuple(dv[do[i]:do[i + 1]].tolist()),
                      tuple(map(tuple, bv[bo[i]:bo[i + 1]].tolist())),
                      tuple(sv[so[i]:so[i + 1]].tolist()))
            for i in range(len(view))]


def masks_by_view(parts: Sequence[MaskPart]) -> dict[int, ViewMasks]:
    """view -> its masks (a later part's row replaces an earlier one's)."""
    m: dict[int, ViewMasks] = {}
    for part in parts:
        m.update((x.view, x) for x in mask_rows(part))
    return m


def mask_views(parts: Sequence[MaskPart]) -> int:
    """How many distinct views the parts cover (without building them)."""
    return len({v for part in parts for v in part[0]})


def build_masks(parts: Sequence[MaskPart]) -> tuple[ViewMasks, ...]:
    """A viewpoint's 36 view masks, by view; ValueError when the parts do not cover them
    (the lookup checks coverage before it hands masks out, naming the viewpoint)."""
    m = masks_by_view(parts)
    if len(m) != N_VIEWS:
        raise ValueError(f"packed masks cover {len(m)} of {N_VIEWS} views")
    return tuple(m[i] for i in range(N_VIEWS))


#: packed kind -> the function that builds its sequence from its parts
BUILDERS: dict[str, Callable[[Any], Sequence[Any]]] = {
    DETECTIONS_PACKED: build_detections,
    MASKS_PACKED: build_masks,
}


def unpack(kind: str, parts: Any) -> Deferred[Any]:
    """A ``Deferred`` that builds ``kind``'s sequence from ``parts`` on first use, and packs
    back to them; KeyError for an unknown kind."""
    build = BUILDERS[kind]
    packed = (kind, parts)
    return Deferred(lambda: build(parts), pack=lambda: packed)
