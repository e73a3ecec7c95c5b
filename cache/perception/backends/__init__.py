"""Perception backends: ``sim`` (ground truth with seeded realistic error) and ``hf`` (real
transformers models: BLIP captioner, Grounding-DINO, SAM)."""

from cache.perception.backends.base import (
    PerceptionBackend,
    ViewpointOutput,
    backend_names,
    make_backend,
    register_backend,
)

__all__ = ["PerceptionBackend", "ViewpointOutput", "backend_names", "make_backend",
           "register_backend"]
