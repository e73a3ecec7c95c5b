"""The Verifier of rewrite-and-verify: is a proposed replacement object absent from the room?

Owns the ``Verifier`` protocol (one role, several implementations, STYLE 1) and the absence
rule of the paper (Sec. 3.2; appendix: GLIP at a confidence threshold of 0.7): open-vocabulary
detection of the candidate label runs over *every* view of *every* viewpoint of the target
room, and the candidate is rejected when any single view detects it with confidence at or above
the threshold.

Implementations:

* ``PerceptionVerifier``: the project's perception cache (``cache.perception``); labels not
  yet cached are detected through the same precompute path and cached for later replays.
* ``AnnotationVerifier``: an exact detector read from the world's own object annotations
  (REVERIE BBox files): a label scores 1.0 in a view where an annotated object of the same kind
  (``target.avoid_conflict``) is visible, else 0.0. No model, no errors; it is the stand-in
  when no perception cache is available, and it makes the NF label agree with the annotations.
* ``ScriptedVerifier``: fixed scores per label, for tests.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Protocol, runtime_checkable

from harness.dataset.target import avoid_conflict, object_phrase
from harness.world.types import N_VIEWS, Scan

__all__ = [
    "DEFAULT_THRESHOLD",
    "AnnotationVerifier",
    "PerceptionVerifier",
    "ScriptedVerifier",
    "Verdict",
    "Verifier",
    "verify_absent",
]

#: The paper's verifier confidence threshold (appendix: GLIP SWIN-Large at 0.7).
DEFAULT_THRESHOLD = 0.7


@runtime_checkable
class Verifier(Protocol):
    """Open-vocabulary detection over whole rooms.

    An implementation may also define ``prepare(queries)``, called with every
    ``(scan, viewpoints, label)`` of a round before that round's ``max_scores`` calls, to
    detect new labels in one batch.
    """

    def max_scores(self, scan: str, viewpoints: Sequence[str],
                   labels: Sequence[str]) -> dict[str, float]:
        """For each label, the highest detection confidence over every view (``N_VIEWS`` per
        viewpoint) of every viewpoint given; 0.0 when it is never detected."""
        ...

    def describe(self) -> dict[str, Any]:
        """Backend name, model and settings, for provenance (JSON-able, no secrets)."""
        ...


@dataclass(frozen=True)
class Verdict:
    """One verification.

    label: the candidate object phrase that was detected for.
    max_score: highest confidence over every view of every room viewpoint.
    threshold: the rejection threshold used.
    """

    label: str
    max_score: float
    threshold: float

    @property
    def absent(self) -> bool:
        """Accepted as absent: no view reached the threshold (``max_score < threshold``)."""
        return self.max_score < self.threshold


def verify_absent(verifier: Verifier, scan: str, viewpoints: Sequence[str], label: str,
                  threshold: float = DEFAULT_THRESHOLD) -> Verdict:
    """Run the verifier for one label over the room; a score equal to the threshold rejects."""
    scores = verifier.max_scores(scan, tuple(viewpoints), (label,))
    return Verdict(label=label, max_score=float(scores.get(label, 0.0)), threshold=threshold)


class ScriptedVerifier:
    """Fixed confidences per label (anywhere), ``default`` for every other label; for tests.

    ``calls`` records every ``(scan, viewpoints, labels)`` asked, ``prepared`` every batch
    passed to ``prepare``.
    """

    def __init__(self, scores: Mapping[str, float] | None = None, default: float = 0.0) -> None:
        self.scores = dict(scores or {})
        self.default = float(default)
        self.calls: list[tuple[str, tuple[str, ...], tuple[str, ...]]] = []
        self.prepared: list[list[tuple[str, tuple[str, ...], str]]] = []

    def max_scores(self, scan: str, viewpoints: Sequence[str],
                   labels: Sequence[str]) -> dict[str, float]:
        self.calls.append((scan, tuple(viewpoints), tuple(labels)))
        return {lb: float(self.scores.get(lb, self.default)) for lb in labels}

    def prepare(self, queries: Sequence[tuple[str, Sequence[str], str]]) -> None:
        self.prepared.append([(s, tuple(v), lb) for s, v, lb in queries])

    def describe(self) -> dict[str, Any]:
        return {"backend": "scripted"}


class AnnotationVerifier:
    """A detector that reads the world's object annotations (see the module docstring).

    ``scans`` maps scan ids to loaded scans (a ``World`` works: anything with ``scan(id)``).
    A label is detected (score 1.0) in a view of a viewpoint when an object that the
    viewpoint's BBox file lists as visible in that view has a name of the same kind
    (``avoid_conflict``: equal phrase or equal head noun), else 0.0.
    """

    def __init__(self, world: Any) -> None:
        self._world = world

    def max_scores(self, scan: str, viewpoints: Sequence[str],
                   labels: Sequence[str]) -> dict[str, float]:
        s: Scan = self._world.scan(scan)
        names: set[str] = set()
        for vp in viewpoints:
            for sighting in s.sightings.get(vp, {}).values():
                if any(0 <= v < N_VIEWS for v in sighting.views):
                    names.add(object_phrase(sighting.name))
        return {lb: (1.0 if avoid_conflict(lb, sorted(names)) is not None else 0.0)
                for lb in labels}

    def describe(self) -> dict[str, Any]:
        return {"backend": "annotations", "model": "reverie-bbox"}


class PerceptionVerifier:
    """The perception cache's open-vocabulary detector (``cache.perception``) as a Verifier.

    Scores are read from the cache (``PerceptionCache``): ``D(v, o')`` is the highest
    confidence of the label over the 36 views of viewpoint ``v`` and the room's score is the
    maximum over its viewpoints. Labels the cache does not hold yet for a scan are detected
    through the precompute path (``cache.perception.precompute`` with the new labels as the
    vocabulary, detections only), which stores them, so later replays and builds find them.
    ``prepare`` does that for a whole round of candidates at once.

    A viewpoint of a scan whose detections cover the label but that has no detection at all
    (of any label) is absent from the lookup's index; it scores 0.0, since its shard was
    computed over it (the catalogue's label set covers the label for the scan).

    Args:
        world: a ``harness.world.World`` (precompute reads its files).
        cache_dir: cache root (``--cache-dir``), as for every cache of the project.
        backend: perception backend name (``sim``, ``hf``); options: its factory options.
    """

    def __init__(self, world: Any, cache_dir: str | None = None, backend: str = "sim",
                 options: Mapping[str, Any] | None = None) -> None:
        from cache.perception.backends.base import make_backend
        from cache.perception.types import DETECTIONS

        self.world = world
        self.cache_dir = cache_dir
        self.backend = backend
        self.options = dict(options or {})
        # One backend for every precompute run: its label embedder loads once.
        self._backend = make_backend(backend, **self.options)
        self._spec = self._backend.kind_spec(DETECTIONS)
        self._cache: Any = None
        self.precompute_runs = 0

    def _open(self) -> Any:
        if self._cache is None:
            from cache.perception.lookup import PerceptionCache
            from cache.perception.store import CATALOG_NAME, perception_dir
            from cache.perception.types import DETECTIONS

            if not (perception_dir(self.cache_dir) / CATALOG_NAME).exists():
                return None
            self._cache = PerceptionCache.open(self.cache_dir, backend=self.backend,
                                               kinds=(DETECTIONS,), world=self.world)
        return self._cache

    def _covered(self, scan: str) -> set[str]:
        from cache.perception.store import OK
        from cache.perception.types import DETECTIONS

        cache = self._open()
        if cache is None:
            return set()
        out: set[str] = set()
        for r in cache.records(scan):
            if r.kind == DETECTIONS and r.status == OK:
                out |= set(r.labels)
        return out

    def prepare(self, queries: Sequence[tuple[str, Sequence[str], str]]) -> None:
        """Detect and cache, in one precompute run, every queried label a scan lacks."""
        from cache.perception.precompute import PrecomputeConfig, precompute
        from cache.perception.types import DETECTIONS
        from cache.perception.vocab import canonical_label

        need: dict[str, set[str]] = {}
        covered: dict[str, set[str]] = {}
        for scan, _, label in queries:
            if scan not in covered:
                covered[scan] = self._covered(scan)
            lab = canonical_label(label)
            if lab and lab not in covered[scan]:
                need.setdefault(scan, set()).add(lab)
        if not need:
            return
        labels = tuple(sorted(set().union(*need.values())))
        precompute(self.world, self.cache_dir, PrecomputeConfig(
            backend=self.backend, options=self.options, kinds=(DETECTIONS,),
            scans=tuple(sorted(need)), vocabulary=labels, progress=False), backend=self._backend)
        self.precompute_runs += 1
        self._cache = None  # the catalogue is read once per open: reopen to see the new rows

    def max_scores(self, scan: str, viewpoints: Sequence[str],
                   labels: Sequence[str]) -> dict[str, float]:
        from cache.perception.errors import CacheMissError
        from cache.perception.vocab import canonical_label

        self.prepare([(scan, viewpoints, lb) for lb in labels])
        cache = self._open()
        covered = self._covered(scan)
        out: dict[str, float] = {}
        for lb in labels:
            lab = canonical_label(lb)
            best = 0.0
            for vp in viewpoints:
                try:
                    obs = cache.observation(scan, vp)
                except CacheMissError as exc:
                    if exc.missing == "viewpoint" and lab in covered:
                        continue  # computed over, nothing detected there
                    raise
                best = max(best, obs.score(lab))
            out[lb] = best
        return out

    def describe(self) -> dict[str, Any]:
        return {"backend": "perception", "detector": self.backend, "spec": self._spec}


def perception_verifier(world: Any, cache_dir: str | None, detector: str = "sim",
                        options: Mapping[str, Any] | None = None) -> Verifier:
    """The ``PerceptionVerifier`` over the project's perception cache for ``world``."""
    return PerceptionVerifier(world, cache_dir, detector, options)


def make_verifier(name: str, world: Any, cache_dir: str | None, detector: str) -> Verifier:
    """The verifier for ``--verifier``: the perception cache's detector or the annotations."""
    if name == "annotations":
        return AnnotationVerifier(world)
    return perception_verifier(world, cache_dir, detector)
