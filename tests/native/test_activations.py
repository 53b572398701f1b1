"""RectConv's activation attribute (what the pass fuses into it, graph/fold.py): each of
Relu, LeakyRelu, Clip, HardSigmoid and HardSwish, on every path of the kernel's loop
(depthwise, grouped, one-group dense, a 3-channel stem, a rig), equals onnxruntime's
DeformConv followed by that activation computed here in numpy by ONNX's definition, within
1e-4 of the output's scale, in onnxruntime and in OpenVINO; a malformed activation (unknown,
parameters of the wrong count, not finite, Clip's min above its max) and one on RectSample
are refused with an error naming it."""

from __future__ import annotations

import numpy as np
import pytest
from onnx import helper

from tests.native.layers import LAYERS, TOL, rect_conv, rect_sample, run_deform_conv
from tests.native.test_onnxruntime_kernels import session
from tests.native.test_openvino_kernels import compiled
from tools.support.common import relative_error


def onnx_activation(name: str, params: list[float], x: np.ndarray) -> np.ndarray:
    """ONNX's operator of that name (its float attributes in order) on x, in float64."""
    x = x.astype(np.float64)
    if name == "Relu":
        return np.maximum(x, 0)
    if name == "LeakyRelu":
        return np.where(x < 0, params[0] * x, x)
    if name == "Clip":
        return np.minimum(np.maximum(x, params[0]), params[1])
    if name == "HardSigmoid":
        return np.clip(params[0] * x + params[1], 0, 1)
    if name == "HardSwish":
        return x * np.clip(x / 6 + 0.5, 0, 1)
    raise ValueError(name)


ACTIVATIONS = [("Relu", []), ("LeakyRelu", [0.1]), ("Clip", [-0.2, 0.3]),
               ("HardSigmoid", [0.4, 0.45]), ("HardSwish", [])]
PATHS = ["depthwise 5x5 coarse", "grouped", "dense 3x3", "stem 7x7 stride 2",
         "rig of 2 cameras"]


def with_activation(layer, name, params):
    extra = {"activation": name} | ({"activation_params": params} if params else {})
    return rect_conv(layer, **extra)


@pytest.mark.parametrize("runtime", ["onnxruntime", "openvino"])
@pytest.mark.parametrize("act", ACTIVATIONS, ids=[a for a, _ in ACTIVATIONS])
@pytest.mark.parametrize("path", PATHS)
def test_the_activation_follows_the_convolution(request, runtime, act, path):
    request.getfixturevalue("ort_kernels" if runtime == "onnxruntime" else "ov_kernels")
    name, params = act
    layer = LAYERS[path]
    model = with_activation(layer, name, params)
    run = (lambda x: session(model).run(None, {"x": x})[0]) if runtime == "onnxruntime" \
        else compiled(model)
    x = layer.input(2 * layer.cameras, seed=3)
    pre = run_deform_conv(layer, x)
    ref = onnx_activation(name, params, pre)
    # relative to the convolution's scale (a Clip's output is smaller than the error's
    # source; every activation here is at most 1.5-Lipschitz on these values)
    err = float(np.abs(run(x) - ref).max() / np.abs(pre).max())
    assert err <= TOL, (path, name, err)
    # not vacuous: the activation changes this layer's output
    assert relative_error(pre, ref) > 10 * TOL


BAD = [("Gelu", [], "unknown activation 'Gelu'"), ("Relu", [1.0], "takes 0"),
       ("Clip", [0.0], "takes 2"), ("LeakyRelu", [float("nan")], "finite"),
       ("Clip", [1.0, -1.0], "min <= max")]


@pytest.mark.parametrize("name,params,words", BAD)
def test_a_malformed_activation_is_refused(ort_kernels, name, params, words):
    layer = LAYERS["depthwise 3x3"]
    with pytest.raises(Exception, match="ai.rectonnx RectConv 'layer'") as e:
        session(with_activation(layer, name, params)).run(None, {"x": layer.input(1)})
    assert words in str(e.value)


def test_openvino_refuses_a_malformed_activation(ov_kernels):
    layer = LAYERS["depthwise 3x3"]
    with pytest.raises(Exception, match="unknown activation"):
        compiled(with_activation(layer, "Gelu", []))(layer.input(1))


def test_rect_sample_has_no_activation(ort_kernels):
    layer = LAYERS["dense 3x3"]
    model = rect_sample(layer)
    sample = model.graph.node[0]
    sample.attribute.append(helper.make_attribute("activation", "Relu"))
    with pytest.raises(Exception, match="RectSample has no activation"):
        session(model).run(None, {"x": layer.input(1)})
