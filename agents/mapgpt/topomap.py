"""MapGPT's online linguistic topological map of one episode.

Places get ids in the order they are first seen: the start is Place 0, then each new
neighbour of the viewpoint the agent stands on, in the observation's candidate order. The map
keeps the trajectory (every place visited, revisits included), the neighbours of each visited
place (recorded at its first visit), and for every place the caption / image of the view it
was last seen in. From these it writes MapGPT's ``Trajectory``, ``Map`` and ``Supplementary
Info`` (places seen but neither visited nor navigable from here) sections.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

from agents.mapgpt.prompts import Mode, place_description
from cache.llm.types import ImagePart


@dataclass
class PlaceInfo:
    """What the map knows of one place: its caption / image (the latest view it was seen in;
    ``None`` when not available) and the step at which it was last seen."""

    viewpoint: str
    caption: str | None = None
    image: ImagePart | None = None
    seen_step: int = 0


@dataclass
class TopoMap:
    """The map (mutable: one per episode, updated every step)."""

    nodes: list[str] = field(default_factory=list)
    info: dict[str, PlaceInfo] = field(default_factory=dict)
    edges: dict[str, tuple[str, ...]] = field(default_factory=dict)
    trajectory: list[str] = field(default_factory=list)

    def place(self, viewpoint: str) -> int:
        return self.nodes.index(viewpoint)

    def _add(self, viewpoint: str) -> None:
        if viewpoint not in self.info:
            self.nodes.append(viewpoint)
            self.info[viewpoint] = PlaceInfo(viewpoint)

    def visit(self, viewpoint: str, neighbours: Sequence[str]) -> None:
        """The agent stands on ``viewpoint`` and sees ``neighbours`` (in candidate order)."""
        self._add(viewpoint)
        self.trajectory.append(viewpoint)
        for nb in neighbours:
            self._add(nb)
        self.edges.setdefault(viewpoint, tuple(neighbours))

    def saw(self, viewpoint: str, step: int, caption: str | None,
            image: ImagePart | None) -> None:
        """Record the latest view of a place (MapGPT replaces a place's image each time)."""
        self.info[viewpoint] = PlaceInfo(viewpoint, caption, image, step)

    @property
    def here(self) -> str:
        return self.trajectory[-1]

    def trajectory_text(self) -> str:
        return "Place " + " ".join(str(self.place(v)) for v in self.trajectory)

    def map_lines(self) -> list[str]:
        """``Place i is connected with Places a, b`` for each visited place, in first-visit
        order."""
        out, done = [], set()
        for v in self.trajectory:
            if v in done:
                continue
            done.add(v)
            adj = ", ".join(str(self.place(n)) for n in self.edges[v])
            out.append(f"Place {self.place(v)} is connected with Places {adj}"
                       if adj else f"Place {self.place(v)} is connected with no place")
        return out

    def ghosts(self) -> list[str]:
        """Places seen but not visited, other than the current neighbours, in place order."""
        visited = set(self.trajectory)
        current = set(self.edges.get(self.here, ()))
        return [v for v in self.nodes if v not in visited and v not in current]

    def supplementary_lines(self, mode: Mode, images: set[str] | frozenset[str] = frozenset()
                            ) -> list[str]:
        """MapGPT's Supplementary Info: each ghost place and its caption / image reference
        (``images``: the places whose image this step's prompt carries)."""
        out = []
        for v in self.ghosts():
            i = self.info[v]
            out.append(f"Place {self.place(v)}"
                       + place_description(mode, self.place(v), i.caption, v in images))
        return out

    def images(self, limit: int, keep: Sequence[str] = ()) -> list[str]:
        """The places whose images a prompt sends, in place order: every place with an image,
        at most ``limit``; past it the places in ``keep`` (this step's options) stay and the
        others seen longest ago are dropped."""
        have = [v for v in self.nodes if self.info[v].image is not None]
        if len(have) <= limit:
            return have
        first = [v for v in have if v in keep][:limit]
        rest = sorted((v for v in have if v not in keep),
                      key=lambda v: (-self.info[v].seen_step, self.place(v)))
        chosen = set(first) | set(rest[:max(0, limit - len(first))])
        return [v for v in have if v in chosen]
