"""The `rectonnx show` picture: what RectConv does to the kernels of a camera.

Left panel: kernel footprints on a grid over the image, regular (cyan, thin) and rectified
(red, thick), drawn over the user's image or, without one, over a latitude/longitude
checkerboard of the sphere around the camera (10 degree cells, 'up' kept vertical) so the
lens's distortion is visible. Right panel: a heat map of the largest tap offset at every
location, in input-feature pixels of a layer whose taps are `layer_scale` image pixels apart
(the units of `rewrite`'s "max offset" column). Kernels that keep their regular shape
(a tap without a ray) are grey in the heat map.

No imaging library is needed: the PNG is written with numpy and zlib (stdlib) and lines,
dots and a small bitmap font are rasterised here, vectorised. Reading the user's image uses
Pillow when it is installed (any format Pillow reads); without it, 8-bit PNGs are read by
the small decoder below, and other formats give a message saying to install Pillow. This
keeps the core dependencies to onnx, onnx-ir, numpy, onnxruntime and pyyaml.
"""

from __future__ import annotations

import struct
import zlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..cameras import Camera
from ..errors import RectonnxError
from ..geometry.kernels import sample_points

PAD = 8  # margin around and between panels, pixels
LEGEND = 40  # height of the legend strip under the panels, pixels
REGULAR = (0, 210, 255)
RECTIFIED = (255, 50, 20)
MAX_IMAGE_BYTES = 256 << 20
MAX_PIXELS = 100_000_000
MIN_PANEL, MAX_PANEL = 64, 8192  # panel widths the picture can be drawn at, pixels

# ---------------------------------------------------------------- PNG in and out


def _chunk(kind: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))


def encode_png(img: np.ndarray, text: dict[str, str] | None = None) -> bytes:
    """An 8-bit RGB (H, W, 3) or grey (H, W) uint8 array as PNG bytes (filter 0, zlib 6).

    Deterministic: the same array and text give the same bytes.
    """
    img = np.ascontiguousarray(img, dtype=np.uint8)
    if img.ndim == 2:
        img = img[..., None]
    h, w, ch = img.shape
    color = {1: 0, 3: 2, 4: 6}[ch]
    raw = np.concatenate([np.zeros((h, 1), np.uint8), img.reshape(h, w * ch)], axis=1)
    out = [b"\x89PNG\r\n\x1a\n", _chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, color, 0, 0, 0))]
    for k, v in (text or {}).items():
        out.append(_chunk(b"tEXt", k.encode("latin-1") + b"\0" + v.encode("latin-1", "replace")))
    out.append(_chunk(b"IDAT", zlib.compress(raw.tobytes(), 6)))
    out.append(_chunk(b"IEND", b""))
    return b"".join(out)


def _unfilter(rows: np.ndarray, bpp: int) -> np.ndarray:
    """Undo PNG's per-row filters; rows is (H, 1 + stride) uint8."""
    h = rows.shape[0]
    out = np.zeros((h, rows.shape[1] - 1), np.uint8)
    prev = np.zeros(rows.shape[1] - 1, np.uint8)
    for y in range(h):
        ftype, line = int(rows[y, 0]), rows[y, 1:]
        if ftype == 0:
            cur = line.copy()
        elif ftype == 1:  # Sub: a running sum per byte of the pixel, mod 256
            cur = np.cumsum(line.reshape(-1, bpp), axis=0, dtype=np.uint8).reshape(-1)
        elif ftype == 2:  # Up
            cur = line + prev
        elif ftype in (3, 4):  # Average, Paeth: sequential along the row
            a, b = line.tolist(), prev.tolist()
            c = [0] * len(a)
            for i in range(len(a)):
                left = c[i - bpp] if i >= bpp else 0
                if ftype == 3:
                    c[i] = (a[i] + ((left + b[i]) >> 1)) & 255
                else:
                    ul = b[i - bpp] if i >= bpp else 0
                    p = left + b[i] - ul
                    pa, pb, pc = abs(p - left), abs(p - b[i]), abs(p - ul)
                    pred = left if pa <= pb and pa <= pc else (b[i] if pb <= pc else ul)
                    c[i] = (a[i] + pred) & 255
            cur = np.array(c, np.uint8)
        else:
            raise RectonnxError(f"corrupt PNG: unknown row filter {ftype}")
        out[y] = cur
        prev = cur
    return out


def decode_png(data: bytes, where: str = "image") -> np.ndarray:
    """8-bit (or 16-bit, kept to 8) non-interlaced PNG bytes -> (H, W, 3) uint8 RGB."""
    if not data.startswith(b"\x89PNG\r\n\x1a\n"):
        raise RectonnxError(f"{where}: not a PNG file")
    pos, idat, palette, ihdr = 8, [], None, None
    while pos + 8 <= len(data):
        n, kind = struct.unpack(">I4s", data[pos:pos + 8])
        body = data[pos + 8:pos + 8 + n]
        if len(body) != n or len(data) < pos + 12 + n:
            raise RectonnxError(f"{where}: truncated PNG")
        crc = struct.unpack(">I", data[pos + 8 + n:pos + 12 + n])[0]
        if zlib.crc32(kind + body) != crc:
            raise RectonnxError(f"{where}: corrupt PNG (bad checksum in {kind!r} chunk)")
        if kind == b"IHDR":
            ihdr = struct.unpack(">IIBBBBB", body)
        elif kind == b"PLTE":
            palette = np.frombuffer(body, np.uint8).reshape(-1, 3)
        elif kind == b"IDAT":
            idat.append(body)
        elif kind == b"IEND":
            break
        pos += 12 + n
    if ihdr is None or not idat:
        raise RectonnxError(f"{where}: PNG has no image data")
    w, h, depth, color, _, _, interlace = ihdr
    if interlace or depth not in (8, 16) and not (color == 3 and depth == 8):
        raise RectonnxError(f"{where}: interlaced or {depth}-bit PNG is not supported without "
                            "Pillow; install it (pip install pillow) or save an 8-bit PNG")
    ch = {0: 1, 2: 3, 3: 1, 4: 2, 6: 4}.get(color)
    if ch is None or w * h == 0 or w * h > MAX_PIXELS:
        raise RectonnxError(f"{where}: unsupported PNG (colour type {color}, {w}x{h})")
    bpp = ch * depth // 8
    expect = h * (1 + w * bpp)
    z = zlib.decompressobj()
    try:
        raw = z.decompress(b"".join(idat), expect + 1)
    except zlib.error as e:
        raise RectonnxError(f"{where}: corrupt PNG data ({e})") from e
    if len(raw) != expect:
        raise RectonnxError(f"{where}: PNG data is {len(raw)} bytes, expected {expect}")
    px = _unfilter(np.frombuffer(raw, np.uint8).reshape(h, 1 + w * bpp), bpp)
    px = px.reshape(h, w, ch * depth // 8)
    if depth == 16:
        px = px[..., 0::2]  # keep the high byte
    if color == 3:
        if palette is None:
            raise RectonnxError(f"{where}: palette PNG without a palette")
        return palette[np.minimum(px[..., 0], len(palette) - 1)]
    if ch in (1, 2):
        return np.repeat(px[..., :1], 3, axis=2)
    return np.ascontiguousarray(px[..., :3])


def read_image(path: str | Path) -> np.ndarray:
    """The image at `path` as (H, W, 3) uint8 RGB."""
    p = Path(path)
    if not p.is_file():
        raise RectonnxError(f"{p}: image file not found")
    if p.stat().st_size > MAX_IMAGE_BYTES:
        raise RectonnxError(f"{p}: image file is larger than {MAX_IMAGE_BYTES >> 20} MB")
    try:
        from PIL import Image
    except ImportError:
        Image = None
    if Image is None:
        data = p.read_bytes()
        if not data.startswith(b"\x89PNG"):
            raise RectonnxError(f"{p}: only PNG images can be read without Pillow; install "
                                "it (pip install pillow) or convert the image to PNG")
        return decode_png(data, str(p))
    try:
        with Image.open(p) as im:
            if im.width * im.height > MAX_PIXELS:
                raise RectonnxError(f"{p}: {im.width}x{im.height} is too large an image")
            return np.asarray(im.convert("RGB"), dtype=np.uint8).copy()
    except RectonnxError:
        raise
    except Exception as e:  # Pillow raises many types for unreadable files
        raise RectonnxError(f"{p}: not a readable image ({type(e).__name__}: {e})") from e


# ---------------------------------------------------------------- rasterising


def draw_dots(img: np.ndarray, xy: np.ndarray, radius: float, color) -> None:
    """Filled discs of `radius` pixels at points (N, 2) as (x, y); NaN points are skipped."""
    xy = np.asarray(xy, np.float64).reshape(-1, 2)
    xy = xy[np.all(np.isfinite(xy), axis=1)]
    r = int(np.ceil(radius))
    dy, dx = np.mgrid[-r:r + 1, -r:r + 1]
    keep = dx**2 + dy**2 <= radius**2 + 0.25
    dx, dy = dx[keep], dy[keep]
    cx, cy = np.rint(xy[:, 0]).astype(np.int64), np.rint(xy[:, 1]).astype(np.int64)
    x = (cx[:, None] + dx[None]).ravel()
    y = (cy[:, None] + dy[None]).ravel()
    ok = (x >= 0) & (x < img.shape[1]) & (y >= 0) & (y < img.shape[0])
    img[y[ok], x[ok]] = color


def draw_lines(img: np.ndarray, p0: np.ndarray, p1: np.ndarray, width: float, color) -> None:
    """Segments p0[i] -> p1[i] ((N, 2) each, (x, y)) of about `width` pixels."""
    p0 = np.asarray(p0, np.float64).reshape(-1, 2)
    p1 = np.asarray(p1, np.float64).reshape(-1, 2)
    ok = np.all(np.isfinite(p0) & np.isfinite(p1), axis=1)
    p0, p1 = p0[ok], p1[ok]
    if not len(p0):
        return
    n = np.ceil(np.linalg.norm(p1 - p0, axis=1) * 2).astype(np.int64) + 1
    n = np.minimum(n, 20000)  # a segment longer than that is off any sane image
    seg = np.repeat(np.arange(len(p0)), n)
    start = np.cumsum(n) - n
    t = (np.arange(n.sum()) - start[seg]) / np.maximum(n[seg] - 1, 1)
    pts = p0[seg] + t[:, None] * (p1[seg] - p0[seg])
    draw_dots(img, pts, max(width / 2 - 0.5, 0.0), color)


_FONT = {  # 5x7 glyphs, one hex byte per row, bit 4 = leftmost column
    "0": "0E11131519110E", "1": "040C040404040E", "2": "0E11010204081F", "3": "1F02040201110E",
    "4": "02060A121F0202", "5": "1F101E0101110E", "6": "0608101E11110E", "7": "1F010204080808",
    "8": "0E11110E11110E", "9": "0E11110F01020C", "A": "0E1111111F1111", "B": "1E11111E11111E",
    "C": "0E11101010110E", "D": "1C12111111121C", "E": "1F10101E10101F", "F": "1F10101E101010",
    "G": "0E11101711110F", "H": "1111111F111111", "I": "0E04040404040E", "J": "0702020202120C",
    "K": "11121418141211", "L": "1010101010101F", "M": "111B1515111111", "N": "11111915131111",
    "O": "0E11111111110E", "P": "1E11111E101010", "Q": "0E11111115120D", "R": "1E11111E141211",
    "S": "0F10100E01011E", "T": "1F040404040404", "U": "1111111111110E", "V": "11111111110A04",
    "W": "1111111515150A", "X": "11110A040A1111", "Y": "1111110A040404", "Z": "1F01020408101F",
    ".": "00000000000C0C", "-": "0000001F000000", ":": "000C0C000C0C00", "(": "02040808080402",
    ")": "08040202020408", "/": "00010204081000", "=": "00001F001F0000", "%": "18190204081303",
    " ": "00000000000000", "x": "0000110A040A11", ",": "00000000000C04", "+": "0004041F040400",
}


def _glyph(ch: str) -> np.ndarray:
    code = _FONT.get(ch, _FONT.get(ch.upper(), _FONT[" "]))
    rows = [int(code[i:i + 2], 16) for i in range(0, 14, 2)]
    return np.array([[(r >> (4 - b)) & 1 for b in range(5)] for r in rows], bool)


def text_width(text: str, size: int = 2) -> int:
    return len(text) * 6 * size


def draw_text(img: np.ndarray, x: int, y: int, text: str, color, size: int = 2) -> None:
    """`text` with its top-left corner at (x, y), in a 5x7 font scaled by `size`."""
    for i, ch in enumerate(text):
        g = np.kron(_glyph(ch), np.ones((size, size), bool))
        x0 = x + i * 6 * size
        h, w = g.shape
        y0, y1 = max(y, 0), min(y + h, img.shape[0])
        xa, xb = max(x0, 0), min(x0 + w, img.shape[1])
        if y1 > y0 and xb > xa:
            img[y0:y1, xa:xb][g[y0 - y:y1 - y, xa - x0:xb - x0]] = color


_CMAP = np.array([(0.0, 68, 1, 84), (0.25, 59, 82, 139), (0.5, 33, 145, 140),
                  (0.75, 94, 201, 98), (1.0, 253, 231, 37)])  # a viridis-like ramp


def colormap(t: np.ndarray) -> np.ndarray:
    """Values in [0, 1] -> (..., 3) uint8 colours, dark blue to yellow."""
    t = np.clip(np.nan_to_num(t), 0.0, 1.0)
    return np.stack([np.interp(t, _CMAP[:, 0], _CMAP[:, k]) for k in (1, 2, 3)],
                    axis=-1).astype(np.uint8)


# ---------------------------------------------------------------- the picture


def sphere_checkerboard(camera: Camera) -> np.ndarray:
    """(H, W, 3) uint8: a 10-degree latitude/longitude checkerboard as the camera sees it,
    latitude measured from the camera's 'up'; pixels without a ray are dark."""
    rays, valid = camera.unproject(camera.pixel_grid())
    up = camera.up
    fwd = np.array([0.0, 0.0, 1.0]) - up[2] * up
    if np.linalg.norm(fwd) < 1e-6:  # looking straight up or down
        fwd = np.array([1.0, 0.0, 0.0]) - up[0] * up
    fwd /= np.linalg.norm(fwd)
    right = np.cross(fwd, up)
    with np.errstate(invalid="ignore"):
        lat = np.degrees(np.arcsin(np.clip(rays @ up, -1, 1)))
        lon = np.degrees(np.arctan2(rays @ right, rays @ fwd))
    cell = (np.floor(np.nan_to_num(lat) / 10) + np.floor(np.nan_to_num(lon) / 10)) % 2
    img = np.where(cell[..., None] > 0, 222, 188).astype(np.uint8).repeat(3, axis=2)
    img[..., 2] = np.where(cell > 0, 230, 200)
    img[~valid] = 40
    return img


def _resize_nearest(img: np.ndarray, w: int, h: int) -> np.ndarray:
    ys = np.minimum(((np.arange(h) + 0.5) * img.shape[0] / h).astype(np.int64), img.shape[0] - 1)
    xs = np.minimum(((np.arange(w) + 0.5) * img.shape[1] / w).astype(np.int64), img.shape[1] - 1)
    return img[ys][:, xs]


@dataclass
class Footprints:
    """Kernel taps in calibration pixels: `regular` and `rectified` are (N, k, k, 2) (x, y);
    `valid` (N,) is False where the kernel kept its regular shape."""

    centres: np.ndarray
    regular: np.ndarray
    rectified: np.ndarray
    valid: np.ndarray


def footprints(camera: Camera, layer_scale: float, kernel: int = 3, columns: int = 8,
               orientation: str = "up", scale: float = 1.0) -> Footprints:
    """Regular and rectified k x k kernels on a grid of `columns` x (rows to keep the aspect)
    centres, taps `layer_scale` image pixels apart."""
    rows = max(1, round(columns * camera.height / camera.width))
    cx = (np.arange(columns) + 0.5) * camera.width / columns - 0.5
    cy = (np.arange(rows) + 0.5) * camera.height / rows - 0.5
    centres = np.stack(np.meshgrid(cx, cy), axis=-1).reshape(-1, 2)
    rect, valid = sample_points(camera, centres, (kernel, kernel), spacing=layer_scale,
                                scale=scale, orientation=orientation, return_valid=True)
    g = (np.arange(kernel) - (kernel - 1) / 2) * layer_scale
    gx, gy = np.meshgrid(g, g)
    regular = centres[:, None, None, :] + np.stack([gx, gy], axis=-1)[None]
    return Footprints(centres, regular, rect, valid)


def offset_map(camera: Camera, layer_scale: float, kernel: int = 3, step: float = 2.0,
               orientation: str = "up", scale: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """(magnitude, valid) on a grid every `step` calibration pixels: the largest distance
    between a rectified tap and its regular position, in feature pixels (/ layer_scale)."""
    w, h = int(np.ceil(camera.width / step)), int(np.ceil(camera.height / step))
    xs = np.minimum((np.arange(w) + 0.5) * step - 0.5, camera.width - 1)
    ys = np.minimum((np.arange(h) + 0.5) * step - 0.5, camera.height - 1)
    uv = np.stack(np.meshgrid(xs, ys), axis=-1)
    rect, valid = sample_points(camera, uv, (kernel, kernel), spacing=layer_scale, scale=scale,
                                orientation=orientation, return_valid=True)
    g = (np.arange(kernel) - (kernel - 1) / 2) * layer_scale
    gx, gy = np.meshgrid(g, g)
    reg = uv[:, :, None, None, :] + np.stack([gx, gy], axis=-1)
    mag = np.linalg.norm(rect - reg, axis=-1).max(axis=(-1, -2)) / layer_scale
    return np.where(valid, mag, np.nan), valid


def figure_size(panel_width: int, panel_height: int) -> tuple[int, int]:
    """(width, height) of the picture for panels of the given size."""
    return 2 * panel_width + 3 * PAD, panel_height + 2 * PAD + LEGEND


@dataclass
class Figure:
    image: np.ndarray  # (H, W, 3) uint8
    footprints: Footprints
    max_offset: float  # feature pixels
    max_at: tuple[float, float]  # (x, y) calibration pixels
    layer_scale: float


def kernel_figure(camera: Camera, image: np.ndarray | None = None,
                  layer_scale: float | None = None, kernel: int = 3, width: int | None = None,
                  columns: int = 8, orientation: str = "up", scale: float = 1.0) -> Figure:
    """The picture (see the module docstring). `image`, if given, must have the camera's
    aspect ratio (it is resized to the panel); `width` is the panel width, 64 to 8192
    (default: the calibration's width, at most 960; a camera narrower than 64 pixels needs
    `width`)."""
    if layer_scale is None:
        layer_scale = max(2.0, round(camera.width / 40))
    if not (np.isfinite(layer_scale) and layer_scale > 0):
        raise RectonnxError(f"--layer-scale must be a positive number, got {layer_scale}")
    if kernel < 2 or kernel > 15:
        raise RectonnxError(f"--kernel must be between 2 and 15, got {kernel}")
    if not width and camera.width < MIN_PANEL:  # the default width is the camera's
        raise RectonnxError(
            f"{camera.source or 'camera'}: the camera's image is {camera.width}x"
            f"{camera.height} pixels, too small to draw (the panels must be at least "
            f"{MIN_PANEL} pixels wide); pass width={MIN_PANEL} or more to draw it enlarged")
    pw = int(width) if width else min(camera.width, 960)
    if pw < MIN_PANEL or pw > MAX_PANEL:
        raise RectonnxError(f"--width must be between {MIN_PANEL} and {MAX_PANEL} pixels, "
                            f"got {pw}")
    ph = max(1, round(pw * camera.height / camera.width))
    k = (pw / camera.width, ph / camera.height)

    def to_panel(xy: np.ndarray) -> np.ndarray:
        return (xy + 0.5) * np.array(k) - 0.5

    if image is None:
        left = sphere_checkerboard(camera.resized(pw, ph))
    else:
        left = _resize_nearest(np.asarray(image, np.uint8)[..., :3], pw, ph).copy()
    fp = footprints(camera, layer_scale, kernel, columns, orientation, scale)
    for pts, color, lw, dot in ((fp.regular, REGULAR, 1.5, 2.5),
                                (fp.rectified[fp.valid], RECTIFIED, 2.5, 3.5)):
        q = to_panel(pts)
        draw_lines(left, q[:, :, :-1].reshape(-1, 2), q[:, :, 1:].reshape(-1, 2), lw, color)
        draw_lines(left, q[:, :-1, :].reshape(-1, 2), q[:, 1:, :].reshape(-1, 2), lw, color)
        draw_dots(left, q.reshape(-1, 2), dot, color)

    step = max(1.0, camera.width / pw) * 2
    mag, valid = offset_map(camera, layer_scale, kernel, step, orientation, scale)
    vmax = float(np.nanmax(mag)) if np.any(valid) else 0.0
    iy, ix = np.unravel_index(np.nanargmax(np.where(valid, mag, -1.0)), mag.shape)
    heat = colormap(mag / vmax if vmax > 0 else np.zeros_like(mag))
    heat[~valid] = 90
    right = _resize_nearest(heat, pw, ph)

    fw, fh = figure_size(pw, ph)
    canvas = np.full((fh, fw, 3), 255, np.uint8)
    canvas[PAD:PAD + ph, PAD:PAD + pw] = left
    canvas[PAD:PAD + ph, 2 * PAD + pw:2 * PAD + 2 * pw] = right
    y = PAD + ph + 12
    x = PAD
    for label, color in (("REGULAR", REGULAR), ("RECTIFIED", RECTIFIED)):
        canvas[y:y + 14, x:x + 24] = color
        draw_text(canvas, x + 30, y, label, (0, 0, 0))
        x += 30 + text_width(label) + 24
    label = f"{kernel}x{kernel}, TAPS {layer_scale:g} PX APART"
    if x + text_width(label) <= PAD + pw:  # legends that do not fit are left out
        draw_text(canvas, x, y, label, (0, 0, 0))
    bx, bw = 2 * PAD + pw, max(40, pw // 3)
    ramp = colormap(np.linspace(0, 1, bw))
    canvas[y:y + 14, bx:bx + bw] = ramp[None]
    for label in (f"0 TO {vmax:.2f} FEATURE PX OFFSET", f"0 TO {vmax:.2f} PX", ""):
        if bx + bw + 8 + text_width(label) <= fw - PAD:
            draw_text(canvas, bx + bw + 8, y, label, (0, 0, 0))
            break
    at = (min(ix * step + step / 2 - 0.5, camera.width - 1),
          min(iy * step + step / 2 - 0.5, camera.height - 1))
    return Figure(canvas, fp, vmax, (float(at[0]), float(at[1])), float(layer_scale))
