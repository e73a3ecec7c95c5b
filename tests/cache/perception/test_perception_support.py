"""Shared set-up of the perception-cache tests (imported by the other test_perception_* files).

One small fixture world per test session, built into pytest's temporary folder; tests use its
smallest scans so the whole perception suite stays fast on two cores.
"""

from __future__ import annotations

import os
from pathlib import Path

import pytest
from where import REPO

_MEMO: dict[str, object] = {}

REAL_DATA = Path(os.environ.get("HARNESS_REAL_DATA",
                                REPO.parent / "shared" / "data"))


def fixture_world_root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    if "root" not in _MEMO:
        from fixtures.generate import build_fixture_world

        _MEMO["root"] = build_fixture_world(tmp_path_factory.mktemp("perception-world") / "w",
                                            "small", 0)
    return _MEMO["root"]  # type: ignore[return-value]


def fixture_world(tmp_path_factory: pytest.TempPathFactory):  # type: ignore[no-untyped-def]
    from harness.world import World

    if "world" not in _MEMO:
        _MEMO["world"] = World(fixture_world_root(tmp_path_factory), "fixture")
    return _MEMO["world"]


def smallest_scans(world, n: int = 1) -> list[str]:  # type: ignore[no-untyped-def]
    """The n scans with the fewest included viewpoints (ties by id)."""
    return sorted(world.scan_ids, key=lambda s: (world.scan(s).graph.number_of_nodes(), s))[:n]


def sub_world(tmp_path_factory: pytest.TempPathFactory, n_viewpoints: int = 3):  # type: ignore[no-untyped-def]
    """A world holding only the first ``n_viewpoints`` (in breadth-first order) of the smallest
    scan, written in the real formats: for the slow hf models, whose outputs are noise anyway."""
    import json
    import shutil

    import networkx as nx

    from harness.world import World

    key = f"sub{n_viewpoints}"
    if key in _MEMO:
        return _MEMO[key]
    src = fixture_world(tmp_path_factory)
    scan = smallest_scans(src, 1)[0]
    g = src.scan(scan).graph
    keep = list(nx.bfs_tree(g, min(g.nodes)))[:n_viewpoints]
    root = tmp_path_factory.mktemp("sub-world") / "w"
    conn_src = Path(src.root) / "mp3d" / "connectivity" / f"{scan}_connectivity.json"
    conn = json.loads(conn_src.read_text())
    idx = [i for i, e in enumerate(conn) if e["image_id"] in keep]
    out = []
    for i in idx:
        e = dict(conn[i])
        e["visible"] = [e["visible"][j] for j in idx]
        e["unobstructed"] = [e["unobstructed"][j] for j in idx]
        out.append(e)
    (root / "mp3d" / "connectivity").mkdir(parents=True)
    (root / "mp3d" / "connectivity" / f"{scan}_connectivity.json").write_text(json.dumps(out))
    (root / "mp3d" / "connectivity" / "scans.txt").write_text(scan + "\n")
    (root / "orist").mkdir()
    shutil.copy(Path(src.root) / "orist" / "region_label.txt", root / "orist")
    panos = json.loads((Path(src.root) / "orist" / "house_panos_gt.json").read_text())
    (root / "orist" / "house_panos_gt.json").write_text(json.dumps(
        {scan: {v: c for v, c in panos[scan].items() if v in keep}}))
    (root / "reverie" / "BBox").mkdir(parents=True)
    for v in keep:
        f = Path(src.root) / "reverie" / "BBox" / f"{scan}_{v}.json"
        if f.exists():
            shutil.copy(f, root / "reverie" / "BBox")
    (root / "geometry").mkdir()
    shutil.copy(Path(src.root) / "geometry" / f"{scan}.json", root / "geometry")
    _MEMO[key] = World(root, "fixture")
    return _MEMO[key]


def tiny_models(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    if "models" not in _MEMO:
        from cache.perception.hf_tiny import build_tiny_models

        _MEMO["models"] = build_tiny_models(tmp_path_factory.mktemp("tiny-models"))
    return _MEMO["models"]  # type: ignore[return-value]


def real_world():  # type: ignore[no-untyped-def]
    if not (REAL_DATA / "mp3d" / "connectivity").is_dir():
        pytest.skip(f"real REVERIE/MP3D data not found at {REAL_DATA}")
    from harness.world import World

    if "real" not in _MEMO:
        _MEMO["real"] = World(REAL_DATA, "reverie")
    return _MEMO["real"]


def test_support_world_builds(tmp_path_factory: pytest.TempPathFactory) -> None:
    w = fixture_world(tmp_path_factory)
    assert (Path(w.root) / "geometry").is_dir()
    assert len(smallest_scans(w, 2)) == 2
