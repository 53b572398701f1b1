"""`rewrite --kernels` folds what follows a RectConv into it (graph/fold.py): the per-channel
ops (a BatchNormalization; a Mul and an Add by per-channel constants, as Paddle exports write
batch norm) into its weight and bias, the activation after them (Relu, HardSwish, HardSwish
spelt out as x * Clip(x + 3, 0, 6) / 6) into its loop: the model has none of them left
after its RectConvs, its report says how many were folded, and it computes what the
standard rewrite (which keeps them) computes, within 1e-4 of the output's scale, in
onnxruntime and in OpenVINO (the channels-last form); `check` passes it (its kernel layers
compared at their folded weights, with their activation); fold_epilogue off keeps them."""

from __future__ import annotations

import numpy as np
import onnx
import pytest
from onnx import TensorProto, helper, numpy_helper

import rectonnx
from rectonnx.graph.kernel_ops import DOMAIN
from rectonnx.runtimes import open_session
from tests.native.layers import TOL
from tools.support.common import relative_error

H, W = 48, 64
LAYERS = [  # name, in, out, kernel, stride, group, the affine op, the activation
    ("stem", 3, 8, 7, 2, 1, "muladd", "Relu"),
    ("dw3", 8, 8, 3, 1, 8, "bn", "HardSwish"),
    ("dw5", 8, 8, 5, 1, 8, "muladd", "spelt"),
]
EPILOGUE_OPS = {"BatchNormalization", "Mul", "Add", "Relu", "HardSwish", "Clip", "Div"}


def network() -> onnx.ModelProto:
    """The layers, each with its affine op and activation (nodes named "<layer>/..."),
    then a 1x1 Conv head (so that no activation is the graph's output)."""
    rng = np.random.default_rng(1)
    nodes, prev = [], "x"
    inits = [numpy_helper.from_array(np.array(v, np.float32), n)
             for n, v in (("three", 3.0), ("zero", 0.0), ("six", 6.0))]
    for name, c, o, k, s, g, affine, act in LAYERS:
        w = (rng.standard_normal((o, c // g, k, k)) / np.sqrt(c // g * k * k)).astype(
            np.float32)
        inits.append(numpy_helper.from_array(w, f"{name}.weight"))
        nodes.append(helper.make_node("Conv", [prev, f"{name}.weight"], [f"{name}_c"],
                                      name=name, kernel_shape=[k, k], strides=[s, s],
                                      pads=[k // 2] * 4, group=g))
        if affine == "bn":
            for p, v in (("scale", rng.uniform(0.5, 1.5, o)), ("B", rng.normal(0, 0.1, o)),
                         ("mean", rng.normal(0, 0.1, o)), ("var", rng.uniform(0.5, 1.5, o))):
                inits.append(numpy_helper.from_array(v.astype(np.float32), f"{name}.{p}"))
            nodes.append(helper.make_node(
                "BatchNormalization", [f"{name}_c", *(f"{name}.{p}" for p in
                                                     ("scale", "B", "mean", "var"))],
                [f"{name}_a"], name=f"{name}/bn"))
        else:
            inits += [numpy_helper.from_array(
                rng.uniform(0.5, 1.5, (1, o, 1, 1)).astype(np.float32), f"{name}.mul"),
                numpy_helper.from_array(rng.normal(0, 0.1, (1, o, 1, 1)).astype(np.float32),
                                        f"{name}.add")]
            nodes += [helper.make_node("Mul", [f"{name}_c", f"{name}.mul"], [f"{name}_m"],
                                       name=f"{name}/mul"),
                      helper.make_node("Add", [f"{name}_m", f"{name}.add"], [f"{name}_a"],
                                       name=f"{name}/add")]
        a, r = f"{name}_a", f"{name}_r"
        if act == "spelt":  # x * Clip(x + 3, 0, 6) / 6
            nodes += [helper.make_node("Add", [a, "three"], [f"{name}_p3"], name=f"{name}/p3"),
                      helper.make_node("Clip", [f"{name}_p3", "zero", "six"], [f"{name}_g"],
                                       name=f"{name}/relu6"),
                      helper.make_node("Mul", [a, f"{name}_g"], [f"{name}_xg"],
                                       name=f"{name}/gate"),
                      helper.make_node("Div", [f"{name}_xg", "six"], [r], name=f"{name}/d6")]
        else:
            nodes.append(helper.make_node(act, [a], [r], name=f"{name}/act"))
        prev = r
    inits.append(numpy_helper.from_array(
        rng.standard_normal((4, 8, 1, 1)).astype(np.float32), "head.weight"))
    nodes.append(helper.make_node("Conv", [prev, "head.weight"], ["y"], name="head",
                                  kernel_shape=[1, 1]))
    g = helper.make_graph(nodes, "net", [helper.make_tensor_value_info(
        "x", TensorProto.FLOAT, ["N", 3, H, W])], [helper.make_tensor_value_info(
            "y", TensorProto.FLOAT, None)], inits)
    return helper.make_model(g, opset_imports=[helper.make_opsetid("", 19)])


@pytest.fixture(scope="module")
def camera(woodscape):
    return woodscape.resized(W, H)


def folded(runtime: str, camera) -> tuple[onnx.ModelProto, onnx.ModelProto, rectonnx.Report]:
    report = rectonnx.Report()
    mine = rectonnx.rewrite(network(), camera, kernels=True, target=runtime, report=report)
    return mine, rectonnx.rewrite(network(), camera), report


def epilogue_ops(model: onnx.ModelProto) -> set[str]:
    """The layers ("<layer>/...") whose affine or activation ops are still in the model."""
    return {n.name.split("/")[0] for n in model.graph.node
            if n.op_type in EPILOGUE_OPS and "/" in n.name}


@pytest.mark.parametrize("runtime", ["onnxruntime", "openvino"])
def test_what_follows_a_rect_conv_folds_and_the_model_computes_the_same(request, camera,
                                                                         runtime):
    request.getfixturevalue("ort_kernels" if runtime == "onnxruntime" else "ov_kernels")
    mine, standard, report = folded(runtime, camera)
    fused = [r.name for r in report.converted if r.formulation == "RectConv"]
    assert {"dw3", "dw5"} <= set(fused), report.converted  # the stem: its table's choice
    assert epilogue_ops(mine) == {name for name, *_ in LAYERS} - set(fused)
    assert epilogue_ops(standard) == {name for name, *_ in LAYERS}
    acts = {n.name: onnx.helper.get_attribute_value(a).decode() for n in mine.graph.node
            if n.op_type == "RectConv" for a in n.attribute if a.name == "activation"}
    want = {"stem": "Relu", "dw3": "HardSwish", "dw5": "HardSwish"}
    assert acts == {k: v for k, v in want.items() if k in fused}
    ops = {"bn": 1, "muladd": 2}
    n = sum(ops[aff] + (4 if act == "spelt" else 1) for name, *_, aff, act in LAYERS
            if name in fused)
    step = next(p for p in report.passes if p.name == "fold-epilogue")
    assert step.changed and step.what == (
        f"{n} ops folded into {len(fused)} RectConvs ({len(fused)} activations among them)")
    x = np.random.default_rng(2).random((2, 3, H, W), dtype=np.float32)
    a = open_session(standard).run({"x": x})["y"]
    b = open_session(mine, runtime).run({"x": x})["y"]
    assert relative_error(b, a) <= TOL


def test_check_passes_a_folded_model(ort_kernels, camera, tmp_path):
    src, out = tmp_path / "net.onnx", tmp_path / "k.onnx"
    onnx.save(network(), src)
    rectonnx.save_model(folded("onnxruntime", camera)[0], out)
    res = rectonnx.check(src, camera, out, use_torch=False)
    assert res.ok, [i for i in res.items if not i.ok]
    checked = {i.name for i in res.items if i.what.startswith("RectConv vs")}
    assert {"dw3", "dw5"} <= checked
    # a RectConv whose activation is not the one folded into it fails its layer's check
    bad = onnx.load(out)
    n = next(n for n in bad.graph.node if n.name == "dw3")
    next(a for a in n.attribute if a.name == "activation").s = b"Relu"
    onnx.save(bad, out)
    res = rectonnx.check(src, camera, out, use_torch=False)
    bad_items = [i for i in res.items if not i.ok]
    assert [(i.name, i.detail) for i in bad_items] == [("kernel nodes", "dw3")]


def test_fold_epilogue_off_keeps_them(ort_kernels, camera):
    report = rectonnx.Report()
    model = rectonnx.rewrite(network(), camera, kernels=True, fold_epilogue=False,
                             report=report)
    assert epilogue_ops(model) == {name for name, *_ in LAYERS}
    assert not next(p for p in report.passes if p.name == "fold-epilogue").changed


def test_without_kernels_nothing_is_folded(camera):
    report = rectonnx.Report()
    model = rectonnx.rewrite(network(), camera, report=report)
    assert not [n for n in model.graph.node if n.domain == DOMAIN]
    step = next(p for p in report.passes if p.name == "fold-epilogue")
    assert not step.changed
