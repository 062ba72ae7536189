"""The documentation: generated reference pages are fresh, the README stays short.

The scenario and command-line references are generated from the schema and the Typer
application (docs/_generate.py); a stale page fails here (regenerate with
``python docs/_generate.py``). ``mkdocs build --strict`` (broken links, missing
references) runs in .ci/run, which installs docs/requirements.txt.
"""

import runpy

import pytest

from .conftest import ROOT

GENERATE = runpy.run_path(str(ROOT / "docs" / "_generate.py"))


@pytest.mark.parametrize("page", sorted(GENERATE["GENERATORS"]))
def test_generated_reference_pages_are_fresh(page):
    path = GENERATE["PAGES"][page]
    assert path.read_text() == GENERATE["GENERATORS"][page](), (
        f"{path.relative_to(ROOT)} is stale: run python docs/_generate.py")


def test_the_scenario_reference_lists_every_key_of_the_schema():
    from smartbeam_cli.scenario import Scenario

    text = GENERATE["PAGES"]["scenario"].read_text()
    schema = Scenario.model_json_schema()
    models = {"Scenario": schema, **schema["$defs"]}
    for name, model in models.items():
        section = text.split(f"## {name}\n", 1)[1].split("\n## ", 1)[0]
        for key in model.get("properties", {}):
            assert f"| `{key}` |" in section, (name, key)
    # A constraint and a default as the schema states them.
    hosm = text.split("## HOSMSpec\n", 1)[1].split("\n## ", 1)[0]
    assert "| `rho` | number | required | > 0, <= 0.5 |" in hosm


def test_the_cli_reference_lists_every_command():
    import typer

    from smartbeam_cli.cli import app

    group = typer.main.get_command(app)
    ctx = group.make_context("smartbeam", [], resilient_parsing=True)
    text = GENERATE["PAGES"]["cli"].read_text()
    for name in group.list_commands(ctx):
        assert f"## `smartbeam {name}`" in text


def test_the_readme_is_short_and_links_only_to_files_that_exist():
    import re

    text = (ROOT / "README.md").read_text()
    assert len(text.splitlines()) <= 200
    for target in re.findall(r"\]\(([^)#]+)(?:#[^)]*)?\)", text):
        if not target.startswith("http"):
            assert (ROOT / target).exists(), target
