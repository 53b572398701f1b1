"""The package's import structure: layers import one way (cameras -> geometry -> settings ->
graph -> rewriter -> runtimes / verify / inspection -> cli), the geometry never loads onnx,
onnx-ir or torch, the pass never loads torch, the torch reference reaches the geometry without the
ONNX pass, and no module imports the package root (which would load the whole API).

Checked twice: statically (every import statement, function-level ones included) and by
importing in a fresh interpreter and looking at sys.modules.
"""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PKG = ROOT / "rectonnx"

# rank of each top-level part of the package: a module may import ranks <= its own
RANK = {"errors": 0, "version": 0, "paths": 0, "cameras": 1, "geometry": 2, "offsets": 2,
        "boxes": 2, "settings": 3, "graph": 4, "files": 4, "rewriter": 5, "runtimes": 6,
        "verify": 6, "inspection": 6, "cli": 7, "__main__": 8}
REFERENCE_MAY_IMPORT = {"errors", "version", "paths", "cameras", "geometry", "settings",
                        "reference"}
PASS = ("cameras", "geometry", "settings", "graph", "rewriter")
HEAVY = {**{p: ("torch", "torchvision") for p in (*PASS, "runtimes")},
         "geometry": ("onnx", "onnx_ir", "onnxruntime", "torch", "torchvision")}


def _modules() -> list[tuple[str, Path]]:
    out = []
    for path in sorted(PKG.rglob("*.py")):
        rel = path.relative_to(ROOT).with_suffix("")
        parts = list(rel.parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        out.append((".".join(parts), path))
    return out


def _imports(name: str, path: Path) -> list[tuple[str, int]]:
    """Absolute module names imported anywhere in the file, with line numbers."""
    tree = ast.parse(path.read_text())
    is_pkg = path.name == "__init__.py"
    base = name.split(".") if is_pkg else name.split(".")[:-1]
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out += [(a.name, node.lineno) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                mod = ".".join(base[:len(base) - node.level + 1] + (
                    [node.module] if node.module else []))
            else:
                mod = node.module or ""
            # `from pkg import x`: x is a submodule, or a name defined in pkg itself
            for a in node.names:
                sub = f"{mod}.{a.name}"
                is_module = (ROOT / Path(*sub.split("."))).with_suffix(".py").exists() or \
                    (ROOT / Path(*sub.split("."))).is_dir()
                out.append((sub if is_module else mod, node.lineno))
    return out


def _part(module: str) -> str | None:
    bits = module.split(".")
    return bits[1] if bits[0] == "rectonnx" and len(bits) > 1 else None


MODULES = _modules()


@pytest.mark.parametrize("name,path", MODULES, ids=[m for m, _ in MODULES])
def test_imports_run_one_way(name, path):
    if name == "rectonnx":
        return  # the root names the API (lazily)
    mine = _part(name)
    bad = []
    for mod, line in _imports(name, path):
        if mod == "rectonnx":
            bad.append(f"line {line}: imports the package root")
            continue
        top = mod.split(".")[0]
        if top in HEAVY.get(mine, ()):
            bad.append(f"line {line}: imports {mod} ({mine} must not)")
        other = _part(mod)
        if other is None:
            continue
        if mine == "reference":
            if other not in REFERENCE_MAY_IMPORT:
                bad.append(f"line {line}: the torch reference imports {mod}")
        elif other == "reference" or RANK[other] > RANK[mine]:
            bad.append(f"line {line}: {mine} (rank {RANK[mine]}) imports {mod}")
    assert not bad, f"{name}: " + "; ".join(bad)


def test_every_part_has_a_rank():
    parts = {_part(m) for m, _ in MODULES} - {None}
    assert parts <= set(RANK) | {"reference"}, parts - set(RANK)


def _loaded(code: str) -> set[str]:
    out = subprocess.run([sys.executable, "-c", code + "\nimport sys\nprint(' '.join("
                          "sorted({m.split('.')[0] for m in sys.modules})))"],
                         capture_output=True, text=True, cwd=ROOT, check=True)
    return set(out.stdout.split())


def test_geometry_loads_without_onnx_or_torch():
    loaded = _loaded("import rectonnx.geometry.kernels, rectonnx.geometry.sampling, "
                     "rectonnx.geometry.windows, rectonnx.geometry.frames, rectonnx.offsets")
    assert not loaded & {"onnx", "onnx_ir", "onnxruntime", "torch", "torchvision"}


def test_the_pass_loads_without_torch():
    loaded = _loaded("import rectonnx.rewriter, rectonnx.inspection, rectonnx.cli.commands")
    assert "onnx_ir" in loaded  # the pass itself did load
    assert not loaded & {"torch", "torchvision"}


def test_the_command_line_starts_without_the_pass():
    """`rectonnx --version` / `--help` load the parser only: no onnx, onnx-ir, onnxruntime
    or torch (they cost about 1.5 s of start-up on the CI machine)."""
    loaded = _loaded("import rectonnx, rectonnx.cli\n"
                     "rectonnx.cli.parser.build_parser().format_help()")
    assert not loaded & {"onnx", "onnx_ir", "onnxruntime", "torch", "torchvision"}


def test_the_public_api_stays_importable():
    import rectonnx
    import rectonnx.offsets
    import rectonnx.reference

    for name in ("load_camera", "rewrite", "check", "save_model", "Report", "inspect_model",
                 "kernel_figure", "camera_coverage", "RectonnxError", "Camera", "Settings"):
        assert callable(getattr(rectonnx, name)), name
    assert callable(rectonnx.reference.rectify_module)
    assert callable(rectonnx.offsets.sample_points)
    import rectonnx.boxes

    assert callable(rectonnx.boxes.boxes_to_image) and callable(rectonnx.boxes.boxes_from_ltrb)
    with pytest.raises(AttributeError):
        rectonnx.no_such_name  # noqa: B018
