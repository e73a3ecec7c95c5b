"""Object proposals and the one matcher that gives a detection its object identity.

REVERIE hands an agent, at each viewpoint, the annotated object boxes seen from there as its
grounding candidates (what DUET's object tokens are built from, and what a REVERIE agent's
``predObjId`` names). A ``Proposal`` is one of them, without its name: an id, a view and a box.
A detector says nothing about annotations: its output is label, score, box and view. The
identity of a detection is found here, by matching its box to the proposals of its view
(``match``): the same code for every backend (sim, hf), so grounding works wherever the
proposals are known, and a false detection lying on another object's box gets that object's
id, as a real detector's would.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

#: A box in view pixels: (x, y, w, h) in REVERIE's 640x480 frame.
Box = tuple[float, float, float, float]

#: The IoU a detection's box needs with a proposal's to be matched to it (REVERIE's 0.5).
MIN_IOU = 0.5


@dataclass(frozen=True)
class Proposal:
    """One annotated object box at the current viewpoint, without its name.

    obj_id: the object's id (REVERIE's ``objId``, what FOUND answers with).
    view: view index 0..35 the box is in. box: (x, y, w, h) in 640x480 view pixels.
    """

    obj_id: str
    view: int
    box: Box


def iou(a: Sequence[float], b: Sequence[float]) -> float:
    """Intersection over union of two (x, y, w, h) boxes (0.0 when either is empty)."""
    ax, ay, aw, ah = (float(v) for v in a)
    bx, by, bw, bh = (float(v) for v in b)
    iw = min(ax + aw, bx + bw) - max(ax, bx)
    ih = min(ay + ah, by + bh) - max(ay, by)
    if iw <= 0 or ih <= 0:
        return 0.0
    inter = iw * ih
    union = aw * ah + bw * bh - inter
    return inter / union if union > 0 else 0.0


def match(view: int, box: Sequence[float], proposals: Sequence[Proposal] | None,
          min_iou: float = MIN_IOU) -> tuple[Proposal | None, float]:
    """The proposal of ``view`` whose box overlaps ``box`` most, with that IoU, if it reaches
    ``min_iou``; else (None, best IoU seen). Ties go to the first proposal in order."""
    best: Proposal | None = None
    best_iou = 0.0
    for p in proposals or ():
        if p.view != view:
            continue
        v = iou(box, p.box)
        if v > best_iou:
            best, best_iou = p, v
    if best is None or best_iou < min_iou:
        return None, best_iou
    return best, best_iou


def match_id(view: int, box: Sequence[float], proposals: Sequence[Proposal] | None,
             min_iou: float = MIN_IOU) -> str | None:
    """The id of the proposal ``match`` finds, None when none does."""
    p, _ = match(view, box, proposals, min_iou)
    return p.obj_id if p is not None else None


class ProposalIndex:
    """A viewpoint's proposals made ready for matching many boxes: each view's proposals, in
    their order, with their boxes' floats, ends and area worked out once. An agent that
    matches every detection of a viewpoint (hundreds on real REVERIE) matches them all at once
    (``detection_ids``, ``match_ids``) against the proposals of their views, with ``iou``'s
    arithmetic in the same order, so each answer is ``match_id(view, box, proposals)``'s,
    float for float."""

    __slots__ = ("_by_view", "_arrays")

    def __init__(self, proposals: Sequence[Proposal] | None) -> None:
        by_view: dict[int, list[tuple[Proposal, float, float, float, float, float]]] = {}
        for p in proposals or ():
            bx, by, bw, bh = (float(v) for v in p.box)
            by_view.setdefault(p.view, []).append((p, bx, by, bx + bw, by + bh, bw * bh))
        self._by_view = by_view
        #: view -> (ids, (5, P) array of x, y, x2, y2, area): ``match_ids``'s, made on first use
        self._arrays: dict[int, tuple[list[str], np.ndarray]] = {}

    def _view_arrays(self, view: int) -> tuple[list[str], np.ndarray] | None:
        got = self._arrays.get(view)
        if got is None:
            cands = self._by_view.get(view)
            if not cands:
                return None
            got = ([c[0].obj_id for c in cands],
                   np.array([c[1:] for c in cands], dtype=np.float64).T)
            self._arrays[view] = got
        return got

    def match_ids(self, views: Sequence[int], boxes: Sequence[Sequence[float]],
                  min_iou: float = MIN_IOU) -> list[str | None]:
        """``match_id(view, box)`` of every (view, box), worked out a view at a time with
        numpy: the same float64 operations in the same order, and the first proposal among
        those of the highest IoU, so each answer is ``match_id``'s."""
        out: list[str | None] = [None] * len(views)
        if not len(views) or not self._by_view:
            return out
        v = np.asarray(views, dtype=np.int64)
        b = np.asarray(boxes, dtype=np.float64).reshape(len(views), 4)
        for view in np.unique(v).tolist():
            arrays = self._view_arrays(view)
            if arrays is None:
                continue
            ids, (bx, by, bx2, by2, barea) = arrays
            rows = np.flatnonzero(v == view)
            ax, ay, aw, ah = (b[rows, i][:, None] for i in range(4))
            ax2, ay2, area = ax + aw, ay + ah, aw * ah
            iw = np.minimum(bx2, ax2) - np.maximum(bx, ax)
            ih = np.minimum(by2, ay2) - np.maximum(by, ay)
            inter = iw * ih
            union = area + barea - inter
            with np.errstate(divide="ignore", invalid="ignore"):
                iou = np.where((iw > 0) & (ih > 0) & (union > 0), inter / union, 0.0)
            best = iou.argmax(axis=1)  # the first of the highest, as the loop keeps it
            top = iou[np.arange(len(rows)), best]
            for r, k, t in zip(rows.tolist(), best.tolist(), top.tolist(), strict=True):
                if t > 0.0 and t >= min_iou:
                    out[r] = ids[k]
        return out

    def match_id(self, view: int, box: Sequence[float], min_iou: float = MIN_IOU
                 ) -> str | None:
        """``match_id(view, box, proposals)`` of the proposals this index was made of."""
        return self.match_ids([view], [box], min_iou)[0]

    def detection_ids(self, detections: Sequence[Any], min_iou: float = MIN_IOU
                      ) -> list[str | None]:
        """The proposal id each detection (``view`` and ``box``) matches, None where none
        does (``match_ids``)."""
        return self.match_ids([d.view for d in detections], [d.box for d in detections],
                              min_iou)

def proposals_of(sightings: Mapping[str, Any]) -> tuple[Proposal, ...]:
    """A viewpoint's proposals from its REVERIE sightings (object id -> sighting with
    ``views`` and ``boxes``), by (view, object id); names are left out."""
    out = [Proposal(str(oid), int(v), (float(b[0]), float(b[1]), float(b[2]), float(b[3])))
           for oid, s in sightings.items() for v, b in zip(s.views, s.boxes, strict=True)]
    out.sort(key=lambda p: (p.view, p.obj_id))
    return tuple(out)
