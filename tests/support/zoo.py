"""The torchvision zoo for the equivalence tests: random weights with non-trivial
normalisation statistics, exported by either exporter, rewritten, and compared with the torch
reference. Shared by tests/reference/test_zoo.py and tools/run_zoo.py (not a test module itself).
"""

from __future__ import annotations

import time
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torchvision
from torch import nn

SEGMENTATION = ("fcn_resnet50", "fcn_resnet101", "deeplabv3_resnet50",
                "deeplabv3_mobilenet_v3_large", "lraspp_mobilenet_v3_large")
MODELS = SEGMENTATION + ("fcos_resnet50_fpn",)
EXPORTERS = ("dynamo", "legacy")
TOL = 1e-4  # of the output's scale


def randomize_norms(module: nn.Module, seed: int = 0) -> None:
    """Non-trivial BatchNorm statistics and affine parameters, and non-trivial GroupNorm
    affine parameters: the defaults would hide errors in the normalisations' layout."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for m in module.modules():
            if isinstance(m, nn.BatchNorm2d):
                n = m.num_features
                m.running_mean.copy_(torch.rand(n, generator=g) - 0.5)
                m.running_var.copy_(torch.rand(n, generator=g) + 0.5)
            if isinstance(m, nn.BatchNorm2d | nn.GroupNorm) and m.weight is not None:
                n = m.weight.numel()
                m.weight.copy_(torch.rand(n, generator=g) + 0.5)
                m.bias.copy_(torch.rand(n, generator=g) - 0.5)


class SegOut(nn.Module):
    """A segmentation model's 'out' map (torchvision returns a dict)."""

    def __init__(self, net: nn.Module):
        super().__init__()
        self.net = net

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(x)["out"]


class FcosMaps(nn.Module):
    """FCOS backbone + FPN + head, up to the head's per-level maps (class logits, box
    regression, centerness). The head's flattening, box decoding and NMS stay outside."""

    def __init__(self, net: nn.Module):
        super().__init__()
        self.backbone = net.backbone
        self.cls = net.head.classification_head
        self.reg = net.head.regression_head

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, ...]:
        outs = []
        for f in self.backbone(x).values():
            c = self.cls.conv(f)
            r = self.reg.conv(f)
            outs += [self.cls.cls_logits(c), nn.functional.relu(self.reg.bbox_reg(r)),
                     self.reg.bbox_ctrness(r)]
        return tuple(outs)


def build(name: str, seed: int = 0) -> nn.Module:
    torch.manual_seed(seed)
    if name == "fcos_resnet50_fpn":
        net = torchvision.models.detection.fcos_resnet50_fpn(weights=None, weights_backbone=None,
                                                             num_classes=91)
        wrapped: nn.Module = FcosMaps(net)
    else:
        fn = getattr(torchvision.models.segmentation, name)
        wrapped = SegOut(fn(weights=None, weights_backbone=None, num_classes=21,
                            aux_loss=False))
    randomize_norms(wrapped, seed)
    return wrapped.eval()


def export(net: nn.Module, x: torch.Tensor, path: Path, exporter: str) -> Path:
    """Export with the dynamo exporter (opset 20) or the legacy TorchScript exporter
    (opset 17, so that the pass's opset upgrade is exercised too)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        if exporter == "dynamo":
            torch.onnx.export(net, (x,), str(path), dynamo=True, opset_version=20,
                              verbose=False)
        elif exporter == "legacy":
            torch.onnx.export(net, (x,), str(path), dynamo=False, opset_version=17)
        else:
            raise ValueError(exporter)
    return path


@dataclass
class Result:
    model: str
    exporter: str
    size: tuple[int, int]
    converted: int
    torch_convs: int
    rel_error: float  # max |onnx - reference| / max |reference|, over all outputs
    rel_change: float  # the same between the plain model and the reference
    seconds: dict


def run(name: str, exporter: str, camera, size: tuple[int, int], workdir: Path,
        include: str | None = None, exclude: str | None = None) -> Result:
    """Build, export, rewrite, run in onnxruntime and compare with `rectify_module`."""
    import onnxruntime as ort

    from rectonnx import Report, rewrite
    from rectonnx.reference import rectify_module

    t = {}
    t0 = time.perf_counter()
    net = build(name)
    h, w = size
    x = torch.rand(1, 3, h, w, generator=torch.Generator().manual_seed(1))
    path = workdir / f"{name}_{exporter}_{h}x{w}.onnx"
    if not path.exists():  # the same seeded network: an earlier export can be reused
        export(net, x, path, exporter)
    t["export"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    report = Report()
    model = rewrite(str(path), camera, input_size=size, include=include, exclude=exclude,
                    report=report)
    t["rewrite"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    sess = ort.InferenceSession(model.SerializeToString(), providers=["CPUExecutionProvider"])
    ours = sess.run(None, {sess.get_inputs()[0].name: x.numpy()})
    t["onnxruntime"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    with torch.no_grad():
        ref_net = rectify_module(net, camera, input_size=size, include=include,
                                 exclude=exclude).eval()
        ref = ref_net(x)
        plain = net(x)
    t["torch"] = time.perf_counter() - t0
    ref = [r.numpy() for r in (ref if isinstance(ref, tuple) else (ref,))]
    plain = [p.numpy() for p in (plain if isinstance(plain, tuple) else (plain,))]
    if len(ours) != len(ref) or any(a.shape != b.shape for a, b in zip(ours, ref, strict=True)):
        raise AssertionError(f"{name}/{exporter}: output shapes differ: "
                             f"{[a.shape for a in ours]} vs {[b.shape for b in ref]}")
    scale = max(float(np.abs(r).max()) for r in ref)
    err = max(float(np.abs(a - b).max()) for a, b in zip(ours, ref, strict=True)) / scale
    change = max(float(np.abs(a - b).max()) for a, b in zip(plain, ref, strict=True)) / scale
    n_torch = sum(1 for mod in ref_net.modules()
                  if type(mod).__name__ == "RectConv2d")
    return Result(name, exporter, size, len(report.converted), n_torch, err, change, t)
