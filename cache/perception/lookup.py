"""The replay-side lookup: one viewpoint's cached perception, no SQL round trip per step.

``PerceptionCache.open(cache_dir)`` reads the catalogue once. The first lookup in a scan loads
and checks that scan's shards (size, sha256, row count and schema against the catalogue) and
indexes them by viewpoint; every later lookup in the scan is a dictionary access. A lookup of
anything not cached raises ``CacheMissError`` naming the scan, viewpoint, what is missing and
the command that fills it; a damaged shard raises ``CorruptShardError``; a kind that cannot exist
for the scan (FREE on real REVERIE data) is None in the observation with the reason in
``unavailable``, and asking for it raises ``UnavailableError``.

The optional kinds (``OPTIONAL_KINDS``: object features, ``objects``, and the captions'
summaries, ``summaries``) are served whenever the cache holds them for the scan
(``object_features``, ``summaries``; None where it does not, never a miss), so every lookup
gets them without asking; a lookup opened with kinds naming one requires it (a miss otherwise).

Images are opt-in (``kinds=ALL_KINDS``, or any kinds naming ``images``): a lookup opened with
the default kinds never touches them. With them, loading a scan checks its images shard whole
(streamed, not held) and keeps it open; an observation's ``images`` (``ViewImages``) reads that
viewpoint's 36 images from it on first use, and the last few viewpoints read stay in memory.
"""

from __future__ import annotations

import json
from collections import OrderedDict
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from functools import partial
from pathlib import Path
from types import MappingProxyType
from typing import Any

import numpy as np
import pyarrow as pa

from cache.perception import schema
from cache.perception.errors import BackendError, CacheMissError, CorruptShardError
from cache.perception.packed import (
    DETECTIONS_PACKED,
    MASKS_PACKED,
    DetectionPart,
    MaskPart,
    build_detections,
    mask_views,
    masks_by_view,
)
from cache.perception.proposals import Proposal, proposals_of
from cache.perception.store import (
    CATALOG_NAME,
    FIX_PREFIX,
    OK,
    UNAVAILABLE,
    Catalog,
    LazyShard,
    ShardRecord,
    perception_dir,
    read_shard,
    shard_viewpoints,
)
from cache.perception.types import (
    CAPTIONS,
    DETECTIONS,
    EVERY_KIND,
    FEATURES,
    FREE,
    IMAGES,
    KINDS,
    MASKS,
    N_HEADINGS,
    N_VIEWS,
    OBJECTS,
    OPTIONAL_KINDS,
    SUMMARIES,
    Deferred,
    Detection,
    FreeRay,
    ObjectFeatures,
    ViewImage,
    ViewImages,
    ViewMasks,
    ViewpointPerception,
)

IMAGE_MEMORY = 4  # viewpoints whose images a lookup keeps decoded from Parquet
MAX_BYTES = 2 << 30  # Arrow memory of loaded scans a lookup keeps by default


class _Rows:
    """One kind's shards of a scan as Arrow tables, with each viewpoint's row range, so a
    viewpoint's rows are turned into Python objects only when it is first observed (a replay
    visits a fraction of a scan, and a scan may be loaded for a single episode)."""

    def __init__(self, tables: list[pa.Table], records: list[ShardRecord]) -> None:
        self.tables: list[pa.Table] = []
        self.ranges: list[dict[str, tuple[int, int]]] = []
        for t in tables:
            try:
                r = _ranges(t)
            except _Unsorted:
                t = _grouped(t)
                r = _ranges(t)
            self.tables.append(t)
            self.ranges.append(r)
        self.records = records
        self.nbytes = sum(t.nbytes for t in tables)
        self._det: list[_DetectionColumns] | None = None
        self._masks: list[_MaskColumns] | None = None

    def detections(self, viewpoint: str) -> _DetectionSlices:
        """The viewpoint's detection rows of every shard, copied out of the scan's columns
        (catalogue then row order): what an observation's detections are built from."""
        if self._det is None:
            self._det = [_DetectionColumns(t) for t in self.tables]
        return _DetectionSlices(tuple(cols.slice(*r[viewpoint]) for cols, r in
                                      zip(self._det, self.ranges, strict=True)
                                      if viewpoint in r))

    def masks(self, viewpoint: str) -> tuple[_MaskSlice, ...]:
        """The viewpoint's mask rows, per shard in catalogue order, copied out."""
        if self._masks is None:
            self._masks = [_MaskColumns(t) for t in self.tables]
        return tuple(cols.slice(*r[viewpoint]) for cols, r in zip(self._masks, self.ranges,
                                                                  strict=True)
                     if viewpoint in r)

    def of(self, viewpoint: str) -> list[tuple[ShardRecord, pa.Table]]:
        """(record, rows of ``viewpoint``) of every shard, in catalogue order (empty tables
        where a shard has none)."""
        out = []
        for rec, t, r in zip(self.records, self.tables, self.ranges, strict=True):
            start, stop = r.get(viewpoint, (0, 0))
            out.append((rec, t.slice(start, stop - start)))
        return out


class _DetectionColumns:
    """A detections shard as numpy columns (labels as codes into their distinct values): a
    viewpoint's rows are sliced out (copied) and become Detections through numpy's
    ``tolist``, several times cheaper per value than Arrow's ``to_pylist``, with the same
    Python values."""

    def __init__(self, t: pa.Table) -> None:
        def np_col(name: str) -> np.ndarray:
            return t.column(name).combine_chunks().to_numpy(zero_copy_only=False)

        enc = t.column("label").combine_chunks().dictionary_encode()
        self.label = enc.indices.to_numpy(zero_copy_only=False)
        self.labels: list[str] = enc.dictionary.to_pylist()
        self.view = np_col("view")
        self.num = np.stack([np_col(c).astype(np.float32) for c in
                             ("score", "x", "y", "w", "h")], axis=1).reshape(-1, 5)

    def slice(self, start: int, stop: int) -> _DetectionSlice:
        codes = self.label[start:stop]
        used, inv = np.unique(codes, return_inverse=True)
        return _DetectionSlice(self.view[start:stop].copy(), inv.reshape(-1).astype(np.int32),
                               tuple(self.labels[i] for i in used.tolist()),
                               self.num[start:stop].copy())


class _DetectionSlice:
    """One viewpoint's rows of one detections shard, as owned copies (no view into the scan's
    columns): the labels it uses, and per row its view, label code and (score, x, y, w, h)."""

    __slots__ = ("view", "code", "labels", "num")

    def __init__(self, view: np.ndarray, code: np.ndarray, labels: tuple[str, ...],
                 num: np.ndarray) -> None:
        self.view, self.code, self.labels, self.num = view, code, labels, num

    def part(self) -> DetectionPart:
        return (self.view, self.code, self.labels, self.num)


class _DetectionSlices:
    """A viewpoint's detection rows of every shard: an observation's detections builder,
    holding that viewpoint's plain rows and nothing else (it is handed to the agent)."""

    __slots__ = ("parts",)

    def __init__(self, parts: tuple[_DetectionSlice, ...]) -> None:
        self.parts = parts

    def build(self) -> list[Detection]:
        """The detections, sorted by (view, label, best score first)."""
        return build_detections([p.part() for p in self.parts])

    def pack(self) -> tuple[str, tuple[DetectionPart, ...]]:
        return DETECTIONS_PACKED, tuple(p.part() for p in self.parts)


class _MaskColumns:
    """A masks shard as numpy columns: each list column as (offsets, flat values), so a view's
    RLE counts, boxes and scores are numpy slices turned into tuples (same values as Arrow's
    ``to_pylist``, without its per-value cost)."""

    def __init__(self, t: pa.Table) -> None:
        def np_col(name: str) -> list[Any]:
            return t.column(name).combine_chunks().to_numpy(zero_copy_only=False).tolist()

        def lists(name: str) -> tuple[list[int], np.ndarray]:
            col = t.column(name).combine_chunks()
            if col.null_count:
                raise ValueError(f"masks column {name} has nulls")
            return (col.offsets.to_numpy().tolist(),
                    col.values.to_numpy(zero_copy_only=False))

        self.view, self.height, self.width = (np_col(c) for c in ("view", "height", "width"))
        self.floor = lists("floor")
        self.door = lists("door")
        self.scores = lists("door_scores")
        col = t.column("door_boxes").combine_chunks()
        if col.null_count or col.values.null_count:
            raise ValueError("masks column door_boxes has nulls")
        self.box_offsets = col.offsets.to_numpy().tolist()
        self.box_values = col.values.values.to_numpy(zero_copy_only=False).reshape(-1, 4)

    def slice(self, start: int, stop: int) -> _MaskSlice:
        def part(offsets: list[int], values: np.ndarray) -> tuple[list[int], np.ndarray]:
            o = offsets[start:stop + 1]
            return [x - o[0] for x in o], values[o[0]:o[-1]].copy()

        return _MaskSlice(self.view[start:stop], self.height[start:stop],
                          self.width[start:stop], part(*self.floor), part(*self.door),
                          part(*self.scores), part(self.box_offsets, self.box_values))


class _MaskSlice:
    """One viewpoint's rows of one masks shard, as owned copies (offsets rebased to them)."""

    __slots__ = ("view", "height", "width", "floor", "door", "scores", "boxes")

    def __init__(self, view: list[Any], height: list[Any], width: list[Any],
                 floor: tuple[list[int], np.ndarray], door: tuple[list[int], np.ndarray],
                 scores: tuple[list[int], np.ndarray], boxes: tuple[list[int], np.ndarray]
                 ) -> None:
        self.view, self.height, self.width = view, height, width
        self.floor, self.door, self.scores, self.boxes = floor, door, scores, boxes

    def part(self) -> MaskPart:
        return (self.view, self.height, self.width, self.floor, self.door, self.scores,
                self.boxes)


def _ranges(t: pa.Table) -> dict[str, tuple[int, int]]:
    """viewpoint -> (first row, last row + 1); _Unsorted when a viewpoint's rows are not
    together (shards are written sorted by viewpoint; ``_grouped`` reorders any other)."""
    if t.num_rows == 0:
        return {}
    enc = t.column("viewpoint").combine_chunks().dictionary_encode()
    codes = enc.indices.to_numpy(zero_copy_only=False)
    names = enc.dictionary.to_pylist()
    if np.any(np.diff(codes) < 0):
        raise _Unsorted()
    cuts = np.flatnonzero(np.diff(codes)) + 1
    starts = np.concatenate([[0], cuts])
    stops = np.concatenate([cuts, [len(codes)]])
    return {names[codes[a]]: (int(a), int(b)) for a, b in zip(starts, stops, strict=True)}


class _Unsorted(Exception):
    pass


def _grouped(t: pa.Table) -> pa.Table:
    """``t`` with the rows of each viewpoint together (stable: their order kept)."""
    codes = t.column("viewpoint").combine_chunks().dictionary_encode().indices
    return t.take(pa.array(np.argsort(codes.to_numpy(zero_copy_only=False), kind="stable")))


class _ViewMasks:
    """A viewpoint's mask rows: an observation's masks builder (and their packed form, checked
    for coverage first, so that a miss is raised here, naming the repairing command)."""

    __slots__ = ("parts", "scan", "viewpoint", "fill")

    def __init__(self, parts: tuple[_MaskSlice, ...], scan: str, viewpoint: str,
                 fill: str) -> None:
        self.parts = tuple(p.part() for p in parts)
        self.scan, self.viewpoint, self.fill = scan, viewpoint, fill

    def _miss(self, covered: int) -> CacheMissError:
        return CacheMissError(f"masks cover {covered} of 36 views", scan=self.scan,
                              viewpoint=self.viewpoint, missing=MASKS, command=self.fill)

    def build(self) -> tuple[ViewMasks, ...]:
        """The 36 view masks, by view."""
        m = masks_by_view(self.parts)
        if len(m) != N_VIEWS:
            raise self._miss(len(m))
        return tuple(m[i] for i in range(N_VIEWS))

    def pack(self) -> tuple[str, tuple[MaskPart, ...]]:
        covered = mask_views(self.parts)
        if covered != N_VIEWS:
            raise self._miss(covered)
        return MASKS_PACKED, self.parts


def _read_view_images(shards: tuple[LazyShard, ...], why: str | None,
                      memory: OrderedDict[tuple[str, str], tuple[ViewImage, ...]], fill: str,
                      scan: str, viewpoint: str) -> tuple[ViewImage, ...]:
    """The 36 view images of a viewpoint from its scan's images shards (kept in ``memory``,
    the lookup's, up to IMAGE_MEMORY viewpoints); ``why``: why the scan has none."""
    key = (scan, viewpoint)
    hit = memory.get(key)
    if hit is not None:
        memory.move_to_end(key)
        return hit
    if why is not None:
        raise CacheMissError(why, scan=scan, viewpoint=viewpoint, missing=IMAGES, command=fill)
    got: dict[int, ViewImage] = {}
    for sh in shards:
        for im in schema.images_by_viewpoint(sh.read(viewpoint)).get(viewpoint, []):
            got[im.view] = im
    if len(got) != N_VIEWS:
        raise CacheMissError(f"images cover {len(got)} of 36 views", scan=scan,
                             viewpoint=viewpoint, missing=IMAGES, command=fill)
    out = tuple(got[i] for i in range(N_VIEWS))
    memory[key] = out
    while len(memory) > IMAGE_MEMORY:
        memory.popitem(last=False)
    return out


class _HeldImages:
    """An observation's image reader: the viewpoint's images already read, or the parts of the
    miss to raise (plain strings: an exception would hold its traceback's frames)."""

    __slots__ = ("images", "miss")

    def __init__(self, images: tuple[ViewImage, ...] | None,
                 miss: tuple[str, str, str | None, str, str] | None) -> None:
        self.images, self.miss = images, miss

    def __call__(self, scan: str, viewpoint: str) -> tuple[ViewImage, ...]:
        if self.images is None:
            assert self.miss is not None
            why, sc, vp, missing, command = self.miss
            raise CacheMissError(why, scan=sc, viewpoint=vp, missing=missing, command=command)
        return self.images


@dataclass
class _ScanData:
    rows: dict[str, _Rows]  # kind -> its shards, read but not converted
    labels: frozenset[str]
    unavailable: dict[str, str]
    missing: dict[str, str]
    viewpoints: set[str]
    images: list[LazyShard] | None = None
    objects_dim: list[int] | None = None  # per objects shard: its catalogued feature width

    @property
    def nbytes(self) -> int:
        return sum(r.nbytes for r in self.rows.values())

    def close(self) -> None:
        for sh in self.images or ():
            sh.close()


def shlex_quote(text: str) -> str:
    import shlex

    return shlex.quote(text)


class PerceptionCache:
    """Read-only access to a perception cache (see the module docstring).

    backend: which backend's shards to serve (default: the only one present).
    kinds: the kinds a lookup needs (default ``KINDS``: every kind but images; pass
        ``ALL_KINDS`` for images too); a missing one is a CacheMissError. The optional kinds
        (object features, summaries) are served when cached whatever the kinds; naming one
        makes it required.
    world: if given, each shard's input hash is checked against the world's files, so a cache
        computed from other world files is reported stale instead of being used.
    max_scans: loaded scans kept in memory at most (None: as many as ``max_bytes`` allows);
        the least recently used are dropped. Episodes interleave scans (real val_unseen: 941
        scan changes over 3,046 episodes), so a small fixed number reloads scans over and over.
    max_bytes: Arrow memory of the loaded scans' shards before the least recently used are
        dropped (the one in use always stays).
    """

    def __init__(self, pdir: Path, records: list[ShardRecord], backend: str | None = None,
                 kinds: Iterable[str] = KINDS, world: Any = None, max_scans: int | None = None,
                 max_bytes: int = MAX_BYTES) -> None:
        self.dir = pdir
        self.kinds = tuple(kinds)
        for k in self.kinds:
            if k not in EVERY_KIND:
                raise ValueError(f"unknown perception kind {k!r}; kinds: "
                                 f"{', '.join(EVERY_KIND)}")
        present = sorted({r.backend for r in records})
        if backend is None:
            if len(present) > 1:
                raise BackendError(f"{pdir}: holds perception from backends {present}; choose "
                                   "one (backend=...)")
            backend = present[0] if present else "sim"
        self.backend = backend
        self._records = [r for r in records if r.backend == backend]
        self._by_scan: dict[str, list[ShardRecord]] = {}
        for r in self._records:
            self._by_scan.setdefault(r.scan, []).append(r)
        self.world = world
        self.max_scans = max_scans
        self.max_bytes = max_bytes
        self._loaded: OrderedDict[str, _ScanData] = OrderedDict()
        self._obs: dict[tuple[str, str], ViewpointPerception] = {}
        self._images: OrderedDict[tuple[str, str], tuple[ViewImage, ...]] = OrderedDict()
        self._vps_of: dict[str, frozenset[str]] = {}  # shard path -> its viewpoints

    @classmethod
    def open(cls, cache_dir: str | Path | None = None, backend: str | None = None,
             kinds: Iterable[str] = KINDS, world: Any = None,
             max_scans: int | None = None, max_bytes: int = MAX_BYTES) -> PerceptionCache:
        """Open the perception cache under cache root ``cache_dir`` (``--cache-dir``;
        default ``$HARNESS_CACHE_DIR`` or ``./.harness-cache``)."""
        pdir = perception_dir(cache_dir)
        records = Catalog(pdir / CATALOG_NAME).records()
        return cls(pdir, records, backend=backend, kinds=kinds, world=world,
                   max_scans=max_scans, max_bytes=max_bytes)

    # ---- what is there ---------------------------------------------------------------------
    def scans(self) -> list[str]:
        return sorted(self._by_scan)

    def records(self, scan: str | None = None) -> list[ShardRecord]:
        return [r for r in self._records if scan is None or r.scan == scan]

    def fill_command(self, scan: str) -> str:
        """The command that fills ``scan``, naming the world when the lookup knows it (so it
        is not run on the default fixture world by mistake) and the cache root."""
        cmd = f"harness precompute --scans {scan} --backend {self.backend}"
        if self.backend == "duet-hdf5":
            cmd += " --features FILE.hdf5 [--obj-features FILE.hdf5]"
        if self.world is not None:
            cmd += f" --source {self.world.source} --root {shlex_quote(str(self.world.root))}"
        return cmd + f" --cache-dir {shlex_quote(str(self.dir.parent))}"

    def _fill(self, scan: str) -> str:
        """The fill command as what an observation holds and an agent may read: the scan
        and the backend only, never where the world or the cache lie (the world's files hold
        its labels). ``completed`` gives the user the whole command."""
        return f"harness precompute --scans {scan} --backend {self.backend}"

    def completed(self, e: CacheMissError) -> CacheMissError:
        """``e`` naming the whole fill command (``fill_command``: the world and the cache
        root), where it names the short one an observation holds; else ``e``."""
        short, whole = self._fill(e.scan), self.fill_command(e.scan)
        if e.command.startswith(whole) or not e.command.startswith(short):
            return e  # the lookup's own (it names the world and the cache), or another's
        return type(e)(e.reason, scan=e.scan, viewpoint=e.viewpoint, missing=e.missing,
                       command=whole + e.command[len(short):])

    # ---- lookup ----------------------------------------------------------------------------
    def __call__(self, scan: str, viewpoint: str) -> ViewpointPerception:
        """The environment's observer signature: (scan, viewpoint) -> perception."""
        return self.observation(scan, viewpoint)

    def observation(self, scan: str, viewpoint: str) -> ViewpointPerception:
        key = (scan, viewpoint)
        hit = self._obs.get(key)
        if hit is not None:
            return hit
        data = self._scan(scan)
        if data.missing:
            kind, why = next(iter(data.missing.items()))
            raise CacheMissError(why, scan=scan, viewpoint=viewpoint, missing=kind,
                                 command=self.fill_command(scan))
        if viewpoint not in data.viewpoints:
            raise CacheMissError(f"viewpoint is not in the cached shards of backend "
                                 f"{self.backend} (not an included viewpoint of this scan, or "
                                 "the world changed since precompute)", scan=scan,
                                 viewpoint=viewpoint, missing="viewpoint",
                                 command=self.fill_command(scan))
        rows = data.rows
        # Detections and masks become objects only when the agent reads them. Their builders
        # hold this viewpoint's rows, copied out of the scan's columns, and nothing else: an
        # observation is handed to the agent, and a builder that reached the scan's columns,
        # this lookup or its world would show it other viewpoints (and the labels).
        det = rows[DETECTIONS].detections(viewpoint) if DETECTIONS in rows else None
        detections = Deferred(det.build, pack=det.pack) if det is not None else None
        vm = (_ViewMasks(rows[MASKS].masks(viewpoint), scan, viewpoint, self._fill(scan))
              if MASKS in rows else None)
        free = None
        if FREE in rows:
            rays: dict[str, FreeRay] = {}
            for _, t in rows[FREE].of(viewpoint):
                rays.update(schema.free_by_viewpoint(t).get(viewpoint, {}))
            free = MappingProxyType(rays)
        features = None
        if FEATURES in rows:
            feats: dict[str, np.ndarray] = {}
            for _, t in rows[FEATURES].of(viewpoint):
                feats.update(schema.features_by_viewpoint(t))
            features = feats.get(viewpoint)
        objects = None
        if OBJECTS in rows:
            objs: dict[str, ObjectFeatures] = {}
            for (rec, t), dim in zip(rows[OBJECTS].of(viewpoint), data.objects_dim or [],
                                     strict=True):
                vps = [viewpoint] if viewpoint in self._shard_vps(rec) else []
                if vps or t.num_rows:
                    objs.update(schema.objects_by_viewpoint(t, vps, dim))
            objects = objs.get(viewpoint)
        obs = ViewpointPerception(
            scan=scan, viewpoint=viewpoint, backend=self.backend,
            captions=self._captions(data, scan, viewpoint),
            detections=detections,
            labels=data.labels,
            masks=Deferred(vm.build, pack=vm.pack) if vm is not None else None,
            free=free,
            features=features,
            unavailable=MappingProxyType(dict(data.unavailable)),
            images=ViewImages(scan, viewpoint, self._held_images(scan, viewpoint, data))
            if data.images is not None else None,
            object_features=objects,
            summaries=self._summaries(data, scan, viewpoint),
            proposals=self._proposals(scan, viewpoint))
        if len(self._obs) > 50_000:
            self._obs.clear()
        self._obs[key] = obs
        return obs

    def _proposals(self, scan: str, viewpoint: str) -> tuple[Proposal, ...] | None:
        """The viewpoint's object proposals (its REVERIE boxes, without names) from the
        lookup's world; None without a world."""
        if self.world is None:
            return None
        return proposals_of(self.world.scan(scan).sightings.get(viewpoint, {}))

    def _held_images(self, scan: str, viewpoint: str, data: _ScanData) -> _HeldImages:
        """The viewpoint's 36 images, read now (what the observation hands out holds them,
        never a reader of the scan's shard), or the miss to raise when they are asked for."""
        try:
            return _HeldImages(self._image_reader(scan, data)(scan, viewpoint), None)
        except CacheMissError as e:
            return _HeldImages(None, (e.reason, e.scan, e.viewpoint, e.missing, e.command))

    def _shard_vps(self, rec: ShardRecord) -> frozenset[str]:
        return self._vps_of[rec.path]

    def _captions(self, data: _ScanData, scan: str, vp: str) -> tuple[str, ...] | None:
        if CAPTIONS not in data.rows:
            return None
        caps: dict[int, str] = {}
        for _, t in data.rows[CAPTIONS].of(vp):
            caps.update(schema.captions_by_viewpoint(t).get(vp, {}))
        if len(caps) != N_VIEWS:
            raise CacheMissError(f"captions cover {len(caps)} of 36 views", scan=scan,
                                 viewpoint=vp, missing=CAPTIONS, command=self.fill_command(scan))
        return tuple(caps[i] for i in range(N_VIEWS))

    def _summaries(self, data: _ScanData, scan: str, vp: str) -> tuple[str, ...] | None:
        if SUMMARIES not in data.rows:
            return None
        got: dict[int, str] = {}
        for _, t in data.rows[SUMMARIES].of(vp):
            got.update(schema.summaries_by_viewpoint(t).get(vp, {}))
        if len(got) != N_HEADINGS:
            raise CacheMissError(f"summaries cover {len(got)} of {N_HEADINGS} heading columns",
                                 scan=scan, viewpoint=vp, missing=SUMMARIES,
                                 command=self.fill_command(scan) + " --kinds summaries")
        return tuple(got[h] for h in range(N_HEADINGS))

    def images(self, scan: str, viewpoint: str) -> tuple[ViewImage, ...]:
        """The 36 view images of a viewpoint (what an observation's ``images`` reads)."""
        if IMAGES not in self.kinds:
            raise ValueError("this lookup was opened without the images kind")
        return self._image_reader(scan, self._scan(scan))(scan, viewpoint)

    def _image_reader(self, scan: str, data: _ScanData
                      ) -> Callable[[str, str], tuple[ViewImage, ...]]:
        """What an observation's ``ViewImages`` reads through: the scan's images shards, this
        lookup's image memory and the fill command, and nothing else. It is handed to the
        agent with the observation, so it must not reach this lookup (or its world, labels
        included) by its references."""
        why = None
        if IMAGES in data.missing or IMAGES in data.unavailable or data.images is None:
            why = data.unavailable.get(IMAGES) or data.missing.get(IMAGES, "no images cached")
        return partial(_read_view_images, tuple(data.images or ()), why, self._images,
                       self._fill(scan))

    def close(self) -> None:
        """Close the images shards held open (a later lookup opens them again)."""
        while self._loaded:
            self._loaded.popitem(last=False)[1].close()
        self._images.clear()

    def _scan(self, scan: str) -> _ScanData:
        if scan in self._loaded:
            self._loaded.move_to_end(scan)
            return self._loaded[scan]
        data = self._load(scan)
        self._loaded[scan] = data
        while len(self._loaded) > 1 and (
                (self.max_scans is not None and len(self._loaded) > self.max_scans)
                or sum(d.nbytes for d in self._loaded.values()) > self.max_bytes):
            gone, old = self._loaded.popitem(last=False)
            old.close()
            # Unread observations of it would keep its rows alive through their builders.
            for key in [k for k in self._obs if k[0] == gone]:
                del self._obs[key]
        return data

    def _load(self, scan: str) -> _ScanData:
        try:
            return self._load_checked(scan)
        except CorruptShardError as e:
            # the store names the shard; the lookup knows the world and cache root, so the
            # command it gives repairs this very cache
            detail = str(e).rsplit(f"; {FIX_PREFIX}", 1)[0]
            raise CorruptShardError(f"{detail}; repair it with: {self.fill_command(scan)}"
                                    ) from None

    def _load_checked(self, scan: str) -> _ScanData:
        recs = self._by_scan.get(scan, [])
        expected = None
        if self.world is not None:
            from cache.perception.inputs import input_hash

            expected = input_hash(self.world, scan)
        data = _ScanData({}, frozenset(), {}, {}, set())
        labels: set[str] = set()
        kinds = list(self.kinds)
        # served when cached, never a miss
        optional = {k for k in OPTIONAL_KINDS if k not in kinds}
        kinds += sorted(optional)
        # images last: the only kind that holds files open, so nothing after it can fail
        for kind in sorted(kinds, key=lambda k: k == IMAGES):
            rows = [r for r in recs if r.kind == kind]
            unavailable = [r for r in rows if r.status == UNAVAILABLE]
            ok = [r for r in rows if r.status == OK]
            if unavailable and not ok:
                data.unavailable[kind] = unavailable[0].reason
                continue
            if not ok:
                if kind not in optional:
                    data.missing[kind] = f"no {kind} cached for backend {self.backend}"
                continue
            if expected is not None:
                stale = [r for r in ok if r.input_hash != expected]
                if stale:
                    if kind not in optional:
                        data.missing[kind] = (f"{kind} was computed from other world files "
                                              f"(input hash {stale[0].input_hash}, the world "
                                              f"has {expected}): stale")
                    continue
            if kind == IMAGES:
                data.images = []
                try:
                    for r in ok:
                        data.images.append(LazyShard(self.dir, r))
                except BaseException:
                    data.close()
                    raise
                for sh in data.images:
                    data.viewpoints |= set(sh.viewpoints)
                continue
            tables = [read_shard(self.dir, r) for r in ok]
            for r, t in zip(ok, tables, strict=True):
                vps = shard_viewpoints(t)
                self._vps_of[r.path] = frozenset(vps)
                data.viewpoints |= set(vps)
            if kind == DETECTIONS:
                for r in ok:
                    labels |= set(r.labels)
            if kind == OBJECTS:
                data.objects_dim = [int(json.loads(r.spec or "{}").get("params", {}).get(
                    "feature_dim", 0)) for r in ok]
            data.rows[kind] = _Rows(tables, ok)
        data.labels = frozenset(labels)
        if not recs:
            data.missing = {k: f"nothing is cached for this scan from backend {self.backend}"
                            for k in self.kinds}
        return data
