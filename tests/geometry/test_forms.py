"""The per-layer choice of form (rectonnx/geometry/forms.py): `exact` never computes a tile
plan and keeps the pass's DeformConv / mix+sample rule; `tiled` always tiles; `auto` takes
the form of the lowest predicted time (tiled only by the `tiled_margin` setting), and never a
tiled
plan that the kernel bound capped; the prediction is the linear model of the features, which
grow with the work they count. With --kernels, RectConv is offered to depthwise layers and
to one-group layers within its fused bounds, and only by a table that prices the latter.
"""

from __future__ import annotations

import numpy as np
import pytest

from rectonnx.geometry import forms
from rectonnx.geometry.tiles import plan_tiles

STEM = forms.LayerShape(3, 16, 1, (3, 3), (2, 2), (1, 1), (121, 160), (61, 80))
DENSE = forms.LayerShape(256, 256, 1, (3, 3), (1, 1), (1, 1), (61, 80), (61, 80))
MIX = forms.LayerShape(256, 32, 1, (3, 3), (1, 1), (1, 1), (61, 80), (61, 80))


def _field(shape: forms.LayerShape, amp: float = 0.3) -> np.ndarray:
    ho, wo = shape.out_size
    yy, xx = np.meshgrid(np.arange(ho) / ho, np.arange(wo) / wo, indexing="ij")
    t = shape.kernel[0] * shape.kernel[1]
    return np.stack([amp * np.sin(2 * yy + i) * np.cos(xx - i) for i in range(2 * t)])


def _rule(form: str, tolerance: float = 0.25, **knobs) -> forms.FormRule:
    return forms.FormRule(form, tolerance, 0.25, 2 ** 28, **knobs)


def _never():
    raise AssertionError("the dense field was asked for")


def test_exact_keeps_the_mix_rule_and_computes_no_plan():
    assert forms.choose_form(_rule("exact"), DENSE, _never).formulation == \
        "DeformConv"
    assert forms.choose_form(_rule("exact"), MIX, _never).formulation == \
        "mix+sample"


def test_tiled_always_tiles_within_the_tolerance():
    c = forms.choose_form(_rule("tiled"), DENSE, lambda: _field(DENSE))
    assert c.formulation == "tiled" and c.plan.p99_deviation <= 0.25


@pytest.mark.parametrize("shape", [STEM, DENSE, MIX], ids=["stem", "dense", "mix"])
@pytest.mark.parametrize("tolerance", [0.05, 1.0])
def test_auto_takes_the_lowest_predicted_time(shape, tolerance):
    c = forms.choose_form(_rule("auto", tolerance), shape, lambda: _field(shape))
    exact = "mix+sample" if forms.mix_applies(shape, 0.25, 2 ** 28) else "DeformConv"
    plan = plan_tiles(_field(shape), shape.kernel, shape.dilation,
                      shape.outputs * shape.channels // shape.groups, tolerance)
    want = {exact: forms.predict(exact, shape), "tiled": forms.predict("tiled", shape, plan)}
    assert c.costs == pytest.approx(want)
    margin = forms.DEFAULT_TILED_MARGIN
    best = "tiled" if margin * want["tiled"] < want[exact] and not plan.capped else exact
    assert c.formulation == best and c.reason
    assert (c.plan is not None) == (best == "tiled")


def test_auto_refuses_a_capped_plan():
    """Even where the cost model prefers tiles by any margin, a plan the kernel bound capped
    is not taken; without the bound the same layer is tiled."""
    free = forms.choose_form(_rule("auto", 0.01, max_tiled_bytes=2 ** 40, tiled_margin=1e-12),
                             DENSE, lambda: _field(DENSE, 3.0))
    assert free.formulation == "tiled"
    c = forms.choose_form(_rule("auto", 0.01, max_tiled_bytes=1000, tiled_margin=1e-12),
                          DENSE, lambda: _field(DENSE, 3.0))
    assert c.formulation == "DeformConv" and "cannot meet the tolerance" in c.reason


def test_features_grow_with_the_work():
    """More tiles copy more and cost more; a larger map costs DeformConv more."""
    f = _field(STEM, 1.0)
    fine = plan_tiles(f, STEM.kernel, STEM.dilation, 48, 0.02)
    coarse = plan_tiles(f, STEM.kernel, STEM.dilation, 48, 2.0)
    assert fine.tiles > coarse.tiles
    a, b = forms.features("tiled", STEM, fine), forms.features("tiled", STEM, coarse)
    assert a["tiles"] > b["tiles"] and a["copied"] > b["copied"]
    assert forms.predict("tiled", STEM, fine) > forms.predict("tiled", STEM, coarse)
    big = forms.LayerShape(3, 16, 1, (3, 3), (2, 2), (1, 1), (242, 320), (121, 160))
    assert forms.predict("DeformConv", big) > forms.predict("DeformConv", STEM)


def _shape(c: int, o: int, k: int, group: int = 1, size=(120, 160)) -> forms.LayerShape:
    return forms.LayerShape(c, o, group, (k, k), (1, 1), (1, 1), size, size)


@pytest.mark.parametrize("shape, fused", [
    (_shape(3, 64, 7), True),  # a 7x7 stem: 147 samples a pixel, 37 KiB of weights
    (_shape(64, 64, 3), True),  # 576 samples, 144 KiB
    (_shape(96, 24, 3), True),
    (_shape(96, 96, 5, group=96), True),  # depthwise: no bound
    (_shape(128, 128, 3), False),  # 1152 samples a pixel: past fused_max_samples
    (_shape(64, 512, 3), False),  # 576 samples but 1.1 MiB of weights
    (_shape(128, 128, 3, group=32), False),  # grouped
])
def test_rectconv_is_offered_to_depthwise_and_narrow_one_group_layers(shape, fused):
    assert ("RectConv" in forms.kernel_candidates(shape)) == fused
    assert "RectSample+Conv" in forms.kernel_candidates(shape)


def test_the_fused_bounds_are_the_settings():
    """The one-group bounds come from the settings (the defaults in the test above): a
    bound below a stem's 147 samples or 37 KiB of weights takes RectConv from it (and from
    the form rule's choice), never from a depthwise layer."""
    stem, dw = _shape(3, 64, 7), _shape(96, 96, 5, group=96)
    assert "RectConv" not in forms.kernel_candidates(stem, None, 146)
    assert "RectConv" not in forms.kernel_candidates(stem, None, 1024, 4 * 64 * 147 - 1)
    assert "RectConv" in forms.kernel_candidates(stem, None, 147, 4 * 64 * 147)
    assert "RectConv" in forms.kernel_candidates(dw, None, 0, 0)
    table = forms.KERNEL_COST_MODELS["onnxruntime"]
    rule = forms.FormRule(cost_model=table, kernels=True)
    assert forms.choose_form(rule, stem, None).formulation == "RectConv"
    never = forms.FormRule(cost_model=table, kernels=True, fused_max_samples=0)
    assert forms.choose_form(never, stem, None).formulation != "RectConv"
    assert forms.choose_form(never, dw, None).formulation == "RectConv"


def test_a_table_without_one_group_coefficients_never_fuses_those_layers():
    """A table fitted before RectConv took one-group layers (no dense_macs) would price
    their product at nothing: it leaves them to the other forms, and still prices its
    depthwise layers; each runtime's default prices both."""
    old = next(n for n, t in forms.COST_MODELS.items()
               if "RectConv" in t and "dense_macs" not in t["RectConv"])
    stem, dw = _shape(3, 64, 7), _shape(96, 96, 5, group=96)
    choice = forms.choose_form(_rule("exact", kernels=True, cost_model=old), stem, _never)
    assert choice.formulation != "RectConv" and "RectConv" not in choice.costs
    assert "RectConv" in forms.choose_form(_rule("exact", kernels=True, cost_model=old), dw,
                                           _never).costs
    for runtime, new in forms.KERNEL_COST_MODELS.items():
        choice = forms.choose_form(_rule("exact", kernels=True, cost_model=new), stem, _never)
        assert "RectConv" in choice.costs, runtime
    assert forms.features("RectConv", stem)["dense_macs"] == 64 * 3 * 49 * 120 * 160
