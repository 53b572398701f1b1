"""Boxes predicted by a rewritten detector, mapped back into the fisheye image.

A RectConv network sees, around every image point, a locally rectified patch: the plane
tangent to the unit sphere at that point's ray, sampled on a square grid whose axes follow
the camera's up (or the image's local x) and whose step is the plane length of one image
pixel there (`offsets.sample_points`). A detector that regresses a box's width and height at
the box's centre therefore predicts them in that local frame, in "rectified pixels": a box
of w x h is a w x h rectangle on the tangent plane at its centre. Seen through the fisheye it
is a curved quadrilateral; `box_polygon` gives its outline in image pixels and
`enclosing_box` the axis-aligned box around it.

The frame is recovered from `offsets.sample_points` itself (the taps of a 3x3 kernel at the
centre, carried onto the tangent plane), so boxes and kernels cannot disagree about it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..cameras import Camera
from ..errors import RectonnxError
from .kernels import sample_points


@dataclass(frozen=True)
class LocalFrame:
    """The rectified frame around one image point.

    `ray`: the centre's unit ray; `ex`, `ey`: tangent-plane vectors of one rectified pixel
    along the frame's x (right) and y (down). A local point (x, y), in rectified pixels from
    the centre, is the ray through ray + x ex + y ey.
    """

    camera: Camera
    centre: np.ndarray
    ray: np.ndarray
    ex: np.ndarray
    ey: np.ndarray

    @property
    def pixel(self) -> float:
        """Angular size (rad) of one rectified pixel at the centre."""
        return float(np.mean([np.linalg.norm(self.ex), np.linalg.norm(self.ey)]))

    def to_image(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Local points (..., 2) -> image pixels (..., 2) and validity (...)."""
        xy = np.asarray(xy, dtype=np.float64)
        rays = self.ray + xy[..., :1] * self.ex + xy[..., 1:2] * self.ey
        return self.camera.project(rays)

    def to_local(self, uv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Image pixels (..., 2) -> local points (..., 2), valid where the pixel has a ray
        in front of the tangent plane."""
        rays, ok = self.camera.unproject(np.asarray(uv, dtype=np.float64))
        d = rays @ self.ray
        ok = ok & (d > 1e-9)
        with np.errstate(invalid="ignore", divide="ignore"):
            p = rays / d[..., None] - self.ray
        basis = np.stack([self.ex, self.ey], axis=-1)  # (3, 2), orthogonal columns
        xy = p @ basis / np.sum(basis ** 2, axis=0)
        return np.where(ok[..., None], xy, np.nan), ok


def local_frame(camera: Camera, uv, orientation: str = "up", scale: float = 1.0) -> LocalFrame:
    """The frame RectConv's kernels see at image point `uv` (x, y) (same `orientation` and
    `scale` as the rewrite). Raises where the kernel falls back to its regular shape."""
    uv = np.asarray(uv, dtype=np.float64).reshape(2)
    taps, ok = sample_points(camera, uv[None], (3, 3), spacing=1.0, scale=scale,
                             orientation=orientation, return_valid=True)
    c, ok_c = camera.unproject(uv)
    if not (ok[0] and ok_c):
        raise RectonnxError(f"no rectified frame at pixel ({uv[0]:.1f}, {uv[1]:.1f}): "
                            "outside the camera's valid domain")
    rays, _ = camera.unproject(taps[0])
    p = rays / (rays @ c)[..., None]  # the taps on the tangent plane at c
    ex = (p[1, 2] - p[1, 0]) / 2
    ey = (p[2, 1] - p[0, 1]) / 2
    return LocalFrame(camera, uv, c, ex, ey)


def rectangle(size: tuple[float, float], angle: float = 0.0, n: int = 16) -> np.ndarray:
    """Outline (4n, 2) of a w x h rectangle about the origin, rotated by `angle` (rad,
    clockwise in image terms: x right, y down), clockwise from the top-left corner."""
    a, b = float(size[0]) / 2, float(size[1]) / 2
    t = np.linspace(-1, 1, n, endpoint=False)
    one = np.ones_like(t)
    xy = np.concatenate([np.stack([t * a, -b * one], -1), np.stack([a * one, t * b], -1),
                         np.stack([-t * a, b * one], -1), np.stack([-a * one, -t * b], -1)])
    c, s = np.cos(angle), np.sin(angle)
    return xy @ np.array([[c, s], [-s, c]])


def box_polygon(camera: Camera, centre, size: tuple[float, float], angle: float = 0.0,
                orientation: str = "up", scale: float = 1.0, n: int = 16) -> np.ndarray:
    """The fisheye outline (4n, 2) of a box predicted at image point `centre` with `size`
    (w, h) in rectified pixels (and `angle`, for rotated boxes). Outline points without a
    pixel (off the lens's domain) are NaN."""
    frame = local_frame(camera, centre, orientation=orientation, scale=scale)
    uv, _ = frame.to_image(rectangle(size, angle, n))
    return uv


def enclosing_box(polygon: np.ndarray) -> np.ndarray:
    """(x0, y0, x1, y1): the axis-aligned box around a polygon's finite points."""
    p = np.asarray(polygon, dtype=np.float64)
    p = p[np.all(np.isfinite(p), axis=-1)]
    if p.size == 0:
        return np.full(4, np.nan)
    return np.concatenate([p.min(axis=0), p.max(axis=0)])


def polygon_mask(polygon: np.ndarray, width: int, height: int) -> np.ndarray:
    """(height, width) bool: the pixels whose centre lies inside `polygon` ((K, 2) image
    points, x then y; even-odd rule), e.g. a box outline from `box_polygon` drawn as a
    region of the fisheye image."""
    x, y = np.meshgrid(np.arange(width, dtype=float), np.arange(height, dtype=float))
    inside = np.zeros((height, width), bool)
    poly = np.asarray(polygon, dtype=np.float64)
    for (x0, y0), (x1, y1) in zip(poly, np.roll(poly, -1, axis=0), strict=True):
        crosses = (y0 > y) != (y1 > y)
        with np.errstate(invalid="ignore", divide="ignore"):
            xc = x0 + (y - y0) * (x1 - x0) / (y1 - y0)
        inside ^= crosses & (x < xc)
    return inside


def boxes_to_image(camera: Camera, boxes: np.ndarray, orientation: str = "up",
                   scale: float = 1.0, n: int = 16) -> tuple[list[np.ndarray], np.ndarray]:
    """Boxes (N, 4) as (cx, cy, w, h) — centre in image pixels, size in rectified pixels —
    to their fisheye polygons and enclosing boxes (N, 4) as (x0, y0, x1, y1)."""
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 4)
    polys = [box_polygon(camera, b[:2], (b[2], b[3]), orientation=orientation, scale=scale,
                         n=n) for b in boxes]
    aabb = np.stack([enclosing_box(p) for p in polys]) if polys else np.zeros((0, 4))
    return polys, aabb


def boxes_from_ltrb(camera: Camera, points: np.ndarray, ltrb: np.ndarray,
                    orientation: str = "up", scale: float = 1.0, n: int = 16
                    ) -> tuple[list[np.ndarray], np.ndarray]:
    """Boxes of an FCOS-style head: at image point `points` (N, 2) the distances `ltrb`
    (N, 4) from that point to the box's left, top, right and bottom sides, in rectified
    pixels of the point's own frame (what a rewritten detector regresses there), to their
    fisheye polygons (a rectangle on the point's tangent plane, offset from the point) and
    enclosing boxes (N, 4) as (x0, y0, x1, y1)."""
    points = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    ltrb = np.asarray(ltrb, dtype=np.float64).reshape(-1, 4)
    polys = []
    for p, (left, top, right, bottom) in zip(points, ltrb, strict=True):
        frame = local_frame(camera, p, orientation=orientation, scale=scale)
        outline = rectangle((left + right, top + bottom), 0.0, n)
        uv, _ = frame.to_image(outline + np.array([(right - left) / 2, (bottom - top) / 2]))
        polys.append(uv)
    aabb = np.stack([enclosing_box(p) for p in polys]) if polys else np.zeros((0, 4))
    return polys, aabb
