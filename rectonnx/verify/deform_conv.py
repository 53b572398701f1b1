"""DeformConv executed independently of onnxruntime, for `check`'s per-layer step: float64
numpy (`deform_conv`, itself tested against onnx's reference evaluator and torchvision) and
torchvision's deform_conv2d where torch is installed."""

from __future__ import annotations

import numpy as np

_CHUNK = 1 << 22  # sampled values per chunk of the numpy DeformConv


def _bilinear(img: np.ndarray, py: np.ndarray, px: np.ndarray) -> np.ndarray:
    """img (C, H, W) sampled at (py, px) (any shape S) -> (C, *S); zero outside the image,
    each of the four neighbours counted only where it lies inside (ONNX / torchvision)."""
    c, h, w = img.shape
    flat = img.reshape(c, h * w)
    y0, x0 = np.floor(py), np.floor(px)
    ly, lx = py - y0, px - x0
    out = np.zeros((c, *py.shape), dtype=np.float64)
    for dy, wy in ((0, 1 - ly), (1, ly)):
        for dx, wx in ((0, 1 - lx), (1, lx)):
            yy, xx = y0 + dy, x0 + dx
            ok = (yy >= 0) & (yy < h) & (xx >= 0) & (xx < w)
            idx = (np.clip(yy, 0, h - 1) * w + np.clip(xx, 0, w - 1)).astype(np.int64)
            out += flat[:, idx] * np.where(ok, wy * wx, 0.0)
    return out


def deform_conv(x: np.ndarray, weight: np.ndarray, offsets: np.ndarray,
                bias: np.ndarray | None = None, strides=(1, 1), pads=(0, 0, 0, 0),
                dilations=(1, 1), group: int = 1, offset_group: int = 1,
                mask: np.ndarray | None = None) -> np.ndarray:
    """ONNX DeformConv (2D) in float64 numpy, vectorised, chunked over output rows.

    x (N, C, H, W); weight (OC, C / group, kh, kw); offsets (N, 2 * offset_group * kh * kw,
    Ho, Wo) as (dy, dx) per tap t = i * kw + j; pads (top, left, bottom, right).
    """
    x = np.asarray(x, np.float64)
    weight = np.asarray(weight, np.float64)
    n, c, _, _ = x.shape
    oc, cg, kh, kw = weight.shape
    k = kh * kw
    ho, wo = offsets.shape[2:]
    off = np.asarray(offsets, np.float64).reshape(n, offset_group, k, 2, ho, wo)
    if mask is not None:
        mask = np.asarray(mask, np.float64).reshape(n, offset_group, k, ho, wo)
    (sh, sw), (dh, dw) = strides, dilations
    ki, kj = np.divmod(np.arange(k), kw)
    cpo, ocg = c // offset_group, oc // group
    rows = max(1, _CHUNK // max(1, c * k * wo))
    y = np.zeros((n, oc, ho, wo), np.float64)
    for b in range(n):
        for r0 in range(0, ho, rows):
            r = np.arange(r0, min(ho, r0 + rows))
            base_y = (r * sh - pads[0])[None, :, None] + (ki * dh)[:, None, None]
            base_x = (np.arange(wo) * sw - pads[1])[None, None, :] + (kj * dw)[:, None, None]
            cols = np.empty((c, k, len(r), wo), np.float64)
            for g in range(offset_group):
                py = base_y + off[b, g, :, 0, r, :].transpose(1, 0, 2)
                px = base_x + off[b, g, :, 1, r, :].transpose(1, 0, 2)
                vals = _bilinear(x[b, g * cpo:(g + 1) * cpo], py, px)
                if mask is not None:
                    vals *= mask[b, g][:, r, :][None]
                cols[g * cpo:(g + 1) * cpo] = vals
            for gi in range(group):
                wg = weight[gi * ocg:(gi + 1) * ocg].reshape(ocg, cg * k)
                colg = cols[gi * cg:(gi + 1) * cg].reshape(cg * k, len(r) * wo)
                y[b, gi * ocg:(gi + 1) * ocg, r0:r0 + len(r)] = \
                    (wg @ colg).reshape(ocg, len(r), wo)
    if bias is not None:
        y += np.asarray(bias, np.float64).reshape(1, -1, 1, 1)
    return y


def torch_deform_conv(x, weight, offsets, bias, strides, pads, dilations, group,
                       offset_group, mask) -> np.ndarray | None:
    try:
        import torch
        import torch.nn.functional as F
        from torchvision.ops import deform_conv2d
    except ImportError:
        return None
    t = torch.from_numpy(np.asarray(x, np.float64))
    top, left, bottom, right = pads
    if (top, left) != (bottom, right):
        t = F.pad(t, (left, right, top, bottom))
        padding = (0, 0)
    else:
        padding = (top, left)
    del group, offset_group  # torchvision infers both from the tensor shapes
    with torch.no_grad():
        out = deform_conv2d(t, torch.from_numpy(np.asarray(offsets, np.float64)),
                            torch.from_numpy(np.asarray(weight, np.float64)),
                            None if bias is None else torch.from_numpy(
                                np.asarray(bias, np.float64)),
                            stride=tuple(strides), padding=padding, dilation=tuple(dilations),
                            mask=None if mask is None else torch.from_numpy(
                                np.asarray(mask, np.float64)))
    return out.numpy()
