"""hf view features from a ViT or CLIP vision model (``--feature-model``), tested with tiny
randomly initialised ones built from configs, saved to a temporary folder and loaded back by
path with their PIL image processors (no torchvision)."""

from __future__ import annotations

import json

import numpy as np
import pytest
from click.testing import CliRunner
from test_perception_support import sub_world, tiny_models

from cache.perception import ModelLoadError, PerceptionCache, PrecomputeConfig, precompute
from cache.perception.backends import make_backend
from cache.perception.backends.hf import FEATURE_OUTPUT
from cache.perception.hf_tiny import build_tiny_feature_models
from cache.perception.inputs import open_context
from cache.perception.store import CATALOG_NAME, Catalog, perception_dir
from cache.perception.types import FEATURES, OBJECTS
from harness.cli.perception import precompute_command


@pytest.fixture(scope="module")
def feature_models(tmp_path_factory):  # type: ignore[no-untyped-def]
    return build_tiny_feature_models(tmp_path_factory.mktemp("tiny-feature-models"))


def _direct(family, path, world, scan, vp):  # type: ignore[no-untyped-def]
    """The features computed here without the backend: the processor, the model, the token."""
    import torch
    from PIL import Image
    from transformers import AutoImageProcessor, CLIPVisionModelWithProjection, ViTModel

    proc = AutoImageProcessor.from_pretrained(path)
    assert "Pil" in type(proc).__name__
    model = (ViTModel.from_pretrained(path, add_pooling_layer=False) if family == "vit"
             else CLIPVisionModelWithProjection.from_pretrained(path)).eval()
    views = [Image.fromarray(r.rgb) for r in open_context(world, scan, 32, 24).renders(vp)]
    with torch.no_grad():
        out = model(pixel_values=proc(images=views, return_tensors="pt")["pixel_values"])
    f = out.last_hidden_state[:, 0] if family == "vit" else out.image_embeds
    return np.round(f.numpy(), 4).astype(np.float32)


@pytest.mark.parametrize("family,width", [("vit", 48), ("clip", 24)])
def test_feature_model_features(family, width, feature_models, tmp_path, tmp_path_factory) -> None:  # type: ignore[no-untyped-def]
    world = sub_world(tmp_path_factory, 3)
    scan = world.scan_ids[0]
    models = tiny_models(tmp_path_factory)
    path = feature_models[family]
    opts = {"captioner": str(models["captioner"]), "feature_model": str(path), "device": "cpu",
            "width": 32, "height": 24}
    cfg = PrecomputeConfig(backend="hf", options=opts, kinds=(FEATURES, OBJECTS),
                           progress=False)
    rep = precompute(world, tmp_path / "a", cfg)
    assert rep.computed == 1 and rep.unavailable == 1  # hf makes no object features
    pc = PerceptionCache.open(tmp_path / "a", backend="hf", kinds=(FEATURES,))
    for vp in sorted(world.scan(scan).graph.nodes):
        obs = pc.observation(scan, vp)
        assert obs.features.shape == (36, width) and obs.features.dtype == np.float32
        assert np.allclose(obs.features, _direct(family, path, world, scan, vp), atol=2e-4)
        assert obs.object_features is None and "no per-object features" in \
            obs.unavailable[OBJECTS]
    rec = next(r for r in Catalog(perception_dir(tmp_path / "a") / CATALOG_NAME).records()
               if r.kind == FEATURES)
    spec = json.loads(rec.spec)
    assert spec["models"] == {"features": {"id": str(path),
                                           "revision": spec["models"]["features"]["revision"]}}
    assert spec["models"]["features"]["revision"].startswith("sha256:")
    assert spec["params"]["feature"] == FEATURE_OUTPUT[family]
    # deterministic: a second cache holds the same bytes
    precompute(world, tmp_path / "b", cfg)
    rec_b = next(r for r in Catalog(perception_dir(tmp_path / "b") / CATALOG_NAME).records()
                 if r.kind == FEATURES)
    assert rec_b.sha256 == rec.sha256


def test_without_a_feature_model_the_features_spec_is_unchanged(tmp_path_factory) -> None:  # type: ignore[no-untyped-def]
    models = tiny_models(tmp_path_factory)
    b = make_backend("hf", captioner=str(models["captioner"]), detector=str(models["detector"]),
                     segmenter=str(models["segmenter"]))
    spec = b.kind_spec(FEATURES)
    assert set(spec["models"]) == {"captioner"}
    assert spec["params"]["feature"] == "vision_model.pooler_output"


def test_feature_model_errors(feature_models, tmp_path, tmp_path_factory) -> None:  # type: ignore[no-untyped-def]
    models = tiny_models(tmp_path_factory)
    with pytest.raises(ModelLoadError, match="ViT .* or CLIP"):
        make_backend("hf", feature_model=str(models["captioner"]))  # a BLIP, not a ViT/CLIP
    with pytest.raises(ModelLoadError, match="does not exist"):
        make_backend("hf", feature_model=str(tmp_path / "no-vit"))
    world = sub_world(tmp_path_factory, 3)
    base = ["--root", str(world.root), "--cache-dir", str(tmp_path / "c"), "--no-progress"]
    r = CliRunner().invoke(precompute_command, base + [
        "--backend", "hf", "--feature-model", str(feature_models["vit"]), "--feature-dim", "768"])
    assert r.exit_code != 0 and "width of the model" in r.output
    r = CliRunner().invoke(precompute_command, base + [
        "--feature-model", str(feature_models["vit"])])
    assert r.exit_code != 0 and "add --backend hf" in r.output
    r = CliRunner().invoke(precompute_command, base + [
        "--backend", "hf", "--captioner", str(models["captioner"]), "--feature-model",
        str(feature_models["vit"]), "--kinds", "features", "--image-size", "32x24"])
    assert r.exit_code == 0 and "1 shard(s) computed" in r.output, r.output
