"""The documentation site's generated pages, and the MkDocs hook that adds them at build time.

`mkdocs build` (mkdocs.yml names this file under `hooks:`) adds, without writing them to
docs/:

- `reference/cli.md`: every `shepherd` command's `--help`, from the CLI's own parser;
- `reference/api.md`: the REST API, from the OpenAPI document of `service.rest.create_app`;
- `reference/settings.md`: every config field with its type, default and description, from
  `agent.config.TrainConfig` and the supervisor estimators' settings;
- `reference/packages/*.md`: the package READMEs (agent/, controllers/, ...), as they are.

A link from a page to a file of the repository outside docs/ (`../agent/README.md`, as
GitHub reads it) is rewritten to that README's page in the site, or, for any other file
(a module, a test), to its path as text, since the site holds no source.

`python scripts/docs_pages.py OUT` writes the generated pages to OUT, to read them as files.
"""

from __future__ import annotations

import argparse
import json
import os
import posixpath
import re
import sys
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = (
    "agent",
    "controllers",
    "supervisor",
    "supervisor/estimators",
    "service",
    "service/placement",
    "service/rest",
    "service/runs",
    "service/transport",
    "clients",
    "clients/cli",
)
"""The folders whose README becomes `reference/packages/<folder, / as ->.md`."""
COLUMNS = "100"
"""The width argparse wraps `--help` to, so that the page is the same on every terminal."""
LINK = re.compile(r"(!?)\[([^\]]*)\]\(([^)\s]+)\)")


def _cell(text: Any) -> str:
    """Text for one cell of a Markdown table: one line, pipes escaped."""
    return " ".join(str(text).split()).replace("|", "\\|")


# --- the CLI --------------------------------------------------------------------------------


def _subcommands(parser: argparse.ArgumentParser) -> list[tuple[str, argparse.ArgumentParser]]:
    out = []
    for action in parser._actions:  # argparse offers no public walk of its subparsers
        if isinstance(action, argparse._SubParsersAction):
            out += list(action.choices.items())
    return out


def cli_reference() -> str:
    """Every command's `--help`, as `shepherd ... --help` prints it at 100 columns."""
    os.environ["COLUMNS"] = COLUMNS
    from clients.cli import build_parser

    parser = build_parser()
    lines = [
        "# Command line",
        "",
        "Generated from the `shepherd` command's own parser (`shepherd COMMAND --help` prints "
        "the same).",
        "",
    ]

    def walk(parser: argparse.ArgumentParser, name: str, depth: int) -> None:
        lines.extend([f"{'#' * depth} `{name}`", "", "```text", parser.format_help().rstrip()])
        lines.extend(["```", ""])
        for sub_name, sub in _subcommands(parser):
            walk(sub, f"{name} {sub_name}", min(depth + 1, 3))

    walk(parser, "shepherd", 2)
    return "\n".join(lines)


# --- the REST API ---------------------------------------------------------------------------


def _anchor(name: str) -> str:
    return "schema-" + re.sub(r"[^a-z0-9]+", "-", name.lower()).strip("-")


def _type(schema: dict[str, Any]) -> str:
    """A JSON schema's type in a few words, references as links to their schema."""
    if "$ref" in schema:
        name = schema["$ref"].rsplit("/", 1)[-1]
        return f"[{name}](#{_anchor(name)})"
    for key in ("anyOf", "oneOf", "allOf"):
        if key in schema:
            return " or ".join(_type(s) for s in schema[key])
    if "enum" in schema:
        return " \\| ".join(f"`{json.dumps(v)}`" for v in schema["enum"])
    if "const" in schema:
        return f"`{json.dumps(schema['const'])}`"
    kind = schema.get("type", "any")
    if kind == "array":
        items = schema.get("items")
        return f"array of {_type(items)}" if isinstance(items, dict) else "array"
    if kind == "object" and isinstance(schema.get("additionalProperties"), dict):
        return f"object of {_type(schema['additionalProperties'])}"
    bounds = [
        f"{word} {schema[key]}"
        for key, word in (
            ("minimum", "≥"),
            ("exclusiveMinimum", ">"),
            ("maximum", "≤"),
            ("exclusiveMaximum", "<"),
        )
        if key in schema
    ]
    return str(kind) + (f" ({', '.join(bounds)})" if bounds else "")


def _operation(method: str, path: str, op: dict[str, Any]) -> list[str]:
    lines = [f"### `{method.upper()} {path}`", ""]
    if op.get("summary"):
        lines += [op["summary"], ""]
    if op.get("description"):
        lines += [op["description"].strip(), ""]
    if params := op.get("parameters"):
        lines += [
            "| parameter | in | required | type | description |",
            "| --- | --- | --- | --- | --- |",
        ]
        for p in params:
            lines.append(
                f"| `{p['name']}` | {p['in']} | {'yes' if p.get('required') else 'no'} "
                f"| {_cell(_type(p.get('schema', {})))} | {_cell(p.get('description', ''))} |"
            )
        lines.append("")
    if body := op.get("requestBody"):
        for content_type, content in body.get("content", {}).items():
            schema = _type(content.get("schema", {}))
            lines += [f"Body ({content_type}): {schema}.", ""]
    lines += ["| status | description | body |", "| --- | --- | --- |"]
    for status, response in op.get("responses", {}).items():
        bodies = [
            f"{ctype}: {_type(c['schema'])}" if c.get("schema") else ctype
            for ctype, c in response.get("content", {}).items()
        ]
        lines.append(
            f"| {status} | {_cell(response.get('description', ''))} | {_cell('; '.join(bodies))} |"
        )
    return [*lines, ""]


def _schema(name: str, schema: dict[str, Any]) -> list[str]:
    lines = [f"### {name} {{#{_anchor(name)}}}", ""]
    if schema.get("description"):
        lines += [schema["description"].strip(), ""]
    properties = schema.get("properties", {})
    if not properties:
        return [*lines, f"Type: {_type(schema)}.", ""]
    required = set(schema.get("required", ()))
    lines += [
        "| field | type | required | default | description |",
        "| --- | --- | --- | --- | --- |",
    ]
    for field, prop in properties.items():
        default = f"`{json.dumps(prop['default'])}`" if "default" in prop else ""
        lines.append(
            f"| `{field}` | {_cell(_type(prop))} | {'yes' if field in required else 'no'} "
            f"| {_cell(default)} | {_cell(prop.get('description', ''))} |"
        )
    return [*lines, ""]


def api_reference() -> str:
    """The REST API from the service's OpenAPI document (a service with default settings:
    the caps written into it, `maximum` and `maxItems`, are those defaults on this machine)."""
    import supervisor.estimators  # noqa: F401  (the estimators' settings: the spec schema needs them)
    from service.rest import create_app
    from service.settings import ServiceSettings

    settings = ServiceSettings.build(data_dir="unused", token="unused")
    doc = create_app(settings).openapi()
    info = doc["info"]
    lines = [
        "# REST API",
        "",
        f"{info['title']} {info['version']}: {info.get('summary', '')} Generated from the "
        "service's OpenAPI document (`GET /openapi.json` on a running service, "
        "`service.rest.create_app(settings).openapi()` in Python), for a service with "
        "default settings: the caps it writes into the schema (`maximum`, `maxItems`) are "
        "its settings, here the defaults of the machine that built this page. Every "
        "endpoint but `/healthz` needs the bearer token; the dashboard's pages and the "
        "event streams are outside the document ([The service](../guide/service.md)).",
        "",
        "## Endpoints",
        "",
    ]
    for path, ops in doc["paths"].items():
        for method, op in ops.items():
            lines += _operation(method, path, op)
    lines += ["## Schemas", ""]
    for name, schema in doc.get("components", {}).get("schemas", {}).items():
        lines += _schema(name, schema)
    return "\n".join(lines)


# --- the settings ---------------------------------------------------------------------------


def _annotation(annotation: Any) -> str:
    text = (
        getattr(annotation, "__name__", None) if not getattr(annotation, "__args__", None) else None
    )
    return text or str(annotation).replace("typing.", "").replace("NoneType", "None")


def _default(field: Any) -> str:
    value = field.get_default(call_default_factory=True)
    try:
        return f"`{json.dumps(value)}`"
    except TypeError:
        return f"`{value}`"


def _fields(model: Any, prefix: str, skip: frozenset[str] | set[str] = frozenset()) -> list[str]:
    rows = []
    for name, field in model.model_fields.items():
        if name in skip:
            continue
        kind, default = _cell(_annotation(field.annotation)), _cell(_default(field))
        rows.append(f"| `{prefix}{name}` | {kind} | {default} | {_cell(field.description or '')} |")
    return rows


def settings_reference() -> str:
    """Every config field: `--set KEY=VALUE`, a job spec's JSON and `config.json` share them."""
    from pydantic import BaseModel

    import supervisor.estimators  # noqa: F401  (registers each estimator's settings)
    from agent.config import TrainConfig
    from agent.supervisor_config import SUPERVISOR_SETTINGS, SupervisorConfig

    header = ["| field | type | default | description |", "| --- | --- | --- | --- |"]
    defaults = {
        name: field.get_default(call_default_factory=True)
        for name, field in TrainConfig.model_fields.items()
        if name != "supervisor"
    }
    sections = {n: type(d) for n, d in defaults.items() if isinstance(d, BaseModel)}
    lines = [
        "# Settings",
        "",
        "Generated from the config's schema (`agent/config.py`, and each RoA estimator's "
        "settings in `supervisor/estimators/`). Every field is set the same way everywhere: "
        "`--set section.field=value` on `shepherd train`, `submit` and `experiment`, a job "
        "spec's JSON (`--config FILE`, `POST /jobs`), and the `config.json` of a run "
        "directory, which writes every default out. A bad value is refused when the config "
        "is built, with a message naming the field.",
        "",
        "## The run",
        "",
        *header,
        *_fields(TrainConfig, "", set(sections) | {"supervisor"}),
        "",
    ]
    for name, model in sections.items():
        doc = " ".join((model.__doc__ or "").split())
        lines += [f"## `{name}`", "", doc, "", *header, *_fields(model, f"{name}."), ""]
    shared = set(SupervisorConfig.model_fields)
    lines += [
        "## `supervisor`",
        "",
        "The settings every RoA estimator shares; `supervisor.estimator` picks the estimator, "
        "whose own settings follow ([The supervisor](../guide/supervisor.md)).",
        "",
        *header,
        *_fields(SupervisorConfig, "supervisor."),
        "",
    ]
    for estimator, model in SUPERVISOR_SETTINGS.items():
        doc = " ".join((model.summary or (model.__doc__ or "").split("\n\n")[0]).split())
        lines += [
            f"### `supervisor.estimator={estimator}`",
            "",
            doc,
            "",
            *header,
            *_fields(model, "supervisor.", shared),
            "",
        ]
    return "\n".join(lines)


# --- the package READMEs, and links out of docs/ --------------------------------------------


def package_page(folder: str) -> str:
    return f"reference/packages/{folder.replace('/', '-')}.md"


def rewrite_links(markdown: str, source: str, page: str) -> str:
    """``markdown``, whose file is ``source`` (repository-relative) and whose page in the site
    is ``page`` (docs-relative): each relative link that leaves docs/ goes to the page of the
    package README it names, the site's home for the top README, else becomes plain text."""

    def one(match: re.Match[str]) -> str:
        bang, text, target = match.groups()
        path, _, fragment = target.partition("#")
        if bang or not path or re.match(r"[a-z]+:", path) or path.startswith("/"):
            return match.group(0)
        resolved = posixpath.normpath(posixpath.join(posixpath.dirname(source), path))
        if resolved.startswith("docs/"):
            if source.startswith("docs/"):
                return match.group(0)  # within the site, as written
            target_page = resolved.removeprefix("docs/")
        elif resolved == "README.md":
            target_page = "index.md"
        elif resolved.endswith("/README.md") and resolved.removesuffix("/README.md") in PACKAGES:
            target_page = package_page(resolved.removesuffix("/README.md"))
        else:
            return text  # a source file: the site holds none
        link = posixpath.relpath(target_page, posixpath.dirname(page) or ".")
        return f"[{text}]({link}{'#' + fragment if fragment else ''})"

    return LINK.sub(one, markdown)


def generated_pages() -> dict[str, str]:
    """Every generated page by its path in the site's docs (`reference/...`)."""
    pages = {
        "reference/cli.md": cli_reference(),
        "reference/api.md": api_reference(),
        "reference/settings.md": settings_reference(),
    }
    for folder in PACKAGES:
        source = f"{folder}/README.md"
        text = (ROOT / source).read_text()
        page = package_page(folder)
        note = f"\n\n_This page is `{source}` of the repository, as it is._\n"
        pages[page] = rewrite_links(text, source, page) + note
    return pages


# --- the MkDocs hook ------------------------------------------------------------------------


def on_files(files: Any, config: Any) -> Any:
    from mkdocs.structure.files import File

    for path, content in generated_pages().items():
        files.append(File.generated(config, path, content=content))
    return files


def on_page_markdown(markdown: str, page: Any, config: Any, files: Any) -> str:
    if page.file.generated_by:  # the package READMEs are rewritten when generated
        return markdown
    return rewrite_links(markdown, f"docs/{page.file.src_uri}", page.file.src_uri)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("out", type=Path, help="folder to write the generated pages to")
    args = parser.parse_args(argv)
    for path, content in generated_pages().items():
        target = args.out / path
        target.parent.mkdir(parents=True, exist_ok=True)
        target.write_text(content)
        print(f"wrote {target}")
    return 0


if __name__ == "__main__":
    sys.path.insert(0, str(ROOT))
    sys.exit(main())
