"""The glyph benchmark's per-band mIoU (issue 19's measure): each band's confusion counts
exactly that band's pixels, the bands together count every valid pixel once, and the gap
share the report prints is (m - d) / (o - d)."""

from __future__ import annotations

import numpy as np
import pytest

from tools.accuracy import experiments as X
from tools.accuracy import metrics
from tools.accuracy.report import band_gap_table, gap_closed


def _scene(seed: int, n: int = 5):
    rng = np.random.default_rng(seed)
    shape = (37, 53)
    # angles on and next to every band edge, so an off-by-one edge would show
    theta = rng.choice([0.0, 29.999, 30.0, 59.9, 60.0, 79.99, 80.0, 95.0, 120.0], shape)
    theta = theta + rng.uniform(0, 1e-6, shape) * rng.integers(0, 2, shape)
    valid = rng.random(shape) > 0.2
    gt = rng.integers(0, n, shape)
    pred = np.where(rng.random(shape) < 0.1, -1, rng.integers(0, n, shape))
    return metrics.band_masks(theta, valid), valid, gt, pred


@pytest.mark.parametrize("seed", range(4))
def test_band_confusions_partition_the_valid_pixels(seed):
    """Summed over bands, the band confusions equal the confusion over all valid pixels,
    and each band's total is its mask's pixel count (no pixel dropped or counted twice)."""
    n = 5
    bands, valid, gt, pred = _scene(seed, n)
    conf = X.band_confusions(pred, gt, bands, n)
    np.testing.assert_array_equal(sum(conf.values()), metrics.confusion(pred, gt, valid, n))
    for b, c in conf.items():
        assert c.sum() == bands[b].sum()
    scores = X.band_scores(conf)
    assert sum(s["pixels"] for s in scores.values()) == valid.sum()


def test_band_miou_is_the_band_alone():
    """A prediction perfect in one band and wrong elsewhere scores mIoU 1 there only."""
    n = 5
    bands, valid, gt, _ = _scene(7, n)
    pred = np.where(bands["60-80"], gt, (gt + 1) % n)
    s = X.band_scores(X.band_confusions(pred, gt, bands, n))
    assert s["60-80"]["miou"] == 1.0
    assert all(s[b]["miou"] == 0.0 for b in ("0-30", "30-60", "80+"))


def test_gap_closed_and_its_table():
    """Gap share: 0 at Distorted, 1 at the oracle, nan where the oracle is no better; the
    table prints it for RectConv rows only."""
    assert gap_closed(0.3, 0.3, 0.7) == 0.0
    assert gap_closed(0.7, 0.3, 0.7) == 1.0
    assert gap_closed(0.5, 0.3, 0.7) == pytest.approx(0.5)
    assert np.isnan(gap_closed(0.5, 0.7, 0.7))

    def band(v):
        return {b: {"miou": v} for b in ("0-30", "30-60", "60-80", "80+")}

    gl = {"band_scores": {"distorted": band(0.2), "oracle": band(0.6),
                          "rectconv_up": band(0.5), "reference": band(0.7)}}
    rows = band_gap_table(gl, ("distorted", "rectconv_up", "oracle")).splitlines()
    assert len(rows) == 5
    assert "75% (60%)" in rows[3] and "%" not in rows[2] and "%" not in rows[4]
