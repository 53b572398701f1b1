"""`rectonnx check`: is a rewritten model what the calibration says, and does it compute it?

Given the original model, the calibration and the rewritten model, four checks:

1. provenance: the rewritten model's metadata names this calibration (sha256 of the camera
   at the recorded input size) and settings;
2. reproduction: rewriting the original again with those settings gives the same model
   (byte for byte, else the same offset tensors);
3. end to end: original and rewritten models run in onnxruntime on the same seeded random
   input; the outputs must be finite and of equal shapes, and how much the rewrite changed
   them is reported (random input exaggerates the change compared to real images);
4. per layer: every DeformConv's output in onnxruntime is compared with an independent
   execution of the same operation on the same input tensor, captured from the onnxruntime
   run: `deform_conv` below (numpy, float64) always, and torchvision's deform_conv2d where
   torch is installed. The torch reference of the whole network (`reference.py`) needs the
   torch module, which cannot be rebuilt from ONNX alone, so it is not used here.

`deform_conv` is itself tested against onnx's reference evaluator and torchvision.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import onnx
from onnx import numpy_helper

from .cameras import Camera
from .errors import RectonnxError
from .prepare import image_input_proto, load_proto
from .rewrite import calibration_hash, rewrite

TOLERANCE = 1e-4  # per-layer max |ORT - reference| / max |reference|
_CHUNK = 1 << 22  # sampled values per chunk of the numpy DeformConv


def _bilinear(img: np.ndarray, py: np.ndarray, px: np.ndarray) -> np.ndarray:
    """img (C, H, W) sampled at (py, px) (any shape S) -> (C, *S); zero outside the image,
    each of the four neighbours counted only where it lies inside (ONNX / torchvision)."""
    c, h, w = img.shape
    flat = img.reshape(c, h * w)
    y0, x0 = np.floor(py), np.floor(px)
    ly, lx = py - y0, px - x0
    out = np.zeros((c, *py.shape), dtype=np.float64)
    for dy, wy in ((0, 1 - ly), (1, ly)):
        for dx, wx in ((0, 1 - lx), (1, lx)):
            yy, xx = y0 + dy, x0 + dx
            ok = (yy >= 0) & (yy < h) & (xx >= 0) & (xx < w)
            idx = (np.clip(yy, 0, h - 1) * w + np.clip(xx, 0, w - 1)).astype(np.int64)
            out += flat[:, idx] * np.where(ok, wy * wx, 0.0)
    return out


def deform_conv(x: np.ndarray, weight: np.ndarray, offsets: np.ndarray,
                bias: np.ndarray | None = None, strides=(1, 1), pads=(0, 0, 0, 0),
                dilations=(1, 1), group: int = 1, offset_group: int = 1,
                mask: np.ndarray | None = None) -> np.ndarray:
    """ONNX DeformConv (2D) in float64 numpy, vectorised, chunked over output rows.

    x (N, C, H, W); weight (OC, C / group, kh, kw); offsets (N, 2 * offset_group * kh * kw,
    Ho, Wo) as (dy, dx) per tap t = i * kw + j; pads (top, left, bottom, right).
    """
    x = np.asarray(x, np.float64)
    weight = np.asarray(weight, np.float64)
    n, c, _, _ = x.shape
    oc, cg, kh, kw = weight.shape
    k = kh * kw
    ho, wo = offsets.shape[2:]
    off = np.asarray(offsets, np.float64).reshape(n, offset_group, k, 2, ho, wo)
    if mask is not None:
        mask = np.asarray(mask, np.float64).reshape(n, offset_group, k, ho, wo)
    (sh, sw), (dh, dw) = strides, dilations
    ki, kj = np.divmod(np.arange(k), kw)
    cpo, ocg = c // offset_group, oc // group
    rows = max(1, _CHUNK // max(1, c * k * wo))
    y = np.zeros((n, oc, ho, wo), np.float64)
    for b in range(n):
        for r0 in range(0, ho, rows):
            r = np.arange(r0, min(ho, r0 + rows))
            base_y = (r * sh - pads[0])[None, :, None] + (ki * dh)[:, None, None]
            base_x = (np.arange(wo) * sw - pads[1])[None, None, :] + (kj * dw)[:, None, None]
            cols = np.empty((c, k, len(r), wo), np.float64)
            for g in range(offset_group):
                py = base_y + off[b, g, :, 0, r, :].transpose(1, 0, 2)
                px = base_x + off[b, g, :, 1, r, :].transpose(1, 0, 2)
                vals = _bilinear(x[b, g * cpo:(g + 1) * cpo], py, px)
                if mask is not None:
                    vals *= mask[b, g][:, r, :][None]
                cols[g * cpo:(g + 1) * cpo] = vals
            for gi in range(group):
                wg = weight[gi * ocg:(gi + 1) * ocg].reshape(ocg, cg * k)
                colg = cols[gi * cg:(gi + 1) * cg].reshape(cg * k, len(r) * wo)
                y[b, gi * ocg:(gi + 1) * ocg, r0:r0 + len(r)] = \
                    (wg @ colg).reshape(ocg, len(r), wo)
    if bias is not None:
        y += np.asarray(bias, np.float64).reshape(1, -1, 1, 1)
    return y


def _torch_deform_conv(x, weight, offsets, bias, strides, pads, dilations, group,
                       offset_group, mask) -> np.ndarray | None:
    try:
        import torch
        import torch.nn.functional as F
        from torchvision.ops import deform_conv2d
    except ImportError:
        return None
    t = torch.from_numpy(np.asarray(x, np.float64))
    top, left, bottom, right = pads
    if (top, left) != (bottom, right):
        t = F.pad(t, (left, right, top, bottom))
        padding = (0, 0)
    else:
        padding = (top, left)
    del group, offset_group  # torchvision infers both from the tensor shapes
    with torch.no_grad():
        out = deform_conv2d(t, torch.from_numpy(np.asarray(offsets, np.float64)),
                            torch.from_numpy(np.asarray(weight, np.float64)),
                            None if bias is None else torch.from_numpy(
                                np.asarray(bias, np.float64)),
                            stride=tuple(strides), padding=padding, dilation=tuple(dilations),
                            mask=None if mask is None else torch.from_numpy(
                                np.asarray(mask, np.float64)))
    return out.numpy()


@dataclass
class CheckItem:
    """One line of the check: `value` against `limit` (None: reported only)."""

    name: str
    what: str
    value: float | None
    limit: float | None
    ok: bool
    detail: str = ""


@dataclass
class CheckResult:
    items: list[CheckItem] = field(default_factory=list)
    settings: dict = field(default_factory=dict)
    torch: bool = False

    @property
    def ok(self) -> bool:
        return all(i.ok for i in self.items)

    def as_dict(self) -> dict:
        from dataclasses import asdict

        return {"ok": self.ok, "torch_reference": self.torch, "settings": self.settings,
                "items": [asdict(i) for i in self.items]}


def _metadata(model: onnx.ModelProto) -> dict[str, str]:
    return {p.key: p.value for p in model.metadata_props}


def _ort_session(model: onnx.ModelProto):
    import onnxruntime as ort

    opts = ort.SessionOptions()
    opts.log_severity_level = 3
    return ort.InferenceSession(model.SerializeToString(), opts,
                                providers=["CPUExecutionProvider"])


def _attrs(node: onnx.NodeProto) -> dict:
    return {a.name: onnx.helper.get_attribute_value(a) for a in node.attribute}


def check(original: onnx.ModelProto | str | Path, camera: Camera,
          rewritten: onnx.ModelProto | str | Path, *, seed: int = 0, tolerance: float = TOLERANCE,
          use_torch: bool = True, progress: Callable[[str], None] | None = None) -> CheckResult:
    """Run the four checks of the module docstring. `camera` is the calibration as given to
    `rewrite` (before the resize to the input size, which is read from the metadata)."""
    say = progress or (lambda s: None)
    orig = load_proto(original)
    out = load_proto(rewritten)
    res = CheckResult()
    meta = _metadata(out)
    if "rectonnx.settings" not in meta:
        where = "model" if isinstance(rewritten, onnx.ModelProto) else str(rewritten)
        raise RectonnxError(f"{where}: has no rectonnx metadata; it was not written by "
                            "rectonnx rewrite")
    try:
        settings = json.loads(meta["rectonnx.settings"])
        w, h = (int(v) for v in settings["input_size"])
    except (ValueError, KeyError, TypeError) as e:
        raise RectonnxError(f"rewritten model: unreadable rectonnx.settings metadata ({e})") \
            from e
    res.settings = settings
    cam = camera.resized(w, h)

    # 1. provenance
    want, got = calibration_hash(cam), meta.get("rectonnx.calibration_sha256", "")
    res.items.append(CheckItem("calibration", "metadata names this calibration", None, None,
                               want == got, "" if want == got else
                               f"model was rewritten for calibration {got[:12]}..., this one "
                               f"at {w}x{h} is {want[:12]}... (other file, --camera, --crop?)"))
    # 2. reproduction
    say("rewriting the original again")
    again = rewrite(orig, camera, input_size=(h, w), include=settings.get("include"),
                    exclude=settings.get("exclude"),
                    orientation=settings.get("orientation", "up"),
                    scale=float(settings.get("scale", 1.0)),
                    ops=settings.get("ops", ["conv"]),  # before --ops: Convs only
                    min_offset=float(settings.get("min_offset", 0.0)),
                    depthwise=bool(settings.get("depthwise", True)))
    same = again.SerializeToString() == out.SerializeToString()
    ref_inits = {i.name: i for i in again.graph.initializer if i.name.startswith("rectconv_")}
    out_inits = {i.name: i for i in out.graph.initializer if i.name.startswith("rectconv_")}
    worst = 0.0
    if set(ref_inits) != set(out_inits):
        worst = float("inf")
    else:
        for name, t in ref_inits.items():
            a, b = numpy_helper.to_array(t), numpy_helper.to_array(out_inits[name])
            worst = max(worst, float("inf") if a.shape != b.shape else
                        float(np.abs(a.astype(np.float64) - b).max(initial=0.0)))
    res.items.append(CheckItem("offsets", "offsets equal a fresh rewrite (max |diff|, px)",
                               worst, 1e-5, worst <= 1e-5,
                               "byte-identical model" if same else
                               f"{len(out_inits)} offset tensors compared"))

    # 3. end to end
    inp = image_input_proto(out)
    others = [i.name for i in out.graph.input
              if i.name != inp.name and i.name not in {t.name for t in out.graph.initializer}]
    if others:
        raise RectonnxError(f"check feeds one image input; the model also needs {others}")
    if inp.type.tensor_type.elem_type != onnx.TensorProto.FLOAT:
        raise RectonnxError(f"check needs a float32 image input, '{inp.name}' is "
                            f"{onnx.TensorProto.DataType.Name(inp.type.tensor_type.elem_type)}")
    chans = inp.type.tensor_type.shape.dim[1]
    c = chans.dim_value if chans.HasField("dim_value") and chans.dim_value > 0 else 3
    x = np.random.default_rng(seed).random((1, c, h, w), dtype=np.float32)
    deforms = [n for n in out.graph.node if n.op_type == "DeformConv" and n.domain in ("",
                                                                                       "ai.onnx")]
    inits = {t.name: t for t in out.graph.initializer}
    capture: list[str] = []
    for n in deforms:
        for v in list(n.input) + list(n.output):
            if v and v not in inits and v not in capture:
                capture.append(v)
    probe = onnx.ModelProto()
    probe.CopyFrom(out)
    have = {o.name for o in probe.graph.output}
    for v in capture:
        if v not in have and v != inp.name:
            probe.graph.output.append(onnx.ValueInfoProto(name=v))
    say("running the rewritten model")
    try:
        sess = _ort_session(probe)
        names = [o.name for o in sess.get_outputs()]
        vals = dict(zip(names, sess.run(None, {inp.name: x}), strict=True))
    except Exception as e:  # onnxruntime raises its own types
        res.items.append(CheckItem("onnxruntime", "rewritten model runs", None, None, False,
                                   f"{type(e).__name__}: {str(e)[:300]}"))
        return res
    vals[inp.name] = x
    say("running the original model")
    try:
        sess0 = _ort_session(orig)
        ys0 = sess0.run(None, {sess0.get_inputs()[0].name: x})
    except Exception as e:
        res.items.append(CheckItem("onnxruntime", "original model runs at this size", None,
                                   None, False, f"{type(e).__name__}: {str(e)[:300]}"))
        ys0 = None
    for i, o in enumerate(out.graph.output):
        y = vals[o.name]
        finite = bool(np.isfinite(y).all())
        if ys0 is None:
            res.items.append(CheckItem(o.name, "output is finite", None, None, finite))
            continue
        y0 = ys0[i]
        if y0.shape != y.shape:
            res.items.append(CheckItem(o.name, "output shape", None, None, False,
                                       f"original {y0.shape}, rewritten {y.shape}"))
            continue
        scale = float(np.abs(y0).max()) or 1.0
        change = float(np.abs(y.astype(np.float64) - y0).max() / scale)
        res.items.append(CheckItem(o.name, "output changed by the rewrite (max rel.)", change,
                                   None, finite, "" if finite else "non-finite values"))

    # 4. per layer
    res.torch = False
    for k, n in enumerate(deforms):
        say(f"layer {k + 1}/{len(deforms)}: {n.name}")

        def get(name: str) -> np.ndarray | None:
            if not name:
                return None
            return numpy_helper.to_array(inits[name]) if name in inits else vals[name]

        ins = [get(v) for v in n.input] + [None] * (5 - len(n.input))
        xx, ww, off, bb, mm = ins[:5]
        a = _attrs(n)
        kw = {"strides": tuple(a.get("strides", (1, 1))), "pads": tuple(a.get("pads",
                                                                              (0, 0, 0, 0))),
              "dilations": tuple(a.get("dilations", (1, 1))), "group": int(a.get("group", 1)),
              "offset_group": int(a.get("offset_group", 1))}
        ref = deform_conv(xx, ww, off, bb, mask=mm, **kw)
        y = vals[n.output[0]]
        scale = float(np.abs(ref).max()) or 1.0
        err = float(np.abs(y - ref).max() / scale)
        res.items.append(CheckItem(n.name, "DeformConv vs numpy reference (max rel.)", err,
                                   tolerance, err <= tolerance))
        if use_torch:
            tref = _torch_deform_conv(xx, ww, off, bb, mask=mm, **kw)
            if tref is not None:
                res.torch = True
                terr = float(np.abs(y - tref).max() / scale)
                res.items.append(CheckItem(n.name, "DeformConv vs torchvision (max rel.)",
                                           terr, tolerance, terr <= tolerance))
    if not deforms:
        res.items.append(CheckItem("layers", "rewritten model has DeformConv layers", 0, None,
                                   False, "no DeformConv found"))
    return res
