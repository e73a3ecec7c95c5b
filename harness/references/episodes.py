"""The references of a world's episodes, and which episodes are evaluable.

An episode is *evaluable* when its reference paths (``harness.references.paths``) can be built
and pass the minimum-coverage filter at the chosen threshold (0.85 by default, the paper's;
0.90 / 0.95 for the sensitivity table). Replay runs the evaluable episodes, scoring scores
them, and both ask here. ``threshold=None`` applies no filter: the default on a world without a
VLN-NF dataset, as REVERIE's official evaluation scores every episode (``default_threshold``);
``scope`` says which protocols the filter applies to (``both``, or ``coverage`` only, as Alg. 3
states it).
"""

from __future__ import annotations

from collections.abc import Iterable
from typing import Literal

from harness.core.errors import PredictionError
from harness.references.cache import cached_reference
from harness.references.paths import DEFAULT_COVERAGE_THRESHOLD, Reference, compute_reference
from harness.world.types import Episode, Scan
from harness.world.world import World


def episode_reference(scan: Scan, episode: Episode) -> Reference:
    """The reference reach + exploration paths of one episode (paper, section 3.2)."""
    room = scan.room(episode.goal).viewpoints
    return compute_reference(scan.graph, episode.gt_path, room, scan.visibility,
                             protocol=str(episode.protocol), target_obj_id=episode.obj_id)


FilterScope = Literal["both", "coverage"]
FILTER_SCOPES: tuple[FilterScope, ...] = ("both", "coverage")


def default_threshold(world: World, split: str) -> float | None:
    """The paper's 0.85 on a VLN-NF dataset; None (every episode) on REVERIE's own
    episodes, as REVERIE's official evaluation does."""
    return DEFAULT_COVERAGE_THRESHOLD if world.has_dataset(split) else None


def episode_set(threshold: float | None, scope: FilterScope = "both") -> str:
    """One phrase naming the episodes a number covers, for table notes and ``score``."""
    if threshold is None:
        return "every episode (no reference-coverage filter)"
    where = "both protocols" if scope == "both" else "the coverage protocol only"
    return f"episodes with reference coverage >= {threshold:.2f} (filter on {where})"


class References:
    """Memoised references of a world's episodes; a failure is kept as its reason."""

    def __init__(self, world: World) -> None:
        self.world = world
        self._memo: dict[str, Reference | str] = {}

    def get(self, episode: Episode) -> Reference | str:
        if episode.instr_id not in self._memo:
            # A broken episode (unknown scan or viewpoint, goal without a room label) is the
            # data's error, not a reference that fails the filter: never drop it silently.
            self.world.validate_episode(episode)
            self._memo[episode.instr_id] = cached_reference(  # computed once per world
                self.world, episode, lambda: self._compute(episode))
        return self._memo[episode.instr_id]

    def _compute(self, episode: Episode) -> Reference | str:
        try:
            return episode_reference(self.world.scan(episode.scan), episode)
        except (ValueError, KeyError) as e:
            return f"no reference: {e}"

    def __call__(self, episode: Episode) -> Reference:
        ref = self.get(episode)
        if isinstance(ref, str):
            raise ValueError(f"episode {episode.instr_id}: {ref}")
        return ref

    def excluded_reason(self, episode: Episode, threshold: float | None,
                        scope: FilterScope = "both") -> str | None:
        """Why ``episode`` is left out at ``threshold`` (None: no filter) under ``scope``,
        or None when it is evaluable."""
        if scope not in FILTER_SCOPES:
            raise PredictionError(f"unknown filter scope {scope!r}; expected one of "
                                  f"{', '.join(FILTER_SCOPES)}")
        ref = self.get(episode)
        if isinstance(ref, str):
            return ref
        if threshold is None or (scope == "coverage" and ref.protocol != "coverage"):
            return None
        if not ref.passes(threshold):
            return f"reference coverage {ref.coverage:.3f} < {threshold}"
        return None


def evaluable_ids(references: References, episodes: Iterable[Episode],
                  threshold: float | None, scope: FilterScope = "both") -> list[str]:
    """Ids of the episodes whose reference exists and passes the filter at ``threshold``
    (None: every episode with a reference) under ``scope``."""
    return [e.instr_id for e in episodes
            if references.excluded_reason(e, threshold, scope) is None]
