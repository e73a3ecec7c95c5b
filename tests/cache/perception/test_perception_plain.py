"""What a lookup hands out is plain data about one viewpoint, and a detection's object is found
by one IoU matcher against that viewpoint's proposals, whatever the backend.

An observation's perception must lead, by its references (closures and bound methods
included, a module's globals not), to none of the scan's columns, the cache, the world, a
reader of the shards, nor to another viewpoint's rows; a detection holds what a detector
outputs (label, score, box, view) and no annotation id."""

from __future__ import annotations

import dataclasses
import gc
import types

import duckdb
import numpy as np
import pyarrow as pa
import pytest
from test_perception_support import sub_world, tiny_models

from cache.perception import PerceptionCache, PrecomputeConfig, precompute, proposals
from cache.perception.lookup import _DetectionColumns, _MaskColumns, _Rows, _ScanData
from cache.perception.proposals import (
    MIN_IOU,
    Proposal,
    ProposalIndex,
    iou,
    match,
    match_id,
    proposals_of,
)
from cache.perception.store import LazyShard
from cache.perception.types import ALL_KINDS, Detection, ViewpointPerception
from harness.world import World
from harness.world.types import Episode, Scan

FORBIDDEN = (PerceptionCache, World, Scan, Episode, _ScanData, _Rows, _DetectionColumns,
             _MaskColumns, LazyShard, pa.Table, pa.RecordBatch, pa.Array, pa.ChunkedArray,
             pa.Buffer, duckdb.DuckDBPyConnection)


def walk(root: object) -> list[object]:
    """Everything reachable from ``root``: referents, and for a function its closure cells
    and defaults (what it would read when called), never its module's globals; types and
    modules are not entered."""
    seen: dict[int, object] = {}
    todo = [root]
    while todo:
        obj = todo.pop()
        if id(obj) in seen or isinstance(obj, (type, types.ModuleType)):
            continue
        seen[id(obj)] = obj
        if isinstance(obj, types.FunctionType):
            todo += [c.cell_contents for c in obj.__closure__ or ()]
            todo += [obj.__defaults__, obj.__kwdefaults__]
            continue
        todo += gc.get_referents(obj)
    return list(seen.values())


@pytest.fixture(scope="module")
def sim_cache(tmp_path_factory):  # type: ignore[no-untyped-def]
    world = sub_world(tmp_path_factory, 3)
    cache = tmp_path_factory.mktemp("plain-cache")
    precompute(world, cache, PrecomputeConfig(kinds=ALL_KINDS, progress=False))
    return world, cache


def test_a_detection_holds_what_a_detector_outputs() -> None:
    assert [f.name for f in dataclasses.fields(Detection)] == ["view", "label", "score", "box"]


def test_no_detection_field_holds_an_annotation_id(sim_cache) -> None:  # type: ignore[no-untyped-def]
    world, cache = sim_cache
    pc = PerceptionCache.open(cache, world=world)
    scan = world.scan_ids[0]
    ids = set(world.scan(scan).object_names())
    n = 0
    for vp in sorted(world.scan(scan).graph.nodes):
        for d in pc.observation(scan, vp).detections or ():
            n += 1
            values = [getattr(d, f.name) for f in dataclasses.fields(d)]
            assert not any(isinstance(v, str) and v in ids for v in values)
    assert n > 0


def test_iou_and_the_matcher_on_hand_worked_boxes() -> None:
    # (0,0,10,10) and (5,0,10,10): intersection 50, union 150
    assert iou((0, 0, 10, 10), (5, 0, 10, 10)) == pytest.approx(1 / 3)
    assert iou((0, 0, 10, 10), (0, 0, 10, 10)) == 1.0
    assert iou((0, 0, 10, 10), (10, 0, 10, 10)) == 0.0  # touching edges
    assert iou((0, 0, 0, 10), (0, 0, 10, 10)) == 0.0
    props = (Proposal("7", 3, (100.0, 100.0, 100.0, 100.0)),
             Proposal("8", 3, (150.0, 100.0, 100.0, 100.0)),
             Proposal("9", 4, (100.0, 100.0, 100.0, 100.0)))
    # (110,100,100,100) vs 7: 90*100 / (2*10000 - 9000) = 9000/11000 ~ 0.818; vs 8: 6000/14000
    p, v = match(3, (110.0, 100.0, 100.0, 100.0), props)
    assert p is not None and p.obj_id == "7" and v == pytest.approx(9 / 11)
    # (175,...) vs 8: 75*100/(20000-7500) = 0.6; vs 7: 25*100/17500 ~ 0.14
    assert match_id(3, (175.0, 100.0, 100.0, 100.0), props) == "8"
    # half-way between them: 7500 / 12500 = 0.6 with each: a tie, the first in order
    assert match_id(3, (125.0, 100.0, 100.0, 100.0), props) == "7"
    # inside 7, 40% of it: IoU 4000 / 10000 = 0.4, below 0.5: no object, the IoU said
    p, v = match(3, (100.0, 100.0, 40.0, 100.0), props)
    assert p is None and v == pytest.approx(0.4)
    assert match_id(3, (150.0, 100.0, 100.0, 100.0), props) == "8"  # exact
    assert match_id(4, (150.0, 100.0, 100.0, 100.0), props) is None  # 9's view: IoU 1/3
    assert match_id(5, (100.0, 100.0, 100.0, 100.0), props) is None  # no proposal in view 5
    assert match_id(3, (110.0, 100.0, 100.0, 100.0), None) is None
    # a tie goes to the first proposal in order
    tie = (Proposal("a", 0, (0.0, 0.0, 10.0, 10.0)), Proposal("b", 0, (0.0, 0.0, 10.0, 10.0)))
    assert match_id(0, (0.0, 0.0, 10.0, 10.0), tie) == "a"


def test_the_proposal_index_answers_as_match_id() -> None:
    # random boxes on a coarse grid, so ties, touching edges, empty boxes and exact overlaps
    # all occur; the index must pick what match_id picks, proposal for proposal
    import random

    rng = random.Random(0)

    def box() -> tuple[float, float, float, float]:
        return (rng.randrange(0, 8) * 40.0, rng.randrange(0, 6) * 40.0,
                rng.randrange(0, 5) * 40.0, rng.randrange(0, 5) * 40.0)

    def fine() -> tuple[float, float, float, float]:  # float32 values, as the cache holds
        import numpy as np

        return tuple(float(np.float32(rng.uniform(0, 300))) for _ in range(4))  # type: ignore[return-value]

    for k in range(80):
        make = box if k % 2 == 0 else fine
        props = tuple(Proposal(str(i), rng.randrange(0, 4), make())
                      for i in range(rng.randrange(0, 12)))
        index = ProposalIndex(props)
        queries = [(rng.randrange(0, 5), make()) for _ in range(60)]
        for min_iou in (MIN_IOU, 0.0, 0.3):
            want = [match_id(view, b, props, min_iou) for view, b in queries]
            assert [index.match_id(view, b, min_iou) for view, b in queries] == want
            # all of them at once, a view at a time with numpy
            assert index.match_ids([v for v, _ in queries], [b for _, b in queries],
                                   min_iou) == want
    assert ProposalIndex(None).match_id(0, (0.0, 0.0, 1.0, 1.0)) is None
    assert ProposalIndex(None).match_ids([0], [(0.0, 0.0, 1.0, 1.0)]) == [None]
    assert ProposalIndex(()).match_ids([], []) == []


def test_an_observation_reaches_only_its_viewpoint(sim_cache) -> None:  # type: ignore[no-untyped-def]
    world, cache = sim_cache
    pc = PerceptionCache.open(cache, kinds=ALL_KINDS, world=world)
    scan = world.scan_ids[0]
    vps = sorted(world.scan(scan).graph.nodes)
    obs = {vp: pc.observation(scan, vp) for vp in vps}
    for vp in vps:
        p = obs[vp]
        for read in (False, True):
            if read:  # the deferred kinds built: what they hold then
                assert p.detections is not None and p.masks is not None
                assert len(p.detections) > 0 and len(p.masks) == 36
                assert p.images is not None and len(p.images.all()) == 36
            found = walk(p)
            bad = [type(o).__name__ for o in found if isinstance(o, FORBIDDEN)]
            assert not bad, f"{vp}: reaches {sorted(set(bad))}"
            mine = set(map(id, p.detections or ()))
            strangers = [o for o in found if isinstance(o, Detection) and id(o) not in mine]
            assert not strangers, f"{vp}: reaches other detections"
            others = {id(obs[o]) for o in vps if o != vp}
            assert not [o for o in found if isinstance(o, ViewpointPerception)
                        and id(o) in others]
            # arrays own their data (a view would hold the scan's whole column)
            assert all(o.base is None for o in found if isinstance(o, np.ndarray)), vp
            props = [o for o in found if isinstance(o, Proposal)]
            want = proposals_of(world.scan(scan).sightings.get(vp, {}))
            assert sorted(map(id, props)) == sorted(map(id, p.proposals or ()))
            assert p.proposals == want


@pytest.mark.slow
def test_sim_and_hf_match_through_the_one_matcher(sim_cache, tmp_path_factory,  # type: ignore[no-untyped-def]
                                                  monkeypatch) -> None:
    world, sim_dir = sim_cache
    scan = world.scan_ids[0]
    models = tiny_models(tmp_path_factory)
    hf_dir = tmp_path_factory.mktemp("plain-hf")
    opts = {"captioner": str(models["captioner"]), "detector": str(models["detector"]),
            "segmenter": str(models["segmenter"]), "device": "cpu", "batch_size": 36,
            "width": 32, "height": 24, "caption_max_tokens": 4, "det_box_threshold": 0.0,
            "det_text_threshold": 0.0}
    precompute(world, hf_dir, PrecomputeConfig(backend="hf", options=opts, scans=(scan,),
                                               kinds=("detections",),
                                               vocabulary=("chair", "bed", "table lamp"),
                                               progress=False))
    calls: list[str] = []
    real = proposals.match

    def spy(view, box, props, min_iou=proposals.MIN_IOU):  # type: ignore[no-untyped-def]
        calls.append("x")
        return real(view, box, props, min_iou)

    monkeypatch.setattr(proposals, "match", spy)
    matched = {}
    for backend, d in (("sim", sim_dir), ("hf", hf_dir)):
        pc = PerceptionCache.open(d, backend=backend, kinds=("detections",), world=world)
        n = hits = 0
        for vp in sorted(world.scan(scan).graph.nodes):
            p = pc.observation(scan, vp)
            assert p.proposals == proposals_of(world.scan(scan).sightings.get(vp, {}))
            for det in p.detections or ():
                before = len(calls)
                oid = p.object_of(det)
                assert len(calls) == before + 1  # through proposals.match
                assert oid == (real(det.view, det.box, p.proposals)[0] or _none()).obj_id
                n += 1
                hits += oid is not None
            # a box the detector put exactly on a proposal matches it, on either backend
            for prop in p.proposals or ():
                assert p.object_of(Detection(prop.view, "chair", 0.9, prop.box)) == prop.obj_id
        assert n > 0
        matched[backend] = hits
    assert matched["sim"] > 0


def _none() -> Proposal:
    return Proposal(None, -1, (0.0, 0.0, 0.0, 0.0))  # type: ignore[arg-type]
