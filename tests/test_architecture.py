"""The package's import graph is a DAG that follows its layers (docs/ARCHITECTURE.md).

Every ``import`` in every module counts, including the lazy ones inside functions (a lazy import
is still a dependency); only ``if TYPE_CHECKING:`` blocks are exempt.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = ROOT / "tokenadapt"

# Arrows point down this list: a module may import its own layer or the layers above it.
LAYERS = [
    ("core", ["_version", "_atomic", "_dataclass", "config", "decoder", "io", "patch", "backends.registry", "tokens", "attach",
              "runtime"]),
    ("backends", ["backends"]),
    ("fisheye", ["fisheye"]),
    ("models", ["models"]),
    ("recipe", ["recipe"]),
    ("synthetic", ["synthetic"]),
    ("cli", ["cli", "__main__"]),
]


def _module_name(path: Path) -> str:
    rel = path.relative_to(PACKAGE).with_suffix("")
    parts = [p for p in rel.parts if p != "__init__"]
    return ".".join(parts)


def _layer(module: str) -> int:
    best, rank = -1, None
    for i, (_, prefixes) in enumerate(LAYERS):
        for prefix in prefixes:
            if (module == prefix or module.startswith(prefix + ".")) and len(prefix) > best:
                best, rank = len(prefix), i
    if rank is None:
        raise AssertionError(f"module tokenadapt.{module} is in no layer; add it to LAYERS and docs/ARCHITECTURE.md")
    return rank


def _imports(path: Path) -> list[tuple[str, list[str]]]:
    """``(imported module relative to the package, imported names)`` of every import outside TYPE_CHECKING."""
    tree = ast.parse(path.read_text())
    skip: set[int] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.If) and "TYPE_CHECKING" in ast.unparse(node.test):
            skip.update(id(n) for stmt in node.body for n in ast.walk(stmt))
    here = _module_name(path).split(".")
    is_package = path.name == "__init__.py"
    found = []
    for node in ast.walk(tree):
        if id(node) in skip:
            continue
        if isinstance(node, ast.Import):
            for alias in node.names:
                if alias.name == "tokenadapt" or alias.name.startswith("tokenadapt."):
                    found.append((alias.name.removeprefix("tokenadapt").lstrip("."), []))
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = here if is_package else here[:-1]
                base = base[: len(base) - (node.level - 1)] if node.level > 1 else base
                target = ".".join([*base, *([node.module] if node.module else [])])
            elif node.module and (node.module == "tokenadapt" or node.module.startswith("tokenadapt.")):
                target = node.module.removeprefix("tokenadapt").lstrip(".")
            else:
                continue
            names = [a.name for a in node.names]
            # ``from tokenadapt.models import hf`` imports the module tokenadapt.models.hf
            submodules = [n for n in names if (PACKAGE / Path(*target.split("."), n)).exists()
                          or (PACKAGE / Path(*target.split(".")) / f"{n}.py").exists()] if target else []
            rest = [n for n in names if n not in submodules]
            if rest or not submodules:
                found.append((target, rest))
            found.extend((f"{target}.{n}" if target else n, []) for n in submodules)
    return found


MODULES = sorted(PACKAGE.rglob("*.py"))
EDGES = {_module_name(p): _imports(p) for p in MODULES}


@pytest.mark.parametrize("path", MODULES, ids=lambda p: str(p.relative_to(ROOT)))
def test_imports_point_down_the_layers(path: Path) -> None:
    source = _module_name(path)
    if source == "":
        return  # the package face re-exports every layer
    for target, _ in EDGES[source]:
        assert target != "", f"tokenadapt.{source} imports the package face; import the owning module instead"
        assert _layer(target) <= _layer(source), (
            f"tokenadapt.{source} ({LAYERS[_layer(source)][0]}) imports tokenadapt.{target} "
            f"({LAYERS[_layer(target)][0]}), a layer below it"
        )


@pytest.mark.parametrize("path", MODULES, ids=lambda p: str(p.relative_to(ROOT)))
def test_no_module_imports_another_modules_private_names(path: Path) -> None:
    source = _module_name(path)
    for target, names in EDGES[source]:
        private = [n for n in names if n.startswith("_") and not n.startswith("__")]
        assert not private, f"tokenadapt.{source} imports private {private} from tokenadapt.{target}"


def test_the_import_graph_has_no_cycle() -> None:
    graph = {m: {t for t, _ in edges if t and t != m} for m, edges in EDGES.items() if m}
    state: dict[str, int] = {}

    def visit(node: str, trail: list[str]) -> None:
        if state.get(node) == 2:
            return
        if state.get(node) == 1:
            raise AssertionError("import cycle: " + " -> ".join(trail[trail.index(node):] + [node]))
        state[node] = 1
        for nxt in sorted(graph.get(node, ())):
            if nxt in graph:  # a package's __init__ counts as its module
                visit(nxt, trail + [node])
        state[node] = 2

    for module in sorted(graph):
        visit(module, [])


@pytest.mark.parametrize("folder", ["tests", "benchmarks", "examples", "scripts", "lab"])
def test_tests_benchmarks_and_the_lab_use_public_names_only(folder: str) -> None:
    offenders = []
    for path in sorted((ROOT / folder).rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("tokenadapt"):
                parts = node.module.split(".")
                private = [a.name for a in node.names if a.name.startswith("_") and not a.name.startswith("__")]
                private += [p for p in parts if p.startswith("_") and not p.startswith("__")]
                if private:
                    offenders.append(f"{path.relative_to(ROOT)}: {node.module} {private}")
    assert not offenders, "\n".join(offenders)
