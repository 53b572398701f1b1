"""Folding a per-channel affine op into the RectConv before it (--kernels).

onnxruntime folds a Conv's following BatchNormalization, or a Mul and an Add by per-channel
constants (how Paddle exports write batch norm), into the Conv's weight and bias; it cannot
do that for a custom op, so after a RectConv each runs as its own pass over the tensor in
NCHW (PP-OCRv4 --kernels: 14 RectConvs followed by a Mul and an Add, one by a
BatchNormalization). `fold_channel_affine` does the same folding on the rewritten graph:

    y = RectConv(x; W, b) * s + t   ->   RectConv(x; W * s, b * s + t)

for a consumer that is the RectConv's only one (through the Transpose back to NCHW of the
channels-last form, graph/emit_kernels.py) and not a graph output: BatchNormalization
(inference: s = scale / sqrt(var + epsilon), t = B - mean * s), Mul or Add by a constant of
one value per output channel (or one value), Sub of such a constant, repeated along a chain.
The new weight and bias are computed in float64 and stored in float32, as the runtime's own
fold does; the result equals the unfolded graph's to float32 round-off (tested). Weights
shared with another node are not changed: the RectConv gets its own.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import onnx_ir as ir

from .emit import const
from .kernel_ops import DOMAIN, RECT_CONV
from .nodes import attr_ints, input_const

FOLDABLE = ("BatchNormalization", "Mul", "Add", "Sub")


@dataclass(frozen=True)
class Folded:
    """One RectConv and the ops folded into it, in order (their names)."""

    rect_conv: str
    ops: tuple[str, ...]


def _only_user(v: ir.Value, graph: ir.Graph) -> ir.Node | None:
    """The one node that reads `v`, where `v` is no graph output and read once."""
    if v in graph.outputs:
        return None
    users = v.uses()
    if len(users) != 1:
        return None
    return users[0].node


def _per_channel(c: np.ndarray | None, o: int) -> np.ndarray | None:
    """A constant broadcast over an NCHW tensor of `o` channels as one value per channel
    (shape (), (1,), (o, 1, 1), (1, o, 1, 1), ...), float64; else None."""
    if c is None or c.dtype != np.float32 or c.ndim > 4:
        return None
    c4 = c.reshape((1,) * (4 - c.ndim) + c.shape)
    if c4.shape[0] != 1 or c4.shape[2:] != (1, 1) or c4.shape[1] not in (1, o):
        return None
    return np.broadcast_to(c4[0, :, 0, 0].astype(np.float64), (o,))


def _vector(c: np.ndarray | None, o: int) -> np.ndarray | None:
    """A BatchNormalization parameter: float32 of shape (o,), as float64; else None."""
    if c is None or c.dtype != np.float32 or c.shape != (o,):
        return None
    return c.astype(np.float64)


def _affine(node: ir.Node, y: ir.Value, o: int) -> tuple[np.ndarray, np.ndarray] | None:
    """(s, t) with node(y) = y * s + t per channel, where `node` is one of FOLDABLE reading
    `y` and its other inputs constants; else None."""
    op = node.op_type if node.domain in ("", "ai.onnx") else ""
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
        if st is None:
            break
        s, b = s * st[0], b * st[0] + st[1]
        ops.append(n)
        cur = n.outputs[0]
    return y, ops, (s, b)


def fold_channel_affine(graph: ir.Graph, taken: set[str]) -> list[Folded]:
    """Fold every chain of per-channel affine ops after a RectConv of `graph` into its
    weight and bias (module docstring); what was folded, per RectConv."""
    done = []
    for rc in list(graph):
        if rc.op_type != RECT_CONV or rc.domain != DOMAIN:
            continue
        w = input_const(rc, 1)
        if w is None or w.dtype != np.float32 or w.ndim != 4:
            continue
        o = w.shape[0]
        y, ops, st = _chain(graph, rc, o)
        if not ops:
            continue
        s, t = st
        has_bias = len(rc.inputs) > 3 and rc.inputs[3] is not None
        b = input_const(rc, 3) if has_bias else None
        if has_bias and b is None:
            continue  # a bias that is not a constant
        b64 = np.zeros(o) if b is None else b.astype(np.float64)
        nw = (w.astype(np.float64) * s[:, None, None, None]).astype(np.float32)
        nb = (b64 * s + t).astype(np.float32)
        base = rc.name or "rect_conv"
        rc.replace_input_with(1, const(graph, nw, taken, f"{base}.weight_folded"))
        bias = const(graph, nb, taken, f"{base}.bias_folded")
        if len(rc.inputs) < 4:
            rc.resize_inputs(4)
        rc.replace_input_with(3, bias)
        last = ops[-1].outputs[0]
        ir.convenience.replace_all_uses_with(last, y)
        for n in reversed(ops):
            graph.remove(n, safe=True)
        done.append(Folded(rc.name, tuple(n.name or n.op_type for n in ops)))
    return done
