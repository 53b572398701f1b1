"""Fitting the per-layer cost models of rectonnx/geometry/forms.py to one-layer timings (the
tools that time the forms: tools.bench.layers --only tiled --fit, tools.bench.kernels
--fit): non-negative least squares on the relative errors, and the table printed as
COST_MODELS takes it."""

from __future__ import annotations

import numpy as np


def fit_costs(samples: dict) -> dict:
    """Per formulation, the non-negative coefficients (ms per unit of each feature) that
    minimise the squared relative errors of the predicted times: [(features, ms), ...]
    (a feature a sample does not have is 0 there: RectConv's depthwise and one-group
    layers name their work differently)."""
    from scipy.optimize import nnls

    coefs = {}
    for f, rows in samples.items():
        if not rows:
            continue
        names = list(dict.fromkeys(n for r in rows for n in r[0]))
        y = np.array([r[1] for r in rows])
        a = np.array([[r[0].get(n, 0.0) for n in names] for r in rows]) / y[:, None]
        scale = a.max(axis=0)
        scale[scale == 0] = 1
        x, _ = nnls(a / scale, np.ones(len(y)))
        coefs[f] = {n: float(v / sc) for n, v, sc in zip(names, x, scale, strict=True)}
    return coefs


def print_fit(samples: dict, label=None) -> dict:
    """Fit `samples` ({formulation: [(features, ms), ...]}), print each formulation's
    coefficients and measured / predicted ms per sample (`label`: the samples' names, a
    list per formulation), then the table as a COST_MODELS entry; returns the table."""
    print("cost model (ms per unit), fitted by NNLS on the relative errors:")
    coefs = fit_costs(samples)
    for f, rows in samples.items():
        if not rows:
            continue
        pred = [sum(coefs[f][n] * v for n, v in r[0].items()) for r in rows]
        names = (label or {}).get(f) or [""] * len(rows)
        print(f"  {f}: " + ", ".join(f"{n} {v:.3e}" for n, v in coefs[f].items()))
        print("    measured / predicted ms: " + "  ".join(
            f"{nm + ' ' if nm else ''}{r[1]:.1f}/{p:.1f}"
            for nm, r, p in zip(names, rows, pred, strict=True)))
    table = {f: {n: float(f"{v:.4g}") for n, v in c.items()} for f, c in coefs.items()}
    print("a COST_MODELS table: " + repr(table))
    return table
