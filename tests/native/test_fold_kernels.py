"""`rewrite --kernels` folds the per-channel ops after a RectConv (a BatchNormalization; a
Mul and an Add by per-channel constants, as Paddle exports write batch norm) into its weight
and bias (graph/fold.py): the model has none of them left after its RectConvs, its report
says how many were folded, and it computes what the standard rewrite (which keeps them)
computes, within 1e-4 of the output's scale, in onnxruntime and in OpenVINO (the
channels-last form); `check` passes it (its kernel layers compared at their folded weights).
"""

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
LAYERS = [  # name, in, out, kernel, stride, group, what follows (bn / muladd)
    ("stem", 3, 8, 7, 2, 1, "muladd"),
    ("dw3", 8, 8, 3, 1, 8, "bn"),
    ("dw5", 8, 8, 5, 1, 8, "muladd"),
]


def network() -> onnx.ModelProto:
    rng = np.random.default_rng(1)
    nodes, inits, prev = [], [], "x"
    for name, c, o, k, s, g, after in LAYERS:
        w = (rng.standard_normal((o, c // g, k, k)) / np.sqrt(c // g * k * k)).astype(
            np.float32)
        inits.append(numpy_helper.from_array(w, f"{name}.weight"))
        nodes.append(helper.make_node("Conv", [prev, f"{name}.weight"], [f"{name}_c"],
                                      name=name, kernel_shape=[k, k], strides=[s, s],
                                      pads=[k // 2] * 4, group=g))
        if after == "bn":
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
        nodes.append(helper.make_node("Relu", [f"{name}_a"], [f"{name}_r"],
                                      name=f"{name}/relu"))
        prev = f"{name}_r"
    nodes[-1].output[0] = "y"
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


def after_rect_convs(model: onnx.ModelProto) -> list[str]:
    """The op types that read a RectConv's output (through the channels-last Transpose)."""
    readers: dict[str, list[onnx.NodeProto]] = {}
    for n in model.graph.node:
        for i in n.input:
            readers.setdefault(i, []).append(n)
    out = []
    for n in model.graph.node:
        if n.op_type == "RectConv":
            nxt = readers.get(n.output[0], [])
            if nxt and nxt[0].op_type == "Transpose":
                nxt = readers.get(nxt[0].output[0], [])
            out += [r.op_type for r in nxt]
    return out


@pytest.mark.parametrize("runtime", ["onnxruntime", "openvino"])
def test_the_per_channel_ops_after_rect_convs_fold_and_the_model_computes_the_same(
        request, camera, runtime):
    request.getfixturevalue("ort_kernels" if runtime == "onnxruntime" else "ov_kernels")
    mine, standard, report = folded(runtime, camera)
    fused = [r.name for r in report.converted if r.formulation == "RectConv"]
    assert {"dw3", "dw5"} <= set(fused), report.converted  # the stem: its table's choice
    assert after_rect_convs(mine) == ["Relu"] * len(fused)
    ops = {"bn": 1, "muladd": 2}
    kept = {n.name.split("/")[0] for n in mine.graph.node if n.op_type in (
        "BatchNormalization", "Mul", "Add")}
    assert kept == {name for name, *_ in LAYERS} - set(fused)
    step = next(p for p in report.passes if p.name == "fold-affine")
    n = sum(ops[a] for name, *_, a in LAYERS if name in fused)
    assert step.changed and step.what == f"{n} per-channel ops folded into {len(fused)} RectConvs"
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
    assert {i.name for i in res.items if i.what.startswith("RectConv vs")} == {
        name for name, *_ in LAYERS}


def test_fold_affine_off_keeps_them(ort_kernels, camera):
    report = rectonnx.Report()
    model = rectonnx.rewrite(network(), camera, kernels=True, fold_affine=False,
                             report=report)
    assert {"BatchNormalization", "Mul", "Add"} <= {n.op_type for n in model.graph.node}
    assert not next(p for p in report.passes if p.name == "fold-affine").changed


def test_without_kernels_nothing_is_folded(camera):
    report = rectonnx.Report()
    model = rectonnx.rewrite(network(), camera, report=report)
    assert not [n for n in model.graph.node if n.domain == DOMAIN]
    step = next(p for p in report.passes if p.name == "fold-affine")
    assert not step.changed
