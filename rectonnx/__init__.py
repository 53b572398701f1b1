"""rectonnx: run CNNs trained on perspective images directly on fisheye images.

RectConv (Griffiths & Dansereau) as an ONNX graph pass: every Conv with a kernel larger than
1x1 becomes a DeformConv whose offsets are fixed, computed once from the camera calibration,
so that each kernel sees a locally rectified patch.

The API mirrors the command line: `rewrite` (rectonnx rewrite; `rewrite_model` returns the
model with its report), `check` (rectonnx check),
`inspect_model` (rectonnx info), `kernel_figure` (rectonnx show), `unit_offsets` /
`save_unit` / `load_unit` (rectonnx offsets), `load_camera` / `load_cameras`, and
`save_model` (the atomic writer rewrite uses). Each name is imported on first use, so that
`import rectonnx` (and `rectonnx --version`) stays fast.
"""

from __future__ import annotations

import importlib
from typing import Any

from .version import __version__

_API = {
    "Camera": "rectonnx.cameras",
    "load_camera": "rectonnx.cameras",
    "load_cameras": "rectonnx.cameras",
    "RectonnxError": "rectonnx.errors",
    "kernel_figure": "rectonnx.cli.figures",
    "save_model": "rectonnx.files",
    "camera_coverage": "rectonnx.cameras.coverage",
    "inspect_model": "rectonnx.info",
    "Report": "rectonnx.rewriter",
    "rewrite": "rectonnx.rewriter",
    "rewrite_model": "rectonnx.rewriter",
    "Rewritten": "rectonnx.rewriter",
    "Settings": "rectonnx.settings",
    "unit_offsets": "rectonnx.rewriter.fleet",
    "save_unit": "rectonnx.rewriter.fleet",
    "load_unit": "rectonnx.rewriter.fleet",
    "CheckResult": "rectonnx.verify",
    "check": "rectonnx.verify",
}

__all__ = ["Camera", "CheckResult", "RectonnxError", "Report", "Rewritten", "Settings",
           "__version__", "camera_coverage", "check", "inspect_model", "kernel_figure",
           "load_camera", "load_cameras", "load_unit", "rewrite", "rewrite_model", "save_model",
           "save_unit", "unit_offsets"]


def __getattr__(name: str) -> Any:
    if name not in _API:
        raise AttributeError(f"module 'rectonnx' has no attribute '{name}'")
    value = getattr(importlib.import_module(_API[name]), name)
    globals()[name] = value  # later lookups skip this function
    return value


def __dir__() -> list[str]:
    return __all__
