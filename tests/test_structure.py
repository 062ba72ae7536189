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


def test_the_wheel_lists_every_package_and_ships_every_scenario():
    """pyproject.toml names its packages (the examples are mapped from scenarios/): a new
    subpackage, or a new folder of scenarios, must be added there."""
    import tomllib

    root = Path(__file__).resolve().parent.parent
    config = tomllib.loads((root / "pyproject.toml").read_text())["tool"]["setuptools"]
    listed = set(config["packages"])
    on_disk = {".".join(p.parent.relative_to(root).parts)
               for p in (root / "smartbeam_cli").rglob("__init__.py")} | {"smartbeam",
                                                                           "smartbeam_cli.data"}
    on_disk |= {"smartbeam_cli.examples" + "".join(f".{part}" for part in
                                                    d.relative_to(root / "scenarios").parts)
                for d in [root / "scenarios", *(p for p in (root / "scenarios").rglob("*")
                                                 if p.is_dir())]}
    assert listed == on_disk
    assert config["package-dir"] == {"smartbeam_cli.examples": "scenarios"}


def test_init_copies_every_scenario_and_never_replaces_a_folder(tmp_path):
    from typer.testing import CliRunner

    from smartbeam_cli.cli import app

    root = Path(__file__).resolve().parent.parent / "scenarios"
    done = CliRunner().invoke(app, ["init", str(tmp_path)])
    assert done.exit_code == 0, done.output
    copied = {p.relative_to(tmp_path / "scenarios") for p in (tmp_path / "scenarios").rglob(
        "*.yaml")}
    assert copied == {p.relative_to(root) for p in root.rglob("*.yaml")}
    for name in copied:
        assert (tmp_path / "scenarios" / name).read_bytes() == (root / name).read_bytes()
    (tmp_path / "scenarios" / "mine.yaml").write_text("my own")
    again = CliRunner().invoke(app, ["init", str(tmp_path)])
    assert again.exit_code == 2 and "exists already" in again.output
    assert (tmp_path / "scenarios" / "mine.yaml").read_text() == "my own"
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".smartbeam-init")]
