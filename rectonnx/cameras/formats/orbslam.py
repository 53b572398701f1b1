"""ORB-SLAM3 settings YAML (both layouts).

Old layout (ORB-SLAM3 v0.x, `Examples/*/TUM-VI.yaml`): `Camera.type: "KannalaBrandt8"`,
`Camera.fx`, `Camera.fy`, `Camera.cx`, `Camera.cy`, `Camera.k1`..`Camera.k4`, stereo second
camera under `Camera2.`; `Camera.width`, `Camera.height`.
New layout (`File.version: "1.0"`): the same under `Camera1.` and `Camera2.`.

Types read: KannalaBrandt8 (k1..k4), PinHole (k1 k2 p1 p2 [k3]), Rectified (no distortion).
The camera index picks Camera1 / Camera (0) or Camera2 (1). Pixel centres are at integers.
"""

from __future__ import annotations

from typing import Any

from ...errors import CameraIndexError, RectonnxError
from ..base import Camera
from ..kannala_brandt import KannalaBrandtLens
from ..pinhole import PinholeLens
from .common import affine_camera
from .fields import Fields, build

TYPES = {"KannalaBrandt8": (("k1", "k2", "k3", "k4"), KannalaBrandtLens),
         "PinHole": (("k1", "k2", "p1", "p2", "k3"), PinholeLens),
         "Rectified": ((), PinholeLens)}


def looks_like(doc: Any) -> bool:
    return isinstance(doc, dict) and any(
        k in doc for k in ("Camera.type", "Camera.fx", "Camera1.fx"))


def read(doc: Any, where: str, camera: int = 0) -> Camera:
    top = Fields(doc, where)
    kind = top.str("Camera.type", "PinHole")
    if kind not in TYPES:
        raise RectonnxError(f"{top.field('Camera.type')}: unsupported ORB-SLAM3 camera type "
                            f"'{kind}' (supported: {', '.join(TYPES)})")
    first = "Camera1." if "Camera1.fx" in doc else "Camera."
    prefixes = [first] + (["Camera2."] if "Camera2.fx" in doc else [])
    if not 0 <= camera < len(prefixes):
        raise CameraIndexError(f"{where}: camera index {camera} is out of range (the file has "
                            f"{len(prefixes)}: {', '.join(p + 'fx' for p in prefixes)})")
    pre = prefixes[camera]
    fx, fy = top.num(pre + "fx", positive=True), top.num(pre + "fy", positive=True)
    cx, cy = top.num(pre + "cx"), top.num(pre + "cy")
    keys, factory = TYPES[kind]
    # PinHole's k3 is optional in ORB-SLAM3; KannalaBrandt8 needs all four
    coeffs = [top.num(pre + k, 0.0 if k == "k3" else None) for k in keys]
    lens = build(f"{where}: {pre}k1", factory, *coeffs)
    return affine_camera(where, lens, top.int("Camera.width"), top.int("Camera.height"),
                         fx, fy, cx, cy)
