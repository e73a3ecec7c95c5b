"""The hf backend end to end on rendered fixture views, with tiny randomly initialised BLIP,
Grounding-DINO and SAM models saved to a temporary folder and loaded back by path (the same
``from_pretrained`` code that loads the real weights). Outputs are noise; shapes, provenance,
storage and errors are what is checked."""

from __future__ import annotations

import numpy as np
import pytest
from test_perception_support import sub_world, tiny_models

from cache.perception import (
    ImageSizeError,
    ModelLoadError,
    PerceptionCache,
    PrecomputeConfig,
    cache_info,
    format_info,
    precompute,
)
from cache.perception.backends import make_backend
from cache.perception.backends.hf import resolve_model
from cache.perception.types import CAPTIONS, FEATURES


def _opts(models, **kw):  # type: ignore[no-untyped-def]
    return {"captioner": str(models["captioner"]), "detector": str(models["detector"]),
            "segmenter": str(models["segmenter"]), "device": "cpu", "batch_size": 36,
            "width": 32, "height": 24, "caption_max_tokens": 4, **kw}


@pytest.mark.slow
def test_hf_precompute_end_to_end(tmp_path_factory) -> None:  # type: ignore[no-untyped-def]
    world = sub_world(tmp_path_factory, 3)  # three viewpoints of one rendered scan
    scan = world.scan_ids[0]
    models = tiny_models(tmp_path_factory)
    cache = tmp_path_factory.mktemp("hf-cache")
    cfg = PrecomputeConfig(backend="hf", options=_opts(models), scans=(scan,),
                           vocabulary=("chair", "bed", "table lamp"), progress=False)
    rep = precompute(world, cache, cfg)
    n = world.scan(scan).graph.number_of_nodes()
    assert rep.computed == 6 and rep.views == 36 * n
    pc = PerceptionCache.open(cache, backend="hf")
    for vp in sorted(world.scan(scan).graph.nodes):
        obs = pc.observation(scan, vp)
        assert len(obs.captions) == 36 and all(isinstance(c, str) for c in obs.captions)
        assert obs.features.shape == (36, 32)  # the tiny vision encoder's hidden size
        assert obs.labels == {"chair", "bed", "table lamp"}
        for d in obs.detections:
            assert d.label in obs.labels and 0.25 <= d.score <= 1.0
            assert d.box[0] >= 0 and d.box[0] + d.box[2] <= 640.01
        assert {m.floor_mask().shape for m in obs.masks} == {(24, 32)}
        assert all(s >= 0.3 for m in obs.masks for s in m.door_scores)
        assert set(obs.free) == set(world.scan(scan).graph.neighbors(vp))
    recs = {r.kind: r for r in pc.records()}
    masks = recs["masks"]
    assert '"floor":"the floor, the ground, the carpet"' in masks.prompts
    assert '"door_frame":"the door frame"' in masks.prompts
    assert '"floor_box":0.25' in masks.thresholds and '"floor_text":0.3' in masks.thresholds
    assert '"door_box":0.3' in masks.thresholds
    assert "sha256:" in recs["captions"].models and "sha256:" in masks.models
    text = format_info(cache_info(cache))
    assert "backend hf" in text and "views/s" in text
    # nothing is recomputed on a rerun with the same models
    assert precompute(world, cache, cfg).computed == 0


def test_missing_model_path_is_a_clear_error(tmp_path) -> None:  # type: ignore[no-untyped-def]
    missing = tmp_path / "no-such-model"
    with pytest.raises(ModelLoadError, match="does not exist"):
        make_backend("hf", captioner=str(missing))
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(ModelLoadError, match="no config.json"):
        resolve_model(str(empty), "detector")
    assert resolve_model("IDEA-Research/grounding-dino-tiny", "detector")[1] == "hub:unpinned"


def test_image_of_the_wrong_size_is_rejected(tmp_path_factory) -> None:  # type: ignore[no-untyped-def]
    models = tiny_models(tmp_path_factory)
    b = make_backend("hf", **_opts(models))
    good = [np.zeros((24, 32, 3), np.uint8)] * 35
    with pytest.raises(ImageSizeError, match="view 35"):
        b.perceive_images(good + [np.zeros((48, 64, 3), np.uint8)], frozenset({CAPTIONS}), [])
    out = b.perceive_images(good + [np.zeros((24, 32, 3), np.uint8)],
                            frozenset({CAPTIONS, FEATURES}), ["chair"])
    assert len(out.captions) == 36 and out.features.shape == (36, 32)
    assert out.detections is None and out.masks is None  # only what was asked for


def test_prompt_packing_respects_the_text_length(tmp_path_factory) -> None:  # type: ignore[no-untyped-def]
    models = tiny_models(tmp_path_factory)
    b = make_backend("hf", **_opts(models))
    labels = [f"chair {w}" for w in ("bed", "lamp", "table", "rug", "sofa", "plant")] * 3
    chunks = b._prompt_chunks(labels)
    assert len(chunks) > 1
    for ids, spans in chunks:
        assert len(ids) <= 32  # the tiny config's max_text_len
        for _, s, e in spans:
            assert 0 < s < e < len(ids)
    assert sum(len(sp) for _, sp in chunks) == len(labels)
