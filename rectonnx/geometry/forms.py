"""Which form a rectified Conv takes: "DeformConv", "mix+sample" (exact, graph/emit.py),
"tiled" (offsets held constant over tiles, geometry/tiles.py, graph/emit_tiled.py),
"im2col" (exact, no DeformConv: Gathers + a 1x1 Conv, geometry/im2col.py,
graph/emit_im2col.py), or with the `kernels` setting the native kernels' "RectConv" (fused),
"RectSample+Conv" (sampled, the runtime's 1x1 Conv) and "mix+RectSum"
(graph/emit_kernels.py, native/).

The `form` setting picks the family: "exact" (DeformConv, or mix+sample where
`mix_applies`), "tiled" (no DeformConv: every rectified Conv tiled under `tile_tolerance`,
and where the tiled kernels' size bound keeps a layer's tiles from meeting it, that layer in
the exact im2col form instead; never a tiled layer past the tolerance), or "auto": per layer
the form the cost model below predicts fastest (tiled by a margin, the `tiled_margin`
setting), tiled only where its plan meets the tolerance. A layer whose im2col form would
pass its bounds (the `max_table_bytes`, `max_column_bytes` settings) where the tiled form
cannot meet the tolerance is refused by name: no DeformConv-free form holds the tolerance
there. With `kernels` (form exact only) each layer takes the exact form the cost model
predicts fastest of DeformConv, mix+sample (where its structure allows: group 1, stride 1, within
`mixed_max_bytes`; the ratio rule is for the standard rewrite, which has no cost model),
RectConv and RectSample+Conv, in the cost model of the runtime the model is for
(KERNEL_COST_MODELS).

The cost model predicts a layer's onnxruntime CPU time (2 threads) in milliseconds as a
linear function of the work each form does, with coefficients fitted by non-negative least
squares to one-layer timings (`python -m tools.bench.layers --only tiled --fit`, which prints
the coefficients and the fit's error per layer):

- DeformConv: C * T * P bilinear samples (channels x taps x output pixels), O * C/g * T * P
  multiply-adds, groups * P (its per-group im2col and GEMM), T * P (its sampling plan,
  which the 3-channel stems spend most of their time on), and the multiply-adds again where
  group > 1 (OpenVINO's scalar loop for those; the onnxruntime tables have no coefficient
  for it, so it costs nothing there);
- mix+sample: C * T * O * P multiply-adds of the 1x1 mixing Conv, T * O * P samples, T * P;
- tiled: the tiles (a Slice each: onnxruntime's per-node cost), the tiles' input windows
  copied (Slice, Concat: tiles * C * Lh * Lw values), O * C/g * Kh * Kw * P' multiply-adds
  of the grouped Conv (P' the padded output pixels), and O * P' output values transposed
  back;
- RectConv, for depthwise layers (native/core: a channels-last copy of the input, then per
  output pixel and tap one plan entry and four channel vectors): C * T * P samples, O * T *
  P multiply-adds (a channel multiplier's), T * P plan entries read per block of 32
  channels, and C * H * W + O * P values copied (the input to channels-last, the output
  back); for one-group layers within the fused bounds (stems, narrow dense layers: each
  pixel's C * T samples, then their product with the weights held in registers, 6 pixels
  at a time) the same work under other names (dense_samples, dense_macs = O * C * T * P,
  dense_plan), as its cost per unit differs;
- RectSample+Conv: C * T * P samples written as columns, T * P plan entries, C * H * W
  values copied (channels-last where a group has 8 channels or more), then the runtime's
  1x1 Conv: O * C/g * T * P multiply-adds and groups * P (its per-group GEMMs);
- mix+RectSum: the mixing 1x1 Conv's C * T * O * H * W multiply-adds (at the input's size),
  T * O * P samples, T * P plan entries, T * O * H * W + O * P values copied.

The kernels' tables are fitted by `python -m tools.bench.kernels --fit` (per runtime:
`--runtime openvino`), which times every exact form of a set of layers interleaved.

Kept here (numpy arithmetic, no onnx) so that the torch reference makes the same choice.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import RectonnxError
from .im2col import (
    DEFAULT_MAX_COLUMN_BYTES,
    DEFAULT_MAX_TABLE_BYTES,
    column_bytes,
    table_bytes,
)
from .tiles import (
    DEFAULT_MAX_TILED_BYTES,
    DEFAULT_TILE_TOLERANCE,
    TilePlan,
    kernel_extent,
    plan_tiles,
)

FORMULATIONS = ("DeformConv", "mix+sample", "tiled", "im2col", "RectConv", "RectSample+Conv",
                "mix+RectSum")
# the native kernels' forms (graph/emit_kernels.py: "fused", "sampled" and "mixed")
KERNEL_FORMULATIONS = ("RectConv", "RectSample+Conv", "mix+RectSum")
# the runtimes the kernels run in (native/: an onnxruntime library, an OpenVINO extension)
KERNEL_RUNTIMES = ("onnxruntime", "openvino")
# "mix+sample" (graph/emit.py): outputs / inputs at or below which it is used, and the
# largest mixed tensor it may make (FCN-ResNet50's head at 966x1280, 357 MB, gained
# nothing in the whole network and grew the session's peak memory by 165 MB)
DEFAULT_MIXED_MAX_RATIO = 0.25
DEFAULT_MIXED_MAX_BYTES = 256 * 2 ** 20

# milliseconds per unit of each feature (python -m tools.bench.layers --only tiled --fit --runs 5,
# 13 layers, 38 tiled variants), measured on this project's 2-core AMD EPYC VM (avx2, no
# avx512), 2 threads, with every other job paused (2026-12-21). The fit's own residuals
# (measured / predicted, printed by --fit): DeformConv 0.8-2.0x, mix+sample 1.0x, tiled
# 0.55-2.6x, the tiled form underpredicted most where it has many tiles or few channels.
# The `cost_model` setting names the table a rewrite used (recorded in the model).
COST_MODELS = {
    "epyc-avx2-2026-12-21": {
        "DeformConv": {"samples": 2.62e-06, "macs": 2.047e-08, "groups": 1.162e-05,
                       "plan": 2.362e-05},
        "mix+sample": {"macs": 4.31e-08, "samples": 0.0, "plan": 0.00017},
        "tiled": {"tiles": 0.009478, "copied": 6.497e-06, "macs": 1.674e-08,
                  "outputs": 7.383e-07},
    },
}
# --kernels in onnxruntime 1.32 (python -m tools.bench.kernels --fit --runs 5 --warmup 1,
# 22 layers, 2 threads, 2026-12-22, on the same VM kind with other jobs running (load
# average 0.9-1.9 on 2 cores: contended, if less than most runs); the fit's residuals
# 0.5-2.6x, 0.7-1.4x on most layers): the exact forms, the kernels' included
COST_MODELS["onnxruntime-epyc-avx2-2026-12-22"] = {
    "DeformConv": {"samples": 1.948e-06, "macs": 1.619e-08, "groups": 3.885e-06,
                   "plan": 2.28e-05, "grouped_macs": 3.258e-07},
    "mix+sample": {"macs": 1.729e-08, "samples": 6.537e-06, "plan": 0.0},
    "RectConv": {"samples": 0.0, "macs": 2.163e-07, "plan": 0.0, "copied": 1.525e-06},
    "RectSample+Conv": {"samples": 1.474e-06, "plan": 5.185e-06, "copied": 6.481e-06,
                        "macs": 1.586e-08, "groups": 4.729e-06},
    "mix+RectSum": {"macs": 1.535e-08, "samples": 1.35e-06, "plan": 7.034e-05,
                    "copied": 1.099e-06}}
# the same in OpenVINO 2026.5.1 (--runtime openvino, the same run, load average 0.3-2.7):
# its DeformConv runs a scalar loop where group > 1 (grouped_macs); the sampled form timed
# with a 1x1 Conv (the pass gives OpenVINO a MatMul there where group is 1, faster: this
# table is pessimistic for it)
COST_MODELS["openvino-epyc-avx2-2026-12-22"] = {
    "DeformConv": {"samples": 9.886e-07, "macs": 2.875e-08, "groups": 0.0, "plan": 2.432e-05,
                   "grouped_macs": 3.491e-06},
    "mix+sample": {"macs": 3.254e-08, "samples": 4.56e-07, "plan": 0.000144},
    "RectConv": {"samples": 0.0, "macs": 2.138e-07, "plan": 0.0, "copied": 1.415e-06},
    "RectSample+Conv": {"samples": 2.442e-06, "plan": 4.285e-07, "copied": 0.0,
                        "macs": 2.462e-08, "groups": 1.055e-05},
    "mix+RectSum": {"macs": 2.306e-08, "samples": 3.583e-07, "plan": 0.0001235,
                    "copied": 1.334e-07}}
# OpenVINO again, on a quiet machine (python -m tools.bench.kernels --fit --runs 7 --runtime
# openvino, 2026-12-22 04:35, load average 0.4-1.7 on 2 cores with nothing else running; the
# fit's residuals 0.8-1.2x on most layers): the table above was fitted with other jobs running,
# and its plan coefficients (0.12 us per tap and pixel for mix+RectSum) kept PP-OCRv4's neck
# (96 -> 24 3x3 at 120x160) in DeformConv, 20.5 ms here against 14.0 ms for mix+RectSum
COST_MODELS["openvino-epyc-avx2-2026-12-22-quiet"] = {
    "DeformConv": {"samples": 5.403e-07, "macs": 1.634e-08, "groups": 2.449e-06,
                   "plan": 1.853e-05, "grouped_macs": 3.657e-06},
    "mix+sample": {"macs": 1.58e-08, "samples": 2.291e-06, "plan": 3.945e-06},
    "RectConv": {"samples": 0.0, "macs": 1.978e-07, "plan": 0.0, "copied": 1.191e-06},
    "RectSample+Conv": {"samples": 1.356e-06, "plan": 2.208e-07, "copied": 0.0,
                        "macs": 1.214e-08, "groups": 1.806e-05},
    "mix+RectSum": {"macs": 1.164e-08, "samples": 7.289e-07, "plan": 6.861e-06,
                    "copied": 1.161e-06}}
# onnxruntime again after RectConv took one-group layers within its fused bounds (its
# dense_* features; python -m tools.bench.kernels --fit --runs 7, 24 layers, 2026-12-22
# 07:55, another VM of the kind: lscpu AMD EPYC family 25, avx2, no avx512, nothing else
# running). The fit's residuals 0.6-2.9x on RectConv's small depthwise layers (a per-call
# cost the features lack), 0.9-1.7x on its one-group layers. OpenVINO kept its quiet table
# then (no dense_* coefficients, so no one-group RectConv): a refit the same way gave
# PP-OCRv4's stem and neck RectConv, which made the model 2-4 % slower in OpenVINO with
# static shapes (python -m tools.bench.models --models ppocr --runtime openvino --static, 4
# runs alternated: 1.96-2.03x against 1.89-1.95x), though each layer alone was faster; after
# the alignment it was a tie there and faster as exported (the -dense table below)
COST_MODELS["onnxruntime-epyc-avx2-2026-12-22-fused"] = {
    "DeformConv": {"samples": 2.592e-06, "macs": 1.49e-08, "groups": 4.288e-06,
                   "plan": 2.823e-05, "grouped_macs": 1.792e-07},
    "mix+sample": {"macs": 2.027e-08, "samples": 7.081e-06, "plan": 0.0},
    "RectConv": {"samples": 1.866e-07, "macs": 0.0, "plan": 0.0, "copied": 1.986e-06,
                 "dense_samples": 6.508e-07, "dense_macs": 2.287e-08, "dense_plan": 0.0},
    "RectSample+Conv": {"samples": 1.827e-06, "plan": 6.28e-06, "copied": 8.396e-06,
                        "macs": 1.788e-08, "groups": 8.153e-07},
    "mix+RectSum": {"macs": 1.537e-08, "samples": 1.311e-06, "plan": 0.0,
                    "copied": 2.476e-06}}
# OpenVINO refitted after the kernels' buffers were aligned, with RectConv's one-group
# features (python -m tools.bench.kernels --fit --block 5 --runtime openvino, 24 layers,
# 2026-12-22 17:20, lscpu AMD EPYC family 25, avx2, no avx512, nothing else running; the
# fit's residuals 0.8-1.3x on most layers, RectConv's 64-channel stride-2 depthwise layer
# 2.0x): it gives PP-OCRv4's stem and its 96 -> 24 neck RectConv, which the quiet table
# could not (no dense_* coefficients)
COST_MODELS["openvino-epyc-avx2-2026-12-22-dense"] = {
    "DeformConv": {"samples": 3.739e-07, "macs": 1.8e-08, "groups": 2.551e-06,
                   "plan": 2.602e-05, "grouped_macs": 1.892e-06},
    "mix+sample": {"macs": 2.006e-08, "samples": 1.286e-06, "plan": 5.805e-05},
    "RectConv": {"samples": 0.0, "macs": 4.772e-08, "plan": 3.83e-06, "copied": 4.751e-07,
                 "dense_samples": 4.2e-07, "dense_macs": 9.118e-09, "dense_plan": 2.427e-06},
    "RectSample+Conv": {"samples": 1.322e-06, "plan": 5.585e-07, "copied": 0.0,
                        "macs": 1.413e-08, "groups": 1.607e-05},
    "mix+RectSum": {"macs": 1.533e-08, "samples": 0.0, "plan": 4.797e-05,
                    "copied": 8.944e-07}}
# onnxruntime refitted the same way after the alignment (python -m tools.bench.kernels --fit
# --block 5, 24 layers, 2026-12-22 17:26, the same VM, nothing else running; residuals
# 0.8-1.3x on most layers, RectConv's wide 5x5 1.4x): PP-OCRv4's 96 -> 24 neck takes
# RectConv (6.9 ms alone against mix+RectSum's 10.1)
COST_MODELS["onnxruntime-epyc-avx2-2026-12-22-aligned"] = {
    "DeformConv": {"samples": 9.318e-07, "macs": 1.211e-08, "groups": 5.824e-07,
                   "plan": 1.552e-05, "grouped_macs": 3.635e-08},
    "mix+sample": {"macs": 1.851e-08, "samples": 1.849e-06, "plan": 0.0},
    "RectConv": {"samples": 0.0, "macs": 6.203e-08, "plan": 1.39e-06, "copied": 2.602e-07,
                 "dense_samples": 6.77e-08, "dense_macs": 1.218e-08, "dense_plan": 2.373e-06},
    "RectSample+Conv": {"samples": 6.985e-07, "plan": 3.347e-06, "copied": 1.055e-06,
                        "macs": 1.347e-08, "groups": 7.371e-08},
    "mix+RectSum": {"macs": 1.242e-08, "samples": 0.0, "plan": 5.369e-06,
                    "copied": 1.077e-06}}
DEFAULT_COST_MODEL = "epyc-avx2-2026-12-21"
# the runtime each table was measured in (a --kernels rewrite takes its target's)
COST_MODEL_RUNTIMES = {"epyc-avx2-2026-12-21": "onnxruntime",
                       "onnxruntime-epyc-avx2-2026-12-22": "onnxruntime",
                       "openvino-epyc-avx2-2026-12-22": "openvino",
                       "openvino-epyc-avx2-2026-12-22-quiet": "openvino",
                       "onnxruntime-epyc-avx2-2026-12-22-fused": "onnxruntime",
                       "openvino-epyc-avx2-2026-12-22-dense": "openvino",
                       "onnxruntime-epyc-avx2-2026-12-22-aligned": "onnxruntime"}
# --kernels: the table of each runtime's exact forms, the kernels' included, where
# `cost_model` is not given (settings.Settings.build)
KERNEL_COST_MODELS: dict[str, str] = {"onnxruntime": "onnxruntime-epyc-avx2-2026-12-22-aligned",
                                      "openvino": "openvino-epyc-avx2-2026-12-22-dense"}
# auto takes the tiled form only where it is predicted faster by this factor (the
# `tiled_margin` setting): the fit underpredicts tiled layers by up to 2.6x, and without the
# margin auto at 0.5-1 px made LR-ASPP (483x640) 3.65-3.69x its original against 3.27x exact
# (python -m tools.bench.models, one run)
DEFAULT_TILED_MARGIN = 2.5
# RectConv for one-group layers (the defaults of the settings fused_max_samples and
# fused_max_weight_bytes): where the kernel's loop (native/core/src/kernels_isa.cpp,
# rect_conv's flat path) takes 6 pixels at a time (their C * T samples within this count)
# and the weights (O * C * T float32) stay in a core's cache; beyond, its time is not
# linear in the work the tables price (a 2048 -> 512 3x3: 7.7x the sampled form)
DEFAULT_FUSED_MAX_SAMPLES = 1024
DEFAULT_FUSED_MAX_WEIGHT_BYTES = 256 * 2 ** 10


@dataclass(frozen=True)
class LayerShape:
    """What the cost model needs of a Conv."""

    channels: int  # C
    outputs: int  # O
    groups: int
    kernel: tuple[int, int]
    stride: tuple[int, int]
    dilation: tuple[int, int]
    in_size: tuple[int, int]
    out_size: tuple[int, int]


@dataclass(frozen=True)
class FormRule:
    """The settings that choose a layer's form (settings.Settings.form_rule makes it)."""

    form: str = "exact"  # exact, tiled or auto
    tile_tolerance: float = DEFAULT_TILE_TOLERANCE
    mixed_max_ratio: float = DEFAULT_MIXED_MAX_RATIO
    mixed_max_bytes: int = DEFAULT_MIXED_MAX_BYTES
    max_tiled_bytes: int = DEFAULT_MAX_TILED_BYTES
    cost_model: str = DEFAULT_COST_MODEL
    tiled_margin: float = DEFAULT_TILED_MARGIN
    kernels: bool = False  # the native kernels' forms are candidates too (form exact)
    fused_max_samples: int = DEFAULT_FUSED_MAX_SAMPLES  # one-group RectConv: C * T
    fused_max_weight_bytes: int = DEFAULT_FUSED_MAX_WEIGHT_BYTES  # and O * C * T float32
    max_table_bytes: int = DEFAULT_MAX_TABLE_BYTES  # the im2col form's folded tables
    max_column_bytes: int = DEFAULT_MAX_COLUMN_BYTES  # and its columns per image

    @property
    def costs(self) -> dict:
        return COST_MODELS[self.cost_model]


@dataclass(frozen=True)
class FormChoice:
    """The form of one layer, why, and (tiled) its plan; `costs` the predicted ms."""

    formulation: str
    reason: str
    plan: TilePlan | None = None
    costs: dict | None = None


def mix_applies(shape: LayerShape, max_ratio: float, max_bytes: int) -> bool:
    """Whether "mix+sample" applies and is expected to win: group 1, stride 1, the output
    the size of the input (the 1x1 DeformConv keeps the size), O <= C * max_ratio, and the
    mixed tensor (T * O * P float32) no larger than max_bytes."""
    o, c, (kh, kw) = shape.outputs, shape.channels, shape.kernel
    if not (shape.groups == 1 and tuple(shape.stride) == (1, 1)
            and tuple(shape.in_size) == tuple(shape.out_size) and o <= c * max_ratio):
        return False
    return 4 * kh * kw * o * int(np.prod(shape.out_size)) <= max_bytes


def features(formulation: str, shape: LayerShape, plan: TilePlan | None = None) -> dict:
    """The work of `formulation` on a layer (module docstring), in the units of a cost
    model's table (COST_MODELS)."""
    c, o, g = shape.channels, shape.outputs, shape.groups
    t = shape.kernel[0] * shape.kernel[1]
    p = float(shape.out_size[0] * shape.out_size[1])
    if formulation == "DeformConv":
        macs = o * (c // g) * t * p
        return {"samples": c * t * p, "macs": macs, "groups": g * p, "plan": t * p,
                "grouped_macs": macs if g > 1 else 0.0}
    if formulation == "mix+sample":
        return {"macs": c * t * o * p, "samples": t * o * p, "plan": t * p}
    if formulation == "RectConv":  # depthwise and one-group layers (kernel_candidates)
        copied = float(c * shape.in_size[0] * shape.in_size[1]) + o * p
        if c == g:
            return {"samples": c * t * p, "macs": o * t * p, "plan": -(-c // 32) * t * p,
                    "copied": copied}
        return {"dense_samples": c * t * p, "dense_macs": o * c * t * p, "dense_plan": t * p,
                "copied": copied}
    if formulation == "mix+RectSum":
        hw = float(shape.in_size[0] * shape.in_size[1])
        return {"macs": c * t * o * hw, "samples": t * o * p, "plan": t * p,
                "copied": t * o * hw + o * p}
    if formulation == "RectSample+Conv":
        copied = float(c * shape.in_size[0] * shape.in_size[1]) if c // g >= 8 else 0.0
        return {"samples": c * t * p, "plan": t * p, "copied": copied,
                "macs": o * (c // g) * t * p, "groups": g * p}
    if formulation != "tiled" or plan is None:
        raise ValueError(f"no features for {formulation!r}")
    (th, tw), (nty, ntx) = plan.tile, plan.grid
    _, _, (kh_, kw_) = kernel_extent(plan.offsets, plan.kernel, shape.dilation)
    lh, lw = (th - 1) * shape.stride[0] + kh_, (tw - 1) * shape.stride[1] + kw_
    pp = float(nty * th * ntx * tw)
    return {"tiles": float(plan.tiles), "copied": float(plan.tiles * c * lh * lw),
            "macs": o * (c // g) * kh_ * kw_ * pp, "outputs": o * pp}


def priced(formulation: str, shape: LayerShape, costs: dict) -> bool:
    """Whether the table prices a kernel's form on the layer: a table fitted before RectConv
    took one-group layers has no dense_macs coefficient, and cannot choose that form for
    them (rather than call their product free)."""
    k = costs.get(formulation)
    if k is None:
        return False
    return shape.channels == shape.groups or formulation != "RectConv" or "dense_macs" in k


def predict(formulation: str, shape: LayerShape, plan: TilePlan | None = None,
            costs: dict | None = None) -> float:
    """Predicted milliseconds of `formulation` on the layer (by default with the default
    cost model; a feature the table has no coefficient for costs nothing)."""
    k = (costs or COST_MODELS[DEFAULT_COST_MODEL])[formulation]
    return float(sum(k.get(n, 0.0) * v
                     for n, v in features(formulation, shape, plan).items()))


def _im2col(shape: LayerShape, plan: TilePlan, rule: FormRule, name: str) -> FormChoice:
    """The exact im2col form of a layer whose tiles cannot meet the tile tolerance, or a
    RectonnxError naming it where that form passes its bounds (module docstring)."""
    why = (f"tiles cannot meet the tile tolerance {rule.tile_tolerance:g} px within the "
           f"{rule.max_tiled_bytes / 2 ** 20:g} MiB bound on a layer's tiled kernels (the "
           f"finest, {plan.tile[0]}x{plan.tile[1]}, deviate {plan.p99_deviation:.3g} px at "
           "the 99th percentile)")
    table = table_bytes(shape.kernel, shape.out_size)
    cols = column_bytes(shape.channels, shape.kernel, shape.out_size)
    if table > rule.max_table_bytes or cols > rule.max_column_bytes:
        what = (f"{table / 2**20:.0f} MiB of tables when a runtime loads it (bound "
                f"{rule.max_table_bytes / 2**20:g} MiB, the max_table_bytes setting)"
                if table > rule.max_table_bytes else
                f"columns of {cols / 2**20:.0f} MiB per image (bound "
                f"{rule.max_column_bytes / 2**20:g} MiB, the max_column_bytes setting)")
        raise RectonnxError(
            f"Conv '{name}': {why}, and its exact DeformConv-free form (im2col) would need "
            f"{what}; give --tile-tolerance {plan.p99_deviation:.3g} or more to accept that "
            "deviation, a smaller --input-size, or a target with DeformConv (--target "
            "onnxruntime)")
    return FormChoice("im2col", f"{why}: exact im2col form instead", None)


def choose_form(rule: FormRule, shape: LayerShape, dense_offsets, cache: dict | None = None,
                key=None, name: str = "") -> FormChoice:
    """The form of one rectified Conv under `rule` (module docstring). `dense_offsets` is
    the layer's `LayerOffsets` (geometry/kernels.py; planned band by band where its dense
    field is large, tiles.plan_tiles), or a callable giving its dense (2 * T, Ho, Wo) field
    (called only when a tiled form is considered); `cache`/`key` share plans between layers
    of equal geometry and weights per tap; `name` is the layer's, for messages."""
    exact = ("mix+sample" if mix_applies(shape, rule.mixed_max_ratio, rule.mixed_max_bytes)
             else "DeformConv")
    if rule.kernels:
        return _kernel_choice(rule, shape)
    if rule.form == "exact":
        return FormChoice(exact, "exact form")
    per_tap = shape.outputs * (shape.channels // shape.groups)
    ck = (key, per_tap, rule.tile_tolerance, rule.max_tiled_bytes)
    if cache is not None and ck in cache:
        plan = cache[ck]
    else:
        field = dense_offsets() if callable(dense_offsets) else dense_offsets
        plan = plan_tiles(field, shape.kernel, shape.dilation, per_tap, rule.tile_tolerance,
                          rule.max_tiled_bytes)
        if cache is not None:
            cache[ck] = plan
    if rule.form == "tiled":
        if plan.capped:
            return _im2col(shape, plan, rule, name)
        return FormChoice("tiled", "--form tiled", plan)
    costs = {exact: predict(exact, shape, costs=rule.costs),
             "tiled": predict("tiled", shape, plan, rule.costs)}
    margin = rule.tiled_margin
    if plan.capped:
        return FormChoice(exact, f"tiles cannot meet the tolerance within the kernel bound "
                                 f"(deviation {plan.max_deviation:.2f} px)", None, costs)
    if margin * costs["tiled"] < costs[exact]:
        return FormChoice("tiled", f"predicted {costs['tiled']:.2f} ms, under {exact} "
                                   f"{costs[exact]:.2f} ms / {margin:g}", plan, costs)
    return FormChoice(exact, f"predicted {costs[exact]:.2f} ms <= {margin:g} x tiled "
                             f"{costs['tiled']:.2f} ms", None, costs)


def kernel_candidates(shape: LayerShape, max_mixed_bytes: int | None = None,
                      fused_max_samples: int = DEFAULT_FUSED_MAX_SAMPLES,
                      fused_max_weight_bytes: int = DEFAULT_FUSED_MAX_WEIGHT_BYTES
                      ) -> tuple[str, ...]:
    """The kernels' forms a layer may take: RectSample+Conv always; RectConv for depthwise
    layers (one input channel per group) and for one-group layers within the fused bounds
    (the settings of these names: C * T samples a pixel within `fused_max_samples`, the
    O * C * T float32 weights within `fused_max_weight_bytes`: stems and narrow dense
    layers), not for grouped layers (a scalar loop below 8 outputs per group) nor wide dense
    ones (the weights out of cache: a 2048 -> 512 3x3 7.7x the sampled form), whose time the
    tables' features do not model (docs/kernels.md); mix+RectSum for group 1 with the mixed tensor
    (T * O * H * W float32) within `max_mixed_bytes` (the `mixed_max_bytes` setting; None:
    no bound)."""
    out = ["RectSample+Conv"]
    t = shape.kernel[0] * shape.kernel[1]
    if shape.channels == shape.groups or (
            shape.groups == 1 and shape.channels * t <= fused_max_samples
            and 4 * shape.outputs * shape.channels * t <= fused_max_weight_bytes):
        out.insert(0, "RectConv")
    mixed = 4 * t * shape.outputs * shape.in_size[0] * shape.in_size[1]
    if shape.groups == 1 and shape.channels > 1 and (max_mixed_bytes is None
                                                    or mixed <= max_mixed_bytes):
        out.append("mix+RectSum")
    return tuple(out)


def _kernel_choice(rule: FormRule, shape: LayerShape) -> FormChoice:
    """--kernels: the fastest predicted of the standard exact forms (DeformConv, and
    mix+sample where it applies within the mixed tensor's bound) and the kernels' forms
    (module docstring, `kernel_candidates`); the reason names every candidate's
    prediction."""
    standard = ("DeformConv",) + (("mix+sample",) if mix_applies(
        shape, float("inf"), rule.mixed_max_bytes) else ())
    costs = {f: predict(f, shape, costs=rule.costs)
             for f in (*standard, *kernel_candidates(shape, rule.mixed_max_bytes,
                                                       rule.fused_max_samples,
                                                       rule.fused_max_weight_bytes))
             if (f in rule.costs if f in standard else priced(f, shape, rule.costs))}
    best = min(costs, key=lambda f: (costs[f], f not in standard))  # a tie: standard ops
    others = ", ".join(f"{f} {costs[f]:.2f}" for f in costs if f != best)
    return FormChoice(best, f"predicted {costs[best]:.2f} ms; {others} ms", None, costs)
