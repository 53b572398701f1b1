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

The settings, the crop and the up direction come from the rewritten model's metadata
(settings.Settings.from_metadata): `check` needs nothing but the three files.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import onnx
import onnx_ir as ir
from onnx import numpy_helper

from ..cameras import Camera
from ..errors import RectonnxError
from ..graph.prepare import image_input_proto, image_layout, load_proto
from ..rewriter import provenance, rewrite
from ..settings import Settings
from .deform_conv import deform_conv, torch_deform_conv

TOLERANCE = 1e-4  # per-layer max |ORT - reference| / max |reference|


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
        return {"ok": self.ok, "torch_reference": self.torch, "settings": self.settings,
                "items": [asdict(i) for i in self.items]}


def _ort_session(model: onnx.ModelProto):
    import onnxruntime as ort

    opts = ort.SessionOptions()
    opts.log_severity_level = 3
    return ort.InferenceSession(model.SerializeToString(), opts,
                                providers=["CPUExecutionProvider"])


def _attrs(node: onnx.NodeProto) -> dict:
    return {a.name: onnx.helper.get_attribute_value(a) for a in node.attribute}


def _provenance(res: CheckResult, out: onnx.ModelProto, camera: Camera,
                settings: Settings, size: tuple[int, int], recorded: str) -> None:
    """1. The metadata names this calibration, as the network saw it."""
    want = provenance.calibration_hash(settings.network_camera(camera, size))
    h, w = size
    res.items.append(CheckItem("calibration", "metadata names this calibration", None, None,
                               want == recorded, "" if want == recorded else
                               f"model was rewritten for calibration {recorded[:12]}..., this "
                               f"one at {w}x{h} is {want[:12]}... (other file, --camera?)"))


def _reproduction(res: CheckResult, orig: onnx.ModelProto, out: onnx.ModelProto,
                  camera: Camera, settings: Settings, size: tuple[int, int]) -> None:
    """2. A fresh rewrite with the recorded settings gives the same model (or offsets)."""
    again = rewrite(orig, camera, input_size=size, settings=settings)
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


def _deform_convs(model: onnx.ModelProto) -> list[onnx.NodeProto]:
    """The main graph's DeformConv nodes (those whose tensors a run can capture)."""
    return [n for n in model.graph.node if n.op_type == "DeformConv"
            and n.domain in ("", "ai.onnx")]


def _nested_deform_convs(graph: onnx.GraphProto, inside: bool = False) -> list[str]:
    """Names of the DeformConv nodes inside If / Loop / Scan bodies."""
    out = []
    for n in graph.node:
        if inside and n.op_type == "DeformConv" and n.domain in ("", "ai.onnx"):
            out.append(n.name)
        for a in n.attribute:
            for g in ([a.g] if a.type == onnx.AttributeProto.GRAPH else
                      list(a.graphs) if a.type == onnx.AttributeProto.GRAPHS else []):
                out += _nested_deform_convs(g, True)
    return out


def _end_to_end(res: CheckResult, orig: onnx.ModelProto, out: onnx.ModelProto,
                size: tuple[int, int], seed: int, layout: str,
                say: Callable[[str], None]) -> dict[str, np.ndarray] | None:
    """3. Both models run on one seeded input; returns every tensor a DeformConv reads or
    writes in the rewritten run (None when it did not run)."""
    h, w = size
    inp = image_input_proto(out)
    others = [i.name for i in out.graph.input
              if i.name != inp.name and i.name not in {t.name for t in out.graph.initializer}]
    if others:
        raise RectonnxError(f"check feeds one image input; the model also needs {others}")
    if inp.type.tensor_type.elem_type != onnx.TensorProto.FLOAT:
        raise RectonnxError(f"check needs a float32 image input, '{inp.name}' is "
                            f"{onnx.TensorProto.DataType.Name(inp.type.tensor_type.elem_type)}")
    dims = inp.type.tensor_type.shape.dim
    ca = 3 if layout == "nhwc" else 1
    c = dims[ca].dim_value if dims[ca].HasField("dim_value") and dims[ca].dim_value > 0 else 3
    n = dims[0].dim_value if dims[0].HasField("dim_value") and dims[0].dim_value > 0 else 1
    shape = (n, h, w, c) if layout == "nhwc" else (n, c, h, w)
    x = np.random.default_rng(seed).random(shape, dtype=np.float32)
    inits = {t.name for t in out.graph.initializer}
    capture: list[str] = []
    for n in _deform_convs(out):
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
        return None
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
    return vals


def _per_layer(res: CheckResult, out: onnx.ModelProto, vals: dict[str, np.ndarray],
               tolerance: float, use_torch: bool, say: Callable[[str], None]) -> None:
    """4. Every DeformConv against the numpy (and torchvision) DeformConv, on the tensors
    onnxruntime fed it."""
    inits = {t.name: t for t in out.graph.initializer}
    deforms = _deform_convs(out)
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
            tref = torch_deform_conv(xx, ww, off, bb, mask=mm, **kw)
            if tref is not None:
                res.torch = True
                terr = float(np.abs(y - tref).max() / scale)
                res.items.append(CheckItem(n.name, "DeformConv vs torchvision (max rel.)",
                                           terr, tolerance, terr <= tolerance))
    nested = _nested_deform_convs(out.graph)
    for name in nested:  # a body's tensors cannot be graph outputs: end to end only
        res.items.append(CheckItem(name, "DeformConv inside an If / Loop body", None, None,
                                   True, "not captured per layer; checked end to end"))
    if not deforms and not nested:
        res.items.append(CheckItem("layers", "rewritten model has DeformConv layers", 0, None,
                                   False, "no DeformConv found"))


def check(original: onnx.ModelProto | str | Path, camera: Camera,
          rewritten: onnx.ModelProto | str | Path, *, seed: int = 0, tolerance: float = TOLERANCE,
          use_torch: bool = True, progress: Callable[[str], None] | None = None,
          crop: tuple[int, int, int, int] | None = None,
          up: tuple[float, float, float] | None = None) -> CheckResult:
    """Run the four checks of the module docstring. `camera` is the calibration as given to
    `rewrite` (before its crop, up direction and resize, which are read from the metadata);
    `crop` / `up` replace the recorded ones (for models written before they were recorded)."""
    say = progress or (lambda s: None)
    orig = load_proto(original)
    out = load_proto(rewritten)
    where = "model" if isinstance(rewritten, onnx.ModelProto) else str(rewritten)
    settings, size, recorded = provenance.read(out, where)
    if crop is not None or up is not None:
        settings = Settings.build(settings, **({"crop": crop} if crop is not None else {}),
                                  **({"up": up} if up is not None else {}))
    res = CheckResult(settings={**settings.as_dict(), "input_size": [size[1], size[0]]})
    _provenance(res, out, camera, settings, size, recorded)
    say("rewriting the original again")
    _reproduction(res, orig, out, camera, settings, size)
    layout = image_layout(ir.from_proto(out), settings.layout)
    vals = _end_to_end(res, orig, out, size, seed, layout, say)
    if vals is not None:
        _per_layer(res, out, vals, tolerance, use_torch, say)
    return res
