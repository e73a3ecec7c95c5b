"""One interface for every perception backend, and the registry that names them.

A backend turns one viewpoint of a scan into captions, detections, masks, features, object
features and view images (FREE is computed from the masks by ``cache.perception.free``, the same for every
backend; the images come from ``cache.perception.images``, also shared). Factories are
registered by name (``@register_backend("sim")``); ``make_backend(name, **options)`` builds one.
A backend instance is pickled to worker processes, so it loads heavy models lazily.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

import numpy as np

from cache.perception.errors import BackendError
from cache.perception.inputs import ScanContext
from cache.perception.types import Detection, ObjectFeatures, ViewImage, ViewMasks
from harness.core.registry import Registry


@dataclass(frozen=True, eq=False)
class ViewpointOutput:
    """A backend's answer for one viewpoint; a field is None when its kind was not asked for.

    captions: 36 strings (by view). detections: over the asked labels. masks: 36 ViewMasks.
    features: (36, D) float32. images: 36 ViewImage (encoded files, by view).
    objects: the viewpoint's ObjectFeatures (the optional ``objects`` kind).
    """

    captions: list[str] | None = None
    detections: list[Detection] | None = None
    masks: list[ViewMasks] | None = None
    features: np.ndarray | None = None
    images: list[ViewImage] | None = None
    objects: ObjectFeatures | None = None


@runtime_checkable
class PerceptionBackend(Protocol):
    """What precompute needs from a backend.

    name: registry name, also the ``backend=`` partition of the store.
    kind_spec(kind): everything that changes that kind's output (model ids and revisions,
        thresholds, prompts, error-model parameters, image size, algorithm version), as JSON-able
        dicts under ``models``, ``thresholds``, ``prompts`` and ``params``; hashed into the
        shard's spec hash.
    unavailable(ctx, kind): None when the kind can be computed for this scan, else why not
        (it may raise BackendError when the scan cannot be served at all, e.g. an imported
        feature file that lacks some of its viewpoints).
    prepare(labels, names, workdir): parent-side set-up before work is sent to workers (e.g.
        embedding the vocabulary once; ``workdir`` is the perception folder, for such state).
    perceive(ctx, viewpoint, kinds, labels): one viewpoint's output.
    device: where it runs (``cpu``, ``cuda:0``).
    """

    name: str

    def kind_spec(self, kind: str) -> dict[str, Any]: ...

    def unavailable(self, ctx: ScanContext, kind: str) -> str | None: ...

    def prepare(self, labels: Sequence[str], names: Sequence[str],
                workdir: Path | None = None) -> None: ...

    def perceive(self, ctx: ScanContext, viewpoint: str, kinds: frozenset[str],
                 labels: Sequence[str]) -> ViewpointOutput: ...

    @property
    def device(self) -> str: ...


BACKENDS: Registry[Callable[..., PerceptionBackend]] = Registry(
    "perception backend", BackendError,
    modules=("cache.perception.backends.sim", "cache.perception.backends.hf",
             "cache.perception.backends.duet_hdf5"))


def register_backend(name: str) -> Callable[[Callable[..., PerceptionBackend]],
                                            Callable[..., PerceptionBackend]]:
    return BACKENDS.register(name)


def backend_names() -> list[str]:
    return BACKENDS.names()


def make_backend(name: str, **options: Any) -> PerceptionBackend:
    """Build the backend registered as ``name`` with ``options``."""
    factory = BACKENDS.get(name)
    try:
        return factory(**options)
    except TypeError as e:
        raise BackendError(f"backend {name!r}: bad options {sorted(options)} ({e})") from None
