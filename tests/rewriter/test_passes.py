"""The rewrite as a sequence of passes (rewriter/passes.py): each pass says what it did in the
report; the model file is read once; the plan changes nothing in the graph; the report and the
warnings come back with the result (no process-global warnings state); the API refuses the
cameras the command line refuses; the settings that change the output are recorded, and
`check` reads them back."""

from __future__ import annotations

import builtins
import io
import json
import warnings
from pathlib import Path

import numpy as np
import onnx
import onnx_ir as ir
import pytest
from onnx import TensorProto, helper

import rectonnx
import rectonnx.cli
from rectonnx import RectonnxError
from rectonnx.rewriter import rewrite_model
from rectonnx.rewriter.passes import PASSES, PlanNodes, Trace, run_passes
from rectonnx.rewriter.pipeline import start
from rectonnx.settings import Settings
from tools.support.common import FIXTURES

MODEL = FIXTURES / "tiny_fcn.onnx"
CALIB = FIXTURES / "woodscape_front_FV.json"
SIZE = (60, 80)  # 1280x966 at 1/16, rounded


@pytest.fixture(scope="module")
def camera():
    return rectonnx.load_camera(CALIB)


def test_every_pass_says_what_it_did_in_order(camera):
    result = rewrite_model(MODEL, camera, input_size=SIZE)
    names = [p.name for p in result.report.passes]
    assert names == [cls.name for cls in PASSES]
    by = {p.name: p for p in result.report.passes}
    assert by["lower-convs"].changed and by["lower-convs"].what == "2 of 2 planned rectified"
    # the 1x1 classifier is a candidate that is not planned; its linear Resize is planned
    # and kept by the Resize rule's own conditions
    assert not by["plan"].changed and by["plan"].what == "3 of 4 candidates planned"
    assert not by["lower-ops"].changed and by["lower-ops"].what == "0 of 1 planned rectified"
    assert not by["target"].changed and not by["fleet-inputs"].changed
    assert by["provenance"].changed
    assert {"name", "changed", "what"} <= set(result.report.as_dict()["passes"][0])


def test_the_plan_changes_nothing_in_the_graph(camera):
    """After the plan (every rule has decided) the graph is the prepared graph, node for
    node: the decisions are made before anything changes."""
    rw = start(MODEL, camera, SIZE, Settings.build())
    run_passes(rw, PASSES[:PASSES.index(Trace)])
    before = ir.to_proto(rw.model).SerializeToString()
    run_passes(rw, [Trace, PlanNodes])
    assert ir.to_proto(rw.model).SerializeToString() == before
    assert len(rw.planned) == 3 and not rw.report.converted


def test_the_model_file_is_read_once(camera, tmp_path, monkeypatch):
    """rewrite reads the model's bytes once, `--orientation auto` included (its measurement
    and the fleet key use the same bytes); only onnxruntime opens the file itself, for the
    measurement's session."""
    path = tmp_path / "m.onnx"
    path.write_bytes(MODEL.read_bytes())
    monkeypatch.setenv("RECTONNX_CACHE_DIR", str(tmp_path / "cache"))
    opened = []
    real_open, real_io_open = builtins.open, io.open

    def counting(real):
        def open_(file, *a, **k):
            if Path(str(file)) == path:
                opened.append(file)
            return real(file, *a, **k)
        return open_

    monkeypatch.setattr(builtins, "open", counting(real_open))
    monkeypatch.setattr(io, "open", counting(real_io_open))
    rewrite_model(path, camera, input_size=SIZE, orientation="auto", offsets_input=True,
                  ops="conv")
    assert len(opened) == 1


def test_warnings_come_with_the_result_and_the_api_emits_them(camera):
    """A Conv whose weight is computed in the graph stays a Conv: the warning is in the
    result's report (nothing emitted), and `rewrite` emits the same text as a warning."""
    x = helper.make_tensor_value_info("x", TensorProto.FLOAT, [1, 3, *SIZE])
    scale = helper.make_tensor_value_info("scale", TensorProto.FLOAT, [1])  # fed at run time
    y = helper.make_tensor_value_info("y", TensorProto.FLOAT, None)
    w = onnx.numpy_helper.from_array(np.ones((4, 3, 3, 3), np.float32), "w")
    nodes = [helper.make_node("Conv", ["x", "w"], ["a"], name="fixed", pads=[1] * 4),
             helper.make_node("Mul", ["w", "scale"], ["w_scaled"], name="scaled_weight"),
             helper.make_node("Conv", ["x", "w_scaled"], ["b"], name="dynamic", pads=[1] * 4),
             helper.make_node("Add", ["a", "b"], ["y"], name="sum")]
    g = helper.make_graph(nodes, "g", [x, scale], [y], [w])
    model = helper.make_model(g, opset_imports=[helper.make_opsetid("", 19)])
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # rewrite_model emits nothing
        result = rewrite_model(model, camera.resized(SIZE[1], SIZE[0]))
    (text,) = [w for w in result.report.warnings if "'dynamic'" in w]
    assert "left as it is: its weight is not a constant" in text
    with pytest.warns(UserWarning) as caught:
        rectonnx.rewrite(model, camera.resized(SIZE[1], SIZE[0]))
    assert text in [str(w.message) for w in caught]


@pytest.mark.parametrize("knobs,input_size,match", [
    ({"crop": (1200, 0, 200, 200)}, None, r"--crop 1200,0,200,200 is not inside the 1280x966"),
    ({}, (60, 120), r"--input-size 120x60 \(aspect 2.000\) is not a resize of the 1280x966"),
])
def test_the_api_refuses_the_cameras_the_cli_refuses(camera, tmp_path, capsys, knobs,
                                                     input_size, match):
    with pytest.raises(RectonnxError, match=match):
        rectonnx.rewrite(MODEL, camera, input_size=input_size, **knobs)
    argv = ["rewrite", str(MODEL), str(CALIB), str(tmp_path / "o.onnx")]
    if "crop" in knobs:
        argv += ["--crop", ",".join(map(str, knobs["crop"]))]
    if input_size:
        argv += ["--input-size", f"{input_size[1]}x{input_size[0]}"]
    assert rectonnx.cli.main(argv) == 2
    assert "error:" in capsys.readouterr().err
    # the same size, said to be an uneven resize, is taken
    if input_size:
        model = rectonnx.rewrite(MODEL, camera, input_size=input_size, stretch=True)
        settings = json.loads({p.key: p.value for p in model.metadata_props}
                              ["rectonnx.settings"])
        assert settings["stretch"] is True


def test_a_side_rounded_to_whole_pixels_is_a_uniform_resize(camera):
    """1280x966 at 1/16 is 80x60.4: 80x61 is 1.03% off the camera's aspect ratio, within a
    pixel's rounding, and taken; 80x63 is not."""
    rectonnx.rewrite(MODEL, camera, input_size=(61, 80))
    with pytest.raises(RectonnxError, match="is not a resize"):
        rectonnx.rewrite(MODEL, camera, input_size=(63, 80))


def test_output_changing_constants_are_settings_recorded_and_checked(camera, tmp_path):
    """interp_tolerance 0 stores every layer's field dense (step 1); the setting is in the
    model's metadata, and `check` reproduces the rewrite from it (a default tolerance
    would store coarser fields and fail the reproduction)."""
    report = rectonnx.Report()
    model = rectonnx.rewrite(MODEL, camera, input_size=SIZE, interp_tolerance=0.0,
                             report=report)
    assert {r.offsets_step for r in report.converted} == {1}
    recorded = json.loads({p.key: p.value for p in model.metadata_props}["rectonnx.settings"])
    for name in ("interp_tolerance", "max_field_bytes", "max_tiled_bytes", "cost_model",
                 "tiled_margin", "fleet_margin", "max_table_bytes", "max_column_bytes",
                 "fused_max_samples", "fused_max_weight_bytes", "fold_epilogue"):
        assert name in recorded, name
    assert recorded["interp_tolerance"] == 0.0
    out = tmp_path / "dense.onnx"
    rectonnx.save_model(model, out)
    result = rectonnx.check(MODEL, camera, out, use_torch=False)
    assert result.ok, [i for i in result.items if not i.ok]
    default = rectonnx.rewrite(MODEL, camera, input_size=SIZE)
    assert default.SerializeToString() != model.SerializeToString()


@pytest.mark.parametrize("knob,value", [("interp_tolerance", -1), ("max_field_bytes", 0),
                                        ("max_tiled_bytes", 1.5), ("cost_model", "mine"),
                                        ("tiled_margin", 0), ("fleet_margin", 0),
                                        ("stretch", "yes"), ("max_table_bytes", 0),
                                        ("max_column_bytes", 2.5),
                                        ("fused_max_samples", -1),
                                        ("fused_max_weight_bytes", True),
                                        ("fold_epilogue", "no")])
def test_bad_values_of_the_new_settings_are_refused_naming_them(camera, knob, value):
    with pytest.raises(RectonnxError, match=knob):
        rectonnx.rewrite(MODEL, camera, input_size=SIZE, **{knob: value})
