"""Structural validation of an input model, before the pass touches it.

A model that is not well-formed ONNX must be refused with a message naming the node, not
crash the trace half-way. `onnx.checker.check_model` would do it but also refuses valid
models over details the pass does not care about (value infos without a shape), so this
checks only what the pass relies on: every default-domain node against its operator
schema (input counts, attribute names and types), every value defined before it is read
and defined once, and every initializer's data matching its dims.
"""

from __future__ import annotations

import numpy as np
import onnx
from onnx import checker, helper

from ..errors import RectonnxError

_TYPED_FIELDS = ("float_data", "int32_data", "int64_data", "double_data", "uint64_data")


def _initializer_size_ok(t: onnx.TensorProto) -> bool:
    if t.data_location == onnx.TensorProto.EXTERNAL or t.data_type == onnx.TensorProto.STRING:
        return True
    if any(d < 0 for d in t.dims):
        return False
    n = int(np.prod(t.dims, dtype=np.int64)) if len(t.dims) else 1
    if t.HasField("raw_data"):
        try:
            itemsize = np.dtype(helper.tensor_dtype_to_np_dtype(t.data_type)).itemsize
        except (KeyError, TypeError, ValueError):
            return False
        if t.data_type in (onnx.TensorProto.INT4, onnx.TensorProto.UINT4):
            return len(t.raw_data) == (n + 1) // 2
        return len(t.raw_data) == n * itemsize
    count = max((len(getattr(t, f)) for f in _TYPED_FIELDS), default=0)
    if t.data_type in (onnx.TensorProto.COMPLEX64, onnx.TensorProto.COMPLEX128):
        count //= 2
    return count in (n, 0) if n == 0 else count == n


def _bad_string(msg, path: str = "model") -> str | None:
    """The path of the first text field that is not valid UTF-8 (protobuf hands such a
    field back as bytes, which later breaks serialisation), or None."""
    from google.protobuf.descriptor import FieldDescriptor as F

    if isinstance(msg, onnx.TensorProto):  # never materialise raw_data (it may be GBs)
        texts = [msg.name, msg.doc_string, *(e.key for e in msg.external_data),
                 *(e.value for e in msg.external_data)]
        return f"{path}.name" if any(isinstance(t, bytes) for t in texts) else None
    for field, value in msg.ListFields():
        repeated = field.is_repeated if hasattr(field, "is_repeated") else \
            field.label == F.LABEL_REPEATED
        values = value if repeated else [value]
        if field.type == F.TYPE_STRING:
            if any(isinstance(v, bytes) for v in values):
                return f"{path}.{field.name}"
        elif field.type == F.TYPE_MESSAGE:
            for i, v in enumerate(values):
                if (bad := _bad_string(v, f"{path}.{field.name}[{i}]")) is not None:
                    return bad
    return None


def validate_model(model: onnx.ModelProto, where: str = "model") -> None:
    """Raise RectonnxError on the first structural problem of the model's main graph."""
    if (bad := _bad_string(model)) is not None:
        raise RectonnxError(f"{where}: text field {bad} is not valid UTF-8 (corrupt file?)")
    g = model.graph
    ctx = checker.C.CheckerContext()
    try:
        ctx.ir_version = model.ir_version or onnx.IR_VERSION
        ctx.opset_imports = {o.domain or "": int(o.version) for o in model.opset_import}
    except (TypeError, ValueError, OverflowError) as e:  # out of the checker's int range
        raise RectonnxError(f"{where}: its IR version {model.ir_version} or opset versions "
                            f"{[int(o.version) for o in model.opset_import]} are not valid "
                            "(corrupt file?)") from e
    lex = checker.C.LexicalScopeContext()
    known = {i.name for i in g.initializer} | {i.name for i in g.input}
    for t in g.initializer:
        if not _initializer_size_ok(t):
            raise RectonnxError(f"{where}: initializer '{t.name}' holds data that does not "
                                f"match its dims {list(t.dims)}")
    names: set[str] = set()
    for k, node in enumerate(g.node):
        label = f"node '{node.name or f'#{k}'}' ({node.op_type})"
        if node.name and node.name in names:
            raise RectonnxError(f"{where}: {label}: another node has the same name (model is "
                                "invalid; onnxruntime refuses it too); give each node its own "
                                "name")
        names.add(node.name)
        for v in node.input:
            if v and v not in known:
                raise RectonnxError(f"{where}: {label} reads '{v}', which no earlier node, "
                                    "graph input or initializer defines (model is invalid or "
                                    "not topologically sorted)")
        has_subgraph = any(a.type in (onnx.AttributeProto.GRAPH, onnx.AttributeProto.GRAPHS)
                           for a in node.attribute)
        # (a subgraph may read outer values, which check_node would need a scope for)
        if node.domain in ("", "ai.onnx") and not has_subgraph:
            try:
                checker.check_node(node, ctx, lex)
            except (checker.ValidationError, onnx.onnx_cpp2py_export.checker.ValidationError,
                    RuntimeError, ValueError) as e:
                msg = " ".join(str(e).split())
                raise RectonnxError(f"{where}: {label} is not valid ONNX: {msg[:200]}") from e
        for v in node.output:
            if v and v in known:
                raise RectonnxError(f"{where}: {label} defines '{v}', which is already "
                                    "defined (model is invalid)")
            if v:
                known.add(v)
    for o in g.output:
        if o.name not in known:
            raise RectonnxError(f"{where}: graph output '{o.name}' is not computed by any node")
