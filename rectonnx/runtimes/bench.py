"""`rectonnx bench`: what a rewritten model costs against its original, in one runtime, on
this machine, measured the way a user would before shipping it.

- Time: both models open side by side in one process (same runtime, same thread count);
  after the warm-up runs they run in alternating blocks of up to BLOCK timed runs, each
  block after SETTLE_S of untimed runs of its model (at least one), the order turning every
  round (original, rewritten; rewritten, original; ...), so that a change in the machine's
  load falls on both. Not run by run: onnxruntime's threads spin for more work after a run,
  and a model run right after the other shares the cores with them (for 50-120 ms:
  PP-OCRv4's original took 70-89 ms alternated run by run against 37-40 ms alone, which made
  its rewrite's ratio look 1.3x instead of 1.7x). Reported: each model's median, quartiles,
  min and max (ms) and the ratio of the medians (rewritten / original).
- Memory: each model is opened in a fresh child process that imports the runtime, opens
  the session and runs the model once; reported are that process's peak resident set
  (/proc's VmHWM, native memory included, which tracemalloc would not see; not ru_maxrss,
  which on Linux keeps the parent's peak across fork + exec) and its growth over the
  resident set just before the session was opened, once the session is open and once it
  has run (what the model, the session and its activation buffers cost).
- Time by op type: from onnxruntime's profiler, or OpenVINO's performance counters
  (PERF_COUNT), in separate sessions (profiling slows a run down), per run.
- The CPU (lscpu's model name, its avx2 / avx512 flags) and the load average when the
  bench started, since ratios only compare within one run on one machine.
- The file size: the model file and the external-data files it names, nothing else.

What it feeds: a dynamic batch is 1, or for a rig model (`rectonnx.rig_cameras`) one frame
of its N cameras; a model that a runtime cannot run, an input with a zero dimension, a file
that is not an ONNX model and a thread count past MAX_THREADS_PER_CORE per core are errors
naming the model or the option, never a crash.
"""

from __future__ import annotations

import json
import os
import platform
import statistics
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import onnx

from ..errors import RectonnxError
from ..files import reads_as_onnx
from ..paths import check_input_file
from ..version import __version__
from .sessions import open_session, runtime_version

BENCH_SCHEMA = 1  # version of the `bench --json` document
PROFILE_RUNS = 3  # runs of each model under the profiler
BLOCK = 5  # timed runs of one model in a row (module docstring)
SETTLE_S = 0.25  # untimed runs before each block, at least one (onnxruntime spun 50-120 ms)
# --threads: at most this many per core (onnxruntime spent 40 s creating 3000 threads and
# crashed at 100000); oversubscribing a little is a measurement, thousands are a typo
MAX_THREADS_PER_CORE = 4
_FLOATS = {onnx.TensorProto.FLOAT: np.float32, onnx.TensorProto.FLOAT16: np.float16,
           onnx.TensorProto.DOUBLE: np.float64}
MEMORY_NOTE = ("peak_rss_mb: peak resident set (VmHWM) of a fresh process that imported "
               "the runtime, opened the session and ran the model once; session_mb: its "
               "growth over the process's resident set just before opening the session, "
               "while opening it; run_mb: the same growth including the run (the runtime's "
               "buffers for the activations)")


@dataclass
class ModelBench:
    """One model's numbers (milliseconds, megabytes)."""

    path: str
    file_mb: float
    median_ms: float
    q1_ms: float
    q3_ms: float
    min_ms: float
    max_ms: float
    times_ms: list[float]
    peak_rss_mb: float | None = None
    session_mb: float | None = None
    run_mb: float | None = None
    ops_ms: dict[str, float] = field(default_factory=dict)  # per run, by op type


@dataclass
class BenchResult:
    runtime: str
    runtime_version: str
    threads: int | None
    runs: int
    warmup: int
    inputs: dict[str, list[int]]
    cpu: dict
    original: ModelBench
    rewritten: ModelBench
    profile_runs: int

    @property
    def ratio(self) -> float:
        """Rewritten median / original median."""
        return self.rewritten.median_ms / self.original.median_ms

    def as_dict(self) -> dict:
        return {"schema": BENCH_SCHEMA, "rectonnx": __version__, "runtime": self.runtime,
                "runtime_version": self.runtime_version, "threads": self.threads,
                "runs": self.runs, "warmup": self.warmup,
                "order": f"alternating blocks of up to {BLOCK} runs, each after {SETTLE_S} s "
                         "of untimed runs",
                "inputs": self.inputs, "cpu": self.cpu, "memory": MEMORY_NOTE,
                "profile_runs": self.profile_runs, "original": asdict(self.original),
                "rewritten": asdict(self.rewritten), "ratio": self.ratio}


def cpu_info() -> dict:
    """lscpu's model name and the avx2 / avx512 flags (from /proc/cpuinfo where lscpu is
    missing), the core count and the load average now."""
    name, flags = "", ""
    try:
        text = subprocess.run(["lscpu"], capture_output=True, text=True, timeout=10,
                              env={**os.environ, "LC_ALL": "C"}).stdout
        for line in text.splitlines():
            key, _, value = line.partition(":")
            if key.strip() == "Model name" and not name:
                name = value.strip()
            elif key.strip() == "Flags":
                flags = value
    except (OSError, subprocess.SubprocessError):
        pass
    if not name or not flags:
        try:
            for line in Path("/proc/cpuinfo").read_text().splitlines():
                key, _, value = line.partition(":")
                if key.strip() == "model name" and not name:
                    name = value.strip()
                elif key.strip() == "flags" and not flags:
                    flags = value
        except OSError:
            pass
    wanted = sorted(f for f in flags.split() if f == "avx2" or f.startswith("avx512"))
    try:
        load = [round(v, 2) for v in os.getloadavg()]
    except OSError:
        load = []
    return {"model": name or platform.processor() or "unknown", "flags": wanted,
            "cores": os.cpu_count(), "load_average": load}


def cpu_line(cpu: dict) -> str:
    flags = " ".join(cpu["flags"]) or "no avx2/avx512"
    load = "/".join(f"{v:g}" for v in cpu["load_average"]) or "-"
    return f"cpu: {cpu['model']}; {flags}; {cpu['cores']} cores; load average {load}"


def _read(path: str | Path, what: str) -> onnx.ModelProto:
    p = check_input_file(path, what)
    if not reads_as_onnx(p):
        why = "an empty file" if p.stat().st_size == 0 else "its bytes are not a ModelProto"
        raise RectonnxError(f"{p}: not an ONNX model ({why}); give an ONNX model file")
    try:
        return onnx.load(str(p), load_external_data=False)
    except Exception as e:  # protobuf's DecodeError and friends
        raise RectonnxError(f"{p}: not an ONNX model ({type(e).__name__})") from None


def _tensors(graph: onnx.GraphProto):
    """Every tensor a graph stores: initializers and attribute tensors, bodies included."""
    yield from graph.initializer
    for n in graph.node:
        for a in n.attribute:
            if a.HasField("t"):
                yield a.t
            yield from a.tensors
            for g in ([a.g] if a.HasField("g") else []) + list(a.graphs):
                yield from _tensors(g)


def _external_files(proto: onnx.ModelProto, folder: Path) -> set[Path]:
    """The external-data files a model names (its tensors' `location`s, in every graph)."""
    out = set()
    for t in _tensors(proto.graph):
        if t.data_location == onnx.TensorProto.EXTERNAL:
            loc = next((e.value for e in t.external_data if e.key == "location"), None)
            if loc:
                out.add(folder / loc)
    return out


def _check_threads(threads: int | None) -> None:
    if threads is None:
        return
    cores = os.cpu_count() or 1
    most = MAX_THREADS_PER_CORE * cores
    if isinstance(threads, bool) or not isinstance(threads, int) or not 1 <= threads <= most:
        raise RectonnxError(f"--threads {threads}: give 1 to {most} ({MAX_THREADS_PER_CORE} per "
                            f"core of this machine's {cores} cores), or leave it out for the "
                            "runtime's own choice")


def _rig_batch(proto: onnx.ModelProto, where: str) -> int:
    """The batch a dynamic batch is fed: 1, or a rig model's camera count (one frame)."""
    text = next((p.value for p in proto.metadata_props if p.key == "rectonnx.rig_cameras"),
                "1")
    if not text.isdigit() or not 1 <= int(text) <= 1024:
        raise RectonnxError(f"{where}: metadata rectonnx.rig_cameras is {text!r}, not a "
                            "camera count; the model was edited")
    return int(text)


def _inputs(proto: onnx.ModelProto) -> dict[str, tuple[int, list[int | None]]]:
    """name -> (element type, dims with None for dynamic ones) of the fed inputs."""
    inits = {t.name for t in proto.graph.initializer}
    out = {}
    for i in proto.graph.input:
        if i.name in inits:
            continue
        t = i.type.tensor_type
        dims = [d.dim_value if d.HasField("dim_value") and d.dim_value > 0 else None
                for d in t.shape.dim]
        out[i.name] = (t.elem_type, dims)
    return out


def input_shapes(original: onnx.ModelProto, rewritten: onnx.ModelProto, names: tuple[str, str],
                 input_size: tuple[int, int] | None, batch: int = 1
                 ) -> dict[str, tuple[int, list[int]]]:
    """The shape each input is fed at: the two models must take the same inputs; a dim
    fixed in either model is used, a dynamic batch is `batch` (a rig's cameras), dynamic
    height and width come from `input_size` (H, W); a zero dimension is refused."""
    for proto, name in zip((original, rewritten), names, strict=True):
        for i in proto.graph.input:
            dims = [d.dim_value if d.HasField("dim_value") else None
                    for d in i.type.tensor_type.shape.dim]
            if any(d is not None and d <= 0 for d in dims):
                raise RectonnxError(f"{name}: input '{i.name}' is {_shape(dims)}, with a "
                                    "dimension of 0; bench feeds data, so every dimension "
                                    "must be at least 1")
    if not original.graph.node or not rewritten.graph.node:
        empty = names[0] if not original.graph.node else names[1]
        raise RectonnxError(f"{empty}: the model has no nodes; give an ONNX model to time")
    a, b = _inputs(original), _inputs(rewritten)
    if list(a) != list(b):
        raise RectonnxError(f"{names[0]} and {names[1]} take different inputs ({list(a)} and "
                            f"{list(b)}); bench compares a model with its own rewrite")
    out = {}
    for name, (ta, da) in a.items():
        tb, db = b[name]
        if ta != tb or len(da) != len(db) or any(
                x is not None and y is not None and x != y for x, y in zip(da, db, strict=True)):
            raise RectonnxError(
                f"{names[0]} and {names[1]} take different inputs: '{name}' is "
                f"{_describe(ta, da)} in the first and {_describe(tb, db)} in the second; "
                "bench compares a model with its own rewrite")
        if ta not in _FLOATS:
            raise RectonnxError(f"{names[0]}: input '{name}' is "
                                f"{onnx.TensorProto.DataType.Name(ta)}; bench feeds random "
                                "float images only")
        dims = [x if x is not None else y for x, y in zip(da, db, strict=True)]
        if dims and dims[0] is None:
            dims[0] = batch
        free = [k for k, d in enumerate(dims) if d is None]
        if free:
            if input_size is None or len(free) != 2:
                raise RectonnxError(f"{names[0]}: input '{name}' has dynamic dims "
                                    f"{_shape(dims)}; give --input-size WxH")
            dims[free[0]], dims[free[1]] = input_size
        elif input_size is not None and len(dims) == 4 and \
                tuple(input_size) not in ((dims[2], dims[3]), (dims[1], dims[2])):
            h, w = input_size
            raise RectonnxError(f"--input-size {w}x{h}: input '{name}' is fixed at "
                                f"{_shape(dims)}; leave --input-size out")
        out[name] = (ta, dims)
    return out


def _shape(dims: list[int | None]) -> str:
    return "x".join("?" if d is None else str(d) for d in dims)


def _describe(elem: int, dims: list[int | None]) -> str:
    return f"{onnx.TensorProto.DataType.Name(elem)} {_shape(dims)}"


def _feeds(shapes: dict[str, tuple[int, list[int]]], seed: int) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    return {n: rng.random(dims, dtype=np.float32).astype(_FLOATS[t])
            for n, (t, dims) in shapes.items()}


def _file_mb(path: Path, proto: onnx.ModelProto) -> float:
    """The model file and the external-data files it names (not every file whose name
    starts with the model's: an `m.onnx.bak` beside it is not the model's)."""
    files = {path, *_external_files(proto, path.parent)}
    return round(sum(p.stat().st_size for p in files if p.is_file()) / 1e6, 3)


def _stats(times: list[float], path: Path, file_mb: float) -> ModelBench:
    ms = [1e3 * t for t in times]
    q = statistics.quantiles(ms, n=4, method="inclusive") if len(ms) > 1 else ms * 3
    return ModelBench(str(path), file_mb, statistics.median(ms), q[0], q[2], min(ms),
                      max(ms), [round(t, 4) for t in ms])


def _run(session, feeds: dict[str, np.ndarray], path: Path, runtime: str) -> None:
    """One run; a runtime's failure (a model it cannot run) as an error naming the model."""
    try:
        session.run(feeds)
    except RectonnxError:
        raise
    except Exception as e:  # the runtimes raise their own types
        raise RectonnxError(f"{path}: {runtime} failed to run it: "
                            f"{' '.join(str(e).split())[:400]}") from None


def _memory(path: Path, runtime: str, threads: int | None,
            shapes: dict[str, tuple[int, list[int]]], seed: int) -> tuple[float, float, float]:
    """(peak RSS, its growth over the RSS before the session while opening it, and with
    one run; MB) of a child process that opens `path` in `runtime` and runs it once."""
    job = {"path": str(path), "runtime": runtime, "threads": threads, "seed": seed,
           "shapes": {k: [t, d] for k, (t, d) in shapes.items()}}
    here = str(Path(__file__).resolve().parents[2])  # this rectonnx, in the child too
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(
        [here] + [p for p in os.environ.get("PYTHONPATH", "").split(os.pathsep) if p])}
    proc = subprocess.run([sys.executable, "-c", "from rectonnx.runtimes.bench import "
                           "memory_child; memory_child()"], input=json.dumps(job),
                          capture_output=True, text=True, env=env)
    if proc.returncode != 0:
        tail = " ".join(proc.stderr.split())[-400:]
        raise RectonnxError(f"{path}: measuring its memory in a child process failed: {tail}")
    peak, opened, run = json.loads(proc.stdout.strip().splitlines()[-1])
    return peak, opened, run


def _status_kb(key: str) -> int | None:
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith(key + ":"):
                return int(line.split()[1])
    except OSError:
        pass
    return None


def _peak_kb() -> int:
    """This process's peak resident set (KB): /proc's VmHWM, else ru_maxrss. On Linux
    ru_maxrss carries the parent's peak across fork + exec (a child of a process holding two
    sessions would report the parent's gigabytes); VmHWM belongs to the process's own memory
    map, made new by exec."""
    hwm = _status_kb("VmHWM")
    if hwm is not None:
        return hwm
    import resource

    return int(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss)  # KB on Linux


def memory_child() -> None:
    """The child of `_memory`: reads its job on stdin, prints [peak, opened, run] MB."""
    job = json.loads(sys.stdin.read())
    if job["runtime"] == "openvino":
        import openvino  # noqa: F401  (its own footprint is not the model's)
    else:
        import onnxruntime  # noqa: F401
    before = _status_kb("VmRSS") or 0
    sess = open_session(job["path"], job["runtime"], threads=job["threads"])
    opened = _peak_kb()
    sess.run(_feeds({k: (t, d) for k, (t, d) in job["shapes"].items()}, job["seed"]))
    peak = _peak_kb()
    print(json.dumps([round(v / 1024, 1) for v in (peak, opened - before, peak - before)]))


def timed_block(call: Callable[[], object], n: int, settle: float = SETTLE_S,
                settled: Callable[[], None] | None = None,
                timed: Callable[[int], None] | None = None) -> list[float]:
    """The seconds of `n` runs of `call` in a row, after `settle` seconds of untimed runs
    (at least one): the other session's spinning threads (module docstring). `settled` is
    called after the untimed runs, `timed(j)` after the j-th timed one (progress)."""
    t0 = time.perf_counter()
    call()
    while time.perf_counter() - t0 < settle:
        call()
    if settled:
        settled()
    out = []
    for _ in range(n):
        t0 = time.perf_counter()
        call()
        out.append(time.perf_counter() - t0)
        if timed:
            timed(len(out))
    return out


def bench(original: str | Path, rewritten: str | Path, *, runtime: str = "onnxruntime",
          threads: int | None = None, runs: int = 10, warmup: int = 2,
          input_size: tuple[int, int] | None = None, seed: int = 0, memory: bool = True,
          profile: bool = True,
          progress: Callable[[int, int, str], None] | None = None) -> BenchResult:
    """Time `rewritten` against `original` in `runtime` (module docstring). `input_size`
    (H, W) fills dynamic spatial dims; `progress(done, total, stage)` is told each step."""
    if runs < 1:
        raise RectonnxError(f"--runs must be at least 1, got {runs}")
    if warmup < 0:
        raise RectonnxError(f"--warmup must be at least 0, got {warmup}")
    _check_threads(threads)
    say = progress or (lambda done, total, stage: None)
    paths = (Path(original), Path(rewritten))
    protos = (_read(paths[0], "ONNX model"), _read(paths[1], "ONNX model"))
    shapes = input_shapes(*protos, (str(paths[0]), str(paths[1])), input_size,
                          _rig_batch(protos[1], str(paths[1])))
    sizes = [_file_mb(p, proto) for p, proto in zip(paths, protos, strict=True)]
    del protos
    version = runtime_version(runtime)
    cpu = cpu_info()
    n_prof = min(PROFILE_RUNS, runs) if profile else 0
    blocks = [min(BLOCK, runs - b) for b in range(0, runs, BLOCK)]
    total = 2 + 2 * warmup + 2 * (runs + len(blocks)) + (2 + 2 * n_prof if profile else 0) + \
        (2 if memory else 0)
    done = 0

    def step(stage: str) -> None:
        nonlocal done
        done += 1
        say(done, total, stage)

    feeds = _feeds(shapes, seed)
    sessions = []
    for p, what in zip(paths, ("original", "rewritten"), strict=True):
        say(done, total, f"opening the {what} model")
        try:
            sessions.append(open_session(p, runtime, threads=threads))
        except RectonnxError as e:
            if str(p) in str(e):
                raise
            raise RectonnxError(f"{p}: {e}") from None
        except Exception as e:  # the runtimes raise their own types
            raise RectonnxError(f"{p}: {runtime} cannot open it: "
                                f"{' '.join(str(e).split())[:400]}") from None
        step(f"opened the {what} model")
    for k in range(warmup):
        for s, p, what in zip(sessions, paths, ("original", "rewritten"), strict=True):
            _run(s, feeds, p, runtime)
            step(f"warm-up {k + 1}/{warmup}, {what}")
    times: list[list[float]] = [[], []]
    for k, n in enumerate(blocks):
        for i in ((0, 1) if k % 2 == 0 else (1, 0)):
            what = ("original", "rewritten")[i]
            times[i] += timed_block(
                lambda s=sessions[i], p=paths[i]: _run(s, feeds, p, runtime), n,
                settled=lambda k=k, what=what: step(
                    f"block {k + 1}/{len(blocks)}, {what}, untimed runs"),
                timed=lambda j, what=what, i=i: step(f"run {len(times[i]) + j}/{runs}, {what}"))
    del sessions
    result = [_stats(t, p, mb) for t, p, mb in zip(times, paths, sizes, strict=True)]
    if profile:
        profiled = []
        for p, what in zip(paths, ("original", "rewritten"), strict=True):
            profiled.append(open_session(p, runtime, threads=threads, profile=True))
            step(f"opened the {what} model with the profiler")
        for k in range(n_prof):
            for s, p, what in zip(profiled, paths, ("original", "rewritten"), strict=True):
                _run(s, feeds, p, runtime)
                step(f"profiled run {k + 1}/{n_prof}, {what}")
        for s, r in zip(profiled, result, strict=True):
            by_op, n = s.op_times()
            r.ops_ms = {k: round(v / max(n, 1), 4) for k, v in
                        sorted(by_op.items(), key=lambda kv: -kv[1])}
    if memory:
        for p, r, what in zip(paths, result, ("original", "rewritten"), strict=True):
            r.peak_rss_mb, r.session_mb, r.run_mb = _memory(p, runtime, threads, shapes, seed)
            step(f"measured the {what} model's memory")
    return BenchResult(runtime, version, threads, runs, warmup,
                       {n: d for n, (_, d) in shapes.items()}, cpu, result[0], result[1],
                       n_prof)


def bench_table(res: BenchResult, top: int = 12) -> str:
    """The result as text: the settings and CPU, one row per model, the ratio, and the
    op types that take the most time."""
    ins = ", ".join(f"{n} {'x'.join(map(str, d))}" for n, d in res.inputs.items())
    lines = [f"rectonnx bench: {res.runtime} {res.runtime_version}, "
             f"{res.threads or 'default'} threads, {res.runs} runs after {res.warmup} warm-up "
             f"each, in alternating blocks; input {ins}", cpu_line(res.cpu)]
    rows = [("model", "median ms", "q1-q3 ms", "min-max ms", "file MB", "peak RSS MB",
             "session MB", "with a run MB")]
    for what, m in (("original", res.original), ("rewritten", res.rewritten)):
        rows.append((what, f"{m.median_ms:.2f}", f"{m.q1_ms:.2f}-{m.q3_ms:.2f}",
                     f"{m.min_ms:.2f}-{m.max_ms:.2f}", f"{m.file_mb:.3g}",
                     "-" if m.peak_rss_mb is None else f"{m.peak_rss_mb:.0f}",
                     "-" if m.session_mb is None else f"{m.session_mb:.0f}",
                     "-" if m.run_mb is None else f"{m.run_mb:.0f}"))
    lines.append(_table(rows))
    lines.append(f"ratio (rewritten / original median): {res.ratio:.3f}")
    if res.original.ops_ms or res.rewritten.ops_ms:
        a, b = res.original.ops_ms, res.rewritten.ops_ms
        ops = sorted(set(a) | set(b), key=lambda k: -max(a.get(k, 0.0), b.get(k, 0.0)))
        ops = [k for k in ops if max(a.get(k, 0.0), b.get(k, 0.0)) > 0][:top]
        lines.append(f"time by op type, ms per run ({res.runtime}'s "
                     f"{'profiler' if res.runtime == 'onnxruntime' else 'performance counters'}"
                     f", {res.profile_runs} runs each, separate sessions):")
        op_rows = [("op type", "original", "rewritten")]
        for k in ops:
            op_rows.append((k, f"{a[k]:.2f}" if k in a else "-",
                            f"{b[k]:.2f}" if k in b else "-"))
        lines.append(_table(op_rows))
    if res.original.peak_rss_mb is not None:
        lines.append(f"memory: {MEMORY_NOTE}")
    return "\n".join(lines)


def _table(rows: list[tuple[str, ...]]) -> str:
    widths = [max(len(row[i]) for row in rows) for i in range(len(rows[0]))]
    return "\n".join("  ".join(c.ljust(w) for c, w in zip(row, widths, strict=True)).rstrip()
                     for row in rows)

