"""Fidelity of rectifying each operator kind (issue 10): conv only vs conv + pool /
convtranspose / resize, per incidence-angle band, on PP-OCRv4's detector and FCN-ResNet50.

    python tools/fidelity_ops.py --model ppocr [--worlds 6] [--size 512x384] [--json out.json]
    python tools/fidelity_ops.py --model fcn   [--worlds 3] [--size 384x288]

A minimal, self-contained measurement (the accuracy tools will hold the full benchmark):
1. A world of upright planar cards (text for the OCR detector; photographs and text for
   FCN) tangent to the unit sphere around the camera's centre, on a smooth coloured
   background field: any central camera sees it with exact geometry.
2. The fisheye image is rendered with the real WoodScape front calibration (2x2
   supersampling). So are perspective views: upright pinholes on a Fibonacci lattice of
   directions (192 px, about 16 degrees apart), each with the focal length of the fisheye's
   own local scale at its axis (the scale RectConv's kernels keep), 20 degrees or more from
   the up/down poles.
3. The original network runs on every view; each fisheye pixel (within 15 degrees of its
   nearest view axis) takes the view's output there (bilinear): the reference.
4. Each variant (the original on the fisheye, and rewrites with --ops conv, conv+pool, ...)
   runs on the fisheye image; its output is compared with the reference per band of
   incidence angle. OCR: mean absolute error of the text probability and IoU of the text
   masks at DB's threshold 0.3 (pixels where either mask is set); FCN: RMS error over the
   reference's RMS deviation of its backbone's layer1 (stride 4) and layer2 (stride 8)
   features (random weights with batch-norm statistics calibrated on rendered views: a
   weight-agnostic measure, no pretrained weights are available offline; the final logits,
   --fcn-output out, have receptive fields far beyond any view's context and do not
   reproduce between views even for the original network).
Per world, and the mean over worlds with the standard error of each variant's paired
difference from conv only (so that a difference can be told from the world's noise).
Variants "x@block": the nearest upsample's displacement anchored on the replicated blocks
(setting upsample_anchor="block") instead of the output grid (the default "grid");
"x@push" / "x@splat" / "x@nearest": the ConvTranspose as the adjoint of the rectified Conv
/ normalised by its splat density / the nearest painted tap (setting transpose_form)
instead of the default per-tap reads ("pull"); "conv+pool@bilinear":
pooling taps read bilinearly (setting pool_sampling) instead of at the nearest pixel.
"""

from __future__ import annotations

import argparse
import functools
import json
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import onnx
import onnxruntime as ort
from PIL import Image, ImageDraw, ImageFont

import rectonnx.geometry.sampling as sampling
from rectonnx import Report, load_camera, rewrite

ROOT = Path(__file__).resolve().parents[1]
CALIB = ROOT.parent / "shared" / "calib" / "woodscape" / "front_FV.json"
FONTS = Path("/usr/share/fonts/truetype/dejavu")
BANDS = ((0, 30), (30, 60), (60, 90), (90, 180))
ASSIGN_DEG = 15.0
POLE_DEG = 20.0
WORDS = ("FISHEYE", "camera", "RectConv", "lens", "STOP", "exit", "Gate 12", "north", "2024",
         "model", "street", "OPEN", "parking", "Level 3", "harbour", "bus", "Station", "42",
         "kernel", "offset", "SALE", "metro", "zone B", "taxi", "hotel", "Main St")


# ---------------------------------------------------------------- world


@dataclass
class Card:
    centre: np.ndarray  # unit direction (3,)
    ex: np.ndarray
    ey: np.ndarray
    half: tuple[float, float]  # half width, half height in tangent units
    tex: np.ndarray  # (h, w, 3) float32 in [0, 1]


def upright_axes(c: np.ndarray, up: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Tangent axes at c with y along the projection of -up (as offsets.py's 'up' frame)."""
    down = -up - np.dot(-up, c) * c
    ey = down / np.linalg.norm(down)
    return np.cross(ey, c), ey


@functools.cache
def _font(name: str) -> ImageFont.FreeTypeFont:
    return ImageFont.truetype(str(FONTS / name), 48)


def _text_tex(rng) -> np.ndarray:
    """Dark words on light paper, rasterised at 48 px."""
    font = _font(str(rng.choice(["DejaVuSans.ttf", "DejaVuSans-Bold.ttf", "DejaVuSerif.ttf"])))
    words = " ".join(rng.choice(WORDS, size=1 if rng.random() < 0.7 else 2))
    left, t, r, b = font.getbbox(words)
    pad = 12
    paper = rng.uniform(0.8, 1.0, 3)
    ink = rng.uniform(0.0, 0.25, 3)
    img = Image.new("RGB", (r - left + 2 * pad, b - t + 2 * pad),
                    tuple(int(255 * v) for v in paper))
    ImageDraw.Draw(img).text((pad - left, pad - t), words, font=font,
                             fill=tuple(int(255 * v) for v in ink))
    return np.asarray(img, np.float32) / 255.0


_PHOTOS: list[np.ndarray] = []


def _photo_tex(rng) -> np.ndarray:
    if not _PHOTOS:
        import skimage.data as d

        for name in ("astronaut", "coffee", "chelsea", "rocket", "immunohistochemistry",
                     "hubble_deep_field"):
            _PHOTOS.append(np.asarray(getattr(d, name)(), np.float32)[..., :3] / 255.0)
    im = _PHOTOS[int(rng.integers(len(_PHOTOS)))]
    h, w = im.shape[:2]
    ch, cw = int(h * rng.uniform(0.4, 0.8)), int(w * rng.uniform(0.4, 0.8))
    y, x = int(rng.integers(0, h - ch + 1)), int(rng.integers(0, w - cw + 1))
    return im[y:y + ch, x:x + cw]


def make_world(rng, camera, kind: str, focal: float) -> tuple[list[Card], dict]:
    """Cards at random directions inside the fisheye's field, not overlapping; sizes in
    pixels at the camera's centre (angular size = px / central focal)."""
    uv = np.stack([rng.uniform(0, camera.width - 1, 4000),
                   rng.uniform(0, camera.height - 1, 4000)], -1)
    rays, ok = camera.unproject(uv)
    rays = rays[ok]
    cards: list[Card] = []
    pool = [(_text_tex(rng), "text") if kind == "ppocr" or rng.random() < 0.35 else
            (_photo_tex(rng), "photo") for _ in range(60)]
    for c in rays:
        if len(cards) >= (60 if kind == "ppocr" else 40):
            break
        if abs(np.dot(c, camera.up)) > np.cos(np.radians(POLE_DEG)):
            continue
        tex, what = pool[int(rng.integers(len(pool)))]
        if what == "text":
            h_px = rng.uniform(12, 22) * tex.shape[0] / 48  # text 12-22 px tall
        else:
            h_px = rng.uniform(50, 110)
        hh = h_px / focal / 2
        hw = hh * tex.shape[1] / tex.shape[0]
        radius = np.hypot(hh, hw)
        if any(np.arccos(np.clip(np.dot(c, k.centre), -1, 1)) < 0.75 * (radius + np.hypot(
                *k.half)) for k in cards):  # some overlap allowed: the later card is on top
            continue
        ex, ey = upright_axes(c, camera.up)
        cards.append(Card(c, ex, ey, (hw, hh), tex))
    bg = {"dirs": rng.standard_normal((6, 3)), "freq": rng.uniform(2, 9, 6),
          "phase": rng.uniform(0, 2 * np.pi, 6), "amp": rng.uniform(-0.12, 0.12, (6, 3))}
    bg["dirs"] /= np.linalg.norm(bg["dirs"], axis=1, keepdims=True)
    return cards, bg


def _bilinear(tex: np.ndarray, tx: np.ndarray, ty: np.ndarray) -> np.ndarray:
    h, w = tex.shape[:2]
    tx, ty = np.clip(tx, 0, w - 1), np.clip(ty, 0, h - 1)
    x0, y0 = np.minimum(np.floor(tx).astype(int), w - 2), np.minimum(np.floor(ty).astype(int),
                                                                       h - 2)
    fx, fy = (tx - x0)[:, None], (ty - y0)[:, None]
    return ((tex[y0, x0] * (1 - fx) + tex[y0, x0 + 1] * fx) * (1 - fy)
            + (tex[y0 + 1, x0] * (1 - fx) + tex[y0 + 1, x0 + 1] * fx) * fy)


def shade(rays: np.ndarray, cards: list[Card], bg: dict) -> np.ndarray:
    """Colour (N, 3) seen along unit rays (N, 3)."""
    proj = rays @ bg["dirs"].T  # (N, 6)
    col = 0.5 + np.sin(proj * bg["freq"] + bg["phase"]) @ bg["amp"]
    for k in cards:
        d = rays @ k.centre
        sel = np.flatnonzero(d > np.cos(np.hypot(*k.half) + 1e-3))
        if sel.size == 0:
            continue
        p = rays[sel] / d[sel, None]
        u, v = p @ k.ex, p @ k.ey
        inside = (np.abs(u) < k.half[0]) & (np.abs(v) < k.half[1])
        if not inside.any():
            continue
        s = sel[inside]
        h, w = k.tex.shape[:2]
        tx = (u[inside] / k.half[0] + 1) / 2 * w - 0.5
        ty = (v[inside] / k.half[1] + 1) / 2 * h - 0.5
        col[s] = _bilinear(k.tex, tx, ty)
    return np.clip(col, 0, 1)


def render_fisheye(camera, cards, bg, ss: int = 2) -> np.ndarray:
    o = (np.arange(ss) + 0.5) / ss - 0.5
    acc = np.zeros((camera.height, camera.width, 3))
    grid = camera.pixel_grid()
    for dy in o:
        for dx in o:
            rays, ok = camera.unproject(grid + np.array([dx, dy]))
            col = shade(np.where(ok[..., None], rays, [0, 0, 1]).reshape(-1, 3), cards, bg)
            acc += col.reshape(acc.shape)
    return (acc / ss ** 2).astype(np.float32)


def view_rays(R: np.ndarray, f: float, size: int, offset=(0.0, 0.0)) -> np.ndarray:
    c = (size - 1) / 2
    x, y = np.meshgrid(np.arange(size) + offset[0], np.arange(size) + offset[1])
    d = np.stack([(x - c) / f, (y - c) / f, np.ones_like(x, dtype=np.float64)], -1)
    d /= np.linalg.norm(d, axis=-1, keepdims=True)
    return d @ R.T


def render_view(R, f, size, cards, bg, ss: int = 2) -> np.ndarray:
    o = (np.arange(ss) + 0.5) / ss - 0.5
    axis = R[:, 2]
    half = np.arctan(np.hypot(size, size) / 2 / f)
    near = [k for k in cards if np.arccos(np.clip(axis @ k.centre, -1, 1))
            < half + np.hypot(*k.half) + 0.05]
    acc = np.zeros((size, size, 3))
    for dy in o:
        for dx in o:
            acc += shade(view_rays(R, f, size, (dx, dy)).reshape(-1, 3), near,
                         bg).reshape(acc.shape)
    return (acc / ss ** 2).astype(np.float32)


# ---------------------------------------------------------------- views and reference


def local_focal(camera, d: np.ndarray) -> float:
    """Fisheye pixels per tangent unit at direction d (mean of the two axes), as RectConv's
    kernel spacing measures it."""
    ex, ey = upright_axes(d, camera.up)
    eps = 1e-4
    uv0, _ = camera.project(d[None])
    sx = np.linalg.norm(camera.project((d + eps * ex)[None])[0] - uv0) / eps
    sy = np.linalg.norm(camera.project((d + eps * ey)[None])[0] - uv0) / eps
    return float((sx + sy) / 2)


def make_views(camera, n: int = 160):
    """Upright views on a Fibonacci lattice of directions seen by the fisheye."""
    i = np.arange(n) + 0.5
    phi = np.arccos(1 - 2 * i / n)
    theta = np.pi * (1 + 5 ** 0.5) * i
    dirs = np.stack([np.cos(theta) * np.sin(phi), np.sin(theta) * np.sin(phi), np.cos(phi)], -1)
    uv, ok = camera.project(dirs)
    inside = ok & (uv[:, 0] > -20) & (uv[:, 0] < camera.width + 20) & (uv[:, 1] > -20) & \
        (uv[:, 1] < camera.height + 20)
    inside &= np.abs(dirs @ camera.up) < np.cos(np.radians(POLE_DEG))
    views = []
    for d in dirs[inside]:
        ex, ey = upright_axes(d, camera.up)
        views.append((np.stack([ex, ey, d], 1), local_focal(camera, d)))
    return views


def carry(outputs: list[np.ndarray], views, camera, size: int, stride: int = 1):
    """Reference (C, h, w) in the fisheye frame from per-view outputs (C, S / stride,
    S / stride), on the fisheye's output grid (output pixel j at image pixel stride * j, the
    trace's map of these networks' outputs), the mask of output pixels it is defined at,
    and their incidence angles (degrees)."""
    h, w = outputs[0].shape[1:]
    hf, wf = -(-camera.height // stride), -(-camera.width // stride)
    gx, gy = np.meshgrid(np.arange(wf) * stride, np.arange(hf) * stride)
    rays, ok = camera.unproject(np.stack([gx, gy], -1).astype(np.float64))
    axes = np.stack([R[:, 2] for R, _ in views])
    cosang = np.where(ok[..., None], rays @ axes.T, -1)
    best = np.argmax(cosang, -1)
    near = np.degrees(np.arccos(np.clip(np.take_along_axis(cosang, best[..., None], -1)[..., 0],
                                        -1, 1))) < ASSIGN_DEG
    c = outputs[0].shape[0]
    ref = np.zeros((c, hf, wf), np.float32)
    cpix = (size - 1) / 2
    for j, ((R, f), out) in enumerate(zip(views, outputs, strict=True)):
        sel = near & (best == j)
        if not sel.any():
            continue
        local = rays[sel] @ R  # view frame
        x = (local[:, 0] / local[:, 2] * f + cpix) / stride
        y = (local[:, 1] / local[:, 2] * f + cpix) / stride
        ref[:, sel] = _bilinear(out.transpose(1, 2, 0), x, y).T
    safe = np.where(ok[..., None], rays, [0.0, 0.0, 1.0])
    pole = np.abs(safe @ camera.up) > np.cos(np.radians(POLE_DEG))
    ang = np.degrees(np.arctan2(np.hypot(safe[..., 0], safe[..., 1]), safe[..., 2]))
    return ref, near & ok & ~pole, ang


# ---------------------------------------------------------------- networks


def rewrite_variant(path: str, camera, ops: str, report):
    """rewrite() with ops 'kinds[@option,...]': @block (upsample anchor), @push
    (ConvTranspose form)."""
    ops, _, opts = ops.partition("@")
    knobs = {}
    for o in filter(None, opts.split(",")):
        if o in sampling.UPSAMPLE_ANCHORS:
            knobs["upsample_anchor"] = o
        elif o in sampling.POOL_SAMPLINGS:
            knobs["pool_sampling"] = o
        else:
            knobs["transpose_form"] = o
    return rewrite(path, camera, ops=ops, report=report, **knobs)


def session(model) -> ort.InferenceSession:
    so = ort.SessionOptions()
    so.intra_op_num_threads = 2
    data = model.SerializeToString() if isinstance(model, onnx.ModelProto) else str(model)
    return ort.InferenceSession(data, so, providers=["CPUExecutionProvider"])


class PPOCR:
    variants = {"original": None, "conv": "conv", "conv+convtranspose": "conv,convtranspose",
                "conv+convtranspose@push": "conv,convtranspose@push",
                "conv+convtranspose@splat": "conv,convtranspose@splat",
                "conv+convtranspose@nearest": "conv,convtranspose@nearest",
                "conv+resize": "conv,resize", "conv+resize@block": "conv,resize@block",
                "conv+convtranspose+resize": "conv,convtranspose,resize",
                "conv+convtranspose@push+resize": "conv,convtranspose,resize@push",
                "conv+convtranspose@splat+resize": "conv,convtranspose,resize@splat",
                "conv+convtranspose@nearest+resize": "conv,convtranspose,resize@nearest"}
    view_size = 192

    def __init__(self, camera):
        import rapidocr_onnxruntime

        self.path = Path(rapidocr_onnxruntime.__file__).parent / "models" / \
            "ch_PP-OCRv4_det_infer.onnx"
        self.original = session(self.path)
        self.sessions, self.reports = {}, {}
        for name, ops in self.variants.items():
            if ops is None:
                self.sessions[name] = self.original
                continue
            rep = Report()
            m = rewrite_variant(str(self.path), camera, ops, rep)
            self.reports[name] = rep
            self.sessions[name] = session(m)

    @staticmethod
    def prep(img: np.ndarray) -> np.ndarray:
        bgr = img[..., ::-1]
        return ((bgr - 0.5) / 0.5).transpose(2, 0, 1)[None].astype(np.float32)

    strides = {"prob": 1}

    def run(self, sess, img) -> dict[str, np.ndarray]:
        return {"prob": sess.run(None, {"x": self.prep(img)})[0][0]}  # (1, H, W)


class FCN:
    """FCN-ResNet50 with random weights, batch-norm statistics calibrated on rendered views.
    `features`: its backbone's layer1 (stride 4) and layer2 (stride 8) outputs, whose
    receptive fields (about 50 and 100 px) the views' context covers; else its final
    logits (stride 1), whose receptive field (hundreds of px) no view covers."""

    variants = {"original": None, "conv": "conv", "conv+pool": "conv,pool",
                "conv+pool@bilinear": "conv,pool@bilinear"}
    view_size = 256

    def __init__(self, camera, calib_images, features: bool = True):
        import tempfile

        import torch
        import torchvision

        torch.manual_seed(0)
        full = torchvision.models.segmentation.fcn_resnet50(weights=None, weights_backbone=None,
                                                            aux_loss=False, num_classes=21)

        class Features(torch.nn.Module):
            def __init__(self, m):
                super().__init__()
                self.m = m.backbone

            def forward(self, x):
                b = self.m
                y = b.layer1(b.maxpool(b.relu(b.bn1(b.conv1(x)))))
                return y, b.layer2(y)

        class Out(torch.nn.Module):
            def __init__(self, m):
                super().__init__()
                self.m = m

            def forward(self, x):
                return (self.m(x)["out"],)

        self.net = Features(full) if features else Out(full)
        self.names = ("layer1", "layer2") if features else ("out",)
        self.strides = {"layer1": 4, "layer2": 8, "out": 1}
        for m in self.net.modules():  # calibrate the batch-norm statistics on rendered views
            if isinstance(m, torch.nn.BatchNorm2d):
                m.momentum = None
                m.reset_running_stats()
        self.net.train()
        with torch.no_grad():
            self.net(torch.from_numpy(np.stack([self.prep(i)[0] for i in calib_images])))
        self.net.eval()
        tmp = Path(tempfile.mkdtemp()) / "fcn.onnx"
        x = torch.from_numpy(self.prep(np.zeros((camera.height, camera.width, 3), np.float32)))
        torch.onnx.export(self.net, (x,), str(tmp), dynamo=True, opset_version=20)
        self.sessions, self.reports = {}, {}
        for name, ops in self.variants.items():
            if ops is None:
                self.sessions[name] = session(str(tmp))
                continue
            rep = Report()
            self.sessions[name] = session(rewrite_variant(str(tmp), camera, ops, rep))
            self.reports[name] = rep
        self.original = None

    @staticmethod
    def prep(img):
        mean, std = np.array([0.485, 0.456, 0.406]), np.array([0.229, 0.224, 0.225])
        return ((img - mean) / std).transpose(2, 0, 1)[None].astype(np.float32)

    def run(self, sess, img) -> dict[str, np.ndarray]:
        if sess is None:
            import torch

            with torch.no_grad():
                outs = [o.numpy()[0] for o in self.net(torch.from_numpy(self.prep(img)))]
        else:
            outs = [o[0] for o in sess.run(None, {sess.get_inputs()[0].name: self.prep(img)})]
        return dict(zip(self.names, outs, strict=True))


# ---------------------------------------------------------------- metrics


def scores(kind: str, out: np.ndarray, ref: np.ndarray, mask: np.ndarray, ang: np.ndarray):
    res = {}
    for lo, hi in (*BANDS, (0, 181)):
        sel = mask & (ang >= lo) & (ang < hi)
        if sel.sum() < 50:
            continue
        o, r = out[:, sel], ref[:, sel]
        key = "all" if hi == 181 else f"{lo}-{hi if hi < 180 else ''} deg"
        if kind == "ppocr":
            a, b = o[0] > 0.3, r[0] > 0.3
            union = (a | b).sum()
            res[key] = {"mae": float(np.abs(o - r).mean()),
                        "iou": float((a & b).sum() / union) if union >= 20 else float("nan")}
        else:
            dev = r - r.mean(axis=1, keepdims=True)
            res[key] = {"nrmse": float(np.sqrt(((o - r) ** 2).mean() / (dev ** 2).mean()))}
    return res


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--model", choices=["ppocr", "fcn"], required=True)
    ap.add_argument("--worlds", type=int, default=4)
    ap.add_argument("--size", default=None, help="fisheye / network input WxH")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", default=None, help="write all numbers here")
    ap.add_argument("--fcn-output", choices=["features", "out"], default="features",
                    help="FCN: backbone layer1/layer2 features (default) or the final logits")
    ap.add_argument("--variants", default=None,
                    help="comma-separated subset of the variant names (default: all)")
    args = ap.parse_args()
    size = args.size or ("512x384" if args.model == "ppocr" else "384x288")
    w, h = (int(v) for v in size.split("x"))
    camera = load_camera(CALIB).resized(w, h)
    focal = local_focal(camera, np.array([0.0, 0.0, 1.0]))
    views = make_views(camera)
    rng = np.random.default_rng(args.seed)
    worlds = [make_world(rng, camera, args.model, focal) for _ in range(args.worlds)]
    t0 = time.perf_counter()
    cls = PPOCR if args.model == "ppocr" else FCN
    if args.variants:
        keep = {"original", "conv", *args.variants.split(",")}
        cls.variants = {k: v for k, v in cls.variants.items() if k in keep}
    if args.model == "ppocr":
        net = PPOCR(camera)
    else:
        vs = FCN.view_size
        calib = [render_view(R, f, vs, *worlds[0]) for R, f in views[::max(1, len(views) // 8)]]
        net = FCN(camera, calib, features=args.fcn_output == "features")
    print(f"# {args.model}: fisheye {w}x{h}, {len(views)} views of {net.view_size}px, "
          f"{args.worlds} worlds; rewrites in {time.perf_counter() - t0:.0f} s")
    for name, rep in net.reports.items():
        done = [f"{r.op}" for r in rep.ops if r.converted]
        print(f"#   {name}: {len(rep.converted)} Conv, other ops converted: "
              f"{', '.join(sorted(set(done))) or '-'} ({len(done)})")
    results: dict[str, list] = {k: [] for k in net.variants}
    latency: dict[str, list] = {k: [] for k in net.variants}
    for wi, (cards, bg) in enumerate(worlds):
        fish = render_fisheye(camera, cards, bg)
        view_outs = [net.run(net.original, render_view(R, f, net.view_size, cards, bg))
                     for R, f in views]
        refs = {k: carry([v[k] for v in view_outs], views, camera, net.view_size,
                         net.strides[k]) for k in view_outs[0]}
        for name, sess in net.sessions.items():
            t1 = time.perf_counter()
            out = net.run(sess, fish)
            latency[name].append(time.perf_counter() - t1)
            results[name].append({k: scores(args.model, out[k], *refs[k]) for k in refs})
        share = np.mean([r[1].mean() for r in refs.values()])
        print(f"# world {wi}: {len(cards)} cards, {share:.0%} of output pixels compared")
    metric_names = ("mae", "iou") if args.model == "ppocr" else ("nrmse",)
    for key in results["conv"][0]:
        bands = list(results["conv"][0][key].keys())
        for metric in metric_names:
            print(f"\n{key}: {metric} by incidence band (mean over {args.worlds} worlds; +- is "
                  "the standard error of the paired difference to conv only)\n")
            print("| variant | " + " | ".join(bands) + " | latency s |")
            print("|---|" + "---|" * len(bands) + "---|")
            table(net.variants, results, key, bands, metric, latency)
    if args.json:
        Path(args.json).write_text(json.dumps({"results": results, "latency": latency,
                                               "size": [w, h], "views": len(views)}, indent=1))


def table(variants, results, key, bands, metric, latency) -> None:
    for name in variants:
        cells = []
        for b in bands:
            v = np.array([r[key][b][metric] for r in results[name]])
            c = np.array([r[key][b][metric] for r in results["conv"]])
            ok = np.isfinite(v) & np.isfinite(c)
            cell = f"{np.nanmean(v):.4f}"
            if name != "conv" and ok.sum() > 1:
                d = v[ok] - c[ok]
                cell += f" ({d.mean():+.4f} +- {d.std(ddof=1) / np.sqrt(ok.sum()):.4f})"
            cells.append(cell)
        print(f"| {name} | " + " | ".join(cells) + f" | {np.median(latency[name]):.2f} |")


if __name__ == "__main__":
    main()
