"""The package's import structure: layers import one way (cameras -> geometry -> settings ->
graph -> rewriter -> runtimes / verify / info -> cli), the geometry never loads onnx,
onnx-ir or torch, the pass never loads torch, the torch reference reaches the geometry without the
ONNX pass, and no module imports the package root (which would load the whole API).

Checked twice: statically (every import statement, function-level ones included) and by
importing in a fresh interpreter and looking at sys.modules.

Around the package (statically): tools/ and tests/ use no underscore name of rectonnx and edit
no sys.path; what they share lives in tools/support/, which imports neither; tools never
import tests; a test imports tools/support/ only, tests/tools/ the tools it tests too; no
module imports a tool's entry point; and every tools path or `python -m tools...` command
the files cite exists.
"""

from __future__ import annotations

import ast
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PKG = ROOT / "rectonnx"

# rank of each top-level part of the package: a module may import ranks <= its own
RANK = {"errors": 0, "version": 0, "paths": 0, "cameras": 1, "geometry": 2, "offsets": 2,
        "boxes": 2, "settings": 3, "graph": 4, "files": 4, "native": 4, "rewriter": 5,
        "runtimes": 6, "verify": 6, "info": 6, "cli": 7, "__main__": 8}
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
    loaded = _loaded("import rectonnx.rewriter, rectonnx.info, rectonnx.cli.commands")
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


# ---------------------------------------------------------------- tools/ and tests/

TOOLS, TESTS = ROOT / "tools", ROOT / "tests"
MAIN_GUARD = 'if __name__ == "__main__":'


def _private(name: str) -> bool:
    return name.startswith("_") and not (name.startswith("__") and name.endswith("__"))


def _outside_files() -> list[Path]:
    return sorted([*TOOLS.rglob("*.py"), *TESTS.rglob("*.py")])


def _rel(path: Path) -> str:
    return str(path.relative_to(ROOT))


def _module_of(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] in ("__init__", "__main__") else parts)


def _private_uses(path: Path) -> list[str]:
    """Every underscore name of rectonnx the file imports or reaches: `from rectonnx.x import
    _y`, a private module in an import, `m._y` / `m.a._y` on a name bound to something
    imported from rectonnx, getattr / setattr / monkeypatch.setattr(m, "_y", ...), and
    "rectonnx.x._y" strings (monkeypatch.setattr's dotted form)."""
    tree = ast.parse(path.read_text())
    bound: set[str] = set()  # local names of modules and objects imported from rectonnx
    bad = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for a in node.names:
                if a.name.split(".")[0] == "rectonnx":
                    bound.add(a.asname or "rectonnx")
                    bad += [f"line {node.lineno}: import {a.name}"
                            for p in a.name.split(".") if _private(p)]
        elif isinstance(node, ast.ImportFrom) and not node.level and node.module and \
                node.module.split(".")[0] == "rectonnx":
            if any(_private(p) for p in node.module.split(".")):
                bad.append(f"line {node.lineno}: from {node.module} import ...")
            for a in node.names:
                bound.add(a.asname or a.name)
                if _private(a.name):
                    bad.append(f"line {node.lineno}: from {node.module} import {a.name}")
    for node in ast.walk(tree):
        if isinstance(node, ast.Attribute) and _private(node.attr):
            root = node.value
            while isinstance(root, ast.Attribute):
                root = root.value
            if isinstance(root, ast.Name) and root.id in bound:
                bad.append(f"line {node.lineno}: {ast.unparse(node)}")
        elif isinstance(node, ast.Call) and len(node.args) >= 2 and \
                isinstance(node.args[0], ast.Name) and node.args[0].id in bound and \
                isinstance(node.args[1], ast.Constant) and isinstance(node.args[1].value, str) \
                and _private(node.args[1].value):
            bad.append(f"line {node.lineno}: {ast.unparse(node)[:80]}")
        elif isinstance(node, ast.Constant) and isinstance(node.value, str) and \
                node.value.startswith("rectonnx.") and " " not in node.value and \
                any(_private(p) for p in node.value.split(".")):
            bad.append(f"line {node.lineno}: {node.value!r}")
    return bad


def test_tools_and_tests_use_no_underscore_name_of_rectonnx():
    """A private name may change with its module: whatever tools/ and tests/ need of
    rectonnx is public (named without an underscore, with a docstring)."""
    bad = [f"{_rel(p)} {b}" for p in _outside_files() for b in _private_uses(p)]
    assert not bad, "\n".join(bad)


def test_the_private_name_check_sees_each_form(tmp_path):
    src = tmp_path / "uses.py"
    src.write_text("import rectonnx.geometry.kernels as K\n"
                   "from rectonnx.geometry import sampling\n"
                   "from rectonnx.info import _probe_camera\n"
                   "K._basis = None\n"
                   "sampling._read_taps()\n"
                   "def f(monkeypatch):\n"
                   "    monkeypatch.setattr(sampling, '_bilinear', None)\n"
                   "    monkeypatch.setattr('rectonnx.geometry.kernels._basis', None)\n"
                   "    return K.__file__, K.sample_points, self._own\n")
    found = _private_uses(src)
    assert [b.split(":")[0] for b in found] == ["line 3", "line 4", "line 5", "line 7",
                                                 "line 8"], found


def _imports_of(path: Path) -> list[tuple[str, int]]:
    """Absolute names of the modules (or packages' names) the file imports, anywhere."""
    out = []
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            out += [(a.name, node.lineno) for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module and not node.level:
            for a in node.names:
                sub = f"{node.module}.{a.name}"
                found = (ROOT / Path(*sub.split("."))).with_suffix(".py").exists()
                out.append((sub if found else node.module, node.lineno))
    return out


def test_tools_and_tests_edit_no_sys_path():
    """Run from the repository root (`python -m tools...`, `python -m pytest`), the
    packages import as they are: no file reaches into sys.path."""
    bad = []
    for path in _outside_files():
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Attribute) and node.attr == "path" and \
                    isinstance(node.value, ast.Name) and node.value.id == "sys":
                bad.append(f"{_rel(path)} line {node.lineno}")
            elif isinstance(node, ast.ImportFrom) and node.module == "sys" and \
                    any(a.name == "path" for a in node.names):
                bad.append(f"{_rel(path)} line {node.lineno}")
    assert not bad, bad


def _entry_points() -> dict[str, Path]:
    """Every module with a `__main__` guard (what `python -m` runs), by its name."""
    return {_module_of(p): p for p in TOOLS.rglob("*.py") if MAIN_GUARD in p.read_text()}


def test_tools_and_tests_import_in_one_direction():
    """tools/support/ imports only itself (and rectonnx, third-party packages); the rest of
    tools/ never imports tests/; a test imports tools/support/ only, except tests/tools/,
    which tests the tools' own modules; and no tool imports another tool's entry point."""
    entries = _entry_points()
    bad = []
    for path in _outside_files():
        mine = _module_of(path)
        for mod, line in _imports_of(path):
            top = mod.split(".")
            where = f"{_rel(path)} line {line}: imports {mod}"
            if top[0] == "tests" and mine.startswith("tools"):
                bad.append(f"{where} (tools never import tests)")
            if top[0] != "tools":
                continue
            if mine.startswith("tools.support") and not mod.startswith("tools.support"):
                bad.append(f"{where} (tools/support imports only itself)")
            if mine.startswith("tests") and not mine.startswith("tests.tools") and \
                    not mod.startswith("tools.support"):
                bad.append(f"{where} (tests share tools/support only)")
            if mine.startswith("tools") and mod in entries and mod != mine:
                bad.append(f"{where} (an entry point: move what it shares to a library)")
    assert not bad, "\n".join(bad)


def test_every_tools_folder_and_entry_point_says_what_it_is():
    """Each folder of tools/ has an __init__.py whose docstring says what it holds, and each
    entry point's docstring gives its own `python -m` command."""
    folders = [TOOLS, *(d for d in TOOLS.rglob("*/") if not any(
        p.startswith((".", "__")) for p in d.relative_to(TOOLS).parts))]
    bad = [_rel(d) for d in folders if not ((d / "__init__.py").is_file() and ast.get_docstring(
        ast.parse((d / "__init__.py").read_text())))]
    for mod, path in sorted(_entry_points().items()):
        if f"python -m {mod}" not in (ast.get_docstring(ast.parse(path.read_text())) or ""):
            bad.append(f"{mod}: no `python -m {mod}` in its docstring")
    assert not bad, bad


CITED = re.compile(r"(?<![\w./-])(tools/[\w/]+\.(?:py|sh)|python -m (tools(?:\.\w+)*))")
HISTORICAL = re.compile(r"\bat [0-9a-f]{7,40}\b")  # "... tools/x.py ... at b943e1a": then


def test_cited_tools_exist():
    """Every `tools/....py` path and `python -m tools...` command cited in tools/, tests/,
    rectonnx/ and docs/ names a file or module that is there, unless its line says at which
    commit it ran (a removed study's command). README.md is left to its own tests."""
    bad = []
    files = [*_outside_files(), *PKG.rglob("*.py"), *(ROOT / "docs").glob("*.md")]
    for path in files:
        for n, line in enumerate(path.read_text().splitlines(), 1):
            if HISTORICAL.search(line):
                continue
            for m in CITED.finditer(line):
                target = ROOT / (m[1] if m[2] is None else
                                 Path(*m[2].split(".")).with_suffix(".py"))
                package = ROOT / Path(*(m[2] or "").split(".")) / "__init__.py"
                if not target.is_file() and not (m[2] and package.is_file()):
                    bad.append(f"{_rel(path)} line {n}: {m[0]}")
    assert not bad, "\n".join(bad)


def test_tools_use_only_names_rectonnx_has():
    """The suite runs no benchmark: every rectonnx name a tool imports (function-level
    imports too) or reaches on a rectonnx module it imported must exist, so that a rename
    in the package fails here, not in the next hand run of the tool."""
    import importlib

    bad = []
    for path in sorted(TOOLS.rglob("*.py")):
        tree = ast.parse(path.read_text())
        modules = {}  # local name -> the rectonnx module it is bound to
        for node in ast.walk(tree):
            try:
                if isinstance(node, ast.Import):
                    for a in node.names:
                        if a.name.split(".")[0] == "rectonnx":
                            mod = importlib.import_module(a.name)
                            modules[a.asname or "rectonnx"] = mod if a.asname else \
                                importlib.import_module("rectonnx")
                elif isinstance(node, ast.ImportFrom) and not node.level and node.module \
                        and node.module.split(".")[0] == "rectonnx":
                    mod = importlib.import_module(node.module)
                    for a in node.names:
                        sub = f"{node.module}.{a.name}"
                        if (ROOT / Path(*sub.split("."))).with_suffix(".py").exists() or \
                                (ROOT / Path(*sub.split("."))).is_dir():
                            modules[a.asname or a.name] = importlib.import_module(sub)
                        elif not hasattr(mod, a.name):
                            bad.append(f"{_rel(path)} line {node.lineno}: {sub}")
            except ImportError as e:
                bad.append(f"{_rel(path)} line {node.lineno}: {e}")
        for node in ast.walk(tree):
            if isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name) and \
                    node.value.id in modules:
                mod = modules[node.value.id]
                sub = ROOT / Path(*mod.__name__.split("."), node.attr)
                if not (hasattr(mod, node.attr) or sub.is_dir() or
                        sub.with_suffix(".py").exists()):
                    bad.append(f"{_rel(path)} line {node.lineno}: {mod.__name__}.{node.attr}")
    assert not bad, "\n".join(bad)
