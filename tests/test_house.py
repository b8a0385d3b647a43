"""The house rules of the package's imports: they flow one way (no circle among `pendax/`
modules) and sit at the top of their modules (none inside a function, outside `_cli.py`, other
than of `plots`, which pulls in matplotlib), and no module is over 600 lines."""

import ast
import re
from pathlib import Path

PKG = Path(__file__).resolve().parent.parent / "pendax"


def _module(path: Path) -> str:
    rel = path.relative_to(PKG.parent).with_suffix("")
    parts = rel.parts[:-1] if rel.name == "__init__" else rel.parts
    return ".".join(parts)


def _targets(node: ast.AST, mod: str, is_pkg: bool) -> list[str]:
    """The pendax modules an import statement names."""
    if isinstance(node, ast.Import):
        return [a.name for a in node.names if a.name.split(".")[0] == "pendax"]
    if not isinstance(node, ast.ImportFrom):
        return []
    if node.level == 0:
        base = node.module or ""
        if base.split(".")[0] != "pendax":
            return []
    else:
        pkg = mod.split(".") if is_pkg else mod.split(".")[:-1]
        pkg = pkg[: len(pkg) - (node.level - 1)]
        base = ".".join([*pkg, *([node.module] if node.module else [])])
    if node.module is None:  # from . import a, b
        return [f"{base}.{a.name}" for a in node.names]
    return [base]


def _graph():
    edges, inner = {}, []
    modules = {_module(p): p for p in PKG.rglob("*.py")}
    for mod, path in modules.items():
        tree = ast.parse(path.read_text())
        is_pkg = path.name == "__init__.py"
        out = set()
        for node in ast.walk(tree):
            for t in _targets(node, mod, is_pkg):
                while t not in modules and "." in t:
                    t = t.rsplit(".", 1)[0]
                if t in modules and t != mod:
                    out.add(t)
        edges[mod] = out
        for fn in ast.walk(tree):
            if isinstance(fn, ast.FunctionDef | ast.AsyncFunctionDef):
                for node in ast.walk(fn):
                    if isinstance(node, ast.Import | ast.ImportFrom):
                        names = _targets(node, mod, is_pkg)
                        if path.name != "_cli.py" and names != ["pendax.plots"]:
                            inner.append(f"{path.name}:{node.lineno}")
    return edges, inner


def test_no_import_circle_and_no_import_inside_a_function():
    edges, inner = _graph()
    assert not inner, inner
    # the package's __init__ imports everything; a circle is among the other modules
    sub = {m: {t for t in ts if t != "pendax"} for m, ts in edges.items() if m != "pendax"}
    state, stack = {}, []

    def visit(m):
        state[m] = "open"
        stack.append(m)
        for t in sorted(sub.get(m, ())):
            if state.get(t) == "open":
                raise AssertionError("import circle: " + " -> ".join([*stack[stack.index(t) :], t]))
            if t not in state:
                visit(t)
        stack.pop()
        state[m] = "done"

    for m in sorted(sub):
        if m not in state:
            visit(m)
    assert "pendax._chain" in sub["pendax._dynamics"]  # the graph is read, not empty


def test_the_check_finds_a_circle(tmp_path, monkeypatch):
    """The rule can fail: a package whose two modules import each other is reported."""
    import sys

    pkg = tmp_path / "pendax"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    (pkg / "_a.py").write_text("from ._b import x\n")
    (pkg / "_b.py").write_text("def f():\n    from ._a import y\n")
    monkeypatch.setattr(sys.modules[__name__], "PKG", pkg)
    edges, inner = _graph()
    assert edges["pendax._a"] == {"pendax._b"} and edges["pendax._b"] == {"pendax._a"}
    assert inner == ["_b.py:2"]


def test_no_module_over_600_lines():
    """One concern per file: no module of `pendax/` or `benchmarks/` passes 600 lines."""
    roots = (PKG, PKG.parent / "benchmarks")
    long = {
        str(p.relative_to(PKG.parent)): n
        for root in roots
        for p in root.rglob("*.py")
        if (n := len(p.read_text().splitlines())) > 600
    }
    assert not long, long


def test_every_test_that_claims_md_names_exists():
    """tests/CLAIMS.md names tests as `tests/test_x.py::name` (then `::other` for more of the
    same file): each must be a test function of that file, so the table cannot point at a test
    that was renamed or removed."""
    text = (PKG.parent / "tests" / "CLAIMS.md").read_text()
    missing, named = [], 0
    for cell in re.findall(r"\|([^|\n]*)", text):
        current = None
        for m in re.finditer(r"`(tests/test_\w+\.py)?::(\w+)", cell):
            current = m.group(1) or current
            if current is None:
                continue
            named += 1
            source = (PKG.parent / current).read_text()
            if not re.search(rf"^(async )?def {m.group(2)}\(", source, re.M):
                missing.append(f"{current}::{m.group(2)}")
    assert named > 100, named
    assert not missing, missing
