"""The kernels' channels-last layout (attribute channels_last=1: what rectonnx rewrite writes
for OpenVINO, between a Transpose to NHWC and one back): RectConv reads (N, H, W, C) and
writes (N, Ho, Wo, O), RectSum the same for its mixed input, with the numbers onnxruntime's
own DeformConv gives (within 1e-4 of the output's scale) on the layer shapes of the NCHW
tests, in onnxruntime and OpenVINO, at a dynamic batch and for rigs; shape inference gives
the channels-last output shape. RectSample (NCHW only) and a value other than 0 or 1 are
refused with an error naming the op."""

from __future__ import annotations

import numpy as np
import onnx
import pytest
from onnx import helper, numpy_helper

from rectonnx.graph.kernel_ops import DOMAIN
from rectonnx.runtimes import open_session
from tests.native.layers import (
    LAYERS,
    TOL,
    Layer,
    _model,
    rect_conv,
    rect_sample,
    run_deform_conv,
    x_input,
)
from tools.support.common import relative_error

RUNTIMES = ["onnxruntime", "openvino"]
CONV_LAYERS = ["depthwise 3x3", "depthwise 5x5 coarse", "depthwise strided dilated asymmetric",
               "depthwise x2 multiplier", "grouped", "dense 3x3", "stem 7x7 stride 2",
               "four channels, outputs left over a vector",
               "taps off the border", "one-row map", "rig of 2 cameras", "no bias",
               "wide depthwise, channel bands"]
SUM_LAYERS = ["dense 3x3", "stem 7x7 stride 2", "stem asymmetric 4x3", "rig of 3, dense"]


def kernels(request, runtime: str) -> None:
    request.getfixturevalue("ov_kernels" if runtime == "openvino" else "ort_kernels")


def between_transposes(model: onnx.ModelProto) -> onnx.ModelProto:
    """The model's kernel node (the one of DOMAIN, output y) channels-last: its first input
    through a Transpose to NHWC, its output back to NCHW."""
    g = model.graph
    k = next(n for n in g.node if n.domain == DOMAIN)
    k.attribute.append(helper.make_attribute("channels_last", 1))
    src = k.input[0]
    k.input[0] = "x_nhwc"
    k.output[0] = "y_nhwc"
    at = list(g.node).index(k)
    g.node.insert(at, helper.make_node("Transpose", [src], ["x_nhwc"], name="to_nhwc",
                                       perm=[0, 2, 3, 1]))
    g.node.append(helper.make_node("Transpose", ["y_nhwc"], ["y"], name="to_nchw",
                                   perm=[0, 3, 1, 2]))
    return model


def mixed(layer: Layer) -> onnx.ModelProto:
    """x -> the mixing 1x1 Conv (tap t's O outputs at channels t * O + o) -> RectSum."""
    kh, kw = layer.kernel
    tap = layer.weight.transpose(2, 3, 0, 1).reshape(layer.taps * layer.o, layer.c, 1, 1)
    inits = [numpy_helper.from_array(np.ascontiguousarray(tap), "Wt"),
             numpy_helper.from_array(layer.field, "offsets")]
    ins = ["taps", "offsets"]
    if layer.b is not None:
        inits.append(numpy_helper.from_array(layer.b, "B"))
        ins.append("B")
    mix = helper.make_node("Conv", ["x", "Wt"], ["taps"], name="layer/taps", kernel_shape=[1, 1])
    rsum = helper.make_node("RectSum", ins, ["y"], name="layer", domain=DOMAIN, **layer.attrs(),
                            upsample_offsets=int(layer.coarse))
    return _model([mix, rsum], [x_input(layer)], inits)


def check(model: onnx.ModelProto, layer: Layer, runtime: str) -> None:
    s = open_session(model, runtime)
    for batch in (2 * layer.cameras, layer.cameras):  # one session, a dynamic batch
        x = layer.input(batch, seed=batch)
        got = s.run({"x": x})["y"]
        ref = run_deform_conv(layer, x)
        assert got.shape == ref.shape
        assert relative_error(got, ref) <= TOL, (runtime, batch)


@pytest.mark.parametrize("runtime", RUNTIMES)
@pytest.mark.parametrize("name", CONV_LAYERS)
def test_channels_last_rect_conv_equals_deform_conv(request, runtime, name):
    kernels(request, runtime)
    check(between_transposes(rect_conv(LAYERS[name])), LAYERS[name], runtime)


@pytest.mark.parametrize("runtime", RUNTIMES)
@pytest.mark.parametrize("name", SUM_LAYERS)
def test_channels_last_rect_sum_equals_deform_conv(request, runtime, name):
    kernels(request, runtime)
    layer = LAYERS[name]
    check(mixed(layer), layer, runtime)  # the NCHW RectSum: the same reference
    check(between_transposes(mixed(layer)), layer, runtime)


def test_channels_last_output_shape_is_inferred(ort_kernels):
    """onnxruntime's shape inference (the custom op's) puts the channels last."""
    import onnxruntime as ort

    from rectonnx.runtimes.kernels import register_onnxruntime

    layer = LAYERS["depthwise strided dilated asymmetric"]
    model = between_transposes(rect_conv(layer))
    model.graph.output.append(helper.make_tensor_value_info("y_nhwc", onnx.TensorProto.FLOAT,
                                                            None))
    so = ort.SessionOptions()
    register_onnxruntime(so)
    sess = ort.InferenceSession(model.SerializeToString(), so,
                                providers=["CPUExecutionProvider"])
    shape = next(o.shape for o in sess.get_outputs() if o.name == "y_nhwc")
    assert shape[1:] == [layer.out_h, layer.out_w, layer.o]


@pytest.mark.parametrize("runtime", RUNTIMES)
@pytest.mark.parametrize("what,says", [
    ("sample", "RectSample takes NCHW input only"),
    ("value 2", "channels_last must be 0 or 1"),
])
def test_channels_last_is_refused_where_it_does_not_apply(request, runtime, what, says):
    kernels(request, runtime)
    layer = LAYERS["depthwise 3x3"]
    if what == "sample":
        model = rect_sample(layer)
        next(n for n in model.graph.node if n.domain == DOMAIN).attribute.append(
            helper.make_attribute("channels_last", 1))
    else:
        model = rect_conv(layer, channels_last=2)
    with pytest.raises(Exception, match=says) as err:  # the runtime's own error
        raw_session(model, runtime)(layer.input(1))
    assert ("RectSample" if what == "sample" else "RectConv") in str(err.value)


def raw_session(model: onnx.ModelProto, runtime: str):
    """A run function of the runtime itself (rectonnx's sessions shorten its messages)."""
    if runtime == "openvino":
        from tests.native.test_openvino_kernels import compiled

        return compiled(model)
    from tests.native.test_onnxruntime_kernels import session

    sess = session(model)
    return lambda x: sess.run(None, {"x": x})[0]
