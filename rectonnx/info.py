"""`rectonnx info`: what `rewrite` would do to each Conv, without a calibration if need be
(on a probe camera: the decisions and traced scales are those of any camera)."""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import onnx
import onnx_ir as ir

from .cameras import Camera
from .errors import RectonnxError
from .graph.prepare import image_input_proto, image_layout, load_proto, spatial_axes
from .rewriter import Report, provenance
from .rewriter.passes import PASSES, Outcome, run_passes
from .rewriter.pipeline import start
from .settings import Settings

DEFAULT_SIZE = (512, 512)  # (H, W) assumed by `info` for a model of dynamic size


def model_input_size(model: onnx.ModelProto) -> tuple[int, int] | None:
    """The image input's fixed (H, W), or None when it is dynamic."""
    dims = image_input_proto(model).type.tensor_type.shape.dim
    ah, aw = spatial_axes(image_layout(ir.from_proto(model)))
    hw = [d.dim_value if d.HasField("dim_value") and d.dim_value > 0 else None
          for d in (dims[ah], dims[aw])]
    return None if None in hw else (int(hw[0]), int(hw[1]))


def probe_camera(height: int, width: int) -> Camera:
    """A nearly-pinhole camera (equidistant, 1/4 of a radian across the image): `rewrite` run
    with it shows which Convs it would convert without needing the user's calibration."""
    from .cameras.radial import PolynomialRadialLens

    f = 4.0 * max(width, height)
    return Camera(lens=PolynomialRadialLens([0.0, f], name="probe"), width=width,
                  height=height, A=np.eye(2), c=np.array([(width - 1) / 2, (height - 1) / 2]),
                  source="probe")


@dataclass
class Inspection:
    """What `rewrite` would do: its report (partial when it stopped at `error`)."""

    report: Report
    input_size: tuple[int, int]  # (H, W)
    size_source: str  # 'calibration', '--input-size', 'model', 'assumed'
    error: str | None
    warnings: list[str]
    with_camera: bool
    rewritten: dict = field(default_factory=dict)  # a rewritten model's own record


def rewritten_record(model: onnx.ModelProto) -> dict:
    """What a rewritten model says about itself: version, cameras (their hashes in batch
    order), input size, and a fleet model's key and inputs; {} for a model not rewritten."""
    if not provenance.is_rewritten(model):
        return {}
    meta = provenance.metadata(model)
    _, size, hashes = provenance.read(model)
    out = {"rectonnx": meta.get("rectonnx.version", ""), "input_size": [size[1], size[0]],
           "cameras": hashes.split(",") if hashes else []}
    if provenance.FLEET_KEY in meta:
        spec = json.loads(meta[provenance.FLEET_KEY])
        out["fleet_key"] = spec.get("key", "")
        out["offsets_inputs"] = [r.get("input", "") for r in spec.get("inputs", [])]
    return out


def inspect_model(model: onnx.ModelProto | str | Path, camera: Camera | None = None,
                  input_size: tuple[int, int] | None = None, *,
                  settings: Settings | None = None, **knobs) -> Inspection:
    """Run the pass up to its outcome, without writing anything; with no camera, on a probe
    camera (the offsets are then meaningless, the decisions and traced scales are those of
    any camera). The knobs are rewrite's (`orientation='auto'` measures the network as
    rewrite does: report.orientation)."""
    proto = load_proto(model)
    if input_size is not None:
        size, source = input_size, "--input-size"
    elif camera is not None:
        size, source = (camera.height, camera.width), "calibration"
    elif (fixed := model_input_size(proto)) is not None:
        size, source = fixed, "model"
    else:
        size, source = DEFAULT_SIZE, "assumed"
    cam = camera if camera is not None else probe_camera(*size)
    report, error = Report(), None
    try:
        rw = start(proto, cam, size, Settings.build(settings, **knobs))
        report = rw.report
        run_passes(rw, PASSES[:PASSES.index(Outcome)])
    except RectonnxError as e:
        error = str(e)
    return Inspection(report, tuple(size), source, error, list(report.warnings),
                      camera is not None, rewritten_record(proto))
