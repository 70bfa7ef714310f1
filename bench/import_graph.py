"""The import graph of pipeline/ and assets_defs/, counting the imports inside function bodies: how many imports
sit in functions, the cycles between packages and between modules, and the imports that go up the layer order
(docs/pipeline.md, "Layers"). tests/test_import_layers.py imports this file by path and asserts the same things.

    python bench/import_graph.py
"""

from __future__ import annotations

import ast
import io
import sys
import tokenize
from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = ("pipeline", "assets_defs")

# Bottom to top; a module may import its own layer's modules (without a cycle) and any lower layer's, never a
# higher one's. A layer is a package of pipeline/ (its subpackages included), a module of pipeline/, or assets_defs.
LAYERS: tuple[tuple[str, ...], ...] = (
    ("pipeline", "pipeline.errors", "pipeline.schema", "pipeline.quality"),
    ("pipeline.io",),
    ("pipeline.sim",),
    ("pipeline.geometry",),
    ("pipeline.perception",),
    ("pipeline.learning",),
    ("pipeline.stages",),
    ("pipeline.config",),
    ("pipeline.process", "pipeline.task_checks"),
    ("pipeline.runtime",),
    ("pipeline.eval", "pipeline.figures"),
    ("pipeline.serve",),
    ("pipeline.interop",),
    ("pipeline.cli",),
    ("assets_defs",),
)

# The only imports allowed inside a function body: optional dependencies, those pyproject.toml's core dependencies
# do not install (its extras `dask`, `postgres`, `s3`, `dev`; the Grounded-SAM2 segmenter's `sam2` and
# `transformers`, which it never installs; the `example_robot_data` Python module, which the pip wheel of
# example-robot-data does not have), each with a comment naming it.
HEAVY_OPTIONAL = ("dagster_dask", "distributed", "dagster_postgres", "s3fs", "playwright", "moto", "sam2",
                  "transformers", "example_robot_data")


@dataclass(frozen=True)
class Import:
    module: str  # the importing module
    line: int
    targets: tuple[str, ...]  # the project modules it imports
    external: tuple[str, ...]  # the top-level names of what it imports from outside the project
    in_function: bool
    comment: str  # the comments on its lines and on the line just above it (above the first of a run of imports)
    missing: tuple[str, ...] = ()  # project modules it names that do not exist

    def where(self) -> str:
        return f"{self.module}:{self.line}"


def modules() -> dict[str, Path]:
    out = {}
    for package in PACKAGES:
        for path in sorted((ROOT / package).rglob("*.py")):
            name = ".".join(path.relative_to(ROOT).with_suffix("").parts)
            out[name.removesuffix(".__init__")] = path
    return out


def _resolve(target: str, known: dict[str, Path]) -> str:
    while target and target not in known:
        target = target.rpartition(".")[0]
    return target


def _comments(source: str) -> dict[int, str]:
    out: dict[int, str] = {}
    for token in tokenize.generate_tokens(io.StringIO(source).readline):
        if token.type == tokenize.COMMENT:
            out[token.start[0]] = token.string
    return out


def imports_of(name: str, path: Path, known: dict[str, Path]) -> list[Import]:
    """Every import statement of one module. `from P import N` where P.N is a module imports P.N (as `import P.N`
    does), not P's __init__; otherwise it imports P."""
    source = path.read_text()
    tree = ast.parse(source)
    comments = _comments(source)
    parent = {child: node for node in ast.walk(tree) for child in ast.iter_child_nodes(node)}
    import_lines = {line for node in ast.walk(tree) if isinstance(node, (ast.Import, ast.ImportFrom))
                    for line in range(node.lineno, (node.end_lineno or node.lineno) + 1)}
    out = []
    for node in ast.walk(tree):
        if not isinstance(node, (ast.Import, ast.ImportFrom)):
            continue
        up = parent.get(node)
        while up is not None and not isinstance(up, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda)):
            up = parent.get(up)
        if isinstance(node, ast.ImportFrom):
            base = name if path.name == "__init__.py" else name.rpartition(".")[0]
            for _ in range(max(node.level - 1, 0)):
                base = base.rpartition(".")[0]
            module = (f"{base}.{node.module}" if node.module else base) if node.level else (node.module or "")
            named = [f"{module}.{alias.name}" for alias in node.names]
            candidates = [n for n in named if n in known] or [module]
            if len(candidates) < len(named) and module in known:
                candidates.append(module)  # some names are attributes of `module` itself
            named_module = module
        else:
            candidates = [alias.name for alias in node.names]
            named_module = ""
        project = [c for c in ([named_module] if named_module else candidates) if c.split(".")[0] in PACKAGES]
        missing = tuple(sorted(c for c in project if c not in known and not (ROOT / c.replace(".", "/")).is_dir()))
        targets = tuple(sorted({r for r in (_resolve(c, known) for c in candidates) if r and r != name}))
        external = tuple(sorted({c.split(".")[0] for c in candidates if not _resolve(c, known)}))
        if isinstance(node, ast.ImportFrom) and node.level:
            external = ()
        first = node.lineno
        while first - 1 in import_lines:  # a run of imports shares the comment above its first one
            first -= 1
        lines = range(first - 1, (node.end_lineno or node.lineno) + 1)
        comment = " ".join(comments[i] for i in lines if i in comments)
        out.append(Import(name, node.lineno, targets, external, up is not None, comment, missing))
    return sorted(out, key=lambda i: i.line)


def all_imports(known: dict[str, Path] | None = None) -> list[Import]:
    known = known or modules()
    return [imp for name, path in known.items() for imp in imports_of(name, path, known)]


def import_edges(known: dict[str, Path]) -> tuple[dict[str, set[str]], int, int]:
    """module -> the project modules it imports; and (import statements, of them inside functions)."""
    edges: dict[str, set[str]] = defaultdict(set)
    found = all_imports(known)
    for imp in found:
        edges[imp.module].update(imp.targets)
    return edges, len(found), sum(imp.in_function for imp in found)


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components with more than one node (Tarjan)."""
    sys.setrecursionlimit(10_000)
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    out: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in graph.get(v, ()):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                out.append(sorted(component))

    for v in sorted(set(graph) | {w for ws in graph.values() for w in ws}):
        if v not in index:
            visit(v)
    return out


def package_of(module: str) -> str:
    parts = module.split(".")
    return ".".join(parts[:2]) if parts[0] == "pipeline" and len(parts) > 1 else parts[0]


def package_graph(edges: dict[str, set[str]]) -> dict[str, set[str]]:
    packages: dict[str, set[str]] = defaultdict(set)
    for a, targets in edges.items():
        packages[package_of(a)].update(package_of(b) for b in targets if package_of(b) != package_of(a))
    return packages


def layer_of(module: str) -> int:
    """The index in LAYERS of a project module (ValueError for a module no layer names)."""
    for i, layer in enumerate(LAYERS):
        if package_of(module) in layer:
            return i
    raise ValueError(f"{module}: in no layer of LAYERS")


def upward(found: list[Import]) -> list[tuple[Import, str]]:
    """(import, target) for each import of a higher layer's module."""
    return [(imp, t) for imp in found for t in imp.targets if layer_of(t) > layer_of(imp.module)]


def unjustified_function_imports(found: list[Import]) -> list[Import]:
    """Imports inside a function body that are not of a heavy optional dependency named in their comment."""
    return [imp for imp in found if imp.in_function
            and not (imp.external and not imp.targets and all(e in HEAVY_OPTIONAL and e in imp.comment
                                                               for e in imp.external))]


def main() -> None:
    known = modules()
    found = all_imports(known)
    edges, total, inside = import_edges(known)
    print(f"import statements: {total}, inside function bodies: {inside} ({100 * inside / max(total, 1):.0f} %)")
    print("package cycles:", cycles(package_graph(edges)) or "none")
    print("module cycles:", cycles(edges) or "none")
    arrows = upward(found)
    print(f"upward imports: {len(arrows)}")
    for imp, target in arrows:
        print(f"  {imp.where()} -> {target}{'  (in a function)' if imp.in_function else ''}")
    lost = [imp for imp in found if imp.missing]
    print(f"imports of project modules that do not exist: {len(lost)}")
    for imp in lost:
        print(f"  {imp.where()} {', '.join(imp.missing)}")
    loose = unjustified_function_imports(found)
    print(f"function-body imports without a heavy optional dependency named in a comment: {len(loose)}")
    if "-v" in sys.argv:
        for imp in loose:
            print(f"  {imp.where()} {', '.join(imp.targets + imp.external)}")


if __name__ == "__main__":
    main()
