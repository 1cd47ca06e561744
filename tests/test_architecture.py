"""The package's import rules (ARCHITECTURE.md), read from the source: the import graph of toolchain/ from the
AST, module-level and function-local imports alike (a function-local import only hides an edge from Python,
not from the graph; imports under `if TYPE_CHECKING:` count too).

Each allowlist below holds what breaks a rule today. They may only shrink: an entry that no longer breaks
the rule fails the test too (delete it), and a new breach is not added to a list but fixed. The second half
builds small fake packages in tmp_path and shows each check finding what it is there to find.
"""
from __future__ import annotations

import ast
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
PACKAGE = "toolchain"

# Import cycles allowed: none since issue 22 broke the last three (the 15-module knot of the pipeline;
# api -> design_report -> firmware -> api; analysis <-> its report <-> their MIMO twins). A list of module
# sets; it may only shrink, and it is empty: keep it so.
ALLOWED_CYCLES: list[frozenset[str]] = []

# (module, function, imported module) of the function-local imports of toolchain modules. May only shrink.
ALLOWED_LOCAL_IMPORTS = {
    # no cycle: `iol-gen` handles Ctrl-C from before the first import of the command line on (toolchain/__main__.py)
    ("toolchain.__main__", "main", "toolchain.cli"),
}

# (importing module, module imported from, name) of private names (a leading underscore) imported across
# modules. May only shrink; empty since issue 22.
ALLOWED_PRIVATE_IMPORTS: set[tuple[str, str, str]] = set()

API = "toolchain.api"
ABOVE_API = {"toolchain.cli"}          # the command line, a thin layer over the API; nothing else imports it

MAX_LINES = 1_200
# The next to split along their seams, over 700 lines today: design 1,140, spec 1,095, design_report 1,076,
# tuning 1,035, fastloop 1,002, lower 826, cli 758 (its parser).

# Third-party packages that take seconds to import: loaded where they are used (a plot, a cluster),
# never by `import toolchain.cli`.
SLOW_IMPORTS = ("matplotlib", "distributed")


# ---------------------------------------------------------------- the graph

@dataclass(frozen=True)
class Import:
    """One import of a module of the package: `names` are what `from target import ...` takes (empty for
    `import target` or a submodule imported from its package); `function` is the enclosing function's
    qualified name for a function-local import, else None."""
    module: str
    line: int
    target: str
    names: tuple[str, ...]
    function: str | None


def package_modules(root: Path, package: str) -> dict[str, Path]:
    """Module name -> file of every module of `package` (a folder under `root`)."""
    out = {}
    for path in sorted((root / package).rglob("*.py")):
        parts = path.relative_to(root).with_suffix("").parts
        out[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = path
    return out


def package_imports(root: Path, package: str) -> list[Import]:
    """Every import of a module of `package` by a module of `package`, at any depth of the code."""
    modules = package_modules(root, package)
    found: list[Import] = []
    for name, path in modules.items():
        base = name if path.name == "__init__.py" else name.rpartition(".")[0]
        _visit(ast.parse(path.read_text(encoding="utf-8")), name, base, modules, (), False, found)
    return found


def _visit(node: ast.AST, module: str, base: str, modules: dict[str, Path], scope: tuple[str, ...],
           in_function: bool, found: list[Import]) -> None:
    if isinstance(node, ast.Import):
        for alias in node.names:
            target = _deepest_module(alias.name, modules)
            if target is not None:
                found.append(Import(module, node.lineno, target, (), ".".join(scope) if in_function else None))
    elif isinstance(node, ast.ImportFrom):
        if node.level:
            parts = base.split(".")
            source = ".".join([*parts[:len(parts) - node.level + 1], *([node.module] if node.module else [])])
        else:
            source = node.module or ""
        function = ".".join(scope) if in_function else None
        for alias in node.names:
            submodule = f"{source}.{alias.name}"
            if submodule in modules:
                found.append(Import(module, node.lineno, submodule, (), function))
            elif source in modules:
                found.append(Import(module, node.lineno, source, (alias.name,), function))
    for child in ast.iter_child_nodes(node):
        if isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
            inner = isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef))
            _visit(child, module, base, modules, (*scope, child.name), in_function or inner, found)
        else:
            _visit(child, module, base, modules, scope, in_function, found)


def _deepest_module(dotted: str, modules: dict[str, Path]) -> str | None:
    """The module `import dotted` binds that is the package's deepest: toolchain.mimo.loop, or None."""
    parts = dotted.split(".")
    for end in range(len(parts), 0, -1):
        if ".".join(parts[:end]) in modules:
            return ".".join(parts[:end])
    return None


def cycles(imports: list[Import]) -> list[frozenset[str]]:
    """The strongly connected components of more than one module (Tarjan), module-level and local edges."""
    edges: dict[str, set[str]] = {}
    for imp in imports:
        if imp.target != imp.module:
            edges.setdefault(imp.module, set()).add(imp.target)
            edges.setdefault(imp.target, set())
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    out: list[frozenset[str]] = []

    def connect(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(edges[v]):
            if w not in index:
                connect(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = set()
            while True:
                w = stack.pop()
                on_stack.discard(w)
                component.add(w)
                if w == v:
                    break
            if len(component) > 1:
                out.append(frozenset(component))

    for v in sorted(edges):
        if v not in index:
            connect(v)
    return out


# ---------------------------------------------------------------- the rules: what breaks each, beyond its allowlist

def cycle_breaches(imports: list[Import], allowed: list[frozenset[str]]) -> list[str]:
    """Cycles not within an allowed one, and allowed modules no longer on a cycle."""
    found = cycles(imports)
    out = [f"a new import cycle: {' <-> '.join(sorted(c))}" for c in found if not any(c <= a for a in allowed)]
    on_a_cycle = set().union(*found)
    out += [f"{m} is on no cycle any more: take it off ALLOWED_CYCLES" for a in allowed for m in sorted(a - on_a_cycle)]
    return out


def local_import_breaches(imports: list[Import], allowed: set[tuple[str, str, str]]) -> list[str]:
    """Function-local imports of the package's modules not allowed, and allowed ones that are gone."""
    found = {(imp.module, imp.function, imp.target) for imp in imports if imp.function is not None}
    lines = {(imp.module, imp.function, imp.target): imp.line for imp in imports if imp.function is not None}
    out = [f"{m}:{lines[m, f, t]}: {f} imports {t} inside the function (import it at the top; a cycle it would "
           f"close is fixed by moving code)" for m, f, t in sorted(found - allowed)]
    out += [f"{m}.{f} no longer imports {t} locally: take it off ALLOWED_LOCAL_IMPORTS" for m, f, t in sorted(allowed - found)]
    return out


def private_import_breaches(imports: list[Import], allowed: set[tuple[str, str, str]]) -> list[str]:
    """Private names (_name, not __dunder__) imported from another module of the package, and allowed ones gone."""
    found = {(imp.module, imp.target, name): imp.line for imp in imports for name in imp.names
             if name.startswith("_") and not (name.startswith("__") and name.endswith("__"))}
    out = [f"{m}:{found[m, t, n]}: imports the private {n} from {t} (make it public where it is shared, or move it)"
           for m, t, n in sorted(set(found) - allowed)]
    out += [f"{m} no longer imports {n} from {t}: take it off ALLOWED_PRIVATE_IMPORTS"
            for m, t, n in sorted(allowed - set(found))]
    return out


def api_breaches(imports: list[Import], api: str, above: set[str]) -> list[str]:
    """Modules below the API that import it."""
    return sorted({f"{imp.module}:{imp.line}: imports {api}, which only {', '.join(sorted(above))} may"
                   for imp in imports if imp.target == api and imp.module not in above | {api}})


def size_breaches(root: Path, package: str, limit: int) -> list[str]:
    """Modules of more than `limit` lines."""
    out = []
    for name, path in package_modules(root, package).items():
        lines = len(path.read_text(encoding="utf-8").splitlines())
        if lines > limit:
            out.append(f"{path.relative_to(root)} has {lines} lines, more than {limit}: split it along a seam")
    return out


# ---------------------------------------------------------------- toolchain/

@pytest.fixture(scope="module")
def imports() -> list[Import]:
    return package_imports(ROOT, PACKAGE)


def test_no_import_cycle_but_the_allowed(imports):
    assert cycle_breaches(imports, ALLOWED_CYCLES) == []


def test_no_function_local_import_of_the_package_but_the_allowed(imports):
    assert local_import_breaches(imports, ALLOWED_LOCAL_IMPORTS) == []


def test_no_private_name_imported_across_modules_but_the_allowed(imports):
    assert private_import_breaches(imports, ALLOWED_PRIVATE_IMPORTS) == []


def test_nothing_below_the_api_imports_it(imports):
    assert api_breaches(imports, API, ABOVE_API) == []


def test_no_module_is_too_long():
    assert size_breaches(ROOT, PACKAGE, MAX_LINES) == []


def test_the_command_line_loads_no_slow_package():
    """`import toolchain.cli` (every `iol-gen` command) loads neither matplotlib nor distributed: the API
    imports the report, and the report draws its figures with matplotlib imported where it draws them."""
    probe = f"import sys, toolchain.cli; print(sorted(m for m in {SLOW_IMPORTS!r} if m in sys.modules))"
    loaded = subprocess.run([sys.executable, "-c", probe], cwd=ROOT, capture_output=True, text=True, check=True)
    assert loaded.stdout.strip() == "[]"


def test_the_graph_sees_the_package(imports):
    """The checks above read the real package: every module, the API's importers, an edge per layer."""
    modules = package_modules(ROOT, PACKAGE)
    assert {"toolchain", "toolchain.api", "toolchain.cli", "toolchain.mimo.analysis"} <= set(modules)
    edges = {(imp.module, imp.target) for imp in imports}
    assert {("toolchain.cli", "toolchain.api"), ("toolchain.analysis", "toolchain.normal_form"),
            ("toolchain.mimo.analysis", "toolchain.normal_form"), ("toolchain.analysis", "toolchain.mimo.analysis"),
            ("toolchain.api", "toolchain.design_report")} <= edges


# ---------------------------------------------------------------- the checks on fake packages

def fake_package(root: Path, files: dict[str, str]) -> list[Import]:
    """The imports of a package `pkg` made of `files` (path under pkg/ -> text) in `root`."""
    for name, text in {"__init__.py": "", **files}.items():
        path = root / "pkg" / name
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text, encoding="utf-8")
    return package_imports(root, "pkg")


def test_a_cycle_hidden_in_a_function_is_found(tmp_path):
    imports = fake_package(tmp_path, {"low.py": "def f():\n    from .high import g\n",
                                      "high.py": "from .low import f\n", "other.py": "from . import low\n"})
    assert cycles(imports) == [frozenset({"pkg.low", "pkg.high"})]
    assert cycle_breaches(imports, []) == ["a new import cycle: pkg.high <-> pkg.low"]
    assert cycle_breaches(imports, [frozenset({"pkg.low", "pkg.high", "pkg.other"})]) == [
        "pkg.other is on no cycle any more: take it off ALLOWED_CYCLES"]


def test_a_cycle_through_a_subpackage_and_type_checking_is_found(tmp_path):
    imports = fake_package(tmp_path, {
        "sub/__init__.py": "", "sub/deep.py": "import pkg.top\n",
        "top.py": "from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    from .sub.deep import x\n",
    })
    assert cycles(imports) == [frozenset({"pkg.sub.deep", "pkg.top"})]


def test_a_function_local_import_is_found(tmp_path):
    imports = fake_package(tmp_path, {"a.py": "import json\nclass C:\n    def m(self):\n        from . import b\n"
                                              "        import json\n", "b.py": "X = 1\n"})
    assert local_import_breaches(imports, set()) == [
        "pkg.a:4: C.m imports pkg.b inside the function (import it at the top; a cycle it would close is fixed by "
        "moving code)"]
    assert local_import_breaches(imports, {("pkg.a", "C.m", "pkg.b"), ("pkg.a", "f", "pkg.b")}) == [
        "pkg.a.f no longer imports pkg.b locally: take it off ALLOWED_LOCAL_IMPORTS"]


def test_a_private_name_imported_across_modules_is_found(tmp_path):
    imports = fake_package(tmp_path, {"a.py": "_hidden = 1\n__version__ = '1'\nshown = 2\n",
                                      "b.py": "from .a import _hidden, __version__, shown as _shown\n"})
    assert private_import_breaches(imports, set()) == [
        "pkg.b:1: imports the private _hidden from pkg.a (make it public where it is shared, or move it)"]


def test_an_import_of_the_api_from_below_is_found(tmp_path):
    imports = fake_package(tmp_path, {"api.py": "from .low import f\n", "low.py": "def f():\n    from .api import g\n",
                                      "cli.py": "from . import api\n"})
    assert api_breaches(imports, "pkg.api", {"pkg.cli"}) == ["pkg.low:2: imports pkg.api, which only pkg.cli may"]


def test_a_long_module_is_found(tmp_path):
    fake_package(tmp_path, {"long.py": "x = 1\n" * 31, "short.py": "x = 1\n" * 30})
    assert size_breaches(tmp_path, "pkg", 30) == ["pkg/long.py has 31 lines, more than 30: split it along a seam"]
