"""`rewrite --kernels`: the pass emits the native kernels' ops (RectConv, RectSample + 1x1
Conv) where the target runtime's cost model predicts they pay, standard ops elsewhere, and
the result computes what the standard rewrite computes: the zoo (LR-ASPP and DeepLabV3
MobileNetV3 at the fast suite's size), PP-OCRv4 (its logits) and random CNNs, rewritten with
and without --kernels, agree within 1e-4 of the output's scale in onnxruntime (OpenVINO: a
network and LR-ASPP); so do a rig at a dynamic batch and a fleet model fed a unit's
offsets, and a network whose cost table forces each kernel form on every layer (the
geometries shared between forms). Also: the choice and its reason in the report and the
CLI's table, the torch reference, `check` of a --kernels model (its kernel layers against
numpy / torchvision, a tampered one failing), `bench` of one, and the refusals (other
targets, --form tiled / auto, a cost model without the kernels, kernels not built), each in
one line from the API and the CLI. Without --kernels nothing changes (no ai.rectonnx op).
Sweeps (more random seeds, PP-OCRv4 at 640x480) are `slow`."""

from __future__ import annotations

import json

import numpy as np
import onnx
import pytest
from onnx import TensorProto, helper, numpy_helper

import rectonnx
from rectonnx.cli import main
from rectonnx.errors import RectonnxError
from rectonnx.geometry import forms
from rectonnx.graph.kernel_ops import DOMAIN
from rectonnx.rewriter.fleet import unit_offsets
from rectonnx.runtimes import kernels, open_session
from tests.native.layers import TOL
from tools.support import random_cnn, zoo
from tools.support.common import (
    ROOT,
    TINY_FCN,
    WOODSCAPE_FIXTURE,
    ppocr_path,
    relative_error,
)
from tools.support.rigs import woodscape_rig

SMALL = (161, 224)  # the zoo's fast size (tests/reference/test_zoo.py), stretched
H, W = 48, 64
CONVS = [  # name, in, out, kernel, stride, pad, group
    ("stem", 3, 8, 7, 2, 3, 1),
    ("dw3", 8, 8, 3, 1, 1, 8),
    ("dense", 8, 12, 3, 1, 1, 1),
    ("dw5", 12, 12, 5, 1, 2, 12),
    ("grouped", 12, 12, 3, 1, 1, 3),
    ("dense2", 12, 8, 3, 1, 1, 1),  # dense's geometry: its field is shared
]
DEPTHWISE = [c[0] for c in CONVS if c[1] == c[6]]
# RectConv's layers: the depthwise ones and the one-group ones (all within its fused bounds)
FUSED = [c[0] for c in CONVS if c[1] == c[6] or c[6] == 1]


def network(batch: str | None = "N") -> onnx.ModelProto:
    """Every kind of layer the kernels take, Relu between, a dynamic batch (None: one with
    no name)."""
    rng = np.random.default_rng(0)
    nodes, inits, prev = [], [], "x"
    for name, c, o, k, s, p, g in CONVS:
        w = (rng.standard_normal((o, c // g, k, k)) / np.sqrt(c // g * k * k)).astype(np.float32)
        b = rng.standard_normal(o).astype(np.float32) * 0.1
        inits += [numpy_helper.from_array(w, f"{name}.weight"),
                  numpy_helper.from_array(b, f"{name}.bias")]
        nodes.append(helper.make_node("Conv", [prev, f"{name}.weight", f"{name}.bias"],
                                      [f"{name}_out"], name=name, kernel_shape=[k, k],
                                      strides=[s, s], pads=[p] * 4, group=g))
        nodes.append(helper.make_node("Relu", [f"{name}_out"], [f"{name}_relu"],
                                      name=f"{name}/relu"))
        prev = f"{name}_relu"
    nodes[-1].output[0] = "y"
    graph = helper.make_graph(nodes, "net", [helper.make_tensor_value_info(
        "x", TensorProto.FLOAT, [batch, 3, H, W])], [helper.make_tensor_value_info(
            "y", TensorProto.FLOAT, None)], inits)
    return helper.make_model(graph, opset_imports=[helper.make_opsetid("", 19)])


@pytest.fixture(scope="module")
def camera(woodscape):
    return woodscape.resized(W, H)


def run(model, feeds: dict, runtime: str = "onnxruntime") -> list[np.ndarray]:
    return list(open_session(model, runtime).run(feeds).values())


def agree(standard, mine, feeds: dict, runtime: str = "onnxruntime",
          standard_runtime: str = "onnxruntime") -> float:
    """The largest error of `mine` (in `runtime`) against `standard`, relative to each
    output's scale."""
    a = run(standard, feeds, standard_runtime)
    b = run(mine, feeds, runtime)
    assert [x.shape for x in a] == [x.shape for x in b]
    return max(relative_error(y, x) for x, y in zip(a, b, strict=True))


def kernel_ops(model: onnx.ModelProto) -> list[str]:
    return [n.op_type for n in model.graph.node if n.domain == DOMAIN]


def forced(monkeypatch, form: str, runtime: str = "onnxruntime") -> str:
    """A cost table (of `runtime`) under which `form` (RectConv or RectSample+Conv) is the
    cheapest form of every layer it may take: the choice is the cost model's, whatever it
    says."""
    name = f"test-{form}-{runtime}"
    table = {f: {"plan": 1.0, "dense_plan": 1.0} for f in (  # every form's T * P
        "DeformConv", "mix+sample", *forms.KERNEL_FORMULATIONS)}
    table[form] = {"plan": 1e-9, "dense_plan": 1e-9}
    table["RectConv"]["dense_macs"] = 0.0  # it prices RectConv's one-group layers
    monkeypatch.setitem(forms.COST_MODELS, name, table)
    monkeypatch.setitem(forms.COST_MODEL_RUNTIMES, name, runtime)
    return name


# ---------------------------------------------------------------- the choice


def test_without_kernels_the_rewrite_has_no_kernel_op(camera):
    model = rectonnx.rewrite(network(), camera)
    assert not kernel_ops(model)
    assert DOMAIN not in {o.domain for o in model.opset_import}
    settings = json.loads({p.key: p.value for p in model.metadata_props}["rectonnx.settings"])
    assert settings["kernels"] is False and settings["cost_model"] == forms.DEFAULT_COST_MODEL


def test_each_layer_takes_the_form_its_cost_model_predicts_fastest(ort_kernels, camera):
    report = rectonnx.Report()
    model = rectonnx.rewrite(network(), camera, kernels=True, report=report)
    settings = json.loads({p.key: p.value for p in model.metadata_props}["rectonnx.settings"])
    assert settings["kernels"] is True
    assert settings["cost_model"] == forms.KERNEL_COST_MODELS["onnxruntime"]
    costs = forms.COST_MODELS[settings["cost_model"]]
    for r in report.converted:
        c, o, k, s, p, g = next(x[1:] for x in CONVS if x[0] == r.name)
        depthwise = c == g
        # DeformConv always; mix+sample where its structure allows (group 1, stride 1);
        # RectSample+Conv always; RectConv for depthwise layers and one-group ones within
        # its fused bounds (each pixel's C * T samples <= 1024, the weights <= 256 KiB: all
        # of these); mix+RectSum for group 1
        candidates = {"DeformConv", "RectSample+Conv"}
        candidates |= {"mix+sample"} if g == 1 and s == 1 else set()
        candidates |= {"RectConv"} if depthwise or g == 1 else set()
        candidates |= {"mix+RectSum"} if g == 1 else set()
        candidates &= set(costs)
        assert r.formulation in candidates, r
        # the reason names the prediction of every candidate
        assert r.form_reason.startswith("predicted ") and r.form_reason.count(" ms") == 2
        named = {f for f in forms.FORMULATIONS if f"{f} " in r.form_reason}
        assert named | {r.formulation} == candidates, (r.name, r.form_reason)
    assert set(kernel_ops(model)) <= {"RectConv", "RectSample", "RectSum"}
    assert {"RectConv", "RectSample+Conv"} <= set(costs)  # a fitted table of the kernels


@pytest.mark.parametrize("form", forms.KERNEL_FORMULATIONS)
def test_every_layer_in_one_kernel_form_equals_the_standard_rewrite(ort_kernels, camera,
                                                                     monkeypatch, form):
    """Both forms on every kind of layer (stem, depthwise, dense, grouped), a dynamic batch
    of 3, the stored fields shared by the layers of one geometry."""
    name = forced(monkeypatch, form)
    report = rectonnx.Report()
    mine = rectonnx.rewrite(network(), camera, kernels=True, cost_model=name, report=report)
    got = {r.name: r.formulation for r in report.converted}
    # RectConv: a candidate of the depthwise and one-group layers (not the grouped one),
    # mix+RectSum of the group-1 ones; where the form is not a candidate, a tie keeps the
    # standard form
    takes = {c[0] for c in CONVS if form == "RectSample+Conv" or
             (form == "RectConv" and c[0] in FUSED) or (form == "mix+RectSum" and c[6] == 1)}
    assert got == {c[0]: form if c[0] in takes else "DeformConv" for c in CONVS}
    op = {"RectConv": "RectConv", "RectSample+Conv": "RectSample", "mix+RectSum": "RectSum"}
    assert kernel_ops(mine) == [op[form]] * len(takes)
    if form == "RectSample+Conv":
        assert not {n.op_type for n in mine.graph.node} & {"DeformConv", "Resize", "Expand"}
    by = {r.name: r.offsets for r in report.converted}
    assert by["dense"] == by["dense2"] == by["dw3"]  # one stored field for one geometry
    x = np.random.default_rng(0).random((3, 3, H, W), dtype=np.float32)
    assert agree(rectonnx.rewrite(network(), camera), mine, {"x": x}) <= TOL


@pytest.mark.parametrize("kernel_first", [False, True])
def test_forms_mixed_in_one_geometry_share_its_stored_field(ort_kernels, camera, monkeypatch,
                                                            kernel_first):
    """dense (8 -> 12) and dense2 (12 -> 8) share a geometry: a table pricing DeformConv by
    its input channels and RectSample+Conv by its taps alone gives them different forms, in
    either order; one stored field serves both (the standard layer's Resize made from it)."""
    name = "test-mixed"
    per_channel, flat = {"samples": 1.0}, {"plan": 10.0}
    table = {"DeformConv": flat if kernel_first else per_channel,
             "mix+sample": {"samples": 1e9}, "RectConv": {"samples": 1e9},
             "mix+RectSum": {"samples": 1e9},
             "RectSample+Conv": per_channel if kernel_first else flat}
    monkeypatch.setitem(forms.COST_MODELS, name, table)
    monkeypatch.setitem(forms.COST_MODEL_RUNTIMES, name, "onnxruntime")
    report = rectonnx.Report()
    coarse = {"interp_tolerance": 0.2}  # stored coarse: the kernels upsample, Resize the rest
    mine = rectonnx.rewrite(network(), camera, kernels=True, cost_model=name, report=report,
                            **coarse)
    by = {r.name: r for r in report.converted}
    assert all(r.offsets_step > 1 for r in report.converted)
    first, second = ("RectSample+Conv", "DeformConv") if kernel_first else \
        ("DeformConv", "RectSample+Conv")
    assert (by["dense"].formulation, by["dense2"].formulation) == (first, second)
    stored = [t.name for t in mine.graph.initializer
              if len(t.dims) == 4 and t.name.startswith("rectconv_offsets")]
    assert len(stored) == len({(k, s) for _, _, _, k, s, _, _ in CONVS})  # one per geometry
    x = np.random.default_rng(1).random((2, 3, H, W), dtype=np.float32)
    assert agree(rectonnx.rewrite(network(), camera, **coarse), mine, {"x": x}) <= TOL


def test_the_cli_table_says_which_form_each_layer_got_and_why(ort_kernels, tmp_path, capsys):
    out = tmp_path / "k.onnx"
    code = main(["rewrite", str(TINY_FCN), str(WOODSCAPE_FIXTURE), str(out), "--kernels",
                 "--input-size", "320x241", "--json"])
    assert code == 0
    doc = json.loads(capsys.readouterr().out)
    err = capsys.readouterr().err
    assert doc["settings"]["kernels"] is True
    jsonschema = pytest.importorskip("jsonschema")
    schema = json.loads((ROOT / "docs" / "rewrite_summary.schema.json").read_text())
    jsonschema.validate(doc, schema)  # the kernels' forms and the setting are documented
    for layer in doc["layers"]:
        if layer["converted"]:
            assert layer["form_reason"].startswith("predicted")
    code = main(["rewrite", str(TINY_FCN), str(WOODSCAPE_FIXTURE), str(out), "--kernels",
                 "--input-size", "320x241"])
    err = capsys.readouterr().err
    assert "forms: per layer, the fastest predicted by cost model" in err
    rows = [line for line in err.splitlines() if line.startswith("node_Conv")]
    assert rows and all("(predicted " in r for r in rows)


# ---------------------------------------------------------------- networks


@pytest.mark.parametrize("name", ["lraspp_mobilenet_v3_large", "deeplabv3_mobilenet_v3_large"])
def test_the_zoo_with_kernels_equals_its_standard_rewrite(ort_kernels, woodscape, zoo_workdir,
                                                          name):
    _, x, path = zoo.exported(name, "legacy", SMALL, zoo_workdir)
    report = rectonnx.Report()
    mine = rectonnx.rewrite(str(path), woodscape, input_size=SMALL, stretch=True, kernels=True,
                            report=report)
    assert kernel_ops(mine), "no layer took a kernel form"
    standard = rectonnx.rewrite(str(path), woodscape, input_size=SMALL, stretch=True)
    assert len(report.converted) == sum(
        n.op_type == "DeformConv" for n in standard.graph.node if n.name)
    assert agree(standard, mine, {open_session(standard).input_names[0]: x.numpy()}) <= TOL


def with_logits(model: onnx.ModelProto) -> onnx.ModelProto:
    """PP-OCRv4 with its final Sigmoid's input as an output too: the logits are the
    network's output proper (a saturated probability hides differences)."""
    out = model.graph.output[0].name
    sig = next(n for n in model.graph.node if n.output[0] == out)
    assert sig.op_type == "Sigmoid"
    m = onnx.ModelProto()
    m.CopyFrom(model)
    m.graph.output.append(helper.make_tensor_value_info(sig.input[0], TensorProto.FLOAT, None))
    return m


def ppocr_agrees(camera, size: tuple[int, int], runtime: str = "onnxruntime") -> None:
    h, w = size
    knobs = {"input_size": size, "target": runtime, "stretch": True}  # sizes of 32 pixels
    mine = rectonnx.rewrite(str(ppocr_path()), camera, kernels=True, **knobs)
    assert kernel_ops(mine)
    standard = rectonnx.rewrite(str(ppocr_path()), camera, **knobs)
    x = {"x": np.random.default_rng(0).random((1, 3, h, w), dtype=np.float32)}
    a = run(with_logits(standard), x, runtime)
    b = run(with_logits(mine), x, runtime)
    assert relative_error(b[1], a[1]) <= TOL  # the logits
    assert np.abs(b[0] - a[0]).max() <= 1e-3  # probabilities, absolutely (as test_ppocr)


def test_ppocr_with_kernels_equals_its_standard_rewrite(ort_kernels, woodscape):
    ppocr_agrees(woodscape, (128, 160))


@pytest.mark.slow
def test_ppocr_with_kernels_equals_its_standard_rewrite_640x480(ort_kernels, woodscape):
    ppocr_agrees(woodscape, (480, 640))


def test_ppocr_with_kernels_for_openvino_equals_its_standard_rewrite(ov_kernels, woodscape):
    """--target openvino: the channels-last kernels between Transposes, in OpenVINO."""
    ppocr_agrees(woodscape, (128, 160), "openvino")


def random_agrees(seed: int, camera, tmp_path) -> None:
    c = random_cnn.case(seed)
    path = tmp_path / f"random_{seed}.onnx"
    random_cnn.export(c, path)
    knobs = {"input_size": c.size, "stretch": True}
    mine = rectonnx.rewrite(str(path), camera, kernels=True, **knobs)
    standard = rectonnx.rewrite(str(path), camera, **knobs)
    batch = 2 if c.dynamic_batch else 1
    x = np.random.default_rng(seed).random((batch, 3, *c.size), dtype=np.float32)
    assert agree(standard, mine, {"x": x}) <= TOL, "; ".join(c.description)


@pytest.mark.parametrize("seed", [0, 3, 6, 9, 164])  # 0, 3, 6, 9: a dynamic batch of 2
def test_random_cnns_with_kernels_equal_their_standard_rewrites(ort_kernels, woodscape,
                                                                tmp_path, seed):
    random_agrees(seed, woodscape, tmp_path)


@pytest.mark.slow
@pytest.mark.parametrize("seed", [s for s in range(60) if s not in (0, 3, 6, 9)])
def test_random_cnns_with_kernels_equal_their_standard_rewrites_sweep(ort_kernels, woodscape,
                                                                      tmp_path, seed):
    random_agrees(seed, woodscape, tmp_path)


def test_a_rig_at_a_dynamic_batch_with_kernels(ort_kernels, woodscape):
    """Two cameras, one field each; batch 4 (two frames) and 2 from one session."""
    rig = [c.resized(W, H) for c in woodscape_rig(woodscape)[:2]]
    monkey = pytest.MonkeyPatch()
    try:
        for form in forms.KERNEL_FORMULATIONS:
            name = forced(monkey, form)
            mine = rectonnx.rewrite(network(), rig, kernels=True, cost_model=name)
            if form == "RectSample+Conv":  # every layer: the batch needs nothing in-graph
                assert not {n.op_type for n in mine.graph.node} & {"Tile", "Expand"}
            standard = rectonnx.rewrite(network(), rig)
            for batch in (4, 2):
                x = np.random.default_rng(batch).random((batch, 3, H, W), dtype=np.float32)
                assert agree(standard, mine, {"x": x}) <= TOL, (form, batch)
    finally:
        monkey.undo()


def test_a_fleet_model_with_kernels_fed_a_units_offsets(ort_kernels, woodscape, tmp_path):
    """--offsets-input: the kernels take the fed fields (and rebuild their plans when they
    change: a second unit's offsets give that unit's constant rewrite)."""
    cam = woodscape.resized(W, H)
    fleet = rectonnx.rewrite(network(), cam, kernels=True, offsets_input=True)
    assert kernel_ops(fleet)
    other = woodscape_rig(woodscape)[1].resized(W, H)
    sess = open_session(fleet)
    x = np.random.default_rng(2).random((2, 3, H, W), dtype=np.float32)
    for unit in (cam, other, cam):
        feeds = {"x": x, **unit_offsets(fleet, unit, warn=False).arrays}
        ys = list(sess.run(feeds).values())
        ref = run(rectonnx.rewrite(network(), unit), {"x": x})
        assert relative_error(ys[0], ref[0]) <= TOL


@pytest.mark.parametrize("form", [None, *forms.KERNEL_FORMULATIONS])
def test_openvino_runs_a_kernels_model_as_the_standard_one(ov_kernels, camera, monkeypatch,
                                                           form):
    """OpenVINO's own table (None), and each kernel form forced on the layers it takes."""
    knobs = {"cost_model": forced(monkeypatch, form, "openvino")} if form else {}
    mine = rectonnx.rewrite(network(), camera, kernels=True, target="openvino", **knobs)
    assert kernel_ops(mine)
    x = np.random.default_rng(0).random((2, 3, H, W), dtype=np.float32)
    standard = rectonnx.rewrite(network(), camera, target="openvino")
    assert agree(standard, mine, {"x": x}, runtime="openvino",
                 standard_runtime="openvino") <= TOL


def test_openvino_runs_lraspp_with_kernels(ov_kernels, woodscape, zoo_workdir):
    _, x, path = zoo.exported("lraspp_mobilenet_v3_large", "legacy", SMALL, zoo_workdir)
    knobs = {"input_size": SMALL, "stretch": True, "target": "openvino"}
    mine = rectonnx.rewrite(str(path), woodscape, kernels=True, **knobs)
    assert kernel_ops(mine)
    standard = rectonnx.rewrite(str(path), woodscape, **knobs)
    feeds = {open_session(standard).input_names[0]: x.numpy()}
    assert agree(standard, mine, feeds, runtime="openvino") <= TOL


def test_the_torch_reference_with_kernels(ort_kernels, woodscape, tmp_path):
    """rectify_module takes the same keyword: the kernels compute its DeformConvs."""
    torch = pytest.importorskip("torch")
    from rectonnx.reference import rectify_module

    torch.manual_seed(0)
    net = torch.nn.Sequential(torch.nn.Conv2d(3, 8, 3, 2, 1), torch.nn.ReLU(),
                              torch.nn.Conv2d(8, 8, 5, 1, 2, groups=8), torch.nn.ReLU(),
                              torch.nn.Conv2d(8, 4, 3, 1, 1)).eval()
    x = torch.rand(1, 3, H, W)
    path = str(tmp_path / "net.onnx")
    torch.onnx.export(net, (x,), path, dynamo=False, opset_version=17, input_names=["x"])
    cam = woodscape.resized(W, H)
    mine = rectonnx.rewrite(path, cam, kernels=True)
    assert kernel_ops(mine)
    with torch.no_grad():
        ref = rectify_module(net, cam, kernels=True)(x).numpy()
    assert relative_error(run(mine, {"x": x.numpy()})[0], ref) <= TOL


# ---------------------------------------------------------------- check, bench


def test_check_compares_the_kernel_layers_and_catches_tampered_offsets(ort_kernels, woodscape,
                                                                       tmp_path):
    src = tmp_path / "net.onnx"
    onnx.save(network(), src)
    cam = woodscape.resized(W, H)
    out = tmp_path / "k.onnx"
    for form in forms.KERNEL_FORMULATIONS:
        monkey = pytest.MonkeyPatch()
        try:
            name = forced(monkey, form)
            rectonnx.save_model(rectonnx.rewrite(str(src), cam, kernels=True, cost_model=name),
                                out)
            res = rectonnx.check(src, cam, out)
        finally:
            monkey.undo()
        assert res.ok, [i for i in res.items if not i.ok]
        per_layer = [i for i in res.items if i.what.startswith(f"{form} vs")]
        assert {i.name for i in per_layer} == (
            set(FUSED) if form == "RectConv" else {c[0] for c in CONVS if c[6] == 1}
            if form == "mix+RectSum" else {c[0] for c in CONVS})
        assert {"numpy", "torchvision"} <= {w for i in per_layer for w in i.what.split()}
        assert all(i.value <= 1e-5 for i in per_layer)
        grid = [i for i in res.items if i.what.startswith("taps form")]
        assert {i.name for i in grid} == {c[0] for c in CONVS}
    # the offsets of a kernel layer moved: the reproduction and the geometry fail
    bad = onnx.load(out)
    t = next(t for t in bad.graph.initializer if t.name.startswith("rectconv_offsets_k3x3"))
    a = numpy_helper.to_array(t).copy()
    a[:, 0] += 0.5
    t.CopyFrom(numpy_helper.from_array(a, t.name))
    onnx.save(bad, out)
    monkey = pytest.MonkeyPatch()
    try:
        forced(monkey, forms.KERNEL_FORMULATIONS[-1])
        res = rectonnx.check(src, cam, out, use_torch=False)
    finally:
        monkey.undo()
    failed = {i.name for i in res.items if not i.ok}
    assert "offsets" in failed and {"dw3", "dense"} <= failed


@pytest.mark.parametrize("form", forms.KERNEL_FORMULATIONS)
def test_check_of_an_openvino_kernels_model_in_openvino(ov_kernels, woodscape, tmp_path,
                                                       monkeypatch, form):
    """--target openvino: the sampled form's GEMM is a MatMul (group 1) or a 1x1 Conv
    (grouped), the fused and mixed forms' kernels are channels-last between Transposes;
    check reads each as the layer it computes, in OpenVINO."""
    src = tmp_path / "net.onnx"
    onnx.save(network(), src)
    cam = woodscape.resized(W, H)
    name = forced(monkeypatch, form, "openvino")
    out = tmp_path / "k.onnx"
    rectonnx.save_model(rectonnx.rewrite(str(src), cam, kernels=True, target="openvino",
                                         cost_model=name), out)
    model = onnx.load(out)
    ops = [n.op_type for n in model.graph.node]
    kernel = [n for n in model.graph.node if n.domain == "ai.rectonnx"]
    if form == "RectSample+Conv":
        assert ops.count("MatMul") == sum(c[6] == 1 for c in CONVS)  # the group-1 layers
    else:  # channels-last, each between two Transposes
        assert all([a.i for a in n.attribute if a.name == "channels_last"] == [1]
                   for n in kernel if n.op_type != "RectSample")
        assert ops.count("Transpose") >= 2 * sum(n.op_type != "RectSample" for n in kernel)
    res = rectonnx.check(src, cam, out, runtime="openvino", use_torch=False)
    assert res.ok, [i for i in res.items if not i.ok]
    per_layer = {i.name for i in res.items if i.what.startswith(f"{form} vs")}
    assert per_layer == (set(FUSED) if form == "RectConv" else {
        c[0] for c in CONVS if c[6] == 1} if form == "mix+RectSum" else {c[0] for c in CONVS})


def test_check_refuses_a_channels_last_kernel_without_its_transposes(ort_kernels, woodscape,
                                                                    tmp_path, monkeypatch):
    src = tmp_path / "net.onnx"
    onnx.save(network(), src)
    cam = woodscape.resized(W, H)
    name = forced(monkeypatch, "RectConv", "openvino")
    model = rectonnx.rewrite(str(src), cam, kernels=True, target="openvino", cost_model=name)
    g = model.graph
    t = next(n for n in g.node if n.name == f"{DEPTHWISE[0]}/channels_last")
    k = next(n for n in g.node if n.name == DEPTHWISE[0])
    k.input[0] = t.input[0]  # the Transpose to NHWC skipped
    out = tmp_path / "k.onnx"
    onnx.save(model, out)
    with pytest.raises(rectonnx.RectonnxError, match="not between the Transposes"):
        rectonnx.check(src, cam, out, use_torch=False)


def test_bench_times_a_kernels_model_and_its_memory(ort_kernels, tmp_path, capsys):
    out = tmp_path / "k.onnx"
    assert main(["rewrite", str(TINY_FCN), str(WOODSCAPE_FIXTURE), str(out), "--kernels",
                 "--input-size", "160x120", "-q"]) == 0
    assert kernel_ops(onnx.load(out))
    code = main(["bench", str(TINY_FCN), str(out), "--runs", "2", "--warmup", "1",
                 "--input-size", "160x120", "--json", "-q"])
    assert code == 0
    doc = json.loads(capsys.readouterr().out)
    mine = doc["rewritten"]
    assert mine["median_ms"] > 0 and mine["session_mb"] > 0 and mine["peak_rss_mb"] > 0
    assert any(op in mine["ops_ms"] for op in ("RectConv", "RectSample")), mine["ops_ms"]


# ---------------------------------------------------------------- refusals


@pytest.mark.parametrize("knobs,says", [
    ({"target": "tensorrt"}, "not --target tensorrt"),
    ({"target": "portable"}, "not --target portable"),
    ({"form": "tiled"}, "does not combine with --form tiled"),
    ({"form": "auto"}, "does not combine with --form auto"),
    ({"cost_model": forms.DEFAULT_COST_MODEL}, "has no timings of the kernels"),
    ({"kernels": "yes"}, "kernels must be true or false"),
])
def test_combinations_kernels_cannot_hold_are_refused(camera, knobs, says):
    with pytest.raises(RectonnxError, match=says) as e:
        rectonnx.rewrite(network(), camera, **{"kernels": True, **knobs})
    assert "\n" not in str(e.value)


def test_the_cli_refuses_them_in_one_line(tmp_path, capsys):
    out = tmp_path / "k.onnx"
    for extra in (["--target", "tensorrt"], ["--form", "tiled"]):
        code = main(["rewrite", str(TINY_FCN), str(WOODSCAPE_FIXTURE), str(out), "--kernels",
                     *extra])
        err = capsys.readouterr().err.strip().splitlines()
        assert code == 2 and len(err) == 1 and "--kernels" in err[0], err
        assert not out.exists()


def test_kernels_not_built_are_said_at_rewrite_time(tmp_path, monkeypatch, capsys, camera):
    monkeypatch.setenv(kernels.ENV_DIR, str(tmp_path))
    with pytest.raises(RectonnxError, match="rectonnx kernels build") as e:
        rectonnx.rewrite(network(), camera, kernels=True)
    assert str(e.value).startswith("--kernels: onnxruntime cannot load the rectonnx kernels")
    out = tmp_path / "k.onnx"
    code = main(["rewrite", str(TINY_FCN), str(WOODSCAPE_FIXTURE), str(out), "--kernels"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and "rectonnx kernels build" in err[0]
    assert not out.exists()
    rectonnx.rewrite(network(), camera)  # the standard rewrite never needs them


@pytest.mark.parametrize("form", forms.KERNEL_FORMULATIONS)
def test_a_shape_of_a_kernel_output_is_its_run_time_shape(ort_kernels, camera, monkeypatch,
                                                          form):
    """A batch with no name (a legacy export's dynamic axis after some ops): the kernels'
    shape inference gives unknown dims a name of their own, so that onnxruntime never folds a
    Shape of their output to -1 (a Resize sized from it then failed: random CNN seed 18)."""
    name = forced(monkeypatch, form)
    mine = rectonnx.rewrite(network(batch=None), camera, kernels=True, cost_model=name)
    g = mine.graph
    last = next(n for n in reversed(g.node) if n.output[0] == "y").input[0]  # the last layer
    g.node.append(helper.make_node("Shape", [last], ["kernel_shape_out"]))
    g.output.append(helper.make_tensor_value_info("kernel_shape_out", TensorProto.INT64, [4]))
    sess = open_session(mine)
    for batch in (2, 1):
        x = np.random.default_rng(batch).random((batch, 3, H, W), dtype=np.float32)
        got = sess.run({"x": x})
        assert list(got["kernel_shape_out"]) == [batch, *got["y"].shape[1:]], got[
            "kernel_shape_out"]
