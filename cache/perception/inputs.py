"""What a scan's perception is computed from: world files, geometry, rendered views, cameras.

``ScanContext`` is the one object a backend sees for a scan. On a fixture world (a
``geometry/<scan>.json`` exists) it renders views with ``fixtures.render``; on real REVERIE data
there are no images, depth or masks, and ``has_images`` is False. ``input_hash`` is the sha256
over the scan's files (connectivity, BBox files, geometry), so a shard computed from other world
files is recognised as stale.
"""

from __future__ import annotations

import hashlib
import os
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np

from harness.world import World
from harness.world.mp3d import connectivity_path
from harness.world.reverie import bbox_dir
from harness.world.types import Scan

N_VIEWS = 36


def geometry_path(root: Path, scan: str) -> Path:
    return Path(root) / "geometry" / f"{scan}.json"


def scan_input_files(world: World, scan: str) -> list[Path]:
    """The world files a scan's perception depends on, sorted."""
    files = [connectivity_path(world.root, scan)]
    bd = bbox_dir(world.root)
    if bd.is_dir():
        prefix = f"{scan}_"
        files += [bd / n for n in sorted(os.listdir(bd)) if n.startswith(prefix)
                  and n.endswith(".json")]
    g = geometry_path(world.root, scan)
    if g.is_file():
        files.append(g)
    return files


def input_hash(world: World, scan: str) -> str:
    h = hashlib.sha256()
    for p in scan_input_files(world, scan):
        h.update(str(p.relative_to(world.root)).encode())
        h.update(b"\0")
        h.update(hashlib.sha256(p.read_bytes()).digest())
    return h.hexdigest()[:16]


@dataclass
class ScanContext:
    """One scan as a backend sees it.

    world/scan: the loaded world and scan. width/height: the render size the image backends
    (and the masks) use. The last viewpoint's renders are kept so the mask and model passes
    over one viewpoint render it once.
    """

    world: World
    scan: Scan
    width: int = 64
    height: int = 48
    _renders: tuple[str, list[Any]] | None = field(default=None, repr=False)

    @property
    def scan_id(self) -> str:
        return self.scan.id

    @cached_property
    def has_images(self) -> bool:
        """Whether views can be rendered (fixture world with geometry)."""
        return geometry_path(self.world.root, self.scan.id).is_file()

    @cached_property
    def geometry(self) -> Any:
        from fixtures.geometry import load_geometry

        return load_geometry(self.world.root, self.scan.id)

    @cached_property
    def viewpoints(self) -> list[str]:
        """Included viewpoints (the navigation graph's nodes), sorted."""
        return sorted(self.scan.graph.nodes)

    def neighbours(self, viewpoint: str) -> list[str]:
        return sorted(self.scan.graph.neighbors(viewpoint))

    def floor_point(self, viewpoint: str) -> np.ndarray:
        v = self.scan.viewpoints[viewpoint]
        x, y, z = v.position
        return np.array([x, y, z - v.height])

    def cameras(self, viewpoint: str) -> list[Any]:
        """The 36 cameras of a viewpoint at the render size."""
        from fixtures.render import CameraModel

        pos = self.scan.viewpoints[viewpoint].position
        return [CameraModel.for_view(pos, i, self.width, self.height) for i in range(N_VIEWS)]

    def renders(self, viewpoint: str) -> list[Any]:
        """The 36 ``ViewRender`` of a viewpoint (fixture worlds only)."""
        if self._renders is not None and self._renders[0] == viewpoint:
            return self._renders[1]
        from fixtures.render import render_panorama

        views = render_panorama(self.geometry, viewpoint, self.width, self.height)
        self._renders = (viewpoint, views)
        return views

    @cached_property
    def walkable_ids(self) -> np.ndarray:
        """objIds of floor coverings (rugs, carpets, mats): the prompt "the floor, the ground,
        the carpet" asks for them, and the true clearance walks over them."""
        ids = [int(o.id) for o in self.geometry.objects
               if any(w in o.name.replace("#", " ").split() for w in ("rug", "carpet", "mat"))]
        return np.array(sorted(ids), dtype=np.int32)


def open_context(world: World, scan: str, width: int, height: int) -> ScanContext:
    return ScanContext(world, world.scan(scan), width, height)
