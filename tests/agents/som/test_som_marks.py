"""Set-of-Marks geometry and drawing (agents/som/marks.py): hand-worked projections, agreement
with the renderer's camera, and markers that change the pixels at the mark and nowhere else."""

from __future__ import annotations

import io
import math

import numpy as np
import pytest
from PIL import Image

from agents.som.marks import (
    RED,
    WHITE,
    Mark,
    default_radius,
    draw_marks,
    marks_for_view,
    placements,
    project_to_view,
)

D30 = math.radians(30)


def _png(rgb: np.ndarray) -> bytes:
    buf = io.BytesIO()
    Image.fromarray(rgb).save(buf, format="PNG")
    return buf.getvalue()


def _pixels(data: bytes) -> np.ndarray:
    with Image.open(io.BytesIO(data)) as im:
        assert im.format == "PNG"
        return np.asarray(im.convert("RGB")).astype(int)


def test_straight_ahead_is_the_centre_of_the_front_view() -> None:
    assert project_to_view(0.0, 0.0, 12) == pytest.approx((320.0, 240.0))
    best = placements(0.0, 0.0)[0]
    assert (best.view, best.x, best.y) == (12, pytest.approx(320.0), pytest.approx(240.0))


def test_thirty_degrees_right_is_the_next_views_centre() -> None:
    best = placements(D30, 0.0)[0]
    assert best.view == 13 and (best.x, best.y) == (pytest.approx(320.0), pytest.approx(240.0))
    # the front view shows it too, right of centre: x = f tan 30 + w / 2 with f = 240 / tan 30
    x, y = project_to_view(D30, 0.0, 12)  # type: ignore[misc]
    assert x == pytest.approx(560.0) and y == pytest.approx(240.0)
    # 30 degrees left, the previous view (heading 330)
    assert placements(-D30, 0.0)[0].view == 23


def test_behind_is_not_in_the_front_view() -> None:
    assert project_to_view(math.pi, 0.0, 12) is None
    assert 12 not in {p.view for p in placements(math.pi, 0.0)}
    assert placements(math.pi, 0.0)[0].view == 18
    # 90 degrees right is outside the front view's 75-degree horizontal field too
    assert project_to_view(math.pi / 2, 0.0, 12) is None


def test_elevation_and_the_agents_heading() -> None:
    assert placements(0.0, D30)[0].view == 24 and placements(0.0, -D30)[0].view == 0
    # a little up: above the centre (y smaller)
    assert project_to_view(0.0, math.radians(5), 12)[1] < 240  # type: ignore[index]
    # relative heading 0 for an agent facing 90 degrees: the view at heading 90
    assert placements(0.0, 0.0, agent_heading=math.pi / 2)[0].view == 15
    # small images: the same geometry in their pixels
    assert project_to_view(0.0, 0.0, 12, 64, 48) == pytest.approx((32.0, 24.0))


def test_projection_agrees_with_the_renderer_camera() -> None:
    from fixtures.render import CameraModel

    rng = np.random.default_rng(0)
    for _ in range(200):
        h, e = rng.uniform(-math.pi, math.pi), rng.uniform(-0.9, 0.9)
        view = int(rng.integers(0, 36))
        cam = CameraModel.for_view((0.0, 0.0, 0.0), view, 64, 48)
        p = np.array([[math.sin(h) * math.cos(e), math.cos(h) * math.cos(e), math.sin(e)]])
        proj = cam.project(p)
        got = project_to_view(h, e, view, 64, 48)
        assert (got is not None) == bool(proj.inside[0])
        if got is not None:
            assert got == pytest.approx(tuple(proj.pixels[0]), abs=1e-9)


def test_marks_for_a_view_keep_the_candidates_numbers() -> None:
    cands = [(math.pi, 0.0), (0.0, 0.0), (D30, 0.0)]
    marks = marks_for_view(cands, 12)
    assert [m.label for m in marks] == [2, 3]
    assert (marks[0].x, marks[0].y) == (pytest.approx(320.0), pytest.approx(240.0))


def test_drawing_changes_the_marker_and_nothing_far_from_it() -> None:
    rng = np.random.default_rng(1)
    base = rng.integers(0, 256, (48, 64, 3), dtype=np.uint8)
    img = _png(base)
    out = draw_marks(img, [Mark(3, 20.0, 24.0)])
    px = _pixels(out)
    r = default_radius(64, 48)
    ys, xs = np.mgrid[0:48, 0:64]
    dist = np.hypot(xs + 0.5 - 20.0, ys + 0.5 - 24.0)
    changed = np.any(px != base, axis=2)
    assert changed[24, 20] and not changed[dist > r + 1].any()
    inside = dist <= r
    colours = {tuple(c) for c in px[inside]}
    assert colours <= {RED, WHITE} and WHITE in colours and RED in colours
    assert (px[inside] == WHITE).all(axis=1).sum() >= 7  # the digit 3 has 11 pixels at scale 1
    assert draw_marks(img, [Mark(3, 20.0, 24.0)]) == out  # deterministic
    assert np.array_equal(_pixels(draw_marks(img, [])), base.astype(int))


def test_drawing_on_a_jpeg_and_near_the_edge() -> None:
    base = np.full((480, 640, 3), 90, dtype=np.uint8)
    buf = io.BytesIO()
    Image.fromarray(base).save(buf, format="JPEG", quality=90)
    jpeg = buf.getvalue()
    out = _pixels(draw_marks(jpeg, [Mark(12, 639.0, 0.0), Mark(1, 320.0, 240.0)]))
    r = default_radius(640, 480)
    # pulled inside the frame: the whole circle shows, centred r pixels from the corner
    assert tuple(out[r, 639 - r]) in (RED, WHITE) and tuple(out[0, 639 - r]) in (RED, WHITE)
    assert tuple(out[240, 320]) in (RED, WHITE)
    assert abs(int(out[240, 100].mean()) - 90) <= 2  # far away: the picture itself
    with pytest.raises(ValueError, match="digits"):
        draw_marks(jpeg, [Mark(-1, 5.0, 5.0)])


def test_each_disk_is_every_pixel_whose_centre_is_within_the_radius() -> None:
    """Brute force over the whole image: a pixel is red or white exactly when its centre is
    within r of a marker's (clamped) centre, for markers anywhere, edges and overlaps too."""
    rng = np.random.default_rng(7)
    h, w = 60, 80
    base = np.full((h, w, 3), 40, dtype=np.uint8)
    img = _png(base)
    r = default_radius(w, h)
    for _ in range(12):
        marks = [Mark(int(rng.integers(1, 99)), float(rng.uniform(-5, w + 5)),
                      float(rng.uniform(-5, h + 5))) for _ in range(int(rng.integers(1, 4)))]
        px = _pixels(draw_marks(img, marks))
        ys, xs = np.mgrid[0:h, 0:w]
        inside = np.zeros((h, w), dtype=bool)
        for m in marks:
            cx, cy = min(max(m.x, r), w - r), min(max(m.y, r), h - r)
            inside |= (xs + 0.5 - cx) ** 2 + (ys + 0.5 - cy) ** 2 <= r * r
        painted = np.any(px != 40, axis=2)
        assert np.array_equal(painted, inside), marks


def test_a_marked_image_is_drawn_once_per_process_within_its_byte_budget(
        monkeypatch: pytest.MonkeyPatch) -> None:
    from cachetools import LRUCache

    import agents.som.marks as marks

    drawn: list[tuple[Mark, ...]] = []
    real = marks._draw

    def counting(image: bytes, ms: tuple[Mark, ...], radius: int | None) -> bytes:
        drawn.append(ms)
        return real(image, ms, radius)

    monkeypatch.setattr(marks, "_draw", counting)
    monkeypatch.setattr(marks, "_drawn", LRUCache(10_000, getsizeof=len))
    rng = np.random.default_rng(3)
    img = _png(rng.integers(0, 256, (48, 64, 3), dtype=np.uint8))
    one = draw_marks(img, [Mark(1, 20.0, 24.0)])
    assert draw_marks(img, (Mark(1, 20.0, 24.0),)) == one and len(drawn) == 1
    assert draw_marks(img, [Mark(1, 20.5, 24.0)]) != one and len(drawn) == 2
    assert one == real(img, (Mark(1, 20.0, 24.0),), None)
    for i in range(20):  # each ~9 KB of noise: the budget holds about one of them
        draw_marks(img, [Mark(1, float(i), 10.0)])
    assert marks._drawn.currsize <= 10_000
    assert draw_marks(img, [Mark(1, 20.0, 24.0)]) == one and len(drawn) == 23  # evicted
