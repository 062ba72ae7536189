"""Generate the reference pages of the documentation from their one source of truth.

- ``docs/reference/scenario.md`` from the scenario's pydantic schema
  (:func:`smartbeam_cli.scenario.json_schema`): every key, its type, default, range and
  description;
- ``docs/reference/cli.md`` from the Typer application: every command and option.

    python docs/_generate.py          # rewrite both pages
    python -m pytest tests/test_docs.py   # fails when a page is stale

This script reads the package and writes only those two files.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
PAGES = {"scenario": HERE / "reference" / "scenario.md", "cli": HERE / "reference" / "cli.md"}


def _type(node: dict, defs: dict) -> str:
    """A field's type in words: ``number``, ``list of number``, ``HOSMSpec or null``."""
    if "$ref" in node:
        name = node["$ref"].rsplit("/", 1)[-1]
        return f"[{name}](#{name.lower()})"
    if "const" in node:
        return f"`{json.dumps(node['const'])}`"
    if "enum" in node:
        return " or ".join(f"`{json.dumps(v)}`" for v in node["enum"])
    for key in ("anyOf", "oneOf"):
        if key in node:
            return " or ".join(_type(n, defs) for n in node[key])
    kind = node.get("type", "any")
    if kind == "array":
        return f"list of {_type(node.get('items', {}), defs)}"
    return kind


def _range(node: dict) -> str:
    """A field's numeric and length constraints, gathered from it and its union members."""
    words = {"minimum": ">=", "ge": ">=", "exclusiveMinimum": ">", "gt": ">",
             "maximum": "<=", "le": "<=", "exclusiveMaximum": "<", "lt": "<",
             "maxItems": "items <=", "minItems": "items >=", "maxLength": "length <="}
    found = []
    for n in [node, *node.get("anyOf", []), *node.get("oneOf", [])]:
        for key, word in words.items():
            if key in n and f"{word} {n[key]:g}" not in found:
                found.append(f"{word} {n[key]:g}")
    return ", ".join(found)


def _default(node: dict, required: bool) -> str:
    if required:
        return "required"
    if "default" not in node:
        return ""
    return f"`{json.dumps(node['default'])}`"


def _cell(text: str) -> str:
    return str(text).replace("|", "&#124;").replace("\n", " ")


def scenario_page() -> str:
    from smartbeam_cli.scenario import Scenario

    schema = Scenario.model_json_schema()
    defs = schema.get("$defs", {})
    out = ["# Scenario reference", "",
           "Generated from the scenario's schema (`python docs/_generate.py`; the same schema "
           "as `smartbeam schema`): every key of a scenario file, its type, default, range "
           "and meaning. Units are in the descriptions. A misspelt key is an error, never a "
           "silent default. [Scenario format](../scenario-format.md) explains the blocks.",
           ""]

    def table(title: str, model: dict) -> None:
        out.extend([f"## {title}", ""])
        if model.get("description"):
            out.extend([model["description"].strip().splitlines()[0], ""])
        out.extend(["| key | type | default | range | meaning |", "|---|---|---|---|---|"])
        required = set(model.get("required", []))
        for name, node in model.get("properties", {}).items():
            out.append(f"| `{name}` | {_cell(_type(node, defs))} | "
                       f"{_cell(_default(node, name in required))} | {_cell(_range(node))} | "
                       f"{_cell(node.get('description', ''))} |")
        out.append("")

    table("Scenario", schema)
    for name in sorted(defs):
        table(name, defs[name])
    return "\n".join(out).rstrip() + "\n"


def cli_page() -> str:
    import typer

    from smartbeam_cli.cli import app

    group = typer.main.get_command(app)
    ctx = group.make_context("smartbeam", [], resilient_parsing=True)
    out = ["# Command-line reference", "",
           "Generated from the program itself (`python docs/_generate.py`); `smartbeam "
           "COMMAND --help` prints the same. [Commands](../commands.md) explains what each "
           "writes and why.", ""]
    for name in group.list_commands(ctx):
        cmd = group.get_command(ctx, name)
        out.extend([f"## `smartbeam {name}`", ""])
        if cmd.help:
            out.extend([" ".join(cmd.help.split()), ""])
        out.extend(["| argument or option | meaning |", "|---|---|"])
        sub = cmd.make_context(name, [], parent=ctx, resilient_parsing=True)
        for p in cmd.params:
            record = p.get_help_record(sub) if p.name != "help" else None
            if record is None:
                continue
            names, text = record
            out.append(f"| `{_cell(names)}` | {_cell(' '.join(text.split()))} |")
        out.append("")
    return "\n".join(out).rstrip() + "\n"


GENERATORS = {"scenario": scenario_page, "cli": cli_page}


def main() -> None:
    for name, make in GENERATORS.items():
        PAGES[name].parent.mkdir(exist_ok=True)
        PAGES[name].write_text(make())
        print(f"wrote {PAGES[name].relative_to(HERE.parent)}")


if __name__ == "__main__":
    sys.path.insert(0, str(HERE.parent))
    main()
