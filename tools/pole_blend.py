"""Experiment (issue 19, second item): a smooth hand-over from 'up' to 'image' kernel
orientation near the up/down poles, where 'up' turns a full circle. Not in the package: the
blend is patched into rectonnx.geometry.kernels._basis for the run, and judged with the glyph
classifier on the accuracy benchmark's glyph world (glyph-pixel accuracy and mIoU within 20
and 40 degrees of a pole, and over the whole image).

    PYTHONPATH=. python tools/pole_blend.py --cameras woodscape,ocam_homing --seeds 2
    PYTHONPATH=. python tools/pole_blend.py --floor 30     # glyphs below 30 deg as markings
    PYTHONPATH=. python tools/pole_blend.py --elevation 20,35 --cameras woodscape \
        --worlds upright,floor --tasks glyphs,text     # orientation by elevation

--elevation X,...: instead of the pole blend, orientation by elevation: 'image' for rays more
than X degrees below the horizon (the floor), 'up' from X - hand-over (default 10) degrees
up, smoothstep in between; run on the accuracy benchmark's glyph and text tasks and world
layouts (tools/accuracy), scored per surface (wall / floor / ceiling).

--floor DEG: the glyphs seen more than DEG below the horizon are laid as road markings: their
up is the camera's forward direction made horizontal (a fixed world direction) instead of the
projection of the world's up on their tangent plane. Orientation only: the sprites stay on
their tangent planes; the benchmark's horizontal-surface worlds (tools/accuracy/worlds.py,
layouts 'floor' and 'road') lay them flat, foreshortened, and --elevation runs on those.

Weight w = smoothstep(angle to the pole / margin): 0 at the pole (image orientation), 1 from
the margin on ('up'); the kernel's y axis is the image one turned by w times the signed angle
to the 'up' one. A field that winds once around the pole cannot be blended continuously into
one that does not: the hand-over has a seam (a jump of 2 pi w) on the half-line where the two
axes are opposite.
"""

from __future__ import annotations

import argparse
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from rectonnx.geometry import kernels as K  # noqa: E402
from tools.accuracy import experiments as X  # noqa: E402
from tools.accuracy import methods as M  # noqa: E402
from tools.accuracy import metrics, models, report, worlds  # noqa: E402
from tools.accuracy import render as R  # noqa: E402
from tools.accuracy.experiments import SUPERSAMPLE  # noqa: E402
from tools.accuracy.run import TEXT_FOCAL, fit, load_full  # noqa: E402
from tools.accuracy.train_glyphs import glyph_input  # noqa: E402

_ORIGINAL = K._basis


def _smoothstep(t: np.ndarray) -> np.ndarray:
    t = np.clip(t, 0, 1)
    return t * t * (3 - 2 * t)


def weighted_basis(weight):
    """K._basis for 'up' with a hand-over to 'image': `weight(camera, c)` (per centre ray,
    in [0, 1]) is 1 where the kernel keeps 'up', 0 where it takes 'image'; in between the
    kernel's y axis is the image one turned by w times the signed angle to the 'up' one."""
    def basis(camera, uv, c, orientation, step):
        ex_u, ey_u, ok_u = _ORIGINAL(camera, uv, c, orientation, step)
        if orientation != "up":
            return ex_u, ey_u, ok_u
        w = weight(camera, c)
        if np.all(w >= 1):
            return ex_u, ey_u, ok_u
        ex_i, ey_i, ok_i = _ORIGINAL(camera, uv, c, "image", step)
        psi = np.arctan2(np.sum(c * np.cross(ey_i, ey_u), -1), np.sum(ey_i * ey_u, -1))
        a = (w * psi)[..., None]
        ey = np.cos(a) * ey_i + np.sin(a) * np.cross(c, ey_i)
        hand, _ = K._handedness(camera, step)
        ex = hand * np.cross(ey, c)
        near = w < 1
        return (np.where(near[..., None], ex, ex_u), np.where(near[..., None], ey, ey_u),
                np.where(near, ok_u & ok_i, ok_u))
    return basis


def blended_basis(margin_deg: float):
    """The pole blend: w = smoothstep(angle to the nearer of +-up / margin)."""
    if margin_deg <= 0:
        return _ORIGINAL

    def weight(camera, c):
        beta = np.degrees(np.arccos(np.clip(np.abs(np.sum(c * camera.up, -1)), 0, 1)))
        return _smoothstep(beta / margin_deg)
    return weighted_basis(weight)


def elevation_basis(below_deg: float, margin_deg: float = 10.0):
    """Orientation by elevation: 'image' for rays more than `below_deg` below the horizon
    (the floor), 'up' from `below_deg - margin_deg` up, smoothstep in between."""
    def weight(camera, c):
        e = np.degrees(R.elevation(c, camera.up))
        return _smoothstep((e + below_deg) / margin_deg)
    return weighted_basis(weight)


def patched_rectconv(name: str, basis, path, camera, size, prep, taps=None):
    """tools/accuracy's RectConv method ('up') rewritten with `basis` patched in."""
    K._basis = basis
    try:
        return M.rectconv(name, path, camera, size, prep, taps, orientation="up")
    finally:
        K._basis = _ORIGINAL


def _marking(sprite, up: np.ndarray, fwd: np.ndarray, floor_deg: float):
    """The sprite as a road marking (its up along `fwd`) when it lies below `floor_deg`."""
    if np.degrees(np.arcsin(np.clip(-(sprite.centre @ up), -1, 1))) <= floor_deg:
        return sprite
    ex, ey = R.upright_axes(sprite.centre, fwd)
    return replace(sprite, ex=ex, ey=ey)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--cameras", default="woodscape,ocam_homing")
    ap.add_argument("--seeds", type=int, default=2)
    ap.add_argument("--margins", default="20,40")
    ap.add_argument("--floor", type=float, default=None, metavar="DEG")
    ap.add_argument("--elevation", default=None, metavar="DEG,DEG",
                    help="the elevation blend instead: 'image' below DEG, on the benchmark")
    ap.add_argument("--hand-over", type=float, default=10.0, metavar="DEG")
    ap.add_argument("--worlds", default="upright,floor")
    ap.add_argument("--tasks", default="glyphs,text")
    args = ap.parse_args()
    if args.elevation is not None:
        elevation_main(args)
        return
    margins = [float(m) for m in args.margins.split(",")]
    path = str(models.GLYPH_MODEL)
    n = len(worlds.CLASSES)
    for key in args.cameras.split(","):
        cam = fit(load_full(key)[2])
        size = (cam.height, cam.width)
        rays, _ = cam.unproject(cam.pixel_grid())
        beta = np.degrees(np.arccos(np.clip(np.abs(rays @ cam.up), 0, 1)))
        regions = {"<20": beta < 20, "<40": beta < 40, "all": np.isfinite(beta)}
        fwd = np.array([0.0, 0.0, 1.0]) - cam.up[2] * cam.up  # optical axis made horizontal
        fwd /= np.linalg.norm(fwd)
        if args.floor is not None:
            below = np.degrees(np.arcsin(np.clip(-(rays @ cam.up), -1, 1)))
            regions = {f"floor >{args.floor:g}": below > args.floor, **regions}
        meths = {"up": ("up", 0.0), "image": ("image", 0.0),
                 **{f"up+blend{m:g}": ("up", m) for m in margins}}
        nets = {}
        for name, (orient, m) in meths.items():
            if orient == "up":
                nets[name] = patched_rectconv(name, blended_basis(m), path, cam, size,
                                              glyph_input)
            else:
                nets[name] = M.rectconv(name, path, cam, size, glyph_input, orientation=orient)
        nets["distorted"] = M.Direct("distorted", M.Net(path), glyph_input)
        conf = {name: {r: 0 for r in regions} for name in nets}
        t0 = time.perf_counter()
        for seed in range(args.seeds):
            world = worlds.make_world(seed, cam, worlds.GLYPHS)
            if args.floor is not None:
                world = replace(world, sprites=[_marking(sp, cam.up, fwd, args.floor)
                                                for sp in world.sprites])
            fish = R.render(world, cam, SUPERSAMPLE)
            for name, net in nets.items():
                lab = net.predict(fish.image).out["out"].argmax(0)
                for r, mask in regions.items():
                    conf[name][r] = conf[name][r] + metrics.confusion(lab, fish.labels, mask, n)
        print(f"{key} {cam.width}x{cam.height}, {args.seeds} seeds, pixels within 20/40 deg of "
              f"a pole {regions['<20'].mean():.3f}/{regions['<40'].mean():.3f} "
              f"({time.perf_counter() - t0:.0f} s)")
        print("method | " + " | ".join(f"glyph acc {r} | mIoU {r}" for r in regions))
        for name in nets:
            cells = []
            for r in regions:
                c = conf[name][r]
                fg = c[1:].sum()
                cells += [f"{np.trace(c[1:, 1:]) / max(fg, 1):.3f}",
                          f"{metrics.seg_scores(c)['miou']:.3f}"]
            print(f"{name} | " + " | ".join(cells), flush=True)


def elevation_main(args) -> None:
    """The elevation blend on the accuracy benchmark (tools/accuracy/experiments.py): per
    camera, task and world layout, Distorted / up / image and one blend per threshold,
    scored per surface; prints the tables."""
    xs = [float(x) for x in args.elevation.split(",")]
    labels = {f"elev{x:g}": f"image below {x:g} deg, up above {x - args.hand_over:g}"
              for x in xs}

    def more(path, cam, size, prep, taps):
        return [patched_rectconv(f"elev{x:g}", elevation_basis(x, args.hand_over), path, cam,
                                 size, prep, taps) for x in xs]

    names = ("distorted", "rectconv_up", "rectconv_image")
    seeds = list(range(args.seeds))
    for key in args.cameras.split(","):
        full = load_full(key)[2]
        for task in args.tasks.split(","):
            cam = fit(full) if task == "glyphs" else fit(full, TEXT_FOCAL, multiple=32)
            geo = X.geometry(key, cam, multiple=1 if task == "glyphs" else 32)
            for w in args.worlds.split(","):
                t0 = time.perf_counter()
                if task == "glyphs":
                    r = X.run_glyphs(geo, seeds, world=w, names=names, extras=False, more=more)
                else:
                    r = X.run_text(geo, seeds, world=w, names=names, more=more)
                res = r["results"]
                res["orientations"] = labels
                print(f"\n{key} {task} `{w}` world, {args.seeds} seeds, hand-over "
                      f"{args.hand_over:g} deg ({time.perf_counter() - t0:.0f} s)")
                print(report.surface_tables(res, task), flush=True)


if __name__ == "__main__":
    main()
