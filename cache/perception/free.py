"""FREE: Free-space Raycasting Estimation Engine (paper, section 4.3 and appendix).

For a candidate move v_t -> v, a ray starts at the floor point under the agent's camera and
heads horizontally toward v's floor point in 10 cm steps (it does not stop at v: FREE estimates
how far the agent *can* move that way). Each step point is projected with the views' pinhole
intrinsics/extrinsics into the 36 views; of the views it falls inside, the one where it lies
closest to the image centre is used. The ray stops at the first point that is off the floor
mask there, or inside one of that view's door-frame boxes; clearance = valid steps x 0.1 m.

Two choices the paper leaves open, stated here:
* the floor right under the camera lies below the lowest view (elevation -30 degrees, VFOV 60
  degrees: nearer than height / tan 60 degrees, about 0.9 m) and is seen by no view; the points
  before the first one any view sees count as valid (the agent stands there). A point seen by
  no view after that ends the ray (``unseen``);
* the walk direction is horizontal (the z of the neighbour is ignored), as the ground truth
  ``fixtures.render.true_clearance`` defines it; ``max_distance`` caps the walk.

Known limits (measured on the fixture world, see ``tests/cache/perception/test_perception_free.py``): a pixel of
a 64x48 view covers d^2/h x 1.25 degrees of floor at distance d, so far walls and thin obstacle
corners are placed coarsely; a door-frame box, being a box, also covers some floor beside the
opening when seen at an angle, ending rays early; on a stair landing the blind zone is counted
as walkable although the walk would step down.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from cache.perception.errors import ImageSizeError
from cache.perception.types import VIEW_HEIGHT, VIEW_WIDTH, Box, FreeRay

STOP_FLOOR = "floor"
STOP_DOOR = "door"
STOP_UNSEEN = "unseen"
STOP_MAX = "max"


@dataclass(frozen=True)
class FreeConfig:
    """step: ray step, metres (the paper's 10 cm). max_distance: cap on the walk, metres."""

    step: float = 0.1
    max_distance: float = 20.0

    def spec(self) -> dict[str, object]:
        return {"algorithm": "free-v1", "step": self.step, "max_distance": self.max_distance,
                "view_choice": "closest-to-centre", "blind_zone": "valid-until-first-seen",
                "direction": "horizontal"}


def _check_sizes(cameras: Sequence[object], floor_masks: Sequence[np.ndarray]) -> None:
    if len(cameras) != len(floor_masks):
        raise ImageSizeError(f"FREE got {len(cameras)} cameras and {len(floor_masks)} masks")
    for i, (cam, m) in enumerate(zip(cameras, floor_masks, strict=True)):
        shape = (cam.height, cam.width)  # type: ignore[attr-defined]
        if m.shape != shape:
            raise ImageSizeError(f"view {i}: floor mask is {m.shape[1]}x{m.shape[0]}, the "
                                 f"camera is {shape[1]}x{shape[0]}")


def free_rays(start: np.ndarray, targets: Sequence[np.ndarray], cameras: Sequence[object],
              floor_masks: Sequence[np.ndarray], door_boxes: Sequence[Sequence[Box]],
              config: FreeConfig = FreeConfig()) -> list[FreeRay]:
    """FREE clearance from floor point ``start`` toward each of ``targets`` (floor points).

    cameras: one ``fixtures.render.CameraModel``-like object per view (``width``, ``height``,
    ``project``), at the masks' resolution. floor_masks: (H, W) bool per view. door_boxes:
    per view, door-frame boxes (x, y, w, h) in 640x480 view pixels."""
    _check_sizes(cameras, floor_masks)
    n = int(math.ceil(config.max_distance / config.step - 1e-9))
    k = np.arange(1, n + 1, dtype=np.float64)
    start = np.asarray(start, dtype=np.float64)
    dirs = []
    for t in targets:
        d = np.asarray(t, dtype=np.float64)[:2] - start[:2]
        norm = float(np.linalg.norm(d))
        dirs.append(d / norm if norm > 1e-9 else np.zeros(2))
    if not dirs:
        return []
    dv = np.stack(dirs)  # (R, 2)
    pts = np.empty((len(dirs), n, 3))
    pts[:, :, 0] = start[0] + k[None, :] * config.step * dv[:, 0:1]
    pts[:, :, 1] = start[1] + k[None, :] * config.step * dv[:, 1:2]
    pts[:, :, 2] = start[2]
    flat = pts.reshape(-1, 3)

    best_view = np.full(len(flat), -1, dtype=np.int64)
    best_d = np.full(len(flat), np.inf)
    best_uv = np.zeros((len(flat), 2))
    for i, cam in enumerate(cameras):
        pr = cam.project(flat)  # type: ignore[attr-defined]
        w, h = cam.width, cam.height  # type: ignore[attr-defined]
        dc = ((pr.pixels[:, 0] - w / 2) / w) ** 2 + ((pr.pixels[:, 1] - h / 2) / h) ** 2
        better = pr.inside & (dc < best_d)
        best_view[better] = i
        best_d[better] = dc[better]
        best_uv[better] = pr.pixels[better]

    seen = best_view >= 0
    floor_ok = np.zeros(len(flat), dtype=bool)
    in_door = np.zeros(len(flat), dtype=bool)
    for i, cam in enumerate(cameras):
        sel = np.flatnonzero(best_view == i)
        if sel.size == 0:
            continue
        w, h = cam.width, cam.height  # type: ignore[attr-defined]
        u, v = best_uv[sel, 0], best_uv[sel, 1]
        col = np.clip(np.floor(u).astype(np.int64), 0, w - 1)
        row = np.clip(np.floor(v).astype(np.int64), 0, h - 1)
        floor_ok[sel] = floor_masks[i][row, col]
        U, V = u * (VIEW_WIDTH / w), v * (VIEW_HEIGHT / h)  # noqa: N806
        hit = np.zeros(sel.size, dtype=bool)
        for (bx, by, bw, bh) in door_boxes[i]:
            hit |= (U >= bx) & (U < bx + bw) & (V >= by) & (V < by + bh)
        in_door[sel] = hit

    seen2 = seen.reshape(len(dirs), n)
    floor2 = floor_ok.reshape(len(dirs), n)
    door2 = in_door.reshape(len(dirs), n)
    view = best_view.reshape(len(dirs), n)
    out: list[FreeRay] = []
    for r in range(len(dirs)):
        if not dv[r].any():
            out.append(FreeRay(0.0, 0, STOP_UNSEEN, -1))
            continue
        s = seen2[r]
        first_seen = int(np.argmax(s)) if s.any() else n
        blind = np.arange(n) < first_seen
        valid = blind | (s & floor2[r] & ~door2[r])
        bad = np.flatnonzero(~valid)
        if bad.size == 0:
            out.append(FreeRay(round(n * config.step, 6), n, STOP_MAX, -1))
            continue
        j = int(bad[0])
        if not s[j]:
            stop = STOP_UNSEEN
        elif door2[r, j]:
            stop = STOP_DOOR
        else:
            stop = STOP_FLOOR
        out.append(FreeRay(round(j * config.step, 6), j, stop, int(view[r, j])))
    return out
