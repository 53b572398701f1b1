"""Boxes a rewritten detector predicts, mapped back into the fisheye image (the public face of
geometry/frames.py): sizes come out in the locally rectified pixels the kernels see, so a
box is a rectangle on the tangent plane at the point that predicted it."""

from .geometry.frames import (
    LocalFrame,
    box_polygon,
    boxes_from_ltrb,
    boxes_to_image,
    enclosing_box,
    local_frame,
    polygon_mask,
    rectangle,
)

__all__ = ["LocalFrame", "box_polygon", "boxes_from_ltrb", "boxes_to_image", "enclosing_box",
           "local_frame", "polygon_mask", "rectangle"]
