"""OpenVINO runs what the pass emits as onnxruntime does: every formulation (a Conv as
DeformConv or mix+sample; pooling, ConvTranspose and nearest Resize in each of
settings.OPS_FORMULATIONS and each ConvTranspose form), at batch 1 and with a dynamic batch
(run at 2), gives outputs within the suite's tolerance (1e-4 of the output's scale) of
onnxruntime's; a session reshaped to a static input shape gives the same numbers; `check
--runtime openvino` passes on the bundled fixture. `-m slow`: every
zoo model's rewrite (tools/support/zoo.py, the exports the zoo tests make, shared through
the session's zoo folder).

Skipped, with the reason, where OpenVINO (>= 2026.5, the first that reads ONNX DeformConv)
is not installed.
"""

from __future__ import annotations

import numpy as np
import onnx
import pytest
import torch
from torch import nn

from rectonnx import Report, rewrite
from rectonnx.errors import RectonnxError
from rectonnx.runtimes import open_session, runtime_version
from rectonnx.settings import OPS_FORMULATIONS
from tools.support import zoo
from tools.support.common import relative_error

pytest.importorskip("openvino", reason="OpenVINO is not installed (pip install -e '.[openvino]')")
try:
    runtime_version("openvino")  # too old to read DeformConv: the message says which
except RectonnxError as e:
    pytest.skip(str(e), allow_module_level=True)

TOL = 1e-4  # of the output's scale: the suite's tolerance (tools/support/zoo.py)
H, W = 48, 64


class AllForms(nn.Module):
    """Every operator kind the pass rectifies, at shapes that give each Conv formulation:
    a 3->16 stem and a strided 4->8 Conv (DeformConv), a 16->4 Conv (mix+sample: O <= C/4,
    stride 1), a depthwise Conv, MaxPool, ConvTranspose (kernel == stride: every transpose
    form applies), a nearest x2 Resize and an AveragePool."""

    def __init__(self):
        super().__init__()
        self.c1 = nn.Conv2d(3, 16, 3, padding=1)
        self.c2 = nn.Conv2d(16, 4, 3, padding=1)
        self.c3 = nn.Conv2d(4, 8, 3, 2, 1)
        self.dw = nn.Conv2d(8, 8, 3, padding=1, groups=8)
        self.up = nn.ConvTranspose2d(8, 8, 2, 2)
        self.c4 = nn.Conv2d(8, 2, 3, padding=1)

    def forward(self, x):
        y = nn.functional.max_pool2d(torch.relu(self.c1(x)), 3, 2, 1)
        y = torch.relu(self.c3(torch.relu(self.c2(y))))
        y = torch.relu(self.up(torch.relu(self.dw(y))))
        y = nn.functional.interpolate(y, scale_factor=2.0, mode="nearest")
        return self.c4(nn.functional.avg_pool2d(y, 3, 1, 1))


VARIANTS = {  # name: rewrite() settings, every one with every operator kind on
    **{f"ops {f}": {"ops_formulation": f} for f in OPS_FORMULATIONS},
    **{f"convtranspose {t}": {"transpose_form": t} for t in ("push", "splat", "nearest")},
    "pool bilinear": {"pool_sampling": "bilinear"},
    "DeformConv only": {"mixed_max_ratio": 0.0},
}


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    """AllForms at 64x48: batch 1 (dynamo exporter) and a dynamic batch (legacy exporter,
    dynamic_axes)."""
    torch.manual_seed(0)
    net = AllForms().eval()
    x = torch.rand(1, 3, H, W, generator=torch.Generator().manual_seed(1))
    d = tmp_path_factory.mktemp("openvino")
    fixed, dynamic = d / "fixed.onnx", d / "dynamic.onnx"
    torch.onnx.export(net, (x,), str(fixed), dynamo=True, opset_version=20)
    torch.onnx.export(net, (x,), str(dynamic), dynamo=False, opset_version=17,
                      input_names=["x"], output_names=["y"],
                      dynamic_axes={"x": {0: "N"}, "y": {0: "N"}})
    return {"batch 1": onnx.load(str(fixed)), "dynamic batch": onnx.load(str(dynamic))}


def _outputs(model, runtime: str, x: np.ndarray) -> list[np.ndarray]:
    s = open_session(model, runtime)
    return list(s.run({s.input_names[0]: x}).values())


def compare_runtimes(model: onnx.ModelProto, x: np.ndarray) -> float:
    """Largest error of OpenVINO against onnxruntime over the outputs, relative to the
    output's scale."""
    ort, ov = _outputs(model, "onnxruntime", x), _outputs(model, "openvino", x)
    assert [a.shape for a in ov] == [b.shape for b in ort]
    return max(relative_error(a, b) for a, b in zip(ov, ort, strict=True))


@pytest.mark.parametrize("batch", ["batch 1", "dynamic batch"])
@pytest.mark.parametrize("variant", list(VARIANTS))
def test_every_formulation_runs_in_openvino_as_in_onnxruntime(variant, batch, exported,
                                                              woodscape):
    """Each variant's rewrite (every kind rectified, the forms the variant names) in OpenVINO
    equals onnxruntime within 1e-4 of the output's scale, at batch 1 and at a batch of 2 in
    the dynamic-batch model; the forms are there (the report says so) and they matter (the
    rewrite moves the output by far more than the tolerance)."""
    original = exported[batch]
    report = Report()
    model = rewrite(original, woodscape.resized(W, H), ops="all", report=report,
                    **VARIANTS[variant])
    forms = sorted({r.formulation for r in report.converted})
    assert len(report.converted) == 5
    assert forms == (["DeformConv"] if variant == "DeformConv only" else
                     ["DeformConv", "mix+sample"]), forms
    assert sorted(r.op for r in report.ops if r.converted) == \
        ["AveragePool", "ConvTranspose", "MaxPool", "Resize"]
    n = 2 if batch == "dynamic batch" else 1
    assert model.graph.input[0].type.tensor_type.shape.dim[0].HasField("dim_param") == (n == 2)
    x = np.random.default_rng(2).random((n, 3, H, W), dtype=np.float32)
    assert compare_runtimes(model, x) <= TOL
    moved = relative_error(_outputs(model, "onnxruntime", x)[0],
                           _outputs(original, "onnxruntime", x)[0])
    assert moved > 100 * TOL


def test_check_runs_in_openvino(tmp_path):
    """`rectonnx check --runtime openvino` on the quick start's rewrite: exit 0, the
    per-layer items say they ran in OpenVINO, and OpenVINO's output was compared with
    onnxruntime's within the tolerance."""
    import json

    from rectonnx.cli import main
    from tools.support.common import FIXTURES

    out = tmp_path / "tiny_fisheye.onnx"
    calib = FIXTURES / "woodscape_front_FV.json"
    assert main(["rewrite", str(FIXTURES / "tiny_fcn.onnx"), str(calib), str(out),
                 "--input-size", "640x483", "-q"]) == 0
    import contextlib
    import io

    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        rc = main(["check", str(FIXTURES / "tiny_fcn.onnx"), str(calib), str(out),
                   "--runtime", "openvino", "--json", "-q", "--no-torch"])
    res = json.loads(buf.getvalue())
    assert rc == 0 and res["ok"]
    whats = [i["what"] for i in res["items"]]
    assert sum(w == "DeformConv vs numpy reference (max rel.), in openvino" for w in whats) == 2
    vs = [i for i in res["items"] if i["what"] == "openvino vs onnxruntime (max rel.)"]
    assert len(vs) == 1 and vs[0]["value"] <= vs[0]["limit"] == 1e-4


def test_a_tiled_model_for_openvino_runs_there_with_a_fixed_number_of_nodes(exported,
                                                                             woodscape):
    """--form tiled with --target openvino gathers each tiled layer's windows with two
    Gathers (no Slice per tile, whose thousands OpenVINO compiled for minutes): OpenVINO
    runs it as onnxruntime does, and it computes what the onnxruntime target's Slice form
    computes (the same tiles, the same kernels)."""
    cam = woodscape.resized(W, H)
    report, plain = Report(), Report()
    model = rewrite(exported["dynamic batch"], cam, form="tiled", target="openvino",
                    ops="conv", report=report)
    slices = rewrite(exported["dynamic batch"], cam, form="tiled", ops="conv", report=plain)
    tiled = [r for r in report.converted if r.formulation == "tiled"]
    assert tiled and max(r.tiles for r in tiled) >= 48
    ops = [n.op_type for n in model.graph.node]
    assert ops.count("Slice") < ops.count("Gather") and "DeformConv" not in ops
    assert [n.op_type for n in slices.graph.node].count("Slice") >= sum(r.tiles for r in tiled)
    x = np.random.default_rng(3).random((2, 3, H, W), dtype=np.float32)
    assert compare_runtimes(model, x) <= TOL
    assert relative_error(_outputs(model, "onnxruntime", x)[0],
                          _outputs(slices, "onnxruntime", x)[0]) <= 1e-5


def test_a_portable_model_with_im2col_layers_runs_in_openvino(exported, woodscape):
    """--target portable where the tiles cannot meet the tolerance (the tiled-kernel bound
    made small, as a wide layer meets it): those layers take the im2col form (Gathers, its
    tables computed in the graph); OpenVINO runs the model as onnxruntime does, at a batch
    of 2."""
    report = Report()
    model = rewrite(exported["dynamic batch"], woodscape.resized(W, H), target="portable",
                    max_tiled_bytes=1 << 14, report=report)
    assert "im2col" in {r.formulation for r in report.converted}
    assert "DeformConv" not in {n.op_type for n in model.graph.node}
    x = np.random.default_rng(4).random((2, 3, H, W), dtype=np.float32)
    assert compare_runtimes(model, x) <= TOL


# ---------------------------------------------------------------- the zoo, -m slow

# the sizes of the zoo tests (tests/reference/test_zoo.py), whose dynamo exports are shared
ZOO_SIZES = {**{n: (241, 320) for n in zoo.SEGMENTATION},
             **{n: (242, 320) for n in (*zoo.DETECTION, "fcos_resnet50_fpn")}}


@pytest.mark.slow
@pytest.mark.parametrize("batch", ["batch 1", "dynamic batch"])
@pytest.mark.parametrize("name", list(ZOO_SIZES))
def test_zoo_rewrites_run_in_openvino_as_in_onnxruntime(name, batch, woodscape, zoo_workdir):
    """Every zoo model rewritten with the defaults (DeformConv and mix+sample Convs, the
    rectified nearest Resize and ConvTranspose where the model has them): OpenVINO's outputs
    equal onnxruntime's within 1e-4 of the output's scale, at batch 1 (the zoo tests'
    dynamo export) and at a batch of 2 (a legacy export with a dynamic batch axis)."""
    size = ZOO_SIZES[name]
    dynamic = batch == "dynamic batch"
    _, _, path = zoo.exported(name, "legacy" if dynamic else "dynamo", size, zoo_workdir,
                              dynamic_batch=dynamic)
    report = Report()
    model = rewrite(str(path), woodscape, input_size=size, report=report)
    assert report.converted
    n = 2 if dynamic else 1
    x = np.random.default_rng(3).random((n, 3, *size), dtype=np.float32)
    assert compare_runtimes(model, x) <= TOL


def test_a_static_shape_session_gives_the_dynamic_sessions_numbers(exported, woodscape):
    """open_session(..., static_shape=): the model reshaped before OpenVINO compiles it (the
    batch fixed), the same outputs; onnxruntime refuses the option (it runs the model's own
    shapes), and a shape the model cannot take is refused in one line."""
    model = rewrite(exported["dynamic batch"], woodscape.resized(W, H))
    x = np.random.default_rng(3).random((2, 3, H, W), dtype=np.float32)
    fixed = open_session(model, "openvino", static_shape=(2, 3, H, W))
    got = list(fixed.run({fixed.input_names[0]: x}).values())
    ref = _outputs(model, "openvino", x)
    assert max(relative_error(a, b) for a, b in zip(got, ref, strict=True)) <= 1e-5
    with pytest.raises(RectonnxError, match="a static input shape is OpenVINO's"):
        open_session(model, "onnxruntime", static_shape=(2, 3, H, W))
    with pytest.raises(RectonnxError, match=r"cannot reshape the model to \[2, 3\]"):
        open_session(model, "openvino", static_shape=(2, 3))
