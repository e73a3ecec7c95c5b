"""``harness precompute --backend duet-hdf5``: VLN-DUET's released feature files imported into the
cache. The files here are small ones written in DUET's exact layout (``ImageFeaturesDB``: one
(36, W) dataset per ``<scan>_<viewpoint>``, the first 768 columns read; ``ObjectFeatureDB``: one
(N, W) dataset per ``<scan>_<viewpoint>`` with attributes ``obj_ids``, ``directions``, ``sizes``,
a viewpoint without a dataset having no objects)."""

from __future__ import annotations

import hashlib
import json
import shutil

import h5py
import numpy as np
import pytest
from click.testing import CliRunner
from test_perception_support import fixture_world, smallest_scans

from cache.perception import (
    ALL_KINDS,
    BackendError,
    PerceptionCache,
    PrecomputeConfig,
    UnavailableError,
    cache_info,
    format_info,
    precompute,
)
from cache.perception.backends.duet_hdf5 import NO_OBJ_FILE
from cache.perception.objects import box_direction
from cache.perception.store import CATALOG_NAME, Catalog, perception_dir
from cache.perception.types import FEATURES, OBJECTS
from harness.cli.perception import precompute_command


def write_view_file(path, world, scans, width=1768, dtype="float32", skip=(), seed=0):  # type: ignore[no-untyped-def]
    """DUET's view-feature file: (36, width) per <scan>_<viewpoint> (ViT features, then
    ImageNet logits, as the released file holds them)."""
    rng = np.random.default_rng(seed)
    out = {}
    with h5py.File(path, "w") as f:
        for scan in scans:
            for vp in sorted(world.scan(scan).graph.nodes):
                key = f"{scan}_{vp}"
                arr = rng.standard_normal((36, width)).astype(dtype)
                out[key] = arr
                if vp not in skip:
                    f.create_dataset(key, data=arr)
    return out


def write_object_file(path, world, scans, width=1768, ids="int", view_ids=False, seed=1):  # type: ignore[no-untyped-def]
    """DUET's object-feature file: (N, width) per <scan>_<viewpoint> that sees objects, with
    obj_ids, directions (heading, elevation) and sizes (w, h) attributes; every third viewpoint
    has no dataset (no objects)."""
    rng = np.random.default_rng(seed)
    out = {}
    with h5py.File(path, "w") as f:
        for scan in scans:
            for i, vp in enumerate(sorted(world.scan(scan).graph.nodes)):
                if i % 3 == 2:
                    continue
                n = 1 + i % 4
                key = f"{scan}_{vp}"
                fts = rng.standard_normal((n, width)).astype("float32")
                views = rng.integers(0, 36, n)
                dirs = np.stack([(views % 12) * np.pi / 6 + rng.uniform(-0.2, 0.2, n),
                                 (views // 12 - 1) * np.pi / 6 + rng.uniform(-0.2, 0.2, n)], 1)
                sizes = rng.integers(20, 200, (n, 2))
                oids = [100 + 7 * i + k for k in range(n)]
                ds = f.create_dataset(key, data=fts)
                ds.attrs["directions"] = dirs
                ds.attrs["sizes"] = sizes
                ds.attrs["obj_ids"] = (np.array(oids, dtype=np.int64) if ids == "int"
                                       else np.array([str(o).encode() for o in oids]))
                if view_ids:
                    ds.attrs["view_ids"] = views
                out[key] = (fts, dirs, sizes, [str(o) for o in oids], views)
    return out


@pytest.fixture(scope="module")
def duet(tmp_path_factory):  # type: ignore[no-untyped-def]
    world = fixture_world(tmp_path_factory)
    scans = smallest_scans(world, 2)
    d = tmp_path_factory.mktemp("duet-files")
    views = write_view_file(d / "pth_vit_base_patch16_224_imagenet.hdf5", world, scans)
    objs = write_object_file(d / "obj.avg.top3.min80_vit_base_patch16_224_imagenet.hdf5", world,
                             scans)
    cache = tmp_path_factory.mktemp("duet-cache")
    r = CliRunner().invoke(precompute_command, [
        "--root", str(world.root), "--cache-dir", str(cache), "--scans", ",".join(scans),
        "--backend", "duet-hdf5",
        "--features", str(d / "pth_vit_base_patch16_224_imagenet.hdf5"),
        "--obj-features", str(d / "obj.avg.top3.min80_vit_base_patch16_224_imagenet.hdf5"),
        "--no-progress"], catch_exceptions=False)
    assert r.exit_code == 0, r.output
    return world, scans, d, cache, views, objs, r.output


def test_view_features_are_the_files_first_768_columns(duet) -> None:  # type: ignore[no-untyped-def]
    world, scans, _, cache, views, _, output = duet
    # per scan: features and objects computed, the five other kinds unavailable
    assert "4 shard(s) computed" in output and "10 unavailable" in output
    pc = PerceptionCache.open(cache, backend="duet-hdf5", world=world)
    for scan in scans:
        for vp in sorted(world.scan(scan).graph.nodes):
            obs = pc.observation(scan, vp)
            assert obs.backend == "duet-hdf5"
            assert obs.features.shape == (36, 768) and obs.features.dtype == np.float32
            assert np.array_equal(obs.features, views[f"{scan}_{vp}"][:, :768])
            assert obs.captions is None and obs.detections is None and obs.masks is None
            assert obs.free is None
            assert set(obs.unavailable) == {"captions", "detections", "masks", "free"}
    with pytest.raises(UnavailableError, match="backend imports VLN-DUET's feature files"):
        obs.score("chair")


def test_object_features_keep_duets_order_ids_and_geometry(duet) -> None:  # type: ignore[no-untyped-def]
    world, scans, _, cache, _, objs, _ = duet
    pc = PerceptionCache.open(cache, backend="duet-hdf5", kinds=(FEATURES, OBJECTS))
    empty = 0
    for scan in scans:
        for vp in sorted(world.scan(scan).graph.nodes):
            o = pc.observation(scan, vp).object_features
            assert o is not None and o.dim == 768
            if f"{scan}_{vp}" not in objs:  # no dataset: no objects, as in DUET
                assert len(o) == 0 and o.features.shape == (0, 768)
                empty += 1
                continue
            fts, dirs, sizes, ids, views = objs[f"{scan}_{vp}"]
            assert o.ids == tuple(ids)
            assert np.array_equal(o.features, fts[:, :768])
            assert np.allclose(o.directions, dirs, atol=1e-6)
            assert o.views.tolist() == views.tolist()  # the nearest view of each direction
            for i in range(len(o)):
                b = o.boxes[i]
                if b[0] > 0 and b[1] > 0 and b[0] + b[2] < 639.9 and b[1] + b[3] < 479.9:
                    # a box inside the frame: DUET's size, centred on the direction
                    assert np.allclose(o.sizes()[i], sizes[i], atol=0.051)
                    hd, el = box_direction(int(o.views[i]), b)
                    assert abs(np.angle(np.exp(1j * (hd - dirs[i, 0])))) < 2e-3
                    assert abs(el - dirs[i, 1]) < 2e-3
    assert empty > 0


def test_provenance_names_the_files(duet) -> None:  # type: ignore[no-untyped-def]
    world, scans, d, cache, _, _, _ = duet
    recs = Catalog(perception_dir(cache) / CATALOG_NAME).records(backend="duet-hdf5")
    feat = next(r for r in recs if r.kind == FEATURES)
    spec = json.loads(feat.spec)
    vf = d / "pth_vit_base_patch16_224_imagenet.hdf5"
    facts = spec["params"]["file"]
    assert facts["name"] == vf.name and facts["bytes"] == vf.stat().st_size
    assert facts["sha256"] == hashlib.sha256(vf.read_bytes()).hexdigest()
    keys = sorted(f"{s}_{vp}" for s in scans for vp in world.scan(s).graph.nodes)
    assert facts["datasets"] == len(keys)
    assert facts["keys_sha256"] == hashlib.sha256("\n".join(keys).encode()).hexdigest()
    assert facts["widths"] == [1768] and facts["dtypes"] == ["float32"]
    assert spec["params"]["feature_dim"] == 768
    assert json.loads(feat.models)["view_features"]["id"] == vf.name
    obj = json.loads(next(r for r in recs if r.kind == OBJECTS).spec)
    assert obj["params"]["file"]["name"].startswith("obj.avg.top3")
    assert set(obj["params"]["file"]["attrs"]) == {"directions", "obj_ids", "sizes"}
    unav = {r.kind: r.reason for r in recs if r.status == "unavailable"}
    assert set(unav) == {"captions", "detections", "masks", "free", "images"}
    text = format_info(cache_info(cache))
    assert "backend duet-hdf5" in text and f"view_features={vf.name}@sha256:" in text
    assert "UNAVAILABLE" in text


def test_rerun_skips_and_another_file_is_stale(duet, tmp_path) -> None:  # type: ignore[no-untyped-def]
    world, scans, d, cache, _, _, _ = duet
    work = tmp_path / "cache"
    shutil.copytree(cache, work)
    opts = {"features": str(d / "pth_vit_base_patch16_224_imagenet.hdf5"),
            "obj_features": str(d / "obj.avg.top3.min80_vit_base_patch16_224_imagenet.hdf5")}
    cfg = PrecomputeConfig(backend="duet-hdf5", options=opts, scans=tuple(scans),
                           kinds=(*ALL_KINDS, OBJECTS), progress=False)
    rep = precompute(world, work, cfg)
    assert rep.computed == 0 and rep.skipped == 14
    other = tmp_path / "other.hdf5"
    new = write_view_file(other, world, scans, width=768, seed=5)
    rep = precompute(world, work, PrecomputeConfig(
        backend="duet-hdf5", options={**opts, "features": str(other)}, scans=tuple(scans),
        kinds=(FEATURES,), progress=False))
    assert rep.computed == 2 and rep.stale_removed == 2
    vp = sorted(world.scan(scans[0]).graph.nodes)[0]
    obs = PerceptionCache.open(work, backend="duet-hdf5").observation(scans[0], vp)
    assert np.array_equal(obs.features, new[f"{scans[0]}_{vp}"])


def test_a_viewpoint_missing_from_the_file_is_an_error(tmp_path, tmp_path_factory) -> None:  # type: ignore[no-untyped-def]
    world = fixture_world(tmp_path_factory)
    scan = smallest_scans(world, 1)[0]
    vp = sorted(world.scan(scan).graph.nodes)[1]
    path = tmp_path / "views.hdf5"
    write_view_file(path, world, [scan], width=768, skip=(vp,))
    with pytest.raises(BackendError) as e:
        precompute(world, tmp_path / "c", PrecomputeConfig(
            backend="duet-hdf5", options={"features": str(path)}, scans=(scan,),
            progress=False))
    msg = str(e.value)
    assert f"viewpoint {vp}" in msg and str(path) in msg and f"{scan}_{vp}" in msg
    assert not (perception_dir(tmp_path / "c") / CATALOG_NAME).exists() or not [
        r for r in Catalog(perception_dir(tmp_path / "c") / CATALOG_NAME).records()
        if r.status == "ok"]


def test_bad_files_and_options_are_clear_errors(tmp_path, tmp_path_factory) -> None:  # type: ignore[no-untyped-def]
    world = fixture_world(tmp_path_factory)
    scan = smallest_scans(world, 1)[0]
    narrow = tmp_path / "narrow.hdf5"
    write_view_file(narrow, world, [scan], width=512)
    base = ["--root", str(world.root), "--cache-dir", str(tmp_path / "c"), "--scans", scan,
            "--no-progress"]
    inv = CliRunner().invoke
    r = inv(precompute_command, base + ["--backend", "duet-hdf5", "--features", str(narrow)])
    assert r.exit_code == 1 and "512 columns wide" in r.output and "768" in r.output
    r = inv(precompute_command, base + ["--backend", "duet-hdf5", "--features", str(narrow),
                                        "--feature-dim", "256"])
    assert r.exit_code == 0 and "1 shard(s) computed" in r.output, r.output
    r = inv(precompute_command, base + ["--backend", "duet-hdf5"])
    assert r.exit_code != 0 and "needs --features" in r.output
    r = inv(precompute_command, base + ["--features", str(narrow)])
    assert r.exit_code != 0 and "add --backend duet-hdf5" in r.output
    r = inv(precompute_command, base + ["--backend", "duet-hdf5", "--features",
                                        str(tmp_path / "nope.hdf5")])
    assert r.exit_code == 1 and "does not exist" in r.output
    (tmp_path / "junk.hdf5").write_bytes(b"not hdf5")
    r = inv(precompute_command, base + ["--backend", "duet-hdf5", "--features",
                                        str(tmp_path / "junk.hdf5")])
    assert r.exit_code == 1 and "not a readable HDF5 file" in r.output
    noattr = tmp_path / "objs.hdf5"
    with h5py.File(noattr, "w") as f:
        f.create_dataset(f"{scan}_x", data=np.zeros((2, 768), dtype="float32"))
    with pytest.raises(BackendError, match="obj_ids"):
        precompute(world, tmp_path / "c2", PrecomputeConfig(
            backend="duet-hdf5", options={"features": str(narrow), "feature_dim": 256,
                                          "obj_features": str(noattr)},
            scans=(scan,), progress=False))


def test_objects_kind_without_a_file_is_unavailable_and_string_ids_and_view_ids(tmp_path, tmp_path_factory) -> None:  # type: ignore[no-untyped-def]
    world = fixture_world(tmp_path_factory)
    scan = smallest_scans(world, 1)[0]
    vf = tmp_path / "v.hdf5"
    write_view_file(vf, world, [scan], width=768)
    rep = precompute(world, tmp_path / "c", PrecomputeConfig(
        backend="duet-hdf5", options={"features": str(vf)}, scans=(scan,),
        kinds=(FEATURES, OBJECTS), progress=False))
    assert rep.computed == 1 and rep.unavailable == 1
    pc = PerceptionCache.open(tmp_path / "c", backend="duet-hdf5", kinds=(FEATURES,))
    vp = sorted(world.scan(scan).graph.nodes)[0]
    obs = pc.observation(scan, vp)
    assert obs.object_features is None and obs.unavailable[OBJECTS] == NO_OBJ_FILE
    of = tmp_path / "o.hdf5"
    objs = write_object_file(of, world, [scan], width=768, ids="bytes", view_ids=True)
    precompute(world, tmp_path / "c", PrecomputeConfig(
        backend="duet-hdf5", options={"features": str(vf), "obj_features": str(of),
                                      "obj_feature_dim": 64},
        scans=(scan,), kinds=(FEATURES, OBJECTS), progress=False))
    pc = PerceptionCache.open(tmp_path / "c", backend="duet-hdf5", kinds=(FEATURES,))
    key = next(k for k in objs if k.startswith(scan))
    o = pc.observation(scan, key.split("_", 1)[1]).object_features
    fts, _, _, ids, views = objs[key]
    assert o.ids == tuple(ids) and o.dim == 64 and np.array_equal(o.features, fts[:, :64])
    assert o.views.tolist() == views.tolist()
