"""Exact floor and door-frame segmentation of rendered fixture views, and mask utilities.

"Exact" answers what the paper's prompts ask for, from the renderer's ground truth:
* floor ("the floor, the ground, the carpet"): pixels whose first surface is a room floor, plus
  floor coverings (rugs), which the prompt includes and the true clearance walks over;
* door frame ("the door frame"): the renderer's door-frame pixels; and one box per door whose
  frame is visible in the view: the projection of the whole frame's 3-D extent (jambs and
  lintel), clipped to the image, as an annotator (or Grounding-DINO) boxes a door frame even
  when its lintel is out of view. FREE stops inside these boxes.
"""

from __future__ import annotations

import numpy as np

from cache.perception.types import VIEW_HEIGHT, VIEW_WIDTH, Box


def walkable_mask(render: object, walkable_ids: np.ndarray) -> np.ndarray:
    """Floor pixels plus pixels of floor-covering objects."""
    floor: np.ndarray = np.array(render.floor_mask, dtype=np.bool_)  # type: ignore[attr-defined]
    if walkable_ids.size:
        floor = floor | np.isin(render.object_id, walkable_ids)  # type: ignore[attr-defined]
    return floor


def _box_edge_points(lo: np.ndarray, hi: np.ndarray, samples: int = 17) -> np.ndarray:
    t = np.linspace(0.0, 1.0, samples)
    corners = np.array([[lo[0] if i & 1 == 0 else hi[0], lo[1] if i & 2 == 0 else hi[1],
                         lo[2] if i & 4 == 0 else hi[2]] for i in range(8)])
    pts = []
    for a in range(8):
        for b in range(a + 1, 8):
            if bin(a ^ b).count("1") == 1:
                pts.append(corners[a] + t[:, None] * (corners[b] - corners[a]))
    return np.concatenate(pts)


def door_boxes(render: object, geometry: object, min_pixels: int = 1) -> list[tuple[str, Box]]:
    """(door id, box) for every door with at least ``min_pixels`` frame pixels in the view;
    boxes in 640x480 view pixels."""
    dm = np.array(render.door_frame_mask, dtype=np.bool_)  # type: ignore[attr-defined]
    if not dm.any():
        return []
    cam = render.camera  # type: ignore[attr-defined]
    rows, cols = np.nonzero(dm)
    pix = np.stack([cols + 0.5, rows + 0.5], axis=1)
    pts = cam.back_project(pix, render.depth[rows, cols])  # type: ignore[attr-defined]
    out: list[tuple[str, Box]] = []
    sx, sy = VIEW_WIDTH / cam.width, VIEW_HEIGHT / cam.height
    for door in geometry.doors:  # type: ignore[attr-defined]
        lo = np.min([f.box.min for f in door.frame], axis=0)
        hi = np.max([f.box.max for f in door.frame], axis=0)
        near = np.all((pts >= lo - 0.02) & (pts <= hi + 0.02), axis=1)
        if int(near.sum()) < min_pixels:
            continue
        pr = cam.project(_box_edge_points(np.asarray(lo), np.asarray(hi)))
        ok = pr.depth > 0.05
        if not ok.any():
            continue
        u = np.clip(pr.pixels[ok, 0], 0, cam.width)
        v = np.clip(pr.pixels[ok, 1], 0, cam.height)
        x0, x1, y0, y1 = u.min(), u.max(), v.min(), v.max()
        if x1 - x0 < 1e-6 or y1 - y0 < 1e-6:
            continue
        out.append((door.id, (round(float(x0 * sx), 1), round(float(y0 * sy), 1),
                              round(float((x1 - x0) * sx), 1), round(float((y1 - y0) * sy), 1))))
    return out


def shift(mask: np.ndarray, dy: int, dx: int) -> np.ndarray:
    """``mask`` moved by (dy, dx), False shifted in."""
    out = np.zeros_like(mask)
    h, w = mask.shape
    ys, yd = (slice(0, h - dy), slice(dy, h)) if dy >= 0 else (slice(-dy, h), slice(0, h + dy))
    xs, xd = (slice(0, w - dx), slice(dx, w)) if dx >= 0 else (slice(-dx, w), slice(0, w + dx))
    out[yd, xd] = mask[ys, xs]
    return out


def erode(mask: np.ndarray) -> np.ndarray:
    """4-neighbour erosion by one pixel (image borders do not erode)."""
    m = mask.copy()
    pad = np.pad(mask, 1, mode="edge")
    for dy, dx in ((1, 0), (-1, 0), (0, 1), (0, -1)):
        m &= pad[1 + dy:1 + dy + mask.shape[0], 1 + dx:1 + dx + mask.shape[1]]
    return m


def dilate(mask: np.ndarray) -> np.ndarray:
    return ~erode(~mask)


def boundary(mask: np.ndarray) -> np.ndarray:
    """Pixels on either side of the mask's edge."""
    return dilate(mask) & ~erode(mask)
