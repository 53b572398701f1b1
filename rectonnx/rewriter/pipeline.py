"""`rewrite()`: Conv (kernel > 1) -> DeformConv with constant, camera-derived offsets, and the
rectified forms of pooling, ConvTranspose and nearest Resize (the `ops` setting), as a list of
passes (passes.py) over the model read once.

    read the source once (graph.prepare.Source); refuse a model rectonnx already rewrote
    -> the cameras as the network sees them, checked (Settings.network_cameras: crop,
       aspect ratio, coverage; a rig's at one size)
    -> prepare (opset >= 19, the image input's size fixed, constants folded, shapes)
    -> PASSES: explicit pads, rig batch, trace, plan, orientation, lower Convs, lower the
       other kinds, target, fold the per-channel ops after RectConvs (--kernels), outcome,
       provenance, fleet inputs

With `kernels` the Convs whose cost model says so take the native kernels' ops (domain
ai.rectonnx, graph/emit_kernels.py) for the target's runtime, the rest standard ops.

The batch axis stays as the model had it: with a dynamic batch the offsets are expanded
in-graph to the input's batch size. A rig (a list of cameras) makes a batch of one image per
camera, in the list's order; a dynamic batch takes frames x cameras (element f * N + i is
camera i), a fixed batch 1 becomes N. With `offsets_input` (a fleet model) the stored offset
fields are model inputs, named with a key of the model, settings and geometry (fleet.py
computes them per unit).
"""

from __future__ import annotations

import warnings
from collections.abc import Sequence
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any

import onnx
import onnx_ir as ir

from .. import native
from ..cameras import Camera
from ..errors import RectonnxError
from ..graph.prepare import Source, prepare, read_source
from ..settings import Settings
from . import provenance
from .passes import PASSES, Rewrite, run_passes
from .report import Report


@dataclass
class Rewritten:
    """A rewrite's result: the model, and the report (warnings included)."""

    model: onnx.ModelProto
    report: Report


def refuse_rewritten(source: Source) -> None:
    """A model rectonnx already rewrote is refused (its metadata says so), before any work."""
    meta = provenance.metadata(source.proto)
    if provenance.SETTINGS_KEY in meta:
        raise RectonnxError(
            f"{source.where}: was already rewritten by rectonnx (its metadata says so: "
            f"{meta.get(provenance.CONVERTED_KEY)} Conv layers rectified); rewrite the "
            "original model instead")


def start(model: onnx.ModelProto | str | Path, camera: Camera | Sequence[Camera],
          input_size: tuple[int, int] | None, settings: Settings) -> Rewrite:
    """The model read and prepared for the passes, for the cameras as the network sees
    them. With --kernels, kernels this machine cannot load are refused first: the model
    could not be checked or run here (rectonnx/native.py says how to build them)."""
    if settings.kernels:
        native.require(settings.target, "--kernels")
    source = read_source(model)
    refuse_rewritten(source)
    cameras, notes = settings.network_cameras(camera, input_size)
    prep = prepare(source, cameras[0].height, cameras[0].width, layout=settings.layout)
    return Rewrite(source, settings, cameras, prep, Report(warnings=list(notes)))


def rewrite_model(model: onnx.ModelProto | str | Path, camera: Camera | Sequence[Camera], *,
                  input_size: tuple[int, int] | None = None, settings: Settings | None = None,
                  **knobs: Any) -> Rewritten:
    """`rewrite`, returning the model and its report (the warnings in `report.warnings`,
    none emitted): what the command line and `check` call."""
    rw = start(model, camera, input_size, Settings.build(settings, **knobs))
    run_passes(rw, PASSES)
    return Rewritten(ir.to_proto(rw.model), rw.report)


def rewrite(model: onnx.ModelProto | str | Path, camera: Camera | Sequence[Camera], *,
            input_size: tuple[int, int] | None = None, report: Report | None = None,
            settings: Settings | None = None, **knobs: Any) -> onnx.ModelProto:
    """The model with every selected Conv (kernel > 1) rectified for `camera`.

    `camera` may be a list: a rig, one batch element per camera (module docstring).
    `input_size` (height, width) resizes the camera to the network's input size; by default
    the network runs at the calibration's (cropped) size. The knobs are those of
    `settings.Settings`, given as a `settings` object and/or keywords: `include` / `exclude`
    (regular expressions searched in each node's name and, for dynamo exports, in the torch
    module path the exporter recorded, so 'backbone' selects the same layers in either
    export as in the torch reference), `orientation` ('up', 'image', or 'auto': measured
    on the network, rewriter/orientation.py, the result in `report.orientation`), `scale`,
    `ops` (operator kinds, default settings.DEFAULT_OPS), `min_offset`, `depthwise`, `crop`
    (X, Y, W, H of the calibrated image the network sees), `up`, `stretch`, and the forms of
    the other operators. Pass a `Report` to receive the per-layer summary; the warnings are
    also emitted as Python warnings (`rewrite_model` returns them instead).

    Every If / Loop body is rewritten too. A model that rectifies nothing, a camera that
    cannot describe the image (a crop outside it, another aspect ratio, most of it without
    a ray) and a node whose input's place in the image is unknown raise RectonnxError,
    naming what; a node whose weight is not constant, whose input is no longer an image
    (after a Flatten, a Reshape folding the rows into the channels, ...) or holds the image
    in another axis order than NCHW, is left as it is with a warning (decide.py has the
    whole ladder). Such Convs (kernel > 1) are listed in `report.kept_regular`; with
    `strict=True` any of them is a RectonnxError naming it.
    """
    result = rewrite_model(model, camera, input_size=input_size, settings=settings, **knobs)
    for text in result.report.warnings:
        warnings.warn(text, stacklevel=2)
    if report is not None:
        for f in fields(Report):
            setattr(report, f.name, getattr(result.report, f.name))
    return result.model
