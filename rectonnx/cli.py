"""The `rectonnx` command line: subcommands that call the Python API.

Exit codes: 0 success; 1 a failed `check`; 2 bad usage or bad input (RectonnxError, a
file that cannot be read or written), printed as one line on stderr; 3 an internal error
(a bug in rectonnx: one line asking for a report; `--debug` shows the traceback);
130 interrupted. Progress goes to stderr only when it is a terminal.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import threading
import time
import warnings
from pathlib import Path

import numpy as np

from . import __version__
from .cameras import Camera, load_camera
from .errors import RectonnxError

EXIT_OK, EXIT_CHECK_FAILED, EXIT_BAD_INPUT, EXIT_INTERNAL = 0, 1, 2, 3
SUMMARY_SCHEMA = 1  # version of the `rewrite --json` summary (docs/rewrite_summary.schema.json)


class UsageError(RectonnxError):
    pass


class _Parser(argparse.ArgumentParser):
    """argparse, but a usage error is one line (and exit code 2, as argparse has it)."""

    def error(self, message: str):  # type: ignore[override]
        self.exit(EXIT_BAD_INPUT, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


# ---------------------------------------------------------------- argument types


def _size(text: str) -> tuple[int, int]:
    """'WxH' -> (H, W)."""
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError as e:
        raise argparse.ArgumentTypeError(f"expected WIDTHxHEIGHT, e.g. 640x480, got '{text}'") \
            from e
    if w <= 0 or h <= 0 or w > 65536 or h > 65536:
        raise argparse.ArgumentTypeError(f"size must be between 1 and 65536, got '{text}'")
    return h, w


def _crop(text: str) -> tuple[int, int, int, int]:
    try:
        x, y, w, h = (int(v) for v in text.split(","))
    except ValueError as e:
        raise argparse.ArgumentTypeError(f"expected X,Y,WIDTH,HEIGHT, got '{text}'") from e
    if w <= 0 or h <= 0 or x < 0 or y < 0:
        raise argparse.ArgumentTypeError(f"crop must have x, y >= 0 and a positive size, got "
                                         f"'{text}'")
    return x, y, w, h


def _up(text: str) -> tuple[float, float, float]:
    try:
        v = tuple(float(t) for t in text.split(","))
    except ValueError as e:
        raise argparse.ArgumentTypeError(f"expected X,Y,Z, got '{text}'") from e
    if len(v) != 3 or not all(math.isfinite(t) for t in v) or not any(v):
        raise argparse.ArgumentTypeError(f"expected three finite numbers X,Y,Z, not all zero, "
                                         f"got '{text}'")
    return v  # type: ignore[return-value]


def _finite(text: str, zero_ok: bool) -> float:
    """A finite number > 0 (or >= 0 with `zero_ok`), for --scale and --min-offset."""
    try:
        v = float(text)
    except ValueError as e:
        raise argparse.ArgumentTypeError(f"expected a number, got '{text}'") from e
    if not ((v >= 0 if zero_ok else v > 0) and v < float("inf")):
        raise argparse.ArgumentTypeError(
            f"must be a number >= 0, got '{text}'" if zero_ok else
            f"must be a positive number, got '{text}'")
    return v


def _positive(text: str) -> float:
    return _finite(text, zero_ok=False)


def _non_negative(text: str) -> float:
    return _finite(text, zero_ok=True)


def _index(text: str) -> int:
    try:
        v = int(text)
    except ValueError as e:
        raise argparse.ArgumentTypeError(f"expected a camera index (0, 1, ...), got '{text}'") \
            from e
    if v < 0:
        raise argparse.ArgumentTypeError(f"camera index must be >= 0, got {v}")
    return v


# ---------------------------------------------------------------- output helpers
def _ops(text: str) -> tuple[str, ...]:
    from .spatial_ops import parse_ops

    try:
        return parse_ops(text)
    except RectonnxError as e:
        raise argparse.ArgumentTypeError(str(e)) from e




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
               r.formulation if r.converted else f"Conv ({r.reason})")
        rows.append(row if offsets else row[:5] + row[6:])
    return _table(rows)


# ---------------------------------------------------------------- shared steps


def _camera(args: argparse.Namespace, warn: bool = True) -> Camera:
    """The calibration, cropped, with the input-size and coverage checks done."""
    from .plan import check_camera, check_crop, check_input_size

    cam = load_camera(args.calib, camera=args.camera)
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
    return cam


# ---------------------------------------------------------------- subcommands


def cmd_rewrite(args: argparse.Namespace) -> int:
    from .files import check_output_path, save_model
    from .rewrite import Report, rewrite

    src, out = Path(args.model), Path(args.output)
    check_output_path(out, src, args.calib)
    cam = _camera(args)
    report = Report()
    t0 = time.perf_counter()
    with Progress(args, "rewriting"), warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        model = rewrite(src, cam, input_size=args.input_size, include=args.include,
                        exclude=args.exclude, orientation=args.orientation, scale=args.scale,
                        report=report, ops=args.ops, min_offset=args.min_offset,
                        depthwise=not args.no_depthwise)
    for w in caught:
        if issubclass(w.category, RuntimeWarning):  # numpy arithmetic, not the user's concern
            _log(args, f"rectonnx: note: {w.message}", 2)
            continue
        _warn(args, str(w.message))
        args.warnings.append(str(w.message))
    conv = report.converted
    if not conv:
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
    if args.verbosity >= 1:
        print(_layer_table(report.layers), file=sys.stderr)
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
    from .verify import check

    cam = _camera(args)
    with Progress(args, "checking") as prog:
        res = check(args.model, cam, args.rewritten, seed=args.seed, tolerance=args.tolerance,
                    use_torch=not args.no_torch, progress=prog.set)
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
    from .plan import inspect_model

    cam = _camera(args) if args.calib else None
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
    for wmsg in ins.warnings:
        print(f"warning: {' '.join(wmsg.split())}")
    n = len(rep.converted)
    if ins.error:
        print(f"rewrite would stop: {' '.join(ins.error.split())}")
    else:
        print(f"rewrite would rectify {n} of {len(rep.layers)} Conv layers"
              + ("" if n else " (nothing to do: rewrite would refuse this model)"))
    return EXIT_OK


def cmd_show(args: argparse.Namespace) -> int:
    from .figures import encode_png, kernel_figure, read_image
    from .files import check_output_path, write_bytes

    out = check_output_path(args.output, args.calib, args.image)
    cam = _camera(args)
    image = None
    if args.image:
        image = read_image(args.image)
        ih, iw = image.shape[:2]
        if (iw, ih) != (cam.width, cam.height):
            if abs((iw / ih) / (cam.width / cam.height) - 1) > 0.01:
                raise RectonnxError(f"{args.image}: the image is {iw}x{ih} but the calibration "
                                    f"is {cam.width}x{cam.height} (another aspect ratio); use "
                                    "an image from this camera, or --crop")
            cam = cam.resized(iw, ih)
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
    from .cameras.formats.native import dumps
    from .files import write_text

    cam = load_camera(args.calib, camera=args.camera)
    text = dumps(cam)
    if args.output == "-":
        sys.stdout.write(text)
    else:
        write_text(args.output, text, source=args.calib)
        _log(args, f"rectonnx: wrote {cam.model} {cam.width}x{cam.height} -> {args.output}")
    return EXIT_OK


# ---------------------------------------------------------------- parser


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(
        prog="rectonnx",
        description="Adapt CNNs trained on perspective images to fisheye cameras (RectConv), "
                    "as an ONNX graph pass.",
        epilog="exit codes: 0 ok, 1 check failed, 2 bad usage or input, 3 internal error. "
               "Run 'rectonnx COMMAND --help' for a command's options.")
    p.add_argument("--version", action="version", version=f"rectonnx {__version__}")
    p.add_argument("--debug", action="store_true", help="show tracebacks for errors")
    sub = p.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser,
                           help="what to do (each has its own --help)")

    def common(sp: argparse.ArgumentParser) -> None:
        sp.add_argument("-q", "--quiet", dest="verbosity", action="store_const", const=0,
                        default=1, help="print nothing but errors")
        sp.add_argument("-v", "--verbose", dest="verbosity", action="store_const", const=2,
                        help="print more detail (settings, calibration hash)")
        sp.add_argument("--debug", action="store_true", default=argparse.SUPPRESS,
                        help="show tracebacks for errors")

    def camera_opts(sp: argparse.ArgumentParser, size: bool = True) -> None:
        sp.add_argument("--camera", type=_index, default=0, metavar="INDEX",
                        help="camera index in a multi-camera calibration (default 0)")
        sp.add_argument("--crop", type=_crop, metavar="X,Y,W,H",
                        help="the network sees this crop of the calibrated image")
        sp.add_argument("--up", type=_up, metavar="X,Y,Z",
                        help="the world's up direction in the camera frame, which the kernels "
                             "keep vertical (default: the calibration's; -y for formats "
                             "without one, WoodScape's from its extrinsics)")
        if size:
            sp.add_argument("--input-size", type=_size, metavar="WxH",
                            help="network input size; the (cropped) camera image is resized "
                                 "to it (default: the calibration's size)")
            sp.add_argument("--stretch", action="store_true",
                            help="allow an --input-size whose aspect ratio differs from the "
                                 "camera's (an uneven resize)")

    rw = sub.add_parser("rewrite", help="rectify a model's convolutions for a camera",
                        description="Replace every Conv with a kernel > 1 by a DeformConv "
                                    "with constant offsets computed from the calibration. "
                                    "Prints a per-layer table on stderr.")
    rw.add_argument("model", help="input ONNX model (never modified)")
    rw.add_argument("calib", help="calibration file (any supported format)")
    rw.add_argument("output", help="output ONNX model (written atomically; not the input)")
    camera_opts(rw)
    rw.add_argument("--include", metavar="REGEX",
                    help="only rectify Conv nodes whose name matches")
    rw.add_argument("--exclude", metavar="REGEX",
                    help="never rectify Conv nodes whose name matches")
    rw.add_argument("--orientation", choices=["up", "image"], default="up",
                    help="kernel rows follow the camera's up direction (default) or the "
                         "image's local x axis")
    rw.add_argument("--ops", type=_ops, default=None, metavar="KINDS",
                    help="operator kinds to rectify, comma-separated from conv, pool, "
                         "convtranspose, resize, or 'all' (default: "
                         "conv,convtranspose,resize)")
    rw.add_argument("--scale", type=_positive, default=1.0,
                    help="size of the rectified kernel relative to the measured tap spacing "
                         "(default 1.0)")
    rw.add_argument("--min-offset", type=_non_negative, default=0.0, metavar="PX",
                    help="keep a Conv whose largest offset is below PX input-feature pixels "
                         "(default 0: rectify every layer); a speed setting, reported")
    rw.add_argument("--no-depthwise", action="store_true",
                    help="keep depthwise Convs as Convs (onnxruntime's DeformConv costs "
                         "10-40x a depthwise Conv); a speed setting, reported")
    rw.add_argument("--json", action="store_true",
                    help="print a machine-readable summary on stdout "
                         "(docs/rewrite_summary.schema.json)")
    common(rw)
    rw.set_defaults(func=cmd_rewrite)

    ck = sub.add_parser("check", help="verify a rewritten model against its original",
                        description="Check that OUT was rewritten from IN for CALIB and that "
                                    "each DeformConv computes what an independent reference "
                                    "(numpy; torchvision when installed) computes on the same "
                                    "input. Exit 0 pass, 1 fail.")
    ck.add_argument("model", help="original ONNX model")
    ck.add_argument("calib", help="calibration file the model was rewritten for")
    ck.add_argument("rewritten", help="rewritten ONNX model")
    camera_opts(ck, size=False)
    ck.add_argument("--seed", type=int, default=0, help="seed of the random input (default 0)")
    ck.add_argument("--tolerance", type=_positive, default=1e-4,
                    help="largest per-layer error, relative to the layer output's largest "
                         "value (default 1e-4)")
    ck.add_argument("--no-torch", action="store_true",
                    help="skip the torchvision reference even if torch is installed")
    ck.add_argument("--json", action="store_true", help="print the results as JSON on stdout")
    common(ck)
    ck.set_defaults(func=cmd_check, input_size=None)

    inf = sub.add_parser("info", help="list a model's Convs and what rewrite would do",
                         description="Every Conv with its kernel, stride, dilation and traced "
                                     "input scale, and what rewrite would do to it (with CALIB "
                                     "also the largest offset). Writes nothing.")
    inf.add_argument("model", help="ONNX model")
    inf.add_argument("calib", nargs="?", help="calibration file (optional)")
    camera_opts(inf)
    inf.add_argument("--json", action="store_true", help="print the table as JSON on stdout")
    common(inf)
    inf.set_defaults(func=cmd_info)

    sh = sub.add_parser("show", help="draw the rectified kernels of a calibration (PNG)",
                        description="Draw kernel footprints over the image, regular (cyan) vs "
                                    "rectified (red), and a heat map of the largest offset.")
    sh.add_argument("calib", help="calibration file")
    sh.add_argument("-o", "--output", required=True, metavar="PNG", help="output PNG path")
    sh.add_argument("--image", metavar="IMG",
                    help="draw over this image from the camera (PNG; any format with Pillow)")
    sh.add_argument("--layer-scale", type=_positive, metavar="S",
                    help="image pixels between kernel taps, i.e. a layer's input scale "
                         "(default: calibration width / 40)")
    sh.add_argument("--kernel", type=int, default=3, metavar="K", help="kernel size (default 3)")
    sh.add_argument("--width", type=int, metavar="PX",
                    help="width of each panel (default: calibration width, at most 960)")
    sh.add_argument("--columns", type=int, default=8, metavar="N",
                    help="kernels per row of the grid (default 8)")
    sh.add_argument("--orientation", choices=["up", "image"], default="up",
                    help="as for rewrite (default up)")
    camera_opts(sh, size=False)
    common(sh)
    sh.set_defaults(func=cmd_show, input_size=None)

    cal = sub.add_parser("calib", help="calibration utilities",
                         description="Calibration utilities.")
    calsub = cal.add_subparsers(dest="calib_command", metavar="ACTION", parser_class=_Parser,
                                help="what to do with the calibration")
    conv = calsub.add_parser("convert", help="write a calibration in rectonnx's own JSON",
                             description="Read a calibration in any supported format and "
                                         "write it in rectonnx's own JSON.")
    conv.add_argument("calib", help="calibration file (any supported format)")
    conv.add_argument("output", help="output JSON path, or - for stdout")
    conv.add_argument("--camera", type=_index, default=0, metavar="INDEX",
                      help="camera index in a multi-camera calibration (default 0)")
    common(conv)
    conv.set_defaults(func=cmd_calib_convert)
    cal.set_defaults(func=None, subparser=cal)
    return p


def _one_line(text: str) -> str:
    return " ".join(str(text).split())


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if getattr(args, "func", None) is None:
        (getattr(args, "subparser", None) or parser).print_help(sys.stderr)
        return EXIT_BAD_INPUT
    args.warnings = []
    debug = getattr(args, "debug", False)
    try:
        return int(args.func(args) or 0)
    except RectonnxError as e:
        if debug:
            raise
        print(f"rectonnx: error: {_one_line(e)}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except OSError as e:  # a file that cannot be read or written: the user's to fix
        if debug:
            raise
        where = f"{e.filename}: " if e.filename else ""
        print(f"rectonnx: error: {where}{_one_line(e.strerror or e)}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except KeyboardInterrupt:
        print("rectonnx: interrupted", file=sys.stderr)
        return 130
    except Exception as e:
        if debug:
            raise
        print(f"rectonnx: internal error: {type(e).__name__}: {_one_line(e)[:300]} -- this is "
              "a bug in rectonnx; run again with --debug for the traceback and report it",
              file=sys.stderr)
        return EXIT_INTERNAL


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
