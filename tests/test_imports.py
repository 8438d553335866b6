"""The import graph runs one way: no cycle among jaxfuse's modules, nor among benchmarks/.

Imports are read from the source (every ``import`` and ``from ... import``, including the
lazy ones inside functions), so a cycle that only closes at run time is caught too.
"""

import ast
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


def _module_name(path: Path, root: Path) -> str:
    parts = list(path.relative_to(root).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def _graph(root: Path, package: str) -> dict[str, set[str]]:
    """``{module: modules of the same package it imports}``. A folder of scripts with no
    ``__init__`` (benchmarks/) imports its siblings by their bare names."""
    files = sorted((root / package).rglob("*.py"))
    base = root if (root / package / "__init__.py").exists() else root / package
    modules = {_module_name(f, base): f for f in files}
    graph = {}
    for name, path in modules.items():
        is_package = path.name == "__init__.py"
        targets = set()
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.Import):
                names = [alias.name for alias in node.names]
            elif isinstance(node, ast.ImportFrom):
                if node.level:
                    base = name.split(".")
                    base = base[: len(base) - node.level + (1 if is_package else 0)]
                    prefix = ".".join(base + ([node.module] if node.module else []))
                else:
                    prefix = node.module or ""
                names = [prefix] + [f"{prefix}.{alias.name}" for alias in node.names]
            else:
                continue
            targets |= {n for n in names if n in modules and n != name}
        graph[name] = targets
    return graph


def _cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One import cycle, as the list of modules around it, or None."""
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(node):
        state[node] = 1
        stack.append(node)
        for target in sorted(graph[node]):
            if state.get(target) == 1:
                return [*stack[stack.index(target):], target]
            if target not in state and (found := visit(target)):
                return found
        stack.pop()
        state[node] = 2
        return None

    for node in sorted(graph):
        if node not in state and (found := visit(node)):
            return found
    return None


def _package_imports(graph: dict[str, set[str]]) -> dict[str, set[str]]:
    """A package's own ``__init__`` re-exporting its submodules is not a cycle with them:
    drop the edge from a submodule to its parent package."""
    return {m: {t for t in ts if not m.startswith(t + ".")} for m, ts in graph.items()}


@pytest.mark.parametrize("package", ["jaxfuse", "benchmarks"])
def test_no_import_cycle(package):
    cycle = _cycle(_package_imports(_graph(REPO, package)))
    assert cycle is None, f"import cycle: {' -> '.join(cycle)}"


def test_the_walker_finds_a_lazy_cycle(tmp_path):
    pkg = tmp_path / "pkg"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    (pkg / "a.py").write_text("from pkg import b\n")
    (pkg / "b.py").write_text("def f():\n    from pkg import a\n")
    assert _cycle(_graph(tmp_path, "pkg")) == ["pkg.a", "pkg.b", "pkg.a"]


def test_the_walker_reads_scripts_that_import_siblings(tmp_path):
    scripts = tmp_path / "scripts"
    scripts.mkdir()
    (scripts / "a.py").write_text("import b\n")
    (scripts / "b.py").write_text("def f():\n    import a\n")
    assert _cycle(_graph(tmp_path, "scripts")) == ["a", "b", "a"]
