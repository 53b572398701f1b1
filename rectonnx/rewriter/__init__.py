"""The rewrite: settings -> per-node decisions -> lowering -> provenance (run.py strings
them together)."""

from .report import LayerReport, OpReport, Report
from .run import rewrite

__all__ = ["LayerReport", "OpReport", "Report", "rewrite"]
