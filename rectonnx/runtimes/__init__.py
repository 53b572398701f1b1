"""Where a rewritten model runs: one way to open a session in each runtime rectonnx tests
(sessions.py) and the original-vs-rewritten benchmark behind `rectonnx bench` (bench.py)."""

from .sessions import RUNTIMES, Session, open_session, runtime_version

__all__ = ["RUNTIMES", "Session", "open_session", "runtime_version"]
