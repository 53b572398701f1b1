"""Settings (rectonnx/settings.py): one dataclass for every knob, checked the same way from
the API, the command line and a model's metadata."""

from __future__ import annotations

import json

import pytest

from rectonnx import RectonnxError, Settings
from rectonnx.settings import DEFAULT_OPS, parse_ops


def test_metadata_round_trip_keeps_every_knob():
    s = Settings.build(include="backbone", orientation="image", scale=0.9, ops="all",
                       min_offset=0.25, depthwise=False, crop=(10, 20, 300, 200),
                       up=(0.0, -1.0, 0.0), pool_sampling="bilinear", transpose_form="push",
                       upsample_anchor="block", ops_formulation="gather",
                       mixed_max_ratio=0.5, mixed_max_bytes=1 << 20)
    text = s.to_metadata((121, 160), "kb4")
    back, size = Settings.from_metadata(text)
    assert back == s and size == (121, 160)
    doc = json.loads(text)
    assert doc["input_size"] == [160, 121] and doc["camera_model"] == "kb4"
    assert set(doc) - {"input_size", "camera_model"} == set(s.as_dict())


def test_a_file_from_before_a_knob_existed_reads_as_it_was_written():
    """Keys added later take the behaviour of the release that wrote the file: no `ops`
    key means Convs only (the first releases), no `fold_epilogue` nothing folded after a
    RectConv, no crop, the default forms."""
    old = json.dumps({"input_size": [64, 48], "include": None, "exclude": None,
                      "orientation": "up", "scale": 1.0, "camera_model": "radial_poly"})
    s, size = Settings.from_metadata(old)
    assert s.ops == ("conv",) and s.crop is None and s.transpose_form == "pull"
    assert s.fold_epilogue is False and Settings().fold_epilogue is True
    assert size == (48, 64)


@pytest.mark.parametrize("field,value", [
    ("scale", "big"), ("scale", 0), ("min_offset", "x"), ("min_offset", -1), ("ops", 5),
    ("ops", ["conv", 3]), ("ops", "cnv"), ("include", 5), ("include", "("),
    ("depthwise", "false"), ("depthwise", 1), ("orientation", "down"), ("crop", [1, 2, 3]),
    ("crop", [0, 0, -5, 5]), ("up", [0, 0, 0]), ("up", "1,0,0"), ("transpose_form", "x"),
    ("mixed_max_bytes", 1.5), ("pool_sampling", None)])
def test_tampered_metadata_is_refused_naming_the_field(field, value):
    doc = {"input_size": [64, 48], "camera_model": "radial_poly", field: value}
    with pytest.raises(RectonnxError, match=f"field '{field}'"):
        Settings.from_metadata(json.dumps(doc))


@pytest.mark.parametrize("text,what", [
    ("not json", "not JSON"), ("[1, 2]", "JSON object"),
    ('{"camera_model": "x"}', "input_size"), ('{"input_size": [64, "48"]}', "input_size"),
    ('{"input_size": [64, 48], "turbo": true}', "unknown field")])
def test_unreadable_metadata_is_refused(text, what):
    with pytest.raises(RectonnxError, match=what):
        Settings.from_metadata(text)


def test_unknown_keywords_are_refused():
    with pytest.raises(RectonnxError, match="unknown setting"):
        Settings.build(scael=2.0)


def test_parse_ops():
    assert parse_ops(None) == DEFAULT_OPS
    assert parse_ops("resize, conv") == ("conv", "resize")  # canonical order
    assert parse_ops(["all"]) == ("conv", "pool", "convtranspose", "resize")
    with pytest.raises(RectonnxError, match="'all' stands alone"):
        parse_ops("conv,all")


def test_selected_searches_every_name():
    s = Settings.build(include="backbone", exclude="layer4")
    assert s.selected("node_Conv_12", "backbone.layer1.0.conv1")
    assert not s.selected("node_Conv_13", "backbone.layer4.0.conv1")
    assert not s.selected("node_Conv_14", "")
    assert Settings().selected("")


def test_the_json_schema_documents_every_setting():
    """docs/rewrite_summary.schema.json lists each field `rewrite --json` prints in settings."""
    from tools.support.common import ROOT

    schema = json.loads((ROOT / "docs" / "rewrite_summary.schema.json").read_text())
    documented = set(schema["properties"]["settings"]["properties"])
    # besides the knobs: what the report adds (a rig's cameras, a fleet model's key)
    assert documented == set(Settings().as_dict()) | {"input_size", "camera_model", "cameras",
                                                      "fleet_key"}
