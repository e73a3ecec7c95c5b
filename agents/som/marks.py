"""Set-of-Marks overlays: where a candidate appears in the 36 views, and numbered red markers.

Pure functions, no agent state. Conventions are MP3D's (and ``fixtures.render``'s): view index
= elevation_index * 12 + heading_index, headings 0, 30, ..., 330 degrees, elevations -30, 0, +30;
heading measured clockwise seen from above (positive to the right), elevation positive up; a
pinhole camera with a 60-degree vertical field of view and square pixels, principal point at
the image centre; pixel (x, y) from the image's top-left corner, x right, y down (the centre of
pixel column j is x = j + 0.5). A view image may be of any resolution (REVERIE's frame is
640x480; the fixture world's cache stores 64x48 by default).

A candidate's heading and elevation are relative to the agent (``Observation.candidates``); the
views are absolute, so ``agent_heading`` (``Observation.heading``) turns one into the other
(the agent's elevation is 0 in this harness).

``draw_marks`` paints filled red circles with white numbers (a built-in 3x5 pixel font, scaled)
and returns PNG bytes: the same input bytes and marks always give the same output bytes.
"""

from __future__ import annotations

import io
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from cachetools import LRUCache

VFOV_DEG = 60.0
N_HEADINGS = 12
ELEVATIONS_DEG = (-30.0, 0.0, 30.0)
N_VIEWS = N_HEADINGS * len(ELEVATIONS_DEG)
RED = (230, 25, 25)
WHITE = (255, 255, 255)


@dataclass(frozen=True)
class Placement:
    """Where a direction appears in one view: view index (0..35) and pixel (x, y)."""

    view: int
    x: float
    y: float


@dataclass(frozen=True)
class Mark:
    """One marker to draw: its number and its centre (x, y) in pixels."""

    label: int
    x: float
    y: float


def view_angles(view: int) -> tuple[float, float]:
    """Absolute (heading, elevation) in radians of view ``view`` (0..35)."""
    if not 0 <= view < N_VIEWS:
        raise ValueError(f"view index {view} outside 0..{N_VIEWS - 1}")
    e, k = divmod(view, N_HEADINGS)
    return math.radians(k * 360.0 / N_HEADINGS), math.radians(ELEVATIONS_DEG[e])


def direction(heading: float, elevation: float) -> tuple[float, float, float]:
    """Unit world vector (x, y, z) of an absolute heading/elevation (z up, heading 0 = +y)."""
    ce = math.cos(elevation)
    return math.sin(heading) * ce, math.cos(heading) * ce, math.sin(elevation)


def project_to_view(heading: float, elevation: float, view: int, width: int = 640,
                    height: int = 480, agent_heading: float = 0.0) -> tuple[float, float] | None:
    """Pixel (x, y) of the direction (relative ``heading``/``elevation``, radians) in view
    ``view`` of a ``width`` x ``height`` image, or None when the view does not show it (behind
    the camera or outside the frame)."""
    vh, ve = view_angles(view)
    px, py, pz = direction(agent_heading + heading, elevation)
    ch, sh, ce, se = math.cos(vh), math.sin(vh), math.cos(ve), math.sin(ve)
    # camera axes in the world: right, down, forward (OpenCV's x, y, z)
    right = (ch, -sh, 0.0)
    forward = (sh * ce, ch * ce, se)
    up = (right[1] * forward[2] - right[2] * forward[1],
          right[2] * forward[0] - right[0] * forward[2],
          right[0] * forward[1] - right[1] * forward[0])
    cx = px * right[0] + py * right[1] + pz * right[2]
    cy = -(px * up[0] + py * up[1] + pz * up[2])
    cz = px * forward[0] + py * forward[1] + pz * forward[2]
    if cz <= 1e-9:
        return None
    f = (height / 2) / math.tan(math.radians(VFOV_DEG) / 2)
    x = f * cx / cz + width / 2
    y = f * cy / cz + height / 2
    if not (0 <= x < width and 0 <= y < height):
        return None
    return x, y


def placements(heading: float, elevation: float, width: int = 640, height: int = 480,
               agent_heading: float = 0.0) -> tuple[Placement, ...]:
    """Every view that shows the direction (relative ``heading``/``elevation``), nearest to
    the image centre first (ties by view index): the first is where to mark it."""
    out = []
    for v in range(N_VIEWS):
        p = project_to_view(heading, elevation, v, width, height, agent_heading)
        if p is not None:
            out.append(Placement(v, p[0], p[1]))
    cx, cy = width / 2, height / 2
    return tuple(sorted(out, key=lambda p: ((p.x - cx) ** 2 + (p.y - cy) ** 2, p.view)))


def marks_for_view(candidates: Sequence[tuple[float, float]], view: int, width: int = 640,
                   height: int = 480, agent_heading: float = 0.0, first_label: int = 1
                   ) -> tuple[Mark, ...]:
    """Marks for the candidates (relative heading, elevation) that ``view`` shows, numbered by
    their position in ``candidates`` from ``first_label``."""
    out = []
    for i, (h, e) in enumerate(candidates):
        p = project_to_view(h, e, view, width, height, agent_heading)
        if p is not None:
            out.append(Mark(first_label + i, p[0], p[1]))
    return tuple(out)


# ---- drawing ------------------------------------------------------------------------------------

_DIGITS = {
    "0": ("111", "101", "101", "101", "111"), "1": ("010", "110", "010", "010", "111"),
    "2": ("111", "001", "111", "100", "111"), "3": ("111", "001", "111", "001", "111"),
    "4": ("101", "101", "111", "001", "001"), "5": ("111", "100", "111", "001", "111"),
    "6": ("111", "100", "111", "101", "111"), "7": ("111", "001", "001", "001", "001"),
    "8": ("111", "101", "111", "101", "111"), "9": ("111", "101", "111", "001", "111"),
}


def _glyphs(text: str) -> np.ndarray:
    """(5, 4n - 1) bool bitmap of a string of digits (one blank column between digits)."""
    cols = []
    for i, ch in enumerate(text):
        if ch not in _DIGITS:
            raise ValueError(f"marks are numbered with digits, not {text!r}")
        if i:
            cols.append(np.zeros((5, 1), dtype=bool))
        cols.append(np.array([[c == "1" for c in row] for row in _DIGITS[ch]], dtype=bool))
    return np.concatenate(cols, axis=1)


def default_radius(width: int, height: int) -> int:
    """Marker radius in pixels: 4% of the shorter side, at least 5 (room for two digits)."""
    return max(5, round(0.04 * min(width, height)))


#: Marked images of this process by (image bytes, marks, radius), at most this many bytes of
#: output: episodes that stand where others stood, facing the same way, draw the same marks
#: on the same views (on the paper fixture 831 different images of 6,841 drawn).
DRAWN_BYTES = 64 << 20
_drawn: LRUCache[tuple[bytes, tuple[Mark, ...], int | None], bytes] = LRUCache(
    DRAWN_BYTES, getsizeof=len)


def draw_marks(image: bytes, marks: Sequence[Mark], radius: int | None = None) -> bytes:
    """PNG bytes of ``image`` (PNG or JPEG bytes) with a filled red circle and a white number
    at each mark. A marker is moved just inside the frame when its centre is too close to an
    edge to show whole. Deterministic: same bytes and marks, same output bytes (memoised per
    process, ``DRAWN_BYTES``)."""
    key = (bytes(image), tuple(marks), radius)
    out = _drawn.get(key)
    if out is None:
        out = _draw(*key)
        if len(out) <= _drawn.maxsize:
            _drawn[key] = out
    return out


def _draw(image: bytes, marks: Sequence[Mark], radius: int | None) -> bytes:
    from PIL import Image

    with Image.open(io.BytesIO(image)) as im:
        rgb = np.array(im.convert("RGB"))
    h, w = rgb.shape[:2]
    r = default_radius(w, h) if radius is None else int(radius)
    if r < 1:
        raise ValueError(f"marker radius must be positive, not {radius}")
    for m in marks:
        cx = min(max(float(m.x), r), w - r)
        cy = min(max(float(m.y), r), h - r)
        # the pixels whose centre is within r of (cx, cy), tested only in the box around it
        bx0, bx1 = max(0, math.floor(cx - r) - 1), min(w, math.ceil(cx + r) + 1)
        by0, by1 = max(0, math.floor(cy - r) - 1), min(h, math.ceil(cy + r) + 1)
        xs = np.arange(bx0, bx1)[None, :]
        ys = np.arange(by0, by1)[:, None]
        disk = (xs + 0.5 - cx) ** 2 + (ys + 0.5 - cy) ** 2 <= r * r
        rgb[by0:by1, bx0:bx1][disk] = RED
        glyph = _glyphs(str(int(m.label)))
        # the largest integer scale that fits the number inside the circle's inner square
        inner = 2 * r / math.sqrt(2)
        scale = max(1, int(min(inner / glyph.shape[1], inner / glyph.shape[0])))
        big = np.kron(glyph, np.ones((scale, scale), dtype=bool))
        gh, gw = big.shape
        x0 = int(math.floor(cx - gw / 2 + 0.5))
        y0 = int(math.floor(cy - gh / 2 + 0.5))
        gx0, gy0 = max(0, -x0), max(0, -y0)
        gx1, gy1 = min(gw, w - x0), min(gh, h - y0)
        if gx1 > gx0 and gy1 > gy0:
            region = rgb[y0 + gy0:y0 + gy1, x0 + gx0:x0 + gx1]
            region[big[gy0:gy1, gx0:gx1]] = WHITE
    buf = io.BytesIO()
    Image.fromarray(rgb, "RGB").save(buf, format="PNG", compress_level=6)
    return buf.getvalue()
