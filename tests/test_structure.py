"""The package's structure: no import cycle among its modules (imports at any level)."""

import ast
import graphlib
from pathlib import Path

PACKAGE = Path(__file__).resolve().parent.parent / "smartbeam_cli"


def module_graph() -> dict[str, set[str]]:
    """Module -> the package's modules it imports (anywhere in it; TYPE_CHECKING blocks
    and the package root, which only holds the version and lazy names, excepted)."""
    files = {".".join(f.relative_to(PACKAGE.parent).with_suffix("").parts)
             .removesuffix(".__init__"): f for f in PACKAGE.rglob("*.py")}
    graph = {}
    for name, f in files.items():
        tree = ast.parse(f.read_text())
        skip = {id(n) for node in ast.walk(tree) if isinstance(node, ast.If)
                and "TYPE_CHECKING" in ast.unparse(node.test)
                for sub in node.body for n in ast.walk(sub)}
        pkg = name if f.name == "__init__.py" else name.rpartition(".")[0]
        found = set()
        for node in ast.walk(tree):
            if id(node) in skip:
                continue
            if isinstance(node, ast.Import):
                found |= {a.name for a in node.names}
            elif isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:
                    parts = pkg.split(".")[: len(pkg.split(".")) - node.level + 1]
                    base = ".".join(parts + ([base] if base else []))
                found |= {base} | {f"{base}.{a.name}" for a in node.names}
        graph[name] = {m for m in found if m in files and m not in (name, "smartbeam_cli")}
    return graph


def test_no_import_cycle():
    graph = module_graph()
    assert len(graph) > 30 and "smartbeam_cli._kernel" in graph
    graphlib.TopologicalSorter(graph).prepare()  # raises CycleError naming the cycle


def test_the_cycle_check_finds_a_cycle():
    graph = module_graph()
    graph["smartbeam_cli.plant"] = graph["smartbeam_cli.plant"] | {"smartbeam_cli.engine"}
    try:
        graphlib.TopologicalSorter(graph).prepare()
    except graphlib.CycleError:
        return
    raise AssertionError("a cycle plant -> engine -> plant went unnoticed")
