"""The trace's per-op maps, checked against what each op does according to onnx's reference
evaluator (not against the trace's own formulas, nor the torch reference's).

Probe: feed an image whose value is its row index (or column index). Through an op that
averages its input with positive weights (Conv with a uniform kernel, AveragePool, linear or
cubic Resize), output pixel o then holds the source position it sits at, divided by what a
constant image gives. Slice and Pad copy values, so the probe reads the source index
directly; MaxPool gives the window's last tap, and of the negated probe its first, whose
midpoint is the window centre. Only outputs whose window lies inside the input are compared
(zero padding pulls the border averages off centre). Ops that sample on a staircase (nearest
Resize, ConvTranspose with stride, DepthToSpace) must stay within half an input pixel of the
map; the rest must match it exactly.
"""

from __future__ import annotations

import numpy as np
import onnx
import onnx_ir as ir
import pytest
from onnx import TensorProto, helper
from onnx.reference import ReferenceEvaluator

from rectonnx.geometry.maps import SpatialMap
from rectonnx.graph.prepare import infer_shapes
from rectonnx.graph.trace import trace
from tests.conftest import auto_pads

H, W = 23, 29


def _model(op: str, attrs: dict, consts: list[np.ndarray | None], c_in: int = 1,
           size: tuple[int, int] = (H, W)) -> onnx.ModelProto:
    names = ["x"]
    inits = []
    for i, c in enumerate(consts):
        if c is None:
            names.append("")
            continue
        names.append(f"c{i}")
        inits.append(onnx.numpy_helper.from_array(c, f"c{i}"))
    while names and names[-1] == "":
        names.pop()
    node = helper.make_node(op, names, ["y"], name=f"probe_{op}", **attrs)
    g = helper.make_graph([node], "probe",
                          [helper.make_tensor_value_info("x", TensorProto.FLOAT,
                                                         [1, c_in, *size])],
                          [helper.make_tensor_value_info("y", TensorProto.FLOAT, None)], inits)
    return helper.make_model(g, opset_imports=[helper.make_opsetid("", 19)])


def _traced(model: onnx.ModelProto) -> SpatialMap:
    irm = ir.from_proto(model)
    maps = trace(irm.graph, infer_shapes(irm), irm.graph.inputs[0])
    m = maps["y"]
    assert isinstance(m, SpatialMap), m
    return m


def _run(model: onnx.ModelProto, x: np.ndarray, engine: str = "reference") -> np.ndarray:
    feeds = {"x": x.astype(np.float32)}
    if engine == "reference":
        return ReferenceEvaluator(model).run(None, feeds)[0]
    import onnxruntime as ort

    sess = ort.InferenceSession(model.SerializeToString(), providers=["CPUExecutionProvider"])
    return sess.run(None, feeds)[0]


def _ramps(c: int = 1, size: tuple[int, int] = (H, W)):
    yy, xx = np.meshgrid(np.arange(size[0]), np.arange(size[1]), indexing="ij")

    def rep(a):
        return np.repeat(a[None, None], c, axis=1).astype(np.float64)

    return rep(yy), rep(xx), rep(np.ones(size))


def _positions(model, c_in=1, size=(H, W), ratio=True, engine="reference"):
    """Per output pixel, the source (row, column) the probe reads there (channel mean)."""
    ry, rx, ones = _ramps(c_in, size)
    out_y, out_x = _run(model, ry, engine), _run(model, rx, engine)
    if ratio:
        norm = _run(model, ones, engine)
        with np.errstate(invalid="ignore", divide="ignore"):
            out_y, out_x = out_y / norm, out_x / norm
    return out_y.mean(axis=1)[0], out_x.mean(axis=1)[0]


def _compare(m: SpatialMap, py, px, mask_y, mask_x, tol=1e-4, mean_tol=None):
    """Probed positions against the map: every one within `tol`, and (for staircases,
    whose samples scatter symmetrically about the true centre) on average within
    `mean_tol`."""
    iy, ix = np.arange(py.shape[0]), np.arange(px.shape[1])
    want_y = m.y.scale * iy + m.y.shift
    want_x = m.x.scale * ix + m.x.shift
    ey = py[mask_y, :][:, mask_x] - want_y[mask_y, None]
    ex = px[mask_y, :][:, mask_x] - want_x[None, mask_x]
    assert mask_y.sum() > 0 and mask_x.sum() > 0, "probe has no interior outputs"
    assert np.abs(ey).max() <= tol and np.abs(ex).max() <= tol, (ey, ex)
    if mean_tol is not None:
        assert abs(ey.mean()) <= mean_tol and abs(ex.mean()) <= mean_tol, (ey.mean(), ex.mean())


def _interior(n_out, n_in, k, s, d, p0):
    start = np.arange(n_out) * s - p0
    return (start >= 0) & (start + d * (k - 1) <= n_in - 1)


CONV_CASES = [  # kernel, stride, dilation, pads (y0, x0, y1, x1) or auto_pad, group
    ((3, 3), (1, 1), (1, 1), (1, 1, 1, 1), 1),
    ((5, 2), (2, 3), (1, 2), (0, 3, 2, 1), 1),
    ((7, 1), (3, 1), (2, 1), (4, 0, 1, 0), 1),
    ((4, 6), (1, 2), (3, 1), "SAME_UPPER", 1),
    ((4, 6), (2, 1), (2, 3), "SAME_LOWER", 1),
    ((3, 5), (2, 2), (2, 2), "VALID", 1),
    ((5, 5), (1, 1), (1, 1), (2, 2, 2, 2), 2),  # depthwise (two channels, two groups)
]


@pytest.mark.parametrize("kernel,stride,dil,pads,group", CONV_CASES)
def test_conv_and_pool_windows_sit_at_their_centres(kernel, stride, dil, pads, group):
    """Conv (uniform kernel), AveragePool and MaxPool: every interior output sits at its
    window's centre, for non-square kernels, strides, dilations, asymmetric pads, auto_pad
    SAME_UPPER / SAME_LOWER / VALID and groups."""
    attrs = {"kernel_shape": list(kernel), "strides": list(stride), "dilations": list(dil)}
    if isinstance(pads, str):
        attrs["auto_pad"] = pads
        py = auto_pads(pads, kernel[0], stride[0], dil[0], H)
        px = auto_pads(pads, kernel[1], stride[1], dil[1], W)
        p = (py[0], px[0])
    else:
        attrs["pads"] = list(pads)
        p = (pads[0], pads[1])
    c = group
    w = np.full((c, c // group, *kernel), 1.0, np.float32)
    conv = _model("Conv", {**attrs, "group": group}, [w], c_in=c)
    m = _traced(conv)
    pos_y, pos_x = _positions(conv, c_in=c)
    my = _interior(pos_y.shape[0], H, kernel[0], stride[0], dil[0], p[0])
    mx = _interior(pos_x.shape[1], W, kernel[1], stride[1], dil[1], p[1])
    _compare(m, pos_y, pos_x, my, mx)
    if dil == (1, 1):
        avg = _model("AveragePool", attrs, [])
        _compare(_traced(avg), *_positions(avg), my, mx)
    if isinstance(pads, str) and pads != "VALID" and dil != (1, 1):
        return  # dilated SAME pooling: onnxruntime ignores auto_pad, the reference is off by
        # one row for SAME_LOWER; only Conv (rewritten to explicit pads) is checked
    mp = _model("MaxPool", attrs, [])
    ry, rx, _ = _ramps()
    mid_y = (_run(mp, ry) - _run(mp, -ry)) / 2
    mid_x = (_run(mp, rx) - _run(mp, -rx)) / 2
    _compare(_traced(mp), mid_y[0, 0], mid_x[0, 0], my, mx)


RESIZE_CTMS = ["half_pixel", "half_pixel_symmetric", "pytorch_half_pixel", "align_corners",
               "asymmetric", "tf_crop_and_resize"]


@pytest.mark.parametrize("ctm", RESIZE_CTMS)
@pytest.mark.parametrize("how", ["scales", "sizes"])
@pytest.mark.parametrize("mode", ["linear", "cubic", "nearest"])
def test_resize_maps_follow_every_coordinate_transformation_mode(ctm, how, mode):
    """Resize by scales (non-integer, different per axis) or by sizes: linear and cubic
    outputs sit exactly where the map says; nearest ones within half an input pixel.

    With a non-integer scale, align_corners and tf_crop_and_resize divide by the output
    length: onnxruntime (and torch) take the integer length, onnx's reference evaluator
    scale x input length. The map follows onnxruntime, which runs the rewritten models, so
    those cases are probed there."""
    roi = np.array([0, 0, 0.1, 0.2, 1, 1, 0.8, 0.9], np.float32) if \
        ctm == "tf_crop_and_resize" else None
    if how == "scales":
        scales = np.array([1, 1, 2.5, 1.7], np.float32)
        consts = [roi, scales]
    else:
        consts = [roi, None, np.array([1, 1, 41, 60], np.int64)]
    attrs = {"mode": mode, "coordinate_transformation_mode": ctm}
    if mode == "nearest":
        attrs["nearest_mode"] = "round_prefer_floor"
    if mode == "cubic":
        attrs["cubic_coeff_a"] = -0.5  # the cubic kernel that reproduces a ramp exactly
    model = _model("Resize", attrs, consts)
    m = _traced(model)
    engine = "ort" if how == "scales" and ctm in ("align_corners", "tf_crop_and_resize") \
        else "reference"
    pos_y, pos_x = _positions(model, engine=engine)
    iy, ix = np.arange(pos_y.shape[0]), np.arange(pos_x.shape[1])
    reach = 2 if mode == "cubic" else 1  # neighbours a sample reads on either side
    want_y, want_x = m.y.scale * iy + m.y.shift, m.x.scale * ix + m.x.shift
    my = (want_y >= reach) & (want_y <= H - 1 - reach)
    mx = (want_x >= reach) & (want_x <= W - 1 - reach)
    _compare(m, pos_y, pos_x, my, mx, tol=0.5 + 1e-6 if mode == "nearest" else 1e-4)


@pytest.mark.parametrize("k,s,p,d", [(2, 2, 0, 1), (3, 2, 1, 1), (4, 2, 1, 1), (3, 1, 1, 2),
                                     (5, 3, 2, 1)])
def test_conv_transpose_map_within_half_an_input_pixel(k, s, p, d):
    """ConvTranspose with a uniform kernel: each interior output's contributing inputs are
    centred within half an input pixel of the map, on average on it (exactly on it
    without stride)."""
    w = np.ones((1, 1, k, k), np.float32)
    model = _model("ConvTranspose", {"kernel_shape": [k, k], "strides": [s, s],
                                     "pads": [p, p, p, p], "dilations": [d, d]}, [w])
    m = _traced(model)
    pos_y, pos_x = _positions(model)
    # interior: every tap that lands on this output reads an input inside the image
    n_out_y, n_out_x = pos_y.shape[0], pos_x.shape[1]

    def interior(n_out, n_in):
        o = np.arange(n_out)[:, None] + p - np.arange(k)[None] * d
        hit = o % s == 0
        i = o // s
        return np.all(~hit | ((i >= 0) & (i <= n_in - 1)), axis=1) & hit.any(axis=1)

    tol = 1e-4 if s == 1 else 0.5 + 1e-6
    _compare(m, pos_y, pos_x, interior(n_out_y, H), interior(n_out_x, W), tol=tol,
             mean_tol=0.05)


@pytest.mark.parametrize("starts,ends,axes,steps", [
    ([2, 3], [20, 25], [2, 3], [1, 1]),
    ([-5, 1], [-1, 1000], [2, 3], [1, 3]),
    ([20, 27], [1, 2], [2, 3], [-2, -1]),
    ([4], [-4], [-1], [2]),
])
def test_slice_map_is_the_source_index(starts, ends, axes, steps):
    """Slice (negative starts, clamped ends, negative steps, negative axes) copies: each
    output holds exactly the source index its map gives."""
    consts = [np.array(v, np.int64) for v in (starts, ends, axes, steps)]
    model = _model("Slice", {}, consts)
    m = _traced(model)
    pos_y, pos_x = _positions(model, ratio=False)
    _compare(m, pos_y, pos_x, np.ones(pos_y.shape[0], bool), np.ones(pos_x.shape[1], bool))


@pytest.mark.parametrize("pads", [[0, 0, 2, 3, 0, 0, 1, 4], [0, 0, -2, 1, 0, 0, 3, -3]])
@pytest.mark.parametrize("mode", ["constant", "reflect", "edge"])
def test_pad_map_shifts_by_the_leading_pads(pads, mode):
    """Pad (also negative pads, which crop): outputs copied from the input hold the source
    index the map gives (negative pads probed on onnxruntime: the reference refuses them)."""
    model = _model("Pad", {"mode": mode}, [np.array(pads, np.int64)])
    m = _traced(model)
    engine = "ort" if min(pads) < 0 else "reference"
    pos_y, pos_x = _positions(model, ratio=False, engine=engine)
    iy, ix = np.arange(pos_y.shape[0]), np.arange(pos_x.shape[1])
    my = (iy - pads[2] >= 0) & (iy - pads[2] < H)
    mx = (ix - pads[3] >= 0) & (ix - pads[3] < W)
    _compare(m, pos_y, pos_x, my, mx)


def test_space_to_depth_and_depth_to_space():
    """SpaceToDepth: the block's centre, exactly; DepthToSpace: within half an input pixel,
    on average on the map."""
    model = _model("SpaceToDepth", {"blocksize": 3}, [], size=(21, 27))
    m = _traced(model)
    pos_y, pos_x = _positions(model, size=(21, 27))
    _compare(m, pos_y, pos_x, np.ones(7, bool), np.ones(9, bool))
    model = _model("DepthToSpace", {"blocksize": 2}, [], c_in=4, size=(5, 7))
    m = _traced(model)
    pos_y, pos_x = _positions(model, c_in=4, size=(5, 7))
    _compare(m, pos_y, pos_x, np.ones(10, bool), np.ones(14, bool), tol=0.5 + 1e-6,
             mean_tol=1e-6)
