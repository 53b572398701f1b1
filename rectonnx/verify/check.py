"""`rectonnx check`: is a rewritten model what the calibration says, and does it compute it?

Given the original model, the calibration and the rewritten model, five checks:

1. provenance: the rewritten model's metadata names this calibration (sha256 of the camera
   at the recorded input size) and settings;
2. reproduction: rewriting the original again with those settings gives the same model
   (byte for byte, else the same offset tensors, and the same kernel nodes with the same
   attributes: a RectConv's activation is read from the node by check 4);
3. end to end: original and rewritten models run in onnxruntime (or OpenVINO, `runtime`:
   then the rewritten model's outputs are also compared with onnxruntime's) on the same
   seeded random input; the outputs must be finite and of equal shapes, and how much the
   rewrite changed them is reported (random input exaggerates the change compared to real
   images);
4. per layer: every DeformConv's output in that runtime is compared with an independent
   execution of the same operation on the same input tensor, captured from the same run:
   `deform_conv` below (numpy, float64) always, and torchvision's deform_conv2d where
   torch is installed. A tiled layer (`form` tiled / auto) is compared in the same way with
   a DeformConv of the original Conv's weights at its tile-constant offsets (the plan of the
   reproduced rewrite), an im2col layer (tiles that could not meet the tolerance) with a
   DeformConv at its exact offsets. A layer in the native kernels' ops (--kernels:
   RectConv, RectSample and its 1x1 Conv or MatMul, or a mixing 1x1 Conv and its RectSum)
   is compared as a whole, its output against the same two DeformConvs of the layer's
   weights at its offsets (upsampled here from the stored field where the kernel upsamples
   it; batch element b at camera b % cameras), then the RectConv's activation (the
   fold-epilogue pass's, by ONNX's definition); a RectGather (the kernels' form of a
   rectified pooling / Resize / ConvTranspose) against its gather computed here in float64
   from its tables. The torch reference of the whole network (`reference.py`) needs the
   torch module, which cannot be rebuilt from ONNX alone, so it is not used here.

5. geometry: for a seeded sample of output locations of every DeformConv (and kernel
   layer), the image pixels
   its taps read (its offsets as the runtime computed them, through the traced place of its
   input in the image) form the regular tangent-plane grid the method promises, checked with
   the camera alone (verify/geometry.py, none of the pass's kernel maths).

The settings, the crop and the up direction come from the rewritten model's metadata
(settings.Settings.from_metadata): `check` needs nothing but the three files.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np
import onnx
import onnx_ir as ir
from onnx import numpy_helper

from ..cameras import Camera
from ..errors import RectonnxError
from ..geometry.im2col import Im2colLayer
from ..geometry.kernels import DEFAULT_INTERP_TOLERANCE, POLE_MARGIN_DEG
from ..geometry.maps import SpatialMap
from ..geometry.windows import regular_taps, same_pads
from ..graph.kernel_ops import DOMAIN, RECT_CONV, RECT_GATHER, RECT_SAMPLE, RECT_SUM
from ..graph.nodes import window
from ..graph.prepare import image_input_proto, image_layout, load_proto, prepare
from ..graph.trace import trace
from ..rewriter import Report, provenance, rewrite_model
from ..runtimes import open_session, runtime_version
from ..settings import Settings
from .deform_conv import deform_conv, torch_deform_conv
from .geometry import PARTS, tap_grid

TOLERANCE = 1e-4  # per-layer max |ORT - reference| / max |reference|
GRID_SAMPLES = 64  # output locations per layer whose taps the geometric check follows
# The geometric check's limit, input-feature pixels, is this times the bound the layer's
# offsets are stored with (docs/offsets.md, how the offsets are stored: 0.01 px, or the larger error
# the rewrite reports for a layer whose offsets were capped in size). A tap is off by at
# most that bound at a coarse cell's centre; x2 for the bilinear error elsewhere in the
# cell and the float32 Resize, x2 for the fitted grid (a least-squares fit can move the
# largest residual up to twice a tap's own error), with a margin: 5.
GRID_FACTOR = 5.0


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
    warnings: list[str] = field(default_factory=list)  # the cameras' (as rewrite warns)

    @property
    def ok(self) -> bool:
        return all(i.ok for i in self.items)

    def as_dict(self) -> dict:
        return {"ok": self.ok, "torch_reference": self.torch, "settings": self.settings,
                "items": [asdict(i) for i in self.items], "warnings": self.warnings}


def _session(model: onnx.ModelProto, runtime: str = "onnxruntime"):
    return open_session(model, runtime)


def _attrs(node: onnx.NodeProto) -> dict:
    return {a.name: onnx.helper.get_attribute_value(a) for a in node.attribute}


def _provenance(res: CheckResult, out: onnx.ModelProto, cameras: list[Camera],
                settings: Settings, size: tuple[int, int], recorded: str) -> None:
    """1. The metadata names this calibration (a rig's, in order), as the network saw it."""
    seen = [settings.network_camera(c, size) for c in cameras]
    want = provenance.rig_hash(seen)
    if recorded != want and recorded == provenance.rig_hash(seen, legacy=True):
        want = recorded  # written by an older rectonnx, which hashed the derived camera
    h, w = size
    n = recorded.count(",") + 1 if recorded else 0
    if n != len(cameras):
        detail = (f"model was rewritten for {n} camera(s), {len(cameras)} given "
                  "(a rig: every calibration file, in order, or --camera all)")
    else:
        detail = "" if want == recorded else (
            f"model was rewritten for calibration {recorded[:12]}..., this one at {w}x{h} "
            f"is {want[:12]}... (other file, --camera?)")
    res.items.append(CheckItem("calibration", "metadata names this calibration", None, None,
                               want == recorded, detail))


def _reproduction(res: CheckResult, orig: onnx.ModelProto, out: onnx.ModelProto,
                  camera: Camera | list[Camera], settings: Settings, size: tuple[int, int]
                  ) -> Report:
    """2. A fresh rewrite with the recorded settings gives the same model (or offsets);
    returns that rewrite's report."""
    # the rewrite's own warnings were shown when it was written
    redo = rewrite_model(orig, camera, input_size=size, settings=settings)
    again, report = redo.model, redo.report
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
    # the kernel nodes' attributes (the window, the activation folded into a RectConv),
    # which the per-layer comparison reads from the node itself
    fresh = {n.name: _attrs(n) for n in again.graph.node if n.domain == DOMAIN}
    mine = {n.name: _attrs(n) for n in out.graph.node if n.domain == DOMAIN}
    differ = sorted(n for n in fresh.keys() | mine.keys() if fresh.get(n) != mine.get(n))
    if fresh or mine:
        res.items.append(CheckItem("kernel nodes", "kernel nodes and attributes equal a fresh "
                                   "rewrite's (nodes that differ)", float(len(differ)), 0.0,
                                   not differ, ", ".join(differ[:5])))
    return report


def _deform_convs(model: onnx.ModelProto) -> list[onnx.NodeProto]:
    """The main graph's DeformConv nodes (those whose tensors a run can capture)."""
    return [n for n in model.graph.node if n.op_type == "DeformConv"
            and n.domain in ("", "ai.onnx")]


@dataclass
class KernelLayer:
    """A rectified Conv in the native kernels' ops (--kernels): a RectConv node (`node`), a
    RectSample (`node`) and the 1x1 Conv (or MatMul) that weighs its taps (`mix`: the last
    node), or the mixing 1x1 Conv and its RectSum (`node`), read as the layer it computes:
    its input, output, the original Conv's weight and bias, its offsets."""

    node: onnx.NodeProto
    mix: onnx.NodeProto | None
    x: str
    y: str
    weight: np.ndarray
    bias: np.ndarray | None
    form: str  # "RectConv", "RectSample+Conv" or "mix+RectSum"

    @property
    def name(self) -> str:
        return self.mix.name if self.mix is not None else self.node.name

    @property
    def offsets(self) -> str:
        return self.node.input[2] if self.node.op_type == RECT_CONV else self.node.input[1]


def _kernel_layers(model: onnx.ModelProto) -> list[KernelLayer]:
    """The main graph's kernel layers (KernelLayer), in graph order. A RectSample whose
    consumer is not the 1x1 Conv of a reshaped constant weight is not a layer rewrite writes:
    a RectonnxError naming it."""
    g = model.graph
    users: dict[str, list[onnx.NodeProto]] = {}
    for n in g.node:
        for v in n.input:
            users.setdefault(v, []).append(n)
    made = {o: n for n in g.node for o in n.output}
    out = []
    for n in g.node:
        if n.domain != DOMAIN:
            continue
        x, y = _channels_first(n, users, made)
        if n.op_type == RECT_CONV:
            w = _const_array(model, n.input[1])
            b = _const_array(model, n.input[3]) if len(n.input) > 3 and n.input[3] else None
            if w is None:
                raise RectonnxError(f"RectConv '{n.name}': its weight is not a constant")
            out.append(KernelLayer(n, None, x, y, w, b, "RectConv"))
        elif n.op_type == RECT_SUM:
            mix = made.get(x)
            tw = made.get(mix.input[1]) if mix is not None and mix.op_type == "Conv" else None
            tw = made.get(tw.input[0]) if tw is not None and tw.op_type == "Reshape" else None
            w = _const_array(model, tw.input[0]) if tw is not None and \
                tw.op_type == "Transpose" else None
            if w is None:
                raise RectonnxError(f"RectSum '{n.name}': not fed by the 1x1 Conv of a "
                                    "reordered constant weight that rectonnx rewrite writes")
            b = _const_array(model, n.input[2]) if len(n.input) > 2 and n.input[2] else None
            out.append(KernelLayer(n, None, mix.input[0], y, w, b, "mix+RectSum"))
        elif n.op_type == RECT_SAMPLE:
            layer = _sampled_layer(model, n, users, made)
            if layer is None:
                raise RectonnxError(f"RectSample '{n.name}': not followed by the 1x1 Conv (or "
                                    "the MatMul) of a reshaped constant weight that rectonnx "
                                    "rewrite writes")
            out.append(layer)
    return out


def _channels_first(n: onnx.NodeProto, users: dict, made: dict) -> tuple[str, str]:
    """A kernel node's input and output as NCHW tensors: its own, or for a channels-last
    node (channels_last=1, rectonnx rewrite --target openvino) the input of the Transpose
    to NHWC before it and the output of the Transpose back after it; a RectonnxError where
    they are not there."""
    if not any(a.name == "channels_last" and a.i == 1 for a in n.attribute):
        return n.input[0], n.output[0]
    before, after = made.get(n.input[0]), users.get(n.output[0], [])

    def perm(t: onnx.NodeProto | None) -> list[int] | None:
        if t is None or t.op_type != "Transpose":
            return None
        return next((list(a.ints) for a in t.attribute if a.name == "perm"), None)

    if perm(before) != [0, 2, 3, 1] or len(after) != 1 or perm(after[0]) != [0, 3, 1, 2]:
        raise RectonnxError(f"{n.op_type} '{n.name}': channels-last, but not between the "
                            "Transposes to NHWC and back that rectonnx rewrite writes")
    return before.input[0], after[0].output[0]


def _sampled_layer(model: onnx.ModelProto, n: onnx.NodeProto, users: dict, made: dict
                   ) -> KernelLayer | None:
    """The layer a RectSample begins: its 1x1 Conv, or (OpenVINO's form) Reshape, MatMul
    with the reshaped weight, Add of the bias, Reshape to the output; None if neither."""
    def user(v: str) -> onnx.NodeProto | None:
        u = users.get(v, [])
        return u[0] if len(u) == 1 else None

    def reshaped(v: str) -> np.ndarray | None:  # a constant through one Reshape / Unsqueeze
        src = made.get(v)
        if src is None or src.op_type not in ("Reshape", "Unsqueeze"):
            return None
        return _const_array(model, src.input[0])

    mix = user(n.output[0])
    if mix is not None and mix.op_type == "Conv" and len(mix.input) > 1:
        w = reshaped(mix.input[1])
        b = _const_array(model, mix.input[2]) if len(mix.input) > 2 and mix.input[2] else None
        return None if w is None else KernelLayer(n, mix, n.input[0], mix.output[0], w, b,
                                                  "RectSample+Conv")
    mm = user(mix.output[0]) if mix is not None and mix.op_type == "Reshape" else None
    if mm is None or mm.op_type != "MatMul" or mm.input[1] != mix.output[0]:
        return None
    w, b, last = reshaped(mm.input[0]), None, user(mm.output[0])
    if last is not None and last.op_type == "Add":
        b = reshaped(next(v for v in last.input if v != mm.output[0]))
        if b is None:
            return None
        b = b.reshape(-1)
        last = user(last.output[0])
    if w is None or last is None or last.op_type != "Reshape":
        return None
    return KernelLayer(n, last, n.input[0], last.output[0], w, b, "RectSample+Conv")


def _dense_offsets(node: onnx.NodeProto, off: np.ndarray, out_hw: tuple[int, int]
                   ) -> np.ndarray:
    """A kernel node's offsets (cameras, 2K, h, w) at the output's size: as they are, or with
    upsample_offsets the coarse field upsampled (linear, align_corners: node i of h sits at
    output row i * (H - 1) / (h - 1)), in float64 here, not by the pass's code."""
    off = np.asarray(off, np.float64)
    if not int(_attrs(node).get("upsample_offsets", 0)):
        return off
    for axis, n_out in ((2, out_hw[0]), (3, out_hw[1])):
        n_in = off.shape[axis]
        if n_in == n_out:
            continue
        pos = np.arange(n_out) * ((n_in - 1) / (n_out - 1)) if n_out > 1 and n_in > 1 else \
            np.zeros(n_out)
        i0 = np.minimum(np.floor(pos).astype(int), max(n_in - 2, 0))
        i1 = np.minimum(i0 + 1, n_in - 1)
        f = (pos - i0).reshape([-1 if a == axis else 1 for a in range(4)])
        off = np.take(off, i0, axis=axis) * (1 - f) + np.take(off, i1, axis=axis) * f
    return off


def _nested_deform_convs(graph: onnx.GraphProto, inside: bool = False) -> list[str]:
    """Names of the DeformConv (and kernel) nodes inside If / Loop / Scan bodies."""
    out = []
    for n in graph.node:
        if inside and (n.op_type == "DeformConv" and n.domain in ("", "ai.onnx")
                       or n.domain == DOMAIN):
            out.append(n.name)
        for a in n.attribute:
            for g in ([a.g] if a.type == onnx.AttributeProto.GRAPH else
                      list(a.graphs) if a.type == onnx.AttributeProto.GRAPHS else []):
                out += _nested_deform_convs(g, True)
    return out


def _end_to_end(res: CheckResult, orig: onnx.ModelProto, out: onnx.ModelProto,
                size: tuple[int, int], seed: int, layout: str, say: Callable[[str], None],
                runtime: str = "onnxruntime", tolerance: float = TOLERANCE,
                cameras: int = 1, feeds: dict[str, np.ndarray] | None = None,
                extra: list[str] = ()) -> dict[str, np.ndarray] | None:
    """3. Both models run on one seeded input in `runtime` (a rig: one image per camera; a
    fleet model: with this unit's offsets as `feeds`); returns every tensor a DeformConv
    reads or writes in the rewritten run (None when it did not run). In a runtime other
    than onnxruntime, the rewritten model's outputs are also compared with onnxruntime's
    (within `tolerance` of each output's largest value). Also returns the tensors named in
    `extra`."""
    h, w = size
    feeds = feeds or {}
    inp = image_input_proto(out)
    others = [i.name for i in out.graph.input if i.name != inp.name and i.name not in feeds
              and i.name not in {t.name for t in out.graph.initializer}]
    if others:
        raise RectonnxError(f"check feeds one image input; the model also needs {others}")
    if inp.type.tensor_type.elem_type != onnx.TensorProto.FLOAT:
        raise RectonnxError(f"check needs a float32 image input, '{inp.name}' is "
                            f"{onnx.TensorProto.DataType.Name(inp.type.tensor_type.elem_type)}")
    dims = inp.type.tensor_type.shape.dim
    ca = 3 if layout == "nhwc" else 1
    c = dims[ca].dim_value if dims[ca].HasField("dim_value") and dims[ca].dim_value > 0 else 3
    n = dims[0].dim_value if dims[0].HasField("dim_value") and dims[0].dim_value > 0 \
        else cameras
    shape = (n, h, w, c) if layout == "nhwc" else (n, c, h, w)
    x = np.random.default_rng(seed).random(shape, dtype=np.float32)
    inits = {t.name for t in out.graph.initializer}
    capture: list[str] = []
    for n in _deform_convs(out):
        for v in list(n.input) + list(n.output):
            if v and v not in inits and v not in capture:
                capture.append(v)
    gathers = [(n.input[0], n.output[0]) for n in _kernel_gathers(out)]
    for k in _kernel_layers(out):  # a kernel layer's input, offsets (a fleet's) and output
        gathers.append((k.x, k.offsets))
        gathers.append((k.y, ""))
    for pair in gathers:
        for v in pair:
            if v and v not in inits and v not in capture:
                capture.append(v)
    capture += [v for v in extra if v not in capture and v not in inits]
    probe = onnx.ModelProto()
    probe.CopyFrom(out)
    have = {o.name for o in probe.graph.output}
    for v in capture:
        if v not in have and v != inp.name:
            probe.graph.output.append(onnx.ValueInfoProto(name=v))
    say(f"running the rewritten model in {runtime}")
    try:
        vals = _session(probe, runtime).run({inp.name: x, **feeds})
    except RectonnxError:
        raise  # the runtime is missing or too old: the user's to fix
    except Exception as e:  # the runtimes raise their own types
        res.items.append(CheckItem(runtime, "rewritten model runs", None, None, False,
                                   f"{type(e).__name__}: {str(e)[:300]}"))
        return None
    vals[inp.name] = x
    say(f"running the original model in {runtime}")
    try:
        sess0 = _session(orig, runtime)
        d0 = image_input_proto(orig).type.tensor_type.shape.dim[0]
        if d0.HasField("dim_value") and d0.dim_value == 1 and x.shape[0] > 1:
            parts = [list(sess0.run({sess0.input_names[0]: x[b:b + 1]}).values())
                     for b in range(x.shape[0])]  # a rig's batch, image by image
            ys0 = [np.concatenate(ys) for ys in zip(*parts, strict=True)]
        else:
            ys0 = list(sess0.run({sess0.input_names[0]: x}).values())
    except Exception as e:
        res.items.append(CheckItem(runtime, "original model runs at this size", None,
                                   None, False, f"{type(e).__name__}: {str(e)[:300]}"))
        ys0 = None
    if runtime != "onnxruntime":
        _against_onnxruntime(res, out, {inp.name: x, **feeds}, vals, runtime, tolerance, say)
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


def _against_onnxruntime(res: CheckResult, out: onnx.ModelProto, feeds: dict[str, np.ndarray],
                         vals: dict[str, np.ndarray], runtime: str, tolerance: float,
                         say: Callable[[str], None]) -> None:
    """The rewritten model's outputs in `runtime` against onnxruntime's on the same input."""
    say("running the rewritten model in onnxruntime")
    try:
        ref = _session(out).run(feeds)
    except Exception as e:
        res.items.append(CheckItem("onnxruntime", "rewritten model runs", None, None, False,
                                   f"{type(e).__name__}: {str(e)[:300]}"))
        return
    for o in out.graph.output:
        y, r = vals[o.name], ref[o.name]
        if y.shape != r.shape:
            res.items.append(CheckItem(o.name, f"{runtime} vs onnxruntime: output shape", None,
                                       None, False, f"{runtime} {y.shape}, onnxruntime "
                                                    f"{r.shape}"))
            continue
        scale = float(np.abs(r).max()) or 1.0
        err = float(np.abs(y.astype(np.float64) - r).max() / scale)
        res.items.append(CheckItem(o.name, f"{runtime} vs onnxruntime (max rel.)", err,
                                   tolerance, err <= tolerance))


def _tiled_convs(orig: onnx.ModelProto, report: Report) -> list[tuple]:
    """The original model's Conv nodes that the reproduced rewrite tiled (main graph), with
    their plans, weights and biases (the rewritten model stores them per tile)."""
    plans = report.tile_plans
    return [(n, plans[n.name], _const_array(orig, n.input[1]),
             _const_array(orig, n.input[2]) if len(n.input) > 2 and n.input[2] else None)
            for n in orig.graph.node if n.op_type == "Conv" and n.name in plans]


def _per_layer(res: CheckResult, out: onnx.ModelProto, vals: dict[str, np.ndarray],
               tolerance: float, use_torch: bool, say: Callable[[str], None],
               runtime: str = "onnxruntime", tiled: list = ()) -> None:
    """4. Every DeformConv against the numpy (and torchvision) DeformConv, on the tensors
    the runtime fed it; every tiled layer against the numpy DeformConv at its tile-constant
    offsets."""
    for n, plan, ww, bb in tiled:
        exact = isinstance(plan, Im2colLayer)
        form, at = ("im2col", "exact") if exact else ("tiled", "tile-constant")
        say(f"{form} layer {n.name}")
        y = vals.get(n.output[0])
        xx = vals.get(n.input[0])
        if y is None or xx is None:
            res.items.append(CheckItem(n.name, f"{form} Conv vs numpy DeformConv (max rel.)",
                                       None, None, False, "its input or output was not "
                                       "captured (the rewritten model lacks the tensor)"))
            continue
        a = _attrs(n)
        strides, dil = tuple(a.get("strides", (1, 1))), tuple(a.get("dilations", (1, 1)))
        auto = a.get("auto_pad", b"NOTSET")
        auto = auto.decode() if isinstance(auto, bytes) else auto
        pads = tuple(a.get("pads", (0, 0, 0, 0))) if auto in ("NOTSET", "VALID") else \
            same_pads(auto, xx.shape[2:], ww.shape[2:], strides, dil)
        off = np.broadcast_to(plan.field()[None], (xx.shape[0], *plan.field().shape))
        ref = deform_conv(xx, ww, off, bb, strides=strides, pads=pads, dilations=dil,
                          group=int(a.get("group", 1)), offset_group=1)
        scale = float(np.abs(ref).max()) or 1.0
        err = float(np.abs(y - ref).max() / scale)
        res.items.append(CheckItem(n.name, f"{form} Conv vs numpy DeformConv at its {at} "
                                   "offsets (max rel.)", err, tolerance, err <= tolerance))
    kernels = _kernel_layers(out)
    _per_deform_conv(res, out, vals, tolerance, use_torch, say, runtime,
                     bool(tiled) or bool(kernels))
    _per_kernel_layer(res, out, kernels, vals, tolerance, use_torch, say, runtime)
    _per_kernel_gather(res, out, vals, tolerance, say, runtime)


def _kernel_gathers(model: onnx.ModelProto) -> list[onnx.NodeProto]:
    """The main graph's RectGather nodes."""
    return [n for n in model.graph.node if n.domain == DOMAIN and n.op_type == RECT_GATHER]


def _per_kernel_gather(res: CheckResult, out: onnx.ModelProto, vals: dict[str, np.ndarray],
                       tolerance: float, say: Callable[[str], None], runtime: str) -> None:
    """4. Every RectGather against its gather in float64 numpy: y[n, c, m] = sum_f w[f, m]
    x[n, c, idx[f, m]] over the flattened plane of the input the runtime fed it."""
    where = "" if runtime == "onnxruntime" else f", in {runtime}"
    for n in _kernel_gathers(out):
        say(f"kernel gather {n.name}")
        xx, y = vals.get(n.input[0]), vals.get(n.output[0])
        idx, w = _const_array(out, n.input[1]), _const_array(out, n.input[2])
        if xx is None or y is None or idx is None or w is None:
            res.items.append(CheckItem(n.name, "RectGather vs numpy gather (max rel.)", None,
                                       None, False, "its input, output or tables were not "
                                       "found"))
            continue
        flat = xx.reshape(*xx.shape[:2], -1).astype(np.float64)
        ref = np.einsum("ncfm,fm->ncm", flat[:, :, idx], w.astype(np.float64))
        scale = float(np.abs(ref).max()) or 1.0
        err = float(np.abs(y - ref).max() / scale)
        res.items.append(CheckItem(n.name, f"RectGather vs numpy gather (max rel.){where}", err,
                                   tolerance, err <= tolerance))


def _per_kernel_layer(res: CheckResult, out: onnx.ModelProto, layers: list[KernelLayer],
                      vals: dict[str, np.ndarray], tolerance: float, use_torch: bool,
                      say: Callable[[str], None], runtime: str) -> None:
    """4. Every kernel layer's output against the numpy (and torchvision) DeformConv of its
    weights at its offsets, on the input the runtime fed it (module docstring)."""
    where = "" if runtime == "onnxruntime" else f", in {runtime}"
    for k in layers:
        say(f"kernel layer {k.name}")
        xx, y = vals.get(k.x), vals.get(k.y)
        if xx is None or y is None:
            res.items.append(CheckItem(k.name, f"{k.form} vs numpy DeformConv (max rel.)",
                                       None, None, False, "its input or output was not "
                                       "captured"))
            continue
        a = _attrs(k.node)
        off = _dense_offsets(k.node, _tensor(out, vals, k.offsets), y.shape[2:])
        off = off[np.arange(xx.shape[0]) % off.shape[0]]  # element b: camera b % cameras
        kw = {"strides": tuple(a.get("strides", (1, 1))), "pads": tuple(a.get("pads",
                                                                              (0, 0, 0, 0))),
              "dilations": tuple(a.get("dilations", (1, 1))),
              "group": int(_attrs(k.mix).get("group", 1) if k.mix is not None
                           else a.get("group", 1)),
              "offset_group": int(a.get("offset_group", 1))}
        ref = deform_conv(xx, k.weight, off, k.bias, **kw)
        scale = float(np.abs(ref).max()) or 1.0  # the convolution's (an activation's less)
        act = (a.get("activation", b"").decode(), list(a.get("activation_params", [])))
        ref = _activation(ref, *act)
        err = float(np.abs(y - ref).max() / scale)
        res.items.append(CheckItem(k.name, f"{k.form} vs numpy DeformConv (max rel.){where}",
                                   err, tolerance, err <= tolerance))
        if use_torch:
            tref = torch_deform_conv(xx, k.weight, off, k.bias, mask=None, **kw)
            if tref is not None:
                tref = _activation(tref, *act)
                res.torch = True
                terr = float(np.abs(y - tref).max() / scale)
                res.items.append(CheckItem(k.name, f"{k.form} vs torchvision (max rel.)"
                                           + where, terr, tolerance, terr <= tolerance))


def _activation(y: np.ndarray, name: str, params: list[float]) -> np.ndarray:
    """A RectConv's activation (its attribute, the fold-epilogue pass's) on its reference
    output, by ONNX's definition of that operator."""
    if not name:
        return y
    if name == "Relu":
        return np.maximum(y, 0)
    if name == "LeakyRelu":
        return np.where(y < 0, params[0] * y, y)
    if name == "Clip":
        return np.clip(y, params[0], params[1])
    if name == "HardSigmoid":
        return np.clip(params[0] * y + params[1], 0, 1)
    if name == "HardSwish":
        return y * np.clip(y / 6 + 0.5, 0, 1)
    raise RectonnxError(f"RectConv has an activation rectonnx does not write: {name!r}")


def _const_array(model: onnx.ModelProto, name: str) -> np.ndarray | None:
    """An initializer's or a Constant node's value in `model`'s main graph."""
    for t in model.graph.initializer:
        if t.name == name:
            return numpy_helper.to_array(t)
    for n in model.graph.node:
        if n.op_type == "Constant" and n.output[0] == name:
            for at in n.attribute:
                if at.name == "value":
                    return numpy_helper.to_array(at.t)
    return None


def _per_deform_conv(res: CheckResult, out: onnx.ModelProto, vals: dict[str, np.ndarray],
                     tolerance: float, use_torch: bool, say: Callable[[str], None],
                     runtime: str, any_tiled: bool) -> None:
    """4. Every DeformConv against the numpy (and torchvision) DeformConv, on the tensors
    the runtime fed it."""
    inits = {t.name: t for t in out.graph.initializer}
    deforms = _deform_convs(out)
    where = "" if runtime == "onnxruntime" else f", in {runtime}"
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
        res.items.append(CheckItem(n.name, f"DeformConv vs numpy reference (max rel.){where}",
                                   err, tolerance, err <= tolerance))
        if use_torch:
            tref = torch_deform_conv(xx, ww, off, bb, mask=mm, **kw)
            if tref is not None:
                res.torch = True
                terr = float(np.abs(y - tref).max() / scale)
                res.items.append(CheckItem(n.name, "DeformConv vs torchvision (max rel.)"
                                           + where, terr, tolerance, terr <= tolerance))
    nested = _nested_deform_convs(out.graph)
    for name in nested:  # a body's tensors cannot be graph outputs: end to end only
        res.items.append(CheckItem(name, "DeformConv inside an If / Loop body", None, None,
                                   True, "not captured per layer; checked end to end"))
    if not deforms and not nested and not any_tiled:
        res.items.append(CheckItem("layers", "rewritten model has DeformConv layers", 0, None,
                                   False, "no DeformConv found"))


def _tensor(out: onnx.ModelProto, vals: dict[str, np.ndarray], name: str) -> np.ndarray:
    for t in out.graph.initializer:
        if t.name == name:
            return numpy_helper.to_array(t)
    return vals[name]


def _stored_field(out: onnx.ModelProto, name: str) -> np.ndarray | None:
    """The stored offsets behind a DeformConv's offsets input `name` (C, h, w): followed
    back through the batch Expand, the mix+sample tap places Add and the coarse field's
    Resize to an initializer (None where the graph is not of that form)."""
    inits = {t.name: t for t in out.graph.initializer}
    made = {o: n for n in out.graph.node for o in n.output}
    for _ in range(8):
        if name in inits:
            a = numpy_helper.to_array(inits[name])
            return a[0] if a.ndim == 4 else None
        node = made.get(name)
        if node is None or node.op_type not in ("Expand", "Add", "Resize", "Identity"):
            return None
        name = node.input[0]
    return None


def _grown(mask: np.ndarray, r: int) -> np.ndarray:
    """`mask` (H, W) grown by r locations along each axis (a (2r+1)^2 square)."""
    out = mask.copy()
    for axis in (0, 1):
        grown = out.copy()
        n = out.shape[axis]
        for sh in range(1, min(r, n - 1) + 1):
            lo, hi = [slice(None)] * 2, [slice(None)] * 2
            lo[axis], hi[axis] = slice(0, n - sh), slice(sh, n)
            grown[tuple(hi)] |= out[tuple(lo)]
            grown[tuple(lo)] |= out[tuple(hi)]
        out = grown
    return out


def _grid_locations(out_hw: tuple[int, int], stored: np.ndarray | None, regular_eq: np.ndarray,
                    centre_rays: Callable[[np.ndarray, np.ndarray], np.ndarray],
                    up: np.ndarray | None) -> np.ndarray:
    """Output locations (H, W) where the stored offsets promise the method's grid: every
    corner of their coarse cell rectified (not a fallback node, whose offsets are zero), and,
    for orientation 'up' (`up` given), the cell's centre and the location itself outside
    the pole margin. `regular_eq` (H, W): where every tap reads its regular place (used for
    the fallback when the stored field is not found: then 16 locations around are left out,
    the coarsest step the pass stores)."""
    h, w = out_hw
    oy, ox = np.arange(h, dtype=np.float64), np.arange(w, dtype=np.float64)
    if stored is not None and stored.shape[1:] == (h, w):
        ok = ~np.all(stored == 0, axis=0)
        cy, cx = oy, ox
    elif stored is not None:
        hc, wc = stored.shape[1:]
        node_ok = ~np.all(stored == 0, axis=0)

        def cells(n: int, m: int, o: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
            if m < 2:
                return np.zeros(len(o), int), o
            d = (n - 1) / (m - 1)
            k = np.minimum((o // d).astype(int), m - 2)
            return k, (k + 0.5) * d

        ky, cy = cells(h, hc, oy)
        kx, cx = cells(w, wc, ox)
        y1, x1 = np.minimum(ky + 1, hc - 1), np.minimum(kx + 1, wc - 1)
        ok = (node_ok[np.ix_(ky, kx)] & node_ok[np.ix_(y1, kx)] & node_ok[np.ix_(ky, x1)]
              & node_ok[np.ix_(y1, x1)])
    else:
        ok = ~_grown(regular_eq, 16)
        cy, cx = oy, ox
    if up is not None:
        limit = np.cos(np.radians(POLE_MARGIN_DEG))
        for yy, xx in ((cy, cx), (oy, ox)):
            with np.errstate(invalid="ignore"):
                near = np.abs(centre_rays(yy, xx) @ up) > limit
            ok &= ~near
    return ok


def _geometry(res: CheckResult, orig: onnx.ModelProto, out: onnx.ModelProto,
              cameras: list[Camera], settings: Settings, size: tuple[int, int],
              vals: dict[str, np.ndarray], report: Report, seed: int,
              say: Callable[[str], None]) -> None:
    """5. The taps of a sample of locations of every DeformConv form the method's grid
    (a rig: batch element i with camera i's geometry)."""
    cams = [settings.network_camera(c, size) for c in cameras]
    cam = cams[0]
    say("tracing the original model")
    prep = prepare(orig, cam.height, cam.width, layout=settings.layout)
    maps = trace(prep.model.graph, prep.shapes, prep.starts)
    convs = {}
    for node in prep.model.graph:
        if node.op_type == "Conv" and node.domain in ("", "ai.onnx"):
            convs[node.outputs[0].name] = node
    # the layer's interpolation bound, never below the default's (a dense field, tolerance
    # 0, still carries float32 round-off)
    floor = max(settings.interp_tolerance, DEFAULT_INTERP_TOLERANCE)
    bounds = {r.name: max(floor, r.interp_error) for r in report.converted}
    what = "taps form a regular tangent-plane grid (max distance, input-feature px)"
    layers = [(n, n.output[0], n.name, None) for n in _deform_convs(out)]
    for kl in _kernel_layers(out):  # their offsets at the output's size
        if kl.y in vals:
            dense = _dense_offsets(kl.node, _tensor(out, vals, kl.offsets), vals[kl.y].shape[2:])
            layers.append((kl.node, kl.y, kl.name, (kl.offsets, dense)))
    for k, (n, y, name, offsets) in enumerate(layers):
        conv = convs.get(y)
        if conv is None and not n.doc_string.startswith("RectConv"):
            continue  # a rectified pooling / ConvTranspose / Resize (item 4 covers it)
        m = maps.get(conv.inputs[0].name) if conv is not None else None
        if conv is None or not isinstance(m, SpatialMap):
            res.items.append(CheckItem(name, what, None, None, False,
                                       "no Conv of the original model (with a traced input) "
                                       "writes this DeformConv's output"))
            continue
        bound = bounds.get(name, floor)
        for i, cam in enumerate(cams):
            item = _layer_grid(n, conv, m, prep.shapes, out, vals, cam, settings,
                               GRID_FACTOR * bound, np.random.default_rng([seed, k]), what, i,
                               offsets)
            item.name = name
            if len(cams) > 1:
                item.name = f"{name} [camera {i}]"
            if bound > floor:
                item.detail += (f"; limit from the layer's interpolation error {bound:.3g} px "
                                "(offsets capped in size)")
            res.items.append(item)


def _explicit_pad(out: onnx.ModelProto, n: onnx.NodeProto) -> tuple[int, int, int, int]:
    """(top, left, bottom, right) of the explicit Pad `--target tensorrt` puts before a
    DeformConv (graph/targets.py), zeros where there is none: the taps' places in the
    DeformConv's padded input are that much further from the original input's origin."""
    made = {o: m for m in out.graph.node for o in m.output}
    pad = made.get(n.input[0])
    if pad is None or pad.op_type != "Pad" or "_explicit_pad" not in pad.name:
        return 0, 0, 0, 0
    amounts = next((numpy_helper.to_array(t) for t in out.graph.initializer
                    if t.name == pad.input[1]), None)
    if amounts is None or amounts.shape != (8,):
        return 0, 0, 0, 0
    return int(amounts[2]), int(amounts[3]), int(amounts[6]), int(amounts[7])


def _layer_grid(n: onnx.NodeProto, conv, m: SpatialMap, shapes, out: onnx.ModelProto,
                vals: dict[str, np.ndarray], cam: Camera, settings: Settings, limit: float,
                rng: np.random.Generator, what: str, element: int = 0,
                offsets: tuple[str, np.ndarray] | None = None) -> CheckItem:
    """One layer's geometric check (`_geometry`): `offsets`, a kernel layer's (the stored
    field's name, the offsets at the output's size), else the DeformConv's input."""
    win = window(conv, shapes)
    (kh, kw), (sh, sw), (dh, dw) = win.kernel, win.stride, win.dilation
    a = _attrs(n)
    og = int(a.get("offset_group", 1))
    dk = tuple(a.get("kernel_shape", (kh, kw)))
    off_name = offsets[0] if offsets is not None else n.input[2]
    off = offsets[1] if offsets is not None else \
        _tensor(out, vals, n.input[2]).astype(np.float64)
    off = off[element if off.shape[0] > element else 0]  # (2 * og * T', H, W)
    h, w = off.shape[1:]
    oy, ox = np.meshgrid(np.arange(h, dtype=np.float64), np.arange(w, dtype=np.float64),
                         indexing="ij")
    if og == 1 and dk == (kh, kw):  # DeformConv form: the Conv's own window
        pads = np.add(a.get("pads", (0,) * 4), _explicit_pad(out, n))  # --target tensorrt
        base = regular_taps(dk, tuple(a.get("strides", (1, 1))),
                            tuple(a.get("dilations", (1, 1))), tuple(int(p) for p in pads),
                            (h, w))
        base_y, base_x = base[..., 0], base[..., 1]
    elif dk == (1, 1) and og == kh * kw:  # mix+sample: tap t is offset group t of a 1x1
        base_y = np.broadcast_to(oy * int(a.get("strides", (1, 1))[0]), (og, h, w))
        base_x = np.broadcast_to(ox * int(a.get("strides", (1, 1))[1]), (og, h, w))
    else:
        return CheckItem(n.name, what, None, None, False,
                         f"offset layout not understood (kernel {list(dk)}, offset_group {og}, "
                         f"for a {kh}x{kw} Conv)")
    fy = base_y + off[0::2]  # (T, H, W) input-feature positions the taps read
    fx = base_x + off[1::2]
    reg = regular_taps(win.kernel, win.stride, win.dilation, win.pads, (h, w))
    ry, rx = reg[..., 0], reg[..., 1]
    regular_eq = np.all((np.abs(fy - ry) < 1e-6) & (np.abs(fx - rx) < 1e-6), axis=0)

    def image(fy_, fx_):
        return np.stack([m.x.scale * fx_ + m.x.shift, m.y.scale * fy_ + m.y.shift], -1)

    def centre_rays(yy, xx):
        cy = yy * sh - win.pads[0] + dh * (kh - 1) / 2
        cx = xx * sw - win.pads[1] + dw * (kw - 1) / 2
        gx, gy = np.meshgrid(cx, cy)
        rays, _ = cam.unproject(image(gy, gx))
        return rays

    up = cam.up if settings.orientation == "up" else None
    stored = _stored_field(out, off_name) if element == 0 else None
    ok = _grid_locations((h, w), stored, regular_eq, centre_rays, up)
    cand = np.flatnonzero(ok)
    if cand.size == 0:
        return CheckItem(n.name, what, None, limit, True,
                         "no location to follow: every one kept the regular kernel or lies "
                         "within the pole margin")
    pick = np.sort(rng.choice(cand, size=min(GRID_SAMPLES, cand.size), replace=False))
    iy, ix = np.unravel_index(pick, (h, w))

    def taps(yy, xx):  # (T, N) feature positions -> (N, kh, kw, 2) image pixels
        return image(yy[:, iy, ix].T, xx[:, iy, ix].T).reshape(-1, kh, kw, 2)

    grid = tap_grid(cam, taps(fy, fx), taps(ry, rx), (m.y.scale * dh, m.x.scale * dw),
                    (m.y.scale, m.x.scale), settings.orientation, settings.scale)
    worst = {p: float(np.max(getattr(grid, p))) for p in PARTS}
    value = max(worst.values())
    bad = int(np.sum(grid.worst() > limit))
    detail = (f"{pick.size} of {cand.size} locations; " + ", ".join(
        f"{p} {v:.3g}" for p, v in worst.items()))
    if bad:
        detail += f"; {bad} locations off the grid"
    return CheckItem(n.name, what, value, limit, value <= limit, detail)


def _fleet(res: CheckResult, orig: onnx.ModelProto, out: onnx.ModelProto,
           cameras: list[Camera], settings: Settings, size: tuple[int, int], seed: int,
           layout: str, tolerance: float, say: Callable[[str], None],
           unit_file: str | Path | None = None, stretch: bool = False,
           where: str = "model") -> tuple[dict[str, np.ndarray], Report]:
    """1-2 for a fleet model: this unit's offsets (rewriter/fleet.py), and the model fed
    with them against the constant rewrite for this calibration, on one seeded input: equal
    within `tolerance` where the two store the fields at the same steps; reported only where
    the constant rewrite chose other steps (they then differ by the interpolation of the
    stored fields, most near the up/down poles, which the tolerance does not bound)."""
    from ..rewriter.fleet import fleet_spec, load_unit, unit_offsets

    say("computing this unit's offsets")
    unit = unit_offsets(out, cameras, warn=False, stretch=stretch, where=where)
    redo = rewrite_model(orig, cameras[0] if len(cameras) == 1 else cameras, input_size=size,
                         settings=Settings.build(settings, offsets_input=False))
    const, report = redo.model, redo.report
    err, bound = max(unit.interp_error.values()), settings.interp_tolerance
    res.items.append(CheckItem(
        "fleet", "this unit's offsets at the model's steps (interpolation error, px)", err,
        bound, err <= bound, f"key {unit.key}, {len(unit.arrays)} offset inputs" + (
            "" if err <= bound else "; the fleet model's steps are too coarse for this unit: "
            "rewrite it with the most distorted unit's calibration")))
    arrays = unit.arrays
    if unit_file is not None:  # a unit file as shipped: this model's, and this unit's
        arrays = load_unit(unit_file, out, where=where)
        diff = max(float(np.abs(arrays[k].astype(np.float64) - a).max())
                   for k, a in unit.arrays.items())
        res.items.append(CheckItem("unit file", f"{Path(unit_file).name} holds this "
                                   "calibration's offsets (max |diff|, px)", diff, 1e-6,
                                   diff <= 1e-6))
    inp = image_input_proto(out)
    h, w = size
    n = len(cameras)
    x = np.random.default_rng([seed, 1]).random(
        (n, h, w, 3) if layout == "nhwc" else (n, 3, h, w), dtype=np.float32)
    ys = list(_session(out).run({inp.name: x, **arrays}).values())
    y0 = list(_session(const).run({inp.name: x}).values())
    worst = max(float(np.abs(a.astype(np.float64) - b).max() / (np.abs(b).max() or 1.0))
                for a, b in zip(ys, y0, strict=True))
    steps = sorted(r["step"] for r in fleet_spec(out)["inputs"])
    own = sorted(r.offsets_step for r in report.converted)
    same = steps == own
    res.items.append(CheckItem(
        "constant rewrite", "fed with this unit's offsets vs the constant rewrite (max rel.)",
        worst, tolerance if same else None, worst <= tolerance or not same,
        "" if same else f"reported only: the constant rewrite stores this camera's fields at "
                        f"steps {own}, the fleet model at {steps}"))
    return arrays, report


def check(original: onnx.ModelProto | str | Path, camera: Camera | list[Camera],
          rewritten: onnx.ModelProto | str | Path, *, seed: int = 0, tolerance: float = TOLERANCE,
          use_torch: bool = True, progress: Callable[[str], None] | None = None,
          crop: tuple[int, int, int, int] | None = None,
          up: tuple[float, float, float] | None = None,
          unit_file: str | Path | None = None,
          runtime: str = "onnxruntime", stretch: bool = False) -> CheckResult:
    """Run the five checks of the module docstring. `camera` is the calibration as given to
    `rewrite` (before its crop, up direction and resize, which are read from the metadata),
    or a rig's list of them in order; `crop` / `up` replace the recorded ones (for models
    written before they were recorded). A fleet model (`offsets_input`) is checked with this
    unit's offsets (those of `unit_file`, a .npz from `rectonnx offsets`, when given),
    against the constant rewrite for it instead of a reproduction. `runtime`
    ('onnxruntime' or 'openvino', rectonnx.runtimes) runs checks 3-5; with 'openvino' the
    rewritten model's outputs are also compared with onnxruntime's. A fleet model's unit
    calibration passes rewrite's checks at the recorded crop and input size (`stretch`:
    another aspect ratio allowed, as rewrite's --stretch)."""
    say = progress or (lambda s: None)
    if isinstance(seed, bool) or not isinstance(seed, int | np.integer) or seed < 0:
        raise RectonnxError(f"seed must be a whole number >= 0 (it seeds numpy's random "
                            f"input), got {seed!r}")
    if not (isinstance(tolerance, int | float) and not isinstance(tolerance, bool)
            and 0 < tolerance < float("inf")):
        raise RectonnxError(f"tolerance must be a positive number, got {tolerance!r}")
    runtime_version(runtime)  # a missing or too old runtime is said before any work
    cameras = list(camera) if isinstance(camera, list | tuple) else [camera]
    orig = load_proto(original)
    out = load_proto(rewritten)
    where = "model" if isinstance(rewritten, onnx.ModelProto) else str(rewritten)
    settings, size, recorded = provenance.read(out, where)
    if crop is not None or up is not None:
        settings = Settings.build(settings, **({"crop": crop} if crop is not None else {}),
                                  **({"up": up} if up is not None else {}))
    if stretch:  # a unit of another aspect ratio, said to be resized unevenly
        settings = replace(settings, stretch=True)
    # the cameras checked as rewrite checks them (crop, aspect ratio, coverage)
    _, notes = settings.network_cameras(cameras, size)
    res = CheckResult(settings={**settings.as_dict(), "input_size": [size[1], size[0]]},
                      warnings=notes)
    # as rewrite resolved it: the recorded setting, 'auto' read from the original model (the
    # rewritten one may read its input in nodes the pass added, e.g. a dynamic batch's Shape)
    layout = image_layout(ir.from_proto(orig), settings.layout)
    feeds = None
    if settings.offsets_input:
        feeds, report = _fleet(res, orig, out, cameras, settings, size, seed, layout,
                               tolerance, say, unit_file, stretch, where)
    elif unit_file is not None:
        raise RectonnxError(f"--offsets {unit_file}: {where} is not a fleet model (rewritten "
                            "with --offsets-input); its offsets are constants")
    else:
        _provenance(res, out, cameras, settings, size, recorded)
        say("rewriting the original again")
        report = _reproduction(res, orig, out, camera, settings, size)
    tiled = _tiled_convs(orig, report)
    vals = _end_to_end(res, orig, out, size, seed, layout, say, runtime, tolerance,
                       len(cameras), feeds,
                       [v for n, *_ in tiled for v in (n.input[0], n.output[0])])
    if vals is not None:
        _per_layer(res, out, vals, tolerance, use_torch, say, runtime, tiled)
        _geometry(res, orig, out, cameras, settings, size, vals, report, seed, say)
    return res
