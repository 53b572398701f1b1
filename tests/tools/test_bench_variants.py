"""tools.bench.models' variant names: what each asks of rewrite(), so that a timed row says
which settings made it, and a misspelt one stops the bench instead of timing the default."""
import pytest

from rectonnx.geometry.forms import KERNEL_COST_MODELS
from tools.bench.models import VARIANTS, variant_settings


def test_a_variant_with_a_cost_table_times_that_table():
    table = KERNEL_COST_MODELS["onnxruntime"]
    knobs = variant_settings(f"kernels,no-fold,cost={table}")
    assert knobs == {**VARIANTS["kernels,no-fold"], "cost_model": table}


@pytest.mark.parametrize("spec", ["auto,tol=1.5,cost=epyc-avx2-2026-12-21",
                                  "auto,cost=epyc-avx2-2026-12-21,tol=1.5"])
def test_a_tolerance_and_a_cost_table_combine_in_either_order(spec):
    knobs = variant_settings(spec)
    assert knobs["tile_tolerance"] == 1.5 and knobs["cost_model"] == "epyc-avx2-2026-12-21"
    assert {k: v for k, v in knobs.items() if k not in ("tile_tolerance", "cost_model")} == \
        VARIANTS["auto"]


def test_an_unknown_variant_stops_the_bench():
    with pytest.raises(SystemExit, match="unknown variant 'kernel'"):
        variant_settings("kernel,cost=x")


@pytest.mark.parametrize("spec", ["kernels,cost=", "kernels,tables=x", "auto,tol=1,tol=2"])
def test_an_empty_unknown_or_repeated_option_stops_the_bench(spec):
    """never a silent default: 'cost=' would otherwise time the default table"""
    with pytest.raises(SystemExit, match="is not an option"):
        variant_settings(spec)
