"""The graph pass: Conv (kernel > 1) -> DeformConv with constant, camera-derived offsets.

prepare (load, opset >= 19, fix the image input's spatial size, fold constants, shapes)
  -> trace (where every tensor sits in the image)
  -> per Conv: offsets from the layer's own geometry (shared between equal geometries)
  -> DeformConv with the same weights, bias, stride, pads, dilation and groups
  -> provenance in the model's metadata.

The batch axis stays as the model had it: with a dynamic batch the offsets are expanded
in-graph to the input's batch size.
"""

from __future__ import annotations

import ast
import hashlib
import json
import re
import warnings
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import onnx
import onnx_ir as ir

from . import __version__
from .cameras import Camera
from .emit import (
    batch_of,
    const_i64,
    expand_to_batch,
    mixable,
    offsets_value,
    replace_conv,
    replace_conv_mixed,
    unique_name,
)
from .errors import RectonnxError
from .offsets import ORIENTATIONS, ConvGeometry, LayerOffsets, layer_offsets
from .prepare import graphs, prepare
from .spatial_ops import DEFAULT_OPS, OpReport, parse_ops, rewrite_spatial_ops
from .trace import SpatialMap, Stopped, Untraced, spatial_shape, trace, weight_shape, window


@dataclass
class LayerReport:
    """What the pass did to one Conv node."""

    name: str
    kernel: tuple[int, int]
    stride: tuple[int, int]
    dilation: tuple[int, int]
    input_scale: tuple[float, float]
    converted: bool
    reason: str = ""
    max_offset: float = 0.0
    fallback: int = 0
    formulation: str = "Conv"
    offsets: str = ""
    offsets_step: int = 0  # output pixels between stored offset nodes (1 = dense)
    interp_error: float = 0.0  # measured interpolation error, input-feature pixels


@dataclass
class Report:
    """The pass's summary: one entry per Conv node, plus the settings used."""

    layers: list[LayerReport] = field(default_factory=list)
    settings: dict = field(default_factory=dict)
    ops: list[OpReport] = field(default_factory=list)  # pooling / ConvTranspose / Resize

    @property
    def converted(self) -> list[LayerReport]:
        return [r for r in self.layers if r.converted]

    def as_dict(self) -> dict:
        return {"settings": self.settings, "layers": [asdict(r) for r in self.layers],
                "ops": [asdict(r) for r in self.ops]}


def calibration_hash(camera: Camera) -> str:
    """sha256 of the camera's canonical description (stable across file formats)."""
    text = json.dumps(camera.describe(), sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()


def module_path(node: ir.Node) -> str:
    """The torch module that a dynamo-exported node came from ('backbone.layer1.0.conv1'),
    from the exporter's `pkg.torch.onnx.name_scopes` metadata; '' when there is none."""
    text = node.metadata_props.get("pkg.torch.onnx.name_scopes")
    if not text:
        return ""
    try:
        scopes = ast.literal_eval(text)
    except (ValueError, SyntaxError):
        return ""
    # the scopes are the module path from the root, then the op's own fx name
    mods = [s for s in scopes[:-1] if isinstance(s, str) and s]
    return mods[-1] if mods else ""


def _selected(node: ir.Node, include: str | None, exclude: str | None) -> bool:
    """--include / --exclude: re.search on the node name or the node's torch module path."""
    keys = [node.name or "", module_path(node)]
    if include is not None and not any(re.search(include, k) for k in keys if k):
        return False
    return not (exclude is not None and any(re.search(exclude, k) for k in keys if k))


def _explicit_dilated_same(node: ir.Node, shapes) -> None:
    """A Conv's auto_pad SAME_* with dilation, written as the explicit pads it means:
    onnxruntime (1.32) refuses such a Conv, so even a 1x1 Conv that the pass leaves alone
    (torch's padding='same' with dilation, legacy export) would not run as exported."""
    auto = node.attributes.get("auto_pad")
    if auto is None or auto.as_string() not in ("SAME_UPPER", "SAME_LOWER"):
        return
    dil = node.attributes.get("dilations")
    if dil is None or all(d == 1 for d in dil.as_ints()):
        return
    if spatial_shape(shapes, node.inputs[0]) is None:
        return
    try:
        win = window(node, shapes)
    except RectonnxError:
        return  # not a 2D window: left as it is
    node.attributes["pads"] = ir.AttrInt64s("pads", list(win.pads))
    node.attributes["auto_pad"] = ir.AttrString("auto_pad", "NOTSET")


def _depthwise(group: int, wshape) -> bool:
    """One input channel per group, more than one group (a Conv on a 1-channel input is
    an ordinary Conv)."""
    return group > 1 and wshape[1] == 1


def _check_regex(pattern: str | None, what: str) -> None:
    if pattern is None:
        return
    try:
        re.compile(pattern)
    except re.error as e:
        raise RectonnxError(f"{what}: invalid regular expression '{pattern}': {e}") from e


def rewrite(model: onnx.ModelProto | str | Path, camera: Camera, *,
            input_size: tuple[int, int] | None = None, include: str | None = None,
            exclude: str | None = None, orientation: str = "up", scale: float = 1.0,
            report: Report | None = None, ops=DEFAULT_OPS, min_offset: float = 0.0,
            depthwise: bool = True) -> onnx.ModelProto:
    """The model with every selected Conv (kernel > 1) rectified for `camera`.

    `input_size` (height, width) resizes the camera to the network's input size; by default
    the network runs at the calibration's size. `include`/`exclude` are regular expressions,
    searched in each Conv's node name and, for dynamo exports, in the torch module path the
    exporter recorded (so 'backbone' selects the same layers in either export as in the
    torch reference). `orientation` ('up' or 'image') and `scale` are those of
    `offsets.sample_points`. Pass a `Report` to receive the per-layer summary.

    Convs in If / Loop bodies are rewritten too. A Conv whose input's place in the image is
    unknown raises RectonnxError naming it and the node responsible; one whose weight is
    not constant, or whose input is no longer an image (after a Flatten, a spatial
    Transpose, ...), is left as a Conv with a warning.
    `ops`: the operator kinds rectified, from spatial_ops.OP_KINDS ("conv", "pool",
    "convtranspose", "resize"; a comma-separated string or a sequence; default
    spatial_ops.DEFAULT_OPS).

    Two speed settings, both off by default because they give up rectification: a Conv
    whose largest offset (input-feature pixels) is below `min_offset` stays a Conv, and
    `depthwise=False` keeps depthwise Convs (one input channel per group) as Convs, since
    onnxruntime's DeformConv costs 10-40x a depthwise Conv (tools/bench_formulations.py).
    Both are reported per layer and recorded in the settings.
    """
    ops = parse_ops(ops)
    if not (np.isfinite(min_offset) and min_offset >= 0):
        raise RectonnxError(f"min_offset must be a number >= 0, got {min_offset}")
    if orientation not in ORIENTATIONS:
        raise RectonnxError(f"orientation must be one of {ORIENTATIONS}, got '{orientation}'")
    if not (np.isfinite(scale) and scale > 0):
        raise RectonnxError(f"scale must be a positive number, got {scale}")
    _check_regex(include, "--include")
    _check_regex(exclude, "--exclude")
    if input_size is not None:
        camera = camera.resized(int(input_size[1]), int(input_size[0]))
    report = report if report is not None else Report()
    prep = prepare(model, camera.height, camera.width)
    irm, image, shapes = prep.model, prep.image, prep.shapes
    graph = irm.graph
    maps = trace(graph, shapes, image)
    batch_dim = image.shape[0]
    static_batch = isinstance(batch_dim, int)

    taken = {v.name for g in graphs(graph) for n in g for v in n.outputs if v is not None}
    taken |= {v.name for v in graph.inputs}
    taken |= {name for g in graphs(graph) for name in g.initializers}
    cache: dict[ConvGeometry, LayerOffsets] = {}
    values: dict[ConvGeometry, ir.Value] = {}
    batch_value: ir.Value | None = None

    for node in list(ir.traversal.RecursiveGraphIterator(graph)):
        if node.op_type != "Conv" or node.domain not in ("", "ai.onnx") or "conv" not in ops:
            continue
        _explicit_dilated_same(node, shapes)
        x, w = node.inputs[0], node.inputs[1]
        wshape = weight_shape(shapes, w)
        if wshape is None or len(wshape) != 4:
            continue  # 1D / 3D convs are left alone (only 2D images are rectified)
        win = window(node, shapes)
        m = maps.get(x.name)
        entry = LayerReport(node.name, win.kernel, win.stride, win.dilation,
                            (m.y.scale, m.x.scale) if isinstance(m, SpatialMap) else (0, 0),
                            converted=False)
        report.layers.append(entry)
        if win.kernel == (1, 1):
            entry.reason = "1x1"
            continue
        if not _selected(node, include, exclude):
            entry.reason = "not selected"
            continue
        if ir.convenience.get_const_tensor(w) is None or w.name in {v.name for v in
                                                                    graph.inputs}:
            entry.reason = "weight is not a constant"
            warnings.warn(f"Conv '{node.name}': its weight is not a constant, left as a Conv",
                          stacklevel=2)
            continue
        if isinstance(m, Untraced):
            raise RectonnxError(
                f"Conv '{node.name}' reads a tensor whose place in the image is unknown: "
                f"node '{m.node}' ({m.op}): {m.why}. Exclude this Conv with --exclude, or "
                "report the model")
        if isinstance(m, Stopped):
            entry.reason = f"input is no longer an image after node '{m.node}' ({m.op})"
            warnings.warn(f"Conv '{node.name}' left as a Conv: its input comes through node "
                          f"'{m.node}' ({m.op}), after which rectonnx does not follow the "
                          "image", stacklevel=2)
            continue
        if m is None:
            entry.reason = "input does not come from the image"
            continue
        if not isinstance(m, SpatialMap):
            entry.reason = "input is spatially constant"
            continue
        out_hw = spatial_shape(shapes, node.outputs[0])
        if out_hw is None:
            raise RectonnxError(f"Conv '{node.name}': output size could not be inferred")
        if x.dtype not in (ir.DataType.FLOAT, None):
            raise RectonnxError(f"Conv '{node.name}': input type {x.dtype} is not supported "
                                "(float32 only)")
        group = node.attributes.get_int("group", 1)
        if not depthwise and _depthwise(group, wshape):
            entry.reason = "depthwise (kept: depthwise=False)"
            continue
        geom = ConvGeometry(win.kernel, win.stride, win.dilation, win.pads, out_hw, m.y, m.x)
        if geom not in cache:
            cache[geom] = layer_offsets(camera, geom, scale=scale, orientation=orientation)
        lo = cache[geom]
        entry.max_offset = lo.max_abs
        if lo.max_abs < min_offset:
            entry.reason = f"offsets below min_offset ({lo.max_abs:.3g} < {min_offset:g} px)"
            continue
        if geom not in values:
            (kh, kw), (sh, sw), (dh, dw) = win.kernel, win.stride, win.dilation
            oname = unique_name(
                f"rectconv_offsets_k{kh}x{kw}_s{sh}x{sw}_d{dh}x{dw}_{out_hw[0]}x"
                f"{out_hw[1]}", taken)
            values[geom] = offsets_value(graph, lo, oname, taken)
        off = values[geom]
        chw = (lo.coarse.shape[0], *lo.out_size)
        home = node.graph
        if not static_batch:
            if batch_value is None:
                batch_value = batch_of(graph, image, taken)
            off = expand_to_batch(home, node, off, chw, batch_value, taken)
        elif batch_dim != 1:
            off = expand_to_batch(home, node, off, chw, const_i64(
                graph, [batch_dim], taken, "rectconv_batch"), taken)
        if mixable(win, wshape, group, spatial_shape(shapes, x), out_hw):
            replace_conv_mixed(home, node, off, win, wshape, taken)
            entry.formulation = "mix+sample"
        else:
            replace_conv(home, node, off, win)
            entry.formulation = "DeformConv"
        entry.converted = True
        entry.fallback = lo.fallback
        entry.offsets = values[geom].name
        entry.offsets_step = lo.step
        entry.interp_error = lo.interp_error

    # issue 10 hook: pooling / ConvTranspose / nearest Resize (after the Conv loop: the
    # ConvTranspose form contains a 1x1 Conv)
    rewrite_spatial_ops(graph, shapes, maps, camera, ops, report.ops, taken=taken,
                        opset=irm.opset_imports.get("", 19), include=include, exclude=exclude,
                        scale=scale, orientation=orientation)

    settings = {"input_size": [camera.width, camera.height], "include": include,
                "exclude": exclude, "orientation": orientation, "scale": scale,
                "camera_model": camera.model, "ops": list(ops), "min_offset": min_offset,
                "depthwise": depthwise}
    report.settings = settings
    irm.metadata_props["rectonnx.version"] = __version__
    irm.metadata_props["rectonnx.calibration_sha256"] = calibration_hash(camera)
    irm.metadata_props["rectonnx.settings"] = json.dumps(settings, sort_keys=True)
    irm.metadata_props["rectonnx.converted_layers"] = str(len(report.converted))
    irm.metadata_props["rectonnx.converted_ops"] = str(sum(r.converted for r in report.ops))
    return ir.to_proto(irm)
