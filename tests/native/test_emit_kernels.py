"""graph/emit_kernels.py writes a rectified Conv as the kernels' ops with the numbers
graph/emit.py's DeformConv gives: a small network (a 3-channel 7x7 stride-2 stem, depthwise
3x3 and 5x5, a dense 3x3, a grouped 3x3) rewritten by hand, layer by layer, once with
emit.py (offsets upsampled and expanded / tiled in-graph, DeformConv) and once with
emit_kernels.py (the stored fields straight into RectConv / RectSample), from the same
offsets (geometry.kernels.layer_offsets, the WoodScape camera); the two agree within 1e-4
of the output's scale in onnxruntime and OpenVINO, at a dynamic batch, for a rig (one field
per camera, and a rig whose fields differ in step) and for a fleet model (offsets as inputs),
and channels-last (the fused and mixed forms between Transposes, as for OpenVINO) in both
runtimes. Node names stay readable."""

from __future__ import annotations

import numpy as np
import onnx
import onnx_ir as ir
import pytest
from onnx import TensorProto, helper, numpy_helper

from rectonnx.geometry.kernels import ConvGeometry, layer_offsets
from rectonnx.geometry.maps import AxisMap
from rectonnx.graph import emit, emit_kernels
from rectonnx.graph.kernel_ops import DOMAIN
from rectonnx.graph.nodes import window
from rectonnx.runtimes import open_session
from tests.native.layers import TOL
from tools.support.common import relative_error
from tools.support.rigs import woodscape_rig

H, W = 48, 64
CONVS = [  # name, in, out, kernel, stride, pad, group; the map's stride before it
    ("stem", 3, 8, 7, 2, 3, 1),
    ("dw3", 8, 8, 3, 1, 1, 8),
    ("dense", 8, 12, 3, 1, 1, 1),
    ("dw5", 12, 12, 5, 1, 2, 12),
    ("grouped", 12, 12, 3, 1, 1, 3),
]


def network() -> onnx.ModelProto:
    rng = np.random.default_rng(0)
    nodes, inits, prev = [], [], "x"
    for name, c, o, k, s, p, g in CONVS:
        w = (rng.standard_normal((o, c // g, k, k)) / np.sqrt(c // g * k * k)).astype(np.float32)
        b = rng.standard_normal(o).astype(np.float32) * 0.1
        inits += [numpy_helper.from_array(w, f"{name}.weight"),
                  numpy_helper.from_array(b, f"{name}.bias")]
        nodes.append(helper.make_node("Conv", [prev, f"{name}.weight", f"{name}.bias"],
                                      [f"{name}_out"], name=name, kernel_shape=[k, k],
                                      strides=[s, s], pads=[p] * 4, group=g))
        nodes.append(helper.make_node("Relu", [f"{name}_out"], [f"{name}_relu"],
                                      name=f"{name}/relu"))
        prev = f"{name}_relu"
    nodes[-1].output[0] = "y"
    graph = helper.make_graph(nodes, "net", [helper.make_tensor_value_info(
        "x", TensorProto.FLOAT, ["N", 3, H, W])], [helper.make_tensor_value_info(
            "y", TensorProto.FLOAT, None)], inits)
    return onnx.shape_inference.infer_shapes(
        helper.make_model(graph, opset_imports=[helper.make_opsetid("", 19)]))


def shapes_of(proto: onnx.ModelProto) -> dict:
    out = {}
    for vi in list(proto.graph.value_info) + list(proto.graph.input):
        out[vi.name] = tuple(d.dim_value if d.HasField("dim_value") else None
                             for d in vi.type.tensor_type.shape.dim)
    return out


def rewritten(cameras, how: str, steps: list[int | None] | None = None,
              fleet: bool = False, forms: dict[str, str] | None = None,
              channels_last: bool = False) -> tuple[onnx.ModelProto, dict]:
    """The network with every Conv rectified for `cameras` (a rig: element b is camera
    b % n) by emit.py ("deformconv") or emit_kernels.py ("kernels": each layer in its
    default form or the one `forms` names, `channels_last` as for OpenVINO); `steps` fixes
    each camera's field step. Returns the model and, for a fleet model, the stored fields to
    feed."""
    proto = network()
    shapes = shapes_of(proto)
    model = ir.from_proto(proto)
    g = model.graph
    taken = {v.name for n in g for v in n.outputs} | set(g.initializers) | {n.name for n in g}
    image = g.inputs[0]
    scale, feeds, batch, repeats = 1, {}, None, None
    for node in list(g):
        if node.op_type != "Conv":
            continue
        win = window(node, shapes)
        out_hw = shapes[node.outputs[0].name][2:]
        geom = ConvGeometry(win.kernel, win.stride, win.dilation, win.pads, out_hw,
                            AxisMap(scale, (scale - 1) / 2), AxisMap(scale, (scale - 1) / 2))
        los = [layer_offsets(cam, geom, step=(steps or [None] * len(cameras))[i])
               for i, cam in enumerate(cameras)]
        fields, st = [lo.coarse for lo in los], [lo.step for lo in los]
        name = f"rectconv_offsets_{node.name}"
        wshape = shapes[node.inputs[1].name] if node.inputs[1].name in shapes else \
            tuple(node.inputs[1].const_value.shape)
        if how == "kernels":
            ko = emit_kernels.kernel_offsets(g, fields, st, out_hw, name, taken, fleet)
            emit_kernels.replace_conv_kernel(g, node, ko, win, wshape, taken,
                                             (forms or {}).get(node.name),
                                             channels_last=channels_last)
        else:
            off, stored = emit.offsets_value(g, fields, st, out_hw, name, taken, fleet)
            if batch is None:
                batch = emit.batch_of(g, image, taken)
            if len(cameras) > 1:
                if repeats is None:
                    repeats = emit.rig_repeats(g, batch, len(cameras), taken)
                off = emit.tile_to_batch(g, node, off, repeats, taken)
            else:
                off = emit.expand_to_batch(g, node, off, (fields[0].shape[0], *out_hw), batch,
                                           taken)
            emit.replace_conv(g, node, off, win)
        if fleet:
            feeds[name] = np.stack(fields).astype(np.float32)
        scale *= win.stride[0]
    if how == "kernels":
        emit_kernels.declare_domain(model)
    return ir.to_proto(model), feeds


@pytest.fixture(scope="module")
def cameras(woodscape):
    return [c.resized(W, H) for c in woodscape_rig(woodscape)]


def compare(cameras, batch: int, runtime: str = "onnxruntime", forms=None,
            channels_last: bool = False, **kw) -> None:
    ref, feeds = rewritten(cameras, "deformconv", **kw)
    mine, feeds2 = rewritten(cameras, "kernels", forms=forms, channels_last=channels_last,
                             **kw)
    x = np.random.default_rng(batch).random((batch, 3, H, W), dtype=np.float32)
    a = open_session(ref).run({"x": x, **feeds})["y"]
    s = open_session(mine, runtime)
    b = s.run({"x": x, **feeds2})["y"]
    assert relative_error(b, a) <= TOL
    if batch > len(cameras):  # the same session at another batch
        x1 = x[:len(cameras)]
        assert relative_error(s.run({"x": x1, **feeds2})["y"],
                              open_session(ref).run({"x": x1, **feeds})["y"]) <= TOL


@pytest.mark.parametrize("step", [None, 4])
def test_kernels_rewrite_equals_the_deformconv_rewrite(ort_kernels, cameras, step):
    """At the steps the tolerance asks for (dense at this size) and at a coarse step."""
    compare(cameras[:1], batch=2, steps=[step])


def test_kernels_rewrite_of_a_rig(ort_kernels, cameras):
    compare(cameras[:2], batch=4, steps=[4, 4])


def test_kernels_rewrite_of_a_rig_with_fields_of_two_steps(ort_kernels, cameras):
    mine, _ = rewritten(cameras[:2], "kernels", steps=[2, 4])
    assert any(n.op_type == "Concat" for n in mine.graph.node)  # the dense route
    compare(cameras[:2], batch=2, steps=[2, 4])


def test_kernels_rewrite_of_a_fleet_model(ort_kernels, cameras):
    compare(cameras[:1], batch=1, fleet=True)


def test_kernels_rewrite_in_openvino(ov_kernels, cameras):
    compare(cameras[:2], batch=4, runtime="openvino", steps=[4, 4])


MIXED = {"stem": "mixed", "dense": "mixed"}  # the group-1 layers in the mixed form


@pytest.mark.parametrize("runtime", ["onnxruntime", "openvino"])
def test_channels_last_kernels_equal_the_deformconv_rewrite(request, cameras, runtime):
    """OpenVINO's layout (emit_kernels' channels_last): the fused and mixed forms between
    Transposes, for a rig at a dynamic batch, in both runtimes."""
    request.getfixturevalue("ov_kernels" if runtime == "openvino" else "ort_kernels")
    compare(cameras[:2], batch=4, runtime=runtime, steps=[4, 4], forms=MIXED,
            channels_last=True)


def test_channels_last_kernels_sit_between_transposes(ort_kernels, cameras):
    mine, _ = rewritten(cameras[:1], "kernels", steps=[4], forms=MIXED, channels_last=True)
    nodes = {n.name: n for n in mine.graph.node}
    perm = {n.name: list(n.attribute[0].ints) for n in mine.graph.node
            if n.op_type == "Transpose"}
    for name in ("stem", "dw3", "dense", "dw5"):  # fused and mixed
        node = nodes[name]
        assert node.op_type in ("RectConv", "RectSum")
        assert [a.i for a in node.attribute if a.name == "channels_last"] == [1]
        assert perm[f"{name}/channels_last"] == [0, 2, 3, 1]
        assert perm[f"{name}/channels_first"] == [0, 3, 1, 2]
        assert node.input[0] == nodes[f"{name}/channels_last"].output[0]
        assert nodes[f"{name}/channels_first"].input[0] == node.output[0]
    # the sampled form (RectSample, NCHW only) stays as it is
    assert "grouped/channels_last" not in nodes
    assert not [a for a in nodes["grouped/sample"].attribute if a.name == "channels_last"]
    onnx.checker.check_model(mine)


def test_kernel_nodes_are_named_for_their_layers(ort_kernels, cameras):
    mine, _ = rewritten(cameras[:1], "kernels", steps=[4])
    ops = {n.name: (n.domain, n.op_type) for n in mine.graph.node}
    assert ops["dw3"] == ops["dw5"] == (DOMAIN, "RectConv")
    # the 1x1 Conv of the sampled form keeps the layer's name
    assert ops["stem"] == ops["dense"] == ops["grouped"] == ("", "Conv")
    assert ops["stem/sample"] == ops["dense/sample"] == ops["grouped/sample"] == \
        (DOMAIN, "RectSample")
    assert {o.domain: o.version for o in mine.opset_import}[DOMAIN] == 1
    # the stored coarse fields go in as they are: no Resize, Expand or Tile
    assert not {n.op_type for n in mine.graph.node} & {"Resize", "Expand", "Tile"}
    flags = [a.i for n in mine.graph.node if n.domain == DOMAIN for a in n.attribute
             if a.name == "upsample_offsets"]
    assert flags == [1] * len(CONVS)
    onnx.checker.check_model(mine)
