"""The fixture renderer, camera model and true clearance, on hand-built geometry.

The house below is written out by hand. Room r0 is x 0..6, y 0..4 (wall centre lines; walls are
0.1 m thick, so its free floor is x 0.05..5.95, y 0.05..3.95); r1 is y 4..8 above it. A door in
the shared wall y = 4 opens x 2.55..3.45 up to 2.1 m, its frame boards 6 cm wide and 2 cm proud
of the wall. Cameras stand 1.5 m above the floor. Every expected number is worked out from these
figures in the test, never taken from the code under test.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from fixtures import (
    CameraModel,
    Geometry,
    GeometryError,
    load_geometry,
    render_panorama,
    render_view,
    true_clearance,
    view_heading_elevation,
)
from fixtures.geometry import DOOR_FRAME, FLOOR, OBJECT, WALL

F64 = 24 / math.tan(math.radians(30))  # focal length of a 64x48 view, pixels (VFOV 60)


def _wall(i: int, a: list[float], b: list[float], rooms: list[str]) -> dict[str, Any]:
    return {"id": f"w{i}", "level": 0, "a": a, "b": b, "thickness": 0.1, "z0": 0.0,
            "height": 3.0, "rooms": rooms}


def _room(rid: str, region: str, x0: float, y0: float, x1: float, y1: float) -> dict[str, Any]:
    return {"id": rid, "region": region, "level": 0, "x0": x0, "y0": y0, "x1": x1, "y1": y1,
            "floor_z": 0.0, "ceiling_z": 3.0, "has_floor": True, "has_ceiling": True}


def _vp(i: int, room: str, x: float, y: float) -> dict[str, Any]:
    return {"id": f"vp{i}", "index": i, "room": room, "floor": [x, y, 0.0], "height": 1.5,
            "included": True}


DOOR = {
    "id": "d0", "wall": "w1", "level": 0, "rooms": ["r0", "r1"], "a": [2.55, 4.0],
    "b": [3.45, 4.0], "width": 0.9, "height": 2.1, "z0": 0.0,
    "frame": [
        {"part": "jamb", "min": [2.55, 3.93, 0.0], "max": [2.61, 4.07, 2.1]},
        {"part": "jamb", "min": [3.39, 3.93, 0.0], "max": [3.45, 4.07, 2.1]},
        {"part": "lintel", "min": [2.55, 3.93, 2.04], "max": [3.45, 4.07, 2.1]},
    ],
}


def house(objects: list[dict[str, Any]] | None = None) -> dict[str, Any]:
    return {
        "format_version": 1, "scan": "handHouse01",
        "levels": [{"index": 0, "floor_z": 0.0, "ceiling_z": 3.0}],
        "rooms": [_room("r0", "b", 0, 0, 6, 4), _room("r1", "h", 0, 4, 6, 8)],
        "walls": [_wall(0, [0, 0], [6, 0], ["r0"]), _wall(1, [0, 4], [6, 4], ["r0", "r1"]),
                  _wall(2, [0, 0], [0, 4], ["r0"]), _wall(3, [6, 0], [6, 4], ["r0"]),
                  _wall(4, [0, 8], [6, 8], ["r1"]), _wall(5, [0, 4], [0, 8], ["r1"]),
                  _wall(6, [6, 4], [6, 8], ["r1"])],
        "doors": [DOOR],
        "stairs": [],
        "objects": objects or [],
        "viewpoints": [_vp(0, "r0", 3, 2), _vp(1, "r0", 5, 2), _vp(2, "r1", 3, 6),
                       _vp(3, "r0", 4, 3), _vp(4, "r0", 3, 2.5)],
    }


@pytest.fixture()
def geom() -> Geometry:
    return Geometry.from_dict(house())


# --- camera model ------------------------------------------------------------------------------

def test_view_index_conventions() -> None:
    assert view_heading_elevation(0) == pytest.approx((0.0, -math.pi / 6))
    assert view_heading_elevation(15) == pytest.approx((math.pi / 2, 0.0))
    assert view_heading_elevation(35) == pytest.approx((11 * math.pi / 6, math.pi / 6))
    with pytest.raises(ValueError):
        view_heading_elevation(36)


def test_intrinsics() -> None:
    cam = CameraModel.for_view((0, 0, 0), 12)
    f = 240 / math.tan(math.radians(30))
    assert np.allclose(cam.K, [[f, 0, 320], [0, f, 240], [0, 0, 1]])
    assert cam.hfov_deg == pytest.approx(math.degrees(2 * math.atan(320 / f)))


def test_projection_follows_mp3d_headings() -> None:
    f = 240 / math.tan(math.radians(30))
    # heading 0 looks along +y; +x is to the right, +z up
    cam = CameraModel.for_view((0, 0, 0), 12)
    pr = cam.project(np.array([[0, 2, 0], [1, 2, 0], [0, 2, 1], [0, -2, 0]]))
    assert np.allclose(pr.pixels[:3], [[320, 240], [320 + f / 2, 240], [320, 240 - f / 2]])
    assert np.allclose(pr.depth, [2, 2, 2, -2])
    assert pr.in_front.tolist() == [True, True, True, False]
    assert pr.inside.tolist() == [True, True, True, False]
    # heading 90 degrees (clockwise from above) looks along +x; its right is -y
    cam = CameraModel.for_view((1, 1, 1), 15)
    pr = cam.project(np.array([[3, 1, 1], [3, 0, 1]]))
    assert np.allclose(pr.pixels, [[320, 240], [320 + f / 2, 240]])
    # elevation +30 degrees (views 24..35) looks up
    cam = CameraModel.for_view((0, 0, 0), 24)
    pr = cam.project(np.array([[0, 2 * math.cos(math.pi / 6), 2 * math.sin(math.pi / 6)]]))
    assert np.allclose(pr.pixels, [[320, 240]]) and np.allclose(pr.depth, [2])


def test_project_and_back_project_round_trip() -> None:
    rng = np.random.default_rng(0)
    for view in (3, 12, 20, 33):
        cam = CameraModel.for_view((1.0, -2.0, 1.5), view, 64, 48)
        pts = cam.position + rng.normal(size=(200, 3)) * 3
        pr = cam.project(pts)
        back = cam.back_project(pr.pixels[pr.in_front], pr.depth[pr.in_front])
        assert np.allclose(back, pts[pr.in_front])
        pix = cam.pixel_centres().reshape(-1, 2)
        assert np.allclose(cam.back_project(pix, np.ones(len(pix))) - cam.position,
                           cam.ray_directions())


# --- rendering ---------------------------------------------------------------------------------

def test_depth_of_a_wall_at_a_known_distance(geom: Geometry) -> None:
    # from (3, 2) looking +x: the east wall's face is at x = 5.95, 2.95 m ahead; the optical
    # axis is perpendicular to it, so every wall pixel has that depth
    v = render_view(geom, "vp0", 15)
    centre = v.depth[23:25, 31:33]
    assert np.allclose(centre, 2.95, atol=1e-5)
    assert (v.surface[23:25, 31:33] == WALL).all()
    # the east wall fills the columns whose ray meets x = 5.95 within y 0.05..3.95, i.e.
    # |u - 32| < f * 1.95 / 2.95, and the rows within z 0..3: |v - 24| < f * 1.5 / 2.95
    cols = np.abs(np.arange(64) + 0.5 - 32) < F64 * 1.95 / 2.95
    rows = np.abs(np.arange(48) + 0.5 - 24) < F64 * 1.5 / 2.95
    block = np.ix_(rows, cols)
    assert (v.surface[block] == WALL).all()
    assert np.allclose(v.depth[block], 2.95, atol=1e-5)
    assert not np.isclose(v.depth[24, ~cols], 2.95).any()  # the side walls, at an angle
    # looking -x the west wall face is at x = 0.05: also 2.95 m
    assert np.allclose(render_view(geom, "vp0", 21).depth[23:25, 31:33], 2.95, atol=1e-5)


def test_looking_through_the_door(geom: Geometry) -> None:
    # from (3, 2) looking +y: the centre ray passes the opening (x = 3, z = 1.5 < 2.1) and
    # meets r1's north wall face at y = 7.95: 5.95 m
    v = render_view(geom, "vp0", 12)
    assert np.allclose(v.depth[23:25, 31:33], 5.95, atol=1e-5)


def test_floor_mask_fills_the_lower_half_of_an_empty_room() -> None:
    big = house()
    big["rooms"] = [_room("r0", "l", -20, -20, 20, 20)]
    big["walls"] = [_wall(0, [-20, -20], [20, -20], ["r0"]), _wall(1, [-20, 20], [20, 20], ["r0"]),
                    _wall(2, [-20, -20], [-20, 20], ["r0"]), _wall(3, [20, -20], [20, 20], ["r0"])]
    big["doors"] = []
    big["viewpoints"] = [_vp(0, "r0", 0.0, 0.0)]
    g = Geometry.from_dict(big)
    v = render_view(g, "vp0", 15)  # horizontal, toward +x; the wall face is 19.95 m away
    assert not v.floor_mask[:24].any()
    # row r (centre v = r + 0.5) sees the floor at depth 1.5 f / (v - 24); it is floor when that
    # is nearer than the walls (19.95 m ahead, 19.95 m to the sides): rows 27.. at every column
    # (row 26: 1.5 f / 2.5 = 24.9 m, past the wall)
    rows = np.arange(48)
    d = np.where(rows + 0.5 > 24, 1.5 * F64 / np.maximum(rows + 0.5 - 24, 1e-9), np.inf)
    lateral = (np.abs(np.arange(64) + 0.5 - 32) / F64).max() * d  # farthest column's offset
    expect_rows = (d < 19.95) & (lateral < 19.95)
    assert expect_rows[27:].all() and not expect_rows[:27].any()
    assert v.floor_mask[27:].all() and not v.floor_mask[:27].any()
    assert v.floor_mask[24:].mean() > 0.85  # the lower half, but for the rows near the horizon
    assert np.allclose(v.depth[27:], (1.5 * F64 / (rows[27:] + 0.5 - 24))[:, None], rtol=1e-5)
    assert (v.floor_mask == (v.surface == FLOOR)).all()


def test_door_frame_shows_in_the_door_mask(geom: Geometry) -> None:
    # from (3, 2.5) looking +y: the frame's front face is at y = 3.93, 1.43 m ahead. The jambs
    # span x 2.55..2.61 and 3.39..3.45, i.e. u = 32 + f (x - 3) / 1.43; the lintel's bottom
    # (z = 2.04) is at v = 24 - f (2.04 - 1.5) / 1.43
    v = render_view(geom, "vp4", 12)
    m = v.door_frame_mask
    assert m.any()

    def u(x: float) -> float:
        return 32 + F64 * (x - 3) / 1.43

    left = int(u(2.58))
    right = int(u(3.42))
    assert (left, right) == (19, 44)
    assert m[24, left] and m[24, right]
    assert not m[24, 32] and v.depth[24, 32] == pytest.approx(7.95 - 2.5, abs=1e-4)
    lintel_row = int(24 - F64 * (2.07 - 1.5) / 1.43)
    assert m[lintel_row, 32]
    assert not m[:, :int(u(2.55)) - 1].any() and not m[:, int(u(3.45)) + 2:].any()
    assert (m == (v.surface == DOOR_FRAME)).all()


def test_objects_are_drawn_with_their_ids() -> None:
    doc = house([{"id": "7", "name": "picture", "room": "r0", "placement": "wall",
                  "min": [5.9, 1.5, 1.2], "max": [5.94, 2.5, 1.8]}])
    g = Geometry.from_dict(doc)
    v = render_view(g, "vp0", 15)
    # the picture spans y 1.5..2.5 (lateral -0.5..+0.5 m, right is -y) and z 1.2..1.8 at 2.9 m
    assert v.object_id[24, 32] == 7 and v.surface[24, 32] == OBJECT
    assert v.depth[24, 32] == pytest.approx(5.9 - 3, abs=1e-5)
    half = F64 * 0.5 / 2.9
    assert v.object_id[24, int(32 + half) + 1] == -1 and v.object_id[24, int(32 - half) - 1] == -1
    assert (v.object_id[v.surface != OBJECT] == -1).all()


def test_rendering_is_deterministic_and_panoramas_have_36_views(geom: Geometry) -> None:
    pano = render_panorama(geom, "vp3", 32, 24)
    assert [p.view_index for p in pano] == list(range(36))
    again = render_view(geom, "vp3", 17, 32, 24)
    assert np.array_equal(pano[17].rgb, again.rgb) and np.array_equal(pano[17].depth, again.depth)
    assert pano[0].rgb.dtype == np.uint8 and pano[0].rgb.shape == (24, 32, 3)
    assert pano[0].depth.dtype == np.float32
    assert all(p.floor_mask[-1].any() for p in pano[:12])  # looking down sees floor
    assert not any(p.floor_mask.any() for p in pano[24:])  # looking up sees none


# --- true clearance ----------------------------------------------------------------------------

def test_true_clearance_to_a_wall(geom: Geometry) -> None:
    # from (3, 2) toward (5, 2): the free floor ends at x = 5.95; 3 + 0.1 k < 5.95 up to k = 29
    assert true_clearance(geom, "vp0", "vp1") == pytest.approx(2.9)
    # 0.25 m steps: 3 + 0.25 k < 5.95 up to k = 11
    assert true_clearance(geom, "vp0", "vp1", step=0.25) == pytest.approx(2.75)
    # diagonal toward (4, 3): y = 2 + 0.1 k / sqrt 2 < 3.95 up to k = 27 (x reaches 5.95 later)
    assert true_clearance(geom, "vp0", "vp3") == pytest.approx(2.7)


def test_true_clearance_stops_at_the_door_opening_line(geom: Geometry) -> None:
    # from (3, 2) toward (3, 6) in r1: through the opening, but the walk ends at y = 3.95
    assert true_clearance(geom, "vp0", "vp2") == pytest.approx(1.9)
    # the other way: from (3, 6) toward (3, 2), r1's free floor ends at y = 4.05
    assert true_clearance(geom, "vp2", "vp0") == pytest.approx(1.9)


def test_true_clearance_stops_at_furniture_not_at_pictures_or_rugs() -> None:
    objs = [
        {"id": "1", "name": "coffee#table", "room": "r0", "placement": "floor_free",
         "min": [4.05, 1.7, 0.0], "max": [4.6, 2.3, 0.45]},
        {"id": "2", "name": "rug", "room": "r0", "placement": "floor_free",
         "min": [3.2, 1.0, 0.0], "max": [4.0, 3.0, 0.02]},
        {"id": "3", "name": "light", "room": "r0", "placement": "ceiling",
         "min": [3.5, 1.8, 2.7], "max": [3.8, 2.2, 2.9]},
    ]
    g = Geometry.from_dict(house(objs))
    # 3 + 0.1 k < 4.05 up to k = 10
    assert true_clearance(g, "vp0", "vp1") == pytest.approx(1.0)


def test_true_clearance_rejects_coincident_viewpoints() -> None:
    doc = house()
    doc["viewpoints"].append(_vp(5, "r0", 3, 2))
    g = Geometry.from_dict(doc)
    with pytest.raises(ValueError, match="coincide"):
        true_clearance(g, "vp0", "vp5")


# --- loading -----------------------------------------------------------------------------------

def test_load_geometry_round_trip_and_errors(tmp_path: Path) -> None:
    (tmp_path / "geometry").mkdir()
    doc = house()
    path = tmp_path / "geometry" / "handHouse01.json"
    path.write_text(json.dumps(doc))
    g = load_geometry(tmp_path, "handHouse01")
    assert g.to_dict() == Geometry.from_dict(g.to_dict()).to_dict()
    assert g.room_of("vp2").id == "r1" and g.viewpoint("vp0").position == (3.0, 2.0, 1.5)
    with pytest.raises(KeyError, match="handHouse01.*nope"):
        g.viewpoint("nope")
    with pytest.raises(FileNotFoundError, match="otherScan"):
        load_geometry(tmp_path, "otherScan")
    bad = json.loads(json.dumps(doc))
    del bad["rooms"][1]["x0"]
    path.write_text(json.dumps(bad))
    with pytest.raises(GeometryError, match=r"handHouse01\.json: room 'r1'"):
        load_geometry(tmp_path, "handHouse01")
    path.write_text("{not json")
    with pytest.raises(GeometryError, match="not valid JSON"):
        load_geometry(tmp_path, "handHouse01")
    orphan = json.loads(json.dumps(doc))
    orphan["viewpoints"][0]["room"] = "r9"
    path.write_text(json.dumps(orphan))
    with pytest.raises(GeometryError, match="viewpoint vp0 in unknown room r9"):
        load_geometry(tmp_path, "handHouse01")
