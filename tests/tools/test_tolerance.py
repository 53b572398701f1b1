"""tools/accuracy/tolerance.py, the pricing of the tile tolerance: its variant names map to
the rewrite settings they claim, and latencies from bench runs of different days are each
divided by their own run's exact rewrite (ratios compare only within one run)."""

from __future__ import annotations

import json

import pytest

from tools.accuracy.tolerance import parse_variants, relative_latency


def test_variant_names_are_the_rewrite_settings():
    assert parse_variants("auto@0.5, tiled@1") == {
        "auto@0.5": {"form": "auto", "tile_tolerance": 0.5},
        "tiled@1": {"form": "tiled", "tile_tolerance": 1.0}}
    for bad in ("exact@1", "auto", "tiled@"):
        with pytest.raises(SystemExit, match="--variants"):
            parse_variants(bad)


def test_each_run_is_divided_by_its_own_exact_rewrite(tmp_path):
    def run(path, rows):
        path.write_text("\n".join(["| a table line |"] + [json.dumps(
            {"model": m, "variant": v, "rect_ms": ms}) for m, v, ms in rows]))
        return path

    a = run(tmp_path / "a.txt", [("ppocr", "default", 200.0), ("ppocr", "auto,tol=1", 180.0),
                                 ("lraspp", "default", 50.0)])
    b = run(tmp_path / "b.txt", [("ppocr", "default", 400.0), ("ppocr", "tiled,tol=0.25", 600.0),
                                 ("ppocr", "auto,tol=1", 100.0)])
    rel = relative_latency([a, b])
    assert rel == pytest.approx({"default": 1.0, "auto,tol=1": 0.9, "tiled,tol=0.25": 1.5})
