"""One rectified layer as ONNX models (test helper, not a test module): the kernels' ops
(RectConv, or RectSample + a 1x1 Conv) with constant offsets, and the references they are
held to: onnxruntime's own DeformConv fed the dense, batch-expanded offsets, and
torchvision's deform_conv2d (float64)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper

from rectonnx.geometry.kernels import upsample_align_corners
from rectonnx.graph.kernel_ops import DOMAIN, DOMAIN_VERSION

TOL = 1e-4  # of the output's scale


@dataclass
class Layer:
    """A layer's geometry, weights and per-camera offsets (random, seeded)."""

    c: int
    o: int
    h: int
    w: int
    kernel: tuple[int, int]
    stride: tuple[int, int] = (1, 1)
    dilation: tuple[int, int] = (1, 1)
    pads: tuple[int, int, int, int] = (1, 1, 1, 1)  # top, left, bottom, right
    group: int = 1
    cameras: int = 1
    coarse: bool = False  # offsets stored on a coarse grid (upsample_offsets=1)
    spread: float = 1.5  # offsets' scale, input pixels (large: taps off the border)
    bias: bool = True
    seed: int = 0

    def __post_init__(self):
        kh, kw = self.kernel
        self.out_h = (self.h + self.pads[0] + self.pads[2] - self.dilation[0] * (kh - 1) - 1) \
            // self.stride[0] + 1
        self.out_w = (self.w + self.pads[1] + self.pads[3] - self.dilation[1] * (kw - 1) - 1) \
            // self.stride[1] + 1
        rng = np.random.default_rng(self.seed)
        self.weight = rng.standard_normal((self.o, self.c // self.group, kh, kw)).astype(np.float32)
        self.b = rng.standard_normal(self.o).astype(np.float32) if self.bias else None
        k2 = 2 * kh * kw
        hc, wc = ((max(2, (self.out_h + 3) // 4), max(2, (self.out_w + 3) // 4)) if self.coarse
                  else (self.out_h, self.out_w))
        # smooth fields plus noise: every tap moves differently, some far
        yy, xx = np.meshgrid(np.linspace(-1, 1, hc), np.linspace(-1, 1, wc), indexing="ij")
        base = rng.standard_normal((self.cameras, k2, 1, 1)) * (yy + xx ** 2)[None, None]
        noise = rng.standard_normal((self.cameras, k2, hc, wc)) * 0.3
        self.field = (self.spread * (base + noise)).astype(np.float32)

    @property
    def taps(self) -> int:
        return self.kernel[0] * self.kernel[1]

    def dense(self) -> np.ndarray:
        """(cameras, 2K, Ho, Wo): the field as the kernel samples it."""
        if not self.coarse:
            return self.field
        return np.stack([upsample_align_corners(f, (self.out_h, self.out_w))
                         for f in self.field])

    def batched(self, batch: int) -> np.ndarray:
        """Dense offsets for a batch: element b is camera b % cameras."""
        d = self.dense()
        return np.ascontiguousarray(d[np.arange(batch) % self.cameras])

    def input(self, batch: int, seed: int = 1) -> np.ndarray:
        return np.random.default_rng(seed).standard_normal(
            (batch, self.c, self.h, self.w)).astype(np.float32)

    def attrs(self) -> dict:
        return {"kernel_shape": list(self.kernel), "strides": list(self.stride),
                "dilations": list(self.dilation), "pads": list(self.pads)}


# the layer shapes every op is tested on (onnxruntime and OpenVINO)
LAYERS = {
    "depthwise 3x3": Layer(24, 24, 31, 45, (3, 3), group=24),
    "depthwise 5x5 coarse": Layer(40, 40, 23, 29, (5, 5), pads=(2, 2, 2, 2), group=40,
                                  coarse=True),
    "depthwise strided dilated asymmetric": Layer(13, 13, 17, 21, (3, 3), stride=(2, 1),
                                                  dilation=(2, 2), pads=(2, 1, 0, 3), group=13),
    "depthwise x2 multiplier": Layer(6, 12, 15, 16, (3, 3), group=6),
    "grouped": Layer(16, 32, 14, 15, (3, 3), group=4),
    "dense 3x3": Layer(16, 24, 19, 25, (3, 3)),
    "stem 7x7 stride 2": Layer(3, 16, 47, 63, (7, 7), stride=(2, 2), pads=(3, 3, 3, 3),
                               coarse=True),
    "stem asymmetric 4x3": Layer(3, 8, 20, 17, (4, 3), stride=(2, 2), pads=(1, 1, 2, 1)),
    "four channels, outputs left over a vector": Layer(4, 19, 13, 17, (3, 3)),
    "taps off the border": Layer(8, 8, 12, 12, (3, 3), group=8, spread=30.0),
    "one-row map": Layer(4, 4, 1, 9, (3, 3), group=4),
    "rig of 2 cameras": Layer(16, 16, 21, 22, (5, 5), pads=(2, 2, 2, 2), group=16, cameras=2,
                              coarse=True),
    "rig of 3, dense": Layer(5, 7, 11, 13, (3, 3), cameras=3),
    "no bias": Layer(8, 8, 9, 11, (3, 3), group=8, bias=False),
    # past 128 channels the depthwise loop takes bands of 64 (the last one narrower)
    "wide depthwise, channel bands": Layer(200, 200, 9, 11, (5, 5), pads=(2, 2, 2, 2),
                                           group=200, coarse=True),
}


def _model(nodes, inputs, inits, extra_opset: bool = True) -> onnx.ModelProto:
    graph = helper.make_graph(nodes, "layer", inputs,
                              [helper.make_tensor_value_info("y", TensorProto.FLOAT, None)],
                              inits)
    ops = [helper.make_opsetid("", 19)]
    if extra_opset:
        ops.append(helper.make_opsetid(DOMAIN, DOMAIN_VERSION))
    return helper.make_model(graph, opset_imports=ops)


def x_input(layer: Layer, batch: int | str = "N"):
    return helper.make_tensor_value_info("x", TensorProto.FLOAT,
                                         [batch, layer.c, layer.h, layer.w])


def rect_conv(layer: Layer, batch: int | str = "N", offsets_input: bool = False,
              **override) -> onnx.ModelProto:
    """x -> RectConv(x, W, offsets[, B]) with the offsets constant (or a model input)."""
    inits = [numpy_helper.from_array(layer.weight, "W")]
    ins = ["x", "W", "offsets"]
    if layer.b is not None:
        inits.append(numpy_helper.from_array(layer.b, "B"))
        ins.append("B")
    inputs = [x_input(layer, batch)]
    if offsets_input:
        inputs.append(helper.make_tensor_value_info("offsets", TensorProto.FLOAT,
                                                    list(layer.field.shape)))
    else:
        inits.append(numpy_helper.from_array(layer.field, "offsets"))
    attrs = {**layer.attrs(), "group": layer.group, "offset_group": 1,
             "upsample_offsets": int(layer.coarse), **override}
    node = helper.make_node("RectConv", ins, ["y"], name="layer", domain=DOMAIN, **attrs)
    return _model([node], inputs, inits)


def rect_sample(layer: Layer, batch: int | str = "N") -> onnx.ModelProto:
    """x -> RectSample(x, offsets) -> Conv 1x1 with the weight as (O, C/g * K, 1, 1)."""
    w2 = layer.weight.reshape(layer.o, -1, 1, 1)
    inits = [numpy_helper.from_array(w2, "W2"), numpy_helper.from_array(layer.field, "offsets")]
    conv_in = ["taps", "W2"]
    if layer.b is not None:
        inits.append(numpy_helper.from_array(layer.b, "B"))
        conv_in.append("B")
    sample = helper.make_node("RectSample", ["x", "offsets"], ["taps"], name="layer/sample",
                              domain=DOMAIN, **layer.attrs(), offset_group=1,
                              upsample_offsets=int(layer.coarse))
    conv = helper.make_node("Conv", conv_in, ["y"], name="layer", kernel_shape=[1, 1],
                            group=layer.group)
    return _model([sample, conv], [x_input(layer, batch)], inits)


def deform_conv(layer: Layer) -> onnx.ModelProto:
    """onnxruntime's DeformConv with the dense offsets as an input (fed batch-expanded)."""
    inits = [numpy_helper.from_array(layer.weight, "W")]
    ins = ["x", "W", "offsets"]
    if layer.b is not None:
        inits.append(numpy_helper.from_array(layer.b, "B"))
        ins.append("B")
    node = helper.make_node("DeformConv", ins, ["y"], name="layer", **layer.attrs(),
                            group=layer.group, offset_group=1)
    inputs = [x_input(layer), helper.make_tensor_value_info(
        "offsets", TensorProto.FLOAT, ["N", 2 * layer.taps, layer.out_h, layer.out_w])]
    return _model([node], inputs, inits, extra_opset=False)


def run_deform_conv(layer: Layer, x: np.ndarray) -> np.ndarray:
    import onnxruntime as ort

    sess = ort.InferenceSession(deform_conv(layer).SerializeToString(),
                                providers=["CPUExecutionProvider"])
    return sess.run(None, {"x": x, "offsets": layer.batched(len(x))})[0]


def run_torch(layer: Layer, x: np.ndarray) -> np.ndarray:
    from rectonnx.verify.deform_conv import torch_deform_conv

    out = torch_deform_conv(x, layer.weight, layer.batched(len(x)), layer.b, layer.stride,
                            layer.pads, layer.dilation, layer.group, 1, None)
    assert out is not None, "torch / torchvision are test dependencies"
    return out
