"""The benchmarks' timing loop (tools.support.common.interleaved): every round runs each call
in turn; with a block, each call untimed for `settle` seconds, then `block` times timed in a
row, so a session is never timed within that time of another session's run (onnxruntime's
threads spin)."""

from __future__ import annotations

import time

import pytest

from tools.support.common import interleaved


def test_run_by_run_times_every_call_in_order():
    seen = []
    times = interleaved({"a": lambda: seen.append("a"), "b": lambda: seen.append("b")}, 3)
    assert seen == ["a", "b"] * 3
    assert {k: len(v) for k, v in times.items()} == {"a": 3, "b": 3}


def test_blocks_run_each_call_in_a_row_after_an_untimed_run():
    seen = []
    times = interleaved({"a": lambda: seen.append("a"), "b": lambda: seen.append("b")}, 2,
                        block=3, settle=0.0)  # one untimed run
    assert seen == (["a"] * 4 + ["b"] * 4) * 2  # one untimed, three timed, per round
    assert {k: len(v) for k, v in times.items()} == {"a": 6, "b": 6}


def test_the_untimed_runs_last_the_settling_time():
    seen = []
    times = interleaved({"a": lambda: (seen.append("a"), time.sleep(0.01))}, 1, block=2,
                        settle=0.05)
    assert len(times["a"]) == 2 and len(seen) >= 5 + 2  # 0.05 s of 0.01 s runs, then 2


def test_a_block_below_one_is_refused():
    with pytest.raises(ValueError, match="block must be at least 1"):
        interleaved({"a": lambda: None}, 1, block=0)
