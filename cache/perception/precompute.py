"""Resumable, sharded precompute of the perception cache.

Work is one task per scan. For each requested kind the parent decides, from the catalogue and
the files, what is already there and valid (same spec hash, same world input hash, file size
and sha256 as catalogued); only the rest is computed. Detections are kept per label set: a
grown vocabulary computes a new part for the new labels only. FREE is computed from the masks
(fresh, or read back from a valid masks shard); asking for FREE computes missing masks too.
Images whose source is not given this time (real scans without ``--images``) are recorded
unavailable only where no valid images shard exists: one computed earlier is kept.
Summaries (``summaries``: an LLM's sentence per heading column, ``cache.perception.summaries``)
are made after the scan tasks, in this process, from each scan's catalogued captions (asking
for them computes missing captions too); a summaries shard made from other captions than
those catalogued is removed, asked for or not.

A task renders/perceives each included viewpoint of its scan, then writes its shards (temporary
file, fsync, rename) and hands their hashes to the parent, which alone writes the catalogue,
in one transaction per scan. ``workers`` > 1 runs tasks in that many spawned processes, and an
``engine`` (``harness.engine``: local processes or Ray tasks) wherever it says. Killing
the run at any moment (SIGKILL included) loses at most the tasks in flight: a rerun skips what
is catalogued and valid and recomputes the rest, and because every shard's bytes are a pure
function of its inputs, the result is identical to an uninterrupted run.
"""

from __future__ import annotations

import datetime as _dt
import fcntl
import os
import shutil
import time
import uuid
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from cache.perception import schema
from cache.perception.backends.base import PerceptionBackend, make_backend
from cache.perception.errors import (
    BackendError,
    CorruptShardError,
    PerceptionError,
    PrecomputeLockedError,
)
from cache.perception.free import FreeConfig, free_rays
from cache.perception.inputs import ScanContext, input_hash, open_context
from cache.perception.store import (
    ALL_PART,
    CATALOG_NAME,
    DATA_DIR,
    LOCK_NAME,
    OK,
    TMP_MARK,
    UNAVAILABLE,
    Catalog,
    ShardRecord,
    WrittenShard,
    code_version,
    labels_part,
    perception_dir,
    read_shard,
    shard_viewpoints,
    spec_hash,
    verify_file,
    write_shard,
)
from cache.perception.summaries import (
    SummaryLLM,
    captions_of,
    summarise_shard,
    summary_spec,
)
from cache.perception.types import (
    ALL_KINDS,
    CAPTIONS,
    DETECTIONS,
    EVERY_KIND,
    FEATURES,
    FREE,
    IMAGES,
    MASKS,
    N_VIEWS,
    OBJECTS,
    SUMMARIES,
    Detection,
    FreeRay,
    ObjectFeatures,
    ViewImage,
    ViewMasks,
)
from cache.perception.vocab import canonical_labels, world_vocabulary
from harness.core.canonical import canonical_json
from harness.engine import EngineConfig, Job, Shard, local_threads, run_shards, thread_env
from harness.world import World

MODEL_KINDS = (CAPTIONS, DETECTIONS, MASKS, FEATURES, IMAGES, OBJECTS)  # what perceive makes


@dataclass(frozen=True)
class PrecomputeConfig:
    """What ``harness precompute`` does.

    backend/options: registry name and factory options of the backend.
    kinds: kinds to fill (default: the six of ``ALL_KINDS``; FREE pulls in MASKS, summaries
    pull in CAPTIONS; ``objects`` and ``summaries`` only when named). scans/split: which scans
    (default: all scans of the world; ``split``: the scans of that split's episodes; both: their
    intersection).
    labels: labels added to the world vocabulary. vocabulary: replaces the world vocabulary.
    workers: local processes (1: in this process). free: FREE settings. progress: tqdm bar.
    engine: where the scan tasks run (``harness.engine``; None: ``workers`` local processes).
    summary_llm: the LLM that writes the summaries kind (the deterministic mock by default).
    """

    backend: str = "sim"
    options: Mapping[str, Any] = field(default_factory=dict)
    kinds: tuple[str, ...] = ALL_KINDS
    scans: tuple[str, ...] | None = None
    split: str | None = None
    labels: tuple[str, ...] = ()
    vocabulary: tuple[str, ...] | None = None
    workers: int = 1
    free: FreeConfig = FreeConfig()
    progress: bool = True
    engine: EngineConfig | None = None
    summary_llm: SummaryLLM = SummaryLLM()


@dataclass(frozen=True)
class PrecomputeReport:
    """What a precompute did. computed/skipped/unavailable: shard counts; views: views
    perceived; seconds: wall time; views_per_s: views / compute seconds; llm_calls/llm_hits:
    the summaries' LLM calls, and how many of them the LLM cache answered."""

    run_id: str
    backend: str
    scans: int
    computed: int
    skipped: int
    unavailable: int
    stale_removed: int
    views: int
    seconds: float
    compute_seconds: float
    llm_calls: int = 0
    llm_hits: int = 0

    @property
    def views_per_s(self) -> float:
        return self.views / self.compute_seconds if self.compute_seconds else 0.0


@dataclass(frozen=True)
class ScanTask:
    """One scan's work. kinds: kinds to compute; labels: detection labels to compute;
    masks_record: the valid masks shard to read when FREE is computed without new masks."""

    scan: str
    kinds: tuple[str, ...]
    labels: tuple[str, ...]
    masks_record: ShardRecord | None
    specs: Mapping[str, str]  # kind -> spec hash
    n_viewpoints: int


@dataclass(frozen=True)
class ScanResult:
    scan: str
    written: tuple[WrittenShard, ...]
    viewpoints: int
    views: int
    seconds: float
    device: str


# ---- specs ---------------------------------------------------------------------------------

def kind_specs(backend: PerceptionBackend, free: FreeConfig) -> dict[str, dict[str, Any]]:
    specs = {k: backend.kind_spec(k) for k in MODEL_KINDS}
    specs[FREE] = {"backend": backend.name, "kind": FREE, "models": {}, "thresholds": {},
                   "prompts": {}, "params": free.spec(), "masks_spec": spec_hash(specs[MASKS])}
    return specs


def _record(spec: dict[str, Any], **kw: Any) -> ShardRecord:
    return ShardRecord(spec_hash=spec_hash(spec), spec=canonical_json(spec),
                       models=canonical_json(spec.get("models", {})),
                       thresholds=canonical_json(spec.get("thresholds", {})),
                       prompts=canonical_json(spec.get("prompts", {})),
                       code_version=code_version(), **kw)


# ---- the worker side -------------------------------------------------------------------------

def _setup_worker(backend: PerceptionBackend, root: str, source: str, pdir: str,
                  free: FreeConfig, threads: int | None) -> dict[str, Any]:
    """A worker process's state for ``harness.engine`` (once per process)."""
    if threads:
        try:
            import torch

            torch.set_num_threads(threads)
        except ImportError:
            pass
    return dict(backend=backend, world=World(root, source), pdir=Path(pdir), free=free)


def _worker_run(state: dict[str, Any], task: ScanTask, report: Callable[[int], None]
                ) -> ScanResult:
    return run_scan_task(state["backend"], state["world"], state["pdir"], state["free"],
                         task, report)


def _masks_arrays(masks: Sequence[ViewMasks]) -> tuple[list[np.ndarray], list[Any]]:
    return [m.floor_mask() for m in masks], [m.door_boxes for m in masks]


def run_scan_task(backend: PerceptionBackend, world: World, pdir: Path, free: FreeConfig,
                  task: ScanTask, progress: Callable[[int], None] | None = None) -> ScanResult:
    """Compute and write one scan's shards (no catalogue access)."""
    t0 = time.perf_counter()
    width = int(getattr(backend, "width", 64))
    height = int(getattr(backend, "height", 48))
    ctx = open_context(world, task.scan, width, height)
    kinds = set(task.kinds)
    model_kinds = frozenset(k for k in kinds if k in MODEL_KINDS)
    cached_masks: dict[str, dict[int, ViewMasks]] = {}
    if FREE in kinds and MASKS not in kinds:
        if task.masks_record is None:
            raise PerceptionError(f"scan {task.scan}: FREE needs masks and none are cached")
        cached_masks = schema.masks_by_viewpoint(read_shard(pdir, task.masks_record))
    caps: list[tuple[str, int, str]] = []
    dets: list[tuple[str, Detection]] = []
    masks: list[tuple[str, ViewMasks]] = []
    frees: list[tuple[str, str, FreeRay]] = []
    feats: list[tuple[str, int, np.ndarray]] = []
    imgs: list[tuple[str, ViewImage]] = []
    objs: list[tuple[str, ObjectFeatures]] = []
    for vp in ctx.viewpoints:
        out = backend.perceive(ctx, vp, model_kinds, task.labels) if model_kinds else None
        if out is not None:
            if CAPTIONS in kinds:
                _check_len(out.captions, task.scan, vp, CAPTIONS)
                caps += [(vp, v, c) for v, c in enumerate(out.captions or [])]
            if DETECTIONS in kinds:
                dets += [(vp, d) for d in (out.detections or [])]
            if MASKS in kinds:
                _check_len(out.masks, task.scan, vp, MASKS)
                masks += [(vp, m) for m in (out.masks or [])]
            if FEATURES in kinds:
                _check_len(out.features, task.scan, vp, FEATURES)
                assert out.features is not None
                feats += [(vp, v, out.features[v]) for v in range(N_VIEWS)]
            if IMAGES in kinds:
                _check_len(out.images, task.scan, vp, IMAGES)
                assert out.images is not None
                if [im.view for im in out.images] != list(range(N_VIEWS)):
                    raise BackendError(f"scan {task.scan}, viewpoint {vp}: the backend's images "
                                       "are not views 0..35 in order")
                imgs += [(vp, im) for im in out.images]
            if OBJECTS in kinds:
                if out.objects is None:
                    raise BackendError(f"scan {task.scan}, viewpoint {vp}: the backend returned "
                                       "no object features")
                if len(out.objects) and not (out.objects.views.min() >= 0
                                             and out.objects.views.max() < N_VIEWS):
                    raise BackendError(f"scan {task.scan}, viewpoint {vp}: object view indices "
                                       "outside 0..35")
                objs.append((vp, out.objects))
        if FREE in kinds:
            if MASKS in kinds:
                assert out is not None and out.masks is not None
                vm = list(out.masks)
            else:
                got = cached_masks.get(vp, {})
                if len(got) != N_VIEWS:
                    raise CorruptShardError(f"scan {task.scan}, viewpoint {vp}: the cached masks "
                                            f"cover {len(got)} of 36 views")
                vm = [got[i] for i in range(N_VIEWS)]
            frees += _free_for(ctx, vp, vm, free)
        if progress is not None:
            progress(N_VIEWS)
    vps = ctx.viewpoints
    written: list[WrittenShard] = []
    b = backend.name
    if CAPTIONS in kinds:
        written.append(write_shard(pdir, b, CAPTIONS, task.scan, ALL_PART,
                                   schema.captions_table(caps), task.specs[CAPTIONS],
                                   viewpoints=vps))
    if DETECTIONS in kinds:
        written.append(write_shard(pdir, b, DETECTIONS, task.scan, labels_part(task.labels),
                                   schema.detections_table(dets), task.specs[DETECTIONS],
                                   labels=task.labels, viewpoints=vps))
    if MASKS in kinds:
        written.append(write_shard(pdir, b, MASKS, task.scan, ALL_PART,
                                   schema.masks_table(masks), task.specs[MASKS], viewpoints=vps))
    if FREE in kinds:
        written.append(write_shard(pdir, b, FREE, task.scan, ALL_PART, schema.free_table(frees),
                                   task.specs[FREE], viewpoints=vps))
    if FEATURES in kinds:
        written.append(write_shard(pdir, b, FEATURES, task.scan, ALL_PART,
                                   schema.features_table(feats), task.specs[FEATURES],
                                   viewpoints=vps))
    if IMAGES in kinds:
        written.append(write_shard(pdir, b, IMAGES, task.scan, ALL_PART,
                                   schema.images_table(imgs), task.specs[IMAGES],
                                   viewpoints=vps))
    if OBJECTS in kinds:
        written.append(write_shard(pdir, b, OBJECTS, task.scan, ALL_PART,
                                   schema.objects_table(objs), task.specs[OBJECTS],
                                   viewpoints=vps))
    views = len(vps) * N_VIEWS if model_kinds else 0
    return ScanResult(task.scan, tuple(written), len(vps), views,
                      time.perf_counter() - t0, backend.device)


def _check_len(x: Any, scan: str, vp: str, kind: str) -> None:
    if x is None or len(x) != N_VIEWS:
        raise BackendError(f"scan {scan}, viewpoint {vp}: the backend returned "
                           f"{0 if x is None else len(x)} {kind} entries, expected 36")


def _free_for(ctx: ScanContext, vp: str, vm: Sequence[ViewMasks], cfg: FreeConfig
              ) -> list[tuple[str, str, FreeRay]]:
    from fixtures.render import CameraModel

    nbs = ctx.neighbours(vp)
    if not nbs:
        return []
    pos = ctx.scan.viewpoints[vp].position
    cams = [CameraModel.for_view(pos, m.view, m.width, m.height) for m in vm]
    floors, boxes = _masks_arrays(vm)
    rays = free_rays(ctx.floor_point(vp), [ctx.floor_point(n) for n in nbs], cams, floors,
                     boxes, cfg)
    return [(vp, n, r) for n, r in zip(nbs, rays, strict=True)]


# ---- the parent side -------------------------------------------------------------------------

def select_scans(world: World, scans: Sequence[str] | None, split: str | None) -> list[str]:
    from cache.perception.errors import PerceptionError as _PE

    chosen = list(world.scan_ids)
    if split is not None:
        in_split = {e.scan for e in world.episodes(split)}
        chosen = [s for s in chosen if s in in_split]
    if scans:
        unknown = sorted(set(scans) - set(world.scan_ids))
        if unknown:
            raise _PE(f"unknown scan(s) {', '.join(unknown)} in world {world.root}")
        chosen = [s for s in chosen if s in set(scans)]
    return sorted(chosen)


class _Lock:
    def __init__(self, path: Path) -> None:
        self.path = path
        self.fd: int | None = None

    def __enter__(self) -> _Lock:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = ""
            try:
                holder = os.pread(fd, 64, 0).decode(errors="replace").strip()
            except OSError:
                pass
            os.close(fd)
            raise PrecomputeLockedError(f"{self.path}: another precompute is running on this "
                                        f"cache{f' (pid {holder})' if holder else ''}") from None
        os.ftruncate(fd, 0)
        os.pwrite(fd, str(os.getpid()).encode(), 0)
        self.fd = fd
        return self

    def __exit__(self, *exc: object) -> None:
        if self.fd is not None:
            fcntl.flock(self.fd, fcntl.LOCK_UN)
            os.close(self.fd)
            self.fd = None


def _clean_tmp(pdir: Path) -> None:
    d = pdir / DATA_DIR
    if d.is_dir():
        for p in d.rglob(f"*{TMP_MARK}*"):
            try:
                p.unlink()
            except OSError:
                pass


def plan_scan(backend: PerceptionBackend, world: World, pdir: Path, scan: str,
              kinds: Sequence[str], vocab: Sequence[str], specs: Mapping[str, dict[str, Any]],
              records: Sequence[ShardRecord], in_hash: str
              ) -> tuple[ScanTask | None, list[ShardRecord], list[ShardRecord], int]:
    """(task or None, unavailable rows to write, stale rows to delete, valid shards kept)."""
    ctx = ScanContext(world, world.scan(scan))
    want = set(kinds)
    if FREE in want:
        want.add(MASKS)  # FREE needs masks: valid ones are reused, missing ones computed
    if SUMMARIES in want:
        want.add(CAPTIONS)  # likewise summaries and captions
    unavailable: list[ShardRecord] = []
    stale: list[ShardRecord] = []
    todo: list[str] = []
    labels: tuple[str, ...] = ()
    masks_record: ShardRecord | None = None
    kept = 0
    for kind in EVERY_KIND:
        if kind not in want or kind == SUMMARIES:  # summaries: after the tasks (_summaries)
            continue
        sh = spec_hash(specs[kind])
        rows = [r for r in records if r.kind == kind]
        why = backend.unavailable(ctx, kind)
        if why is not None and kind == IMAGES:
            # no image source this time: images computed from one earlier stay (they cannot be
            # recomputed now, and nothing says they are wrong); else record the reason
            made = [r for r in rows if r.status == OK and r.input_hash == in_hash
                    and verify_file(pdir, r) is None]
            if made:
                stale += [r for r in rows if r not in made]
                kept += len(made)
                continue
        if why is not None:
            cur = [r for r in rows if r.status == UNAVAILABLE and r.spec_hash == sh
                   and r.input_hash == in_hash and r.reason == why]
            if not cur:
                stale += rows
                unavailable.append(_record(specs[kind], backend=backend.name, kind=kind,
                                           scan=scan, part=ALL_PART, status=UNAVAILABLE,
                                           reason=why, input_hash=in_hash))
            else:
                kept += 1
            continue
        valid = []
        for r in rows:
            if (r.status == OK and r.spec_hash == sh and r.input_hash == in_hash
                    and verify_file(pdir, r) is None):
                valid.append(r)
            else:
                stale.append(r)
        kept += len(valid)
        if kind == DETECTIONS:
            covered = set().union(*[set(r.labels) for r in valid]) if valid else set()
            need = tuple(sorted(set(vocab) - covered))
            if need:
                labels = need
                todo.append(kind)
        elif not valid:
            todo.append(kind)
        elif kind == MASKS:
            masks_record = valid[0]
    if FREE in todo and MASKS not in todo and masks_record is None:
        todo.append(MASKS)
    task = None
    if todo:
        task = ScanTask(scan, tuple(k for k in EVERY_KIND if k in todo), labels,
                        masks_record if MASKS not in todo else None,
                        {k: spec_hash(v) for k, v in specs.items()},
                        len(ctx.viewpoints))
    return task, unavailable, stale, kept


def precompute(world: World, cache_dir: str | Path | None = None,
               config: PrecomputeConfig = PrecomputeConfig(),
               backend: PerceptionBackend | None = None) -> PrecomputeReport:
    """Fill the perception cache under cache root ``cache_dir`` (see the module docstring)."""
    for k in config.kinds:
        if k not in EVERY_KIND:
            raise PerceptionError(f"unknown kind {k!r}; kinds: {', '.join(EVERY_KIND)}")
    if config.workers < 1:
        raise PerceptionError("workers must be >= 1")
    backend = backend or make_backend(config.backend, **dict(config.options))
    pdir = perception_dir(cache_dir)
    started = _dt.datetime.now(_dt.UTC)
    t_wall = time.perf_counter()
    run_id = started.strftime("%Y%m%dT%H%M%S") + "-" + uuid.uuid4().hex[:6]
    with _Lock(pdir / LOCK_NAME):
        _clean_tmp(pdir)
        catalog = Catalog(pdir / CATALOG_NAME)
        scans = select_scans(world, config.scans, config.split)
        if config.vocabulary is not None:
            vocab = canonical_labels(config.vocabulary)
        else:
            vocab = world_vocabulary(world, extra=config.labels)
        names = sorted({n for s in scans for n in world.scan(s).object_names().values()})
        specs = kind_specs(backend, config.free)
        existing = catalog.records(backend=backend.name)
        tasks: list[ScanTask] = []
        computed = skipped = unavailable_n = stale_n = 0
        for s in scans:
            recs = [r for r in existing if r.scan == s]
            task, unav, stale, kept = plan_scan(backend, world, pdir, s, config.kinds, vocab,
                                                specs, recs, input_hash(world, s))
            skipped += kept
            if unav or stale:
                # invalid rows go first (catalogue, then files): nothing stale is ever served
                catalog.apply(upserts=unav, deletes=[(r.backend, r.kind, r.scan, r.part)
                                                     for r in stale])
                _remove_files(pdir, stale)
            stale_n += len(stale)
            unavailable_n += len(unav)
            if task is not None:
                tasks.append(task)
        if any(DETECTIONS in t.kinds for t in tasks):
            backend.prepare(vocab, names, pdir)
        elif any(k in t.kinds for t in tasks for k in (CAPTIONS, FEATURES, OBJECTS)):
            backend.prepare([], names, pdir)
        total = sum(t.n_viewpoints * N_VIEWS for t in tasks)
        bar = tqdm(total=total, unit="view", desc=f"precompute {backend.name}",
                   disable=not config.progress or not tasks, dynamic_ncols=True)
        compute_s = 0.0
        views = 0
        try:
            for res in _run(tasks, backend, world, pdir, config, bar):
                task = next(t for t in tasks if t.scan == res.scan)
                in_hash = input_hash(world, res.scan)
                ups = []
                for w in res.written:
                    ups.append(_record(specs[w.kind], backend=w.backend, kind=w.kind,
                                       scan=w.scan, part=w.part, status=OK, path=w.path,
                                       labels=w.labels, input_hash=in_hash, rows=w.rows,
                                       bytes=w.bytes, sha256=w.sha256, viewpoints=res.viewpoints,
                                       views=res.viewpoints * N_VIEWS, seconds=res.seconds,
                                       device=res.device))
                catalog.apply(upserts=ups, timing=[(run_id, backend.name, res.scan,
                                                    ",".join(task.kinds), res.viewpoints,
                                                    res.views, res.seconds, res.device)])
                computed += len(res.written)
                compute_s += res.seconds
                views += res.views
        finally:
            bar.close()
        sums = _summaries(world, pdir, catalog, backend, scans, config, cache_dir)
        computed += sums.computed
        skipped += sums.kept
        unavailable_n += sums.unavailable
        stale_n += sums.stale
        wall = time.perf_counter() - t_wall
        catalog.record_run(run_id, backend.name, len(scans), views, compute_s, wall,
                           config.workers, backend.device, started.strftime("%Y-%m-%d %H:%M:%S"),
                           _dt.datetime.now(_dt.UTC).strftime("%Y-%m-%d %H:%M:%S"),
                           {"kinds": list(config.kinds), "scans": scans,
                            "split": config.split, "vocabulary": len(vocab),
                            **({"images": str(config.options["images"])}
                               if config.options.get("images") else {})})
    return PrecomputeReport(run_id, backend.name, len(scans), computed, skipped, unavailable_n,
                            stale_n, views, wall, compute_s, sums.calls, sums.hits)


@dataclass
class _SummaryCounts:
    computed: int = 0
    kept: int = 0
    unavailable: int = 0
    stale: int = 0
    calls: int = 0
    hits: int = 0


def _summaries(world: World, pdir: Path, catalog: Catalog, backend: PerceptionBackend,
               scans: Sequence[str], config: PrecomputeConfig,
               cache_dir: str | Path | None) -> _SummaryCounts:
    """The summaries phase (the module docstring): per scan, from its catalogued captions."""
    want = SUMMARIES in config.kinds
    counts = _SummaryCounts()
    llm: Any = None
    rows = catalog.records(backend=backend.name)
    try:
        for scan in scans:
            recs = [r for r in rows if r.scan == scan]
            have = [r for r in recs if r.kind == SUMMARIES]
            if not want and not have:
                continue
            in_hash = input_hash(world, scan)
            caps = [r for r in recs if r.kind == CAPTIONS and r.input_hash == in_hash]
            ok = [r for r in caps if r.status == OK]
            source = ({"spec_hash": ok[0].spec_hash, "sha256": ok[0].sha256}
                      if len(ok) == 1 else None)
            if not want:
                # made from captions that are no longer those catalogued: stale
                gone = [r for r in have if r.status != OK or r.input_hash != in_hash
                        or source is None or captions_of(r.spec) != source]
                _drop(catalog, pdir, gone)
                counts.stale += len(gone)
                continue
            if source is None:
                why = next((r.reason for r in caps if r.status == UNAVAILABLE), None)
                if why is None:
                    raise PerceptionError(f"scan {scan}: summaries need the captions, and "
                                          f"{len(ok)} captions shards are catalogued")
                spec = summary_spec(backend.name, None, config.summary_llm, None)
                reason = f"made from the captions, which are unavailable: {why}"
                cur = [r for r in have if r.status == UNAVAILABLE and r.reason == reason
                       and r.spec_hash == spec_hash(spec) and r.input_hash == in_hash]
                if cur:
                    counts.kept += 1
                    continue
                _drop(catalog, pdir, have)
                counts.stale += len(have)
                catalog.apply(upserts=[_record(spec, backend=backend.name, kind=SUMMARIES,
                                               scan=scan, part=ALL_PART, status=UNAVAILABLE,
                                               reason=reason, input_hash=in_hash)])
                counts.unavailable += 1
                continue
            if llm is None:
                from cache.llm.cache import open_llm

                s = config.summary_llm
                llm = open_llm(s.backend, s.model, s.cache_mode, cache_dir)
            spec = summary_spec(backend.name, llm, config.summary_llm, source)
            sh = spec_hash(spec)
            valid = [r for r in have if r.status == OK and r.spec_hash == sh
                     and r.input_hash == in_hash and verify_file(pdir, r) is None]
            if valid:
                counts.kept += len(valid)
                gone = [r for r in have if r not in valid]
                _drop(catalog, pdir, gone)
                counts.stale += len(gone)
                continue
            _drop(catalog, pdir, have)  # invalid rows first: nothing stale is ever served
            counts.stale += len(have)
            counts.computed += 1
            _summarise_scan(pdir, catalog, backend, scan, ok[0], llm, config, spec, in_hash,
                            counts)
    finally:
        if llm is not None:
            llm.close()
    return counts


def _summarise_scan(pdir: Path, catalog: Catalog, backend: PerceptionBackend, scan: str,
                    captions: ShardRecord, llm: Any, config: PrecomputeConfig,
                    spec: dict[str, Any], in_hash: str, counts: _SummaryCounts) -> None:
    t0 = time.perf_counter()
    table = read_shard(pdir, captions)
    vps = shard_viewpoints(table)
    rows, calls, hits = summarise_shard(llm, config.summary_llm,
                                        schema.captions_by_viewpoint(table), vps, scan)
    counts.calls += calls
    counts.hits += hits
    w = write_shard(pdir, backend.name, SUMMARIES, scan, ALL_PART,
                    schema.summaries_table(rows), spec_hash(spec), viewpoints=vps)
    catalog.apply(upserts=[_record(spec, backend=w.backend, kind=w.kind, scan=w.scan,
                                   part=w.part, status=OK, path=w.path, input_hash=in_hash,
                                   rows=w.rows, bytes=w.bytes, sha256=w.sha256,
                                   viewpoints=len(vps), views=len(vps) * N_VIEWS,
                                   seconds=time.perf_counter() - t0,
                                   device=f"llm {llm.name}/{llm.model}")])


def _drop(catalog: Catalog, pdir: Path, rows: Sequence[ShardRecord]) -> None:
    """Remove catalogue rows, then their files."""
    if rows:
        catalog.apply(deletes=[(r.backend, r.kind, r.scan, r.part) for r in rows])
        _remove_files(pdir, rows)


def _remove_files(pdir: Path, rows: Sequence[ShardRecord]) -> None:
    for r in rows:
        if r.path:
            p = pdir / r.path
            try:
                if p.is_dir() and not p.is_symlink():  # something else at a shard's name
                    shutil.rmtree(p)
                else:
                    p.unlink()
            except FileNotFoundError:
                pass


def _run(tasks: list[ScanTask], backend: PerceptionBackend, world: World, pdir: Path,
         config: PrecomputeConfig, bar: Any) -> Any:
    if not tasks:
        return
    eng = config.engine or EngineConfig(workers=config.workers)
    if eng.in_process or (eng.name == "local" and len(tasks) == 1):
        for t in tasks:  # here, with the backend as prepared
            yield run_scan_task(backend, world, pdir, config.free, t, bar.update)
        return
    # big scans first, so the last shards to finish are small ones
    order = sorted(tasks, key=lambda t: -t.n_viewpoints)
    # local: the cores split between the workers; ray: a task's one CPU (Ray sets the rest)
    threads = local_threads(eng, len(tasks))
    job = Job(_setup_worker, (backend, str(world.root), world.source, str(pdir), config.free,
                              threads), _worker_run, env=thread_env(threads))
    shards = [Shard(f"scan {t.scan}", t, t.n_viewpoints * N_VIEWS) for t in order]
    # locally this process is one of the workers, on the backend as prepared (harness.engine)
    here = dict(backend=backend, world=world, pdir=pdir, free=config.free)
    kw: dict[str, Any] = {"here": here} if eng.name == "local" else {}
    for _, res in run_shards(job, shards, eng, bar.update, "precompute", **kw):
        yield res
