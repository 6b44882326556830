"""The layout the redesign keeps: no import circle among the package's modules (module-level
imports), no module over 600 lines in model/, model/lifting/, seurat_ros/ and msg_adapters/, and
the core (pipeline, lifting) importing nothing of the ROS node."""
from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
#: repository folder -> the package name it installs as
FOLDERS = {"seurat_ros": "seurat_ros", "model": "seurat_ros.model", "msg_adapters": "seurat_ros.msg_adapters"}
MAX_LINES = 600


def _modules() -> dict[str, Path]:
    out = {}
    for folder, pkg in FOLDERS.items():
        for path in sorted((ROOT / folder).rglob("*.py")):
            rel = path.relative_to(ROOT / folder).with_suffix("")
            parts = [p for p in rel.parts if p != "__init__"]
            name = ".".join([pkg, *parts])
            if folder == "seurat_ros" and parts and parts[0] in ("model", "msg_adapters"):
                continue
            out[name] = path
    return out


def _imports(path: Path, name: str, known: set[str]) -> set[str]:
    """The package modules `path` imports at module level (not inside functions)."""
    tree = ast.parse(path.read_text())
    pkg = name if path.name == "__init__.py" else name.rsplit(".", 1)[0]
    deps = set()
    for node in tree.body:
        if isinstance(node, ast.Import):
            mods = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                base = ".".join(pkg.split(".")[: len(pkg.split(".")) - node.level + 1] + ([base] if base else []))
            mods = [base] + [f"{base}.{a.name}" for a in node.names]
        else:
            continue
        for m in mods:
            while m and m not in known:
                m = m.rpartition(".")[0]
            if m and m != name:
                deps.add(m)
    return deps


def test_no_import_circle():
    mods = _modules()
    graph = {n: _imports(p, n, set(mods)) for n, p in mods.items()}
    # a package importing its own submodules (re-exports) is not a circle of concerns
    for n in graph:
        graph[n] = {d for d in graph[n] if not (d.startswith(n + ".") and mods[n].name == "__init__.py")}
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(n: str) -> None:
        state[n] = 1
        stack.append(n)
        for d in sorted(graph[n]):
            if state.get(d) == 1:
                raise AssertionError("import circle: " + " -> ".join(stack[stack.index(d):] + [d]))
            if d not in state:
                visit(d)
        stack.pop()
        state[n] = 2

    for n in sorted(graph):
        if n not in state:
            visit(n)


def test_modules_are_small():
    big = {str(p.relative_to(ROOT)): n for p in _modules().values() if (n := len(p.read_text().splitlines())) > MAX_LINES}
    assert not big, f"modules over {MAX_LINES} lines: {big}"


def test_core_does_not_import_the_node():
    mods = _modules()
    core = [n for n in mods if n.startswith("seurat_ros.model.lifting") or n in ("seurat_ros.pipeline", "seurat_ros.config",
                                                                                 "seurat_ros.sync", "seurat_ros.lifter_factory")]
    for n in core:
        assert "seurat_ros.node" not in _imports(mods[n], n, set(mods)), n
