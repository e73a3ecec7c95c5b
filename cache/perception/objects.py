"""Where an object entry points: a box in a view <-> a direction from the viewpoint.

VLN-DUET's object-feature files give each object a direction (heading, elevation of its centre,
radians) and a size (w, h in 640x480 view pixels); the cache stores a view index and a box as
well. Both conversions use the fixture renderer's camera (``fixtures.render``: VFOV 60 degrees,
square pixels, the MP3D view discretisation), which is MatterSim's.
"""

from __future__ import annotations

import numpy as np

from cache.perception.types import VIEW_HEIGHT, VIEW_WIDTH, view_index


def _rotation(view: int) -> tuple[np.ndarray, float]:
    from fixtures.render import CameraModel

    cam = CameraModel.for_view((0.0, 0.0, 0.0), int(view), VIEW_WIDTH, VIEW_HEIGHT)
    return cam.camera_to_world[:3, :3], cam.focal


def box_direction(view: int, box: tuple[float, float, float, float] | np.ndarray
                  ) -> tuple[float, float]:
    """(heading, elevation), radians, of the centre of ``box`` (x, y, w, h; 640x480) in view
    ``view``; heading in [0, 2 pi)."""
    r, f = _rotation(view)
    x, y, w, h = (float(b) for b in box)
    ray = r @ np.array([(x + w / 2 - VIEW_WIDTH / 2) / f, (y + h / 2 - VIEW_HEIGHT / 2) / f, 1.0])
    heading = float(np.mod(np.arctan2(ray[0], ray[1]), 2 * np.pi))
    elevation = float(np.arctan2(ray[2], np.hypot(ray[0], ray[1])))
    return heading, elevation


def direction_box(direction: tuple[float, float] | np.ndarray,
                  size: tuple[float, float] | np.ndarray, view: int | None = None
                  ) -> tuple[int, tuple[float, float, float, float]]:
    """(view, box): the box of size (w, h) centred where ``direction`` projects into ``view``
    (default: the view nearest the direction), clipped to the 640x480 frame."""
    heading, elevation = float(direction[0]), float(direction[1])
    v = int(view_index(np.array([heading]), np.array([elevation]))[0]) if view is None \
        else int(view)
    r, f = _rotation(v)
    ray = np.array([np.sin(heading) * np.cos(elevation), np.cos(heading) * np.cos(elevation),
                    np.sin(elevation)])
    cam = r.T @ ray
    z = cam[2] if cam[2] > 1e-6 else 1e-6
    cx = f * cam[0] / z + VIEW_WIDTH / 2
    cy = f * cam[1] / z + VIEW_HEIGHT / 2
    w, h = float(size[0]), float(size[1])
    x0 = min(max(cx - w / 2, 0.0), VIEW_WIDTH)
    y0 = min(max(cy - h / 2, 0.0), VIEW_HEIGHT)
    x1 = min(max(cx + w / 2, 0.0), VIEW_WIDTH)
    y1 = min(max(cy + h / 2, 0.0), VIEW_HEIGHT)
    return v, (round(x0, 1), round(y0, 1), round(x1 - x0, 1), round(y1 - y0, 1))
