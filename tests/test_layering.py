"""The architecture as a test: layering, no import cycles (lazy imports included), no private names across
modules, a torch-free online path.

Every ``.py`` file of the distribution is parsed (not imported); each ``import`` statement anywhere in it (module
level or inside a function) is an edge to the project module it names. Layers: the core (``hybrid_felan``
without its three mapped packages) imports none of ``calibration``, ``estimators``, ``tools``; ``calibration``
and ``estimators`` do not import each other nor ``tools``.
"""

from __future__ import annotations

import ast
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
#: source folder -> installed package name (pyproject's package-dir)
PACKAGE_DIRS = {"hybrid_felan": "hybrid_felan", "calibration": "hybrid_felan.calibration",
                "estimators": "hybrid_felan.estimators", "tools": "hybrid_felan.tools"}
MAPPED = ("hybrid_felan.calibration", "hybrid_felan.estimators", "hybrid_felan.tools")
#: modules that a robot runs online: importing any of them must not import torch
ONLINE = ("hybrid_felan.dynamics", "hybrid_felan.robots", "hybrid_felan.data", "hybrid_felan.models.export",
          "hybrid_felan.estimators", "hybrid_felan.estimators.canbus", "hybrid_felan.estimators.ekf",
          "hybrid_felan.estimators.online", "hybrid_felan.estimators.canbus.live", "hybrid_felan.estimators.baselines",
          "hybrid_felan.estimators.canbus.encoder")


def _module_files() -> dict[str, Path]:
    out = {}
    for folder, package in PACKAGE_DIRS.items():
        for path in sorted((ROOT / folder).rglob("*.py")):
            rel = path.relative_to(ROOT / folder).with_suffix("")
            parts = [p for p in rel.parts if p != "__init__"]
            out[".".join([package, *parts])] = path
    return out


MODULES = _module_files()


def _is_package(name: str) -> bool:
    return MODULES[name].name == "__init__.py"


def _resolve(module: str, level: int, target: str | None) -> str:
    """Absolute name of a (possibly relative) import inside ``module``."""
    if level == 0:
        return target or ""
    package = module if _is_package(module) else module.rpartition(".")[0]
    for _ in range(level - 1):
        package = package.rpartition(".")[0]
    return f"{package}.{target}" if target else package


def _project_module(name: str) -> str | None:
    """The longest project module that ``name`` is or lies in (None outside the project)."""
    while name:
        if name in MODULES:
            return name
        name = name.rpartition(".")[0]
    return None


def _imports(module: str) -> list[tuple[str, tuple[str, ...], int]]:
    """(imported module, imported names, line) of every import statement of ``module``."""
    tree = ast.parse(MODULES[module].read_text(), filename=str(MODULES[module]))
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out.extend((alias.name, (), node.lineno) for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = _resolve(module, node.level, node.module)
            out.append((base, tuple(a.name for a in node.names), node.lineno))
    return out


_MODULE_STRING = re.compile(r"^(\.[A-Za-z_][\w.]*|hybrid_felan(\.\w+)+)(:\w+)?$")


def _dynamic_imports(module: str) -> set[str]:
    """Project modules named by string constants (``importlib.import_module`` targets such as ``".delan"``,
    ``".felan:FeLaN"`` or ``"hybrid_felan.tools.commands.info"``): the lazy imports no import statement shows."""
    tree = ast.parse(MODULES[module].read_text())
    out = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Constant) and isinstance(node.value, str) and _MODULE_STRING.match(node.value):
            target = node.value.split(":")[0]
            if target.startswith("."):
                level = len(target) - len(target.lstrip("."))
                target = _resolve(module, level, target.lstrip(".") or None)
            if target in MODULES:
                out.add(target)
    return out


def _edges() -> dict[str, set[str]]:
    graph: dict[str, set[str]] = {m: set() for m in MODULES}
    for module in MODULES:
        for base, names, _ in _imports(module):
            targets = [f"{base}.{n}" if f"{base}.{n}" in MODULES else base for n in names] or [base]
            for t in targets:
                found = _project_module(t)
                if found is not None and found != module:
                    graph[module].add(found)
        graph[module] |= _dynamic_imports(module) - {module}
    return graph


def _layer(module: str) -> str:
    for mapped in MAPPED:
        if module == mapped or module.startswith(mapped + "."):
            return mapped.rpartition(".")[2]
    return "core"


FORBIDDEN = {"core": {"calibration", "estimators", "tools"}, "calibration": {"estimators", "tools"},
             "estimators": {"calibration", "tools"}, "tools": set()}


def test_the_module_map_covers_the_three_mapped_folders():
    assert "hybrid_felan.calibration.identification" in MODULES
    assert "hybrid_felan.tools.cli" in MODULES
    assert "hybrid_felan.models.base" in MODULES
    assert _resolve("hybrid_felan.models.base", 2, "errors") == "hybrid_felan.errors"
    assert _resolve("hybrid_felan.models", 1, "base") == "hybrid_felan.models.base"
    assert "hybrid_felan.models.delan" in _dynamic_imports("hybrid_felan.models.registry")
    assert "hybrid_felan.tools.commands.info" in _dynamic_imports("hybrid_felan.tools.cli")


def test_layers_import_only_downwards():
    breaks = [f"{m} ({_layer(m)}) imports {t} ({_layer(t)})"
              for m, targets in _edges().items() for t in sorted(targets) if _layer(t) in FORBIDDEN[_layer(m)]]
    assert not breaks, "layering breaks:\n" + "\n".join(breaks)


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components with more than one module (Tarjan)."""
    index, low, stack, on_stack, out = {}, {}, [], set(), []
    counter = [0]

    def visit(v):
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on_stack.add(v)
        for w in graph[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    sys.setrecursionlimit(max(sys.getrecursionlimit(), 10_000))
    for v in graph:
        if v not in index:
            visit(v)
    return out


def test_cycle_finder_finds_a_planted_cycle():
    assert _cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    assert _cycles({"a": {"b"}, "b": set()}) == []


def test_no_import_cycles_lazy_ones_included():
    cycles = _cycles(_edges())
    assert not cycles, "import cycles:\n" + "\n".join(" <-> ".join(c) for c in cycles)


def _private_imports(files: dict[str, Path]) -> list[str]:
    bad = []
    for module in files:
        for base, names, line in _imports(module):
            if _project_module(base) is None:
                continue
            for n in names:
                if n.startswith("_") and not n.startswith("__"):
                    bad.append(f"{files[module].relative_to(ROOT)}:{line} imports {n} from {base}")
            if any(p.startswith("_") and not p.startswith("__") for p in base.split(".")[1:]) \
                    and not base.startswith(module.rpartition(".")[0] + "."):
                bad.append(f"{files[module].relative_to(ROOT)}:{line} imports the private module {base}")
    return bad


def test_no_private_name_is_imported_across_modules():
    assert not _private_imports(MODULES), "\n".join(_private_imports(MODULES))


def test_tests_import_no_private_names():
    tests = {f"tests.{p.stem}": p for p in sorted((ROOT / "tests").glob("*.py"))}
    MODULES_WITH_TESTS = {**MODULES, **tests}
    bad = []
    for module, path in tests.items():
        tree = ast.parse(path.read_text())
        for node in ast.walk(tree):
            if isinstance(node, ast.ImportFrom) and node.level == 0 and node.module \
                    and _project_module(node.module) is not None:
                bad += [f"{path.name}:{node.lineno} imports {a.name} from {node.module}"
                        for a in node.names if a.name.startswith("_") and not a.name.startswith("__")]
    assert MODULES_WITH_TESTS and not bad, "\n".join(bad)


@pytest.mark.parametrize("module", ONLINE)
def test_the_online_path_imports_no_torch(module):
    code = f"import sys, {module}; print('torch' in sys.modules)"
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == "False", f"importing {module} imports torch"
