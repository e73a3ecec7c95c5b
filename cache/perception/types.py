"""Data types of the perception cache: what a lookup returns for one viewpoint.

Everything here is frozen. Boxes are ``(x, y, w, h)`` in 640x480 view pixels, REVERIE's
``bbox2d`` convention, whatever resolution a backend looked at; masks keep their own resolution
(``height`` x ``width``) and are run-length encoded (see ``rle``); view images are encoded files
(PNG or JPEG bytes) at their own resolution, read from the cache only when asked for. Headings
and elevations are radians in MatterSim's frame (heading 0 is view 0's heading, growing to the
right; elevation 0 is the horizon, positive up), as VLN-DUET's feature files store them.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Any, Generic, TypeVar, overload

import numpy as np

from cache.perception import rle
from cache.perception.proposals import Box as Box
from cache.perception.proposals import Proposal, match_id

#: The kinds of perception output, one shard family each.
CAPTIONS = "captions"
DETECTIONS = "detections"
MASKS = "masks"
FREE = "free"
FEATURES = "features"
IMAGES = "images"
#: What a lookup loads unless told otherwise: every kind but images, which only the agents
#: that look at pixels ask for (``PerceptionCache.open(..., kinds=ALL_KINDS)``).
KINDS: tuple[str, ...] = (CAPTIONS, DETECTIONS, MASKS, FREE, FEATURES)
#: Every kind; what ``harness precompute`` fills by default.
ALL_KINDS: tuple[str, ...] = (*KINDS, IMAGES)
#: Per-object features (VLN-DUET's object features): filled only when asked for (``--kinds
#: objects``, or ``--obj-features FILE`` with the duet-hdf5 backend), so caches made before it
#: are unchanged; a lookup serves them whenever they are cached (``object_features``).
OBJECTS = "objects"
#: One sentence per heading column of the 36 views (12 per viewpoint), written by an LLM from
#: the column's three captions (NavGPT's observation summariser); made from the cached
#: captions, only when asked for (``--kinds summaries``), served whenever cached.
SUMMARIES = "summaries"
OPTIONAL_KINDS: tuple[str, ...] = (OBJECTS, SUMMARIES)
#: Every kind a precompute can fill.
EVERY_KIND: tuple[str, ...] = (*ALL_KINDS, *OPTIONAL_KINDS)

#: REVERIE's view size: the frame every stored box is expressed in.
VIEW_WIDTH, VIEW_HEIGHT = 640, 480
N_VIEWS = 36
#: Heading columns of the 36 views (30 degrees apart): column h holds views h (looking down),
#: 12 + h (level) and 24 + h (looking up).
N_HEADINGS = 12


_T = TypeVar("_T")


class Deferred(Sequence[_T], Generic[_T]):
    """A read-only sequence whose items are built on first use, then kept: a lookup hands an
    observation's detections and masks out this way, so an agent that never reads a kind
    never pays for turning its rows into objects (a random walk reads none). It behaves as
    the tuple it stands for: length, indexing, iteration, and equality with that tuple.
    ``make`` raises what reading the rows raises (a cache miss names the viewpoint).

    ``pack``, when given, returns the rows the items are built from as ``(kind, parts)``
    (``cache.perception.packed``): what the agent protocol carries to an isolated agent,
    which builds the items there only if it reads them."""

    __slots__ = ("_make", "_items", "_pack")

    def __init__(self, make: Callable[[], Sequence[_T]],
                 pack: Callable[[], tuple[str, Any]] | None = None) -> None:
        self._make: Callable[[], Sequence[_T]] | None = make
        self._items: tuple[_T, ...] | None = None
        self._pack = pack

    def packed(self) -> tuple[str, Any] | None:
        """(kind, parts) the items are built from, None without a packed form; raises what
        ``make`` would raise for rows that cannot be built (a cache miss)."""
        return None if self._pack is None else self._pack()

    def items(self) -> tuple[_T, ...]:
        """The items as a tuple (built now if not yet)."""
        if self._items is None:
            assert self._make is not None
            self._items = tuple(self._make())
            self._make = None  # drop what the builder held (the scan's columns)
        return self._items

    def __len__(self) -> int:
        return len(self.items())

    @overload
    def __getitem__(self, i: int) -> _T: ...
    @overload
    def __getitem__(self, i: slice) -> tuple[_T, ...]: ...
    def __getitem__(self, i: int | slice) -> _T | tuple[_T, ...]:
        return self.items()[i]

    def __iter__(self) -> Iterator[_T]:
        return iter(self.items())

    def __eq__(self, other: object) -> bool:
        if isinstance(other, Deferred):
            return self.items() == other.items()
        if isinstance(other, tuple):
            return self.items() == other
        return NotImplemented

    def __hash__(self) -> int:
        return hash(self.items())

    def __repr__(self) -> str:
        return repr(self.items())

    def __reduce__(self) -> tuple[Any, ...]:
        return (tuple, (self.items(),))  # pickles as the plain tuple


@dataclass(frozen=True)
class Detection:
    """One open-vocabulary detection in one view.

    view: view index 0..35 (elevation_idx * 12 + heading_idx).
    label: the queried vocabulary label (canonical form, see ``vocab.canonical_label``).
    score: detector confidence in [0, 1].
    box: (x, y, w, h) in 640x480 view pixels.

    What a detector outputs, nothing more: which annotated object (if any) the box shows is
    found by matching it to the viewpoint's proposals (``ViewpointPerception.object_of``).
    """

    view: int
    label: str
    score: float
    box: Box


@dataclass(frozen=True)
class ViewMasks:
    """Floor and door-frame segmentation of one view.

    view: view index 0..35. height/width: mask resolution.
    floor: RLE counts of the walkable-floor mask (prompt "the floor, the ground, the carpet").
    door: RLE counts of the door-frame mask (prompt "the door frame").
    door_boxes: door-frame boxes (x, y, w, h) in 640x480 view pixels (FREE stops inside them).
    door_scores: one confidence per door box.
    """

    view: int
    height: int
    width: int
    floor: tuple[int, ...]
    door: tuple[int, ...]
    door_boxes: tuple[Box, ...] = ()
    door_scores: tuple[float, ...] = ()

    def floor_mask(self) -> np.ndarray:
        """The floor mask, (height, width) bool."""
        return rle.decode(self.floor, self.height, self.width)

    def door_mask(self) -> np.ndarray:
        """The door-frame mask, (height, width) bool."""
        return rle.decode(self.door, self.height, self.width)


@dataclass(frozen=True)
class FreeRay:
    """FREE's answer for one (viewpoint, neighbour) pair (paper, section 4.3 and appendix).

    clearance: valid 10 cm steps x step length, metres.
    steps: number of valid steps.
    stop: why the ray ended: ``floor`` (left the floor mask), ``door`` (entered a door-frame
        box), ``unseen`` (the point falls in no view) or ``max`` (reached the distance cap).
    view: the view in which the stopping point was tested (-1 when none).
    """

    clearance: float
    steps: int
    stop: str
    view: int


@dataclass(frozen=True)
class ViewImage:
    """One view's image as stored: an encoded file.

    view: view index 0..35. format: ``png`` (rendered views) or ``jpeg`` (real photographs
    projected from Matterport3D skyboxes). width/height: its resolution in pixels (VFOV 60
    degrees, square pixels, like every view of the cache). data: the file's bytes.
    """

    view: int
    format: str
    width: int
    height: int
    data: bytes = field(repr=False)


class ViewImages:
    """The 36 view images of one viewpoint, read from the cache on first use (so observations
    of agents that never look at them cost nothing, and a scan's images are never all held in
    memory at once). ``images[view]`` is one ``ViewImage``; ``data(view)`` its bytes.
    """

    def __init__(self, scan: str, viewpoint: str,
                 read: Callable[[str, str], tuple[ViewImage, ...]]) -> None:
        self.scan = scan
        self.viewpoint = viewpoint
        self._read = read

    def all(self) -> tuple[ViewImage, ...]:
        """All 36, by view index (one read from the shard)."""
        return self._read(self.scan, self.viewpoint)

    def __len__(self) -> int:
        return N_VIEWS

    def __getitem__(self, view: int) -> ViewImage:
        if not 0 <= view < N_VIEWS:
            raise IndexError(f"view index {view} outside 0..{N_VIEWS - 1}")
        return self.all()[view]

    def data(self, view: int) -> bytes:
        """The encoded bytes (PNG or JPEG) of ``view``."""
        return self[view].data

    def __repr__(self) -> str:
        return f"ViewImages(scan={self.scan!r}, viewpoint={self.viewpoint!r})"


def view_index(heading: np.ndarray, elevation: np.ndarray) -> np.ndarray:
    """The view (0..35) whose centre is nearest each (heading, elevation), radians: heading
    index round(heading / 30 deg) mod 12, elevation index round(elevation / 30 deg) + 1 clipped
    to 0..2 (views look down, level and up)."""
    step = np.pi / 6
    h = np.mod(np.rint(np.asarray(heading, dtype=np.float64) / step), 12).astype(np.int64)
    e = np.clip(np.rint(np.asarray(elevation, dtype=np.float64) / step) + 1, 0, 2)
    return (e.astype(np.int64) * 12 + h).astype(np.int64)


def _readonly(a: np.ndarray) -> np.ndarray:
    a.setflags(write=False)
    return a


@dataclass(frozen=True, eq=False)
class ObjectFeatures:
    """The objects seen from one viewpoint with one feature vector each: one entry of
    VLN-DUET's object-feature file (``ObjectFeatureDB``), in the file's order (DUET keeps the
    first ``max_objects``). Arrays are read-only; N may be 0.

    ids: (N,) object ids as strings (REVERIE's ``objId``; DUET compares them as strings).
    features: (N, D) float32 feature vectors.
    views: (N,) int64 view index 0..35 the object is seen in (the file's view ids when it has
        them, else the view nearest its direction).
    boxes: (N, 4) float32 (x, y, w, h) in 640x480 pixels of view ``views[i]``.
    directions: (N, 2) float32 (heading, elevation) of the object's centre, radians (DUET's
        ``directions`` attribute; its angle features are taken relative to the agent's heading).
    """

    ids: tuple[str, ...]
    features: np.ndarray
    views: np.ndarray
    boxes: np.ndarray
    directions: np.ndarray

    def __post_init__(self) -> None:
        n = len(self.ids)
        shapes = {"features": (self.features.ndim == 2 and len(self.features) == n),
                  "views": self.views.shape == (n,), "boxes": self.boxes.shape == (n, 4),
                  "directions": self.directions.shape == (n, 2)}
        bad = [k for k, ok in shapes.items() if not ok]
        if bad:
            raise ValueError(f"object features: {', '.join(bad)} do not match {n} ids")

    @classmethod
    def make(cls, ids: Sequence[str], features: np.ndarray, views: np.ndarray,
             boxes: np.ndarray, directions: np.ndarray, dim: int | None = None
             ) -> ObjectFeatures:
        """Build with the dtypes above (copies, read-only); ``dim`` shapes an empty one."""
        n = len(ids)
        f = np.asarray(features, dtype=np.float32)
        if n == 0:
            width = dim if dim is not None else (f.shape[1] if f.ndim == 2 else 0)
            f = np.zeros((0, width), dtype=np.float32)
        f = f.reshape(n, -1).copy() if n else f
        return cls(tuple(str(i) for i in ids), _readonly(f),
                   _readonly(np.asarray(views, dtype=np.int64).reshape(n).copy()),
                   _readonly(np.asarray(boxes, dtype=np.float32).reshape(n, 4).copy()),
                   _readonly(np.asarray(directions, dtype=np.float32).reshape(n, 2).copy()))

    def __len__(self) -> int:
        return len(self.ids)

    @property
    def dim(self) -> int:
        """D, the feature width."""
        return int(self.features.shape[1])

    def sizes(self) -> np.ndarray:
        """(N, 2) float32 (w, h): DUET's ``sizes`` attribute (its box features are
        [h / 480, w / 640, h * w / (480 * 640)])."""
        return self.boxes[:, 2:4].copy()

    def __repr__(self) -> str:
        return f"ObjectFeatures(n={len(self)}, dim={self.dim})"


def _frozen(m: Mapping[str, str] | None) -> Mapping[str, str]:
    return MappingProxyType(dict(m or {}))


@dataclass(frozen=True)
class ViewpointPerception:
    """Everything the cache holds for one viewpoint, from one backend.

    scan, viewpoint: where. backend: which backend produced it (``sim``, ``hf``).
    captions: one caption per view, indexed by view (36), None if the kind is unavailable.
    detections: every stored detection over the queried vocabulary, sorted by (view, label)
        (a lookup gives a ``Deferred``: built on first use, equal to the tuple).
    labels: the vocabulary the detections cover: a label in here without a detection was
        queried and not found; a label outside it was never queried (``score`` raises).
    masks: one ``ViewMasks`` per view (36), None if unavailable (a lookup's is ``Deferred``).
    free: neighbour id -> ``FreeRay``, None if unavailable.
    features: (36, D) float32 per-view feature vectors (read-only; row = view index), None if
        unavailable. D is what the precompute asked for (sim ``--feature-dim``, 128 by default;
        DUET's files 768; hf the model's width).
    unavailable: kind -> why it cannot exist here (e.g. real data has no depth/masks).
    images: the 36 view images (``ViewImages``, read on first use); None unless the lookup was
        opened with the ``images`` kind, or when they are unavailable (see ``unavailable``).
    object_features: the viewpoint's objects with their features (``ObjectFeatures``), None
        when the cache holds none for this backend and scan (they are filled only on request).
    summaries: one sentence per heading column (12, by heading index h: views h, 12 + h and
        24 + h), an LLM's summary of the column's three captions (kind ``summaries``); None
        when the cache holds none for this backend and scan (filled only on request).
    proposals: the viewpoint's object proposals (REVERIE's annotated boxes seen from here,
        without names; ``proposals.Proposal``), by (view, id): what FOUND is grounded on. None
        when the lookup knows no world (no annotations to give).
    """

    scan: str
    viewpoint: str
    backend: str
    captions: tuple[str, ...] | None
    detections: Sequence[Detection] | None
    labels: frozenset[str]
    masks: Sequence[ViewMasks] | None
    free: Mapping[str, FreeRay] | None
    features: np.ndarray | None = field(default=None, compare=False, repr=False)
    unavailable: Mapping[str, str] = field(default_factory=lambda: _frozen(None))
    images: ViewImages | None = field(default=None, compare=False, repr=False)
    object_features: ObjectFeatures | None = field(default=None, compare=False, repr=False)
    summaries: tuple[str, ...] | None = field(default=None, repr=False)
    proposals: tuple[Proposal, ...] | None = field(default=None, compare=False, repr=False)

    def object_of(self, detection: Detection) -> str | None:
        """The id of the proposal ``detection``'s box matches (``proposals.match``: best IoU
        in its view, at least 0.5), None when none does or there are no proposals."""
        return match_id(detection.view, detection.box, self.proposals)

    def _fill(self) -> str:
        return f"harness precompute --scans {self.scan} --backend {self.backend}"

    def _need(self, kind: str) -> None:
        from cache.perception.errors import UnavailableError

        if kind in self.unavailable:
            raise UnavailableError(f"{kind} is unavailable for backend {self.backend}: "
                                   f"{self.unavailable[kind]}", scan=self.scan,
                                   viewpoint=self.viewpoint, missing=kind)

    def clearance(self, neighbour: str) -> float:
        """FREE clearance d_free(v_t -> neighbour), metres."""
        from cache.perception.errors import CacheMissError

        self._need(FREE)
        assert self.free is not None
        ray = self.free.get(neighbour)
        if ray is None:
            raise CacheMissError(f"no FREE clearance toward {neighbour} (not a neighbour in the "
                                 "cached graph)", scan=self.scan, viewpoint=self.viewpoint,
                                 missing=f"free:{neighbour}", command=self._fill())
        return ray.clearance

    def image(self, view: int) -> bytes:
        """The encoded image (PNG or JPEG bytes) of view ``view`` (0..35); ``image_info`` says
        which format and size."""
        return self.image_info(view).data

    def image_info(self, view: int) -> ViewImage:
        """View ``view``'s ``ViewImage`` (format, width, height, bytes)."""
        from cache.perception.errors import PerceptionError

        self._need(IMAGES)
        if self.images is None:
            raise PerceptionError(f"scan {self.scan}, viewpoint {self.viewpoint}: images were "
                                  "not asked for; open the lookup with the images kind "
                                  "(PerceptionCache.open(..., kinds=ALL_KINDS))")
        return self.images[view]

    def detections_of(self, label: str) -> tuple[Detection, ...]:
        """Detections of ``label`` (any form; canonicalised), every view."""
        from cache.perception.vocab import canonical_label

        lab = canonical_label(label)
        self._check_label(lab)
        assert self.detections is not None
        return tuple(d for d in self.detections if d.label == lab)

    def score(self, label: str, views: tuple[int, ...] | None = None) -> float:
        """D(v, o'): the highest confidence for ``label`` over ``views`` (all 36 by default),
        0.0 when it was queried and nothing was detected (paper, section 4.2)."""
        best = 0.0
        for d in self.detections_of(label):
            if views is None or d.view in views:
                best = max(best, d.score)
        return best

    def _check_label(self, lab: str) -> None:
        from cache.perception.errors import CacheMissError

        self._need(DETECTIONS)
        if lab not in self.labels:
            raise CacheMissError(f"label {lab!r} is not in the cached detection vocabulary "
                                 f"({len(self.labels)} labels)", scan=self.scan,
                                 viewpoint=self.viewpoint, missing=f"detections:{lab}",
                                 command=self._fill() + f" --labels {lab!r}")
