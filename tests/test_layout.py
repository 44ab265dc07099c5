"""The house rules of the README's Layout section, checked on the source (ast, no imports run):
no import cycle, no private name used across modules, who may import whom, one UsageError."""
from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("dbc", "ecu", "plant", "tools")
# the pure numeric core of the ECU: no I/O edge, no bus
ECU_CORE = ("ecu", "ecu.arrays", "ecu.sample", "ecu.resample", "ecu.identify", "ecu.model", "ecu.discrete", "ecu.payload", "ecu.eskf", "ecu.cwt", "ecu.kernels", "ecu.lost_samples",
            "ecu.learning", "ecu.analysis", "ecu.startup", "ecu.pipeline")
ECU_EDGES = ("ecu.frames", "ecu.service", "ecu.store", "ecu.__main__", "can")
# package -> the packages of this repository it must not import
FORBIDDEN = {"dbc": ("ecu", "plant", "tools"), "ecu": ("plant", "tools"), "plant": ("ecu", "tools")}
SOURCE_TREE_ONLY = ("tools.bench", "tools.paper")     # not in the wheel: nothing else imports them


def _modules() -> dict[str, ast.Module]:
    out = {}
    for pkg in PACKAGES:
        for path in sorted((ROOT / pkg).rglob("*.py")):
            parts = path.relative_to(ROOT).with_suffix("").parts
            name = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
            out[name] = ast.parse(path.read_text(encoding="utf-8"), str(path))
    return out


MODULES = _modules()


def _is_package(name: str) -> bool:
    return (ROOT / name.replace(".", "/") / "__init__.py").exists()


def _base(module: str, node: ast.ImportFrom) -> str:
    """The absolute module of a `from X import ...` (relative imports resolved)."""
    if not node.level:
        return node.module
    parts = module.split(".")
    pkg = parts if _is_package(module) else parts[:-1]
    pkg = pkg[:len(pkg) - node.level + 1]
    return ".".join(pkg + ([node.module] if node.module else []))


def _imports(module: str):
    """(imported module, imported name or None, local name, node) for every import, function-local
    ones too; `from pkg import sub` counts as an import of the submodule pkg.sub (name None)."""
    for node in ast.walk(MODULES[module]):
        if isinstance(node, ast.Import):
            for alias in node.names:
                local = alias.asname or alias.name.split(".")[0]
                yield (alias.name if alias.asname else local), None, local, node
        elif isinstance(node, ast.ImportFrom):
            base = _base(module, node)
            for alias in node.names:
                sub, local = f"{base}.{alias.name}", alias.asname or alias.name
                yield (sub, None, local, node) if sub in MODULES else (base, alias.name, local, node)


def _ours(name: str) -> str | None:
    """The module of this repository that `name` (or its nearest parent) is, else None."""
    while name and name not in MODULES:
        name = name.rpartition(".")[0]
    return name or None


def _within(name: str, prefix: str) -> bool:
    return name == prefix or name.startswith(prefix + ".")


def test_no_import_cycle():
    graph = {m: {t for imp, _, _, _ in _imports(m) if (t := _ours(imp)) and t != m} for m in MODULES}
    state, stack, cycles = {}, [], []

    def visit(m):
        state[m] = "open"
        stack.append(m)
        for t in sorted(graph[m]):
            if state.get(t) == "open":
                cycles.append(stack[stack.index(t):] + [t])
            elif t not in state:
                visit(t)
        stack.pop()
        state[m] = "done"

    for m in sorted(MODULES):
        if m not in state:
            visit(m)
    assert not cycles, "import cycles: " + "; ".join(" -> ".join(c) for c in cycles)


def _private(name: str) -> bool:
    return name.startswith("_") and not name.startswith("__")


def test_no_private_name_crosses_a_module():
    bad = []
    for m in MODULES:
        aliases = {}                                   # local name -> module of ours bound to it
        for imp, name, local, node in _imports(m):
            if _ours(imp) is None:
                continue
            if name is not None and _private(name):
                bad.append(f"{m}:{node.lineno} imports {name} from {imp}")
            elif name is None:
                aliases[local] = imp
                if any(_private(p) for p in imp.split(".")):
                    bad.append(f"{m}:{node.lineno} imports the private module {imp}")
        for node in ast.walk(MODULES[m]):
            if isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name) \
                    and node.value.id in aliases and _private(node.attr):
                bad.append(f"{m}:{node.lineno} uses {aliases[node.value.id]}.{node.attr}")
    assert not bad, "\n".join(bad)


@pytest.mark.parametrize("pkg", sorted(FORBIDDEN))
def test_package_imports_follow_the_layout(pkg):
    bad = [f"{m}:{node.lineno} imports {imp}" for m in MODULES if _within(m, pkg)
           for imp, _, _, node in _imports(m) if any(_within(imp, f) for f in FORBIDDEN[pkg])]
    assert not bad, "\n".join(bad)


def test_the_ecu_core_has_no_io_edge():
    bad = [f"{m}:{node.lineno} imports {imp}" for m in ECU_CORE
           for imp, _, _, node in _imports(m) if any(_within(imp, e) for e in ECU_EDGES)]
    assert not bad, "\n".join(bad)


def test_source_tree_only_packages_are_not_imported_by_the_wheel():
    bad = [f"{m}:{node.lineno} imports {imp}" for m in MODULES
           if not any(_within(m, p) for p in SOURCE_TREE_ONLY)
           for imp, _, _, node in _imports(m) if any(_within(imp, p) for p in SOURCE_TREE_ONLY)]
    assert not bad, "\n".join(bad)


def test_one_usage_error():
    defined = [m for m, tree in MODULES.items() for node in ast.walk(tree)
               if isinstance(node, ast.ClassDef) and node.name == "UsageError"]
    assert defined == ["dbc.errors"]
    elsewhere = [f"{m}:{node.lineno} takes UsageError from {imp}" for m in MODULES
                 for imp, name, _, node in _imports(m) if name == "UsageError" and imp != "dbc.errors"]
    assert not elsewhere, "\n".join(elsewhere)


PUBLIC = ("dbc", "ecu", "plant", "tools", "tools.logio")     # packages with a public API (README)


@pytest.mark.parametrize("pkg", PUBLIC)
def test_each_public_package_declares_all_and_every_name_resolves(pkg):
    import importlib
    import importlib.util
    module = importlib.import_module(pkg)
    names = getattr(module, "__all__", None)
    assert names, f"{pkg}/__init__.py has no __all__"
    missing = [n for n in names if not hasattr(module, n) and
               importlib.util.find_spec(f"{pkg}.{n}") is None]
    assert not missing, f"{pkg}.__all__ names what it does not have: {missing}"


def test_the_checks_see_what_they_look_for():
    """The parser finds relative and function-local imports (else the tests above pass vacuously)."""
    readers = {imp for imp, _, _, _ in _imports("tools.logio.readers")}
    assert {"tools.logio.base", "tools.logio.candump", "tools.logio.blfcheck"} <= readers
    assert len(MODULES) > 50
