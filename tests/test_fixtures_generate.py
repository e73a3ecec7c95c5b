"""The fixture world generator: determinism, atomic writes, and the real-format invariants.

Every invariant is checked from the written files themselves (connectivity, BBox, REVERIE,
ORIST, VLN-NF) with independent code (networkx, plain geometry), the way a loader of the real
data would see them; `geometry/<scan>.json` supplies room instances where the real data has none.
"""

from __future__ import annotations

import json
import math
import os
import re
import subprocess
import sys
from pathlib import Path
from typing import Any

import networkx as nx
import numpy as np
import pytest

import fixtures.generate as gen
from fixtures import (
    FIXTURE_SIZES,
    CameraModel,
    build_fixture_world,
    default_world_dir,
    load_geometry,
    true_clearance,
)

# ../shared/data beside the checkout (here and in CI), or HARNESS_REAL_DATA; optional here.
REAL_DATA = Path(os.environ.get("HARNESS_REAL_DATA",
                                Path(__file__).resolve().parents[2] / "shared" / "data"))
SPLITS = ("train", "val_seen", "val_unseen")


@pytest.fixture(scope="module")
def world(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return build_fixture_world(tmp_path_factory.mktemp("a") / "fixture-small-s0", "small", 0)


def _tree(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def _json(path: Path) -> Any:
    return json.loads(path.read_text())


def _scans(root: Path) -> list[str]:
    return (root / "mp3d" / "connectivity" / "scans.txt").read_text().split()


def _conn(root: Path, scan: str) -> list[dict[str, Any]]:
    return _json(root / "mp3d" / "connectivity" / f"{scan}_connectivity.json")


def _bbox(root: Path, scan: str, vp: str) -> dict[str, Any]:
    doc = _json(root / "reverie" / "BBox" / f"{scan}_{vp}.json")
    assert list(doc) == [vp]
    return doc[vp]


def _graph(conn: list[dict[str, Any]]) -> nx.Graph:
    g = nx.Graph()
    ids = [c["image_id"] for c in conn]
    pos = [np.array(c["pose"]).reshape(4, 4)[:3, 3] for c in conn]
    for i, c in enumerate(conn):
        if c["included"]:
            g.add_node(ids[i])
        for j, u in enumerate(c["unobstructed"]):
            if u and j > i:
                g.add_edge(ids[i], ids[j], weight=float(np.linalg.norm(pos[i] - pos[j])))
    return g


# --- determinism and writing -------------------------------------------------------------------

@pytest.mark.slow
def test_same_seed_gives_byte_identical_files(world: Path, tmp_path: Path) -> None:
    # in another process with another string-hash seed: no set or dict order may leak out
    again = tmp_path / "again"
    code = ("import sys; from pathlib import Path; from fixtures import build_fixture_world; "
            "build_fixture_world(Path(sys.argv[1]), 'small', 0)")
    env = {**os.environ, "PYTHONHASHSEED": "12345"}
    subprocess.run([sys.executable, "-c", code, str(again)], check=True, env=env,
                   cwd=Path(__file__).resolve().parents[1])
    a, b = _tree(world), _tree(again)
    assert sorted(a) == sorted(b)
    assert [k for k in a if a[k] != b[k]] == []


def test_different_seed_gives_a_different_world(world: Path, tmp_path: Path) -> None:
    other = build_fixture_world(tmp_path / "s1", "small", 1)
    assert set(_scans(other)).isdisjoint(_scans(world))
    assert _json(other / "fixture.json")["seed"] == 1


@pytest.mark.slow
def test_build_is_atomic_and_replaces_an_old_world(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    out = tmp_path / "w"

    def crash(root: Path, spec: object, seed: int) -> None:
        (root / "half.json").write_text("{}")
        raise RuntimeError("disk full")

    monkeypatch.setattr(gen, "_write_world", crash)
    with pytest.raises(RuntimeError, match="disk full"):
        build_fixture_world(out, "small", 0)
    assert list(tmp_path.iterdir()) == []  # neither the world nor its temporary folder
    monkeypatch.undo()
    out.mkdir()
    (out / "stale.txt").write_text("old")
    assert build_fixture_world(out, "small", 0) == out
    assert not (out / "stale.txt").exists() and (out / "fixture.json").is_file()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["w"]


def test_sizes_and_default_dir() -> None:
    assert default_world_dir(Path("/c"), "paper", 3) == Path("/c/worlds/fixture-paper-s3")
    paper = FIXTURE_SIZES["paper"]
    assert (paper.val_unseen_scans, paper.pairs[2]) == (10, 718)  # the paper's Table 1
    with pytest.raises(ValueError, match="unknown fixture size"):
        build_fixture_world(Path("/nonexistent/x"), "huge", 0)


# --- file layout -------------------------------------------------------------------------------

def test_layout_is_the_real_datas(world: Path) -> None:
    scans = _scans(world)
    assert scans == sorted(scans, key=str.lower)
    for scan in scans:
        assert re.fullmatch(r"[0-9A-Za-z]{11}", scan)
        assert (world / "geometry" / f"{scan}.json").is_file()
        for c in _conn(world, scan):
            assert (world / "reverie" / "BBox" / f"{scan}_{c['image_id']}.json").is_file()
    for split in SPLITS:
        assert (world / "reverie" / "data_v2" / f"REVERIE_{split}.json").is_file()
        assert (world / "vlnnf" / f"VLNNF_{split}.json").is_file()
    for name in ("region_label.txt", "house_panos_gt.json", "room_regions.json"):
        assert (world / "orist" / name).is_file()
    if REAL_DATA.is_dir():  # same top-level folders as the real data
        real = {p.name for p in REAL_DATA.iterdir() if p.is_dir()}
        assert real <= {p.name for p in world.iterdir() if p.is_dir()}


def test_region_labels(world: Path) -> None:
    lines = (world / "orist" / "region_label.txt").read_text().split("\n")
    assert len(lines) == 31
    assert lines[:3] == ["a,bathroom", "b,bedroom", "c,closet"]
    assert lines[17] == "s,stairs" and lines[-1] == "-,no-label"
    real = REAL_DATA / "orist" / "region_label.txt"
    if real.is_file():
        assert (world / "orist" / "region_label.txt").read_bytes() == real.read_bytes()


def test_fixture_json_counts(world: Path) -> None:
    meta = _json(world / "fixture.json")
    assert (meta["size"], meta["seed"], meta["generator_version"]) == ("small", 0, gen.GENERATOR_VERSION)
    for split in SPLITS:
        rev = _json(world / "reverie" / "data_v2" / f"REVERIE_{split}.json")
        nf = _json(world / "vlnnf" / f"VLNNF_{split}.json")
        c = meta["counts"][split]
        assert c["reverie_episodes"] == len(rev) and c["vlnnf_episodes"] == len(nf)
        assert c["instructions"] == sum(len(e["instructions"]) for e in rev) == c["pairs"]
        assert 15 <= len(rev) <= 30
    for scan in meta["scans"]:
        assert 15 <= len(_conn(world, scan)) <= 50


# --- navigation graph ----------------------------------------------------------------------------

def test_connectivity_invariants(world: Path) -> None:
    for scan in _scans(world):
        conn = _conn(world, scan)
        n = len(conn)
        unob = np.array([c["unobstructed"] for c in conn])
        vis = np.array([c["visible"] for c in conn])
        inc = np.array([c["included"] for c in conn])
        assert unob.shape == vis.shape == (n, n)
        assert (unob == unob.T).all(), scan
        assert not unob.diagonal().any() and not vis.diagonal().any()
        assert (vis | ~unob).all(), f"{scan}: an edge without line of sight"
        assert not unob[~inc].any(), f"{scan}: an excluded viewpoint has edges"
        ids = [c["image_id"] for c in conn]
        assert len(set(ids)) == n and all(re.fullmatch(r"[0-9a-f]{32}", i) for i in ids)
        g = _graph(conn)
        assert nx.is_connected(g), f"{scan}: included viewpoints are not one component"
        geom = load_geometry(world, scan)
        for c, v in zip(conn, geom.viewpoints, strict=True):
            pose = np.array(c["pose"]).reshape(4, 4)
            assert np.allclose(pose[:3, :3] @ pose[:3, :3].T, np.eye(3))
            assert np.allclose(pose[3], [0, 0, 0, 1])
            assert np.allclose(pose[:3, 3], [v.floor[0], v.floor[1], v.floor[2] + c["height"]])
            assert 1.4 < c["height"] < 1.7 and c["image_id"] == v.id
    assert any(not c["included"] for scan in _scans(world) for c in _conn(world, scan))


def _crosses_opening(p: np.ndarray, q: np.ndarray, door: Any) -> bool:
    """Whether the floor segment p->q crosses the door's wall line inside its opening."""
    ax = 0 if abs(door.a[1] - door.b[1]) < 1e-9 else 1  # 0: the wall runs along x
    c = door.a[1] if ax == 0 else door.a[0]
    across = 1 - ax
    if (p[across] - c) * (q[across] - c) >= 0:
        return False
    t = (c - p[across]) / (q[across] - p[across])
    u = p[ax] + t * (q[ax] - p[ax])
    lo, hi = sorted((door.a[ax], door.b[ax]))
    return lo + 0.06 < u < hi - 0.06  # between the jambs


def test_edges_are_in_room_or_through_a_door_or_on_stairs(world: Path) -> None:
    for scan in _scans(world):
        conn = _conn(world, scan)
        geom = load_geometry(world, scan)
        stair_rooms = {s.lower_room for s in geom.stairs} | {s.upper_room for s in geom.stairs}
        for i, c in enumerate(conn):
            for j in np.flatnonzero(c["unobstructed"]):
                a, b = geom.viewpoints[i], geom.viewpoints[int(j)]
                p, q = np.array(a.floor[:2]), np.array(b.floor[:2])
                if a.room == b.room:
                    assert np.linalg.norm(p - q) < 3.0 + 1.5, (scan, a.id, b.id)
                elif {a.room, b.room} <= stair_rooms:
                    continue
                else:
                    doors = [d for d in geom.doors if set(d.rooms) == {a.room, b.room}]
                    assert any(_crosses_opening(p, q, d) for d in doors), (scan, a.id, b.id)


def test_no_door_joins_two_rooms_of_one_type(world: Path) -> None:
    panos = _json(world / "orist" / "house_panos_gt.json")
    for scan in _scans(world):
        geom = load_geometry(world, scan)
        for d in geom.doors:
            ra, rb = (geom.room(r) for r in d.rooms)
            assert ra.region != rb.region, (scan, d.id)
        # seen from the real-format files alone: room instances are the connected components of
        # same-type viewpoints, and they are exactly the geometry's rooms (a stairwell's two
        # stacked rooms form one)
        g = _graph(_conn(world, scan))
        same = nx.Graph()
        same.add_nodes_from(g.nodes)
        same.add_edges_from((a, b) for a, b in g.edges if panos[scan][a] == panos[scan][b])
        rooms = {frozenset(geom.viewpoint(v).room for v in comp)
                 for comp in nx.connected_components(same)}
        stair = frozenset(r for s in geom.stairs for r in (s.lower_room, s.upper_room))
        expected = {frozenset([r.id]) for r in geom.rooms if r.id not in stair}
        assert rooms == expected | ({stair} if stair else set()), scan


def test_house_panos_gt_names_each_viewpoints_room_type(world: Path) -> None:
    panos = _json(world / "orist" / "house_panos_gt.json")
    codes = [line.split(",")[0] for line in (world / "orist" / "region_label.txt").read_text().split("\n")]
    assert sorted(panos) == sorted(_scans(world))
    for scan in _scans(world):
        geom = load_geometry(world, scan)
        assert {v.id: codes.index(geom.room(v.room).region) for v in geom.viewpoints} == panos[scan]


# --- objects -----------------------------------------------------------------------------------

def _corners(box: Any) -> np.ndarray:
    return np.array([[box.max[0] if i & 4 else box.min[0], box.max[1] if i & 2 else box.min[1],
                      box.max[2] if i & 1 else box.min[2]] for i in range(8)])


def test_bbox_entries_are_true_projections(world: Path) -> None:
    checked = 0
    for scan in _scans(world):
        geom = load_geometry(world, scan)
        seen_from_own_room = set()
        for vp in geom.viewpoints:
            for oid, e in _bbox(world, scan, vp.id).items():
                o = geom.object(oid)
                assert e["name"] == o.name
                if o.room == vp.room:
                    seen_from_own_room.add(oid)
                cam = np.array(vp.position)
                assert np.linalg.norm(np.clip(cam, o.box.min, o.box.max) - cam) <= 5.0 + 1e-6
                views = e["visible_pos"]
                assert views == sorted(set(views)) and all(0 <= k < 36 for k in views)
                assert len(e["bbox2d"]) == len(views) and views
                corners = _corners(o.box)
                for k, (x, y, w, h) in zip(views, e["bbox2d"], strict=True):
                    assert w >= 1 and h >= 1 and x >= 0 and y >= 0 and x + w <= 640 and y + h <= 480
                    pr = CameraModel.for_view(cam, k).project(corners)
                    if pr.in_front.all() and (pr.depth > 0.05).all():
                        # the visible part lies inside the projection of the whole box
                        u = np.clip(pr.pixels[:, 0], 0, 640)
                        v = np.clip(pr.pixels[:, 1], 0, 480)
                        assert u.min() - 1 <= x and x + w <= u.max() + 1, (scan, vp.id, oid, k)
                        assert v.min() - 1 <= y and y + h <= v.max() + 1, (scan, vp.id, oid, k)
                        checked += 1
        ids = [o.id for o in geom.objects]
        assert len(ids) == len(set(ids)) and all(i.isdigit() for i in ids)
        assert seen_from_own_room == set(ids), f"{scan}: objects no viewpoint of their room sees"
    assert checked > 500


def test_bbox_sees_through_doors_but_not_walls(world: Path) -> None:
    """An object is annotated from another room only when a straight line from the camera reaches
    it through a door opening of the viewpoint's room."""
    through_doors = 0
    for scan in _scans(world):
        geom = load_geometry(world, scan)
        for vp in geom.viewpoints:
            for oid in _bbox(world, scan, vp.id):
                o = geom.object(oid)
                if o.room != vp.room and geom.room(vp.room).region != "s":
                    assert geom.doors_of(vp.room), (scan, vp.id, oid)
                    through_doors += 1
    assert through_doors > 0


# --- episodes ----------------------------------------------------------------------------------

def _splits(world: Path) -> dict[str, list[str]]:
    return _json(world / "fixture.json")["splits"]


def test_splits_are_shaped_like_the_papers(world: Path) -> None:
    sp = _splits(world)
    assert set(sp["val_seen"]) < set(sp["train"])
    assert set(sp["val_unseen"]).isdisjoint(sp["train"])
    assert sorted(sp["train"] + sp["val_unseen"]) == sorted(_scans(world))
    for split in SPLITS:
        rev = _json(world / "reverie" / "data_v2" / f"REVERIE_{split}.json")
        assert {e["scan"] for e in rev} == set(sp[split])


def test_reverie_paths_are_shortest_walks_to_a_viewpoint_seeing_the_object(world: Path) -> None:
    regions = _json(world / "orist" / "room_regions.json")
    panos = _json(world / "orist" / "house_panos_gt.json")
    graphs = {s: _graph(_conn(world, s)) for s in _scans(world)}
    geoms = {s: load_geometry(world, s) for s in _scans(world)}
    ids: list[str] = []
    starts: set[tuple[str, str, int]] = set()
    for split in SPLITS:
        for e in _json(world / "reverie" / "data_v2" / f"REVERIE_{split}.json"):
            g, geom, path, obj = graphs[e["scan"]], geoms[e["scan"]], e["path"], str(e["objId"])
            ids.append(e["id"])
            assert (e["scan"], path[0], e["objId"]) not in starts  # no episode twice, any split
            starts.add((e["scan"], path[0], e["objId"]))
            assert e["id"] == f"{e['path_id']}_{e['objId']}"
            assert 1 <= len(e["instructions"]) <= 3
            assert 0 <= e["heading"] < 2 * math.pi
            assert all(g.has_edge(a, b) for a, b in zip(path, path[1:], strict=False)), e["id"]
            assert obj in _bbox(world, e["scan"], path[-1])
            room = geom.object(obj).room
            assert geom.viewpoint(path[-1]).room == room != geom.viewpoint(path[0]).room
            goals = [v.id for v in geom.viewpoints if v.room == room and v.included
                     and obj in _bbox(world, e["scan"], v.id)]
            best = min(nx.dijkstra_path_length(g, path[0], t) for t in goals)
            length = sum(g[a][b]["weight"] for a, b in zip(path, path[1:], strict=False))
            assert length == pytest.approx(best, abs=1e-9), e["id"]
            assert regions[e["id"]] == panos[e["scan"]][path[-1]]
    assert len(ids) == len(set(ids)) == len(regions)


def _vlnnf(world: Path, split: str) -> list[dict[str, Any]]:
    return _json(world / "vlnnf" / f"VLNNF_{split}.json")


def test_vlnnf_pairs_one_found_and_one_nf_per_reverie_instruction(world: Path) -> None:
    for split in SPLITS:
        rev = {e["id"]: e for e in _json(world / "reverie" / "data_v2" / f"REVERIE_{split}.json")}
        entries = _vlnnf(world, split)
        pairs: dict[str, list[dict[str, Any]]] = {}
        for x in entries:
            pairs.setdefault(x["pair_id"], []).append(x)
        assert len(pairs) == sum(len(e["instructions"]) for e in rev.values())
        for pid, (found, nf) in pairs.items():
            r = rev[found["reverie_id"]]
            k = int(pid.rsplit("_", 1)[1])
            assert (found["label"], nf["label"]) == ("FOUND", "NOT_FOUND")
            assert found["instr_id"] == pid and nf["instr_id"] == f"{pid}_nf"
            assert found["instruction"] == r["instructions"][k]
            for key in ("reverie_id", "scan", "start", "heading", "obj_id", "path", "has_landmark",
                        "protocol"):
                assert found[key] == nf[key], (pid, key)
            assert found["start"] == r["path"][0] and found["path"] == r["path"]
            assert found["obj_id"] == str(r["objId"])
            assert found["protocol"] == ("localized" if found["has_landmark"] else "coverage")
            assert found["target"] in found["instruction"] and nf["target"] in nf["instruction"]
            assert found["target"] != nf["target"]
            assert found["provenance"]["source"] == "fixture-generator"


def _room_names(world: Path, scan: str, room: str) -> set[str]:
    geom = load_geometry(world, scan)
    return {e["name"] for v in geom.viewpoints if v.room == room
            for e in _bbox(world, scan, v.id).values()}


def test_nf_targets_are_absent_from_the_target_room(world: Path) -> None:
    n = 0
    for split in SPLITS:
        for x in _vlnnf(world, split):
            if x["label"] != "NOT_FOUND":
                continue
            geom = load_geometry(world, x["scan"])
            room = geom.viewpoint(x["path"][-1]).room
            names = _room_names(world, x["scan"], room)
            phrases = {nm.replace("#", " ") for nm in names}
            assert x["provenance"]["target_name"] not in names, x["instr_id"]
            assert x["target"] not in phrases, x["instr_id"]
            n += 1
    assert n > 100


_RELATIONS = (" beside the ", " next to the ", " near the ", " by the ")


def test_landmark_instructions_mention_a_covisible_object(world: Path) -> None:
    with_lm = without = 0
    for split in SPLITS:
        for x in _vlnnf(world, split):
            if x["label"] != "FOUND":
                continue
            text = x["instruction"]
            if not x["has_landmark"]:
                assert not any(r in text for r in _RELATIONS), x["instr_id"]
                without += 1
                continue
            geom = load_geometry(world, x["scan"])
            room = geom.viewpoint(x["path"][-1]).room
            covisible = set()
            for v in geom.viewpoints:
                if v.room != room:
                    continue
                ent = _bbox(world, x["scan"], v.id)
                if x["obj_id"] not in ent:
                    continue
                views = set(ent[x["obj_id"]]["visible_pos"])
                covisible |= {e["name"].replace("#", " ") for oid, e in ent.items()
                              if oid != x["obj_id"] and views & set(e["visible_pos"])}
            after = text.split(x["target"], 1)[1]
            assert any(f"the {c}" in after for c in covisible), x["instr_id"]
            with_lm += 1
    assert with_lm > 10 and without > 10


def test_door_edges_have_the_true_clearance_of_an_approach(world: Path) -> None:
    """Approach viewpoints stand 0.8 m in front of a door, walls are 0.1 m thick: walking toward
    the other side stops at the opening line, 0.75 m on (7 whole 10 cm steps)."""
    n = 0
    for scan in _scans(world):
        geom = load_geometry(world, scan)
        conn = _conn(world, scan)
        for i, c in enumerate(conn):
            for j in np.flatnonzero(c["unobstructed"]):
                a, b = geom.viewpoints[i], geom.viewpoints[int(j)]
                if a.room != b.room and any(set(d.rooms) == {a.room, b.room} for d in geom.doors):
                    assert true_clearance(geom, a.id, b.id) == pytest.approx(0.7), (scan, a.id)
                    n += 1
    assert n > 20


@pytest.mark.slow
def test_paper_size_world(tmp_path: Path) -> None:
    root = build_fixture_world(tmp_path / "paper", "paper", 0)
    counts = _json(root / "fixture.json")["counts"]
    assert counts["val_unseen"]["scans"] == 10
    assert counts["val_unseen"]["pairs"] == 718 and counts["val_unseen"]["vlnnf_episodes"] == 1436
    assert set(_splits(root)["val_seen"]) < set(_splits(root)["train"])
    for scan in _splits(root)["val_unseen"]:
        assert nx.is_connected(_graph(_conn(root, scan)))


def test_bbox_agrees_with_the_renderer(world: Path) -> None:
    """Two independent computations of what a view shows: the renderer's per-pixel ray casting
    and the generator's box projections. Every object the renderer draws within 5 m must be in
    that view's BBox entries, and its pixels must lie inside its bbox2d (one 160x120 render
    pixel is 4x4 BBox pixels)."""
    from fixtures import render_view

    rng = np.random.default_rng(7)
    drawn = 0
    for scan in _scans(world):
        geom = load_geometry(world, scan)
        for k in rng.choice(len(geom.viewpoints), size=4, replace=False):
            vp = geom.viewpoints[int(k)]
            ent = _bbox(world, scan, vp.id)
            cam = np.array(vp.position)
            for view in rng.choice(36, size=3, replace=False):
                r = render_view(geom, vp.id, int(view), 160, 120)
                for oid in np.unique(r.object_id[r.object_id >= 0]):
                    o = geom.object(str(oid))
                    if np.linalg.norm(np.clip(cam, o.box.min, o.box.max) - cam) > 5.0:
                        continue
                    e = ent.get(str(oid))
                    assert e is not None and int(view) in e["visible_pos"], (scan, vp.id, view, oid)
                    x, y, w, h = e["bbox2d"][e["visible_pos"].index(int(view))]
                    rows, cols = np.nonzero(r.object_id == oid)
                    assert cols.min() * 4 >= x - 4 and (cols.max() + 1) * 4 <= x + w + 4
                    assert rows.min() * 4 >= y - 4 and (rows.max() + 1) * 4 <= y + h + 4
                    drawn += 1
    assert drawn > 30
