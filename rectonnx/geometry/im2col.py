"""The im2col form of a rectified Conv: exact, and without DeformConv.

A DeformConv with constant offsets is an im2col whose reads are fixed: every tap of every
output pixel reads its displaced place bilinearly, a weighted sum of four input pixels whose
indices and weights are constants of the layer. So the columns are four Gathers from the
input flattened over its pixels, each times its weights, summed; the Conv's own
multiply-adds are then one 1x1 Conv with the layer's weights over the (C x T) columns
(graph/emit_im2col.py). It computes what DeformConv computes, to float round-off, with
ordinary operators only: the form `--form tiled` (and so `--target portable`) takes for a
layer whose tiles cannot meet the tile tolerance within the tiled kernels' size bound
(geometry/forms.py), where the tiled form would deviate by pixels.

The model stores the layer's offsets as the exact form does (the coarse field, geometry/
kernels.py) and computes the tables from them in the graph (`im2col_taps` is the same
computation in numpy): every input of that computation is a constant, so a runtime folds it
into constants when it loads the model (onnxruntime at session creation), and the file
stays the size of the DeformConv model's (the tables stored, the glyph model's widest layer
at 1280x966 alone took 85 MiB). The folded tables (four int64 indices and four float32
weights per tap and output pixel, `table_bytes`) and the columns (C x T values per output
pixel at run time, `column_bytes`) are bounded (the `max_table_bytes` and `max_column_bytes`
settings): a layer past them is refused by name rather than written (forms.py).

Bilinear reads as ONNX DeformConv and torchvision have them: each of the four neighbours
counts only where it lies inside the input, the others read zero (their index is the zero
slot `H * W` appended to the flattened input).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

# the defaults of the settings max_table_bytes (the tables a runtime folds from the graph
# for one layer) and max_column_bytes (the layer's columns, C x T x P float32, batch 1, at
# run time)
DEFAULT_MAX_TABLE_BYTES = 256 << 20
DEFAULT_MAX_COLUMN_BYTES = 512 << 20
# a read's place is clipped to [-CLIP, H - 1 + CLIP] before it is floored and made an
# integer: every place outside [-1, H] reads zero anyway, and no offset overflows the cast
CLIP = 2.0


@dataclass(frozen=True)
class Im2colLayer:
    """An im2col layer's offsets (its `LayerOffsets`, geometry/kernels.py), as the graph
    computes them from the stored field (for `check`, as geometry.tiles.TilePlan for a tiled
    one); the dense field is made only when asked for."""

    source: object  # a LayerOffsets: its `dense()` is the (2 * T, Ho, Wo) field

    @property
    def offsets(self) -> np.ndarray:
        return self.source.dense()

    def field(self, dtype=np.float32) -> np.ndarray:
        """What a DeformConv must be given to compute what this form computes."""
        return np.ascontiguousarray(self.offsets, dtype=dtype)


def table_bytes(kernel: tuple[int, int], out_size: tuple[int, int]) -> int:
    """Bytes of the tables a runtime folds for a layer (four int64 indices and four float32
    weights per tap and output pixel)."""
    return 48 * kernel[0] * kernel[1] * out_size[0] * out_size[1]


def column_bytes(channels: int, kernel: tuple[int, int], out_size: tuple[int, int]) -> int:
    """Bytes of the layer's float32 columns for one image (C x T x P)."""
    return 4 * channels * kernel[0] * kernel[1] * out_size[0] * out_size[1]


def regular_places(kernel: tuple[int, int], stride: tuple[int, int],
                   dilation: tuple[int, int], pads: tuple[int, int, int, int],
                   out_size: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """The input rows (T, Ho, 1) and columns (T, 1, Wo) of every tap's regular place
    (tap t = i * kw + j of output (oy, ox): oy * sh - top + i * dh, likewise x), float32:
    where a tap reads with zero offsets."""
    kh, kw = (int(k) for k in kernel)
    ki, kj = np.divmod(np.arange(kh * kw), kw)
    ho, wo = out_size
    rows = (np.arange(ho) * stride[0] - pads[0])[None, :] + (ki * dilation[0])[:, None]
    cols = (np.arange(wo) * stride[1] - pads[1])[None, :] + (kj * dilation[1])[:, None]
    return rows[:, :, None].astype(np.float32), cols[:, None, :].astype(np.float32)


def im2col_taps(dense: np.ndarray, kernel: tuple[int, int], stride: tuple[int, int],
                dilation: tuple[int, int], pads: tuple[int, int, int, int],
                in_size: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """The tables of a DeformConv with the constant offsets `dense` (2 * T, Ho, Wo), (dy, dx)
    per tap, on an input of `in_size` (H, W): indices (4, T * P) int64 into the input
    flattened over its pixels (H * W: the zero slot) and weights (4, T * P) float32, column
    t * P + p for tap t of output pixel p (row-major), neighbours in the order top-left,
    top-right, bottom-left, bottom-right. In float32 as the graph computes them."""
    kh, kw = (int(k) for k in kernel)
    t = kh * kw
    h, w = (int(v) for v in in_size)
    ho, wo = dense.shape[1:]
    off = np.asarray(dense, dtype=np.float32).reshape(t, 2, ho, wo)
    rows, cols = regular_places(kernel, stride, dilation, pads, (ho, wo))
    py = np.clip(off[:, 0] + rows, -CLIP, h - 1 + CLIP)
    px = np.clip(off[:, 1] + cols, -CLIP, w - 1 + CLIP)
    y0, x0 = np.floor(py), np.floor(px)
    ly, lx = py - y0, px - x0
    yi, xi = y0.astype(np.int64), x0.astype(np.int64)
    index = np.empty((4, t * ho * wo), np.int64)
    weight = np.empty((4, t * ho * wo), np.float32)
    k = 0
    for dy, wy in ((0, np.float32(1) - ly), (1, ly)):
        for dx, wx in ((0, np.float32(1) - lx), (1, lx)):
            yy, xx = yi + dy, xi + dx
            inside = (yy >= 0) & (yy < h) & (xx >= 0) & (xx < w)
            index[k] = np.where(inside, yi * w + xi + (dy * w + dx), h * w).reshape(-1)
            weight[k] = np.where(inside, wy * wx, np.float32(0)).reshape(-1)
            k += 1
    return index, weight
