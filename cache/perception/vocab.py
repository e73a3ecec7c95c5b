"""The detection vocabulary: canonical label form and the labels a world's dataset needs.

Labels are stored in one canonical form: lower case, REVERIE's ``#`` compounds and underscores
as spaces, whitespace collapsed (``bath#cabinet`` -> ``bath cabinet``). The vocabulary of a world
is every annotated object category (REVERIE categories), every episode target (the rewritten,
false-premise targets of VLN-NF episodes), every ``avoid_objects`` entry a dataset records in its
provenance, plus whatever the user adds; it only ever grows, and the cache adds detections for
new labels without recomputing the others.
"""

from __future__ import annotations

import json
from collections.abc import Iterable

from harness.world import World


def canonical_label(name: str) -> str:
    """``"Bath#Cabinet "`` -> ``"bath cabinet"``."""
    return " ".join(name.lower().replace("#", " ").replace("_", " ").split())


def canonical_labels(names: Iterable[str]) -> list[str]:
    """Sorted, de-duplicated canonical labels (empty names dropped)."""
    return sorted({c for c in (canonical_label(n) for n in names) if c})


def _episode_labels(world: World) -> set[str]:
    out: set[str] = set()
    for split in world.splits():
        for ep in world.episodes(split):
            if ep.target:
                out.add(ep.target)
            try:
                prov = json.loads(ep.provenance)
            except ValueError:
                continue
            avoid = prov.get("avoid_objects") if isinstance(prov, dict) else None
            if isinstance(avoid, list):
                out.update(str(a) for a in avoid)
    return out


def world_vocabulary(world: World, scans: Iterable[str] | None = None,
                     extra: Iterable[str] = ()) -> list[str]:
    """The canonical vocabulary of ``world``: object categories of ``scans`` (all scans by
    default), episode targets and avoid lists of every split, and ``extra``."""
    names: set[str] = set(extra)
    for sid in (world.scan_ids if scans is None else scans):
        names.update(world.scan(sid).object_names().values())
    names |= _episode_labels(world)
    return canonical_labels(names)


def singular(word: str) -> str:
    """An English plural's singular, by the common suffix rules (``lamps`` -> ``lamp``,
    ``shelves`` stays): enough to match instruction words to detection labels."""
    if len(word) > 3 and word.endswith("ies"):
        return word[:-3] + "y"
    if len(word) > 3 and word.endswith(("ses", "xes", "ches", "shes")):
        return word[:-2]
    if len(word) > 2 and word.endswith("s") and not word.endswith("ss"):
        return word[:-1]
    return word
