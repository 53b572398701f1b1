"""`rectonnx bench` on the quick start's rewrite: the JSON document has its keys, the ratio
is the rewritten median over the original median as reported, the medians are those of the
reported times, the op-type split and the CPU line are there; bad input (a missing file,
models that take different inputs, a dynamic size without --input-size) is one clear error.
No timing is asserted (speed lives in docs/benchmarks.md)."""

from __future__ import annotations

import contextlib
import io
import json
import statistics

import numpy as np
import onnx
import pytest
from onnx import TensorProto as TP
from onnx import helper as oh

from rectonnx.cli import main
from tools.support.common import FIXTURES

TINY = FIXTURES / "tiny_fcn.onnx"
CALIB = FIXTURES / "woodscape_front_FV.json"
KEYS = {"schema", "rectonnx", "runtime", "runtime_version", "threads", "runs", "warmup",
        "order", "inputs", "cpu", "memory", "profile_runs", "original", "rewritten", "ratio"}
MODEL_KEYS = {"path", "file_mb", "median_ms", "q1_ms", "q3_ms", "min_ms", "max_ms",
              "times_ms", "peak_rss_mb", "session_mb", "run_mb", "ops_ms"}


@pytest.fixture(scope="module")
def rewritten(tmp_path_factory):
    out = tmp_path_factory.mktemp("bench") / "tiny_fcn_fisheye.onnx"
    assert main(["rewrite", str(TINY), str(CALIB), str(out), "--input-size", "640x483",
                 "-q"]) == 0
    return out


def _run(args: list[str]) -> tuple[int, str]:
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        rc = main(args)
    return rc, buf.getvalue()


def _check_document(doc: dict, runtime: str, deform_op: str) -> None:
    assert KEYS <= set(doc) and doc["schema"] == 1 and doc["runtime"] == runtime
    assert doc["runs"] == 3 and doc["inputs"] == {"x": [1, 3, 483, 640]}
    assert set(doc["cpu"]) >= {"model", "flags", "cores", "load_average"}
    for what in ("original", "rewritten"):
        m = doc[what]
        assert MODEL_KEYS <= set(m) and len(m["times_ms"]) == 3
        assert m["median_ms"] == pytest.approx(statistics.median(m["times_ms"]), rel=1e-3)
        assert m["min_ms"] <= m["q1_ms"] <= m["median_ms"] <= m["q3_ms"] <= m["max_ms"]
        assert m["peak_rss_mb"] >= m["run_mb"] >= m["session_mb"] > 0
    assert doc["ratio"] == pytest.approx(doc["rewritten"]["median_ms"] /
                                         doc["original"]["median_ms"], rel=1e-9)
    assert deform_op in doc["rewritten"]["ops_ms"] and deform_op not in doc["original"]["ops_ms"]


def test_bench_json_on_the_quick_start(rewritten):
    rc, out = _run(["bench", str(TINY), str(rewritten), "--runs", "3", "--warmup", "1",
                    "--threads", "1", "--json", "-q"])
    assert rc == 0
    doc = json.loads(out)
    _check_document(doc, "onnxruntime", "DeformConv")
    assert doc["threads"] == 1 and doc["warmup"] == 1


def test_bench_table_names_the_cpu_and_the_ratio(rewritten):
    rc, out = _run(["bench", str(TINY), str(rewritten), "--runs", "3", "--no-memory"])
    assert rc == 0
    assert out.splitlines()[1].startswith("cpu: ")
    ratio = float(out.split("ratio (rewritten / original median): ")[1].split()[0])
    rows = {line.split()[0]: float(line.split()[1]) for line in out.splitlines()
            if line.startswith(("original ", "rewritten "))}
    assert ratio == pytest.approx(rows["rewritten"] / rows["original"], rel=0.01)
    assert "DeformConv" in out and "time by op type" in out


def test_bench_in_openvino(rewritten):
    pytest.importorskip("openvino", reason="OpenVINO is not installed (pip install -e "
                                           "'.[openvino]')")
    rc, out = _run(["bench", str(TINY), str(rewritten), "--runs", "3", "--runtime",
                    "openvino", "--json", "-q"])
    assert rc == 0
    _check_document(json.loads(out), "openvino", "DeformableConvolution")


def _other_input(tmp_path, name="image", shape=(1, 3, 483, 640)):
    g = oh.make_graph([oh.make_node("Relu", [name], ["y"])], "g",
                      [oh.make_tensor_value_info(name, TP.FLOAT, list(shape))],
                      [oh.make_tensor_value_info("y", TP.FLOAT, None)])
    path = tmp_path / f"{name}_{'x'.join(map(str, shape))}.onnx"
    onnx.save(oh.make_model(g, opset_imports=[oh.make_opsetid("", 19)]), str(path))
    return path


def test_bad_input_is_one_clear_error(rewritten, tmp_path, capsys):
    cases = [
        ([str(tmp_path / "missing.onnx"), str(rewritten)], "missing.onnx: ONNX model not found"),
        ([str(TINY), str(_other_input(tmp_path))], "take different inputs (['x'] and "
                                                    "['image'])"),
        ([str(rewritten), str(_other_input(tmp_path, "x", (1, 3, 240, 320)))],
         "'x' is FLOAT ?x3x483x640 in the first and FLOAT 1x3x240x320 in the second"),
        ([str(CALIB), str(rewritten)], "woodscape_front_FV.json: not an ONNX model"),
        ([str(_other_input(tmp_path, "x", ("N", 3, "H", "W")))] * 2,
         "has dynamic dims 1x3x?x?; give --input-size WxH"),
        ([str(TINY), str(rewritten), "--runtime", "tvm"], "invalid choice: 'tvm'"),
        ([str(TINY), str(rewritten), "--runs", "0"], "--runs: must be at least 1"),
    ]
    for args, message in cases:
        capsys.readouterr()
        try:
            rc = main(["bench", *args, "--no-memory", "--no-profile"])
        except SystemExit as e:  # a usage error, from argparse
            rc = e.code
        assert rc == 2, args
        err = capsys.readouterr().err
        assert message in err and len(err.strip().splitlines()) == 1, (args, err)


def test_a_dynamic_size_is_fed_at_input_size(tmp_path):
    path = _other_input(tmp_path, "x", ("N", 3, "H", "W"))
    rc, out = _run(["bench", str(path), str(path), "--runs", "1", "--input-size", "64x48",
                    "--json", "-q", "--no-memory", "--no-profile"])
    assert rc == 0 and json.loads(out)["inputs"] == {"x": [1, 3, 48, 64]}


class _Terminal(io.StringIO):
    def isatty(self) -> bool:
        return True


def test_progress_bar_on_a_terminal(rewritten, monkeypatch):
    """On a terminal, stderr shows a bar that ends at every step done (and is cleared)."""
    term = _Terminal()
    monkeypatch.setattr("sys.stderr", term)
    rc, _ = _run(["bench", str(TINY), str(rewritten), "--runs", "2", "--warmup", "0",
                  "--no-memory", "--no-profile"])
    assert rc == 0
    text = term.getvalue()
    # 2 opens, then per model one untimed run and its block of 2 timed runs
    assert "rectonnx: bench [" in text and "] 8/8 run 2/2" in text
    assert text.endswith("\r\033[K")


def _failing_at_run_time(tmp_path):
    """A model every runtime loads but none can run: a Reshape to a shape the input does not
    have."""
    g = oh.make_graph([oh.make_node("Reshape", ["x", "s"], ["y"], name="bad_reshape")], "g",
                      [oh.make_tensor_value_info("x", TP.FLOAT, (1, 3, 8, 8))],
                      [oh.make_tensor_value_info("y", TP.FLOAT, None)],
                      [onnx.numpy_helper.from_array(np.array([5, 7], np.int64), "s")])
    path = tmp_path / "fails.onnx"
    onnx.save(oh.make_model(g, opset_imports=[oh.make_opsetid("", 19)]), str(path))
    return path


@pytest.mark.parametrize("runtime", ["onnxruntime", "openvino"])
def test_bench_refuses_what_it_cannot_run_by_name(runtime, rewritten, tmp_path, capsys):
    """A model that fails at run time, an input with a zero dimension, a 0-byte model file
    and a thread count in the thousands: one line naming the model or the option, exit 2
    (exit 3, or 40 s and a segfault for --threads, before)."""
    if runtime == "openvino":
        pytest.importorskip("openvino", reason="OpenVINO not installed (the [openvino] extra)")
    fails = _failing_at_run_time(tmp_path)
    empty = tmp_path / "empty.onnx"
    empty.write_bytes(b"")
    cases = [
        ([str(fails), str(fails)], f"{fails}: "),  # it fails to open or to run
        ([str(_other_input(tmp_path, "x", (1, 3, 0, 64)))] * 2,
         "input 'x' is 1x3x0x64, with a dimension of 0"),
        ([str(empty), str(rewritten)], "empty.onnx: not an ONNX model (an empty file)"),
        ([str(TINY), str(rewritten), "--threads", "100000"], "--threads 100000: give 1 to"),
    ]
    for args, message in cases:
        capsys.readouterr()
        rc = main(["bench", *args, "--runtime", runtime, "--runs", "1", "--warmup", "0",
                   "--no-memory", "--no-profile"])
        err = capsys.readouterr().err
        assert rc == 2 and message in err and len(err.strip().splitlines()) == 1, (args, err)
        assert "internal error" not in err


def test_bench_feeds_a_rig_model_one_frame_of_its_cameras(tmp_path):
    """A rig model with a dynamic batch (frames x cameras) is fed one frame of its N cameras
    (batch 1 made it fail: exit 3)."""
    from tools.support.toys import rotation_invariant_fcn

    orig, rig = tmp_path / "dyn.onnx", tmp_path / "rig.onnx"
    onnx.save(rotation_invariant_fcn(), str(orig))
    assert main(["rewrite", str(orig), str(CALIB), str(CALIB), str(rig), "--input-size",
                 "64x48", "-q"]) == 0
    rc, out = _run(["bench", str(orig), str(rig), "--runs", "1", "--warmup", "0", "--json",
                    "-q", "--no-memory", "--no-profile"])
    assert rc == 0 and json.loads(out)["inputs"] == {"image": [2, 3, 48, 64]}


def test_bench_file_size_is_the_model_and_its_external_data(rewritten, tmp_path):
    """The file size counts the model and the external-data files it names: not an
    `m.onnx.bak` beside it (50.465 MB for a 0.465 MB model before), and a model whose name
    has glob characters (`x[1].onnx`: 0.0 MB before)."""
    from rectonnx.files import save_model

    model = onnx.load(str(rewritten))
    plain, odd, ext = tmp_path / "m.onnx", tmp_path / "x[1].onnx", tmp_path / "e.onnx"
    save_model(model, plain)
    save_model(model, odd)
    save_model(model, ext, external_data=True)
    (tmp_path / "m.onnx.bak").write_bytes(b"\0" * 5_000_000)
    sizes = {}
    for p in (plain, odd, ext):
        rc, out = _run(["bench", str(TINY), str(p), "--runs", "1", "--warmup", "0", "--json",
                        "-q", "--no-memory", "--no-profile"])
        sizes[p.name] = json.loads(out)["rewritten"]["file_mb"]
    want = round(plain.stat().st_size / 1e6, 3)
    assert sizes["m.onnx"] == want and sizes["x[1].onnx"] == want
    ext_size = ext.stat().st_size + (tmp_path / "e.onnx.data").stat().st_size
    assert sizes["e.onnx"] == round(ext_size / 1e6, 3)
