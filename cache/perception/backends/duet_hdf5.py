"""The ``duet-hdf5`` backend: VLN-DUET's released feature files, imported into the cache.

The layout is the one VLN-DUET's own readers expect (cshizhe/VLN-DUET,
``map_nav_src/utils/data.py`` ``ImageFeaturesDB`` and ``map_nav_src/reverie/data_utils.py``
``ObjectFeatureDB``; ``pretrain_src/data/dataset.py`` reads the same files):

* view features (``--features``, e.g. ``pth_vit_base_patch16_224_imagenet.hdf5``): one dataset
  per ``<scan>_<viewpoint>`` of shape (36, W), row = view index. DUET keeps the first
  ``image_feat_size`` (768) columns (its pretraining reads the columns after them as ImageNet
  class scores); here the first ``feature_dim`` columns, as float32. Every included viewpoint
  of a requested scan must have its dataset: a missing one is an error naming the viewpoint and
  the file, raised before anything is computed.
* object features (``--obj-features``, e.g.
  ``obj.avg.top3.min80_vit_base_patch16_224_imagenet.hdf5``): one dataset per
  ``<scan>_<viewpoint>`` of shape (N, W), first ``obj_feature_dim`` columns kept, in the file's
  order (DUET keeps the first ``max_objects``), with attributes ``obj_ids`` (N), ``directions``
  (N, 2: heading and elevation of the object's centre, radians) and ``sizes`` (N, 2: w, h in
  640x480 pixels; DUET's box features are h/480, w/640 and their product). A viewpoint without
  a dataset has no objects, as in DUET (``ObjectFeatureDB`` returns an empty array for it).
  A ``view_ids`` attribute, where a file has one, gives each object's view; otherwise it is the
  view nearest its direction. The stored box is the ``sizes`` box centred where the direction
  projects into that view (other attributes, e.g. ``bboxes``, which DUET's REVERIE agent does
  not read, are listed in the provenance and not used).

Everything else (captions, detections, masks, FREE, images) is recorded unavailable with the
reason. The provenance of each shard names the file, its size, sha256, dataset count and a hash
of its sorted dataset keys, the column width and dtype, and the columns kept, so a cache made
from another file (or the same file cut to another width) is stale, never mixed.
"""

from __future__ import annotations

import hashlib
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from cache.perception.backends.base import ViewpointOutput, register_backend
from cache.perception.errors import BackendError
from cache.perception.inputs import ScanContext
from cache.perception.objects import direction_box
from cache.perception.types import (
    CAPTIONS,
    DETECTIONS,
    EVERY_KIND,
    FEATURES,
    FREE,
    IMAGES,
    MASKS,
    N_VIEWS,
    OBJECTS,
    ObjectFeatures,
)

DUET_VERSION = "duet-hdf5-v1"
DUET_DIM = 768  # DUET's image_feat_size and obj_feat_size for REVERIE (run_reverie.sh)
OBJECT_ATTRS = ("obj_ids", "directions", "sizes")
_WHY = {CAPTIONS: "captions", DETECTIONS: "open-vocabulary detections",
        MASKS: "floor/door-frame masks", FREE: "FREE clearance (it needs masks)",
        IMAGES: "view images"}
NO_OBJ_FILE = ("no object features: pass --obj-features FILE.hdf5 (VLN-DUET's object feature "
               "file) with --backend duet-hdf5")


def _unavailable_reason(kind: str) -> str:
    return (f"the duet-hdf5 backend imports VLN-DUET's feature files, which hold view (and "
            f"object) features only: no {_WHY[kind]}; use --backend sim or hf for them")


@dataclass(frozen=True)
class FileFacts:
    """What identifies one HDF5 feature file: name, size, content hash, its datasets (count,
    hash of the sorted keys), their column widths and dtypes, and (object files) the attribute
    names found."""

    name: str
    bytes: int
    sha256: str
    datasets: int
    keys_sha256: str
    widths: tuple[int, ...]
    dtypes: tuple[str, ...]
    attrs: tuple[str, ...] = ()

    def spec(self) -> dict[str, Any]:
        return {"name": self.name, "bytes": self.bytes, "sha256": self.sha256,
                "datasets": self.datasets, "keys_sha256": self.keys_sha256,
                "widths": list(self.widths), "dtypes": list(self.dtypes),
                "attrs": list(self.attrs)}


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with path.open("rb") as f:
        for chunk in iter(lambda: f.read(1 << 22), b""):
            h.update(chunk)
    return h.hexdigest()


def _open(path: Path, role: str) -> Any:
    import h5py

    try:
        return h5py.File(path, "r")
    except (OSError, ValueError) as e:
        raise BackendError(f"{role} file {path}: not a readable HDF5 file ({e})") from None


def read_facts(path: Path, role: str, objects: bool = False) -> tuple[FileFacts, frozenset[str]]:
    """(facts, dataset keys) of the feature file at ``path`` (``role`` names it in errors)."""
    import h5py

    if not path.is_file():
        raise BackendError(f"{role} file {path} does not exist")
    keys: list[str] = []
    widths: set[int] = set()
    dtypes: set[str] = set()
    attrs: set[str] = set()
    with _open(path, role) as f:
        for k, ds in f.items():
            if not isinstance(ds, h5py.Dataset):
                continue
            keys.append(k)
            shape = ds.shape
            widths.add(int(shape[1]) if len(shape) == 2 else -1)
            dtypes.add(str(ds.dtype))
            if objects:
                attrs |= set(ds.attrs.keys())
    keys.sort()
    if not keys:
        raise BackendError(f"{role} file {path}: holds no datasets (VLN-DUET's files hold one "
                           "per <scan>_<viewpoint>)")
    kh = hashlib.sha256("\n".join(keys).encode()).hexdigest()
    facts = FileFacts(path.name, path.stat().st_size, _sha256(path), len(keys), kh,
                      tuple(sorted(widths)), tuple(sorted(dtypes)), tuple(sorted(attrs)))
    return facts, frozenset(keys)


def _obj_id(x: Any) -> str:
    if isinstance(x, bytes):
        return x.decode()
    if isinstance(x, np.integer | int):
        return str(int(x))
    if isinstance(x, np.floating | float) and float(x).is_integer():
        return str(int(x))
    return str(x)


@register_backend("duet-hdf5")
class DuetHdf5Backend:
    """VLN-DUET's feature files (see the module docstring). ``features``: the view-feature
    file; ``obj_features``: the object-feature file (optional); ``feature_dim`` /
    ``obj_feature_dim``: the columns kept (default 768, DUET's; the object width defaults to
    the view width)."""

    name = "duet-hdf5"

    def __init__(self, features: str, obj_features: str | None = None,
                 feature_dim: int = DUET_DIM, obj_feature_dim: int | None = None) -> None:
        for label, v in (("feature_dim", feature_dim), ("obj_feature_dim", obj_feature_dim)):
            if v is not None and (not isinstance(v, int) or v < 1):
                raise BackendError(f"duet-hdf5: {label} must be a positive integer, not {v!r}")
        self.path = Path(features).expanduser().resolve()
        self.obj_path = Path(obj_features).expanduser().resolve() if obj_features else None
        self.feature_dim = int(feature_dim)
        self.obj_feature_dim = int(obj_feature_dim or feature_dim)
        self.facts, self._keys = read_facts(self.path, "view-feature")
        self._check_width(self.facts.widths, self.feature_dim, self.path, "view-feature")
        self.obj_facts: FileFacts | None = None
        self._obj_keys: frozenset[str] = frozenset()
        if self.obj_path is not None:
            self.obj_facts, self._obj_keys = read_facts(self.obj_path, "object-feature", True)
            # an object dataset may be 1-D when empty (no objects); the rest must be wide enough
            self._check_width(tuple(w for w in self.obj_facts.widths if w >= 0),
                              self.obj_feature_dim, self.obj_path, "object-feature")
            missing = [a for a in OBJECT_ATTRS if a not in self.obj_facts.attrs]
            if missing:
                raise BackendError(f"object-feature file {self.obj_path}: no dataset has the "
                                   f"attribute(s) {missing} (VLN-DUET's object files give each "
                                   f"dataset {', '.join(OBJECT_ATTRS)})")
        self._files: dict[str, Any] = {}

    @staticmethod
    def _check_width(widths: tuple[int, ...], dim: int, path: Path, role: str) -> None:
        narrow = [w for w in widths if w < dim]
        if narrow:
            what = "not 2-D" if narrow[0] < 0 else f"{narrow[0]} columns wide"
            raise BackendError(f"{role} file {path}: some datasets are {what}; {dim} columns "
                               "were asked for (--feature-dim / --obj-feature-dim)")

    def __getstate__(self) -> dict[str, Any]:
        d = dict(self.__dict__)
        d["_files"] = {}  # each process opens the files itself
        d["_keys"] = frozenset()
        d["_obj_keys"] = frozenset()
        return d

    @property
    def device(self) -> str:
        return "cpu"

    # ---- provenance ------------------------------------------------------------------------
    def kind_spec(self, kind: str) -> dict[str, Any]:
        if kind not in EVERY_KIND:
            raise BackendError(f"unknown kind {kind!r}")
        spec: dict[str, Any] = {"backend": self.name, "kind": kind, "version": DUET_VERSION,
                                "models": {}, "thresholds": {}, "prompts": {}, "params": {}}
        if kind == FEATURES:
            spec["models"]["view_features"] = {"id": self.facts.name,
                                               "revision": "sha256:" + self.facts.sha256[:12]}
            spec["params"] = {"feature_dim": self.feature_dim, "file": self.facts.spec(),
                              "layout": "<scan>_<viewpoint> -> (36, W), first feature_dim "
                                        "columns (VLN-DUET ImageFeaturesDB)"}
        elif kind == OBJECTS and self.obj_facts is not None:
            spec["models"]["object_features"] = {
                "id": self.obj_facts.name, "revision": "sha256:" + self.obj_facts.sha256[:12]}
            spec["params"] = {"feature_dim": self.obj_feature_dim, "file": self.obj_facts.spec(),
                              "layout": "<scan>_<viewpoint> -> (N, W) + attrs obj_ids, "
                                        "directions, sizes[, view_ids]; first feature_dim "
                                        "columns (VLN-DUET ObjectFeatureDB); no dataset: no "
                                        "objects", "views": "view_ids attr, else nearest view",
                              "boxes": "sizes centred on the direction's projection"}
        return spec

    def unavailable(self, ctx: ScanContext, kind: str) -> str | None:
        if kind == FEATURES:
            keys = self._keys or self._read_keys()
            missing = [vp for vp in ctx.viewpoints if f"{ctx.scan_id}_{vp}" not in keys]
            if missing:
                more = f" and {len(missing) - 1} more of its {len(ctx.viewpoints)}" \
                    if len(missing) > 1 else ""
                raise BackendError(f"view-feature file {self.path} has no dataset "
                                   f"{ctx.scan_id}_{missing[0]}: scan {ctx.scan_id}, viewpoint "
                                   f"{missing[0]}{more} viewpoints are not in it (is it the "
                                   "file of this world's scans?)")
            return None
        if kind == OBJECTS:
            return None if self.obj_path is not None else NO_OBJ_FILE
        return _unavailable_reason(kind)

    def _read_keys(self) -> frozenset[str]:
        self._keys = frozenset(self._file("view").keys())
        return self._keys

    def prepare(self, labels: Sequence[str], names: Sequence[str],
                workdir: Path | None = None) -> None:
        return None

    def _file(self, which: str) -> Any:
        f = self._files.get(which)
        if f is None:
            path = self.path if which == "view" else self.obj_path
            assert path is not None
            f = _open(path, "view-feature" if which == "view" else "object-feature")
            self._files[which] = f
        return f

    # ---- one viewpoint ---------------------------------------------------------------------
    def perceive(self, ctx: ScanContext, viewpoint: str, kinds: frozenset[str],
                 labels: Sequence[str]) -> ViewpointOutput:
        bad = sorted(kinds - {FEATURES, OBJECTS})
        if bad:
            raise BackendError(f"duet-hdf5: cannot compute {bad} ({_unavailable_reason(bad[0])})")
        key = f"{ctx.scan_id}_{viewpoint}"
        return ViewpointOutput(
            features=self._view_features(key, ctx.scan_id, viewpoint) if FEATURES in kinds
            else None,
            objects=self._objects(key) if OBJECTS in kinds else None)

    def _view_features(self, key: str, scan: str, viewpoint: str) -> np.ndarray:
        f = self._file("view")
        if key not in f:
            raise BackendError(f"view-feature file {self.path} has no dataset {key} (scan "
                               f"{scan}, viewpoint {viewpoint})")
        ds = f[key]
        if len(ds.shape) != 2 or ds.shape[0] != N_VIEWS or ds.shape[1] < self.feature_dim:
            raise BackendError(f"view-feature file {self.path}, dataset {key}: shape "
                               f"{tuple(ds.shape)}, expected (36, >= {self.feature_dim})")
        arr = np.asarray(ds[:, :self.feature_dim], dtype=np.float32)
        if not np.isfinite(arr).all():
            raise BackendError(f"view-feature file {self.path}, dataset {key}: non-finite "
                               "values")
        return arr

    def _objects(self, key: str) -> ObjectFeatures:
        d = self.obj_feature_dim
        f = self._file("objects")
        where = f"object-feature file {self.obj_path}, dataset {key}"
        if key not in f:
            return ObjectFeatures.make([], np.zeros((0, d)), np.zeros(0), np.zeros((0, 4)),
                                       np.zeros((0, 2)), dim=d)
        ds = f[key]
        n = int(ds.shape[0]) if len(ds.shape) >= 1 else 0
        if n == 0:
            return ObjectFeatures.make([], np.zeros((0, d)), np.zeros(0), np.zeros((0, 4)),
                                       np.zeros((0, 2)), dim=d)
        if len(ds.shape) != 2 or ds.shape[1] < d:
            raise BackendError(f"{where}: shape {tuple(ds.shape)}, expected (N, >= {d})")
        feats = np.asarray(ds[:, :d], dtype=np.float32)
        attrs = {k: np.asarray(ds.attrs[k]) for k in ds.attrs}
        for a in OBJECT_ATTRS:
            if a not in attrs:
                raise BackendError(f"{where}: no attribute {a!r} (VLN-DUET's object datasets "
                                   f"carry {', '.join(OBJECT_ATTRS)})")
        ids = [_obj_id(x) for x in attrs["obj_ids"].reshape(-1)]
        dirs = attrs["directions"].astype(np.float64).reshape(-1, 2) \
            if attrs["directions"].size == 2 * n else None
        sizes = attrs["sizes"].astype(np.float64).reshape(-1, 2) \
            if attrs["sizes"].size == 2 * n else None
        if len(ids) != n or dirs is None or sizes is None:
            raise BackendError(f"{where}: {n} objects but obj_ids/directions/sizes of shapes "
                               f"{attrs['obj_ids'].shape}/{attrs['directions'].shape}/"
                               f"{attrs['sizes'].shape}")
        view_ids = attrs.get("view_ids")
        if view_ids is not None and view_ids.size != n:
            raise BackendError(f"{where}: {n} objects but {view_ids.size} view_ids")
        if not (np.isfinite(feats).all() and np.isfinite(dirs).all()
                and np.isfinite(sizes).all()):
            raise BackendError(f"{where}: non-finite values")
        views = np.zeros(n, dtype=np.int64)
        boxes = np.zeros((n, 4), dtype=np.float64)
        for i in range(n):
            given = None if view_ids is None else int(view_ids.reshape(-1)[i])
            if given is not None and not 0 <= given < N_VIEWS:
                raise BackendError(f"{where}: view id {given} outside 0..35")
            views[i], boxes[i] = direction_box(dirs[i], sizes[i], given)
        return ObjectFeatures.make(ids, feats, views, boxes, dirs)
