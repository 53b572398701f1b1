"""Emitting a rectified convolution as the native kernels' ops (domain "ai.rectonnx",
graph/kernel_ops.py; the kernels are native/, docs/kernels.md). Two forms:

- "fused" (`replace_conv_fused`): one RectConv node with the Conv's weight, bias and
  attributes: sampling and weighting in one pass, for depthwise layers (whose per-group
  GEMMs are tiny, where onnxruntime's DeformConv spends its time) and, where the cost model
  says so, stems and narrow dense layers (geometry.forms.kernel_candidates); it computes any
  grouped Conv, but `default_form` keeps the non-depthwise ones sampled.
- "sampled" (`replace_conv_sampled`): RectSample (a deformed im2col, (N, C * K, Ho, Wo),
  channel c * K + t) and a 1x1 Conv whose weight is the Conv's reshaped in-graph to
  (O, C / group * K, 1, 1) (folded when the session is created: the file does not grow), so
  dense layers and stems keep the runtime's own GEMM; for OpenVINO (group 1) a MatMul of
  the weight reshaped to (O, C * K) instead, which it runs without reordering the taps.

The offsets go to the op as stored: the coarse field (cameras, 2K, hc, wc) with
`upsample_offsets=1` (the kernel upsamples it, linear align_corners, when it builds its
sampling plan), or a dense field; never a Resize, Expand or Tile in the graph: the op takes a
dynamic batch by itself and gives batch element b camera b % cameras (the rig convention of
graph/emit.py). A rig whose cameras' fields differ in step has no common coarse grid, so its
fields are upsampled and concatenated in-graph as graph/emit.py does (constants, folded by
onnxruntime before the kernel is made). `kernel_offsets` writes the offsets;
`replace_conv_kernel` either form; `declare_domain` the model's opset import.

For OpenVINO (`channels_last`) the fused and mixed forms' kernel takes and gives
channels-last tensors (attribute channels_last=1), between a Transpose to NHWC and one back
to NCHW: OpenVINO's CPU plugin keeps its tensors channels-last and hands a custom op plain
NCHW ones, so without them it reorders each kernel's input and output (and the kernel
copies them into its own channels-last layout); with them it folds both Transposes into
its layout and the kernel reads its input as it is (measured on PP-OCRv4, docs/kernels.md).

A third form, "mixed" (`replace_conv_mixed_sum`), is mix+sample (graph/emit.py) with the
kernels' sampling: a 1x1 Conv mixes the C inputs into T * O channels (tap t's O outputs,
its weight the Conv's reordered in-graph), then RectSum samples each tap's block at that
tap and sums them (plus the bias): the fewest samples where O is well below C.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import onnx_ir as ir

from .emit import const_i64, offsets_value, unique_name
from .kernel_ops import DOMAIN, DOMAIN_VERSION, RECT_CONV, RECT_SAMPLE, RECT_SUM
from .nodes import Window

FORMS = ("fused", "sampled", "mixed")


@dataclass(frozen=True)
class KernelOffsets:
    """A layer's offsets as the kernels take them."""

    value: ir.Value  # (cameras, 2 * kh * kw, h, w)
    upsample: bool  # h, w is a coarse grid (align_corners) of the output, not its size
    cameras: int
    name: str = ""  # the name the offsets at the output's size take (`resized_offsets`)


def declare_domain(model: ir.Model | ir.Graph) -> None:
    """Import the kernels' domain (once) so that the model's ops resolve (a model's opset
    imports are its main graph's)."""
    model.opset_imports[DOMAIN] = DOMAIN_VERSION


def kernel_offsets(graph: ir.Graph, fields: list[np.ndarray], steps: list[int],
                   out_size: tuple[int, int], name: str, taken: set[str],
                   as_input: bool = False) -> KernelOffsets:
    """One layer geometry's offsets for the kernels, from its stored fields (C, hc, wc), one
    per camera, each at its step (1: dense): stacked as one (n, C, hc, wc) initializer (a
    model input with `as_input`: a fleet model; the kernel then rebuilds its plan when the
    fed offsets change) when they share a step, else dense (module docstring)."""
    fields = [np.ascontiguousarray(f, dtype=np.float32) for f in fields]
    n = len(fields)
    if all(f.shape == fields[0].shape for f in fields) and len(set(steps)) == 1:
        data = np.stack(fields)
        dense = data.shape[2:] == tuple(out_size)
        vname = name if dense else unique_name(f"{name}_coarse", taken)
        if as_input:
            value = ir.Value(name=vname, shape=ir.Shape(data.shape),
                             type=ir.TensorType(ir.DataType.FLOAT))
            graph.inputs.append(value)
        else:
            value = ir.Value(name=vname, const_value=ir.tensor(data, name=vname))
            graph.register_initializer(value)
        return KernelOffsets(value, not dense, n, name)
    value, _ = offsets_value(graph, fields, steps, out_size, name, taken, as_input)
    return KernelOffsets(value, False, n, name)


def _window_attrs(win: Window, offsets: KernelOffsets) -> dict:
    return {"kernel_shape": list(win.kernel), "strides": list(win.stride),
            "dilations": list(win.dilation), "pads": list(win.pads), "offset_group": 1,
            "upsample_offsets": int(offsets.upsample)}


NHWC, NCHW = [0, 2, 3, 1], [0, 3, 1, 2]  # the Transposes around a channels-last kernel


def _transpose(v: ir.Value, perm: list[int], base: str, what: str, taken: set[str]) -> ir.Node:
    n = ir.node("Transpose", [v], {"perm": perm}, name=unique_name(f"{base}/{what}", taken))
    n.outputs[0].name = unique_name(f"{base}_{what}", taken)
    return n


def _swap(graph: ir.Graph, conv: ir.Node, before: list[ir.Node], kernel: ir.Node,
          channels_last: bool, taken: set[str]) -> None:
    """Put `before` and `kernel` where `conv` was; with `channels_last` the kernel's input
    (its first) comes through a Transpose to NHWC and its output goes back to NCHW through
    another (module docstring)."""
    made = [*before, kernel]
    y = kernel.outputs[0]
    if channels_last:
        base = conv.name or "conv"
        tin = _transpose(kernel.inputs[0], NHWC, base, "channels_last", taken)
        kernel.replace_input_with(0, tin.outputs[0])
        tout = _transpose(y, NCHW, base, "channels_first", taken)
        made = [*before, tin, kernel, tout]
        y = tout.outputs[0]
    ir.convenience.replace_nodes_and_values(graph, conv, [conv], made, [conv.outputs[0]], [y])


def replace_conv_fused(graph: ir.Graph, conv: ir.Node, offsets: KernelOffsets,
                       win: Window, channels_last: bool = False,
                       taken: set[str] | None = None) -> ir.Node:
    """Swap `conv` for a RectConv with the same weight, bias and attributes (same name);
    `channels_last`: the RectConv's between Transposes (`_swap`)."""
    x, w = conv.inputs[0], conv.inputs[1]
    b = conv.inputs[2] if len(conv.inputs) > 2 else None
    attrs = {**_window_attrs(win, offsets), "group": conv.attributes.get_int("group", 1)}
    if channels_last:
        attrs["channels_last"] = 1
    inputs = [x, w, offsets.value] + ([b] if b is not None else [])
    new = ir.node(RECT_CONV, inputs, attrs, domain=DOMAIN, name=conv.name, doc_string=(
        "RectConv (native kernel): was a Conv; offsets are constant, computed from the camera "
        "calibration"))
    _swap(graph, conv, [], new, channels_last, taken if taken is not None else set())
    return new


def replace_conv_sampled(graph: ir.Graph, conv: ir.Node, offsets: KernelOffsets, win: Window,
                         wshape, taken: set[str], out_size: tuple[int, int] | None = None
                         ) -> ir.Node:
    """Swap `conv` for RectSample + a 1x1 Conv (the Conv's name, group and bias) over the
    sampled taps, its weight reshaped in-graph (module docstring). Returns the 1x1 Conv.
    With `out_size` (Ho, Wo) and group 1 the GEMM is a MatMul of the weight (O, C * K) and
    the taps (N, C * K, Ho * Wo) instead (`_matmul`)."""
    x, w = conv.inputs[0], conv.inputs[1]
    b = conv.inputs[2] if len(conv.inputs) > 2 else None
    o, cg, kh, kw = (int(v) for v in wshape)
    base = conv.name or "conv"
    sample = ir.node(RECT_SAMPLE, [x, offsets.value], _window_attrs(win, offsets),
                     domain=DOMAIN, name=unique_name(f"{base}/sample", taken), doc_string=(
                         "RectSample (native kernel): the taps of a rectified Conv, sampled "
                         "at offsets computed from the camera calibration (channel c * K + t)"))
    sample.outputs[0].name = unique_name(f"{base}_taps", taken)
    if out_size is not None and conv.attributes.get_int("group", 1) == 1:
        return _matmul(graph, conv, sample, w, b, (o, cg * kh * kw), out_size, taken)
    shape = const_i64(graph, [o, cg * kh * kw, 1, 1], taken, f"{base}_weight_1x1_shape")
    reshape = ir.node("Reshape", [w, shape], name=unique_name(f"{base}/weight_1x1", taken))
    reshape.outputs[0].name = unique_name(f"{base}_weight_1x1", taken)
    inputs = [sample.outputs[0], reshape.outputs[0]] + ([b] if b is not None else [])
    mix = ir.node("Conv", inputs, {"kernel_shape": [1, 1],
                                   "group": conv.attributes.get_int("group", 1)},
                  name=conv.name, doc_string=(
                      "RectConv (native kernel, sampled form): was a Conv; weighs the taps "
                      "RectSample sampled"))
    graph.insert_before(conv, [sample, reshape])
    ir.convenience.replace_nodes_and_values(graph, conv, [conv], [mix], [conv.outputs[0]],
                                            [mix.outputs[0]])
    return mix


def _matmul(graph: ir.Graph, conv: ir.Node, sample: ir.Node, w: ir.Value, b: ir.Value | None,
            wmat: tuple[int, int], out_size: tuple[int, int], taken: set[str]) -> ir.Node:
    """The sampled form's GEMM as MatMul(weight (O, C * K), taps (N, C * K, P)) + bias, the
    result reshaped to (N, O, Ho, Wo) under the Conv's output: OpenVINO runs a 1x1 Conv on
    channels-last data and reorders the taps to it first (1.1-1.5x the MatMul's time there,
    measured on single layers). Returns the last node (the Conv's name)."""
    o, ck = wmat
    base = conv.name or "conv"

    def node(op, inputs, what, attrs=None, name=None):
        n = ir.node(op, inputs, attrs or {}, name=name or unique_name(f"{base}/{what}", taken))
        n.outputs[0].name = unique_name(f"{base}_{what}", taken)
        return n

    cols = node("Reshape", [sample.outputs[0], const_i64(graph, [0, ck, -1], taken,
                                                         f"{base}_taps_flat_shape")],
                "taps_flat")
    wm = node("Reshape", [w, const_i64(graph, [o, ck], taken, f"{base}_weight_matrix_shape")],
              "weight_matrix")
    mm = node("MatMul", [wm.outputs[0], cols.outputs[0]], "weighed")
    made = [sample, cols, wm, mm]
    y = mm.outputs[0]
    if b is not None:
        bc = node("Unsqueeze", [b, const_i64(graph, [1], taken, f"{base}_bias_axis")],
                  "bias_column")
        add = node("Add", [y, bc.outputs[0]], "biased")
        made += [bc, add]
        y = add.outputs[0]
    out = node("Reshape", [y, const_i64(graph, [0, o, *out_size], taken, f"{base}_out_shape")],
               "out", name=conv.name)
    out.doc_string = ("RectConv (native kernel, sampled form): was a Conv; the MatMul before "
                      "weighs the taps RectSample sampled")
    graph.insert_before(conv, made)
    ir.convenience.replace_nodes_and_values(graph, conv, [conv], [out], [conv.outputs[0]],
                                            [out.outputs[0]])
    return out


def replace_conv_mixed_sum(graph: ir.Graph, conv: ir.Node, offsets: KernelOffsets,
                           win: Window, wshape, taken: set[str], channels_last: bool = False
                           ) -> ir.Node:
    """Swap `conv` (group 1) for the mixing 1x1 Conv and RectSum (module docstring); returns
    the RectSum (the Conv's name); `channels_last`: the RectSum's between Transposes
    (`_swap`)."""
    x, w = conv.inputs[0], conv.inputs[1]
    b = conv.inputs[2] if len(conv.inputs) > 2 else None
    o, c, kh, kw = (int(v) for v in wshape)
    t = kh * kw
    base = conv.name or "conv"

    def node(op, inputs, attrs, what):
        n = ir.node(op, inputs, attrs, name=unique_name(f"{base}/{what}", taken))
        n.outputs[0].name = unique_name(f"{base}_{what}", taken)
        return n

    # tap-major weights: (kh, kw, O, C) -> (T * O, C, 1, 1), channel t * O + o
    tw = node("Transpose", [w], {"perm": [2, 3, 0, 1]}, "tap_weights_t")
    tr = node("Reshape", [tw.outputs[0], const_i64(graph, [t * o, c, 1, 1], taken,
                                                    f"{base}_tap_weights_shape")], {},
              "tap_weights")
    mix = node("Conv", [x, tr.outputs[0]], {"kernel_shape": [1, 1]}, "taps")
    attrs = {k: v for k, v in _window_attrs(win, offsets).items() if k != "offset_group"}
    if channels_last:
        attrs["channels_last"] = 1
    new = ir.node(RECT_SUM, [mix.outputs[0], offsets.value] + ([b] if b is not None else []),
                  attrs, domain=DOMAIN, name=conv.name, doc_string=(
                      "RectSum (native kernel, mixed form): was a Conv; samples each tap's "
                      "mixed channels at offsets computed from the camera calibration and sums "
                      "them"))
    _swap(graph, conv, [tw, tr, mix], new, channels_last, taken)
    return new


def default_form(wshape, group: int) -> str:
    """The form a layer takes where nothing else decides: fused for depthwise layers (one
    input and one output channel per group), sampled (the runtime's GEMM) for every other
    (measured, python -m tools.bench.kernels: a 128-channel 3x3 with 32 groups ran at 1.2x its Conv
    sampled and 3.3x fused; the cost model, geometry/forms.py, chooses where --kernels is given)."""
    o, cg = int(wshape[0]), int(wshape[1])
    return "fused" if cg == 1 and o == group else "sampled"


def replace_conv_kernel(graph: ir.Graph, conv: ir.Node, offsets: KernelOffsets, win: Window,
                        wshape, taken: set[str], form: str | None = None,
                        matmul_out: tuple[int, int] | None = None,
                        channels_last: bool = False) -> ir.Node:
    """Swap `conv` for the kernels' `form` ("fused", "sampled" or "mixed"; None:
    `default_form`);
    `matmul_out`: the output's (Ho, Wo), for a sampled form whose GEMM is a MatMul;
    `channels_last`: the fused and mixed forms' kernel between Transposes (`_swap`)."""
    form = form or default_form(wshape, conv.attributes.get_int("group", 1))
    if form == "fused":
        return replace_conv_fused(graph, conv, offsets, win, channels_last, taken)
    if form == "sampled":
        return replace_conv_sampled(graph, conv, offsets, win, wshape, taken, matmul_out)
    if form == "mixed":
        return replace_conv_mixed_sum(graph, conv, offsets, win, wshape, taken, channels_last)
    raise ValueError(f"unknown kernels form {form!r}; choose from {', '.join(FORMS)}")
