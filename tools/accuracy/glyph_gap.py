"""Issue 19's glyph-gap criterion: per-band glyph mIoU and the share of the Distorted ->
Oracle gap that RectConv and the scale attempts (layer_scale.py) close, written to
docs/glyph_gap.json and docs/glyph_gap.md.

    # the baseline (distorted, rectconv_up, oracle; reference comes with every run):
    PYTHONPATH=. python tools/accuracy/run.py --surface-report --out /tmp/base \
        --cameras woodscape,t265,tumvi,ocam,woodscape_down50 --worlds upright \
        --tasks glyphs --methods distorted,rectconv_up,oracle --seeds 5
    # the attempts on the same cameras and seeds, with the baseline's band scores:
    PYTHONPATH=. python tools/accuracy/glyph_gap.py --baseline /tmp/base/surfaces.json \
        --attempts stem1.0_rest0.9,stem1.0_rest1.1,rf1.0 --seeds 5
    PYTHONPATH=. python tools/accuracy/glyph_gap.py --report-only

Attempt names: `stem<a>_rest<b>` (scale a for the stem, b for deeper layers), `rf<f>` (the
scale measured over f x each layer's receptive field), `ref<f>` (every tap spacing f pixels
of the image centre: the perspective reference's scale).
"""

from __future__ import annotations

import argparse
import json
import re
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from tools.accuracy import experiments as X  # noqa: E402
from tools.accuracy import layer_scale as L  # noqa: E402
from tools.accuracy.render import central_focal  # noqa: E402
from tools.accuracy.report import gap_closed, pct  # noqa: E402
from tools.accuracy.run import fit, load_full  # noqa: E402

CAMERAS = "woodscape,t265,tumvi,ocam,woodscape_down50"
GAP_BANDS = ("60-80", "80+")
TARGET = 0.8


def choice(name: str) -> L.Choice | None:
    """The layer_scale choice an attempt's name stands for (None: today's)."""
    if re.fullmatch(r"ref([0-9.]+)", name):
        return None
    m = re.fullmatch(r"stem([0-9.]+)_rest([0-9.]+)", name)
    if m:
        return L.stem_scale(float(m[1]), float(m[2]))
    m = re.fullmatch(r"rf([0-9.]+)", name)
    if m:
        return L.receptive_window(float(m[1]))
    raise SystemExit(f"unknown attempt {name!r}")


def attempts_methods(names: list[str]):
    """build_methods' `more` hook: RectConv (camera up) under each attempt."""
    def more(path, cam, size, prep, taps):
        net_cam = cam.resized(size[1], size[0])
        out = []
        for n in names:
            m = re.fullmatch(r"ref([0-9.]+)", n)
            length = float(m[1]) / central_focal(net_cam) if m else None
            out.append(L.rectconv_with(n, choice(n), path, cam, size, prep, taps,
                                       length=length, orientation="up"))
        return out
    return more


def run(args) -> None:
    out = args.out / "glyph_gap.json"
    data = json.loads(out.read_text()) if out.is_file() else {"cameras": {}, "commands": []}
    data["commands"].append(sys.argv[1:])
    seeds = list(range(args.seeds))
    if args.baseline:
        base = json.loads(Path(args.baseline).read_text())
        data["baseline_seeds"] = base["settings"]["seeds"]
        for key, e in base["cameras"].items():
            res = e["glyphs"]["upright"]
            data["cameras"].setdefault(key, {})["band_scores"] = res["band_scores"]
            data["cameras"][key]["band_pixels"] = {
                b: s["pixels"] for b, s in res["band_scores"]["distorted"].items()}
    names = [n for n in args.attempts.split(",") if n] if args.attempts else []
    if names:
        data["attempt_seeds"] = seeds
    for key in args.cameras.split(",") if names else ():
        t0 = time.time()
        _, _, full, _ = load_full(key)
        geo = X.geometry(key, fit(full))
        r = X.run_glyphs(geo, seeds, names=("none",), extras=False,
                         more=attempts_methods(names))["results"]
        bs = data["cameras"].setdefault(key, {}).setdefault("band_scores", {})
        bs.update({n: r["band_scores"][n] for n in names})
        print(f"{key} done in {time.time() - t0:.0f}s", flush=True)
        out.write_text(json.dumps(data, indent=1))
    out.write_text(json.dumps(data, indent=1))
    write_markdown(args.out / "glyph_gap.md", data)


NOTES = "<!-- notes: hand-written below, kept when the tables are regenerated -->"


def write_markdown(path: Path, data: dict) -> None:
    """The generated tables, then whatever the file had after NOTES."""
    old = path.read_text() if path.is_file() else ""
    kept = old[old.index(NOTES):] if NOTES in old else NOTES + "\n"
    path.write_text(markdown(data) + "\n" + kept)


BASE_METHODS = {"distorted", "rectconv_up", "oracle", "reference"}


def attempt_names(data: dict) -> list[str]:
    """The attempts measured on any camera (every method but the baseline's)."""
    return sorted({m for e in data["cameras"].values() for m in e["band_scores"]}
                  - BASE_METHODS)


def gap_table(data: dict) -> str:
    """camera x band: Distorted / RectConv / Oracle / reference mIoU and the gap closed."""
    rows = ["| camera | band | pixels | Distorted | RectConv (up) | Oracle | reference | "
            "gap closed (Oracle) | gap closed (reference) |", "|" + "---|" * 9]
    for key, e in data["cameras"].items():
        bs = e["band_scores"]
        for b in GAP_BANDS:
            d, r, o, ref = (bs[m][b]["miou"] for m in ("distorted", "rectconv_up", "oracle",
                                                      "reference"))
            rows.append(f"| {key} | {b} | {e['band_pixels'][b]} | {d:.3f} | {r:.3f} | "
                        f"{o:.3f} | {ref:.3f} | {pct(gap_closed(r, d, o))} | "
                        f"{pct(gap_closed(r, d, ref))} |")
    return "\n".join(rows)


def attempts_table(data: dict) -> str:
    """Per attempt, camera and band: mIoU, its change from RectConv (up), and gap closed."""
    names = attempt_names(data)
    head = ["attempt"] + [f"{k} {b}" for k in data["cameras"] for b in GAP_BANDS]
    rows = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for m in ["rectconv_up"] + names:
        cells = [m]
        for e in data["cameras"].values():
            bs = e["band_scores"]
            for b in GAP_BANDS:
                if m not in bs:
                    cells.append("-")
                    continue
                v, d, o = bs[m][b]["miou"], bs["distorted"][b]["miou"], bs["oracle"][b]["miou"]
                delta = "" if m == "rectconv_up" else \
                    f" ({v - bs['rectconv_up'][b]['miou']:+.3f})"
                cells.append(f"{v:.3f}{delta} {pct(gap_closed(v, d, o))}")
        rows.append("| " + " | ".join(cells) + " |")
    return "\n".join(rows)


def inner_table(data: dict) -> str:
    """What each attempt does to the bands the criterion leaves out (0-30, 30-60): its mIoU
    change from RectConv (up) there, per camera."""
    names = attempt_names(data)
    head = ["attempt"] + [f"{k} 0-30 / 30-60" for k in data["cameras"]]
    rows = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for m in names:
        cells = [m]
        for e in data["cameras"].values():
            bs = e["band_scores"]
            cells.append("-" if m not in bs else " / ".join(
                f"{bs[m][b]['miou'] - bs['rectconv_up'][b]['miou']:+.3f}"
                for b in ("0-30", "30-60")))
        rows.append("| " + " | ".join(cells) + " |")
    return "\n".join(rows)


def lifts_everywhere(data: dict, name: str) -> bool:
    """The issue's bar for keeping an attempt: above RectConv (up) in both bands on every
    camera."""
    return all(name in e["band_scores"] and all(
        e["band_scores"][name][b]["miou"] > e["band_scores"]["rectconv_up"][b]["miou"]
        for b in GAP_BANDS) for e in data["cameras"].values())


def markdown(data: dict) -> str:
    out = ["# Glyph mIoU gap by band (issue 19)", "",
           "Generated by `tools/accuracy/glyph_gap.py` from `docs/glyph_gap.json`. Commands "
           "(the baseline's run.py command is in the module docstring):", ""]
    out += ["    PYTHONPATH=. python tools/accuracy/glyph_gap.py " + " ".join(c)
            for c in data["commands"]]
    out += ["", f"Seeds: baseline {data.get('baseline_seeds')}, attempts "
            f"{data.get('attempt_seeds', '-')}. mIoU of each band's confusion pooled over "
            "seeds; gap closed = (m - Distorted) / (target - Distorted), target the Oracle "
            f"(dense tiles) or the perspective reference. The issue's bar: >= "
            f"{TARGET:.0%} in 60-80 and 80+ on every camera.", "", gap_table(data), ""]
    names = attempt_names(data)
    if names:
        out += ["Attempts (mIoU, change from RectConv (up) in brackets, gap closed to the "
                "Oracle; `stem<a>_rest<b>`: scale a for the stem, b for every deeper layer, "
                "`stem<s>_rest<s>` is one --scale s; `rf<f>`: the spacing measured over f x "
                "each layer's receptive field; `ref<f>`: every spacing f pixels of the image "
                "centre; tools/accuracy/layer_scale.py):", "",
                attempts_table(data), "",
                "The same attempts in the inner bands (mIoU change from RectConv (up)):", "",
                inner_table(data), ""]
        out += [f"- `{n}` lifts both bands on every camera: "
                f"{'yes' if lifts_everywhere(data, n) else 'no'}" for n in names]
    return "\n".join(out) + "\n"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--cameras", default=CAMERAS)
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--baseline", default=None, help="a run.py --surface-report surfaces.json")
    ap.add_argument("--attempts", default="")
    ap.add_argument("--out", type=Path, default=ROOT / "docs")
    ap.add_argument("--report-only", action="store_true")
    args = ap.parse_args()
    if args.report_only:
        data = json.loads((args.out / "glyph_gap.json").read_text())
        write_markdown(args.out / "glyph_gap.md", data)
        return
    run(args)


if __name__ == "__main__":
    main()
