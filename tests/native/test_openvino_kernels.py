"""The OpenVINO extension reads the same single-layer models (the ONNX frontend converts the
ai.rectonnx nodes into its own operations) and runs them on the CPU plugin with the results
onnxruntime's DeformConv gives, within 1e-4 of the output's scale: every layer of the
onnxruntime tests, both ops, at a dynamic batch of two sizes in one compiled model, and at
1, 2 and 4 inference threads; through rectonnx.runtimes.open_session, which loads the
extension by itself. Skipped, with the reason, where OpenVINO is not installed."""

from __future__ import annotations

import numpy as np
import pytest

from tests.native.layers import LAYERS, TOL, Layer, rect_conv, rect_sample, run_deform_conv
from tools.support.common import relative_error


def compiled(model, threads: int | None = None):
    import openvino as ov

    from rectonnx.runtimes.kernels import register_openvino

    core = ov.Core()
    register_openvino(core)
    config = {"INFERENCE_PRECISION_HINT": "f32"}
    if threads is not None:
        config["INFERENCE_NUM_THREADS"] = threads
    c = core.compile_model(core.read_model(model.SerializeToString()), "CPU", config)
    request = c.create_infer_request()
    return lambda x: np.array(request.infer({0: x})[c.outputs[0]])


@pytest.mark.parametrize("op", ["RectConv", "RectSample"])
@pytest.mark.parametrize("name", list(LAYERS))
def test_openvino_equals_deform_conv(ov_kernels, name, op):
    layer = LAYERS[name]
    run = compiled(rect_conv(layer) if op == "RectConv" else rect_sample(layer))
    for batch in (2 * layer.cameras, layer.cameras):
        x = layer.input(batch, seed=batch)
        got = run(x)
        ref = run_deform_conv(layer, x)
        assert got.shape == ref.shape
        assert relative_error(got, ref) <= TOL, (name, op, batch)


def test_openvino_threads_give_the_same_numbers(ov_kernels):
    layer = Layer(32, 32, 40, 48, (5, 5), pads=(2, 2, 2, 2), group=32, coarse=True)
    x = layer.input(2)
    outs = [compiled(rect_conv(layer), t)(x) for t in (1, 2, 4)]
    assert np.array_equal(outs[0], outs[1]) and np.array_equal(outs[0], outs[2])
    assert relative_error(outs[0], run_deform_conv(layer, x)) <= TOL


def test_open_session_loads_the_extension(ov_kernels):
    from rectonnx.runtimes import open_session

    layer = LAYERS["stem 7x7 stride 2"]
    sess = open_session(rect_sample(layer), "openvino", threads=2)
    x = layer.input(1)
    assert relative_error(sess.run({"x": x})["y"], run_deform_conv(layer, x)) <= TOL


def test_openvino_refuses_malformed_attributes(ov_kernels):
    layer = Layer(8, 8, 9, 9, (3, 3), group=8)
    with pytest.raises(Exception, match="strides"):
        compiled(rect_conv(layer, strides=[0, 1]))(layer.input(1))
    bad = Layer(8, 8, 9, 9, (3, 3), group=8)
    bad.field[0, 1, 1, 1] = np.inf
    # refused when the kernel is built, at the first inference, the op and the node named
    # (OpenVINO's name for it: its output's)
    with pytest.raises(Exception, match="ai.rectonnx RectConv 'y': .*non-finite"):
        compiled(rect_conv(bad))(bad.input(1))
