"""Lowering a `Plan` into the graph: the layer's offsets or sampling plan from the geometry,
then its ONNX form from graph/emit.py (Conv) or graph/emit_ops.py (the other kinds).

`Context` holds what every lowering shares: the graph and its trace, the camera, the
settings, the names taken, the offset tensors already stored (equal geometries share one),
and the batch size the offsets are expanded to.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass, field

import numpy as np
import onnx_ir as ir

from ..cameras import Camera
from ..errors import RectonnxError
from ..geometry.forms import LayerShape, choose_form
from ..geometry.kernels import (
    INTERP_TOLERANCE,
    MAX_FIELD_BYTES,
    ConvGeometry,
    LayerOffsets,
    layer_offsets,
)
from ..geometry.maps import SpatialMap
from ..geometry.sampling import (
    TransposeSampling,
    pool_sampling,
    transpose_form,
    transpose_geometry,
    upsample_offsets,
    upsample_sampling,
)
from ..geometry.tiles import MAX_TILED_BYTES, TilePlan
from ..geometry.windows import nearest_upsample, pool_output_size
from ..graph.emit import (
    batch_of,
    const_i64,
    expand_to_batch,
    offsets_value,
    replace_conv,
    replace_conv_mixed,
    unique_name,
)
from ..graph.emit_ops import Builder, emit_transpose, emit_window
from ..graph.emit_tiled import replace_conv_tiled
from ..graph.nodes import (
    Shapes,
    attr_int,
    resize_attributes,
    spatial_scales,
    spatial_shape,
    transpose_window,
    weight_shape,
    window,
)
from ..settings import Settings
from .report import LayerReport, OpReport


@dataclass
class Context:
    graph: ir.Graph  # the main graph (initializers live here)
    shapes: Shapes
    maps: dict
    camera: Camera  # as the network sees it
    settings: Settings
    taken: set[str]
    opset: int
    image: ir.Value
    offsets: dict[ConvGeometry, LayerOffsets] = field(default_factory=dict)
    values: dict[ConvGeometry, ir.Value] = field(default_factory=dict)
    batch_value: ir.Value | None = None
    tiles: dict[tuple, TilePlan] = field(default_factory=dict)

    def layer_offsets(self, geom: ConvGeometry) -> LayerOffsets:
        if geom not in self.offsets:
            self.offsets[geom] = layer_offsets(self.camera, geom, scale=self.settings.scale,
                                               orientation=self.settings.orientation)
        return self.offsets[geom]


def warn_capped(node: ir.Node, lo: LayerOffsets) -> None:
    """The warning of a layer whose offsets the size budget kept coarser than the
    interpolation tolerance needs (geometry/kernels.py, `MAX_FIELD_BYTES`)."""
    if lo.capped:
        warnings.warn(
            f"{node.op_type} '{node.name}': offsets stored every {lo.step} output pixels, the "
            f"finest step within the {MAX_FIELD_BYTES >> 20} MiB bound on a layer's offsets; "
            f"interpolation error {lo.interp_error:.3g} input-feature pixels, above the "
            f"{INTERP_TOLERANCE:g} px tolerance", stacklevel=3)


def explicit_dilated_same(node: ir.Node, shapes: Shapes) -> None:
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


def conv_entry(node: ir.Node, ctx: Context) -> LayerReport:
    """The report entry of a Conv, before any decision."""
    win = window(node, ctx.shapes)
    m = ctx.maps.get(node.inputs[0].name)
    return LayerReport(node.name, win.kernel, win.stride, win.dilation,
                       (m.y.scale, m.x.scale) if isinstance(m, SpatialMap) else (0, 0),
                       converted=False)


def op_entry(node: ir.Node, ctx: Context) -> OpReport:
    """The report entry of a pooling / ConvTranspose / Resize node, before any decision."""
    x = node.inputs[0]
    m = ctx.maps.get(x.name) if x is not None else None
    return OpReport(node.op_type, node.name, (0, 0), (0, 0),
                    (m.y.scale, m.x.scale) if isinstance(m, SpatialMap) else (0, 0), False)


def lower_conv(node: ir.Node, m: SpatialMap, entry: LayerReport, ctx: Context,
               plans: dict | None = None) -> None:
    """Rectify one Conv (DeformConv, mix+sample or tiled: geometry/forms.py), or leave it
    for --min-offset. A tiled layer's plan goes into `plans` under the node's name."""
    s, shapes = ctx.settings, ctx.shapes
    win = window(node, shapes)
    out_hw = spatial_shape(shapes, node.outputs[0])
    geom = ConvGeometry(win.kernel, win.stride, win.dilation, win.pads, out_hw, m.y, m.x)
    lo = ctx.layer_offsets(geom)
    entry.max_offset = lo.max_abs
    if lo.max_abs < s.min_offset:
        entry.reason = f"offsets below min_offset ({lo.max_abs:.3g} < {s.min_offset:g} px)"
        return
    warn_capped(node, lo)
    wshape = weight_shape(shapes, node.inputs[1])
    group = node.attributes.get_int("group", 1)
    in_hw = spatial_shape(shapes, node.inputs[0])
    shape = LayerShape(int(wshape[1]) * group, int(wshape[0]), group, win.kernel, win.stride,
                       win.dilation, in_hw, out_hw)
    choice = choose_form(s.form, s.tile_tolerance, s.mixed_max_ratio, s.mixed_max_bytes,
                         shape, lo.dense, ctx.tiles, geom)
    entry.converted = True
    entry.fallback = lo.fallback
    entry.offsets_step = lo.step
    entry.interp_error = lo.interp_error
    entry.formulation, entry.form_reason = choice.formulation, choice.reason
    if choice.formulation == "tiled":
        plan = choice.plan
        replace_conv_tiled(ctx.graph, node, plan, win, wshape, in_hw, ctx.taken)
        entry.tile, entry.tiles = list(plan.tile), plan.tiles
        entry.tile_deviation, entry.tile_p99 = plan.max_deviation, plan.p99_deviation
        entry.tile_capped = plan.capped
        warn_tiles_capped(node, plan, s.tile_tolerance)
        if plans is not None:
            plans[node.name] = plan
        return
    if geom not in ctx.values:
        (kh, kw), (sh, sw), (dh, dw) = win.kernel, win.stride, win.dilation
        oname = unique_name(
            f"rectconv_offsets_k{kh}x{kw}_s{sh}x{sw}_d{dh}x{dw}_{out_hw[0]}x"
            f"{out_hw[1]}", ctx.taken)
        ctx.values[geom] = offsets_value(ctx.graph, lo, oname, ctx.taken)
    off = ctx.values[geom]
    chw = (lo.coarse.shape[0], *lo.out_size)
    home = node.graph
    batch = ctx.image.shape[0]
    if not isinstance(batch, int):
        if ctx.batch_value is None:
            ctx.batch_value = batch_of(ctx.graph, ctx.image, ctx.taken)
        off = expand_to_batch(home, node, off, chw, ctx.batch_value, ctx.taken)
    elif batch != 1:
        off = expand_to_batch(home, node, off, chw, const_i64(
            ctx.graph, [batch], ctx.taken, "rectconv_batch"), ctx.taken)
    if choice.formulation == "mix+sample":
        replace_conv_mixed(home, node, off, win, wshape, ctx.taken)
    else:
        replace_conv(home, node, off, win)
    entry.offsets = ctx.values[geom].name


def warn_tiles_capped(node: ir.Node, plan: TilePlan, tolerance: float) -> None:
    """The warning of a tiled layer whose kernels' size bound kept its tiles larger than
    the tile tolerance needs (geometry/tiles.py, `MAX_TILED_BYTES`)."""
    if plan.capped:
        warnings.warn(
            f"{node.op_type} '{node.name}': tiles of {plan.tile[0]}x{plan.tile[1]} output "
            f"pixels, the finest within the {MAX_TILED_BYTES >> 20} MiB bound on a layer's "
            f"tiled kernels; offset deviation {plan.max_deviation:.3g} input-feature pixels, "
            f"above the tile tolerance {tolerance:g} px", stacklevel=3)


def lower_op(node: ir.Node, kind: str, m: SpatialMap, rec: OpReport, ctx: Context) -> None:
    """Rectify one pooling / ConvTranspose / Resize node, or record why its own conditions
    keep it (a skip of the kind, e.g. a Resize that is not a nearest integer upsample)."""
    home = node.graph
    b = Builder(ctx.graph, ctx.taken, f"rect_{node.name}")
    lower = {"pool": _pool, "convtranspose": _conv_transpose, "resize": _resize}[kind]
    try:
        out, note = lower(b, node, m, rec, ctx)
    except RectonnxError as e:
        out, note = None, str(e)
    if out is None:
        rec.reason = note
        return
    old = node.outputs[0]
    inputs = [v for v in node.inputs if v is not None]
    ir.convenience.replace_nodes_and_values(home, node, [node], b.nodes, [old], [out])
    for v in inputs:  # e.g. the ConvTranspose weight, now folded into the 1x1 Conv
        owner = v.graph
        if v.is_initializer() and not v.uses() and owner is not None \
                and v not in owner.inputs:
            owner.initializers.pop(v.name, None)
    rec.converted = True
    rec.formulation = note


def _channels(shapes: Shapes, node: ir.Node) -> int | None:
    s = shapes.get(node.inputs[0].name)
    return int(s[1]) if s is not None and len(s) == 4 and isinstance(s[1], int) else None


def _pool(b: Builder, node: ir.Node, m: SpatialMap, rec: OpReport, ctx: Context):
    if len(node.outputs) > 1 and node.outputs[1] is not None and node.outputs[1].uses():
        return None, "Indices output used"
    shapes = ctx.shapes
    win = window(node, shapes)
    rec.kernel, rec.stride = win.kernel, win.stride
    in_hw = spatial_shape(shapes, node.inputs[0])
    ceil = bool(attr_int(node, "ceil_mode", 0))
    out_hw = tuple(pool_output_size(in_hw[a], win.kernel[a], win.stride[a], win.pads[a],
                                    win.pads[a + 2], win.dilation[a], ceil) for a in range(2))
    geom = ConvGeometry(win.kernel, win.stride, win.dilation, win.pads, out_hw, m.y, m.x)
    lo = ctx.layer_offsets(geom)
    warn_capped(node, lo)
    kind = "max" if node.op_type == "MaxPool" else "avg"
    ws = pool_sampling(kind, lo.dense(), win.kernel, win.stride, win.dilation, win.pads, in_hw,
                       out_hw, bool(attr_int(node, "count_include_pad", 0)),
                       ctx.settings.pool_sampling)
    form = ctx.settings.ops_formulation
    y, fan = emit_window(b, node.inputs[0], ws, form, ctx.opset, _channels(shapes, node))
    rec.max_offset, rec.fallback, rec.fan_in = lo.max_abs, lo.fallback + ws.fallback, fan
    return y, f"Rect{node.op_type} ({form})"


def _conv_transpose(b: Builder, node: ir.Node, m: SpatialMap, rec: OpReport, ctx: Context):
    shapes = ctx.shapes
    weight = ir.convenience.get_const_tensor(node.inputs[1]).numpy()
    tw = transpose_window(node, shapes)
    rec.kernel, rec.stride = tw.kernel, tw.stride
    mo = ctx.maps.get(node.outputs[0].name)
    in_hw, out_hw = spatial_shape(shapes, node.inputs[0]), spatial_shape(shapes, node.outputs[0])
    if not isinstance(mo, SpatialMap):
        return None, "output place unknown"
    form = transpose_form(ctx.settings.transpose_form, tw.kernel, tw.stride, tw.dilation)
    geom = transpose_geometry(form, tw.kernel, tw.stride, tw.dilation, tw.pads, in_hw, out_hw,
                              mo)
    lo = ctx.layer_offsets(geom)
    warn_capped(node, lo)
    ts = TransposeSampling(lo.dense(), tw.kernel, tw.stride, tw.dilation, tw.pads, in_hw,
                           out_hw, form)
    bias = node.inputs[2] if len(node.inputs) > 2 else None
    layout = "gather_nchw" if ctx.settings.ops_formulation == "gather_nchw" else "gather"
    y, fan = emit_transpose(b, node.inputs[0], weight.astype(np.float32), bias,
                            attr_int(node, "group", 1), ts, layout)
    rec.max_offset, rec.fallback, rec.fan_in = lo.max_abs, lo.fallback, fan
    return y, f"RectConvTranspose ({ts.form}: Conv 1x1 + {layout})"


def resize_plan(node: ir.Node, shapes: Shapes):
    """(factors, sources, maps) of a nearest Resize with integer upsampling factors, or a
    reason string why it is not converted."""
    hw_in, hw_out = spatial_shape(shapes, node.inputs[0]), spatial_shape(shapes, node.outputs[0])
    ra = resize_attributes(node)
    if ra.has_axes or ra.keep_aspect_ratio_policy != "stretch":
        return "axes / keep_aspect_ratio_policy"
    if ra.mode != "nearest":
        return f"mode {ra.mode}: samples each output's own position already"
    scales = spatial_scales(ra, hw_in, hw_out) if ra.scales is not None else None
    return nearest_upsample(ra.ctm, ra.nearest_mode, hw_in, hw_out, scales)


def _resize(b: Builder, node: ir.Node, m: SpatialMap, rec: OpReport, ctx: Context):
    shapes = ctx.shapes
    plan = resize_plan(node, shapes)
    if isinstance(plan, str):
        return None, plan
    factors, sources, axis_maps = plan
    rec.kernel, rec.stride = factors, (1, 1)
    mo = ctx.maps.get(node.outputs[0].name)
    if not isinstance(mo, SpatialMap):
        return None, "output place unknown"
    anchor = ctx.settings.upsample_anchor
    lo = upsample_offsets(ctx.camera, mo, factors, sources, axis_maps, ctx.settings.scale,
                          ctx.settings.orientation, anchor)
    warn_capped(node, lo)
    ws = upsample_sampling(lo.dense(), factors, sources, axis_maps,
                           spatial_shape(shapes, node.inputs[0]), anchor)
    form = ctx.settings.ops_formulation
    y, fan = emit_window(b, node.inputs[0], ws, form, ctx.opset, _channels(shapes, node))
    rec.max_offset, rec.fallback, rec.fan_in = lo.max_abs, lo.fallback, fan
    return y, f"RectResize ({form})"
