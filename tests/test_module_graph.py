"""The package's shape (issue "a core you can read in an afternoon"): no import cycles, imports at the
top of a module except for optional dependencies and the CLI's lazy loading, no module over 500 lines,
no class over 12 methods. Read from the source with `ast`, so each rule fails on the line that breaks it."""

from __future__ import annotations

import ast
from pathlib import Path

PKG = Path(__file__).resolve().parents[1] / "sonnet_jax"
MAX_LINES = 500
MAX_METHODS = 12
# Imported inside functions on purpose: the optional extras (pyproject.toml) and matplotlib, which only
# the plots need and which costs more to import than most commands take.
LAZY_OK = {"ray", "onnx", "onnxruntime", "jax2onnx", "tensorboardX", "tensorboard", "tensorflow", "keras"}
LAZY_OK |= {"tcn", "matplotlib"}
LAZY_MODULES = ("sonnet_jax.cli",)  # the CLI loads each command's modules when that command runs


def _modules() -> dict[str, Path]:
    out = {}
    for p in sorted(PKG.rglob("*.py")):
        parts = list(p.relative_to(PKG.parent).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        out[".".join(parts)] = p
    return out


MODULES = _modules()


def _targets(mod: str, node: ast.Import | ast.ImportFrom) -> list[str]:
    """The package modules an import statement loads."""
    if isinstance(node, ast.Import):
        return [a.name for a in node.names if a.name in MODULES]
    if node.level:
        base = mod.split(".")
        if MODULES[mod].name != "__init__.py":
            base = base[:-1]
        base = base[: len(base) - (node.level - 1)]
        target = ".".join(base + ([node.module] if node.module else []))
    else:
        target = node.module or ""
    out = []
    for a in node.names:
        if f"{target}.{a.name}" in MODULES:
            out.append(f"{target}.{a.name}")
        elif target in MODULES:
            out.append(target)
    return out


def _imports(mod: str):
    """(statement, inside a function?) for each import of `mod`, less those under `if TYPE_CHECKING:`."""
    tree = ast.parse(MODULES[mod].read_text())

    def walk(node, in_fn):
        for child in ast.iter_child_nodes(node):
            if isinstance(child, ast.If) and "TYPE_CHECKING" in ast.unparse(child.test):
                continue
            if isinstance(child, ast.Import | ast.ImportFrom):
                yield child, in_fn
            yield from walk(child, in_fn or isinstance(child, ast.FunctionDef | ast.AsyncFunctionDef))

    yield from walk(tree, False)


def _graph() -> dict[str, set[str]]:
    return {m: {t for node, _ in _imports(m) for t in _targets(m, node) if t != m} for m in MODULES}


def _cycles(edges: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components of more than one module (Tarjan, iterative)."""
    index, low, stack, on, out, counter = {}, {}, [], set(), [], [0]
    for root in edges:
        if root in index:
            continue
        work = [(root, iter(sorted(edges[root])))]
        index[root] = low[root] = counter[0]
        counter[0] += 1
        stack.append(root)
        on.add(root)
        while work:
            v, it = work[-1]
            w = next(it, None)
            if w is not None:
                if w not in index:
                    index[w] = low[w] = counter[0]
                    counter[0] += 1
                    stack.append(w)
                    on.add(w)
                    work.append((w, iter(sorted(edges[w]))))
                elif w in on:
                    low[v] = min(low[v], index[w])
                continue
            work.pop()
            if work:
                low[work[-1][0]] = min(low[work[-1][0]], low[v])
            if low[v] == index[v]:
                comp = []
                while True:
                    w = stack.pop()
                    on.discard(w)
                    comp.append(w)
                    if w == v:
                        break
                if len(comp) > 1:
                    out.append(sorted(comp))
    return out


def test_the_cycle_finder_finds_a_cycle():
    assert _cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    assert _cycles({"a": {"b"}, "b": set()}) == []


def test_no_import_cycles():
    assert _cycles(_graph()) == []


def test_function_level_imports_are_optional_dependencies_or_the_clis():
    found = []
    for mod in MODULES:
        if mod.startswith(LAZY_MODULES):
            continue
        for node, in_fn in _imports(mod):
            if not in_fn:
                continue
            names = [a.name for a in node.names] if isinstance(node, ast.Import) else [node.module or ""]
            if node.__class__ is ast.ImportFrom and node.level:
                names = ["."]
            if any(n.split(".")[0] not in LAZY_OK for n in names):
                found.append(f"{MODULES[mod].relative_to(PKG.parent)}:{node.lineno}: {ast.unparse(node)}")
    assert found == []


def test_no_module_over_500_lines():
    long = {
        str(p.relative_to(PKG.parent)): n
        for p in MODULES.values()
        if (n := len(p.read_text().splitlines())) > MAX_LINES
    }
    assert long == {}


def test_no_class_over_12_methods():
    big = {}
    for p in MODULES.values():
        for node in ast.walk(ast.parse(p.read_text())):
            if isinstance(node, ast.ClassDef):
                n = sum(isinstance(b, ast.FunctionDef | ast.AsyncFunctionDef) for b in node.body)
                if n > MAX_METHODS:
                    big[f"{p.relative_to(PKG.parent)}:{node.name}"] = n
    assert big == {}
