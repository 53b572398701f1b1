"""Run the accuracy benchmark and write its report: docs/accuracy.md, docs/accuracy.json, the
figures under docs/figures/, and the Results section of README.md.

    PYTHONPATH=. python tools/accuracy/run.py                 # full: every camera, 5 seeds
    PYTHONPATH=. python tools/accuracy/run.py --seeds 1 --cameras woodscape --tasks glyphs
    # per-surface runs (floor / ceiling worlds), a few methods, into another folder:
    PYTHONPATH=. python tools/accuracy/run.py --surface-report --out /tmp/surfaces \
        --cameras woodscape,woodscape_down50 --worlds upright,floor --tasks glyphs,text \
        --methods distorted,rectconv_up,rectconv_image,rectconv_auto --seeds 2

Cameras whose calibration format this rectonnx cannot read yet are listed as skipped.
The glyph model must exist (tools/accuracy/train_glyphs.py writes it); FCN-ResNet50 is
exported on first use into tools/accuracy/.cache.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
import traceback
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402

from rectonnx import load_camera  # noqa: E402
from tools.accuracy import experiments as X  # noqa: E402
from tools.accuracy import figures, report, worlds  # noqa: E402
from tools.accuracy.render import central_focal  # noqa: E402

CALIB = ROOT.parent / "shared" / "calib"
CAMERAS = {  # key: (title, file, camera index)
    "woodscape": ("WoodScape front (radial polynomial)", "woodscape/front_FV.json", 0),
    "t265": ("RealSense T265 (Kannala-Brandt, Basalt)", "basalt/t265_kb4_calib.json", 0),
    "tumvi": ("TUM-VI cam0 (Kalibr equidistant)", "kalibr/tumvi_cam0_camchain.yaml", 0),
    "ocam": ("OCamCalib (360-SL)", "ocamcalib/360sl_calib_results.txt", 0),
    "ocam_homing": ("OCamCalib (Homing)", "ocamcalib/homing_calib_results.txt", 0),
}
SYNTHETIC = {  # key: (title, the real camera it is made from, degrees its axis looks down)
    "woodscape_down50": ("WoodScape front tilted to look 50 deg down (synthetic from the real "
                         "calibration: its up turned about the camera's x axis)", "woodscape",
                         50.0),
}
DEFAULT = "woodscape,t265,tumvi,ocam"
FOCAL = 85.0  # every camera is resized to this central focal (px/rad), aspect kept
TEXT_FOCAL = 170.0  # PP-OCRv4 runs at twice that: its stride-32 maps need the pixels


def tilted(cam, down_deg: float):
    """The camera with its `up` turned about the camera's x axis until the optical axis
    looks `down_deg` below the horizon (a steeply tilted mount, like WoodScape's mirror
    cameras, made from a real calibration: the lens is the real one, the mount is not).
    Of the two such turns, the one that keeps the image rows running downwards."""
    u = np.asarray(cam.up, dtype=np.float64)
    rho, phi = np.hypot(u[1], u[2]), np.arctan2(u[2], u[1])
    t = -np.sin(np.radians(down_deg)) / rho  # the z component up must reach
    if abs(t) > 1:
        raise ValueError(f"no turn about x makes the axis look {down_deg} deg down")
    a = -np.pi - np.arcsin(t) - phi
    a = (a + np.pi) % (2 * np.pi) - np.pi
    ca, sa = np.cos(a), np.sin(a)
    return cam.with_up([u[0], ca * u[1] - sa * u[2], sa * u[1] + ca * u[2]]), float(np.degrees(a))


def load_full(key: str):
    """(title, calibration file, camera at full size, degrees its up was turned) of a
    benchmark camera key: a real calibration (CAMERAS) or one made from it (SYNTHETIC)."""
    if key in SYNTHETIC:
        title, base, down = SYNTHETIC[key]
        _, file, cam, _ = load_full(base)
        cam, turn = tilted(cam, down)
        return title, file, cam, turn
    title, file, index = CAMERAS[key]
    return title, file, load_camera(CALIB / file, index), 0.0


def fit(cam, focal: float = FOCAL, multiple: int = 1):
    """The camera resized so that its central angular resolution is `focal` px/rad: one
    angular resolution for every camera, so that a world recipe in pixels at the centre
    means the same angles everywhere (and the glyph model sees its training scale)."""
    s = focal / central_focal(cam)
    if multiple == 1:
        return cam.resized(int(cam.width * s + 1e-6), int(cam.height * s + 1e-6))
    w = max(multiple, int(round(cam.width * s / multiple)) * multiple)
    h = max(multiple, int(round(cam.height * s / multiple)) * multiple)
    return cam.resized(w, h)


def main() -> None:
    ap = argparse.ArgumentParser(description="rectonnx accuracy benchmark")
    ap.add_argument("--cameras", default=DEFAULT)
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--tasks", default="fcn,glyphs,text")
    ap.add_argument("--out", type=Path, default=ROOT / "docs")
    ap.add_argument("--no-readme", action="store_true", help="leave README.md alone")
    ap.add_argument("--update", action="store_true",
                    help="keep the other cameras and tasks of an existing accuracy.json")
    ap.add_argument("--report-only", action="store_true",
                    help="rewrite accuracy.md and README's Results from accuracy.json")
    ap.add_argument("--worlds", default="upright",
                    help=f"world layouts, comma-separated: {', '.join(worlds.LAYOUTS)}")
    ap.add_argument("--methods", default=None,
                    help="only these methods (glyphs, text); 'rectconv_auto' is the rewrite "
                         "with --orientation auto")
    ap.add_argument("--surface-report", action="store_true",
                    help="write surfaces.json and surfaces.md (per-surface tables) to --out "
                         "instead of accuracy.json/.md, figures and README")
    args = ap.parse_args()
    if args.surface_report and args.report_only:
        data = json.loads((args.out / "surfaces.json").read_text())
        (args.out / "surfaces.md").write_text(report.surfaces_markdown(data))
        return
    if args.surface_report:
        surface_run(args)
        return
    if args.report_only:
        data = json.loads((args.out / "accuracy.json").read_text())
        (args.out / "accuracy.md").write_text(report.markdown(data))
        if not args.no_readme:
            report.update_readme(ROOT / "README.md", report.readme_section(data))
        return
    seeds = list(range(args.seeds))
    tasks = args.tasks.split(",")
    figs = args.out / "figures"
    figs.mkdir(parents=True, exist_ok=True)
    data: dict = {"settings": {"seeds": seeds, "focal": FOCAL,
                               "text_focal": TEXT_FOCAL, "tasks": tasks,
                               "tilings": {**X.TILINGS, "reference": X.REFERENCE,
                                           "reference_alt": X.REFERENCE_ALT},
                               "supersample": X.SUPERSAMPLE}, "cameras": {}, "skipped": {}}
    old = args.out / "accuracy.json"
    if args.update and old.is_file():
        prev = json.loads(old.read_text())
        if prev["settings"]["seeds"] != seeds:
            raise SystemExit(f"--update: {old} has seeds {prev['settings']['seeds']}")
        data["cameras"], data["skipped"] = prev["cameras"], prev.get("skipped", {})
    t_all = time.time()
    for key in args.cameras.split(","):
        title, file, index = CAMERAS[key]
        try:
            full = load_camera(CALIB / file, index)
        except Exception as e:  # a format this rectonnx does not read yet
            data["skipped"][key] = f"{title}: {type(e).__name__}: {e}"
            print(f"skip {key}: {e}", flush=True)
            continue
        cam = fit(full)
        entry = data["cameras"].get(key, {}) if args.update else {}
        data["skipped"].pop(key, None)
        entry.update({"title": title, "file": file, "model": cam.model,
                      "size": [cam.width, cam.height], "focal": central_focal(cam)})
        print(f"{key}: {cam.model} {cam.width}x{cam.height}, f {entry['focal']:.1f}",
              flush=True)
        geo = X.geometry(key, cam)
        entry["max_angle"] = float(geo.theta[geo.valid].max())
        entry["band_pixels"] = {b: int(m.sum()) for b, m in geo.bands.items()}
        entry["kernel_step"] = X.kernel_step(geo)
        entry["tiles"] = {k: [len(t.views), t.views[0].width, t.views[0].height]
                          for k, t in {**geo.tilings, "reference": geo.reference}.items()}
        for task in tasks:
            t0 = time.time()
            try:
                if task == "fcn":
                    r = X.run_fidelity(geo, seeds, "fcn")
                    figures.fidelity_figure(r["example"], figs / f"fcn_{key}.png",
                                            f"FCN-ResNet50 (random weights), 3 of 21 output "
                                            f"logits as colour: {title}, seed 0")
                elif task == "glyphs":
                    r = X.run_glyphs(geo, seeds)
                    figures.glyph_figure(r["example"], len(worlds.CLASSES),
                                         figs / f"glyphs_{key}.png",
                                         f"Glyph classifier (trained upright, perspective "
                                         f"only): {title}, seed 0")
                    figures.histogram_figure(r["results"]["bias"], X.HIST_BINS,
                                             figs / f"bias_{key}.png",
                                             f"Interpolation bias, glyph model: {title}")
                elif task == "text":
                    tcam = fit(full, TEXT_FOCAL, multiple=32)
                    tgeo = X.geometry(key, tcam, multiple=32)
                    r = X.run_text(tgeo, seeds)
                    entry["text_size"] = [tcam.width, tcam.height]
                    figures.text_figure(r["example"], figs / f"text_{key}.png",
                                        f"PP-OCRv4 detector probability: {title}, seed 0")
                else:
                    raise SystemExit(f"unknown task {task}")
                entry[task] = r["results"]
            except Exception as e:
                traceback.print_exc()
                entry[task] = {"error": f"{type(e).__name__}: {str(e)[:300]}"}
            print(f"  {task} done in {time.time() - t0:.0f}s", flush=True)
        data["cameras"][key] = entry
        (args.out / "accuracy.json").write_text(json.dumps(data, indent=1, default=float))
    data["seconds"] = time.time() - t_all
    (args.out / "accuracy.json").write_text(json.dumps(data, indent=1, default=float))
    md = report.markdown(data)
    (args.out / "accuracy.md").write_text(md)
    if not args.no_readme:
        report.update_readme(ROOT / "README.md", report.readme_section(data))
    print(f"wrote {args.out / 'accuracy.md'} in {data['seconds'] / 60:.1f} min")


def surface_run(args) -> None:
    """The per-surface benchmark: each camera, world layout and task (glyphs, text), the
    methods asked for, scored over wall / floor / ceiling pixels apart."""
    names = tuple(args.methods.split(",")) if args.methods else None
    seeds = list(range(args.seeds))
    layouts = args.worlds.split(",")
    for w in layouts:
        if w not in worlds.LAYOUTS:
            raise SystemExit(f"unknown world {w!r}; one of {', '.join(worlds.LAYOUTS)}")
    args.out.mkdir(parents=True, exist_ok=True)
    out = args.out / "surfaces.json"
    data: dict = {"settings": {"seeds": seeds, "focal": FOCAL, "text_focal": TEXT_FOCAL,
                               "horizon_deg": worlds.Recipe.horizon_deg,
                               "commands": [sys.argv[1:]]},
                  "layouts": {w: worlds.LAYOUTS[w] for w in layouts}, "cameras": {}}
    if args.update and out.is_file():  # the commands accumulate, later results replace
        prev = json.loads(out.read_text())
        if prev["settings"]["seeds"] != seeds:
            print(f"note: {out} has seeds {prev['settings']['seeds']}; this run's "
                  f"{seeds} replace its results per camera, task and world")
        data["cameras"] = prev["cameras"]
        data["layouts"] = {**prev["layouts"], **data["layouts"]}
        data["settings"]["commands"] = prev["settings"].get("commands", []) + [sys.argv[1:]]
    for key in args.cameras.split(","):
        title, file, full, turn = load_full(key)
        entry = data["cameras"].setdefault(key, {})
        entry.update({"title": title, "file": file, "up": full.up.tolist(), "up_turn": turn,
                      "axis_elevation": float(np.degrees(np.arcsin(full.up[2])))})
        for task in args.tasks.split(","):
            if task not in ("glyphs", "text"):
                raise SystemExit(f"--surface-report runs glyphs and text, not {task}")
            cam = fit(full) if task == "glyphs" else fit(full, TEXT_FOCAL, multiple=32)
            geo = X.geometry(key, cam, multiple=1 if task == "glyphs" else 32)
            entry[f"{task}_size"] = [cam.width, cam.height]
            for w in layouts:
                t0 = time.time()
                print(f"{key} {task} {w}: {cam.width}x{cam.height}", flush=True)
                if task == "glyphs":
                    r = X.run_glyphs(geo, seeds, world=w, names=names, extras=False)
                else:
                    r = X.run_text(geo, seeds, world=w, names=names)
                res = r["results"]
                res["seeds"] = seeds
                res.pop("confusion", None)
                res.pop("bias", None)
                entry.setdefault(task, {})[w] = res
                print(f"  done in {time.time() - t0:.0f}s", flush=True)
                out.write_text(json.dumps(data, indent=1, default=float))
    (args.out / "surfaces.md").write_text(report.surfaces_markdown(data))
    print(f"wrote {out} and {args.out / 'surfaces.md'}")


if __name__ == "__main__":
    main()
