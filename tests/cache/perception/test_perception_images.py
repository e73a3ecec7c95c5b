"""The images kind: rendered fixture views, Matterport3D skyboxes projected into the 36 views
(face order and orientation as Matterport3DSimulator binds them), storage one row group per
viewpoint, lazy opt-in lookup, unavailable without --images, and the other kinds untouched."""

from __future__ import annotations

import math
import shutil
from pathlib import Path

import numpy as np
import pytest
from PIL import Image
from test_perception_support import fixture_world, real_world, smallest_scans, sub_world

from cache.perception import (
    ALL_KINDS,
    KINDS,
    CorruptShardError,
    PerceptionCache,
    PerceptionError,
    PrecomputeConfig,
    UnavailableError,
    cache_info,
    format_info,
    precompute,
)
from cache.perception.images import (
    NO_SKYBOX,
    cube_lookup,
    decode,
    pose_rotation,
    project_cube,
    skybox_files,
    stack_faces,
)
from cache.perception.lookup import IMAGE_MEMORY
from cache.perception.store import CATALOG_NAME, Catalog, LazyShard, perception_dir
from harness.world import World

SMALL = {"width": 32, "height": 24, "similarity": "fallback"}
# The fixture world's pose rotation (and roughly MP3D's: local y is world down).
FIXTURE_POSE = (1, 0, 0, 0, 0, 0, 1, 0, 0, -1, 0, 0, 0, 0, 0, 1)
COLOURS = [(250, 0, 0), (0, 250, 0), (0, 0, 250), (250, 250, 0), (0, 250, 250), (250, 0, 250)]


def _solid_faces(n: int = 16) -> list[np.ndarray]:
    return [np.full((n, n, 3), c, dtype=np.uint8) for c in COLOURS]


def _close(px: np.ndarray, colour: tuple[int, int, int], tol: int = 8) -> bool:
    return bool(np.abs(px.astype(int) - np.array(colour)).max() <= tol)


# ---- the projection ------------------------------------------------------------------------

def test_cube_lookup_follows_opengl_face_rules() -> None:
    axes = np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]], float)
    face, s, t = cube_lookup(axes)
    assert face.tolist() == [0, 1, 2, 3, 4, 5]
    assert np.allclose(s, 0.5) and np.allclose(t, 0.5)
    # +Z face: s grows with x, t with -y (GL spec table 3.21)
    face, s, t = cube_lookup(np.array([[0.5, 0.5, 1.0]]))
    assert face[0] == 4 and s[0] == pytest.approx(0.75) and t[0] == pytest.approx(0.25)


def test_each_view_samples_the_face_matterport3dsimulator_shows() -> None:
    cube = stack_faces(_solid_faces())
    rot = pose_rotation(FIXTURE_POSE)

    def centre(view: int) -> np.ndarray:
        return project_cube(cube, rot, view, 40, 30)[15, 20]

    # Heading 0 looks along +y; with this pose that is skybox 3, and turning right (positive
    # heading) goes 3 -> 4 -> 1 -> 2, as depth_to_skybox.py's face transforms say (2 is right
    # of 1, 3 behind it, 4 left of it).
    for view, k in ((12, 3), (15, 4), (18, 1), (21, 2)):
        assert _close(centre(view), COLOURS[k]), (view, centre(view))
    up = project_cube(cube, rot, 24, 40, 30)  # elevation +30: the top row looks at +60
    down = project_cube(cube, rot, 0, 40, 30)
    assert _close(up[0, 20], COLOURS[0]) and _close(down[-1, 20], COLOURS[5])


def test_projected_views_are_upright_and_unmirrored() -> None:
    n = 16
    faces = _solid_faces(n)
    q = np.zeros((n, n, 3), dtype=np.uint8)  # skybox 3 in quadrants
    q[: n // 2, : n // 2] = (255, 0, 0)
    q[: n // 2, n // 2:] = (0, 255, 0)
    q[n // 2:, : n // 2] = (0, 0, 255)
    q[n // 2:, n // 2:] = (255, 255, 255)
    faces[3] = q
    img = project_cube(stack_faces(faces), pose_rotation(FIXTURE_POSE), 12, 40, 30)
    assert _close(img[5, 8], (255, 0, 0)) and _close(img[5, 31], (0, 255, 0))
    assert _close(img[24, 8], (0, 0, 255)) and _close(img[24, 31], (255, 255, 255))


def test_a_yawed_pose_turns_the_views() -> None:
    rng = np.random.default_rng(0)
    cube = stack_faces([rng.integers(0, 256, (24, 24, 3), dtype=np.uint8) for _ in range(6)])
    r0 = pose_rotation(FIXTURE_POSE)
    a = math.pi / 2  # the pano frame turned 90 degrees anticlockwise seen from above
    rz = np.array([[math.cos(a), -math.sin(a), 0], [math.sin(a), math.cos(a), 0], [0, 0, 1]])
    turned = project_cube(cube, rz @ r0, 12, 40, 30)
    assert np.abs(turned.astype(int) - project_cube(cube, r0, 15, 40, 30).astype(int)).max() <= 1


# ---- the fixture world: rendered views -------------------------------------------------------

@pytest.fixture(scope="module")
def filled(tmp_path_factory):  # type: ignore[no-untyped-def]
    world = fixture_world(tmp_path_factory)
    scan = smallest_scans(world, 1)[0]
    cache = tmp_path_factory.mktemp("images-cache")
    rep = precompute(world, cache, PrecomputeConfig(options=dict(SMALL), scans=(scan,),
                                                    progress=False))
    return world, scan, cache, rep


def test_fixture_images_are_the_rendered_views(filled) -> None:  # type: ignore[no-untyped-def]
    from fixtures.render import load_geometry, render_view

    world, scan, cache, rep = filled
    assert rep.computed == 6
    pc = PerceptionCache.open(cache, world=world, kinds=ALL_KINDS)
    geo = load_geometry(world.root, scan)
    for vp in sorted(world.scan(scan).graph.nodes)[:2]:
        obs = pc.observation(scan, vp)
        for view in (0, 12, 35):
            info = obs.image_info(view)
            assert (info.view, info.format, info.width, info.height) == (view, "png", 32, 24)
            assert obs.image(view).startswith(b"\x89PNG")
            assert np.array_equal(decode(obs.image(view)),
                                  render_view(geo, vp, view, 32, 24).rgb)
    rec = next(r for r in pc.records() if r.kind == "images")
    assert '"image_size":[32,24]' in rec.spec and rec.rows == 36 * world.scan(
        scan).graph.number_of_nodes()
    assert "(32x24)" in format_info(cache_info(cache))


def test_an_observations_images_reach_no_world_or_lookup(filled) -> None:  # type: ignore[no-untyped-def]
    # An images-reading agent (Set-of-Marks) is handed obs.images: it must not lead to the
    # world (labels, targets) or to the lookup holding it, before or after a read.
    from reachable import reachable

    from harness.world import World

    world, scan, cache, _ = filled
    pc = PerceptionCache.open(cache, world=world, kinds=ALL_KINDS)
    obs = pc.observation(scan, sorted(world.scan(scan).graph.nodes)[0])
    assert obs.images is not None
    for _ in range(2):
        assert [o for o in reachable(obs.images)
                if isinstance(o, World | PerceptionCache)] == []
        assert len(obs.images.all()) == 36


def test_an_observation_names_neither_the_world_nor_the_cache(filled) -> None:  # type: ignore[no-untyped-def]
    # Where the world lies is where its labels lie: no string an observation holds (the fill
    # command its masks and images would name on a miss) says so. The harness completes the
    # command of a miss when it reports it.
    from reachable import reachable

    from cache.perception.errors import CacheMissError

    world, scan, cache, _ = filled
    pc = PerceptionCache.open(cache, world=world, kinds=ALL_KINDS)
    vp = sorted(world.scan(scan).graph.nodes)[0]
    obs = pc.observation(scan, vp)
    texts = [o for o in reachable(obs) if isinstance(o, str)]
    assert texts and [t for t in texts if str(cache) in t or str(world.root) in t] == []
    short = pc._fill(scan)
    miss = CacheMissError("masks cover 3 of 36 views", scan=scan, viewpoint=vp,
                          missing="masks", command=short + " --labels 'x'")
    full = pc.completed(miss)
    assert full.command == pc.fill_command(scan) + " --labels 'x'"
    assert str(world.root) in str(full) and str(cache) in str(full)
    assert (full.reason, full.scan, full.viewpoint, full.missing) == (
        miss.reason, scan, vp, "masks")
    for done in (CacheMissError("x", scan=scan, command="harness llm import FILE"),
                 CacheMissError("x", scan=scan, command=pc.fill_command(scan))):
        assert pc.completed(done) is done


def test_default_kinds_never_touch_images(filled, tmp_path) -> None:  # type: ignore[no-untyped-def]
    world, scan, cache, _ = filled
    copy = tmp_path / "copy"
    shutil.copytree(cache, copy)
    rec = next(r for r in Catalog(perception_dir(copy) / CATALOG_NAME).records()
               if r.kind == "images")
    shard = perception_dir(copy) / rec.path
    shard.write_bytes(shard.read_bytes()[:-10])  # damaged: only an images lookup may notice
    vp = sorted(world.scan(scan).graph.nodes)[0]
    plain = PerceptionCache.open(copy, world=world)
    assert plain.kinds == KINDS
    obs = plain.observation(scan, vp)
    assert obs.images is None and "images" not in obs.unavailable
    with pytest.raises(PerceptionError, match="kinds=ALL_KINDS"):
        obs.image(0)
    assert obs == PerceptionCache.open(cache, world=world, kinds=ALL_KINDS).observation(scan, vp)
    with pytest.raises(CorruptShardError, match="truncated"):
        PerceptionCache.open(copy, world=world, kinds=ALL_KINDS).observation(scan, vp)


def test_one_viewpoint_is_read_at_a_time(filled) -> None:  # type: ignore[no-untyped-def]
    world, scan, cache, _ = filled
    pdir = perception_dir(cache)
    rec = next(r for r in Catalog(pdir / CATALOG_NAME).records() if r.kind == "images")
    vps = sorted(world.scan(scan).graph.nodes)
    sh = LazyShard(pdir, rec)
    try:
        assert sh._pf.metadata.num_row_groups == len(vps)  # one row group per viewpoint
        t = sh.read(vps[1])
        assert t.num_rows == 36 and set(t.column("viewpoint").to_pylist()) == {vps[1]}
        assert sh.read("f" * 32).num_rows == 0
    finally:
        sh.close()
    pc = PerceptionCache.open(cache, kinds=ALL_KINDS)
    for vp in vps:
        assert len(pc.observation(scan, vp).images.all()) == 36  # type: ignore[union-attr]
    assert len(pc._images) == min(IMAGE_MEMORY, len(vps))
    pc.close()
    assert pc.observation(scan, vps[0]).image(3)  # reopened on demand


def test_other_kinds_are_byte_identical_with_or_without_images(filled, tmp_path) -> None:  # type: ignore[no-untyped-def]
    world, scan, cache, _ = filled
    precompute(world, tmp_path, PrecomputeConfig(options=dict(SMALL), scans=(scan,),
                                                 kinds=KINDS, progress=False))

    def rows(c: Path) -> set[tuple[str, str, str, str]]:
        return {(r.kind, r.part, r.spec_hash, r.sha256)
                for r in Catalog(perception_dir(c) / CATALOG_NAME).records(scan=scan)
                if r.kind != "images"}

    assert rows(tmp_path) == rows(cache)
    assert {k for k, *_ in rows(tmp_path)} == set(KINDS)


def test_images_size_is_its_own_option(tmp_path_factory) -> None:  # type: ignore[no-untyped-def]
    from fixtures.render import load_geometry, render_view

    world = sub_world(tmp_path_factory, 2)
    scan = world.scan_ids[0]
    cache = tmp_path_factory.mktemp("images-size")
    opts = {**SMALL, "images_width": 48, "images_height": 36}
    precompute(world, cache, PrecomputeConfig(options=opts, scans=(scan,), progress=False,
                                              kinds=("masks", "images")))
    pc = PerceptionCache.open(cache, kinds=("masks", "images"))
    vp = sorted(world.scan(scan).graph.nodes)[0]
    obs = pc.observation(scan, vp)
    assert obs.masks[0].floor_mask().shape == (24, 32)  # type: ignore[index]
    assert np.array_equal(decode(obs.image(7)),
                          render_view(load_geometry(world.root, scan), vp, 7, 48, 36).rgb)


# ---- scans without geometry: the user's skybox images ----------------------------------------

def _write_skyboxes(images: Path, world: World, scan: str, n: int = 16) -> None:
    for vp in world.scan(scan).graph.nodes:
        for k, f in enumerate(skybox_files(images, scan, vp)):
            f.parent.mkdir(parents=True, exist_ok=True)
            Image.fromarray(np.full((n, n, 3), COLOURS[k], dtype=np.uint8)).save(f, quality=95)


@pytest.fixture()
def no_geometry(tmp_path_factory):  # type: ignore[no-untyped-def]
    src = sub_world(tmp_path_factory, 3)
    root = tmp_path_factory.mktemp("no-geometry") / "w"
    shutil.copytree(src.root, root)
    shutil.rmtree(root / "geometry")
    return World(root, "fixture")


def test_skyboxes_fill_the_images_of_a_scan_without_renders(no_geometry, tmp_path) -> None:  # type: ignore[no-untyped-def]
    world = no_geometry
    scan = world.scan_ids[0]
    vp = sorted(world.scan(scan).graph.nodes)[0]
    cache = tmp_path / "cache"
    kinds = ("captions", "images")
    cfg = PrecomputeConfig(options=dict(SMALL), scans=(scan,), kinds=kinds, progress=False)
    rep = precompute(world, cache, cfg)
    assert rep.computed == 1 and rep.unavailable == 1
    obs = PerceptionCache.open(cache, kinds=kinds).observation(scan, vp)
    assert obs.images is None and obs.unavailable["images"] == NO_SKYBOX
    with pytest.raises(UnavailableError, match="pass --images DIR"):
        obs.image(12)

    images = tmp_path / "skybox"
    _write_skyboxes(images, world, scan)
    opts = {**SMALL, "images": str(images), "images_width": 40, "images_height": 30}
    rep = precompute(world, cache, PrecomputeConfig(options=opts, scans=(scan,),
                                                    kinds=("images",), progress=False))
    assert rep.computed == 1 and rep.stale_removed == 1
    obs = PerceptionCache.open(cache, kinds=kinds).observation(scan, vp)
    info = obs.image_info(12)
    assert (info.format, info.width, info.height) == ("jpeg", 40, 30)
    px = decode(obs.image(12))
    assert px.shape == (30, 40, 3) and _close(px[15, 20], COLOURS[3])  # the fixture pose
    assert _close(decode(obs.image(24))[0, 20], COLOURS[0])  # ceiling at the top
    # a later run without --images keeps what it cannot recompute
    rep = precompute(world, cache, cfg)
    assert rep.computed == 0 and rep.skipped == 2 and rep.unavailable == 0
    assert PerceptionCache.open(cache, kinds=kinds).observation(scan, vp).image(12)

    gone = skybox_files(images, scan, vp)[4]
    gone.unlink()
    with pytest.raises(PerceptionError, match=str(gone)):
        precompute(world, tmp_path / "other", PrecomputeConfig(options=opts, scans=(scan,),
                                                               kinds=("images",),
                                                               progress=False))


def test_images_dir_must_exist(tmp_path) -> None:  # type: ignore[no-untyped-def]
    from cache.perception import BackendError, make_backend

    with pytest.raises(BackendError, match="not a folder"):
        make_backend("sim", images=str(tmp_path / "nope"), similarity="fallback")


def test_real_data_with_skybox_images(tmp_path) -> None:  # type: ignore[no-untyped-def]
    from click.testing import CliRunner

    from harness.cli.perception import precompute_command

    world = real_world()
    scan = min(world.scan_ids, key=lambda s: (world.scan(s).graph.number_of_nodes(), s))
    images = tmp_path / "skybox"
    _write_skyboxes(images, world, scan)
    r = CliRunner().invoke(precompute_command, [str(a) for a in (
        "--source", "reverie", "--root", world.root, "--cache-dir", tmp_path / "cache",
        "--scans", scan, "--kinds", "images", "--images", images, "--images-size", "40x30",
        "--similarity", "fallback", "--no-progress")], catch_exceptions=False)
    assert r.exit_code == 0, r.output
    assert "1 shard(s) computed" in r.output
    pc = PerceptionCache.open(tmp_path / "cache", world=world, kinds=("images",))

    def face_at(img: bytes, y: int, x: int) -> int:
        px = decode(img)[y, x]
        (k,) = [k for k, c in enumerate(COLOURS) if _close(px, c)]
        return k

    for vp in sorted(world.scan(scan).graph.nodes):
        obs = pc.observation(scan, vp)
        # MP3D poses keep the pano upright: the ceiling (skybox 0) is up, the floor (5) down
        assert face_at(obs.image(24), 0, 20) == 0 and face_at(obs.image(0), 29, 20) == 5
        # the side faces go 1 -> 2 -> 3 -> 4 turning right (depth_to_skybox.py's transforms)
        ahead = face_at(obs.image(12), 15, 20)
        assert 1 <= ahead <= 4
        assert face_at(obs.image(15), 15, 20) == ahead % 4 + 1
        assert face_at(obs.image(18), 15, 20) == (ahead + 1) % 4 + 1
