"""The passes of a rewrite, each with one job, in the style of onnx-ir's pass infrastructure
(`onnx_ir.passes`): a pass is an object whose call takes the model and returns a result that
says whether it changed it and what (`Step.what`, kept in the report's `passes`).

They share one `Rewrite`: the source read once, the settings, the cameras as the network sees
them, the prepared model, and what earlier passes found (the trace, the plans); it is also
what the rewrite returns: the report, warnings included.

    ExplicitPads  a dilated Conv's auto_pad SAME_* as the explicit pads it means
    RigBatch      a rig's batch: a fixed batch 1 becomes one image per camera
    Trace         where every tensor sits in the image; sizes that clash; merges apart
    Plan          every rule decides (rules.py): Plan or Skip; nothing changes
    Orientation   --orientation auto measured on the network (only when there is a plan)
    LowerConvs    the planned Convs rectified (lower.py)
    LowerOps      then the other kinds: their forms contain a 1x1 Conv, which the Conv
                  lowering must not see
    Target        the forms a runtime needs that onnxruntime does not (graph/targets.py)
    FoldEpilogue  --kernels: the per-channel BatchNormalization / Mul / Add after a RectConv
                  folded into its weight and bias, the activation after them into its
                  loop, as a runtime does for its own Conv (graph/fold.py)
    Outcome       a rewrite that rectifies nothing is refused, and with `strict` one that
                  keeps a k>1 Conv regular for a reason other than the selection
    Provenance    the settings and the calibration's hash in the metadata (provenance.py)
    FleetInputs   a fleet model's offsets inputs named with its key (fleet.py)
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Sequence
from dataclasses import dataclass, field, replace

import onnx_ir as ir
import onnx_ir.passes
import onnx_ir.passes.common

from ..cameras import Camera
from ..errors import RectonnxError
from ..geometry.maps import WARN_MISALIGNMENT, Alignment
from ..graph.fold import fold_rect_conv_epilogues
from ..graph.prepare import (
    Prepared,
    Source,
    batch_fixed_inside,
    explicit_dilated_pads,
    graphs,
    infer_shapes,
)
from ..graph.sizes import clash_message, first_clash
from ..graph.targets import finite_masks, symmetric_pads
from ..graph.trace import trace
from ..settings import DEFAULT_OPS, Settings
from . import provenance
from .decide import Plan
from .lower import Context
from .orientation import measure as measure_orientation
from .report import LayerReport, MergeReport, OpReport, PassRecord, Report
from .rules import ConvRule, Rule, rule_for


@dataclass
class Planned:
    """A node a rule will rectify, with its plan and its report entry."""

    rule: Rule
    node: ir.Node
    plan: Plan
    entry: LayerReport | OpReport


@dataclass
class Rewrite:
    """What the passes of one rewrite share and make (module docstring)."""

    source: Source
    settings: Settings
    cameras: list[Camera]  # as the network sees them: one, or a rig's in batch order
    prepared: Prepared
    report: Report
    maps: dict = field(default_factory=dict)
    planned: list[Planned] = field(default_factory=list)
    context: Context | None = None  # the lowering's, made by the first lowering pass

    @property
    def model(self) -> ir.Model:
        return self.prepared.model

    def record_settings(self) -> None:
        """The settings used, as the report (and --json) gives them."""
        camera = self.cameras[0]
        self.report.settings = {**self.settings.as_dict(),
                                "input_size": [camera.width, camera.height],
                                "camera_model": camera.model}
        if len(self.cameras) > 1:
            self.report.settings["cameras"] = [c.model for c in self.cameras]

    def lowering(self) -> Context:
        """The lowering context, made once: after the trace and the orientation, on the
        graph's names as they are then."""
        if self.context is None:
            graph, shapes = self.model.graph, self.prepared.shapes
            taken = {v.name for g in graphs(graph) for n in g for v in n.outputs
                     if v is not None}
            taken |= {v.name for v in graph.inputs}
            taken |= {name for g in graphs(graph) for name in g.initializers}
            self.context = Context(graph, shapes, self.maps, self.cameras, self.settings,
                                   taken, self.model.opset_imports.get("", 19),
                                   self.prepared.image, warnings=self.report.warnings,
                                   tile_plans=self.report.tile_plans)
        return self.context


@dataclass
class Step(onnx_ir.passes.PassResult):
    """A pass's result: the model, whether it changed, and what it did (one line)."""

    what: str = ""


class Pass(onnx_ir.passes.InPlacePass):
    """One pass of a rewrite (module docstring); `call` returns `self.done(...)`."""

    name = ""

    def __init__(self, rw: Rewrite):
        self.rw = rw

    def done(self, model: ir.Model, changed: bool, what: str) -> Step:
        return Step(model, changed, what)


def run_passes(rw: Rewrite, passes: Sequence[type[Pass]]) -> None:
    """Run `passes` in order on the rewrite's model, each recorded in the report. An error
    in the input stops the sequence as a RectonnxError (never wrapped)."""
    for cls in passes:
        p = cls(rw)
        step = p(rw.model)
        rw.report.passes.append(PassRecord(p.name, bool(step.modified), step.what))


def _plural(n: int, what: str) -> str:
    return f"{n} {what}" + ("" if n == 1 else "s")


class ExplicitPads(Pass):
    name = "explicit-pads"

    def call(self, model: ir.Model) -> Step:
        """Every Conv candidate's dilated auto_pad SAME_* as explicit pads: onnxruntime
        refuses the former, even on a Conv the pass leaves alone."""
        rw = self.rw
        if "conv" not in rw.settings.ops:
            return self.done(model, False, "conv not in ops")
        rule, shapes = ConvRule(), rw.prepared.shapes
        n = sum(explicit_dilated_pads(node, shapes)
                for node in list(ir.traversal.RecursiveGraphIterator(model.graph))
                if rule.matches(node, shapes))
        return self.done(model, n > 0, f"{_plural(n, 'dilated Conv')} given explicit pads")


class RigBatch(Pass):
    name = "rig-batch"

    def call(self, model: ir.Model) -> Step:
        """A rig's batch: a fixed batch 1 becomes N (frames x cameras stays dynamic); any
        other fixed batch, or a batch fixed inside the graph, is refused."""
        n = len(self.rw.cameras)
        if n == 1:
            return self.done(model, False, "one camera")
        image = self.rw.prepared.image
        b = image.shape[0]
        if not isinstance(b, int):
            inside = batch_fixed_inside(model, n)
            if inside is not None:
                raise RectonnxError(
                    f"the model fixes its batch inside the graph: output '{inside[0]}' has a "
                    f"batch of {inside[1]} when the input has {n} images; export it with a "
                    f"batch axis that runs through, for a rig of {n} cameras")
            return self.done(model, False, f"a rig of {n}: the batch is dynamic")
        if b == n:
            return self.done(model, False, f"a rig of {n}: the batch is already {n}")
        if b != 1:
            raise RectonnxError(f"model input '{image.name}' has a fixed batch {b}; a rig of "
                                f"{n} cameras needs a batch of 1 (made {n}), {n}, or a "
                                "dynamic one")
        outputs = model.graph.outputs
        recorded = [v.shape for v in outputs]
        for v in outputs:  # what the export recorded holds for batch 1: inferred anew
            v.shape = None if v.shape is None else ir.Shape([None] * len(v.shape))
        shapes = infer_shapes(model, batch=n)
        for v, old in zip(outputs, recorded, strict=True):
            s = shapes.get(v.name)
            if s and isinstance(s[0], int) and s[0] != n:
                raise RectonnxError(
                    f"the model fixes its batch inside the graph: output '{v.name}' has a "
                    f"batch of {s[0]} when the input has {n} images; export it with a "
                    f"dynamic batch for a rig of {n} cameras")
            v.shape = old if old is None or not s else ir.Shape(
                [d if d is not None else o for d, o in zip(s, old, strict=True)])
        image.shape = ir.Shape([n, *list(image.shape)[1:]])
        return self.done(model, True, f"the input's batch 1 made {n}, one image per camera")


class Trace(Pass):
    name = "trace"

    def call(self, model: ir.Model) -> Step:
        """Where every tensor sits in the image; a merge whose inputs' sizes disagree at this
        input size is an error naming it and the sizes the model accepts (graph/sizes.py);
        the merges whose inputs sit apart go into the report."""
        rw = self.rw
        prep, camera = rw.prepared, rw.cameras[0]
        alignments: list[Alignment] = []
        rw.maps = trace(model.graph, prep.shapes, prep.starts, alignments)
        clash = first_clash(model.graph, prep.shapes)
        if clash is not None:
            raise RectonnxError(clash_message(clash, rw.maps, camera.height, camera.width))
        seen = set()
        for a in alignments:  # each merge once: a body traced twice records it twice
            if a.image_px <= 1e-9 or a.node in seen:
                continue
            seen.add(a.node)
            rw.report.merges.append(MergeReport(a.node, a.op, a.image_px, a.input_px,
                                                a.place, a.why))
            if a.input_px > WARN_MISALIGNMENT:
                rw.report.warnings.append(
                    f"{a.op} '{a.node}': its inputs sit up to {a.image_px:.2f} image pixels "
                    f"({a.input_px:.2f} pixels of the coarser input) apart, as odd input "
                    f"sizes make them; the result takes the place of input {a.place} "
                    f"({a.why})")
        return self.done(model, False, f"{len(rw.maps)} tensors placed in the image, "
                                       f"{_plural(len(seen), 'merge')} apart")


class PlanNodes(Pass):
    name = "plan"

    def call(self, model: ir.Model) -> Step:
        """Every candidate node's rule decides (rules.py); nothing in the graph changes."""
        rw = self.rw
        shapes, settings = rw.prepared.shapes, rw.settings
        graph_inputs = {v.name for v in model.graph.inputs}
        for node in list(ir.traversal.RecursiveGraphIterator(model.graph)):
            rule = rule_for(node, settings.ops, shapes)
            if rule is None:
                continue
            entry = rule.entry(node, shapes, rw.maps)
            (rw.report.layers if rule.kind == "conv" else rw.report.ops).append(entry)
            verdict = rule.check(node, rw.maps, shapes, graph_inputs, settings)
            if isinstance(verdict, Plan):
                rw.planned.append(Planned(rule, node, verdict, entry))
            else:
                entry.reason, entry.deselected = verdict.reason, verdict.chosen
                if verdict.warning:
                    rw.report.warnings.append(verdict.warning)
        n = len(rw.report.layers) + len(rw.report.ops)
        return self.done(model, False, f"{len(rw.planned)} of {_plural(n, 'candidate')} "
                                       "planned")


class Orientation(Pass):
    name = "orientation"

    def call(self, model: ir.Model) -> Step:
        """--orientation auto: the network's rotation sensitivity, measured on the source
        model in onnxruntime (orientation.py, cached), chooses up or image. The settings
        are final from here on (the report records them)."""
        rw = self.rw
        if rw.settings.orientation != "auto":
            what = f"given: {rw.settings.orientation}"
        elif not rw.planned:
            what = "nothing planned: not measured"
        else:
            sensitivity = measure_orientation(rw.source, layout=rw.settings.layout)
            rw.settings = replace(rw.settings, orientation=sensitivity.choice)
            rw.report.orientation = {"requested": "auto", **sensitivity.as_dict()}
            what = f"auto -> {sensitivity.choice} (sensitivity {sensitivity.value:.2f})"
        rw.record_settings()  # final from here on
        return self.done(model, False, what)


class LowerConvs(Pass):
    name = "lower-convs"
    convs = True

    def call(self, model: ir.Model) -> Step:
        """The planned nodes of this pass's kinds replaced by their rectified forms."""
        ctx = self.rw.lowering()
        mine = [p for p in self.rw.planned if (p.rule.kind == "conv") == self.convs]
        for p in mine:
            p.rule.rewrite(p.node, p.plan, p.entry, ctx)
        done = sum(bool(p.entry.converted) for p in mine)
        return self.done(model, done > 0, f"{done} of {len(mine)} planned rectified")


class LowerOps(LowerConvs):
    name = "lower-ops"
    convs = False


class Target(Pass):
    name = "target"

    def call(self, model: ir.Model) -> Step:
        """--target tensorrt: symmetric DeformConv pads (an explicit Pad for the rest) and
        no -inf constants (graph/targets.py); the other targets need nothing here."""
        rw = self.rw
        if rw.settings.target != "tensorrt":
            return self.done(model, False, f"{rw.settings.target}: nothing to change")
        ctx = rw.lowering()
        padded = symmetric_pads(model.graph, ctx.taken)
        masks = finite_masks(model.graph)
        for entry in {id(ctx.made[n]): ctx.made[n] for n in padded if n in ctx.made}.values():
            entry.formulation += " + explicit Pad"
        return self.done(model, bool(padded or masks),
                         f"{_plural(len(padded), 'DeformConv')} given an explicit Pad, "
                         f"{_plural(len(masks), '-inf constant')} made finite")


class FoldEpilogue(Pass):
    name = "fold-epilogue"

    def call(self, model: ir.Model) -> Step:
        """--kernels: fold the per-channel affine ops and the activation after each RectConv
        into it (graph/fold.py); the standard forms are left as they are."""
        rw = self.rw
        if not rw.settings.kernels:
            return self.done(model, False, "no kernels: nothing to fold")
        if not rw.settings.fold_epilogue:
            return self.done(model, False, "fold_epilogue off: nothing folded")
        done = fold_rect_conv_epilogues(model.graph, rw.lowering().taken)
        if done:
            onnx_ir.passes.common.RemoveUnusedNodesPass()(model)
        ops = sum(len(f.ops) for f in done)
        acts = sum(1 for f in done if f.activation)
        return self.done(model, bool(done), f"{_plural(ops, 'op')} folded into "
                                            f"{_plural(len(done), 'RectConv')} "
                                            f"({_plural(acts, 'activation')} among them)")


class Outcome(Pass):
    name = "outcome"

    def call(self, model: ir.Model) -> Step:
        """A rewrite that rectifies nothing is refused, saying why: no Conv rectified (and
        conv in ops), or nothing of the kinds in ops; with `strict`, so is one that keeps a
        Conv with a kernel > 1 regular for a reason other than the user's selection
        (report.kept_regular, which the summary line counts otherwise); rectified Convs
        that keep the regular kernel somewhere (taps without a ray) are a warning."""
        rw = self.rw
        report, where, ops = rw.report, rw.source.where, rw.settings.ops
        if rw.settings.strict and report.kept_regular:
            first, rest = report.kept_regular[0], [r.name for r in report.kept_regular[1:]]
            more = "" if not rest else (
                f" (and {len(rest)} more: " + ", ".join(f"'{n}'" for n in rest[:5])
                + (", ..." if len(rest) > 5 else "") + ")")
            raise RectonnxError(
                f"{where}: strict: Conv '{first.name}' would be kept regular: {first.reason}"
                f"{more}. Exclude such layers with --exclude, or rewrite without --strict to "
                "keep them regular (a warning)")
        conv = report.converted
        if conv or ("conv" not in ops and any(r.converted for r in report.ops)):
            partial = [r for r in conv if r.fallback]
            if partial:
                worst = max(partial, key=lambda r: r.fallback)
                report.warnings.append(
                    f"{len(partial)} rectified Conv layers keep the regular kernel at some "
                    f"output locations, whose taps have no ray in the calibration (most: "
                    f"{worst.fallback:.2%} of the locations in '{worst.name}')")
            kept = report.kept_line()
            return self.done(model, False, f"{len(conv)} of {len(report.layers)} Conv "
                                           "layers rectified" + (f"; {kept}" if kept else ""))
        if "conv" not in ops:
            raise RectonnxError(
                f"{where}: nothing was rectified: 'conv' is not in --ops "
                f"({', '.join(ops) or 'none'}), and no node of those kinds could be "
                f"({len(report.ops)} found). Add conv to --ops (the default is "
                f"{','.join(DEFAULT_OPS)})")
        kinds = sorted({r.reason for r in report.layers})
        n = len(report.layers)
        raise RectonnxError(
            f"{where}: no Conv was rectified ({_plural(n, 'Conv layer')}"
            + (f": {', '.join(kinds)}" if kinds else "") + "). " + _what_to_do(kinds))


def _what_to_do(reasons: list[str]) -> str:
    """What to do when no Conv was rectified, from why each was kept."""
    if "not selected" in reasons:
        return "Check --include/--exclude"
    if any(r.startswith("offsets below min_offset") for r in reasons):
        return "Lower --min-offset (the layers' largest offsets are given above)"
    if any(r.startswith("no rectified location") for r in reasons):
        return ("No kernel's taps have rays in the calibration at this size; check "
                "--input-size and --crop")
    return "rectonnx only changes 2D Convs with a kernel larger than 1x1"


class Provenance(Pass):
    name = "provenance"

    def call(self, model: ir.Model) -> Step:
        """The version, the calibration's hash, the settings and the counts in the model's
        metadata (provenance.py)."""
        rw = self.rw
        report = rw.report
        provenance.record(model, rw.settings, rw.cameras, len(report.converted),
                          sum(r.converted for r in report.ops), report.orientation)
        return self.done(model, True, "rectonnx metadata recorded")


class FleetInputs(Pass):
    name = "fleet-inputs"

    def call(self, model: ir.Model) -> Step:
        """--offsets-input: every offsets input named `<field>.<key>`, the key hashing the
        source model, the settings and the geometries, so that arrays made for another
        model, size or settings are refused by name (in any onnxruntime); the geometries
        recorded for fleet.py."""
        rw = self.rw
        if not rw.settings.offsets_input:
            return self.done(model, False, "not a fleet model")
        fleet = rw.lowering().fleet
        if not fleet:
            raise RectonnxError("--offsets-input: no Conv was rectified, so the model has no "
                                "offsets to take as inputs")
        settings_json = model.metadata_props[provenance.SETTINGS_KEY]
        doc = {"model_sha256": rw.source.digest, "settings": settings_json,
               "inputs": [f.as_dict() for f in fleet]}
        key = hashlib.sha256(json.dumps(doc, sort_keys=True).encode()).hexdigest()[:12]
        by_name = {v.name: v for v in model.graph.inputs}
        for f in fleet:
            by_name[f.name].name = f.name = f"{f.name}.{key}"
        model.metadata_props[provenance.FLEET_KEY] = json.dumps(
            {"key": key, "inputs": [f.as_dict() for f in fleet]}, sort_keys=True)
        rw.report.settings["fleet_key"] = key
        return self.done(model, True, f"{_plural(len(fleet), 'offsets input')}, key {key}")


# the pass of a whole rewrite, in order; `info` runs those before Outcome
PASSES: tuple[type[Pass], ...] = (ExplicitPads, RigBatch, Trace, PlanNodes, Orientation,
                                  LowerConvs, LowerOps, Target, FoldEpilogue, Outcome,
                                  Provenance, FleetInputs)
