"""The images kind: one encoded image per view (0..35) of a viewpoint.

Where the pixels come from, per scan:

* a fixture scan (its geometry exists): the fixture renderer's view (``fixtures.render``) at the
  configured size, as PNG. At the render size of the masks it is the very render the masks and
  the ``hf`` models see (rendered once);
* a real Matterport3D scan, when the user points ``--images DIR`` at their own copy of the
  skybox images, laid out as MP3D ships them:
  ``DIR/<scan>/matterport_skybox_images/<viewpoint>_skybox<k>_sami.jpg``, k = 0..5: the cube map
  projected into the 36 perspective views (VFOV 60 degrees, square pixels), as JPEG;
* otherwise nothing: the kind is recorded unavailable (``NO_SKYBOX``), never invented. A missing
  file under ``--images`` is an error naming it.

The projection reproduces Matterport3DSimulator's renderer (``src/lib/MatterSim.cpp``,
``NavGraph.cpp``): the cube map is bound with GL_TEXTURE_CUBE_MAP_POSITIVE_X = skybox2,
NEGATIVE_X = skybox4, POSITIVE_Y = skybox0, NEGATIVE_Y = skybox5, POSITIVE_Z = skybox1,
NEGATIVE_Z = skybox3 (``SKYBOX_FACE``), placed in the world by the rotation of the viewpoint's
``pose`` (row-major, camera-to-world), and sampled with OpenGL's cube-map face rules. Its camera
(``View = Rx(-pi/2 + elevation) Rz(pi + heading)``, looking down -z) read back with
``glReadPixels`` (bottom row first) makes the image whose pixel of world direction ``p`` (z up,
heading 0 along +y, positive heading to the right: the harness's ``fixtures.render`` camera)
samples the cube map at ``-R^T p``, R the pose rotation. That puts skybox0 (the ceiling) at the
top of an upward view, skybox5 (the floor) at the bottom of a downward one, and each side face
upright and unmirrored. Sampling is bilinear within a face (GL_LINEAR, clamped to its edge).
Large faces are decoded at a reduced JPEG scale (Pillow's ``draft``) when the output resolution
cannot use the full one. Everything is deterministic: the same files give the same bytes.
"""

from __future__ import annotations

import io
import math
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from typing import Any

import numpy as np

from cache.perception.errors import BackendError, PerceptionError
from cache.perception.inputs import ScanContext
from cache.perception.types import IMAGES, N_VIEWS, ViewImage
from harness.core.safepath import component

IMAGES_VERSION = "images-v1"
NO_SKYBOX = "images unavailable: pass --images DIR with the Matterport3D skybox images"
SKYBOX_TEMPLATE = "{scan}/matterport_skybox_images/{viewpoint}_skybox{k}_sami.jpg"
#: OpenGL cube-map face (+X, -X, +Y, -Y, +Z, -Z) -> MP3D skybox index, as MatterSim binds them.
SKYBOX_FACE: tuple[int, ...] = (2, 4, 0, 5, 1, 3)
PNG_LEVEL = 6  # zlib level of the rendered views' PNGs (9 is 4x slower for 8% less)


def encode(rgb: np.ndarray, fmt: str, quality: int = 90) -> bytes:
    """PNG or JPEG bytes of an (H, W, 3) uint8 image (deterministic for one Pillow build)."""
    from PIL import Image

    buf = io.BytesIO()
    im = Image.fromarray(np.ascontiguousarray(rgb, dtype=np.uint8), "RGB")
    if fmt == "png":
        im.save(buf, format="PNG", compress_level=PNG_LEVEL)
    elif fmt == "jpeg":
        im.save(buf, format="JPEG", quality=int(quality), subsampling=0)
    else:
        raise ValueError(f"image format must be png or jpeg, not {fmt!r}")
    return buf.getvalue()


def decode(data: bytes) -> np.ndarray:
    """The (H, W, 3) uint8 pixels of encoded image bytes."""
    from PIL import Image

    with Image.open(io.BytesIO(data)) as im:
        return np.asarray(im.convert("RGB"))


# ---- the cube map ------------------------------------------------------------------------------

def pose_rotation(pose: tuple[float, ...] | list[float]) -> np.ndarray:
    """The 3x3 rotation of a row-major 4x4 MP3D ``pose`` (camera-to-world)."""
    return np.asarray(pose, dtype=np.float64).reshape(4, 4)[:3, :3]


def cube_lookup(dirs: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """OpenGL's cube-map face selection for directions (N, 3) in the cube's frame: the face
    (0..5 for +X, -X, +Y, -Y, +Z, -Z) and the texture coordinates s, t in [0, 1] (s along a
    face image's columns, t along its rows, row 0 first)."""
    x, y, z = dirs[:, 0], dirs[:, 1], dirs[:, 2]
    ax, ay, az = np.abs(x), np.abs(y), np.abs(z)
    face = np.where((ax >= ay) & (ax >= az), np.where(x >= 0, 0, 1),
                    np.where(ay >= az, np.where(y >= 0, 2, 3), np.where(z >= 0, 4, 5)))
    # (sc, tc, ma) per face, OpenGL 2.1 spec table 3.21
    sc = np.select([face == 0, face == 1, face == 2, face == 3, face == 4], [-z, z, x, x, x], -x)
    tc = np.select([face == 0, face == 1, face == 2, face == 3, face == 4], [-y, -y, z, -z, -y],
                   -y)
    ma = np.select([face <= 1, face <= 3], [ax, ay], az)
    ma = np.maximum(ma, 1e-12)
    return face, (sc / ma + 1) / 2, (tc / ma + 1) / 2


def stack_faces(faces: list[np.ndarray]) -> np.ndarray:
    """The six faces (by skybox number) as one (6 * N * N, 3) uint8 array in GL face order
    (+X, -X, +Y, -Y, +Z, -Z), for ``project_cube``."""
    return np.concatenate([faces[k].reshape(-1, 3) for k in SKYBOX_FACE])


@lru_cache(maxsize=4)
def _camera_rays(width: int, height: int) -> np.ndarray:
    """(height * width, 3) float32 camera-frame rays through the pixel centres (x right, y
    down, z forward, z = 1), row-major: ``fixtures.render``'s pinhole, VFOV 60 degrees."""
    from fixtures.render import CameraModel

    cam = CameraModel(width, height, np.eye(4))
    rays = cam.ray_directions().astype(np.float32)
    rays.setflags(write=False)
    return rays


def project_cube(cube: np.ndarray, rotation: np.ndarray, view: int, width: int,
                 height: int) -> np.ndarray:
    """MP3D view ``view`` (0..35) of a viewpoint, (height, width, 3) uint8, from its stacked
    skybox faces (``stack_faces``) and its pose rotation (conventions: the module docstring).
    Bilinear within a face (GL_LINEAR with CLAMP_TO_EDGE)."""
    from fixtures.render import camera_rotation, view_heading_elevation

    n = int(round(math.sqrt(cube.shape[0] / 6)))
    # world ray p = R_cam q for a camera-frame ray q; the lookup direction -R^T p = q M
    r_cam = camera_rotation(*view_heading_elevation(view))
    m = -(r_cam.T @ rotation)
    d = _camera_rays(width, height) @ m.astype(np.float32)
    face, s, t = cube_lookup(d)
    u = np.clip(s * n - 0.5, 0, n - 1)
    v = np.clip(t * n - 0.5, 0, n - 1)
    u0 = u.astype(np.int64)  # floor: u >= 0
    v0 = v.astype(np.int64)
    fu = (u - u0.astype(np.float32))[:, None]
    fv = (v - v0.astype(np.float32))[:, None]
    base = face.astype(np.int64) * (n * n)
    r0 = base + v0 * n
    r1 = base + np.minimum(v0 + 1, n - 1) * n
    c1 = np.minimum(u0 + 1, n - 1)

    def at(i: np.ndarray) -> np.ndarray:
        return cube[i].astype(np.float32)

    top = at(r0 + u0) * (1 - fu) + at(r0 + c1) * fu
    bot = at(r1 + u0) * (1 - fu) + at(r1 + c1) * fu
    out = top * (1 - fv) + bot * fv
    return np.clip(np.rint(out), 0, 255).astype(np.uint8).reshape(height, width, 3)


def skybox_files(images_dir: Path, scan: str, viewpoint: str) -> list[Path]:
    """The six skybox files of a viewpoint, k = 0..5."""
    component(scan, "scan id")
    component(viewpoint, "viewpoint id")
    return [Path(images_dir) / SKYBOX_TEMPLATE.format(scan=scan, viewpoint=viewpoint, k=k)
            for k in range(6)]


def face_size_needed(width: int, height: int) -> int:
    """The face resolution at which a face texel is no larger than an output pixel at the view
    centre (where perspective magnifies least): (height / 2) / tan(30 deg) pixels per unit
    tangent, a face spans 2 units."""
    del width  # square pixels: the vertical focal length is the focal length
    return int(math.ceil(2 * (height / 2) / math.tan(math.radians(30.0))))


def load_faces(files: list[Path], need: int, scan: str, viewpoint: str) -> list[np.ndarray]:
    """Decode the six faces (RGB), at the smallest JPEG scale (1, 1/2, 1/4, 1/8) that keeps at
    least ``need`` pixels a side; every face square and of one size."""
    from PIL import Image, UnidentifiedImageError

    faces = []
    for f in files:
        if not f.is_file():
            raise PerceptionError(f"scan {scan}, viewpoint {viewpoint}: skybox image {f} does "
                                  "not exist (--images must point at the folder holding "
                                  "<scan>/matterport_skybox_images/)")
        try:
            with Image.open(f) as im:
                if im.format == "JPEG" and im.width == im.height and need < im.width:
                    scale = im.width
                    while scale // 2 >= need and scale % 2 == 0 and scale > im.width // 8:
                        scale //= 2
                    im.draft("RGB", (scale, scale))
                faces.append(np.asarray(im.convert("RGB")))
        except (UnidentifiedImageError, OSError) as e:
            raise PerceptionError(f"scan {scan}, viewpoint {viewpoint}: skybox image {f} cannot "
                                  f"be read ({e})") from None
    shapes = {a.shape for a in faces}
    if len(shapes) != 1 or faces[0].shape[0] != faces[0].shape[1]:
        raise PerceptionError(f"scan {scan}, viewpoint {viewpoint}: the skybox faces under "
                              f"{files[0].parent} are not six squares of one size "
                              f"({sorted(a.shape[:2] for a in faces)})")
    return faces


# ---- one backend's image source --------------------------------------------------------------

@dataclass(frozen=True)
class ImageSource:
    """How a backend fills the images kind (see the module docstring).

    width/height: the stored views' resolution (None: the backend's render size).
    images_dir: the user's Matterport3D skybox images (real scans); None: unavailable there.
    jpeg_quality: JPEG quality of the projected real views.
    The spec holds the resolution and the encoding, not ``images_dir``: moving the folder does
    not change the views.
    """

    width: int
    height: int
    images_dir: str | None = None
    jpeg_quality: int = 90

    @classmethod
    def make(cls, render_size: tuple[int, int], images: str | Path | None,
             images_width: int | None, images_height: int | None,
             jpeg_quality: int = 90) -> ImageSource:
        w = render_size[0] if images_width is None else int(images_width)
        h = render_size[1] if images_height is None else int(images_height)
        if w < 8 or h < 8:
            raise BackendError(f"image size must be at least 8x8, not {w}x{h}")
        if not 1 <= int(jpeg_quality) <= 95:
            raise BackendError(f"jpeg_quality must be in 1..95, not {jpeg_quality}")
        d = None
        if images is not None:
            p = Path(images).expanduser()
            if not p.is_dir():
                raise BackendError(f"--images {images}: not a folder (it should hold "
                                   "<scan>/matterport_skybox_images/)")
            d = str(p.resolve())
        return cls(w, h, d, int(jpeg_quality))

    def spec(self, backend: str) -> dict[str, Any]:
        return {"backend": backend, "kind": IMAGES, "version": IMAGES_VERSION, "models": {},
                "thresholds": {}, "prompts": {},
                "params": {"image_size": [self.width, self.height], "vfov_deg": 60.0,
                           "rendered": {"format": "png", "compress_level": PNG_LEVEL},
                           "skybox": {"format": "jpeg", "quality": self.jpeg_quality,
                                      "subsampling": "4:4:4",
                                      "files": SKYBOX_TEMPLATE,
                                      "gl_faces": list(SKYBOX_FACE),
                                      "sampling": "bilinear, clamped per face"}}}

    def unavailable(self, ctx: ScanContext) -> str | None:
        if ctx.has_images or self.images_dir is not None:
            return None
        return NO_SKYBOX

    def views(self, ctx: ScanContext, viewpoint: str) -> list[ViewImage]:
        """The 36 ``ViewImage`` of a viewpoint."""
        w, h = self.width, self.height
        if ctx.has_images:
            if (w, h) == (ctx.width, ctx.height):
                renders = ctx.renders(viewpoint)
            else:
                from fixtures.render import render_panorama

                renders = render_panorama(ctx.geometry, viewpoint, w, h)
            return [ViewImage(r.view_index, "png", w, h, encode(r.rgb, "png")) for r in renders]
        if self.images_dir is None:
            raise BackendError(f"scan {ctx.scan_id}: {NO_SKYBOX}")
        files = skybox_files(Path(self.images_dir), ctx.scan_id, viewpoint)
        faces = load_faces(files, face_size_needed(w, h), ctx.scan_id, viewpoint)
        cube = stack_faces(faces)
        rot = pose_rotation(ctx.scan.viewpoints[viewpoint].pose)
        return [ViewImage(v, "jpeg", w, h,
                          encode(project_cube(cube, rot, v, w, h), "jpeg", self.jpeg_quality))
                for v in range(N_VIEWS)]
