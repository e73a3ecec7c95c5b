"""World loaders on hand-built worlds (tests/worldkit.py): graph, rooms, visibility, episodes,
and one malformed input per check, each failing with a WorldError that names the file and the
offending scan / viewpoint / episode. Geometry conventions of Matterport3DSimulator at the end."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest
import worldkit as wk

from harness.core.errors import WorldError
from harness.world import Decision, Protocol, World
from harness.world.geometry import (
    absolute_heading_elevation,
    relative_heading_elevation,
    view_heading_elevation,
    view_index,
    wrap_angle,
)

SCAN = wk.HOUSE_SCAN


@pytest.fixture
def root(tmp_path: Path) -> Path:
    return wk.write_house(tmp_path / "world")


# ---- graph -----------------------------------------------------------------------------------

def test_graph_nodes_edges_and_weights(root: Path) -> None:
    s = World(root).scan(SCAN)
    # 13 viewpoints in the file, x0 is included: false -> 12 nodes; its h0-x0 link is dropped.
    assert set(s.viewpoints) == set(wk.HOUSE.positions)
    assert s.viewpoints["x0"].included is False
    assert "x0" not in s.graph
    assert s.graph.number_of_nodes() == 12
    assert s.graph.number_of_edges() == 13
    # Weights are the planar distances of the sketch in worldkit (all z = 1.5).
    expected = {("h0", "h1"): 3, ("h1", "b0"): 4, ("b0", "b1"): 2, ("b1", "b2"): 4,
                ("b2", "b3"): 2, ("b3", "b0"): 4, ("h0", "k0"): 4, ("k0", "b0"): 3,
                ("k0", "k1"): 3, ("h0", "b4"): 3, ("h1", "L0"): 3, ("L0", "L1"): 3,
                ("L0", "L2"): 3}
    got = {tuple(sorted(e)): w for *e, w in s.graph.edges(data="weight")}
    assert got == {tuple(sorted(e)): float(w) for e, w in expected.items()}
    assert not s.graph.has_edge("h0", "b0")


def test_positions_from_pose_translation_and_3d_weights(tmp_path: Path) -> None:
    # (0,0,0) -> (1,2,2): |(1,2,2)| = 3; (1,2,2) -> (1,2,-2): 4; the weight is the 3D distance.
    spec = wk.ScanSpec(positions={"p": (0.0, 0.0, 0.0), "q": (1.0, 2.0, 2.0),
                                  "r": (1.0, 2.0, -2.0)},
                       edges=[("p", "q"), ("q", "r")], rooms={"p": "a", "q": "a", "r": "a"},
                       heights={"q": 1.25})
    root = wk.write_world(tmp_path, {"s3": spec})
    s = World(root).scan("s3")
    assert s.viewpoints["q"].position == (1.0, 2.0, 2.0)
    assert s.viewpoints["q"].height == 1.25
    assert s.viewpoints["q"].pose == tuple(wk.pose(1.0, 2.0, 2.0))
    assert s.graph.edges["p", "q"]["weight"] == pytest.approx(3.0)
    assert s.graph.edges["q", "r"]["weight"] == pytest.approx(4.0)


def test_scans_listed_by_scans_txt(root: Path) -> None:
    assert World(root).scan_ids == [SCAN]


# ---- rooms -----------------------------------------------------------------------------------

def test_rooms_are_components_of_same_type_viewpoints(root: Path) -> None:
    s = World(root).scan(SCAN)
    rooms = {rid: set(r.viewpoints) for rid, r in s.rooms.items()}
    # Two bedroom components: {b0..b3} and {b4}, numbered by smallest id (b0 < b4).
    assert rooms == {"house1/b0": {"b0", "b1", "b2", "b3"}, "house1/b1": {"b4"},
                     "house1/h0": {"h0", "h1"}, "house1/k0": {"k0", "k1"},
                     "house1/l0": {"L0", "L1", "L2"}}
    assert s.rooms["house1/b1"].region == "b"
    assert s.rooms["house1/b1"].region_name == "bedroom"
    assert s.room("b2").id == "house1/b0"
    assert s.room("b4").id == "house1/b1"
    # x0 has a label but is not in the graph, so it belongs to no room.
    assert "x0" not in s.room_of
    with pytest.raises(KeyError, match="x0"):
        s.room("x0")


def test_region_index_order(root: Path) -> None:
    # Index 10 is 'k' (kitchen) and 11 'l' (living room) in region_label.txt.
    panos = wk.read_json(wk.panos_path(root))
    assert panos[SCAN]["k0"] == 10 and panos[SCAN]["L0"] == 11
    s = World(root).scan(SCAN)
    assert s.rooms["house1/k0"].region_name == "kitchen"
    assert s.rooms["house1/l0"].region_name == "living room"


def test_room_types_split_by_a_different_type_between(tmp_path: Path) -> None:
    # a1 - h - a2 on a line: the two bathrooms are not adjacent -> two rooms, although the
    # three viewpoints form one connected graph.
    spec = wk.ScanSpec(positions={"a1": (0, 0, 0), "hh": (1, 0, 0), "a2": (2, 0, 0)},
                       edges=[("a1", "hh"), ("hh", "a2")],
                       rooms={"a1": "a", "hh": "h", "a2": "a"})
    s = World(wk.write_world(tmp_path, {"line": spec})).scan("line")
    assert {rid: set(r.viewpoints) for rid, r in s.rooms.items()} == {
        "line/a0": {"a1"}, "line/a1": {"a2"}, "line/h0": {"hh"}}


# ---- object visibility -----------------------------------------------------------------------

def test_sightings_and_empty_visible_pos(root: Path) -> None:
    s = World(root).scan(SCAN)
    # b1's file lists 2 (views 3, 15) and 7 with visible_pos [] -> only 2 is a sighting.
    assert set(s.sightings["b1"]) == {"2"}
    assert s.objects_visible("b1") == frozenset({"2"})
    assert s.viewpoints_seeing("7") == frozenset()
    lamp = s.sightings["b1"]["2"]
    assert (lamp.obj_id, lamp.name, lamp.views) == ("2", "lamp", (3, 15))
    assert lamp.boxes == ((13.0, 20.0, 30.0, 40.0), (25.0, 20.0, 30.0, 40.0))
    assert s.viewpoints_seeing("3") == frozenset({"h1", "b2"})
    assert s.objects_visible("h0") == frozenset()  # no BBox file at all
    assert "h0" not in s.visibility
    assert s.visibility["b2"] == frozenset({"3", "4"})
    assert s.object_names()["9"] == "fridge"
    assert "7" not in s.object_names()


def test_bbox_file_only_empty_entries_is_no_sighting(tmp_path: Path) -> None:
    spec = wk.ScanSpec(positions={"p": (0, 0, 0), "q": (1, 0, 0)}, edges=[("p", "q")],
                       rooms={"p": "a", "q": "a"}, objects={"p": {"5": ("cup", [])}})
    s = World(wk.write_world(tmp_path, {"s": spec})).scan("s")
    assert "p" not in s.sightings
    assert s.objects_visible("p") == frozenset()


# ---- episodes --------------------------------------------------------------------------------

def test_reverie_episodes_and_found_only_episodes(tmp_path: Path) -> None:
    w = World(wk.write_house(tmp_path, with_vlnnf=False))
    rev = w.reverie_episodes("val_unseen")
    assert [e.id for e in rev] == ["1_2", "2_9", "3_5", "4_11"]
    assert rev[0].path == ("h0", "h1", "b0", "b1") and rev[0].obj_id == "2"
    assert rev[0].path_id == 1
    eps = w.episodes("val_unseen")
    # One FOUND episode per instruction: 2 + 1 + 1 + 1.
    assert [e.instr_id for e in eps] == ["1_2_0", "1_2_1", "2_9_0", "3_5_0", "4_11_0"]
    assert {e.label for e in eps} == {Decision.FOUND}
    assert eps[1].instruction == "the lamp in the bedroom"
    assert eps[1].goal == "b1" and eps[1].start == "h0"
    assert w.splits() == ["val_unseen"]


def test_vlnnf_dataset(root: Path) -> None:
    eps = {e.instr_id: e for e in World(root).episodes("val_unseen")}
    assert len(eps) == 7
    nf = eps["1_2_0_nf"]
    assert nf.label is Decision.NOT_FOUND and nf.pair_id == "1_2_0" and nf.obj_id == "2"
    assert nf.reverie_id == "1_2" and nf.target == "piano"
    assert eps["2_9_0"].protocol is Protocol.LOCALIZED and eps["2_9_0"].has_landmark is True
    assert json.loads(nf.provenance) == {"by": "worldkit"}


def test_check_counts(root: Path) -> None:
    s = World(root).check()
    assert (s.scans, s.viewpoints, s.edges, s.rooms) == (1, 12, 13, 5)
    assert s.episodes == {"val_unseen": 4}
    assert s.instructions == {"val_unseen": 5}
    assert s.vlnnf_episodes == {"val_unseen": 7}
    # h1 b0 b1 b2 b3 k0 k1 L1 L2 see something; objects 1 2 3 4 9 11..17 (7 is no sighting).
    assert s.viewpoints_with_objects == 9
    assert s.objects == 12
    # 3_5's target 5 is seen nowhere: a warning, not an error.
    assert s.warnings == ("val_unseen: 1 episodes whose goal viewpoint does not list the "
                          "target object in its BBox file",)


def test_unknown_split_names_available(root: Path) -> None:
    with pytest.raises(WorldError, match="REVERIE_train.json.*available: val_unseen"):
        World(root).reverie_episodes("train")


def test_world_folder_missing(tmp_path: Path) -> None:
    with pytest.raises(WorldError, match="world folder not found"):
        World(tmp_path / "nope")


# ---- malformed inputs ------------------------------------------------------------------------

def _names(e: pytest.ExceptionInfo[WorldError], file: Path, *parts: str) -> None:
    msg = str(e.value)
    assert msg.startswith(str(file)), msg
    for p in parts:
        assert p in msg, (p, msg)


def _edit_conn(root: Path, fn) -> Path:
    p = wk.conn_path(root, SCAN)
    data = wk.read_json(p)
    fn(data)
    wk.write_json(p, data)
    return p


def _edit_reverie(root: Path, fn) -> Path:
    p = wk.reverie_path(root, "val_unseen")
    data = wk.read_json(p)
    fn(data)
    wk.write_json(p, data)
    return p


def test_bad_json(root: Path) -> None:
    p = wk.conn_path(root, SCAN)
    p.write_text('[{"image_id": "h0",')
    with pytest.raises(WorldError) as e:
        World(root).scan(SCAN)
    _names(e, p, "scan house1", "bad JSON")
    assert e.value.file == str(p) and e.value.scan == SCAN


def test_bad_json_reverie(root: Path) -> None:
    p = wk.reverie_path(root, "val_unseen")
    p.write_text("[")
    with pytest.raises(WorldError) as e:
        World(root).reverie_episodes("val_unseen")
    _names(e, p, "bad JSON")


def test_missing_scan_file(root: Path) -> None:
    (root / "mp3d" / "connectivity" / "scans.txt").write_text(f"{SCAN}\nghost\n")
    with pytest.raises(WorldError) as e:
        World(root).check()
    _names(e, wk.conn_path(root, "ghost"), "scan ghost", "missing scan")


def test_episode_on_unlisted_scan(root: Path) -> None:
    p = _edit_reverie(root, lambda d: d[2].update(scan="ghost"))
    with pytest.raises(WorldError) as e:
        World(root).check()
    _names(e, p, "scan ghost", "episode 3_5", "missing scan")


def test_asymmetric_unobstructed(root: Path) -> None:
    ids = list(wk.HOUSE.positions)

    def one_way(d):  # h0 -> b0 linked, b0 -> h0 not
        d[ids.index("h0")]["unobstructed"][ids.index("b0")] = True

    p = _edit_conn(root, one_way)
    with pytest.raises(WorldError) as e:
        World(root).scan(SCAN)
    _names(e, p, "scan house1", "viewpoint h0", "asymmetric", "b0")
    assert e.value.viewpoint == "h0"


@pytest.mark.parametrize(("field", "value", "what"), [
    ("pose", [0.0] * 15, "pose"),
    ("pose", [0.0] * 15 + ["1"], "pose"),
    ("included", 1, "included"),
    ("height", "tall", "height"),
    ("unobstructed", [False] * 3, "unobstructed"),
    ("visible", [0] * 13, "visible"),
])
def test_connectivity_wrong_types(root: Path, field: str, value: object, what: str) -> None:
    ids = list(wk.HOUSE.positions)
    p = _edit_conn(root, lambda d: d[ids.index("b1")].update({field: value}))
    with pytest.raises(WorldError) as e:
        World(root).scan(SCAN)
    _names(e, p, "scan house1", "viewpoint b1", what)


def test_duplicate_viewpoint_id(root: Path) -> None:
    ids = list(wk.HOUSE.positions)
    p = _edit_conn(root, lambda d: d[ids.index("b1")].update(image_id="b0"))
    with pytest.raises(WorldError) as e:
        World(root).scan(SCAN)
    _names(e, p, "scan house1", "viewpoint b0", "duplicate")


@pytest.mark.parametrize(("field", "value", "what"), [
    ("heading", "north", "heading"),
    ("heading", True, "heading"),
    ("objId", True, "objId"),
    ("objId", 2.5, "objId"),
    ("path", [], "path"),
    ("path", ["h0", 3], "path"),
    ("instructions", [], "instructions"),
    ("instructions", ["   "], "instructions"),
    ("path_id", "1", "path_id"),
])
def test_reverie_wrong_types(root: Path, field: str, value: object, what: str) -> None:
    p = _edit_reverie(root, lambda d: d[0].update({field: value}))
    with pytest.raises(WorldError) as e:
        World(root).reverie_episodes("val_unseen")
    _names(e, p, "scan house1", "episode 1_2", what)
    assert e.value.episode == "1_2"


def test_duplicate_episode_id(root: Path) -> None:
    p = _edit_reverie(root, lambda d: d[1].update(id="1_2"))
    with pytest.raises(WorldError) as e:
        World(root).reverie_episodes("val_unseen")
    _names(e, p, "episode 1_2", "duplicate")


def test_unknown_viewpoint_in_reverie_path(root: Path) -> None:
    p = _edit_reverie(root, lambda d: d[3].update(path=["h0", "h1", "nowhere", "L1"]))
    with pytest.raises(WorldError) as e:
        World(root).check()
    _names(e, p, "scan house1", "viewpoint nowhere", "episode 4_11", "unknown viewpoint")


def test_excluded_viewpoint_in_reverie_path(root: Path) -> None:
    # x0 is in the connectivity file, but included: false -> not a graph viewpoint.
    p = _edit_reverie(root, lambda d: d[2].update(path=["x0", "h0", "b4"]))
    with pytest.raises(WorldError) as e:
        World(root).check()
    _names(e, p, "viewpoint x0", "episode 3_5")


def test_reverie_path_step_not_an_edge(root: Path) -> None:
    p = _edit_reverie(root, lambda d: d[0].update(path=["h0", "b0", "b1"]))
    with pytest.raises(WorldError) as e:
        World(root).check()
    _names(e, p, "scan house1", "viewpoint h0", "episode 1_2", "h0 -> b0", "not an edge")


def test_room_label_for_unknown_viewpoint(root: Path) -> None:
    p = wk.panos_path(root)
    panos = wk.read_json(p)
    panos[SCAN]["ghostvp"] = 1
    wk.write_json(p, panos)
    with pytest.raises(WorldError) as e:
        World(root).scan(SCAN)
    _names(e, p, "scan house1", "viewpoint ghostvp")


def test_room_label_index_out_of_range(root: Path) -> None:
    p = wk.panos_path(root)
    panos = wk.read_json(p)
    panos[SCAN]["b2"] = 31  # 31 codes: 0..30
    wk.write_json(p, panos)
    with pytest.raises(WorldError) as e:
        World(root).scan(SCAN)
    _names(e, p, "scan house1", "viewpoint b2", "0..30")


def test_scan_without_room_labels(root: Path) -> None:
    p = wk.panos_path(root)
    wk.write_json(p, {})
    with pytest.raises(WorldError) as e:
        World(root).scan(SCAN)
    _names(e, p, "scan house1", "no room labels")


def test_bbox_file_keyed_by_another_viewpoint(root: Path) -> None:
    p = root / "reverie" / "BBox" / f"{SCAN}_b3.json"
    wk.write_json(p, {"b2": {"4": {"name": "rug", "visible_pos": [0], "bbox2d": [[0, 0, 1, 1]]}}})
    with pytest.raises(WorldError) as e:
        World(root).scan(SCAN)
    _names(e, p, "scan house1", "viewpoint b3")


def test_bbox_views_out_of_range(root: Path) -> None:
    p = root / "reverie" / "BBox" / f"{SCAN}_b3.json"
    wk.write_json(p, {"b3": {"4": {"name": "rug", "visible_pos": [36], "bbox2d": [[0, 0, 1, 1]]}}})
    with pytest.raises(WorldError) as e:
        World(root).scan(SCAN)
    _names(e, p, "scan house1", "viewpoint b3", "object 4", "0..35")


def test_bbox_box_count_mismatch(root: Path) -> None:
    p = root / "reverie" / "BBox" / f"{SCAN}_b3.json"
    wk.write_json(p, {"b3": {"4": {"name": "rug", "visible_pos": [0, 1],
                                   "bbox2d": [[0, 0, 1, 1]]}}})
    with pytest.raises(WorldError) as e:
        World(root).scan(SCAN)
    _names(e, p, "viewpoint b3", "bbox2d")


def _edit_vlnnf(root: Path, fn) -> Path:
    p = wk.vlnnf_path(root, "val_unseen")
    data = wk.read_json(p)
    fn(data)
    wk.write_json(p, data)
    return p


def test_vlnnf_duplicate_instr_id(root: Path) -> None:
    p = _edit_vlnnf(root, lambda d: d[1].update(instr_id="1_2_0"))
    with pytest.raises(WorldError) as e:
        World(root).episodes("val_unseen")
    _names(e, p, "episode 1_2_0", "duplicate")


@pytest.mark.parametrize(("field", "value", "what"), [
    ("label", "MAYBE", "MAYBE"),
    ("protocol", "tsp", "tsp"),
    ("obj_id", 2, "obj_id"),
    ("heading", "0", "heading"),
    ("start", "h1", "start"),
    ("has_landmark", "yes", "has_landmark"),
])
def test_vlnnf_wrong_fields(root: Path, field: str, value: object, what: str) -> None:
    p = _edit_vlnnf(root, lambda d: d[3].update({field: value}))
    with pytest.raises(WorldError) as e:
        World(root).episodes("val_unseen")
    _names(e, p, "episode 2_9_0_nf", what)


def test_vlnnf_path_step_not_an_edge(root: Path) -> None:
    p = _edit_vlnnf(root, lambda d: d[5].update(path=["h0", "L0", "L1"]))
    with pytest.raises(WorldError) as e:
        World(root).check()
    _names(e, p, "scan house1", "viewpoint h0", "episode 4_11_0", "h0 -> L0")


# ---- geometry --------------------------------------------------------------------------------

def test_heading_of_neighbour_due_plus_x_is_plus_90() -> None:
    # Heading 0 faces +y and grows clockwise seen from above, toward +x.
    h, e, d = relative_heading_elevation((0, 0, 0), (2, 0, 0), heading=0.0)
    assert h == pytest.approx(math.pi / 2) and e == pytest.approx(0.0) and d == pytest.approx(2)
    # Due -x is -90 deg relative (wrapped into [-pi, pi)), and +270 deg absolute.
    assert relative_heading_elevation((0, 0, 0), (-1, 0, 0), 0.0)[0] == pytest.approx(-math.pi / 2)
    assert absolute_heading_elevation((0, 0, 0), (-1, 0, 0))[0] == pytest.approx(3 * math.pi / 2)
    # Facing +x, a neighbour due +y is 90 deg to the left.
    assert relative_heading_elevation((0, 0, 0), (0, 5, 0), math.pi / 2)[0] == pytest.approx(
        -math.pi / 2)
    # Straight behind wraps to -pi.
    assert relative_heading_elevation((0, 0, 0), (0, -1, 0), 0.0)[0] == pytest.approx(-math.pi)


def test_elevation_of_a_point_above_is_positive() -> None:
    # 3 m ahead, 4 m up: elevation atan2(4, 3), distance 5.
    h, e, d = relative_heading_elevation((1, 1, 1), (1, 4, 5), heading=0.0)
    assert e == pytest.approx(math.atan2(4, 3)) and e > 0
    assert d == pytest.approx(5.0) and h == pytest.approx(0.0)
    # Relative to a camera already looking up 30 deg.
    assert relative_heading_elevation((0, 0, 0), (0, 1, 1), 0.0, math.radians(30))[1] == \
        pytest.approx(math.radians(15))
    assert relative_heading_elevation((0, 0, 2), (1, 0, 0), 0.0)[1] < 0


def test_wrap_angle_range() -> None:
    assert wrap_angle(math.pi) == pytest.approx(-math.pi)
    assert wrap_angle(3 * math.pi / 2) == pytest.approx(-math.pi / 2)
    assert wrap_angle(-math.pi / 2) == pytest.approx(-math.pi / 2)
    assert wrap_angle(7 * math.pi) == pytest.approx(-math.pi)


def test_view_index_round_trip_all_36() -> None:
    seen = set()
    for i in range(36):
        h, e = view_heading_elevation(i)
        assert view_index(h, e) == i
        # Index = elevation row * 12 + heading column: row 0 looks down 30 deg.
        assert h == pytest.approx((i % 12) * math.radians(30))
        assert e == pytest.approx(math.radians(-30 + 30 * (i // 12)))
        seen.add((round(h, 6), round(e, 6)))
    assert len(seen) == 36
    assert view_index(math.radians(359), 0.0) == 12  # nearest heading column wraps to 0
    assert view_index(math.radians(44), math.radians(20)) == 24 + 1
    with pytest.raises(ValueError):
        view_heading_elevation(36)


def test_episodes_are_read_again_when_their_file_changes(small_world: Path,
                                                          tmp_path: Path) -> None:
    import shutil

    root = Path(shutil.copytree(small_world, tmp_path / "world"))
    w = World(root, "fixture")
    first = w.episodes("val_unseen")
    first.clear()  # a caller's list: the world's own copy is untouched
    again = w.episodes("val_unseen")
    assert again and again == World(root, "fixture").episodes("val_unseen")
    # the dataset file is rewritten without its first episode: the next read sees it
    path = w.episodes_file("val_unseen")
    items = json.loads(path.read_text())
    path.write_text(json.dumps(items[1:]))
    assert [e.instr_id for e in w.episodes("val_unseen")] == [e.instr_id for e in again[1:]]
