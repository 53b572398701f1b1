"""Where a tensor's pixels sit in the image: per axis, image = scale * index + shift.

A spatial tensor (its last two axes H, W) has a `SpatialMap`, in input-image pixels with
(0, 0) the centre of the top-left pixel. Tensors that are spatially constant (global
pooling, 1x1 broadcasts) have `GLOBAL`, which agrees with any map. Two kinds of "no map":
`Stopped` (the tensor is no longer an image, on purpose) and `Untraced` (an image whose
place the trace cannot tell). The ONNX trace (graph/trace.py) and the torch reference's
fx trace both build these; `merge` is their one rule for element-wise and channel merges.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class AxisMap:
    """image = scale * feature + shift along one axis (pixel centres)."""

    scale: float
    shift: float

    def then(self, scale: float, shift: float) -> AxisMap:
        """The map of a tensor whose index i sits at feature position scale * i + shift."""
        return AxisMap(self.scale * scale, self.scale * shift + self.shift)


@dataclass(frozen=True)
class SpatialMap:
    """Where a tensor's (row, column) indices sit in the image."""

    y: AxisMap
    x: AxisMap

    def then(self, sy: float, ty: float, sx: float, tx: float) -> SpatialMap:
        return SpatialMap(self.y.then(sy, ty), self.x.then(sx, tx))


@dataclass(frozen=True)
class Untraced:
    """The tensor is an image whose place is unknown because of `node` (op `op`)."""

    node: str
    op: str
    why: str = ""


@dataclass(frozen=True)
class Stopped:
    """The tensor is no longer an image, since `node` (op `op`).

    After reshapes and element-wise ops only (GroupNorm exported as Reshape,
    InstanceNormalization, Reshape), the elements are still in the image's memory order:
    `flat` and `hw` are then the map and (H, W) of the image they came from, and a reshape
    back to trailing axes (H, W) restores the map."""

    node: str
    op: str
    flat: SpatialMap | None = None
    hw: tuple[int, int] | None = None

    def plain(self) -> Stopped:
        """The same stop, without the memory-order promise (after an op that moves data)."""
        return Stopped(self.node, self.op) if self.flat is not None else self


class _Global:
    def __repr__(self) -> str:
        return "GLOBAL"


GLOBAL = _Global()


IDENTITY = SpatialMap(AxisMap(1.0, 0.0), AxisMap(1.0, 0.0))


Map = SpatialMap | Untraced | Stopped | _Global


def merge(node: str, op: str, maps: list[Map], size: tuple[int, int] | None = None) -> Map:
    """The map of an element-wise or channel merge (node `node`, op `op`) of tensors with
    `maps`, of spatial `size` (H, W) if known. Disagreeing inputs give `Untraced`."""
    for mp in maps:
        if isinstance(mp, Untraced):
            return mp
    real = [mp for mp in maps if isinstance(mp, SpatialMap)]
    stopped = [mp for mp in maps if isinstance(mp, Stopped)]
    if stopped and real:
        return Untraced(node, op, f"it mixes an image with a tensor the trace stopped following "
                                  f"at node '{stopped[0].node}' ({stopped[0].op})")
    if stopped:
        return stopped[0] if all(st == stopped[0] for st in stopped) else stopped[0].plain()
    if not real:
        return GLOBAL
    first = real[0]
    for mp in real[1:]:
        for ax, (a, b) in enumerate(((first.y, mp.y), (first.x, mp.x))):
            axis = "yx"[ax]
            tol = max(a.scale, b.scale) * (1 + 1e-6)
            if size is None:
                bad = abs(a.scale - b.scale) > 1e-6 * max(a.scale, b.scale) or \
                    abs(a.shift - b.shift) > tol
            else:
                n = size[ax]
                bad = max(abs(a.shift - b.shift),
                          abs(a.scale * (n - 1) + a.shift - b.scale * (n - 1) - b.shift)) > tol
            if bad:
                return Untraced(node, op, (
                    f"its inputs sit at different places in the image along {axis} (scale "
                    f"{a.scale:g} shift {a.shift:g} vs scale {b.scale:g} shift {b.shift:g}, "
                    "more than one input pixel apart)"))
    n = len(real)
    return SpatialMap(
        AxisMap(sum(mp.y.scale for mp in real) / n, sum(mp.y.shift for mp in real) / n),
        AxisMap(sum(mp.x.scale for mp in real) / n, sum(mp.x.shift for mp in real) / n))
