"""Hand-written detections with the object each one lies on: the detections an observation
gets (label, score, box, view) and the proposals (id, view, box) its boxes are matched to."""

from __future__ import annotations

from collections.abc import Iterable
from typing import NamedTuple

from cache.perception.proposals import Proposal
from cache.perception.types import Box, Detection


class Row(NamedTuple):
    det: Detection
    obj: str | None  # the proposal the box is, None for a box on nothing


def row(view: int, label: str, score: float, box: tuple[float, float, float, float],
        obj: str | None = None) -> Row:
    b: Box = (float(box[0]), float(box[1]), float(box[2]), float(box[3]))
    return Row(Detection(view, label, score, b), obj)


def dets(rows: Iterable[Row]) -> tuple[Detection, ...]:
    return tuple(r.det for r in rows)


def props(rows: Iterable[Row]) -> tuple[Proposal, ...]:
    """One proposal per (object, view, box) of the rows that lie on an object."""
    out = {Proposal(r.obj, r.det.view, r.det.box) for r in rows if r.obj is not None}
    return tuple(sorted(out, key=lambda p: (p.view, p.obj_id, p.box)))
