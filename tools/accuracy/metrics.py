"""The benchmark's measures, all computed in the fisheye frame over pixels that have a ray.

Fidelity (per incidence-angle band): for each output channel the Pearson correlation between
the method's raw output and the reference over the band's pixels, averaged over channels;
and the relative error ||out - ref|| / ||ref - mean_band(ref)|| over all channels (0 is
exact, about 1.4 is an unrelated signal of the same spread). Pixels a method does not cover
are filled with that method's per-channel mean over the pixels it covers: a constant that
carries no information, so a miss costs correlation without inventing any.

Segmentation: pixel accuracy and mean IoU over all classes (background included), from a
confusion matrix accumulated over seeds; uncovered pixels are predicted as "no class"
(always wrong).

Surfaces: the same measures over the wall, floor and ceiling pixels apart (surface_masks).
"""

from __future__ import annotations

import numpy as np

BANDS = ((0, 30), (30, 60), (60, 80), (80, 180))


def band_name(b: tuple[int, int]) -> str:
    return f"{b[0]}-{b[1]}" if b[1] < 180 else f"{b[0]}+"


def band_masks(theta_deg: np.ndarray, valid: np.ndarray) -> dict[str, np.ndarray]:
    return {band_name(b): valid & (theta_deg >= b[0]) & (theta_deg < b[1]) for b in BANDS}


SURFACES = ("wall", "floor", "ceiling")


def surface_masks(elevation_deg: np.ndarray, valid: np.ndarray,
                  horizon_deg: float) -> dict[str, np.ndarray]:
    """Pixels by the surface their ray meets in the benchmark's worlds: the floor beyond
    horizon_deg below the horizon (the camera's `up`), the ceiling beyond it above, walls
    in between. Fixed by the camera, not the world, so every layout is scored on the same
    pixels; worlds.make_world keeps each sprite inside one of them."""
    floor = valid & (elevation_deg < -horizon_deg)
    ceiling = valid & (elevation_deg > horizon_deg)
    return {"wall": valid & ~floor & ~ceiling, "floor": floor, "ceiling": ceiling}


def filled(out: np.ndarray, covered: np.ndarray) -> np.ndarray:
    """`out` (C, H, W) with uncovered pixels set to the per-channel covered mean."""
    if covered.all():
        return out
    if not covered.any():
        return np.zeros_like(out)
    mean = out[:, covered].mean(axis=1)
    return np.where(covered[None], out, mean[:, None, None]).astype(out.dtype)


def fidelity(out: np.ndarray, ref: np.ndarray, mask: np.ndarray) -> tuple[float, float]:
    """(mean channel correlation, relative error) of out vs ref (C, H, W) over mask."""
    if mask.sum() < 16:
        return float("nan"), float("nan")
    o = out[:, mask].astype(np.float64)
    r = ref[:, mask].astype(np.float64)
    oc = o - o.mean(axis=1, keepdims=True)
    rc = r - r.mean(axis=1, keepdims=True)
    den = np.sqrt((oc ** 2).sum(axis=1) * (rc ** 2).sum(axis=1))
    corr = np.where(den > 0, (oc * rc).sum(axis=1) / np.where(den > 0, den, 1), np.nan)
    rel = np.sqrt(((o - r) ** 2).sum()) / max(np.sqrt((rc ** 2).sum()), 1e-30)
    return float(np.nanmean(corr)), float(rel)


def confusion(pred: np.ndarray, gt: np.ndarray, mask: np.ndarray, n: int) -> np.ndarray:
    """(n, n + 1) counts [gt, pred]; column n is 'no prediction' (pred < 0)."""
    p = np.where(pred[mask] < 0, n, pred[mask])
    return np.bincount(gt[mask] * (n + 1) + p, minlength=n * (n + 1)).reshape(n, n + 1)


def seg_scores(conf: np.ndarray) -> dict[str, float]:
    """Pixel accuracy, mIoU (classes present in the ground truth or predicted), and the
    accuracy on non-background pixels."""
    n = conf.shape[0]
    tp = np.diag(conf[:, :n]).astype(np.float64)
    gt = conf.sum(axis=1).astype(np.float64)
    pred = conf[:, :n].sum(axis=0).astype(np.float64)
    union = gt + pred - tp
    present = union > 0
    iou = tp[present] / union[present]
    fg = gt[1:].sum()
    return {"acc": float(tp.sum() / max(gt.sum(), 1)), "miou": float(iou.mean()),
            "fg_acc": float(tp[1:].sum() / max(fg, 1))}
