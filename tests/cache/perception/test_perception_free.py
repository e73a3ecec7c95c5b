"""FREE raycasting: analytic cases on synthetic masks, and agreement with the fixture world's
ground-truth clearance on the renderer's exact masks (error statistics also for sim masks)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from test_perception_support import fixture_world, smallest_scans

from cache.perception.errors import ImageSizeError
from cache.perception.free import FreeConfig, free_rays

W, H = 64, 48
CAM_H = 1.5


def _cams():  # type: ignore[no-untyped-def]
    from fixtures.render import CameraModel

    return [CameraModel.for_view((0.0, 0.0, CAM_H), i, W, H) for i in range(36)]


def _expected_steps(valid_at_distance, step=0.1, n=50) -> int:  # type: ignore[no-untyped-def]
    """Count consecutive valid steps, the blind zone below the lowest view counting as valid."""
    for k in range(1, n + 1):
        d = k * step
        if math.degrees(math.atan2(CAM_H, d)) > 60.0:  # below the -30 deg view's lower edge
            continue
        if not valid_at_distance(d):
            return k - 1
    return n


def test_floor_edge_straight_ahead() -> None:
    # view 0 looks along +y, 30 deg down; its floor mask ends (going up the image) at row r0;
    # every other view sees floor everywhere, so the view-0 edge decides while view 0 is used.
    cams = _cams()
    r0 = 20
    masks = [np.ones((H, W), bool) for _ in range(36)]
    masks[0][:r0] = False
    f = (H / 2) / math.tan(math.radians(30))

    def ok(d: float) -> bool:
        dep = math.atan2(CAM_H, d)
        if math.degrees(dep) < 15:  # closer to view 12's centre: that view (all floor) is used
            return True
        v = H / 2 + f * math.tan(dep - math.radians(30))
        return math.floor(v) >= r0

    ray = free_rays(np.zeros(3), [np.array([0.0, 4.0, 0.0])], cams, masks, [()] * 36,
                    FreeConfig(max_distance=5.0))[0]
    steps = _expected_steps(ok)
    assert ray.steps == steps and ray.clearance == pytest.approx(steps * 0.1)
    assert ray.stop == "floor" and ray.view == 0
    assert 1.5 < ray.clearance < 3.5


def test_door_box_stops_the_ray() -> None:
    cams = _cams()
    masks = [np.ones((H, W), bool) for _ in range(36)]
    boxes: list[tuple] = [()] * 36
    boxes[0] = ((0.0, 0.0, 640.0, 300.0),)  # the top of view 0 down to y=300 (of 480)
    f = (H / 2) / math.tan(math.radians(30))

    def ok(d: float) -> bool:
        dep = math.atan2(CAM_H, d)
        if math.degrees(dep) < 15:
            return True
        v = H / 2 + f * math.tan(dep - math.radians(30))
        return v * 480 / H >= 300

    ray = free_rays(np.zeros(3), [np.array([0.0, 3.0, 0.0])], cams, masks, boxes,
                    FreeConfig(max_distance=5.0))[0]
    assert ray.stop == "door" and ray.steps == _expected_steps(ok)


def test_open_floor_runs_to_the_cap_and_direction_is_horizontal() -> None:
    cams = _cams()
    masks = [np.ones((H, W), bool) for _ in range(36)]
    # the neighbour is 0.5 m higher (stairs): only its x-y direction counts
    rays = free_rays(np.zeros(3), [np.array([3.0, 0.0, 0.5]), np.array([-1.0, -1.0, 0.0])],
                     cams, masks, [()] * 36, FreeConfig(max_distance=4.0))
    assert [(r.clearance, r.steps, r.stop) for r in rays] == [(4.0, 40, "max")] * 2


def test_mask_of_the_wrong_size_is_an_error() -> None:
    cams = _cams()
    masks = [np.ones((H, W), bool) for _ in range(35)] + [np.ones((24, 32), bool)]
    with pytest.raises(ImageSizeError, match="view 35"):
        free_rays(np.zeros(3), [np.array([1.0, 0, 0])], cams, masks, [()] * 36)


def _errors(world, scan, noisy: bool):  # type: ignore[no-untyped-def]
    from cache.perception.backends.sim import SimBackend, SimErrorModel
    from cache.perception.inputs import open_context
    from fixtures.render import true_clearance

    ctx = open_context(world, scan, W, H)
    exact = SimBackend(errors=SimErrorModel(mask_noise=False), similarity="fallback")
    sim = SimBackend(similarity="fallback")
    out: dict[str, list[tuple[float, float]]] = {"exact": [], "sim": []}
    for vp in ctx.viewpoints:
        nbs = ctx.neighbours(vp)
        truth = [true_clearance(ctx.geometry, vp, n) for n in nbs]
        for name, b in (("exact", exact), ("sim", sim)):
            m = b.perceive(ctx, vp, frozenset({"masks"}), []).masks
            rays = free_rays(ctx.floor_point(vp), [ctx.floor_point(n) for n in nbs],
                             ctx.cameras(vp), [x.floor_mask() for x in m],
                             [x.door_boxes for x in m])
            out[name] += [(r.clearance, t) for r, t in zip(rays, truth, strict=True)]
    return out


def test_free_matches_true_clearance_on_exact_masks(tmp_path_factory) -> None:  # type: ignore[no-untyped-def]
    """Tolerance: one 10 cm step plus the floor footprint of 1.5 pixels at the true distance
    (d^2 / h x pixel angle: a 64x48 view cannot place a far wall more precisely); at least 90%
    of edges within it, median error <= 10 cm, mean absolute error <= 15 cm."""
    world = fixture_world(tmp_path_factory)
    scan = smallest_scans(world, 1)[0]
    res = _errors(world, scan, noisy=False)
    pix = math.radians(60.0 / H)
    stats = {}
    for name, pairs in res.items():
        est = np.array([p[0] for p in pairs])
        tru = np.array([p[1] for p in pairs])
        err = est - tru
        tol = 0.1 + 1.5 * pix * tru ** 2 / 1.5
        stats[name] = dict(n=len(err), mae=float(np.abs(err).mean()),
                           median=float(np.median(np.abs(err))),
                           p90=float(np.quantile(np.abs(err), 0.9)),
                           max=float(np.abs(err).max()), bias=float(err.mean()),
                           within=float((np.abs(err) <= tol + 1e-9).mean()))
    print(f"\nFREE vs true clearance, scan {scan}, {W}x{H} views:")
    for name, s in stats.items():
        print(f"  {name:5s} masks: n={s['n']} MAE={s['mae']:.3f} m  median={s['median']:.3f} m  "
              f"p90={s['p90']:.3f} m  max={s['max']:.2f} m  bias={s['bias']:+.3f} m  "
              f"within tolerance={s['within']:.1%}")
    e = stats["exact"]
    assert e["n"] > 20
    assert e["within"] >= 0.90 and e["median"] <= 0.1 + 1e-9 and e["mae"] <= 0.15
    # the simulated masks are noisier but still informative
    assert stats["sim"]["mae"] < 0.6 and stats["sim"]["mae"] >= e["mae"]
