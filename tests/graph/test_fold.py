"""graph/fold.py: a per-channel BatchNormalization / Mul / Add / Sub after a RectConv folds
into its weight and bias (W * s, b * s + t, computed here independently), along a chain and
through the channels-last form's Transpose back, and the activation after them becomes the
RectConv's activation attribute (each operator, and HardSwish as exporters spell it out);
nothing else folds (a second reader, a graph output, a per-pixel or non-constant operand,
the RectConv as Sub's subtrahend, a BatchNormalization in training mode, an x * HardSigmoid(x)
that is not HardSwish), and a weight another node shares stays as it was. The folded graphs'
numbers are compared in both runtimes in tests/native/test_fold_kernels.py."""

from __future__ import annotations

import numpy as np
import onnx
import onnx_ir as ir
import pytest
from onnx import TensorProto, helper, numpy_helper

from rectonnx.graph.fold import fold_rect_conv_epilogues
from rectonnx.graph.kernel_ops import DOMAIN, RECT_CONV

OUT, C, K, H, W = 4, 3, 3, 6, 7
RNG = np.random.default_rng(0)
WEIGHT = RNG.standard_normal((OUT, C, K, K)).astype(np.float32)
BIAS = RNG.standard_normal(OUT).astype(np.float32)
BN = {n: RNG.uniform(0.5, 1.5, OUT).astype(np.float32) for n in ("scale", "B", "mean", "var")}
MUL = RNG.uniform(0.5, 2.0, (1, OUT, 1, 1)).astype(np.float32)
ADD = RNG.standard_normal((OUT, 1, 1)).astype(np.float32)
SUB = np.array([0.25], np.float32)


def model(after: list[onnx.NodeProto], extra: list[onnx.TensorProto] = (),
          channels_last: bool = False, bias: bool = True, outputs=("y",),
          also: list[onnx.NodeProto] = ()) -> ir.Model:
    """x -> RectConv -> (Transpose back, channels_last) -> `after` -> y."""
    inits = [numpy_helper.from_array(WEIGHT, "w"),
             numpy_helper.from_array(np.zeros((1, 2 * K * K, H, W), np.float32), "off"),
             *[numpy_helper.from_array(v, f"bn.{k}") for k, v in BN.items()],
             numpy_helper.from_array(MUL, "mul"), numpy_helper.from_array(ADD, "add"),
             numpy_helper.from_array(SUB, "sub"), *extra]
    if bias:
        inits.append(numpy_helper.from_array(BIAS, "b"))
    rc = helper.make_node(RECT_CONV, ["x", "w", "off"] + (["b"] if bias else []), ["r"],
                          name="conv", domain=DOMAIN, kernel_shape=[K, K], pads=[1] * 4,
                          channels_last=int(channels_last))
    nodes = [rc]
    if channels_last:
        nodes.append(helper.make_node("Transpose", ["r"], ["r_nchw"], name="conv/back",
                                      perm=[0, 3, 1, 2]))
    nodes += [*after, *also]
    g = helper.make_graph(
        nodes, "g", [helper.make_tensor_value_info("x", TensorProto.FLOAT, [1, C, H, W])],
        [helper.make_tensor_value_info(o, TensorProto.FLOAT, None) for o in outputs], inits)
    m = helper.make_model(g, opset_imports=[helper.make_opsetid("", 19),
                                            helper.make_opsetid(DOMAIN, 1)])
    return ir.serde.deserialize_model(m)


def bn(src: str, dst: str, **kw) -> onnx.NodeProto:
    return helper.make_node("BatchNormalization", [src, *(f"bn.{k}" for k in BN)], [dst],
                            name="bn", epsilon=1e-3, **kw)


def node(m: ir.Model, name: str) -> ir.Node:
    return next(n for n in m.graph if n.name == name)


def const(v: ir.Value) -> np.ndarray:
    return ir.convenience.get_const_tensor(v).numpy()


def expected(ops: list[str], bias: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """W * s and b * s + t for the ops in order, in float64 from the constants above."""
    s, t = np.ones(OUT), BIAS.astype(np.float64) if bias else np.zeros(OUT)
    for op in ops:
        if op == "bn":
            k = {n: v.astype(np.float64) for n, v in BN.items()}
            a = k["scale"] / np.sqrt(k["var"] + 1e-3)
            s, t = s * a, t * a + k["B"] - k["mean"] * a
        elif op == "mul":
            s, t = s * MUL.ravel(), t * MUL.ravel()
        elif op == "add":
            t = t + ADD.ravel()
        elif op == "sub":
            t = t - SUB[0]
    return WEIGHT * s[:, None, None, None], t


def test_a_chain_of_per_channel_ops_folds_into_the_weight_and_bias():
    m = model([bn("r", "a"), helper.make_node("Mul", ["mul", "a"], ["b2"], name="mul"),
               helper.make_node("Add", ["b2", "add"], ["c"], name="add"),
               helper.make_node("Sub", ["c", "sub"], ["d"], name="sub"),
               helper.make_node("Relu", ["d"], ["e"], name="relu"),
               helper.make_node("Neg", ["e"], ["y"], name="neg")])
    done = fold_rect_conv_epilogues(m.graph, set())
    assert [(f.rect_conv, f.ops, f.activation) for f in done] == [
        ("conv", ("bn", "mul", "add", "sub", "relu"), "Relu")]
    assert [n.op_type for n in m.graph] == [RECT_CONV, "Neg"]
    rc = node(m, "conv")
    assert node(m, "neg").inputs[0] is rc.outputs[0]
    assert rc.attributes["activation"].value == "Relu"
    w, b = expected(["bn", "mul", "add", "sub"])
    np.testing.assert_allclose(const(rc.inputs[1]), w, rtol=1e-6)
    np.testing.assert_allclose(const(rc.inputs[3]), b, rtol=1e-6, atol=1e-6)


def test_a_rect_conv_without_bias_gains_one():
    m = model([helper.make_node("Add", ["r", "add"], ["y0"], name="add"),
               helper.make_node("Relu", ["y0"], ["y"], name="relu")], bias=False)
    assert fold_rect_conv_epilogues(m.graph, set())
    rc = node(m, "conv")
    assert len(rc.inputs) == 4
    np.testing.assert_allclose(const(rc.inputs[3]), expected(["add"], bias=False)[1])


def test_the_channels_last_form_folds_after_its_transpose_back():
    m = model([bn("r_nchw", "a"), helper.make_node("Relu", ["a"], ["y"], name="relu")],
              channels_last=True)
    assert [f.ops for f in fold_rect_conv_epilogues(m.graph, set())] == [("bn",)]
    assert [n.op_type for n in m.graph] == [RECT_CONV, "Transpose", "Relu"]
    assert node(m, "relu").inputs[0] is node(m, "conv/back").outputs[0]
    np.testing.assert_allclose(const(node(m, "conv").inputs[1]), expected(["bn"])[0],
                               rtol=1e-6)


PIXEL = numpy_helper.from_array(np.ones((1, 1, H, W), np.float32), "pixel")


@pytest.mark.parametrize("case", [
    "two readers", "graph output", "per pixel", "not constant", "subtrahend", "training"])
def test_what_is_not_a_per_channel_op_on_the_rect_conv_alone_stays(case):
    relu = helper.make_node("Relu", ["a"], ["y"], name="relu")
    kw: dict = {}
    if case == "two readers":
        after = [bn("r", "a"), relu]
        kw = {"also": [helper.make_node("Neg", ["r"], ["z"], name="neg")],
              "outputs": ("y", "z")}
    elif case == "graph output":
        after = [helper.make_node("Relu", ["r"], ["y"], name="relu")]
        kw = {"outputs": ("y", "r")}
    elif case == "per pixel":
        after = [helper.make_node("Mul", ["r", "pixel"], ["a"], name="mul"), relu]
        kw = {"extra": [PIXEL]}
    elif case == "not constant":
        after = [helper.make_node("Mul", ["r", "x"], ["a"], name="mul"), relu]
    elif case == "subtrahend":
        after = [helper.make_node("Sub", ["sub", "r"], ["a"], name="sub"), relu]
    else:
        after = [helper.make_node("BatchNormalization", ["r", *(f"bn.{k}" for k in BN)],
                                  ["a"], name="bn", training_mode=1), relu]
    m = model(after, **kw)
    before = [n.op_type for n in m.graph]
    assert fold_rect_conv_epilogues(m.graph, set()) == []
    assert [n.op_type for n in m.graph] == before
    np.testing.assert_array_equal(const(node(m, "conv").inputs[1]), WEIGHT)


def test_a_weight_another_node_reads_is_left_to_it():
    m = model([bn("r", "a"), helper.make_node("Relu", ["a"], ["y"], name="relu")],
              also=[helper.make_node("Identity", ["w"], ["w_copy"], name="keep")],
              outputs=("y", "w_copy"))
    assert fold_rect_conv_epilogues(m.graph, set())
    np.testing.assert_array_equal(const(node(m, "keep").inputs[0]), WEIGHT)
    assert node(m, "conv").inputs[1] is not node(m, "keep").inputs[0]


SIX = numpy_helper.from_array(np.array(6.0, np.float32), "six")
THREE = numpy_helper.from_array(np.array(3.0, np.float32), "three")
ZERO = numpy_helper.from_array(np.array(0.0, np.float32), "zero")
SIXTH = numpy_helper.from_array(np.array(1 / 6, np.float32), "sixth")
LOW = numpy_helper.from_array(np.array(-0.5, np.float32), "low")


def spelt_out(gate: list[onnx.NodeProto], last: onnx.NodeProto) -> list[onnx.NodeProto]:
    return [*gate, helper.make_node("Mul", ["r", "g"], ["p"], name="times"), last,
            helper.make_node("Neg", ["h"], ["y"], name="neg")]


ACTIVATION_CASES = {  # after the RectConv, -> h; what the RectConv's activation becomes
    "Relu": ([helper.make_node("Relu", ["r"], ["h"])], "Relu", []),
    "LeakyRelu": ([helper.make_node("LeakyRelu", ["r"], ["h"], alpha=0.3)], "LeakyRelu",
                  [0.3]),
    "Clip": ([helper.make_node("Clip", ["r", "low", "six"], ["h"])], "Clip", [-0.5, 6.0]),
    "Clip with no min": ([helper.make_node("Clip", ["r", "", "six"], ["h"])], "Clip",
                         [-float(np.finfo(np.float32).max), 6.0]),
    "HardSigmoid": ([helper.make_node("HardSigmoid", ["r"], ["h"], alpha=0.25, beta=0.4)],
                    "HardSigmoid", [0.25, 0.4]),
    "HardSwish": ([helper.make_node("HardSwish", ["r"], ["h"])], "HardSwish", []),
}


@pytest.mark.parametrize("case", list(ACTIVATION_CASES))
def test_the_activation_after_a_rect_conv_becomes_its_attribute(case):
    nodes, name, params = ACTIVATION_CASES[case]
    m = model([*nodes, helper.make_node("Neg", ["h"], ["y"], name="neg")],
              extra=[SIX, LOW])
    (f,) = fold_rect_conv_epilogues(m.graph, set())
    assert f.activation == name and f.ops == (nodes[0].name or nodes[0].op_type,)
    rc = node(m, "conv")
    assert rc.attributes["activation"].value == name
    got = rc.attributes.get("activation_params")
    np.testing.assert_allclose(list(got.value) if got is not None else [], params, rtol=1e-6)
    assert [n.op_type for n in m.graph] == [RECT_CONV, "Neg"]
    np.testing.assert_array_equal(const(rc.inputs[1]), WEIGHT)  # no affine: weight kept


@pytest.mark.parametrize("spelling", ["x * HardSigmoid(x)", "x * Clip(x + 3, 0, 6) / 6",
                                      "x * Clip(x + 3, 0, 6) * (1/6)"])
def test_hard_swish_spelt_out_is_hard_swish(spelling):
    if spelling == "x * HardSigmoid(x)":
        nodes = [helper.make_node("HardSigmoid", ["r"], ["g"], name="gate", alpha=1 / 6,
                                  beta=0.5),
                 helper.make_node("Mul", ["r", "g"], ["h"], name="times"),
                 helper.make_node("Neg", ["h"], ["y"], name="neg")]
    else:
        gate = [helper.make_node("Add", ["r", "three"], ["a3"], name="plus3"),
                helper.make_node("Clip", ["a3", "zero", "six"], ["g"], name="relu6")]
        last = helper.make_node("Div", ["p", "six"], ["h"], name="over6") if "/ 6" in \
            spelling else helper.make_node("Mul", ["p", "sixth"], ["h"], name="over6")
        nodes = spelt_out(gate, last)
    m = model(nodes, extra=[SIX, THREE, ZERO, SIXTH])
    (f,) = fold_rect_conv_epilogues(m.graph, set())
    assert f.activation == "HardSwish"
    assert [n.op_type for n in m.graph] == [RECT_CONV, "Neg"]
    assert node(m, "neg").inputs[0] is node(m, "conv").outputs[0]


@pytest.mark.parametrize("case", ["not HardSwish's gate", "an activation as graph output",
                                  "a bound not constant"])
def test_what_is_not_an_activation_of_the_rect_conv_alone_stays(case):
    kw: dict = {"extra": [SIX, LOW]}
    if case == "not HardSwish's gate":  # x * HardSigmoid(x) at HardSigmoid's own defaults
        after = [helper.make_node("HardSigmoid", ["r"], ["g"], name="gate"),
                 helper.make_node("Mul", ["r", "g"], ["y"], name="times")]
    elif case == "an activation as graph output":
        after = [helper.make_node("Relu", ["r"], ["y"], name="relu")]
    else:
        after = [helper.make_node("Clip", ["r", "x", "six"], ["y"], name="clip")]
    m = model(after, **kw)
    before = [n.op_type for n in m.graph]
    assert fold_rect_conv_epilogues(m.graph, set()) == []
    assert [n.op_type for n in m.graph] == before
    assert node(m, "conv").attributes.get("activation") is None
