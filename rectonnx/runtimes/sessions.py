"""One way to run an ONNX model in each runtime rectonnx is tested on: onnxruntime's CPU
provider (a dependency) and OpenVINO's CPU plugin (the `[openvino]` extra). Both run the
model as written, in float32 (OpenVINO is told f32: on CPUs with bf16 or AMX it would
otherwise lower precision by itself), with a stated thread count, and optionally record the
time each node took, summed by op type.

OpenVINO reads ONNX DeformConv from 2026.5 on (2026.4 refused it), hence the floor.
A model with the native kernels' ops (domain "ai.rectonnx", docs/kernels.md) gets them
registered on its session by itself (kernels.py), or a one-line error saying how to build them.
"""

from __future__ import annotations

import json
import os
import re
import tempfile
from collections import defaultdict
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import onnx

from ..errors import RectonnxError
from .kernels import register_onnxruntime, register_openvino, uses_kernels

RUNTIMES = ("onnxruntime", "openvino")
OPENVINO_MIN = (2026, 5)  # the first release that reads ONNX DeformConv
INSTALL_OPENVINO = 'pip install "rectonnx[openvino]" (or: pip install "openvino>=2026.5")'


def _version_tuple(text: str) -> tuple[int, ...]:
    return tuple(int(v) for v in re.findall(r"\d+", text.split("-")[0])[:3])


def _openvino() -> Any:
    """The openvino module, or a RectonnxError saying how to install a version that reads
    DeformConv."""
    try:
        import openvino
    except ImportError:
        raise RectonnxError(f"--runtime openvino: OpenVINO is not installed; "
                            f"{INSTALL_OPENVINO}") from None
    have = getattr(openvino, "__version__", "0")
    if _version_tuple(have)[:2] < OPENVINO_MIN:
        raise RectonnxError(f"--runtime openvino: OpenVINO {have.split('-')[0]} is too old, "
                            f"DeformConv needs openvino >= {'.'.join(map(str, OPENVINO_MIN))}; "
                            f"{INSTALL_OPENVINO}")
    return openvino


def runtime_version(runtime: str) -> str:
    """The installed version of `runtime` (a RectonnxError if it cannot be used)."""
    _known(runtime)
    if runtime == "openvino":
        return _openvino().__version__.split("-")[0]
    import onnxruntime

    return onnxruntime.__version__


def _known(runtime: str) -> None:
    if runtime not in RUNTIMES:
        raise RectonnxError(f"--runtime: unknown runtime {runtime!r}; choose from "
                            f"{', '.join(RUNTIMES)}")


@dataclass
class Session:
    """A model opened in one runtime. `run` takes and returns numpy arrays by name; with
    `profile`, `op_times()` gives the milliseconds per op type summed over the runs since
    the session opened, and the number of runs they cover."""

    runtime: str
    input_names: list[str]
    output_names: list[str]
    _run: Any = field(repr=False)
    _op_times: Any = field(repr=False, default=None)

    def run(self, feeds: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        return self._run(feeds)

    def op_times(self) -> tuple[dict[str, float], int]:
        if self._op_times is None:
            raise RectonnxError("this session was opened without profile=True")
        return self._op_times()


def _model_source(model: onnx.ModelProto | bytes | str | Path) -> bytes | str:
    if isinstance(model, onnx.ModelProto):
        return model.SerializeToString()
    if isinstance(model, bytes):
        return model
    return str(model)


def open_session(model: onnx.ModelProto | bytes | str | Path, runtime: str = "onnxruntime",
                 *, threads: int | None = None, profile: bool = False,
                 static_shape: Sequence[int] | None = None) -> Session:
    """Open `model` (a proto, its bytes, or a path: a path keeps external data beside it)
    in `runtime` on the CPU. `threads` None: the runtime's default. `static_shape`
    (OpenVINO only): the model's input reshaped to this shape before it is compiled, as
    OpenVINO advises for its CPU plugin (a dynamic batch keeps it from folding layout
    changes, such as the Transposes around the kernels' channels-last ops)."""
    _known(runtime)
    if threads is not None and threads < 1:
        raise RectonnxError(f"--threads must be at least 1, got {threads}")
    if static_shape is not None and runtime != "openvino":
        raise RectonnxError("a static input shape is OpenVINO's (Model.reshape); "
                            f"{runtime} runs the model's own shapes")
    src = _model_source(model)
    if runtime == "openvino":
        return _openvino_session(src, threads, profile, static_shape)
    return _onnxruntime_session(src, threads, profile)


def _onnxruntime_session(src: bytes | str, threads: int | None, profile: bool) -> Session:
    import onnxruntime as ort

    so = ort.SessionOptions()
    # fatal only: rectonnx reports a runtime's errors itself, on one line with its text (at
    # 3, onnxruntime printed its own ERROR line first, so `bench` of a model that fails at
    # run time said it twice, on two lines)
    so.log_severity_level = 4
    if threads is not None:
        so.intra_op_num_threads = threads
        so.inter_op_num_threads = 1
    tmp = None
    if profile:
        tmp = tempfile.mkdtemp(prefix="rectonnx_profile_")
        so.enable_profiling = True
        so.profile_file_prefix = os.path.join(tmp, "ort")
    if uses_kernels(src):
        register_onnxruntime(so)
    sess = ort.InferenceSession(src, so, providers=["CPUExecutionProvider"])
    outs = [o.name for o in sess.get_outputs()]

    def run(feeds: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        return dict(zip(outs, sess.run(None, feeds), strict=True))

    def op_times() -> tuple[dict[str, float], int]:
        """From onnxruntime's profile (a Chrome trace): every node's kernel time by op
        type, and how many model runs the trace holds."""
        path = sess.end_profiling()
        try:
            events = json.loads(Path(path).read_text())
        finally:
            Path(path).unlink(missing_ok=True)
            os.rmdir(tmp)
        by_op: dict[str, float] = defaultdict(float)
        runs = 0
        for e in events:
            if e.get("cat") == "Node" and e.get("name", "").endswith("_kernel_time"):
                by_op[e["args"]["op_name"]] += e["dur"] / 1e3
            elif e.get("cat") == "Session" and e.get("name") == "model_run":
                runs += 1
        return dict(by_op), runs

    return Session("onnxruntime", [i.name for i in sess.get_inputs()], outs, run,
                   op_times if profile else None)


def _openvino_session(src: bytes | str, threads: int | None, profile: bool,
                      static_shape: Sequence[int] | None = None) -> Session:
    ov = _openvino()
    core = ov.Core()
    if uses_kernels(src):
        register_openvino(core)
    try:
        model = core.read_model(src)
    except Exception as e:  # OpenVINO raises RuntimeError and its own types
        raise RectonnxError(f"OpenVINO cannot read the model: {' '.join(str(e).split())[:400]}"
                            ) from None
    if static_shape is not None:
        try:
            model.reshape(list(static_shape))
        except Exception as e:  # OpenVINO raises RuntimeError and its own types
            raise RectonnxError(f"OpenVINO cannot reshape the model to {list(static_shape)}: "
                                f"{' '.join(str(e).split())[:300]}") from None
    config: dict[str, Any] = {"INFERENCE_PRECISION_HINT": "f32", "PERFORMANCE_HINT": "LATENCY"}
    if threads is not None:
        config["INFERENCE_NUM_THREADS"] = threads
    if profile:
        config["PERF_COUNT"] = "YES"
    compiled = core.compile_model(model, "CPU", config)
    request = compiled.create_infer_request()
    onnx_ins, onnx_outs = _onnx_names(src)
    ports = list(compiled.outputs)
    names = _port_names(ports, onnx_outs)
    ins = onnx_ins
    by_op: dict[str, float] = defaultdict(float)
    done = [0]

    def run(feeds: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        res = request.infer({k: np.ascontiguousarray(v) for k, v in feeds.items()})
        out = {n: np.array(res[p]) for n, p in zip(names, ports, strict=True)}
        if profile:
            done[0] += 1
            for info in request.get_profiling_info():
                by_op[info.node_type] += info.real_time.total_seconds() * 1e3
        return out

    def op_times() -> tuple[dict[str, float], int]:
        """From OpenVINO's performance counters (PERF_COUNT), by the executed node's type
        (OpenVINO's op names: DeformableConvolution, Convolution, Reorder, ...)."""
        return dict(by_op), done[0]

    return Session("openvino", ins, names, run, op_times if profile else None)


def _onnx_names(src: bytes | str) -> tuple[list[str], list[str]]:
    """The model's own input and output names (without reading external data)."""
    proto = onnx.load_from_string(src) if isinstance(src, bytes) else \
        onnx.load(src, load_external_data=False)
    inits = {t.name for t in proto.graph.initializer}
    return ([i.name for i in proto.graph.input if i.name not in inits],
            [o.name for o in proto.graph.output])


def _port_names(ports: list[Any], wanted: list[str]) -> list[str]:
    """The ONNX output name of each compiled output (OpenVINO keeps the order, and may give
    a port more than one tensor name)."""
    out = []
    for i, port in enumerate(ports):
        names = port.get_names()
        if i < len(wanted) and wanted[i] in names:
            out.append(wanted[i])
        else:
            out.append(next((w for w in wanted if w in names), port.get_any_name()))
    return out
