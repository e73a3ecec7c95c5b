"""The Verifier of rewrite-and-verify: is a proposed replacement object absent from the room?

Owns the ``Verifier`` protocol (one role, several implementations, STYLE 1) and the absence
rule of the paper (Sec. 3.2; appendix: GLIP at a confidence threshold of 0.7): open-vocabulary
detection of the candidate label runs over *every* view of *every* viewpoint of the target
room, and the candidate is rejected when any single view detects it with confidence at or above
the threshold.

Implementations:

* ``PerceptionVerifier``: the project's perception cache (``cache.perception``), so labels not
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
    """Open-vocabulary detection over whole rooms."""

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

    ``calls`` records every ``(scan, viewpoints, labels)`` asked.
    """

    def __init__(self, scores: Mapping[str, float] | None = None, default: float = 0.0) -> None:
        self.scores = dict(scores or {})
        self.default = float(default)
        self.calls: list[tuple[str, tuple[str, ...], tuple[str, ...]]] = []

    def max_scores(self, scan: str, viewpoints: Sequence[str],
                   labels: Sequence[str]) -> dict[str, float]:
        self.calls.append((scan, tuple(viewpoints), tuple(labels)))
        return {lb: float(self.scores.get(lb, self.default)) for lb in labels}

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
    """The perception cache's open-vocabulary detector behind the ``Verifier`` protocol.

    ``store`` is the perception cache's detection interface. It is called as
    ``store.detect(scan, viewpoints, labels)`` and must return, per label, either a float (the
    maximum confidence over every view of every viewpoint) or an iterable of per-view
    detections with a ``score`` attribute or key; labels missing from the cache are detected and
    cached by the store itself (the same precompute path replays use).
    """

    def __init__(self, store: Any, description: Mapping[str, Any] | None = None) -> None:
        self._store = store
        self._description = dict(description or {})

    def max_scores(self, scan: str, viewpoints: Sequence[str],
                   labels: Sequence[str]) -> dict[str, float]:
        raw = self._store.detect(scan, list(viewpoints), list(labels))
        out: dict[str, float] = {}
        for lb in labels:
            value = raw.get(lb, 0.0) if isinstance(raw, Mapping) else 0.0
            if isinstance(value, int | float):
                out[lb] = float(value)
                continue
            best = 0.0
            for det in value or ():
                score: Any = det.get("score") if isinstance(det, Mapping) else det.score
                best = max(best, float(score))
            out[lb] = best
        return out

    def describe(self) -> dict[str, Any]:
        if self._description:
            return dict(self._description)
        describe = getattr(self._store, "describe", None)
        return dict(describe()) if callable(describe) else {"backend": "perception"}


def perception_verifier(world: Any, cache_dir: str | None, detector: str = "sim",
                        seed: int = 0) -> Verifier:
    """The ``PerceptionVerifier`` over the project's perception cache for ``world``.

    Raises ``HarnessError`` when the perception cache cannot be opened (use
    ``--verifier annotations`` then).
    """
    from harness.errors import HarnessError

    try:
        import cache.perception as perception
    except ImportError as exc:
        raise HarnessError(f"the perception cache is not available ({exc}); "
                           "use --verifier annotations") from None
    opener = getattr(perception, "open_detector", None)
    if opener is None:
        raise HarnessError("cache.perception has no detector interface yet; "
                           "use --verifier annotations")
    return PerceptionVerifier(opener(world, cache_dir=cache_dir, backend=detector, seed=seed))
