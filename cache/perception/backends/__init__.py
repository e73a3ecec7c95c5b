"""Perception backends: ``sim`` (ground truth with seeded realistic error), ``hf`` (real
transformers models: BLIP captioner, Grounding-DINO, SAM, a ViT/CLIP feature model) and
``duet-hdf5`` (VLN-DUET's released view and object feature files, imported)."""

from cache.perception.backends.base import (
    PerceptionBackend,
    ViewpointOutput,
    backend_names,
    make_backend,
    register_backend,
)

__all__ = ["PerceptionBackend", "ViewpointOutput", "backend_names", "make_backend",
           "register_backend"]
