"""Pictures of the benchmark (PNG, drawn with Pillow only): side-by-side panels of the
fisheye input, the reference and every method's prediction (like the paper's Figs. 4 and 5),
and the logit histograms of the interpolation-bias study."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from PIL import Image, ImageDraw, ImageFont

FONT = "/usr/share/fonts/truetype/dejavu/DejaVuSans.ttf"
TITLES = {
    "image": "fisheye input", "labels": "ground truth", "reference": "perspective reference",
    "distorted": "Conv (Distorted)", "rectify_persp": "Conv (Rectify, perspective)",
    "rectify_cyl": "Conv (Rectify, cylindrical)", "patches": "Conv (Patches)",
    "oracle": "Oracle (dense tiles)", "rectconv_up": "RectConv (camera up)",
    "rectconv_image": "RectConv (image x)", "reference_alt": "reference, other tiling",
}
PANELS = ("image", "labels", "reference", "distorted", "rectify_persp", "rectify_cyl",
          "patches", "oracle", "rectconv_up", "rectconv_image")


def _font(size: int) -> ImageFont.FreeTypeFont:
    return ImageFont.truetype(FONT, size)


def palette(n: int) -> np.ndarray:
    """Distinct colours for n classes; class 0 (background) dark grey."""
    rng = np.random.default_rng(7)
    hues = (np.arange(1, n) * 0.61803) % 1.0
    cols = [np.array([0.18, 0.18, 0.18])]
    for h in hues:
        k = np.array([0, 2, 4]) / 6.0
        c = np.clip(np.abs(((h + k) % 1.0) * 6 - 3) - 1, 0, 1)
        cols.append(0.35 + 0.65 * c * rng.uniform(0.8, 1.0))
    return np.stack(cols)


def label_rgb(labels: np.ndarray, valid: np.ndarray, n: int) -> np.ndarray:
    pal = palette(n)
    out = pal[np.clip(labels, 0, n - 1)]
    out[(labels < 0) | ~valid] = 0.0
    return out


def logits_rgb(out: np.ndarray, ref: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """Three output channels as colour, each scaled by the reference's 2-98% range."""
    rgb = []
    for c in range(3):
        lo, hi = np.percentile(ref[c][valid], [2, 98])
        rgb.append(np.clip((out[c] - lo) / max(hi - lo, 1e-9), 0, 1))
    img = np.stack(rgb, -1)
    img[~valid] = 0
    return img


def _to_image(a: np.ndarray, zoom: int) -> Image.Image:
    im = Image.fromarray((np.clip(a, 0, 1) * 255).astype(np.uint8))
    return im.resize((im.width * zoom, im.height * zoom), Image.NEAREST) if zoom > 1 else im


def grid(panels: list[tuple[str, np.ndarray]], cols: int, zoom: int = 2,
         caption: str = "") -> Image.Image:
    """Panels (title, HxWx3 in [0, 1]) in a grid with titles above each."""
    ims = [(t, _to_image(a, zoom)) for t, a in panels]
    w = max(i.width for _, i in ims)
    h = max(i.height for _, i in ims)
    th, pad = 20, 6
    rows = (len(ims) + cols - 1) // cols
    top = 24 if caption else 0
    sheet = Image.new("RGB", (cols * (w + pad) + pad, top + rows * (h + th + pad) + pad),
                      (255, 255, 255))
    d = ImageDraw.Draw(sheet)
    if caption:
        d.text((pad, 4), caption, fill=(0, 0, 0), font=_font(15))
    for k, (t, im) in enumerate(ims):
        x = pad + (k % cols) * (w + pad)
        y = top + pad + (k // cols) * (h + th + pad)
        d.text((x, y), t, fill=(0, 0, 0), font=_font(13))
        sheet.paste(im, (x, y + th))
    return sheet


def save(img: Image.Image, path: Path) -> Path:
    """PNG with a 256-colour palette: the panels are flat label colours or smooth maps,
    and the repository should not carry megabytes of figures."""
    img.convert("RGB").quantize(256, method=Image.Quantize.MEDIANCUT).save(path, optimize=True)
    return path


def glyph_figure(example: dict, n: int, path: Path, caption: str) -> Path:
    panels = []
    for k in PANELS:
        if k == "image":
            panels.append((TITLES[k], example["image"]))
        elif k in example:
            panels.append((TITLES[k], label_rgb(example[k], example["valid"], n)))
    return save(grid(panels, cols=5, caption=caption), path)


def fidelity_figure(example: dict, path: Path, caption: str) -> Path:
    ref, valid = example["reference"], example["valid"]
    panels = [(TITLES["image"], example["image"]), (TITLES["reference"],
                                                     logits_rgb(ref, ref, valid))]
    for k in PANELS[3:]:
        if k in example:
            panels.append((TITLES[k], logits_rgb(example[k], ref, valid)))
    return save(grid(panels, cols=5, caption=caption), path)


def text_figure(example: dict, path: Path, caption: str) -> Path:
    valid = example["valid"]
    img = example["image"].copy()
    panels = [(TITLES["image"], img), ("word boxes (ground truth)",
                                       np.repeat(example["gt"][..., None] * 1.0, 3, -1))]
    for k in PANELS[2:]:
        if k in example:
            p = np.where(valid, example[k], 0)
            panels.append((TITLES[k], np.repeat(p[..., None], 3, -1)))
    return save(grid(panels, cols=5, caption=caption), path)


COLOURS = {"perspective": (0, 0, 0), "reference": (120, 120, 120), "interp_only": (148, 103, 189),
           "distorted": (214, 39, 40), "rectconv_up": (31, 119, 180),
           "rectconv_up_rounded": (44, 160, 44)}
NAMES = {"perspective": "Conv on perspective views (their pixels)",
         "reference": "Conv on perspective views, carried to the fisheye pixels",
         "interp_only": "perspective views, taps bilinear (+-0.5 px)",
         "distorted": "Conv (Distorted) on the fisheye", "rectconv_up": "RectConv on the fisheye",
         "rectconv_up_rounded": "RectConv, offsets rounded"}


def histogram_figure(bias: dict, bins: np.ndarray, path: Path, caption: str,
                     which: str = "top") -> Path:
    """Line plots of normalised histograms (glyph pixels | background pixels), over the
    range where there is data."""
    W, H, m = 460, 300, 46
    sheet = Image.new("RGB", (2 * W + 20, H + 150), (255, 255, 255))
    d = ImageDraw.Draw(sheet)
    d.text((10, 4), caption, fill=(0, 0, 0), font=_font(14))
    centres = (bins[:-1] + bins[1:]) / 2
    for col, part in enumerate(("glyph", "background")):
        ox, oy = 10 + col * (W + 10), 30
        series = {}
        for key in ("perspective", "interp_only", "reference@all", "distorted@all",
                    "rectconv_up@all", "rectconv_up_rounded@all"):
            if key in bias:
                h = np.asarray(bias[key][part][which], float)
                series[key.split("@")[0]] = h / max(h.sum(), 1)
        total = sum(series.values())
        used = np.nonzero(total > 1e-3 * total.max())[0]
        lo, hi = bins[max(used[0] - 1, 0)], bins[min(used[-1] + 2, len(bins) - 1)]
        ymax = max(float(s.max()) for s in series.values()) * 1.05
        x0, x1, y0, y1 = ox + m, ox + W - 10, oy + H - 30, oy + 10

        def px(v, x0=x0, x1=x1, lo=lo, hi=hi):
            return x0 + (v - lo) / (hi - lo) * (x1 - x0)

        d.rectangle([x0, y1, x1, y0], outline=(0, 0, 0))
        for t in np.arange(np.ceil(lo), hi + 1e-9, 2.0):
            d.line([px(t), y0, px(t), y0 + 4], fill=(0, 0, 0))
            d.text((px(t) - 6, y0 + 6), f"{t:.0f}", fill=(0, 0, 0), font=_font(11))
        label = "winning logit" if which == "top" else "top-1 minus top-2 logit"
        d.text((x0 + 110, y0 + 20), f"{label}, {part} pixels", fill=(0, 0, 0), font=_font(12))
        for name, h in series.items():
            sel = (centres >= lo) & (centres <= hi)
            pts = [(px(c), y0 - v / ymax * (y0 - y1)) for c, v in zip(centres[sel], h[sel],
                                                                      strict=True)]
            d.line(pts, fill=COLOURS[name], width=2)
        for k, name in enumerate(series):
            y = y0 + 42 + 15 * k
            d.line([x0 + 8, y + 7, x0 + 28, y + 7], fill=COLOURS[name], width=3)
            d.text((x0 + 32, y), NAMES[name], fill=(0, 0, 0), font=_font(11))
    return save(sheet, path)
