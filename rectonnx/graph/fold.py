"""Folding what follows a RectConv into it (--kernels): the per-channel affine ops and the
activation a runtime folds into its own Conv, but cannot into a custom op.

onnxruntime folds a Conv's following BatchNormalization, or a Mul and an Add by per-channel
constants (how Paddle exports write batch norm), into the Conv's weight and bias, and fuses
the activation after it into the Conv's loop; after a RectConv each would run as its own
pass over the tensor in NCHW (PP-OCRv4 --kernels: 14 RectConvs followed by a Mul, an Add
and the four ops of a HardSwish). `fold_rect_conv_epilogues` does the same on the rewritten
graph, for ops read by the RectConv alone (through the Transpose back to NCHW of the
channels-last form, graph/emit_kernels.py) and no graph output:

- **affine**, a chain of BatchNormalization (inference: s = scale / sqrt(var + epsilon),
  t = B - mean * s), Mul or Add by a constant of one value per output channel (or one
  value), Sub of such a constant: y * s + t folds into the weight and bias,
  RectConv(x; W * s, b * s + t), computed in float64 and stored in float32 as the runtime's
  own fold does; a weight another node shares is left to it (the RectConv gets its own);
- then one **activation**, which the kernel applies to its outputs (its `activation` and
  `activation_params` attributes, native/core/include/rectonnx/kernels.h): Relu, LeakyRelu,
  Clip (constant bounds), HardSigmoid, HardSwish, and HardSwish as exporters spell it out:
  x * HardSigmoid(x) (alpha 1/6, beta 1/2) and x * Clip(x + 3, 0, 6) / 6.

The result equals the unfolded graph's to float32 round-off (tested in both runtimes).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import onnx_ir as ir

from .emit import const
from .kernel_ops import DOMAIN, RECT_CONV
from .nodes import attr_ints, input_const

FOLDABLE = ("BatchNormalization", "Mul", "Add", "Sub")
_F32_MAX = float(np.finfo(np.float32).max)  # a Clip bound not given


@dataclass(frozen=True)
class Folded:
    """One RectConv, the ops folded into it in order (their names), and the activation it
    now applies ("" none)."""

    rect_conv: str
    ops: tuple[str, ...]
    activation: str = ""


def _only_user(v: ir.Value, graph: ir.Graph) -> ir.Node | None:
    """The one node that reads `v`, where `v` is no graph output and read once."""
    readers = _readers(v, graph)
    return readers[0] if readers is not None and len(readers) == 1 else None


def _per_channel(c: np.ndarray | None, o: int) -> np.ndarray | None:
    """A constant broadcast over an NCHW tensor of `o` channels as one value per channel
    (shape (), (1,), (o, 1, 1), (1, o, 1, 1), ...), float64; else None."""
    if c is None or c.dtype != np.float32 or c.ndim > 4:
        return None
    c4 = c.reshape((1,) * (4 - c.ndim) + c.shape)
    if c4.shape[0] != 1 or c4.shape[2:] != (1, 1) or c4.shape[1] not in (1, o):
        return None
    return np.broadcast_to(c4[0, :, 0, 0].astype(np.float64), (o,))


def _op(node: ir.Node) -> str:
    return node.op_type if node.domain in ("", "ai.onnx") else ""


def _scalar(node: ir.Node, i: int) -> float | None:
    """Input i of `node` as one float constant, else None."""
    c = input_const(node, i)
    if c is None or c.size != 1 or c.dtype.kind != "f":
        return None
    return float(c.reshape(()))


def _readers(v: ir.Value, graph: ir.Graph) -> list[ir.Node] | None:
    """The nodes that read `v` (each once), None where `v` is a graph output."""
    if v in graph.outputs:
        return None
    nodes = [u.node for u in v.uses()]
    return nodes if len({id(n) for n in nodes}) == len(nodes) else None


def _other(node: ir.Node, v: ir.Value) -> int | None:
    """The index of the binary node's input that is not `v` (v read once), else None."""
    if len(node.inputs) != 2 or (node.inputs[0] is v) == (node.inputs[1] is v):
        return None
    return 1 if node.inputs[0] is v else 0


def _activation(graph: ir.Graph, y: ir.Value):
    """(name, params, nodes, output) of one activation of y read by nothing else (module
    docstring) whose output is no graph output, else None."""
    found = _activation_nodes(graph, y)
    if found is None or found[3] in graph.outputs:
        return None
    return found


def _activation_nodes(graph: ir.Graph, y: ir.Value):
    readers = _readers(y, graph)
    if not readers:
        return None
    if len(readers) == 1:
        n = readers[0]
        op = _op(n)
        if op in ("Relu", "HardSwish") and n.inputs[0] is y:
            return op, [], [n], n.outputs[0]
        if op == "LeakyRelu" and n.inputs[0] is y:
            return op, [n.attributes.get_float("alpha", 0.01)], [n], n.outputs[0]
        if op == "HardSigmoid" and n.inputs[0] is y:
            return op, [n.attributes.get_float("alpha", 0.2),
                        n.attributes.get_float("beta", 0.5)], [n], n.outputs[0]
        if op == "Clip" and n.inputs[0] is y:
            lo = _scalar(n, 1) if len(n.inputs) > 1 and n.inputs[1] is not None else -_F32_MAX
            hi = _scalar(n, 2) if len(n.inputs) > 2 and n.inputs[2] is not None else _F32_MAX
            if lo is None or hi is None or not lo <= hi:
                return None
            return op, [lo, hi], [n], n.outputs[0]
        return None
    if len(readers) != 2:
        return None
    return _hard_swish(graph, y, readers)


def _hard_swish(graph: ir.Graph, y: ir.Value, readers: list[ir.Node]):
    """HardSwish spelt out: y * HardSigmoid(y) (alpha 1/6, beta 1/2) or
    y * Clip(y + 3, 0, 6) / 6 (a Div by 6 or a Mul by 1/6), y read by those alone."""
    mul = next((n for n in readers if _op(n) == "Mul"), None)
    gate = next((n for n in readers if n is not mul), None)
    if mul is None or gate is None or _other(mul, y) is None:
        return None
    nodes: list[ir.Node] = []
    if _op(gate) == "HardSigmoid" and gate.inputs[0] is y:
        if not (np.isclose(gate.attributes.get_float("alpha", 0.2), 1 / 6, rtol=1e-6)
                and gate.attributes.get_float("beta", 0.5) == 0.5):
            return None
        nodes, g_out = [gate], gate.outputs[0]
    elif _op(gate) == "Add" and (k := _other(gate, y)) is not None and _scalar(gate, k) == 3:
        clip = _readers(gate.outputs[0], graph)
        if not clip or len(clip) != 1 or _op(clip[0]) != "Clip" or \
                clip[0].inputs[0] is not gate.outputs[0] or _scalar(clip[0], 1) != 0 or \
                _scalar(clip[0], 2) != 6:
            return None
        nodes, g_out = [gate, clip[0]], clip[0].outputs[0]
    else:
        return None
    if mul.inputs[_other(mul, y)] is not g_out or _readers(g_out, graph) != [mul]:
        return None
    out = mul.outputs[0]
    if _op(gate) == "Add":  # the / 6 after the product
        div = _readers(out, graph)
        if not div or len(div) != 1 or _other(div[0], out) is None:
            return None
        d, k = div[0], _other(div[0], out)
        by = _scalar(d, k)
        if not ((_op(d) == "Div" and k == 1 and by == 6) or
                (_op(d) == "Mul" and by is not None and np.isclose(by, 1 / 6, rtol=1e-6))):
            return None
        nodes, out = [*nodes, mul, d], d.outputs[0]
    else:
        nodes = [*nodes, mul]
    return "HardSwish", [], nodes, out


def _vector(c: np.ndarray | None, o: int) -> np.ndarray | None:
    """A BatchNormalization parameter: float32 of shape (o,), as float64; else None."""
    if c is None or c.dtype != np.float32 or c.shape != (o,):
        return None
    return c.astype(np.float64)


def _affine(node: ir.Node, y: ir.Value, o: int) -> tuple[np.ndarray, np.ndarray] | None:
    """(s, t) with node(y) = y * s + t per channel, where `node` is one of FOLDABLE reading
    `y` and its other inputs constants; else None."""
    op = _op(node)
    if op == "BatchNormalization":
        if len(node.inputs) != 5 or node.inputs[0] is not y or any(
                v.uses() for v in node.outputs[1:]):
            return None
        if node.attributes.get_int("training_mode", 0) != 0:
            return None
        scale, bias, mean, var = (_vector(input_const(node, i), o) for i in range(1, 5))
        if scale is None or bias is None or mean is None or var is None:
            return None
        s = scale / np.sqrt(var + node.attributes.get_float("epsilon", 1e-5))
        return s, bias - mean * s
    if op not in ("Mul", "Add", "Sub") or len(node.inputs) != 2:
        return None
    at = 0 if node.inputs[0] is y else 1
    if node.inputs[1 - at] is y or (op == "Sub" and at != 0):
        return None
    c = _per_channel(input_const(node, 1 - at), o)
    if c is None:
        return None
    if op == "Mul":
        return c, np.zeros(o)
    return np.ones(o), (c if op == "Add" else -c)


def _chain(graph: ir.Graph, rc: ir.Node, o: int):
    """The RectConv's output as NCHW (its own, or the Transpose's of the channels-last
    form), the foldable ops after it in order, and their combined (s, t)."""
    y = rc.outputs[0]
    if rc.attributes.get_int("channels_last", 0):
        t = _only_user(y, graph)
        if t is None or t.op_type != "Transpose" or attr_ints(t, "perm", []) != [0, 3, 1, 2]:
            return y, [], None
        y = t.outputs[0]
    ops, s, b = [], np.ones(o), np.zeros(o)
    cur = y
    while (n := _only_user(cur, graph)) is not None:
        st = _affine(n, cur, o)
        if st is None or n.outputs[0] in graph.outputs:
            break
        s, b = s * st[0], b * st[0] + st[1]
        ops.append(n)
        cur = n.outputs[0]
    return y, ops, (s, b)


def fold_rect_conv_epilogues(graph: ir.Graph, taken: set[str]) -> list[Folded]:
    """Fold the per-channel affine ops and then the activation after every RectConv of
    `graph` into it (module docstring); what was folded, per RectConv."""
    done = []
    for rc in list(graph):
        if rc.op_type != RECT_CONV or rc.domain != DOMAIN or rc.attributes.get("activation"):
            continue
        w = input_const(rc, 1)
        if w is None or w.dtype != np.float32 or w.ndim != 4:
            continue
        o = w.shape[0]
        y, ops, st = _chain(graph, rc, o)
        has_bias = len(rc.inputs) > 3 and rc.inputs[3] is not None
        b = input_const(rc, 3) if has_bias else None
        if has_bias and b is None:
            ops = []  # a bias that is not a constant: no affine fold (an activation still)
        last = ops[-1].outputs[0] if ops else y
        act = _activation(graph, last)
        if not ops and act is None:
            continue
        base = rc.name or "rect_conv"
        if ops:
            s, t = st
            b64 = np.zeros(o) if b is None else b.astype(np.float64)
            nw = (w.astype(np.float64) * s[:, None, None, None]).astype(np.float32)
            nb = (b64 * s + t).astype(np.float32)
            rc.replace_input_with(1, const(graph, nw, taken, f"{base}.weight_folded"))
            if len(rc.inputs) < 4:
                rc.resize_inputs(4)
            rc.replace_input_with(3, const(graph, nb, taken, f"{base}.bias_folded"))
        removed = list(ops)
        if act is not None:
            name, params, nodes, last = act
            rc.attributes["activation"] = ir.AttrString("activation", name)
            if params:
                rc.attributes["activation_params"] = ir.AttrFloat32s("activation_params",
                                                                     params)
            removed += nodes
        ir.convenience.replace_all_uses_with(last, y)
        for n in reversed(removed):  # each read only by the ones after it
            graph.remove(n, safe=False)
        done.append(Folded(rc.name, tuple(n.name or n.op_type for n in removed),
                           act[0] if act is not None else ""))
    return done
