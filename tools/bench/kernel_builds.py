"""Two builds of the native kernels on the same layers, in one process: the package's (this
checkout's `rectonnx kernels build`) and another's (`rectonnx kernels build --out DIR` in a
checkout of the code before a change), each layer's RectConv model run by both onnxruntime
libraries, alternated in blocks (tools.support.common.interleaved), the outputs compared bit
for bit (a change of the loop's tiling keeps every sum's order).

    python -m tools.bench.kernel_builds DIR [--layers dw5,dw5_wide,...] [--runs 4] [--block 15]

The layers are tools.bench.kernels' LAYERS and the wide depthwise layers of LR-ASPP
(MobileNetV3-Large at 483x640): its 672 and 960 channels at 31x40. Printed: each build's
median ms and new / before, beside lscpu's model name and ISA flags and the load average.
Compare rows of one run only, on a quiet machine.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import onnxruntime as ort

from rectonnx import load_camera
from rectonnx.runtimes.kernels import onnxruntime_library
from tools.bench.kernels import LAYERS, conv_model, rewritten
from tools.support.common import (
    WOODSCAPE,
    cpu_line_now,
    interleaved,
    markdown_header,
    markdown_row,
)

WIDE = {"dw672": (672, 672, 5, 1, 672, 31, 40), "dw960": (960, 960, 5, 1, 960, 31, 40)}
SHAPES = {**LAYERS, **WIDE}  # name: C, O, k, stride, group, H, W


def session(model: bytes, library: Path, threads: int) -> ort.InferenceSession:
    so = ort.SessionOptions()
    so.intra_op_num_threads = threads
    so.inter_op_num_threads = 1
    so.register_custom_ops_library(str(library))
    return ort.InferenceSession(model, so, providers=["CPUExecutionProvider"])


def compare(name: str, before: Path, threads: int, runs: int, block: int) -> list:
    c, o, k, s, g, h, w = SHAPES[name]
    cam = load_camera(WOODSCAPE).resized(w, h)
    model = rewritten(conv_model(c, o, k, s, g, h, w), cam, "RectConv").SerializeToString()
    x = np.random.default_rng(1).random((1, c, h, w), dtype=np.float32)
    libs = {"before": before, "new": onnxruntime_library()}
    sessions = {tag: session(model, lib, threads) for tag, lib in libs.items()}
    outs = {tag: s.run(None, {"x": x})[0] for tag, s in sessions.items()}
    same = np.array_equal(outs["before"], outs["new"])
    t = interleaved({tag: (lambda s=s: s.run(None, {"x": x})) for tag, s in sessions.items()},
                    runs, block=block)
    ms = {tag: 1e3 * float(np.median(v)) for tag, v in t.items()}
    return [name, f"{c} -> {o}, {k}x{k}, g{g}, {h}x{w}", f"{ms['before']:.2f}",
            f"{ms['new']:.2f}", f"{ms['new'] / ms['before']:.2f}", "yes" if same else "NO"]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("before", type=Path, help="a `rectonnx kernels build --out DIR` folder")
    ap.add_argument("--layers", default="dw3,dw5,dw5_wide,dw672,dw960")
    ap.add_argument("--runs", type=int, default=4)
    ap.add_argument("--block", type=int, default=15)
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args(argv)
    lib = args.before / "librectonnx_ort.so"
    if not lib.is_file():
        ap.error(f"{lib} not found: build the other checkout's kernels with "
                 "`rectonnx kernels build --out DIR`")
    names = [n for n in args.layers.split(",") if n]
    bad = [n for n in names if n not in SHAPES]
    if bad or args.runs < 1 or args.block < 1 or args.threads < 1:
        ap.error(f"unknown layers {bad} (known: {', '.join(SHAPES)})" if bad else
                 "--runs, --block and --threads must be at least 1")
    print(cpu_line_now())
    print(markdown_header(["layer", "shape", "before ms", "new ms", "new / before",
                           "same output"]))
    for n in names:
        print(markdown_row(compare(n, lib, args.threads, args.runs, args.block)), flush=True)
    print(cpu_line_now())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
