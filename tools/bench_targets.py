"""Which forms are fastest in each runtime (settings.TARGET_FORMS): each alternative form of
a model's rewrite timed against the default rewrite with `rectonnx bench`'s measurement
(rectonnx/runtimes/bench.py), in each runtime.

    python tools/bench_targets.py [--models fcn,ppocr] [--runs 7] [--threads 2]
                                  [--runtimes onnxruntime,openvino]

Variants: "DeformConv only" (no mix+sample, mixed_max_ratio 0) on both models, and the
other ONNX formulations of the rectified Resize / ConvTranspose (ops_formulation gather,
gather_nchw, gridsample) on PP-OCRv4 (FCN-ResNet50 has none: its upsampling is bilinear).
A ratio below 1 means the variant is faster than the default there.
"""

from __future__ import annotations

import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from tools.bench import CALIB, export_torchvision, ppocr_path  # noqa: E402

VARIANTS = {"DeformConv only": {"mixed_max_ratio": 0.0},
            "ops gather": {"ops_formulation": "gather"},
            "ops gather_nchw": {"ops_formulation": "gather_nchw"},
            "ops gridsample": {"ops_formulation": "gridsample"}}


def main() -> None:
    import argparse

    import rectonnx
    from rectonnx.runtimes.bench import bench, cpu_line

    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--models", default="fcn,ppocr")
    ap.add_argument("--runs", type=int, default=7)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--runtimes", default="onnxruntime,openvino")
    args = ap.parse_args()
    cam = rectonnx.load_camera(CALIB)
    rows, cpu = [], None
    with tempfile.TemporaryDirectory() as tmp:
        for name in args.models.split(","):
            if name == "ppocr":
                src, (h, w), label = ppocr_path(), (480, 640), "PP-OCRv4 det"
                variants = list(VARIANTS)
            else:
                (h, w), label = (483, 640), "FCN-ResNet50"
                src = Path(tmp) / "fcn.onnx"
                export_torchvision("fcn", src, h, w)
                variants = ["DeformConv only"]
            base = Path(tmp) / f"{name}_default.onnx"
            rectonnx.save_model(rectonnx.rewrite(str(src), cam, input_size=(h, w)), base)
            for v in variants:
                dst = Path(tmp) / f"{name}_{v.replace(' ', '_')}.onnx"
                rectonnx.save_model(rectonnx.rewrite(str(src), cam, input_size=(h, w),
                                                     **VARIANTS[v]), dst)
                for rt in args.runtimes.split(","):
                    print(f"{label}: {v} in {rt} ...", file=sys.stderr, flush=True)
                    res = bench(base, dst, runtime=rt, threads=args.threads, runs=args.runs,
                                memory=False, profile=False)
                    cpu = res.cpu
                    rows.append((label, v, rt, res))
    print(f"\n{cpu_line(cpu)}\n")
    print("| model | variant | runtime | default ms | variant ms | variant / default |")
    print("|---|---|---|---|---|---|")
    for label, v, rt, res in rows:
        print(f"| {label} | {v} | {rt} | {res.original.median_ms:.0f} | "
              f"{res.rewritten.median_ms:.0f} | {res.ratio:.2f} |")


if __name__ == "__main__":
    main()
