"""`rectonnx check`: provenance, reproduction, end to end and per-layer checks of a
rewritten model (check.py), with an independent DeformConv (deform_conv.py)."""

from .check import CheckItem, CheckResult, check
from .deform_conv import deform_conv

__all__ = ["CheckItem", "CheckResult", "check", "deform_conv"]
