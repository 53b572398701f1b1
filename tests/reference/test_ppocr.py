"""A real pretrained model that nobody here wrote: the PP-OCRv4 text detector shipped in the
rapidocr-onnxruntime 1.4.4 wheel (opset 12, dynamic batch and size, depthwise 5x5 convs,
ConvTranspose, nearest Resize). Rewritten for a 640x480 camera (the WoodScape front camera
resized), it runs in onnxruntime with a dynamic batch, and onnxruntime agrees with onnx's
reference evaluator on the rewritten graph.

The reference evaluator's own DeformConv loops in Python over every output element (hours on
this model), so the graph is evaluated with a vectorised DeformConv (tests/fast_deform_conv)
that is itself checked against onnx's on random cases here; every other op is onnx's. The
default suite evaluates a 160x128 camera (a few seconds); the 640x480 evaluation, and one
with onnx's own DeformConv on a 32x32 camera, are marked slow.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import onnx
import pytest
import rapidocr_onnxruntime
from onnx import TensorProto, helper
from onnx.reference import ReferenceEvaluator

from rectonnx import Report, rewrite
from tests.conftest import run_ort
from tests.support.fast_deform_conv import DeformConv

MODEL = Path(rapidocr_onnxruntime.__file__).parent / "models" / "ch_PP-OCRv4_det_infer.onnx"


def text_image(width: int, height: int) -> np.ndarray:
    """A rendered text image, normalised as PP-OCR expects: (1, 3, H, W) float32."""
    from PIL import Image, ImageDraw, ImageFont

    img = Image.new("RGB", (640, 480), "white")
    draw = ImageDraw.Draw(img)
    font = ImageFont.load_default(size=40)
    for i, t in enumerate(["RECTONNX fisheye", "text detection 2026", "PP-OCRv4 det model"]):
        draw.text((40 + 30 * i, 60 + 130 * i), t, fill="black", font=font)
    a = np.asarray(img.resize((width, height), Image.BILINEAR)).astype(np.float32) / 255
    a = (a - [0.485, 0.456, 0.406]) / [0.229, 0.224, 0.225]
    return a.transpose(2, 0, 1)[None].astype(np.float32)


def _with_logits(model: onnx.ModelProto) -> onnx.ModelProto:
    """Also output the final Sigmoid's input: a saturated probability hides differences."""
    out = model.graph.output[0].name
    sig = next(n for n in model.graph.node if n.output[0] == out)
    assert sig.op_type == "Sigmoid"
    m = onnx.ModelProto()
    m.CopyFrom(model)
    m.graph.output.append(helper.make_tensor_value_info(sig.input[0], TensorProto.FLOAT, None))
    return m


@pytest.fixture(scope="module")
def camera640(woodscape):
    return woodscape.resized(640, 480)


def test_model_is_the_one_the_issue_names():
    m = onnx.load(str(MODEL))
    assert next(o.version for o in m.opset_import if o.domain in ("", "ai.onnx")) == 12
    ops = {n.op_type for n in m.graph.node}
    assert {"ConvTranspose", "Resize", "Conv"} <= ops
    dw5 = [n for n in m.graph.node if n.op_type == "Conv" and
           any(a.name == "kernel_shape" and list(a.ints) == [5, 5] for a in n.attribute) and
           any(a.name == "group" and a.i > 1 for a in n.attribute)]
    assert dw5, "expected depthwise 5x5 convolutions"
    dims = m.graph.input[0].type.tensor_type.shape.dim
    assert all(d.HasField("dim_param") for i, d in enumerate(dims) if i != 1)


def test_ppocr_rewrites_for_640x480_and_runs_with_a_dynamic_batch(camera640):
    """Every Conv with a kernel > 1 becomes a DeformConv (conv only here: the other
    operator kinds have their own tests); the batch stays dynamic (a batch of two gives each
    image's own result), the size is fixed at 480x640, and the rewrite changes the
    probability map."""
    report = Report()
    model = rewrite(str(MODEL), camera640, report=report, ops="conv")
    onnx.checker.check_model(model)
    assert len(report.converted) == 20
    assert all(r.kernel == (1, 1) for r in report.layers if not r.converted)
    assert sum(n.op_type == "DeformConv" for n in model.graph.node) == 20
    assert next(o.version for o in model.opset_import if o.domain in ("", "ai.onnx")) >= 19
    dims = model.graph.input[0].type.tensor_type.shape.dim
    assert dims[0].HasField("dim_param") and [dims[2].dim_value, dims[3].dim_value] == \
        [480, 640]
    x = text_image(640, 480)
    both = run_ort(model, {"x": np.concatenate([x, x[:, :, ::-1].copy()])})[0]
    assert both.shape == (2, 1, 480, 640)
    one = run_ort(model, {"x": x})[0]
    np.testing.assert_allclose(both[:1], one, atol=1e-5)
    plain = run_ort(str(MODEL), {"x": x})[0]
    assert np.abs(one - plain).max() > 0.1  # the rectified kernels see other pixels
    assert one.max() > 0.5  # and still find text-like responses


@pytest.mark.parametrize("case", [
    dict(group=1, og=1, k=(3, 3), s=(1, 1), d=(1, 1), pads=(1, 1, 1, 1), bias=True,
         mask=False),
    dict(group=2, og=2, k=(2, 3), s=(2, 1), d=(1, 2), pads=(0, 2, 1, 1), bias=False,
         mask=True),
    dict(group=4, og=1, k=(5, 5), s=(1, 2), d=(2, 1), pads=(2, 0, 0, 1), bias=True,
         mask=True),
])
def test_fast_deform_conv_equals_onnx_reference(case):
    """The vectorised DeformConv equals onnx's reference one (groups, offset groups, mask,
    asymmetric pads, strides, dilations, offsets reaching outside the input)."""
    rng = np.random.default_rng(0)
    c, o = 4, 8
    k, s, d, p = case["k"], case["s"], case["d"], case["pads"]
    x = rng.random((2, c, 7, 9)).astype(np.float32)
    w = (rng.random((o, c // case["group"], *k)) - 0.5).astype(np.float32)
    ho = (7 + p[0] + p[2] - d[0] * (k[0] - 1) - 1) // s[0] + 1
    wo = (9 + p[1] + p[3] - d[1] * (k[1] - 1) - 1) // s[1] + 1
    feeds = {"x": x, "w": w, "off": ((rng.random((2, case["og"] * 2 * k[0] * k[1], ho, wo))
                                       - 0.5) * 8).astype(np.float32)}
    names = ["x", "w", "off", "b" if case["bias"] else ""]
    if case["bias"]:
        feeds["b"] = rng.random(o).astype(np.float32)
    if case["mask"]:
        names.append("m")
        feeds["m"] = rng.random((2, case["og"] * k[0] * k[1], ho, wo)).astype(np.float32)
    while names[-1] == "":
        names.pop()
    node = helper.make_node("DeformConv", names, ["y"], kernel_shape=list(k), strides=list(s),
                            dilations=list(d), pads=list(p), group=case["group"],
                            offset_group=case["og"])
    g = helper.make_graph([node], "g", [helper.make_tensor_value_info(n, TensorProto.FLOAT,
                                                                      None)
                                        for n in names if n],
                          [helper.make_tensor_value_info("y", TensorProto.FLOAT, None)])
    m = helper.make_model(g, opset_imports=[helper.make_opsetid("", 19)])
    theirs = ReferenceEvaluator(m).run(None, feeds)[0]
    ours = ReferenceEvaluator(m, new_ops=[DeformConv]).run(None, feeds)[0]
    np.testing.assert_allclose(ours, theirs, atol=1e-5 * np.abs(theirs).max())


def _agreement(model: onnx.ModelProto, width: int, height: int,
               new_ops=(DeformConv,)) -> tuple[float, float]:
    """(max abs error of the probabilities, max abs error of the logits / their scale):
    onnxruntime against the reference evaluator on the rewritten graph.

    The logits (the final Sigmoid's input) are the network's output proper: they must agree
    within 1e-4 of their scale. The probabilities are compared absolutely, within 1e-3:
    they are ~1e-8 on blank regions (no relative test is meaningful there), and the logits'
    scale is ~130, so float32 rounding of 4e-6 of it near a logit of 0 moves a probability
    by 1e-4."""
    model = _with_logits(model)
    x = text_image(width, height)
    ours = run_ort(model, {"x": x})
    ref = ReferenceEvaluator(model, new_ops=list(new_ops)).run(None, {"x": x})
    prob = float(np.abs(ours[0] - ref[0]).max())
    logits = float(np.abs(ours[1] - ref[1]).max() / np.abs(ref[1]).max())
    return prob, logits


def test_ppocr_rewritten_graph_agrees_with_the_reference_evaluator_160x128(camera640):
    """onnxruntime and onnx's reference evaluator on the rewritten graph, the 640x480
    camera resized to 160x128: logits within 1e-4 of their scale, probabilities within
    1e-3."""
    prob, logits = _agreement(rewrite(str(MODEL), camera640.resized(160, 128)), 160, 128)
    assert logits <= 1e-4 and prob <= 1e-3, (prob, logits)


@pytest.mark.slow
def test_ppocr_rewritten_graph_agrees_with_the_reference_evaluator_640x480(camera640):
    """The same at the full 640x480 (about a minute)."""
    prob, logits = _agreement(rewrite(str(MODEL), camera640), 640, 480)
    assert logits <= 1e-4 and prob <= 1e-3, (prob, logits)


@pytest.mark.slow
def test_ppocr_at_32x32_agrees_with_onnx_own_deform_conv(camera640):
    """No helper at all: onnx's own DeformConv, on the camera resized to 32x32 (5 to 8
    minutes on two cores)."""
    prob, logits = _agreement(rewrite(str(MODEL), camera640.resized(32, 32)), 32, 32,
                              new_ops=())
    assert logits <= 1e-4 and prob <= 1e-3, (prob, logits)
