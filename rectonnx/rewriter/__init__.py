"""The rewrite: settings -> per-node decisions -> lowering -> provenance (run.py strings
them together)."""

from .report import LayerReport, MergeReport, OpReport, Report
from .run import rewrite

__all__ = ["LayerReport", "MergeReport", "OpReport", "Report", "rewrite"]
