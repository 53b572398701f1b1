"""Every knob of a rewrite in one place: its default, its check, its metadata form.

`Settings` is what `rewrite`, the torch reference and `check` share. A rewritten model
records them (with the input size and camera model) as JSON in its `rectonnx.settings`
metadata; `Settings.from_metadata` reads them back with the same checks as the API, so a
tampered or older file gives one clear error naming the field, and `check` reproduces a
rewrite from the file alone (the crop and the up direction included). Keys missing from an
older file take the behaviour of the release that wrote it (`ops`: Convs only).

The selection rule (`selected`) lives here too: --include / --exclude are searched in every
name a layer is known by (the ONNX node name and the torch module path the exporter
recorded; in the reference, the module path or the fx node name).
"""

from __future__ import annotations

import json
import math
import re
import reprlib
from collections.abc import Iterable, Sequence
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path
from typing import Any

import numpy as np

from .cameras import Camera
from .cameras.coverage import check_camera, check_crop, check_input_size
from .errors import RectonnxError
from .geometry.forms import (
    COST_MODEL_RUNTIMES,
    COST_MODELS,
    DEFAULT_COST_MODEL,
    DEFAULT_FUSED_MAX_SAMPLES,
    DEFAULT_FUSED_MAX_WEIGHT_BYTES,
    DEFAULT_MIXED_MAX_BYTES,
    DEFAULT_MIXED_MAX_RATIO,
    DEFAULT_TILED_MARGIN,
    KERNEL_COST_MODELS,
    KERNEL_FORMULATIONS,
    KERNEL_RUNTIMES,
    FormRule,
)
from .geometry.im2col import DEFAULT_MAX_COLUMN_BYTES, DEFAULT_MAX_TABLE_BYTES
from .geometry.kernels import (
    DEFAULT_INTERP_TOLERANCE,
    DEFAULT_MAX_FIELD_BYTES,
    ORIENTATIONS,
    ConvGeometry,
    LayerOffsets,
    layer_offsets,
)
from .geometry.sampling import (
    DEFAULT_POOL_SAMPLING,
    DEFAULT_TRANSPOSE_FORM,
    DEFAULT_UPSAMPLE_ANCHOR,
    POOL_SAMPLINGS,
    TRANSPOSE_FORMS,
    UPSAMPLE_ANCHORS,
)
from .geometry.tiles import DEFAULT_MAX_TILED_BYTES, DEFAULT_TILE_TOLERANCE

OP_KINDS = ("conv", "pool", "convtranspose", "resize")
DEFAULT_OPS = ("conv", "convtranspose", "resize")  # measured: docs/spatial_ops.md
LEGACY_OPS = ("conv",)  # what a file written before --ops was rewritten with
# ONNX formulations of the rectified pooling and Resize (graph/emit_ops.py; ConvTranspose
# has the two gather layouts only), measured against each other by
# `python -m tools.bench.layers --only spatial`
OPS_FORMULATIONS = ("gather", "gather_nchw", "deformconv", "gridsample")
LAYOUTS = ("auto", "nchw", "nhwc")  # of the image input (auto: read from the graph)
# "auto": measured from the network by `rewrite` (rewriter/orientation.py), which records the
# orientation it chose, so a rewritten model's metadata never says "auto"
ORIENTATION_CHOICES = (*ORIENTATIONS, "auto")
# --target: the runtime the model is for, and the forms it sets (docs/runtimes.md; a knob
# given too wins). onnxruntime: the defaults (measured there). openvino: the rectified
# pooling / Resize as gather_nchw, whose DeformConv form OpenVINO 2026.5 runs slowly
# (PP-OCRv4 at 480x640: 0.73x the default's time there, 1.31x in onnxruntime; mix+sample
# kept: without it FCN-ResNet50 took 1.16x, PP-OCRv4 0.91x;
# `python -m tools.bench.runtimes --forms`).
# tensorrt: the defaults with symmetric DeformConv pads and no -inf constants
# (graph/targets.py). portable: no DeformConv anywhere, for runtimes without it (TensorRT
# < 10.1, TFLite / LiteRT, CoreML, most NPUs): Convs in the tiled form (an approximation
# within tile_tolerance, geometry/tiles.py; a layer whose tiles cannot meet it, exact in
# the im2col form, geometry/im2col.py), pooling / Resize as Gather; ConvTranspose's only
# form is a Gather already. A target's promise holds whatever else is given: a knob that
# would break it is refused (`_target_holds`), never silently overridden either way.
TARGETS = ("onnxruntime", "openvino", "tensorrt", "portable")
TARGET_FORMS: dict[str, dict[str, Any]] = {
    "onnxruntime": {}, "openvino": {"ops_formulation": "gather_nchw"}, "tensorrt": {},
    "portable": {"form": "tiled", "ops_formulation": "gather"}}
# the family of a rectified Conv's form: exact (DeformConv / mix+sample), tiled (offsets held
# constant over tiles, no DeformConv: geometry/tiles.py), or chosen per layer by cost
FORMS = ("exact", "tiled", "auto")
# a fleet model stores each field this many times finer than its rewrite camera needs: the
# bilinear interpolation error grows with the square of the step, so units up to ~4x as
# curved still meet the tolerance (rewriter/fleet.py warns for those that do not)
DEFAULT_FLEET_MARGIN = 2


def parse_ops(ops: str | Iterable[str] | None) -> tuple[str, ...]:
    """The operator kinds to rectify, from 'conv,pool' / 'all' / an iterable of kinds."""
    if ops is None:
        return DEFAULT_OPS
    if isinstance(ops, str):
        items = [s.strip() for s in ops.split(",")]
    elif isinstance(ops, Iterable) and all(isinstance(s, str) for s in ops):
        items = [s.strip() for s in ops]
    else:
        raise RectonnxError(f"--ops: expected operator kinds ({', '.join(OP_KINDS)}), got "
                            f"{ops!r}")
    items = [s for s in items if s]
    if "all" in items:
        if items != ["all"]:
            raise RectonnxError(f"--ops: 'all' stands alone (it means {', '.join(OP_KINDS)}); "
                                f"got {','.join(items)}")
        return OP_KINDS
    bad = [s for s in items if s not in OP_KINDS]
    if bad:
        raise RectonnxError(f"--ops: unknown operator kind(s) {bad}; choose from "
                            f"{', '.join(OP_KINDS)}, or 'all' alone")
    return tuple(k for k in OP_KINDS if k in items)


def _number(v: Any) -> bool:
    """A finite int or float (an int too large for a float, e.g. 10**400, is not)."""
    if not isinstance(v, int | float) or isinstance(v, bool):
        return False
    try:
        return math.isfinite(v)
    except OverflowError:
        return False


def _integer(v: Any) -> bool:
    """An int that is not a bool."""
    return isinstance(v, int) and not isinstance(v, bool)


def _regex(v: Any, what: str) -> str | None:
    if v is None:
        return None
    if not isinstance(v, str):
        raise RectonnxError(f"{what}: expected a regular expression (a string), got {v!r}")
    try:
        re.compile(v)
    except re.error as e:
        raise RectonnxError(f"{what}: invalid regular expression '{v}': {e}") from e
    return v


def _choice(v: Any, choices: tuple[str, ...], what: str) -> str:
    if v not in choices:
        raise RectonnxError(f"{what} must be one of {choices}, got {v!r}")
    return v


def _target(v: Any) -> str:
    return _choice(v, TARGETS, "target")


def _target_holds(s: Settings) -> None:
    """Refuse the settings a target's promise cannot hold with: `portable` writes no
    DeformConv, so its Convs are tiled (`form` 'tiled'; 'exact' and 'auto' would write
    DeformConv), its other operators not in the 'deformconv' formulation, and no fleet
    model (whose offset inputs feed DeformConv)."""
    if s.target != "portable":
        return
    why = "target 'portable' writes no DeformConv"
    if s.form != "tiled":
        raise RectonnxError(f"{why}, but form '{s.form}' would (--form {s.form}); leave "
                            "--form out (portable tiles every Conv, exactly in the im2col form "
                            "where tiles cannot meet --tile-tolerance), or give another "
                            "--target")
    if s.ops_formulation == "deformconv":
        raise RectonnxError(f"{why}, but ops_formulation 'deformconv' would; give "
                            "ops_formulation 'gather' (its default), 'gather_nchw' or "
                            "'gridsample'")
    if s.offsets_input:
        raise RectonnxError(f"{why}, but --offsets-input feeds the offsets to DeformConv "
                            "nodes (a fleet model); rewrite for each unit with --target "
                            "portable, or give another --target for a fleet model")
def default_cost_model(kernels: bool, target: str) -> str:
    """The `cost_model` where none is given: with `kernels`, the table of the target's
    runtime (geometry.forms.KERNEL_COST_MODELS), else the onnxruntime one."""
    return KERNEL_COST_MODELS.get(target, DEFAULT_COST_MODEL) if kernels else \
        DEFAULT_COST_MODEL


def _kernels_hold(s: Settings) -> None:
    """Refuse the settings `kernels` cannot hold with: the kernels run in onnxruntime and
    OpenVINO only, take the exact forms only (each layer's is chosen by the cost model, so
    form tiled / auto have nothing to choose), and need a cost model measured on them in the
    target's runtime."""
    if not s.kernels:
        return
    if s.target not in KERNEL_RUNTIMES:
        raise RectonnxError(f"--kernels: the rectonnx kernels run in "
                            f"{' and '.join(KERNEL_RUNTIMES)} only, not --target {s.target}; "
                            "give --target onnxruntime or openvino, or leave --kernels out")
    if s.form != "exact":
        raise RectonnxError(f"--kernels chooses among the exact forms per layer (DeformConv, "
                            f"mix+sample, {', '.join(KERNEL_FORMULATIONS)}) and does not "
                            f"combine with --form {s.form}; leave --form out")
    tables = [n for n, t in COST_MODELS.items() if COST_MODEL_RUNTIMES.get(n) == s.target
              and any(f in t for f in KERNEL_FORMULATIONS)]
    if s.cost_model not in tables:
        raise RectonnxError(f"--kernels: cost_model '{s.cost_model}' has no timings of the "
                            f"kernels in {s.target}; the ones that have: "
                            f"{', '.join(tables) or 'none'}")


@dataclass(frozen=True)
class Settings:
    """The knobs of one rewrite (docs/cli.md). Construct with keywords;
    `checked()` validates and normalises them (rewrite does it for you)."""

    include: str | None = None  # regular expression on layer names (`selected`)
    exclude: str | None = None
    orientation: str = "up"  # kernel rows along the camera's up, the image's x, or "auto"
    scale: float = 1.0  # rectified kernel size relative to the measured tap spacing
    ops: tuple[str, ...] = DEFAULT_OPS  # operator kinds rectified (OP_KINDS)
    min_offset: float = 0.0  # keep Convs whose largest offset is below this (px)
    depthwise: bool = True  # False: keep depthwise Convs
    crop: tuple[int, int, int, int] | None = None  # x, y, w, h of the calibrated image
    up: tuple[float, float, float] | None = None  # the world's up in the camera frame
    pool_sampling: str = DEFAULT_POOL_SAMPLING  # rectified pooling taps: round / bilinear
    transpose_form: str = DEFAULT_TRANSPOSE_FORM  # rectified ConvTranspose form
    upsample_anchor: str = DEFAULT_UPSAMPLE_ANCHOR  # rectified nearest Resize anchor
    ops_formulation: str = "deformconv"  # ONNX form of rectified pooling / Resize
    layout: str = "auto"  # the image input's: nchw, nhwc, or read from the graph
    mixed_max_ratio: float = DEFAULT_MIXED_MAX_RATIO  # "mix+sample" when O <= C * this
    mixed_max_bytes: int = DEFAULT_MIXED_MAX_BYTES  # and its mixed tensor is no larger
    offsets_input: bool = False  # the Conv offsets as model inputs (a fleet model)
    target: str = "onnxruntime"  # the runtime it is for (TARGETS; build() sets its forms)
    form: str = "exact"  # FORMS: exact, tiled, or per layer by cost (auto)
    tile_tolerance: float = DEFAULT_TILE_TOLERANCE  # tiled: largest offset deviation (px)
    # the bounds and fits behind the offsets and the forms (each changes the output)
    interp_tolerance: float = DEFAULT_INTERP_TOLERANCE  # stored field's interpolation (px)
    max_field_bytes: int = DEFAULT_MAX_FIELD_BYTES  # a layer's stored offsets
    max_tiled_bytes: int = DEFAULT_MAX_TILED_BYTES  # a tiled layer's kernels
    cost_model: str = DEFAULT_COST_MODEL  # form auto's timings (geometry/forms.py)
    tiled_margin: float = DEFAULT_TILED_MARGIN  # auto: tiled only when this much faster
    max_table_bytes: int = DEFAULT_MAX_TABLE_BYTES  # the im2col form's tables, a layer
    max_column_bytes: int = DEFAULT_MAX_COLUMN_BYTES  # and its columns per image
    # --kernels: RectConv for one-group layers within C * T samples a pixel and O * C * T
    # float32 weights (beyond, the kernel's time is not what the cost model prices)
    fused_max_samples: int = DEFAULT_FUSED_MAX_SAMPLES
    fused_max_weight_bytes: int = DEFAULT_FUSED_MAX_WEIGHT_BYTES
    # the native kernels' ops (ai.rectonnx, native/) where the cost model predicts they pay,
    # standard ops elsewhere; target onnxruntime or openvino, form exact
    kernels: bool = False
    # --kernels: the per-channel BatchNormalization / Mul / Add after a RectConv folded into
    # its weight and bias and the activation after them into its loop (graph/fold.py), as a
    # runtime folds and fuses them into its own Conv
    fold_epilogue: bool = True
    fleet_margin: int = DEFAULT_FLEET_MARGIN  # a fleet model's fields this much finer
    # an input size of another aspect ratio than the (cropped) camera is a mistake unless
    # the image really is resized unevenly (cameras/coverage.check_input_size)
    stretch: bool = False
    # a Conv with a kernel > 1 kept regular for a reason other than the selection (the trace
    # stopped, a weight that is not constant, ...) is an error rather than a warning
    strict: bool = False
    # not a knob: filled in by `checked`, so equal settings compare equal
    _checked: bool = field(default=False, repr=False, compare=False)

    @classmethod
    def build(cls, settings: Settings | None = None, **knobs: Any) -> Settings:
        """`settings` (default: all defaults) with `knobs` replacing fields, checked."""
        names = {f.name for f in fields(cls) if not f.name.startswith("_")}
        bad = sorted(set(knobs) - names)
        if bad:
            raise RectonnxError(f"unknown setting(s) {bad}; the settings are "
                                f"{', '.join(sorted(names))}")
        base = settings if settings is not None else cls()
        target = knobs.get("target")
        if isinstance(target, str) and target in TARGET_FORMS:  # its forms, unless given
            knobs = {**TARGET_FORMS[target], **knobs}
        out = replace(base, **knobs)
        defaults = {DEFAULT_COST_MODEL, *KERNEL_COST_MODELS.values()}
        if "cost_model" not in knobs and base.cost_model in defaults and \
                isinstance(out.kernels, bool) and isinstance(out.target, str):
            out = replace(out, cost_model=default_cost_model(out.kernels, out.target))
        return out.checked()

    def checked(self) -> Settings:
        """These settings validated, with numbers and tuples in canonical form."""
        if self._checked:
            return self
        if not (_number(self.scale) and self.scale > 0):
            raise RectonnxError(f"scale must be a positive number, got {self.scale!r}")
        if not (_number(self.min_offset) and self.min_offset >= 0):
            raise RectonnxError(f"min_offset must be a number >= 0, got {self.min_offset!r}")
        if not isinstance(self.depthwise, bool):
            raise RectonnxError(f"depthwise must be true or false, got {self.depthwise!r}")
        if not isinstance(self.offsets_input, bool):
            raise RectonnxError(f"offsets_input must be true or false, got "
                                f"{self.offsets_input!r}")
        if not (_number(self.mixed_max_ratio) and self.mixed_max_ratio >= 0):
            raise RectonnxError(f"mixed_max_ratio must be a number >= 0, got "
                                f"{self.mixed_max_ratio!r}")
        if not (_integer(self.mixed_max_bytes) and self.mixed_max_bytes >= 0):
            raise RectonnxError(f"mixed_max_bytes must be an integer >= 0, got "
                                f"{self.mixed_max_bytes!r}")
        if not (_number(self.tile_tolerance) and self.tile_tolerance >= 0):
            raise RectonnxError(f"tile_tolerance must be a number >= 0 (input-feature pixels), "
                                f"got {self.tile_tolerance!r}")
        if not (_number(self.interp_tolerance) and self.interp_tolerance >= 0):
            raise RectonnxError(f"interp_tolerance must be a number >= 0 (input-feature "
                                f"pixels), got {self.interp_tolerance!r}")
        for name in ("max_field_bytes", "max_tiled_bytes", "max_table_bytes",
                     "max_column_bytes"):
            v = getattr(self, name)
            if not (_integer(v) and v > 0):
                raise RectonnxError(f"{name} must be a positive integer, got {v!r}")
        for name in ("fused_max_samples", "fused_max_weight_bytes"):  # 0: never one-group
            v = getattr(self, name)
            if not (_integer(v) and v >= 0):
                raise RectonnxError(f"{name} must be an integer >= 0, got {v!r}")
        if not (_number(self.tiled_margin) and self.tiled_margin > 0):
            raise RectonnxError(f"tiled_margin must be a positive number, got "
                                f"{self.tiled_margin!r}")
        if not (_integer(self.fleet_margin) and self.fleet_margin >= 1):
            raise RectonnxError(f"fleet_margin must be an integer >= 1, got "
                                f"{self.fleet_margin!r}")
        if not isinstance(self.stretch, bool):
            raise RectonnxError(f"stretch must be true or false, got {self.stretch!r}")
        if not isinstance(self.strict, bool):
            raise RectonnxError(f"strict must be true or false, got {self.strict!r}")
        if not isinstance(self.kernels, bool):
            raise RectonnxError(f"kernels must be true or false, got {self.kernels!r}")
        if not isinstance(self.fold_epilogue, bool):
            raise RectonnxError(f"fold_epilogue must be true or false, got "
                                f"{self.fold_epilogue!r}")
        crop = self.crop
        if crop is not None:
            if not (isinstance(crop, list | tuple) and len(crop) == 4 and all(
                    isinstance(v, int) and not isinstance(v, bool) for v in crop)
                    and min(crop[:2]) >= 0 and min(crop[2:]) > 0):
                raise RectonnxError(f"crop must be four integers X,Y,W,H (W, H > 0), got "
                                    f"{crop!r}")
            crop = tuple(int(v) for v in crop)
        up = self.up
        if up is not None:
            if not (isinstance(up, list | tuple) and len(up) == 3 and all(map(_number, up))):
                raise RectonnxError(f"up must be three finite numbers X,Y,Z, got "
                                    f"{reprlib.repr(up)}")
            # any finite non-zero length is a direction (Camera.with_up normalises it
            # safely); no norm here: hypot(1.5e308, 1.5e308, 0) overflows
            if not any(float(v) != 0 for v in up):
                raise RectonnxError(f"up must be a non-zero direction, got {up!r}")
            up = tuple(float(v) for v in up)
        out = replace(
            self, include=_regex(self.include, "--include"),
            exclude=_regex(self.exclude, "--exclude"),
            orientation=_choice(self.orientation, ORIENTATION_CHOICES, "orientation"),
            scale=float(self.scale), ops=parse_ops(self.ops), min_offset=float(self.min_offset),
            crop=crop, up=up,
            pool_sampling=_choice(self.pool_sampling, POOL_SAMPLINGS, "pool_sampling"),
            transpose_form=_choice(self.transpose_form, TRANSPOSE_FORMS, "transpose_form"),
            upsample_anchor=_choice(self.upsample_anchor, UPSAMPLE_ANCHORS, "upsample_anchor"),
            ops_formulation=_choice(self.ops_formulation, OPS_FORMULATIONS, "ops_formulation"),
            layout=_choice(self.layout, LAYOUTS, "layout"),
            mixed_max_ratio=float(self.mixed_max_ratio), target=_target(self.target),
            form=_choice(self.form, FORMS, "form"), tile_tolerance=float(self.tile_tolerance),
            interp_tolerance=float(self.interp_tolerance),
            cost_model=_choice(self.cost_model, tuple(COST_MODELS), "cost_model"),
            tiled_margin=float(self.tiled_margin), _checked=True)
        _target_holds(out)
        _kernels_hold(out)
        return out

    def as_dict(self) -> dict:
        """The knobs as JSON-ready values (what the metadata and `--json` record)."""
        d = {k: v for k, v in asdict(self).items() if not k.startswith("_")}
        for k in ("ops", "crop", "up"):
            if d[k] is not None:
                d[k] = list(d[k])
        return d

    def network_camera(self, camera: Camera, input_size: tuple[int, int] | None) -> Camera:
        """The camera as the network sees it: the up direction and the crop applied, then
        resized to `input_size` (H, W) when given."""
        if self.up is not None:
            camera = camera.with_up(np.asarray(self.up))
        if self.crop is not None:
            camera = camera.cropped(*self.crop)
        if input_size is not None:
            camera = camera.resized(int(input_size[1]), int(input_size[0]))
        return camera

    def network_cameras(self, camera: Camera | Sequence[Camera],
                        input_size: tuple[int, int] | None) -> tuple[list[Camera], list[str]]:
        """(the camera, or a rig's cameras, as the network sees them; warnings), with the
        checks every face of rectonnx makes before trusting a calibration: the crop inside
        the calibrated image, the input size a uniform resize of the (cropped) image unless
        `stretch`, and enough of the image with a ray (cameras/coverage.py: an error below
        half, a warning for the rest). A rig's cameras must reach the network at one size."""
        cams = list(camera) if isinstance(camera, list | tuple) else [camera]
        if not cams or any(isinstance(c, list | tuple | str | Path) or c is None for c in cams):
            raise RectonnxError(f"expected a Camera or a non-empty list of Cameras, got "
                                f"{type(camera).__name__}")
        out, notes = [], []
        for i, raw in enumerate(cams):
            where = getattr(raw, "source", "") or "camera"
            if len(cams) > 1:
                where = f"{where} (camera {i} of the rig)"
            cam = raw.with_up(np.asarray(self.up)) if self.up is not None else raw
            check_crop(cam, self.crop, where)
            cam = cam.cropped(*self.crop) if self.crop is not None else cam
            check_input_size(cam, input_size, self.stretch, where)
            if input_size is not None:  # as network_camera makes it
                cam = cam.resized(int(input_size[1]), int(input_size[0]))
            notes += check_camera(cam, where)
            out.append(cam)
        sizes = [(c.width, c.height) for c in out]
        odd = next((i for i, s in enumerate(sizes) if s != sizes[0]), None)
        if odd is not None:
            raise RectonnxError(
                f"the rig's cameras cannot share one model: camera 0 reaches the network at "
                f"{sizes[0][0]}x{sizes[0][1]}, camera {odd} at {sizes[odd][0]}x"
                f"{sizes[odd][1]} (WxH); pass --input-size (every camera is resized to it)")
        return out, notes

    def layer_offsets(self, camera: Camera, geom: ConvGeometry, step: int | None = None
                      ) -> LayerOffsets:
        """A layer's offsets under these settings (geometry.kernels.layer_offsets): the one
        call the pass, a fleet unit, the torch reference and `check` share."""
        return layer_offsets(camera, geom, scale=self.scale, orientation=self.orientation,
                             tolerance=self.interp_tolerance, max_bytes=self.max_field_bytes,
                             step=step)

    def form_rule(self) -> FormRule:
        """What chooses a rectified Conv's form (geometry.forms.choose_form)."""
        return FormRule(self.form, self.tile_tolerance, self.mixed_max_ratio,
                        self.mixed_max_bytes, self.max_tiled_bytes, self.cost_model,
                        self.tiled_margin, self.kernels, self.fused_max_samples,
                        self.fused_max_weight_bytes, self.max_table_bytes,
                        self.max_column_bytes)

    def selected(self, *names: str) -> bool:
        """--include / --exclude: a layer is selected when `include` is found (re.search) in
        one of its non-empty names and `exclude` in none of them."""
        keys = [n for n in names if n]
        if self.include is not None and not any(re.search(self.include, k) for k in keys):
            return False
        return not (self.exclude is not None and any(re.search(self.exclude, k) for k in keys))

    # ---------------------------------------------------------------- the model's metadata

    def to_metadata(self, input_size: tuple[int, int], camera_model: str) -> str:
        """The `rectonnx.settings` JSON: these settings, the network's input size (W, H, as
        the camera was resized) and the camera model."""
        h, w = input_size
        return json.dumps({**self.as_dict(), "input_size": [w, h],
                           "camera_model": camera_model}, sort_keys=True)

    @classmethod
    def from_metadata(cls, text: str, where: str = "rectonnx.settings"
                      ) -> tuple[Settings, tuple[int, int]]:
        """(settings, input size (H, W)) from a `rectonnx.settings` JSON string; a
        RectonnxError naming the field for anything that is not what rewrite writes."""
        try:
            doc = json.loads(text)
        except ValueError as e:
            raise RectonnxError(f"{where}: not JSON ({e})") from e
        if not isinstance(doc, dict):
            raise RectonnxError(f"{where}: expected a JSON object, got {type(doc).__name__}")
        size = doc.get("input_size")
        if not (isinstance(size, list) and len(size) == 2 and all(
                isinstance(v, int) and not isinstance(v, bool) and v > 0 for v in size)):
            raise RectonnxError(f"{where}: field 'input_size': expected [width, height], two "
                                f"positive integers, got {size!r}")
        names = {f.name for f in fields(cls) if not f.name.startswith("_")}
        knobs = {k: v for k, v in doc.items() if k in names}
        knobs.setdefault("ops", list(LEGACY_OPS))
        # written before the fold-epilogue pass existed: nothing was folded
        knobs.setdefault("fold_epilogue", False)
        unknown = sorted(set(doc) - names - {"input_size", "camera_model"})
        if unknown:
            raise RectonnxError(f"{where}: unknown field(s) {unknown}; was it written by a "
                                "newer rectonnx?")
        if knobs.get("orientation") == "auto":  # rewrite records what it chose
            raise RectonnxError(f"{where}: field 'orientation': 'auto' is resolved by rewrite "
                                "and never recorded; the file was not written by rewrite")
        for k, v in knobs.items():
            try:
                cls.build(**{k: v})
            except RectonnxError as e:
                raise RectonnxError(f"{where}: field '{k}': {e}") from e
        return cls.build(**knobs), (int(size[1]), int(size[0]))
