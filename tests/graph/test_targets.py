"""--target (settings.TARGETS): `tensorrt` gives every DeformConv symmetric pads (an
explicit Pad of the difference) and no -inf constant, and computes the same numbers as the
default rewrite; the target is recorded and `check` passes on it; `portable` is refused,
naming issue 16's form."""

from __future__ import annotations

import numpy as np
import onnx
import pytest
from onnx import TensorProto as TP
from onnx import helper as oh
from onnx import numpy_helper

from rectonnx import RectonnxError, Report, Settings, rewrite
from tools.support.common import relative_error, run_ort

H, W = 48, 64


def _model() -> onnx.ModelProto:
    """A Conv with asymmetric pads (stride 2, pads 0,0,1,1: TF's SAME), a ceil-mode MaxPool
    (its DeformConv form has end pads of its own) and a Conv padded more before than after
    (1,2,0,1: the explicit Pad moves the origin of the taps' places by one pixel)."""
    rng = np.random.default_rng(0)

    def init(name, *shape):
        return numpy_helper.from_array(rng.standard_normal(shape).astype(np.float32) * 0.3,
                                       name)

    nodes = [oh.make_node("Conv", ["x", "w0", "b0"], ["a"], name="same_conv",
                          kernel_shape=[3, 3], strides=[2, 2], pads=[0, 0, 1, 1]),
             oh.make_node("Relu", ["a"], ["r"], name="relu"),
             oh.make_node("MaxPool", ["r"], ["p"], name="pool", kernel_shape=[3, 3],
                          strides=[2, 2], ceil_mode=1),
             oh.make_node("Conv", ["p", "w1"], ["y"], name="conv3", kernel_shape=[3, 3],
                          pads=[1, 2, 0, 1])]
    g = oh.make_graph(nodes, "g", [oh.make_tensor_value_info("x", TP.FLOAT, ["N", 3, H, W])],
                      [oh.make_tensor_value_info("y", TP.FLOAT, None)],
                      [init("w0", 8, 3, 3, 3), init("b0", 8), init("w1", 4, 8, 3, 3)])
    return oh.make_model(g, opset_imports=[oh.make_opsetid("", 19)])


def _deform_pads(model: onnx.ModelProto) -> list[list[int]]:
    return [list(next((a.ints for a in n.attribute if a.name == "pads"), [0] * 4))
            for n in model.graph.node if n.op_type == "DeformConv"]


@pytest.fixture(scope="module")
def rewrites(woodscape):
    cam = woodscape.resized(W, H)
    out = {}
    for target in ("onnxruntime", "tensorrt"):
        report = Report()
        out[target] = (rewrite(_model(), cam, ops="all", target=target, report=report), report)
    return out


def test_tensorrt_target_has_symmetric_pads_and_finite_constants(rewrites):
    default, _ = rewrites["onnxruntime"]
    trt, report = rewrites["tensorrt"]
    # what the target removes is there in the default rewrite
    assert any(p[0] != p[2] or p[1] != p[3] for p in _deform_pads(default))
    assert any(np.isneginf(numpy_helper.to_array(t)).any() for t in default.graph.initializer
               if t.data_type == TP.FLOAT)
    pads = _deform_pads(trt)
    assert len(pads) == len(_deform_pads(default)) >= 2
    assert all(p[0] == p[2] and p[1] == p[3] for p in pads), pads
    explicit = [n for n in trt.graph.node if n.op_type == "Pad"]
    assert len(explicit) == 3 and all("_explicit_pad" in n.name for n in explicit)
    for t in trt.graph.initializer:
        if t.data_type == TP.FLOAT:
            a = numpy_helper.to_array(t)
            assert np.isfinite(a).all() and np.abs(a).max(initial=0) <= 65504, t.name
    forms = {r.name: r.formulation for r in [*report.layers, *report.ops] if r.converted}
    assert forms["same_conv"] == "DeformConv + explicit Pad"
    assert forms["pool"].endswith("+ explicit Pad")
    assert forms["conv3"] == "DeformConv + explicit Pad"
    assert report.settings["target"] == "tensorrt"


def test_tensorrt_target_computes_the_default_rewrites_numbers(rewrites):
    """The explicit Pad and the finite mask change no number: equal to the default rewrite
    within 1e-6 of the output's scale, at a batch of 2."""
    x = np.random.default_rng(1).random((2, 3, H, W), dtype=np.float32)
    a = run_ort(rewrites["onnxruntime"][0], {"x": x})[0]
    b = run_ort(rewrites["tensorrt"][0], {"x": x})[0]
    assert a.shape == b.shape == (2, 4, 11, 17)
    assert relative_error(b, a) <= 1e-6


def test_check_passes_on_a_tensorrt_rewrite(rewrites, woodscape, tmp_path):
    """`check` reproduces the target from the metadata (the reproduction item) and passes,
    its geometry items measured for both rectified Convs (a one-pixel shift of the taps
    keeps them a regular grid, so this does not prove the Pad's amounts are added: that is
    by construction, verify/check.py `_explicit_pad`)."""
    from rectonnx import check, save_model

    orig, out = tmp_path / "m.onnx", tmp_path / "m_trt.onnx"
    onnx.save(_model(), str(orig))
    save_model(rewrite(str(orig), woodscape, input_size=(H, W), ops="all", target="tensorrt"),
               out)
    res = check(orig, woodscape, out, use_torch=False)
    assert res.ok, [i for i in res.items if not i.ok]
    assert res.settings["target"] == "tensorrt"
    grids = {i.name for i in res.items if "tangent-plane" in i.what and i.value is not None}
    assert grids == {"same_conv", "conv3"}


# what a portable model may contain besides the original's operators: the tiled Conv form
# and the Gather forms of the other rectified operators (no DeformConv)
PORTABLE_OPS = {"Conv", "Slice", "Pad", "Concat", "Reshape", "Transpose", "MatMul", "Tile",
                "Gather", "Mul", "Add", "ReduceSum", "ReduceMax", "Flatten", "Unsqueeze"}


def test_portable_target_has_no_deform_conv_and_checks(woodscape, tmp_path):
    """--target portable: every rectified op in a tiled or Gather form, only the operators
    named above added, and `check` passes (each tiled layer against a DeformConv at its
    tile-constant offsets)."""
    from rectonnx import check, save_model

    orig, out = tmp_path / "m.onnx", tmp_path / "m_portable.onnx"
    onnx.save(_model(), str(orig))
    model = rewrite(str(orig), woodscape, input_size=(H, W), ops="all", target="portable")
    ops = {n.op_type for n in model.graph.node}
    assert "DeformConv" not in ops
    assert ops - {n.op_type for n in _model().graph.node} <= PORTABLE_OPS, ops
    save_model(model, out)
    res = check(orig, woodscape, out, use_torch=False)
    assert res.ok, [i for i in res.items if not i.ok]
    assert res.settings["target"] == "portable" and res.settings["form"] == "tiled"


def test_unknown_targets_are_refused():
    with pytest.raises(RectonnxError, match="target must be one of"):
        Settings.build(target="coreml")


def test_target_on_the_command_line(tmp_path, capsys):
    """`rewrite --target tensorrt` records the target in the --json settings and the
    per-layer table names the explicit Pad; an unknown target is a one-line error, nothing
    written."""
    import json

    from rectonnx.cli import main
    from tools.support.common import FIXTURES

    src = tmp_path / "m.onnx"
    onnx.save(_model(), str(src))
    calib = str(FIXTURES / "woodscape_front_FV.json")
    out = tmp_path / "m_trt.onnx"
    assert main(["rewrite", str(src), calib, str(out), "--input-size", "64x48", "--target",
                 "tensorrt", "--json"]) == 0
    got = capsys.readouterr()
    assert json.loads(got.out)["settings"]["target"] == "tensorrt"
    assert "DeformConv + explicit Pad" in got.err
    bad = tmp_path / "m_coreml.onnx"
    assert main(["rewrite", str(src), calib, str(bad), "--input-size", "64x48", "--target",
                 "coreml"]) == 2
    err = capsys.readouterr().err
    assert "target must be one of" in err and len(err.strip().splitlines()) == 1
    assert not bad.exists()


def test_a_target_sets_its_forms_unless_a_knob_is_given():
    """--target openvino: the rectified pooling / Resize as gather_nchw (measured faster
    there, settings.TARGET_FORMS); a form given as well wins; the metadata round trip keeps
    both (check reproduces the same rewrite)."""
    s = Settings.build(target="openvino")
    assert s.ops_formulation == "gather_nchw" and s.target == "openvino"
    assert Settings.build(target="openvino", ops_formulation="gridsample").ops_formulation \
        == "gridsample"
    assert Settings.build(target="tensorrt").ops_formulation == "deformconv"
    back, _ = Settings.from_metadata(s.to_metadata((48, 64), "radial_poly"))
    assert back == s


def _wide_net():
    """A stem and a wide 3x3 Conv (16 -> 32): at 64x48 with --tile-tolerance 0 the wide
    layer's 1x1 tiles would need 3072 x 512 kernels, past the 16 MiB bound."""
    import torch
    from torch import nn

    torch.manual_seed(0)
    return nn.Sequential(nn.Conv2d(3, 16, 3, padding=1), nn.ReLU(),
                         nn.Conv2d(16, 32, 3, padding=1), nn.ReLU(),
                         nn.Conv2d(32, 4, 1)).eval()


@pytest.fixture(scope="module")
def wide(tmp_path_factory):
    import torch

    path = tmp_path_factory.mktemp("wide") / "wide.onnx"
    torch.onnx.export(_wide_net(), (torch.rand(1, 3, H, W),), str(path), dynamo=False,
                      input_names=["x"], output_names=["y"], opset_version=19)
    return str(path)


def test_portable_layers_past_the_tile_bound_are_exact_without_deform_conv(wide, woodscape):
    """--target portable where the tiles cannot meet the tolerance within the kernel bound:
    that layer takes the exact im2col form (Gathers + a 1x1 Conv), never a tiled layer past
    the tolerance with a warning only. The model has no DeformConv and equals both
    onnxruntime's DeformConv rewrite and the torch reference (torchvision's deform_conv2d)
    within 1e-4 of the output's scale."""
    import warnings

    import torch

    from rectonnx.reference import rectify_module

    cam = woodscape.resized(W, H)
    report = Report()
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no "deviation above the tile tolerance" warning
        model = rewrite(wide, cam, target="portable", tile_tolerance=0.0, report=report)
    forms = {r.name: r.formulation for r in report.converted}
    assert "im2col" in forms.values() and set(forms.values()) <= {"tiled", "im2col"}, forms
    assert all(r.tile_p99 == 0 for r in report.converted if r.formulation == "tiled")
    assert "DeformConv" not in {n.op_type for n in model.graph.node}
    x = np.random.default_rng(1).random((1, 3, H, W), dtype=np.float32)
    got = run_ort(model, {"x": x})[0]
    exact = run_ort(rewrite(wide, cam), {"x": x})[0]
    assert relative_error(got, exact) < 1e-4
    with torch.no_grad():
        ref = rectify_module(_wide_net(), cam, target="portable", tile_tolerance=0.0)(
            torch.from_numpy(x)).numpy()
    assert relative_error(got, ref) < 1e-4


def test_check_verifies_im2col_layers(wide, woodscape, tmp_path):
    """`check` compares each im2col layer with the numpy DeformConv at its exact offsets."""
    from rectonnx import check, save_model

    out = tmp_path / "wide_portable.onnx"
    save_model(rewrite(wide, woodscape, input_size=(H, W), target="portable",
                       tile_tolerance=0.0), out)
    res = check(wide, woodscape, out, use_torch=False)
    assert res.ok, [i for i in res.items if not i.ok]
    assert any("im2col" in i.what and i.value is not None and i.value < 1e-4
               for i in res.items)


@pytest.mark.parametrize("bound", ["max_column_bytes", "max_table_bytes"])
def test_a_layer_no_deform_conv_free_form_serves_is_refused_by_name(wide, woodscape, bound):
    """Where even the im2col form passes its bounds (settings), the layer is refused by name
    with what to do and the bound's setting, not written past the tolerance."""
    with pytest.raises(RectonnxError, match=r"Conv '[^']+': tiles cannot meet the tile "
                                            r"tolerance 0 px .*" + bound + r".* give "
                                            r"--tile-tolerance"):
        rewrite(wide, woodscape.resized(W, H), target="portable", tile_tolerance=0.0,
                **{bound: 1 << 10})


@pytest.mark.parametrize("knobs,needle", [
    ({"form": "exact"}, "form 'exact' would"), ({"form": "auto"}, "form 'auto' would"),
    ({"offsets_input": True}, "--offsets-input feeds the offsets to DeformConv"),
    ({"ops_formulation": "deformconv"}, "ops_formulation 'deformconv' would")])
def test_portable_refuses_what_would_write_deform_conv(knobs, needle):
    """A target's promise holds whatever else is given: a knob that would write DeformConv
    with --target portable is refused (API and metadata alike), never overridden."""
    with pytest.raises(RectonnxError, match="target 'portable' writes no DeformConv, but "
                                            + needle):
        Settings.build(target="portable", **knobs)
    meta = Settings.build(target="portable").as_dict()
    meta.update(knobs, input_size=[W, H], camera_model="radial_poly")
    import json

    with pytest.raises(RectonnxError, match="writes no DeformConv"):
        Settings.from_metadata(json.dumps(meta))


def test_portable_on_the_command_line_writes_no_deform_conv(tmp_path, capsys):
    """`rewrite --target portable` (no --form): the CLI's defaults no longer override the
    target's forms (it wrote DeformConv nodes, as --form's default exact won); with --form
    exact or --offsets-input it is a one-line error, nothing written."""
    from rectonnx.cli import main
    from tools.support.common import FIXTURES

    src = tmp_path / "m.onnx"
    onnx.save(_model(), str(src))
    calib = str(FIXTURES / "woodscape_front_FV.json")
    out = tmp_path / "m_portable.onnx"
    assert main(["rewrite", str(src), calib, str(out), "--input-size", "64x48", "--target",
                 "portable", "--ops", "all", "-q"]) == 0
    model = onnx.load(str(out))
    assert "DeformConv" not in {n.op_type for n in model.graph.node}
    assert main(["check", str(src), calib, str(out), "--no-torch", "-q"]) == 0
    for extra in (["--form", "exact"], ["--offsets-input"]):
        bad = tmp_path / "bad.onnx"
        assert main(["rewrite", str(src), calib, str(bad), "--input-size", "64x48",
                     "--target", "portable", *extra]) == 2
        err = capsys.readouterr().err
        assert "target 'portable' writes no DeformConv" in err and len(err.splitlines()) == 1
        assert not bad.exists()


def test_the_im2col_tables_are_the_geometrys_and_read_what_deform_conv_reads(wide,
                                                                              woodscape):
    """The tables the im2col form computes in the graph from the stored offsets (folded by
    the runtime) are geometry.im2col_taps's, and columns gathered with them then weighted
    by the Conv's weights are numpy's DeformConv (verify/deform_conv.py) at those offsets."""
    from rectonnx.geometry.im2col import im2col_taps
    from rectonnx.verify.deform_conv import deform_conv

    cam = woodscape.resized(W, H)
    report = Report()
    model = rewrite(wide, cam, target="portable", tile_tolerance=0.0, report=report)
    name = next(r.name for r in report.converted if r.formulation == "im2col")
    dense = report.tile_plans[name].offsets
    index, weight = im2col_taps(dense, (3, 3), (1, 1), (1, 1), (1, 1, 1, 1), (H, W))
    probe = onnx.ModelProto()
    probe.CopyFrom(model)
    corners = ("top_left", "top_right", "bottom_left", "bottom_right")
    wanted = [f"{name}_{c}_{what}" for c in corners for what in ("index", "weight")]
    conv_in = next(n for n in onnx.load(wide).graph.node if n.name == name).input[0]
    for v in [*wanted, conv_in]:
        probe.graph.output.append(onnx.ValueInfoProto(name=v))
    x = np.random.default_rng(2).random((1, 3, H, W), dtype=np.float32)
    got = dict(zip([o.name for o in probe.graph.output], run_ort(probe, {"x": x}),
                   strict=True))
    for k, c in enumerate(corners):
        np.testing.assert_array_equal(got[f"{name}_{c}_index"], index[k])
        np.testing.assert_allclose(got[f"{name}_{c}_weight"], weight[k], atol=1e-6)
    feat = got[conv_in].astype(np.float64)[0]  # (C, H, W)
    c = feat.shape[0]
    flat = np.concatenate([feat.reshape(c, -1), np.zeros((c, 1))], axis=1)
    cols = sum(flat[:, index[k]] * weight[k] for k in range(4)).reshape(c * 9, H, W)
    w = next(t for t in onnx.load(wide).graph.initializer if t.name == next(
        n for n in onnx.load(wide).graph.node if n.name == name).input[1])
    wt = numpy_helper.to_array(w).astype(np.float64)
    ours = np.einsum("ok,khw->ohw", wt.reshape(wt.shape[0], -1), cols)
    ref = deform_conv(feat[None], wt, dense[None], pads=(1, 1, 1, 1))[0]
    assert np.abs(ours - ref).max() <= 1e-5 * np.abs(ref).max()
