"""Per-layer cost of the native kernels (native/, docs/kernels.md) against the Conv and the
runtime's own DeformConv, in onnxruntime (or OpenVINO), on this machine; and the fit of the
kernels' cost models (rectonnx/geometry/forms.py) to such timings.

    python -m tools.bench.kernels [--runs 15] [--block 1] [--threads 2] [--runtime onnxruntime]
                                  [--only dw3,dw5,dw5_wide,stem,dense,grouped]
    python -m tools.bench.kernels --fit [--runs 7] [--block 5] [--runtime openvino]
    python -m tools.bench.kernels --refit OUTPUT.txt   # the fit again, from a --fit's output
    python -m tools.bench.kernels --against DIR [--only dw5,dw672,...] [--runs 4]

For each layer one single-Conv model, rewritten from the same offsets (the WoodScape front
camera's, geometry.kernels.layer_offsets, at the layer's own input size): "Conv" (the
original: 1.0), "DeformConv" (graph/emit.py: the stored field + a Resize that the runtime
folds), "mix+sample" (graph/emit.py, with --fit and where the pass would take it),
"RectConv" (graph/emit_kernels.py's fused form), "RectSample+Conv" (its sampled form) and,
with --fit, "mix+RectSum" (its mixed form) where they apply (geometry.forms.kernel_candidates).
The sessions (rectonnx.runtimes.open_session, which loads the kernels) run interleaved, the
order turning every round; printed are each one's median ms, the ratio to the Conv's median,
and the largest difference from the DeformConv's output relative to its scale. Also printed:
lscpu's model name and ISA flags, the load average, the kernels' instruction set.

`--fit`: the layers of FIT_LAYERS (the depthwise layers, stems and dense layers of
PP-OCRv4, LR-ASPP-MobileNetV3 and FCN-ResNet50 at 483x640, a few at 966x1280), every
exact form of each timed as above; then per form the cost model's coefficients fitted by
non-negative least squares (tools/support/costs.py), each layer's measured and predicted
ms, and the table to paste into geometry/forms.py's COST_MODELS under a name of the
runtime, the machine and the date (COST_MODEL_RUNTIMES, KERNEL_COST_MODELS). RectConv is
timed and fitted on the layers it is a candidate for (geometry.forms.kernel_candidates:
depthwise ones, and one-group ones within its fused bounds, priced by their own features).
`--refit` reads the timings table a --fit printed and fits again (a change of the features
needs no new timings). `--against DIR`: RectConv of the depthwise layers (LAYERS' and
WIDE_LAYERS, LR-ASPP's 672 and 960 channels at 31x40, by default) in two builds of the
kernels in one process, the package's and DIR's (`rectonnx kernels build --out DIR` in a
checkout of the code before a change), onnxruntime only, alternated in blocks, each one's
median ms and new / before, and whether their outputs are the same bit for bit. Compare
rows of one run only, on a quiet machine.
"""

from __future__ import annotations

import argparse
import ctypes
import re
import statistics
import time
from pathlib import Path

import numpy as np
import onnx
import onnx_ir as ir
from onnx import TensorProto, helper, numpy_helper

from rectonnx import load_camera
from rectonnx.geometry import forms
from rectonnx.geometry.kernels import ConvGeometry, layer_offsets
from rectonnx.geometry.maps import AxisMap
from rectonnx.graph import emit, emit_kernels
from rectonnx.graph.nodes import window
from rectonnx.paths import check_input_file
from rectonnx.runtimes import open_session
from rectonnx.runtimes.bench import cpu_info, cpu_line, timed_block
from rectonnx.runtimes.kernels import onnxruntime_library
from rectonnx.settings import Settings
from tools.support.common import WOODSCAPE, interleaved
from tools.support.costs import print_fit

LAYERS = {  # name: C, O, kernel, stride, group, input H, W
    "dw3": (24, 24, 3, 1, 24, 240, 320),  # a depthwise 3x3 (PP-OCRv4's early stages)
    "dw5": (96, 96, 5, 1, 96, 120, 160),  # a depthwise 5x5
    "dw5_wide": (480, 480, 5, 1, 480, 30, 40),
    "stem": (3, 64, 7, 2, 1, 480, 640),  # the 3-channel 7x7 stride-2 stem (ResNet's)
    "dense": (64, 64, 3, 1, 1, 120, 160),  # a dense 3x3
    "grouped": (128, 128, 3, 1, 32, 60, 80),  # ResNeXt-like: 4 channels per group
}
# --against: also the wide depthwise layers of LR-ASPP (MobileNetV3-Large at 483x640)
WIDE_LAYERS = {"dw672": (672, 672, 5, 1, 672, 31, 40), "dw960": (960, 960, 5, 1, 960, 31, 40)}
FORMS = ("Conv", "DeformConv", "RectConv", "RectSample+Conv")
# --fit: C, O, kernel, stride, group, dilation, input H, W
FIT_LAYERS = [
    # depthwise: LR-ASPP-MobileNetV3 / PP-OCRv4 at 483x640 (and 966x1280)
    (16, 16, 3, 1, 16, 1, 242, 320), (64, 64, 3, 2, 64, 1, 242, 320),
    (72, 72, 3, 1, 72, 1, 121, 160), (72, 72, 5, 2, 72, 1, 121, 160),
    (120, 120, 5, 1, 120, 1, 61, 80), (240, 240, 3, 2, 240, 1, 61, 80),
    (480, 480, 3, 1, 480, 1, 31, 40), (960, 960, 5, 1, 960, 2, 31, 40),
    (24, 24, 3, 1, 24, 1, 240, 320), (96, 96, 5, 1, 96, 1, 120, 160),
    (16, 16, 3, 1, 16, 1, 483, 640),
    # stems
    (3, 16, 3, 2, 1, 1, 483, 640), (3, 64, 7, 2, 1, 1, 483, 640),
    (3, 16, 3, 2, 1, 1, 966, 1280),
    # dense and grouped: FCN-ResNet50 (its dilated layers, its head), PP-OCRv4's neck
    (64, 64, 3, 1, 1, 1, 121, 160), (128, 128, 3, 1, 1, 1, 61, 80),
    (256, 256, 3, 1, 1, 2, 61, 80), (512, 512, 3, 1, 1, 4, 61, 80),
    (2048, 512, 3, 1, 1, 1, 61, 80), (96, 24, 3, 1, 1, 1, 120, 160),
    (256, 64, 3, 1, 1, 1, 121, 160), (128, 128, 3, 1, 32, 1, 60, 80),
    # narrow dense layers within RectConv's fused bounds (geometry.forms.kernel_candidates)
    (32, 64, 3, 1, 1, 1, 121, 160), (16, 32, 3, 2, 1, 1, 242, 320),
]


def conv_model(c, o, k, s, g, h, w, seed: int = 0, d: int = 1) -> onnx.ModelProto:
    rng = np.random.default_rng(seed)
    wt = (rng.standard_normal((o, c // g, k, k)) / np.sqrt(c // g * k * k)).astype(np.float32)
    b = rng.standard_normal(o).astype(np.float32) * 0.1
    node = helper.make_node("Conv", ["x", "weight", "bias"], ["y"], name="layer",
                            kernel_shape=[k, k], strides=[s, s], pads=[d * (k // 2)] * 4,
                            dilations=[d, d], group=g)
    graph = helper.make_graph([node], "layer", [helper.make_tensor_value_info(
        "x", TensorProto.FLOAT, [1, c, h, w])], [helper.make_tensor_value_info(
            "y", TensorProto.FLOAT, None)], [numpy_helper.from_array(wt, "weight"),
                                             numpy_helper.from_array(b, "bias")])
    m = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 19)])
    return onnx.shape_inference.infer_shapes(m)


def rewritten(proto: onnx.ModelProto, camera, form: str, runtime: str = "onnxruntime"
              ) -> onnx.ModelProto:
    """The layer rectified in `form` from the camera's offsets at the layer's input size, as
    the pass writes it for `runtime` (OpenVINO: the sampled form's GEMM a MatMul)."""
    if form == "Conv":
        return proto
    shapes = {vi.name: tuple(d.dim_value for d in vi.type.tensor_type.shape.dim)
              for vi in list(proto.graph.input) + list(proto.graph.output) +
              list(proto.graph.value_info)}
    model = ir.from_proto(proto)
    g = model.graph
    taken = {v.name for n in g for v in n.outputs} | set(g.initializers) | {n.name for n in g}
    node = next(iter(g))
    win = window(node, shapes)
    wshape = tuple(node.inputs[1].const_value.shape)
    out_hw = shapes["y"][2:] if len(shapes.get("y", ())) == 4 else None
    if out_hw is None:
        h, w = shapes["x"][2:]
        out_hw = tuple((n + win.pads[a] + win.pads[a + 2] - win.dilation[a] * (win.kernel[a] - 1)
                        - 1) // win.stride[a] + 1 for a, n in enumerate((h, w)))
    geom = ConvGeometry(win.kernel, win.stride, win.dilation, win.pads, out_hw,
                        AxisMap(1.0, 0.0), AxisMap(1.0, 0.0))
    lo = layer_offsets(camera, geom)
    name = "rectconv_offsets"
    if form in ("DeformConv", "mix+sample"):
        off, _ = emit.offsets_value(g, [lo.coarse], [lo.step], out_hw, name, taken)
        if form == "mix+sample":
            emit.replace_conv_mixed(g, node, off, win, wshape, taken)
        else:
            emit.replace_conv(g, node, off, win)
    else:
        ko = emit_kernels.kernel_offsets(g, [lo.coarse], [lo.step], out_hw, name, taken)
        emit_kernels.replace_conv_kernel(g, node, ko, win, wshape, taken, {
            "RectConv": "fused", "RectSample+Conv": "sampled", "mix+RectSum": "mixed"}[form],
            tuple(out_hw) if runtime == "openvino" else None)
        emit_kernels.declare_domain(model)
    return ir.to_proto(model)


def kernels_isa() -> str:
    """The kernels' instruction set (what the onnxruntime library reports; both faces share
    the core and its choice)."""
    lib = ctypes.CDLL(str(onnxruntime_library()))
    lib.RectonnxKernelsInfo.restype = ctypes.c_char_p
    return "rectonnx kernels, " + lib.RectonnxKernelsInfo().decode().split(", ")[-1]


def layer_shape(c, o, k, s, g, d, h, w) -> forms.LayerShape:
    p = d * (k // 2)
    out = tuple((n + 2 * p - d * (k - 1) - 1) // s + 1 for n in (h, w))
    return forms.LayerShape(c, o, g, (k, k), (s, s), (d, d), (h, w), out)


def time_forms(layer: tuple, camera, runtime: str, threads: int, runs: int, warmup: int,
               names: tuple[str, ...], block: int = 1) -> list[tuple[str, float, float, float]]:
    """(form, median ms, x Conv, max diff / scale against DeformConv) of one layer
    (C, O, k, stride, group, dilation, H, W) in each form of `names` ("Conv" and
    "DeformConv" among them), timed interleaved, the order turning every round (`block`
    > 1: each form's runs `block` in a row after untimed ones,
    rectonnx.runtimes.bench.timed_block, as tools.support.common.interleaved says why)."""
    c, o, k, s, g, d, h, w = layer
    proto = conv_model(c, o, k, s, g, h, w, d=d)
    cam = camera.resized(w, h)
    sessions = {f: open_session(rewritten(proto, cam, f, runtime), runtime, threads=threads)
                for f in names}
    x = np.random.default_rng(1).random((1, c, h, w), dtype=np.float32)
    outs = {f: s.run({"x": x})["y"] for f, s in sessions.items()}
    for _ in range(warmup):
        for s in sessions.values():
            s.run({"x": x})
    times: dict[str, list[float]] = {f: [] for f in names}
    order = list(names)
    for r in range(runs):
        for f in (order if r % 2 == 0 else order[::-1]):
            if block > 1:
                times[f] += timed_block(lambda f=f: sessions[f].run({"x": x}), block)
            else:
                t0 = time.perf_counter()
                sessions[f].run({"x": x})
                times[f].append(time.perf_counter() - t0)
    conv = statistics.median(times["Conv"])
    ref = outs["DeformConv"]
    scale = float(np.abs(ref).max())
    rows = []
    for f in names:
        med = statistics.median(times[f])
        diff = float(np.abs(outs[f] - ref).max()) / scale if f != "Conv" else float("nan")
        rows.append((f, 1e3 * med, med / conv, diff))
    return rows


def bench_layer(name: str, camera, runtime: str, threads: int, runs: int, warmup: int,
                block: int = 1) -> list[tuple[str, float, float, float]]:
    c, o, k, s, g, h, w = LAYERS[name]
    return time_forms((c, o, k, s, g, 1, h, w), camera, runtime, threads, runs, warmup, FORMS,
                      block)


def describe(c, o, k, s, g, h, w, d: int = 1) -> str:
    return f"{c} -> {o}, {k}x{k}, s{s}, g{g}" + (f", d{d}" if d > 1 else "") + f", {h}x{w}"


FIT_FORMS = ("DeformConv", "mix+sample", *forms.KERNEL_FORMULATIONS)


def _sample(samples: dict, labels: dict, layer: tuple, f: str, ms: float) -> None:
    """One timing into the fit's samples, where the form is a candidate of the layer."""
    c, o, k, s, g, d, h, w = layer
    shape = layer_shape(*layer)
    if f not in samples or (f in forms.KERNEL_FORMULATIONS
                            and f not in forms.kernel_candidates(shape)):
        return
    samples[f].append((forms.features(f, shape), ms))
    labels[f].append(f"C{c}O{o}k{k}s{s}g{g}")


def refit(path: str) -> None:
    """The fit from the timings table of an earlier --fit's output."""
    row = re.compile(r"^\| (\d+) -> (\d+), (\d+)x\d+, s(\d+), g(\d+)(?:, d(\d+))?, "
                     r"(\d+)x(\d+) \| ([^|]+?) \| ([\d.]+) \|")
    samples: dict[str, list] = {f: [] for f in FIT_FORMS}
    labels: dict[str, list[str]] = {f: [] for f in samples}
    for line in open(path).read().splitlines():
        m = row.match(line)
        if m:
            c, o, k, s, g, d, h, w = (int(v) if v else 1 for v in m.groups()[:8])
            _sample(samples, labels, (c, o, k, s, g, d, h, w), m.group(9), float(m.group(10)))
    print_fit(samples, labels)


def fit(camera, runtime: str, threads: int, runs: int, warmup: int, block: int = 1) -> None:
    """Every exact form of FIT_LAYERS timed (module docstring), then the fit printed."""
    defaults = Settings()
    samples: dict[str, list] = {f: [] for f in FIT_FORMS}
    labels: dict[str, list[str]] = {f: [] for f in samples}
    print("| layer | form | median ms | x Conv | max diff / scale |")
    print("|---|---|---|---|---|")
    for layer in FIT_LAYERS:
        c, o, k, s, g, d, h, w = layer
        shape = layer_shape(*layer)
        mixed = forms.mix_applies(shape, float("inf"), defaults.mixed_max_bytes)
        names = ("Conv", "DeformConv", *(("mix+sample",) if mixed else ()),
                 *forms.kernel_candidates(shape, defaults.mixed_max_bytes))
        rows = time_forms(layer, camera, runtime, threads, runs, warmup, names, block)
        for f, ms, ratio, diff in rows:
            dd = "-" if f == "Conv" else f"{diff:.1e}"
            print(f"| {describe(c, o, k, s, g, h, w, d)} | {f} | {ms:.2f} | {ratio:.2f} | "
                  f"{dd} |", flush=True)
            _sample(samples, labels, layer, f, ms)
    print_fit(samples, labels)


def against(before: Path, names: list[str], camera, threads: int, runs: int,
            block: int) -> None:
    """--against: RectConv of each layer in the kernels built in `before` and in the
    package's, one process, alternated in blocks (module docstring)."""
    import onnxruntime as ort

    libs = {"before": before / "librectonnx_ort.so", "new": onnxruntime_library()}
    print("| layer | C -> O, k, stride, group, input | before ms | new ms | new / before | "
          "same output |")
    print("|---|---|---|---|---|---|")
    for name in names:
        c, o, k, s, g, h, w = {**LAYERS, **WIDE_LAYERS}[name]
        model = rewritten(conv_model(c, o, k, s, g, h, w), camera.resized(w, h),
                          "RectConv").SerializeToString()
        x = np.random.default_rng(1).random((1, c, h, w), dtype=np.float32)
        sessions = {}
        for tag, lib in libs.items():
            so = ort.SessionOptions()
            so.intra_op_num_threads, so.inter_op_num_threads = threads, 1
            so.register_custom_ops_library(str(lib))
            sessions[tag] = ort.InferenceSession(model, so, providers=["CPUExecutionProvider"])
        outs = {tag: sess.run(None, {"x": x})[0] for tag, sess in sessions.items()}
        t = interleaved({tag: (lambda sess=sess, x=x: sess.run(None, {"x": x}))
                         for tag, sess in sessions.items()}, runs, block=block)
        ms = {tag: 1e3 * statistics.median(v) for tag, v in t.items()}
        same = "yes" if np.array_equal(outs["before"], outs["new"]) else "NO"
        print(f"| {name} | {describe(c, o, k, s, g, h, w)} | {ms['before']:.2f} | "
              f"{ms['new']:.2f} | {ms['new'] / ms['before']:.2f} | {same} |", flush=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--runs", type=int, default=None, help="default 15, with --fit 7")
    ap.add_argument("--warmup", type=int, default=3)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--runtime", choices=("onnxruntime", "openvino"), default="onnxruntime")
    ap.add_argument("--only", default=None,
                    help=f"comma-separated layers of {', '.join(LAYERS)} (--against: also "
                         f"{', '.join(WIDE_LAYERS)})")
    ap.add_argument("--against", metavar="DIR", type=Path,
                    help="time RectConv in the kernels built in DIR too "
                         "(rectonnx kernels build --out DIR)")
    ap.add_argument("--fit", action="store_true",
                    help="time every exact form of FIT_LAYERS and fit the cost model")
    ap.add_argument("--refit", metavar="OUTPUT", help="fit again from a --fit's output")
    ap.add_argument("--calib", default=str(WOODSCAPE))
    ap.add_argument("--block", type=int, default=None,
                    help="timed runs of a form in a row per round, after 0.25 s of untimed ones "
                         "(default 1; with --against 15: onnxruntime's spinning threads slow "
                         "a session run right after another's)")
    args = ap.parse_args()
    if args.block is None:
        args.block = 15 if args.against else 1
    if args.block < 1:
        ap.error(f"--block must be at least 1, got {args.block}")
    if args.refit:
        refit(args.refit)
        return
    camera = load_camera(check_input_file(args.calib, "calibration"))
    runs = args.runs if args.runs is not None else 7 if args.fit else 15
    known = {**LAYERS, **WIDE_LAYERS} if args.against else LAYERS
    default = [n for n, v in known.items() if v[0] == v[4]] if args.against else list(LAYERS)
    names = args.only.split(",") if args.only else default
    bad = [n for n in names if n not in known]
    if bad:
        ap.error(f"unknown layers {bad}; the layers: {', '.join(known)}")
    if args.against:
        if not (args.against / "librectonnx_ort.so").is_file():
            ap.error(f"{args.against / 'librectonnx_ort.so'} not found: build the other "
                     "checkout's kernels with `rectonnx kernels build --out DIR`")
        import onnxruntime as ort

        try:  # a file that is no library: one line, not a traceback per layer
            ort.SessionOptions().register_custom_ops_library(
                str(args.against / "librectonnx_ort.so"))
        except Exception as e:
            ap.error(f"{args.against / 'librectonnx_ort.so'} does not load: {e}")
        print(f"bench_kernels --against {args.against}: onnxruntime, {args.threads} threads, "
              f"{runs} rounds in blocks of {args.block}; {kernels_isa()}")
        print(cpu_line(cpu_info()))
        against(args.against, names, camera, args.threads, runs, args.block)
        print(cpu_line(cpu_info()))
        return
    what = "cost-model fit" if args.fit else "bench_kernels"
    print(f"{what}: {args.runtime}, {args.threads} threads, {runs} runs "
          f"interleaved (blocks of {args.block}) after {args.warmup} warm-up; {kernels_isa()}")
    print(cpu_line(cpu_info()))
    if args.fit:
        fit(camera, args.runtime, args.threads, runs, args.warmup, args.block)
        print(cpu_line(cpu_info()))
        return
    print("| layer | C -> O, k, stride, group, input | form | median ms | x Conv | "
          "max diff / scale |")
    print("|---|---|---|---|---|---|")
    for name in names:
        c, o, k, s, g, h, w = LAYERS[name]
        shape = describe(c, o, k, s, g, h, w)
        for f, ms, ratio, diff in bench_layer(name, camera, args.runtime, threads=args.threads,
                                              runs=runs, warmup=args.warmup, block=args.block):
            d = "-" if f == "Conv" else f"{diff:.1e}"
            print(f"| {name} | {shape} | {f} | {ms:.2f} | {ratio:.2f} | {d} |", flush=True)
    print(cpu_line(cpu_info()))


if __name__ == "__main__":
    main()
