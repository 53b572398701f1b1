"""The `rectonnx` subcommands: each calls the Python API and prints what it did."""

from __future__ import annotations

import argparse
import json
import sys
import threading
import time
from pathlib import Path

from ..cameras import Camera, load_camera
from ..errors import RectonnxError
from ..version import __version__

EXIT_OK, EXIT_CHECK_FAILED, EXIT_BAD_INPUT, EXIT_INTERNAL = 0, 1, 2, 3
SUMMARY_SCHEMA = 1  # version of the `rewrite --json` summary (docs/rewrite_summary.schema.json)


# ---------------------------------------------------------------- output helpers


def _log(args: argparse.Namespace, msg: str, level: int = 1) -> None:
    if getattr(args, "verbosity", 1) >= level:
        print(msg, file=sys.stderr)


def _warn(args: argparse.Namespace, msg: str) -> None:
    if getattr(args, "verbosity", 1) >= 1:
        print(f"rectonnx: warning: {' '.join(msg.split())}", file=sys.stderr)


class Progress:
    """A one-line status on stderr, shown after `delay` seconds and only on a terminal."""

    def __init__(self, args: argparse.Namespace, stage: str, delay: float = 2.0):
        self.on = getattr(args, "verbosity", 1) >= 1 and sys.stderr.isatty()
        self.stage, self.delay, self.t0 = stage, delay, time.monotonic()
        self._stop = threading.Event()
        self._shown = False
        self._thread = threading.Thread(target=self._run, daemon=True) if self.on else None

    def __enter__(self) -> Progress:
        if self._thread is not None:
            self._thread.start()
        return self

    def set(self, stage: str) -> None:
        self.stage = stage

    def _run(self) -> None:
        while not self._stop.wait(0.25):
            t = time.monotonic() - self.t0
            if t >= self.delay:
                sys.stderr.write(f"\r\033[Krectonnx: {self.stage} ... {t:.0f} s")
                sys.stderr.flush()
                self._shown = True

    def __exit__(self, *exc) -> None:
        if self._thread is not None:
            self._stop.set()
            self._thread.join()
            if self._shown:
                sys.stderr.write("\r\033[K")
                sys.stderr.flush()


def _table(rows: list[tuple[str, ...]]) -> str:
    widths = [max(len(row[i]) for row in rows) for i in range(len(rows[0]))]
    return "\n".join("  ".join(c.ljust(w) for c, w in zip(row, widths, strict=True)).rstrip()
                     for row in rows)


def _xy(v) -> str:
    return "x".join(f"{s:g}" for s in v)


def _layer_table(layers, offsets: bool = True, why: bool = False) -> str:
    """One row per Conv; a rig's table says how many offset fields each layer stores;
    `why`: the formulation with the reason it was chosen (--kernels: the predictions)."""
    rig = any(getattr(r, "cameras", 0) > 1 for r in layers)
    head = ("layer", "kernel", "stride", "dilation", "input scale", "max offset", "formulation")
    rows = [(head if offsets else head[:5] + head[6:]) + (("cameras",) if rig else ())]
    for r in layers:
        row = (r.name, _xy(r.kernel), _xy(r.stride), _xy(r.dilation),
               _xy(r.input_scale) if any(r.input_scale) else "-",
               f"{r.max_offset:.2f}" if r.converted else "-",
               (_formulation(r) + (f" ({r.form_reason})" if why and r.form_reason else ""))
               if r.converted else f"Conv ({r.reason})")
        row = row if offsets else row[:5] + row[6:]
        if rig:
            row += ("-" if not r.converted else "shared" if r.cameras == 1 else
                    f"{r.cameras} fields",)
        rows.append(row)
    return _table(rows)


def _formulation(r) -> str:
    """The formulation column: a tiled layer with its tiles and the deviation reached."""
    if r.formulation == "im2col":
        return "im2col (exact: Gathers + Conv 1x1; tiles could not meet the tolerance)"
    if r.formulation != "tiled":
        return r.formulation
    return (f"tiled {r.tile[0]}x{r.tile[1]} ({r.tiles} tiles, deviation p99 "
            f"{r.tile_p99:.2f} / max {r.tile_deviation:.2f} px)")


def _orientation_line(o: dict | None) -> str | None:
    """--orientation auto's measurement, one line above the per-layer table."""
    if not o:
        return None
    cmp = ">=" if o["choice"] == "up" else "<"
    angles = ", ".join(f"{a}: {v:.2f}" for a, v in o["angles"].items())
    h, w = o["size"]
    how = "cached" if o["cached"] else f"measured in {o['seconds']:.1f} s"
    return (f"orientation: auto -> {o['choice']} (rotation sensitivity {o['value']:.2f} "
            f"{cmp} {o['threshold']:g}; by angle {angles}; {how} at {w}x{h})")


def _merge_table(merges) -> str:
    """The merges whose inputs sit apart (odd input sizes): how far, and whose place."""
    rows = [("merge", "op", "inputs apart (image px)", "(input px)", "takes the place of")]
    for m in merges:
        rows.append((m.name, m.op, f"{m.misalignment:.2f}", f"{m.input_pixels:.2f}",
                     f"input {m.place} ({m.why})"))
    return _table(rows)


# ---------------------------------------------------------------- shared steps


def _files(args: argparse.Namespace) -> list[str]:
    return list(args.calib) if isinstance(args.calib, list | tuple) else [args.calib]


def _one_camera(args: argparse.Namespace) -> Camera:
    """The calibration as read, for a command without rigs."""
    files = _files(args)
    if len(files) > 1 or args.camera == "all":
        raise RectonnxError(f"rectonnx {args.command}: takes one camera (rigs, several "
                            "calibration files and --camera all are for rewrite, check and "
                            "offsets)")
    return load_camera(files[0], camera=args.camera)


def _rig(args: argparse.Namespace) -> tuple[list[Camera], list[str]]:
    """The calibrations as read: every file's --camera (all of each file's with --camera
    all), in order; and a name for each. The API checks them (Settings.network_cameras)."""
    from ..cameras import load_cameras

    raws, names = [], []
    for path in _files(args):
        cams = load_cameras(path) if args.camera == "all" else \
            [load_camera(path, camera=args.camera)]
        for i, raw in enumerate(cams):
            raws.append(raw)
            names.append(f"{path} camera {i}" if args.camera == "all" else str(path))
    return raws, names


def _one_or_rig(raws: list[Camera]) -> Camera | list[Camera]:
    return raws[0] if len(raws) == 1 else raws


def _given(args: argparse.Namespace, *names: str) -> dict:
    """The options among `names` the user gave (their parser default is None), so that a
    default never overrides what another setting implies (--target's forms)."""
    return {n: getattr(args, n) for n in names if getattr(args, n, None) is not None}


def _camera_knobs(args: argparse.Namespace) -> dict:
    """--crop / --up / --stretch as settings (only those given)."""
    out = {}
    if getattr(args, "crop", None) is not None:
        out["crop"] = tuple(args.crop)
    if getattr(args, "up", None) is not None:
        out["up"] = tuple(float(v) for v in args.up)
    if getattr(args, "stretch", False):
        out["stretch"] = True
    return out


def _warn_all(args: argparse.Namespace, texts: list[str]) -> None:
    for text in texts:
        _warn(args, text)
        args.warnings.append(text)


# ---------------------------------------------------------------- subcommands


def cmd_rewrite(args: argparse.Namespace) -> int:
    from ..files import check_model_output, save_model
    from ..rewriter import provenance, rewrite_model

    src = Path(args.model)
    out = check_model_output(args.output, src, *_files(args), force=args.force)
    raws, names = _rig(args)
    t0 = time.perf_counter()
    with Progress(args, "rewriting"):
        result = rewrite_model(src, _one_or_rig(raws), input_size=args.input_size,
                               include=args.include, exclude=args.exclude,
                               orientation=args.orientation, scale=args.scale, ops=args.ops,
                               min_offset=args.min_offset, depthwise=not args.no_depthwise,
                               layout=args.layout, offsets_input=args.offsets_input,
                               tile_tolerance=args.tile_tolerance, strict=args.strict,
                               kernels=args.kernels, **_camera_knobs(args),
                               **_given(args, "target", "form"))
    model, report = result.model, result.report
    _warn_all(args, report.warnings)
    conv = report.converted
    with Progress(args, f"writing {out}"):
        save_model(model, out, source=src, force=args.force)
    elapsed = time.perf_counter() - t0
    if args.json:
        summary = {"schema": SUMMARY_SCHEMA, "rectonnx": __version__, "input": str(src),
                   "calibration": " ".join(map(str, _files(args))), "output": str(out),
                   "seconds": round(elapsed, 3), "converted": len(conv),
                   "total_conv": len(report.layers), "warnings": args.warnings,
                   **report.as_dict()}
        print(json.dumps(summary, indent=2))
    line = _orientation_line(report.orientation)
    if args.verbosity >= 1 and line:
        print(line, file=sys.stderr)
    if args.verbosity >= 1 and report.layers:
        kernels = bool(report.settings.get("kernels"))
        if kernels:
            print(f"forms: per layer, the fastest predicted by cost model "
                  f"{report.settings['cost_model']} ({report.settings['target']}; the "
                  "model's ai.rectonnx ops need the kernels' library to run)",
                  file=sys.stderr)
        print(_layer_table(report.layers, why=kernels), file=sys.stderr)
    if args.verbosity >= 1 and report.merges:
        print(_merge_table(report.merges), file=sys.stderr)
    w, h = report.settings["input_size"]
    meta = {p.key: p.value for p in model.metadata_props}
    _log(args, f"settings: {meta.get(provenance.SETTINGS_KEY)}; calibration sha256 "
               f"{meta.get(provenance.CALIBRATION_KEY)}", 2)
    for p in report.passes:
        _log(args, f"pass {p.name}: {p.what}", 2)
    what = raws[0].model if len(raws) == 1 else \
        f"a rig of {len(raws)} cameras ({', '.join(c.model for c in raws)}; batch element i " \
        "is camera i)"
    if len(raws) > 1:
        _log(args, "cameras: " + "; ".join(f"{i}: {n}" for i, n in enumerate(names)), 1)
    if args.offsets_input:
        _log(args, f"fleet model (key {report.settings['fleet_key']}): feed each unit's "
                   f"offsets, made by `rectonnx offsets {out} CALIB -o UNIT.npz`")
    if report.ops:  # issue 10: pooling / ConvTranspose / Resize
        _log(args, _ops_summary(report.ops))
    # the summary is the last line, and says so when a k>1 Conv stays regular unasked
    kept = report.kept_line()
    _log(args, f"rectonnx: {len(conv)} of {len(report.layers)} Conv layers rectified for "
               f"{what} {w}x{h} in {elapsed:.1f} s -> {out}"
               + (f"; warning: {kept} (--strict makes this an error)" if kept else ""))
    return EXIT_OK


def cmd_check(args: argparse.Namespace) -> int:
    from ..verify import check

    raws, _ = _rig(args)
    with Progress(args, "checking") as prog:
        res = check(args.model, _one_or_rig(raws), args.rewritten, seed=args.seed,
                    tolerance=args.tolerance, use_torch=not args.no_torch,
                    progress=prog.set, unit_file=args.offsets, runtime=args.runtime,
                    **_camera_knobs(args))
    _warn_all(args, res.warnings)
    if args.json:
        print(json.dumps(res.as_dict(), indent=2))
    if args.verbosity >= 1:
        rows = [("check", "what", "value", "limit", "result")]
        for i in res.items:
            rows.append((i.name, i.what, "-" if i.value is None else f"{i.value:.3g}",
                         "-" if i.limit is None else f"{i.limit:g}",
                         ("ok" if i.ok else "FAIL") + (f" ({i.detail})" if i.detail else "")))
        print(_table(rows), file=sys.stderr)
    n_bad = sum(not i.ok for i in res.items)
    ref = "numpy and torchvision" if res.torch else _no_torch_reason(args)
    if res.ok:
        _log(args, f"rectonnx: check passed: {len(res.items)} checks, per-layer reference "
                   f"{ref}")
        return EXIT_OK
    print(f"rectonnx: check FAILED: {n_bad} of {len(res.items)} checks", file=sys.stderr)
    return EXIT_CHECK_FAILED


def _no_torch_reason(args: argparse.Namespace) -> str:
    """Why check's per-layer reference was numpy alone: --no-torch, no torchvision, or no
    layer it applies to (a tiled or im2col model has no DeformConv)."""
    import importlib.util

    if args.no_torch:
        return "numpy (torchvision skipped: --no-torch)"
    if importlib.util.find_spec("torchvision") is None:
        return "numpy (torchvision not installed)"
    return "numpy (no DeformConv for torchvision to compare)"


def cmd_offsets(args: argparse.Namespace) -> int:
    from ..files import check_output_path
    from ..rewriter.fleet import save_unit, unit_offsets

    out = check_output_path(args.output, args.model, *_files(args))
    raws, names = _rig(args)
    t0 = time.perf_counter()
    with Progress(args, "computing offsets"):
        unit = unit_offsets(args.model, _one_or_rig(raws), warn=False, stretch=args.stretch)
    _warn_all(args, unit.warnings)
    save_unit(out, unit)
    elapsed = time.perf_counter() - t0
    worst = max(unit.interp_error.values())
    mb = sum(a.nbytes for a in unit.arrays.values()) / 2 ** 20
    _log(args, f"rectonnx: {len(unit.arrays)} offset inputs (key {unit.key}, {mb:.2f} MB) for "
               f"{len(raws)} camera{'s' if len(raws) > 1 else ''} in {elapsed:.2f} s, largest "
               f"interpolation error {worst:.3g} px -> {out}")
    return EXIT_OK


def cmd_info(args: argparse.Namespace) -> int:
    from ..info import inspect_model

    cam = _one_camera(args) if args.calib else None
    with Progress(args, "tracing"):
        ins = inspect_model(args.model, cam, args.input_size, orientation=args.orientation,
                            **(_camera_knobs(args) if cam is not None else {}))
    h, w = ins.input_size
    rep = ins.report
    if args.json:
        print(json.dumps({"input_size": [w, h], "size_source": ins.size_source,
                          "error": ins.error, "warnings": ins.warnings + args.warnings,
                          "rewritten": ins.rewritten, **rep.as_dict()}, indent=2))
        return EXIT_OK
    if ins.rewritten:
        rec = ins.rewritten
        cams = rec["cameras"]
        print(f"{args.model}: rewritten by rectonnx {rec['rectonnx']} for "
              + (f"a rig of {len(cams)} cameras" if len(cams) > 1 else "one camera")
              + f" at {rec['input_size'][0]}x{rec['input_size'][1]}: "
              + ", ".join(f"camera {i} sha256 {c[:12]}" for i, c in enumerate(cams))
              + (f"; a fleet model (key {rec['fleet_key']}, {len(rec['offsets_inputs'])} "
                 "offset inputs)" if "fleet_key" in rec else ""))
    what = f"for {cam.model} {w}x{h}" if cam is not None else \
        f"at {w}x{h} ({ins.size_source} size; offsets need a calibration)"
    print(f"{args.model}: {len(rep.layers)} Conv layers, traced {what}")
    line = _orientation_line(rep.orientation)
    if line:
        print(line)
    if rep.layers:
        print(_layer_table(rep.layers, offsets=ins.with_camera))
    if rep.merges:
        print(_merge_table(rep.merges))
    for wmsg in ins.warnings:
        print(f"warning: {' '.join(wmsg.split())}")
    n = len(rep.converted)
    kept = rep.kept_line()
    if ins.error:
        print(f"rewrite would stop: {' '.join(ins.error.split())}")
    else:
        print(f"rewrite would rectify {n} of {len(rep.layers)} Conv layers"
              + ("" if n else " (nothing to do: rewrite would refuse this model)")
              + (f"; warning: {kept} (rewrite --strict would refuse this)" if kept else ""))
    return EXIT_OK


def _png_output(out: Path) -> None:
    """`show` writes PNG only (its encoder is rectonnx's own, so the bytes are the same on
    every install, with or without Pillow): a name with another extension is refused
    rather than given PNG bytes under a name that says otherwise."""
    if out.suffix and out.suffix.lower() != ".png":
        raise RectonnxError(f"{out}: show writes PNG images only, not '{out.suffix}'; give an "
                            f"output name ending in .png (e.g. {out.with_suffix('.png').name}) "
                            "and convert it afterwards if you need another format")


def cmd_show(args: argparse.Namespace) -> int:
    from ..files import check_output_path, write_bytes
    from ..settings import Settings
    from .figures import MIN_PANEL, encode_png, kernel_figure, read_image

    out = check_output_path(args.output, args.calib, args.image)
    (cam,), notes = Settings.build(**_camera_knobs(args)).network_cameras(_one_camera(args),
                                                                         None)
    _warn_all(args, notes)
    _png_output(out)
    image = None
    what = "the calibration's image" + (f" cropped to --crop {','.join(map(str, args.crop))}"
                                        if args.crop else "")
    where = str(args.calib)
    if args.image:
        image = read_image(args.image)
        ih, iw = image.shape[:2]
        if (iw, ih) != (cam.width, cam.height):
            if abs((iw / ih) / (cam.width / cam.height) - 1) > 0.01:
                raise RectonnxError(f"{args.image}: the image is {iw}x{ih} but the calibration "
                                    f"is {cam.width}x{cam.height} (another aspect ratio); use "
                                    "an image from this camera, or --crop")
            cam = cam.resized(iw, ih)
            what, where = "the image", str(args.image)
    if args.width is None and cam.width < MIN_PANEL:  # the panels default to its width
        raise RectonnxError(f"{where}: {what} is {cam.width}x{cam.height} pixels, too small "
                            f"to draw (show needs at least {MIN_PANEL} pixels of width); give "
                            f"--width {MIN_PANEL} or more to draw it enlarged")
    with Progress(args, "drawing"):
        fig = kernel_figure(cam, image, args.layer_scale, args.kernel, args.width,
                            args.columns, args.orientation)
    meta = {"Software": f"rectonnx {__version__}", "Description":
            f"RectConv kernels for {args.calib}: regular cyan, rectified red; right: largest "
            f"tap offset, 0 to {fig.max_offset:.3f} feature px"}
    write_bytes(out, encode_png(fig.image, meta))
    h, w = fig.image.shape[:2]
    _log(args, f"rectonnx: wrote {out} ({w}x{h}): {args.kernel}x{args.kernel} kernels, taps "
               f"{fig.layer_scale:g} px apart; regular in cyan, rectified in red; largest "
               f"offset {fig.max_offset:.2f} feature px at ({fig.max_at[0]:.0f}, "
               f"{fig.max_at[1]:.0f})")
    return EXIT_OK


class Bar:
    """A progress bar on stderr for `bench` (a terminal only, as every progress line)."""

    def __init__(self, args: argparse.Namespace, width: int = 24):
        self.on = getattr(args, "verbosity", 1) >= 1 and sys.stderr.isatty()
        self.width, self.shown = width, False

    def __call__(self, done: int, total: int, stage: str) -> None:
        if not self.on:
            return
        n = self.width * done // max(total, 1)
        sys.stderr.write(f"\r\033[Krectonnx: bench [{'#' * n}{'.' * (self.width - n)}] "
                         f"{done}/{total} {stage}")
        sys.stderr.flush()
        self.shown = True

    def close(self) -> None:
        if self.shown:
            sys.stderr.write("\r\033[K")
            sys.stderr.flush()


def cmd_bench(args: argparse.Namespace) -> int:
    from ..runtimes.bench import bench, bench_table

    bar = Bar(args)
    try:
        res = bench(args.original, args.rewritten, runtime=args.runtime, threads=args.threads,
                    runs=args.runs, warmup=args.warmup, input_size=args.input_size,
                    memory=not args.no_memory, profile=not args.no_profile, progress=bar)
    finally:
        bar.close()
    if args.json:
        print(json.dumps(res.as_dict(), indent=2))
        _log(args, bench_table(res))
    else:
        print(bench_table(res))
    return EXIT_OK


def _ops_summary(records) -> str:
    """'rectonnx: also rectified 2 of 2 MaxPool, 1 of 6 Resize (...)' for --ops."""
    kinds: dict[str, list[int]] = {}
    notes: dict[str, set[str]] = {}
    for r in records:
        k = kinds.setdefault(r.op, [0, 0])
        k[0] += r.converted
        k[1] += 1
        if not r.converted:
            notes.setdefault(r.op, set()).add(r.reason)
    parts = []
    for op, (done, total) in kinds.items():
        why = f" (others: {'; '.join(sorted(notes[op]))})" if op in notes else ""
        parts.append(f"{done} of {total} {op}{why}")
    return "rectonnx: also rectified " + ", ".join(parts)


def cmd_calib_convert(args: argparse.Namespace) -> int:
    from ..cameras.formats.native import dumps
    from ..files import write_text

    cam = load_camera(args.calib, camera=args.camera)
    text = dumps(cam)
    if args.output == "-":
        sys.stdout.write(text)
    else:
        write_text(args.output, text, source=args.calib)
        _log(args, f"rectonnx: wrote {cam.model} {cam.width}x{cam.height} -> {args.output}")
    return EXIT_OK


def cmd_kernels(args: argparse.Namespace) -> int:
    from ..runtimes.kernels import status

    st = status()
    if args.verbosity:
        print("\n".join(st.lines()))
    if "onnxruntime" in st.problems:
        raise RectonnxError(st.problems["onnxruntime"])
    return EXIT_OK


def cmd_kernels_build(args: argparse.Namespace) -> int:
    from ..runtimes.kernels_build import build

    st = build(out=args.out, source=args.source, onnxruntime_include=args.onnxruntime_include,
               openvino=not args.no_openvino, jobs=args.jobs,
               progress=lambda msg: _log(args, msg, 2))
    if args.verbosity:
        print("\n".join(st.lines()))
    return EXIT_OK
