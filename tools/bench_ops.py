"""Latency of the rectified pooling / Resize / ConvTranspose formulations in onnxruntime.

    python tools/bench_ops.py [--runs 20] [--threads 2] [--size 480x640]

Single-operator models at the sizes these layers have in FCN-ResNet50 and PP-OCRv4 for a
WoodScape front camera resized to --size, each in its original form and in every rectified
formulation ("gather": constant-index Gather of whole channel rows, channels-last, + Mul +
ReduceSum; "gather_nchw": the same Gather along the last axis of (N, C, H * W);
"deformconv": one depthwise DeformConv, one-hot weights per tap for max / upsample, the
weights as its mask for average; "gridsample": one GridSample on a (T * Ho, Wo) grid;
ConvTranspose has only the gather forms), timed interleaved (original, gather, ...,
original, ...) with the same session options. Prints medians and ratios to the original;
ratios are only comparable within one run (same machine, same load).
"""

from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path

import numpy as np
import onnx
import onnxruntime as ort
from onnx import TensorProto as TP
from onnx import helper as oh

from rectonnx import Report, load_camera, rewrite
from rectonnx.rewriter.report import OpReport
from rectonnx.settings import OPS_FORMULATIONS

ROOT = Path(__file__).resolve().parents[1]
CALIB = ROOT.parent / "shared" / "calib" / "woodscape" / "front_FV.json"


def single(op: str, shape, attrs: dict, inits=(), extra_inputs=()) -> onnx.ModelProto:
    node = oh.make_node(op, ["x", *extra_inputs], ["y"], **attrs)
    g = oh.make_graph([node], op, [oh.make_tensor_value_info("x", TP.FLOAT, shape)],
                      [oh.make_tensor_value_info("y", TP.FLOAT, None)], initializer=list(inits))
    return oh.make_model(g, opset_imports=[oh.make_opsetid("", 20)])


def rectified(model: onnx.ModelProto, camera, formulation: str) -> tuple[onnx.ModelProto, OpReport]:
    """The model with its one node rectified for `camera` in `formulation` (the input is
    the image itself, so the layer sits at scale 1 of a camera resized to the input's
    size)."""
    report = Report()
    out = rewrite(model, camera, ops=("pool", "convtranspose", "resize"),
                  ops_formulation=formulation, report=report)
    return out, report.ops[0]


def cases(h: int, w: int):
    rng = np.random.default_rng(0)
    s = np.array([1.0, 1.0, 2.0, 2.0], np.float32)
    dw = rng.standard_normal((24, 24, 2, 2)).astype(np.float32)
    return [
        ("MaxPool 3x3 s2 p1, FCN stem", (1, 64, h // 2, w // 2), "MaxPool",
         {"kernel_shape": [3, 3], "strides": [2, 2], "pads": [1] * 4}, [], []),
        ("AveragePool 3x3 s1 p1", (1, 64, h // 4, w // 4), "AveragePool",
         {"kernel_shape": [3, 3], "strides": [1, 1], "pads": [1] * 4}, [], []),
        ("MaxPool 2x2 s2", (1, 64, h // 2, w // 2), "MaxPool",
         {"kernel_shape": [2, 2], "strides": [2, 2]}, [], []),
        ("Resize nearest x2, PP-OCR FPN", (1, 96, h // 8, w // 8), "Resize",
         {"mode": "nearest", "coordinate_transformation_mode": "asymmetric",
          "nearest_mode": "floor"}, [onnx.numpy_helper.from_array(s, "s")], ["", "s"]),
        ("ConvTranspose 2x2 s2 24->24, PP-OCR head", (1, 24, h // 4, w // 4), "ConvTranspose",
         {"kernel_shape": [2, 2], "strides": [2, 2]}, [onnx.numpy_helper.from_array(dw, "w")],
         ["w"]),
    ]


def session(model: onnx.ModelProto, threads: int) -> ort.InferenceSession:
    so = ort.SessionOptions()
    so.intra_op_num_threads = threads
    so.inter_op_num_threads = 1
    return ort.InferenceSession(model.SerializeToString(), so, providers=["CPUExecutionProvider"])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--runs", type=int, default=20)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--size", default="640x480", help="camera / network input size WxH")
    args = ap.parse_args()
    w, h = (int(v) for v in args.size.split("x"))
    base = load_camera(CALIB).resized(w, h)
    forms = OPS_FORMULATIONS
    print("| layer | input CxHxW | original ms | " + " | ".join(f"{f} ms (x)" for f in forms)
          + " | fan-in |")
    print("|---|---|---|" + "---|" * len(forms) + "---|")
    for label, shape, op, attrs, inits, extra in cases(h, w):
        model = single(op, shape, attrs, inits, extra)
        cam = base.resized(shape[3], shape[2])
        variants = {"original": model}
        fan = ""
        for f in forms:
            if op == "ConvTranspose" and f in ("gridsample", "deformconv"):
                continue
            m, rec = rectified(model, cam, f)
            if rec.converted:
                variants[f] = m
                fan = fan or rec.fan_in
        sessions = {k: session(v, args.threads) for k, v in variants.items()}
        x = np.random.default_rng(1).standard_normal(shape).astype(np.float32)
        for s in sessions.values():
            s.run(None, {"x": x})
        times = {k: [] for k in sessions}
        for _ in range(args.runs):
            for k, s in sessions.items():
                t0 = time.perf_counter()
                s.run(None, {"x": x})
                times[k].append(time.perf_counter() - t0)
        med = {k: statistics.median(v) * 1e3 for k, v in times.items()}
        cells = [f"{med['original']:.2f}"]
        for f in forms:
            cells.append(f"{med[f]:.2f} ({med[f] / med['original']:.1f}x)" if f in med else "-")
        print(f"| {label} | {'x'.join(map(str, shape[1:]))} | " + " | ".join(cells)
              + f" | {fan} |")


if __name__ == "__main__":
    main()
