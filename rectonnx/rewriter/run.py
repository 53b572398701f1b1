"""The graph pass: Conv (kernel > 1) -> DeformConv with constant, camera-derived offsets, and
the rectified forms of pooling, ConvTranspose and nearest Resize (`ops`).

settings checked -> camera as the network sees it (up, crop, resize)
  -> prepare (load, opset >= 19, fix the image input's spatial size, fold constants, shapes)
  -> trace (where every tensor sits in the image); a merge whose inputs' sizes disagree
     at this input size is an error naming it and the sizes the model accepts (sizes.py)
  -> decide every candidate node, in the main graph and every If / Loop body (decide.py)
  -> lower the plans: Convs first, then the other kinds (lower.py; the ConvTranspose form
     contains a 1x1 Conv, which the Conv step must not see)
  -> provenance in the model's metadata (provenance.py).

The batch axis stays as the model had it: with a dynamic batch the offsets are expanded
in-graph to the input's batch size.
"""

from __future__ import annotations

import warnings
from pathlib import Path
from typing import Any

import onnx
import onnx_ir as ir

from ..cameras import Camera
from ..errors import RectonnxError
from ..geometry.maps import WARN_MISALIGNMENT, Alignment
from ..graph.prepare import graphs, prepare
from ..graph.sizes import clash_message, first_clash
from ..graph.trace import trace
from ..settings import Settings
from . import provenance
from .decide import Plan, decide, kind_of
from .lower import Context, conv_entry, explicit_dilated_same, lower_conv, lower_op, op_entry
from .report import MergeReport, Report


def report_merges(alignments: list[Alignment], report: Report) -> None:
    """The merges whose inputs sit apart, into the report; a warning for each past
    WARN_MISALIGNMENT pixels of the coarser input (each merge once: a body traced twice
    records it twice)."""
    seen = set()
    for a in alignments:
        if a.image_px <= 1e-9 or a.node in seen:
            continue
        seen.add(a.node)
        report.merges.append(MergeReport(a.node, a.op, a.image_px, a.input_px, a.place, a.why))
        if a.input_px > WARN_MISALIGNMENT:
            warnings.warn(f"{a.op} '{a.node}': its inputs sit up to {a.image_px:.2f} image "
                          f"pixels ({a.input_px:.2f} pixels of the coarser input) apart, as "
                          "odd input sizes make them; the result takes the place of input "
                          f"{a.place} ({a.why})", stacklevel=3)


def rewrite(model: onnx.ModelProto | str | Path, camera: Camera, *,
            input_size: tuple[int, int] | None = None, report: Report | None = None,
            settings: Settings | None = None, **knobs: Any) -> onnx.ModelProto:
    """The model with every selected Conv (kernel > 1) rectified for `camera`.

    `input_size` (height, width) resizes the camera to the network's input size; by default
    the network runs at the calibration's (cropped) size. The knobs are those of
    `settings.Settings`, given as a `settings` object and/or keywords: `include` / `exclude`
    (regular expressions searched in each node's name and, for dynamo exports, in the torch
    module path the exporter recorded, so 'backbone' selects the same layers in either
    export as in the torch reference), `orientation` ('up' or 'image'), `scale`, `ops`
    (operator kinds, default settings.DEFAULT_OPS), `min_offset`, `depthwise`, `crop`
    (X, Y, W, H of the calibrated image the network sees), `up`, and the forms of the other
    operators. Pass a `Report` to receive the per-layer summary.

    Every If / Loop body is rewritten too. A node whose input's place in the image is
    unknown raises RectonnxError naming it and the node responsible; one whose weight is
    not constant, or whose input is no longer an image (after a Flatten, a spatial
    Transpose, ...), is left as it is with a warning (decide.py has the whole ladder).
    """
    settings = Settings.build(settings, **knobs)
    camera = settings.network_camera(camera, input_size)
    report = report if report is not None else Report()
    prep = prepare(model, camera.height, camera.width, layout=settings.layout)
    irm, shapes = prep.model, prep.shapes
    if provenance.is_rewritten(irm):
        raise RectonnxError(
            f"{model if isinstance(model, str | Path) else 'model'}: was already rewritten by "
            f"rectonnx (its metadata says so: {irm.metadata_props.get('rectonnx.converted_layers')}"
            " Conv layers rectified); rewrite the original model instead")
    graph = irm.graph
    alignments: list[Alignment] = []
    maps = trace(graph, shapes, prep.starts, alignments)
    clash = first_clash(graph, shapes)
    if clash is not None:
        raise RectonnxError(clash_message(clash, maps, camera.height, camera.width))
    report_merges(alignments, report)
    taken = {v.name for g in graphs(graph) for n in g for v in n.outputs if v is not None}
    taken |= {v.name for v in graph.inputs}
    taken |= {name for g in graphs(graph) for name in g.initializers}
    ctx = Context(graph, shapes, maps, camera, settings, taken,
                  irm.opset_imports.get("", 19), prep.image)
    graph_inputs = {v.name for v in graph.inputs}

    convs, others = [], []
    for node in list(ir.traversal.RecursiveGraphIterator(graph)):
        kind = kind_of(node, settings.ops, shapes)
        if kind is None:
            continue
        if kind == "conv":
            explicit_dilated_same(node, shapes)
            entry = conv_entry(node, ctx)
            report.layers.append(entry)
        else:
            entry = op_entry(node, ctx)
            report.ops.append(entry)
        verdict = decide(node, kind, maps, shapes, graph_inputs, settings)
        if isinstance(verdict, Plan):
            (convs if kind == "conv" else others).append((node, verdict, entry))
        else:
            entry.reason = verdict.reason
    for node, plan, entry in convs:
        lower_conv(node, plan.map, entry, ctx, report.tile_plans)
    for node, plan, entry in others:
        lower_op(node, plan.kind, plan.map, entry, ctx)

    report.settings = {**settings.as_dict(), "input_size": [camera.width, camera.height],
                       "camera_model": camera.model}
    provenance.record(irm, settings, camera, len(report.converted),
                      sum(r.converted for r in report.ops))
    return ir.to_proto(irm)
