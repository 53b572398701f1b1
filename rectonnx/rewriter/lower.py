"""Lowering a `Plan` into the graph: the layer's offsets or sampling plan from the geometry,
then its ONNX form from graph/emit.py (Conv) or graph/emit_ops.py (the other kinds).

`Context` holds what every lowering shares: the graph and its trace, the cameras (one, or a
rig's), the settings, the names taken, the offset tensors already stored (equal geometries
share one), the batch size the offsets are expanded to, and a fleet model's offset inputs.

A rig (several cameras, batch element f * N + i seen by camera i) stores one field per
camera where their fields differ (one where they are equal), at a step shared by all; the
other operators' forms run once per camera on the batch's elements of that camera, where
the cameras' sampling differs.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np
import onnx_ir as ir

from ..cameras import Camera
from ..errors import RectonnxError
from ..geometry.forms import KERNEL_FORMULATIONS, LayerShape, choose_form
from ..geometry.im2col import Im2colLayer
from ..geometry.kernels import ConvGeometry, LayerOffsets
from ..geometry.maps import SpatialMap
from ..geometry.sampling import (
    TransposeSampling,
    pool_sampling,
    transpose_form,
    transpose_geometry,
    upsample_offsets,
    upsample_sampling,
)
from ..geometry.tiles import TilePlan
from ..geometry.windows import nearest_upsample, pool_output_size
from ..graph.emit import (
    batch_of,
    const_i64,
    expand_to_batch,
    offsets_value,
    replace_conv,
    replace_conv_mixed,
    resized_offsets,
    rig_repeats,
    tile_to_batch,
    unique_name,
)
from ..graph.emit_im2col import replace_conv_im2col
from ..graph.emit_kernels import (
    KernelOffsets,
    declare_domain,
    kernel_offsets,
    replace_conv_kernel,
)
from ..graph.emit_ops import Builder, emit_transpose, emit_window
from ..graph.emit_tiled import replace_conv_tiled
from ..graph.kernel_ops import DOMAIN, KERNEL_GATHER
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
from ..graph.targets import tile_windows
from ..settings import Settings
from .report import LayerReport, OpReport


@dataclass
class FleetInput:
    """One offsets input of a fleet model: what `rewriter.fleet` needs to compute it for
    another unit's calibration (no graph, no trace)."""

    name: str
    geom: ConvGeometry
    step: int
    cameras: int

    def as_dict(self) -> dict:
        g = self.geom
        return {"input": self.name, "kernel": list(g.kernel), "stride": list(g.stride),
                "dilation": list(g.dilation), "pads": list(g.pads),
                "out_size": list(g.out_size), "map_y": [g.map_y.scale, g.map_y.shift],
                "map_x": [g.map_x.scale, g.map_x.shift], "step": self.step,
                "cameras": self.cameras}


@dataclass
class Context:
    graph: ir.Graph  # the main graph (initializers live here)
    shapes: Shapes
    maps: dict
    cameras: list[Camera]  # as the network sees them: one, or a rig's in batch order
    settings: Settings
    taken: set[str]
    opset: int
    image: ir.Value
    offsets: dict[tuple[ConvGeometry, int], LayerOffsets] = field(default_factory=dict)
    values: dict[ConvGeometry, tuple[ir.Value, int]] = field(default_factory=dict)  # n fields
    stored: dict[ConvGeometry, ir.Value | None] = field(default_factory=dict)  # their fields
    # --kernels: each geometry's offsets as the kernels' ops take them (the stored fields)
    kernel_offsets: dict[ConvGeometry, KernelOffsets] = field(default_factory=dict)
    batch_value: ir.Value | None = None
    repeats: ir.Value | None = None  # a rig's [B / N, 1, 1, 1]
    fleet: list[FleetInput] = field(default_factory=list)
    tiles: dict[tuple, TilePlan] = field(default_factory=dict)  # plans shared by geometry
    tile_plans: dict[str, TilePlan] = field(default_factory=dict)  # each tiled node's
    warnings: list[str] = field(default_factory=list)  # the report's (rewriter/passes.py)
    # the DeformConv (and other) nodes each lowering made, by name -> its report entry
    made: dict[str, LayerReport | OpReport] = field(default_factory=dict)

    @property
    def camera(self) -> Camera:
        return self.cameras[0]

    def layer_offsets(self, geom: ConvGeometry, i: int = 0, step: int | None = None
                      ) -> LayerOffsets:
        """Camera i's offsets of `geom` (at `step` when given), computed once."""
        key = (geom, i) if step is None else (geom, i, step)
        if key not in self.offsets:
            self.offsets[key] = self.settings.layer_offsets(self.cameras[i], geom, step)
        return self.offsets[key]

    def fleet_offsets(self, geom: ConvGeometry) -> list[LayerOffsets]:
        """Every camera's offsets of `geom` at a fleet model's step: the finest any of the
        rewrite's cameras needs, made `fleet_margin` times finer, so that units more
        distorted than these still interpolate within the tolerance."""
        los = [self.layer_offsets(geom, i) for i in range(len(self.cameras))]
        step = max(1, min(lo.step for lo in los) // self.settings.fleet_margin)
        return [lo if lo.step == step else self.layer_offsets(geom, i, step)
                for i, lo in enumerate(los)]


def warn_capped(node: ir.Node, lo: LayerOffsets, ctx: Context, camera: int | None = None
                ) -> None:
    """The warning of a layer whose offsets the size budget (`max_field_bytes`) kept coarser
    than the interpolation tolerance needs (geometry/kernels.py)."""
    if lo.capped:
        whose = "" if camera is None else f" (camera {camera})"
        s = ctx.settings
        ctx.warnings.append(
            f"{node.op_type} '{node.name}'{whose}: offsets stored every {lo.step} output "
            f"pixels, the finest step within the {_mib(s.max_field_bytes)} bound on a "
            "layer's offsets; "
            f"interpolation error {lo.interp_error:.3g} input-feature pixels, above the "
            f"{s.interp_tolerance:g} px tolerance")


def _mib(n: int) -> str:
    return f"{n / 2 ** 20:g} MiB"


def conv_entry(node: ir.Node, shapes: Shapes, maps: dict) -> LayerReport:
    """The report entry of a Conv, before any decision."""
    win = window(node, shapes)
    m = maps.get(node.inputs[0].name)
    return LayerReport(node.name, win.kernel, win.stride, win.dilation,
                       (m.y.scale, m.x.scale) if isinstance(m, SpatialMap) else (0, 0),
                       converted=False)


def op_entry(node: ir.Node, maps: dict) -> OpReport:
    """The report entry of a pooling / ConvTranspose / Resize node, before any decision."""
    x = node.inputs[0]
    m = maps.get(x.name) if x is not None else None
    return OpReport(node.op_type, node.name, (0, 0), (0, 0),
                    (m.y.scale, m.x.scale) if isinstance(m, SpatialMap) else (0, 0), False)


def _fields(los: list[LayerOffsets], fleet: bool) -> list[LayerOffsets]:
    """The fields to store: one per camera, or one for all where the cameras' fields are
    equal (never for a fleet model, whose units' cameras differ)."""
    if not fleet and all(lo.step == los[0].step and np.array_equal(lo.coarse, los[0].coarse)
                         for lo in los[1:]):
        return los[:1]
    return los


def _batched(node: ir.Node, off: ir.Value, n: int, chw: tuple[int, ...], ctx: Context
             ) -> ir.Value:
    """The offsets (n, C, H, W) as the batch of the image needs them."""
    home, batch = node.graph, ctx.image.shape[0]
    if n > 1:  # a rig: one field per camera
        if isinstance(batch, int):
            return off  # the batch is the rig's (run.py)
        if ctx.batch_value is None:
            ctx.batch_value = batch_of(ctx.graph, ctx.image, ctx.taken)
        if ctx.repeats is None:
            ctx.repeats = rig_repeats(ctx.graph, ctx.batch_value, len(ctx.cameras), ctx.taken)
        return tile_to_batch(home, node, off, ctx.repeats, ctx.taken)
    if not isinstance(batch, int):
        if ctx.batch_value is None:
            ctx.batch_value = batch_of(ctx.graph, ctx.image, ctx.taken)
        return expand_to_batch(home, node, off, chw, ctx.batch_value, ctx.taken)
    if batch != 1:
        return expand_to_batch(home, node, off, chw, const_i64(
            ctx.graph, [batch], ctx.taken, "rectconv_batch"), ctx.taken)
    return off


def lower_conv(node: ir.Node, m: SpatialMap, entry: LayerReport, ctx: Context) -> None:
    """Rectify one Conv (DeformConv, mix+sample, tiled or im2col: geometry/forms.py), or
    leave it for --min-offset or where no location rectifies. A tiled (im2col) layer's plan
    goes into `ctx.tile_plans` under its name."""
    s, shapes = ctx.settings, ctx.shapes
    win = window(node, shapes)
    out_hw = spatial_shape(shapes, node.outputs[0])
    geom = ConvGeometry(win.kernel, win.stride, win.dilation, win.pads, out_hw, m.y, m.x)
    # a rig: each camera's own field (element i is its single-camera rewrite); a fleet
    # model's inputs: one step for all, fixed by the model's input shapes
    los = ctx.fleet_offsets(geom) if s.offsets_input else \
        [ctx.layer_offsets(geom, i) for i in range(len(ctx.cameras))]
    entry.max_offset = max(x.max_abs for x in los)
    if entry.max_offset < s.min_offset:
        entry.reason = f"offsets below min_offset ({entry.max_offset:.3g} < {s.min_offset:g} px)"
        entry.deselected = True
        return
    if not any(x.rectifies for x in los):  # nothing to rectify: the Conv as it was
        entry.reason = "no rectified location (every kernel kept its regular shape)"
        return
    for i, x in enumerate(los):
        warn_capped(node, x, ctx, i if len(los) > 1 else None)
    choice = _conv_form(node, win, geom, los[0], entry, ctx)
    entry.converted = True
    entry.fallback = max(x.fallback for x in los)
    entry.offsets_step = min(x.step for x in los)
    entry.interp_error = max(x.interp_error for x in los)
    if choice.formulation == "tiled":
        _lower_tiled(node, win, choice.plan, entry, ctx)
    else:
        _lower_exact(node, win, geom, los, choice.formulation, entry, ctx)


def _conv_form(node: ir.Node, win, geom: ConvGeometry, lo: LayerOffsets, entry: LayerReport,
               ctx: Context):
    """The layer's form under the `form` setting (geometry.forms.choose_form); a rig or a
    fleet model takes the exact forms only (the tiled form bakes one camera in)."""
    s, shapes = ctx.settings, ctx.shapes
    wshape = weight_shape(shapes, node.inputs[1])
    group = node.attributes.get_int("group", 1)
    shape = LayerShape(int(wshape[1]) * group, int(wshape[0]), group, win.kernel, win.stride,
                       win.dilation, spatial_shape(shapes, node.inputs[0]), geom.out_size)
    form = s.form
    if len(ctx.cameras) > 1 or s.offsets_input:
        if form == "tiled":
            raise RectonnxError(
                "--form tiled bakes one camera's offsets into its kernels, so it cannot serve "
                + ("a rig" if len(ctx.cameras) > 1 else "--offsets-input") +
                "; use --form exact (or auto, which keeps the exact forms there)")
        form = "exact"
    choice = choose_form(replace(s.form_rule(), form=form), shape, lo, ctx.tiles, geom,
                         node.name)
    entry.formulation, entry.form_reason = choice.formulation, choice.reason
    if form != s.form:
        entry.form_reason += " (a rig or fleet model: exact forms only)"
    return choice


def _lower_tiled(node: ir.Node, win, plan: TilePlan, entry: LayerReport, ctx: Context) -> None:
    """The tiled form (graph/emit_tiled.py): ordinary grouped Convs, no DeformConv."""
    wshape = weight_shape(ctx.shapes, node.inputs[1])
    in_hw = spatial_shape(ctx.shapes, node.inputs[0])
    replace_conv_tiled(ctx.graph, node, plan, win, wshape, in_hw, ctx.taken,
                       tile_windows(ctx.settings.target))
    entry.tile, entry.tiles = list(plan.tile), plan.tiles
    entry.tile_deviation, entry.tile_p99 = plan.max_deviation, plan.p99_deviation
    entry.tile_capped = plan.capped
    ctx.tile_plans[node.name] = plan


def _lower_exact(node: ir.Node, win, geom: ConvGeometry, los: list[LayerOffsets],
                 formulation: str, entry: LayerReport, ctx: Context) -> None:
    """DeformConv or mix+sample (graph/emit.py), or im2col (graph/emit_im2col.py: exact,
    no DeformConv), reading the layer's offsets: stored once per geometry (one field, or
    one per camera of a rig), batched as the image is; or with --kernels one of the
    kernels' forms (`_lower_kernel`)."""
    if formulation in KERNEL_FORMULATIONS:
        _lower_kernel(node, win, geom, los, formulation, entry, ctx)
        return
    s, lo = ctx.settings, los[0]
    if geom not in ctx.values and geom in ctx.kernel_offsets:  # stored by a kernel layer
        ko = ctx.kernel_offsets[geom]
        value = ko.value if not ko.upsample else resized_offsets(
            ctx.graph, ko.value, lo.out_size, ko.name, ctx.taken)
        ctx.values[geom], ctx.stored[geom] = (value, ko.cameras), ko.value
    if geom not in ctx.values:
        oname = _offsets_name(win, geom, ctx)
        kept = _fields(los, s.offsets_input)
        value, stored = offsets_value(ctx.graph, [k.coarse for k in kept],
                                      [k.step for k in kept], lo.out_size, oname, ctx.taken,
                                      s.offsets_input)
        ctx.values[geom] = value, len(kept)
        ctx.stored[geom] = stored
        if s.offsets_input:
            ctx.fleet.append(FleetInput(stored.name, geom, lo.step, len(kept)))
    off, n = ctx.values[geom]
    if formulation == "im2col":  # exact, no DeformConv (geometry/im2col.py)
        replace_conv_im2col(node.graph, node, off, win, weight_shape(ctx.shapes, node.inputs[1]),
                            spatial_shape(ctx.shapes, node.inputs[0]), geom.out_size,
                            ctx.taken)
        entry.offsets, entry.cameras = off.name, n
        ctx.tile_plans[node.name] = Im2colLayer(lo)
        return
    off = _batched(node, off, n, (lo.coarse.shape[0], *lo.out_size), ctx)
    if formulation == "mix+sample":
        replace_conv_mixed(node.graph, node, off, win, weight_shape(ctx.shapes, node.inputs[1]),
                           ctx.taken)
    else:
        replace_conv(node.graph, node, off, win)
    ctx.made[node.name] = entry  # its DeformConv keeps the Conv's name
    entry.offsets = ctx.values[geom][0].name
    entry.cameras = n


def _offsets_name(win, geom: ConvGeometry, ctx: Context) -> str:
    (kh, kw), (sh, sw), (dh, dw) = win.kernel, win.stride, win.dilation
    ho, wo = geom.out_size
    return unique_name(f"rectconv_offsets_k{kh}x{kw}_s{sh}x{sw}_d{dh}x{dw}_{ho}x{wo}", ctx.taken)


def _lower_kernel(node: ir.Node, win, geom: ConvGeometry, los: list[LayerOffsets],
                  formulation: str, entry: LayerReport, ctx: Context) -> None:
    """--kernels: RectConv (fused) or RectSample + 1x1 Conv (sampled), graph/emit_kernels.py.
    They take the stored fields as they are (the kernel upsamples a coarse one) and any
    batch (element b is camera b % cameras), so nothing is expanded or tiled; a geometry
    that a standard form stored first is shared (its stored field)."""
    s, lo = ctx.settings, los[0]
    if geom not in ctx.kernel_offsets:
        if geom in ctx.values:  # stored by a standard layer: its field (or dense value)
            value, n = ctx.values[geom]
            stored = ctx.stored.get(geom)
            ko = KernelOffsets(value, False, n) if stored is None or stored is value else \
                KernelOffsets(stored, True, n)
        else:
            kept = _fields(los, s.offsets_input)
            ko = kernel_offsets(ctx.graph, [k.coarse for k in kept], [k.step for k in kept],
                                lo.out_size, _offsets_name(win, geom, ctx), ctx.taken,
                                s.offsets_input)
            if s.offsets_input:
                ctx.fleet.append(FleetInput(ko.value.name, geom, lo.step, ko.cameras))
        ctx.kernel_offsets[geom] = ko
    ko = ctx.kernel_offsets[geom]
    declare_domain(ctx.graph)
    form = {"RectConv": "fused", "RectSample+Conv": "sampled", "mix+RectSum": "mixed"}[
        formulation]
    openvino = s.target == "openvino"  # a MatMul (emit_kernels._matmul), channels-last
    replace_conv_kernel(node.graph, node, ko, win, weight_shape(ctx.shapes, node.inputs[1]),
                        ctx.taken, form, geom.out_size if openvino else None, openvino)
    ctx.made[node.name] = entry
    entry.offsets = ko.value.name
    entry.cameras = ko.cameras


def lower_op(node: ir.Node, kind: str, m: SpatialMap, rec: OpReport, ctx: Context) -> None:
    """Rectify one pooling / ConvTranspose / Resize node, or record why its own conditions
    keep it (a skip of the kind, e.g. a Resize that is not a nearest integer upsample)."""
    home = node.graph
    b = Builder(ctx.graph, ctx.taken, f"rect_{node.name}")
    lower = {"pool": _pool, "convtranspose": _conv_transpose, "resize": _resize}[kind]
    try:
        if len(ctx.cameras) == 1:
            out, note, _ = lower(b, node, node.inputs[0], m, rec, ctx, 0)
        else:
            out, note = _per_camera(b, lower, node, m, rec, ctx)
    except RectonnxError as e:
        out, note = None, str(e)
    if out is None:
        rec.reason = note
        return
    if ctx.settings.offsets_input:
        raise RectonnxError(
            f"--offsets-input feeds the Conv offsets only, and {node.op_type} '{node.name}' "
            "would be rectified too, whose form keeps camera-dependent index tables in the "
            "graph: pass --ops conv (the other operators then stay as they are)")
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
    for made in b.nodes:
        ctx.made[made.name] = rec
    if any(made.domain == DOMAIN for made in b.nodes):
        declare_domain(ctx.graph)


def _per_camera(b: Builder, lower, node: ir.Node, m: SpatialMap, rec: OpReport,
                ctx: Context) -> tuple[ir.Value | None, str]:
    """A rig's form of one node: the single form where every camera samples alike, else
    each camera's form on its elements of the batch (frames x cameras), put back in order."""
    n = len(ctx.cameras)
    sigs, worst = [], 0.0
    for i in range(n):  # each camera's plan, emitted into a scratch graph to compare
        scratch = Builder(ir.Graph([], [], nodes=[]), set(ctx.taken), "scratch")
        out, note, sig = lower(scratch, node, node.inputs[0], m, rec, ctx, i)
        for made in scratch.nodes:  # let go of the graph's values the scratch nodes read
            for k in range(len(made.inputs)):
                made.replace_input_with(k, None)
        if out is None:
            return None, note
        sigs.append(sig)
        worst = max(worst, rec.max_offset)
    if all(np.array_equal(sigs[0], g) for g in sigs[1:]):
        out, note, _ = lower(b, node, node.inputs[0], m, rec, ctx, 0)
        return out, note
    x, y = node.inputs[0], node.outputs[0]
    xs, ys = ctx.shapes.get(x.name), ctx.shapes.get(y.name)
    if not (xs and ys and len(xs) == 4 and len(ys) == 4
            and all(isinstance(d, int) for d in (*xs[1:], *ys[1:]))):
        raise RectonnxError("a rig needs the static channel count and size of its input "
                            "and output")
    r = b.op("Reshape", [x, b.i64([-1, n, *xs[1:]], "rig_shape")], what="rig_frames")
    outs = []
    for i in range(n):
        xi = b.op("Slice", [r, b.i64([i], f"camera{i}_start"), b.i64([i + 1], f"camera{i}_end"),
                            b.i64([1], f"camera{i}_axes")], what=f"camera{i}_slice")
        xi = b.op("Squeeze", [xi, b.i64([1], f"camera{i}_axes")], what=f"camera{i}_in")
        bi = Builder(ctx.graph, ctx.taken, f"rect_{node.name}/camera{i}")
        yi, note, _ = lower(bi, node, xi, m, rec, ctx, i)
        b.nodes += bi.nodes
        outs.append(b.op("Unsqueeze", [yi, b.i64([1], f"camera{i}_axis")],
                         what=f"camera{i}_out"))
    cat = b.op("Concat", outs, {"axis": 1}, what="rig_cameras")
    rec.max_offset = worst
    return b.op("Reshape", [cat, b.i64([-1, *ys[1:]], "rig_batch")], what="out"), \
        f"{note}, per camera"


def _ops_form(ctx: Context, kind: str = "") -> str:
    """The formulation of a rectified pooling / Resize: the ops_formulation setting, or with
    --kernels the kernels' RectGather (one node for the gather, its multiply and its sum),
    except for a max pooling, whose max over the gathered taps is no faster than the
    standard form's (python -m tools.bench.layers --only spatial: 6.7x / 3.3x its MaxPool
    against 6.2x / 2.7x for the deformconv form, contended)."""
    if ctx.settings.kernels and kind != "max":
        return KERNEL_GATHER
    return ctx.settings.ops_formulation


def _channels(shapes: Shapes, node: ir.Node) -> int | None:
    s = shapes.get(node.inputs[0].name)
    return int(s[1]) if s is not None and len(s) == 4 and isinstance(s[1], int) else None


def _pool(b: Builder, node: ir.Node, x: ir.Value, m: SpatialMap, rec: OpReport, ctx: Context,
          i: int):
    if len(node.outputs) > 1 and node.outputs[1] is not None and node.outputs[1].uses():
        return None, "Indices output used", None
    shapes = ctx.shapes
    win = window(node, shapes)
    rec.kernel, rec.stride = win.kernel, win.stride
    in_hw = spatial_shape(shapes, node.inputs[0])
    ceil = bool(attr_int(node, "ceil_mode", 0))
    out_hw = tuple(pool_output_size(in_hw[a], win.kernel[a], win.stride[a], win.pads[a],
                                    win.pads[a + 2], win.dilation[a], ceil) for a in range(2))
    geom = ConvGeometry(win.kernel, win.stride, win.dilation, win.pads, out_hw, m.y, m.x)
    lo = ctx.layer_offsets(geom, i)
    warn_capped(node, lo, ctx)
    kind = "max" if node.op_type == "MaxPool" else "avg"
    ws = pool_sampling(kind, lo.dense(), win.kernel, win.stride, win.dilation, win.pads, in_hw,
                       out_hw, bool(attr_int(node, "count_include_pad", 0)),
                       ctx.settings.pool_sampling)
    form = _ops_form(ctx, kind)
    y, fan = emit_window(b, x, ws, form, ctx.opset, _channels(shapes, node))
    rec.max_offset, rec.fallback, rec.fan_in = lo.max_abs, lo.fallback + ws.fallback, fan
    return y, f"Rect{node.op_type} ({form})", lo.coarse


def _conv_transpose(b: Builder, node: ir.Node, x: ir.Value, m: SpatialMap, rec: OpReport,
                    ctx: Context, i: int):
    shapes = ctx.shapes
    weight = ir.convenience.get_const_tensor(node.inputs[1]).numpy()
    tw = transpose_window(node, shapes)
    rec.kernel, rec.stride = tw.kernel, tw.stride
    mo = ctx.maps.get(node.outputs[0].name)
    in_hw, out_hw = spatial_shape(shapes, node.inputs[0]), spatial_shape(shapes, node.outputs[0])
    if not isinstance(mo, SpatialMap):
        return None, "output place unknown", None
    form = transpose_form(ctx.settings.transpose_form, tw.kernel, tw.stride, tw.dilation)
    geom = transpose_geometry(form, tw.kernel, tw.stride, tw.dilation, tw.pads, in_hw, out_hw,
                              mo)
    lo = ctx.layer_offsets(geom, i)
    warn_capped(node, lo, ctx)
    ts = TransposeSampling(lo.dense(), tw.kernel, tw.stride, tw.dilation, tw.pads, in_hw,
                           out_hw, form)
    bias = node.inputs[2] if len(node.inputs) > 2 else None
    layout = KERNEL_GATHER if ctx.settings.kernels else \
        "gather_nchw" if ctx.settings.ops_formulation == "gather_nchw" else "gather"
    y, fan = emit_transpose(b, x, weight.astype(np.float32), bias,
                            attr_int(node, "group", 1), ts, layout)
    rec.max_offset, rec.fallback, rec.fan_in = lo.max_abs, lo.fallback, fan
    return y, f"RectConvTranspose ({ts.form}: Conv 1x1 + {layout})", lo.coarse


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


def _resize(b: Builder, node: ir.Node, x: ir.Value, m: SpatialMap, rec: OpReport,
            ctx: Context, i: int):
    shapes = ctx.shapes
    plan = resize_plan(node, shapes)
    if isinstance(plan, str):
        return None, plan, None
    factors, sources, axis_maps = plan
    rec.kernel, rec.stride = factors, (1, 1)
    mo = ctx.maps.get(node.outputs[0].name)
    if not isinstance(mo, SpatialMap):
        return None, "output place unknown", None
    anchor = ctx.settings.upsample_anchor
    lo = upsample_offsets(ctx.cameras[i], mo, factors, sources, axis_maps, ctx.settings.scale,
                          ctx.settings.orientation, anchor)
    ws = upsample_sampling(lo.read, factors, sources, axis_maps,
                           spatial_shape(shapes, node.inputs[0]), anchor)
    form = _ops_form(ctx)
    y, fan = emit_window(b, x, ws, form, ctx.opset, _channels(shapes, node))
    rec.max_offset, rec.fallback, rec.fan_in = lo.max_abs, lo.fallback, fan
    return y, f"RectResize ({form})", lo.read
