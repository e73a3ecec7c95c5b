"""Sim view features in any dimension (``--feature-dim``), sim object features (kind
``objects``), and how a lookup exposes them; the default (128-d, no objects) is what it was."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
import pytest
from click.testing import CliRunner
from test_perception_support import fixture_world, smallest_scans
from where import REPO

from cache.perception import (
    BackendError,
    CacheMissError,
    ObjectFeatures,
    PerceptionCache,
    PrecomputeConfig,
    precompute,
)
from cache.perception.backends.sim import SimBackend
from cache.perception.objects import box_direction, direction_box
from cache.perception.store import CATALOG_NAME, Catalog, perception_dir
from cache.perception.types import FEATURES, OBJECTS, view_index
from harness.cli.perception import precompute_command


def _records(cache):  # type: ignore[no-untyped-def]
    return {r.kind: r for r in Catalog(perception_dir(cache) / CATALOG_NAME).records()}


def _sha(cache, kind):  # type: ignore[no-untyped-def]
    return _records(cache)[kind].sha256


@pytest.fixture(scope="module")
def sim768(tmp_path_factory):  # type: ignore[no-untyped-def]
    """One scan's sim features at 768-d and its object features, through the CLI."""
    world = fixture_world(tmp_path_factory)
    scan = smallest_scans(world, 1)[0]
    cache = tmp_path_factory.mktemp("sim768")
    r = CliRunner().invoke(precompute_command, [
        "--root", str(world.root), "--cache-dir", str(cache), "--scans", scan,
        "--kinds", "features,objects", "--feature-dim", "768", "--obj-feature-dim", "512",
        "--no-progress"], catch_exceptions=False)
    assert r.exit_code == 0, r.output
    assert "2 shard(s) computed" in r.output
    return world, scan, cache


def test_feature_dim_is_what_the_config_asks_for(sim768) -> None:  # type: ignore[no-untyped-def]
    world, scan, cache = sim768
    pc = PerceptionCache.open(cache, world=world, kinds=(FEATURES,))
    for vp in sorted(world.scan(scan).graph.nodes):
        obs = pc.observation(scan, vp)
        assert obs.features.shape == (36, 768) and obs.features.dtype == np.float32
        assert not obs.features.flags.writeable
        assert np.allclose(np.linalg.norm(obs.features, axis=1), 1.0, atol=2e-3)
    recs = _records(cache)
    assert json.loads(recs[FEATURES].spec)["params"]["feature_dim"] == 768
    assert json.loads(recs[OBJECTS].spec)["params"]["feature_dim"] == 512


def test_default_feature_spec_is_unchanged() -> None:
    """The default spec (and so every cache made before --feature-dim) is what it was."""
    spec = SimBackend(similarity="fallback").kind_spec(FEATURES)
    assert spec["params"] == {"seed": 0, "miss_base": 0.05, "miss_small": 0.40,
                              "score_base": 0.45, "score_size": 0.45, "score_noise": 0.08,
                              "feature_dim": 128, "feature_noise": 0.05}
    assert SimBackend(errors={"feature_dim": 768}).kind_spec(FEATURES)["params"][
        "feature_dim"] == 768
    with pytest.raises(BackendError, match="positive integer"):
        SimBackend(errors={"feature_dim": 0})


@pytest.mark.slow
def test_sim_features_do_not_depend_on_threads_or_workers(tmp_path, tmp_path_factory) -> None:  # type: ignore[no-untyped-def]
    """Same bytes with one BLAS/torch thread and with several, and with 1 or 2 workers."""
    world = fixture_world(tmp_path_factory)
    scans = smallest_scans(world, 2)
    code = ("import sys, numpy as np\n"
            "from harness.world import World\n"
            "from cache.perception.backends.sim import SimBackend\n"
            "from cache.perception.inputs import open_context\n"
            "w = World(sys.argv[1], 'fixture')\n"
            "b = SimBackend(errors={'feature_dim': 768}, similarity='fallback')\n"
            "out = []\n"
            "for s in sys.argv[2:]:\n"
            "    ctx = open_context(w, s, 64, 48)\n"
            "    for vp in ctx.viewpoints:\n"
            "        o = b.perceive(ctx, vp, frozenset({'features', 'objects'}), [])\n"
            "        out += [o.features.tobytes(), o.objects.features.tobytes()]\n"
            "import hashlib; print(hashlib.sha256(b''.join(out)).hexdigest())\n")
    digests = []
    for threads in ("1", "4"):
        env = dict(os.environ, OMP_NUM_THREADS=threads, OPENBLAS_NUM_THREADS=threads,
                   MKL_NUM_THREADS=threads, PYTHONPATH=str(REPO))
        out = subprocess.run([sys.executable, "-c", code, str(world.root), scans[0]], env=env,
                             capture_output=True, text=True, timeout=300, check=True)
        digests.append(out.stdout.strip().splitlines()[-1])
    assert digests[0] == digests[1]
    shas = []
    for workers in (1, 2):
        cache = tmp_path / f"w{workers}"
        precompute(world, cache, PrecomputeConfig(
            kinds=(FEATURES, OBJECTS), scans=tuple(scans), workers=workers, progress=False,
            options={"errors": {"feature_dim": 768}, "similarity": "fallback"}))
        recs = Catalog(perception_dir(cache) / CATALOG_NAME).records()
        shas.append(sorted((r.kind, r.scan, r.sha256) for r in recs))
    assert shas[0] == shas[1]


def test_sim_objects_follow_the_annotations(sim768) -> None:  # type: ignore[no-untyped-def]
    world, scan, cache = sim768
    pc = PerceptionCache.open(cache, world=world, kinds=(FEATURES,))
    sightings = world.scan(scan).sightings
    total = 0
    for vp in sorted(world.scan(scan).graph.nodes):
        objs = pc.observation(scan, vp).object_features
        assert isinstance(objs, ObjectFeatures)
        assert objs.features.shape == (len(objs), 512) and objs.dim == 512
        assert objs.features.dtype == np.float32 and objs.views.dtype == np.int64
        assert objs.boxes.shape == (len(objs), 4) and objs.directions.shape == (len(objs), 2)
        assert list(objs.ids) == sorted(objs.ids) and len(set(objs.ids)) == len(objs)
        seen = sightings.get(vp, {})
        for i, oid in enumerate(objs.ids):
            s = seen[oid]  # only annotated objects, seen from this viewpoint
            assert int(objs.views[i]) in s.views
            x, y, w, h = (float(v) for v in objs.boxes[i])
            assert w >= 1 and h >= 1 and x >= 0 and x + w <= 640.01 and y + h <= 480.01
            hd, el = box_direction(int(objs.views[i]), objs.boxes[i])
            assert np.allclose(objs.directions[i], (hd, el), atol=1e-3)
        total += len(objs)
    assert total > 0


def test_objects_are_served_when_cached_and_required_when_named(sim768, tmp_path, tmp_path_factory) -> None:  # type: ignore[no-untyped-def]
    world, scan, cache = sim768
    vp = sorted(world.scan(scan).graph.nodes)[0]
    strict = PerceptionCache.open(cache, world=world, kinds=(FEATURES, OBJECTS))
    assert strict.observation(scan, vp).object_features is not None
    # a cache without objects: None by default, a miss when asked for
    plain = tmp_path / "plain"
    precompute(world, plain, PrecomputeConfig(kinds=(FEATURES,), scans=(scan,),
                                              progress=False))
    assert PerceptionCache.open(plain, kinds=(FEATURES,)).observation(scan, vp) \
        .object_features is None
    with pytest.raises(CacheMissError, match="no objects cached"):
        PerceptionCache.open(plain, kinds=(FEATURES, OBJECTS)).observation(scan, vp)


def test_directions_and_views_round_trip() -> None:
    for view in (0, 5, 13, 24, 35):
        for box in ((300.0, 220.0, 40.0, 40.0), (10.0, 30.0, 100.0, 60.0)):
            d = box_direction(view, box)
            assert direction_box(d, box[2:], view) == (view, tuple(round(b, 1) for b in box))
        centre = box_direction(view, (310.0, 230.0, 20.0, 20.0))
        assert int(view_index(np.array([centre[0]]), np.array([centre[1]]))[0]) == view
    # headings wrap and elevations clip to the three rows of views
    assert view_index(np.array([-np.pi / 6, 2 * np.pi]), np.array([-1.5, 1.5])).tolist() == [11, 24]
