"""Latency, size, memory and rewrite-time benchmark: original vs rewritten, in onnxruntime
(or OpenVINO).

    python -m tools.bench.models [--models fcn,deeplab,lraspp,ppocr] [--sizes 483x640,966x1280]
                                 [--runs 5] [--block 1] [--threads 2] [--variants 'default;kernels']
                                 [--runtime onnxruntime] [--static] [--profile] [--markdown]

For each model and input size: export (torchvision models, random weights, dynamo exporter)
or load (PP-OCRv4 from the rapidocr wheel), rewrite for the WoodScape front camera resized to
that size (`--target` the runtime's: the rewrite is made for where it runs), then time the
original and the rewritten models in the runtime with the same session options, runs
interleaved (original, rewritten, original, ...; with `--block N`, N runs of each in a row
after 0.25 s of untimed ones, which onnxruntime needs: tools.support.common.interleaved),
and report medians and their ratio. The
`kernels` variant is the rewrite with --kernels (the native kernels' ops where the runtime's
cost model says they pay; rectonnx.runtimes loads the library), beside `default`. Also: file
sizes, peak resident memory of a process that only creates the session (a child process
each, so one does not inflate the other; the kernels' library loaded there too), and rewrite
time. `--static` (OpenVINO): every model is reshaped to its benchmarked input before it is
compiled, as OpenVINO advises for its CPU plugin (the "runtime" column says "openvino
static"). With --profile, onnxruntime's profiler splits both models' time by op type and gives each
rectified layer's time before and after (printed as a table with --markdown).
Ratios are only comparable within one run (same machine, same load).
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import tempfile
import time
from collections import defaultdict
from pathlib import Path

import numpy as np

from tools.support.common import (
    WOODSCAPE,
    cpu_line_now,
    export_torchvision,
    file_mb,
    interleaved,
    markdown_header,
    markdown_row,
    median_ms,
    ppocr_path,
)


def _status_kb(field: str) -> int:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith(field + ":"):
            return int(line.split()[1])
    return 0


def _peak_child(path: str, threads: int, q, runtime: str = "onnxruntime",
                static_shape: tuple[int, ...] | None = None) -> None:
    from rectonnx.runtimes import open_session  # the runtime's own footprint is not the model's

    if runtime == "openvino":
        import openvino  # noqa: F401
    before = _status_kb("VmRSS")
    # the kernels' library too, where used
    open_session(path, runtime, threads=threads, static_shape=static_shape)
    q.put((_status_kb("VmHWM") - before) / 1024)


def peak_session_mb(path: str, threads: int, runtime: str = "onnxruntime",
                    static_shape: tuple[int, ...] | None = None) -> float:
    """Peak resident memory growth (MB) of a fresh process while it creates the session."""
    ctx = mp.get_context("spawn")
    q = ctx.Queue()
    p = ctx.Process(target=_peak_child, args=(path, threads, q, runtime, static_shape))
    p.start()
    p.join()
    return q.get()


def profile_run(path: str, feeds, threads: int, tmp: Path) -> tuple[dict, dict]:
    """onnxruntime's profiler over two runs: mean ms by op type and by node name (a session
    of its own: rectonnx.runtimes' sessions sum the profile by op type only)."""
    import onnx
    import onnxruntime as ort

    from rectonnx.runtimes import kernels

    so = ort.SessionOptions()
    so.intra_op_num_threads = threads
    so.inter_op_num_threads = 1
    so.log_severity_level = 3
    so.enable_profiling = True
    so.profile_file_prefix = str(tmp / "prof")
    if kernels.uses_kernels(onnx.load(path, load_external_data=False)):
        kernels.register_onnxruntime(so)  # a --kernels rewrite's ops
    s = ort.InferenceSession(path, so, providers=["CPUExecutionProvider"])
    for _ in range(2):
        s.run(None, feeds)
    prof = s.end_profiling()
    events = json.loads(Path(prof).read_text())
    by_op: dict[str, float] = defaultdict(float)
    by_node: dict[str, float] = defaultdict(float)
    for e in events:
        if e.get("cat") == "Node" and e["name"].endswith("_kernel_time"):
            by_op[e["args"]["op_name"]] += e["dur"] / 1e3 / 2
            by_node[e["name"][: -len("_kernel_time")]] += e["dur"] / 1e3 / 2
    os.unlink(prof)
    return (dict(sorted(by_op.items(), key=lambda kv: -kv[1])),
            dict(sorted(by_node.items(), key=lambda kv: -kv[1])))


def _chain_names(model_path: str, conv_name: str) -> set[str]:
    """The names onnxruntime may give a Conv once it fuses it: the node's name, its output's
    and those of the BatchNormalization / Relu / Add / Clip nodes it feeds one by one (a
    fused node is named after the last output it produces, with '_nchwc' for the NCHWc
    layout)."""
    import onnx

    g = onnx.load(model_path, load_external_data=False).graph
    node = next((n for n in g.node if n.name == conv_name), None)
    if node is None:
        return {conv_name}
    names = {conv_name, node.output[0]}
    out = node.output[0]
    for _ in range(3):
        users = [n for n in g.node if out in n.input]
        if len(users) != 1 or users[0].op_type not in ("BatchNormalization", "Relu", "Add",
                                                       "Clip"):
            break
        out = users[0].output[0]
        names.add(out)
    return names


def layer_costs(report, src: str, dst: str, orig_nodes: dict, rect_nodes: dict) -> list[dict]:
    """Per rectified layer: its time in the original (the Conv with whatever onnxruntime
    fused into it) and in the rewrite (the DeformConv, plus the nodes mix+sample adds, named
    after it), from the profiles' node names."""
    def t(nodes, names, prefix=None):
        return sum(v for k, v in nodes.items() if k in names or k.removesuffix("_nchwc") in
                   names or (prefix is not None and k.startswith((prefix + "/", prefix + "_"))))

    rows = []
    for r in report.converted:
        rows.append({"layer": r.name, "kernel": "x".join(map(str, r.kernel)),
                     "formulation": r.formulation,
                     "orig_ms": t(orig_nodes, _chain_names(src, r.name)),
                     "rect_ms": t(rect_nodes, {r.name}, prefix=r.name)})
    return sorted(rows, key=lambda r: -(r["rect_ms"] - r["orig_ms"]))


VARIANTS = {  # name: rewrite() settings
    "default": {},
    "conv-only": {"ops": "conv"},
    "no-depthwise": {"depthwise": False},
    "conv-only,no-depthwise": {"ops": "conv", "depthwise": False},
    "deformconv-only": {"mixed_max_ratio": 0.0},  # every rectified Conv a plain DeformConv
    "tiled": {"form": "tiled"},  # every rectified Conv tiled (default --tile-tolerance)
    "auto": {"form": "auto"},  # per layer by the cost model (geometry/forms.py)
    "tiled,conv-only": {"form": "tiled", "ops": "conv"},
    "auto,conv-only": {"form": "auto", "ops": "conv"},
    "kernels": {"kernels": True},  # the native kernels where the cost model says so
    # the same without folding the per-channel ops after a RectConv into it (graph/fold.py)
    "kernels,no-fold": {"kernels": True, "fold_epilogue": False},
}


def variant_settings(v: str) -> dict:
    """A variant's rewrite() settings: a name of VARIANTS, optionally with ',tol=PX' (the
    --tile-tolerance of a tiled / auto variant), e.g. 'auto,tol=1', and ',cost=TABLE' (the
    cost_model setting: a table of geometry.forms.COST_MODELS, to time one against
    another), e.g. 'kernels,cost=onnxruntime-epyc-avx2-2026-12-22-fused'."""
    parts = v.split(",")
    options = {}
    while parts and "=" in parts[-1]:  # the trailing KEY=VALUE options, in any order
        key, _, value = parts.pop().partition("=")
        if key not in ("tol", "cost") or not value or key in options:
            raise SystemExit(f"variant {v!r}: {key}={value!r} is not an option "
                             "(',tol=PX' and ',cost=TABLE', each once, with a value)")
        options[key] = value
    base = ",".join(parts)
    if base not in VARIANTS:
        raise SystemExit(f"unknown variant {base!r}: one of {'; '.join(VARIANTS)}")
    knobs = dict(VARIANTS[base])
    if "tol" in options:
        knobs["tile_tolerance"] = float(options["tol"])
    if "cost" in options:
        knobs["cost_model"] = options["cost"]
    return knobs


def bench_one(name: str, h: int, w: int, runs: int, threads: int, profile: bool,
              tmp: Path, variants: list[str], runtime: str = "onnxruntime",
              static: bool = False, block: int = 1) -> list[dict]:
    """One model and size: the original and every variant's rewrite (for `runtime`), timed
    interleaved in the same process (original, variant 1, variant 2, ..., repeated `runs`
    times) in `runtime`; `static` (OpenVINO): every model reshaped to (1, 3, h, w) first."""
    import onnx

    import rectonnx
    from rectonnx.runtimes import open_session

    src = tmp / f"{name}_{h}x{w}.onnx"
    if name == "ppocr":
        src = ppocr_path()
    else:
        export_torchvision(name, src, h, w)
    cam = rectonnx.load_camera(WOODSCAPE)
    built = []
    for v in variants:
        report = rectonnx.Report()
        t0 = time.perf_counter()
        model = rectonnx.rewrite(str(src), cam, input_size=(h, w), report=report,
                                 **{"target": runtime, **variant_settings(v)})
        t_rewrite = time.perf_counter() - t0
        dst = tmp / f"{name}_{h}x{w}_{v}.onnx"
        onnx.save(model, str(dst))
        built.append((v, dst, report, t_rewrite))
    shape = (1, 3, h, w) if static else None
    orig = open_session(src, runtime, threads=threads, static_shape=shape)
    sessions = [orig] + [open_session(dst, runtime, threads=threads, static_shape=shape)
                         for _, dst, _, _ in built]
    x = np.random.default_rng(0).random((1, 3, h, w), dtype=np.float32)
    feeds = {orig.input_names[0]: x}
    for s in sessions:  # warm-up
        s.run(feeds)
    times = list(interleaved({i: (lambda s=s: s.run(feeds)) for i, s in enumerate(sessions)},
                             runs, block).values())
    orig_ms = median_ms(times[0])
    orig_mem = peak_session_mb(str(src), threads, runtime, shape)
    rows = []
    for (v, dst, report, t_rewrite), t_r in zip(built, times[1:], strict=True):
        ops = report.ops
        row = {
            "model": name, "size": f"{h}x{w}", "variant": v,
            "runtime": runtime + (" static" if static else ""),
            "orig_ms": orig_ms, "rect_ms": median_ms(t_r),
            "orig_mb": file_mb(src), "rect_mb": file_mb(dst),
            "orig_mem_mb": orig_mem,
            "rect_mem_mb": peak_session_mb(str(dst), threads, runtime, shape),
            "rewrite_s": t_rewrite, "converted": len(report.converted),
            "total_conv": len(report.layers),
            "other_ops": sum(r.converted for r in ops),
            "formulations": {f: sum(r.formulation == f for r in report.converted)
                             for f in sorted({r.formulation for r in report.converted})},
        }
        row["ratio"] = row["rect_ms"] / row["orig_ms"]
        if profile and runtime == "onnxruntime":
            row["profile_orig"], orig_nodes = profile_run(str(src), feeds, threads, tmp)
            row["profile_rect"], rect_nodes = profile_run(str(dst), feeds, threads, tmp)
            row["layers"] = layer_costs(report, str(src), str(dst), orig_nodes, rect_nodes)
        rows.append(row)
    return rows


def _top(by_op: dict, n: int = 5) -> str:
    return ", ".join(f"{k} {v:.0f}" for k, v in list(by_op.items())[:n])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--models", default="fcn,deeplab,lraspp,ppocr")
    ap.add_argument("--sizes", default="483x640,966x1280", help="HxW list")
    ap.add_argument("--runs", type=int, default=5)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--profile", action="store_true", help="onnxruntime only")
    ap.add_argument("--runtime", choices=("onnxruntime", "openvino"), default="onnxruntime",
                    help="where to time them (and the rewrites' --target)")
    ap.add_argument("--variants", default="default",
                    help="';'-separated rewrite settings to time: " + "; ".join(VARIANTS)
                    + " (tiled / auto variants take ',tol=PX', the --tile-tolerance; any"
                    " variant ',cost=TABLE', the cost_model)")
    ap.add_argument("--static", action="store_true",
                    help="OpenVINO: reshape every model to its benchmarked input (1, 3, H, W) "
                         "before compiling, as OpenVINO advises for its CPU plugin")
    ap.add_argument("--markdown", action="store_true", help="print a Markdown table")
    ap.add_argument("--block", type=int, default=1,
                    help="timed runs of a session in a row per round, after 0.25 s of untimed ones "
                         "(tools.support.common.interleaved: onnxruntime needs it)")
    args = ap.parse_args()
    if args.static and args.runtime != "openvino":
        ap.error("--static is for --runtime openvino (Model.reshape)")
    if args.block < 1:
        ap.error(f"--block must be at least 1, got {args.block}")
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for name in args.models.split(","):
            sizes = ["480x640"] if name == "ppocr" else args.sizes.split(",")
            for size in sizes:
                h, w = (int(v) for v in size.split("x"))
                for row in bench_one(name, h, w, args.runs, args.threads, args.profile,
                                     Path(tmp), args.variants.split(";"), args.runtime,
                                     args.static, args.block):
                    rows.append(row)
                    print(json.dumps(row), flush=True)
    if args.markdown:
        print(f"\n{cpu_line_now()}\n")
        print(markdown_header(["model", "input", "runtime", "settings", "rectified",
                               "original ms",
                               "rewritten ms", "ratio", "file MB (orig -> new)",
                               "session peak MB (orig -> new)", "rewrite s"]))
        for r in rows:
            forms = r.get("formulations", {})
            extra = ", ".join(f"{forms[f]} {f}" for f in (
                "mix+sample", "tiled", "RectConv", "RectSample+Conv", "mix+RectSum")
                if forms.get(f))
            done = f"{r['converted']}/{r['total_conv']} Conv" + (
                f" ({extra})" if extra else "") + (
                f" + {r['other_ops']} other" if r["other_ops"] else "")
            print(markdown_row([r["model"], r["size"], r["runtime"], r["variant"], done,
                                f"{r['orig_ms']:.0f}",
                                f"{r['rect_ms']:.0f}", f"{r['ratio']:.2f}",
                                f"{r['orig_mb']:.1f} -> {r['rect_mb']:.1f}",
                                f"{r['orig_mem_mb']:.0f} -> {r['rect_mem_mb']:.0f}",
                                f"{r['rewrite_s']:.1f}"]))
        for r in rows:
            if "layers" not in r:
                continue
            print(f"\n{r['model']} {r['size']} {r['variant']}: by op type (ms), original "
                  f"{_top(r['profile_orig'])}; rewritten {_top(r['profile_rect'])}")
            print("\n" + markdown_header(["layer", "kernel", "formulation", "original ms",
                                          "rewritten ms", "ratio"]))
            for lay in r["layers"][:12]:
                ratio = lay["rect_ms"] / lay["orig_ms"] if lay["orig_ms"] else float("nan")
                print(markdown_row([lay["layer"], lay["kernel"], lay["formulation"],
                                    f"{lay['orig_ms']:.1f}", f"{lay['rect_ms']:.1f}",
                                    f"{ratio:.2f}"]))


if __name__ == "__main__":
    main()
