"""The lookup turns a viewpoint's rows into objects only when it is first observed, through
numpy columns: what it serves equals the schema's row-by-row conversion of the whole shard,
value for value and type for type, whatever order the viewpoints are asked in."""

from __future__ import annotations

from pathlib import Path

import pyarrow as pa
from reachable import reachable

from cache.perception import Deferred, PerceptionCache, schema
from cache.perception.lookup import _grouped, _ranges, _Unsorted
from cache.perception.store import read_shard
from cache.perception.types import DETECTIONS, MASKS


def test_lookup_equals_the_schema_conversion(small_perception: Path) -> None:
    pc = PerceptionCache.open(small_perception, backend="sim")
    for scan in pc.scans():
        recs = {r.kind: r for r in pc.records(scan) if r.status == "ok"}
        dets = schema.detections_by_viewpoint(read_shard(pc.dir, recs[DETECTIONS]))
        masks = schema.masks_by_viewpoint(read_shard(pc.dir, recs[MASKS]))
        vps = sorted(masks)
        for vp in reversed(vps):  # not the file's order
            obs = pc.observation(scan, vp)
            want = sorted(dets.get(vp, []), key=lambda d: (d.view, d.label, -d.score))
            assert obs.detections == tuple(want)
            for d in obs.detections or ():
                assert type(d.view) is int and type(d.score) is float
                assert all(type(v) is float for v in d.box)
                assert type(d.label) is str
            assert obs.masks == tuple(masks[vp][i] for i in range(36))
            for m in obs.masks or ():
                assert all(type(v) is int for v in (m.view, m.height, m.width, *m.floor))
                assert all(type(v) is float for b in m.door_boxes for v in b)


def test_rows_of_a_viewpoint_are_found_even_out_of_order() -> None:
    t = pa.table({"viewpoint": ["b", "a", "b", "c", "a"], "view": [0, 1, 2, 3, 4]})
    try:
        _ranges(t)
        raise AssertionError("an ungrouped table must be reported")
    except _Unsorted:
        pass
    g = _grouped(t)
    r = _ranges(g)
    got = {vp: g.slice(a, b - a).column("view").to_pylist() for vp, (a, b) in r.items()}
    assert got == {"b": [0, 2], "a": [1, 4], "c": [3]}


def test_step_to_dict_is_asdict() -> None:
    from dataclasses import asdict

    from harness.runtime.trace import ModelCall, StepEvent, StepRecord

    call = ModelCall("llm", "mock", "m", "", "k" * 64, "v1", "[user]\nhi", "ok", "hit", 3, 4,
                     0.5, ("A", "B"), None)
    for step in (StepRecord(0, "vp", "-"),
                 StepRecord(2, "vp2", "move vp3", "move vp3", "retry",
                            (StepEvent("retry", "bad"), StepEvent("ok")), (call, call), "obs")):
        assert step.to_dict() == asdict(step)


def test_unread_detections_and_masks_reach_no_world_or_lookup(small_world: Path,
                                                              small_perception: Path) -> None:
    # What an agent is handed must not lead to the world (labels, targets) or to the lookup
    # holding it: the deferred builders hold the scan's rows only.
    from harness.world import World

    world = World(small_world, "fixture")
    pc = PerceptionCache.open(small_perception, backend="sim", world=world)
    scan = pc.scans()[0]
    masks_rec = next(r for r in pc.records(scan) if r.kind == MASKS and r.status == "ok")
    vp = sorted(schema.masks_by_viewpoint(read_shard(pc.dir, masks_rec)))[0]
    obs = pc.observation(scan, vp)
    assert isinstance(obs.detections, Deferred) and isinstance(obs.masks, Deferred)
    for part in (obs.detections, obs.masks):
        assert [o for o in reachable(part) if isinstance(o, World | PerceptionCache)] == []
    assert len(obs.masks) == 36  # and they still build
