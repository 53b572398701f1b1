"""What the tools have in common (the tests use its paths and runners too): where the real
material is (the calibrations in ../shared/calib, the fixtures in models_fixture/, PP-OCRv4
inside the rapidocr wheel), the torchvision exports the benchmarks time, running a model in
onnxruntime, timing several callables interleaved, and the tables and the CPU line printed
beside every benchmark's numbers.

torch, onnx and onnxruntime are imported inside the functions that need them: importing this
module is cheap (tests/conftest.py does, for every test run).
"""

from __future__ import annotations

import statistics
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from rectonnx.runtimes.bench import SETTLE_S, timed_block

ROOT = Path(__file__).resolve().parents[2]  # the repository
CALIB = ROOT.parent / "shared" / "calib"  # real calibrations (their PROVENANCE.md is there)
WOODSCAPE = CALIB / "woodscape" / "front_FV.json"
FIXTURES = ROOT / "models_fixture"
WOODSCAPE_FIXTURE = FIXTURES / "woodscape_front_FV.json"  # a committed copy of WOODSCAPE
TINY_FCN = FIXTURES / "tiny_fcn.onnx"  # tools/dev/fixtures.py
GLYPH_FCN = FIXTURES / "glyph_fcn.onnx"  # tools/accuracy/train_glyphs.py


def ppocr_path() -> Path:
    """PP-OCRv4's text detector, as shipped inside the rapidocr-onnxruntime wheel."""
    import rapidocr_onnxruntime

    return Path(rapidocr_onnxruntime.__file__).parent / "models" / "ch_PP-OCRv4_det_infer.onnx"


# ---------------------------------------------------------------- torchvision exports

SEGMENTATION = ("fcn", "deeplab", "lraspp")  # the benchmarks' torchvision models


def segmentation_out(net: Any) -> Any:
    """A torchvision segmentation model's 'out' map as a module of its own (its dict output
    does not export). The model is the wrapper's `m`: exported names read `m.backbone...`."""
    import torch

    class Out(torch.nn.Module):
        def __init__(self, m):
            super().__init__()
            self.m = m

        def forward(self, x):
            return self.m(x)["out"]

    return Out(net)


def export_torchvision(name: str, path: Path, h: int, w: int) -> None:
    """FCN-ResNet50, DeepLabV3-ResNet50 or LRASPP-MobileNetV3 (`name` of SEGMENTATION) with
    random weights (seed 0), exported by the dynamo exporter at opset 20 for an HxW input."""
    import torch
    import torchvision

    seg = torchvision.models.segmentation
    ctor = {"fcn": seg.fcn_resnet50, "deeplab": seg.deeplabv3_resnet50,
            "lraspp": seg.lraspp_mobilenet_v3_large}[name]
    torch.manual_seed(0)
    kw = {"weights": None, "weights_backbone": None}
    if name != "lraspp":
        kw["aux_loss"] = False
    net = ctor(**kw).eval()
    torch.onnx.export(segmentation_out(net).eval(), (torch.rand(1, 3, h, w),), str(path),
                      dynamo=True, opset_version=20)


def file_mb(path: Path) -> float:
    """A model's size in MB with its external-data files (`name.onnx*`: the exporter may
    keep the weights beside the graph)."""
    return sum(p.stat().st_size for p in path.parent.glob(path.name + "*")) / 1e6


# ---------------------------------------------------------------- running and timing


def run_ort(model: Any, feeds: dict) -> list[np.ndarray]:
    """Run an ONNX model (a proto, its bytes or a path) once on onnxruntime's CPU provider
    (rectonnx.runtimes.open_session, the runtime's default threads): its outputs in order."""
    from rectonnx.runtimes import open_session

    return list(open_session(model).run(feeds).values())


def relative_error(actual: np.ndarray, expected: np.ndarray) -> float:
    """max |actual - expected| / max |expected|: the error relative to the output's scale."""
    return float(np.abs(actual - expected).max() / np.abs(expected).max())


def interleaved(calls: Mapping[str, Callable[[], object]], runs: int,
                block: int = 1, settle: float = SETTLE_S) -> dict[str, list[float]]:
    """The seconds of each call over `runs` rounds, the calls one after the other in each
    round (in the mapping's order), so that a change in the machine's load falls on all of
    them. Every round is timed: warm the calls up first. `block` > 1: in each round every
    call runs untimed for `settle` seconds (at least once), then `block` times timed, in a
    row (rectonnx.runtimes.bench.timed_block, as `rectonnx bench` times). onnxruntime's
    intra-op threads spin for more work after a run, so a session run after another's
    shares the cores with them for 50-120 ms (a depthwise 5x5 Conv of 2.5 ms took 7-14 ms
    in that window): alternated run by run, PP-OCRv4's original took 70-89 ms against 37-40
    ms alone, which flattered the rewrite's ratio (1.3x against 1.7x); OpenVINO's sessions
    ran alternated as alone."""
    if block < 1:
        raise ValueError(f"block must be at least 1, got {block}")
    times: dict[str, list[float]] = {k: [] for k in calls}
    for _ in range(runs):
        for k, call in calls.items():
            if block > 1:
                times[k] += timed_block(call, block, settle)
            else:
                t0 = time.perf_counter()
                call()
                times[k].append(time.perf_counter() - t0)
    return times


def median_ms(seconds: Sequence[float]) -> float:
    """The median of timings in seconds, in milliseconds."""
    return 1e3 * statistics.median(seconds)


# ---------------------------------------------------------------- tables and the CPU line


def markdown_row(cells: Iterable[object]) -> str:
    return "| " + " | ".join(str(c) for c in cells) + " |"


def markdown_header(head: Sequence[str]) -> str:
    """A Markdown table's header and its delimiter row, one delimiter cell per header cell
    (GitHub-flavoured Markdown renders no table where the counts differ)."""
    return markdown_row(head) + "\n|" + "---|" * len(head)


def markdown_table(head: Sequence[str], rows: Iterable[Iterable[object]]) -> str:
    return "\n".join([markdown_header(head), *(markdown_row(r) for r in rows)])


def text_table(rows: Sequence[Sequence[str]]) -> str:
    """Rows of strings as left-aligned columns two spaces apart (the first row the header)."""
    widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    return "\n".join("  ".join(c.ljust(w) for c, w in zip(r, widths, strict=True)).rstrip()
                     for r in rows)


def cpu_line_now() -> str:
    """`cpu: <lscpu model name>; <avx2 / avx512 flags>; <cores>; load average ...` now
    (rectonnx.runtimes.bench's line): every benchmark prints it beside its table."""
    from rectonnx.runtimes.bench import cpu_info, cpu_line

    return cpu_line(cpu_info())
