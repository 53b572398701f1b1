"""The `rectonnx` subcommands: each calls the Python API and prints what it did."""

from __future__ import annotations

import argparse
import json
import sys
import threading
import time
import warnings
from pathlib import Path

import numpy as np

from ..cameras import Camera, load_camera
from ..errors import RectonnxError
from ..settings import DEFAULT_OPS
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


def _layer_table(layers, offsets: bool = True) -> str:
    head = ("layer", "kernel", "stride", "dilation", "input scale", "max offset", "formulation")
    rows = [head if offsets else head[:5] + head[6:]]
    for r in layers:
        row = (r.name, _xy(r.kernel), _xy(r.stride), _xy(r.dilation),
               _xy(r.input_scale) if any(r.input_scale) else "-",
               f"{r.max_offset:.2f}" if r.converted else "-",
               _formulation(r) if r.converted else f"Conv ({r.reason})")
        rows.append(row if offsets else row[:5] + row[6:])
    return _table(rows)


def _formulation(r) -> str:
    """The formulation column: a tiled layer with its tiles and the deviation reached."""
    if r.formulation != "tiled":
        return r.formulation
    return (f"tiled {r.tile[0]}x{r.tile[1]} ({r.tiles} tiles, deviation p99 "
            f"{r.tile_p99:.2f} / max {r.tile_deviation:.2f} px)")


def _merge_table(merges) -> str:
    """The merges whose inputs sit apart (odd input sizes): how far, and whose place."""
    rows = [("merge", "op", "inputs apart (image px)", "(input px)", "takes the place of")]
    for m in merges:
        rows.append((m.name, m.op, f"{m.misalignment:.2f}", f"{m.input_pixels:.2f}",
                     f"input {m.place} ({m.why})"))
    return _table(rows)


# ---------------------------------------------------------------- shared steps


def _camera(args: argparse.Namespace, warn: bool = True) -> tuple[Camera, Camera]:
    """(the calibration as read, the camera the network sees: with --up and --crop), with
    the crop, input-size and coverage checks done."""
    from ..cameras.coverage import check_camera, check_crop, check_input_size

    raw = load_camera(args.calib, camera=args.camera)
    cam = raw
    up = getattr(args, "up", None)
    if up is not None:
        cam = cam.with_up(np.asarray(up))  # Camera normalises it
    crop = getattr(args, "crop", None)
    if crop is not None:
        check_crop(cam, crop)
        cam = cam.cropped(*crop)
    check_input_size(cam, getattr(args, "input_size", None), getattr(args, "stretch", False))
    sized = cam.resized(args.input_size[1], args.input_size[0]) \
        if getattr(args, "input_size", None) else cam
    for w in check_camera(sized, str(args.calib)):
        if warn:
            _warn(args, w)
        args.warnings.append(w)
    return raw, cam


def _crop_up(args: argparse.Namespace) -> dict:
    """--crop / --up as settings (only those given)."""
    out = {}
    if getattr(args, "crop", None) is not None:
        out["crop"] = tuple(args.crop)
    if getattr(args, "up", None) is not None:
        out["up"] = tuple(float(v) for v in args.up)
    return out


# ---------------------------------------------------------------- subcommands


def cmd_rewrite(args: argparse.Namespace) -> int:
    from ..files import check_output_path, save_model
    from ..rewriter import Report, rewrite

    src, out = Path(args.model), Path(args.output)
    check_output_path(out, src, args.calib)
    raw, cam = _camera(args)
    report = Report()
    t0 = time.perf_counter()
    with Progress(args, "rewriting"), warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        model = rewrite(src, raw, input_size=args.input_size, include=args.include,
                        exclude=args.exclude, orientation=args.orientation, scale=args.scale,
                        report=report, ops=args.ops, min_offset=args.min_offset,
                        depthwise=not args.no_depthwise, layout=args.layout,
                        form=args.form, tile_tolerance=args.tile_tolerance,
                        **_crop_up(args))
    for w in caught:
        if issubclass(w.category, RuntimeWarning):  # numpy arithmetic, not the user's concern
            _log(args, f"rectonnx: note: {w.message}", 2)
            continue
        _warn(args, str(w.message))
        args.warnings.append(str(w.message))
    conv = report.converted
    ops_done = [r for r in report.ops if r.converted]
    if not conv and "conv" not in report.settings["ops"]:
        if not ops_done:
            kinds = ", ".join(report.settings["ops"]) or "none"
            raise RectonnxError(
                f"{src}: nothing was rectified: 'conv' is not in --ops ({kinds}), and no "
                f"node of those kinds could be ({len(report.ops)} found); nothing written to "
                f"{out}. Add conv to --ops (the default is "
                f"{','.join(DEFAULT_OPS)})")
    elif not conv:
        kinds = sorted({r.reason for r in report.layers})
        n = len(report.layers)
        raise RectonnxError(
            f"{src}: no Conv was rectified ({n} Conv layer{'' if n == 1 else 's'}"
            + (f": {', '.join(kinds)}" if kinds else "") + "); nothing written to "
            f"{out}. " + ("Check --include/--exclude" if "not selected" in kinds else
                          "rectonnx only changes 2D Convs with a kernel larger than 1x1"))
    partial = [r for r in conv if r.fallback]
    if partial:
        worst = max(partial, key=lambda r: r.fallback)
        msg = (f"{len(partial)} rectified Conv layers keep the regular kernel at some output "
               f"locations, whose taps have no ray in the calibration (most: {worst.fallback} "
               f"in '{worst.name}')")
        _warn(args, msg)
        args.warnings.append(msg)
    with Progress(args, f"writing {out}"):
        save_model(model, out, source=src)
    elapsed = time.perf_counter() - t0
    if args.json:
        summary = {"schema": SUMMARY_SCHEMA, "rectonnx": __version__, "input": str(src),
                   "calibration": str(args.calib), "output": str(out),
                   "seconds": round(elapsed, 3), "converted": len(conv),
                   "total_conv": len(report.layers), "warnings": args.warnings,
                   **report.as_dict()}
        print(json.dumps(summary, indent=2))
    if args.verbosity >= 1 and report.layers:
        print(_layer_table(report.layers), file=sys.stderr)
    if args.verbosity >= 1 and report.merges:
        print(_merge_table(report.merges), file=sys.stderr)
    w, h = report.settings["input_size"]
    meta = {p.key: p.value for p in model.metadata_props}
    _log(args, f"settings: {meta.get('rectonnx.settings')}; calibration sha256 "
               f"{meta.get('rectonnx.calibration_sha256')}", 2)
    _log(args, f"rectonnx: {len(conv)} of {len(report.layers)} Conv layers rectified for "
               f"{cam.model} {w}x{h} in {elapsed:.1f} s -> {out}")
    if report.ops:  # issue 10: pooling / ConvTranspose / Resize
        _log(args, _ops_summary(report.ops))
    return EXIT_OK


def cmd_check(args: argparse.Namespace) -> int:
    from ..verify import check

    raw, _ = _camera(args)
    with Progress(args, "checking") as prog:
        res = check(args.model, raw, args.rewritten, seed=args.seed, tolerance=args.tolerance,
                    use_torch=not args.no_torch, progress=prog.set, **_crop_up(args))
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
    ref = "numpy and torchvision" if res.torch else "numpy (torch not installed)"
    if res.ok:
        _log(args, f"rectonnx: check passed: {len(res.items)} checks, per-layer reference "
                   f"{ref}")
        return EXIT_OK
    print(f"rectonnx: check FAILED: {n_bad} of {len(res.items)} checks", file=sys.stderr)
    return EXIT_CHECK_FAILED


def cmd_info(args: argparse.Namespace) -> int:
    from ..inspection import inspect_model

    cam = _camera(args)[1] if args.calib else None
    with Progress(args, "tracing"):
        ins = inspect_model(args.model, cam, args.input_size)
    h, w = ins.input_size
    rep = ins.report
    if args.json:
        print(json.dumps({"input_size": [w, h], "size_source": ins.size_source,
                          "error": ins.error, "warnings": ins.warnings + args.warnings,
                          **rep.as_dict()}, indent=2))
        return EXIT_OK
    what = f"for {cam.model} {w}x{h}" if cam is not None else \
        f"at {w}x{h} ({ins.size_source} size; offsets need a calibration)"
    print(f"{args.model}: {len(rep.layers)} Conv layers, traced {what}")
    if rep.layers:
        print(_layer_table(rep.layers, offsets=ins.with_camera))
    if rep.merges:
        print(_merge_table(rep.merges))
    for wmsg in ins.warnings:
        print(f"warning: {' '.join(wmsg.split())}")
    n = len(rep.converted)
    if ins.error:
        print(f"rewrite would stop: {' '.join(ins.error.split())}")
    else:
        print(f"rewrite would rectify {n} of {len(rep.layers)} Conv layers"
              + ("" if n else " (nothing to do: rewrite would refuse this model)"))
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
    from .figures import MIN_PANEL, encode_png, kernel_figure, read_image

    out = check_output_path(args.output, args.calib, args.image)
    cam = _camera(args)[1]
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


